import pytest
import torch

from difftune_torch.rollout import DiscretePlant, ODEPlant, rollout
from difftune_torch.sensitivity import LocalJacobians, propagate_sensitivities

from .dubins_setup import dubins_problem


def _evaluate(model, controller, plant, times, reference, x0, loss, theta, **kwargs):
    controller.set_gains_vector(theta)
    run = rollout(plant, controller, reference, x0, times)
    return propagate_sensitivities(model, controller, run.states, run.reference, times, loss, **kwargs)


def _central_differences(evaluate, theta, step):
    grad = torch.zeros_like(theta)
    for i in range(theta.numel()):
        e = torch.zeros_like(theta)
        e[i] = step
        grad[i] = (evaluate(theta + e).loss.sum() - evaluate(theta - e).loss.sum()) / (2 * step)
    return grad


@pytest.mark.parametrize("control_weight", [0.0, 1e-3])
@pytest.mark.parametrize("theta", [[5.0, 5.0, 5.0, 5.0], [12.0, 3.0, 8.0, 1.5]])
def test_gradient_matches_central_differences_of_discrete_rollout(control_weight, theta):
    # On the discrete model the sensitivities are exact, so only truncation and
    # round-off of the differences remain: h = 1e-5 leaves O(h²)≈1e-10 relative error.
    model, controller, times, reference, x0, loss = dubins_problem(control_weight)
    plant = DiscretePlant(model)
    theta = torch.tensor(theta)

    def evaluate(th):
        return _evaluate(model, controller, plant, times, reference, x0, loss, th)

    sens = evaluate(theta)
    fd = _central_differences(evaluate, theta, 1e-5)
    rel = ((sens.grad[0] - fd).norm() / fd.norm()).item()
    assert rel <= 1e-6, (sens.grad, fd)


def test_gradient_on_states_from_another_plant_matches_that_plants_differences():
    # The ODE plant (RK4) is not the Euler model the Jacobians come from; the
    # gradient taken along its states is an approximation that should agree to O(dt).
    model, controller, times, reference, x0, loss = dubins_problem()
    plant = ODEPlant(model, method="rk4")
    theta = torch.tensor([5.0, 5.0, 5.0, 5.0])

    def evaluate(th):
        return _evaluate(model, controller, plant, times, reference, x0, loss, th)

    sens = evaluate(theta)
    fd = _central_differences(evaluate, theta, 1e-5)
    rel = ((sens.grad[0] - fd).norm() / fd.norm()).item()
    assert rel < 0.05, (sens.grad, fd)


def test_gram_is_symmetric_psd_and_matches_kept_sensitivities():
    model, controller, times, reference, x0, loss = dubins_problem(control_weight=1e-3)
    plant = DiscretePlant(model)
    run = rollout(plant, controller, reference, x0, times)
    sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss, keep_sensitivities=True)
    G, g = sens.gram[0], sens.grad[0]
    assert torch.allclose(G, G.T, rtol=0, atol=1e-12 * G.abs().max())
    assert torch.linalg.eigvalsh(G).min() >= -1e-10 * G.abs().max()

    S = sens.state_sensitivities[0]  # (N, n, p)
    D = sens.control_sensitivities[0]  # (N-1, m, p)
    assert S.shape == (times.numel(), 5, 4) and D.shape == (times.numel() - 1, 2, 4)
    assert torch.count_nonzero(S[0]) == 0
    lam = loss.control_weight
    slow = sum((S[k, :2] @ g).square().sum() for k in range(S.shape[0]))
    slow = slow + lam * sum((D[k] @ g).square().sum() for k in range(D.shape[0]))
    assert torch.allclose(g @ G @ g, slow, rtol=1e-10)

    # And g = 2 Σ J_kᵀ r_k computed the slow way.
    r_x = run.states[0, :, :2] - run.reference["state"][0, :, :2]
    controls = run.controls[0]
    slow_g = 2 * torch.einsum("ki,kip->p", r_x, S[:, :2]) + 2 * lam * torch.einsum("ki,kip->p", controls, D)
    assert torch.allclose(g, slow_g, rtol=1e-10)


