"""What a run writes as it goes, one writer per output (HOOMD's writers), each with its trigger.

The runner (simulation.runner) calls ``on_step(record, state)`` of every writer after each
step, with the step's record (a StepRecord) and the captured simulation state, then
``close()``.  Records go to ``records.jsonl`` (one line per step), the state of every
step to ``trajectory/``, meshes and checkpoints every so many steps; a checkpoint holds
the simulation state alone.
"""
from __future__ import annotations

import json
from pathlib import Path

from .checkpoint import save_checkpoint
from .export import write_ply
from .trajectory import write_step


class RecordsWriter:
    """Appends each step's record to ``records.jsonl``."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / "records.jsonl"

    def on_step(self, record, state) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record.to_dict()) + "\n")

    def close(self) -> None:
        pass


class TrajectoryWriter:
    """Writes ``trajectory/step_XXXXXX.pt`` for every step (io.trajectory)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def on_step(self, record, state) -> None:
        write_step(self.folder, state.step, state.time, state.control_points, state.obstacles, state.processes)

    def close(self) -> None:
        pass


class MeshWriter:
    """``meshes/step_XXXXXX.ply`` (trimesh) every ``every`` steps and at every step with events."""

    def __init__(self, folder: Path, membrane, every: int, monitor=None):
        self.folder = Path(folder) / "meshes"
        self.folder.mkdir(parents=True, exist_ok=True)
        self.membrane, self.every, self.monitor = membrane, every, monitor

    def on_step(self, record, state) -> None:
        if record.step % self.every == 0 or record.events:
            mesh = self.membrane.to_trimesh()
            # the run's precision and every vertex attribute (trimesh's own PLY export writes float32)
            write_ply(mesh, self.folder / f"step_{record.step:06d}.ply", dtype=self.membrane.control_points.dtype)
            if self.monitor is not None:
                self.monitor.mesh("membrane", mesh, record.step)

    def close(self) -> None:
        pass


class TensorBoardWriter:
    """Scalars of every step (monitor.Monitor), with the effects' own scalars."""

    def __init__(self, monitor, effects):
        self.monitor, self.effects = monitor, effects

    def on_step(self, record, state) -> None:
        fields = record.to_dict()
        extra = {}
        for effect in self.effects:
            extra.update(effect.scalars(fields))
        self.monitor.log(record, extra)

    def close(self) -> None:
        self.monitor.close()


class CheckpointWriter:
    """``checkpoints/checkpoint_XXXXXX.pt`` (atomic, checksummed) every ``every`` steps, and on demand."""

    def __init__(self, folder: Path, every: int, extra: dict | None = None):
        self.folder = Path(folder) / "checkpoints"
        self.every, self.extra = every, dict(extra or {})

    def save(self, state) -> Path:
        return save_checkpoint(self.folder, state.step, {"state": state.to_dict(), **self.extra})

    def on_step(self, record, state) -> None:
        if record.step % self.every == 0:
            self.save(state)

    def close(self) -> None:
        pass
