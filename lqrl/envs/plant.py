"""The ACC plant (eq. 1-4): one batched, differentiable Euler step, shared by rollout and env.

The plant integrates the physical quantities gap d [m], lead speed v_l [m/s] and ego speed
v_e [m/s]; the paper's state x = (z, v_r, v_e), z = d - (d0 + h v_e), v_r = v_l - v_e (eq. 1), is
derived from them. Euler on (d, v_e) is Euler on eq. 2-4 exactly: d' = d + dt (v_l - v_e) and
v_e' = v_e + dt u give z' = z + dt (v_r - h u) (eq. 2) and v_r' = v_r + dt (a_l - u) (eq. 3).

Physical limits the linear model ignores: neither car reverses (a lead profile that would is
stopped at 0 and its effective a_l is logged; the ego's speed is floored at 0), and a collision
(d <= 0 after a step) is flagged and freezes that episode for the rest of the rollout.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from lqrl.config import Config, RewardConfig
from lqrl.lyapunov import Candidate, Shield, make_candidate

__all__ = ["Plant", "PlantState", "StepLog"]


@dataclass(frozen=True)
class PlantState:
    """Per-episode plant state, tensors [B]: gap d [m], speeds v_l, v_e [m/s], the previous
    control u_prev [m/s^2] (for the jerk term of eq. 9) and the collision flag."""

    d: Tensor
    v_l: Tensor
    v_e: Tensor
    u_prev: Tensor
    collided: Tensor


@dataclass(frozen=True)
class StepLog:
    """What one step logs, tensors [B] (SI units): the state the control was applied in, the
    applied control, the effective lead acceleration, V and V_dot of the configured candidate,
    the penalty (eq. 8), the reward (eq. 9), whether the step counted (`alive`), the collision flag
    after the step and the shield's flags (False when the shield is off)."""

    z: Tensor
    v_r: Tensor
    v_e: Tensor
    d: Tensor
    v_l: Tensor
    u: Tensor
    a_l: Tensor
    V: Tensor
    V_dot: Tensor
    penalty: Tensor
    reward: Tensor
    alive: Tensor
    collided: Tensor
    shield_active: Tensor
    shield_feasible: Tensor


@dataclass(frozen=True)
class Plant:
    """The configured plant: limits, Lyapunov candidate, optional shield and reward (eq. 9).

    The reward of a counted step is r_t = -w_z z^2 - w_a u^2 - w_j (u - u_prev)^2 (u_prev = 0
    before the first step); a step after a collision gives -collision_penalty, a step past the
    end of a recorded profile gives 0. A return is the plain sum of r_t over steps (no dt).
    """

    dt: float
    h: float
    d0: float
    u_min: float
    u_max: float
    candidate: Candidate
    reward: RewardConfig
    shield: Shield | None

    @classmethod
    def from_config(cls, cfg: Config, shield: bool | None = None) -> Plant:
        """The plant of `cfg`; `shield` overrides `cfg.lyapunov.shield.enabled`."""
        candidate = make_candidate(cfg)
        use_shield = cfg.lyapunov.shield.enabled if shield is None else shield
        p = cfg.plant
        return cls(
            dt=p.dt,
            h=p.h,
            d0=p.d0,
            u_min=p.u_min,
            u_max=p.u_max,
            candidate=candidate,
            reward=cfg.reward,
            shield=Shield.from_config(cfg, candidate) if use_shield else None,
        )

    def initial(self, x0: Tensor) -> PlantState:
        """The plant state at x0 = [B, 3] (z0, v_r0, v_e0)."""
        z, v_r, v_e = x0.unbind(-1)
        return PlantState(
            d=z + self.d0 + self.h * v_e,
            v_l=v_r + v_e,
            v_e=v_e,
            u_prev=torch.zeros_like(z),
            collided=torch.zeros_like(z, dtype=torch.bool),
        )

    def observe(self, s: PlantState) -> Tensor:
        """x = [B, 3] = (z, v_r, v_e) (eq. 1)."""
        return torch.stack((s.d - self.d0 - self.h * s.v_e, s.v_l - s.v_e, s.v_e), dim=-1)

    def step(
        self,
        s: PlantState,
        u_raw: Tensor,
        a_l: Tensor,
        v_l_next: Tensor | None = None,
        valid: Tensor | None = None,
    ) -> tuple[StepLog, PlantState]:
        """Apply the control u_raw [m/s^2] (clipped to [u_min, u_max], then shielded) for dt.

        `a_l` is the lead's acceleration over the step; a replayed lead gives its next speed
        `v_l_next` instead of integrating a_l. `valid` marks episodes still inside their profile.
        """
        dt = self.dt
        x = self.observe(s)
        if v_l_next is None:
            integrated = s.v_l + dt * a_l
            a_l = torch.where(integrated < 0, -s.v_l / dt, a_l)
            v_l_next = torch.clamp(integrated, min=0.0)
        alive = ~s.collided if valid is None else ~s.collided & valid
        u = torch.clamp(u_raw, self.u_min, self.u_max)
        no = torch.zeros_like(alive)
        active, feasible = no, no
        if self.shield is not None:
            shielded = self.shield.project(x, u, a_l)
            u, active, feasible = shielded.u, shielded.active & alive, shielded.feasible
        u = torch.where(alive, u, torch.zeros_like(u))

        value = self.candidate.value(x)
        derivative = self.candidate.derivative(x, u, a_l)
        penalty = self.candidate.penalty(x, u, a_l)
        w = self.reward
        z = x[..., 0]
        r = -(w.w_z * z**2 + w.w_a * u**2 + w.w_j * (u - s.u_prev) ** 2)
        frozen = torch.full_like(r, -w.collision_penalty)
        if valid is not None:
            frozen = torch.where(valid, frozen, torch.zeros_like(r))
        reward = torch.where(alive, r, frozen)

        d_next = s.d + dt * (s.v_l - s.v_e)
        v_e_next = torch.clamp(s.v_e + dt * u, min=0.0)
        collided = s.collided | (alive & (d_next <= 0))
        nxt = replace(
            s,
            d=torch.where(alive, d_next, s.d),
            v_l=torch.where(alive, v_l_next, s.v_l),
            v_e=torch.where(alive, v_e_next, s.v_e),
            u_prev=torch.where(alive, u, s.u_prev),
            collided=collided,
        )
        log = StepLog(
            z=z,
            v_r=x[..., 1],
            v_e=s.v_e,
            d=s.d,
            v_l=s.v_l,
            u=u,
            a_l=a_l,
            V=value,
            V_dot=derivative,
            penalty=torch.where(alive, penalty, torch.zeros_like(penalty)),
            reward=reward,
            alive=alive,
            collided=collided,
            shield_active=active,
            shield_feasible=feasible,
        )
        return log, nxt
