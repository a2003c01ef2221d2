"""What an effect is, and the registry that maps a scene's ``[effects.<name>]`` to one.

An effect is one physical ingredient of a scene (bending, a tether, a pressure...).
It brings everything the simulation needs from it, so that the problem, the solver,
the time loop and the writers never name a concrete term:

* ``Config``: its validated, frozen pydantic model (the ``[effects.<name>]`` table);
* ``terms``: the energy terms it adds (named ``nn.Module`` losses);
* ``processes``: the per-step processes it adds (tether rupture, ...);
* :meth:`Effect.hessian`: its share of the preconditioner (sparse PSD matrices and
  low-rank vectors in the control points), unless ``local`` says its terms are sums of
  per-point densities of D, whose blocks the problem takes by automatic differentiation;
* :meth:`Effect.start_solve`: what it resets at the start of every solve, and
  :meth:`Effect.solve_references`: the same as differentiable functions of that shape
  (the implicit gradient of a trajectory carries them back, torchmembrane.implicit);
* :meth:`Effect.branch_distances`: how far each contact is from a change of its terms'
  branch (a tether's cap), where the implicit gradient refuses;
* :meth:`Effect.force_scale`: the largest force it exerts (pN), which sets the solver's
  tolerance;
* diagnostics: the fields it adds to each step record (:meth:`Effect.record`), its
  forces on the obstacles (:meth:`Effect.obstacle_forces`) and the TensorBoard
  scalars it adds (:meth:`Effect.scalars`).

A new effect is a subclass registered once with :func:`register_effect`; a scene then
switches it on by naming its table.  Nothing of an effect a scene does not name is built.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from torch import nn

from ..config import Config


@dataclasses.dataclass(frozen=True)
class BuildContext:
    """What an effect may read when it builds its terms (all of the initial shape, no gradients).

    Attributes:
        membrane: the fitted initial Membrane.
        geometry: ``membrane()`` at the start.
        boundary: ``membrane.boundary(points_per_cell)`` at the start.
        obstacles: the Obstacles (any number, possibly none), or None without obstacles.
        points_per_cell: boundary samples per cell that the problem uses.
        scene: the whole Scene (for effects that read other sections), or None.
    """

    membrane: Any
    geometry: Any
    boundary: Any
    obstacles: Any = None
    points_per_cell: int = 4
    scene: Any = None

    @classmethod
    def initial(cls, membrane, obstacles=None, points_per_cell: int = 4, scene=None) -> "BuildContext":
        """The context of ``membrane``'s current shape as the initial one."""
        with torch.no_grad():
            geometry, boundary = membrane(), membrane.boundary(points_per_cell)
        return cls(membrane, geometry, boundary, obstacles, points_per_cell, scene)


@dataclasses.dataclass
class HessianShare:
    """An effect's share of the preconditioner, in the control points X (3C unknowns).

    Attributes:
        matrices: sparse (3C, 3C) PSD matrices to add.
        low_rank: vectors u (3C,) whose outer products u u^T are added (Woodbury).
        densities: functions Geometry -> scalar, sums of per-point densities at the quadrature
            points whose exact block Hessians are added (the curvature part of a global term).
    """

    matrices: list = dataclasses.field(default_factory=list)
    low_rank: list = dataclasses.field(default_factory=list)
    densities: list = dataclasses.field(default_factory=list)


