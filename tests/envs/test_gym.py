"""`lqrl/ACC-v0`: registered on import, passes Gymnasium's checker, deterministic, eq. 9 reward."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lqrl.envs
from lqrl.config import Config, apply_overrides
from lqrl.envs.render import EGO_COLOR, LEAD_COLOR
from lqrl.experiment import make_env
from tests.helpers import IDEAL


def test_registered_and_passes_check_env() -> None:
    for cfg in (
        Config(),
        apply_overrides(Config(), ["scenario.name=ngsim", "lyapunov.shield.enabled=true"]),
    ):
        env = gym.make(lqrl.envs.ENV_ID, config=cfg, render_mode="rgb_array")
        check_env(env.unwrapped)


def test_reset_is_deterministic_in_the_seed() -> None:
    cfg = apply_overrides(Config(), ["scenario.name=random", "plant.init.ranges.z0=[-3, 3]"])
    env = make_env(cfg)

    def run(seed: int) -> list[float]:
        obs, _ = env.reset(seed=seed)
        out = [*obs.tolist()]
        for _ in range(50):
            obs, reward, *_ = env.step(np.array([0.2], dtype=np.float32))
            out += [*obs.tolist(), reward]
        return out

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_action_rescaling_reward_and_info() -> None:
    env = make_env(apply_overrides(IDEAL, ["lyapunov.candidate=paper"]))
    obs, info = env.reset(seed=0, options={"x0": [1.0, 0.5, 20.0]})
    np.testing.assert_allclose(obs, [1.0, 0.5, 20.0])
    assert info["d"] == pytest.approx(1.0 + 5.0 + 1.2 * 20.0)
    _, reward, terminated, truncated, info = env.step(np.array([0.5], dtype=np.float32))
    assert info["u"] == pytest.approx(1.5)  # -1 .. 1 maps linearly onto -3 .. 3 m/s^2
    assert reward == pytest.approx(-(1.0**2) - 0.1 * 1.5**2)
    assert info["V"] == pytest.approx(0.5 * (1.0 + 0.6 * 0.25 + 0.05 * 400))
    assert {"V_dot", "collided", "v_l", "t", "a_l", "shield_active"} <= info.keys()
    assert not terminated and not truncated


def test_the_default_car_observes_through_its_sensors_and_acts_through_its_actuator() -> None:
    """On the embedded default the observation is the true state plus errors within the
    sensors' truncation, and the achieved acceleration lags the command."""
    env = make_env(Config())
    obs, info = env.reset(seed=3, options={"x0": [1.0, 0.5, 20.0]})
    sensors = Config().plant.sensors
    assert abs(obs[2] - 20.0) <= sensors.clip * sensors.v_e + 1e-5
    assert abs(obs[1] - 0.5) <= sensors.clip * sensors.v_r + 1e-5
    assert not np.allclose(obs, [1.0, 0.5, 20.0])
    achieved = []
    for _ in range(10):
        *_, info = env.step(np.array([0.5], dtype=np.float32))
        achieved.append(info["a_e"])
    # The 0.1 s delay holds the car for two steps, then the 0.3 s lag takes it towards 1.5.
    assert achieved[:2] == [0.0, 0.0] and 0.0 < achieved[2] < achieved[-1] < 1.5


def test_episode_ends_on_collision_or_at_the_end() -> None:
    env = make_env(apply_overrides(Config(), ["scenario.name=hard-brake"]))
    env.reset(seed=1)
    for _ in range(600):
        *_, terminated, truncated, info = env.step(np.array([0.0], dtype=np.float32))
        if terminated or truncated:
            break
    assert terminated and info["collided"] and info["d"] <= 0
    env = make_env()
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        *_, terminated, truncated, _ = env.step(np.array([0.0], dtype=np.float32))
        if terminated or truncated:
            break
    assert truncated and not terminated and steps == 600


def _car_columns(frame: np.ndarray, color: tuple[int, int, int], renderer) -> np.ndarray:
    """Columns of `color` on the road (the legend below it has swatches in the cars' colours)."""
    road = frame[round(renderer.road_y) : round(renderer.road_y + 2 * renderer.lane_px)]
    return np.nonzero((road == color).all(-1).any(0))[0]


def test_render_draws_the_scene_with_the_video_renderer() -> None:
    """The same picture as the video: ego and lead in their colours, the lead ahead by the gap
    to the renderer's scale, and the gap shrinking on screen as the ego closes in."""
    env = make_env(render_mode="rgb_array")
    _, info = env.reset(seed=0, options={"x0": [0.0, -3.0, 20.0]})
    frame = env.render()
    assert frame.shape == (128, 480, 3) and frame.dtype == np.uint8
    drawer = env._renderer
    ego, lead = _car_columns(frame, EGO_COLOR, drawer), _car_columns(frame, LEAD_COLOR, drawer)
    scale = drawer.scale
    assert lead.min() - ego.max() - 1 == pytest.approx(info["d"] * scale, abs=1.5)
    for _ in range(40):
        *_, info = env.step(np.array([0.0], dtype=np.float32))
    later = env.render()
    closer = _car_columns(later, LEAD_COLOR, drawer).min()
    closer -= _car_columns(later, EGO_COLOR, drawer).max() + 1
    assert closer == pytest.approx(info["d"] * scale, abs=1.5)
    assert closer < lead.min() - ego.max() - 1
    assert make_env().render() is None
