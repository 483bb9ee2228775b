"""A controller against the car it would run on: its closed loop over a mismatched vehicle.

`mismatch_sweep` varies one parameter of the ego vehicle at a time (`lqrl.envs.vehicle`: the
actuator's lag `tau`, input `delay`, `drive_gain` and `brake_gain`, the sensors' noise sigma of
the `gap`, `v_r` and `v_e`), the others as configured, and runs every value of every axis as
the episodes of one batched rollout per scenario and seed: each episode draws its own vehicle,
so the sweep is one rollout where it would otherwise be one per value. Without the shield it
measures RMSE_z and collisions; behind it collisions, the smallest gap, the share of steps the
shield acts on and the hardest jerk and braking the ego achieved. Each figure is the mean over
`seeds` seeds of the scenarios' episodes and noise (`scenario.seed` + k) with a 95% Student-t
interval (`lqrl.robustness.interval`).

A value outside the shield's bounds (`lyapunov.shield.bounds`) is run as well, marked: the
guarantee does not cover it, which is what such a sweep shows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from lqrl.config import Config, ShieldBounds, resolved_bounds, update_config
from lqrl.config.schema import MAX_DELAY, MAX_DELAY_STEPS
from lqrl.envs import Controller, rollout
from lqrl.envs.vehicle import EgoDraw
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.robustness import interval

__all__ = ["AXES", "FIGURES", "SCENARIOS", "MismatchAxis", "mismatch_sweep", "parse_mismatch"]

AXES = {
    "tau": ("actuator lag [s]", 0.0, 5.0),
    "delay": ("input delay [s]", 0.0, MAX_DELAY),
    "drive_gain": ("drive gain", 0.01, 5.0),
    "brake_gain": ("brake gain", 0.01, 5.0),
    "gap": ("gap noise sigma [m]", 0.0, 10.0),
    "v_r": ("v_r noise sigma [m/s]", 0.0, 10.0),
    "v_e": ("v_e noise sigma [m/s]", 0.0, 10.0),
}
"""The parameters a sweep varies: label and allowed range."""

SCENARIOS = ("paper", "hard-brake", "emergency")
FIGURES = {
    "rmse_z": "RMSE_z [m]",
    "collisions": "collisions",
    "shielded_collisions": "collisions + shield",
    "min_gap": "min gap + shield [m]",
    "shield_share": "shield acts",
    "jerk_max": "jerk max + shield [m/s^3]",
    "decel_max": "peak decel + shield [m/s^2]",
}
"""What is measured and its label; RMSE_z and collisions without the shield, the rest behind it."""

_SHIELDED = {
    "shielded_collisions": "collisions",
    "min_gap": "min_gap",
    "shield_share": "shield_share",
    "jerk_max": "jerk_max",
    "decel_max": "decel_max",
}


@dataclass(frozen=True)
class MismatchAxis:
    """One parameter of the vehicle (`AXES`) and its values."""

    name: str
    values: tuple[float, ...]


def parse_mismatch(text: str, points: int = 5, dt: float = 0.05) -> list[MismatchAxis]:
    """'tau=0:0.5,delay=0:0.2,brake_gain=0.8:1.0': each axis at `points` evenly spaced values
    from LO to HI, or at one value ('tau=0.3'); an unknown or repeated axis, a value out of its
    range or a delay past the plant's queue is one line naming it."""
    axes: list[MismatchAxis] = []
    for part in (p.strip() for p in text.split(",")):
        name, sep, spec = part.partition("=")
        name = name.strip()
        if not sep or name not in AXES:
            raise InputError(
                f"--mismatch: expected AXIS=LO:HI or AXIS=VALUE with an axis of "
                f"{', '.join(AXES)}, got {part!r}"
            )
        if any(axis.name == name for axis in axes):
            raise InputError(f"--mismatch: {name} is given twice")
        try:
            if ":" in spec:
                low, high = (float(v) for v in spec.split(":"))
                if not low < high:
                    raise ValueError
                values = tuple(float(v) for v in np.linspace(low, high, points))
            else:
                values = (float(spec),)
        except ValueError:
            raise InputError(
                f"--mismatch {name}: expected LO:HI with LO < HI or one number, got {spec!r}"
            ) from None
        _, low, high = AXES[name]
        if not all(math.isfinite(v) and low <= v <= high for v in values):
            raise InputError(f"--mismatch {name}: values must lie in [{low:g}, {high:g}]")
        if name == "delay" and max(values) / dt > MAX_DELAY_STEPS:
            raise InputError(
                f"--mismatch delay: {max(values):g} s is more than the {MAX_DELAY_STEPS} steps "
                f"of dt {dt:g} s a plant's command queue holds"
            )
        axes.append(MismatchAxis(name, values))
    return axes


