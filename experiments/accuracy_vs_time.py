"""What accuracy costs in time: error against the wall time of energy + gradient.

    python experiments/accuracy_vs_time.py [--out runs/accuracy_vs_time] [--quick]
        [--threads 1] [--repeat 5] [--clock wall] [--sizes 9 17 33 65 129] [--studies bending model_problem]

Writes ``results.csv`` (one row per setting), ``pareto.png`` (bending: error against time,
log-log, one panel per case and dtype, one curve per rule), ``pareto_model_problem.png``
(one panel per case, every dtype in it), ``table.md`` (error and time of every
setting), ``cotangent_variants.md`` (the baseline's error with each choice of vertex
areas and of the free edges) and ``recommendation.md`` (the cheapest setting for each accuracy target, also
printed) into ``--out``.

Studies.  A study is a function ``study(config) -> list[dict]`` registered in ``STUDIES``;
each row names its ``study`` and ``case`` (one figure panel and one recommendation per
case), its ``method`` and ``setting`` (one curve per setting and dtype), the resolution
``n``, the ``seconds`` it cost and its relative ``error``; further columns are free
(``COLUMNS`` first, then any others, in the CSV).  The bending study:

* ``bending``: for the sinusoidal sheet and the hairpin (torchmembrane.surfaces) and
  n1 = n2 = n, the control points are fitted once per n (L2 projection, ``Membrane.fit``)
  and every rule (paper q = 1, 2, 4, 8; radon7 q = 1, 2; gauss 3x3 and 4x4 with q = 1) in
  float32 and float64 is timed on the forward + backward of Bending + AreaGlobal; the
  error is |int H^2 d sigma / exact - 1| from the same rule and dtype.  The cotangent
  baseline (torchmembrane.baselines.cotangent, vertices fn(s) on the same parameter grid,
  mixed areas, extrapolated boundary rows) is timed on its Willmore energy + mesh-area
  penalty, forward + backward, in the same interleaved rounds.
* ``lamellipodium`` (only when named): the section 5 scene's thickness and orientation
  histogram at 60 s against resolution and dt, three seeds each
  (experiments/lamellipodium_accuracy.py; run folders in ``OUT/lamellipodium``, resumed).
* ``model_problem``: the section 4 scene over resolution, rule, dtype and solver
  tolerance against a fine reference run (experiments/model_problem_accuracy.py; its run
  folders go to ``OUT/model_problem`` and are reused, about 40 min on one thread when
  none exists).  Its time is the solver wall time of the whole run.

Running a subset of the studies keeps the other studies' rows of ``OUT/results.csv``.

Timing: every job of one (case, n) is warmed up once, then the jobs run in interleaved
rounds (``--repeat`` of them) and the median is kept, so a busy machine slows all alike.
Compare ratios within one run, not absolute times across runs.

Recommendation: a setting (method, setting, dtype) meets a target at n if its error is
at most the target at n *and at every larger n of the sweep* (so a lucky cancellation at
one coarse n does not count); the cheapest such (setting, n) is recommended.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _set_thread_env(n: int) -> None:
    for var in _THREAD_VARS:
        os.environ[var] = str(n)


if __name__ == "__main__":  # thread counts of the BLAS pools are read when numpy and torch load
    _pre = argparse.ArgumentParser(add_help=False)
    _pre.add_argument("--threads", type=int, default=1)
    _set_thread_env(_pre.parse_known_args()[0].threads)

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torchmembrane as tm  # noqa: E402
from torchmembrane.baselines import cotangent  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling study modules, also when imported by path
import lamellipodium_accuracy  # noqa: E402
import model_problem_accuracy  # noqa: E402

TARGETS = (1e-2, 1e-3, 1e-4)
SIZES = (9, 17, 33, 65, 129)
QUICK_SIZES = (9, 17, 33)
COLUMNS = ("study", "case", "method", "setting", "dtype", "n", "h", "dof", "points", "seconds", "error",
           "value", "exact", "threads", "repeat", "clock", "date")

SPLINE_RULES = {
    "paper q=1": dict(rule="paper", q=1),
    "paper q=2": dict(rule="paper", q=2),
    "paper q=4": dict(rule="paper", q=4),
    "paper q=8": dict(rule="paper", q=8),
    "radon7 q=1": dict(rule="radon7", q=1),
    "radon7 q=2": dict(rule="radon7", q=2),
    "gauss 3x3": dict(rule="gauss", order=3, q=1),
    "gauss 4x4": dict(rule="gauss", order=4, q=1),
}
COTANGENT = "cotangent (mixed areas)"
SURFACES = {
    "sinusoidal sheet": tm.surfaces.SinusoidalSheet(),
    "hairpin": tm.surfaces.Hairpin(),
}
DTYPES = {"float64": torch.float64, "float32": torch.float32}
MU_BEND, MU_AREA = 82.0, 1e-3


@dataclasses.dataclass(frozen=True)
class Config:
    """What every study gets: the resolutions, dtypes and the timing protocol."""

    sizes: tuple[int, ...] = SIZES
    dtypes: tuple[str, ...] = tuple(DTYPES)
    repeat: int = 5
    threads: int = 1
    clock: str = "wall"
    quick: bool = False
    out: Path = Path("runs/accuracy_vs_time")  # studies that keep run folders put them under here

    def timer(self) -> Callable[[], float]:
        return time.perf_counter if self.clock == "wall" else time.process_time


def time_jobs(jobs: dict, config: Config) -> dict:
    """Median seconds of each job (a callable), warmed up once, in interleaved rounds."""
    clock = config.timer()
    for job in jobs.values():
        job()
    samples = {key: [] for key in jobs}
    for _ in range(config.repeat):
        for key, job in jobs.items():
            start = clock()
            job()
            samples[key].append(clock() - start)
    return {key: statistics.median(v) for key, v in samples.items()}


# ---------------------------------------------------------------------- the bending study
def _spline_job(mem: tm.Membrane, energy):
    def run():
        mem.zero_grad(set_to_none=True)
        total, _ = energy(mem())
        total.backward()

    return run


def _cotangent_job(vertices: torch.Tensor, mesh, target_area: float):
    x = vertices.detach().clone().requires_grad_(True)

    def run():
        x.grad = None
        bend = 2.0 * MU_BEND * cotangent.willmore_energy(x, mesh)
        area = tm.energies.area_global_penalty(cotangent.mesh_area(x, mesh), target_area, MU_AREA)
        (bend + area).backward()

    return run


def bending_study(config: Config) -> list[dict]:
    """Error of int H^2 d sigma on the reference surfaces against energy + gradient time."""
    rows = []
    for case, surface in SURFACES.items():
        energy = tm.energies.EnergySum(bending=tm.energies.Bending(MU_BEND),
                                       area=tm.energies.AreaGlobal(MU_AREA, surface.area))
        for n in config.sizes:
            fitted = tm.Membrane.fit(surface.fn, n, n, surface.L1, surface.L2, q=1)  # once per n, float64
            g = fitted.grid
            mesh = cotangent.grid_mesh(n, n, surface.L1, surface.L2)
            exact_vertices = cotangent.grid_vertices(surface.fn, mesh)
            jobs, info = {}, {}
            for dname in config.dtypes:
                dtype = DTYPES[dname]
                for setting, kwargs in SPLINE_RULES.items():
                    mem = tm.Membrane(g.n1, g.n2, g.x_max, g.L2, control_points=fitted.control_points, dtype=dtype, **kwargs)
                    with torch.no_grad():
                        geo = mem()
                        value = float((geo.mean_curvature**2 * geo.weights).sum())
                    jobs[(setting, dname)] = _spline_job(mem, energy)
                    info[(setting, dname)] = dict(method="spline", dof=g.num_control, points=mem.num_points, value=value)
                vertices = exact_vertices.to(dtype)
                with torch.no_grad():
                    value = float(cotangent.willmore_energy(vertices, mesh))
                jobs[(COTANGENT, dname)] = _cotangent_job(vertices, mesh, surface.area)
                info[(COTANGENT, dname)] = dict(method="cotangent", dof=mesh.num_vertices, points=mesh.num_vertices,
                                                value=value)
            seconds = time_jobs(jobs, config)
            for (setting, dname), extra in info.items():
                rows.append(dict(study="bending", case=case, setting=setting, dtype=dname, n=n,
                                 h=max(g.h1, g.h2), seconds=seconds[(setting, dname)],
                                 error=abs(extra["value"] / surface.willmore - 1), exact=surface.willmore,
                                 threads=config.threads, repeat=config.repeat, **extra))
    return rows


def cotangent_variants(sizes) -> str:
    """Markdown: error of every vertex-area and boundary choice of the baseline (float64, untimed:
    they cost the same), with the observed order log2(e(h) / e(h/2)) where n doubles."""
    lines = ["# Cotangent baseline: vertex areas and free edges", "",
             "Relative error of int H^2 d sigma (float64), observed order in brackets.  "
             "See torchmembrane/baselines/cotangent.py for the choices.", ""]
    for case, surface in SURFACES.items():
        lines += [f"## {case}", "", "| areas | boundary | " + " | ".join(f"n = {n}" for n in sizes) + " |",
                  "|---|---|" + "---|" * len(sizes)]
        for area in cotangent.VERTEX_AREAS:
            for boundary in cotangent.BOUNDARY_MODES:
                cells, prev = [], None
                for n in sizes:
                    mesh = cotangent.grid_mesh(n, n, surface.L1, surface.L2)
                    with torch.no_grad():
                        value = float(cotangent.willmore_energy(cotangent.grid_vertices(surface.fn, mesh), mesh,
                                                                area, boundary))
                    err = abs(value / surface.willmore - 1)
                    order = f" ({math.log2(prev[1] / err):.2f})" if prev and n == 2 * prev[0] - 1 and err > 0 else ""
                    cells.append(f"{err:.2e}{order}")
                    prev = (n, err)
                lines.append(f"| {area} | {boundary} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


#: name -> study; each returns rows with at least study, case, method, setting, dtype, n, seconds, error
STUDIES: dict[str, Callable[[Config], list[dict]]] = {
    "bending": bending_study,
    "model_problem": lambda config: model_problem_accuracy.model_problem_study(config, config.out / "model_problem"),
    # hours on 2 cores: only when named (--studies lamellipodium); its own table and figure go to OUT/lamellipodium
    "lamellipodium": lambda config: lamellipodium_accuracy.study_rows(
        lamellipodium_accuracy.lamellipodium_study(config.out / "lamellipodium", quick=config.quick)[1]),
}
DEFAULT_STUDIES = ("bending", "model_problem")
#: what a study's time is, and the unit its tables print it in: study -> (label, unit, seconds per unit)
TIME_LABELS = {
    "bending": ("energy + gradient time", "ms", 1e-3),
    model_problem_accuracy.STUDY: ("solver wall time of the whole run", "s", 1.0),
    lamellipodium_accuracy.STUDY: ("solver wall time of a run, mean over the seeds", "s", 1.0),
}


def _time_label(study: str) -> tuple[str, str, float]:
    return TIME_LABELS.get(study, ("time", "s", 1.0))


# ---------------------------------------------------------------------- outputs
def write_csv(rows: list[dict], path: Path) -> None:
    extra = sorted({k for r in rows for k in r} - set(COLUMNS))
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(COLUMNS) + extra, restval="")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def read_csv(path: Path) -> list[dict]:
    """Rows of a ``results.csv`` with numbers turned back into numbers (for ``--render-only``)."""
    ints, floats = {"n", "dof", "points", "threads", "repeat"}, {"h", "seconds", "error", "value", "exact"}
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k, v in list(r.items()):
            if v == "":
                continue
            if k in ints:
                r[k] = int(v)
            elif k in floats:
                r[k] = float(v)
    return rows


def _cases(rows):
    return list(dict.fromkeys((r["study"], r["case"]) for r in rows))


def _curves(rows, study, case):
    """(setting, dtype) -> rows sorted by n."""
    out = {}
    for r in rows:
        if r["study"] == study and r["case"] == case:
            out.setdefault((r["setting"], r["dtype"]), []).append(r)
    return {k: sorted(v, key=lambda r: r["n"]) for k, v in out.items()}


def reliable(curve: list[dict], target: float) -> list[dict]:
    """The rows of a curve (sorted by n) whose error and every finer one's are <= target."""
    out = []
    for k, r in enumerate(curve):
        if all(s["error"] <= target for s in curve[k:]):
            out.append(r)
    return out


