"""The Tuner's closure protocol and θ's layout: the optimizer gets a ModelClosure in its own order of θ."""

from __future__ import annotations

from collections.abc import Mapping

import pytest
import torch
from torch import Tensor

from difftune_torch.controllers.base import Controller
from difftune_torch.optim import ALM, LM, LS, ModelClosure, QuadraticModel, unflatten_parameters
from difftune_torch.tuner import Tuner
from tests.pendulum_setup import pendulum_problem

LOWER, UPPER = 0.05, 30.0


class MixedPD(Controller):
    """``τ = k_p e_φ + k[0] e_ω + k[1] e_φ³``: a scalar gain and a vector gain, in that order, both in
    ``[LOWER, UPPER]`` (so that one param group can carry both)."""

    def __init__(self) -> None:
        super().__init__()
        self.add_gain("k_p", 5.0, lower=LOWER, upper=UPPER)
        self.add_gain("k", [1.0, 0.2], lower=LOWER, upper=UPPER)

    def forward(self, x: Tensor, ref: Mapping[str, Tensor]) -> Tensor:
        e = ref["state"] - x
        return (self.k_p * e[..., 0] + self.k[..., 0] * e[..., 1] + self.k[..., 1] * e[..., 0] ** 3).unsqueeze(-1)


def _tuner(make_optimizer, trials: int | None = None, duration: float = 2.0):
    model, _, times, reference, x0, loss = pendulum_problem(duration=duration)
    controller = MixedPD()
    if trials is not None:
        controller.batch_gains(trials)
        x0 = torch.tensor([[0.0, 0.0], [0.2, 0.0], [-0.1, 0.3]])[:trials]
    return Tuner(model, controller, reference, times, x0, loss, make_optimizer(controller)), controller


def _groups(controller: MixedPD, layout: str) -> list[dict]:
    k_p = {"params": [controller.k_p], "lower": LOWER, "upper": UPPER}
    k = {"params": [controller.k], "lower": LOWER, "upper": UPPER}
    if layout == "declared":
        return controller.gain_param_groups()
    if layout == "reversed":
        return [k, k_p]
    return [{"params": [controller.k, controller.k_p], "lower": LOWER, "upper": UPPER}]  # one group, reversed


@pytest.mark.parametrize("method", [LM, ALM, LS])
@pytest.mark.parametrize("trials", [None, 2])
def test_param_groups_in_another_order_tune_the_same_gains(method, trials):
    runs = {}
    for layout in ("declared", "reversed", "one_group"):
        tuner, controller = _tuner(lambda c, layout=layout: method(_groups(c, layout)), trials)
        result = tuner.run(3, xtol=0.0, gtol=0.0)
        runs[layout] = result
        assert result.iterations == 3
    declared = runs["declared"].gains_history
    assert not torch.allclose(declared[-1], declared[0])  # the gains moved
    for layout in ("reversed", "one_group"):
        # the optimizer's θ is (k[0], k[1], k_p): the same steps, solved on a permuted system
        torch.testing.assert_close(runs[layout].gains_history, declared, rtol=1e-10, atol=0.0)
        torch.testing.assert_close(runs[layout].loss_history, runs["declared"].loss_history, rtol=1e-10, atol=0.0)


def test_the_closure_hands_the_model_in_the_optimizers_order():
    tuner, controller = _tuner(lambda c: LM(_groups(c, "reversed")))
    model = tuner.quadratic_model()  # the controller's order: (k_p, k[0], k[1])
    handed = tuner._closure.model()
    order = torch.tensor([1, 2, 0])
    assert torch.equal(handed.grad, model.grad[order])
    assert torch.equal(handed.gram, model.gram[order][:, order])
    assert torch.equal(handed.factor, model.factor[:, order]) and torch.equal(handed.qtr, model.qtr)
    assert torch.equal(handed.loss, model.loss) and torch.equal(tuner._closure.loss(), model.loss)
    k_p, k = unflatten_parameters(controller.gains_vector(), [(), (2,)])
    assert k_p == controller.k_p and torch.equal(k, controller.k.detach())


def test_a_least_squares_optimizer_must_hold_every_gain():
    with pytest.raises(ValueError, match=r"does not step the gain\(s\) \['k'\].*gain_param_groups"):
        _tuner(lambda c: LM([{"params": [c.k_p], "lower": LOWER}]))

    def frozen(c):
        c.k_p.requires_grad_(False)
        return LM(c.gain_param_groups())

    with pytest.raises(ValueError, match=r"\['k_p'\] \(not in its param groups, or requires_grad=False\)"):
        _tuner(frozen)


def test_a_stock_optimizer_in_another_order_gets_each_gains_own_gradient():
    runs = []
    for params in (lambda c: [c.k_p, c.k], lambda c: [c.k, c.k_p]):
        tuner, _ = _tuner(lambda c, params=params: torch.optim.SGD(params(c), lr=1e-3))
        runs.append(tuner.run(2).gains_history)
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0][-1], runs[0][0])


class _Counting(ModelClosure):
    def __init__(self, closure: ModelClosure) -> None:
        self.closure, self.models, self.losses = closure, 0, 0

    def model(self) -> QuadraticModel:
        self.models += 1
        return self.closure.model()

    def loss(self) -> Tensor:
        self.losses += 1
        return self.closure.loss()


def test_trial_points_cost_a_rollout_and_no_sensitivities():
    tuner, _ = _tuner(lambda c: ALM(c.gain_param_groups()), duration=3.0)
    counting = _Counting(tuner._closure)
    tuner._closure = counting
    result = tuner.run(4, xtol=0.0, gtol=0.0)
    trials = sum(record["n_evals"] - 1 for record in result.step_info)
    assert counting.models == result.iterations and counting.losses == trials >= result.iterations
    # every trial point is one rollout; the sensitivities are propagated at the start points only
    assert tuner.num_propagations == 1 + result.iterations
    assert tuner.num_rollouts == 1 + trials
