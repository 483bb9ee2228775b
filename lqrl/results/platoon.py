"""What `lqrl platoon` shows: the tables of a string's figures (`lqrl.traffic.metrics`) and of its
controllers' linear string stability (`lqrl.verify.string`), and the pictures the field reads.

- `plot_time_space`: every vehicle's position against time, coloured by its speed (the standard
  picture of a traffic wave: a wave that grows is a band of red widening down the string), one
  panel per string, a marker at each vehicle's start in its controller's colour;
- `plot_spacing`: the spacing error's deviation (RMS and largest) and the largest speed
  deviation by vehicle index, one line per string;
- `plot_gamma`: |Gamma(j omega)| of every controller beside the LQR's, and sup |Gamma| along the
  input delay (where each curve crosses 1 is where its string stops damping).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from lqrl.envs import ErrorDynamics
from lqrl.envs.vehicle import Actuator
from lqrl.files import atomic_path
from lqrl.traffic import PlatoonTrajectory
from lqrl.traffic.metrics import per_vehicle
from lqrl.verify.margins import LinearController
from lqrl.verify.string import gamma, peak

__all__ = [
    "LINEAR_COLUMNS",
    "SUMMARY_COLUMNS",
    "linear_table",
    "plot_gamma",
    "plot_spacing",
    "plot_time_space",
    "summary_table",
]

SUMMARY_COLUMNS = {
    "string": ("string", "{}"),
    "vehicles": ("vehicles", "{:d}"),
    "l2_z_max": ("largest L2 gain, spacing error", "{:.3f}"),
    "linf_z_max": ("largest Linf gain, spacing error", "{:.3f}"),
    "l2_v_max": ("largest L2 gain, speed", "{:.3f}"),
    "linf_v_max": ("largest Linf gain, speed", "{:.3f}"),
    "amplification": ("speed deviation, last / first follower", "{:.3f}"),
    "collisions": ("collisions", "{:d}"),
    "min_gap": ("min gap [m]", "{:.2f}"),
    "jerk_rms": ("jerk RMS [m/s^3]", "{:.3f}"),
    "jerk_max": ("jerk max [m/s^3]", "{:.2f}"),
    "shield_share": ("shield acts", "{:.1%}"),
    "emergency_share": ("AEB", "{:.1%}"),
}
"""The string table's columns: key -> (title, format)."""

LINEAR_COLUMNS = {
    "controller": ("controller", "{}"),
    "gamma_peak": ("sup abs(Gamma)", "{:.4f}"),
    "gamma_omega": ("at omega [rad/s]", "{:.3g}"),
    "string_stable": ("string-stable", "{}"),
    "string_delay_max": ("stable to delay [s]", "{:.3f}"),
    "string_lag_max": ("stable to lag [s]", "{:.3f}"),
}
"""The linear test's columns."""


def _cell(value: Any, fmt: str, beyond: str = "> 1") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float) and math.isinf(value):
        return beyond
    return fmt.format(value)


def _table(rows: Sequence[Mapping[str, Any]], columns: Mapping[str, tuple[str, str]]) -> str:
    head = "| " + " | ".join(title for title, _ in columns.values()) + " |"
    rule = "|" + "|".join("---" if fmt == "{}" else "---:" for _, fmt in columns.values()) + "|"
    body = [
        "| " + " | ".join(_cell(row.get(key), fmt) for key, (_, fmt) in columns.items()) + " |"
        for row in rows
    ]
    return "\n".join([head, rule, *body])


def summary_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The strings' figures as Markdown, one row per string (`SUMMARY_COLUMNS`)."""
    return _table(rows, SUMMARY_COLUMNS)


def linear_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The controllers' linear string stability as Markdown (`LINEAR_COLUMNS`; "unstable
    loop": the follower's loop itself is unstable; a delay or lag past the scan: "> 1")."""
    shown = []
    for row in rows:
        top = row.get("gamma_peak")
        text = "n/a" if top is None else "unstable loop" if math.isinf(top) else f"{top:.4f}"
        shown.append({**row, "gamma_peak": text})
    return _table(shown, {**LINEAR_COLUMNS, "gamma_peak": ("sup abs(Gamma)", "{}")})


def _palette(labels: Sequence[str]) -> dict[str, str]:
    colors = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
    return {label: colors[i % len(colors)] for i, label in enumerate(dict.fromkeys(labels))}


