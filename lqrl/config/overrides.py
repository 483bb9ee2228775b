"""The `--set section.field=value` language of the command line.

A value is parsed as JSON (numbers, booleans, null, lists, objects, quoted strings) and taken as
a plain string when it is not JSON, so `--set scenario.name=hard-brake` needs no quotes; JSON
that repeats a key or nests too deeply is refused (`lqrl.inputs.parse_json`), never taken as
text. Library code
never speaks this language: it changes configs with `lqrl.config.update_config`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from lqrl.config.keys import close_keys, config_keys, known_key
from lqrl.config.schema import Config
from lqrl.config.validation import validated
from lqrl.errors import InputError, shorten
from lqrl.inputs import NOT_JSON, parse_json_value

__all__ = ["apply_overrides"]


def _prefixes(key: str) -> list[str]:
    parts = key.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _parse(item: str) -> tuple[list[str], Any]:
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise InputError(
            f"--set {item!r}: expected section.field=value, e.g. --set train.lr=0.1 "
            "(every key: lqrl config keys)"
        )
    # A field used as a section is refused below, naming the field.
    leaves = {k.path for k in config_keys() if not k.section}
    if not known_key(key) and not any(p in leaves for p in _prefixes(key)):
        near = close_keys(key)
        hint = f"did you mean {' or '.join(near)}?" if near else "no key is near it;"
        raise InputError(f"--set {shorten(key)}: unknown key; {hint} (every key: lqrl config keys)")
    value = parse_json_value(raw, f"--set {shorten(key)}")
    return key.split("."), raw if value is NOT_JSON else value


def apply_overrides(config: Config, overrides: Iterable[str]) -> Config:
    """`config` with each `a.b=value` applied in order, validated once at the end; an unknown
    section, a field used as a section or a value out of range is one line naming it."""
    data = config.model_dump()
    for item in overrides:
        path, value = _parse(item)
        *parents, leaf = path
        node = data
        for depth, part in enumerate(parents):
            named = ".".join(parents[: depth + 1])
            if part not in node:
                raise InputError(f"--set {'.'.join(path)}: unknown field {named}")
            child = node[part]
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise InputError(f"--set {'.'.join(path)}: {named} is not a section")
            node = child
        node[leaf] = value
    return validated(data, "--set")
