"""What a sweep varies: ``--vary KEY=V1,V2,...`` read, and each value checked against the scene.

KEY is a dotted scene key as the scene errors spell it (``effects.bending.mu_bend``,
``time.t_end``, ``seed``, ``obstacles[0].position``).  Every table on the way to the key must
be in the scene (after its defaults are filled in): a sweep changes values, it does not
switch on effects or add sections.  The key itself is checked by the scene's own validation,
so an unknown one is refused with the same did-you-mean hint as in a scene file.

Values are TOML values (``60``, ``0.2``, ``1e-3``, ``true``, ``"newton"``, ``[0.0, 0.0, 20.0]``)
separated by commas outside brackets and quotes; a bare word (``newton``) is read as a string.
All functions here are pure: they read strings and dicts and return new ones.
"""
from __future__ import annotations

import copy
import re
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from ..config import SceneError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

_PART = r"[A-Za-z_][\w-]*(?:\[\d+\])*"
_KEY = re.compile(rf"^{_PART}(?:\.{_PART})*$")
_BARE = re.compile(r"^[A-Za-z_][\w.-]*$")


class SweepError(ValueError):
    """A sweep that cannot run as asked (bad key, value, scheduler or output folder): exit 2, nothing started."""


class Vary(BaseModel):
    """One varied key and its values, in the order given (the order of the runs and of the figure's axes)."""

    model_config = ConfigDict(frozen=True)

    key: Annotated[str, StringConstraints(pattern=_KEY.pattern)]
    values: tuple[Any, ...] = Field(min_length=1)


def split_values(text: str) -> list[str]:
    """``"1,[2, 3],'a,b'"`` -> ``["1", "[2, 3]", "'a,b'"]``: the commas outside brackets and quotes."""
    items, depth, quote, start = [], 0, None, 0
    for i, c in enumerate(text):
        if quote:
            quote = None if c == quote else quote
        elif c in "\"'":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        elif c == "," and depth == 0:
            items.append(text[start:i].strip())
            start = i + 1
    items.append(text[start:].strip())
    return items


def parse_value(text: str) -> Any:
    """One value as TOML reads it (``"0.2"`` -> 0.2, ``"true"`` -> True); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if _BARE.match(text):
            return text
        raise SweepError(f"{text!r} is not a TOML value (a number, true/false, a quoted string or a list)") from None


def parse_vary(spec: str) -> Vary:
    """``"effects.bending.mu_bend=60,82"`` -> Vary(key="effects.bending.mu_bend", values=(60, 82))."""
    key, sep, values = spec.partition("=")
    key = key.strip()
    if not sep or not values.strip():
        raise SweepError(f"--vary {spec!r}: expected KEY=V1,V2,... (for example effects.bending.mu_bend=60,82)")
    if not _KEY.match(key):
        raise SweepError(f"--vary {spec!r}: {key!r} is not a dotted scene key (for example time.t_end, "
                         "obstacles[0].position)")
    texts = split_values(values)
    if any(not t for t in texts):
        raise SweepError(f"--vary {spec!r}: an empty value (two commas in a row, or one at the end)")
    try:
        parsed = tuple(parse_value(t) for t in texts)
    except SweepError as err:
        raise SweepError(f"--vary {key}: {err}") from None
    if len({repr(v) for v in parsed}) != len(parsed):
        raise SweepError(f"--vary {key}: a value is given twice ({values})")
    return Vary(key=key, values=parsed)


def key_path(key: str) -> list[str | int]:
    """``"obstacles[0].position"`` -> ``["obstacles", 0, "position"]``."""
    path: list[str | int] = []
    for part in key.split("."):
        name, *indices = re.split(r"\[", part)
        path.append(name)
        path.extend(int(i.rstrip("]")) for i in indices)
    return path


def _shown(path: list[str | int]) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else (f".{p}" if i else p) for i, p in enumerate(path))


def with_value(data: dict, key: str, value: Any) -> dict:
    """A copy of the scene dict ``data`` with ``key`` set to ``value`` (raises SweepError naming the key).

    Every table and list on the way must exist in ``data``; the last part may be new (the
    scene validation then says whether such a field exists).
    """
    path = key_path(key)
    out = copy.deepcopy(data)
    node: Any = out
    for depth, part in enumerate(path[:-1]):
        here = _shown(path[:depth + 1])
        if isinstance(part, int):
            if not isinstance(node, list) or part >= len(node):
                size = len(node) if isinstance(node, list) else 0
                raise SweepError(f"--vary {key}: the scene has no {here} (the list has {size} entries)")
        elif not isinstance(node, dict) or part not in node:
            have = ", ".join(sorted(node)) if isinstance(node, dict) else "none"
            raise SweepError(f"--vary {key}: the scene has no {here} (a sweep varies values, it does not add "
                             f"sections); there: {have}")
        node = node[part]
    last = path[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise SweepError(f"--vary {key}: the scene has no {key}")
        node[last] = value
        return out
    if not isinstance(node, dict):
        raise SweepError(f"--vary {key}: {_shown(path[:-1])} is not a table")
    if isinstance(node.get(last), dict):
        raise SweepError(f"--vary {key}: is a table; vary one of its keys ({', '.join(sorted(node[last]))})")
    node[last] = value
    return out


def describe_error(assignment: dict[str, Any], err: SceneError) -> SweepError:
    """A scene error of one combination, naming the varied keys and values that led to it."""
    if not assignment:  # the base scene itself
        return SweepError(str(err))
    values = " ".join(f"{k}={v!r}" for k, v in assignment.items())
    return SweepError(f"--vary {values}: {err}")
