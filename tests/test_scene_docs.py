"""docs/scenes.md: generated from the scene models, so it documents every field and cannot drift.

The page must equal what scripts/scene_docs.py renders; every field of every scene model
(walked from Scene and the built-in effects) must have a description and a row in its
section with its type, its meaning and its default, the default read back as TOML.
"""
from __future__ import annotations

import re
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel

from torchmembrane.config import Config, SceneError
from torchmembrane.geometry.quadrature import RULES
from torchmembrane.simulation.scene import DTYPES, Effects, Scene
from torchmembrane.simulation.sections import (FilamentsConfig, InitialShape, MembraneConfig, Motion, ObstacleConfig,
                                               OutputConfig, SolverConfig, TimeConfig)

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "scenes.md"


@pytest.fixture(scope="module")
def docs(load_script):
    return load_script("scripts/scene_docs.py")


@pytest.fixture(scope="module")
def page() -> str:
    return DOC.read_text(encoding="utf-8")


# ---------------------------------------------------------------------- walking the models
def _models_in(annotation) -> list[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in _models_in(arg)]


def all_models(docs) -> list[type[BaseModel]]:
    """Scene, every model reachable from its fields, and the Config of every built-in effect."""
    found, todo = [], [Scene] + [cls.Config for cls in docs.builtin_effects().values()]
    while todo:
        model = todo.pop(0)
        if model in found:
            continue
        found.append(model)
        for field in model.model_fields.values():
            todo += _models_in(field.annotation)
    return found


def sections(docs) -> dict[type[BaseModel], list[str]]:
    """The headings of the section(s) that document each model (one per variant for a model with variants)."""
    out = {Scene: ["## Top-level keys"], MembraneConfig: ["## `[membrane]`"], ObstacleConfig: ["## `[[obstacles]]`"],
           TimeConfig: ["## `[time]`"], SolverConfig: ["## `[solver]`"], OutputConfig: ["## `[output]`"],
           FilamentsConfig: ["## `[filaments]`"],
           InitialShape: [f'### shape = "{v}"' for v in InitialShape.KEYS],
           Motion: [f'#### motion, kind = "{v}"' for v in Motion.KEYS]}
    for name, cls in docs.builtin_effects().items():
        out.setdefault(cls.Config, [f"### `[effects.{name}]`"])
    return out


def tables(page: str) -> dict[str, dict[str, tuple[str, str, str]]]:
    """heading -> {key: (type, default, meaning)} of the table under it (code blocks skipped)."""
    out, heading, fenced = {}, None, False
    for line in page.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif fenced:
            continue
        elif line.startswith("#"):
            heading = line
            out[heading] = {}
        elif line.startswith("| `"):
            key, kind, default, meaning = (c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1])
            out[heading][key.strip("`")] = (kind, default, meaning)
    return out


def _plain(text: str) -> str:
    """Markdown cell text without code marks and escapes."""
    return text.replace("`", "").replace("\\|", "|").replace("\\*", "*")


def _toml(cell: str):
    """The value a default cell shows (`...` is TOML), or the cell's words."""
    if cell.startswith("`") and cell.endswith("`"):
        return tomllib.loads(f"x = {_plain(cell)}")["x"]
    return cell


def _plain_value(value):
    if isinstance(value, Config):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_plain_value(v) for v in value]
    return value


# ---------------------------------------------------------------------- the page
def test_the_page_is_what_the_models_render(docs, page):
    assert page == docs.render(), "docs/scenes.md is out of date: run python scripts/scene_docs.py"


def test_check_flag_reports_a_stale_page(docs, tmp_path, monkeypatch):
    stale = tmp_path / "scenes.md"
    monkeypatch.setattr(docs, "DOC", stale)
    stale.write_text(docs.render() + "an edit by hand\n", encoding="utf-8")
    assert docs.main(["--check"]) == 1
    assert docs.main([]) == 0 and docs.main(["--check"]) == 0
    assert stale.read_text(encoding="utf-8") == docs.render()


