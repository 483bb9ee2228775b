"""Files written by older lqrl load as they meant then: a whole config (tests/data/config-0.1.json,
written by `lqrl train` of 0.1) keeps 0.1's shield and training, and a 0.1 checkpoint, whose
log rows have no barrier term, loads, simulates and resumes; an agent of 0.3
(tests/data/agent-0.3.pt, 3 episodes of 0.3's default) keeps eq. 15's plain squashing and its
training without the region term."""

import json
from pathlib import Path

import pytest
import torch

from lqrl.agents import load_agent, load_checkpoint
from lqrl.cli import main
from lqrl.config import Config, apply_overrides, config_from_dict, load_config
from lqrl.envs import rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.train import train

pytestmark = pytest.mark.usefixtures("one_thread")

DATA = Path(__file__).parent / "data"
OLD = DATA / "config-0.1.json"


def test_a_whole_0_1_config_keeps_its_shield_and_training() -> None:
    cfg = load_config(OLD)
    shield = cfg.lyapunov.shield
    assert (shield.ego_decel, shield.lead_decel, shield.decrease) == (3.0, 5.0, True)
    assert cfg.train.mixture is None and cfg.train.barrier == 0.0
    assert cfg.policy.encoding_scale == pytest.approx(torch.pi) and cfg.policy.s0 == 1.0
    assert cfg.train.init is not None and cfg.train.init.z0 == (-2.0, 2.0)
    # 0.1's shielded LQR row on the paper scenario (its README's table): 4.5430 m.
    experiment = Experiment(cfg)
    x0, lead = experiment.evaluation.draw(dtype=torch.float64)
    with torch.no_grad():
        traj = rollout(experiment.controller("lqr"), experiment.plant_with(True), x0, lead)
    assert measure(traj, ["rmse_z"])["rmse_z"] == pytest.approx(4.5430, abs=5e-5)


def test_a_partial_config_takes_the_current_defaults(tmp_path) -> None:
    """Only a whole 0.1 dump is read as 0.1 meant it; a partial one gets today's defaults, so
    0.1's shield section (lead_decel 5, no ego_decel) meets an ego braking at 10 with brakes
    down to 80% (8) and is refused, and its plant is today's default car."""
    data = json.loads(OLD.read_text())
    del data["reward"]
    with pytest.raises(
        InputError,
        match=r"lead_decel 5\.0 must be >= lyapunov\.shield\.ego_decel 10\.0 x "
        r"bounds\.brake_gain 0\.8 = 8",
    ):
        config_from_dict(data)
    del data["lyapunov"]["shield"]
    cfg = config_from_dict(data)
    assert cfg.lyapunov.shield.ego_decel == 10.0 and not cfg.lyapunov.shield.decrease
    assert cfg.plant.actuator == Config().plant.actuator
    assert cfg.train.mixture == {"paper": 3.0, "random": 1.0}
    path = tmp_path / "partial.json"
    path.write_text(json.dumps({"lyapunov": {"shield": {"enabled": True}}}))
    assert load_config(path).lyapunov.shield.ego_decel == 10.0


def test_a_0_1_checkpoint_loads_simulates_and_resumes(tmp_path, capsys) -> None:
    """A checkpoint as 0.1 wrote it: its config the 0.1 dump, no L_barrier in its log."""
    cfg = apply_overrides(load_config(OLD), ["train.episodes=2"])
    run = tmp_path / "old"
    train(cfg, run, progress=False)
    raw = torch.load(run / "agent.pt", weights_only=True)
    raw["version"] = "0.1.0"
    raw["config"] = json.loads(OLD.read_text())
    raw["log"] = [{k: v for k, v in row.items() if k != "L_barrier"} for row in raw["log"]]
    torch.save(raw, run / "agent.pt")
    (run / "config.json").write_text(OLD.read_text())
    checkpoint = load_checkpoint(run / "agent.pt")
    assert [row["L_barrier"] for row in checkpoint.log] == [0.0, 0.0]
    _, trained = load_agent(run)
    assert trained == load_config(OLD) != Config()
    sim = tmp_path / "sim"
    assert (
        main(["simulate", "--agent", str(run), "--no-video", "--duration", "1", "--out", str(sim)])
        == 0
    )
    assert main(["train", "--resume", "--out", str(run), "--episodes", "3"]) == 0
    assert load_checkpoint(run / "agent.pt").episode == 3
    capsys.readouterr()


def test_a_0_3_agent_keeps_its_squashing_and_training(tmp_path) -> None:
    """0.3 wrote no `policy.overshoot`: its agents squash by eq. 15 as it stands and resume
    without the region term. The controls are what 0.3 computed for this agent."""
    checkpoint = load_checkpoint(DATA / "agent-0.3.pt")
    assert "overshoot" not in checkpoint.config["policy"]
    assert [row["shots"] for row in checkpoint.log] == [0, 0, 0]  # 0.3 logged none
    policy, cfg = load_agent(DATA / "agent-0.3.pt")
    assert cfg.policy.head_overshoot == 0.0 and cfg.train.region is None
    assert cfg == load_config(DATA / "config-0.3.json")
    x = torch.tensor([[0.5, 2.0, 20.0], [-3.0, -4.0, 10.0], [10.0, 5.0, 30.0]])
    with torch.no_grad():
        u = policy(x.to(policy.dtype)).tolist()
    assert u == pytest.approx([2.4151750663187324, -2.996922977470251, 2.999308726493764], 1e-12)
    # A partial config of today, by contrast, gets today's head and region term.
    today = config_from_dict({"policy": {"kind": "quantum"}})
    assert today.policy.head_overshoot == 0.1 and today.train.region is not None
    assert config_from_dict({"policy": {"kind": "mlp"}}).policy.head_overshoot == 0.0
    # Every section named, but not as 0.3 dumped them: today's defaults too.
    sections = config_from_dict({name: {} for name in json.loads(OLD.read_text())})
    assert sections.policy.head_overshoot == 0.1 and sections.train.region is not None
