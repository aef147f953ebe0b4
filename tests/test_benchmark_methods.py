"""The benchmark's peers compute the same g and G as ours, so that their times compare like with like."""

from __future__ import annotations

import pytest
import torch

from benchmarks import methods, problems
from difftune_torch.rollout import rollout
from difftune_torch.sensitivity import propagate_sensitivities
from difftune_torch.systems import IntegratedSystem


def _ours(problem, model):
    controller, times, reference, x0 = methods._setup(problem, 1, "cpu")
    run = rollout(problem.plant(), controller, reference, x0, times)
    return propagate_sensitivities(model, controller, run.states, run.reference, times, problem.loss)


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.reshape(b.shape) - b).abs().max() / b.abs().max())


@pytest.mark.parametrize("name", ["dubins", "quadrotor"])
def test_peers_give_our_gradient_and_gram_matrix(name):
    problem = problems.PROBLEMS[name]().truncated(41)
    # (3) differentiates the model's step at every sample, as the sensitivities do
    ours = _ours(problem, problem.system)
    grad, gram = methods.METHODS["per_step_jacobians"](problem, 1, "cpu")()
    assert _relative(grad, ours.grad) < 1e-12 and _relative(gram, ours.gram) < 1e-12
    # (5) differentiates the simulated RK4 loop itself: ours with the plant's step as the model
    exact = _ours(problem, IntegratedSystem(problem.system, "rk4", 1))
    grad, gram = methods.METHODS["jacfwd"](problem, 1, "cpu")()
    assert _relative(grad, exact.grad) < 1e-12 and _relative(gram, exact.gram) < 1e-12
