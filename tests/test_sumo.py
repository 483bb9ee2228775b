"""SUMO co-simulation: an lqrl-controlled car behind a scripted leader in SUMO against lqrl's own
platoon rollout of that leader (to 1e-6 m), SUMO's IDM human against lqrl's IDM stepped by hand
on SUMO's update, the ring in SUMO against lqrl's ring, and SUMO closed however a run ends."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from torch import Tensor, nn

from lqrl.control import IDM
from lqrl.envs import LeadProfile, Plant
from lqrl.envs.vehicle import EgoDraw
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.traffic import Group, Leader, Platoons, simulate
from lqrl.traffic import sumo as cosim
from lqrl.traffic.networks import HUMAN, file_scenario, merge_scenario, ring_scenario, road_scenario
from lqrl.traffic.ring import RING_IDM, Ring
from lqrl.traffic.sumo import LOOKAHEAD, Driven, cosimulate, libsumo_module, sumo_session
from tests.helpers import IDEAL, IDEAL_PATH

libsumo = pytest.importorskip("libsumo")
pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
DT = 0.05
LENGTH = 5.0


class Replay(nn.Module):
    """Commands the accelerations a [T] [m/s^2] in turn, whatever it sees: a scripted leader."""

    def __init__(self, a: Tensor) -> None:
        super().__init__()
        self.a = a

    def initial_memory(self, x0: Tensor) -> Tensor:
        return x0.new_zeros(x0.shape[0], 1)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        k = int(memory[0, 0])
        return self.a[k].expand(x.shape[0]).to(x), memory + 1


def _schedule(steps: int) -> Tensor:
    """A leader braking, holding and accelerating within +-2 m/s^2."""
    t = torch.arange(steps, dtype=F64) * DT
    return 1.5 * torch.sin(0.6 * t) - 0.5 * (t > 8).to(F64) * (t < 11).to(F64)


def test_an_lqrl_car_in_sumo_goes_through_lqrls_own_rollout(tmp_path: Path) -> None:
    # The configured car with a 0.3 s lag and a 0.1 s delay behind its LQR, in both simulators.
    cfg = IDEAL.model_copy(deep=True)
    experiment = Experiment(cfg)
    plant = experiment.plant_with(False)
    lqr = experiment.controller("lqr")
    steps, v0 = 400, 15.0
    a = _schedule(steps)
    lead = Leader.of(plant, torch.full((1,), v0, dtype=F64), _profile(plant, a))
    follower = EgoDraw(*(torch.tensor([x], dtype=F64) for x in (0.3, 0.1, 1.0, 1.0)))
    ours = simulate(Platoons(plant, (Group("lqr", lqr, torch.tensor([0])),), 1, 1, follower), lead)
    d0 = float(ours.d[0, 0])
    assert math.isclose(d0, cfg.plant.d0 + cfg.plant.h * v0, abs_tol=1e-9)
    # SUMO: the leader's front at 100 m, the follower d0 (+ dt (v_l - v_e) = 0) behind its rear.
    scenario = road_scenario(tmp_path, [100.0, 100.0 - LENGTH - d0], [v0, v0], LENGTH)
    both = EgoDraw(
        *(torch.tensor([0.0, x], dtype=F64) for x in (0.3, 0.1)), *(torch.ones(2, dtype=F64),) * 2
    )
    driven = Driven(
        scenario.vehicles,
        (Group("leader", Replay(a), torch.tensor([0])), Group("lqr", lqr, torch.tensor([1]))),
        plant,
        both,
    )
    trace = cosimulate(scenario, driven, steps, tmp_path / "sumo.log")
    columns = trace.columns()
    speed = columns["speed"].reshape(steps + 1, 2)
    distance = columns["distance"].reshape(steps + 1, 2)
    assert trace.names == ["v00", "v01"]
    gap_sumo = (100.0 + distance[:, 0]) - (100.0 - LENGTH - d0 + distance[:, 1]) - LENGTH
    # SUMO's gap is the plant's one Euler step on: d = gap_SUMO - dt (v_l - v_e).
    d_plant = gap_sumo - DT * (speed[:, 0] - speed[:, 1])
    np.testing.assert_allclose(speed[:, 0], ours.leader.v[:, 0].numpy(), atol=1e-9)
    np.testing.assert_allclose(speed[:-1, 1], ours.v_e[:, 0].numpy(), atol=1e-9)
    np.testing.assert_allclose(d_plant[:-1], ours.d[:, 0].numpy(), rtol=0, atol=1e-6)
    # The leader's braking makes the follower's gap move by metres: the match is not trivial.
    assert float(ours.d.max() - ours.d.min()) > 3.0
    assert not trace.collisions


def test_a_controlled_cars_leader_is_its_closest_in_path_vehicle(tmp_path: Path) -> None:
    """On the merge's highway: a car ahead on the next lane is the leader only while its
    blinker points into this lane and there is room to stop behind it; on the acceleration
    lane, whose end the route does not reach, the lane's end is a standing obstacle."""
    experiment = Experiment(IDEAL)
    net = merge_scenario(tmp_path, 10.0, 0).net
    vtype = f'<vType id="{HUMAN}" carFollowModel="IDM" length="{LENGTH!r}" minGap="2" sigma="0"/>'
    depart = 'type="human" depart="0" route="main" departSpeed="20"'
    routes = tmp_path / "two.rou.xml"
    routes.write_text(
        f'<routes>\n  {vtype}\n  <route id="main" edges="up mix down"/>\n'
        f'  <vehicle id="c" {depart} departLane="0" departPos="100"/>\n'
        f'  <vehicle id="n" {depart} departLane="1" departPos="140"/>\n</routes>\n'
    )
    plant = experiment.plant_with(False)
    lqr = Group("lqr", experiment.controller("lqr"), torch.tensor([0]))
    controls = cosim._Controls(Driven(("c",), (lqr,), plant), F64)
    with sumo_session(file_scenario(net, routes), DT, tmp_path / "sumo.log") as sumo:
        sumo.simulationStep()
        cosim._take_over(sumo, controls, "c")
        sumo.vehicle.subscribe("n", cosim._RECORDED)
        for vid in ("c", "n"):
            sumo.vehicle.setLaneChangeMode(vid, 0)

        def step_and_select(signals: int) -> tuple[float, float, float]:
            sumo.simulationStep()
            sumo.vehicle.setSignals("n", signals)
            results = sumo.vehicle.getAllSubscriptionResults()
            return cosim._in_path(sumo, controls, "c", results)

        def behind_n() -> tuple[float, float, float]:
            gap = sumo.vehicle.getLanePosition("n") - LENGTH - sumo.vehicle.getLanePosition("c")
            return gap, sumo.vehicle.getSpeed("n"), sumo.vehicle.getAcceleration("n")

        allowed = sumo.vehicle.getAllowedSpeed("c")
        assert step_and_select(0) == (LOOKAHEAD, allowed, 0.0)
        assert step_and_select(0b01) == pytest.approx(
            behind_n()
        )  # right blinker, from the left lane
        assert step_and_select(0b10) == (LOOKAHEAD, allowed, 0.0)  # moving away
        # Slowed to 2 m/s about 35 m ahead: 18 m/s faster, c could not stop behind it at 2 m/s^2.
        sumo.vehicle.setSpeedMode("n", 0)
        sumo.vehicle.setSpeed("n", 2.0)
        assert step_and_select(0b01) == (LOOKAHEAD, allowed, 0.0)
        closing = sumo.vehicle.getSpeed("c") - sumo.vehicle.getSpeed("n")
        assert behind_n()[0] < experiment.config.plant.d0 / 2 + closing**2 / 4
        sumo.vehicle.moveTo("c", "mix_0", 150.0)
        gap, speed, accel = step_and_select(0)
        assert sumo.vehicle.getLaneID("c") == "mix_0"
        end = sumo.lane.getLength("mix_0") - sumo.vehicle.getLanePosition("c")
        assert (gap, speed, accel) == (pytest.approx(end), 0.0, 0.0) and 40 < end < 60


