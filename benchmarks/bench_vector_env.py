"""`lqrl/ACC-v0` stepped K at a time: the native vector env (`lqrl.envs.ACCVectorEnv`, one
batched plant step) against gymnasium's SyncVectorEnv of K `ACCEnv`s, on the same episodes
and random actions, in the same process.

    .venv/bin/python benchmarks/bench_vector_env.py              # K = 1, 16, 256, 1024
    .venv/bin/python benchmarks/bench_vector_env.py --k 256

Reports env steps per second (sub-environment steps, so K per call) of each, median of three
runs of `--calls` calls after a warm-up, on one torch thread, and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from lqrl.config import load_config
from lqrl.envs import ACCEnv, ACCVectorEnv
from lqrl.experiment import Experiment


def steps_per_second(env: gym.vector.VectorEnv, k: int, calls: int) -> float:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (calls, k, 1)).astype(np.float32)
    env.reset(seed=0)
    for a in actions[:10]:
        env.step(a)
    walls = []
    for _ in range(3):
        start = time.perf_counter()
        for a in actions:
            env.step(a)
        walls.append(time.perf_counter() - start)
    return k * calls / statistics.median(walls)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, nargs="+", default=[1, 16, 256, 1024])
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--config", help="config (default: the embedded default)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    experiment = Experiment(load_config(args.config))
    print("| K | native [steps/s] | SyncVectorEnv [steps/s] | ratio |")
    print("|---:|---:|---:|---:|")
    for k in args.k:
        native = ACCVectorEnv(experiment.plant, experiment.evaluation, k)
        sync = SyncVectorEnv(
            [lambda: ACCEnv(experiment.plant, experiment.evaluation)] * k,
            autoreset_mode=AutoresetMode.SAME_STEP,
        )
        ours = steps_per_second(native, k, args.calls)
        theirs = steps_per_second(sync, k, max(10, args.calls * 16 // max(k, 16)))
        print(f"| {k} | {ours:,.0f} | {theirs:,.0f} | {ours / theirs:.0f}x |")


if __name__ == "__main__":
    main()
