"""Obstacles, Push, Tether, Pull, Volume, RearBoundary and EdgeHold: gradients, exact cases, bad input."""
import math

import numpy as np
import pytest
import torch

import torchmembrane as tm
from torchmembrane.energies import (
    Bending,
    EdgeHold,
    EnergyInputs,
    EnergySum,
    Pull,
    Push,
    RearBoundary,
    Tether,
    Volume,
    tether_energy,
    tether_force,
)
from torchmembrane.geometry.basis import point_basis
from torchmembrane.obstacles import Obstacles
from torchmembrane.simulation.problem import QuasistaticProblem
from torchmembrane.testing import gradcheck_energy, perturbed_membrane

X_MAX = 100.0


def _obstacles_at(mem, depths, seed=0):
    """Obstacles placed at signed grid distances ``depths`` below fine grid points (d = depth)."""
    with torch.no_grad():
        geo = mem()
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(geo), generator=gen)[: len(depths)]
    depths = torch.as_tensor(depths, dtype=torch.float64)
    return (geo.points[idx] - depths[:, None] * geo.normals[idx]).detach()


def _distance_inputs(points, tethered=None, method="grid"):
    def build(m):
        geo = m()
        return EnergyInputs(geometry=geo, distances=m.signed_distance(points, method=method, geometry=geo),
                            tethered=tethered)

    return build


# ---------------------------------------------------------------- Obstacles
def test_obstacles_follow_dtype_move_and_untether():
    obs = Obstacles(torch.zeros(4, 3, dtype=torch.float64), tethered=torch.tensor([True, True, False, True]))
    assert obs.points.dtype == torch.float64 and len(obs) == 4
    obs = obs.to(torch.float32)
    assert obs.points.dtype == torch.float32 and obs.tethered.dtype == torch.bool
    new = torch.arange(12, dtype=torch.float32).reshape(4, 3)
    obs.move_to(new)
    assert torch.equal(obs.points, new)
    new[0, 0] = 99.0  # a copy: the scene's tensor is not aliased
    assert obs.points[0, 0] == 0.0
    obs.untether(torch.tensor([True, False, False, False]))
    assert obs.tethered.tolist() == [False, True, False, True]
    assert set(obs.state_dict()) == {"points", "tethered", "ids", "f_max"}
    assert Obstacles([[1.0, 2.0, 3.0]]).points.dtype == torch.float64
    assert not Obstacles([[1.0, 2.0, 3.0]]).tethered.any()


def test_obstacles_change_in_number_and_keep_their_labels():
    obs = Obstacles(torch.zeros(2, 3), tethered=torch.tensor([True, False]), f_max=torch.tensor([float("nan"), 8.0]))
    assert obs.ids.tolist() == [0, 1]
    obs.append(torch.ones(2, 3), tethered=torch.tensor([False, True]))
    assert len(obs) == 4 and obs.ids.tolist() == [0, 1, 2, 3] and obs.tethered.tolist() == [True, False, False, True]
    assert torch.isnan(obs.f_max[[0, 2, 3]]).all() and obs.f_max[1] == 8.0
    saved = obs.state()
    keep = torch.tensor([False, True, False, True])
    obs.replace(obs.points[keep], obs.tethered[keep], ids=obs.ids[keep], f_max=obs.f_max[keep])
    assert obs.ids.tolist() == [1, 3] and obs.points.shape == (2, 3)
    obs.append(torch.full((1, 3), 2.0))
    assert obs.ids.tolist() == [1, 3, 4]  # a new label, never one in use
    obs.load_state(saved)  # any M
    assert obs.ids.tolist() == [0, 1, 2, 3] and torch.equal(obs.points, saved["points"])
    with pytest.raises(ValueError, match=r"ids must have shape \(1,\)"):
        obs.replace(torch.zeros(1, 3), ids=torch.tensor([0, 1]))


