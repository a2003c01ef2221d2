"""The implicit gradient of an equilibrium (torchmembrane.implicit) against central finite differences of
full solves, for every parameter kind, on the minimal scene and a small tube (normal unknowns in a held
chart, and free control points against the ordinary solver), with rigid modes on the minimal scene and, against
the residual's local roots, on the lamellipodium; its refusals (an indefinite Hessian, a contact at a tether's
cap) and the gradient of a trajectory."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

import torchmembrane as tm
from torchmembrane.implicit import Equilibrium, EquilibriumError, directional_difference, local_root, trajectory
from torchmembrane.implicit.adjoint import hessian_extremes
from torchmembrane.implicit.finite_difference import relative_error
from torchmembrane.simulation.coordinates import ControlPointCoordinates
from torchmembrane.testing import pushed_minimal_data

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
from tube_probe import tube_scene  # noqa: E402

TOL = 1e-5  # the bound on the relative error against finite differences
STEP = 1e-3  # central differences: the relative step of a parameter (nm for a position)


def f64(value) -> torch.Tensor:
    return torch.tensor(value, dtype=torch.float64)


def minimal_data(n: int = 9) -> dict:
    return pushed_minimal_data(n)


def tight(run, **extra):
    """Newton solves to the round-off floor: the finite differences need them."""
    update = dict(method="newton", newton_shift=1e-12, grad_tol=1e-9, fixed_point_tol=1e-10, max_outer=200)
    update.update(extra)
    return run.settings.model_copy(update=update)


def loading(shape, seed: int, z_only: bool = False) -> torch.Tensor:
    c = torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    if z_only:
        c[..., :2] = 0.0
    return c


def direction_of(value: torch.Tensor) -> torch.Tensor:
    if value.dim() == 0:
        return torch.ones_like(value)
    d = torch.zeros_like(value)
    d[0] = torch.tensor([0.3, -0.5, 1.0], dtype=value.dtype)
    return d


def check_against_differences(eq, fd_eq, values, grads, loss_weights, start):
    """Every parameter's directional derivative: implicit against central differences; the errors."""
    # every difference's solve starts from the same frozen contacts, those at ``start``: a solve's first freeze
    # projects from the contacts the last solve left, and its fixed-point test reads their move, so each
    # difference would otherwise depend on the order of the solves before it (and F_max's, which no term reads,
    # would not vanish)
    problem = fd_eq.problem
    frozen = problem.contact, problem.loaded

    def loss(v):
        problem.contact, problem._loaded = frozen
        with torch.no_grad():
            return float((loss_weights * fd_eq(v, start)).sum())

    errors = {}
    for i, name in enumerate(eq.names):
        d = [torch.zeros_like(v) for v in values]
        d[i] = direction_of(values[i])
        h = STEP * (float(values[i].abs()) if values[i].dim() == 0 else 1.0)
        fd = directional_difference(loss, values, d, h)
        implicit = 0.0 if grads[i] is None else float((grads[i] * d[i]).sum())
        errors[name] = (implicit, fd)
    return errors


@pytest.fixture(scope="module")
def minimal():
    run = tm.build(tm.Scene.from_dict(minimal_data()))
    names = ["bending.mu_bend", "volume.mu_vol", "pull.mu_pull", "push.mu_push", "area.mu_area", "obstacles.points"]
    eq = Equilibrium(run.problem, tight(run), names)
    values = [f64(82.0), f64(1e-5), f64(0.05), f64(10.0), f64(1e-3), run.obstacles.points.clone()]
    x0 = run.membrane.control_points.detach().clone()
    c = loading(x0.shape, 0)
    theta = [v.clone().requires_grad_(True) for v in values]
    x = eq(theta, x0)
    grads = torch.autograd.grad((c * x).sum(), theta, allow_unused=True)
    return run, eq, values, grads, c, x0


