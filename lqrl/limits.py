"""Resource limits, checked before anything is allocated, so an input that cannot run is refused
with the limit it exceeds instead of exhausting memory or running for hours.

- Steps per episode: at most `MAX_STEPS` (an episode's duration over dt, or a recording's length
  on the step grid). A step of the batched rollout costs about 0.2-0.4 ms on one core, so this
  bounds one rollout to well under a minute; 3600 s at the paper's dt = 0.05 s is 72,000 steps.
- Memory of one rollout: episodes x steps x the bytes an episode-step keeps (`BYTES_PER_STEP`,
  measured in float64: about 1.2 kB when autograd records the rollout, 0.3 kB without), at most
  `MEMORY_SHARE` of this machine's physical memory.
- Shots per circuit: at most `MAX_SHOTS`, far past where a binomial estimate's spread falls
  below float32's resolution of <Z>.
"""

from __future__ import annotations

import os

from lqrl.errors import InputError

__all__ = [
    "BYTES_PER_STEP",
    "MAX_SEEDS",
    "MAX_SHOTS",
    "MAX_STEPS",
    "MEMORY_SHARE",
    "check_rollout",
    "check_steps",
    "memory",
]

MAX_SHOTS = 10**9

MAX_SEEDS = 65_536
"""The most members one population may have (`lqrl train --seeds`)."""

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
