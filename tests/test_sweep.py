"""`lqrl sweep`: config fields x seed populations on a local Ray, reruns that skip finished
trials, and specs refused before Ray starts."""

import json
import os

import pandas as pd
import pytest
import torch

from lqrl import sweep as sweep_module
from lqrl.cli import main
from lqrl.config import apply_overrides
from lqrl.sweep import load_spec, plan, run_sweep
from lqrl.train import train_population

TINY = ["train.episodes=2", "train.duration=1.0", "train.batch=4", "plant.duration=2.0"]


def _spec(tmp_path, **fields) -> str:
    spec = {
        "name": "tiny",
        "description": "Four trials of two seeds.",
        "set": TINY,
        "grid": {"train.lr": [0.05, 0.1], "policy.encoding_scale": [1.0, 1.5]},
        "seeds": "0:2",
        **fields,
    }
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    return str(path)


def test_a_four_trial_sweep_runs_on_local_ray_and_a_rerun_skips_all(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    spec, out = _spec(tmp_path), tmp_path / "sweep"
    # Ctrl-C while the trials run: the tasks are cancelled, Ray is shut down, the folder kept.
    real_start = sweep_module._start_ray

    def interrupted_start(address):
        started = real_start(address)

        def wait(*args, **kwargs):
            raise KeyboardInterrupt

        monkeypatch.setattr(started, "wait", wait)
        return started

    monkeypatch.setattr(sweep_module, "_start_ray", interrupted_start)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, out)
    assert not ray.is_initialized()
    assert json.loads((out / "lqrl-run.json").read_text())["kind"] == "sweep"
    monkeypatch.undo()
    first = run_sweep(spec, out)
    assert not ray.is_initialized() and sweep_module.LOOPBACK not in os.environ
    assert first.ran + first.skipped == 4 and first.ran >= 1
    members = pd.read_csv(out / "sweep.csv")
    assert len(members) == 8 and set(members["seed"]) == {0, 1}
    assert (members["episodes"] == 2).all() and (members["stop"] == "completed").all()
    ranked = first.ranked["rmse_z"].tolist()
    assert ranked == sorted(ranked) and len(ranked) == 4
    text = (out / "sweep.md").read_text()
    assert text.count("| train.lr=") == 4 and "IQM" not in text.split("|")[0]
    assert (out / "sweep.png").stat().st_size > 1000
    # A trial trained by a Ray worker is the population trained here.
    trial = first.trials[0]
    here = train_population(trial.config, trial.seeds, progress=False)
    on_ray = pd.read_csv(out / "trials" / trial.key / "population.csv")
    pd.testing.assert_frame_equal(here.summary, on_ray, check_dtype=False)

    def no_ray(address):
        raise AssertionError("a rerun of a finished sweep started Ray")

    monkeypatch.setattr(sweep_module, "_start_ray", no_ray)
    before = (out / "sweep.csv").read_bytes()
    again = run_sweep(spec, out)
    assert (again.ran, again.skipped) == (0, 4)
    assert (out / "sweep.csv").read_bytes() == before


def test_an_unfinished_trial_is_resumed(tmp_path, monkeypatch) -> None:
    pytest.importorskip("ray")
    spec = _spec(tmp_path, grid={"train.lr": [0.05]})
    (trial,) = plan(*load_spec(spec))
    out = tmp_path / "sweep"
    folder = out / "trials" / trial.key
    short = apply_overrides(trial.config, ["train.episodes=1"])
    train_population(short, trial.seeds, folder, progress=False)
    (out / "lqrl-run.json").write_text(json.dumps({"kind": "sweep", "entries": ["trials"]}))
    result = run_sweep(spec, out)
    assert (result.ran, result.skipped) == (1, 0)
    whole = train_population(trial.config, trial.seeds, progress=False)
    for k, seed in enumerate(trial.seeds):
        resumed = torch.load(folder / f"seed-{seed}/agent.pt", weights_only=True)["theta"]
        assert torch.equal(resumed, whole.members[k].policy.theta())


def test_random_search_draws_the_same_trials_from_its_seed(tmp_path) -> None:
    space = {
        "train.lr": {"log_uniform": [0.01, 0.3]},
        "policy.init_spread": {"uniform": [0.0, 0.2]},
        "train.grad": {"choice": ["autograd", "fd"]},
    }
    spec = _spec(tmp_path, grid=None, random={"samples": 5, "seed": 3, "space": space})
    trials = plan(*load_spec(spec))
    assert [t.key for t in trials] == [t.key for t in plan(*load_spec(spec))]
    assert len({t.key for t in trials}) == 5
    for t in trials:
        assert 0.01 <= t.values["train.lr"] <= 0.3 and t.config.train.lr == t.values["train.lr"]
        assert 0.0 <= t.config.policy.init_spread <= 0.2
        assert t.config.train.grad in ("autograd", "fd")


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"grid": {"train.lrr": [0.1]}}, "train.lrr"),
        ({"grid": {"train.lr": []}}, "grid.train.lr: an empty list"),
        ({"grid": {"train.lr": [0.1, -1.0]}}, "train.lr"),
        (
            {"random": {"samples": 1, "space": {"train.lr": {"uniform": [0.01, 0.1]}}}},
            "a grid or a random search, one of them",
        ),
        ({"seeds": "4:2"}, "--seeds 4:2"),
        ({"metric": "speed"}, "metric"),
        ({"color": "red"}, "color"),
    ],
)
def test_a_bad_spec_is_one_line_exit_2_before_ray_starts(
    tmp_path, capsys, monkeypatch, fields, message
) -> None:
    def no_ray(address):
        raise AssertionError("Ray started for a bad spec")

    monkeypatch.setattr(sweep_module, "_start_ray", no_ray)
    spec = _spec(tmp_path, **fields)
    assert main(["sweep", spec, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("address", ["localhost", "ray://host", "http://h:1"])
def test_a_bad_address_is_refused(tmp_path, capsys, address) -> None:
    assert main(["sweep", _spec(tmp_path), "--address", address]) == 2
    assert "--address: expected auto or ray://HOST:PORT" in capsys.readouterr().err
