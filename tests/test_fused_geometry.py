"""geometry.fused: the compiled surface fields and their backward pass equal the torch formulas."""
from __future__ import annotations

import pytest
import torch

import torchmembrane as tm
from torchmembrane.geometry import fused
from torchmembrane.optim import native
from torchmembrane.optim.hessian import block_hessians
from torchmembrane.testing import perturbed_membrane

has_compiler = pytest.mark.skipif(native._compiler() is None, reason="no C compiler on this machine")
NAMES = ("normals", "metric", "area_element", "second_form", "mean_curvature", "gaussian_curvature", "k1", "k2")


def full_derivs(seed=3, second_order=True):
    """(k, N, 3) D with its affine part on a perturbed sheet, k = 6 or 3."""
    mem = perturbed_membrane(5, 5, amplitude=2.0, seed=seed)
    d = mem.derivatives(second_order).detach()
    return mem._with_affine(d, mem.basis.params[:, 0])


def random_derivs(k, n=7, seed=0):
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(k, n, 3, generator=gen, dtype=torch.float64)
    d[1, :, 0] += 2.0  # tangents well away from parallel
    d[2, :, 1] += 2.0
    return d.requires_grad_()


@has_compiler
@pytest.mark.parametrize("second_order", [True, False])
def test_the_kernel_gives_the_fields_the_torch_formulas_give(fresh, second_order):
    d = full_derivs(second_order=second_order)
    kernel = native.surface_fields(d)
    reference = fused.torch_fields(d[1], d[2], tuple(d[3:]))
    assert kernel is not None and len(kernel) == len(reference) == (8 if second_order else 3)
    for name, a, b in zip(NAMES, kernel, reference):
        assert a.shape == b.shape, name
        assert torch.allclose(a, b, rtol=1e-13, atol=1e-13 * float(b.abs().max())), name


@has_compiler
@pytest.mark.parametrize("second_order", [True, False])
@pytest.mark.parametrize("read", ["all", "curvatures", "first"])
def test_the_kernel_backward_equals_autograd_through_the_torch_formulas(fresh, second_order, read):
    d = full_derivs(second_order=second_order).requires_grad_()
    fields = fused.SurfaceFields.apply(d)
    reference = fused.torch_fields(d[1], d[2], tuple(d[3:]))
    gen = torch.Generator().manual_seed(11)
    picked = {"all": range(len(fields)), "curvatures": [i for i in (4, 5, 6, 7) if i < len(fields)],
              "first": [0, 2]}[read]
    cotangents = [torch.randn(fields[i].shape, generator=gen, dtype=torch.float64) for i in picked]
    if not cotangents:  # first order has no curvatures
        return
    (ours,) = torch.autograd.grad([fields[i] for i in picked], d, cotangents)  # the others' cotangents are None
    (theirs,) = torch.autograd.grad([reference[i] for i in picked], d, cotangents)
    assert float(theirs.abs().max()) > 0
    assert torch.allclose(ours, theirs, rtol=1e-12, atol=1e-12 * float(theirs.abs().max()))
    assert torch.equal(ours[0], torch.zeros_like(ours[0]))  # no field reads r itself


@has_compiler
@pytest.mark.parametrize("k", [3, 6])
def test_the_fused_fields_pass_gradcheck_and_gradgradcheck(fresh, k):
    d = random_derivs(k)
    assert torch.autograd.gradcheck(fused.SurfaceFields.apply, (d,))
    assert torch.autograd.gradgradcheck(fused.SurfaceFields.apply, (random_derivs(k, n=4, seed=1),))


@has_compiler
def test_umbilic_points_take_the_zero_subgradient_of_the_root_as_the_torch_code(fresh):
    # a flat sheet with rescaled tangents: H^2 - K = 0 everywhere, k1 = k2 = H = 0
    d = torch.zeros(6, 5, 3, dtype=torch.float64)
    d[1, :, 0], d[2, :, 1] = 1.5, 0.7
    d[3, :, 2] = 0.3  # bend along s1 only: k1 != k2 at these points
    d[3, :2, 2] = 0.0  # the first two points flat: umbilic
    d.requires_grad_()
    fields = fused.SurfaceFields.apply(d)
    reference = fused.torch_fields(d[1], d[2], tuple(d[3:]))
    (ours,) = torch.autograd.grad(fields[6].sum() + 2 * fields[7].sum(), d)
    (theirs,) = torch.autograd.grad(reference[6].sum() + 2 * reference[7].sum(), d)
    assert torch.allclose(ours, theirs, rtol=1e-13, atol=1e-14)
    assert torch.isfinite(ours).all()


@has_compiler
def test_the_membrane_uses_the_kernel_where_it_applies_and_torch_elsewhere(fresh, monkeypatch):
    mem = perturbed_membrane(5, 5, amplitude=2.0, seed=5)
    assert type(mem().mean_curvature.grad_fn).__name__ == "SurfaceFieldsBackward"
    assert type(mem.float()().mean_curvature.grad_fn).__name__ != "SurfaceFieldsBackward"  # float32: torch
    monkeypatch.setenv(native.ENV, "off")
    assert type(perturbed_membrane(5, 5, seed=5)().mean_curvature.grad_fn).__name__ != "SurfaceFieldsBackward"


def energy_and_gradient(mem, energy):
    mem.zero_grad(set_to_none=True)
    total, parts = energy(mem())
    total.backward()
    assert all(float(v.detach()) > 0 for v in parts.values())  # every term acts
    return float(total.detach()), mem.control_points.grad.clone()


@has_compiler
def test_energy_and_gradient_are_the_same_with_and_without_the_kernel(fresh, monkeypatch):
    mem = perturbed_membrane(6, 7, amplitude=3.0, seed=8)
    energy = tm.energies.EnergySum(bending=tm.energies.Bending(82.0),
                                   area=tm.energies.AreaGlobal(1e-2, 0.9 * float(mem().area.detach())),
                                   local=tm.energies.AreaLocal.from_geometry(  # some elements out of range
                                       perturbed_membrane(6, 7, amplitude=1.0, seed=2)(), 5.0, alpha=0.99, beta=1.01))
    on = energy_and_gradient(mem, energy)
    monkeypatch.setenv(native.ENV, "off")
    off = energy_and_gradient(mem, energy)
    assert on[0] == pytest.approx(off[0], rel=1e-13)
    assert float(off[1].abs().max()) > 0
    assert torch.allclose(on[1], off[1], rtol=1e-11, atol=1e-11 * float(off[1].abs().max()))


@has_compiler
def test_batched_hessian_products_through_the_kernel_take_the_torch_formulas(fresh, monkeypatch):
    mem = perturbed_membrane(5, 5, amplitude=2.0, seed=9)
    bending = tm.energies.Bending(82.0)
    d = mem.derivatives().detach()

    def local(derivs):
        return bending(mem.geometry_from_periodic(derivs))

    on = block_hessians(local, d)  # the second pass has batched cotangents, which the kernel cannot read
    monkeypatch.setenv(native.ENV, "off")
    off = block_hessians(local, d)
    assert float(off.abs().max()) > 0
    assert torch.allclose(on, off, rtol=1e-11, atol=1e-11 * float(off.abs().max()))
