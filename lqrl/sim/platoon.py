"""One platoon run, start to files (`lqrl platoon`): strings of vehicles built from SPECs, rolled
out behind a leader as one batch, measured, drawn and filmed.

Each SPEC (`lqrl.traffic.spec`) is a string of `followers` vehicles run in `platoons` platoons;
all strings run together, as the platoons of one batched rollout (`lqrl.traffic.simulate`),
behind the same leaders: a step or sine leader (`lqrl.traffic.leaders`) or any lead scenario
(drawn per platoon, from `scenario.seed`). Each follower is the configured vehicle (the
config's actuator and sensors) with the settings its driver gives in the SPEC, the rest drawn
per vehicle from the `mismatch` ranges (from the run's seed), so strings of mixed controllers,
heterogeneous lags and delays and human drivers are one rollout.

With `shield`, every vehicle drives behind its own shield (the configured one, its robust
bounds included), humans too: an emergency brake acts on the car, not on the driver. A
follower's lead is a vehicle like itself, which brakes as hard as its brakes reach, so the
shield assumes a lead braking at up to the hardest any vehicle or leader of the run achieves
(the configured `lead_decel` where that is harder); vehicles outside the shield's bounds are
counted (its guarantee does not cover them).

Nothing partial is left: the files go to a staging folder of a run folder
(`lqrl.files.open_run`) and replace what it held once all are complete.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from lqrl.config import resolved_bounds, update_config
from lqrl.config.schema import MAX_DELAY_STEPS
from lqrl.control import IDM, IDMParameters
from lqrl.control.wave import FollowerStopper, PISaturation
from lqrl.envs import Controller
from lqrl.envs.vehicle import EgoDraw
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import atomic_path, open_run, write_json
from lqrl.results.platoon import (
    linear_table,
    plot_gamma,
    plot_spacing,
    plot_time_space,
    summary_table,
)
from lqrl.sim.stages import stages
from lqrl.traffic import Group, Leader, Platoons, PlatoonTrajectory, simulate
from lqrl.traffic.leaders import parse_leader, profile
from lqrl.traffic.metrics import GAINS, pair_gains, per_vehicle, summary
from lqrl.traffic.spec import CLASSICAL, LITERATURE, Driver, Spec
from lqrl.verify.margins import linearise
from lqrl.verify.string import string_stability

__all__ = ["FILES", "PlatoonResult", "PlatoonSetup", "build", "leaders", "run_platoon"]

FILES = {
    "table": "platoon.md",
    "json": "platoon.json",
    "pairs": "pairs.csv",
    "vehicles": "vehicles.csv",
    "time_space": "time_space.png",
    "spacing": "spacing.png",
    "gamma": "gamma.png",
    "video": "platoon.mp4",
    "config": "config.json",
}
"""The files a platoon run writes, by kind."""

F64 = torch.float64
ACTUATOR = ("tau", "delay", "drive_gain", "brake_gain")
SENSORS = ("gap", "v_r", "v_e")


@dataclass(frozen=True)
class PlatoonSetup:
    """What to run: the strings (`specs`), each of `followers` vehicles in `platoons`
    platoons, behind the `leader` [s] long `duration` (recorded leaders: their length), with
    or without the shield, per-vehicle `mismatch` ranges (`lqrl.traffic.spec.parse_ranges`)
    and the `seed` of the vehicles' draws."""

    specs: tuple[Spec, ...]
    followers: int = 8
    platoons: int = 1
    leader: str = "paper"
    shield: bool = False
    mismatch: dict[str, tuple[float, float]] | None = None
    duration: float = 60.0
    seed: int = 0


@dataclass(frozen=True)
class PlatoonResult:
    """A run: the trajectory of every platoon, one figures row per string (`summary`, keyed
    by its SPEC), the linear test of each controller (`lqrl.verify.string`), the lead
    deceleration the shields assumed [m/s^2] (None: no shield), the vehicles outside the
    shield's bounds, and the files written by kind."""

    trajectory: PlatoonTrajectory
    strings: list[dict[str, Any]]
    linear: list[dict[str, Any]]
    lead_decel: float | None
    outside: int
    paths: dict[str, Path]


