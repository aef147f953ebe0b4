"""Options of the Levenberg-Marquardt family: Moré's scaling and the dogleg trust region."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim import (
    ALM,
    LM,
    QuadraticModel,
    dogleg_step,
    solve_least_squares,
)
from tests.optim.helpers import DT
from tests.optim.problems import PROBLEMS


def _solve(problem, **kw):
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x], **kw)  # default tolerances
    for _ in range(300):
        opt.step(lambda: problem.residuals(x))
        if opt.last_step_info().status != "running":
            break
    return float((problem.residuals(x.detach()) ** 2).sum()), opt


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"scaling": True},
        {"trust_region": False, "scaling": "auto"},
        {"trust_region": False, "scaling": True},
        {"dogleg": True, "scaling": False},
        {"dogleg": True, "scaling": True},
        {"trust_region": "minpack", "scaling": True},
        {"trust_region": "minpack", "scaling": False},
    ],
    ids=[
        "default",
        "trf-more",
        "damping",
        "damping-more",
        "dogleg",
        "dogleg-more",
        "trust-region",
        "trust-region-unscaled",
    ],
)
@pytest.mark.parametrize("problem", PROBLEMS, ids=[p.name for p in PROBLEMS])
def test_options_reach_the_published_minima(problem, kw):
    f, opt = _solve(problem, **kw)
    assert opt.last_step_info().status == "converged"
    if problem.f_star == 0:
        assert f < 1e-14
    else:
        assert f == pytest.approx(problem.f_star, rel=1e-5)


@pytest.mark.parametrize(
    "cls,kw",
    [
        (LM, {"damping": 0.5}),
        (ALM, {}),
        (ALM, {"trust_region": False}),
        (ALM, {"dogleg": True}),
        (ALM, {"trust_region": "minpack"}),
    ],
)
def test_more_scaling_makes_the_steps_invariant_to_rescaling_the_parameters(cls, kw):
    # r(x) on x and on u = c ∘ x: with D = diag(G) the iterates map onto each other, x = u / c
    problem = PROBLEMS[3]  # box3d
    c = torch.tensor([1e-2, 10.0, 3.0], dtype=DT)
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    u = torch.nn.Parameter(x.detach() * c)
    ox, ou = cls([x], scaling=True, **kw), cls([u], scaling=True, **kw)
    for _ in range(5):
        ox.step(lambda: problem.residuals(x))
        ou.step(lambda: problem.residuals(u / c))
    torch.testing.assert_close(u.detach() / c, x.detach(), rtol=1e-9, atol=1e-12)


def test_dogleg_step_pieces():
    G = torch.tensor([[4.0, 1.0], [1.0, 3.0]], dtype=DT)
    g = torch.tensor([2.0, -1.0], dtype=DT)
    model = QuadraticModel(torch.tensor([5.0], dtype=DT), g[None], G[None])
    gn = solve_least_squares(model)[0]
    cauchy = -(g @ g) / (2 * g @ G @ g) * g
    torch.testing.assert_close(dogleg_step(model, torch.tensor([10.0], dtype=DT))[0], gn)  # inside: GN
    tiny = torch.tensor([0.1 * cauchy.norm().item()], dtype=DT)
    torch.testing.assert_close(dogleg_step(model, tiny)[0], cauchy * 0.1)  # Cauchy step cut to the radius
    mid = torch.tensor([0.5 * (cauchy.norm() + gn.norm()).item()], dtype=DT)
    s = dogleg_step(model, mid)[0]
    assert s.norm().item() == pytest.approx(mid.item(), rel=1e-12)
    t = ((s - cauchy) @ (gn - cauchy)) / ((gn - cauchy) @ (gn - cauchy))  # on the segment Cauchy → GN
    torch.testing.assert_close(s, cauchy + t * (gn - cauchy))
    assert 0 < t < 1


def test_dogleg_keeps_its_steps_in_the_radius_and_adapts_it():
    problem = PROBLEMS[0]
    x = torch.nn.Parameter(torch.tensor(problem.x0, dtype=DT))
    opt = ALM([x], dogleg=True)
    radii = []
    for _ in range(8):
        before = x.detach().clone()
        radius = opt.state[x]["radius"].clone() if opt.state.get(x) else None
        opt.step(lambda: problem.residuals(x))
        if radius is not None:
            assert (x.detach() - before).norm() <= radius[0] * (1 + 1e-12) or opt.last_step_info().n_evals > 2
        radii.append(float(opt.state[x]["radius"][0]))
    assert len(set(radii)) > 1


def test_scaling_is_refused_matrix_free():
    x = torch.nn.Parameter(torch.ones(3, dtype=DT))
    opt = ALM([x], scaling=True)
    opt.jacobian_limit = 0
    with pytest.raises(ValueError, match="scaling=True needs diag"):
        opt.step(lambda: torch.sin(x) - 0.5)


def test_compute_step_runs_once_per_trial_when_a_bound_pins_a_component():
    # G couples the components so that the GN step pushes component 0 (on its bound, gradient
    # inward) outward: the base pins it before asking the leaf, which is called once
    from difftune_torch.optim import GN

    class Counting(GN):
        calls = 0

        def compute_step(self, model, state):
            Counting.calls += 1
            return super().compute_step(model, state)

    G = torch.tensor([[1.0, 0.9], [0.9, 1.0]], dtype=DT)
    g = torch.tensor([-0.1, -2.0], dtype=DT)  # inward for component 0, whose GN step is outward
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    opt = Counting([{"params": [x], "lower": torch.tensor([0.0, -10.0], dtype=DT)}], safeguard=False)  # one trial
    opt.step(lambda: QuadraticModel(torch.tensor(5.0, dtype=DT), g, G))
    assert Counting.calls == 1
    assert x[0].item() == 0.0 and x[1].item() == pytest.approx(1.0)  # the free component's GN step: −½ g₁/G₁₁


def test_alm_calls_compute_step_once_per_evaluated_trial_on_a_bound():
    """ALM with several trials per step, a component on its bound pushed outward by the Gauss-Newton step
    although its gradient is inward: one compute_step per trial (closure calls minus the start-point
    evaluation), every step, and the component stays on its bound."""

    class Counting(ALM):
        def compute_step(self, model, state):
            self.calls += 1
            return super().compute_step(model, state)

    x = torch.nn.Parameter(torch.tensor([0.0, -3.0], dtype=DT))
    # the gain-ratio damping (its τ), the library's default before the trust region
    opt = Counting(
        [{"params": [x], "lower": torch.tensor([0.0, -10.0], dtype=DT)}], tau=1e-8, trust_region=False, scaling="auto"
    )

    def residual():  # the linear part couples the components as G = [[1, .9], [.9, 1]] does above
        return torch.stack(
            [x[0] + 0.9 * x[1] - 0.05, 0.43589 * x[1] - 2.19093, 5.0 * (torch.exp(x[1]) - 3.0) + x[0] ** 2]
        )

    evals = []
    for _ in range(10):
        opt.calls = 0
        opt.step(residual)
        info = opt.last_step_info()
        evals.append(info.n_evals)
        assert opt.calls == info.n_evals - 1, info
        assert x[0].item() == 0.0
    assert evals[0] >= 5  # the first step needed several trials
    assert info.status == "converged"


def _alm_run(steps=5, jacobian_limit=None, **options):
    x = torch.nn.Parameter(torch.tensor([0.5, 30.0, -2.0], dtype=DT))
    opt = ALM([x], **{"trust_region": False, **options})  # the gain-ratio damping
    if jacobian_limit is not None:
        opt.jacobian_limit = jacobian_limit
    t = torch.linspace(0.0, 1.0, 7, dtype=DT)
    for _ in range(steps):
        opt.step(lambda: x[0] * torch.exp(-x[1] * t / 40.0) + x[2] * t**2 - torch.cos(t))
    return x.detach().clone(), opt


def test_alm_scaling_auto_scales_where_diag_g_is_at_hand_and_not_matrix_free():
    auto, opt = _alm_run(scaling="auto")
    assert ALM([torch.nn.Parameter(torch.zeros(1, dtype=DT))]).defaults["scaling"] is False  # the default
    torch.testing.assert_close(auto, _alm_run(scaling=True)[0], rtol=0, atol=0)
    assert not torch.equal(auto, _alm_run(scaling=False)[0])
    # matrix-free there is no diag(G): "auto" leaves the model unscaled (True refuses it, tested above)
    free, opt = _alm_run(jacobian_limit=0, scaling="auto")
    assert "scale_diag" not in opt.state[opt.param_groups[0]["params"][0]]
    torch.testing.assert_close(free, _alm_run(jacobian_limit=0, scaling=False)[0], rtol=1e-9, atol=1e-12)


def test_alm_scaling_option_is_validated():
    x = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    with pytest.raises(ValueError, match="'scaling' must be True, False or 'auto'"):
        ALM([x], scaling="jac")
