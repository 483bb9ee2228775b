from __future__ import annotations

import math
import multiprocessing
import signal
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from lqrl.agents import check_same_plant, load_agent
from lqrl.config import Config, LyapunovConfig, MismatchRanges, update_config
from lqrl.control import VehicleLQRController
from lqrl.control.base import MemorylessController
from lqrl.envs import Controller, rollout
from lqrl.envs.vehicle import Actuator
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import atomic_path, open_run
from lqrl.limits import check_rollout
from lqrl.policies import LearnedPolicy, MLPPolicy
from lqrl.results import frame, markdown, measure, plot_comparison
from lqrl.results.statistics import interval_text, iqm_interval
from lqrl.train.lockstep import can_fork, usable_cpus
from lqrl.verify.margins import linearise, margins
from lqrl.verify.string import ROUND_OFF, peak

__all__ = [
    "COLUMNS",
    "HUMAN",
    "OUTPUTS",
    "PLOT_KEYS",
    "Contender",
    "classical_contenders",
    "compare",
    "designed_on",
    "expand_agents",
    "human_follower_row",
    "load_contenders",
    "parse_scenarios",
    "scenario_config",
    "write_comparison",
    "write_outputs",
]

METRICS = (
    "episodes",
    "rmse_z",
    "mean_abs_u",
    "min_gap",
    "collisions",
    "return",
    "decrease_paper",
    "decrease_certified",
    "jerk_rms",
    "shield_share",
    "emergency_share",
    "shield_peak_decel",
    "shield_jerk",
)
"""The metrics of each row (`lqrl.results.METRICS`): episodes and, pooled over them, the rest."""

COLUMNS = (
    "scenario",
    *METRICS[:1],
    "controller",
    "designed_on",
    *METRICS[1:],
    "verified_rho",
    "delay_margin",
    "lag_margin",
    "string_stable",
)
"""The comparison's columns, in order (`lqrl.results.tables.column`)."""

PLOT_KEYS = ("rmse_z", "return", "collisions", "min_gap", "decrease_certified")
"""The metrics drawn in comparison.png, one panel each."""

HUMAN = "human (NGSIM follower)"
"""The label of the recorded human follower's row."""


@dataclass(frozen=True)
class Contender:
    """A labelled controller. `lyapunov` is the config section its shield is built on (None:
    the base config's); `dtype` the floating type it runs in; `trained` the config an agent
    was trained with (None for the classical rows), whose plant and reward must be the base's."""

    label: str
    controller: Controller
    lyapunov: LyapunovConfig | None = None
    dtype: torch.dtype = torch.float64
    trained: Config | None = None


def _check_same_plant(contender: Contender, cfg: Config) -> None:
    trained = contender.trained
    if trained is None:
        return
    check_same_plant(contender.label, trained, cfg, "compare")
    if trained.reward != cfg.reward:
        raise InputError(
            f"{contender.label}: trained with another reward ({trained.reward}); compare "
            "agents under the reward they were trained for (--config)"
        )


def classical_contenders(experiment: Experiment) -> list[Contender]:
    """Zero, PID, CTH and LQR with the experiment's gains."""
    names = {"zero": "zero", "pid": "PID", "cth": "CTH", "lqr": "LQR"}
    return [Contender(names[key], ctl) for key, ctl in experiment.controllers().items()]


def _agents_inside(folder: Path) -> list[str]:
    """Run folders up to two levels below `folder` that hold an agent (agent.pt or a baseline
    run), for the hint of a folder that is not an agent itself."""
    found = []
    for depth in ("*", "*/*"):
        for child in sorted(folder.glob(depth)):
            if child.is_dir() and any((child / n).is_file() for n in ("agent.pt", "baseline.json")):
                found.append(str(child))
    return found


