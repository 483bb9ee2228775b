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


def _panels(fig) -> dict:
    """The figure's axes by their panel title."""
    return dict(sorted((ax.get_title(loc="left"), ax) for ax in fig.axes))


def _line(ax, label: str):
    (found,) = [line for line in ax.lines if line.get_label() == label]
    return found


def test_plots_draw_the_run_as_a_controls_paper_does(tmp_path):
    """Six panels: z; v_e and v_l on one axis; v_r on its own; V on a log axis; V_dot against
    the paper's bound -c V (hand-computed), the steps that break it marked; u with the config's
    limits dashed, the shield's steps shaded and its emergency braking marked; the title, a
    collision at the end of its step; one PNG and nothing else written."""
    log = hand_made_log()
    log["shield_active"] = [False, True, True, False]
    log["shield_emergency"] = [False, False, True, False]
    log.loc[3, "collided"] = True
    traj = log_trajectory(log)
    limits = (PAPER.config.plant.u_min, PAPER.config.plant.u_max)
    title = "cth on paper, seed 0"
    fig = simulation_figure(traj, title=title, candidate=PAPER.candidate, u_limits=limits)
    assert fig.get_suptitle() == title
    panels = _panels(fig)
    assert list(panels) == [
        "(a) spacing error",
        "(b) speeds",
        "(c) relative speed",
        "(d) Lyapunov function",
        "(e) decrease condition",
        "(f) control",
    ]
    z, speeds, relative, lyapunov, condition, control = panels.values()
    np.testing.assert_array_equal(_line(z, "z").get_ydata(), log["z"])
    np.testing.assert_array_equal(_line(speeds, "$v_e$ (ego)").get_ydata(), log["v_e"])
    np.testing.assert_array_equal(_line(speeds, "$v_l$ (lead)").get_ydata(), log["v_l"])
    np.testing.assert_array_equal(_line(relative, "$v_r$").get_ydata(), log["v_r"])
    assert [line.get_label() for line in relative.lines].count("$v_e$ (ego)") == 0
    np.testing.assert_array_equal(_line(lyapunov, "V").get_ydata(), log["V"])
    assert lyapunov.get_yscale() == "log"
    np.testing.assert_array_equal(_line(condition, r"$\dot V$").get_ydata(), log["V_dot"])
    (bound,) = [line for line in condition.lines if line.get_label().startswith("bound")]
    # -c V at c = 0.05 (the paper's budget is 0); V_dot breaks it at t = 0.1 and 0.3.
    np.testing.assert_allclose(bound.get_ydata(), [-0.525, -0.60375, -0.60375, -0.5])
    (broken,) = [line for line in condition.lines if line.get_label().startswith("condition")]
    np.testing.assert_allclose(broken.get_xdata(), [0.1, 0.3])
    assert "50%" in broken.get_label()
    np.testing.assert_array_equal(_line(control, "u").get_ydata(), log["u"])
    dashed = [line for line in control.lines if line.get_label().startswith("$u_{m")]
    assert [line.get_ydata()[0] for line in dashed] == [-3.0, 3.0] == list(limits)
    assert all(line.get_linestyle() == "--" for line in dashed)
    assert any(c.get_label() == "shield active" for c in control.collections)
    np.testing.assert_allclose(_line(control, "emergency braking").get_xdata(), [0.2])
    for ax in panels.values():
        collision = [line for line in ax.lines if line.get_label() == "_collision"]
        assert len(collision) == 1 and collision[0].get_xdata()[0] == pytest.approx(0.4)
    assert "collision" in [text.get_text() for text in z.texts]
    path = write_plots(traj, tmp_path / "simulation_plots.png", title=title)
    image = imageio.imread(path)
    assert image.shape[:2] == (750, 1100) and image.std() > 0
    assert [p.name for p in tmp_path.iterdir()] == ["simulation_plots.png"]
    plain = _panels(simulation_figure(log_trajectory(hand_made_log())))
    assert not plain["(f) control"].collections and not plain["(a) spacing error"].texts
    assert not [line for line in plain["(f) control"].lines if line.get_linestyle() == "--"]


