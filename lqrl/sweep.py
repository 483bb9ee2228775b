"""Sweeps over config fields x seed populations on Ray (`lqrl sweep SPEC.json`).

A sweep spec (JSON, `SweepSpec`) names a base config (the embedded default, or `config`, a path
relative to the spec, plus `set` overrides), the fields to vary -- a `grid` (every combination
of the listed values) or a `random` search (`samples` draws from uniform, log-uniform or choice
distributions, seeded) -- and the `seeds` of every trial's population. Each trial is one
population run (`lqrl.train.train_population`): every seed of one configuration, batched.

A traffic sweep's spec carries a `traffic` section instead (`TrafficSection`: the options of
`lqrl traffic`, its `agents` and a network file relative to the spec), and its search may vary
those fields by the name `traffic.FIELD` besides config fields; each trial is one
`lqrl.sim.traffic.run_traffic` of every one of `seeds`, ranked by a traffic figure (default
speed_std). E.g. SUMO's ring with 1 to 4 vehicles driven by lqr, pi or followerstopper:

    lqrl sweep configs/sweeps/ring-penetration.json

The spec is read through `lqrl.inputs` (bounded, no repeated keys) and validated; the trials
are counted (at most `lqrl.limits.MAX_TRIALS`) before any is built, then every trial is built,
validated and sized (its population's rollout must fit in memory) before Ray starts, so an
unknown field, an empty grid, a value out of range or a trial too large is one line and exit
code 2 with nothing started (for traffic: an unknown field, a bad --controlled SPEC, an agent or
network file that is not there, a metric that is not a traffic figure). `train.seed` is not
swept: every trial trains each of `seeds`.
Trials run as Ray tasks (one CPU each) on a local Ray started with this machine's CPUs on the
loopback interface (whatever RAY_ADDRESS says), or on the cluster `address` names (its nodes
need lqrl installed and --out on storage they all see). A trial's folder is named by a hash of
its resolved config (and traffic section) and seeds: a finished trial is skipped on rerun, an
interrupted one resumed (a traffic trial run again); a folder holding another spec's sweep is
replaced only with `overwrite`, reusing the trials the two share. Ctrl-C or SIGTERM stops the
sweep and, with its driver, the running tasks, which keep their last checkpoints; a Ray that
cannot be started or joined, or a task's error, is one line; a local Ray's processes are gone
when the sweep ends, however it ends (`_RayWatch`, SIGKILL included). The results:
sweep.csv (one row per trial and seed), sweep.md (per configuration the interquartile mean of
each figure -- `FIGURES`, or a traffic sweep's `TRAFFIC_FIGURES` -- with its 95% bootstrap
interval, ranked by `metric`), sweep.png and sweep.json (the spec).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import pandas as pd
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    StrictBool,
    StrictInt,
    StrictStr,
    Tag,
    model_validator,
)

from lqrl.config import Config, load_config, update_config
from lqrl.errors import Fault, InputError, shorten, user_message
from lqrl.files import (
    KNOWN_FILES,
    TRIAL,
    RunFolder,
    open_run,
    remove_run,
    trial_kind,
    write_together,
)
from lqrl.inputs import read_json, validate
from lqrl.limits import FILE_BYTES, MAX_TRIALS
from lqrl.results.statistics import interval_text, iqm_columns

if TYPE_CHECKING:
    from lqrl.sim.traffic import TrafficSetup

__all__ = [
    "FIGURES",
    "TRAFFIC_FIGURES",
    "SweepResult",
    "SweepSpec",
    "TrafficSection",
    "Trial",
    "load_spec",
    "plan",
    "run_sweep",
]

FIGURES = ("rmse_z", "return", "collisions", "J")
"""The figures of population.csv a sweep reports per configuration."""

LOWER_IS_BETTER = {"rmse_z": True, "return": False, "collisions": True, "J": False}

TRAFFIC_LOWER_IS_BETTER = {
    "speed_std": True,
    "mean_speed": False,
    "braking_events": True,
    "throughput": False,
    "collisions": True,
    "collisions_controlled": True,
    "emergency_stops": True,
    "min_gap_controlled": False,
    "min_gap": False,
}
"""Each figure of a traffic run (`lqrl.sim.traffic.FIGURES`, in its order) and whether lower is
better: m/s, m/s, count, veh/h, count, count, count, m, m."""

TRAFFIC_FIGURES = tuple(TRAFFIC_LOWER_IS_BETTER)
"""The figures of traffic.json a traffic sweep reports per configuration."""

TRAFFIC_UNITS = (
    "speed_std, mean_speed [m/s]; braking_events: onsets of braking past 1 m/s^2; throughput "
    "[veh/h]; gaps [m]; collisions, emergency_stops: as `lqrl traffic` counts them in the "
    "trial's engine."
)
"""sweep.md's last line for a traffic sweep."""

TRAFFIC = "traffic."
"""The prefix of a traffic section's field in a search (`traffic.controlled`)."""

TRIALS = "trials"
"""The folder of a sweep's trials: population folders, or a traffic sweep's traffic runs."""

