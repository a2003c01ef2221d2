"""The lamellipodium (paper section 5) in the accuracy-for-time study: thickness and orientation against h and dt.

    python experiments/lamellipodium_accuracy.py --out DIR [--duration 60] [--seeds 0 1 2] [--jobs 1]
                                                 [--report-only] [--quick]

Two sweeps of the shipped scene (experiments/scenes/lamellipodium.toml), each over three
settings and every seed:

* ``resolution``: n1 x n2 = 9 x 17, 13 x 25 (the scene's), 17 x 33 at dt = 0.1 s;
* ``time step``: dt = 0.2, 0.1 (the scene's), 0.05 s at 13 x 25.

Each (setting, seed) runs into its own folder ``DIR/runs/<slug>_seed<k>``; a folder whose
``summary.json`` exists is not run again and one with checkpoints resumes (bitwise), so an
interrupted study continues where it stopped.  Measured at ``--duration`` (default 60 s,
the recorded step nearest it):

* ``thickness``: nm, the distance between the sheets 150 nm behind the front
  (experiments/lamellipodium.py).  Per setting the mean and standard deviation over the
  seeds; the error is |mean - mean_ref| / mean_ref, with the standard error of the
  difference beside it: the runs are stochastic, and a difference below about twice that
  is not resolved by the seeds;
* ``orientation``: the histogram of the uncapped filaments' angles within 100 nm of the
  front, pooled over the seeds; the error is the total-variation distance
  (1/2) sum |p - p_ref| to the reference's.  Its noise floor is the mean distance between
  two seeds' histograms of the reference setting.

The reference of each sweep is its finest setting (17 x 33; dt = 0.05 s).  Times are the
solver wall time of a run (``summary.json`` ``wall_time``), the mean over the seeds.
Writes ``DIR/study.json`` (every run and every setting), ``DIR/table.md`` and
``DIR/accuracy.png``.  ``--report-only`` runs nothing and reports the runs finished so far.
Exit code 0, or 3 when steps missed their tolerance, 1 when a run failed (its checkpoints kept).
``--quick``: 7 x 13 and 9 x 17, dt 0.1 and 0.05, 0.3 s, seeds 0 and 1 (for the tests).
In accuracy_vs_time.py this is the study ``lamellipodium``.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import copy
import dataclasses
import itertools
import json
import math
import multiprocessing
import os
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SCENE = HERE / "scenes" / "lamellipodium.toml"
STUDY = "lamellipodium"
CASES = ("thickness", "orientation")


@dataclasses.dataclass(frozen=True)
class Setting:
    """One point of a sweep: the grid and the time step."""

    sweep: str
    n1: int
    n2: int
    dt: float

    @property
    def slug(self) -> str:
        return f"{self.n1}x{self.n2}_dt{self.dt:g}"

    @property
    def label(self) -> str:
        return f"{self.n1} x {self.n2}, dt {self.dt:g} s"


def settings(quick: bool) -> list[Setting]:
    """The two sweeps, finest (the reference) last in each."""
    if quick:
        return [Setting("resolution", 7, 13, 0.1), Setting("resolution", 9, 17, 0.1),
                Setting("time step", 7, 13, 0.1), Setting("time step", 7, 13, 0.05)]
    return ([Setting("resolution", n1, n2, 0.1) for n1, n2 in ((9, 17), (13, 25), (17, 33))]
            + [Setting("time step", 13, 25, dt) for dt in (0.2, 0.1, 0.05)])


def scene_data(setting: Setting, seed: int, duration: float) -> dict:
    """The shipped scene with the setting's grid and dt, the seed and the duration; no figures or TensorBoard."""
    data = copy.deepcopy(tomllib.loads(SCENE.read_text()))
    data["membrane"].update(n1=setting.n1, n2=setting.n2)
    data["time"].update(dt=setting.dt, t_end=duration)
    data["seed"] = seed
    data["output"].update(figures=False, tensorboard=False, mesh_every=10**6)
    return data


