"""Writing outputs whole or not at all: a temporary name beside the target, then a rename."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from lqrl.errors import InputError

__all__ = ["atomic_path", "staged_folder", "write_json"]


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it onto `path`, else remove it.

    The temporary name keeps the target's suffix, so writers that pick a format from the
    extension (matplotlib, ffmpeg) still do; being in the same folder makes the rename atomic.
    The writer creates the file itself, so it gets the usual permissions (not mkstemp's 0600).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def staged_folder(out: str | Path) -> Iterator[Path]:
    """Yield an empty staging folder beside the output folder `out`; on success move every file
    written there into `out` (created when missing; each rename atomic), on failure leave `out`
    as it was and remove the staging folder and any parent folders this call created.

    A run's files therefore appear together or not at all. An `out` that is a file, or a folder
    that cannot be written, is an `InputError` naming it.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    created = [p for p in (out, *out.parents) if not p.exists()]
    stage = out.parent / f".{out.name or 'out'}.{uuid.uuid4().hex[:12]}.tmp"
    done = False
    try:
        stage.mkdir(parents=True)
        yield stage
        out.mkdir(parents=True, exist_ok=True)
        for path in sorted(stage.iterdir()):
            os.replace(path, out / path.name)
        done = True
    except OSError as err:
        raise InputError(f"--out {out}: cannot write ({err.strerror or err})") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        if not done:
            for folder in created:  # deepest first; only the empty ones made here
                if folder.is_dir() and not any(folder.iterdir()):
                    folder.rmdir()


def write_json(values: Mapping[str, Any], path: str | Path) -> Path:
    """Write `values` as an indented JSON object to `path` atomically; returns `path`."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(dict(values), indent=2) + "\n", encoding="utf-8")
    return path