def test_the_minimal_scene_gradient_matches_finite_differences_of_full_solves(minimal):
    run, eq, values, grads, c, x0 = minimal
    assert float(run.problem.obstacle_forces()["push"][0]) > 0.5  # the obstacle pushes: the contact terms act
    errors = check_against_differences(eq, eq, values, grads, c, x0)  # every solve from the same start
    for name, (implicit, fd) in errors.items():
        assert abs(fd) > 1e-8, name
        assert relative_error(implicit, fd) <= TOL, (name, implicit, fd)


def test_the_adjoint_takes_a_few_products_and_differs_from_the_frozen_hessian(minimal):
    """GMRES preconditioned by the frozen Hessian: a handful of J^T v, and the fixed point's J is not H_frozen."""
    run, eq, values, grads, c, x0 = minimal
    assert 1 <= eq.stats.adjoint_products <= 20
    assert eq.stats.smallest_eigenvalue > 0


@pytest.mark.parametrize("rotate", [False, True])
def test_rigid_modes_gradient_matches_finite_differences_in_the_held_chart(rotate):
    """[solver] translate (and rotate): the unknowns (w, tau[, phi]) and the bordered Hessian.  The minimal scene
    translating along z (and turning about x through its centroid) without the tangential friction, whose
    reference is the start shape: full solves warm-started at X* in the chart held there (normals and mode
    fields held) differ from the implicit gradient by less than TOL."""
    data = minimal_data()
    data["effects"].pop("tangential")
    data["solver"].update(method="newton", coordinates="normal", translate=[0.0, 0.0, 1.0], rotate=[1.0, 0.0, 0.0] if rotate else None)
    run = tm.build(tm.Scene.from_dict(data))
    names = ["bending.mu_bend", "volume.mu_vol", "pull.mu_pull", "push.mu_push", "obstacles.points"]
    settings = tight(run)  # reached with the round-off rule of Newton's line search (solver.ROUNDOFF_ULPS) only
    eq = Equilibrium(run.problem, settings, names)
    assert eq.coordinates.modes == (2 if rotate else 1)
    values = [f64(82.0), f64(1e-5), f64(0.05), f64(10.0), run.obstacles.points.clone()]
    x0 = run.membrane.control_points.detach().clone()
    c = loading(x0.shape, 3)
    theta = [v.clone().requires_grad_(True) for v in values]
    x = eq(theta, x0)
    grads = torch.autograd.grad((c * x).sum(), theta)
    assert 1 <= eq.stats.adjoint_products <= 20 and eq.stats.smallest_eigenvalue > 0
    held = Equilibrium(run.problem, settings, names, hold_chart=True)
    errors = check_against_differences(eq, held, values, grads, c, x.detach().clone())
    for name, (implicit, fd) in errors.items():
        assert abs(fd) > 1e-8, name
        assert relative_error(implicit, fd) <= TOL, (name, implicit, fd)
    coords = held.coordinates  # the modes carry part of the response: the last difference's solve moved them
    assert float(coords.u.detach()[-coords.modes:].abs().max()) > 1e-6


def test_the_lamellipodium_gradient_matches_differences_of_the_residual_s_local_roots():
    """The shipped lamellipodium on a coarse grid (7 x 13, 24 ends) after one step: a translation and a rotation
    about the front, the coupled growth, tethers, the leading edge's terms.  Full solves cannot check its
    gradient (docs/implicit.md: in the held chart the fixed point is unstable and a solve from X* ends 84 nm
    away; re-based solves land on path-dependent points), but the local roots of the exact residual can
    (implicit.local_root, Newton's method with the frozen state re-frozen at every iterate)."""
    from implicit_rigid_check import lamellipodium_run

    run = lamellipodium_run()
    names = ["bending.mu_bend", "pull.mu_pull", "obstacles.points"]
    values = [f64(82.0), f64(0.05), run.obstacles.points.clone()]
    eq = Equilibrium(run.problem, tight(run), names)
    assert eq.coordinates.modes == 2  # the shipped scene translates and turns
    x0 = run.membrane.control_points.detach().clone()
    c = loading(x0.shape, 4)
    theta = [v.clone().requires_grad_(True) for v in values]
    x = eq(theta, x0)
    grads = torch.autograd.grad((c * x).sum(), theta)
    x_star = x.detach().clone()
    # X* is the root at the solve's values, within what its residual allows: |R| / lambda_min of H_frozen
    gap = float((local_root(eq, values, x_star) - x_star).abs().max())
    assert gap <= eq.stats.residual / eq.stats.smallest_eigenvalue
    for i, name in enumerate(names):
        d = [torch.zeros_like(v) for v in values]
        d[i] = direction_of(values[i])
        h = STEP * (float(values[i]) if values[i].dim() == 0 else 1.0)
        fd = directional_difference(lambda v: float((c * local_root(eq, v, x_star)).sum()), values, d, h)
        implicit = float((grads[i] * d[i]).sum())
        assert abs(fd) > 1e-8 and relative_error(implicit, fd) <= TOL, (name, implicit, fd)


