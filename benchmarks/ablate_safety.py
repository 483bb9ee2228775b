"""Safe and good: what each choice of the embedded default's training does to the agent.

    .venv/bin/python benchmarks/ablate_safety.py --config configs/ideal.json   # reproducing.md's
    .venv/bin/python benchmarks/ablate_safety.py --policy mlp --seed 1

Each row trains the policy (autograd, one thread) with the embedded default plus the row's
overrides, then measures, unshielded: on `paper` the RMSE_z and the return as a share above
the LQR's; on the 11 NGSIM leads the RMSE_z; in the danger region (z <= -10 m, v_r <= 0, v_e
in [5, 35] m/s; 200,000 seeded uniform states, z down to -50 m and v_r down to -15 m/s) the
share of states where it brakes at u <= -2.5 m/s^2 and its mean u there; and its collisions
on `hard-brake` and `emergency` beside the LQR's. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import math

import torch

from lqrl.config import Config, apply_overrides, load_config, update_config
from lqrl.envs import rollout
from lqrl.envs.rollout import Controller
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.train import train

F64 = torch.float64
SCENARIOS = ("hard-brake", "emergency")

ABLATIONS: dict[str, list[str]] = {
    "embedded default": [],
    "encoding amplitude pi (Table III's)": [f"policy.encoding_scale={math.pi}"],
    "0.1 inputs: scales (4, 4, 100), s0 1": ["policy.input_scale=[4, 4, 100]", "policy.s0=1"],
    "0.1 starts: z0 +-2 m, v_r0 +-1 m/s": ['train.init={"z0": [-2, 2], "v_r0": [-1, 1]}'],
    "no mixture (paper lead only)": ["train.mixture=null"],
    "mixture + hard-brake": ['train.mixture={"paper": 3, "random": 1, "hard-brake": 1}'],
    "mixture + stop-and-go + ngsim": [
        'train.mixture={"paper": 3, "random": 1, "stop-and-go": 1, "ngsim": 1}'
    ],
    "collision barrier 1 / m^2": ["train.barrier=1"],
}


def danger_states(n: int = 200_000) -> torch.Tensor:
    """Seeded uniform states with the ego at least 10 m too close and not opening the gap."""
    gen = torch.Generator().manual_seed(0)
    draw = torch.rand(n, 3, generator=gen, dtype=F64)
    return torch.stack((-10 - 40 * draw[:, 0], -15 * draw[:, 1], 5 + 30 * draw[:, 2]), dim=-1)


def collisions(controller: Controller, cfg: Config, scenario: str) -> int:
    experiment = Experiment(update_config(cfg, {"scenario": {"name": scenario}}))
    x0, lead = experiment.evaluation.draw(experiment.evaluation.scenario.episodes, dtype=F64)
    traj = rollout(controller, experiment.plant_with(False), x0, lead)
    return int(measure(traj, ["collisions"])["collisions"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", choices=("quantum", "mlp"), default="quantum")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="+", choices=ABLATIONS, help="rows to run")
    parser.add_argument("--config", help="base config (default: the embedded default)")
    args = parser.parse_args()
    base = load_config(args.config)
    torch.set_num_threads(1)
    danger = danger_states()
    print(
        "| training | RMSE_z [m] | return vs LQR | brakes <= -2.5 | mean u there [m/s^2] "
        "| NGSIM RMSE_z [m] | hard-brake collisions (LQR) | emergency collisions (LQR) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.only or ABLATIONS:
        overrides = [f"policy.kind={args.policy}", f"train.seed={args.seed}", *ABLATIONS[name]]
        cfg = apply_overrides(base, overrides)
        policy = train(cfg, progress=False).policy
        experiment = Experiment(cfg)
        lqr = experiment.controller("lqr")
        x0, lead = experiment.evaluation.draw(dtype=F64)
        with torch.no_grad():
            ours = measure(rollout(policy, experiment.plant, x0, lead), ["rmse_z", "return"])
            best = measure(rollout(lqr, experiment.plant, x0, lead), ["return"])["return"]
            u = policy(danger)
            hits = {s: (collisions(policy, cfg, s), collisions(lqr, cfg, s)) for s in SCENARIOS}
            recorded = Experiment(update_config(cfg, {"scenario": {"name": "ngsim"}}))
            x0, lead = recorded.evaluation.draw(dtype=F64)
            ngsim = measure(rollout(policy, recorded.plant, x0, lead), ["rmse_z"])["rmse_z"]
        print(
            f"| {name} | {ours['rmse_z']:.4f} | {ours['return'] / best - 1:+.1%} "
            f"| {(u <= -2.5).double().mean().item():.1%} | {u.mean().item():+.2f} | {ngsim:.4f} | "
            + " | ".join(f"{mine} ({theirs})" for mine, theirs in hits.values())
            + " |"
        )


if __name__ == "__main__":
    main()