SEED = "train.seed"
"""The field a sweep never varies: each member of a trial's population has its own."""

FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Uniform(_Strict):
    """A float drawn uniformly from [low, high] (low < high)."""

    uniform: tuple[FiniteFloat, FiniteFloat]

    @model_validator(mode="after")
    def _ordered(self) -> Uniform:
        if not self.uniform[0] < self.uniform[1]:
            raise ValueError(f"uniform: expected [low, high] with low < high, got {self.uniform}")
        return self


class LogUniform(_Strict):
    """A float whose logarithm is uniform over [log low, log high] (0 < low < high)."""

    log_uniform: tuple[FiniteFloat, FiniteFloat]

    @model_validator(mode="after")
    def _ordered(self) -> LogUniform:
        low, high = self.log_uniform
        if not 0 < low < high:
            raise ValueError(
                f"log_uniform: expected [low, high] with 0 < low < high, got {self.log_uniform}"
            )
        return self


class Choice(_Strict):
    """One of the listed values, each as likely."""

    choice: list[Any] = Field(min_length=1, max_length=MAX_TRIALS)


KINDS = ("uniform", "log_uniform", "choice")


def _kind(value: Any) -> str | None:
    if isinstance(value, dict):
        return next((kind for kind in KINDS if kind in value), None)
    return None


Distribution = Annotated[
    Annotated[Uniform, Tag("uniform")]
    | Annotated[LogUniform, Tag("log_uniform")]
    | Annotated[Choice, Tag("choice")],
    Discriminator(
        _kind,
        custom_error_type="distribution",
        custom_error_message=f"expected one of {{{', '.join(KINDS)}: ...}}",
    ),
]


class RandomSearch(_Strict):
    """`samples` configurations, each field drawn from its distribution (seeded)."""

    samples: StrictInt = Field(ge=1, le=MAX_TRIALS)
    seed: StrictInt = Field(0, ge=0, le=2**63 - 1)
    space: dict[str, Distribution] = Field(min_length=1)


class TrafficSection(_Strict):
    """A traffic sweep's trial (`lqrl traffic`'s options of the same names): the `network`
    (ring, merge, or a .net.xml with its `routes`, both relative to the spec), the --controlled
    SPEC (None: humans only), `duration` [s], the figures taken after `warmup` [s] (None: half
    the run), the `engine`, the shield, the ring's `ring_length` [m], `ring_vehicles` and
    `perturbation` [m], the merge's `main_flow` and `ramp_flow` [veh/h], every how many steps a
    vehicle is recorded, and the `agents` (run folders relative to the spec: agent, agent2...)."""

    network: StrictStr = Field("ring", min_length=1)
    routes: StrictStr | None = None
    controlled: StrictStr | None = None
    duration: FiniteFloat = Field(300.0, gt=0)
    warmup: FiniteFloat | None = Field(None, ge=0)
    engine: Literal["sumo", "lqrl"] = "sumo"
    shield: StrictBool = False
    ring_length: FiniteFloat = Field(230.0, gt=0)
    ring_vehicles: StrictInt = Field(22, ge=2, le=10_000)
    perturbation: FiniteFloat = Field(1.0, ge=0)
    main_flow: FiniteFloat = Field(1800.0, ge=0, le=10_000)
    ramp_flow: FiniteFloat = Field(300.0, ge=0, le=5_000)
    record_every: StrictInt = Field(1, ge=1, le=10_000)
    agents: list[StrictStr] = Field(default_factory=list, max_length=64)

    @model_validator(mode="after")
    def _runs(self) -> TrafficSection:
        from lqrl.traffic.ring import Ring

        if self.warmup is not None and self.warmup >= self.duration:
            raise ValueError(f"warmup {self.warmup:g} must be shorter than duration")
        if self.network not in ("ring", "merge") and self.routes is None:
            raise ValueError(f"network {self.network}: give its route file as routes")
        if self.engine == "lqrl" and (self.network != "ring" or self.shield):
            raise ValueError("engine lqrl runs the ring without a shield; run others in sumo")
        try:
            Ring(self.ring_length, self.ring_vehicles, perturbation=self.perturbation)
        except ValueError as err:
            raise ValueError(f"ring_length/ring_vehicles: {err}") from None
        return self


class _Traffic(_Strict):
    """A trial's traffic section, validated under its name (errors read traffic.FIELD)."""

    traffic: TrafficSection


