"""Discrete Willmore energy of a triangle mesh with the cotangent Laplacian.

The like-for-like baseline of the box-spline bending energy: the same surfaces, the
same parameter grid, the same number of unknowns per grid point, the gradient by
autograd.  Everything is a pure torch function of the vertex positions.

The mesh.  Vertices sit at the parameter grid points (i h1, j h2), i = 0 .. n1 - 2,
j = 0 .. n2 - 1 (h_i = L_i / (n_i - 1), as for :class:`~torchmembrane.Membrane`), so a
mesh has (n1 - 1) n2 vertices against the spline's (n1 - 1)(n2 + 2) control points:
the spline has two extra rows of control points (j2 = -1 and n2) outside the domain.
Every cell is cut along the diagonal (i, j) -> (i + 1, j + 1), the third direction of
the box spline, into (a, b, c) and (a, c, d) with a = (i, j), b = (i + 1, j),
c = (i + 1, j + 1), d = (i, j + 1): every interior vertex has valence 6, and the face
normals (b - a) x (c - a) point out of the cell like the membrane's r_1 x r_2.
Periodic in x: column n1 - 1 is column 0 moved by (x_max, 0, 0), so a face that
reaches past the last column uses column 0 plus that shift (``GridMesh.wraps``) and
the mesh has no seam.

The energy (Meyer, Desbrun, Schroeder, Barr 2003).  With the cotangent Laplacian

    (L x)_v = 1/2 sum_{edges vw} (cot alpha_vw + cot beta_vw) (x_w - x_v)  ~  A_v Delta_S x,

and Delta_S x = -2 H n (H > 0 where the surface bends away from the outward normal n,
the package's convention), the mean-curvature normal is  H n ~ -(L x)_v / (2 A_v)  and

    int H^2 d sigma  ~  sum_v |H n|_v^2 A_v  =  sum_v |L x|_v^2 / (4 A_v).

Vertex areas A_v (``area=``): ``"mixed"`` (the default) are Meyer et al.'s mixed
Voronoi areas (the Voronoi cell inside non-obtuse triangles; A/2 to the obtuse corner and
A/4 to the others in an obtuse one); ``"barycentric"`` gives every corner A/3.  Both
sum to the mesh area.  The grid's triangles are right-angled at b in parameter space,
so on a curved surface they sit at the switch between the two cases of the mixed area
(the areas are continuous there; their derivative jumps).  On surfaces that are
straight along a grid direction (the cylinder, the sinusoidal sheet, the hairpin) the
triangles stay exactly right-angled and their areas vary with one grid index only, so
both kinds give every interior vertex the same area, A_k + A_k-1 for the triangle areas
A_k, A_k-1 of the two cell columns (or rows) it touches; the energies then differ only
through the boundary rows, and on these three surfaces not at all to rounding.

Free edges s2 = 0 and L2 (``boundary=``).  At a boundary vertex the cotangent
Laplacian sees only half a one-ring: L x there is dominated by the boundary's
conormal (a length, O(h), not an area times a curvature, O(h^2)), so it is not a
curvature at all.  The choices:

* ``"extrapolate"`` (the default): H^2 of the boundary rows is extrapolated linearly
  from the two nearest interior rows, H^2_0 = 2 H^2_1 - H^2_2, and every vertex enters
  the sum with its own area (the boundary row covers the half cells along the edge).
  Second order like the interior; needs n2 >= 4.  (Extrapolating the vector H n
  instead is also second order but not exact on the cylinder: |2 n_1 - n_2| != 1.)
* ``"exclude"``: the boundary rows are left out of the sum; the strips of width h2/2
  along both edges are then missing, a first-order error where H does not vanish at
  the edge (the sinusoidal sheet), none where it does (the hairpin's flat ends).
* ``"raw"``: the boundary vertices' own |L x|^2 / (4 A_v); wrong by O(1) per boundary
  vertex, growing like 1/h in total.  Kept only to show why the other two exist.

``experiments/accuracy_vs_time.py`` measures all of them (``cotangent_variants.md``);
``tests/test_cotangent.py`` asserts the orders.

Shape legend: V vertices, F faces (2 (n1 - 1)(n2 - 1)).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np
import torch

VERTEX_AREAS = ("mixed", "barycentric")
BOUNDARY_MODES = ("extrapolate", "exclude", "raw")


@dataclasses.dataclass(frozen=True, eq=False)
class GridMesh:
    """The three-direction triangle mesh of a parameter grid, periodic in x.

    Attributes:
        n1, n2: parameter grid points in s1 (periodic) and s2, as for ``Membrane``.
        x_max: period in x (nm), equal to the parameter length L1.
        L2: parameter length in s2 (nm).
        faces: (F, 3) int64 vertex indices, vertex (i, j) being ``i * n2 + j``.
        wraps: (F, 3) 0 or 1: periods of (x_max, 0, 0) added to each corner.
        params: (V, 2) parameter coordinates (s1, s2) of the vertices, float64.
        corner_index, corner_wraps: (3, F) ``faces.T`` and ``wraps.T``, contiguous (the
            layout the kernels gather with).
    """

    n1: int
    n2: int
    x_max: float
    L2: float
    faces: torch.Tensor
    wraps: torch.Tensor
    params: torch.Tensor
    corner_index: torch.Tensor = dataclasses.field(repr=False)
    corner_wraps: torch.Tensor = dataclasses.field(repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(columns, rows) of vertices: (n1 - 1, n2)."""
        return (self.n1 - 1, self.n2)

    @property
    def num_vertices(self) -> int:
        return (self.n1 - 1) * self.n2

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]


