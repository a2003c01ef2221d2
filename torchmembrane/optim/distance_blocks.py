"""Closed-form Hessian blocks of a density of the normal-plane distance (the contact terms, for optim.hessian).

At a frozen contact point with obstacle image F, d = (r - F) . n, n = sigma c / |c|, c = a x b
(a = r_1, b = r_2, sigma = +-1 the orientation of the outward normal).  With e = r - F,
u = c / |c| and k = e . u = sigma d, the function e . u of (r, c) has

    grad_r = u,   grad_c = q = (e - k u) / |c|,
    d^2/dr dc = (I - u u^T) / |c|,   d^2/dc^2 = H_c = (3 k u u^T - e u^T - u e^T - k I) / |c|^2,

and c is bilinear in (a, b): dc/da = -[b]_x, dc/db = [a]_x, d^2 c_k / da_i db_j = eps_kij.  So

    grad d = sigma (u, b x q, q x a),
    d^2 d / dr da = -sigma (I - u u^T) [b]_x / |c|,   d^2 d / dr db = sigma (I - u u^T) [a]_x / |c|,
    d^2 d / da^2 = -sigma [b]_x H_c [b]_x,   d^2 d / db^2 = -sigma [a]_x H_c [a]_x,
    d^2 d / da db = sigma ([b]_x H_c [a]_x - [q]_x),

with [v]_x the matrix of v x .  A density phi(d) has the Hessian phi'' grad d grad d^T + phi' grad^2 d.
The blocks are in D = (r, r_1, r_2, r_11, r_12, r_22), rows and columns ordered (slot, xyz); the
second derivatives' rows are zero.  Checked against autograd in tests/test_newton.py and
tests/test_lamellipodium.py.
"""
from __future__ import annotations

import torch

from ..geometry.vectors import dot


def _skew(v: torch.Tensor) -> torch.Tensor:
    """[v]_x (M, 3, 3) of v (M, 3): [v]_x z = v x z."""
    zero = torch.zeros_like(v[:, 0])
    x, y, z = v.unbind(-1)
    return torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                        torch.stack([-y, x, zero], -1)], -2)


def distance_blocks(points: torch.Tensor, r1: torch.Tensor, r2: torch.Tensor, normals: torch.Tensor,
                    images: torch.Tensor, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """(M, 18, 18) Hessians in D of phi_i(d_i) at M contact points, d = (r - F) . n (see the module docstring).

    Args:
        points, r1, r2, normals: (M, 3) r, r_1, r_2 and the unit normal n (parallel to r_1 x r_2, either sense).
        images: (M, 3) the obstacle images F.
        first, second: (M,) phi_i'(d_i) and phi_i''(d_i).
    """
    m = points.shape[0]
    c = torch.linalg.cross(r1, r2, dim=-1)
    size = torch.linalg.vector_norm(c, dim=-1)  # |c| (M,)
    u = c / size[:, None]
    sigma = torch.sign(dot(normals, u))  # n = sigma u
    e = points - images
    k = dot(e, u)
    q = (e - k[:, None] * u) / size[:, None]  # grad_c (e . u)
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    uu = u[:, :, None] * u[:, None, :]
    eu = e[:, :, None] * u[:, None, :]
    h_c = (3 * k[:, None, None] * uu - eu - eu.transpose(1, 2) - k[:, None, None] * eye) / size[:, None, None] ** 2
    sa, sb = _skew(r1), _skew(r2)
    tangential = (eye - uu) / size[:, None, None]
    grad = torch.cat([u, torch.linalg.cross(r2, q, dim=-1), torch.linalg.cross(q, r1, dim=-1)], -1)  # (M, 9)
    hess = points.new_zeros(m, 3, 3, 3, 3)  # (M, slot, xyz, slot, xyz) over r, r_1, r_2
    hess[:, 0, :, 1] = -tangential @ sb
    hess[:, 0, :, 2] = tangential @ sa
    hess[:, 1, :, 1] = -sb @ h_c @ sb
    hess[:, 2, :, 2] = -sa @ h_c @ sa
    hess[:, 1, :, 2] = sb @ h_c @ sa - _skew(q)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        hess[:, j, :, i] = hess[:, i, :, j].transpose(1, 2)
    hess = hess.reshape(m, 9, 9)
    grad, hess = sigma[:, None] * grad, sigma[:, None, None] * hess
    out = points.new_zeros(m, 18, 18)
    out[:, :9, :9] = second[:, None, None] * grad[:, :, None] * grad[:, None, :] + first[:, None, None] * hess
    return out


__all__ = ["distance_blocks"]
