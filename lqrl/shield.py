"""The safety shield: a closed-form filter between the controller and the plant.

With one input every constraint on u is an interval, so projecting u onto their intersection is
a few clamps, not a QP (DESIGN: the shield is a closed-form clamp). Safety is layered as in
production cars (`lqrl.config.ShieldConfig`): the controller keeps to the comfort range, and the
shield brakes beyond it, down to the ego's emergency braking, only when the comfort range cannot
keep the gap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor

from lqrl.envs import ErrorDynamics, Plant
from lqrl.lyapunov import Candidate

__all__ = ["Barrier", "Shield", "ShieldResult"]


@dataclass(frozen=True)
class ShieldResult:
    """The shielded control and, per episode, whether all constraints were feasible, whether
    the shield changed the (limit-clipped) control, and whether it braked beyond u_min."""

    u: Tensor
    feasible: Tensor
    active: Tensor
    emergency: Tensor


@dataclass(frozen=True)
class Barrier:
    """The collision barrier H(x) = d - d_min - g_e(v_e) + g_l(v_l) [m], g(v) = v^2/(2 b) + v dt/2
    the stopping distance of the Euler plant at braking b [m/s^2]: the RSS safe distance with a
    response time of one step, b_e = `ego_decel` the ego's braking, b_l = `lead_decel` the
    hardest lead braking assumed. H >= 0 says the ego, braking at b_e from now, stays d_min [m]
    behind a lead that brakes at up to b_l (see `Shield` for the invariance)."""

    dynamics: ErrorDynamics
    dt: float
    d_min: float
    ego_decel: float
    lead_decel: float

    def __call__(self, x: Tensor) -> Tensor:
        """H(x) [m]: the gap left above d_min if both cars braked to a stop from now."""
        v_e = x[..., 2]
        return (
            self.dynamics.gap(x)
            - self.d_min
            - self._stop(v_e, self.ego_decel)
            + self._stop(self.dynamics.lead_speed(x), self.lead_decel)
        )

    def _stop(self, v: Tensor, decel: float) -> Tensor:
        return v**2 / (2.0 * decel) + 0.5 * self.dt * v

    def bound(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(upper bound on u that keeps H >= 0 at the next step, feasible within the ego's
        braking): g_e(v_e + dt u) <= S against the worst-case lead speed max(v_l - dt b_l, 0),
        i.e. u <= (r(S) - v_e) / dt with r the positive root; S < 0 is infeasible (-inf)."""
        model, dt, b_e = self.dynamics, self.dt, self.ego_decel
        v_e, v_l = x[..., 2], model.lead_speed(x)
        d_next = model.next_gap(model.gap(x), x[..., 1], dt)
        v_l_next = model.next_speed(v_l, torch.full_like(v_l, -self.lead_decel), dt)
        s = d_next - self.d_min + self._stop(v_l_next, self.lead_decel)
        feasible = s >= 0
        # g_e(v) = s  <=>  v = b_e (-dt/2 + sqrt(dt^2/4 + 2 s / b_e)); the floor keeps the
        # gradient finite where s < 0 (that branch is replaced below).
        root = b_e * (torch.sqrt(torch.clamp(dt**2 / 4 + 2.0 * s / b_e, min=1e-12)) - dt / 2)
        bound = torch.where(feasible, (root - v_e) / dt, torch.full_like(s, -math.inf))
        return bound, bound >= -b_e

    def _shortfall(self, x: Tensor, u: Tensor) -> Tensor:
        """S(x) - g_e(v_e + dt u) [m]: >= 0 iff `bound`(x) >= u (for v_e + dt u >= 0)."""
        model, dt = self.dynamics, self.dt
        d_next = model.next_gap(model.gap(x), x[..., 1], dt)
        v_l = model.lead_speed(x)
        v_l_next = model.next_speed(v_l, torch.full_like(v_l, -self.lead_decel), dt)
        s = d_next - self.d_min + self._stop(v_l_next, self.lead_decel)
        return s - self._stop(torch.clamp(x[..., 2] + dt * u, min=0.0), self.ego_decel)

    def ceiling_at_least(self, lo: Tensor, hi: Tensor, u: Tensor) -> Tensor:
        """Whether `bound`(x) >= u [N] for every state x of each box lo, hi [N, 3] (`lqrl.verify`),
        exactly: the shortfall S(x) - g_e(v_e + dt u) grows with z and v_r, so its least value
        lies at z_lo, v_r_lo; along v_e it is concave on either side of the lead's stopping
        kink (v_l - dt b_l = 0), since the lead's stopping distance curves by 1 / b_l and the
        ego's by 1 / b_e >= 1 / b_l, so the least value is at an end or at the kink. Boxes
        reaching below v_e = dt b_e, where the ego's distance is clamped too, are refused
        (False)."""
        v_lo, v_hi = lo[..., 2], hi[..., 2]
        kink = torch.clamp(self.dt * self.lead_decel - lo[..., 1], v_lo, v_hi)
        least = (
            torch.stack(
                [
                    self._shortfall(torch.stack((lo[..., 0], lo[..., 1], v), -1), u)
                    for v in (v_lo, v_hi, kink)
                ]
            )
            .min(0)
            .values
        )
        concave = (self.lead_decel >= self.ego_decel) & (v_lo >= self.dt * self.ego_decel)
        return concave & (least >= 1e-12 * (1.0 + hi[..., 0].abs() + hi[..., 2] ** 2))


