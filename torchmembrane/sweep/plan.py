"""The plan of a sweep: the cartesian product of the varied values and the seeds, one run folder each.

Seeds: ``seeds = N`` runs every combination with the seeds ``s0, s0 + 1, ..., s0 + N - 1``, where
``s0`` is the scene's own ``seed``, so a sweep with one seed repeats ``torchmembrane run`` on the
same scene exactly.  Varying ``seed`` directly (``--vary seed=3,7``) is the other way; the two
do not mix.

Folder names: ``KEY=VALUE`` for every varied key in the order given, then ``seed=S``, joined by
``__`` (``effects.bending.mu_bend=60__time.t_end=0.2__seed=0``).  A name depends only on the
run's own values, so it is the same in every sweep that varies the same keys, and a restarted
sweep finds its runs again.  Characters other than letters, digits and ``. - + =`` become ``_``.

Each run's scene is validated (:meth:`Scene.from_dict`, the validation ``load_scene`` and
``torchmembrane run`` use) when the plan is made, before anything runs or is written.
"""
from __future__ import annotations

import itertools
import json
import re
from pathlib import Path
from typing import Any, Sequence

from pydantic import BaseModel, ConfigDict

from ..config import SceneError
from ..simulation.runner import scene_hash
from ..simulation.scene import Scene, load_scene
from .keys import SweepError, Vary, describe_error, parse_vary, with_value

_UNSAFE = re.compile(r"[^A-Za-z0-9.+=-]")


class RunSpec(BaseModel):
    """One run of a sweep.

    Attributes:
        name: the run folder's name inside the sweep folder.
        values: the varied keys and this run's values, in the order of the sweep's keys.
        seed: the run's seed (the scene's ``seed``).
        scene: the run's validated scene as a dict (``Scene.to_dict``, every default filled in).
    """

    model_config = ConfigDict(frozen=True)

    name: str
    values: dict[str, Any]
    seed: int
    scene: dict

    @property
    def scene_hash(self) -> str:
        """sha256 of the scene's canonical JSON, as the run's checkpoints record it."""
        return scene_hash(self.scene)


class Plan(BaseModel):
    """A validated sweep: the base scene, what varies and every run, in product order (seed fastest).

    Attributes:
        scene: the base scene as a dict (every default filled in).
        base: the folder relative ``plugins`` files are read from (the scene file's).
        vary: the varied keys and their values.
        seeds: the seeds of every combination.
        runs: one RunSpec per combination and seed.
    """

    model_config = ConfigDict(frozen=True)

    scene: dict
    base: Path | None
    vary: tuple[Vary, ...]
    seeds: tuple[int, ...]
    runs: tuple[RunSpec, ...]

    @property
    def keys(self) -> list[str]:
        """The index's key columns: the varied keys, then ``seed`` (once, also when it is varied)."""
        return [v.key for v in self.vary if v.key != "seed"] + ["seed"]


def format_value(value: Any) -> str:
    """A value as it appears in a folder name: 60, 0.2, 1e-05, true, newton, [0.0,0.0,20.0]."""
    if isinstance(value, bool):
        text = str(value).lower()
    elif isinstance(value, float):
        text = repr(value)
    elif isinstance(value, str):
        text = value
    else:
        text = json.dumps(value, separators=(",", ":"))
    return _UNSAFE.sub("_", text)


def folder_name(values: dict[str, Any], seed: int) -> str:
    """``KEY=VALUE__...__seed=S`` (see the module docstring)."""
    parts = [f"{_UNSAFE.sub('_', key)}={format_value(value)}" for key, value in values.items() if key != "seed"]
    return "__".join(parts + [f"seed={seed}"])


def _validated(data: dict, base: Path | None, assignment: dict[str, Any]) -> Scene:
    try:
        scene = Scene.from_dict(data, base=base)
    except SceneError as err:
        raise describe_error(assignment, err) from None
    if scene.time is None:
        raise SweepError("the scene has no [time] section, so there is nothing to run")
    try:
        scene.check_supported()
    except NotImplementedError as err:
        raise SweepError(str(err)) from None
    return scene


def _base_scene(scene: str | Path | Scene) -> tuple[dict, Path | None]:
    if isinstance(scene, Scene):
        return scene.to_dict(), Path.cwd()
    path = Path(scene)
    return load_scene(path).to_dict(), path.resolve().parent


def plan_sweep(scene: str | Path | Scene, vary: Sequence[str | Vary] = (), seeds: int = 1) -> Plan:
    """Validate a sweep and list its runs; raises SweepError (or SceneError for the base scene file).

    Args:
        scene: a scene file, or a Scene (its relative plugin files are then taken from the
            current folder).
        vary: ``"KEY=V1,V2,..."`` strings or Vary models, one per key.
        seeds: how many seeds per combination (>= 1): the scene's seed and the next ones.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise SweepError(f"--seeds must be an integer >= 1, got {seeds!r}")
    data, base = _base_scene(scene)
    varies = tuple(v if isinstance(v, Vary) else parse_vary(v) for v in vary)
    keys = [v.key for v in varies]
    if len(set(keys)) != len(keys):
        raise SweepError(f"--vary: a key is given twice ({', '.join(keys)})")
    if "seed" in keys and seeds > 1:
        raise SweepError("--vary seed=... and --seeds N > 1 do not mix: vary the seed one way")
    _validated(data, base, {})
    for v in varies:  # each value alone first: the error names one key and one value
        for value in v.values:
            _validated(with_value(data, v.key, value), base, {v.key: value})
    seed_list = tuple(data["seed"] + k for k in range(seeds))
    runs, names = [], {}
    for combination in itertools.product(*(v.values for v in varies)):
        assignment = dict(zip(keys, combination))
        for seed in seed_list if "seed" not in keys else (None,):
            run_data = data
            for key, value in assignment.items():
                run_data = with_value(run_data, key, value)
            if seed is not None:
                run_data = with_value(run_data, "seed", seed)
            spec = _validated(run_data, base, assignment if seed is None else {**assignment, "seed": seed})
            name = folder_name(assignment, spec.seed)
            if name in names:
                raise SweepError(f"two runs would share the folder {name!r} ({names[name]} and {assignment}); "
                                 "their values differ only in characters a folder name cannot hold")
            names[name] = assignment
            runs.append(RunSpec(name=name, values=assignment, seed=spec.seed, scene=spec.to_dict()))
    return Plan(scene=data, base=base, vary=varies, seeds=seed_list, runs=tuple(runs))
