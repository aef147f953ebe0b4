"""θ's layout: flatten_parameters / unflatten_parameters, shared by the optimizers and the controllers."""

from __future__ import annotations

import pytest
import torch

from difftune_torch.optim import LM, flatten_parameters, unflatten_parameters
from tests.optim.helpers import DT


def test_flatten_concatenates_in_the_order_given_and_unflatten_inverts_it():
    a, b, c = torch.tensor(1.0, dtype=DT), torch.tensor([2.0, 3.0], dtype=DT), torch.tensor([[4.0], [5.0]], dtype=DT)
    theta = flatten_parameters([a, b, c])
    assert torch.equal(theta, torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=DT))
    assert torch.equal(flatten_parameters([c, a]), torch.tensor([4.0, 5.0, 1.0], dtype=DT))
    pieces = unflatten_parameters(theta, [(), (2,), (2, 1)])
    assert [p.shape for p in pieces] == [(), (2,), (2, 1)]
    assert all(torch.equal(p, q) for p, q in zip(pieces, (a, b, c)))


def test_batch_dimensions_are_kept_on_both_sides():
    k_p = torch.arange(3, dtype=DT)  # three trials of a scalar gain
    k = torch.arange(6, dtype=DT).reshape(3, 2) + 10
    theta = flatten_parameters([k_p, k], (3,))
    assert torch.equal(theta, torch.tensor([[0.0, 10, 11], [1, 12, 13], [2, 14, 15]], dtype=DT))
    back = unflatten_parameters(theta, [(), (2,)])
    assert torch.equal(back[0], k_p) and torch.equal(back[1], k)
    with pytest.raises(
        ValueError, match=r"tensor 1 has shape \(2,\), which does not start with the batch shape \(3,\)"
    ):
        flatten_parameters([k_p, torch.zeros(2)], (3,))


def test_a_theta_of_the_wrong_size_is_named():
    with pytest.raises(ValueError, match=r"θ has 4 entries, the shapes \[\(\), \(2,\)\] hold 3"):
        unflatten_parameters(torch.zeros(4), [(), (2,)])
    with pytest.raises(ValueError, match="θ has a scalar"):
        unflatten_parameters(torch.tensor(1.0), [()])
    with pytest.raises(ValueError, match="at least one tensor"):
        flatten_parameters([])


def test_the_optimizer_lays_theta_out_in_param_group_order():
    x = torch.nn.Parameter(torch.zeros(2, dtype=DT))
    y = torch.nn.Parameter(torch.zeros((), dtype=DT))
    frozen = torch.nn.Parameter(torch.zeros(1, dtype=DT), requires_grad=False)
    opt = LM([{"params": [y, frozen]}, {"params": [x]}], damping=1e-12)
    assert [id(p) for p in opt.flat_parameters()] == [id(y), id(x)]
    target = torch.tensor([3.0, 1.0, 2.0], dtype=DT)  # θ = (y, x[0], x[1])
    opt.step(lambda: flatten_parameters(opt.flat_parameters()) - target)
    assert y.item() == pytest.approx(3.0) and x.tolist() == pytest.approx([1.0, 2.0]) and frozen.item() == 0.0
