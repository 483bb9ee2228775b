"""The video: a headless Pygame drawing of a log, frame by frame, written as MP4 by imageio.

The rollout runs first and the frames are drawn from its log afterwards, so rendering never
slows the simulation. Frames sit on the video's own clock: frame f shows the log at
t_0 + f / fps (the continuous quantities interpolated between steps, the step's u and flags
held), so the video plays in real time at any fps; it has floor(duration fps) frames.

The picture is a top view of one lane: the ego (blue) on the left, the lead (green) ahead of it
at the logged gap, both to one scale fixed for the whole video (chosen so the largest gap in the
log fits), with lane markings moving past at the ego's speed, a scale bar, and a readout of t,
gap, v_e, v_l, u and V_dot. Pygame draws on an off-screen Surface: no window, no display (the
SDL video driver defaults to `dummy`); the MP4 is H.264 from imageio-ffmpeg's bundled ffmpeg.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from lqrl.files import atomic_path
from lqrl.sim.log import check_log, time_step

# Before pygame is imported: no window, and no banner on stdout.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame

__all__ = [
    "CAR_LENGTH",
    "EGO_COLOR",
    "LEAD_COLOR",
    "Renderer",
    "frame_times",
    "render_frames",
    "resample",
    "write_video",
]

EGO_COLOR = (30, 90, 230)
"""The ego car's RGB colour (blue)."""
LEAD_COLOR = (30, 170, 60)
"""The lead car's RGB colour (green)."""
CAR_LENGTH = 4.5
"""Drawn length of both cars [m]."""
CAR_WIDTH = 1.8
LANE_WIDTH = 3.7
DASH, DASH_PERIOD = 3.0, 12.0  # lane-marking dash and its repeat [m]
MIN_SPAN = 20.0  # smallest gap the view is sized for [m], so close following is not a zoom-in

BACKGROUND = (236, 236, 232)
ROAD = (72, 72, 76)
MARKING = (245, 245, 245)
TEXT = (25, 25, 25)
ALERT = (200, 30, 30)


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
    shield = log["shield_active"] if "shield_active" in log.columns else None
    out["shield_active"] = (
        np.zeros(len(times), bool) if shield is None else shield.to_numpy(bool)[step]
    )
    return pd.DataFrame(out)


