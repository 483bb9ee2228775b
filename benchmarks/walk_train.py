"""The walk of `lqrl train`'s arguments through the trainer's modules, traced as it runs.

    .venv/bin/python benchmarks/walk_train.py                  # one seed, one episode
    .venv/bin/python benchmarks/walk_train.py --seeds 0:4      # a population, one process

Runs `lqrl train` (one episode, autograd, into a temporary folder) under `sys.setprofile` and
follows the run's data: the config, its sections and whatever a call given any of them returns
(and the objects that holds, one level down). A call that passes any of these into a trainer
module (`lqrl.train.*`) from another lqrl module is an entry into that module, counted once per
call site (file and line of the nearest lqrl caller, and the function called), as a static walk
of the code would count it: the loop's repetitions over episodes, members and shards are one
entry. Calls within a module are the stay's own steps; torch, pandas and the standard library
are outside the house (a module that calls torch and is called back stays one stay), and a
generator's resumption (a context manager's exit) is not a new call. Per module it counts:

- entries: the call sites that enter it;
- returns: entries after its first (the module entered again after it was left);
- climbs back up: entries into a module still on the stack below the caller (a callback).

The issue asks for one pass: no module of the trainer entered more than twice. Prints a
Markdown table, the totals and the longest file in lqrl/train/; exits with status 1 when a
module has more than `--most` entries or a file more than `--lines` lines.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import tempfile
from collections import Counter
from pathlib import Path
from types import FrameType

TRAINER = "lqrl.train"
GENERATOR = inspect.CO_GENERATOR | inspect.CO_COROUTINE
"""A frame whose later 'call' events are resumptions, not calls."""


def _module(frame: FrameType | None) -> str | None:
    """The lqrl module a frame runs in, or None outside lqrl."""
    if frame is None:
        return None
    name = frame.f_globals.get("__name__", "")
    return name if name == "lqrl" or name.startswith("lqrl.") else None


def _lqrl_caller(frame: FrameType) -> str | None:
    """The nearest lqrl module below the frame (through torch, pandas and the standard
    library), or None if none is."""
    caller = frame.f_back
    while caller is not None and _module(caller) is None:
        caller = caller.f_back
    return _module(caller)


def _stack_modules(frame: FrameType) -> set[str]:
    """The lqrl modules on the stack below a frame's caller."""
    seen: set[str] = set()
    caller = frame.f_back
    while caller is not None:
        if (name := _module(caller)) is not None:
            seen.add(name)
        caller = caller.f_back
    return seen


def _parts(config: object) -> dict[int, object]:
    """The config and every section inside it (pydantic models), by id."""
    from pydantic import BaseModel

    found: dict[int, object] = {}
    pending = [config]
    while pending:
        item = pending.pop()
        if isinstance(item, BaseModel) and id(item) not in found:
            found[id(item)] = item
            pending.extend(getattr(item, field) for field in type(item).model_fields)
    return found


def _follow(value: object, parts: dict[int, object]) -> None:
    """Add what a call that received the config returned (and the objects it holds, one level
    down) to what is followed: the run's data as it is derived from its arguments."""
    if value is None or isinstance(value, (bool, int, float, str, bytes)):
        return
    found = [value]
    if isinstance(value, (tuple, list)):
        found.extend(value)
    elif hasattr(value, "__dict__"):
        found.extend(vars(value).values())
    for item in found:
        if item is not None and not isinstance(item, (bool, int, float, str, bytes)):
            parts[id(item)] = item


def _carries(frame: FrameType, parts: dict[int, object]) -> bool:
    """Whether a call receives the config or one of its sections as an argument."""
    code = frame.f_code
    names = code.co_varnames[: code.co_argcount + code.co_kwonlyargcount]
    return any(id(frame.f_locals.get(name)) in parts for name in names)


def _call_site(frame: FrameType) -> tuple[str, int, object]:
    """Where a call comes from (the nearest lqrl frame below it: file and line) and what it
    calls."""
    caller = frame.f_back
    while caller is not None and _module(caller) is None:
        caller = caller.f_back
    if caller is None:
        return ("", 0, frame.f_code)
    return (caller.f_code.co_filename, caller.f_lineno, frame.f_code)


def walk(argv: list[str]) -> tuple[Counter, Counter, Counter]:
    """(entries, returns, climbs) per trainer module of `lqrl <argv>` (module docstring)."""
    from lqrl.cli import main

    entries: Counter = Counter()
    returns: Counter = Counter()
    climbs: Counter = Counter()
    parts: dict[int, object] = {}
    sites: set[tuple[str, int, object]] = set()
    carried: set[int] = set()
    resumable: dict[int, FrameType] = {}

    def profile(frame: FrameType, event: str, arg: object) -> None:
        if event == "return" and id(frame) in carried:
            carried.discard(id(frame))
            _follow(arg, parts)
            return
        if event != "call":
            return
        if frame.f_code.co_flags & GENERATOR:
            if resumable.get(id(frame)) is frame:
                return
            resumable[id(frame)] = frame
        callee = _module(frame)
        if callee is None or not callee.startswith(TRAINER):
            return
        if not parts:
            config = frame.f_locals.get("config", frame.f_locals.get("cfg"))
            if callee == f"{TRAINER}.trainer" and config is not None:
                parts.update(_parts(config))
            else:
                return
        if _lqrl_caller(frame) == callee or not _carries(frame, parts):
            return
        carried.add(id(frame))
        site = _call_site(frame)
        if site in sites:
            return
        sites.add(site)
        if entries[callee]:
            returns[callee] += 1
        entries[callee] += 1
        if callee in _stack_modules(frame):
            climbs[callee] += 1

    sys.setprofile(profile)
    try:
        code = main(argv)
    finally:
        sys.setprofile(None)
    if code not in (0, None):
        raise SystemExit(f"lqrl {' '.join(argv)} exited with {code}")
    return entries, returns, climbs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default=None, help="a population's seeds, as lqrl train takes")
    parser.add_argument(
        "--workers", default="1", help="a population's worker processes (1: all traced here)"
    )
    parser.add_argument("--most", type=int, default=2, help="entries a module may have")
    parser.add_argument("--lines", type=int, default=400, help="lines a trainer file may have")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["train", "--grad", "autograd", "--set", "train.episodes=1", "--out", f"{tmp}/run"]
        if args.seeds:
            argv += ["--seeds", args.seeds, "--workers", args.workers]
        entries, returns, climbs = walk(argv)
    print(f"`lqrl {' '.join(argv[:-1])} DIR`, traced:\n")
    print("| module | entries | returns | climbs back up |")
    print("|---|---:|---:|---:|")
    for name, count in sorted(entries.items(), key=lambda item: (-item[1], item[0])):
        print(f"| {name} | {count} | {returns[name]} | {climbs[name]} |")
    total = sum(entries.values())
    print(
        f"\n{total} stays in {len(entries)} modules, {sum(returns.values())} returns to a module "
        f"already left, {sum(climbs.values())} climbs back up; the most entries of one module "
        f"{max(entries.values())} (at most {args.most} asked)."
    )
    root = Path(__file__).resolve().parents[1] / "lqrl" / "train"
    lengths = {path.name: len(path.read_text().splitlines()) for path in root.glob("*.py")}
    longest = max(lengths, key=lengths.__getitem__)
    print(f"Longest file in lqrl/train/: {longest}, {lengths[longest]} lines.")
    worst = max(entries.values())
    sys.exit(int(worst > args.most or lengths[longest] > args.lines))


if __name__ == "__main__":
    main()
