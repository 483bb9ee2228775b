"""Platoons: the human driver against a step computed by hand, the linear string-stability test
against the constant-time-headway closed form, the batched platoon against chained
single-vehicle rollouts, its sine response against |Gamma|, the shield per vehicle, and
`lqrl platoon` on the command line (bad specs one line and exit code 2)."""

import json
import math

import numpy as np
import pytest
import torch

from lqrl.cli import main
from lqrl.config import Config
from lqrl.control import IDM, LinearController
from lqrl.envs import LeadProfile, rollout
from lqrl.envs.vehicle import Actuator, EgoDraw
from lqrl.experiment import Experiment
from lqrl.sim.platoon import PlatoonSetup, build, leaders
from lqrl.traffic import Group, Leader, Platoons, equilibrium_z, simulate
from lqrl.traffic.leaders import Sine, profile
from lqrl.traffic.metrics import summary
from lqrl.traffic.spec import parse_spec
from lqrl.verify.margins import linearise
from lqrl.verify.string import gamma, peak, string_stability
from tests.helpers import IDEAL

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64


def test_the_idm_step_is_the_one_computed_by_hand() -> None:
    experiment = Experiment(IDEAL)
    idm = IDM(experiment.dynamics)  # Treiber et al. 2000: v0 120 km/h, T 1.6 s, a 0.73, b 1.67
    # Gap 30 m, own speed 20 m/s, lead at 18 m/s: dv = 2 m/s.
    # s* = 2 + 20 1.6 + 20 2 / (2 sqrt(0.73 1.67)) = 2 + 32 + 40 / 2.208257 = 52.113832
    # a = 0.73 (1 - (20 / 33.3333)^4 - (52.113832 / 30)^2) = 0.73 (1 - 0.1296 - 3.017613)
    by_hand = 0.73 * (1.0 - 0.1296 - 3.017613)
    d0, h = IDEAL.plant.d0, IDEAL.plant.h
    x = torch.tensor([[30.0 - d0 - h * 20.0, -2.0, 20.0]], dtype=F64)
    u, _ = idm.step(x, idm.initial_memory(x))
    assert float(u[0]) == pytest.approx(by_hand, rel=1e-6)
    # Through the ideal plant: one Euler step at that acceleration.
    plant = experiment.plant_with(False)
    _, after = plant.step(plant.initial(x), u, torch.zeros(1, dtype=F64))
    assert float(after.v_e[0]) == pytest.approx(20.0 + 0.05 * float(u[0]), rel=1e-14)
    assert float(after.d[0]) == pytest.approx(30.0 - 0.05 * 2.0, rel=1e-12)
    # The steady gap commands nothing; a reaction delay of 2.5 steps acts on the state
    # halfway between those 2 and 3 steps ago.
    s_e = idm.equilibrium_gap(20.0)
    assert s_e == pytest.approx((2.0 + 32.0) / math.sqrt(1.0 - 0.6**4), rel=1e-12)
    z_e = torch.tensor([[idm.equilibrium_z(20.0), 0.0, 20.0]], dtype=F64)
    assert abs(float(idm.step(z_e, idm.initial_memory(z_e))[0][0])) < 1e-12
    late = IDM(experiment.dynamics, reaction=0.125, dt=0.05)
    states = [x + torch.tensor([[k, 0.1 * k, 0.0]], dtype=F64) for k in range(5)]
    memory = late.initial_memory(states[0])
    for state in states:
        u_late, memory = late.step(state, memory)
    halfway = 0.5 * (states[2] + states[1])
    assert float(u_late[0]) == pytest.approx(float(idm.command(halfway)[0]), rel=1e-12)


def _cth_closed_form(k_z: float, k_vr: float, h: float, omega: np.ndarray) -> np.ndarray:
    s = 1j * omega
    return (k_vr * s + k_z) / (s**2 + (k_vr + h * k_z) * s + k_z)


@pytest.mark.parametrize(("k_z", "condition"), [(0.3, 1.05), (0.3, 0.95), (1.0, 1.05), (1.0, 0.95)])
def test_the_linear_test_is_the_cth_closed_form(k_z: float, condition: float) -> None:
    """Without lag: |Gamma| <= 1 at every omega iff h^2 k_z + 2 h k_vr >= 2; the discrete
    Gamma tends to the continuous one as dt -> 0."""
    h = IDEAL.plant.h
    k_vr = (2.0 * condition - h**2 * k_z) / (2.0 * h)
    controller = LinearController(k_z, k_vr)
    experiment = Experiment(IDEAL)
    loop = linearise(controller, 20.0)
    omega = np.array([0.05, 0.2, 0.5, 1.0, 2.0])
    fine = gamma(loop, experiment.dynamics, 1e-4, Actuator(), omega)
    assert np.abs(fine) == pytest.approx(np.abs(_cth_closed_form(k_z, k_vr, h, omega)), abs=1e-4)
    top, _ = peak(loop, experiment.dynamics, IDEAL.plant.dt, Actuator())
    continuous = np.abs(_cth_closed_form(k_z, k_vr, h, np.geomspace(1e-3, 60, 20001))).max()
    assert (top <= 1.0 + 1e-6) == (condition >= 1.0) == (continuous <= 1.0 + 1e-12)


