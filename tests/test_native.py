"""optim.native: the compiled element kernel equals the torch code, and every fallback holds."""
from __future__ import annotations

import shutil
import warnings

import pytest
import torch

from torchmembrane.optim import native
from torchmembrane.optim.closed_form import StructuredBlocks, surface_hessian
from torchmembrane.optim.hessian import element_points
from torchmembrane.testing import perturbed_membrane

has_compiler = pytest.mark.skipif(native._compiler() is None, reason="no C compiler on this machine")


def sheet(seed=4):
    mem = perturbed_membrane(5, 5, amplitude=2.0, seed=seed)
    order, phi, index = element_points(mem.basis)
    derivs = mem._with_affine(mem.derivatives(), mem.basis.params[:, 0]).detach()[:, order]
    return mem, order, phi, index, derivs


def normal_directions(mem, seed=6):
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(mem.grid.num_control, 1, 3, generator=gen, dtype=torch.float64)
    return d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)


def random_blocks(n, rank, scalars=True, skews=True, seed=7):
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)  # noqa: E731
    blocks = StructuredBlocks(torch.zeros(6, n, 3, dtype=torch.float64), rank)
    blocks.w[:, :, :, : rank - 1] = rand(n, 6, 3, rank - 1)  # the last column left empty
    c = rand(n, rank, rank)
    blocks.c += c + c.transpose(1, 2)
    if scalars:
        blocks.identity(0, 0, rand(n))
        blocks.identity(3, 1, rand(n))
    if skews:
        blocks.skew(0, 5, rand(n, 3))
        blocks.skew(4, 2, rand(n, 3))  # first slot above the second: the kernel reads (2, 4), i.e. -y
        blocks.skew(2, 3, rand(n, 3))
    return blocks


@has_compiler
def test_the_kernel_builds_where_there_is_a_compiler(fresh):
    used, reason = native.status()
    assert used, reason
    built = list(fresh.glob("kernels-*"))
    assert len(built) == 1 and not list(fresh.glob("*.tmp"))
    native._reset()
    before = built[0].stat().st_mtime_ns
    assert native.library() is not None  # found in the cache, not compiled again
    assert built[0].stat().st_mtime_ns == before and list(fresh.glob("kernels-*")) == built


@has_compiler
@pytest.mark.parametrize("mu_bend, with_area", [(82.0, True), (82.0, False), (0.0, True)])
def test_the_kernel_equals_the_torch_code_on_the_surface_blocks(fresh, mu_bend, with_area):
    """Bending (rank 8) with and without an area density, and the area density alone (rank 4)."""
    mem, order, phi, index, derivs = sheet()
    n, p = phi.shape[1], mem.basis.points_per_triangle
    gen = torch.Generator().manual_seed(3)
    slope, curvature = (torch.randn(n, generator=gen, dtype=torch.float64) for _ in range(2))
    blocks = surface_hessian(derivs, mem.basis.param_weights[order], mu_bend,
                             slope if with_area else None, curvature if with_area else None)
    directions = normal_directions(mem)
    reference = blocks._element_matrices_torch(phi, index, directions, p)
    result = native.structured_element_matrices(phi, directions, index, blocks.w.reshape(n, 6, 3, -1), blocks.c,
                                                blocks.scalars, blocks.skews, p)
    assert result is not None
    scale = float(reference.abs().max())
    assert scale > 0.01  # not a vanishing sum
    assert torch.allclose(result, reference, rtol=0, atol=1e-13 * scale)
    assert torch.allclose(blocks.element_matrices(phi, index, directions, p), result, rtol=0, atol=0)


@has_compiler
@pytest.mark.parametrize("rank, scalars, skews", [(3, True, True), (8, False, True), (5, True, False),
                                                  (1, False, False)])
def test_the_kernel_equals_the_torch_code_on_random_structured_blocks(fresh, rank, scalars, skews):
    """Any rank (the unrolled 4 and 8 and the general loop), identity and cross-product places at any slots,
    mirrored either way, or none of them."""
    mem, order, phi, index, derivs = sheet(seed=9)
    n, p = phi.shape[1], mem.basis.points_per_triangle
    blocks = random_blocks(n, rank, scalars, skews)
    directions = normal_directions(mem, seed=2)
    reference = blocks._element_matrices_torch(phi, index, directions, p)
    result = blocks.element_matrices(phi, index, directions, p)
    assert torch.allclose(result, reference, rtol=0, atol=1e-13 * float(reference.abs().max()))
    if skews:  # the mirror is what the kernel reads: flipping it moves the result
        blocks.skews[(2, 4)] = -blocks.skews[(2, 4)]
        assert not torch.allclose(blocks.element_matrices(phi, index, directions, p), result, rtol=0, atol=1e-6)


