"""The trainer behind `lqrl train` (section III-F): one gradient step of J (eq. 10) per episode.

Each training episode draws a batch of `train.batch` initial states from `train.init` (one
seeded torch.Generator per run, also used for the policy's initial weights and SPSA's
directions), rolls them out together for `train.duration` s, estimates dJ/dtheta by
`train.grad` and takes one Adam or SGD (eq. 16) step that increases J, the gradient's norm
clipped to `train.clip`.

Outputs in the run directory, each written to a temporary name and renamed (`lqrl.agents`):
`agent.npy` (theta, float64), `agent.pt` (the resumable checkpoint: theta, optimiser state,
generator state, resolved config, seed, gradient method, package version, git commit, the log so
far; read with weights_only=True), `training_log.csv` (one row per episode) and `config.json`
(the resolved config). A checkpoint is written after every episode, so the files on disk are
always those of the last complete one: a non-finite J or gradient stops training and leaves them
as they are, Ctrl-C leaves a checkpoint that `resume=True` continues to the same result as an
uninterrupted run. Why training stopped is a `StopReason`.

A population (`train_population`, `lqrl train --seeds 0:64`) trains P independent members, one
per seed, in ONE batched run: theta is [P, n], every member has its own generator (initial
weights, episodes, SPSA directions), region states, optimiser state, gradient clipping and NaN
stop, and their episodes are rows of one rollout (`lqrl.train.gradients.row_gradients`). Member K
writes DIR/seed-K/ as a single run of train.seed = K would (resumable on its own), DIR holds
population.csv and population.md (each member's figures, the interquartile mean and its
bootstrap interval over members). A single run is a population of one. The members may be
shared out over worker processes that step together (`_Training.run_sharded`,
`lqrl.train.lockstep`; one per usable CPU by default), with the same bytes as one.
"""

from __future__ import annotations

import copy
import math
import subprocess
import time
from collections.abc import Callable, Hashable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from enum import Enum
from functools import partial
from itertools import pairwise
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from torch import Tensor
from tqdm import tqdm

from lqrl import __version__
from lqrl.agents import (
    CHECKPOINT_FORMAT,
    DTYPES,
    LOG_COLUMNS,
    Checkpoint,
    checkpoint_files,
    load_checkpoint,
    policy_from_checkpoint,
)
from lqrl.config import Config, GradMethod, update_config
from lqrl.envs import rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import KNOWN_FILES, RunFolder, open_run, write_together
from lqrl.limits import MAX_SEEDS, check_rollout
from lqrl.policies import LearnedPolicy, QuantumPolicy, RowBatched
from lqrl.quantum import DiffMethod
from lqrl.quantum.shots import Shots
from lqrl.results import evaluate, measure
from lqrl.results.statistics import interval_text, iqm_columns
from lqrl.train.gradients import row_gradients
from lqrl.train.lockstep import Step, can_fork, run_in_lockstep, usable_cpus
from lqrl.train.objective import Objective, RegionPenalty
from lqrl.train.string_term import string_penalty

__all__ = [
    "LOG_COLUMNS",
    "PopulationResult",
    "StopReason",
    "TrainResult",
    "evaluate_policy",
    "member_folder",
    "parse_seeds",
    "resolve_workers",
    "train",
    "train_population",
]

_MEASURED = ("return", "L_stab", "violation_share", "rmse_z")


class StopReason(Enum):
    """Why `train` returned."""

    COMPLETED = "completed"
    """Every configured episode ran."""
    INTERRUPTED = "interrupted"
    """Ctrl-C: the files hold the last complete episode; `--resume` continues."""
    NOT_FINITE = "not finite"
    """J or its gradient was NaN or Inf: the files hold the last good episode."""
    ALREADY_DONE = "already done"
    """`resume` found the run complete: nothing was trained or written."""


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
    (one row per member, `SUMMARY_COLUMNS`), why the population stopped (`StopReason`:
    completed only when every member did) and, unless it completed, a one-line account."""

    members: list[TrainResult]
    summary: pd.DataFrame
    stop: StopReason
    note: str | None = None


SUMMARY_COLUMNS = (
    "seed",
    "episodes",
    "stop",
    "J",
    "rmse_z",
    "return",
    "collisions",
    "lqr_return",
)
"""population.csv: per member, its episodes done and why it stopped, its last training J and,
on the evaluation episodes (plant.init, scenario), RMSE_z [m], return and collisions beside
the LQR's return."""


def parse_seeds(text: str) -> list[int]:
    """The seeds of `--seeds`: "A:B" (A, A+1, ..., B-1) or a comma list "K,L,...", each in
    [0, 2^63 - 1], distinct, at most `MAX_SEEDS`; anything else is an `InputError`."""
    allowed = '"A:B" (seeds A to B-1) or "K,L,..." of integers >= 0'
    try:
        if ":" in text:
            low, high = (int(part) for part in text.split(":"))
            seeds = list(range(low, high)) if high - low <= MAX_SEEDS else []
            if high - low > MAX_SEEDS:
                raise InputError(f"--seeds {text}: at most {MAX_SEEDS} seeds")
        else:
            seeds = [int(part) for part in text.split(",")]
    except ValueError:
        raise InputError(f"--seeds: expected {allowed}, got {text!r}") from None
    if not seeds:
        raise InputError(f"--seeds {text}: no seeds (A:B needs B > A)")
    if len(seeds) > MAX_SEEDS:
        raise InputError(f"--seeds: at most {MAX_SEEDS} seeds, got {len(seeds)}")
    if min(seeds) < 0 or max(seeds) > 2**63 - 1:
        raise InputError(f"--seeds {text}: seeds lie in [0, 2^63 - 1]")
    if len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds {text}: each seed once")
    return seeds


