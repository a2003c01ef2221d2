"""The Membrane module: geometry on exact surfaces, periodicity, backends, lines, fitting, bad input."""
import math

import numpy as np
import pytest
import torch

import torchmembrane as tm
from torchmembrane.surfaces import CylinderPatch, FlatSheet, Hairpin, SinusoidalSheet
from torchmembrane.testing import perturbed_membrane


def test_flat_sheet_is_exact():
    mem = tm.Membrane(9, 7, 1000.0, 600.0, q=3)
    geo = mem()
    s = geo.params
    torch.testing.assert_close(geo.points, torch.stack([s[:, 0], s[:, 1], torch.zeros_like(s[:, 0])], -1), atol=1e-10, rtol=0)
    torch.testing.assert_close(geo.normals, torch.tensor([[0.0, 0.0, 1.0]]).double().expand_as(geo.normals))
    assert geo.mean_curvature.abs().max() < 1e-15
    assert geo.gaussian_curvature.abs().max() < 1e-15
    assert math.isclose(mem.area().item(), 1000.0 * 600.0, rel_tol=1e-14)
    assert geo.points.dtype == torch.float64 and len(geo) == mem.num_points == 2 * 8 * 6 * 9


def test_cylinder_curvatures_and_sign_convention():
    cyl = CylinderPatch()
    mem = tm.Membrane.fit(cyl.fn, 9, 49, cyl.L1, cyl.L2, rule="gauss", order=4, q=1)
    geo = mem()
    R = cyl.radius
    # pointwise curvature of the L2 fit is second-order accurate: (h2/R)^2 = 1.6e-3 here
    torch.testing.assert_close(geo.mean_curvature, torch.full_like(geo.mean_curvature, -1 / (2 * R)), atol=1e-3 / R, rtol=0)
    torch.testing.assert_close(geo.k1, torch.full_like(geo.k1, -1 / R), atol=1e-3 / R, rtol=0)
    assert geo.k2.abs().max() < 1e-6 / R
    assert (geo.k1 <= geo.k2).all()
    # outward normal (cell outside the cylinder) points towards the axis
    radial = geo.points[:, 1:] / geo.points[:, 1:].norm(dim=-1, keepdim=True)
    assert ((geo.normals[:, 1:] * radial).sum(-1) < -0.999).all()


def test_hairpin_tip_is_convex_and_normal_points_forward():
    hp = Hairpin()
    mem = tm.Membrane.fit(hp.fn, 9, 65, hp.L1, hp.L2, rule="gauss", order=4, q=1)
    geo = mem.evaluate(torch.tensor([[100.0, hp.L2 / 2]], dtype=torch.float64))
    torch.testing.assert_close(geo.normals[0], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-5, rtol=0)
    assert math.isclose(geo.k2.item(), 2 * math.pi / hp.turn, rel_tol=1e-2)  # sign and size; accuracy: test_accuracy
    assert abs(geo.k1.item()) < 1e-5
    assert geo.mean_curvature.item() > 0


def test_sinusoid_curvature_pointwise():
    sheet = SinusoidalSheet()
    mem = tm.Membrane.fit(sheet.fn, 33, 9, sheet.L1, sheet.L2, q=2)
    geo = mem()
    k = 2 * math.pi / sheet.L1
    x = geo.params[:, 0]
    f1 = sheet.amplitude * k * torch.cos(k * x)
    f2 = -sheet.amplitude * k * k * torch.sin(k * x)
    exact = -f2 / (2 * (1 + f1**2) ** 1.5)  # minus: the normal points to +z, the sign convention is convex-positive
    err = (geo.mean_curvature - exact).abs().max() / exact.abs().max()
    assert err < 2e-3


def test_periodicity_of_the_surface():
    mem = perturbed_membrane(6, 5, amplitude=4.0, seed=3)
    rng = np.random.default_rng(0)
    s = rng.uniform(0, 1, size=(50, 2)) * [100.0, 100.0]
    g0 = mem.evaluate(torch.tensor(s))
    g1 = mem.evaluate(torch.tensor(s + [100.0, 0.0]))
    torch.testing.assert_close(g1.points - g0.points, torch.tensor([[100.0, 0.0, 0.0]]).double().expand(50, 3))
    for name in ("r1", "r2", "r11", "r12", "r22", "mean_curvature", "gaussian_curvature"):
        torch.testing.assert_close(getattr(g1, name), getattr(g0, name))


