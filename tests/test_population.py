"""Population training (`lqrl train --seeds`): P members in one batched run, each what its own
single-seed run would be, with its own stop, checkpoints, resume and Ctrl-C."""

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import torch

from lqrl.agents import load_agent, load_checkpoint
from lqrl.cli import main
from lqrl.config import Config, apply_overrides
from lqrl.errors import Fault, InputError
from lqrl.train import StopReason, parse_seeds, train, train_population
from lqrl.train import update as update_module
from lqrl.train.lockstep import run_in_lockstep, usable_cpus
from lqrl.train.trainer import resolve_workers

pytestmark = pytest.mark.usefixtures("one_thread")

SHORT = ["train.duration=1.0", "train.batch=4", "train.episodes=4"]
SEEDS = [0, 5, 2]


def _cfg(*extra: str) -> Config:
    return apply_overrides(Config(), [*SHORT, *extra])


def _log(path) -> pd.DataFrame:
    return pd.read_csv(path).drop(columns=["wall_s"])


@pytest.mark.parametrize(
    ("method", "kind"),
    [("autograd", "quantum"), ("param-shift", "quantum"), ("fd", "quantum"), ("autograd", "mlp")],
)
def test_each_member_is_its_single_seed_run_byte_for_byte(tmp_path, method, kind) -> None:
    extra = [f"train.grad={method}", f"policy.kind={kind}"]
    if method == "fd":
        extra.append("train.fd_mode=spsa")
    cfg = _cfg(*extra)
    pop = train_population(cfg, SEEDS, tmp_path / "pop", progress=False, workers=2)
    assert pop.stop is StopReason.COMPLETED and pop.note is None
    for k, seed in enumerate(SEEDS):
        single = tmp_path / f"single-{seed}"
        one = train(apply_overrides(cfg, [f"train.seed={seed}"]), single, progress=False)
        member = tmp_path / "pop" / f"seed-{seed}"
        assert torch.equal(pop.members[k].policy.theta(), one.policy.theta())
        for name in ("agent.npy", "config.json"):
            assert (member / name).read_bytes() == (single / name).read_bytes(), name
        pd.testing.assert_frame_equal(
            _log(member / "training_log.csv"), _log(single / "training_log.csv")
        )
        mine, theirs = load_checkpoint(member / "agent.pt"), load_checkpoint(single / "agent.pt")
        assert mine.seed == seed and mine.episode == theirs.episode == 4
        assert torch.equal(mine.generator, theirs.generator)
        for j, state in theirs.optimizer["state"].items():
            for key, value in state.items():
                assert torch.equal(mine.optimizer["state"][j][key], value), (j, key)
    seeds = pop.summary["seed"].tolist()
    assert seeds == SEEDS and (pop.summary["episodes"] == 4).all()
    assert pd.read_csv(tmp_path / "pop/population.csv")["seed"].tolist() == SEEDS
    assert "IQM" in (tmp_path / "pop/population.md").read_text()


def test_a_member_resumes_as_a_single_run(tmp_path) -> None:
    cfg = _cfg("train.episodes=2")
    train_population(cfg, SEEDS, tmp_path / "pop", progress=False)
    member = tmp_path / "pop/seed-5"
    grown = apply_overrides(cfg, ["train.seed=5", "train.episodes=4"])
    train(grown, member, resume=True, progress=False)
    train(grown, tmp_path / "single", progress=False)
    assert (member / "agent.npy").read_bytes() == (tmp_path / "single/agent.npy").read_bytes()


@pytest.mark.parametrize("workers", [1, 2])
def test_an_interrupt_resumes_every_member_to_the_uninterrupted_run(
    tmp_path, monkeypatch, workers
) -> None:
    cfg = _cfg("train.episodes=5")
    train_population(cfg, SEEDS, tmp_path / "whole", progress=False, workers=workers)
    real, calls = update_module.row_gradients, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(update_module, "row_gradients", interrupted)
    cut = train_population(
        cfg, SEEDS, tmp_path / "cut", progress=False, checkpoint_every=2, workers=workers
    )
    monkeypatch.setattr(update_module, "row_gradients", real)
    assert cut.stop is StopReason.INTERRUPTED and cut.note.startswith("interrupted after episode 3")
    for seed in SEEDS:
        assert load_checkpoint(tmp_path / f"cut/seed-{seed}/agent.pt").episode == 3
    resumed = train_population(
        cfg, SEEDS, tmp_path / "cut", resume=True, progress=False, workers=workers
    )
    assert resumed.stop is StopReason.COMPLETED
    for seed in SEEDS:
        whole, cut_dir = tmp_path / f"whole/seed-{seed}", tmp_path / f"cut/seed-{seed}"
        assert (whole / "agent.npy").read_bytes() == (cut_dir / "agent.npy").read_bytes()
        pd.testing.assert_frame_equal(
            _log(whole / "training_log.csv"), _log(cut_dir / "training_log.csv")
        )
    again = train_population(cfg, SEEDS, tmp_path / "cut", resume=True, progress=False)
    assert again.stop is StopReason.ALREADY_DONE


