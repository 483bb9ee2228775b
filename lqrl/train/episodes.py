"""The random draws of training, counter-based: every draw of member `seed`'s update `episode`
comes from a generator seeded by (seed, episode, stream) alone.

So a member's draws do not depend on how many members train beside it, a resumed run needs
no generator state (update `episode` draws what it would have drawn in an unbroken run), and
a worker computes any member's episode without the others. The streams are:

- "episodes": the update's batch of initial states, lead profiles and ego vehicles
  (`lqrl.envs.Episodes.draw`: initial states, then the scenario, then the vehicle);
- "spsa": fd's random directions (`train.fd_mode=spsa`);
- "region": the states the region term asks the Lyapunov condition of (`train.region`);
- "shots": the shots of a single run under `execution.shots`.

The initial weights come from a generator seeded with the seed itself, before any update.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from lqrl.config import GradMethod, RegionConfig, TrainConfig
from lqrl.envs import Episodes, LeadProfile
from lqrl.verify import Condition
from lqrl.verify.augmented import AugmentedCondition

__all__ = [
    "Batch",
    "Stream",
    "draw_batch",
    "draw_episodes",
    "draw_region",
    "update_generator",
    "update_generators",
]

Stream = Literal["episodes", "spsa", "region", "shots"]


@dataclass(frozen=True)
class Batch:
    """An update's episodes: x0 [P * B, 3] member-major, their lead profiles, the region
    states [P, M, 3] (None without the term) and SPSA's generators (None unless
    train.fd_mode is spsa)."""

    x0: Tensor
    lead: LeadProfile
    region: Tensor | None = None
    spsa: Sequence[torch.Generator] | None = None


def update_key(seed: int, episode: int, stream: Stream) -> int:
    """A 63-bit seed of (seed, episode, stream): BLAKE2b of the three, so that distinct triples
    give unrelated generators (a sum such as seed * stride + episode would repeat)."""
    digest = hashlib.blake2b(f"{seed}/{episode}/{stream}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def update_generator(seed: int, episode: int, stream: Stream) -> torch.Generator:
    """The generator of member `seed`'s update `episode` (from 0) in `stream`."""
    return torch.Generator().manual_seed(update_key(seed, episode, stream))


def update_generators(seeds: Sequence[int], episode: int, stream: Stream) -> list[torch.Generator]:
    """`update_generator` of each member."""
    return [update_generator(seed, episode, stream) for seed in seeds]


def draw_episodes(
    episodes: Episodes,
    seeds: Sequence[int],
    episode: int,
    batch: int,
    dtype: torch.dtype,
    device: str,
) -> tuple[Tensor, LeadProfile]:
    """Update `episode`'s batches of the members `seeds`, member-major: x0 [P * B, 3] and their
    lead profiles, member k's B episodes at rows k * B to (k + 1) * B - 1."""
    draws = [
        episodes.draw(batch, gen, dtype, device)
        for gen in update_generators(seeds, episode, "episodes")
    ]
    if len(draws) == 1:
        return draws[0]
    lead = type(draws[0][1]).concat([lead for _, lead in draws])
    return torch.cat([x0 for x0, _ in draws]), lead


def draw_region(
    condition: Condition | AugmentedCondition,
    region: RegionConfig,
    seeds: Sequence[int],
    episode: int,
    dtype: torch.dtype,
    device: str,
) -> Tensor:
    """Update `episode`'s region states of the members `seeds` [P, M, 3], from level sets of
    the condition's candidate (`lqrl.verify.Condition.sample`; on the augmented state, of its
    projection onto (z, v_r), `AugmentedCondition.shadow`)."""
    if isinstance(condition, AugmentedCondition):
        condition = condition.shadow
    states = [
        condition.sample(*region.levels, region.v_e, region.samples, gen)
        for gen in update_generators(seeds, episode, "region")
    ]
    return torch.stack(states).to(dtype).to(device)


def draw_batch(
    episodes: Episodes,
    condition: Condition | AugmentedCondition | None,
    train: TrainConfig,
    seeds: Sequence[int],
    episode: int,
    dtype: torch.dtype,
    device: str,
) -> Batch:
    """Everything update `episode` of the members `seeds` draws: their episodes, their region
    states (with `condition` and train.region) and SPSA's generators."""
    x0, lead = draw_episodes(episodes, seeds, episode, train.batch, dtype, device)
    region = None
    if condition is not None and train.region is not None:
        region = draw_region(condition, train.region, seeds, episode, dtype, device)
    spsa = None
    if train.grad == GradMethod.FD and train.fd_mode == "spsa":
        spsa = update_generators(seeds, episode, "spsa")
    return Batch(x0, lead, region, spsa)
