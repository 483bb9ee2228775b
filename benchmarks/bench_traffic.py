"""Traffic at scale: a ring of 2,000 vehicles in SUMO (Sugiyama's density, 230 m per 22
vehicles: 20.9 km, single lane, IDM humans), 200 of them (10%, drawn from the seed) driven by
lqrl through one batched controller call per step. Three runs of the same steps, in this
process:

- SUMO alone: every vehicle human, `simulationStep` and nothing else;
- co-simulation, recording every vehicle every step (what `lqrl traffic` does by default);
- co-simulation recording every `--every`-th step only.

In each co-simulation the time inside SUMO's `simulationStep` (SUMO's share, including the
subscriptions lqrl reads) is measured apart from the rest of the step (lqrl's share: reading
the leaders, the controller, the plant, handing SUMO the speeds, recording). Prints steps per
second and the ratio lqrl's share / SUMO's share (target <= 1).

    .venv/bin/python benchmarks/bench_traffic.py [--controlled lqr=0.1] [--agent runs/ideal]
        [--config configs/ideal.json] [--vehicles 2000] [--steps 400]

With `--agent DIR` the default --controlled is agent=0.1 (the quantum policy).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import torch

from lqrl.compare import load_contenders
from lqrl.config import load_config
from lqrl.experiment import Experiment
from lqrl.sim.traffic import drive, parse_controlled
from lqrl.traffic.networks import ring_scenario
from lqrl.traffic.ring import Ring
from lqrl.traffic.sumo import Driven, cosimulate, libsumo_module, sumo_session

SUGIYAMA = 230.0 / 22
"""Ring length per vehicle [m] of Sugiyama et al. (2008)."""


def sumo_alone(scenario, dt: float, steps: int, log: Path) -> float:
    """Seconds per step of SUMO stepping the all-human ring, nothing read."""
    with sumo_session(scenario, dt, log) as sumo:
        sumo.simulationStep()
        start = time.perf_counter()
        for _ in range(steps):
            sumo.simulationStep()
        return (time.perf_counter() - start) / steps


def cosim(scenario, driven: Driven, steps: int, every: int, log: Path) -> tuple[float, float]:
    """(seconds per step in all, of which inside SUMO's simulationStep) of a co-simulation."""
    sumo = libsumo_module()
    step = sumo.simulationStep
    inside = [0.0]

    def timed(*args):
        start = time.perf_counter()
        try:
            return step(*args)
        finally:
            inside[0] += time.perf_counter() - start

    sumo.simulationStep = timed
    try:
        start = time.perf_counter()
        cosimulate(scenario, driven, steps, log, every=every, closed=True)
        total = time.perf_counter() - start
    finally:
        sumo.simulationStep = step
    return total / (steps + 1), inside[0] / (steps + 1)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="configs/ideal.json")
    parser.add_argument("--agent", help="a trained agent: the default --controlled is agent=0.1")
    parser.add_argument("--controlled", help="who lqrl drives (lqrl traffic's SPEC)")
    parser.add_argument("--vehicles", type=int, default=2000)
    parser.add_argument("--steps", type=int, default=400, help="steps of the plant's dt")
    parser.add_argument("--every", type=int, default=20, help="the sparse run's recording")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    experiment = Experiment(load_config(args.config))
    agents = []
    if args.agent:
        (agent,) = load_contenders([args.agent])
        agents.append((agent.label, experiment.executed(agent.controller)))
    controlled = args.controlled or ("agent=0.1" if args.agent else "lqr=0.1")
    dt = experiment.config.plant.dt
    ring = Ring(args.vehicles * SUGIYAMA, args.vehicles)
    with tempfile.TemporaryDirectory(prefix="lqrl-bench-") as scratch:
        folder = Path(scratch)
        positions, speeds = ring.start(1, torch.Generator().manual_seed(args.seed))
        duration = (args.steps + 1) * dt
        scenario = ring_scenario(folder, ring, positions, float(speeds[0]), duration)
        log = folder / "sumo.log"
        alone = sumo_alone(scenario, dt, args.steps, log)
        generator = torch.Generator().manual_seed(args.seed)
        items = parse_controlled(controlled)
        steps = args.steps
        _, driven = drive(experiment, items, scenario, agents, steps, False, generator)
        print(
            f"ring {ring.length:.0f} m, {args.vehicles} vehicles, {len(driven.ids)} driven by "
            f"{controlled} in {len(driven.groups)} batched call(s) per step, {steps} steps of "
            f"{dt:g} s"
        )
        print("| run | ms/step | steps/s | SUMO's share [ms] | lqrl's share [ms] | lqrl / SUMO |")
        print("|---|---|---|---|---|---|")
        print(
            f"| SUMO alone, all human | {alone * 1e3:.2f} | {1 / alone:.0f} | "
            f"{alone * 1e3:.2f} | 0 | 0 |"
        )
        for label, every in (
            ("recording every step", 1),
            (f"recording every {args.every}", args.every),
        ):
            total, inside = cosim(scenario, driven, steps, every, log)
            rest = total - inside
            print(
                f"| co-simulation, {label} | {total * 1e3:.2f} | {1 / total:.0f} | "
                f"{inside * 1e3:.2f} | {rest * 1e3:.2f} | {rest / inside:.2f} |"
            )
        assert math.isfinite(alone)


if __name__ == "__main__":
    main()
