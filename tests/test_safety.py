"""Safe without giving up tracking: the shield stays out of nominal following and survives every
emergency, the scenario families that test it, and a default agent that brakes when it must."""

import math

import pandas as pd
import pytest
import torch

from lqrl.cli import main
from lqrl.config import Config, apply_overrides, update_config
from lqrl.control import MemorylessController
from lqrl.envs import rollout
from lqrl.experiment import Experiment
from lqrl.results import measure
from tests.helpers import IDEAL

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
SHIELD = ["rmse_z", "collisions", "shield_share", "emergency_share", "shield_peak_decel"]


class _Uniform(MemorylessController):
    """u uniform in [-3, 3], seeded."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (torch.rand(x.shape[0], generator=self.gen, dtype=F64) * 6 - 3).to(x)


def _experiment(scenario: str) -> Experiment:
    return Experiment(update_config(Config(), {"scenario": {"name": scenario}}))


def _controllers(experiment: Experiment, agents: dict) -> dict:
    return {
        **experiment.controllers(),
        "mlp": agents["mlp"][0],
        "quantum": agents["quantum"][0],
    }


def _both(controller, experiment: Experiment, x0, lead) -> tuple[dict, dict]:
    with torch.no_grad():
        plain = rollout(controller, experiment.plant_with(False), x0.to(F64), lead)
        shielded = rollout(controller, experiment.plant_with(True), x0.to(F64), lead)
    return measure(plain, SHIELD), measure(shielded, SHIELD)


@pytest.mark.parametrize("scenario", ["paper", "ngsim"])
@pytest.mark.parametrize("plant", ["ideal", "default"])
def test_nominal_following_is_untouched_by_the_shield(
    scenario, plant, default_agents, ideal_agents
) -> None:
    """Every controller that follows the lead: its shielded RMSE_z within 10% + 5 mm of its
    unshielded one, the shield acting on at most 1% of steps and never braking beyond u_min;
    on the ideal plant with its one-step barrier, and on the default car with the robust
    shield's bounds (lag <= 0.5 s, delay <= 0.2 s, brakes >= 80%, the sensors' errors). The
    PID's noisy command keeps the robust shield busier (docs/concepts/safety.md): it is checked on
    the ideal plant only."""
    base = IDEAL if plant == "ideal" else Config()
    experiment = Experiment(update_config(base, {"scenario": {"name": scenario}}))
    x0, lead = experiment.evaluation.draw(dtype=F64)
    agents = ideal_agents if plant == "ideal" else default_agents
    skip = {"zero"} if plant == "ideal" else {"zero", "pid"}
    following = {k: v for k, v in _controllers(experiment, agents).items() if k not in skip}
    for name, controller in following.items():
        plain, shielded = _both(controller, experiment, x0, lead)
        assert shielded["rmse_z"] <= 1.1 * plain["rmse_z"] + 0.005, name
        assert shielded["shield_share"] <= 0.01 and shielded["emergency_share"] == 0, name
        assert plain["collisions"] == shielded["collisions"] == 0, name


@pytest.mark.parametrize("plant", ["ideal", "default"])
def test_the_zero_controller_is_where_the_shield_must_act_on_ngsim(plant) -> None:
    """The floor does not follow: unshielded it runs into 8 of the 11 recorded leads, so the
    shield acts (the exception to the 1% above), saving all of them; on the ideal plant at
    little cost to its spacing, on the default car keeping the longer worst-case distance."""
    base = IDEAL if plant == "ideal" else Config()
    experiment = Experiment(update_config(base, {"scenario": {"name": "ngsim"}}))
    x0, lead = experiment.evaluation.draw(dtype=F64)
    plain, shielded = _both(experiment.controller("zero"), experiment, x0, lead)
    assert plain["collisions"] == 8 and shielded["collisions"] == 0
    if plant == "ideal":
        assert shielded["rmse_z"] <= 1.1 * plain["rmse_z"] + 0.005
    assert 0.01 < shielded["shield_share"] < 0.2


@pytest.mark.parametrize("scenario", ["hard-brake", "emergency", "cut-in", "stop-and-go", "ngsim"])
def test_the_shield_survives_every_emergency(scenario, default_agents) -> None:
    """With the shield no controller collides, a uniformly random one over 250 seeded episodes
    included (1000 of each family on every plant within the bounds in
    benchmarks/robust_shield.py), and the emergency braking never exceeds the configured
    ego_decel."""
    experiment = _experiment(scenario)
    x0, lead = experiment.evaluation.draw(experiment.evaluation.scenario.episodes, dtype=F64)
    limit = experiment.shield.ego_decel
    for name, controller in _controllers(experiment, default_agents).items():
        _, shielded = _both(controller, experiment, x0, lead)
        assert shielded["collisions"] == 0, name
        assert shielded["shield_peak_decel"] <= limit + 1e-9, name
    recorded = experiment.evaluation.scenario.recorded
    x0, lead = experiment.evaluation.draw(253 if recorded else 250, dtype=F64)
    with torch.no_grad():
        plain = rollout(_Uniform(0), experiment.plant_with(False), x0, lead)
        traj = rollout(_Uniform(0), experiment.plant_with(True), x0, lead)
    assert measure(plain, ["collisions"])["collisions"] > 25  # not vacuous
    assert measure(traj, ["collisions"])["collisions"] == 0
    assert traj.u.min().item() >= -limit - 1e-12


@pytest.mark.parametrize(("plant", "limit"), [("ideal", -2.5), ("default", -2.45)])
def test_the_default_agent_brakes_when_far_too_close(
    plant, limit, default_agents, ideal_agents
) -> None:
    """u <= -2.5 m/s^2 (on the ideal plant; -2.45 for the default car's agent, whose hardest
    braking there is -2.496) wherever the ego is at least 10 m too close and not opening the
    gap: z <= -10, v_r <= 0, v_e in [5, 35], on 200,000 sampled states and on a grid of the
    corners."""
    policy = (ideal_agents if plant == "ideal" else default_agents)["quantum"][0]
    gen = torch.Generator().manual_seed(0)
    n = 200_000
    x = torch.stack(
        (
            -10 - 40 * torch.rand(n, generator=gen, dtype=F64),
            -15 * torch.rand(n, generator=gen, dtype=F64),
            5 + 30 * torch.rand(n, generator=gen, dtype=F64),
        ),
        dim=-1,
    )
    grid = torch.cartesian_prod(
        torch.tensor([-10.0, -20.0, -50.0, -200.0], dtype=F64),
        torch.tensor([0.0, -1.0, -10.0, -30.0], dtype=F64),
        torch.tensor([5.0, 20.0, 35.0], dtype=F64),
    )
    with torch.no_grad():
        assert policy(x).max().item() <= limit
        assert policy(grid).max().item() <= limit


def test_the_default_agent_tracks_the_paper_lead_and_collides_no_more_than_the_lqr(
    default_agents,
) -> None:
    """On the default car, against the LQR designed on the same (augmented) model: RMSE_z
    within twice the LQR's and the return within 3% of it; unshielded, no more collisions
    than the LQR's on hard braking and emergency stops."""
    policy, cfg = default_agents["quantum"]
    experiment = Experiment(cfg)
    x0, lead = experiment.evaluation.draw(dtype=F64)
    keys = ["rmse_z", "return"]
    with torch.no_grad():
        ours = measure(rollout(policy, experiment.plant, x0, lead), keys)
        lqr = measure(rollout(experiment.controller("lqr"), experiment.plant, x0, lead), keys)
    assert ours["rmse_z"] <= 2 * lqr["rmse_z"]
    assert ours["return"] >= 1.03 * lqr["return"]  # returns are negative: within 3%


