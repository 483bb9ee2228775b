"""Wave-damping controllers from the ring-road field experiment of Stern et al., "Dissipation of
stop-and-go waves via control of autonomous vehicles: Field experiments", Transportation
Research Part C 89, 205-221 (2018): the FollowerStopper and the PI controller with saturation,
the literature's rows beside lqrl's controllers on the ring.

Both command a speed v_cmd [m/s], which the vehicle tracks by u = (v_cmd - v) / t_track
[m/s^2] (the plant clips u to its limits). With t_track = dt, the step, this is Flow's
implementation of both (flow-project/flow, controllers/velocity_controllers.py): v_cmd is
reached in one step where the limits allow it.

In lqrl's coordinates x = (z, v_r, v_e) (eq. 1) the gap is d = z + d0 + h v_e [m], the lead's
speed v_l = v_r + v_e and the approach Delta v = v_l - v_e = v_r.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lqrl.control.base import MemorylessController
from lqrl.envs.dynamics import ErrorDynamics

__all__ = ["FollowerStopper", "PISaturation"]


class FollowerStopper(MemorylessController):
    """The FollowerStopper (Stern et al. 2018, eq. 5-6): with v = min(max(v_l, 0), U) and the
    approach Delta v_- = min(v_l - v_e, 0),

        v_cmd = 0                                   d <= dx_1
                v (d - dx_1) / (dx_2 - dx_1)        dx_1 < d <= dx_2
                v + (U - v) (d - dx_2) / (dx_3 - dx_2)   dx_2 < d <= dx_3
                U                                   d > dx_3,

    dx_k = dx0_k + Delta v_-^2 / (2 d_k), with dx0 = (4.5, 5.25, 6.0) m and d = (1.5, 1.0,
    0.5) m/s^2 (ibid., section 3.1). U [m/s] is the desired speed."""

    def __init__(
        self,
        dynamics: ErrorDynamics,
        dt: float,
        desired: float = 4.15,
        t_track: float | None = None,
        dx0: tuple[float, float, float] = (4.5, 5.25, 6.0),
        decel: tuple[float, float, float] = (1.5, 1.0, 0.5),
    ) -> None:
        super().__init__()
        if not (desired > 0 and math.isfinite(desired)):
            raise ValueError(f"FollowerStopper: U must be a number > 0, got {desired}")
        self.dynamics, self.desired = dynamics, desired
        self.t_track = dt if t_track is None else t_track
        self.dx0, self.decel = dx0, decel

    def command_speed(self, d: Tensor, v_l: Tensor, v_e: Tensor) -> Tensor:
        """v_cmd [m/s] at gap d [m], lead speed v_l and own speed v_e [m/s]."""
        u_des = self.desired
        v = torch.clamp(v_l, min=0.0, max=u_des)
        approach = torch.clamp(v_l - v_e, max=0.0) ** 2
        dx1, dx2, dx3 = (
            x0 + approach / (2.0 * dk) for x0, dk in zip(self.dx0, self.decel, strict=True)
        )
        ramp_low = v * (d - dx1) / (dx2 - dx1)
        ramp_high = v + (u_des - v) * (d - dx2) / (dx3 - dx2)
        cmd = torch.where(d <= dx2, ramp_low, torch.where(d <= dx3, ramp_high, u_des))
        return torch.where(d <= dx1, torch.zeros_like(cmd), cmd)

    def forward(self, x: Tensor) -> Tensor:
        v_e = x[..., 2]
        v_cmd = self.command_speed(self.dynamics.gap(x), x[..., 1] + v_e, v_e)
        return (v_cmd - v_e) / self.t_track

    def extra_repr(self) -> str:
        return f"U={self.desired:.4g}, t_track={self.t_track:.4g}"


class PISaturation(nn.Module):
    """The PI controller with saturation (Stern et al. 2018, section 3.2, as Flow implements
    it): the desired speed U is the mean of the vehicle's own speeds over the last `window`
    [s] (the integral part), raised by up to v_catch [m/s] where the gap is large,

        v_target = U + v_catch min(max((d - g_l) / (g_u - g_l), 0), 1),

    blended with the lead's speed where the gap is short (the saturation),

        alpha = min(max((d - dx_s) / gamma, 0), 1),  dx_s = max(2 Delta v, 4) m,
        beta = 1 - alpha / 2,
        v_cmd' = beta (alpha v_target + (1 - alpha) v_l) + (1 - beta) v_cmd,

    with g_l = 7 m, g_u = 30 m, v_catch = 1 m/s, gamma = 2 m, and u = (v_cmd' - v_e) / t_track
    capped above at `a_max` [m/s^2]. Memory [B, n + 2]: the speeds of the last n = window / dt
    steps (the oldest last), how many of them were seen, and v_cmd."""

    def __init__(
        self,
        dynamics: ErrorDynamics,
        dt: float,
        window: float = 38.0,
        t_track: float | None = None,
        a_max: float = 1.0,
        g_l: float = 7.0,
        g_u: float = 30.0,
        v_catch: float = 1.0,
        gamma: float = 2.0,
    ) -> None:
        super().__init__()
        self.dynamics, self.dt = dynamics, dt
        self.samples = max(1, round(window / dt) - 1)
        """n: Flow keeps int(38 / dt) - 1 speeds."""
        self.t_track = dt if t_track is None else t_track
        self.a_max, self.g_l, self.g_u, self.v_catch, self.gamma = a_max, g_l, g_u, v_catch, gamma

    def initial_memory(self, x0: Tensor) -> Tensor:
        """No speed seen, v_cmd = 0 (Flow's start): [B, n + 2] zeros."""
        return x0.new_zeros(x0.shape[0], self.samples + 2)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(u [B] in m/s^2, next memory) at state x [B, 3] (class docstring)."""
        n = self.samples
        v_e, d, dv = x[..., 2], self.dynamics.gap(x), x[..., 1]
        speeds = torch.cat((v_e[:, None], memory[:, : n - 1]), dim=1)
        seen = torch.clamp(memory[:, n] + 1.0, max=float(n))
        mean = speeds.sum(1) / seen
        v_target = mean + self.v_catch * torch.clamp((d - self.g_l) / (self.g_u - self.g_l), 0, 1)
        dx_s = torch.clamp(2.0 * dv, min=4.0)
        alpha = torch.clamp((d - dx_s) / self.gamma, 0.0, 1.0)
        beta = 1.0 - 0.5 * alpha
        v_l = dv + v_e
        v_cmd = beta * (alpha * v_target + (1.0 - alpha) * v_l) + (1.0 - beta) * memory[:, n + 1]
        u = torch.clamp((v_cmd - v_e) / self.t_track, max=self.a_max)
        return u, torch.cat((speeds, seen[:, None], v_cmd[:, None]), dim=1)

    def forward(self, x: Tensor) -> Tensor:
        """u at x [B, 3] with nothing seen before (the first step)."""
        return self.step(x, self.initial_memory(x))[0]

    def extra_repr(self) -> str:
        return f"window={self.samples * self.dt:.4g}s, t_track={self.t_track:.4g}"
