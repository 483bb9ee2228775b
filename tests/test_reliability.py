"""Nothing lost, nothing half-written, no traceback: each fault a hostile user found, pinned.

Every refusal is one line on stderr, exit code 2, and leaves the files as they were.
"""

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import lqrl.files
import lqrl.sim.run
from lqrl.agents import load_agent, load_checkpoint
from lqrl.cli import MAX_MESSAGE, main
from lqrl.config import Config, apply_overrides
from lqrl.files import TEMP_PREFIX, open_run
from lqrl.train import StopReason, train
from tests.helpers import IDEAL_PATH

pytestmark = pytest.mark.usefixtures("one_thread")

TINY = ["--set", "train.duration=0.5", "--set", "train.batch=2"]


def _refused(argv: list[str], capsys, *expected: str) -> str:
    """Run the command; it must exit 2 with one bounded line naming `expected`."""
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert len(err) <= MAX_MESSAGE + 40, len(err)
    for text in expected:
        assert text in err, err
    return err


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file below `folder` by relative path, with its content's hash."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def agent(tmp_path_factory) -> Path:
    """A tiny trained quantum agent (3 episodes)."""
    out = tmp_path_factory.mktemp("agent") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = apply_overrides(Config(), ["train.episodes=3", *TINY[1::2]])
        train(cfg, out, progress=False)
    finally:
        torch.set_num_threads(threads)
    return out


# Data loss -------------------------------------------------------------------------------


