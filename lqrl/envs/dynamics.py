"""The ACC model (eq. 1-4), written once: the state, its maps to the physical gap and speeds, the
kinematics the plant integrates, and the linear form the LQR, both Lyapunov candidates and the
shield use.

Physical quantities: the gap d [m] (lead's rear to ego's front), the lead's and the ego's speeds
v_l, v_e [m/s], with kinematics d_dot = v_l - v_e, v_l_dot = a_l, v_e_dot = u (accelerations
[m/s^2]). The constant-time-headway policy asks for the reference gap d_ref(v_e) = d0 + h v_e, and
the paper's state (eq. 1) is

    x = (z, v_r, v_e),   z = d - d_ref(v_e),   v_r = v_l - v_e.

Differentiating eq. 1 along the kinematics gives eq. 2-4:

    z_dot = v_r - h u,   v_r_dot = a_l - u,   v_e_dot = u,

that is x_dot = A x + B u + E a_l with A = [[0, 1, 0], [0, 0, 0], [0, 0, 0]], B = (-h, -1, 1),
E = (0, 1, 0). The error coordinates e = (z, v_r) are its first two rows: v_e does not enter them,
which is why the LQR and the certified candidate live on e alone. Explicit Euler on the kinematics
is explicit Euler on eq. 2-4 exactly (both are linear), so the plant and the linear form describe
the same discrete system while neither car is stopped; tests/envs/test_dynamics.py checks every
user of the model against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["Components", "ErrorDynamics", "dot"]


@dataclass(frozen=True)
class ErrorDynamics:
    """The model of eq. 1-4 for a headway h [s] and standstill distance d0 [m].

    States are tensors x[..., 3] = (z, v_r, v_e); u and a_l are shaped x[..., 0]. Everything is
    batched, any dtype and device, and differentiable.
    """

    h: float
    d0: float

    def observe(self, d: Tensor, v_l: Tensor, v_e: Tensor) -> Tensor:
        """x = (z, v_r, v_e) of the physical gap and speeds (eq. 1): z = d - d_ref(v_e)."""
        return torch.stack((d - self.d0 - self.h * v_e, v_l - v_e, v_e), dim=-1)

    def gap(self, x: Tensor) -> Tensor:
        """The gap d = z + d_ref(v_e) = z + d0 + h v_e [m] at state x."""
        return x[..., 0] + self.d0 + self.h * x[..., 2]

    @staticmethod
    def lead_speed(x: Tensor) -> Tensor:
        """The lead's speed v_l = v_r + v_e [m/s] at state x."""
        return x[..., 1] + x[..., 2]

    @staticmethod
    def next_gap(d: Tensor, v_r: Tensor, dt: float) -> Tensor:
        """The gap after one explicit Euler step of d_dot = v_l - v_e = v_r [m]."""
        return d + dt * v_r

    @staticmethod
    def next_speed(v: Tensor, a: Tensor, dt: float) -> Tensor:
        """A car's speed after one Euler step at acceleration a, floored at 0: cars do not
        reverse [m/s]."""
        return torch.clamp(v + dt * a, min=0.0)

    @staticmethod
    def next_lead(v_l: Tensor, a_l: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """(effective a_l, next v_l) of a lead asked to accelerate at a_l: where it would
        reverse within the step it stops, so its effective acceleration is -v_l / dt."""
        unfloored = v_l + dt * a_l
        effective = torch.where(unfloored < 0, v_l / -dt, a_l)
        # `next_speed` of the same sum: computed once.
        return effective, torch.clamp(unfloored, min=0.0)

    @property
    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A [3, 3], B [3], E [3]) of x_dot = A x + B u + E a_l (eq. 2-4), float64."""
        a = np.zeros((3, 3))
        a[0, 1] = 1.0
        return a, np.array([-self.h, -1.0, 1.0]), np.array([0.0, 1.0, 0.0])

    def error_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A [2, 2], B [2, 1], E [2, 1]) on the error coordinates e = (z, v_r) (eq. 2-3)."""
        a, b, e = self.matrices
        return a[:2, :2], b[:2, None], e[:2, None]

    def drift(self, x: Tensor, a_l: Tensor) -> Components:
        """f(x, a_l) = A x + E a_l by component: the rate of (z, v_r, v_e) without control."""
        a, _, e = self.matrices
        parts = x.unbind(-1)
        return tuple(dot((*a[i], e[i]), (*parts, a_l)) for i in range(3))

    def input_gain(self) -> Components:
        """g = B by component, the rate of (z, v_r, v_e) per unit of u: x_dot = f + g u."""
        return tuple(float(b) for b in self.matrices[1])

    def rate(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor:
        """x_dot = A x + B u + E a_l (eq. 2-4), [..., 3]."""
        f, g = self.drift(x, a_l), self.input_gain()
        return torch.stack([f_i + g_i * u for f_i, g_i in zip(f, g, strict=True)], dim=-1)


Components = tuple[Tensor | float, ...]
"""A vector by component, each a tensor or a constant (float)."""


def dot(a: Components, b: Components) -> Tensor | float:
    """sum_i a_i b_i, skipping constant zeros and constant unit factors, so a sparse linear
    form over a few tensors costs only the products it has (the per-step hot path)."""
    total: Tensor | float = 0.0
    for a_i, b_i in zip(a, b, strict=True):
        if _constant(a_i, 0.0) or _constant(b_i, 0.0):
            continue
        term = b_i if _constant(a_i, 1.0) else a_i if _constant(b_i, 1.0) else a_i * b_i
        total = term if _constant(total, 0.0) else total + term
    return total


def _constant(value: Tensor | float, number: float) -> bool:
    return not isinstance(value, Tensor) and value == number
