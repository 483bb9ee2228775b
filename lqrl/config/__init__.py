"""Configuration: the pydantic schema (`schema`), JSON loading and validated updates
(`loading`), the command line's `--set` language (`overrides`) and the one-line refusals they
share (`validation`)."""

from lqrl.config.loading import config_from_dict, load_config, update_config
from lqrl.config.overrides import apply_overrides
from lqrl.config.schema import (
    Config,
    ControllersConfig,
    CTHGains,
    CutInConfig,
    EmergencyConfig,
    ExecutionConfig,
    GradMethod,
    HardBrakeConfig,
    InitialCondition,
    InitRanges,
    LyapunovConfig,
    NoiseConfig,
    PIDGains,
    PlantConfig,
    PolicyConfig,
    RandomLeadConfig,
    RegionConfig,
    RewardConfig,
    ScenarioConfig,
    ShieldConfig,
    StopAndGoConfig,
    TrainConfig,
)
from lqrl.config.validation import format_validation_error

__all__ = [
    "CTHGains",
    "Config",
    "ControllersConfig",
    "CutInConfig",
    "EmergencyConfig",
    "ExecutionConfig",
    "GradMethod",
    "HardBrakeConfig",
    "InitRanges",
    "InitialCondition",
    "LyapunovConfig",
    "NoiseConfig",
    "PIDGains",
    "PlantConfig",
    "PolicyConfig",
    "RandomLeadConfig",
    "RegionConfig",
    "RewardConfig",
    "ScenarioConfig",
    "ShieldConfig",
    "StopAndGoConfig",
    "TrainConfig",
    "apply_overrides",
    "config_from_dict",
    "format_validation_error",
    "load_config",
    "update_config",
]