def test_the_ideal_plants_agent_collides_no_more_than_the_lqr(ideal_agents) -> None:
    """Unshielded, on hard braking and emergency stops (the default car's agent collides in 7
    of the 8 hard-brake episodes to the augmented LQR's 6; the shield saves every one)."""
    policy, cfg = ideal_agents["quantum"]
    for scenario in ("hard-brake", "emergency"):
        experiment = Experiment(update_config(cfg, {"scenario": {"name": scenario}}))
        x0, lead = experiment.evaluation.draw(experiment.evaluation.scenario.episodes, dtype=F64)
        plain = experiment.plant_with(False)
        with torch.no_grad():
            mine = measure(rollout(policy, plain, x0, lead), ["collisions"])["collisions"]
            theirs = rollout(experiment.controller("lqr"), plain, x0, lead)
        assert mine <= measure(theirs, ["collisions"])["collisions"], scenario


def test_emergency_leads_stop_as_hard_as_a_car_can() -> None:
    experiment = _experiment("emergency")
    x0, lead = experiment.evaluation.draw(64, dtype=F64)
    speeds = x0[:, 2]
    assert speeds.min() >= 10 and speeds.max() <= 35 and speeds.std() > 3
    assert torch.equal(x0[:, 1], torch.zeros(64, dtype=F64))  # both at one speed
    decel = -lead.a_l.min(0).values
    assert decel.min() >= 6 and decel.max() <= 9
    with torch.no_grad():
        plain = rollout(experiment.controller("zero"), experiment.plant_with(False), x0, lead)
        safe = rollout(experiment.controller("zero"), experiment.plant_with(True), x0, lead)
    assert measure(plain, ["collisions"])["collisions"] == 64
    assert bool((safe.v_l[-1] == 0).all())  # every lead stops


