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


class _AtTheSolve(Exception):
    """Raised in place of the solve, once its start and the problem there are read."""


def _problem_at_the_solve(state, data: dict, predict: bool, probe: torch.Tensor | None):
    """From ``state``, one step up to its solve, with or without the predictor: the control points the solve
    would start from, and the frozen problem's energy and gradient at ``probe`` (control points) if given."""
    data = copy.deepcopy(data)
    data["solver"]["predict_translation"] = predict
    run = tm.build(tm.Scene.from_dict(data))
    sim = tm.Simulation(run)
    state = copy.deepcopy(state)
    if not predict:
        state.processes.pop("translation_predictor")
    sim.restore(state)
    seen = {}

    def solve():
        seen["start"] = run.membrane.control_points.detach().clone()
        if probe is not None:
            with torch.no_grad():
                run.membrane.control_points.copy_(probe)
            run.problem.freeze()
            total, _ = run.problem.closure()
            seen["energy"], seen["gradient"] = total, run.membrane.control_points.grad.clone()
        raise _AtTheSolve

    sim.solve = solve
    with pytest.raises(_AtTheSolve):
        sim.step()
    return seen


def test_the_predictor_moves_the_start_of_the_solve_and_leaves_its_problem():
    """The predictor changes where a solve starts, not what it solves.  From one state, the step with and the
    step without it: the solve's starts differ by one rigid translation along the solver's direction, and the
    frozen problems are the same function (their energy and gradient agree at a common point), so they have
    the same equilibria.

    The ends of the two full solves are not compared: on this 7 x 13 grid with 16 ends the rotation about the
    front is a soft mode with more than one minimum, and at a 100-fold tighter tolerance the two solves
    ended 0.5 nm apart on one machine but 4.3-5.2 nm apart, 60 pN nm in energy, on another, where round-off
    picked the minimum.  How many outer iterations the predictor saves is measured in
    benchmarks/bench_lamellipodium.py, not asserted here."""
    data = small(count=16, t_end=0.6)
    sim = tm.Simulation(tm.build(tm.Scene.from_dict(data)))
    for _ in range(3):  # the relaxation and two steps: the predictor has a velocity
        sim.step()
    state = sim.state()
    assert torch.isfinite(state.processes["translation_predictor"]["last"]).all()
    plain = _problem_at_the_solve(state, data, False, None)["start"]
    predicted = _problem_at_the_solve(state, data, True, plain)
    unpredicted = _problem_at_the_solve(state, data, False, plain)
    shift = predicted["start"] - plain  # (n1 - 1, n2 + 2, 3)
    direction = torch.tensor(data["solver"]["translate"], dtype=shift.dtype)
    along = shift @ direction
    assert float(along.mean()) > 1.0  # nm: the front advanced in the last steps, so the start moves on
    assert torch.allclose(shift, along[..., None] * direction, rtol=0, atol=1e-12)  # along the direction only
    assert float(along.max() - along.min()) < 1e-9  # and rigidly
    assert torch.equal(predicted["energy"], unpredicted["energy"])
    assert torch.equal(predicted["gradient"], unpredicted["gradient"])
