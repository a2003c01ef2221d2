"""The exact sparse Hessian and the Newton solver: closed forms against autograd, the assembled
Hessian against the full autograd Hessian of the problem, the definite shift, and a Newton
solve that lands where the L-BFGS solve does."""
from __future__ import annotations

import copy
import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import torch
from torch.func import functional_call

import torchmembrane as tm
from torchmembrane.energies import AreaLocal, Bending
from torchmembrane.optim.closed_form import area_element_blocks, bending_blocks
from torchmembrane.optim.hessian import block_hessians
from torchmembrane.optim.preconditioner import definite_lu
from torchmembrane.simulation.analysis import hausdorff_distance
from torchmembrane.testing import perturbed_membrane

ROOT = Path(__file__).resolve().parents[1]


def full_derivatives(mem):
    with torch.no_grad():
        return mem._with_affine(mem.derivatives(), mem.basis.params[:, 0])


def test_closed_form_bending_blocks_equal_the_autograd_ones():
    mem = perturbed_membrane(6, 6, amplitude=8.0, seed=3)
    with torch.no_grad():
        derivs = mem.derivatives()
    term = Bending(82.0)
    auto = block_hessians(lambda d: term(mem.geometry_from_periodic(d)), derivs)
    closed = bending_blocks(full_derivatives(mem), mem.basis.param_weights, 82.0)
    assert float(auto.abs().max()) > 1e-3  # a curved sheet: the blocks are not trivially zero
    assert torch.allclose(closed, auto, rtol=0, atol=1e-12 * float(auto.abs().max()))


