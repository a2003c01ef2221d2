"""A closure whose backward pass waits until a line search accepts its point.

An optimizer closure zeroes the gradients, evaluates and backpropagates.  A backtracking
line search needs only the value at a trial point to judge it; the gradient is wanted at
the accepted point alone.  :class:`DeferredClosure` splits the two halves:

* ``evaluate()`` zeroes the gradients and runs the forward pass, keeping its graph;
* ``gradient(loss)`` runs the backward pass of that loss and fills the gradients.

Called as a plain closure it does both, so any closure-based optimizer can take it.  The
line searches of PreconditionedLBFGS and of the Newton solver call ``gradient`` only on
the accepted trial: a rejected trial costs its forward pass alone, and the accepted one
the same operations as before, so its value and gradient are bit for bit those of the
plain closure.
"""
from __future__ import annotations

from typing import Callable

import torch


class DeferredClosure:
    """A closure split into its forward and backward passes.

    Args:
        forward: zeroes the gradients and returns the loss (a scalar tensor on its graph), or
            ``(loss, parts)`` with ``parts`` a dict of named scalar tensors.
        backward: ``backward(loss)`` fills the gradients of the unknowns from that loss
            (``loss.backward()`` and whatever maps them to the unknowns).
    """

    def __init__(self, forward: Callable[[], object], backward: Callable[[torch.Tensor], None]):
        self.forward = forward
        self.backward = backward

    def evaluate(self):
        """The forward pass under grad mode: ``loss`` or ``(loss, parts)``, loss still on its graph."""
        with torch.enable_grad():
            return self.forward()

    def gradient(self, out) -> None:
        """The backward pass of an :meth:`evaluate` result (the latest one: the unknowns are where it was)."""
        loss = out[0] if isinstance(out, tuple) else out
        with torch.enable_grad():
            self.backward(loss)

    def __call__(self):
        """Both passes; the loss (and parts) detached, as a plain closure returns them."""
        out = self.evaluate()
        self.gradient(out)
        return detached(out)


def detached(out):
    """``loss`` or ``(loss, parts)`` with every tensor detached."""
    if isinstance(out, tuple):
        loss, parts = out
        return loss.detach(), {k: v.detach() for k, v in parts.items()}
    return out.detach()
