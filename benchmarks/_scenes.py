"""The section 4 scene as the benchmarks run it: as shipped ("newton") or as before issue 16 ("lbfgs")."""
from __future__ import annotations

from pathlib import Path

SCENE = Path(__file__).resolve().parents[1] / "experiments" / "scenes" / "tethered_obstacles.toml"


def configured(data: dict, method: str) -> dict:
    """The scene dict as shipped ("newton"), or with the solver it shipped with before issue 16 ("lbfgs"):
    the preconditioned L-BFGS, the push predictor off and the tether predictor on (same physics otherwise)."""
    if method == "newton":
        return data
    effects = {**data["effects"], "push": {**data["effects"]["push"], "predictor": "off"},
               "tether": {**data["effects"]["tether"], "predictor": True}}
    return {**data, "effects": effects, "solver": {**data["solver"], "method": "lbfgs"}}
