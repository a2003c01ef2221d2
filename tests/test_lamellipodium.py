"""The lamellipodium (paper section 5): filaments in a scene, the splitting, the translation unknown,
the measures of a run, and the experiment's outputs read back through the real libraries."""
from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.func import functional_call

import torchmembrane as tm
from torchmembrane.filaments import CAPPED as CAPPED_STATUS
from torchmembrane.filaments import TETHERED, UNTETHERED, mean_azimuth
from torchmembrane.filaments.measure import edge_curvature, front_position, orientation_histogram, thickness
from torchmembrane.optim.hessian import block_hessians
from torchmembrane.simulation.coordinates import TranslatingNormalCoordinates

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "experiments" / "scenes" / "lamellipodium.toml"


def small(count: int = 24, t_end: float = 0.2, **changes) -> dict:
    """The shipped lamellipodium on a coarse grid with fewer filaments (a dict, for further edits)."""
    data = tomllib.loads(SCENE.read_text())
    data = copy.deepcopy(data)
    data["membrane"].update(n1=7, n2=13)
    data["filaments"]["count"] = count
    data["time"]["t_end"] = t_end
    data["output"].update(figures=False, tensorboard=False, checkpoint_every=1)
    for key, value in changes.items():
        section, name = key.split(".")
        data[section][name] = value
    return data


