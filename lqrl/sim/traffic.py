"""One traffic run, start to files (`lqrl traffic`): a network (the ring, the on-ramp merge or a
user's files), the vehicles lqrl controls and with what, run in SUMO (`lqrl.traffic.sumo`) or,
for the ring, in lqrl's own simulator (`lqrl.traffic.ring`), once per seed, measured after the
transient (`lqrl.traffic.waves`) and written: traffic.md and traffic.json (one row per seed and
the figures' means), trajectories.csv (every vehicle's speed, acceleration, distance and, in
SUMO, lane per recorded step; on the ring its position along it), time_space.png (the ring's
first seed), sumo.log (SUMO's own messages) and config.json.

The --controlled SPEC: comma-separated items DRIVER[:COUNT | =SHARE | @ID+ID+...], DRIVER a
controller as `lqrl platoon` names it (lqr, pid, cth, zero, idm[...], followerstopper[U=...],
pi, agent, agent2, ..., with a vehicle's settings in brackets):

- `lqr` or `lqr:4`: one or 4 vehicles, spread evenly over the network's vehicles in order
  (on the ring, evenly around it);
- `agent=0.1`: a share (penetration rate) of the vehicles, drawn from the seed;
- `pi@v03+v11`: the vehicles named.

Nothing partial is left: files go to the run folder's staging area and replace what it held
once all are complete; SUMO's scratch files live in a temporary folder removed at the end.
"""

from __future__ import annotations

import math
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from lqrl.envs.vehicle import EgoDraw
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import atomic_path, open_run, write_json
from lqrl.sim.platoon import _controller, _vehicles
from lqrl.traffic import Group
from lqrl.traffic.networks import Scenario, file_scenario, merge_scenario, ring_scenario
from lqrl.traffic.ring import Clipped, Ring, groups_of, human, ring_plant, simulate_ring
from lqrl.traffic.spec import Driver, _driver, _split
from lqrl.traffic.sumo import Driven, SumoTrace, cosimulate
from lqrl.traffic.waves import braking_events, mean_speed, speed_std

__all__ = [
    "FILES",
    "Item",
    "TrafficResult",
    "TrafficSetup",
    "drive",
    "parse_controlled",
    "run_traffic",
]

FILES = {
    "table": "traffic.md",
    "json": "traffic.json",
    "trajectories": "trajectories.csv",
    "time_space": "time_space.png",
    "log": "sumo.log",
    "config": "config.json",
}

FIGURES = (
    "speed_std",
    "mean_speed",
    "braking_events",
    "throughput",
    "collisions",
    "collisions_controlled",
    "emergency_stops",
    "min_gap_controlled",
    "min_gap",
)
"""A run's figures per seed: m/s, m/s, count, veh/h, count, count, count, m, m."""


@dataclass(frozen=True)
class Item:
    """One item of a --controlled SPEC: its driver and which vehicles: a `count`, a `share`
    or the `ids`."""

    driver: Driver
    count: int | None = None
    share: float | None = None
    ids: tuple[str, ...] = ()


def parse_controlled(text: str) -> list[Item]:
    """The --controlled SPEC (module docstring); anything malformed is one `InputError`."""
    items = []
    for part in _split(text):
        found = re.fullmatch(r"\s*([A-Za-z0-9_]+(?:\[[^\]]*\])?)\s*(?:(:|=|@)(.*))?", part)
        if found is None or not found.group(1).strip():
            raise InputError(
                f"--controlled {text!r}: expected DRIVER[:COUNT|=SHARE|@ID+ID], got {part!r}"
            )
        parsed = _driver(found.group(1), text)
        driver = parsed.label
        sep, rest = found.group(2), (found.group(3) or "").strip()
        if sep is None:
            items.append(Item(parsed, count=1))
        elif sep == ":":
            if not rest.isdigit() or int(rest) < 1:
                raise InputError(f"--controlled {driver}:{rest}: a count must be an integer >= 1")
            items.append(Item(parsed, count=int(rest)))
        elif sep == "=":
            try:
                share = float(rest)
            except ValueError:
                share = math.nan
            if not 0 < share <= 1:
                raise InputError(f"--controlled {driver}={rest}: a share must lie in (0, 1]")
            items.append(Item(parsed, share=share))
        else:
            ids = tuple(i for i in rest.split("+") if i)
            if not ids:
                raise InputError(f"--controlled {driver}@: name the vehicles, e.g. @v03+v11")
            items.append(Item(parsed, ids=ids))
    return items


