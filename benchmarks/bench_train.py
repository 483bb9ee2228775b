"""Training benchmark: each gradient method, then the training path's speed against a baseline.

    .venv/bin/python benchmarks/bench_train.py                      # the embedded default
    .venv/bin/python benchmarks/bench_train.py --config configs/paper.json
    .venv/bin/python benchmarks/bench_train.py --skip-methods --population 64 --rounds 3

Methods: for each, final J (training objective, last episode's batch), then on the evaluation
episodes (plant.init, scenario: the paper's 30 s run from z0 = v_r0 = 0, v0 = 20 m/s) RMSE_z,
return and collisions beside the LQR's, the training wall time and circuit evaluations.

Speed (autograd on the config): the time per step of one forward + backward of the training
objective (its rollout of train.batch episodes over train.duration), the wall time of one
seed's whole run and of a population of `--population` seeds in one batched run (in one
process, and in one worker process per usable CPU: `lqrl.train.lockstep`), each beside the
same measurement of the `--baseline` git revision (default: lqrl 0.4.0, before the rollout was
cut and populations existed), run by this script in a subprocess on a copy of that revision,
in the same command. The baseline trains P seeds as P runs, so its P-seed wall is P times its
one-seed wall (the better of two). This tree's walls, and that of one worker's share of the
population alone in one process, are timed in `--rounds` rounds, one after the other in each,
after an untimed one-episode run; the tables give their medians and each round's ratios to
one seed's wall, since this machine's speed drifts from minute to minute (its cores are a
shared host's). One intra-op thread per process
throughout (these tensors are tiny; more only add contention). Prints Markdown tables.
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

REPEATS = 5
"""Forward + backward passes timed for the per-step figure (after one untimed)."""

RUNS = 2
"""Whole one-seed runs timed; the better counts (the machine is shared)."""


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
    """(wall [s], J of the last episode) of one seed's run: the better of `RUNS`, after an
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
    return min(walls), float(result.log["J"].iloc[-1])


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


def _population(cfg, population: int, workers: int) -> tuple[float, float]:
    """(wall [s], member 0's last J) of a population run in `workers` processes."""
    from lqrl.train import train_population

    start = time.perf_counter()
    result = train_population(cfg, range(population), progress=False, workers=workers)
    return time.perf_counter() - start, float(result.members[0].log["J"].iloc[-1])


def _round(cfg, population: int, workers: int) -> dict[str, float]:
    """One seed's run, then the population in one process and in `workers`, then one worker's
    share of it alone in one process, back to back: walls [s] and the last J of seed 0 in
    each."""
    from lqrl.train import train

    start = time.perf_counter()
    single = train(cfg, progress=False)
    one = time.perf_counter() - start
    many_one, J_one = _population(cfg, population, 1)
    many, J_many = _population(cfg, population, workers)
    share, J_share = _population(cfg, -(-population // workers), 1)
    J = float(single.log["J"].iloc[-1])
    return {
        "one": one,
        "one_process": many_one,
        "workers": many,
        "share": share,
        "J": J,
        "same": J_one == J_many == J_share == J,
    }


def _speed(
    config: str | None, overrides: list[str], population: int, revision: str, rounds: int
) -> None:
    from lqrl.config import apply_overrides
    from lqrl.train import train
    from lqrl.train.trainer import resolve_workers

    print()
    old = _baseline(revision, config, overrides)
    cfg = _autograd_config(config, overrides)
    step = _per_step(cfg)
    workers = resolve_workers(None, population)
    train(apply_overrides(cfg, ["train.episodes=1"]), progress=False)
    timed = [_round(cfg, population, workers) for _ in range(rounds)]

    def median(values: list[float]) -> float:
        return statistics.median(values)

    walls = {key: median([r[key] for r in timed]) for key in ("one", "one_process", "workers")}
    rows = [
        ("per step, forward + backward [ms]", old["per_step_s"] * 1e3, step * 1e3),
        ("one seed, whole run [s]", old["one_seed_s"], walls["one"]),
        (
            f"{population} seeds, one process [s]",
            population * old["one_seed_s"],
            walls["one_process"],
        ),
        (
            f"{population} seeds, {workers} processes [s]",
            population * old["one_seed_s"],
            walls["workers"],
        ),
    ]
    print(f"| autograd, {cfg.train.episodes} episodes | {revision} | this tree | speed-up |")
    print("|---|---:|---:|---:|")
    for name, before, after in rows:
        print(f"| {name} | {before:.3g} | {after:.3g} | {before / after:.1f}x |")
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
    same = all(r["same"] for r in timed)
    print(
        f"\nMedian ratio {median([r['one_process'] / r['one'] for r in timed]):.2f}x in one "
        f"process, {median([r['workers'] / r['one'] for r in timed]):.2f}x in {workers} (one "
        f"per usable CPU); member 0's last J {'equals' if same else 'differs from'} the single "
        f"run's ({timed[0]['J']:.10g}) in every round; the baseline's last J {old['J']:.10g}."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="JSON config (default: the embedded default)")
    parser.add_argument("--methods", nargs="+", default=["fd", "param-shift", "autograd"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--population", type=int, default=64, help="seeds of the population")
    parser.add_argument("--baseline", default=BASELINE, help="git revision to compare with")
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
        _speed(args.config, overrides, args.population, args.baseline, args.rounds)


if __name__ == "__main__":
    main()
