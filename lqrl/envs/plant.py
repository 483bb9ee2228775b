"""The ACC plant (eq. 1-4): one batched, differentiable Euler step, shared by rollout and env.

The plant integrates the physical gap d and speeds v_l, v_e with the Euler steps of
`ErrorDynamics` (explicit Euler on them is explicit Euler on eq. 2-4 exactly) and derives the
paper's state x = (z, v_r, v_e) from them (eq. 1). Each step also books what the task defines
on it: the reward (eq. 9), and V, V_dot and the penalty (eq. 8) of the Lyapunov candidate.

Physical limits the linear model ignores: neither car reverses (a lead profile that would is
stopped at 0 and its effective a_l is logged; the ego's speed is floored at 0), and a collision
(d <= 0 after a step) is flagged and freezes that episode for the rest of the rollout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from lqrl.envs.dynamics import ErrorDynamics
from lqrl.envs.reward import Reward

__all__ = [
    "Filtered",
    "Linearisation",
    "LyapunovFunction",
    "Move",
    "Plant",
    "PlantState",
    "SafetyFilter",
    "StepLog",
]


class LyapunovFunction(Protocol):
    """What the plant books of a Lyapunov candidate (`lqrl.lyapunov`), per state x [B, 3]:
    V, V_dot and the penalty of eq. 8 given them."""

    def value(self, x: Tensor) -> Tensor: ...

    def derivative(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor: ...

    def penalty_of(self, value: Tensor, derivative: Tensor, a_l: Tensor) -> Tensor: ...


class Filtered(Protocol):
    """A safety filter's answer: the control it lets through, whether it changed it (`active`),
    whether every constraint it enforces could be met (`feasible`) and whether it braked beyond
    the comfort limit u_min (`emergency`), tensors [B]."""

    u: Tensor
    active: Tensor
    feasible: Tensor
    emergency: Tensor


class SafetyFilter(Protocol):
    """A filter between the controller and the plant (`lqrl.shield.Shield`)."""

    def project(self, x: Tensor, u: Tensor, a_l: Tensor) -> Filtered: ...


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
    applied control, the effective lead acceleration, V and V_dot of the plant's candidate,
    the penalty (eq. 8), the reward (eq. 9), whether the step counted (`alive`), the collision flag
    after the step and the shield's flags (False when there is no shield): it changed u, all its
    constraints could be met, it braked beyond u_min."""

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
    shield_emergency: Tensor


class Move(NamedTuple):
    """What one step applied (`Plant.advance`), tensors [B] or [T, B]: the state x [..., 3]
    the control was applied in, the gap d [m] and lead speed v_l [m/s] there, the applied u and
    the control before it u_prev [m/s^2], the effective lead acceleration a_l [m/s^2], whether
    the step counted, the collision flag after it and the shield's flags (`StepLog`)."""

    x: Tensor
    d: Tensor
    v_l: Tensor
    u: Tensor
    u_prev: Tensor
    a_l: Tensor
    alive: Tensor
    collided: Tensor
    shield_active: Tensor
    shield_feasible: Tensor
    shield_emergency: Tensor


class Linearisation(NamedTuple):
    """The derivative of `Plant.advance` (no shield) at each of a rollout's moves, in the
    coordinates s = (d, v_e, u_prev) [m, m/s, m/s^2] the control acts on (the lead's speed does
    not depend on it), by partial, tensors [T, B]: `d_d` = dd'/dd, `d_v` = dd'/dv_e,
    `v_v` = dv_e'/dv_e, `p_p` = du_prev'/du_prev, and for the applied control u `v_u` = dv_e'/du,
    `p_u` = du_prev'/du (the other partials are 0); `passes` marks where du/du_raw = 1 (the step
    counts and u_raw lies within the limits; 0 elsewhere). x = (z, v_r, v_e) (eq. 1) has
    dz/dd = 1, dz/dv_e = -h, dv_r/dv_e = -1, dv_e/dv_e = 1."""

    d_d: Tensor
    d_v: Tensor
    v_v: Tensor
    p_p: Tensor
    v_u: Tensor
    p_u: Tensor
    passes: Tensor


