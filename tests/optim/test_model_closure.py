"""The closure protocol: a ModelClosure's two entry points, plain callables, and bad loss() output."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim import LS, ModelClosure, QuadraticModel
from tests.optim.helpers import DT, OPTIMIZERS, exp_fit_data, exp_model, exp_residuals


class CountingResiduals(ModelClosure):
    """The exponential fit as a ModelClosure: ``model()`` the residual, ``loss()`` its squared norm; counts both."""

    def __init__(self, ab, c, t, y):
        self.ab, self.c, self.t, self.y = ab, c, t, y
        self.models = self.losses = 0

    def model(self):
        self.models += 1
        return exp_residuals(self.ab, self.c, self.t, self.y)

    def loss(self):
        self.losses += 1
        with torch.no_grad():
            r = exp_residuals(self.ab, self.c, self.t, self.y)
        return (r * r).sum()


def _params():
    return torch.nn.Parameter(torch.tensor([1.0, 0.5], dtype=DT)), torch.nn.Parameter(torch.zeros(1, dtype=DT))


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_model_is_called_at_the_start_point_and_loss_at_every_trial_point(name):
    t, y = exp_fit_data()
    ab, c = _params()
    opt = OPTIMIZERS[name]([ab, c])
    closure = CountingResiduals(ab, c, t, y)
    trials = 0
    for _ in range(6):
        opt.step(closure)
        trials += opt.last_step_info().n_evals - 1
    assert closure.models == 6
    assert closure.losses == trials
    if opt.evaluates_trials:
        assert trials >= 6  # every step tested its trial point through loss(), never through model()
    else:
        assert trials == 0


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_a_plain_callable_takes_the_same_steps_as_the_closure_object(name):
    t, y = exp_fit_data()
    ab, c = _params()
    opt = OPTIMIZERS[name]([ab, c])
    closure = CountingResiduals(ab, c, t, y)
    for _ in range(6):
        opt.step(closure)
    with_object = torch.cat([ab.detach(), c.detach()])
    ab2, c2 = _params()
    plain = OPTIMIZERS[name]([ab2, c2])
    calls = []
    for _ in range(6):
        plain.step(lambda: (calls.append(1), exp_residuals(ab2, c2, t, y))[1])
    assert torch.equal(torch.cat([ab2.detach(), c2.detach()]), with_object)  # bit for bit
    assert len(calls) == closure.models + closure.losses  # the full evaluation everywhere
    assert not torch.equal(with_object, torch.tensor([1.0, 0.5, 0.0], dtype=DT))  # it moved


class BatchedModel(ModelClosure):
    def __init__(self, ab, c, t, y, bad_loss):
        self.ab, self.c, self.t, self.y, self.bad_loss = ab, c, t, y, bad_loss

    def model(self):
        return exp_model(self.ab, self.c, self.t, self.y)

    def loss(self):
        return self.bad_loss(exp_model(self.ab, self.c, self.t, self.y).loss)


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_a_plain_batched_model_callable_takes_the_same_steps_as_the_closure_object(name):
    t, y = exp_fit_data(batch=3)
    runs = []
    for use_object in (True, False):
        ab = torch.nn.Parameter(torch.tensor([[1.0, 0.5]] * 3, dtype=DT))
        c = torch.nn.Parameter(torch.zeros(3, 1, dtype=DT))
        opt = OPTIMIZERS[name]([ab, c])
        closure = BatchedModel(ab, c, t, y, lambda loss: loss) if use_object else (lambda: exp_model(ab, c, t, y))
        losses = [opt.step(closure) for _ in range(5)]
        runs.append((torch.cat([ab.detach(), c.detach()], -1), torch.stack(losses)))
    assert runs[0][1].shape == (5, 3)
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])
    assert not torch.equal(runs[0][0][:, 2], torch.zeros(3, dtype=DT))  # it moved


@pytest.mark.parametrize(
    ("bad_loss", "found"),
    [
        (lambda loss: loss.sum(), r"shape \(3,\).*got shape \(\)"),
        (lambda loss: loss[:2], r"shape \(3,\).*got shape \(2,\)"),
        (lambda loss: loss[:, None], r"shape \(3,\).*got shape \(3, 1\)"),
        (lambda loss: loss.tolist(), r"a tensor of shape \(3,\), got list"),
    ],
)
def test_a_loss_of_the_wrong_shape_is_a_value_error_naming_the_method(bad_loss, found):
    t, y = exp_fit_data(batch=3)
    ab = torch.nn.Parameter(torch.tensor([[1.0, 0.5]] * 3, dtype=DT))
    c = torch.nn.Parameter(torch.zeros(3, 1, dtype=DT))
    opt = OPTIMIZERS["ALM"]([ab, c])
    with pytest.raises(ValueError, match=r"BatchedModel\.loss\(\) at the trial point must return.*" + found):
        opt.step(BatchedModel(ab, c, t, y, bad_loss))
    assert torch.equal(ab.detach(), torch.tensor([[1.0, 0.5]] * 3, dtype=DT))  # left at the start point
    assert torch.equal(c.detach(), torch.zeros(3, 1, dtype=DT))


def test_an_unbatched_loss_must_be_a_scalar():
    t, y = exp_fit_data()
    ab, c = _params()

    class Wrong(CountingResiduals):
        def loss(self):
            return super().loss().reshape(1, 1)

    with pytest.raises(ValueError, match=r"Wrong\.loss\(\) at the trial point must return .* shape \(\).*\(1, 1\)"):
        LS([ab, c]).step(Wrong(ab, c, t, y))
    assert torch.equal(ab.detach(), torch.tensor([1.0, 0.5], dtype=DT))


def test_a_stopped_optimizer_reads_loss_once_and_checks_it_too():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    target = torch.tensor([1.0, -2.0], dtype=DT)
    counts = {"model": 0, "loss": 0}

    class Linear(ModelClosure):
        def model(self):
            counts["model"] += 1
            return x - target

        def loss(self):
            counts["loss"] += 1
            return ((x.detach() - target) ** 2).sum() if counts["loss"] < 100 else torch.zeros(2)

    opt = OPTIMIZERS["ALM"]([x])
    for _ in range(20):
        opt.step(Linear())
        if opt.last_step_info().status != "running":
            break
    assert opt.last_step_info().status == "converged"
    models = counts["model"]
    loss_calls = counts["loss"]
    opt.step(Linear())
    assert counts == {"model": models, "loss": loss_calls + 1}  # no model, one loss
    counts["loss"] = 100
    with pytest.raises(ValueError, match=r"Linear\.loss\(\) after every problem stopped must return .*\(\)"):
        opt.step(Linear())


def test_weights_or_robust_with_a_residual_closure_object_are_refused():
    t, y = exp_fit_data()
    ab, c = _params()
    for options in ({"robust": "huber"}, {"weights": torch.ones(20, dtype=DT)}):
        opt = LS([ab, c], **options)
        with pytest.raises(ValueError, match=r"'weights' and 'robust' act on residuals.*CountingResiduals\.loss\(\)"):
            opt.step(CountingResiduals(ab, c, t, y))
        opt.step(lambda: exp_residuals(ab, c, t, y))  # a plain callable takes them


def test_a_model_closure_returning_a_quadratic_model_reads_its_loss_at_the_trial_point():
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))

    class Parabola(ModelClosure):
        def model(self):
            v = x.item()
            return QuadraticModel(
                torch.tensor(1 - v + v * v, dtype=DT),
                torch.tensor([-1.0 + 2 * v], dtype=DT),
                torch.tensor([[1.0]], dtype=DT),
            )

        def loss(self):
            trials.append(x.item())
            return self.model().loss

    trials = []
    opt = LS([x])
    opt.step(Parabola())
    # L = 1 − x + x², g = −1, G = 1 at x = 0: the full step ε = 0.5 is the minimum, tested once through loss()
    assert trials == [0.5] and x.item() == 0.5 and opt.last_step_info().accepted
