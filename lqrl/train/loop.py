"""The one training loop, for a single run and a population alike (a single run is a
population of one): `Run.run` calls the pure update (`lqrl.train.update`) once per episode on
the members still training, books its batched figures (`lqrl.train.members.book`) and writes
each member's files (`lqrl.train.checkpoints`) every `checkpoint_every` episodes, when a member
stops and at the end; `Run.resume` continues from the members' checkpoints.

The loop is the one place for interrupts: the update changes nothing in place and the run's
parameters and optimiser state are replaced as one value after it, so Ctrl-C anywhere leaves
every member at its last complete episode, whose files are then written as one set.

Workers are an option of the loop, not a second one: `Run.run_sharded` splits the members into
contiguous shards, each running `Run.run` in a forked process in lockstep with the others
(`lqrl.train.lockstep`). No member's numbers depend on the others', so the files are those of
one process (wall times aside).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor
from tqdm import tqdm

from lqrl.agents import load_checkpoint, policy_from_checkpoint
from lqrl.config import Config, update_config
from lqrl.errors import InputError
from lqrl.train.build import Setup
from lqrl.train.checkpoints import (
    check_resumable,
    git_commit,
    optimizer_rows,
    save_member,
)
from lqrl.train.episodes import Batch, draw_batch, update_generator
from lqrl.train.lockstep import Step, run_in_lockstep
from lqrl.train.members import Member, StopReason, book
from lqrl.train.update import OptState, update

if TYPE_CHECKING:
    from lqrl.train.population import Summary

__all__ = ["OnEpisode", "Run"]

OnEpisode = Callable[[int, dict[int, dict[str, Any]]], None]
"""Called after each episode with (episode, {seed: its new log row})."""


@dataclass(frozen=True)
class _Params:
    """Every member's theta [P, n] and optimiser state, replaced as one value per update."""

    theta: Tensor
    state: OptState