def _check_agent_path(given: str | Path) -> None:
    """Refuse, in one line, a --agent that names no agent: missing, theta alone (agent.npy),
    or a folder lqrl wrote that holds none itself (naming the agents inside, if any)."""
    path = Path(given)
    if not path.exists():
        raise InputError(f"--agent {given}: no such run folder or agent.pt")
    if path.is_file():
        if path.suffix == ".npy":
            raise InputError(
                f"--agent {given}: theta alone, without the config that rebuilds its policy; "
                f"give its run folder ({path.parent}) or agent.pt"
            )
        return
    # exists, not is_file: a FIFO or device named agent.pt is the reader's to refuse.
    if any((path / n).exists() for n in ("agent.pt", "baseline.json", "population.csv")):
        return
    inside = _agents_inside(path)
    if inside:
        shown = ", ".join(inside[:4]) + (f" and {len(inside) - 4} more" if len(inside) > 4 else "")
        raise InputError(f"--agent {given}: holds no agent itself; its agents: {shown}")
    raise InputError(
        f"--agent {given}: holds no agent (an agent.pt, a `lqrl baseline` run or a population "
        "of `lqrl train --seeds`)"
    )


def expand_agents(paths: Iterable[str | Path]) -> list[str | Path]:
    """The agents that --agent values name: an agent.pt, a run folder of `lqrl train` or
    `lqrl baseline`, or a population folder (`lqrl train --seeds`), which stands for its
    members' run folders in seed order, so that they form one seed group: the `seed-K` entries
    its manifest names (`lqrl.files.read_manifest`; anything else in the folder is not a
    member). Anything else (missing, theta alone, a folder without an agent) and the same run
    given twice (itself or through its population) is refused in one line before anything
    runs."""
    from lqrl.files import MANIFEST, MEMBER, read_manifest

    out: list[str | Path] = []
    for given in paths:
        _check_agent_path(given)
        path = Path(given)
        if path.is_dir() and (path / "population.csv").is_file():
            try:
                entries = read_manifest(path).entries if (path / MANIFEST).exists() else []
            except InputError as err:
                raise InputError(f"--agent {given}: {err}") from None
            members = [path / e for e in entries if MEMBER.fullmatch(e)]
            members = [m for m in members if (m / "agent.pt").is_file()]
            if not members:
                raise InputError(f"--agent {given}: a population folder without members")
            out += sorted(members, key=lambda m: int(m.name.removeprefix("seed-")))
        else:
            out.append(given)
    seen: dict[Path, str | Path] = {}
    for given in out:
        run = Path(given).parent if Path(given).is_file() else Path(given)
        if run.resolve() in seen:
            raise InputError(
                f"--agent: {given} is given twice (as {seen[run.resolve()]}); each agent once"
            )
        seen[run.resolve()] = given
    return out


def load_contenders(paths: Iterable[str | Path]) -> list[Contender]:
    """The agents in run directories (or their agent.pt; a population folder stands for its
    members), labelled from their checkpoint:
    policy kind, Lyapunov candidate, gradient method and the run's directory name (its full
    path where two names clash); a `lqrl baseline` run as "SAC (SB3, no Lyapunov) (name)".
    Ordered SB3 baselines first, then the MLP, quantum with the paper's V, quantum with the
    certified V; the order given within each. A missing or foreign checkpoint is an
    `InputError`."""
    loaded: list[tuple[Path, Any, Config, str | None]] = []
    for given in expand_agents(paths):
        path = Path(given)
        run = path if path.is_dir() else path.parent
        if (run / "baseline.json").exists() and path.suffix != ".pt":
            from lqrl.baselines import load_baseline

            baseline, meta, cfg = load_baseline(path)
            loaded.append((run, baseline, cfg, str(meta["algo"])))
        else:
            policy, cfg = load_agent(path)
            loaded.append((run, policy, cfg, None))
    names = [run.resolve().name or str(run) for run, _, _, _ in loaded]
    contenders = []
    for (run, policy, cfg, algo), name in zip(loaded, names, strict=True):
        source = str(run) if names.count(name) > 1 else name
        if algo is not None:
            label = f"{algo.upper()} (SB3, no Lyapunov) ({source})"
        else:
            kind = "classical MLP" if isinstance(policy, MLPPolicy) else "LQRL quantum"
            label = f"{kind}, {cfg.lyapunov.candidate} V, {cfg.train.grad} ({source})"
        contenders.append(
            Contender(label, policy, lyapunov=cfg.lyapunov, dtype=policy.dtype, trained=cfg)
        )

    def rank(item: Contender) -> int:
        if isinstance(item.controller, MLPPolicy):
            return 1
        if not isinstance(item.controller, LearnedPolicy):
            return 0
        assert item.lyapunov is not None
        return 2 if item.lyapunov.candidate == "paper" else 3

    return sorted(contenders, key=rank)


