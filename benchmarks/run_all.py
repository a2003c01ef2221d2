"""Run every benchmark and write their tables to benchmarks/README.md.

    python benchmarks/run_all.py [--out benchmarks/README.md] [--threads 1] [--only NAME ...] [--quick]

Each benchmark is a script of this folder that prints a markdown table; it runs as its own
subprocess (so its thread settings take effect before numpy and torch load) and its
output is copied into the README under a heading, with the command line, the date and
the commit.  Ratios inside one table come from one run; absolute times of different
tables (or different runs) are not comparable on a shared machine.

Each benchmark's part of the README lies between the lines ``<!-- run_all: NAME -->`` and
``<!-- /run_all: NAME -->``.  Where ``--out`` exists, a run replaces the parts of the
benchmarks it ran and nothing else: the other tables, the header and the notes written
between the parts stay as they are (a part the file lacks is added at its end), and so does
the part of a benchmark that failed.  Only a new file gets the header, with the machine.

To add a benchmark, append a ``Benchmark`` to ``BENCHMARKS``.  ``--quick`` runs every
benchmark at toy sizes (for the tests) and needs an ``--out`` of its own.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """One entry: ``python benchmarks/<script> <args> --threads T``.

    Attributes:
        name: heading in the README (also the key of ``--only``).
        script: file name in benchmarks/.
        description: one or two sentences above the table.
        args: arguments of the full run.
        quick_args: arguments of the ``--quick`` run (toy sizes).
    """

    name: str
    script: str
    description: str
    args: tuple[str, ...] = ()
    quick_args: tuple[str, ...] = ()


BENCHMARKS: list[Benchmark] = [
    Benchmark(
        "core",
        "bench_core.py",
        "Basis products, forward and forward + backward of the core at n1 = n2 = 129, q = 4, "
        "against a plain scipy.sparse product.",
        args=("--n", "129", "--q", "4", "--repeat", "5"),
        quick_args=("--n", "9", "--q", "2", "--repeat", "1"),
    ),
    Benchmark(
        "scaling",
        "bench_scaling.py",
        "Energy + gradient (Bending + AreaGlobal) against resolution, paper rule q = 4: "
        "the time per point should stay flat (linear growth); with freed memory kept (torchmembrane.runtime, "
        "as the entry points run) beside glibc's malloc defaults, measured in a child process.",
        args=("--sizes", "17", "33", "65", "129", "--q", "4", "--repeat", "5"),
        quick_args=("--sizes", "9", "17", "33", "--q", "2", "--repeat", "1"),
    ),
    Benchmark(
        "distance",
        "bench_distance.py",
        "The obstacle terms (distance search + Push + Tether) against the number of obstacles, "
        "relative to the bending energy's forward + backward.",
        args=("--n", "129", "--q", "4", "--repeat", "5"),
        quick_args=("--n", "9", "--q", "2", "--repeat", "1", "--sizes", "10", "100"),
    ),
    Benchmark(
        "solver",
        "bench_solver.py",
        "One quasistatic step of the section 4 scene (tethered_obstacles.toml; steps ending at t = 0.1, 0.6, "
        "1.5 s), from the same state to the same gradient tolerance: our preconditioned L-BFGS and our Newton "
        "with the exact Hessian against torch.optim.LBFGS (strong Wolfe) and scipy's L-BFGS-B.  One inner "
        "minimization on the frozen problem, without the elastic predictor, so the obstacle starts 10 nm "
        "inside the membrane (E = 1e5 pN nm): the start where Newton is weakest.",
        args=(),
        quick_args=("--quick", "--n1", "9", "--n2", "13", "--no-write"),
    ),
    Benchmark(
        "scene",
        "bench_scene.py",
        "The section 4 scene: the solver's time per quasistatic step against resolution (relaxation, then "
        "three 0.1 s steps of the growing bulge), and the whole scene from 0 to 3 s at the shipped resolution, "
        "with the shipped Newton beside the L-BFGS it replaced (benchmarks/_scenes.py).  The two settle in "
        "different equilibria (docs/model.md, \"why Newton and L-BFGS end apart\"), so their rupture times "
        "differ by more than the solve tolerance explains; the same F_max (2.1 pN) for both.",
        args=(),
        quick_args=("--quick",),
    ),
    Benchmark(
        "newton",
        "bench_newton.py",
        "Newton with the exact sparse Hessian (solver.method = \"newton\") beside the preconditioned L-BFGS "
        "(the solver's default, which the section 4 scene used before issue 16) and beside itself with the "
        "compiled kernels off (newton-torch: TORCHMEMBRANE_NATIVE=off, the torch code alone) on the section 4 "
        "scene, per step with where the time goes, and one Newton step against resolution.",
        args=("--t-end", "0.5"),
        quick_args=("--quick",),
    ),
    Benchmark(
        "sweep",
        "bench_sweep.py",
        "Sweep throughput: runs per minute of the minimal scene (shortened to t_end = 0.3 s) on a LocalCluster "
        "of 1 and of 2 worker processes, one after the other in one run, with where the time goes (the task, "
        "the solver's steps, the idle worker time that holds the imports and the scheduling), and one "
        "`torchmembrane run` subprocess for the cost a shell loop pays per run.",
        args=("--runs", "8", "--t-end", "0.3"),
        quick_args=("--quick",),
    ),
    Benchmark(
        "lamellipodium",
        "bench_lamellipodium.py",
        "The lamellipodium scene (issue 17): wall time per simulated second after the relaxation, split into "
        "the membrane solve, the distance queries and the filament step, for 100, 1000 and 10000 filaments at "
        "t = 0 (goals: the 120 s run in under 10 minutes on one thread; filament step and distances under a "
        "fifth of the total at 1000 filaments).",
        args=("--counts", "100", "1000", "10000", "--steps", "3"),
        quick_args=("--quick",),
    ),
    Benchmark(
        "implicit",
        "bench_implicit.py",
        "One gradient through an equilibrium (issue 19) on the minimal scene, six parameters: the implicit "
        "adjoint's backward pass (torchmembrane.implicit) against differentiating by unrolling the Newton "
        "solver, in units of one forward solve, and how far the unrolled gradient is from the implicit one.",
        args=("--sizes", "9", "13", "17"),
        quick_args=("--quick",),
    ),
]


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                               text=True, timeout=10)
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_one(bench: Benchmark, threads: int, quick: bool, timeout: float) -> tuple[str, str, bool, float]:
    """(command line, markdown or error text, ok, seconds) of one benchmark."""
    argv = [sys.executable, str(HERE / bench.script), *(bench.quick_args if quick else bench.args),
            "--threads", str(threads)]
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(threads)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    shown = "python " + " ".join([f"benchmarks/{bench.script}", *argv[2:]])
    start = time.perf_counter()
    try:
        proc = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return shown, f"timed out after {timeout:.0f} s", False, time.perf_counter() - start
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
        return shown, f"failed (exit {proc.returncode}):\n\n```\n{tail}\n```", False, seconds
    text = proc.stdout.strip()
    # the scripts open with a level-1 heading; inside the README it is a level-3 one
    lines = [("### " + line[2:]) if line.startswith("# ") else line for line in text.splitlines()]
    return shown, "\n".join(lines), True, seconds


def cpu_name() -> str:
    """The processor's model name (/proc/cpuinfo on Linux; platform.processor() elsewhere), or "unknown CPU"."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def begin_marker(name: str) -> str:
    return f"<!-- run_all: {name} -->"


