"""The results layer: Table I metrics on a hand-made log against hand-computed numbers, the
same registry on rollouts, the Fig. 4 plots, the one table formatter, and `lqrl analyze`."""

import json
import math

import imageio.v2 as imageio
import numpy as np
import pandas as pd
import pytest

from lqrl.cli import main
from lqrl.compare import write_outputs
from lqrl.config import Config, LyapunovConfig, apply_overrides
from lqrl.control import ZeroController
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.results import (
    ANALYZE,
    METRICS,
    check_candidate,
    markdown,
    measure,
    measure_rows,
    simulation_figure,
    text_view,
    write_plots,
)
from lqrl.sim import log_trajectory, write_log
from tests.helpers import run

KEYS = [
    "rmse_z",
    "mean_abs_u",
    "mean_V_dot",
    "final_V",
    "duration",
    "max_abs_z",
    "min_gap",
    "collided",
    "jerk_rms",
    "lyapunov_decrease_share",
]


def hand_made_log() -> pd.DataFrame:
    """Four steps of dt = 0.1 s; the numbers below are worked out by hand from it. V is the
    paper's 1/2 (z^2 + 0.6 v_r^2 + 0.05 v_e^2), so it is analysed with the paper's candidate."""
    return pd.DataFrame(
        {
            "t": [0.0, 0.1, 0.2, 0.3],
            "z": [1.0, -2.0, 2.0, 0.0],
            "v_r": [0.0, 0.5, -0.5, 0.0],
            "v_e": [20.0, 20.0, 20.0, 20.0],
            "u": [0.0, 1.0, -1.0, 0.5],
            "a_l": [0.0, 0.0, 0.0, 0.0],
            "V": [10.5, 12.075, 12.075, 10.0],
            "V_dot": [-0.53, -0.6, -1.0, 0.3],
            "d": [10.0, 9.0, 8.0, 7.0],
            "v_l": [10.0, 10.0, 10.0, 10.0],
            "collided": [False, False, False, False],
        }
    )


EXPECTED = {
    "rmse_z": 1.5,  # sqrt((1 + 4 + 4 + 0) / 4)
    "mean_abs_u": 0.625,  # (0 + 1 + 1 + 0.5) / 4
    "mean_V_dot": -0.4575,  # (-0.53 - 0.6 - 1.0 + 0.3) / 4
    "final_V": 10.0,
    "duration": 0.4,  # 4 steps of 0.1 s
    "max_abs_z": 2.0,
    "min_gap": 6.0,  # after the last step: 7 + 0.1 (10 - 20)
    "collided": False,
    "jerk_rms": math.sqrt(725 / 3),  # du / dt = 10, -20, 15 m/s^3
    "lyapunov_decrease_share": 0.5,  # -c V = -0.525, -0.60375, -0.60375, -0.5 at c = 0.05
}


PAPER = Experiment(Config(lyapunov=LyapunovConfig(candidate="paper")))


def test_metrics_of_a_hand_made_log():
    values = measure(log_trajectory(hand_made_log()), ANALYZE, PAPER.judges)
    assert list(values) == KEYS == list(ANALYZE)
    assert values == pytest.approx(EXPECTED, rel=1e-12)
    slower = Experiment(Config(lyapunov=LyapunovConfig(candidate="paper", c=0.02)))
    traj = log_trajectory(hand_made_log())
    assert measure(traj, ["lyapunov_decrease_share"], slower.judges) == {
        "lyapunov_decrease_share": 0.75  # -0.21, -0.2415
    }


def test_the_shield_metrics_of_a_hand_made_log():
    """How often the shield acted and braked beyond u_min, its peak deceleration and jerk."""
    log = hand_made_log()
    log["u"] = [0.0, -2.0, -8.0, 0.5]
    log["shield_active"] = [False, True, True, False]
    log["shield_emergency"] = [False, False, True, False]
    keys = ["shield_share", "emergency_share", "shield_peak_decel", "shield_jerk"]
    assert measure(log_trajectory(log), keys) == pytest.approx(
        # du / dt = -20, -60, 85 m/s^3, every step touching a shielded one
        {"shield_share": 0.5, "emergency_share": 0.25, "shield_peak_decel": 8.0, "shield_jerk": 85}
    )
    quiet = measure(log_trajectory(hand_made_log()), keys)
    assert quiet == {k: 0.0 for k in keys}


