"""Training on the realistic car: does drawing each training episode's vehicle (domain
randomisation, `train.mismatch`) help the quantum policy and the MLP, and do all three gradient
methods train through the actuator?

Each row trains on the embedded default (seed 0, 60 updates) with one change and reports, on
the paper's lead on the default car (0.3 s lag, 0.1 s delay, sensor noise): RMSE_z and the
return beside the LQR designed on the same augmented model; the largest stable input delay and
whether the loop is stable at a 0.5 s lag (`lqrl.verify.margins`); unshielded collisions on
`hard-brake` (8 episodes) beside the LQR's.

    .venv/bin/python benchmarks/ablate_vehicle.py [--rows "NAME;NAME..."]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from lqrl.config import Config, apply_overrides
from lqrl.envs import rollout
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.train import train
from lqrl.verify.margins import linearise, loop_radius, margins

F64 = torch.float64

ROWS = {
    "quantum, randomised (default)": [],
    "quantum, the plant's vehicle only": ["train.mismatch=null"],
    "quantum, randomised, param-shift": ["train.grad=param-shift"],
    "quantum, randomised, fd": ["train.grad=fd"],
    "MLP, randomised": ["policy.kind=mlp"],
    "MLP, the plant's vehicle only": ["policy.kind=mlp", "train.mismatch=null"],
}


def figures(controller, cfg) -> dict:
    experiment = Experiment(cfg)
    x0, lead = experiment.evaluation.draw(dtype=F64)
    plant = experiment.plant_with(False)
    with torch.no_grad():
        paper = measure(rollout(controller, plant, x0, lead), ["rmse_z", "return"])
    found = margins(controller, plant.dynamics, plant.dt, plant.actuator)
    slow = replace(plant.actuator, tau=0.5)
    radius = loop_radius(linearise(controller, 20.0), plant.dynamics, plant.dt, slow)
    brake = Experiment(apply_overrides(cfg, ["scenario.name=hard-brake"]))
    x0, lead = brake.evaluation.draw(8, dtype=F64)
    with torch.no_grad():
        hits = measure(rollout(controller, brake.plant_with(False), x0, lead), ["collisions"])
    return {**paper, "delay": found.delay, "tau_05": radius, **hits}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", help="row names separated by semicolons (default: all)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = ROWS if args.rows is None else {k: ROWS[k] for k in args.rows.split(";")}
    base = Config()
    lqr = figures(Experiment(base).controller("lqr"), base)
    print(
        "| training | RMSE_z [m] | return | return vs LQR | delay max [s] | radius at tau 0.5 s "
        "| hard-brake collisions (LQR) | train wall [s] |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")

    def line(name: str, row: dict, wall: str) -> None:
        delay = "> 1" if row["delay"] is None else f"{row['delay']:.3f}"
        versus = row["return"] / lqr["return"] - 1.0
        print(
            f"| {name} | {row['rmse_z']:.4f} | {row['return']:.2f} | {versus:+.1%} | {delay} | "
            f"{row['tau_05']:.4f} | {row['collisions']} ({lqr['collisions']}) | {wall} |",
            flush=True,
        )

    line("LQR on the augmented model", lqr, "n/a")
    with tempfile.TemporaryDirectory() as folder:
        for i, (name, overrides) in enumerate(rows.items()):
            cfg = apply_overrides(base, overrides)
            start = time.perf_counter()
            result = train(cfg, Path(folder) / str(i), progress=False)
            wall = time.perf_counter() - start
            line(name, figures(result.policy, cfg), f"{wall:.0f}")


if __name__ == "__main__":
    main()