def choose(
    items: Sequence[Item], scenario: Scenario, generator: torch.Generator
) -> dict[str, Driver]:
    """Each controlled vehicle's driver (module docstring); a vehicle chosen twice, a count
    larger than the vehicles or an id the scenario lacks is an `InputError`."""
    pool = scenario.drawable
    chosen: dict[str, Driver] = {}

    def take(vid: str, driver: Driver) -> None:
        if vid in chosen:
            raise InputError(f"--controlled: vehicle {vid} is given two drivers")
        chosen[vid] = driver

    for item in items:
        if item.ids:
            for vid in item.ids:
                if vid not in scenario.vehicles:
                    raise InputError(f"--controlled: there is no vehicle {vid!r} in the routes")
                take(vid, item.driver)
            continue
        free = [v for v in pool if v not in chosen]
        count = item.count if item.count is not None else round((item.share or 0) * len(pool))
        if count > len(free):
            raise InputError(
                f"--controlled {item.driver.label}: {count} vehicles asked, {len(free)} free"
            )
        if item.count is not None:
            picks = [free[math.floor(j * len(free) / count)] for j in range(count)]
        else:
            order = torch.randperm(len(free), generator=generator)[:count].sort().values
            picks = [free[i] for i in order.tolist()]
        for vid in picks:
            take(vid, item.driver)
    return chosen


@dataclass(frozen=True)
class TrafficSetup:
    """What to run (module docstring): the `network` (ring, merge or a .net.xml with its
    `routes`), the --controlled SPEC (None: humans only), `duration` [s], the figures taken
    after `warmup` [s] (None: half the run), the `seeds`, the ring's size and perturbation, the
    merge's flows [veh/h], the `engine` (sumo, or lqrl for the ring), the shield on lqrl's
    vehicles, and every how many steps a vehicle is recorded."""

    network: str = "ring"
    routes: str | None = None
    controlled: str | None = None
    duration: float = 300.0
    warmup: float | None = None
    seeds: tuple[int, ...] = (0,)
    ring: Ring = field(default_factory=Ring)
    main_flow: float = 1800.0
    ramp_flow: float = 300.0
    engine: str = "sumo"
    shield: bool = False
    every: int = 1


@dataclass(frozen=True)
class TrafficResult:
    """A run: one figures row per seed, their means, and the files written by kind."""

    rows: list[dict[str, Any]]
    means: dict[str, float]
    paths: dict[str, Path]


def _scenario(setup: TrafficSetup, folder: Path, seed: int) -> tuple[Scenario, Any]:
    """The seed's scenario and, on the ring, (positions, speed) it starts from."""
    if setup.network == "ring":
        positions, speeds = setup.ring.start(1, torch.Generator().manual_seed(seed))
        speed = float(speeds[0])
        return ring_scenario(folder, setup.ring, positions, speed, setup.duration), (
            positions,
            speeds,
        )
    if setup.network == "merge":
        return merge_scenario(folder, setup.duration, seed, setup.main_flow, setup.ramp_flow), None
    if setup.routes is None:
        raise InputError(f"--network {setup.network}: give its route file with --routes")
    return file_scenario(setup.network, setup.routes), None