def parse_scenarios(text: str) -> list[str]:
    """'paper,hard-brake,ngsim' -> the names, stripped, in order, without repeats."""
    names = list(dict.fromkeys(part.strip() for part in text.split(",") if part.strip()))
    if not names:
        raise InputError(f"--scenario {text!r}: expected a comma-separated list of scenarios")
    return names


def scenario_config(cfg: Config, name: str, duration: float | None = None) -> Config:
    """`cfg` with the scenario `name` (and the plant's duration, if given, for synthetic ones),
    validated; an unknown scenario or bad profile is an `InputError` naming it."""
    changes: dict[str, Any] = {"scenario": {"name": name, "profile": None}}
    if duration is not None:
        changes["plant"] = {"duration": duration}
    scenario_cfg = update_config(cfg, changes, source=f"--scenario {name}")
    try:
        Experiment(scenario_cfg)
    except InputError as err:
        raise InputError(f"--scenario {name}: {err}") from None
    return scenario_cfg


def _follower_pairs() -> pd.DataFrame:
    path = resources.files("lqrl") / "data" / "ngsim_i80" / "ngsim_i80_follower_pairs.csv"
    with resources.as_file(path) as file:
        return pd.read_csv(file, dtype={"profile_id": str})


def human_follower_row(scenario: str) -> dict[str, Any] | None:
    """The recorded human follower of an NGSIM scenario (`ngsim`: all eleven pooled,
    `ngsim:<id>`: that profile), from the vendored follower pairs; None for other scenarios.

    min_gap [m]: the smallest recorded gap; mean_abs_u [m/s^2]: mean |a_f| with a_f the
    forward difference of the follower's speed v_f; jerk_rms [m/s^3]: RMS of a_f's
    difference quotient. Differences never cross from one profile to the next. The other
    columns (spacing error, return, decrease) have no recorded counterpart.
    """
    if scenario == "ngsim":
        wanted = None
    elif scenario.startswith("ngsim:"):
        wanted = scenario.removeprefix("ngsim:")
    else:
        return None
    pairs = _follower_pairs()
    if wanted is not None:
        pairs = pairs[pairs["profile_id"] == wanted]
        if pairs.empty:
            raise InputError(f"no recorded follower for NGSIM profile {wanted!r}")
    accel, jerk = [], []
    for _, one in pairs.groupby("profile_id", sort=False):
        t, v_f = one["t"].to_numpy(np.float64), one["v_f"].to_numpy(np.float64)
        a_f = np.diff(v_f) / np.diff(t)
        accel.append(a_f)
        jerk.append(np.diff(a_f) / np.diff(t[1:]))
    return {
        "scenario": scenario,
        "controller": HUMAN,
        "episodes": len(accel),
        "mean_abs_u": float(np.mean(np.abs(np.concatenate(accel)))),
        "min_gap": float(pairs["gap"].min()),
        "jerk_rms": float(np.sqrt(np.mean(np.concatenate(jerk) ** 2))),
    }


