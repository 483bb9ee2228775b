"""Stability margins of a closed loop: how much more delay, lag or gain the loop takes before it
loses stability, by linear analysis around the equilibrium, in discrete time at the plant's step.

The classical way to say how far a loop is from instability (DESIGN: a guarantee names the
plant it holds for). Around the equilibrium of following a lead at a constant speed v* (a_l = 0)
the plant through the ego's actuator is linear (`lqrl.control.lqr.vehicle_matrices`, the
augmented state xi = (z, v_r, a, u_{k-1}, ..., u_{k-L})), and so is the controller linearised
there (`LinearController`): a memoryless policy u = pi(x) by its slope at the point where it
commands u = 0 (z = z*, v_r = 0, v_e = v*), a controller with memory m by the Jacobians of its
step. The closed loop is the linear map of (xi, m); it is stable iff its spectral radius is
below 1. Since v_r + v_e = v_l is constant, a deviation in v_r is one of -v_r in v_e.

- delay margin: the largest input delay [s] (whole and fractional steps, `lqrl.envs.vehicle`)
  with every other parameter nominal up to which the loop stays stable, and the margin beyond
  the plant's own delay;
- lag margin: the largest actuator lag tau [s] likewise;
- gain margins: the range of a gain g multiplying the achieved acceleration (drive and brake
  alike: at the equilibrium the command is 0, and a loop that oscillates uses both sides).

Each is found by a scan on a fine grid from the nominal value up to `limit`, the first unstable
point refined by bisection: the margin is where the loop first loses stability (a loop that
regains it further out is still reported at the first loss). `simulate_decay` confirms a margin
on the nonlinear plant.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lqrl.control.lqr import vehicle_matrices
from lqrl.envs import ErrorDynamics
from lqrl.envs.vehicle import Actuator

__all__ = ["LinearController", "Margins", "first_loss", "linearise", "loop_radius", "margins"]

F64 = torch.float64


@dataclass(frozen=True)
class LinearController:
    """A controller linearised at the equilibrium: m' = A m + B y, u = C m + D y with
    y = (z - z*, v_r, v_e - v*) and the memory m's deviation; `z_eq` is z* [m]."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    z_eq: float


def _equilibrium_z(step: Callable[[Tensor], Tensor], v_e: float, span: float = 50.0) -> float:
    """z* with u(z*, 0, v_e) = 0 by bisection (u increasing in z near the reference); 0 where
    u does not change sign over [-span, span]."""
    lo, hi = -span, span

    def u(z: float) -> float:
        return float(step(torch.tensor([[z, 0.0, v_e]], dtype=F64)).detach()[0])

    if u(0.0) == 0.0 or u(lo) * u(hi) > 0:
        return 0.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if (u(mid) > 0) == (u(hi) > 0):
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def linearise(controller: Any, v_e: float) -> LinearController:
    """The controller linearised at its equilibrium of following at v_e [m/s] (module
    docstring), in float64: a memoryless one (no memory) at the z* where it commands 0, one
    with memory at z* = 0 and zero memory (its equilibrium for the linear laws lqrl has); a
    controller that states its own (`equilibrium_z(v_e)`, the IDM) there, with the memory it
    starts from in that state."""
    own = getattr(controller, "equilibrium_z", None)
    x0 = torch.tensor([[0.0 if own is None else own(v_e), 0.0, v_e]], dtype=F64)
    memory = controller.initial_memory(x0).to(F64)
    width = memory.shape[-1]

    def step(x: Tensor, m: Tensor | None = None) -> tuple[Tensor, Tensor]:
        with torch.enable_grad():
            return controller.step(x, memory if m is None else m)

    if own is not None:
        z_eq = float(x0[0, 0])
    else:
        z_eq = _equilibrium_z(lambda x: step(x)[0], v_e) if width == 0 else 0.0
    x_eq = torch.tensor([[z_eq, 0.0, v_e]], dtype=F64)

    if width == 0:
        du_dx = torch.autograd.functional.jacobian(lambda x: step(x[None])[0].reshape(1), x_eq[0])
        empty = np.zeros((0, 0))
        return LinearController(
            empty, np.zeros((0, 3)), np.zeros((1, 0)), du_dx.detach().numpy().reshape(1, 3), z_eq
        )

    def flat(x: Tensor, m: Tensor) -> tuple[Tensor, Tensor]:
        u, m_next = step(x[None], m[None])
        return u.reshape(1), m_next.reshape(width)

    jac = torch.autograd.functional.jacobian(flat, (x_eq[0], memory[0]))
    (du_dx, du_dm), (dm_dx, dm_dm) = jac
    return LinearController(
        a=dm_dm.detach().numpy().reshape(width, width),
        b=dm_dx.detach().numpy().reshape(width, 3),
        c=du_dm.detach().numpy().reshape(1, width),
        d=du_dx.detach().numpy().reshape(1, 3),
        z_eq=z_eq,
    )


