"""The implicit gradient with rigid modes ([solver] translate, rotate) against central differences.

    python experiments/implicit_rigid_check.py [--out DIR]

* the minimal scene (n = 9, q = 2, a rear pull; no tangential friction, whose reference is the start
  shape) translating along z, and also turning about x through its centroid: differences of full solves
  warm-started at X* in the chart held there (Equilibrium(hold_chart=True));
* the shipped lamellipodium on a coarse grid (7 x 13, 24 ends) after one step (translation and rotation
  about the front, coupled growth): differences of the residual's local roots (implicit.local_root),
  because full solves cannot check it there (docs/implicit.md).

Newton solves to 1e-9 of the force scale; the loss is a random linear functional of X* (seed 0); the
relative step is 1e-3 (1e-3 nm for an obstacle).  Prints one line per scene and parameter and writes
DIR/rigid_check.json.  Exits 1 if any relative error exceeds 1e-5 (the bound of issue 19).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

import torch

import torchmembrane as tm
from torchmembrane.implicit import Equilibrium, directional_difference, local_root
from torchmembrane.implicit.finite_difference import relative_error
from torchmembrane.testing import pushed_minimal_data

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-5
STEP = 1e-3
TIGHT = dict(method="newton", newton_shift=1e-12, grad_tol=1e-9, fixed_point_tol=1e-10, max_outer=200)


def minimal(rotate: bool):
    data = pushed_minimal_data(9)
    data["effects"].pop("tangential")
    data["solver"].update(method="newton", coordinates="normal", translate=[0.0, 0.0, 1.0],
                          rotate=[1.0, 0.0, 0.0] if rotate else None)
    run = tm.build(tm.Scene.from_dict(data))
    names = ["bending.mu_bend", "volume.mu_vol", "pull.mu_pull", "push.mu_push", "obstacles.points"]
    values = [1e-5 if n == "volume.mu_vol" else {"bending.mu_bend": 82.0, "pull.mu_pull": 0.05,
                                                   "push.mu_push": 10.0}.get(n) for n in names]
    return run, names, values


def lamellipodium_run():
    """The shipped lamellipodium on a 7 x 13 grid with 24 ends, after its first step (tests/test_implicit.py too)."""
    data = tomllib.loads((ROOT / "experiments" / "scenes" / "lamellipodium.toml").read_text())
    data["membrane"].update(n1=7, n2=13)
    data["filaments"]["count"] = 24
    data["time"]["t_end"] = 0.2
    data["output"].update(figures=False, tensorboard=False)
    run = tm.build(tm.Scene.from_dict(data))
    tm.Simulation(run, t_end=0.2).step()
    return run


def lamellipodium():
    names = ["bending.mu_bend", "pull.mu_pull", "rear.mu_rear", "area.mu_area", "obstacles.points"]
    return lamellipodium_run(), names, [82.0, 0.05, 100.0, 1e-3, None]


def check(run, names, numbers, reference: str) -> list[dict]:
    """Each parameter's implicit derivative along a direction against central differences of ``reference``."""
    values = [run.obstacles.points.clone() if v is None else torch.tensor(v, dtype=torch.float64) for v in numbers]
    settings = run.settings.model_copy(update=TIGHT)
    eq = Equilibrium(run.problem, settings, names)
    x0 = run.membrane.control_points.detach().clone()
    c = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    theta = [v.clone().requires_grad_(True) for v in values]
    x = eq(theta, x0)
    grads = torch.autograd.grad((c * x).sum(), theta)
    x_star = x.detach().clone()
    if reference == "held":
        held = Equilibrium(run.problem, settings, names, hold_chart=True)
        solve = lambda v: held(v, x_star)  # noqa: E731
    else:
        solve = lambda v: local_root(eq, v, x_star)  # noqa: E731
    rows = []
    for i, name in enumerate(names):
        d = [torch.zeros_like(v) for v in values]
        if values[i].dim() == 0:
            d[i], h = torch.ones_like(values[i]), STEP * float(values[i])
        else:
            d[i][0], h = torch.tensor([0.3, -0.5, 1.0], dtype=torch.float64), STEP
        with torch.no_grad():
            fd = directional_difference(lambda v: float((c * solve(v)).sum()), values, d, h)
        implicit = float((grads[i] * d[i]).sum())
        rows.append({"parameter": name, "implicit": implicit, "difference": fd,
                     "relative_error": relative_error(implicit, fd), "adjoint_products": eq.stats.adjoint_products})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write DIR/rigid_check.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    begin = time.perf_counter()
    report = {}
    cases = [("minimal, translation", lambda: minimal(False), "held"),
             ("minimal, translation and rotation", lambda: minimal(True), "held"),
             ("lamellipodium 7 x 13, translation and rotation", lamellipodium, "local_root")]
    for label, make, reference in cases:
        rows = check(*make(), reference)
        report[label] = rows
        for row in rows:
            print(f"{label:48s} {row['parameter']:18s} implicit {row['implicit']: .8e}  difference "
                  f"{row['difference']: .8e}  relative error {row['relative_error']:.1e}")
    worst = max(row["relative_error"] for rows in report.values() for row in rows)
    print(f"largest relative error {worst:.1e} (bound {TOL:g}); {time.perf_counter() - begin:.0f} s")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "rigid_check.json").write_text(json.dumps(report, indent=1))
    if worst > TOL:
        print(f"error: a relative error {worst:.1e} exceeds {TOL:g}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