def member_folder(seed: int) -> str:
    """The folder of a population's member of seed `seed`: "seed-K"."""
    return f"seed-{seed}"


def evaluate_policy(
    policy: LearnedPolicy, experiment: Experiment, device: str = "cpu"
) -> list[dict[str, Any]]:
    """`lqrl.results.evaluate` rows for the policy ("lqrl"), the LQR and the zero controller
    on the experiment's evaluation episodes and plant."""
    x0, lead = experiment.evaluation.draw(dtype=policy.dtype, device=device)
    controllers = {"lqrl": policy, "lqr": experiment.controller("lqr")}
    controllers["zero"] = experiment.controller("zero")
    return evaluate(controllers, experiment.plant, x0, lead, experiment.judges)


def _git_commit() -> str | None:
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() or None


def _check_resumable(cfg: Config, saved: Config, path: Path) -> None:
    mine = cfg.model_dump(mode="json")
    theirs = saved.model_dump(mode="json")
    mine["train"]["episodes"] = theirs["train"]["episodes"]
    if mine != theirs:
        differs = sorted(
            f"{section}.{key}"
            for section in theirs
            for key in theirs[section]
            if mine[section][key] != theirs[section][key]
        )
        raise InputError(
            f"{path}: --resume continues a run with its own config; this one differs in "
            f"{', '.join(differs)} (only train.episodes may change)"
        )


REGION_SEED_STRIDE = 1_000_003
"""Seeds of the region term's draws: seed * stride + episode + 1
(`_Training.objective_for_update`)."""

SHOT_SEED_OFFSET = 2**62
"""The shots of update `episode` are drawn from the region seed plus this offset
(`_Training.reseed_shots`), a stream of their own."""


@contextmanager
def _exact_circuit(policy: LearnedPolicy) -> Iterator[None]:
    """The policy's circuit without `execution.shots` inside the block."""
    vqc = getattr(policy, "vqc", None)
    shots = None if vqc is None else vqc.shots
    if vqc is not None:
        vqc.shots = None
    try:
        yield
    finally:
        if vqc is not None:
            vqc.shots = shots


@dataclass
class _Member:
    """One member's own state: its seed and config, generator, log, totals and files."""

    seed: int
    cfg: Config
    generator: torch.Generator
    done: int = 0
    rows: list[dict[str, Any]] = field(default_factory=list)
    wall_before: float = 0.0
    evals: int = 0
    shots_before: int = 0
    folder: Path | None = None
    stop: StopReason | None = None
    note: str | None = None
    good_generator: torch.Tensor | None = None
    written: int = 0

    def update_seed(self, episode: int) -> int:
        """The seed of update `episode`'s region states (and shots): (seed, episode) alone."""
        return (self.seed * REGION_SEED_STRIDE + episode + 1) % 2**63


def _refuse(cfg: Config, population: bool) -> None:
    """What `lqrl train` cannot train, as one line."""
    tc = cfg.train
    if tc.grad == GradMethod.PARAM_SHIFT and cfg.policy.kind != "quantum":
        raise InputError(
            "train.grad=param-shift differentiates a circuit; policy.kind=mlp has none"
        )
    if cfg.execution.backend == "aer":
        raise InputError(
            "execution.backend=aer is for validation runs (simulate, compare, robustness); "
            "train on lqrl's engine (execution.backend=lqrl), shots and noise included"
        )
    if tc.grad == GradMethod.AUTOGRAD and cfg.execution.shots is not None:
        raise InputError(
            "train.grad=autograd cannot differentiate a sampled <Z> (execution.shots); "
            "train with --grad param-shift, or --grad fd --fd-mode spsa with a step above the "
            "shot noise (e.g. --set train.fd_step=0.05), as a device would"
        )
    if population and cfg.execution.shots is not None:
        raise InputError(
            "--seeds trains a population on the exact or noisy circuit; under execution.shots "
            "train one seed per run (--seed)"
        )