@pytest.fixture(scope="module")
def tube():
    """The tube scene at n = 9 (normal coordinates, 24 tethered anchors), the obstacle pushed to z = 20 nm."""
    run = tm.build(tube_scene(9, 10.0, 20.0))
    points = run.obstacles.points.clone()
    points[0, 2] = 20.0
    run.obstacles.move_to(points)
    settings = tight(run, grad_tol=5e-9)
    names = ["bending.mu_bend", "tension.sigma", "tether.mu_tether", "tether.f_max", "push.mu_push",
             "obstacles.points"]
    eq = Equilibrium(run.problem, settings, names)
    values = [f64(82.0), f64(0.02), f64(0.5), f64(50.0), f64(1e3), run.obstacles.points.clone()]
    x0 = run.membrane.control_points.detach().clone()
    c = loading(x0.shape, 1, z_only=True)
    theta = [v.clone().requires_grad_(True) for v in values]
    x = eq(theta, x0)
    grads = torch.autograd.grad((c * x).sum(), theta, allow_unused=True)
    return run, eq, settings, values, grads, c, x.detach().clone()


def assert_tube_errors(errors: dict, skip: tuple = ()) -> None:
    """Each parameter's implicit gradient within TOL of its differences; F_max read by no engaged anchor."""
    for name, (implicit, fd) in errors.items():
        if name in skip:
            continue
        if name == "tether.f_max":  # every anchor engaged below its cap: no term reads F_max, so the solves at
            assert implicit == 0.0 and fd == 0.0  # F_max +- h, from the same start, are the same bit for bit
            continue
        assert abs(fd) > 1e-8, name
        assert relative_error(implicit, fd) <= TOL, (name, implicit, fd)


# push.mu_push's derivative is the smallest (1.8e-6 of a loss of -692: the obstacle sinks 1e-3 nm into the stiff
# penalty), and full solves resolve it to about 2e-5 only: in the held chart, with the forward at 5e-9 or 1e-11
# and the projection's halving test as it was or aware of f's rounding, their differences were 1.2e-6, 2.1e-5,
# 1.9e-5 and 1.1e-6 off an implicit derivative the same to 6e-8 in all four, and the local roots' differences
# 3e-7 to 9e-7 (docs/implicit.md).  The local roots check it.
FULL_SOLVES_UNRESOLVED = ("push.mu_push",)


def assert_local_root_differences(eq, values, grads, c, x_star, tol: float = 1e-10) -> None:
    """dX*/dtheta itself, for every parameter F_max aside: central differences of Newton's method on the exact
    residual from X* (implicit.local_root), which converges to the root at round-off wherever a full solve would
    stop along the soft modes; ``tol`` its residual (pN)."""
    for i, name in enumerate(eq.names):
        if name == "tether.f_max":  # not read (assert_tube_errors)
            continue
        d = [torch.zeros_like(v) for v in values]
        d[i] = direction_of(values[i])
        h = STEP * (float(values[i].abs()) if values[i].dim() == 0 else 1.0)
        fd = directional_difference(lambda v: float((c * local_root(eq, v, x_star, tol=tol)).sum()), values, d, h)
        implicit = float((grads[i] * d[i]).sum())
        assert abs(fd) > 1e-8 and relative_error(implicit, fd) <= TOL, (name, implicit, fd)


