"""Where a training update's time goes, for one seed and for a population in one process.

    .venv/bin/python benchmarks/profile_update.py                  # 1 and 32 seeds, 20 episodes
    .venv/bin/python benchmarks/profile_update.py --population 16 --episodes 30

Trains the embedded default (autograd) for `--episodes` episodes, once with one seed and once
with `--population` seeds in one process (one worker's share of 64 seeds on two CPUs), after an
untimed one-episode run of each, with a wall-clock timer around each function that does a part
of the update. Prints a Markdown table: milliseconds per update for each part, at one seed and
at P seeds, and what each seed added costs. The parts:

- loop: the rollout's steps (`lqrl.envs.rollout.rollout` less the two below);
- slope: the policy's and the plant's derivative over every step and the closed loop's forward
  (`rollout._differentiated`, or `rollout._differentiated_vehicle` through the actuator);
- booking: reward, V, V_dot and penalty over [T, B] (`Plant.book`);
- backward: `torch.autograd.grad` of J, of which adjoint (`_ClosedLoop.backward` or
  `_VehicleLoop.backward`) and pullback
  (`_Pullback.backward`, the circuit parameters' share);
- draws, region states: the members' episodes and region states (`lqrl.train.episodes`);
- log rows: the log's figures of every member (`lqrl.results.measure_rows`) and their booking
  into each member's log (`lqrl.train.members.book`);
- rest: the update's remainder (region term, clipping, the optimiser, the run's start and end).

The timers add a few microseconds a call; the parts are of milliseconds. One intra-op thread.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import time
from collections.abc import Callable

import torch

PARTS = (
    "loop",
    "slope",
    "booking",
    "backward",
    "adjoint",
    "pullback",
    "draws",
    "region states",
    "log rows",
    "rest",
)
OUTSIDE_ROLLOUT = ("backward", "draws", "region states", "log rows")
"""The timed parts outside the rollout (adjoint and pullback are inside backward)."""


def _timed(owner: object, name: str, totals: dict[str, float], part: str) -> None:
    """Wrap owner.name so that its wall time adds to totals[part]."""
    inner: Callable = getattr(owner, name)

    @functools.wraps(inner)
    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            totals[part] = totals.get(part, 0.0) + time.perf_counter() - start

    setattr(owner, name, timed)


def _instrument(totals: dict[str, float]) -> None:
    from lqrl.envs.plant import Plant
    from lqrl.policies.quantum import _Pullback
    from lqrl.train import loop, update

    rollout = importlib.import_module("lqrl.envs.rollout")
    objective = importlib.import_module("lqrl.train.objective")
    _timed(rollout, "_differentiated", totals, "slope")
    _timed(rollout, "_differentiated_vehicle", totals, "slope")
    _timed(Plant, "book", totals, "booking")
    _timed(objective, "rollout", totals, "rollout")
    _timed(torch.autograd, "grad", totals, "backward")
    _timed(rollout._ClosedLoop, "backward", totals, "adjoint")
    _timed(rollout._VehicleLoop, "backward", totals, "adjoint")
    _timed(_Pullback, "backward", totals, "pullback")
    _timed(loop, "draw_episodes", totals, "draws")
    _timed(loop, "draw_region", totals, "region states")
    _timed(update, "measure_rows", totals, "log rows")
    _timed(loop, "book", totals, "log rows")


def _config(episodes: int):
    from lqrl.config import load_config

    return load_config(None, ["train.grad=autograd", f"train.episodes={episodes}"])


def _per_update(seeds: int, episodes: int, totals: dict[str, float]) -> dict[str, float]:
    """Milliseconds per update of each part for a run of `seeds` seeds in one process."""
    from lqrl.train import train_population

    train_population(_config(1), range(seeds), progress=False, workers=1)
    totals.clear()
    start = time.perf_counter()
    train_population(_config(episodes), range(seeds), progress=False, workers=1)
    wall = time.perf_counter() - start
    parts = dict(totals)
    rollout = parts.pop("rollout")
    parts["loop"] = rollout - parts["slope"] - parts["booking"]
    parts["rest"] = wall - rollout - sum(parts.get(part, 0.0) for part in OUTSIDE_ROLLOUT)
    parts["total"] = wall
    return {key: value / episodes * 1e3 for key, value in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--population", type=int, default=32, help="seeds of the population")
    parser.add_argument("--episodes", type=int, default=20, help="episodes of each run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    totals: dict[str, float] = {}
    _instrument(totals)
    one = _per_update(1, args.episodes, totals)
    many = _per_update(args.population, args.episodes, totals)
    p = args.population
    print(f"| ms per update | 1 seed | {p} seeds | each seed added |")
    print("|---|---:|---:|---:|")
    for part in (*PARTS, "total"):
        name = f"({part})" if part in ("adjoint", "pullback") else part
        a, b = one.get(part, 0.0), many.get(part, 0.0)
        print(f"| {name} | {a:.1f} | {b:.1f} | {(b - a) / (p - 1):.2f} |")
    print(
        f"\n{p} seeds take {many['total'] / one['total']:.2f}x one seed's update in one process "
        f"({args.episodes} episodes each; adjoint and pullback are parts of backward)."
    )


if __name__ == "__main__":
    main()
