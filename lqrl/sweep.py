"""Sweeps over config fields x seed populations on Ray (`lqrl sweep SPEC.json`).

A sweep spec (JSON, `SweepSpec`) names a base config (the embedded default, or `config`, a path
relative to the spec, plus `set` overrides), the fields to vary -- a `grid` (every combination
of the listed values) or a `random` search (`samples` draws from uniform, log-uniform or choice
distributions, seeded) -- and the `seeds` of every trial's population. Each trial is one
population run (`lqrl.train.train_population`): every seed of one configuration, batched.

Every trial is built and validated before Ray starts, so an unknown field, an empty grid or a
value out of range is one line and exit code 2 with nothing started. Trials run as Ray tasks
(one CPU each) on a local Ray started with this machine's CPUs on the loopback interface, or on
the cluster `address` names (its nodes need lqrl installed and --out on storage they all see).
A trial's folder is named by a hash of its resolved config and seeds: a finished trial is
skipped on rerun, an interrupted one resumed; Ctrl-C cancels the running tasks, which keep their
last checkpoints. The results: sweep.csv (one row per trial and seed), sweep.md (per
configuration the interquartile mean of each figure with its 95% bootstrap interval, ranked by
`metric`) and sweep.png.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import pandas as pd
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    model_validator,
)

from lqrl.config import Config, load_config, update_config
from lqrl.config.validation import format_validation_error
from lqrl.errors import InputError, shorten
from lqrl.files import KNOWN_FILES, open_run, write_together
from lqrl.results.statistics import interval_text, iqm_columns

__all__ = [
    "FIGURES",
    "SweepResult",
    "SweepSpec",
    "Trial",
    "load_spec",
    "plan",
    "run_sweep",
]

FIGURES = ("rmse_z", "return", "collisions", "J")
"""The figures of population.csv a sweep reports per configuration."""

LOWER_IS_BETTER = {"rmse_z": True, "return": False, "collisions": True, "J": False}

TRIALS = "trials"
"""The folder of a sweep's trials, each a population folder."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Uniform(_Strict):
    """A float drawn uniformly from [low, high]."""

    uniform: tuple[StrictFloat, StrictFloat]


class LogUniform(_Strict):
    """A float whose logarithm is uniform over [log low, log high] (low > 0)."""

    log_uniform: tuple[Annotated[StrictFloat, Field(gt=0)], Annotated[StrictFloat, Field(gt=0)]]


class Choice(_Strict):
    """One of the listed values, each as likely."""

    choice: list[Any] = Field(min_length=1)


Distribution = Uniform | LogUniform | Choice


class RandomSearch(_Strict):
    """`samples` configurations, each field drawn from its distribution (seeded)."""

    samples: StrictInt = Field(ge=1, le=10_000)
    seed: StrictInt = Field(0, ge=0, le=2**63 - 1)
    space: dict[str, Distribution] = Field(min_length=1)


class SweepSpec(_Strict):
    """A sweep (module docstring). Field names are config paths, e.g. "train.lr"."""

    name: StrictStr = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")
    description: StrictStr = ""
    config: StrictStr | None = None
    set: list[StrictStr] = Field(default_factory=list)
    grid: dict[str, list[Any]] | None = None
    random: RandomSearch | None = None
    seeds: StrictStr = "0:8"
    metric: Literal["rmse_z", "return", "collisions", "J"] = "rmse_z"
    checkpoint_every: StrictInt = Field(10, ge=1, le=1_000_000)

    @model_validator(mode="after")
    def _one_search(self) -> SweepSpec:
        if (self.grid is None) == (self.random is None):
            raise ValueError("give a grid or a random search, one of them")
        for name, values in (self.grid or {}).items():
            if not values:
                raise ValueError(f"grid.{name}: an empty list of values")
        return self


@dataclass(frozen=True)
class Trial:
    """One configuration of a sweep: its swept values, resolved config, seeds and folder."""

    values: dict[str, Any]
    config: Config
    seeds: list[int]
    key: str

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
    """The spec at `path` and the folder its relative paths are taken from; bad JSON or a bad
    field is an `InputError` of one line."""
    path = Path(path)
    label = shorten(str(path))
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{label}: no such sweep spec") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{label}: cannot read ({err})") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{label}: not JSON ({err.msg}, line {err.lineno})") from None
    try:
        return SweepSpec.model_validate(data), path.parent
    except ValidationError as err:
        raise InputError(f"{label}: {format_validation_error(err)}") from None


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
    """Every trial of the spec, each config validated (an `InputError` names the trial's
    field and what is allowed); `root` resolves the spec's relative `config`."""
    from lqrl.train import parse_seeds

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
    for values in points:
        shown = ", ".join(f"{n}={_text(v)}" for n, v in values.items())
        cfg = update_config(base, _nested(values), source=f"{label}: trial {shown}")
        digest = json.dumps([cfg.model_dump(mode="json"), seeds], sort_keys=True)
        key = hashlib.sha256(digest.encode()).hexdigest()[:12]
        if key in keys:
            raise InputError(f"{label}: trial {shown} repeats another trial's config")
        keys.add(key)
        trials.append(Trial(values, cfg, seeds, key))
    return trials