class _Training:
    """A run's state: the members, their parameter rows theta [P, n] and one optimiser over
    them (element-wise, so each row steps as its own optimiser would), the shared experiment."""

    def __init__(self, cfg: Config, device: str, seeds: Sequence[int] | None = None) -> None:
        population = seeds is not None
        _refuse(cfg, population)
        tc = cfg.train
        self.cfg, self.device, self.dtype = cfg, device, DTYPES[tc.dtype]
        self.experiment = Experiment(cfg)
        self.objective = Objective(
            self.experiment.plant_with(shield=False),
            self.experiment.training_barrier,
            tc.barrier,
            platoon=string_penalty(cfg),
        )
        self.episodes = self.experiment.training
        self.condition = (
            None if tc.region is None else self.experiment.condition(tc.region.a_max, "continuous")
        )
        circuit = DiffMethod(tc.grad.value) if tc.grad != GradMethod.FD else DiffMethod.AUTOGRAD
        self.members: list[_Member] = []
        thetas = []
        for seed in [tc.seed] if seeds is None else seeds:
            member_cfg = cfg if seeds is None else update_config(cfg, {"train": {"seed": seed}})
            generator = torch.Generator().manual_seed(seed)
            policy = self.experiment.policy(circuit, self.dtype, generator)
            thetas.append(policy.theta())
            self.members.append(_Member(seed, member_cfg, generator))
        # The template evaluates every row; for a single run it is also the returned policy.
        self.policy = policy.to(device)
        self.shots: Shots | None = None
        if cfg.execution.shots is not None and isinstance(self.policy, QuantumPolicy):
            # Drawn per update (`reseed_shots`); a policy loaded later is the exact circuit's.
            self.shots = self.policy.vqc.shots = Shots(cfg.execution.shots)
        rows = 1
        if tc.grad == GradMethod.FD:
            rows += 2 * (self.policy.n_params if tc.fd_mode == "central" else tc.spsa_samples)
        check_rollout(
            tc.batch * rows * len(self.members), self.episodes.steps, grad=tc.grad != GradMethod.FD
        )
        # A batch that does not tile the recordings surfaces here, before anything is written;
        # a throwaway generator keeps the run's draws.
        try:
            self.episodes.draw(tc.batch, torch.Generator().manual_seed(0), self.dtype)
        except InputError as err:
            raise InputError(f"train.batch / scenario: {err}") from None
        self.theta = torch.nn.Parameter(torch.stack(thetas).to(device))
        self.optimizer = self.optimizer_of(self.theta)
        self.start = 0
        self.git_commit = _git_commit()

    def optimizer_of(self, theta: torch.nn.Parameter) -> torch.optim.Optimizer:
        """train.optimizer over the rows theta [P, n] (element-wise: each row steps as its own
        run's optimiser would)."""
        tc = self.cfg.train
        if tc.optimizer == "adam":
            return torch.optim.Adam([theta], lr=tc.lr)
        return torch.optim.SGD([theta], lr=tc.lr)

    # -- optimiser state: one flat state over [P, n] <-> each member's single-run state dict

    def member_optimizer(self, k: int) -> dict[str, Any]:
        """Member k's optimiser state as its single run's optimiser would hold it (one entry
        per parameter of `theta_parameters`)."""
        full = self.optimizer.state_dict()
        group = {**full["param_groups"][0]}
        names = self.policy.parameter_names
        group["params"] = list(range(len(names)))
        flat = full["state"].get(0, {})
        member = self.members[k]
        state: dict[int, dict[str, Any]] = {}
        if flat and member.done > 0:
            for j in range(len(names)):
                state[j] = {}
            for key, value in flat.items():
                if key == "step":
                    for j in range(len(names)):
                        state[j][key] = torch.tensor(float(member.done), dtype=value.dtype)
                    continue
                for j, part in enumerate(self.policy.unflatten(value[k].detach().cpu())):
                    state[j][key] = part.clone()
        return {"state": state, "param_groups": [group]}

    def load_member_optimizers(self, states: list[dict[str, Any]], path: Path) -> None:
        """The flat state from each member's single-run state dict (members behind the others
        keep theirs, frozen, `run`)."""
        live = [(k, st) for k, st in enumerate(states) if st.get("state")]
        if not live:
            return
        keys = [key for key in live[0][1]["state"][0] if key != "step"]
        flat: dict[str, Any] = {}
        try:
            for key in keys:
                rows = torch.zeros_like(self.theta.detach())
                for k, st in live:
                    parts = [st["state"][j][key].reshape(-1) for j in sorted(st["state"])]
                    rows[k] = torch.cat(parts).to(rows)
                flat[key] = rows
            steps = [st["state"][0]["step"] for k, st in live if self.members[k].done == self.start]
            flat["step"] = (steps or [live[0][1]["state"][0]["step"]])[0].clone()
            group = {**states[live[0][0]]["param_groups"][0], "params": [0]}
            self.optimizer.load_state_dict({"state": {0: flat}, "param_groups": [group]})
        except (ValueError, KeyError, TypeError, RuntimeError, IndexError) as err:
            raise InputError(f"{path}: damaged checkpoint: optimizer ({err})") from None

    # -- resume

    def resume(self, paths: Sequence[Path]) -> None:
        """Continue from each member's checkpoint (`paths` in member order): the same config
        (train.episodes may grow). Members behind the others (stopped on a non-finite value)
        stay where they stopped."""
        states = []
        thetas = self.theta.detach().clone()
        for k, (member, path) in enumerate(zip(self.members, paths, strict=True)):
            saved = load_checkpoint(path)
            saved_policy, saved_cfg = policy_from_checkpoint(saved, path)
            _check_resumable(member.cfg, saved_cfg, path)
            if saved.episode > self.cfg.train.episodes:
                raise InputError(
                    f"{path}: --resume: the run has done {saved.episode} episodes; "
                    f"train.episodes {self.cfg.train.episodes} would train none (ask for more)"
                )
            try:
                member.generator.set_state(saved.generator)
            except (ValueError, RuntimeError) as err:
                raise InputError(f"{path}: damaged checkpoint: generator ({err})") from None
            thetas[k] = saved_policy.theta().to(thetas)
            member.rows = copy.deepcopy(saved.log)
            member.done, member.wall_before, member.evals = (
                saved.episode,
                saved.wall_s,
                saved.circuit_evals,
            )
            member.shots_before = int(member.rows[-1]["shots"]) if member.rows else 0
            states.append(saved.optimizer)
        with torch.no_grad():
            self.theta.copy_(thetas)
        self.start = max(m.done for m in self.members)
        for member in self.members:
            if member.done < self.start:
                member.stop = StopReason.NOT_FINITE
                member.note = (
                    f"seed {member.seed} stopped at episode {member.done} (not finite) and "
                    "stays there"
                )
        self.load_member_optimizers(states, paths[0])

    # -- one update's inputs

    def reseed_shots(self, episode: int) -> None:
        """Under `execution.shots` (a single run), draw update `episode`'s shots from a
        generator of (seed, episode) alone, like the region term's states."""
        if self.shots is not None:
            seed = (self.members[0].update_seed(episode) + SHOT_SEED_OFFSET) % 2**63
            self.shots.generator = torch.Generator().manual_seed(seed)

    def shots_spent(self, member: _Member) -> int:
        """Shots drawn by this run, earlier sessions of a resumed run included."""
        return member.shots_before + (0 if self.shots is None else self.shots.spent)

    def objective_for_update(self, episode: int, members: Sequence[_Member]) -> Objective:
        """The objective of update `episode` (from 0): with `train.region`, each member's
        states drawn from a generator of (seed, episode) alone, so that the term leaves the
        episodes' draws as they were and a resumed run draws what an unbroken one would."""
        region = self.cfg.train.region
        if region is None or self.condition is None:
            return self.objective
        states = [
            self.condition.sample(
                *region.levels,
                region.v_e,
                region.samples,
                torch.Generator().manual_seed(member.update_seed(episode)),
            )
            for member in members
        ]
        plant = self.cfg.plant
        penalty = RegionPenalty(
            self.condition,
            region.weight,
            torch.stack(states).to(self.dtype).to(self.device),
            plant.u_min,
            plant.u_max,
        )
        return replace(self.objective, region=penalty)

    # -- files

    def checkpoint(self, k: int) -> Checkpoint:
        """Member k's checkpoint as it stands (its last complete episode)."""
        member = self.members[k]
        state = member.good_generator
        return Checkpoint(
            format=CHECKPOINT_FORMAT,
            version=__version__,
            git_commit=self.git_commit,
            method=str(self.cfg.train.grad),
            seed=member.seed,
            config=member.cfg.model_dump(mode="json"),
            episode=member.done,
            theta=self.theta[k].detach().cpu().clone(),
            optimizer=self.member_optimizer(k),
            generator=member.generator.get_state() if state is None else state,
            log=copy.deepcopy(member.rows),
            wall_s=float(member.rows[-1]["wall_s"] if member.rows else member.wall_before),
            circuit_evals=member.evals,
        )

    def write(self, k: int) -> None:
        """Member k's config.json, agent.pt, agent.npy and training_log.csv, together."""
        member = self.members[k]
        if member.folder is None:
            return
        checkpoint = self.checkpoint(k)
        log = pd.DataFrame(checkpoint.log, columns=list(LOG_COLUMNS)).to_csv(index=False)
        config = member.cfg.model_dump_json(indent=2) + "\n"
        member.folder.mkdir(exist_ok=True)
        try:
            write_together(
                member.folder,
                {
                    "config.json": lambda path: path.write_text(config, encoding="utf-8"),
                    **checkpoint_files(checkpoint),
                    "training_log.csv": lambda path: path.write_text(log, encoding="utf-8"),
                },
            )
        except InputError as err:
            raise InputError(
                f"{err}; stopped, {member.folder} keeps the checkpoint of episode {member.written}"
            ) from None
        member.written = checkpoint.episode

    # -- the loop

    def run(
        self,
        commit: Callable[[], None] | None,
        progress: bool | None,
        on_episode: Callable[[int, dict[int, dict[str, Any]]], None] | None,
        checkpoint_every: int = 1,
    ) -> StopReason:
        """Train from `start` to train.episodes, writing each member's files every
        `checkpoint_every` episodes, at the end and when a member stops; `commit` is called
        once the first complete set is on disk."""
        tc, policy = self.cfg.train, self.policy
        members = self.members
        for member in members:
            member.good_generator = member.generator.get_state()
        for k in range(len(members)):
            self.write(k)
        if commit is not None:
            commit()
        stop = StopReason.COMPLETED
        began = time.perf_counter()
        bar = self.progress_bar(progress)
        snapshot: dict[str, Any] | None = None
        try:
            for episode in range(self.start, tc.episodes):
                active = [k for k, m in enumerate(members) if m.stop is None]
                if not active:
                    break
                live = [members[k] for k in active]
                snapshot = {
                    "episode": episode,
                    "theta": self.theta.detach().clone(),
                    "optimizer": copy.deepcopy(self.optimizer.state_dict()),
                    "members": [(m.generator.get_state(), m.evals) for m in members],
                }
                draws = [
                    self.episodes.draw(tc.batch, m.generator, self.dtype, self.device) for m in live
                ]
                x0 = torch.cat([x for x, _ in draws])
                lead = (
                    draws[0][1]
                    if len(draws) == 1
                    else type(draws[0][1]).concat([d[1] for d in draws])
                )
                objective = self.objective_for_update(episode, live)
                self.reseed_shots(episode)
                index = torch.tensor(active, device=self.theta.device)
                theta = self.theta.detach()[index]
                est = row_gradients(
                    tc.grad,
                    policy,
                    objective,
                    theta,
                    x0,
                    lead,
                    fd_mode=tc.fd_mode,
                    fd_step=tc.fd_step,
                    spsa_samples=tc.spsa_samples,
                    generators=[m.generator for m in live],
                )
                # The log's region term is the exact circuit's: no shots spent on logging.
                region = est.region
                if self.shots is not None:
                    with torch.no_grad(), _exact_circuit(policy):
                        region = objective.region_term(RowBatched(policy, theta), len(live))
                # The optimisers minimise: descend -J; each row clipped as its own run would.
                grad = -est.grad
                norms = _norms(policy, grad)
                limit = math.inf if tc.clip is None else tc.clip
                grad = grad * torch.clamp(limit / (norms + 1e-6), max=1.0)[:, None]
                finite = torch.isfinite(est.J.to(norms)) & torch.isfinite(norms)
                full = torch.zeros_like(self.theta)
                full[index] = torch.where(finite[:, None], grad, torch.zeros_like(grad))
                self.theta.grad = full
                self.optimizer.step()
                frozen = torch.ones(len(members), dtype=torch.bool, device=self.theta.device)
                frozen[index[finite]] = False
                self._restore(snapshot, frozen)
                wall = time.perf_counter() - began
                barrier = objective.barrier_term(est.traj).reshape(len(live), -1).mean(1)
                reported: dict[int, dict[str, Any]] = {}
                for i, (k, member) in enumerate(zip(active, live, strict=True)):
                    if not bool(finite[i]):
                        member.stop = StopReason.NOT_FINITE
                        member.note = (
                            f"episode {episode + 1}: J = {float(est.J[i])} or its gradient (norm "
                            f"{float(norms[i])}) is not finite; stopped, keeping the checkpoint "
                            f"of episode {episode}"
                            + ("" if len(members) == 1 else f" (seed {member.seed})")
                        )
                        member.generator.set_state(member.good_generator)
                        self.write(k)
                        continue
                    member.evals += est.circuit_evals
                    part = est.traj.select(slice(i * tc.batch, (i + 1) * tc.batch))
                    row = {
                        "episode": episode + 1,
                        "J": float(est.J[i]),
                        **measure(part, _MEASURED, self.experiment.judges),
                        "L_barrier": float(barrier[i]),
                        "L_region": float(region[i]),
                        "grad_norm": float(norms[i]),
                        "wall_s": member.wall_before + wall,
                        "circuit_evals": member.evals,
                        "shots": self.shots_spent(member),
                    }
                    member.rows.append(row)
                    member.done = episode + 1
                    member.good_generator = member.generator.get_state()
                    reported[member.seed] = row
                if (episode + 1 - self.start) % checkpoint_every == 0 or episode + 1 == tc.episodes:
                    for k in active:
                        if members[k].stop is None:
                            self.write(k)
                snapshot = None
                _advance_bar(bar, reported)
                if on_episode is not None:
                    try:
                        on_episode(episode + 1, reported)
                    except Exception:
                        # The caller's error ends the run at this episode: every member's files
                        # there, where workers stopped at their step leave theirs.
                        for k, member in enumerate(members):
                            if member.written != member.done:
                                self.write(k)
                        raise
        except KeyboardInterrupt:
            stop = StopReason.INTERRUPTED
            # An interrupt inside an update may leave theta half-stepped: back to the last
            # complete episode of every member, and write the files again as one set (the
            # interrupt may have come during a write, which then left the earlier set).
            if snapshot is not None:
                self._restore(snapshot, torch.ones(len(members), dtype=torch.bool))
                for member, (state, evals) in zip(members, snapshot["members"], strict=True):
                    if member.done == snapshot["episode"] + 1:
                        member.rows.pop()
                        member.done -= 1
                    if member.stop is None:
                        member.evals = evals
                        member.good_generator = state
            for k, member in enumerate(members):
                if member.good_generator is not None:
                    member.generator.set_state(member.good_generator)
                self.write(k)
        finally:
            bar.close()
        if stop is StopReason.COMPLETED and any(m.stop is not None for m in members):
            stop = StopReason.NOT_FINITE
        for member in members:
            if member.stop is None:
                member.stop = stop if stop is StopReason.INTERRUPTED else StopReason.COMPLETED
        return stop

    def progress_bar(self, progress: bool | None) -> tqdm:
        """The run's tqdm bar over episodes (`progress` as `train`'s)."""
        tc, count = self.cfg.train, len(self.members)
        return tqdm(
            total=tc.episodes,
            initial=self.start,
            desc=f"train {tc.grad}" + (f" x{count}" if count > 1 else ""),
            unit="ep",
            disable=None if progress is None else not progress,
        )

    # -- a population over several processes

    def run_sharded(
        self,
        workers: int,
        commit: Callable[[], None] | None,
        progress: bool | None,
        on_episode: Callable[[int, dict[int, dict[str, Any]]], None] | None,
        checkpoint_every: int,
    ) -> StopReason:
        """`run`, the members split into `workers` contiguous shards, each trained by a forked
        process in lockstep with the others (`lqrl.train.lockstep`): every member computes
        what it computes in one process, since no member's numbers depend on the others', so
        the files and the results are the same bytes (wall times aside). Afterwards theta and
        the members' logs and stops here are the shards' (the optimiser state is not: the
        shards wrote it)."""
        shards = [list(part) for part in _split(len(self.members), workers)]
        bar = self.progress_bar(progress)

        def on_step(key: Hashable, reports: list[dict[int, dict[str, Any]]]) -> None:
            if key == _WRITTEN:
                if commit is not None:
                    commit()
                return
            reported = {seed: row for part in reports for seed, row in part.items()}
            _advance_bar(bar, reported)
            if on_episode is not None:
                on_episode(key, reported)  # type: ignore[arg-type]

        tasks = [partial(_shard_task, self.subset(part), checkpoint_every) for part in shards]
        names = [_seed_names([self.members[k].seed for k in part]) for part in shards]
        try:
            outcomes = run_in_lockstep(tasks, on_step, names)
        finally:
            bar.close()
        for part, (_, theta, states) in zip(shards, outcomes, strict=True):
            with torch.no_grad():
                self.theta[torch.tensor(part)] = torch.from_numpy(theta).to(self.theta)
            for k, state in zip(part, states, strict=True):
                for name, value in state.items():
                    setattr(self.members[k], name, value)
        stops = {stop for stop, _, _ in outcomes}
        for reason in (StopReason.INTERRUPTED, StopReason.NOT_FINITE):
            if reason in stops:
                return reason
        return StopReason.COMPLETED

    def subset(self, indices: Sequence[int]) -> _Training:
        """A run of some of the members (a shard): their rows of theta and of the optimiser
        state, everything else shared."""
        part = copy.copy(self)
        part.members = [self.members[k] for k in indices]
        index = torch.tensor(list(indices), device=self.theta.device)
        part.theta = torch.nn.Parameter(self.theta.detach()[index].clone())
        part.optimizer = self.optimizer_of(part.theta)
        state = self.optimizer.state_dict()
        flat = state["state"].get(0)
        if flat:
            rows = {
                key: value[index] if _per_row(value, self.theta) else value
                for key, value in flat.items()
            }
            part.optimizer.load_state_dict(
                {"state": {0: rows}, "param_groups": state["param_groups"]}
            )
        return part

    def _restore(self, snapshot: dict[str, Any], rows: Tensor) -> None:
        """Put `rows` (a mask over members) of theta and of the optimiser state back as they
        were in `snapshot`: members that did not step this update stay as they were."""
        if not bool(rows.any()):
            return
        rows = rows.to(self.theta.device)
        with torch.no_grad():
            self.theta[rows] = snapshot["theta"][rows]
            before = snapshot["optimizer"]["state"].get(0, {})
            for key, value in self.optimizer.state[self.theta].items():
                if _per_row(value, self.theta):
                    if key in before:
                        value[rows] = before[key][rows]
                    else:
                        value[rows] = 0

    def policy_of(self, k: int) -> LearnedPolicy:
        """Member k's trained policy."""
        policy = self.policy if len(self.members) == 1 else copy.deepcopy(self.policy)
        policy.set_theta(self.theta[k].detach())
        if policy is not self.policy and isinstance(policy, QuantumPolicy):
            policy.vqc.shots = None
        return policy

    def result(self, k: int, note: str | None = None) -> TrainResult:
        member = self.members[k]
        log = pd.DataFrame(member.rows, columns=list(LOG_COLUMNS))
        stop = member.stop or StopReason.COMPLETED
        return TrainResult(self.policy_of(k), log, member.cfg, stop, note or member.note)


