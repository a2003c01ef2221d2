"""The fixed point's stopping test: a contact that carries no force does not hold the solve back."""
from __future__ import annotations

import pytest
import torch

from torchmembrane.membrane import Membrane
from torchmembrane.obstacles import Obstacles
from torchmembrane.simulation.problem import QuasistaticProblem


def two_obstacles(tethered=(False, False)):
    """A flat 100 x 100 nm sheet in z = 0 and two obstacles: one 0.5 nm beyond it (pushed), one 20 nm inside."""
    mem = Membrane(6, 6, 100.0, 100.0)
    with torch.no_grad():
        geo = mem.evaluate(torch.tensor([[30.0, 40.0], [70.0, 60.0]], dtype=torch.float64))
    points = torch.stack([geo.points[0] + 0.5 * geo.normals[0], geo.points[1] - 20.0 * geo.normals[1]])
    obstacles = Obstacles(points, torch.tensor(tethered))
    effects = {"bending": {"mu_bend": 82.0}, "push": {"mu_push": 1.0},
               "tether": {"mu_tether": 1.0, "f_max": 2.0}}
    return QuasistaticProblem.of(mem, effects, obstacles), points


def test_only_the_contacts_that_carry_a_force_are_loaded():
    problem, _ = two_obstacles()
    problem.freeze()
    assert problem.distances()[0] < 0 < problem.distances()[1]  # pushed, and free inside the cell
    assert problem.contact_loads().tolist() == [True, False]
    problem, _ = two_obstacles(tethered=(False, True))  # a tether 20 nm long pulls with f_max: capped, no force
    problem.freeze()
    assert problem.contact_loads().tolist() == [True, False]


def test_a_forceless_contact_moving_leaves_the_fixed_point_test_and_a_loaded_one_does_not():
    problem, points = two_obstacles()
    assert problem.freeze() == float("inf")
    shift = torch.tensor([3.0, 2.0, 0.0], dtype=points.dtype)
    problem.obstacles.move_to(torch.stack([points[0], points[1] + shift]))  # the free one moves 3.6 nm
    assert problem.freeze() == 0.0
    problem.obstacles.move_to(torch.stack([points[0] + shift, points[1] + shift]))  # now the pushed one
    moved = problem.freeze()
    assert abs(moved - float(torch.linalg.vector_norm(shift[:2]))) < 1e-6  # a flat sheet: s moves with x, y


def test_after_a_freeze_the_gradient_is_that_of_the_energy_with_the_true_distances():
    """The envelope theorem behind fixed_point_test = "gradient": the energy reads a contact only through
    its distance, stationary in the contact point, so at fresh contacts the frozen-contact gradient is the
    gradient of E(X) with every contact re-projected.  Checked by central differences of that E on a bumpy
    sheet with two pushed obstacles and a stretched tether."""
    from torchmembrane.testing import perturbed_membrane

    mem = perturbed_membrane(6, 6, x_max=100.0, L2=100.0, amplitude=4.0, seed=5)
    with torch.no_grad():
        geo = mem.evaluate(torch.tensor([[30.0, 40.0], [70.0, 60.0], [50.0, 25.0]], dtype=torch.float64))
    points = geo.points + torch.tensor([0.8, 1.5, -3.0], dtype=torch.float64)[:, None] * geo.normals
    points = points + torch.tensor([[1.0, -0.5, 0.0], [0.0, 0.7, 0.0], [0.3, 0.2, 0.0]], dtype=torch.float64)
    obstacles = Obstacles(points, torch.tensor([False, False, True]))
    effects = {"bending": {"mu_bend": 82.0}, "push": {"mu_push": 1.0}, "tether": {"mu_tether": 1.0, "f_max": 20.0}}
    problem = QuasistaticProblem.of(mem, effects, obstacles)
    problem.freeze()
    d = problem.distances()
    assert d[0] < 0 and d[1] < 0 and 0 < d[2] < 20.0  # both pushes and the tether carry a force
    x0 = mem.control_points.detach().clone()
    mem.zero_grad()
    problem()[0].backward()
    gradient = mem.control_points.grad.detach().clone()
    direction = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def true_energy(t: float) -> float:  # E with the contacts re-projected at X0 + t v
        with torch.no_grad():
            mem.control_points.copy_(x0 + t * direction)
        problem.freeze()
        with torch.no_grad():
            return float(problem()[0])

    h = 1e-4
    central = (true_energy(h) - true_energy(-h)) / (2 * h)
    frozen = float((gradient * direction).sum())
    assert abs(central - frozen) <= 1e-6 * abs(frozen), (central, frozen)