def loop_matrix(
    loop: LinearController, dynamics: ErrorDynamics, dt: float, actuator: Actuator, gain: float
) -> np.ndarray:
    """The closed loop's map of (xi, m) on the plant of `actuator` with loop gain `gain`."""
    a_p, b_p, _ = vehicle_matrices(dynamics, dt, actuator, gain)
    n = a_p.shape[0]
    # y = (z, v_r, v_e - v*) = C_p xi, v_e's deviation being -v_r's.
    c_p = np.zeros((3, n))
    c_p[0, 0], c_p[1, 1], c_p[2, 1] = 1.0, 1.0, -1.0
    width = loop.a.shape[0]
    top = np.hstack((a_p + b_p @ loop.d @ c_p, b_p @ loop.c))
    bottom = np.hstack((loop.b @ c_p, loop.a))
    return np.vstack((top, bottom)) if width else top


def loop_radius(
    loop: LinearController,
    dynamics: ErrorDynamics,
    dt: float,
    actuator: Actuator,
    gain: float = 1.0,
) -> float:
    """The spectral radius of the closed loop (stable iff < 1)."""
    return float(np.max(np.abs(np.linalg.eigvals(loop_matrix(loop, dynamics, dt, actuator, gain)))))


def first_loss(
    radius: Callable[[float], float], start: float, stop: float, step: float, tol: float
) -> float | None:
    """The first value from `start` towards `stop` (either direction) where `radius` reaches 1,
    scanned at `step` and refined by bisection to `tol`; None if it never does (stable
    throughout) or already at `start` (then `start`)."""
    if radius(start) >= 1.0:
        return start
    direction = 1.0 if stop > start else -1.0
    count = math.ceil(abs(stop - start) / step)
    previous = start
    for i in range(1, count + 1):
        value = start + direction * min(i * step, abs(stop - start))
        if radius(value) >= 1.0:
            lo, hi = previous, value
            while abs(hi - lo) > tol:
                mid = 0.5 * (lo + hi)
                if radius(mid) >= 1.0:
                    hi = mid
                else:
                    lo = mid
            return lo
        previous = value
    return None


@dataclass(frozen=True)
class Margins:
    """A closed loop's margins around following at `v_e` [m/s] (module docstring): the
    nominal spectral radius, the largest stable delay and lag [s] (None: stable up to the
    scan's limit) and their margins beyond the plant's own, the stable gain range (low, high;
    None: stable to the scan's end), and the equilibrium spacing error z* [m]."""

    v_e: float
    radius: float
    delay: float | None
    delay_margin: float | None
    lag: float | None
    lag_margin: float | None
    gain_low: float | None
    gain_high: float | None
    z_eq: float

    @property
    def stable(self) -> bool:
        return self.radius < 1.0

    def as_dict(self) -> dict[str, float | bool | None]:
        return {
            "v_e": self.v_e,
            "stable": self.stable,
            "radius": self.radius,
            "delay_max": self.delay,
            "delay_margin": self.delay_margin,
            "lag_max": self.lag,
            "lag_margin": self.lag_margin,
            "gain_low": self.gain_low,
            "gain_high": self.gain_high,
            "z_eq": self.z_eq,
        }


