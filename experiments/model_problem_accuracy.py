"""The model problem (paper section 4) in the accuracy-for-time study of ``accuracy_vs_time.py``.

Every setting runs the shipped scene (``experiments/scenes/tethered_obstacles.toml``) with
resolution, quadrature rule, dtype and solver tolerance overridden, into its own run
folder ``OUT/model_problem/<slug>``.  A folder whose ``summary.json`` exists is not run
again, so an interrupted sweep resumes where it stopped (delete the folder to re-measure).

Errors are measured against a reference run (finest grid, tightest tolerance, float64):

* ``tip displacement at 1 s``: |u - u_ref| / u_ref with u the bulge tip's displacement (nm);
* ``rupture time``: |t - t_ref| / t_ref of the central tether (a run that never breaks it
  gets error inf).  Ruptures are detected at the end of a step and the steps around the
  rupture are cut to about 0.017 s, so errors below ~7e-3 are not resolved;
* ``final shape``: the Hausdorff distance (nm) between the surfaces at the end of the run
  (point to tangent plane at the nearest sample, samples 2 nm apart),
  over the obstacle's travel of 100 nm (the largest distance: in this scene, at the free
  rear edges);
* ``final shape, median distance``: the median of the same distances over 100 nm (the
  bulk of the surface).

The time of a setting is the summed solver wall time of its run (``summary.json``
``wall_time``), without the reading and writing of outputs.  Whether the reference is
converged is checked by the curve of its own rule and tolerance on coarser grids
(``radon7 q=1, tol 0.0001``): its errors should fall as the grid is refined (for the
rupture time and the largest shape distance they do not; see the README).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from tethered_obstacles import SCENE, fig6_account  # a sibling script: the section 4 account
from torchmembrane.io.checkpoint import list_checkpoints
from torchmembrane.io.render import membrane_at
from torchmembrane.simulation import analysis
from torchmembrane.simulation.runner import run_scene
from torchmembrane.simulation.scene import Scene, load_scene

TRAVEL = 100.0  # nm, the central obstacle's travel out and back
SPACING = 2.0  # nm, sample spacing of the point-to-plane surface distances (their error ~ spacing^2 x curvature)
STUDY = "model problem"
CASES = ("tip displacement at 1 s", "rupture time", "final shape", "final shape, median distance")
#: the errors and the reference, for the generated docs
DESCRIPTION = """## The model problem: what is measured

Every setting runs `experiments/scenes/tethered_obstacles.toml` with the resolution (n1 x n2, h = 400/(n1-1)
nm), rule, dtype and gradient tolerance overridden.  Errors are against the reference run (n1 = 33, radon7
q = 1, tolerance 1e-4, float64): the tip displacement at t = 1 s, |u - u_ref| / u_ref; the rupture time of
the central tether, |t - t_ref| / t_ref (ruptures are resolved to the cut steps of about 0.017 s, so errors
under ~7e-3 are not resolved); the final shape, the Hausdorff distance at t = 3 s over the obstacle's
travel of 100 nm (it sits at the free rear edges), and the median of the same distances (the bulk of the
surface).  Time is the solver wall time of the whole run.  The curve `radon7 q=1, tol 0.0001` is
the reference's own setting on coarser grids: whether its errors fall with h is the check that the
reference is converged (for the rupture time and the largest shape distance they do not fall far
enough to certify 1e-2; see the README)."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """One run of the scene: grid n1 x n2 (h = 400/(n1-1) = 600/(n2-1) nm), rule, q, dtype, gradient tolerance."""

    n1: int
    rule: str = "radon7"
    q: int = 1
    dtype: str = "float64"
    grad_tol: float = 1e-3

    @property
    def n2(self) -> int:
        return (self.n1 - 1) * 3 // 2 + 1  # same spacing in s2 (600 nm) as in s1 (400 nm)

    @property
    def name(self) -> str:
        """The curve this setting belongs to (everything but the resolution)."""
        return f"{self.rule} q={self.q}, tol {self.grad_tol:g}"

    @property
    def slug(self) -> str:
        return f"{self.rule}_q{self.q}_{self.dtype}_tol{self.grad_tol:g}_n{self.n1}x{self.n2}"

    def scene(self, base: Path = SCENE, t_end: float | None = None) -> Scene:
        data = load_scene(base).to_dict()
        data["membrane"].update(n1=self.n1, n2=self.n2, rule=self.rule, q=self.q)
        data["dtype"] = self.dtype
        data["solver"]["grad_tol"] = self.grad_tol
        data["output"] = dict(data.get("output", {}), tensorboard=False, figures=False)
        if t_end is not None:
            data["time"]["t_end"] = t_end
        return Scene.from_dict(data)


#: the sweep: a resolution curve of the default rule and tolerance, the paper's rule, tolerances, float32
SWEEP = (
    [Setting(n) for n in (9, 13, 17, 25)]
    + [Setting(n, rule="paper", q=2) for n in (13, 17)]
    + [Setting(17, rule="paper", q=4)]
    + [Setting(17, grad_tol=1e-2)]
    + [Setting(n, grad_tol=1e-4) for n in (17, 25)]  # the reference's own curve: the reference check
    + [Setting(17, dtype="float32", grad_tol=1e-1)]  # float32 needs 1e-1 (docs/hard-cases.md)
)
REFERENCE = Setting(33, grad_tol=1e-4)
#: for the tests: the coarsest grid at the default tolerance and in float32 against a tight run, up to t = 1 s
QUICK_SWEEP = [Setting(9), Setting(9, dtype="float32", grad_tol=1e-1)]
QUICK_REFERENCE = Setting(9, grad_tol=1e-4)
QUICK_T_END = 1.0


def run_setting(setting: Setting, folder: Path, t_end: float | None = None, progress: bool = True) -> dict:
    """Run (or reuse) one setting's folder and return its measurements."""
    summary_path = folder / "summary.json"
    if not summary_path.exists():
        resume = bool(list_checkpoints(folder / "checkpoints"))  # continue an interrupted run, else start afresh
        summary = run_scene(setting.scene(t_end=t_end), folder, resume=resume, overwrite=not resume,
                            progress=progress)
        if summary.get("stopped"):
            raise RuntimeError(f"{folder}: the run was stopped at step {summary['step']}; run again to resume")
    summary = json.loads(summary_path.read_text())
    account = fig6_account(folder)
    return dict(final=membrane_at(folder, summary["steps"] - 1), tip=account["tip_displacement_1s"],
                rupture=account["rupture_time"], seconds=float(summary["wall_time"]), steps=int(summary["steps"]),
                unconverged=len(summary["unconverged_steps"]))


