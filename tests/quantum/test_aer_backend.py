"""`execution.backend=aer`: every circuit run as exported QASM on Qiskit Aer agrees with lqrl's
own engine within sampling error, at fixed states and along a short closed loop."""

import math

import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.envs import rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.quantum import VQC, NoiseModel
from lqrl.quantum.shots import standard_error
from lqrl.train import train

pytest.importorskip("qiskit_aer")
from lqrl.quantum.aer import AerBackend

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize(
    "noise", [None, NoiseModel(depolarizing=0.02, amplitude_damping=0.01, readout=0.03)]
)
def test_aer_estimates_follow_the_engine_at_fixed_states(noise) -> None:
    shots = 4000
    model = VQC(
        3, 2, dtype=torch.complex128, noise=noise, generator=torch.Generator().manual_seed(0)
    )
    x = torch.randn(128, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 2
    with torch.no_grad():
        exact = model(x)
        model.aer = AerBackend(model.spec, shots, noise, torch.Generator().manual_seed(2))
        sampled = model(x)
        again = AerBackend(model.spec, shots, noise, torch.Generator().manual_seed(2))
        model.aer = again
        assert torch.equal(model(x), sampled)  # seeded: the same counts
    assert again.spent == shots * 128
    bound = 5 * standard_error(exact, shots) + 1e-12
    assert bool(((sampled - exact).abs() <= bound).all())


def test_aer_closed_loop_agrees_with_the_native_shot_path(default_agents) -> None:
    """64 episodes of 1 s from spread starts at 500 shots a step, once on each backend: the
    episode means of the final state and of u agree to 5 standard errors of their difference."""
    policy, _ = default_agents["quantum"]
    stats = []
    for backend in ("lqrl", "aer"):
        cfg = apply_overrides(
            Config(),
            [
                "plant.duration=1.0",
                "plant.init.ranges.z0=[-3, 3]",
                "plant.init.ranges.v_r0=[-2, 2]",
                "execution.shots=500",
                f"execution.backend={backend}",
            ],
        )
        experiment = Experiment(cfg)
        x0, lead = experiment.evaluation.draw(64, torch.Generator().manual_seed(3), torch.float64)
        with torch.no_grad():
            traj = rollout(experiment.executed(policy), experiment.plant, x0, lead)
        stats.append(torch.stack((traj.x_final[:, 0], traj.x_final[:, 1], traj.u.mean(0))))
    native, aer = stats
    n = native.shape[1]
    spread = ((native.var(1) + aer.var(1)) / n).sqrt()
    assert bool(((native.mean(1) - aer.mean(1)).abs() <= 5 * spread + 1e-9).all())
    assert not torch.equal(native, aer)  # two independent streams of shots
    assert math.isfinite(float(spread.sum())) and float(spread.min()) > 0


def test_the_certificate_and_its_counterexamples_use_the_exact_circuit(default_agents) -> None:
    policy, _ = default_agents["quantum"]
    cfg = apply_overrides(Config(), ["execution.shots=10", "execution.backend=aer"])
    experiment = Experiment(cfg)
    run = experiment.executed(policy)
    assert run.vqc.aer is not None
    loop = experiment.closed_loop(run)
    x = torch.tensor([[0.3, -0.2, 20.0], [-0.5, 0.4, 10.0]], dtype=torch.float64)
    exact = Experiment(Config()).closed_loop(policy).point(x)
    assert torch.equal(loop.point(x), exact) and torch.equal(loop.point(x), exact)


def test_aer_backend_needs_shots_and_does_not_train(tmp_path) -> None:
    with pytest.raises(InputError, match="backend=aer samples every circuit"):
        apply_overrides(Config(), ["execution.backend=aer"])
    cfg = apply_overrides(
        Config(),
        ["execution.backend=aer", "execution.shots=10", "train.grad=param-shift"],
    )
    with pytest.raises(InputError, match="is for validation runs"):
        train(cfg, tmp_path / "refused", progress=False)
    assert Experiment(cfg).execution_text == "10 shots, on Qiskit Aer"
