"""A table of named positive numbers: the format of parts that parse but build nothing yet."""
from __future__ import annotations

from typing import Any

from pydantic import ConfigDict, model_validator

from ..config import Config, field_error


class NumberTable(Config):
    """A table of named positive numbers: the format of a section whose keys are not fixed yet."""

    model_config = ConfigDict(extra="allow", frozen=True)

    @classmethod
    def allowed_keys(cls, data: dict) -> tuple[str, ...]:
        return tuple(data)

    @model_validator(mode="before")
    @classmethod
    def _positive_numbers(cls, data: Any) -> Any:
        if isinstance(data, dict):
            for key, value in data.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise field_error(key, f"must be a number, got {type(value).__name__} {value!r}")
                if value != value or value in (float("inf"), float("-inf")):
                    raise field_error(key, f"must be finite, got {value}")
                if value <= 0:
                    raise field_error(key, f"must be > 0, got {value:g}")
        return data

    def __getitem__(self, key: str) -> float:
        return self.model_extra[key]

    def to_dict(self) -> dict:
        return dict(self.model_extra)

