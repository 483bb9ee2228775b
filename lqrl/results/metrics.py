"""Every figure lqrl reports, computed in one place from a `Trajectory` (DESIGN: the trajectory
is the only source).

`METRICS` is the registry: one `Metric` per key with its table title, text label, unit, formats
and definition. A metric pools the batch: means are over all counted steps of all episodes
(`Trajectory.alive`), counts and extremes over all episodes; for one episode that is the
episode's own figure. Rollouts, `lqrl simulate`, `lqrl analyze` (a log read back into a
trajectory, `lqrl.sim.log`), `lqrl compare`, `lqrl controllers` and the training log all read
their numbers from here, so a figure means the same wherever it is printed.

Decrease shares need candidates (`lqrl.lyapunov.Judges`): the trajectory's own condition is judged
on its logged V and V_dot, the paper's and the certified candidate's on its states.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lqrl.envs import Controller, LeadProfile, Plant, Trajectory, rollout
from lqrl.errors import InputError
from lqrl.lyapunov import Candidate, Judges

__all__ = [
    "ANALYZE",
    "CONTROLLER_TABLE",
    "METRICS",
    "ROW_METRICS",
    "Metric",
    "check_candidate",
    "evaluate",
    "measure",
    "measure_rows",
]

Value = float | int | bool


@dataclass(frozen=True)
class Metric:
    """One reported figure: `key` in rows and JSON, `title` as a table column, `label` and
    `unit` in the two-column text view, `fmt` a table cell's format, `text` the text view's."""

    key: str
    title: str
    label: str
    unit: str
    fmt: str
    text: str
    compute: Callable[[Trajectory, Judges | None], Value]
    doc: str


def _pooled(traj: Trajectory, values: Tensor, mask: Tensor | None = None) -> float:
    """The mean of `values` [T, B] over the counted steps (or `mask`) of every episode."""
    weight = (traj.alive if mask is None else mask).to(torch.float64)
    return float((values.to(torch.float64) * weight).sum() / weight.sum().clamp(min=1))


def _judge(judges: Judges | None, kind: str) -> Candidate:
    if judges is None:
        raise ValueError(f"the decrease share of the {kind} candidate needs the candidates")
    return getattr(judges, kind)


def _last(traj: Trajectory, values: Tensor) -> Tensor:
    """Each episode's value at its last counted step [B] (counted steps are a prefix)."""
    last = (traj.alive.sum(0) - 1).clamp(min=0)
    return values.gather(0, last[None])[0]


def _jerk(traj: Trajectory) -> float:
    pairs = traj.alive[1:] & traj.alive[:-1]
    return _pooled(traj, ((traj.a_e[1:] - traj.a_e[:-1]) / traj.dt) ** 2, pairs) ** 0.5


def _jerk_max(traj: Trajectory) -> float:
    pairs = traj.alive[1:] & traj.alive[:-1]
    if not pairs.any():
        return 0.0
    return float((((traj.a_e[1:] - traj.a_e[:-1]) / traj.dt).abs() * pairs).max())


def _decel_max(traj: Trajectory) -> float:
    return float(torch.where(traj.alive, -traj.a_e, 0.0).clamp(min=0.0).max())


def _shield_peak_decel(traj: Trajectory) -> float:
    acted = traj.alive & traj.shield_active
    return float(torch.where(acted, -traj.a_e, 0.0).clamp(min=0.0).max()) if acted.any() else 0.0


def _shield_jerk(traj: Trajectory) -> float:
    acted = traj.alive & traj.shield_active
    pairs = traj.alive[1:] & traj.alive[:-1] & (acted[1:] | acted[:-1])
    if not pairs.any():
        return 0.0
    return float((((traj.a_e[1:] - traj.a_e[:-1]) / traj.dt).abs() * pairs).max())


def _own_decrease(traj: Trajectory, judges: Judges | None) -> float:
    ok = _judge(judges, "own").meets(traj.V, traj.V_dot, traj.a_l)
    return _pooled(traj, ok)


def _decrease(kind: str) -> Callable[[Trajectory, Judges | None], float]:
    def compute(traj: Trajectory, judges: Judges | None) -> float:
        # Along the acceleration the car achieved (the command on the ideal plant).
        ok = _judge(judges, kind).decreasing(traj.state(), traj.a_e, traj.a_l)
        return _pooled(traj, ok)

    return compute


