"""Signed distance of obstacle points to the membrane (paper section 3.2).

Two definitions, both > 0 for a point inside the cell (on the side of -n):

``"grid"`` (the paper's)
    Find the point r0 of the fine grid F nearest to the obstacle F_i (without
    gradients), then take the distance to the tangent plane there,
    ``d = (r0 - F_i) . n0``, which is differentiable with respect to the control
    points.  The fine grid is the paper's refinement: the centroids of the q^2
    sub-triangles of every element.  For a membrane with ``rule="paper"`` these are
    its quadrature points, so a geometry from ``membrane()`` can be reused; for any
    other rule (or another ``search_q``) the grid is a separate paper refinement with
    ``search_q`` sub-triangles per element edge, evaluated here without gradients.

``"exact"``
    The closest point of the spline surface: a few damped Newton steps on
    ``|r(s) - F_i|^2 / 2`` in parameter space from the nearest grid point (no
    gradients), then ``d = (r(s*) - F_i) . n(s*)`` at the projected parameter point.
    At an interior closest point r - F_i is parallel to n, so this is the signed
    Euclidean distance and, by the envelope theorem, its gradient at fixed s* is the
    gradient of the minimum distance.  Where the projection ends on the rear boundary
    (s2 = 0 or L2) the signed Euclidean distance ``sign((r - F_i) . n) |r - F_i|`` is
    returned instead.

Periodic seam.  The membrane lives in T^1 x R^2 with period x_max in x; an obstacle
at x is the same as one at x + k x_max.  All distances are torus distances: the
search compares minimum images in x, and the differentiable distance uses the image
of F_i nearest to r0.

Search (no gradients; O(N) for cell statistics plus about M log E, not M N).  The fine
points are grouped by parameter cell (the 2 P points of its two triangles) and each
cell gets a centre and a radius.  A KD-tree with an x-periodic box holds the E cell
centres, rebuilt per call; for each obstacle the K nearest centres are queried and
the points of those cells that may hold a closer point than the best so far are
compared.  The answer is accepted when the K-th nearest centre is farther than the
best distance plus the largest cell radius (then no other cell can hold a closer
point); otherwise K grows four-fold for that obstacle.  The result is the exact
nearest fine point, the same as the plain loop :func:`reference_signed_distance`.

Shape legend: M obstacles, N fine grid points, E parameter cells, G = 2 P points per cell.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch
from scipy.spatial import cKDTree

from . import _checks
from .geometry.basis import ControlGrid, element_basis
from .geometry.quadrature import make_rule
from .geometry.surface import Geometry
from .geometry.vectors import dot

METHODS = ("grid", "exact")

#: cell centres queried per obstacle in the first round of the search
_FIRST_CELLS = 16
#: candidate fine points compared in one batch (bounds the memory of the search)
_BATCH_POINTS = 1 << 18


@dataclasses.dataclass(frozen=True)
class Nearest:
    """Result of the nearest-point search (no gradients).

    Attributes:
        params: (M, 2) parameter point of the nearest fine grid point.
        index: (M,) index of the nearest fine grid point in the search grid.
        image: (M,) integer k such that F_i - k x_max e_x is the image of F_i nearest
            to the membrane point (the one the distance is measured to).
        distance: (M,) Euclidean (torus) distance to the nearest fine grid point, nm.
    """

    params: torch.Tensor
    index: torch.Tensor
    image: torch.Tensor
    distance: torch.Tensor


# ---------------------------------------------------------------------- the search grid
@functools.lru_cache(maxsize=8)
def _paper_basis(grid: ControlGrid, q: int):
    """Values of the paper refinement's basis: index (2, E, 12), phi (2, P, 12), params (N, 2)."""
    basis = element_basis(grid, make_rule("paper", q))
    return basis.index, basis.phi[:, 0], basis.params


