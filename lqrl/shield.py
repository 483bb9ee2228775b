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
from functools import cached_property
from typing import cast

import torch
from torch import Tensor

from lqrl.config import ShieldBounds
from lqrl.envs import ErrorDynamics, Plant, PlantState
from lqrl.envs.vehicle import delay_steps, lag_coefficients
from lqrl.lyapunov import Candidate

__all__ = ["REFINEMENTS", "Barrier", "RobustBarrier", "Shield", "ShieldResult", "stopping_sum"]


@dataclass(frozen=True)
class ShieldResult:
    """The shielded control and, per episode, whether all constraints were feasible, whether
    the shield changed the (limit-clipped) control, and whether it braked beyond u_min; the
    robust barrier's memory after the step (`bound`; None for the one-step barrier)."""

    u: Tensor
    feasible: Tensor
    active: Tensor
    emergency: Tensor
    bound: Tensor | None = None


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


def stopping_sum(v: Tensor, decel: float, dt: float) -> Tensor:
    """dt sum_{i >= 0} max(0, v - i dt decel) [m]: the distance the Euler plant covers from
    speed v [m/s] braking at `decel` [m/s^2] (the gap moves by dt times the speed at the start
    of each step), exactly: with m = floor(v / (dt decel)), dt (m + 1) (v - dt decel m / 2);
    0 for v <= 0. It satisfies E(v) = dt v + E(v - dt decel) for v >= 0."""
    v = torch.clamp(v, min=0.0)
    m = torch.floor(v / (dt * decel))
    return dt * (m + 1.0) * (v - 0.5 * dt * decel * m) * (v > 0)


