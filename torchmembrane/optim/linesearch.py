"""Backtracking line search on phi(t) = f(x + t d), as a pure function.

Armijo condition: phi(t) <= phi(0) + c1 t phi'(0).  A non-finite phi(t) (the trial
shape has a NaN energy, e.g. a degenerate element) counts as a failure and the step
shrinks by ``shrink_nonfinite``; otherwise the next trial minimises the quadratic
through phi(0), phi'(0) and phi(t), kept within [0.1 t, 0.5 t].
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable


@dataclasses.dataclass(frozen=True)
class LineSearchResult:
    """Outcome of a line search.

    Attributes:
        ok: whether a step satisfying the Armijo condition was found.
        step: accepted step length t (0 when not ok).
        value: phi(step) (phi(0) when not ok).
        evaluations: number of phi evaluations.
        reason: why it stopped, in words.
    """

    ok: bool
    step: float
    value: float
    evaluations: int
    reason: str


def backtracking(
    phi: Callable[[float], float],
    phi0: float,
    slope0: float,
    step: float = 1.0,
    c1: float = 1e-4,
    max_evaluations: int = 30,
    shrink_nonfinite: float = 0.25,
    min_step: float = 1e-16,
) -> LineSearchResult:
    """Find t with phi(t) <= phi0 + c1 t slope0, starting at ``step`` and shrinking.

    Args:
        phi: evaluates the objective at step length t (may return NaN or inf).
        phi0, slope0: phi(0) and phi'(0) < 0.
    """
    if not slope0 < 0:
        return LineSearchResult(False, 0.0, phi0, 0, f"not a descent direction (slope {slope0:.3g})")
    t = step
    for k in range(1, max_evaluations + 1):
        value = phi(t)
        if math.isfinite(value) and value <= phi0 + c1 * t * slope0:
            return LineSearchResult(True, t, value, k, "armijo")
        if not math.isfinite(value):
            t_new = shrink_nonfinite * t
        else:
            denom = 2.0 * (value - phi0 - slope0 * t)
            t_new = -slope0 * t * t / denom if denom > 0 else 0.5 * t
            t_new = min(max(t_new, 0.1 * t), 0.5 * t)
        t = t_new
        if t < min_step:
            return LineSearchResult(False, 0.0, phi0, k, f"step fell below {min_step:g}")
    return LineSearchResult(False, 0.0, phi0, max_evaluations, f"no sufficient decrease in {max_evaluations} evaluations")
