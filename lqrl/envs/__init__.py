"""The ACC task: the model of eq. 1-4 (`dynamics`), the reward (eq. 9), the plant, lead
scenarios and recorded profiles, rollouts, the scene renderer and the Gymnasium env, single
and native vector.

Importing this package registers the Gymnasium environment `lqrl/ACC-v0`.
"""

from lqrl.envs.dynamics import ErrorDynamics
from lqrl.envs.gym_env import ACCEnv
from lqrl.envs.plant import Plant, PlantState, StepLog
from lqrl.envs.reward import Reward
from lqrl.envs.rollout import Controller, Trajectory, rollout
from lqrl.envs.scenarios import (
    SCENARIOS,
    Episodes,
    InitialStates,
    LeadProfile,
    Mixture,
    Recording,
    Scenario,
    load_recordings,
    ngsim_recordings,
    paper_lead,
    recorded_lead,
    time_grid,
)
from lqrl.envs.vector_env import ACCVectorEnv
from lqrl.registration import ENV_ID, register_envs

register_envs()

__all__ = [
    "ENV_ID",
    "SCENARIOS",
    "ACCEnv",
    "ACCVectorEnv",
    "Controller",
    "Episodes",
    "ErrorDynamics",
    "InitialStates",
    "LeadProfile",
    "Mixture",
    "Plant",
    "PlantState",
    "Recording",
    "Reward",
    "Scenario",
    "StepLog",
    "Trajectory",
    "load_recordings",
    "ngsim_recordings",
    "paper_lead",
    "recorded_lead",
    "rollout",
    "time_grid",
]
