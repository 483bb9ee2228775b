"""The training objective J(theta) (eq. 9-10) over a batch of episodes simulated together.

J(theta) = mean over episodes of [sum_t r_t - sum_t L_stab,t], with r_t the reward of eq. 9
(w_z, w_a, w_j and the collision penalty from `cfg.reward`) and L_stab,t the penalty of eq. 8
of the configured candidate. Both come from one batched rollout (`lqrl.envs.rollout`), so J is
differentiable in theta whenever the controller is.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from lqrl.config import Config
from lqrl.envs import LeadProfile, Trajectory, rollout
from lqrl.envs.rollout import Controller
from lqrl.lyapunov import make_candidate

__all__ = ["Summary", "episode_objective", "objective", "slice_episodes", "summarize"]


def episode_objective(traj: Trajectory) -> Tensor:
    """sum_t r_t - sum_t L_stab,t per episode [B] (eq. 10 before the mean)."""
    return traj.reward.sum(0) - traj.penalty.sum(0)


def objective(
    controller: Controller, x0: Tensor, lead: LeadProfile, cfg: Config
) -> tuple[Tensor, Trajectory]:
    """(J, trajectory): J the mean of `episode_objective` over the batch x0 [B, 3]."""
    traj = rollout(controller, x0, lead, cfg, shield=False)
    return episode_objective(traj).mean(), traj


def slice_episodes(traj: Trajectory, index: slice) -> Trajectory:
    """The trajectory of a contiguous range of episodes (batch columns)."""
    update = {}
    for f in fields(traj):
        value = getattr(traj, f.name)
        if f.name in ("x_final", "d_final", "names"):
            update[f.name] = value[index]
        elif isinstance(value, Tensor):
            update[f.name] = value[:, index]
    return replace(traj, **update)


@dataclass(frozen=True)
class Summary:
    """Batch means of one rollout: J (eq. 10), return (sum r_t), L_stab (sum of eq. 8), the share
    of counted steps violating the candidate's decrease condition, RMSE_z [m], collisions."""

    J: float
    ret: float
    stab: float
    violation: float
    rmse_z: float
    collisions: int


def summarize(traj: Trajectory, cfg: Config) -> Summary:
    """The `Summary` of a (detached) trajectory under the configured candidate."""
    with torch.no_grad():
        candidate = make_candidate(cfg)
        return Summary(
            J=float(episode_objective(traj).mean()),
            ret=float(traj.returns().mean()),
            stab=float(traj.penalty.sum(0).mean()),
            violation=float(1.0 - traj.decrease_share(candidate).mean()),
            rmse_z=float(traj.rmse_z().mean()),
            collisions=int(traj.collided[-1].sum()),
        )
