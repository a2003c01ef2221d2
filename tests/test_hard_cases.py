"""Hard cases stay numerically stable (issue 7): each test states a bound on the outcome.

Small grids (n1 = n2 = 9, q = 2) keep each solve short.  One line per case in
docs/hard-cases.md says what it guards against.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchmembrane import distance
from torchmembrane.energies import AreaGlobal, Bending, EnergyInputs, Push, Tether
from torchmembrane.membrane import Membrane
from torchmembrane.obstacles import Obstacles
from torchmembrane.optim import PreconditionedLBFGS
from torchmembrane.simulation.build import build
from torchmembrane.simulation.loop import simulate
from torchmembrane.simulation.problem import QuasistaticProblem
from torchmembrane.simulation.scene import Scene
from torchmembrane.simulation.sections import SolverConfig
from torchmembrane.simulation.solver import solve

L = 400.0  # nm, x_max = L2 of the small scenes
MU_VOL = 1e-5  # pN/nm^2
SETTINGS = SolverConfig(grad_tol=1e-4, fixed_point_tol=1e-3, max_outer=30, max_iter=40)


def minimal_scene(mu_push: float = 1e3, obstacles=None, **effects) -> Scene:
    """The minimal scene (experiments/scenes/minimal.toml) on a 9 x 9 grid with q = 2."""
    eff = {"bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3}, "push": {"mu_push": mu_push},
           "volume": {"mu_vol": MU_VOL}, "tangential": {"mu_tan": 1e-3},
           "rear": {"mu_rear": 100.0, "direction": [0.0, 0.0, 1.0]}}
    eff.update(effects)
    eff = {k: v for k, v in eff.items() if v is not None}
    if obstacles is None:
        obstacles = [{"position": [200.0, 200.0, -5.0], "tethered": False}]
    return Scene.from_dict({"name": "hard", "membrane": {"n1": 9, "n2": 9, "x_max": L, "q": 2,
                                                         "initial": {"shape": "flat", "L2": L}},
                            "effects": eff, "obstacles": obstacles})


def relax(run, settings=SETTINGS):
    optimizer = PreconditionedLBFGS([run.membrane.control_points], max_iter=settings.max_iter, grad_tol=1e-8)
    return solve(run.problem, optimizer, settings)


def pressure_force(membrane) -> float:
    """mu_vol int n_z dsigma (pN): the z force of the pressure on the current shape."""
    with torch.no_grad():
        geo = membrane()
        return MU_VOL * float((geo.normals[:, 2] * geo.weights).sum())


# ---------------------------------------------------------------------- 1. stiff penalties
def _penetrations(mus):
    depth = []
    for mu in mus:
        run = build(minimal_scene(mu_push=mu))
        # the inner solve stops at the tolerance, so a force balance to 1e-3 of the load needs
        # max |dE/dX| <= 1e-5 of the force scale (1.6e-5 pN per coordinate, 243 control points)
        summary = relax(run, SETTINGS.model_copy(update={"grad_tol": 1e-5}))
        assert summary.converged, (mu, summary.reason)
        forces = run.problem.obstacle_forces()
        push, d = float(forces["push"][0]), float(forces["distance"][0])
        # force balance: the obstacle holds the whole pressure load (the pressure pushes along -n = -z)
        assert push == pytest.approx(pressure_force(run.membrane), rel=1e-3), mu
        assert push == pytest.approx(MU_VOL * L * L, rel=0.02), mu
        assert d < 0 and -d == pytest.approx(push / (2 * mu), rel=1e-9)  # d_- = F / (2 mu_push)
        depth.append(-d)
    slope = np.polyfit(np.log(mus), np.log(depth), 1)[0]
    assert slope == pytest.approx(-1.0, abs=0.02), (mus, depth)


@pytest.mark.slow
def test_stiff_penalties_penetration_shrinks_as_one_over_mu():
    _penetrations([1e0, 1e2])


@pytest.mark.slow
def test_stiff_penalties_up_to_1e6():
    _penetrations([1e0, 1e2, 1e4, 1e6])


# ---------------------------------------------------------------------- 2. obstacle on the surface
def _on_surface_points(membrane):
    g = membrane.grid
    with torch.no_grad():
        quad = membrane().points[37].clone()
    f64 = dict(dtype=torch.float64)
    return {
        "quadrature point": quad,
        "element edge": torch.tensor([2.5 * g.h1, 3 * g.h2, 0.0], **f64),
        "diagonal edge": torch.tensor([2.5 * g.h1, 3.5 * g.h2, 0.0], **f64),
        "control vertex": torch.tensor([3 * g.h1, 4 * g.h2, 0.0], **f64),
        "seam x = 0": torch.tensor([0.0, 200.0, 0.0], **f64),
        "seam x = x_max": torch.tensor([L, 200.0, 0.0], **f64),
    }


@pytest.mark.parametrize("method", ["grid", "exact"])
@pytest.mark.parametrize("where", ["quadrature point", "element edge", "diagonal edge", "control vertex",
                                   "seam x = 0", "seam x = x_max"])
def test_obstacle_exactly_on_the_surface(where, method):
    membrane = Membrane(9, 9, L, L, q=2)
    point = _on_surface_points(membrane)[where]
    d = membrane.signed_distance(point[None], method=method)
    assert float(d.detach()) == pytest.approx(0.0, abs=1e-12)
    (grad,) = torch.autograd.grad(d.sum(), membrane.control_points, retain_graph=True)
    assert torch.isfinite(grad).all()
    # a rigid translation by dz moves d by dz (n = +z on the flat sheet): sum of dd/dX_z is 1, of dd/dX_x,y is 0
    total = grad.reshape(-1, 3).sum(0)
    torch.testing.assert_close(total, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-9, rtol=0)
    # the penalties have a zero gradient at d = 0 (d_-^2 and d_+^2), not NaN
    inputs = EnergyInputs(geometry=None, distances=d, tethered=torch.ones(1, dtype=torch.bool))
    energy = Push(1e6)(inputs) + Tether(1.0, 10.0)(inputs)
    (grad_e,) = torch.autograd.grad(energy, membrane.control_points)
    assert float(energy.detach()) == 0.0 and torch.count_nonzero(grad_e) == 0


@pytest.mark.slow
def test_obstacle_on_the_surface_in_a_solve():
    """d = 0 at the start of a solve (on the seam and at a control vertex): it converges to the force balance."""
    obstacles = [{"position": [0.0, 200.0, 0.0], "tethered": False},
                 {"position": [200.0, 200.0, 0.0], "tethered": False}]
    run = build(minimal_scene(obstacles=obstacles))
    summary = relax(run)
    assert summary.converged, summary.reason
    push = run.problem.obstacle_forces()["push"]
    assert float(push.sum()) == pytest.approx(pressure_force(run.membrane), rel=1e-3)
    assert float(push.min()) > 0.2 * float(push.sum())  # both obstacles carry load


def test_exact_distance_on_the_rear_edge_has_the_translation_gradient():
    membrane = Membrane(9, 9, L, L, q=2)
    d = membrane.signed_distance(torch.tensor([[100.0, 0.0, 0.0]], dtype=torch.float64), method="exact")
    (grad,) = torch.autograd.grad(d.sum(), membrane.control_points)
    assert float(grad[..., 2].sum()) == pytest.approx(1.0, abs=1e-9)


# ---------------------------------------------------------------------- 3. optimizer faults on a membrane
def _relaxing_problem():
    run = build(minimal_scene())
    run.problem.start_solve()
    run.problem.freeze()
    run.problem.closure()
    return run


def test_nan_trial_points_on_a_membrane_are_never_accepted():
    run = _relaxing_problem()
    x = run.membrane.control_points
    accepted_floor = -2.0  # nm; unconstrained, the pressure drives the sheet to about z = -5

    def closure():
        total, parts = run.problem.closure()
        if float(x.detach()[..., 2].min()) < accepted_floor:
            return total * math.nan, {k: v * math.nan for k, v in parts.items()}
        return total, parts

    start = float(run.problem()[0].detach())
    optimizer = PreconditionedLBFGS([x], max_iter=10)
    optimizer.set_preconditioner(run.problem.preconditioner())
    optimizer.step(closure)
    res = optimizer.last_result
    assert math.isfinite(res.energy) and res.energy < start
    assert torch.isfinite(x).all() and float(x.detach()[..., 2].min()) >= accepted_floor
    assert float(run.problem()[0].detach()) == pytest.approx(res.energy, rel=1e-12)


def test_raising_closure_on_a_membrane_restores_an_accepted_point():
    run = _relaxing_problem()
    x = run.membrane.control_points
    calls = {"n": 0}
    accepted = []

    def closure():
        calls["n"] += 1
        if calls["n"] == 6:
            raise RuntimeError("injected fault")
        out = run.problem.closure()
        accepted.append((x.detach().clone(), float(out[0])))
        return out

    start = float(run.problem()[0].detach())
    with pytest.raises(RuntimeError, match="injected"):
        PreconditionedLBFGS([x], max_iter=40).step(closure)
    energy = float(run.problem()[0].detach())
    assert energy <= start
    # the restored point is one of the points evaluated before the fault (a start or an accepted step)
    assert any(torch.equal(x.detach(), p) for p, _ in accepted)


def test_zero_gradient_on_a_flat_sheet_returns_at_once():
    membrane = Membrane(9, 9, L, L, q=2)
    area = float(membrane.area().detach())
    problem = QuasistaticProblem.of(membrane, {"bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3, "target": area}})
    start = membrane.control_points.detach().clone()
    optimizer = PreconditionedLBFGS([membrane.control_points])
    optimizer.step(problem.closure)
    res = optimizer.last_result
    assert res.converged and res.iterations == 0 and res.evaluations == 1 and res.energy == 0.0
    assert torch.equal(membrane.control_points.detach(), start)


# ---------------------------------------------------------------------- 4. no or far obstacles
def test_no_obstacles_flat_sheet_is_a_minimum():
    with pytest.warns(UserWarning, match="no effect reads them"):  # the obstacle stays, the push is off
        run = build(minimal_scene(push=None, volume=None))
    summary = relax(run)
    assert summary.converged and summary.outer_iterations == 0, summary.reason
    total, _ = run.problem()
    assert float(total.detach()) == pytest.approx(0.0, abs=1e-12)


def test_empty_obstacle_set_with_push_and_tether():
    membrane = Membrane(9, 9, L, L, q=2)
    obstacles = Obstacles(torch.zeros(0, 3, dtype=torch.float64))
    problem = QuasistaticProblem.of(membrane, {"bending": {"mu_bend": 82.0}, "push": {"mu_push": 1e3},
                                               "tether": {"mu_tether": 1.0, "f_max": 10.0}}, obstacles)
    summary = solve(problem, PreconditionedLBFGS([membrane.control_points]), SETTINGS)
    assert summary.converged, summary.reason
    total, parts = problem()
    assert [float(t.detach()) for t in (parts["push"], parts["tether"], total)] == [0.0, 0.0, 0.0]


def test_obstacles_far_from_the_membrane_exert_no_force():
    far = [{"position": [200.0, 200.0, -1e4], "tethered": False},
           {"position": [0.0, 100.0, -1e4], "tethered": False},
           {"position": [123.0, 1e4, -1e4], "tethered": False}]
    with pytest.warns(UserWarning, match=r"obstacles\[2\]: y = 10000 nm lies outside"):
        run = build(minimal_scene(volume=None, obstacles=far))
    start = run.membrane.control_points.detach().clone()
    summary = relax(run)
    assert summary.converged and summary.iterations == 0, summary.reason  # the first freeze counts one outer pass
    assert torch.equal(run.membrane.control_points.detach(), start)
    forces = run.problem.obstacle_forces()
    assert set(forces) == {"distance", "push"}  # no tether effect in this scene, so no tether forces
    assert torch.count_nonzero(forces["push"]) == 0
    assert float(forces["distance"].min()) >= 1e4 - 1e-6
    _, parts = run.problem()
    assert float(parts["push"].detach()) == 0.0


# ---------------------------------------------------------------------- 5. all tethers broken
@pytest.mark.slow
def test_all_tethers_break_in_one_step_and_the_run_continues():
    """Four tethered obstacles move down 3 nm, then 27 nm more; a fixed untethered one holds the sheet up."""
    moves = {"kind": "piecewise_velocity", "times": [0.0, 0.1], "velocities": [[0.0, 0.0, -30.0], [0.0, 0.0, -270.0]]}
    tethered = [{"position": [x, y, 0.0], "tethered": True, "motion": moves}
                for x, y in ((0.0, 200.0), (100.0, 120.0), (200.0, 280.0), (300.0, 200.0))]
    anchor = [{"position": [200.0, 200.0, 0.0], "tethered": False}]
    # without the tether continuation, which would carry the surface along with the 27 nm move
    scene = minimal_scene(obstacles=tethered + anchor, volume=None,
                          tether={"mu_tether": 0.1, "f_max": 0.5, "predictor": False})
    run = build(scene)
    settings = SETTINGS
    records = list(simulate(run, t_end=0.3, dt=0.1, settings=settings, refine_events=False))
    assert all(r.converged for r in records), [r.reason for r in records]
    assert all(math.isfinite(r.energy) and all(map(math.isfinite, r.parts.values())) for r in records)
    assert records[1].tethered == 4 and records[1].ruptures == []
    assert records[1].parts["tether"] > 0 and records[1].parts["bending"] > 0  # the tethers deform the sheet
    assert sorted(records[2].ruptures) == [0, 1, 2, 3]  # all at once, each recorded once
    assert records[2].tethered == 0 and records[3].tethered == 0 and records[3].ruptures == []
    # with no tether left the sheet relaxes back to a flat minimum: no force on any obstacle beyond
    # the solve's tolerance (max |dE/dX| <= grad_tol x force scale = 1e-4 pN), almost no bending
    tol = settings.grad_tol * 1.0  # the force scale is 1 pN here (F_max = 0.5 pN, no pull, no pressure)
    for rec in records[2:]:
        assert max(abs(f) for f in rec.obstacle_forces) < 10 * tol
        assert rec.parts["tether"] == 0.0
        assert rec.parts["bending"] < 1e-3 * records[1].parts["bending"]


@pytest.mark.slow
def test_a_tether_breaks_inside_a_minimization():
    """One tether pulled down 3 nm a step: the step whose solve carries it past F_max/k completes.

    The capped spring's energy is flat beyond d_c = F_max/k, so once the line search tries a
    point past d_c the membrane may relax away from the obstacle; the step then records the
    rupture once, the optimizer forgets its memory and the sheet flows on to the flat minimum.
    """
    moves = {"kind": "piecewise_velocity", "times": [0.0], "velocities": [[0.0, 0.0, -30.0]]}
    obstacles = [{"position": [200.0, 120.0, 0.0], "tethered": True, "motion": moves},
                 {"position": [200.0, 280.0, 0.0], "tethered": False}]
    scene = minimal_scene(obstacles=obstacles, volume=None, tether={"mu_tether": 0.1, "f_max": 0.5})
    run = build(scene)
    seen = []  # (step, d of the tethered obstacle) at every energy evaluation
    distances = run.problem.distances

    def spy(geometry=None):
        d = distances(geometry)
        seen.append((len(records), float(d[0].detach())))
        return d

    run.problem.distances = spy
    records = []
    for rec in simulate(run, t_end=1.5, dt=0.1, settings=SETTINGS, refine_events=False):
        records.append(rec)
    d_c = 0.5 / 0.1
    events = [(r.step, r.ruptures) for r in records if r.ruptures]
    assert len(events) == 1 and events[0][1] == [0], events  # one rupture, recorded once
    step = events[0][0]
    in_step = [d for k, d in seen if k == step]
    assert min(in_step) < d_c < max(in_step)  # the minimization crossed the cap
    assert all(r.converged for r in records), [r.reason for r in records]
    before, after = records[step - 1], records[-1]
    assert before.tethered == 1 and after.tethered == 0
    assert before.parts["bending"] > 0 and after.parts["bending"] < 1e-6 * before.parts["bending"]
    assert max(abs(f) for f in after.obstacle_forces) < 1e-6


#: The long-run scene: the minimal scene with its free edges held where they start (a frame)
#: and an elastic gauge for the parametrization instead of the per-step friction, so that
#: every obstacle position has one equilibrium and what drifts is the numerics.  With the
#: friction and free edges the scene itself creeps (docs/hard-cases.md).
LONG_RUN_EFFECTS = {"tangential": None, "edges": {"mu_edge": 100.0}, "mesh": {"mu_mesh": 1e-3}}


def oscillating_obstacle(periods: int, z0: float = 5.0, amplitude: float = 10.0) -> list[dict]:
    """One free obstacle under the centre at z0 rising by ``amplitude`` nm and back in every 1 s period."""
    speed = amplitude / 0.5
    motion = {"kind": "piecewise_velocity", "times": [0.5 * k for k in range(2 * periods)],
              "velocities": [[0.0, 0.0, speed if k % 2 == 0 else -speed] for k in range(2 * periods)]}
    return [{"position": [L / 2, L / 2, z0], "tethered": False, "motion": motion}]


def period_ends(periods: int):
    """The long-run scene for ``periods`` 1 s periods in 0.1 s steps: all records, and those at t = 1, 2, ... s."""
    run = build(minimal_scene(obstacles=oscillating_obstacle(periods), **LONG_RUN_EFFECTS))
    records = list(simulate(run, t_end=float(periods), dt=0.1, settings=SETTINGS,
                            refine_events=False))
    return records, [r for r in records if r.step % 10 == 0 and r.step > 0]


def assert_no_drift(records, ends) -> str:
    """Every solve converged, and the period ends (the same obstacle position) agree.

    Bounds: the energy within 1e-3 and the area within 1e-6 of their first value, the
    obstacle force within 2e-3 (the solve stops at |dE/dX| <= 1e-4 x 1.6 pN per control
    point, which leaves the contact force uncertain by about 1e-3 pN); the range of
    sqrt(a)/sqrt(a0) over the whole run (which the bump stretches twice a period) no wider
    than over the first period, to 1e-3.  Returns a summary line.
    """
    assert all(r.converged for r in records), [(r.step, r.reason) for r in records if not r.converged][:3]
    for rec in ends:
        assert rec.obstacle_positions[0] == pytest.approx(ends[0].obstacle_positions[0], abs=1e-9)
    assert min(r.obstacle_forces[0] for r in records) > 0.5  # the obstacle pushes throughout
    energy = np.array([r.energy for r in ends])
    area = np.array([r.area for r in ends])
    force = np.array([r.obstacle_forces[0] for r in ends])
    first = records[:11]
    lo, hi = min(r.min_area_ratio for r in records), max(r.max_area_ratio for r in records)
    summary = (f"energy {energy.min():.7g}..{energy.max():.7g}, area {area.min():.9g}..{area.max():.9g}, "
               f"force {force.min():.6g}..{force.max():.6g}, sqrt(a)/sqrt(a0) {lo:.4f}..{hi:.4f} "
               f"(first period {min(r.min_area_ratio for r in first):.4f}..{max(r.max_area_ratio for r in first):.4f})")
    assert np.ptp(energy) <= 1e-3 * abs(energy[0]), summary
    assert np.ptp(area) <= 1e-6 * area[0], summary
    assert np.ptp(force) <= 2e-3 * abs(force[0]), summary
    assert lo >= min(r.min_area_ratio for r in first) - 1e-3, summary
    assert hi <= max(r.max_area_ratio for r in first) + 1e-3, summary
    return summary


@pytest.mark.slow  # three periods of 10 steps: CI runs it in the slow step
def test_long_run_scene_comes_back_after_three_periods():
    """The fast version of the thousand steps: 30 steps, the state at t = 1, 2, 3 s agrees."""
    records, ends = period_ends(3)
    assert len(ends) == 3
    assert_no_drift(records, ends)


@pytest.mark.slow
def test_a_thousand_steps_do_not_drift():
    """The minimal scene, edges held, with an obstacle oscillating +-10 nm in z (period 1 s) for 1000 steps of 0.1 s.

    Every period ends at the same obstacle position, so a run without drift comes back to
    the same state: the energy, the area and the obstacle force at t = k s agree with the
    first period's, and the elements stay as regular as in the first period.
    """
    records, ends = period_ends(100)
    assert len(records) == 1001 and len(ends) == 100
    print(assert_no_drift(records, ends))


# ---------------------------------------------------------------------- large deformation: a tube
@pytest.mark.slow
def test_a_point_pulls_a_tube_several_radii_long_from_a_sheet_under_tension(load_script):
    """experiments/tube_probe.py (25 x 25, sigma = 0.02 pN/nm, kappa = 82 pN nm) pushed to z = 398 nm.

    Theory (Derenyi, Julicher & Prost 2002): a tube of radius R0 = sqrt(kappa/(2 sigma)) =
    45.3 nm held by f0 = 2 pi sqrt(2 kappa sigma) = 11.38 pN, after a force barrier above f0.
    Bounds: every step converged; the force peaks at 1.1-1.3 f0 before z = 250 nm and
    settles to within 5 % of f0 (measured 2.5 % at h = 20 nm, 1.0 % at n = 33, h = 15.6 nm) over
    the last 50 nm; the radius is within 7 % of R0 over 160 nm = 3.5 R0 of the tube
    (60-220 nm below the tip); sqrt(a)/sqrt(a0) stays in [0.95, 2.5] at every step.
    """
    probe = load_script("experiments/tube_probe.py")
    lines, profile = probe.run_probe(n=25, z_end=400.0, echo=lambda text: None)
    assert [line["step"] for line in lines] == list(range(41))
    assert all(line["converged"] for line in lines)
    z = np.array([line["z"] for line in lines])
    force = np.array([line["force"] for line in lines]) / probe.F0
    peak = int(np.argmax(force))
    assert 1.1 < force[peak] < 1.3 and z[peak] < 250.0, (z[peak], force[peak])
    plateau = force[z >= 350.0]
    assert len(plateau) == 5 and np.abs(plateau - 1.0).max() < 0.05, plateau
    radii = {depth: radius / probe.R0 for depth, radius in profile}
    tube = [radii[d] for d in (60, 80, 100, 140, 180, 220)]
    assert max(abs(r - 1.0) for r in tube) < 0.07, radii
    lo, hi = min(line["min_ratio"] for line in lines), max(line["max_ratio"] for line in lines)
    assert 0.95 <= lo and hi <= 2.5, (lo, hi)
    print(f"tube: peak {force[peak]:.3f} f0 at z = {z[peak]:.0f} nm, plateau {plateau.min():.3f}..{plateau.max():.3f} f0, "
          f"radius {min(tube):.3f}..{max(tube):.3f} R0, sqrt(a)/sqrt(a0) {lo:.3f}..{hi:.3f}")


# ---------------------------------------------------------------------- 6. aspect ratios, smallest grid
def _ripple_bending(amplitude, wavelength, length, mu_bend=82.0, n=20001):
    """Exact 2 mu int H^2 dsigma of z = A sin(2 pi u / wavelength) over u in [0, wavelength], times length."""
    k = 2 * math.pi / wavelength
    u = np.linspace(0.0, wavelength, n)
    zp, zpp = amplitude * k * np.cos(k * u), -amplitude * k**2 * np.sin(k * u)
    h = zpp / (2 * (1 + zp**2) ** 1.5)
    integrand = 2 * mu_bend * h**2 * np.sqrt(1 + zp**2)
    return float(np.trapezoid(integrand, u)) * length


@pytest.mark.parametrize("n1, n2, along", [(33, 3, "s1"), (3, 33, "s2")])
def test_extreme_aspect_ratio_ripple(n1, n2, along):
    amplitude = 10.0  # nm, wavelength 400 nm

    def fn(s1, s2):
        u = s1 if along == "s1" else s2
        return torch.stack([s1, s2, amplitude * torch.sin(2 * math.pi * u / L)], -1)

    membrane = Membrane.fit(fn, n1, n2, L, L, q=2)
    geo = membrane()
    exact = _ripple_bending(amplitude, L, L)
    bending = Bending(82.0)(geo)
    assert float(bending.detach()) == pytest.approx(exact, rel=0.02)
    (grad,) = torch.autograd.grad(bending, membrane.control_points)
    assert torch.isfinite(grad).all()
    assert float(geo.area_element.min().detach()) > 0.5 * float(geo.area_element.max().detach())


@pytest.mark.parametrize("n1, n2", [(3, 2), (3, 33), (33, 3)])
def test_small_and_thin_grids_reproduce_a_tilted_plane(n1, n2):
    """Box splines reproduce linear functions: area, normal and H = 0 are exact on every grid."""
    slope = 0.3

    def fn(s1, s2):
        return torch.stack([s1, s2, slope * s2], -1)

    membrane = Membrane.fit(fn, n1, n2, L, L, q=2)
    geo = membrane()
    assert float(geo.area.detach()) == pytest.approx(L * L * math.sqrt(1 + slope**2), rel=1e-10)
    normal = torch.tensor([0.0, -slope, 1.0], dtype=torch.float64) / math.sqrt(1 + slope**2)
    torch.testing.assert_close(geo.normals, normal.expand_as(geo.normals), atol=1e-10, rtol=0)
    assert float(geo.mean_curvature.abs().max().detach()) < 1e-12
    d = membrane.signed_distance(torch.tensor([[L / 2, L / 2, slope * L / 2 - 7.0]], dtype=torch.float64),
                                 method="exact")
    assert float(d.detach()) == pytest.approx(7.0 / math.sqrt(1 + slope**2), rel=1e-9)
    energy = Bending(82.0)(geo) + AreaGlobal(1e-3, 0.9 * L * L)(geo)
    (grad,) = torch.autograd.grad(energy, membrane.control_points)
    assert torch.isfinite(grad).all()


def test_smallest_grid_cylinder_is_finite_but_unresolved():
    """n1 = 3 has two cells per period: a cosine profile cannot be resolved, but stays finite and regular."""
    amplitude = 0.2 * L / (2 * math.pi)  # nm, a shallow half-tube profile

    def fn(s1, s2):
        return torch.stack([s1, s2, amplitude * (1 - torch.cos(2 * math.pi * s1 / L))], -1)

    membrane = Membrane.fit(fn, 3, 2, L, L, q=2)
    geo = membrane()
    bending = Bending(82.0)(geo)
    (grad,) = torch.autograd.grad(bending, membrane.control_points)
    assert math.isfinite(float(bending.detach())) and torch.isfinite(grad).all()
    assert float(geo.area_element.min().detach()) > 0


# ---------------------------------------------------------------------- 7. degenerate area elements
def _collapsed(eps: float, bumps: bool = True) -> Membrane:
    """Control rows j = 2..8 squeezed to y = 150 + eps j: sqrt(a) -> 0 in the band."""
    membrane = Membrane(9, 9, L, L, q=2)
    x = membrane.control_points.detach().clone()
    x[:, 2:9, 1] = 150.0 + eps * torch.arange(7, dtype=torch.float64)
    if bumps:
        x[:, 2:9, 2] = torch.sin(0.7 * torch.arange(8, dtype=torch.float64))[:, None]
    return membrane.like(x)


def test_nearly_degenerate_elements_give_finite_energies_and_a_safe_solver():
    """sqrt(a) ~ 1e-14: no error, no regularization; energies are finite (huge) and the solver never accepts NaN."""
    membrane = _collapsed(1e-12)
    geo = membrane()
    assert float(geo.area_element.min().detach()) < 1e-12
    problem = QuasistaticProblem.of(membrane, {"bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3, "target": L * L}})
    total, parts = problem()
    assert math.isfinite(float(total.detach())) and float(parts["bending"].detach()) > 1e6  # H ~ 1 / sqrt(a)
    start = membrane.control_points.detach().clone()
    optimizer = PreconditionedLBFGS([membrane.control_points], max_iter=20)
    optimizer.step(problem.closure)
    res = optimizer.last_result
    assert math.isfinite(res.energy) and res.energy <= res.energy_start
    assert torch.isfinite(membrane.control_points).all()
    if not res.converged and "line search failed" in res.reason:
        assert torch.equal(membrane.control_points.detach(), start)


def test_flat_collapsed_band_recovers():
    """A planar band with sqrt(a) ~ 1e-16 (rounding): H = 0 there, and the area penalty re-expands it."""
    membrane = _collapsed(0.0, bumps=False)
    assert float(membrane().area_element.min().detach()) < 1e-15
    problem = QuasistaticProblem.of(membrane, {"bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3, "target": L * L}})
    optimizer = PreconditionedLBFGS([membrane.control_points], max_iter=50)
    optimizer.step(problem.closure)
    res = optimizer.last_result
    assert res.converged, res.reason
    assert float(membrane.area().detach()) == pytest.approx(L * L, rel=1e-6)


def test_exactly_degenerate_elements_raise_a_named_error():
    """sqrt(a) = 0 exactly (all control points on one line y = 0): the normal is 0/0, bending is NaN, and
    the optimizer refuses the start with a FloatingPointError naming the term."""
    membrane = Membrane(9, 9, L, L, q=2)
    x = membrane.control_points.detach().clone()
    x[..., 1] = 0.0
    membrane = membrane.like(x)
    assert float(membrane().area_element.max().detach()) == 0.0
    problem = QuasistaticProblem.of(membrane, {"bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3, "target": L * L}})
    with pytest.raises(FloatingPointError, match="bending"):
        PreconditionedLBFGS([membrane.control_points]).step(problem.closure)


# ---------------------------------------------------------------------- 8. thousands of obstacles
def test_thousands_of_obstacles_match_the_plain_loop():
    membrane = Membrane(9, 9, L, L, q=2)
    gen = torch.Generator().manual_seed(7)
    m = 2000
    pts = torch.rand(m, 3, generator=gen, dtype=torch.float64) * torch.tensor([L, L, 40.0]) - torch.tensor([0, 0, 20.0])
    pts[:100, 0] = torch.tensor([0.0, L]).repeat(50)  # on the seam, both sides
    pts[100:150, 0] = L + pts[100:150, 0] * 1e-3  # just past the seam
    pts[150:200, 0] = -pts[150:200, 0] * 1e-3
    geo = membrane()
    d = membrane.signed_distance(pts, geometry=geo)
    assert torch.isfinite(d).all()
    subset = torch.cat([torch.arange(0, 200, 5), torch.arange(200, m, 97)])
    ref = distance.reference_signed_distance(geo.points.detach(), geo.normals.detach(), pts[subset], L)
    torch.testing.assert_close(d.detach()[subset], ref, atol=1e-10, rtol=0)
    exact = membrane.signed_distance(pts, method="exact")
    torch.testing.assert_close(exact.detach(), -pts[:, 2], atol=1e-9, rtol=0)  # flat sheet: d = -z


def test_thousands_of_obstacles_in_the_energy():
    membrane = Membrane(9, 9, L, L, q=2)
    gen = torch.Generator().manual_seed(8)
    m = 2000
    pts = torch.rand(m, 3, generator=gen, dtype=torch.float64) * torch.tensor([L, L, 10.0]) - torch.tensor([0, 0, 5.0])
    pts[:50, 0] = 0.0
    tethered = torch.rand(m, generator=gen) < 0.7
    obstacles = Obstacles(pts, tethered)
    problem = QuasistaticProblem.of(membrane, {"bending": {"mu_bend": 82.0}, "push": {"mu_push": 1e3},
                                               "tether": {"mu_tether": 0.1, "f_max": 10.0}}, obstacles)
    problem.freeze()
    total, parts = problem.closure()
    d = -pts[:, 2]  # flat sheet
    assert float(parts["push"]) == pytest.approx(float((1e3 * d.clamp(max=0) ** 2).sum()), rel=1e-10)
    want = (0.5 * 0.1 * d.clamp(min=0) ** 2)[tethered].sum()
    assert float(parts["tether"]) == pytest.approx(float(want), rel=1e-10)
    assert torch.isfinite(membrane.control_points.grad).all()
    # net z force on the sheet equals the sum of obstacle forces (translation): dE/dz summed = sum of -F_i
    forces = problem.obstacle_forces()
    net = float(membrane.control_points.grad[..., 2].sum())
    assert net == pytest.approx(-float((forces["tether"] + forces["push"]).sum()), rel=1e-9)