def test_chunking_does_not_change_the_result():
    model, controller, times, reference, x0, loss = dubins_problem(control_weight=1e-3)
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    whole = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    chunked = propagate_sensitivities(model, controller, run.states, run.reference, times, loss, chunk_size=37)
    for a, b in [(whole.loss, chunked.loss), (whole.grad, chunked.grad), (whole.gram, chunked.gram)]:
        assert torch.allclose(a, b, rtol=1e-12, atol=0)


def test_accepts_given_states_and_marks_blown_up_trials():
    model, controller, times, reference, x0, loss = dubins_problem()
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    states = run.states.expand(3, -1, -1).clone()
    states[1, 100:, 0] = float("nan")
    states[2, 200:, 3] = 1e12
    sens = propagate_sensitivities(model, controller, states, reference, times, loss)
    assert sens.diverged.tolist() == [False, True, True]
    assert torch.isinf(sens.loss[1:]).all() and torch.isfinite(sens.loss[0])
    assert torch.isfinite(sens.grad).all() and torch.isfinite(sens.gram).all()


def test_rejects_malformed_inputs_with_clear_messages():
    model, controller, times, reference, x0, loss = dubins_problem()
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    with pytest.raises(ValueError, match="states must be"):
        propagate_sensitivities(model, controller, run.states[0], reference, times, loss)
    with pytest.raises(ValueError, match="times must be"):
        propagate_sensitivities(model, controller, run.states, reference, times[:-1], loss)
    with pytest.raises(ValueError, match="state weights"):
        from difftune_torch.loss import TrackingLoss

        propagate_sensitivities(model, controller, run.states, reference, times, TrackingLoss([1.0, 1.0]))


