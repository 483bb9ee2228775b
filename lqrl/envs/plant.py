"""The ACC plant (eq. 1-4): one batched, differentiable Euler step, shared by rollout and env.

The plant integrates the physical gap d and speeds v_l, v_e with the Euler steps of
`ErrorDynamics` (explicit Euler on them is explicit Euler on eq. 2-4 exactly) and derives the
paper's state x = (z, v_r, v_e) from them (eq. 1). Each step also books what the task defines
on it: the reward (eq. 9), and V, V_dot and the penalty (eq. 8) of the Lyapunov candidate.

Between the controller and the kinematics sits the ego vehicle (`lqrl.envs.vehicle`): the
commanded u reaches the car through the actuator's delay, gains and lag, and the controller
sees the state through the sensors' errors. With the ideal actuator and exact sensors (the
paper's plant) the step is the paper's Euler step exactly, computed by the same ops as before
the vehicle existed; otherwise the state carries the achieved acceleration a and the queue of
past commands, one row per episode.

Physical limits the linear model ignores: neither car reverses (a lead profile that would is
stopped at 0 and its effective a_l is logged; the ego's speed is floored at 0), and a collision
(d <= 0 after a step) is flagged and freezes that episode for the rest of the rollout.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from lqrl.envs.dynamics import ErrorDynamics
from lqrl.envs.reward import Reward
from lqrl.envs.vehicle import IDEAL, Actuator, ActuatorRows, EgoDraw

__all__ = [
    "Filtered",
    "Linearisation",
    "LyapunovFunction",
    "Move",
    "Plant",
    "PlantState",
    "SafetyFilter",
    "StepLog",
    "VehicleLinearisation",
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
    """A filter between the controller and the plant (`lqrl.shield.Shield`): `project` gets the
    measured state x [B, 3], the (limit-clipped) control and the lead's acceleration, and the
    plant state (the commands it issued before, its own memory `bound`); `queue` is how many
    past commands it needs; `start` its memory at an episode's start [B] (None: none)."""

    queue: int

    def project(
        self, x: Tensor, u: Tensor, a_l: Tensor, s: PlantState | None = None
    ) -> Filtered: ...

    def start(self, like: Tensor) -> Tensor | None: ...


@dataclass(frozen=True)
class PlantState:
    """Per-episode plant state, tensors [B]: gap d [m], speeds v_l, v_e [m/s], the previous
    control u_prev [m/s^2] (for the jerk term of eq. 9) and the collision flag. With a vehicle
    (`lqrl.envs.vehicle`): the achieved acceleration `a` [m/s^2], the past commands `queue`
    [B, L] (u_{k-1}, ..., u_{k-L}), the episodes' actuators `rows`, and the shield's memory
    `bound` (its upper bound on a, [B]); None for the ideal plant."""

    d: Tensor
    v_l: Tensor
    v_e: Tensor
    u_prev: Tensor
    collided: Tensor
    a: Tensor | None = None
    queue: Tensor | None = None
    rows: ActuatorRows | None = None
    bound: Tensor | None = None


