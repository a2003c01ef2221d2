"""A run's trajectory on disk: one small file per step, written as the run goes.

    trajectory/membrane.json        the grid and quadrature: the arguments of Membrane(...)
    trajectory/step_000012.pt       {"step", "time", "control_points": (n1 - 1, n2 + 2, 3),
                                     "obstacles": Obstacles.state() or None,
                                     "processes": {name: Process.state()} of the processes that keep
                                     a state (the filaments), only where there is one}

Each file is written atomically, so writing grows with the number of steps, not with its
square; a resumed run rewrites the steps after its checkpoint with the same bytes.
"""
from __future__ import annotations

import io
import json
import re
from pathlib import Path

import torch

from .checkpoint import write_bytes_atomic, write_json_atomic

_STEP = re.compile(r"^step_(\d+)\.pt$")


def write_membrane_spec(folder: Path | str, spec: dict) -> None:
    """Write trajectory/membrane.json: n1, n2, x_max, L2, q, rule, order, dtype ("float64"/"float32")."""
    directory = Path(folder) / "trajectory"
    directory.mkdir(parents=True, exist_ok=True)
    write_json_atomic(directory / "membrane.json", spec)


def write_step(folder: Path | str, step: int, time: float, control_points: torch.Tensor,
               obstacles: dict | None, processes: dict | None = None) -> Path:
    """Write the state of one step (atomically) and return its path; empty process states are left out."""
    path = Path(folder) / "trajectory" / f"step_{step:06d}.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    content = {"step": step, "time": time, "control_points": control_points.detach().cpu().clone(),
               "obstacles": obstacles}
    kept = {name: state for name, state in (processes or {}).items() if state}
    if kept:
        content["processes"] = kept
    torch.save(content, buffer)
    write_bytes_atomic(path, buffer.getvalue(), ".step_")
    return path


def step_paths(folder: Path | str) -> list[Path]:
    """The per-step files of a run folder, in step order."""
    directory = Path(folder) / "trajectory"
    found = sorted((int(m.group(1)), p) for p in directory.glob("step_*.pt") if (m := _STEP.match(p.name)))
    return [path for _, path in found]


def read_steps(folder: Path | str) -> list[dict]:
    """The contents of the per-step files, in step order."""
    return [torch.load(path, weights_only=True) for path in step_paths(folder)]


def read_trajectory(folder: Path | str) -> dict:
    """The whole trajectory: ``time`` (S,), ``control_points`` (S, n1 - 1, n2 + 2, 3), and per step
    ``obstacles`` (M_k, 3) and ``tethered`` (M_k,) (stacked into (S, M, ...) tensors when M never changes)."""
    steps = read_steps(folder)
    if not steps:
        raise FileNotFoundError(f"no trajectory in {Path(folder) / 'trajectory'}")
    obstacles = [s["obstacles"]["points"] if s["obstacles"] else torch.zeros(0, 3) for s in steps]
    tethered = [s["obstacles"]["tethered"] if s["obstacles"] else torch.zeros(0, dtype=torch.bool) for s in steps]
    if len({o.shape for o in obstacles}) == 1:
        obstacles, tethered = torch.stack(obstacles), torch.stack(tethered)
    return {"step": torch.tensor([s["step"] for s in steps]),
            "time": torch.tensor([s["time"] for s in steps], dtype=torch.float64),
            "control_points": torch.stack([s["control_points"] for s in steps]),
            "obstacles": obstacles, "tethered": tethered}


def membrane_at(folder: Path | str, index: int):
    """The Membrane of a run folder at its ``index``-th recorded step."""
    from ..membrane import Membrane

    folder = Path(folder)
    spec = json.loads((folder / "trajectory" / "membrane.json").read_text())
    dtype = {"float64": torch.float64, "float32": torch.float32}[spec.pop("dtype")]
    points = torch.load(step_paths(folder)[index], weights_only=True)["control_points"].to(dtype)
    return Membrane(spec.pop("n1"), spec.pop("n2"), spec.pop("x_max"), spec.pop("L2"), control_points=points,
                    dtype=dtype, **spec)
