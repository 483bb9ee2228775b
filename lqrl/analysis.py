"""Metrics (Table I), plots (Fig. 4) and the comparison table (Table II), all from logs or rows.

`metrics(log)` computes the paper's Table I from a rollout log (`lqrl.sim.log`) with pandas,
plus the extra safety and comfort figures; `write_plots` draws Fig. 4; `comparison_markdown`,
`write_comparison` and `plot_comparison` format rows of per-controller results (one dict per
row, as `lqrl compare` builds them). Figures use matplotlib's `Figure` directly (the Agg canvas,
no pyplot state, no display).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure

from lqrl.config import Config
from lqrl.errors import InputError
from lqrl.files import atomic_path
from lqrl.lyapunov import Candidate, make_candidate
from lqrl.sim.log import check_log, time_step

__all__ = [
    "COMPARISON_COLUMNS",
    "METRICS",
    "check_candidate",
    "comparison_frame",
    "comparison_markdown",
    "format_metrics",
    "metrics",
    "plot_comparison",
    "simulation_figure",
    "write_comparison",
    "write_json",
    "write_plots",
]

METRICS = (
    ("rmse_z", "RMSE_z", "m", "{:.4g}"),
    ("mean_abs_u", "mean |u|", "m/s^2", "{:.4g}"),
    ("mean_V_dot", "mean V_dot", "", "{:.4g}"),
    ("final_V", "final V", "", "{:.4g}"),
    ("duration", "duration", "s", "{:.2f}"),
    ("max_abs_z", "max |z|", "m", "{:.4g}"),
    ("min_gap", "min gap", "m", "{:.4g}"),
    ("collided", "collided", "", "{}"),
    ("jerk_rms", "jerk RMS", "m/s^3", "{:.4g}"),
    ("lyapunov_decrease_share", "V decrease share", "", "{:.1%}"),
)
"""(key, label, unit, format) of each metric, in the order `metrics` returns them."""


def check_candidate(log: pd.DataFrame, candidate: Candidate, source: str = "log") -> None:
    """Refuse (`InputError`) a log whose V is not `candidate`'s V(z, v_r, v_e): its decrease
    condition would then be judged against the wrong function."""
    x = torch.tensor(log[["z", "v_r", "v_e"]].to_numpy(np.float64))
    expected = candidate.value(x).numpy()
    logged = log["V"].to_numpy(np.float64)
    # Loose enough for a float32 rollout's V, tight enough to tell the two candidates apart.
    bad = np.flatnonzero(~np.isclose(logged, expected, rtol=1e-4, atol=1e-6))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"{source}: row {i + 1}: V = {logged[i]:.6g} is not the V of the config's "
            f"{type(candidate).__name__} ({expected[i]:.6g}); analyze with the config the log "
            "was simulated with (--config, e.g. the run's config.json)"
        )


def metrics(
    log: pd.DataFrame, candidate: Candidate | None = None, source: str = "log"
) -> dict[str, float | bool]:
    """Table I of a log, plus safety and comfort figures, over its N steps of dt:

    - rmse_z = sqrt(mean z^2) [m]; mean_abs_u = mean |u| [m/s^2]; mean_V_dot = mean V_dot;
      final_V = V at the last step; duration = N dt [s] (the paper's five);
    - max_abs_z = max |z| [m]; min_gap [m]: the smallest gap, the one after the last step
      (d + dt (v_l - v_e), the plant's Euler step) included, so a collision shows as <= 0;
    - collided: whether any step ended in a collision;
    - jerk_rms = sqrt(mean ((u_k - u_{k-1}) / dt)^2) over the N - 1 changes [m/s^3];
    - lyapunov_decrease_share: share of steps meeting the candidate's decrease condition
      V_dot + c V <= budget(a_l) on the logged V, V_dot and a_l: V_dot <= -c V (eq. 7) for the
      paper's V, V_dot + c V <= sigma a_l^2 for the certified one (`lqrl.lyapunov`).

    `candidate` is the one the log was simulated with (`make_candidate(cfg)`), by default the
    embedded config's (the certified V, c = 0.05 1/s); a log whose V is not its V is refused
    (`check_candidate`, naming `source`).
    """
    log = check_log(log, source)
    candidate = make_candidate(Config()) if candidate is None else candidate
    check_candidate(log, candidate, source)
    t, z, u = (log[name].to_numpy(np.float64) for name in ("t", "z", "u"))
    d, v_l, v_e = (log[name].to_numpy(np.float64) for name in ("d", "v_l", "v_e"))
    value, derivative = log["V"].to_numpy(np.float64), log["V_dot"].to_numpy(np.float64)
    budget = candidate.budget(torch.tensor(log["a_l"].to_numpy(np.float64))).numpy()
    dt = time_step(log)
    gap_after = d[-1] + dt * (v_l[-1] - v_e[-1])
    return {
        "rmse_z": float(np.sqrt(np.mean(z**2))),
        "mean_abs_u": float(np.mean(np.abs(u))),
        "mean_V_dot": float(np.mean(derivative)),
        "final_V": float(value[-1]),
        "duration": len(t) * dt,
        "max_abs_z": float(np.max(np.abs(z))),
        "min_gap": float(min(d.min(), gap_after)),
        "collided": bool(log["collided"].any()),
        "jerk_rms": float(np.sqrt(np.mean((np.diff(u) / dt) ** 2))),
        "lyapunov_decrease_share": float(np.mean(derivative + candidate.c * value <= budget)),
    }


def format_metrics(values: Mapping[str, Any]) -> str:
    """The metrics as an aligned two-column table (label, value and unit)."""
    width = max(len(label) for _, label, _, _ in METRICS)
    lines = []
    for key, label, unit, fmt in METRICS:
        shown = ("yes" if values[key] else "no") if key == "collided" else fmt.format(values[key])
        lines.append(f"{label:<{width}}  {shown} {unit}".rstrip())
    return "\n".join(lines)


def write_json(values: Mapping[str, Any], path: str | Path) -> Path:
    """Write `values` as an indented JSON object to `path` atomically; returns `path`."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(dict(values), indent=2) + "\n", encoding="utf-8")
    return path


def simulation_figure(log: pd.DataFrame) -> Figure:
    """Fig. 4: (a) z(t), (b) v_r(t) and v_e(t), (c) V_dot(t) with u(t) on a second axis.

    Steps where the shield acted (when the log has `shield_active`) are shaded in (c); a
    collision is marked on every panel.
    """
    log = check_log(log)
    t = log["t"].to_numpy()
    fig = Figure(figsize=(8.0, 8.0), layout="constrained")
    ax_z, ax_v, ax_l = fig.subplots(3, 1, sharex=True)
    ax_z.plot(t, log["z"], color="tab:blue")
    ax_z.axhline(0.0, color="0.5", lw=0.8)
    ax_z.set_ylabel("spacing error z [m]")
    ax_z.set_title("(a) spacing error", loc="left")

    ax_v.plot(t, log["v_r"], color="tab:orange", label="$v_r$ (relative)")
    ax_v.plot(t, log["v_e"], color="tab:blue", label="$v_e$ (ego)")
    ax_v.set_ylabel("speed [m/s]")
    ax_v.legend(loc="best", fontsize="small")
    ax_v.set_title("(b) relative and ego speed", loc="left")

    ax_l.plot(t, log["V_dot"], color="tab:purple", label=r"$\dot V$")
    ax_l.axhline(0.0, color="0.5", lw=0.8)
    ax_l.set_ylabel(r"$\dot V$ [units of V / s]")
    ax_l.set_xlabel("time t [s]")
    ax_u = ax_l.twinx()
    ax_u.step(t, log["u"], where="post", color="tab:green", label="u")
    ax_u.set_ylabel("control u [m/s$^2$]")
    handles = ax_l.get_lines()[:1] + ax_u.get_lines()
    if "shield_active" in log.columns and log["shield_active"].any():
        dt = time_step(log)
        active = log["shield_active"].to_numpy(bool)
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
    if log["collided"].any():
        # The flag is set on the step that ended in the collision: mark that step's end.
        hit = float(t[np.argmax(log["collided"].to_numpy(bool))]) + time_step(log)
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


def write_plots(log: pd.DataFrame, path: str | Path, dpi: int = 100) -> Path:
    """Fig. 4 of `log` as a PNG at `path`, written atomically; returns `path`."""
    path = Path(path)
    fig = simulation_figure(log)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


COMPARISON_COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("controller", "controller", "{}"),
    ("rmse_z", "RMSE_z [m]", "{:.4f}"),
    ("mean_abs_u", "mean abs(u) [m/s^2]", "{:.3f}"),
    ("min_gap", "min gap [m]", "{:.2f}"),
    ("collisions", "collisions", "{:.0f}"),
    ("return", "return", "{:.1f}"),
    ("lyapunov_decrease_share", "V decrease share", "{:.1%}"),
    ("jerk_rms", "jerk RMS [m/s^3]", "{:.3f}"),
)
"""(key, title, format) of Table II's columns. A row may lack any of them (the recorded human
follower has no return); a missing value shows as "n/a" and an empty CSV field. The
human's mean |a| goes in `mean_abs_u`."""

_Columns = Sequence[tuple[str, str, str]]


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def comparison_markdown(
    rows: Iterable[Mapping[str, Any]], columns: _Columns = COMPARISON_COLUMNS
) -> str:
    """The rows as a Markdown table, numeric columns right-aligned."""
    rows = list(rows)
    text = {"{}"}
    head = "| " + " | ".join(title for _, title, _ in columns) + " |"
    rule = "|" + "|".join("---" if fmt in text else "---:" for _, _, fmt in columns) + "|"
    body = []
    for row in rows:
        cells = []
        for key, _, fmt in columns:
            value = row.get(key)
            cells.append("n/a" if _missing(value) else fmt.format(value))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *body])


