"""Declarative scenes: what a simulation contains, as frozen pydantic models.

A :class:`Scene` names the membrane (size, resolution, quadrature, initial shape),
the effects present, the obstacles and their motions, the time stepping, the solver
settings and the outputs.  Only the effects a scene names are "on": nothing is built
for the others.

A scene is read from TOML (:func:`load_scene`, :meth:`Scene.from_toml`) or from a
dict (:meth:`Scene.from_dict`) and validated there, before anything is written; a
:class:`~torchmembrane.config.SceneError` names the dotted field path
(``effects.tether.f_max``, ``obstacles[2].position``) and, for a file, the file and
line.  :meth:`Scene.to_dict` gives back a JSON-compatible dict with every default
filled in, and ``Scene.from_dict(scene.to_dict()) == scene``.

The format in brief; docs/scenes.md, generated from these models by
scripts/scene_docs.py, lists every key with its type, default, meaning and unit.
Units nm, pN, s; energies pN nm.  Sections are optional unless marked required; keys
without a default are required within their section::

    name = "..."                   # required
    seed = 0                       # torch.Generator seed
    dtype = "float64"              # or "float32"
    plugins = []                   # Python modules or .py files (relative to the scene file)
                                   # imported first: they may register effects

    [membrane]                     # required: n1, n2, x_max (nm), q = 4, rule = "paper", order = 4
    [membrane.initial]             # required: shape = "flat" with L2 (nm), or shape = "hairpin"
                                   # with flat, turn (nm; L2 = 2 flat + turn) and tip_y = 0.0 (nm)

    [effects.<name>]               # one table per effect, validated by the effect's own model:
                                   # bending, area, tension, area_local, push, tether, pull,
                                   # volume, rear, edges, tangential, mesh (torchmembrane.effects)
                                   # and any registered one

    [[obstacles]]                  # one table per obstacle
    position = [200.0, 0.0, 0.0]   # nm at t = 0; x wraps with the period x_max
    tethered = true
    f_max = 8.0                    # optional, pN: its own tether rupture force
    motion = { kind = "fixed" }    # or kind = "piecewise_velocity", times = [0.0, 1.0] (s),
                                   #    velocities = [[0, 100, 0], [0, -100, 0]] (nm/s)

    [time]                         # absent: no time stepping; t_end (s, required), dt = 0.1,
                                   # refine_events = true
    [solver]                       # sections.SolverConfig
    [output]                       # checkpoint_every = 5, mesh_every = 5, tensorboard, figures
    [filaments]                    # filaments.scene.FilamentsConfig: the actin rates and the initial
                                   # filaments (count, placement, depth); they are the obstacles
"""
from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any, Optional

import torch
from pydantic import ConfigDict, Field, ValidationError, field_validator, model_validator

from ..config import Config, Integer, SceneError, choice, field_error, scene_error, unknown_key
from ..effects import EFFECTS
from .sections import (FilamentsConfig, InitialShape, MembraneConfig, Motion, ObstacleConfig, OutputConfig,
                       SolverConfig, TimeConfig)
from .toml_lines import key_lines, line_of

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

__all__ = ["Effects", "FilamentsConfig", "InitialShape", "MembraneConfig", "Motion", "ObstacleConfig",
           "OutputConfig", "Scene", "SceneError", "SolverConfig", "TimeConfig", "import_plugins", "load_scene"]

DTYPES = {"float64": torch.float64, "float32": torch.float32}


class Effects(Mapping):
    """[effects]: the validated config of each effect that is on, by name, in registry order.

    ``effects.tether`` is the tether's config or None when it is off; ``effects.active``
    names the effects that are on.  Immutable.
    """

    def __init__(self, configs: Mapping[str, Config] | None = None):
        configs = dict(configs or {})
        order = [name for name in EFFECTS if name in configs] + [n for n in configs if n not in EFFECTS]
        object.__setattr__(self, "_configs", {name: configs[name] for name in order})

    @classmethod
    def from_dict(cls, table: Any) -> "Effects":
        if not isinstance(table, Mapping):
            raise SceneError("", f"must be a table, got {type(table).__name__} {table!r}")
        configs = {}
        for name, section in table.items():
            if name not in EFFECTS:
                raise SceneError(str(name), unknown_key(name, EFFECTS).message())
            try:
                configs[name] = EFFECTS[name].Config.from_dict(section)
            except SceneError as err:
                raise err.within(name) from None
        return cls(configs)

    def __getitem__(self, name: str) -> Config:
        return self._configs[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._configs)

    def __len__(self) -> int:
        return len(self._configs)

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        if name in self._configs:
            return self._configs[name]
        if name in EFFECTS:
            return None
        raise AttributeError(f"no effect {name!r} is registered")

    def __setattr__(self, name, value):
        raise AttributeError("Effects is immutable")

    def __eq__(self, other) -> bool:
        return isinstance(other, Effects) and self._configs == other._configs

    def __hash__(self) -> int:
        return hash(tuple(self._configs.items()))

    def __repr__(self) -> str:
        return f"Effects({', '.join(f'{k}={v!r}' for k, v in self._configs.items())})"

    @property
    def active(self) -> tuple[str, ...]:
        """Names of the effects that are on."""
        return tuple(self._configs)

    def to_dict(self) -> dict:
        return {name: config.to_dict() for name, config in self._configs.items()}