def to_toml(data: dict, prefix: str = "") -> str:
    """TOML text of a scene dict of tables, numbers, strings, booleans and lists (enough for these tests)."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = [f"{k} = {value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{prefix}{k}]", to_toml(v, f"{prefix}{k}.")]
    return "\n".join(lines)


def test_the_filaments_start_in_the_band_inside_the_cell_facing_the_membrane():
    run = tm.build(tm.Scene.from_dict(small()))
    process = next(p for p in run.processes if p.name == "filaments")
    f, problem = process.filaments, run.problem
    assert len(f) == 24 and bool((f.status == UNTETHERED).all())
    assert torch.equal(problem.obstacles.points, f.ends) and torch.equal(problem.obstacles.ids, f.ids)
    problem.freeze()
    d, normals = problem.contact_distances()
    assert torch.allclose(d, torch.ones_like(d), atol=0.05)  # depth 1 nm inside, along the normal
    assert bool(((f.directions * normals).sum(-1) > 0).all())  # they face the membrane
    assert bool(process.in_band(problem.contact.params[:, 1]).all())


def test_initial_directions_in_the_lamellipodium_plane_face_the_membrane_at_a_uniform_angle():
    from torchmembrane.filaments.placement import planar_directions

    normals = torch.nn.functional.normalize(torch.randn(20000, 3, generator=torch.Generator().manual_seed(1),
                                                        dtype=torch.float64), dim=-1)
    v = planar_directions(normals, torch.Generator().manual_seed(2), (0.0, 0.0, 1.0))
    assert float(v[:, 2].abs().max()) == 0.0 and torch.allclose(v.norm(dim=-1), torch.ones(20000, dtype=v.dtype))
    assert bool(((v * normals).sum(-1) >= 0).all())
    # before the flip the angle is uniform: the folded angle atan2(|y|, |x|) is uniform on [0, pi/2]
    folded = torch.atan2(v[:, 1].abs(), v[:, 0].abs())
    counts = torch.histc(folded, bins=9, min=0.0, max=math.pi / 2)
    expected = 20000 / 9
    assert float(((counts - expected) ** 2 / expected).sum()) < 27.9  # chi-square, 8 dof, p = 0.0005
    run = tm.build(tm.Scene.from_dict(small(**{"filaments.direction_plane": [0.0, 0.0, 1.0]})))
    f = next(p for p in run.processes if p.name == "filaments").filaments
    assert float(f.directions[:, 2].abs().max()) == 0.0


@pytest.mark.parametrize("edit, path, message", [
    (lambda d: d.update(obstacles=[{"position": [0.0, 0.0, 0.0]}]), "filaments", "remove the [[obstacles]]"),
    (lambda d: d["filaments"].update(f_max=3.0), "filaments.f_max", "must equal effects.tether.f_max = 2 pN"),
    (lambda d: d["effects"].pop("leading_edge"), "filaments.placement", "needs [effects.leading_edge]"),
    (lambda d: d["filaments"].update(count=0), "filaments.count", ">= 1"),
    (lambda d: d["filaments"].update(k_p_max=float("inf")), "filaments.k_p_max", "finite"),
    (lambda d: d["filaments"].update(branch_angle=180.0), "filaments.branch_angle", "must be < 180"),
    (lambda d: d["filaments"].update(steer_relaxation=-1.0), "filaments.steer_relaxation", ">= 0"),
    (lambda d: d["effects"]["leading_edge"].update(width=1000.0), "effects.leading_edge.width", "smaller than"),
])
def test_inconsistent_filament_scenes_are_refused_by_name(edit, path, message):
    data = small()
    edit(data)
    with pytest.raises(tm.SceneError) as err:
        tm.Scene.from_dict(data)
    assert err.value.path == path and message in str(err.value), str(err.value)


def test_a_step_moves_the_filaments_the_obstacles_follow_and_the_rear_turns_with_them():
    data = small(**{"filaments.steer_rear": True, "filaments.direction_plane": None})
    del data["filaments"]["direction_plane"]
    run = tm.build(tm.Scene.from_dict(data))
    sim = tm.Simulation(run, t_end=0.2)
    sim.step()  # the relaxation
    f = next(p for p in run.processes if p.name == "filaments").filaments
    before = f.ends.clone()
    record = sim.step()
    assert len(f) >= 24 and not torch.equal(f.ends[:24], before)
    assert torch.equal(run.problem.obstacles.points, f.ends)
    assert torch.equal(run.problem.obstacles.tethered, f.tethered)
    omega = float(mean_azimuth(f.directions, f.uncapped))
    direction = run.problem.energy.terms["rear"].direction
    assert torch.allclose(direction, torch.tensor([0.0, math.cos(omega), math.sin(omega)], dtype=direction.dtype))
    assert any(e["kind"] in ("tether", "cap", "branch") for e in record.events)
    assert abs(omega) > 1e-3  # random directions off the plane: the rear did turn


def test_the_steered_azimuth_relaxes_towards_the_mean_and_is_checkpointed():
    # omega_s starts at the mean azimuth, then moves 1 - exp(-dt / tau) of the way to each new mean
    run = tm.build(tm.Scene.from_dict(small(**{"filaments.steer_rear": True, "filaments.steer_relaxation": 2.0})))
    process = next(p for p in run.processes if p.name == "filaments")
    f = process.filaments
    f.status[:] = TETHERED

    def tilt(angle):  # every direction at this azimuth in the (y, z) plane
        f.directions[:] = torch.tensor([0.0, math.cos(angle), math.sin(angle)], dtype=f.directions.dtype)

    tilt(0.1)
    d = process.steered_direction(0.1)
    assert float(process.omega) == pytest.approx(0.1, rel=1e-12)
    assert torch.allclose(d, torch.tensor([0.0, math.cos(0.1), math.sin(0.1)], dtype=d.dtype))
    tilt(0.3)
    process.steered_direction(0.1)
    step = 1 - math.exp(-0.1 / 2.0)
    assert float(process.omega) == pytest.approx(0.1 + step * 0.2, rel=1e-12)
    for _ in range(200):  # 20 s = 10 tau: it has reached the new mean
        process.steered_direction(0.1)
    assert float(process.omega) == pytest.approx(0.3, abs=0.3 * math.exp(-10) * 1.01)
    saved = process.state()
    process.omega.fill_(0.0)
    process.load_state(saved)
    assert float(process.omega) == float(saved["omega"])
    del saved["omega"]  # a checkpoint from before the relaxation: the next step starts it at the mean
    process.load_state(saved)
    tilt(-0.2)
    process.steered_direction(0.1)
    assert float(process.omega) == pytest.approx(-0.2, rel=1e-12)
    instant = tm.build(tm.Scene.from_dict(small(**{"filaments.steer_rear": True, "filaments.steer_relaxation": 0.0})))
    process = next(p for p in instant.processes if p.name == "filaments")
    process.filaments.status[:] = TETHERED
    process.filaments.directions[:] = torch.tensor([0.0, math.cos(0.3), math.sin(0.3)], dtype=torch.float64)
    process.steered_direction(0.1)
    process.filaments.directions[:] = torch.tensor([0.0, math.cos(0.1), math.sin(0.1)], dtype=torch.float64)
    process.steered_direction(0.1)
    assert float(process.omega) == pytest.approx(0.1, rel=1e-12)


def test_without_steering_the_rear_keeps_its_direction():
    run = tm.build(tm.Scene.from_dict(small(**{"filaments.steer_rear": False})))
    sim = tm.Simulation(run, t_end=0.2)
    sim.step()
    sim.step()
    assert run.problem.energy.terms["rear"].direction.tolist() == [0.0, 1.0, 0.0]


def test_a_rupture_by_the_tether_effect_untethers_its_filament():
    run = tm.build(tm.Scene.from_dict(small()))
    process = next(p for p in run.processes if p.name == "filaments")
    f, obstacles = process.filaments, run.problem.obstacles
    f.status[:4] = TETHERED
    process.sync_obstacles(run.problem)
    obstacles.untether(torch.arange(len(f)) == 2)  # what TetherRupture does when the tether breaks
    ruptures = next(p for p in run.processes if p.name == "filament_ruptures")
    assert ruptures.phase == "after" and ruptures.step(tm.StepContext(run.problem, 0.0, 0.1, run.generator)) == []
    assert f.status[:4].tolist() == [TETHERED, TETHERED, UNTETHERED, TETHERED]
    assert torch.equal(obstacles.tethered, f.tethered)


def test_a_filament_behind_the_rear_leaves_the_piece_capped_and_the_obstacles_keep_the_others_row_for_row():
    run = tm.build(tm.Scene.from_dict(quiet_filaments()))
    process = next(p for p in run.processes if p.name == "filaments")
    f, problem = process.filaments, run.problem
    with torch.no_grad():
        lowest = float(problem.membrane.boundary(problem.points_per_cell).points[:, 1].min())  # d = +y
    f.ends[3, 1] = lowest - 1.0   # 1 nm behind the rear lines: gone
    f.ends[5, 1] = lowest - 50.0  # far behind, and tethered: gone too
    f.ends[7, 1] = lowest + 1.0   # just ahead of them: stays
    f.status[5] = TETHERED
    f.status[9] = TETHERED
    process.sync_obstacles(problem)
    events = process.step(tm.StepContext(problem, 0.0, 0.1, run.generator))
    assert {"kind": "leave", "count": 2, "capped": 2} in [e.to_dict() for e in events]
    assert f.status[3] == CAPPED_STATUS and f.status[5] == CAPPED_STATUS and f.status[7] == UNTETHERED
    rows = torch.tensor([k for k in range(len(f)) if k not in (3, 5)])
    assert torch.equal(process.rows(), rows)
    assert torch.equal(problem.obstacles.points, f.ends[rows]) and torch.equal(problem.obstacles.ids, f.ids[rows])
    # a rupture of the obstacle of filament 9 (obstacle row 7, after the two that left) untethers filament 9
    problem.obstacles.untether(problem.obstacles.ids == f.ids[9])
    ruptures = next(p for p in run.processes if p.name == "filament_ruptures")
    ruptures.step(tm.StepContext(problem, 0.0, 0.1, run.generator))
    assert f.status[9] == UNTETHERED and torch.equal(problem.obstacles.tethered, f.tethered[rows])
    # leaving is for good, and the mask is checkpointed with the buffers
    f.ends[3, 1] = lowest + 10.0
    process.step(tm.StepContext(problem, 0.1, 0.1, run.generator))
    assert not bool(process.inside[3]) and len(problem.obstacles) == len(f) - 2
    again = tm.build(tm.Scene.from_dict(quiet_filaments()))
    copy_process = next(p for p in again.processes if p.name == "filaments")
    copy_process.load_state(process.state())
    assert torch.equal(copy_process.inside, process.inside)


def test_without_leave_at_rear_a_filament_behind_the_rear_stays_an_obstacle():
    run = tm.build(tm.Scene.from_dict(quiet_filaments(leave_at_rear=False)))
    process = next(p for p in run.processes if p.name == "filaments")
    f = process.filaments
    f.ends[3, 1] -= 1000.0
    events = process.step(tm.StepContext(run.problem, 0.0, 0.1, run.generator))
    assert not any(e.kind == "leave" for e in events) and len(run.problem.obstacles) == len(f)


def _states(data: dict, steps: int, restart_at: int | None = None):
    run = tm.build(tm.Scene.from_dict(data))
    sim = tm.Simulation(run)
    for k in range(steps):
        if restart_at is not None and k == restart_at:
            state = sim.state()
            run = tm.build(tm.Scene.from_dict(data))
            sim = tm.Simulation(run)
            sim.restore(state)
        sim.step()
    return sim.state()


def test_a_seed_repeats_the_run_and_a_restored_state_repeats_it_bitwise():
    from test_resume import assert_same

    data = small(count=16, t_end=0.3)
    a, b = _states(data, 4), _states(data, 4, restart_at=2)
    assert_same(a.to_dict(), b.to_dict())
    other = copy.deepcopy(data)
    other["seed"] = 1
    c = _states(other, 2)
    assert not torch.equal(c.processes["filaments"]["directions"][:16], a.processes["filaments"]["directions"][:16])


@pytest.fixture()
def relaxed_problem():
    """The small scene's problem after its relaxation, frozen."""
    run = tm.build(tm.Scene.from_dict(small()))
    tm.Simulation(run, t_end=0.2).step()
    run.problem.freeze()
    return run.problem


