"""Forward sensitivity propagation along seen states, with torch.func Jacobians.

For ``x_{k+1} = f(x_k, u_k)`` and ``u_k = h(x_k, ref_k, θ)``::

    S_{k+1} = (∇x f + ∇u f ∇x h) S_k + ∇u f ∇θ h,     S_0 = 0
    D_k     = ∇x h S_k + ∇θ h

where ``S_k = ∂x_k/∂θ`` and ``D_k = ∂u_k/∂θ``. The Jacobians are evaluated at the
states that were actually seen (simulated, estimated or logged), so the gradient
is defined even when no computational graph links them. With the residuals
``r = (√w ∘ (x_k − x_d,k), √λ u_k)`` and ``J = ∂r/∂θ``, the results are
``L = ‖r‖²``, ``g = 2 Jᵀ r`` and ``G = Jᵀ J``, accumulated chunk by chunk over
time so that memory does not grow with the horizon.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch.func import vmap
from torch.fx.experimental.proxy_tensor import make_fx

from . import _scan_loops
from .controllers.base import Controller
from .loss import TrackingLoss
from .optim.quadratic_model import QuadraticModel
from .rollout import diverged_trials, expand_reference
from .systems.base import System
from .trajectories.base import ReferenceSamples

#: Budget, in tensor elements, for the per-chunk Jacobians and sensitivities.
_CHUNK_ELEMENTS = 4_000_000

#: The model-trust diagnostic evaluates ``ρ(A_k)`` on about this many steps of a trajectory at most
#: (every ``⌊(N−1) / RADIUS_SAMPLES⌋``-th step; all of them for shorter runs): ``A_k`` varies slowly
#: with ``k``, and the eigenvalues cost more than the rest of the propagation on long horizons.
RADIUS_SAMPLES = 500

#: A spectral radius counts as above 1 when it exceeds ``1 + RADIUS_TOLERANCE``: marginal
#: eigenvalues (a free integrator, the rotation matrix's neutral directions) sit at 1 up to
#: round-off, and a double one splits by about the square root of the machine epsilon.
RADIUS_TOLERANCE = 1e-6


@dataclass
class Sensitivities:
    """Loss, gradient and Gram matrix of each of ``B`` trials.

    ``loss``, ``rmse`` ``(B,)``; ``grad`` ``(B, p)``; ``gram`` ``(B, p, p)``.
    A trial whose states blew up has ``loss = inf`` and zero ``grad`` and ``gram``
    (see ``diverged``). ``state_sensitivities`` ``(B, N, n, p)`` and
    ``control_sensitivities`` ``(B, N-1, m, p)`` are kept only on request.
    """

    loss: Tensor
    state_loss: Tensor
    rmse: Tensor
    grad: Tensor
    gram: Tensor
    diverged: Tensor
    state_sensitivities: Tensor | None = None
    control_sensitivities: Tensor | None = None
    #: ``(B,)``: the largest spectral radius of the closed-loop step Jacobians
    #: ``A_k = ∇x f + ∇u f ∇x h`` along the trial (NaN for a diverged trial; ``None`` when not computed).
    spectral_radius_max: Tensor | None = None
    #: ``(B,)``: the fraction of the trial's (evaluated) steps whose ``A_k`` has spectral radius above 1
    #: (by more than :data:`RADIUS_TOLERANCE`, which marginal eigenvalues reach by round-off).
    unstable_fraction: Tensor | None = None
    #: ``(B,)``: ``Σ_k log ρ(A_k)`` over those steps: the log of the growth that the locally
    #: unstable steps alone give the sensitivities (0 when there are none).
    unstable_growth: Tensor | None = None
    #: ``(B, p, p)``: the square-root form of ``gram``, upper triangular ``R`` with ``RᵀR = G``
    #: (the R of a QR of the stacked weighted Jacobian rows); ``None`` when not computed.
    factor: Tensor | None = None
    #: ``(B, p)``: ``Qᵀr`` with ``grad = 2 Rᵀ qtr`` (an exact Gauss-Newton model only).
    qtr: Tensor | None = None
    #: The model-trust verdict (:class:`~difftune_torch.diagnostics.ModelTrust`) of these sensitivities:
    #: which trials' model is locally unstable where the seen states stay bounded; ``None`` without
    #: spectral radii. :meth:`quadratic_model` marks those trials ``untrusted``.
    trust: Any = None

    def quadratic_model(self, per_trial: bool) -> QuadraticModel:
        """The local model for the optimizer: per trial (batched) or summed over trials.

        With :attr:`factor` the model carries the square-root form; summed over
        trials it is the QR of the trials' stacked ``R`` (and ``Qᵀr``).
        """
        untrusted = None if self.trust is None else self.trust.untrusted
        if per_trial:
            return QuadraticModel(self.loss, self.grad, self.gram, self.factor, self.qtr, untrusted)
        untrusted = None if untrusted is None else untrusted.any()
        if self.factor is None:
            return QuadraticModel(self.loss.sum(), self.grad.sum(0), self.gram.sum(0), untrusted=untrusted)
        factor, qtr = _stacked_qr(self.factor, self.qtr)
        return QuadraticModel(self.loss.sum(), self.grad.sum(0), self.gram.sum(0), factor, qtr, untrusted)


class LocalJacobians:
    """The local Jacobians of rows of samples: ``(x, ref, θ, dt) -> (u, ∇x h, ∇θ h, ∇x f, ∇u f)``.

    ``h``'s come from :meth:`Controller.control_jacobians
    <difftune_torch.controllers.base.Controller.control_jacobians>`: reverse mode by
    default (``h`` has few outputs, ``m``, and many inputs, ``n + p``), or the
    controller's own hand-derived ones. ``f``'s come from :meth:`System.step_jacobians
    <difftune_torch.systems.base.System.step_jacobians>`: forward mode by
    default (``f`` has about as many inputs, ``n + m``, as outputs, ``n``,
    and ``jacfwd`` pushes ``n + m`` tangents through one evaluation), or the system's
    own hand-derived ones. Both are vmapped over the rows.

    ``compile=True`` traces the vmapped Jacobians into a graph of plain ATen
    operations (:func:`~torch.fx.experimental.proxy_tensor.make_fx`, which
    unrolls the torch.func transforms) and compiles it with inductor for blocks
    of ``block_rows`` rows (a short last block is padded, so there is one
    compiled shape per dtype and device). The model's and the controller's
    attributes other than the gains are baked into the graph as constants:
    build a new ``LocalJacobians`` after changing them. The default
    ``block_rows`` was chosen with ``python -m benchmarks.compiled_paths``
    (the sensitivities call it on thousands of rows at a time). The one-time
    compilation is much shorter once inductor's on-disk cache is warm.
    """

    def __init__(self, system: System, controller: Controller, compile: bool = False, block_rows: int = 512) -> None:
        if block_rows < 1:
            raise ValueError(f"LocalJacobians: block_rows must be >= 1, got {block_rows}")
        self.block_rows = int(block_rows)
        self.system = system
        self.controller = controller
        self.compile = bool(compile)
        self._vmaps = {"jacobians": vmap(self._jacobians), "closed_loop": vmap(self._closed_loop)}
        self._compiled: dict[tuple, object] = {}

    def _jacobians(self, x, ref, theta, dt):
        u, dh_dx, dh_dtheta = self.controller.control_jacobians(x, ref, theta)
        df_dx, df_du = self.system.step_jacobians(x, u, dt)
        return u, dh_dx, dh_dtheta, df_dx, df_du

    def _closed_loop(self, x, ref, theta, dt):
        u, dh_dx, dh_dtheta, df_dx, df_du = self._jacobians(x, ref, theta, dt)
        return u, dh_dx, dh_dtheta, df_dx + df_du @ dh_dx, df_du @ dh_dtheta

    def __call__(self, x: Tensor, ref: ReferenceSamples, theta: Tensor, dt: Tensor) -> tuple[Tensor, ...]:
        """``x (R, n)``, ``ref`` entries ``(R, ...)``, ``theta (R, p)``, ``dt (R,)`` -> per-row Jacobians."""
        return self._rows("jacobians", x, ref, theta, dt)

    def closed_loop(self, x: Tensor, ref: ReferenceSamples, theta: Tensor, dt: Tensor) -> tuple[Tensor, ...]:
        """``(u, ∇x h, ∇θ h, A, F)`` of the rows: :meth:`__call__`'s first three and the recursion's
        ``A = ∇x f + ∇u f ∇x h`` ``(R, n, n)`` and ``F = ∇u f ∇θ h`` ``(R, n, p)``, in one pass (one
        compiled graph with ``compile=True``, so the products fuse with the Jacobians)."""
        return self._rows("closed_loop", x, ref, theta, dt)

    def _rows(self, what: str, x: Tensor, ref: ReferenceSamples, theta: Tensor, dt: Tensor) -> tuple[Tensor, ...]:
        if not self.compile:
            return self._vmaps[what](x, ref, theta, dt)
        rows = x.shape[0]
        pieces = []
        for start in range(0, rows, self.block_rows):
            stop = min(start + self.block_rows, rows)
            block = {key: value[start:stop] for key, value in ref.items()}
            pieces.append(self._compiled_block(what, x[start:stop], block, theta[start:stop], dt[start:stop]))
        if len(pieces) == 1:
            return pieces[0]
        return tuple(torch.cat(parts) for parts in zip(*pieces))

    def _compiled_block(
        self, what: str, x: Tensor, ref: ReferenceSamples, theta: Tensor, dt: Tensor
    ) -> tuple[Tensor, ...]:
        rows = x.shape[0]
        pad = self.block_rows - rows
        if pad:  # pad with copies of the last row (a valid sample, no NaN): one compiled shape

            def padded(t: Tensor) -> Tensor:
                return torch.cat([t, t[-1:].expand(pad, *t.shape[1:])])

            x, theta, dt = padded(x), padded(theta), padded(dt)
            ref = {key: padded(value) for key, value in ref.items()}
        inputs = (x.contiguous(), {k: v.contiguous() for k, v in ref.items()}, theta.contiguous(), dt.contiguous())
        key = (what, x.dtype, x.device, theta.shape[-1], tuple((k, v.shape[1:], v.dtype) for k, v in ref.items()))
        if key not in self._compiled:

            def vmapped(x, ref, theta, dt):  # a plain function: make_fx reads its signature
                return self._vmaps[what](x, ref, theta, dt)

            graph = _small_matmuls_as_sums(make_fx(vmapped)(*inputs))
            self._compiled[key] = torch.compile(graph, dynamic=False)
        out = self._compiled[key](*inputs)
        return tuple(t[:rows] for t in out) if pad else tuple(out)


def _small_matmuls_as_sums(graph: torch.fx.GraphModule, max_inner: int = 8) -> torch.fx.GraphModule:
    """Rewrite every batched product of small matrices (3×3 rotations, say) in ``graph`` as
    ``(a[..., :, :, None] * b[..., None, :, :]).sum(-2)``.

    Inductor leaves ``bmm`` to an external kernel, one call each; as pointwise work the
    products fuse with their neighbours (the quadrotor's Jacobians have 21 such products a
    row; ``python -m benchmarks.compiled_paths`` measures the effect).
    """
    aten = torch.ops.aten
    for node in list(graph.graph.nodes):
        if node.target is not aten.bmm.default:
            continue
        left, right = node.args
        left_shape, right_shape = left.meta["val"].shape, right.meta["val"].shape
        if left_shape[-1] > max_inner or left_shape[-2] * right_shape[-1] > max_inner * max_inner:
            continue
        with graph.graph.inserting_before(node):
            rows = graph.graph.call_function(aten.unsqueeze.default, (left, -1))
            columns = graph.graph.call_function(aten.unsqueeze.default, (right, -3))
            products = graph.graph.call_function(aten.mul.Tensor, (rows, columns))
            total = graph.graph.call_function(aten.sum.dim_IntList, (products, [-2]))
        node.replace_all_uses_with(total)
        graph.graph.erase_node(node)
    graph.recompile()
    return graph


def _qr_update(
    factor: Tensor, qtr: Tensor | None, jacobian_rows: list[Tensor], residual_rows: list[Tensor]
) -> tuple[Tensor, Tensor | None]:
    """``R``, ``Qᵀr`` ``(B, p, p)``, ``(B, p)`` of ``[R; rows]``, ``[Qᵀr; residuals]``: one Householder QR."""
    stacked = torch.cat([factor, *jacobian_rows], dim=1)
    q, r = torch.linalg.qr(stacked, mode="reduced")
    if qtr is None:
        return r, None
    residuals = torch.cat([qtr, *residual_rows], dim=1)
    return r, (q.transpose(1, 2) @ residuals.unsqueeze(-1)).squeeze(-1)


def _stacked_qr(factor: Tensor, qtr: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """The ``R`` (and ``Qᵀr``) of all trials together: a QR of their stacked ``R`` ``(B p, p)``."""
    p = factor.shape[-1]
    q, r = torch.linalg.qr(factor.reshape(-1, p), mode="reduced")
    return r, None if qtr is None else q.transpose(0, 1) @ qtr.reshape(-1)


def _spectral_radii(matrices: Tensor) -> Tensor:
    """``max |eig(A)|`` of every ``A`` in ``matrices (..., n, n)``; ``inf`` where ``A`` is not finite."""
    finite = torch.isfinite(matrices).flatten(-2).all(-1)
    safe = torch.where(finite[..., None, None], matrices, torch.zeros_like(matrices))
    radius = torch.linalg.eigvals(safe).abs().amax(-1).to(matrices.dtype)
    return torch.where(finite, radius, torch.full_like(radius, float("inf")))


def _recursion(S: Tensor, closed_loop: Tensor, forcing: Tensor, compile: bool, padded_length: int) -> Tensor:
    """``S_start .. S_end`` ``(B, T+1, n, p)`` of ``S_{k+1} = A_k S_k + F_k`` over one chunk.

    ``compile=True`` runs the recursion as one compiled ``scan`` (the loop in C++), each
    step a pointwise product and a sum over ``n`` that inductor fuses into one kernel (a
    ``bmm`` would be an external call per step), :func:`_unrolled_steps` steps per
    iteration; a chunk shorter than ``padded_length`` is padded with zero steps
    (discarded), so that every chunk has one compiled shape.
    """
    length = closed_loop.shape[1]
    if not compile or _scan_loops.scan is None:
        chunk = [S]
        for j in range(length):
            S = torch.baddbmm(forcing[:, j], closed_loop[:, j], S)
            chunk.append(S)
        return torch.stack(chunk, dim=1)
    unroll = _unrolled_steps(S.shape[0])
    padded = -(-padded_length // unroll) * unroll
    steps = (closed_loop.movedim(1, 0), forcing.movedim(1, 0))  # time-major, as scan runs
    if padded > length:
        steps = tuple(torch.cat([t, t.new_zeros(padded - length, *t.shape[1:])]) for t in steps)
    steps = tuple(t.unflatten(0, (padded // unroll, unroll)).contiguous() for t in steps)
    key = (tuple(S.shape), padded, unroll, S.dtype, S.device)
    if key not in _COMPILED_RECURSIONS:
        _COMPILED_RECURSIONS[key] = _scan_loops.compile_loop(_scanned_recursion)
    # scan wants the carry's strides to be the step's output's: a fresh contiguous copy
    start = S.clone(memory_format=torch.contiguous_format)
    later = _COMPILED_RECURSIONS[key](start, *steps).flatten(0, 1)  # (T', B, n, p)
    return torch.cat([S.unsqueeze(1), later[:length].movedim(0, 1)], dim=1)


def _unrolled_steps(batch: int) -> int:
    """Steps per iteration of the compiled recursion: 8 for one trial (a step is then too small to
    pay for the loop's own cost per iteration), fewer as the trials fill a step, 1 from 8 trials on."""
    return max(1, 8 // batch)


def _scanned_recursion(S: Tensor, closed_loop: Tensor, forcing: Tensor) -> Tensor:
    def step(S, inputs):
        A, F = inputs  # (unroll, B, n, n), (unroll, B, n, p)
        later = []
        for j in range(A.shape[0]):
            S = F[j] + (A[j].unsqueeze(-1) * S.unsqueeze(-3)).sum(-2)
            later.append(S)
        return S.clone(), torch.stack(later)  # scan forbids an output aliasing the carry

    _, later = _scan_loops.scan(step, S, (closed_loop, forcing))
    return later


#: One compiled recursion per (S shape, chunk length, dtype, device): no model constants inside.
_COMPILED_RECURSIONS: dict[tuple, object] = {}


def propagate_sensitivities(
    system: System,
    controller: Controller,
    states: Tensor,
    reference: ReferenceSamples,
    times: Tensor,
    loss: TrackingLoss,
    keep_sensitivities: bool = False,
    chunk_size: int | None = None,
    jacobians: LocalJacobians | None = None,
    spectral_radius: bool = True,
    square_root: bool = True,
    warn_untrusted: bool = True,
) -> Sensitivities:
    """Loss, RMSE, ``g`` and ``G`` of the tracking loss along the seen ``states (B, N, n)``.

    ``L`` and ``g`` use the loss's weights; ``G`` uses its Gram metric
    (:attr:`TrackingLoss.gram_state_weights`, ``gram_control_weight``; by
    default the loss's weights, the exact Gauss-Newton matrix).

    The controls are recomputed from the controller at the seen states with its
    current gains (shared ``(p,)`` or per trial ``(B, p)``). ``reference`` holds
    ``(N, ...)`` or ``(B, N, ...)`` entries at ``times (N,)``. ``chunk_size`` is
    the number of time steps whose Jacobians are held at once (default: as many
    as fit a fixed memory budget). ``jacobians`` reuses a :class:`LocalJacobians`
    (a compiled one, say) for ``system`` and ``controller``.

    With a robust loss (:attr:`TrackingLoss.robust`) the state rows of sample ``k``
    in ``r`` and ``J`` (and in the Gram metric's ``J``) are scaled by
    ``√ρ'(‖e_k‖²/s²)``: ``L`` is the robust loss, ``g`` its exact gradient and
    ``G`` the IRLS Gram matrix (and ``R``, ``Qᵀr`` their square-root form); the
    control rows and the RMSE are unchanged.

    ``square_root=True`` also delivers the square-root form of ``G``
    (:attr:`Sensitivities.factor` ``R``, :attr:`Sensitivities.qtr` ``Qᵀr``): a QR of
    the stacked weighted Jacobian rows, updated chunk by chunk (``R`` is the QR of
    ``[R; J_chunk]``, ``Qᵀr`` rotated with it), so memory does not grow with the
    horizon and ``RᵀR = G``, ``2Rᵀ(Qᵀr) = g`` to round-off. Solvers that use it
    never form ``G``, whose condition number is the square of ``J``'s. With a Gram
    metric apart from the loss, ``R`` is that metric's factor and ``Qᵀr`` is absent.

    ``spectral_radius=True`` also reports the model-trust diagnostic
    (:attr:`Sensitivities.spectral_radius_max`, :attr:`~Sensitivities.unstable_fraction`):
    the spectral radius ``max |eig(A_k)|`` of every closed-loop step Jacobian
    ``A_k`` the recursion multiplies by. Where it exceeds 1 the model's loop is
    locally unstable and ``S_k`` grows like its powers; if the seen states stay
    bounded there, the model and the loop disagree and ``g`` and ``G`` are not to
    be trusted (:func:`~difftune_torch.diagnostics.check_model_trust`). Its cost
    is one eigenvalue computation of an ``n × n`` matrix per evaluated step (on
    at most about :data:`RADIUS_SAMPLES` steps, evenly strided; the growth sums
    ``stride · log ρ`` over them). The verdict is :attr:`Sensitivities.trust`; where a
    trial is untrusted a :class:`~difftune_torch.diagnostics.ModelTrustWarning` is issued
    (``warn_untrusted=False``: not; the :class:`~difftune_torch.Tuner` warns once per run), and
    :meth:`Sensitivities.quadratic_model` marks the trial so that an optimizer does not report
    a convergence there.
    """
    reference = _checked_reference(system, controller, states, reference, times)
    batch, num_samples, state_dim = states.shape

    theta = controller.gains_vector().to(states)
    theta = theta.expand(batch, -1) if theta.ndim == 1 else theta
    p = theta.shape[-1]
    control_dim = system.control_dim

    diverged = diverged_trials(states)
    if diverged.any():
        states = torch.where(diverged[:, None, None], torch.zeros_like(states), states)

    rows, state_loss, robust_loss = _residual_rows(loss, states, reference["state"], state_dim)

    steps = num_samples - 1
    if chunk_size is None:
        per_step = batch * state_dim * (2 * state_dim + 3 * p + control_dim)
        chunk_size = max(1, min(steps, _CHUNK_ELEMENTS // max(per_step, 1)))
    if jacobians is None:
        jacobians = LocalJacobians(system, controller)
    elif jacobians.system is not system or jacobians.controller is not controller:
        raise ValueError("propagate_sensitivities: jacobians were built for another system or controller")
    dts = times.diff()

    sums = _zero_sums(states, p, keep_sensitivities, square_root, rows.separate_gram)
    stride = max(1, steps // RADIUS_SAMPLES)

    for start in range(0, steps, chunk_size):
        end = min(start + chunk_size, steps)
        length = end - start
        x = states[:, start:end].reshape(batch * length, state_dim)
        ref = {key: value[:, start:end].reshape(batch * length, *value.shape[2:]) for key, value in reference.items()}
        th = theta.unsqueeze(1).expand(batch, length, p).reshape(batch * length, p)
        dt = dts[start:end].unsqueeze(0).expand(batch, length).reshape(-1)
        local = jacobians.closed_loop(x, ref, th, dt)
        u, dh_dx, dh_dtheta, closed_loop, forcing = (t.reshape(batch, length, *t.shape[1:]) for t in local)
        if spectral_radius:
            _add_spectral_radii(sums, closed_loop, start, length, stride)
        chunk = _recursion(sums.S, closed_loop, forcing, jacobians.compile, min(chunk_size, steps))  # (B, T+1, n, p)
        sums.S = chunk[:, -1]
        _add_chunk(sums, rows, chunk, u, dh_dx, dh_dtheta, start, end, keep_sensitivities, square_root)

    sensitivities = _finished(sums, diverged, state_loss, robust_loss, num_samples, spectral_radius, keep_sensitivities)
    return _with_trust(sensitivities, system, warn_untrusted)


@dataclass
class _ResidualRows:
    """How the rows of ``r`` and ``J`` (and of the Gram metric's ``J``) are weighted and selected."""

    index: Tensor
    root_w: Tensor
    root_lambda: float
    separate_gram: bool
    gram_index: Tensor
    gram_root_w: Tensor
    gram_root_lambda: float
    errors: Tensor
    sample_root: Tensor | None
    #: ``(B, N, n, n)``: ``∂e/∂x`` of the loss's ``difference`` (``None`` for ``x − x_d``)
    error_jacobian: Tensor | None = None


@dataclass
class _Sums:
    """What :func:`propagate_sensitivities` accumulates over the chunks, and the last sensitivities ``S``."""

    S: Tensor
    grad: Tensor
    gram: Tensor
    control_loss: Tensor
    radius_max: Tensor
    radius_above: Tensor
    radius_growth: Tensor
    radius_count: int
    kept_states: list[Tensor] | None
    kept_controls: list[Tensor] | None
    factor: Tensor | None
    qtr: Tensor | None


def _checked_reference(
    system: System, controller: Controller, states: Tensor, reference: ReferenceSamples, times: Tensor
) -> ReferenceSamples:
    """The reference expanded to the trials of ``states``; a ``ValueError`` for inconsistent shapes."""
    if states.ndim != 3:
        raise ValueError(f"states must be (B, N, n), got shape {tuple(states.shape)}")
    batch, num_samples, state_dim = states.shape
    if state_dim != system.state_dim:
        raise ValueError(f"states have {state_dim} entries, {type(system).__name__} has {system.state_dim}")
    if times.shape != (num_samples,):
        raise ValueError(f"times must be ({num_samples},), got {tuple(times.shape)}")
    if num_samples < 2:
        raise ValueError("need at least two samples")
    if controller.num_trials not in (None, batch):
        raise ValueError(f"the controller has gains for {controller.num_trials} trials, states for {batch}")
    reference = expand_reference(reference, batch)
    if reference["state"].shape[1] != num_samples:
        raise ValueError(f"the reference has {reference['state'].shape[1]} samples, states have {num_samples}")
    return reference


def _residual_rows(
    loss: TrackingLoss, states: Tensor, desired: Tensor, state_dim: int
) -> tuple[_ResidualRows, Tensor, Tensor | None]:
    """The row weights of the loss, its state loss per trial and its robust loss (``None`` without one)."""
    index, root_w = loss.weighted_indices(state_dim)
    index = index.to(states.device)
    root_w = root_w.to(states)
    root_lambda = float(loss.control_weight) ** 0.5
    separate_gram = loss.separate_gram
    gram_index, gram_root_w = loss.gram_indices(state_dim)
    gram_index = gram_index.to(states.device)
    gram_root_w = gram_root_w.to(states)
    gram_root_lambda = loss.gram_metric_control_weight**0.5 if separate_gram else 0.0
    errors = loss.state_errors(states, desired)  # (B, N, q), as TrackingLoss(trajectory) computes them
    state_loss = (errors * errors).sum(dim=(1, 2))
    # a robust loss: IRLS weights per sample scale the rows of r and J (and of the Gram metric's J)
    sample_root = None if (w := loss.sample_weights(errors)) is None else w.sqrt()
    robust_loss = None if sample_root is None else loss.error_loss(errors)
    rows = _ResidualRows(
        index, root_w, root_lambda, separate_gram, gram_index, gram_root_w, gram_root_lambda, errors, sample_root
    )
    rows.error_jacobian = loss.difference_jacobian(states, desired.to(states))
    return rows, state_loss, robust_loss


def _zero_sums(states: Tensor, p: int, keep_sensitivities: bool, square_root: bool, separate_gram: bool) -> _Sums:
    """Empty sums for ``states (B, N, n)`` and ``p`` gains, with ``S_0 = 0``."""
    batch, _, state_dim = states.shape
    return _Sums(
        S=states.new_zeros(batch, state_dim, p),
        grad=states.new_zeros(batch, p),
        gram=states.new_zeros(batch, p, p),
        control_loss=states.new_zeros(batch),
        radius_max=states.new_zeros(batch),
        radius_above=states.new_zeros(batch),
        radius_growth=states.new_zeros(batch),
        radius_count=0,
        kept_states=[states.new_zeros(batch, 1, state_dim, p)] if keep_sensitivities else None,
        kept_controls=[] if keep_sensitivities else None,
        factor=states.new_zeros(batch, p, p) if square_root else None,
        qtr=states.new_zeros(batch, p) if square_root and not separate_gram else None,
    )


def _add_spectral_radii(sums: _Sums, closed_loop: Tensor, start: int, length: int, stride: int) -> None:
    """Add the spectral radii of the chunk's step Jacobians at the multiples of ``stride`` to ``sums``."""
    first = (-start) % stride  # the steps start, start+1, ... that are multiples of the stride
    if first < length:
        radius = _spectral_radii(closed_loop[:, first::stride])  # (B, T')
        sums.radius_max = torch.maximum(sums.radius_max, radius.amax(dim=1))
        above = radius > 1.0 + RADIUS_TOLERANCE
        sums.radius_above += above.sum(dim=1).to(sums.radius_above)
        sums.radius_growth += stride * torch.where(above, radius.log(), torch.zeros_like(radius)).sum(dim=1)
        sums.radius_count += radius.shape[1]


def _add_chunk(
    sums: _Sums,
    rows: _ResidualRows,
    chunk: Tensor,
    u: Tensor,
    dh_dx: Tensor,
    dh_dtheta: Tensor,
    start: int,
    end: int,
    keep_sensitivities: bool,
    square_root: bool,
) -> None:
    """Add the rows of the steps ``start+1 .. end`` (sensitivities ``chunk (B, T+1, n, p)``) to ``sums``."""
    batch, p = sums.grad.shape
    separate_gram, sample_root = rows.separate_gram, rows.sample_root
    jacobian_rows: list[Tensor] = []
    residual_rows: list[Tensor] = []
    S = chunk[:, 1:] if rows.error_jacobian is None else rows.error_jacobian[:, start + 1 : end + 1] @ chunk[:, 1:]
    J_x = rows.root_w[:, None] * S[:, :, rows.index, :]  # sensitivities of the errors at start+1 .. end
    r_x = rows.errors[:, start + 1 : end + 1]
    if sample_root is not None:
        weights = sample_root[:, start + 1 : end + 1, None]
        r_x, J_x = weights * r_x, weights[..., None] * J_x
    sums.grad += 2.0 * torch.einsum("btq,btqp->bp", r_x, J_x)
    if square_root and not separate_gram:
        residual_rows.append(r_x.reshape(batch, -1))
    if separate_gram:  # G in its own metric; L and g keep the loss's weights
        J_x = rows.gram_root_w[:, None] * S[:, :, rows.gram_index, :]
        if sample_root is not None:
            J_x = sample_root[:, start + 1 : end + 1, None, None] * J_x
    J_x = J_x.reshape(batch, -1, p)
    sums.gram += J_x.transpose(1, 2) @ J_x
    if square_root:
        jacobian_rows.append(J_x)
    root_lambda, gram_root_lambda = rows.root_lambda, rows.gram_root_lambda
    if root_lambda > 0 or gram_root_lambda > 0 or keep_sensitivities:
        D = dh_dx @ chunk[:, :-1] + dh_dtheta  # (B, T, m, p)
        if root_lambda > 0:
            r_u = root_lambda * u
            J_u = root_lambda * D
            sums.control_loss += (r_u * r_u).sum(dim=(1, 2))
            sums.grad += 2.0 * torch.einsum("btm,btmp->bp", r_u, J_u)
            if not separate_gram:
                J_u = J_u.reshape(batch, -1, p)
                sums.gram += J_u.transpose(1, 2) @ J_u
                if square_root:
                    jacobian_rows.append(J_u)
                    residual_rows.append(r_u.reshape(batch, -1))
        if separate_gram and gram_root_lambda > 0:
            J_u = (gram_root_lambda * D).reshape(batch, -1, p)
            sums.gram += J_u.transpose(1, 2) @ J_u
            if square_root:
                jacobian_rows.append(J_u)
        if keep_sensitivities:
            sums.kept_states.append(chunk[:, 1:])
            sums.kept_controls.append(D)
    if square_root:  # R and Qᵀr of every row so far: QR of [R; this chunk's rows]
        sums.factor, sums.qtr = _qr_update(sums.factor, sums.qtr, jacobian_rows, residual_rows)


def _finished(
    sums: _Sums,
    diverged: Tensor,
    state_loss: Tensor,
    robust_loss: Tensor | None,
    num_samples: int,
    spectral_radius: bool,
    keep_sensitivities: bool,
) -> Sensitivities:
    """The :class:`Sensitivities` of the sums; an unusable trial gets an infinite loss and zero ``g``, ``G``."""
    grad, gram, factor, qtr = sums.grad, sums.gram, sums.factor, sums.qtr
    rmse = torch.sqrt(state_loss / num_samples)  # the plain tracking RMSE, with or without a robust loss
    if robust_loss is not None:
        state_loss = robust_loss
    total = state_loss + sums.control_loss
    unusable = diverged | ~torch.isfinite(total) | ~torch.isfinite(grad).all(-1) | ~torch.isfinite(gram).all(-1).all(-1)
    if unusable.any():
        total = torch.where(unusable, torch.full_like(total, float("inf")), total)
        grad = torch.where(unusable[:, None], torch.zeros_like(grad), grad)
        gram = torch.where(unusable[:, None, None], torch.zeros_like(gram), gram)
        if factor is not None:
            factor = torch.where(unusable[:, None, None], torch.zeros_like(factor), factor)
        if qtr is not None:
            qtr = torch.where(unusable[:, None], torch.zeros_like(qtr), qtr)
    rmse = torch.where(unusable, torch.full_like(rmse, float("inf")), rmse)
    radius_max, radius_growth = sums.radius_max, sums.radius_growth
    if spectral_radius:
        nan = torch.full_like(radius_max, float("nan"))
        radius_max = torch.where(diverged, nan, radius_max)
        fraction = torch.where(diverged, nan, sums.radius_above / max(sums.radius_count, 1))
        radius_growth = torch.where(diverged, nan, radius_growth)
    return Sensitivities(
        spectral_radius_max=radius_max if spectral_radius else None,
        unstable_fraction=fraction if spectral_radius else None,
        unstable_growth=radius_growth if spectral_radius else None,
        loss=total,
        state_loss=torch.where(unusable, torch.full_like(state_loss, float("inf")), state_loss),
        rmse=rmse,
        grad=grad,
        gram=gram,
        diverged=unusable,
        factor=factor,
        qtr=qtr,
        state_sensitivities=torch.cat(sums.kept_states, dim=1) if keep_sensitivities else None,
        control_sensitivities=torch.cat(sums.kept_controls, dim=1) if keep_sensitivities else None,
    )


def _with_trust(sensitivities: Sensitivities, system: System, warn: bool) -> Sensitivities:
    """``sensitivities`` with their model-trust verdict (:attr:`Sensitivities.trust`); warns where untrusted."""
    from .diagnostics import ModelTrustWarning, check_model_trust

    sensitivities.trust = check_model_trust(sensitivities, exact_model=bool(getattr(system, "is_plant_step", False)))
    if warn and sensitivities.trust is not None and not sensitivities.trust.trusted:
        warnings.warn(sensitivities.trust.message, ModelTrustWarning, stacklevel=3)
    return sensitivities
