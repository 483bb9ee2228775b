"""dJ/dtheta three ways (eq. 10): autograd, parameter-shift and batched finite differences."""

import dataclasses

import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.experiment import Experiment
from lqrl.policies.base import RowBatched
from lqrl.quantum import DiffMethod, circuit
from lqrl.quantum import gradients as gradients_module
from lqrl.train import Objective, gradient
from lqrl.train.objective import RegionPenalty
from lqrl.train.string_term import string_penalty

pytestmark = pytest.mark.usefixtures("one_thread")


def _setup(kind: str = "quantum", steps: int = 40, batch: int = 4, barrier: float = 0.0):
    # With the barrier term, starts closing in fast on the lead, where the barrier is crossed
    # and the policy brakes hard: eq. 15's plain tanh keeps u off the clip there, so every
    # step still carries a gradient.
    z0, v_r0 = ("[-15, -8]", "[-8, -4]") if barrier else ("[-2, 2]", "[-1, 1]")
    overshoot = 0.0 if barrier else 0.1
    cfg = apply_overrides(
        Config(),
        [
            f"policy.kind={kind}",
            f"plant.duration={steps * 0.05}",
            "lyapunov.candidate=certified",
            f"plant.init.ranges.z0={z0}",
            f"plant.init.ranges.v_r0={v_r0}",
            "policy.init_spread=0.3",
            f"policy.overshoot={overshoot}",
        ],
    )
    gen = torch.Generator().manual_seed(0)
    experiment = Experiment(cfg)
    policy = experiment.policy(dtype=torch.float64, generator=gen)
    x0, lead = experiment.evaluation.draw(batch, gen, torch.float64)
    objective = Objective(experiment.plant, experiment.training_barrier, barrier)
    return objective, policy, x0, lead


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


@pytest.mark.parametrize("barrier", [0.0, 5.0], ids=["J", "J-with-barrier"])
def test_three_methods_agree_on_a_short_horizon(barrier: float) -> None:
    objective, policy, x0, lead = _setup(barrier=barrier)
    grads = {
        m: gradient(m, policy, objective, x0, lead, fd_step=1e-5)
        for m in ("autograd", "param-shift", "fd")
    }
    ref = grads["autograd"]
    assert float(ref.grad.abs().max()) > 1e-3
    assert _rel(grads["param-shift"].grad, ref.grad) < 1e-8
    assert _rel(grads["fd"].grad, ref.grad) < 1e-4
    with torch.no_grad():
        J, traj = objective(policy, x0, lead)
    if barrier:
        assert float(objective.barrier_term(traj).sum()) > 0  # the term is exercised
    for g in grads.values():
        assert g.J == pytest.approx(float(J), rel=1e-12)
    # The policy's own circuit method is left as it was.
    assert policy.vqc.diff_method == DiffMethod.AUTOGRAD


def _with_region(objective, policy, weight=3.0):
    """The objective with a region term on 256 states of the shell 0.5 <= V <= 2.5, where the
    initial policy fails the condition on some and meets it on others."""
    experiment = Experiment(apply_overrides(Config(), ["lyapunov.candidate=certified"]))
    condition = experiment.condition(0.5, "continuous")
    states = condition.sample(0.5, 2.5, (5.0, 35.0), 256, torch.Generator().manual_seed(1))
    plant = experiment.config.plant
    region = RegionPenalty(condition, weight, states, plant.u_min, plant.u_max)
    return dataclasses.replace(objective, region=region)


def _with_augmented_region(objective, weight=3.0, equilibrium=50.0):
    """The objective with the certificate's region term on the realistic default car: 256
    errors of the projected shell 0.005 <= V <= 1.8 of the augmented candidate, at
    |a_l| <= 1, discrete, core 0.01, and the equilibrium term."""
    experiment = Experiment(apply_overrides(Config(), ["lyapunov.candidate=certified"]))
    condition = experiment.certificate_condition(1.0, "discrete")
    gen = torch.Generator().manual_seed(1)
    states = condition.shadow.sample(0.005, 1.8, (5.0, 35.0), 256, gen)
    plant = experiment.config.plant
    region = RegionPenalty(
        condition, weight, states, plant.u_min, plant.u_max, equilibrium, 0.01, 1.8
    )
    return dataclasses.replace(objective, region=region)