_WRITTEN = "written"
"""The shards' first step: each has written its members' first files (`run_sharded`)."""

_RETURNED = ("done", "rows", "stop", "note")
"""The `_Member` fields a shard sends back: what the caller's results and summary read (the
shard wrote the checkpoints)."""


def _shard_task(
    part: _Training, checkpoint_every: int, step: Step
) -> tuple[StopReason, Any, list[dict[str, Any]]]:
    """A shard's run in its worker: (why it stopped, theta [k, n] as numpy, each member's
    `_RETURNED` fields)."""
    stop = part.run(lambda: step(_WRITTEN, None), False, step, checkpoint_every)
    states = [{name: getattr(m, name) for name in _RETURNED} for m in part.members]
    return stop, part.theta.detach().cpu().numpy(), states


def _seed_names(seeds: Sequence[int]) -> str:
    """A shard's seeds in one short line: "seeds 3, 5", or for many "seeds 0, 1, ..., 31 (32
    seeds)"."""
    if len(seeds) <= 4:
        return "seeds " + ", ".join(map(str, seeds))
    return f"seeds {seeds[0]}, {seeds[1]}, ..., {seeds[-1]} ({len(seeds)} seeds)"


def _split(count: int, shards: int) -> list[range]:
    """0 .. count - 1 in `shards` contiguous runs, the first ones one longer where needed."""
    size, extra = divmod(count, shards)
    bounds = [k * size + min(k, extra) for k in range(shards + 1)]
    return [range(a, b) for a, b in pairwise(bounds)]