def test_the_tube_gradient_matches_finite_differences_in_the_held_chart(tube):
    run, eq, settings, values, grads, c, x_star = tube
    # full solves from X*, chart held there, to 1e-11: at the forward's 5e-9 a solve may stop anywhere within its
    # tolerance along the soft modes, 5e-6 of the loss and 2e-5 of the obstacle's derivative (a change of the
    # Newton Hessian at round-off moved one such stop); at 1e-11 the differences agree with the implicit 1e-9
    held = Equilibrium(run.problem, tight(run, grad_tol=1e-11), eq.names, hold_chart=True)
    errors = check_against_differences(eq, held, values, grads, c, x_star)
    assert_tube_errors(errors, skip=FULL_SOLVES_UNRESOLVED)


def test_the_tube_gradient_matches_differences_of_the_residual_s_local_roots(tube):
    run, eq, settings, values, grads, c, x_star = tube
    assert_local_root_differences(eq, values, grads, c, x_star)


TUBE_NAMES = ["bending.mu_bend", "tension.sigma", "tether.mu_tether", "tether.f_max", "push.mu_push", "obstacles.points"]


def tube_values(run) -> list:
    return [f64(82.0), f64(0.02), f64(0.5), f64(50.0), f64(1e3), run.obstacles.points.clone()]


def raised_tube(z: float, **options):
    """The tube scene at n = 9 with the obstacle moved to height z (nm)."""
    run = tm.build(tube_scene(9, 10.0, 20.0, **options))
    points = run.obstacles.points.clone()
    points[0, 2] = z
    run.obstacles.move_to(points)
    return run


@pytest.fixture(scope="module")
def tube_xyz():
    """The tube with free control points (edges held, the conformal regularity), solved from flat at z = 20 nm."""
    run = raised_tube(20.0, unknowns="control_points")
    eq = Equilibrium(run.problem, tight(run, grad_tol=5e-9), TUBE_NAMES)  # the ordinary solver, no chart held
    values = tube_values(run)
    x0 = run.membrane.control_points.detach().clone()
    c = loading(x0.shape, 1, z_only=True)
    theta = [v.clone().requires_grad_(True) for v in values]
    x = eq(theta, x0)
    grads = torch.autograd.grad((c * x).sum(), theta, allow_unused=True)  # accepted: no EquilibriumError
    return run, eq, values, grads, c, x0, x.detach().clone()


def test_the_tube_gradient_in_control_points_matches_finite_differences_of_ordinary_solves(tube_xyz):
    """Central differences of full ordinary solves (re-based, nothing held), warm-started at X*: the equilibrium
    is a stationary point of E in X, so they measure the implicit gradient itself."""
    run, eq, values, grads, c, x0, x_star = tube_xyz
    assert eq.stats.smallest_eigenvalue > 1e-8 * eq.stats.largest_eigenvalue  # the tangential modes are held
    assert float(run.problem.obstacle_forces()["push"][0]) > 1.0
    # the differences' solves to 1e-11 from the equilibrium at 1e-11, as in the held chart: at 5e-9 a solve may
    # stop anywhere within its tolerance along the soft modes, and so may the forward's X* (the banded
    # factorization's round-off moved push.mu_push's difference by 1e-5 of it, and the contacts' start by 5e-6:
    # the local roots check that one)
    tighter = Equilibrium(run.problem, tight(run, grad_tol=1e-11), eq.names)
    with torch.no_grad():
        start = tighter(values, x_star)
    errors = check_against_differences(eq, tighter, values, grads, c, start)
    assert_tube_errors(errors, skip=FULL_SOLVES_UNRESOLVED)  # push.mu_push: 2.8e-7 to 5e-6 by the contacts' start
    assert_local_root_differences(eq, values, grads, c, x_star, tol=1e-9)  # free control points: R's floor 1.6e-10


def test_the_control_point_equilibrium_does_not_depend_on_the_path(tube_xyz):
    """Solved from flat straight to z = 20 nm, or from the equilibrium at z = 10 nm: the same X* (the normal
    unknowns' re-based solver lands on a path-dependent point, docs/implicit.md)."""
    run, eq, values, grads, c, x0, x_star = tube_xyz
    below = [v.clone() for v in values]
    below[-1][0, 2] = 10.0
    with torch.no_grad():
        x_ten = eq(below, x0)
        assert float((x_ten - x_star).abs().max()) > 1.0  # a different shape at 10 nm
        x_path = eq(values, x_ten)
    assert float((x_path - x_star).abs().max()) < 1e-6


