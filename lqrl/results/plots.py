"""The figures: one episode as a controls paper draws it (the paper's Fig. 4 extended), and the
comparison over rows of results.

Both read trajectories and rows, never logs or trainers; matplotlib's `Figure` is used directly
(the Agg canvas, no pyplot state, no display).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from lqrl.envs import Trajectory
from lqrl.files import atomic_path
from lqrl.lyapunov import Candidate
from lqrl.results.metrics import METRICS
from lqrl.results.statistics import iqm_interval

__all__ = [
    "SIMULATION_PANELS",
    "comparison_figure",
    "plot_comparison",
    "simulation_figure",
    "write_plots",
]

SIMULATION_PANELS = (
    "(a) spacing error",
    "(b) speeds",
    "(c) relative speed",
    "(d) Lyapunov function",
    "(e) decrease condition",
    "(f) control",
)
"""The titles of `simulation_figure`'s panels: (a)-(c) down the left column, (d)-(f) the right."""

OVERLAY_STYLE = {"color": "0.45", "ls": "--", "lw": 0.8, "alpha": 0.7}
"""How a reference run (the LQR on the same episode) is drawn behind the run."""


def _episode(traj: Trajectory, episode: int) -> dict[str, np.ndarray]:
    """The counted steps of one episode as numpy arrays."""
    if not 0 <= episode < traj.batch:
        raise IndexError(f"episode {episode} out of range for a batch of {traj.batch}")
    keep = traj.alive[:, episode].cpu().numpy()
    names = ("t", "z", "v_r", "v_e", "v_l", "u", "a_l", "V", "V_dot", "collided")
    names += ("shield_active", "shield_emergency")
    return {name: getattr(traj, name)[:, episode].detach().cpu().numpy()[keep] for name in names}


def _shade(ax: Axes, t: np.ndarray, where: np.ndarray, dt: float, color: str, label: str) -> Any:
    """Shade the steps [t_k, t_k + dt) where `where` holds, across the axis' height."""
    return ax.fill_between(
        t + dt,
        0,
        1,
        where=where,
        step="pre",
        color=color,
        alpha=0.15,
        transform=ax.get_xaxis_transform(),
        label=label,
        lw=0,
    )


