"""Every optimizer's state keys are declared, with their kind, in one table, and a state_dict round-trips them."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim._state import STATE_KEYS
from tests.optim.helpers import DT, OPTIMIZERS, exp_fit_data, exp_residuals


@pytest.mark.parametrize("name", sorted(OPTIMIZERS))
def test_state_keys_are_declared_and_round_trip_with_their_kind(name):
    t, y = exp_fit_data()
    ab = torch.nn.Parameter(torch.tensor([1.0, 0.5], dtype=DT))
    c = torch.nn.Parameter(torch.zeros(1, dtype=DT))
    opt = OPTIMIZERS[name]([ab, c], lower=-10.0, upper=10.0)
    for _ in range(4):
        opt.step(lambda: exp_residuals(ab, c, t, y))
    state = opt.state[ab]
    assert set(state) <= set(STATE_KEYS), set(state) - set(STATE_KEYS)
    again = OPTIMIZERS[name]([ab, c], lower=-10.0, upper=10.0)
    again.load_state_dict(opt.state_dict())
    loaded = again.state[ab]
    for key, value in state.items():
        kind = STATE_KEYS[key][0]
        if isinstance(value, torch.Tensor):
            assert loaded[key].dtype == value.dtype, (key, kind)
            assert torch.equal(loaded[key].nan_to_num(), value.nan_to_num()), key
            assert kind in ("long", "bool", "float"), key
        else:
            assert loaded[key] == value and kind in ("int", "flag"), key
