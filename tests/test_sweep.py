"""`lqrl sweep`: config fields x seed populations on a local Ray, reruns that skip finished
trials, and specs refused before Ray starts."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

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


def _terminate_when_training(out: Path, running: threading.Event, family: list, begun: str) -> None:
    """Send this process SIGTERM once a trial other than `begun` trains under `out` (while
    `running`), noting the processes below it first."""
    import psutil

    deadline = time.monotonic() + 120
    while running.is_set() and time.monotonic() < deadline:
        started = [p for p in out.glob("trials/*/seed-1/agent.pt") if begun not in str(p)]
        if started:
            family += psutil.Process().children(recursive=True)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        time.sleep(0.05)


def test_a_four_trial_sweep_runs_on_local_ray_and_a_rerun_skips_all(tmp_path, monkeypatch, capsys):
    """Four trials on a local Ray, one of them begun before (it is resumed): SIGTERM while
    they train is exit 143 in one line, with every Ray process gone (U3: exit 134 with Ray's C++
    stack dumps) and the folder kept; RAY_ADDRESS=auto does not make a local sweep join a
    cluster (U1); the rerun completes the sweep, a second one skips every trial."""
    ray = pytest.importorskip("ray")
    spec, out = _spec(tmp_path), tmp_path / "sweep"
    trial = plan(*load_spec(spec))[0]
    short = apply_overrides(trial.config, ["train.episodes=1"])
    train_population(short, trial.seeds, out / "trials" / trial.key, progress=False)
    (out / "lqrl-run.json").write_text(json.dumps({"kind": "sweep", "entries": ["trials"]}))
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    # A SIGTERM that came late (after the command) must not end the test run.
    previous = signal.signal(signal.SIGTERM, lambda *_: None)
    running, family = threading.Event(), []
    running.set()
    watcher = threading.Thread(
        target=_terminate_when_training, args=(out, running, family, trial.key)
    )
    watcher.start()
    try:
        code = main(["sweep", spec, "--out", str(out)])
    finally:
        running.clear()
        watcher.join()
        signal.signal(signal.SIGTERM, previous)
    err = capsys.readouterr().err
    assert code == 143 and family, err
    assert err.splitlines()[-1] == "lqrl sweep: terminated; earlier results are as they were"
    assert not _gone(family, within=10)
    assert not ray.is_initialized()
    assert json.loads((out / "lqrl-run.json").read_text())["kind"] == "sweep"
    first = run_sweep(spec, out)
    assert not ray.is_initialized() and sweep_module.LOOPBACK not in os.environ
    assert os.environ["RAY_ADDRESS"] == "auto"
    assert first.ran + first.skipped == 4 and first.ran >= 1
    members = pd.read_csv(out / "sweep.csv")
    assert len(members) == 8 and set(members["seed"]) == {0, 1}
    assert (members["episodes"] == 2).all() and (members["stop"] == "completed").all()
    ranked = first.ranked["rmse_z"].tolist()
    assert ranked == sorted(ranked) and len(ranked) == 4
    text = (out / "sweep.md").read_text()
    assert text.count("| train.lr=") == 4 and "IQM" not in text.split("|")[0]
    assert (out / "sweep.png").stat().st_size > 1000
    # A trial resumed by a Ray worker (twice) is the population trained here in one go.
    here = train_population(trial.config, trial.seeds, progress=False)
    on_ray = pd.read_csv(out / "trials" / trial.key / "population.csv")
    pd.testing.assert_frame_equal(here.summary, on_ray, check_dtype=False)
    for k, seed in enumerate(trial.seeds):
        resumed = torch.load(
            out / "trials" / trial.key / f"seed-{seed}/agent.pt", weights_only=True
        )
        assert torch.equal(resumed["theta"], here.members[k].policy.theta())

    def no_ray(address):
        raise AssertionError("a rerun of a finished sweep started Ray")

    monkeypatch.setattr(sweep_module, "_start_ray", no_ray)
    before = (out / "sweep.csv").read_bytes()
    again = run_sweep(spec, out)
    assert (again.ran, again.skipped) == (0, 4)
    assert (out / "sweep.csv").read_bytes() == before


def test_a_trial_killed_in_its_first_checkpoint_trains_again(tmp_path, capsys) -> None:
    """A trial's task killed with the sweep's Ray (SIGKILL: no clean-up) while writing its
    first checkpoints leaves member files and no manifest: the rerun refused the folder as
    "files lqrl did not write". Now the trial trains again, to what a fresh run gives, and a
    user's file beside the members still makes the folder not lqrl's."""
    (trial,) = plan(*load_spec(_spec(tmp_path, grid={"train.lr": [0.05]})))
    config = trial.config.model_dump(mode="json")
    begun = tmp_path / "begun"
    train_population(trial.config, trial.seeds, begun, progress=False)
    killed = tmp_path / "killed"
    (killed / "seed-1").mkdir(parents=True)
    for name in ("agent.pt", "agent.npy", "config.json"):
        (killed / "seed-1" / name).write_bytes((begun / "seed-1" / name).read_bytes())
    refused = ["train", "--seeds", "0:2", "--out", str(killed)]
    refused += [item for setting in TINY for item in ("--set", setting)]
    assert main(refused) == 2
    assert "already holds a population run" in capsys.readouterr().err
    sweep_module._train_trial(config, trial.seeds, str(killed), 10)
    assert (killed / "population.csv").read_bytes() == (begun / "population.csv").read_bytes()
    for seed in trial.seeds:
        member = f"seed-{seed}/agent.npy"
        assert (killed / member).read_bytes() == (begun / member).read_bytes()
    mine = tmp_path / "mine"
    (mine / "seed-1").mkdir(parents=True)
    (mine / "seed-1" / "agent.pt").write_bytes((begun / "seed-1" / "agent.pt").read_bytes())
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(Exception, match="holds files lqrl did not write"):
        sweep_module._train_trial(config, trial.seeds, str(mine), 10)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt", "seed-1"]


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


@pytest.mark.parametrize("address", ["localhost", "ray://host", "http://h:1", "ray://h:99999"])
def test_a_bad_address_is_refused(tmp_path, capsys, address) -> None:
    assert main(["sweep", _spec(tmp_path), "--address", address]) == 2
    assert "--address: expected auto or ray://HOST:PORT" in capsys.readouterr().err


def _search(distribution: dict) -> dict:
    return {"grid": None, "random": {"samples": 1, "space": {"train.lr": distribution}}}


def _no_ray(monkeypatch) -> None:
    def no_ray(address):
        raise AssertionError("Ray started")

    monkeypatch.setattr(sweep_module, "_start_ray", no_ray)


def _one_line(capsys, code: int, *expected: str) -> str:
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for text in expected:
        assert text in err, err
    return err


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        # W2: train.seed is each member's own; a grid over it trained the same agents twice.
        ({"grid": {"train.seed": [1, 2]}}, "train.seed: a sweep does not vary train.seed"),
        (
            {"grid": None, "random": {"samples": 2, "space": {"train.seed": {"choice": [1, 2]}}}},
            "train.seed: a sweep does not vary",
        ),
        ({"set": [*TINY, "train.seed=3"]}, "a sweep does not vary train.seed"),
        # C2: the error formatter's KeyError, and numpy's on low > high.
        (
            {
                "grid": None,
                "random": {"samples": 1, "space": {"train.lr": {"log_uniform": [0, 0.3]}}},
            },
            "0 < low < high",
        ),
        (
            {
                "grid": None,
                "random": {"samples": 1, "space": {"train.lr": {"uniform": [0.3, 0.1]}}},
            },
            "low < high",
        ),
        (
            {"grid": None, "random": {"samples": 1, "space": {"train.lr": {"normal": [0, 1]}}}},
            "expected one of {uniform, log_uniform, choice",
        ),
        # U9: an empty grid ran one unnamed trial, exit 0.
        ({"grid": {}}, "grid: no fields to vary"),
        # H3: 8 fields x 10 values were built in memory, 10^8 trials.
        (
            {
                "grid": {f"reward.w_{k}": [0.1 * i for i in range(10)] for k in "zvua"}
                | {f"plant.{k}": [1.0 + i for i in range(10)] for k in ("d0", "h", "u_max")}
                | {"train.lr": [0.01 * (i + 1) for i in range(10)]}
            },
            "10 x 10 x 10 x 10 x 10 x 10 x 10 x 10 = 100,000,000 trials, more than the 10,000",
        ),
        # H6 and U9: a trial whose population cannot fit in memory, refused before Ray.
        ({"set": [*TINY, "train.batch=65536", "train.duration=600"], "seeds": "0:64"}, "GiB"),
    ],
)
def test_a_spec_that_cannot_run_as_asked_is_one_line_before_ray(
    tmp_path, capsys, monkeypatch, fields, message
) -> None:
    _no_ray(monkeypatch)
    out = tmp_path / "out"
    _one_line(capsys, main(["sweep", _spec(tmp_path, **fields), "--out", str(out)]), message)
    assert not out.exists()


@pytest.mark.parametrize(
    "text",
    [
        "[" * 100_000 + "]" * 100_000,  # C1: RecursionError
        '{"name": "a", "name": "b", "grid": {"train.lr": [0.1]}}',  # W3: the last one won
        '{"name": "a", "grid": {"train.lr": [0.1], "train.lr": [0.2]}}',
    ],
)
def test_a_deep_or_repeating_spec_is_one_line(tmp_path, capsys, monkeypatch, text) -> None:
    _no_ray(monkeypatch)
    path = tmp_path / "spec.json"
    path.write_text(text)
    code = main(["sweep", str(path), "--out", str(tmp_path / "out")])
    _one_line(capsys, code, "spec.json: ")
    assert not (tmp_path / "out").exists()


def _finished_sweep(tmp_path, spec: str) -> tuple[list, object]:
    """A sweep folder whose trials are all trained (here, without Ray) and its reports."""
    out = tmp_path / "sweep"
    trials = plan(*load_spec(spec))
    for trial in trials:
        train_population(trial.config, trial.seeds, out / "trials" / trial.key, progress=False)
    (out / "lqrl-run.json").write_text(json.dumps({"kind": "sweep", "entries": ["trials"]}))
    run_sweep(spec, out)  # nothing to train: reports only
    return trials, out


def test_a_damaged_trial_summary_is_one_line_on_rerun(tmp_path, capsys, monkeypatch) -> None:
    """C3: a sweep whose trials/*/population.csv is damaged, rerun."""
    _no_ray(monkeypatch)
    spec = _spec(tmp_path, grid={"train.lr": [0.05]}, seeds="0:1")
    (trial,), out = _finished_sweep(tmp_path, spec)
    summary = out / "trials" / trial.key / "population.csv"
    for damage in ("seed,episodes\n0,1\n", summary.read_text().replace("completed", "???")):
        summary.write_text(damage)
        _one_line(capsys, main(["sweep", spec, "--out", str(out)]), "population.csv", "remove")


def test_another_specs_sweep_is_replaced_only_when_asked(tmp_path, capsys, monkeypatch) -> None:
    """U8: a sweep into a folder holding another spec's sweep replaced its reports."""
    _no_ray(monkeypatch)
    first = _spec(tmp_path, grid={"train.lr": [0.05, 0.1]}, seeds="0:1")
    trials, out = _finished_sweep(tmp_path, first)
    before = (out / "sweep.csv").read_bytes()
    second = tmp_path / "second.json"
    second.write_text(json.dumps({**json.loads(Path(first).read_text()), "name": "other",
                                  "grid": {"train.lr": [0.05]}}))  # fmt: skip
    code = main(["sweep", str(second), "--out", str(out)])
    _one_line(capsys, code, "holds the sweep of another spec (tiny)", "--overwrite")
    assert (out / "sweep.csv").read_bytes() == before
    assert main(["sweep", str(second), "--out", str(out), "--overwrite"]) == 0
    kept = [t.key for t in trials if t.values["train.lr"] == 0.05]
    assert sorted(p.name for p in (out / "trials").iterdir()) == kept
    assert set(pd.read_csv(out / "sweep.csv")["trial"]) == set(kept)
    assert json.loads((out / "sweep.json").read_text())["name"] == "other"


def test_a_cluster_that_is_not_there_is_one_line_and_leaves_nothing(tmp_path, capsys) -> None:
    """U7: --address auto with no cluster left a committed empty sweep folder; U1: the
    documented ray://HOST:PORT form failed for want of Ray's client."""
    pytest.importorskip("ray")
    import ray.util.client.worker as client

    out = tmp_path / "out"
    code = main(["sweep", _spec(tmp_path), "--address", "auto", "--out", str(out)])
    _one_line(capsys, code, "--address auto: cannot join the Ray cluster")
    assert not out.exists()
    # An unreachable head: the client is there and says so (in 3 tries of a second each).
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(client, "INITIAL_TIMEOUT_SEC", 1)
        patch.setattr(client, "MAX_TIMEOUT_SEC", 1)
        code = main(["sweep", _spec(tmp_path), "--address", "ray://127.0.0.1:1", "--out", str(out)])
    _one_line(capsys, code, "--address ray://127.0.0.1:1: cannot join", "connection timeout")
    assert not out.exists()


def _gone(family, within: float) -> list:
    """Those of the processes `family` still running after `within` seconds."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        alive = [p for p in family if p.is_running() and p.status() != "zombie"]
        if not alive:
            return []
        time.sleep(0.2)
    return [p.name() for p in family if p.is_running() and p.status() != "zombie"]


def test_sigkill_of_a_sweep_leaves_no_ray_process(tmp_path) -> None:
    """U10: after a SIGKILL Ray's agents listened on loopback for a minute or two; C12 and U1:
    RAY_ADDRESS (here a cluster that is not there) made a local sweep dial it."""
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("ray")
    spec = _spec(tmp_path, grid={"train.lr": [0.05]}, set=[*TINY[1:], "train.episodes=100000"])
    out = tmp_path / "sweep"
    env = {**os.environ, "RAY_ADDRESS": "ray://127.0.0.1:1"}
    command = [sys.executable, "-m", "lqrl", "sweep", spec, "--out", str(out)]
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline, agents = time.monotonic() + 120, {"ray::DashboardAgent", "ray::RuntimeEnvAgent"}
    while True:  # until Ray's agents, the processes that lingered, are up
        assert proc.poll() is None, proc.communicate()[1].decode()
        assert time.monotonic() < deadline, "Ray's agents never started"
        family = psutil.Process(proc.pid).children(recursive=True)
        names = {p.name() for p in family if p.is_running()}
        if agents <= names and any("raylet" in name for name in names):
            break
        time.sleep(0.1)
    (raylet,) = [p for p in family if "raylet" in p.name()]
    proc.kill()
    proc.communicate()
    assert not _gone(family, within=10)
    # Nor one the raylet started after the last look (a worker for the trial).
    started = []
    for process in psutil.process_iter():
        try:
            if process.environ().get("RAY_RAYLET_PID") == str(raylet.pid):
                started.append(process)
        except psutil.Error:
            pass
    assert not _gone(started, within=10)


@pytest.mark.parametrize("failure", [KeyboardInterrupt, RuntimeError])
def test_ray_failing_or_interrupted_at_start_up_leaves_this_process_as_it_was(
    tmp_path, monkeypatch, capsys, failure
) -> None:
    """Ctrl-C, SIGTERM or an error inside ray.init: what started is shut down, the settings a
    local sweep changes are put back, the watch is gone and nothing is left in --out."""
    ray = pytest.importorskip("ray")
    psutil = pytest.importorskip("psutil")

    def init(*args, **kwargs):
        raise failure("inside ray.init")

    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    out = tmp_path / "out"
    if failure is KeyboardInterrupt:
        with pytest.raises(KeyboardInterrupt):
            run_sweep(_spec(tmp_path), out)
    else:
        code = main(["sweep", _spec(tmp_path), "--out", str(out)])
        _one_line(capsys, code, "cannot start a local Ray (inside ray.init)")
    assert sweep_module.LOOPBACK not in os.environ and os.environ["RAY_ADDRESS"] == "auto"
    assert not [p for p in psutil.Process().children() if "psutil" in " ".join(p.cmdline())]
    assert not out.exists()
