"""Config: the embedded default is Table III; bad input is one line naming field and bounds."""

import json

import pytest

from lqrl.cli import main
from lqrl.config import Config, apply_overrides, config_from_dict, load_config, update_config
from lqrl.errors import InputError
from lqrl.experiment import Experiment


def test_default_keeps_table_iii_for_plant_and_lyapunov_constants() -> None:
    cfg = Config()
    p, ly = cfg.plant, cfg.lyapunov
    assert (p.dt, p.h, p.d0, p.u_min, p.u_max, p.duration) == (0.05, 1.2, 5.0, -3.0, 3.0, 30.0)
    assert (ly.beta, ly.gamma, ly.lam, ly.c) == (0.6, 0.05, 2.0, 0.05)
    assert (p.init.z0, p.init.v_r0, p.init.v_e0) == (0.0, 0.0, 20.0)
    # The candidate is one of the listed departures from Table III (configs/paper.json has it).
    assert ly.candidate == "certified" and not ly.shield.enabled


def test_json_round_trip(tmp_path) -> None:
    cfg = apply_overrides(
        Config(), ["plant.init.ranges.z0=[-2, 2]", "lyapunov.shield.enabled=true"]
    )
    path = tmp_path / "cfg.json"
    path.write_text(cfg.model_dump_json(indent=2))
    assert load_config(path) == cfg
    assert load_config(path, ["plant.dt=0.1"]).plant.dt == 0.1


def test_override_values_parse_as_json_else_string() -> None:
    cfg = apply_overrides(
        Config(), ["scenario.name=hard-brake", "scenario.seed=7", 'scenario.profile="17"']
    )
    assert (cfg.scenario.name, cfg.scenario.seed, cfg.scenario.profile) == ("hard-brake", 7, "17")
    with pytest.raises(InputError, match=r"scenario\.profile: Input should be a valid string"):
        apply_overrides(Config(), ["scenario.profile=17"])


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("plant.dt=-1", "plant.dt: Input should be greater than 0 (got -1)"),
        ("plant.dtt=1", "--set plant.dtt: unknown key; did you mean plant.dt"),
        ("plant.u_max=50", "plant.u_max: Input should be less than or equal to 20"),
        ("lyapunov.candidate=mine", "lyapunov.candidate: Input should be 'paper' or 'certified'"),
        ("lyapunov.c=abc", "lyapunov.c: Input should be a valid number"),
        ("plant.init.z0=-40", "initial gap d = z0 + d0 + h v_e0 = -11 m must be > 0"),
        ("plant.init.ranges.z0=[3, 1]", "z0: low 3.0 must not exceed high 1.0"),
        (
            "lyapunov.shield.lead_decel=2",
            "lead_decel 2.0 must be >= lyapunov.shield.ego_decel 10.0 x bounds.brake_gain 0.8",
        ),
        ("lyapunov.shield.ego_decel=2", "ego_decel 2.0 must be >= -plant.u_min 3.0"),
        ("controllers.pid.kd=0.9", "controllers.pid.kd 0.9 must be < 1 / plant.h"),
        ("plant.duration=0.01", "duration 0.01 s is shorter than one step"),
        ("nope.x=1", "--set nope.x: unknown key"),
        ("plant.dt.x=1", "plant.dt is not a section"),
        ("plant.dt", "expected section.field=value"),
    ],
)
def test_bad_overrides_are_one_line(override: str, expected: str) -> None:
    with pytest.raises(InputError) as info:
        apply_overrides(Config(), [override])
    message = str(info.value)
    assert expected in message
    assert "\n" not in message


def test_bad_files(tmp_path) -> None:
    with pytest.raises(InputError, match=r"missing\.json: no such config"):
        load_config(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text('{"plant": {"dt": 0.05,}\n}')
    with pytest.raises(InputError, match=r"broken.json: invalid JSON at line 1"):
        load_config(broken)
    typo = tmp_path / "typo.json"
    typo.write_text(json.dumps({"reward": {"w_z": -1}}))
    with pytest.raises(InputError, match=r"typo.json: reward.w_z: .*greater than or equal to 0"):
        load_config(typo)
    with pytest.raises(InputError, match=r"config: lyapunov\.lam"):
        config_from_dict({"lyapunov": {"lam": -1}})


def test_update_config_validates_the_result() -> None:
    cfg = update_config(Config(), {"plant": {"duration": 5.0, "init": {"ranges": {"z0": [-1, 1]}}}})
    assert cfg.plant.duration == 5.0 and cfg.plant.init.ranges.z0 == (-1.0, 1.0)
    assert cfg.plant.init.ranges.v_e0 == (20.0, 20.0)  # a section given in part is merged
    with pytest.raises(InputError, match=r"^config: plant\.duration: .*less than or equal to 3600"):
        update_config(Config(), {"plant": {"duration": 5000.0}})
    with pytest.raises(InputError, match=r"plant\.dtt: unknown field"):
        update_config(Config(), {"plant": {"dtt": 1.0}})


def test_training_episodes_are_checked_like_the_plant_s() -> None:
    """When training asks for them: a config that only simulates is not refused for them."""
    cfg = apply_overrides(Config(), ["train.init.z0=[-40, 2]"])
    with pytest.raises(InputError, match=r"train\.init: the initial gap .* = -17 m must be > 0"):
        _ = Experiment(cfg).training
    with pytest.raises(InputError, match=r"train\.duration 0\.01 s is shorter than one step"):
        apply_overrides(Config(), ["train.duration=0.01"])


def test_gradcheck_steps_past_the_duration_limit_are_refused(capsys) -> None:
    assert main(["gradcheck", "--horizon", "100000"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "gradcheck --horizon: train.duration" in err
