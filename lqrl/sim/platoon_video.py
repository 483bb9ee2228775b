"""The platoon video: the first platoon of each string on its own lane, drawn by
`lqrl.envs.render.PlatoonRenderer` frame by frame from the rollout, written as MP4.

Frames sit on the video's clock as the single-vehicle video's do (`lqrl.sim.video`): frame f
shows t = f / fps, positions and speeds interpolated linearly within the step (an Euler step
moves a car at its speed at the step's start, so its position is exactly linear there), the
flags those of the step the frame falls in. The camera moves with the leader of the first
lane, the road window sized so the leader and `vehicles` followers fit at the start; each
vehicle is coloured by its controller, its index above it and its speed below.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from lqrl.envs.render import PlatoonRenderer
from lqrl.sim.video import write_frames
from lqrl.traffic import PlatoonTrajectory

__all__ = ["platoon_frames", "write_platoon_video"]

WIDTH = 960
LANE_PX = 112
AHEAD = 15.0
"""The road [m] shown ahead of the leader."""


def _lanes(
    strings: Sequence[tuple[str, PlatoonTrajectory]], vehicles: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str], float]:
    """Per lane (the first platoon of each string), the leader and up to `vehicles` followers:
    front positions and speeds [T + 1, lanes, V], the colour index [lanes, V] (-1: leader),
    the flags [T, lanes, V, 3], the legend and the step [s]."""
    fronts, speeds, kinds, flags = [], [], [], []
    legend: list[str] = []
    dt = strings[0][1].dt
    for _, traj in strings:
        one = traj.select(torch.tensor([0]))
        shown = min(vehicles, one.followers)
        fronts.append(one.positions()[:, : shown + 1, 0].numpy())
        speeds.append(one.speeds()[:, : shown + 1, 0].numpy())
        for label in one.labels[:shown]:
            if label not in legend:
                legend.append(label)
        kinds.append([-1] + [legend.index(label) for label in one.labels[:shown]])
        lanes = [
            torch.cat((torch.zeros_like(f[:, :1]), f[:, :shown]), dim=1)
            for f in (one.shield_active, one.shield_emergency, one.collided)
        ]
        flags.append(torch.stack(lanes, dim=-1).numpy())
    width = max(f.shape[1] for f in fronts)

    def pad(arrays: list[np.ndarray], axis: int, value: float) -> np.ndarray:
        out = []
        for a in arrays:
            missing = width - a.shape[axis]
            widths = [(0, 0)] * a.ndim
            widths[axis] = (0, missing)
            out.append(np.pad(a, widths, constant_values=value))
        return np.stack(out, axis=1 if axis > 0 else 0)

    return (
        pad(fronts, 1, math.nan),
        pad(speeds, 1, 0.0),
        pad([np.asarray(k) for k in kinds], 0, -1),
        pad(flags, 1, 0),
        legend,
        dt,
    )


def platoon_frames(
    strings: Sequence[tuple[str, PlatoonTrajectory]], fps: int = 20, vehicles: int = 16
) -> tuple[Iterator[np.ndarray], int]:
    """(the video's frames [height, width, 3] uint8, their number) (module docstring)."""
    fronts, speeds, kinds, flags, legend, dt = _lanes(strings, vehicles)
    steps = flags.shape[0]
    span = float(np.nanmax(fronts[0]) - np.nanmin(fronts[0])) + 4.5 + 2 * AHEAD
    height = 16 * math.ceil((24 + LANE_PX * len(strings)) / 16)
    renderer = PlatoonRenderer(WIDTH, height, span, legend, [title for title, _ in strings])
    total = math.floor(steps * dt * fps + 1e-9)

    def frames() -> Iterator[np.ndarray]:
        for f in range(total):
            t = f / fps
            k = min(math.floor(t / dt + 1e-9), steps - 1)
            share = t / dt - k
            at = (1.0 - share) * fronts[k] + share * fronts[k + 1]
            speed = (1.0 - share) * speeds[k] + share * speeds[k + 1]
            right = float(at[0, 0]) + AHEAD
            yield renderer.draw(t, right, at, speed, kinds, flags[k])

    return frames(), total


def write_platoon_video(
    strings: Sequence[tuple[str, PlatoonTrajectory]],
    path: str | Path,
    fps: int = 20,
    vehicles: int = 16,
    progress: bool = True,
) -> int:
    """Write the platoon video (module docstring) to `path` (atomically); returns its frames."""
    frames, total = platoon_frames(strings, fps, vehicles)
    write_frames(frames, total, path, fps, progress)
    return total
