"""The trainer behind `lqrl train` (section III-F): one gradient step of J (eq. 10) per episode.

Each training episode draws a batch of `train.batch` initial states from `train.init` (one
seeded torch.Generator per run, also used for the policy's initial weights and SPSA's
directions), rolls them out together for `train.duration` s, estimates dJ/dtheta by
`train.grad` and takes one Adam or SGD (eq. 16) step that increases J, the gradient's norm
clipped to `train.clip`.

Outputs in the run directory, each written to a temporary name and renamed (`lqrl.agents`):
`agent.npy` (theta, float64), `agent.pt` (the resumable checkpoint: theta, optimiser state,
generator state, resolved config, seed, gradient method, package version, git commit, the log so
far; read with weights_only=True), `training_log.csv` (one row per episode) and `config.json`
(the resolved config). A checkpoint is written after every episode, so the files on disk are
always those of the last complete one: a non-finite J or gradient stops training and leaves them
as they are, Ctrl-C leaves a checkpoint that `resume=True` continues to the same result as an
uninterrupted run. Why training stopped is a `StopReason`.
"""

from __future__ import annotations

import copy
import math
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from tqdm import tqdm

from lqrl import __version__
from lqrl.agents import (
    CHECKPOINT_FORMAT,
    DTYPES,
    load_checkpoint,
    policy_from_checkpoint,
    save_checkpoint,
    save_theta,
)
from lqrl.config import Config, GradMethod
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import atomic_path
from lqrl.policies import LearnedPolicy
from lqrl.quantum import DiffMethod
from lqrl.results import evaluate, measure
from lqrl.train.gradients import gradient

__all__ = ["LOG_COLUMNS", "StopReason", "TrainResult", "evaluate_policy", "train"]

LOG_COLUMNS = (
    "episode",
    "J",
    "return",
    "L_stab",
    "violation_share",
    "rmse_z",
    "grad_norm",
    "wall_s",
    "circuit_evals",
)
"""training_log.csv: per episode, at theta before its update, over the episode's batch: J (eq. 10)
and the metrics `return`, `L_stab`, `violation_share` and `rmse_z` (`lqrl.results.METRICS`), the
gradient's norm before clipping; wall_s [s] and circuit_evals run totals."""

_MEASURED = ("return", "L_stab", "violation_share", "rmse_z")


class StopReason(Enum):
    """Why `train` returned."""

    COMPLETED = "completed"
    """Every configured episode ran."""
    INTERRUPTED = "interrupted"
    """Ctrl-C: the files hold the last complete episode; `--resume` continues."""
    NOT_FINITE = "not finite"
    """J or its gradient was NaN or Inf: the files hold the last good episode."""


@dataclass(frozen=True)
class TrainResult:
    """The trained policy, its log, the resolved config, why training stopped and, unless it
    completed, a one-line account of it."""

    policy: LearnedPolicy
    log: pd.DataFrame
    config: Config
    stop: StopReason
    note: str | None = None


def evaluate_policy(
    policy: LearnedPolicy, experiment: Experiment, device: str = "cpu"
) -> list[dict[str, Any]]:
    """`lqrl.results.evaluate` rows for the policy ("lqrl"), the LQR and the zero controller
    on the experiment's evaluation episodes and plant."""
    x0, lead = experiment.evaluation.draw(dtype=policy.dtype, device=device)
    controllers = {"lqrl": policy, "lqr": experiment.controller("lqr")}
    controllers["zero"] = experiment.controller("zero")
    return evaluate(controllers, experiment.plant, x0, lead, experiment.judges)


def _git_commit() -> str | None:
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None


def _write_text(path: Path, text: str) -> None:
    try:
        with atomic_path(path) as tmp:
            tmp.write_text(text, encoding="utf-8")
    except OSError as err:
        raise InputError(f"{path}: cannot write ({err.strerror or err})") from None


def _write_run(out: Path, checkpoint: dict[str, Any], policy: LearnedPolicy) -> None:
    """agent.pt, agent.npy and training_log.csv of one checkpoint (the policy holds its theta)."""
    save_checkpoint(checkpoint, out / "agent.pt")
    save_theta(policy, out / "agent.npy")
    log = pd.DataFrame(checkpoint["log"], columns=list(LOG_COLUMNS))
    _write_text(out / "training_log.csv", log.to_csv(index=False))


def _check_resumable(cfg: Config, saved: Config, path: Path) -> None:
    mine = cfg.model_dump(mode="json")
    theirs = saved.model_dump(mode="json")
    mine["train"]["episodes"] = theirs["train"]["episodes"]
    if mine != theirs:
        differs = sorted(
            f"{section}.{key}"
            for section in theirs
            for key in theirs[section]
            if mine[section][key] != theirs[section][key]
        )
        raise InputError(
            f"{path}: --resume continues a run with its own config; this one differs in "
            f"{', '.join(differs)} (only train.episodes may change)"
        )


