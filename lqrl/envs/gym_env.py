"""`lqrl/ACC-v0`: the ACC plant as a Gymnasium environment, one episode at a time.

It steps the same `Plant` as the batched rollout (float64, batch of one) on episodes drawn from
an `Episodes` set; `gymnasium.make("lqrl/ACC-v0", config=cfg)` builds both from a config
(`lqrl.experiment.make_env`). Action: Box(-1, 1) of shape (1,), rescaled linearly
to u in [u_min, u_max] m/s^2. Observation: x = (z, v_r, v_e) [m, m/s, m/s] as float32, clipped to
finite bounds. Reward: eq. 9 per step. An episode terminates on collision and is truncated at the
end of the scenario. The observation is what the ego's sensors measure (`lqrl.envs.vehicle`;
the true state with exact sensors), and the action reaches the car through its actuator.
`info` carries V, V_dot, collided, the gap d, lead speed v_l, time t, applied u, the achieved
acceleration a_e, a_l and the shield's flags (acted, feasible, braked beyond u_min).
`render()` draws the scene with `lqrl.envs.render.Renderer`.

`reset(seed=..., options=...)` is deterministic in the seed; options may give `x0` (a length-3
sequence, synthetic scenarios only) and, for a multi-profile recorded scenario, `episode` (the
profile's index; otherwise one is drawn).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch

from lqrl.envs.plant import Plant, PlantState
from lqrl.envs.scenarios import Episodes, LeadProfile

__all__ = [
    "OBS_HIGH",
    "OBS_LOW",
    "ACCEnv",
    "action_to_u",
    "draw_episode",
    "observation",
    "step_noise",
]

OBS_HIGH = np.array([1.0e4, 200.0, 200.0], dtype=np.float32)
OBS_LOW = np.array([-1.0e4, -200.0, 0.0], dtype=np.float32)
_FRAME = (480, 128)
"""render()'s (width, height) in px."""


def draw_episode(
    episodes: Episodes, rng: np.random.Generator, options: dict[str, Any] | None = None
) -> tuple[torch.Tensor, LeadProfile]:
    """One episode (x0 [1, 3], its lead profile of batch 1) as `ACCEnv.reset` draws it from
    the env's generator `rng`; `options` as `reset`'s."""
    options = options or {}
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    x0, lead = episodes.draw(generator=generator, dtype=torch.float64)
    if lead.batch > 1:
        episode = options.get("episode", int(rng.integers(lead.batch)))
        lead, x0 = lead.select(episode), x0[[episode]]
    if "x0" in options:
        if lead.v_l is not None:
            raise ValueError("options['x0'] is for synthetic scenarios (a recorded one sets x0)")
        x0 = torch.as_tensor(options["x0"], dtype=torch.float64).reshape(1, 3)
    return x0, lead


def action_to_u(plant: Plant, action: np.ndarray) -> np.ndarray:
    """Actions in [-1, 1] (clipped there) rescaled linearly to u in [u_min, u_max] in m/s^2."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return plant.u_min + 0.5 * (a + 1.0) * (plant.u_max - plant.u_min)


def observation(plant: Plant, state: PlantState, noise: torch.Tensor | None = None) -> np.ndarray:
    """x = (z, v_r, v_e) [B, 3] as the sensors measure it (`Plant.measure`, with the errors
    `noise` [B, 3]), float32, clipped to the observation space."""
    x = plant.measure(state, noise).numpy().astype(np.float32)
    return np.clip(x, OBS_LOW, OBS_HIGH)


def step_noise(lead: LeadProfile, k: int) -> torch.Tensor | None:
    """The sensors' errors [B, 3] of step k of `lead`'s episodes (None: exact sensors)."""
    if lead.ego is None or lead.ego.noise is None or k >= lead.steps:
        return None
    return lead.ego.noise[k]


class ACCEnv(gym.Env[np.ndarray, np.ndarray]):
    """The paper's ACC task (eq. 1-4, 9) under the configured scenario, shield and reward."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, plant: Plant, episodes: Episodes, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} not in {self.metadata['render_modes']}")
        self.plant = plant
        self.episodes = episodes
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": round(1.0 / plant.dt)}
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self._lead: LeadProfile | None = None
        self._state: PlantState | None = None
        self._k = 0
        self._scene: dict[str, float | bool] = {}
        self._renderer: Any = None

    def _observation(self) -> np.ndarray:
        assert self._state is not None and self._lead is not None
        return observation(self.plant, self._state, step_noise(self._lead, self._k))[0]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        x0, lead = draw_episode(self.episodes, self.np_random, options)
        self._lead, self._k = lead, 0
        self._state = self.plant.initial(x0, lead.ego)
        self._renderer = None
        self._scene = {
            "x_e": 0.0,
            "u": 0.0,
            "V_dot": 0.0,
            "shield_active": False,
            "shield_emergency": False,
        }
        return self._observation(), self._info_state()

    def _info_state(self) -> dict[str, Any]:
        assert self._state is not None
        return {
            "t": self._k * self.plant.dt,
            "d": float(self._state.d[0]),
            "v_l": float(self._state.v_l[0]),
            "collided": bool(self._state.collided[0]),
        }

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None or self._lead is None:
            raise RuntimeError("call reset() before step()")
        u = float(action_to_u(self.plant, np.asarray(action).reshape(-1)[:1])[0])
        lead, k = self._lead, self._k
        v_e = float(self._state.v_e[0])
        log, self._state = self.plant.step(
            self._state,
            torch.tensor([u], dtype=torch.float64),
            lead.a_l[k],
            None if lead.v_l is None else lead.v_l[k + 1],
            lead.valid[k],
            None if lead.cut is None else lead.cut[k],
            None if lead.jump is None else lead.jump[k],
            step_noise(lead, k),
        )
        self._k += 1
        info = {
            **self._info_state(),
            "u": float(log.u[0]),
            "a_e": float(log.a_e[0]),
            "a_l": float(log.a_l[0]),
            "V": float(log.V[0]),
            "V_dot": float(log.V_dot[0]),
            "shield_active": bool(log.shield_active[0]),
            "shield_feasible": bool(log.shield_feasible[0]),
            "shield_emergency": bool(log.shield_emergency[0]),
        }
        self._scene = {
            "x_e": float(self._scene["x_e"]) + v_e * self.plant.dt,
            "u": info["u"],
            "V_dot": info["V_dot"],
            "shield_active": info["shield_active"],
            "shield_emergency": info["shield_emergency"],
        }
        terminated = info["collided"]
        truncated = self._k >= lead.steps or not bool(lead.valid[self._k, 0])
        return self._observation(), float(log.reward[0]), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The scene now as RGB pixels [128, 480, 3], to a scale fixed per episode that fits
        twice the starting gap."""
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        from lqrl.envs.render import Renderer

        state = self._state
        if self._renderer is None:
            dynamics = self.plant.dynamics
            spacing = (dynamics.d0, dynamics.h)
            self._renderer = Renderer(*_FRAME, 2.0 * float(state.d[0]), spacing)
        row = SimpleNamespace(
            **self._info_state(),
            v_e=float(state.v_e[0]),
            **self._scene,
        )
        return self._renderer.draw(row)
