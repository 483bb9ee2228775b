"""The platoon term of J (lqrl.train.string_term): its linearisation is the linear test's, its
peak the linear test's over the same frequencies, and its gradient the same by all three
methods."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.policies.base import RowBatched
from lqrl.train import Objective, gradient
from lqrl.train.string_term import UNSTABLE, string_penalty
from lqrl.verify.margins import linearise
from lqrl.verify.string import gamma, omega_grid, peak

pytestmark = pytest.mark.usefixtures("one_thread")

DESIGN = [
    "train.platoon.delay=0.3",
    "train.platoon.rungs=5",
    "train.platoon.weight=2.0",
    "train.platoon.points=60",
]


def _setup(kind: str = "quantum"):
    cfg = apply_overrides(
        Config(), [f"policy.kind={kind}", "plant.duration=0.5", "policy.init_spread=0.3", *DESIGN]
    )
    experiment = Experiment(cfg)
    generator = torch.Generator().manual_seed(0)
    policy = experiment.policy(dtype=torch.float64, generator=generator)
    x0, lead = experiment.evaluation.draw(2, generator, torch.float64)
    objective = Objective(experiment.plant, platoon=string_penalty(cfg))
    return cfg, experiment, objective, policy, x0, lead


def test_the_term_is_the_linear_test_along_the_ladder() -> None:
    cfg, experiment, objective, policy, _, _ = _setup()
    term = objective.platoon
    with torch.no_grad():
        z_eq, gains = term.linearise(policy)
    loop = linearise(policy, 20.0)
    assert float(z_eq[0]) == pytest.approx(loop.z_eq, abs=1e-9)
    np.testing.assert_allclose(gains.numpy(), loop.d, rtol=1e-6, atol=1e-9)
    omega = omega_grid(cfg.plant.dt, 60)
    excess = []
    for delay in (0.1, 0.15, 0.2, 0.25, 0.3):
        design = dataclasses.replace(experiment.actuator, delay=delay)
        if math.isinf(peak(loop, experiment.dynamics, cfg.plant.dt, design)[0]):
            excess.append(UNSTABLE)
        else:
            response = gamma(loop, experiment.dynamics, cfg.plant.dt, design, omega)
            excess.append(max(np.abs(response).max() - 1.0, 0.0))
    # The initial policy: string-unstable at its own delay, its loop unstable at the last two.
    assert excess[0] > 0.1 and excess[-2:] == [UNSTABLE, UNSTABLE]
    with torch.no_grad():
        value = objective.platoon_term(policy)
        rows = objective.platoon_term(RowBatched(policy, policy.theta().repeat(3, 1)), 3)
    assert float(value[0]) == pytest.approx(2.0 * sum(excess), rel=1e-6)
    torch.testing.assert_close(rows, value.repeat(3))


def test_three_methods_agree_with_the_platoon_term() -> None:
    # The initial MLP's loop is unstable at every rung (k_vr < 0): its term is a constant.
    _, _, objective, policy, x0, lead = _setup()
    methods = ("autograd", "param-shift", "fd")
    grads = {m: gradient(m, policy, objective, x0, lead, fd_step=1e-5) for m in methods}
    ref = grads["autograd"]
    plain = dataclasses.replace(objective, platoon=None)
    without = gradient("autograd", policy, plain, x0, lead)
    with torch.no_grad():
        term = float(objective.platoon_term(policy)[0])
    assert term > 0
    # The slopes divide round-off by 2 STEP: the policy's kernels with and without a graph
    # differ in the last bits, the term by up to ~1e-10.
    assert ref.J == pytest.approx(without.J - term, abs=1e-8)
    # The term's gradient alone, by each method: it moves the gradient, and the methods agree
    # on it (fd differentiates the bisection, the others the Newton step).
    alone = {m: g.grad - without.grad for m, g in grads.items()}
    assert float(alone["autograd"].abs().max()) > 1e-3 * float(without.grad.abs().max())
    assert _rel(alone["param-shift"], alone["autograd"]) < 1e-8
    assert _rel(alone["fd"], alone["autograd"]) < 1e-4


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def test_the_platoon_term_under_shots_is_one_line() -> None:
    cfg = apply_overrides(Config(), ["execution.shots=100", *DESIGN])
    with pytest.raises(InputError, match=r"train\.platoon"):
        string_penalty(cfg)
    assert string_penalty(Config()) is None


def test_lqrl_train_takes_the_term(tmp_path) -> None:
    from lqrl.train import train

    short = ["train.episodes=1", "train.batch=2", "train.duration=0.5", "train.region=null"]
    thetas = []
    for extra in ([], DESIGN):
        cfg = apply_overrides(Config(), [*short, *extra])
        thetas.append(train(cfg, tmp_path / str(len(thetas)), progress=False).policy.theta())
    assert float((thetas[0] - thetas[1]).abs().max()) > 1e-6
