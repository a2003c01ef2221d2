"""The pointwise surface fields, and the basis at sample points, in one compiled pass each way (optim.native).

geometry.surface.geometry_from_derivatives builds n, the metric, J, the second form, H, K, k1 and k2
from D = (r, r_1, r_2[, r_11, r_12, r_22]) in some thirty batched torch operations, and the backward
pass runs as many again; at the section 4 size (5376 points) each costs a few microseconds whatever its
arithmetic.  :class:`SurfaceFields` computes the same fields, and their vector-Jacobian product, in one
loop over the points each (the formulas are in kernels.c beside optim/native.py).

Where the kernel does not apply (not the CPU, not float64, ``TORCHMEMBRANE_NATIVE=off``, no compiler)
:func:`surface_fields` returns None and the torch code runs.  A second derivative through the fields
(``create_graph``: the autograd blocks of optim.hessian, the implicit gradient) takes the backward pass
through the torch formulas again, recomputed from the saved D, so it is differentiable like the torch code.

:class:`PointProduct` does the same for the basis at a few sample points (geometry.basis.Basis.evaluate: the
rear boundary's 128 points, the contacts): D = Phi Y forward and Phi^T dL/dD, scattered onto the control
points, backward, where torch's gather, batched product and scatter-add cost some hundred microseconds
for a few thousand multiplications.  The forward pass is the batched product's to the bit.
"""
from __future__ import annotations

import torch

from ..optim import native
from .vectors import dot


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """sqrt(max(x, 0)) with a zero (not infinite) gradient where x <= 0.

    Used for sqrt(H^2 - K), which vanishes at umbilic points (a flat sheet is umbilic
    everywhere); there the principal curvatures are not differentiable and we take the
    zero subgradient.
    """
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def torch_fields(r1: torch.Tensor, r2: torch.Tensor, second=()) -> tuple[torch.Tensor, ...]:
    """The fields in torch: (normals (N, 3), metric (N, 2, 2), J (N,)) and, given second = (r_11, r_12, r_22),
    also (second form (N, 2, 2), H, K, k1, k2 (N,)).  Conventions: geometry.surface."""
    cross = torch.linalg.cross(r1, r2, dim=-1)  # (N, 3)
    jac = torch.linalg.vector_norm(cross, dim=-1)  # (N,) sqrt(a)
    n = cross / jac[:, None]
    a11, a12, a22 = dot(r1, r1), dot(r1, r2), dot(r2, r2)
    metric = torch.stack([torch.stack([a11, a12], -1), torch.stack([a12, a22], -1)], -2)
    if not second:
        return n, metric, jac
    r11, r12, r22 = second
    b11, b12, b22 = dot(r11, n), dot(r12, n), dot(r22, n)
    det_a = jac**2
    mean = -(a22 * b11 - 2 * a12 * b12 + a11 * b22) / (2 * det_a)
    gauss = (b11 * b22 - b12**2) / det_a
    root = _safe_sqrt(mean**2 - gauss)
    second_form = torch.stack([torch.stack([b11, b12], -1), torch.stack([b12, b22], -1)], -2)
    return n, metric, jac, second_form, mean, gauss, mean - root, mean + root


class SurfaceFields(torch.autograd.Function):
    """D (k, N, 3) -> the fields of :func:`torch_fields`, forward and backward by the kernel."""

    @staticmethod
    def forward(ctx, derivs: torch.Tensor):
        ctx.save_for_backward(derivs)
        ctx.set_materialize_grads(False)  # the fields a loss does not read get None, read as zero
        return native.surface_fields(derivs)

    @staticmethod
    def backward(ctx, *grads):
        (derivs,) = ctx.saved_tensors
        if torch.is_grad_enabled() or not all(_plain(g) for g in grads if g is not None):
            return _torch_vjp(derivs, grads)
        return native.surface_fields_vjp(derivs, grads)


def _plain(tensor: torch.Tensor) -> bool:
    """Whether the kernel can read a tensor's data: not so for the batched cotangents of
    ``autograd.grad(..., is_grads_batched=True)`` (functorch's BatchedTensor has no storage)."""
    try:
        tensor.untyped_storage()
    except (NotImplementedError, RuntimeError):
        return False
    return True


def _torch_vjp(derivs: torch.Tensor, grads) -> torch.Tensor | None:
    """The backward pass through the torch formulas: differentiable again under ``create_graph``, and
    batched where the cotangents are (optim.hessian.block_hessians)."""
    keep = [i for i, g in enumerate(grads) if g is not None]
    if not keep:
        return None
    create_graph = torch.is_grad_enabled()
    with torch.enable_grad():
        d = derivs if create_graph else derivs.detach().requires_grad_(True)
        fields = torch_fields(d[1], d[2], tuple(d[3:]))
        (grad,) = torch.autograd.grad([fields[i] for i in keep], d, [grads[i] for i in keep],
                                      create_graph=create_graph)
    return grad


def surface_fields(derivs) -> tuple[torch.Tensor, ...] | None:
    """The fields of D (a (k, N, 3) tensor, k = 3 or 6) by the kernel, or None where it does not apply."""
    if not isinstance(derivs, torch.Tensor) or derivs.dim() != 3 or derivs.shape[0] not in (3, 6):
        return None
    if not native.applies(derivs) or native.library() is None:
        return None
    return SurfaceFields.apply(derivs)


def _torch_point_product(phi: torch.Tensor, index: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(k, M, 3) D[q, i] = sum_j phi[q, i, j] Y[index[i, j]] in torch (the reference and the fallback)."""
    return torch.einsum("dmk,mkc->dmc", phi, y[index])


class PointProduct(torch.autograd.Function):
    """Y (C, 3) -> D (k, M, 3) = Phi Y at M sample points (phi (k, M, 12), index (M, 12)), both ways by the kernel.

    Differentiates in Y only: phi and index are constants (see :func:`point_product`)."""

    @staticmethod
    def forward(ctx, y: torch.Tensor, phi: torch.Tensor, index: torch.Tensor):
        ctx.save_for_backward(y, phi, index)
        return native.point_product(phi, index, y)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        y, phi, index = ctx.saved_tensors
        create_graph = torch.is_grad_enabled()  # a second derivative: differentiable in the cotangent
        if create_graph or not _plain(grad):  # or batched cotangents, which the kernel cannot read
            with torch.enable_grad():
                leaf = y.detach().requires_grad_(True)  # D is linear in Y: its gradient is grad's alone
                (out,) = torch.autograd.grad(_torch_point_product(phi, index, leaf), leaf, grad,
                                             create_graph=create_graph)
            return out, None, None
        return native.point_product_vjp(phi, index, grad, y.shape[0]), None, None


def point_product(phi: torch.Tensor, index: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(k, M, 3) D = Phi Y at sample points: by the kernel where it applies, else in torch.

    The kernel differentiates in Y alone, so a basis that carries a gradient (the implicit gradient's
    contacts move in s: implicit.contacts.shifted_basis) takes the torch product."""
    if not phi.requires_grad and native.applies(phi, y) and index.dtype == torch.int64 \
            and index.device.type == "cpu" and native.library() is not None:
        return PointProduct.apply(y, phi, index)
    return _torch_point_product(phi, index, y)
