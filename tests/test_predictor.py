"""The translation predictor (simulation.predictor): the shift it makes, and that a lamellipodium's
solves reach the same shapes from it in fewer outer iterations."""
from __future__ import annotations

import copy

import pytest
import torch

import torchmembrane as tm
from torchmembrane.process import StepContext
from torchmembrane.simulation.predictor import TranslationPredictor

from test_lamellipodium import small


def test_the_predictor_moves_the_membrane_by_the_last_steps_velocity_times_dt():
    run = tm.build(tm.Scene.from_dict(small()))
    membrane = run.membrane
    predictor = TranslationPredictor([0.0, 2.0, 0.0])  # normalized to +y
    ctx = lambda dt: StepContext(run.problem, 0.0, dt, run.generator)  # noqa: E731
    start = membrane.control_points.detach().clone()
    c0 = predictor.offset(membrane)
    predictor.step(ctx(0.1))  # the first step predicts nothing
    assert torch.equal(membrane.control_points, start)
    with torch.no_grad():  # the solve of that step advanced the membrane by 3 nm along y
        membrane.control_points[..., 1] += 3.0
    assert predictor.offset(membrane) == pytest.approx(c0 + 3.0, abs=1e-9)
    before = membrane.control_points.detach().clone()
    predictor.step(ctx(0.05))  # half the step: half the advance, 30 nm/s x 0.05 s
    moved = membrane.control_points.detach() - before
    assert torch.allclose(moved[..., 1], torch.full_like(moved[..., 1], 1.5), atol=1e-9)
    assert float(moved[..., [0, 2]].abs().max()) == 0.0
    with torch.no_grad():
        g = membrane()
    assert bool(torch.isfinite(g.points).all())


def test_the_scene_builds_it_only_with_a_translation_and_the_flag_turns_it_off():
    names = lambda data: {p.name for p in tm.build(tm.Scene.from_dict(data)).processes}  # noqa: E731
    assert "translation_predictor" in names(small())
    assert "translation_predictor" not in names(small(**{"solver.predict_translation": False}))
    data = small()
    for key in ("translate", "rotate", "rotate_about"):  # the rotation needs the translation
        del data["solver"][key]
    assert "translation_predictor" not in names(data)


def _one_step_from(state, data: dict, predict: bool):
    """The surface points (N, 3) after one step from ``state``, with or without the predictor; the record."""
    data = copy.deepcopy(data)
    data["solver"]["predict_translation"] = predict
    run = tm.build(tm.Scene.from_dict(data))
    sim = tm.Simulation(run)
    state = copy.deepcopy(state)
    if not predict:
        state.processes.pop("translation_predictor")
    sim.restore(state)
    record = sim.step()
    with torch.no_grad():
        return run.membrane().points, record


@pytest.mark.slow
def test_with_the_predictor_a_step_reaches_the_same_shape_within_the_solve_tolerance():
    """The predictor changes where a solve starts, not where it ends.  From one state, one step with and one
    without it: the shapes differ by what the solver's tolerances allow, so a 100-fold tighter tolerance
    brings them closer (a predictor that changed the equilibrium would keep them apart).  How many outer
    iterations it saves is measured in benchmarks/bench_lamellipodium.py, not asserted here."""
    gaps = []
    # the rotation about the front is a soft mode on this 7 x 13 grid with 16 ends: the fixed point needs
    # 23-27 outer iterations at the scene's tolerance (11 without the rotation) and 35-49 at the tight one,
    # and the two loose shapes end 5.2 nm apart (0.09 nm without it); 0.5 nm at the tight tolerance
    for tolerances in ({"max_outer": 40}, {"grad_tol": 4e-5, "fixed_point_tol": 1e-3, "max_outer": 80}):
        data = small(count=16, t_end=0.6)
        data["solver"].update(tolerances)
        sim = tm.Simulation(tm.build(tm.Scene.from_dict(data)))
        for _ in range(3):  # the relaxation and two steps: the predictor has a velocity
            sim.step()
        state = sim.state()
        assert torch.isfinite(state.processes["translation_predictor"]["last"]).all()
        (a, ra), (b, rb) = (_one_step_from(state, data, predict) for predict in (True, False))
        assert ra.converged and rb.converged
        gaps.append(float((a - b).norm(dim=-1).max()))
    loose, tight = gaps
    assert tight < 0.5 * loose, gaps