def search_grid(membrane, q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions (N, 3) and parameters (N, 2) of the paper's fine grid with ``q``, no gradients.

    The point order is that of ``Membrane.forward()`` for ``rule="paper"``:
    (orientation, point, cell), so point ``(o P + p) E + e`` lies in cell e.
    """
    index, phi, params = _paper_basis(membrane.grid, q)
    ref = membrane.control_points
    with torch.no_grad():
        y = membrane.periodic_part()  # (C, 3)
        index_t = torch.as_tensor(index, device=ref.device)
        phi_t = torch.as_tensor(phi, dtype=ref.dtype, device=ref.device)
        params_t = torch.as_tensor(params, dtype=ref.dtype, device=ref.device)
        values = torch.einsum("opk,oekc->opec", phi_t, y[index_t])  # (2, P, E, 3)
        points = values.reshape(-1, 3).clone()
        points[:, 0] += params_t[:, 0]
    return points, params_t


def _minimum_image(diff: torch.Tensor, x_max: float) -> torch.Tensor:
    """diff (..., 3) with its x component moved by a multiple of x_max into [-x_max/2, x_max/2]."""
    dx = diff[..., 0] - x_max * torch.round(diff[..., 0] / x_max)
    return torch.cat([dx[..., None], diff[..., 1:]], dim=-1)


def _wrap(x: np.ndarray, x_max: float) -> np.ndarray:
    """Coordinates (..., 3) with x in [0, x_max), as the periodic KD-tree requires."""
    out = np.array(x, dtype=np.float64, copy=True)
    out[..., 0] = np.mod(out[..., 0], x_max)
    out[..., 0][out[..., 0] >= x_max] = 0.0  # mod of a tiny negative number rounds to x_max
    return out


def _closest_in_pairs(planes: torch.Tensor, owner: torch.Tensor, cells: torch.Tensor, obstacles: torch.Tensor,
                      x_max: float):
    """Nearest point of each (obstacle, cell) pair: (distance (Q,), point slot g (Q,)).

    planes (3, E, G) the fine points by coordinate and cell; owner (Q,) obstacle row of
    each pair; cells (Q,) its cell id.  One coordinate at a time on (q, G) blocks of
    contiguous rows, the x difference as a minimum image.
    """
    chunk = max(1, _BATCH_POINTS // planes.shape[2])
    dist, slot = [], []
    for start in range(0, owner.shape[0], chunk):
        o, c = owner[start:start + chunk], cells[start:start + chunk]
        dist2 = None
        for k in range(3):
            diff = obstacles[o, k, None] - planes[k].index_select(0, c)  # (q, G)
            if k == 0:
                diff = diff - x_max * torch.round(diff / x_max)
            dist2 = diff * diff if dist2 is None else dist2.addcmul_(diff, diff)
        d2, g = dist2.min(dim=1)
        dist.append(d2.sqrt())
        slot.append(g)
    return torch.cat(dist), torch.cat(slot)


def nearest_grid_point(points: torch.Tensor, params: torch.Tensor, obstacles: torch.Tensor, num_cells: int,
                       x_max: float) -> Nearest:
    """Exact nearest fine grid point of every obstacle, in the torus metric (no gradients).

    Rounds over the K nearest cell centres (K = 16, 64, ... for the obstacles still
    open).  In a round only the cells whose lower bound |F - c| - R_c does not exceed
    the best distance found so far are compared point by point, the first cell always;
    an obstacle is closed when its K-th centre lies farther than best + max R_c.

    Args:
        points: (N, 3) fine grid positions in cell layout: point ``g E + e`` lies in cell e.
        params: (N, 2) their parameter coordinates.
        obstacles: (M, 3) obstacle positions (any x; the seam is handled).
        num_cells: E, the number of cells.
        x_max: the period in x (nm).
    """
    with torch.no_grad():
        points = points.detach()
        obstacles = obstacles.detach().to(points.dtype)
        m, dev = obstacles.shape[0], points.device
        planes = points.reshape(-1, num_cells, 3).permute(2, 1, 0).contiguous()  # (3, E, G)
        centre = planes.mean(2)  # (3, E)
        radius = (planes - centre[:, :, None]).square_().sum(0).amax(1).sqrt()  # (E,)
        centre = centre.T  # (E, 3)
        radius_np = radius.cpu().double().numpy()
        r_max = float(radius_np.max())
        tree = cKDTree(_wrap(centre.cpu().double().numpy(), x_max), boxsize=[x_max, 0.0, 0.0])
        query = _wrap(obstacles.cpu().double().numpy(), x_max)
        best = torch.full((m,), float("inf"), dtype=points.dtype, device=dev)
        index = torch.zeros(m, dtype=torch.int64, device=dev)
        todo, checked, k = np.arange(m), 0, min(_FIRST_CELLS, num_cells)
        while todo.size:
            centre_dist, cells = tree.query(query[todo], k=k)  # (m, k), sorted by distance
            centre_dist, cells = centre_dist.reshape(todo.size, k), cells.reshape(todo.size, k)
            if checked == 0:  # the cell of the nearest centre gives a first upper bound
                _compare(planes, todo, cells[:, 0], obstacles, best, index, x_max)
            bound = best[torch.as_tensor(todo, device=dev)].cpu().double().numpy()
            pick = centre_dist - radius_np[cells] <= bound[:, None]  # cells that may hold a closer point
            pick[:, : max(checked, 1)] = False  # compared already, or excluded by a larger bound
            rows, cols = np.nonzero(pick)
            if rows.size:
                _compare(planes, todo[rows], cells[rows, cols], obstacles, best, index, x_max)
            bound = best[torch.as_tensor(todo, device=dev)].cpu().double().numpy()
            # no cell beyond the k-th centre can hold a point closer than that centre's distance - r_max
            closed = np.ones(todo.size, dtype=bool) if k == num_cells else centre_dist[:, -1] - r_max > bound
            todo, checked, k = todo[~closed], k, min(4 * k, num_cells)
        near = points[index]
        image = torch.round((obstacles[:, 0] - near[:, 0]) / x_max)
    return Nearest(params=params[index], index=index, image=image, distance=best)


def _compare(planes, owner: np.ndarray, cells: np.ndarray, obstacles, best, index, x_max: float) -> None:
    """Compare obstacle owner[q] with the points of cell cells[q]; keep the nearest in best, index (in place)."""
    dev = planes.device
    owner_t = torch.as_tensor(owner, device=dev)
    cells_t = torch.as_tensor(cells, device=dev)
    dist, slot = _closest_in_pairs(planes, owner_t, cells_t, obstacles, x_max)
    pair_index = slot * planes.shape[1] + cells_t  # (Q,) fine point index g E + e
    new_best = best.scatter_reduce(0, owner_t, dist, reduce="amin")
    wins = dist <= new_best[owner_t]
    candidate = torch.full_like(index, torch.iinfo(torch.int64).max)
    candidate = candidate.scatter_reduce(0, owner_t[wins], pair_index[wins], reduce="amin")  # ties: lowest index
    index.copy_(torch.where(new_best < best, candidate, index))
    best.copy_(new_best)


# ---------------------------------------------------------------------- the distance
def normal_plane_distance(points: torch.Tensor, normals: torch.Tensor, obstacles: torch.Tensor) -> torch.Tensor:
    """(r - F) . n for (M, 3) surface points, unit normals and obstacle images (nm)."""
    return dot(points - obstacles, normals)


def _image(obstacles: torch.Tensor, image: torch.Tensor, x_max: float) -> torch.Tensor:
    """F - k x_max e_x, the obstacle images the distances are measured to."""
    shift = torch.zeros_like(obstacles)
    shift[:, 0] = image.to(obstacles.dtype) * x_max
    return obstacles - shift


def _objective(membrane, y: torch.Tensor, s: torch.Tensor, obstacles: torch.Tensor):
    """r - F and its parameter derivatives at s (M, 2), and f = |r - F|^2 / 2 (no Geometry built).

    Returns e (M, 3), the five derivatives r_1, r_2, r_11, r_12, r_22 (each (M, 3)) and f (M,);
    ``y`` (C, 3) is the membrane's periodic part, evaluated once per projection.
    """
    basis = membrane.basis.at(s)
    r, *rest = membrane._with_affine(membrane.basis.evaluate(y, basis), s[:, 0])
    e = r - obstacles
    return e, rest, 0.5 * (e * e).sum(-1)


def _clamped(s: torch.Tensor, l2: float) -> torch.Tensor:
    """Parameter points (M, 2) with s2 clamped to [0, L2] (s1 is periodic, left as it is)."""
    return torch.stack([s[:, 0], s[:, 1].clamp(0.0, l2)], -1)


# the projection stops when every Newton step is below this many cells: the closest points it returns are known
# to about this much of a cell (the last step, not taken), whatever the solve's tolerance asks of them
PROJECTION_TOL = 1e-10
# how many ulps of |e| |F| the rounding of f = |e|^2 / 2 may reach (project's halving test): each coordinate of
# r(s) is a sum of terms of about |F|'s size, so e = r - F carries a few ulps of |F|; 2 sufficed in
# tests/test_distance.py's far-out case, 16 leaves room for longer sums
ROUNDING_ULPS = 16.0


def project(membrane, obstacles: torch.Tensor, start: torch.Tensor, steps: int = 12,
            tol: float = PROJECTION_TOL) -> torch.Tensor:
    """Parameter points (M, 2) of the closest surface points, by damped Newton (no gradients).

    Minimises f(s) = |r(s) - F|^2 / 2 from ``start`` (M, 2): Newton steps where the
    Hessian is positive definite, Gauss-Newton steps elsewhere, each limited to one
    cell and halved until f does not grow by more than it rounds (``ROUNDING_ULPS``
    ulps of |e| |F|, e = r - F: far from the origin a converged point's last step
    lowers f by less).  s2 is kept in [0, L2] (on an edge with the
    step pointing out, a one-dimensional step in s1); s1 is free (the membrane is
    periodic).  ``obstacles`` (M, 3) must be the images nearest to ``start``.

    The iteration stops when every step is below ``tol`` cells.  A point leaves it early
    when eight halvings did not keep its f from growing (stalled: from an unchanged s its
    next step would be the same, so it would only hold the others back).  Only the points
    still iterating are evaluated, and in the halvings only those whose f grew: with a
    thousand barbed ends a few such points had every point evaluated up to eight times a
    step, most of a lamellipodium's projection (docs/model.md).
    """
    grid = membrane.grid
    step_max = min(grid.h1, grid.h2)
    with torch.no_grad():
        y = membrane.periodic_part()
        s = start.detach().clone()
        slack = (1e-13 * step_max) ** 2
        eps = torch.finfo(s.dtype).eps
        active = torch.arange(s.shape[0], device=s.device)
        sa, fa = s, obstacles
        e, (r1, r2, r11, r12, r22), f = _objective(membrane, y, sa, fa)
        scale = torch.linalg.vector_norm(fa, dim=-1)  # |F| (A,): the size of the terms r - F is summed from
        for _ in range(steps):
            g1, g2 = dot(r1, e), dot(r2, e)
            a11, a12, a22 = dot(r1, r1), dot(r1, r2), dot(r2, r2)
            h11, h12, h22 = a11 + dot(r11, e), a12 + dot(r12, e), a22 + dot(r22, e)
            newton = (h11 > 0) & (h11 * h22 - h12**2 > 1e-12 * a11 * a22)
            h11, h12, h22 = torch.where(newton, h11, a11), torch.where(newton, h12, a12), torch.where(newton, h22, a22)
            det = h11 * h22 - h12**2
            ds1, ds2 = -(h22 * g1 - h12 * g2) / det, -(h11 * g2 - h12 * g1) / det
            outward = ((sa[:, 1] <= 0) & (ds2 < 0)) | ((sa[:, 1] >= grid.L2) & (ds2 > 0))
            ds1 = torch.where(outward, -g1 / h11, ds1)
            ds2 = torch.where(outward, torch.zeros_like(ds2), ds2)
            ds = torch.stack([ds1, ds2], -1)  # (A, 2)
            length = torch.linalg.vector_norm(ds, dim=-1)
            if length.max().item() <= tol * step_max:  # the converged points step on until the last has
                break  # converged: the residual of an implicit gradient's local root reads them to 1e-10 pN
            ds = ds * torch.clamp(step_max / length.clamp_min(1e-300), max=1.0)[:, None]
            t = torch.ones_like(f)
            trial = _clamped(sa + ds, grid.L2)
            trial_e, (*trial_d,), trial_f = _objective(membrane, y, trial, fa)
            # f = |e|^2 / 2 rounds by about |e| eps |F| (e = r - F, each of r's coordinates summed from terms of |F|'s
            # size): at a lamellipodium's front (|F| ~ 1e4 nm) more than f's relative 1e-12, which made points halve
            # seven times for nothing
            rounding = ROUNDING_ULPS * eps * torch.sqrt(2.0 * f) * scale
            ok = trial_f <= f * (1 + 1e-12) + slack + rounding
            for _ in range(7):  # halve the step of every point whose f grew: those alone are evaluated again
                if bool(ok.all()):
                    break
                redo = torch.nonzero(~ok)[:, 0]
                t[redo] = 0.5 * t[redo]
                redo_s = _clamped(sa[redo] + t[redo, None] * ds[redo], grid.L2)
                trial[redo] = redo_s
                redo_e, redo_d, redo_f = _objective(membrane, y, redo_s, fa[redo])
                trial_e[redo], trial_f[redo] = redo_e, redo_f
                for kept, new in zip(trial_d, redo_d):
                    kept[redo] = new
                ok[redo] = redo_f <= f[redo] * (1 + 1e-12) + slack + rounding[redo]
            s[active] = torch.where(ok[:, None], trial, sa)
            if not bool(ok.all()):  # the stalled points keep their s
                active, trial, fa, scale = active[ok], trial[ok], fa[ok], scale[ok]
                trial_e, trial_f = trial_e[ok], trial_f[ok]
                trial_d = [d[ok] for d in trial_d]
            sa, e, (r1, r2, r11, r12, r22), f = trial, trial_e, trial_d, trial_f
            if active.shape[0] == 0:
                break
    return s


def signed_distance(membrane, points: torch.Tensor, method: str = "grid", geometry: Geometry | None = None,
                    search_q: int | None = None) -> torch.Tensor:
    """Signed distances (M,) of obstacle points to the membrane, > 0 inside the cell (nm).

    Differentiable with respect to the control points; the search itself carries no
    gradient.  See the module docstring for the two methods and the seam.

    Args:
        membrane: the :class:`~torchmembrane.Membrane`.
        points: (M, 3) obstacle positions on the membrane's device and dtype.
        method: ``"grid"`` (the paper's normal-plane distance at the nearest fine grid
            point) or ``"exact"`` (closest-point projection onto the spline surface).
        geometry: ``membrane()`` already computed in this evaluation; reused when the
            membrane's rule is the paper's with ``q == search_q`` (then its points are
            the fine grid and the distance is gathered from it), ignored otherwise.
        search_q: sub-triangles per element edge of the fine grid searched; default the
            membrane's q.  With any rule but ``"paper"`` the grid is always this
            separate paper refinement.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    ref = membrane.control_points
    _checks.finite_tensor("points", points, (-1, 3))
    _checks.same_device_dtype("points", points, ref)
    q = membrane.rule.q if search_q is None else search_q
    if isinstance(q, bool) or not isinstance(q, int) or q < 1:
        raise ValueError(f"search_q must be an integer >= 1, got {search_q!r}")
    if geometry is not None and not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a Geometry from membrane(), got {type(geometry).__name__}")
    if points.shape[0] == 0:
        return torch.zeros(0, dtype=ref.dtype, device=ref.device) + 0.0 * ref.sum()
    own_grid = membrane.rule.name == "paper" and q == membrane.rule.q
    if geometry is not None and own_grid:
        if len(geometry) != membrane.num_points:
            raise ValueError(
                f"geometry has {len(geometry)} points but membrane() has {membrane.num_points}; pass membrane()'s geometry"
            )
        grid_points, grid_params = geometry.points.detach(), geometry.params.detach()
    else:
        grid_points, grid_params = search_grid(membrane, q)
    x_max = float(membrane.grid.x_max)
    near = nearest_grid_point(grid_points, grid_params, points, membrane.grid.num_cells, x_max)
    images = _image(points, near.image, x_max)
    if method == "grid":
        if geometry is not None and own_grid:
            return normal_plane_distance(geometry.points[near.index], geometry.normals[near.index], images)
        geo = membrane.evaluate(near.params)
        return normal_plane_distance(geo.points, geo.normals, images)
    s = project(membrane, images, near.params)
    geo = membrane.evaluate(s)
    e = geo.points - images
    plane = dot(e, geo.normals)
    L2 = membrane.grid.L2
    on_edge = (s[:, 1] <= 1e-12 * L2) | (s[:, 1] >= L2 * (1 - 1e-12))
    if not on_edge.any():
        return plane
    norm = torch.linalg.vector_norm(torch.where(on_edge[:, None], e, torch.ones_like(e)), dim=-1)
    # at e ~ 0 (the obstacle on the surface, within the edge test's 1e-12 L2) the plane's gradient: |e| there is
    # round-off whose direction is noise, and sign(plane) = 0 would zero the gradient (seen on an AVX2 CPU,
    # |e| = 9e-16 nm along y at an obstacle on the rear edge)
    euclid = torch.where(norm.detach() > 1e-12 * L2, torch.sign(plane.detach()) * norm, plane)
    return torch.where(on_edge, euclid, plane)


def reference_signed_distance(grid_points: torch.Tensor, grid_normals: torch.Tensor, obstacles: torch.Tensor,
                              x_max: float, images: int = 4) -> torch.Tensor:
    """The grid distance by a plain loop over obstacles, points and periodic images (for tests).

    For each obstacle, every fine point and every image F + k x_max e_x with |k| <= images
    is compared; the nearest pair gives (r0 - F_k) . n0.  O(M N), no tree, no batching.
    """
    out = []
    for f in obstacles.tolist():
        best = (float("inf"), 0, 0)
        for j, p in enumerate(grid_points.tolist()):
            for k in range(-images, images + 1):
                dist2 = (p[0] - f[0] - k * x_max) ** 2 + (p[1] - f[1]) ** 2 + (p[2] - f[2]) ** 2
                if dist2 < best[0]:
                    best = (dist2, j, k)
        _, j, k = best
        p, n = grid_points[j].tolist(), grid_normals[j].tolist()
        out.append((p[0] - f[0] - k * x_max) * n[0] + (p[1] - f[1]) * n[1] + (p[2] - f[2]) * n[2])
    return torch.tensor(out, dtype=grid_points.dtype)
