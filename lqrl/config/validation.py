"""Validation with one line of text: what failed, where, and what is allowed."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, ValidationError

from lqrl.config.schema import Config
from lqrl.errors import InputError, shorten

__all__ = ["format_validation_error", "validated"]


def _fields_at(loc: tuple[int | str, ...]) -> list[str]:
    """The field names of the section at `loc` (a path into `Config`)."""
    model: type[BaseModel] = Config
    for part in loc:
        annotation = model.model_fields[str(part)].annotation
        model = next(a for a in (annotation, *getattr(annotation, "__args__", ())) if _is_model(a))
    return list(model.model_fields)


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def format_validation_error(err: ValidationError) -> str:
    """One line: each failing field's dotted path and what is allowed, joined by '; '."""
    parts = []
    for item in err.errors():
        path = ".".join(str(p) for p in item["loc"])
        if item["type"] == "extra_forbidden":
            allowed = ", ".join(_fields_at(item["loc"][:-1]))
            parts.append(f"{path}: unknown field (allowed: {allowed})")
            continue
        message = item["msg"].removeprefix("Value error, ")
        given = item.get("input")
        shown = (
            "" if isinstance(given, dict) else f" (got {shorten(json.dumps(given, default=str))})"
        )
        parts.append(f"{path}: {message}{shown}" if path else f"{message}")
    return "; ".join(parts)


def validated(data: Mapping[str, Any], source: str) -> Config:
    """`Config` of plain data; a refusal is an `InputError` '<source>: <one line>'."""
    try:
        return Config.model_validate(dict(data))
    except ValidationError as err:
        raise InputError(f"{source}: {format_validation_error(err)}") from None
