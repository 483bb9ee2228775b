"""Finite shots: what the default agent tolerates, and training as a device would run it.

    .venv/bin/python benchmarks/bench_shots.py --config configs/ideal.json   # circuit.md's (~2 min)
    .venv/bin/python benchmarks/bench_shots.py --no-training   # the first table only

The first table runs the embedded default's agent (trained exactly here, seed 0) on `paper`
with every control step's <Z> estimated from N shots (`execution.shots`), over five shot
seeds (`execution.seed` 0-4): the mean RMSE_z, return and jerk, and the worst RMSE_z. The
second trains under `execution.shots` = 1000 (parameter-shift: every shifted circuit gets its
own 1000 shots; SPSA: finite differences of the sampled objective) and reports the wall time
and the shots spent beside an exact parameter-shift run in the same process, then the RMSE_z
and return of each trained agent run exactly and under 1000 shots. One thread. Markdown.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from lqrl.config import Config, apply_overrides, load_config
from lqrl.envs import rollout
from lqrl.experiment import Experiment
from lqrl.policies import LearnedPolicy
from lqrl.results import measure
from lqrl.train import train

BASE = Config()
"""The config every run starts from (`--config`; default: the embedded default)."""

SHOTS = (10, 100, 1000, 10_000, 100_000)
SEEDS = range(5)
TRAINING = {
    "param-shift, exact": ["train.grad=param-shift"],
    "param-shift, 1000 shots": ["train.grad=param-shift", "execution.shots=1000"],
    "param-shift, 1000 shots, lr 0.03": [
        "train.grad=param-shift",
        "execution.shots=1000",
        "train.lr=0.03",
    ],
    "SPSA (8 directions, step 0.05), 1000 shots, lr 0.03": [
        "train.grad=fd",
        "train.fd_mode=spsa",
        "train.fd_step=0.05",
        "execution.shots=1000",
        "train.lr=0.03",
    ],
}


def run(policy: LearnedPolicy, shots: int | None, seed: int = 0) -> dict[str, float]:
    """The paper run's RMSE_z [m], return and jerk RMS [m/s^3] under `shots` (None: exact)."""
    cfg = apply_overrides(BASE, [f"execution.shots={shots or 'null'}", f"execution.seed={seed}"])
    experiment = Experiment(cfg)
    x0, lead = experiment.evaluation.draw(dtype=policy.dtype)
    with torch.no_grad():
        traj = rollout(experiment.executed(policy), experiment.plant, x0, lead)
    return measure(traj, ["rmse_z", "return", "jerk_rms"])


def tolerance() -> None:
    policy = train(BASE, progress=False).policy
    exact = run(policy, None)
    print("| shots per control step | RMSE_z [m] (mean of 5 seeds) | worst | return | jerk RMS |")
    print("|---:|---:|---:|---:|---:|")
    print(
        f"| exact | {exact['rmse_z']:.4f} | {exact['rmse_z']:.4f} | {exact['return']:.2f} "
        f"| {exact['jerk_rms']:.3f} |"
    )
    for shots in SHOTS:
        rows = [run(policy, shots, seed) for seed in SEEDS]
        mean = {k: statistics.mean(r[k] for r in rows) for k in rows[0]}
        worst = max(r["rmse_z"] for r in rows)
        print(
            f"| {shots:,} | {mean['rmse_z']:.4f} | {worst:.4f} | {mean['return']:.2f} "
            f"| {mean['jerk_rms']:.3f} |"
        )


def training() -> None:
    print()
    print(
        "| training | wall [s] | vs exact | circuit evals | shots spent | RMSE_z exact [m] "
        "| return exact | RMSE_z at 1000 shots [m] | return at 1000 shots |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    base = 1.0
    for name, overrides in TRAINING.items():
        start = time.perf_counter()
        result = train(apply_overrides(BASE, overrides), progress=False)
        wall = time.perf_counter() - start
        base = wall if name.endswith("exact") else base
        last = result.log.iloc[-1]
        exact, sampled = run(result.policy, None), run(result.policy, 1000)
        print(
            f"| {name} | {wall:.0f} | {wall / base:.2f}x | {int(last['circuit_evals']):,} "
            f"| {int(last['shots']):.3g} | {exact['rmse_z']:.4f} | {exact['return']:.2f} "
            f"| {sampled['rmse_z']:.4f} | {sampled['return']:.2f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-training", action="store_true", help="skip the training table")
    parser.add_argument("--config", help="base config (default: the embedded default)")
    args = parser.parse_args()
    global BASE
    BASE = load_config(args.config)
    torch.set_num_threads(1)
    tolerance()
    if not args.no_training:
        training()


if __name__ == "__main__":
    main()
