"""What `lqrl margins` reports: each controller's stability margins (`lqrl.verify.margins`) as
a table beside the LQR's, the spectral radius along delay, lag and gain as a CSV and a plot, and
the simulated check of each margin on the nonlinear plant; and its string stability
(`lqrl.verify.string`): sup |Gamma|, the delay and lag at which it first exceeds 1, each checked
by a platoon rollout just inside and just past it (`string_checks`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure

from lqrl.envs import ErrorDynamics, LeadProfile, Plant
from lqrl.envs.vehicle import Actuator, EgoDraw
from lqrl.files import atomic_path
from lqrl.traffic import Group, Leader, Platoons, simulate
from lqrl.traffic.metrics import summary
from lqrl.verify.margins import Margins, linearise, loop_radius, margins, simulate_decay
from lqrl.verify.string import StringStability, peak, string_stability

__all__ = [
    "MarginRow",
    "margin_curves",
    "margin_rows",
    "margins_table",
    "plot_margins",
    "string_checks",
    "string_table",
]


@dataclass(frozen=True)
class MarginRow:
    """One controller's margins, the simulated decay ratios just inside and just past its
    delay and lag margins (None where there is none to check), and the largest |a_l| with a
    verified set (None: not computed)."""

    label: str
    margins: Margins
    checks: dict[str, float | None]
    a_l_max: float | None = None
    string: StringStability | None = None
    string_checks: dict[str, float | None] | None = None

    def as_dict(self) -> dict[str, Any]:
        string = {} if self.string is None else self.string.as_dict()
        return {
            "controller": self.label,
            **self.margins.as_dict(),
            **{f"sim_{k}": v for k, v in self.checks.items()},
            "a_l_max_verified": self.a_l_max,
            **string,
            **{f"sim_string_{k}": v for k, v in (self.string_checks or {}).items()},
        }


def margin_rows(
    contenders: Sequence[tuple[str, Any]], plant: Plant, v_e: float = 20.0
) -> list[MarginRow]:
    """The margins of each (label, controller) on `plant` (unshielded, its nominal actuator),
    each delay and lag margin checked by simulation at 0.9x and 1.1x (`simulate_decay`)."""
    rows = []
    for label, controller in contenders:
        found = margins(controller, plant.dynamics, plant.dt, plant.actuator, v_e)
        checks: dict[str, float | None] = {}
        varied: dict[str, Actuator] = {}
        for name, value in (("delay", found.delay), ("tau", found.lag)):
            for factor in (0.9, 1.1):
                key = f"{'lag' if name == 'tau' else name}_{factor:g}x"
                checks[key] = None
                if value is not None and value > 0:
                    varied[key] = replace(plant.actuator, **{name: factor * value})
        if varied:
            ratios = simulate_decay(
                controller, plant, v_e, found.z_eq, 120.0, actuators=list(varied.values())
            )
            assert isinstance(ratios, list)
            checks.update(zip(varied, ratios, strict=True))
        string = string_stability(controller, plant.dynamics, plant.dt, plant.actuator, v_e)
        own = string_checks(controller, plant, string, v_e)
        rows.append(MarginRow(label, found, checks, string=string, string_checks=own))
    return rows


STRING_FOLLOWERS = 8
"""The followers of `string_checks`' platoons."""

STRING_AMPLITUDE = 0.2
"""The leader's acceleration amplitude [m/s^2] of `string_checks`: small, so the loop stays in
its linear range."""