@dataclass(frozen=True)
class Shield:
    """Projects u onto {collision barrier} ∩ [-ego_decel, u_max] (and, with `decrease`, the
    Lyapunov decrease within [u_min, u_max]), in closed form.

    - Collision barrier (`Barrier`, with b_e = `ego_decel` the ego's emergency braking): with
      u = -b_e and the lead braking at b_l, H is exactly invariant from step to step (up to a
      one-off dt^2 b_e / 8 when the ego comes to rest); H >= 0 with b_l >= b_e implies
      d >= d_min [m] whenever v_e >= v_l, and the gap grows otherwise. The shield requires
      H >= 0 at the next step (`Barrier.bound`). While following at the headway gap the bound is
      far above u_max, so the barrier does not act; it lowers u only when a lead's hard braking
      (or a vehicle cutting in) leaves less than the emergency stopping distance, and goes below
      u_min only when the comfort range can no longer keep H >= 0.
    - Lyapunov (with `decrease`): V_dot = a + b u (eq. 6, or the certified form), so
      V_dot + c V <= budget(a_l) is b u <= budget - c V - a: a half-line when b != 0; when b = 0
      it holds for every u or for none (then no u can help: it is dropped and reported
      infeasible). It moves u within the comfort range [u_min, u_max] only.

    Priority when they conflict: limits, then barrier (safety), then Lyapunov decrease: u is first
    clamped to the Lyapunov interval and [u_min, u_max], then to the barrier bound, itself kept
    in [-ego_decel, u_max] -- the projection onto the intersection when it is non-empty,
    otherwise the safe control nearest to decrease. When even the barrier is infeasible the
    shield brakes at -ego_decel. Differentiable almost everywhere (clamps with state-dependent
    bounds).

    The shield is built for `plant` (unshielded): its model, step, limits and candidate are the
    plant's, so what it predicts is what the plant does.
    """

    plant: Plant
    barrier: Barrier
    decrease: bool = False

    @classmethod
    def build(
        cls,
        plant: Plant,
        d_min: float,
        lead_decel: float,
        ego_decel: float,
        decrease: bool = False,
    ) -> Shield:
        """The shield for `plant` with a barrier of its model and step."""
        barrier = Barrier(plant.dynamics, plant.dt, d_min, ego_decel, lead_decel)
        return cls(plant, barrier, decrease)

    @property
    def candidate(self) -> Candidate:
        """The plant's candidate, whose decrease the shield enforces (the plant only books V
        and V_dot; the shield needs the candidate's affine form in u)."""
        return cast(Candidate, self.plant.candidate)

    @property
    def ego_decel(self) -> float:
        """The ego's emergency braking [m/s^2]."""
        return self.barrier.ego_decel

    @property
    def u_min(self) -> float:
        return self.plant.u_min

    @property
    def u_max(self) -> float:
        return self.plant.u_max

    def lyapunov_bounds(self, x: Tensor, a_l: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(lower, upper, feasible) of the interval where the decrease condition holds."""
        cand = self.candidate
        offset, slope = cand.affine_derivative(x, a_l)
        rhs = cand.budget(a_l) - cand.c * cand.value(x) - offset
        positive, negative = slope > 0, slope < 0
        safe_slope = torch.where(positive | negative, slope, torch.ones_like(slope))
        edge = rhs / safe_slope
        inf = torch.full_like(edge, math.inf)
        lower = torch.where(negative, edge, -inf)
        upper = torch.where(positive, edge, inf)
        feasible = positive | negative | (rhs >= 0)
        return lower, upper, feasible

    def project(self, x: Tensor, u: Tensor, a_l: Tensor) -> ShieldResult:
        """Shield the control u (already clipped to [u_min, u_max]) at state x, lead accel a_l."""
        ceiling, feasible = self.barrier.bound(x)
        ceiling = torch.clamp(ceiling, min=-self.ego_decel, max=self.u_max)
        if self.decrease:
            lower, upper, lyap_ok = self.lyapunov_bounds(x, a_l)
            feasible = feasible & lyap_ok & (lower <= ceiling) & (upper >= self.u_min)
            u_in = torch.clamp(torch.minimum(torch.maximum(u, lower), upper), min=self.u_min)
        else:
            u_in = u
        safe = torch.minimum(u_in, ceiling)
        return ShieldResult(
            u=safe, feasible=feasible, active=safe != u, emergency=safe < self.u_min
        )
