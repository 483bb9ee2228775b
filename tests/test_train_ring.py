"""The ring's training path (`benchmarks/train_ring.py`): the gradient backpropagated through
lqrl's ring matches central finite differences of the same objective, a step down it lowers
the objective on a fixed batch, training is deterministic, and a trained policy's agent folder
loads back as `lqrl traffic --agent` loads it, with the same parameters."""

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from lqrl.compare import load_contenders
from lqrl.config import load_config
from lqrl.experiment import Experiment
from lqrl.sim.traffic import choose, parse_controlled
from lqrl.traffic.networks import Scenario
from lqrl.traffic.ring import Ring, ring_plant

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("train_ring", ROOT / "benchmarks/train_ring.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    # Its dataclasses look their module up by name.
    sys.modules["train_ring"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def setting():
    train_ring = _module()
    experiment = Experiment(load_config(ROOT / "configs/ideal.json"))
    policy = experiment.policy(dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    plant = ring_plant(experiment.plant_with(False))
    ring = Ring()
    positions, speeds = ring.start(2, torch.Generator().manual_seed(3))
    # Away from the steady speed (the objective's variance term sees the controlled car), with
    # the last car kept behind the others where Ring.start wraps it past 0.
    speeds = speeds + 0.5 * torch.sin(torch.arange(speeds.shape[0], dtype=torch.float64))
    grid = positions.reshape(ring.vehicles, 2)
    grid[-1] = torch.where(grid[-1] > grid[-2], grid[-1] - ring.length, grid[-1])
    # A safe gap above the start's, so the gap term is active too.
    settings = train_ring.Settings(safe_gap=6.0)
    return train_ring, experiment, policy, plant, ring, grid.reshape(-1), speeds, settings


def _objective(setting, theta: torch.Tensor) -> torch.Tensor:
    train_ring, experiment, policy, plant, ring, positions, speeds, settings = setting
    policy.set_theta(theta)
    return train_ring.window(policy, experiment, plant, ring, positions, speeds, 30, settings)[0]


def test_the_rings_gradient_matches_central_differences(setting) -> None:
    train_ring, policy = setting[0], setting[2]
    theta = policy.theta()
    grad = train_ring.gradient(policy, _objective(setting, theta))
    step = 1e-5
    with torch.no_grad():
        fd = torch.stack(
            [
                (_objective(setting, theta + step * e) - _objective(setting, theta - step * e))
                / (2 * step)
                for e in torch.eye(theta.shape[0], dtype=theta.dtype)
            ]
        )
    seen = policy.unseen()
    fd = fd if seen is None else torch.where(seen, torch.zeros_like(fd), fd)
    policy.set_theta(theta)
    assert float(grad.abs().max()) > 1e-3
    torch.testing.assert_close(grad, fd, rtol=1e-5, atol=1e-7)


def test_a_step_down_the_gradient_lowers_the_objective_on_a_fixed_batch(setting) -> None:
    train_ring, policy = setting[0], setting[2]
    theta = policy.theta()
    before = _objective(setting, theta)
    grad = train_ring.gradient(policy, before)
    with torch.no_grad():
        after = _objective(setting, theta - 1e-2 * grad / grad.norm())
    policy.set_theta(theta)
    assert float(after) < float(before.detach()) - 1e-6


def test_a_trained_policy_loads_back_as_an_agent(setting, tmp_path: Path) -> None:
    train_ring, experiment = setting[0], setting[1]
    policy = experiment.policy(dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    start = policy.theta()
    settings = replace(
        train_ring.Settings(),
        rings=2,
        updates=2,
        window=1.0,
        starts=2,
        settle=2.0,
        span=2.0,
        every=1.0,
    )
    rows, optimizer, state = train_ring.train(experiment, policy, settings)
    assert [row["episode"] for row in rows] == [1, 2]
    moved = (policy.theta() - start).abs()
    # Adam's first step moves every parameter the readout sees by the learning rate.
    seen = ~policy.unseen()
    assert float(moved[seen].min()) > 0.1 * settings.lr
    again = experiment.policy(dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    train_ring.train(experiment, again, settings)
    torch.testing.assert_close(again.theta(), policy.theta(), rtol=0, atol=0)
    train_ring.save_agent(tmp_path / "agent", experiment.config, policy, rows, optimizer, state)
    (agent,) = load_contenders([tmp_path / "agent"])
    torch.testing.assert_close(agent.controller.theta(), policy.theta(), rtol=0, atol=0)
    x = torch.tensor([[-3.0, 0.5, 3.0], [1.0, -1.0, 2.0]], dtype=torch.float64)
    torch.testing.assert_close(agent.controller(x), policy(x), rtol=0, atol=0)


def test_the_controlled_cars_are_those_lqrl_traffic_drives(setting) -> None:
    train_ring, ring = setting[0], setting[4]
    names = tuple(f"v{i:02d}" for i in range(ring.vehicles))
    for count in (1, 2, 4):
        items = parse_controlled(f"agent:{count}")
        chosen = choose(items, Scenario(Path(), Path(), names), torch.Generator())
        rows = train_ring.controlled_rows(ring, 3, f"1,{count}")
        # Ring 1 of 3 has `count` cars, at rows i Q + 1.
        assert [(r - 1) // 3 for r in rows.tolist() if r % 3 == 1] == [int(v[1:]) for v in chosen]