def simulation_figure(
    traj: Trajectory,
    episode: int = 0,
    *,
    title: str | None = None,
    candidate: Candidate | None = None,
    u_limits: tuple[float, float] | None = None,
    overlay: Trajectory | None = None,
    overlay_label: str = "LQR",
) -> Figure:
    """One episode's counted steps in six panels (`SIMULATION_PANELS`), time t [s] across:

    (a) the spacing error z [m]; (b) the ego's and the lead's speeds v_e, v_l [m/s]; (c) the
    relative speed v_r = v_l - v_e [m/s]; (d) V on a log axis; (e) V_dot against the bound the
    candidate's decrease condition allows, V_dot <= -c V + budget(a_l) (eq. 7 with budget 0 for
    the paper's V, the ISS form sigma a_l^2 for the certified one), the steps that break it
    marked; (f) the applied u [m/s^2] with the comfort limits `u_limits` = (u_min, u_max) dashed,
    the steps where the shield changed u shaded and its emergency braking marked.

    `candidate` is the one whose V and V_dot the trajectory holds (without it, (e) shows V_dot
    against 0); `overlay` is a reference run on the same episode (the LQR), drawn dashed grey
    in (a)-(d) and (f) under `overlay_label`. `title` heads the figure (controller, scenario,
    seed). A collision is marked on every panel at the end of its step.
    """
    ep = _episode(traj, episode)
    t, dt = ep["t"], traj.dt
    ref = None if overlay is None else _episode(overlay, min(episode, overlay.batch - 1))
    fig = Figure(figsize=(11.0, 7.5), layout="constrained")
    grid = fig.subplots(3, 2, sharex=True)
    ax_z, ax_s, ax_r = grid[:, 0]
    ax_V, ax_d, ax_u = grid[:, 1]
    if title:
        fig.suptitle(title)

    ax_z.plot(t, ep["z"], color="tab:blue", label="z")
    ax_z.axhline(0.0, color="0.5", lw=0.8)
    ax_z.set_ylabel("z [m]")
    ax_s.plot(t, ep["v_e"], color="tab:blue", label="$v_e$ (ego)")
    ax_s.plot(t, ep["v_l"], color="tab:green", label="$v_l$ (lead)")
    ax_s.set_ylabel("speed [m/s]")
    ax_r.plot(t, ep["v_r"], color="tab:orange", label="$v_r$")
    ax_r.axhline(0.0, color="0.5", lw=0.8)
    ax_r.set_ylabel("$v_r = v_l - v_e$ [m/s]")
    ax_r.set_xlabel("time t [s]")

    positive = np.where(ep["V"] > 0, ep["V"], np.nan)
    ax_V.plot(t, positive, color="tab:purple", label="V")
    ax_V.set_yscale("log")
    ax_V.set_ylabel("V [units of V]")

    ax_d.plot(t, ep["V_dot"], color="tab:purple", label=r"$\dot V$")
    if candidate is None:
        ax_d.axhline(0.0, color="k", ls=":", lw=1.0, label="0")
        broken = ep["V_dot"] > 0
    else:
        value, rate, a_l = (torch.from_numpy(ep[k]) for k in ("V", "V_dot", "a_l"))
        bound = -candidate.c * value + candidate.budget(a_l)
        ax_d.plot(t, bound.numpy(), color="k", ls=":", lw=1.0, label=_bound_label(candidate))
        broken = ~candidate.meets(value, rate, a_l).numpy()
    if broken.any():
        ax_d.plot(
            t[broken],
            ep["V_dot"][broken],
            "x",
            color="tab:red",
            ms=3,
            label=f"condition broken ({broken.mean():.0%} of steps)",
        )
    ax_d.set_ylabel(r"$\dot V$ [units of V / s]")

    ax_u.step(t, ep["u"], where="post", color="tab:green", label="u")
    if u_limits is not None:
        for limit, name in zip(u_limits, ("$u_{min}$", "$u_{max}$"), strict=True):
            ax_u.axhline(limit, color="k", ls="--", lw=0.9, label=f"{name} = {limit:g}")
    if ep["shield_active"].any():
        _shade(ax_u, t, ep["shield_active"], dt, "tab:red", "shield active")
    if ep["shield_emergency"].any():
        hit = ep["shield_emergency"]
        ax_u.plot(t[hit], ep["u"][hit], "v", color="tab:red", ms=4, label="emergency braking")
    ax_u.set_ylabel("u [m/s$^2$]")
    ax_u.set_xlabel("time t [s]")

    if ref is not None:
        rt = ref["t"]
        ax_z.plot(rt, ref["z"], **OVERLAY_STYLE, label=overlay_label)
        ax_s.plot(rt, ref["v_e"], **OVERLAY_STYLE, label=f"$v_e$ ({overlay_label})")
        ax_r.plot(rt, ref["v_r"], **OVERLAY_STYLE, label=overlay_label)
        reference_V = np.where(ref["V"] > 0, ref["V"], np.nan)
        ax_V.plot(rt, reference_V, **OVERLAY_STYLE, label=overlay_label)
        ax_u.step(rt, ref["u"], where="post", **OVERLAY_STYLE, label=overlay_label)

    panels = (ax_z, ax_s, ax_r, ax_V, ax_d, ax_u)
    if ep["collided"].any():
        # The flag is set on the step that ended in the collision: mark that step's end.
        hit = float(t[np.argmax(ep["collided"])]) + dt
        for ax in panels:
            ax.axvline(hit, color="tab:red", ls="--", lw=1.0, label="_collision")
        ax_z.annotate(
            "collision",
            (hit, 1.0),
            xycoords=("data", "axes fraction"),
            ha="right",
            va="top",
            color="tab:red",
        )
    for ax, name in zip(panels, SIMULATION_PANELS, strict=True):
        ax.set_title(name, loc="left", fontsize="medium")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="x-small", ncols=2 if ax is ax_u else 1)
    return fig


def _bound_label(candidate: Candidate) -> str:
    """The legend of (e)'s bound: the candidate's condition with its constants."""
    zero = float(candidate.budget(torch.ones(1, dtype=torch.float64))[0]) == 0.0
    budget = "" if zero else r" + $\sigma a_l^2$"
    return rf"bound $-cV${budget}, c = {candidate.c:g} 1/s"


def write_plots(
    traj: Trajectory, path: str | Path, episode: int = 0, dpi: int = 100, **figure: Any
) -> Path:
    """`simulation_figure(traj, episode, **figure)` as a PNG at `path`, written atomically;
    returns `path`."""
    path = Path(path)
    fig = simulation_figure(traj, episode, **figure)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def _lines(frame: pd.DataFrame, groups: Mapping[str, Sequence[str]]) -> pd.Series:
    """Each row's line in the chart: its contender (the controller without the shield), or
    for a seed group's member the group's label with the member's variant (execution) kept."""
    base = frame["contender"] if "contender" in frame else frame["controller"]
    lines = base.fillna(frame["controller"]).astype(str)
    for label, members in groups.items():
        for member in members:
            hit = lines.str.startswith(member)
            lines[hit] = label + lines[hit].str.slice(len(member))
    return lines


