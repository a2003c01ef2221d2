"""Matplotlib figures of membranes, drawn with the object API (headless, no backend change)."""
from __future__ import annotations

from pathlib import Path

import matplotlib
from matplotlib.figure import Figure  # the object API: no pyplot, no global backend switch
import numpy as np


def draw_mesh(ax, mesh, values=None, obstacles=None, cmap="coolwarm", label="mean curvature H (1/nm)"):
    """Draw a trimesh on a 3D axis, faces coloured by a per-vertex quantity (default H).

    Returns the ScalarMappable for a colour bar.
    """
    values = mesh.vertex_attributes["mean_curvature"] if values is None else np.asarray(values)
    face_values = values[mesh.faces].mean(1)
    limit = max(abs(face_values).max(), 1e-12)
    norm = matplotlib.colors.Normalize(-limit, limit)
    v = mesh.vertices
    surf = ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=mesh.faces, linewidth=0.0, antialiased=False, shade=True)
    surf.set_facecolor(matplotlib.colormaps[cmap](norm(face_values)))
    if obstacles is not None and len(obstacles):
        obstacles = np.asarray(obstacles)
        ax.scatter(obstacles[:, 0], obstacles[:, 1], obstacles[:, 2], color="goldenrod", s=30, depthshade=False)
    span = np.ptp(v, axis=0).max() / 2
    centre = (v.max(0) + v.min(0)) / 2
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - span, c + span)
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.set_zlabel("z (nm)")
    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    mappable.set_array([])
    mappable.colorbar_label = label
    return mappable


def save_meshes(path: Path, meshes: dict, obstacles: dict | None = None, view=(25, -60), ncols: int | None = None) -> Path:
    """Save a figure with one 3D panel per titled mesh; returns the path."""
    ncols = ncols or len(meshes)
    nrows = int(np.ceil(len(meshes) / ncols))
    fig = Figure(figsize=(4.2 * ncols, 4.0 * nrows))
    for k, (title, mesh) in enumerate(meshes.items()):
        ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
        mappable = draw_mesh(ax, mesh, obstacles=(obstacles or {}).get(title))
        ax.view_init(*view)
        ax.set_title(title, fontsize=10)
        fig.colorbar(mappable, ax=ax, shrink=0.6, pad=0.12, label=mappable.colorbar_label)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