def test_ctrl_c_in_the_demo_stops_it_and_keeps_the_earlier_demo(tmp_path, monkeypatch, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--episodes", "1", "--duration", "1", "--no-video", "--out", str(out)]
    assert main(argv) == 0
    before = _snapshot(out)
    _refused(argv, capsys, "already holds a demo run; pass --overwrite")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(lqrl.sim.run, "simulate", interrupted)
    capsys.readouterr()
    assert main([*argv, "--overwrite"]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert _snapshot(out) == before
    assert not [p for p in out.iterdir() if p.name.startswith(TEMP_PREFIX)]


def test_a_second_command_on_a_folder_in_use_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    with open_run(out, "train"):
        _refused(
            ["train", "--episodes", "1", *TINY, "--out", str(out)],
            capsys,
            "another lqrl command is writing this folder now",
        )
    assert not out.exists()  # the holder committed nothing: the folder it made is gone


def test_a_concurrent_process_is_refused_while_a_run_trains(tmp_path):
    """Two real processes: the one that finds the folder locked exits 2 at once."""
    out = tmp_path / "run"
    script = textwrap.dedent(
        f"""
        import sys, time
        from lqrl.files import open_run
        with open_run({str(out)!r}, "train"):
            print("locked", flush=True)
            sys.stdin.readline()
        """
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        second = subprocess.run(
            [sys.executable, "-m", "lqrl", "train", "--episodes", "1", *TINY, "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert second.returncode == 2
        assert "another lqrl command is writing this folder now" in second.stderr
    finally:
        holder.communicate("\n", timeout=30)


def test_train_does_not_write_into_a_simulation_or_over_its_own_config(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["simulate", "--controller", "lqr", "--duration", "1", "--no-video",
                 "--out", str(sim)]) == 0  # fmt: skip
    before = _snapshot(sim)
    _refused(["train", *TINY, "--out", str(sim)], capsys, "holds a simulate run")
    assert _snapshot(sim) == before
    own = tmp_path / "mine"
    own.mkdir()
    (own / "config.json").write_text(Config().model_dump_json())
    args = ["train", *TINY, "--config", str(own / "config.json"), "--out", str(own)]
    _refused(args, capsys, "would write over the input")
    assert json.loads((own / "config.json").read_text()) == Config().model_dump(mode="json")


def test_compare_replaces_an_earlier_comparison_only_when_asked(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["compare", "--scenarios", "paper", "--duration", "1", "--shield", "off"]
    assert main([*argv, "--out", str(out)]) == 0
    capsys.readouterr()
    before = _snapshot(out)
    _refused([*argv, "--out", str(out)], capsys, "already holds a compare run")
    assert _snapshot(out) == before
    assert main([*argv, "--episodes", "2", "--out", str(out), "--overwrite"]) == 0


def test_a_folder_of_other_files_is_not_a_run_folder(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine\n")
    _refused(["simulate", "--controller", "zero", "--no-video", "--out", str(tmp_path)],
             capsys, "holds files lqrl did not write")  # fmt: skip
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def test_a_write_failure_mid_training_keeps_the_last_complete_set(tmp_path, monkeypatch):
    real, calls = lqrl.files.write_together, []

    def full_disk(folder, writers):
        calls.append(1)
        if len(calls) == 4:  # the episode-0 set, episodes 1 and 2, then the disk is full
            wrapped = dict(writers)

            def fail(path):
                raise OSError(28, "No space left on device")

            wrapped["agent.npy"] = fail
            return real(folder, wrapped)
        return real(folder, writers)

    monkeypatch.setattr("lqrl.train.checkpoints.write_together", full_disk)
    cfg = apply_overrides(Config(), ["train.episodes=5", *TINY[1::2]])
    out = tmp_path / "run"
    with pytest.raises(Exception, match=r"No space left on device\); stopped, .* episode 2$"):
        train(cfg, out, progress=False)
    checkpoint = load_checkpoint(out / "agent.pt")
    assert checkpoint.episode == 2 and len(checkpoint.log) == 2
    theta = np.load(out / "agent.npy", allow_pickle=False)
    np.testing.assert_array_equal(theta, checkpoint.theta.numpy())
    assert not [p for p in out.iterdir() if p.name.startswith(TEMP_PREFIX)]


def test_a_full_disk_at_the_first_write_leaves_no_folder(tmp_path):
    """A real file-size limit (ulimit -f): the first checkpoint cannot be written, one line,
    exit 2, and the folder the run made is gone."""
    out = tmp_path / "run"
    script = textwrap.dedent(
        f"""
        import resource
        resource.setrlimit(resource.RLIMIT_FSIZE, (8192, 8192))
        from lqrl.cli import main
        raise SystemExit(main(["train", "--episodes", "2", "--set", "train.duration=0.5",
                               "--set", "train.batch=2", "--out", {str(out)!r}]))
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "cannot write" in done.stderr
    assert not out.exists()


def test_sigkill_during_a_checkpoint_write_then_resume_is_the_uninterrupted_run(tmp_path):
    """The process dies between writing a set's temporary files and renaming them: the folder
    keeps the previous set and the leftovers, which --resume removes before going on to the same
    agent.npy as an uninterrupted run."""
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    argv = ["train", "--episodes", "4", *TINY]
    assert main([*argv, "--out", str(whole)]) == 0
    script = textwrap.dedent(
        f"""
        import os, signal
        import lqrl.files, lqrl.train.checkpoints
        from lqrl.cli import main
        real, calls = lqrl.files.write_together, []

        def dying(folder, writers):
            calls.append(1)
            if len(calls) == 3:
                for name, write in writers.items():
                    write(lqrl.files._temporary(folder, os.path.splitext(name)[1]))
                os.kill(os.getpid(), signal.SIGKILL)
            return real(folder, writers)

        lqrl.train.checkpoints.write_together = dying
        main({[*argv, "--out", str(cut)]!r})
        """
    )
    died = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert died.returncode == -9
    assert load_checkpoint(cut / "agent.pt").episode == 1
    assert any(p.name.startswith(TEMP_PREFIX) for p in cut.iterdir())
    assert main([*argv, "--out", str(cut), "--resume"]) == 0
    assert not any(p.name.startswith(TEMP_PREFIX) for p in cut.iterdir())
    assert (cut / "agent.npy").read_bytes() == (whole / "agent.npy").read_bytes()


def test_resume_with_fewer_episodes_is_refused_and_a_complete_run_left_alone(agent, capsys):
    before = _snapshot(agent)
    _refused(["train", "--out", str(agent), "--resume", "--episodes", "2"], capsys,
             "the run has done 3 episodes")  # fmt: skip
    assert main(["train", "--out", str(agent), "--resume"]) == 0
    assert "the run is complete (3 episodes); nothing to resume" in capsys.readouterr().err
    assert _snapshot(agent) == before


def test_an_interrupted_overwrite_keeps_the_earlier_run(agent, tmp_path, monkeypatch):
    run = tmp_path / "run"
    cfg = load_agent(agent)[1]
    train(cfg, run, progress=False)
    before = _snapshot(run)

    def interrupt(episode, row):
        if episode == 2:
            raise KeyboardInterrupt

    changed = apply_overrides(cfg, ["train.lr=0.05"])
    result = train(changed, run, overwrite=True, progress=False, on_episode=interrupt)
    assert result.stop is StopReason.INTERRUPTED and "still holds the run" in result.note
    assert _snapshot(run) == before
    assert train(changed, run, overwrite=True, progress=False).stop is StopReason.COMPLETED
    assert load_agent(run)[1].train.lr == 0.05


# Tracebacks where one line is promised ---------------------------------------------------


DAMAGES = {
    "config missing": lambda c: c.pop("config"),
    "config not a dict": lambda c: c.update(config=[1, 2]),
    "config invalid": lambda c: c["config"]["plant"].update(dt=-1),
    "theta of another type": lambda c: c.update(theta="weights"),
    "theta of another shape": lambda c: c.update(theta=torch.zeros(7, dtype=torch.float64)),
    "theta NaN": lambda c: c.update(theta=torch.full((20,), float("nan"), dtype=torch.float64)),
    "optimizer missing": lambda c: c.pop("optimizer"),
    "optimizer malformed": lambda c: c.update(optimizer={"state": 3}),
    "generator malformed": lambda c: c.update(generator=torch.zeros(3)),
    "episode not an int": lambda c: c.update(episode="three"),
    "episode past the config's": lambda c: c.update(episode=99),
    "log malformed": lambda c: c.update(log=[{"J": 1.0}] * 3),
}


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_a_damaged_checkpoint_is_one_line_everywhere(damage, agent, tmp_path, capsys):
    run = tmp_path / "damaged"
    run.mkdir()
    for name in ("config.json", "agent.npy", "training_log.csv"):
        (run / name).write_bytes((agent / name).read_bytes())
    raw = torch.load(agent / "agent.pt", weights_only=True)
    DAMAGES[damage](raw)
    torch.save(raw, run / "agent.pt")
    before = _snapshot(run)
    out = tmp_path / "out"
    for argv in (
        ["simulate", "--agent", str(run), "--no-video", "--duration", "1", "--out", str(out)],
        ["compare", "--agents", str(run), "--scenarios", "paper", "--out", str(out)],
        ["train", "--out", str(run), "--resume", "--episodes", "4"],
    ):
        _refused(argv, capsys, f"{run / 'agent.pt'}: ")
    assert _snapshot(run) == before and not out.exists()


def test_a_raw_pickle_is_refused_without_a_warning(tmp_path, capfd):
    bad = tmp_path / "agent.pt"
    bad.write_bytes(b"\x80\x04K\x01.")  # pickle of the integer 1
    code = main(["simulate", "--agent", str(bad), "--no-video", "--out", str(tmp_path / "out")])
    err = capfd.readouterr().err  # the file descriptor's, a warning's too
    assert code == 2
    assert err.count("\n") == 1 and "not a readable lqrl checkpoint" in err


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"\xff\xfe\x00\x01binary", "not UTF-8 text"),
        (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
        (b" " * 1_000_001, "more than the 1,000,000 a config may have"),
        (b'{"train": {"episodes": true}}', "train.episodes: Input should be a valid integer"),
        (b'{"train": {"episodes": "1"}}', "train.episodes: Input should be a valid integer"),
        (b'{"plant": {"dt": "0.1"}}', "plant.dt: Input should be a valid number"),
    ],
)
def test_bad_config_files_are_one_line(content, expected, tmp_path, capsys):
    path = tmp_path / "cfg.json"
    path.write_bytes(content)
    _refused(["controllers", "--config", str(path)], capsys, expected)


def test_a_binary_config_beside_a_log_is_one_line(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["simulate", "--controller", "lqr", "--duration", "1", "--no-video",
                 "--out", str(sim)]) == 0  # fmt: skip
    (sim / "config.json").write_bytes(b"\x00\xff" * 100)
    _refused(["analyze", str(sim / "simulation_log.csv")], capsys, "not UTF-8 text")


def test_a_path_longer_than_path_max_is_one_line(tmp_path, capsys):
    long = str(tmp_path / ("x" * 300)) * 20
    _refused(["controllers", "--config", long], capsys, "cannot read config")
    _refused(["simulate", "--controller", "zero", "--no-video", "--out", long], capsys)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["qasm", "--x", "0", "0", "0", "--seed", str(2**64 + 5)], "--seed: expected an integer"),
        (["qasm", "--x", "0", "0", "0", "--layers", "1000000000000"], "--layers"),
        (["qasm", "--x", "0", "0", "0", "--qubits", "100000"], "--qubits"),
        (["gradcheck", "--steps", "1e13"], "--steps: expected an integer"),
        (["gradcheck", "--horizon", "1000000"], "gradcheck --horizon: train.duration"),
        (["controllers", "--set", "plant.dt=5e-5"], "600,000 steps, more than the 100,000"),
        (["controllers", "--set", "plant.dt=1e-300"], "more than the 100,000"),
        (["train", "--set", "train.batch=65536", "--set", "train.duration=3600"], "GiB"),
        (["compare", "--scenarios", "hard-brake", "--episodes", "10000000"], "GiB"),
    ],
)
def test_sizes_beyond_the_limits_are_refused_up_front(argv, expected, tmp_path, capsys):
    out = ["--out", str(tmp_path / "run")] if argv[0] in ("train", "compare") else []
    _refused([*argv, *out], capsys, expected)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("seconds", [1e12, 36000])
def test_a_recording_longer_than_an_episode_may_be_is_refused(seconds, tmp_path, capsys):
    path = tmp_path / "lead.csv"
    path.write_text(f"t,v_l\n0,20\n{seconds},20\n")
    _refused(["controllers", "--scenario", str(path)], capsys, "more than the 100,000")


def test_the_lqr_needs_no_riccati_where_no_lqr_is_used(tmp_path, capsys):
    """w_a = 0 with h = 0 and the paper's candidate: the zero controller runs; the LQR itself is
    refused with one line."""
    paper = ["--set", "reward.w_a=0", "--set", "plant.h=0", "--set", "lyapunov.candidate=paper"]
    argv = ["simulate", "--controller", "zero", "--duration", "1", "--no-video", *paper]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    _refused(["controllers", *paper], capsys, "the LQR reference needs a control cost")


def test_a_fine_step_still_gives_a_stabilising_lqr(capsys):
    argv = ["controllers", "--json", "--set", "plant.dt=5e-5", "--set", "plant.duration=0.05"]
    argv += ["--config", IDEAL_PATH]
    assert main(argv) == 0
    rows = {row["controller"]: row for row in json.loads(capsys.readouterr().out)}
    assert rows["lqr"]["collisions"] == 0 and rows["lqr"]["rmse_z"] < 1e-3


# Smaller ---------------------------------------------------------------------------------


def test_a_huge_binary_scenario_file_is_not_echoed(tmp_path, capsys):
    path = tmp_path / "lead.csv"
    path.write_bytes(b"\x00" * 2_000_000)
    _refused(["controllers", "--scenario", str(path)], capsys, str(tmp_path)[:20])


def test_nan_weights_are_named_as_such(agent, tmp_path, capsys):
    run = tmp_path / "nan"
    run.mkdir()
    raw = torch.load(agent / "agent.pt", weights_only=True)
    raw["theta"] = raw["theta"] * float("nan")
    torch.save(raw, run / "agent.pt")
    _refused(["simulate", "--agent", str(run), "--no-video", "--out", str(tmp_path / "o")],
             capsys, "theta: holds NaN or Inf parameters")  # fmt: skip


def test_an_agent_simulated_under_another_policy_is_refused(agent, tmp_path, capsys):
    argv = ["simulate", "--agent", str(agent), "--no-video", "--out", str(tmp_path / "o")]
    _refused([*argv, "--set", "policy.kind=mlp"], capsys, "its policy is fixed by its checkpoint")
    assert not (tmp_path / "o").exists()


def test_negative_numbers_in_scientific_notation_are_values(capsys):
    assert main(["qasm", "--x", "-1e3", "0", "-2.5E-1"]) == 0
    assert "ry(" in capsys.readouterr().out


def test_a_long_but_legal_folder_name_works(tmp_path):
    out = tmp_path / ("s" * 250)
    assert main(["simulate", "--controller", "zero", "--duration", "1", "--no-video",
                 "--out", str(out)]) == 0  # fmt: skip
    assert (out / "simulation_log.csv").is_file()


def test_leftovers_of_a_killed_process_are_removed_by_the_next_command(agent, capsys):
    stale = agent / f"{TEMP_PREFIX}0123456789ab.tmp.pt"
    stale.write_bytes(b"half")
    assert main(["train", "--out", str(agent), "--resume"]) == 0
    assert not stale.exists()
    capsys.readouterr()


def test_the_lock_is_released_when_a_command_ends(tmp_path):
    out = tmp_path / "run"
    with open_run(out, "simulate") as run, run.staged() as stage:
        (stage.path / "simulation_log.csv").write_text("t\n")
    with open_run(out, "simulate", overwrite=True):
        pass
    assert sorted(p.name for p in out.iterdir()) == ["lqrl-run.json", "simulation_log.csv"]
    assert os.listdir(out)  # the committed run stays
