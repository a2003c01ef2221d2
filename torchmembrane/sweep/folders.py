"""The run folders of a sweep: which are finished, which cannot be used, and one writer at a time.

A sweep folder ``DIR`` holds one run folder per run (``DIR/<name>``, as ``torchmembrane run``
writes it), the index ``DIR/sweep.csv``, the plan ``DIR/sweep.json``, the figure ``DIR/sweep.png``
and a lock file per run in ``DIR/.locks/``.

A run is finished when its folder holds ``summary.json`` and its ``scene.json`` is the planned
run's scene (the same sha256 of the canonical JSON that the run's checkpoints carry).

Two attempts of one run (a task that Dask believes lost while its worker still runs, or two
sweeps started on the same folder) must not write one folder at once: each attempt holds an
exclusive ``flock`` on ``DIR/.locks/<name>.lock`` while it runs.  The kernel drops the lock when
the process dies, so a killed worker never leaves it held; an attempt that finds it held waits,
then finds the run finished (and returns its summary) or resumes it from its checkpoint.
``flock`` holds across machines on NFS v4 and on Lustre or GPFS mounted with locking on.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
from pathlib import Path
from typing import Iterator

from ..simulation.runner import scene_differences, scene_hash
from .keys import SweepError
from .plan import Plan, RunSpec

LOCKS = ".locks"


def _scene_in(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "scene.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def finished_summary(folder: Path, run: RunSpec) -> dict | None:
    """The summary of the run in ``folder`` if it is ``run`` and finished, else None."""
    scene = _scene_in(folder)
    if scene is None or scene_hash(scene) != run.scene_hash:
        return None
    try:
        return json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def check_folders(plan: Plan, out: Path) -> None:
    """Refuse (SweepError) a sweep folder whose run folders hold something else than the planned runs.

    A run folder may be absent, empty, or hold the planned run (finished or not); one that holds
    another scene's run, or files that are not a run's, stops the sweep before it starts.
    """
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} is a file, not a folder")
    for run in plan.runs:
        folder = out / run.name
        if not folder.exists():
            continue
        if not folder.is_dir():
            raise SweepError(f"{folder} is a file, not a run folder; move it away or choose another --out")
        if not any(folder.iterdir()):
            continue
        scene = _scene_in(folder)
        if scene is None:
            raise SweepError(f"{folder} holds files that are not a torchmembrane run; choose another --out")
        if scene_hash(scene) != run.scene_hash:
            differences = scene_differences(scene, run.scene)
            raise SweepError(f"{folder} holds a run of another scene (it differs in "
                             + "; ".join(differences[:8]) + (" ..." if len(differences) > 8 else "")
                             + "); choose another --out, or remove that folder to run it again")


@contextlib.contextmanager
def run_lock(out: Path, name: str) -> Iterator[None]:
    """Hold the exclusive lock of run ``name`` of the sweep folder ``out`` (blocks while another holds it)."""
    directory = out / LOCKS
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / f"{name}.lock", "a+b") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
