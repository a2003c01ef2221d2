"""Closed-form per-point Hessian blocks of the bending and area densities (for optim.hessian).

The autograd blocks (optim.hessian.block_hessians) take 18 Hessian-vector products
through the whole geometry; these take a few dozen batched tensor products.  With
a = r_1, b = r_2, the first fundamental form E = a.a, F = a.b, G = b.b and
phi = E G - F^2 = |a x b|^2 = J^2, and the triple products T_v = (a x b) . v for
v = r_11, r_12, r_22:

* bending, 2 mu H^2 J w with H = -N / (2 J^3) and N = G T_11 - 2 F T_12 + E T_22:

      f = (mu w / 2) N^2 phi^(-5/2),
      grad^2 f = (mu w / 2) [2 phi^-5/2 gN gN^T + 2 N phi^-5/2 HN - 5 N phi^-7/2 (gN gphi^T + gphi gN^T)
                             - 5/2 N^2 phi^-7/2 Hphi + 35/4 N^2 phi^-9/2 gphi gphi^T];

* a density g(J) w of the area element J alone (the local area penalty, the area's
  curvature part):

      grad^2 (g(J) w) = w [g''(J) gJ gJ^T + g'(J) HJ],  gJ = gphi / (2J),  HJ = Hphi / (2J) - gphi gphi^T / (4 J^3).

Gradients are (N, 6, 3) over the six quantities (r, r_1, r_2, r_11, r_12, r_22), Hessians
(N, 6, 3, 6, 3); neither density depends on r itself.
"""
from __future__ import annotations

import torch

from ..geometry.vectors import dot
from . import native

A, B, P, Q, S = 1, 2, 3, 4, 5  # slots of r_1, r_2, r_11, r_12, r_22 in D


def _levi_civita(like: torch.Tensor) -> torch.Tensor:
    eps = torch.zeros(3, 3, 3, dtype=like.dtype, device=like.device)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        eps[i, j, k], eps[j, i, k] = 1.0, -1.0
    return eps


