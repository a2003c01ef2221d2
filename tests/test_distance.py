"""Signed distance: exact cases, the vectorised search against a plain loop, the seam, gradients."""
import math

import pytest
import torch

import torchmembrane as tm
from torchmembrane import distance as distance_module
from torchmembrane.distance import nearest_grid_point, project, reference_signed_distance, search_grid
from torchmembrane.testing import gradcheck_energy, perturbed_membrane

X_MAX = 100.0


def _random_obstacles(m, seed, x_range=(-2 * X_MAX, 3 * X_MAX), z=15.0):
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(m, 3, generator=gen, dtype=torch.float64)
    lo = torch.tensor([x_range[0], 0.0, -z], dtype=torch.float64)
    hi = torch.tensor([x_range[1], X_MAX, z], dtype=torch.float64)
    return lo + u * (hi - lo)


def test_flat_sheet_gives_minus_height_above_and_height_below():
    mem = tm.Membrane(5, 5, X_MAX, 100.0, q=2)
    x = torch.tensor([30.0, 0.0, 99.99, -250.0, 420.0], dtype=torch.float64)
    y = torch.tensor([40.0, 70.0, 10.0, 20.0, 100.0], dtype=torch.float64)
    h = torch.tensor([3.0, 0.5, 12.0, 7.0, 2.0], dtype=torch.float64)
    above = torch.stack([x, y, h], -1)
    below = torch.stack([x, y, -h], -1)
    for method in ("grid", "exact"):
        # normals point +z out of the cell: the cell is below the sheet
        torch.testing.assert_close(mem.signed_distance(above, method=method), -h, rtol=0, atol=1e-12)
        torch.testing.assert_close(mem.signed_distance(below, method=method), h, rtol=0, atol=1e-12)


