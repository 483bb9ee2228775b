"""The trainer behind `lqrl train` (section III-F): one gradient step of J (eq. 10) per episode.

Each training episode draws a batch of `train.batch` initial states from `train.init` (one
seeded torch.Generator per run, also used for the policy's initial weights and SPSA's
directions), rolls them out together for `train.duration` s, estimates dJ/dtheta by
`train.grad` and takes one Adam or SGD (eq. 16) step that increases J, the gradient's norm
clipped to `train.clip`.

Outputs in the run directory, each written to a temporary name and renamed:
`agent.npy` (theta, float64), `agent.pt` (the resumable checkpoint: policy and optimiser state
dicts, generator state, resolved config, seed, gradient method, package version, git commit,
the log so far; read with weights_only=True), `training_log.csv` (one row per episode) and
`config.json` (the resolved config). A checkpoint is written after every episode, so the files
on disk are always those of the last complete one: a non-finite J or gradient stops training
and leaves them as they are, Ctrl-C leaves a checkpoint that `resume=True` continues to the
same result as an uninterrupted run.
"""

from __future__ import annotations

import copy
import math
import pickle
import subprocess
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from tqdm import tqdm

from lqrl import __version__
from lqrl.config import Config, config_from_dict
from lqrl.envs import evaluate, make_episodes
from lqrl.errors import InputError
from lqrl.files import atomic_path
from lqrl.policies import LearnedPolicy, LQRController, ZeroController, make_policy
from lqrl.train.gradients import gradient
from lqrl.train.objective import summarize

__all__ = [
    "CHECKPOINT_FORMAT",
    "LOG_COLUMNS",
    "TrainResult",
    "evaluate_policy",
    "load_agent",
    "load_checkpoint",
    "train",
    "training_config",
]

CHECKPOINT_FORMAT = "lqrl-agent/1"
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
"""training_log.csv: per episode, at theta before its update and as batch means: J (eq. 10),
return (sum r_t), L_stab (sum of eq. 8), the share of steps violating the decrease condition,
RMSE_z [m], the gradient's norm before clipping; wall_s [s] and circuit_evals run totals."""

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


@dataclass(frozen=True)
class TrainResult:
    """The trained policy, its log, the resolved config and why training stopped early (None:
    it ran every episode; otherwise a one-line reason)."""

    policy: LearnedPolicy
    log: pd.DataFrame
    config: Config
    stopped: str | None


def training_config(cfg: Config) -> Config:
    """The config of training episodes: `train.init` and `train.duration` in the plant's place."""
    data = cfg.model_dump()
    if cfg.train.init is not None:
        data["plant"]["init"]["ranges"] = data["train"]["init"]
    if cfg.train.duration is not None:
        data["plant"]["duration"] = cfg.train.duration
    try:
        return config_from_dict(data)
    except InputError as err:
        raise InputError(f"train.init/train.duration as the plant's: {err}") from None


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


def _write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    try:
        with atomic_path(path) as tmp:
            write(tmp)
    except OSError as err:
        raise InputError(f"{path}: cannot write ({err.strerror or err})") from None


def _write_run(out: Path, checkpoint: dict[str, Any], policy: LearnedPolicy) -> None:
    """agent.pt, agent.npy and training_log.csv of one checkpoint (the policy holds its theta)."""
    _write_atomic(out / "agent.pt", lambda p: torch.save(checkpoint, p))
    policy.save(out / "agent.npy")
    log = pd.DataFrame(checkpoint["log"], columns=list(LOG_COLUMNS))
    _write_atomic(out / "training_log.csv", lambda p: log.to_csv(p, index=False))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """An agent.pt written by `train` (weights_only=True); anything else is an `InputError`."""
    path = Path(path)
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(f"{path}: no such checkpoint") from None
    except (
        OSError,
        RuntimeError,
        EOFError,
        ValueError,
        # A non-zip file goes to the legacy unpickler, which fails in whatever way its bytes
        # happen to lead it: an unknown opcode, a missing memo key, a bad index.
        KeyError,
        IndexError,
        TypeError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
    ):
        raise InputError(f"{path}: not a readable lqrl checkpoint (truncated or foreign)") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not an lqrl agent checkpoint (expected {CHECKPOINT_FORMAT})")
    return checkpoint


def _policy_from_checkpoint(
    checkpoint: dict[str, Any], path: Path, device: str = "cpu"
) -> tuple[LearnedPolicy, Config]:
    cfg = config_from_dict(checkpoint["config"])
    policy = make_policy(cfg, dtype=_DTYPES[cfg.train.dtype]).to(device)
    try:
        policy.load_state_dict(checkpoint["policy"])
    except (KeyError, RuntimeError) as err:
        reason = str(err).splitlines()[0]
        raise InputError(f"{path}: policy state does not match its config ({reason})") from None
    return policy, cfg


def load_agent(path: str | Path, device: str = "cpu") -> tuple[LearnedPolicy, Config]:
    """The trained policy and its config from a run directory or its agent.pt."""
    path = Path(path)
    if path.is_dir():
        path = path / "agent.pt"
    return _policy_from_checkpoint(load_checkpoint(path), path, device)


