"""String stability by linear analysis: whether a disturbance shrinks as it travels down a line of
vehicles that all run one controller, in discrete time at the plant's step, through the
actuator's lag and delay.

A follower tracks its predecessor: its state is the gap d [m], its speed v_e [m/s], the
actuator's achieved acceleration a and command queue (`lqrl.control.lqr.vehicle_matrices`, the
same actuator rows), and the controller's memory; its input the predecessor's speed w [m/s].
Around following at a constant speed v* everything is linear: the controller by its
linearisation there (`lqrl.verify.margins.linearise`, learned policies by their slope at their
own equilibrium z*), the plant exactly (the reach not reached):

    d' = d + dt (w - v_e),   v_e' = v_e + dt a_bar,
    y = (z, v_r, v_e) = (d - h v_e, w - v_e, v_e)   (deviations; eq. 1),

and the transfer of the predecessor's speed to the follower's is Gamma(q) = V_i(q) / V_{i-1}(q)
at q = exp(j omega dt) (the z-transform's variable; z is the spacing error here). For a
homogeneous string the same Gamma carries speeds, accelerations and spacing errors from one
follower to the next (e_i / e_{i-1} = Gamma), so the string amplifies no disturbance, of any
energy, iff ||Gamma||_inf = sup over omega in (0, pi / dt] of |Gamma| <= 1 (Ploeg, van de
Wouw and Nijmeijer, "Lp string stability of cascaded systems", IEEE TCST 22(2), 2014). At
omega -> 0, Gamma -> 1 (the follower ends at its predecessor's speed), so a string-stable loop
touches 1 there and nowhere exceeds it. A loop that is not stable on its own is not
string-stable (peak infinite).

Without lag or delay, in continuous time, the constant-time-headway law u = k_z z + k_vr v_r
has Gamma(s) = (k_vr s + k_z) / (s^2 + (k_vr + h k_z) s + k_z), and |Gamma| <= 1 for every
omega iff h^2 k_z + 2 h k_vr >= 2 (tests/test_platoon.py checks the discrete form against it).
`string_stability` also reports the input delay and the actuator lag at which the peak first
exceeds 1, by the scan of `lqrl.verify.margins.first_loss`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from lqrl.control.lqr import vehicle_matrices
from lqrl.envs import ErrorDynamics
from lqrl.envs.vehicle import Actuator
from lqrl.verify.margins import DELAY_LIMIT, LinearController, first_loss, linearise

__all__ = [
    "ROUND_OFF",
    "Follower",
    "StringStability",
    "follower",
    "gamma",
    "omega_grid",
    "peak",
    "string_matrices",
    "string_stability",
]

ROUND_OFF = 1e-6
"""A peak up to 1 + ROUND_OFF counts as 1: Gamma -> 1 at omega -> 0, reached only to round-off."""

LOWEST = 1e-4
"""The lowest angular frequency [rad/s] of the scan (Gamma is 1 at 0)."""


@dataclass(frozen=True)
class Follower:
    """One follower's open loop around following at a constant speed (module docstring), the
    parts that do not depend on its controller: X' = `plant` X + `by_u` u + `by_w` w and
    y = `c_y` X + `f_y` w, with X = (d, v_e, a, u_{k-1}, ..., u_{k-L}) the deviations [n] and w
    the predecessor's speed [m/s]; a memoryless law u = D y closes it as
    A = plant + by_u D c_y, B = by_w + by_u D f_y, v_e = X[1]."""

    plant: np.ndarray
    by_u: np.ndarray
    by_w: np.ndarray
    c_y: np.ndarray
    f_y: np.ndarray


def follower(
    dynamics: ErrorDynamics, dt: float, actuator: Actuator, gain: float | None = None
) -> Follower:
    """The `Follower` on the plant of `actuator` at step dt [s]; `gain` the actuator's as in
    `vehicle_matrices`."""
    a_p, b_p, _ = vehicle_matrices(dynamics, dt, actuator, gain)
    size = a_p.shape[0]
    # v_r' = v_r + dt (a_l - a_bar): a_bar's row is read off v_r's (over a and the queue only).
    unit = np.zeros(size)
    unit[1] = 1.0
    a_bar = (unit - a_p[1]) / dt
    a_bar_u = -b_p[1, 0] / dt
    # The plant on (d, v_e, a, queue): the actuator's rows as they are.
    plant = np.zeros((size, size))
    plant[0, 0], plant[0, 1] = 1.0, -dt
    plant[1, 1] = 1.0
    plant[1, 2:] = dt * a_bar[2:]
    plant[2:, 2:] = a_p[2:, 2:]
    by_u = np.concatenate(([0.0, dt * a_bar_u], b_p[2:, 0]))
    by_w = np.zeros(size)
    by_w[0] = dt
    c_y = np.zeros((3, size))
    c_y[0, 0], c_y[0, 1] = 1.0, -dynamics.h
    c_y[1, 1], c_y[2, 1] = -1.0, 1.0
    f_y = np.array([0.0, 1.0, 0.0])
    return Follower(plant, by_u, by_w, c_y, f_y)


def string_matrices(
    loop: LinearController,
    dynamics: ErrorDynamics,
    dt: float,
    actuator: Actuator,
    gain: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A [n, n], B [n], C [n]) of one follower's closed loop X' = A X + B w, v_e = C X, with
    X = (d, v_e, a, u_{k-1}, ..., u_{k-L}, m) the deviations from following at a constant speed
    (module docstring) and w the predecessor's speed; `gain` the actuator's as in
    `vehicle_matrices`."""
    f = follower(dynamics, dt, actuator, gain)
    size = f.plant.shape[0]
    d_c, c_c = loop.d.reshape(1, 3), loop.c
    width = loop.a.shape[0]
    top = np.hstack((f.plant + f.by_u[:, None] @ d_c @ f.c_y, f.by_u[:, None] @ c_c))
    bottom = np.hstack((loop.b @ f.c_y, loop.a))
    a_cl = np.vstack((top, bottom)) if width else top
    b_cl = np.concatenate((f.by_w + f.by_u * float((d_c @ f.f_y)[0]), loop.b @ f.f_y))
    c_cl = np.zeros(size + width)
    c_cl[1] = 1.0
    return a_cl, b_cl, c_cl