class SweepSpec(_Strict):
    """A sweep (module docstring). Field names are config paths, e.g. "train.lr", or a
    traffic section's as traffic.FIELD."""

    name: StrictStr = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")
    description: StrictStr = ""
    config: StrictStr | None = None
    set: list[StrictStr] = Field(default_factory=list)
    grid: dict[str, list[Any]] | None = Field(None, max_length=64)
    random: RandomSearch | None = None
    seeds: StrictStr = "0:8"
    metric: StrictStr = "rmse_z"
    checkpoint_every: StrictInt = Field(10, ge=1, le=1_000_000)
    traffic: TrafficSection | None = None

    @model_validator(mode="before")
    @classmethod
    def _traffic_metric(cls, data: Any) -> Any:
        """A traffic sweep ranks by speed_std unless told otherwise."""
        if isinstance(data, dict) and data.get("traffic") is not None and "metric" not in data:
            return {**data, "metric": "speed_std"}
        return data

    @property
    def directions(self) -> dict[str, bool]:
        """The figures this sweep reports, each whether lower is better."""
        return LOWER_IS_BETTER if self.traffic is None else TRAFFIC_LOWER_IS_BETTER

    @model_validator(mode="after")
    def _one_search(self) -> SweepSpec:
        if (self.grid is None) == (self.random is None):
            raise ValueError("give a grid or a random search, one of them")
        fields = list(self.grid) if self.grid is not None else list(self.random.space)  # type: ignore[union-attr]
        if self.grid is not None and not self.grid:
            raise ValueError("grid: no fields to vary (a grid names at least one field)")
        for name, values in (self.grid or {}).items():
            if not values:
                raise ValueError(f"grid.{name}: an empty list of values")
        if self.metric not in self.directions:
            kind = "training" if self.traffic is None else "traffic"
            raise ValueError(
                f"metric: {shorten(self.metric)!r} is not a figure of a {kind} sweep (choose "
                f"from {', '.join(self.directions)})"
            )
        for name in fields:
            if not name.startswith(TRAFFIC):
                continue
            if self.traffic is None:
                raise ValueError(
                    f"{name}: a training sweep has no traffic section (give `traffic` to sweep "
                    "traffic runs)"
                )
            if name.removeprefix(TRAFFIC) not in TrafficSection.model_fields:
                raise ValueError(
                    f"{name}: unknown traffic field (allowed: "
                    f"{', '.join(TrafficSection.model_fields)})"
                )
        seeded = [n for n in fields if n == SEED] + [i for i in self.set if i.startswith(SEED)]
        if seeded:
            raise ValueError(
                f"{seeded[0]}: a sweep does not vary {SEED}; every trial trains each of its "
                "`seeds` (give them there)"
            )
        if self.grid is not None:
            count = math.prod(len(values) for values in self.grid.values())
            if count > MAX_TRIALS:
                shape = " x ".join(str(len(values)) for values in self.grid.values())
                raise ValueError(
                    f"grid: {shape} = {count:,} trials, more than the {MAX_TRIALS:,} a sweep "
                    "may have"
                )
        return self


@dataclass(frozen=True)
class Trial:
    """One configuration of a sweep: its swept values, resolved config, seeds and folder; a
    traffic trial's run (`setup`, its seeds those of the trial) and agents' folders."""

    values: dict[str, Any]
    config: Config
    seeds: list[int]
    key: str
    setup: TrafficSetup | None = None
    agents: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return ", ".join(f"{name}={_text(value)}" for name, value in self.values.items())


@dataclass(frozen=True)
class SweepResult:
    """What `run_sweep` did: the trials, how many it ran and skipped, the per-seed table and
    the ranked per-configuration one."""

    spec: SweepSpec
    trials: list[Trial]
    ran: int
    skipped: int
    members: pd.DataFrame
    ranked: pd.DataFrame


