"""The rollout: a pure function (controller, plant, x0, lead) -> trajectory tensors [T, B].

Built from torch ops over the batch, with the only Python loop over time, so autograd
differentiates a whole rollout end to end (through u into the controller's parameters and into
x0). The trainer, the simulator (log, video) and every table use it; what is measured on a
trajectory is `lqrl.results.metrics`'s business.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from lqrl.envs.plant import Move, Plant, StepLog
from lqrl.envs.scenarios import LeadProfile
from lqrl.limits import check_rollout

__all__ = ["Bindable", "Controller", "Trajectory", "over_steps", "rollout"]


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
    state = plant.initial(x0)
    memory = controller.initial_memory(x0)
    moves: list[Move] = []
    # The loop holds only the recursion; what each step books (reward, V, penalty) is computed
    # once over [T, B] afterwards, element by element, so the numbers are a per-step booking's.
    for k in range(lead.steps):
        x = plant.observe(state)
        u, memory = controller.step(x, memory)
        move, state = plant.advance(
            state,
            x,
            u,
            a_l[k],
            None if replay is None else replay[k + 1],
            valid[k],
            None if cut is None else cut[k],
            None if jump is None else jump[k],
        )
        moves.append(move)
    stacked = Move(*(torch.stack(column) for column in zip(*moves, strict=True)))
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
