"""The rollout: a pure function (controller, x0, lead, config) -> trajectory tensors [T, B].

Built from torch ops over the batch, with the only Python loop over time, so autograd
differentiates a whole rollout end to end (through u into the controller's parameters and into
x0). The trainer and the simulator (log, video) both use it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Protocol

import torch
from torch import Tensor

from lqrl.config import Config
from lqrl.envs.plant import Plant, StepLog
from lqrl.envs.scenarios import LeadProfile
from lqrl.lyapunov import Candidate, CertifiedCandidate, make_candidate

__all__ = ["Controller", "Trajectory", "evaluate", "format_table", "rollout"]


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

    t [s]; z, d [m]; v_r, v_e, v_l [m/s]; u, a_l [m/s^2]; V, V_dot of the configured candidate;
    penalty (eq. 8); reward (eq. 9); alive (the step counted: no collision before it and inside
    the profile); collided (collision at or before this step); shield_active, shield_feasible.
    `x_final` [B, 3] and `d_final` [B] are the state after the last step; `names` label episodes.
    """

    t: Tensor
    x_final: Tensor
    d_final: Tensor
    names: tuple[str, ...]

    def state(self) -> Tensor:
        """x [T, B, 3] = (z, v_r, v_e)."""
        return torch.stack((self.z, self.v_r, self.v_e), dim=-1)

    def returns(self) -> Tensor:
        """Sum of r_t over steps [B] (eq. 9; no dt)."""
        return self.reward.sum(0)

    def _masked_mean(self, values: Tensor) -> Tensor:
        mask = self.alive.to(values.dtype)
        return (values * mask).sum(0) / mask.sum(0).clamp(min=1)

    def rmse_z(self) -> Tensor:
        """sqrt(mean z^2) over the counted steps [m], per episode."""
        return self._masked_mean(self.z**2).sqrt()

    def mean_abs_u(self) -> Tensor:
        """mean |u| over the counted steps [m/s^2], per episode."""
        return self._masked_mean(self.u.abs())

    def min_gap(self) -> Tensor:
        """Smallest gap d over the episode, the final one included [m] (<= 0: collided)."""
        return torch.minimum(self.d.min(0).values, self.d_final)

    def decrease_share(self, candidate: Candidate) -> Tensor:
        """Share of counted steps meeting `candidate`'s decrease condition, per episode."""
        ok = candidate.decreasing(self.state(), self.u, self.a_l)
        return self._masked_mean(ok.to(self.z.dtype))


def rollout(
    controller: Controller,
    x0: Tensor,
    lead: LeadProfile,
    cfg: Config,
    *,
    shield: bool | None = None,
) -> Trajectory:
    """Run the controller on the plant for every step of `lead`, batched over x0 [B, 3].

    Dtype and device follow x0. `shield` overrides `cfg.lyapunov.shield.enabled`. For a replayed
    lead, x0's lead speed v_r0 + v_e0 must equal the recording's first speed.
    """
    plant = Plant.from_config(cfg, shield=shield)
    a_l = lead.a_l.to(x0)
    valid = lead.valid.to(x0.device)
    replay = None if lead.v_l is None else lead.v_l.to(x0)
    if replay is not None and not torch.allclose(x0[:, 1] + x0[:, 2], replay[0]):
        raise ValueError("x0's lead speed v_r0 + v_e0 differs from the replayed v_l(0)")
    state = plant.initial(x0)
    memory = controller.initial_memory(x0)
    logs: list[StepLog] = []
    for k in range(lead.steps):
        u, memory = controller.step(plant.observe(state), memory)
        log, state = plant.step(
            state, u, a_l[k], None if replay is None else replay[k + 1], valid[k]
        )
        logs.append(log)
    stacked = {f.name: torch.stack([getattr(g, f.name) for g in logs]) for f in fields(StepLog)}
    steps = torch.arange(lead.steps, dtype=torch.float64, device=x0.device) * lead.dt
    return Trajectory(
        t=steps.to(x0.dtype)[:, None].expand(-1, x0.shape[0]),
        x_final=plant.observe(state),
        d_final=state.d,
        names=lead.names,
        **stacked,
    )


def evaluate(
    controllers: Mapping[str, Controller], x0: Tensor, lead: LeadProfile, cfg: Config
) -> list[dict[str, Any]]:
    """One row per controller: RMSE_z [m], mean |u| [m/s^2], min gap [m], return, the share of
    steps with the paper's decrease V_dot <= -c V and with the certified V_dot + c V <=
    sigma a_l^2, and collisions. Pooled over the batch's counted steps; return: episode mean."""
    paper_cfg = cfg.lyapunov.model_copy(update={"candidate": "paper"})
    paper = make_candidate(cfg.model_copy(update={"lyapunov": paper_cfg}))
    certified = CertifiedCandidate.from_config(cfg)
    rows = []
    for name, controller in controllers.items():
        with torch.no_grad():
            traj = rollout(controller, x0, lead, cfg)
        alive = traj.alive.to(x0.dtype)
        x = traj.state()

        def pooled(values: Tensor, alive: Tensor = alive) -> float:
            return float((values.to(alive.dtype) * alive).sum() / alive.sum())

        rows.append(
            {
                "controller": name,
                "rmse_z": pooled(traj.z**2) ** 0.5,
                "mean_abs_u": pooled(traj.u.abs()),
                "min_gap": float(traj.min_gap().min()),
                "return": float(traj.returns().mean()),
                "decrease_paper": pooled(paper.decreasing(x, traj.u, traj.a_l)),
                "decrease_certified": pooled(certified.decreasing(x, traj.u, traj.a_l)),
                "collisions": int(traj.collided[-1].sum()),
            }
        )
    return rows


_COLUMNS = (
    ("controller", "controller", "{}"),
    ("rmse_z", "RMSE_z [m]", "{:.4f}"),
    ("mean_abs_u", "mean abs(u) [m/s^2]", "{:.3f}"),
    ("min_gap", "min gap [m]", "{:.2f}"),
    ("return", "return", "{:.1f}"),
    ("decrease_paper", "decrease (paper V)", "{:.1%}"),
    ("decrease_certified", "decrease (certified V)", "{:.1%}"),
    ("collisions", "collisions", "{}"),
)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The rows of `evaluate` as a Markdown table."""
    head = "| " + " | ".join(title for _, title, _ in _COLUMNS) + " |"
    rule = "|" + "|".join("---" for _ in _COLUMNS) + "|"
    body = [
        "| " + " | ".join(fmt.format(row[key]) for key, _, fmt in _COLUMNS) + " |" for row in rows
    ]
    return "\n".join([head, rule, *body])
