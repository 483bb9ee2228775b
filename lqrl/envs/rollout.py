"""The rollout: a pure function (controller, plant, x0, lead) -> trajectory tensors [T, B].

Built from torch ops over the batch, with the only Python loop over time, so autograd
differentiates a whole rollout end to end (through u into the controller's parameters and into
x0). The trainer, the simulator (log, video) and every table use it; what is measured on a
trajectory is `lqrl.results.metrics`'s business.

Where a rollout is differentiated only in the controller's parameters (x0 and the lead are
data), the plant has no shield and the controller is `Pointwise`, the loop runs without
recording a graph and the rollout is differentiated once, as a whole: its adjoint. With
s = (d, v_e, u_prev) the plant's state the control acts on, the closed loop's step is
s' = f(s, u), u = clip(pi(x(s))), and the gradient of a loss L booked on the states and controls
runs backwards over the steps,

    lambda_k = dL/ds_k + (F_s + F_u (du/ds))^T lambda_{k+1} + (du/ds)^T dL/du_k,
    dL/du_raw_k = (du/du_raw) (dL/du_k + F_u . lambda_{k+1}),

F_s, F_u the plant's derivative at step k (`Plant.linearise`) and du/ds = (du/du_raw)
(dpi/dx)(dx/ds). The policy's slope dpi/dx and its parameters' share of the gradient come from
ONE evaluation of the policy on every step's states at once (`Pointwise.linearise`), so a
step costs its forward ops and some 16 elementwise ones backwards, where recording it would
cost a graph of every step's ops. The trajectory's numbers are the loop's, the gradient
autograd's to round-off (tests/test_rollout_bound.py).
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, fields, replace
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from lqrl.envs.plant import (
    Linearisation,
    Move,
    Plant,
    PlantState,
    StepLog,
    VehicleLinearisation,
)
from lqrl.envs.scenarios import LeadProfile
from lqrl.envs.vehicle import ActuatorRows
from lqrl.limits import check_rollout

__all__ = [
    "Bindable",
    "Controller",
    "Pointwise",
    "Trajectory",
    "over_steps",
    "rollout",
    "takes_adjoint",
]


@runtime_checkable
class Bindable(Protocol):
    """A controller that offers `bound()`: itself for one rollout, with what depends only on
    its parameters computed once (`lqrl.policies.LearnedPolicy.bound`)."""

    def bound(self) -> Controller: ...


class Controller(Protocol):
    """State in, u out, with explicit memory so a rollout stays a pure function.

    `initial_memory(x0)` gives the memory [B, m] (m = 0 for memoryless controllers);
    `step(x, memory)` maps x [B, 3] = (z, v_r, v_e) to (u [B] in m/s^2, next memory).
    """

    def initial_memory(self, x0: Tensor) -> Tensor: ...

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]: ...


@runtime_checkable
class Pointwise(Protocol):
    """A memoryless controller (`lqrl.control.base.MemorylessController`) whose u for an episode
    depends on that episode's state alone. `linearise(x)` takes the states x [T, B, 3] of every
    step of a rollout at once and gives (u_raw [T, B], carrying the graph to the controller's
    parameters, and its slope du_raw/dx [T, B, 3], without one). `deterministic`: the same u
    for the same x at every call (no sampled estimate), so that this evaluation differentiates
    what the rollout applied."""

    deterministic: bool

    def linearise(self, x: Tensor) -> tuple[Tensor, Tensor]: ...


@dataclass(frozen=True)
class Trajectory(StepLog):
    """A rollout: every `StepLog` field stacked over steps, tensors [T, B] (step k holds the state
    the control was applied in), plus the time grid and the state after the last step.

    t [s]; z, d [m]; v_r, v_e, v_l [m/s]; u, a_l [m/s^2]; V, V_dot of the plant's candidate;
    penalty (eq. 8); reward (eq. 9); alive (the step counted: no collision before it and inside
    the profile); collided (collision at or before this step); shield_active, shield_feasible,
    shield_emergency (braking beyond u_min).
    `x_final` [B, 3] and `d_final` [B] are the state after the last step, `dt` [s] the step and
    `names` label the episodes. A trajectory read back from a log (`lqrl.sim.log`) holds only
    the counted steps and has no reward or penalty (NaN): a log does not record them.
    """

    t: Tensor
    x_final: Tensor
    d_final: Tensor
    dt: float
    names: tuple[str, ...]

    @property
    def batch(self) -> int:
        """B, the number of episodes."""
        return self.z.shape[1]

    def state(self) -> Tensor:
        """x [T, B, 3] = (z, v_r, v_e)."""
        return torch.stack((self.z, self.v_r, self.v_e), dim=-1)

    def returns(self) -> Tensor:
        """The return of each episode [B]: the sum of r_t over steps (eq. 9; no dt)."""
        return over_steps(self.reward)

    def select(self, index: int | slice | Tensor) -> Trajectory:
        """The trajectory of some of the episodes (batch columns); a slice gives views."""
        if isinstance(index, slice):
            update = {
                f.name: getattr(self, f.name)[:, index]
                for f in fields(self)
                if isinstance(getattr(self, f.name), Tensor)
                and f.name not in ("x_final", "d_final")
            }
            update["x_final"], update["d_final"] = self.x_final[index], self.d_final[index]
            return replace(self, names=self.names[index], **update)
        keep = torch.arange(self.batch)[index].reshape(-1)
        update = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "names":
                update[f.name] = tuple(value[i] for i in keep.tolist())
            elif f.name in ("x_final", "d_final"):
                update[f.name] = value[keep.to(value.device)]
            elif isinstance(value, Tensor):
                update[f.name] = value[:, keep.to(value.device)]
        return replace(self, **update)

    def detach(self) -> Trajectory:
        """The same trajectory cut from the autograd graph."""
        return replace(
            self,
            **{
                f.name: getattr(self, f.name).detach()
                for f in fields(self)
                if isinstance(getattr(self, f.name), Tensor)
            },
        )


def over_steps(values: Tensor) -> Tensor:
    """The sum over steps of values [T, B], per episode [B], each episode summed as a row of its
    own: a column-wise sum's order depends on how many episodes there are, and an episode's
    figures should not depend on which batch it ran in (a population member's on its
    population)."""
    return values.t().contiguous().sum(1)


def rollout(controller: Controller, plant: Plant, x0: Tensor, lead: LeadProfile) -> Trajectory:
    """Run the controller on the plant for every step of `lead`, batched over x0 [B, 3].

    Dtype and device follow x0; the plant's shield, if any, filters every control. For a
    replayed lead, x0's lead speed v_r0 + v_e0 must equal the recording's first speed. A rollout
    too large for this machine's memory is refused before it starts (`lqrl.limits`).
    """
    check_rollout(x0.shape[0], lead.steps, torch.is_grad_enabled())
    a_l = lead.a_l.to(x0)
    valid = lead.valid.to(x0.device)
    replay = None if lead.v_l is None else lead.v_l.to(x0)
    if replay is not None and not torch.allclose(plant.dynamics.lead_speed(x0), replay[0]):
        raise ValueError("x0's lead speed v_r0 + v_e0 differs from the replayed v_l(0)")
    cut = None if lead.cut is None else lead.cut.to(x0)
    jump = None if lead.jump is None else lead.jump.to(x0)
    if isinstance(controller, Bindable):
        controller = controller.bound()
    ego = None if lead.ego is None else lead.ego.to(x0.dtype, x0.device)
    state = plant.initial(x0, ego)
    at_once = takes_adjoint(controller, plant, x0, a_l, replay, cut, jump)
    memory = controller.initial_memory(x0)
    moves: list[Move] = []
    asked: list[Tensor] = []
    # Each step's slice of the lead, taken at once.
    none = (None,) * lead.steps
    speeds = none if replay is None else replay[1:].unbind(0)
    cuts = none if cut is None else cut.unbind(0)
    jumps = none if jump is None else jump.unbind(0)
    noises = none if ego is None or ego.noise is None else ego.noise.unbind(0)
    per_step = zip(a_l.unbind(0), speeds, valid.unbind(0), cuts, jumps, noises, strict=True)
    # The loop holds only the recursion; what each step books (reward, V, penalty) is computed
    # once over [T, B] afterwards, element by element, so the numbers are a per-step booking's.
    with torch.no_grad() if at_once else nullcontext():
        for a_k, v_k, valid_k, cut_k, jump_k, noise_k in per_step:
            x = plant.measure(state, noise_k)
            u, memory = controller.step(x, memory)
            move, state = plant.advance(state, x, u, a_k, v_k, valid_k, cut_k, jump_k, noise_k)
            moves.append(move)
            asked.append(u)
    stacked = Move(*(torch.stack(column) for column in zip(*moves, strict=True)))
    if at_once:
        assert isinstance(controller, Pointwise)
        differentiated = _differentiated if state.rows is None else _differentiated_vehicle
        stacked, state = differentiated(controller, plant, stacked, torch.stack(asked), state, cut)
    log = plant.book(stacked, valid)
    steps = torch.arange(lead.steps, dtype=torch.float64, device=x0.device) * lead.dt
    return Trajectory(
        t=steps.to(x0.dtype)[:, None].expand(-1, x0.shape[0]),
        x_final=plant.observe(state),
        d_final=state.d,
        dt=lead.dt,
        names=lead.names,
        **{f.name: getattr(log, f.name) for f in fields(StepLog)},
    )


def takes_adjoint(controller: Controller, plant: Plant, *data: Tensor | None) -> bool:
    """Whether `rollout` differentiates this controller on this plant by the adjoint (module
    docstring): a gradient is being recorded, the plant has no shield, the controller is
    `Pointwise` and deterministic and none of the data (x0, the lead's tensors) requires one."""
    return (
        torch.is_grad_enabled()
        and plant.shield is None
        and isinstance(controller, Pointwise)
        and controller.deterministic
        and not any(t is not None and t.requires_grad for t in data)
    )


def _differentiated(
    controller: Pointwise,
    plant: Plant,
    moves: Move,
    asked: Tensor,
    final: PlantState,
    cut: Tensor | None,
) -> tuple[Move, PlantState]:
    """The moves [T, B] and final state of a rollout run without a graph, with the gradient
    attached to what depends on the controller: x, d, u and u_prev of every step and the final
    state (module docstring). `asked` [T, B] are the controls the controller gave."""
    u_raw, slope = controller.linearise(moves.x)
    if not u_raw.requires_grad:
        return moves, final
    states = (
        torch.cat((moves.d, final.d[None])),
        torch.cat((moves.x[..., 2], final.v_e[None])),
        torch.cat((moves.u_prev, final.u_prev[None])),
    )
    linear = plant.linearise(moves, asked, cut)
    d, v_e, u_prev, u = _ClosedLoop.apply(
        u_raw, (*states, moves.u), linear, slope, plant.dynamics.h
    )
    x = plant.dynamics.observe(d[:-1], moves.v_l, v_e[:-1])
    # The ideal actuator's achieved acceleration is the applied control itself.
    moves = moves._replace(x=x, d=d[:-1], u=u, u_prev=u_prev[:-1], a_e=u, seen=x)
    return moves, replace(final, d=d[-1], v_e=v_e[-1], u_prev=u_prev[-1])


def _differentiated_vehicle(
    controller: Pointwise,
    plant: Plant,
    moves: Move,
    asked: Tensor,
    final: PlantState,
    cut: Tensor | None,
) -> tuple[Move, PlantState]:
    """`_differentiated` through the ego vehicle's actuator (`Plant._vehicle_recursion`): the
    policy is linearised at the states it saw (the sensors' errors are data), and the adjoint
    carries the achieved acceleration and the command queue as well (`_VehicleLoop`)."""
    u_raw, slope = controller.linearise(moves.seen)
    if not u_raw.requires_grad:
        return moves, final
    rows = final.rows
    assert rows is not None
    states = (
        torch.cat((moves.d, final.d[None])),
        torch.cat((moves.x[..., 2], final.v_e[None])),
        torch.cat((moves.u_prev, final.u_prev[None])),
    )
    linear = plant.linearise_vehicle(moves, asked, cut, rows)
    d, v_e, u_prev, u, a_e = _VehicleLoop.apply(
        u_raw, (*states, moves.u, moves.a_e), linear, slope, rows, plant.dt, plant.dynamics.h
    )
    x = plant.dynamics.observe(d[:-1], moves.v_l, v_e[:-1])
    seen = x + (moves.seen - moves.x)
    moves = moves._replace(x=x, d=d[:-1], u=u, u_prev=u_prev[:-1], a_e=a_e, seen=seen)
    return moves, replace(final, d=d[-1], v_e=v_e[-1], u_prev=u_prev[-1])


class _VehicleLoop(torch.autograd.Function):
    """`_ClosedLoop` through the actuator: the states d, v_e, u_prev [T + 1, B], the applied
    controls u and the achieved mean accelerations a_e [T, B] as a function of the controls
    u_raw [T, B] the controller gave. Per counted step, with the queue's history
    h = (u_k, u_{k-1}, ..., u_{k-L}), the applied command w = W . h, the target T(w) of slope m,
    a' = alpha a + (1 - alpha) T, a_bar = beta a + (1 - beta) T, v' = max(0, v + dt a_bar) and
    d' = c (d + dt (v_l - v)), the adjoints run backwards as

        bar_a = dL/da_bar_k + dt mv lam_v,   bar_w = m ((1 - alpha) lam_a + (1 - beta) bar_a),
        bar_h = W bar_w + (lam_q, 0),        mu = dL/du_k + bar_h_0 + lam_p,
        lam_a <- alpha lam_a + beta bar_a,   lam_q <- bar_h_{1..L},
        lam_d <- dL/dd_k + c lam_d + e_d mu,
        lam_v <- dL/dv_k + mv lam_v - dt c lam_d + e_v mu,   lam_p <- dL/dp_k,

    (mv the moving mask, e = du/ds the policy's slope as in `_ClosedLoop`), and pass through
    unchanged on steps that do not count; dL/du_raw_k = (du/du_raw) mu."""

    @staticmethod
    def forward(ctx, u_raw, values, linear, slope, rows, dt, h):  # type: ignore[override]
        ctx.linear, ctx.slope, ctx.rows, ctx.dt, ctx.h = linear, slope, rows, dt, h
        return values

    @staticmethod
    def backward(ctx, g_d, g_v, g_p, g_u, g_a):  # type: ignore[override]
        linear: VehicleLinearisation = ctx.linear
        rows: ActuatorRows = ctx.rows
        dt = ctx.dt
        zero = torch.zeros_like(g_u)
        slope_z, slope_vr, slope_ve = ctx.slope.unbind(-1)
        e_d = torch.where(linear.passes, slope_z, zero)
        e_v = torch.where(linear.passes, slope_ve - slope_vr - ctx.h * slope_z, zero)
        alive = linear.alive
        # Masks as factors: counted steps move the adjoints, the others pass them on.
        live = alive.to(g_u.dtype)
        mv = linear.moving.to(g_u.dtype) * live
        m = linear.slope * live
        c = linear.share
        planes = (g_d[:-1], g_v[:-1], g_p[:-1], g_u, g_a, e_d, e_v, live, mv, m, c)
        per_step = list(zip(*(plane.unbind(0) for plane in planes), strict=True))
        alpha, beta, weights = rows.alpha, rows.beta, rows.weights
        keep_a, keep_b = 1.0 - alpha, 1.0 - beta
        lam_d, lam_v, lam_p = g_d[-1], g_v[-1], g_p[-1]
        lam_a = torch.zeros_like(lam_d)
        lam_q = g_u.new_zeros(g_u.shape[1], rows.queue)
        pad = g_u.new_zeros(g_u.shape[1], 1)
        totals = []
        for gd, gv, gp, gu, ga, ed, ev, lv, mv_k, m_k, c_k in reversed(per_step):
            dead = 1.0 - lv
            bar_a = lv * ga + dt * mv_k * lam_v
            bar_w = m_k * (keep_a * lam_a + keep_b * bar_a)
            bar_h = weights * bar_w[:, None] + torch.cat((lam_q, pad), dim=1)
            mu = lv * (gu + bar_h[:, 0] + lam_p)
            totals.append(mu)
            lam_q = lv[:, None] * bar_h[:, 1:] + dead[:, None] * lam_q
            lam_a = lv * (alpha * lam_a + beta * bar_a) + dead * lam_a
            lam_d, lam_v, lam_p = (
                gd + (lv * c_k + dead) * lam_d + ed * mu,
                gv + (mv_k + dead) * lam_v - dt * lv * c_k * lam_d + ev * mu,
                gp + dead * lam_p,
            )
        totals.reverse()
        g_u_raw = torch.where(linear.passes, torch.stack(totals), zero)
        return g_u_raw, None, None, None, None, None, None


class _ClosedLoop(torch.autograd.Function):
    """The states d, v_e, u_prev [T + 1, B] and the applied controls u [T, B] of a rollout as a
    function of the controls u_raw [T, B] its controller gave (a graph back to the controller's
    parameters): the forward returns the rollout's values as they are, the backward is the
    closed loop's adjoint (module docstring), which gives dL/du_raw. Component by component:
    with e = du/ds = (du/du_raw)(dpi/dx)(dx/ds) and mu the total dL/du_k,

        mu = dL/du_k + v_u lam_v + p_u lam_p,
        lam_d <- dL/dd_k + d_d lam_d + e_d mu,
        lam_v <- dL/dv_k + d_v lam_d + v_v lam_v + e_v mu,
        lam_p <- dL/dp_k + p_p lam_p          (x does not depend on u_prev: e_p = 0),

    the partials those of `Plant.linearise`; dL/du_raw_k = (du/du_raw) mu."""

    @staticmethod
    def forward(ctx, u_raw, values, linear, slope, h):  # type: ignore[override]
        ctx.linear, ctx.slope, ctx.h = linear, slope, h
        return values

    @staticmethod
    def backward(ctx, g_d, g_v, g_p, g_u):  # type: ignore[override]
        linear: Linearisation = ctx.linear
        zero = torch.zeros_like(g_u)
        slope_z, slope_vr, slope_ve = ctx.slope.unbind(-1)
        # dx/ds by eq. 1: z = d - d0 - h v_e, v_r = v_l - v_e.
        e_d = torch.where(linear.passes, slope_z, zero)
        e_v = torch.where(linear.passes, slope_ve - slope_vr - ctx.h * slope_z, zero)
        planes = (g_d[:-1], g_v[:-1], g_p[:-1], g_u, e_d, e_v, *linear[:6])
        per_step = list(zip(*(plane.unbind(0) for plane in planes), strict=True))
        lam_d, lam_v, lam_p = g_d[-1], g_v[-1], g_p[-1]
        totals = []
        for gd, gv, gp, gu, ed, ev, d_d, d_v, v_v, p_p, v_u, p_u in reversed(per_step):
            mu = gu + v_u * lam_v + p_u * lam_p
            totals.append(mu)
            lam_d, lam_v, lam_p = (
                gd + d_d * lam_d + ed * mu,
                gv + d_v * lam_d + v_v * lam_v + ev * mu,
                gp + p_p * lam_p,
            )
        totals.reverse()
        g_u_raw = torch.where(linear.passes, torch.stack(totals), zero)
        return g_u_raw, None, None, None, None
