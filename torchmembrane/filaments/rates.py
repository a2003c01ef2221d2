"""Pure rate laws of the filament step (paper section 5.2): tensors in, tensors out, no state.

Shape legend: F filaments, K branching events.  Units: nm, pN, s; kT in pN nm.
"""
from __future__ import annotations

import math

import torch

from .. import _checks


def polymerization_rate(force: torch.Tensor, delta: torch.Tensor, k_max: float, gamma: float, f_stall: float,
                        kT: float) -> torch.Tensor:
    """Polymerization rate of an uncapped filament (paper section 5.2), s^-1.

        k_p = k_max / (1 + exp(gamma (F_i - F_stall/2) delta_i / kT))
            = k_max * expit(-gamma (F_i - F_stall/2) delta_i / kT)

    The logistic form never overflows: a large argument gives 0 or k_max without warnings.

    Args:
        force: (F,) F_i, the force between barbed end and membrane, pN (> 0: the filament pushes).
        delta: (F,) delta_i = l (n . f_i), the shift of the surface per monomer, nm.
        k_max: k_p,max, s^-1; gamma: dimensionless; f_stall: pN; kT: pN nm.
    Returns:
        (F,) k_p.
    """
    exponent = gamma * (force - 0.5 * f_stall) * delta / kT  # (F,)
    return k_max * torch.special.expit(-exponent)


def contact_force(distances: torch.Tensor, tethered: torch.Tensor, mu_push: float, mu_tether: float | None,
                  f_max: float) -> torch.Tensor:
    """The membrane's normal force on barbed ends at signed distances d (F,), pN (> 0: the end pushes).

        F(d) = 2 mu_push (-d)_+  -  [tethered] k d_+ [k d_+ <= F_max]

    the forces of the push penalty mu_push (d_-)^2 and of the capped tether spring
    k/2 min(d_+, F_max/k)^2 (energies.contact; tested against the effects' obstacle forces).
    ``mu_tether`` None: no tether effect.
    """
    force = 2.0 * mu_push * torch.clamp(-distances, min=0.0)
    if mu_tether is not None:
        pull = mu_tether * torch.clamp(distances, min=0.0)
        force = force - torch.where(tethered & (pull <= f_max), pull, torch.zeros_like(pull))
    return force


def branching_rate(density: torch.Tensor, k_max: float, band_width: float, n_ref: float) -> torch.Tensor:
    """Branching rate of an untethered filament (paper section 5.2), s^-1.

        k_br,i = k_br,max / (1 + rho_i L / n_ref)

    rho_i L is the number of tethered ends within a window of width L about end i (for the
    default window, L itself), so n_ref is the count at which branching is halved.

    Args:
        density: (F,) rho_i, tethered barbed ends per nm along x (:func:`tethered_density`).
        k_max: k_br,max, s^-1; band_width: L, nm; n_ref: a number of ends.
    Returns:
        (F,) k_br.
    """
    return k_max / (1.0 + density * (band_width / n_ref))


def tethered_density(ends: torch.Tensor, tethered: torch.Tensor, x_max: float, window: float) -> torch.Tensor:
    """Local density of tethered barbed ends along x, per nm (rho_i of the branching rate).

        rho_i = #{j tethered : |x_i - x_j|_per <= window/2} / window,
        |dx|_per = min_k |dx - k x_max|  (periodic in x; end i counts itself if tethered).

    O(F log F): the tethered x are sorted once with their images at -x_max and +x_max, and
    each window is counted by two binary searches.  A window of x_max or more holds all T.

    Args:
        ends: (F, 3) barbed ends, nm (x in any period).
        tethered: (F,) bool.
        x_max: period in x, nm; window: width, nm (> 0).
    Returns:
        (F,) rho, per nm.
    """
    x = _wrapped(ends[:, 0], x_max)  # (F,)
    xt = x[tethered].sort().values  # (T,)
    if window >= x_max:
        count = torch.full_like(x, float(xt.numel()))
    else:
        images = torch.cat([xt - x_max, xt, xt + x_max])  # (3T,) sorted: the three periods in order
        half = 0.5 * window
        above = torch.searchsorted(images, x + half, right=True)  # (F,) images <= x + w/2
        below = torch.searchsorted(images, x - half, right=False)  # (F,) images < x - w/2
        count = (above - below).to(x.dtype)  # one image of each end at most: the window is shorter than x_max
    return count / window


def _wrapped(x: torch.Tensor, x_max: float) -> torch.Tensor:
    """x mapped into [0, x_max)."""
    x = torch.remainder(x, x_max)
    return torch.where(x >= x_max, x - x_max, x)


