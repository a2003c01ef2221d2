"""Write docs/scenes.md, the reference of the scene format, from the scene models.

Every key, its type, its default and its meaning come from the pydantic models
(torchmembrane.simulation.scene, .sections and the ``Config`` of every effect built
into torchmembrane.effects): the type from the field's annotation and constraints, the
meaning and unit from its ``Field(description=...)``.  The effects are those of the
package in registry order; effects that plugins register are left out, so the page
does not depend on what happens to be imported.  The minimal example is
experiments/scenes/minimal.toml, included verbatim.

Run:  python scripts/scene_docs.py            (rewrites docs/scenes.md)
      python scripts/scene_docs.py --check    (exit 1 if docs/scenes.md differs)
"""
from __future__ import annotations

import argparse
import re
import sys
import types
import typing
from collections.abc import Mapping
from pathlib import Path

import annotated_types
import pydantic
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from torchmembrane.config import Config, scene_error
from torchmembrane.effects import EFFECTS
from torchmembrane.simulation.scene import Effects, Scene
from torchmembrane.simulation.sections import (FilamentsConfig, InitialShape, MembraneConfig, Motion, ObstacleConfig,
                                               OutputConfig, SolverConfig, TimeConfig)

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "scenes.md"
EXAMPLE = ROOT / "experiments" / "scenes" / "minimal.toml"

REQUIRED = "required"
UNSET = "unset"
WORDS = (REQUIRED, UNSET, "all defaults", "none")  # defaults shown as words, not as values


# ---------------------------------------------------------------------- the models
def builtin_effects() -> dict[str, type]:
    """name -> Effect class of the effects defined in torchmembrane, in registry order."""
    return {name: cls for name, cls in EFFECTS.items() if cls.__module__.startswith("torchmembrane.")}


def variants(model: type[BaseModel]) -> tuple[str, dict]:
    """(discriminating key, {value: keys}) of a model whose keys depend on one of them, else ("", {})."""
    keys = getattr(model, "KEYS", None)
    if not isinstance(keys, dict):
        return "", {}
    first = {ks[0] for ks in keys.values()}
    return (first.pop() if len(first) == 1 else ""), keys


# ---------------------------------------------------------------------- types
def _unwrap(annotation, metadata=()) -> tuple[object, list]:
    """The bare type of an annotation and all its constraints (Optional and Annotated removed)."""
    metadata = list(metadata)
    while True:
        origin = typing.get_origin(annotation)
        if origin is typing.Annotated:
            annotation, *extra = typing.get_args(annotation)
            for item in extra:
                metadata.extend(item.metadata if isinstance(item, FieldInfo) else [item])
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(args) != 1:
                raise TypeError(f"cannot describe {annotation!r}")
            annotation = args[0]
        else:
            return annotation, metadata


def _validator_functions(metadata) -> list:
    return [item.func for item in metadata if isinstance(item, (pydantic.AfterValidator, pydantic.BeforeValidator))]


def _options(func) -> tuple[str, ...] | None:
    """The options of a :func:`torchmembrane.config.choice` check, or None for another function."""
    return getattr(func, "options", None)


def _is_vector3(metadata) -> bool:
    return any(func.__name__ == "_three" for func in _validator_functions(metadata))


def _number(value) -> str:
    if isinstance(value, int) and value > 2**20 and value & (value - 1) == 0:
        return f"2^{value.bit_length() - 1}"
    return toml_value(value)


def _bounds(metadata) -> str:
    words = []
    for item in metadata:
        for name, sign in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            value = getattr(item, name, None)
            if isinstance(item, annotated_types.BaseMetadata) and value is not None:
                words.append(f"{sign} {_number(value)}")
    return ", ".join(words)