def _history(points) -> list[torch.Tensor]:
    """Per freeze, (M, 2) contact parameters from a list of per-freeze lists of (s1, s2)."""
    return [torch.tensor(p, dtype=torch.float64) for p in points]


def test_contacts_jumping_between_two_places_are_a_cycle_and_a_converging_oscillation_is_not():
    from torchmembrane.simulation.solver import contact_cycle

    loaded = torch.tensor([True, True])
    # end 1 jumps 25 nm back and forth (as the lamellipodium's ends at the band's edge); end 0 sits still
    jumping = _history([[[10.0, 50.0], [100.0, 288.0 + 25.0 * (k % 2) + 0.01 * k]] for k in range(5)])
    period, back, last = contact_cycle(jumping, loaded, x_max=500.0, floor=1e-3)
    assert period == 2 and back == pytest.approx(0.02) and last == pytest.approx(25.0 - 0.01)
    # the same moves with contraction r = -0.5 each freeze converge: never within a tenth of the last move
    converging = _history([[[10.0, 50.0], [100.0, 300.0 + 25.0 * (-0.5) ** k]] for k in range(8)])
    assert all(contact_cycle(converging[:k], loaded, 500.0, 1e-3) is None for k in range(1, 9))
    # a contact that carries no force may do what it likes; moves below the floor are converged
    assert contact_cycle(jumping, torch.tensor([True, False]), 500.0, 1e-3) is None
    assert contact_cycle(jumping, loaded, 500.0, floor=30.0) is None


def test_a_contact_that_crosses_the_seam_and_back_is_measured_across_it():
    from torchmembrane.simulation.solver import contact_cycle

    # s1 alternates 499.5 <-> 0.5 with x_max 500: 1 nm moves, not 499 nm ones, and it is a cycle of those
    seam = _history([[[499.5 if k % 2 else 0.5, 40.0]] for k in range(4)])
    period, back, last = contact_cycle(seam, torch.tensor([True]), 500.0, 1e-3)
    assert (period, back) == (2, 0.0) and last == pytest.approx(1.0)
    assert contact_cycle(seam, torch.tensor([True]), 500.0, floor=1.5) is None


def test_stop_on_cycle_is_a_solver_option_that_can_be_turned_off():
    from torchmembrane.simulation.sections import SolverConfig

    assert SolverConfig().stop_on_cycle is True
    assert SolverConfig(stop_on_cycle=False).stop_on_cycle is False
    with pytest.raises(ValueError, match="stop_on_cycle"):
        SolverConfig(stop_on_cycle="sometimes")


def _solve_with_jumping_contact(stop_on_cycle: bool, shift: float = 3.0, **solver):
    """The minimal scene with its obstacle 5 nm beyond the sheet, whose contact is made to jump 2 ``shift`` (nm)
    back and forth in s1 at every freeze, between two fixed places (as an end's closest point between two places
    at the band's edge); ``solver`` updates the scene's [solver]."""
    from pathlib import Path

    from torchmembrane.simulation.build import build
    from torchmembrane.simulation.problem import ContactPoints
    from torchmembrane.simulation.scene import Scene, load_scene
    from torchmembrane.simulation.solver import make_coordinates, make_optimizer, solve

    data = load_scene(Path(__file__).resolve().parents[1] / "experiments" / "scenes" / "minimal.toml").to_dict()
    data["solver"].update(stop_on_cycle=stop_on_cycle, max_outer=8, method="newton", **solver)  # as the lamellipodium
    data["obstacles"][0]["position"][2] = 5.0  # beyond the sheet at z = 0: it pushes
    run = build(Scene.from_dict(data))
    problem, closest, freezes = run.problem, run.problem.contacts, []

    places = []

    def jumping():  # two fixed places either side of the first closest point, 6 nm apart in s1
        contact = closest()
        if not places:
            for side in (-shift, shift):
                place = contact.params.clone()
                place[0, 0] += side
                places.append(place)
        freezes.append(places[len(freezes) % 2])
        return ContactPoints(problem.membrane.basis.at(freezes[-1]), contact.images)

    problem.contacts = jumping
    coordinates = make_coordinates(problem, run.settings)
    return solve(problem, make_optimizer(coordinates, run.settings), run.settings, coordinates), len(freezes)


