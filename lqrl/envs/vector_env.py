"""`lqrl/ACC-v0` as a native vector environment: K episodes stepped as one batch of the torch
plant, behind gymnasium's `VectorEnv` API.

Each of the K sub-environments is `ACCEnv` exactly (same spaces, reward, termination on
collision, truncation at the profile's end, and the same episode for the same seed): the
episodes are drawn one per sub-environment by `lqrl.envs.gym_env.draw_episode` from that
sub-environment's own generator, and their lead profiles are kept side by side in [T, K]
buffers, each column at its own step. A step is one `Plant.step` of batch K instead of K steps
of batch one, so the cost of K episodes is about that of one.

Autoreset is gymnasium's SAME_STEP mode: a sub-environment that ends is reset within the same
`step`, which returns the new episode's first observation; the last observation and info of the
one that ended are in `infos["final_obs"]`, `infos["final_info"]` (masked by
`infos["_final_obs"]`). `reset(seed=s)` seeds sub-environment i with s + i, as gymnasium's
vector environments do.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from lqrl.envs.gym_env import OBS_HIGH, OBS_LOW, action_to_u, draw_episode, observation
from lqrl.envs.plant import Plant, PlantState
from lqrl.envs.scenarios import Episodes
from lqrl.envs.vehicle import ActuatorRows

__all__ = ["ACCVectorEnv"]

F64 = torch.float64


class ACCVectorEnv(VectorEnv):
    """K episodes of the ACC task on one batched plant (module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}  # noqa: RUF012

    def __init__(self, plant: Plant, episodes: Episodes, num_envs: int) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.plant, self.episodes, self.num_envs = plant, episodes, num_envs
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.single_observation_space = gym.spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self._rngs: list[np.random.Generator | None] = [None] * num_envs
        self._buffers: dict[str, torch.Tensor] | None = None
        self._k = torch.zeros(num_envs, dtype=torch.long)
        self._state: PlantState | None = None

    def _allocate(self, steps: int) -> dict[str, torch.Tensor]:
        k = self.num_envs
        return {
            "a_l": torch.zeros(steps, k, dtype=F64),
            "v_l": torch.zeros(steps + 1, k, dtype=F64),
            "replay": torch.zeros(k, dtype=torch.bool),
            "valid": torch.zeros(steps + 1, k, dtype=torch.bool),
            "cut": torch.ones(steps, k, dtype=F64),
            "jump": torch.zeros(steps, k, dtype=F64),
            "noise": torch.zeros(steps + 1, k, 3, dtype=F64),
            "length": torch.zeros(k, dtype=torch.long),
        }

    def _load(self, rows: list[int], options: dict[str, Any] | None = None) -> None:
        """Draw a new episode into each of `rows` from its own generator."""
        for i in rows:
            rng = self._rngs[i]
            if rng is None:
                rng, _ = seeding.np_random(None)
                self._rngs[i] = rng
            x0, lead = draw_episode(self.episodes, rng, options)
            if self._buffers is None:
                self._buffers = self._allocate(lead.steps)
            buf = self._buffers
            steps = lead.steps
            if steps > buf["a_l"].shape[0]:
                raise ValueError(
                    f"episode of {steps} steps exceeds the {buf['a_l'].shape[0]} the buffers hold"
                )
            buf["a_l"][:, i] = 0.0
            buf["a_l"][:steps, i] = lead.a_l[:, 0]
            buf["valid"][:, i] = False
            buf["valid"][:steps, i] = lead.valid[:, 0]
            buf["replay"][i] = lead.v_l is not None
            if lead.v_l is not None:
                buf["v_l"][:, i] = 0.0
                buf["v_l"][: steps + 1, i] = lead.v_l[:, 0]
            buf["cut"][:, i] = 1.0
            buf["jump"][:, i] = 0.0
            if lead.cut is not None:
                buf["cut"][:steps, i] = lead.cut[:, 0]
            if lead.jump is not None:
                buf["jump"][:steps, i] = lead.jump[:, 0]
            buf["noise"][:, i] = 0.0
            if lead.ego is not None and lead.ego.noise is not None:
                buf["noise"][:steps, i] = lead.ego.noise[:, 0]
            buf["length"][i] = steps
            self._k[i] = 0
            fresh = self.plant.initial(x0, lead.ego, self.episodes.ego.queue(self.plant.dt))
            if self._state is None:
                self._state = _repeated(fresh, self.num_envs)
            _write_row(self._state, i, fresh)

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every sub-environment: seed s seeds sub-environment i with s + i, a list one
        seed each; `options` as `ACCEnv.reset`'s, for all of them."""
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
        for i, s in enumerate(seeds):
            if s is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(s)
        self._load(list(range(self.num_envs)), options)
        assert self._state is not None
        return observation(self.plant, self._state, self._noise()), {}

    def _noise(self) -> torch.Tensor | None:
        """The sensors' errors [K, 3] of each sub-environment's current step (None: exact)."""
        if self.episodes.ego.sensors.exact or self._buffers is None:
            return None
        return self._buffers["noise"][self._k, torch.arange(self.num_envs)]

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._state is None or self._buffers is None:
            raise RuntimeError("call reset() before step()")
        buf, k, rows = self._buffers, self._k, torch.arange(self.num_envs)
        u = torch.as_tensor(
            action_to_u(self.plant, np.asarray(actions).reshape(self.num_envs, -1)[:, 0])
        )
        state, model, dt = self._state, self.plant.dynamics, self.plant.dt
        a_l = buf["a_l"][k, rows]
        # Rows that integrate their lead get the plant's own update; replayed rows their record.
        effective, integrated = model.next_lead(state.v_l, a_l, dt)
        replay = buf["replay"]
        a_l = torch.where(replay, a_l, effective)
        v_l_next = torch.where(replay, buf["v_l"][k + 1, rows], integrated)
        log, self._state = self.plant.step(
            state,
            u,
            a_l,
            v_l_next,
            buf["valid"][k, rows],
            buf["cut"][k, rows],
            buf["jump"][k, rows],
            self._noise(),
        )
        self._k = k + 1
        terminated = log.collided.numpy().copy()
        truncated = ((self._k >= buf["length"]) | ~buf["valid"][self._k, rows]).numpy()
        obs = observation(self.plant, self._state, self._noise())
        reward = log.reward.numpy().copy()
        infos: dict[str, Any] = {}
        done = terminated | truncated
        if done.any():
            ended = np.flatnonzero(done).tolist()
            final_obs = np.empty(self.num_envs, dtype=object)
            final_info = np.empty(self.num_envs, dtype=object)
            for i in ended:
                final_obs[i] = obs[i].copy()
                final_info[i] = {"collided": bool(terminated[i])}
            self._load(ended)
            obs = observation(self.plant, self._state, self._noise())
            infos = {
                "final_obs": final_obs,
                "_final_obs": done.copy(),
                "final_info": final_info,
                "_final_info": done.copy(),
            }
        return obs, reward, terminated, truncated, infos