def test_closed_form_area_element_blocks_equal_the_autograd_ones_outside_the_band():
    mem = perturbed_membrane(6, 6, amplitude=8.0, seed=4)
    with torch.no_grad():
        geo = mem()
    # a reference area element that puts points below alpha, inside the band and above beta
    factors = torch.tensor([3.0, 1.0, 0.3], dtype=geo.area_element.dtype).repeat(geo.area_element.shape[0] // 3 + 1)
    term = AreaLocal(1e-3, geo.area_element * factors[: geo.area_element.shape[0]], 0.5, 2.0)
    with torch.no_grad():
        derivs = mem.derivatives()
    auto = block_hessians(lambda d: term(mem.geometry_from_periodic(d)), derivs)
    full = full_derivatives(mem)
    jac = torch.linalg.vector_norm(torch.linalg.cross(full[1], full[2], dim=-1), dim=-1)
    slope, curvature = term.area_element_derivatives(jac)
    closed = area_element_blocks(full, mem.basis.param_weights, slope, curvature)
    assert float(auto.abs().max()) > 1e-6
    assert torch.allclose(closed, auto, rtol=0, atol=1e-12 * float(auto.abs().max()))


def small_tethered(n1=9, n2=13) -> tm.Scene:
    data = tomllib.loads((ROOT / "experiments" / "scenes" / "tethered_obstacles.toml").read_text())
    data = copy.deepcopy(data)
    data["membrane"].update(n1=n1, n2=n2)
    return tm.Scene.from_dict(data)


def autograd_hessian(problem, coords, drop=()):
    """The dense Hessian in w of the problem's energy without the named terms, by autograd."""
    base, nu = coords.base.clone(), coords.normals.clone()

    def energy(w):
        x = base + w.reshape(base.shape[:-1])[..., None] * nu
        total, parts = functional_call(problem, {"membrane.control_points": x}, ())
        return total - sum((parts[name] for name in drop), torch.zeros((), dtype=total.dtype))

    w0 = torch.zeros(base.shape[0] * base.shape[1], dtype=base.dtype)
    return torch.autograd.functional.hessian(energy, w0, vectorize=True)


def dense(approx) -> torch.Tensor:
    mat = torch.tensor(approx.matrix.toarray())
    if approx.low_rank is not None:
        mat = mat + torch.tensor(approx.low_rank @ approx.low_rank.T)
    return mat


@pytest.fixture(scope="module")
def stepped():
    """A small section 4 run, relaxed and one step on: bending, area, area_local, push, tether, pull, rear."""
    run = tm.build(small_tethered())
    sim = tm.Simulation(run, t_end=0.2)
    sim.step()
    sim.step()
    coords = sim.coordinates
    run.problem.freeze()
    coords.rebase()
    return run.problem, coords


def test_the_assembled_hessian_is_the_autograd_hessian_of_every_exact_term(stepped):
    problem, coords = stepped
    rear = [e for e in problem.effects if e.name == "rear"]
    effects = problem.effects
    problem.effects = [e for e in effects if e.name != "rear"]
    try:
        mine = dense(problem.exact_hessian(coords.directions(), coords.reduction()))
    finally:
        problem.effects = effects
    reference = autograd_hessian(problem, coords, drop=("rear",))
    assert rear and float(reference.abs().max()) > 1.0
    assert torch.allclose(mine, reference, rtol=0, atol=1e-10 * float(reference.abs().max()))


def test_closed_form_contact_blocks_equal_the_autograd_ones(stepped):
    """The contact terms' blocks (push, tether) in closed form against 18 autograd Hessian-vector products
    through the geometry, at the stepped state and with the obstacles moved so that every branch is taken:
    pushing (d < 0), a stretched tether (0 < d < d_c), one past its cap (d > d_c) and a slack one."""
    problem, _ = stepped
    cb = problem.contact.basis
    mem = problem.membrane
    with torch.no_grad():
        derivs = mem.basis.evaluate(mem.periodic_part(), cb)
        geo = mem.geometry_at(derivs, cb)
    contact = problem.contact
    try:
        for offsets in (None, torch.tensor([3.0, -1.5, 40.0, 0.7, -0.2])):
            if offsets is not None:
                m = contact.images.shape[0]
                moved = geo.points - offsets[:m, None].to(geo.points) * geo.normals + 0.3  # 0.3 nm off the normal
                problem.contact = dataclasses.replace(contact, images=moved)
            auto = block_hessians(problem.contact_energy, derivs)
            closed = problem.contact_blocks(derivs)
            assert float(auto.abs().max()) > 1e-2
            assert torch.allclose(closed, auto, rtol=0, atol=1e-12 * float(auto.abs().max()))
    finally:
        problem.contact = contact


def test_the_rear_share_holds_only_the_length_weights(stepped):
    """The rear penalty's exact share misses only the change of the length elements with the shape."""
    problem, coords = stepped
    full = dense(problem.exact_hessian(coords.directions(), coords.reduction()))
    reference = autograd_hessian(problem, coords)
    gauss_newton = dense(problem.hessian().__class__(
        coords.reduction().T @ problem.hessian().matrix @ coords.reduction(),
        None if problem.hessian().low_rank is None else coords.reduction().T @ problem.hessian().low_rank))
    exact_error = float((full - reference).abs().max())
    assert exact_error < 1e-5 * float(reference.abs().max())
    assert exact_error < 0.01 * float((gauss_newton - reference).abs().max())  # far closer than the old blocks


@pytest.mark.parametrize("direction", [None, (0.0, 0.8, 0.6)])
def test_the_point_gram_is_the_autograd_hessian_of_its_penalty(direction):
    """sum_k w_k (r(s_k) . d)^2 / 2 (one direction, the Kronecker path) or sum_k w_k |r(s_k)|^2 / 2 (isotropic):
    their Hessians in the control points, by autograd, and by the per-point path of point_gram."""
    from torchmembrane.geometry.basis import point_basis
    from torchmembrane.optim.preconditioner import isotropic_point_gram, point_gram

    mem = perturbed_membrane(6, 6, amplitude=3.0, seed=3)
    line = mem.boundary(3)
    params = line.geometry.params.detach().numpy()
    weights = np.random.default_rng(2).uniform(0.5, 2.0, len(params))
    index, phi = point_basis(mem.grid, params)  # (M, 12), (6, M, 12)
    x0 = mem.control_points.detach().reshape(-1, 3).clone()
    d = torch.tensor(direction or (0.0, 0.0, 0.0), dtype=torch.float64)

    def penalty(flat):  # r(s_k) = sum_j phi_j(s_k) X_j, up to a constant
        r = (torch.as_tensor(phi[0])[..., None] * flat.reshape(-1, 3)[torch.as_tensor(index)]).sum(1)
        values = (r * d).sum(-1) ** 2 if direction else (r**2).sum(-1)
        return 0.5 * (torch.as_tensor(weights) * values).sum()

    reference = torch.autograd.functional.hessian(penalty, x0.reshape(-1)).numpy()
    if direction is None:
        mine = isotropic_point_gram(mem.grid, params, weights)
    else:
        mine = point_gram(mem.grid, params, weights, np.array(direction))
        per_point = point_gram(mem.grid, params, weights, np.tile(direction, (len(params), 1)))
        assert np.allclose(mine.toarray(), per_point.toarray(), rtol=0, atol=1e-12 * np.abs(reference).max())
    assert np.allclose(mine.toarray(), reference, rtol=0, atol=1e-12 * np.abs(reference).max())


def test_identity_element_matrices_sum_the_points_blocks_of_each_element():
    """Phi^T H Phi summed over an element's points, against reduced_blocks with identity directions; with
    quantities = 3 for blocks that vanish beyond (r, r_1, r_2)."""
    from torchmembrane.optim.hessian import element_points, identity_element_matrices, reduced_blocks

    mem = perturbed_membrane(5, 5, amplitude=2.0, seed=4)
    order, phi, index = element_points(mem.basis)
    n, p = phi.shape[1], mem.basis.points_per_triangle
    gen = torch.Generator().manual_seed(5)
    a = torch.randn(n, 18, 18, generator=gen, dtype=torch.float64)
    blocks = a + a.transpose(1, 2)
    eye = torch.eye(3, dtype=torch.float64).expand(mem.grid.num_control, 3, 3)
    expected = reduced_blocks(phi, index, blocks, eye).reshape(-1, p, 36, 36).sum(1)
    assert torch.allclose(identity_element_matrices(blocks, phi, p), expected, rtol=0, atol=1e-12)
    first = torch.zeros_like(blocks)
    first[:, :9, :9] = blocks[:, :9, :9]
    expected = reduced_blocks(phi, index, first, eye).reshape(-1, p, 36, 36).sum(1)
    assert torch.allclose(identity_element_matrices(first, phi, p, quantities=3), expected, rtol=0, atol=1e-12)
    assert not torch.allclose(identity_element_matrices(blocks, phi, p, quantities=3),
                              identity_element_matrices(blocks, phi, p), rtol=0, atol=1e-6)


@pytest.mark.parametrize("m", [1, 3])
def test_element_matrices_equal_the_reduced_blocks_summed_over_each_element(m):
    """StructuredBlocks.element_matrices against reduced_blocks of the dense blocks (result()): random W, C,
    identity places (one diagonal, one mirrored pair) and cross-product places, directions per control point;
    and the section 4 densities (surface_hessian) on a curved sheet."""
    from torchmembrane.optim.closed_form import StructuredBlocks, surface_hessian
    from torchmembrane.optim.hessian import element_points, reduced_blocks

    mem = perturbed_membrane(5, 5, amplitude=2.0, seed=4)
    order, phi, index = element_points(mem.basis)
    n, p = phi.shape[1], mem.basis.points_per_triangle
    gen = torch.Generator().manual_seed(6)
    rand = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)  # noqa: E731
    directions = rand(mem.grid.num_control, m, 3)
    blocks = StructuredBlocks(torch.zeros(6, n, 3, dtype=torch.float64), 4)
    blocks.w[:, :, :, :3] = rand(n, 6, 3, 3)  # columns filled at several slots, one column left empty
    c = rand(n, 4, 4)
    blocks.c += c + c.transpose(1, 2)
    blocks.identity(1, 1, rand(n))
    blocks.identity(2, 4, rand(n))
    blocks.skew(1, 3, rand(n, 3))
    blocks.skew(5, 2, rand(n, 3))

    def expected(b):
        return reduced_blocks(phi, index, b.result(), directions).reshape(-1, p, 12 * m, 12 * m).sum(1)

    reference = expected(blocks)
    assert torch.allclose(blocks.element_matrices(phi, index, directions, p), reference, rtol=0,
                          atol=1e-12 * float(reference.abs().max()))
    blocks.skews[(3, 1)] = -blocks.skews[(3, 1)]  # a mirror that is not S(-y): the element path reads (1, 3) alone
    assert not torch.allclose(expected(blocks), reference, rtol=0, atol=1e-6)
    surface = surface_hessian(full_derivatives(mem)[:, order], mem.basis.param_weights[order], 82.0,
                              rand(n), rand(n))
    reference = expected(surface)
    assert float(reference.abs().max()) > 1.0
    assert torch.allclose(surface.element_matrices(phi, index, directions, p), reference, rtol=0,
                          atol=1e-12 * float(reference.abs().max()))


