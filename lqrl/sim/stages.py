"""A command's named stages as one tqdm bar on stderr, so a run of several seconds says where
it is (the stage under way) instead of waiting silently."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Protocol

from tqdm import tqdm

__all__ = ["Advance", "stages"]


class Advance(Protocol):
    def __call__(self, name: str) -> None: ...


@contextmanager
def stages(desc: str, names: Sequence[str], progress: bool | None = None) -> Iterator[Advance]:
    """A bar over `names` for the body of a `with` block; the body calls the yielded function
    with each stage's name as it starts (one of `names`, in order), and the block's end
    completes the bar. `progress`: True shows it, False does not, None shows it where stderr
    is a terminal."""
    bar = tqdm(
        total=len(names),
        desc=desc,
        unit="stage",
        disable=None if progress is None else not progress,
        leave=False,
        mininterval=0.0,  # a handful of stages: each one shown as it starts
    )
    started = [False]

    def advance(name: str) -> None:
        bar.set_postfix_str(name, refresh=not started[0])
        if started[0]:
            bar.update()
        started[0] = True

    with bar:
        yield advance
        if started[0]:
            bar.update()
