"""A system's physical parameters held per trial: as constant states of the model, as tensors of the plant.

An ensemble of plants (members that differ in mass, inertia, any parameter the system reads
as an attribute) rides on the trial batch. The sensitivities call the model on one sample at a
time (under ``torch.func.vmap``), so the model must learn a member's parameters from the
sample: :class:`ParameterStates` appends them to the state (``p' = p``; they do not depend on
the gains, so their sensitivities stay 0) and substitutes them for the system's attributes
while it evaluates ``step`` and ``rhs``. A plant steps the whole batch at once:
:func:`with_parameters` gives a copy of the system whose attributes are ``(B, ...)`` tensors,
one row per member. Both need a system whose formulas read the attributes when called and
broadcast them against the leading dimensions of ``x`` (``u[..., 0] / self.mass``);
:func:`check_member_parameters` tests that against a copy per member before anything runs.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

import torch
from torch import Tensor

from .base import System


def parameter_owner(system: System, name: str) -> System:
    """The module that holds attribute ``name``: ``system`` or the system it wraps (``.system``, ...)."""
    module = system
    while True:
        if name in module.__dict__ or name in module._buffers or name in module._parameters:
            return module
        inner = module._modules.get("system")
        if inner is None:
            raise ValueError(
                f"{type(system).__name__} has no parameter {name!r} (an attribute such as mass or inertia)"
            )
        module = inner


def parameter_value(system: System, name: str) -> Tensor:
    """The nominal value of parameter ``name`` as a tensor (a float becomes a 0-dim tensor)."""
    value = getattr(parameter_owner(system, name), name)
    if isinstance(value, bool) or not isinstance(value, (int, float, Tensor)):
        raise ValueError(
            f"{type(system).__name__}.{name} is {type(value).__name__}, not a number or tensor; "
            "only numeric parameters can vary per member"
        )
    return torch.as_tensor(value, dtype=torch.get_default_dtype() if not isinstance(value, Tensor) else value.dtype)


@contextmanager
def substituted(system: System, values: Mapping[str, Tensor]) -> Iterator[None]:
    """Within the block the system reads ``values[name]`` as its attribute ``name`` (restored afterwards)."""
    saved = []
    try:
        for name, value in values.items():
            owner = parameter_owner(system, name)
            saved.append((owner, name, getattr(owner, name)))
            setattr(owner, name, value)
        yield
    finally:
        for owner, name, value in reversed(saved):
            setattr(owner, name, value)


def with_parameters(system: System, values: Mapping[str, Tensor]) -> System:
    """A copy of ``system`` whose parameters are ``values[name]`` (``(B, *shape)``: one row per trial)."""
    member = copy.deepcopy(system)
    for name, value in values.items():
        setattr(parameter_owner(member, name), name, value)
    return member


class ParameterStates(System):
    """``system`` with its parameters ``names`` appended to the state: ``z = (x, p)``, ``p' = p``.

    ``shapes[name]`` is each parameter's shape (``()`` for a float, ``(3,)`` for an inertia
    diagonal); ``p`` holds them flattened in the order of ``names``. :meth:`step` and
    :meth:`rhs` evaluate the system with ``p`` substituted for its attributes
    (:func:`substituted`); the ``rhs`` of ``p`` is 0, so an ODE plant keeps it exactly.
    :meth:`initial_state` appends each trial's values to ``x0``.
    """

    def __init__(self, system: System, names: list[str]) -> None:
        super().__init__()
        if not isinstance(system, System):
            raise TypeError(f"ParameterStates: system must be a System, got {type(system).__name__}")
        if not names or len(set(names)) != len(names):
            raise ValueError(f"ParameterStates: names must be distinct and not empty, got {names}")
        self.system = system
        self.names = list(names)
        self.shapes = {name: tuple(parameter_value(system, name).shape) for name in self.names}
        sizes = [max(1, int(torch.Size(shape).numel())) for shape in self.shapes.values()]
        self.parameter_dim = sum(sizes)
        self._sizes = sizes
        self.control_dim = system.control_dim
        self.state_dim = system.state_dim + self.parameter_dim
        labels = tuple(
            name if not shape else f"{name}[{i}]"
            for name, shape in self.shapes.items()
            for i in range(max(1, int(torch.Size(shape).numel())))
        )
        if system.state_names:
            self.state_names = (*system.state_names, *labels)
        if system.state_units:
            self.state_units = (*system.state_units, *("",) * len(labels))
        self.is_plant_step = bool(getattr(system, "is_plant_step", False))

    def values(self, p: Tensor) -> dict[str, Tensor]:
        """The parameters in ``p (..., parameter_dim)`` by name, each ``(..., *shape)``."""
        out = {}
        for (name, shape), piece in zip(self.shapes.items(), p.split(self._sizes, dim=-1), strict=True):
            out[name] = piece.reshape(piece.shape[:-1] + torch.Size(shape))
        return out

    def flat(self, values: Mapping[str, Tensor]) -> Tensor:
        """The inverse of :meth:`values`: ``(B, parameter_dim)`` from ``values[name] (B, *shape)``."""
        pieces = [torch.as_tensor(values[name]).reshape(-1, size) for name, size in zip(self.names, self._sizes)]
        return torch.cat(pieces, dim=-1)

    def _split(self, z: Tensor) -> tuple[Tensor, Tensor]:
        n = self.system.state_dim
        return z[..., :n], z[..., n:]

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        y, p = self._split(x)
        with substituted(self.system, self.values(p)):
            dy = self.system.rhs(y, u)
        return torch.cat([dy, torch.zeros_like(p)], dim=-1)

    def step(self, x: Tensor, u: Tensor, dt) -> Tensor:
        y, p = self._split(x)
        with substituted(self.system, self.values(p)):
            y_next = self.system.step(y, u, dt)
        return torch.cat([y_next, p], dim=-1)

    def initial_state(self, x0: Tensor, values: Mapping[str, Tensor]) -> Tensor:
        """``(x0, p)`` per trial: ``x0 (n,)`` or ``(B, n)``, ``values[name] (B, *shape)``."""
        p = self.flat(values).to(x0)
        x = x0.expand(p.shape[0], x0.shape[-1]) if x0.ndim == 1 else x0
        return torch.cat([x, p], dim=-1)


def check_member_parameters(system: System, values: Mapping[str, Tensor], x: Tensor, u: Tensor, dt: float) -> None:
    """That ``system`` evaluated with per-trial parameters gives, row by row, what a copy of it with that
    row's parameters gives (``rhs`` and ``step``; ``x (B, n)``, ``u (B, m)``, ``values[name] (B, *shape)``):
    the system reads the parameters when called and broadcasts them. A ``ValueError`` names the parameters."""
    names = ", ".join(values)
    batched = with_parameters(system, values)
    try:
        outputs = (batched.rhs(x, u), batched.step(x, u, dt))
    except Exception as error:
        raise ValueError(
            f"{type(system).__name__} cannot take per-member values of {names}: with them as (B, ...) tensors "
            f"its rhs/step fail ({type(error).__name__}: {error}); it must read them as attributes and "
            "broadcast them against the leading dimensions of x"
        ) from error
    for b in range(x.shape[0]):
        single = with_parameters(system, {name: value[b] for name, value in values.items()})
        for what, batch_out, one in (
            ("rhs", outputs[0][b], single.rhs(x[b], u[b])),
            ("step", outputs[1][b], single.step(x[b], u[b], dt)),
        ):
            if not torch.allclose(batch_out, one, rtol=1e-9, atol=1e-12):
                raise ValueError(
                    f"{type(system).__name__}.{what} with per-member {names} differs from the member's own system "
                    f"(member {b}): it does not read them per sample (copy them into other attributes in "
                    "__init__ and they cannot vary per member)"
                )