def _profile(plant: Plant, a: Tensor) -> LeadProfile:
    valid = torch.ones(a.shape[0], 1, dtype=torch.bool)
    return LeadProfile(dt=plant.dt, a_l=a[:, None], v_l=None, valid=valid, names=("scripted",))


def test_sumos_idm_human_is_lqrls_idm_on_sumos_update(tmp_path: Path) -> None:
    # SUMO's IDM human behind the scripted leader; lqrl's IDM (RING_IDM) stepped by hand on
    # SUMO's update: v' = max(0, v + dt a_IDM(gap, v, v - v_l)), x' = x + dt v'.
    experiment = Experiment(IDEAL)
    plant = experiment.plant_with(False)
    steps, v0 = 300, 10.0
    a = _schedule(steps)
    idm = IDM(plant.dynamics, RING_IDM)
    gap0 = 25.0
    scenario = road_scenario(tmp_path, [100.0, 100.0 - LENGTH - gap0], [v0, v0], LENGTH)
    driven = Driven(
        scenario.vehicles[:1],
        (Group("leader", Replay(a), torch.tensor([0])),),
        plant,
    )
    trace = cosimulate(scenario, driven, steps, tmp_path / "sumo.log")
    columns = trace.columns()
    speed = columns["speed"].reshape(steps + 1, 2)
    x_lead = 100.0 + columns["distance"].reshape(steps + 1, 2)[:, 0]
    x, v = 100.0 - LENGTH - gap0, v0
    xs, vs = [x], [v]
    for k in range(steps):
        s = torch.tensor([x_lead[k] - x - LENGTH], dtype=F64)
        acc = idm.acceleration(s, torch.tensor([v], dtype=F64), torch.tensor([v - speed[k, 0]]))
        v = max(0.0, v + DT * float(acc))
        x = x + DT * v
        xs.append(x)
        vs.append(v)
    np.testing.assert_allclose(speed[:, 1], vs, rtol=0, atol=1e-9)
    follower = 100.0 - LENGTH - gap0 + columns["distance"].reshape(steps + 1, 2)[:, 1]
    np.testing.assert_allclose(follower, xs, rtol=0, atol=1e-6)
    assert float(np.ptp(speed[:, 1])) > 2.0


