"""The figures: the paper's Fig. 4 of one episode, and comparison bars over rows of results.

Both read trajectories and rows, never logs or trainers; matplotlib's `Figure` is used directly
(the Agg canvas, no pyplot state, no display).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from lqrl.envs import Trajectory
from lqrl.files import atomic_path
from lqrl.results.metrics import METRICS

__all__ = ["plot_comparison", "simulation_figure", "write_plots"]


def _episode(traj: Trajectory, episode: int) -> dict[str, np.ndarray]:
    """The counted steps of one episode as numpy arrays."""
    if not 0 <= episode < traj.batch:
        raise IndexError(f"episode {episode} out of range for a batch of {traj.batch}")
    keep = traj.alive[:, episode].cpu().numpy()
    names = ("t", "z", "v_r", "v_e", "u", "V_dot", "collided", "shield_active")
    return {name: getattr(traj, name)[:, episode].detach().cpu().numpy()[keep] for name in names}


def simulation_figure(traj: Trajectory, episode: int = 0) -> Figure:
    """Fig. 4 of one episode's counted steps: (a) z(t), (b) v_r(t) and v_e(t), (c) V_dot(t) with
    u(t) on a second axis.

    Steps where the shield acted are shaded in (c); a collision is marked on every panel.
    """
    ep = _episode(traj, episode)
    t = ep["t"]
    fig = Figure(figsize=(8.0, 8.0), layout="constrained")
    ax_z, ax_v, ax_l = fig.subplots(3, 1, sharex=True)
    ax_z.plot(t, ep["z"], color="tab:blue")
    ax_z.axhline(0.0, color="0.5", lw=0.8)
    ax_z.set_ylabel("spacing error z [m]")
    ax_z.set_title("(a) spacing error", loc="left")

    ax_v.plot(t, ep["v_r"], color="tab:orange", label="$v_r$ (relative)")
    ax_v.plot(t, ep["v_e"], color="tab:blue", label="$v_e$ (ego)")
    ax_v.set_ylabel("speed [m/s]")
    ax_v.legend(loc="best", fontsize="small")
    ax_v.set_title("(b) relative and ego speed", loc="left")

    ax_l.plot(t, ep["V_dot"], color="tab:purple", label=r"$\dot V$")
    ax_l.axhline(0.0, color="0.5", lw=0.8)
    ax_l.set_ylabel(r"$\dot V$ [units of V / s]")
    ax_l.set_xlabel("time t [s]")
    ax_u = ax_l.twinx()
    ax_u.step(t, ep["u"], where="post", color="tab:green", label="u")
    ax_u.set_ylabel("control u [m/s$^2$]")
    handles = ax_l.get_lines()[:1] + ax_u.get_lines()
    if ep["shield_active"].any():
        dt = traj.dt
        active = ep["shield_active"]
        span = ax_l.fill_between(
            t + dt,
            0,
            1,
            where=active,
            step="pre",
            color="tab:red",
            alpha=0.15,
            transform=ax_l.get_xaxis_transform(),
            label="shield active",
            lw=0,
        )
        handles.append(span)
    ax_l.legend(handles=handles, loc="best", fontsize="small")
    ax_l.set_title(r"(c) Lyapunov derivative and control", loc="left")
    if ep["collided"].any():
        # The flag is set on the step that ended in the collision: mark that step's end.
        hit = float(t[np.argmax(ep["collided"])]) + traj.dt
        for ax in (ax_z, ax_v, ax_l):
            ax.axvline(hit, color="tab:red", ls="--", lw=1.0)
        ax_z.annotate(
            "collision",
            (hit, 1.0),
            xycoords=("data", "axes fraction"),
            ha="right",
            va="top",
            color="tab:red",
        )
    for ax in (ax_z, ax_v, ax_l):
        ax.grid(True, alpha=0.3)
    return fig


def write_plots(traj: Trajectory, path: str | Path, episode: int = 0, dpi: int = 100) -> Path:
    """Fig. 4 of one episode as a PNG at `path`, written atomically; returns `path`."""
    path = Path(path)
    fig = simulation_figure(traj, episode)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def plot_comparison(
    rows: Iterable[Mapping[str, Any]],
    path: str | Path,
    keys: Sequence[str],
    dpi: int = 100,
    log_keys: Sequence[str] = ("rmse_z",),
) -> Path:
    """A horizontal bar chart per metric in `keys`, side by side: one bar per controller (top
    to bottom in row order, labelled once on the left), one colour per scenario; written
    atomically as a PNG at `path`. Panel titles are the metrics' table titles; `log_keys` get a
    log axis, since the zero controller's spacing error dwarfs everyone else's."""
    frame = pd.DataFrame([dict(row) for row in rows])
    controllers = list(dict.fromkeys(frame["controller"]))
    scenarios = list(dict.fromkeys(frame["scenario"])) if "scenario" in frame else [None]
    height = 1.2 + 0.22 * len(controllers) * max(1.0, len(scenarios) / 2)
    fig = Figure(figsize=(3.0 * len(keys) + 3.5, height), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(keys), sharey=True))
    width = 0.8 / len(scenarios)
    y = np.arange(len(controllers))
    for ax, key in zip(axes, keys, strict=True):
        for j, scenario in enumerate(scenarios):
            part = frame if scenario is None else frame[frame["scenario"] == scenario]
            values = part.set_index("controller").reindex(controllers).get(key)
            lengths = (
                np.full(len(controllers), np.nan) if values is None else values.to_numpy(float)
            )
            ax.barh(y + (j - (len(scenarios) - 1) / 2) * width, lengths, width, label=scenario)
        if key in log_keys:
            ax.set_xscale("log")
        ax.set_title(METRICS[key].title, fontsize="medium")
        ax.grid(True, axis="x", alpha=0.3)
    axes[0].set_yticks(y, controllers, fontsize="small")
    axes[0].invert_yaxis()
    if scenarios != [None]:
        axes[-1].legend(fontsize="small", title="scenario")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