def train(
    cfg: Config,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    device: str = "cpu",
    progress: bool | None = None,
    on_episode: Callable[[int, dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train the configured policy for `cfg.train.episodes` episodes.

    Args:
        cfg: the resolved config (its `train` and `policy` sections drive training).
        out: run directory for the outputs (created); None writes nothing.
        resume: continue the checkpoint in `out` (same config; train.episodes may grow).
        device: "cpu" or "cuda"; episodes are drawn on the CPU either way.
        progress: show the tqdm bar (None: when stderr is a terminal).
        on_episode: called after each episode's checkpoint with (episode, log row).
    """
    tc = cfg.train
    method = tc.grad
    if method == GradMethod.PARAM_SHIFT and cfg.policy.kind != "quantum":
        raise InputError(
            "train.grad=param-shift differentiates a circuit; policy.kind=mlp has none"
        )
    dtype = DTYPES[tc.dtype]
    experiment = Experiment(cfg)
    plant, episodes = experiment.plant_with(shield=False), experiment.training
    # A batch that does not tile the recordings surfaces here, before anything is written; a
    # throwaway generator keeps the run's draws.
    try:
        episodes.draw(tc.batch, torch.Generator().manual_seed(0), dtype)
    except InputError as err:
        raise InputError(f"train.batch / scenario: {err}") from None
    out_dir = Path(out) if out is not None else None
    if out_dir is not None and any(
        p.exists() and not p.is_dir() for p in (out_dir, *out_dir.parents)
    ):
        raise InputError(f"--out {out_dir}: a file stands where the run's folder would be")
    if out_dir is not None and not resume and (out_dir / "agent.pt").exists():
        raise InputError(f"{out_dir}: already holds a run; pass --resume or choose another --out")

    generator = torch.Generator().manual_seed(tc.seed)
    circuit = DiffMethod.PARAM_SHIFT if method == GradMethod.PARAM_SHIFT else DiffMethod.AUTOGRAD
    policy = experiment.policy(diff_method=circuit, dtype=dtype, generator=generator).to(device)
    params = [p for _, p in policy.theta_parameters()]
    if tc.optimizer == "adam":
        optimizer: torch.optim.Optimizer = torch.optim.Adam(params, lr=tc.lr)
    else:
        optimizer = torch.optim.SGD(params, lr=tc.lr)

    checkpoint: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": __version__,
        "git_commit": _git_commit(),
        "method": str(method),
        "seed": tc.seed,
        "config": cfg.model_dump(mode="json"),
    }
    rows: list[dict[str, Any]] = []
    start, wall_before, evals = 0, 0.0, 0
    if resume:
        if out_dir is None:
            raise InputError("--resume needs --out, the run directory to continue")
        saved = load_checkpoint(out_dir / "agent.pt")
        saved_policy, saved_cfg = policy_from_checkpoint(saved, out_dir / "agent.pt")
        _check_resumable(cfg, saved_cfg, out_dir / "agent.pt")
        policy.set_theta(saved_policy.theta())
        optimizer.load_state_dict(saved["optimizer"])
        generator.set_state(saved["generator"])
        rows = list(saved["log"])
        start = int(saved["episode"])
        wall_before, evals = float(saved["wall_s"]), int(saved["circuit_evals"])

    def snapshot(episode: int, wall: float) -> dict[str, Any]:
        return {
            **checkpoint,
            "episode": episode,
            "theta": policy.theta().cpu(),
            "optimizer": copy.deepcopy(optimizer.state_dict()),
            "generator": generator.get_state(),
            "log": copy.deepcopy(rows),
            "wall_s": wall,
            "circuit_evals": evals,
        }

    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(f"--out {out_dir}: cannot create ({err.strerror or err})") from None
        _write_text(out_dir / "config.json", cfg.model_dump_json(indent=2) + "\n")
    good = snapshot(start, wall_before)
    if out_dir is not None and not resume:
        _write_run(out_dir, good, policy)

    stop, note = StopReason.COMPLETED, None
    began = time.perf_counter()
    bar = tqdm(
        total=tc.episodes,
        initial=start,
        desc=f"train {method}",
        unit="ep",
        disable=None if progress is None else not progress,
    )
    try:
        for episode in range(start, tc.episodes):
            x0, lead = episodes.draw(tc.batch, generator, dtype, device)
            est = gradient(
                method,
                policy,
                plant,
                x0,
                lead,
                fd_mode=tc.fd_mode,
                fd_step=tc.fd_step,
                spsa_samples=tc.spsa_samples,
                generator=generator,
            )
            # The optimisers minimise: descend -J.
            for p, g in zip(params, policy.unflatten(est.grad), strict=True):
                p.grad = -g
            norm = float(torch.nn.utils.clip_grad_norm_(params, tc.clip or math.inf))
            if not (math.isfinite(est.J) and math.isfinite(norm)):
                stop = StopReason.NOT_FINITE
                note = (
                    f"episode {episode + 1}: J = {est.J} or its gradient (norm {norm}) is not "
                    f"finite; stopped, keeping the checkpoint of episode {episode}"
                )
                break
            optimizer.step()
            evals += est.circuit_evals
            measured = measure(est.traj, _MEASURED, experiment.judges)
            row = {
                "episode": episode + 1,
                "J": est.J,
                **measured,
                "grad_norm": norm,
                "wall_s": wall_before + time.perf_counter() - began,
                "circuit_evals": evals,
            }
            rows.append(row)
            good = snapshot(episode + 1, row["wall_s"])
            if out_dir is not None:
                _write_run(out_dir, good, policy)
            bar.update()
            bar.set_postfix(J=f"{est.J:.4g}", rmse_z=f"{measured['rmse_z']:.3g}")
            if on_episode is not None:
                on_episode(episode + 1, row)
    except KeyboardInterrupt:
        stop = StopReason.INTERRUPTED
        note = f"interrupted after episode {good['episode']}; continue with --resume"
        # An interrupt inside an update may leave theta half-stepped: back to the last good one,
        # and rewrite the files as one set (the interrupt may have come between two of them).
        policy.set_theta(good["theta"])
        if out_dir is not None:
            _write_run(out_dir, good, policy)
    finally:
        bar.close()
    log = pd.DataFrame(good["log"], columns=list(LOG_COLUMNS))
    return TrainResult(policy=policy, log=log, config=cfg, stop=stop, note=note)
