"""The cotangent-Laplacian Willmore baseline: gradients, a plain loop, exact values, orders, invariances."""
import numpy as np
import pytest
import torch

from torchmembrane.baselines import cotangent as ct
from torchmembrane.surfaces import CylinderPatch, FlatSheet, Hairpin, SinusoidalSheet
from torchmembrane.testing import rotate_about_x


def _perturbed(n1=5, n2=6, amplitude=3.0, seed=0):
    sheet = SinusoidalSheet(L1=100.0, L2=120.0, amplitude=10.0)
    mesh = ct.grid_mesh(n1, n2, sheet.L1, sheet.L2)
    gen = torch.Generator().manual_seed(seed)
    x = ct.grid_vertices(sheet.fn, mesh) + amplitude * torch.randn(mesh.num_vertices, 3, generator=gen, dtype=torch.float64)
    return mesh, x


def _errors(surface, sizes, **kwargs):
    out = []
    for n in sizes:
        mesh = ct.grid_mesh(n, n, surface.L1, surface.L2)
        out.append(abs(ct.willmore_energy(ct.grid_vertices(surface.fn, mesh), mesh, **kwargs).item() / surface.willmore - 1))
    return out


def _order(sizes, errors):
    """Least-squares slope of log e against log h (h ~ 1/(n - 1))."""
    h = np.log(1.0 / (np.asarray(sizes) - 1.0))
    return float(np.polyfit(h, np.log(errors), 1)[0])


@pytest.mark.parametrize("area", ct.VERTEX_AREAS)
@pytest.mark.parametrize("boundary", ct.BOUNDARY_MODES)
def test_gradcheck(area, boundary):
    mesh, x = _perturbed()
    # the perturbed mesh has obtuse and acute triangles, so both branches of the mixed area act
    _, _, cot, _ = ct._face_quantities(ct._corners(x, mesh))  # (3, F)
    assert (cot < 0).any(0).any() and (cot > 0).all(0).any()
    x = x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: ct.willmore_energy(v, mesh, area, boundary), (x,), eps=1e-6, atol=1e-8, rtol=1e-5)


def test_area_gradcheck():
    mesh, x = _perturbed(seed=1)
    assert torch.autograd.gradcheck(lambda v: ct.mesh_area(v, mesh), (x.requires_grad_(True),), eps=1e-6, atol=1e-6)


def _plain_loop(x: np.ndarray, mesh: ct.GridMesh):
    """L x and the mixed and barycentric vertex areas, one face and one corner at a time."""
    lap = np.zeros_like(x)
    mixed = np.zeros(len(x))
    bary = np.zeros(len(x))
    for face, wrap in zip(mesh.faces.numpy(), mesh.wraps.numpy()):
        p = [x[v] + np.array([w * mesh.x_max, 0.0, 0.0]) for v, w in zip(face, wrap)]
        area = 0.5 * np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0]))
        cot = []
        for k in range(3):
            u, v = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
            cot.append(np.dot(u, v) / np.linalg.norm(np.cross(u, v)))
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            lap[face[i]] += 0.5 * cot[k] * (p[j] - p[i])
            lap[face[j]] += 0.5 * cot[k] * (p[i] - p[j])
        obtuse = [c < 0 for c in cot]
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            bary[face[k]] += area / 3
            if any(obtuse):
                mixed[face[k]] += area / 2 if obtuse[k] else area / 4
            else:
                mixed[face[k]] += (np.sum((p[i] - p[k]) ** 2) * cot[j] + np.sum((p[j] - p[k]) ** 2) * cot[i]) / 8
    return lap, mixed, bary