def _advance_bar(bar: tqdm, reported: dict[int, dict[str, Any]]) -> None:
    """One episode on the bar, with the members' median J and RMSE_z."""
    bar.update()
    if reported:
        js = sorted(r["J"] for r in reported.values())
        rmse = sorted(r["rmse_z"] for r in reported.values())
        bar.set_postfix(J=f"{js[len(js) // 2]:.4g}", rmse_z=f"{rmse[len(rmse) // 2]:.3g}")


def _per_row(value: Any, theta: Tensor) -> bool:
    """Whether an optimiser state entry holds one row per member (as theta does)."""
    return isinstance(value, Tensor) and value.shape == theta.shape


def _norms(policy: LearnedPolicy, grad: Tensor) -> Tensor:
    """Each row's gradient norm [K] as `torch.nn.utils.clip_grad_norm_` takes it over the
    policy's parameters: the norm of the per-parameter norms."""
    # Each row contiguous: a reduction over a strided view of a wider row takes another path,
    # whose last bit may differ from the single run's (whose one row is contiguous).
    parts = [p.reshape(grad.shape[0], -1).contiguous() for p in policy.unflatten(grad)]
    per = torch.stack([torch.linalg.vector_norm(p, dim=1) for p in parts], dim=1)
    return torch.linalg.vector_norm(per, dim=1)