def event_probability(rate: torch.Tensor, dt: float) -> torch.Tensor:
    """Probability of at least one event of a Poisson process of ``rate`` within dt: 1 - exp(-rate dt).

    Computed as -expm1(-rate dt), exact also for rate dt far below the float epsilon.
    A tensor rate keeps its dtype; a number is read as float64.
    """
    rate = rate if isinstance(rate, torch.Tensor) else torch.as_tensor(rate, dtype=torch.float64)
    return -torch.expm1(-rate * dt)


def substeps_needed(max_rate: float, dt: float, limit: float = 0.1) -> int:
    """The fewest sub-steps n >= 1 with max_rate * dt / n <= limit.

    n = ceil(max_rate dt / limit), with a relative slack of 1e-12 so that a product that is a
    whole number up to rounding (10 s^-1 x 0.1 s / 0.1) does not add a sub-step.
    """
    _checks.positive("max_rate", max_rate, allow_zero=True)
    _checks.positive("dt", dt, allow_zero=True)
    _checks.positive("limit", limit)
    return max(1, math.ceil(max_rate * dt / limit * (1 - 1e-12)))


def _perpendicular(f: torch.Tensor) -> torch.Tensor:
    """(K, 3) a unit vector perpendicular to each unit row of f (K, 3)."""
    near_x = f[:, :1].abs() >= 0.9  # (K, 1): cross with e_y there, with e_x elsewhere
    helper = torch.cat([~near_x, near_x, torch.zeros_like(near_x)], dim=1).to(f.dtype)  # (K, 3)
    e1 = torch.linalg.cross(f, helper)
    return e1 / torch.linalg.vector_norm(e1, dim=-1, keepdim=True)


def branch_directions(parent_dirs: torch.Tensor, angle: float, generator: torch.Generator, *,
                      plane_normal=None, spread: float = math.pi / 2) -> torch.Tensor:
    """Directions of K daughter filaments, each at ``angle`` to its mother's (the Arp2/3 rule).

        f_d = cos(theta) f + sin(theta) (cos(phi) e1 + sin(phi) e2),   e1, e2, f orthonormal,

    so that angle(f, f_d) = theta exactly.  The azimuth phi about the mother's axis is
    uniform on [0, 2 pi) (no preferred side).  With ``plane_normal`` p, e1 = p x f / |p x f|
    lies in the plane p^T x = 0 and phi = s pi + eta with s in {0, 1} (either side, equally
    likely) and eta uniform in [-spread, spread]: spread = 0 keeps a mother lying in the plane
    and her daughters in it, spread = pi/2 is the uniform azimuth again.  A mother along p
    has no such side and gets the uniform azimuth.

    Args:
        parent_dirs: (K, 3) mother directions (normalised here).
        angle: theta in radians, in (0, pi).
        generator: the run's generator (two uniforms per daughter are drawn).
        plane_normal: None, or (3,) the normal of the plane the branches should keep to.
        spread: half-width of the azimuth's interval about the plane, radians in [0, pi/2].
    Returns:
        (K, 3) unit daughter directions.
    """
    f = parent_dirs / torch.linalg.vector_norm(parent_dirs, dim=-1, keepdim=True)  # (K, 3)
    u = torch.rand((f.shape[0], 2), generator=generator, device=f.device, dtype=f.dtype)  # (K, 2)
    e1 = _perpendicular(f)
    phi = 2 * math.pi * u[:, 0]  # (K,)
    if plane_normal is not None:
        p = torch.as_tensor(plane_normal, dtype=f.dtype, device=f.device).expand_as(f)
        side = torch.linalg.cross(p, f)  # (K, 3) in the plane, perpendicular to f
        norm = torch.linalg.vector_norm(side, dim=-1, keepdim=True)
        in_plane = norm > 1e-6 * torch.linalg.vector_norm(p, dim=-1, keepdim=True)  # (K, 1)
        e1 = torch.where(in_plane, side / norm.clamp_min(torch.finfo(f.dtype).tiny), e1)
        restricted = math.pi * torch.floor(2 * u[:, 0]) + spread * (2 * u[:, 1] - 1)  # (K,)
        phi = torch.where(in_plane[:, 0], restricted, phi)
    e2 = torch.linalg.cross(f, e1)
    out = math.cos(angle) * f + math.sin(angle) * (torch.cos(phi)[:, None] * e1 + torch.sin(phi)[:, None] * e2)
    return out / torch.linalg.vector_norm(out, dim=-1, keepdim=True)
