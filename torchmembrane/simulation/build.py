"""Turn a Scene into the objects of a run: membrane, obstacles, effects and their terms, processes.

Only the effects a scene names are built: a term that is absent is never constructed
or evaluated, and the problem computes only the inputs its terms require (no distance
search without obstacle terms, no boundary lines without boundary terms, no frozen
shape without Pull or Volume).
"""
from __future__ import annotations

import dataclasses
import warnings

import torch

from ..config import SceneError
from ..effects import BuildContext, Effect, build_effects
from ..filaments.placement import place_filaments
from ..filaments.growth import GrowthEffect, GrowthProcess
from ..filaments.process import FilamentProcess, FilamentRuptures, contact_law
from ..membrane import Membrane
from ..obstacles import Obstacles
from ..process import Process
from .problem import QuasistaticProblem
from .predictor import TranslationPredictor
from .processes import ObstacleMotion, PrescribedMotion, Reparametrize
from .remesh import Reparametrizer
from .scene import Scene
from .sections import SolverConfig


@dataclasses.dataclass
class Run:
    """The objects a scene builds.

    Attributes:
        scene: the scene.
        membrane: the fitted initial membrane.
        problem: energy terms and frozen state (owns the obstacles).
        effects: the scene's effects, in registry order.
        processes: every per-step process (motion, re-parametrization, the effects' own).
        motion: ``motion(t, obstacles) -> (M, 3)`` prescribed positions, or None without obstacles.
        settings: the scene's solver config.
        generator: the run's torch.Generator, seeded from the scene (every random draw).
        reference_area_element: (N,) sqrt(a0) of the initial shape (for the records' area ratios).
    """

    scene: Scene
    membrane: Membrane
    problem: QuasistaticProblem
    effects: list[Effect]
    processes: list[Process]
    motion: PrescribedMotion | None
    settings: SolverConfig
    generator: torch.Generator
    reference_area_element: torch.Tensor

    @property
    def obstacles(self) -> Obstacles | None:
        return self.problem.obstacles

    @property
    def reparametrizer(self) -> Reparametrizer | None:
        return next((p.reparametrizer for p in self.processes if isinstance(p, Reparametrize)), None)


def _check_initial_shape(geometry) -> None:
    sa = geometry.area_element
    worst = int(torch.argmin(sa))
    if not bool(torch.isfinite(sa).all()) or float(sa[worst]) <= 1e-8 * float(sa.mean()):
        s = geometry.params[worst].tolist()
        raise ValueError(
            f"membrane.initial: the initial shape is degenerate near s = ({s[0]:.4g}, {s[1]:.4g}) nm "
            f"(area element {float(sa[worst]):.3g} against a mean of {float(sa.mean()):.3g})"
        )


def _check_inputs(scene: Scene, effects: list[Effect]) -> None:
    """Scene errors that only the built terms reveal: no term at all, or a term that reads absent obstacles."""
    if not any(effect.terms for effect in effects):
        raise SceneError("effects", "switches on no energy term; name at least one effect, e.g. [effects.bending]")
    if not scene.obstacles and scene.filaments is None:
        for effect in effects:
            if any("distances" in getattr(t, "requires", ()) for t in effect.terms.values()):
                raise SceneError(f"effects.{effect.name}", "reads the obstacles' distances, but the scene has no "
                                                           "[[obstacles]]; add one or remove the effect")


def _warn_about_obstacles(scene: Scene, geometry, boundary, problem) -> None:
    """Warnings (not errors) for obstacles that cannot act as the scene probably means."""
    if not scene.obstacles:
        return
    if "distances" not in problem.requires:
        warnings.warn(f"scene {scene.name!r}: {len(scene.obstacles)} obstacle(s) but no effect reads them "
                      f"(such as push or tether), so they do nothing", UserWarning, stacklevel=3)
    y = torch.cat([geometry.points[:, 1], boundary.points[:, 1]])  # the quadrature points and the edges
    low, high = round(float(y.min()), 3) + 0.0, round(float(y.max()), 3) + 0.0  # + 0.0: no "-0"
    margin = max(scene.membrane.x_max / (scene.membrane.n1 - 1), scene.membrane.L2 / (scene.membrane.n2 - 1))
    for i, o in enumerate(scene.obstacles):  # a cell's margin: the samples miss a hairpin's very tip
        if not low - margin <= o.position[1] <= high + margin:
            warnings.warn(f"obstacles[{i}]: y = {o.position[1]:g} nm lies outside the sheet's extent in y "
                          f"[{low:g}, {high:g}] nm (x wraps with the period, y does not)", UserWarning,
                          stacklevel=3)


