"""Each member's bookkeeping as data: its seed and config, episodes done, log rows, totals,
folder and why it stopped (`StopReason`), and the one function that books an update's batched
figures (`lqrl.train.update.Figures`) into the members' logs.

A member's log has one row per episode done (`lqrl.agents.LOG_COLUMNS`); its circuit
evaluations and wall time so far are those of its last row, so the log alone is its state
beside theta and the optimiser's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from lqrl.config import Config
from lqrl.train.update import Figures

__all__ = ["Member", "StopReason", "book"]


class StopReason(Enum):
    """Why a run (or a member of a population) returned."""

    COMPLETED = "completed"
    """Every configured episode ran."""
    INTERRUPTED = "interrupted"
    """Ctrl-C: the files hold the last complete episode; `--resume` continues."""
    NOT_FINITE = "not finite"
    """J or its gradient was NaN or Inf: the files hold the last good episode."""
    ALREADY_DONE = "already done"
    """`resume` found the run complete: nothing was trained or written."""


@dataclass
class Member:
    """One member: its seed and config, log rows (one per episode done), the totals of a
    resumed run's earlier sessions, its folder, the episode its files hold and its stop."""

    seed: int
    cfg: Config
    rows: list[dict[str, Any]] = field(default_factory=list)
    wall_before: float = 0.0
    evals_before: int = 0
    shots_before: int = 0
    folder: Path | None = None
    written: int = -1
    stop: StopReason | None = None
    note: str | None = None

    @property
    def done(self) -> int:
        """Episodes done."""
        return len(self.rows)

    @property
    def evals(self) -> int:
        """Circuit evaluations so far, earlier sessions included."""
        return int(self.rows[-1]["circuit_evals"]) if self.rows else self.evals_before

    @property
    def wall_s(self) -> float:
        """Training wall time so far [s], earlier sessions included."""
        return float(self.rows[-1]["wall_s"]) if self.rows else self.wall_before

    def stopped_not_finite(self, episode: int, J: float, norm: float, alone: bool) -> None:
        """Stop on a non-finite J or gradient at update `episode` (from 0)."""
        self.stop = StopReason.NOT_FINITE
        self.note = (
            f"episode {episode + 1}: J = {J} or its gradient (norm {norm}) is not finite; "
            f"stopped, keeping the checkpoint of episode {episode}"
            + ("" if alone else f" (seed {self.seed})")
        )


def book(
    members: Sequence[Member],
    episode: int,
    figures: Figures,
    wall: float,
    alone: bool,
    shots: int = 0,
) -> dict[int, dict[str, Any]]:
    """Book update `episode`'s (from 0) figures of `members` (in the update's row order) after
    `wall` s of this session: a log row for each finite member, a stop for the others (`alone`:
    a single run's note names no seed). Returns the new rows by seed. `shots`: those this
    session has drawn (a single run under execution.shots)."""
    columns = {name: values.tolist() for name, values in figures.columns.items()}
    finite = figures.finite.tolist()
    reported: dict[int, dict[str, Any]] = {}
    for i, member in enumerate(members):
        if not finite[i]:
            norm = columns["grad_norm"][i]
            member.stopped_not_finite(episode, columns["J"][i], norm, alone)
            continue
        row = {"episode": episode + 1, **{name: values[i] for name, values in columns.items()}}
        row["wall_s"] = member.wall_before + wall
        row["circuit_evals"] = member.evals + figures.circuit_evals
        row["shots"] = member.shots_before + shots
        member.rows.append(row)
        reported[member.seed] = row
    return reported
