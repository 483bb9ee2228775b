"""A policy against the device it would run on: its closed loop over shots and noise strengths.

`robustness` runs one contender (`lqrl.compare.Contender`) under each setting of
`execution.shots` (one sweep) and of one noise channel's strength (another), over seeds of the
shots (`execution.seed`), on `paper` and `hard-brake`: RMSE_z, collisions and the certified-
decrease share of the unshielded closed loop, and the share of steps the shield acts on in the
shielded one (`lqrl.compare.compare`). Each figure is the mean over seeds with a 95%
Student-t interval; a setting without shots is deterministic, so its interval is a point.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from lqrl.compare import Contender, compare
from lqrl.config import Config, update_config
from lqrl.errors import InputError
from lqrl.limits import MAX_ROBUSTNESS_RUNS
from lqrl.quantum.noise import CHANNELS
from lqrl.quantum.shots import shot_count

__all__ = [
    "FIGURES",
    "SCENARIOS",
    "Sweep",
    "check_size",
    "doubling",
    "interval",
    "parse_noise_sweep",
    "parse_shots",
    "plot_robustness",
    "robustness",
    "robustness_markdown",
]

SCENARIOS = ("paper", "hard-brake")
FIGURES = {
    "rmse_z": "RMSE_z [m]",
    "collisions": "collisions",
    "decrease_certified": "certified decrease share",
    "shield_share": "shield acts",
}
"""What is measured, and its label; the shield's share is of the shielded run."""


@dataclass(frozen=True)
class Sweep:
    """One axis: `axis` is "shots" or a noise channel, `values` its settings (None: exact)."""

    axis: str
    values: tuple[float | int | None, ...]


def parse_shots(text: str) -> Sweep:
    """'10,100,1000,exact' -> the shots axis; counts are integers >= 1."""
    values: list[int | None] = []
    for part in text.split(","):
        try:
            values.append(shot_count(part))
        except ValueError:
            raise InputError(
                f"--shots: expected comma-separated counts >= 1 or exact, got {part.strip()!r}"
            ) from None
    return Sweep("shots", tuple(values))


def parse_noise_sweep(text: str, points: int = 6) -> Sweep:
    """'depolarizing=0:0.1' (`points` evenly spaced strengths) or 'depolarizing=0,0.01,0.05'."""
    channel, sep, spec = text.partition("=")
    channel = channel.strip()
    if not sep or channel not in CHANNELS:
        raise InputError(
            f"--noise-sweep: expected CHANNEL=LO:HI or CHANNEL=P1,P2,... with a channel of "
            f"{', '.join(CHANNELS)}, got {text!r}"
        )
    try:
        if ":" in spec:
            low, high = (float(v) for v in spec.split(":"))
            if not low < high:
                raise ValueError
            values = tuple(float(v) for v in np.linspace(low, high, points))
        else:
            values = tuple(float(v) for v in spec.split(","))
    except ValueError:
        raise InputError(
            f"--noise-sweep {channel}: expected LO:HI with LO < HI, or comma-separated "
            f"probabilities, got {spec!r}"
        ) from None
    if not all(0.0 <= v <= 1.0 for v in values):
        raise InputError(f"--noise-sweep {channel}: probabilities must lie in [0, 1], got {spec}")
    return Sweep(channel, values)


def _setting(cfg: Config, sweep: Sweep, value: float | int | None, seed: int) -> Config:
    if sweep.axis == "shots":
        execution = {"shots": value, "noise": None, "seed": seed}
    else:
        noise = None if not value else {sweep.axis: value}
        execution = {"shots": None, "noise": noise, "seed": seed}
    return update_config(cfg, {"execution": execution})


