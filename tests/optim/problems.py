"""Classic nonlinear least-squares test problems with published solutions.

Source: J. J. Moré, B. S. Garbow, K. E. Hillstrom, "Testing unconstrained
optimization software", ACM TOMS 7(1), 1981, pp. 17-41 (problem numbers
below are theirs).  Each problem: residual function r(x) (torch, float64),
standard starting point x0, and the published minimiser x* / minimum f*
(f = ‖r‖², the paper's convention).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Problem:
    name: str
    residuals: Callable[[Tensor], Tensor]
    x0: tuple
    f_star: float
    x_star: tuple | None = None


def rosenbrock(x: Tensor) -> Tensor:  # MGH #1: x* = (1, 1), f* = 0
    return torch.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def helical_valley(x: Tensor) -> Tensor:  # MGH #7: x* = (1, 0, 0), f* = 0
    # MGH: 2π θ = arctan(x2/x1) for x1 > 0 and arctan(x2/x1) + π for x1 < 0
    theta = torch.atan(x[1] / x[0]) / (2.0 * math.pi) + torch.where(x[0] < 0, 0.5, 0.0)
    return torch.stack(
        [
            10.0 * (x[2] - 10.0 * theta),
            10.0 * (torch.sqrt(x[0] ** 2 + x[1] ** 2) - 1.0),
            x[2],
        ]
    )


_BARD_Y = torch.tensor(
    [0.14, 0.18, 0.22, 0.25, 0.29, 0.32, 0.35, 0.39, 0.37, 0.58, 0.73, 0.96, 1.34, 2.10, 4.39], dtype=torch.float64
)


def bard(x: Tensor) -> Tensor:  # MGH #8: f* = 8.21487...e-3
    i = torch.arange(1, 16, dtype=torch.float64)
    u, v = i, 16.0 - i
    w = torch.minimum(u, v)
    return _BARD_Y - (x[0] + u / (v * x[1] + w * x[2]))


def box3d(x: Tensor) -> Tensor:  # MGH #12 with m = 10: f* = 0 at (1, 10, 1)
    t = 0.1 * torch.arange(1, 11, dtype=torch.float64)
    return torch.exp(-t * x[0]) - torch.exp(-t * x[1]) - x[2] * (torch.exp(-t) - torch.exp(-10.0 * t))


_KO_Y = torch.tensor(
    [0.1957, 0.1947, 0.1735, 0.1600, 0.0844, 0.0627, 0.0456, 0.0342, 0.0323, 0.0235, 0.0246], dtype=torch.float64
)
_KO_U = torch.tensor([4.0, 2.0, 1.0, 0.5, 0.25, 0.167, 0.125, 0.1, 0.0833, 0.0714, 0.0625], dtype=torch.float64)


def kowalik_osborne(x: Tensor) -> Tensor:  # MGH #15: f* = 3.07505...e-4
    u = _KO_U
    return _KO_Y - x[0] * (u**2 + u * x[1]) / (u**2 + u * x[2] + x[3])


PROBLEMS = [
    Problem("rosenbrock", rosenbrock, (-1.2, 1.0), 0.0, (1.0, 1.0)),
    Problem("helical_valley", helical_valley, (-1.0, 0.0, 0.0), 0.0, (1.0, 0.0, 0.0)),
    # x* for Bard and Kowalik-Osborne: MGH publish f* only; the minimisers below
    # agree with the literature values to the digits quoted there
    # (Bard: 0.08241, 1.1330, 2.3437; K-O: 0.19281, 0.19128, 0.12306, 0.13606).
    Problem("bard", bard, (1.0, 1.0, 1.0), 8.21487e-3, None),
    Problem("box3d", box3d, (0.0, 10.0, 20.0), 0.0, (1.0, 10.0, 1.0)),
    Problem("kowalik_osborne", kowalik_osborne, (0.25, 0.39, 0.415, 0.39), 3.07505e-4, None),
]
