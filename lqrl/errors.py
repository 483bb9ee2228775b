"""What ends a command in one line instead of a traceback: bad user input (`InputError`), a
fault outside lqrl (`Fault`: a worker killed, a cluster that cannot be reached) and SIGTERM
(`Terminated`); `user_message` says which errors those are and gives their line, wherever they
are caught (the CLI, a worker process, a Ray task); `shorten` bounds how much of an input a
message may echo."""

import signal

__all__ = [
    "Fault",
    "InputError",
    "Terminated",
    "raise_terminated",
    "shorten",
    "signal_name",
    "user_message",
]


class InputError(ValueError):
    """Bad input from the user; its message names what is wrong and what is allowed.

    The CLI turns it into one line on stderr and exit code 2, never a traceback.
    """


class Fault(Exception):
    """A fault outside the input and outside lqrl's code: a worker process that died, a Ray
    cluster that cannot be started or joined. One line on stderr and exit code 2; the files
    are as the interrupt paths leave them (each member at its last checkpoint)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C's KeyboardInterrupt would be, so that it takes the same
    paths (the last complete result kept, a stage removed); the CLI exits 143 on it."""

    def __init__(self) -> None:
        super().__init__("terminated (SIGTERM)")


def raise_terminated(signum: int, frame: object) -> None:
    """A SIGTERM handler: raise `Terminated`."""
    raise Terminated


def user_message(err: BaseException) -> str | None:
    """The one line of an error a user can act on -- bad input, a fault, a path the system will
    not read or write, memory running out -- or None for anything else (a bug, which keeps
    its traceback)."""
    if isinstance(err, InputError | Fault):
        return str(err)
    if isinstance(err, OSError):
        where = f"{err.filename}: " if err.filename else ""
        return f"{where}{err.strerror or err}"
    if isinstance(err, MemoryError):
        return "out of memory"
    return None


def signal_name(code: int | None) -> str:
    """How a process ended, from its exit code (negative: the signal that killed it)."""
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def shorten(text: str, limit: int = 80) -> str:
    """`text` on one line, cut in the middle to at most `limit` characters, so a message never
    repeats a huge or binary input in full."""
    flat = " ".join(repr(text)[1:-1].split()) if not text.isprintable() else " ".join(text.split())
    if len(flat) <= limit:
        return flat
    keep = (limit - 3) // 2
    return f"{flat[:keep]}...{flat[len(flat) - keep :]}"