@pytest.mark.parametrize("kind", ["quantum", "mlp"])
def test_three_methods_agree_with_the_augmented_region_term(kind: str) -> None:
    objective, policy, x0, lead = _setup(kind, steps=20)
    objective = _with_augmented_region(objective)
    region = objective.region
    methods = ("autograd", "param-shift", "fd") if kind == "quantum" else ("autograd", "fd")
    grads = {m: gradient(m, policy, objective, x0, lead, fd_step=1e-5) for m in methods}
    ref = grads["autograd"]
    if kind == "quantum":
        assert _rel(grads["param-shift"].grad, ref.grad) < 1e-8
    assert _rel(grads["fd"].grad, ref.grad) < 1e-4
    # Both parts are exercised and each moves the gradient.
    for part in (
        dataclasses.replace(region, equilibrium=0.0),
        dataclasses.replace(region, weight=0.0),
    ):
        with torch.no_grad():
            assert float(part(policy)[0]) > 0
        alone = dataclasses.replace(objective, region=part)
        assert _rel(ref.grad, gradient("autograd", policy, alone, x0, lead).grad) > 1e-4


def test_the_augmented_region_term_bounds_every_actuator_state() -> None:
    """The term's F at an error bounds the discrete condition (written out here from the
    plant's step) at every actuator state y of the shell over it: never below the worst of
    4000 sampled y and 41 lead accelerations, so where it is <= 0 none of them fails."""
    objective, policy, _, _ = _setup(steps=5)
    objective = _with_augmented_region(objective, weight=2.0, equilibrium=7.0)
    region, cond = objective.region, objective.region.condition
    # Errors whose projected V leaves the actuator's state room inside the shell.
    e_all = region.states[:, :2]
    shadow = torch.as_tensor(cond.shadow.p, dtype=e_all.dtype)
    x = region.states[torch.einsum("ni,ij,nj->n", e_all, shadow, e_all) < 1.0][:64]
    assert len(x) == 64
    cand = Experiment(Config()).augmented_candidate
    a, b, e, p = (torch.as_tensor(m, dtype=x.dtype) for m in (cand.a, cand.b, cand.e, cand.p))
    with torch.no_grad():
        u = torch.clamp(policy(x), region.u_min, region.u_max)
        relaxed = cond.relaxed(x[:, :2], u, 0.01, 1.8, cond.multipliers())
    # Many actuator states per error inside the shell, and the worst a_l on a fine grid.
    y = torch.randn(64, 4000, 3, generator=torch.Generator().manual_seed(2), dtype=x.dtype)
    y = 1.5 * y
    xi = torch.cat((x[:, None, :2].expand(64, 4000, 2), y), -1)
    v = torch.einsum("nki,ij,nkj->nk", xi, p, xi)
    inside = (v >= 0.01) & (v < 1.8)
    worst = torch.full_like(v, -torch.inf)
    for a_l in torch.linspace(-1.0, 1.0, 41, dtype=x.dtype):
        step = xi @ a.T + u[:, None, None] * b[:, 0] + a_l * e[:, 0]
        nxt = xi + cand.dt * step
        v_next = torch.einsum("nki,ij,nkj->nk", nxt, p, nxt)
        f = (v_next - v) / cand.dt + cand.c * v - cand.sigma * a_l**2
        worst = torch.maximum(worst, f)
    worst = torch.where(inside, worst, -torch.inf).max(1).values
    assert bool(inside.sum(1).min() > 100)
    assert bool((worst <= relaxed + 1e-9).all())  # a bound: never below the sampled worst
    assert 0 < int((relaxed > 0).sum()) < 64  # the initial policy fails at some errors only
    with torch.no_grad():
        term = objective.region_term(policy)
        rest = torch.cat(
            (torch.zeros(len(region.states), 2, dtype=x.dtype), region.states[:, 2:]), -1
        )
        u_rest = torch.clamp(policy(rest), region.u_min, region.u_max)
        u_all = torch.clamp(policy(region.states), region.u_min, region.u_max)
        f_all = cond.relaxed(region.states[:, :2], u_all, 0.01, 1.8, cond.multipliers())
        rows = objective.region_term(RowBatched(policy, policy.theta().repeat(3, 1)), 3)
    expected = 2.0 * torch.relu(f_all).mean() + 7.0 * (u_rest**2).mean()
    torch.testing.assert_close(term[0], expected)
    torch.testing.assert_close(rows, term.repeat(3))


@pytest.mark.parametrize("kind", ["quantum", "mlp"])
def test_three_methods_agree_with_the_region_term(kind: str) -> None:
    objective, policy, x0, lead = _setup(kind, steps=20)
    objective = _with_region(objective, policy)
    methods = ("autograd", "param-shift", "fd") if kind == "quantum" else ("autograd", "fd")
    grads = {m: gradient(m, policy, objective, x0, lead, fd_step=1e-5) for m in methods}
    ref = grads["autograd"]
    with torch.no_grad():
        term = objective.region_term(policy)
        J, _ = objective(policy, x0, lead)
    assert 0 < float(term[0]) and float(term[0]) < float(-J)  # exercised, not dominant
    if kind == "quantum":
        assert _rel(grads["param-shift"].grad, ref.grad) < 1e-8
    assert _rel(grads["fd"].grad, ref.grad) < 1e-4
    plain = dataclasses.replace(objective, region=None)
    without = gradient("autograd", policy, plain, x0, lead)
    # The term moves the gradient, and J is the rollout's J less the term.
    assert _rel(ref.grad, without.grad) > 1e-3
    assert ref.J == pytest.approx(without.J - float(term[0]), rel=1e-12)
    for g in grads.values():
        assert g.J == pytest.approx(float(J), rel=1e-12)