def end_marker(name: str) -> str:
    return f"<!-- /run_all: {name} -->"


def part(bench: Benchmark, shown: str, text: str, seconds: float, stamp: str) -> str:
    """The README's part of one benchmark, between its markers: heading, description, command, table."""
    return "\n".join([begin_marker(bench.name), f"## {bench.name}", "", bench.description, "",
                      f"`{shown}` ({seconds:.0f} s; {stamp})", "", text, end_marker(bench.name)])


def header(threads: int, quick: bool) -> str:
    """The top of a new README: what regenerates it and the machine it ran on."""
    import torch

    lines = [
        "# Benchmarks",
        "",
        "Regenerate with `python benchmarks/run_all.py` (every table below, in one go), or one table with "
        "`--only NAME`: each table is replaced in place, the notes between them kept.",
        "",
        f"* first written: {datetime.date.today()}; each table gives its own date and commit",
        f"* machine: {os.cpu_count()} cores ({platform.machine()}, {cpu_name()}), {platform.system()} {platform.release()}",
        f"* threads per benchmark: {threads}; Python {platform.python_version()}, torch {torch.__version__}",
        "* ratios within one table come from one run (interleaved where the script says so); "
        "absolute times of different tables are not comparable on a shared machine.",
        "",
    ]
    if quick:
        lines += ["**--quick run at toy sizes: not a measurement to keep.**", ""]
    return "\n".join(lines)