def type_words(annotation, metadata=(), plural: bool = False) -> str:
    """What a value of this type is, in words: "number > 0", "integer >= 1", "list of 3 numbers"..."""
    base, metadata = _unwrap(annotation, metadata)
    for func in _validator_functions(metadata):
        options = _options(func)
        if options is not None:
            return "one of " + ", ".join(f'"{o}"' for o in options)
    if _is_vector3(metadata):
        return "lists of 3 numbers" if plural else "list of 3 numbers"
    if typing.get_origin(base) is tuple:
        items = type_words(typing.get_args(base)[0], plural=True)
        return f"lists of {items}" if plural else f"list of {items}"
    if isinstance(base, type) and issubclass(base, BaseModel):
        return "tables" if plural else "table"
    if base is Effects:
        return "tables"
    names = {float: ("number", "numbers"), int: ("integer", "integers"), bool: ("true/false", "true/false"),
             str: ("string", "strings")}
    if base not in names:
        raise TypeError(f"cannot describe {annotation!r}")
    word = names[base][plural]
    bounds = _bounds(metadata)
    return f"{word} {bounds}" if bounds else word


def field_type(field: FieldInfo) -> str:
    return type_words(field.annotation, field.metadata)


def sample(field: FieldInfo):
    """A valid value of a field's type (for finding which keys of a variant are required)."""
    def of(annotation, metadata=()):
        base, metadata = _unwrap(annotation, metadata)
        if _is_vector3(metadata):
            return (1.0, 1.0, 1.0)
        if typing.get_origin(base) is tuple:
            return (of(typing.get_args(base)[0]),)
        return {float: 1.0, int: 1, bool: True}[base]
    return of(field.annotation, field.metadata)


# ---------------------------------------------------------------------- values
def toml_value(value) -> str:
    """A value as it is written in a scene file."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return re.sub(r"e([+-])0*(\d)", lambda m: "e" + ("-" if m[1] == "-" else "") + m[2], repr(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {value!r}")


def default_words(field: FieldInfo) -> str:
    """The default as written in a file, "required", or "unset" (the description says what that means)."""
    if field.is_required():
        return REQUIRED
    value = field.get_default(call_default_factory=True)
    if value is None:
        return UNSET
    if isinstance(value, Effects):
        return "none" if not value else toml_value(value.to_dict())
    if isinstance(value, Config):
        shown = value.to_dict()
        return toml_value(shown) if len(shown) <= 2 else "all defaults"
    return toml_value(value)


def variant_defaults(model: type[Config], key: str, value: str) -> dict[str, str]:
    """key -> default (or "required") of each key of a model's variant ``key = value``.

    A key is required when the model refuses the variant without it; the defaults are
    those of the validated model, so defaults a validator fills in show up too.
    """
    keys = model.KEYS[value]
    data, required = {key: value}, set()
    for _ in range(len(keys) + 1):
        try:
            instance = model.model_validate(data)
            break
        except pydantic.ValidationError as err:
            error = scene_error(err)
            missing = error.path.split(".")[-1]
            if missing not in keys or missing in data or not error.reason.startswith("is required but missing"):
                raise
            required.add(missing)
            data[missing] = sample(model.model_fields[missing])
    else:
        raise RuntimeError(f"{model.__name__}: no valid {key} = {value!r} found")
    out = {}
    for name in keys:
        if name == key:
            out[name] = default_words(model.model_fields[name]) if model.model_fields[name].default == value \
                else REQUIRED
        elif name in required or model.model_fields[name].is_required():
            out[name] = REQUIRED
        else:
            current = getattr(instance, name)
            out[name] = UNSET if current is None else toml_value(current)
    return out


# ---------------------------------------------------------------------- markdown
_SECTION = re.compile(r"(?<![\w\]`])(\[\[?[a-z_][\w.<>*]*\]\]?)")


def _markdown(text: str, in_table: bool) -> str:
    """Section names such as [membrane] as code; asterisks escaped outside code, pipes in a table."""
    parts = _SECTION.sub(r"`\1`", text).split("`")
    parts = [part if i % 2 else part.replace("*", "\\*") for i, part in enumerate(parts)]
    out = "`".join(parts)
    return out.replace("|", "\\|") if in_table else out


def cell(text: str) -> str:
    """Text for a table cell."""
    return _markdown(text, in_table=True)


def prose(text: str) -> str:
    """Text for a paragraph."""
    return _markdown(text, in_table=False)


def table(model: type[BaseModel], only: tuple[str, ...] | None = None, defaults: dict | None = None,
          kinds: dict | None = None) -> str:
    """The markdown table of a model's keys (``only`` those, in that order)."""
    lines = ["| key | type | default | meaning and unit |", "|---|---|---|---|"]
    for name in only or tuple(model.model_fields):
        field = model.model_fields[name]
        kind = (kinds or {}).get(name, field_type(field))
        default = (defaults or {}).get(name, default_words(field))
        shown = default if default in WORDS else f"`{default}`"
        lines.append(f"| `{name}` | {cell(kind)} | {cell(shown)} | {cell(field.description or '')} |")
    return "\n".join(lines)