def leaders(experiment: Experiment, text: str, platoons: int, duration: float) -> Leader:
    """The leaders of `platoons` platoons: `text` a step or sine leader (from the config's
    initial speed v_e0 + v_r0) or a lead scenario of the config's family, drawn per platoon
    (recorded ones: one profile per platoon, `platoons` a multiple of their number)."""
    cfg, plant = experiment.config, experiment.plant_with(False)
    shape = parse_leader(text)
    if shape is not None:
        steps = math.floor(duration / plant.dt + 1e-9)
        v0 = cfg.plant.init.v_e0 + cfg.plant.init.v_r0
        lead = profile(shape, steps, plant.dt, platoons)
        return Leader.of(plant, torch.full((platoons,), v0, dtype=F64), lead)
    if text == "cut-in":
        raise InputError(
            "--leader cut-in: a cut-in moves one follower's gap, it is not a leader's profile; "
            "choose a leader (paper, hard-brake, stop-and-go, random, emergency, ngsim, a CSV, "
            "step:DV:RATE, sine:OMEGA)"
        )
    changes = {"scenario": {"name": text, "profile": None}, "plant": {"duration": duration}}
    own = Experiment(update_config(cfg, changes, source=f"--leader {text}"))
    recordings = own.scenario.recordings
    if recordings is not None and platoons % len(recordings):
        raise InputError(
            f"--platoons {platoons}: --leader {text} has {len(recordings)} recorded profiles, one "
            "per platoon: give a multiple of that"
        )
    x0, lead = own.evaluation.draw(platoons, dtype=F64)
    return Leader.of(plant, plant.dynamics.lead_speed(x0), lead)


def _controller(experiment: Experiment, driver: Driver, agents: Sequence[tuple[str, Any]]) -> Any:
    if driver.name in CLASSICAL:
        return experiment.controller(driver.name)
    if driver.name == "idm":
        settings = driver.controller_settings()
        reaction = settings.pop("reaction", 0.0)
        try:
            params = IDMParameters(**settings)
        except ValueError as err:
            raise InputError(f"--controllers {driver.label}: {err}") from None
        return IDM(experiment.dynamics, params, reaction, experiment.config.plant.dt)
    if driver.name in LITERATURE:
        dt = experiment.config.plant.dt
        if driver.name == "pi":
            return PISaturation(experiment.dynamics, dt)
        return FollowerStopper(experiment.dynamics, dt, **_desired(driver.controller_settings()))
    index = driver.agent
    assert index is not None
    if index >= len(agents):
        given = f"{len(agents)} --agent given" if agents else "no --agent given"
        raise InputError(f"--controllers: {driver.name} names agent number {index + 1}; {given}")
    return agents[index][1]


def _desired(settings: dict[str, float]) -> dict[str, float]:
    return {"desired": settings["U"]} if "U" in settings else {}


def _vehicles(
    experiment: Experiment,
    drivers: Sequence[Driver],
    mismatch: dict[str, tuple[float, float]] | None,
    steps: int,
    generator: torch.Generator,
) -> EgoDraw:
    """Every follower's vehicle [B]: the configured one, `mismatch` draws, then the driver's
    own settings; the sensors' errors drawn with each vehicle's sigmas."""
    batch = len(drivers)
    act, sensors = experiment.actuator, experiment.sensors
    base = {name: float(getattr(act, name)) for name in ACTUATOR}
    base |= dict(zip(SENSORS, sensors.sigma, strict=True))
    values = {name: torch.full((batch,), value, dtype=F64) for name, value in base.items()}
    for name, (low, high) in (mismatch or {}).items():
        values[name] = low + (high - low) * torch.rand(batch, generator=generator, dtype=F64)
    for r, driver in enumerate(drivers):
        for name, value in driver.vehicle_settings().items():
            values[name][r] = value
    dt = experiment.config.plant.dt
    longest = float(values["delay"].max())
    if longest / dt > MAX_DELAY_STEPS:
        raise InputError(
            f"a follower's delay {longest:g} s is more than the {MAX_DELAY_STEPS} steps of dt "
            f"{dt:g} s a plant's command queue holds"
        )
    sigma = torch.stack([values[name] for name in SENSORS], dim=-1)
    exact = not bool(sigma.any()) and not any(sensors.bias)
    noise = None if exact else sensors.draw(steps, batch, generator, sigma)
    return EgoDraw(*(values[name] for name in ACTUATOR), noise=noise)


def _outside(experiment: Experiment, vehicles: EgoDraw) -> int:
    """How many followers lie outside the shield's bounds (`ShieldBounds`)."""
    cfg = experiment.config
    bounds = resolved_bounds(cfg.plant, cfg.lyapunov.shield)
    out = (
        (vehicles.tau > bounds.tau + 1e-12)
        | (vehicles.delay > bounds.delay + 1e-12)
        | (vehicles.drive_gain > bounds.drive_gain + 1e-12)
        | (vehicles.brake_gain < bounds.brake_gain - 1e-12)
    )
    if vehicles.noise is not None:
        largest = vehicles.noise.abs().amax(0)
        limits = torch.tensor((bounds.gap, bounds.v_r, bounds.v_e), dtype=F64)
        out |= (largest > limits + 1e-12).any(-1)
    return int(out.sum())


