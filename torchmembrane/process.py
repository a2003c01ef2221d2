"""Processes: what changes the state between the quasistatic solves (HOOMD's updaters).

A time step of the loop (simulation.loop) is

    1. the step length: dt, cut into max_p p.substeps(ctx) sub-steps where events are near;
    2. the "before" processes, in ascending ``order``: re-parametrize, move the obstacles, ...;
    3. the quasistatic solve;
    4. the "after" processes (tether rupture, ...); if any of them reports an event the
       solver's memory is reset and the solve repeats, until none does.

A process changes the live state in place (the obstacles, the control points, its own
buffers) and returns its events.  Everything it changes is captured by the simulation
state (simulation.state), so a checkpoint is a value: the control points, the obstacles
in any number, every process's ``state_dict()``, the generator state, the time and the
step.  Every random draw must come from ``ctx.generator``, the run's seeded generator,
so that a seed repeats a run exactly and a resumed run repeats an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from torch import nn

PHASES = ("before", "after")


@dataclasses.dataclass(frozen=True)
class Event:
    """Something a process did in a step, e.g. ``Event("rupture", {"obstacle": 3})`` (plain values)."""

    kind: str
    data: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"kind": self.kind, **self.data}


@dataclasses.dataclass
class StepContext:
    """What a process sees in one step.

    Attributes:
        problem: the QuasistaticProblem (membrane, obstacles, energy terms, frozen state).
        t: time (s) at the start of the step; dt: its length (s), after refinement.
        generator: the run's torch.Generator (the only source of randomness).
        motion: ``motion(t, obstacles) -> (M, 3)`` prescribed obstacle positions (nm), or None.
        target_time: the time (s) the step moves the obstacles to (t + dt, at most t_end).
    """

    problem: Any
    t: float
    dt: float
    generator: torch.Generator
    motion: Any = None
    target_time: float | None = None

    @property
    def obstacles(self):
        return self.problem.obstacles

    @property
    def targets(self) -> torch.Tensor | None:
        """(M, 3) prescribed positions of the current obstacles at ``target_time``, or None without motion."""
        if self.motion is None or self.obstacles is None:
            return None
        return self.motion(self.target_time, self.obstacles)

    def geometry(self, second_order: bool = False):
        """The membrane's Geometry at its quadrature points now (no gradients)."""
        with torch.no_grad():
            return self.problem.membrane(second_order=second_order)


class Process(nn.Module):
    """Base of a per-step process (see the module docstring).

    Subclasses set ``name`` and ``phase`` and implement :meth:`step`; buffers they register
    are checkpointed with the simulation state.
    """

    name: ClassVar[str]
    phase: ClassVar[str] = "before"
    order: ClassVar[int] = 50

    def substeps(self, ctx: StepContext) -> int:
        """How many sub-steps the coming step of ``ctx.dt`` needs for this process (1: none)."""
        return 1

    def step(self, ctx: StepContext) -> list[Event]:
        """Change the state for the step from ctx.t to ctx.t + ctx.dt; return what happened."""
        raise NotImplementedError

    def state(self) -> dict[str, torch.Tensor]:
        """What a checkpoint keeps of this process: its own buffers (not those of the terms it holds)."""
        return {name: buf.detach().cpu().clone() for name, buf in self.named_buffers(recurse=False)}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state` (buffers may change size)."""
        for name, value in state.items():
            old = getattr(self, name)
            setattr(self, name, value.to(device=old.device, dtype=old.dtype if old.is_floating_point() else None))

    def extra_repr(self) -> str:
        return f"name={self.name!r}, phase={self.phase!r}"
