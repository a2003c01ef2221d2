"""The tables of a scene other than its effects: membrane, obstacles and motion, time, solver, output.

Each is a frozen pydantic model (:class:`torchmembrane.config.Config`); units nm, pN, s.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Annotated, ClassVar, Optional

import torch
from pydantic import Field, model_validator

from ..config import (Config, Count, Direction, Flag, Integer, NonNegative, Number, Positive, Vector3, choice,
                      field_error)
from ..filaments.scene import FilamentsConfig  # noqa: F401 (the [filaments] table, re-exported)
from ..geometry.basis import MIN_N1, MIN_N2
from ..geometry.quadrature import RULES
from .coordinates import ROTATION_CENTRES

SHAPES = ("flat", "hairpin")
MOTIONS = ("fixed", "piecewise_velocity")
HAIRPIN_PROFILES = ("smooth", "circular")  # surfaces.Hairpin.profile
REPARAMETRIZE_TARGETS = ("metric", "area")  # simulation.remesh.TARGETS


class InitialShape(Config):
    """[membrane.initial]: ``shape = "flat"`` with ``L2`` (r = (s1, s2, 0)), or ``"hairpin"``.

    The hairpin is :class:`torchmembrane.surfaces.Hairpin` with ``flat`` and ``turn`` (nm;
    L2 = 2 flat + turn), shifted so that its foremost point (largest y) lies at
    y = ``tip_y`` and its z range is centred at z = 0.  Keys of the other shape are refused.
    """

    shape: choice(*SHAPES) = Field(description='the initial surface: "flat", the sheet r = (s1, s2, 0), or '
                                               '"hairpin", two flat parts joined by a U-turn towards -z')
    L2: Optional[Positive] = Field(None, description="length of the sheet in y, nm: it spans 0 <= y <= L2")
    flat: Optional[NonNegative] = Field(None, description="length of each flat part, nm")
    turn: Optional[Positive] = Field(None, description="arc length of the U-turn, nm (L2 = 2 flat + turn)")
    tip_y: Optional[Number] = Field(None, description="y of the foremost point (the middle of the turn), nm; the "
                                                      "z range is centred at z = 0")
    profile: choice(*HAIRPIN_PROFILES) = Field("smooth", description=(
        'the curvature of the U-turn: "smooth", (2 pi/turn) sin^2(pi t/turn), which is zero where it meets the flat '
        'parts, or "circular", the constant pi/turn of a half circle'))

    KEYS: ClassVar[dict] = {"flat": ("shape", "L2"), "hairpin": ("shape", "flat", "turn", "tip_y", "profile")}
    REQUIRED: ClassVar[dict] = {"flat": ("L2",), "hairpin": ("flat", "turn")}

    @classmethod
    def allowed_keys(cls, data: dict) -> tuple[str, ...]:
        return cls.KEYS.get(data.get("shape"), tuple(cls.model_fields))

    @classmethod
    def key_context(cls, data: dict) -> str:
        return f" for shape = {data['shape']!r}" if data.get("shape") in cls.KEYS else ""

    @model_validator(mode="after")
    def _required(self):
        for name in self.REQUIRED[self.shape]:
            if getattr(self, name) is None:
                raise field_error(name, f"is required but missing for shape = {self.shape!r}")
        if self.shape == "hairpin" and self.tip_y is None:
            object.__setattr__(self, "tip_y", 0.0)
        return self

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.KEYS[self.shape]}
        if out.get("profile") == "smooth":  # the default is left out: scenes from before keep their hash
            del out["profile"]
        return out

    @property
    def parameter_length(self) -> float:
        """L2 in nm: ``L2`` for a flat sheet, 2 flat + turn for a hairpin."""
        return self.L2 if self.shape == "flat" else 2 * self.flat + self.turn

    def surface(self, x_max: float) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """``fn(s1, s2) -> (..., 3)`` positions in nm, for :meth:`Membrane.fit`."""
        if self.shape == "flat":
            def flat(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
                return torch.stack([s1, s2, torch.zeros_like(s1)], -1)
            return flat
        from ..surfaces import Hairpin

        hairpin = Hairpin(L1=float(x_max), flat=self.flat, turn=self.turn, profile=self.profile)
        ends = hairpin.fn(torch.zeros(2, dtype=torch.float64),
                          torch.tensor([self.flat + self.turn / 2, hairpin.L2], dtype=torch.float64))
        # the foremost point is the middle of the turn; z runs from 0 down to -depth
        shift = torch.tensor([0.0, self.tip_y - float(ends[0, 1]), -0.5 * float(ends[1, 2])], dtype=torch.float64)

        def shifted(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
            return hairpin.fn(s1, s2) + shift
        return shifted


class MembraneConfig(Config):
    """[membrane]: n1 (periodic, >= 3) and n2 (>= 2) grid points, the period x_max (nm), the
    quadrature (q >= 1 sub-triangles per edge, rule, order of "gauss") and the initial shape."""

    n1: Annotated[Integer, Field(ge=MIN_N1)] = Field(description="grid points in s1, along x; periodic: "
                                                                  "n1 - 1 grid spacings make one period x_max")
    n2: Annotated[Integer, Field(ge=MIN_N2)] = Field(description="grid points in s2, from one free edge "
                                                                  "(s2 = 0) to the other (s2 = L2)")
    x_max: Positive = Field(description="the period in x, nm: the membrane repeats with it and obstacle "
                                        "positions wrap in x with it")
    initial: InitialShape = Field(description="the initial shape: a table [membrane.initial]")
    q: Count = Field(4, description="quadrature: every triangle of the grid is cut into q^2 sub-triangles")
    rule: choice(*RULES) = Field("paper", description='quadrature rule on each sub-triangle: "paper" (its '
                                                      'centroid), "radon7" (7 points, exact to degree 5) or '
                                                      '"gauss" (order x order points)')
    order: Count = Field(4, description='points per direction of the "gauss" rule (exact to degree '
                                        '2 order - 1); unused by the other rules')

    def to_dict(self) -> dict:
        out = super().to_dict()
        out["initial"] = self.initial.to_dict()
        return out

    @property
    def L2(self) -> float:
        """Parameter length in s2 (nm), from the initial shape."""
        return self.initial.parameter_length


class Motion(Config):
    """How an obstacle moves: ``kind = "fixed"`` or ``"piecewise_velocity"``.

    For ``"piecewise_velocity"`` velocity k (nm/s) applies from ``times[k]`` (s) until
    ``times[k + 1]`` (the last one for ever); before ``times[0]`` (>= 0) the obstacle
    rests.  Positions are the exact integral of that piecewise-constant velocity.
    """

    kind: choice(*MOTIONS) = Field("fixed", description='"fixed" (the obstacle stays where it is) or '
                                                        '"piecewise_velocity"')
    times: tuple[Number, ...] = Field((), description="s: velocity k applies from times[k] until times[k + 1], "
                                                      "the last for ever; strictly ascending, times[0] >= 0, "
                                                      "and the obstacle rests before times[0]")
    velocities: tuple[Vector3, ...] = Field((), description="nm/s: one velocity [vx, vy, vz] per time")

    KEYS: ClassVar[dict] = {"fixed": ("kind",), "piecewise_velocity": ("kind", "times", "velocities")}

    @classmethod
    def allowed_keys(cls, data: dict) -> tuple[str, ...]:
        return cls.KEYS.get(data.get("kind", "fixed"), tuple(cls.model_fields))

    @classmethod
    def key_context(cls, data: dict) -> str:
        return f" for kind = {data.get('kind', 'fixed')!r}"

    @model_validator(mode="after")
    def _pieces(self):
        if self.kind == "fixed":
            return self
        for name in ("times", "velocities"):
            if name not in self.model_fields_set:
                raise field_error(name, "is required but missing for kind = 'piecewise_velocity'")
        times = self.times
        if not times:
            raise field_error("times", "must list at least one time")
        if times[0] < 0:
            raise field_error("times[0]", f"must be >= 0 (the simulation starts at t = 0), got {times[0]:g}")
        for i in range(1, len(times)):
            if times[i] <= times[i - 1]:
                raise field_error(f"times[{i}]", f"times must be strictly ascending, got {times[i]:g} after "
                                                 f"{times[i - 1]:g}")
        if len(self.velocities) != len(times):
            raise field_error("velocities", f"must have one 3-vector per time: {len(times)} times but "
                                            f"{len(self.velocities)} velocities")
        return self

    def to_dict(self) -> dict:
        return {"kind": "fixed"} if self.kind == "fixed" else super().to_dict()

    def velocity_at(self, t: float) -> tuple[float, float, float]:
        """Velocity (nm/s) at time t (s): that of the last times[k] <= t, zero before times[0]."""
        current = (0.0, 0.0, 0.0)
        for t0, v in zip(self.times, self.velocities):
            if t < t0:
                break
            current = v
        return current

    def displacement(self, t: float) -> tuple[float, float, float]:
        """Displacement (nm) from t = 0 to t (s), integrated exactly over the pieces."""
        out = [0.0, 0.0, 0.0]
        for k, (t0, v) in enumerate(zip(self.times, self.velocities)):
            if t <= t0:
                break
            t1 = self.times[k + 1] if k + 1 < len(self.times) else math.inf
            span = min(t, t1) - t0
            for i in range(3):
                out[i] += v[i] * span
        return tuple(out)

    def position_at(self, t: float, start: Sequence[float]) -> tuple[float, float, float]:
        """Position (nm) at time t (s) of an obstacle that is at ``start`` at t = 0."""
        return tuple(float(s) + d for s, d in zip(start, self.displacement(t)))

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """The times (s) at which the velocity changes (empty for a fixed obstacle)."""
        return self.times


class ObstacleConfig(Config):
    """One [[obstacles]] entry: a point (nm) at t = 0 (x wraps with the period), tethered or not,
    its motion, and optionally its own tether rupture force ``f_max`` (pN, overrides effects.tether.f_max)."""

    position: Vector3 = Field(description="[x, y, z] at t = 0, nm; x wraps with the period x_max")
    tethered: Flag = Field(True, description="held by a breakable tether (when [effects.tether] is on)")
    motion: Motion = Field(Motion(), description="how it moves: an inline table motion = { kind = ... }")
    f_max: Optional[Positive] = Field(None, description="its own tether rupture force, pN; unset: "
                                                        "effects.tether.f_max")

    def to_dict(self) -> dict:
        out = {"position": list(self.position), "tethered": self.tethered, "motion": self.motion.to_dict()}
        if self.f_max is not None:
            out["f_max"] = self.f_max
        return out

    def position_at(self, t: float) -> tuple[float, float, float]:
        """Position (nm) at time t (s)."""
        return self.motion.position_at(t, self.position)


class TimeConfig(Config):
    """[time]: steps of dt (s, <= t_end) up to t_end (s); refine_events allows finer steps at events."""

    t_end: Positive = Field(description="end time, s; the run steps from t = 0 to t_end")
    dt: Positive = Field(0.1, description="time step, s (<= t_end)")
    refine_events: Flag = Field(True, description="cut a step into sub-steps near an event (a tether close to "
                                                  "rupture, or pulled fast)")

    @model_validator(mode="after")
    def _fits(self):
        if self.dt > self.t_end:
            raise field_error("dt", f"must be <= t_end = {self.t_end:g} s, got {self.dt:g}")
        return self


class SolverConfig(Config):
    """[solver]: the quasistatic minimization and the fixed point of the frozen shape.

    Attributes:
        max_iter: L-BFGS iterations per outer iteration.
        grad_tol: |dE/dX|_inf at convergence, relative to the scene's force scale (pN).
        history: quasi-Newton memory.
        max_outer: fixed-point (outer) iterations.
        fixed_point_tol: largest move (nm) of a contact point at convergence.
        fixed_point_test: "moves" (|g| and the contact moves) or "gradient" (|g| after a freeze alone).
        fixed_point_rel: the same as a fraction of the smaller grid spacing min(h1, h2), which
            then replaces ``fixed_point_tol``: a tolerance that scales with the scene.
        stop_on_cycle: stop an unconverged solve as soon as its contacts cycle.
        coordinates: the unknowns, "control_points" (free xyz, the paper's) or "normal"
            (normal displacements of the control points, simulation.coordinates).
        reparametrize: move the parametrization towards the initial one (shape kept)
            before every time step, or every ``reparametrize_every``-th (simulation.remesh), with
            target "metric" (each element's shape) or "area" (even area), iterations and fidelity.
    """

    method: choice("lbfgs", "newton") = Field("lbfgs", description=(
        '"newton": one Newton step with the exact sparse Hessian per outer iteration; "lbfgs": inner '
        "preconditioned L-BFGS minimizations to the tolerance (simulation.solver)"))
    newton_shift: Optional[Positive] = Field(None, description=(
        "the Newton step's least Levenberg shift, relative to the Hessian's mean diagonal; unset: 1e-3 "
        "(simulation.solver.NEWTON_SHIFT).  Lower it where stiff penalties inflate the mean diagonal, so that "
        "soft modes are not over-damped (the lamellipodium: 1e-6)"))
    max_iter: Count = Field(200, description="L-BFGS iterations per outer iteration")
    grad_tol: Positive = Field(1e-6, description="dimensionless: converged when the largest gradient component "
                                                 "|dE/dX| is below grad_tol times the scene's force scale (the "
                                                 "largest force an effect exerts, pN)")
    history: Count = Field(10, description="L-BFGS memory: the number of past steps kept")
    max_outer: Count = Field(10, description="fixed-point (outer) iterations: each freezes the shape M* and "
                                             "re-projects the contact points, then minimizes")
    fixed_point_tol: Positive = Field(1e-3, description="converged when no contact point moved more than "
                                                        "this, nm")
    fixed_point_test: choice("moves", "gradient") = Field("moves", description=(
        '"moves": converged when |g| is below the tolerance and no contact that carries a force moved more than '
        'fixed_point_tol since the last freeze; "gradient": when |g| is below it right after a freeze, whatever '
        "the contacts did: at fresh contacts and a fresh frozen shape |g| is the fixed point's own residual "
        "(simulation.solver, docs/model.md)"))
    fixed_point_rel: Optional[Positive] = Field(None, description=(
        "the contact-move tolerance as a fraction of the smaller grid spacing min(h1, h2) instead of "
        "fixed_point_tol, so that it scales with the scene (unset: fixed_point_tol, in nm)"))
    stop_on_cycle: Flag = Field(True, description=(
        "end the solve, unconverged, when |g| is above its tolerance and the contacts that carry a force come "
        "back within a tenth of their last move to where they were 2 to 4 freezes before, twice in a row: the "
        "fixed point is cycling, and the remaining outer iterations would repeat the cycle "
        "(simulation.solver.contact_cycle)"))
    coordinates: choice("control_points", "normal") = Field("control_points", description=(
        'the unknowns: "control_points" (free xyz of the control points, the paper\'s) or "normal" '
        "(normal displacements of the control points)"))
    translate: Optional[Direction] = Field(None, description=(
        "with method = \"newton\" and coordinates = \"normal\": a rigid translation of the whole membrane along "
        "this direction is one more unknown (simulation.coordinates.TranslatingNormalCoordinates), so that the "
        "rear boundary can follow a protruding front; unset: none"))
    rotate: Optional[Direction] = Field(None, description=(
        "with translate: a rigid rotation of the whole membrane about this axis through rotate_about is one more "
        "unknown (the arc length in nm at the control points' RMS arm), so that the rear plane can turn with the "
        "filaments (eq. 9); unset: none"))
    rotate_about: choice(*ROTATION_CENTRES) = Field("centroid", description=(
        'with rotate: the axis passes through the centroid of the control points ("centroid") or through that '
        'of the row nearest s2 = L2/2 ("front": the leading edge of a hairpin)'))
    predict_translation: Flag = Field(True, description=(
        "with translate: before each solve, move the membrane rigidly along that direction by the last step's "
        "velocity times dt (simulation.predictor), so that the solve starts near its advance; no effect "
        "without translate"))
    reparametrize: Flag = Field(False, description="before every time step, move the parametrization towards "
                                                   "the initial one, keeping the shape")
    reparametrize_target: choice(*REPARAMETRIZE_TARGETS) = Field("metric", description=(
        'what the re-parametrization keeps regular: "metric" (each element\'s shape) or "area" (even area)'))
    reparametrize_iter: Count = Field(10, description="L-BFGS iterations of each re-parametrization")
    reparametrize_every: Count = Field(1, description=(
        "re-parametrize before every so many time steps (1: before every step); each one catches up with the "
        "drift since the last"))
    reparametrize_fidelity: Positive = Field(1e4, description="weight of keeping the shape against the "
                                                              "regularity, dimensionless")

    @model_validator(mode="after")
    def _translation(self):
        if self.translate is not None:
            if self.method != "newton" or self.coordinates != "normal":
                raise field_error("translate", 'needs method = "newton" and coordinates = "normal", got '
                                               f'method = "{self.method}", coordinates = "{self.coordinates}"')
        if self.rotate is not None:
            if self.translate is None:
                raise field_error("rotate", "needs translate (the rigid modes come together)")
        elif self.rotate_about != "centroid":
            raise field_error("rotate_about", f'"{self.rotate_about}" needs rotate (the axis it places)')
        return self


class OutputConfig(Config):
    """[output]: checkpoint and mesh every so many steps, TensorBoard, figures."""

    checkpoint_every: Count = Field(5, description="a checkpoint every so many steps, in checkpoints/ (and "
                                                   "on SIGINT or SIGTERM)")
    mesh_every: Count = Field(5, description="a mesh meshes/step_XXXXXX.ply every so many steps (and at every "
                                             "step with events)")
    tensorboard: Flag = Field(True, description="write TensorBoard event files in tensorboard/")
    figures: Flag = Field(True, description="draw figures/*.png (energies, solver, forces, snapshots) at the end "
                                            "of torchmembrane run; torchmembrane render draws them later")