def comparison_figure(
    rows: Iterable[Mapping[str, Any]],
    keys: Sequence[str],
    log_keys: Sequence[str] = ("rmse_z",),
    cost_keys: Sequence[str] = ("return",),
    groups: Mapping[str, Sequence[str]] | None = None,
) -> Figure:
    """A dot chart per metric in `keys`, side by side.

    One line per controller (top to bottom in row order, labelled once on the left), one
    colour per scenario; on each line a filled circle without the shield and an open diamond
    with it (a row's `shielded`, under its `contender` label). The members of a seed group
    (`groups`: label -> member labels, `lqrl.compare.seed_groups`) are one line: the IQM over
    the members and its 95% bootstrap interval as a bar (`lqrl.results.statistics`). Panel
    titles are the metrics' table titles; `log_keys` get a log axis, since the zero
    controller's spacing error dwarfs everyone else's, and `cost_keys` are drawn as the cost
    -value on one (a return is negative)."""
    frame = pd.DataFrame([dict(row) for row in rows])
    frame["line"] = _lines(frame, groups or {})
    shielded = frame["shielded"] if "shielded" in frame else pd.Series(False, index=frame.index)
    frame["shielded"] = shielded.fillna(False).astype(bool)
    lines = list(dict.fromkeys(frame["line"]))
    scenarios = list(dict.fromkeys(frame["scenario"])) if "scenario" in frame else [None]
    settings = [False, True] if frame["shielded"].any() else [False]
    height = 1.6 + 0.3 * len(lines) * max(1.0, len(scenarios) / 2)
    fig = Figure(figsize=(2.6 * len(keys) + 3.5, height), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(keys), sharey=True))
    slot = 0.7 / (len(scenarios) * len(settings))
    y = np.arange(len(lines))
    grouped = False
    for ax, key in zip(axes, keys, strict=True):
        sign = -1.0 if key in cost_keys else 1.0
        for j, scenario in enumerate(scenarios):
            part = frame if scenario is None else frame[frame["scenario"] == scenario]
            for k, on in enumerate(settings):
                offset = (j * len(settings) + k + 0.5) * slot - 0.35
                for i, line in enumerate(lines):
                    cell = part[(part["line"] == line) & (part["shielded"] == on)]
                    if key not in cell:
                        continue
                    values = sign * cell[key].to_numpy(float)
                    values = values[np.isfinite(values)]
                    if not values.size:
                        continue
                    centre, low, high = iqm_interval(values)
                    error = None
                    if values.size > 1:
                        error = [[centre - low], [high - centre]]
                        grouped = True
                    ax.errorbar(
                        [centre],
                        [y[i] + offset],
                        xerr=error,
                        fmt="D" if on else "o",
                        color=f"C{j}",
                        mfc="none" if on else f"C{j}",
                        ms=5,
                        capsize=2,
                        lw=1.0,
                    )
        if key in log_keys or key in cost_keys:
            ax.set_xscale("log")
        title = METRICS[key].title
        ax.set_title(f"cost: -{title}" if key in cost_keys else title, fontsize="medium")
        ax.grid(True, axis="x", alpha=0.3)
    axes[0].set_yticks(y, lines, fontsize="small")
    axes[0].set_ylim(len(lines) - 0.5, -0.5)
    handles = [
        Line2D([], [], ls="", marker="o", color=f"C{j}", label=str(s))
        for j, s in enumerate(scenarios)
        if s is not None
    ]
    handles.append(Line2D([], [], ls="", marker="o", color="0.3", label="unshielded"))
    if len(settings) > 1:
        handles.append(Line2D([], [], ls="", marker="D", mfc="none", color="0.3", label="shielded"))
    if grouped:
        handles.append(Line2D([], [], marker="o", color="0.3", label="seeds: IQM, 95% interval"))
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize="small")
    return fig


def plot_comparison(
    rows: Iterable[Mapping[str, Any]],
    path: str | Path,
    keys: Sequence[str],
    dpi: int = 100,
    log_keys: Sequence[str] = ("rmse_z",),
    cost_keys: Sequence[str] = ("return",),
    groups: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """`comparison_figure` of the rows, written atomically as a PNG at `path`; returns it."""
    fig = comparison_figure(rows, keys, log_keys, cost_keys, groups)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