def grid_mesh(n1: int, n2: int, x_max: float, L2: float) -> GridMesh:
    """The mesh of the n1 x n2 parameter grid (vertices at (i h1, j h2)); see the module doc."""
    for name, value, low in (("n1", n1, 3), ("n2", n2, 2)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
        if value < low:
            raise ValueError(f"{name} must be >= {low}, got {value}")
    for name, value in (("x_max", x_max), ("L2", L2)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise TypeError(f"{name} must be a number in nm, got {type(value).__name__}")
        if not math.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a positive finite length in nm, got {value}")
    cols = n1 - 1
    i, j = np.meshgrid(np.arange(cols), np.arange(n2 - 1), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    nxt = (i + 1) % cols
    wrap = (i + 1 == cols).astype(np.int64)
    zero = np.zeros_like(wrap)
    a, b, c, d = i * n2 + j, nxt * n2 + j, nxt * n2 + j + 1, i * n2 + j + 1
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    wraps = np.concatenate([np.stack([zero, wrap, wrap], -1), np.stack([zero, wrap, zero], -1)])
    s1 = np.arange(cols) * (x_max / (n1 - 1))
    s2 = np.linspace(0.0, L2, n2)
    params = np.stack(np.meshgrid(s1, s2, indexing="ij"), -1).reshape(-1, 2)
    return GridMesh(int(n1), int(n2), float(x_max), float(L2), torch.as_tensor(faces), torch.as_tensor(wraps),
                    torch.as_tensor(params), torch.as_tensor(faces.T.copy()), torch.as_tensor(wraps.T.copy()))


def grid_vertices(fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], mesh: GridMesh,
                  dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """(V, 3) vertex positions fn(s1, s2) at the mesh's parameter points (nm).

    ``fn`` is a surface's periodic parametrization as for ``Membrane.fit``
    (fn(L1, s2) = fn(0, s2) + (x_max, 0, 0)); it is called in float64.
    """
    s = mesh.params
    out = torch.as_tensor(fn(s[:, 0], s[:, 1]))
    if out.shape != (mesh.num_vertices, 3):
        raise ValueError(f"fn(s1, s2) must return shape ({mesh.num_vertices}, 3), got {tuple(out.shape)}")
    return out.detach().to(dtype).clone()


def _corners(vertices: torch.Tensor, mesh: GridMesh) -> torch.Tensor:
    """(3, 3, F) corner positions [coordinate, corner, face], with the periodic shift applied.

    Coordinates first, so that dot and cross products are sums of contiguous (F,) rows.
    """
    if vertices.dim() != 2 or vertices.shape != (mesh.num_vertices, 3):
        raise ValueError(f"vertices must have shape ({mesh.num_vertices}, 3), got {tuple(vertices.shape)}")
    index = mesh.corner_index.to(vertices.device)  # (3, F)
    x, y, z = vertices.T[:, index].unbind(0)  # (3, F) each
    shift = mesh.corner_wraps.to(device=vertices.device, dtype=vertices.dtype) * mesh.x_max  # (3, F)
    return torch.stack([x + shift, y, z])


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product of (3, ...) component-first vectors (unbind: one backward node, not three selects)."""
    a0, a1, a2 = a.unbind(0)
    b0, b1, b2 = b.unbind(0)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _face_quantities(corners: torch.Tensor):
    """Edges u, v (3, 3, F) from corner k to k + 1 and k + 2, cotangents (3, F) of the
    corner angles, and twice the face areas (F,)."""
    u = corners.roll(-1, dims=1) - corners
    v = corners.roll(-2, dims=1) - corners
    cross = _cross(*(w.unbind(1)[0] for w in (u, v)))  # (3, F): u x v at corner 0 (the same at every corner)
    double_area = torch.sqrt((cross * cross).sum(0))  # (F,)
    cot = (u * v).sum(0) / double_area  # (3, F)
    return u, v, cot, double_area


def _laplacian(u, v, cot, index, num_vertices):
    """(3, V) L x from the face quantities: each corner's cotangent acts on the opposite edge."""
    flow = (0.5 * cot * (v - u)).reshape(3, -1)  # (3, 3 F): on the edge from corner k + 1 to k + 2
    out = torch.zeros(3, num_vertices, dtype=u.dtype, device=u.device)
    out = out.index_add(1, index.roll(-1, dims=0).reshape(-1), flow)
    return out.index_add(1, index.roll(-2, dims=0).reshape(-1), -flow)


def _vertex_areas(u, v, cot, double_area, index, num_vertices, area):
    if area not in VERTEX_AREAS:
        raise ValueError(f"area must be one of {VERTEX_AREAS}, got {area!r}")
    face_area = 0.5 * double_area  # (F,)
    if area == "barycentric":
        per_corner = (face_area / 3).expand(3, -1)
    else:
        voronoi = ((u * u).sum(0) * cot.roll(-2, dims=0) + (v * v).sum(0) * cot.roll(-1, dims=0)) / 8  # (3, F)
        obtuse_at = cot < 0  # (3, F)
        fallback = torch.where(obtuse_at, face_area / 2, face_area / 4)
        per_corner = torch.where(obtuse_at.any(0), fallback, voronoi)
    out = torch.zeros(num_vertices, dtype=u.dtype, device=u.device)
    return out.index_add(0, index.reshape(-1), per_corner.reshape(-1))


def cotangent_laplacian(vertices: torch.Tensor, mesh: GridMesh) -> torch.Tensor:
    """(V, 3) L x = 1/2 sum (cot alpha + cot beta)(x_w - x_v) (nm; ~ A_v Delta_S x).

    Not divided by any area; at the boundary rows it is the half-ring sum (see the module doc).
    """
    u, v, cot, _ = _face_quantities(_corners(vertices, mesh))
    return _laplacian(u, v, cot, mesh.corner_index.to(vertices.device), mesh.num_vertices).T


def vertex_areas(vertices: torch.Tensor, mesh: GridMesh, area: str = "mixed") -> torch.Tensor:
    """(V,) vertex areas A_v in nm^2 (``"mixed"`` Voronoi or ``"barycentric"``); they sum to the mesh area."""
    u, v, cot, double_area = _face_quantities(_corners(vertices, mesh))
    return _vertex_areas(u, v, cot, double_area, mesh.corner_index.to(vertices.device), mesh.num_vertices, area)


def mesh_area(vertices: torch.Tensor, mesh: GridMesh) -> torch.Tensor:
    """Area of the mesh in nm^2 (the sum of its triangles)."""
    c0, c1, c2 = _corners(vertices, mesh).unbind(1)
    cross = _cross(c1 - c0, c2 - c0)
    return 0.5 * torch.sqrt((cross * cross).sum(0)).sum()


def _normals_and_areas(vertices, mesh, area):
    """(3, V) H n and (V,) vertex areas."""
    u, v, cot, double_area = _face_quantities(_corners(vertices, mesh))
    index = mesh.corner_index.to(vertices.device)
    areas = _vertex_areas(u, v, cot, double_area, index, mesh.num_vertices, area)
    lap = _laplacian(u, v, cot, index, mesh.num_vertices)
    return -0.5 * lap / areas, areas


def mean_curvature_normals(vertices: torch.Tensor, mesh: GridMesh, area: str = "mixed") -> torch.Tensor:
    """(V, 3) the discrete mean-curvature normal H n = -(L x)_v / (2 A_v) (1/nm).

    The rows s2 = 0 and s2 = L2 carry their half-ring value, which is not a curvature
    (see the module doc).
    """
    hn, _ = _normals_and_areas(vertices, mesh, area)
    return hn.T


def willmore_density(vertices: torch.Tensor, mesh: GridMesh, area: str = "mixed",
                     boundary: str = "extrapolate") -> tuple[torch.Tensor, torch.Tensor]:
    """(V,) the discrete H^2 (1/nm^2) and (V,) the weights it is summed with (nm^2).

    The weights are the vertex areas, zero on the boundary rows for ``boundary="exclude"``;
    for ``"extrapolate"`` the boundary rows' H^2 is 2 H^2_1 - H^2_2 from the two nearest
    interior rows (exact where H^2 is linear across the edge, as on the cylinder and the
    sinusoidal sheet).
    """
    if boundary not in BOUNDARY_MODES:
        raise ValueError(f"boundary must be one of {BOUNDARY_MODES}, got {boundary!r}")
    if boundary == "extrapolate" and mesh.n2 < 4:
        raise ValueError(f"boundary='extrapolate' needs n2 >= 4 (two interior rows), got n2={mesh.n2}")
    if boundary == "exclude" and mesh.n2 < 3:
        raise ValueError(f"boundary='exclude' needs n2 >= 3 (an interior row), got n2={mesh.n2}")
    hn, areas = _normals_and_areas(vertices, mesh, area)
    h2 = (hn * hn).sum(0).reshape(mesh.shape)  # (n1 - 1, n2)
    areas = areas.reshape(mesh.shape)
    if boundary == "extrapolate":
        first = 2 * h2[:, 1:2] - h2[:, 2:3]
        last = 2 * h2[:, -2:-1] - h2[:, -3:-2]
        h2 = torch.cat([first, h2[:, 1:-1], last], 1)
    elif boundary == "exclude":
        edge = torch.zeros_like(areas[:, :1])
        areas = torch.cat([edge, areas[:, 1:-1], edge], 1)
    return h2.reshape(-1), areas.reshape(-1)


def willmore_energy(vertices: torch.Tensor, mesh: GridMesh, area: str = "mixed",
                    boundary: str = "extrapolate") -> torch.Tensor:
    """The discrete  int H^2 d sigma = sum_v H_v^2 A_v = sum_v |L x|_v^2 / (4 A_v)  (dimensionless).

    Differentiable in the vertices (autograd gives the gradient).

    Args:
        vertices: (V, 3) positions in nm, vertex (i, j) at row ``i * n2 + j``.
        mesh: the grid mesh (:func:`grid_mesh`).
        area: ``"mixed"`` or ``"barycentric"`` vertex areas.
        boundary: ``"extrapolate"``, ``"exclude"`` or ``"raw"`` treatment of the rows
            s2 = 0 and s2 = L2 (see the module doc).
    """
    h2, weights = willmore_density(vertices, mesh, area, boundary)
    return (h2 * weights).sum()
