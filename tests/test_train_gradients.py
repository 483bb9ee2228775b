"""dJ/dtheta three ways (eq. 10): autograd, parameter-shift and batched finite differences."""

import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.experiment import Experiment
from lqrl.quantum import DiffMethod, circuit
from lqrl.train import gradient, objective
from lqrl.train import gradients as gradients_module

pytestmark = pytest.mark.usefixtures("one_thread")


def _setup(kind: str = "quantum", steps: int = 40, batch: int = 4):
    cfg = apply_overrides(
        Config(),
        [
            f"policy.kind={kind}",
            f"plant.duration={steps * 0.05}",
            "lyapunov.candidate=certified",
            "plant.init.ranges.z0=[-2, 2]",
            "plant.init.ranges.v_r0=[-1, 1]",
            "policy.init_spread=0.3",
        ],
    )
    gen = torch.Generator().manual_seed(0)
    experiment = Experiment(cfg)
    policy = experiment.policy(dtype=torch.float64, generator=gen)
    x0, lead = experiment.evaluation.draw(batch, gen, torch.float64)
    return experiment.plant, policy, x0, lead


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def test_three_methods_agree_on_a_short_horizon() -> None:
    plant, policy, x0, lead = _setup()
    grads = {
        m: gradient(m, policy, plant, x0, lead, fd_step=1e-5)
        for m in ("autograd", "param-shift", "fd")
    }
    ref = grads["autograd"]
    assert float(ref.grad.abs().max()) > 1e-3
    assert _rel(grads["param-shift"].grad, ref.grad) < 1e-8
    assert _rel(grads["fd"].grad, ref.grad) < 1e-4
    with torch.no_grad():
        J, _ = objective(policy, plant, x0, lead)
    for g in grads.values():
        assert g.J == pytest.approx(float(J), rel=1e-12)
    # The policy's own circuit method is left as it was.
    assert policy.vqc.diff_method == DiffMethod.AUTOGRAD


def test_mlp_gradients_agree() -> None:
    plant, policy, x0, lead = _setup("mlp", steps=20)
    ref = gradient("autograd", policy, plant, x0, lead)
    fd = gradient("fd", policy, plant, x0, lead, fd_step=1e-5)
    assert _rel(fd.grad, ref.grad) < 1e-4


def test_fd_is_one_batched_rollout_and_spsa_points_uphill(monkeypatch) -> None:
    plant, policy, x0, lead = _setup(steps=20)
    calls = []
    real = gradients_module.objective

    def counting(controller, plant_, x, lead_):
        calls.append(x.shape[0])
        return real(controller, plant_, x, lead_)

    monkeypatch.setattr(gradients_module, "objective", counting)
    gradient("fd", policy, plant, x0, lead)
    assert calls == [(2 * policy.n_params + 1) * x0.shape[0]]
    ref = gradient("autograd", policy, plant, x0, lead).grad
    spsa = gradient(
        "fd",
        policy,
        plant,
        x0,
        lead,
        fd_mode="spsa",
        spsa_samples=64,
        generator=torch.Generator().manual_seed(1),
    ).grad
    assert float(torch.nn.functional.cosine_similarity(spsa, ref, dim=0)) > 0.5


@pytest.mark.parametrize("method", ["autograd", "param-shift", "fd"])
def test_circuit_evaluations_are_counted(method, monkeypatch) -> None:
    plant, policy, x0, lead = _setup(steps=10, batch=3)
    rows = []
    for name in ("expval_fused", "expval_gates"):
        real = getattr(circuit, name)

        def counting(spec, phi, weights, real=real):
            out = real(spec, phi, weights)
            rows.append(out.numel())
            return out

        monkeypatch.setattr(circuit, name, counting)
    result = gradient(method, policy, plant, x0, lead)
    assert result.circuit_evals == sum(rows)