def test_tether_takes_per_obstacle_rupture_forces_where_given():
    term = Tether(mu_tether=1.0, f_max=2.0)
    d = torch.tensor([1.5, 1.5, 3.0], dtype=torch.float64)
    limits = torch.tensor([float("nan"), 1.0, 4.0], dtype=torch.float64)
    assert term.f_max_of(d, limits).tolist() == [2.0, 1.0, 4.0]
    assert term.ruptured(d, torch.ones(3, dtype=torch.bool), limits).tolist() == [False, True, False]
    assert term.ruptured(d, torch.ones(3, dtype=torch.bool)).tolist() == [False, False, True]


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda: Obstacles(torch.tensor([[0.0, float("nan"), 0.0]])), ValueError, "points contains NaN"),
        (lambda: Obstacles(torch.tensor([[0.0, float("inf"), 0.0]])), ValueError, "points contains NaN or infinite"),
        (lambda: Obstacles(torch.zeros(3, 2)), ValueError, r"points must have shape \(\*, 3\)"),
        (lambda: Obstacles(torch.zeros(3, 3, dtype=torch.int64)), TypeError, "points must have a floating-point dtype"),
        (lambda: Obstacles(torch.zeros(3, 3), tethered=torch.ones(2, dtype=torch.bool)), ValueError, "tethered must have shape"),
        (lambda: Obstacles(torch.zeros(3, 3), tethered=torch.ones(3)), TypeError, "tethered must be a bool mask"),
        (lambda: Obstacles(torch.zeros(3, 3)).move_to(torch.zeros(4, 3)), ValueError, r"points must have shape \(3, 3\)"),
        (lambda: Obstacles(torch.zeros(3, 3)).move_to(torch.zeros(3, 3, dtype=torch.float64)), TypeError, "points has dtype"),
        (lambda: Obstacles(torch.zeros(3, 3)).move_to(torch.full((3, 3), float("nan"))), ValueError, "points contains NaN"),
        (lambda: Obstacles(torch.zeros(3, 3)).untether(torch.ones(4, dtype=torch.bool)), ValueError, "mask must have shape"),
    ],
)
def test_bad_obstacles_name_the_argument(call, error, match):
    with pytest.raises(error, match=match):
        call()


# ---------------------------------------------------------------- Push and Tether
def test_push_counts_only_obstacles_outside_the_cell():
    mem = tm.Membrane(5, 5, X_MAX, 100.0, q=2)
    pts = torch.tensor([[10.0, 20.0, 2.0], [30.0, 40.0, -5.0], [50.0, 60.0, 0.5]], dtype=torch.float64)
    inputs = _distance_inputs(pts)(mem)
    torch.testing.assert_close(inputs.distances, torch.tensor([-2.0, 5.0, -0.5], dtype=torch.float64))
    assert Push(3.0)(inputs).item() == pytest.approx(3.0 * (4.0 + 0.25))


def test_tether_law_is_continuous_at_rupture_with_force_f_max_there():
    k, f_max = 2.0, 5.0
    d_c = Tether(k, f_max).breaking_distance
    assert d_c == pytest.approx(2.5)
    d = torch.tensor([-1.0, 0.0, 1.0, d_c - 1e-9, d_c, d_c + 1e-9, 10.0], dtype=torch.float64, requires_grad=True)
    energy = tether_energy(d, k, f_max)
    cap = f_max**2 / (2 * k)
    torch.testing.assert_close(energy, torch.tensor([0.0, 0.0, 1.0, cap, cap, cap, cap], dtype=torch.float64), atol=1e-8, rtol=0)
    (grad,) = torch.autograd.grad(energy.sum(), d)
    # the restoring force -dE/d(-d) is k d up to F_max, then zero: the tether is broken
    torch.testing.assert_close(grad[:4], torch.tensor([0.0, 0.0, k, f_max], dtype=torch.float64), atol=1e-8, rtol=0)
    assert grad[5:].abs().max() == 0
    assert tether_force(torch.tensor(d_c), k).item() == pytest.approx(f_max)


def test_tether_acts_on_tethered_obstacles_and_reports_forces_and_ruptures():
    mem = tm.Membrane(5, 5, X_MAX, 100.0, q=2)
    pts = torch.tensor([[10.0, 20.0, -1.0], [30.0, 40.0, -4.0], [50.0, 60.0, 1.0], [70.0, 80.0, -2.0]], dtype=torch.float64)
    tethered = torch.tensor([True, True, True, False])
    inputs = _distance_inputs(pts, tethered)(mem)
    term = Tether(mu_tether=1.5, f_max=3.0)  # d_c = 2 nm
    # d = 1 (spring), 4 (broken: capped at F_max^2 / 2k = 3), -1 (outside: no stretch), untethered
    assert term(inputs).item() == pytest.approx(0.75 + 3.0)
    torch.testing.assert_close(term.force(inputs.distances, tethered), torch.tensor([1.5, 6.0, 0.0, 0.0], dtype=torch.float64))
    assert term.ruptured(inputs.distances, tethered).tolist() == [False, True, False, False]