def test_a_network_sumo_cannot_load_is_one_line_and_sumo_is_closed(tmp_path: Path) -> None:
    from lqrl.traffic.networks import file_scenario

    net = tmp_path / "bad.net.xml"
    net.write_text("<net><edge id='x'", encoding="utf-8")
    routes = tmp_path / "r.rou.xml"
    routes.write_text("<routes/>", encoding="utf-8")
    with pytest.raises(InputError, match=r"bad.net.xml: not a SUMO network \(unclosed token"):
        file_scenario(net, routes)
    # Well-formed XML that is no network: SUMO's own error, or its crash, in a process of its own.
    lane = '<lane id="x_0" index="0" speed="1" length="10" shape="0,0 10,0"/>'
    where = '<location netOffset="0,0" convBoundary="0,0,1,1" origBoundary="0,0,1,1"/>'
    edge = f'<edge id="x" from="a" to="b">{lane}</edge>'
    net.write_text(f'<net version="1.20">{where}{edge}</net>', encoding="utf-8")
    with pytest.raises(
        InputError, match="load the network: Error: Attribute 'projParameter' is missing"
    ):
        file_scenario(net, routes)
    net.write_text("<net><edge id='x'/></net>", encoding="utf-8")
    with pytest.raises(InputError, match="load the network: SUMO crashed reading it"):
        file_scenario(net, routes)
    assert not libsumo_module().simulation.isLoaded()


def test_sumo_is_closed_when_the_run_is_interrupted(tmp_path: Path) -> None:
    plant = Experiment(IDEAL).plant_with(False)
    scenario = road_scenario(tmp_path, [100.0, 80.0], [10.0, 10.0], LENGTH)

    class Stop(nn.Module):
        def initial_memory(self, x0: Tensor) -> Tensor:
            return x0.new_zeros(x0.shape[0], 1)

        def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
            if int(memory[0, 0]) == 5:
                raise KeyboardInterrupt
            return torch.zeros_like(x[..., 0]), memory + 1

    driven = Driven(scenario.vehicles[:1], (Group("stop", Stop(), torch.tensor([0])),), plant)
    with pytest.raises(KeyboardInterrupt):
        cosimulate(scenario, driven, 50, tmp_path / "sumo.log")
    assert not libsumo_module().simulation.isLoaded()