def run_one(setting: Setting, seed: int, duration: float, folder: str) -> dict:
    """Run (or resume, or read back) one setting and seed; its measures at ``duration``."""
    import torch

    from lamellipodium import filament_states, measure
    from torchmembrane.io.checkpoint import list_checkpoints, write_json_atomic
    from torchmembrane.simulation.runner import run_scene
    from torchmembrane.simulation.scene import Scene

    out = Path(folder)
    done = out / "summary.json"  # run_scene's at the end of the run, then with the measures added
    if not done.exists():
        torch.set_num_threads(1)
        scene = Scene.from_dict(scene_data(setting, seed, duration))
        resume = out.exists() and bool(list_checkpoints(out / "checkpoints"))
        summary = run_scene(scene, out, resume=resume, overwrite=not resume and out.exists(), progress=False)
        if summary.get("stopped"):
            raise RuntimeError(f"{out}: the run stopped at step {summary['step']}")
    summary = json.loads(done.read_text())
    if not isinstance(summary.get("time"), list):  # the run finished but was stopped before its measures
        summary.update(measure(out, filament_states(out), 150.0))
        write_json_atomic(done, summary)
    times = summary["time"]
    at = min(range(len(times)), key=lambda i: abs(times[i] - duration))
    hist = summary["orientation_hist"][max(summary["orientation_hist"], key=float)]  # the one at the end
    return {"sweep": setting.sweep, "setting": setting.label, "slug": setting.slug, "seed": seed,
            "time": times[at], "thickness": summary["thickness"][at], "wall_time": summary["wall_time"],
            "steps": summary.get("steps"), "converged_steps": summary.get("converged_steps"),
            "edges": hist["edges"], "counts": hist["counts"]}


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
    """(1/2) sum |p/|p| - q/|q||, the total-variation distance of two histograms (counts, same edges)."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    if p.sum() == 0 or q.sum() == 0:
        return math.nan
    return 0.5 * float(np.abs(p / p.sum() - q / q.sum()).sum())


def summarize(runs: list[dict], references: dict[str, str] | None = None) -> list[dict]:
    """Per setting: thickness mean, sd, error and standard error against the sweep's reference; orientation TV.

    ``references`` (sweep -> setting label): default the last setting of each sweep in ``runs``.  A sweep
    whose reference has no runs (yet) gets NaN for every comparison.
    """
    out = []
    for sweep, group in itertools.groupby(runs, key=lambda r: r["sweep"]):
        group = list(group)
        labels = list(dict.fromkeys(r["setting"] for r in group))
        by = {label: [r for r in group if r["setting"] == label] for label in labels}
        reference = labels[-1] if references is None else references[sweep]
        ref = by.get(reference, [])
        ref_t = np.array([r["thickness"] for r in ref]) if ref else np.full(1, math.nan)
        ref_counts = np.sum([r["counts"] for r in ref], axis=0) if ref else None
        pairs = [total_variation(a["counts"], b["counts"]) for a, b in itertools.combinations(ref, 2)]
        floor = float(np.nanmean(pairs)) if pairs else math.nan
        for label in labels:
            rows = by[label]
            t = np.array([r["thickness"] for r in rows])
            diff = float(t.mean() - ref_t.mean())
            se = math.sqrt(t.var(ddof=1) / len(t) + ref_t.var(ddof=1) / len(ref_t)) if min(len(t), len(ref_t)) > 1 \
                else math.nan
            counts = np.sum([r["counts"] for r in rows], axis=0)
            tv = total_variation(counts, ref_counts) if ref else math.nan
            out.append({"sweep": sweep, "setting": label, "reference": label == reference, "seeds": len(rows),
                        "thickness_mean": float(t.mean()), "thickness_sd": float(t.std(ddof=1)) if len(t) > 1 else 0.0,
                        "thickness_diff": diff, "thickness_se": se,
                        "thickness_error": abs(diff) / float(ref_t.mean()),
                        "orientation_tv": tv, "orientation_floor": floor,
                        "wall_time": float(np.mean([r["wall_time"] for r in rows])),
                        "unconverged": int(sum((r["steps"] or 0) - (r["converged_steps"] or 0) for r in rows)),
                        "steps": int(sum(r["steps"] or 0 for r in rows))})
    return out


#: accuracy targets of the recommendation: relative error of the thickness at the end against the reference
TARGETS = (0.10, 0.05, 0.02)


def meets(row: dict, target: float) -> bool:
    """Whether a setting's thickness is within ``target`` of its reference's with 95 % confidence, and its
    orientation histogram within the reference's own seed-to-seed spread: (|diff| + 2 se) / reference <=
    target and TV <= the floor.  The reference meets every target (against itself)."""
    if row["reference"]:
        return True
    reference = row["thickness_mean"] - row["thickness_diff"]
    bound = (abs(row["thickness_diff"]) + 2 * row["thickness_se"]) / reference
    return bool(bound <= target and row["orientation_tv"] <= row["orientation_floor"])


def recommend(rows: list[dict], targets=TARGETS) -> list[str]:
    """Per sweep and accuracy target (:data:`TARGETS`), the cheapest setting that :func:`meets` it."""
    lines = []
    for sweep, group in itertools.groupby(rows, key=lambda r: r["sweep"]):
        group = list(group)
        if not any(r["reference"] for r in group):
            lines.append(f"- **{sweep}**: none yet; the reference has not finished.")
            continue
        for target in targets:
            best = min((r for r in group if meets(r, target)), key=lambda r: r["wall_time"])
            lines.append(f"- **{sweep}, thickness within {target:.0%}**: {best['setting']} "
                         f"({best['wall_time']:.0f} s a run): "
                         + ("the reference itself; no cheaper setting is shown to be that close to it."
                            if best["reference"] else
                            f"{best['thickness_diff']:+.1f} nm from the reference (standard error "
                            f"{best['thickness_se']:.1f} nm, {best['thickness_error']:.1%}), orientation distance "
                            f"{best['orientation_tv']:.3f} against the seeds' own {best['orientation_floor']:.3f}."))
    return lines


def table(rows: list[dict], duration: float) -> str:
    head = (f"| sweep | setting | seeds | thickness at {duration:g} s (nm) | difference to the reference (nm) | "
            "relative error | orientation distance (seeds' own) | wall time a run (s) | unconverged steps |\n"
            "|---|---|---|---|---|---|---|---|---|")
    body = [f"| {r['sweep']} | {r['setting']}{' (reference)' if r['reference'] else ''} | {r['seeds']} | "
            f"{r['thickness_mean']:.1f} +- {r['thickness_sd']:.1f} | {r['thickness_diff']:+.1f} +- "
            f"{r['thickness_se']:.1f} | {r['thickness_error']:.3f} | {r['orientation_tv']:.3f} "
            f"({r['orientation_floor']:.3f}) | {r['wall_time']:.0f} | {r['unconverged']} of {r['steps']} |"
            for r in rows]
    return "\n".join([head, *body])


def plot(rows: list[dict], runs: list[dict], path: Path) -> None:
    """Left: the thickness of each setting (mean, bars two standard deviations over the seeds) against the
    wall time of a run, one curve per sweep.  Right: each setting's orientation histogram, pooled over the
    seeds and normalized, the references drawn thick."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.6), constrained_layout=True)
    axes = fig.subplots(1, 2)
    for sweep, marker in (("resolution", "o"), ("time step", "s")):
        group = [r for r in rows if r["sweep"] == sweep]
        if not group:
            continue
        x = [r["wall_time"] for r in group]
        axes[0].errorbar(x, [r["thickness_mean"] for r in group], yerr=[2 * r["thickness_sd"] for r in group],
                         marker=marker, capsize=3, label=sweep)
        for r, xi in zip(group, x):
            axes[0].annotate(r["setting"] + (" (reference)" if r["reference"] else ""), (xi, r["thickness_mean"]),
                             fontsize=7, xytext=(4, 4), textcoords="offset points")
    axes[0].set(xscale="log", xlabel="wall time of a run (s)", ylabel="thickness at the end (nm), bars: 2 sd",
                title="thickness against cost")
    shown = set()
    for r in rows:
        if r["setting"] in shown:
            continue
        shown.add(r["setting"])
        mine = [q for q in runs if q["setting"] == r["setting"] and q["sweep"] == r["sweep"]]
        counts = np.sum([q["counts"] for q in mine], axis=0).astype(float)
        edges = np.asarray(mine[0]["edges"])
        if counts.sum() == 0:
            continue
        centres = 0.5 * (edges[1:] + edges[:-1])
        axes[1].step(centres, counts / counts.sum(), where="mid", lw=2.2 if r["reference"] else 1.2,
                     label=f"{r['setting']} ({len(mine)} seeds)")
    axes[1].set(xlabel="angle to the protrusion direction (degrees)", ylabel="fraction of uncapped ends",
                title="orientation histogram at the end, pooled over the seeds")
    for ax in axes:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)