def cheapest(rows, study, case, target, accept=lambda setting, dtype, method: True):
    best = None
    for (setting, dtype), curve in _curves(rows, study, case).items():
        if not accept(setting, dtype, curve[0]["method"]):
            continue
        for r in reliable(curve, target):
            if best is None or r["seconds"] < best["seconds"]:
                best = r
    return best


#: recommendation groups: name -> accept(setting, dtype, method)
GROUPS = {
    "spline, any rule": lambda s, d, m: m == "spline",
    "spline, float64": lambda s, d, m: m == "spline" and d == "float64",
    "spline, paper rule": lambda s, d, m: m == "spline" and s.startswith("paper"),
    "spline, high-order rule": lambda s, d, m: m == "spline" and not s.startswith("paper"),
    "cotangent baseline": lambda s, d, m: m == "cotangent",
}


def recommendation(rows, targets=TARGETS) -> str:
    lines = ["# Cheapest setting for each accuracy target", "",
             "A setting meets a target at n when its error is at most the target there and at every finer n "
             "of the sweep.  Times: bending, the median of energy + gradient in one run; model problem, the "
             "solver wall time of the whole run.  The last column is the time over that of the cheapest "
             "spline setting for the same target.", ""]
    for study, case in _cases(rows):
        label, unit, scale = _time_label(study)
        lines += [f"## {study}: {case}", "",
                  f"| target | group | setting | dtype | n | time ({unit}) | error | / cheapest spline |",
                  "|---|---|---|---|---|---|---|---|"]
        curves = _curves(rows, study, case)
        groups = {name: accept for name, accept in GROUPS.items()
                  if any(accept(s, d, c[0]["method"]) for (s, d), c in curves.items())}
        for target in targets:
            best = {name: cheapest(rows, study, case, target, accept) for name, accept in groups.items()}
            base = best["spline, any rule"]
            for name, r in best.items():
                if r is None:
                    finest = max(x["n"] for c in curves.values() for x in c)
                    lines.append(f"| {target:.0e} | {name} | not reached up to n = {finest} | | | | | |")
                    continue
                ratio = f"{r['seconds'] / base['seconds']:.1f}" if base is not None else ""
                lines.append(f"| {target:.0e} | {name} | {r['setting']} | {r['dtype']} | {r['n']} | "
                             f"{r['seconds'] / scale:.3g} | {r['error']:.1e} | {ratio} |")
        lines.append("")
    return "\n".join(lines)


