"""The MP4: it decodes, has duration x fps frames, and shows the blue ego and the green lead
at the logged gap, drawn headless."""

import imageio.v2 as imageio
import numpy as np
import pandas as pd
import pygame
import pytest

from lqrl.envs.render import Renderer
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


def _cars(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column indices of blue (ego) and green (lead) pixels in an RGB frame."""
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