def test_compiled_local_jacobians_match_eager_with_padded_blocks():
    # 60 samples in blocks of 16: three full blocks and a padded one of 12 rows.
    model, controller, times, reference, _, loss = dubins_problem(duration=0.6)
    controller.batch_gains(2)
    controller.set_gains_vector(torch.tensor([[5.0, 5.0, 5.0, 5.0], [8.0, 2.0, 4.0, 6.0]]))
    run = rollout(ODEPlant(model), controller, reference, torch.zeros(2, 5), times)
    eager = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    compiled_jacobians = LocalJacobians(model, controller, compile=True, block_rows=16)
    got = propagate_sensitivities(
        model, controller, run.states, run.reference, times, loss, jacobians=compiled_jacobians, chunk_size=30
    )
    torch.testing.assert_close(got.grad, eager.grad, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(got.gram, eager.gram, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(got.loss, eager.loss, rtol=1e-14, atol=0)
    assert len(compiled_jacobians._compiled) == 1  # the padded block reused the compiled shape
    # new gains are inputs of the graph, not constants
    controller.set_gains_vector(torch.tensor([[6.0, 4.0, 5.0, 3.0], [7.0, 7.0, 2.0, 5.0]]))
    again = propagate_sensitivities(
        model, controller, run.states, run.reference, times, loss, jacobians=compiled_jacobians
    )
    want = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    torch.testing.assert_close(again.grad, want.grad, rtol=1e-12, atol=1e-14)


def test_compiled_recursion_matches_eager_for_one_trial_over_several_chunks():
    # batch 1 (size-1 strides) and a short padded last chunk: 49 steps in chunks of 20
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.5, control_weight=1e-3)
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    eager = propagate_sensitivities(
        model, controller, run.states, run.reference, times, loss, chunk_size=20, keep_sensitivities=True
    )
    got = propagate_sensitivities(
        model,
        controller,
        run.states,
        run.reference,
        times,
        loss,
        chunk_size=20,
        keep_sensitivities=True,
        jacobians=LocalJacobians(model, controller, compile=True),
    )
    torch.testing.assert_close(got.state_sensitivities, eager.state_sensitivities, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(got.grad, eager.grad, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(got.gram, eager.gram, rtol=1e-12, atol=1e-14)


def test_jacobians_for_another_controller_are_refused():
    model, controller, times, reference, x0, loss = dubins_problem(duration=0.1)
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    other = LocalJacobians(model, type(controller)())
    with pytest.raises(ValueError, match="another system or controller"):
        propagate_sensitivities(model, controller, run.states, run.reference, times, loss, jacobians=other)
    with pytest.raises(ValueError, match="block_rows"):
        LocalJacobians(model, controller, compile=True, block_rows=0)


def test_small_matrix_products_are_rewritten_as_pointwise_sums_and_large_ones_kept():
    from torch.fx.experimental.proxy_tensor import make_fx

    from difftune_torch.sensitivity import _small_matmuls_as_sums

    def products(a, b, big):
        return a @ b, torch.bmm(a.transpose(1, 2), b), big @ big

    a, b, big = torch.randn(7, 3, 3), torch.randn(7, 3, 3), torch.randn(2, 20, 20)
    graph = _small_matmuls_as_sums(make_fx(products)(a, b, big))
    bmms = [n for n in graph.graph.nodes if n.target is torch.ops.aten.bmm.default]
    assert len(bmms) == 1 and bmms[0].meta["val"].shape == (2, 20, 20)
    for got, want in zip(graph(a, b, big), products(a, b, big)):
        torch.testing.assert_close(got, want, rtol=1e-14, atol=1e-14)


def test_gram_in_its_own_metric_is_the_weighted_sum_of_the_kept_sensitivities():
    # G = Σ_k S_kᵀ W_G S_k + λ_G Σ_k D_kᵀ D_k, while L and g keep the loss's weights.
    from difftune_torch.loss import TrackingLoss

    model, controller, times, reference, x0, loss = dubins_problem(control_weight=1e-3, duration=2.0)
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    w_gram = torch.tensor([1.0, 2.0, 0.5, 0.3, 0.1], dtype=torch.float64)
    metric = TrackingLoss([1.0, 1.0, 0.0, 0.0, 0.0], 1e-3, gram_state_weights=w_gram.tolist(), gram_control_weight=0.2)
    base = propagate_sensitivities(
        model, controller, run.states, run.reference, times, loss, keep_sensitivities=True, chunk_size=50
    )
    other = propagate_sensitivities(model, controller, run.states, run.reference, times, metric, chunk_size=50)
    S, D = base.state_sensitivities[0], base.control_sensitivities[0]
    want = torch.einsum("kip,i,kiq->pq", S, w_gram, S) + 0.2 * torch.einsum("kip,kiq->pq", D, D)
    torch.testing.assert_close(other.gram[0], want, rtol=1e-11, atol=0)
    assert torch.equal(other.loss, base.loss) and torch.equal(other.grad, base.grad)
    assert not torch.allclose(other.gram, base.gram)


def test_gram_metric_equal_to_the_loss_weights_gives_the_default_gram_bit_for_bit():
    from difftune_torch.loss import TrackingLoss

    model, controller, times, reference, x0, loss = dubins_problem(control_weight=1e-3, duration=2.0)
    run = rollout(ODEPlant(model), controller, reference, x0, times)
    same = TrackingLoss(
        [1.0, 1.0, 0.0, 0.0, 0.0], 1e-3, gram_state_weights=[1.0, 1.0, 0.0, 0.0, 0.0], gram_control_weight=1e-3
    )
    assert not loss.separate_gram and same.separate_gram
    default = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    explicit = propagate_sensitivities(model, controller, run.states, run.reference, times, same)
    for name in ("loss", "grad", "gram"):
        assert torch.equal(getattr(default, name), getattr(explicit, name)), name


def test_gram_metric_weights_are_checked():
    from difftune_torch.loss import TrackingLoss

    with pytest.raises(ValueError, match="gram_state_weights has 2 entries"):
        TrackingLoss([1.0, 1.0, 0.0], gram_state_weights=[1.0, 1.0])
    with pytest.raises(ValueError, match="gram_state_weights must be finite"):
        TrackingLoss([1.0, 1.0, 0.0], gram_state_weights=[1.0, -1.0, 0.0])
    with pytest.raises(ValueError, match="gram_control_weight"):
        TrackingLoss([1.0], gram_control_weight=-1.0)
    with pytest.raises(ValueError, match="weights nothing"):
        TrackingLoss([1.0], gram_state_weights=[0.0])


def test_the_gram_metric_comes_from_the_experiment_config():
    from difftune_torch import compose as make_cfg
    from difftune_torch.builder import build_experiment

    default = build_experiment(make_cfg("experiment.duration=0.5"))
    assert default.loss.gram_state_weights is None and default.loss.gram_control_weight is None
    assert not default.loss.separate_gram
    cfg = make_cfg(
        "experiment.duration=0.5",
        "experiment.loss.gram_state_weights=[1,1,0.1,0.1,0.1]",
        "experiment.loss.gram_control_weight=0.01",
    )
    loss = build_experiment(cfg).loss
    assert loss.gram_state_weights == [1.0, 1.0, 0.1, 0.1, 0.1] and loss.gram_control_weight == 0.01
    index, root = loss.gram_indices(5)
    assert index.tolist() == [0, 1, 2, 3, 4] and root[2].item() == pytest.approx(0.1**0.5)
    with pytest.raises(ValueError, match="experiment.loss.*gram_state_weights has 2 entries"):
        build_experiment(make_cfg("experiment.duration=0.5", "experiment.loss.gram_state_weights=[1,1]"))


@pytest.mark.parametrize("control_weight", [0.0, 1e-3])
def test_the_square_root_form_gives_the_gram_and_the_gradient_to_round_off(control_weight):
    model, controller, times, reference, x0, loss = dubins_problem(control_weight=control_weight, duration=2.0)
    controller.batch_gains(2)
    controller.set_gains_vector(torch.tensor([[5.0, 5.0, 5.0, 5.0], [9.0, 4.0, 6.0, 3.0]]))
    run = rollout(DiscretePlant(model), controller, reference, x0.expand(2, -1), times)
    sens = propagate_sensitivities(model, controller, run.states, run.reference, times, loss, chunk_size=37)
    R, qtr = sens.factor, sens.qtr
    assert R.shape == (2, 4, 4) and qtr.shape == (2, 4)
    assert torch.equal(R, R.triu())
    scale = sens.gram.abs().amax(dim=(1, 2), keepdim=True)
    torch.testing.assert_close(R.transpose(1, 2) @ R, sens.gram, rtol=0, atol=1e-13 * scale.max().item())
    torch.testing.assert_close(
        2 * (R.transpose(1, 2) @ qtr.unsqueeze(-1)).squeeze(-1),
        sens.grad,
        rtol=1e-10,
        atol=1e-13 * sens.grad.abs().max().item(),
    )
    # the factor does not depend on the chunking (up to the signs of R's rows)
    whole = propagate_sensitivities(model, controller, run.states, run.reference, times, loss)
    torch.testing.assert_close(whole.factor.abs(), R.abs(), rtol=1e-9, atol=1e-12 * R.abs().max().item())
    # the per-trial model carries the factor; the summed one is the QR of the stacked trials' R
    assert sens.quadratic_model(per_trial=True).factor is R
    total = sens.quadratic_model(per_trial=False)
    torch.testing.assert_close(
        total.factor.T @ total.factor, sens.gram.sum(0), rtol=0, atol=1e-13 * sens.gram.sum(0).abs().max().item()
    )
    torch.testing.assert_close(
        2 * total.factor.T @ total.qtr, sens.grad.sum(0), rtol=1e-10, atol=1e-13 * sens.grad.abs().max().item()
    )
    plain = propagate_sensitivities(
        model, controller, run.states, run.reference, times, loss, chunk_size=37, square_root=False
    )
    assert plain.factor is None and torch.equal(plain.gram, sens.gram) and torch.equal(plain.grad, sens.grad)


def test_a_gram_metric_apart_from_the_loss_has_its_own_factor_and_no_qtr():
    from difftune_torch.loss import TrackingLoss

    model, controller, times, reference, x0, loss = dubins_problem(duration=1.0)
    metric = TrackingLoss(
        [1.0, 1.0, 0.0, 0.0, 0.0], gram_state_weights=[1.0, 1.0, 0.5, 0.5, 0.5], gram_control_weight=0.1
    )
    run = rollout(DiscretePlant(model), controller, reference, x0, times)
    sens = propagate_sensitivities(model, controller, run.states, run.reference, times, metric)
    assert sens.qtr is None
    torch.testing.assert_close(
        sens.factor[0].T @ sens.factor[0], sens.gram[0], rtol=0, atol=1e-13 * sens.gram.abs().max().item()
    )
