"""The trainer and `lqrl train`: improvement, determinism, resume, files, and bad input."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from lqrl.agents import load_agent, load_checkpoint, load_theta
from lqrl.cli import main
from lqrl.config import Config, apply_overrides, load_config
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.train import LOG_COLUMNS, Objective, StopReason, checkpoints, train
from lqrl.train import update as update_module
from tests.helpers import IDEAL

SHORT = ["train.duration=2.0", "train.batch=4", "train.episodes=5"]


pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(*extra: str):
    return apply_overrides(Config(), [*SHORT, *extra])


def _fixed_J(policy, cfg) -> float:
    """J on a fixed batch of 16 training-like episodes (not the ones training drew)."""
    experiment = Experiment(cfg)
    x0, lead = experiment.training.draw(16, torch.Generator().manual_seed(123), policy.dtype)
    with torch.no_grad():
        objective = Objective(experiment.plant_with(False))
        return float(objective(policy, x0, lead)[0])


@pytest.mark.parametrize(
    ("method", "kind"),
    [("autograd", "quantum"), ("param-shift", "quantum"), ("fd", "quantum"), ("autograd", "mlp")],
)
def test_five_episodes_improve_J(method, kind) -> None:
    """On the ideal plant, where five updates of four episodes improve J for every one of 32
    seeds; on the realistic car (randomised lag and delay, sensor noise) they do for about
    half, so a single seed's outcome there would be luck, not a check."""
    cfg = apply_overrides(IDEAL, [*SHORT, f"train.grad={method}", f"policy.kind={kind}"])
    start = Experiment(cfg).policy(dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    result = train(cfg, progress=False)
    assert result.stop is StopReason.COMPLETED and result.note is None and len(result.log) == 5
    assert _fixed_J(result.policy, cfg) > _fixed_J(start, cfg)


def test_same_seed_gives_identical_files(tmp_path) -> None:
    cfg = _cfg("train.episodes=3")
    train(cfg, tmp_path / "a", progress=False)
    train(cfg, tmp_path / "b", progress=False)
    assert (tmp_path / "a/agent.npy").read_bytes() == (tmp_path / "b/agent.npy").read_bytes()
    assert (tmp_path / "a/config.json").read_bytes() == (tmp_path / "b/config.json").read_bytes()
    other = train(_cfg("train.episodes=3", "train.seed=1"), progress=False)
    assert not torch.equal(other.policy.theta(), load_agent(tmp_path / "a")[0].theta())


def _without_wall(path) -> pd.DataFrame:
    return pd.read_csv(path).drop(columns=["wall_s"])


@pytest.mark.parametrize(
    ("method", "region", "shots"),
    [
        ("autograd", False, None),
        ("fd", False, None),
        ("autograd", True, None),
        ("param-shift", False, 100),
        ("fd", False, 100),
    ],
)
def test_interrupt_then_resume_equals_an_uninterrupted_run(method, region, shots, tmp_path) -> None:
    extra = ['train.region={"samples": 64}'] if region else ["train.region=null"]
    if shots is not None:
        extra.append(f"execution.shots={shots}")
    cfg = _cfg(f"train.grad={method}", "train.episodes=4", "train.fd_mode=spsa", *extra)
    train(cfg, tmp_path / "whole", progress=False)

    def interrupt(episode, row):
        if episode == 2:
            raise KeyboardInterrupt

    cut = train(cfg, tmp_path / "cut", progress=False, on_episode=interrupt)
    assert cut.stop is StopReason.INTERRUPTED
    assert cut.note.startswith("interrupted after episode 2")
    assert load_checkpoint(tmp_path / "cut/agent.pt").episode == 2
    resumed = train(cfg, tmp_path / "cut", resume=True, progress=False)
    assert resumed.stop is StopReason.COMPLETED
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert (whole / "agent.npy").read_bytes() == (cut / "agent.npy").read_bytes()
    pd.testing.assert_frame_equal(
        _without_wall(whole / "training_log.csv"), _without_wall(cut / "training_log.csv")
    )


def test_resume_refuses_a_different_config(tmp_path) -> None:
    train(_cfg("train.episodes=1"), tmp_path, progress=False)
    with pytest.raises(InputError, match=r"differs in train\.lr"):
        train(_cfg("train.episodes=2", "train.lr=0.5"), tmp_path, resume=True, progress=False)
    with pytest.raises(InputError, match="already holds a train run; pass --resume"):
        train(_cfg("train.episodes=1"), tmp_path, progress=False)


def test_files_round_trip(tmp_path) -> None:
    cfg = _cfg("train.episodes=2", "train.grad=param-shift")
    result = train(cfg, tmp_path, progress=False)
    theta = np.load(tmp_path / "agent.npy", allow_pickle=False)
    np.testing.assert_array_equal(theta, result.policy.theta().numpy())
    policy, saved_cfg = load_agent(tmp_path)
    assert saved_cfg == cfg
    assert torch.equal(policy.theta(), result.policy.theta())
    fresh = Experiment(cfg).policy(dtype=torch.float64)
    load_theta(fresh, tmp_path / "agent.npy")
    assert torch.equal(fresh.theta(), result.policy.theta())
    checkpoint = load_checkpoint(tmp_path / "agent.pt")
    assert checkpoint.method == "param-shift" and checkpoint.seed == 0
    assert checkpoint.version and checkpoint.git_commit != ""
    assert json.loads((tmp_path / "config.json").read_text()) == cfg.model_dump(mode="json")
    log = pd.read_csv(tmp_path / "training_log.csv")
    assert tuple(log.columns) == LOG_COLUMNS and log["episode"].tolist() == [1, 2]
    assert (log["circuit_evals"].diff().dropna() > 0).all()
    assert not list(tmp_path.glob(".*.tmp"))


def test_non_finite_gradient_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    real = update_module.row_gradients
    calls = []

    def poisoned(*args, **kwargs):
        result = real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 3:
            return replace(result, grad=result.grad * np.nan, circuit_evals=0)
        return result

    monkeypatch.setattr(update_module, "row_gradients", poisoned)
    result = train(_cfg(), tmp_path, progress=False)
    assert result.stop is StopReason.NOT_FINITE
    assert "episode 3" in result.note and "not finite" in result.note
    assert len(result.log) == 2
    assert load_checkpoint(tmp_path / "agent.pt").episode == 2
    assert torch.equal(load_agent(tmp_path)[0].theta(), result.policy.theta())


def _one_line_exit_2(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (
            ["--set", "train.optimiser=adam"],
            "train.optimiser: unknown key; did you mean train.optimizer",
        ),
        (["--set", "train.batch=many"], "train.batch"),
        (["--set", "plant.dt=-0.05"], "plant.dt"),
        (["--set", "plant.u_min=3.5"], "plant.u_min"),
        (["--set", "train.episodes=0"], "train.episodes"),
        (["--episodes", "0"], "--episodes"),
        (
            ["--set", "train.mixture=null", "--set", "scenario.name=ngsim"],
            "multiple of the 11 recorded profile(s)",
        ),
        (["--set", "train.init.z0=[-40, 2]"], "train.init: the initial gap"),
        (["--set", 'train.mixture={"nowhere": 1}'], "unknown scenario 'nowhere'"),
    ],
)
def test_config_errors_exit_2_with_one_line(args, field, tmp_path, capsys) -> None:
    err = _one_line_exit_2(["train", "--out", str(tmp_path / "run"), *args], capsys)
    assert field in err
    assert not (tmp_path / "run").exists()


