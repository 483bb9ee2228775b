"""Learning curves side by side: SB3's SAC, TD3 and PPO (`lqrl baseline`) against the quantum
policy trained by autograd and by finite differences (`lqrl train`), 3 seeds each, on the
embedded default's training episodes.

    .venv/bin/python benchmarks/learning_curves.py                       # all runs, then the report
    .venv/bin/python benchmarks/learning_curves.py --methods sac td3     # some runs (resumable)
    .venv/bin/python benchmarks/learning_curves.py --report              # table and PNG only

Every run evaluates its deterministic policy along the way exactly as `lqrl baseline` does
(`lqrl.baselines.train.Evaluator`): the return and RMSE_z on `paper`, collisions on
`hard-brake`. Env steps count every simulated plant step of every episode, the perturbed
rollouts of finite differences included; wall time is the run's own training time (one torch
thread), evaluations left out. Each run lands in `--out`/METHOD-SEED.csv and is skipped when
present; the report (`--out`/learning_curves.png and a Markdown table on stdout) gives, per
method, the median over seeds of the env steps and wall time to come within 5% of the LQR's
return on `paper`, or "not reached in N steps", and the final return, RMSE_z and collisions.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure

from lqrl.agents import load_agent
from lqrl.baselines.train import Evaluator, train_baseline
from lqrl.config import Config, apply_overrides, load_config
from lqrl.experiment import Experiment
from lqrl.train import train

BASE = Config()
"""The config every run starts from (`--config`; default: the embedded default)."""

METHODS = ("sac", "td3", "ppo", "quantum-autograd", "quantum-fd")
SEEDS = (0, 1, 2)
DRL_STEPS = 200_000
WITHIN = 0.05


def lqr_reference() -> dict[str, float]:
    """The LQR's return, RMSE_z and hard-brake collisions, measured as every run is."""
    return Evaluator(BASE)(Experiment(BASE).controller("lqr"))


def run_drl(algo: str, seed: int, steps: int) -> pd.DataFrame:
    result = train_baseline(BASE, algo, steps, None, seed=seed, eval_every=steps // 20)
    return result.curve


def run_quantum(grad: str, seed: int, every: int = 3) -> pd.DataFrame:
    cfg = apply_overrides(BASE, [f"train.grad={grad}", f"train.seed={seed}"])
    evaluator = Evaluator(cfg)
    experiment = Experiment(cfg)
    per_rollout = cfg.train.batch * experiment.training.steps
    rows: list[dict[str, float]] = []
    spent = {"eval": 0.0}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"

        def on_episode(episode: int, row: dict) -> None:
            if episode % every and episode != cfg.train.episodes:
                return
            start = time.perf_counter()
            policy, _ = load_agent(out)
            rows_per_update = 1
            if grad == "fd":
                rows_per_update += 2 * policy.n_params
            measured = evaluator(policy)
            rows.append(
                {
                    "env_steps": episode * rows_per_update * per_rollout,
                    "wall_s": row["wall_s"] - spent["eval"],
                    **measured,
                }
            )
            spent["eval"] += time.perf_counter() - start

        train(cfg, out, progress=False, on_episode=on_episode)
    return pd.DataFrame(rows)


def first_within(curve: pd.DataFrame, target: float) -> tuple[float, float] | None:
    """(env steps, wall s) of the first evaluation within WITHIN of the target return."""
    close = curve[curve["return"] >= target * (1 + WITHIN)]
    if close.empty:
        return None
    row = close.iloc[0]
    return float(row["env_steps"]), float(row["wall_s"])


def report(folder: Path) -> None:
    lqr = lqr_reference()
    target = lqr["return"]
    curves = {
        path.stem: pd.read_csv(path) for path in sorted(folder.glob("*.csv")) if "-" in path.stem
    }
    fig = Figure(figsize=(12, 8), layout="constrained")
    axes = fig.subplots(2, 2)
    colours = {m: f"C{i}" for i, m in enumerate(METHODS)}
    print(
        f"| method | seeds | env steps to within {WITHIN:.0%} of the LQR's return | wall [s] to "
        "it | final return | final RMSE_z [m] | final hard-brake collisions |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for method in METHODS:
        runs = {name: c for name, c in curves.items() if name.rsplit("-", 1)[0] == method}
        if not runs:
            continue
        for i, curve in enumerate(runs.values()):
            label = method if i == 0 else None
            for col, x in enumerate(("env_steps", "wall_s")):
                axes[0, col].plot(curve[x], curve["return"], color=colours[method], label=label)
                axes[1, col].plot(curve[x], curve["collisions"], color=colours[method])
        reached = [first_within(c, target) for c in runs.values()]
        hits = [r for r in reached if r is not None]
        most = max(float(c["env_steps"].iloc[-1]) for c in runs.values())
        if len(hits) * 2 > len(reached):
            steps = f"{np.median([h[0] for h in hits]):,.0f} ({len(hits)}/{len(reached)})"
            wall = f"{np.median([h[1] for h in hits]):.0f}"
        else:
            steps, wall = f"not reached in {most:,.0f} steps ({len(hits)}/{len(reached)})", "n/a"
        finals = pd.DataFrame([c.iloc[-1] for c in runs.values()])
        print(
            f"| {method} | {len(runs)} | {steps} | {wall} | {finals['return'].median():.6g} "
            f"| {finals['rmse_z'].median():.4f} | {finals['collisions'].median():.0f} |"
        )
    for col, x in enumerate(("env steps", "training wall time [s]")):
        top, bottom = axes[0, col], axes[1, col]
        top.axhline(target, color="k", ls="--", lw=1, label="LQR")
        bottom.axhline(lqr["collisions"], color="k", ls="--", lw=1)
        top.set_yscale("symlog", linthresh=100)
        top.set_ylabel("return on paper")
        bottom.set_ylabel("collisions on hard-brake (8 episodes)")
        for ax in (top, bottom):
            ax.set_xscale("log")
            ax.set_xlabel(x)
    axes[0, 0].legend(fontsize=8)
    fig.savefig(folder / "learning_curves.png", dpi=90)
    print(
        f"\nLQR: return {target:.4g}, RMSE_z {lqr['rmse_z']:.4f} m, hard-brake collisions "
        f"{lqr['collisions']:.0f}; wrote {folder / 'learning_curves.png'}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--steps", type=int, default=DRL_STEPS, help="env steps of DRL runs")
    parser.add_argument("--out", default="runs/curves")
    parser.add_argument("--report", action="store_true", help="only the table and the PNG")
    parser.add_argument("--config", help="base config (default: the embedded default)")
    args = parser.parse_args()
    global BASE
    BASE = load_config(args.config)
    torch.set_num_threads(1)
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    if not args.report:
        for method in args.methods:
            for seed in args.seeds:
                path = folder / f"{method}-{seed}.csv"
                if path.exists():
                    continue
                if method.startswith("quantum-"):
                    curve = run_quantum(method.removeprefix("quantum-"), seed)
                else:
                    curve = run_drl(method, seed, args.steps)
                curve.to_csv(path, index=False)
                last = curve.iloc[-1]
                print(f"{path.name}: {last.to_dict()}", flush=True)
    report(folder)


if __name__ == "__main__":
    main()
