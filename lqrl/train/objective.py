"""The training objective J(theta) (eq. 9-10) over a batch of episodes simulated together.

J(theta) = mean over episodes of [sum_t r_t - sum_t L_stab,t - mu sum_t max(0, -H(x_t))^2]
           - lambda mean over sampled states x of max(0, F(x, u(x))),
with r_t the plant's reward (eq. 9, its collision penalty included), L_stab,t the penalty of
eq. 8 of the plant's candidate and, when a `Barrier` is given, a collision-barrier term: H is
the safe distance left [m] (`lqrl.shield.Barrier`), so the term grows smoothly as the gap falls
below what braking can still save, and gives the gradient a signal before a collision, which
alone freezes an episode and teaches nothing. The last, the `RegionPenalty`, asks the Lyapunov
condition of states off the rollouts: F is a decrease condition at its worst lead acceleration
(> 0 where it fails), on states drawn from a level set of V, so that the set `lqrl verify` can
prove grows: the ideal plant's on (z, v_r) (`lqrl.verify.Condition`), or the certificate's own
on the plant trained for (on a lagging, delaying actuator the augmented state's,
`lqrl.verify.augmented.AugmentedCondition`, asked as `lqrl verify` bounds it: at each sampled
error, for every actuator state (a, u_{k-1}, ...) of the level set at once, by the
S-procedure; uniform draws of the actuator's state almost never reach the worst one).
With an `equilibrium` weight it adds
eta mean u(0, 0, v_e)^2 over the sampled speeds: a learned u that is not zero at the
equilibrium breaks the decrease in a neighbourhood of it as wide as that offset, which states
drawn uniformly over a level set almost never reach. A `StringPenalty`
(`lqrl.train.string_term`) subtracts the platoon term, the string stability of the policy's
linearisation. mu = lambda = 0 without a platoon term is the paper's J. The episode terms come
from one batched rollout (`lqrl.envs.rollout`), the region and platoon terms from batched
policy calls, so J is differentiable in theta whenever the controller is. Training
differentiates the unshielded plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lqrl.envs import Controller, LeadProfile, Plant, Trajectory, rollout
from lqrl.envs.rollout import Bindable, over_steps
from lqrl.shield import Barrier
from lqrl.train.string_term import StringPenalty
from lqrl.verify import Condition
from lqrl.verify.augmented import AugmentedCondition

__all__ = ["Objective", "RegionPenalty", "episode_objective"]


def episode_objective(traj: Trajectory) -> Tensor:
    """sum_t r_t - sum_t L_stab,t per episode [B] (eq. 10 before the mean)."""
    return traj.returns() - over_steps(traj.penalty)


@dataclass(frozen=True)
class RegionPenalty:
    """lambda mean_x max(0, F(x, clip(u(x)))) + eta mean_x clip(u(0, 0, v_e(x)))^2 over
    `states` [M, 3], or [K, M, 3] for K members (module docstring). For an
    `AugmentedCondition` F at the errors e = (z, v_r) is the certificate's own bound over every
    actuator state y with `core` <= V(e, y) < `level` (`AugmentedCondition.relaxed` on the
    multipliers `AugmentedCondition.multipliers`), and the states are drawn over the
    projection's level sets. `weight` is lambda, `equilibrium` eta [s^4/m^2], both in J's
    units."""

    condition: Condition | AugmentedCondition
    weight: float
    states: Tensor
    u_min: float
    u_max: float
    equilibrium: float = 0.0
    core: float = 0.0
    level: float = 0.0

    def __call__(self, controller: Controller, rows: int = 1) -> Tensor:
        """The term [rows] for a controller of `rows` parameter rows (`RowBatched`). States
        [M, 3] are seen by every row; states [K, M, 3] (one set per member of a population)
        by K consecutive groups of rows / K rows each."""
        if isinstance(controller, Bindable):
            controller = controller.bound()
        if self.states.dim() == 2:
            x = self.states.repeat(rows, 1)
        else:
            k, m = self.states.shape[:2]
            x = self.states[:, None].expand(k, rows // k, m, 3).reshape(-1, 3)
        seen = x
        if self.equilibrium:
            # One policy call: every state, then its speed at the equilibrium.
            rest = torch.cat((torch.zeros_like(x[:, :2]), x[:, 2:]), -1)
            seen = torch.cat((x.reshape(rows, -1, 3), rest.reshape(rows, -1, 3)), 1)
        u = torch.clamp(controller(seen.reshape(-1, 3)), self.u_min, self.u_max).to(x.dtype)
        if self.equilibrium:
            u, u_rest = u.reshape(rows, 2, -1).unbind(1)
            u = u.reshape(-1)
        if isinstance(self.condition, AugmentedCondition):
            nus = self.condition.multipliers()
            f = self.condition.relaxed(x[:, :2], u, self.core, self.level, nus)
        else:
            f = self.condition.value(x[:, :2], u)
        term = self.weight * torch.relu(f.reshape(rows, -1)).mean(1)
        if self.equilibrium:
            term = term + self.equilibrium * (u_rest**2).mean(1)
        return term


@dataclass(frozen=True)
class Objective:
    """J (eq. 10) on `plant`, with the collision-barrier term of weight `barrier_weight`
    [1/m^2] when `barrier` is given, the `region` term and the `platoon` term when given
    (module docstring)."""

    plant: Plant
    barrier: Barrier | None = None
    barrier_weight: float = 0.0
    region: RegionPenalty | None = None
    platoon: StringPenalty | None = None

    def region_term(self, controller: Controller, rows: int = 1) -> Tensor:
        """The region term [rows] (zeros without one)."""
        if self.region is None:
            return torch.zeros(rows, dtype=torch.float64)
        return self.region(controller, rows)

    def platoon_term(self, controller: Controller, rows: int = 1) -> Tensor:
        """The platoon term [rows] (zeros without one)."""
        if self.platoon is None:
            return torch.zeros(rows, dtype=torch.float64)
        return self.platoon(controller, rows)

    def barrier_term(self, traj: Trajectory) -> Tensor:
        """mu sum_t max(0, -H(x_t))^2 over counted steps, per episode [B]."""
        if self.barrier is None or self.barrier_weight == 0:
            return torch.zeros_like(traj.z[0])
        shortfall = torch.relu(-self.barrier(traj.state())) * traj.alive
        return self.barrier_weight * over_steps(shortfall**2)

    def per_episode(self, traj: Trajectory) -> Tensor:
        """J's summand per episode [B]."""
        return episode_objective(traj) - self.barrier_term(traj)

    def rollout(self, controller: Controller, x0: Tensor, lead: LeadProfile) -> Trajectory:
        """The episodes x0 [B, 3] under `controller` on the objective's plant."""
        return rollout(controller, self.plant, x0, lead)

    def rows(
        self, controller: Controller, x0: Tensor, lead: LeadProfile, rows: int
    ) -> tuple[Tensor, Trajectory, Tensor, Tensor]:
        """(J [rows], trajectory, region term [rows], barrier term [rows]) of a controller of
        `rows` parameter rows (`RowBatched`) over x0 [rows * B, 3], row-major: each row's J
        over its own B episodes, less its region and platoon terms (zeros without them); the
        barrier term is the mean of `barrier_term` over each row's episodes (inside J)."""
        traj = self.rollout(controller, x0, lead)
        barrier = self.barrier_term(traj)
        J = (episode_objective(traj) - barrier).reshape(rows, -1).mean(1)
        region = self.region_term(controller, rows).to(J)
        J = J - region - self.platoon_term(controller, rows).to(J)
        return J, traj, region, barrier.reshape(rows, -1).mean(1)

    def __call__(
        self, controller: Controller, x0: Tensor, lead: LeadProfile
    ) -> tuple[Tensor, Trajectory]:
        """(J, trajectory): J the mean of `per_episode` over the batch x0 [B, 3], less the
        region and platoon terms; `rows` of one row."""
        J, traj, _, _ = self.rows(controller, x0, lead, 1)
        return J[0], traj
