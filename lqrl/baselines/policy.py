"""A trained Stable-Baselines3 agent as an lqrl controller: u = pi(x), deterministic.

The agent acts on observations normalised by the VecNormalize statistics it was trained with
(frozen at save time, kept in obs_norm.json beside SB3's model.zip) and its action in [-1, 1]
is rescaled to u in [u_min, u_max] as `lqrl/ACC-v0` rescales it. So the controller gives, for
the same state, the action SB3's `model.predict(normalised obs, deterministic=True)` gives,
and runs in every batched rollout (simulate, compare, policy-map).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lqrl.control.base import MemorylessController
from lqrl.envs.gym_env import OBS_HIGH, OBS_LOW
from lqrl.errors import InputError

__all__ = ["ALGOS", "BaselinePolicy", "ObsNorm", "load_baseline", "load_model"]

ALGOS = ("sac", "td3", "ppo")
"""The Stable-Baselines3 algorithms `lqrl baseline` trains."""


@dataclass(frozen=True)
class ObsNorm:
    """VecNormalize's observation statistics: (x - mean) / sqrt(var + epsilon), clipped to
    +-clip_obs; identity when `enabled` is False."""

    mean: tuple[float, ...]
    var: tuple[float, ...]
    epsilon: float
    clip_obs: float
    enabled: bool = True

    @classmethod
    def of(cls, vec_normalize: Any | None) -> ObsNorm:
        """The statistics of an SB3 VecNormalize (None: no normalisation)."""
        if vec_normalize is None or not vec_normalize.norm_obs:
            return cls((0.0,) * 3, (1.0,) * 3, 0.0, float("inf"), enabled=False)
        rms = vec_normalize.obs_rms
        return cls(
            tuple(float(v) for v in rms.mean),
            tuple(float(v) for v in rms.var),
            float(vec_normalize.epsilon),
            float(vec_normalize.clip_obs),
        )

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(asdict(self), indent=2) + "\n", encoding="utf-8")

    @classmethod
    def read(cls, path: Path) -> ObsNorm:
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            return cls(
                tuple(float(v) for v in raw["mean"]),
                tuple(float(v) for v in raw["var"]),
                float(raw["epsilon"]),
                float(raw["clip_obs"]),
                bool(raw.get("enabled", True)),
            )
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise InputError(f"{path}: not a readable obs_norm.json ({err})") from None

    def apply(self, obs: Tensor) -> Tensor:
        """Normalised float32 observations from float32 ones [B, 3], as VecNormalize does
        (in float64, then to float32)."""
        if not self.enabled:
            return obs
        mean = torch.tensor(self.mean, dtype=torch.float64)
        var = torch.tensor(self.var, dtype=torch.float64)
        scaled = (obs.to(torch.float64) - mean) / torch.sqrt(var + self.epsilon)
        return torch.clamp(scaled, -self.clip_obs, self.clip_obs).to(torch.float32)


def _safe_objects(algo: str, path: Path) -> dict[str, Any]:
    """Replacements for every cloudpickled entry of model.zip's "data", so that loading runs
    no pickle from the file (its weights SB3 reads with weights_only=True). An entry lqrl
    does not know is an `InputError`."""
    import zipfile

    import gymnasium as gym
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as err:
        raise InputError(f"{path}: not a readable {algo.upper()} model ({err})") from None
    cls = {"sac": SAC, "td3": TD3, "ppo": PPO}[algo]

    def constant(_: float) -> float:
        return 0.0

    known: dict[str, Any] = {
        "policy_class": cls.policy_aliases["MlpPolicy"],
        "observation_space": gym.spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32),
        "action_space": gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32),
        "replay_buffer_class": ReplayBuffer,
        "rollout_buffer_class": RolloutBuffer,
        "train_freq": TrainFreq(1, TrainFrequencyUnit.STEP),
        "lr_schedule": constant,
        "learning_rate": constant,
        "clip_range": constant,
        "clip_range_vf": None,
        "action_noise": None,
        "_last_obs": None,
        "_last_episode_starts": None,
        "_last_original_obs": None,
        "ep_info_buffer": None,
        "ep_success_buffer": None,
    }
    pickled = [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]
    unknown = [k for k in pickled if k not in known]
    if unknown:
        raise InputError(
            f"{path}: holds pickled {', '.join(unknown)}, which lqrl does not unpickle"
        )
    return {k: known[k] for k in pickled}


def load_model(algo: str, path: Path) -> Any:
    """SB3's model.zip of `algo`, on the CPU, for inference: every pickled entry is replaced
    (`_safe_objects`); a damaged or foreign file is an `InputError`."""
    from stable_baselines3 import PPO, SAC, TD3

    classes = {"sac": SAC, "td3": TD3, "ppo": PPO}
    if algo not in classes:
        raise InputError(f"{path}: unknown algorithm {algo!r} (allowed: {', '.join(ALGOS)})")
    custom = _safe_objects(algo, path)
    try:
        return classes[algo].load(path, device="cpu", custom_objects=custom)
    except Exception as err:  # SB3 raises whatever its unzip and unpickle raise
        raise InputError(f"{path}: not a readable {algo.upper()} model ({err})") from None


class BaselinePolicy(MemorylessController):
    """An SB3 agent's deterministic action as u [m/s^2] at states x [B, 3] (module docstring)."""

    def __init__(
        self, algo: str, model: Any, obs_norm: ObsNorm, u_min: float, u_max: float
    ) -> None:
        super().__init__()
        self.algo, self.model, self.obs_norm = algo, model, obs_norm
        self.u_min, self.u_max = u_min, u_max
        self.low = torch.as_tensor(OBS_LOW)
        self.high = torch.as_tensor(OBS_HIGH)

    @property
    def dtype(self) -> torch.dtype:
        """The dtype rollouts hand it states in (it evaluates the SB3 network in float32)."""
        return torch.float64

    def forward(self, x: Tensor) -> Tensor:
        obs = torch.clamp(x.to(torch.float32), self.low, self.high)
        policy = self.model.policy
        policy.set_training_mode(False)
        with torch.no_grad():
            action = policy._predict(self.obs_norm.apply(obs.reshape(-1, 3)), deterministic=True)
        action = action.reshape(x.shape[:-1]).to(torch.float64)
        if not policy.squash_output:
            action = torch.clamp(action, -1.0, 1.0)
        u = self.u_min + 0.5 * (action + 1.0) * (self.u_max - self.u_min)
        return u.to(x.dtype)

    def _head(self) -> tuple[list[torch.nn.Module], bool]:
        """The deterministic action's layers from the (normalised) observation, and whether
        they end in [-1, 1] already (else the action is clipped there)."""
        policy = self.model.policy
        if self.algo == "sac":
            actor = policy.actor
            return [*actor.latent_pi, actor.mu, torch.nn.Tanh()], True
        if self.algo == "td3":
            return list(policy.actor.mu), True
        return [*policy.mlp_extractor.policy_net, policy.action_net], False

    def enclose(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """u_lo, u_hi [N] over boxes of states lo, hi [N, 3]: the clip to the observation
        space and the normalisation are monotone per coordinate, the network is bounded by
        interval bound propagation (`lqrl.verify.enclosure.propagate`), the rescaling to u is
        increasing. Widened by 1e-5 of the u range for the network's float32 round-off."""
        from lqrl.verify.enclosure import propagate

        low = torch.clamp(lo.to(torch.float64), self.low.double(), self.high.double())
        high = torch.clamp(hi.to(torch.float64), self.low.double(), self.high.double())
        norm = self.obs_norm
        if norm.enabled:
            mean = torch.tensor(norm.mean, dtype=torch.float64)
            sd = torch.sqrt(torch.tensor(norm.var, dtype=torch.float64) + norm.epsilon)
            low = torch.clamp((low - mean) / sd, -norm.clip_obs, norm.clip_obs)
            high = torch.clamp((high - mean) / sd, -norm.clip_obs, norm.clip_obs)
        layers, bounded = self._head()
        with torch.no_grad():
            a_lo, a_hi = propagate(layers, low, high)
        a_lo, a_hi = a_lo[:, 0], a_hi[:, 0]
        if not bounded:
            a_lo, a_hi = torch.clamp(a_lo, -1.0, 1.0), torch.clamp(a_hi, -1.0, 1.0)
        span = self.u_max - self.u_min
        pad = 1e-5 * span
        u_lo = self.u_min + 0.5 * (a_lo + 1.0) * span - pad
        u_hi = self.u_min + 0.5 * (a_hi + 1.0) * span + pad
        return u_lo, u_hi

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """The agent's actions [B, 1] in [-1, 1] at raw observations [B, 3]."""
        normalised = self.obs_norm.apply(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        action, _ = self.model.predict(normalised, deterministic=True)
        return action

    def extra_repr(self) -> str:
        return f"algo={self.algo}"


def load_baseline(path: str | Path) -> tuple[BaselinePolicy, dict[str, Any], Any]:
    """(policy, baseline.json, config) of a `lqrl baseline` run folder (or its model.zip);
    anything missing or damaged is an `InputError` naming the file."""
    from lqrl.config import config_from_dict

    path = Path(path)
    folder = path.parent if path.suffix == ".zip" else path
    meta_path = folder / "baseline.json"
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        algo = str(meta["algo"])
        raw_cfg = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{folder}: not a readable lqrl baseline run ({err})") from None
    try:
        cfg = config_from_dict(raw_cfg)
    except InputError as err:
        raise InputError(f"{folder / 'config.json'}: {err}") from None
    model = load_model(algo, folder / "model.zip")
    norm = ObsNorm.read(folder / "obs_norm.json")
    return BaselinePolicy(algo, model, norm, cfg.plant.u_min, cfg.plant.u_max), meta, cfg