def test_the_region_term_is_its_formula() -> None:
    objective, policy, _, _ = _setup(steps=5)
    objective = _with_region(objective, policy, weight=2.0)
    region = objective.region
    with torch.no_grad():
        term = objective.region_term(policy)
        u = torch.clamp(policy(region.states), region.u_min, region.u_max)
        f = region.condition.value(region.states[:, :2], u)
        rows = objective.region_term(RowBatched(policy, policy.theta().repeat(3, 1)), 3)
    torch.testing.assert_close(term, 2.0 * torch.relu(f).mean()[None])
    torch.testing.assert_close(rows, term.repeat(3))


def test_the_barrier_term_is_its_formula() -> None:
    objective, policy, x0, lead = _setup(barrier=2.0)
    with torch.no_grad():
        J, traj = objective(policy, x0, lead)
    h = objective.barrier(traj.state())
    expected = 2.0 * (torch.relu(-h) ** 2 * traj.alive).sum(0)
    torch.testing.assert_close(objective.barrier_term(traj), expected)
    plain = dataclasses.replace(objective, barrier_weight=0.0)
    torch.testing.assert_close(J, (plain.per_episode(traj) - expected).mean())


def test_mlp_gradients_agree() -> None:
    objective, policy, x0, lead = _setup("mlp", steps=20)
    ref = gradient("autograd", policy, objective, x0, lead)
    fd = gradient("fd", policy, objective, x0, lead, fd_step=1e-5)
    assert _rel(fd.grad, ref.grad) < 1e-4


class _Counting(Objective):
    def rollout(self, controller, x0, lead):
        self.calls.append(x0.shape[0])
        return super().rollout(controller, x0, lead)


def test_fd_is_one_batched_rollout_and_spsa_points_uphill() -> None:
    objective, policy, x0, lead = _setup(steps=20)
    counting = _Counting(objective.plant)
    object.__setattr__(counting, "calls", [])
    gradient("fd", policy, counting, x0, lead)
    assert counting.calls == [(2 * policy.n_params + 1) * x0.shape[0]]
    ref = gradient("autograd", policy, objective, x0, lead).grad
    spsa = gradient(
        "fd",
        policy,
        objective,
        x0,
        lead,
        fd_mode="spsa",
        spsa_samples=64,
        generator=torch.Generator().manual_seed(1),
    ).grad
    assert float(torch.nn.functional.cosine_similarity(spsa, ref, dim=0)) > 0.5


@pytest.mark.parametrize("platoon", [False, True], ids=["J", "J-with-platoon-term"])
@pytest.mark.parametrize("method", ["autograd", "param-shift", "fd"])
def test_circuit_evaluations_are_counted(method, platoon, monkeypatch) -> None:
    objective, policy, x0, lead = _setup(steps=10, batch=3)
    if platoon:
        cfg = apply_overrides(Config(), ["train.platoon.delay=0.3", "train.platoon.points=16"])
        objective = dataclasses.replace(objective, platoon=string_penalty(cfg))
    rows = []
    # Every fused evaluation builds its encoding states [*k, 2^n, B] (one per circuit), the
    # gate path not; the closed form evaluates one circuit per output; the shifted weights
    # are evaluated against the unshifted states, 2 K_w circuits per output, once per Function.
    for name in ("product_amplitudes", "expval_gates", "harmonic_expval", "harmonic_rows"):
        real = getattr(circuit, name)

        def counting(*args, real=real, name=name):
            out = real(*args)
            fused = name == "product_amplitudes"
            rows.append(out.numel() // out.shape[-2] if fused else out.numel())
            return out

        monkeypatch.setattr(circuit, name, counting)
    differences = gradients_module._Shifts.differences

    def shifted(self, *args):
        if self.d_w is None and self.d_observable is None:
            outputs = torch.broadcast_shapes(self.phi.shape[:-2], self.weights.shape[:-3])
            rows.append(2 * self.weights.shape[-3:].numel() * outputs.numel())
        return differences(self, *args)

    monkeypatch.setattr(gradients_module._Shifts, "differences", shifted)
    result = gradient(method, policy, objective, x0, lead)
    assert result.circuit_evals == sum(rows)
