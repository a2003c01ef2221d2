"""Ensembles and parameter sweeps of a scene on Dask distributed, on one machine or a cluster.

    torchmembrane sweep SCENE --vary KEY=V1,V2,... [--vary ...] [--seeds N] --out DIR
                              [--scheduler ADDRESS] [--workers N]

or in Python::

    import torchmembrane as tm
    index = tm.run_sweep("experiments/scenes/minimal.toml", ["time.t_end=0.5,1.0"], seeds=3, out="runs/sweep")

One job per module: :mod:`.keys` reads ``--vary`` and places values in a scene; :mod:`.plan` makes
the product and validates every run's scene; :mod:`.folders` knows which runs are finished and
locks a run folder; :mod:`.execute` runs the tasks on Dask; :mod:`.index` writes ``sweep.csv``;
:mod:`.figure` draws ``sweep.png``; :mod:`.run` puts them in order.  docs/sweeps.md says why
seeds, folder names, retries and resumes are as they are.
"""
from .figure import save_sweep_figure, summary_columns, sweep_figure
from .index import INDEX, Outcome, read_index, summary_numbers
from .keys import SweepError, Vary, parse_vary
from .plan import Plan, RunSpec, plan_sweep
from .run import run_plan, run_sweep

__all__ = ["INDEX", "Outcome", "Plan", "RunSpec", "SweepError", "Vary", "parse_vary", "plan_sweep", "read_index",
           "run_plan", "run_sweep", "save_sweep_figure", "summary_columns", "summary_numbers", "sweep_figure"]