def _interrupted_note(done: int) -> str:
    return f"interrupted after episode {done}; continue with --resume"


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
    session = _Training(cfg, device)
    hook = None
    if on_episode is not None:

        def hook(episode: int, rows: dict[int, dict[str, Any]]) -> None:
            for row in rows.values():
                on_episode(episode, row)

    def finish(stop: StopReason) -> TrainResult:
        member = session.members[0]
        note = member.note if stop is StopReason.NOT_FINITE else None
        if stop is StopReason.INTERRUPTED:
            note = _interrupted_note(member.done)
        return replace(session.result(0), stop=stop, note=note)

    if out is None:
        if resume:
            raise InputError("--resume needs --out, the run directory to continue")
        return finish(session.run(None, progress, hook))
    with open_run(out, "train", overwrite=overwrite, resume=resume) as run:
        if resume:
            session.resume([run.path / "agent.pt"])
            if session.start == cfg.train.episodes:
                note = f"the run is complete ({session.start} episodes); nothing to resume"
                return replace(session.result(0), stop=StopReason.ALREADY_DONE, note=note)
        if run.found == "train" and not resume:
            with run.staged() as stage:
                session.members[0].folder = stage.path
                result = finish(session.run(None, progress, hook))
                if result.stop is StopReason.INTERRUPTED:
                    stage.discard()
                    note = f"interrupted; {out} still holds the run it held before"
                    return replace(result, note=note)
            return result
        session.members[0].folder = run.path

        def commit() -> None:
            if not run.committed:
                run.commit(KNOWN_FILES["train"])

        return finish(session.run(commit, progress, hook))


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
    on_episode: Callable[[int, dict[int, dict[str, Any]]], None] | None = None,
    workers: int | None = None,
) -> PopulationResult:
    """Train one member per seed of `seeds` in one batched run (module docstring).

    `out` is the population folder: member K in out/seed-K/ (a training run of its own),
    population.csv and population.md beside them. Each member's files are written every
    `checkpoint_every` episodes, when it stops and at the end; Ctrl-C writes every member's
    last complete episode, which `resume=True` continues to the same result. `on_episode` is
    called after each episode with (episode, {seed: log row}); an error it raises stops the
    run with every member's files at that episode, and is raised. `workers` processes share the
    members (`_Training.run_sharded`; None: one per usable CPU, on the CPU and where the
    platform forks; at most one per member), with the same results as one. Other arguments as
    `train`.
    """
    seeds = list(seeds)
    if not seeds:
        raise InputError("--seeds: no seeds given")
    if len(set(seeds)) != len(seeds):
        raise InputError("--seeds: each seed once")
    if checkpoint_every < 1:
        raise InputError(f"--checkpoint-every must be >= 1, got {checkpoint_every}")
    shards = resolve_workers(workers, len(seeds), device)
    session = _Training(cfg, device, seeds)

    def run_members(commit: Callable[[], None] | None) -> StopReason:
        if shards == 1:
            return session.run(commit, progress, on_episode, checkpoint_every)
        return session.run_sharded(shards, commit, progress, on_episode, checkpoint_every)

    def finish(stop: StopReason, base: Path | None) -> PopulationResult:
        note = None
        if stop is StopReason.INTERRUPTED:
            note = _interrupted_note(max(m.done for m in session.members))
        elif stop is StopReason.NOT_FINITE:
            stopped = [m.seed for m in session.members if m.stop is StopReason.NOT_FINITE]
            note = (
                f"{len(stopped)} of {len(seeds)} members stopped on a non-finite J or gradient "
                f"(seeds {', '.join(map(str, stopped))}); each keeps its last good checkpoint"
            )
        results = [session.result(k) for k in range(len(seeds))]
        summary = population_summary(session, results)
        if base is not None and stop is not StopReason.INTERRUPTED:
            write_summary(summary, base)
        return PopulationResult(results, summary, stop, note)

    if out is None:
        if resume:
            raise InputError("--resume needs --out, the run directory to continue")
        return finish(run_members(None), None)
    with open_run(out, "population", overwrite=overwrite, resume=resume) as run:
        entries = [member_folder(seed) for seed in seeds]
        if resume:
            held = sorted(e for e in run.previous if e.startswith("seed-"))
            if held != sorted(entries):
                raise InputError(
                    f"--out {out}: --resume continues the population's own seeds "
                    f"({_seed_list(held)}); --seeds asked for {_seed_list(entries)}"
                )
            session.resume([run.path / e / "agent.pt" for e in entries])
            if session.start == cfg.train.episodes:
                result = finish(StopReason.COMPLETED, None)
                note = f"the population is complete ({session.start} episodes); nothing to resume"
                return replace(result, stop=StopReason.ALREADY_DONE, note=note)
        if run.found == "population" and not resume:
            with run.staged() as stage:
                for member, name in zip(session.members, entries, strict=True):
                    member.folder = stage.path / name
                stop = run_members(None)
                _commit_members(session)
                result = finish(stop, stage.path)
                if stop is StopReason.INTERRUPTED:
                    stage.discard()
                    note = f"interrupted; {out} still holds the population it held before"
                    return replace(result, note=note)
            return result
        for member, name in zip(session.members, entries, strict=True):
            member.folder = run.path / name

        def commit() -> None:
            _commit_members(session)
            if not run.committed:
                run.commit([*entries, *KNOWN_FILES["population"]])

        return finish(run_members(commit), run.path)


