"""How many threads torch's CPU operators use: one, unless asked otherwise.

lqrl's tensors are small (a batch of a few thousand states of 3 to 8 numbers, a circuit of a few
qubits), so torch's intra-op threads cost more in hand-over than they save in work. Measured on
two shared vCPUs (issue 26): `lqrl verify` took 41.5 s on torch's default two threads and 10.8 s
on one, `lqrl compare` 43 s and 13.6 s, and a batch-4096 circuit forward 14.7 ms and 0.53 ms.
The rule every `lqrl` command follows: `--threads N`, else `LQRL_THREADS` in the environment, else
one thread. Library users call `use_threads` (or the context manager `threads`) once; the results
do not depend on it, only the wall time.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch

from lqrl.errors import InputError

__all__ = ["DEFAULT_THREADS", "ENV_VAR", "resolve_threads", "threads", "use_threads"]

DEFAULT_THREADS = 1
"""Intra-op threads of every lqrl command unless `ENV_VAR` or `--threads` says otherwise."""

ENV_VAR = "LQRL_THREADS"
"""The environment variable that sets the thread count of every lqrl command."""

MAX_THREADS = 1024


def resolve_threads(given: int | None = None) -> int:
    """The thread count of the rule (module docstring): `given` (a --threads value), else
    `ENV_VAR`, else `DEFAULT_THREADS`; a bad `ENV_VAR` is an `InputError`."""
    if given is not None:
        return given
    text = os.environ.get(ENV_VAR, "").strip()
    if not text:
        return DEFAULT_THREADS
    try:
        count = int(text)
    except ValueError:
        count = 0
    if not 1 <= count <= MAX_THREADS:
        raise InputError(f"{ENV_VAR}={text!r}: expected an integer in [1, {MAX_THREADS}]")
    return count


def use_threads(count: int | None = None) -> int:
    """Set torch's intra-op threads by the rule (`resolve_threads`) and return the count set."""
    count = resolve_threads(count)
    torch.set_num_threads(count)
    return count


@contextlib.contextmanager
def threads(count: int | None = None) -> Iterator[int]:
    """`use_threads` for the body of a `with` block; torch's previous setting is put back."""
    before = torch.get_num_threads()
    try:
        yield use_threads(count)
    finally:
        torch.set_num_threads(before)