def test_a_solve_whose_contact_jumps_back_and_forth_stops_on_the_cycle_unconverged():
    summary, freezes = _solve_with_jumping_contact(stop_on_cycle=True)
    assert not summary.converged and "cycle with period 2" in summary.reason
    assert freezes <= 6  # the cycle seen at two freezes in a row, not the 8 outer iterations
    summary, freezes = _solve_with_jumping_contact(stop_on_cycle=False)
    assert not summary.converged and summary.outer_iterations == 8 and freezes == 9


def _solve_with_jittering_contact(fixed_point_test: str):
    """The minimal scene (its L-BFGS solver) whose contact moves 3e-7 nm back and forth in s1 at every freeze,
    as the inverse tube's contacts did at round-off, with the move tolerance below that (1e-9 nm)."""
    from pathlib import Path

    from torchmembrane.simulation.build import build
    from torchmembrane.simulation.problem import ContactPoints
    from torchmembrane.simulation.scene import Scene, load_scene
    from torchmembrane.simulation.solver import make_coordinates, make_optimizer, solve

    data = load_scene(Path(__file__).resolve().parents[1] / "experiments" / "scenes" / "minimal.toml").to_dict()
    data["solver"].update(max_outer=12, fixed_point_tol=1e-9, fixed_point_test=fixed_point_test)
    data["obstacles"][0]["position"][2] = 5.0  # beyond the sheet at z = 0: it pushes
    run = build(Scene.from_dict(data))
    problem, closest, freezes = run.problem, run.problem.contacts, []

    def jittering():
        contact = closest()
        params = contact.params.clone()
        params[0, 0] += 3e-7 * (len(freezes) % 2)
        freezes.append(params)
        return ContactPoints(problem.membrane.basis.at(params), contact.images)

    problem.contacts = jittering
    coordinates = make_coordinates(problem, run.settings)
    return solve(problem, make_optimizer(coordinates, run.settings), run.settings, coordinates)


def test_contacts_that_jitter_under_a_converged_gradient_are_not_a_cycle():
    # |g| falls to 4e-8 pN (tolerance 1.6e-4) while the contact alternates by 3e-7 nm: a period-2 return
    # within a tenth of the move, but the cycle stop only judges while |g| is above its tolerance, so the
    # move test decides: unconverged after all 12 outer iterations, not stopped as a cycle.  Without the
    # |g| condition the inverse tube's tight solves were refused their gradient.
    summary = _solve_with_jittering_contact("moves")
    assert not summary.converged and summary.outer_iterations == 12
    assert "cycle" not in summary.reason and summary.grad_norm < 1.6e-4
    summary = _solve_with_jittering_contact("gradient")  # the gradient test ends it at the first freeze with |g| low
    assert summary.converged and summary.outer_iterations <= 3


def test_a_contact_that_jitters_below_the_projection_precision_is_no_cycle():
    """Under a fixed-point tolerance tighter than the closest points are known (distance.PROJECTION_TOL cells), a
    contact that jitters back and forth below that precision is the projection's stop, not a cycle: a tight solve
    (the implicit gradient's finite differences) went on stopping as cycling at 1.1e-10 nm moves."""
    from torchmembrane.distance import PROJECTION_TOL

    h = 20.0  # nm, below the minimal scene's grid spacing (400 nm over 16 cells)
    shift = 0.2 * PROJECTION_TOL * h  # jumps of 0.4 of the precision
    summary, freezes = _solve_with_jumping_contact(True, shift, fixed_point_tol=1e-14, grad_tol=1e-14)
    assert "cycle" not in summary.reason and freezes == 9  # every outer iteration ran
    summary, _ = _solve_with_jumping_contact(True, 50 * shift, fixed_point_tol=1e-14, grad_tol=1e-14)
    assert "cycle with period 2" in summary.reason  # jumps of 20 times the precision still are a cycle
