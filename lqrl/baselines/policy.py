"""A trained Stable-Baselines3 agent as an lqrl controller: u = pi(x), deterministic.

The agent acts on observations normalised by the VecNormalize statistics it was trained with
(frozen at save time, kept in obs_norm.json beside SB3's model.zip) and its action in [-1, 1]
is rescaled to u in [u_min, u_max] as `lqrl/ACC-v0` rescales it. So the controller gives, for
the same state, the action SB3's `model.predict(normalised obs, deterministic=True)` gives,
and runs in every batched rollout (simulate, compare, policy-map).
"""

from __future__ import annotations

import io
import json
import warnings
from dataclasses import asdict, dataclass
from itertools import pairwise
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, model_validator
from torch import Tensor

from lqrl.control.base import MemorylessController
from lqrl.envs.gym_env import OBS_HIGH, OBS_LOW
from lqrl.errors import InputError
from lqrl.inputs import ZipView, parse_json, read_bytes, read_json, validate
from lqrl.limits import FILE_BYTES, MAX_BASELINE_PARAMETERS, MODEL_DATA_BYTES, ZIP_MEMBERS

__all__ = [
    "ALGOS",
    "BaselinePolicy",
    "ObsNorm",
    "PolicyKwargs",
    "check_networks",
    "load_baseline",
    "load_model",
]

ALGOS = ("sac", "td3", "ppo")
"""The Stable-Baselines3 algorithms `lqrl baseline` trains."""

_Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
_Variance = Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]


class _ObsNormFile(BaseModel):
    """obs_norm.json as `ObsNorm.write` writes it: one value per observation (z, v_r, v_e)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mean: Annotated[list[_Finite], Field(min_length=3, max_length=3)]
    var: Annotated[list[_Variance], Field(min_length=3, max_length=3)]
    epsilon: Annotated[float, Field(strict=True, ge=0.0, allow_inf_nan=False)]
    clip_obs: Annotated[float, Field(strict=True, gt=0.0)]
    enabled: StrictBool = True

    @model_validator(mode="after")
    def _divisible(self) -> _ObsNormFile:
        if self.enabled and any(v + self.epsilon <= 0.0 for v in self.var):
            raise ValueError("var + epsilon must be > 0 for every observation")
        return self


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
        """obs_norm.json, read and validated (`lqrl.inputs`): three finite means, variances
        >= 0, epsilon >= 0, clip_obs > 0, enabled a boolean."""
        raw = read_json(path, "obs_norm.json", FILE_BYTES["json"], _ObsNormFile)
        return cls(tuple(raw.mean), tuple(raw.var), raw.epsilon, raw.clip_obs, raw.enabled)

    def apply(self, obs: Tensor) -> Tensor:
        """Normalised float32 observations from float32 ones [B, 3], as VecNormalize does
        (in float64, then to float32)."""
        if not self.enabled:
            return obs
        mean = torch.tensor(self.mean, dtype=torch.float64)
        var = torch.tensor(self.var, dtype=torch.float64)
        scaled = (obs.to(torch.float64) - mean) / torch.sqrt(var + self.epsilon)
        return torch.clamp(scaled, -self.clip_obs, self.clip_obs).to(torch.float32)


_Width = Annotated[StrictInt, Field(ge=1, le=2**20)]
_Widths = Annotated[list[_Width], Field(max_length=16)]


class PolicyKwargs(BaseModel):
    """The policy_kwargs of model.zip's "data" that lqrl builds a policy from: hidden widths
    (`net_arch`, one list or per network: pi and qf or vf) and the few settings lqrl's
    baselines use. A setting that would name a class (an activation, an optimiser, a features
    extractor) is not among them: it is refused, never resolved."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    net_arch: _Widths | dict[Literal["pi", "qf", "vf"], _Widths]
    use_sde: Literal[False] = False
    log_std_init: _Finite | None = None
    n_critics: StrictInt | None = Field(None, ge=1, le=8)
    share_features_extractor: StrictBool | None = None
    ortho_init: StrictBool | None = None

    @model_validator(mode="after")
    def _networks(self) -> PolicyKwargs:
        arch = self.net_arch
        if isinstance(arch, dict) and ("pi" not in arch or ("qf" in arch) == ("vf" in arch)):
            raise ValueError("net_arch: per network, give pi and either qf or vf")
        return self

    def widths(self, network: str) -> list[int]:
        """The hidden widths of "pi", "qf" or "vf"."""
        arch = self.net_arch
        return list(arch) if isinstance(arch, list) else list(arch.get(network, []))

    def arguments(self, algo: str) -> dict[str, Any]:
        """The keyword arguments of `algo`'s SB3 policy class (TD3's takes no use_sde)."""
        given = self.model_dump(exclude_none=True, exclude={"use_sde"})
        return given if algo == "td3" else {**given, "use_sde": False}