def test_the_conformal_regularity_holds_the_tangential_modes_of_the_flat_tube():
    """At the flat start the in-plane moves of free control points keep the area of the framed sheet: without the
    conformal regularity the Hessian in the control points is singular there, with it positive definite."""
    extremes = {}
    for conformal in (True, False):
        data = tube_scene(9, 10.0, 20.0, unknowns="control_points").to_dict()
        if not conformal:
            del data["effects"]["conformal"]
        run = tm.build(tm.Scene.from_dict(data))
        problem = run.problem
        problem.freeze()
        coords = ControlPointCoordinates(problem.membrane)
        extremes[conformal] = hessian_extremes(problem.exact_hessian(coords.directions(), coords.reduction()))
    small, large = extremes[True]
    assert small > 1e-8 * large
    small, large = extremes[False]
    assert abs(small) < 1e-10 * large


def test_an_indefinite_hessian_is_refused_naming_its_smallest_eigenvalue():
    """Free xyz control points on a sheet under tension with a weak gauge: in-plane modes of negative stiffness."""
    run = tm.build(tube_scene(9, 10.0, 20.0, frame=True))
    points = run.obstacles.points.clone()
    points[0, 2] = 20.0
    run.obstacles.move_to(points)
    settings = run.settings.model_copy(update=dict(grad_tol=1e-8, max_outer=200, max_iter=500))
    eq = Equilibrium(run.problem, settings, ["tension.sigma"])
    sigma = f64(0.02).requires_grad_(True)
    x = eq([sigma])
    with pytest.raises(EquilibriumError, match="smallest eigenvalue -") as info:
        torch.autograd.grad(x.sum(), [sigma])
    assert info.value.reason == "indefinite"


def tethered_data() -> dict:
    data = minimal_data()
    # no friction, whose reference is the start of each solve: every solve lands on the same equilibrium;
    # a stiffer mesh regularity alone holds the parametrization
    data["effects"].pop("tangential")
    data["effects"]["mesh"]["mu_mesh"] = 0.05
    data["effects"]["tether"] = {"mu_tether": 0.5, "f_max": 50.0, "predictor": False}
    # on the sheet: as the pushed sheet lifts off it, the spring stretches and pulls it down
    data["obstacles"].append({"position": [175.0, 200.0, 0.0], "tethered": True})
    return data


def test_near_a_tether_rupture_the_gradient_is_right_on_one_side_or_refused():
    """The cap d_c = F_max / k moved to just beyond, onto and below the engaged equilibrium's stretch d*.

    Every solve starts at the engaged equilibrium (the scene has no start-dependent reference, so it
    lands there while the tether holds): each gradient either matches finite differences or is refused.
    """
    run = tm.build(tm.Scene.from_dict(tethered_data()))
    names = ["tether.mu_tether", "tether.f_max", "bending.mu_bend"]
    eq = Equilibrium(run.problem, tight(run), names)
    # the differences' solves to 1e-11 of the force scale: at 1e-9 one that happened to stop just under its
    # tolerance left 7e-8 in the loss, 3e-5 of the mu_tether derivative at this step (the implicit value
    # is the same to 1e-13 either way)
    fd_eq = Equilibrium(run.problem, tight(run, grad_tol=1e-11), names)
    c = loading(run.membrane.control_points.shape, 2)
    with torch.no_grad():
        engaged = eq([f64(0.5), f64(50.0), f64(82.0)])  # F_max far above the spring's force: the tether holds
    d = float(run.problem.distances().detach()[1])
    assert d > 0.05  # the tether is stretched
    # two solves at round-off agree to an ulp or so of the loss, not bit for bit (on the released branch, where
    # the derivative is 0, the differences gave 1 ulp over the step): a difference quotient's floor, 16 ulps
    roundoff = 16 * math.ulp(abs(float((c * engaged).sum()))) / (STEP * 0.5)
    outcomes = {}
    for gap in (0.05, 1e-8, -0.05):
        values = [f64(0.5), f64(0.5 * (d + gap)), f64(82.0)]
        theta = [v.clone().requires_grad_(True) for v in values]
        x = eq(theta, engaged)
        try:
            grads = torch.autograd.grad((c * x).sum(), theta, allow_unused=True)
        except EquilibriumError as error:
            assert error.reason == "branch" and "branch change of the 'tether' terms" in str(error)
            outcomes[gap] = "refused"
            continue
        outcomes[gap] = "engaged" if float(grads[0]) != 0.0 else "released"
        assert float(grads[1]) == 0.0  # on either branch the equilibrium does not read F_max
        errors = check_against_differences(eq, fd_eq, values, grads, c, engaged)
        for name in ("tether.mu_tether", "bending.mu_bend"):
            implicit, fd = errors[name]
            bound = max(TOL * max(abs(fd), 1e-3 * abs(errors["bending.mu_bend"][1])), roundoff)
            assert abs(implicit - fd) <= bound, (gap, name, implicit, fd, bound)
    assert outcomes[0.05] == "engaged" and outcomes[1e-8] == "refused" and outcomes[-0.05] == "released"


