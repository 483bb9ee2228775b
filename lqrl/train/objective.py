"""The training objective J(theta) (eq. 9-10) over a batch of episodes simulated together.

J(theta) = mean over episodes of [sum_t r_t - sum_t L_stab,t], with r_t the plant's reward
(eq. 9, its collision penalty included) and L_stab,t the penalty of eq. 8 of the plant's
candidate. Both come from one batched rollout (`lqrl.envs.rollout`), so J is differentiable in
theta whenever the controller is. Training differentiates the unshielded plant.
"""

from __future__ import annotations

from torch import Tensor

from lqrl.envs import Controller, LeadProfile, Plant, Trajectory, rollout

__all__ = ["episode_objective", "objective"]


def episode_objective(traj: Trajectory) -> Tensor:
    """sum_t r_t - sum_t L_stab,t per episode [B] (eq. 10 before the mean)."""
    return traj.returns() - traj.penalty.sum(0)


def objective(
    controller: Controller, plant: Plant, x0: Tensor, lead: LeadProfile
) -> tuple[Tensor, Trajectory]:
    """(J, trajectory): J the mean of `episode_objective` over the batch x0 [B, 3]."""
    traj = rollout(controller, plant, x0, lead)
    return episode_objective(traj).mean(), traj
