"""Configs from JSON and plain data, validated, with every refusal as one line.

`load_config` reads a JSON file, `config_from_dict` validates plain data, `update_config` returns a
config with some fields changed and validated again (pydantic's `model_copy(update=...)` would skip
validation); all raise `InputError` with one line (`lqrl.config.validation`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from lqrl.config.overrides import apply_overrides
from lqrl.config.schema import Config
from lqrl.config.validation import validated
from lqrl.errors import InputError, shorten
from lqrl.inputs import parse_json, read_text
from lqrl.limits import FILE_BYTES

__all__ = ["MAX_CONFIG_BYTES", "config_from_dict", "load_config", "update_config", "upgrade"]

MAX_CONFIG_BYTES = FILE_BYTES["config"]
"""The largest config file read [bytes]; the embedded default is under 3 kB of JSON."""


def config_from_dict(data: Mapping[str, Any]) -> Config:
    """Validate a plain dict into a `Config` (a whole config written by lqrl 0.1 as it meant
    then, `upgrade`); bad input raises `InputError` with one line."""
    return validated(upgrade(data), "config")


SECTIONS_0_1 = ("plant", "scenario", "lyapunov", "reward", "controllers", "policy", "train")
"""The sections of a whole config as lqrl 0.1 wrote it."""


def upgrade(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """A whole config written by an older lqrl with the fields added since set to what it did.

    Written by lqrl 0.1 (every section present, a shield section without `ego_decel`): the
    shield braked no harder than plant.u_min and enforced the Lyapunov decrease, training had
    no scenario mixture and no barrier term. Written before 0.4 (every 0.1 section present, a
    policy section of exactly 0.3's fields, so without `overshoot`): eq. 15's squashing as it
    stands, and no region term unless the config names one. Written before 0.6 (every 0.1
    section present, a plant section of exactly 0.5's fields, so without the vehicle): the
    ideal actuator, exact sensors, the shield for that plant alone, no randomised training
    vehicles. Anything else is returned as it is."""
    data = _before_0_6(_before_0_4(data))
    shield = (
        data.get("lyapunov", {}).get("shield") if isinstance(data.get("lyapunov"), dict) else None
    )
    whole = set(data) == set(SECTIONS_0_1)
    if not whole or not isinstance(shield, dict) or "ego_decel" in shield:
        return data
    plant, train = data.get("plant"), data.get("train")
    if not isinstance(plant, dict) or not isinstance(train, dict):
        return data
    u_min = plant.get("u_min", Config().plant.u_min)
    first = {"ego_decel": -u_min if isinstance(u_min, int | float) else u_min, "decrease": True}
    return _merged(
        dict(data),
        {"lyapunov": {"shield": first}, "train": {"mixture": None, "barrier": 0.0}},
    )


POLICY_0_3 = (
    "kind",
    "input_scale",
    "n_layers",
    "entangler",
    "encoding_scale",
    "init",
    "init_spread",
    "s0",
    "b0",
    "hidden",
    "mlp_init_gain",
)
"""Every field of the policy section as lqrl 0.1 to 0.3 wrote it (a dump, not a hand-written
section, which takes today's defaults)."""


def _before_0_4(data: Mapping[str, Any]) -> Mapping[str, Any]:
    policy, train = data.get("policy"), data.get("train")
    whole = set(SECTIONS_0_1) <= set(data)
    if not whole or not isinstance(policy, dict) or set(policy) != set(POLICY_0_3):
        return data
    changes: dict[str, Any] = {"policy": {"overshoot": 0.0}}
    if isinstance(train, dict) and "region" not in train:
        changes["train"] = {"region": None}
    return _merged(dict(data), changes)


PLANT_0_5 = ("dt", "h", "d0", "u_min", "u_max", "duration", "init")
"""Every field of the plant section as lqrl 0.1 to 0.5 wrote it (before the vehicle)."""

IDEAL_VEHICLE = {
    "plant": {
        "actuator": {"tau": 0.0, "delay": 0.0, "drive_gain": 1.0, "brake_gain": 1.0},
        "sensors": {"gap": 0.0, "v_r": 0.0, "v_e": 0.0, "bias": [0.0, 0.0, 0.0]},
    },
    "lyapunov": {"shield": {"bounds": None}},
    "controllers": {"pid": {"tf": 0.0}},
    "train": {"mismatch": None},
}
"""What a config written before the vehicle meant: the ideal actuator, exact sensors, the
shield for that plant alone, an unfiltered PID, no randomised vehicles in training."""


def _before_0_6(data: Mapping[str, Any]) -> Mapping[str, Any]:
    plant = data.get("plant")
    whole = set(SECTIONS_0_1) <= set(data)
    if not whole or not isinstance(plant, dict) or set(plant) != set(PLANT_0_5):
        return data
    # The dumped shield keeps its own braking (0.1's, without one, gets it from `upgrade`).
    return _merged(dict(data), IDEAL_VEHICLE)


def _merged(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict | None):
            out[key] = _merged(out.get(key) or {}, value)
        else:
            out[key] = value
    return out


def update_config(config: Config, changes: Mapping[str, Any], source: str = "config") -> Config:
    """`config` with the nested `changes` applied, e.g. {"plant": {"duration": 5.0}}, validated
    again as a whole; a section given as None is replaced, a mapping merged into it."""
    return validated(_merged(config.model_dump(), changes), source)


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> Config:
    """Read a JSON config (or the default when `path` is None), then apply `--set` overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        name = shorten(str(path))
        data = parse_json(read_text(path, "config", MAX_CONFIG_BYTES), name)
        if not isinstance(data, dict):
            raise InputError(f"{name}: a config is a JSON object, got {type(data).__name__}")
        data = dict(upgrade(data))
        validated(data, name)
    return apply_overrides(config_from_dict(data), overrides)