def test_gradcheck_push_with_obstacles_on_both_sides():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=1, q=2)
    pts = _obstacles_at(mem, [-2.0, -0.5, 1.0, 3.0], seed=1)
    assert gradcheck_energy(mem, lambda m: Push(2.0)(_distance_inputs(pts)(m)))


@pytest.mark.parametrize("side", [-1, 1], ids=["spring", "broken"])
def test_gradcheck_tether_on_both_sides_of_the_breaking_distance(side):
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=2, q=2)
    pts = _obstacles_at(mem, [1.0, 2.0, 3.0], seed=2)
    d = mem.signed_distance(pts).detach()
    mu = 1.5
    f_max = mu * float(d[1]) * (1 - 0.02 * side)  # obstacle 1 just below or just beyond d_c
    term = Tether(mu, f_max)
    tethered = torch.tensor([True, True, False])
    assert bool(term.ruptured(d, tethered)[1]) == (side == 1)
    assert gradcheck_energy(mem, lambda m: term(_distance_inputs(pts, tethered)(m)))


def test_gradcheck_tether_with_the_exact_distance():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=3, q=2)
    pts = _obstacles_at(mem, [0.5, 1.5], seed=3)
    term = Tether(2.0, 4.0)
    assert gradcheck_energy(mem, lambda m: term(_distance_inputs(pts, torch.tensor([True, True]), method="exact")(m)))


# ---------------------------------------------------------------- Pull and Volume
def _frozen(mem):
    with torch.no_grad():
        return mem(), mem.boundary()


def test_volume_gradient_on_the_flat_sheet_is_the_pressure_times_the_basis():
    mem = tm.Membrane(5, 5, X_MAX, 80.0, q=2)
    frozen, _ = _frozen(mem)
    mu_vol = 0.3
    energy = Volume(mu_vol)(EnergyInputs(geometry=mem(), frozen_geometry=frozen))
    (grad,) = torch.autograd.grad(energy, mem.control_points)
    values = torch.as_tensor(mem.sparse_matrix()[: mem.num_points].toarray())  # (N, C) basis values
    want = mu_vol * values.T @ (frozen.weights[:, None] * frozen.normals)  # sum_i w_i n_i phi_j(s_i)
    torch.testing.assert_close(grad.reshape(-1, 3), want, rtol=1e-12, atol=1e-12)
    # the force -dE/dX points into the cell (-z) and adds up to pressure x area
    assert (grad[..., :2].abs().max() < 1e-12) and (grad[..., 2] > 0).all()
    assert grad[..., 2].sum().item() == pytest.approx(mu_vol * X_MAX * 80.0, rel=1e-12)


