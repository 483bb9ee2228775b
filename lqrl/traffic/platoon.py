"""Strings of vehicles: Q platoons of a leader and N followers each, every follower on the ego
vehicle's model (`lqrl.envs.vehicle`) stepped by the plant (`Plant.advance`), all of them one
batched rollout.

Follower i of platoon q is one row of the plant's batch, row r = i Q + q (position-major), so
its predecessor is row r - Q (the leader for i = 0) and passing speeds down the string is one
shift of the batch. Every row has its own vehicle (lag, delay, gains, sensors' errors: an
`EgoDraw` with tensors [N Q]) and its own shield state; each controller drives the rows of its
`Group`, evaluated once per step on all of them, so a string mixing K controllers costs K
controller calls a step, whatever its length.

A step is the single vehicle's step exactly, taken by all rows at once: each follower measures
its gap and speeds at the start of the step, its controller and shield choose u, and
`Plant.advance` moves its gap by the Euler step d' = d + dt (v_pred - v_e) with the
predecessor's speed at the start of the step and its speed through the actuator; its lead's
next speed is then the predecessor's new speed. So follower i sees exactly the lead a
single-vehicle rollout replaying its predecessor's speeds would see, and the platoon equals
N chained single-vehicle rollouts step by step (tests/test_platoon.py). The lead's
acceleration a step hands the shield (its Lyapunov clamp, if on) is the predecessor's mean
acceleration of the step before, the last one it could know; the trajectory logs the exact one.
A follower that collides is frozen, as the plant freezes an episode; those behind it keep
following its frozen state.

The string starts in equilibrium: every vehicle at the leader's first speed, at the gap its
controller holds there (`equilibrium_z`), the actuator at rest. Positions (for the time-space
diagram) are the leader's Euler path less the gaps and `VEHICLE_LENGTH` per vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor

from lqrl.envs import Controller, LeadProfile, Plant
from lqrl.envs.rollout import Bindable
from lqrl.envs.vehicle import EgoDraw
from lqrl.limits import check_rollout

__all__ = [
    "VEHICLE_LENGTH",
    "Group",
    "Leader",
    "PlatoonTrajectory",
    "Platoons",
    "equilibrium_z",
    "simulate",
]

VEHICLE_LENGTH = 4.5
"""A vehicle's length [m] when placing it behind its predecessor (the renderer draws the same)."""

SPAN = 50.0
"""The spacing errors [m] over which `equilibrium_z` looks for the one a controller holds."""


@dataclass(frozen=True)
class Group:
    """One controller and the followers it drives: `rows` [M] their rows in the batch."""

    label: str
    controller: Controller
    rows: Tensor


@dataclass(frozen=True)
class Leader:
    """The leaders of Q platoons on the step grid: speeds v [T + 1, Q] in m/s and effective
    accelerations a [T, Q] in m/s^2 (v_{k+1} = v_k + dt a_k), labelled by `names` [Q]."""

    dt: float
    v: Tensor
    a: Tensor
    names: tuple[str, ...]

    @property
    def steps(self) -> int:
        return self.a.shape[0]

    @property
    def platoons(self) -> int:
        return self.a.shape[1]

    @classmethod
    def of(cls, plant: Plant, v0: Tensor, lead: LeadProfile) -> Leader:
        """The leaders driving `lead`'s profiles from speeds v0 [Q] in m/s: replayed speeds as
        recorded, or a_l integrated by the plant's lead step (stopped at 0, not reversing)."""
        if lead.v_l is not None:
            v = lead.v_l.to(v0)
            return cls(lead.dt, v, (v[1:] - v[:-1]) / lead.dt, lead.names)
        speeds, accelerations = [v0], []
        for a_k in lead.a_l.to(v0).unbind(0):
            effective, nxt = plant.dynamics.next_lead(speeds[-1], a_k, plant.dt)
            speeds.append(nxt)
            accelerations.append(effective)
        return cls(lead.dt, torch.stack(speeds), torch.stack(accelerations), lead.names)

    def select(self, keep: Tensor) -> Leader:
        """The leaders of the platoons `keep` (indices)."""
        names = tuple(self.names[i] for i in keep.tolist())
        return Leader(self.dt, self.v[:, keep], self.a[:, keep], names)

    @staticmethod
    def concat(parts: list[Leader]) -> Leader:
        """Several sets of platoons' leaders side by side."""
        return Leader(
            parts[0].dt,
            torch.cat([p.v for p in parts], dim=1),
            torch.cat([p.a for p in parts], dim=1),
            tuple(name for p in parts for name in p.names),
        )


