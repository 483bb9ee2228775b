"""Tasks in forked worker processes that advance in lockstep: how a population spreads over the
machine's cores (`lqrl.train.train_population`, `workers`).

Each task runs in a child forked from the caller, so it starts with everything the caller built
(nothing is imported again or pickled on the way in) and only its reports and its result cross
back. A task calls `step(key, payload)` wherever the tasks must agree (after each training
episode): the call sends the payload and returns once every running task has reached the same
step and the caller has taken all their payloads (`on_step`). So the tasks stop together, where
one process running them all would:

- Ctrl-C reaches the caller alone (the workers ignore SIGINT). It, or a KeyboardInterrupt raised
  by `on_step`, stops every running task at its next step, where `step` raises
  KeyboardInterrupt in the task for the task's own handling (the trainer writes its members'
  last complete episode and returns), and the caller gets every task's result.
- A task that raises stops the others the same way, and its error is raised in the caller: an
  error a user can act on (`lqrl.errors.user_message`: bad input, a path that cannot be
  written, memory) as an `InputError` of its one line, anything else as a RuntimeError carrying
  the worker's traceback; a worker that dies (killed, out of memory) does the same, as a
  `lqrl.errors.Fault` naming how it ended. A worker whose caller has died stops at its next
  step.
- SIGTERM reaches the caller as Ctrl-C does where a SIGTERM handler is installed (the CLI's):
  the workers ignore it and stop at their next step, and the caller's handler is called once
  they have.

A worker computes on one intra-op thread (`_work`).

Processes, not threads: a population's update is a few thousand small torch ops, and threads
would wait for the GIL at every one; forked processes share nothing and scale with the cores.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import traceback
from collections.abc import Callable, Hashable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any

import torch

from lqrl.errors import Fault, InputError, signal_name, user_message

__all__ = ["Step", "can_fork", "run_in_lockstep", "usable_cpus"]

Step = Callable[[Hashable, Any], None]
"""What a task is given: `step(key, payload)` (module docstring)."""

_GO, _STOP = "go", "stop"


def can_fork() -> bool:
    """Whether this platform forks processes (Linux, macOS; not Windows)."""
    return "fork" in multiprocessing.get_all_start_methods()


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the platform tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def run_in_lockstep(
    tasks: Sequence[Callable[[Step], Any]],
    on_step: Callable[[Hashable, list[Any]], None],
    names: Sequence[str],
) -> list[Any]:
    """Run each task in a forked worker and return their results in task order (module
    docstring). `on_step(key, payloads)` is called in this process once every running task has
    reached step `key`, with their payloads in task order (a task that has returned gives
    none); `names` say whose error a worker's is."""
    context = multiprocessing.get_context("fork")
    workers: list[_Worker] = []
    with _interrupts() as interrupted:
        try:
            for task, name in zip(tasks, names, strict=True):
                mine, theirs = context.Pipe()
                ours = [*(w.conn for w in workers), mine]
                process = context.Process(target=_work, args=(theirs, task, ours), daemon=True)
                process.start()
                theirs.close()
                workers.append(_Worker(process, mine, name))
            _advance(workers, on_step, interrupted)
        except KeyboardInterrupt:
            pass
        finally:
            for worker in workers:
                worker.stop()
    for worker in workers:
        if worker.error is not None:
            raise worker.error
    if any(worker.interrupted for worker in workers):
        interrupted.reraise()
    return [worker.result for worker in workers]


@dataclass
class _Worker:
    """The caller's side of one worker: its process and pipe, whether it waits at a step (and
    with which key and payload), and how it ended."""

    process: BaseProcess
    conn: Connection
    name: str
    running: bool = True
    waiting: bool = False
    key: Hashable = None
    payload: Any = None
    result: Any = None
    error: Exception | None = None
    interrupted: bool = False

    def receive(self) -> None:
        """Take the worker's next message: a step (it now waits) or how it ended."""
        try:
            message = self.conn.recv()
        except (EOFError, OSError):
            self.process.join()
            self.running = False
            self.error = Fault(
                f"the worker training {self.name} died ({signal_name(self.process.exitcode)}); "
                "every member keeps its last checkpoint: continue with --resume"
            )
            return
        kind, *rest = message
        if kind == "step":
            self.waiting, (self.key, self.payload) = True, rest
            return
        self.running = False
        if kind == "done":
            (self.result,) = rest
        elif kind == "interrupted":
            self.interrupted = True
        else:
            user, text = rest
            where = f"the worker training {self.name}"
            self.error = InputError(text) if user else RuntimeError(f"{where}:\n{text}")

    def reply(self, word: str) -> None:
        self.waiting = False
        try:
            self.conn.send(word)
        except OSError:
            pass  # it died; its next receive says so

    def stop(self) -> None:
        """Stop the worker at its next step (or take its end) and wait for it to exit."""
        while self.running:
            if self.waiting:
                self.reply(_STOP)
            self.receive()
        self.process.join()
        self.conn.close()


