"""The system interface: a plant model with a continuous right-hand side and a discrete step."""

from __future__ import annotations

import abc

from torch import Tensor, nn
from torch.func import jacfwd

from ..integrators import INCREMENTS, fixed_grid_step, fixed_grid_step_jacobians


class System(nn.Module, abc.ABC):
    """A controlled dynamical system ``ẋ = rhs(x, u)``.

    Subclasses set ``state_dim`` and ``control_dim`` and implement :meth:`rhs`.
    Both :meth:`rhs` and :meth:`step` must act on the last dimension only, so
    that they work on a single sample ``(n,)`` (as ``torch.func`` calls them) and
    on a batch ``(..., n)`` alike: index state components as ``x[..., i]``.

    :meth:`step` is the discrete model ``x_{k+1} = f(x_k, u_k)`` whose Jacobians
    drive the sensitivity propagation. It defaults to forward Euler; override it
    when the state lives on a manifold (a rotation matrix, say).
    """

    state_dim: int
    control_dim: int
    state_names: tuple[str, ...] = ()
    #: The unit of each state (``"m"``, ``"rad/s"``; ``""`` for none), for plot axes and the RMSE's unit
    #: (printed when the loss-weighted states share one); empty when unknown.
    state_units: tuple[str, ...] = ()
    #: Whether :meth:`step` IS the plant's exact discrete step (an :class:`IntegratedSystem` on the plant's
    #: own integrator, a discrete plant's own system, a simulator's step): the sensitivities are then the exact
    #: derivatives of the simulated loss, and a model found locally unstable is the loop itself growing.
    #: ``False`` by default; a system (or its instance) that knows better sets it.
    is_plant_step: bool = False

    def nominal(self) -> System:
        """The system :func:`~difftune_torch.checks.check_model` probes: itself, unless its batch rows are
        split among per-trial models (a MuJoCo system with ``trial_models``), whose rows one by one and as a
        batch then run on different models: the same system on its nominal model alone."""
        return self

    @abc.abstractmethod
    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        """Time derivative of the state under control ``u`` held constant."""

    def step(self, x: Tensor, u: Tensor, dt: float) -> Tensor:
        """Discrete model used for the sensitivities (forward Euler by default)."""
        return x + dt * self.rhs(x, u)

    def step_jacobians(self, x: Tensor, u: Tensor, dt: Tensor) -> tuple[Tensor, Tensor]:
        """``(∂f/∂x (n, n), ∂f/∂u (n, m))`` of :meth:`step` at one sample ``x (n,)``, ``u (m,)``.

        The sensitivities call it under ``vmap``. The default differentiates
        :meth:`step` with ``torch.func.jacfwd``; a system with hand-derived
        Jacobians may override it to go faster (the quadrotor's;
        ``python -m benchmarks.step_jacobians`` compares them),
        and :func:`~difftune_torch.checks.check_model` compares an override with
        ``jacfwd`` before the first rollout.
        """
        return jacfwd(self.step, argnums=(0, 1))(x, u, dt)

    def rhs_jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """``(∂rhs/∂x (n, n), ∂rhs/∂u (n, m))`` at one sample: what :class:`IntegratedSystem` chains
        through its integrator's stages. The default differentiates :meth:`rhs` with ``jacfwd``; a
        system may override it with hand-derived ones (the Dubins car's and the quadrotor's)."""
        return jacfwd(self.rhs, argnums=(0, 1))(x, u)

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        return self.rhs(x, u)


class IntegratedSystem(System):
    """``system`` whose discrete model is the fixed-grid integration of its ``rhs``.

    ``step`` is ``substeps`` steps of ``method`` (``"euler"`` or ``"rk4"``, torchdiffeq's
    formulas) on ``system.rhs``: the step that ``ODEPlant(system, method, substeps)``
    simulates. As the :class:`~difftune_torch.Tuner`'s model next to that plant, the
    sensitivities are the exact derivatives of the simulated loss, where the system's own
    ``step`` (forward Euler, or the quadrotor's ``R exp(dtΩ^)``) is another discretisation,
    whose slope along the gradient can differ from the plant's by a large factor
    (``python -m scripts.model_step_slopes`` shows it). The Jacobians chain ``system``'s
    :meth:`~System.rhs_jacobians` (hand-derived, or ``jacfwd`` of ``rhs``) through the stages
    (:func:`~difftune_torch.integrators.fixed_grid_step_jacobians`): the numbers of ``jacfwd``
    through the whole step, up to round-off. Attributes it does not have itself (``mass``,
    ``inertia``, ...) are read from ``system``.

    :attr:`is_plant_step` is ``True``: this is the plant's step when the plant is
    ``ODEPlant(system, method, substeps)`` (set it to ``False`` beside another plant).
    """

    is_plant_step = True

    def __init__(self, system: System, method: str = "rk4", substeps: int = 1) -> None:
        super().__init__()
        if method not in INCREMENTS:
            raise ValueError(f"IntegratedSystem: method must be one of {sorted(INCREMENTS)}, got {method!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"IntegratedSystem: substeps must be an integer >= 1, got {substeps!r}")
        self.system = system
        self.method = method
        self.substeps = substeps
        self.state_dim = system.state_dim
        self.control_dim = system.control_dim
        self.state_names = system.state_names
        self.state_units = system.state_units

    def __getattr__(self, name: str):
        """The wrapped system's attributes (``mass``, ``inertia``, ...) read through, as model parameters."""
        try:
            return super().__getattr__(name)
        except AttributeError:
            system = self.__dict__.get("_modules", {}).get("system")
            if system is None or name.startswith("__"):
                raise
            return getattr(system, name)

    def rhs(self, x: Tensor, u: Tensor) -> Tensor:
        return self.system.rhs(x, u)

    def step(self, x: Tensor, u: Tensor, dt: float) -> Tensor:
        return fixed_grid_step(self.system.rhs, x, u, dt, self.method, self.substeps)

    def step_jacobians(self, x: Tensor, u: Tensor, dt: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`step`'s Jacobians: ``system.rhs_jacobians`` chained through the integrator's stages."""
        return fixed_grid_step_jacobians(
            self.system.rhs, self.system.rhs_jacobians, x, u, dt, self.method, self.substeps
        )