def _text(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else json.dumps(value)


def load_spec(path: str | Path) -> tuple[SweepSpec, Path]:
    """The spec at `path` (`lqrl.inputs`: a regular file, bounded, no repeated keys, validated)
    and the folder its relative paths are taken from; anything wrong is an `InputError` of
    one line."""
    path = Path(path)
    return read_json(path, "sweep spec", FILE_BYTES["json"], SweepSpec), path.parent


def _nested(values: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in values.items():
        *parents, leaf = name.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"{name}: {part} is both a field and a section")
        node[leaf] = value
    return out


def _draw(distribution: Distribution, rng: np.random.Generator) -> Any:
    if isinstance(distribution, Uniform):
        low, high = distribution.uniform
        return float(rng.uniform(low, high))
    if isinstance(distribution, LogUniform):
        low, high = distribution.log_uniform
        return float(math.exp(rng.uniform(math.log(low), math.log(high))))
    return distribution.choice[int(rng.integers(len(distribution.choice)))]


def plan(spec: SweepSpec, root: Path, label: str = "sweep") -> list[Trial]:
    """Every trial of the spec, each config validated and its population sized (an
    `InputError` names the trial's field and what is allowed, or the memory its rollout would
    need); `root` resolves the spec's relative `config`."""
    from lqrl.train import parse_seeds
    from lqrl.train.trainer import check_population

    base_path = None if spec.config is None else root / spec.config
    base = load_config(base_path, spec.set)
    seeds = parse_seeds(spec.seeds)
    if spec.grid is not None:
        names = list(spec.grid)
        points = [
            dict(zip(names, combo, strict=True))
            for combo in itertools.product(*(spec.grid[n] for n in names))
        ]
    else:
        assert spec.random is not None
        rng = np.random.default_rng(spec.random.seed)
        points = [
            {name: _draw(d, rng) for name, d in spec.random.space.items()}
            for _ in range(spec.random.samples)
        ]
    trials, keys = [], set()
    checks = _TrafficChecks(root, label)
    for values in points:
        shown = ", ".join(f"{n}={_text(v)}" for n, v in values.items())
        where = f"{label}: trial {shown}"
        fields = {n: v for n, v in values.items() if not n.startswith(TRAFFIC)}
        cfg = update_config(base, _nested(fields), source=where)
        if spec.traffic is None:
            digest = json.dumps([cfg.model_dump(mode="json"), seeds], sort_keys=True)
        else:
            changes = {n.removeprefix(TRAFFIC): v for n, v in values.items() if n not in fields}
            merged = {**spec.traffic.model_dump(), **changes}
            section = validate(_Traffic, {"traffic": merged}, where).traffic
            digest = json.dumps(
                [cfg.model_dump(mode="json"), section.model_dump(mode="json"), seeds],
                sort_keys=True,
            )
        key = hashlib.sha256(digest.encode()).hexdigest()[:12]
        if key in keys:
            raise InputError(f"{where} repeats another trial's config")
        keys.add(key)
        if spec.traffic is not None:
            setup, agents = checks.trial(cfg, section, seeds, where)
            trials.append(Trial(values, cfg, seeds, key, setup, agents))
            continue
        try:
            check_population(cfg, len(seeds))
        except InputError as err:
            raise InputError(f"{where}: {err}") from None
        trials.append(Trial(values, cfg, seeds, key))
    return trials


class _TrafficChecks:
    """What `lqrl traffic` would refuse of a traffic trial, found before Ray starts: the
    agents' and network's files (each read once), the --controlled SPEC and its controllers,
    a count larger than the ring's vehicles, an agent trained on another plant."""

    def __init__(self, root: Path, label: str) -> None:
        # Resolved: a Ray worker's current folder need not be this one's.
        self.root = root.resolve()
        self.label = label
        self.agents: dict[str, Any] = {}
        self.networks: set[tuple[str, str]] = set()

    def _agent(self, given: str) -> Any:
        from lqrl.compare import load_contenders

        path = self.root / given
        if str(path) not in self.agents:
            if not path.exists():
                raise InputError(
                    f"{self.label}: traffic.agents: {shorten(given)}: no such run in "
                    f"{shorten(str(self.root))} (the spec's folder)"
                )
            found = load_contenders([path])
            if len(found) != 1:  # a population folder stands for its members
                raise InputError(
                    f"{self.label}: traffic.agents: {shorten(str(path))} holds {len(found)} "
                    "agents; name one per entry (a member's folder, seed-K)"
                )
            self.agents[str(path)] = found[0]
        return self.agents[str(path)]

    def trial(
        self, cfg: Config, section: TrafficSection, seeds: list[int], where: str
    ) -> tuple[TrafficSetup, tuple[str, ...]]:
        """The trial's `TrafficSetup` (its files resolved from the spec's folder) and agents'
        folders, once all is found to run; else an `InputError` naming the trial."""
        import torch

        from lqrl.agents import check_same_plant
        from lqrl.experiment import Experiment
        from lqrl.sim.platoon import _controller
        from lqrl.sim.traffic import TrafficSetup, choose, parse_controlled
        from lqrl.traffic.networks import Scenario, file_scenario
        from lqrl.traffic.ring import Ring

        experiment = Experiment(cfg)
        agents, folders = [], []
        for given in section.agents:
            agent = self._agent(given)
            if agent.trained is not None:
                check_same_plant(f"{where}: agent {given}", agent.trained, cfg, "traffic")
            agents.append((agent.label, agent.controller))
            folders.append(str(self.root / given))
        network, routes = section.network, section.routes
        if network not in ("ring", "merge"):
            network, routes = str(self.root / network), str(self.root / (routes or ""))
            if (network, routes) not in self.networks:
                file_scenario(network, routes)
                self.networks.add((network, routes))
        ring = Ring(section.ring_length, section.ring_vehicles, perturbation=section.perturbation)
        try:
            items = parse_controlled(section.controlled) if section.controlled else []
            for item in items:
                _controller(experiment, item.driver, agents)
            if network == "ring":
                ids = tuple(f"v{i:02d}" for i in range(ring.vehicles))
                for seed in seeds:  # what each seed's draw of a share asks of the ring
                    choose(
                        items, Scenario(Path(), Path(), ids), torch.Generator().manual_seed(seed)
                    )
        except InputError as err:
            raise InputError(f"{where}: traffic.controlled: {err}") from None
        setup = TrafficSetup(
            network=network,
            routes=routes,
            controlled=section.controlled,
            duration=section.duration,
            warmup=section.warmup,
            seeds=tuple(seeds),
            ring=ring,
            main_flow=section.main_flow,
            ramp_flow=section.ramp_flow,
            engine=section.engine,
            shield=section.shield,
            every=section.record_every,
        )
        return setup, tuple(folders)


def finished(folder: Path, trial: Trial) -> bool:
    """Whether `folder` holds the trial's complete population: its summary written, every
    member at train.episodes or stopped where its J or gradient was not finite; of a traffic
    trial, its traffic.json with a row of every seed. A damaged summary or traffic.json is an
    `InputError` naming it (`lqrl.train.trainer.read_summary`, `traffic_rows`)."""
    from lqrl.train.trainer import read_summary

    if trial.setup is not None:
        report = folder / TRAFFIC_REPORT
        return report.exists() and sorted(traffic_rows(report)["seed"].tolist()) == sorted(
            trial.seeds
        )
    path = folder / "population.csv"
    if not path.exists():
        return False
    try:
        table = read_summary(path)
    except InputError as err:
        raise InputError(f"{err}; remove the trial's folder {folder} to train it again") from None
    done = (table["episodes"] == trial.config.train.episodes) | (table["stop"] == "not finite")
    return sorted(table["seed"].tolist()) == sorted(trial.seeds) and bool(done.all())


TRAFFIC_REPORT = "traffic.json"
"""A traffic trial's report (`lqrl.sim.traffic.FILES`), written once its run is complete."""


def traffic_rows(path: Path) -> pd.DataFrame:
    """The per-seed rows of the traffic.json at `path`: seed and `TRAFFIC_FIGURES` (NaN where
    a run has no such figure); a damaged one is an `InputError` naming it."""
    again = f"remove the trial's folder {shorten(str(path.parent))} to run it again"
    try:
        report = read_json(path, "trial's traffic report", FILE_BYTES["json"])
    except InputError as err:
        raise InputError(f"{err}; {again}") from None
    rows = report.get("rows") if isinstance(report, dict) else None
    names = ("seed", *TRAFFIC_FIGURES)
    if not isinstance(rows, list) or not all(
        isinstance(row, dict)
        and all(isinstance(row.get(n), int | float) for n in names)
        and isinstance(row["seed"], int)
        for row in rows
    ):
        raise InputError(
            f"{shorten(str(path))}: not a traffic report of seeds and figures; {again}"
        )
    return pd.DataFrame([[row[n] for n in names] for row in rows], columns=list(names))


def _train_trial(config: dict[str, Any], seeds: list[int], folder: str, every: int) -> None:
    """A trial as a Ray task: its population trained (resumed if begun) into `folder`."""
    import torch

    from lqrl.config import config_from_dict
    from lqrl.train import train_population

    torch.set_num_threads(1)
    cfg = config_from_dict(config)
    resume = (Path(folder) / "lqrl-run.json").is_file()
    # A trial killed (with the sweep's Ray) while writing its first checkpoints holds members
    # but no manifest: nothing to resume, so it trains again and replaces them.
    again = not resume and Path(folder).is_dir() and any(Path(folder).iterdir())
    # Ray gives the trial its CPU: the population stays in this process.
    train_population(
        cfg,
        seeds,
        folder,
        resume=resume,
        overwrite=again,
        checkpoint_every=every,
        progress=False,
        workers=1,
    )


def _traffic_trial(
    config: dict[str, Any], setup: TrafficSetup, agents: list[str], folder: str
) -> None:
    """A traffic trial as a Ray task: `lqrl traffic`'s run of `setup` with the agents in
    `agents` (agent, agent2, ...) into `folder` (one left by an interrupted run replaced)."""
    import torch

    from lqrl.compare import load_contenders
    from lqrl.config import config_from_dict
    from lqrl.experiment import Experiment
    from lqrl.sim.traffic import run_traffic

    torch.set_num_threads(1)
    experiment = Experiment(config_from_dict(config))
    drivers = []
    for path in agents:
        (agent,) = load_contenders([path])
        drivers.append((agent.label, experiment.executed(agent.controller)))
    run_traffic(experiment, setup, drivers, folder, overwrite=True, progress=False)


LOOPBACK = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch for a single-node Ray whose servers listen on 127.0.0.1 only: set to 0 for the
local Ray (read by Ray's processes from the environment, by this one from its constants)."""

ADDRESS = re.compile(r"auto|ray://([^\s:/]+):(\d{1,5})")
"""`--address`: auto, or ray://HOST:PORT (PORT in 1..65535)."""

_BEFORE: dict[str, Any] = {}
"""This process's Ray settings before a local sweep changed them (`_stop_ray` puts them back)
and the local Ray's watch."""

_WATCH = r"""
import os, select, sys
import psutil
driver, me, seen, raylets = psutil.Process(int(sys.argv[1])), os.getpid(), {}, set()
while True:
    try:
        for child in driver.children(recursive=True):
            if child.pid != me and child.pid not in seen:
                seen[child.pid] = child
                if child.name() == "raylet":
                    raylets.add(str(child.pid))
    except psutil.Error:
        pass
    ready, _, _ = select.select([sys.stdin], [], [], 0.25)
    if ready and not os.read(sys.stdin.fileno(), 1):
        break
family = list(seen.values())
for process in psutil.process_iter():
    try:
        if raylets and process.environ().get("RAY_RAYLET_PID") in raylets:
            family.append(process)
    except psutil.Error:
        pass
for member in family:
    try:
        if member.is_running():
            member.kill()
    except psutil.Error:
        pass
"""
"""The local Ray's watch, a process of its own: it notes every process below the sweep's
while the sweep runs and, once the sweep's end closes its stdin (SIGKILL included), kills
those still running and every process its raylet started (they carry its pid in
RAY_RAYLET_PID), also those begun after the last look: Ray's agents otherwise linger a minute
after their raylet."""


class _RayWatch:
    """Starts `_WATCH` on this process; `stop` (or this process's death) ends it."""

    def __init__(self) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-c", _WATCH, str(os.getpid())],
            stdin=subprocess.PIPE,
            start_new_session=True,  # a Ctrl-C to the terminal's group leaves it to clean up
        )

    def stop(self) -> None:
        """Let the watch kill what outlived the local Ray's shutdown, and wait for it."""
        assert self.process.stdin is not None
        self.process.stdin.close()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()


def check_address(address: str | None) -> None:
    """Refuse (`InputError`) an --address that is neither auto nor ray://HOST:PORT."""
    if address is None:
        return
    match = ADDRESS.fullmatch(address)
    port = match.group(2) if match is not None else None
    if match is None or (port is not None and not 1 <= int(port) <= 65535):
        raise InputError(
            f"--address: expected auto or ray://HOST:PORT with PORT in 1..65535, got "
            f"{shorten(address)!r}"
        )


def _start_ray(address: str | None) -> Any:
    """Ray, started locally with this machine's CPUs on loopback (None; RAY_ADDRESS ignored),
    watched so that its processes end with this one, or joined to the cluster at `address`.
    A Ray that cannot be started or joined is a `Fault` of one line."""
    import signal
    import warnings

    term = signal.getsignal(signal.SIGTERM)
    if address is None:
        _BEFORE["environ"] = {name: os.environ.get(name) for name in (LOOPBACK, "RAY_ADDRESS")}
        os.environ[LOOPBACK] = "0"
        # A local sweep is local: RAY_ADDRESS would make ray.init join (or dial) a cluster.
        os.environ.pop("RAY_ADDRESS", None)
    try:
        import ray
        from ray._private import ray_constants

        if address is None:
            # Otherwise Ray resolves 127.0.0.1 to this host's outward address and listens on
            # all interfaces: a sweep on one machine has nothing to serve to others.
            _BEFORE["constant"] = ray_constants.ENABLE_RAY_CLUSTER
            ray_constants.ENABLE_RAY_CLUSTER = False
            _BEFORE["watch"] = _RayWatch()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Ray's warnings are several lines; ours is one
            if address is None:
                ray.init(
                    address="local",
                    num_cpus=os.cpu_count() or 1,
                    include_dashboard=False,
                    log_to_driver=False,
                    configure_logging=False,
                )
            else:
                ray.init(address=address, log_to_driver=False, configure_logging=False)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM while Ray starts: what started, stops
        if address is None:
            _stop_local()
        raise
    except Exception as err:  # Ray raises whatever its start-up meets
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        if address is None:
            _stop_local()
            raise Fault(f"cannot start a local Ray ({shorten(reason, 160)})") from None
        raise Fault(
            f"--address {address}: cannot join the Ray cluster ({shorten(reason, 160)})"
        ) from None
    finally:
        # Ray's core worker installs a SIGTERM handler that dumps its stacks and aborts: the
        # command's own (SIGTERM as an interrupt) comes first.
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, term)
    return ray