def test_definite_lu_shifts_an_indefinite_matrix_until_its_pivots_are_positive():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((30, 30))
    a = a + a.T
    lowest = np.linalg.eigvalsh(a)[0]
    assert lowest < 0
    lu, tau = definite_lu(scipy.sparse.csc_matrix(a))
    assert tau > -lowest  # only a shift beyond the lowest eigenvalue makes it definite
    x = lu.solve(np.ones(30))
    assert np.allclose((a + tau * np.eye(30)) @ x, np.ones(30))
    spd = scipy.sparse.csc_matrix(a + (1 - lowest) * np.eye(30))
    assert definite_lu(spd, shift=1e-6)[1] == pytest.approx(1e-6 * np.abs(spd.diagonal()).mean())


def test_newton_converges_to_the_shape_a_hundred_fold_tighter_tolerance_gives():
    """Newton's state is converged in shape, not only in |g|: the tolerance leaves it where a tighter one
    puts it, with a fraction of the L-BFGS evaluations.  (The L-BFGS states at the shipped tolerance lie
    a few nm away along a soft mode and move with the tolerance; see docs/model.md.)"""
    scene = small_tethered()
    ends = {}
    for label, update in (("lbfgs", {"method": "lbfgs"}), ("newton", {"method": "newton"}),
                          ("tight", {"method": "newton", "grad_tol": 1e-5})):
        run = tm.build(scene)
        records = list(tm.Simulation(run, t_end=0.2, settings=run.settings.model_copy(update=update)))
        assert all(r.converged for r in records), label
        ends[label] = (run.problem.membrane, records)
    assert sum(r.evaluations for r in ends["newton"][1]) < 0.5 * sum(r.evaluations for r in ends["lbfgs"][1])
    assert hausdorff_distance(ends["newton"][0], ends["tight"][0]) < 0.05