def test_vectorised_kernel_matches_a_plain_loop():
    mesh, x = _perturbed(n1=6, n2=5, amplitude=4.0, seed=3)
    lap, mixed, bary = _plain_loop(x.numpy(), mesh)
    np.testing.assert_allclose(ct.cotangent_laplacian(x, mesh).numpy(), lap, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(ct.vertex_areas(x, mesh, "mixed").numpy(), mixed, rtol=1e-12)
    np.testing.assert_allclose(ct.vertex_areas(x, mesh, "barycentric").numpy(), bary, rtol=1e-12)
    # both kinds of vertex area partition the mesh area
    torch.testing.assert_close(ct.vertex_areas(x, mesh).sum(), ct.mesh_area(x, mesh))


def test_flat_sheet_is_flat_and_has_no_seam():
    flat = FlatSheet(L1=300.0, L2=200.0)
    mesh = ct.grid_mesh(7, 5, flat.L1, flat.L2)
    x = ct.grid_vertices(flat.fn, mesh)
    torch.testing.assert_close(ct.mesh_area(x, mesh), torch.tensor(flat.area, dtype=torch.float64))
    interior = ct.cotangent_laplacian(x, mesh).reshape(6, 5, 3)[:, 1:-1]
    assert interior.abs().max() < 1e-10  # the seam column sees the shifted neighbours
    assert ct.willmore_energy(x, mesh).abs() < 1e-20


def test_cylinder_curvature_is_exact_inside_and_energy_converges_at_second_order():
    cyl = CylinderPatch()
    mesh = ct.grid_mesh(9, 17, cyl.L1, cyl.L2)
    x = ct.grid_vertices(cyl.fn, mesh)
    hn = ct.mean_curvature_normals(x, mesh).reshape(8, 17, 3)
    phi = mesh.params[:, 1].reshape(8, 17) / cyl.radius
    normal = torch.stack([torch.zeros_like(phi), -torch.cos(phi), -torch.sin(phi)], -1)  # r_1 x r_2, towards the axis
    signed = (hn * normal).sum(-1)[:, 1:-1]
    # the package's convention: H = -1/(2R) for this outward normal; exact on this mesh inside
    torch.testing.assert_close(signed, torch.full_like(signed, -0.5 / cyl.radius), rtol=1e-10, atol=0)
    sizes = (9, 17, 33, 65)
    errors = _errors(cyl, sizes)
    # what is left is the inscribed mesh's missing area, -(h / R)^2 / 24 relative
    theta = cyl.L2 / (sizes[-1] - 1) / cyl.radius
    assert errors[-1] == pytest.approx(theta**2 / 24, rel=0.02)
    assert 1.95 < _order(sizes, errors) < 2.05


@pytest.mark.parametrize("surface", [SinusoidalSheet(), Hairpin()], ids=["sinusoid", "hairpin"])
def test_reference_surfaces_converge_at_second_order(surface):
    sizes = (17, 33, 65)
    errors = _errors(surface, sizes)
    assert errors[-1] < 5e-3
    assert 1.9 < _order(sizes, errors) < 2.1


def test_leaving_the_boundary_out_costs_an_order_where_h_is_not_zero_there():
    sheet, sizes = SinusoidalSheet(), (17, 33, 65)
    exclude = _errors(sheet, sizes, boundary="exclude")
    assert 0.9 < _order(sizes, exclude) < 1.4
    assert exclude[-1] > 5 * _errors(sheet, sizes[-1:])[0]
    # the hairpin is flat along its free edges: leaving them out changes nothing there
    hp = Hairpin()
    assert _errors(hp, (65,), boundary="exclude")[0] == pytest.approx(_errors(hp, (65,))[0], rel=1e-6)
    # the raw half-ring value is no curvature: the error grows like 1/h
    raw = _errors(sheet, sizes, boundary="raw")
    assert raw[-1] > 10 and -1.1 < _order(sizes, raw) < -0.9


def test_rigid_motion_invariance():
    mesh, x = _perturbed(n1=6, n2=6, seed=4)
    angle, shift = 0.9, torch.tensor([17.0, -40.0, 25.0], dtype=torch.float64)
    moved = rotate_about_x(x, angle) + shift  # a rotation about x keeps the period (x_max, 0, 0)
    for area in ct.VERTEX_AREAS:
        torch.testing.assert_close(ct.willmore_energy(moved, mesh, area), ct.willmore_energy(x, mesh, area))
    torch.testing.assert_close(ct.mesh_area(moved, mesh), ct.mesh_area(x, mesh))
    # the gradient turns with the mesh
    g = torch.autograd.grad(ct.willmore_energy(x.requires_grad_(True), mesh), x)[0]
    moved_leaf = moved.detach().requires_grad_(True)
    gm = torch.autograd.grad(ct.willmore_energy(moved_leaf, mesh), moved_leaf)[0]
    torch.testing.assert_close(gm, rotate_about_x(g, angle))


def test_moving_the_seam_changes_nothing():
    """Start the columns elsewhere: the same surface, the same energy (no seam at s1 = 0)."""
    sheet = SinusoidalSheet(L1=100.0, L2=120.0, amplitude=10.0)
    mesh = ct.grid_mesh(9, 7, sheet.L1, sheet.L2)
    h1 = sheet.L1 / 8
    x = ct.grid_vertices(sheet.fn, mesh)
    shifted = ct.grid_vertices(lambda s1, s2: sheet.fn(s1 + 3 * h1, s2) - torch.tensor([3 * h1, 0.0, 0.0]), mesh)
    torch.testing.assert_close(ct.willmore_energy(shifted, mesh), ct.willmore_energy(x, mesh))


def test_bad_input_is_refused():
    mesh, x = _perturbed()
    with pytest.raises(ValueError, match="boundary"):
        ct.willmore_energy(x, mesh, boundary="ghost")
    with pytest.raises(ValueError, match="area"):
        ct.willmore_energy(x, mesh, area="voronoi")
    with pytest.raises(ValueError, match="shape"):
        ct.willmore_energy(x[:-1], mesh)
    with pytest.raises(ValueError, match="n2 >= 4"):
        small = ct.grid_mesh(4, 3, 100.0, 100.0)
        ct.willmore_energy(torch.zeros(small.num_vertices, 3, dtype=torch.float64), small)
    with pytest.raises(ValueError, match="n1"):
        ct.grid_mesh(2, 5, 100.0, 100.0)
    with pytest.raises(ValueError, match="x_max"):
        ct.grid_mesh(5, 5, -1.0, 100.0)
    assert ct.grid_mesh(5, 7, 1.0, 1.0).num_faces == 2 * 4 * 6
