"""The rollout's fast path gives the numbers of the plain one: the bookkeeping booked once over
[T, B] (`Plant.book`) against a step-by-step booking, a policy `bound` for the rollout (its
fused observable built once) against the same policy evaluated afresh at every step, and the
closed loop's adjoint (the rollout differentiated once, `lqrl.envs.rollout`) against autograd
recording every step."""

from dataclasses import fields

import pytest
import torch

from lqrl.config import Config, apply_overrides
from lqrl.control.base import MemorylessController
from lqrl.envs import StepLog, rollout
from lqrl.experiment import Experiment
from lqrl.policies import LearnedPolicy, QuantumPolicy
from lqrl.policies.base import RowBatched
from lqrl.quantum import gradients as gradients_module
from lqrl.quantum.shots import Shots
from tests.helpers import IDEAL, Gains

pytestmark = pytest.mark.usefixtures("one_thread")


class _Unbound(MemorylessController):
    """A controller that hides `bound`: the policy's forward at every step."""

    def __init__(self, inner: MemorylessController) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x)


def _setup(
    kind: str = "quantum",
    scenario: str = "random",
    batch: int = 6,
    z0: str = "[-25, 5]",
    v_r0: str = "[-12, 2]",
    base: Config = IDEAL,
):
    cfg = apply_overrides(
        base,
        [
            f"policy.kind={kind}",
            f"scenario.name={scenario}",
            "plant.duration=3.0",
            "policy.init_spread=0.3",
            f"plant.init.ranges.z0={z0}",
            f"plant.init.ranges.v_r0={v_r0}",
        ],
    )
    experiment = Experiment(cfg)
    gen = torch.Generator().manual_seed(3)
    policy = experiment.policy(dtype=torch.float64, generator=gen)
    x0, lead = experiment.evaluation.draw(batch, gen, torch.float64)
    return experiment, policy, x0, lead


def _tensors(traj) -> dict[str, torch.Tensor]:
    return {
        f.name: getattr(traj, f.name)
        for f in fields(traj)
        if isinstance(getattr(traj, f.name), torch.Tensor)
    }


class _Recorded(MemorylessController):
    """A controller that is not `deterministic`: the rollout records every step's graph and
    autograd walks it, the reference for the closed loop's adjoint."""

    deterministic = False

    def __init__(self, inner: MemorylessController) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.inner(x)


def _adjoint_taken(traj) -> bool:
    return type(traj.u.grad_fn).__name__ in ("_ClosedLoopBackward", "_VehicleLoopBackward")