def _stop_local() -> None:
    """A local Ray whose start-up failed or was interrupted: shut down what of it started."""
    ray = sys.modules.get("ray")
    try:
        if ray is not None:
            ray.shutdown()
    finally:
        _restore()


def _restore() -> None:
    """Put back what a local sweep changed in this process, and end the watch."""
    if "constant" in _BEFORE:
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = _BEFORE.pop("constant")
    for name, value in _BEFORE.pop("environ", {}).items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value
    watch = _BEFORE.pop("watch", None)
    if watch is not None:
        watch.stop()


def _stop_ray(ray: Any, address: str | None) -> None:
    """Shut a local Ray down (its processes gone) and put the process's settings back; a
    joined cluster stays."""
    if address is not None:
        ray.shutdown()  # this driver's connection, not the cluster
        return
    _stop_local()


def _trial_error(ray: Any, err: Exception, trial: Trial) -> Exception:
    """A trial's failure as one line (`lqrl.errors.user_message`: bad input, a path that
    cannot be written, memory; `Fault`: its worker died), or a bug with its traceback."""
    where = f"trial {trial.key} ({shorten(trial.label, 120)})"
    cause = getattr(err, "cause", None)
    message = user_message(cause) if isinstance(cause, BaseException) else None
    if message is not None:
        return InputError(f"{where}: {message}")
    if isinstance(err, ray.exceptions.RayTaskError):
        return RuntimeError(f"{where} failed:\n{err}")
    reason = str(err).splitlines()[0] if str(err) else type(err).__name__
    return Fault(f"{where}: its Ray worker died ({shorten(reason, 160)}); rerun to resume it")