_ALL: tuple[Metric, ...] = (
    Metric(
        "episodes", "episodes", "episodes", "", "{:.0f}", "{}",
        lambda traj, _: traj.batch,
        "the number of episodes",
    ),
    Metric(
        "rmse_z", "RMSE_z [m]", "RMSE_z", "m", "{:.4f}", "{:.4g}",
        lambda traj, _: _pooled(traj, traj.z**2) ** 0.5,
        "sqrt(mean z^2) over the counted steps (Table I)",
    ),
    Metric(
        "mean_abs_u", "mean abs(u) [m/s^2]", "mean |u|", "m/s^2", "{:.3f}", "{:.4g}",
        lambda traj, _: _pooled(traj, traj.u.abs()),
        "mean |u| over the counted steps (Table I)",
    ),
    Metric(
        "mean_V_dot", "mean V_dot", "mean V_dot", "", "{:.4g}", "{:.4g}",
        lambda traj, _: _pooled(traj, traj.V_dot),
        "mean V_dot of the plant's candidate over the counted steps (Table I)",
    ),
    Metric(
        "final_V", "final V", "final V", "", "{:.4g}", "{:.4g}",
        lambda traj, _: float(_last(traj, traj.V).to(torch.float64).mean()),
        "V at each episode's last counted step, averaged over episodes (Table I)",
    ),
    Metric(
        "duration", "duration [s]", "duration", "s", "{:.2f}", "{:.2f}",
        lambda traj, _: float(traj.alive.sum(0).to(torch.float64).mean()) * traj.dt,
        "counted steps x dt, averaged over episodes (Table I)",
    ),
    Metric(
        "max_abs_z", "max abs(z) [m]", "max |z|", "m", "{:.4g}", "{:.4g}",
        lambda traj, _: float(torch.where(traj.alive, traj.z.abs(), 0.0).max()),
        "the largest |z| over the counted steps",
    ),
    Metric(
        "min_gap", "min gap [m]", "min gap", "m", "{:.2f}", "{:.4g}",
        lambda traj, _: float(torch.minimum(traj.d.min(0).values, traj.d_final).min()),
        "the smallest gap d of any episode, the one after the last step included (<= 0: a "
        "collision)",
    ),
    Metric(
        "collided", "collided", "collided", "", "{}", "{}",
        lambda traj, _: bool(traj.collided[-1].any()),
        "whether any episode ended in a collision",
    ),
    Metric(
        "collisions", "collisions", "collisions", "", "{:.0f}", "{}",
        lambda traj, _: int(traj.collided[-1].sum()),
        "the number of episodes that ended in a collision",
    ),
    Metric(
        "return", "return", "return", "", "{:.1f}", "{:.6g}",
        lambda traj, _: float(traj.returns().to(torch.float64).mean()),
        "the sum of r_t over steps (eq. 9), averaged over episodes",
    ),
    Metric(
        "L_stab", "L_stab", "L_stab", "", "{:.4g}", "{:.4g}",
        lambda traj, _: float(traj.penalty.sum(0).to(torch.float64).mean()),
        "the sum of the penalty (eq. 8) over steps, averaged over episodes",
    ),
    Metric(
        "jerk_rms", "jerk RMS [m/s^3]", "jerk RMS", "m/s^3", "{:.3f}", "{:.4g}",
        lambda traj, _: _jerk(traj),
        "sqrt(mean ((a_k - a_{k-1}) / dt)^2) over consecutive counted steps, a the ego's "
        "achieved acceleration (the command u for the ideal actuator)",
    ),
    Metric(
        "jerk_max", "jerk max [m/s^3]", "jerk max", "m/s^3", "{:.1f}", "{:.4g}",
        lambda traj, _: _jerk_max(traj),
        "the largest |a_k - a_{k-1}| / dt of the achieved acceleration over counted steps",
    ),
    Metric(
        "decel_max", "peak decel [m/s^2]", "peak decel", "m/s^2", "{:.2f}", "{:.3g}",
        lambda traj, _: _decel_max(traj),
        "the hardest braking the ego achieved (0 if it never braked)",
    ),
    Metric(
        "shield_share", "shield acts", "shield acts", "", "{:.1%}", "{:.1%}",
        lambda traj, _: _pooled(traj, traj.shield_active),
        "the share of counted steps on which the shield changed the control",
    ),
    Metric(
        "emergency_share", "AEB", "emergency braking", "", "{:.1%}", "{:.1%}",
        lambda traj, _: _pooled(traj, traj.shield_emergency),
        "the share of counted steps on which the shield braked beyond u_min",
    ),
    Metric(
        "shield_peak_decel", "shield peak decel [m/s^2]", "shield peak decel", "m/s^2", "{:.2f}",
        "{:.3g}",
        lambda traj, _: _shield_peak_decel(traj),
        "the hardest braking achieved on a step where the shield acted (0 if it never did; "
        "the command itself for the ideal actuator)",
    ),
    Metric(
        "shield_jerk", "shield jerk max [m/s^3]", "shield jerk max", "m/s^3", "{:.1f}", "{:.4g}",
        lambda traj, _: _shield_jerk(traj),
        "the largest achieved |a_k - a_{k-1}| / dt across a step where the shield acted (0 if "
        "never; the command's for the ideal actuator)",
    ),
    Metric(
        "lyapunov_decrease_share", "V decrease share", "V decrease share", "", "{:.1%}",
        "{:.1%}",
        _own_decrease,
        "the share of counted steps meeting the plant's own decrease condition, judged on the "
        "logged V, V_dot and a_l: V_dot <= -c V (eq. 7) for the paper's V, V_dot + c V <= "
        "sigma a_l^2 for the certified one",
    ),
    Metric(
        "violation_share", "violation share", "violation share", "", "{:.1%}", "{:.1%}",
        lambda traj, judges: 1.0 - _own_decrease(traj, judges),
        "1 - lyapunov_decrease_share",
    ),
    Metric(
        "decrease_paper", "decrease (paper V)", "decrease (paper V)", "", "{:.1%}", "{:.1%}",
        _decrease("paper"),
        "the share of counted steps with the paper's V_dot <= -c V (eq. 7) at their states",
    ),
    Metric(
        "decrease_certified", "decrease (certified V)", "decrease (certified V)", "", "{:.1%}",
        "{:.1%}",
        _decrease("certified"),
        "the share of counted steps with the certified V_dot + c V <= sigma a_l^2",
    ),
)  # fmt: skip