def test_the_method_is_validated_by_the_scene():
    data = tomllib.loads((ROOT / "experiments" / "scenes" / "minimal.toml").read_text())
    data.setdefault("solver", {})["method"] = "newtn"
    with pytest.raises(tm.SceneError, match="method"):
        tm.Scene.from_dict(data)


def pressed_minimal():
    """The small minimal scene's problem, as after a solve, and an obstacle target 5 nm beyond the contact."""
    data = tomllib.loads((ROOT / "experiments" / "scenes" / "minimal.toml").read_text())
    data["membrane"].update(n1=9, n2=9, q=2)
    problem = tm.build(tm.Scene.from_dict(data)).problem
    problem.start_solve()  # the friction's reference shape
    problem.freeze()
    d, normals = problem.contact_distances()
    return problem, problem.obstacles.points + (d[:, None] + 5.0) * normals  # d - (target - F) . n = -5


@pytest.mark.parametrize("elastic", [False, True])
def test_the_push_predictor_puts_the_surface_in_contact_with_a_moved_obstacle(elastic):
    from torchmembrane.effects.push import touch_pushing_obstacles

    ends = {}
    for predict in (False, True):
        problem, target = pressed_minimal()  # the obstacle would end 5 nm outside
        if predict:
            assert touch_pushing_obstacles(problem, target, elastic=elastic) == 1
        problem.obstacles.move_to(target)
        problem.freeze()
        ends[predict] = float(problem.contact_distances()[0][0])
    assert ends[False] == pytest.approx(-5.0, abs=0.05)
    assert abs(ends[True]) < 0.05  # the elastic move is first order in the normals' turn: 5 nm on a 50 nm cell


def test_the_elastic_push_predictor_costs_less_bending_than_the_local_one():
    from torchmembrane.effects.push import touch_pushing_obstacles

    bending = {}
    for elastic in (False, True):
        problem, target = pressed_minimal()
        touch_pushing_obstacles(problem, target, elastic=elastic)
        with torch.no_grad():
            bending[elastic] = float(problem()[1]["bending"])
    assert bending[True] < 0.5 * bending[False]


