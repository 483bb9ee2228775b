"""`lqrl train`'s entry points: `train` (one seed) and `train_population` (`--seeds`), around
one run-folder flow for both (`_in_folder`: resume, staged overwrite, commit).

The trainer is a pure update batched over members plus one loop around it; read it in the
order data flows through it (each module imports only those above it):

- `episodes`: every random draw of an update, keyed by (seed, episode, stream);
- `objective` and `gradients`: J (eq. 9-10) over a batch of episodes and its three estimators;
- `update`: (theta [P, n], optimiser state, the update's episodes) -> (theta, state, each
  member's figures), clipping, NaN freezing and the Adam or SGD (eq. 16) step over P at once;
- `members`: each member's bookkeeping (log, stop, folder) as data;
- `build`: what a run is built from once (checks, experiment, initial weights, the problem);
- `checkpoints`: a member's files from the batched state, and the state from its files;
- `loop`: the one loop for a single run and a population, interrupts, workers;
- `population`: `--seeds` and population.csv / population.md;
- this module: the run folder and the results.

A single run is a population of one. Each training episode draws a batch of `train.batch`
initial states from `train.init`, rolls them out together for `train.duration` s, estimates
dJ/dtheta by `train.grad` and takes one step that increases J. In a population of P members
(one per seed) every member's episodes are rows of one rollout and its numbers are those of a
single run of its seed (to float round-off). Outputs in the run folder (a member's in
DIR/seed-K/, a training run of its own), each written to a temporary name and renamed:
`agent.npy` (theta, float64), `agent.pt` (the resumable checkpoint, read with
weights_only=True), `training_log.csv` (one row per episode) and `config.json`; a population
adds population.csv and population.md. A non-finite J or gradient stops the member and keeps
its last good checkpoint; Ctrl-C leaves a checkpoint that `resume=True` continues to the same
result as an uninterrupted run. Why training stopped is a `StopReason`.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import pandas as pd

from lqrl.agents import LOG_COLUMNS
from lqrl.config import Config
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import KNOWN_FILES, RunFolder, open_run
from lqrl.policies import LearnedPolicy, QuantumPolicy
from lqrl.results import evaluate
from lqrl.train.build import check_population
from lqrl.train.lockstep import can_fork, usable_cpus
from lqrl.train.loop import OnEpisode, Run
from lqrl.train.members import StopReason
from lqrl.train.population import (
    Summary,
    member_folder,
    parse_seeds,
    population_summary,
    read_summary,
    stopped_members,
    summarised,
    write_summary,
)

__all__ = [
    "LOG_COLUMNS",
    "PopulationResult",
    "StopReason",
    "TrainResult",
    "check_population",
    "evaluate_policy",
    "member_folder",
    "parse_seeds",
    "read_summary",
    "resolve_workers",
    "train",
    "train_population",
]


@dataclass(frozen=True)
class TrainResult:
    """The trained policy, its log, the resolved config, why training stopped and, unless it
    completed, a one-line account of it."""

    policy: LearnedPolicy
    log: pd.DataFrame
    config: Config
    stop: StopReason
    note: str | None = None


@dataclass(frozen=True)
class PopulationResult:
    """`train_population`: each member's `TrainResult` in seed order, the population summary
    (one row per member, `population.SUMMARY_COLUMNS`), why the population stopped (completed
    only when every member did) and, unless it completed, a one-line account."""

    members: list[TrainResult]
    summary: pd.DataFrame
    stop: StopReason
    note: str | None = None
    markdown: str = ""
    """population.md's text: the IQM of each figure with its interval, then the members."""


def evaluate_policy(
    policy: LearnedPolicy, experiment: Experiment, device: str = "cpu"
) -> list[dict[str, Any]]:
    """`lqrl.results.evaluate` rows for the policy ("lqrl"), the LQR and the zero controller
    on the experiment's evaluation episodes and plant."""
    x0, lead = experiment.evaluation.draw(dtype=policy.dtype, device=device)
    controllers = {"lqrl": policy, "lqr": experiment.controller("lqr")}
    controllers["zero"] = experiment.controller("zero")
    return evaluate(controllers, experiment.plant, x0, lead, experiment.judges)


def resolve_workers(workers: int | None, members: int, device: str = "cpu") -> int:
    """The processes a population of `members` trains in: `workers` (>= 1), or None for one per
    usable CPU; never more than the members, and one on a GPU (whose batch is the point) or
    where the platform cannot fork."""
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1 (or auto), got {workers}")
    if device != "cpu" or not can_fork():
        return 1
    return max(1, min(usable_cpus() if workers is None else workers, members))