def test_pull_gradient_on_the_flat_sheet_is_the_tension_along_the_conormal():
    mem = tm.Membrane(5, 5, X_MAX, 80.0, q=2)
    _, frozen = _frozen(mem)
    mu_pull = 0.7
    energy = Pull(mu_pull)(EnergyInputs(geometry=mem(), boundary=mem.boundary(), frozen_boundary=frozen))
    (grad,) = torch.autograd.grad(energy, mem.control_points)
    index, phi = point_basis(mem.grid, frozen.geometry.params.numpy())
    values = np.zeros((len(frozen.points), mem.grid.num_control))
    np.add.at(values, (np.arange(len(frozen.points))[:, None], index), phi[0])
    want = mu_pull * torch.as_tensor(values).T @ (frozen.weights[:, None] * frozen.conormal)
    torch.testing.assert_close(grad.reshape(-1, 3), want, rtol=1e-12, atol=1e-12)
    # the conormal is +e_y at s2 = 0 and -e_y at s2 = L2: the force -mu_pull a_n stretches the sheet
    torch.testing.assert_close(frozen.conormal[: len(frozen.points) // 2], torch.tensor([[0.0, 1.0, 0.0]]).double().expand(
        len(frozen.points) // 2, 3), rtol=0, atol=1e-14)
    # rows j2 = -1, 0, 1 carry the edge s2 = 0 and rows n2 - 2 .. n2 the edge s2 = L2: each edge
    # receives mu_pull per unit length along its conormal (the box splines sum to one)
    rows = grad.reshape(mem.grid.shape + (3,))[..., 1].sum(0)  # (n2 + 2,) y gradient per control row
    assert rows[:3].sum().item() == pytest.approx(mu_pull * X_MAX, rel=1e-12)
    assert rows[-3:].sum().item() == pytest.approx(-mu_pull * X_MAX, rel=1e-12)
    # stretching r -> r + eps (0, s2 - L2/2, 0) lowers E by mu_pull x the added area
    eps = 1e-3
    stretched = mem.control_points.detach().clone()
    stretched[..., 1] += eps * (stretched[..., 1] - 40.0)
    moved = mem.like(stretched)
    e_moved = Pull(mu_pull)(EnergyInputs(geometry=moved(), boundary=moved.boundary(), frozen_boundary=frozen))
    assert (e_moved - energy).item() == pytest.approx(-mu_pull * eps * X_MAX * 80.0, rel=1e-10)


def test_gradcheck_pull_and_volume_with_a_frozen_shape():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=4, q=2)
    frozen_geo, frozen_line = _frozen(mem)
    with torch.no_grad():
        mem.control_points.add_(0.5)  # the current shape differs from M*
    pull, vol = Pull(0.4), Volume(0.02)
    assert gradcheck_energy(mem, lambda m: pull(EnergyInputs(geometry=m(), boundary=m.boundary(), frozen_boundary=frozen_line)))
    assert gradcheck_energy(mem, lambda m: vol(EnergyInputs(geometry=m(), frozen_geometry=frozen_geo)))


def test_frozen_quantities_carry_no_gradient():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=5, q=2)
    geo, line = mem(), mem.boundary()  # differentiable, passed as M* on purpose
    e_vol = Volume(0.1)(EnergyInputs(geometry=geo, frozen_geometry=geo))
    e_pull = Pull(0.1)(EnergyInputs(geometry=geo, boundary=line, frozen_boundary=line))
    (g_vol,) = torch.autograd.grad(e_vol, mem.control_points)
    (g_pull,) = torch.autograd.grad(e_pull, mem.control_points)
    frozen_geo, frozen_line = _frozen(mem)
    (want_vol,) = torch.autograd.grad(Volume(0.1)(EnergyInputs(geometry=mem(), frozen_geometry=frozen_geo)), mem.control_points)
    (want_pull,) = torch.autograd.grad(
        Pull(0.1)(EnergyInputs(geometry=mem(), boundary=mem.boundary(), frozen_boundary=frozen_line)), mem.control_points)
    torch.testing.assert_close(g_vol, want_vol)
    torch.testing.assert_close(g_pull, want_pull)


# ---------------------------------------------------------------- RearBoundary
def test_rear_boundary_is_zero_in_a_plane_and_measures_the_spread():
    mem = tm.Membrane(5, 5, X_MAX, 80.0, q=2)
    inputs = EnergyInputs(geometry=mem(), boundary=mem.boundary())
    # both rear edges lie in planes y = 0 and y = 80: the spread about the mean 40 is 40 nm
    assert RearBoundary(2.0)(inputs).item() == pytest.approx(2.0 * 40.0**2 * 2 * X_MAX, rel=1e-12)
    # in the direction e_z the flat sheet's edges are in one plane
    assert RearBoundary(2.0, direction=(0.0, 0.0, 3.0))(inputs).item() == pytest.approx(0.0, abs=1e-18)
    term = RearBoundary(2.0)
    term.set_direction((0.0, math.cos(0.3), math.sin(0.3)))
    assert term(inputs).item() == pytest.approx(2.0 * (40.0 * math.cos(0.3)) ** 2 * 2 * X_MAX, rel=1e-12)


@pytest.mark.parametrize("direction", [(0.0, 1.0, 0.0), (0.0, 0.6, 0.8)], ids=["y", "tilted"])
def test_gradcheck_rear_boundary(direction):
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=6, q=2)
    term = RearBoundary(0.5, direction=direction)
    assert gradcheck_energy(mem, lambda m: term(EnergyInputs(geometry=m(), boundary=m.boundary())))