def test_config_file_errors_exit_2(tmp_path, capsys) -> None:
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"train": {"episodes": 5, "learning_rate": 0.1}}))
    err = _one_line_exit_2(["train", "--config", str(path), "--out", str(tmp_path / "run")], capsys)
    assert "train.learning_rate: unknown field" in err


@pytest.mark.parametrize("out", ["file", "file/run"])
def test_an_out_where_a_file_stands_is_exit_2(out, tmp_path, capsys) -> None:
    (tmp_path / "file").write_text("not a folder\n")
    argv = ["train", "--episodes", "1", "--set", "train.duration=0.5", "--set", "train.batch=1"]
    err = _one_line_exit_2([*argv, "--out", str(tmp_path / out)], capsys)
    assert "a file stands where the run's folder would be" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.parametrize("damage", ["truncated", "foreign", "junk", "other-format"])
def test_a_damaged_checkpoint_is_a_clear_error(damage, tmp_path, capsys) -> None:
    train(_cfg("train.episodes=1"), tmp_path, progress=False)
    path = tmp_path / "agent.pt"
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "foreign":
        path.write_text("not a checkpoint\n")
    elif damage == "junk":
        # Bytes that lead the legacy unpickler to a missing memo key rather than a bad opcode.
        path.write_text("junk\n")
    else:
        torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(InputError, match=r"agent\.pt: not a"):
        load_agent(tmp_path)
    _one_line_exit_2(["train", "--out", str(tmp_path), "--resume"], capsys)


