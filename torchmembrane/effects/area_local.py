"""The local area penalty (paper section 3.2): sqrt(a) kept within [alpha, beta] sqrt(a0).

sqrt(a0) is the initial area element times a profile in s2 that is ``a0_front`` at the
middle line s2 = L2/2 (a hairpin's tip) and ``a0_rear`` at the rear lines s2 = 0, L2:

    m(s2) = rear + (front - rear) (1 + cos(2 pi (s2 - L2/2) / L2)) / 2

so that the parametrization may be finer at the front and coarser at the rear (section 5.1).
"""
from __future__ import annotations

import math
from typing import Optional

import torch
from pydantic import Field, model_validator

from ..config import Config, Positive, field_error
from ..energies import AreaLocal
from .base import Effect, register_effect


class AreaLocalConfig(Config):
    """[effects.area_local]: mu_area_local in pN/nm, 0 < alpha < 1 < beta (sqrt(a0) of the initial shape)."""

    mu_area_local: Positive = Field(description="weight of the penalty on the area element sqrt(a) outside "
                                                "[alpha, beta] sqrt(a0), pN/nm (a0 of the initial shape)")
    alpha: Positive = Field(description="lower bound of sqrt(a)/sqrt(a0), dimensionless, < 1")
    beta: Positive = Field(description="upper bound of sqrt(a)/sqrt(a0), dimensionless, > 1")
    a0_front: Optional[Positive] = Field(None, description="sqrt(a0) at the middle line s2 = L2/2 relative to the "
                                                           "initial area element, dimensionless (section 5.1: finer "
                                                           "at the front); unset: 1")
    a0_rear: Optional[Positive] = Field(None, description="sqrt(a0) at the rear lines s2 = 0, L2 relative to the "
                                                          "initial area element, dimensionless (coarser at the rear); "
                                                          "unset: 1")

    @model_validator(mode="after")
    def _bounds(self):
        if self.alpha >= 1:
            raise field_error("alpha", f"must be < 1, got {self.alpha:g}")
        if self.beta <= 1:
            raise field_error("beta", f"must be > 1, got {self.beta:g}")
        return self


@register_effect
class AreaLocalEffect(Effect):
    """Acts only on strongly stretched or compressed elements.

    Its term is a per-point density of D (``local``).
    """

    name = "area_local"
    Config = AreaLocalConfig
    local = True

    def build(self, context):
        c = self.config
        reference = context.geometry.area_element.detach()
        front, rear = c.a0_front or 1.0, c.a0_rear or 1.0
        if (front, rear) != (1.0, 1.0):  # unset: the initial area element itself, as before
            reference = reference * reference_profile(context.geometry.params[:, 1], context.membrane.grid.L2,
                                                      front, rear)
        return {"area_local": AreaLocal(c.mu_area_local, reference, c.alpha, c.beta)}


def reference_profile(s2, L2: float, front: float, rear: float):
    """m(s2) (N,): ``front`` at s2 = L2/2, ``rear`` at s2 = 0 and L2, a cosine between (module docstring)."""
    return rear + (front - rear) * (1 + torch.cos(2 * math.pi * (s2 - L2 / 2) / L2)) / 2
