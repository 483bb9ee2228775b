"""The robust safety shield (`lqrl.shield.RobustBarrier`) as numbers and one procedure, exported
beside the policy when the shield is part of the deployed controller.

The shield is a function of the measured state x = (z, v_r, v_e) [m, m/s, m/s], the command u
the policy asks for (clipped to [u_min, u_max]) and its memory: the last N commands it issued
(q_1 the newest, N = delay / dt rounded up) and an upper bound A [m/s^2] on the achieved
acceleration. It returns the largest command <= u whose worst case keeps the gap (searched on
a grid of `REFINEMENTS`, on the safe side), or -ego_decel where none does, and the next bound
A'. The controller then pushes that command onto its queue. At an episode's start the queue is
zeros and A = 0 (the actuator at rest), as `Shield.start` and the plant's initial state.

`ShieldForm` holds every constant in float64 (the lag's alpha and beta, computed as lqrl does,
and every product of constants lqrl computes in Python before it meets a tensor, so that the
exported arithmetic is lqrl's operation by operation); `ShieldForm.apply` is its numpy
reference; `lqrl.export.c` writes it as C. The one-step barrier of an ideal plant and the
Lyapunov decrease constraint are not exported (refused).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from lqrl.errors import InputError
from lqrl.shield import REFINEMENTS, RobustBarrier, Shield

__all__ = ["SHIELD_FORMAT", "ShieldForm", "shield_form"]

SHIELD_FORMAT = "lqrl-shield/1"


@dataclass(frozen=True)
class ShieldForm:
    """The robust barrier's constants (`RobustBarrier`'s fields, SI units), the plant's comfort
    limits u_min, u_max [m/s^2] and the search's (candidates, rounds)."""

    dt: float
    d0: float
    h: float
    d_min: float
    ego_decel: float
    lead_decel: float
    tau: float
    queue: int
    brake_gain: float
    drive_gain: float
    a_min: float
    a_max: float
    errors: tuple[float, float, float]
    alpha: float
    beta: float
    final_target: float
    u_min: float
    u_max: float
    refinements: tuple[int, int]

    # --- the procedure, in numpy (the reference the C file is tested against) ----------------

    def target(self, w: np.ndarray) -> np.ndarray:
        return np.where(
            w >= 0,
            np.minimum(self.drive_gain * w, self.a_max),
            np.maximum(self.brake_gain * w, self.a_min),
        )

    def stopping_sum(self, v: np.ndarray, decel: float) -> np.ndarray:
        v = np.maximum(v, 0.0)
        m = np.floor(v / (self.dt * decel))
        return self.dt * (m + 1.0) * (v - 0.5 * self.dt * decel * m) * (v > 0)

    def windows(self, queue: np.ndarray) -> np.ndarray:
        """Q_j [B, N + 1] of the queue [B, >= N] (`RobustBarrier.windows`)."""
        n = self.queue
        running = np.maximum.accumulate(queue[:, :n], axis=1)
        empty = np.full((len(queue), 1), -np.inf)
        return np.concatenate((running[:, ::-1], empty), axis=1)

    def margin(self, x: np.ndarray, queue: np.ndarray, c: np.ndarray, bound: np.ndarray):
        """The worst-case gap left at the stop [m] for commands c [..., B] (`margin`)."""
        e_d, e_vr, e_ve = self.errors
        v_l = np.maximum(x[:, 1] + x[:, 2] - e_vr - e_ve, 0.0)
        gap = x[:, 0] + self.d0 + self.h * x[:, 2]
        room = gap - e_d + self.stopping_sum(v_l, self.lead_decel) - self.d_min
        windows = self.target(np.maximum(self.windows(queue), -self.ego_decel)).T
        dt, alpha, beta, final = self.dt, self.alpha, self.beta, self.final_target
        v = np.broadcast_to(x[:, 2] + e_ve, c.shape)
        own = self.target(c)
        targets = [np.maximum(window, own) for window in windows]
        a = np.maximum(bound, targets[0])
        travel = dt * v
        for j, t_j in enumerate(targets):
            if j:
                travel = travel + dt * v
            v = np.maximum(v + dt * (beta * a + (1.0 - beta) * t_j), 0.0)
            a = alpha * a + (1.0 - alpha) * t_j
        if self.tau > 0:
            moving = (v > 0) | (beta * a + (1.0 - beta) * final > 0)
            v = np.where(moving, v + self.tau * np.maximum(a - final, 0.0), v)
        return room - travel - self.stopping_sum(v, -final)

    def apply(
        self, x: np.ndarray, u: np.ndarray, queue: np.ndarray, bound: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(the shielded command [B], the next bound [B], feasible [B]) at measured states
        x [B, 3] for commands u [B] (clipped to the comfort range), the queues [B, >= N] and
        bounds [B] (`Shield.project` of a robust shield)."""
        x, u = np.asarray(x, np.float64), np.asarray(u, np.float64)
        queue, bound = np.asarray(queue, np.float64), np.asarray(bound, np.float64)
        ok = self.margin(x, queue, u, bound) >= 0
        low = np.full_like(u, -self.ego_decel)
        feasible = self.margin(x, queue, low, bound) >= 0
        lo, hi = low, u
        count, rounds = self.refinements
        steps = (np.arange(1, count + 1, dtype=np.float64) / count)[:, None]
        for _ in range(rounds):
            candidates = lo + (hi - lo) * steps
            passing = self.margin(x, queue, candidates, bound) >= 0
            index = passing.sum(0) - 1
            cols = np.arange(len(u))
            below = np.where(index >= 0, candidates[np.maximum(index, 0), cols], lo)
            above = candidates[np.minimum(index + 1, count - 1), cols]
            lo, hi = below, np.where(index + 1 < count, above, hi)
        searched = np.where(feasible, lo, low)
        safe = np.where(ok, u, searched)
        top = self.target(np.maximum(self.windows(queue)[:, 0], safe))
        next_bound = np.maximum(top, self.alpha * bound + (1.0 - self.alpha) * top)
        return safe, next_bound, ok | feasible


def shield_form(shield: Shield) -> ShieldForm:
    """The form of a deployed shield; only the robust barrier without the decrease constraint
    is exported (anything else is an `InputError` naming what is not)."""
    barrier = shield.barrier
    if not isinstance(barrier, RobustBarrier):
        raise InputError(
            "export: only the robust shield is exported (lyapunov.shield.bounds with a lag, "
            "delay, gain or sensor bound); the one-step barrier of an ideal plant is not"
        )
    if shield.decrease:
        raise InputError(
            "export: the shield's Lyapunov decrease constraint (lyapunov.shield.decrease) is "
            "not exported"
        )
    alpha, beta = barrier.lag
    return ShieldForm(
        dt=float(barrier.dt),
        d0=float(barrier.dynamics.d0),
        h=float(barrier.dynamics.h),
        d_min=float(barrier.d_min),
        ego_decel=float(barrier.ego_decel),
        lead_decel=float(barrier.lead_decel),
        tau=float(barrier.tau),
        queue=int(barrier.queue),
        brake_gain=float(barrier.brake_gain),
        drive_gain=float(barrier.drive_gain),
        a_min=float(barrier.a_min),
        a_max=float(barrier.a_max),
        errors=tuple(float(e) for e in barrier.errors),  # type: ignore[arg-type]
        alpha=alpha,
        beta=beta,
        final_target=float(barrier.final_target),
        u_min=float(shield.u_min),
        u_max=float(shield.u_max),
        refinements=(int(REFINEMENTS[0]), int(REFINEMENTS[1])),
    )


def shield_as_dict(form: ShieldForm) -> dict[str, Any]:
    """The form as the JSON export writes it beside the policy's (`SHIELD_FORMAT`)."""
    return {"format": SHIELD_FORMAT, **asdict(form)}


def shield_from_dict(data: dict[str, Any]) -> ShieldForm:
    """The form of a JSON shield export (`shield_as_dict`); anything else is an `InputError`."""
    if not isinstance(data, dict) or data.get("format") != SHIELD_FORMAT:
        raise InputError(f"not an lqrl shield export (expected format {SHIELD_FORMAT})")
    fields = {k: v for k, v in data.items() if k != "format"}
    try:
        fields["errors"] = tuple(fields["errors"])
        fields["refinements"] = tuple(fields["refinements"])
        return ShieldForm(**fields)
    except (KeyError, TypeError) as err:
        raise InputError(f"damaged lqrl shield export ({err})") from None