@pytest.mark.parametrize("workers", [1, 2])
def test_a_member_that_hits_nan_stops_alone_and_keeps_its_last_good_checkpoint(
    tmp_path, monkeypatch, workers
) -> None:
    real, calls = update_module.row_gradients, []

    def poisoned(*args, **kwargs):
        result = real(*args, **kwargs)
        calls.append(1)
        # Row 1 is seed 5 in one process and in the first of two shards ([0, 5], [2]).
        if len(calls) == 3 and result.grad.shape[0] > 1:
            grad = result.grad.clone()
            grad[1] = np.nan
            return replace(result, grad=grad)
        return result

    monkeypatch.setattr(update_module, "row_gradients", poisoned)
    cfg = _cfg("train.episodes=5")
    pop = train_population(
        cfg, SEEDS, tmp_path / "pop", progress=False, checkpoint_every=10, workers=workers
    )
    monkeypatch.setattr(update_module, "row_gradients", real)
    assert pop.stop is StopReason.NOT_FINITE and "seeds 5" in pop.note
    stops = [m.stop for m in pop.members]
    assert stops == [StopReason.COMPLETED, StopReason.NOT_FINITE, StopReason.COMPLETED]
    assert "episode 3" in pop.members[1].note and len(pop.members[1].log) == 2
    assert load_checkpoint(tmp_path / "pop/seed-5/agent.pt").episode == 2
    # The stopped member is its single run after 2 episodes; the others ran on unaffected.
    two = train(apply_overrides(cfg, ["train.seed=5", "train.episodes=2"]), progress=False)
    assert torch.equal(load_agent(tmp_path / "pop/seed-5")[0].theta(), two.policy.theta())
    five = train(apply_overrides(cfg, ["train.seed=2"]), progress=False)
    assert torch.equal(pop.members[2].policy.theta(), five.policy.theta())
    assert pd.read_csv(tmp_path / "pop/population.csv")["stop"].tolist()[1] == "not finite"
    # Resumed, the stopped member stays where it stopped and the population is done.
    again = train_population(cfg, SEEDS, tmp_path / "pop", resume=True, progress=False)
    assert again.stop is StopReason.ALREADY_DONE