def test_evaluate_matches_forward_at_quadrature_points():
    mem = perturbed_membrane(6, 5, amplitude=3.0, seed=1, q=2)
    geo = mem()
    again = mem.evaluate(geo.params)
    for name in ("points", "normals", "mean_curvature", "k1", "k2"):
        torch.testing.assert_close(getattr(again, name), getattr(geo, name))


def test_sparse_backend_matches_element_backend_values_and_gradients():
    mem = perturbed_membrane(7, 6, amplitude=4.0, seed=2, q=3)
    ref = tm.Membrane(7, 6, 100.0, 100.0, q=3, control_points=mem.control_points, backend="sparse")
    e1 = tm.energies.Bending(1.0)(mem()) + tm.energies.AreaGlobal(1e-3, 9000.0)(mem())
    e2 = tm.energies.Bending(1.0)(ref()) + tm.energies.AreaGlobal(1e-3, 9000.0)(ref())
    e1.backward()
    e2.backward()
    torch.testing.assert_close(e1, e2)
    torch.testing.assert_close(mem.control_points.grad, ref.control_points.grad)
    # the scipy matrix has 12 entries a row on a grid with enough columns
    mat = mem.sparse_matrix()
    assert mat.shape == (6 * mem.num_points, mem.grid.num_control)
    assert set(np.diff(mat.indptr)) == {12}


def test_smallest_grid_merges_repeated_columns():
    mem = perturbed_membrane(3, 2, amplitude=2.0, seed=4, q=1)
    ref = tm.Membrane(3, 2, 100.0, 100.0, q=1, control_points=mem.control_points, backend="sparse")
    torch.testing.assert_close(mem().mean_curvature, ref().mean_curvature)


def test_to_float32_follows_buffers():
    mem = perturbed_membrane(6, 5, amplitude=3.0).to(torch.float32)
    geo = mem()
    assert geo.points.dtype == torch.float32 and geo.weights.dtype == torch.float32
    ref = perturbed_membrane(6, 5, amplitude=3.0)()
    torch.testing.assert_close(geo.points.double(), ref.points, atol=1e-3, rtol=1e-5)



# ---------------------------------------------------------------- the public basis
@pytest.mark.parametrize("backend", ["element", "sparse"])
def test_state_dict_holds_only_the_control_points(backend):
    mem = perturbed_membrane(6, 5, amplitude=3.0, backend=backend)
    state = mem.state_dict()
    assert list(state) == ["control_points"]
    assert torch.equal(state["control_points"], mem.control_points.detach())
    # the basis is still there, as non-persistent buffers
    names = {name for name, _ in mem.named_buffers()}
    expected = {"basis.offset", "basis.index", "basis.phi", "basis.params", "basis.param_weights"}
    assert expected <= names
    assert ({"basis.matrix", "basis.matrix_t"} <= names) == (backend == "sparse")


def test_paper_state_dict_loads_into_a_radon7_membrane():
    paper = perturbed_membrane(6, 5, amplitude=3.0, seed=5, q=2, rule="paper")
    radon = tm.Membrane(6, 5, 100.0, 100.0, q=2, rule="radon7")
    assert radon.num_points != paper.num_points
    radon.load_state_dict(paper.state_dict())  # strict
    ref = tm.Membrane(6, 5, 100.0, 100.0, q=2, rule="radon7", control_points=paper.control_points)()
    geo = radon()
    assert len(geo) == radon.num_points == 7 * paper.num_points
    for name in ("points", "normals", "weights", "mean_curvature"):
        assert torch.equal(getattr(geo, name), getattr(ref, name)), name


def test_legacy_state_dict_with_basis_buffers_still_loads():
    mem = perturbed_membrane(6, 5, amplitude=3.0, seed=6, q=2)
    state = dict(mem.state_dict())
    state.update({"_phi": torch.zeros(3), "_index": torch.zeros(2), "_params": torch.zeros(1),
                  "_param_weights": torch.zeros(1), "_offset": torch.zeros(1)})
    other = tm.Membrane(6, 5, 100.0, 100.0, q=2, rule="radon7")
    other.load_state_dict(state)
    assert torch.equal(other.control_points, mem.control_points)
    assert other.basis.phi.shape == (2, 6 * 7 * 4, 12)  # rebuilt for radon7, not the saved junk


