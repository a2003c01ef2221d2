"""Central finite differences of full solves, the reference the implicit gradient is checked against."""
from __future__ import annotations

from typing import Callable

import torch


def directional_difference(loss: Callable[[list], float], values: list, direction: list, step: float) -> float:
    """(L(theta + h e) - L(theta - h e)) / 2h for the parameters ``values`` along ``direction`` (same shapes).

    ``loss(values)`` must run the full solve (from the same start every time) and return a float.
    """
    plus = [v.detach() + step * d for v, d in zip(values, direction)]
    minus = [v.detach() - step * d for v, d in zip(values, direction)]
    return (float(loss(plus)) - float(loss(minus))) / (2 * step)


def relative_error(implicit: float, reference: float) -> float:
    """|implicit - reference| / |reference| (inf for a zero reference with a non-zero implicit value)."""
    if reference == 0.0:
        return 0.0 if implicit == 0.0 else float("inf")
    return abs(implicit - reference) / abs(reference)
