"""Declarative scenes: what a simulation contains, as typed, frozen dataclasses.

A :class:`Scene` names the membrane (size, resolution, quadrature, initial shape),
the effects present, the obstacles and their motions, the time stepping, the solver
settings and the outputs.  Only the effects a scene names are "on": a section that
is absent is ``None`` and nothing is built for it.

A scene is read from TOML (:func:`load_scene`, :meth:`Scene.from_toml`) or from a
dict (:meth:`Scene.from_dict`) and validated there, before anything is written:
unknown keys, wrong types (a bool is not a number), missing keys, non-positive
moduli, NaN or infinite values, vectors of the wrong length, too small grids,
unordered times and dt > t_end raise :class:`SceneError`, whose message names the
dotted field path (``effects.tether.f_max``, ``obstacles[2].position``) and, for a
file, the file and line.  :meth:`Scene.to_dict` gives back a JSON-compatible dict
with every default filled in, and ``Scene.from_dict(scene.to_dict()) == scene``.

The format, with units (nm, pN, s; energies pN nm).  Sections are optional unless
marked required; keys without a default are required within their section::

    name = "..."                   # required
    seed = 0                       # torch.Generator seed
    dtype = "float64"              # or "float32"

    [membrane]                     # required
    n1 = 17                        # grid points in s1 (periodic), >= 3
    n2 = 25                        # grid points in s2, >= 2
    x_max = 400.0                  # nm, the period in x (= L1)
    q = 4                          # sub-triangles per element edge, >= 1
    rule = "paper"                 # "paper" | "radon7" | "gauss"
    order = 4                      # points per direction of "gauss"

    [membrane.initial]             # required
    shape = "flat"                 # r = (s1, s2, 0): needs L2 (nm)
    L2 = 400.0
    # or: shape = "hairpin", flat = 150.0, turn = 300.0 (nm; L2 = 2 flat + turn),
    #     tip_y = 0.0 (nm: the foremost point lies at y = tip_y, the hairpin is centred at z = 0)

    [effects.bending]      mu_bend (pN nm)
    [effects.area]         mu_area (pN/nm^3); the target is the initial area
    [effects.tension]      sigma (pN/nm), sigma times the area (a lipid reservoir)
    [effects.area_local]   mu_area_local (pN/nm), alpha (0 < alpha < 1), beta (> 1)
    [effects.push]         mu_push (pN/nm)
    [effects.tether]       mu_tether (pN/nm), f_max (pN)
    [effects.pull]         mu_pull (pN/nm)
    [effects.volume]       mu_vol (pN/nm^2)
    [effects.rear]         mu_rear (pN/nm^2), direction = [0, 1, 0] (non-zero)
    [effects.edges]        mu_edge (pN/nm^2): the free edges held where they start
    [effects.tangential]   mu_tan (pN/nm^3), a solver regularization
    [effects.mesh]         mu_mesh (pN/nm), a solver regularization
    [effects.leading_edge] a table of positive numbers (format only, see check_supported)

    [[obstacles]]                  # one table per obstacle
    position = [200.0, 0.0, 0.0]   # nm
    tethered = true
    motion = { kind = "fixed" }    # or kind = "piecewise_velocity", times = [0.0, 1.0] (s),
                                   #    velocities = [[0, 100, 0], [0, -100, 0]] (nm/s)

    [time]                         # absent: no time stepping
    t_end = 3.0                    # s, required in the section
    dt = 0.1                       # s, <= t_end
    refine_events = true

    [solver]  max_iter = 200, grad_tol = 1e-6 (relative), energy_tol = 1e-10 (relative),
              history = 10, max_outer = 10, fixed_point_tol = 1e-3 (nm),
              coordinates = "control_points" (or "normal"), reparametrize = false,
              reparametrize_target = "metric" (or "area"), reparametrize_iter = 10,
              reparametrize_fidelity = 1e4
    [output]  checkpoint_every = 5, mesh_every = 5 (steps), tensorboard = true, figures = true

    [filaments.polymerization] / .branching / .capping / .untethering
              tables of positive numbers (format only, see check_supported)
"""
from __future__ import annotations

import contextlib
import dataclasses
import difflib
import math
import numbers
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Callable, ClassVar

import torch

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ..geometry.basis import MIN_N1, MIN_N2
from ..geometry.quadrature import RULES
from .remesh import TARGETS as REPARAMETRIZE_TARGETS

DTYPES = {"float64": torch.float64, "float32": torch.float32}
SHAPES = ("flat", "hairpin")
MOTIONS = ("fixed", "piecewise_velocity")
FILAMENT_PROCESSES = ("polymerization", "branching", "capping", "untethering")


