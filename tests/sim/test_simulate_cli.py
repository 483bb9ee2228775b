"""`lqrl simulate`: the four files, values equal to a direct rollout, and bad input as one line
with exit code 2 and nothing written."""

import json
import sys

import imageio.v2 as imageio
import numpy as np
import pandas as pd
import pytest
import torch

import lqrl.sim.video
from lqrl.cli import main
from lqrl.experiment import Experiment
from lqrl.results import evaluate
from lqrl.sim import LOG_COLUMNS
from tests.sim.conftest import CRASH, run


def test_simulate_writes_the_log_plots_metrics_and_video(tmp_path, capsys):
    out = tmp_path / "runs" / "sim"
    argv = ["simulate", "--controller", "cth", "--duration", "2", "--fps", "10", "--out", str(out)]
    assert main([*argv, "--set", "lyapunov.candidate=certified"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json",
        "lqrl-run.json",
        "metrics.json",
        "simulation_log.csv",
        "simulation_plots.png",
        "simulation_run.mp4",
    ]
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["sim"]  # no staging left
    with imageio.get_reader(out / "simulation_run.mp4", format="FFMPEG") as reader:
        assert sum(1 for _ in reader.iter_data()) == 20
    assert (out / "simulation_plots.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    log = pd.read_csv(out / "simulation_log.csv")
    # The default car has an actuator model: its achieved acceleration is logged.
    assert tuple(log.columns) == (*LOG_COLUMNS, "d_end", "a_e")
    cfg, traj = run("cth", ["plant.duration=2", "lyapunov.candidate=certified"])
    for name in (*LOG_COLUMNS, "a_e"):
        np.testing.assert_array_equal(log[name].to_numpy(), getattr(traj, name)[:, 0].numpy())

    # The decrease share is the certified candidate's own condition, as `evaluate` counts it;
    # analyze finds the candidate again in the config.json beside the log.
    metrics = json.loads((out / "metrics.json").read_text())
    experiment = Experiment(cfg)
    x0, lead = experiment.evaluation.draw(dtype=torch.float64)
    controllers = {"cth": experiment.controller("cth")}
    row = evaluate(controllers, experiment.plant, x0, lead, experiment.judges)[0]
    assert metrics["lyapunov_decrease_share"] == pytest.approx(row["decrease_certified"])
    assert metrics["rmse_z"] == pytest.approx(row["rmse_z"], rel=1e-12)
    capsys.readouterr()
    assert main(["analyze", str(out / "simulation_log.csv"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == metrics


def test_shielded_crash_run_without_video_replaces_an_earlier_run(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "--controller", "lqr", "--duration", "1", "--out", str(out)]) == 0
    before = (out / "simulation_log.csv").read_bytes()
    overrides = [a for item in CRASH for a in ("--set", item)]
    argv = ["simulate", "--controller", "zero", "--shield", "--no-video", "--out", str(out)]
    assert main([*argv, *overrides]) == 2  # an earlier run is replaced only when asked
    assert "already holds a simulate run; pass --overwrite" in capsys.readouterr().err
    assert (out / "simulation_log.csv").read_bytes() == before
    assert main([*argv, *overrides, "--overwrite"]) == 0
    assert not (out / "simulation_run.mp4").exists()  # the first run's video is not kept
    log = pd.read_csv(out / "simulation_log.csv")
    assert tuple(log.columns) == (*LOG_COLUMNS, "d_end", "shield_active", "shield_emergency", "a_e")
    assert log["shield_active"].any() and not log["collided"].any()
    assert json.loads((out / "metrics.json").read_text())["duration"] == pytest.approx(5.0)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--controller", "lqr", "--scenario", "nowhere"], "unknown scenario 'nowhere'"),
        (["--controller", "lqr", "--scenario", "ngsim", "--profile", "x"], "NGSIM profile 'x'"),
        (["--controller", "lqr", "--scenario", "ngsim"], "pick one with --profile"),
        (["--controller", "lqr", "--profile", "i80_121"], "'paper' is synthetic and has no"),
        (
            ["--controller", "lqr", "--scenario", "ngsim:i80_2121", "--profile", "i80_121"],
            "contradicts scenario.name 'ngsim:i80_2121'",
        ),
        (["--controller", "lqr", "--scenario", "missing.csv"], "no such lead-profile CSV"),
        (["--controller", "lqr", "--set", "plant.dt=0"], "plant.dt"),
        (["--controller", "lqr", "--duration", "-1"], "--duration: expected a number > 0"),
        (["--controller", "ghost"], "invalid choice: 'ghost'"),
        (["--controller", "lqr", "--fps", "100000"], "--fps: expected an integer >= 1 and <= 120"),
        (["--agent", "nowhere/agent.pt"], "nowhere/agent.pt"),
        ([], "one of the arguments --agent --controller is required"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, extra, message):
    out = tmp_path / "new" / "sim"
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(["simulate", *extra, "--out", str(out)]))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_a_failure_while_writing_leaves_nothing_behind(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("encoder died")

    monkeypatch.setattr(lqrl.sim.video, "write_video", broken)
    with pytest.raises(RuntimeError, match="encoder died"):
        main(["simulate", "--controller", "lqr", "--duration", "1", "--out", str(tmp_path / "a/b")])
    assert not list(tmp_path.iterdir())


def test_simulate_runs_a_trained_agent_as_a_direct_rollout_does(tmp_path):
    from lqrl.agents import load_agent
    from lqrl.config import load_config, update_config
    from lqrl.envs import rollout
    from lqrl.train import train

    cfg = load_config(None, ["train.episodes=1", "train.batch=1", "train.duration=1"])
    train(cfg, tmp_path / "agent", progress=False)
    out = tmp_path / "sim"
    argv = ["simulate", "--agent", str(tmp_path / "agent" / "agent.pt"), "--duration", "2"]
    assert main([*argv, "--no-video", "--out", str(out)]) == 0
    policy, trained = load_agent(tmp_path / "agent")
    experiment = Experiment(update_config(trained, {"plant": {"duration": 2.0}}))
    x0, lead = experiment.evaluation.draw(dtype=torch.float64)
    with torch.no_grad():
        traj = rollout(policy, experiment.plant, x0, lead)
    log = pd.read_csv(out / "simulation_log.csv")
    np.testing.assert_array_equal(log["u"].to_numpy(), traj.u[:, 0].numpy())
    assert len(log) == 40


def test_simulate_refuses_to_write_into_a_training_run(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "agent.pt").write_bytes(b"")
    (run / "config.json").write_text("{}\n")
    assert main(["simulate", "--controller", "lqr", "--out", str(run), "--no-video"]) == 2
    err = capsys.readouterr().err
    assert "holds a train run; a simulate run goes in its own folder" in err
    assert err.count("\n") == 1
    assert (run / "config.json").read_text() == "{}\n"
    assert sorted(p.name for p in run.iterdir()) == ["agent.pt", "config.json"]


def test_simulate_names_each_stage_as_it_starts(tmp_path, capsys, monkeypatch):
    """A run of several seconds says which stage it is in (rollout, log and metrics, plots,
    video) on its progress bar, not only when it is done; on a terminal only."""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    out = tmp_path / "sim"
    argv = ["simulate", "--controller", "lqr", "--duration", "2", "--no-video", "--out", str(out)]
    assert main(argv) == 0
    err = capsys.readouterr().err
    shown = [name for name in ("rollout", "log and metrics", "plots", "video") if name in err]
    assert shown == ["rollout", "log and metrics", "plots"]
    assert "3/3" in err


def test_the_plots_name_the_run_and_draw_the_limits_and_the_overlay(tmp_path, monkeypatch):
    """simulate passes the plots the controller, scenario and seed, the config's u limits and
    its candidate, and with --overlay the LQR's run of the same episode; analyze --plots the
    config beside the log."""
    import lqrl.results
    import lqrl.sim.run

    seen = []
    real = lqrl.sim.run.write_plots

    def spy(traj, path, **figure):
        seen.append(figure)
        return real(traj, path, **figure)

    monkeypatch.setattr(lqrl.sim.run, "write_plots", spy)
    monkeypatch.setattr(lqrl.results, "write_plots", spy)
    out = tmp_path / "sim"
    argv = ["simulate", "--controller", "cth", "--overlay", "lqr", "--scenario", "hard-brake"]
    argv += ["--seed", "3", "--duration", "2", "--no-video", "--out", str(out)]
    assert main([*argv, "--set", "plant.u_min=-2.5"]) == 0
    (figure,) = seen
    assert figure["title"] == "cth on hard-brake, seed 3"
    assert figure["u_limits"] == (-2.5, 3.0)
    assert figure["overlay_label"] == "LQR"
    overrides = ["plant.duration=2", 'scenario.name="hard-brake"', "scenario.seed=3"]
    cfg, lqr = run("lqr", [*overrides, "plant.u_min=-2.5"])
    np.testing.assert_array_equal(figure["overlay"].u[:, 0].numpy(), lqr.u[:, 0].numpy())
    assert type(figure["candidate"]) is type(Experiment(cfg).candidate)
    assert main(["analyze", str(out / "simulation_log.csv"), "--plots", "--overwrite"]) == 0
    assert seen[1]["title"] == f"{(out / 'simulation_log.csv').as_posix()} on hard-brake, seed 3"
    assert seen[1]["u_limits"] == (-2.5, 3.0)