def table(rows) -> str:
    """Markdown: per case, error and time (ms) of every setting and dtype at every n."""
    lines = []
    for study, case in _cases(rows):
        curves = _curves(rows, study, case)
        sizes = sorted({r["n"] for c in curves.values() for r in c})
        label, unit, scale = _time_label(study)
        lines += [f"## {study}: {case} (relative error / {label} in {unit})", "",
                  "| setting | dtype | " + " | ".join(f"n = {n}" for n in sizes) + " |",
                  "|---|---|" + "---|" * len(sizes)]
        for (setting, dtype), curve in curves.items():
            by_n = {r["n"]: r for r in curve}
            cells = [f"{by_n[n]['error']:.1e} / {by_n[n]['seconds'] / scale:.3g}" if n in by_n else "" for n in sizes]
            lines.append(f"| {setting} | {dtype} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def figure(rows, path: Path, targets=TARGETS, by_dtype: bool = True) -> None:
    """Error against time, log-log: one column per case, one curve per setting, and one row of
    panels per dtype (``by_dtype``) or every dtype in one panel (float32 curves dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = _cases(rows)
    dtypes = list(dict.fromkeys(r["dtype"] for r in rows)) if by_dtype else [None]
    settings = list(dict.fromkeys(r["setting"] for r in rows if r["method"] != "cotangent"))
    colors = {s: plt.cm.tab10(k % 10) for k, s in enumerate(settings)}
    width = 5.6 * len(cases) + 2.2
    fig, axes = plt.subplots(len(dtypes), len(cases), figsize=(width, 4.3 * len(dtypes)), squeeze=False)
    for row, dtype in enumerate(dtypes):
        for col, (study, case) in enumerate(cases):
            ax = axes[row][col]
            for (setting, dt), curve in _curves(rows, study, case).items():
                if dtype is not None and dt != dtype:
                    continue
                baseline = curve[0]["method"] == "cotangent"
                label = setting if dtype is not None else f"{setting} ({dt})"
                ax.loglog([r["seconds"] for r in curve], [max(r["error"], 1e-17) for r in curve],
                          color="black" if baseline else colors[setting], lw=2.2 if baseline else 1.3,
                          ls="--" if dt == "float32" and dtype is None else "-",
                          marker="s" if baseline else "o", ms=3.5, label=label)
                if baseline or dtype is None:
                    for r in curve:
                        ax.annotate(f"n={r['n']}", (r["seconds"], max(r["error"], 1e-17)), textcoords="offset points",
                                    xytext=(4, 3), fontsize=7)
            for t in targets:
                ax.axhline(t, color="grey", lw=0.6, ls=":")
            ax.set_title(f"{case} ({study})" + (f", {dtype}" if dtype else ""), fontsize=10)
            ax.set_xlabel(f"{_time_label(study)[0]} (s)")
            ax.set_ylabel("relative error")
            ax.grid(True, which="major", alpha=0.3)
    handles = {}
    for ax in axes.flat:  # every curve once, also those a panel lacks
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="center right", fontsize=8, frameon=False)
    threads = sorted({r.get("threads") for r in rows})
    sizes = sorted({r["n"] for r in rows})
    dates = "/".join(sorted({str(r.get("date", datetime.date.today())) for r in rows}))
    fig.suptitle(f"Accuracy against time ({dates}, {os.cpu_count()} cores, "
                 f"{'/'.join(map(str, threads))} thread(s); points along a curve: n = {', '.join(map(str, sizes))})",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 2.2 / width, 0.96))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _demote(markdown: str) -> str:
    """Every heading one level down (to nest a file's sections under another heading)."""
    return "\n".join("#" + line if line.startswith("#") else line for line in markdown.splitlines())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/accuracy_vs_time"))
    parser.add_argument("--quick", action="store_true", help=f"n in {QUICK_SIZES}, one round (for tests)")
    parser.add_argument("--sizes", type=int, nargs="+")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeat", type=int)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    parser.add_argument("--studies", nargs="+", choices=sorted(STUDIES), default=list(DEFAULT_STUDIES),
                        help="default: bending model_problem (lamellipodium only when named: hours)")
    parser.add_argument("--render-only", action="store_true",
                        help="measure nothing: redraw the figure and tables from OUT/results.csv")
    parser.add_argument("--docs", type=Path, metavar="PREFIX",
                        help="also write PREFIX.md (recommendation, table, variants) and PREFIX.png, "
                             "e.g. docs/accuracy_vs_time (runs/ is not committed)")
    args = parser.parse_args(argv)
    sizes = tuple(args.sizes) if args.sizes else (QUICK_SIZES if args.quick else SIZES)
    repeat = args.repeat if args.repeat is not None else (1 if args.quick else 5)
    config = Config(sizes=sizes, repeat=repeat, threads=args.threads, clock=args.clock, quick=args.quick, out=args.out)
    if args.render_only:
        rows = read_csv(args.out / "results.csv")
    else:
        previous = torch.get_num_threads()  # restored: main() may run inside another process (the tests)
        torch.set_num_threads(args.threads)
        try:
            rows = [r for name in args.studies for r in STUDIES[name](config)]
        finally:
            torch.set_num_threads(previous)
        for r in rows:
            for key, value in (("threads", args.threads), ("repeat", repeat), ("clock", args.clock),
                               ("date", str(datetime.date.today()))):
                r.setdefault(key, value)
        args.out.mkdir(parents=True, exist_ok=True)
        measured = {r["study"] for r in rows}
        if (args.out / "results.csv").exists():  # keep the rows of the studies not run this time
            rows = [r for r in read_csv(args.out / "results.csv") if r["study"] not in measured] + rows
        write_csv(rows, args.out / "results.csv")
    figures = {}
    for study in dict.fromkeys(r["study"] for r in rows):
        suffix = "" if study == "bending" else "_" + study.replace(" ", "_")
        figures[study] = suffix
        figure([r for r in rows if r["study"] == study], args.out / f"pareto{suffix}.png", by_dtype=study == "bending")
    text = recommendation(rows)
    bending_sizes = sorted({r["n"] for r in rows if r["study"] == "bending"})

    def seen(key):
        return "/".join(map(str, sorted({r.get(key) for r in rows}, key=str)))

    header = (f"Measured {seen('date')} on {os.cpu_count()} cores ({platform.machine()}), "
              f"{seen('threads')} thread(s), {seen('clock')} clock; bending: median of "
              f"{'/'.join(map(str, sorted({r['repeat'] for r in rows if r['study'] == 'bending'})))}, "
              f"n in {bending_sizes}.\n\n")
    (args.out / "recommendation.md").write_text(header + text + "\n")
    (args.out / "table.md").write_text(header + table(rows) + "\n")
    variants = cotangent_variants(bending_sizes) if bending_sizes else ""
    if variants:
        (args.out / "cotangent_variants.md").write_text(variants + "\n")
    if args.docs is not None:
        import shutil

        args.docs.parent.mkdir(parents=True, exist_ok=True)
        images = ""
        for study, suffix in figures.items():
            target = args.docs.with_name(args.docs.name + suffix + ".png")
            shutil.copyfile(args.out / f"pareto{suffix}.png", target)
            images += f"![error against time, {study}]({target.name})\n\n"
        measures = (model_problem_accuracy.DESCRIPTION + "\n\n"
                    if model_problem_accuracy.STUDY in figures else "")
        doc = (f"# What accuracy costs in time\n\nRegenerate with `python experiments/accuracy_vs_time.py "
               f"--docs {args.docs}`.  {header}{images}{measures}"
               + _demote(text) + "\n\n## Error and time of every setting\n\n" + _demote(table(rows)) + "\n\n"
               + _demote(variants) + "\n")
        args.docs.with_suffix(".md").write_text(doc)
    print(header + text)
    return rows


if __name__ == "__main__":
    main()
