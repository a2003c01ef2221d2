"""Validated, frozen configuration models (pydantic v2) and the one error they raise.

Every table of a scene is a :class:`Config`: a frozen pydantic model that refuses
unknown keys (with a did-you-mean hint), bools where numbers belong, floats where
integers belong, NaN and infinity.  A :class:`pydantic.ValidationError` is turned into
a :class:`SceneError` whose ``path`` is the dotted field path
(``effects.tether.f_max``, ``obstacles[2].position[1]``) and whose ``reason`` says
what is wrong in words; :mod:`torchmembrane.simulation.toml_lines` adds the file and
the line.

The field types, for models of effects defined anywhere (units are the field's own):

    Number      a finite real number (an int is accepted, a bool is not)
    Positive    a Number > 0;  NonNegative: >= 0
    Integer     an int (not a bool, not 9.0);  Count: an Integer >= 1
    Flag        true or false
    Vector3     a list of three Numbers
    choice(*options)  one of the given strings
"""
from __future__ import annotations

import difflib
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, Strict, ValidationError, model_validator
from pydantic_core import PydanticCustomError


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
        return SceneError(join_path(prefix, self.path), self.reason, file=self.file, line=self.line)

    def located(self, file: str, line: int | None) -> "SceneError":
        return SceneError(self.path, self.reason, file=file, line=line)


def join_path(prefix: str, key: str) -> str:
    """``join_path("effects", "tether") == "effects.tether"``; indices attach without a dot."""
    if not prefix:
        return key
    if not key:
        return prefix
    return prefix + key if key.startswith("[") else f"{prefix}.{key}"


# ---------------------------------------------------------------------- field types
def _three(value: tuple) -> tuple:
    if len(value) != 3:
        raise PydanticCustomError("vector_length", "{reason}", {"reason": f"must have 3 entries, got {len(value)}"})
    return value


Number = Annotated[float, Strict()]
Positive = Annotated[float, Strict(), Field(gt=0)]
NonNegative = Annotated[float, Strict(), Field(ge=0)]
Integer = Annotated[int, Strict()]
Count = Annotated[int, Strict(), Field(ge=1)]
Flag = Annotated[bool, Strict()]
Vector3 = Annotated[tuple[Number, ...], AfterValidator(_three)]


def _non_zero(value: tuple) -> tuple:
    if not any(value):
        raise PydanticCustomError("zero_vector", "{reason}", {"reason": "must be a non-zero vector, got [0, 0, 0]"})
    return value


#: a direction: three numbers, not all zero (normalised where it is used)
Direction = Annotated[tuple[Number, ...], AfterValidator(_three), AfterValidator(_non_zero)]


def choice(*options: str):
    """A string field that must be one of ``options``."""
    listed = ", ".join(map(repr, options))

    def check(value: str) -> str:
        if value not in options:
            raise PydanticCustomError("choice", "{reason}", {"reason": f"must be one of {listed}, got {value!r}"})
        return value

    check.options = tuple(options)  # for the generated docs (scripts/scene_docs.py)
    return Annotated[str, Strict(), AfterValidator(check)]


def unknown_key(key: str, allowed, what: str = "") -> PydanticCustomError:
    """The error for an unknown key, with the closest allowed key as a hint; its path ends in ``key``."""
    hint = difflib.get_close_matches(str(key), list(allowed), n=1)
    did = f"did you mean {hint[0]!r}? " if hint else ""
    return PydanticCustomError("unknown_key", "unknown key{what}; {did}expected one of {allowed}",
                               {"key": str(key), "what": what, "did": did, "allowed": ", ".join(sorted(allowed))})


def field_error(key: str, reason: str) -> PydanticCustomError:
    """An error of a model-level check that belongs to the field ``key`` (its path ends in it)."""
    return PydanticCustomError("field", "{reason}", {"key": key, "reason": reason})


class Config(BaseModel):
    """Base of every scene table: frozen, unknown keys refused with a hint, no NaN or infinity."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            allowed = cls.allowed_keys(data)
            for key in data:
                if key not in allowed:
                    raise unknown_key(key, allowed, cls.key_context(data))
        return data

    @classmethod
    def allowed_keys(cls, data: dict) -> tuple[str, ...]:
        """The keys a table may hold (all fields; a model with variants narrows it)."""
        return tuple(cls.model_fields)

    @classmethod
    def key_context(cls, data: dict) -> str:
        """Words after "unknown key" that say which variant the keys were checked against."""
        return ""

    @classmethod
    def from_dict(cls, table: Any):
        """A validated model from a dict; raises SceneError naming the field."""
        try:
            return cls.model_validate(table)
        except ValidationError as err:
            raise scene_error(err) from None

    def to_dict(self) -> dict:
        """A JSON-compatible dict that :meth:`from_dict` reads back to an equal model (None fields left out)."""
        return self.model_dump(mode="json", exclude_none=True)


# ---------------------------------------------------------------------- error translation
def _show(value) -> str:
    return f"{type(value).__name__} {value!r}"


def _path(loc: tuple) -> str:
    out = ""
    for part in loc:
        out = join_path(out, f"[{part}]" if isinstance(part, int) else str(part))
    return out


_TYPES = {"float_type": "a number", "int_type": "an integer", "string_type": "a string", "tuple_type": "a list",
          "list_type": "a list"}
_BOUNDS = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}


def _reason(error: dict) -> str:
    kind, value, ctx = error["type"], error.get("input"), error.get("ctx") or {}
    if kind in ("tuple_type", "list_type") and isinstance(value, dict) and error["loc"]:
        return f"must be a list of tables ([[{error['loc'][-1]}]]), got a table"
    if kind in ("dict_type", "model_type", "model_attributes_type"):
        return f"must be a table, got {type(value).__name__}"
    if kind == "bool_type":
        return f"must be true or false, got {_show(value)}"
    if kind in _TYPES:
        return f"must be {_TYPES[kind]}, got {_show(value)}"
    if kind == "missing":
        return "is required but missing"
    if kind == "finite_number":
        return f"must be finite, got {value}"
    if kind in _BOUNDS:
        limit = next(iter(ctx.values()))
        shown = f"{value:g}" if isinstance(value, float) else f"{value}"
        return f"must be {_BOUNDS[kind]} {limit:g}, got {shown}"
    message = error["msg"]
    return message[len("Value error, "):] if message.startswith("Value error, ") else message


def scene_error(err: ValidationError) -> SceneError:
    """The first error of a pydantic ValidationError as a SceneError (path and reason)."""
    first = err.errors(include_url=False)[0]
    loc = tuple(first["loc"])
    key = (first.get("ctx") or {}).get("key")
    if key is not None:
        loc = loc + (key,)
    return SceneError(_path(loc), _reason(first))