def string_checks(
    controller: Any, plant: Plant, found: StringStability, v_e: float = 20.0
) -> dict[str, float | None]:
    """The simulated check of the delay and lag at which `found` (of `controller` on `plant`)
    first loses string stability: platoons of `STRING_FOLLOWERS` followers of `controller` on
    the plant with 0.9x and 1.1x that delay (lag), exact sensors, behind a leader at v_e [m/s]
    accelerating by `STRING_AMPLITUDE` sin(omega t) at the omega where sup |Gamma| peaks at
    1.1x, for 60 s, one batched rollout; each is the largest L2 gain of the spacing error over
    the string's pairs (`lqrl.traffic.metrics`): below 1 inside, above it past. None where
    there is nothing to check (no such delay or lag in the scan, or already at the plant's)."""
    loop = linearise(controller, v_e)
    settings: dict[str, tuple[Actuator, float]] = {}
    for axis, name, value in (("delay", "delay", found.delay), ("lag", "tau", found.lag)):
        nominal = getattr(plant.actuator, name)
        if value is None or value <= nominal:
            continue
        past = replace(plant.actuator, **{name: 1.1 * value})
        _, omega = peak(loop, plant.dynamics, plant.dt, past)
        if not math.isfinite(omega):
            continue
        for factor in (0.9, 1.1):
            settings[f"{axis}_{factor:g}x"] = (
                replace(plant.actuator, **{name: factor * value}),
                omega,
            )
    out: dict[str, float | None] = {
        f"{axis}_{factor:g}x": None for axis in ("delay", "lag") for factor in (0.9, 1.1)
    }
    if not settings:
        return out
    n, q = STRING_FOLLOWERS, len(settings)
    steps = round(60.0 / plant.dt)
    t = torch.arange(steps, dtype=torch.float64) * plant.dt
    omegas = torch.tensor([omega for _, omega in settings.values()], dtype=torch.float64)
    lead = LeadProfile(
        dt=plant.dt,
        a_l=STRING_AMPLITUDE * torch.sin(t[:, None] * omegas[None]),
        v_l=None,
        valid=torch.ones(steps, q, dtype=torch.bool),
        names=tuple(settings),
    )
    actuators = [act for act, _ in settings.values()] * n
    vehicles = EgoDraw(
        *(
            torch.tensor([getattr(a, name) for a in actuators], dtype=torch.float64)
            for name in ("tau", "delay", "drive_gain", "brake_gain")
        )
    )
    leader = Leader.of(plant, torch.full((q,), v_e, dtype=torch.float64), lead)
    group = Group("checked", controller, torch.arange(n * q))
    traj = simulate(Platoons(plant, (group,), n, q, vehicles), leader)
    for i, key in enumerate(settings):
        out[key] = summary(traj.select(torch.tensor([i])))["l2_z_max"]
    return out


def margin_curves(
    contenders: Sequence[tuple[str, Any]],
    dynamics: ErrorDynamics,
    dt: float,
    actuator: Actuator,
    v_e: float = 20.0,
) -> pd.DataFrame:
    """The closed loop's spectral radius along the delay, the lag [s] and the loop gain, the
    others nominal: columns controller, axis, value, radius."""
    grids = {
        "delay": np.linspace(0.0, 1.0, 81),
        "tau": np.linspace(0.0, 1.0, 81),
        "gain": np.geomspace(0.1, 10.0, 81),
    }
    frames = []
    for label, controller in contenders:
        loop = linearise(controller, v_e)
        for axis, values in grids.items():
            radii = [
                loop_radius(loop, dynamics, dt, actuator, float(v))
                if axis == "gain"
                else loop_radius(loop, dynamics, dt, replace(actuator, **{axis: float(v)}))
                for v in values
            ]
            frames.append(
                pd.DataFrame({"controller": label, "axis": axis, "value": values, "radius": radii})
            )
    return pd.concat(frames, ignore_index=True)


def _seconds(value: float | None, scanned: str = "> 1 s") -> str:
    return scanned if value is None else f"{value:.3f}"


