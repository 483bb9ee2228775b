"""The ACC plant (eq. 1-4), lead scenarios and recorded profiles, rollouts, the Gymnasium env.

Importing this package registers the Gymnasium environment `lqrl/ACC-v0`.
"""

import gymnasium

from lqrl.envs.plant import Plant, PlantState, StepLog
from lqrl.envs.rollout import Controller, Trajectory, evaluate, format_table, rollout
from lqrl.envs.scenarios import (
    SCENARIOS,
    LeadProfile,
    Recording,
    load_recordings,
    make_episodes,
    ngsim_recordings,
    paper_lead,
    recorded_lead,
    time_grid,
)

ENV_ID = "lqrl/ACC-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="lqrl.envs.gym_env:ACCEnv")

__all__ = [
    "ENV_ID",
    "SCENARIOS",
    "Controller",
    "LeadProfile",
    "Plant",
    "PlantState",
    "Recording",
    "StepLog",
    "Trajectory",
    "evaluate",
    "format_table",
    "load_recordings",
    "make_episodes",
    "ngsim_recordings",
    "paper_lead",
    "recorded_lead",
    "rollout",
    "time_grid",
]
