"""The summary figure of a sweep: each summary number against each varied key, error bars over seeds.

One panel per (number, key): the mean over the seeds of the finished runs at each value of the
key, with error bars of one standard deviation over the seeds (none with a single seed), one
line per combination of the other varied keys.  A key whose values are not all numbers is drawn
on evenly spaced ticks in the order of the sweep.  A sweep over seeds alone draws the numbers
against the seed.  Drawn with the object API (no pyplot, no backend switch), like io/figures.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import pandas as pd

_UNITS = {"final_energy": "pN nm", "time": "s", "wall_time": "s", "wall_time_this_session": "s"}


def _unit(number: str) -> str:
    unit = "pN nm" if number.startswith("final_parts.") else _UNITS.get(number)
    return f"{number} ({unit})" if unit else number


def _hashable(value):
    return json.dumps(value) if isinstance(value, (list, tuple, dict)) else value


def summary_columns(frame: pd.DataFrame, keys: Sequence[str]) -> list[str]:
    """The index's summary numbers (and wall_time) that differ between the finished runs, in index order
    (all of them when none differs)."""
    start = list(frame.columns).index("status") + 1
    numbers = [c for c in frame.columns[start:] if c not in ("error", "folder") and c not in keys]
    done = frame[frame["status"] == "done"]
    numbers = [c for c in numbers if pd.api.types.is_numeric_dtype(done[c]) and done[c].notna().any()]
    varying = [c for c in numbers if done[c].nunique(dropna=True) > 1]
    return varying or numbers


def sweep_figure(frame: pd.DataFrame, keys: Sequence[str], numbers: Sequence[str] | None = None, title: str = ""):
    """A matplotlib Figure of the index ``frame`` (see the module docstring).

    Args:
        frame: the index (:func:`~torchmembrane.sweep.read_index` or what ``run_sweep`` returns).
        keys: the index's key columns (the varied keys and ``seed``), as in the index.
        numbers: the summary columns to draw (default :func:`summary_columns`).
        title: the figure's title.
    """
    from matplotlib.figure import Figure

    varied = [k for k in keys if k != "seed"] or ["seed"]
    done = frame[frame["status"] == "done"].copy()
    for key in varied:
        done[key] = done[key].map(_hashable)
    numbers = list(numbers) if numbers is not None else summary_columns(frame, keys)
    panels = [(number, key) for number in numbers for key in varied]
    ncols = len(varied) if len(varied) > 1 else min(4, max(len(panels), 1))
    nrows = max(1, math.ceil(len(panels) / ncols))
    fig = Figure(figsize=(3.4 * ncols, 2.6 * nrows + 0.6), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    seeds = frame["seed"].nunique()
    for ax, (number, key) in zip(axes, panels):
        order = list(dict.fromkeys(frame[key].map(_hashable)))  # the sweep's order of the values
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in order)
        position = {v: (v if numeric else i) for i, v in enumerate(order)}
        others = [k for k in varied if k != key]
        groups = done.groupby(others, sort=False) if others else [((), done)]
        for label, group in groups:
            stats = group.groupby(key, sort=False)[number].agg(["mean", "std"]).reindex(
                [v for v in order if v in set(group[key])])
            x = [position[v] for v in stats.index]
            yerr = stats["std"].fillna(0.0) if key != "seed" and seeds > 1 else None
            name = ", ".join(f"{k}={v}" for k, v in zip(others, label if isinstance(label, tuple) else (label,)))
            ax.errorbar(x, stats["mean"], yerr=yerr, marker="o", ms=4, capsize=3, label=name or None)
        if not numeric:
            ax.set_xticks(range(len(order)), [str(v) for v in order])
        ax.set_xlabel(key)
        ax.set_ylabel(_unit(number), fontsize=8)
        ax.tick_params(labelsize=7)
        if others and number == numbers[0]:
            ax.legend(fontsize=6)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    spread = f"mean and one standard deviation over {seeds} seeds" if seeds > 1 else "one seed (no error bars)"
    fig.suptitle(f"{title}{': ' if title else ''}{len(done)} of {len(frame)} runs done; {spread}", fontsize=10)
    return fig


def save_sweep_figure(frame: pd.DataFrame, keys: Sequence[str], path: str | Path, title: str = "") -> Path:
    """Draw :func:`sweep_figure` into the PNG ``path``; returns the path."""
    path = Path(path)
    sweep_figure(frame, keys, title=title).savefig(path, dpi=110)
    return path
