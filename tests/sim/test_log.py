"""The rollout log: its columns, its values against the trajectory, the CSV round trip, and
refusals of malformed files."""

import json

import numpy as np
import pandas as pd
import pytest

from lqrl.config import load_config
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.results import ANALYZE, measure
from lqrl.sim import (
    END_COLUMNS,
    LOG_COLUMNS,
    SHIELD_COLUMNS,
    log_trajectory,
    read_log,
    trajectory_log,
    write_log,
)
from lqrl.sim.run import simulate
from tests.helpers import metric
from tests.sim.conftest import CRASH, run


def test_log_holds_the_trajectory_step_by_step():
    _, traj = run("pid", ["plant.duration=2"])
    log = trajectory_log(traj)
    assert tuple(log.columns) == (*LOG_COLUMNS, *END_COLUMNS)
    assert len(log) == 40
    for name in LOG_COLUMNS:
        np.testing.assert_array_equal(log[name].to_numpy(), getattr(traj, name)[:, 0].numpy())
    assert log["collided"].dtype == bool
    # Each step ends where the next begins; the last where the rollout ended.
    np.testing.assert_array_equal(log["d_end"].to_numpy()[:-1], log["d"].to_numpy()[1:])
    assert log["d_end"].iloc[-1] == traj.d_final[0].item()


def test_csv_round_trip_is_exact(tmp_path):
    _, traj = run("lqr", ["plant.duration=2", "lyapunov.shield.enabled=true"])
    log = trajectory_log(traj, shield=True)
    assert tuple(log.columns) == (*LOG_COLUMNS, *END_COLUMNS, *SHIELD_COLUMNS)
    path = write_log(log, tmp_path / "simulation_log.csv")
    header = path.read_text().splitlines()[0]
    assert header == ",".join((*LOG_COLUMNS, "d_end", "shield_active", "shield_emergency"))
    pd.testing.assert_frame_equal(read_log(path), log)
    assert [p.name for p in tmp_path.iterdir()] == ["simulation_log.csv"]  # no temporary left


def test_a_collision_ends_the_log_and_shows_in_the_metrics(crash):
    _, traj = crash
    log = trajectory_log(traj)
    assert bool(traj.collided[-1, 0]) and len(log) < traj.z.shape[0]
    assert log["collided"].tolist() == [False] * (len(log) - 1) + [True]
    values = measure(log_trajectory(log), ANALYZE[:-1])
    assert values["collided"] is True
    assert values["min_gap"] == pytest.approx(metric(traj, "min_gap"), abs=1e-12)
    assert values["min_gap"] <= 0.0
    for key in ("rmse_z", "mean_abs_u", "jerk_rms", "max_abs_z", "duration", "final_V"):
        assert values[key] == pytest.approx(metric(traj, key), rel=1e-12, abs=1e-12), key


def test_a_collision_runs_log_and_metrics_tell_one_story(tmp_path):
    """The log of a run that collides ends with the gap it collided at, which is the smallest
    gap metrics.json reports, and it lasts as long as metrics.json says (issue: the log ended at
    +0.242 m with collided = 1 where metrics.json said -0.377 m)."""
    experiment = Experiment(load_config(None, CRASH))
    result = simulate(experiment.controller("zero"), experiment, tmp_path / "run", video=False)
    log = read_log(tmp_path / "run" / "simulation_log.csv")
    written = json.loads((tmp_path / "run" / "metrics.json").read_text())
    last = log.iloc[-1]
    assert written["collided"] is True and bool(last["collided"])
    assert last["d"] > 0.0 >= last["d_end"]  # the collision happens within the last step
    assert written["min_gap"] == last["d_end"] == min(log["d"].min(), log["d_end"].min())
    # The same gap by hand: the Euler step of eq. 2 from the last row's gap and speeds.
    dt = experiment.plant.dt
    assert last["d_end"] == pytest.approx(last["d"] + dt * (last["v_l"] - last["v_e"]), abs=1e-9)
    assert written["duration"] == pytest.approx(last["t"] + dt, abs=1e-12)
    assert written == pytest.approx(result.metrics)


def test_an_older_log_without_the_end_gap_is_measured_from_its_last_row(crash):
    _, traj = crash
    log = trajectory_log(traj).drop(columns=list(END_COLUMNS))
    values = measure(log_trajectory(log), ANALYZE[:-1])
    assert values["min_gap"] == pytest.approx(metric(traj, "min_gap"), abs=1e-12)


def _log_text(rows: list[str]) -> str:
    head = ",".join(LOG_COLUMNS)
    return "\n".join([head, *rows]) + "\n"


GOOD = "0.0,0,0,20,0,0,0,0,29,20,0"
SECOND = "0.05,0,0,20,0,0,0,0,29,20,0"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t,z\n0,1\n0.1,2\n", "missing column(s) v_r, v_e, u, a_l, V, V_dot, d, v_l, collided"),
        (_log_text([GOOD]), "needs at least 2 rows"),
        (_log_text([GOOD, SECOND.replace(",29,", ",abc,")]), "row 2 (line 3), column 'd'"),
        (_log_text([GOOD, SECOND.replace(",29,", ",nan,")]), "not a finite number"),
        (_log_text([GOOD, SECOND[:-1] + "2"]), "column 'collided': expected 0 or 1"),
        (_log_text([GOOD, SECOND, SECOND]), "row 3 (line 4), column 't': time steps"),
        ("", "cannot read as CSV"),
    ],
)
def test_malformed_logs_are_refused_with_row_and_column(tmp_path, text, message):
    path = tmp_path / "log.csv"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        read_log(path)
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_a_missing_log_is_refused(tmp_path):
    with pytest.raises(InputError, match="no such log file"):
        read_log(tmp_path / "nope.csv")