def test_train_and_gradcheck_commands(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    argv = ["train", "--out", str(out), "--grad", "fd", "--episodes", "2", "--seed", "3"]
    assert main([*argv, "--set", "train.duration=1.0", "--set", "train.batch=2"]) == 0
    text = capsys.readouterr().out
    assert "| lqrl |" in text and "| lqr |" in text
    assert load_checkpoint(out / "agent.pt").method == "fd"
    assert main(["gradcheck", "--steps", "20", "--batch", "2", "--json"]) == 0
    rows = {r["method"]: r for r in json.loads(capsys.readouterr().out)["rows"]}
    assert rows["param-shift"]["max_rel_diff"] < 1e-8 and rows["fd"]["max_rel_diff"] < 1e-4
    # 20 steps x 2 episodes in the rollout, and once more all at once for its adjoint.
    assert rows["autograd"]["circuit_evals"] == 2 * 40


def test_shipped_paper_config_is_table_iii() -> None:
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "paper.json")
    p, ly, tr = cfg.plant, cfg.lyapunov, cfg.train
    assert (p.dt, p.h, p.d0, p.u_min, p.u_max, p.duration) == (0.05, 1.2, 5.0, -3.0, 3.0, 30.0)
    assert (ly.candidate, ly.beta, ly.gamma, ly.lam, ly.c) == ("paper", 0.6, 0.05, 2.0, 0.05)
    assert (tr.grad, tr.optimizer, tr.lr, tr.episodes) == ("fd", "sgd", 0.02, 60)
    assert (tr.batch, tr.init, tr.duration, tr.clip) == (1, None, None, None)
    # The embedded default differs from it only where training needs it (docs/reproducing.md).
    assert Config().lyapunov.candidate == "certified"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("method", ["autograd", "param-shift", "fd"])
def test_cuda_training_matches_cpu(method) -> None:
    cfg = _cfg("train.episodes=2", f"train.grad={method}")
    cpu = train(cfg, progress=False)
    gpu = train(cfg, device="cuda", progress=False)
    assert gpu.policy.theta().is_cuda
    torch.testing.assert_close(gpu.policy.theta().cpu(), cpu.policy.theta(), rtol=1e-7, atol=1e-9)


def test_an_interrupt_inside_a_gradient_resumes_to_the_uninterrupted_run(
    tmp_path, monkeypatch
) -> None:
    """Ctrl-C while episode 3's gradient is computed: the run rolls back to episode 2's
    checkpoint, and resuming replays episode 3 from there, byte for byte."""
    cfg = _cfg("train.grad=param-shift", "train.episodes=4")
    train(cfg, tmp_path / "whole", progress=False)

    real, calls = update_module.row_gradients, []

    def interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(update_module, "row_gradients", interrupted)
    cut = train(cfg, tmp_path / "cut", progress=False)
    monkeypatch.setattr(update_module, "row_gradients", real)
    assert cut.stop is StopReason.INTERRUPTED
    assert cut.note.startswith("interrupted after episode 2")
    assert load_checkpoint(tmp_path / "cut/agent.pt").episode == 2
    resumed = train(cfg, tmp_path / "cut", resume=True, progress=False)
    assert resumed.stop is StopReason.COMPLETED
    whole, cut_dir = tmp_path / "whole", tmp_path / "cut"
    assert (whole / "agent.npy").read_bytes() == (cut_dir / "agent.npy").read_bytes()
    pd.testing.assert_frame_equal(
        _without_wall(whole / "training_log.csv"), _without_wall(cut_dir / "training_log.csv")
    )


@pytest.mark.parametrize("kind", ["adam", "sgd"])
def test_saved_optimizer_state_is_torch_optims(kind, tmp_path) -> None:
    cfg = _cfg(f"train.optimizer={kind}", "train.lr=0.05", "train.episodes=2")
    result = train(cfg, tmp_path, progress=False)
    saved = load_checkpoint(tmp_path / "agent.pt").optimizer
    made = (torch.optim.Adam if kind == "adam" else torch.optim.SGD)(
        result.policy.parameters(), lr=0.05
    )
    assert saved["param_groups"] == made.state_dict()["param_groups"]
    made.load_state_dict(saved)
    assert made.state_dict()["param_groups"] == saved["param_groups"]
    # Hyperparameters other than the defaults reach the group as torch.optim puts them there.
    custom = update_module.Optimizer("adam", 0.3, betas=(0.8, 0.99), eps=1e-6)
    group = torch.optim.Adam([torch.zeros(1)], lr=0.3, betas=(0.8, 0.99), eps=1e-6)
    expected = {k: v for k, v in group.state_dict()["param_groups"][0].items() if k != "params"}
    assert checkpoints.param_group(custom) == expected
