"""Turn a Scene into the objects of a run: membrane, obstacles, energy terms, motion.

Only the effects a scene names are built: a term that is absent is never constructed
or evaluated, and the problem computes only the inputs its terms require (no distance
search without obstacle terms, no boundary lines without boundary terms, no frozen
shape without Pull or Volume).
"""
from __future__ import annotations

import dataclasses

import torch

from .. import energies
from ..energies.regularization import MeshRegularity, TangentialFriction
from ..membrane import Membrane
from ..obstacles import Obstacles
from .loop import SolverSettings
from .problem import QuasistaticProblem
from .remesh import Reparametrizer
from .scene import Scene


@dataclasses.dataclass
class Run:
    """The objects a scene builds.

    Attributes:
        scene: the scene.
        membrane: the fitted initial membrane.
        problem: energy terms and frozen state (owns the obstacles).
        motion: ``motion(t) -> (M, 3)`` obstacle positions, or None without obstacles.
        settings: solver settings.
        generator: the run's torch.Generator, seeded from the scene (for stochastic steps).
        reparametrizer: the Reparametrizer of ``[solver] reparametrize``, or None.
    """

    scene: Scene
    membrane: Membrane
    problem: QuasistaticProblem
    motion: object
    settings: SolverSettings
    generator: torch.Generator
    reparametrizer: Reparametrizer | None = None


def build_terms(scene: Scene, geometry, boundary) -> dict:
    """Energy terms of the effects present in the scene, in a fixed order.

    ``geometry`` and ``boundary`` (``membrane()`` and ``membrane.boundary()``) are the initial
    shape's: the area target, the local-area reference, the mesh reference, the held edges.
    """
    eff = scene.effects
    terms = {}
    if eff.bending is not None:
        terms["bending"] = energies.Bending(eff.bending.mu_bend)
    if eff.area is not None:
        terms["area"] = energies.AreaGlobal(eff.area.mu_area, float(geometry.area))
    if eff.tension is not None:
        terms["tension"] = energies.Tension(eff.tension.sigma)
    if eff.area_local is not None:
        terms["area_local"] = energies.AreaLocal.from_geometry(geometry, eff.area_local.mu_area_local,
                                                               eff.area_local.alpha, eff.area_local.beta)
    if eff.push is not None:
        terms["push"] = energies.Push(eff.push.mu_push)
    if eff.tether is not None:
        limits = None
        if any(o.f_max is not None for o in scene.obstacles):
            limits = torch.tensor([eff.tether.f_max if o.f_max is None else o.f_max for o in scene.obstacles],
                                  dtype=torch.float64)
        terms["tether"] = energies.Tether(eff.tether.mu_tether, eff.tether.f_max, limits)
    if eff.pull is not None:
        terms["pull"] = energies.Pull(eff.pull.mu_pull)
    if eff.volume is not None:
        terms["volume"] = energies.Volume(eff.volume.mu_vol)
    if eff.rear is not None:
        terms["rear"] = energies.RearBoundary(eff.rear.mu_rear, eff.rear.direction)
    if eff.edges is not None:
        terms["edges"] = energies.EdgeHold(eff.edges.mu_edge, boundary)
    if eff.tangential is not None:
        terms["friction"] = TangentialFriction(eff.tangential.mu_tan)
    if eff.mesh is not None:
        terms["mesh"] = MeshRegularity(eff.mesh.mu_mesh, geometry)
    if not terms:
        raise ValueError(f"scene {scene.name!r} switches on no energy term")
    return terms


def build(scene: Scene, device: torch.device | str | None = None) -> Run:
    """Build the run of a scene on ``device`` (default CPU) in the scene's dtype."""
    scene.check_supported()
    cfg = scene.membrane
    dtype = scene.torch_dtype
    membrane = Membrane.fit(cfg.initial.surface(cfg.x_max), cfg.n1, cfg.n2, cfg.x_max, cfg.L2,
                            q=cfg.q, rule=cfg.rule, order=cfg.order, dtype=dtype, device=device)
    with torch.no_grad():
        geometry = membrane()
        boundary = membrane.boundary()
    sa = geometry.area_element
    worst = int(torch.argmin(sa))
    if not bool(torch.isfinite(sa).all()) or float(sa[worst]) <= 1e-8 * float(sa.mean()):
        s = geometry.params[worst].tolist()
        raise ValueError(
            f"membrane.initial: the initial shape is degenerate near s = ({s[0]:.4g}, {s[1]:.4g}) nm "
            f"(area element {float(sa[worst]):.3g} against a mean of {float(sa.mean()):.3g})"
        )
    terms = build_terms(scene, geometry, boundary)
    for term in terms.values():
        term.to(device=membrane.control_points.device, dtype=dtype)
    obstacles = None
    if scene.obstacles:
        points = torch.tensor([o.position for o in scene.obstacles], dtype=dtype)
        tethered = torch.tensor([o.tethered for o in scene.obstacles], dtype=torch.bool)
        obstacles = Obstacles(points, tethered, dtype=dtype, device=membrane.control_points.device)
    problem = QuasistaticProblem(membrane, terms, obstacles)
    motion = None
    if obstacles is not None:
        def motion(t: float) -> torch.Tensor:
            return torch.tensor(scene.obstacle_positions(t), dtype=dtype, device=membrane.control_points.device)
    s = scene.solver
    settings = SolverSettings(grad_tol=s.grad_tol, contact_tol=s.fixed_point_tol, max_outer=s.max_outer,
                              max_inner=s.max_iter, history=s.history, coordinates=s.coordinates)
    generator = torch.Generator(device=membrane.control_points.device).manual_seed(scene.seed)
    reparametrizer = None
    if s.reparametrize:
        reparametrizer = Reparametrizer(geometry, fidelity=s.reparametrize_fidelity, max_iter=s.reparametrize_iter,
                                        target=s.reparametrize_target)
    return Run(scene, membrane, problem, motion, settings, generator, reparametrizer)
