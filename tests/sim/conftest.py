"""Shared fixtures: short classical runs, so every simulation test stays fast."""

import pytest
import torch

from lqrl.config import Config, load_config
from lqrl.envs import Trajectory, rollout
from lqrl.experiment import Experiment


def run(controller: str, overrides: list[str]) -> tuple[Config, Trajectory]:
    """The config and the float64 trajectory of one classical controller."""
    experiment = Experiment(load_config(None, overrides))
    x0, lead = experiment.evaluation.draw(dtype=torch.float64)
    with torch.no_grad():
        traj = rollout(experiment.controller(controller), experiment.plant, x0, lead)
    return experiment.config, traj


CRASH = [
    "plant.duration=5",
    'scenario.name="hard-brake"',
    "scenario.hard_brake.decel=[5,5]",
    "scenario.hard_brake.t_brake=[0.5,0.5]",
]
"""The zero controller behind a lead braking at 5 m/s^2 from 0.5 s: a collision near 4 s."""


@pytest.fixture(scope="session")
def crash() -> tuple[Config, Trajectory]:
    return run("zero", CRASH)