def test_the_20_s_ring_in_sumo_and_in_lqrl(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # 22 IDM humans, one PI-with-saturation car: SUMO and lqrl's ring from the same start.
    from lqrl.cli import main

    args = ["traffic", "--duration", "20", "--controlled", "pi", "--config", IDEAL_PATH]
    assert main([*args, "--out", str(tmp_path / "sumo")]) == 0
    assert main([*args, "--engine", "lqrl", "--out", str(tmp_path / "lqrl")]) == 0
    capsys.readouterr()
    sumo = json.loads((tmp_path / "sumo" / "traffic.json").read_text())["rows"][0]
    ours = json.loads((tmp_path / "lqrl" / "traffic.json").read_text())["rows"][0]
    # The start: 22 cars evenly 230 / 22 m apart (+-1 m), at the IDM's steady speed there.
    table = pd.read_csv(tmp_path / "sumo" / "trajectories.csv")
    start = table[table["t"] == 0]
    assert len(start) == 22 and len(table) == 22 * 401
    assert np.allclose(start["speed"], Ring().steady_speed(), atol=1e-12)
    assert start[start["vehicle"] == "v00"]["controller"].item() == "pi"
    # Each car's lane: the ring's quarter it starts on (230 / 4 m each).
    quarter = (start["position"] // (230 / 4)).astype(int)
    assert (start["lane"] == "e" + quarter.astype(str) + "_0").all()
    assert set(table["lane"]) == {"e0_0", "e1_0", "e2_0", "e3_0"}
    # A steady speed that s_e(v) = (2 + v) / sqrt(1 - (v / 30)^4) = 230 / 22 - 5 makes.
    v = Ring().steady_speed()
    assert math.isclose((2 + v) / math.sqrt(1 - (v / 30) ** 4), 230 / 22 - 5, rel_tol=1e-12)
    for row in (sumo, ours):
        assert row["collisions"] == 0 and row["braking_events"] == 0
        assert abs(row["mean_speed"] - v) < 0.05
        assert 4.5 < row["min_gap"] < 230 / 22 - 5
        assert math.isclose(row["throughput"], 3600 * 22 / 230 * row["mean_speed"])
    # Both simulators: the same speeds to a few mm/s after 20 s from the same perturbed start.
    final = table[np.isclose(table["t"], 20.0)].sort_values("vehicle")["speed"].to_numpy()
    native = pd.read_csv(tmp_path / "lqrl" / "trajectories.csv")
    theirs = native[np.isclose(native["t"], 20.0)].sort_values("vehicle")["speed"].to_numpy()
    assert np.abs(final - theirs).max() < 0.02
    assert np.abs(final - v).max() > 1e-3
    assert (tmp_path / "sumo" / "time_space.png").stat().st_size > 10_000
    assert "Simulation version 1.28" in (tmp_path / "sumo" / "sumo.log").read_text()
    # The counts mean different things in the two engines, and each table says which.
    assert "one per pair (vehicle) and step" in (tmp_path / "sumo" / "traffic.md").read_text()
    assert "collisions: vehicles that collided" in (tmp_path / "lqrl" / "traffic.md").read_text()
    assert not libsumo_module().simulation.isLoaded()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--controlled", "lqr:30"], "lqr: 30 vehicles asked, 22 free"),
        (["--controlled", "warp"], "unknown controller 'warp'"),
        (["--controlled", "pi@v99"], "there is no vehicle 'v99' in the routes"),
        (["--network", "nowhere.net.xml", "--routes", "r.rou.xml"], "no such network"),
        (["--engine", "lqrl", "--network", "merge"], "--engine lqrl runs the ring only"),
        (["--ring-vehicles", "60"], "do not fit on a 230 m ring"),
    ],
)
def test_bad_traffic_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture, args: list[str], message: str
) -> None:
    from lqrl.cli import main

    out = tmp_path / "run"
    assert main(["traffic", "--duration", "1", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err, err
    assert not out.exists()


def test_a_ring_vehicle_that_leaves_is_one_line(tmp_path: Path) -> None:
    # Its route ends after one lap: on a closed network that is an error, not an arrival.
    plant = Experiment(IDEAL).plant_with(False)
    ring = Ring()
    positions, speeds = ring.start(1, torch.Generator().manual_seed(0))
    scenario = ring_scenario(tmp_path, ring, positions, float(speeds[0]), 0.0)
    routes = scenario.routes.read_text().replace('repeat="2"', 'repeat="0"')
    scenario.routes.write_text(routes)
    driven = Driven(scenario.vehicles[:1], (Group("pi", _pi(plant), torch.tensor([0])),), plant)
    with pytest.raises(InputError, match=r"vehicle v\d\d left the closed network"):
        cosimulate(scenario, driven, 2000, tmp_path / "sumo.log", closed=True)
    assert not libsumo_module().simulation.isLoaded()


def _pi(plant: Plant) -> nn.Module:
    from lqrl.control.wave import PISaturation

    return PISaturation(plant.dynamics, plant.dt)


def test_ctrl_c_keeps_the_folders_earlier_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from lqrl.cli import main
    from lqrl.traffic import sumo as module

    out = tmp_path / "run"
    assert main(["traffic", "--duration", "2", "--out", str(out)]) == 0
    before = (out / "traffic.json").read_bytes()
    calls = {"n": 0}
    real = module._apply

    def interrupted(*args: object) -> None:
        calls["n"] += 1
        if calls["n"] == 10:
            raise KeyboardInterrupt
        real(*args)

    monkeypatch.setattr(module, "_apply", interrupted)
    again = ["traffic", "--duration", "5", "--controlled", "pi", "--out", str(out), "--overwrite"]
    assert main(again) == 130
    assert "interrupted" in capsys.readouterr().err
    assert (out / "traffic.json").read_bytes() == before
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".lqrl-")) == []
    assert not libsumo_module().simulation.isLoaded()