def gamma(
    loop: LinearController,
    dynamics: ErrorDynamics,
    dt: float,
    actuator: Actuator,
    omega: np.ndarray,
) -> np.ndarray:
    """Gamma(exp(j omega dt)) [K] (complex) at angular frequencies omega [K] in rad/s."""
    a, b, c = string_matrices(loop, dynamics, dt, actuator)
    q = np.exp(1j * np.asarray(omega, dtype=np.float64) * dt)
    systems = q[:, None, None] * np.eye(a.shape[0]) - a
    return np.linalg.solve(systems, np.broadcast_to(b, (len(q), len(b)))[..., None])[..., 0] @ c


def omega_grid(dt: float, points: int = 240) -> np.ndarray:
    """`points` log-spaced angular frequencies [rad/s] from `LOWEST` to pi / dt, the scan's."""
    return np.geomspace(LOWEST, math.pi / dt, points)


def peak(
    loop: LinearController, dynamics: ErrorDynamics, dt: float, actuator: Actuator
) -> tuple[float, float]:
    """(sup |Gamma| over omega in [`LOWEST`, pi / dt], the omega [rad/s] where it is reached):
    a log-spaced scan refined twice around its largest value (each round 41 points between
    its neighbours); (inf, nan) for a loop that is not stable on its own."""
    a, _, _ = string_matrices(loop, dynamics, dt, actuator)
    if np.max(np.abs(np.linalg.eigvals(a))) >= 1.0:
        return math.inf, math.nan
    omega = omega_grid(dt)
    for _ in range(3):
        magnitude = np.abs(gamma(loop, dynamics, dt, actuator, omega))
        best = int(np.argmax(magnitude))
        top, where = float(magnitude[best]), float(omega[best])
        low, high = omega[max(best - 1, 0)], omega[min(best + 1, len(omega) - 1)]
        omega = np.linspace(low, high, 41)
    return top, where


@dataclass(frozen=True)
class StringStability:
    """A controller's string stability around following at `v_e` [m/s]: sup |Gamma| (`peak`;
    inf where the loop itself is unstable) and the omega [rad/s] of it (0 for a string-stable
    loop, whose supremum 1 is approached at omega -> 0; NaN for an unstable one), on the plant's
    actuator, and the input delay and actuator lag [s] at which the peak first exceeds 1, the
    others nominal (None: not up to the scan's limit; the nominal value: already there)."""

    v_e: float
    peak: float
    omega: float
    delay: float | None
    lag: float | None

    @property
    def stable(self) -> bool:
        """Whether the string amplifies nothing (peak <= 1 to `ROUND_OFF`)."""
        return self.peak <= 1.0 + ROUND_OFF

    def as_dict(self) -> dict[str, float | bool | None]:
        return {
            "string_stable": self.stable,
            "gamma_peak": self.peak,
            "gamma_omega": self.omega,
            "string_delay_max": self.delay,
            "string_lag_max": self.lag,
        }


def string_stability(
    controller: Any,
    dynamics: ErrorDynamics,
    dt: float,
    actuator: Actuator,
    v_e: float = 20.0,
    limit: float = DELAY_LIMIT,
    loop: LinearController | None = None,
) -> StringStability:
    """The string stability of `controller` (or of its linearisation `loop`) on the plant of
    `actuator` (module docstring)."""
    loop = linearise(controller, v_e) if loop is None else loop

    def along(name: str) -> Any:
        def excess(value: float) -> float:
            top, _ = peak(loop, dynamics, dt, replace(actuator, **{name: value}))
            return top / (1.0 + ROUND_OFF)

        return excess

    top, where = peak(loop, dynamics, dt, actuator)
    resolution = dt / 20.0
    # Scanned a step at a time (the peak grows smoothly with both), then bisected.
    delay = first_loss(along("delay"), actuator.delay, limit, dt, resolution)
    lag = first_loss(along("tau"), actuator.tau, limit, dt, resolution)
    # A string-stable loop's supremum, 1, is approached as omega -> 0.
    where = 0.0 if top <= 1.0 + ROUND_OFF else where
    return StringStability(v_e=v_e, peak=top, omega=where, delay=delay, lag=lag)