def _advance(
    workers: list[_Worker],
    on_step: Callable[[Hashable, list[Any]], None],
    interrupted: _Interrupts,
) -> None:
    """Step the workers together until every one has ended or one has failed."""
    while True:
        pending = [w for w in workers if w.running and not w.waiting]
        while pending:
            if interrupted.is_set():
                interrupted.reraise()
            ready = wait([w.conn for w in pending], timeout=0.2)
            for worker in pending:
                if worker.conn in ready:
                    worker.receive()
            pending = [w for w in pending if w.running and not w.waiting]
        if any(w.error is not None or w.interrupted for w in workers):
            return
        arrived = [w for w in workers if w.waiting]
        if not arrived:
            return
        keys = {w.key for w in arrived}
        if len(keys) > 1:
            raise RuntimeError(f"the workers are out of step: at {sorted(map(str, keys))}")
        on_step(arrived[0].key, [w.payload for w in arrived])
        for worker in arrived:
            worker.reply(_GO)


class _Interrupts:
    """Ctrl-C and SIGTERM while the workers run, kept as an event (`is_set`) so that neither
    lands inside a read from a worker's pipe; `reraise` raises what the signal's handler
    raises (KeyboardInterrupt for Ctrl-C)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self.handlers: dict[int, Any] = {}

    def is_set(self) -> bool:
        return self.event.is_set()

    def note(self, signum: int, frame: Any) -> None:
        self.signum = self.signum or signum
        self.event.set()

    def reraise(self) -> None:
        handler = self.handlers.get(self.signum or signal.SIGINT)
        if self.signum == signal.SIGTERM and callable(handler):
            handler(signal.SIGTERM, None)
        raise KeyboardInterrupt


@contextmanager
def _interrupts() -> Iterator[_Interrupts]:
    """Ctrl-C, and SIGTERM where a Python handler takes it, as an event while the block runs
    (in the main thread; elsewhere none arrives)."""
    state = _Interrupts()
    if threading.current_thread() is not threading.main_thread():
        yield state
        return
    state.handlers[signal.SIGINT] = signal.signal(signal.SIGINT, state.note)
    if callable(signal.getsignal(signal.SIGTERM)):
        state.handlers[signal.SIGTERM] = signal.signal(signal.SIGTERM, state.note)
    try:
        yield state
    finally:
        for signum, handler in state.handlers.items():
            signal.signal(signum, handler)


def _work(conn: Connection, task: Callable[[Step], Any], ours: list[Connection]) -> None:
    """A worker's life: run the task, stepping with the caller, and send how it ended. `ours`
    are the caller's ends of the pipes, which the fork copied: closed, so that the caller's
    death closes this worker's pipe."""
    for end in ours:
        end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # OpenMP's threads do not survive a fork: a parallel region would wait for them forever
    # (torch's DataLoader workers do the same). One thread is also the CLI's setting.
    torch.set_num_threads(1)

    def step(key: Hashable, payload: Any) -> None:
        conn.send(("step", key, payload))
        try:
            reply = conn.recv()
        except (EOFError, OSError):
            reply = _STOP  # the caller is gone
        if reply == _STOP:
            raise KeyboardInterrupt

    try:
        message: tuple[Any, ...] = ("done", task(step))
    except KeyboardInterrupt:
        message = ("interrupted",)
    except BaseException as err:
        text = user_message(err)
        if text is None:
            message = ("error", False, traceback.format_exc())
        else:
            message = ("error", True, text)
    try:
        conn.send(message)
    except OSError:
        pass  # the caller is gone: nobody to tell
    finally:
        conn.close()