def test_the_registry_pools_a_batch_of_episodes():
    """Means over all counted steps of all episodes, extremes and counts over episodes, against
    the same figures worked out from the trajectory's tensors."""
    cfg = apply_overrides(Config(), ["scenario.name=hard-brake", "plant.duration=12"])
    experiment = Experiment(cfg)
    traj = run(ZeroController(), cfg, 6)
    alive = traj.alive
    assert not alive.all() and alive.any(0).all()  # collisions cut some episodes short
    values = measure(traj, METRICS, experiment.judges)
    assert values["episodes"] == 6
    assert values["rmse_z"] == pytest.approx(float(traj.z[alive].pow(2).mean().sqrt()))
    assert values["mean_abs_u"] == 0.0
    assert values["collisions"] == int(traj.collided[-1].sum()) > 0 and values["collided"]
    assert values["min_gap"] == pytest.approx(float(traj.d_final.min()))
    assert values["return"] == pytest.approx(float(traj.reward.sum(0).mean()))
    assert values["max_abs_z"] == pytest.approx(float(traj.z[alive].abs().max()))
    assert values["duration"] == pytest.approx(float(alive.sum()) / 6 * 0.05)
    paper = experiment.judges.paper.decreasing(traj.state(), traj.u, traj.a_l)
    assert values["decrease_paper"] == pytest.approx(float(paper[alive].double().mean()))
    assert values["violation_share"] == pytest.approx(1 - values["lyapunov_decrease_share"])


def test_each_groups_figures_are_the_registrys_on_its_episodes():
    """`measure_rows` of three groups of episodes (a population's members, some cut short by
    collisions) against `measure` of each group's slice."""
    cfg = apply_overrides(Config(), ["scenario.name=hard-brake", "plant.duration=12"])
    judges = Experiment(cfg).judges
    traj = run(ZeroController(), cfg, 6)
    keys = ("return", "L_stab", "rmse_z", "violation_share")
    rows = measure_rows(traj, keys, judges, 3)
    for k in range(3):
        alone = measure(traj.select(slice(2 * k, 2 * k + 2)), keys, judges)
        for key in keys:
            assert float(rows[key][k]) == pytest.approx(alone[key], rel=1e-12, abs=1e-15), key
    assert len({float(v) for v in rows["rmse_z"]}) == 3


def test_a_log_of_another_candidate_is_refused():
    log = hand_made_log()
    log.loc[2, "V"] = 3.0
    with pytest.raises(InputError, match=r"row 3: V = 3 is not the V of the config's Paper"):
        check_candidate(log_trajectory(log), PAPER.candidate, source="run.csv")
    certified = Experiment(Config(lyapunov=LyapunovConfig(candidate="certified")))
    with pytest.raises(InputError, match="CertifiedCandidate"):
        check_candidate(log_trajectory(hand_made_log()), certified.candidate)


def test_the_table_names_every_metric_with_its_unit():
    text = text_view(EXPECTED, ANALYZE)
    assert "RMSE_z" in text and "1.5 m" in text and "jerk RMS" in text and "50.0%" in text
    assert len(text.splitlines()) == len(KEYS)