@pytest.mark.parametrize("backend", ["element", "sparse"])
def test_to_float32_moves_the_basis(backend):
    ref = perturbed_membrane(6, 5, amplitude=3.0, backend=backend)
    phi64 = ref.basis.phi.clone()
    mem = ref.to(torch.float32)
    floating = [b for b in mem.basis.buffers() if b.is_floating_point()]
    assert len(floating) == (6 if backend == "sparse" else 4)
    assert all(b.dtype == torch.float32 for b in floating)
    assert mem.basis.index.dtype == torch.int64
    assert torch.equal(mem.basis.phi, phi64.float())
    s = torch.tensor([[10.0, 20.0], [55.0, 100.0]], dtype=torch.float64)
    points = mem.point_basis(s)
    assert points.phi.dtype == points.params.dtype == torch.float32 and points.index.dtype == torch.int64
    assert mem.evaluate(s).points.dtype == torch.float32
    assert mem.boundary().points.dtype == torch.float32


def test_evaluate_points_is_evaluate_bitwise():
    mem = perturbed_membrane(7, 6, amplitude=4.0, seed=7, q=2)
    rng = np.random.default_rng(1)
    s = torch.tensor(rng.uniform(0, 1, size=(40, 2)) * [250.0, 100.0] - [75.0, 0.0])
    s[:2, 1] = torch.tensor([0.0, 100.0])  # both ends of s2
    points = mem.point_basis(s)
    assert points.index.shape == (40, 12) and points.index.dtype == torch.int64
    assert points.phi.shape == (6, 40, 12) and torch.equal(points.params, s) and len(points) == 40
    weights = torch.linspace(0.5, 2.0, 40, dtype=torch.float64)
    for w in (None, weights):
        geo, ref = mem.evaluate_points(points, w), mem.evaluate(s, w)
        for name in ("points", "r1", "r2", "r11", "r12", "r22", "normals", "weights", "mean_curvature"):
            assert torch.equal(getattr(geo, name), getattr(ref, name)), name
    # and against the quadrature product (a different arithmetic path, so only close)
    quad = mem.point_basis(mem.basis.params)
    torch.testing.assert_close(mem.basis.evaluate(mem.periodic_part(), quad), mem.derivatives(), rtol=0, atol=1e-11)
    with pytest.raises(ValueError, match=r"s\[:, 1\] must lie"):
        mem.point_basis(torch.tensor([[0.0, 101.0]], dtype=torch.float64))


def test_public_derivatives_match_the_sparse_backend():
    mem = perturbed_membrane(7, 6, amplitude=4.0, seed=8, q=3)
    ref = tm.Membrane(7, 6, 100.0, 100.0, q=3, control_points=mem.control_points, backend="sparse")
    d, d_ref = mem.derivatives(), ref.derivatives()
    assert d.shape == (6, mem.num_points, 3)
    assert (d - d_ref).abs().max() < 1e-12
    first = mem.derivatives(second_order=False)
    # the same products to round-off, not bit for bit: a batched matmul with half the rows may take another
    # BLAS kernel (4e-16 of 99 on an AMD EPYC with AVX2; equal on the machines before)
    assert first.shape == (3, mem.num_points, 3) and (first - d[:3]).abs().max() <= 1e-15 * d.abs().max()
    assert (ref.derivatives(second_order=False) - first).abs().max() < 1e-12
    assert torch.equal(mem.basis.derivatives(mem.periodic_part()), d)
    # the product is the basis applied to Y: compare with the scipy matrix
    y = mem.periodic_part().detach().numpy()
    dense = torch.as_tensor(mem.sparse_matrix() @ y).reshape(6, -1, 3)
    assert (d.detach() - dense).abs().max() < 1e-12

def test_boundary_lines_of_the_flat_sheet():
    mem = tm.Membrane(9, 5, 1000.0, 400.0)
    line = mem.boundary()
    assert math.isclose(line.weights.sum().item(), 2000.0, rel_tol=1e-14)
    bottom = line.geometry.params[:, 1] == 0
    torch.testing.assert_close(line.conormal[bottom], torch.tensor([[0.0, 1.0, 0.0]]).double().expand(int(bottom.sum()), 3))
    torch.testing.assert_close(line.conormal[~bottom], torch.tensor([[0.0, -1.0, 0.0]]).double().expand(int((~bottom).sum()), 3))
    torch.testing.assert_close(line.tangent, torch.tensor([[1.0, 0.0, 0.0]]).double().expand_as(line.tangent))
    mid = mem.line(200.0)
    assert torch.allclose(mid.points[:, 1], torch.tensor(200.0, dtype=torch.float64))
    assert math.isclose(mid.weights.sum().item(), 1000.0, rel_tol=1e-14)