@dataclass(frozen=True)
class Plant:
    """The plant of eq. 1-4 at time step dt [s] with the comfort limits u_min, u_max [m/s^2]
    every controller's u is clipped to, the reward (eq. 9), the Lyapunov candidate it books and an
    optional safety filter, whose u the plant applies as it is (it may brake beyond u_min).

    A step past the end of a recorded profile gives reward 0 and counts for nothing.
    """

    dynamics: ErrorDynamics
    dt: float
    u_min: float
    u_max: float
    reward: Reward
    candidate: LyapunovFunction
    shield: SafetyFilter | None = None

    def initial(self, x0: Tensor) -> PlantState:
        """The plant state at x0 = [B, 3] (z0, v_r0, v_e0)."""
        v_e = x0[..., 2]
        return PlantState(
            d=self.dynamics.gap(x0),
            v_l=self.dynamics.lead_speed(x0),
            v_e=v_e,
            u_prev=torch.zeros_like(v_e),
            collided=torch.zeros_like(v_e, dtype=torch.bool),
        )

    def observe(self, s: PlantState) -> Tensor:
        """x = [B, 3] = (z, v_r, v_e) (eq. 1)."""
        return self.dynamics.observe(s.d, s.v_l, s.v_e)

    def step(
        self,
        s: PlantState,
        u_raw: Tensor,
        a_l: Tensor,
        v_l_next: Tensor | None = None,
        valid: Tensor | None = None,
        cut: Tensor | None = None,
        jump: Tensor | None = None,
    ) -> tuple[StepLog, PlantState]:
        """Apply the control u_raw [m/s^2] (clipped to [u_min, u_max], then shielded) for dt.

        `a_l` is the lead's acceleration over the step; a replayed lead gives its next speed
        `v_l_next` instead of integrating a_l. `valid` marks episodes still inside their profile.
        A vehicle cutting in during the step leaves the share `cut` of the gap and changes the
        lead's speed by `jump` [m/s] (`lqrl.envs.scenarios.Drawn`). The step is `advance`
        followed by `book`.
        """
        move, nxt = self.advance(s, self.observe(s), u_raw, a_l, v_l_next, valid, cut, jump)
        return self.book(move, valid), nxt

    def advance(
        self,
        s: PlantState,
        x: Tensor,
        u_raw: Tensor,
        a_l: Tensor,
        v_l_next: Tensor | None = None,
        valid: Tensor | None = None,
        cut: Tensor | None = None,
        jump: Tensor | None = None,
    ) -> tuple[Move, PlantState]:
        """The recursion of one step (`step`'s arguments; x = `observe(s)`): what was applied
        in state s and the next state. Nothing here depends on the reward or the candidate,
        so a rollout can `book` all its steps at once."""
        dt, model = self.dt, self.dynamics
        alive = ~s.collided if valid is None else ~s.collided & valid
        if v_l_next is None:
            a_l, v_l_next = model.next_lead(s.v_l, a_l, dt)
        if jump is not None:
            v_l_next = torch.clamp(v_l_next + jump, min=0.0)
        no = torch.zeros_like(alive)
        active, feasible, emergency = no, no, no
        if self.shield is None:
            u, d, v_e, u_prev, collided = self._recursion(s, u_raw, alive, cut)
        else:
            u = torch.clamp(u_raw, self.u_min, self.u_max)
            shielded = self.shield.project(x, u, a_l)
            u, feasible = shielded.u, shielded.feasible
            active, emergency = shielded.active & alive, shielded.emergency & alive
            u, d, v_e, u_prev, collided = self._recursion(s, u, alive, cut, clip=False)
        nxt = PlantState(
            d=d,
            v_l=torch.where(alive, v_l_next, s.v_l),
            v_e=v_e,
            u_prev=u_prev,
            collided=collided,
        )
        move = Move(x, s.d, s.v_l, u, s.u_prev, a_l, alive, collided, active, feasible, emergency)
        return move, nxt

    def _recursion(
        self,
        s: PlantState,
        u_raw: Tensor,
        alive: Tensor,
        cut: Tensor | None,
        clip: bool = True,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(applied u, next d, next v_e, next u_prev, collided) of one Euler step (eq. 2-4 on
        the gap and speeds): u_raw clipped to the limits (unless `clip` is False: already
        filtered), zero where the step does not count, which also keeps the state there."""
        model = self.dynamics
        u = torch.clamp(u_raw, self.u_min, self.u_max) if clip else u_raw
        u = torch.where(alive, u, torch.zeros_like(u))
        d_next = model.next_gap(s.d, s.v_l - s.v_e, self.dt)
        v_e_next = model.next_speed(s.v_e, u, self.dt)
        if cut is not None:
            d_next = d_next * cut
        collided = s.collided | (alive & (d_next <= 0))
        return (
            u,
            torch.where(alive, d_next, s.d),
            torch.where(alive, v_e_next, s.v_e),
            torch.where(alive, u, s.u_prev),
            collided,
        )

    def linearise(self, move: Move, u_raw: Tensor, cut: Tensor | None) -> Linearisation:
        """The derivative of `advance` without a shield at its moves [T, B] (stacked), given the
        controls u_raw [T, B] it was asked for and the cut-in shares it applied (None: none).
        With a = alive, c the share and the clips' masks (u_min <= u_raw <= u_max,
        v_e + dt u >= 0), `_recursion` is

            u = a clip(u_raw),  d' = a (d + dt (v_l - v_e)) c + (1 - a) d,
            v_e' = a max(0, v_e + dt u) + (1 - a) v_e,  u_prev' = a u + (1 - a) u_prev,

        and x = (d - d0 - h v_e, v_l - v_e, v_e) (eq. 1). Clips pass the gradient on their
        ends, as torch.clamp does."""
        dt, alive = self.dt, move.alive
        one, zero = torch.ones_like(move.u), torch.zeros_like(move.u)
        share = one if cut is None else cut
        moving = (move.x[..., 2] + dt * move.u >= 0).to(move.u.dtype)
        return Linearisation(
            d_d=torch.where(alive, share, one),
            d_v=torch.where(alive, -dt * share, zero),
            v_v=torch.where(alive, moving, one),
            p_p=torch.where(alive, zero, one),
            v_u=torch.where(alive, dt * moving, zero),
            p_u=torch.where(alive, one, zero),
            passes=alive & (u_raw >= self.u_min) & (u_raw <= self.u_max),
        )

    def book(self, move: Move, valid: Tensor | None = None) -> StepLog:
        """The log of `advance`'s moves, any leading shape ([B] for one step, [T, B] for a
        whole rollout): the reward (eq. 9; `valid` as given to `advance`), and V, V_dot and
        the penalty (eq. 8) of the candidate. Element by element, so booking a rollout at once
        gives the numbers booking each step would."""
        x, u, a_l, alive = move.x, move.u, move.a_l, move.alive
        z = x[..., 0]
        r = self.reward(z, u, move.u_prev)
        frozen = torch.full_like(r, -self.reward.collision_penalty)
        if valid is not None:
            frozen = torch.where(valid, frozen, torch.zeros_like(r))
        value = self.candidate.value(x)
        derivative = self.candidate.derivative(x, u, a_l)
        penalty = self.candidate.penalty_of(value, derivative, a_l)
        return StepLog(
            z=z,
            v_r=x[..., 1],
            v_e=x[..., 2],
            d=move.d,
            v_l=move.v_l,
            u=u,
            a_l=a_l,
            V=value,
            V_dot=derivative,
            penalty=torch.where(alive, penalty, torch.zeros_like(penalty)),
            reward=torch.where(alive, r, frozen),
            alive=alive,
            collided=move.collided,
            shield_active=move.shield_active,
            shield_feasible=move.shield_feasible,
            shield_emergency=move.shield_emergency,
        )
