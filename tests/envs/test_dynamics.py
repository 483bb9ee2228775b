"""One model of eq. 1-4: the plant, the LQR, both candidates and the shield agree with it."""

import numpy as np
import pytest
import scipy.linalg
import torch

from lqrl.config import apply_overrides
from lqrl.control import LQRController
from lqrl.envs import ErrorDynamics
from lqrl.experiment import Experiment
from tests.helpers import IDEAL

F64 = torch.float64


def _states(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random states with both cars well above standstill, controls and lead accelerations."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.stack(
        (
            10 * torch.randn(n, generator=gen, dtype=F64),
            3 * torch.randn(n, generator=gen, dtype=F64),
            10 + 20 * torch.rand(n, generator=gen, dtype=F64),
        ),
        dim=-1,
    )
    u = 6 * torch.rand(n, generator=gen, dtype=F64) - 3
    a_l = 4 * torch.rand(n, generator=gen, dtype=F64) - 2
    return x, u, a_l


def test_state_maps_invert_each_other() -> None:
    model = ErrorDynamics(h=1.2, d0=5.0)
    x, _, _ = _states(1000, 0)
    back = model.observe(model.gap(x), model.lead_speed(x), x[:, 2])
    torch.testing.assert_close(back, x, rtol=0, atol=1e-12)
    assert model.gap(torch.tensor([0.0, 0.0, 20.0], dtype=F64)).item() == pytest.approx(29.0)


def test_linear_form_is_eq_2_to_4() -> None:
    model = ErrorDynamics(h=1.5, d0=4.0)
    a, b, e = model.matrices
    np.testing.assert_array_equal(a, [[0, 1, 0], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(b, [-1.5, -1, 1])
    np.testing.assert_array_equal(e, [0, 1, 0])
    x, u, a_l = _states(100, 1)
    z_dot = x[:, 1] - 1.5 * u
    expected = torch.stack((z_dot, a_l - u, u), dim=-1)
    torch.testing.assert_close(model.rate(x, u, a_l), expected, rtol=0, atol=1e-14)


def test_the_plant_steps_the_linear_form_exactly() -> None:
    """Euler on the kinematics (what the plant integrates) is Euler on x_dot = A x + B u + E a_l
    while neither car stops: the plant's next state is x + dt x_dot."""
    experiment = Experiment(IDEAL)
    plant, model = experiment.plant, experiment.dynamics
    x, u, a_l = _states(2000, 2)
    state = plant.initial(x)
    _, nxt = plant.step(state, u, a_l)
    expected = x + plant.dt * model.rate(x, u, a_l)
    torch.testing.assert_close(plant.observe(nxt), expected, rtol=0, atol=1e-12)


def test_the_lqr_is_designed_on_the_same_model() -> None:
    """The LQR solves the Riccati equation of the model's Euler discretisation, and the plant's
    closed loop under it follows e_k+1 = (I + dt (A + B K)) e_k + dt E a_l while unsaturated."""
    cfg = apply_overrides(IDEAL, ["plant.h=1.6", "plant.dt=0.02", "reward.w_a=0.3"])
    experiment = Experiment(cfg)
    a, b, e = experiment.dynamics.error_matrices()
    dt = cfg.plant.dt
    a_d, b_d = np.eye(2) + dt * a, dt * b
    q, r = np.diag([1.0, 0.0]), np.array([[0.3]])
    p = scipy.linalg.solve_discrete_are(a_d, b_d, q, r)
    k = experiment.lqr.gain
    np.testing.assert_allclose(k, -np.linalg.solve(r + b_d.T @ p @ b_d, b_d.T @ p @ a_d))
    closed = np.eye(2) + dt * (a + b @ k)
    assert np.max(np.abs(np.linalg.eigvals(closed))) < 1
    x0 = torch.tensor([[0.3, -0.2, 20.0]], dtype=F64)
    state, controller = experiment.plant.initial(x0), LQRController(experiment.lqr)
    errors, a_l = np.array([0.3, -0.2]), 0.1
    for _ in range(200):
        u, _ = controller.step(experiment.plant.observe(state), x0[:, :0])
        assert abs(u.item()) < 3  # unsaturated
        _, state = experiment.plant.step(state, u, torch.full((1,), a_l, dtype=F64))
        errors = closed @ errors + dt * e[:, 0] * a_l
    np.testing.assert_allclose(experiment.plant.observe(state)[0, :2].numpy(), errors, atol=1e-10)


@pytest.mark.parametrize("kind", ["paper", "certified"])
def test_both_candidates_differentiate_along_the_model(kind: str) -> None:
    """V_dot = grad V . x_dot with x_dot from the model, for either candidate, and V along the
    plant's own Euler steps changes at that rate to O(dt)."""
    cfg = apply_overrides(IDEAL, [f"lyapunov.candidate={kind}", "plant.dt=0.001"])
    experiment = Experiment(cfg)
    cand, plant = experiment.candidate, experiment.plant
    x, u, a_l = _states(500, 3)
    xg = x.clone().requires_grad_()
    (grad,) = torch.autograd.grad(cand.value(xg).sum(), xg)
    rate = experiment.dynamics.rate(x, u, a_l)
    torch.testing.assert_close(cand.derivative(x, u, a_l), (grad * rate).sum(-1))
    _, nxt = plant.step(plant.initial(x), u, a_l)
    finite = (cand.value(plant.observe(nxt)) - cand.value(x)) / plant.dt
    scale = cand.derivative(x, u, a_l).abs() + rate.norm(dim=-1) ** 2
    assert ((finite - cand.derivative(x, u, a_l)).abs() / scale).max() < 5e-3


def test_the_shield_barrier_predicts_the_plant_gap() -> None:
    """The shield's bound is computed on the plant's next state: braking at the bound while the
    lead brakes at lead_decel leaves the barrier H at exactly 0 after the plant's step."""
    experiment = Experiment(IDEAL)
    shield, plant = experiment.shield, experiment.plant
    x, _, _ = _states(20_000, 4)
    gap = 0.5 + 40 * torch.rand(20_000, generator=torch.Generator().manual_seed(5), dtype=F64)
    x[:, 0] = gap - plant.dynamics.gap(x * torch.tensor([0.0, 1.0, 1.0], dtype=F64))
    bound, _ = shield.barrier.bound(x)
    ok = torch.isfinite(bound) & (bound > -50) & (bound < 50)
    assert ok.sum() > 1000
    x, bound = x[ok], bound[ok]
    assert plant.shield is None
    lead = torch.full_like(bound, -shield.barrier.lead_decel)
    _, nxt = plant.step(plant.initial(x), bound, lead)
    # Where neither car stops within the step and the plant does not clip the bound to
    # [u_min, u_max], H lands on 0.
    v_l, v_e = plant.dynamics.lead_speed(x), x[:, 2]
    moving = (v_e + plant.dt * bound > 0) & (v_l - plant.dt * shield.barrier.lead_decel > 0)
    inside = moving & (bound >= plant.u_min) & (bound <= plant.u_max)
    assert inside.sum() > 100
    after = shield.barrier(plant.observe(nxt))[inside]
    assert after.abs().max().item() < 1e-9