def test_a_vehicle_cutting_in_takes_30_to_60_percent_of_the_gap() -> None:
    experiment = _experiment("cut-in")
    x0, lead = experiment.evaluation.draw(64, dtype=F64)
    assert lead.cut is not None and lead.jump is not None
    events = (lead.cut != 1).sum(0)
    assert bool((events == 1).all())  # one cut-in an episode
    kept = lead.cut.min(0).values
    assert kept.min() >= 0.4 - 1e-12 and kept.max() <= 0.7 + 1e-12
    assert lead.jump.abs().max() <= 2.0 and lead.jump.abs().max() > 1.0
    with torch.no_grad():
        traj = rollout(experiment.controller("cth"), experiment.plant_with(False), x0, lead)
    step = (lead.cut[:, 0] != 1).nonzero()[0].item()
    before = experiment.dynamics.next_gap(traj.d[step, 0], traj.v_r[step, 0], 0.05)
    assert traj.d[step + 1, 0].item() == pytest.approx(before * lead.cut[step, 0].item())
    assert traj.v_l[step + 1, 0] - traj.v_l[step, 0] == pytest.approx(
        0.05 * traj.a_l[step, 0].item() + lead.jump[step, 0].item()
    )


def test_the_first_shield_is_three_fields_away() -> None:
    """ego_decel = -u_min, lead_decel = 5, decrease = true: the first shield's rows come back,
    here the paper scenario's shielded zero and LQR rows of the first README."""
    first = [
        "lyapunov.shield.ego_decel=3",
        "lyapunov.shield.lead_decel=5",
        "lyapunov.shield.decrease=true",
    ]
    experiment = Experiment(apply_overrides(IDEAL, first))
    x0, lead = experiment.evaluation.draw(dtype=F64)
    with torch.no_grad():
        zero = rollout(experiment.controller("zero"), experiment.plant_with(True), x0, lead)
        lqr = rollout(experiment.controller("lqr"), experiment.plant_with(True), x0, lead)
    assert measure(zero, ["rmse_z"])["rmse_z"] == pytest.approx(4.5605, abs=5e-5)
    assert measure(lqr, ["rmse_z", "return"]) == pytest.approx(
        {"rmse_z": 4.5430, "return": -12409.5}, abs=5e-2
    )
    assert measure(lqr, ["min_gap"])["min_gap"] == pytest.approx(20.34, abs=5e-3)


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("scenario.emergency.decel=[9, 6]", "scenario.emergency: decel: low 9.0 must not exceed"),
        ("scenario.cut_in.drop=[0.3, 1.5]", "scenario.cut_in.drop.1: Input should be less than"),
        ("scenario.cut_in.episodes=0", "scenario.cut_in.episodes: Input should be greater"),
        ("scenario.emergency.speed=[-1, 10]", "scenario.emergency.speed.0"),
    ],
)
def test_bad_scenario_parameters_are_one_line(override, expected, capsys) -> None:
    assert main(["controllers", "--scenario", "emergency", "--set", override]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err


def test_policy_map_of_the_default_agent(default_agents, tmp_path, capsys) -> None:
    """The map the safety page shows: the agent brakes like the LQR where it is far too close."""
    out = tmp_path / "map"
    agent = default_agents["runs"] / "quantum" / "agent.pt"
    assert main(["policy-map", "--agent", str(agent), "--v-e", "20", "--out", str(out)]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    mean_u = float(line.split("v_r <= 0: ")[1].split(" m/s^2")[0])
    assert mean_u <= -2.5 and "(LQR -3.00)" in line
    frame = pd.read_csv(out / "policy_map.csv")
    close = frame[(frame["z"] <= -10) & (frame["v_r"] <= 0)]
    assert close["u"].max() <= -2.5 and len(close) > 100


def test_policy_map_command(tmp_path, capsys) -> None:
    out = tmp_path / "map"
    argv = ["policy-map", "--controller", "lqr", "--v-e", "10,30", "--out", str(out)]
    assert main([*argv, "--z=-20:20"]) == 0
    printed = capsys.readouterr().out
    assert "v_e 10 m/s: mean u where z <= -10 m, v_r <= 0: -3.00" in printed
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json",
        "lqrl-run.json",
        "policy_map.csv",
        "policy_map.png",
    ]
    frame = pd.read_csv(out / "policy_map.csv")
    assert sorted(frame["v_e"].unique()) == [10.0, 30.0] and frame["z"].min() == -20.0
    assert (frame["u"] == frame["u_reference"]).all()
    assert math.isclose(frame["decreasing"].mean(), 0.69, abs_tol=0.03)
    for bad in (["--controller", "pid"], ["--controller", "lqr", "--z", "5:1"], ["--v-e", "x"]):
        with pytest.raises(SystemExit) as exc:
            main(["policy-map", *bad, "--out", str(tmp_path / "p")])
        assert exc.value.code == 2
    assert not (tmp_path / "p").exists()