class StructuredBlocks:
    """Builds sum W C W^T + structured 3 x 3 blocks, the form every Hessian here takes.

    W (N, 18, r) holds gradients as columns, C (N, r, r) their symmetric coefficients; the
    blocks are identity or cross-product matrices at a few (slot, slot) places, kept apart
    (a dict of (N,) identity coefficients and one of (N, 3) axial vectors y, the block
    S(y) with x^T S(y) z = y . (x x z)) and added into the (N, 18, 18) result in place: a
    dense (slot, slot, point) buffer, mostly zeros, and its transposed copy cost half of a
    build at the section 4 size.  :meth:`element_matrices` maps them to the unknowns without
    the (N, 18, 18) blocks.
    """

    def __init__(self, derivs: torch.Tensor, rank: int):
        n = derivs.shape[1]
        self.w = derivs.new_zeros((n, 6, 3, rank))
        self.c = derivs.new_zeros((n, rank, rank))
        self.skews: dict[tuple[int, int], torch.Tensor] = {}  # (slot, slot) -> (N, 3): S(y) there
        self.scalars: dict[tuple[int, int], torch.Tensor] = {}  # (slot, slot) -> (N,): that times I

    @classmethod
    def from_parts(cls, w: torch.Tensor, c: torch.Tensor, scalars: dict, skews: dict) -> "StructuredBlocks":
        """Blocks from a filled W (N, 6, 3, r), C (N, r, r) and the two tables, each place with its mirror."""
        blocks = cls.__new__(cls)
        blocks.w, blocks.c, blocks.scalars, blocks.skews = w, c, scalars, skews
        return blocks

    @staticmethod
    def _add(table: dict, key: tuple[int, int], value: torch.Tensor) -> None:
        table[key] = table[key] + value if key in table else value

    def pair(self, i: int, j: int, x: torch.Tensor) -> None:
        """Add x (w_i w_j^T + w_j w_i^T), or x w_i w_i^T for i = j."""
        self.c[:, i, j] += x
        if i != j:
            self.c[:, j, i] += x

    def skew(self, i: int, j: int, y: torch.Tensor) -> None:
        """Add S(y) at (i, j) and its transpose S(-y) at (j, i); y (N, 3), x^T S(y) z = y . (x x z)."""
        self._add(self.skews, (i, j), y)
        self._add(self.skews, (j, i), -y)

    def identity(self, i: int, j: int, x: torch.Tensor) -> None:
        """Add x I at (i, j) (and at (j, i) for i != j)."""
        self._add(self.scalars, (i, j), x)
        if i != j:
            self._add(self.scalars, (j, i), x)

    def result(self, quantities: int = 6) -> torch.Tensor:
        """The (N, 3 k, 3 k) blocks of the first k = ``quantities`` slots, rows and columns ordered (slot, xyz).

        k = 6 gives all (N, 18, 18); a density of (r, r_1, r_2) alone needs k = 3 (its rows beyond are zero).
        """
        n, size = self.c.shape[0], 3 * quantities
        w = self.w[:, :quantities].reshape(n, size, -1)
        out = torch.bmm(w @ self.c, w.transpose(1, 2))  # (N, 3 k, 3 k)
        eps3 = _levi_civita(out)
        inside = lambda key: max(key) < quantities  # noqa: E731
        blocks = {key: torch.einsum("lmn,Nl->Nmn", eps3, y)  # S(y)_mn = eps_lmn y_l
                  for key, y in self.skews.items() if inside(key)}
        eye = torch.eye(3, dtype=out.dtype, device=out.device)
        for key, x in self.scalars.items():
            if inside(key):
                self._add(blocks, key, x[:, None, None] * eye)
        if blocks:  # every block in one scattered add: flat index 3k (3 i + a) + 3 j + b of entry (a, b) at (i, j)
            keys = torch.tensor(list(blocks), device=out.device)  # (K, 2)
            a = torch.arange(3, device=out.device)
            flat = (size * (3 * keys[:, 0, None, None] + a[:, None]) + 3 * keys[:, 1, None, None] + a).reshape(-1)
            out.view(n, size * size).index_add_(1, flat, torch.stack(list(blocks.values()), 1).reshape(n, -1))
        return out

    def element_matrices(self, phi: torch.Tensor, index: torch.Tensor, directions: torch.Tensor,
                         points_per_triangle: int) -> torch.Tensor:
        """(2E, 12 m, 12 m) the sum over each element's points of Psi^T H Psi, without the blocks H.

        The same as optim.hessian.reduced_blocks of :meth:`result`, summed per element, for points in
        element order (optim.hessian.element_points): ``phi`` (6, N, 12), ``index`` (N, 12);
        ``directions`` (C, m, 3) the unknowns' directions v.  With Psi[(d, c), (k, a)] = phi_{d,k} (v_{k,a})_c:

            Psi^T W C W^T Psi = G C G^T,           G[(k, a), col] = sum_d phi_{d,k} v_{k,a} . W_{d,col},
            Psi^T (x I at (i, j)) Psi    = x phi_{i,k} phi_{j,l} v_{k,a} . v_{l,b},
            Psi^T (S(y) at (i, j)) Psi   = phi_{i,k} phi_{j,l} y . (v_{k,a} x v_{l,b}).

        An element's points share their control points, so v . v and v x v are one (12 m, 12 m) table
        per element; the basis at the p-th point of every element of one orientation is the same, so
        the sums over points and places of x phi_i phi_j^T and y phi_i phi_j^T are one matrix product
        per orientation.  A place (i, j) and its mirror (j, i) are taken together (x at both, y and -y).

        On the CPU in float64 with one unknown per control point the compiled kernel computes the same
        sums (optim.native; equal to round-off), else :meth:`_element_matrices_torch`.
        """
        out = native.structured_element_matrices(phi, directions, index, self.w, self.c,
                                                 self.scalars, self.skews, points_per_triangle)
        if out is not None:
            return out
        return self._element_matrices_torch(phi, index, directions, points_per_triangle)

    def _element_matrices_torch(self, phi: torch.Tensor, index: torch.Tensor, directions: torch.Tensor,
                                points_per_triangle: int) -> torch.Tensor:
        """:meth:`element_matrices` in torch: any device, dtype and number of unknowns per control point."""
        p, m = points_per_triangle, directions.shape[1]
        n, r = self.c.shape[0], self.c.shape[1]
        e, km = n // (2 * p), 12 * m
        f = phi.reshape(6, 2, e, p, 12)[:, :, 0].repeat_interleave(m, dim=-1)  # (6, 2, P, 12 m): phi_{d,k} at (k, a)
        v = directions[index[::p]].reshape(2 * e, km, 3)  # v_{k,a} of each element's control points
        # G = Psi^T W point by point, then G C G^T summed over the element's points: (12 m, P r) times (P r, 12 m)
        basis = f.permute(1, 2, 3, 0).contiguous()[:, None, :, :, :, None]  # (2, 1, P, 12 m, 6, 1), contiguous first
        psi = v.reshape(2, e, 1, km, 1, 3) * basis  # (2, E, P, 12 m, 6, 3)
        g = torch.bmm(psi.reshape(n, km, 18), self.w.reshape(n, 18, r))  # (N, 12 m, r)
        gc = (g @ self.c).reshape(2 * e, p, km, r)
        out = torch.bmm(gc.permute(0, 2, 1, 3).reshape(2 * e, km, p * r),
                        g.reshape(2 * e, p, km, r).permute(0, 1, 3, 2).reshape(2 * e, p * r, km))
        for table, mirror in ((self.scalars, 1.0), (self.skews, -1.0)):
            keys = [key for key in table if key[0] <= key[1]]  # the mirror (j, i) holds x, or -y
            if not keys:
                continue
            tensor = v @ v.transpose(1, 2) if mirror > 0 else _outer_cross(v)  # v . v (2E, K, K), v x v (2E, 3, K, K)
            pairs = torch.stack([f[i, :, :, :, None] * f[j, :, :, None, :]
                                 + (mirror * f[j, :, :, :, None] * f[i, :, :, None, :] if i != j else 0.0)
                                 for i, j in keys], 2)  # phi_i phi_j^T + its mirror, (2, P, K, 12 m, 12 m)
            values = torch.stack([table[key] for key in keys], 1).reshape(2, e, p, len(keys), -1)  # x (.., 1), y (.., 3)
            coef = values.permute(0, 1, 4, 2, 3).reshape(2, -1, p * len(keys))  # (2, E c, P K)
            summed = (coef @ pairs.reshape(2, p * len(keys), km * km)).reshape(2 * e, -1, km, km)  # (2E, c, ..)
            out = out + (summed[:, 0] * tensor if mirror > 0 else (summed * tensor).sum(1))  # sum_c y_c (v x v)_c
        return out


