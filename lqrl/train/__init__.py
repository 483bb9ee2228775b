"""Training (section III-F): the rollout objective (eq. 9-10), its three gradient estimators
(autograd, parameter-shift, finite differences) and the trainer behind `lqrl train`."""

from lqrl.train.gradients import METHODS, Gradient, gradient
from lqrl.train.objective import Summary, episode_objective, objective, summarize

__all__ = [
    "METHODS",
    "Gradient",
    "Summary",
    "episode_objective",
    "gradient",
    "objective",
    "summarize",
]