class _Throttle(MemorylessController):
    """Full throttle: it closes in until it collides."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full_like(x[..., 0], 2.0)


@pytest.mark.parametrize("scenario", ["paper", "random", "hard-brake"])
@pytest.mark.parametrize("shield", [False, True])
@pytest.mark.parametrize("base", ["ideal", "default"])
def test_booking_a_rollout_at_once_is_booking_each_step(
    scenario: str, shield: bool, base: str
) -> None:
    """On the ideal plant and on the embedded default's vehicle (lag, delay, sensor errors,
    the robust shield)."""
    config = IDEAL if base == "ideal" else Config()
    experiment, _, x0, lead = _setup(scenario=scenario, base=config)
    plant = experiment.plant_with(shield=shield)
    policy = _Throttle()
    noise = (None,) * lead.steps if lead.ego is None else lead.ego.noise.unbind(0)
    with torch.no_grad():
        traj = rollout(policy, plant, x0, lead)
        state, logs = plant.initial(x0, lead.ego), []
        for k in range(lead.steps):
            u = policy(plant.measure(state, noise[k]))
            log, state = plant.step(
                state,
                u,
                lead.a_l[k].to(x0),
                None if lead.v_l is None else lead.v_l[k + 1].to(x0),
                lead.valid[k],
                None if lead.cut is None else lead.cut[k].to(x0),
                None if lead.jump is None else lead.jump[k].to(x0),
                noise[k],
            )
            logs.append(log)
    assert bool(traj.collided.any()) != shield
    assert bool(traj.shield_active.any()) == shield
    for f in fields(StepLog):
        stepped = torch.stack([getattr(log, f.name) for log in logs])
        assert torch.equal(getattr(traj, f.name), stepped), f.name


@pytest.mark.parametrize("kind", ["quantum", "mlp"])
@pytest.mark.parametrize("rows", [None, 3])
def test_a_bound_policy_rolls_out_the_same_numbers(kind: str, rows: int | None) -> None:
    # Near the reference, where u is off its limits and every step carries a gradient.
    experiment, policy, x0, lead = _setup(kind=kind, z0="[-3, 3]", v_r0="[-1, 1]")
    plant = experiment.plant
    controller: MemorylessController = policy
    params = [p for _, p in policy.theta_parameters()]
    if rows is not None:
        theta = policy.theta() + 0.05 * torch.randn(
            rows, policy.n_params, generator=torch.Generator().manual_seed(1), dtype=torch.float64
        )
        params = [theta.requires_grad_()]
        controller = RowBatched(policy, theta)
        x0 = x0.repeat(rows, 1)
        lead = lead.select(torch.arange(rows * lead.batch) % lead.batch)
    assert isinstance(policy, LearnedPolicy)
    if kind == "quantum" and rows is None:
        assert type(policy.bound()) is not type(policy)

    def run(c, adjoint: bool):
        traj = rollout(c, plant, x0, lead)
        assert _adjoint_taken(traj) == adjoint
        J = traj.returns().sum() - traj.penalty.sum()
        return _tensors(traj.detach()), torch.autograd.grad(J, params)

    fast, fast_grad = run(controller, adjoint=True)
    plain, plain_grad = run(_Recorded(_Unbound(controller)), adjoint=False)
    for name, value in plain.items():
        # The bound policy contracts its fused observable once per theta row, the plain path at
        # every step (rows: one batched matmul against einsum); the kernels of those shapes may
        # round differently on another CPU, so the paths agree to round-off, not to the bit.
        torch.testing.assert_close(fast[name], value, rtol=1e-12, atol=1e-12)
    assert float(torch.cat([g.reshape(-1) for g in fast_grad]).abs().max()) > 1e-3
    for g_fast, g_plain in zip(fast_grad, plain_grad, strict=True):
        # Relative to the gradient's scale: the last layer's R_z angles commute with the Z
        # readout, so their gradient is 0, and both paths give the round-off of summing terms
        # of the scale (the adjoint sums in another order than autograd).
        scale = float(g_plain.abs().max())
        torch.testing.assert_close(g_fast, g_plain, rtol=1e-12, atol=1e-14 * scale)


def test_a_circuit_differentiated_by_shifts_keeps_them_for_its_gradients(monkeypatch) -> None:
    """param-shift: the bound policy evaluates the fused circuit only without a graph; the
    rollout's gradient is the shift rule's (its backward walked twice, for the slope and the
    weights' share), the exact one to round-off. A sampled circuit is not bound at all."""
    experiment, policy, x0, lead = _setup(z0="[-3, 3]", v_r0="[-1, 1]")
    assert isinstance(policy, QuantumPolicy)
    weights = policy.vqc.weights

    def gradient(method: str):
        policy.vqc.diff_method = method
        traj = rollout(policy, experiment.plant, x0, lead)
        assert _adjoint_taken(traj)
        return torch.autograd.grad(traj.returns().sum(), [weights])[0]

    shifts = []
    real = gradients_module._ShiftRuleFunction.backward

    def counting(ctx, grad):
        shifts.append(grad.shape)
        return real(ctx, grad)

    monkeypatch.setattr(gradients_module._ShiftRuleFunction, "backward", staticmethod(counting))
    exact = gradient("autograd")
    assert not shifts
    shifted = gradient("param-shift")
    assert len(shifts) == 2 and type(policy.bound()) is not type(policy)
    assert float(exact.abs().max()) > 1e-3
    torch.testing.assert_close(shifted, exact, rtol=1e-10, atol=1e-12)
    policy.vqc.shots = Shots(64, torch.Generator().manual_seed(0))
    assert policy.bound() is policy


@pytest.mark.parametrize("overshoot", [0.0, 0.1])
@pytest.mark.parametrize("rows", [None, 3])
def test_a_bound_policy_has_the_plain_gradient(overshoot: float, rows: int | None) -> None:
    """States from near the reference to far off it, so that some controls are clipped: the
    bound policy (its observable built once per theta row) against autograd through
    `QuantumPolicy.forward`, in the states and in theta, step by step and over every step of a
    rollout at once (`linearise` in closed form against autograd on the same batch)."""
    _, policy, _, _ = _setup()
    assert isinstance(policy, QuantumPolicy)
    policy.overshoot = overshoot
    gen = torch.Generator().manual_seed(5)
    k = 1 if rows is None else rows
    x = torch.randn(k * 40, 3, generator=gen, dtype=torch.float64) * torch.tensor([6.0, 4.0, 5.0])
    x = (x + torch.tensor([0.0, 0.0, 20.0])).requires_grad_()
    weight = torch.rand(k * 40, generator=gen, dtype=torch.float64)
    theta = policy.theta() + 0.2 * torch.randn(k, policy.n_params, generator=gen).double()
    theta = theta.requires_grad_()
    if rows is None:
        policy.set_theta(theta.detach()[0])
        params = [p for _, p in policy.theta_parameters()]
    else:
        params = [theta]
    fused = policy.bound(theta if rows is not None else None)
    plain = RowBatched(policy, theta) if rows is not None else _Unbound(policy)
    grads = []
    for controller in (fused, plain):
        u = controller(x)
        grads.append(torch.autograd.grad((u * weight).sum(), [x, *params]))
    clipped = (u == policy.u_min) | (u == policy.u_max)
    assert bool(clipped.any()) == (overshoot > 0)
    for g_fused, g_plain in zip(*grads, strict=True):
        torch.testing.assert_close(g_fused, g_plain, rtol=1e-11, atol=1e-13)
    # The same states as 4 steps of 10 episodes a row: [T, K * B, 3], row-major.
    steps = x.detach().reshape(k, 4, 10, 3).transpose(0, 1).reshape(4, k * 10, 3)
    weights = weight.reshape(k, 4, 10).transpose(0, 1).reshape(4, k * 10)
    fused = policy.bound(theta if rows is not None else None)  # its M's graph was walked
    closed, reference = fused.linearise(steps), MemorylessController.linearise(plain, steps)
    torch.testing.assert_close(closed[0], reference[0], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(closed[1], reference[1], rtol=1e-11, atol=1e-13)
    pulled = [torch.autograd.grad((u * weights).sum(), params) for u, _ in (closed, reference)]
    for g_closed, g_reference in zip(*pulled, strict=True):
        torch.testing.assert_close(g_closed, g_reference, rtol=1e-11, atol=1e-13)
    assert float(closed[1].abs().max()) > 0.1


@pytest.mark.parametrize("scenario", ["random", "cut-in", "hard-brake"])
def test_the_closed_loops_adjoint_is_autograds_gradient(scenario: str) -> None:
    """Gains that clip u, a lead that cuts in or brakes hard, episodes that collide and a loss
    on the final state too: the adjoint of the rollout against autograd through every step,
    with the same trajectory."""
    experiment, _, x0, lead = _setup(scenario=scenario, batch=12)
    plant = experiment.plant_with(shield=False)
    gains = torch.tensor([0.9, 1.6], dtype=torch.float64, requires_grad=True)

    def grads(controller, adjoint: bool):
        traj = rollout(controller, plant, x0, lead)
        assert _adjoint_taken(traj) == adjoint
        J = (traj.returns() - traj.penalty.sum(0)).sum() + traj.x_final.sum()
        J = J + (traj.d_final * traj.v_e[-1]).sum()
        return traj.detach(), torch.autograd.grad(J, gains)[0]

    fast_traj, fast = grads(Gains(gains), adjoint=True)
    clipped = (fast_traj.u == plant.u_max) | (fast_traj.u == plant.u_min)
    assert bool(fast_traj.collided.any()) and bool(clipped.any())
    plain_traj, reference = grads(_Recorded(Gains(gains)), adjoint=False)
    for name, value in _tensors(plain_traj).items():
        assert torch.equal(getattr(fast_traj, name), value), name
    assert float(reference.abs().min()) > 1.0
    torch.testing.assert_close(fast, reference, rtol=1e-11, atol=0)


VEHICLES = {
    "lag": ["plant.actuator.tau=0.3"],
    "lag, fractional delay, gains, noise": [
        "plant.actuator.tau=0.25",
        "plant.actuator.delay=0.125",
        "plant.actuator.brake_gain=0.8",
        "plant.actuator.drive_gain=1.1",
        "plant.actuator.a_max=3.2",
        "plant.sensors.gap=0.3",
        "plant.sensors.v_r=0.2",
        "plant.sensors.v_e=0.05",
    ],
    "randomised": [
        "train.mismatch.tau=[0,0.5]",
        "train.mismatch.delay=[0,0.2]",
        "train.init.z0=[-20, 5]",
        "train.init.v_r0=[-12, 2]",
    ],
}


@pytest.mark.parametrize("scenario", ["random", "cut-in", "hard-brake"])
@pytest.mark.parametrize("vehicle", list(VEHICLES))
def test_the_vehicles_adjoint_is_autograds_gradient(scenario: str, vehicle: str) -> None:
    """Through the actuator's delay, lag, gains and reach, with the sensors' errors and each
    episode's own vehicle: the adjoint of the rollout against autograd through every step,
    clipped controls, collisions and the achieved acceleration's term (the penalty's V_dot)
    included."""
    cfg = apply_overrides(
        IDEAL,
        [
            f"scenario.name={scenario}",
            "plant.duration=3.0",
            "plant.init.ranges.z0=[-25, 5]",
            "plant.init.ranges.v_r0=[-12, 2]",
            *VEHICLES[vehicle],
        ],
    )
    experiment = Experiment(cfg)
    episodes = experiment.training if vehicle == "randomised" else experiment.evaluation
    x0, lead = episodes.draw(12, torch.Generator().manual_seed(3), torch.float64)
    if vehicle == "randomised":
        assert lead.ego is not None and len(set(lead.ego.delay.tolist())) == 12
    plant = experiment.plant_with(shield=False)
    gains = torch.tensor([0.9, 1.6], dtype=torch.float64, requires_grad=True)

    def grads(controller, adjoint: bool):
        traj = rollout(controller, plant, x0, lead)
        assert _adjoint_taken(traj) == adjoint
        J = (traj.returns() - traj.penalty.sum(0)).sum() + traj.x_final.sum()
        J = J + (traj.d_final * traj.v_e[-1]).sum() + (traj.a_e**2).sum()
        return traj.detach(), torch.autograd.grad(J, gains)[0]

    fast_traj, fast = grads(Gains(gains), adjoint=True)
    assert type(fast_traj.u.grad_fn).__name__ != "_ClosedLoopBackward"
    clipped = (fast_traj.u == plant.u_max) | (fast_traj.u == plant.u_min)
    assert bool(fast_traj.collided.any()) and bool(clipped.any())
    plain_traj, reference = grads(_Recorded(Gains(gains)), adjoint=False)
    for name, value in _tensors(plain_traj).items():
        assert torch.equal(getattr(fast_traj, name), value), name
    assert float(reference.abs().min()) > 1.0
    torch.testing.assert_close(fast, reference, rtol=1e-11, atol=0)


def test_a_rollout_differentiated_in_x0_records_every_step() -> None:
    """The adjoint covers the controller's parameters; a gradient in x0 (or in the lead)
    takes the recorded path, and a shield or a sampled circuit does too."""
    experiment, policy, x0, lead = _setup()
    gains = torch.tensor([0.9, 1.6], dtype=torch.float64, requires_grad=True)
    plant = experiment.plant_with(shield=False)
    assert _adjoint_taken(rollout(Gains(gains), plant, x0, lead))
    assert not _adjoint_taken(rollout(Gains(gains), plant, x0.clone().requires_grad_(), lead))
    assert not _adjoint_taken(rollout(Gains(gains), experiment.plant_with(True), x0, lead))
    assert isinstance(policy, QuantumPolicy)
    policy.vqc.shots = Shots(64, torch.Generator().manual_seed(0))
    policy.vqc.diff_method = "param-shift"
    assert not policy.deterministic
    assert not _adjoint_taken(rollout(policy, plant, x0, lead))


def test_a_row_linearised_beside_others_is_linearised_alone() -> None:
    """A row's u, slope and gradient beside two other rows are its own bit for bit (a member's
    bytes are its single run's)."""
    _, policy, _, _ = _setup()
    gen = torch.Generator().manual_seed(9)
    x = torch.randn(10, 3 * 8, 3, generator=gen, dtype=torch.float64) * 5.0
    weights = torch.rand(10, 3 * 8, generator=gen, dtype=torch.float64)
    theta = policy.theta() + 0.2 * torch.randn(3, policy.n_params, generator=gen).double()

    def linearised(rows: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> list[torch.Tensor]:
        rows = rows.clone().requires_grad_()
        u, slope = policy.bound(rows).linearise(x)
        (grad,) = torch.autograd.grad((u * w).sum(), [rows])
        return [u.detach(), slope, grad]

    together = linearised(theta, x, weights)
    # Row 1 alone: its episodes are columns 8 .. 15 of every step.
    alone = linearised(theta[1:2], x[:, 8:16], weights[:, 8:16])
    mine = [together[0][:, 8:16], together[1][:, 8:16], together[2][1:2]]
    for value, reference in zip(mine, alone, strict=True):
        assert torch.equal(value, reference)
