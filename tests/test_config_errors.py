"""Composition errors in the runner's one style: the key, the nearest valid name, the valid choices."""

from __future__ import annotations

import pytest

from difftune_torch import compose
from difftune_torch.config_errors import nearest


@pytest.mark.parametrize(
    "override, expected",
    [
        ("iterations=lots", ["config error at 'iterations': ", "'lots'"]),
        ("iteration=5", ["config error at 'iteration': the run config has no key 'iteration'", "'iterations'?"]),
        ("optimizer=adam", ["no preset 'adam' in configs/optimizer/", "optimizer=custom", "(available: alm, "]),
        ("experiment=dubins_circl", ["did you mean 'dubins_circle'?", "(available: dubins_circle, "]),
        ("experiment.controller.k_pp=1.0", ["has no key 'k_pp'; did you mean 'k_p'?", "gains: k_p, k_v, k_psi"]),
        ("experiment.plant.methd=rk4", ["'experiment.plant' has no key 'methd'; did you mean 'method'?", "keys: "]),
    ],
)
def test_a_composition_error_names_the_key_the_nearest_name_and_the_choices(override, expected):
    with pytest.raises(ValueError) as info:
        compose(override)
    message = str(info.value)
    assert len(message.splitlines()) == 1  # scripts print it as their one-line error
    for text in expected:
        assert text in message, message


def test_the_quadrotor_gains_are_listed_for_its_controller():
    with pytest.raises(ValueError, match=r"gains: k_x, k_v, k_R, k_Omega; other keys: lower"):
        compose("experiment=quad_circle", "experiment.controller.kx=1.0")


def test_nearest_offers_only_close_names():
    assert nearest("iteration", ["iterations", "trials"]) == "; did you mean 'iterations'?"
    assert nearest("k_foo", ["k_p", "k_v"]) == ""
