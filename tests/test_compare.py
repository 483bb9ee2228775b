"""`lqrl compare` (Table II extended): rows that order and label, the LQR beating the floor,
the recorded human follower's numbers, and bad input refused with nothing written."""

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from lqrl.cli import main
from lqrl.compare import HUMAN, human_follower_row, load_contenders
from lqrl.config import Config, apply_overrides
from lqrl.train import train
from tests.helpers import IDEAL_PATH

DATA = Path(__file__).resolve().parents[1] / "lqrl" / "data" / "ngsim_i80"


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    """Two tiny trained runs: the quantum policy (certified V) and the MLP, one update each."""
    root = tmp_path_factory.mktemp("agents")
    tiny = ["train.episodes=1", "train.batch=2", "train.duration=0.5"]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for name, extra in (("quantum", []), ("mlp", ["policy.kind=mlp"])):
            train(apply_overrides(Config(), [*tiny, *extra]), root / name, progress=False)
    finally:
        torch.set_num_threads(threads)
    return root


def test_agents_are_labelled_from_their_checkpoint_and_ordered(agents):
    labels = [c.label for c in load_contenders([agents / "quantum", agents / "mlp" / "agent.pt"])]
    assert labels == [
        "classical MLP, certified V, autograd (mlp)",
        "LQRL quantum, certified V, autograd (quantum)",
    ]


def test_compare_on_a_tiny_setting_lqr_beats_zero(agents, tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "--agents", str(agents / "quantum"), str(agents / "mlp")]
    argv += ["--scenarios", "paper", "--duration", "4", "--out", str(out)]
    # On the ideal plant, where the LQR meets the certified condition at every step.
    assert main([*argv, "--config", IDEAL_PATH]) == 0
    printed = capsys.readouterr().out
    assert printed == (out / "comparison.md").read_text()
    assert sorted(p.name for p in out.iterdir()) == [
        "comparison.csv",
        "comparison.md",
        "comparison.png",
        "lqrl-run.json",
    ]
    frame = pd.read_csv(out / "comparison.csv").set_index("controller")
    assert list(frame.index[:2]) == ["zero", "zero + shield (certified V)"]
    assert len(frame) == 12 and (frame["episodes"] == 1).all()
    assert frame.index[-1] == "LQRL quantum, certified V, autograd (quantum) + shield (certified V)"
    lqr, zero = frame.loc["LQR"], frame.loc["zero"]
    assert lqr["rmse_z"] < zero["rmse_z"] and lqr["return"] > zero["return"]
    assert lqr["collisions"] == 0 and lqr["decrease_certified"] == 1.0


def _human_by_hand(pairs: pd.DataFrame) -> tuple[float, float, float]:
    """(min gap, mean |a|, jerk RMS) of the follower, per profile at its 0.1 s step."""
    accel, jerk = [], []
    for _, one in pairs.groupby("profile_id"):
        a = one["v_f"].diff().to_numpy()[1:] / 0.1
        accel.append(a)
        jerk.append(np.diff(a) / 0.1)
    flat = np.concatenate(accel)
    return pairs["gap"].min(), np.abs(flat).mean(), np.sqrt((np.concatenate(jerk) ** 2).mean())


def test_human_follower_row_on_ngsim_is_the_recording(tmp_path, capsys):
    pairs = pd.read_csv(DATA / "ngsim_i80_follower_pairs.csv")
    meta = pd.read_csv(DATA / "ngsim_i80_profiles_meta.csv").set_index("profile_id")
    one = pairs[pairs["profile_id"] == "i80_121"]
    assert main(["compare", "--scenarios", "ngsim:i80_121", "--shield", "off", "--out",
                 str(tmp_path)]) == 0  # fmt: skip
    assert "| ngsim:i80_121 | 1 | human (NGSIM follower) | n/a |" in capsys.readouterr().out
    frame = pd.read_csv(tmp_path / "comparison.csv")
    assert frame["controller"].tolist() == ["zero", "PID", "CTH", "LQR", HUMAN]
    human = frame.iloc[-1]
    gap, accel, jerk = _human_by_hand(one)
    assert human["min_gap"] == pytest.approx(gap) == meta.loc["i80_121", "gap_min"]
    assert human["mean_abs_u"] == pytest.approx(accel, rel=1e-9)
    assert human["jerk_rms"] == pytest.approx(jerk, rel=1e-9)
    for key in ("rmse_z", "return", "collisions", "decrease_paper", "decrease_certified"):
        assert math.isnan(human[key])
    # All eleven pooled: the tightest recorded gap is 2.2 m (i80_2121).
    pooled = human_follower_row("ngsim")
    gap, accel, jerk = _human_by_hand(pairs)
    assert pooled["episodes"] == 11 and pooled["min_gap"] == pytest.approx(2.2)
    assert pooled["mean_abs_u"] == pytest.approx(accel)
    assert pooled["jerk_rms"] == pytest.approx(jerk)
    assert human_follower_row("paper") is None


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--agent", "{tmp}/nowhere"], "no such run folder or agent.pt"),
        (["--agent", "{tmp}/notes.txt"], "not a readable lqrl checkpoint"),
        (["--scenario", "paper,bogus"], "--scenario bogus: scenario.name: unknown scenario"),
        (["--scenario", "ngsim:i80_0"], "unknown NGSIM profile 'i80_0'"),
        (["--scenario", " , "], "expected a comma-separated list of scenarios"),
        (["--agent", "{agents}/quantum", "--set", "plant.h=1.5"], "trained with plant.h = 1.2"),
        (["--agent", "{agents}/mlp", "--set", "reward.w_a=0.2"], "trained with another reward"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_written(argv, message, agents, tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not a checkpoint\n")
    out = tmp_path / "out" / "cmp"
    argv = [arg.format(tmp=tmp_path, agents=agents) for arg in argv]
    assert main(["compare", *argv, "--duration", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("lqrl compare: error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_compare_rows_do_not_depend_on_its_workers():
    """compare's tasks (certificates, margins, rollouts) give the same rows, bit for bit, on
    forked workers as in one process."""
    from lqrl.compare import classical_contenders, compare
    from lqrl.config import load_config
    from lqrl.experiment import Experiment

    cfg = load_config(IDEAL_PATH)
    contenders = classical_contenders(Experiment(cfg))
    args = (contenders, ["paper", "hard-brake"], cfg)
    kwargs = {"duration": 2.0, "episodes": 2, "progress": False}
    alone, forked = compare(*args, workers=1, **kwargs), compare(*args, workers=2, **kwargs)
    assert [row["controller"] for row in forked] == [row["controller"] for row in alone]
    assert len(alone) == 2 * 2 * len(contenders)
    for one, other in zip(alone, forked, strict=True):
        assert one.keys() == other.keys()
        for key, value in one.items():
            same = value == other[key] or (value != value and other[key] != other[key])
            assert same, (one["scenario"], one["controller"], key, value, other[key])
