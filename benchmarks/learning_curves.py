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
present; the report (`--out`/learning_curves.png, drawn from those CSVs alone, and a Markdown
table on stdout) gives, per method, the median over seeds of the env steps and wall time to
come within 5% of the LQR's return on `paper`, or "not reached in N steps", and the final
return, RMSE_z and collisions.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Mapping, Sequence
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


def band(runs: Sequence[pd.DataFrame], x: str, y: str) -> pd.DataFrame:
    """Per evaluation index (the same env steps in every seed of a method), the median over
    seeds of `x` and the 25th, 50th and 75th percentiles of `y` (columns x, lo, mid, hi); the
    evaluations every seed reached only."""
    n = min(len(run) for run in runs)
    xs = np.stack([run[x].to_numpy(float)[:n] for run in runs])
    ys = np.stack([run[y].to_numpy(float)[:n] for run in runs])
    lo, mid, hi = np.percentile(ys, (25, 50, 75), axis=0)
    return pd.DataFrame({"x": np.median(xs, axis=0), "lo": lo, "mid": mid, "hi": hi})


def curve_figure(curves: Mapping[str, pd.DataFrame], lqr: Mapping[str, float]) -> Figure:
    """The learning curves of the runs `curves` (METHOD-SEED -> its CSV): per method the median
    over seeds with the interquartile band shaded, against env steps (left) and training wall
    time (right); the cost -return on `paper` on a log axis (top: returns are negative and span
    four decades) and the hard-brake collisions (bottom); the LQR dashed."""
    fig = Figure(figsize=(11, 7), layout="constrained")
    axes = fig.subplots(2, 2, sharex="col")
    for i, method in enumerate(METHODS):
        runs = [c for name, c in curves.items() if name.rsplit("-", 1)[0] == method]
        if not runs:
            continue
        label = f"{method} ({len(runs)} seed{'s' if len(runs) != 1 else ''})"
        for col, x in enumerate(("env_steps", "wall_s")):
            for row, (y, sign) in enumerate((("return", -1.0), ("collisions", 1.0))):
                part = band([run.assign(**{y: sign * run[y]}) for run in runs], x, y)
                ax = axes[row, col]
                ax.plot(part["x"], part["mid"], color=f"C{i}", label=label if row == 0 else None)
                ax.fill_between(part["x"], part["lo"], part["hi"], color=f"C{i}", alpha=0.2, lw=0)
    for col, x in enumerate(("env steps", "training wall time [s]")):
        top, bottom = axes[0, col], axes[1, col]
        top.axhline(-lqr["return"], color="k", ls="--", lw=1, label="LQR")
        bottom.axhline(lqr["collisions"], color="k", ls="--", lw=1)
        top.set_yscale("log")
        top.set_ylabel("cost -return on paper")
        bottom.set_ylabel("collisions on hard-brake (8 episodes)")
        bottom.set_xlabel(x)
        for ax in (top, bottom):
            ax.set_xscale("log")
            ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].legend(fontsize=8, title="median, interquartile band", title_fontsize=8)
    return fig


def report(folder: Path) -> None:
    lqr = lqr_reference()
    target = lqr["return"]
    curves = {
        path.stem: pd.read_csv(path) for path in sorted(folder.glob("*.csv")) if "-" in path.stem
    }
    print(
        f"| method | seeds | env steps to within {WITHIN:.0%} of the LQR's return | wall [s] to "
        "it | final return | final RMSE_z [m] | final hard-brake collisions |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for method in METHODS:
        runs = {name: c for name, c in curves.items() if name.rsplit("-", 1)[0] == method}
        if not runs:
            continue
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
    curve_figure(curves, lqr).savefig(folder / "learning_curves.png", dpi=90)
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