def build(
    experiment: Experiment,
    setup: PlatoonSetup,
    agents: Sequence[tuple[str, Any]],
    leader: Leader,
) -> tuple[Platoons, dict[str, tuple[str, Controller]], int, float | None]:
    """The platoons of `setup` (module docstring) behind `leader` (one per platoon of one
    string): their plant, groups and vehicles; each group's (description, controller) by
    label; the followers outside the shield's bounds; and the lead deceleration the shields
    assume (None: no shield)."""
    steps = leader.steps
    n, q = setup.followers, setup.platoons
    generator = torch.Generator().manual_seed(setup.seed)
    total = q * len(setup.specs)
    drivers: list[Driver | None] = [None] * (n * total)
    for v, spec in enumerate(setup.specs):
        assigned = spec.assign(n, q, generator)
        for i in range(n):
            for p in range(q):
                drivers[i * total + v * q + p] = assigned[i * q + p]
    chosen = [d for d in drivers if d is not None]
    vehicles = _vehicles(experiment, chosen, setup.mismatch, steps, generator)
    by_key: dict[Any, list[int]] = {}
    for r, driver in enumerate(chosen):
        by_key.setdefault(driver.controller_key, []).append(r)
    groups, described = [], {}
    for rows in by_key.values():
        driver = chosen[rows[0]]
        label = Driver(driver.name, tuple(sorted(driver.controller_settings().items()))).label
        controller = _controller(experiment, driver, agents)
        index = driver.agent
        description = label if index is None else f"{label}: {agents[index][0]}"
        described[label] = (description, controller)
        groups.append(Group(label, controller, torch.tensor(rows)))
        fastest = float(leader.v[0].max())
        if isinstance(controller, IDM) and fastest >= controller.params.v0:
            raise InputError(
                f"--controllers {label}: an IDM driver wishing for v0 = "
                f"{controller.params.v0:g} m/s has no steady state at {fastest:g} m/s, the "
                "string's first speed; give it a higher v0 (idm[v0=...]) or a slower leader"
            )
    lead_decel = None
    plant = experiment.plant_with(False)
    outside = 0
    if setup.shield:
        cfg = experiment.config
        section = cfg.lyapunov.shield
        reach = -cfg.plant.actuator.a_min
        achieved = torch.clamp(vehicles.brake_gain * section.ego_decel, max=reach)
        hardest = -float(leader.a.min())
        lead_decel = max(section.lead_decel, float(achieved.max()), hardest)
        shielded = Experiment(
            update_config(
                cfg,
                {"lyapunov": {"shield": {"enabled": True, "lead_decel": lead_decel}}},
                source="the platoon's shield",
            )
        )
        plant = shielded.plant_with(True)
        outside = _outside(shielded, vehicles)
    string = Platoons(plant, tuple(groups), n, total, vehicles)
    return string, described, outside, lead_decel


def _linear(
    experiment: Experiment, described: dict[str, tuple[str, Controller]], v_e: float
) -> tuple[list[dict[str, Any]], list[tuple[str, Any]]]:
    """Each controller's linear string stability on the configured vehicle at speed v_e
    [m/s], and the LQR's beside them: the rows and the (label, linearisation) of each that
    has one (an SB3 network evaluated without autograd has none, nor an IDM at or past its
    desired speed)."""
    plant = experiment.plant_with(False)
    contenders = dict(described)
    if "lqr" not in contenders:
        contenders["LQR"] = ("LQR", experiment.controller("lqr"))
    rows, loops = [], []
    for label, (description, controller) in contenders.items():
        try:
            loop = linearise(controller, v_e)
        except (RuntimeError, ValueError):
            rows.append({"controller": description})
            continue
        found = string_stability(
            controller, plant.dynamics, plant.dt, plant.actuator, v_e, loop=loop
        )
        rows.append({"controller": description, **found.as_dict()})
        loops.append(("LQR" if label in ("lqr", "LQR") else label, loop))
    return rows, loops


def _strings(setup: PlatoonSetup, traj: PlatoonTrajectory) -> list[tuple[str, PlatoonTrajectory]]:
    """(SPEC, its platoons' trajectory) of each string."""
    q = setup.platoons
    return [
        (spec.text, traj.select(torch.arange(v * q, (v + 1) * q)))
        for v, spec in enumerate(setup.specs)
    ]