def test_calls_the_kernel_does_not_cover_take_the_torch_code(fresh):
    mem, order, phi, index, derivs = sheet()
    n, p = phi.shape[1], mem.basis.points_per_triangle
    blocks = random_blocks(n, 4)
    args = (blocks.w.reshape(n, 6, 3, -1), blocks.c, blocks.scalars, blocks.skews, p)
    three = torch.randn(mem.grid.num_control, 3, 3, dtype=torch.float64)
    assert native.structured_element_matrices(phi, three, index, *args) is None  # three unknowns a point
    single = normal_directions(mem).float()
    assert native.structured_element_matrices(phi.float(), single, index, blocks.w.float(), blocks.c.float(),
                                              blocks.scalars, blocks.skews, p) is None  # float32
    assert not native.applies(normal_directions(mem), blocks.w.to("meta"))


def test_off_in_the_environment_keeps_the_torch_code(fresh, monkeypatch):
    monkeypatch.setenv(native.ENV, "off")
    mem, order, phi, index, derivs = sheet()
    n, p = phi.shape[1], mem.basis.points_per_triangle
    blocks = random_blocks(n, 4)
    directions = normal_directions(mem)
    assert native.library() is None and native.status() == (False, f"{native.ENV}=off")
    assert native.structured_element_matrices(phi, directions, index, blocks.w.reshape(n, 6, 3, -1), blocks.c,
                                              blocks.scalars, blocks.skews, p) is None
    assert torch.equal(blocks.element_matrices(phi, index, directions, p),
                       blocks._element_matrices_torch(phi, index, directions, p))
    assert not list(fresh.iterdir())  # nothing compiled


def test_a_bad_value_in_the_environment_is_an_error_that_names_it(fresh, monkeypatch):
    monkeypatch.setenv(native.ENV, "yes")
    with pytest.raises(ValueError, match=native.ENV):
        native.library()


