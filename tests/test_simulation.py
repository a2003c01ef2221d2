"""The time loop as a library: the state as a value, and any closure-based torch optimizer through one interface."""
from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest
import torch

import torchmembrane as tm

ROOT = Path(__file__).resolve().parents[1]


def small_minimal(t_end: float = 0.3) -> tm.Scene:
    data = tomllib.loads((ROOT / "experiments" / "scenes" / "minimal.toml").read_text())
    data = copy.deepcopy(data)
    data["membrane"].update(n1=9, n2=9, q=2)
    data["time"]["t_end"] = t_end
    return tm.Scene.from_dict(data)


def strip(record: tm.StepRecord) -> dict:
    return {k: v for k, v in record.to_dict().items() if k != "wall_time"}


def test_a_restored_state_repeats_the_run_bitwise():
    sim = tm.Simulation(tm.build(small_minimal()))
    first = [sim.step(), sim.step()]
    state = sim.state()
    rest = [strip(r) for r in sim]
    assert len(first) == 2 and len(rest) == 2 and sim.done
    other = tm.Simulation(tm.build(small_minimal()))  # a fresh build, as a resumed run has
    other.restore(tm.SimulationState.from_dict(copy.deepcopy(state.to_dict())))
    assert (other.step_index, other.time) == (1, pytest.approx(0.1))
    assert [strip(r) for r in other] == rest
    assert torch.equal(other.run.membrane.control_points, sim.run.membrane.control_points)


def test_a_state_of_another_run_is_refused():
    state = tm.Simulation(tm.build(small_minimal())).state()
    state.processes["extra"] = {}
    with pytest.raises(ValueError, match="the state has processes"):
        tm.Simulation(tm.build(small_minimal())).restore(state)


def test_torch_lbfgs_solves_through_the_same_interface():
    """solve() takes torch.optim.LBFGS as it takes ours: the same minimum, within the tolerance."""
    from torchmembrane.simulation.sections import SolverConfig
    from torchmembrane.simulation.solver import make_coordinates, make_optimizer, solve
    from torchmembrane.testing import perturbed_membrane

    energies = {}
    for name in ("ours", "torch"):
        mem = perturbed_membrane(5, 5, amplitude=3.0, seed=2, q=2)
        problem = tm.QuasistaticProblem.of(mem, {"bending": {"mu_bend": 1.0}, "mesh": {"mu_mesh": 1.0}})
        with torch.no_grad():  # away from the reference parametrization, so the mesh term has work to do
            mem.control_points.add_(0.5 * torch.randn(mem.control_points.shape, dtype=torch.float64,
                                                      generator=torch.Generator().manual_seed(3)))
        config = SolverConfig(grad_tol=1e-3, max_iter=300, max_outer=3)
        coords = make_coordinates(problem, config)
        optimizer = make_optimizer(coords, config) if name == "ours" else torch.optim.LBFGS(
            [coords.parameter], max_iter=300, history_size=10, tolerance_change=0.0, line_search_fn="strong_wolfe")
        summary = solve(problem, optimizer, config, coords)
        assert summary.converged, (name, summary.reason)
        energies[name] = (float(problem()[0].detach()), summary.iterations)
    assert energies["torch"][0] == pytest.approx(energies["ours"][0], rel=1e-3)
    assert energies["torch"][1] > energies["ours"][1]  # no preconditioner


def test_a_simulation_takes_an_optimizer_factory():
    """Simulation(run, optimizer=factory): the factory gets the unknowns, and its work is counted."""
    made = []

    def factory(params):
        made.append(params)
        return torch.optim.LBFGS(params, max_iter=3)

    run = tm.build(small_minimal(0.1))
    settings = run.settings.model_copy(update={"max_outer": 2})
    sim = tm.Simulation(run, optimizer=factory, settings=settings)
    assert made == [[sim.coordinates.parameter]] and isinstance(sim.optimizer, torch.optim.LBFGS)
    records = list(sim)
    assert [r.step for r in records] == [0, 1]
    assert all(0 < r.iterations <= 3 * 2 and r.outer_iterations == 2 for r in records)
    assert not any(r.converged for r in records)  # 3 iterations cannot reach 1e-4 of the force scale


def test_times_are_whole_multiples_of_dt_not_accumulated_floats():
    """0.1 + 0.1 + 0.1 is 0.30000000000000004 in floats; the loop counts in fractions of dt."""
    sim = tm.Simulation(tm.build(small_minimal(t_end=0.3)))
    times = [record.time for record in sim]
    assert times == [0.0, 0.1, 0.2, 0.3]
    state = sim.state()
    assert state.exact_time == (3, 10)
    other = tm.Simulation(tm.build(small_minimal(t_end=0.3)))
    other.restore(tm.SimulationState.from_dict({k: v for k, v in state.to_dict().items() if k != "exact_time"}))
    assert other.time == 0.3 and other.done  # a checkpoint without the fraction: from the decimal time
