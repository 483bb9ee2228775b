"""`lqrl robustness`: an agent's closed loop swept over shots and noise, with intervals over
seeds; its exact row is the comparison's, its intervals Student's, its bad input one line."""

import math

import pandas as pd
import pytest

from lqrl.cli import main
from lqrl.errors import InputError
from lqrl.robustness import doubling, interval, parse_noise_sweep, parse_shots

pytestmark = pytest.mark.usefixtures("one_thread")


def test_interval_is_students_t():
    mean, lo, hi = interval([1.0, 2.0, 3.0])
    # t(0.975, 2) = 4.302653 (tables); sd = 1, n = 3.
    half = 4.302653 / math.sqrt(3)
    assert (mean, lo, hi) == pytest.approx((2.0, 2.0 - half, 2.0 + half), rel=1e-6)
    assert interval([0.5]) == (0.5, 0.5, 0.5)
    assert interval([0.5, 0.5]) == (0.5, 0.5, 0.5)


def test_sweeps_parse_and_refuse():
    assert parse_shots("10,1000,exact").values == (10, 1000, None)
    sweep = parse_noise_sweep("depolarizing=0:0.1", points=6)
    assert sweep.axis == "depolarizing"
    assert sweep.values == pytest.approx((0.0, 0.02, 0.04, 0.06, 0.08, 0.1))
    assert parse_noise_sweep("readout=0,0.05").values == (0.0, 0.05)
    for text, message in (
        ("bitflip=0:0.1", "with a channel of depolarizing"),
        ("depolarizing=0.1:0", "LO < HI"),
        ("depolarizing=0:2", r"in \[0, 1\]"),
        ("depolarizing", "CHANNEL=LO:HI"),
    ):
        with pytest.raises(InputError, match=message):
            parse_noise_sweep(text)
    for text in ("0", "ten", "100,-1", "1e3"):
        with pytest.raises(InputError, match="counts >= 1 or exact"):
            parse_shots(text)


def test_doubling_finds_the_first_setting():
    rows = [("exact", 0.04), (10_000, 0.05), (1000, 0.07), (100, 0.2), (10, 0.5)]
    table = pd.DataFrame(
        {"axis": "shots", "value": v, "scenario": "paper", "figure": "rmse_z", "mean": m}
        for v, m in rows
    )
    assert doubling(table, "shots").startswith("doubles at 100 (0.2 m")
    assert doubling(table[~table.value.isin([100, 10])], "shots").startswith("does not double")


def test_robustness_command(default_agents, tmp_path, capsys):
    agent = str(default_agents["runs"] / "quantum")
    out = tmp_path / "rob"
    args = ["robustness", "--agent", agent, "--duration", "4", "--out", str(out)]
    sweep = [
        "--shots-sweep",
        "50,exact",
        "--noise-sweep",
        "depolarizing=0,0.05",
        "--shot-seeds",
        "3",
    ]
    assert main([*args, *sweep]) == 0
    printed = capsys.readouterr().out
    assert "shots: paper's RMSE_z" in printed and "depolarizing: paper's RMSE_z" in printed
    table = pd.read_csv(out / "robustness.csv")
    assert set(table.scenario) == {"paper", "hard-brake"}
    sampled = table[(table.axis == "shots") & (table.value == "50")]
    assert set(sampled.seeds) == {3}
    assert bool(((sampled.lo <= sampled["mean"]) & (sampled["mean"] <= sampled.hi)).all())
    exact = table[(table.axis == "shots") & (table.value == "exact")]
    assert set(exact.seeds) == {1} and bool((exact.lo == exact.hi).all())
    # The exact row is the comparison's, and the noise axis's 0 is the same closed loop.
    cmp = tmp_path / "cmp"
    flags = ["--scenarios", "paper", "--shield", "off", "--duration", "4", "--out", str(cmp)]
    assert main(["compare", "--agents", agent, *flags]) == 0
    rows = pd.read_csv(cmp / "comparison.csv")
    ours = rows[rows.controller.str.startswith("LQRL")].iloc[0]
    rmse = exact[(exact.scenario == "paper") & (exact.figure == "rmse_z")]["mean"].iloc[0]
    assert rmse == pytest.approx(ours.rmse_z, rel=1e-12)
    zero = table[(table.axis == "depolarizing") & (table.value == "0.0")]
    noisy = table[(table.axis == "depolarizing") & (table.value == "0.05")]
    assert list(zero["mean"]) == pytest.approx(list(exact["mean"]), rel=1e-12)
    assert not (list(noisy["mean"]) == pytest.approx(list(zero["mean"])))
    assert (out / "robustness.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main([*args, "--overwrite"]) == 2
    assert "give --shots-sweep, --noise-sweep, --mismatch or several" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--noise-sweep", "bitflip=0:1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--noise-sweep" in err and "\n" not in err
    missing = ["robustness", "--agent", str(tmp_path / "none"), "--shots", "10"]
    assert main([*missing, "--out", str(tmp_path / "r2")]) == 2
    assert "--agent " in capsys.readouterr().err
    # A classical controller has no circuit to sweep shots over: --mismatch only.
    classical = ["robustness", "--controller", "lqr", "--shots", "10"]
    assert main([*classical, "--out", str(tmp_path / "r3")]) == 2
    assert "give --agent" in capsys.readouterr().err


def test_a_mismatch_sweep_runs_every_plant_as_one_rollout(tmp_path, capsys):
    """The LQR over lag and brake gain: every setting's rows with intervals over seeds, the
    values inside the shield's bounds collision-free behind it and the one outside marked."""
    out = tmp_path / "mm"
    args = ["robustness", "--controller", "lqr", "--mismatch", "tau=0.1:0.7,brake_gain=0.8"]
    args += ["--points", "3", "--seeds", "2", "--duration", "6", "--out", str(out)]
    args += ["--scenarios", "paper,emergency"]
    assert main(args) == 0
    table = pd.read_csv(out / "robustness.csv")
    assert set(table.axis) == {"tau", "brake_gain"} and set(table.seeds) == {2}
    assert sorted(set(table.value)) == pytest.approx([0.1, 0.4, 0.7, 0.8])
    within = table[table.within_bounds]
    assert (
        set(within.value) == {0.1, 0.4, 0.8} and not table[table.value == 0.7].within_bounds.any()
    )
    behind = within[within.figure == "shielded_collisions"]
    assert (behind["mean"] == 0).all() and (behind.hi == 0).all()
    assert (within[within.figure == "min_gap"]["mean"] >= 2.0).all()
    assert (table.lo <= table["mean"] + 1e-12).all() and (table["mean"] <= table.hi + 1e-12).all()
    printed = capsys.readouterr().out
    assert "tau 0.7 (outside the shield's bounds)" in printed
    assert (out / "mismatch.png").stat().st_size > 10_000
    for bad, message in (
        ("tau=0.5:0.1", "LO < HI"),
        ("lag=0:1", "an axis of tau, delay"),
        ("tau=0:1,tau=0:2", "tau is given twice"),
        ("delay=0:3", "values must lie in [0, 2]"),
    ):
        code = main(["robustness", "--controller", "lqr", "--mismatch", bad, "--out", str(out)])
        assert code == 2 and message in capsys.readouterr().err