def _dense(widths: list[int]) -> int:
    """Weights and biases of dense layers through `widths` (input and output included)."""
    return sum((a + 1) * b for a, b in pairwise(widths))


def check_networks(algo: str, kwargs: PolicyKwargs, where: str) -> int:
    """The parameters of `algo`'s networks (actor and critics, with their targets) at
    `kwargs`' widths, counted before any is built; more than `MAX_BASELINE_PARAMETERS` is an
    `InputError` naming the widths and the limit."""
    critic_name = "vf" if algo == "ppo" else "qf"
    if isinstance(kwargs.net_arch, dict) and critic_name not in kwargs.net_arch:
        raise InputError(
            f"{where}: policy_kwargs.net_arch: {algo.upper()} needs pi and {critic_name}"
        )
    pi, critic = kwargs.widths("pi"), kwargs.widths(critic_name)
    if algo == "ppo":
        count = _dense([3, *pi, 1]) + _dense([3, *critic, 1]) + 1
    else:
        actor = _dense([3, *pi, 2 if algo == "sac" else 1])
        critics = 2 * (kwargs.n_critics or 2) * _dense([4, *critic, 1])
        count = actor * (1 if algo == "sac" else 2) + critics
    if count > MAX_BASELINE_PARAMETERS:
        arch = json.dumps(kwargs.net_arch)
        raise InputError(
            f"{where}: policy_kwargs.net_arch {arch} makes about {count:,} parameters, more than "
            f"the {MAX_BASELINE_PARAMETERS:,} a baseline may have"
        )
    return count


SAFE_PICKLED = (
    "policy_class",
    "observation_space",
    "action_space",
    "replay_buffer_class",
    "rollout_buffer_class",
    "train_freq",
    "lr_schedule",
    "learning_rate",
    "clip_range",
    "clip_range_vf",
    "action_noise",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "ep_info_buffer",
    "ep_success_buffer",
)
"""The cloudpickled entries SB3 writes into model.zip's "data": lqrl reads none of them (it
builds the policy from `PolicyKwargs` and its own spaces); an entry not among them marks a file
lqrl did not write."""


class _ModelData(BaseModel):
    """model.zip's "data" member: what lqrl takes from it is `policy_kwargs`."""

    model_config = ConfigDict(extra="allow", frozen=True)

    policy_kwargs: PolicyKwargs

    @model_validator(mode="before")
    @classmethod
    def _nothing_to_resolve(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            raise ValueError("not an SB3 model's data (a JSON object)")
        if "env" in data:
            raise ValueError(
                "names an environment (env), which SB3 never saves: lqrl makes no environment "
                "a file names"
            )
        pickled = [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]
        unknown = [k for k in pickled if k not in SAFE_PICKLED]
        if unknown:
            raise ValueError(f"holds pickled {', '.join(unknown)}, which lqrl does not unpickle")
        return data


def _policy_class(algo: str) -> Any:
    from stable_baselines3 import PPO, SAC, TD3

    return {"sac": SAC, "td3": TD3, "ppo": PPO}[algo].policy_aliases["MlpPolicy"]


def _state_dict(view: ZipView, label: str) -> dict[str, Tensor]:
    """policy.pth: the policy's state dict, read with weights_only=True from a zip archive
    whose members are bounded first; every value a finite float tensor."""
    members, member_limit, total_limit = ZIP_MEMBERS["policy.pth"]
    data = view.read("policy.pth")
    where = f"{label}: policy.pth"
    ZipView(
        data,
        where,
        "torch state dict",
        max_members=members,
        member_limit=member_limit,
        total_limit=total_limit,
    )
    try:
        with warnings.catch_warnings():
            # torch warns at length before refusing a pickle; the refusal is ours.
            warnings.simplefilter("ignore")
            state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises whatever its unzip and restricted unpickler raise
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(f"{where}: not a readable state dict ({reason[:120]})") from None
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in state.items()
    ):
        raise InputError(f"{where}: not a state dict (names to tensors)")
    for name, value in state.items():
        if not value.is_floating_point() or not bool(torch.isfinite(value).all()):
            raise InputError(f"{where}: {name} holds NaN, Inf or non-float weights")
    return state


