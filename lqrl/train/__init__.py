"""Training (section III-F): the rollout objective (eq. 9-10), its three gradient estimators
(autograd, parameter-shift, finite differences) and the trainer behind `lqrl train`."""

from lqrl.train.gradients import METHODS, Gradient, compare_methods, gradient
from lqrl.train.objective import Objective, episode_objective
from lqrl.train.trainer import LOG_COLUMNS, StopReason, TrainResult, evaluate_policy, train

__all__ = [
    "LOG_COLUMNS",
    "METHODS",
    "Gradient",
    "Objective",
    "StopReason",
    "TrainResult",
    "compare_methods",
    "episode_objective",
    "evaluate_policy",
    "gradient",
    "train",
]
