"""Training benchmark: each gradient method, then the training path's speed against a baseline.

    .venv/bin/python benchmarks/bench_train.py                      # the embedded default
    .venv/bin/python benchmarks/bench_train.py --config configs/paper.json
    .venv/bin/python benchmarks/bench_train.py --skip-methods --population 64 --rounds 3

Methods: for each, final J (training objective, last episode's batch), then on the evaluation
episodes (plant.init, scenario: the paper's 30 s run from z0 = v_r0 = 0, v0 = 20 m/s) RMSE_z,
return and collisions beside the LQR's, the training wall time and circuit evaluations.

Speed (autograd on the config): the time per step of one forward + backward of the training
objective (its rollout of train.batch episodes over train.duration), the wall time of one seed's
whole run and of a population of `--population` seeds in one batched run (in one process, and in
one worker process per usable CPU: `lqrl.train.lockstep`), each beside the same measurement of
the `--previous` git revision (the trainer before it was one pure update over the population)
and of the `--baseline` one (lqrl 0.4.0, before the rollout was cut and populations existed),
each run by this script in a subprocess on a copy of that revision, in the same command (their
one-seed wall the median of `RUNS`). The baseline trains P seeds as P runs, so its P-seed wall
is P times its one-seed wall. This tree's walls, and that of one worker's share of the
population alone in one process, are timed in `--rounds` rounds, one after the other in each,
after an untimed one-episode run; the tables give their medians and each round's ratios to one
seed's wall, since this machine's speed drifts from minute to minute (its cores are a shared
host's). Members 0, P/2 and P - 1 of the last round's populations (one process and workers) are
compared with single runs of their seeds: the largest relative difference in every logged figure
(wall times aside) and in theta (of its largest entry, and element by element). One intra-op
thread per process throughout (these tensors are tiny; more only add contention). Prints
Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

BASELINE = "82f71ef"
"""lqrl 0.4.0: the last revision before the rollout's cut and population training."""

PREVIOUS = "ec2a38f"
"""The trainer before the pure batched update (lqrl 0.5.0 with the realistic car and the
hardened inputs)."""

REPEATS = 5
"""Forward + backward passes timed for the per-step figure (after one untimed)."""

RUNS = 3
"""Whole one-seed runs a baseline times; the median counts (the machine is shared)."""


def _per_step(cfg) -> float:
    """Seconds per step of one forward + backward of J over train.batch episodes (no region
    term: the rollout's cost). Written against the API both revisions share."""
    from lqrl.experiment import Experiment
    from lqrl.train import Objective, gradient

    experiment = Experiment(cfg)
    generator = torch.Generator().manual_seed(0)
    policy = experiment.policy(dtype=torch.float64, generator=generator)
    x0, lead = experiment.training.draw(cfg.train.batch, generator, torch.float64)
    objective = Objective(
        experiment.plant_with(shield=False), experiment.training_barrier, cfg.train.barrier
    )
    gradient("autograd", policy, objective, x0, lead)
    start = time.perf_counter()
    for _ in range(REPEATS):
        gradient("autograd", policy, objective, x0, lead)
    return (time.perf_counter() - start) / REPEATS / lead.steps


def _one_seed(cfg) -> tuple[float, float]:
    """(wall [s], J of the last episode) of one seed's run: the median of `RUNS`, after an
    untimed run of one episode, so that what a process pays once (the modules torch.optim
    imports on first use, about 1.5 s here; first-call caches) is not counted as the run's."""
    from lqrl.config import apply_overrides
    from lqrl.train import train

    train(apply_overrides(cfg, ["train.episodes=1"]), progress=False)
    walls = []
    for _ in range(RUNS):
        start = time.perf_counter()
        result = train(cfg, progress=False)
        walls.append(time.perf_counter() - start)
    return statistics.median(walls), float(result.log["J"].iloc[-1])


def _autograd_config(config: str | None, overrides: list[str]):
    """The config (file or embedded default) with the overrides, trained by autograd."""
    from lqrl.config import load_config

    return load_config(config, [*overrides, "train.grad=autograd"])


def _measure(config: str | None, overrides: list[str]) -> dict[str, float]:
    cfg = _autograd_config(config, overrides)
    step = _per_step(cfg)
    wall, J = _one_seed(cfg)
    return {"per_step_s": step, "one_seed_s": wall, "J": J}


