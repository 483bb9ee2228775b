"""The video: a headless Pygame drawing of a log, frame by frame, written as MP4 by imageio.

The rollout runs first and the frames are drawn from its log afterwards, so rendering never
slows the simulation. Frames sit on the video's own clock: frame f shows the log at
t_0 + f / fps (the continuous quantities interpolated between steps, the step's u and flags
held), so the video plays in real time at any fps; it has floor(duration fps) frames.

The picture is `lqrl.envs.render.Renderer`'s top view of one lane: the ego (blue) on the left,
the lead (green) ahead of it at the logged gap, both to one scale fixed for the whole video
(chosen so the largest gap in the log, and the desired gap, fit), with lane markings moving past
at the ego's speed, the desired gap d0 + h v_e marked, a legend, a 10 m scale bar, a red badge
while the shield acts, and a readout of t, gap, v_e, v_l, u and V_dot. The MP4 is H.264 from
imageio-ffmpeg's bundled ffmpeg.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from lqrl.envs.render import Renderer
from lqrl.files import atomic_path
from lqrl.sim.log import check_log, time_step

__all__ = ["frame_times", "render_frames", "resample", "write_frames", "write_video"]


def frame_times(log: pd.DataFrame, fps: int) -> np.ndarray:
    """t_0 + f / fps for the floor(duration fps) frames of the log's duration N dt [s]."""
    frames = math.floor(len(log) * time_step(log) * fps + 1e-9)
    return float(log["t"].iloc[0]) + np.arange(frames, dtype=np.float64) / fps


def resample(log: pd.DataFrame, fps: int) -> pd.DataFrame:
    """The log on the frame times: t, d, v_e, v_l, V_dot interpolated linearly (d and the speeds
    are exactly linear within an Euler step), u and the flags of the step the frame falls in,
    and x_e, the ego's distance travelled since t_0 [m] (the Euler sum of v_e dt)."""
    t = log["t"].to_numpy(np.float64)
    dt = time_step(log)
    times = frame_times(log, fps)
    step = np.minimum(np.floor((times - t[0]) / dt + 1e-9).astype(np.int64), len(t) - 1)
    v_e = log["v_e"].to_numpy(np.float64)
    x_e = np.concatenate(([0.0], np.cumsum(v_e[:-1]) * dt))
    out = {"t": times, "x_e": np.interp(times, t, x_e)}
    for name in ("d", "v_e", "v_l", "V_dot"):
        out[name] = np.interp(times, t, log[name].to_numpy(np.float64))
    out["u"] = log["u"].to_numpy(np.float64)[step]
    out["collided"] = log["collided"].to_numpy(bool)[step]
    for name in ("shield_active", "shield_emergency"):
        flags = log[name].to_numpy(bool) if name in log.columns else np.zeros(len(log), bool)
        out[name] = flags[step]
    return pd.DataFrame(out)


def render_frames(
    log: pd.DataFrame,
    fps: int = 20,
    width: int = 960,
    height: int = 240,
    spacing: tuple[float, float] | None = None,
) -> Iterator[np.ndarray]:
    """The video's frames [height, width, 3] uint8, one per frame time (see `frame_times`);
    `spacing` = (d0 [m], h [s]) draws the desired gap d0 + h v_e, which the scale then fits."""
    log = check_log(log)
    widest = float(log["d"].max())
    if spacing is not None:
        widest = max(widest, spacing[0] + spacing[1] * float(log["v_e"].max()))
    renderer = Renderer(width, height, widest, spacing)
    for row in resample(log, fps).itertuples(index=False):
        yield renderer.draw(row)


def write_video(
    log: pd.DataFrame,
    path: str | Path,
    fps: int = 20,
    width: int = 960,
    height: int = 240,
    progress: bool = True,
    spacing: tuple[float, float] | None = None,
) -> int:
    """Render `log` to an MP4 at `path` (atomically), real time at `fps`; returns the frames.

    `width` and `height` [px] must be multiples of 16 (H.264 macroblocks, so ffmpeg need not
    resize); `progress` shows a tqdm bar on stderr; `spacing` = (d0 [m], h [s]) of the
    desired-gap marker (`render_frames`).
    """
    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    if width % 16 or height % 16:
        raise ValueError(f"frame {width}x{height} px: width and height must be multiples of 16")
    log = check_log(log)
    total = len(frame_times(log, fps))
    write_frames(render_frames(log, fps, width, height, spacing), total, path, fps, progress)
    return total


def write_frames(
    frames: Iterable[np.ndarray], total: int, path: str | Path, fps: int, progress: bool = True
) -> None:
    """Write `total` RGB frames [height, width, 3] uint8 (sides multiples of 16) as an MP4 at
    `path` (atomically, H.264 from imageio-ffmpeg's bundled ffmpeg), played at `fps`."""
    import imageio.v2 as imageio

    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    with atomic_path(path) as tmp:
        writer = imageio.get_writer(
            tmp,
            format="FFMPEG",
            mode="I",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            quality=7,
            macro_block_size=16,
            ffmpeg_log_level="error",
        )
        with writer:
            for frame in tqdm(
                frames, total=total, desc="rendering", unit="frame", disable=not progress
            ):
                writer.append_data(frame)
