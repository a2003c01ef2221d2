"""The snapshot figure: one shared colour scale, all obstacles coloured by tether, sections beside."""
import numpy as np
import torch
from matplotlib.image import imread
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

import torchmembrane as tm
from torchmembrane.io.figures import FREE_COLOR, TETHERED_COLOR, meshes_figure, save_meshes, section


def test_snapshot_figure_shares_one_colour_scale_and_draws_sections(tmp_path):
    flat = tm.Membrane(5, 5, 100.0, 100.0, q=2)
    i, j = np.meshgrid(np.arange(flat.grid.shape[0]), np.arange(flat.grid.shape[1]), indexing="ij")
    bump = torch.zeros_like(flat.control_points)
    bump[..., 2] = torch.as_tensor(20.0 * np.exp(-((i - 2.0) ** 2 + (j - 3.0) ** 2) / 2.0))
    bumped = flat.like(flat.control_points.detach() + bump)
    membranes = {"flat": flat, "bumped": bumped}
    meshes = {t: m.to_trimesh() for t, m in membranes.items()}
    points = np.array([[50.0, 50.0, 25.0], [50.0, 20.0, -10.0], [5.0, 80.0, 5.0]])  # (M, 3)
    obstacles = {t: points for t in meshes}
    tethered = {t: np.array([True, False, True]) for t in meshes}
    sections = {t: {"x = 50": section(m), "x = 0": section(m, 0.0)} for t, m in membranes.items()}
    options = dict(tethered=tethered, sections=sections, shared_scale=True)

    fig = meshes_figure(meshes, obstacles, view=(20, -40), ncols=2, **options)
    panels = [ax for ax in fig.axes if ax.name == "3d"]
    surfaces = [c for ax in panels for c in ax.collections if isinstance(c, Poly3DCollection)]
    assert len(panels) == len(surfaces) == 2
    largest = max(abs(m.vertex_attributes["mean_curvature"][m.faces].mean(1)).max() for m in meshes.values())
    flat_largest = abs(meshes["flat"].vertex_attributes["mean_curvature"]).max()
    for surface in surfaces:  # one symmetric scale, set by the bumped panel, also in the flat one
        assert np.isclose(surface.norm.vmax, largest) and surface.norm.vmin == -surface.norm.vmax
    assert largest > 10 * flat_largest
    bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    assert len(bars) == 1 and np.allclose(bars[0].get_ylim(), (-largest, largest))
    fig.draw_without_rendering()  # 3D scatters sort their colours by depth at a draw
    for ax in panels:  # every obstacle, bronze while tethered, silver once broken
        colors = ax.collections[-1].get_facecolors()[:, :3]  # (M, 3) in depth order
        assert len(colors) == 3
        assert np.isclose(colors, TETHERED_COLOR).all(1).sum() == 2 and np.isclose(colors, FREE_COLOR).all(1).sum() == 1
    profiles = [ax for ax in fig.axes if ax.name != "3d" and ax not in bars]
    assert len(profiles) == 2 and all(ax.get_aspect() == 1.0 for ax in profiles)
    assert profiles[0].get_xlim() == profiles[1].get_xlim() and profiles[0].get_ylim() == profiles[1].get_ylim()
    profile = profiles[1].lines[-1].get_xydata()  # the bumped section, z against y
    assert np.allclose(profile, sections["bumped"]["x = 50"][:, 1:]) and profile[:, 1].max() > 5.0

    path = save_meshes(tmp_path / "figs" / "snapshots.png", meshes, obstacles, view=(20, -40), ncols=2, **options)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = imread(path)[..., :3]  # (H, W, 3) in [0, 1]
    assert image.shape[1] > image.shape[0] > 200
    assert (image.min(-1) < 0.9).mean() > 0.03 and image.std() > 0.05  # drawn on, not blank


def test_the_solver_figure_names_the_iterations_of_the_run_s_method(tmp_path):
    import json

    from torchmembrane.io.render import _solver_method, solver_figure

    records = [dict(time=0.1 * k, iterations=3 + k, line_search_steps=4 + k, min_area_ratio=0.9, max_area_ratio=1.1)
               for k in range(3)]
    for method, label in (("newton", "Newton steps"), ("lbfgs", "L-BFGS iterations"), (None, "solver iterations")):
        fig = solver_figure(records, method)
        texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert texts == [label, "line-search evaluations"]
        assert list(fig.axes[0].lines[0].get_ydata()) == [3, 4, 5]
    (tmp_path / "scene.json").write_text(json.dumps({"solver": {"method": "newton"}}))
    assert _solver_method(tmp_path) == "newton"
    assert _solver_method(tmp_path / "missing") is None