def _outer_cross(v: torch.Tensor) -> torch.Tensor:
    """(B, 3, K, K) the cross products v_k x v_l of the rows of v (B, K, 3), component first.

    Component first, the sum over c of y_c (v_k x v_l)_c adds three contiguous (K, K) tables; over a
    last dimension of 3 the same sum cost 5 times more (geometry.vectors).
    """
    i1, i2 = (1, 2, 0), (2, 0, 1)  # (x x z)_c = x_(c+1) z_(c+2) - x_(c+2) z_(c+1)
    return torch.stack([v[:, :, None, i1[c]] * v[:, None, :, i2[c]] - v[:, :, None, i2[c]] * v[:, None, :, i1[c]]
                        for c in range(3)], 1)


def _metric(blocks: StructuredBlocks, derivs: torch.Tensor, cols: tuple[int, int, int, int], scale: torch.Tensor):
    """Fill the columns g_phi, g_E, g_F, g_G of W and add scale * Hess(phi); returns E, F, G, phi.

    Hess(phi) = G H_E + E H_G - 2 F H_F + g_E g_G^T + g_G g_E^T - 2 g_F g_F^T with
    H_E = 2 I at (r_1, r_1), H_G = 2 I at (r_2, r_2), H_F = I at (r_1, r_2) and (r_2, r_1).
    """
    a, b = derivs[A], derivs[B]
    e, f, g = dot(a, a), dot(a, b), dot(b, b)
    c_phi, c_e, c_f, c_g = cols
    w = blocks.w
    w[:, A, :, c_e], w[:, A, :, c_f], w[:, B, :, c_f], w[:, B, :, c_g] = 2 * a, b, a, 2 * b
    w[:, :, :, c_phi] = g[:, None, None] * w[:, :, :, c_e] + e[:, None, None] * w[:, :, :, c_g] \
        - 2 * f[:, None, None] * w[:, :, :, c_f]
    blocks.pair(c_e, c_g, scale)
    blocks.pair(c_f, c_f, -2 * scale)
    blocks.identity(A, A, 2 * scale * g)
    blocks.identity(B, B, 2 * scale * e)
    blocks.identity(A, B, -2 * scale * f)
    return e, f, g, e * g - f**2


def surface_blocks(derivs: torch.Tensor, weights: torch.Tensor, mu_bend: float = 0.0,
                   slope: torch.Tensor | None = None, curvature: torch.Tensor | None = None) -> torch.Tensor:
    """(N, 18, 18) Hessians in D of 2 mu_bend H^2 J w + g(J) w at each point, in one pass (:func:`surface_hessian`)."""
    return surface_hessian(derivs, weights, mu_bend, slope, curvature).result()