def test_boundary_length_on_a_curved_sheet():
    sheet = SinusoidalSheet()
    mem = tm.Membrane.fit(sheet.fn, 33, 9, sheet.L1, sheet.L2)
    length = mem.boundary(points_per_cell=6).weights.sum().item()
    assert math.isclose(length, 2 * sheet.area / sheet.L2, rel_tol=1e-7)


def test_fit_reproduces_spline_surfaces_exactly():
    mem = perturbed_membrane(6, 5, amplitude=3.0, seed=6)

    def fn(s1, s2):
        s = torch.stack([s1.reshape(-1), s2.reshape(-1)], -1)
        return mem.evaluate(s).points.detach().reshape(s1.shape + (3,))

    again = tm.Membrane.fit(fn, 6, 5, 100.0, 100.0)
    torch.testing.assert_close(again.control_points, mem.control_points.detach(), atol=1e-9, rtol=0)


def test_fit_rejects_non_periodic_and_non_finite_fn():
    bad = lambda s1, s2: torch.stack([s1, s2, s1 * 0.1], -1)  # noqa: E731 (z grows with x)
    with pytest.raises(ValueError, match="not periodic"):
        tm.Membrane.fit(bad, 9, 9, 100.0, 100.0)
    nan = lambda s1, s2: torch.stack([s1, s2, torch.where(s2 > 50, torch.nan, 0.0)], -1)  # noqa: E731
    with pytest.raises(ValueError, match="NaN"):
        tm.Membrane.fit(nan, 9, 9, 100.0, 100.0)
    shape = lambda s1, s2: torch.stack([s1, s2], -1)  # noqa: E731
    with pytest.raises(ValueError, match="shape"):
        tm.Membrane.fit(shape, 9, 9, 100.0, 100.0)
    with pytest.raises(TypeError, match="fn must be callable"):
        tm.Membrane.fit(3.0, 9, 9, 100.0, 100.0)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(n1=2), ValueError, "n1 must be >= 3"),
        (dict(n2=1), ValueError, "n2 must be >= 2"),
        (dict(n1=5.0), TypeError, "n1 must be an integer"),
        (dict(x_max=-1.0), ValueError, "x_max must be a positive"),
        (dict(L2=float("nan")), ValueError, "L2 must be a positive"),
        (dict(q=0), ValueError, "q must be an integer >= 1"),
        (dict(rule="trapezoid"), ValueError, "rule must be one of"),
        (dict(dtype=torch.int64), TypeError, "dtype must be a floating-point"),
        (dict(backend="dense"), ValueError, "backend must be one of"),
        (dict(control_points=torch.zeros(3, 3, 3, dtype=torch.float64)), ValueError, r"control_points must have shape \(4, 6, 3\)"),
        (dict(control_points=torch.full((4, 6, 3), float("inf"), dtype=torch.float64)), ValueError, "control_points contains NaN"),
        (dict(control_points=torch.zeros(4, 6, 3, dtype=torch.int64)), TypeError, "control_points must have a floating"),
        (dict(control_points=torch.zeros(4, 6, 3, dtype=torch.float64), device="meta"), ValueError, "control_points is on cpu"),
    ],
)
def test_bad_input_names_the_argument(kwargs, error, match):
    args = dict(n1=5, n2=4, x_max=100.0, L2=100.0)
    args.update(kwargs)
    n1, n2, x_max, L2 = (args.pop(k) for k in ("n1", "n2", "x_max", "L2"))
    with pytest.raises(error, match=match):
        tm.Membrane(n1, n2, x_max, L2, **args)


