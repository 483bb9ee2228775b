"""Classical deep-RL baselines: Stable-Baselines3 agents trained on `lqrl/ACC-v0` through the
native vector env (`vec_env`), their deterministic policies as lqrl controllers (`policy`) and
the trainer behind `lqrl baseline` (`train`). Stable-Baselines3 is imported only here, and only
when a baseline is trained or loaded."""

from lqrl.baselines.policy import ALGOS, BaselinePolicy, ObsNorm, load_baseline

__all__ = ["ALGOS", "BaselinePolicy", "ObsNorm", "load_baseline"]
