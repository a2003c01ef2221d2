"""Matplotlib figures of membranes, drawn with the object API (headless, no backend change).

:func:`meshes_figure` draws one 3D panel per titled mesh, optionally with a 2D section of
the surface beside each panel (:func:`section`); :func:`save_meshes` writes it to a PNG.
Obstacles are bronze while tethered and silver once their tether broke, as in the meshes
of ``experiments/tethered_obstacles.py``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

TETHERED_COLOR = (184 / 255, 115 / 255, 51 / 255)  # bronze
FREE_COLOR = (192 / 255, 192 / 255, 192 / 255)  # silver
DEFAULT_LABEL = "mean curvature H (1/nm)"



def _matplotlib():
    """matplotlib with the parts used here, imported on first use (it took half of the package's import)."""
    import matplotlib
    import matplotlib.cm
    import matplotlib.colors
    import matplotlib.ticker

    return matplotlib


def _figure(**kwargs):
    """A matplotlib Figure: the object API, no pyplot, no global backend switch."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)

def section(membrane, s1: float | None = None, samples: int = 241) -> np.ndarray:
    """Points (samples, 3) of the surface along the parameter line s1 = const, s2 from 0 to L2.

    ``s1`` defaults to x_max / 2; at that parameter value the points lie near the plane
    x = x_max / 2 (exactly there while the membrane has not moved in x).
    """
    grid = membrane.grid
    s1 = grid.x_max / 2 if s1 is None else float(s1)
    s2 = np.linspace(0.0, grid.L2, samples)
    s = np.stack([np.full_like(s2, s1), s2], -1)  # (samples, 2)
    with torch.no_grad():
        points = membrane.evaluate(s).points  # (samples, 3)
    return points.detach().cpu().double().numpy()


def _obstacle_colors(count: int, tethered) -> list:
    if tethered is None:
        return [TETHERED_COLOR] * count
    return [TETHERED_COLOR if tied else FREE_COLOR for tied in np.asarray(tethered, dtype=bool)]


def _face_values(mesh, values) -> np.ndarray:
    values = mesh.vertex_attributes["mean_curvature"] if values is None else np.asarray(values)
    return values[mesh.faces].mean(1)  # (faces,)


def _shading(mesh, view) -> np.ndarray:
    """(faces,) brightness factor in [0.6, 1]: two-sided Lambert light from the viewer, a bit above."""
    elev, azim = np.radians(view[0] + 20.0), np.radians(view[1])
    light = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    return 0.6 + 0.4 * np.abs(mesh.face_normals @ light)


def draw_mesh(ax, mesh, values=None, obstacles=None, cmap="coolwarm", label=DEFAULT_LABEL, *,
              norm=None, tethered=None, view=None, limits=None):
    """Draw a trimesh on a 3D axis, faces coloured by a per-vertex quantity (default H).

    ``norm`` fixes the colour scale (default: symmetric about 0 at this mesh's largest
    |value|); ``tethered`` (M,) colours the obstacles (bronze tethered, silver free;
    default all bronze); ``view`` (elev, azim) shades the faces as lit from the viewer;
    ``limits`` (3, 2) sets the axis limits (default: a cube around the mesh).
    The surface collection carries the norm and colour map (``collection.norm``).
    Returns the ScalarMappable for a colour bar.
    """
    matplotlib = _matplotlib()
    face_values = _face_values(mesh, values)
    if norm is None:
        limit = max(abs(face_values).max(), 1e-12)
        norm = matplotlib.colors.Normalize(-limit, limit)
    v = mesh.vertices
    surf = ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=mesh.faces, linewidth=0.0, antialiased=False,
                           shade=False)
    colors = matplotlib.colormaps[cmap](norm(face_values))  # (faces, 4)
    if view is not None:
        colors[:, :3] *= _shading(mesh, view)[:, None]
    surf.set_facecolor(colors)
    surf.set_norm(norm)  # no array set: the colours above stay, the scale is on record
    surf.set_cmap(cmap)
    if obstacles is not None and len(obstacles):
        obstacles = np.asarray(obstacles)
        ax.scatter(obstacles[:, 0], obstacles[:, 1], obstacles[:, 2], c=_obstacle_colors(len(obstacles), tethered),
                   s=30, edgecolors="k", linewidths=0.6, depthshade=False, zorder=10)
    if limits is None:
        span = np.ptp(v, axis=0).max() / 2
        centre = (v.max(0) + v.min(0)) / 2
        limits = np.stack([centre - span, centre + span], -1)
    else:
        ax.set_box_aspect(np.ptp(np.asarray(limits), axis=1))  # equal scale in x, y and z
    for setter, lim in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), limits):
        setter(*lim)
    ax.set_xlabel("x (nm)")
    ax.set_ylabel("y (nm)")
    ax.set_zlabel("z (nm)")
    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    mappable.set_array([])
    mappable.colorbar_label = label
    return mappable


def draw_section(ax, points, obstacles=None, tethered=None, near: float = 50.0, limits=None, references=None):
    """The y-z profile of section points (K, 3) on a 2D axis, equal aspect.

    Obstacles (M, 3) within ``near`` nm in x of the section's mean x are marked
    (bronze tethered, silver free).  ``references`` {label: (K, 3)} are further profiles,
    drawn dashed in grey behind it.  ``limits`` ((y0, y1), (z0, z1)) default to the data.
    """
    for k, (name, ref) in enumerate((references or {}).items()):
        ref = np.asarray(ref)
        ax.plot(ref[:, 1], ref[:, 2], color="0.55", lw=1.0, ls=("--", ":", "-.")[k % 3], label=name)
    points = np.asarray(points)
    ax.plot(points[:, 1], points[:, 2], color="0.1", lw=1.4)
    if obstacles is not None and len(obstacles):
        obstacles = np.asarray(obstacles)
        colors = np.array(_obstacle_colors(len(obstacles), tethered))
        close = np.abs(obstacles[:, 0] - points[:, 0].mean()) <= near
        if close.any():
            ax.scatter(obstacles[close, 1], obstacles[close, 2], c=colors[close], s=28, edgecolors="k",
                       linewidths=0.6, zorder=3)
    if limits is not None:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("y (nm)", fontsize=8, labelpad=1)
    ax.set_ylabel("z (nm)", fontsize=8, labelpad=1)
    ax.grid(True, lw=0.3, color="0.85")
    ax.tick_params(labelsize=7)


def _padded(lo, hi, pad=0.06):
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    margin = pad * (hi - lo).max()
    return np.stack([lo - margin, hi + margin], -1)


def _as_profiles(entry) -> dict:
    """A section entry: one (K, 3) array, or {label: (K, 3)} with the main profile first."""
    return dict(entry) if isinstance(entry, dict) else {"": entry}


def _section_legend(ax, main: str, references: dict):
    """Legend of a section panel: the profiles and the two obstacle colours."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="0.1", lw=1.4, label=main or "section")]
    handles += [Line2D([], [], color="0.55", lw=1.0, ls=("--", ":", "-.")[k % 3], label=name)
                for k, name in enumerate(references)]
    handles += [Line2D([], [], ls="", marker="o", mfc=color, mec="k", mew=0.6, label=name)
                for color, name in ((TETHERED_COLOR, "tethered obstacle"), (FREE_COLOR, "tether broken"))]
    ax.legend(handles=handles, fontsize=6, loc="center left", frameon=False, handlelength=2.0,
              borderaxespad=0.3, labelspacing=0.25)


def _shared_limits(meshes: dict, obstacles: dict, sections: dict, color_quantile: float):
    """One symmetric colour norm (and its bar's ``extend``) and common 3D and section limits for all panels."""
    matplotlib = _matplotlib()
    values = np.concatenate([abs(_face_values(m, None)) for m in meshes.values()])
    limit = max(float(np.quantile(values, color_quantile)), 1e-12)
    extend = "both" if limit < values.max() else "neither"
    verts = [m.vertices for m in meshes.values()] + [np.asarray(obstacles[t]) for t in meshes
                                                      if t in obstacles and len(obstacles[t])]
    verts = np.concatenate(verts)
    limits2d = None
    if sections:
        prof = np.concatenate([np.asarray(p)[:, 1:] for v in sections.values() for p in v.values()])
        limits2d = _padded(prof.min(0), prof.max(0))
    return matplotlib.colors.Normalize(-limit, limit), extend, _padded(verts.min(0), verts.max(0), 0.02), limits2d


def _plain_figure(meshes, obstacles, tethered, view, ncols, nrows, cmap, label) -> "matplotlib.figure.Figure":
    """One 3D panel per mesh, each with its own colour bar (the layout without sections or a shared scale)."""
    fig = _figure(figsize=(4.2 * ncols, 4.0 * nrows))
    for k, title in enumerate(meshes):
        ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
        mappable = draw_mesh(ax, meshes[title], obstacles=obstacles.get(title), cmap=cmap, label=label,
                             tethered=tethered.get(title))
        ax.view_init(*view)
        ax.set_title(title, fontsize=10)
        fig.colorbar(mappable, ax=ax, shrink=0.6, pad=0.12, label=mappable.colorbar_label)
    fig.tight_layout()
    return fig


def _style_panel(ax, title: str, view) -> None:
    """Few ticks, small labels close to the axes, the title inside the panel's top left."""
    matplotlib = _matplotlib()
    ax.view_init(*view)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(matplotlib.ticker.MaxNLocator(4))
        axis.labelpad = -2
        axis.label.set_fontsize(8)
    ax.tick_params(labelsize=7, pad=-1)
    ax.set_title(title, fontsize=10, loc="left", y=0.9)


def meshes_figure(meshes: dict, obstacles: dict | None = None, view=(25, -60), ncols: int | None = None, *,
                  tethered: dict | None = None, sections: dict | None = None, shared_scale: bool = False,
                  color_quantile: float = 1.0, section_title: str = "section", cmap: str = "coolwarm",
                  label: str = DEFAULT_LABEL) -> "matplotlib.figure.Figure":
    """A figure with one 3D panel per titled mesh (colour: mean curvature).

    Args:
        meshes: {title: trimesh} with a ``mean_curvature`` vertex attribute.
        obstacles: {title: (M, 3)} obstacle positions drawn in the panel of that title.
        view: (elev, azim) of the 3D panels.
        ncols: panels per row (default: all in one row).
        tethered: {title: (M,)} tether flags of the obstacles (bronze tethered, silver free).
        sections: {title: (K, 3)} surface points of a section (see :func:`section`), drawn
            as a y-z profile beside the 3D panel of that title, equal aspect; or
            {title: {label: (K, 3)}}: the first is the section (obstacles near its plane
            marked), the others are dashed references, named in a legend.
        shared_scale: one symmetric colour scale, one colour bar and the same axis limits
            in all panels; otherwise each panel has its own scale, bar and limits.
        color_quantile: with ``shared_scale``, the colour limit is this quantile of |H|
            over the faces of all panels (1: the largest; below 1 the bar extends).
        section_title: title of the section panels.

    The 3D surface collections carry their colour scale (``collection.norm``).
    """
    titles = list(meshes)
    ncols = ncols or len(titles)
    nrows = int(np.ceil(len(titles) / ncols))
    obstacles, tethered = obstacles or {}, tethered or {}
    sections = {t: _as_profiles(v) for t, v in (sections or {}).items()}
    with_sections = bool(sections)
    norm = limits3d = limits2d = None
    extend = "neither"
    if shared_scale:
        norm, extend, limits3d, limits2d = _shared_limits(meshes, obstacles, sections, color_quantile)
    if not with_sections and not shared_scale:  # the plain layout: a colour bar per panel
        return _plain_figure(meshes, obstacles, tethered, view, ncols, nrows, cmap, label)
    panel_w, section_w, row_h, bar_w = 3.9, (3.1 if with_sections else 0.0), 3.1, 1.25
    fig = _figure(figsize=((panel_w + section_w) * ncols + bar_w, row_h * nrows + 0.2))
    right = 1.0 - bar_w / fig.get_figwidth()
    cells = fig.add_gridspec(nrows, ncols, left=0.0, right=right, bottom=0.04, top=0.95, wspace=0.08, hspace=0.12)
    mappable = None
    first_legend = True
    for k, title in enumerate(titles):
        cell = cells[divmod(k, ncols)]
        if with_sections:
            cell = cell.subgridspec(1, 2, width_ratios=[panel_w, section_w], wspace=0.3)
            ax = fig.add_subplot(cell[0], projection="3d", computed_zorder=False)
        else:
            ax = fig.add_subplot(cell, projection="3d", computed_zorder=False)
        mappable = draw_mesh(ax, meshes[title], obstacles=obstacles.get(title), cmap=cmap, label=label, norm=norm,
                             tethered=tethered.get(title), view=view, limits=limits3d)
        _style_panel(ax, title, view)
        if not shared_scale:
            fig.colorbar(mappable, ax=ax, shrink=0.6, pad=0.12, label=mappable.colorbar_label)
        if with_sections and title in sections:
            sax = fig.add_subplot(cell[1])
            (main, points), *refs = sections[title].items()
            draw_section(sax, points, obstacles.get(title), tethered.get(title), limits=limits2d,
                         references=dict(refs))
            sax.set_title(section_title, fontsize=8)
            if first_legend:
                _section_legend(sax, main, dict(refs))
                first_legend = False
    if shared_scale and mappable is not None:
        w = fig.get_figwidth()
        cax = fig.add_axes([right + 0.1 / w, 0.2, 0.16 / w, 0.6], label="<colorbar>")
        fig.colorbar(mappable, cax=cax, label=mappable.colorbar_label, extend=extend)
    return fig


def save_meshes(path: Path, meshes: dict, obstacles: dict | None = None, view=(25, -60), ncols: int | None = None,
                *, tethered: dict | None = None, sections: dict | None = None, shared_scale: bool = False,
                color_quantile: float = 1.0, section_title: str = "section", dpi: int = 110) -> Path:
    """Save :func:`meshes_figure` (one 3D panel per titled mesh) as a PNG; returns the path."""
    fig = meshes_figure(meshes, obstacles, view, ncols, tethered=tethered, sections=sections,
                        shared_scale=shared_scale, color_quantile=color_quantile, section_title=section_title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