def train(
    cfg: Config,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    device: str = "cpu",
    progress: bool | None = None,
    on_episode: Callable[[int, dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train the configured policy for `cfg.train.episodes` episodes.

    Args:
        cfg: the resolved config (its `train` and `policy` sections drive training).
        out: the run folder for the outputs (`lqrl.files.open_run`, locked while training);
            None writes nothing.
        resume: continue the run in `out` (same config; train.episodes may grow). A run that
            has already done train.episodes returns at once, writing nothing.
        overwrite: replace the training run `out` holds, once this one completes; stopped by
            Ctrl-C, it leaves the earlier run in place.
        device: "cpu" or "cuda"; episodes are drawn on the CPU either way.
        progress: show the tqdm bar (None: when stderr is a terminal).
        on_episode: called after each episode's checkpoint with (episode, log row).
    """
    run = Run.of(cfg, device)
    hook: OnEpisode | None = None
    if on_episode is not None:

        def hook(episode: int, rows: dict[int, dict[str, Any]]) -> None:
            for row in rows.values():
                on_episode(episode, row)

    stop, note = _in_folder(
        run, out, "train", resume, overwrite, lambda commit: run.run(commit, progress, hook)
    )
    return replace(_result(run, 0), stop=stop, note=note)


def train_population(
    cfg: Config,
    seeds: Sequence[int],
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    device: str = "cpu",
    progress: bool | None = None,
    checkpoint_every: int = 10,
    on_episode: OnEpisode | None = None,
    workers: int | None = None,
) -> PopulationResult:
    """Train one member per seed of `seeds` in one batched run (module docstring).

    `out` is the population folder: member K in out/seed-K/ (a training run of its own),
    population.csv and population.md beside them. Each member's files are written every
    `checkpoint_every` episodes, when it stops and at the end; Ctrl-C writes every member's
    last complete episode, which `resume=True` continues to the same result. `on_episode` is
    called after each episode with (episode, {seed: log row}); an error it raises stops the
    run with every member's files at that episode, and is raised. `workers` processes share the
    members (`lqrl.train.loop.Run.run_sharded`; None: one per usable CPU, on the CPU and where
    the platform forks; at most one per member), with the same results as one. Other arguments
    as `train`.
    """
    seeds = list(seeds)
    if not seeds:
        raise InputError("--seeds: no seeds given")
    if len(set(seeds)) != len(seeds):
        raise InputError("--seeds: each seed once")
    if checkpoint_every < 1:
        raise InputError(f"--checkpoint-every must be >= 1, got {checkpoint_every}")
    shards = resolve_workers(workers, len(seeds), device)
    run = Run.of(cfg, device, seeds)

    def go(commit: Callable[[], None] | None) -> StopReason:
        if shards == 1:
            return run.run(commit, progress, on_episode, checkpoint_every)
        return run.run_sharded(shards, commit, progress, on_episode, checkpoint_every)

    stop, note = _in_folder(run, out, "population", resume, overwrite, go)
    results = [_result(run, k) for k in range(len(seeds))]
    summary = _summary(run)
    return PopulationResult(results, summary.table, stop, note, summary.markdown)


Kind = Literal["train", "population"]
_NOUNS = {"train": "run", "population": "population"}


def _in_folder(
    run: Run,
    out: str | Path | None,
    kind: Kind,
    resume: bool,
    overwrite: bool,
    go: Callable[[Callable[[], None] | None], StopReason],
) -> tuple[StopReason, str | None]:
    """Train `run` by `go(commit)` in the run folder `out` of `kind` (None: nothing written):
    resumed, staged over the run it holds (`overwrite`; an interrupted one leaves that run) or
    committed once its first files are on disk. Returns why it stopped and the note."""
    if out is None:
        if resume:
            raise InputError("--resume needs --out, the run directory to continue")
        return _settled(run, go(None), None, kind)
    with open_run(out, kind, overwrite=overwrite, resume=resume) as folder:
        if resume:
            _resume(run, folder, kind)
            if run.start == run.setup.cfg.train.episodes:
                return StopReason.ALREADY_DONE, _already_done(run, folder.path, kind)
        if folder.found == kind and not resume:
            with folder.staged() as stage:
                _place(run, stage.path, kind)
                stop = go(None)
                _commit_members(run, kind)
                settled = _settled(run, stop, stage.path, kind)
                if stop is StopReason.INTERRUPTED:
                    stage.discard()
                    return stop, f"interrupted; {out} still holds the {_NOUNS[kind]} it held before"
            return settled
        _place(run, folder.path, kind)

        def commit() -> None:
            _commit_members(run, kind)
            if not folder.committed:
                folder.commit(_entries(run, kind))

        return _settled(run, go(commit), folder.path, kind)


def _entries(run: Run, kind: Kind) -> list[str]:
    """What a committed folder of `kind` holds."""
    if kind == "train":
        return list(KNOWN_FILES["train"])
    return [*(member_folder(m.seed) for m in run.members), *KNOWN_FILES["population"]]


def _place(run: Run, base: Path, kind: Kind) -> None:
    """Each member's folder under `base`: `base` itself for a single run."""
    for member in run.members:
        member.folder = base if kind == "train" else base / member_folder(member.seed)


def _resume(run: Run, folder: RunFolder, kind: Kind) -> None:
    """Resume the run from the folder's checkpoints (a population's own seeds only)."""
    if kind == "train":
        run.resume([folder.path / "agent.pt"])
        return
    entries = [member_folder(m.seed) for m in run.members]
    held = sorted(e for e in folder.previous if e.startswith("seed-"))
    if held != sorted(entries):
        raise InputError(
            f"--out {folder.path}: --resume continues the population's own seeds "
            f"({_seed_list(held)}); --seeds asked for {_seed_list(entries)}"
        )
    run.resume([folder.path / e / "agent.pt" for e in entries], stopped_members(folder.path))


def _already_done(run: Run, base: Path, kind: Kind) -> str:
    """The note of a resumed run that is complete; a population stopped after its last
    episode but before its summary gets its summary."""
    if kind == "train":
        return f"the run is complete ({run.start} episodes); nothing to resume"
    summary = _summary(run)
    if summarised(base, summary.table):
        return f"the population is complete ({run.start} episodes); nothing to resume"
    write_summary(summary, base)
    return f"the population is complete ({run.start} episodes); wrote its summary"


def _settled(
    run: Run, stop: StopReason, base: Path | None, kind: Kind
) -> tuple[StopReason, str | None]:
    """Why the run stopped and its note; a population's summary into `base` unless it was
    interrupted (None: not written)."""
    members = run.members
    note = None
    if stop is StopReason.INTERRUPTED:
        note = f"interrupted after episode {max(m.done for m in members)}; continue with --resume"
    elif stop is StopReason.NOT_FINITE and kind == "train":
        note = members[0].note
    elif stop is StopReason.NOT_FINITE:
        stopped = [m.seed for m in members if m.stop is StopReason.NOT_FINITE]
        note = (
            f"{len(stopped)} of {len(members)} members stopped on a non-finite J or gradient "
            f"(seeds {', '.join(map(str, stopped))}); each keeps its last good checkpoint"
        )
    if kind == "population" and base is not None and stop is not StopReason.INTERRUPTED:
        write_summary(_summary(run), base)
    return stop, note


def _summary(run: Run) -> Summary:
    """The population's summary, evaluated once when its run has settled."""
    if run.summary is None:
        run.summary = population_summary(run)
    return run.summary


def _seed_list(entries: Sequence[str]) -> str:
    return ", ".join(e.removeprefix("seed-") for e in entries) or "none"


def _commit_members(run: Run, kind: Kind) -> None:
    """Each member folder of a population a training run of its own (its manifest), so that
    `lqrl train --resume`, `simulate` and `compare` take it as one."""
    if kind == "train":
        return
    for member in run.members:
        if member.folder is not None and not (member.folder / "lqrl-run.json").exists():
            RunFolder(member.folder, "train", None, []).commit(KNOWN_FILES["train"])


def _result(run: Run, k: int) -> TrainResult:
    """Member k's result: its policy (a single run's is the run's template), log and stop."""
    member, policy = run.members[k], run.setup.policy
    if len(run.members) > 1:
        policy = copy.deepcopy(policy)
        if isinstance(policy, QuantumPolicy):
            policy.vqc.shots = None
    policy.set_theta(run.params.theta[k])
    log = pd.DataFrame(member.rows, columns=list(LOG_COLUMNS))
    return TrainResult(policy, log, member.cfg, member.stop or StopReason.COMPLETED, member.note)