@pytest.mark.parametrize("regularity", ["mesh", "conformal"])
def test_the_exact_hessian_in_free_control_points_covers_the_autograd_local_terms(regularity):
    """The minimal scene in xyz unknowns: friction and mesh (or conformal) terms by autograd blocks, edges,
    volume, push."""
    from torchmembrane.simulation.coordinates import ControlPointCoordinates

    data = tomllib.loads((ROOT / "experiments" / "scenes" / "minimal.toml").read_text())
    data["membrane"].update(n1=7, n2=7, q=2)
    if regularity == "conformal":
        data["effects"]["conformal"] = {"mu_conformal": 10 * data["effects"].pop("mesh")["mu_mesh"]}
    run = tm.build(tm.Scene.from_dict(data))
    sim = tm.Simulation(run, t_end=0.1)
    sim.step()
    problem = run.problem
    problem.start_solve()
    problem.freeze()
    coords = ControlPointCoordinates(problem.membrane)
    mine = dense(problem.exact_hessian(coords.directions(), coords.reduction()))
    x0 = problem.membrane.control_points.detach().clone()

    def energy(flat):
        return functional_call(problem, {"membrane.control_points": flat.reshape(x0.shape)}, ())[0]

    reference = torch.autograd.functional.hessian(energy, x0.reshape(-1), vectorize=True)
    assert {"tangential", regularity, "edges", "volume", "push"} <= {e.name for e in problem.effects}
    assert torch.allclose(mine, reference, rtol=0, atol=1e-9 * float(reference.abs().max()))


def test_closed_form_metric_blocks_equal_the_autograd_ones():
    from torchmembrane.energies.regularization import MeshRegularity, symmetric_dirichlet_density
    from torchmembrane.optim.closed_form import metric_blocks, metric_derivatives

    reference = perturbed_membrane(6, 6, amplitude=3.0, seed=5)
    mem = perturbed_membrane(6, 6, amplitude=8.0, seed=6)
    with torch.no_grad():
        term = MeshRegularity(2.0, reference())
        derivs = mem.derivatives()
    auto = block_hessians(lambda d: term(mem.geometry_from_periodic(d)), derivs)
    full = full_derivatives(mem)
    g0 = term.ref_metric

    def density(e, f, g):
        metric = torch.stack([torch.stack([e, f], -1), torch.stack([f, g], -1)], -2)
        return symmetric_dirichlet_density(metric, g0)

    first, second = metric_derivatives(density, full)
    closed = metric_blocks(full, term.ref_weights, first, second)  # mu_mesh / 2 = 1
    assert float(auto.abs().max()) > 1e-3
    assert torch.allclose(closed, auto, rtol=0, atol=1e-12 * float(auto.abs().max()))
    leading = metric_blocks(full, term.ref_weights, first, second, quantities=3)  # (r, r_1, r_2) alone
    assert leading.shape == (closed.shape[0], 9, 9) and float(closed[:, 9:].abs().max()) == 0.0
    assert torch.allclose(leading, closed[:, :9, :9], rtol=0, atol=1e-15 * float(auto.abs().max()))


def test_the_symmetric_dirichlet_derivatives_are_the_autograd_ones():
    """The closed-form first and second derivatives in (E, F, G) against metric_derivatives' autograd,
    on the stretched and sheared metrics of a strongly perturbed sheet against a curved reference."""
    from torchmembrane.energies.regularization import (MeshRegularity, symmetric_dirichlet_density,
                                                       symmetric_dirichlet_derivatives)
    from torchmembrane.geometry.vectors import dot
    from torchmembrane.optim.closed_form import metric_derivatives

    reference = perturbed_membrane(6, 6, amplitude=3.0, seed=5)
    full = full_derivatives(perturbed_membrane(6, 6, amplitude=8.0, seed=6))
    with torch.no_grad():
        g0 = MeshRegularity(2.0, reference()).ref_metric

    def density(e, f, g):
        return symmetric_dirichlet_density(torch.stack([torch.stack([e, f], -1), torch.stack([f, g], -1)], -2), g0)

    first, second = metric_derivatives(density, full)
    a, b = full[1], full[2]
    c_first, c_second = symmetric_dirichlet_derivatives(torch.stack([dot(a, a), dot(a, b), dot(b, b)], -1), g0)
    assert float(second.abs().max()) > 1e-3
    assert torch.allclose(c_first, first, rtol=0, atol=1e-12 * float(first.abs().max()))
    assert torch.allclose(c_second, second, rtol=0, atol=1e-12 * float(second.abs().max()))