def _batch(experiment: Experiment, episodes: int | None) -> int | None:
    """Episodes to run: a recording runs each profile once (None); a synthetic scenario that
    draws nothing per episode (paper, stop-and-go) from a fixed initial state runs once; one
    that draws runs `episodes`, by default its section's number."""
    evaluation = experiment.evaluation
    if evaluation.scenario.recorded:
        return None
    if not (evaluation.scenario.draws or evaluation.init.ranges is not None):
        return 1
    return episodes or evaluation.scenario.episodes or 8


def compare(
    contenders: Sequence[Contender],
    scenarios: Sequence[str],
    cfg: Config,
    *,
    shield: str = "both",
    episodes: int | None = None,
    duration: float | None = None,
    progress: bool | None = None,
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """One row per (scenario, contender, shield setting), plus the human follower's on NGSIM
    scenarios; keys as `COLUMNS`, and `contender` (the controller's label without the shield)
    and `shielded` (bool), by which comparison.png puts both settings on one line.

    `cfg` gives the plant, reward and scenario settings (its classical rows' Lyapunov section);
    `shield` is "off", "on" or "both" (unshielded, then shielded); `episodes` seeded episodes
    per synthetic scenario that draws any (`_batch`; default: the scenario section's `episodes`;
    recorded ones run each profile once);
    `duration` [s] replaces the synthetic scenarios' length. Every scenario is checked before
    any rollout runs.
    `progress` shows a tqdm bar on stderr (None: when stderr is a terminal) over every task:
    each certificate, each contender's margins and each rollout.
    `workers` forked processes share the tasks (None: one per usable CPU; 1: all here); each
    task computes what it would here, so the rows do not depend on it.
    """
    if shield not in ("off", "on", "both"):
        raise InputError(f"shield must be 'off', 'on' or 'both', got {shield!r}")
    settings = {"off": (False,), "on": (True,), "both": (False, True)}[shield]
    for contender in contenders:
        _check_same_plant(contender, cfg)
    configs = {name: scenario_config(cfg, name, duration) for name in scenarios}
    experiment = Experiment(cfg)
    # Every scenario drawn and its rollout sized before the bar starts, so a refusal is one line.
    drawn = {}
    for name, scenario_cfg in configs.items():
        base = Experiment(scenario_cfg)
        x0, lead = base.evaluation.draw(_batch(base, episodes), dtype=torch.float64)
        check_rollout(x0.shape[0], lead.steps, False)
        drawn[name] = base, x0, lead
    tasks: dict[Hashable, tuple[float, Callable[[], Any]]] = {}
    for contender in contenders:
        for on in settings:
            tasks["rho", contender.label, on] = (
                _CERTIFICATE_COST,
                partial(_certificate, contender, experiment, on),
            )
        tasks["margins", contender.label] = (
            _CERTIFICATE_COST,
            partial(_contender_margins, contender, experiment),
        )
    for name, (base, x0, lead) in drawn.items():
        for contender in contenders:
            for on in settings:
                cost = lead.steps * (_SHIELD_COST if on else 1.0)
                run = partial(_row, name, configs[name], base, x0, lead, contender, on)
                tasks["row", name, contender.label, on] = (cost, run)
    bar = tqdm(
        total=len(tasks),
        desc="compare",
        unit="task",
        disable=None if progress is None else not progress,
    )
    with bar:
        done = _run_tasks(tasks, workers, bar)
    rows: list[dict[str, Any]] = []
    for name, scenario_cfg in configs.items():
        for contender in contenders:
            for on in settings:
                rows.append(
                    {
                        **done["row", name, contender.label, on],
                        "verified_rho": done["rho", contender.label, on],
                        **done["margins", contender.label],
                    }
                )
        human = human_follower_row(scenario_cfg.scenario.name)
        if human is not None:
            rows.append({**human, "scenario": name})
    return rows


_CERTIFICATE_COST = 1e9
"""A certificate's or a contender's margins' cost in `_run_tasks`'s order: more than any
rollout's, so they start first."""

_SHIELD_COST = 1.6
"""A shielded rollout's cost per step against an unshielded one's (measured: a step's cost
hardly depends on the episodes in it at compare's batches)."""


def _row(
    name: str,
    scenario_cfg: Config,
    base: Experiment,
    x0: torch.Tensor,
    lead: Any,
    contender: Contender,
    on: bool,
) -> dict[str, Any]:
    """The rollout of one contender on one scenario, without or with the shield, measured:
    the row's scenario, label and metrics."""
    own = base
    if contender.lyapunov is not None:
        section = {"lyapunov": contender.lyapunov.model_dump()}
        own = Experiment(update_config(scenario_cfg, section))
    controller = base.executed(contender.controller)
    with torch.no_grad():
        traj = rollout(controller, own.plant_with(on), x0.to(contender.dtype), lead)
    contender_name = contender.label
    if controller is not contender.controller and base.execution_text:
        contender_name += f" [{base.execution_text}]"
    label = contender_name
    if on:
        label += f" + shield ({own.config.lyapunov.candidate} V)"
    # Judged under the scenario's own candidates, the same for every row.
    return {
        "scenario": name,
        "controller": label,
        "contender": contender_name,
        "shielded": on,
        **measure(traj, METRICS, base.judges),
    }


_TASKS: list[Callable[[], Any]] = []
"""The tasks of the `_run_tasks` call under way, which its forked workers inherit."""


def _run_tasks(
    tasks: Mapping[Hashable, tuple[float, Callable[[], Any]]], workers: int | None, bar: tqdm
) -> dict[Hashable, Any]:
    """Each task's result by its key, the bar advanced as each ends. The tasks run costliest
    first (their (cost, task) pairs) on `workers` forked processes (None: the usable CPUs),
    each taking the next as it ends one; here, in order, where one worker is all there is."""
    keys = sorted(tasks, key=lambda key: -tasks[key][0])
    count = min(len(keys), usable_cpus() if workers is None else workers)
    out: dict[Hashable, Any] = {}
    if count <= 1 or not can_fork():
        for key in keys:
            out[key] = tasks[key][1]()
            bar.update()
        return out
    _TASKS[:] = [tasks[key][1] for key in keys]
    try:
        context = multiprocessing.get_context("fork")
        with context.Pool(count, initializer=_worker_start, maxtasksperchild=None) as pool:
            for index, result in pool.imap_unordered(_run_task, range(len(keys))):
                out[keys[index]] = result
                bar.update()
    finally:
        _TASKS.clear()
    return out


def _worker_start() -> None:
    """A worker leaves Ctrl-C and SIGTERM to the caller, which ends the pool, and computes on
    one intra-op thread."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    torch.set_num_threads(1)


def _run_task(index: int) -> tuple[int, Any]:
    return index, _TASKS[index]()


def _certificate(contender: Contender, experiment: Experiment, on: bool) -> float | None:
    """A memoryless contender's verified rho (`Experiment.certify`: the continuous condition at
    a_l = 0 on the default box, with the shield where `on`), 0.0 where nothing outside the
    core is verified; None for a controller with memory (PID), for a circuit run under noise
    or shots (the certificate is of the exact circuit's expectation), and behind the robust
    shield (not a closed loop of (z, v_r, v_e) alone). On a plant with an actuator model the
    certificate is the augmented one, which the augmented model's LQR (memory: the actuator's
    state) has too."""
    controller = experiment.executed(contender.controller)
    vqc = getattr(controller, "vqc", None)
    device_like = vqc is not None and (vqc.noise is not None or vqc.sampled)
    uncovered = on and (experiment.shield.robust or not experiment.actuator.ideal)
    vehicle = isinstance(controller, VehicleLQRController)
    memoryless = isinstance(controller, MemorylessController)
    if device_like or uncovered or not (memoryless or vehicle):
        return None
    rho = experiment.certify(controller, shield=on, kinds=("continuous",))["continuous"]
    return rho.rho if rho.rho > rho.core else 0.0


def designed_on(actuator: Actuator, mismatch: MismatchRanges | None = None) -> str:
    """The model a controller was designed or trained on, in words: "ideal" for the paper's
    plant, else its lag and delay (and the ranges drawn, for domain randomisation)."""
    text = "ideal" if actuator.ideal else f"tau {actuator.tau:g} s, delay {actuator.delay:g} s"
    if mismatch is not None:
        ranges = [
            f"{name} {bounds[0]:g}-{bounds[1]:g}"
            for name, bounds in mismatch.model_dump().items()
            if bounds is not None
        ]
        text += f" (drawn: {', '.join(ranges)})"
    return text


def _contender_margins(contender: Contender, experiment: Experiment) -> dict[str, Any]:
    """The contender's "designed_on", its delay and lag margins on the experiment's plant
    (`lqrl.verify.margins`, beyond the plant's own; inf where the loop keeps its stability
    over the whole scan, to `DELAY_LIMIT`) and whether a string of it is string-stable there
    ("yes" or "no": sup |Gamma| <= 1, `lqrl.verify.string`); None where the controller cannot
    be linearised, an SB3 network evaluated without autograd."""
    plant = experiment.plant_with(False)
    if contender.trained is not None:
        trained = Experiment(contender.trained)
        model = "trained: " + designed_on(trained.actuator, contender.trained.train.mismatch)
    elif isinstance(contender.controller, VehicleLQRController):
        model = designed_on(contender.controller.lqr.actuator)
    else:
        model = "ideal"
    try:
        found = margins(contender.controller, plant.dynamics, plant.dt, plant.actuator)
        delay = math.inf if found.delay_margin is None else found.delay_margin
        lag = math.inf if found.lag_margin is None else found.lag_margin
        loop = linearise(contender.controller, found.v_e)
        top, _ = peak(loop, plant.dynamics, plant.dt, plant.actuator)
        string = "yes" if top <= 1.0 + ROUND_OFF else "no"
    except RuntimeError:
        delay = lag = string = None
    return {
        "designed_on": model,
        "delay_margin": delay,
        "lag_margin": lag,
        "string_stable": string,
    }


OUTPUTS = {kind: f"comparison.{kind}" for kind in ("md", "csv", "png")}
"""The files of a comparison, by kind."""

SEED_OUTPUTS = {kind: f"comparison_seeds.{kind}" for kind in ("md", "csv")}
"""The files of the statistics over seeds, written where agents differ only by their seed."""

SEED_FIGURES = ("rmse_z", "return", "collisions", "decrease_certified")
"""The figures reported over seeds."""


def seed_groups(contenders: Sequence[Contender]) -> dict[str, list[str]]:
    """Learned agents whose training configs differ only in train.seed, two or more: a group
    label ("LQRL quantum, certified V, autograd (10 seeds)") -> its members' labels."""
    groups: dict[str, list[Contender]] = {}
    for contender in contenders:
        if contender.trained is None or not isinstance(contender.controller, LearnedPolicy):
            continue
        key = update_config(contender.trained, {"train": {"seed": 0}}).model_dump_json()
        groups.setdefault(key, []).append(contender)
    out: dict[str, list[str]] = {}
    for members in groups.values():
        if len(members) > 1:
            stem = members[0].label.rsplit(" (", 1)[0]
            out[f"{stem} ({len(members)} seeds)"] = [m.label for m in members]
    return out