def splice(existing: str, parts: dict[str, str]) -> str:
    """``existing`` with the part of each benchmark in ``parts`` (name -> text with its markers) replaced.

    Text outside the replaced parts is kept as it is; a part ``existing`` lacks is appended.
    Raises ValueError when a benchmark's markers are not one begin followed by one end.
    """
    out = existing
    for name, text in parts.items():
        begin, end = begin_marker(name), end_marker(name)
        starts, ends = out.count(begin), out.count(end)
        if starts == 0 and ends == 0:
            out = out.rstrip("\n") + "\n\n" + text + "\n"
            continue
        i, j = out.find(begin), out.find(end)
        if starts != 1 or ends != 1 or j < i:
            raise ValueError(f"the README's markers of {name!r} are broken: want one {begin!r} before one {end!r}, "
                             f"found {starts} and {ends}")
        out = out[:i] + text + out[j + len(end):]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "README.md")
    # one thread: on a 2-core machine shared with other jobs a 2-thread pool spends its time
    # waiting for the busy core (bench_scaling measured n = 33 slower per point than n = 129)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--only", nargs="+", choices=[b.name for b in BENCHMARKS])
    parser.add_argument("--quick", action="store_true", help="toy sizes, to check that every benchmark runs")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per benchmark")
    args = parser.parse_args(argv)
    if args.quick and args.out.resolve() == (HERE / "README.md").resolve():
        parser.error("--quick measures toy sizes, not tables to keep: give --out FILE other than benchmarks/README.md")
    chosen = [b for b in BENCHMARKS if args.only is None or b.name in args.only]
    results = []
    for bench in chosen:
        results.append((bench, run_one(bench, args.threads, args.quick, args.timeout)))
        shown, _, ok, seconds = results[-1][1]
        print(f"{'ok' if ok else 'FAILED'}: {shown} ({seconds:.0f} s)", file=sys.stderr)
    stamp = f"{datetime.date.today()}, commit {_git_commit()}"
    parts = {bench.name: part(bench, shown, text, seconds, stamp) for bench, (shown, text, _, seconds) in results}
    existing = args.out.read_text() if args.out.exists() else header(args.threads, args.quick)
    # a benchmark that failed keeps the table it had (its error is on stderr and in the exit code); where
    # the README has none, the error goes in its place
    kept = {bench.name for bench, (_, _, ok, _) in results if not ok and begin_marker(bench.name) in existing}
    for name in kept:
        print(f"kept the README's earlier table of {name!r}: this run of it failed", file=sys.stderr)
    text = splice(existing, {name: value for name, value in parts.items() if name not in kept})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, args.out)  # atomic: an interrupted run leaves the old README
    print("\n\n".join(parts.values()))
    return 0 if all(ok for _, (_, _, ok, _) in results) else 1


if __name__ == "__main__":
    sys.exit(main())