DELAY_LIMIT = 1.0
"""How far the delay and the lag are scanned [s]."""

GAIN_LIMIT = 10.0
"""How far the loop gain is scanned upwards (and down to 1 / GAIN_LIMIT)."""


def margins(
    controller: Any,
    dynamics: ErrorDynamics,
    dt: float,
    actuator: Actuator,
    v_e: float = 20.0,
    limit: float = DELAY_LIMIT,
) -> Margins:
    """The margins of `controller` on the plant of `actuator` (module docstring)."""
    loop = linearise(controller, v_e)

    def along(name: str) -> Callable[[float], float]:
        def radius(value: float) -> float:
            return loop_radius(loop, dynamics, dt, replace(actuator, **{name: value}))

        return radius

    def by_gain(g: float) -> float:
        return loop_radius(loop, dynamics, dt, actuator, g)

    nominal = loop_radius(loop, dynamics, dt, actuator)
    resolution = dt / 20.0
    delay = first_loss(along("delay"), actuator.delay, limit, dt / 4.0, resolution)
    lag = first_loss(along("tau"), actuator.tau, limit, dt / 4.0, resolution)
    high = first_loss(by_gain, 1.0, GAIN_LIMIT, 0.05, 1e-4)
    low = first_loss(by_gain, 1.0, 1.0 / GAIN_LIMIT, 0.02, 1e-4)
    return Margins(
        v_e=v_e,
        radius=nominal,
        delay=delay,
        delay_margin=None if delay is None else delay - actuator.delay,
        lag=lag,
        lag_margin=None if lag is None else lag - actuator.tau,
        gain_low=low,
        gain_high=high,
        z_eq=loop.z_eq,
    )


DECAYED = 1e-2
"""`simulate_decay` ratios below this are a perturbation that died out."""


def simulate_decay(
    controller: Any,
    plant: Any,
    v_e: float = 20.0,
    z_eq: float = 0.0,
    seconds: float = 60.0,
    actuators: list[Actuator] | None = None,
) -> float | list[float]:
    """The nonlinear closed loop's check of a margin: from (z* + 1 m, 0.5 m/s, v_e) behind a
    lead at constant speed, the largest |z - z*| over the last 10 s over that of the first
    10 s, on `plant` (`lqrl.envs.Plant`, its actuator the one to check), or on each of
    `actuators` as the episodes of one batched rollout (a list of ratios). A stable loop takes
    the perturbation down by orders of magnitude (below `DECAYED` over 120 s even at 0.9x a
    margin); an unstable one does not: its oscillation grows until u saturates and settles in
    a limit cycle of about the perturbation's size (a ratio near 1)."""
    from lqrl.envs import LeadProfile, rollout
    from lqrl.envs.vehicle import EgoDraw

    steps = round(seconds / plant.dt)
    batch = 1 if actuators is None else len(actuators)
    x0 = torch.tensor([[z_eq + 1.0, 0.5, v_e]], dtype=F64).expand(batch, 3)
    ego = None
    if actuators is not None:
        ego = EgoDraw(
            *(
                torch.tensor([getattr(a, name) for a in actuators], dtype=F64)
                for name in ("tau", "delay", "drive_gain", "brake_gain")
            )
        )
    lead = LeadProfile(
        dt=plant.dt,
        a_l=torch.zeros(steps, batch, dtype=F64),
        v_l=None,
        valid=torch.ones(steps, batch, dtype=torch.bool),
        names=("constant",) * batch,
        ego=ego,
    )
    with torch.no_grad():
        z = rollout(controller, plant, x0, lead).z - z_eq
    window = round(10.0 / plant.dt)
    ratios = (z[-window:].abs().max(0).values / z[:window].abs().max(0).values).tolist()
    return ratios[0] if actuators is None else ratios
