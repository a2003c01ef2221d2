"""What a lamellipodium run is measured by (issue 17): front, thickness, edge curvature, orientations.

The membrane is a hairpin whose middle line s2 = L2/2 is the leading edge; the dorsal sheet
is s2 < L2/2 and the ventral one s2 > L2/2; it protrudes along +y.  All lengths nm.
"""
from __future__ import annotations

import numpy as np
import torch

from .state import orientation_angles


def _profiles(membrane, columns: int = 16, samples: int = 801) -> np.ndarray:
    """(columns, samples, 3) positions on ``columns`` lines s1 = const, each sampled at ``samples`` s2 in [0, L2]."""
    g = membrane.grid
    s1 = np.linspace(0.0, g.x_max, columns, endpoint=False)
    s2 = np.linspace(0.0, g.L2, samples)
    s = np.stack(np.broadcast_arrays(s1[:, None], s2[None, :]), -1).reshape(-1, 2)
    with torch.no_grad():
        points = membrane.evaluate(s).points
    return points.detach().cpu().double().numpy().reshape(columns, samples, 3)


def front_position(membrane) -> float:
    """y of the leading edge: the mean over s1 of y at s2 = L2/2 (nm)."""
    profiles = _profiles(membrane)
    return float(profiles[:, (profiles.shape[1] - 1) // 2, 1].mean())


def thickness(membrane, behind: float) -> float:
    """The mean over s1 of z_dorsal - z_ventral where each sheet reaches y = front - ``behind`` (nm).

    Along each line s1 = const each half of the profile is followed from the tip back; the
    crossing of y = front - behind nearest the tip is interpolated linearly.  NaN where a sheet
    does not reach that far back.
    """
    profiles = _profiles(membrane)
    mid = (profiles.shape[1] - 1) // 2
    target = float(profiles[:, mid, 1].mean()) - behind
    values = []
    for line in profiles:
        z = []
        for half in (line[mid::-1], line[mid:]):  # dorsal from the tip back, ventral from the tip on
            y = half[:, 1]
            below = np.nonzero(y <= target)[0]
            if below.size == 0 or below[0] == 0:
                z.append(np.nan)
                continue
            k = below[0]
            w = (y[k - 1] - target) / (y[k - 1] - y[k])
            z.append(half[k - 1, 2] + w * (half[k, 2] - half[k - 1, 2]))
        values.append(z[0] - z[1])
    return float(np.mean(values))


def edge_curvature(membrane) -> float:
    """The mean larger principal curvature k2 along the leading edge s2 = L2/2 (1/nm)."""
    with torch.no_grad():
        line = membrane.line(membrane.grid.L2 / 2)
    weights = line.geometry.weights
    return float((line.geometry.k2 * weights).sum() / weights.sum())


def orientation_histogram(directions: torch.Tensor, ends: torch.Tensor, uncapped: torch.Tensor, front: float,
                          within: float = 100.0, width: float = 10.0) -> dict:
    """Counts of the angle (degrees, (-180, 180], 0 = +y, the protrusion direction) between an uncapped
    filament's direction in the (x, y) plane and +y, for the filaments within ``within`` nm of the front.

    Args:
        directions, ends: (F, 3); uncapped: (F,) bool; front: y of the leading edge (nm).
    Returns:
        ``{"edges": [degrees] (B + 1), "counts": [int] (B)}``, bins of ``width`` degrees.
    """
    angles = orientation_angles(directions)
    keep = uncapped & ((front - ends[:, 1]) <= within) & torch.isfinite(angles)
    edges = np.arange(-180.0, 180.0 + width / 2, width)
    counts, _ = np.histogram(angles[keep].cpu().double().numpy(), bins=edges)
    return {"edges": edges.tolist(), "counts": counts.astype(int).tolist()}
