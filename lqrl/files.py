"""Writing outputs whole or not at all: a temporary name beside the target, then a rename."""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path"]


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