# ---------------------------------------------------------------------- errors
class SceneError(ValueError):
    """Invalid scene input.

    Attributes:
        path: dotted field path (``"effects.tether.f_max"``, ``"obstacles[2].position"``),
            ``""`` for the file as a whole.
        reason: what is wrong, without the location.
        file: the file it was read from, or None.
        line: the 1-based line of the field in ``file`` (approximate), or None.
    """

    def __init__(self, path: str, reason: str, *, file: str | None = None, line: int | None = None):
        self.path, self.reason, self.file, self.line = path, reason, file, line
        super().__init__(self._message())

    def _message(self) -> str:
        where = ""
        if self.file is not None:
            where = f"{self.file}:{self.line}: " if self.line is not None else f"{self.file}: "
        return f"{where}{self.path}: {self.reason}" if self.path else f"{where}{self.reason}"

    def within(self, prefix: str) -> "SceneError":
        """The same error with ``prefix`` put in front of its path."""
        return SceneError(_join(prefix, self.path), self.reason, file=self.file, line=self.line)

    def located(self, file: str, line: int | None) -> "SceneError":
        return SceneError(self.path, self.reason, file=file, line=line)


def _join(prefix: str, key: str) -> str:
    if not prefix:
        return key
    if not key:
        return prefix
    return prefix + key if key.startswith("[") else f"{prefix}.{key}"


@contextlib.contextmanager
def _under(prefix: str):
    """Prefix the path of any SceneError raised inside."""
    try:
        yield
    except SceneError as err:
        raise err.within(prefix) from None


# ---------------------------------------------------------------------- value checks
def _show(value) -> str:
    return f"{type(value).__name__} {value!r}"