def variant_tables(model: type[Config], level: str, label: str) -> list[str]:
    """A heading and a table for each variant of a model with variants."""
    key, keys = variants(model)
    blocks = []
    for value in keys:
        blocks += [f'{level} {label}{key} = "{value}"',
                   table(model, keys[value], variant_defaults(model, key, value), {key: f'"{value}"'})]
    return blocks


def first_line(doc: str | None) -> str:
    lines = (doc or "").strip().splitlines()
    return lines[0].strip() if lines else ""


def effect_summary(cls) -> str:
    """The first line of the effect module's docstring (what it is), then that of the effect class.

    A planned effect shares its module with the other format-only parts, so only its class speaks for it.
    """
    module = first_line(sys.modules[cls.__module__].__doc__) if cls.implemented else ""
    lines = [module, first_line(cls.__doc__)]
    return prose(" ".join(dict.fromkeys(line for line in lines if line)))


def _status(name: str, model: type[BaseModel] = Scene) -> str:
    return "Required." if model.model_fields[name].is_required() else "Optional."


INTRO = """\
# The scene format

<!-- Generated by scripts/scene_docs.py from the scene models; do not edit by hand.
     Run `python scripts/scene_docs.py` after changing a model. -->

A scene is a TOML file that says what a simulation contains: the membrane, the effects
that act on it, the obstacles and how they move, the time stepping, the solver and what a
run writes.  `torchmembrane run SCENE --out DIR` runs it, `torchmembrane describe SCENE`
lists what it builds, and `torchmembrane.load_scene(path)` reads it in Python.

**Units.** Lengths in nm, forces in pN, times in s; energies in pN nm (kBT = 4.11 pN nm at
300 K), so a stiffness is in pN/nm and a pressure in pN/nm^2 (1 pN/nm^2 = 10^6 Pa).

**Coordinates.** The membrane is a surface r(s1, s2).  s1 runs along x and is periodic:
the membrane repeats in x with the period `x_max` (also written L1), and obstacle
positions wrap in x with it.  s2 runs across the membrane from one free edge (s2 = 0) to
the other (s2 = L2), the two rear lines.  The outward normal points out of the cell: for
the flat sheet r = (s1, s2, 0) it is +z, so the cell lies below it (z < 0).

**Validation.** A scene is validated completely before anything is written.  An unknown
key, a value of the wrong type or out of range is refused with its dotted path
(`effects.tether.f_max`, `obstacles[2].position`), the file and the line.  A number is any
finite real (an integer such as `4` is accepted, `true` is not); an integer is written
without a decimal point (`4`, not `4.0`).  Tables are optional unless marked required;
within a table, a key whose default is "required" must be given, and a key whose default
is "unset" may be left out (its meaning says what is used then).

**Effects and plugins.** Only the effects a scene names in an `[effects.<name>]` table are
on; nothing is built for the others.  Every effect is a class registered under its name
with `torchmembrane.register_effect`, with a pydantic `Config` model that validates its
table.  A scene can bring its own: the top-level `plugins = ["my_effect.py"]` (a file
relative to the scene, or a dotted module name) is imported before the effects are read,
and an effect it registers is switched on by its `[effects.<name>]` table like a built-in
one (README.md, "Adding an effect").

## A minimal scene

`experiments/scenes/minimal.toml`, one obstacle pushing a flat sheet upward:"""

