"""Training (section III-F): the rollout objective (eq. 9-10), its three gradient estimators
(autograd, parameter-shift, finite differences) and the trainer behind `lqrl train`, one seed
or a population of seeds in one batched run: a pure update batched over members plus one loop
around it. The map of the modules, in the order data flows through them, is
`lqrl.train.trainer`'s docstring."""

from lqrl.train.gradients import (
    METHODS,
    Gradient,
    RowGradients,
    compare_methods,
    gradient,
    row_gradients,
)
from lqrl.train.objective import Objective, episode_objective
from lqrl.train.trainer import (
    LOG_COLUMNS,
    PopulationResult,
    StopReason,
    TrainResult,
    evaluate_policy,
    member_folder,
    parse_seeds,
    train,
    train_population,
)

__all__ = [
    "LOG_COLUMNS",
    "METHODS",
    "Gradient",
    "Objective",
    "PopulationResult",
    "RowGradients",
    "StopReason",
    "TrainResult",
    "compare_methods",
    "episode_objective",
    "evaluate_policy",
    "gradient",
    "member_folder",
    "parse_seeds",
    "row_gradients",
    "train",
    "train_population",
]
