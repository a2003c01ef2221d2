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


def samples_per_edge(membrane: Membrane, spacing: float) -> int:
    """The q whose samples lie at most ``spacing`` (nm) apart in parameter space: ceil(max(h1, h2) / spacing)."""
    g = membrane.grid
    return max(1, int(np.ceil(max(g.h1, g.h2) / spacing)))


def surface_distances(a: Membrane, b: Membrane, q: int = 8, spacing: float | None = None,
                      point_to_plane: bool = False) -> np.ndarray:
    """Distances (nm) from every sample of each surface to the other surface, (Pa + Pb,).

    Each sample's nearest neighbour is searched among the other surface's samples and
    their images shifted by +-x_max, so the seam does not count as a gap.  The sample
    spacing (cell size / q) bounds the discretization error of each distance from above.
    ``spacing`` (nm), if given, picks q per surface (:func:`samples_per_edge`) so that two
    surfaces of different grids are sampled equally densely.  ``point_to_plane`` measures
    each distance to the tangent plane at the nearest sample instead of to the sample, so the
    sampling error falls from about the spacing to about spacing^2 times the curvature.
    """
    qa, qb = (q, q) if spacing is None else (samples_per_edge(a, spacing), samples_per_edge(b, spacing))
    with torch.no_grad():
        ma, mb = a.to_trimesh(q=qa), b.to_trimesh(q=qb)
    x_max = float(a.grid.x_max)

    def directed(p, mesh):  # from the points p (P, 3) to the samples of mesh and their +-x_max images
        shifts = [np.array([k * x_max, 0.0, 0.0]) for k in (-1, 0, 1)]
        images = np.concatenate([np.asarray(mesh.vertices) + shift for shift in shifts])
        dist, index = scipy.spatial.cKDTree(images).query(p)
        if not point_to_plane:
            return dist
        normals = np.tile(np.asarray(mesh.vertex_normals), (3, 1))[index]
        return np.abs(((p - images[index]) * normals).sum(-1))

    return np.concatenate([directed(np.asarray(ma.vertices), mb), directed(np.asarray(mb.vertices), ma)])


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
