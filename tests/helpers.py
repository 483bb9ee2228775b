"""Small shortcuts the tests share: episodes and rollouts of a config, and a controller
differentiable in its gains."""

from __future__ import annotations

from pathlib import Path

import torch

from lqrl.config import Config, load_config
from lqrl.control.base import MemorylessController
from lqrl.envs import Controller, LeadProfile, Trajectory, rollout
from lqrl.experiment import Experiment
from lqrl.results import measure

F64 = torch.float64

ROOT = Path(__file__).resolve().parents[1]

IDEAL_PATH = str(ROOT / "configs" / "ideal.json")

IDEAL = load_config(IDEAL_PATH)
"""The embedded default on the paper's ideal plant (configs/ideal.json: no actuator lag or
delay, exact sensors, the shield for that plant): what lqrl 0.5's default was, and what the
figures quoted for it were measured on."""


def episodes(
    cfg: Config, batch: int | None = None, dtype: torch.dtype = F64
) -> tuple[Experiment, torch.Tensor, LeadProfile]:
    """The experiment of `cfg` and its seeded evaluation episodes."""
    experiment = Experiment(cfg)
    x0, lead = experiment.evaluation.draw(batch, dtype=dtype)
    return experiment, x0, lead


def run(
    controller: Controller,
    cfg: Config,
    batch: int | None = None,
    *,
    shield: bool | None = None,
    dtype: torch.dtype = F64,
) -> Trajectory:
    """`controller` on the evaluation episodes of `cfg` (shielded as configured, or `shield`)."""
    experiment, x0, lead = episodes(cfg, batch, dtype)
    plant = experiment.plant if shield is None else experiment.plant_with(shield)
    return rollout(controller, plant, x0, lead)


def metric(traj: Trajectory, key: str, experiment: Experiment | None = None) -> float:
    """One metric of a trajectory (pooled over its episodes)."""
    judges = None if experiment is None else experiment.judges
    return measure(traj, [key], judges)[key]


class Gains(MemorylessController):
    """u = k_z z + k_vr v_r with gains k [2], a tensor the rollout is differentiable in."""

    def __init__(self, k: torch.Tensor) -> None:
        super().__init__()
        self.k = k

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., 0] * self.k[0] + x[..., 1] * self.k[1]


def write_baseline(folder, algo: str = "sac", net_arch=(8, 8)) -> None:
    """An untrained Stable-Baselines3 agent written as `lqrl baseline` writes its run folder
    (model.zip, obs_norm.json, baseline.json, config.json; no learning curve): a valid folder to
    forge hostile copies from in well under a second."""
    import json
    from pathlib import Path

    import gymnasium as gym
    from stable_baselines3 import PPO, SAC, TD3

    from lqrl.baselines.policy import ObsNorm
    from lqrl.files import write_json

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    env = gym.make("lqrl/ACC-v0", config=Config())
    cls = {"sac": SAC, "td3": TD3, "ppo": PPO}[algo]
    extra = {"buffer_size": 10} if algo != "ppo" else {"n_steps": 8, "batch_size": 8}
    model = cls("MlpPolicy", env, policy_kwargs={"net_arch": list(net_arch)}, seed=0, **extra)
    model.save(folder / "model.zip")
    norm = ObsNorm((0.0, 0.0, 20.0), (100.0, 4.0, 25.0), 1e-8, 10.0)
    norm.write(folder / "obs_norm.json")
    write_json({"algo": algo, "steps": 0, "seed": 0}, folder / "baseline.json")
    (folder / "config.json").write_text(json.dumps(Config().model_dump(mode="json")))
