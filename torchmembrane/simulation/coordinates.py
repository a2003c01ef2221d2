"""The unknowns of a quasistatic minimization: control points, or their normal displacements.

The membrane energy (bending, area, obstacles, boundary) depends on the shape only, so a
tangential move of the control points that keeps the shape costs almost nothing, and an
optimizer over free xyz control points drifts along it: elements slide away from a point
load and collapse (see docs/model.md).  :class:`NormalCoordinates` removes that freedom:
within one minimization the control points are

    X_j = X_j^base + w_j nu_j,          w: (n1 - 1, n2 + 2), nu: (n1 - 1, n2 + 2, 3),

with nu_j the unit surface normal at the parameter point of control point j,
s_j = (j1 h1, clamp((j2 - 1) h2, 0, L2)), frozen at the base shape.  The solver moves the
base to the current shape at every outer (fixed-point) iteration, so the directions
follow the shape as it deforms (with the base fixed for a whole solve, the relaxation
of the initial shape took 3-4 line-search evaluations an iteration and stalled).  One unknown per control point matches the one normal degree of
freedom per point of a surface; the gradient is the chain rule dE/dw_j = nu_j . dE/dX_j
and a Hessian approximation P_X maps to V^T P_X V with V the (3C, C) matrix of the normals.

:class:`ControlPointCoordinates` is the identity (the paper's free xyz control points).
"""
from __future__ import annotations

import math

import numpy as np
import scipy.sparse
import torch
from torch import nn

from ..geometry.vectors import dot
from ..membrane import Membrane


def control_point_params(membrane: Membrane) -> torch.Tensor:
    """(n1 - 1, n2 + 2, 2) parameter points s_j of the control points, s2 clamped to [0, L2]."""
    g = membrane.grid
    ref = membrane.control_points
    j1 = torch.arange(g.shape[0], dtype=ref.dtype, device=ref.device) * g.h1
    j2 = ((torch.arange(g.shape[1], dtype=ref.dtype, device=ref.device) - 1) * g.h2).clamp(0.0, g.L2)
    return torch.stack(torch.broadcast_tensors(j1[:, None], j2[None, :]), dim=-1)


def control_point_normals(membrane: Membrane) -> torch.Tensor:
    """(n1 - 1, n2 + 2, 3) unit outward surface normals at the control points' parameter points."""
    with torch.no_grad():
        s = control_point_params(membrane)
        normals = membrane.evaluate(s.reshape(-1, 2)).normals
    return normals.reshape(s.shape[:-1] + (3,))


class ControlPointCoordinates(nn.Module):
    """The control points themselves as the unknowns (the paper's formulation)."""

    def __init__(self, membrane: Membrane):
        super().__init__()
        self.membrane = membrane

    @property
    def parameter(self) -> nn.Parameter:
        return self.membrane.control_points

    def rebase(self) -> None:
        """Nothing to do: the unknowns are the control points."""

    def apply(self) -> None:
        """Nothing to do: the control points are the unknowns."""

    def pull_gradient(self) -> None:
        """Nothing to do: ``control_points.grad`` is the unknowns' gradient."""

    def closure(self, inner):
        """``inner`` evaluates and backpropagates into the control points; returned as is."""
        return inner()

    def reduction(self) -> scipy.sparse.spmatrix | None:
        return None

    def directions(self) -> torch.Tensor:
        """(C, 3, 3): control point j moves along e_x, e_y, e_z (C-order flattening)."""
        x = self.membrane.control_points
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        return eye.expand(x.shape[0] * x.shape[1], 3, 3)


class NormalCoordinates(nn.Module):
    """Normal displacements w of the control points from a base shape (see the module docstring).

    Args:
        membrane: the membrane whose control points it drives.
    """

    def __init__(self, membrane: Membrane):
        super().__init__()
        self.membrane = membrane
        x = membrane.control_points
        self.w = nn.Parameter(torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device))
        self.register_buffer("base", x.detach().clone())
        self.register_buffer("normals", torch.zeros_like(x))
        self.rebase()

    @property
    def parameter(self) -> nn.Parameter:
        return self.w

    @torch.no_grad()
    def rebase(self) -> None:
        """Make the current control points the base, recompute the normals, set w = 0."""
        self.base.copy_(self.membrane.control_points)
        self.normals.copy_(control_point_normals(self.membrane))
        self.w.zero_()

    @torch.no_grad()
    def apply(self) -> None:
        """Set the membrane's control points to X^base + w nu."""
        self.membrane.control_points.copy_(self.base + self.w[..., None] * self.normals)

    def pull_gradient(self) -> None:
        """w.grad = nu . dE/dX from ``control_points.grad`` (zero where it is None)."""
        grad = self.membrane.control_points.grad
        self.w.grad = dot(grad, self.normals) if grad is not None else torch.zeros_like(self.w)

    def closure(self, inner):
        """Apply the unknowns, run ``inner`` (which fills ``control_points.grad``) and pull it to them (:meth:`pull_gradient`)."""
        self.apply()
        out = inner()
        self.pull_gradient()
        return out

    def directions(self) -> torch.Tensor:
        """(C, 1, 3): control point j moves along nu_j (C-order flattening)."""
        return self.normals.detach().reshape(-1, 1, 3)

    def reduction(self) -> scipy.sparse.csc_matrix:
        """V (3C, C): column j holds nu_j in the rows of control point j (C-order flattening)."""
        nu = self.normals.detach().reshape(-1, 3).cpu().double().numpy()
        c = nu.shape[0]
        rows = (np.arange(c)[:, None] * 3 + np.arange(3)).reshape(-1)
        cols = np.repeat(np.arange(c), 3)
        return scipy.sparse.csc_matrix((nu.reshape(-1), (rows, cols)), shape=(3 * c, c))


