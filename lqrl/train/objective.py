"""The training objective J(theta) (eq. 9-10) over a batch of episodes simulated together.

J(theta) = mean over episodes of [sum_t r_t - sum_t L_stab,t - mu sum_t max(0, -H(x_t))^2],
with r_t the plant's reward (eq. 9, its collision penalty included), L_stab,t the penalty of
eq. 8 of the plant's candidate and, when a `Barrier` is given, a collision-barrier term: H is
the safe distance left [m] (`lqrl.shield.Barrier`), so the term grows smoothly as the gap falls
below what braking can still save, and gives the gradient a signal before a collision, which
alone freezes an episode and teaches nothing. mu = 0 is the paper's J. All terms come from one
batched rollout (`lqrl.envs.rollout`), so J is differentiable in theta whenever the controller
is. Training differentiates the unshielded plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lqrl.envs import Controller, LeadProfile, Plant, Trajectory, rollout
from lqrl.shield import Barrier

__all__ = ["Objective", "episode_objective"]


def episode_objective(traj: Trajectory) -> Tensor:
    """sum_t r_t - sum_t L_stab,t per episode [B] (eq. 10 before the mean)."""
    return traj.returns() - traj.penalty.sum(0)


@dataclass(frozen=True)
class Objective:
    """J (eq. 10) on `plant`, with the collision-barrier term of weight `barrier_weight`
    [1/m^2] when `barrier` is given (see the module docstring)."""

    plant: Plant
    barrier: Barrier | None = None
    barrier_weight: float = 0.0

    def barrier_term(self, traj: Trajectory) -> Tensor:
        """mu sum_t max(0, -H(x_t))^2 over counted steps, per episode [B]."""
        if self.barrier is None or self.barrier_weight == 0:
            return torch.zeros_like(traj.z[0])
        shortfall = torch.relu(-self.barrier(traj.state())) * traj.alive
        return self.barrier_weight * (shortfall**2).sum(0)

    def per_episode(self, traj: Trajectory) -> Tensor:
        """J's summand per episode [B]."""
        return episode_objective(traj) - self.barrier_term(traj)

    def __call__(
        self, controller: Controller, x0: Tensor, lead: LeadProfile
    ) -> tuple[Tensor, Trajectory]:
        """(J, trajectory): J the mean of `per_episode` over the batch x0 [B, 3]."""
        traj = rollout(controller, self.plant, x0, lead)
        return self.per_episode(traj).mean(), traj
