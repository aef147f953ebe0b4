"""The closure protocol of the least-squares optimizers (private module).

Public names are re-exported from :mod:`difftune_torch.optim`.
"""

from __future__ import annotations

import abc

from torch import Tensor

from .quadratic_model import QuadraticModel


class ModelClosure(abc.ABC):
    r"""A closure with two entry points: the full evaluation and the loss alone.

    :meth:`LeastSquaresOptimizer.step <difftune_torch.optim.LeastSquaresOptimizer.step>`
    calls :meth:`model` at the start point of every step, where it needs the local model, and
    :meth:`loss` wherever the loss alone is read: at the trial points of the methods that test
    their steps, and once per step when every problem has stopped.  A plain callable (torch's
    usual closure) is the full evaluation everywhere; a ``ModelClosure`` lets the loss cost
    less than the model (the DiffTune tuner's loss is a rollout, its model a rollout and a
    sensitivity propagation).

    Subclass and write both methods:

    * :meth:`model` returns what a plain closure returns: a 1-D residual tensor ``r``
      differentiable with respect to the parameters, a tuple of residual blocks, or a
      :class:`~difftune_torch.optim.QuadraticModel`.
    * :meth:`loss` returns ``L`` at the current parameters as a tensor, of shape ``()``
      when :meth:`model` is unbatched and ``(B,)`` when it returns a batched
      ``QuadraticModel`` over ``B`` problems: ``‖r‖²`` for a residual, ``model.loss`` for a
      model, ``+inf`` (or NaN) where it cannot be evaluated.  No autograd graph is needed.
      Any other shape is a ``ValueError`` naming this method.

    The optimizer's ``weights`` and ``robust`` options act on residuals, which :meth:`loss`
    does not return: a ``ModelClosure`` whose :meth:`model` returns residuals is refused with
    them (pass a plain callable, or weight the residual inside :meth:`model`).

    Calling the object, ``closure()``, is ``closure.model()``, so it also serves an optimizer
    that knows only plain closures.
    """

    @abc.abstractmethod
    def model(self) -> Tensor | tuple[Tensor, ...] | QuadraticModel:
        """The residual (with its autograd graph), the residual blocks or the model at the current parameters."""

    @abc.abstractmethod
    def loss(self) -> Tensor:
        """The loss ``L`` at the current parameters, shape ``()`` or ``(B,)``; no graph needed."""

    def __call__(self) -> Tensor | tuple[Tensor, ...] | QuadraticModel:
        return self.model()
