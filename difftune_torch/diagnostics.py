"""Model trust: is the model whose Jacobians drive the sensitivities locally stable where the loop ran?

The sensitivities obey ``S_{k+1} = A_k S_k + F_k`` with the closed-loop step
Jacobians ``A_k = ∇x f + ∇u f ∇x h`` of the *model*, evaluated at the states that
were seen. Where the spectral radius ``ρ(A_k)`` exceeds 1 the model's loop is
locally unstable and ``S_k`` grows like the powers of ``A_k``. If the seen states
stay bounded there (the real loop, or the plant, is stable), the model and the
loop disagree: the sensitivities grow without bound, and the gradient ``g`` and
the curvature ``G`` built from them describe the model, not the loop. Typical
causes are a discrete model step that is less stable than the plant's (forward
Euler under an RK4 plant: differentiate the plant's own step,
:class:`~difftune_torch.systems.IntegratedSystem`, or use a semi-implicit step) and
gains at the sampled-data stability limit.

:func:`check_model_trust` reads the diagnostic the sensitivities already carry
(:attr:`~difftune_torch.sensitivity.Sensitivities.spectral_radius_max`,
:attr:`~difftune_torch.sensitivity.Sensitivities.unstable_fraction`,
:attr:`~difftune_torch.sensitivity.Sensitivities.unstable_growth`) and returns
the trials to distrust; :class:`~difftune_torch.Tuner` records it every
iteration and warns with :class:`ModelTrustWarning`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .sensitivity import Sensitivities

#: Default growth ``exp(Σ log ρ(A_k))`` (over the locally unstable steps) beyond which the
#: sensitivities are distrusted: three orders of magnitude from instability alone.
GROWTH_LIMIT = 1e3
#: Default growth beyond which *sustained* local instability (on at least
#: :data:`SUSTAINED_FRACTION` of the steps) makes the sensitivities distrusted.
SUSTAINED_GROWTH_LIMIT = 2.0
#: The fraction of unstable steps that counts as sustained instability.
SUSTAINED_FRACTION = 0.5


_EXACT_STEP = (
    "differentiate the plant's own step: IntegratedSystem(system, method) as the model beside "
    "ODEPlant(system, method), or a semi-implicit model step"
)


class ModelTrustWarning(UserWarning):
    """The model is locally unstable where the seen states stay bounded: the gradients are not to be trusted."""


@dataclass
class ModelTrust:
    """The model-trust verdict of one evaluation, per trial ``(B,)``.

    ``untrusted`` marks the trials whose model is locally unstable (growth beyond
    the limit) along states that stayed bounded; ``message`` says so in one
    sentence naming the fix (empty when every trial is trusted).
    """

    spectral_radius_max: Tensor
    unstable_fraction: Tensor
    growth: Tensor
    untrusted: Tensor
    message: str

    @property
    def trusted(self) -> bool:
        return not bool(self.untrusted.any())


def check_model_trust(
    sensitivities: Sensitivities,
    growth_limit: float = GROWTH_LIMIT,
    sustained_growth_limit: float = SUSTAINED_GROWTH_LIMIT,
    sustained_fraction: float = SUSTAINED_FRACTION,
    exact_model: bool = False,
    advice: str | None = None,
) -> ModelTrust | None:
    """The :class:`ModelTrust` of ``sensitivities``; ``None`` when they carry no spectral radii.

    A trial is untrusted when it did not diverge (its seen states are bounded)
    and its locally unstable steps alone let the sensitivities grow, with
    ``γ = Σ_{k: ρ(A_k) > 1} log ρ(A_k)``, by more than ``growth_limit``
    (``γ > log growth_limit``), or by more than ``sustained_growth_limit`` when
    the instability is sustained (at least ``sustained_fraction`` of the steps
    unstable): the model's loop is then unstable along a run that was not.
    ``exact_model=True`` says the model is the plant's own step
    (:attr:`System.is_plant_step <difftune_torch.systems.base.System.is_plant_step>`): the
    message then names the loop's own stability limit instead of the model step.
    ``advice`` is how the message tells the caller to use the plant's exact step (default:
    in Python terms; the runner gives its configuration key).
    """
    if not growth_limit > 1 or not sustained_growth_limit > 1:
        raise ValueError(
            f"check_model_trust: growth limits must be > 1, got {growth_limit} and {sustained_growth_limit}"
        )
    if not 0 < sustained_fraction <= 1:
        raise ValueError(f"check_model_trust: sustained_fraction must be in (0, 1], got {sustained_fraction}")
    radius = sensitivities.spectral_radius_max
    if radius is None:
        return None
    fraction = sensitivities.unstable_fraction
    growth = sensitivities.unstable_growth
    if growth is None:  # restored from an older checkpoint: judge by the radius alone
        growth = torch.where(radius > 1, torch.full_like(radius, math.inf), torch.zeros_like(radius))
    bounded = ~sensitivities.diverged
    sustained = (fraction >= sustained_fraction) & (growth > math.log(sustained_growth_limit))
    untrusted = bounded & torch.isfinite(radius) & ((growth > math.log(growth_limit)) | sustained)
    message = ""
    if untrusted.any():
        bad = torch.nonzero(untrusted).flatten().tolist()
        worst = int(bad[int(torch.argmax(radius[untrusted]))])
        trials = "" if radius.numel() == 1 else f" (trials {bad})"
        message = (
            f"the model is locally unstable where the seen states stay bounded{trials}: the spectral radius of "
            f"its closed-loop step Jacobian reaches {float(radius[worst]):.4g} on "
            f"{100 * float(fraction[worst]):.3g}% of the samples, so the sensitivities grow instead of decaying "
            f"(by e^{float(growth[worst]):.3g} along this run, without bound over a longer one) and the gradients "
            "are not to be trusted; "
            + (
                "the model is the plant's own step, so the loop itself grows within the horizon: the gains sit at "
                "its stability limit"
                if exact_model
                else f"the model's discrete step is less stable than the loop ({advice or _EXACT_STEP}), or the gains "
                "sit at the loop's stability limit"
            )
        )
    return ModelTrust(radius, fraction, growth, untrusted, message)