def test_a_delay_costs_the_string_before_the_loop() -> None:
    """The LQR's string is lost at a smaller delay than its loop (its delay margin), and the
    loop that is unstable reads as an infinite peak."""
    experiment = Experiment(IDEAL)
    lqr = experiment.controller("lqr")
    found = string_stability(lqr, experiment.dynamics, 0.05, Actuator())
    assert found.stable and found.delay is not None and 0.05 < found.delay < 0.5
    loop = linearise(lqr, 20.0)
    assert math.isinf(peak(loop, experiment.dynamics, 0.05, Actuator(delay=0.6))[0])
    assert peak(loop, experiment.dynamics, 0.05, Actuator(delay=found.delay + 0.01))[0] > 1


def test_the_platoon_is_chained_single_vehicle_rollouts() -> None:
    """Every follower of the batched platoon is, step by step, the single-vehicle rollout
    replaying its predecessor's speeds: mixed controllers (the LQR on the augmented model, with
    memory, and an IDM driver with a reaction delay), a vehicle and sensors' errors each."""
    experiment = Experiment(Config())
    plant = experiment.plant_with(False)
    n, q, steps = 4, 2, 160
    x0, lead = experiment.evaluation.draw(q, dtype=F64)
    lead = LeadProfile(lead.dt, lead.a_l[:steps], None, lead.valid[:steps], lead.names)
    leader = Leader.of(plant, plant.dynamics.lead_speed(x0), lead)
    gen = torch.Generator().manual_seed(3)
    batch = n * q
    vehicles = EgoDraw(
        0.5 * torch.rand(batch, generator=gen, dtype=F64),
        0.2 * torch.rand(batch, generator=gen, dtype=F64),
        torch.ones(batch, dtype=F64),
        0.8 + 0.2 * torch.rand(batch, generator=gen, dtype=F64),
        0.1 * torch.randn(steps, batch, 3, generator=gen, dtype=F64),
    )
    lqr, idm = experiment.controller("lqr"), IDM(experiment.dynamics, reaction=0.33)
    drives = [lqr if i % 2 == 0 else idm for i in range(n)]
    groups = tuple(
        Group(
            name, ctl, torch.tensor([i * q + p for i in range(n) for p in range(q) if i % 2 == k])
        )
        for k, (name, ctl) in enumerate((("lqr", lqr), ("idm", idm)))
    )
    traj = simulate(Platoons(plant, groups, n, q, vehicles), leader)
    speeds = leader.v
    for i, controller in enumerate(drives):
        rows = torch.arange(q) + i * q
        z0 = equilibrium_z(controller, speeds[0], F64)
        start = torch.stack((z0, torch.zeros_like(z0), speeds[0]), dim=-1)
        replay = LeadProfile(
            0.05,
            (speeds[1:] - speeds[:-1]) / 0.05,
            speeds,
            torch.ones(steps, q, dtype=torch.bool),
            ("predecessor",) * q,
            ego=vehicles.select(rows),
        )
        single = rollout(controller, plant, start, replay)
        for name in ("d", "v_e", "v_l", "u", "a_e", "a_l", "collided"):
            mine, theirs = getattr(traj, name)[:, rows], getattr(single, name)
            # The LQR's matrix product rounds by batch size: equal to round-off, not the bit.
            assert torch.allclose(mine.to(F64), theirs.to(F64), rtol=0, atol=1e-12), name
        speeds = torch.cat((single.v_e, single.x_final[None, :, 2]))


def test_a_sine_travels_down_the_string_by_gamma() -> None:
    """After the transient each follower's speed swings |Gamma(j omega)| times its
    predecessor's, as the linear test says."""
    experiment = Experiment(IDEAL)
    plant = experiment.plant_with(False)
    cth = experiment.controller("cth")
    omega, n, steps = 1.0, 3, 1600
    lead = profile(Sine(omega, 0.1), steps, plant.dt, 1)
    leader = Leader.of(plant, torch.tensor([20.0], dtype=F64), lead)
    traj = simulate(Platoons(plant, (Group("cth", cth, torch.arange(n)),), n, 1), leader)
    tail = traj.speeds()[-400:, :, 0]
    swing = (tail.amax(0) - tail.amin(0)).numpy()
    expected = abs(gamma(linearise(cth, 20.0), plant.dynamics, plant.dt, Actuator(), [omega])[0])
    assert swing[2:] / swing[1:-1] == pytest.approx(np.full(n - 1, expected), rel=2e-3)
    assert summary(traj)["l2_v_max"] <= 1.0


