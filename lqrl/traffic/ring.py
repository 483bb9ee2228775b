"""The ring road in lqrl's own simulator: a closed platoon, every vehicle following the one
ahead of it and the first following the last, as one batched, differentiable rollout through
`Plant.advance` (the platoon's step, `lqrl.traffic.platoon`, with the string closed).

The benchmark is Sugiyama et al., "Traffic jams without bottlenecks", New J. Phys. 10, 033001
(2008): 22 human drivers on a 230 m single-lane ring form a stop-and-go wave with no
bottleneck. The humans are the IDM (`lqrl.control.IDM`) with Flow's ring parameters
(`RING_IDM`); the same ring runs in SUMO (`lqrl.traffic.sumo`) to cross-check this one, and
since this one is differentiable a policy can be trained by backpropagation through it
(`ring_objective`) and then run in SUMO.

Layout: Q rings of N vehicles, vehicle i of ring q at row r = i Q + q (the platoon's
position-major order), vehicle 0 at the front; vehicle i follows i - 1 and vehicle 0 follows
N - 1, so the predecessor of every row is one roll of the batch by Q. Positions p [m] are the
vehicles' fronts along the ring, unwrapped (they grow without bound); the gap of vehicle i is
p_{i-1} - p_i - L, with p_{-1} = p_{N-1} + C. The step is the plant's explicit Euler step on
every row (d' = d + dt (v_pred - v), v' = v + dt a), so the gaps always sum to C - N L;
positions follow p' = p + dt v.

Every vehicle has its own vehicle model (`EgoDraw` rows: humans the ideal car, controlled
vehicles the configured one) and each controller drives its `Group`'s rows in one call per
step. The plant's limits are the humans' (`HUMAN_LIMITS`, SUMO's passenger car); a controller
that keeps to comfort limits is wrapped in `Clipped`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor, nn

from lqrl.control import IDM, IDMParameters
from lqrl.envs import Controller, Plant
from lqrl.envs.dynamics import ErrorDynamics
from lqrl.envs.vehicle import EgoDraw
from lqrl.limits import check_rollout
from lqrl.traffic.platoon import Group, _bound

__all__ = [
    "HUMAN_LIMITS",
    "RING_IDM",
    "Clipped",
    "Ring",
    "RingTrajectory",
    "groups_of",
    "human",
    "ring_objective",
    "ring_plant",
    "simulate_ring",
]

RING_IDM = IDMParameters(v0=30.0, T=1.0, a=1.0, b=1.5, delta=4.0, s0=2.0)
"""The human drivers of Flow's ring benchmark (Wu et al., "Flow: a modular learning framework
for mixed autonomy traffic", IEEE T-RO 38, 2022; flow-project/flow IDMController defaults):
v0 = 30 m/s, T = 1 s, a = 1 m/s^2, b = 1.5 m/s^2, delta = 4, s0 = 2 m."""

HUMAN_LIMITS = (-9.0, 4.0)
"""The accelerations [m/s^2] a human's car reaches: SUMO's passenger car (emergencyDecel
9 m/s^2; the IDM never asks more than its a)."""


class Clipped(nn.Module):
    """A controller whose command is clipped to [u_min, u_max] in m/s^2 (its comfort limits)
    before the ring's plant, whose own limits are the humans'."""

    def __init__(self, controller: Any, u_min: float, u_max: float) -> None:
        super().__init__()
        self.controller, self.u_min, self.u_max = controller, u_min, u_max

    def initial_memory(self, x0: Tensor) -> Tensor:
        return self.controller.initial_memory(x0)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        u, memory = self.controller.step(x, memory)
        return torch.clamp(u, self.u_min, self.u_max), memory

    def forward(self, x: Tensor) -> Tensor:
        return torch.clamp(self.controller(x), self.u_min, self.u_max)


@dataclass(frozen=True)
class Ring:
    """A single-lane ring of circumference `length` [m] with `vehicles` cars of
    `vehicle_length` [m] (defaults: Sugiyama et al. 2008, Flow's 5 m cars), started evenly
    spaced at the humans' steady speed for that spacing, each front moved by a uniform draw
    from [-perturbation, perturbation] in m (the small perturbation a wave grows from)."""

    length: float = 230.0
    vehicles: int = 22
    vehicle_length: float = 5.0
    perturbation: float = 1.0

    def __post_init__(self) -> None:
        if self.vehicles < 2:
            raise ValueError(f"a ring needs at least 2 vehicles, got {self.vehicles}")
        spacing = self.length / self.vehicles
        if spacing - self.vehicle_length - 2.0 * self.perturbation <= 0:
            raise ValueError(
                f"{self.vehicles} vehicles of {self.vehicle_length:g} m perturbed by "
                f"{self.perturbation:g} m do not fit on a {self.length:g} m ring"
            )

    @property
    def spacing(self) -> float:
        """C / N [m], front to front."""
        return self.length / self.vehicles

    @property
    def gap(self) -> float:
        """The even gap C / N - L [m], front to rear."""
        return self.spacing - self.vehicle_length

    def steady_speed(self, params: IDMParameters = RING_IDM) -> float:
        """The speed [m/s] at which the IDM's steady gap s_e(v) (`IDM.equilibrium_gap`) is
        the even gap, by bisection on [0, v0)."""
        idm = IDM(ErrorDynamics(0.0, 0.0), params)
        lo, hi = 0.0, params.v0 * (1 - 1e-12)
        if idm.equilibrium_gap(0.0) >= self.gap:
            return 0.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if idm.equilibrium_gap(mid) < self.gap else (lo, mid)
        return 0.5 * (lo + hi)

    def start(
        self, rings: int, generator: torch.Generator, params: IDMParameters = RING_IDM
    ) -> tuple[Tensor, Tensor]:
        """(front positions [N Q] in [0, C), speeds [N Q] in m/s) of `rings` rings (module
        docstring's rows), float64: vehicle i at (N - 1 - i) C / N plus its perturbation."""
        n = self.vehicles
        even = (n - 1 - torch.arange(n, dtype=torch.float64)) * self.spacing
        shift = (2.0 * torch.rand(n, rings, generator=generator, dtype=torch.float64) - 1.0) * (
            self.perturbation
        )
        positions = (even[:, None] + shift).reshape(-1) % self.length
        return positions, torch.full_like(positions, self.steady_speed(params))


@dataclass(frozen=True)
class RingTrajectory:
    """A ring rollout, tensors [T + 1, N Q] of the state before each step and after the last
    (front positions p [m], unwrapped; speeds v [m/s]; gaps d [m]) and [T, N Q] of each step
    (commanded u, the mean achieved acceleration a [m/s^2], the collision flag after it); the
    ring, the step dt [s], N, Q and every row's controller label."""

    p: Tensor
    v: Tensor
    d: Tensor
    u: Tensor
    a: Tensor
    collided: Tensor
    ring: Ring
    dt: float
    rings: int
    labels: tuple[str, ...]

    @property
    def steps(self) -> int:
        return self.u.shape[0]

    def grid(self, values: Tensor) -> Tensor:
        """Per-row values [..., N Q] as [..., N, Q]."""
        return values.reshape(*values.shape[:-1], self.ring.vehicles, self.rings)


def _gaps(p: Tensor, ring: Ring, rings: int) -> Tensor:
    ahead = torch.roll(p, rings, dims=-1)
    ahead = torch.cat((ahead[..., :rings] + ring.length, ahead[..., rings:]), dim=-1)
    return ahead - p - ring.vehicle_length


def simulate_ring(
    plant: Plant,
    groups: tuple[Group, ...],
    ring: Ring,
    positions: Tensor,
    speeds: Tensor,
    steps: int,
    vehicles: EgoDraw | None = None,
    differentiable: bool = False,
) -> RingTrajectory:
    """`steps` steps of Q = len(positions) / N rings (module docstring) from front positions
    [N Q] in [0, C) (vehicle i ahead of i + 1 on each ring) and speeds [N Q] in m/s; each
    group's controller drives its rows. Without `differentiable` the rollout runs under
    no_grad; with it, the trajectory carries the graph to the controllers' parameters."""
    n = ring.vehicles
    batch = positions.shape[0]
    if batch % n:
        raise ValueError(f"{batch} positions are not whole rings of {n} vehicles")
    q = batch // n
    rows = torch.cat([g.rows for g in groups])
    if torch.sort(rows).values.tolist() != list(range(batch)):
        raise ValueError(f"the groups must cover each of the {batch} rows exactly once")
    check_rollout(batch, steps, False)
    dtype = positions.dtype
    p = positions
    d = _gaps(p, ring, q)
    if bool((d <= 0).any()):
        raise ValueError("vehicles overlap at the start: every gap must be > 0")
    v_l = torch.roll(speeds, q)
    x0 = plant.dynamics.observe(d, v_l, speeds)
    state = plant.initial(x0, None if vehicles is None else vehicles.to(dtype, "cpu"))
    controllers = [_bound(g.controller) for g in groups]
    memories = [c.initial_memory(x0[g.rows]) for c, g in zip(controllers, groups, strict=True)]
    labels = [""] * batch
    for g in groups:
        for r in g.rows.tolist():
            labels[r] = g.label
    noises = (
        (None,) * steps
        if vehicles is None or vehicles.noise is None
        else vehicles.noise.to(dtype).unbind(0)
    )
    ps, vs, ds, us, accelerations, collisions = [p], [speeds], [d], [], [], []
    a_before = torch.zeros_like(speeds)
    with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
        for noise in noises:
            x = plant.measure(state, noise)
            u = torch.zeros_like(speeds)
            for i, (controller, group) in enumerate(zip(controllers, groups, strict=True)):
                u_i, memories[i] = controller.step(x[group.rows], memories[i])
                u = u.index_put((group.rows,), u_i.to(dtype))
            a_l = torch.roll(a_before, q)
            move, nxt = plant.advance(state, x, u, a_l, state.v_l, noise=noise)
            p = p + plant.dt * torch.where(move.alive, state.v_e, torch.zeros_like(p))
            nxt = replace(nxt, v_l=torch.roll(nxt.v_e, q))
            ps.append(p)
            vs.append(nxt.v_e)
            ds.append(nxt.d)
            us.append(move.u)
            accelerations.append(move.a_e)
            collisions.append(move.collided)
            a_before, state = move.a_e, nxt
    return RingTrajectory(
        p=torch.stack(ps),
        v=torch.stack(vs),
        d=torch.stack(ds),
        u=torch.stack(us),
        a=torch.stack(accelerations),
        collided=torch.stack(collisions),
        ring=ring,
        dt=plant.dt,
        rings=q,
        labels=tuple(labels),
    )


def ring_plant(plant: Plant) -> Plant:
    """The ring's plant: `plant` (without its shield) with the humans' limits `HUMAN_LIMITS`
    [m/s^2]; a controlled car keeps to its own through `Clipped`."""
    return replace(plant, u_min=HUMAN_LIMITS[0], u_max=HUMAN_LIMITS[1])


def ring_objective(
    traj: RingTrajectory, warmup_steps: int = 0, speed_weight: float = 1.0
) -> Tensor:
    """What a controller on the ring is trained to lower, differentiable: the variance of
    every vehicle's speed about the ring's mean over the steps after `warmup_steps` [m^2/s^2]
    (the square of the speed standard deviation over space and time, `lqrl.traffic.waves`),
    less `speed_weight` [m/s] times the mean speed [m/s] (so that stopping everyone is not
    the answer), averaged over the rings. Stopping everyone scores 0; Sugiyama's wave (speed
    std 2.6 m/s, mean 2.4 m/s) scores 6.8 - 2.4 w, so below a weight of about 3 m/s a stopped
    ring scores better than the wave."""
    v = traj.grid(traj.v[warmup_steps:])
    per_ring = v.permute(2, 0, 1).reshape(traj.rings, -1)
    variance = per_ring.var(dim=1, unbiased=False)
    return (variance - speed_weight * per_ring.mean(dim=1)).mean()


def groups_of(drivers: list[tuple[str, Controller]]) -> tuple[Group, ...]:
    """The groups of rows driven by `drivers` ((label, controller) per row [N Q]): one group
    per label, with the first controller given for it."""
    rows: dict[str, list[int]] = {}
    chosen: dict[str, Controller] = {}
    for r, (label, controller) in enumerate(drivers):
        rows.setdefault(label, []).append(r)
        chosen.setdefault(label, controller)
    return tuple(Group(label, chosen[label], torch.tensor(rows[label])) for label in rows)


def human(plant: Plant, params: IDMParameters = RING_IDM) -> IDM:
    """The ring's human driver on `plant` (no reaction delay: SUMO's IDM has none)."""
    return IDM(plant.dynamics, params, 0.0, plant.dt)