def _earlier_spec(folder: Path) -> SweepSpec | None:
    """The spec of the sweep `folder` holds (its sweep.json), if any; a damaged one is an
    `InputError`."""
    path = folder / "sweep.json"
    if not path.exists():
        return None
    return read_json(path, "sweep's spec (sweep.json)", FILE_BYTES["json"], SweepSpec)


def _document(spec: SweepSpec) -> str:
    # A training sweep's spec is written as it was before traffic sweeps existed.
    return spec.model_dump_json(indent=2, exclude=None if spec.traffic else {"traffic"}) + "\n"


def run_sweep(
    spec_path: str | Path,
    out: str | Path | None = None,
    *,
    address: str | None = None,
    overwrite: bool = False,
    report: Callable[[str], None] | None = None,
    config: str | Path | None = None,
    overrides: Sequence[str] = (),
) -> SweepResult:
    """Run the sweep of the spec at `spec_path` into `out` (default runs/sweeps/NAME): the
    trials not finished there, on Ray, then the tables and plot (module docstring).
    `address` joins an existing Ray cluster ("auto" or "ray://HOST:PORT"); None starts a
    local one and shuts it down at the end. A folder holding the sweep of another spec is
    refused unless `overwrite`: then the trials the two share are kept and the others removed
    once this sweep is complete. `report` receives one line per trial event. `config` (a JSON
    file) replaces the spec's base config and `overrides` (`--set` items) follow the spec's
    `set` (`lqrl sweep --config --set`); the spec kept with the sweep records both."""
    check_address(address)
    spec, root = load_spec(spec_path)
    if config is not None or overrides:
        changes: dict[str, Any] = {"set": [*spec.set, *overrides]}
        if config is not None:
            changes["config"] = str(Path(config).resolve())
        spec = spec.model_copy(update=changes)
    label = shorten(str(spec_path))
    trials = plan(spec, root, label)
    out = Path(out) if out is not None else Path("runs/sweeps") / spec.name
    say = report or (lambda line: None)
    with open_run(out, "sweep", overwrite=overwrite, extend=True) as run:
        earlier = _earlier_spec(run.path) if run.found == "sweep" else None
        replacing = earlier is not None and earlier != spec
        if replacing and not overwrite:
            raise InputError(
                f"--out {shorten(str(out))}: holds the sweep of another spec ({earlier.name}); "  # type: ignore[union-attr]
                "pass --overwrite to replace it (the trials the two share are kept), or choose "
                "another --out"
            )
        folders = {t.key: run.path / TRIALS / t.key for t in trials}
        todo = [t for t in trials if not finished(folders[t.key], t)]
        skipped = len(trials) - len(todo)
        for trial in trials:
            if trial not in todo:
                say(f"skip {trial.key} ({trial.label}): finished")
        ray = _start_ray(address) if todo else None
        try:
            (run.path / TRIALS).mkdir(exist_ok=True)
            # Committed before any trial runs, so an interrupted first run keeps what it
            # trained; the spec with it, unless it replaces another's (then at the end).
            if not replacing:
                write_together(run.path, {"sweep.json": _writer(_document(spec))})
            run.commit([TRIALS, *([] if replacing else ["sweep.json"])])
            if ray is not None:
                _run_trials(ray, todo, folders, spec.checkpoint_every, say)
        finally:
            if ray is not None:
                _stop_ray(ray, address)
        members = _members(trials, folders)
        ranked = rank(members, trials, spec.metric, spec.directions)
        _write(run.path, spec, members, ranked)
        if replacing:
            _drop_other_trials(run, set(folders))
        run.commit(KNOWN_FILES["sweep"])
    return SweepResult(spec, trials, len(todo), skipped, members, ranked)


