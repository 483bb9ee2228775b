"""The trainer's house as its issue asks it: the run's data walk through lqrl/train/ in one
pass (no module entered from more than two call sites, `benchmarks/walk_train.py`) and no file
there is over about 400 lines."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _walk_module():
    spec = importlib.util.spec_from_file_location("walk_train", ROOT / "benchmarks/walk_train.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


SMALL = ["train.episodes=1", "train.batch=2", "train.duration=1", "train.region.samples=8"]


def _walk(argv: list[str]):
    for item in SMALL:
        argv += ["--set", item]
    return _walk_module().walk(argv)


def test_a_single_runs_data_enter_each_trainer_module_at_most_twice(tmp_path: Path) -> None:
    entries, returns, climbs = _walk(["train", "--grad", "autograd", "--out", str(tmp_path / "r")])
    # The walk reaches every room an update needs, from the trainer down to the update.
    for room in ("trainer", "build", "loop", "episodes", "update", "gradients", "objective"):
        assert entries[f"lqrl.train.{room}"] >= 1, room
    assert max(entries.values()) <= 2, dict(entries)
    assert sum(climbs.values()) == 0, dict(climbs)
    assert all(returns[name] == entries[name] - 1 for name in entries)


def test_a_populations_data_enter_each_trainer_module_at_most_twice(tmp_path: Path) -> None:
    argv = ["train", "--grad", "autograd", "--seeds", "0:2", "--workers", "1"]
    entries, _, climbs = _walk([*argv, "--out", str(tmp_path / "pop")])
    for room in ("trainer", "loop", "update", "population"):
        assert entries[f"lqrl.train.{room}"] >= 1, room
    assert max(entries.values()) <= 2, dict(entries)
    assert sum(climbs.values()) == 0, dict(climbs)


def test_no_trainer_file_is_over_400_lines() -> None:
    lengths = {p.name: len(p.read_text().splitlines()) for p in (ROOT / "lqrl/train").glob("*.py")}
    assert max(lengths.values()) <= 400, lengths
