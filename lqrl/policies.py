"""Controllers behind one interface: state in, u out (the classical ones; learned ones follow).

Every controller is a `torch.nn.Module` with `initial_memory(x0) -> memory [B, m]` and
`step(x, memory) -> (u, memory)`, x [B, 3] = (z, v_r, v_e) (eq. 1), u [B] the commanded ego
acceleration in m/s^2 (the plant clips it to [u_min, u_max]). Memory is explicit so that a
rollout stays a pure function: PID keeps its integral and previous error there; memoryless
controllers use m = 0 and implement `forward(x) -> u`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lqrl.config import Config
from lqrl.lyapunov import lqr_gain

__all__ = [
    "Controller",
    "LQRController",
    "LinearController",
    "PIDController",
    "ZeroController",
    "classical_controllers",
]


class Controller(nn.Module):
    """Base of all controllers; memoryless ones override `forward(x) -> u [B]`."""

    def initial_memory(self, x0: Tensor) -> Tensor:
        """Memory at the start of an episode, [B, m]."""
        return x0.new_zeros(x0.shape[0], 0)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(u [B] in m/s^2, next memory) at state x [B, 3]."""
        return self(x), memory


class ZeroController(Controller):
    """u = 0: the ego keeps its speed; the floor every controller must beat."""

    def forward(self, x: Tensor) -> Tensor:
        return torch.zeros_like(x[..., 0])


class LinearController(Controller):
    """u = k_z z + k_vr v_r: the constant-time-headway law (k1, k2), and the LQR's form."""

    def __init__(self, k_z: float, k_vr: float) -> None:
        super().__init__()
        self.k_z = k_z
        self.k_vr = k_vr

    def forward(self, x: Tensor) -> Tensor:
        return self.k_z * x[..., 0] + self.k_vr * x[..., 1]

    def extra_repr(self) -> str:
        return f"k_z={self.k_z:.4g}, k_vr={self.k_vr:.4g}"


class LQRController(LinearController):
    """The discrete LQR on (z, v_r) for the reward's weights: the optimal reference for this
    linear plant and quadratic cost (see `lqrl.lyapunov.lqr_gain`)."""

    def __init__(self, cfg: Config) -> None:
        super().__init__(*lqr_gain(cfg.plant, cfg.reward))


class PIDController(Controller):
    """PID on the spacing error: u = kp z + ki sum(z dt) + kd (z - z_prev) / dt.

    Memory [B, 2] = (integral of z [m s], previous z [m]); the derivative is the backward
    difference of the measured z (z_dot itself contains u, eq. 2), zero at the first step.
    """

    def __init__(self, kp: float, ki: float, kd: float, dt: float) -> None:
        super().__init__()
        self.kp, self.ki, self.kd, self.dt = kp, ki, kd, dt

    def initial_memory(self, x0: Tensor) -> Tensor:
        return torch.stack((torch.zeros_like(x0[..., 0]), x0[..., 0]), dim=-1)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        z = x[..., 0]
        integral = memory[..., 0] + z * self.dt
        derivative = (z - memory[..., 1]) / self.dt
        u = self.kp * z + self.ki * integral + self.kd * derivative
        return u, torch.stack((integral, z), dim=-1)

    def extra_repr(self) -> str:
        return f"kp={self.kp:.4g}, ki={self.ki:.4g}, kd={self.kd:.4g}, dt={self.dt:.4g}"


def classical_controllers(cfg: Config) -> dict[str, Controller]:
    """Zero, PID, CTH and LQR with the configured gains, by name."""
    gains = cfg.controllers
    return {
        "zero": ZeroController(),
        "pid": PIDController(gains.pid.kp, gains.pid.ki, gains.pid.kd, cfg.plant.dt),
        "cth": LinearController(gains.cth.k1, gains.cth.k2),
        "lqr": LQRController(cfg),
    }
