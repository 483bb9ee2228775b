"""Every key of the config, read from the pydantic schema: what `lqrl config keys` prints and
what `--set` checks a key against (with a "did you mean" for a near miss).

A key is a dotted path (`train.lr`); a section (a model such as `train.mismatch`, also one
that may be null) is a key too, its fields the keys below it.
"""

from __future__ import annotations

import difflib
import json
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from enum import Enum
from typing import Any

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from lqrl.config.schema import Config

__all__ = ["Key", "close_keys", "config_keys", "known_key"]


@dataclass(frozen=True)
class Key:
    """One config key: its dotted `path`, its type in words, its default as JSON text, its
    one-line doc (the field's description) and whether it is a section."""

    path: str
    type: str
    default: str
    doc: str
    section: bool


def _model(annotation: Any) -> type[BaseModel] | None:
    """The model an annotation holds (also inside `X | None`), else None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            found = _model(arg)
            if found is not None:
                return found
    return None


def _type_text(annotation: Any) -> str:
    """A short name of a field's type: float, int, bool, str, a choice, pair, list, map."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _type_text(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        parts = [_type_text(a) for a in typing.get_args(annotation) if a is not type(None)]
        nullable = type(None) in typing.get_args(annotation)
        return " | ".join(dict.fromkeys(parts)) + (" | null" if nullable else "")
    if origin is typing.Literal:
        return "|".join(str(a) for a in typing.get_args(annotation))
    if origin is tuple:
        args = typing.get_args(annotation)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"[{_type_text(args[0])}, ...]"
        return "[" + ", ".join(_type_text(a) for a in args) + "]"
    if origin in (list, dict):
        inner = ", ".join(_type_text(a) for a in typing.get_args(annotation))
        return f"{origin.__name__}[{inner}]"
    if isinstance(annotation, type) and issubclass(annotation, Enum):
        return "|".join(str(m.value) for m in annotation)
    if isinstance(annotation, type):
        if issubclass(annotation, BaseModel):
            return "section"
        # StrictFloat and friends are Annotated aliases; a plain type prints its name.
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def _default_text(value: Any) -> str:
    if value is PydanticUndefined:
        return "(required)"
    if isinstance(value, BaseModel):
        return "{...}"
    if isinstance(value, Enum):
        value = value.value
    return json.dumps(value if not isinstance(value, tuple) else list(value))


def _walk(model: type[BaseModel], prefix: str) -> Iterator[Key]:
    for name, field in model.model_fields.items():
        path = f"{prefix}{name}"
        doc = (field.description or "").strip().splitlines()[0] if field.description else ""
        inner = _model(field.annotation)
        default = field.get_default(call_default_factory=True)
        if inner is not None:
            if not doc:
                doc = (inner.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
            shown = "null" if default is None else "{...}"
            yield Key(path, "section", shown, doc, True)
            yield from _walk(inner, path + ".")
        else:
            yield Key(path, _type_text(field.annotation), _default_text(default), doc, False)


def config_keys() -> list[Key]:
    """Every key of `Config`, sections before their fields, in schema order."""
    return list(_walk(Config, ""))


def known_key(path: str) -> bool:
    """Whether `path` is a key, or lies inside a field that holds a mapping (`scenario.mixture`)."""
    keys = {k.path: k for k in config_keys()}
    if path in keys:
        return True
    return any(
        path.startswith(k.path + ".") and not k.section and k.type.startswith("dict")
        for k in keys.values()
    )


def close_keys(path: str, n: int = 3) -> list[str]:
    """The keys nearest `path` (difflib), best first: the full path, then its last part."""
    paths = [k.path for k in config_keys()]
    found = difflib.get_close_matches(path, paths, n=n, cutoff=0.6)
    if not found:
        leaf = path.rsplit(".", 1)[-1]
        found = [p for p in paths if p.rsplit(".", 1)[-1] == leaf][:n]
    return found