def test_exact_distance_beyond_the_rear_edge_is_the_euclidean_one():
    mem = tm.Membrane(5, 5, X_MAX, 100.0, q=2)
    pts = torch.tensor([[50.0, -10.0, 3.0], [20.0, 104.0, -3.0]], dtype=torch.float64)
    want = torch.tensor([-math.sqrt(109.0), math.sqrt(25.0)], dtype=torch.float64)
    torch.testing.assert_close(mem.signed_distance(pts, method="exact"), want, rtol=0, atol=1e-10)
    # the paper's distance is the one to the tangent plane at the nearest grid point
    torch.testing.assert_close(mem.signed_distance(pts), torch.tensor([-3.0, 3.0], dtype=torch.float64), rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_search_equals_the_plain_loop_across_the_seam(seed):
    mem = perturbed_membrane(5, 5, amplitude=6.0, seed=seed, q=2)
    geo = mem()
    pts = _random_obstacles(40, seed)
    # obstacles right at the seam and one period away
    seam = torch.tensor([[0.0, 30.0, 2.0], [1e-9, 60.0, -3.0], [X_MAX - 1e-9, 10.0, 1.0], [X_MAX, 50.0, -1.0],
                         [-X_MAX, 45.0, 0.5], [2 * X_MAX + 0.3, 80.0, -0.5]], dtype=torch.float64)
    pts = torch.cat([pts, seam])
    want = reference_signed_distance(geo.points.detach(), geo.normals.detach(), pts, X_MAX)
    torch.testing.assert_close(mem.signed_distance(pts, geometry=geo), want, rtol=0, atol=1e-11)
    torch.testing.assert_close(mem.signed_distance(pts), want, rtol=0, atol=1e-11)


def test_search_is_periodic_in_x():
    mem = perturbed_membrane(5, 5, amplitude=6.0, seed=4, q=2)
    pts = _random_obstacles(30, 4, x_range=(0.0, X_MAX))
    shift = torch.tensor([X_MAX, 0.0, 0.0], dtype=torch.float64)
    d = mem.signed_distance(pts)
    for k in (-3, 1, 2):
        torch.testing.assert_close(mem.signed_distance(pts + k * shift), d, rtol=0, atol=1e-10)


def test_search_rounds_grow_for_far_obstacles():
    # far from the sheet the first 16 cells cannot prove the answer: later rounds must
    mem = perturbed_membrane(9, 9, amplitude=3.0, seed=5, q=2)
    geo = mem()
    pts = _random_obstacles(25, 5, z=300.0)
    want = reference_signed_distance(geo.points.detach(), geo.normals.detach(), pts, X_MAX)
    torch.testing.assert_close(mem.signed_distance(pts, geometry=geo), want, rtol=0, atol=1e-10)


def test_search_finds_a_close_point_of_a_cell_whose_centre_is_far():
    # 39 compact cells along x, and one long cell whose centre is far but one of its points
    # is the nearest to the obstacle: the first 16 centres cannot prove the answer
    cells, per_cell, period = 40, 4, 1000.0
    centres = torch.stack([2.0 + 2.0 * torch.arange(cells - 1, dtype=torch.float64), torch.zeros(cells - 1),
                           torch.zeros(cells - 1)], -1)
    compact = centres[None] + 0.1 * torch.randn(per_cell, cells - 1, 3, dtype=torch.float64)
    long_cell = torch.tensor([[0.5, 0.0, 0.0], [500.0, 0.0, 0.0], [500.0, 1.0, 0.0], [500.0, 0.0, 1.0]], dtype=torch.float64)
    points = torch.cat([compact, long_cell[:, None]], 1).reshape(-1, 3)  # (G E, 3), point g E + e in cell e
    params = torch.zeros(points.shape[0], 2, dtype=torch.float64)
    obstacles = torch.tensor([[0.0, 0.0, 0.0], [period - 0.2, 0.0, 0.0]], dtype=torch.float64)
    near = nearest_grid_point(points, params, obstacles, cells, period)
    assert near.index.tolist() == [cells - 1, cells - 1]
    torch.testing.assert_close(near.distance, torch.tensor([0.5, 0.7], dtype=torch.float64))
    assert near.image.tolist() == [0.0, 1.0]


def test_nearest_point_distance_is_the_euclidean_minimum():
    mem = perturbed_membrane(5, 5, amplitude=6.0, seed=6, q=2)
    points, params = search_grid(mem, 2)
    obstacles = _random_obstacles(20, 6)
    near = nearest_grid_point(points, params, obstacles, mem.grid.num_cells, X_MAX)
    image = obstacles.clone()
    image[:, 0] -= near.image * X_MAX
    torch.testing.assert_close(near.distance, torch.linalg.vector_norm(points[near.index] - image, dim=-1))
    all_images = [obstacles + torch.tensor([k * X_MAX, 0.0, 0.0], dtype=torch.float64) for k in range(-4, 5)]
    brute = torch.stack([torch.cdist(im, points).min(1).values for im in all_images]).min(0).values
    torch.testing.assert_close(near.distance, brute, rtol=0, atol=1e-12)


def test_search_grid_of_another_rule_is_the_paper_refinement():
    paper = perturbed_membrane(5, 5, amplitude=5.0, seed=7, q=3)
    gauss = tm.Membrane(5, 5, X_MAX, 100.0, rule="gauss", order=3, q=1, control_points=paper.control_points.detach())
    pts = _random_obstacles(30, 7)
    torch.testing.assert_close(gauss.signed_distance(pts, search_q=3), paper.signed_distance(pts), rtol=0, atol=1e-12)
    # the default search grid of a non-paper rule is the paper refinement with the same q
    torch.testing.assert_close(gauss.signed_distance(pts), tm.Membrane(5, 5, X_MAX, 100.0, q=1,
                               control_points=paper.control_points.detach()).signed_distance(pts), rtol=0, atol=1e-12)


def test_exact_distance_is_recovered_and_the_grid_distance_converges_at_second_order():
    sheet = tm.surfaces.SinusoidalSheet(L1=X_MAX, L2=100.0, amplitude=10.0)
    gen = torch.Generator().manual_seed(8)
    s = torch.rand(40, 2, generator=gen, dtype=torch.float64) * torch.tensor([X_MAX, 80.0]) + torch.tensor([0.0, 10.0])
    offset = (torch.rand(40, generator=gen, dtype=torch.float64) * 2 - 1) * 8.0
    errors = []
    for q in (2, 4):
        mem = tm.Membrane.fit(sheet.fn, 9, 9, X_MAX, 100.0, q=q)
        geo = mem.evaluate(s)
        pts = (geo.points + offset[:, None] * geo.normals).detach()
        exact = mem.signed_distance(pts, method="exact")
        # placed along the normal, well inside the radius of curvature (25 nm): d = -offset
        torch.testing.assert_close(exact, -offset, rtol=0, atol=1e-10)
        grid_pts, params = search_grid(mem, q)
        near = nearest_grid_point(grid_pts, params, pts, mem.grid.num_cells, X_MAX)
        assert (exact.abs() <= near.distance + 1e-12).all()
        errors.append((mem.signed_distance(pts) - exact).abs().max().item())
    # the tangent-plane error is about kappa t^2 / 2 for a grid spacing t ~ h / q
    assert errors[1] < 0.03
    assert errors[0] / errors[1] > 3


def test_geometry_reuse_matches_the_standalone_path_and_checks_its_size():
    mem = perturbed_membrane(5, 5, amplitude=5.0, seed=9, q=2)
    pts = _random_obstacles(15, 9)
    torch.testing.assert_close(mem.signed_distance(pts, geometry=mem()), mem.signed_distance(pts))
    other = perturbed_membrane(5, 5, amplitude=5.0, seed=9, q=3)
    with pytest.raises(ValueError, match="geometry has"):
        mem.signed_distance(pts, geometry=other())


def _switch_pair(mem, seed):
    """Two obstacle positions just either side of the bisector of the two nearest grid points."""
    geo = mem()
    points = geo.points.detach()
    gen = torch.Generator().manual_seed(seed)
    f0 = points[int(torch.randint(points.shape[0], (1,), generator=gen))] + torch.tensor([0.3, 0.2, -1.5], dtype=torch.float64)
    a, b = torch.cdist(f0[None], points)[0].topk(2, largest=False).indices
    ra, rb = points[a], points[b]
    direction = rb - ra
    # |F - ra|^2 = |F - rb|^2 on F = f0 + t (rb - ra)
    t = ((rb * rb).sum() - (ra * ra).sum() - 2 * (f0 * direction).sum()) / (2 * (direction * direction).sum())
    sides = [f0 + (t - 1e-3) * direction, f0 + (t + 1e-3) * direction]
    return torch.stack(sides), (int(a), int(b))


@pytest.mark.parametrize("method", ["grid", "exact"])
def test_gradcheck_of_the_distance_on_both_sides_of_a_nearest_point_switch(method):
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=10, q=2)
    pts, (a, b) = _switch_pair(mem, 10)
    geo = mem()
    index = nearest_grid_point(geo.points, geo.params, pts, mem.grid.num_cells, X_MAX).index.tolist()
    assert index == [a, b]
    d = mem.signed_distance(pts)
    if method == "grid":
        assert abs(d[0] - d[1]) > 1e-4  # the grid distance jumps at the switch
    for side in (pts[:1], pts[1:]):
        assert gradcheck_energy(mem, lambda m, p=side: m.signed_distance(p, method=method, geometry=m()))


