"""TensorBoard logging of step records and mesh snapshots (the real SummaryWriter, imported lazily)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


class Monitor:
    """Writes scalars per step and mesh snapshots to TensorBoard event files in ``directory``.

    Scalars: ``energy/<term>`` and ``energy/total`` (pN nm), ``solver/iterations``,
    ``solver/line_search_steps``, ``solver/evaluations``, ``solver/outer_iterations``,
    ``solver/grad_norm`` (pN), ``obstacles/count``, ``events/count``, ``membrane/area`` (nm^2),
    ``membrane/min_area_ratio``, ``membrane/max_area_ratio``, ``time/wall`` (s), ``time/simulated``
    (s), and the effects' own (the tether's ``tethers/count``), passed as ``extra``.
    The global step is the record's step number.
    """

    def __init__(self, directory: Path, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(directory), purge_step=purge_step)

    def log(self, record, extra: dict | None = None) -> None:
        """The scalars of a StepRecord, and ``extra`` (tag -> value)."""
        w, s = self.writer, record.step
        for name, value in record.parts.items():
            w.add_scalar(f"energy/{name}", value, s)
        w.add_scalar("energy/total", record.energy, s)
        for name in ("iterations", "line_search_steps", "evaluations", "outer_iterations", "grad_norm"):
            w.add_scalar(f"solver/{name}", getattr(record, name), s)
        w.add_scalar("obstacles/count", len(record.obstacle_positions), s)
        w.add_scalar("events/count", len(record.events), s)
        for tag, value in (extra or {}).items():
            w.add_scalar(tag, value, s)
        w.add_scalar("membrane/area", record.area, s)
        w.add_scalar("membrane/min_area_ratio", record.min_area_ratio, s)
        w.add_scalar("membrane/max_area_ratio", record.max_area_ratio, s)
        w.add_scalar("time/wall", record.wall_time, s)
        w.add_scalar("time/simulated", record.time, s)

    def mesh(self, tag: str, mesh, step: int) -> None:
        """A trimesh snapshot, coloured by mean curvature (blue < 0 < red)."""
        import torch

        h = mesh.vertex_attributes["mean_curvature"]
        scale = max(float(np.abs(h).max()), 1e-12)
        red = np.clip(128 + 127 * h / scale, 0, 255)
        colors = np.stack([red, np.full_like(red, 128), 255 - red], -1).astype(np.uint8)
        self.writer.add_mesh(tag, vertices=torch.as_tensor(mesh.vertices[None], dtype=torch.float32),
                             faces=torch.as_tensor(mesh.faces[None].astype(np.int32)),
                             colors=torch.as_tensor(colors[None]), global_step=step)

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()
