"""Named parameters theta of a problem, bound onto its terms' attributes for one evaluation.

A name is ``"<term>.<attribute>"`` for a term of the problem's energy (``"bending.mu_bend"``,
``"tension.sigma"``, ``"volume.mu_vol"``, ``"pull.mu_pull"``, ``"tether.mu_tether"``,
``"tether.f_max"``) or ``"obstacles.points"`` (the (M, 3) obstacle positions).  The terms keep
their weights as Python floats; the forward solve assigns the values as floats (the terms behave
exactly as always), and the backward pass binds tensors that require grad in their place while it
builds the residual's graph (the float weights multiply tensors alike), then puts the floats back.
"""
from __future__ import annotations

import contextlib
import numbers

import torch


def _owner(problem, name: str):
    """(module, attribute) of a parameter name (KeyError naming the known terms)."""
    head, dot, attr = name.partition(".")
    if not dot or not attr:
        raise KeyError(f"parameter {name!r}: write '<term>.<attribute>' or 'obstacles.points'")
    if head == "obstacles":
        if problem.obstacles is None or attr != "points":
            raise KeyError(f"parameter {name!r}: the problem has {'no obstacles' if problem.obstacles is None else 'only obstacles.points'}")
        return problem.obstacles, attr
    terms = problem.energy.terms
    if head not in terms:
        raise KeyError(f"parameter {name!r}: no term {head!r}; the terms are {', '.join(terms)}")
    term = terms[head]
    if not isinstance(getattr(term, attr, None), (numbers.Real, torch.Tensor)) or isinstance(getattr(term, attr), bool):
        raise KeyError(f"parameter {name!r}: term {head!r} has no number or tensor attribute {attr!r}")
    return term, attr


class Binding:
    """The parameters ``names`` of ``problem``: :meth:`assign` their values, or :meth:`bound` tensors.

    Args:
        problem: the QuasistaticProblem.
        names: the parameter names (see the module docstring), in the order the values come.
    """

    def __init__(self, problem, names):
        self.problem = problem
        self.names = tuple(names)
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"a parameter is named twice: {self.names}")
        self.owners = [_owner(problem, name) for name in self.names]

    def check(self, values) -> None:
        """Refuse values of the wrong number or shape (naming the parameter)."""
        if len(values) != len(self.names):
            raise ValueError(f"got {len(values)} values for the {len(self.names)} parameters {self.names}")
        for name, (owner, attr), value in zip(self.names, self.owners, values):
            current = getattr(owner, attr)
            shape = tuple(current.shape) if isinstance(current, torch.Tensor) else ()
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != shape:
                raise ValueError(f"parameter {name!r} needs a tensor of shape {shape}, got "
                                 f"{tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__}")
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"parameter {name!r} is not finite: {value}")

    def current(self) -> list:
        """The values the problem holds now (floats and tensors as they are)."""
        return [getattr(owner, attr) for owner, attr in self.owners]

    def assign(self, values) -> None:
        """Set the values for a forward solve: floats where the term holds a float, else a detached copy."""
        self.check(values)
        for (owner, attr), value in zip(self.owners, values):
            if isinstance(getattr(owner, attr), torch.Tensor):
                setattr(owner, attr, value.detach().to(getattr(owner, attr)).clone())
            else:
                setattr(owner, attr, float(value))

    @contextlib.contextmanager
    def bound(self, tensors):
        """Within the block the attributes are ``tensors`` (with their graph); the old values after it."""
        self.check(tensors)
        old = self.current()
        try:
            for (owner, attr), value in zip(self.owners, tensors):
                setattr(owner, attr, value)
            yield
        finally:
            for (owner, attr), value in zip(self.owners, old):
                setattr(owner, attr, value)
