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


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    """A cache folder of its own and no library loaded yet; the process's state is restored afterwards."""
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path))
    monkeypatch.delenv(native.ENV, raising=False)
    native._reset()
    yield tmp_path
    native._reset()


def sheet(seed=4):
    mem = perturbed_membrane(5, 5, amplitude=2.0, seed=seed)
    order, phi, index = element_points(mem.basis)
    derivs = torch.stack(mem._with_affine(mem.derivatives(), mem.basis.params[:, 0])).detach()[:, order]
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
    built = list(fresh.glob("hessian_kernel-*"))
    assert len(built) == 1 and not list(fresh.glob("*.tmp"))
    native._reset()
    before = built[0].stat().st_mtime_ns
    assert native.library() is not None  # found in the cache, not compiled again
    assert built[0].stat().st_mtime_ns == before and list(fresh.glob("hessian_kernel-*")) == built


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