def test_the_trajectory_gradient_is_carried_back_through_the_steps():
    """Three steps of a moving obstacle; each step's tangential friction reference is the last step's shape."""
    run = tm.build(tm.Scene.from_dict(minimal_data()))
    eq = Equilibrium(run.problem, tight(run), ["volume.mu_vol", "obstacles.points"])
    x0 = run.membrane.control_points.detach().clone()
    p0 = run.obstacles.points.clone()
    move = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    weights = [loading(x0.shape, 10 + k) for k in range(3)]

    def loss(values, start):
        mu_vol, start_point = values
        steps = [{"volume.mu_vol": mu_vol, "obstacles.points": start_point + k * move} for k in range(3)]
        states = trajectory(eq, steps, start)
        return sum((w * x).sum() for w, x in zip(weights, states))

    values = [f64(1e-5), p0]
    theta = [v.clone().requires_grad_(True) for v in values]
    start = x0.clone().requires_grad_(True)  # the start shape: the first step's friction reference
    grads = torch.autograd.grad(loss(theta, start), theta + [start])
    for i in range(2):
        d = [torch.zeros_like(v) for v in values]
        d[i] = direction_of(values[i])
        h = STEP * (float(values[i]) if values[i].dim() == 0 else 1.0)
        with torch.no_grad():
            fd = directional_difference(lambda v: float(loss(v, x0)), values, d, h)
        assert relative_error(float((grads[i] * d[i]).sum()), fd) <= TOL, (eq.names[i], float((grads[i] * d[i]).sum()), fd)
    # the start shape enters through the friction reference alone: a move of the start along a direction
    direction = loading(x0.shape, 20) * 1e-2
    with torch.no_grad():
        fd = (float(loss(values, x0 + STEP * direction)) - float(loss(values, x0 - STEP * direction))) / (2 * STEP)
    assert abs(fd) > 1e-8  # the start shape matters, through the first step's friction reference
    assert relative_error(float((grads[2] * direction).sum()), fd) <= TOL


def test_parameters_are_named_and_checked():
    run = tm.build(tm.Scene.from_dict(minimal_data()))
    with pytest.raises(KeyError, match="no term 'tension'; the terms are"):
        Equilibrium(run.problem, run.settings, ["tension.sigma"])
    with pytest.raises(KeyError, match="has no number or tensor attribute 'kappa'"):
        Equilibrium(run.problem, run.settings, ["bending.kappa"])
    eq = Equilibrium(run.problem, run.settings, ["obstacles.points"])
    with pytest.raises(ValueError, match=r"'obstacles.points' needs a tensor of shape \(1, 3\)"):
        eq([torch.zeros(3, dtype=torch.float64)])
    assert isinstance(run.problem.energy.terms["bending"].mu_bend, float)  # the terms keep their floats
