"""The MP4: it decodes, has duration x fps frames, and shows the blue ego and the green lead
at the logged gap, drawn headless; the frame's legend, desired-gap marker, 10 m scale bar and
shield badge."""

from types import SimpleNamespace

import imageio.v2 as imageio
import numpy as np
import pandas as pd
import pygame
import pytest

from lqrl.envs.render import (
    ALERT,
    CAR_LENGTH,
    DESIRED_COLOR,
    EGO_COLOR,
    LEAD_COLOR,
    SCALE_BAR,
    Renderer,
)
from lqrl.sim import LOG_COLUMNS
from lqrl.sim.video import frame_times, render_frames, write_video

WIDTH, HEIGHT = 480, 128


def _log(gap: np.ndarray, dt: float = 0.05) -> pd.DataFrame:
    """A hand-made log with the given gap [m] per step; the rest constant."""
    n = len(gap)
    data = {name: np.zeros(n) for name in LOG_COLUMNS}
    data.update(t=np.arange(n) * dt, d=gap, v_e=np.full(n, 20.0), v_l=np.full(n, 20.0))
    data["collided"] = np.zeros(n, bool)
    return pd.DataFrame(data)


def _road(frame: np.ndarray, renderer: Renderer | None = None) -> np.ndarray:
    """The rows of the road (the legend below it has swatches in the cars' colours)."""
    renderer = renderer or Renderer(WIDTH, HEIGHT, GAP.max())
    top = round(renderer.road_y)
    return frame[top : round(renderer.road_y + 2 * renderer.lane_px)]


def _cars(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column indices of blue (ego) and green (lead) pixels on the road of an RGB frame."""
    frame = _road(frame)
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    blue = (b > 150) & (r < 100) & (b - g > 60)
    green = (g > 120) & (r < 100) & (g - b > 50)
    return np.nonzero(blue)[1], np.nonzero(green)[1]


# 2 s: the gap closes from 30 m to 8 m, then opens to 25 m.
GAP = np.concatenate((np.linspace(30.0, 8.0, 20), np.linspace(8.0, 25.0, 20)))


def test_the_video_decodes_with_duration_times_fps_frames_showing_the_gap(tmp_path):
    log = _log(GAP)
    path = tmp_path / "simulation_run.mp4"
    assert write_video(log, path, fps=20, width=WIDTH, height=HEIGHT, progress=False) == 40
    assert [p.name for p in tmp_path.iterdir()] == ["simulation_run.mp4"]
    with imageio.get_reader(path, format="FFMPEG") as reader:
        assert reader.get_meta_data()["fps"] == 20
        frames = list(reader.iter_data())
    assert len(frames) == 40 and frames[0].shape == (HEIGHT, WIDTH, 3)
    scale = Renderer(WIDTH, HEIGHT, GAP.max()).scale
    distances = []
    for frame in frames:
        blue, green = _cars(frame)
        assert blue.size > 50 and green.size > 50
        distances.append(green.min() - blue.max() - 1)
    # At 20 fps the frames fall on the steps: the pixel gap is the logged gap to scale.
    np.testing.assert_allclose(distances, GAP * scale, atol=2.5)
    assert np.argmin(distances) in (19, 20)


def test_frames_resample_the_log_on_the_video_clock():
    log = _log(GAP)
    np.testing.assert_allclose(frame_times(log, 10), np.arange(20) / 10)
    frames = list(render_frames(log, fps=10, width=WIDTH, height=HEIGHT))
    assert len(frames) == 20
    scale = Renderer(WIDTH, HEIGHT, GAP.max()).scale
    for k, frame in enumerate(frames):
        blue, green = _cars(frame)
        assert green.min() - blue.max() - 1 == pytest.approx(GAP[2 * k] * scale, abs=1.0)


def test_rendering_opens_no_window():
    list(render_frames(_log(GAP[:4]), fps=20, width=WIDTH, height=HEIGHT))
    assert not pygame.display.get_init()


@pytest.mark.parametrize(("fps", "size"), [(0, (WIDTH, HEIGHT)), (20, (470, HEIGHT))])
def test_bad_video_settings_are_refused(tmp_path, fps, size):
    with pytest.raises(ValueError):
        write_video(_log(GAP), tmp_path / "v.mp4", fps=fps, width=size[0], height=size[1])
    assert not list(tmp_path.iterdir())


def _row(**flags) -> SimpleNamespace:
    values = dict(t=1.0, d=30.0, v_e=20.0, v_l=20.0, u=0.0, V_dot=0.0, x_e=0.0, collided=False)
    values |= dict(shield_active=False, shield_emergency=False)
    return SimpleNamespace(**(values | flags))


def _matches(pixels: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return np.all(pixels == np.array(color, np.uint8), axis=-1)


@pytest.mark.parametrize(("flags", "shown"), [
    ({}, False),
    ({"shield_active": True}, True),
    ({"shield_active": True, "shield_emergency": True}, True),
])  # fmt: skip
def test_the_shield_badge_shows_exactly_when_the_shield_acts(flags, shown):
    renderer = Renderer(WIDTH, HEIGHT, 40.0, (5.0, 1.2))
    frame = renderer.draw(_row(**flags))
    corner = frame[: 2 * renderer.line_height, WIDTH // 2 :]
    red = _matches(corner, ALERT).sum()
    assert (red > 100) if shown else red == 0


def _bar_px(renderer: Renderer, frame: np.ndarray) -> int:
    """The scale bar's length [px]: the dark run from the left edge on its row."""
    y = renderer.height - renderer.line_height // 2 - 2
    dark = frame[y, :, :].max(axis=-1) < 60
    start = int(np.argmax(dark))
    return int(np.argmin(dark[start:]))


def test_the_scale_bar_is_10_m_in_every_video():
    """Two videos sized for gaps of 25 m and 150 m: different px per metre, the same metres
    of bar."""
    lengths = []
    for gap in (25.0, 150.0):
        renderer = Renderer(960, 240, gap, (5.0, 1.2))
        lengths.append(_bar_px(renderer, renderer.draw(_row(d=gap))) / renderer.scale)
    near, far = (Renderer(960, 240, gap).scale for gap in (25.0, 150.0))
    assert near > 3 * far
    np.testing.assert_allclose(lengths, SCALE_BAR, atol=1.0 / far)


def test_the_desired_gap_is_marked_d0_plus_h_v_e_ahead_of_the_ego_and_legend_names_all():
    d0, h = 5.0, 1.2
    renderer = Renderer(WIDTH, HEIGHT, 60.0, (d0, h))
    for v_e in (10.0, 30.0):
        frame = renderer.draw(_row(v_e=v_e, d=50.0))
        columns = np.nonzero(_matches(_road(frame, renderer), DESIRED_COLOR).any(axis=0))[0]
        ego_front = renderer.ego_x + CAR_LENGTH * renderer.scale
        assert columns.mean() == pytest.approx(ego_front + (d0 + h * v_e) * renderer.scale, abs=2)
    below = frame[round(renderer.road_y + 2 * renderer.lane_px) :]
    for color in (EGO_COLOR, LEAD_COLOR, DESIRED_COLOR):
        assert _matches(below, color).sum() >= 25  # the legend's swatches
    plain = Renderer(WIDTH, HEIGHT, 60.0).draw(_row())
    assert not _matches(plain, DESIRED_COLOR).any()
