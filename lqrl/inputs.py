"""The one reader of every file lqrl takes from outside: configs, sweep specs, manifests, lead
CSVs and logs, population.csv, agent.pt and agent.npy, a baseline's model.zip, obs_norm.json,
baseline.json.

Whatever a file holds, reading it is bounded before anything is built from it:

- only a regular file is read: a FIFO, a device (/dev/zero), a socket or a folder is refused
  without being read (opened non-blocking, checked with fstat on the open descriptor);
- at most a stated number of bytes is read (`read_bytes`), and of a zip archive at most a stated
  number of members, each at most a stated size once uncompressed, together at most a stated
  total (`ZipView`): a zip bomb is refused from its directory, before it is inflated, and a
  member whose directory entry lies is cut off at its bound while it inflates;
- JSON is nested at most `MAX_DEPTH` levels and names each key of an object once
  (`parse_json`): a repeated key is refused, not silently resolved to its last value;
- the data is validated against a pydantic schema (`validate`) before anything is built from
  it, so a wrong field is one line naming it and what is allowed.

Every refusal is an `InputError` of one line that names the file. Nothing read here is ever
imported, unpickled or executed: pickles are read by torch with weights_only=True only, and a
field that names a module or class is never resolved.
"""

from __future__ import annotations

import io
import json
import os
import stat
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from lqrl.errors import InputError, shorten

__all__ = [
    "MAX_DEPTH",
    "NOT_JSON",
    "ZipView",
    "format_validation_error",
    "parse_json",
    "parse_json_value",
    "read_bytes",
    "read_csv",
    "read_json",
    "read_text",
    "validate",
]

MAX_DEPTH = 32
"""The deepest nesting of lists and objects a JSON input may have (a config is 4 deep)."""

Model = TypeVar("Model", bound=BaseModel)


def _label(path: str | Path) -> str:
    return shorten(str(path))


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a named pipe (FIFO)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "a special file"