def surface_hessian(derivs: torch.Tensor, weights: torch.Tensor, mu_bend: float = 0.0,
                    slope: torch.Tensor | None = None, curvature: torch.Tensor | None = None) -> StructuredBlocks:
    """The Hessians in D of 2 mu_bend H^2 J w + g(J) w at each point, as W, C and structured blocks.

    ``.result()`` gives the (N, 18, 18) blocks, ``.element_matrices(...)`` the element matrices in the
    unknowns without them.

    Args:
        derivs: (6, N, 3) D with r_1 = e_x + ... (``membrane._with_affine``); weights: (N,)
            parameter weights w.
        mu_bend: the bending modulus (0: no bending part).
        slope, curvature: g'(J) and g''(J) (N,) of a density of the area element (None: none).

    Bending, with kappa = mu w / 2, alpha = 2 kappa phi^-5/2, beta = alpha N,
    gamma = -5 kappa N phi^-7/2, delta = -5/2 kappa N^2 phi^-7/2, eps = 35/4 kappa N^2 phi^-9/2:

        grad^2 f = alpha gN gN^T + gamma (gN gphi^T + gphi gN^T) + eps gphi gphi^T + delta Hphi + beta HN,
        HN = sum_v [c_v HT_v + T_v Hc_v + gc_v gT_v^T + gT_v gc_v^T],  (c_v, v) = (G, r_11), (-2F, r_12), (E, r_22),

    with gT_v = (r_2 x v, v x r_1, r_1 x r_2) in (r_1, r_2, v) and HT_v the Levi-Civita blocks of
    det(r_1, r_2, v) = eps_ijk a_i b_j v_k.  The area density adds, with gJ = gphi / (2J) and
    HJ = Hphi / (2J) - gphi gphi^T / (4 J^3),

        w g'' gJ gJ^T + w g' HJ = (w g'' / (4 J^2) - w g' / (4 J^3)) gphi gphi^T + (w g' / (2J)) Hphi,

    so both share the columns gphi, gE, gF, gG and the Hphi term.

    On the CPU in float64 the compiled kernel fills W, C and the blocks point by point (optim.native; equal
    to round-off), else :func:`_surface_hessian_torch`.
    """
    filled = native.surface_blocks(derivs, weights, mu_bend, slope, curvature)
    if filled is None:
        return _surface_hessian_torch(derivs, weights, mu_bend, slope, curvature)
    return StructuredBlocks.from_parts(*filled)


def _surface_hessian_torch(derivs: torch.Tensor, weights: torch.Tensor, mu_bend: float = 0.0,
                           slope: torch.Tensor | None = None, curvature: torch.Tensor | None = None
                           ) -> StructuredBlocks:
    """:func:`surface_hessian` in torch: any device and dtype."""
    a, b = derivs[A], derivs[B]
    bending = mu_bend != 0.0
    blocks = StructuredBlocks(derivs, 8 if bending else 4)  # columns: gphi, gE, gF, gG [, gN, gT_11, gT_12, gT_22]
    e, f, g = dot(a, a), dot(a, b), dot(b, b)
    phi = e * g - f**2
    hphi = torch.zeros_like(phi)  # the coefficient of Hphi
    gphi2 = torch.zeros_like(phi)  # the coefficient of gphi gphi^T
    if slope is not None:
        jac = phi.sqrt()
        hphi = hphi + weights * slope / (2 * jac)
        gphi2 = gphi2 + weights * (curvature / (4 * jac**2) - slope / (4 * jac**3))
    if bending:
        cross = torch.linalg.cross(a, b, dim=-1)
        t = [dot(cross, derivs[slot]) for slot in (P, Q, S)]
        big_n = g * t[0] - 2 * f * t[1] + e * t[2]
        kappa = 0.5 * mu_bend * weights
        p52 = phi ** -2.5
        alpha, beta = 2 * kappa * p52, 2 * kappa * big_n * p52
        gamma = -5 * kappa * big_n * phi ** -3.5
        hphi = hphi - 2.5 * kappa * big_n**2 * phi ** -3.5
        gphi2 = gphi2 + 8.75 * kappa * big_n**2 * phi ** -4.5
    _metric(blocks, derivs, (0, 1, 2, 3), hphi)
    blocks.pair(0, 0, gphi2)
    if bending:
        w = blocks.w
        coefs = ((g, 3, 1.0), (-2 * f, 2, -2.0), (e, 1, 1.0))  # (c_v, column of g c_v / factor, factor)
        w_sum = torch.zeros_like(a)
        for k, (slot, (coef, col, factor)) in enumerate(zip((P, Q, S), coefs)):
            v = derivs[slot]
            col_t = 5 + k
            w[:, A, :, col_t] = torch.linalg.cross(b, v, dim=-1)
            w[:, B, :, col_t] = torch.linalg.cross(v, a, dim=-1)
            w[:, slot, :, col_t] = cross
            w[:, :, :, 4] += coef[:, None, None] * w[:, :, :, col_t] + factor * t[k][:, None, None] * w[:, :, :, col]
            blocks.pair(col, col_t, factor * beta)  # beta (gc_v gT_v^T + gT_v gc_v^T), gc_v = factor g_col
            w_sum = w_sum + (beta * coef)[:, None] * v
            blocks.skew(A, slot, -(beta * coef)[:, None] * b)  # beta c_v HT_v: det(x, b, z) = -b . (x x z)
            blocks.skew(B, slot, (beta * coef)[:, None] * a)  # det(a, x, z) = a . (x x z)
        blocks.skew(A, B, w_sum)  # det(x, z, w) = w . (x x z)
        # beta sum_v T_v Hc_v: Hc = H_G (2 I at r_2 r_2), -2 H_F, H_E (2 I at r_1 r_1)
        blocks.identity(B, B, 2 * beta * t[0])
        blocks.identity(A, B, -2 * beta * t[1])
        blocks.identity(A, A, 2 * beta * t[2])
        blocks.pair(4, 4, alpha)
        blocks.pair(4, 0, gamma)
    return blocks


