"""Figures over seeds: the interquartile mean and its bootstrap interval, and `lqrl compare`
grouping agents that differ only by their seed."""

import numpy as np
import pandas as pd
import pytest

from lqrl.cli import main
from lqrl.results.statistics import iqm, iqm_interval

pytestmark = pytest.mark.usefixtures("one_thread")


def test_iqm_is_the_mean_of_the_middle_half():
    # 8 values: the 2 lowest and the 2 highest go, whatever their size.
    assert iqm([100.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -50.0]) == pytest.approx(3.5)
    values = np.random.default_rng(0).normal(size=40)
    middle = np.sort(values)[10:30]
    assert iqm(values) == pytest.approx(float(middle.mean()), rel=1e-12)


def test_iqm_interval_is_seeded_and_brackets_the_iqm():
    values = np.random.default_rng(1).normal(2.0, 1.0, size=20)
    centre, low, high = iqm_interval(values)
    assert low < centre < high and (centre, low, high) == iqm_interval(values)
    wide = iqm_interval(values[:5])
    assert wide[2] - wide[1] > high - low  # fewer seeds, a wider interval
    assert iqm_interval([0.3, 0.3, 0.3]) == (0.3, 0.3, 0.3)
    assert iqm_interval([0.7]) == (0.7, 0.7, 0.7)


def test_compare_groups_seeds(tmp_path, capsys):
    short = ["--episodes", "2", "--set", "train.batch=4", "--set", "train.duration=1.0"]
    runs = []
    for seed in (0, 1, 2):
        out = tmp_path / f"seed-{seed}"
        assert main(["train", *short, "--seed", str(seed), "--out", str(out)]) == 0
        runs.append(str(out))
    other = tmp_path / "other-lr"
    assert main(["train", *short, "--set", "train.lr=0.05", "--out", str(other)]) == 0
    cmp = tmp_path / "cmp"
    flags = ["--scenarios", "paper", "--shield", "off", "--duration", "3", "--out", str(cmp)]
    assert main(["compare", "--agents", *runs, str(other), *flags]) == 0
    assert "Over seeds (interquartile mean" in capsys.readouterr().out
    rows = pd.read_csv(cmp / "comparison.csv")
    stats = pd.read_csv(cmp / "comparison_seeds.csv")
    assert list(stats.controller) == ["LQRL quantum, certified V, autograd (3 seeds)"]
    assert int(stats.seeds.iloc[0]) == 3
    members = rows[rows.controller.str.contains(r"\(seed-\d\)")]
    assert len(members) == 3
    # With 3 seeds, trimming 25% each side removes int(0.25 * 3) = 0 values: the IQM is the
    # plain mean of the member rows.
    for key in ("rmse_z", "return", "decrease_certified"):
        assert stats[key].iloc[0] == pytest.approx(members[key].mean(), rel=1e-12)
        assert stats[f"{key}_lo"].iloc[0] <= stats[key].iloc[0] <= stats[f"{key}_hi"].iloc[0]
    assert (cmp / "comparison_seeds.md").read_text().count("\n") == 3
    alone = tmp_path / "alone"
    assert main(["compare", "--agents", runs[0], *flags[:-1], str(alone)]) == 0
    assert not (alone / "comparison_seeds.csv").exists()


def test_compare_takes_a_population_folder_as_its_seed_group(tmp_path, capsys):
    short = ["--episodes", "2", "--set", "train.batch=4", "--set", "train.duration=1.0"]
    flags = ["--scenarios", "paper", "--shield", "off", "--duration", "3"]
    separate = []
    for seed in (0, 1, 2):
        out = tmp_path / "runs" / f"seed-{seed}"
        assert main(["train", *short, "--seed", str(seed), "--out", str(out)]) == 0
        separate.append(str(out))
    pop = tmp_path / "pop"
    assert main(["train", *short, "--seeds", "0:3", "--out", str(pop)]) == 0
    one, two = tmp_path / "cmp-runs", tmp_path / "cmp-pop"
    assert main(["compare", "--agents", *separate, *flags, "--out", str(one)]) == 0
    assert main(["compare", "--agents", str(pop), *flags, "--out", str(two)]) == 0
    capsys.readouterr()
    a, b = pd.read_csv(one / "comparison_seeds.csv"), pd.read_csv(two / "comparison_seeds.csv")
    assert list(b.controller) == ["LQRL quantum, certified V, autograd (3 seeds)"]
    pd.testing.assert_frame_equal(a, b)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "population.csv").write_text("seed\n")
    assert main(["compare", "--agents", str(empty), *flags, "--out", str(tmp_path / "c")]) == 2
    assert "a population folder without members" in capsys.readouterr().err