def read_bytes(path: str | Path, what: str, limit: int) -> bytes:
    """The bytes of the regular file `path`, at most `limit` of them; `what` names the file's
    role in messages ("config", "lead-profile CSV"). A missing path, anything but a regular
    file, an unreadable or larger file is an `InputError`."""
    label = _label(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise InputError(f"{label}: no such {what}") from None
    except OSError as err:
        raise InputError(f"{label}: cannot read {what} ({err.strerror or err})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise InputError(f"{label}: is {_kind(info.st_mode)}, not a regular file ({what})")
        if info.st_size > limit:
            raise InputError(_too_large(label, what, info.st_size, limit))
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as err:
        raise InputError(f"{label}: cannot read {what} ({err.strerror or err})") from None
    finally:
        os.close(fd)
    if size > limit:  # it grew while read
        raise InputError(_too_large(label, what, size, limit))
    return b"".join(chunks)


def _too_large(label: str, what: str, size: int, limit: int) -> str:
    shown = f"{size:,} bytes" if size < 10**15 else f"{size:.3g} bytes"
    return f"{label}: {shown}, more than the {limit:,} a {what} may have"


def read_text(path: str | Path, what: str, limit: int) -> str:
    """`read_bytes` decoded as UTF-8 (a leading byte-order mark dropped)."""
    data = read_bytes(path, what, limit)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{_label(path)}: not UTF-8 text; a {what} is text") from None


NOT_JSON = object()
"""What `parse_json_value` returns for text that is not JSON."""


class _Duplicate(Exception):
    pass


def _unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _Duplicate(key)
        out[key] = value
    return out


def _depth(value: Any) -> int:
    """The nesting depth of parsed JSON (a scalar is 0), without recursion."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, dict):
            children: Any = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        deepest = max(deepest, level + 1)
        if deepest > MAX_DEPTH:
            return deepest
        stack.extend((child, level + 1) for child in children)
    return deepest


_TOO_DEEP = "{where}: JSON nested too deeply (more than {depth} levels of lists and objects)"


def _decode(text: str | bytes, where: str) -> Any:
    """Strict JSON: json.JSONDecodeError where it is not JSON, `InputError` where it nests too
    deep or repeats a key."""
    try:
        value = json.loads(text, object_pairs_hook=_unique)
    except _Duplicate as dup:
        raise InputError(
            f"{where}: the key {shorten(json.dumps(dup.args[0]))} is given twice in one object; "
            "give each key once"
        ) from None
    except RecursionError:
        raise InputError(_TOO_DEEP.format(where=where, depth=MAX_DEPTH)) from None
    if _depth(value) > MAX_DEPTH:
        raise InputError(_TOO_DEEP.format(where=where, depth=MAX_DEPTH))
    return value


def parse_json(text: str | bytes, where: str) -> Any:
    """The JSON value of `text` (`_decode`); text that is not JSON is an `InputError` naming the
    line and what is wrong; `where` starts each message."""
    try:
        return _decode(text, where)
    except InputError:
        raise
    except UnicodeDecodeError:
        raise InputError(f"{where}: not UTF-8 text; JSON is text") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{where}: invalid JSON at line {err.lineno}: {err.msg}") from None
    except ValueError as err:  # an integer of more digits than Python converts
        raise InputError(f"{where}: invalid JSON ({shorten(str(err))})") from None


def parse_json_value(text: str, where: str) -> Any:
    """The JSON value of `text`, or `NOT_JSON` where it is not JSON at all (the command line's
    `--set a=plain` takes such text as a string); too deep or a repeated key is refused."""
    try:
        return _decode(text, where)
    except InputError:
        raise
    except ValueError:
        return NOT_JSON


def read_json(path: str | Path, what: str, limit: int, schema: type[Model] | None = None) -> Any:
    """The JSON in the file `path` (`read_text`, `parse_json`), validated by `schema` when given
    (then the model is returned)."""
    label = _label(path)
    data = parse_json(read_text(path, what, limit), label)
    return data if schema is None else validate(schema, data, label)


def validate(schema: type[Model], data: Any, where: str) -> Model:
    """`schema` of `data`; a refusal is an `InputError` '<where>: <field>: <what is allowed>'."""
    try:
        return schema.model_validate(data)
    except ValidationError as err:
        raise InputError(f"{where}: {format_validation_error(err, schema)}") from None
    except RecursionError:
        raise InputError(f"{where}: nested too deeply") from None


def read_csv(path: str | Path, what: str, limit: int) -> Any:
    """The CSV file `path` as a pandas DataFrame of strings (nothing converted, no NaN for an
    empty cell), read through `read_text`; a file pandas cannot parse is an `InputError`."""
    import pandas as pd

    text = read_text(path, what, limit)
    try:
        return pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as err:
        raise InputError(f"{_label(path)}: cannot read as CSV ({shorten(str(err))})") from None


class ZipView:
    """The members of a zip archive held in memory (`data`, at most the bytes the caller read
    through `read_bytes`), each read only within its bounds.

    The directory is checked before any member is inflated: at most `max_members` members,
    each name once, each at most `member_limit` bytes uncompressed and all together at most
    `total_limit`; `read` inflates one member and stops at its bound whatever its directory
    entry claimed."""

    def __init__(
        self,
        data: bytes,
        label: str,
        what: str,
        *,
        max_members: int,
        member_limit: int,
        total_limit: int,
    ) -> None:
        self.label, self.what, self.member_limit = label, what, member_limit
        entries = _entries_claimed(data)
        if entries is None:
            raise InputError(f"{label}: not a readable {what} (not a zip archive)")
        if entries > max_members:
            raise InputError(
                f"{label}: {entries:,} members, more than the {max_members:,} a {what} may have"
            )
        try:
            self.archive = zipfile.ZipFile(io.BytesIO(data))
            infos = self.archive.infolist()
        except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError) as err:
            raise InputError(f"{label}: not a readable zip archive ({err})") from None
        names = [info.filename for info in infos]
        if len(infos) > max_members:
            raise InputError(
                f"{label}: {len(infos):,} members, more than the {max_members:,} a {what} may have"
            )
        if len(set(names)) != len(names):
            repeated = next(n for n in names if names.count(n) > 1)
            raise InputError(f"{label}: the member {shorten(repeated)} is in it twice")
        for info in infos:
            if info.file_size > member_limit:
                raise InputError(
                    f"{label}: the member {shorten(info.filename)} inflates to "
                    f"{info.file_size:,} bytes, more than the {member_limit:,} one may have"
                )
        total = sum(info.file_size for info in infos)
        if total > total_limit:
            raise InputError(
                f"{label}: its members inflate to {total:,} bytes, more than the "
                f"{total_limit:,} a {what} may have"
            )
        self.infos = {info.filename: info for info in infos}

    def read(self, name: str, limit: int | None = None) -> bytes:
        """Member `name` inflated, at most `limit` (default: the member bound) bytes."""
        bound = self.member_limit if limit is None else min(limit, self.member_limit)
        info = self.infos.get(name)
        if info is None:
            raise InputError(f"{self.label}: no member {name!r}; not a {self.what}")
        if info.file_size > bound:
            raise InputError(
                f"{self.label}: the member {name} inflates to {info.file_size:,} bytes, more "
                f"than the {bound:,} it may have"
            )
        try:
            with self.archive.open(info) as member:
                data = member.read(bound + 1)
        except (zipfile.BadZipFile, NotImplementedError, ValueError, OSError, EOFError) as err:
            raise InputError(f"{self.label}: the member {name} is damaged ({err})") from None
        if len(data) > bound:
            raise InputError(
                f"{self.label}: the member {name} inflates past {bound:,} bytes, more than "
                "its directory says"
            )
        return data


_END = b"PK\x05\x06"
_END_64 = b"PK\x06\x06"


def _entries_claimed(data: bytes) -> int | None:
    """The member count the archive's end record claims (None: no end record), read before
    Python's zipfile builds an object per member of a directory that may be huge."""
    at = data.rfind(_END, max(0, len(data) - 22 - 65_535))
    if at < 0 or len(data) < at + 22:
        return None
    entries = int.from_bytes(data[at + 10 : at + 12], "little")
    if entries == 0xFFFF:
        start = data.rfind(_END_64, max(0, at - 4096), at)
        if start < 0 or len(data) < start + 40:
            return None
        entries = int.from_bytes(data[start + 32 : start + 40], "little")
    return entries


def _models_at(annotation: Any) -> Iterator[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        yield annotation
    for arg in getattr(annotation, "__args__", ()) or ():
        yield from _models_at(arg)


def _fields_at(model: type[BaseModel], loc: tuple[int | str, ...]) -> list[str] | None:
    """The field names of the model at `loc` (a path into `model`: fields, dict keys, list
    indices, union members by class name), or None where the path leads to no one model."""
    candidates = [model]
    for part in loc:
        fields = [m.model_fields[str(part)] for m in candidates if str(part) in m.model_fields]
        named = [m for m in candidates if m.__name__ == part]
        if fields:
            candidates = list(_models_at(fields[0].annotation))
        elif named:
            candidates = named
        # Otherwise a dict key, a list index or a union tag: the models stay the ones below.
        if not candidates:
            return None
    return list(candidates[0].model_fields) if len(candidates) == 1 else None


def _shown(value: Any) -> str:
    return shorten(json.dumps(value, default=str))


def format_validation_error(err: ValidationError, model: type[BaseModel]) -> str:
    """One line: each failing field's dotted path in `model` and what is allowed, joined by
    '; '."""
    parts = []
    for item in err.errors():
        loc = item["loc"]
        path = ".".join(str(p) for p in loc)
        if item["type"] == "extra_forbidden":
            allowed = _fields_at(model, loc[:-1])
            shown = f" (allowed: {', '.join(allowed)})" if allowed else ""
            parts.append(f"{path}: unknown field{shown}")
            continue
        message = item["msg"].removeprefix("Value error, ")
        given = item.get("input")
        shown = "" if isinstance(given, Mapping) else f" (got {_shown(given)})"
        parts.append(f"{path}: {message}{shown}" if path else f"{message}")
    return "; ".join(parts)