def test_shielded_platoons_with_humans_do_not_collide() -> None:
    """On `emergency` (the leader stops at 6-9 m/s^2 from up to 35 m/s) a mixed string of the
    LQR and IDM drivers (wishing for 40 m/s) collides without shields and never behind them,
    humans included."""
    cfg = Config()
    experiment = Experiment(cfg)
    specs = (parse_spec("idm[reaction=0.6,v0=40],lqr"),)
    hits = {}
    for shield in (False, True):
        setup = PlatoonSetup(specs, 4, 4, "emergency", shield=shield, duration=20.0)
        leader = leaders(experiment, "emergency", 4, 20.0)
        string, _, outside, lead_decel = build(experiment, setup, [], leader)
        hits[shield] = summary(simulate(string, leader))
        if shield:
            assert outside == 0 and lead_decel == pytest.approx(10.0)
    assert hits[False]["collisions"] > 0
    assert hits[True]["collisions"] == 0 and hits[True]["min_gap"] > 0


def test_specs_assign_patterns_and_shares() -> None:
    gen = torch.Generator().manual_seed(0)
    pattern = parse_spec("agent,idm[reaction=0.6],idm[reaction=0.6]").assign(7, 2, gen)
    assert [d.name for d in pattern[::2]] == ["agent", "idm", "idm", "agent", "idm", "idm", "agent"]
    shares = parse_spec("lqr=0.7,idm=0.3").assign(10, 3, gen)
    for p in range(3):
        names = [shares[i * 3 + p].name for i in range(10)]
        assert names.count("idm") == 3 and names.count("lqr") == 7
    assert parse_spec("lqr[tau=0.5,delay=0.2]").drivers[0].vehicle_settings() == {
        "delay": 0.2,
        "tau": 0.5,
    }


def test_platoon_on_the_command_line(tmp_path, capsys) -> None:
    out = tmp_path / "p"
    args = ["platoon", "--followers", "3", "--controllers", "lqr,idm", "--controllers", "cth"]
    args += ["--leader", "step:-2:2:1", "--duration", "4", "--fps", "5", "--out", str(out)]
    assert main([*args, "--config", str(tmp_path / "missing.json")]) == 2
    assert main(args) == 0
    table = capsys.readouterr().out
    assert "| lqr,idm | 3 |" in table and "| cth | 3 |" in table
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["config.json", "gamma.png", "lqrl-run.json", "pairs.csv", "platoon.json", "platoon.md",
         "platoon.mp4", "spacing.png", "time_space.png", "vehicles.csv"]
    )  # fmt: skip
    report = json.loads((out / "platoon.json").read_text())
    assert [row["string"] for row in report["strings"]] == ["lqr,idm", "cth"]
    linear = {row["controller"]: row for row in report["linear"]}
    assert set(linear) == {"lqr", "idm", "cth"} and linear["lqr"]["string_stable"] is True


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--controllers", "lqr,foo"], "unknown controller 'foo'"),
        (["--controllers", "idm[reaction=9]"], "idm's reaction must lie in [0, 5]"),
        (["--controllers", "lqr[speed=1]"], "lqr takes KEY=VALUE settings of tau"),
        (["--controllers", "lqr=0.5,idm=0.2"], "the shares must sum to 1"),
        (["--controllers", "lqr=0.5,idm"], "give a share to every driver"),
        (["--controllers", "idm[reaction=0.5"], "a '[' without its ']'"),
        (["--controllers", "agent"], "agent names agent number 1; no --agent given"),
        (["--leader", "step:-5"], "expected step:DV:RATE[:T0]"),
        (["--leader", "cut-in"], "a cut-in moves one follower's gap"),
        (["--leader", "nowhere"], "unknown scenario 'nowhere'"),
        (["--leader", "ngsim", "--platoons", "3"], "has 11 recorded profiles"),
        (["--controllers", "idm", "--set", "plant.init.v_e0=40"], "no steady state at 40 m/s"),
        (["--mismatch", "tau=0.5:0.2"], "expected LO:HI with LO < HI"),
        (["--mismatch", "size=1:2"], "expected AXIS=LO:HI with an axis of tau"),
    ],
)
def test_bad_platoon_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys) -> None:
    out = tmp_path / "p"
    assert main(["platoon", "--no-video", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()
