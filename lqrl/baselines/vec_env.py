"""Stable-Baselines3's `VecEnv` API over lqrl's native vector env (`lqrl.envs.ACCVectorEnv`).

SB3 resets a finished sub-environment within the same step and hands the last observation
over as `infos[i]["terminal_observation"]`, with `infos[i]["TimeLimit.truncated"]` marking a
time limit rather than a terminal state (so that its value is bootstrapped): gymnasium's
SAME_STEP autoreset, which `ACCVectorEnv` runs, with the arrays turned into SB3's per-env dicts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from lqrl.envs import ACCVectorEnv

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """K episodes of `lqrl/ACC-v0` as one SB3 `VecEnv`, stepped as one batch."""

    def __init__(self, env: ACCVectorEnv) -> None:
        self.env = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        seeds = [None if s is None else int(s) for s in self._seeds]
        obs, _ = self.env.reset(seed=seeds if any(s is not None for s in seeds) else None)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        assert self._actions is not None
        obs, reward, terminated, truncated, extra = self.env.step(self._actions)
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(dones):
            infos[i] = {
                "terminal_observation": extra["final_obs"][i],
                "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
            }
        return obs, reward.astype(np.float32), dones, infos

    def close(self) -> None:
        return None

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.env, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(f"SB3VecEnv: {attr_name} cannot be set per sub-environment")

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"SB3VecEnv: no per-environment method {method_name}")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: Any) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)
