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
