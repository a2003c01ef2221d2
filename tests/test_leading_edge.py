"""The leading-edge penalties (paper section 5.1): values on surfaces where they are known, gradient
checks, the band's validation and the terms' place in the solver's exact Hessian."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.integrate
import torch
from torch.func import functional_call

import torchmembrane as tm
from torchmembrane.energies import EnergyInputs
from torchmembrane.energies.leading_edge import (EdgeBending, EdgeCurvature, EdgeSymmetry, Inextensibility,
                                                 line_key)
from torchmembrane.geometry.surface import geometry_from_derivatives
from torchmembrane.membrane import LineSamples
from torchmembrane.testing import gradcheck_energy, perturbed_membrane

R = 80.0  # nm, the radius of the half-cylinder
X_MAX = 200.0


def half_cylinder(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
    """r = (s1, R sin(s2/R), R cos(s2/R)), s2 in [0, pi R] the arc length; its outward normal points off the axis."""
    phi = s2 / R
    return torch.stack([s1, R * torch.sin(phi), R * torch.cos(phi)], -1)


def half_cylinder_geometry(n: int = 40) -> tm.Geometry:
    """The exact Geometry of the half-cylinder on a tensor grid of n x n points (weights: the area)."""
    t, w = np.polynomial.legendre.leggauss(n)
    s1 = torch.as_tensor((t + 1) / 2 * X_MAX)
    s2 = torch.as_tensor((t + 1) / 2 * math.pi * R)
    w2d = torch.as_tensor(np.outer(w * X_MAX / 2, w * math.pi * R / 2).reshape(-1))
    a, b = torch.meshgrid(s1, s2, indexing="ij")
    a, b = a.reshape(-1), b.reshape(-1)
    phi = b / R
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    r = torch.stack([a, R * torch.sin(phi), R * torch.cos(phi)], -1)
    r1 = torch.stack([one, zero, zero], -1)
    r2 = torch.stack([zero, torch.cos(phi), -torch.sin(phi)], -1)
    r22 = torch.stack([zero, -torch.sin(phi), -torch.cos(phi)], -1) / R
    zeros = torch.zeros_like(r)
    return geometry_from_derivatives((r, r1, r2, zeros, zeros, r22), torch.stack([a, b], -1), w2d)


def test_the_band_terms_vanish_on_a_half_cylinder_of_radius_one_over_kappa_bar():
    geo = half_cylinder_geometry()
    c, width = math.pi * R / 2, math.pi * R  # the whole half-cylinder is the band
    assert torch.allclose(geo.normals[:, 1:], geo.points[:, 1:] / R, atol=1e-12)  # out of the cell
    for term in (Inextensibility(1.0, c, width), EdgeBending(1e5, c, width, 1 / R), EdgeCurvature(1e3, c, width, 1 / R)):
        assert abs(float(term(geo))) < 1e-12 * term.mu * X_MAX * width
    # another kappa_bar: mu (1/R - kappa_bar)^2 times the band's area, for both curvature terms
    kappa = 1 / (2 * R)
    for term in (EdgeBending(1e5, c, width, kappa), EdgeCurvature(1e3, c, width, kappa)):
        assert float(term(geo)) == pytest.approx(term.mu * (1 / R - kappa) ** 2 * X_MAX * width, rel=1e-12)


def test_the_band_holds_only_the_points_within_half_its_width_of_the_centre():
    geo = half_cylinder_geometry()
    stretched = geometry_from_derivatives((geo.points, geo.r1, 2 * geo.r2, geo.r11, geo.r12, geo.r22), geo.params,
                                          torch.ones_like(geo.area_element))
    c, width = math.pi * R / 2, 60.0
    # |r_2|^2 = 4: the density is 9, and the weight sqrt(a) = 2 at each point with |s2 - c| <= 30
    inside = (geo.params[:, 1] - c).abs() <= width / 2
    expected = 2.0 * 9.0 * 2.0 * int(inside.sum())
    assert float(Inextensibility(2.0, c, width)(stretched)) == pytest.approx(expected, rel=1e-12)
    assert 0 < int(inside.sum()) < len(geo)


def wavy_line(amplitude: float, n: int = 64) -> LineSamples:
    """The line s2 = 0 of r = (s1, A cos(k s1), -s2), k = 2 pi / x_max, at n Gauss points per period."""
    t, w = np.polynomial.legendre.leggauss(n)
    s1 = torch.as_tensor((t + 1) / 2 * X_MAX)
    k = 2 * math.pi / X_MAX
    zero, one = torch.zeros_like(s1), torch.ones_like(s1)
    r = torch.stack([s1, amplitude * torch.cos(k * s1), zero], -1)
    r1 = torch.stack([one, -amplitude * k * torch.sin(k * s1), zero], -1)
    r2 = torch.stack([zero, zero, -one], -1)
    r11 = torch.stack([zero, -amplitude * k**2 * torch.cos(k * s1), zero], -1)
    speed = torch.linalg.vector_norm(r1, dim=-1)
    geo = geometry_from_derivatives((r, r1, r2, r11, torch.zeros_like(r), torch.zeros_like(r)),
                                    torch.stack([s1, zero], -1), torch.ones_like(s1))
    geo = dataclasses.replace(geo, weights=torch.as_tensor(w * X_MAX / 2) * speed)  # length weights, as Membrane.line
    return LineSamples(geometry=geo, tangent=r1 / speed[:, None], conormal=-r2)


def test_the_symmetry_penalty_of_a_wavy_edge_is_its_tangential_bending():
    """r_11 = (0, -A k^2 cos, 0) against n = (A k sin, 1, 0)/sqrt(1 + A^2 k^2 sin^2): computed with scipy.quad."""
    term = EdgeSymmetry(3.0, 0.0)
    assert float(term(EnergyInputs(geometry=None, extra={term.key: wavy_line(0.0)}))) == 0.0  # a straight edge
    A, k = 20.0, 2 * math.pi / X_MAX

    def density(s):
        c, s_ = math.cos(k * s), math.sin(k * s)
        return (A * k**2 * c) ** 2 * (A * k * s_) ** 2 / (1 + (A * k * s_) ** 2)

    expected = 3.0 * scipy.integrate.quad(density, 0, X_MAX, limit=200, epsabs=0, epsrel=1e-13)[0]
    value = float(term(EnergyInputs(geometry=None, extra={term.key: wavy_line(A)})))
    assert expected > 1e-6 and value == pytest.approx(expected, rel=1e-10)


def test_a_spline_half_cylinder_converges_to_zero_band_penalties():
    """Fitted box splines: the penalties fall with the grid spacing h at order >= 2."""
    values = []
    for n2 in (9, 17, 33):
        mem = tm.Membrane.fit(half_cylinder, 9, n2, X_MAX, math.pi * R, q=2)
        with torch.no_grad():
            geo = mem()
        c, width = math.pi * R / 2, math.pi * R / 2  # the middle half, away from the free edges
        values.append([float(t(geo)) for t in (Inextensibility(1.0, c, width), EdgeBending(1.0, c, width, 1 / R),
                                               EdgeCurvature(1.0, c, width, 1 / R))])
    values = np.array(values)
    rates = np.log2(values[:-1] / values[1:])
    assert (rates > 2).all(), rates


def band_membrane():
    mem = perturbed_membrane(5, 7, x_max=100.0, L2=120.0, amplitude=2.0, seed=3)
    return mem


@pytest.mark.parametrize("term", [Inextensibility(0.5, 60.0, 40.0), EdgeBending(1e2, 60.0, 40.0, 0.02),
                                  EdgeCurvature(1e1, 60.0, 40.0, 0.02)], ids=lambda t: type(t).__name__)
def test_the_band_terms_pass_gradcheck(term):
    assert gradcheck_energy(band_membrane(), lambda m: term(m()))


@pytest.mark.parametrize("term", [Inextensibility(0.5, 60.0, 40.0), EdgeBending(1e2, 60.0, 40.0, 0.02),
                                  EdgeCurvature(1e1, 60.0, 40.0, 0.02)], ids=lambda t: type(t).__name__)
def test_the_band_terms_closed_form_blocks_equal_autograd_through_the_geometry(term):
    from torchmembrane.optim.closed_form import invariant_blocks, invariant_derivatives, invariants
    from torchmembrane.optim.hessian import block_hessians

    mem = band_membrane()
    basis = mem.basis
    with torch.no_grad():
        full = mem._with_affine(mem.derivatives(), basis.params[:, 0])  # (6, N, 3)
    s, w = basis.params, basis.param_weights
    inside = term.support(s)
    assert 0 < int(inside.sum()) < s.shape[0]

    def through_geometry(d):
        return term(geometry_from_derivatives(d, s, w))

    q = invariants(full)
    value = (w * inside * term.invariant_density(q)).sum()
    assert torch.allclose(value, through_geometry(full), rtol=1e-13, atol=0)
    mask = inside.to(full.dtype)
    first, second = invariant_derivatives(lambda q: mask * term.invariant_density(q), q)
    mine = invariant_blocks(full, w, first, second)
    reference = block_hessians(through_geometry, full)
    assert float(reference[inside].abs().max()) > 0 and float(mine[~inside].abs().max()) == 0
    assert torch.allclose(mine, reference, rtol=0, atol=1e-11 * float(reference.abs().max()))


def test_the_symmetry_term_passes_gradcheck_on_its_line():
    term = EdgeSymmetry(10.0, 60.0)
    assert gradcheck_energy(band_membrane(), lambda m: term(EnergyInputs(geometry=None, extra={term.key: m.line(60.0)})))


def hairpin_scene(**leading_edge) -> tm.Scene:
    return tm.Scene.from_dict({
        "name": "edge", "membrane": {"n1": 7, "n2": 11, "x_max": 200.0, "q": 1, "rule": "radon7",
                                     "initial": {"shape": "hairpin", "flat": 60.0, "turn": 200.0, "tip_y": 0.0}},
        "effects": {"bending": {"mu_bend": 82.0}, "leading_edge": {"width": 150.0, "kappa_bar": 0.012, **leading_edge}},
        "time": {"dt": 0.1, "t_end": 0.1}, "solver": {"method": "newton"},
    })


def test_the_problem_gives_the_symmetry_term_its_line_and_the_hessian_its_band_blocks():
    run = tm.build(hairpin_scene(mu_sym=1e-9))
    problem = run.problem
    _, parts = problem()
    assert set(parts) >= {"le_inex", "le_bend", "le_curv", "le_sym"} and problem.counts["lines"] == 1
    assert float(parts["le_bend"].detach()) > 0  # the sin^2 turn is not a circle
    key = line_key(run.membrane.grid.L2 / 2)
    assert problem.requires >= {key}

    from torchmembrane.simulation.coordinates import ControlPointCoordinates

    coords = ControlPointCoordinates(problem.membrane)
    approx = problem.exact_hessian(coords.directions(), coords.reduction())
    mine = torch.tensor(approx.matrix.toarray())
    x0 = problem.membrane.control_points.detach().clone()

    def energy(flat):  # the energy without P_sym, which the Hessian leaves out
        total, parts = functional_call(problem, {"membrane.control_points": flat.reshape(x0.shape)}, ())
        return total - parts["le_sym"]

    reference = torch.autograd.functional.hessian(energy, x0.reshape(-1), vectorize=True)
    assert torch.allclose(mine, reference, rtol=0, atol=1e-9 * float(reference.abs().max()))


@pytest.mark.parametrize("fields, path, message", [
    ({"width": 400.0}, "effects.leading_edge.width", "must be smaller than the membrane's L2 = 320 nm"),
    ({"centre": 30.0}, "effects.leading_edge.centre", "outside [0, L2 = 320] nm"),
    ({"kappa_bar": -0.01}, "effects.leading_edge.kappa_bar", "must be > 0"),
    ({"mu_le_bend": float("nan")}, "effects.leading_edge.mu_le_bend", "finite"),
])
def test_a_band_that_does_not_fit_or_a_bad_weight_is_refused_by_name(fields, path, message):
    with pytest.raises(tm.SceneError) as err:
        hairpin_scene(**fields)
    assert err.value.path == path and message in str(err.value)


def test_the_local_area_reference_is_finer_at_the_front_and_coarser_at_the_rear():
    scene = hairpin_scene()
    data = scene.to_dict()
    data["effects"]["area_local"] = {"mu_area_local": 1e-7, "alpha": 0.5, "beta": 2.0, "a0_front": 0.5, "a0_rear": 2.0}
    run = tm.build(tm.Scene.from_dict(data))
    term = run.problem.energy.terms["area_local"]
    with torch.no_grad():
        geo = run.membrane()
    s2, L2 = geo.params[:, 1], run.membrane.grid.L2
    ratio = term.reference / geo.area_element
    expected = 2.0 - 1.5 * (1 + torch.cos(2 * math.pi * (s2 - L2 / 2) / L2)) / 2
    assert torch.allclose(ratio, expected, rtol=1e-12)
    assert float(ratio.min()) < 0.52 and float(ratio.max()) > 1.95  # front and rear are both sampled


def test_the_circular_hairpin_has_the_curvature_and_bending_of_a_half_circle():
    """profile = "circular": kappa = pi/turn in the turn, tip and flats where they belong, and
    2 int H^2 d sigma -> 2 L1 pi^2/(4 turn) as the grid is refined (the profile is only C^1)."""
    from torchmembrane.energies import Bending
    from torchmembrane.surfaces import Hairpin

    hp = Hairpin(L1=200.0, flat=100.0, turn=250.0, profile="circular")
    s2 = torch.tensor([50.0, 100.0 + 125.0, 400.0], dtype=torch.float64)
    assert torch.allclose(hp.curvature(s2), torch.tensor([0.0, math.pi / 250.0, 0.0], dtype=torch.float64))
    r = hp.fn(torch.zeros(3, dtype=torch.float64), torch.tensor([100.0, 225.0, 350.0], dtype=torch.float64))
    radius = 250.0 / math.pi
    assert torch.allclose(r[1] - (r[0] + r[2]) / 2, torch.tensor([0.0, radius, 0.0], dtype=torch.float64), atol=1e-9)
    assert float(torch.linalg.vector_norm(r[0] - r[2])) == pytest.approx(2 * radius, rel=1e-12)
    errors = []
    for n2 in (25, 49):
        mem = tm.Membrane.fit(hp.fn, 5, n2, hp.L1, hp.L2, rule="radon7", q=1)
        with torch.no_grad():
            errors.append(abs(float(Bending(1.0)(mem())) / (2 * hp.willmore) - 1))
    assert errors[1] < 0.6 * errors[0] and errors[1] < 0.02, errors
    with pytest.raises(ValueError, match="profile"):
        Hairpin(profile="square")


def test_the_scene_passes_the_hairpin_profile_and_the_newton_shift_on(monkeypatch):
    from torchmembrane.optim.preconditioner import HessianApproximation

    data = hairpin_scene().to_dict()
    assert "profile" not in data["membrane"]["initial"] and "newton_shift" not in data["solver"]
    data["membrane"]["initial"]["profile"] = "circular"
    data["solver"]["newton_shift"] = 1e-7
    scene = tm.Scene.from_dict(data)
    assert tm.Scene.from_dict(scene.to_dict()) == scene
    run = tm.build(scene)
    with torch.no_grad():
        geo = run.membrane()
    tip = geo.params[:, 1].sub(run.membrane.grid.L2 / 2).abs() < 30
    assert float(geo.k2[tip].mean()) == pytest.approx(math.pi / 200.0, rel=0.05)  # the smooth turn's tip: 2 pi/turn
    shifts = []
    original = HessianApproximation.factorize

    def spy(self, *args, **kwargs):
        shifts.append(kwargs.get("shift"))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(HessianApproximation, "factorize", spy)
    tm.Simulation(run, t_end=0.1).step()
    assert shifts and set(shifts) == {1e-7}