_FIELDS = ("d", "v_l", "v_e", "u_prev", "collided", "a", "queue", "bound")
_ROWS = ("alpha", "beta", "drive_gain", "brake_gain", "weights")


def _repeated(fresh: PlantState, k: int) -> PlantState:
    """A state of K rows shaped like the one-row `fresh` (its values, to be overwritten)."""

    def tile(value: torch.Tensor | None) -> torch.Tensor | None:
        return None if value is None else value.repeat(k, *([1] * (value.dim() - 1)))

    rows = fresh.rows
    tiled = None
    if rows is not None:
        tiled = ActuatorRows(
            *(tile(getattr(rows, name)) for name in _ROWS),  # type: ignore[arg-type]
            a_min=rows.a_min,
            a_max=rows.a_max,
        )
    return PlantState(
        *(tile(getattr(fresh, name)) for name in _FIELDS[:5]),  # type: ignore[arg-type]
        a=tile(fresh.a),
        queue=tile(fresh.queue),
        rows=tiled,
        bound=tile(fresh.bound),
    )


def _write_row(state: PlantState, i: int, fresh: PlantState) -> None:
    """Write the one-row state `fresh` into row i of `state`, in place."""
    for name in _FIELDS:
        value = getattr(fresh, name)
        if value is not None:
            getattr(state, name)[i] = value[0]
    if fresh.rows is not None and state.rows is not None:
        for name in _ROWS:
            getattr(state.rows, name)[i] = getattr(fresh.rows, name)[0]
