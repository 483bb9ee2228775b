"""The plant and the rollout: Euler exactness, batching, gradients, physical limits, figures."""

import numpy as np
import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.control import LinearController, LQRController, MemorylessController, ZeroController
from lqrl.envs import paper_lead, rollout
from lqrl.experiment import Experiment
from tests.helpers import IDEAL, Gains, episodes, metric, run

# The paper's own candidate (eq. 5-8); the embedded default uses the certified one.
PAPER = apply_overrides(IDEAL, ["lyapunov.candidate=paper"])

F64 = torch.float64


class _Constant(MemorylessController):
    def __init__(self, u: float) -> None:
        super().__init__()
        self.u = u

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full_like(x[..., 0], self.u)


def _constant_lead(cfg: Config, a_l: float):
    _, x0, lead = episodes(cfg)
    return x0, type(lead)(
        dt=lead.dt, a_l=torch.full_like(lead.a_l, a_l), v_l=None, valid=lead.valid, names=lead.names
    )


@pytest.mark.parametrize("dt", [0.05, 0.01])
def test_euler_equals_analytic_solution_to_first_order(dt: float) -> None:
    """Constant u and a_l: z(t) = z0 + (v_r0 - h u) t + (a_l - u) t^2 / 2. Euler's z_N differs by
    exactly -(a_l - u) t dt / 2 (the O(dt) term); v_r and v_e are exact."""
    cfg = apply_overrides(
        PAPER, [f"plant.dt={dt}", "plant.duration=5", "plant.init.z0=1.5", "plant.init.v_r0=2"]
    )
    u, a_l, h = 0.3, -0.4, 1.2
    x0, lead = _constant_lead(cfg, a_l)
    traj = rollout(_Constant(u), Experiment(cfg).plant, x0, lead)
    t = lead.steps * dt
    z_exact = 1.5 + (2.0 - h * u) * t + (a_l - u) * t**2 / 2
    assert not bool(traj.collided.any())
    z, v_r, v_e = traj.x_final[0].tolist()
    assert z - z_exact == pytest.approx(-(a_l - u) * t * dt / 2, rel=1e-9)
    assert v_r == pytest.approx(2.0 + (a_l - u) * t, rel=1e-12)
    assert v_e == pytest.approx(20.0 + u * t, rel=1e-12)


def test_state_is_eq_1() -> None:
    traj = run(LinearController(0.5, 0.5), apply_overrides(PAPER, ["scenario.name=random"]), 4)
    torch.testing.assert_close(traj.z, traj.d - (5.0 + 1.2 * traj.v_e))
    torch.testing.assert_close(traj.v_r, traj.v_l - traj.v_e)
    torch.testing.assert_close(traj.t[:, 0], torch.arange(600, dtype=F64) * 0.05)


def test_batch_equals_loop() -> None:
    cfg = apply_overrides(
        PAPER,
        [
            "scenario.name=random",
            "plant.init.ranges.z0=[-3, 3]",
            "plant.init.ranges.v_r0=[-2, 2]",
            "plant.init.ranges.v_e0=[10, 25]",
            "lyapunov.shield.enabled=true",
        ],
    )
    experiment, x0, lead = episodes(cfg, 5)
    plant = experiment.plant
    batched = rollout(LinearController(0.8, 0.9), plant, x0, lead)
    for i in range(5):
        single = rollout(LinearController(0.8, 0.9), plant, x0[[i]], lead.select(i))
        for name in ("z", "v_r", "v_e", "u", "a_l", "V", "V_dot", "reward", "shield_active"):
            torch.testing.assert_close(getattr(single, name)[:, 0], getattr(batched, name)[:, i])


