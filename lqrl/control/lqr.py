"""The LQR reference: the optimal controller of this linear plant and quadratic cost, from
scipy's discrete Riccati solver, on the paper's plant (`LQR`) and on the plant with the ego's
actuator lag and delay as augmented states (`VehicleLQR`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch

from lqrl.envs.dynamics import ErrorDynamics
from lqrl.envs.vehicle import Actuator, delay_steps, delay_weights, lag_coefficients
from lqrl.errors import InputError

__all__ = ["LQR", "VehicleLQR", "vehicle_matrices"]


@dataclass(frozen=True)
class LQR:
    """The discrete LQR u = k_z z + k_vr v_r on e = (z, v_r) and its stage cost.

    The plant is eq. 2-3 Euler-discretised at dt (A_d = I + dt A, B_d = dt B; a_l is an exogenous
    disturbance the control cannot see), with the reward's stage cost w_z z^2 + w_a u^2 (eq. 9
    with w_j = 0): Q = diag(w_z, 0), R = w_a. Scaling Q and R by dt (a cost integrated over
    time) leaves the gain unchanged, so the return convention -- a plain sum of r_t over
    steps -- is this LQR's objective exactly. Table III gives (k_z, k_vr) = (2.83, 0.76) in
    [1/s^2, 1/s].
    """

    k_z: float
    k_vr: float
    w_z: float
    w_a: float

    @classmethod
    def design(cls, dynamics: ErrorDynamics, dt: float, w_z: float, w_a: float) -> LQR:
        """Solve the discrete algebraic Riccati equation for the plant at step dt [s].

        Refused (`InputError`, naming the config fields): no spacing or no control cost, or a
        Riccati equation without a stabilising solution.
        """
        if w_z <= 0:
            raise InputError(
                f"the LQR reference needs a spacing cost: reward.w_z must be > 0, got {w_z}"
            )
        if w_a <= 0:
            raise InputError(
                f"the LQR reference needs a control cost: reward.w_a must be > 0, got {w_a}"
            )
        a, b, _ = dynamics.error_matrices()
        a_d, b_d = np.eye(2) + dt * a, dt * b
        q, r = np.diag([w_z, 0.0]), np.array([[w_a]])
        try:
            p = scipy.linalg.solve_discrete_are(a_d, b_d, q, r)
        except (np.linalg.LinAlgError, ValueError) as err:
            raise InputError(
                f"the LQR reference has no stabilising solution for plant.dt = {dt}, "
                f"reward.w_z = {w_z}, reward.w_a = {w_a} ({err})"
            ) from None
        k = -np.linalg.solve(r + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
        return cls(k_z=float(k[0, 0]), k_vr=float(k[0, 1]), w_z=w_z, w_a=w_a)

    @property
    def gain(self) -> np.ndarray:
        """K [1, 2] with u = K e."""
        return np.array([[self.k_z, self.k_vr]])

    @property
    def q(self) -> np.ndarray:
        """The stage cost's state weight Q = diag(w_z, 0) [1/m^2]."""
        return np.diag([self.w_z, 0.0])

    @property
    def r(self) -> float:
        """The stage cost's control weight R = w_a [s^4/m^2]."""
        return self.w_a


def vehicle_matrices(
    dynamics: ErrorDynamics, dt: float, actuator: Actuator, gain: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A [n, n], B [n, 1], E [n, 1]) of the discrete error dynamics through the ego's
    actuator (`lqrl.envs.vehicle`) at step dt [s], linear (the reach not reached), on the
    augmented state xi = (z, v_r, a, u_{k-1}, ..., u_{k-L}), n = 3 + L:

        w = W . (u_k, u_{k-1}, ..., u_{k-L}),  T = g w,
        a_bar = beta a + (1 - beta) T,  a' = alpha a + (1 - alpha) T,
        z' = z + dt (v_r - h a_bar),  v_r' = v_r + dt (a_l - a_bar),

    the queue shifting by one (eq. 2-3 through the actuator; v_e does not enter). `gain` is g
    (default: the mean of the drive and brake gains, the linearisation at u = 0 of a car whose
    gains differ)."""
    g = 0.5 * (actuator.drive_gain + actuator.brake_gain) if gain is None else gain
    length = delay_steps(actuator.delay, dt)
    alpha, beta = (float(c) for c in lag_coefficients(torch.tensor([actuator.tau]), dt))
    weights = delay_weights(torch.tensor([actuator.delay], dtype=torch.float64), dt, length)[0]
    w = weights.numpy()
    n = 3 + length
    a, b, e = np.zeros((n, n)), np.zeros((n, 1)), np.zeros((n, 1))
    h = dynamics.h
    # T = g (w_0 u + sum_j w_j q_j): its share in the state and in u.
    t_state = np.zeros(n)
    t_state[3:] = g * w[1:]
    t_input = g * w[0]
    a_bar_state = (1.0 - beta) * t_state
    a_bar_state[2] += beta
    a_bar_input = (1.0 - beta) * t_input
    a[0, 0], a[0, 1] = 1.0, dt
    a[0] -= dt * h * a_bar_state
    b[0, 0] = -dt * h * a_bar_input
    a[1, 1] = 1.0
    a[1] -= dt * a_bar_state
    b[1, 0] = -dt * a_bar_input
    e[1, 0] = dt
    a[2] = (1.0 - alpha) * t_state
    a[2, 2] += alpha
    b[2, 0] = (1.0 - alpha) * t_input
    if length:
        b[3, 0] = 1.0
        for j in range(4, n):
            a[j, j - 1] = 1.0
    return a, b, e


@dataclass(frozen=True)
class VehicleLQR:
    """The discrete LQR on the actuator's augmented model (`vehicle_matrices`): u = K xi, the
    cost the same stage cost w_z z^2 + w_a u^2 as `LQR`; `gain` [1, n]. On the ideal actuator
    its (z, v_r) gains are `LQR`'s and the actuator's state has gain 0."""

    gain: np.ndarray
    actuator: Actuator
    dt: float
    w_z: float
    w_a: float

    @classmethod
    def design(
        cls, dynamics: ErrorDynamics, dt: float, w_z: float, w_a: float, actuator: Actuator
    ) -> VehicleLQR:
        """Solve the discrete Riccati equation of the augmented model; refused as `LQR.design`."""
        LQR.design(dynamics, dt, w_z, w_a)  # the same refusals, in the same words
        a, b, _ = vehicle_matrices(dynamics, dt, actuator)
        q = np.zeros_like(a)
        q[0, 0] = w_z
        r = np.array([[w_a]])
        try:
            p = scipy.linalg.solve_discrete_are(a, b, q, r)
        except (np.linalg.LinAlgError, ValueError) as err:
            raise InputError(
                f"the LQR reference has no stabilising solution for plant.actuator = "
                f"(tau {actuator.tau}, delay {actuator.delay}) at dt = {dt} ({err})"
            ) from None
        k = -np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        return cls(gain=k, actuator=actuator, dt=dt, w_z=w_z, w_a=w_a)

    @property
    def queue(self) -> int:
        """L, the past commands in the augmented state."""
        return self.gain.shape[1] - 3

    def describe(self) -> str:
        """Which model it was designed on, for tables."""
        act = self.actuator
        return f"tau {act.tau:g} s, delay {act.delay:g} s"
