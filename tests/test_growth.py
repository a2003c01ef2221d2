"""The coupled growth (filaments.growth): the dissipation potential of the force-velocity law, the
per-end elimination of the growth, its term's value, gradient and Hessian, and a coupled step."""
from __future__ import annotations

import copy
import math

import pytest
import torch

import torchmembrane as tm
from torchmembrane.filaments import ActinConfig, polymerization_rate
from torchmembrane.filaments import growth
from torchmembrane.filaments.growth import (ContactLaw, GrowthTerm, dissipation, dissipation_curvature,
                                            dissipation_slope, optimal_growth)
from torchmembrane.energies import EnergyInputs

CONFIG = ActinConfig()
DT = 0.1
LAW = ContactLaw(mu_push=1.0, mu_tether=1.0, f_max=2.0)
F64 = torch.float64


def test_the_dissipation_s_derivatives_are_its_slope_and_curvature():
    g = torch.linspace(0.5, 31.0, 40, dtype=F64).requires_grad_()
    c = torch.linspace(-0.8, 1.0, 40, dtype=F64)
    (slope,) = torch.autograd.grad(dissipation(g, c, DT, CONFIG).sum(), g, create_graph=True)
    assert torch.allclose(slope, dissipation_slope(g, c, DT, CONFIG), rtol=1e-11, atol=1e-12)
    (curv,) = torch.autograd.grad(slope.sum(), g)
    assert torch.allclose(curv, dissipation_curvature(g.detach(), DT, CONFIG), rtol=1e-10)
    assert bool((curv > 0).all())  # convex


def test_the_optimal_growth_is_backward_euler_at_the_force_of_the_grown_end():
    # the last end is stalled deep inside (d = -30 nm, 60 pN): g ~ 1e-104 nm, which a bisection in g left at 1e-17
    d = torch.tensor([0.0, 3.0, -1.0, 2.5, 50.0, 0.5, -30.0], dtype=F64)
    c = torch.tensor([1.0, 0.7, 1.0, 1.0, 1.0, -0.4, 1.0], dtype=F64)
    tethered = torch.tensor([False, False, False, True, False, False, False])
    g, _ = optimal_growth(LAW, d, tethered, c, DT, CONFIG)
    l = CONFIG.monomer_length
    force = LAW.force(d - c * g, tethered)
    rate = polymerization_rate(force, l * c, CONFIG.k_p_max, CONFIG.gamma, CONFIG.f_stall, CONFIG.kT)
    assert torch.allclose(g / DT, l * rate, rtol=1e-9, atol=0.0)  # atol 0: the stalled end too
    free = DT * l * CONFIG.k_p_max
    assert float(g[0]) < 0.1 * free and 0.5 * CONFIG.f_stall < float(force[0]) < 1.5 * CONFIG.f_stall  # stalled
    assert float(g[4]) == pytest.approx(free * 0.9707, rel=1e-4)  # far: the free growth, F = 0


