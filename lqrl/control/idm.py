"""A human driver: the Intelligent Driver Model (Treiber, Hennecke and Helbing, "Congested traffic
states in empirical observations and microscopic simulations", Phys. Rev. E 62, 1805, 2000),
optionally reacting with a delay.

The IDM's acceleration at gap s [m] (lead's rear to own front), own speed v [m/s] and approach
rate dv = v - v_l [m/s] (eq. 2-3 there, with the paper's s1 = 0):

    a_IDM = a (1 - (v / v0)^delta - (s*(v, dv) / s)^2),
    s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a b))),

the max keeping the desired gap from falling below s0 when the lead pulls away fast (Treiber and
Kesting, Traffic Flow Dynamics, Springer 2013, eq. 11.5). Its steady state at speed v is the
gap s_e(v) = (s0 + v T) / sqrt(1 - (v / v0)^delta) (ibid., eq. 11.9).

In lqrl's coordinates the controller reads x = (z, v_r, v_e) (eq. 1): s = z + d0 + h v_e,
v = v_e, dv = -v_r, and commands u = a_IDM [m/s^2], which reaches the car through the plant's
limits and its actuator as any controller's does. A driver's reaction delay T' [s] is a delay in
perception, not in the car (an emergency brake acts at once): the driver acts on the state T'
ago, read from a memory of the states seen, linearly interpolated between steps for a delay
that is not a whole number of steps (the Human Driver Model's way, Treiber, Kesting and
Helbing, "Delays, inaccuracies and anticipation in microscopic traffic models", Physica A 360,
71, 2006, eq. 8). Before the episode the driver has seen its first state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lqrl.envs.dynamics import ErrorDynamics

__all__ = ["IDM", "TREIBER_2000", "IDMParameters"]


@dataclass(frozen=True)
class IDMParameters:
    """The IDM's parameters: desired speed v0 [m/s], time gap T [s], maximum acceleration a
    [m/s^2], comfortable deceleration b [m/s^2], acceleration exponent delta and jam distance
    s0 [m]."""

    v0: float = 120.0 / 3.6
    T: float = 1.6
    a: float = 0.73
    b: float = 1.67
    delta: float = 4.0
    s0: float = 2.0

    def __post_init__(self) -> None:
        for name in ("v0", "T", "a", "b", "delta"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IDM parameter {name} must be > 0, got {getattr(self, name)}")
        if self.s0 < 0:
            raise ValueError(f"IDM parameter s0 must be >= 0, got {self.s0}")


TREIBER_2000 = IDMParameters()
"""Treiber, Hennecke and Helbing (2000), Table I: v0 = 120 km/h, T = 1.6 s, a = 0.73 m/s^2,
b = 1.67 m/s^2, delta = 4, s0 = 2 m (the highway values)."""

SMALLEST_GAP = 1e-3
"""The gap [m] the IDM's (s* / s)^2 is evaluated at when the measured gap is smaller (it is
infinite at s = 0: the driver brakes as hard as the plant lets it)."""


class IDM(nn.Module):
    """The IDM (module docstring) as a rollout `Controller` on the plant of `dynamics`, with a
    reaction delay `reaction` [s] at step `dt` [s]. Memory [B, 3 n'] with n' = ceil(T' / dt): the
    states seen at k - 1, ..., k - n' ([B, 0] without a delay)."""

    def __init__(
        self,
        dynamics: ErrorDynamics,
        params: IDMParameters = TREIBER_2000,
        reaction: float = 0.0,
        dt: float = 0.05,
    ) -> None:
        super().__init__()
        if reaction < 0 or not math.isfinite(reaction):
            raise ValueError(f"IDM reaction delay must be a finite number >= 0, got {reaction}")
        self.dynamics, self.params, self.reaction, self.dt = dynamics, params, reaction, dt
        steps = reaction / dt
        self.whole = math.floor(steps + 1e-9)
        fraction = steps - self.whole
        self.fraction = fraction if fraction > 1e-9 else 0.0
        self.depth = self.whole + (1 if self.fraction else 0)
        """n', how many past states the memory holds."""

    def acceleration(self, s: Tensor, v: Tensor, dv: Tensor) -> Tensor:
        """a_IDM [m/s^2] at gap s [m], speed v [m/s] and approach rate dv = v - v_l [m/s]."""
        p = self.params
        wanted = p.s0 + torch.clamp(v * p.T + v * dv / (2.0 * math.sqrt(p.a * p.b)), min=0.0)
        free = (torch.clamp(v, min=0.0) / p.v0) ** p.delta
        return p.a * (1.0 - free - (wanted / torch.clamp(s, min=SMALLEST_GAP)) ** 2)

    def equilibrium_gap(self, v: float) -> float:
        """s_e(v) = (s0 + v T) / sqrt(1 - (v / v0)^delta) [m], the steady gap at speed v [m/s]
        (< v0)."""
        p = self.params
        if not 0 <= v < p.v0:
            raise ValueError(f"the IDM has a steady state only below v0 = {p.v0:g} m/s, got {v}")
        return (p.s0 + v * p.T) / math.sqrt(1.0 - (v / p.v0) ** p.delta)

    def equilibrium_z(self, v_e: float) -> float:
        """The spacing error z* = s_e(v_e) - d0 - h v_e [m] of the steady state at v_e [m/s]."""
        return self.equilibrium_gap(v_e) - self.dynamics.d0 - self.dynamics.h * v_e

    def command(self, x: Tensor) -> Tensor:
        """u = a_IDM [m/s^2] at states x [..., 3] = (z, v_r, v_e) (eq. 1)."""
        return self.acceleration(self.dynamics.gap(x), x[..., 2], -x[..., 1])

    def forward(self, x: Tensor) -> Tensor:
        return self.command(x)

    def initial_memory(self, x0: Tensor) -> Tensor:
        """The first state, seen at every step before the episode: [B, 3 n']."""
        return x0.repeat(1, self.depth)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(u [B] in m/s^2, next memory) at state x [B, 3]: the IDM of the state T' ago,
        (1 - f) x_{k-n} + f x_{k-n-1} for T' = (n + f) dt."""
        if self.depth == 0:
            return self.command(x), memory
        seen = torch.cat((x, memory), dim=-1)
        n, f = self.whole, self.fraction
        recalled = seen[..., 3 * n : 3 * n + 3]
        if f:
            recalled = (1.0 - f) * recalled + f * seen[..., 3 * n + 3 : 3 * n + 6]
        return self.command(recalled), seen[..., :-3]

    def extra_repr(self) -> str:
        p = self.params
        return (
            f"v0={p.v0:.4g}, T={p.T:.4g}, a={p.a:.4g}, b={p.b:.4g}, delta={p.delta:.4g}, "
            f"s0={p.s0:.4g}, reaction={self.reaction:.4g}"
        )