# ---------------------------------------------------------------- EdgeHold
def test_edge_hold_is_zero_at_the_start_and_charges_a_translation():
    """Moving the sheet rigidly by v costs mu |v|^2 times the length of both edges (2 x_max)."""
    mem = tm.Membrane(5, 5, X_MAX, 80.0, q=2)
    term = EdgeHold(2.0, mem.boundary())
    assert term(EnergyInputs(geometry=mem(), boundary=mem.boundary())).item() == 0.0
    v = torch.tensor([0.5, -1.5, 2.0], dtype=torch.float64)
    with torch.no_grad():
        mem.control_points += v
    length = float(term.ref_weights.sum())
    assert length == pytest.approx(2 * X_MAX, rel=1e-12)  # the edges s2 = 0 and L2 of the flat sheet
    energy = term(EnergyInputs(geometry=mem(), boundary=mem.boundary()))
    assert energy.item() == pytest.approx(2.0 * float(v @ v) * length, rel=1e-12)


def test_edge_hold_refuses_a_boundary_sampled_differently():
    mem = tm.Membrane(5, 5, X_MAX, 80.0, q=2)
    term = EdgeHold(1.0, mem.boundary(points_per_cell=4))
    with pytest.raises(ValueError, match="holds 32 boundary points but got 16"):
        term(EnergyInputs(geometry=None, boundary=mem.boundary(points_per_cell=2)))
    with pytest.raises(ValueError, match="mu_edge must be > 0"):
        EdgeHold(0.0, mem.boundary())


def test_gradcheck_edge_hold():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=6, q=2)
    with torch.no_grad():
        reference = perturbed_membrane(5, 5, amplitude=3.0, seed=9, q=2).boundary()
    term = EdgeHold(0.5, reference)
    assert gradcheck_energy(mem, lambda m: term(EnergyInputs(geometry=m(), boundary=m.boundary())))


def test_edge_hold_hessian_block_is_exact():
    """The preconditioner adds 2 mu sum_k w0_k (phi_k phi_k^T) kron I, the exact Hessian (the term is quadratic)."""
    mem = perturbed_membrane(4, 4, amplitude=3.0, seed=6, q=2)
    term = EdgeHold(3.0, mem.boundary())
    with_edges = QuasistaticProblem.of(mem, {"bending": {"mu_bend": 1.0}, "edges": {"mu_edge": 3.0}}).hessian().matrix
    without = QuasistaticProblem.of(mem, {"bending": {"mu_bend": 1.0}}).hessian().matrix
    dense = (with_edges - without).toarray()
    x0 = mem.control_points.detach().clone()

    def gradient() -> np.ndarray:  # dE/dX in the C-order flattening (3C,)
        (grad,) = torch.autograd.grad(term(EnergyInputs(geometry=None, boundary=mem.boundary())), mem.control_points)
        return grad.reshape(-1).numpy()

    columns = []  # the energy is quadratic: column i of the Hessian is grad(x0 + e_i) - grad(x0)
    for i in range(x0.numel()):
        with torch.no_grad():
            mem.control_points.copy_(x0)
            mem.control_points.view(-1)[i] += 1.0
        columns.append(gradient())
    with torch.no_grad():
        mem.control_points.copy_(x0)
    exact = torch.tensor(np.stack(columns, 1) - gradient()[:, None])
    np.testing.assert_allclose(dense, exact.numpy(), atol=1e-10 * np.abs(exact.numpy()).max())