class Run:
    """A run's members, their parameters and the loop around the update (module docstring)."""

    def __init__(self, setup: Setup, members: list[Member], params: _Params | None = None):
        self.setup, self.members = setup, members
        optimizer = setup.problem.optimizer
        self.params = params or _Params(setup.theta, optimizer.init(setup.theta))
        self.start = 0
        self.commit = git_commit()
        self.summary: Summary | None = None
        """A population's summary once its run has settled (`lqrl.train.population`)."""

    @classmethod
    def of(cls, cfg: Config, device: str, seeds: Sequence[int] | None = None) -> Run:
        """A fresh run of train.seed, or of a population of `seeds` (each member's config
        that of a single run of its seed)."""
        chosen = [cfg.train.seed] if seeds is None else list(seeds)
        setup = Setup.of(cfg, device, chosen, seeds is not None)
        members = [
            Member(seed, cfg if seeds is None else update_config(cfg, {"train": {"seed": seed}}))
            for seed in chosen
        ]
        return cls(setup, members)

    @property
    def theta(self) -> Tensor:
        """Every member's theta [P, n]."""
        return self.params.theta

    # -- resume

    def resume(self, paths: Sequence[Path], stopped: Mapping[int, int] | None = None) -> None:
        """Continue from each member's checkpoint (`paths` in member order): the same config
        (train.episodes may grow). A member that `stopped` (seed -> episode: the population's
        summary) records as stopped on a non-finite value at the episode its checkpoint holds
        stays there; members behind the others catch up (they train alone until they do: each
        member's numbers are its own, so this is the run they would have had)."""
        episodes = self.setup.cfg.train.episodes
        thetas, states = self.theta.clone(), []
        for k, (member, path) in enumerate(zip(self.members, paths, strict=True)):
            saved = load_checkpoint(path)
            saved_policy, saved_cfg = policy_from_checkpoint(saved, path)
            check_resumable(member.cfg, saved_cfg, path)
            if saved.episode > episodes:
                raise InputError(
                    f"{path}: --resume: the run has done {saved.episode} episodes; "
                    f"train.episodes {episodes} would train none (ask for more)"
                )
            thetas[k] = saved_policy.theta().to(thetas)
            member.rows = [dict(row) for row in saved.log]
            member.wall_before, member.evals_before = saved.wall_s, saved.circuit_evals
            member.shots_before = int(member.rows[-1]["shots"]) if member.rows else 0
            states.append(saved.optimizer)
            if (stopped or {}).get(member.seed) == member.done:
                member.stop = StopReason.NOT_FINITE
                member.note = (
                    f"seed {member.seed} stopped at episode {member.done} (not finite) and "
                    "stays there"
                )
        going = [m.done for m in self.members if m.stop is None]
        self.start = min(going) if going else max(m.done for m in self.members)
        done = [m.done for m in self.members]
        optimizer = self.setup.problem.optimizer
        self.params = _Params(thetas, optimizer_rows(optimizer, states, done, thetas, paths[0]))

    # -- files

    def write(self, k: int) -> None:
        """Member k's files as it stands (its last complete episode)."""
        member, setup = self.members[k], self.setup
        if member.folder is None:
            return
        problem, method = setup.problem, str(setup.cfg.train.grad)
        save_member(
            member,
            self.theta[k],
            problem.optimizer,
            problem.policy,
            self.params.state,
            k,
            method,
            self.commit,
        )

    def write_behind(self) -> None:
        """The files of every member whose folder is behind its log."""
        for k, member in enumerate(self.members):
            if member.written != member.done:
                self.write(k)

    # -- the loop

    def run(
        self,
        commit: Callable[[], None] | None,
        progress: bool | None,
        on_episode: OnEpisode | None,
        checkpoint_every: int = 1,
    ) -> StopReason:
        """Train from `start` to train.episodes (module docstring); `commit` is called once the
        first complete set of files is on disk."""
        episodes = self.setup.cfg.train.episodes
        for k in range(len(self.members)):
            self.write(k)
        if commit is not None:
            commit()
        stop, began, bar = StopReason.COMPLETED, time.perf_counter(), self.progress_bar(progress)
        try:
            for episode in range(self.start, episodes):
                if all(m.stop is not None for m in self.members):
                    break
                reported = self.step(episode, began)
                last = episode + 1 == episodes
                if (episode + 1 - self.start) % checkpoint_every == 0 or last:
                    self.write_behind()
                _advance_bar(bar, reported)
                if on_episode is not None:
                    try:
                        on_episode(episode + 1, reported)
                    except Exception:
                        # The caller's error ends the run here: every member's files at this
                        # episode, where workers stopped at their step leave theirs.
                        self.write_behind()
                        raise
        except KeyboardInterrupt:
            stop = StopReason.INTERRUPTED
            self.settle()
            # The interrupt may have come during a write, which then left the earlier set.
            for k in range(len(self.members)):
                self.write(k)
        finally:
            bar.close()
        if stop is StopReason.COMPLETED and any(m.stop is not None for m in self.members):
            stop = StopReason.NOT_FINITE
        for member in self.members:
            if member.stop is None:
                member.stop = stop if stop is StopReason.INTERRUPTED else StopReason.COMPLETED
        return stop

    def step(self, episode: int, began: float) -> dict[int, dict[str, Any]]:
        """Update `episode` (from 0) of the members at it (members resumed further wait for
        the others); returns their new log rows by seed."""
        members = self.members
        active = [k for k, m in enumerate(members) if m.stop is None and m.done == episode]
        if not active:
            return {}
        live = [members[k] for k in active]
        index = None if len(active) == len(members) else torch.tensor(active)
        theta, state = self.params.theta, self.params.state
        if index is not None:
            theta, state = theta[index], state.rows(index)
        shots = self.setup.shots
        if shots is not None:
            shots.generator = update_generator(members[0].seed, episode, "shots")
        done = update(self.setup.problem, theta, state, self.batch(episode, live))
        wall = time.perf_counter() - began
        spent = 0 if shots is None else shots.spent
        reported = book(live, episode, done.figures, wall, len(members) == 1, spent)
        theta, state = done.theta, done.state
        if index is not None:
            theta = self.params.theta.index_copy(0, index, theta)
            state = self.params.state.scatter(index, state)
        self.params = _Params(theta, state)
        for k in active:
            if members[k].stop is not None:
                self.write(k)
        return reported

    def batch(self, episode: int, live: Sequence[Member]) -> Batch:
        """Update `episode`'s draws of the members `live` (`lqrl.train.episodes`)."""
        setup = self.setup
        seeds = [m.seed for m in live]
        training = setup.experiment.training
        return draw_batch(
            training, setup.condition, setup.cfg.train, seeds, episode, setup.dtype, setup.device
        )

    def settle(self) -> None:
        """After an interrupt: every member's log back to the episodes its parameters hold (an
        interrupt between booking an update and taking its parameters leaves the log ahead)."""
        steps = self.params.state.step.tolist()
        for member, step in zip(self.members, steps, strict=True):
            del member.rows[int(step) :]

    def progress_bar(self, progress: bool | None) -> tqdm:
        """The run's tqdm bar over training episodes, each one update from a batch of rollouts
        (None: shown when stderr is a terminal)."""
        tc, count = self.setup.cfg.train, len(self.members)
        return tqdm(
            total=tc.episodes,
            initial=self.start,
            desc=f"train {tc.grad}" + (f" x{count}" if count > 1 else ""),
            unit="update",
            disable=None if progress is None else not progress,
        )

    # -- workers

    def run_sharded(
        self,
        workers: int,
        commit: Callable[[], None] | None,
        progress: bool | None,
        on_episode: OnEpisode | None,
        checkpoint_every: int,
    ) -> StopReason:
        """`run` with the members in `workers` contiguous shards, each in a forked process in
        lockstep with the others (module docstring). Afterwards theta and the members' logs
        and stops here are the shards'."""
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
        theta = self.theta.clone()
        for part, (_, rows, fields) in zip(shards, outcomes, strict=True):
            theta[torch.tensor(part)] = torch.from_numpy(rows).to(theta)
            for k, values in zip(part, fields, strict=True):
                for name, value in values.items():
                    setattr(self.members[k], name, value)
        self.params = _Params(theta, self.params.state)
        stops = {stop for stop, _, _ in outcomes}
        for reason in (StopReason.INTERRUPTED, StopReason.NOT_FINITE):
            if reason in stops:
                return reason
        return StopReason.COMPLETED

    def subset(self, indices: Sequence[int]) -> Run:
        """A run of some of the members (a shard): their rows of the parameters."""
        index = torch.tensor(list(indices))
        params = _Params(self.theta[index], self.params.state.rows(index))
        part = Run(self.setup, [self.members[k] for k in indices], params)
        part.start = self.start
        return part


_WRITTEN = "written"
"""The shards' first step: each has written its members' first files (`run_sharded`)."""

_RETURNED = ("rows", "stop", "note", "written")
"""The `Member` fields a shard sends back: what the caller's results and summary read (the
shard wrote the checkpoints)."""


def _shard_task(
    part: Run, checkpoint_every: int, step: Step
) -> tuple[StopReason, Any, list[dict[str, Any]]]:
    """A shard's run in its worker: (why it stopped, theta [k, n] as numpy, each member's
    `_RETURNED` fields)."""
    stop = part.run(lambda: step(_WRITTEN, None), False, step, checkpoint_every)
    fields = [{name: getattr(m, name) for name in _RETURNED} for m in part.members]
    return stop, part.theta.detach().cpu().numpy(), fields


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
