"""Validation with one line of text: what failed, where, and what is allowed."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import ValidationError

from lqrl.config.schema import Config
from lqrl.errors import InputError
from lqrl.inputs import format_validation_error as _format

__all__ = ["format_validation_error", "validated"]


def format_validation_error(err: ValidationError) -> str:
    """One line of a config's refusal: each failing field's dotted path and what is allowed."""
    return _format(err, Config)


def validated(data: Mapping[str, Any], source: str) -> Config:
    """`Config` of plain data; a refusal is an `InputError` '<source>: <one line>'."""
    try:
        return Config.model_validate(dict(data))
    except ValidationError as err:
        raise InputError(f"{source}: {format_validation_error(err)}") from None
