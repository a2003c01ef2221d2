"""Normal-displacement unknowns, the mesh and conformal regularity energies and the tangential re-parametrization."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchmembrane.energies import AreaGlobal, Bending, EnergyInputs
from torchmembrane.energies.regularization import (ConformalRegularity, MeshRegularity, area_shear_density,
                                                  conformal_distortion_density, symmetric_dirichlet_density)
from torchmembrane.geometry.surface import geometry_from_derivatives
from torchmembrane.membrane import Membrane
from torchmembrane.optim.preconditioner import local_hessian
from torchmembrane.simulation.coordinates import NormalCoordinates, control_point_normals
from torchmembrane.simulation.remesh import Reparametrizer, line_move, surface_offset
from torchmembrane.surfaces import CylinderPatch
from torchmembrane.testing import gradcheck_energy, perturbed_membrane

L = 400.0


def small_membrane(**kwargs) -> Membrane:
    return perturbed_membrane(9, 9, x_max=L, L2=L, amplitude=10.0, seed=1, q=2, **kwargs)


# ---------------------------------------------------------------------- normal coordinates
def test_flat_sheet_control_point_normals_are_e_z():
    m = Membrane(9, 9, L, L, q=2)
    nu = control_point_normals(m)
    assert nu.shape == m.control_points.shape
    assert torch.allclose(nu, torch.tensor([0.0, 0.0, 1.0], dtype=nu.dtype).expand_as(nu), atol=1e-12)


def test_normal_coordinates_move_control_points_along_the_normals():
    m = small_membrane()
    coords = NormalCoordinates(m)
    x0 = m.control_points.detach().clone()
    w = torch.randn(coords.w.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        coords.w.copy_(w)
    coords.apply()
    assert torch.allclose(m.control_points, x0 + w[..., None] * coords.normals)
    v = coords.reduction()
    assert np.allclose(v @ w.reshape(-1).numpy(), (m.control_points - x0).detach().reshape(-1).numpy())
    coords.rebase()  # the current shape becomes the base: nothing moves
    assert float(coords.w.detach().abs().max()) == 0.0
    assert torch.equal(coords.base, m.control_points.detach())


def test_normal_coordinates_gradient_is_the_directional_derivative():
    """w.grad from the chain rule equals central differences of E(X_base + w nu)."""
    m = small_membrane()
    terms = {"bending": Bending(82.0), "area": AreaGlobal(1e-3, float(m().area.detach()) * 1.01)}

    def energy():
        return sum(t(EnergyInputs(geometry=m())) for t in terms.values())

    def inner():
        m.zero_grad(set_to_none=True)
        e = energy()
        e.backward()
        return e.detach()

    coords = NormalCoordinates(m)
    coords.closure(inner)
    grad = coords.w.grad.clone()
    direction = torch.randn(coords.w.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    h = 1e-4
    values = []
    for sign in (1.0, -1.0):
        with torch.no_grad():
            coords.w.copy_(sign * h * direction)
        coords.apply()
        with torch.no_grad():
            values.append(float(energy()))
    fd = (values[0] - values[1]) / (2 * h)
    assert fd == pytest.approx(float((grad * direction).sum()), rel=1e-6)


def test_reduced_hessian_is_v_transpose_p_v():
    m = small_membrane()
    coords = NormalCoordinates(m)
    bending = Bending(82.0)

    def local(derivs):
        return bending(m.geometry_from_periodic(derivs))

    approx = local_hessian(m, local)
    apply = approx.factorize(coords.w, shift=0.0, reduction=coords.reduction())
    v = coords.reduction()
    expected = (v.T @ approx.matrix @ v).toarray()
    assert apply.matrix.shape == (coords.w.numel(), coords.w.numel())
    assert np.allclose(apply.matrix.toarray(), expected, rtol=1e-12, atol=1e-12 * abs(expected).max())


# ---------------------------------------------------------------------- mesh regularity
def test_symmetric_dirichlet_density_by_hand():
    g0 = torch.tensor([[[2.0, 0.5], [0.5, 1.0]]], dtype=torch.float64)
    assert float(symmetric_dirichlet_density(g0, g0)) == pytest.approx(0.0, abs=1e-14)
    for c in (0.5, 1.5, 3.0):  # g = c g0: G = c I, density 2c + 2/c - 4
        assert float(symmetric_dirichlet_density(c * g0, g0)) == pytest.approx(2 * c + 2 / c - 4, rel=1e-12)
    # a collapsing metric makes it blow up like 1/det
    thin = torch.tensor([[[1.0, 0.0], [0.0, 1e-8]]], dtype=torch.float64)
    assert float(symmetric_dirichlet_density(thin, torch.eye(2, dtype=torch.float64)[None])) > 1e7


def test_area_shear_density_by_hand():
    """g0^-1 g = diag(l1, l2): (ln sqrt(l1 l2) - m)^2 + shear ((l1 + l2)/sqrt(l1 l2) - 2)."""
    g0 = torch.tensor([[[2.0, 0.5], [0.5, 1.0]]], dtype=torch.float64)
    for c in (0.5, 1.5, 3.0):  # g = c g0 (J = c): only the area term, zero at m = ln c
        assert float(area_shear_density(c * g0, g0, math.log(c), 0.3)) == pytest.approx(0.0, abs=1e-13)
        assert float(area_shear_density(c * g0, g0, 0.0, 0.3)) == pytest.approx(math.log(c) ** 2, rel=1e-12)
    eye = torch.eye(2, dtype=torch.float64)[None]
    for l1, l2, m, shear in ((4.0, 1.0, 0.0, 0.01), (9.0, 0.25, 0.2, 0.5), (0.3, 0.3, -0.1, 2.0)):
        g = torch.tensor([[[l1, 0.0], [0.0, l2]]], dtype=torch.float64)
        j = math.sqrt(l1 * l2)
        expected = (math.log(j) - m) ** 2 + shear * ((l1 + l2) / j - 2)
        assert float(area_shear_density(g, eye, m, shear)) == pytest.approx(expected, rel=1e-12)
    # a rotation of the reference frame changes nothing (the density sees g0^-1 g only)
    rot = torch.tensor([[math.cos(0.7), -math.sin(0.7)], [math.sin(0.7), math.cos(0.7)]], dtype=torch.float64)
    g = torch.tensor([[4.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    gr = (rot @ g @ rot.T)[None]
    assert float(area_shear_density(gr, (rot @ g0[0] @ rot.T)[None], 0.1, 0.2)) == pytest.approx(
        float(area_shear_density(g[None], g0, 0.1, 0.2)), rel=1e-12)
    thin = torch.tensor([[[1.0, 0.0], [0.0, 1e-12]]], dtype=torch.float64)  # collapsing: grows without bound
    assert float(area_shear_density(thin, eye, 0.0, 0.01)) > 100.0


def test_area_shear_density_gradcheck():
    g0 = torch.tensor([[[2.0, 0.5], [0.5, 1.0]], [[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    a = torch.tensor([[[1.3, 0.2], [0.1, 0.8]], [[2.0, -0.4], [0.3, 0.5]]], dtype=torch.float64, requires_grad=True)

    def density(a):
        return area_shear_density(a @ a.transpose(-1, -2) + 0.1 * torch.eye(2, dtype=torch.float64), g0, 0.15, 0.3)

    assert torch.autograd.gradcheck(density, (a,))


def test_mesh_regularity_of_a_sheet_stretched_in_y():
    """r = (s1, c s2, 0) on the flat reference: g = diag(1, c^2), E = mu/2 (c^2 + 1/c^2 - 2) L1 L2."""
    ref = Membrane(9, 9, L, L, q=2)
    with torch.no_grad():
        term = MeshRegularity(0.01, ref())
        assert float(term(ref())) == pytest.approx(0.0, abs=1e-9)
        for c in (0.6, 1.3, 2.0):
            x = ref.control_points.detach().clone()
            x[..., 1] *= c  # linear precision: the surface is exactly (s1, c s2, 0)
            value = float(term(Membrane(9, 9, L, L, q=2, control_points=x)()))
            assert value == pytest.approx(0.5 * 0.01 * (c**2 + 1 / c**2 - 2) * L * L, rel=1e-10)


def test_mesh_regularity_gradcheck():
    m = small_membrane()
    with torch.no_grad():
        term = MeshRegularity(0.01, Membrane(9, 9, L, L, q=2)())
    assert gradcheck_energy(m, lambda mem: term(mem()))


# ---------------------------------------------------------------------- conformal regularity
def test_conformal_distortion_density_by_hand():
    """g0^-1 g = diag(l1, l2): (l1 + l2)/sqrt(l1 l2) - 2; zero for every g = c g0 (a change of area alone)."""
    g0 = torch.tensor([[[2.0, 0.5], [0.5, 1.0]]], dtype=torch.float64)
    for c in (0.3, 1.0, 4.0):
        assert float(conformal_distortion_density(c * g0, g0)) == pytest.approx(0.0, abs=1e-13)
    eye = torch.eye(2, dtype=torch.float64)[None]
    for l1, l2 in ((4.0, 1.0), (9.0, 0.25), (1.1, 0.9)):
        g = torch.tensor([[[l1, 0.0], [0.0, l2]]], dtype=torch.float64)
        expected = (l1 + l2) / math.sqrt(l1 * l2) - 2
        assert float(conformal_distortion_density(g, eye)) == pytest.approx(expected, rel=1e-12)
        # the shear term of the re-parametrizer's area density, with the area term switched off
        assert float(area_shear_density(g, eye, 0.5 * math.log(l1 * l2), 1.0)) == pytest.approx(expected, rel=1e-12)
    thin = torch.tensor([[[1.0, 0.0], [0.0, 1e-12]]], dtype=torch.float64)  # collapsing: grows without bound
    assert float(conformal_distortion_density(thin, eye)) > 1e5


def test_conformal_regularity_of_a_sheet_stretched_in_y():
    """r = (s1, c s2, 0): l = (1, c^2), E = mu/2 (c + 1/c - 2) L1 L2, a quarter of the mesh regularity's
    mu/2 (c^2 + 1/c^2 - 2) L1 L2 to second order in c - 1."""
    ref = Membrane(9, 9, L, L, q=2)
    with torch.no_grad():
        term = ConformalRegularity(0.01, ref())
        mesh = MeshRegularity(0.01, ref())
        assert float(term(ref())) == pytest.approx(0.0, abs=1e-9)
        for c in (0.6, 1.01, 2.0):
            x = ref.control_points.detach().clone()
            x[..., 1] *= c  # linear precision: the surface is exactly (s1, c s2, 0)
            stretched = Membrane(9, 9, L, L, q=2, control_points=x)()
            assert float(term(stretched)) == pytest.approx(0.5 * 0.01 * (c + 1 / c - 2) * L * L, rel=1e-10)
        assert float(term(stretched)) < float(mesh(stretched))
        x = ref.control_points.detach().clone()
        x[..., 1] *= 1.01
        small = Membrane(9, 9, L, L, q=2, control_points=x)()
        assert float(term(small)) / float(mesh(small)) == pytest.approx(0.25, rel=0.02)


def test_conformal_regularity_gradcheck():
    m = small_membrane()
    with torch.no_grad():
        term = ConformalRegularity(0.01, Membrane(9, 9, L, L, q=2)())
    assert gradcheck_energy(m, lambda mem: term(mem()))


# ---------------------------------------------------------------------- re-parametrization
def exact_cylinder(s: torch.Tensor, radius: float) -> "Geometry":
    """Geometry of r = (s1, R cos(s2/R), R sin(s2/R)) with exact derivatives."""
    phi = s[:, 1] / radius
    zero, one = torch.zeros_like(phi), torch.ones_like(phi)
    r = torch.stack([s[:, 0], radius * torch.cos(phi), radius * torch.sin(phi)], -1)
    r1 = torch.stack([one, zero, zero], -1)
    r2 = torch.stack([zero, -torch.sin(phi), torch.cos(phi)], -1)
    r22 = torch.stack([zero, -torch.cos(phi), -torch.sin(phi)], -1) / radius
    z3 = torch.zeros_like(r)
    return geometry_from_derivatives((r, r1, r2, z3, z3, r22), s, torch.ones_like(phi))


def test_surface_offset_is_second_order_exact_on_a_cylinder():
    """Points slid along the cylinder by delta are on it: e = O(delta^3), while d . n = O(delta^2)."""
    radius = 50.0
    s = torch.tensor([[10.0, 20.0], [30.0, 60.0], [5.0, 100.0]], dtype=torch.float64)
    old = exact_cylinder(s, radius)
    for delta in (1.0, 4.0):
        moved = exact_cylinder(s + torch.tensor([0.3 * delta, delta], dtype=torch.float64), radius).points
        e = surface_offset(moved, old).abs().max()
        first_order = ((moved - old.points) * old.normals).sum(-1).abs().max()
        assert float(first_order) == pytest.approx(delta**2 / (2 * radius), rel=0.05)
        assert float(e) < 0.02 * float(first_order)
    off = old.points + 0.7 * old.normals  # a move off the surface is measured exactly
    assert torch.allclose(surface_offset(off, old), torch.full((3,), 0.7, dtype=torch.float64))


def test_reparametrizer_regularizes_and_keeps_the_shape():
    """A cylinder patch with a distorted parametrization gets more regular and stays on the cylinder."""
    cyl = CylinderPatch(L1=L, radius=200.0, L2=400.0)
    regular = Membrane.fit(cyl.fn, 9, 13, L, cyl.L2, q=2)
    amp = 25.0

    def distorted(s1, s2):
        return cyl.fn(s1, s2 + amp * torch.sin(math.pi * s2 / cyl.L2) ** 2 * torch.sin(2 * math.pi * s2 / cyl.L2))

    m = Membrane.fit(distorted, 9, 13, L, cyl.L2, q=2)
    with torch.no_grad():
        rp = Reparametrizer(regular(), max_iter=30)
        before = float(rp.regularity(m(second_order=False)))
        line_before = m.boundary().geometry.points.clone()
    result = rp.step(m)
    with torch.no_grad():
        after = float(rp.regularity(m(second_order=False)))
        pts = m(second_order=False).points
        radial = torch.linalg.vector_norm(pts[:, 1:], dim=-1)
        line_after = m.boundary().geometry.points
    assert result.regularity == pytest.approx(after, rel=1e-9)
    assert after < 0.5 * before
    assert float((radial - cyl.radius).abs().max()) < 0.2  # nm: still on the cylinder (fit error about 0.05)
    assert float((line_after - line_before).abs().max()) < 0.05  # nm: the boundary line is held


def test_the_line_move_is_the_change_of_the_boundary_samples():
    """line_move (the re-parametrization's boundary term) against the boundary geometry evaluated twice."""
    m = perturbed_membrane(7, 9, amplitude=4.0, seed=3)
    with torch.no_grad():
        before = m.boundary().geometry
        y_old = m.periodic_part().clone()
        m.control_points.add_(torch.randn(m.control_points.shape, dtype=m.control_points.dtype,
                                          generator=torch.Generator().manual_seed(4)))
        after = m.boundary().geometry.points
        moved = line_move(m.point_basis(before.params), m.periodic_part(), y_old)
    expected = after - before.points
    assert float(expected.abs().max()) > 0.1
    assert torch.allclose(moved, expected, rtol=0, atol=1e-12 * float(before.points.abs().max()))


def test_area_target_spreads_the_area_and_keeps_the_shape():
    """Area bunched in the middle of a cylinder patch: three steps of the area target even it out, on the cylinder."""
    cyl = CylinderPatch(L1=L, radius=200.0, L2=400.0)
    with torch.no_grad():
        ref = Membrane.fit(cyl.fn, 9, 13, L, cyl.L2, q=2)(second_order=False)

    def bunched(s1, s2):
        return cyl.fn(s1, s2 + 60.0 * torch.sin(2 * math.pi * s2 / cyl.L2) * (s2 / cyl.L2))

    def spread(m):
        with torch.no_grad():
            geo = m(second_order=False)
            j = geo.area_element / ref.area_element  # sqrt(a)/sqrt(a0)
            return float(j.max() / j.min()), geo

    m = Membrane.fit(bunched, 9, 13, L, cyl.L2, q=2)
    before, _ = spread(m)
    with torch.no_grad():
        rp = Reparametrizer(ref, max_iter=30, target="area")
    for _ in range(3):
        rp.step(m)
    after, geo = spread(m)
    radial = torch.linalg.vector_norm(geo.points[:, 1:], dim=-1)
    assert before > 4.0 and after < 1.1
    assert float((radial - cyl.radius).abs().max()) < 0.2  # nm: still on the cylinder (fit error about 0.05)


def test_uniform_growth_costs_only_its_shear_under_the_area_target():
    """A flat sheet stretched by c in y (J = A/A0 = c everywhere): the area term is 0, the shear c + 1/c - 2.

    Integrated over d sigma_0 = L^2: shear (c + 1/c - 2) L^2 with the default mean ln(A/A0),
    and (ln c)^2 L^2 more against the start's mean ln 1 = 0.
    """
    ref = Membrane(9, 9, L, L, q=2)
    with torch.no_grad():
        rp = Reparametrizer(ref(), target="area", shear=0.3)
        for c in (0.7, 1.4):
            x = ref.control_points.detach().clone()
            x[..., 1] *= c  # linear precision: the surface is exactly (s1, c s2, 0)
            grown = Membrane(9, 9, L, L, q=2, control_points=x)()
            shear = 0.3 * (c + 1 / c - 2) * L * L
            assert float(rp.regularity(grown)) == pytest.approx(shear, rel=1e-10)
            assert float(rp.regularity(grown, log_mean=0.0)) == pytest.approx(shear + math.log(c) ** 2 * L * L,
                                                                                rel=1e-10)


def test_reparametrizer_rejects_bad_settings():
    with torch.no_grad():
        geo = Membrane(9, 9, L, L, q=2)()
    with pytest.raises(ValueError, match="fidelity"):
        Reparametrizer(geo, fidelity=-1.0)
    with pytest.raises(ValueError, match="max_iter"):
        Reparametrizer(geo, max_iter=0)
    with pytest.raises(ValueError, match="target"):
        Reparametrizer(geo, target="volume")
    with pytest.raises(ValueError, match="shear"):
        Reparametrizer(geo, target="area", shear=0.0)


# ---------------------------------------------------------------------- analysis
def test_surface_distances_of_a_shifted_sheet():
    from torchmembrane.simulation import analysis

    a = Membrane(9, 9, L, L, q=2)
    x = a.control_points.detach().clone()
    x[..., 2] += 5.0
    b = Membrane(9, 9, L, L, q=2, control_points=x)
    assert analysis.hausdorff_distance(a, a) == pytest.approx(0.0, abs=1e-12)
    assert analysis.hausdorff_distance(a, b) == pytest.approx(5.0, rel=1e-9)  # the same sample grid, 5 nm apart
    x = a.control_points.detach().clone()
    x[..., 0] += 0.37 * L  # slid along the periodic direction: the same surface
    spacing = L / 8 / 8  # cell size over q: samples lie this far apart in x
    assert analysis.hausdorff_distance(a, Membrane(9, 9, L, L, q=2, control_points=x), q=8) <= 0.5 * spacing + 1e-9
    assert analysis.tip_position(b, direction=(0.0, 0.0, 1.0)) == pytest.approx(5.0, rel=1e-9)
    assert analysis.control_point_change(a, b) == pytest.approx(5.0)


def test_point_to_plane_distances_of_a_lifted_ripple():
    """z = A sin(2 pi y / L) and the same sheet 2 nm higher: the distance of a point of one to the
    other is 2 n_z + O(delta^2 kappa) (n_z = 1/sqrt(1 + z'^2)); the nearest sample of a differently
    sampled surface is up to half a spacing off, the tangent plane there is not."""
    from torchmembrane.simulation import analysis

    def ripple(lift):
        return lambda s1, s2: torch.stack([s1, s2, 10.0 * torch.sin(2 * math.pi * s2 / L) + lift], -1)

    a = Membrane.fit(ripple(0.0), 9, 17, L, L, q=2)
    b = Membrane.fit(ripple(2.0), 17, 17, L, L, q=2)  # another grid: the samples do not line up
    slope = 10.0 * 2 * math.pi / L
    low, high = 2.0 / math.sqrt(1 + slope**2), 2.0  # n_z ranges over [1/sqrt(1 + z'^2_max), 1]
    plane = analysis.surface_distances(a, b, spacing=2.0, point_to_plane=True)
    assert plane.min() > low - 0.02 and plane.max() < high + 0.02
    point = analysis.surface_distances(a, b, spacing=2.0)
    assert point.max() > high + 0.1  # nearest-sample distances carry the sampling error
    assert analysis.samples_per_edge(a, 2.0) == math.ceil(L / 8 / 2.0)


def test_rupture_times_and_force_displacement_from_records():
    from torchmembrane.simulation import analysis

    records = [{"time": 0.0, "ruptures": [], "obstacle_positions": [[0, 1.0, 0]], "obstacle_forces": [2.0]},
               {"time": 0.1, "ruptures": [0], "obstacle_positions": [[0, 3.0, 0]], "obstacle_forces": [0.0]},
               {"time": 0.2, "ruptures": [], "obstacle_positions": [[0, 6.0, 0]], "obstacle_forces": [0.0]}]
    assert analysis.rupture_times(records) == {0: 0.1}
    t, disp, force = analysis.force_displacement(records)
    assert list(t) == [0.0, 0.1, 0.2] and list(disp) == [0.0, 2.0, 5.0] and list(force) == [2.0, 0.0, 0.0]


# ---------------------------------------------------------------------- per-obstacle rupture forces
def test_tether_limits_per_obstacle_by_hand():
    from torchmembrane.energies.contact import Tether

    d = torch.tensor([3.0, 3.0, 3.0], dtype=torch.float64)
    tethered = torch.tensor([True, True, True])
    term = Tether(1.0, 2.5, limits=torch.tensor([2.0, 4.0, 10.0]))
    # caps d_c = F_max / k = 2, 4, 10 nm: stretches 2, 3, 3 -> 0.5 (4 + 9 + 9)
    assert float(term(EnergyInputs(geometry=None, distances=d, tethered=tethered))) == pytest.approx(11.0)
    assert term.ruptured(d, tethered).tolist() == [True, False, False]
    assert term.breaking_distances(d).tolist() == [2.0, 4.0, 10.0]
    with pytest.raises(ValueError, match="limits"):
        Tether(1.0, 2.5, limits=torch.tensor([2.0, -1.0]))
    with pytest.raises(ValueError, match="limits for 3 obstacles"):
        term.ruptured(d[:2], tethered[:2])


def test_scene_obstacle_f_max_reaches_the_tether():
    from torchmembrane.simulation.build import build
    from torchmembrane.simulation.scene import Scene, SceneError

    base = {"name": "pins", "membrane": {"n1": 5, "n2": 5, "x_max": 100.0, "q": 1,
                                         "initial": {"shape": "flat", "L2": 100.0}},
            "effects": {"bending": {"mu_bend": 82.0}, "tether": {"mu_tether": 1.0, "f_max": 2.0}},
            "obstacles": [{"position": [50.0, 50.0, 1.0]}, {"position": [20.0, 50.0, 1.0], "f_max": 6.0}]}
    run = build(Scene.from_dict(base))
    term = run.problem.energy.terms["tether"]
    d = torch.zeros(2, dtype=torch.float64)
    assert term.f_max_of(d, run.obstacles.f_max).tolist() == [2.0, 6.0]  # NaN in obstacles.f_max: the scene's
    base["obstacles"][1]["f_max"] = -1.0
    with pytest.raises(SceneError, match=r"obstacles\[1\]\.f_max"):
        Scene.from_dict(base)


def test_the_two_by_two_closed_forms_equal_torch_linalg():
    """determinant, adjugate_trace, solve and quadratic_form against torch.linalg and einsum on random
    (non-symmetric) 2 x 2 batches."""
    from torchmembrane.geometry import two_by_two

    gen = torch.Generator().manual_seed(11)
    a = torch.randn(50, 2, 2, generator=gen, dtype=torch.float64) + 3 * torch.eye(2, dtype=torch.float64)
    b = torch.randn(50, 2, 2, generator=gen, dtype=torch.float64)
    rhs = torch.randn(50, 2, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(two_by_two.determinant(a), torch.linalg.det(a), rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(two_by_two.adjugate_trace(a, b),
                               torch.linalg.det(a) * torch.linalg.solve(a, b).diagonal(dim1=-2, dim2=-1).sum(-1),
                               rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(two_by_two.solve(a, rhs[:, 0], rhs[:, 1]), torch.linalg.solve(a, rhs),
                               rtol=1e-12, atol=1e-12)
    quadratic = torch.einsum("ni,nij,nj->n", rhs, a, rhs)  # a is not symmetric: both off-diagonal entries count
    torch.testing.assert_close(two_by_two.quadratic_form(a, rhs), quadratic, rtol=1e-13, atol=1e-13)
