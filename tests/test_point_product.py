"""geometry.fused.PointProduct: the basis at sample points by the kernel equals the torch product, both ways."""
from __future__ import annotations

import pytest
import torch

from torchmembrane.energies import RearBoundary
from torchmembrane.energies.base import EnergyInputs
from torchmembrane.geometry import fused
from torchmembrane.optim import native
from torchmembrane.testing import autograd_nodes, perturbed_membrane

has_compiler = pytest.mark.skipif(native._compiler() is None, reason="no C compiler on this machine")


def sample(n1=4, m=40, seed=0, dtype=torch.float64):
    """A perturbed membrane, its periodic part Y (C, 3) as a leaf, and its basis at m random points.

    On the n1 = 4 grid (three columns around the period) a point's twelve box splines name some control
    points twice, so the backward pass has to add repeated rows."""
    mem = perturbed_membrane(n1, 5, amplitude=2.0, seed=seed).to(dtype)
    gen = torch.Generator().manual_seed(seed + 1)
    s = torch.rand(m, 2, generator=gen, dtype=torch.float64) * torch.tensor([mem.grid.x_max, mem.grid.L2])
    points = mem.point_basis(s)
    y = mem.periodic_part().detach().clone().requires_grad_()
    return mem, y, points


def repeats(index: torch.Tensor) -> int:
    """How many of the (M, 12) rows name a control point more than once."""
    return sum(len(set(row)) < len(row) for row in index.tolist())


@has_compiler
@pytest.mark.parametrize("k", [6, 3])
def test_the_kernel_gives_the_torch_product_to_the_bit(fresh, k):
    _, y, points = sample()
    phi = points.phi[:k]
    ours = native.point_product(phi, points.index, y)
    theirs = fused._torch_point_product(phi, points.index, y)
    assert ours.shape == theirs.shape == (k, 40, 3)
    assert float(theirs.detach().abs().max()) > 0
    assert torch.equal(ours, theirs)


@has_compiler
@pytest.mark.parametrize("k", [6, 3])
def test_the_kernel_backward_equals_autograd_through_the_torch_product(fresh, k):
    _, y, points = sample()
    assert repeats(points.index) > 0  # the scatter meets repeated control points
    phi = points.phi[:k]
    gen = torch.Generator().manual_seed(5)
    cotangent = torch.randn(k, 40, 3, generator=gen, dtype=torch.float64)
    (ours,) = torch.autograd.grad(fused.PointProduct.apply(y, phi, points.index), y, cotangent)
    (theirs,) = torch.autograd.grad(fused._torch_point_product(phi, points.index, y), y, cotangent)
    assert float(theirs.abs().max()) > 0
    assert torch.allclose(ours, theirs, rtol=1e-13, atol=1e-13 * float(theirs.abs().max()))


@has_compiler
def test_the_point_product_passes_gradcheck_and_gradgradcheck(fresh):
    _, y, points = sample(m=6)
    fn = lambda leaf: fused.PointProduct.apply(leaf, points.phi, points.index)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (y,))
    assert torch.autograd.gradgradcheck(fn, (y,))  # the backward's torch path under create_graph


@has_compiler
def test_batched_cotangents_take_the_torch_product(fresh):
    _, y, points = sample()
    d = fused.PointProduct.apply(y, points.phi, points.index)
    gen = torch.Generator().manual_seed(2)
    probes = torch.randn((4,) + d.shape, generator=gen, dtype=torch.float64)
    (batched,) = torch.autograd.grad(d, y, probes, is_grads_batched=True, retain_graph=True)
    for probe, row in zip(probes, batched):
        (single,) = torch.autograd.grad(d, y, probe, retain_graph=True)
        assert torch.allclose(row, single, rtol=1e-13, atol=1e-13 * float(single.abs().max()))


def _in_graph(tensor: torch.Tensor, name: str) -> bool:
    return any(type(node).__name__ == name for node in autograd_nodes(tensor))


@has_compiler
def test_the_membrane_samples_by_the_kernel_where_it_applies_and_by_torch_elsewhere(fresh, monkeypatch):
    mem, _, points = sample()
    assert _in_graph(mem.evaluate_points(points).points, "PointProductBackward")
    mem32, _, points32 = sample(dtype=torch.float32)
    assert not _in_graph(mem32.evaluate_points(points32).points, "PointProductBackward")
    monkeypatch.setenv(native.ENV, "off")
    assert not _in_graph(mem.evaluate_points(points).points, "PointProductBackward")


@has_compiler
def test_a_basis_that_carries_a_gradient_takes_the_torch_product(fresh):
    """The implicit gradient moves the contacts in s (implicit.contacts.shifted_basis): phi then carries a
    gradient the kernel would drop."""
    mem, y, points = sample()
    phi = points.phi.clone().requires_grad_()
    d = fused.point_product(phi, points.index, y)
    assert not _in_graph(d, "PointProductBackward")
    gen = torch.Generator().manual_seed(4)
    cotangent = torch.randn(d.shape, generator=gen, dtype=torch.float64)
    ours = torch.autograd.grad(d, (y, phi), cotangent)
    theirs = torch.autograd.grad(fused._torch_point_product(phi, points.index, y), (y, phi), cotangent)
    assert float(theirs[1].abs().max()) > 0
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)


@has_compiler
def test_the_rear_penalty_and_its_gradient_are_the_same_with_and_without_the_kernel(fresh, monkeypatch):
    mem, _, _ = sample(n1=9)
    term = RearBoundary(mu_rear=1e-2)
    results = []
    for mode in ("on", "off"):
        monkeypatch.setenv(native.ENV, mode)
        mem.zero_grad(set_to_none=True)
        energy = term(EnergyInputs(geometry=mem(), boundary=mem.boundary(4)))
        energy.backward()
        results.append((energy.detach(), mem.control_points.grad.clone()))
    (e_on, g_on), (e_off, g_off) = results
    assert float(e_off) > 0 and float(g_off.abs().max()) > 0
    assert torch.equal(e_on, e_off)  # the forward is the torch product's to the bit
    assert torch.allclose(g_on, g_off, rtol=1e-13, atol=1e-13 * float(g_off.abs().max()))