def _obstacles(scene: Scene, dtype, device) -> Obstacles | None:
    if not scene.obstacles:
        return None
    points = torch.tensor([o.position for o in scene.obstacles], dtype=dtype)
    tethered = torch.tensor([o.tethered for o in scene.obstacles], dtype=torch.bool)
    f_max = torch.tensor([float("nan") if o.f_max is None else o.f_max for o in scene.obstacles], dtype=dtype)
    return Obstacles(points, tethered, f_max=f_max, dtype=dtype, device=device)


def _filaments(scene: Scene, geometry, generator: torch.Generator):
    """The initial filaments (filaments.scene), their obstacles, their process and the coupled growth's effect.

    None, None, None without [filaments]; the effect is None unless ``growth = "coupled"``.
    """
    cfg = scene.filaments
    if cfg is None:
        return None, None, None
    edge = scene.effects.leading_edge if "leading_edge" in scene.effects.active else None
    band = None if edge is None else (edge.band_centre(scene.membrane.L2), edge.width)
    filaments = place_filaments(geometry, cfg.count, cfg.depth, generator, band if cfg.placement == "band" else None,
                                plane=cfg.direction_plane)
    band_width = scene.membrane.L2 if band is None else band[1]
    law = contact_law(scene.effects)
    growth = GrowthEffect(cfg, law) if cfg.growth == "coupled" else None
    process = FilamentProcess(filaments, cfg, scene.membrane.x_max, band, band_width, steer_rear=cfg.steer_rear,
                              steer_relaxation=cfg.steer_relaxation,
                              leave_at_rear=cfg.leave_at_rear, force_law=law if cfg.growth == "implicit" else None,
                              growth_term=None if growth is None else growth.term)
    obstacles = Obstacles(filaments.ends, filaments.tethered, ids=filaments.ids, dtype=geometry.points.dtype,
                          device=geometry.points.device)
    return obstacles, process, growth


def build(scene: Scene, device: torch.device | str | None = None, points_per_cell: int = 4) -> Run:
    """Build the run of a scene on ``device`` (default CPU) in the scene's dtype."""
    scene.check_supported()
    cfg = scene.membrane
    dtype = scene.torch_dtype
    membrane = Membrane.fit(cfg.initial.surface(cfg.x_max), cfg.n1, cfg.n2, cfg.x_max, cfg.L2,
                            q=cfg.q, rule=cfg.rule, order=cfg.order, dtype=dtype, device=device)
    device = membrane.control_points.device
    with torch.no_grad():
        geometry = membrane()
        boundary = membrane.boundary(points_per_cell)
    _check_initial_shape(geometry)
    generator = torch.Generator(device=device).manual_seed(scene.seed)
    obstacles, filament_process, growth = _filaments(scene, geometry, generator)
    if obstacles is None:
        obstacles = _obstacles(scene, dtype, device)
    context = BuildContext(membrane, geometry, boundary, obstacles, points_per_cell, scene)
    effects = build_effects(scene.effects, context, dtype=dtype, device=device)
    if growth is not None:
        effects.append(growth)
    _check_inputs(scene, effects)
    problem = QuasistaticProblem(membrane, effects, obstacles, points_per_cell)
    _warn_about_obstacles(scene, geometry, boundary, problem)
    s = scene.solver
    processes: list[Process] = []
    if s.reparametrize:
        processes.append(Reparametrize(Reparametrizer(geometry, fidelity=s.reparametrize_fidelity,
                                                      max_iter=s.reparametrize_iter, target=s.reparametrize_target,
                                                      hessian="exact" if s.method == "newton" else "projected"),
                                         every=s.reparametrize_every))
    motion = None
    if scene.obstacles:
        motion = PrescribedMotion(scene.obstacles)
        processes.append(ObstacleMotion())
    if filament_process is not None:
        processes += [filament_process, FilamentRuptures(filament_process)]
        if growth is not None:
            processes.append(GrowthProcess(filament_process, growth.term))
    for effect in effects:
        processes += effect.processes()
    if s.translate is not None and s.predict_translation:
        processes.append(TranslationPredictor(s.translate, points_per_cell))
    names = [p.name for p in processes]
    if len(set(names)) != len(names):
        raise ValueError(f"two processes share a name: {names}")
    return Run(scene, membrane, problem, effects, processes, motion, s, generator,
               geometry.area_element.detach().clone())