def lamellipodium_study(out: Path, duration: float = 60.0, seeds=(0, 1, 2), jobs: int = 1,
                        quick: bool = False, report_only: bool = False) -> tuple[list[dict], list[dict]]:
    """Run (or read back) every setting and seed; (runs, per-setting rows), also written to ``out``.

    ``report_only``: run nothing, and report the runs that are finished (a setting with fewer than
    two of its seeds done is left out; a sweep without its reference has no comparisons).
    """
    if quick:
        duration, seeds = min(duration, 0.3), tuple(seeds)[:2]
    grid = settings(quick)
    # the scene's own setting is in both sweeps: one run per (grid, dt, seed), read back into both
    tasks = {(s.slug, k): (s, k, duration, str(out / "runs" / f"{s.slug}_seed{k}")) for s in grid for k in seeds}
    if report_only:
        _worker_path()
        done = {key: run_one(*task) for key, task in tasks.items() if (Path(task[3]) / "summary.json").exists()}
    else:
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=context,
                                                    initializer=_worker_init,
                                                    initargs=(os.getpid(),)) as pool:
            done = dict(zip(tasks, pool.map(run_one, *zip(*tasks.values()))))
    runs = [{**done[(s.slug, k)], "sweep": s.sweep} for s in grid for k in seeds if (s.slug, k) in done]
    seeds_done = {s.label: sum((s.slug, k) in done for k in seeds) for s in grid}
    runs = [r for r in runs if seeds_done[r["setting"]] >= 2]
    if not runs:
        raise RuntimeError(f"{out}: no setting has two seeds finished yet")
    rows = summarize(runs, references={s.sweep: s.label for s in grid})  # the last of each sweep
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.json").write_text(json.dumps({"duration": duration, "seeds": list(seeds), "runs": runs,
                                                "settings": rows}, indent=1))
    text = table(rows, duration) + "\n\nRecommendation:\n" + "\n".join(recommend(rows)) + "\n"
    (out / "table.md").write_text(text)
    plot(rows, runs, out / "accuracy.png")
    return runs, rows


