"""The index of a sweep, ``DIR/sweep.csv``: one row per run, written atomically.

Columns, in order:

    <each varied key>   the run's value (``effects.bending.mu_bend``, ...)
    seed                the run's seed
    status              done, failed or pending (not run yet, or cut short: it resumes on restart)
    <summary numbers>   every number of the run's summary.json, nested keys dotted (``final_parts.bending``,
                        pN nm), lists by their length (``n_ruptures``, ``n_unconverged_steps``); empty
                        unless done
    wall_time           s: the run's computing time (summary.json's ``wall_time``, summed over every session
                        that ran it) when done; the failed attempt's time when failed
    error               why a run failed (``ExceptionType: message``), else empty
    folder              the run folder, relative to DIR

A row comes from an :class:`Outcome`, which is what each run's task returns.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Optional

import pandas as pd
from pydantic import BaseModel, ConfigDict

from ..io.checkpoint import write_bytes_atomic
from .plan import Plan

INDEX = "sweep.csv"
STATUSES = ("done", "failed", "pending")


class Outcome(BaseModel):
    """What became of one run: its status, its summary (done) or error (failed), its time in s."""

    model_config = ConfigDict(frozen=True)

    name: str
    status: Literal["done", "failed", "pending"]
    summary: Optional[dict] = None
    wall_time: Optional[float] = None
    error: Optional[str] = None


def summary_numbers(summary: dict, prefix: str = "") -> dict[str, float | int]:
    """The numbers of a summary dict, flattened: nested keys dotted, lists by their length ``n_<key>``.

    Strings (the scene name) are left out, and so is ``wall_time``, which has its own column.
    """
    numbers: dict[str, float | int] = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            numbers.update(summary_numbers(value, f"{name}."))
        elif isinstance(value, list):
            numbers[f"{prefix}n_{key}"] = len(value)
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and name != "wall_time":
            numbers[name] = value
    return numbers


def _row(plan_keys: list[str], values: dict[str, Any], seed: int, outcome: Outcome) -> dict:
    row = {key: values.get(key) for key in plan_keys if key != "seed"}
    row.update(seed=seed, status=outcome.status)
    if outcome.status == "done" and outcome.summary is not None:
        row.update(summary_numbers(outcome.summary))
        row["wall_time"] = outcome.summary.get("wall_time", outcome.wall_time)
    else:
        row["wall_time"] = outcome.wall_time
    row.update(error=outcome.error, folder=outcome.name)
    return row


def index_frame(plan: Plan, outcomes: dict[str, Outcome]) -> pd.DataFrame:
    """The index as a DataFrame: one row per planned run, in plan order (pending where no outcome yet)."""
    rows = [_row(plan.keys, run.values, run.seed, outcomes.get(run.name, Outcome(name=run.name, status="pending")))
            for run in plan.runs]
    frame = pd.DataFrame(rows)
    tail = ["wall_time", "error", "folder"]
    middle = [c for c in frame.columns if c not in plan.keys + ["status"] + tail]
    return frame[plan.keys + ["status"] + middle + tail]


def write_index(folder: str | Path, frame: pd.DataFrame) -> Path:
    """Write ``folder/sweep.csv`` atomically (a temporary file, fsync, rename); returns its path."""
    path = Path(folder) / INDEX
    write_bytes_atomic(path, frame.to_csv(index=False).encode("utf-8"), f".{INDEX}.")
    return path


# pandas 3 parses floats round-trip by default (and deprecates the argument); pandas 2 must be asked
_ROUND_TRIP = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}


def read_index(folder: str | Path) -> pd.DataFrame:
    """``folder/sweep.csv`` as a DataFrame; the numbers read back bitwise (round-trip float parsing).

    Only empty cells are missing values (NaN), so a string value such as ``NA`` stays a string.
    """
    return pd.read_csv(Path(folder) / INDEX, keep_default_na=False, na_values=[""], **_ROUND_TRIP)