def _pairs(strings: Sequence[tuple[str, PlatoonTrajectory]]) -> pd.DataFrame:
    frames = []
    for text, traj in strings:
        gains = pair_gains(traj)
        n, q = traj.followers, traj.platoons
        frames.append(
            pd.DataFrame(
                {
                    "string": text,
                    "platoon": np.tile(np.arange(q), n),
                    "follower": np.repeat(np.arange(1, n + 1), q),
                    **{name: gains[name].reshape(-1).numpy() for name in GAINS},
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def _vehicle_table(
    strings: Sequence[tuple[str, PlatoonTrajectory]], vehicles: EgoDraw, total: int
) -> pd.DataFrame:
    frames = []
    for v, (text, traj) in enumerate(strings):
        n, q = traj.followers, traj.platoons
        rows = (torch.arange(n)[:, None] * total + v * q + torch.arange(q)[None]).reshape(-1)
        per = per_vehicle(traj)
        frames.append(
            pd.DataFrame(
                {
                    "string": text,
                    "platoon": np.tile(np.arange(q), n),
                    "follower": np.repeat(np.arange(1, n + 1), q),
                    "controller": list(traj.labels),
                    **{name: getattr(vehicles, name)[rows].numpy() for name in ACTUATOR},
                    **{name: per[name].reshape(-1).numpy() for name in per},
                }
            )
        )
    return pd.concat(frames, ignore_index=True)


def run_platoon(
    experiment: Experiment,
    setup: PlatoonSetup,
    agents: Sequence[tuple[str, Any]],
    out: str | Path,
    *,
    overwrite: bool = False,
    video: bool = True,
    fps: int = 20,
    video_vehicles: int = 16,
    progress: bool = True,
) -> PlatoonResult:
    """Run `setup` (module docstring) with the `agents` ((label, controller) of agent,
    agent2, ...) and write `FILES` into the run folder `out` (the MP4 only with `video`: the
    first platoon of each string, the leader and up to `video_vehicles` followers, at
    `fps`). Everything that can be refused is refused before the rollout."""
    base = leaders(experiment, setup.leader, setup.platoons, setup.duration)
    leader = Leader.concat([base] * len(setup.specs))
    string, described, outside, lead_decel = build(experiment, setup, agents, leader)
    out = Path(out)
    names = ["rollout", "linear test", "tables", "plots", *(["video"] if video else [])]
    with (
        open_run(out, "platoon", overwrite=overwrite) as run,
        stages("platoon", names, None if progress else False) as stage_of,
    ):
        stage_of("rollout")
        traj = simulate(string, leader)
        strings = _strings(setup, traj)
        rows = [{"string": text, **summary(part)} for text, part in strings]
        stage_of("linear test")
        linear, loops = _linear(experiment, described, float(leader.v[0, 0]))
        report = {
            "leader": setup.leader,
            "followers": setup.followers,
            "platoons": setup.platoons,
            "duration_s": traj.steps * traj.dt,
            "shield": setup.shield,
            "shield_lead_decel": lead_decel,
            "outside_shield_bounds": outside,
            "mismatch": setup.mismatch,
            "seed": setup.seed,
            "strings": rows,
            "linear": linear,
        }
        text = _markdown(report)
        plant = experiment.plant_with(False)
        with run.staged() as stage:
            stage_of("tables")
            path = stage.path
            with atomic_path(path / FILES["table"]) as tmp:
                tmp.write_text(text, encoding="utf-8")
            write_json(report, path / FILES["json"])
            with atomic_path(path / FILES["pairs"]) as tmp:
                _pairs(strings).to_csv(tmp, index=False)
            assert string.vehicles is not None
            with atomic_path(path / FILES["vehicles"]) as tmp:
                _vehicle_table(strings, string.vehicles, traj.platoons).to_csv(tmp, index=False)
            stage_of("plots")
            every = max(1, traj.steps // 2000)
            plot_time_space(strings, path / FILES["time_space"], every)
            plot_spacing(strings, path / FILES["spacing"])
            plot_gamma(loops, plant.dynamics, plant.dt, plant.actuator, path / FILES["gamma"])
            write_json(experiment.config.model_dump(mode="json"), path / FILES["config"])
            if video:
                from lqrl.sim.platoon_video import write_platoon_video

                stage_of("video")
                write_platoon_video(
                    strings, path / FILES["video"], fps, video_vehicles, progress=progress
                )
    kinds = [kind for kind in FILES if video or kind != "video"]
    return PlatoonResult(
        trajectory=traj,
        strings=rows,
        linear=linear,
        lead_decel=lead_decel,
        outside=outside,
        paths={kind: out / FILES[kind] for kind in kinds},
    )


def _markdown(report: dict[str, Any]) -> str:
    """platoon.md: the strings' figures, the controllers' linear test and the run's setting."""
    shield = (
        f"every vehicle behind its shield (it assumes a lead braking at up to "
        f"{report['shield_lead_decel']:g} m/s^2; {report['outside_shield_bounds']} vehicle(s) "
        "outside its bounds)"
        if report["shield"]
        else "no shield"
    )
    lines = [
        f"{report['followers']} followers x {report['platoons']} platoon(s) per string behind "
        f"`{report['leader']}`, {report['duration_s']:g} s, {shield}.",
        "",
        summary_table(report["strings"]),
        "",
        "Linear string stability on the configured vehicle (sup |Gamma| <= 1: string-stable):",
        "",
        linear_table(report["linear"]),
        "",
    ]
    return "\n".join(lines)