def test_evaluate_rejects_bad_points():
    mem = tm.Membrane(5, 4, 100.0, 100.0)
    with pytest.raises(ValueError, match=r"s\[:, 1\] must lie"):
        mem.evaluate(torch.tensor([[1.0, 150.0]]))
    with pytest.raises(ValueError, match="shape"):
        mem.evaluate(torch.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        mem.evaluate(torch.tensor([[float("nan"), 1.0]]))


def test_flat_sheet_factory():
    sheet = FlatSheet(300.0, 200.0)
    mem = tm.Membrane.fit(sheet.fn, 7, 5, sheet.L1, sheet.L2)
    torch.testing.assert_close(mem.control_points, tm.Membrane(7, 5, 300.0, 200.0).control_points, atol=1e-9, rtol=0)


def test_sheared_parametrization_gives_the_same_curvature():
    """A non-orthogonal parametrization (a_12 != 0) of the sinusoidal sheet: x = s1 + 0.3 s2.

    Periodicity in x makes the integral over the sheared parameter domain equal to the
    sheet's, and H at a point depends on x only; every other test surface has a_12 = 0.
    """
    sheet = SinusoidalSheet()
    k = 2 * math.pi / sheet.L1

    def sheared(s1, s2):
        x = s1 + 0.3 * s2
        return torch.stack([x, s2, sheet.amplitude * torch.sin(k * x)], -1)

    mem = tm.Membrane.fit(sheared, 33, 33, sheet.L1, sheet.L2, rule="radon7", q=1)
    geo = mem()
    assert geo.metric[:, 0, 1].abs().max() > 0.2  # really non-orthogonal
    x = geo.points[:, 0]
    f1 = sheet.amplitude * k * torch.cos(k * x)
    f2 = -sheet.amplitude * k * k * torch.sin(k * x)
    exact = -f2 / (2 * (1 + f1**2) ** 1.5)
    # pointwise H is second order (3.4e-3 here, 8.4e-4 at n = 65); dropping the a_12 b_12
    # term of H gives 9 %, and 20 % in the energy
    assert (geo.mean_curvature - exact).abs().max() / exact.abs().max() < 5e-3
    value = (geo.mean_curvature**2 * geo.weights).sum().item()
    assert abs(value / sheet.willmore - 1) < 5e-5


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_is_refused(dtype):
    with pytest.raises(ValueError, match=rf"dtype must be torch.float32 or torch.float64, got {dtype}"):
        tm.Membrane(5, 4, 400.0, 400.0, dtype=dtype)
    mem = tm.Membrane(5, 4, 400.0, 400.0)
    for convert in (lambda m: m.to(dtype), lambda m: m.to(torch.device("cpu"), dtype), lambda m: m.type(dtype)):
        with pytest.raises(ValueError, match="half precision cannot hold the geometry"):
            convert(mem)
    with pytest.raises(ValueError, match="half precision"):
        mem.half() if dtype == torch.float16 else mem.bfloat16()
    assert mem.control_points.dtype == torch.float64 and mem.basis.phi.dtype == torch.float64  # nothing converted
    assert mem.float().control_points.dtype == torch.float32
    with pytest.raises(ValueError, match="half precision"):
        mem.like(mem.control_points.detach().to(dtype))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_control_points_are_refused_where_they_come_in(bad):
    mem = tm.Membrane(5, 4, 100.0, 100.0)
    control = mem.control_points.detach().clone()
    control[1, 2, 2] = bad
    with pytest.raises(ValueError, match="control_points contains NaN or infinite values"):
        mem.like(control)
    before = mem.control_points.detach().clone()
    with pytest.raises(ValueError, match="state dict's control_points contains NaN or infinite"):
        mem.load_state_dict({"control_points": control})
    torch.testing.assert_close(mem.control_points.detach(), before, rtol=0, atol=0)  # left as it was
    holder = torch.nn.ModuleDict({"membrane": mem})
    with pytest.raises(ValueError, match=r"membrane\.control_points contains NaN"):
        holder.load_state_dict({"membrane.control_points": control})


def test_the_row_dot_product_is_the_sum_of_the_products_bit_for_bit():
    """geometry.vectors.dot against (a * b).sum(-1): the values and both gradients, float64 and float32."""
    from torchmembrane.geometry.vectors import dot

    gen = torch.Generator().manual_seed(8)
    for dtype in (torch.float64, torch.float32):
        a = torch.randn(5376, 3, generator=gen, dtype=dtype).requires_grad_(True)
        b = torch.randn(5376, 3, generator=gen, dtype=dtype).requires_grad_(True)
        w = torch.randn(5376, generator=gen, dtype=dtype)
        mine, plain = dot(a, b), (a * b).sum(-1)
        assert torch.equal(mine, plain)
        assert all(torch.equal(x, y) for x, y in zip(torch.autograd.grad((w * mine).sum(), (a, b)),
                                                      torch.autograd.grad((w * plain).sum(), (a, b))))
    assert dot(torch.ones(2, 4, 3), torch.ones(2, 4, 3)).shape == (2, 4)
    with pytest.raises(RuntimeError):
        dot(torch.ones(4, 2), torch.ones(4, 2))  # not 3-vectors