TYPES = """\
The tables below list every key with its type, its default (or "required") and its meaning
and unit, in the order of a scene file.  Types: "number" is a finite real number,
"integer" a whole number, "true/false" a boolean, "list of 3 numbers" a vector
`[x, y, z]`, and "one of ..." one of the listed strings."""


def render() -> str:
    """The whole of docs/scenes.md."""
    example = EXAMPLE.read_text(encoding="utf-8").rstrip("\n")
    blocks = [INTRO, f"```toml\n{example}\n```", TYPES]

    blocks += ["## Top-level keys",
               "The keys at the top of the file, before any table, and the tables a scene holds.",
               table(Scene)]

    blocks += ["## `[membrane]`",
               f"{_status('membrane')} The grid of control points, the quadrature and the initial shape.",
               table(MembraneConfig)]

    key, _ = variants(InitialShape)
    blocks += ["## `[membrane.initial]`",
               f"{_status('initial', MembraneConfig)} The initial shape: `{key}` picks it, and the keys of the "
               "other shape are refused."]
    blocks += variant_tables(InitialShape, "###", "")

    effects = builtin_effects()
    blocks += ["## `[effects.<name>]`",
               f"{_status('effects')} One table per effect that is on; an effect without a table is off.  "
               "The effects of torchmembrane, in the order their energy terms are built and summed: "
               + ", ".join(f"`{name}`" for name in effects) + "; effects registered by plugins come after them."]
    for name, cls in effects.items():
        blocks += [f"### `[effects.{name}]`", effect_summary(cls)]
        if not cls.implemented:
            blocks.append("A scene with this table is read and validated, but building it (`torchmembrane run`, "
                          "`describe`) stops with NotImplementedError until the effect is implemented.")
        if cls.Config.model_fields:
            blocks.append(table(cls.Config))
        else:
            blocks.append("Its keys are not fixed yet: any names, each a number > 0.")

    blocks += ["## `[[obstacles]]`",
               f"{_status('obstacles')} One table per obstacle, in any number: a point that the effects push and "
               "tether act on.",
               table(ObstacleConfig)]
    key, _ = variants(Motion)
    blocks += ["### `motion`",
               f"An inline table, `motion = {{ {key} = ... }}`: `{key}` picks how the obstacle moves, and the keys "
               "of the other kinds are refused."]
    blocks += variant_tables(Motion, "####", "motion, ")

    blocks += ["## `[time]`",
               f"{_status('time')} Quasistatic steps from t = 0 to `t_end`; without it there is no time loop and "
               "`torchmembrane run` refuses the scene.",
               table(TimeConfig)]
    blocks += ["## `[solver]`", f"{_status('solver')} The quasistatic minimization of every step.",
               table(SolverConfig)]
    blocks += ["## `[output]`", f"{_status('output')} What `torchmembrane run` writes into its run folder.",
               table(OutputConfig)]
    blocks += ["## `[filaments]`",
               f"{_status('filaments')} Actin filaments (paper section 5.2): the rates, forces and rules of their "
               "stochastic step and the filaments at t = 0, whose barbed ends are the obstacles (a scene with "
               "`[filaments]` has no `[[obstacles]]`).  Sources and reasons: docs/filaments.md.",
               table(FilamentsConfig)]
    return "\n\n".join(blocks) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare with docs/scenes.md instead of writing it")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        same = DOC.exists() and DOC.read_text(encoding="utf-8") == text
        print("docs/scenes.md is up to date" if same else "docs/scenes.md differs from the scene models: run "
              "python scripts/scene_docs.py")
        return 0 if same else 1
    DOC.write_text(text, encoding="utf-8")
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
