"""θ as one vector: the flattening every optimizer and controller shares (private module).

Public names are re-exported from :mod:`difftune_torch.optim`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor


def flatten_parameters(tensors: Sequence[Tensor], batch_shape: Sequence[int] = ()) -> Tensor:
    """θ of shape ``(*batch_shape, p)``: the tensors, each ``(*batch_shape, *shape_i)``, flattened
    past the batch dimensions and concatenated in the order given (``p = Σ prod(shape_i)``).

    The batch dimensions are kept (a problem per index, as for per-trial gains).  The result is a
    new tensor; it is differentiable when the inputs are.  :func:`unflatten_parameters` inverts it.
    """
    batch_shape = tuple(batch_shape)
    if not tensors:
        raise ValueError("flatten_parameters needs at least one tensor")
    for i, t in enumerate(tensors):
        if tuple(t.shape[: len(batch_shape)]) != batch_shape:
            raise ValueError(
                f"flatten_parameters: tensor {i} has shape {tuple(t.shape)}, which does not start with the "
                f"batch shape {batch_shape}"
            )
    return torch.cat([t.reshape(*batch_shape, -1) for t in tensors], dim=-1)


def unflatten_parameters(theta: Tensor, shapes: Sequence[Sequence[int]]) -> list[Tensor]:
    """Split θ ``(..., p)`` into pieces of shape ``(..., *shape_i)``, in the order of ``shapes``.

    The inverse of :func:`flatten_parameters`: ``p`` must equal ``Σ prod(shape_i)``; the leading
    dimensions of θ are kept on every piece.  The pieces are views of θ where the layout allows.
    """
    sizes = [math.prod(shape) for shape in shapes]
    if theta.ndim == 0 or theta.shape[-1] != sum(sizes):
        found = "a scalar" if theta.ndim == 0 else f"{theta.shape[-1]} entries"
        raise ValueError(
            f"unflatten_parameters: θ has {found}, the shapes {list(map(tuple, shapes))} hold {sum(sizes)}"
        )
    lead = tuple(theta.shape[:-1])
    pieces = torch.split(theta, sizes, dim=-1)
    return [piece.reshape((*lead, *shape)) for piece, shape in zip(pieces, shapes)]