def interval(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean and the 95% Student-t interval of the mean (a point for one value or no spread)."""
    mean = float(np.mean(values))
    spread = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    if spread == 0.0:
        return mean, mean, mean
    half = float(stats.t.ppf(0.975, len(values) - 1)) * spread / math.sqrt(len(values))
    return mean, mean - half, mean + half


def check_size(sweeps: Sequence[Sweep], seeds: int) -> int:
    """The closed-loop runs of `sweeps` x `seeds` (a setting without shots runs once),
    counted before any runs; more than `lqrl.limits.MAX_ROBUSTNESS_RUNS` is an `InputError`."""
    if seeds < 1:
        raise InputError(f"--seeds: expected at least 1, got {seeds}")
    runs = sum(
        seeds if sweep.axis == "shots" and value is not None else 1
        for sweep in sweeps
        for value in sweep.values
    )
    if runs > MAX_ROBUSTNESS_RUNS:
        settings = sum(len(sweep.values) for sweep in sweeps)
        raise InputError(
            f"robustness: {settings:,} settings x up to {seeds} seeds = {runs:,} closed-loop "
            f"runs, more than the {MAX_ROBUSTNESS_RUNS:,} one robustness run may have"
        )
    return runs


def robustness(
    contender: Contender,
    cfg: Config,
    sweeps: Sequence[Sweep],
    seeds: int = 3,
    duration: float | None = None,
    progress: bool | None = None,
) -> pd.DataFrame:
    """One row per (axis, value, scenario, figure): mean, lo, hi over `seeds` seeds (one
    where the setting has no shots); `duration` [s] shortens the scenarios (`compare`)."""
    check_size(sweeps, seeds)
    rows = []
    for sweep in sweeps:
        for value in sweep.values:
            sampled = sweep.axis == "shots" and value is not None
            per_seed: dict[tuple[str, str], list[float]] = {}
            for seed in range(seeds if sampled else 1):
                run = compare(
                    [contender],
                    SCENARIOS,
                    _setting(cfg, sweep, value, seed),
                    shield="both",
                    duration=duration,
                    progress=progress,
                )
                for row in run:
                    shielded = "+ shield" in row["controller"]
                    for key in FIGURES:
                        if (key == "shield_share") == shielded:
                            per_seed.setdefault((row["scenario"], key), []).append(row[key])
            for (scenario, key), values in per_seed.items():
                mean, lo, hi = interval(values)
                # The interval of a figure that cannot leave [0, 1] (shares) or [0, inf).
                top = 1.0 if key in ("decrease_certified", "shield_share") else math.inf
                lo, hi = max(lo, 0.0), min(hi, top)
                rows.append(
                    {
                        "axis": sweep.axis,
                        "value": "exact" if value is None else value,
                        "scenario": scenario,
                        "figure": key,
                        "mean": mean,
                        "lo": lo,
                        "hi": hi,
                        "seeds": len(values),
                    }
                )
    return pd.DataFrame(rows)


def robustness_markdown(
    table: pd.DataFrame,
    scenarios: Sequence[str] = SCENARIOS,
    figures: Mapping[str, str] = FIGURES,
) -> str:
    """One row per setting, one column per (scenario, figure): 'mean [lo, hi]' (the mean
    alone where the interval is a point); a setting outside the shield's bounds (a
    `within_bounds` column, `lqrl.mismatch`) is marked so."""

    def cell(row: pd.Series) -> str:
        fmt = "{:.0f}" if "collisions" in row.figure else "{:.4g}"
        if row.figure in ("decrease_certified", "shield_share"):
            fmt = "{:.1%}"
        text = fmt.format(row["mean"])
        if row.lo != row.hi:
            text += f" [{fmt.format(row.lo)}, {fmt.format(row.hi)}]"
        return text

    keys = [(s, f) for s in scenarios for f in figures]
    head = "| setting | seeds | " + " | ".join(f"{s}: {figures[f]}" for s, f in keys) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(keys)]
    for (axis, value), part in table.groupby(["axis", "value"], sort=False):
        cells = {(r.scenario, r.figure): cell(r) for _, r in part.iterrows()}
        seeds = int(part.seeds.max())
        setting = f"{axis} {value:g}" if isinstance(value, float) else f"{axis} {value}"
        if "within_bounds" in part and not bool(part.within_bounds.iloc[0]):
            setting += " (outside the shield's bounds)"
        lines.append(
            f"| {setting} | {seeds} | " + " | ".join(cells.get(k, "n/a") for k in keys) + " |"
        )
    return "\n".join(lines)


def doubling(table: pd.DataFrame, axis: str) -> str:
    """Where `paper`'s RMSE_z first reaches twice the exact circuit's along `axis`, going away
    from the exact circuit (fewer shots, more noise): the first setting that does, or that none
    of those run does."""
    rmse = table[(table.axis == axis) & (table.scenario == "paper") & (table.figure == "rmse_z")]
    exact = rmse[rmse.value.isin(["exact", 0.0])]
    if rmse.empty or exact.empty:
        return "n/a"
    base = float(exact["mean"].iloc[0])
    order = rmse[~rmse.value.isin(["exact", 0.0])]
    # Away from the exact circuit: shots falling, noise rising.
    strength = order.value.astype(float) * (-1.0 if axis == "shots" else 1.0)
    order = order.iloc[np.argsort(strength.to_numpy(), kind="stable")]
    for value, mean in zip(order.value, order["mean"], strict=True):
        if mean >= 2 * base:
            return f"doubles at {value} ({mean:.4g} m against {base:.4g} m)"
    return f"does not double over the settings run (exact {base:.4g} m)"


def _tick(value: str) -> str:
    """A setting as a tick label: numbers to 4 significant digits (a linspace's 0.15 is
    0.15000000000000002), anything else ("exact") as it is."""
    try:
        return f"{float(value):.4g}"
    except ValueError:
        return value


def plot_robustness(
    table: pd.DataFrame,
    path: Path,
    scenarios: Sequence[str] = SCENARIOS,
    figures: Mapping[str, str] = FIGURES,
) -> None:
    """One row of panels per axis, one panel per figure, every scenario, 95% intervals."""
    from matplotlib.figure import Figure

    axes_names = list(dict.fromkeys(table.axis))
    fig = Figure(figsize=(4 * len(figures), 3.2 * len(axes_names)), layout="constrained")
    grid = fig.subplots(len(axes_names), len(figures), squeeze=False)
    for i, axis in enumerate(axes_names):
        part = table[table.axis == axis]
        labels = list(dict.fromkeys(str(v) for v in part.value))
        for j, (key, title) in enumerate(figures.items()):
            ax = grid[i, j]
            for scenario in scenarios:
                rows = part[(part.scenario == scenario) & (part.figure == key)]
                x = [labels.index(str(v)) for v in rows.value]
                err = [rows["mean"] - rows.lo, rows.hi - rows["mean"]]
                ax.errorbar(x, rows["mean"], yerr=err, marker="o", capsize=3, label=scenario)
            ax.set_xticks(range(len(labels)), [_tick(v) for v in labels], rotation=30, fontsize=8)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel(axis, fontsize=8)
            if key == "rmse_z":
                ax.set_yscale("log")
            if "within_bounds" in part:
                outside = [labels.index(str(v)) for v in part[~part.within_bounds].value.unique()]
                for x in outside:
                    ax.axvspan(x - 0.5, x + 0.5, color="0.9", zorder=0)
        grid[i, 0].legend(fontsize=8)
    fig.savefig(path, dpi=90)
