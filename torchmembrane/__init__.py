"""torchmembrane: cell membranes pushed and held by the cytoskeleton, in PyTorch.

The public API (everything else is private machinery):

    the membrane      Membrane, Geometry, LineSamples, ControlGrid, Basis, PointBasis, make_rule,
                      Obstacles, energies (the loss modules), surfaces (reference shapes)
    scenes            Scene, load_scene, SceneError
    running           build, Run, Simulation, simulate, run_scene, StepRecord, QuasistaticProblem
    state             SimulationState
    outputs           read_records, read_trajectory, membrane_at, render, save_meshes
    effects           Effect, register_effect, EFFECTS, BuildContext, HessianShare, Config
    processes         Process, Event, StepContext
    sweeps            run_sweep (torchmembrane.sweep: plan, index, figure), imported on first use
    runtime           keep_freed_memory (glibc's malloc keeps freed memory: a long run faults fewer pages)
    gradients         torchmembrane.implicit: Equilibrium (a solve autograd differentiates by the implicit
                      function theorem), trajectory, EquilibriumError

A new effect is an :class:`Effect` subclass with a pydantic :class:`Config`, registered with
:func:`register_effect`; a scene switches it on with ``[effects.<name>]`` and, when the effect
lives outside the package, names its module or file under ``plugins`` (README, "Adding an effect").
"""
from . import energies, surfaces
from .config import Config, SceneError
from .effects import EFFECTS, BuildContext, Effect, HessianShare, register_effect
from .geometry.basis import Basis, ControlGrid, PointBasis
from .geometry.quadrature import make_rule
from .geometry.surface import Geometry
from .io.figures import save_meshes
from .io.records import read_records
from .io.render import render
from .io.trajectory import membrane_at, read_trajectory
from .membrane import LineSamples, Membrane
from .obstacles import Obstacles
from .process import Event, Process, StepContext
from .runtime import keep_freed_memory
from .simulation.build import Run, build
from .simulation.loop import Simulation, StepRecord, simulate
from .simulation.problem import QuasistaticProblem
from .simulation.runner import run_scene
from .simulation.scene import Scene, load_scene
from .simulation.state import SimulationState

__all__ = [
    "Basis", "BuildContext", "Config", "ControlGrid", "EFFECTS", "Effect", "Event", "Geometry", "HessianShare",
    "LineSamples", "Membrane", "Obstacles", "PointBasis", "Process", "QuasistaticProblem", "Run", "Scene",
    "SceneError", "Simulation", "SimulationState", "StepContext", "StepRecord", "build", "energies",
    "keep_freed_memory", "load_scene",
    "make_rule", "membrane_at", "read_records", "read_trajectory", "register_effect", "render", "run_scene",
    "run_sweep", "save_meshes", "simulate", "surfaces",
]
__version__ = "0.1.0"


def __getattr__(name: str):
    """``run_sweep`` and the ``sweep`` package, imported on first use: ``import torchmembrane`` stays
    without Dask and pandas (tests/test_startup.py)."""
    if name in ("run_sweep", "sweep"):
        import importlib

        sweep = importlib.import_module(".sweep", __name__)
        return sweep if name == "sweep" else sweep.run_sweep
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