class Renderer:
    """Draws one frame of the scene onto an off-screen Surface; `draw(row)` returns RGB pixels.

    `max_gap` [m] sizes the scale (px per m, `scale`) so that gap fits between the cars; the
    ego's rear sits at `ego_x` px, the cars centred on the lane.
    """

    def __init__(self, width: int, height: int, max_gap: float) -> None:
        if width < 64 or height < 48:
            raise ValueError(f"frame {width}x{height} px is too small (at least 64x48)")
        pygame.font.init()
        self.width, self.height = width, height
        self.surface = pygame.Surface((width, height))
        self.font = pygame.font.Font(None, max(12, height // 9))
        margin = max(4, width // 40)
        self.scale = (width - 2 * margin) / (max(max_gap, MIN_SPAN) + 2 * CAR_LENGTH)
        self.ego_x = margin
        self.line_height = self.font.get_linesize()
        text_bottom = 2 * self.line_height + 4
        room = height - text_bottom - self.line_height - 4  # between readout and scale bar
        # Two lanes, the cars in the lower one. Lengths are to scale; widths too where the scale
        # allows, but never under 6 px, so the cars stay visible when a long gap shrinks it.
        car_w = max(6.0, CAR_WIDTH * self.scale)
        self.lane_px = min(max(LANE_WIDTH * self.scale, 1.6 * car_w), room / 2)
        self.car_px = (max(3, round(CAR_LENGTH * self.scale)), round(min(car_w, self.lane_px - 2)))
        self.road_y = text_bottom + (room - 2 * self.lane_px) / 2

    def _car(self, rear_px: float, color: tuple[int, int, int]) -> None:
        length, width = self.car_px
        top = self.road_y + self.lane_px + (self.lane_px - width) / 2
        rect = pygame.Rect(round(rear_px), round(top), length, width)
        pygame.draw.rect(self.surface, color, rect, border_radius=max(1, width // 4))

    def _text(self, text: str, x: int, y: int, color: tuple[int, int, int] = TEXT) -> int:
        image = self.font.render(text, True, color, BACKGROUND)
        self.surface.blit(image, (x, y))
        return x + image.get_width()

    def draw(self, row: Any) -> np.ndarray:
        """The frame [height, width, 3] uint8 of one row of `resample` (any object with its
        columns as attributes, e.g. from `DataFrame.itertuples`)."""
        s, surface = self.scale, self.surface
        surface.fill(BACKGROUND)
        top, bottom = round(self.road_y), round(self.road_y + 2 * self.lane_px)
        pygame.draw.rect(surface, ROAD, pygame.Rect(0, top, self.width, bottom - top))
        for y in (top + 2, bottom - 3):
            pygame.draw.line(surface, MARKING, (0, y), (self.width, y), 2)
        # Dashes fixed on the road, so they drift left at the ego's speed.
        middle = round(self.road_y + self.lane_px)
        first = math.floor((row.x_e - self.ego_x / s) / DASH_PERIOD) * DASH_PERIOD
        for start in np.arange(first, row.x_e + self.width / s, DASH_PERIOD):
            x0 = self.ego_x + (start - row.x_e) * s
            pygame.draw.line(surface, MARKING, (x0, middle), (x0 + DASH * s, middle), 2)
        ego_front = self.ego_x + CAR_LENGTH * s
        self._car(self.ego_x, EGO_COLOR)
        self._car(ego_front + max(row.d, 0.0) * s, LEAD_COLOR)

        pad = 4
        self._text(
            f"t {row.t:6.2f} s   gap {row.d:6.1f} m   v_e {row.v_e:5.1f} m/s   "
            f"v_l {row.v_l:5.1f} m/s",
            pad,
            2,
        )
        x = self._text(f"u {row.u:+5.2f} m/s^2   V_dot {row.V_dot:+.3g}", pad, 2 + self.line_height)
        if row.shield_active:
            x = self._text("   shield", x, 2 + self.line_height, ALERT)
        if row.collided:
            self._text("   COLLISION", x, 2 + self.line_height, ALERT)
        # Scale bar: 10 m, or 50 m when 10 m would be under 20 px.
        bar = 10.0 if 10.0 * s >= 20 else 50.0
        y = self.height - self.line_height // 2 - 2
        pygame.draw.line(surface, TEXT, (pad, y), (pad + bar * s, y), 2)
        self._text(f"{bar:g} m", round(pad + bar * s) + 4, y - self.line_height // 2)
        pixels = pygame.image.tobytes(surface, "RGB")
        return np.frombuffer(pixels, np.uint8).reshape(self.height, self.width, 3)


def render_frames(
    log: pd.DataFrame, fps: int = 20, width: int = 960, height: int = 240
) -> Iterator[np.ndarray]:
    """The video's frames [height, width, 3] uint8, one per frame time (see `frame_times`)."""
    log = check_log(log)
    renderer = Renderer(width, height, float(log["d"].max()))
    for row in resample(log, fps).itertuples(index=False):
        yield renderer.draw(row)


def write_video(
    log: pd.DataFrame,
    path: str | Path,
    fps: int = 20,
    width: int = 960,
    height: int = 240,
    progress: bool = True,
) -> int:
    """Render `log` to an MP4 at `path` (atomically), real time at `fps`; returns the frames.

    `width` and `height` [px] must be multiples of 16 (H.264 macroblocks, so ffmpeg need not
    resize); `progress` shows a tqdm bar on stderr.
    """
    import imageio.v2 as imageio

    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    if width % 16 or height % 16:
        raise ValueError(f"frame {width}x{height} px: width and height must be multiples of 16")
    log = check_log(log)
    total = len(frame_times(log, fps))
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
            frames = render_frames(log, fps, width, height)
            for frame in tqdm(
                frames, total=total, desc="rendering", unit="frame", disable=not progress
            ):
                writer.append_data(frame)
    return total