def _writer(text: str) -> Callable[[Path], None]:
    return lambda path: path.write_text(text, encoding="utf-8")


def _run_trials(
    ray: Any,
    todo: Sequence[Trial],
    folders: Mapping[str, Path],
    every: int,
    say: Callable[[str], None],
) -> None:
    """The trials `todo` as Ray tasks until all are done. Ctrl-C, SIGTERM or a trial's error
    leaves the tasks still running to the driver's shutdown, which ends them (Ray ends the
    tasks a driver owns with it): `ray.cancel` of a task whose start is in flight makes Ray
    2.61's driver fail a check and exit at once, leaving no line and no clean-up."""
    train = ray.remote(num_cpus=1, max_retries=0)(_train_trial)
    drive = ray.remote(num_cpus=1, max_retries=0)(_traffic_trial)
    pending = {}
    for t in todo:
        config, folder = t.config.model_dump(mode="json"), str(folders[t.key])
        if t.setup is None:
            pending[train.remote(config, t.seeds, folder, every)] = t
        else:
            pending[drive.remote(config, t.setup, list(t.agents), folder)] = t
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        trial = pending.pop(done[0])
        try:
            ray.get(done[0])
        except Exception as err:  # a task's error, or its worker's death
            raise _trial_error(ray, err, trial) from None
        say(f"done {trial.key} ({trial.label})")


