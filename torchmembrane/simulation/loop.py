"""The quasistatic time loop: processes between the solves, one StepRecord per step.

A :class:`Simulation` steps a built Run (simulation.build).  Its first step is the
initial relaxation, a solve at t = 0 (step 0).  Every later step (torchmembrane.process):

1. the step length: dt, cut into max_p p.substeps(ctx) sub-steps with ``refine_events``
   (the tether's rupture process refines near a rupture);
2. the "before" processes in ascending order: re-parametrization, the tether predictor,
   the prescribed motion of the obstacles, and any other;
3. the quasistatic solve (simulation.solver);
4. the "after" processes (tether rupture); while any reports an event, the optimizer
   forgets its memory and the membrane is solved again, so it flows on to the next
   local minimum.

The loop names no concrete term or effect.  :meth:`Simulation.state` captures the
state as a value (simulation.state), :meth:`Simulation.restore` puts it back, and a
restored simulation repeats an uninterrupted one bitwise.
"""
from __future__ import annotations

import dataclasses
import time as _time
from fractions import Fraction
from collections.abc import Iterator

import torch

from .. import _checks
from ..process import Event, StepContext
from .sections import SolverConfig
from .solver import SolveSummary, make_coordinates, make_optimizer, solve
from .state import SimulationState, capture, restore


@dataclasses.dataclass
class StepRecord:
    """What happened in one time step (plain Python values, for JSON and TensorBoard).

    ``fields`` holds what the effects add (the tether's ``tethered`` and ``ruptures``, ...);
    they read as attributes too (``record.tethered``) and sit at the top level of :meth:`to_dict`.
    """

    step: int
    time: float
    energy: float
    parts: dict
    converged: bool
    reason: str
    outer_iterations: int
    iterations: int
    evaluations: int
    line_search_steps: int
    grad_norm: float
    area: float
    min_area_ratio: float
    max_area_ratio: float
    obstacle_positions: list
    obstacle_forces: list
    events: list
    wall_time: float
    fields: dict = dataclasses.field(default_factory=dict)

    def __getattr__(self, name: str):
        fields = self.__dict__.get("fields", {})
        if name in fields:
            return fields[name]
        raise AttributeError(f"StepRecord has no field {name!r}")

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "fields"}
        out.update(self.fields)
        return out


def _reset(optimizer) -> None:
    """Forget the optimizer's curvature memory (PreconditionedLBFGS.reset, or a torch optimizer's state)."""
    reset = getattr(optimizer, "reset", None)
    if reset is not None:
        reset()
    else:
        optimizer.state.clear()