ROTATION_CENTRES = ("centroid", "front")  # where the rotation unknown's axis passes (TranslatingNormalCoordinates)


class TranslatingNormalCoordinates(NormalCoordinates):
    """Normal displacements plus rigid modes of the whole membrane: a translation along a unit t and,
    optionally, a (linearized) rotation about an axis a through a centre c:

        X_j = X_j^base + w_j nu_j + tau t + phi a x (X_j^base - c) / R,      unknowns u = (w, tau[, phi])

    R = (mean_j |a x (X_j^base - c)|^2)^(1/2) is the RMS arm, so phi is the arc length (nm) the
    control points move at that arm, and dE/dphi a force (pN) like every other component of the
    gradient, which the solver holds to one tolerance in pN.  With the angle itself as the unknown
    its gradient was a torque in pN nm, R ~ 300 nm times the force: the lamellipodium's solves
    missed their tolerance on it alone (15 of 37 steps, |g| 1-5 pN nm, while the contacts had
    stopped moving).  c is the centroid of the base control points (``"centroid"``) or that of
    the row of control points nearest s2 = L2/2 (``"front"``: the leading edge of a hairpin,
    around which the piece turns without moving its band against the barbed ends).

    With normal displacements alone the rear boundary can move only along its normal, so a
    lamellipodium pushed at its front cannot advance: its flat sheets would have to stretch
    (docs/model.md, "protrusion").  The paper's rear condition r . d = c leaves c free; tau is
    that freedom, and theta lets the rear plane turn with d(t) (eq. 9).  The gradient of a mode
    field M (C, 3) is dE/du_M = sum_j M_j . dE/dX_j.  The Newton step solves the bordered system
    [[A, B], [B^T, K]] by the Schur complement, with A the exact Hessian in w
    (QuasistaticProblem.exact_hessian) and the border (B, K) = (V^T H_X M, M^T H_X M) from the
    same Hessian's blocks and shares (``exact_hessian(modes=...)``, :meth:`newton_inverse`; one
    Hessian-vector product of the whole energy per mode gives the same, :meth:`translation_column`,
    at a sixth of the cost of a lamellipodium outer iteration).  The modes are linear in u, so this
    Hessian in u is exact.

    Args:
        membrane: the membrane whose control points it drives.
        direction: t (3,), normalized here; the protrusion direction (the rear boundary's d).
        rotation_axis: a (3,), normalized here, or None for no rotation.
        rotation_centre: "centroid" or "front" (above).
    """

    def __init__(self, membrane: Membrane, direction, rotation_axis=None, rotation_centre: str = "centroid"):
        nn.Module.__init__(self)
        if rotation_centre not in ROTATION_CENTRES:
            raise ValueError(f"rotation_centre must be one of {ROTATION_CENTRES}, got {rotation_centre!r}")
        self.rotation_centre = rotation_centre
        self.membrane = membrane
        x = membrane.control_points
        vectors = [_unit_vector("direction", direction, x)]
        if rotation_axis is not None:
            vectors.append(_unit_vector("rotation_axis", rotation_axis, x))
        self.register_buffer("direction", vectors[0])
        self.register_buffer("axis", vectors[1] if len(vectors) > 1 else torch.zeros_like(vectors[0]))
        self.rotates = rotation_axis is not None
        self.shape = tuple(x.shape[:-1])
        self.modes = 2 if self.rotates else 1
        self.u = nn.Parameter(torch.zeros(math.prod(self.shape) + self.modes, dtype=x.dtype, device=x.device))
        self.register_buffer("base", x.detach().clone())
        self.register_buffer("normals", torch.zeros_like(x))
        self.rebase()

    @property
    def parameter(self) -> nn.Parameter:
        return self.u

    @property
    def w(self) -> torch.Tensor:
        """(n1 - 1, n2 + 2) the normal displacements, a view of the unknowns."""
        return self.u[:-self.modes].view(self.shape)

    @property
    def tau(self) -> torch.Tensor:
        """() the translation along t, nm."""
        return self.u[-self.modes]

    def centre(self) -> torch.Tensor:
        """(3,) the point c the rotation's axis passes through (the class docstring)."""
        if self.rotation_centre == "front":
            grid = self.membrane.grid
            row = min(int(round(grid.L2 / 2 / grid.h2)) + 1, self.base.shape[1] - 1)  # s2 = (j2 - 1) h2
            return self.base[:, row].mean(0)
        return self.base.reshape(-1, 3).mean(0)

    def fields(self) -> torch.Tensor:
        """(modes, n1 - 1, n2 + 2, 3) the rigid mode fields M: t, then a x (X^base - c) / R."""
        out = [self.direction.expand_as(self.base)]
        if self.rotates:
            arm = torch.linalg.cross(self.axis.expand_as(self.base), self.base - self.centre(), dim=-1)
            out.append(arm / arm.square().sum(-1).mean().sqrt())
        return torch.stack(out)

    @property
    def rigid_fields(self) -> torch.Tensor:
        """(modes, n1 - 1, n2 + 2, 3) the mode fields M at the base, as the unknowns move X (fields() there)."""
        return self._fields

    @torch.no_grad()
    def rebase(self) -> None:
        self.base.copy_(self.membrane.control_points)
        self.normals.copy_(control_point_normals(self.membrane))
        self._fields = self.fields()
        self.u.zero_()

    @torch.no_grad()
    def apply(self) -> None:
        rigid = torch.einsum("k,kabc->abc", self.u[-self.modes:], self._fields)
        self.membrane.control_points.copy_(self.base + self.w[..., None] * self.normals + rigid)

    def pull_gradient(self) -> None:
        """u.grad = (nu . dE/dX, M_k . dE/dX for every mode k) from ``control_points.grad``."""
        grad = self.membrane.control_points.grad
        if grad is None:
            self.u.grad = torch.zeros_like(self.u)
        else:
            modes = (self._fields * grad).sum((1, 2, 3))
            self.u.grad = torch.cat([dot(grad, self.normals).reshape(-1), modes])

    def translation_column(self, problem) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K): V^T H_X M (C, modes) and M^T H_X M (modes, modes), one Hessian-vector product per mode.

        The whole energy's, by autograd; :meth:`newton_inverse` takes them from the exact Hessian's
        blocks instead (QuasistaticProblem.exact_hessian(modes=...)), which this checks in the tests.
        """
        x = self.membrane.control_points
        self.apply()
        total, _ = problem()
        (grad,) = torch.autograd.grad(total, x, create_graph=True)
        columns, block = [], []
        for k, field in enumerate(self._fields):
            (hv,) = torch.autograd.grad((grad * field).sum(), x, retain_graph=k + 1 < self.modes)  # H_X M_k
            columns.append(dot(hv, self.normals).reshape(-1))
            block.append((self._fields * hv).sum((1, 2, 3)))
        border = torch.stack(columns, 1).detach()
        k_block = torch.stack(block, 1).detach()
        return border, 0.5 * (k_block + k_block.T)

    def newton_inverse(self, problem, shift: float):
        """``apply(g) = H^-1 g`` for the bordered Hessian in u (see the class docstring).

        A is shifted as the solver shifts it (``shift`` of its mean diagonal, more until definite);
        the Schur complement S = K - B^T A^-1 B gets ``shift`` times (|diag K| + the mean diagonal of A)
        added, then more until it is positive definite, so that a rigid mode nothing resists (no
        contact) stays a bounded step.
        """
        approx = problem.exact_hessian(self.directions(), self.reduction(), modes=self._fields)
        solve_w = approx.factorize(self.w, shift=shift)
        border, k_block = approx.modes  # from the Hessian's own blocks (the same as translation_column)
        k_block = 0.5 * (k_block + k_block.T)
        a_inv_b = torch.stack([solve_w(border[:, k]) for k in range(self.modes)], 1)  # A^-1 B, (C, modes)
        scale = float(solve_w.matrix.diagonal().mean())
        schur = k_block - border.T @ a_inv_b
        schur = 0.5 * (schur + schur.T)
        lift = shift * (k_block.diagonal().abs() + scale)
        while True:
            candidate = schur + torch.diag(lift)
            if bool((torch.linalg.eigvalsh(candidate) > 0).all()):
                break
            lift = lift * 10
        schur_inv = torch.linalg.inv(candidate)

        def apply(g: torch.Tensor) -> torch.Tensor:
            g = g.reshape(-1)
            ag = solve_w(g[:-self.modes])
            y = schur_inv @ (g[-self.modes:] - border.T @ ag)
            return torch.cat([ag - a_inv_b @ y, y])

        return apply


def _unit_vector(name: str, value, like: torch.Tensor) -> torch.Tensor:
    """``value`` as a unit (3,) tensor on ``like``'s device and dtype (ValueError naming ``name`` if it cannot be)."""
    t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if t.shape != (3,) or not bool(torch.isfinite(t).all()) or float(torch.linalg.vector_norm(t)) == 0:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {value!r}")
    return t / torch.linalg.vector_norm(t)