def _drop_other_trials(run: RunFolder, keep: set[str]) -> None:
    """Remove the trials of an earlier sweep that this one does not share (each checked to
    hold nothing but its population or traffic run)."""
    for folder in sorted((run.path / TRIALS).iterdir()):
        if TRIAL.fullmatch(folder.name) and folder.name not in keep:
            remove_run(folder, trial_kind(folder))


def _members(trials: Sequence[Trial], folders: Mapping[str, Path]) -> pd.DataFrame:
    from lqrl.train.trainer import read_summary

    frames = []
    for trial in trials:
        if trial.setup is not None:
            table = traffic_rows(folders[trial.key] / TRAFFIC_REPORT)
        else:
            table = read_summary(folders[trial.key] / "population.csv")
        table.insert(0, "trial", trial.key)
        for i, (name, value) in enumerate(trial.values.items()):
            table.insert(1 + i, name, value if not isinstance(value, list) else json.dumps(value))
        frames.append(table)
    return pd.concat(frames, ignore_index=True)


def rank(
    members: pd.DataFrame,
    trials: Sequence[Trial],
    metric: str,
    directions: Mapping[str, bool] = LOWER_IS_BETTER,
) -> pd.DataFrame:
    """Per trial: its swept values, seeds and, for each figure of `directions` (each whether
    lower is better; `FIGURES` by default), the IQM over its seeds with the 95% bootstrap
    interval (FIGURE, FIGURE_lo, FIGURE_hi); best `metric` first."""
    rows = []
    for trial in trials:
        part = members[members["trial"] == trial.key]
        row: dict[str, Any] = {"trial": trial.key, "configuration": trial.label}
        row["seeds"] = len(part)
        for figure in directions:
            row |= iqm_columns(part[figure].to_numpy(dtype=float), figure)
        rows.append(row)
    table = pd.DataFrame(rows)
    return table.sort_values(metric, ascending=directions[metric], kind="stable", ignore_index=True)


def markdown(spec: SweepSpec, ranked: pd.DataFrame) -> str:
    """sweep.md: the ranked configurations, each figure as IQM [95% interval]."""
    lines = [f"# Sweep {spec.name}", ""]
    if spec.description:
        lines += [spec.description, ""]
    figures = tuple(spec.directions)
    better = "lower" if spec.directions[spec.metric] else "higher"
    lines.append(
        f"Seeds {spec.seeds} per configuration; interquartile mean [95% bootstrap interval] "
        f"over seeds; ranked by {spec.metric} ({better} is better)."
    )
    lines += ["", "| rank | configuration | seeds | " + " | ".join(figures) + " |"]
    lines.append("|---:|---|---:|" + "---|" * len(figures))
    for i, row in enumerate(ranked.to_dict("records"), start=1):
        cells = [interval_text(row[f], row[f"{f}_lo"], row[f"{f}_hi"]) for f in figures]
        label = f"| {i} | {row['configuration']} | {row['seeds']} | "
        lines.append(label + " | ".join(cells) + " |")
    if spec.traffic is not None:
        lines += ["", TRAFFIC_UNITS]
    return "\n".join(lines) + "\n"


def figure(spec: SweepSpec, ranked: pd.DataFrame) -> Any:
    """sweep.png: each configuration's IQM of `metric` with its interval, ranked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    metric = spec.metric
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(ranked) + 1.5))
    y = np.arange(len(ranked))[::-1]
    centre = ranked[metric].to_numpy(dtype=float)
    low = centre - ranked[f"{metric}_lo"].to_numpy(dtype=float)
    high = ranked[f"{metric}_hi"].to_numpy(dtype=float) - centre
    ax.errorbar(centre, y, xerr=[low, high], fmt="o", capsize=3)
    ax.set_yticks(y, ranked["configuration"].tolist(), fontsize=8)
    ax.set_xlabel(f"{metric}: IQM over seeds, 95% bootstrap interval")
    seeds = int(ranked["seeds"].max()) if len(ranked) else 0
    ax.set_title(f"sweep {spec.name} ({seeds} seeds each)")
    if metric == "rmse_z" and bool((ranked[f"{metric}_lo"] > 0).all()):
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.grid(axis="x", which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def _write(folder: Path, spec: SweepSpec, members: pd.DataFrame, ranked: pd.DataFrame) -> None:
    import matplotlib.pyplot as plt

    csv = members.to_csv(index=False)
    md = markdown(spec, ranked)
    fig = figure(spec, ranked)
    try:
        write_together(
            folder,
            {
                "sweep.csv": _writer(csv),
                "sweep.md": _writer(md),
                "sweep.png": lambda path: fig.savefig(path, dpi=100, format="png"),
                "sweep.json": _writer(_document(spec)),
            },
        )
    finally:
        plt.close(fig)
