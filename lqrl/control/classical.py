"""The classical references every learned policy is judged against: zero control (the floor),
PID on the spacing error, the constant-time-headway law and the LQR (the optimum; on a plant
with actuator lag and delay, the LQR of the augmented model, `VehicleLQRController`).

Each implements the rollout's `Controller` protocol: `initial_memory(x0) -> [B, m]` and
`step(x, memory) -> (u, memory)`, x [B, 3] = (z, v_r, v_e) (eq. 1), u [B] in m/s^2. Memory is
explicit so that a rollout stays a pure function: PID keeps its integral and previous error there.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lqrl.control.base import MemorylessController
from lqrl.control.lqr import LQR, VehicleLQR
from lqrl.envs.vehicle import delay_weights, lag_coefficients

__all__ = [
    "LQRController",
    "LinearController",
    "PIDController",
    "VehicleLQRController",
    "ZeroController",
]


class ZeroController(MemorylessController):
    """u = 0: the ego keeps its speed; the floor every controller must beat."""

    def forward(self, x: Tensor) -> Tensor:
        return torch.zeros_like(x[..., 0])


class LinearController(MemorylessController):
    """u = k_z z + k_vr v_r [m/s^2]: the constant-time-headway law (k1, k2), and the LQR's form."""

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
    linear plant and quadratic cost (`lqrl.control.lqr.LQR`)."""

    def __init__(self, lqr: LQR) -> None:
        super().__init__(lqr.k_z, lqr.k_vr)


class PIDController(nn.Module):
    """PID on the spacing error: u = kp z + ki sum(z dt) + kd D, D the backward difference
    (z - z_prev) / dt of the measured z (z_dot itself contains u, eq. 2), zero at the first
    step, filtered by a first-order low pass of time constant tf (backward Euler:
    D_k = a D_{k-1} + (1 - a) (z_k - z_{k-1}) / dt, a = tf / (tf + dt); tf = 0: unfiltered).

    Gains kp [1/s^2], ki [1/s^3], kd [1/s]; dt, tf [s]. Memory [B, 2] = (integral of z [m s],
    previous z [m]), and the filtered derivative D [m/s] with a filter ([B, 3]).
    """

    def __init__(self, kp: float, ki: float, kd: float, dt: float, tf: float = 0.0) -> None:
        super().__init__()
        self.kp, self.ki, self.kd, self.dt, self.tf = kp, ki, kd, dt, tf

    def initial_memory(self, x0: Tensor) -> Tensor:
        zero = torch.zeros_like(x0[..., 0])
        parts = (zero, x0[..., 0]) + ((zero,) if self.tf > 0 else ())
        return torch.stack(parts, dim=-1)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        z = x[..., 0]
        integral = memory[..., 0] + z * self.dt
        derivative = (z - memory[..., 1]) / self.dt
        if self.tf > 0:
            keep = self.tf / (self.tf + self.dt)
            derivative = keep * memory[..., 2] + (1.0 - keep) * derivative
            u = self.kp * z + self.ki * integral + self.kd * derivative
            return u, torch.stack((integral, z, derivative), dim=-1)
        u = self.kp * z + self.ki * integral + self.kd * derivative
        return u, torch.stack((integral, z), dim=-1)

    def extra_repr(self) -> str:
        return (
            f"kp={self.kp:.4g}, ki={self.ki:.4g}, kd={self.kd:.4g}, dt={self.dt:.4g}, "
            f"tf={self.tf:.4g}"
        )


class VehicleLQRController(nn.Module):
    """The LQR on the actuator's augmented model (`lqrl.control.lqr.VehicleLQR`): u = K xi,
    xi = (z, v_r, a, u_{k-1}, ..., u_{k-L}) [m, m/s, m/s^2, m/s^2, ...].

    The achieved acceleration a is not measured: the controller predicts it from the commands
    it gave (its memory), through the nominal actuator's delay, gain and lag, as a
    model-based observer does (exact on the nominal plant while neither the plant's limits
    [u_min, u_max], which it applies to its own commands, nor a shield changes them). Memory
    [B, 1 + L] = (predicted a, u_{k-1}, ..., u_{k-L})."""

    def __init__(self, lqr: VehicleLQR, u_min: float, u_max: float) -> None:
        super().__init__()
        act, dt = lqr.actuator, lqr.dt
        self.lqr, self.u_min, self.u_max = lqr, u_min, u_max
        self.k = torch.as_tensor(lqr.gain[0], dtype=torch.float64)
        tau = torch.tensor([act.tau], dtype=torch.float64)
        self.alpha = float(lag_coefficients(tau, dt)[0][0])
        delay = torch.tensor([act.delay], dtype=torch.float64)
        self.weights = delay_weights(delay, dt, lqr.queue)[0]
        self.act = act

    def initial_memory(self, x0: Tensor) -> Tensor:
        """The actuator at rest: a = 0, no command before."""
        return x0.new_zeros(x0.shape[0], 1 + self.lqr.queue)

    def at_rest(self) -> LinearController:
        """The law with the actuator at rest (a = 0, no command queued): u = K_z z + K_vr v_r,
        what a map over (z, v_r) of this controller draws."""
        return LinearController(float(self.k[0]), float(self.k[1]))

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        k = self.k.to(x)
        xi = torch.cat((x[..., :2], memory), dim=-1)
        u = xi @ k
        history = torch.cat(
            (torch.clamp(u, self.u_min, self.u_max)[..., None], memory[..., 1:]), -1
        )
        w = history @ self.weights.to(x)
        gained = torch.where(w >= 0, self.act.drive_gain * w, self.act.brake_gain * w)
        target = torch.clamp(gained, self.act.a_min, self.act.a_max)
        a_next = self.alpha * memory[..., 0] + (1.0 - self.alpha) * target
        return u, torch.cat((a_next[..., None], history[..., :-1]), dim=-1)

    def extra_repr(self) -> str:
        return f"{self.lqr.describe()}, K={[round(float(k), 4) for k in self.k]}"