def finished(folder: Path, trial: Trial) -> bool:
    """Whether `folder` holds the trial's complete population: its summary written, every
    member at train.episodes or stopped where its J or gradient was not finite."""
    summary = folder / "population.csv"
    if not summary.is_file():
        return False
    try:
        table = pd.read_csv(summary)
    except (OSError, ValueError):
        return False
    done = (table["episodes"] == trial.config.train.episodes) | (table["stop"] == "not finite")
    return sorted(table["seed"].tolist()) == sorted(trial.seeds) and bool(done.all())


def _train_trial(config: dict[str, Any], seeds: list[int], folder: str, every: int) -> None:
    """A trial as a Ray task: its population trained (resumed if begun) into `folder`."""
    import torch

    from lqrl.config import config_from_dict
    from lqrl.train import train_population

    torch.set_num_threads(1)
    cfg = config_from_dict(config)
    resume = (Path(folder) / "lqrl-run.json").is_file()
    # Ray gives the trial its CPU: the population stays in this process.
    train_population(
        cfg, seeds, folder, resume=resume, checkpoint_every=every, progress=False, workers=1
    )


LOOPBACK = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch for a single-node Ray whose servers listen on 127.0.0.1 only: set to 0 for the
local Ray (read by Ray's processes from the environment, by this one from its constants)."""


_BEFORE: dict[str, Any] = {}
"""This process's Ray switch before a local sweep set it (`_stop_ray` puts it back)."""


def _start_ray(address: str | None) -> Any:
    """Ray, started locally with this machine's CPUs on loopback (None) or joined to the
    cluster at `address`."""
    if address is None:
        _BEFORE["environ"] = os.environ.get(LOOPBACK)
        os.environ[LOOPBACK] = "0"
    import ray
    from ray._private import ray_constants

    if address is None:
        # Otherwise Ray resolves 127.0.0.1 to this host's outward address and listens on all
        # interfaces: a sweep on one machine has nothing to serve to others.
        _BEFORE["constant"] = ray_constants.ENABLE_RAY_CLUSTER
        ray_constants.ENABLE_RAY_CLUSTER = False
        ray.init(
            num_cpus=os.cpu_count() or 1,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
    else:
        try:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise InputError(f"--address {address}: cannot join the Ray cluster ({err})") from None
    return ray


def _stop_ray(ray: Any, address: str | None) -> None:
    """Shut a local Ray down and put the process's Ray switch back; a joined cluster stays."""
    if address is not None:
        return
    ray.shutdown()
    from ray._private import ray_constants

    if "constant" in _BEFORE:
        ray_constants.ENABLE_RAY_CLUSTER = _BEFORE.pop("constant")
    previous = _BEFORE.pop("environ", None)
    if previous is None:
        os.environ.pop(LOOPBACK, None)
    else:
        os.environ[LOOPBACK] = previous


def run_sweep(
    spec_path: str | Path,
    out: str | Path | None = None,
    *,
    address: str | None = None,
    report: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run the sweep of the spec at `spec_path` into `out` (default runs/sweeps/NAME): the
    trials not finished there, on Ray, then the tables and plot (module docstring).
    `address` joins an existing Ray cluster ("auto" or "ray://HOST:PORT"); None starts a
    local one and shuts it down at the end. `report` receives one line per trial event."""
    if address is not None and not re.fullmatch(r"auto|ray://[^\s:/]+:\d{1,5}", address):
        raise InputError(f"--address: expected auto or ray://HOST:PORT, got {address!r}")
    spec, root = load_spec(spec_path)
    label = shorten(str(spec_path))
    trials = plan(spec, root, label)
    out = Path(out) if out is not None else Path("runs/sweeps") / spec.name
    say = report or (lambda line: None)
    with open_run(out, "sweep", overwrite=True) as run:
        folders = {t.key: run.path / TRIALS / t.key for t in trials}
        todo = [t for t in trials if not finished(folders[t.key], t)]
        skipped = len(trials) - len(todo)
        for trial in trials:
            if trial not in todo:
                say(f"skip {trial.key} ({trial.label}): finished")
        (run.path / TRIALS).mkdir(exist_ok=True)
        # Committed before any trial runs, so an interrupted first run keeps what it trained.
        run.commit([TRIALS])
        if todo:
            ray = _start_ray(address)
            try:
                task = ray.remote(num_cpus=1, max_retries=0)(_train_trial)
                pending = {
                    task.remote(
                        t.config.model_dump(mode="json"),
                        t.seeds,
                        str(folders[t.key]),
                        spec.checkpoint_every,
                    ): t
                    for t in todo
                }
                try:
                    while pending:
                        done, _ = ray.wait(list(pending), num_returns=1)
                        trial = pending.pop(done[0])
                        try:
                            ray.get(done[0])
                        except ray.exceptions.RayTaskError as err:
                            cause = err.cause if isinstance(err.cause, InputError) else err
                            raise InputError(
                                f"trial {trial.key} ({trial.label}): {cause}"
                            ) from None
                        say(f"done {trial.key} ({trial.label})")
                except KeyboardInterrupt:
                    for ref in pending:
                        ray.cancel(ref)
                    raise
            finally:
                _stop_ray(ray, address)
        members = _members(trials, folders)
        ranked = rank(members, trials, spec.metric)
        _write(run.path, spec, members, ranked)
        run.commit(KNOWN_FILES["sweep"])
    return SweepResult(spec, trials, len(todo), skipped, members, ranked)


def _members(trials: Sequence[Trial], folders: Mapping[str, Path]) -> pd.DataFrame:
    frames = []
    for trial in trials:
        table = pd.read_csv(folders[trial.key] / "population.csv")
        table.insert(0, "trial", trial.key)
        for i, (name, value) in enumerate(trial.values.items()):
            table.insert(1 + i, name, value if not isinstance(value, list) else json.dumps(value))
        frames.append(table)
    return pd.concat(frames, ignore_index=True)


def rank(members: pd.DataFrame, trials: Sequence[Trial], metric: str) -> pd.DataFrame:
    """Per trial: its swept values, seeds and, for each of `FIGURES`, the IQM over its seeds
    with the 95% bootstrap interval (FIGURE, FIGURE_lo, FIGURE_hi); best `metric` first."""
    rows = []
    for trial in trials:
        part = members[members["trial"] == trial.key]
        row: dict[str, Any] = {"trial": trial.key, "configuration": trial.label}
        row["seeds"] = len(part)
        for figure in FIGURES:
            row |= iqm_columns(part[figure].to_numpy(dtype=float), figure)
        rows.append(row)
    table = pd.DataFrame(rows)
    return table.sort_values(
        metric, ascending=LOWER_IS_BETTER[metric], kind="stable", ignore_index=True
    )


def markdown(spec: SweepSpec, ranked: pd.DataFrame) -> str:
    """sweep.md: the ranked configurations, each figure as IQM [95% interval]."""
    lines = [f"# Sweep {spec.name}", ""]
    if spec.description:
        lines += [spec.description, ""]
    better = "lower" if LOWER_IS_BETTER[spec.metric] else "higher"
    lines.append(
        f"Seeds {spec.seeds} per configuration; interquartile mean [95% bootstrap interval] "
        f"over seeds; ranked by {spec.metric} ({better} is better)."
    )
    lines += ["", "| rank | configuration | seeds | " + " | ".join(FIGURES) + " |"]
    lines.append("|---:|---|---:|" + "---|" * len(FIGURES))
    for i, row in enumerate(ranked.to_dict("records"), start=1):
        cells = [interval_text(row[f], row[f"{f}_lo"], row[f"{f}_hi"]) for f in FIGURES]
        label = f"| {i} | {row['configuration']} | {row['seeds']} | "
        lines.append(label + " | ".join(cells) + " |")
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
    document = spec.model_dump_json(indent=2) + "\n"
    try:
        write_together(
            folder,
            {
                "sweep.csv": lambda path: path.write_text(csv, encoding="utf-8"),
                "sweep.md": lambda path: path.write_text(md, encoding="utf-8"),
                "sweep.png": lambda path: fig.savefig(path, dpi=100, format="png"),
                "sweep.json": lambda path: path.write_text(document, encoding="utf-8"),
            },
        )
    finally:
        plt.close(fig)