def plot_time_space(
    trajectories: Sequence[tuple[str, PlatoonTrajectory]], path: Path, every: int = 1
) -> None:
    """The time-space diagram of the first platoon of each (title, trajectory), one panel
    each, every vehicle's front position against time coloured by its speed (one scale for
    all panels), its controller marked at its start; `every` thins the time axis."""
    fig = Figure(figsize=(6.0 * len(trajectories), 5.0), layout="constrained")
    panels = np.atleast_1d(fig.subplots(1, len(trajectories), sharey=True, squeeze=False)[0])
    speeds = [t.select(torch.tensor([0])).speeds()[::every, :, 0].numpy() for _, t in trajectories]
    norm = Normalize(min(float(s.min()) for s in speeds), max(float(s.max()) for s in speeds))
    labels = [label for _, traj in trajectories for label in traj.labels]
    colors = _palette(labels)
    line = None
    for ax, (title, traj), speed in zip(panels, trajectories, speeds, strict=True):
        one = traj.select(torch.tensor([0]))
        x = one.positions()[::every, :, 0].numpy()
        t = np.arange(x.shape[0]) * one.dt * every
        segments, values = [], []
        for i in range(x.shape[1]):
            points = np.stack((t, x[:, i]), axis=-1)
            segments.append(np.stack((points[:-1], points[1:]), axis=1))
            values.append(0.5 * (speed[:-1, i] + speed[1:, i]))
        line = LineCollection(np.concatenate(segments), cmap="RdYlGn", norm=norm, lw=0.9)
        line.set_array(np.concatenate(values))
        ax.add_collection(line)
        ax.autoscale()
        ax.scatter([0.0], [x[0, 0]], color="tab:green", s=14, zorder=3, label="leader")
        for label, color in colors.items():
            rows = [i + 1 for i, own in enumerate(one.labels) if own == label]
            if rows:
                ax.scatter(
                    np.zeros(len(rows)), x[0, rows], color=color, s=10, zorder=3, label=label
                )
        ax.set_xlabel("time t [s]")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
    panels[0].set_ylabel("position [m]")
    assert line is not None
    fig.colorbar(line, ax=list(panels), label="speed [m/s]")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)


def plot_spacing(trajectories: Sequence[tuple[str, PlatoonTrajectory]], path: Path) -> None:
    """By vehicle index, one line per string (mean over its platoons): the RMS and the largest
    deviation of the spacing error [m] and the largest speed deviation [m/s] (the leader's
    at index 0)."""
    fig = Figure(figsize=(13.0, 3.6), layout="constrained")
    ax_rms, ax_max, ax_v = fig.subplots(1, 3)
    for title, traj in trajectories:
        per = per_vehicle(traj)
        index = np.arange(1, traj.followers + 1)
        ax_rms.plot(index, per["rms_e"].mean(1).numpy(), marker=".", label=title)
        ax_max.plot(index, per["max_e"].mean(1).numpy(), marker=".", label=title)
        lead = (traj.leader.v - traj.leader.v[:1]).abs().amax(0).mean().item()
        ax_v.plot(
            np.arange(traj.followers + 1),
            np.concatenate(([lead], per["max_dv"].mean(1).numpy())),
            marker=".",
            label=title,
        )
    for ax, name in (
        (ax_rms, "RMS spacing error deviation [m]"),
        (ax_max, "largest spacing error deviation [m]"),
        (ax_v, "largest speed deviation [m/s]"),
    ):
        ax.set_xlabel("vehicle index (1: behind the leader)")
        ax.set_ylabel(name)
        ax.set_yscale("log")
    ax_v.set_xlabel("vehicle index (0: the leader)")
    ax_rms.legend(fontsize=7)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)


def plot_gamma(
    loops: Sequence[tuple[str, LinearController]],
    dynamics: ErrorDynamics,
    dt: float,
    actuator: Actuator,
    path: Path,
    reference: str = "LQR",
) -> None:
    """|Gamma(exp(j omega dt))| over omega of each (label, linearised controller), the
    `reference` dashed, and sup |Gamma| along the input delay, on the plant of `actuator`."""
    fig = Figure(figsize=(12.0, 4.0), layout="constrained")
    ax_w, ax_d = fig.subplots(1, 2)
    omega = np.geomspace(1e-2, math.pi / dt, 400)
    delays = np.linspace(0.0, 0.5, 21)
    for label, loop in loops:
        style = "--" if label == reference else "-"
        if math.isfinite(peak(loop, dynamics, dt, actuator)[0]):
            ax_w.plot(omega, np.abs(gamma(loop, dynamics, dt, actuator, omega)), style, label=label)
        peaks = [peak(loop, dynamics, dt, replace(actuator, delay=float(d)))[0] for d in delays]
        ax_d.plot(delays, np.minimum(peaks, 2.0), style, label=label)
    ax_w.axhline(1.0, color="k", lw=0.8, ls=":")
    ax_w.set_xscale("log")
    ax_w.set_xlabel("omega [rad/s]")
    ax_w.set_ylabel("|Gamma(j omega)|")
    ax_w.set_title(
        f"speed transfer, one follower to the next (delay {actuator.delay:g} s, "
        f"lag {actuator.tau:g} s)",
        fontsize=9,
    )
    ax_w.legend(fontsize=7)
    ax_d.axhline(1.0, color="k", lw=0.8, ls=":")
    ax_d.axvline(actuator.delay, color="0.5", lw=0.8, ls=":", label="the plant's")
    ax_d.set_xlabel("input delay [s]")
    ax_d.set_ylabel("sup |Gamma| (2: unstable loop or beyond)")
    ax_d.set_ylim(0.9, 1.5)
    ax_d.set_title("string stability along the delay", fontsize=9)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