def comparison_frame(
    rows: Iterable[Mapping[str, Any]], columns: _Columns = COMPARISON_COLUMNS
) -> pd.DataFrame:
    """The rows as a DataFrame with one column per key (missing values NaN)."""
    return pd.DataFrame([dict(row) for row in rows], columns=[key for key, _, _ in columns])


def plot_comparison(
    rows: Iterable[Mapping[str, Any]],
    path: str | Path,
    keys: Sequence[str] = ("rmse_z", "mean_abs_u", "min_gap", "lyapunov_decrease_share"),
    dpi: int = 100,
    columns: _Columns = COMPARISON_COLUMNS,
    log_keys: Sequence[str] = ("rmse_z",),
) -> Path:
    """A horizontal bar chart per metric in `keys`, side by side: one bar per controller (top
    to bottom in row order, labelled once on the left), one colour per scenario; written
    atomically as a PNG at `path`. Panel titles come from `columns`; `log_keys` get a log axis,
    since the zero controller's spacing error dwarfs everyone else's."""
    frame = pd.DataFrame([dict(row) for row in rows])
    titles = {key: title for key, title, _ in columns}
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
        ax.set_title(titles.get(key, key), fontsize="medium")
        ax.grid(True, axis="x", alpha=0.3)
    axes[0].set_yticks(y, controllers, fontsize="small")
    axes[0].invert_yaxis()
    if scenarios != [None]:
        axes[-1].legend(fontsize="small", title="scenario")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def write_comparison(
    rows: Iterable[Mapping[str, Any]],
    out: str | Path,
    columns: _Columns = COMPARISON_COLUMNS,
    plot_keys: Sequence[str] = ("rmse_z", "mean_abs_u", "min_gap", "lyapunov_decrease_share"),
) -> dict[str, Path]:
    """Write comparison.md, comparison.csv and comparison.png (a bar chart of `plot_keys`) into
    the folder `out` (each atomically); returns their paths by kind ("md", "csv", "png")."""
    rows = list(rows)
    out = Path(out)
    paths = {kind: out / f"comparison.{kind}" for kind in ("md", "csv", "png")}
    with atomic_path(paths["md"]) as tmp:
        tmp.write_text(comparison_markdown(rows, columns) + "\n", encoding="utf-8")
    with atomic_path(paths["csv"]) as tmp:
        comparison_frame(rows, columns).to_csv(tmp, index=False)
    plot_comparison(rows, paths["png"], plot_keys, columns=columns)
    return paths