def bending_blocks(derivs: torch.Tensor, weights: torch.Tensor, mu_bend: float) -> torch.Tensor:
    """(N, 18, 18) Hessians in D of 2 mu H^2 J w at each point (:func:`surface_blocks`)."""
    return surface_blocks(derivs, weights, mu_bend)


def area_element_blocks(derivs: torch.Tensor, weights: torch.Tensor, slope: torch.Tensor,
                        curvature: torch.Tensor) -> torch.Tensor:
    """(N, 18, 18) Hessians in D of g(J) w, given g'(J) (``slope``) and g''(J) (``curvature``), each (N,)."""
    return surface_blocks(derivs, weights, 0.0, slope, curvature)


def metric_blocks(derivs: torch.Tensor, weights: torch.Tensor, first: torch.Tensor,
                  second: torch.Tensor, quantities: int = 6) -> torch.Tensor:
    """(N, 18, 18) Hessians in D of h(E, F, G) w, a density of the first fundamental form.

    ``quantities = 3`` gives the (N, 9, 9) blocks of (r, r_1, r_2) alone, all that is not zero.

    With e = (E, F, G), h_i = dh/de_i (``first``, (N, 3)) and h_ij (``second``, (N, 3, 3)):

        grad^2 (h w) = w [sum_ij h_ij ge_i ge_j^T + h_E H_E + h_F H_F + h_G H_G],

    H_E = 2 I at (r_1, r_1), H_F = I at (r_1, r_2) and (r_2, r_1), H_G = 2 I at (r_2, r_2).
    """
    a, b = derivs[A], derivs[B]
    blocks = StructuredBlocks(derivs, 3)  # columns: gE, gF, gG
    w = blocks.w
    w[:, A, :, 0], w[:, A, :, 1], w[:, B, :, 1], w[:, B, :, 2] = 2 * a, b, a, 2 * b
    blocks.c += weights[:, None, None] * second
    blocks.identity(A, A, 2 * weights * first[:, 0])
    blocks.identity(A, B, weights * first[:, 1])
    blocks.identity(B, B, 2 * weights * first[:, 2])
    return blocks.result(quantities)