def test_rollout_is_differentiable_in_gains_and_initial_state() -> None:
    cfg = apply_overrides(PAPER, ["plant.duration=10", "plant.init.z0=2"])
    experiment, x0, lead = episodes(cfg)
    gains = torch.tensor([0.5, 0.7], dtype=F64, requires_grad=True)
    x0 = x0.clone().requires_grad_()

    def objective(k: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        traj = rollout(Gains(k), experiment.plant, start, lead)
        return traj.returns().sum() - traj.penalty.sum()

    dk, dx = torch.autograd.grad(objective(gains, x0), (gains, x0))
    eps = 1e-6
    for i in range(2):
        step = torch.zeros(2, dtype=F64)
        step[i] = eps
        with torch.no_grad():
            fd = (objective(gains + step, x0) - objective(gains - step, x0)) / (2 * eps)
        assert dk[i].item() == pytest.approx(fd.item(), rel=1e-5)
    for j in (0, 2):  # z0 and v_e0 (v_r0 moves the lead too: same formula, also differentiable)
        step = torch.zeros_like(x0)
        step[0, j] = eps
        with torch.no_grad():
            fd = (objective(gains, x0 + step) - objective(gains, x0 - step)) / (2 * eps)
        assert dx[0, j].item() == pytest.approx(fd.item(), rel=1e-5)


def test_float32_follows_x0() -> None:
    experiment = Experiment(PAPER)
    traj = run(LQRController(experiment.lqr), PAPER, dtype=torch.float32)
    assert traj.z.dtype == torch.float32 and traj.z.shape == (600, 1)
    assert metric(traj, "rmse_z") == pytest.approx(0.0217, abs=2e-4)


def test_speeds_never_go_below_zero() -> None:
    cfg = apply_overrides(PAPER, ["scenario.name=hard-brake", "plant.duration=40"])
    traj = run(_Constant(-3.0), cfg, 8)
    assert traj.v_l.min().item() == 0.0 and traj.v_e.min().item() == 0.0
    stopped = traj.v_l == 0
    assert bool((traj.a_l[stopped] == 0).all())  # a stopped lead stays stopped
    assert bool((traj.v_e[-1] == 0).all())


def test_collision_is_flagged_and_freezes_the_episode() -> None:
    cfg = apply_overrides(PAPER, ["scenario.name=hard-brake"])
    traj = run(ZeroController(), cfg, 4)
    assert bool(traj.collided[-1].all())
    for i in range(4):
        k = int(torch.nonzero(traj.collided[:, i])[0])
        assert traj.d[k, i] > 0 and traj.d[k + 1, i] <= 0  # reported, not hidden
        assert bool((traj.d[k + 1 :, i] == traj.d[k + 1, i]).all())
        assert not traj.alive[k + 1 :, i].any()
        assert bool((traj.reward[k + 1 :, i] == -cfg.reward.collision_penalty).all())
        assert bool((traj.penalty[k + 1 :, i] == 0).all())
    assert bool((torch.minimum(traj.d.min(0).values, traj.d_final) <= 0).all())
    assert metric(traj, "min_gap") <= 0 and metric(traj, "collisions") == 4


def test_reward_is_eq_9_with_jerk() -> None:
    traj = run(LinearController(1.0, 1.0), apply_overrides(PAPER, ["reward.w_j=0.5"]))
    u = traj.u[:, 0]
    u_prev = torch.cat((torch.zeros(1, dtype=F64), u[:-1]))
    expected = -(traj.z[:, 0] ** 2 + 0.1 * u**2 + 0.5 * (u - u_prev) ** 2)
    torch.testing.assert_close(traj.reward[:, 0], expected)


def test_zero_control_and_lqr_reproduce_the_quoted_figures() -> None:
    """Paper scenario, 30 s, dt 0.05, v0 20, z0 = v_r0 = 0, w_z 1, w_a 0.1 (the issue's figures,
    computed independently): zero control RMSE_z 41.27 m; LQR 0.022 m, return -32.9."""
    cfg = PAPER
    zero = run(ZeroController(), cfg)
    assert metric(zero, "rmse_z") == pytest.approx(41.27, abs=0.05)
    lqr = run(LQRController(Experiment(cfg).lqr), cfg)
    assert metric(lqr, "rmse_z") == pytest.approx(0.022, abs=5e-4)
    assert lqr.returns().item() == pytest.approx(-32.9, abs=0.05)
    assert not bool(lqr.collided.any())


def _preview_optimum(cfg: Config) -> float:
    """The best return any control sequence can reach knowing a_l in advance: a least-squares
    problem over the 600 controls of the Euler plant (no saturation), solved densely."""
    dt, h, n = cfg.plant.dt, cfg.plant.h, 600
    a_l = paper_lead(torch.arange(n, dtype=F64) * dt).numpy()
    # z_k = sum_j G[k, j] u_j + g_k
    k, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    lag = (k - j).astype(float)
    gain = np.where(lag >= 1, -h * dt - dt**2 * (lag - 1), 0.0)
    drift = dt**2 * np.where(lag >= 1, lag - 1, 0.0) @ a_l
    hess = gain.T @ gain + cfg.reward.w_a * np.eye(n)
    u = np.linalg.solve(hess, -gain.T @ drift)
    z = gain @ u + drift
    return float(-(z @ z + cfg.reward.w_a * u @ u))


def test_no_controller_beats_the_preview_optimum() -> None:
    """The LQR is optimal without knowledge of a_l; with it, -32.16 is the floor of the cost. The
    textbook CTH law (k2 = 1/h) holds z = 0 at the effort bound 32.6."""
    cfg = PAPER
    best = _preview_optimum(cfg)
    assert best == pytest.approx(-32.16, abs=0.01)
    cth = run(LinearController(0.5 / 1.2, 1 / 1.2), cfg)
    assert metric(cth, "rmse_z") < 1e-9
    assert cth.returns().item() == pytest.approx(-32.6, abs=0.05)
    for gains in [(2.83, 0.76), (0.4, 0.8), (3.0, 1.0), (0.5 / 1.2, 1 / 1.2)]:
        assert run(LinearController(*gains), cfg).returns().item() < best
