"""Training benchmark: each gradient method on a config, judged on the evaluation scenario.

    .venv/bin/python benchmarks/bench_train.py                      # the embedded default
    .venv/bin/python benchmarks/bench_train.py --config configs/paper.json

For each method: final J (training objective, last episode's batch), then on the evaluation
episodes (plant.init, scenario: the paper's 30 s run from z0 = v_r0 = 0, v0 = 20 m/s) RMSE_z,
return and collisions beside the LQR's, the training wall time and circuit evaluations. One
thread (these tensors are tiny; intra-op threads only add contention). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import time

import torch

from lqrl.config import Config, apply_overrides, load_config
from lqrl.experiment import Experiment
from lqrl.train import METHODS, evaluate_policy, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="JSON config (default: the embedded default)")
    parser.add_argument("--methods", nargs="+", default=[str(m) for m in METHODS], choices=METHODS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    torch.set_num_threads(1)
    overrides = [*args.set, f"train.seed={args.seed}"]
    base = load_config(args.config, overrides) if args.config else None
    print(
        "| method | episodes | final J | RMSE_z [m] | return | LQR return | collisions "
        "| wall [s] | circuit evals |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for method in args.methods:
        cfg = apply_overrides(base or Config(), [*overrides, f"train.grad={method}"])
        start = time.perf_counter()
        result = train(cfg, progress=False)
        wall = time.perf_counter() - start
        rows = {row["controller"]: row for row in evaluate_policy(result.policy, Experiment(cfg))}
        last = result.log.iloc[-1]
        ours, lqr = rows["lqrl"], rows["lqr"]
        print(
            f"| {method} | {cfg.train.episodes} | {last['J']:.2f} | {ours['rmse_z']:.4f} "
            f"| {ours['return']:.2f} | {lqr['return']:.2f} | {ours['collisions']} "
            f"| {wall:.1f} | {int(last['circuit_evals']):,} |"
            + (f" stopped: {result.note}" if result.note else "")
        )


if __name__ == "__main__":
    main()