@pytest.mark.parametrize("target", ["metric", "area"])
def test_the_reparametrizer_exact_hessian_is_the_autograd_one(target):
    from torchmembrane.energies.base import integrate
    from torchmembrane.simulation.remesh import Reparametrizer, surface_offset

    reference = perturbed_membrane(6, 6, amplitude=3.0, seed=7)
    mem = perturbed_membrane(6, 6, amplitude=6.0, seed=8)
    with torch.no_grad():
        rep = Reparametrizer(reference(), target=target, hessian="exact")
        old = mem()
        log_mean = rep.log_area_ratio(old)
    x0 = mem.control_points.detach().clone()
    with torch.no_grad():  # move off the old shape, so that the shape term has e != 0
        mem.control_points.add_(0.5 * torch.randn(x0.shape, generator=torch.Generator().manual_seed(1), dtype=x0.dtype))
    w_shape = 3.0
    gram = scipy.sparse.csc_matrix((x0.numel(), x0.numel()))

    def objective(flat):
        geo = functional_call(mem, {"control_points": flat.reshape(x0.shape)}, ())
        shape = 0.5 * w_shape * integrate(surface_offset(geo.points, old) ** 2, old.weights)
        return rep.regularity(geo, log_mean) + shape

    x = mem.control_points.detach().clone()
    reference_h = torch.autograd.functional.hessian(objective, x.reshape(-1), vectorize=True)
    apply = rep.exact_preconditioner(mem, old, log_mean, w_shape, gram)
    mine = torch.tensor(apply.matrix.toarray())
    shift = float(mine.diagonal().mean() - reference_h.diagonal().mean())  # the definite shift tau I
    assert torch.allclose(mine - shift * torch.eye(x.numel(), dtype=x.dtype), reference_h, rtol=0,
                          atol=1e-9 * float(reference_h.abs().max()))


@pytest.mark.parametrize("unknowns", ["control points", "normal", "normal and translation"])
def test_the_solve_objective_is_the_coordinates_closure_bit_for_bit(stepped, unknowns):
    """problem.objective(coords), the solve's deferrable closure, gives the value, parts and gradient of
    coords.closure(problem.closure) to the last bit, for each kind of unknowns (their pull_gradient)."""
    from torchmembrane.simulation.coordinates import ControlPointCoordinates, TranslatingNormalCoordinates

    problem, normal = stepped
    coords = {"control points": ControlPointCoordinates(problem.membrane), "normal": normal,
              "normal and translation": TranslatingNormalCoordinates(problem.membrane, (0.0, 1.0, 0.0))}[unknowns]
    params, x0 = coords.parameter, problem.membrane.control_points.detach().clone()
    with torch.no_grad():  # away from the base, so that the gradient's map to the unknowns matters
        params.add_(1e-2 * torch.randn(params.shape, generator=torch.Generator().manual_seed(1), dtype=params.dtype))
    try:
        total, parts = coords.closure(problem.closure)
        grad = params.grad.clone()
        params.grad = None
        objective = problem.objective(coords)
        total2, parts2 = objective()
        assert torch.equal(total, total2) and parts.keys() == parts2.keys()
        assert all(torch.equal(parts[k], parts2[k]) for k in parts)
        assert torch.equal(grad, params.grad) and float(grad.abs().max()) > 0
        out = objective.evaluate()  # the forward pass alone leaves no gradient behind until asked
        assert problem.membrane.control_points.grad is None and torch.equal(out[0].detach(), total)
        objective.gradient(out)
        assert torch.equal(grad, params.grad)
    finally:  # the module's fixture as it was
        with torch.no_grad():
            problem.membrane.control_points.copy_(x0)
            if unknowns != "control points":
                params.zero_()


def test_a_deferred_newton_step_takes_the_step_of_the_plain_closure():
    """_newton_step with a DeferredClosure lands where the plain closure does, after the same evaluations,
    and leaves no gradient behind (the solve re-freezes and evaluates before it reads one)."""
    from types import SimpleNamespace

    from torchmembrane.optim.closure import DeferredClosure
    from torchmembrane.simulation.solver import _newton_step

    target = torch.tensor([1.0, -2.0], dtype=torch.float64)
    ends = {}
    for kind in ("plain", "deferred"):
        x = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
        coords = SimpleNamespace(parameter=x)

        def forward():
            x.grad = None
            return (x - target).pow(4).sum() + (x - target).pow(2).sum(), {}  # t = 1 overshoots: backtracking

        closure = DeferredClosure(forward, lambda loss: loss.backward())
        energy = float(closure()[0])
        step = _newton_step(lambda g: 0.5 * g, coords, closure if kind == "deferred" else (lambda: closure()),
                            energy)
        ends[kind] = (x.detach().clone(), step, x.grad)
    (x_p, s_p, g_p), (x_d, s_d, g_d) = ends["plain"], ends["deferred"]
    assert torch.equal(x_p, x_d) and s_p == s_d and s_p.converged and s_p.line_search_steps > 1
    assert g_p is not None and g_d is None


