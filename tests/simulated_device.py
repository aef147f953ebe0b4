"""A stand-in for a second device, for checking device handling on a machine without a GPU.

Under :class:`SimulatedDevice`, tensors created on or moved to ``SIMULATED`` (the ``meta``
device) keep real CPU data but report ``SIMULATED`` as their device, so code that does
``torch.zeros(3, device=x.device)`` follows them there. Every operation that mixes such
a tensor with a CPU tensor of one or more dimensions raises :class:`DeviceMismatch`,
naming the operation: the mistake a CUDA run would stop at ("Expected all tensors to be
on the same device"). As in CUDA, 0-dimensional CPU tensors, CPU index tensors and
copies between the devices are allowed, and a CPU random generator that draws straight
onto the device is refused. ``torch.load(map_location="cpu")`` brings saved device tensors
back on the CPU, as it does CUDA tensors. The arithmetic is the CPU's, so results must equal
a CPU run's exactly. ``torch.compile`` is not supported under it.
"""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map

SIMULATED = torch.device("meta")

_aten = torch.ops.aten
#: Operations that may take CPU tensors beside device tensors, as they may on CUDA.
_MIXING_ALLOWED = {
    _aten.copy_.default,
    _aten._to_copy.default,
    _aten.index.Tensor,
    _aten.index_put_.default,
    _aten.index_put.default,
}


class DeviceMismatch(RuntimeError):
    """A simulated-device tensor met a CPU tensor in one operation."""


class OnSimulatedDevice(torch.Tensor):
    """A CPU tensor (``cpu_data``) that reports ``SIMULATED`` as its device."""

    @staticmethod
    def __new__(cls, cpu_data: torch.Tensor):
        wrapper = torch.Tensor._make_wrapper_subclass(
            cls,
            cpu_data.shape,
            strides=cpu_data.stride(),
            storage_offset=cpu_data.storage_offset(),
            dtype=cpu_data.dtype,
            device=SIMULATED,
            requires_grad=cpu_data.requires_grad,
        )
        wrapper.cpu_data = cpu_data
        return wrapper

    def tolist(self):
        return self.cpu_data.tolist()

    def __reduce_ex__(self, protocol):
        return _rebuild, (self.cpu_data,)

    def __repr__(self) -> str:
        return f"OnSimulatedDevice({self.cpu_data!r})"

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        raise RuntimeError(f"{func} on a simulated-device tensor outside SimulatedDevice()")


#: Whether the ``torch.load`` in progress maps storages to the CPU (its ``map_location``).
_loading_to_cpu = False


def _rebuild(cpu_data: torch.Tensor) -> torch.Tensor:
    """Unpickle: on the CPU under ``torch.load(map_location="cpu")``, as a CUDA tensor would be; else on the device."""
    return cpu_data if _loading_to_cpu else OnSimulatedDevice(cpu_data)


def _is_simulated(device) -> bool:
    return device is not None and torch.device(device).type == SIMULATED.type


class SimulatedDevice(TorchDispatchMode):
    """Run the enclosed code with ``SIMULATED`` standing in for an accelerator (see the module)."""

    _CONSTRUCTORS = ("tensor", "as_tensor", "asarray")

    def __enter__(self):
        # torch.tensor(data, device=...) fills its tensor below the dispatcher: build it on the CPU and move it
        self._saved = {name: getattr(torch, name) for name in self._CONSTRUCTORS}
        for name, constructor in self._saved.items():
            setattr(torch, name, self._moving(constructor))
        self._saved["load"] = torch.load
        torch.load = self._mapping_load(torch.load)
        return super().__enter__()

    def __exit__(self, *exc):
        for name, constructor in self._saved.items():
            setattr(torch, name, constructor)
        return super().__exit__(*exc)

    @staticmethod
    def _mapping_load(load):
        def load_mapped(*args, map_location=None, **kwargs):
            global _loading_to_cpu
            saved = _loading_to_cpu
            _loading_to_cpu = isinstance(map_location, (str, torch.device)) and torch.device(map_location).type == "cpu"
            try:
                return load(*args, map_location=map_location, **kwargs)
            finally:
                _loading_to_cpu = saved

        return load_mapped

    @staticmethod
    def _moving(constructor):
        def build(*args, device=None, **kwargs):
            if _is_simulated(device):
                return constructor(*args, **kwargs).to(device)
            return constructor(*args, device=device, **kwargs)

        return build

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        simulated_inputs = False
        cpu_inputs = []

        def unwrap(value):
            nonlocal simulated_inputs
            if isinstance(value, OnSimulatedDevice):
                simulated_inputs = True
                return value.cpu_data
            if isinstance(value, torch.Tensor):
                cpu_inputs.append(value)
            return value

        given = args
        args, kwargs = tree_map(unwrap, args), tree_map(unwrap, kwargs)
        to_simulated = _is_simulated(kwargs.get("device"))
        to_cpu = kwargs.get("device") is not None and not to_simulated
        if to_simulated:
            if kwargs.get("generator") is not None and kwargs["generator"].device.type == "cpu":
                raise DeviceMismatch(f"{func}: draws onto the device with a CPU generator")
            kwargs["device"] = torch.device("cpu")
        if simulated_inputs and func not in _MIXING_ALLOWED:
            mixed = [t for t in cpu_inputs if t.dim() > 0]
            if mixed:
                raise DeviceMismatch(f"{func}: a device tensor meets a CPU tensor of shape {tuple(mixed[0].shape)}")
        if func is _aten._efficientzerotensor.default:  # a ZeroTensor must not hide inside the wrapper
            func = _aten.zeros.default
        out = func(*args, **kwargs)
        if args and out is args[0]:  # an in-place operation returns the tensor it changed
            return given[0]
        if not (to_simulated or (simulated_inputs and not to_cpu)):
            return out
        return tree_map(lambda t: OnSimulatedDevice(t) if type(t) is torch.Tensor else t, out)
