"""The ring-road table (docs/concepts/traffic.md): Sugiyama's ring (230 m, 22 vehicles, IDM
humans, +-1 m perturbation), 400 s, figures over the last 200 s; all-human in SUMO and in
lqrl's own simulator (the cross-check), then 1, 2 and 4 controlled vehicles of each controller
in SUMO. Prints a markdown table and the SUMO / lqrl ratio of the all-human figures.

    .venv/bin/python benchmarks/ring_table.py [--config configs/ideal.json] [--seeds 0:3]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from lqrl.config import load_config
from lqrl.experiment import Experiment
from lqrl.sim.traffic import TrafficSetup, run_traffic
from lqrl.train import parse_seeds

COLUMNS = ("speed_std", "mean_speed", "braking_events", "collisions", "min_gap")


def run(experiment: Experiment, engine: str, controlled: str | None, seeds: tuple[int, ...]):
    setup = TrafficSetup(
        controlled=controlled, duration=400.0, warmup=200.0, seeds=seeds, engine=engine
    )
    with tempfile.TemporaryDirectory() as folder:
        result = run_traffic(experiment, setup, [], Path(folder) / "run", progress=False)
    return result.means


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="configs/ideal.json")
    parser.add_argument("--seeds", default="0:3", help="seeds of the all-human rings")
    parser.add_argument("--controllers", default="pi,followerstopper,lqr")
    args = parser.parse_args()
    torch.set_num_threads(1)
    experiment = Experiment(load_config(args.config))
    seeds = tuple(parse_seeds(args.seeds))
    rows = []
    human = {engine: run(experiment, engine, None, seeds) for engine in ("sumo", "lqrl")}
    for engine, means in human.items():
        rows.append((f"all human ({engine}, seeds {args.seeds})", means))
    for name in args.controllers.split(","):
        for count in (1, 2, 4):
            rows.append(
                (f"{name}:{count} (sumo, seed 0)", run(experiment, "sumo", f"{name}:{count}", (0,)))
            )
    print("| ring | " + " | ".join(COLUMNS) + " |")
    print("|---|" + "---:|" * len(COLUMNS))
    for label, means in rows:
        print(f"| {label} | " + " | ".join(f"{means[c]:.4g}" for c in COLUMNS) + " |")
    ratio = human["sumo"]["speed_std"] / human["lqrl"]["speed_std"]
    print(f"\nall-human speed std, SUMO / lqrl: {ratio:.3f}")


if __name__ == "__main__":
    main()
