"""GaussNewton(safeguard=True): the Gauss-Newton step halved while the loss rises or is not finite."""

from __future__ import annotations

import math

import pytest
import torch

from difftune_torch.optim import GN, NonFiniteLossError, QuadraticModel
from difftune_torch.optim.problem_sets import nist_problems
from tests.optim.helpers import DT


def test_a_rising_step_is_halved_until_the_loss_falls():
    # r = atan(x) from x = 2: the full step −atan(2)(1 + 2²) lands at x ≈ −3.54, where |atan| is larger;
    # half of it lands at x ≈ −0.77, where it is smaller
    full = -5.0 * math.atan(2.0)
    x = torch.nn.Parameter(torch.tensor([2.0], dtype=DT))
    opt = GN([x], safeguard=True)
    opt.step(lambda: torch.atan(x))
    info = opt.last_step_info()
    assert info.decision == "accepted" and info.n_evals == 3  # start point, full step (rejected), half step
    assert x.item() == pytest.approx(2.0 + 0.5 * full, rel=1e-12)
    assert info.actual_reduction > 0
    assert opt.state[x]["next_fraction"].item() == 1.0  # the next step starts from twice the accepted ½

    plain = torch.nn.Parameter(torch.tensor([2.0], dtype=DT))
    paper = GN([plain])
    paper.step(lambda: torch.atan(plain))
    assert plain.item() == pytest.approx(2.0 + full, rel=1e-12)  # the paper's variant takes the full step
    assert abs(math.atan(plain.item())) > math.atan(2.0)


def test_the_safeguarded_step_never_raises_the_loss_where_the_full_step_leaves_the_finite_region():
    """BoxBOD from NIST's first start: the full Gauss-Newton step overflows the exponential."""
    problem = next(p for p in nist_problems(("BoxBOD",)) if p.start == "start 1")

    def run(**options):
        x = torch.tensor(problem.x0, dtype=DT, requires_grad=True)
        opt = GN([x], **options)
        losses = []
        for _ in range(20):
            losses.append(float(opt.step(lambda: problem.residual(x))))
            if opt.last_step_info().status != "running":
                break
        return losses, opt.last_step_info()

    with pytest.raises(NonFiniteLossError):
        run()
    losses, info = run(safeguard=True)
    assert all(b <= a for a, b in zip(losses, losses[1:])), losses
    assert losses[-1] < losses[0] and math.isfinite(losses[-1])
    assert info.status in ("running", "converged", "stalled")


def test_every_trial_failing_keeps_theta_and_reports_rejected():
    # a model whose predicted descent direction raises the true loss at every scale: the closure's loss is
    # its own, the model claims the opposite slope
    x = torch.nn.Parameter(torch.tensor([1.0], dtype=DT))
    opt = GN([x], safeguard=True, max_backtracks=3)

    def closure():  # the loss at a trial point is read from the model's own loss
        loss = (x.detach() ** 2).sum()
        return QuadraticModel(loss, torch.tensor([-2.0], dtype=DT), torch.tensor([[1.0]], dtype=DT))

    opt.step(closure)
    info = opt.last_step_info()
    assert info.decision == "rejected" and info.n_evals == 1 + 4
    assert x.item() == 1.0
    # the next step goes on below the last fraction tried (1/8), as LineSearch's warm start does
    assert opt.state[x]["next_fraction"].item() == 1.0 / 16


@pytest.mark.parametrize(
    ("options", "match"),
    [({"safeguard": 1}, "'safeguard' must be a bool"), ({"max_backtracks": -1}, "'max_backtracks'")],
)
def test_options_are_validated(options, match):
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    with pytest.raises(ValueError, match=match):
        GN([x], **options)


def test_batched_problems_keep_their_own_fractions():
    # two batched 1-D problems r = atan(x): from x = 2 the full step fails and the half step is taken; from
    # x = 0.5 the full step is taken at once. Each problem's next step starts from twice its own fraction.
    x = torch.nn.Parameter(torch.tensor([[2.0], [0.5]], dtype=DT))
    opt = GN([x], safeguard=True)

    def closure():
        with torch.enable_grad():
            r = torch.atan(x[:, 0])
        d = 1.0 / (1.0 + x.detach()[:, 0] ** 2)
        return QuadraticModel(r.detach() ** 2, (2.0 * r.detach() * d)[:, None], (d * d)[:, None, None])

    opt.step(closure)
    assert opt.last_step_info().decision == ("accepted", "accepted")
    assert opt.state[x]["next_fraction"].tolist() == [1.0, 1.0]
    x0 = 2.0 - 0.5 * 5.0 * math.atan(2.0)
    assert x[0, 0].item() == pytest.approx(x0, rel=1e-12)
    assert x[1, 0].item() == pytest.approx(0.5 - 1.25 * math.atan(0.5), rel=1e-12)