def metric_derivatives(h, derivs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """First (N, 3) and second (N, 3, 3) derivatives of a density h(E, F, G) (N,) at D, by autograd on (E, F, G)."""
    a, b = derivs[A], derivs[B]
    e = torch.stack([dot(a, a), dot(a, b), dot(b, b)], dim=-1).detach().requires_grad_(True)
    with torch.enable_grad():
        (first,) = torch.autograd.grad(h(e[:, 0], e[:, 1], e[:, 2]).sum(), e, create_graph=True)
        second = torch.stack([torch.autograd.grad(first[:, k].sum(), e, retain_graph=k < 2)[0] for k in range(3)], 1)
    return first.detach(), second.detach()


def scalar_derivatives(g, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """g'(x) and g''(x) (each like x) of an elementwise function g, by autograd on the values."""
    x = x.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        (first,) = torch.autograd.grad(g(x).sum(), x, create_graph=True)
        if not first.requires_grad:  # g is linear
            return first.detach(), torch.zeros_like(x)
        (second,) = torch.autograd.grad(first.sum(), x)
    return first.detach(), second.detach()


def invariants(derivs: torch.Tensor) -> torch.Tensor:
    """(N, 6) the invariants q = (E, F, G, T_11, T_12, T_22) of D (6, N, 3) at each point.

    E, F, G the first fundamental form, T_v = (r_1 x r_2) . v = J b_v for v = r_11, r_12, r_22
    (b the second fundamental form, J = |r_1 x r_2|).  A density of the surface alone (not of r
    itself, nor of a direction in space) is a function of these six numbers.
    """
    a, b = derivs[A], derivs[B]
    cross = torch.linalg.cross(a, b, dim=-1)
    return torch.stack([dot(a, a), dot(a, b), dot(b, b)] + [dot(cross, derivs[slot]) for slot in (P, Q, S)], dim=-1)


def invariant_derivatives(h, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """First (N, 6) and second (N, 6, 6) derivatives of a density h(q) (N,) of the invariants q (N, 6).

    By autograd on the six numbers: one backward pass and six batched Hessian-vector products
    through h alone, not through the geometry.
    """
    q = q.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        (first,) = torch.autograd.grad(h(q).sum(), q, create_graph=True)
        if not first.requires_grad:  # h is linear in q
            return first.detach(), q.new_zeros(q.shape + (6,))
        probes = torch.eye(6, dtype=q.dtype, device=q.device)[:, None, :].expand(6, q.shape[0], 6)
        (second,) = torch.autograd.grad(first, q, probes, is_grads_batched=True)
    second = second.permute(1, 2, 0)  # (N, row, probe)
    return first.detach(), (0.5 * (second + second.transpose(1, 2))).detach()


def invariant_blocks(derivs: torch.Tensor, weights: torch.Tensor, first: torch.Tensor,
                     second: torch.Tensor) -> torch.Tensor:
    """(N, 18, 18) Hessians in D of h(q) w, a density of the invariants q = (E, F, G, T_11, T_12, T_22).

    With h_a = dh/dq_a (``first``, (N, 6)) and h_ab (``second``, (N, 6, 6)):

        grad^2 (h w) = w [sum_ab h_ab gq_a gq_b^T + sum_a h_a Hq_a],

    gE, gF, gG, H_E, H_F, H_G as in :func:`metric_blocks`; gT_v = (r_2 x v, v x r_1, r_1 x r_2)
    in (r_1, r_2, v), and HT_v the Levi-Civita blocks eps_ijk v_k at (r_1, r_2), eps_ijk r_2j at
    (r_1, v), eps_ijk r_1i at (r_2, v).
    """
    a, b = derivs[A], derivs[B]
    blocks = StructuredBlocks(derivs, 6)  # columns: gE, gF, gG, gT_11, gT_12, gT_22
    w = blocks.w
    w[:, A, :, 0], w[:, A, :, 1], w[:, B, :, 1], w[:, B, :, 2] = 2 * a, b, a, 2 * b
    cross = torch.linalg.cross(a, b, dim=-1)
    c = weights[:, None] * first  # (N, 6)
    w_sum = torch.zeros_like(a)
    for k, slot in enumerate((P, Q, S)):
        v = derivs[slot]
        w[:, A, :, 3 + k] = torch.linalg.cross(b, v, dim=-1)
        w[:, B, :, 3 + k] = torch.linalg.cross(v, a, dim=-1)
        w[:, slot, :, 3 + k] = cross
        w_sum = w_sum + c[:, 3 + k, None] * v
        blocks.skew(A, slot, -c[:, 3 + k, None] * b)
        blocks.skew(B, slot, c[:, 3 + k, None] * a)
    blocks.skew(A, B, w_sum)
    blocks.c += weights[:, None, None] * second
    blocks.identity(A, A, 2 * c[:, 0])
    blocks.identity(A, B, c[:, 1])
    blocks.identity(B, B, 2 * c[:, 2])
    return blocks.result()


__all__ = ["area_element_blocks", "bending_blocks", "invariant_blocks", "invariant_derivatives", "invariants",
           "metric_blocks", "metric_derivatives", "scalar_derivatives", "StructuredBlocks", "surface_blocks",
           "surface_hessian"]
