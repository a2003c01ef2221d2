"""Bending and area terms: gradients, exact values, invariances, composition, bad input."""
import pytest
import torch

import torchmembrane as tm
from torchmembrane.energies import AreaGlobal, AreaLocal, Bending, EnergyInputs, EnergySum, Tension
from torchmembrane.surfaces import CylinderPatch, Hairpin, SinusoidalSheet
from torchmembrane.testing import gradcheck_energy, perturbed_membrane, rigidly_moved


@pytest.mark.parametrize(
    "term",
    [Bending(3.0), AreaGlobal(1e-3, 9000.0), AreaLocal(1e-3, reference=1.0, alpha=0.98, beta=1.02), Tension(0.02)],
    ids=["bending", "area_global", "area_local", "tension"],
)
def test_gradcheck(term):
    mem = perturbed_membrane(5, 5, amplitude=4.0, seed=7, q=2)
    # the local-area bounds are active somewhere (otherwise its gradcheck would be trivial)
    if isinstance(term, AreaLocal):
        sa = mem().area_element
        assert ((sa < 0.98) | (sa > 1.02)).any()
    assert gradcheck_energy(mem, lambda m: term(m()))


def test_bending_of_the_cylinder_converges_to_the_exact_value():
    cyl = CylinderPatch()
    errors = []
    for n2 in (17, 33):
        mem = tm.Membrane.fit(cyl.fn, 9, n2, cyl.L1, cyl.L2, rule="gauss", order=4, q=1)
        errors.append(abs(Bending(mu_bend=2.5)(mem()).item() / (2 * 2.5 * cyl.willmore) - 1))
    assert errors[1] < 3e-5
    # third order (8 per halving of h): the surface is curved up to the free edges s2 = 0, L2,
    # where the L2 fit loses an order; the quadrature itself is converged (order 4 = order 6)
    assert errors[0] / errors[1] > 6


def test_bending_of_the_hairpin_is_close_to_exact():
    hp = Hairpin()
    mem = tm.Membrane.fit(hp.fn, 9, 65, hp.L1, hp.L2, rule="gauss", order=5, q=1)
    value = Bending(mu_bend=1.0)(mem()).item()
    assert abs(value / (2 * hp.willmore) - 1) < 1e-5


def test_bending_is_invariant_under_rigid_motion():
    mem = perturbed_membrane(7, 6, amplitude=6.0, seed=8, q=2)
    moved = rigidly_moved(mem, angle=0.7, shift=[13.0, -40.0, 25.0])
    torch.testing.assert_close(Bending(1.0)(moved()), Bending(1.0)(mem()))
    torch.testing.assert_close(moved.area(), mem.area())


def test_bending_scales_as_one_over_length():
    """int H^2 d sigma is scale invariant in 2D: scaling all lengths by c keeps it."""
    sheet = SinusoidalSheet()
    small = SinusoidalSheet(L1=500.0, L2=500.0, amplitude=50.0)
    a = Bending(1.0)(tm.Membrane.fit(sheet.fn, 17, 17, 1000.0, 1000.0, rule="radon7", q=1)())
    b = Bending(1.0)(tm.Membrane.fit(small.fn, 17, 17, 500.0, 500.0, rule="radon7", q=1)())
    torch.testing.assert_close(a, b)


def test_area_penalties_hand_derived():
    # stretch the flat sheet by 3 in y: sqrt(a) = 3 everywhere, area 3 L1 L2
    mem = tm.Membrane(6, 5, 200.0, 100.0)
    with torch.no_grad():
        mem.control_points[..., 1] *= 3.0
    geo = mem()
    area = 3 * 200.0 * 100.0
    torch.testing.assert_close(AreaGlobal(2e-3, 20000.0)(geo), torch.tensor(2e-3 * (area - 20000.0) ** 2, dtype=torch.float64))
    # beta = 2: ((3 - 2)_+)^2 = 1 integrated over the area
    torch.testing.assert_close(AreaLocal(0.5, reference=1.0, alpha=0.5, beta=2.0)(geo), torch.tensor(0.5 * area, dtype=torch.float64))
    # inside the bounds the term vanishes
    assert AreaLocal(0.5, reference=1.0, alpha=0.5, beta=4.0)(geo).item() == 0.0
    # a reference that varies in s: sqrt(a0) = 6 for s2 < 50 (alpha = 0.6: (3 - 3.6)^2 there), 1 elsewhere
    ref = torch.where(geo.params[:, 1] < 50.0, 6.0, 1.0).double()
    value = AreaLocal(1.0, reference=ref, alpha=0.6, beta=4.0)(geo)
    torch.testing.assert_close(value, torch.tensor(0.36 * area / 2, dtype=torch.float64))


