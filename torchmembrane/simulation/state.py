"""The simulation state as a value: what a checkpoint holds and a resumed run starts from.

Everything else (the frozen shape, the contact points, the optimizer's memory, the
friction's reference, the terms' buffers of the initial shape) is rebuilt from these
at the start of each solve or at build, so restoring a state and running on repeats
an uninterrupted run bitwise.
"""
from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass
class SimulationState:
    """One moment of a run.

    Attributes:
        step: the step counter (0 is the initial relaxation); time: the time in s.
        relaxed: whether the initial relaxation is done.
        control_points: (n1 - 1, n2 + 2, 3) the membrane's control points (nm).
        obstacles: ``Obstacles.state()`` (points (M, 3), tethered (M,), ids (M,), f_max (M,)), any M;
            None without obstacles.
        processes: name -> ``Process.state()`` of every process.
        generator: the run's torch.Generator state (a uint8 tensor).
        exact_time: (numerator, denominator) of the time as an exact fraction (the loop counts
            time in fractions of dt); None in checkpoints written before it was kept.
    """

    step: int
    time: float
    relaxed: bool
    control_points: torch.Tensor
    obstacles: dict | None
    processes: dict
    generator: torch.Tensor
    exact_time: tuple[int, int] | None = None

    def to_dict(self) -> dict:
        """Plain containers of tensors and numbers (loadable with ``torch.load(weights_only=True)``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "SimulationState":
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        missing = [name for name in required if name not in data]
        if missing:
            raise ValueError(f"not a simulation state: missing {', '.join(missing)}")
        return cls(**{f.name: data[f.name] for f in dataclasses.fields(cls) if f.name in data})


def capture(run, step: int, time: float, relaxed: bool) -> SimulationState:
    """The state of a Run (simulation.build) at ``step`` and ``time`` (detached CPU copies)."""
    obstacles = run.problem.obstacles
    return SimulationState(
        step=step, time=time, relaxed=relaxed,
        control_points=run.membrane.control_points.detach().cpu().clone(),
        obstacles=obstacles.state() if obstacles is not None else None,
        processes={p.name: p.state() for p in run.processes},
        generator=run.generator.get_state().clone(),
    )


def restore(run, state: SimulationState) -> None:
    """Put ``state`` into the live objects of ``run`` (control points, obstacles, processes, generator)."""
    names = {p.name for p in run.processes}
    if set(state.processes) != names:
        raise ValueError(f"the state has processes {sorted(state.processes)} but the run has {sorted(names)}")
    with torch.no_grad():
        run.membrane.control_points.copy_(state.control_points.to(run.membrane.control_points))
    obstacles = run.problem.obstacles
    if (obstacles is None) != (state.obstacles is None):
        raise ValueError("the state and the run disagree on whether there are obstacles")
    if obstacles is not None:
        obstacles.load_state(state.obstacles)
    for process in run.processes:
        process.load_state(state.processes[process.name])
    run.generator.set_state(state.generator)
    problem = run.problem  # as after a fresh build: the frozen state is rebuilt at the next freeze
    problem.contact, problem.frozen_geometry, problem.frozen_boundary = None, None, None