def test_the_contact_blocks_with_the_coupled_growth_equal_the_autograd_ones(relaxed_problem):
    """The closed-form contact blocks (optim.distance_blocks) take each end's growth-coupled term as a function
    of its own distance: against autograd through the geometry, at every barbed end of the relaxed piece."""
    problem = relaxed_problem
    assert "growth" in [e.name for e in problem.effects]
    mem, cb = problem.membrane, problem.contact.basis
    with torch.no_grad():
        derivs = mem.basis.evaluate(mem.periodic_part(), cb)
    auto = block_hessians(problem.contact_energy, derivs)
    closed = problem.contact_blocks(derivs)
    assert cb.phi.shape[1] > 10 and float(auto.abs().max()) > 1e-2
    assert torch.allclose(closed, auto, rtol=0, atol=1e-12 * float(auto.abs().max()))


def test_the_translation_unknown_has_the_right_gradient_and_newton_inverse(relaxed_problem):
    problem = relaxed_problem
    coords = TranslatingNormalCoordinates(problem.membrane, (0.0, 1.0, 0.0))
    coords.closure(problem.closure)
    g = coords.u.grad.clone()
    base, nu, t = coords.base.clone(), coords.normals.clone(), coords.direction.clone()

    def energy(u):
        x = base + u[:-1].reshape(base.shape[:-1])[..., None] * nu + u[-1] * t
        return functional_call(problem, {"membrane.control_points": x}, ())[0]

    u0 = torch.zeros_like(coords.u)
    eps = 1e-3
    e = torch.zeros_like(u0)
    e[-1] = eps
    fd = (energy(u0 + e) - energy(u0 - e)) / (2 * eps)  # central differences: O(eps^2) of the curvature
    assert float(g[-1]) == pytest.approx(float(fd), rel=1e-5)
    u1 = u0.clone().requires_grad_(True)
    (exact,) = torch.autograd.grad(energy(u1), u1)  # the chain rule through the test's own X(u)
    assert torch.allclose(g, exact, rtol=1e-10, atol=1e-12)
    hessian = torch.autograd.functional.hessian(energy, u0, vectorize=True)
    apply = coords.newton_inverse(problem, shift=1e-12)
    v = torch.randn(u0.shape, generator=torch.Generator().manual_seed(0), dtype=u0.dtype)
    mine = apply(v)
    # without P_sym (left out of the Hessian) and the shift, H mine = v
    exact = torch.linalg.solve(hessian, v)
    assert float(torch.linalg.vector_norm(mine - exact) / torch.linalg.vector_norm(exact)) < 1e-3


