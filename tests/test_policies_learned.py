"""The learned policies: squashing (eq. 15), theta layout, row-batched evaluation, agent.npy."""

import math
import pickle

import numpy as np
import pytest
import torch

from lqrl.agents import load_theta, save_theta
from lqrl.config import Config, apply_overrides
from lqrl.envs import rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.policies import MLPPolicy, QuantumPolicy, RowBatched
from lqrl.policies.base import squash
from lqrl.quantum import DiffMethod
from tests.helpers import IDEAL


def _quantum(**kw) -> QuantumPolicy:
    kw.setdefault("generator", torch.Generator().manual_seed(0))
    return QuantumPolicy(-3.0, 3.0, (4.0, 4.0, 100.0), dtype=torch.float64, **kw)


def _mlp() -> MLPPolicy:
    return MLPPolicy(
        -3.0,
        3.0,
        (4.0, 4.0, 100.0),
        dtype=torch.float64,
        hidden=(8, 4),
        generator=torch.Generator().manual_seed(0),
    )


def test_theta_is_circuit_weights_then_s_and_b() -> None:
    policy = _quantum(s0=1.5, b0=-0.25)
    assert policy.parameter_names == ("vqc.weights", "s", "b")
    assert policy.n_params == 2 * 3 * 3 + 2
    theta = policy.theta()
    assert theta[-2:].tolist() == [1.5, -0.25]
    torch.testing.assert_close(theta[:-2].reshape(2, 3, 3), policy.vqc.weights.detach())