def test_tension_is_sigma_times_the_exact_area():
    """sigma A on the hairpin (exact area: two flat strips and a half cylinder) and the stretched sheet."""
    hp = Hairpin()
    mem = tm.Membrane.fit(hp.fn, 9, 65, hp.L1, hp.L2, rule="gauss", order=5, q=1)
    exact = hp.L1 * (2 * hp.flat + hp.turn)  # the arc length of the profile is L2 = 2 flat + turn
    assert Tension(0.03)(mem()).item() == pytest.approx(0.03 * exact, rel=1e-6)
    sheet = tm.Membrane(6, 5, 200.0, 100.0)
    with torch.no_grad():
        sheet.control_points[..., 1] *= 3.0
    assert Tension(0.02)(sheet()).item() == pytest.approx(0.02 * 3 * 200.0 * 100.0, rel=1e-12)


def test_tension_pulls_the_free_edges_in_with_sigma_per_length():
    """On a flat sheet sigma int d sigma only changes where the edges move: dE/dX sums to +sigma L1
    in y over the control rows at s2 = L2 and to -sigma L1 over those at s2 = 0 (the box splines
    sum to one), and nothing in the interior or in x and z."""
    sigma, L1, L2 = 0.02, 200.0, 100.0
    sheet = tm.Membrane(9, 6, L1, L2)
    (grad,) = torch.autograd.grad(Tension(sigma)(sheet()), sheet.control_points)  # (n1 - 1, n2 + 2, 3)
    rows = grad.sum(0)  # (n2 + 2, 3)
    assert rows[-3:, 1].sum().item() == pytest.approx(sigma * L1, rel=1e-12)
    assert rows[:3, 1].sum().item() == pytest.approx(-sigma * L1, rel=1e-12)
    assert rows[3:-3].abs().max().item() < 1e-12
    assert grad[..., [0, 2]].abs().max().item() < 1e-12


def test_area_local_from_geometry_is_zero_at_the_reference():
    mem = perturbed_membrane(5, 5, amplitude=4.0)
    geo = mem()
    assert AreaLocal.from_geometry(geo, 1e-3)(geo).item() == 0.0
    with pytest.raises(ValueError, match="reference has"):
        AreaLocal.from_geometry(geo, 1e-3)(tm.Membrane(4, 4, 10.0, 10.0)())


def test_energy_sum_returns_named_parts():
    mem = perturbed_membrane(5, 5, amplitude=4.0)
    geo = mem()
    total, parts = EnergySum(bending=Bending(2.0), area=AreaGlobal(1e-3, 10000.0))(EnergyInputs(geo))
    assert list(parts) == ["bending", "area"]
    torch.testing.assert_close(total, parts["bending"] + parts["area"])
    torch.testing.assert_close(parts["bending"], Bending(2.0)(geo))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Bending(-1.0), "mu_bend must be > 0"),
        (lambda: Bending(float("inf")), "mu_bend must be finite"),
        (lambda: AreaGlobal(0.0, 1.0), "mu_area must be > 0"),
        (lambda: AreaGlobal(1.0, -5.0), "target_area must be > 0"),
        (lambda: Tension(0.0), "sigma must be > 0"),
        (lambda: AreaLocal(1.0, alpha=1.2, beta=2.0), "alpha < 1 < beta"),
        (lambda: AreaLocal(1.0, reference=torch.tensor([1.0, -1.0])), "must be positive"),
        (lambda: EnergySum(), "at least one term"),
        (lambda: EnergySum(bad=3), "must be an nn.Module"),
        (lambda: Bending(1.0)("geometry"), "take a Geometry or EnergyInputs"),
    ],
)
def test_bad_input(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()
