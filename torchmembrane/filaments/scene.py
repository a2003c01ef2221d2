"""The [filaments] table of a scene: the actin step's parameters plus the initial filament set.

The barbed ends F_i(0) are placed on the initial membrane, a surface of lamellipodium
shape (paper section 5.2): ``count`` points drawn with probability proportional to area
(from the run's generator) over the whole membrane or only the leading-edge band, each
``depth`` nm inside the cell along the normal, with a direction drawn uniformly from the
half of the unit sphere that faces the membrane (f . n > 0): a random direction that
can grow into the membrane.
"""
from __future__ import annotations

from typing import Optional

from pydantic import Field

from ..config import Count, Direction, Flag, NonNegative, choice
from .config import ActinConfig

PLACEMENTS = ("surface", "band")


class FilamentsConfig(ActinConfig):
    """[filaments]: every ActinConfig key, and where and how many filaments there are at t = 0."""

    count: Count = Field(description="N_0, the number of filaments at t = 0 (the published edges: 100-240 "
                                     "barbed ends per um, lamellipodium-sources.md)")
    placement: choice(*PLACEMENTS) = Field("surface", description=(
        'where the barbed ends start: "surface" (anywhere on the membrane, by area) or "band" (in the '
        "leading-edge band only)"))
    direction_plane: Optional[Direction] = Field(None, description=(
        "the normal of a plane the initial directions lie in, e.g. [0, 0, 1] for the lamellipodium's x-y plane "
        "(a uniform angle in it, on the side facing the membrane); unset: uniform on the half sphere facing the "
        "membrane"))
    depth: NonNegative = Field(1.0, description="how far inside the cell the barbed ends start, along the "
                                                "membrane normal, nm")
    steer_rear: Flag = Field(True, description="set the rear boundary's direction d = (0, cos w, sin w) from the "
                                               "mean azimuth w of the uncapped filaments (paper eq. 9) before "
                                               "every solve, when [effects.rear] is on")
    steer_relaxation: NonNegative = Field(0.0, description=(
        "with steer_rear: the rear follows the mean azimuth with this relaxation time, s (each step moves it by "
        "1 - exp(-dt / tau) of the way); 0: eq. 9 as written, the azimuth of the step itself"))
    leave_at_rear: Flag = Field(True, description=(
        "a filament whose barbed end falls behind the rear boundary has left the frontal piece: it is capped and "
        "no longer an obstacle (docs/model.md); only with [effects.rear]"))