def test_a_failed_newton_line_search_restores_the_point():
    """A Newton step whose trial points all have non-finite energies ends with the start restored."""
    from types import SimpleNamespace

    from torchmembrane.simulation.solver import _newton_step

    x = torch.nn.Parameter(torch.tensor([0.0, 0.0], dtype=torch.float64))
    coords = SimpleNamespace(parameter=x)

    def closure():
        x.grad = None
        value = ((x - 1.0) ** 2).sum()
        value = value if bool((x == 0).all()) else value * float("nan")  # every trial point is NaN
        value.backward()
        return value.detach(), {}

    energy = float(closure()[0])
    step = _newton_step(lambda g: 0.5 * g, coords, closure, energy)
    assert not step.converged and step.energy == energy
    assert torch.equal(x.detach(), torch.zeros(2, dtype=torch.float64))
    assert torch.equal(x.grad, torch.tensor([-2.0, -2.0], dtype=torch.float64))  # the start's gradient again


def test_a_settled_newton_step_whose_decrease_is_round_off_is_judged_by_the_gradient():
    """Near the minimum the predicted decrease g . H^-1 g falls below the energy's ulp, and round-off decides
    Armijo: here every move raises the energy by one ulp, so backtracking fails (with noise of either sign it
    accepts a tiny step by chance, and the solve stalls).  Once the contacts have settled the full step is
    taken if the energy rises by no more than solver.ROUNDOFF_ULPS ulps and |g| halves; while they move, and
    where |g| does not halve, backtracking judges as before."""
    import math
    from types import SimpleNamespace

    from torchmembrane.simulation.solver import ROUNDOFF_ULPS, _newton_step

    offset, target = 1e4, torch.tensor([1e-9, -2e-9], dtype=torch.float64)
    start = torch.zeros(2, dtype=torch.float64)
    x = torch.nn.Parameter(start.clone())
    coords = SimpleNamespace(parameter=x)

    def closure(rise=1.0):
        x.grad = None
        value = offset + 0.5 * ((x - target) ** 2).sum()
        value.backward()
        moved = not torch.equal(x.detach(), start)
        return float(value.detach()) + (rise * math.ulp(offset) if moved else 0.0), {}

    def newton(scale=1.0, rise=1.0, settled=True):
        with torch.no_grad():
            x.copy_(start)
        energy = closure(rise)[0]
        return _newton_step(lambda g: scale * g, coords, lambda: closure(rise), energy, settled=settled)  # H = I / scale

    step = newton()
    assert step.converged and step.evaluations == 1
    assert torch.allclose(x.detach(), target, rtol=0, atol=1e-20)  # the whole step lands on the minimum
    for changes in ({"settled": False}, {"scale": 0.1}, {"rise": 2 * ROUNDOFF_ULPS}):
        step = newton(**changes)  # backtracking: every trial rises, so it fails and restores the start
        assert not step.converged and torch.equal(x.detach(), start), changes


def test_a_relative_fixed_point_tolerance_scales_with_the_grid_spacing():
    from torchmembrane.simulation.sections import SolverConfig
    from torchmembrane.simulation.solver import fixed_point_tolerance

    ends = []
    for scale in (1.0, 1.4):  # the minimal scene with every length 1.4 times longer
        data = tomllib.loads((ROOT / "experiments" / "scenes" / "minimal.toml").read_text())
        data["membrane"].update(n1=9, n2=9, q=2, x_max=400.0 * scale)
        data["membrane"]["initial"]["L2"] = 400.0 * scale
        run = tm.build(tm.Scene.from_dict(data))
        ends.append(fixed_point_tolerance(run.problem, SolverConfig(fixed_point_rel=1e-3)))
        assert fixed_point_tolerance(run.problem, SolverConfig(fixed_point_tol=0.01)) == 0.01  # absolute: fixed
    assert ends[0] == pytest.approx(1e-3 * 400.0 / 8)  # h = 50 nm
    assert ends[1] == pytest.approx(1.4 * ends[0])