@dataclass(frozen=True)
class StepLog:
    """What one step logs, tensors [B] (SI units): the state the control was applied in, the
    applied control, the ego's mean acceleration over the step `a_e` (u itself for the ideal
    actuator), the effective lead acceleration, V and V_dot of the plant's candidate (along
    the achieved acceleration), the penalty (eq. 8), the reward (eq. 9), whether the step
    counted (`alive`), the collision flag after the step and the shield's flags (False when
    there is no shield): it changed u, all its constraints could be met, it braked beyond
    u_min."""

    z: Tensor
    v_r: Tensor
    v_e: Tensor
    d: Tensor
    v_l: Tensor
    u: Tensor
    a_e: Tensor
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
    the control before it u_prev [m/s^2], the ego's mean acceleration over the step a_e, the
    effective lead acceleration a_l [m/s^2], whether the step counted, the collision flag after
    it, the shield's flags (`StepLog`) and the state the controller saw, `seen` [..., 3] (x
    itself with exact sensors)."""

    x: Tensor
    d: Tensor
    v_l: Tensor
    u: Tensor
    u_prev: Tensor
    a_e: Tensor
    a_l: Tensor
    alive: Tensor
    collided: Tensor
    shield_active: Tensor
    shield_feasible: Tensor
    shield_emergency: Tensor
    seen: Tensor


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


class VehicleLinearisation(NamedTuple):
    """What the adjoint of `Plant._vehicle_recursion` needs of a rollout's moves, tensors
    [T, B] (`Plant.linearise_vehicle`): the counted steps, where du/du_raw = 1, where the ego
    keeps moving, dT/dw and the cut-in share."""

    alive: Tensor
    passes: Tensor
    moving: Tensor
    slope: Tensor
    share: Tensor


@dataclass(frozen=True)
class Plant:
    """The plant of eq. 1-4 at time step dt [s] with the comfort limits u_min, u_max [m/s^2]
    every controller's u is clipped to, the reward (eq. 9), the Lyapunov candidate it books, an
    optional safety filter, whose u the plant applies as it is (it may brake beyond u_min), and
    the ego's nominal actuator (`lqrl.envs.vehicle.Actuator`; an episode may draw its own).

    A step past the end of a recorded profile gives reward 0 and counts for nothing.
    """

    dynamics: ErrorDynamics
    dt: float
    u_min: float
    u_max: float
    reward: Reward
    candidate: LyapunovFunction
    shield: SafetyFilter | None = None
    actuator: Actuator = IDEAL

    def initial(self, x0: Tensor, ego: EgoDraw | None = None, queue: int = 0) -> PlantState:
        """The plant state at x0 = [B, 3] (z0, v_r0, v_e0), the episodes' vehicles `ego`
        (None: the nominal actuator for every episode): at rest in the actuator (a = 0, no
        command issued before), with a queue of at least `queue` past commands."""
        v_e = x0[..., 2]
        state = PlantState(
            d=self.dynamics.gap(x0),
            v_l=self.dynamics.lead_speed(x0),
            v_e=v_e,
            u_prev=torch.zeros_like(v_e),
            collided=torch.zeros_like(v_e, dtype=torch.bool),
        )
        queue = max(queue, 0 if self.shield is None else self.shield.queue)
        bound = None if self.shield is None else self.shield.start(v_e)
        if self.actuator.ideal and ego is None and queue == 0 and bound is None:
            return state
        rows = ActuatorRows.of(self.actuator, ego, v_e.shape[0], self.dt, v_e, queue)
        return replace(
            state,
            a=torch.zeros_like(v_e),
            queue=v_e.new_zeros(v_e.shape[0], rows.queue),
            rows=rows,
            bound=bound,
        )

    def observe(self, s: PlantState) -> Tensor:
        """x = [B, 3] = (z, v_r, v_e) (eq. 1)."""
        return self.dynamics.observe(s.d, s.v_l, s.v_e)

    def measure(self, s: PlantState, noise: Tensor | None = None) -> Tensor:
        """The state the controller sees: `observe(s)` plus the sensors' errors `noise` [B, 3]
        of (d, v_r, v_e) (`lqrl.envs.vehicle`), i.e. x + (e_d - h e_ve, e_vr, e_ve)."""
        x = self.observe(s)
        if noise is None:
            return x
        e_d, e_vr, e_ve = noise.to(x).unbind(-1)
        return x + torch.stack((e_d - self.dynamics.h * e_ve, e_vr, e_ve), dim=-1)

    def step(
        self,
        s: PlantState,
        u_raw: Tensor,
        a_l: Tensor,
        v_l_next: Tensor | None = None,
        valid: Tensor | None = None,
        cut: Tensor | None = None,
        jump: Tensor | None = None,
        noise: Tensor | None = None,
    ) -> tuple[StepLog, PlantState]:
        """Apply the control u_raw [m/s^2] (clipped to [u_min, u_max], then shielded) for dt.

        `a_l` is the lead's acceleration over the step; a replayed lead gives its next speed
        `v_l_next` instead of integrating a_l. `valid` marks episodes still inside their profile.
        A vehicle cutting in during the step leaves the share `cut` of the gap and changes the
        lead's speed by `jump` [m/s] (`lqrl.envs.scenarios.Drawn`); `noise` [B, 3] are the
        sensors' errors the shield sees this step. The step is `advance` followed by `book`.
        """
        x = self.measure(s, noise)
        move, nxt = self.advance(s, x, u_raw, a_l, v_l_next, valid, cut, jump, noise)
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
        noise: Tensor | None = None,
    ) -> tuple[Move, PlantState]:
        """The recursion of one step (`step`'s arguments; x = `measure(s, noise)`, the state
        the controller and the shield saw): what was applied in state s and the next state.
        Nothing here depends on the reward or the candidate, so a rollout can `book` all its
        steps at once; the move records the true state `observe(s)`."""
        dt, model = self.dt, self.dynamics
        alive = ~s.collided if valid is None else ~s.collided & valid
        if v_l_next is None:
            a_l, v_l_next = model.next_lead(s.v_l, a_l, dt)
        if jump is not None:
            v_l_next = torch.clamp(v_l_next + jump, min=0.0)
        no = torch.zeros_like(alive)
        active, feasible, emergency, bound = no, no, no, s.bound
        clip = self.shield is None
        u = u_raw
        if self.shield is not None:
            u = torch.clamp(u_raw, self.u_min, self.u_max)
            shielded = self.shield.project(x, u, a_l, s)
            u, feasible = shielded.u, shielded.feasible
            active, emergency = shielded.active & alive, shielded.emergency & alive
            bound = getattr(shielded, "bound", None)
        if s.rows is None:
            u, d, v_e, u_prev, collided = self._recursion(s, u, alive, cut, clip=clip)
            a_e, a, queue = u, None, None
        else:
            u, d, v_e, u_prev, collided, a_e, a, queue = self._vehicle_recursion(
                s, u, alive, cut, clip=clip
            )
        nxt = PlantState(
            d=d,
            v_l=torch.where(alive, v_l_next, s.v_l),
            v_e=v_e,
            u_prev=u_prev,
            collided=collided,
            a=a,
            queue=queue,
            rows=s.rows,
            bound=None if bound is None else torch.where(alive, bound, s.bound),
        )
        true_x = x if noise is None else self.observe(s)
        move = Move(
            true_x,
            s.d,
            s.v_l,
            u,
            s.u_prev,
            a_e,
            a_l,
            alive,
            collided,
            active,
            feasible,
            emergency,
            x,
        )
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

    def _vehicle_recursion(
        self,
        s: PlantState,
        u_raw: Tensor,
        alive: Tensor,
        cut: Tensor | None,
        clip: bool = True,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """`_recursion` through the vehicle's actuator (`lqrl.envs.vehicle`): the command
        enters the queue, the delayed command w = sum_j weights_j u_{k-j} asks for the target
        T(w), the lag relaxes a towards it, and the speed gains dt a_bar; returns (applied u,
        next d, next v_e, next u_prev, collided, a_bar, next a, next queue)."""
        rows = s.rows
        assert rows is not None and s.a is not None and s.queue is not None
        model = self.dynamics
        u = torch.clamp(u_raw, self.u_min, self.u_max) if clip else u_raw
        u = torch.where(alive, u, torch.zeros_like(u))
        history = torch.cat((u[:, None], s.queue), dim=1)
        target = rows.target((history * rows.weights).sum(1))
        a_next = rows.alpha * s.a + (1.0 - rows.alpha) * target
        a_bar = rows.beta * s.a + (1.0 - rows.beta) * target
        d_next = model.next_gap(s.d, s.v_l - s.v_e, self.dt)
        v_e_next = model.next_speed(s.v_e, a_bar, self.dt)
        if cut is not None:
            d_next = d_next * cut
        collided = s.collided | (alive & (d_next <= 0))
        keep = alive[:, None]
        return (
            u,
            torch.where(alive, d_next, s.d),
            torch.where(alive, v_e_next, s.v_e),
            torch.where(alive, u, s.u_prev),
            collided,
            torch.where(alive, a_bar, torch.zeros_like(a_bar)),
            torch.where(alive, a_next, s.a),
            torch.where(keep, history[:, :-1], s.queue),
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

    def linearise_vehicle(
        self, move: Move, u_raw: Tensor, cut: Tensor | None, rows: ActuatorRows
    ) -> VehicleLinearisation:
        """The masks and slopes of `_vehicle_recursion` at its moves [T, B] (stacked), given
        the controls u_raw [T, B] the controller gave, the cut-in shares (None: none) and the
        episodes' actuators: where the step counts, where u_raw passes the limits, where the
        ego keeps moving (v_e + dt a_bar >= 0), dT/dw of the applied command w (the gain on
        its side of 0, 0 where the reach clips) and the cut-in share. The commands before the
        episode are 0 and a counted step follows only counted steps, so w is the weighted sum
        of the applied controls' last L + 1 values."""
        alive, applied = move.alive, move.u
        length = rows.queue
        padded = torch.cat((applied.new_zeros(length, applied.shape[1]), applied))
        # windows[k, b, j] = u'_{k-j}
        windows = torch.stack(
            [padded[length - j : length - j + applied.shape[0]] for j in range(length + 1)], dim=-1
        )
        w = (windows * rows.weights).sum(-1)
        gained = torch.where(w >= 0, rows.drive_gain * w, rows.brake_gain * w)
        inside = (gained >= rows.a_min) & (gained <= rows.a_max)
        gain = torch.where(w >= 0, rows.drive_gain, rows.brake_gain)
        one = torch.ones_like(applied)
        return VehicleLinearisation(
            alive=alive,
            passes=alive & (u_raw >= self.u_min) & (u_raw <= self.u_max),
            moving=(move.x[..., 2] + self.dt * move.a_e >= 0),
            slope=torch.where(inside, gain.expand_as(w), torch.zeros_like(w)),
            share=one if cut is None else cut,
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
        # Along the acceleration the ego achieved (u itself for the ideal actuator).
        derivative = self.candidate.derivative(x, move.a_e, a_l)
        penalty = self.candidate.penalty_of(value, derivative, a_l)
        return StepLog(
            z=z,
            v_r=x[..., 1],
            v_e=x[..., 2],
            d=move.d,
            v_l=move.v_l,
            u=u,
            a_e=move.a_e,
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
