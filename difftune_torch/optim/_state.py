"""The optimizers' state keys, with their types, in one place (private module).

Every :class:`~difftune_torch.optim.LeastSquaresOptimizer` keeps its state in ``self.state``
of its first parameter, so that ``state_dict()``/``load_state_dict()`` round-trip it.
``load_state_dict`` casts every floating-point state tensor to the parameters' dtype;
:func:`cast_loaded` puts the integer and boolean ones back, by this table.  Keys:
``"long"``/``"bool"``/``"float"``: ``(B,)`` (or ``(B, p)``, ``(B, p, p)``) tensors of that
kind; ``"int"``/``"flag"``: Python values.
"""

from __future__ import annotations

from torch import Tensor

#: key -> (kind, meaning), for the base class and every leaf
STATE_KEYS: dict[str, tuple[str, str]] = {
    # the base: counts
    "batch": ("int", "number of problems B"),
    "n_steps": ("int", "calls of step()"),
    "n_accepted": ("long", "accepted steps per problem"),
    "n_rejected": ("long", "rejected steps per problem"),
    # the base: the stop (cleared by resume())
    "stop_code": ("long", "index into STOP_TESTS (0: running)"),
    "n_failed": ("long", "steps in a row with every trial rejected"),
    "n_short": ("long", "accepted steps in a row shorter than the collapse radius"),
    "stop_value": ("float", "the measure of the test that fired"),
    "start_cosine": ("float", "gradient cosine at the step's start point"),
    "start_rank": ("long", "pseudo-rank of J where the problem started"),
    "start_loss": ("float", "loss where the problem started"),
    "stop_rank": ("long", "pseudo-rank of J where 'degenerate' fired"),
    "check_previous": ("bool", "the previous step was taken unevaluated: judge it now"),
    "previous_loss": ("float", "loss before that step"),
    "previous_predicted": ("float", "its predicted reduction"),
    "previous_short": ("bool", "it was within the xtol radius"),
    "previous_step": ("float", "its length relative to ‖Dθ‖"),
    "previous_model_small": ("bool", "the Gauss-Newton reduction was below ftol·L there"),
    # the base: bounds and the trial
    "bound_pins": ("bool", "(B, p): components held on a bound from earlier steps"),
    "step": ("float", "(B, p): the projected step of the trial being judged (judge() only)"),
    # the base: the last step, for last_step_info()
    "last_loss": ("float", "loss at the start point"),
    "last_step_norm": ("float", "‖θ_new − θ_old‖"),
    "last_step_length": ("float", "α of the final trial (NaN: none)"),
    "last_damping": ("float", "μ of the final trial (NaN: none)"),
    "last_predicted": ("float", "predicted reduction of the final trial"),
    "last_actual": ("float", "actual reduction of the final trial (NaN: not evaluated)"),
    "last_decision": ("long", "index into DECISIONS"),
    "last_evals": ("int", "closure calls of the step"),
    "last_has_length": ("flag", "the method has a step length"),
    "last_has_damping": ("flag", "the method has a damping"),
    "last_batched": ("flag", "the closure returned a batched model"),
    "last_stop_code": ("long", "stop codes after the step"),
    # what a leaf reports
    "step_length": ("float", "α of the current trial (LS, BFGS)"),
    "damping": ("float", "μ of the current trial (LM variants)"),
    # LineSearch (and BFGS, DampedBFGS)
    "length_factor": ("float", "the backtracking factor of α* for the current trial"),
    "accepted_factor": ("float", "the factor of α* the last accepted trial used (warm start)"),
    "slope": ("float", "gᵀs of the current trial (LS, GN)"),
    # GaussNewton
    "scale": ("float", "(B, p): the column scale D = diag(‖Jⱼ‖) of the step bound"),
    "step_bound": ("float", "the step bound max_step·‖Dθ‖"),
    "fraction": ("float", "the line-search fraction t of the next trial"),
    "first_fraction": ("float", "t of the step's first trial"),
    "used_fraction": ("float", "t of the current trial"),
    "next_fraction": ("float", "the first t of the next step"),
    "rank": ("long", "singular directions kept (the subspace fallback)"),
    "dropped": ("bool", "the fallback dropped a direction this step"),
    "exhausted": ("bool", "the fallback went back to the full direction"),
    "left_at": ("float", "t where the full direction was left"),
    "accepted_length": ("float", "‖D s‖ of the last accepted trial"),
    # AdaptiveLevenbergMarquardt
    "step_rule": ("int", "index into STEP_RULES of the rule in use"),
    "nu": ("float", "the damping's growth factor (gain-ratio rule)"),
    "radius": ("float", "the trust-region radius Δ"),
    "scale_diag": ("float", "(B, p): Moré's scaling, the running max of diag(G)"),
    "trust_first_trial": ("bool", "the first trial of a trust-region step"),
    "loss_now": ("float", "the loss at the step's start point"),
    # BFGS, DampedBFGS
    "inv_hessian": ("float", "(B, p, p): the inverse-Hessian estimate H"),
    "prev_grad": ("float", "(B, p): g at the previous point"),
    "prev_theta": ("float", "(B, p): θ at the previous point"),
    "n_updates": ("long", "secant updates made"),
    "terminated": ("bool", "stopped for good on sᵀy ≤ 0"),
}

#: the keys :meth:`~difftune_torch.optim.LeastSquaresOptimizer.resume` removes (the stop's history)
RESUME_CLEARED = (
    "n_short",
    "start_rank",
    "start_loss",
    "stop_rank",
    "check_previous",
    "previous_loss",
    "previous_predicted",
    "previous_short",
    "previous_step",
    "previous_model_small",
)


def cast_loaded(state: dict) -> None:
    """Put the integer and boolean tensors of a loaded state back to their kind (in place)."""
    for key, value in state.items():
        kind = STATE_KEYS.get(key, ("", ""))[0]
        if isinstance(value, Tensor) and kind == "long":
            state[key] = value.round().long()
        elif isinstance(value, Tensor) and kind == "bool":
            state[key] = value != 0
