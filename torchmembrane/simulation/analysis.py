"""Measurements on a finished run: surface distances, the bulge tip, rupture time, hysteresis.

Pure functions of membranes and step records (lengths nm, forces pN, times s), used by
the model-problem experiment, the accuracy study and the tests.
"""
from __future__ import annotations

import numpy as np
import scipy.spatial
import torch

from ..membrane import Membrane


def surface_samples(membrane: Membrane, q: int = 8) -> np.ndarray:
    """(P, 3) points of the surface on the refined triangulation with q points per cell edge."""
    with torch.no_grad():
        return membrane.to_trimesh(q=q).vertices


def surface_distances(a: Membrane, b: Membrane, q: int = 8) -> np.ndarray:
    """Distances (nm) from every sample of each surface to the other surface, (Pa + Pb,).

    Each sample's nearest neighbour is searched among the other surface's samples and
    their images shifted by +-x_max, so the seam does not count as a gap.  The sample
    spacing (cell size / q) bounds the discretization error of each distance from above.
    """
    pa, pb = surface_samples(a, q), surface_samples(b, q)
    x_max = float(a.grid.x_max)

    def directed(p, r):
        images = np.concatenate([r + [k * x_max, 0.0, 0.0] for k in (-1, 0, 1)])
        return scipy.spatial.cKDTree(images).query(p)[0]

    return np.concatenate([directed(pa, pb), directed(pb, pa)])


def hausdorff_distance(a: Membrane, b: Membrane, q: int = 8) -> float:
    """Symmetric Hausdorff distance (nm) between two periodic surfaces: the largest of :func:`surface_distances`."""
    return float(surface_distances(a, b, q).max())


def tip_position(membrane: Membrane, direction=(0.0, 1.0, 0.0), q: int = 8) -> float:
    """The largest height r . d (nm) over the surface: the tip of a bulge in direction d."""
    d = np.asarray(direction, dtype=np.float64)
    return float((surface_samples(membrane, q) @ (d / np.linalg.norm(d))).max())


def control_point_change(a: Membrane, b: Membrane) -> float:
    """Largest distance (nm) between corresponding control points of two membranes."""
    with torch.no_grad():
        return float(torch.linalg.vector_norm(a.control_points - b.control_points, dim=-1).max())


def rupture_times(records: list[dict]) -> dict[int, float]:
    """{obstacle index: time (s) of the step whose solve broke its tether}."""
    out = {}
    for rec in records:
        for i in rec["ruptures"]:
            out.setdefault(int(i), float(rec["time"]))
    return out


def force_displacement(records: list[dict], obstacle: int = 0, axis: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time, displacement along ``axis`` since the first record (nm), force (pN)) of one obstacle.

    The force is the step record's net obstacle force on the membrane: push minus tether
    tension (positive when the obstacle pushes the membrane outwards).
    """
    t = np.array([r["time"] for r in records])
    pos = np.array([r["obstacle_positions"][obstacle][axis] for r in records])
    force = np.array([r["obstacle_forces"][obstacle] for r in records])
    return t, pos - pos[0], force