METRICS: dict[str, Metric] = {metric.key: metric for metric in _ALL}
"""Every metric by key."""

ANALYZE = (
    "rmse_z",
    "mean_abs_u",
    "mean_V_dot",
    "final_V",
    "duration",
    "max_abs_z",
    "min_gap",
    "collided",
    "jerk_rms",
    "lyapunov_decrease_share",
)
"""What a log supports and `lqrl analyze` and `lqrl simulate` report: Table I's five, then the
safety and comfort figures (a log has no reward, so no return)."""

CONTROLLER_TABLE = (
    "rmse_z",
    "mean_abs_u",
    "min_gap",
    "return",
    "decrease_paper",
    "decrease_certified",
    "collisions",
)
"""The columns of `lqrl controllers` and of the table `lqrl train` prints, after the name."""


def measure(
    traj: Trajectory, keys: Iterable[str], judges: Judges | None = None
) -> dict[str, Value]:
    """The metrics `keys` of a trajectory (pooled over its episodes), by key."""
    with torch.no_grad():
        return {key: METRICS[key].compute(traj, judges) for key in keys}


def _pooled_rows(traj: Trajectory, values: Tensor, rows: int) -> Tensor:
    """`_pooled` of each of `rows` consecutive groups of episodes [rows]."""
    steps = traj.alive.shape[0]

    def grouped(x: Tensor) -> Tensor:
        # Each group's values contiguous, so that its sum does not depend on the others'.
        return x.to(torch.float64).reshape(steps, rows, -1).transpose(0, 1).reshape(rows, -1)

    weight = grouped(traj.alive)
    return (grouped(values) * weight).sum(1) / weight.sum(1).clamp(min=1)


def _per_row(values: Tensor, rows: int) -> Tensor:
    """The mean of per-episode `values` [B] over each of `rows` consecutive groups [rows]."""
    return values.to(torch.float64).reshape(rows, -1).mean(1)


ROW_METRICS: dict[str, Callable[[Trajectory, Judges | None, int], Tensor]] = {
    "return": lambda traj, _, rows: _per_row(traj.returns(), rows),
    "L_stab": lambda traj, _, rows: _per_row(traj.penalty.sum(0), rows),
    "rmse_z": lambda traj, _, rows: _pooled_rows(traj, traj.z**2, rows).sqrt(),
    "violation_share": lambda traj, judges, rows: (
        1.0 - _pooled_rows(traj, _judge(judges, "own").meets(traj.V, traj.V_dot, traj.a_l), rows)
    ),
}
"""The metrics of those keys (`METRICS`, the same definitions) of each of several groups of
episodes at once: (trajectory, judges, groups) -> [groups] (`measure_rows`)."""


def measure_rows(
    traj: Trajectory, keys: Iterable[str], judges: Judges | None, rows: int
) -> dict[str, Tensor]:
    """The metrics `keys` (of `ROW_METRICS`) of each of `rows` consecutive, equal groups of the
    trajectory's episodes (a population's members), by key: tensors [rows], float64."""
    with torch.no_grad():
        return {key: ROW_METRICS[key](traj, judges, rows) for key in keys}


def evaluate(
    controllers: Mapping[str, Controller],
    plant: Plant,
    x0: Tensor,
    lead: LeadProfile,
    judges: Judges,
    keys: Sequence[str] = CONTROLLER_TABLE,
) -> list[dict[str, Any]]:
    """One row per controller, {"controller": name, **metrics}, each rolled out on the same
    episodes (x0 [B, 3], `lead`) without autograd."""
    rows = []
    for name, controller in controllers.items():
        with torch.no_grad():
            traj = rollout(controller, plant, x0, lead)
        rows.append({"controller": name, **measure(traj, keys, judges)})
    return rows


def check_candidate(traj: Trajectory, candidate: Candidate, source: str = "log") -> None:
    """Refuse (`InputError`) a trajectory whose V is not `candidate`'s V(z, v_r, v_e): its
    decrease condition would then be judged against the wrong function."""
    expected = candidate.value(traj.state().to(torch.float64)).reshape(-1).numpy()
    logged = traj.V.to(torch.float64).reshape(-1).numpy()
    # Loose enough for a float32 rollout's V, tight enough to tell the two candidates apart.
    bad = np.flatnonzero(~np.isclose(logged, expected, rtol=1e-4, atol=1e-6))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"{source}: row {i + 1}: V = {logged[i]:.6g} is not the V of the config's "
            f"{type(candidate).__name__} ({expected[i]:.6g}); analyze with the config the log "
            "was simulated with (--config, e.g. the run's config.json)"
        )
