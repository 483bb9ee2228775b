"""A population's seeds and its summary: `--seeds` parsed, the member folders' names, and
population.csv / population.md (each member's figures on the evaluation episodes, the
interquartile mean and its bootstrap interval over members), written and read back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pandas as pd
import torch
from pydantic import BaseModel, ConfigDict, Field

from lqrl.envs import rollout
from lqrl.errors import InputError, shorten
from lqrl.files import write_together
from lqrl.inputs import read_csv, validate
from lqrl.limits import FILE_BYTES, MAX_SEEDS
from lqrl.policies import RowBatched, exact_circuit
from lqrl.results import evaluate, measure
from lqrl.results.statistics import interval_text, iqm_columns
from lqrl.train.loop import Run
from lqrl.train.members import StopReason

__all__ = [
    "SUMMARY_COLUMNS",
    "Summary",
    "member_folder",
    "parse_seeds",
    "population_summary",
    "read_summary",
    "stopped_members",
    "summarised",
    "summary_markdown",
    "write_summary",
]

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
            count = high - low
        else:
            parts = text.split(",")
            count = len(parts)
            if count <= MAX_SEEDS:
                seeds = [int(part) for part in parts]
    except ValueError:
        raise InputError(f"--seeds: expected {allowed}, got {shorten(text)!r}") from None
    if count > MAX_SEEDS:
        raise InputError(
            f"--seeds {shorten(text)}: {count:,} seeds, more than the {MAX_SEEDS:,} a "
            "population may have"
        )
    if ":" in text:
        seeds = list(range(low, high))
    if not seeds:
        raise InputError(f"--seeds {text}: no seeds (A:B needs B > A)")
    if min(seeds) < 0 or max(seeds) > 2**63 - 1:
        raise InputError(f"--seeds {text}: seeds lie in [0, 2^63 - 1]")
    if len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds {text}: each seed once")
    return seeds


def member_folder(seed: int) -> str:
    """The folder of a population's member of seed `seed`: "seed-K"."""
    return f"seed-{seed}"


def summarised(folder: Path, summary: pd.DataFrame) -> bool:
    """Whether `folder` holds a population.csv of these members where they stand."""
    try:
        held = read_summary(folder / "population.csv")
    except InputError:
        return False
    columns = ["seed", "episodes", "stop"]
    return held[columns].equals(summary[columns].reset_index(drop=True))


def stopped_members(folder: Path) -> dict[int, int]:
    """seed -> episode of the members a population's summary records as stopped on a
    non-finite value (none where the summary is missing or damaged: it is written again)."""
    try:
        summary = read_summary(folder / "population.csv")
    except InputError:
        return {}
    rows = summary[summary["stop"] == StopReason.NOT_FINITE.value]
    return dict(zip(rows["seed"].tolist(), rows["episodes"].tolist(), strict=True))


@dataclass(frozen=True)
class Summary:
    """A population's summary: `SUMMARY_COLUMNS` per member (population.csv) and the text of
    population.md (`summary_markdown`)."""

    table: pd.DataFrame
    markdown: str


def population_summary(run: Run) -> Summary:
    """`SUMMARY_COLUMNS` per member, every member evaluated in one batched rollout, and their
    population.md."""
    experiment, policy = run.setup.experiment, run.setup.policy
    x0, lead = experiment.evaluation.draw(dtype=policy.dtype, device=run.setup.device)
    k, batch = len(run.members), x0.shape[0]
    with torch.no_grad(), exact_circuit(policy):
        controller = RowBatched(policy, run.params.theta)
        episodes = torch.arange(k * batch) % batch
        traj = rollout(controller, experiment.plant, x0.repeat(k, 1), lead.select(episodes))
        lqr = evaluate(
            {"lqr": experiment.controller("lqr")}, experiment.plant, x0, lead, experiment.judges
        )[0]
    rows = []
    for i, member in enumerate(run.members):
        part = traj.select(slice(i * batch, (i + 1) * batch))
        figures = measure(part, ("rmse_z", "return", "collisions"), experiment.judges)
        rows.append(
            {
                "seed": member.seed,
                "episodes": member.done,
                "stop": (member.stop or StopReason.COMPLETED).value,
                "J": float(member.rows[-1]["J"]) if member.rows else math.nan,
                "rmse_z": float(figures["rmse_z"]),
                "return": float(figures["return"]),
                "collisions": int(figures["collisions"]),
                "lqr_return": float(lqr["return"]),
            }
        )
    table = pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))
    return Summary(table, summary_markdown(table))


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


class _SummaryRow(BaseModel):
    """One row of population.csv as `write_summary` writes it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(ge=0, le=2**63 - 1)
    episodes: int = Field(ge=0, le=10**9)
    stop: Literal["completed", "interrupted", "not finite", "already done"]
    J: float
    rmse_z: float
    return_: float = Field(alias="return")
    collisions: int = Field(ge=0)
    lqr_return: float


def read_summary(path: Path) -> pd.DataFrame:
    """population.csv, read through `lqrl.inputs` and validated row by row (`SUMMARY_COLUMNS`,
    their types and ranges); a damaged file is an `InputError` naming it, row and field."""
    frame = read_csv(path, "population summary", FILE_BYTES["csv"])
    if tuple(frame.columns) != SUMMARY_COLUMNS:
        raise InputError(
            f"{path}: damaged population summary (columns {shorten(', '.join(frame.columns))}; "
            f"expected {', '.join(SUMMARY_COLUMNS)})"
        )
    rows = [
        validate(_SummaryRow, row, f"{path}: row {i + 1}").model_dump(by_alias=True)
        for i, row in enumerate(frame.to_dict("records"))
    ]
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))


def write_summary(summary: Summary, folder: Path) -> None:
    """population.csv and population.md into `folder`, together."""
    csv, md = summary.table.to_csv(index=False), summary.markdown
    write_together(
        folder,
        {
            "population.csv": lambda path: path.write_text(csv, encoding="utf-8"),
            "population.md": lambda path: path.write_text(md, encoding="utf-8"),
        },
    )
