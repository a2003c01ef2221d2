"""A whole sweep: plan and validate it, reach the cluster, run what is not finished, write the index.

The order is what makes a bad sweep start nothing: the plan (every run's scene validated), the
sweep folder's run folders checked, the scheduler reached, and only then is anything written.
"""
from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Sequence

import pandas as pd

from ..io.checkpoint import write_json_atomic
from ..simulation.scene import Scene
from .execute import connect, execute
from .figure import save_sweep_figure
from .folders import check_folders, finished_summary
from .index import Outcome, index_frame, write_index
from .keys import Vary
from .plan import Plan, plan_sweep

PLAN = "sweep.json"
FIGURE = "sweep.png"


class _IndexWriter:
    """Rewrites the index after each outcome (always when forced), at most every ``interval`` s and
    at most every ten times as long as the last write took, so a huge index does not hold the client."""

    def __init__(self, plan: Plan, out: Path, interval: float = 1.0):
        self.plan, self.out, self.interval, self.last, self.took = plan, out, interval, -float("inf"), 0.0

    def __call__(self, outcomes: dict[str, Outcome], force: bool = False) -> pd.DataFrame | None:
        start = time.monotonic()
        if not force and start - self.last < max(self.interval, 10 * self.took):
            return None
        frame = index_frame(self.plan, outcomes)
        write_index(self.out, frame)
        self.last = time.monotonic()
        self.took = self.last - start
        return frame


def _plan_record(plan: Plan) -> dict:
    return {"scene": plan.scene, "base": plan.base, "vary": {v.key: list(v.values) for v in plan.vary},
            "seeds": list(plan.seeds), "keys": plan.keys,
            "runs": [{"name": r.name, "values": r.values, "seed": r.seed} for r in plan.runs]}


def _finished(plan: Plan, out: Path, outcomes: dict[str, Outcome]) -> dict[str, Outcome]:
    """``outcomes`` (updated in place) with every run not in it that its folder shows finished."""
    for run in plan.runs:
        if run.name not in outcomes and (summary := finished_summary(out / run.name, run)) is not None:
            outcomes[run.name] = Outcome(name=run.name, status="done", summary=summary)
    return outcomes


def run_plan(plan: Plan, out: str | Path, client, *, progress: bool = False, figure: bool = True) -> pd.DataFrame:
    """Run a validated plan into the sweep folder ``out`` on a Dask ``client``; returns the index.

    Finished runs are skipped, unfinished ones resume from their checkpoints, failed ones are
    tried again (from their checkpoints).  ``out/sweep.csv`` is rewritten atomically as runs come
    back and once more at the end, also when the sweep is interrupted (the runs not done stay
    ``pending``).  With ``figure``, ``out/sweep.png`` is drawn when the sweep has run through.
    """
    out = Path(out)
    check_folders(plan, out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / PLAN, _plan_record(plan))
    outcomes = _finished(plan, out, {})
    writer = _IndexWriter(plan, out)
    writer(outcomes, force=True)
    try:
        execute(plan, out, client, outcomes=outcomes, on_outcome=writer, progress=progress)
    finally:  # interrupted too: runs that finished but whose result did not come back are done
        frame = writer(_finished(plan, out, outcomes), force=True)
    if figure and (frame["status"] == "done").any():
        save_sweep_figure(frame, plan.keys, out / FIGURE, title=plan.scene["name"])
    return frame


def run_sweep(scene: str | Path | Scene, vary: Sequence[str | Vary] = (), *, out: str | Path, seeds: int = 1,
              scheduler: str | None = None, workers: int | None = None, client=None, progress: bool = False,
              figure: bool = True) -> pd.DataFrame:
    """Run a parameter sweep of ``scene`` into the folder ``out``; returns the index as a DataFrame.

    The cartesian product of the ``vary`` values and the seeds, one run folder each (names and
    seeds: :mod:`torchmembrane.sweep.plan`), run on Dask: a client given, the scheduler at
    ``scheduler``, or a new LocalCluster of ``workers`` processes (default: one per core) with one
    thread each.  Every run's scene is validated, the run folders checked and the scheduler
    reached before anything is written: a SweepError (or SceneError) otherwise.

    Args:
        scene: a scene file, or a Scene.
        vary: ``"KEY=V1,V2,..."`` (``"effects.bending.mu_bend=60,82"``) or Vary models.
        out: the sweep folder (index ``sweep.csv``, plan ``sweep.json``, figure ``sweep.png``, run folders).
        seeds: seeds per combination: the scene's seed and the ``seeds - 1`` next ones.
        scheduler: a Dask scheduler address (``tcp://host:8786``).
        workers: the LocalCluster's number of worker processes.
        client: a ``distributed.Client`` to use (then ``scheduler`` and ``workers`` are not).
        progress: a progress bar of the runs on stderr.
        figure: draw ``sweep.png`` at the end.

    Returns:
        The index (columns: :mod:`torchmembrane.sweep.index`), one row per run in plan order.
    """
    plan = plan_sweep(scene, vary, seeds)
    check_folders(plan, Path(out))
    with contextlib.nullcontext(client) if client is not None else connect(scheduler, workers) as connected:
        return run_plan(plan, out, connected, progress=progress, figure=figure)