def margins_table(rows: Sequence[MarginRow]) -> str:
    """A Markdown table, one row per controller: the nominal spectral radius, the largest
    stable delay and lag [s] with the margins beyond the plant's own, the stable gain range,
    the simulated decay ratios (< 1: decays) just inside and past the delay margin, and the
    largest |a_l| with a verified set."""
    head = (
        "| controller | radius | delay max [s] | delay margin [s] | lag max [s] | "
        "lag margin [s] | gain range | sim 0.9x / 1.1x delay | a_l max verified [m/s^2] |"
    )
    lines = [head, "|---|---:|---:|---:|---:|---:|---|---|---:|"]
    for row in rows:
        m = row.margins

        def ratio(key: str, checks: dict[str, float | None] = row.checks) -> str:
            value = checks.get(key)
            return "n/a" if value is None else f"{value:.2g}"

        low = "0" if m.gain_low is None else f"{m.gain_low:.2f}"
        high = "> 10" if m.gain_high is None else f"{m.gain_high:.2f}"
        verified = "n/a" if row.a_l_max is None else f"{row.a_l_max:.2f}"
        lines.append(
            f"| {row.label} | {m.radius:.4f} | {_seconds(m.delay)} | "
            f"{_seconds(m.delay_margin)} | {_seconds(m.lag)} | {_seconds(m.lag_margin)} | "
            f"[{low}, {high}] | {ratio('delay_0.9x')} / {ratio('delay_1.1x')} | {verified} |"
        )
    return "\n".join(lines) + "\n"


def plot_margins(curves: pd.DataFrame, path: Path, nominal: Actuator) -> None:
    """The spectral radius along delay, lag and gain, one panel each, every controller, the
    stability limit 1 and the plant's own value marked."""
    fig = Figure(figsize=(12, 3.4), layout="constrained")
    panels = fig.subplots(1, 3)
    marks = {"delay": nominal.delay, "tau": nominal.tau, "gain": 1.0}
    titles = {"delay": "input delay [s]", "tau": "actuator lag tau [s]", "gain": "loop gain"}
    for ax, axis in zip(panels, ("delay", "tau", "gain"), strict=True):
        part = curves[curves.axis == axis]
        for label, rows in part.groupby("controller", sort=False):
            ax.plot(rows.value, rows.radius, label=str(label))
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.axvline(marks[axis], color="0.5", lw=0.8, ls=":", label="the plant's")
        ax.set_xlabel(titles[axis])
        ax.set_ylabel("spectral radius")
        if axis == "gain":
            ax.set_xscale("log")
        ax.set_ylim(0.9, 1.1)
        ax.set_title(f"closed loop along the {titles[axis].split(' [')[0]}", fontsize=9)
    panels[0].legend(fontsize=7)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)


def string_table(rows: Sequence[MarginRow]) -> str:
    """A Markdown table of each controller's string stability: sup |Gamma| on the plant
    ("unstable loop" where the loop itself is), whether it is at most 1, the delay and lag
    [s] up to which it stays so, and the simulated largest L2 gain of the spacing error at
    0.9x / 1.1x of each (`string_checks`; < 1: the string damps)."""
    head = (
        "| controller | sup abs(Gamma) | string-stable | string delay max [s] | "
        "sim 0.9x / 1.1x delay | string lag max [s] | sim 0.9x / 1.1x lag |"
    )
    lines = [head, "|---|---:|---|---:|---|---:|---|"]
    for row in rows:
        if row.string is None:
            lines.append(f"| {row.label} | n/a | n/a | n/a | n/a | n/a | n/a |")
            continue
        s, checks = row.string, row.string_checks or {}

        def sim(axis: str, checks: dict[str, float | None] = checks) -> str:
            values = [checks.get(f"{axis}_{f}x") for f in ("0.9", "1.1")]
            return " / ".join("n/a" if v is None else f"{v:.3f}" for v in values)

        top = "unstable loop" if math.isinf(s.peak) else f"{s.peak:.4f}"
        lines.append(
            f"| {row.label} | {top} | {'yes' if s.stable else 'no'} | {_seconds(s.delay)} | "
            f"{sim('delay')} | {_seconds(s.lag)} | {sim('lag')} |"
        )
    return "\n".join(lines) + "\n"
