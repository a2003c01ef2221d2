"""Running a sweep's runs on Dask distributed: one task per run, on a LocalCluster or any scheduler.

Each task (:func:`run_task`) is one run of the ``torchmembrane run`` path (:func:`run_scene`, then
the figures when the scene asks for them) with torch on one thread, under the run's lock
(:mod:`.folders`):

* a finished run is not run again: the task returns its summary;
* a run with a valid checkpoint resumes from it (``resume=True``), so a run whose worker died,
  or whose sweep was stopped, loses at most the steps since its last checkpoint;
* otherwise the run starts afresh (``overwrite=True`` clears what an attempt that died before its
  first checkpoint left).

Failures:

* an error of the run itself (a non-finite energy, a scene error found at build, ...) would
  come back on every try: the task returns it as a failed :class:`Outcome` and the sweep goes on;
* an ``OSError`` (a full disk, a shared file system that hiccups) raises, and Dask runs the task
  again up to ``RETRIES`` times (``retries=``), each from the run's last checkpoint;
* a worker that dies (killed, out of memory, its machine gone) loses its task; the scheduler
  gives it to another worker, up to ``distributed.scheduler.allowed-failures`` (3) times, and
  that attempt resumes from the checkpoint.  Past that the run is recorded as failed.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import time
from pathlib import Path
from typing import Callable, Iterator, Optional

from pydantic import BaseModel, ConfigDict

from .folders import finished_summary, run_lock
from .index import Outcome
from .keys import SweepError
from .plan import Plan, RunSpec

RETRIES = 2  # extra tries of a task that raised (an OSError); a lost worker is counted apart by the scheduler
CONNECT_TIMEOUT = 10.0  # s to reach a scheduler address before the sweep is refused


class RunTask(BaseModel):
    """What a worker needs for one run: the run, the sweep folder (absolute) and the plugins' folder."""

    model_config = ConfigDict(frozen=True)

    run: RunSpec
    out: Path
    base: Optional[Path] = None


def run_task(task: RunTask) -> Outcome:
    """One run on a worker: skip it when finished, resume it from its checkpoint, or start it (see module doc)."""
    import torch

    from ..io.checkpoint import load_latest_checkpoint
    from ..io.render import render
    from ..runtime import keep_freed_memory
    from ..simulation.runner import run_scene
    from ..simulation.scene import Scene

    torch.set_num_threads(1)
    keep_freed_memory()  # the worker's process, for all its runs (torchmembrane.runtime)
    name, folder = task.run.name, task.out / task.run.name
    with run_lock(task.out, name):
        summary = finished_summary(folder, task.run)
        if summary is not None:
            return Outcome(name=name, status="done", summary=summary)
        start = time.perf_counter()
        try:
            scene = Scene.from_dict(task.run.scene, base=task.base)
            resume = load_latest_checkpoint(folder / "checkpoints") is not None
            summary = run_scene(scene, folder, resume=resume, overwrite=not resume, progress=False)
            if scene.output.figures:
                render(folder)
        except OSError:
            raise  # retried by Dask
        except Exception as err:  # noqa: BLE001 - any other error is the run's own: record it, go on
            return Outcome(name=name, status="failed", wall_time=time.perf_counter() - start,
                           error=f"{type(err).__name__}: {err}")
    return Outcome(name=name, status="done", summary=summary, wall_time=time.perf_counter() - start)


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None,
            timeout: float = CONNECT_TIMEOUT) -> Iterator["distributed.Client"]:  # noqa: F821
    """A Dask client: on a new LocalCluster (processes, one thread each, ``workers`` or one per core,
    on 127.0.0.1) or on the scheduler at ``scheduler`` (``tcp://host:8786``, a dask-jobqueue or
    dask-kubernetes cluster's ``scheduler_address``).  Raises SweepError when it cannot be reached."""
    from distributed import Client, LocalCluster

    if scheduler is None:
        n = workers if workers is not None else (os.cpu_count() or 1)
        if n < 1:
            raise SweepError(f"--workers must be >= 1, got {n}")
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address="127.0.0.1:8787") as cluster, Client(cluster) as client:
            yield client
        return
    if workers is not None:
        raise SweepError("--workers sizes the local cluster; with --scheduler the cluster has its own workers")
    try:
        client = Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as err:
        raise SweepError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there "
                         f"({type(err).__name__}: {err})") from None
    with client:
        yield client


def task_key(out: Path, name: str) -> str:
    """The Dask key of a run: its name and a digest of its folder, unique on a shared scheduler."""
    digest = hashlib.sha256(str((out / name).resolve()).encode()).hexdigest()[:10]
    return f"run-{digest}-{name}"


def _outcome(future, name: str) -> Outcome:
    from distributed import KilledWorker

    if future.status != "error":
        return future.result()
    err = future.exception()
    if isinstance(err, KilledWorker):
        return Outcome(name=name, status="failed", error=f"KilledWorker: every worker that ran it died "
                       f"({err.allowed_failures + 1} tries; out of memory? see the workers' logs)")
    return Outcome(name=name, status="failed", error=f"{type(err).__name__}: {err}")


def execute(plan: Plan, out: Path, client, *, outcomes: dict[str, Outcome] | None = None,
            on_outcome: Callable[[dict[str, Outcome]], None] | None = None, progress: bool = False) -> dict[str, Outcome]:
    """Run every run of ``plan`` without an outcome yet on ``client``; returns the outcomes by run name.

    ``outcomes`` holds the runs already finished (they are not submitted) and is updated in place as
    runs come back, so it is complete up to an interrupt; ``on_outcome`` is called with it after each.  A progress bar (tqdm, on stderr) counts
    runs done out of the total.  On an interrupt the runs still queued or running are cancelled.
    """
    from distributed import as_completed
    from tqdm import tqdm

    out = Path(out).resolve()
    outcomes = {} if outcomes is None else outcomes
    futures = {client.submit(run_task, RunTask(run=run, out=out, base=plan.base), key=task_key(out, run.name),
                             retries=RETRIES, pure=False): run.name
               for run in plan.runs if run.name not in outcomes}
    bar = tqdm(total=len(plan.runs), initial=len(outcomes), disable=not progress, unit="run", desc="sweep",
               file=sys.stderr)
    try:
        for future in as_completed(futures):
            name = futures[future]
            outcomes[name] = _outcome(future, name)
            bar.update(1)
            bar.set_postfix(failed=sum(o.status == "failed" for o in outcomes.values()))
            if on_outcome is not None:
                on_outcome(outcomes)
    finally:
        bar.close()
        client.cancel([f for f in futures if not f.done()])
    return outcomes