def load_model(algo: str, path: Path) -> Any:
    """The SB3 policy network of `algo` in the model.zip `path`, on the CPU, for inference.

    Read through `lqrl.inputs` (a regular file, bounded bytes, bounded members): the "data"
    member validated (`PolicyKwargs`, nothing pickled unpickled, no environment named), the
    network sizes counted (`check_networks`), the policy class built by lqrl with its own
    observation and action spaces, and policy.pth's weights (weights_only=True, finite)
    loaded into it, shape for shape. Nothing the file names is imported; SB3's own loader is
    not used. A damaged or foreign file is an `InputError`."""
    import gymnasium as gym

    label = str(path)
    if algo not in ALGOS:
        raise InputError(f"{label}: unknown algorithm {algo!r} (allowed: {', '.join(ALGOS)})")
    what = f"{algo.upper()} model"
    members, member_limit, total_limit = ZIP_MEMBERS["model.zip"]
    view = ZipView(
        read_bytes(path, what, FILE_BYTES["model.zip"]),
        label,
        what,
        max_members=members,
        member_limit=member_limit,
        total_limit=total_limit,
    )
    data = validate(
        _ModelData, parse_json(view.read("data", MODEL_DATA_BYTES), f"{label}: data"), label
    )
    kwargs = data.policy_kwargs
    check_networks(algo, kwargs, label)
    state = _state_dict(view, label)

    def constant(_: float) -> float:
        return 0.0

    observations = gym.spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
    actions = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    try:
        policy = _policy_class(algo)(observations, actions, constant, **kwargs.arguments(algo))
        policy.load_state_dict(state, strict=True)
    except (RuntimeError, ValueError, TypeError, AssertionError) as err:
        # SB3 checks its arguments with assert; torch refuses a state dict of other shapes.
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(
            f"{label}: policy.pth does not fit policy_kwargs ({reason[:120]})"
        ) from None
    policy.set_training_mode(False)
    return policy


class BaselinePolicy(MemorylessController):
    """An SB3 agent's deterministic action as u [m/s^2] at states x [B, 3] (module docstring)."""

    def __init__(
        self, algo: str, network: Any, obs_norm: ObsNorm, u_min: float, u_max: float
    ) -> None:
        super().__init__()
        self.algo, self.network, self.obs_norm = algo, network, obs_norm
        self.u_min, self.u_max = u_min, u_max
        self.low = torch.as_tensor(OBS_LOW)
        self.high = torch.as_tensor(OBS_HIGH)

    @property
    def dtype(self) -> torch.dtype:
        """The dtype rollouts hand it states in (it evaluates the SB3 network in float32)."""
        return torch.float64

    def forward(self, x: Tensor) -> Tensor:
        obs = torch.clamp(x.to(torch.float32), self.low, self.high)
        policy = self.network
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
        policy = self.network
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
        action, _ = self.network.predict(normalised, deterministic=True)
        return action

    def extra_repr(self) -> str:
        return f"algo={self.algo}"


class _BaselineMeta(BaseModel):
    """baseline.json: what lqrl reads of it is the algorithm."""

    model_config = ConfigDict(extra="allow", frozen=True)

    algo: Literal["sac", "td3", "ppo"]


def load_baseline(path: str | Path) -> tuple[BaselinePolicy, dict[str, Any], Any]:
    """(policy, baseline.json, config) of a `lqrl baseline` run folder (or its model.zip),
    every file read and validated through `lqrl.inputs` before the policy is built; anything
    missing or damaged is an `InputError` naming the file."""
    from lqrl.config import load_config

    path = Path(path)
    folder = path.parent if path.suffix == ".zip" else path
    meta = read_json(folder / "baseline.json", "baseline.json", FILE_BYTES["json"], _BaselineMeta)
    cfg = load_config(folder / "config.json")
    norm = ObsNorm.read(folder / "obs_norm.json")
    network = load_model(meta.algo, folder / "model.zip")
    policy = BaselinePolicy(meta.algo, network, norm, cfg.plant.u_min, cfg.plant.u_max)
    return policy, meta.model_dump(), cfg