def test_plots_are_fig_4_of_the_log(tmp_path):
    """Three panels holding the log's z, v_r and v_e, V_dot and u; the shield's steps shaded,
    the collision marked at the end of its step; one PNG and nothing else written."""
    log = hand_made_log()
    log["shield_active"] = [False, True, True, False]
    log.loc[3, "collided"] = True
    traj = log_trajectory(log)
    fig = simulation_figure(traj)
    ax_z, ax_v, ax_l, ax_u = fig.axes
    np.testing.assert_array_equal(ax_z.lines[0].get_ydata(), log["z"])
    np.testing.assert_array_equal(ax_v.lines[0].get_ydata(), log["v_r"])
    np.testing.assert_array_equal(ax_v.lines[1].get_ydata(), log["v_e"])
    np.testing.assert_array_equal(ax_l.lines[0].get_ydata(), log["V_dot"])
    np.testing.assert_array_equal(ax_u.lines[0].get_ydata(), log["u"])
    collision = [line for line in ax_z.lines if line.get_linestyle() == "--"]
    assert len(collision) == 1 and collision[0].get_xdata()[0] == pytest.approx(0.4)
    assert any(c.get_label() == "shield active" for c in ax_l.collections)
    assert "collision" in [text.get_text() for text in ax_z.texts]
    path = write_plots(traj, tmp_path / "simulation_plots.png")
    image = imageio.imread(path)
    assert image.shape[:2] == (800, 800) and image.std() > 0
    assert [p.name for p in tmp_path.iterdir()] == ["simulation_plots.png"]
    plain = simulation_figure(log_trajectory(hand_made_log()))
    assert not plain.axes[2].collections and not plain.axes[0].texts


def test_comparison_markdown_csv_and_bar_plot(tmp_path):
    rows = [
        {"scenario": "paper", "controller": "zero", "rmse_z": 41.3, "mean_abs_u": 0.0,
         "min_gap": 29.0, "collisions": 0, "return": -1.0e6, "lyapunov_decrease_share": 0.227},
        {"scenario": "paper", "controller": "lqr", "rmse_z": 0.0217, "mean_abs_u": 0.624,
         "min_gap": 19.3, "collisions": 0, "return": -300.0, "lyapunov_decrease_share": 0.37},
        {"scenario": "ngsim", "controller": "human", "mean_abs_u": 0.5, "min_gap": 8.0,
         "jerk_rms": 1.25},
    ]  # fmt: skip
    keys = ["scenario", "controller", "rmse_z", "mean_abs_u", "min_gap", "collisions", "return"]
    keys += ["lyapunov_decrease_share", "jerk_rms"]
    table = markdown(rows, keys).splitlines()
    assert table[0].startswith("| scenario | controller | RMSE_z [m] |")
    assert table[1] == "|---|---|---:|---:|---:|---:|---:|---:|---:|"
    assert table[3] == "| paper | lqr | 0.0217 | 0.624 | 19.30 | 0 | -300.0 | 37.0% | n/a |"
    assert table[4] == "| ngsim | human | n/a | 0.500 | 8.00 | n/a | n/a | n/a | 1.250 |"
    out = tmp_path / "cmp"
    paths = write_outputs(rows, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cmp"]
    assert sorted(p.name for p in out.iterdir()) == [
        "comparison.csv",
        "comparison.md",
        "comparison.png",
        "lqrl-run.json",
    ]
    frame = pd.read_csv(paths["csv"])
    assert frame["controller"].tolist() == ["zero", "lqr", "human"]
    assert math.isnan(frame.loc[2, "return"]) and frame.loc[1, "rmse_z"] == 0.0217
    assert imageio.imread(paths["png"]).std() > 0


def test_analyze_prints_json_or_a_table_and_writes_plots(tmp_path, capsys):
    path = write_log(hand_made_log(), tmp_path / "simulation_log.csv")
    paper = ["--set", "lyapunov.candidate=paper"]
    assert main(["analyze", str(path), "--json", *paper]) == 0
    values = json.loads(capsys.readouterr().out)
    assert list(values) == KEYS and values == pytest.approx(EXPECTED, rel=1e-12)
    assert main(["analyze", str(path), "--plots", *paper, "--set", "lyapunov.c=0.02"]) == 0
    out = capsys.readouterr().out
    assert "75.0%" in out and "RMSE_z" in out
    assert (tmp_path / "simulation_plots.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (None, "no such log file"),
        ("t,z\n0,1\n", "missing column(s)"),
        ("not,a\ncsv,\x00\n", "missing column(s)"),
    ],
)
def test_analyze_refuses_bad_logs_with_one_line(tmp_path, capsys, text, message):
    path = tmp_path / "log.csv"
    if text is not None:
        path.write_text(text)
    assert main(["analyze", str(path), "--plots"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "log_plots.png").exists()