@pytest.mark.parametrize(("text", "seeds"), [("0:3", [0, 1, 2]), ("7", [7]), ("4,1,9", [4, 1, 9])])
def test_seed_lists_parse(text, seeds) -> None:
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["3:1", "a:b", "1,1", "-1:2", "0:100000", ""])
def test_bad_seed_lists_are_refused(text) -> None:
    with pytest.raises(InputError, match="--seeds"):
        parse_seeds(text)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--seeds", "0:x"], "--seeds: expected"),
        (["--seeds", "0:2", "--seed", "1"], "not both"),
        (["--checkpoint-every", "3"], "--checkpoint-every is for a population"),
        (["--seeds", "0:2", "--shots", "100", "--grad", "param-shift"], "one seed per run"),
    ],
)
def test_bad_population_arguments_are_one_line_exit_2(tmp_path, capsys, args, message) -> None:
    assert main(["train", "--out", str(tmp_path / "run"), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "run").exists()


def test_the_cli_trains_a_population_and_its_folder_is_its_own_kind(tmp_path, capsys) -> None:
    out = tmp_path / "pop"
    sets = [arg for item in SHORT for arg in ("--set", item)]
    assert main(["train", "--seeds", "0:2", "--out", str(out), *sets]) == 0
    assert "IQM" in capsys.readouterr().out
    manifest = json.loads((out / "lqrl-run.json").read_text())
    assert manifest["kind"] == "population" and "seed-1" in manifest["entries"]
    assert main(["train", "--out", str(out), *sets]) == 2
    assert "holds a population run" in capsys.readouterr().err
    assert main(["train", "--seeds", "0:3", "--resume", "--out", str(out)]) == 2
    assert "own seeds (0, 1)" in capsys.readouterr().err


# -- a population over several processes


def _files(folder) -> dict:
    """What a member folder holds that must not depend on how it was trained (not wall time)."""
    saved = load_checkpoint(folder / "agent.pt")
    return {
        "agent.npy": (folder / "agent.npy").read_bytes(),
        "config.json": (folder / "config.json").read_bytes(),
        "log": _log(folder / "training_log.csv").to_csv(),
        "generator": saved.generator.tolist(),
        "optimizer": {
            (j, key): value.tolist()
            for j, state in saved.optimizer["state"].items()
            for key, value in state.items()
        },
    }


@pytest.mark.parametrize("extra", [[], ["train.grad=fd", "train.fd_mode=spsa"]])
def test_workers_change_nothing_but_the_wall_time(tmp_path, extra) -> None:
    cfg = _cfg(*extra)
    runs = {
        w: train_population(cfg, SEEDS, tmp_path / f"w{w}", progress=False, workers=w)
        for w in (1, 2, 3)
    }
    for w in (2, 3):
        for mine, theirs in zip(runs[w].members, runs[1].members, strict=True):
            assert torch.equal(mine.policy.theta(), theirs.policy.theta())
            pd.testing.assert_frame_equal(
                mine.log.drop(columns="wall_s"), theirs.log.drop(columns="wall_s")
            )
        pd.testing.assert_frame_equal(runs[w].summary, runs[1].summary)
        for seed in SEEDS:
            member = f"seed-{seed}"
            assert _files(tmp_path / f"w{w}" / member) == _files(tmp_path / "w1" / member)
    assert not multiprocessing.active_children()


@pytest.mark.parametrize("how", ["raise", "signal"])
def test_ctrl_c_stops_every_shard_after_the_same_episode(tmp_path, how) -> None:
    """Raised in the caller's callback, the interrupt stops the shards where one process would
    stop (the episode just reported); as a signal, after the episode under way."""
    cfg = _cfg("train.episodes=5")

    def stop(episode: int, rows: dict) -> None:
        if episode == 2:
            if how == "raise":
                raise KeyboardInterrupt
            os.kill(os.getpid(), signal.SIGINT)

    cut = train_population(cfg, SEEDS, tmp_path / "cut", progress=False, workers=2, on_episode=stop)
    done = 2 if how == "raise" else 3
    assert cut.stop is StopReason.INTERRUPTED
    assert cut.note.startswith(f"interrupted after episode {done}")
    for seed in SEEDS:
        assert load_checkpoint(tmp_path / f"cut/seed-{seed}/agent.pt").episode == done
    assert not multiprocessing.active_children()
    resumed = train_population(cfg, SEEDS, tmp_path / "cut", resume=True, progress=False)
    whole = train_population(cfg, SEEDS, progress=False, workers=1)
    for mine, theirs in zip(resumed.members, whole.members, strict=True):
        assert torch.equal(mine.policy.theta(), theirs.policy.theta())


def _fail_in_the_shard_of_seed_2(monkeypatch, fail) -> None:
    real = update_module.row_gradients

    def failing(method, policy, objective, theta, *args, **kwargs):
        if theta.shape[0] == 1:  # the shard [2] of [0, 5], [2]
            fail()
        return real(method, policy, objective, theta, *args, **kwargs)

    monkeypatch.setattr(update_module, "row_gradients", failing)


def _boom() -> None:
    raise ValueError("boom")


def _bad_input() -> None:
    raise InputError("a bad thing, in one line")


@pytest.mark.parametrize(
    ("fail", "error", "message"),
    [
        (_bad_input, InputError, r"^a bad thing, in one line$"),
        (_boom, RuntimeError, "(?s)the worker training seeds 2:.*ValueError: boom"),
        (lambda: os._exit(3), Fault, r"seeds 2 died \(exit code 3\); every member keeps"),
    ],
)
def test_a_failing_worker_stops_the_others_and_its_error_is_raised(
    tmp_path, monkeypatch, fail, error, message
) -> None:
    _fail_in_the_shard_of_seed_2(monkeypatch, fail)
    with pytest.raises(error, match=message):
        train_population(_cfg(), SEEDS, tmp_path / "pop", progress=False, workers=2)
    assert not multiprocessing.active_children()
    # The other shard finished the episode under way (the first), then stopped at its step
    # with its members' files written there.
    for seed in (0, 5):
        assert load_checkpoint(tmp_path / f"pop/seed-{seed}/agent.pt").episode == 1


def test_how_many_workers() -> None:
    assert resolve_workers(None, 64) == min(usable_cpus(), 64)
    assert resolve_workers(8, 3) == 3 and resolve_workers(2, 3) == 2
    assert resolve_workers(4, 64, "cuda") == 1
    with pytest.raises(InputError, match="--workers must be >= 1"):
        resolve_workers(0, 3)


def _steps(count: int, name: str):
    def task(step):
        for k in range(count):
            step(k, f"{name}{k}")
        return name

    return task


def _refuses(step):
    step(0, "x")
    raise InputError("refused")


def test_lockstep_steps_every_running_task_together() -> None:
    seen = []
    results = run_in_lockstep(
        [_steps(3, "a"), _steps(1, "b"), _steps(2, "c")],
        lambda key, payloads: seen.append((key, payloads)),
        ["a", "b", "c"],
    )
    assert results == ["a", "b", "c"]
    assert seen == [(0, ["a0", "b0", "c0"]), (1, ["a1", "c1"]), (2, ["a2"])]
    with pytest.raises(InputError, match=r"^refused$"):
        run_in_lockstep([_steps(5, "a"), _refuses], lambda *_: None, ["a", "r"])
    assert not multiprocessing.active_children()


def test_the_cli_takes_workers_for_a_population_only(tmp_path, capsys) -> None:
    for args, message in [
        (["--workers", "2"], "--workers is for a population"),
        (["--seeds", "0:2", "--workers", "0"], "--workers: expected an integer >= 1"),
    ]:
        with pytest.raises(SystemExit) as exc:
            raise SystemExit(main(["train", "--out", str(tmp_path / "run"), *args]))
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("workers", [1, 2])
def test_an_error_in_the_callers_callback_stops_the_run_there_and_is_raised(
    tmp_path, workers
) -> None:
    """In one process as with workers, every member's files are those of the episode the
    callback failed after, though the next checkpoint was episodes away."""

    def fail(episode: int, rows: dict) -> None:
        if episode == 2:
            raise ValueError("the callback's own error")

    with pytest.raises(ValueError, match="the callback's own error"):
        train_population(
            _cfg(), SEEDS, tmp_path / "pop", progress=False, workers=workers, on_episode=fail
        )
    assert not multiprocessing.active_children()
    for seed in SEEDS:
        assert load_checkpoint(tmp_path / f"pop/seed-{seed}/agent.pt").episode == 2


def test_workers_forked_after_openmp_ran_and_whose_caller_dies_stop_and_exit(tmp_path) -> None:
    """Apart, in a process group of its own and with time limits: a caller that has run
    OpenMP on two threads (whose threads do not survive a fork: a worker that kept them would
    wait for them forever at its first parallel op) trains a population and exits abruptly in
    its callback after episode 2 (no clean-up runs), while the workers wait at that step: each
    finds its pipe closed, writes its members' episode 2 and exits."""
    script = f"""
import os
import torch
from lqrl.config import Config, apply_overrides
from lqrl.train import train_population
torch.set_num_threads(2)
torch.randn(4_000_000).sum()  # starts OpenMP's team
cfg = apply_overrides(Config(), {[*SHORT, "train.episodes=50"]!r})

def die(episode, rows):
    if episode == 2:
        os._exit(0)

train_population(cfg, {SEEDS!r}, {str(tmp_path / "pop")!r}, workers=2, on_episode=die)
"""
    run = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    try:
        assert run.wait(timeout=120) == 0
        deadline = time.monotonic() + 60
        while _alive(run.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(run.pid), "a worker outlived its caller"
    finally:
        if _alive(run.pid):
            os.killpg(run.pid, signal.SIGKILL)
    episodes = {load_checkpoint(tmp_path / f"pop/seed-{seed}/agent.pt").episode for seed in SEEDS}
    assert episodes == {2}


def _alive(group: int) -> bool:
    """Whether any process of the process group `group` is left."""
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_bound_population_gives_each_row_the_bits_of_its_single_run() -> None:
    # The closed form's coefficients row by row and one matrix product over every row's
    # states: what keeps a member of the embedded default's batch (32 episodes) on its single
    # run over 60 updates (`benchmarks/bench_train.py`: 1e-6 relative is the requirement).
    from lqrl.experiment import Experiment
    from lqrl.policies import RowBatched

    generator = torch.Generator().manual_seed(0)
    policy = Experiment(Config()).policy(dtype=torch.float64, generator=generator)
    rows, batch = 8, 32
    theta = policy.theta() + 0.3 * torch.randn(rows, policy.theta().numel(), generator=generator)
    x = torch.randn(rows * batch, 3, dtype=torch.float64, generator=generator) * 4
    with torch.no_grad():
        many = RowBatched(policy, theta).bound()(x).reshape(rows, batch)
        for k in range(rows):
            one = RowBatched(policy, theta[k : k + 1]).bound()(x[k * batch : (k + 1) * batch])
            assert torch.equal(many[k], one), k
