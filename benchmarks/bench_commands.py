"""`lqrl verify` and `lqrl compare` as a user runs them: the working tree against a baseline
commit, interleaved in one run, with the printed figures checked equal.

    .venv/bin/python benchmarks/bench_commands.py                      # baseline 01562c2
    .venv/bin/python benchmarks/bench_commands.py --baseline REV --repeats 5

The baseline is checked out as a `git worktree` in a temporary folder and run with PYTHONPATH
pointing at it, in the same interpreter as the working tree. The agent both versions run is the
one the baseline's own `lqrl train` makes (its embedded default, the ideal car, seed 0), which
the working tree reads as an ideal-plant dump; the working tree is given `configs/ideal.json`
(the baseline's embedded default) and both are given `--a-l-max 0` (the baseline's default).
Each repeat runs the four commands in turn, baseline and working tree alternating first, so a
neighbour's load falls on both. Every command runs with each version's own thread rule (the
baseline: torch's default, one thread per core; the working tree: `lqrl.threads`).

The tables are compared cell by cell on the columns both print, rows matched by their labels;
`wall [s]` is left out (a time, not a figure). Prints the median wall time of each command,
the ratio baseline / working tree, and every cell that differs; exits 1 where one does.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

TIMES = ("wall [s]",)
"""Columns that hold a time, not a figure."""

KEYS = ("scenario", "controller", "condition")
"""Columns that label a row (those of them a table has)."""


def run(tree: Path, args: Sequence[str], cwd: Path) -> tuple[float, str]:
    """Run `python -m lqrl ARGS` on the sources in `tree`: (wall time [s], stdout)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    env.pop("LQRL_THREADS", None)
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "lqrl", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{tree}: lqrl {' '.join(args)} failed:\n{done.stderr}")
    return wall, done.stdout


def tables(text: str) -> dict[tuple[str, ...], dict[str, str]]:
    """Every Markdown table row of `text`, keyed by its label cells, as {title: cell}."""
    rows: dict[tuple[str, ...], dict[str, str]] = {}
    head: list[str] | None = None
    for line in text.splitlines():
        if not line.startswith("|"):
            head = None
            continue
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if head is None:
            head = cells
        elif not set(line) <= set("|-: "):
            row = dict(zip(head, cells, strict=True))
            rows[tuple(row[k] for k in KEYS if k in row)] = row
    return rows


def differences(baseline: str, tree: str) -> list[str]:
    """The cells of the tables both print (columns and rows in both) that differ, in words;
    a row one prints and the other does not counts as a difference too."""
    old, new = tables(baseline), tables(tree)
    found = [f"row {key} only in the {where}" for key, where in _unmatched(old, new)]
    for key in old.keys() & new.keys():
        for title in old[key].keys() & new[key].keys():
            if title not in TIMES and old[key][title] != new[key][title]:
                found.append(f"{key} {title}: {old[key][title]} -> {new[key][title]}")
    return found


def _unmatched(
    old: dict[tuple[str, ...], dict[str, str]], new: dict[tuple[str, ...], dict[str, str]]
) -> list[tuple[tuple[str, ...], str]]:
    return [(k, "baseline") for k in old.keys() - new.keys()] + [
        (k, "working tree") for k in new.keys() - old.keys()
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="01562c2", help="commit to compare against")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each command")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-commands-") as tmp:
        work = Path(tmp)
        base = work / "baseline"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(base), args.baseline],
            cwd=ROOT,
            check=True,
            capture_output=True,
        )
        try:
            bench(base, work, args.repeats)
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(base)], cwd=ROOT, check=False
            )


def bench(base: Path, work: Path, repeats: int) -> None:
    """Train the baseline's agent, then time and check the commands (module docstring)."""
    agent = work / "agent"
    run(base, ["train", "--out", str(agent)], base)
    ideal = str(ROOT / "configs" / "ideal.json")
    verify = ["verify", "--agent", str(agent), "--a-l-max", "0"]
    commands = {
        "verify": (verify, verify),
        "compare": (
            ["compare", "--agents", str(agent), "--out", str(work / "cmp-base"), "--overwrite"],
            [
                *("compare", "--agent", str(agent), "--config", ideal),
                *("--out", str(work / "cmp-tree"), "--overwrite"),
            ],
        ),
    }
    walls: dict[tuple[str, str], list[float]] = {}
    printed: dict[tuple[str, str], str] = {}
    for repeat in range(repeats):
        for name, (old_args, new_args) in commands.items():
            order = [("baseline", base, old_args), ("working tree", ROOT, new_args)]
            for version, tree, argv in order if repeat % 2 == 0 else order[::-1]:
                wall, out = run(tree, argv, tree)
                walls.setdefault((name, version), []).append(wall)
                printed[name, version] = out
                print(f"repeat {repeat + 1}: {name} {version} {wall:.1f} s", flush=True)
    failed = False
    print(f"\n| command | baseline [s] | working tree [s] | ratio | median of {repeats} |")
    print("|---|---:|---:|---:|---|")
    for name in commands:
        old = statistics.median(walls[name, "baseline"])
        new = statistics.median(walls[name, "working tree"])
        runs = ", ".join(f"{a:.1f}/{b:.1f}" for a, b in zip(*_pair(walls, name), strict=True))
        print(f"| lqrl {name} | {old:.1f} | {new:.1f} | {old / new:.2f}x | {runs} |")
    for name in commands:
        found = differences(printed[name, "baseline"], printed[name, "working tree"])
        count = len(tables(printed[name, "baseline"]))
        verdict = "the same" if not found else f"{len(found)} differ"
        print(f"\n{name}: {count} rows, figures on the common columns {verdict}")
        for line in found:
            print(f"  {line}")
        failed = failed or bool(found)
    if failed:
        raise SystemExit(1)


def _pair(walls: dict[tuple[str, str], list[float]], name: str) -> tuple[list[float], ...]:
    return walls[name, "baseline"], walls[name, "working tree"]


if __name__ == "__main__":
    main()
