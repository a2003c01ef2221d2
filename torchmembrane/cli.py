"""The torchmembrane command line: run, sweep, describe, render, export.

    torchmembrane run SCENE --out DIR [--resume | --overwrite] [--device cpu|cuda] [--threads N]
    torchmembrane describe SCENE
    torchmembrane sweep SCENE --vary KEY=V1,V2,... [--vary ...] [--seeds N] --out DIR [--scheduler ADDRESS] [--workers N]
    torchmembrane render DIR
    torchmembrane export DIR [--format ply|obj|stl] [--dir TARGET]
    torchmembrane --version            (also: python -m torchmembrane ...)

stdout carries only the result (the run's JSON summary, the sweep's counts, the paths
written); messages, warnings and the progress bar go to stderr.  Exit codes:

    0    done
    1    the run failed (a non-finite energy, a disk that is full or read-only, ...); for a sweep:
         some runs failed (each one's error is in sweep.csv)
    2    bad input: the scene, the arguments, a run folder that cannot be used as asked, a sweep
         key or value, a scheduler that cannot be reached, a bad TORCHMEMBRANE_* setting
    3    the run finished, but some steps did not converge (listed on stderr); for a sweep: every
         run finished, some with steps that did not converge
    130  stopped by SIGINT, 143 by SIGTERM: checkpointed; the message says how to resume
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import warnings
from pathlib import Path

EXIT_FAILED, EXIT_BAD_INPUT, EXIT_UNCONVERGED = 1, 2, 3


class UsageError(ValueError):
    """A command-line argument that cannot work (exit 2)."""


def _device(name: str | None):
    """The torch device of ``--device``, refused with a clear message when it is not there."""
    import torch

    if name is None:
        return None
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise UsageError(f"--device {name!r} is not a torch device (for example cpu, cuda, cuda:1)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {name}: CUDA is not available here (torch {torch.__version__})")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise UsageError(f"--device {name}: there are only {torch.cuda.device_count()} CUDA devices")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise UsageError(f"--device {name}: MPS is not available here")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise UsageError(f"--device {name}: only cpu, cuda and mps are supported")
    return device


def _load(path: str):
    from .simulation.scene import load_scene

    return load_scene(path)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _describe_scene(scene, run) -> list[str]:
    """The lines of ``describe`` about the scene: grid, sizes, obstacles, time and solver."""
    m, mem, s = scene.membrane, run.membrane, scene.solver
    order = f", order = {m.order}" if m.rule == "gauss" else ""
    unknowns = mem.grid.num_control * (1 if s.coordinates == "normal" else 3) + (s.translate is not None)
    translation = " + a translation" if s.translate is not None else ""
    obstacles = (f"{_plural(len(scene.obstacles), 'obstacle')} ({sum(o.tethered for o in scene.obstacles)} tethered)"
                 if scene.filaments is None else
                 f"{_plural(scene.filaments.count, 'filament')} at t = 0 ({scene.filaments.placement}), their "
                 "barbed ends the obstacles")
    lines = [f"  membrane: n1 = {m.n1}, n2 = {m.n2}, x_max = {m.x_max:g} nm, L2 = {m.L2:g} nm, "
             f"rule = {m.rule}, q = {m.q}{order}, dtype = {scene.dtype}",
             f"  sizes: {mem.grid.num_control} control points ({unknowns} unknowns, {s.coordinates}{translation}), "
             f"{mem.num_points} quadrature points, {obstacles}"]
    for i, o in enumerate(scene.obstacles):
        motion = "fixed" if o.motion.kind == "fixed" else ", ".join(
            f"from {t:g} s at {list(v)} nm/s" for t, v in zip(o.motion.times, o.motion.velocities))
        own = f", f_max = {o.f_max:g} pN" if o.f_max is not None else ""
        lines.append(f"    obstacle {i}: at {list(o.position)} nm, {'tethered' if o.tethered else 'free'}{own}; {motion}")
    if scene.time is not None:
        steps = int(round(scene.time.t_end / scene.time.dt))
        lines.append(f"  time: dt = {scene.time.dt:g} s, t_end = {scene.time.t_end:g} s: the relaxation (step 0) "
                     f"and {_plural(steps, 'step')}, {steps + 1} records (more where events refine a step)")
    iterations = f"max_iter = {s.max_iter}, " if s.method == "lbfgs" else ""
    moves = (f"fixed_point_rel = {s.fixed_point_rel:g} of the grid spacing" if s.fixed_point_rel is not None
             else f"fixed_point_tol = {s.fixed_point_tol:g} nm")
    lines.append(f"  solver: {s.method}, grad_tol = {s.grad_tol:g} of the force scale, {iterations}"
                 f"max_outer = {s.max_outer}, {moves}, reparametrize = {str(s.reparametrize).lower()}")
    return lines


def _describe(args) -> int:
    import time

    import torch

    from .simulation.build import build
    from .simulation.solver import force_scale

    scene = _load(args.scene)
    run = build(scene)
    problem = run.problem
    print(f"scene {scene.name!r} ({args.scene})")
    for line in _describe_scene(scene, run):
        print(line)
    print(f"  force scale: {force_scale(problem):.4g} pN; tolerance {scene.solver.grad_tol * force_scale(problem):.3g} pN")
    print(f"  inputs computed: {', '.join(sorted(problem.requires)) or 'geometry only'}")
    print(f"  processes: {', '.join(p.name for p in run.processes) or 'none'}")
    with torch.no_grad():
        problem.start_solve()
        problem.freeze()
        start = time.perf_counter()
        geo = run.membrane()
        t_geo = time.perf_counter() - start
        inputs = problem.inputs(geo)
        print(f"  {'term':12s} {'value (pN nm)':>16s} {'time (ms)':>10s}")
        print(f"  {'geometry':12s} {'':>16s} {1e3 * t_geo:10.2f}")
        for name, term in problem.energy.terms.items():
            start = time.perf_counter()
            value = term(inputs)
            print(f"  {name:12s} {float(value):16.6g} {1e3 * (time.perf_counter() - start):10.2f}   {term!r}")
    return 0


def _run(args) -> int:
    import torch

    from .io.render import render
    from .runtime import keep_freed_memory
    from .simulation.runner import exit_code, run_scene

    scene = _load(args.scene)  # validated before anything is written
    device = _device(args.device)
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # a run allocates the same tensors every step (torchmembrane.runtime)
    summary = run_scene(scene, args.out, resume=args.resume, overwrite=args.overwrite, device=device,
                        progress=not args.no_progress)
    if summary.get("stopped"):
        print(json.dumps(summary, indent=2))
        print(f"stopped by {summary['signal']} after step {summary['step']} (t = {summary['time']:g} s), "
              f"checkpointed; continue with: torchmembrane run {args.scene} --out {args.out} --resume",
              file=sys.stderr)
        return exit_code(summary)
    if scene.output.figures:
        render(args.out)
    print(json.dumps(summary, indent=2))
    bad = summary["unconverged_steps"]
    if bad:
        print(f"error: {len(bad)} of {summary['steps']} steps did not converge: steps {bad} "
              f"(records.jsonl has each step's reason); the results are in {args.out}", file=sys.stderr)
    return exit_code(summary)


def _sweep(args) -> int:
    from .sweep.execute import connect
    from .sweep.folders import check_folders
    from .sweep.plan import plan_sweep
    from .sweep.run import FIGURE, PLAN, run_plan

    plan = plan_sweep(args.scene, args.vary, args.seeds)  # every run validated before anything starts
    out = Path(args.out)
    check_folders(plan, out)  # and the run folders, before the cluster
    stopped = {"signal": None}

    def terminate(signum, frame):
        stopped["signal"] = signum
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        with connect(args.scheduler, args.workers, args.connect_timeout) as client:
            print(f"sweep: {len(plan.runs)} runs on {len(client.scheduler_info()['workers'])} workers; "
                  f"dashboard: {client.dashboard_link}", file=sys.stderr)
            index = run_plan(plan, out, client, progress=not args.no_progress)
    except KeyboardInterrupt:
        signum = stopped["signal"] or signal.SIGINT
        if (out / "sweep.csv").exists():
            print(f"stopped by {signal.Signals(signum).name}: the finished runs and the checkpoints are kept "
                  f"({out / 'sweep.csv'}); continue by running the same command again", file=sys.stderr)
        else:
            print(f"stopped by {signal.Signals(signum).name} before the sweep started; nothing was written",
                  file=sys.stderr)
        return 128 + int(signum)
    finally:
        signal.signal(signal.SIGTERM, previous)
    counts = index["status"].value_counts()
    unconverged = int((index["n_unconverged_steps"] > 0).sum()) if "n_unconverged_steps" in index else 0
    result = {"index": str(out / "sweep.csv"), "plan": str(out / PLAN), "runs": len(index),
              **{status: int(counts.get(status, 0)) for status in ("done", "failed", "pending")},
              "unconverged": unconverged}
    if (out / FIGURE).exists():
        result["figure"] = str(out / FIGURE)
    print(json.dumps(result, indent=2))
    for row in index[index["status"] == "failed"].itertuples():
        print(f"error: run {row.folder} failed: {row.error}", file=sys.stderr)
    if result["failed"]:
        print(f"error: {result['failed']} of {len(index)} runs failed; running the same command again "
              "retries them from their checkpoints", file=sys.stderr)
        return EXIT_FAILED
    if unconverged:
        print(f"error: {unconverged} runs finished with steps that did not converge (n_unconverged_steps in "
              f"{out / 'sweep.csv'})", file=sys.stderr)
        return EXIT_UNCONVERGED
    return 0


def _render(args) -> int:
    from .io.render import render

    folder = Path(args.folder)
    if not (folder / "records.jsonl").is_file():
        raise UsageError(f"{folder} is not a run folder (it has no records.jsonl)")
    for path in render(folder):
        print(path)
    return 0


def _export(args) -> int:
    from .io.export import export_meshes

    folder = Path(args.folder)
    if not (folder / "meshes").is_dir():
        raise UsageError(f"{folder} is not a run folder with meshes (it has no meshes/)")
    for path in export_meshes(folder, args.format, args.dir):
        print(path)
    return 0


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="torchmembrane", description="Cell membranes pushed and held by the "
                                     "cytoskeleton.", epilog="Exit codes: 0 done, 1 failed, 2 bad input, 3 steps "
                                     "that did not converge, 130/143 stopped by SIGINT/SIGTERM.")
    parser.add_argument("--version", action="version", version=f"torchmembrane {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run a scene into a run folder")
    p.add_argument("scene", help="the scene file (TOML, see docs/scenes.md)")
    p.add_argument("--out", required=True, help="the run folder (one run per folder)")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from the folder's newest valid checkpoint")
    again.add_argument("--overwrite", action="store_true", help="clear a folder that holds another run first")
    p.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=1,
                   help="CPU threads of torch (default 1: faster than 2 for the shipped scenes, see README)")
    p = sub.add_parser("sweep", help="run a scene over the product of varied values and seeds, on Dask",
                       description="Run the cartesian product of the --vary values and the seeds, one run "
                       "folder each under --out, with the index sweep.csv and the figure sweep.png.")
    p.add_argument("scene", help="the scene file (TOML)")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a dotted scene key and its values as TOML values, e.g. effects.bending.mu_bend=60,82 "
                        "(repeat for more keys)")
    p.add_argument("--seeds", type=int, default=1, help="seeds per combination: the scene's seed and the next "
                                                        "N - 1 (default 1)")
    p.add_argument("--out", required=True, help="the sweep folder (run it again to continue a sweep)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a Dask scheduler, e.g. tcp://10.0.0.1:8786 (default: a local cluster)")
    p.add_argument("--workers", type=int, default=None, help="worker processes of the local cluster "
                                                             "(default: one per core)")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="s to reach --scheduler (default 10)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p = sub.add_parser("describe", help="print the scene: sizes, obstacles, solver, the cost of each term")
    p.add_argument("scene", help="the scene file (TOML)")
    p = sub.add_parser("render", help="figures from a run folder")
    p.add_argument("folder", help="a run folder written by torchmembrane run")
    p = sub.add_parser("export", help="convert a run folder's meshes (ply keeps the vertex attributes)")
    p.add_argument("folder", help="a run folder written by torchmembrane run")
    p.add_argument("--format", choices=("ply", "obj", "stl"), default="ply")
    p.add_argument("--dir", default=None, help="the output folder (default FOLDER/export)")
    return parser


def _warning(message, category, filename, lineno, file=None, line=None) -> str:
    return f"warning: {message}\n"


def _check_settings() -> None:
    """The environment variables torchmembrane reads (TORCHMEMBRANE_MALLOC, TORCHMEMBRANE_NATIVE), checked
    before a command writes anything: a bad value is bad input (exit 2) with the variable named."""
    from .optim import native
    from .runtime import malloc_setting

    for check in (malloc_setting, native.enabled):
        try:
            check()
        except ValueError as err:
            raise UsageError(str(err)) from None


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if getattr(args, "threads", 1) < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    from .config import SceneError
    from .simulation.runner import RunFolderError
    from .simulation.scene import in_file

    warnings.formatwarning = _warning
    commands = {"run": _run, "sweep": _sweep, "describe": _describe, "render": _render, "export": _export}
    bad_input = (UsageError, RunFolderError)
    if args.command == "sweep":  # imported only here: the sweep's pandas and Dask stay out of the other commands
        from .sweep.keys import SweepError

        bad_input += (SweepError,)
    try:
        _check_settings()
        return commands[args.command](args)
    except SceneError as err:
        print(f"error: {in_file(err, args.scene) if hasattr(args, 'scene') else err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except bad_input as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except FloatingPointError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_FAILED
    except OSError as err:
        where = f"{err.filename}: " if err.filename else ""
        started = args.command == "run" and any((Path(args.out) / "checkpoints").glob("checkpoint_*.pt"))
        hint = "; what was checkpointed is kept: make room (or fix the permissions) and continue with --resume" \
            if started else ""
        print(f"error: {where}{err.strerror or err}{hint}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("error: interrupted before the run started; nothing was written", file=sys.stderr)
        return 128 + signal.SIGINT


if __name__ == "__main__":
    sys.exit(main())