def test_without_a_compiler_a_warning_says_so_and_the_torch_code_runs(fresh, monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        assert native.library() is None
    used, reason = native.status()
    assert not used and "no C compiler" in reason


@pytest.mark.skipif(shutil.which("false") is None, reason="needs the `false` program")
def test_a_failed_compile_warns_and_leaves_no_half_written_file(fresh, monkeypatch):
    monkeypatch.setenv("CC", shutil.which("false"))  # a "compiler" that fails every time
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert native.library() is None
    assert any("did not build" in str(w.message) for w in caught)
    assert not list(fresh.iterdir())


@has_compiler
@pytest.mark.parametrize("mu_bend, with_area", [(82.0, True), (82.0, False), (0.0, True)])
def test_the_kernel_fills_the_surface_blocks_as_the_torch_code_does(fresh, mu_bend, with_area):
    """W, C, the identity and the cross-product blocks of surface_hessian, and the dense blocks they make."""
    from torchmembrane.optim.closed_form import _surface_hessian_torch

    mem, order, phi, index, derivs = sheet(seed=11)
    n = phi.shape[1]
    gen = torch.Generator().manual_seed(5)
    slope, curvature = ((torch.randn(n, generator=gen, dtype=torch.float64) for _ in range(2)) if with_area
                        else (None, None))
    weights = mem.basis.param_weights[order]
    reference = _surface_hessian_torch(derivs, weights, mu_bend, slope, curvature)
    filled = native.surface_blocks(derivs, weights, mu_bend, slope, curvature)
    assert filled is not None
    w, c, scalars, skews = filled

    def close(x, y):
        return torch.allclose(x, y, rtol=0, atol=1e-14 * max(float(y.abs().max()), 1e-300))

    assert w.shape == reference.w.shape and close(w, reference.w) and close(c, reference.c)
    assert set(scalars) == set(reference.scalars) and set(skews) == set(reference.skews)
    assert all(close(scalars[key], reference.scalars[key]) for key in scalars)
    assert all(close(skews[key], reference.skews[key]) for key in skews)
    dense = reference.result()
    assert float(dense.abs().max()) > 1.0
    assert close(surface_hessian(derivs, weights, mu_bend, slope, curvature).result(), dense)


def moved_sheet_pair():
    """A reference, an old shape and the membrane moved off it (the re-parametrization's inputs)."""
    from torchmembrane.simulation.remesh import Reparametrizer

    reference = perturbed_membrane(6, 6, amplitude=3.0, seed=7)
    mem = perturbed_membrane(6, 6, amplitude=6.0, seed=8)
    with torch.no_grad():
        rep = Reparametrizer(reference(), hessian="exact")
        old = mem()
        gen = torch.Generator().manual_seed(1)
        mem.control_points.add_(0.5 * torch.randn(mem.control_points.shape, generator=gen, dtype=torch.float64))
    return rep, mem, old


@has_compiler
def test_the_kernel_gives_the_reparametrization_objective_and_its_gradient(fresh):
    """The regularity and shape terms and their gradient in the control points, against the torch terms and autograd."""
    from torchmembrane.energies.base import integrate
    from torchmembrane.simulation.remesh import kernel_inputs, local_objective, surface_offset

    rep, mem, old = moved_sheet_pair()
    w_shape = 3.0
    log_mean = rep.log_area_ratio(old)
    geo = mem(second_order=False)
    expected = rep.regularity(geo, log_mean) + 0.5 * w_shape * integrate(surface_offset(geo.points, old) ** 2, old.weights)
    (expected_grad,) = torch.autograd.grad(expected, mem.control_points)
    inputs = kernel_inputs(rep, mem, old, w_shape)
    assert inputs is not None
    value = local_objective(mem.derivatives(second_order=False), inputs)
    (grad,) = torch.autograd.grad(value, mem.control_points)
    assert float(expected.detach()) > 1.0 and float(expected_grad.abs().max()) > 0.1
    assert abs(float(value.detach()) - float(expected.detach())) <= 1e-12 * float(expected.detach())
    assert torch.allclose(grad, expected_grad, rtol=0, atol=1e-11 * float(expected_grad.abs().max()))


def test_the_area_target_and_the_off_switch_keep_the_torch_objective(fresh, monkeypatch):
    from torchmembrane.simulation.remesh import Reparametrizer, kernel_inputs

    rep, mem, old = moved_sheet_pair()
    with torch.no_grad():
        area = Reparametrizer(mem(), target="area")
    assert kernel_inputs(area, mem, old, 3.0) is None
    monkeypatch.setenv(native.ENV, "off")
    assert kernel_inputs(rep, mem, old, 3.0) is None


@has_compiler
def test_a_reparametrization_step_is_the_same_with_and_without_the_kernel(fresh, monkeypatch):
    """Ten L-BFGS iterations from the same start: the kernel's round-off is all that differs."""
    import copy

    rep, mem, old = moved_sheet_pair()
    other = copy.deepcopy(mem)
    first = rep.step(mem)
    monkeypatch.setenv(native.ENV, "off")
    second = rep.step(other)
    assert first.iterations == second.iterations
    assert first.regularity < first.regularity_start
    moved = float((mem.control_points - other.control_points).detach().abs().max())
    assert moved < 1e-6, moved
    assert abs(first.regularity - second.regularity) <= 1e-9 * second.regularity


@has_compiler
def test_the_kernel_builds_the_reparametrization_hessian_as_the_torch_code_does(fresh, monkeypatch):
    """The exact preconditioner's matrix (element matrices of the regularity and shape blocks), kernel against torch."""
    import scipy.sparse

    rep, mem, old = moved_sheet_pair()
    log_mean = rep.log_area_ratio(old)
    n = mem.control_points.numel()
    gram = scipy.sparse.csc_matrix((n, n))
    kernel = rep.exact_preconditioner(mem, old, log_mean, 3.0, gram).matrix.toarray()
    monkeypatch.setenv(native.ENV, "off")
    reference = rep.exact_preconditioner(mem, old, log_mean, 3.0, gram).matrix.toarray()
    scale = abs(reference).max()
    assert scale > 1.0
    assert abs(kernel - reference).max() <= 1e-12 * scale
