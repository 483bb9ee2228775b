"""What `lqrl margins` reports: each controller's stability margins (`lqrl.verify.margins`) as
a table beside the LQR's, the spectral radius along delay, lag and gain as a CSV and a plot, and
the simulated check of each margin on the nonlinear plant."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from lqrl.envs import ErrorDynamics, Plant
from lqrl.envs.vehicle import Actuator
from lqrl.files import atomic_path
from lqrl.verify.margins import Margins, linearise, loop_radius, margins, simulate_decay

__all__ = ["MarginRow", "margin_curves", "margin_rows", "margins_table", "plot_margins"]


@dataclass(frozen=True)
class MarginRow:
    """One controller's margins, the simulated decay ratios just inside and just past its
    delay and lag margins (None where there is none to check), and the largest |a_l| with a
    verified set (None: not computed)."""

    label: str
    margins: Margins
    checks: dict[str, float | None]
    a_l_max: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "controller": self.label,
            **self.margins.as_dict(),
            **{f"sim_{k}": v for k, v in self.checks.items()},
            "a_l_max_verified": self.a_l_max,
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
        rows.append(MarginRow(label, found, checks))
    return rows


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