def _random_ends(m: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    span = DT * CONFIG.monomer_length * CONFIG.k_p_max
    d = 15.0 * torch.randn(m, generator=gen, dtype=F64)
    c = 1.6 * torch.rand(m, generator=gen, dtype=F64) - 0.6  # some ends point away from the membrane
    tethered = torch.rand(m, generator=gen) < 0.6
    base = span * torch.rand(m, generator=gen, dtype=F64) * (torch.rand(m, generator=gen) < 0.5)
    return d, c, tethered, base


@pytest.mark.parametrize("mu_push", [1.0, 1000.0])
def test_the_optimal_growth_is_the_global_minimum_of_a_grid_search_within_twenty_iterations(monkeypatch, mu_push):
    # random ends, many tethered near their cap, where phi(x) = e(d - c x) + Psi(base + x) can have a minimum on
    # either side of the cap's jump; twenty iterations at most (a bisection of the bracket takes 50 to 1e-12)
    monkeypatch.setattr(growth, "NEWTON_ITERATIONS", 20)
    law = ContactLaw(mu_push=mu_push, mu_tether=1.0, f_max=2.0)
    d, c, tethered, base = _random_ends(400, seed=3)
    x, _ = optimal_growth(law, d, tethered, c, DT, CONFIG, base)
    span = DT * CONFIG.monomer_length * CONFIG.k_p_max
    g = torch.linspace(0.0, span, 100001, dtype=F64)[1:-1, None]  # (G, 1) total growths
    grid = (law.energy(d - c * (g - base), tethered.expand(g.shape[0], -1)) + dissipation(g, c, DT, CONFIG)).min(0)
    found = law.energy(d - c * x, tethered) + dissipation(base + x, c, DT, CONFIG)
    assert float((found - grid.values).max()) <= 1e-9  # no grid point lower


def test_of_two_balancing_growths_the_lower_minimum_is_taken():
    # a tethered end pointing away (c < 0) within the tether's range: growth pulls it to the cap, where the
    # tether lets go (F jumps down by |c| F_max); phi has a minimum on either side (found by a bisection's
    # order among them before), and the lower one is taken
    law = ContactLaw(mu_push=1.0, mu_tether=1.0, f_max=2.0)
    d, c = torch.tensor([0.9515310770048062], dtype=F64), torch.tensor([-0.39907440989384646], dtype=F64)
    tethered = torch.tensor([True])
    span = DT * CONFIG.monomer_length * CONFIG.k_p_max
    g = torch.linspace(0.0, span, 400001, dtype=F64)[1:-1, None]
    slope = (dissipation_slope(g, c, DT, CONFIG) - c * law.slope(d - c * g, tethered))[:, 0]
    ups = torch.nonzero((slope[:-1] < 0) & (slope[1:] >= 0))[:, 0]
    assert ups.numel() == 2  # two local minima
    phi = lambda growth_: law.energy(d - c * growth_, tethered) + dissipation(growth_, c, DT, CONFIG)
    minima = g[ups, 0]
    best = minima[torch.argmin(phi(minima[:, None])[:, 0])]
    x, _ = optimal_growth(law, d, tethered, c, DT, CONFIG)
    assert float(x[0]) == pytest.approx(float(best), abs=2 * span / 400000)


def _set(term, cosine, coupled):
    m = cosine.shape[0]
    term.set_step(torch.zeros(m, 3, dtype=F64), torch.tensor([0.0, 1.0, 0.0], dtype=F64).expand(m, 3), coupled,
                  cosine, DT)


def test_the_term_is_the_minimum_over_the_growth_found_by_a_grid_search():
    d = torch.tensor([0.3, -0.5, 1.5, 4.0], dtype=F64)
    c = torch.tensor([0.9, 1.0, 0.6, 1.0], dtype=F64)
    tethered = torch.tensor([False, False, True, False])
    term = GrowthTerm(LAW, CONFIG)
    _set(term, c, torch.ones(4, dtype=torch.bool))
    value = term(EnergyInputs(geometry=None, distances=d, tethered=tethered))
    grid = torch.linspace(1e-9, DT * CONFIG.monomer_length * CONFIG.k_p_max - 1e-9, 400001, dtype=F64)[:, None]
    brute = (LAW.energy(d - c * grid, tethered.expand(grid.shape[0], 4)) + dissipation(grid, c, DT, CONFIG)
             - LAW.energy(d, tethered)).min(0).values.sum()
    assert float(value) == pytest.approx(float(brute), abs=1e-6)


def test_the_term_s_gradient_and_hessian_match_finite_differences_of_re_solved_growths():
    c = torch.tensor([0.9, 1.0, 0.6, 1.0, 0.8], dtype=F64)
    tethered = torch.tensor([False, False, True, True, False])
    term = GrowthTerm(LAW, CONFIG)
    _set(term, c, torch.tensor([True, True, True, True, False]))

    def energy(d):
        return term(EnergyInputs(geometry=None, distances=d, tethered=tethered))

    d = torch.tensor([0.4, -0.7, 1.2, 3.0, -0.5], dtype=F64, requires_grad=True)  # away from the kinks
    assert torch.autograd.gradcheck(energy, (d,), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradgradcheck(energy, (d,), eps=1e-6, atol=1e-6)
    (grad,) = torch.autograd.grad(energy(d), d)
    g, _ = optimal_growth(LAW, d.detach(), tethered, c, DT, CONFIG)
    # a growth b already taken: the term eliminates the rest, and its minimum over the total is the same,
    # E_b(d - c b) + e(d - c b) + Psi(b) = E_0(d) + e(d) summed over the coupled ends
    mask = term.coupled
    plain = float(energy(d).detach()) + float(LAW.energy(d.detach(), tethered)[mask].sum())
    term.base = torch.where(mask, 0.5 * g, 0.0)
    d_half = (d.detach() - c * term.base).requires_grad_()
    taken = float(energy(d_half).detach()) + float((LAW.energy(d_half.detach(), tethered)
                                           + dissipation(term.base, c, DT, CONFIG))[mask].sum())
    assert taken == pytest.approx(plain, abs=1e-9)
    assert torch.autograd.gradgradcheck(energy, (d_half,), eps=1e-6, atol=1e-6)
    term.base = torch.zeros_like(term.base)
    coupled = torch.tensor([True, True, True, True, False])
    expected = torch.where(coupled, LAW.slope(d.detach() - c * g, tethered) - LAW.slope(d.detach(), tethered), 0.0)
    assert torch.allclose(grad, expected, rtol=1e-10, atol=1e-12)  # envelope: e'(d - c g*) - e'(d)


def test_the_term_is_zero_once_the_growth_is_applied_and_refuses_a_stale_size():
    term = GrowthTerm(LAW, CONFIG)
    _set(term, torch.ones(3, dtype=F64), torch.ones(3, dtype=torch.bool))
    term.pending = False
    d = torch.zeros(3, dtype=F64)
    assert float(term(EnergyInputs(geometry=None, distances=d, tethered=torch.zeros(3, dtype=torch.bool)))) == 0.0
    term.pending = True
    with pytest.raises(ValueError, match="set for 3 ends but got 2"):
        term(EnergyInputs(geometry=None, distances=d[:2], tethered=torch.zeros(2, dtype=torch.bool)))


def _coupled_scene(**changes) -> dict:
    from test_lamellipodium import small

    data = small(count=60, t_end=0.3)
    data["filaments"]["growth"] = "coupled"
    data["filaments"].update(changes)
    return data


def test_a_coupled_step_grows_the_ends_by_their_growth_and_leaves_the_membrane_in_equilibrium():
    run = tm.build(tm.Scene.from_dict(_coupled_scene(k_br_max=0.0, p_cap=0.0, k_tether=0.0)))
    sim = tm.Simulation(run)
    sim.step()
    process = next(p for p in run.processes if p.name == "filaments")
    term = run.problem.energy.terms["growth"]
    before = process.filaments.ends.clone()
    record = sim.step()
    assert record.converged and not term.pending
    move = process.filaments.ends - before
    move[:, 0] = torch.remainder(move[:, 0] + 250.0, 500.0) - 250.0  # periodic in x (x_max = 500 nm)
    grown = torch.linalg.vector_norm(move, dim=-1)
    assert float(grown.max()) > 1.0 and float(grown.max()) < DT * CONFIG.monomer_length * CONFIG.k_p_max
    # the plain terms at the grown ends hold the membrane where the coupled solve left it
    sim.coordinates.rebase()
    run.problem.freeze()
    sim.coordinates.closure(run.problem.closure)
    tol = run.settings.grad_tol * tm.simulation.solver.force_scale(run.problem)
    assert float(sim.coordinates.parameter.grad.abs().max()) < 5 * tol
    # and no end sits deeper in the membrane than a stalled one
    d, _ = run.problem.contact_distances()
    assert float(d.min()) > -2.0


def test_a_coupled_run_resumes_bitwise():
    from test_lamellipodium import _states
    from test_resume import assert_same

    data = _coupled_scene(count=16)
    a, b = _states(data, 4), _states(data, 4, restart_at=2)
    assert_same(a.to_dict(), b.to_dict())


def test_an_end_that_has_grown_its_whole_step_keeps_a_finite_energy_and_gradient():
    # the state of a 17 x 33 lamellipodium run at t = 6 s (seed 0) that stopped on a NaN: an end pointing
    # away from the normal (c < 0) that had taken the step's whole growth dt v_max = 32.4 nm to a hair,
    # where base + x rounded past dt v_max and the entropy's logarithm was NaN
    span = DT * CONFIG.monomer_length * CONFIG.k_p_max
    d = torch.tensor([-20.836209836720084, -30.0, 1.0], dtype=F64)
    tethered = torch.tensor([False, False, True])
    c = torch.tensor([-0.2502421379017727, 1.0, 0.5], dtype=F64)
    base = torch.tensor([32.39999999331791, 5.3, 0.0], dtype=F64)
    x, slope = optimal_growth(LAW, d, tethered, c, DT, CONFIG, base)
    g = base + x
    assert bool(((g >= 0) & (g <= span)).all()) and bool(torch.isfinite(slope).all())
    assert g[0] == pytest.approx(span, abs=1e-8) and g[1] < 1e-12  # all the way, and stalled
    term = GrowthTerm(LAW, CONFIG)
    _set(term, c, torch.ones(3, dtype=torch.bool))
    term.base = base.clone()  # the growth taken so far (GrowthTerm.advance)
    dd = d.clone().requires_grad_(True)
    energy = term(EnergyInputs(geometry=None, distances=dd, tethered=tethered))
    (grad,) = torch.autograd.grad(energy, dd)
    assert math.isfinite(float(energy.detach())) and bool(torch.isfinite(grad).all())
    # away from the bounds the gradient is still the envelope's e'(d - c x*), less the plain terms' e'(d)
    envelope = LAW.slope(d[2:] - c[2:] * x[2:], tethered[2:]) - LAW.slope(d[2:], tethered[2:])
    assert float(grad[2]) == pytest.approx(float(envelope), rel=1e-9)
