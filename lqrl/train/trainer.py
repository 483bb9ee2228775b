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
"""

from __future__ import annotations

import copy
import math
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from enum import Enum
from pathlib import Path
from typing import Any

import pandas as pd
import torch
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
from lqrl.config import Config, GradMethod
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import KNOWN_FILES, RunFolder, open_run, write_together
from lqrl.limits import check_rollout
from lqrl.policies import LearnedPolicy, QuantumPolicy
from lqrl.quantum import DiffMethod
from lqrl.quantum.shots import Shots
from lqrl.results import evaluate, measure
from lqrl.train.gradients import gradient
from lqrl.train.objective import Objective, RegionPenalty

__all__ = ["LOG_COLUMNS", "StopReason", "TrainResult", "evaluate_policy", "train"]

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


class _Training:
    """One run's state: the policy, optimiser and generator, the log so far and the totals."""

    def __init__(self, cfg: Config, device: str) -> None:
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
        self.cfg, self.device, self.dtype = cfg, device, DTYPES[tc.dtype]
        self.experiment = Experiment(cfg)
        self.objective = Objective(
            self.experiment.plant_with(shield=False),
            self.experiment.training_barrier,
            tc.barrier,
        )
        self.episodes = self.experiment.training
        self.generator = torch.Generator().manual_seed(tc.seed)
        circuit = DiffMethod(tc.grad.value) if tc.grad != GradMethod.FD else DiffMethod.AUTOGRAD
        self.policy = self.experiment.policy(circuit, self.dtype, self.generator).to(device)
        self.shots: Shots | None = None
        if cfg.execution.shots is not None and isinstance(self.policy, QuantumPolicy):
            # Drawn per update (`reseed_shots`); a policy loaded later is the exact circuit's.
            self.shots = self.policy.vqc.shots = Shots(cfg.execution.shots)
        rows = 1
        if tc.grad == GradMethod.FD:
            rows += 2 * (self.policy.n_params if tc.fd_mode == "central" else tc.spsa_samples)
        check_rollout(tc.batch * rows, self.episodes.steps, grad=tc.grad != GradMethod.FD)
        # A batch that does not tile the recordings surfaces here, before anything is written;
        # a throwaway generator keeps the run's draws.
        try:
            self.episodes.draw(tc.batch, torch.Generator().manual_seed(0), self.dtype)
        except InputError as err:
            raise InputError(f"train.batch / scenario: {err}") from None
        self.params = [p for _, p in self.policy.theta_parameters()]
        if tc.optimizer == "adam":
            self.optimizer: torch.optim.Optimizer = torch.optim.Adam(self.params, lr=tc.lr)
        else:
            self.optimizer = torch.optim.SGD(self.params, lr=tc.lr)
        self.rows: list[dict[str, Any]] = []
        self.start, self.wall_before, self.evals, self.shots_before = 0, 0.0, 0, 0
        self.git_commit = _git_commit()

    def resume(self, path: Path) -> None:
        """Continue from the checkpoint at `path`: the same config (train.episodes may grow)."""
        saved = load_checkpoint(path)
        saved_policy, saved_cfg = policy_from_checkpoint(saved, path)
        _check_resumable(self.cfg, saved_cfg, path)
        if saved.episode > self.cfg.train.episodes:
            raise InputError(
                f"{path}: --resume: the run has done {saved.episode} episodes; "
                f"train.episodes {self.cfg.train.episodes} would train none (ask for more)"
            )
        try:
            self.optimizer.load_state_dict(saved.optimizer)
            self.generator.set_state(saved.generator)
        except (ValueError, KeyError, TypeError, RuntimeError, IndexError) as err:
            raise InputError(
                f"{path}: damaged checkpoint: optimizer or generator ({err})"
            ) from None
        self.policy.set_theta(saved_policy.theta())
        self.rows = copy.deepcopy(saved.log)
        self.start, self.wall_before, self.evals = saved.episode, saved.wall_s, saved.circuit_evals
        self.shots_before = int(self.rows[-1]["shots"]) if self.rows else 0

    def _update_seed(self, episode: int) -> int:
        return (self.cfg.train.seed * REGION_SEED_STRIDE + episode + 1) % 2**63

    def reseed_shots(self, episode: int) -> None:
        """Under `execution.shots`, draw update `episode`'s shots from a generator of (seed,
        episode) alone, like the region term's states."""
        if self.shots is not None:
            seed = (self._update_seed(episode) + SHOT_SEED_OFFSET) % 2**63
            self.shots.generator = torch.Generator().manual_seed(seed)

    @property
    def shots_spent(self) -> int:
        """Shots drawn by this run, earlier sessions of a resumed run included."""
        return self.shots_before + (0 if self.shots is None else self.shots.spent)

    def objective_for_update(self, episode: int) -> Objective:
        """The objective of update `episode` (from 0): with `train.region`, its states drawn
        from a generator of (seed, episode) alone, so that the term leaves the episodes'
        draws as they were and a resumed run draws what an unbroken one would."""
        region = self.cfg.train.region
        if region is None:
            return self.objective
        condition = self.experiment.condition(region.a_max, "continuous")
        generator = torch.Generator().manual_seed(self._update_seed(episode))
        states = condition.sample(*region.levels, region.v_e, region.samples, generator)
        plant = self.cfg.plant
        penalty = RegionPenalty(
            condition,
            region.weight,
            states.to(self.dtype).to(self.device),
            plant.u_min,
            plant.u_max,
        )
        return replace(self.objective, region=penalty)

    def snapshot(self, episode: int, wall: float) -> Checkpoint:
        return Checkpoint(
            format=CHECKPOINT_FORMAT,
            version=__version__,
            git_commit=self.git_commit,
            method=str(self.cfg.train.grad),
            seed=self.cfg.train.seed,
            config=self.cfg.model_dump(mode="json"),
            episode=episode,
            theta=self.policy.theta().cpu(),
            optimizer=copy.deepcopy(self.optimizer.state_dict()),
            generator=self.generator.get_state(),
            log=copy.deepcopy(self.rows),
            wall_s=float(wall),
            circuit_evals=self.evals,
        )

    def write(self, folder: Path, checkpoint: Checkpoint, run: RunFolder | None) -> None:
        """config.json, agent.pt, agent.npy and training_log.csv of one checkpoint, together;
        the first complete set commits the run folder (`run`, when writing into it directly)."""
        log = pd.DataFrame(checkpoint.log, columns=list(LOG_COLUMNS)).to_csv(index=False)
        config = self.cfg.model_dump_json(indent=2) + "\n"
        write_together(
            folder,
            {
                "config.json": lambda path: path.write_text(config, encoding="utf-8"),
                **checkpoint_files(checkpoint),
                "training_log.csv": lambda path: path.write_text(log, encoding="utf-8"),
            },
        )
        if run is not None and not run.committed:
            run.commit(KNOWN_FILES["train"])

    def run(
        self,
        folder: Path | None,
        run: RunFolder | None,
        progress: bool | None,
        on_episode: Callable[[int, dict[str, Any]], None] | None,
    ) -> TrainResult:
        """Train from `start` to train.episodes, writing each checkpoint into `folder`."""
        tc, policy = self.cfg.train, self.policy
        good = self.snapshot(self.start, self.wall_before)
        if folder is not None and (run is None or not run.committed):
            self.write(folder, good, run)
        stop, note = StopReason.COMPLETED, None
        began = time.perf_counter()
        bar = tqdm(
            total=tc.episodes,
            initial=self.start,
            desc=f"train {tc.grad}",
            unit="ep",
            disable=None if progress is None else not progress,
        )
        try:
            for episode in range(self.start, tc.episodes):
                x0, lead = self.episodes.draw(tc.batch, self.generator, self.dtype, self.device)
                objective = self.objective_for_update(episode)
                self.reseed_shots(episode)
                est = gradient(
                    tc.grad,
                    policy,
                    objective,
                    x0,
                    lead,
                    fd_mode=tc.fd_mode,
                    fd_step=tc.fd_step,
                    spsa_samples=tc.spsa_samples,
                    generator=self.generator,
                )
                # The log's region term is the exact circuit's: no shots spent on logging.
                with torch.no_grad(), _exact_circuit(policy):
                    region = float(objective.region_term(policy)[0])
                # The optimisers minimise: descend -J.
                for p, g in zip(self.params, policy.unflatten(est.grad), strict=True):
                    p.grad = -g
                norm = float(torch.nn.utils.clip_grad_norm_(self.params, tc.clip or math.inf))
                if not (math.isfinite(est.J) and math.isfinite(norm)):
                    stop = StopReason.NOT_FINITE
                    note = (
                        f"episode {episode + 1}: J = {est.J} or its gradient (norm {norm}) is "
                        f"not finite; stopped, keeping the checkpoint of episode {episode}"
                    )
                    break
                self.optimizer.step()
                self.evals += est.circuit_evals
                measured = measure(est.traj, _MEASURED, self.experiment.judges)
                barrier = float(objective.barrier_term(est.traj).mean())
                row = {
                    "episode": episode + 1,
                    "J": est.J,
                    **measured,
                    "L_barrier": barrier,
                    "L_region": region,
                    "grad_norm": norm,
                    "wall_s": self.wall_before + time.perf_counter() - began,
                    "circuit_evals": self.evals,
                    "shots": self.shots_spent,
                }
                self.rows.append(row)
                latest = self.snapshot(episode + 1, row["wall_s"])
                if folder is not None:
                    try:
                        self.write(folder, latest, run)
                    except InputError as err:
                        raise InputError(
                            f"{err}; stopped, {folder} keeps the checkpoint of episode "
                            f"{good.episode}"
                        ) from None
                good = latest
                bar.update()
                bar.set_postfix(J=f"{est.J:.4g}", rmse_z=f"{measured['rmse_z']:.3g}")
                if on_episode is not None:
                    on_episode(episode + 1, row)
        except KeyboardInterrupt:
            stop = StopReason.INTERRUPTED
            note = f"interrupted after episode {good.episode}; continue with --resume"
            # An interrupt inside an update may leave theta half-stepped: back to the last good
            # one, and write the files again as one set (the interrupt may have come during a
            # write, which then left the earlier set in place).
            policy.set_theta(good.theta)
            if folder is not None:
                self.write(folder, good, run)
        finally:
            bar.close()
        log = pd.DataFrame(good.log, columns=list(LOG_COLUMNS))
        return TrainResult(policy=policy, log=log, config=self.cfg, stop=stop, note=note)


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
    if out is None:
        if resume:
            raise InputError("--resume needs --out, the run directory to continue")
        return session.run(None, None, progress, on_episode)
    with open_run(out, "train", overwrite=overwrite, resume=resume) as run:
        if resume:
            session.resume(run.path / "agent.pt")
            if session.start == cfg.train.episodes:
                log = pd.DataFrame(session.rows, columns=list(LOG_COLUMNS))
                note = f"the run is complete ({session.start} episodes); nothing to resume"
                return TrainResult(session.policy, log, cfg, StopReason.ALREADY_DONE, note)
        elif run.found == "train":
            with run.staged() as stage:
                result = session.run(stage.path, None, progress, on_episode)
                if result.stop is StopReason.INTERRUPTED:
                    stage.discard()
                    note = f"interrupted; {out} still holds the run it held before"
                    return TrainResult(result.policy, result.log, cfg, result.stop, note)
            return result
        return session.run(run.path, run, progress, on_episode)
