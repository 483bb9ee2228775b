"""Table I metrics on a hand-made log against hand-computed numbers, the Fig. 4 plots, the
comparison table, and `lqrl analyze`."""

import json
import math

import imageio.v2 as imageio
import pandas as pd
import pytest

from lqrl.analysis import (
    METRICS,
    comparison_markdown,
    format_metrics,
    metrics,
    write_comparison,
    write_plots,
)
from lqrl.cli import main
from lqrl.config import Config, LyapunovConfig
from lqrl.errors import InputError
from lqrl.lyapunov import make_candidate
from lqrl.sim import write_log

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


PAPER = make_candidate(Config(lyapunov=LyapunovConfig(candidate="paper")))


def test_metrics_of_a_hand_made_log():
    values = metrics(hand_made_log(), PAPER)
    assert list(values) == KEYS == [key for key, *_ in METRICS]
    assert values == pytest.approx(EXPECTED, rel=1e-12)
    slower = make_candidate(Config(lyapunov=LyapunovConfig(candidate="paper", c=0.02)))
    assert metrics(hand_made_log(), slower)["lyapunov_decrease_share"] == 0.75  # -0.21, -0.2415


def test_a_log_of_another_candidate_is_refused():
    log = hand_made_log()
    log.loc[2, "V"] = 3.0
    with pytest.raises(InputError, match=r"row 3: V = 3 is not the V of the config's Paper"):
        metrics(log, PAPER, source="run.csv")
    certified = make_candidate(Config(lyapunov=LyapunovConfig(candidate="certified")))
    with pytest.raises(InputError, match="CertifiedCandidate"):
        metrics(hand_made_log(), certified)


def test_the_table_names_every_metric_with_its_unit():
    text = format_metrics(EXPECTED)
    assert "RMSE_z" in text and "1.5 m" in text and "jerk RMS" in text and "50.0%" in text
    assert len(text.splitlines()) == len(KEYS)


def test_plots_are_a_png_with_three_panels(tmp_path):
    log = hand_made_log()
    log["shield_active"] = [False, True, True, False]
    log.loc[3, "collided"] = True
    path = write_plots(log, tmp_path / "simulation_plots.png")
    image = imageio.imread(path)
    assert image.shape[0] > 300 and image.shape[1] > 300 and image.std() > 0
    assert [p.name for p in tmp_path.iterdir()] == ["simulation_plots.png"]


def test_comparison_markdown_csv_and_bar_plot(tmp_path):
    rows = [
        {"scenario": "paper", "controller": "zero", "rmse_z": 41.3, "mean_abs_u": 0.0,
         "min_gap": 29.0, "collisions": 0, "return": -1.0e6, "lyapunov_decrease_share": 0.227},
        {"scenario": "paper", "controller": "lqr", "rmse_z": 0.0217, "mean_abs_u": 0.624,
         "min_gap": 19.3, "collisions": 0, "return": -300.0, "lyapunov_decrease_share": 0.37},
        {"scenario": "ngsim", "controller": "human", "mean_abs_u": 0.5, "min_gap": 8.0,
         "jerk_rms": 1.25},
    ]  # fmt: skip
    table = comparison_markdown(rows).splitlines()
    assert table[0].startswith("| scenario | controller | RMSE_z [m] |")
    assert table[3] == "| paper | lqr | 0.0217 | 0.624 | 19.30 | 0 | -300.0 | 37.0% | n/a |"
    assert table[4] == "| ngsim | human | n/a | 0.500 | 8.00 | n/a | n/a | n/a | 1.250 |"
    paths = write_comparison(rows, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "comparison.csv",
        "comparison.md",
        "comparison.png",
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
