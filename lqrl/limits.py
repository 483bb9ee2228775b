"""Resource limits, checked before anything is allocated, so an input that cannot run is refused
with the limit it exceeds instead of exhausting memory or running for hours.

- Steps per episode: at most `MAX_STEPS` (an episode's duration over dt, or a recording's length
  on the step grid). A step of the batched rollout costs about 0.2-0.4 ms on one core, so this
  bounds one rollout to well under a minute; 3600 s at the paper's dt = 0.05 s is 72,000 steps.
- Memory of one rollout: episodes x steps x the bytes an episode-step keeps (`BYTES_PER_STEP`,
  measured in float64: about 1.2 kB when autograd records the rollout, 0.3 kB without), at most
  `MEMORY_SHARE` of this machine's physical memory.
- Shots per circuit: at most `MAX_SHOTS`, far past where a binomial estimate's spread falls
  below float32's resolution of <Z>; on Qiskit Aer, which keeps every shot's outcome, at most
  `MAX_AER_SHOTS`.
- Work: a population has at most `MAX_SEEDS` members, a sweep at most `MAX_TRIALS` trials, a
  robustness run at most `MAX_ROBUSTNESS_RUNS` closed-loop runs (settings x seeds), a baseline's
  networks at most `MAX_BASELINE_PARAMETERS` parameters; each is counted before anything is
  built.
- Files read (`lqrl.inputs`): each kind at most the bytes of `FILE_BYTES`, a zip archive's
  members bounded by `ZIP_MEMBERS`, so no file makes lqrl allocate more than these.
"""

from __future__ import annotations

import os

from lqrl.errors import InputError

__all__ = [
    "BYTES_PER_STEP",
    "FILE_BYTES",
    "MAX_AER_SHOTS",
    "MAX_BASELINE_PARAMETERS",
    "MAX_ROBUSTNESS_RUNS",
    "MAX_SEEDS",
    "MAX_SHOTS",
    "MAX_STEPS",
    "MAX_TRIALS",
    "MEMORY_SHARE",
    "MODEL_DATA_BYTES",
    "ZIP_MEMBERS",
    "check_rollout",
    "check_steps",
    "memory",
]

MAX_SHOTS = 10**9

MAX_AER_SHOTS = 10**6
"""The most shots per circuit on Qiskit Aer: it keeps each shot's outcome (tens of bytes a shot)
for every circuit of a job, so 10^9 shots exhaust memory after minutes."""

MAX_SEEDS = 65_536
"""The most members one population may have (`lqrl train --seeds`)."""

MAX_TRIALS = 10_000
"""The most trials (configurations) one sweep may have, grid or random search."""

MAX_ROBUSTNESS_RUNS = 1_000
"""The most closed-loop runs (settings x seeds, each on every scenario) of one `lqrl
robustness`: at a few seconds each, an afternoon."""

MAX_BASELINE_PARAMETERS = 2**22
"""The most parameters a baseline's networks (actor, critics and their targets) may have
together; the shipped [64, 64] SAC has 25,000, a [512, 512] one 1.3 million."""

_MiB = 2**20

FILE_BYTES = {
    "config": 1_000_000,
    "json": 1_000_000,
    "csv": 64 * _MiB,
    "agent.npy": 64 * _MiB,
    "agent.pt": 512 * _MiB,
    "model.zip": 256 * _MiB,
}
"""The most bytes read of each kind of file: a config, sweep spec, manifest, obs_norm.json or
baseline.json ("json", each under 20 kB as lqrl writes them); a lead-profile CSV, log or
population.csv (100,000 steps of a log are about 40 MB); agent.npy (8.4 MB for the largest
MLP); agent.pt (the largest MLP with its Adam moments in float64, 175 MB, and the log of 10^6
episodes, about 150 MB); a baseline's model.zip (its networks and optimiser states)."""

ZIP_MEMBERS = {
    "agent.pt": (4_096, 512 * _MiB, 512 * _MiB),
    "model.zip": (64, 64 * _MiB, 512 * _MiB),
    "policy.pth": (1_024, 64 * _MiB, 64 * _MiB),
}
"""Of each zip archive read (a torch checkpoint is one, as are SB3's model.zip and the
policy.pth inside it): (most members, most bytes of one member inflated, of all together)."""

MODEL_DATA_BYTES = _MiB
"""The most bytes of model.zip's "data" member (SB3 writes 11-14 kB)."""

MAX_STEPS = 100_000
"""The most steps one episode may have."""

BYTES_PER_STEP = {True: 2048, False: 512}
"""Bytes an episode-step may take, with and without a gradient (the peak of one training
gradient at 2048 episodes, float64, measured 750 for the embedded quantum policy and 1,700 for
the MLP, which evaluates its hidden layer on every step's states at once)."""

MEMORY_SHARE = 0.5
"""The share of physical memory one rollout may plan to use."""


def memory() -> int:
    """This machine's physical memory [bytes]."""
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_steps(steps: float, what: str) -> None:
    """Refuse an episode of more than `MAX_STEPS` steps; `what` says where they come from."""
    if not steps <= MAX_STEPS:
        count = f"{steps:,.0f}" if steps < 1e12 else f"{steps:.3g}"
        raise InputError(f"{what}: {count} steps, more than the {MAX_STEPS:,} an episode may have")


def check_rollout(episodes: int, steps: int, grad: bool) -> None:
    """Refuse a rollout of `episodes` x `steps` that would need more than `MEMORY_SHARE` of the
    machine's memory (`grad`: autograd records it)."""
    need = episodes * steps * BYTES_PER_STEP[grad]
    allowed = MEMORY_SHARE * memory()
    if need > allowed:
        gib = 2**30
        raise InputError(
            f"a rollout of {episodes:,} episodes x {steps:,} steps needs about {need / gib:.1f} GiB"
            f"{' with autograd' if grad else ''}, more than {MEMORY_SHARE:.0%} of this machine's "
            f"{memory() / gib:.1f} GiB: use fewer episodes (train.batch, --episodes) or fewer "
            "steps (a shorter duration, a larger plant.dt)"
        )