def test_every_model_has_a_section(docs, page):
    models, documented = all_models(docs), sections(docs)
    assert set(models) == set(documented), "a scene model without a section in docs/scenes.md"
    headings = set(tables(page))
    for model in models:
        for heading in documented[model]:
            assert heading in headings, (model.__name__, heading)
    for name in docs.builtin_effects():
        assert f"### `[effects.{name}]`" in headings
    assert page.index("## Top-level keys") < page.index("## `[membrane]`") < page.index("## `[effects.<name>]`") \
        < page.index("## `[[obstacles]]`") < page.index("## `[time]`") < page.index("## `[solver]`") \
        < page.index("## `[output]`") < page.index("## `[filaments]`")


def test_every_field_has_a_description(docs):
    missing = [f"{model.__name__}.{name}" for model in all_models(docs)
               for name, field in model.model_fields.items() if not (field.description or "").strip()]
    assert not missing, f"fields without Field(description=...): {missing}"


def test_every_field_is_listed_with_its_default_and_meaning(docs, page):
    rows = tables(page)
    documented = sections(docs)
    for model in all_models(docs):
        if model in (InitialShape, Motion):
            continue  # per variant, below
        for heading in documented[model]:
            table = rows[heading]
            assert list(table) == list(model.model_fields), heading
            for name, field in model.model_fields.items():
                kind, default, meaning = table[name]
                assert kind, (heading, name)
                assert _plain(meaning) == _plain(field.description), (heading, name)
                shown = _toml(default)
                if field.is_required():
                    assert shown == "required", (heading, name)
                elif field.default is None:
                    assert shown == "unset", (heading, name)
                elif isinstance(field.default, Effects):
                    assert shown == "none" and not field.default, (heading, name)
                elif shown != "all defaults":
                    assert shown == _plain_value(field.default), (heading, name, default)


# a valid table of each variant, with every key it requires and none of its defaults
VARIANTS = {
    InitialShape: {"flat": {"shape": "flat", "L2": 400.0},
                   "hairpin": {"shape": "hairpin", "flat": 150.0, "turn": 300.0}},
    Motion: {"fixed": {}, "piecewise_velocity": {"kind": "piecewise_velocity", "times": [0.0, 1.0],
                                                 "velocities": [[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]}},
}


@pytest.mark.parametrize("model", list(VARIANTS), ids=lambda m: m.__name__)
def test_every_variant_lists_its_keys_and_what_is_required(docs, page, model):
    rows = tables(page)
    headings = sections(docs)[model]
    assert set(VARIANTS[model]) == set(model.KEYS)
    assert {k for keys in model.KEYS.values() for k in keys} == set(model.model_fields)
    for heading, value in zip(headings, model.KEYS):
        table, example = rows[heading], VARIANTS[model][value]
        assert list(table) == list(model.KEYS[value]), heading
        for name in model.KEYS[value]:
            kind, default, meaning = table[name]
            assert _plain(meaning) == _plain(model.model_fields[name].description), (heading, name)
            rest = {k: v for k, v in example.items() if k != name}
            if default == "required":
                assert name in example, (heading, name)
                with pytest.raises(SceneError):
                    model.from_dict(rest)
            else:
                assert name not in example or example[name] == _toml(default), (heading, name)
                assert _plain_value(getattr(model.from_dict(rest), name)) == _toml(default), (heading, name)


def test_types_are_spelled_out(page):
    rows = tables(page)
    assert rows["## `[membrane]`"]["rule"][0] == "one of " + ", ".join(f'"{r}"' for r in RULES)
    assert rows["## Top-level keys"]["dtype"][0] == "one of " + ", ".join(f'"{d}"' for d in DTYPES)
    assert rows["## `[membrane]`"]["n1"][0] == "integer >= 3"
    assert rows["## `[membrane]`"]["x_max"][0] == "number > 0"
    assert rows["## `[membrane]`"]["q"][0] == "integer >= 1"
    assert rows["## `[[obstacles]]`"]["position"][0] == "list of 3 numbers"
    assert rows["## `[[obstacles]]`"]["tethered"][0] == "true/false"


def test_the_minimal_scene_is_included_verbatim(page):
    example = (ROOT / "experiments" / "scenes" / "minimal.toml").read_text(encoding="utf-8")
    assert f"```toml\n{example.rstrip()}\n```" in page
    Scene.from_toml(ROOT / "experiments" / "scenes" / "minimal.toml")