# ---------------------------------------------------------------- composition and bad input
def test_terms_compose_with_the_core_and_declare_their_inputs():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=7, q=2)
    obs = Obstacles(_obstacles_at(mem, [-1.0, 1.0, 2.0]), tethered=torch.tensor([False, True, True]))
    frozen_geo, frozen_line = _frozen(mem)
    total = EnergySum(bending=Bending(10.0), push=Push(1.0), tether=Tether(1.0, 5.0), pull=Pull(0.1),
                      volume=Volume(0.01), rear=RearBoundary(1.0))
    assert total.requires == {"distances", "tethered", "boundary", "frozen_boundary", "frozen_geometry"}
    geo = mem()
    inputs = EnergyInputs(geometry=geo, boundary=mem.boundary(), distances=mem.signed_distance(obs.points, geometry=geo),
                          tethered=obs.tethered, frozen_geometry=frozen_geo, frozen_boundary=frozen_line)
    value, parts = total(inputs)
    assert list(parts) == ["bending", "push", "tether", "pull", "volume", "rear"]
    torch.testing.assert_close(value, sum(parts.values()))
    assert parts["push"].item() == pytest.approx(1.0, rel=1e-9)
    assert parts["tether"].item() == pytest.approx(0.5 * (1.0 + 4.0), rel=1e-9)


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda: Push(-1.0), ValueError, "mu_push must be > 0"),
        (lambda: Push(0.0), ValueError, "mu_push must be > 0"),
        (lambda: Push(float("nan")), ValueError, "mu_push must be finite"),
        (lambda: Tether(-1.0, 1.0), ValueError, "mu_tether must be > 0"),
        (lambda: Tether(1.0, 0.0), ValueError, "f_max must be > 0"),
        (lambda: Tether(1.0, -2.0), ValueError, "f_max must be > 0"),
        (lambda: Pull(0.0), ValueError, "mu_pull must be > 0"),
        (lambda: Volume(-0.1), ValueError, "mu_vol must be > 0"),
        (lambda: RearBoundary(-1.0), ValueError, "mu_rear must be > 0"),
        (lambda: RearBoundary(1.0, direction=(0.0, 0.0, 0.0)), ValueError, "direction must be a non-zero"),
        (lambda: RearBoundary(1.0, direction=(0.0, 1.0)), ValueError, r"direction must have shape \(3\)"),
        (lambda: RearBoundary(1.0, direction=(0.0, float("nan"), 0.0)), ValueError, "direction contains NaN"),
    ],
)
def test_bad_moduli_name_the_argument(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_bad_inputs_name_what_is_missing_or_wrong():
    mem = tm.Membrane(5, 5, X_MAX, 80.0, q=2)
    geo = mem()
    d = torch.tensor([1.0, -1.0], dtype=torch.float64)
    with pytest.raises(ValueError, match="Push needs EnergyInputs.distances"):
        Push(1.0)(EnergyInputs(geometry=geo))
    with pytest.raises(ValueError, match="Tether needs EnergyInputs.tethered"):
        Tether(1.0, 1.0)(EnergyInputs(geometry=geo, distances=d))
    with pytest.raises(ValueError, match=r"tethered must have one entry per obstacle, shape \(2,\)"):
        Tether(1.0, 1.0)(EnergyInputs(geometry=geo, distances=d, tethered=torch.ones(3, dtype=torch.bool)))
    with pytest.raises(TypeError, match="tethered must be a bool tensor"):
        Tether(1.0, 1.0).force(d, torch.ones(2))
    with pytest.raises(ValueError, match="Pull needs EnergyInputs.frozen_boundary"):
        Pull(1.0)(EnergyInputs(geometry=geo, boundary=mem.boundary()))
    with pytest.raises(ValueError, match="Pull: the current and frozen boundaries"):
        Pull(1.0)(EnergyInputs(geometry=geo, boundary=mem.boundary(), frozen_boundary=mem.boundary(points_per_cell=2)))
    with pytest.raises(ValueError, match="Volume needs EnergyInputs.frozen_geometry"):
        Volume(1.0)(EnergyInputs(geometry=geo))
    with pytest.raises(ValueError, match="Volume: the current and frozen geometries"):
        Volume(1.0)(EnergyInputs(geometry=geo, frozen_geometry=tm.Membrane(5, 5, X_MAX, 80.0, q=3)()))
    with pytest.raises(ValueError, match="RearBoundary needs EnergyInputs.boundary"):
        RearBoundary(1.0)(EnergyInputs(geometry=geo))


@pytest.mark.parametrize("current_dtype, frozen_dtype", [(torch.float32, torch.float64), (torch.float64, torch.float32)])
def test_pull_and_volume_refuse_a_frozen_shape_of_another_dtype(current_dtype, frozen_dtype):
    current = tm.Membrane(5, 5, X_MAX, 80.0, q=2, dtype=current_dtype)
    frozen = tm.Membrane(5, 5, X_MAX, 80.0, q=2, dtype=frozen_dtype)
    with torch.no_grad():
        frozen_geo, frozen_line = frozen(), frozen.boundary()
    with pytest.raises(TypeError, match=rf"Volume: the current geometries are {current_dtype} but the frozen ones {frozen_dtype}"):
        Volume(0.1)(EnergyInputs(geometry=current(), frozen_geometry=frozen_geo))
    with pytest.raises(TypeError, match=rf"Pull: the current boundaries are {current_dtype} but the frozen ones {frozen_dtype}"):
        Pull(0.1)(EnergyInputs(geometry=current(), boundary=current.boundary(), frozen_boundary=frozen_line))
