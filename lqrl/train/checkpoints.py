"""A member's files from the batched state, and the batched state from its files.

Each member writes what a single run of its seed writes (`lqrl.agents`): config.json, agent.pt
(theta, its optimiser state as torch.optim's state dict for the policy's parameters, the
generator that draws its next update's episodes, the resolved config, the log so far) and
agent.npy, training_log.csv, all together (`lqrl.files.write_together`). `optimizer_rows`
reads the optimiser state of P members' checkpoints back into one `OptState` [P, n];
`check_resumable` refuses a checkpoint of another config.
"""

from __future__ import annotations

import copy
import inspect
import subprocess
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from torch import Tensor

from lqrl import __version__
from lqrl.agents import CHECKPOINT_FORMAT, LOG_COLUMNS, Checkpoint, checkpoint_files
from lqrl.config import Config
from lqrl.errors import InputError
from lqrl.files import write_together
from lqrl.policies import LearnedPolicy
from lqrl.train.episodes import update_generator
from lqrl.train.members import Member
from lqrl.train.update import Optimizer, OptState

__all__ = [
    "check_resumable",
    "git_commit",
    "member_checkpoint",
    "optimizer_rows",
    "save_member",
    "write_member",
]

_MOMENTS = ("exp_avg", "exp_avg_sq")


def git_commit() -> str | None:
    """The commit of the package's checkout, where it is one."""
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


def check_resumable(cfg: Config, saved: Config, path: Path) -> None:
    """Refuse to resume a run of another config (only train.episodes may change)."""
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


@cache
def param_group(optimizer: Optimizer) -> dict[str, Any]:
    """torch.optim's param group of the optimiser without "params" (its hyperparameters, as a
    run saves them): the torch class's keyword defaults with the run's own. Read from the
    class's signature, because constructing one imports torch._dynamo, 1.4 s of every
    `lqrl train` on this machine."""
    if optimizer.kind == "adam":
        made, own = torch.optim.Adam, {"betas": optimizer.betas, "eps": optimizer.eps}
    else:
        made, own = torch.optim.SGD, {}
    defaults = {
        name: parameter.default
        for name, parameter in inspect.signature(made.__init__).parameters.items()
        if parameter.default is not inspect.Parameter.empty
    }
    return {**defaults, "lr": optimizer.lr, **own}


def optimizer_dict(
    optimizer: Optimizer, policy: LearnedPolicy, state: OptState, k: int
) -> dict[str, Any]:
    """Member k's optimiser state as torch.optim's state dict over the policy's parameters
    (one entry per parameter; none before the first step or for SGD)."""
    names = policy.parameter_names
    group = {**param_group(optimizer), "params": list(range(len(names)))}
    steps = float(state.step[k])
    entries: dict[int, dict[str, Any]] = {}
    if steps > 0 and state.exp_avg is not None and state.exp_avg_sq is not None:
        moments = [policy.unflatten(m[k].detach().cpu()) for m in (state.exp_avg, state.exp_avg_sq)]
        for j in range(len(names)):
            entries[j] = {"step": torch.tensor(steps, dtype=torch.float32)}
            for key, parts in zip(_MOMENTS, moments, strict=True):
                entries[j][key] = parts[j].clone()
    return {"state": entries, "param_groups": [group]}


def optimizer_rows(
    optimizer: Optimizer,
    states: Sequence[dict[str, Any]],
    steps: Sequence[int],
    theta: Tensor,
    path: Path,
) -> OptState:
    """The `OptState` of members from their checkpoints' optimiser `states` and episodes done
    `steps` (each member has stepped once per episode done); theta [P, n] gives shapes."""
    state = optimizer.init(theta)
    step = torch.tensor([float(s) for s in steps], dtype=torch.float64, device=theta.device)
    if state.exp_avg is None:
        return OptState(step)
    moments = {key: torch.zeros_like(theta) for key in _MOMENTS}
    try:
        for k, saved in enumerate(states):
            entries = saved["state"]
            if not entries:
                continue
            for key in _MOMENTS:
                parts = [entries[j][key].reshape(-1) for j in sorted(entries)]
                moments[key][k] = torch.cat(parts).to(theta)
    except (ValueError, KeyError, TypeError, RuntimeError, IndexError, AttributeError) as err:
        raise InputError(f"{path}: damaged checkpoint: optimizer ({err})") from None
    return OptState(step, moments["exp_avg"], moments["exp_avg_sq"])


def member_checkpoint(
    member: Member, theta: Tensor, optimizer: dict[str, Any], method: str, commit: str | None
) -> Checkpoint:
    """The member's checkpoint at its last complete episode: theta [n] and the optimiser's
    state dict (`optimizer_dict`) are its rows."""
    return Checkpoint(
        format=CHECKPOINT_FORMAT,
        version=__version__,
        git_commit=commit,
        method=method,
        seed=member.seed,
        config=member.cfg.model_dump(mode="json"),
        episode=member.done,
        theta=theta.detach().cpu().clone(),
        optimizer=optimizer,
        generator=update_generator(member.seed, member.done, "episodes").get_state(),
        log=copy.deepcopy(member.rows),
        wall_s=member.wall_s,
        circuit_evals=member.evals,
    )


def write_member(member: Member, checkpoint: Checkpoint) -> None:
    """The member's config.json, agent.pt, agent.npy and training_log.csv into its folder,
    together; a write that fails is an `InputError` naming what the folder still holds."""
    if member.folder is None:
        return
    log = pd.DataFrame(checkpoint.log, columns=list(LOG_COLUMNS)).to_csv(index=False)
    config = member.cfg.model_dump_json(indent=2) + "\n"
    member.folder.mkdir(exist_ok=True)
    try:
        write_together(
            member.folder,
            {
                "config.json": lambda path: path.write_text(config, encoding="utf-8"),
                **checkpoint_files(checkpoint),
                "training_log.csv": lambda path: path.write_text(log, encoding="utf-8"),
            },
        )
    except InputError as err:
        raise InputError(
            f"{err}; stopped, {member.folder} keeps the checkpoint of episode "
            f"{max(member.written, 0)}"
        ) from None
    member.written = checkpoint.episode


def save_member(
    member: Member,
    theta: Tensor,
    optimizer: Optimizer,
    policy: LearnedPolicy,
    state: OptState,
    k: int,
    method: str,
    commit: str | None,
) -> None:
    """Member k's files at its last complete episode: theta [n] its row of the run's theta,
    its optimiser state row k of the run's `state` (`optimizer_dict`)."""
    saved = optimizer_dict(optimizer, policy, state, k)
    write_member(member, member_checkpoint(member, theta, saved, method, commit))
