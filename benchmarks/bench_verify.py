"""`lqrl verify`: how far each policy is proved stable, how long the proof takes, and what
training with the region term (`train.region`) does to both.

    .venv/bin/python benchmarks/bench_verify.py --config configs/ideal.json   # stability.md's
    .venv/bin/python benchmarks/bench_verify.py --no-region     # certificates only (~1 min)

`--config configs/ideal.json` for the (z, v_r) certificate these tables are of: on the
embedded default's car (lag and delay) `verify` proves the augmented state's condition instead.

The first table certifies the LQR, the embedded default's MLP and quantum agents (trained
here, seed 0, one thread) on the default box at a_l = 0 and at |a_l| <= 1 m/s^2: rho of the
continuous-time condition and of the Euler plant's one-step decrease, the core left out, the
wall time of both certificates (the median of three) and its ratio to the LQR's in the same
process. The MLP's u(0) is not 0, so it is certified with the default core and with one
(0.05, or the default where that is larger) that covers its offset. The second table trains
the quantum agent with one thing changed at a time from the embedded default (the region term,
its weight and shell, the head's overshoot, the seed) and reports rho beside the tracking
targets (RMSE_z on `paper`, the return's share above the LQR's). Prints Markdown.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from lqrl.config import Config, apply_overrides, load_config
from lqrl.control.base import MemorylessController
from lqrl.envs import rollout
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.train import train
from lqrl.verify import CONDITIONS, Certificate

F64 = torch.float64

BASE = Config()
"""The config every run starts from (`--config`; default: the embedded default)."""

REGION: dict[str, list[str]] = {
    "embedded default (overshoot 0.1, region weight 3, V <= 1.8)": [],
    "no region term": ["train.region=null"],
    "eq. 15 as it stands (overshoot 0), no region term (lqrl 0.3)": [
        "policy.overshoot=0",
        "train.region=null",
    ],
    "eq. 15 as it stands, region weight 3": ["policy.overshoot=0"],
    "region weight 1": ['train.region={"weight": 1}'],
    "region weight 10": ['train.region={"weight": 10}'],
    "region shell V <= 2": ['train.region={"levels": [0, 2]}'],
    "overshoot 0.05": ["policy.overshoot=0.05"],
    "overshoot 0.2": ["policy.overshoot=0.2"],
    "seed 1": ["train.seed=1"],
    "seed 2": ["train.seed=2"],
    "seed 1, eq. 15, no region term": ["train.seed=1", "policy.overshoot=0", "train.region=null"],
    "seed 2, eq. 15, no region term": ["train.seed=2", "policy.overshoot=0", "train.region=null"],
}


def timed(
    experiment: Experiment,
    controller: MemorylessController,
    a_max: float,
    core: float | None = None,
    repeats: int = 3,
) -> tuple[dict[str, Certificate], float]:
    """Both certificates and the median wall time [s] of computing them."""
    walls, certs = [], {}
    cores = {
        kind: None if core is None else max(core, experiment.condition(a_max, kind).default_core)
        for kind in CONDITIONS
    }
    for _ in range(repeats):
        start = time.perf_counter()
        certs = {
            kind: experiment.certify(controller, a_max=a_max, core=cores[kind], kinds=(kind,))[kind]
            for kind in CONDITIONS
        }
        walls.append(time.perf_counter() - start)
    return certs, statistics.median(walls)


def rho(cert: Certificate) -> str:
    return "none" if cert.rho <= cert.core else f"{cert.rho:.4f}"


def certificates() -> None:
    experiment = Experiment(BASE)
    agents = {}
    for kind in ("mlp", "quantum"):
        cfg = apply_overrides(BASE, [f"policy.kind={kind}"])
        agents[kind] = train(cfg, progress=False).policy
    rows = [
        ("LQR", experiment.controller("lqr"), None),
        ("classical MLP", agents["mlp"], None),
        ("classical MLP, core >= 0.05", agents["mlp"], 0.05),
        ("LQRL quantum", agents["quantum"], None),
    ]
    print(
        "| controller | abs(a_l) <= | core (continuous / discrete) | rho continuous | vs LQR "
        "| rho discrete | vs LQR | cells | wall [s] | wall vs LQR |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for a_max in (0.0, 1.0):
        base: dict[str, Certificate] = {}
        base_wall = 1.0
        for label, controller, core in rows:
            certs, wall = timed(experiment, controller, a_max, core)
            if label == "LQR":
                base, base_wall = certs, wall
            cont, disc = certs["continuous"], certs["discrete"]
            share = [
                "n/a" if c.rho <= c.core else f"{c.rho / base[k].rho:.1%}" for k, c in certs.items()
            ]
            print(
                f"| {label} | {a_max:g} | {cont.core:.3g} / {disc.core:.3g} | {rho(cont)} "
                f"| {share[0]} | {rho(disc)} | {share[1]} | {cont.cells + disc.cells:,} "
                f"| {wall:.2f} | {wall / base_wall:.1f}x |"
            )


def region() -> None:
    print()
    print(
        "| training | RMSE_z [m] | return vs LQR | rho continuous | rho discrete "
        "| rho at abs(a_l) <= 1 | train wall [s] |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, overrides in REGION.items():
        cfg = apply_overrides(BASE, overrides)
        start = time.perf_counter()
        policy = train(cfg, progress=False).policy
        wall = time.perf_counter() - start
        experiment = Experiment(cfg)
        x0, lead = experiment.evaluation.draw(dtype=F64)
        with torch.no_grad():
            ours = measure(rollout(policy, experiment.plant, x0, lead), ["rmse_z", "return"])
            lqr = experiment.controller("lqr")
            best = measure(rollout(lqr, experiment.plant, x0, lead), ["return"])["return"]
        certs = experiment.certify(policy)
        disturbed = experiment.certify(policy, a_max=1.0, kinds=("continuous",))["continuous"]
        print(
            f"| {name} | {ours['rmse_z']:.4f} | {ours['return'] / best - 1:+.1%} "
            f"| {rho(certs['continuous'])} | {rho(certs['discrete'])} | {rho(disturbed)} "
            f"| {wall:.0f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-region", action="store_true", help="skip the training table")
    parser.add_argument("--config", help="base config (default: the embedded default)")
    args = parser.parse_args()
    global BASE
    BASE = load_config(args.config)
    torch.set_num_threads(1)
    certificates()
    if not args.no_region:
        region()


if __name__ == "__main__":
    main()
