"""Config dataclasses to and from JSON (a checkpoint's or a weights file's metadata)."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from crfstereo.errors import InputError

__all__ = ["JSONConfig"]

Config = TypeVar("Config")


class JSONConfig:
    """``to_dict`` / ``from_dict`` of a config dataclass (mixed into it)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls: type[Config], values: dict[str, Any]) -> Config:
        """Inverse of :meth:`to_dict` (lists become tuples); unknown keys are an error."""
        known = {item.name for item in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise InputError(
                f"expected {cls.__name__} fields, got unknown {unknown}; fix by removing them "
                f"(valid: {', '.join(sorted(known))})"
            )
        converted = {
            key: tuple(value) if isinstance(value, list) else value for key, value in values.items()
        }
        return cls(**converted)