@dataclass(frozen=True)
class RobustBarrier:
    """The collision barrier for every plant within stated bounds (`lqrl.config.ShieldBounds`):
    an actuator lag up to `tau` [s], an input delay up to `delay` [s], a brake gain of at least
    `brake_gain`, a drive gain of at most `drive_gain`, the actuator's reach from a_min
    to a_max [m/s^2], and measurement errors of at most `errors` (gap [m], v_r, v_e [m/s]).

    It asks, for a command c now: if the ego commands -`ego_decel` from the next step on, does
    it stop at least d_min [m] behind a lead braking at up to `lead_decel` from now, for every
    such plant? The worst case is computed, not sampled:

    - the state: the least gap d - e_d, the highest ego speed v_e + e_ve and the lowest lead
      speed v_l - e_vr - e_ve the measurement allows;
    - the commands the actuator may apply in the next N + 1 steps (N = delay / dt, rounded up):
      at step j any of the commands issued in the last N - j steps (the plant's queue), c, or
      the emergency command, so at most W_j = max(q_1, ..., q_{N-j}, c); their largest target
      T_j = min(a_max, drive_gain W_j) for W_j >= 0, max(a_min, brake_gain W_j) below, which
      falls with j;
    - the achieved acceleration: at most the shield's memory A (an upper bound it carries from
      its own commands, `bound`), relaxing towards T_j with the slowest lag: with targets that
      fall and a >= T, a larger tau keeps a higher, so tau_max is the worst case, and the ego's
      speed over steps 0..N follows the plant's own recursion from there;
    - after the N + 1 steps the target is T_inf = max(a_min, -brake_gain ego_decel) for every
      plant; the lag's remaining excess adds at most tau (a - T_inf) to the speed (the sum of
      beta alpha^l dt), so the ego covers at most `stopping_sum` from v + tau (a - T_inf) at
      -T_inf, and the lead at least `stopping_sum` from its speed at lead_decel.

    With the lead assumed to brake at least as hard as the weakest emergency braking
    (lead_decel >= brake_gain ego_decel, refused otherwise by the config), the worst-case gap
    is smallest now or at the stop, so "final gap >= d_min" keeps every future gap >= d_min,
    and the condition is recursive: its worst case one step later, along the emergency
    command, is the tail of this one (the lag's bound, the queue's window and the stopping
    sums each shift by one step exactly). The measured state moves the check, not the truth:
    since the true state is inside the errors' box, a command that passes the worst case
    keeps the true state safe, and where none passes, braking at -ego_decel keeps it safe by
    the recursion. It assumes an episode starts at rest in the actuator (a = 0, no earlier
    command) from a safe state, and no vehicle cutting in (which moves the state by more
    than any bound)."""

    dynamics: ErrorDynamics
    dt: float
    d_min: float
    ego_decel: float
    lead_decel: float
    tau: float
    delay: float
    brake_gain: float
    drive_gain: float
    a_min: float
    a_max: float
    errors: tuple[float, float, float]

    @cached_property
    def queue(self) -> int:
        """N, the past commands the worst case reads."""
        return delay_steps(self.delay, self.dt)

    @cached_property
    def lag(self) -> tuple[float, float]:
        """(alpha, beta) of the slowest lag (`lqrl.envs.vehicle.lag_coefficients`)."""
        alpha, beta = lag_coefficients(torch.tensor([self.tau], dtype=torch.float64), self.dt)
        return float(alpha[0]), float(beta[0])

    @cached_property
    def final_target(self) -> float:
        """T_inf: the weakest acceleration the emergency command achieves [m/s^2] (< 0)."""
        return max(self.a_min, -self.brake_gain * self.ego_decel)

    def target(self, w: Tensor) -> Tensor:
        """The largest target the actuator may ask for at command w [m/s^2]."""
        return torch.where(
            w >= 0,
            torch.clamp(self.drive_gain * w, max=self.a_max),
            torch.clamp(self.brake_gain * w, min=self.a_min),
        )

    def windows(self, queue: Tensor) -> Tensor:
        """Q_j = max(q_1, ..., q_{N-j}) [B, N + 1] of the queue [B, L] (q_1 the last command),
        -inf where the window is empty (j = N)."""
        n = self.queue
        past = queue[:, :n]
        # Running maximum from the oldest command in reach back to the newest: Q_j covers q_1
        # to q_{N-j}, so Q_j = cummax over q_1.. q_{N-j}.
        running = torch.cummax(past, dim=1).values if n else past
        empty = torch.full_like(queue[:, :1], -math.inf)
        return torch.cat((running.flip(1), empty), dim=1)

    def situation(self, x: Tensor, queue: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """What the worst case needs of a step besides the command: the highest ego speed
        [B], the least gap plus the lead's least stopping distance less d_min [B] in m, and
        the largest targets of the queue's windows [N + 1, B] (the target is increasing in
        the command, so T(max(Q_j, c)) = max(T(Q_j), T(c)))."""
        model, dt = self.dynamics, self.dt
        e_d, e_vr, e_ve = self.errors
        v_l = torch.clamp(model.lead_speed(x) - e_vr - e_ve, min=0.0)
        room = model.gap(x) - e_d + stopping_sum(v_l, self.lead_decel, dt) - self.d_min
        windows = self.target(self.windows(queue).clamp(min=-self.ego_decel)).t()
        return x[..., 2] + e_ve, room, windows

    def margin(self, situation: tuple[Tensor, Tensor, Tensor], c: Tensor, bound: Tensor) -> Tensor:
        """The worst-case gap left above d_min at the stop [m] for commands c [..., B] now in a
        `situation` [B] with the memory `bound` [B] (class docstring); c may carry leading
        candidate axes."""
        v0, room, windows = situation
        dt, tau = self.dt, self.tau
        alpha, beta = self.lag
        final = self.final_target
        v = v0.expand_as(c)
        own = self.target(c)
        targets = [torch.maximum(window, own) for window in windows.unbind(0)]
        a = torch.maximum(bound, targets[0])
        travel = dt * v
        for j, t_j in enumerate(targets):
            if j:
                travel = travel + dt * v
            v = torch.clamp(v + dt * (beta * a + (1.0 - beta) * t_j), min=0.0)
            a = alpha * a + (1.0 - alpha) * t_j
        if tau > 0:
            # Stopped and still braking: the speed stays 0 (the lag's excess cannot move it).
            moving = (v > 0) | (beta * a + (1.0 - beta) * final > 0)
            v = torch.where(moving, v + tau * torch.clamp(a - final, min=0.0), v)
        return room - travel - stopping_sum(v, -final, dt)

    def next_bound(self, c: Tensor, queue: Tensor, bound: Tensor) -> Tensor:
        """The memory after a step with command c: an upper bound on the achieved acceleration,
        max over the lags of alpha A + (1 - alpha) T_0 (linear in alpha: an end)."""
        alpha, _ = self.lag
        top = self.target(torch.maximum(self.windows(queue)[:, 0], c))
        return torch.maximum(top, alpha * bound + (1.0 - alpha) * top)


REFINEMENTS = (8, 5)
"""The robust shield's search for the largest safe command: `REFINEMENTS[0]` candidates a round
over `REFINEMENTS[1]` rounds, the bracket narrowing 8-fold each, always kept on the safe side:
at most (u_max + ego_decel) / 8^5, about 4e-4 m/s^2, more braking than the exact answer. Few
candidates over more rounds: on large batches the candidates' arithmetic, not the rounds' op
count, is what costs."""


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
    barrier: Barrier | RobustBarrier
    decrease: bool = False

    @classmethod
    def build(
        cls,
        plant: Plant,
        d_min: float,
        lead_decel: float,
        ego_decel: float,
        decrease: bool = False,
        bounds: ShieldBounds | None = None,
    ) -> Shield:
        """The shield for `plant` with a barrier of its model and step: the one-step barrier
        for the ideal plant's bounds (None or ideal `bounds`), else the robust one."""
        if bounds is None or bounds.ideal:
            barrier: Barrier | RobustBarrier = Barrier(
                plant.dynamics, plant.dt, d_min, ego_decel, lead_decel
            )
        else:
            act = plant.actuator
            barrier = RobustBarrier(
                plant.dynamics,
                plant.dt,
                d_min,
                ego_decel,
                lead_decel,
                bounds.tau,
                bounds.delay,
                bounds.brake_gain,
                bounds.drive_gain,
                act.a_min,
                act.a_max,
                (bounds.gap, bounds.v_r, bounds.v_e),
            )
        return cls(plant, barrier, decrease)

    @property
    def robust(self) -> bool:
        """Whether the barrier holds for bounded mismatch (`RobustBarrier`)."""
        return isinstance(self.barrier, RobustBarrier)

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

    @property
    def queue(self) -> int:
        """The past commands the shield reads from the plant state (the robust barrier's N)."""
        return self.barrier.queue if isinstance(self.barrier, RobustBarrier) else 0

    def start(self, like: Tensor) -> Tensor | None:
        """The shield's memory at an episode's start: the robust barrier's bound on the
        achieved acceleration, 0 (the actuator at rest); none for the one-step barrier."""
        return torch.zeros_like(like) if self.robust else None

    def project(
        self, x: Tensor, u: Tensor, a_l: Tensor, s: PlantState | None = None
    ) -> ShieldResult:
        """Shield the control u (already clipped to [u_min, u_max]) at the measured state x,
        lead accel a_l; the robust barrier reads the plant state `s` (the commands issued
        before and its memory)."""
        if isinstance(self.barrier, RobustBarrier):
            if s is None or s.queue is None or s.bound is None:
                raise ValueError("the robust shield needs the plant state (its queue and bound)")
            return self._robust(self.barrier, x, u, s.queue, s.bound)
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

    @staticmethod
    def _search(
        barrier: RobustBarrier,
        situation: tuple[Tensor, Tensor, Tensor],
        u: Tensor,
        bound: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """(the largest command in [-ego_decel, u] the barrier passes, to `REFINEMENTS`'s
        resolution on the safe side, or -ego_decel where none does; whether one does) for
        episodes whose u fails."""
        low = torch.full_like(u, -barrier.ego_decel)
        feasible = barrier.margin(situation, low, bound) >= 0
        lo, hi = low, u
        count, rounds = REFINEMENTS
        steps = torch.arange(1, count + 1, dtype=u.dtype, device=u.device)[:, None] / count
        for _ in range(rounds):
            candidates = lo + (hi - lo) * steps
            passing = barrier.margin(situation, candidates, bound) >= 0
            # The last passing candidate (they pass up to some index, the margin being
            # monotone in c) and the first failing one bracket the answer.
            index = passing.sum(0) - 1
            below = torch.where(index >= 0, candidates.gather(0, index.clamp(min=0)[None])[0], lo)
            above = candidates.gather(0, (index + 1).clamp(max=count - 1)[None])[0]
            lo, hi = below, torch.where(index + 1 < count, above, hi)
        return torch.where(feasible, lo, low), feasible

    def _robust(
        self, barrier: RobustBarrier, x: Tensor, u: Tensor, queue: Tensor, bound: Tensor
    ) -> ShieldResult:
        """The largest command <= u that the robust barrier passes (`REFINEMENTS`), else the
        emergency command; the memory after it."""
        situation = barrier.situation(x, queue)
        ok = barrier.margin(situation, u, bound) >= 0
        safe, feasible = u, ok
        if not bool(ok.all()):
            # Only the episodes the command fails in are searched.
            rows = (~ok).nonzero()[:, 0]
            part = tuple(value[..., rows] for value in situation)
            found, possible = self._search(barrier, part, u[rows], bound[rows])
            safe = u.index_put((rows,), found)
            feasible = ok.index_put((rows,), possible)
        return ShieldResult(
            u=safe,
            feasible=feasible,
            active=safe != u,
            emergency=safe < self.u_min,
            bound=barrier.next_bound(safe, queue, bound),
        )