class Scene(Config):
    """A whole simulation, as read from a scene file (see the module docstring).

    Attributes:
        name: a label for the run.
        membrane: grid, quadrature and initial shape.
        seed: seed of the run's torch.Generator (0 <= seed < 2**63).
        dtype: "float64" or "float32" (:attr:`torch_dtype` gives the torch.dtype).
        plugins: modules or files imported before the effects are read.
        effects: the effects that are on (:class:`Effects`).
        obstacles: the obstacles at t = 0, in file order.
        time: time stepping, or None for no time loop.
        solver, output: settings (defaults when the section is absent).
        filaments: filament processes (format only), or None.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, arbitrary_types_allowed=True)

    name: Annotated[str, Field(strict=True)] = Field(description="a label for the run, non-empty")
    membrane: MembraneConfig = Field(description="grid, quadrature and initial shape: a table [membrane]")
    seed: Annotated[Integer, Field(ge=0, lt=2**63)] = Field(0, description="seed of the run's torch.Generator, "
                                                                           "which makes every random draw")
    dtype: choice(*DTYPES) = Field("float64", description="floating-point precision of the run")
    plugins: tuple[Annotated[str, Field(strict=True)], ...] = Field((), description=(
        "Python modules (dotted names) or .py files (relative to the scene file) imported before the effects "
        "are read; they may register effects"))
    effects: Effects = Field(Effects(), description="the effects that are on, one table [effects.<name>] each; "
                                                    "an effect the scene does not name is off")
    obstacles: tuple[ObstacleConfig, ...] = Field((), description="the obstacles, one table [[obstacles]] each, "
                                                                  "in file order")
    time: Optional[TimeConfig] = Field(None, description="time stepping: a table [time]; unset: no time loop "
                                                         "(torchmembrane run refuses the scene)")
    solver: SolverConfig = Field(SolverConfig(), description="solver settings: a table [solver]")
    output: OutputConfig = Field(OutputConfig(), description="what a run writes: a table [output]")
    filaments: Optional[FilamentsConfig] = Field(None, description="actin filaments (paper section 5.2): their "
                                                                   "rates, forces and initial set, a table "
                                                                   "[filaments]; they are the obstacles")

    @field_validator("name")
    @classmethod
    def _named(cls, value: str) -> str:
        if not value.strip():
            raise ValueError(f"must be a non-empty string, got {value!r}")
        return value

    @model_validator(mode="after")
    def _effects_fit_the_scene(self):
        for name in self.effects.active:  # e.g. a leading-edge band that must fit in [0, L2]
            EFFECTS[name].check_scene(self.effects[name], self)
        if self.filaments is not None:
            if self.obstacles:
                raise field_error("filaments", "makes the obstacles (the barbed ends); remove the [[obstacles]] "
                                               f"tables ({len(self.obstacles)} given) or the [filaments] table")
            if self.filaments.placement == "band" and "leading_edge" not in self.effects.active:
                raise field_error("filaments.placement", '"band" needs [effects.leading_edge], which defines the band')
            if "tether" in self.effects.active and self.effects.tether.f_max != self.filaments.f_max:
                raise field_error("filaments.f_max", f"must equal effects.tether.f_max = "
                                                     f"{self.effects.tether.f_max:g} pN (one rupture force), got "
                                                     f"{self.filaments.f_max:g}")
        return self

    # -------------------------------------------------------------- reading
    @classmethod
    def from_dict(cls, data: Any, *, base: Path | None = None) -> "Scene":
        """A validated Scene from a dict in the format (raises SceneError).

        ``base``: the folder relative ``plugins`` paths are taken from (the scene file's).
        """
        if not isinstance(data, Mapping):
            raise SceneError("", f"must be a table, got {type(data).__name__}")
        data = dict(data)
        import_plugins(data.get("plugins", ()), base)
        if "effects" in data:
            try:
                data["effects"] = Effects.from_dict(data["effects"])
            except SceneError as err:
                raise err.within("effects") from None
        try:
            return cls.model_validate(data)
        except ValidationError as err:
            raise scene_error(err) from None

    @classmethod
    def from_toml_text(cls, text: str, file: str = "<string>", base: Path | None = None) -> "Scene":
        """A validated Scene from TOML text; errors name ``file`` and the line of the field."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            match = re.search(r"line (\d+)", str(err))
            raise SceneError("", f"invalid TOML: {err}", file=file,
                             line=int(match.group(1)) if match else None) from None
        try:
            return cls.from_dict(data, base=base)
        except SceneError as err:
            raise err.located(file, line_of(err.path, key_lines(text))) from None

    @classmethod
    def from_toml(cls, path: str | Path) -> "Scene":
        """A validated Scene from a TOML file (UTF-8)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as err:
            raise SceneError("", f"is not a UTF-8 text file ({err.reason} at byte {err.start})", file=str(path)) from None
        except OSError as err:
            raise SceneError("", f"cannot read the scene file: {err.strerror or err}", file=str(path)) from None
        return cls.from_toml_text(text, file=str(path), base=path.resolve().parent)

    def to_dict(self) -> dict:
        """A JSON-compatible dict with every default filled in; absent sections stay absent."""
        out = {"name": self.name, "seed": self.seed, "dtype": self.dtype}
        if self.plugins:
            out["plugins"] = list(self.plugins)
        out.update(membrane=self.membrane.to_dict(), effects=self.effects.to_dict(),
                   obstacles=[o.to_dict() for o in self.obstacles])
        if self.time is not None:
            out["time"] = self.time.to_dict()
        out["solver"] = self.solver.to_dict()
        out["output"] = self.output.to_dict()
        if self.filaments is not None:
            out["filaments"] = self.filaments.to_dict()
        return out

    # -------------------------------------------------------------- queries
    @property
    def torch_dtype(self) -> torch.dtype:
        return DTYPES[self.dtype]

    def check_supported(self) -> None:
        """Raise NotImplementedError for parts of the format that nothing builds yet."""
        for name in self.effects.active:
            if not EFFECTS[name].implemented:
                raise NotImplementedError(
                    f"effects.{name} is not implemented yet (the lamellipodium of paper section 5 is a later "
                    "issue); remove the section to run this scene")

    def obstacle_positions(self, t: float) -> list[tuple[float, float, float]]:
        """Positions (nm) of the scene's obstacles at time t (s), in file order."""
        return [o.position_at(t) for o in self.obstacles]

    def motion_breakpoints(self) -> tuple[float, ...]:
        """Sorted distinct times (s) at which some obstacle's velocity changes."""
        return tuple(sorted({t for o in self.obstacles for t in o.motion.breakpoints}))


def import_plugins(plugins: Any, base: Path | None = None) -> None:
    """Import each plugin: a dotted module name, or a ``.py`` file (relative to ``base``).

    A plugin registers effects (and their processes) when imported; a file is imported
    once per process under the name ``torchmembrane_plugin_<stem>``.
    """
    if isinstance(plugins, (str, bytes)) or not isinstance(plugins, (list, tuple)):
        raise SceneError("plugins", f"must be a list of module names or .py files, got {type(plugins).__name__}")
    for i, plugin in enumerate(plugins):
        if not isinstance(plugin, str):
            raise SceneError(f"plugins[{i}]", f"must be a string, got {type(plugin).__name__} {plugin!r}")
        try:
            if plugin.endswith(".py"):
                path = Path(plugin) if base is None or Path(plugin).is_absolute() else base / plugin
                name = f"torchmembrane_plugin_{path.stem}"
                if name not in sys.modules:
                    spec = importlib.util.spec_from_file_location(name, path)
                    if spec is None or not path.is_file():
                        raise FileNotFoundError(f"no such file: {path}")
                    module = importlib.util.module_from_spec(spec)
                    sys.modules[name] = module
                    spec.loader.exec_module(module)
            else:
                importlib.import_module(plugin)
        except SceneError:
            raise
        except Exception as err:  # noqa: BLE001 - any failure to import is the scene's error
            sys.modules.pop(f"torchmembrane_plugin_{Path(plugin).stem}", None)
            raise SceneError(f"plugins[{i}]", f"could not import {plugin!r}: {type(err).__name__}: {err}") from None


def in_file(err: SceneError, path: str | Path) -> SceneError:
    """A SceneError raised after loading (at build) located in the scene file and its line."""
    if err.file is not None:
        return err
    try:
        lines = key_lines(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        return err.located(str(path), None)
    return err.located(str(path), line_of(err.path, lines))


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; see :meth:`Scene.from_toml`."""
    return Scene.from_toml(path)