def test_gradcheck_of_the_exact_distance_on_random_points():
    mem = perturbed_membrane(5, 5, amplitude=3.0, seed=11, q=2)
    pts = _random_obstacles(6, 11, x_range=(-X_MAX, 2 * X_MAX), z=6.0)
    pts[:, 1] = pts[:, 1].clamp(20.0, 80.0)  # interior closest points
    assert gradcheck_energy(mem, lambda m: m.signed_distance(pts, method="exact"))


def test_distance_follows_the_dtype_and_handles_no_obstacles():
    mem = perturbed_membrane(5, 5, amplitude=4.0, seed=12, q=2).to(torch.float32)
    pts = _random_obstacles(10, 12).to(torch.float32)
    d = mem.signed_distance(pts)
    assert d.dtype == torch.float32
    ref = mem.to(torch.float64).signed_distance(pts.double())
    torch.testing.assert_close(d.double(), ref, rtol=0, atol=1e-3)
    empty = mem.signed_distance(torch.zeros(0, 3, dtype=torch.float64))
    assert empty.shape == (0,)


def test_bad_distance_input_names_the_argument():
    mem = tm.Membrane(5, 5, X_MAX, 100.0, q=2)
    good = torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="points contains NaN"):
        mem.signed_distance(torch.tensor([[0.0, 1.0, float("nan")]], dtype=torch.float64))
    with pytest.raises(ValueError, match="points contains NaN or infinite"):
        mem.signed_distance(torch.tensor([[float("inf"), 1.0, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"points must have shape \(\*, 3\)"):
        mem.signed_distance(torch.zeros(4, dtype=torch.float64))
    with pytest.raises(TypeError, match="points has dtype torch.float32"):
        mem.signed_distance(good.float())
    with pytest.raises(ValueError, match="method must be one of"):
        mem.signed_distance(good, method="closest")
    with pytest.raises(ValueError, match="search_q must be an integer"):
        mem.signed_distance(good, search_q=0)
    with pytest.raises(TypeError, match="geometry must be a Geometry"):
        mem.signed_distance(good, geometry=good)


def _far_out_projection(counting: list):
    """Obstacles 0.03 nm off a surface at y ~ 5000 nm (where a lamellipodium has moved): f = |r - F|^2 / 2 is
    about 5e-4 nm^2, and its rounding (|e| eps |F|) exceeds what the halvings accept.  Returns the closest
    points' parameters and the projection's; ``counting`` gets the number of points of each evaluation."""
    mem = perturbed_membrane(7, 9, x_max=500.0, L2=800.0, amplitude=20.0, seed=1)
    with torch.no_grad():
        mem.control_points[..., 1] += 5000.0
    g = torch.Generator().manual_seed(0)
    s0 = torch.rand(200, 2, generator=g, dtype=torch.float64) * torch.tensor([500.0, 700.0]) + torch.tensor([0.0, 50.0])
    with torch.no_grad():
        geo = mem.evaluate(s0)
        points = geo.points + 0.03 * geo.normals
    start = s0 + torch.randn(200, 2, generator=g, dtype=torch.float64) * 3.0
    at = mem.basis.at
    mem.basis.at = lambda s: counting.append(len(s)) or at(s)  # count the evaluations, each of the points still going
    return s0, project(mem, points, start)


def test_a_trial_within_the_rounding_of_f_is_accepted_and_nothing_halves():
    """The points' last Newton steps (1e-8 cells and less) lower f by less than it rounds: accepted within
    distance.ROUNDING_ULPS of |e| |F|, every point converges in a few steps, with no halvings.  With f's
    relative 1e-12 alone they halved seven times each and left as stalled."""
    calls = []
    s0, s = _far_out_projection(calls)
    assert float((s - s0).abs().max()) < 1e-6  # every point at its closest point
    assert len(calls) <= 8 and set(calls) == {200}, calls  # a handful of steps of all the points, no halvings


def test_ends_that_stall_on_rounding_leave_the_projection_without_holding_the_others(monkeypatch):
    """Blind to f's rounding, a few points cannot shrink their last step below it: they leave the iteration, the
    others converge as before, and every point ends at its closest point.  Before the stall exit, one such point
    made every point take all 12 steps with 8 halvings each (90 evaluations of the basis here)."""
    monkeypatch.setattr(distance_module, "ROUNDING_ULPS", 0.0)
    calls = []
    s0, s = _far_out_projection(calls)
    assert float((s - s0).abs().max()) < 1e-6  # every point at its closest point
    assert len(calls) < 60, len(calls)
    assert min(calls) < 200  # the later evaluations are of the points still iterating only
    # the halvings evaluate the points whose f grew alone: 3107 points in all here, where evaluating every point
    # still going at each halving took 7784
    assert sum(calls) < 4000, sum(calls)