def test_output_is_tanh_rescaled_to_the_limits() -> None:
    policy = QuantumPolicy(
        -2.0,
        1.0,
        dtype=torch.float64,
        init="random",
        s0=5.0,
        generator=torch.Generator().manual_seed(1),
    )
    x = torch.randn(256, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 5
    u = policy(x)
    assert u.shape == (256,) and bool(((u >= -2.0) & (u <= 1.0)).all())
    expval = policy.vqc(x)
    expected = -2.0 + 0.5 * (torch.tanh(policy.s * expval + policy.b) + 1.0) * 3.0
    torch.testing.assert_close(u, expected)


@pytest.mark.parametrize("overshoot", [0.05, 0.1, 0.5])
def test_overshoot_reaches_the_limits_and_is_eq_15_inside(overshoot: float) -> None:
    """u = mid + (1 + o) half tanh(a), clipped: the limits are met exactly at
    |a| = atanh(1 / (1 + o)), the response inside is the stretched tanh, and o = 0 is eq. 15."""
    a = torch.linspace(-4.0, 4.0, 4001, dtype=torch.float64)
    u = squash(a, -2.0, 1.0, overshoot)
    knee = math.atanh(1.0 / (1.0 + overshoot))
    assert bool((u[a >= knee + 1e-9] == 1.0).all()) and bool((u[a <= -knee - 1e-9] == -2.0).all())
    inside = a.abs() < knee
    stretched = -0.5 + 1.5 * (1.0 + overshoot) * torch.tanh(a[inside])
    torch.testing.assert_close(u[inside], stretched, rtol=0, atol=1e-14)
    assert bool((u.diff() >= 0).all())
    plain = squash(a, -2.0, 1.0)
    assert bool((plain > -2.0).all() & (plain < 1.0).all())  # eq. 15 never reaches them
    assert torch.equal(plain, -2.0 + 0.5 * (torch.tanh(a) + 1.0) * 3.0)


def test_policies_take_the_configs_overshoot() -> None:
    quantum = Experiment(Config()).policy()
    mlp = Experiment(apply_overrides(Config(), ["policy.kind=mlp"])).policy()
    assert (quantum.overshoot, mlp.overshoot) == (0.1, 0.0)
    set_mlp = apply_overrides(Config(), ["policy.kind=mlp", "policy.overshoot=0.2"])
    assert Experiment(set_mlp).policy().overshoot == 0.2
    with pytest.raises(InputError, match="overshoot"):
        QuantumPolicy(-3.0, 3.0, overshoot=-0.1)


def test_linear_init_is_a_proportional_law_in_z_and_vr_blind_to_ve() -> None:
    policy = _quantum(init_spread=0.0)
    for v_e in (0.0, 20.0, 35.0):
        x = torch.tensor([[0.0, 0.0, v_e]], dtype=torch.float64, requires_grad=True)
        u = policy(x)
        (grad,) = torch.autograd.grad(u.sum(), x)
        assert abs(float(u.detach())) < 1e-12
        # du/dz = 3 s a / scale / sqrt(2) with a = pi (encoding) and s = 1.
        slope = 3.0 * math.pi / 4.0 / math.sqrt(2.0)
        torch.testing.assert_close(grad[0], torch.tensor([slope, slope, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("make", [_quantum, _mlp])
def test_row_batched_rows_equal_the_policy_at_each_theta(make) -> None:
    policy = make()
    gen = torch.Generator().manual_seed(3)
    rows = policy.theta() + 0.1 * torch.randn(
        5, policy.n_params, generator=gen, dtype=torch.float64
    )
    x = torch.randn(5 * 7, 3, generator=gen, dtype=torch.float64)
    batched = RowBatched(policy, rows)(x).reshape(5, 7)
    for k in range(5):
        policy.set_theta(rows[k])
        torch.testing.assert_close(batched[k], policy(x.reshape(5, 7, 3)[k]))


def test_diff_method_passes_through_and_gradients_agree() -> None:
    x = torch.randn(16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    grads = {}
    for method in DiffMethod:
        policy = _quantum(diff_method=method)
        assert policy.vqc.diff_method == method
        xx = x.clone().requires_grad_()
        params = [p for _, p in policy.theta_parameters()]
        grads[method] = torch.autograd.grad(policy(xx).sum(), [*params, xx])
    for method in (DiffMethod.PARAM_SHIFT, DiffMethod.FINITE_DIFF):
        tol = 1e-12 if method == DiffMethod.PARAM_SHIFT else 1e-7
        for a, b in zip(grads[method], grads[DiffMethod.AUTOGRAD], strict=True):
            torch.testing.assert_close(a, b, atol=tol, rtol=0)


@pytest.mark.parametrize("kind", ["quantum", "mlp"])
@pytest.mark.parametrize("plant", ["ideal", "default"])
def test_learned_policies_drive_a_rollout(kind, plant) -> None:
    """Each step applies the policy to the state it observed (clipped to the limits) and the
    plant moves on by eq. 2-4, along the acceleration the car achieves (the command itself on
    the ideal plant); the reward is eq. 9 of that control. On the default car the policy
    observes the true state plus its sensors' errors."""
    base = IDEAL if plant == "ideal" else Config()
    cfg = apply_overrides(
        base, [f"policy.kind={kind}", "plant.duration=1.0", "plant.init.ranges.z0=[-8, 8]"]
    )
    experiment = Experiment(cfg)
    policy = experiment.policy(dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    x0, lead = experiment.evaluation.draw(3, dtype=torch.float64)
    traj = rollout(policy, experiment.plant, x0, lead)
    seen = traj.state()
    if lead.ego is not None:
        e = lead.ego.noise
        seen = seen + torch.stack((e[..., 0] - 1.2 * e[..., 2], e[..., 1], e[..., 2]), -1)
    with torch.no_grad():
        commanded = policy(seen.reshape(-1, 3)).reshape(20, 3)
    torch.testing.assert_close(traj.u, commanded.clamp(-3.0, 3.0), rtol=0, atol=1e-12)
    assert traj.u.std() > 0.05  # the episodes differ: not a constant law
    a = traj.a_e
    assert torch.equal(a, traj.u) == (plant == "ideal")
    next_z = traj.z[:-1] + 0.05 * (traj.v_r[:-1] - 1.2 * a[:-1])
    torch.testing.assert_close(traj.z[1:], next_z)
    torch.testing.assert_close(traj.v_r[1:], traj.v_r[:-1] + 0.05 * (traj.a_l[:-1] - a[:-1]))
    torch.testing.assert_close(traj.reward, -(traj.z**2 + 0.1 * traj.u**2))


@pytest.mark.parametrize("make", [_quantum, _mlp])
def test_agent_npy_round_trip(make, tmp_path) -> None:
    policy = make()
    theta = policy.theta() + 0.5
    policy.set_theta(theta)
    save_theta(policy, tmp_path / "agent.npy")
    assert np.load(tmp_path / "agent.npy", allow_pickle=False).dtype == np.float64
    other = make()
    load_theta(other, tmp_path / "agent.npy")
    assert torch.equal(other.theta(), theta)


def test_mlp_theta_is_every_weight_then_every_bias() -> None:
    """agent.npy's layout for the MLP: weights of each layer, then biases."""
    policy = _mlp()
    assert policy.parameter_names == (
        "net.0.weight",
        "net.2.weight",
        "net.4.weight",
        "net.0.bias",
        "net.2.bias",
        "net.4.bias",
    )
    theta = policy.theta()
    torch.testing.assert_close(theta[:24], policy.net[0].weight.detach().reshape(-1))
    torch.testing.assert_close(theta[-1:], policy.net[4].bias.detach())


def _write_bad(kind: str, path) -> None:
    if kind == "wrong-shape":
        np.save(path, np.zeros(7))
    elif kind == "matrix":
        np.save(path, np.zeros((4, 5)))
    elif kind == "truncated":
        np.save(path, np.zeros(20))
        path.write_bytes(path.read_bytes()[:100])
    elif kind == "text":
        path.write_text("theta = [1, 2, 3]\n")
    elif kind == "pickle":
        path.write_bytes(pickle.dumps({"theta": [0.0] * 20}))
    elif kind == "object":
        np.save(path, np.array([None] * 20, dtype=object), allow_pickle=True)
    elif kind == "npz":
        with open(path, "wb") as f:
            np.savez(f, theta=np.zeros(20))
    elif kind == "nan":
        np.save(path, np.full(20, np.nan))
    elif kind == "integers":
        np.save(path, np.zeros(20, dtype=np.int64))


@pytest.mark.parametrize(
    "kind",
    ["wrong-shape", "matrix", "truncated", "text", "pickle", "object", "npz", "nan", "integers"],
)
def test_a_bad_agent_file_is_one_clear_input_error(kind, tmp_path) -> None:
    path = tmp_path / "agent.npy"
    _write_bad(kind, path)
    policy = _quantum()
    before = policy.theta()
    with pytest.raises(InputError, match=r"agent\.npy: ") as err:
        load_theta(policy, path)
    assert "\n" not in str(err.value)
    assert torch.equal(policy.theta(), before)


def test_missing_agent_file_and_bad_theta_shape() -> None:
    policy = _quantum()
    with pytest.raises(InputError, match="no such agent file"):
        load_theta(policy, "/nonexistent/agent.npy")
    with pytest.raises(
        InputError, match=r"expected a vector of 20 values \(vqc.weights \[2, 3, 3\]"
    ):
        policy.set_theta(torch.zeros(19, dtype=torch.float64))


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("train.episodes=0", "train.episodes"),
        ("train.lr=-0.1", "train.lr"),
        ("train.grad=adjoint", "train.grad"),
        ("policy.input_scale=[1, 0, 1]", "policy.input_scale.1"),
        ("policy.n_layers=1.5", "policy.n_layers"),
        ("train.optimiser=adam", "train.optimiser"),
        ("policy.overshoot=1.5", "policy.overshoot"),
    ],
)
def test_policy_and_train_sections_refuse_bad_values(override, field) -> None:
    with pytest.raises(InputError, match=rf"{field}") as err:
        apply_overrides(Config(), [override])
    assert "\n" not in str(err.value)


def test_the_weights_the_readout_does_not_see_change_no_output_and_training_leaves_them() -> None:
    from lqrl.train import train

    generator = torch.Generator().manual_seed(3)
    policy = Experiment(Config()).policy(dtype=torch.float64, generator=generator)
    unseen = policy.unseen()
    assert unseen is not None
    theta = policy.theta()
    x = torch.randn(256, 3, dtype=torch.float64, generator=generator) * 5
    with torch.no_grad():
        base = policy(x)
        for j in range(theta.numel()):
            moved = theta.clone()
            moved[j] += 0.7
            policy.set_theta(moved)
            change = (policy(x) - base).abs().max().item()
            # Independently of the observable's derivative: an unseen weight moves no output.
            assert (change < 1e-12) == bool(unseen[j]), (j, change)
        policy.set_theta(theta)
    # The paper's circuit: the last layer's CNOT ring carries the readout Z_0 back to Z_1 Z_2,
    # which no rotation of qubit 0 in that layer changes and R_z on qubits 1 and 2 commutes
    # with: weights [1, 0, :], [1, 1, 2] and [1, 2, 2].
    assert unseen.nonzero().flatten().tolist() == [9, 10, 11, 14, 17]
    cfg = apply_overrides(Config(), ["train.episodes=3", "train.batch=4", "train.duration=1.0"])
    start = Experiment(cfg).policy(
        dtype=torch.float64, generator=torch.Generator().manual_seed(cfg.train.seed)
    )
    trained = train(cfg, progress=False).policy.theta()
    assert torch.equal(trained[unseen], start.theta()[unseen])
    assert not torch.equal(trained[~unseen], start.theta()[~unseen])