@dataclass(frozen=True)
class Platoons:
    """Q platoons of N followers behind a leader each (module docstring): the plant every
    follower runs on (its shield, if any, on every vehicle), the controller `groups` (every row
    in exactly one) and the followers' vehicles [N Q] (None: the plant's nominal actuator and
    exact sensors for every one)."""

    plant: Plant
    groups: tuple[Group, ...]
    followers: int
    platoons: int
    vehicles: EgoDraw | None = None

    def __post_init__(self) -> None:
        rows = torch.cat([g.rows for g in self.groups])
        if torch.sort(rows).values.tolist() != list(range(self.batch)):
            raise ValueError(f"the groups must cover each of the {self.batch} rows exactly once")

    @property
    def batch(self) -> int:
        """N Q, the followers of all platoons."""
        return self.followers * self.platoons

    def row(self, follower: int, platoon: int) -> int:
        """The batch row of follower `follower` (0: behind the leader) of platoon `platoon`."""
        return follower * self.platoons + platoon

    def labels(self) -> list[str]:
        """The controller label of every row [N Q]."""
        out = [""] * self.batch
        for group in self.groups:
            for r in group.rows.tolist():
                out[r] = group.label
        return out


def _memoryless(controller: Any, like: Tensor) -> bool:
    return controller.initial_memory(like[:1]).shape[-1] == 0