def _baseline(revision: str, config: str | None, overrides: list[str]) -> dict[str, float]:
    """`_measure` on a copy of `revision`, in a subprocess that imports it instead of this
    tree."""
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="lqrl-baseline-") as tmp:
        try:
            archive = subprocess.run(
                ["git", "-C", str(root), "archive", revision], check=True, capture_output=True
            ).stdout
        except (OSError, subprocess.CalledProcessError) as err:
            raise SystemExit(
                f"bench_train: no baseline: git cannot archive {revision!r} here ({err}); "
                "pass --baseline REV of this repository, or --skip-speed"
            ) from None
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        env = {**os.environ, "PYTHONPATH": tmp}
        argv = [sys.executable, __file__, "--worker", *(["--config", config] if config else [])]
        for item in overrides:
            argv += ["--set", item]
        done = subprocess.run(argv, env=env, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.splitlines()[-1])


def _methods(base, overrides: list[str], methods: list[str]) -> None:
    from lqrl.config import Config, apply_overrides
    from lqrl.experiment import Experiment
    from lqrl.train import evaluate_policy, train

    print(
        "| method | episodes | final J | RMSE_z [m] | return | LQR return | collisions "
        "| wall [s] | circuit evals |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for method in methods:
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


def _population(cfg, population: int, workers: int):
    """(wall [s], the result) of a population run in `workers` processes."""
    from lqrl.train import train_population

    start = time.perf_counter()
    result = train_population(cfg, range(population), progress=False, workers=workers)
    return time.perf_counter() - start, result


def _round(cfg, population: int, workers: int) -> dict:
    """One seed's run, then the population in one process and in `workers`, then one worker's
    share of it alone in one process, back to back: walls [s], seed 0's run and the two
    populations."""
    from lqrl.train import train

    start = time.perf_counter()
    single = train(cfg, progress=False)
    one = time.perf_counter() - start
    many_one, in_one = _population(cfg, population, 1)
    many, in_workers = _population(cfg, population, workers)
    share, _ = _population(cfg, -(-population // workers), 1)
    return {
        "one": one,
        "one_process": many_one,
        "workers": many,
        "share": share,
        "single": single,
        "populations": (in_one, in_workers),
    }


def _relative(a, b) -> float:
    """The largest |a - b| / max(|a|, |b|) over two arrays (0 where both are 0)."""
    import numpy as np

    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.maximum(np.abs(a), np.abs(b))
    diff = np.abs(a - b)
    return float(np.max(np.where(scale > 0, diff / np.where(scale > 0, scale, 1), 0.0)))


def _agreement(cfg, last: dict, population: int) -> tuple[list[int], dict[str, float]]:
    """Members 0, P/2 and P - 1 of the last round's populations against single runs of their
    seeds: (the seeds, the largest relative differences): "logs", element by element in every
    logged figure; "theta", of theta relative to its largest entry; "theta_element", element
    by element in theta (where the circuit's weights that commute with the readout, whose
    gradient is round-off, are walked by Adam's normalised step from noise alone)."""
    import numpy as np

    from lqrl.config import apply_overrides
    from lqrl.train import train

    seeds = sorted({0, population // 2, population - 1})
    worst = {"logs": 0.0, "theta": 0.0, "theta_element": 0.0}
    for seed in seeds:
        single = last["single"] if seed == 0 else None
        if single is None:
            single = train(apply_overrides(cfg, [f"train.seed={seed}"]), progress=False)
        log = single.log.drop(columns="wall_s")
        alone = np.asarray(single.policy.theta(), dtype=float)
        for pop in last["populations"]:
            member = pop.members[seed]
            theta = np.asarray(member.policy.theta(), dtype=float)
            largest = np.abs(theta - alone).max() / max(np.abs(alone).max(), 1e-300)
            worst["theta"] = max(worst["theta"], float(largest))
            worst["theta_element"] = max(worst["theta_element"], _relative(theta, alone))
            worst["logs"] = max(worst["logs"], _relative(member.log.drop(columns="wall_s"), log))
    return seeds, worst


def _speed(
    config: str | None,
    overrides: list[str],
    population: int,
    revisions: tuple[str, str],
    rounds: int,
) -> None:
    from lqrl.config import apply_overrides
    from lqrl.train import train
    from lqrl.train.trainer import resolve_workers

    print()
    previous, baseline = revisions
    old = {rev: _baseline(rev, config, overrides) for rev in revisions}
    cfg = _autograd_config(config, overrides)
    step = _per_step(cfg)
    workers = resolve_workers(None, population)
    train(apply_overrides(cfg, ["train.episodes=1"]), progress=False)
    timed = [_round(cfg, population, workers) for _ in range(rounds)]

    def median(values: list[float]) -> float:
        return statistics.median(values)

    walls = {key: median([r[key] for r in timed]) for key in ("one", "one_process", "workers")}
    print(
        f"| autograd, {cfg.train.episodes} episodes | {baseline} | {previous} | this tree "
        f"| over {previous} |"
    )
    print("|---|---:|---:|---:|---:|")
    ours = {"per_step_s": step, "one_seed_s": walls["one"]}
    for name, key, scale in (
        ("per step, forward + backward [ms]", "per_step_s", 1e3),
        ("one seed, whole run [s]", "one_seed_s", 1.0),
    ):
        b, p, t = old[baseline][key] * scale, old[previous][key] * scale, ours[key] * scale
        print(f"| {name} | {b:.3g} | {p:.3g} | {t:.3g} | {p / t:.2f}x |")
    for name, key in (
        (f"{population} seeds, one process [s]", "one_process"),
        (f"{population} seeds, {workers} processes [s]", "workers"),
    ):
        print(
            f"| {name} | {population * old[baseline]['one_seed_s']:.3g} ({population} runs) "
            f"| | {walls[key]:.3g} | |"
        )
    print(f"\n{population} seeds over one seed's wall, round by round ({rounds} rounds):\n")
    share = -(-population // workers)
    print(
        f"| round | one seed [s] | one process | ratio | {workers} processes | ratio "
        f"| {share} seeds alone | ratio |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for i, r in enumerate(timed, 1):
        print(
            f"| {i} | {r['one']:.2f} | {r['one_process']:.2f} | {r['one_process'] / r['one']:.2f}x "
            f"| {r['workers']:.2f} | {r['workers'] / r['one']:.2f}x "
            f"| {r['share']:.2f} | {r['share'] / r['one']:.2f}x |"
        )
    contention = median([r["workers"] / r["share"] for r in timed])
    print(
        f"\nThe {workers} processes side by side take {contention:.2f}x the wall of one "
        f"worker's share ({share} seeds) alone in one process (median over rounds)."
    )
    seeds, worst = _agreement(cfg, timed[-1], population)
    J = float(timed[0]["single"].log["J"].iloc[-1])
    print(
        f"\nMedian ratio {median([r['one_process'] / r['one'] for r in timed]):.2f}x in one "
        f"process, {median([r['workers'] / r['one'] for r in timed]):.2f}x in {workers} (one "
        f"per usable CPU). Members {', '.join(map(str, seeds))} against single runs of their "
        f"seeds, in one process and in {workers}: largest relative difference "
        f"{worst['logs']:.3g} in the logged figures, {worst['theta']:.3g} in theta (of its "
        f"largest entry; element by element {worst['theta_element']:.3g}, in the weights "
        f"the readout does not see). Seed 0's last J {J:.10g}; {previous}'s "
        f"{old[previous]['J']:.10g}, {baseline}'s {old[baseline]['J']:.10g}."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="JSON config (default: the embedded default)")
    parser.add_argument("--methods", nargs="+", default=["fd", "param-shift", "autograd"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--population", type=int, default=64, help="seeds of the population")
    parser.add_argument("--baseline", default=BASELINE, help="an older revision to compare with")
    parser.add_argument("--previous", default=PREVIOUS, help="the previous release's revision")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of this tree's walls")
    parser.add_argument("--skip-methods", action="store_true", help="only the speed table")
    parser.add_argument("--skip-speed", action="store_true", help="only the methods table")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    overrides = [*args.set, f"train.seed={args.seed}"]
    if args.worker:
        print(json.dumps(_measure(args.config, overrides)))
        return
    from lqrl.config import load_config

    if not args.skip_methods:
        base = load_config(args.config, overrides) if args.config else None
        _methods(base, overrides, args.methods)
    if not args.skip_speed:
        revisions = (args.previous, args.baseline)
        _speed(args.config, overrides, args.population, revisions, args.rounds)


if __name__ == "__main__":
    main()
