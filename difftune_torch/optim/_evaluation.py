"""How a least-squares optimizer calls its closure and reads what it returns (private module)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ._closure import ModelClosure
from ._jacobian import JacobianOperator, jacobian
from .quadratic_model import QuadraticModel

if TYPE_CHECKING:
    from ._base import Closure, LeastSquaresOptimizer


class NonFiniteLossError(ValueError):
    """The closure returned a non-finite loss, gradient or Gram matrix at the current point.

    Raised by :meth:`LeastSquaresOptimizer.step` before any parameter is changed.
    ``problems`` lists the offending problem indices (``[0]`` when unbatched).
    """

    def __init__(self, message: str, problems: list[int]):
        super().__init__(message)
        self.problems = problems


@dataclass
class _Evaluation:
    """A closure evaluation in batched form; ``residuals`` only for residual closures."""

    model: QuadraticModel
    batched: bool


class ClosureEvaluator:
    """The closure's evaluations for ``opt``: the full model at a start point, the loss alone at a trial
    point, both in batched form and checked; residual closures get their Jacobian, weights and robust loss."""

    def __init__(self, opt: LeastSquaresOptimizer) -> None:
        self.opt = opt

    @property
    def name(self) -> str:
        return type(self.opt).__name__

    def call_model(self, closure: Closure) -> Any:
        """The full evaluation at the current point: ``closure.model()`` or ``closure()``."""
        with torch.enable_grad():
            out = closure.model() if isinstance(closure, ModelClosure) else closure()
        if isinstance(closure, ModelClosure) and not isinstance(out, QuadraticModel):
            if self.opt.weights is not None or self.opt.robust is not None:
                raise ValueError(
                    f"{self.name}: the options 'weights' and 'robust' act on residuals, and "
                    f"{type(closure).__name__}.loss() returns the loss without them; pass a plain callable "
                    "returning the residual, or weight the residual inside model() and drop the options"
                )
        return out

    def _residuals(self, out: Any) -> Tensor | None:
        """The weighted residual vector from a closure's return value, or ``None`` if it is no residual."""
        if isinstance(out, (tuple, list)) and out and all(isinstance(b, Tensor) for b in out):
            blocks = [b.reshape(-1) for b in out]
        elif isinstance(out, Tensor):
            if out.ndim == 0:
                raise ValueError(
                    f"{self.name}: the closure returned a scalar (shape ()); a least-squares "
                    "optimizer needs the residual vector r whose squared norm is the loss, L = ‖r‖²: "
                    "return r (e.g. `return model(x) - y`) instead of `((model(x) - y) ** 2).sum()`, "
                    "a tuple of residual blocks, or a QuadraticModel"
                )
            if out.ndim != 1:
                raise ValueError(
                    f"{self.name}: the closure must return a 1-D residual tensor, a tuple of residual "
                    f"blocks or a QuadraticModel, got a tensor of shape {tuple(out.shape)} (flatten it, or "
                    "return it inside a tuple as one block)"
                )
            blocks = [out]
        else:
            return None
        if self.opt.weights is not None:
            ws = self.opt.weights if isinstance(self.opt.weights, tuple) else (self.opt.weights,)
            if len(ws) != len(blocks):
                raise ValueError(f"{self.name}: 'weights' has {len(ws)} block(s), the closure returned {len(blocks)}")
            out_blocks = []
            for i, (w, b) in enumerate(zip(ws, blocks)):
                w = w.to(dtype=b.dtype, device=b.device).reshape(-1)
                if w.numel() not in (1, b.numel()):
                    raise ValueError(
                        f"{self.name}: weights of block {i} have {w.numel()} entries, the block has "
                        f"{b.numel()} residuals"
                    )
                out_blocks.append(torch.sqrt(w) * b)
            blocks = out_blocks
        return blocks[0] if len(blocks) == 1 else torch.cat(blocks)

    def _robust_loss(self, r: Tensor) -> Tensor:
        if self.opt.robust is None:
            return (r * r).sum()
        return self.opt.robust.loss(r)

    def evaluate_loss(self, closure: Closure, batch: int, batched: bool, where: str) -> Tensor:
        """The loss ``(B,)`` at the current parameters (inf where NaN); builds no model.

        ``closure.loss()`` for a :class:`ModelClosure`, else the loss of what ``closure()`` returns;
        ``batch``/``batched`` describe the start point's model, ``where`` the point (for errors)."""
        ref = self.opt._params()[0]
        if isinstance(closure, ModelClosure):
            loss = self._model_closure_loss(closure, batch, batched, where)
        else:
            with torch.enable_grad():
                out = closure()
            if isinstance(out, QuadraticModel):
                loss = out.loss
            else:
                r = self._residuals(out)
                if r is None:
                    raise TypeError(
                        "the closure must return a residual tensor, a tuple of residual blocks or a "
                        f"QuadraticModel, got {type(out).__name__}"
                    )
                loss = self._robust_loss(r.detach())
            if loss.numel() != batch:
                raise ValueError(
                    f"{self.name}: the closure gave {loss.numel()} loss value(s) {where} and {batch} at the start point"
                )
        loss = loss.detach().to(ref.dtype).reshape(-1)
        return torch.where(torch.isnan(loss), torch.full_like(loss, math.inf), loss)

    def _model_closure_loss(self, closure: ModelClosure, batch: int, batched: bool, where: str) -> Tensor:
        """``closure.loss()``, checked: a real tensor of shape ``()`` (unbatched) or ``(B,)`` (batched)."""
        with torch.enable_grad():
            loss = closure.loss()
        method = f"{type(closure).__name__}.loss()"
        expected = f"({batch},)" if batched else "()"
        if not isinstance(loss, Tensor):
            raise ValueError(
                f"{self.name}: {method} {where} must return the loss as a tensor of shape {expected}, "
                f"got {type(loss).__name__}"
            )
        shape = tuple(loss.shape)
        if (batched and shape != (batch,)) or (not batched and shape not in ((), (1,))):
            raise ValueError(
                f"{self.name}: {method} {where} must return the loss as a tensor of shape {expected} "
                f"(like the model at the start point), got shape {shape}"
            )
        if loss.is_complex() or not loss.is_floating_point():
            raise ValueError(
                f"{self.name}: {method} {where} must return a real floating-point loss, got dtype {loss.dtype}"
            )
        return loss

    def evaluate(self, closure: Closure) -> _Evaluation:
        """Call the closure at the current point; return the model in batched form
        (loss (B,), grad (B,p), gram (B,p,p) and/or factor (B,k,p), qtr (B,k))."""
        out = self.call_model(closure)
        params = self.opt._params()
        ref = params[0]
        kw = _kw(ref)
        if isinstance(out, QuadraticModel):
            batched = out.batched
            batch = out.loss.shape[0] if batched else 1
            if batched:
                self.opt._check_batch(batch)
            p = self.opt._n_params(batched, batch)
            if out.grad.shape[-1] != p:
                raise ValueError(f"QuadraticModel has {out.grad.shape[-1]} parameters, the optimizer has {p}")
            loss = out.loss.detach().to(**kw).reshape(batch)
            grad = out.grad.detach().to(**kw).reshape(batch, p)
            gram = None if out._gram is None else out._gram.detach().to(**kw).reshape(batch, p, p)
            factor = qtr = None
            if out.factor is not None:
                factor = out.factor.detach().to(**kw).reshape(batch, -1, p)
                if out.qtr is not None:
                    qtr = out.qtr.detach().to(**kw).reshape(batch, -1)
                    _check_qtr(factor, qtr, grad, self.name)
            untrusted = None if out.untrusted is None else out.untrusted.to(ref.device).reshape(batch)
            return _Evaluation(QuadraticModel(loss, grad, gram, factor, qtr, untrusted), batched)
        r = self._residuals(out)
        if r is None:
            raise TypeError(
                f"the closure must return a residual tensor, a tuple of residual blocks or a QuadraticModel, "
                f"got {type(out).__name__}"
            )
        p = self.opt._n_params(False, 1)
        loss = self._robust_loss(r.detach()).reshape(1).to(ref.dtype)
        if not torch.isfinite(loss).all():
            return _Evaluation(QuadraticModel(loss, torch.zeros(1, p, **kw), torch.zeros(1, p, p, **kw)), False)
        if not r.requires_grad:
            raise ValueError(
                f"{self.name}: the residual returned by the closure has no autograd graph (it does not "
                "require grad): the closure ran under torch.no_grad() or detached r (.detach(), .item(), numpy), "
                "or r does not depend on the parameters. Compute r from the parameters with autograd enabled, "
                "or return a QuadraticModel"
            )
        scale = None
        rw = r
        if self.opt.robust is not None:
            scale = torch.sqrt(self.opt.robust.rho_prime(self.opt.robust.z(r.detach())))
        m = r.numel()
        if m * p > self.opt.jacobian_limit:
            op = JacobianOperator(rw, params, row_scale=scale)
            rt = r.detach() if scale is None else scale * r.detach()
            grad = 2.0 * op.rmv(rt.unsqueeze(0).to(ref.dtype))
            model = QuadraticModel(loss, grad, factor=op, qtr=rt.unsqueeze(0).to(ref.dtype))
            return _Evaluation(model, False)
        with torch.enable_grad():
            jac = jacobian(rw, params).detach().to(ref.dtype)
        rt = r.detach().to(ref.dtype)
        if scale is not None:
            scale = scale.to(ref.dtype)
            jac = scale[:, None] * jac
            rt = scale * rt
        grad = 2.0 * (rt @ jac)
        return _Evaluation(QuadraticModel(loss, grad.unsqueeze(0), factor=jac.unsqueeze(0), qtr=rt.unsqueeze(0)), False)

    def check_current(self, model: QuadraticModel, batched: bool) -> None:
        ok = torch.isfinite(model.loss) & torch.isfinite(model.grad).all(-1)
        if model._gram is not None:
            ok = ok & torch.isfinite(model._gram).flatten(1).all(-1)
        if isinstance(model.factor, Tensor):
            ok = ok & torch.isfinite(model.factor).flatten(1).all(-1)
        if model.qtr is not None:
            ok = ok & torch.isfinite(model.qtr).all(-1)
        if not ok.all():
            bad = [int(i) for i in torch.nonzero(~ok).flatten()]
            where = f" for problem(s) {bad}" if batched else ""
            raise NonFiniteLossError(
                f"{self.name}: the loss (or its gradient/Gram matrix) is not finite at the "
                f"current parameters{where}; the simulation probably diverged there. "
                f"Parameters were left unchanged.",
                bad,
            )