@pytest.mark.parametrize("about", ["centroid", "front"])
def test_the_rotation_unknown_has_the_right_gradient_and_newton_inverse(relaxed_problem, about):
    problem = relaxed_problem
    coords = TranslatingNormalCoordinates(problem.membrane, (0.0, 1.0, 0.0), rotation_axis=(1.0, 0.0, 0.0),
                                          rotation_centre=about)
    coords.closure(problem.closure)
    g = coords.u.grad.clone()
    base, nu = coords.base.clone(), coords.normals.clone()
    if about == "centroid":
        centre = base.reshape(-1, 3).mean(0)
    else:  # the hairpin's tip: the control-point row at s2 = L2/2, the foremost in y, near z = 0 (the sheets
        grid = problem.membrane.grid  # at +-90 nm; the relaxed ends break the symmetry a little)
        centre = base[:, round(grid.L2 / (2 * grid.h2)) + 1].mean(0)
        assert float(centre[1]) == pytest.approx(float(base[..., 1].max()), abs=0.1 * grid.h2)
        assert abs(float(centre[2])) < 1.0
    spin = torch.linalg.cross(torch.tensor([1.0, 0.0, 0.0], dtype=base.dtype).expand_as(base), base - centre, dim=-1)
    arm = float(spin.square().sum(-1).mean().sqrt())
    assert arm > 50.0  # nm: the RMS distance from the axis, which turns the angle into an arc length
    spin = spin / arm  # the unknown is the arc length at the RMS arm, so that its gradient is a force in pN

    def energy(u):
        x = base + u[:-2].reshape(base.shape[:-1])[..., None] * nu + u[-2] * torch.tensor([0.0, 1.0, 0.0],
                                                                                           dtype=base.dtype)
        x = x + u[-1] * spin  # a x (X - c) / R: a small rotation about x through c
        return functional_call(problem, {"membrane.control_points": x}, ())[0]

    u0 = torch.zeros_like(coords.u).requires_grad_(True)
    (exact,) = torch.autograd.grad(energy(u0), u0)
    assert torch.allclose(g, exact, rtol=1e-10, atol=1e-12) and float(g[-1].abs()) > 0
    hessian = torch.autograd.functional.hessian(energy, u0.detach(), vectorize=True)
    apply = coords.newton_inverse(problem, shift=1e-12)
    v = torch.randn(u0.shape, generator=torch.Generator().manual_seed(0), dtype=u0.dtype)
    reference = torch.linalg.solve(hessian, v)
    assert float(torch.linalg.vector_norm(apply(v) - reference) / torch.linalg.vector_norm(reference)) < 1e-3
    with pytest.raises(tm.SceneError, match="rotate: needs translate"):
        tm.Scene.from_dict(small(**{"solver.rotate": [1.0, 0.0, 0.0], "solver.translate": None}))
    with pytest.raises(tm.SceneError, match='rotate_about: "front" needs rotate'):
        tm.Scene.from_dict(small(**{"solver.rotate": None, "solver.rotate_about": "front"}))
    from torchmembrane.simulation.solver import make_coordinates

    run = tm.build(tm.Scene.from_dict(small(**{"solver.rotate": [1.0, 0.0, 0.0], "solver.rotate_about": about})))
    assert make_coordinates(run.problem, run.scene.solver).rotation_centre == about