def _within(bounds: ShieldBounds, cfg: Config, name: str, value: float) -> bool:
    """Whether the plant with `name` = `value` lies inside the shield's bounds."""
    clip = cfg.plant.sensors.clip
    return {
        "tau": value <= bounds.tau,
        "delay": value <= bounds.delay,
        "drive_gain": value <= bounds.drive_gain,
        "brake_gain": value >= bounds.brake_gain,
        "gap": clip * value + abs(cfg.plant.sensors.bias[0]) <= bounds.gap,
        "v_r": clip * value + abs(cfg.plant.sensors.bias[1]) <= bounds.v_r,
        "v_e": clip * value + abs(cfg.plant.sensors.bias[2]) <= bounds.v_e,
    }[name]


def _vehicles(
    experiment: Experiment,
    settings: Sequence[tuple[str, float]],
    batch: int,
    steps: int,
    gen: torch.Generator,
) -> EgoDraw:
    """The episodes' vehicles: `batch` episodes per (axis, value) setting, setting-major, each
    the configured vehicle with that one parameter changed, the sensors' errors drawn."""
    parts = []
    for name, value in settings:
        actuator, sensors = experiment.actuator, experiment.sensors
        if name in ("tau", "delay", "drive_gain", "brake_gain"):
            actuator = replace(actuator, **{name: value})
        else:
            sigma = list(sensors.sigma)
            sigma[("gap", "v_r", "v_e").index(name)] = value
            sensors = replace(sensors, sigma=tuple(sigma))
        full = torch.ones(batch, dtype=torch.float64)
        noise = None if sensors.exact else sensors.draw(steps, batch, gen)
        parts.append(
            EgoDraw(
                full * actuator.tau,
                full * actuator.delay,
                full * actuator.drive_gain,
                full * actuator.brake_gain,
                noise,
            )
        )
    noisy = any(p.noise is not None for p in parts)
    return EgoDraw(
        *(
            torch.cat([getattr(p, n) for p in parts])
            for n in ("tau", "delay", "drive_gain", "brake_gain")
        ),
        noise=None
        if not noisy
        else torch.cat(
            [
                p.noise
                if p.noise is not None
                else torch.zeros(steps, batch, 3, dtype=torch.float64)
                for p in parts
            ],
            dim=1,
        ),
    )


def mismatch_sweep(
    controller: Controller,
    cfg: Config,
    axes: Sequence[MismatchAxis],
    seeds: int = 3,
    duration: float | None = None,
    scenarios: Sequence[str] = SCENARIOS,
    progress: bool | None = None,
) -> pd.DataFrame:
    """One row per (axis, value, scenario, figure): mean, lo, hi over `seeds` seeds, and
    whether the value lies within the shield's bounds (module docstring); `duration` [s]
    shortens the synthetic scenarios."""
    from lqrl.compare import scenario_config

    if seeds < 1:
        raise InputError(f"--seeds: expected at least 1, got {seeds}")
    settings = [(axis.name, value) for axis in axes for value in axis.values]
    bounds = resolved_bounds(cfg.plant, cfg.lyapunov.shield)
    per_seed: dict[tuple[str, float, str, str], list[float]] = {}
    bar = tqdm(
        total=len(scenarios) * seeds,
        desc="mismatch",
        unit="rollout",
        disable=None if progress is None else not progress,
    )
    with bar:
        for scenario in scenarios:
            base = scenario_config(cfg, scenario, duration)
            for seed in range(seeds):
                seeded = update_config(
                    base, {"scenario": {"seed": base.scenario.seed + seed}}, "--seeds"
                )
                experiment = Experiment(seeded)
                episodes = experiment.evaluation.scenario.episodes
                gen = torch.Generator().manual_seed(seeded.scenario.seed)
                x0, lead = experiment.evaluation.draw(episodes, gen, torch.float64)
                n = lead.batch
                tiled = lead.select(torch.arange(len(settings) * n) % n)
                drawn = _vehicles(experiment, settings, n, lead.steps, gen)
                lead = replace(tiled, ego=drawn)
                x0 = x0.repeat(len(settings), 1)
                with torch.no_grad():
                    plain = rollout(controller, experiment.plant_with(False), x0, lead)
                    shielded = rollout(controller, experiment.plant_with(True), x0, lead)
                for i, (name, value) in enumerate(settings):
                    rows = slice(i * n, (i + 1) * n)
                    unshielded = measure(plain.select(rows), ["rmse_z", "collisions"])
                    behind = measure(shielded.select(rows), list(set(_SHIELDED.values())))
                    figures = {**unshielded, **{k: behind[v] for k, v in _SHIELDED.items()}}
                    for key, number in figures.items():
                        per_seed.setdefault((name, value, scenario, key), []).append(float(number))
                bar.update()
    out: list[dict[str, Any]] = []
    for (name, value, scenario, key), values in per_seed.items():
        mean, lo, hi = interval(values)
        # Figures that cannot leave [0, inf) (or [0, 1], the share); a gap can be negative.
        lo = lo if key == "min_gap" else max(lo, 0.0)
        hi = min(hi, 1.0) if key == "shield_share" else hi
        out.append(
            {
                "axis": name,
                "value": value,
                "within_bounds": _within(bounds, cfg, name, value),
                "scenario": scenario,
                "figure": key,
                "mean": mean,
                "lo": lo,
                "hi": hi,
                "seeds": len(values),
            }
        )
    return pd.DataFrame(out)