def _check_qtr(factor: Tensor, qtr: Tensor, grad: Tensor, name: str) -> None:
    """``grad = 2 Rᵀ qtr`` must hold (to round-off) for a model that carries ``qtr``."""
    rebuilt = 2.0 * (factor.transpose(-1, -2) @ qtr.unsqueeze(-1)).squeeze(-1)
    scale = 2.0 * factor.flatten(1).norm(dim=-1) * qtr.norm(dim=-1)
    tol = torch.finfo(grad.dtype).eps ** 0.5 * scale
    bad = (rebuilt - grad).norm(dim=-1) > tol
    if bad.any():
        raise ValueError(
            f"{name}: QuadraticModel.qtr does not match its grad (grad ≠ 2 Rᵀ qtr) for problem(s) "
            f"{[int(i) for i in torch.nonzero(bad).flatten()]}: give qtr only for an exact Gauss-Newton model "
            "(G = RᵀR of the loss's own residuals), else leave it None"
        )


def _check_robust(robust: Any) -> Any:
    if robust is None:
        return None
    from .robust import RobustLoss, TrivialLoss, robust_loss

    if not isinstance(robust, (str, RobustLoss)):
        raise ValueError(
            f"'robust' must be a name ('huber', 'soft_l1', 'cauchy', 'linear'), a RobustLoss or None, "  # noqa: TRY004
            f"got {type(robust).__name__}"
        )
    loss = robust_loss(robust)
    return None if type(loss) is TrivialLoss and loss.scale == 1.0 else loss


def _check_weights(weights: Any) -> Any:
    if weights is None:
        return None
    blocks = tuple(weights) if isinstance(weights, (tuple, list)) else (weights,)
    out = []
    for w in blocks:
        w = torch.as_tensor(w).detach()
        if w.is_complex() or not w.is_floating_point() and w.dtype not in (torch.int32, torch.int64):
            raise ValueError(f"'weights' must be real numbers, got dtype {w.dtype}")
        if not torch.isfinite(w).all() or (w < 0).any():
            raise ValueError("'weights' must be finite and non-negative")
        out.append(w.to(torch.get_default_dtype()) if not w.is_floating_point() else w)
    return tuple(out) if isinstance(weights, (tuple, list)) else out[0]


def _kw(ref: Tensor) -> dict:
    return {"dtype": ref.dtype, "device": ref.device}