def test_the_measures_of_a_circular_hairpin_are_its_radius_front_and_curvature():
    from torchmembrane.surfaces import Hairpin

    hp = Hairpin(L1=200.0, flat=300.0, turn=250.0, profile="circular")
    radius = 250.0 / math.pi
    centre = hp.fn(torch.zeros(1, dtype=torch.float64), torch.tensor([425.0], dtype=torch.float64))[0]

    def shifted(s1, s2):
        return hp.fn(s1, s2) - centre + torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64)

    mem = tm.Membrane.fit(shifted, 9, 49, 200.0, hp.L2, rule="radon7", q=1)
    assert front_position(mem) == pytest.approx(0.0, abs=0.05)
    assert thickness(mem, 150.0) == pytest.approx(2 * radius, rel=2e-3)
    assert edge_curvature(mem) == pytest.approx(1 / radius, rel=2e-2)
    assert math.isnan(thickness(mem, 1000.0))  # the sheets are only 300 nm long
    directions = torch.tensor([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0, 0, 1.0]],
                              dtype=torch.float64)
    ends = torch.tensor([[0.0, -10.0, 0.0], [0.0, -50.0, 0.0], [0.0, -99.0, 0.0], [0.0, -150.0, 0.0],
                         [0.0, 0.0, 0.0]], dtype=torch.float64)
    hist = orientation_histogram(directions, ends, torch.tensor([True, True, True, True, True]), 0.0)
    counts = dict(zip(hist["edges"][:-1], hist["counts"]))
    assert sum(hist["counts"]) == 3 and counts[0.0] == 1 and counts[40.0] == 1 and counts[-50.0] == 1