def _number(name: str, value, *, low: float | None = None, strict: bool = True) -> float:
    """A finite real number (not a bool), > low (>= low when not strict)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SceneError(name, f"must be a number, got {_show(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise SceneError(name, f"must be finite, got {value}")
    if low is not None and (value <= low if strict else value < low):
        raise SceneError(name, f"must be {'>' if strict else '>='} {low:g}, got {value:g}")
    return value


def _positive(name: str, value) -> float:
    return _number(name, value, low=0.0)


def _integer(name: str, value, *, low: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise SceneError(name, f"must be an integer, got {_show(value)}")
    value = int(value)
    if low is not None and value < low:
        raise SceneError(name, f"must be >= {low}, got {value}")
    return value


def _boolean(name: str, value) -> bool:
    if not isinstance(value, bool):
        raise SceneError(name, f"must be true or false, got {_show(value)}")
    return value


def _choice(name: str, value, choices: Sequence[str]) -> str:
    if not isinstance(value, str):
        raise SceneError(name, f"must be a string, one of {', '.join(map(repr, choices))}; got {_show(value)}")
    if value not in choices:
        raise SceneError(name, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def _vector(name: str, value, n: int = 3) -> tuple[float, ...]:
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
        raise SceneError(name, f"must be a list of {n} numbers, got {_show(value)}")
    if len(value) != n:
        raise SceneError(name, f"must have {n} entries, got {len(value)}")
    return tuple(_number(f"{name}[{i}]", v) for i, v in enumerate(value))


def _instance(name: str, value, cls: type):
    if not isinstance(value, cls):
        raise SceneError(name, f"must be a {cls.__name__}, got {type(value).__name__}")
    return value


def _set(obj, name: str, value) -> None:
    """Normalise a field of a frozen dataclass in __post_init__."""
    object.__setattr__(obj, name, value)


def _as_table(value) -> Mapping:
    if not isinstance(value, Mapping):
        raise SceneError("", f"must be a table, got {_show(value)}")
    return value


def _check_keys(table: Mapping, allowed: Sequence[str], required: Sequence[str] = (), what: str = "") -> None:
    """Unknown keys and missing required keys raise, naming the key."""
    for key in table:
        if key not in allowed:
            hint = difflib.get_close_matches(str(key), list(allowed), n=1)
            did = f"did you mean {hint[0]!r}? " if hint else ""
            raise SceneError(str(key), f"unknown key{what}; {did}expected one of {', '.join(sorted(allowed))}")
    for key in required:
        if key not in table:
            raise SceneError(key, f"is required but missing{what}")


def _plain(value):
    """Tuples to lists, configs to dicts: a JSON-compatible value."""
    if isinstance(value, _Section):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


# ---------------------------------------------------------------------- sections
class _Section:
    """A table of the format: a frozen dataclass with from_dict / to_dict.

    The generic versions map keys to fields one to one; a field without a default is
    a required key.  Values are checked by the class's ``__post_init__``.
    """

    @classmethod
    def from_dict(cls, table: Mapping):
        table = _as_table(table)
        fields = dataclasses.fields(cls)
        required = [f.name for f in fields if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        _check_keys(table, [f.name for f in fields], required)
        return cls(**table)

    def to_dict(self) -> dict:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclasses.dataclass(frozen=True)
class NumberTable(_Section):
    """A table of named positive numbers, for parts of the format not implemented yet.

    Attributes:
        entries: ((key, value), ...) in the order given.
    """

    entries: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        entries = []
        for pair in self.entries:
            key, value = pair
            if not isinstance(key, str):
                raise SceneError(str(key), f"keys must be strings, got {_show(key)}")
            entries.append((key, _positive(key, value)))
        _set(self, "entries", tuple(entries))

    @classmethod
    def from_dict(cls, table: Mapping) -> "NumberTable":
        return cls(tuple(_as_table(table).items()))

    def to_dict(self) -> dict:
        return dict(self.entries)

    def __getitem__(self, key: str) -> float:
        return dict(self.entries)[key]

    def keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.entries)


@dataclasses.dataclass(frozen=True)
class InitialShape(_Section):
    """The initial membrane shape.

    ``shape = "flat"``: the sheet r = (s1, s2, 0), s2 in [0, L2] (needs ``L2``, nm).
    ``shape = "hairpin"``: :class:`torchmembrane.surfaces.Hairpin` with ``flat`` and
    ``turn`` (nm; L2 = 2 flat + turn), shifted so that its foremost point (largest y)
    lies at y = ``tip_y`` and its z range is centred at z = 0.  Keys of the other
    shape are refused.
    """

    shape: str
    L2: float | None = None
    flat: float | None = None
    turn: float | None = None
    tip_y: float | None = None

    KEYS: ClassVar[dict] = {"flat": ("shape", "L2"), "hairpin": ("shape", "flat", "turn", "tip_y")}

    def __post_init__(self):
        shape = _choice("shape", self.shape, SHAPES)
        allowed = self.KEYS[shape]
        for name in ("L2", "flat", "turn", "tip_y"):
            if name not in allowed and getattr(self, name) is not None:
                raise SceneError(name, f"is not a key of shape = {shape!r}; expected one of {', '.join(allowed)}")
        if shape == "flat":
            if self.L2 is None:
                raise SceneError("L2", "is required but missing for shape = 'flat'")
            _set(self, "L2", _positive("L2", self.L2))
        else:
            for name in ("flat", "turn"):
                if getattr(self, name) is None:
                    raise SceneError(name, "is required but missing for shape = 'hairpin'")
            _set(self, "flat", _number("flat", self.flat, low=0.0, strict=False))
            _set(self, "turn", _positive("turn", self.turn))
            _set(self, "tip_y", 0.0 if self.tip_y is None else _number("tip_y", self.tip_y))

    @classmethod
    def from_dict(cls, table: Mapping) -> "InitialShape":
        table = _as_table(table)
        if "shape" not in table:
            raise SceneError("shape", "is required but missing; expected one of " + ", ".join(map(repr, SHAPES)))
        shape = _choice("shape", table["shape"], SHAPES)
        _check_keys(table, cls.KEYS[shape], what=f" for shape = {shape!r}")
        return cls(**table)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.KEYS[self.shape]}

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

        hairpin = Hairpin(L1=float(x_max), flat=self.flat, turn=self.turn)
        ends = hairpin.fn(torch.zeros(2, dtype=torch.float64),
                          torch.tensor([self.flat + self.turn / 2, hairpin.L2], dtype=torch.float64))
        # the foremost point is the middle of the turn; z runs from 0 down to -depth
        shift = torch.tensor([0.0, self.tip_y - float(ends[0, 1]), -0.5 * float(ends[1, 2])], dtype=torch.float64)

        def shifted(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
            return hairpin.fn(s1, s2) + shift
        return shifted


@dataclasses.dataclass(frozen=True)
class MembraneConfig(_Section):
    """[membrane]: grid, quadrature and initial shape (see :class:`torchmembrane.Membrane`).

    Attributes:
        n1, n2: grid points in s1 (periodic, >= 3) and s2 (>= 2).
        x_max: the period in x in nm (= L1).
        initial: the initial shape, which fixes L2.
        q, rule, order: the quadrature (q >= 1 sub-triangles per edge; rule one of
            "paper", "radon7", "gauss"; order >= 1 points per direction of "gauss").
    """

    n1: int
    n2: int
    x_max: float
    initial: InitialShape
    q: int = 4
    rule: str = "paper"
    order: int = 4

    def __post_init__(self):
        _set(self, "n1", _integer("n1", self.n1, low=MIN_N1))
        _set(self, "n2", _integer("n2", self.n2, low=MIN_N2))
        _set(self, "x_max", _positive("x_max", self.x_max))
        _instance("initial", self.initial, InitialShape)
        _set(self, "q", _integer("q", self.q, low=1))
        _set(self, "rule", _choice("rule", self.rule, RULES))
        _set(self, "order", _integer("order", self.order, low=1))

    @classmethod
    def from_dict(cls, table: Mapping) -> "MembraneConfig":
        table = dict(_as_table(table))
        fields = [f.name for f in dataclasses.fields(cls)]
        _check_keys(table, fields, ("n1", "n2", "x_max", "initial"))
        with _under("initial"):
            table["initial"] = InitialShape.from_dict(table["initial"])
        return cls(**table)

    @property
    def L2(self) -> float:
        """Parameter length in s2 (nm), from the initial shape."""
        return self.initial.parameter_length


@dataclasses.dataclass(frozen=True)
class BendingConfig(_Section):
    """[effects.bending]: E_bend = 2 mu_bend int H^2 (mu_bend in pN nm)."""

    mu_bend: float

    def __post_init__(self):
        _set(self, "mu_bend", _positive("mu_bend", self.mu_bend))


@dataclasses.dataclass(frozen=True)
class AreaConfig(_Section):
    """[effects.area]: mu_area (A - A0)^2 with A0 the initial area (mu_area in pN/nm^3)."""

    mu_area: float

    def __post_init__(self):
        _set(self, "mu_area", _positive("mu_area", self.mu_area))


@dataclasses.dataclass(frozen=True)
class AreaLocalConfig(_Section):
    """[effects.area_local]: keep sqrt(a) within [alpha, beta] sqrt(a0) (mu_area_local in pN/nm)."""

    mu_area_local: float
    alpha: float
    beta: float

    def __post_init__(self):
        _set(self, "mu_area_local", _positive("mu_area_local", self.mu_area_local))
        alpha = _positive("alpha", self.alpha)
        if alpha >= 1:
            raise SceneError("alpha", f"must be < 1, got {alpha:g}")
        beta = _number("beta", self.beta, low=1.0)
        _set(self, "alpha", alpha)
        _set(self, "beta", beta)


@dataclasses.dataclass(frozen=True)
class TensionConfig(_Section):
    """[effects.tension]: sigma int d sigma, a surface tension (sigma in pN/nm)."""

    sigma: float

    def __post_init__(self):
        _set(self, "sigma", _positive("sigma", self.sigma))


@dataclasses.dataclass(frozen=True)
class PushConfig(_Section):
    """[effects.push]: mu_push sum (d_-)^2 over all obstacles (mu_push in pN/nm)."""

    mu_push: float

    def __post_init__(self):
        _set(self, "mu_push", _positive("mu_push", self.mu_push))


@dataclasses.dataclass(frozen=True)
class TetherConfig(_Section):
    """[effects.tether]: capped springs to the tethered obstacles (mu_tether pN/nm, f_max pN)."""

    mu_tether: float
    f_max: float

    def __post_init__(self):
        _set(self, "mu_tether", _positive("mu_tether", self.mu_tether))
        _set(self, "f_max", _positive("f_max", self.f_max))


@dataclasses.dataclass(frozen=True)
class PullConfig(_Section):
    """[effects.pull]: the rear tension of eq. (3) (mu_pull in pN/nm)."""

    mu_pull: float

    def __post_init__(self):
        _set(self, "mu_pull", _positive("mu_pull", self.mu_pull))


@dataclasses.dataclass(frozen=True)
class VolumeConfig(_Section):
    """[effects.volume]: the pressure of eq. (4) (mu_vol in pN/nm^2)."""

    mu_vol: float

    def __post_init__(self):
        _set(self, "mu_vol", _positive("mu_vol", self.mu_vol))


@dataclasses.dataclass(frozen=True)
class RearConfig(_Section):
    """[effects.rear]: the rear boundary in a plane normal to ``direction`` (mu_rear in pN/nm^2).

    ``direction`` is stored as given (not normalised); it must be non-zero.
    """

    mu_rear: float
    direction: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def __post_init__(self):
        _set(self, "mu_rear", _positive("mu_rear", self.mu_rear))
        direction = _vector("direction", self.direction)
        if not any(direction):
            raise SceneError("direction", "must be a non-zero vector, got [0, 0, 0]")
        _set(self, "direction", direction)


@dataclasses.dataclass(frozen=True)
class EdgesConfig(_Section):
    """[effects.edges]: the free edges held at their initial positions (mu_edge in pN/nm^2)."""

    mu_edge: float

    def __post_init__(self):
        _set(self, "mu_edge", _positive("mu_edge", self.mu_edge))


@dataclasses.dataclass(frozen=True)
class TangentialConfig(_Section):
    """[effects.tangential]: tangential friction, a solver regularization (mu_tan in pN/nm^3)."""

    mu_tan: float

    def __post_init__(self):
        _set(self, "mu_tan", _positive("mu_tan", self.mu_tan))


@dataclasses.dataclass(frozen=True)
class MeshConfig(_Section):
    """[effects.mesh]: mesh regularity, a solver regularization (mu_mesh in pN/nm)."""

    mu_mesh: float

    def __post_init__(self):
        _set(self, "mu_mesh", _positive("mu_mesh", self.mu_mesh))


@dataclasses.dataclass(frozen=True)
class Effects(_Section):
    """[effects]: one optional config per effect; None means the effect is off."""

    bending: BendingConfig | None = None
    area: AreaConfig | None = None
    tension: TensionConfig | None = None
    area_local: AreaLocalConfig | None = None
    push: PushConfig | None = None
    tether: TetherConfig | None = None
    pull: PullConfig | None = None
    volume: VolumeConfig | None = None
    rear: RearConfig | None = None
    edges: EdgesConfig | None = None
    tangential: TangentialConfig | None = None
    mesh: MeshConfig | None = None
    leading_edge: NumberTable | None = None

    CONFIGS: ClassVar[dict] = {
        "bending": BendingConfig, "area": AreaConfig, "tension": TensionConfig, "area_local": AreaLocalConfig,
        "push": PushConfig, "tether": TetherConfig, "pull": PullConfig, "volume": VolumeConfig, "rear": RearConfig,
        "edges": EdgesConfig, "tangential": TangentialConfig, "mesh": MeshConfig, "leading_edge": NumberTable,
    }

    def __post_init__(self):
        for name, cls in self.CONFIGS.items():
            value = getattr(self, name)
            if value is not None:
                _instance(name, value, cls)

    @classmethod
    def from_dict(cls, table: Mapping) -> "Effects":
        table = _as_table(table)
        _check_keys(table, list(cls.CONFIGS))
        configs = {}
        for name, section in table.items():
            with _under(name):
                configs[name] = cls.CONFIGS[name].from_dict(section)
        return cls(**configs)

    def to_dict(self) -> dict:
        return {name: config.to_dict() for name, config in self.items()}

    def items(self) -> list[tuple[str, _Section]]:
        """(name, config) of the effects that are on, in the order of the format."""
        return [(name, getattr(self, name)) for name in self.CONFIGS if getattr(self, name) is not None]

    @property
    def active(self) -> tuple[str, ...]:
        """Names of the effects that are on."""
        return tuple(name for name, _ in self.items())


@dataclasses.dataclass(frozen=True)
class Motion(_Section):
    """How an obstacle moves: ``kind = "fixed"`` or ``"piecewise_velocity"``.

    For ``"piecewise_velocity"`` velocity k (nm/s) applies from ``times[k]`` (s) until
    ``times[k + 1]`` (the last one for ever); before ``times[0]`` (>= 0) the obstacle
    rests.  Positions are the exact integral of that piecewise-constant velocity.
    """

    kind: str = "fixed"
    times: tuple[float, ...] = ()
    velocities: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self):
        kind = _choice("kind", self.kind, MOTIONS)
        if kind == "fixed":
            for name in ("times", "velocities"):
                if getattr(self, name):
                    raise SceneError(name, "is not a key of kind = 'fixed'; expected only kind")
            _set(self, "times", ())
            _set(self, "velocities", ())
            return
        if isinstance(self.times, (str, bytes, Mapping)) or not isinstance(self.times, Sequence):
            raise SceneError("times", f"must be a list of times in s, got {_show(self.times)}")
        if len(self.times) == 0:
            raise SceneError("times", "must list at least one time")
        times = tuple(_number(f"times[{i}]", t) for i, t in enumerate(self.times))
        if times[0] < 0:
            raise SceneError("times[0]", f"must be >= 0 (the simulation starts at t = 0), got {times[0]:g}")
        for i in range(1, len(times)):
            if times[i] <= times[i - 1]:
                raise SceneError(f"times[{i}]", f"times must be strictly ascending, got {times[i]:g} after {times[i - 1]:g}")
        if isinstance(self.velocities, (str, bytes, Mapping)) or not isinstance(self.velocities, Sequence):
            raise SceneError("velocities", f"must be a list of 3-vectors in nm/s, got {_show(self.velocities)}")
        if len(self.velocities) != len(times):
            raise SceneError("velocities", f"must have one 3-vector per time: {len(times)} times but "
                                           f"{len(self.velocities)} velocities")
        velocities = tuple(_vector(f"velocities[{i}]", v) for i, v in enumerate(self.velocities))
        _set(self, "times", times)
        _set(self, "velocities", velocities)

    @classmethod
    def from_dict(cls, table: Mapping) -> "Motion":
        table = _as_table(table)
        if "kind" not in table:
            raise SceneError("kind", "is required but missing; expected one of " + ", ".join(map(repr, MOTIONS)))
        kind = _choice("kind", table["kind"], MOTIONS)
        if kind == "fixed":
            _check_keys(table, ("kind",), what=" for kind = 'fixed'")
        else:
            _check_keys(table, ("kind", "times", "velocities"), ("times", "velocities"),
                        what=" for kind = 'piecewise_velocity'")
        return cls(**table)

    def to_dict(self) -> dict:
        if self.kind == "fixed":
            return {"kind": "fixed"}
        return super().to_dict()

    def velocity_at(self, t: float) -> tuple[float, float, float]:
        """Velocity (nm/s) at time t (s): that of the last times[k] <= t, zero before times[0]."""
        t = _number("t", t)
        current = (0.0, 0.0, 0.0)
        for t0, v in zip(self.times, self.velocities):
            if t < t0:
                break
            current = v
        return current

    def displacement(self, t: float) -> tuple[float, float, float]:
        """Displacement (nm) from t = 0 to t (s), integrated exactly over the pieces."""
        t = _number("t", t)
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
        start = _vector("start", start)
        return tuple(s + d for s, d in zip(start, self.displacement(t)))

    @property
    def breakpoints(self) -> tuple[float, ...]:
        """The times (s) at which the velocity changes (empty for a fixed obstacle)."""
        return self.times


@dataclasses.dataclass(frozen=True)
class ObstacleConfig(_Section):
    """One [[obstacles]] entry: a point (nm) at t = 0, tethered or not, and its motion.

    ``f_max`` (pN, optional) overrides ``effects.tether.f_max`` for this obstacle's tether
    (an anchor held by several linkers).
    """

    position: tuple[float, float, float]
    tethered: bool = True
    motion: Motion = Motion()
    f_max: float | None = None

    def __post_init__(self):
        _set(self, "position", _vector("position", self.position))
        _set(self, "tethered", _boolean("tethered", self.tethered))
        _instance("motion", self.motion, Motion)
        if self.f_max is not None:
            _set(self, "f_max", _positive("f_max", self.f_max))

    @classmethod
    def from_dict(cls, table: Mapping) -> "ObstacleConfig":
        table = dict(_as_table(table))
        _check_keys(table, ("position", "tethered", "motion", "f_max"), ("position",))
        if "motion" in table:
            with _under("motion"):
                table["motion"] = Motion.from_dict(table["motion"])
        return cls(**table)

    def position_at(self, t: float) -> tuple[float, float, float]:
        """Position (nm) at time t (s)."""
        return self.motion.position_at(t, self.position)

    def to_dict(self) -> dict:
        out = super().to_dict()
        if out["f_max"] is None:  # absent: the scene-wide effects.tether.f_max
            del out["f_max"]
        return out


@dataclasses.dataclass(frozen=True)
class TimeConfig(_Section):
    """[time]: steps of dt (s) up to t_end (s); refine_events allows finer steps at events."""

    t_end: float
    dt: float = 0.1
    refine_events: bool = True

    def __post_init__(self):
        _set(self, "t_end", _positive("t_end", self.t_end))
        dt = _positive("dt", self.dt)
        if dt > self.t_end:
            raise SceneError("dt", f"must be <= t_end = {self.t_end:g} s, got {dt:g}")
        _set(self, "dt", dt)
        _set(self, "refine_events", _boolean("refine_events", self.refine_events))


@dataclasses.dataclass(frozen=True)
class SolverConfig(_Section):
    """[solver]: the quasistatic minimization and the fixed point of the frozen shape.

    Attributes:
        max_iter: iterations per minimization (>= 1).
        grad_tol: gradient norm tolerance, relative to the force scale (> 0).
        energy_tol: relative energy change tolerance (>= 0).
        history: quasi-Newton memory (>= 1).
        max_outer: fixed-point (outer) iterations (>= 1).
        fixed_point_tol: shape change in nm below which the fixed point is reached (> 0).
        coordinates: the unknowns, "control_points" (free xyz, the paper's; the default)
            or "normal" (normal displacements of the control points, simulation.coordinates).
        reparametrize: move the parametrization towards the initial one (shape kept)
            before every time step (simulation.remesh).
        reparametrize_target: what the re-parametrization keeps regular: "metric" (each
            element's shape, the default) or "area" (even area, for a tube pulled from a sheet).
        reparametrize_iter: its L-BFGS iterations per time step (>= 1).
        reparametrize_fidelity: its weight on keeping the shape (> 0).
    """

    max_iter: int = 200
    grad_tol: float = 1e-6
    energy_tol: float = 1e-10
    history: int = 10
    max_outer: int = 10
    fixed_point_tol: float = 1e-3
    coordinates: str = "control_points"
    reparametrize: bool = False
    reparametrize_target: str = "metric"
    reparametrize_iter: int = 10
    reparametrize_fidelity: float = 1e4

    def __post_init__(self):
        _set(self, "reparametrize", _boolean("reparametrize", self.reparametrize))
        _set(self, "reparametrize_target", _choice("reparametrize_target", self.reparametrize_target,
                                                   REPARAMETRIZE_TARGETS))
        _set(self, "reparametrize_iter", _integer("reparametrize_iter", self.reparametrize_iter, low=1))
        _set(self, "reparametrize_fidelity", _positive("reparametrize_fidelity", self.reparametrize_fidelity))
        _set(self, "coordinates", _choice("coordinates", self.coordinates, ("normal", "control_points")))
        _set(self, "max_iter", _integer("max_iter", self.max_iter, low=1))
        _set(self, "grad_tol", _positive("grad_tol", self.grad_tol))
        _set(self, "energy_tol", _number("energy_tol", self.energy_tol, low=0.0, strict=False))
        _set(self, "history", _integer("history", self.history, low=1))
        _set(self, "max_outer", _integer("max_outer", self.max_outer, low=1))
        _set(self, "fixed_point_tol", _positive("fixed_point_tol", self.fixed_point_tol))


@dataclasses.dataclass(frozen=True)
class OutputConfig(_Section):
    """[output]: checkpoint and mesh every so many steps (>= 1), TensorBoard, figures."""

    checkpoint_every: int = 5
    mesh_every: int = 5
    tensorboard: bool = True
    figures: bool = True

    def __post_init__(self):
        _set(self, "checkpoint_every", _integer("checkpoint_every", self.checkpoint_every, low=1))
        _set(self, "mesh_every", _integer("mesh_every", self.mesh_every, low=1))
        _set(self, "tensorboard", _boolean("tensorboard", self.tensorboard))
        _set(self, "figures", _boolean("figures", self.figures))


@dataclasses.dataclass(frozen=True)
class FilamentsConfig(_Section):
    """[filaments]: the filament processes, each a table of positive numbers (format only)."""

    polymerization: NumberTable | None = None
    branching: NumberTable | None = None
    capping: NumberTable | None = None
    untethering: NumberTable | None = None

    def __post_init__(self):
        for name in FILAMENT_PROCESSES:
            if getattr(self, name) is not None:
                _instance(name, getattr(self, name), NumberTable)

    @classmethod
    def from_dict(cls, table: Mapping) -> "FilamentsConfig":
        table = _as_table(table)
        _check_keys(table, FILAMENT_PROCESSES)
        processes = {}
        for name, section in table.items():
            with _under(name):
                processes[name] = NumberTable.from_dict(section)
        return cls(**processes)

    def to_dict(self) -> dict:
        return {name: getattr(self, name).to_dict() for name in FILAMENT_PROCESSES if getattr(self, name) is not None}

    @property
    def active(self) -> tuple[str, ...]:
        return tuple(name for name in FILAMENT_PROCESSES if getattr(self, name) is not None)


# ---------------------------------------------------------------------- the scene
_SCENE_KEYS = ("name", "seed", "dtype", "membrane", "effects", "obstacles", "time", "solver", "output", "filaments")


@dataclasses.dataclass(frozen=True)
class Scene(_Section):
    """A whole simulation, as read from a scene file (see the module docstring).

    Attributes:
        name: a label for the run.
        membrane: grid, quadrature and initial shape.
        seed: seed of the run's torch.Generator.
        dtype: "float64" or "float32" (:attr:`torch_dtype` gives the torch.dtype).
        effects: the effects that are on (the others are None).
        obstacles: the obstacles, in file order.
        time: time stepping, or None for no time loop.
        solver, output: settings (defaults when the section is absent).
        filaments: filament processes, or None.
    """

    name: str
    membrane: MembraneConfig
    seed: int = 0
    dtype: str = "float64"
    effects: Effects = Effects()
    obstacles: tuple[ObstacleConfig, ...] = ()
    time: TimeConfig | None = None
    solver: SolverConfig = SolverConfig()
    output: OutputConfig = OutputConfig()
    filaments: FilamentsConfig | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise SceneError("name", f"must be a non-empty string, got {_show(self.name)}")
        _instance("membrane", self.membrane, MembraneConfig)
        seed = _integer("seed", self.seed, low=0)
        if seed >= 2**63:
            raise SceneError("seed", f"must be < 2**63, got {seed}")
        _set(self, "seed", seed)
        _set(self, "dtype", _choice("dtype", self.dtype, tuple(DTYPES)))
        _instance("effects", self.effects, Effects)
        if isinstance(self.obstacles, (str, bytes, Mapping)) or not isinstance(self.obstacles, Sequence):
            raise SceneError("obstacles", f"must be a list of obstacles, got {_show(self.obstacles)}")
        for i, obstacle in enumerate(self.obstacles):
            _instance(f"obstacles[{i}]", obstacle, ObstacleConfig)
        _set(self, "obstacles", tuple(self.obstacles))
        if self.time is not None:
            _instance("time", self.time, TimeConfig)
        _instance("solver", self.solver, SolverConfig)
        _instance("output", self.output, OutputConfig)
        if self.filaments is not None:
            _instance("filaments", self.filaments, FilamentsConfig)

    # -------------------------------------------------------------- reading
    @classmethod
    def from_dict(cls, data: Mapping) -> "Scene":
        """A validated Scene from a dict in the format (raises SceneError)."""
        data = _as_table(data)
        _check_keys(data, _SCENE_KEYS, ("name", "membrane"))
        sections = {"membrane": MembraneConfig, "effects": Effects, "time": TimeConfig, "solver": SolverConfig,
                    "output": OutputConfig, "filaments": FilamentsConfig}
        kwargs = {}
        for key in _SCENE_KEYS:  # in the order of the format, so the first error is the first in a file
            if key not in data:
                continue
            if key in sections:
                with _under(key):
                    kwargs[key] = sections[key].from_dict(data[key])
            elif key == "obstacles":
                kwargs[key] = _obstacles(data[key])
            else:
                kwargs[key] = data[key]
        return cls(**kwargs)

    @classmethod
    def from_toml_text(cls, text: str, file: str = "<string>") -> "Scene":
        """A validated Scene from TOML text; errors name ``file`` and the line of the field."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            match = re.search(r"line (\d+)", str(err))
            raise SceneError("", f"invalid TOML: {err}", file=file,
                             line=int(match.group(1)) if match else None) from None
        try:
            return cls.from_dict(data)
        except SceneError as err:
            raise err.located(file, _line_of(err.path, _key_lines(text))) from None

    @classmethod
    def from_toml(cls, path: str | Path) -> "Scene":
        """A validated Scene from a TOML file (UTF-8)."""
        path = Path(path)
        return cls.from_toml_text(path.read_text(encoding="utf-8"), file=str(path))

    def to_dict(self) -> dict:
        """A JSON-compatible dict with every default filled in; absent sections stay absent."""
        out = {"name": self.name, "seed": self.seed, "dtype": self.dtype, "membrane": self.membrane.to_dict(),
               "effects": self.effects.to_dict(), "obstacles": [o.to_dict() for o in self.obstacles]}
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
        if self.effects.leading_edge is not None:
            raise NotImplementedError(
                "effects.leading_edge is not implemented yet (the lamellipodium of paper section 5 is a later "
                "issue); remove the section to run this scene"
            )
        if self.filaments is not None:
            raise NotImplementedError(
                "filaments is not implemented yet (filament processes come with the lamellipodium of paper "
                "section 5); remove the section to run this scene"
            )

    def obstacle_positions(self, t: float) -> list[tuple[float, float, float]]:
        """Positions (nm) of all obstacles at time t (s), in file order."""
        return [o.position_at(t) for o in self.obstacles]

    def motion_breakpoints(self) -> tuple[float, ...]:
        """Sorted distinct times (s) at which some obstacle's velocity changes."""
        return tuple(sorted({t for o in self.obstacles for t in o.motion.breakpoints}))


def _obstacles(items) -> tuple[ObstacleConfig, ...]:
    if isinstance(items, (str, bytes, Mapping)) or not isinstance(items, Sequence):
        raise SceneError("obstacles", f"must be a list of tables ([[obstacles]]), got {_show(items)}")
    obstacles = []
    for i, item in enumerate(items):
        with _under(f"obstacles[{i}]"):
            obstacles.append(ObstacleConfig.from_dict(item))
    return tuple(obstacles)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; see :meth:`Scene.from_toml`."""
    return Scene.from_toml(path)


# ---------------------------------------------------------------------- line numbers
_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\[\]#]+?)\s*\]\]?")


def _split_key(key: str) -> list[str]:
    """A TOML key (bare, quoted or dotted) as its parts; approximate for odd quoting."""
    return [part.strip().strip("\"'") for part in key.split(".")]


def _bracket_depth(text: str, depth: int) -> int:
    """Depth of [ and { after ``text``, skipping strings and the comment."""
    quote = None
    i = 0
    while i < len(text):
        c = text[i]
        if quote:
            if c == "\\" and quote == '"':
                i += 1
            elif c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c == "#":
            break
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        i += 1
    return depth


def _key_lines(text: str) -> dict[str, int]:
    """Dotted field path -> line, for table headers and keys (1-based).

    Array-of-tables entries get indices (``obstacles[2].position``).  Keys inside
    inline tables and multi-line arrays are not listed; :func:`_line_of` falls back
    to the enclosing key.  Multi-line strings are not handled.
    """
    lines: dict[str, int] = {}
    arrays: dict[str, int] = {}
    table = ""
    depth = 0
    for lineno, raw in enumerate(text.splitlines(), 1):
        if depth > 0:
            depth = _bracket_depth(raw, depth)
            continue
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        header = _HEADER.match(raw)
        if header:
            parts = _split_key(header.group(2))
            is_array = header.group(1) == "[["
            if is_array:
                name = ".".join(parts)
                arrays[name] = arrays.get(name, -1) + 1
            path = ""
            for i in range(len(parts)):
                path = _join(path, parts[i])
                prefix = ".".join(parts[: i + 1])
                if prefix in arrays:
                    path += f"[{arrays[prefix]}]"
            table = path
            lines.setdefault(table, lineno)
            continue
        if "=" in stripped:
            key, value = stripped.split("=", 1)
            path = table
            for part in _split_key(key):
                path = _join(path, part)
            lines.setdefault(path, lineno)
            depth = _bracket_depth(value, 0)
    return lines


def _line_of(path: str, lines: dict[str, int]) -> int | None:
    """The line of ``path`` or of the nearest enclosing key or table that has one."""
    while path:
        if path in lines:
            return lines[path]
        cut = max(path.rfind("."), path.rfind("["))
        path = path[:cut] if cut > 0 else ""
    return None
