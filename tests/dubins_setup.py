"""The paper's Dubins-car setup, shared by the core tests."""

import torch

from difftune_torch.controllers import DubinsTrackingController
from difftune_torch.loss import TrackingLoss
from difftune_torch.systems import DubinsCar
from difftune_torch.trajectories import PlanarCircle, sample_times


def dubins_problem(control_weight: float = 0.0, duration: float = 6.28):
    model = DubinsCar()
    controller = DubinsTrackingController()
    times = sample_times(duration, 0.01)
    reference = PlanarCircle()(times)
    loss = TrackingLoss([1.0, 1.0, 0.0, 0.0, 0.0], control_weight)
    return model, controller, times, reference, torch.zeros(5), loss