def test_the_experiment_writes_its_summary_figures_meshes_and_histograms(tmp_path):
    """experiments/lamellipodium.py on a small scene: summary lists, PNGs, PLY through trimesh, TensorBoard."""
    import subprocess
    import sys

    import trimesh
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    data = small(count=16, t_end=0.3)
    data["output"].update(figures=True, tensorboard=True)
    scene = tmp_path / "small.toml"
    scene.write_text(to_toml(data))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "lamellipodium.py"), "--out", str(out),
                           "--scene", str(scene), "--no-progress"], capture_output=True, text=True, timeout=900)
    assert proc.returncode in (0, 3), proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    n = len(summary["time"])
    assert n == len(list((out / "trajectory").glob("step_*.pt"))) >= 4
    for key in ("thickness", "front", "protrusion_speed", "leading_edge_curvature", "n_tethered", "n_untethered",
                "n_capped"):
        assert len(summary[key]) == n, key
    assert summary["thickness"][0] == pytest.approx(180.0, rel=0.15)  # 2 x 90 nm at the start, relaxed on 7 x 13
    assert all(a + b + c >= 16 for a, b, c in zip(summary["n_tethered"], summary["n_untethered"],
                                                     summary["n_capped"]))
    assert set(summary["orientation_hist"]) == {"0.15", "0.3"}  # the requested times, the middle and the end
    assert summary["orientation_hist"]["0.15"]["time"] in (0.1, 0.2)  # the recorded step nearest 0.15 s
    assert summary["orientation_hist"]["0.3"]["time"] == 0.3
    for name in ("series", "fig8", "orientation"):
        with Image.open(out / "figures" / f"{name}.png") as image:
            assert image.size[0] > 400 and len(np.unique(np.asarray(image.convert("L")))) > 20
    from torchmembrane.io.render import membrane_at

    mesh = trimesh.load(out / "meshes" / "fig8_t0.3.ply")
    filaments = summary["n_tethered"][-1] + summary["n_untethered"][-1] + summary["n_capped"][-1]
    membrane_faces = len(membrane_at(out, n - 1).to_trimesh().faces)
    assert len(mesh.faces) == membrane_faces + 24 * filaments  # a 6-sided cylinder per filament: 24 triangles
    acc = EventAccumulator(str(out / "tensorboard" / "lamellipodium"), size_guidance={"histograms": 0}).Reload()
    assert "filaments/orientation_deg" in acc.Tags()["histograms"]
    assert len(acc.Scalars("lamellipodium/front")) == n