def study_rows(rows: list[dict]) -> list[dict]:
    """The per-setting rows in accuracy_vs_time.py's format (study, case, method, setting, n, seconds, error)."""
    out = []
    for r in rows:
        n = int(r["setting"].split(" x ")[0])
        for case, error in (("thickness", r["thickness_error"]), ("orientation", r["orientation_tv"])):
            out.append({"study": STUDY, "case": case, "method": r["sweep"], "setting": r["setting"],
                        "dtype": "float64", "n": n, "seconds": r["wall_time"], "error": error})
    return out


def _worker_path() -> None:
    sys.path.insert(0, str(HERE))  # the sibling script lamellipodium.py


def _worker_init(parent: int) -> None:
    """A pool worker's start: the sibling script on the path, and a watch on the study's process."""
    _worker_path()
    exit_with_parent(parent)


def exit_with_parent(parent: int, poll: float = 1.0) -> threading.Thread:
    """Exit this process (code 1) once ``parent`` is no longer its parent.

    A pool worker outlives a study killed by SIGTERM or SIGKILL: it is re-parented and would take
    the next queued run.  Leaving at once is safe, as the runs write their checkpoints atomically
    and the next study resumes them.
    """
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll)
        os._exit(1)

    thread = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    thread.start()
    return thread


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time, one thread each")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--report-only", action="store_true",
                        help="run nothing: the table and figure of the runs finished so far")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if len(set(args.seeds)) < 2:
        parser.error("--seeds needs at least two different seeds (the spread between them is the noise)")
    try:
        _, rows = lamellipodium_study(args.out, args.duration, tuple(args.seeds), args.jobs, args.quick,
                                      args.report_only)
    except (RuntimeError, FloatingPointError) as error:  # a run that failed keeps its checkpoints
        print(f"lamellipodium_accuracy: {error}", file=sys.stderr)
        return 1
    print((args.out / "table.md").read_text())
    unconverged = sum(r["unconverged"] for r in rows)
    if unconverged:  # as torchmembrane run: done, but not every step an equilibrium
        print(f"lamellipodium_accuracy: {unconverged} steps of the runs missed their tolerance (table.md)",
              file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