def resolve_workers(workers: int | None, members: int, device: str = "cpu") -> int:
    """The processes a population of `members` trains in: `workers` (>= 1), or None for one per
    usable CPU; never more than the members, and one on a GPU (whose batch is the point) or
    where the platform cannot fork."""
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1 (or auto), got {workers}")
    if device != "cpu" or not can_fork():
        return 1
    return max(1, min(usable_cpus() if workers is None else workers, members))


def _seed_list(entries: Sequence[str]) -> str:
    return ", ".join(e.removeprefix("seed-") for e in entries) or "none"


def _commit_members(session: _Training) -> None:
    """Each member folder a training run of its own (its manifest), so that `lqrl train
    --resume`, `simulate` and `compare` take it as one."""
    for member in session.members:
        if member.folder is not None and not (member.folder / "lqrl-run.json").exists():
            RunFolder(member.folder, "train", None, []).commit(KNOWN_FILES["train"])


def population_summary(session: _Training, results: Sequence[TrainResult]) -> pd.DataFrame:
    """`SUMMARY_COLUMNS` per member: every member evaluated in one batched rollout."""
    experiment = session.experiment
    policy = session.policy
    x0, lead = experiment.evaluation.draw(dtype=policy.dtype, device=session.device)
    k, batch = len(results), x0.shape[0]
    with torch.no_grad(), _exact_circuit(policy):
        controller = RowBatched(policy, session.theta.detach())
        episodes = torch.arange(k * batch) % batch
        traj = rollout(controller, experiment.plant, x0.repeat(k, 1), lead.select(episodes))
        lqr = evaluate(
            {"lqr": experiment.controller("lqr")}, experiment.plant, x0, lead, experiment.judges
        )[0]
    rows = []
    for i, (member, result) in enumerate(zip(session.members, results, strict=True)):
        part = traj.select(slice(i * batch, (i + 1) * batch))
        figures = measure(part, ("rmse_z", "return", "collisions"), experiment.judges)
        rows.append(
            {
                "seed": member.seed,
                "episodes": member.done,
                "stop": result.stop.value,
                "J": float(result.log["J"].iloc[-1]) if len(result.log) else math.nan,
                "rmse_z": float(figures["rmse_z"]),
                "return": float(figures["return"]),
                "collisions": int(figures["collisions"]),
                "lqr_return": float(lqr["return"]),
            }
        )
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))


def summary_markdown(summary: pd.DataFrame) -> str:
    """population.md: the interquartile mean of each figure over the members with its 95%
    bootstrap interval, then one row per member."""
    lines = [f"# Population of {len(summary)} seeds", ""]
    lines += ["| figure | IQM [95% interval] |", "|---|---:|"]
    for name in ("rmse_z", "return", "collisions", "J"):
        row = iqm_columns(summary[name].to_numpy(dtype=float), name)
        if math.isfinite(row[name]):
            shown = interval_text(row[name], row[f"{name}_lo"], row[f"{name}_hi"])
            lines.append(f"| {name} | {shown} |")
    lines += ["", "| " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + "---|" * len(SUMMARY_COLUMNS)]
    for row in summary.itertuples(index=False):
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_summary(summary: pd.DataFrame, folder: Path) -> None:
    """population.csv and population.md into `folder`, together."""
    csv = summary.to_csv(index=False)
    md = summary_markdown(summary)
    write_together(
        folder,
        {
            "population.csv": lambda path: path.write_text(csv, encoding="utf-8"),
            "population.md": lambda path: path.write_text(md, encoding="utf-8"),
        },
    )