def drive(
    experiment: Experiment,
    items: Sequence[Item],
    scenario: Scenario,
    agents: Sequence[tuple[str, Any]],
    steps: int,
    shield: bool,
    generator: torch.Generator,
) -> tuple[dict[str, Driver], Driven]:
    """Which of the scenario's vehicles lqrl drives and with what (`choose`), as the `Driven`
    a co-simulation of `steps` steps takes: one controller group per distinct driver, the
    plant (behind its shield if `shield`) and each vehicle's model, drawn from `generator`."""
    chosen = choose(items, scenario, generator)
    ids = tuple(chosen)
    drivers = [chosen[v] for v in ids]
    by_key: dict[Any, list[int]] = {}
    for r, driver in enumerate(drivers):
        by_key.setdefault(driver.controller_key, []).append(r)
    groups = []
    for rows in by_key.values():
        driver = drivers[rows[0]]
        label = Driver(driver.name, tuple(sorted(driver.controller_settings().items()))).label
        groups.append(Group(label, _controller(experiment, driver, agents), torch.tensor(rows)))
    vehicles = _vehicles(experiment, drivers, None, steps, generator) if ids else None
    return chosen, Driven(ids, tuple(groups), experiment.plant_with(shield), vehicles)


def _arrays(trace: SumoTrace, steps: int) -> dict[str, np.ndarray]:
    """The trace's samples as [S, M] arrays by recorded step and vehicle (NaN, and lane index
    -1: absent)."""
    c = trace.columns()
    rows = c["step"] // trace.every
    shape = (steps // trace.every + 1, len(trace.names))
    out = {}
    for name in ("speed", "acceleration", "distance"):
        grid = np.full(shape, np.nan)
        grid[rows, c["vehicle"]] = c[name]
        out[name] = grid
    lane = np.full(shape, -1, dtype=np.int64)
    lane[rows, c["vehicle"]] = c["lane"]
    out["lane"] = lane
    return out


def _sumo_seed(
    experiment: Experiment,
    setup: TrafficSetup,
    items: Sequence[Item],
    agents: Sequence[tuple[str, Any]],
    seed: int,
    log: Path,
    progress: bool,
) -> tuple[dict[str, Any], pd.DataFrame, dict[str, np.ndarray]]:
    dt = experiment.config.plant.dt
    steps = math.floor(setup.duration / dt + 1e-9)
    generator = torch.Generator().manual_seed(seed)
    with tempfile.TemporaryDirectory(prefix="lqrl-sumo-") as scratch:
        scenario, start = _scenario(setup, Path(scratch), seed)
        chosen, driven = drive(experiment, items, scenario, agents, steps, setup.shield, generator)
        seed_log = Path(scratch) / "sumo.log"
        trace = cosimulate(
            scenario,
            driven,
            steps,
            seed_log,
            seed=seed,
            every=setup.every,
            closed=setup.network == "ring",
            progress=_bar(steps + 1, seed) if progress else None,
        )
        with open(log, "a", encoding="utf-8") as sink:
            sink.write(f"==== seed {seed} ====\n{seed_log.read_text(encoding='utf-8')}")
    grids = _arrays(trace, steps)
    labels = [chosen[v].label if v in chosen else "human" for v in trace.names]
    after = math.ceil(_warmup(setup) / (dt * setup.every))
    v, a = grids["speed"][after:], grids["acceleration"][after:]
    row: dict[str, Any] = {"seed": seed, "speed_std": speed_std(v), "mean_speed": mean_speed(v)}
    row["braking_events"] = braking_events(a) if setup.every == 1 else math.nan
    controlled = set(chosen)
    row["collisions"] = len(trace.collisions)
    row["collisions_controlled"] = sum(
        1 for _, c, victim, _ in trace.collisions if c in controlled or victim in controlled
    )
    row["emergency_stops"] = trace.emergency_stops
    gaps = np.array(trace.controlled_gap[after * setup.every :])
    row["min_gap_controlled"] = float(gaps.min()) if np.isfinite(gaps).any() else math.nan
    window = (steps - after * setup.every) * dt
    positions = None
    if start is not None:
        ring = setup.ring
        order = [int(name[1:]) for name in trace.names]
        p0 = start[0].numpy()[order]
        positions = p0[None] + grids["distance"]
        row["throughput"] = 3600.0 * ring.vehicles / ring.length * row["mean_speed"]
        row["min_gap"] = _ring_min_gap(positions[after:], order, ring)
    else:
        row["throughput"] = 3600.0 * sum(trace.arrived[after * setup.every :]) / window
        row["min_gap"] = math.nan
    table = pd.DataFrame(
        {
            "seed": seed,
            "t": np.repeat(np.arange(grids["speed"].shape[0]) * dt * setup.every, len(labels)),
            "vehicle": np.tile(trace.names, grids["speed"].shape[0]),
            "controller": np.tile(labels, grids["speed"].shape[0]),
            "speed": grids["speed"].reshape(-1),
            "acceleration": grids["acceleration"].reshape(-1),
            "distance": grids["distance"].reshape(-1),
            "lane": np.array([*trace.lanes, ""], dtype=object)[grids["lane"].reshape(-1)],
        }
    )
    if positions is not None:
        table["position"] = positions.reshape(-1)
    table = table.dropna(subset=["speed"]).reset_index(drop=True)
    return row, table, {"position": positions, "speed": grids["speed"], "labels": labels}


def _bar(total: int, seed: int) -> Any:
    """A factory of the seed's progress bar on the terminal's stream (`cosimulate`)."""
    from tqdm import tqdm

    def make(stream: Any) -> Any:
        return tqdm(
            total=total,
            unit="step",
            desc=f"SUMO seed {seed}",
            file=stream,
            leave=False,
            disable=None,
        )

    return make


def _ring_min_gap(positions: np.ndarray, order: list[int], ring: Ring) -> float:
    """The smallest front-to-rear gap [m] on the ring over [S, N] positions (columns in
    trace order; vehicle i follows i - 1)."""
    by_index = positions[:, np.argsort(order)]
    ahead = np.roll(by_index, 1, axis=1)
    ahead[:, 0] += ring.length
    return float((ahead - by_index - ring.vehicle_length).min())


def _lqrl_seeds(
    experiment: Experiment,
    setup: TrafficSetup,
    items: Sequence[Item],
    agents: Sequence[tuple[str, Any]],
) -> tuple[list[dict[str, Any]], pd.DataFrame, dict[str, Any]]:
    """The ring in lqrl's simulator, every seed one ring of one batched rollout."""
    if setup.network != "ring":
        raise InputError("--engine lqrl runs the ring only; run other networks in SUMO")
    if setup.shield:
        raise InputError("--engine lqrl runs the ring without a shield; drop --shield")
    cfg = experiment.config
    dt, ring = cfg.plant.dt, setup.ring
    steps = math.floor(setup.duration / dt + 1e-9)
    q = len(setup.seeds)
    starts = [ring.start(1, torch.Generator().manual_seed(s)) for s in setup.seeds]
    positions = torch.stack([p for p, _ in starts], dim=1).reshape(-1)
    speeds = torch.stack([v for _, v in starts], dim=1).reshape(-1)
    ids = tuple(f"v{i:02d}" for i in range(ring.vehicles))
    names = [f"v{i:02d}" for i in range(ring.vehicles)]
    plant = ring_plant(experiment.plant_with(False))
    person = human(plant)
    drivers: list[tuple[str, Any]] = [("human", person)] * (ring.vehicles * q)
    nominal = EgoDraw(
        *(torch.zeros(ring.vehicles * q, dtype=torch.float64),) * 2,
        *(torch.ones(ring.vehicles * q, dtype=torch.float64),) * 2,
    )
    tau, delay, drive, brake = (
        t.clone() for t in (nominal.tau, nominal.delay, *(nominal.drive_gain, nominal.brake_gain))
    )
    noise = torch.zeros(steps, ring.vehicles * q, 3, dtype=torch.float64)
    labels_by_seed = []
    for j, seed in enumerate(setup.seeds):
        generator = torch.Generator().manual_seed(seed)
        chosen = choose(items, Scenario(Path(), Path(), ids), generator)
        labels_by_seed.append([chosen[v].label if v in chosen else "human" for v in names])
        if not chosen:
            continue
        own = list(chosen)
        vehicles = _vehicles(experiment, [chosen[v] for v in own], None, steps, generator)
        for k, vid in enumerate(own):
            r = int(vid[1:]) * q + j
            controller = _controller(experiment, chosen[vid], agents)
            clipped = Clipped(controller, cfg.plant.u_min, cfg.plant.u_max)
            drivers[r] = (chosen[vid].label, clipped)
            tau[r], delay[r] = vehicles.tau[k], vehicles.delay[k]
            drive[r], brake[r] = vehicles.drive_gain[k], vehicles.brake_gain[k]
            if vehicles.noise is not None:
                noise[:, r] = vehicles.noise[:, k]
    draw = EgoDraw(tau, delay, drive, brake, noise if bool(noise.any()) else None)
    traj = simulate_ring(plant, groups_of(drivers), ring, positions, speeds, steps, draw)
    after = math.ceil(_warmup(setup) / dt)
    rows, tables = [], []
    for j, seed in enumerate(setup.seeds):
        v = traj.grid(traj.v)[:, :, j].numpy()
        a = traj.grid(traj.a)[:, :, j].numpy()
        p = traj.grid(traj.p)[:, :, j].numpy()
        d = traj.grid(traj.d)[:, :, j].numpy()
        labels = labels_by_seed[j]
        controlled = [i for i, label in enumerate(labels) if label != "human"]
        collided = traj.grid(traj.collided[-1])[:, j]
        row = {
            "seed": seed,
            "speed_std": speed_std(v[after:]),
            "mean_speed": mean_speed(v[after:]),
            "braking_events": braking_events(a[after:]),
            "throughput": 3600.0 * ring.vehicles / ring.length * mean_speed(v[after:]),
            "collisions": int(collided.sum()),
            "collisions_controlled": int(collided[controlled].sum()) if controlled else 0,
            "emergency_stops": 0,
            "min_gap_controlled": float(d[after:, controlled].min()) if controlled else math.nan,
            "min_gap": float(d[after:].min()),
        }
        rows.append(row)
        t = np.arange(v.shape[0]) * dt
        acc = np.vstack((a, np.full((1, a.shape[1]), np.nan)))
        tables.append(
            pd.DataFrame(
                {
                    "seed": seed,
                    "t": np.repeat(t, ring.vehicles),
                    "vehicle": np.tile(names, v.shape[0]),
                    "controller": np.tile(labels, v.shape[0]),
                    "speed": v.reshape(-1),
                    "acceleration": acc.reshape(-1),
                    "distance": (p - p[:1]).reshape(-1),
                    "position": p.reshape(-1),
                }
            )
        )
    first = {
        "position": traj.grid(traj.p)[:, :, 0].numpy(),
        "speed": traj.grid(traj.v)[:, :, 0].numpy(),
        "labels": labels_by_seed[0],
    }
    return rows, pd.concat(tables, ignore_index=True), first


def _mean(values: list[float]) -> float:
    """The mean of the values that are not NaN (NaN if none is)."""
    kept = [v for v in values if not math.isnan(v)]
    return sum(kept) / len(kept) if kept else math.nan


def _warmup(setup: TrafficSetup) -> float:
    return setup.duration / 2 if setup.warmup is None else setup.warmup


def _time_space(first: dict[str, Any], dt: float, every: int, path: Path, title: str) -> None:
    """The ring's time-space diagram: every vehicle's position along the ring (mod C)
    against time, coloured by speed; lqrl's vehicles drawn black."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    p, v = first["position"], first["speed"]
    length = float(np.nanmax(p[0]) - np.nanmin(p[0]))
    circumference = first.get("length", length)
    fig = Figure(figsize=(9.0, 4.5), layout="constrained")
    ax = fig.subplots()
    t = np.arange(p.shape[0]) * dt * every
    stride = max(1, p.shape[0] // 3000)
    scatter = None
    for i in range(p.shape[1]):
        pos = np.mod(p[::stride, i], circumference)
        scatter = ax.scatter(t[::stride], pos, c=v[::stride, i], s=0.3, cmap="RdYlGn", vmin=0)
        if first["labels"][i] != "human":
            ax.scatter(t[::stride], pos, color="black", s=0.6)
    if scatter is not None:
        fig.colorbar(scatter, ax=ax, label="speed [m/s]")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position along the ring [m]")
    ax.set_title(title)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def run_traffic(
    experiment: Experiment,
    setup: TrafficSetup,
    agents: Sequence[tuple[str, Any]],
    out: str | Path,
    *,
    overwrite: bool = False,
    progress: bool = True,
) -> TrafficResult:
    """Run `setup` (module docstring) with the `agents` ((label, controller) of agent,
    agent2, ...) and write `FILES` into the run folder `out`. Everything that can be refused
    (the SPEC, the network, a count too large) is refused before the folder is touched."""
    items = parse_controlled(setup.controlled) if setup.controlled else []
    for item in items:
        _controller(experiment, item.driver, agents)
    if setup.network not in ("ring", "merge"):
        file_scenario(setup.network, setup.routes or "")
    if setup.engine not in ("sumo", "lqrl"):
        raise InputError(f"--engine {setup.engine}: choose sumo or lqrl")
    dt = experiment.config.plant.dt
    steps = math.floor(setup.duration / dt + 1e-9)
    out = Path(out)
    with open_run(out, "traffic", overwrite=overwrite) as run, run.staged() as stage:
        path = stage.path
        log = path / FILES["log"]
        log.write_text("", encoding="utf-8")
        first = None
        if setup.engine == "lqrl":
            rows, table, first = _lqrl_seeds(experiment, setup, items, agents)
            log.write_text("the ring ran in lqrl's own simulator: no SUMO\n", encoding="utf-8")
        else:
            rows, tables = [], []
            for seed in setup.seeds:
                row, table, grids = _sumo_seed(
                    experiment, setup, items, agents, seed, log, progress
                )
                rows.append(row)
                tables.append(table)
                first = first or grids
            table = pd.concat(tables, ignore_index=True)
        means = {name: _mean([r[name] for r in rows]) for name in FIGURES}
        report = {
            "network": setup.network,
            "engine": setup.engine,
            "controlled": setup.controlled,
            "duration_s": steps * dt,
            "warmup_s": _warmup(setup),
            "seeds": list(setup.seeds),
            "ring": None
            if setup.network != "ring"
            else {
                "length_m": setup.ring.length,
                "vehicles": setup.ring.vehicles,
                "perturbation_m": setup.ring.perturbation,
            },
            "rows": rows,
            "means": means,
        }
        write_json(report, path / FILES["json"])
        with atomic_path(path / FILES["table"]) as tmp:
            tmp.write_text(_markdown(report), encoding="utf-8")
        with atomic_path(path / FILES["trajectories"]) as tmp:
            table.to_csv(tmp, index=False)
        if setup.network == "ring" and first is not None:
            first = {**first, "length": setup.ring.length}
            title = f"ring {setup.ring.length:g} m, {setup.ring.vehicles} vehicles ({setup.engine})"
            every = setup.every if setup.engine == "sumo" else 1
            _time_space(first, dt, every, path / FILES["time_space"], title)
        write_json(experiment.config.model_dump(mode="json"), path / FILES["config"])
    kinds = [k for k in FILES if setup.network == "ring" or k != "time_space"]
    return TrafficResult(rows, means, {kind: out / FILES[kind] for kind in kinds})


def _markdown(report: dict[str, Any]) -> str:
    """traffic.md: the run's setting, one row per seed and the means."""
    head = (
        f"`{report['network']}` in {report['engine']}, {report['duration_s']:g} s "
        f"(figures after {report['warmup_s']:g} s), controlled: "
        f"{report['controlled'] or 'none (all human)'}."
    )
    names = ["seed", *FIGURES]
    lines = [head, "", "| " + " | ".join(names) + " |", "|" + "---:|" * len(names)]
    for row in [*report["rows"], {"seed": "mean", **report["means"]}]:
        cells = [_cell(row[n]) for n in names]
        lines.append("| " + " | ".join(cells) + " |")
    counts = (
        "collisions, emergency_stops: SUMO's reports, one per pair (vehicle) and step it lasts"
        if report["engine"] == "sumo"
        else "collisions: vehicles that collided"
    )
    units = (
        "speed_std, mean_speed [m/s]; braking_events: onsets of braking past 1 m/s^2; "
        f"throughput [veh/h]; gaps [m]; {counts}."
    )
    return "\n".join([*lines, "", units, ""])


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.4g}"
    return str(value)