def test_plots_draw_a_reference_run_behind_the_run():
    log = hand_made_log()
    reference = hand_made_log()
    reference["z"] = [0.5, 0.25, 0.0, 0.0]
    reference["u"] = [0.1, 0.2, 0.3, 0.4]
    fig = simulation_figure(log_trajectory(log), overlay=log_trajectory(reference))
    panels = _panels(fig)
    np.testing.assert_array_equal(
        _line(panels["(a) spacing error"], "LQR").get_ydata(), reference["z"]
    )
    np.testing.assert_array_equal(_line(panels["(f) control"], "LQR").get_ydata(), reference["u"])
    for title in ("(c) relative speed", "(d) Lyapunov function"):
        assert _line(panels[title], "LQR").get_linestyle() == "--"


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


def test_the_comparison_chart_puts_the_shield_on_the_same_line_and_seeds_as_an_iqm(tmp_path):
    """One line per controller: its shielded row an open diamond on the same line, a seed
    group one line at the IQM of its members (trimmed 25% each side, computed here with
    scipy) with its interval; collisions and the cost -return (log axis) drawn."""
    from scipy import stats

    from lqrl.compare import PLOT_KEYS
    from lqrl.results.plots import comparison_figure, plot_comparison

    shield = " + shield (certified V)"
    rows = []
    for on in (False, True):
        rows.append({"scenario": "paper", "controller": "lqr" + shield * on, "contender": "lqr",
                     "shielded": on, "rmse_z": 0.02, "return": -33.0, "collisions": 6 - 6 * on,
                     "min_gap": 9.0, "decrease_certified": 0.9})  # fmt: skip
    members = [f"quantum (seed-{k})" for k in range(5)]
    rmse = [0.05, 0.04, 0.30, 0.045, 0.041]
    for member, value in zip(members, rmse, strict=True):
        for on in (False, True):
            rows.append({"scenario": "paper", "controller": member + shield * on,
                         "contender": member, "shielded": on, "rmse_z": value + 0.01 * on,
                         "return": -40.0, "collisions": 1, "min_gap": 8.0,
                         "decrease_certified": 0.8})  # fmt: skip
    groups = {"quantum (5 seeds)": members}
    path = plot_comparison(rows, tmp_path / "comparison.png", PLOT_KEYS, groups=groups)
    assert imageio.imread(path).std() > 0
    axes = comparison_figure(rows, PLOT_KEYS, groups=groups).axes
    titles = [ax.get_title() for ax in axes]
    assert titles == ["RMSE_z [m]", "cost: -return", "collisions", "min gap [m]",
                      "decrease (certified V)"]  # fmt: skip
    assert [t.get_text() for t in axes[0].get_yticklabels()] == ["lqr", "quantum (5 seeds)"]
    assert axes[0].get_xscale() == axes[1].get_xscale() == "log"
    points = {}
    for container in axes[0].containers:
        line = container.lines[0]
        points[(float(line.get_ydata()[0]), line.get_marker())] = container
    ys = sorted({round(y) for y, _ in points})
    assert ys == [0, 1]  # both settings of a controller on its line
    by_marker = {m: [c for (y, mm), c in points.items() if mm == m] for m in ("o", "D")}
    assert len(by_marker["o"]) == len(by_marker["D"]) == 2
    group = next(c for (y, m), c in points.items() if round(y) == 1 and m == "o")
    centre = group.lines[0].get_xdata()[0]
    assert centre == pytest.approx(stats.trim_mean(rmse, 0.25))
    (bars,) = group.lines[2]
    low, high = bars.get_segments()[0][:, 0]
    assert low < centre < high
    lqr = next(c for (y, m), c in points.items() if round(y) == 0 and m == "o")
    assert not lqr.lines[2] and lqr.lines[0].get_xdata()[0] == 0.02
    cost = [c.lines[0].get_xdata()[0] for c in axes[1].containers]
    assert sorted(cost) == [33.0, 33.0, 40.0, 40.0]
