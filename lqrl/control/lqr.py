"""The LQR reference: the optimal controller of this linear plant and quadratic cost, from
scipy's discrete Riccati solver."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from lqrl.envs.dynamics import ErrorDynamics
from lqrl.errors import InputError

__all__ = ["LQR"]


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