def evaluate_policy(
    policy: LearnedPolicy, cfg: Config, device: str = "cpu"
) -> list[dict[str, Any]]:
    """`lqrl.envs.evaluate` rows for the policy, the LQR and the zero controller on the
    configured evaluation episodes (`plant.init`, `scenario`; one episode unless ranges)."""
    x0, lead = make_episodes(cfg, dtype=policy.theta().dtype, device=device)
    controllers = {"lqrl": policy, "lqr": LQRController(cfg), "zero": ZeroController()}
    return evaluate(controllers, x0, lead, cfg)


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
    if method == "param-shift" and cfg.policy.kind != "quantum":
        raise InputError(
            "train.grad=param-shift differentiates a circuit; policy.kind=mlp has none"
        )
    dtype = _DTYPES[tc.dtype]
    episodes_cfg = training_config(cfg)
    # Bad scenario settings (an unreadable CSV, a batch that does not tile the recordings)
    # surface here, before anything is written; a throwaway generator keeps the run's draws.
    try:
        make_episodes(episodes_cfg, tc.batch, torch.Generator().manual_seed(0), dtype)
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
    diff_method = "parameter-shift" if method == "param-shift" else "backprop"
    policy = make_policy(cfg, diff_method=diff_method, dtype=dtype, generator=generator).to(device)
    params = [p for _, p in policy.theta_parameters()]
    if tc.optimizer == "adam":
        optimizer: torch.optim.Optimizer = torch.optim.Adam(params, lr=tc.lr)
    else:
        optimizer = torch.optim.SGD(params, lr=tc.lr)

    checkpoint: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": __version__,
        "git_commit": _git_commit(),
        "method": method,
        "seed": tc.seed,
        "config": cfg.model_dump(mode="json"),
    }
    rows: list[dict[str, Any]] = []
    start, wall_before, evals = 0, 0.0, 0
    if resume:
        if out_dir is None:
            raise InputError("--resume needs --out, the run directory to continue")
        saved = load_checkpoint(out_dir / "agent.pt")
        _, saved_cfg = _policy_from_checkpoint(saved, out_dir / "agent.pt", device)
        _check_resumable(cfg, saved_cfg, out_dir / "agent.pt")
        policy.load_state_dict(saved["policy"])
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
            "policy": {k: v.detach().cpu().clone() for k, v in policy.state_dict().items()},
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
        text = cfg.model_dump_json(indent=2) + "\n"
        _write_atomic(out_dir / "config.json", lambda p: p.write_text(text, encoding="utf-8"))
    good = snapshot(start, wall_before)
    if out_dir is not None and not resume:
        _write_run(out_dir, good, policy)

    stopped: str | None = None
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
            x0, lead = make_episodes(episodes_cfg, tc.batch, generator, dtype, device)
            est = gradient(
                method,
                policy,
                x0,
                lead,
                episodes_cfg,
                fd_mode=tc.fd_mode,
                fd_step=tc.fd_step,
                spsa_samples=tc.spsa_samples,
                generator=generator,
            )
            norm = float(est.grad.norm())
            if not (math.isfinite(est.J) and math.isfinite(norm)):
                stopped = (
                    f"episode {episode + 1}: J = {est.J} or its gradient (norm {norm}) is not "
                    f"finite; stopped, keeping the checkpoint of episode {episode}"
                )
                break
            scale = 1.0 if tc.clip is None or norm <= tc.clip else tc.clip / norm
            optimizer.zero_grad(set_to_none=False)
            # The optimisers minimise: descend -J.
            for p, g in zip(params, policy.unflatten(est.grad[None]), strict=True):
                p.grad = -scale * g[0]
            optimizer.step()
            evals += est.circuit_evals
            summary = summarize(est.traj, episodes_cfg)
            row = {
                "episode": episode + 1,
                "J": summary.J,
                "return": summary.ret,
                "L_stab": summary.stab,
                "violation_share": summary.violation,
                "rmse_z": summary.rmse_z,
                "grad_norm": norm,
                "wall_s": wall_before + time.perf_counter() - began,
                "circuit_evals": evals,
            }
            rows.append(row)
            good = snapshot(episode + 1, row["wall_s"])
            if out_dir is not None:
                _write_run(out_dir, good, policy)
            bar.update()
            bar.set_postfix(J=f"{summary.J:.4g}", rmse_z=f"{summary.rmse_z:.3g}")
            if on_episode is not None:
                on_episode(episode + 1, row)
    except KeyboardInterrupt:
        stopped = f"interrupted after episode {good['episode']}; continue with --resume"
        # An interrupt inside an update may leave theta half-stepped: back to the last good one,
        # and rewrite the files as one set (the interrupt may have come between two of them).
        policy.load_state_dict(good["policy"])
        if out_dir is not None:
            _write_run(out_dir, good, policy)
    finally:
        bar.close()
    log = pd.DataFrame(good["log"], columns=list(LOG_COLUMNS))
    return TrainResult(policy=policy, log=log, config=cfg, stopped=stopped)
