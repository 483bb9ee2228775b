"""The rollout log: its columns, its values against the trajectory, the CSV round trip, and
refusals of malformed files."""

import numpy as np
import pandas as pd
import pytest

from lqrl.errors import InputError
from lqrl.results import ANALYZE, measure
from lqrl.sim import (
    LOG_COLUMNS,
    SHIELD_COLUMNS,
    log_trajectory,
    read_log,
    trajectory_log,
    write_log,
)
from tests.helpers import metric
from tests.sim.conftest import run


def test_log_holds_the_trajectory_step_by_step():
    _, traj = run("pid", ["plant.duration=2"])
    log = trajectory_log(traj)
    assert tuple(log.columns) == LOG_COLUMNS
    assert len(log) == 40
    for name in LOG_COLUMNS:
        np.testing.assert_array_equal(log[name].to_numpy(), getattr(traj, name)[:, 0].numpy())
    assert log["collided"].dtype == bool


def test_csv_round_trip_is_exact(tmp_path):
    _, traj = run("lqr", ["plant.duration=2", "lyapunov.shield.enabled=true"])
    log = trajectory_log(traj, shield=True)
    assert tuple(log.columns) == (*LOG_COLUMNS, *SHIELD_COLUMNS)
    path = write_log(log, tmp_path / "simulation_log.csv")
    header = path.read_text().splitlines()[0]
    assert header == ",".join((*LOG_COLUMNS, "shield_active", "shield_emergency"))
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
