"""The two benchmark problems, as the presets set them up: the Dubins car and the quadrotor."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from difftune_torch.controllers import DubinsTrackingController
from difftune_torch.controllers.geometric import GeometricController
from difftune_torch.loss import TrackingLoss
from difftune_torch.rollout import DiscretePlant, ODEPlant
from difftune_torch.systems import DubinsCar
from difftune_torch.systems.quadrotor import Quadrotor
from difftune_torch.trajectories import PlanarCircle, sample_times
from difftune_torch.trajectories.quadrotor import Circle3D


@dataclass
class Problem:
    name: str
    system: torch.nn.Module
    make_controller: object  # () -> Controller with the initial gains
    reference_fn: object  # Reference: times -> samples
    times: torch.Tensor
    x0: torch.Tensor  # (n,)
    x0_spread: torch.Tensor  # (n,) scale of the per-trial perturbation of x0
    loss: TrackingLoss
    plant_kwargs: dict  # the preset's ODEPlant settings

    @property
    def num_samples(self) -> int:
        return self.times.shape[0]

    def plant(self, compile: bool = False) -> ODEPlant:
        return ODEPlant(self.system, compile=compile, **self.plant_kwargs)

    def discrete_plant(self) -> DiscretePlant:
        return DiscretePlant(self.system)

    def truncated(self, num_samples: int) -> "Problem":
        if num_samples >= self.num_samples:
            return self
        return Problem(**{**self.__dict__, "times": self.times[:num_samples].clone()})

    def batch_x0(self, batch: int, device) -> torch.Tensor:
        gen = torch.Generator().manual_seed(0)
        noise = torch.randn(batch, self.x0.shape[0], generator=gen, dtype=self.x0.dtype)
        noise[0] = 0.0
        x0 = self.x0 + noise * self.x0_spread
        return x0.to(device)


def dubins(duration: float = 6.28) -> Problem:
    """configs/experiment/dubins_circle.yaml: N = 629, ODE plant rk4, one step per sample."""
    times = sample_times(duration, 0.01)
    return Problem(
        name="dubins",
        system=DubinsCar(),
        make_controller=lambda: DubinsTrackingController(),
        reference_fn=PlanarCircle(),
        times=times,
        x0=torch.zeros(5),
        x0_spread=torch.tensor([0.05, 0.05, 0.05, 0.0, 0.0]),
        loss=TrackingLoss([1.0, 1.0, 0.0, 0.0, 0.0], 0.0),
        plant_kwargs={"method": "rk4", "substeps": 1},
    )


def quadrotor(duration: float = 10.0) -> Problem:
    """The paper's quadrotor on the 3D circle: dt = 0.0025, N = 4001, ODE plant rk4, one step per sample."""
    system = Quadrotor()
    times = sample_times(duration, 0.0025)
    spread = torch.zeros(18)
    spread[:3] = 0.02
    return Problem(
        name="quadrotor",
        system=system,
        make_controller=lambda: GeometricController.for_system(system),
        reference_fn=Circle3D(),
        times=times,
        x0=Quadrotor.hover_state(),
        x0_spread=spread,
        loss=TrackingLoss([1.0] * 3 + [0.0] * 15, 0.0),
        plant_kwargs={"method": "rk4", "substeps": 1},
    )


PROBLEMS = {"dubins": dubins, "quadrotor": quadrotor}