class Effect:
    """Base of every effect (see the module docstring); subclasses set ``name`` and ``Config``.

    Args:
        config: the validated ``Config`` of the scene's ``[effects.<name>]`` table.
        context: the initial shape and the obstacles (:class:`BuildContext`).
    """

    name: ClassVar[str]
    Config: ClassVar[type[Config]]
    #: its terms are sums over quadrature points of densities of D = (r, r_1, r_2, r_11, r_12, r_22),
    #: so the problem includes them in the per-point Hessian blocks of the preconditioner
    local: ClassVar[bool] = False
    #: its terms are sums over the obstacles of densities of the distances d = (r(s*) - F) . n(s*) at the
    #: frozen contact points, each obstacle's a function of its own d_i alone, so the problem includes them in
    #: the contact points' exact Hessian blocks (closed form in d, optim.distance_blocks)
    contact_local: ClassVar[bool] = False
    #: False for a part of the format that parses but builds nothing yet (a scene using it is refused)
    implemented: ClassVar[bool] = True

    @classmethod
    def check_scene(cls, config: Config, scene) -> None:
        """Checks of ``config`` against the rest of the scene (raise config.field_error); none by default."""

    def __init__(self, config: Config, context: BuildContext):
        self.config = config
        self.terms: dict[str, nn.Module] = self.build(context)

    def build(self, context: BuildContext) -> dict[str, nn.Module]:
        """The named energy terms of this effect."""
        raise NotImplementedError(f"effect {self.name!r} builds no terms")

    def local_terms(self) -> list[nn.Module]:
        """The terms that are per-point densities of D: all of them if ``local``, else none."""
        return list(self.terms.values()) if self.local else []

    def start_solve(self, problem) -> None:
        """Called at the start of every quasistatic solve (a friction resets its reference here)."""

    def before_freeze(self, problem) -> None:
        """Called at every freeze of a solve, before M* and the contact points are taken (none by default)."""

    def solve_references(self, geometry) -> dict[str, torch.Tensor]:
        """The buffers of its terms that :meth:`start_solve` sets, as functions of the shape at the start.

        Keys ``"<term>.<buffer>"``; ``geometry`` is the (differentiable) Geometry of that shape at the
        quadrature points, ``second_order=False``.  None by default.
        """
        return {}

    def branch_distances(self, problem, distances: torch.Tensor) -> torch.Tensor | None:
        """(M,) nm from each contact's distance d to the nearest d where its terms change branch.

        A term that is smooth in d everywhere returns None (the default).  The implicit gradient
        refuses an equilibrium closer than its ``branch_tol`` to a branch change (torchmembrane.implicit).
        """
        return None

    def processes(self) -> list:
        """Per-step processes of this effect (see simulation.processes); none by default."""
        return []

    def hessian(self, problem) -> HessianShare | None:
        """Its share of the preconditioner at the current shape; None for local or omitted effects."""
        return None

    def exact_hessian(self, problem) -> HessianShare | None:
        """Its share of the exact Hessian (the Newton solver's); by default :meth:`hessian`.

        Local and contact-local effects return None: the problem differentiates their terms.
        """
        if self.local or self.contact_local:
            return None
        return self.hessian(problem)

    def force_scale(self, grid) -> float:
        """The largest force (pN) this effect exerts on a membrane of ``grid``; 0 if none of its own."""
        return 0.0

    def obstacle_forces(self, problem, distances: torch.Tensor) -> torch.Tensor | None:
        """(M,) force of each obstacle on the membrane along its normal, pN (> 0: pushes), or None."""
        return None

    def record(self, problem, events: list) -> dict:
        """Fields (plain Python values) this effect adds to a step record."""
        return {}

    def scalars(self, record: dict) -> dict[str, float]:
        """TensorBoard scalars (tag -> value) this effect adds for a step record."""
        return {}

    @property
    def term(self) -> nn.Module:
        """The single term of an effect that has one."""
        (term,) = self.terms.values()
        return term


#: name -> Effect subclass, in registration order (the order terms are built and summed in)
EFFECTS: dict[str, type[Effect]] = {}


def register_effect(cls: type[Effect]) -> type[Effect]:
    """Register an Effect subclass under ``cls.name`` (use as a class decorator).

    Raises ValueError for a name registered by another class, TypeError for a class that
    is not an Effect or whose ``Config`` is not a :class:`torchmembrane.config.Config`.
    """
    if not (isinstance(cls, type) and issubclass(cls, Effect)):
        raise TypeError(f"register_effect takes an Effect subclass, got {cls!r}")
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"{cls.__name__}.name must be an identifier string, got {name!r}")
    config = getattr(cls, "Config", None)
    if not (isinstance(config, type) and issubclass(config, Config)):
        raise TypeError(f"{cls.__name__}.Config must be a torchmembrane.config.Config subclass, got {config!r}")
    known = EFFECTS.get(name)
    if known is not None and known.__qualname__ != cls.__qualname__:
        raise ValueError(f"effect {name!r} is already registered by {known.__module__}.{known.__qualname__}")
    EFFECTS[name] = cls
    return cls


def effect_class(name: str) -> type[Effect]:
    """The registered Effect of ``name`` (KeyError naming the known ones)."""
    try:
        return EFFECTS[name]
    except KeyError:
        raise KeyError(f"no effect {name!r} is registered; known: {', '.join(EFFECTS)}") from None