# ---------------------------------------------------------------------- hard cases (docs/hard-cases.md)
def quiet_filaments(**changes) -> dict:
    """The small scene with every filament process off unless ``changes`` switch it on."""
    data = small()
    data["filaments"].update({"k_p_max": 0.0, "k_br_max": 0.0, "p_cap": 0.0, "k_tether": 0.0, **changes})
    return data


def test_barbed_ends_exactly_on_the_membrane_push_nothing_and_then_grow_into_it():
    data = small(count=24)
    data["filaments"]["depth"] = 0.0
    run = tm.build(tm.Scene.from_dict(data))
    process = next(p for p in run.processes if p.name == "filaments")
    run.problem.freeze()
    d, _ = run.problem.contact_distances()
    forces = run.problem.net_obstacle_forces()
    assert float(d.abs().max()) < 0.05 and bool(torch.isfinite(forces).all())  # on the spline, to its fit
    before = process.filaments.ends.clone()
    sim = tm.Simulation(run, t_end=0.1)
    sim.step()
    record = sim.step()
    assert all(math.isfinite(v) for v in record.parts.values())
    assert float(torch.linalg.vector_norm(process.filaments.ends[:24] - before, dim=-1).max()) > 1.0
    assert max(record.obstacle_forces) > 0  # they push once grown


def test_ten_thousand_filaments_take_one_vectorized_step():
    data = small(count=10_000)
    run = tm.build(tm.Scene.from_dict(data))
    process = next(p for p in run.processes if p.name == "filaments")
    events = process.step(tm.StepContext(run.problem, 0.0, 0.1, run.generator))
    f = process.filaments
    assert len(f) >= 10_000 and bool(torch.isfinite(f.ends).all())
    assert torch.equal(run.problem.obstacles.points, f.ends)
    counts = {e.kind: e.data["count"] for e in events}
    assert counts.get("branch", 0) == len(f) - 10_000


def test_every_filament_capped_is_a_still_network_and_the_solve_goes_on():
    data = quiet_filaments(k_p_max=120.0, k_br_max=1.2)  # growth and branching on: capped ones do neither
    run = tm.build(tm.Scene.from_dict(data))
    process = next(p for p in run.processes if p.name == "filaments")
    process.filaments.status[:] = CAPPED_STATUS
    process.sync_obstacles(run.problem)
    sim = tm.Simulation(run, t_end=0.2)
    sim.step()
    before = process.filaments.state()
    record = sim.step()
    after = process.filaments.state()
    assert all(torch.equal(before[k], after[k]) for k in before)
    direction = run.problem.energy.terms["rear"].direction
    assert direction.tolist() == [0.0, 1.0, 0.0]  # no uncapped filament: omega = 0
    assert all(math.isfinite(v) for v in record.parts.values())  # (convergence: see docs/hard-cases.md)