class Simulation:
    """Steps a Run (see the module docstring).

    Args:
        run: the built Run.
        t_end, dt, refine_events: default the scene's [time] section.
        settings: the solver config; default the scene's.
        optimizer: None (PreconditionedLBFGS), an optimizer over ``coordinates.parameter``, or a
            factory ``params -> optimizer`` such as ``lambda p: torch.optim.LBFGS(p, max_iter=40)``.
    """

    def __init__(self, run, *, t_end: float | None = None, dt: float | None = None,
                 refine_events: bool | None = None, settings: SolverConfig | None = None, optimizer=None):
        time = run.scene.time
        if time is None and (t_end is None or dt is None):
            raise ValueError(f"scene {run.scene.name!r} has no [time] section: pass t_end and dt")
        self.t_end = _checks.positive("t_end", time.t_end if t_end is None else t_end)
        self.dt = _checks.positive("dt", time.dt if dt is None else dt)
        self.refine_events = (time.refine_events if time is not None else True) if refine_events is None \
            else refine_events
        self.run, self.problem = run, run.problem
        self.settings = run.settings if settings is None else settings
        self.coordinates = make_coordinates(self.problem, self.settings)
        if optimizer is None:
            optimizer = make_optimizer(self.coordinates, self.settings)
        elif not isinstance(optimizer, torch.optim.Optimizer):
            optimizer = optimizer([self.coordinates.parameter])
        self.optimizer = optimizer
        self.before = sorted((p for p in run.processes if p.phase == "before"), key=lambda p: p.order)
        self.after = sorted((p for p in run.processes if p.phase == "after"), key=lambda p: p.order)
        # times are exact fractions of the decimal dt and t_end (0.1 s = 1/10 s), sums of whole steps and
        # their sub-steps, so that t = 1 s after ten steps is 1.0 and not 0.9999999999999999
        self._dt, self._t_end = Fraction(str(self.dt)), Fraction(str(self.t_end))
        self.step_index, self._time, self.relaxed = 0, Fraction(0), False

    @property
    def time(self) -> float:
        """The current time in s (exact as a fraction of dt; the nearest float)."""
        return float(self._time)

    @property
    def done(self) -> bool:
        return self.relaxed and self._time >= self._t_end

    def state(self) -> SimulationState:
        state = capture(self.run, self.step_index, self.time, self.relaxed)
        state.exact_time = (self._time.numerator, self._time.denominator)
        return state

    def restore(self, state: SimulationState) -> None:
        restore(self.run, state)
        exact = state.exact_time
        self._time = Fraction(*exact) if exact is not None else Fraction(str(state.time))  # older checkpoints
        self.step_index, self.relaxed = state.step, state.relaxed

    def _context(self, dt: float, target_time: float) -> StepContext:
        return StepContext(self.problem, self.time, dt, self.run.generator, self.run.motion, target_time)

    def solve(self) -> tuple[SolveSummary, list[Event]]:
        """Solve, then run the "after" processes and solve again until none reports an event."""
        summary = solve(self.problem, self.optimizer, self.settings, self.coordinates)
        events: list[Event] = []
        while self.after:
            ctx = self._context(0.0, self.time)
            new = [event for process in self.after for event in process.step(ctx)]
            if not new:
                break
            events += new
            _reset(self.optimizer)
            summary.add(solve(self.problem, self.optimizer, self.settings, self.coordinates))
        return summary, events

    def substeps(self) -> int:
        """Into how many sub-steps the next step is cut (with ``refine_events``; the most any process asks)."""
        if not self.refine_events:
            return 1
        ctx = self._context(self.dt, float(min(self._time + self._dt, self._t_end)))
        return max([1] + [p.substeps(ctx) for p in self.run.processes])

    def step_length(self) -> float:
        """The next step (s): dt, cut where a process asks for sub-steps (with ``refine_events``)."""
        return self.dt / self.substeps()

    def step(self) -> StepRecord:
        """The initial relaxation (first call), else one time step; its record."""
        start = _time.perf_counter()
        events: list[Event] = []
        if self.relaxed:
            if self.done:
                raise RuntimeError(f"the simulation has reached t_end = {self.t_end:g} s")
            t_new = min(self._time + self._dt / self.substeps(), self._t_end)
            ctx = self._context(float(t_new - self._time), float(t_new))
            for process in self.before:
                events += process.step(ctx)
        else:
            t_new = self._time
        summary, solved = self.solve()
        events += solved
        if self.relaxed:
            self._time, self.step_index = t_new, self.step_index + 1
        self.relaxed = True
        return self.record(summary, events, _time.perf_counter() - start)

    @torch.no_grad()
    def record(self, summary: SolveSummary, events: list[Event], wall: float) -> StepRecord:
        problem = self.problem
        total, parts = problem()
        geo = problem.membrane()
        ratio = geo.area_element / self.run.reference_area_element
        obstacles = problem.obstacles
        forces = problem.net_obstacle_forces().tolist() if "distances" in problem.requires else []
        fields = {}
        for effect in problem.effects:
            fields.update(effect.record(problem, events))
        return StepRecord(
            step=self.step_index, time=self.time, energy=float(total), parts={k: float(v) for k, v in parts.items()},
            converged=summary.converged, reason=summary.reason, outer_iterations=summary.outer_iterations,
            iterations=summary.iterations, evaluations=summary.evaluations,
            line_search_steps=summary.line_search_steps, grad_norm=summary.grad_norm, area=float(geo.area),
            min_area_ratio=float(ratio.min()), max_area_ratio=float(ratio.max()),
            obstacle_positions=obstacles.points.tolist() if obstacles is not None else [],
            obstacle_forces=forces, events=[e.to_dict() for e in events], wall_time=wall, fields=fields)

    def __iter__(self) -> Iterator[StepRecord]:
        while not self.done:
            yield self.step()


def simulate(run, *, relax: bool = True, **options) -> Iterator[StepRecord]:
    """The records of a run from its start: the relaxation (unless ``relax=False``), then every step.

    ``options`` go to :class:`Simulation` (t_end, dt, refine_events, settings, optimizer).
    """
    sim = Simulation(run, **options)
    sim.relaxed = not relax
    yield from sim


__all__ = ["Simulation", "SimulationState", "StepRecord", "simulate"]