def errors(result: dict, reference: dict) -> dict[str, float]:
    """Relative error of each case against the reference (see the module docstring); None: not defined."""
    out = {}
    if reference["tip"] is not None:
        out["tip displacement at 1 s"] = (abs(result["tip"] - reference["tip"]) / abs(reference["tip"])
                                          if result["tip"] is not None else float("inf"))
    if reference["rupture"] is not None:
        out["rupture time"] = (abs(result["rupture"] - reference["rupture"]) / reference["rupture"]
                               if result["rupture"] is not None else float("inf"))
    distances = analysis.surface_distances(result["final"], reference["final"], spacing=SPACING, point_to_plane=True)
    out["final shape"] = float(distances.max()) / TRAVEL
    out["final shape, median distance"] = float(np.median(distances)) / TRAVEL
    return out


def model_problem_study(config, out: Path) -> list[dict]:
    """Rows of the accuracy study for the model problem (one per setting and case); runs go to ``out``."""
    sweep, reference_setting = (QUICK_SWEEP, QUICK_REFERENCE) if config.quick else (SWEEP, REFERENCE)
    t_end = QUICK_T_END if config.quick else None
    progress = not config.quick
    reference = run_setting(reference_setting, out / reference_setting.slug, t_end, progress)
    rows = []
    for setting in sweep:
        result = run_setting(setting, out / setting.slug, t_end, progress)
        for case, error in errors(result, reference).items():
            rows.append(dict(study=STUDY, case=case, method="spline", setting=setting.name, dtype=setting.dtype,
                             n=setting.n1, h=400.0 / (setting.n1 - 1), dof=result["final"].grid.num_control,
                             points=result["final"].num_points,
                             seconds=result["seconds"], error=error, repeat=1,
                             steps=result["steps"], unconverged=result["unconverged"],
                             reference=reference_setting.slug, **_values(case, result, reference, error)))
    return rows


def _values(case: str, result: dict, reference: dict, error: float) -> dict[str, float]:
    """The quantities behind a case's error: ``value`` and the reference's ``exact`` (nm or s;
    for the shape cases the distance in nm, against 0)."""
    key = {"tip displacement at 1 s": "tip", "rupture time": "rupture"}.get(case)
    if key is None:
        return dict(value=error * TRAVEL, exact=0.0)
    nan = float("nan")
    return dict(value=nan if result[key] is None else result[key], exact=nan if reference[key] is None else reference[key])