def equilibrium_z(controller: Any, v_e: Tensor, dtype: torch.dtype) -> Tensor:
    """The spacing error z* [m] a controller holds following at speeds v_e [M] in m/s (v_r = 0):
    its own (`equilibrium_z(v)`, the IDM's steady gap), the one where a memoryless controller
    commands 0 (by bisection over [-SPAN, SPAN], all speeds at once; 0 where u does not change
    sign there), and 0 for one with memory (the linear laws lqrl has, at zero memory)."""
    own = getattr(controller, "equilibrium_z", None)
    if own is not None:
        return torch.tensor([own(float(v)) for v in v_e.tolist()], dtype=v_e.dtype)
    if not _memoryless(controller, torch.zeros(1, 3, dtype=dtype)):
        return torch.zeros_like(v_e)

    def u(z: Tensor) -> Tensor:
        x = torch.stack((z, torch.zeros_like(z), v_e), dim=-1).to(dtype)
        with torch.no_grad():
            return controller(x).to(v_e.dtype)

    lo = torch.full_like(v_e, -SPAN)
    hi = torch.full_like(v_e, SPAN)
    u_hi = u(hi)
    changes = (u(lo) * u_hi <= 0) & (u(torch.zeros_like(v_e)) != 0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        same = (u(mid) > 0) == (u_hi > 0)
        hi, lo = torch.where(same, mid, hi), torch.where(same, lo, mid)
    return torch.where(changes, 0.5 * (lo + hi), torch.zeros_like(v_e))


@dataclass(frozen=True)
class PlatoonTrajectory:
    """A platoon rollout: per step k and row (`Platoons.row`), tensors [T, N Q], the state the
    control was applied in (gap d [m], own speed v_e and the predecessor's v_l [m/s]), the
    applied command u and the mean achieved acceleration a_e over the step [m/s^2], the
    predecessor's effective acceleration a_l [m/s^2], the collision flag after the step and
    the shield's flags (acted, braked beyond u_min); the leaders; the gaps and speeds after
    the last step [N Q]; the step dt [s], the model's h [s] and d0 [m], N and Q, and every
    row's controller label."""

    d: Tensor
    v_e: Tensor
    v_l: Tensor
    u: Tensor
    a_e: Tensor
    a_l: Tensor
    collided: Tensor
    shield_active: Tensor
    shield_emergency: Tensor
    leader: Leader
    d_final: Tensor
    v_e_final: Tensor
    dt: float
    h: float
    d0: float
    followers: int
    platoons: int
    labels: tuple[str, ...]

    @property
    def steps(self) -> int:
        return self.d.shape[0]

    @property
    def z(self) -> Tensor:
        """The spacing error z = d - d0 - h v_e [m] (eq. 1), [T, N Q]."""
        return self.d - self.d0 - self.h * self.v_e

    def grid(self, values: Tensor) -> Tensor:
        """Per-row values [T, N Q] (or [N Q]) as [T, N, Q] (or [N, Q])."""
        return values.reshape(*values.shape[:-1], self.followers, self.platoons)

    def speeds(self) -> Tensor:
        """Every vehicle's speed [T + 1, N + 1, Q] in m/s, the leader first, the final state
        last."""
        followers = torch.cat((self.v_e, self.v_e_final[None]))
        return torch.cat((self.leader.v[:, None], self.grid(followers)), dim=1)

    def positions(self, length: float = VEHICLE_LENGTH) -> Tensor:
        """Every vehicle's front position [T + 1, N + 1, Q] in m: the leader's Euler path from 0,
        each follower `length` plus its gap behind its predecessor's front."""
        v0 = self.leader.v
        lead = torch.cat((v0.new_zeros(1, v0.shape[1]), self.dt * torch.cumsum(v0[:-1], 0)))
        gaps = self.grid(torch.cat((self.d, self.d_final[None])))
        behind = torch.cumsum(gaps + length, dim=1)
        return torch.cat((lead[:, None], lead[:, None] - behind), dim=1)

    def select(self, keep: Tensor) -> PlatoonTrajectory:
        """The trajectory of the platoons `keep` (indices into Q)."""
        rows = (torch.arange(self.followers)[:, None] * self.platoons + keep[None]).reshape(-1)
        update: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                update[f.name] = value[..., rows]
        return replace(
            self,
            **update,
            leader=self.leader.select(keep),
            platoons=len(keep),
            labels=tuple(self.labels[r] for r in rows.tolist()),
        )


def _bound(controller: Controller) -> Controller:
    return controller.bound() if isinstance(controller, Bindable) else controller


def simulate(
    string: Platoons, leader: Leader, dtype: torch.dtype = torch.float64
) -> PlatoonTrajectory:
    """Roll the platoons out behind `leader` (module docstring), in `dtype` (each controller in
    its own, `dtype` of its parameters where it has one)."""
    plant, n, q = string.plant, string.followers, string.platoons
    if leader.platoons != q:
        raise ValueError(f"{leader.platoons} leaders for {q} platoons")
    steps, batch = leader.steps, string.batch
    check_rollout(batch, steps, False)
    v = leader.v.to(dtype)
    a_lead = leader.a.to(dtype)
    v0 = v[0].repeat(n)
    z0 = torch.zeros_like(v0)
    controllers = [_bound(g.controller) for g in string.groups]
    dtypes = [getattr(g.controller, "dtype", dtype) for g in string.groups]
    for group, kind in zip(string.groups, dtypes, strict=True):
        z0[group.rows] = equilibrium_z(group.controller, v0[group.rows], kind)
    x0 = torch.stack((z0, torch.zeros_like(z0), v0), dim=-1)
    vehicles = None if string.vehicles is None else string.vehicles.to(dtype, "cpu")
    state = plant.initial(x0, vehicles)
    whole = len(string.groups) == 1
    rows = [g.rows for g in string.groups]
    memories = [
        c.initial_memory(x0[r].to(kind))
        for c, r, kind in zip(controllers, rows, dtypes, strict=True)
    ]
    noises = (
        (None,) * steps if vehicles is None or vehicles.noise is None else vehicles.noise.unbind(0)
    )
    record: list[tuple[Tensor, ...]] = []
    a_before = torch.zeros_like(v0)
    with torch.no_grad():
        for k, noise in enumerate(noises):
            x = plant.measure(state, noise)
            if whole:
                u, memories[0] = controllers[0].step(x.to(dtypes[0]), memories[0])
                u = u.to(dtype)
            else:
                u = torch.empty_like(v0)
                for i, (controller, r, kind) in enumerate(
                    zip(controllers, rows, dtypes, strict=True)
                ):
                    u_i, memories[i] = controller.step(x[r].to(kind), memories[i])
                    u[r] = u_i.to(dtype)
            a_l = torch.cat((a_lead[k], a_before[:-q]))
            move, nxt = plant.advance(state, x, u, a_l, state.v_l, noise=noise)
            following = torch.cat((v[k + 1], nxt.v_e[:-q]))
            nxt = replace(nxt, v_l=torch.where(move.alive, following, state.v_l))
            record.append(
                (
                    move.d,
                    move.x[..., 2],
                    move.v_l,
                    move.u,
                    move.a_e,
                    move.collided,
                    move.shield_active,
                    move.shield_emergency,
                )
            )
            a_before, state = move.a_e, nxt
    d, v_e, v_l, u_all, a_e, collided, active, emergency = (
        torch.stack(column) for column in zip(*record, strict=True)
    )
    v_l_all = torch.cat((v_l, state.v_l[None]))
    a_l_exact = (v_l_all[1:] - v_l_all[:-1]) / plant.dt
    return PlatoonTrajectory(
        d=d,
        v_e=v_e,
        v_l=v_l,
        u=u_all,
        a_e=a_e,
        a_l=a_l_exact,
        collided=collided,
        shield_active=active,
        shield_emergency=emergency,
        leader=Leader(leader.dt, v, a_lead, leader.names),
        d_final=state.d,
        v_e_final=state.v_e,
        dt=plant.dt,
        h=plant.dynamics.h,
        d0=plant.dynamics.d0,
        followers=n,
        platoons=q,
        labels=tuple(string.labels()),
    )