def test_the_whole_band_s_tethers_break_in_one_step_and_the_run_goes_on():
    # with nothing holding its front, the piece's rigid modes (the translation, the rotation about the
    # front) are resisted by the rear alone: the solve needs 31 outer iterations here (8 without the
    # rotation), so it gets 40 instead of the scene's 20 (docs/hard-cases.md)
    data = quiet_filaments()
    data["solver"]["max_outer"] = 40
    run = tm.build(tm.Scene.from_dict(data))
    sim = tm.Simulation(run, t_end=0.3)
    sim.step()
    process = next(p for p in run.processes if p.name == "filaments")
    f = process.filaments
    run.problem.freeze()
    _, normals = run.problem.contact_distances()
    f.status[:] = TETHERED
    f.ends -= 10.0 * normals  # 11 nm inside: every tether past its cap d_c = F_max / mu_tether = 2 nm
    process.sync_obstacles(run.problem)
    record = sim.step()  # the filament step sees mu_tether d = 11 pN > F_max on every one (paper 5.2)
    assert {"kind": "untether", "count": len(f), "force": len(f), "band": 0} in record.events
    assert int(f.tethered.sum()) == 0 and int(run.problem.obstacles.tethered.sum()) == 0
    assert all(math.isfinite(v) for v in record.parts.values()) and record.converged
    assert record.outer_iterations <= 40
    later = sim.step()
    assert all(math.isfinite(v) for v in later.parts.values())
    assert not any(e["kind"] in ("untether", "rupture") for e in later.events)


@pytest.mark.parametrize("section, key, value, message", [
    ("filaments", "k_br_max", -1.0, "filaments.k_br_max"),
    ("filaments", "branch_angle", 0.0, "filaments.branch_angle"),
    ("effects", "leading_edge", {"width": 900.0, "kappa_bar": 0.0111}, "effects.leading_edge.width"),
])
@pytest.mark.parametrize("command", ["run", "experiment"])
def test_bad_lamellipodium_input_exits_2_naming_the_parameter_and_writes_nothing(tmp_path, section, key, value,
                                                                                 message, command):
    import subprocess
    import sys

    data = small()
    data[section][key] = value
    scene = tmp_path / "bad.toml"
    scene.write_text(to_toml(data))
    out = tmp_path / "run"
    if command == "run":
        argv = [sys.executable, "-m", "torchmembrane", "run", str(scene), "--out", str(out), "--no-progress"]
    else:
        argv = [sys.executable, str(ROOT / "experiments" / "lamellipodium.py"), "--scene", str(scene), "--out",
                str(out), "--no-progress"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and not out.exists()


@pytest.mark.slow
def test_a_killed_and_resumed_lamellipodium_repeats_the_uninterrupted_run_bitwise(tmp_path):
    """SIGKILL mid-run and --resume (tests/test_resume.py's kill_and_resume): the filaments, their generator
    draws and the membrane come back bit for bit."""
    from test_resume import kill_and_resume

    data = small(count=16, t_end=0.6)
    scene = tmp_path / "lam.toml"
    scene.write_text(to_toml(data))
    kill_and_resume(scene, tmp_path / "A", tmp_path / "B", done_codes=(0, 3))


@pytest.mark.parametrize("axis", [None, (1.0, 0.0, 0.0)])
def test_the_modes_border_from_the_hessian_blocks_equals_the_whole_energys_hessian_vector_product(relaxed_problem,
                                                                                                   axis):
    problem = relaxed_problem
    coords = TranslatingNormalCoordinates(problem.membrane, (0.0, 1.0, 0.0), rotation_axis=axis)
    border_ref, corner_ref = coords.translation_column(problem)  # autograd through the whole energy
    border, corner = problem.exact_hessian(coords.directions(), coords.reduction(), modes=coords._fields).modes
    assert float(border_ref.abs().max()) > 1.0  # the contacts and the rear resist a translation
    assert torch.allclose(border, border_ref, rtol=0, atol=1e-9 * float(border_ref.abs().max()))
    assert torch.allclose(corner, corner_ref, rtol=1e-9, atol=1e-9 * float(corner_ref.abs().max()))