def seed_statistics(
    rows: Sequence[Mapping[str, Any]], groups: Mapping[str, Sequence[str]]
) -> list[dict[str, Any]]:
    """Per group, scenario and row variant (shielded, executed under noise or shots): the IQM
    of each of `SEED_FIGURES` over the members and its 95% bootstrap interval
    (`lqrl.results.statistics`). Keys: scenario, controller, seeds, then FIGURE, FIGURE_lo,
    FIGURE_hi for each figure."""
    out = []
    for label, members in groups.items():
        cells: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
        for row in rows:
            member = next((m for m in members if str(row["controller"]).startswith(m)), None)
            if member is not None:
                variant = str(row["controller"])[len(member) :]
                cells.setdefault((row["scenario"], variant), []).append(row)
        for (scenario, variant), found in cells.items():
            entry: dict[str, Any] = {
                "scenario": scenario,
                "controller": label + variant,
                "seeds": len(found),
            }
            for key in SEED_FIGURES:
                centre, low, high = iqm_interval([float(r[key]) for r in found])
                entry |= {key: centre, f"{key}_lo": low, f"{key}_hi": high}
            out.append(entry)
    return out


def seed_markdown(stats_rows: Sequence[Mapping[str, Any]]) -> str:
    """The statistics over seeds as a Markdown table: IQM [95% interval] per figure."""
    titles = {
        "rmse_z": "RMSE_z [m]",
        "return": "return",
        "collisions": "collisions",
        "decrease_certified": "decrease (certified V)",
    }
    head = "| scenario | controller | seeds | " + " | ".join(
        f"{titles[k]}: IQM [95% CI]" for k in SEED_FIGURES
    )
    lines = [head + " |", "|---|---|---:|" + "---:|" * len(SEED_FIGURES)]
    for row in stats_rows:
        cells = []
        for key in SEED_FIGURES:
            fmt = "{:.1%}" if key == "decrease_certified" else "{:.4g}"
            cells.append(interval_text(row[key], row[f"{key}_lo"], row[f"{key}_hi"], fmt))
        lines.append(
            f"| {row['scenario']} | {row['controller']} | {row['seeds']} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines)


def write_comparison(
    rows: Sequence[Mapping[str, Any]],
    folder: str | Path,
    seed_rows: Sequence[Mapping[str, Any]] = (),
    groups: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, Path]:
    """Write `OUTPUTS` (the Markdown table, the CSV and the chart) into `folder`, each
    atomically, and `SEED_OUTPUTS` where there are `seed_rows` (`seed_statistics`); returns
    their paths by kind ("seeds_md", "seeds_csv" for the latter). The chart draws each seed
    group of `groups` (`seed_groups`) as one line, its IQM and 95% interval."""
    folder = Path(folder)
    paths = {kind: folder / name for kind, name in OUTPUTS.items()}
    with atomic_path(paths["md"]) as tmp:
        tmp.write_text(markdown(rows, COLUMNS) + "\n", encoding="utf-8")
    with atomic_path(paths["csv"]) as tmp:
        frame(rows, COLUMNS).to_csv(tmp, index=False)
    plot_comparison(rows, paths["png"], PLOT_KEYS, groups=groups)
    if seed_rows:
        paths |= {f"seeds_{kind}": folder / name for kind, name in SEED_OUTPUTS.items()}
        with atomic_path(paths["seeds_md"]) as tmp:
            tmp.write_text(seed_markdown(seed_rows) + "\n", encoding="utf-8")
        with atomic_path(paths["seeds_csv"]) as tmp:
            pd.DataFrame(list(seed_rows)).to_csv(tmp, index=False)
    return paths


def write_outputs(
    rows: Sequence[Mapping[str, Any]], out: str | Path, *, overwrite: bool = False
) -> dict[str, Path]:
    """The comparison as a run folder `out` (`lqrl.files.open_run`): all files or none, an
    earlier comparison replaced only with `overwrite`. Returns the paths by kind."""
    with open_run(out, "compare", overwrite=overwrite) as run, run.staged() as stage:
        write_comparison(rows, stage.path)
    return {kind: Path(out) / name for kind, name in OUTPUTS.items()}
