"""Lyapunov candidates (eq. 5-8), the certified ISS bound, the LQR reference and the shield."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lqrl.config import Config, apply_overrides
from lqrl.control import LinearController, LQRController, MemorylessController
from lqrl.envs import PlantState, rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.lyapunov import Candidate, CertifiedCandidate, PaperCandidate
from lqrl.shield import Shield
from tests.helpers import IDEAL, episodes, metric, run

# The paper's own candidate (eq. 5-8); the embedded default uses the certified one.
PAPER = apply_overrides(IDEAL, ["lyapunov.candidate=paper"])

F64 = torch.float64
CERTIFIED = apply_overrides(IDEAL, ["lyapunov.candidate=certified"])


def make_candidate(cfg: Config) -> Candidate:
    return Experiment(cfg).candidate


def _paper() -> PaperCandidate:
    cand = make_candidate(PAPER)
    assert isinstance(cand, PaperCandidate)
    return cand


def _plant_rhs(x: torch.Tensor, u: torch.Tensor, a_l: torch.Tensor, h: float) -> torch.Tensor:
    v_r = x[..., 1]
    return torch.stack((v_r - h * u, a_l - u, u), dim=-1)  # eq. 2-4


def test_paper_candidate_is_eq_5_to_8() -> None:
    cand = _paper()
    x = torch.tensor([[2.0, -1.0, 20.0]], dtype=F64)
    u, a_l = torch.tensor([0.5], dtype=F64), torch.tensor([-0.3], dtype=F64)
    assert cand.value(x).item() == pytest.approx(0.5 * (4.0 + 0.6 * 1.0 + 0.05 * 400.0))
    v_dot = 2.0 * (-1.0 - 1.2 * 0.5) + 0.6 * -1.0 * (-0.3 - 0.5) + 0.05 * 20.0 * 0.5
    assert cand.derivative(x, u, a_l).item() == pytest.approx(v_dot)
    penalty = 2.0 * max(0.0, v_dot + 0.05 * cand.value(x).item())
    assert cand.penalty(x, u, a_l).item() == pytest.approx(penalty)


@pytest.mark.parametrize("cfg", [PAPER, CERTIFIED], ids=["paper", "certified"])
def test_derivative_is_gradient_along_the_plant(cfg: Config) -> None:
    cand = make_candidate(cfg)
    gen = torch.Generator().manual_seed(0)
    x = (torch.randn(64, 3, generator=gen, dtype=F64) * 5).requires_grad_()
    u, a_l = torch.randn(64, generator=gen, dtype=F64), torch.randn(64, generator=gen, dtype=F64)
    (grad,) = torch.autograd.grad(cand.value(x).sum(), x)
    expected = (grad * _plant_rhs(x, u, a_l, cfg.plant.h)).sum(-1)
    torch.testing.assert_close(cand.derivative(x, u, a_l), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("cfg", [PAPER, CERTIFIED], ids=["paper", "certified"])
def test_derivative_matches_finite_difference_of_v_along_a_trajectory(cfg: Config) -> None:
    """(V(x_k+1) - V(x_k)) / dt - V_dot(x_k) is O(dt) along the Euler trajectory: halving dt
    halves it."""
    errors = []
    for dt in (0.01, 0.005):
        c = apply_overrides(cfg, [f"plant.dt={dt}", "plant.duration=20"])
        traj = run(LinearController(0.3, 0.6), c)
        cand = make_candidate(c)
        v = cand.value(torch.cat((traj.state(), traj.x_final[None]), 0))
        errors.append(((v[1:] - v[:-1]) / dt - traj.V_dot).abs().max().item())
    assert errors[0] < 5e-3
    assert errors[1] == pytest.approx(errors[0] / 2, rel=0.02)


def test_paper_candidate_cannot_decay_while_following() -> None:
    """At z = v_r = 0, V_dot <= -cV needs braking u <= -c v_e / 2 (the module's docstring)."""
    cand = _paper()
    x = torch.tensor([[0.0, 0.0, 20.0]], dtype=F64)
    a_l = torch.zeros(1, dtype=F64)
    edge = -cand.c * 20.0 / 2
    assert bool(cand.decreasing(x, torch.tensor([edge - 1e-9], dtype=F64), a_l))
    assert not bool(cand.decreasing(x, torch.tensor([edge + 1e-9], dtype=F64), a_l))


def _value_iteration(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The discrete Riccati solution by value iteration from P = Q: an independent solver."""
    p = q.copy()
    for _ in range(200_000):
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p_next = q + a.T @ p @ a - a.T @ p @ b @ gain
        if np.max(np.abs(p_next - p)) <= 1e-14 * np.max(np.abs(p_next)):
            return p_next
        p = p_next
    raise AssertionError("value iteration did not converge")


def test_lqr_and_certificate_match_independent_solutions() -> None:
    """The LQR gain against value iteration written out here, the certificate's P against
    the Lyapunov equation it must solve; Table III gives (2.83, 0.76)."""
    experiment = Experiment(CERTIFIED)
    a, b, _ = experiment.dynamics.error_matrices()
    dt = CERTIFIED.plant.dt
    a_d, b_d = np.eye(2) + dt * a, dt * b
    q, r = np.diag([1.0, 0.0]), np.array([[0.1]])
    p = _value_iteration(a_d, b_d, q, r)
    k = -np.linalg.solve(r + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
    np.testing.assert_allclose(experiment.lqr.gain, k, rtol=1e-9)
    assert (round(experiment.lqr.k_z, 2), round(experiment.lqr.k_vr, 2)) == (2.83, 0.76)
    cand = experiment.candidate
    assert isinstance(cand, CertifiedCandidate)
    p11, p12, p22 = cand.p
    p_l = np.array([[p11, p12], [p12, p22]])
    a_cl = a + b @ k
    q_l = q + 0.1 * k.T @ k
    np.testing.assert_allclose(a_cl.T @ p_l + p_l @ a_cl, -q_l, atol=1e-12)


def test_certified_bound_holds_and_is_tight() -> None:
    cand = make_candidate(CERTIFIED)
    assert isinstance(cand, CertifiedCandidate)
    p11, p12, p22 = cand.p
    p = np.array([[p11, p12], [p12, p22]])
    assert np.all(np.linalg.eigvalsh(p) > 0)
    k = torch.tensor(cand.gain, dtype=F64)
    gen = torch.Generator().manual_seed(1)
    e = torch.randn(100_000, 2, generator=gen, dtype=F64) * torch.tensor([5.0, 2.0], dtype=F64)
    x = torch.cat((e, torch.full((100_000, 1), 20.0, dtype=F64)), -1)
    a_l = torch.randn(100_000, generator=gen, dtype=F64)
    slack = cand.derivative(x, e @ k, a_l) + cand.c * cand.value(x) - cand.budget(a_l)
    assert slack.max().item() <= 1e-12
    # Tight: the worst state for a_l = 1 is e* = M^-1 P E, where the bound is an equality.
    k_np = np.array([cand.gain])
    q_l = np.diag([1.0, 0.0]) + 0.1 * k_np.T @ k_np
    e_star = np.linalg.solve(q_l - cand.c * p, p @ np.array([0.0, 1.0]))
    x_star = torch.tensor([[*e_star, 20.0]], dtype=F64)
    one = torch.ones(1, dtype=F64)
    worst = cand.derivative(x_star, x_star[:, :2] @ k, one) + cand.c * cand.value(x_star)
    assert worst.item() == pytest.approx(cand.sigma, rel=1e-9)


def test_lqr_pays_no_certified_penalty_on_the_paper_scenario() -> None:
    experiment = Experiment(CERTIFIED)
    traj = run(LQRController(experiment.lqr), CERTIFIED)
    assert traj.u.abs().max().item() < 3.0  # never saturated, so the certificate applies
    assert traj.penalty.max().item() <= 1e-12
    assert metric(traj, "lyapunov_decrease_share", experiment) == 1.0


def test_certified_candidate_refuses_what_it_cannot_certify() -> None:
    with pytest.raises(InputError, match=r"lyapunov\.c = 0\.9 is too fast .* must be < 0\.854"):
        make_candidate(apply_overrides(CERTIFIED, ["lyapunov.c=0.9"]))
    with pytest.raises(InputError, match=r"reward\.w_z must be > 0"):
        make_candidate(apply_overrides(CERTIFIED, ["reward.w_z=0"]))


def _shield(cfg: Config) -> Shield:
    return Experiment(cfg).shield


FIRST_SHIELD = [
    "lyapunov.shield.ego_decel=3",
    "lyapunov.shield.lead_decel=5",
    "lyapunov.shield.decrease=true",
]
"""The first shield's behaviour: no braking beyond u_min, a softer lead, the decrease clamp."""


@settings(max_examples=300, deadline=None)
@given(
    z=st.floats(-30, 30),
    v_r=st.floats(-10, 10),
    v_e=st.floats(0, 40),
    u=st.floats(-3, 3),
    a_l=st.floats(-5, 3),
    certified=st.booleans(),
    first=st.booleans(),
)
def test_shield_projects_onto_the_feasible_interval(z, v_r, v_e, u, a_l, certified, first) -> None:
    cfg = apply_overrides(CERTIFIED if certified else PAPER, FIRST_SHIELD if first else [])
    shield = _shield(cfg)
    floor = -shield.ego_decel
    x = torch.tensor([[z, v_r, v_e]], dtype=F64)
    u_t, a_t = torch.tensor([u], dtype=F64), torch.tensor([a_l], dtype=F64)
    out = shield.project(x, u_t, a_t)
    safe = out.u.item()
    assert floor <= safe <= 3.0
    assert bool(out.emergency) == (safe < -3.0)
    ceiling, _ = shield.barrier.bound(x)
    lo, hi = -math.inf, min(ceiling.item(), 3.0)
    if bool(out.feasible):
        assert safe <= ceiling.item() + 1e-9
        if shield.decrease:
            tol = 1e-9 * (1 + abs(z) + v_e) ** 2
            cand = shield.candidate
            slack = cand.derivative(x, out.u, a_t) + cand.c * cand.value(x) - cand.budget(a_t)
            assert slack.item() <= tol
            lower, upper, _ = shield.lyapunov_bounds(x, a_t)
            lo, hi = max(lower.item(), -3.0), min(upper.item(), hi)
        # The projection: nearest point of the feasible interval, and a control already inside
        # it passes untouched.
        assert safe == pytest.approx(min(max(u, lo), hi), abs=1e-9)
        margin = 1e-9 * (1 + abs(u))
        if lo + margin < u < hi - margin:
            assert safe == u and not bool(out.active)
        elif u < lo - margin or u > hi + margin:
            assert bool(out.active) and safe != u
    elif not shield.decrease:
        assert safe == floor  # the barrier cannot be met: brake as hard as the ego can


@pytest.mark.parametrize("first", [False, True], ids=["aeb", "first-shield"])
def test_shield_is_differentiable(first: bool) -> None:
    shield = _shield(apply_overrides(CERTIFIED, FIRST_SHIELD if first else []))
    gen = torch.Generator().manual_seed(3)
    # Gaps from 1 to 40 m: many states near the barrier, some far from it.
    x = torch.randn(256, 3, generator=gen, dtype=F64) * torch.tensor([5.0, 2.0, 3.0])
    x[:, 2] += 20.0
    x[:, 0] = 1 + 39 * torch.rand(256, generator=gen, dtype=F64) - 5.0 - 1.2 * x[:, 2]
    x.requires_grad_()
    u = (torch.rand(256, generator=gen, dtype=F64) * 6 - 3).requires_grad_()
    out = shield.project(x, u, torch.randn(256, generator=gen, dtype=F64))
    gx, gu = torch.autograd.grad(out.u.sum(), (x, u))
    assert torch.isfinite(gx).all() and torch.isfinite(gu).all()
    assert bool(out.active.any()) and bool((~out.active).any())
    torch.testing.assert_close(gu, (~out.active).to(F64))


class _RandomPolicy(MemorylessController):
    """u uniform in [u_min, u_max], seeded, drawn on the CPU."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (torch.rand(x.shape[0], generator=self.gen, dtype=x.dtype) * 6.0 - 3.0).to(x)


@pytest.mark.parametrize("first", [False, True], ids=["aeb", "first-shield"])
@pytest.mark.parametrize("candidate", ["paper", "certified"])
def test_shield_keeps_a_random_policy_collision_free_under_hard_braking(candidate, first) -> None:
    overrides = ["scenario.name=hard-brake", f"lyapunov.candidate={candidate}"]
    cfg = apply_overrides(PAPER, [*overrides, *(FIRST_SHIELD if first else [])])
    experiment, x0, lead = episodes(cfg, 1000)
    assert -lead.a_l.min().item() > 4.9  # the draws reach the hardest braking configured
    unshielded = rollout(_RandomPolicy(0), experiment.plant_with(False), x0, lead)
    assert unshielded.collided[-1].sum().item() > 100  # the test is not vacuous
    traj = rollout(_RandomPolicy(0), experiment.plant_with(True), x0, lead)
    assert traj.collided[-1].sum().item() == 0
    d_min, b_e, dt = 2.0, experiment.shield.ego_decel, 0.05
    assert metric(traj, "min_gap") >= d_min - dt**2 * b_e / 8
    assert bool(traj.shield_active.any())
    assert traj.u.min().item() >= -b_e - 1e-12


@pytest.mark.parametrize(("ego", "lead"), [(8.0, 9.0), (3.0, 5.0), (8.0, 8.0)])
def test_barrier_is_invariant_under_full_braking(ego: float, lead: float) -> None:
    """From any state, braking at the ego's emergency limit while the lead brakes at lead_decel
    never lowers H by more than the one-off dt^2 b_e / 8 of the ego coming to rest (the Shield
    docstring's claim); from H >= 0 no episode collides. The plant's comfort limit is set to the
    emergency one here, so it lets the full braking through unshielded."""
    cfg = apply_overrides(
        PAPER,
        [
            f"plant.u_min={-ego}",
            f"lyapunov.shield.ego_decel={ego}",
            f"lyapunov.shield.lead_decel={lead}",
        ],
    )
    shield = _shield(cfg)
    plant = Experiment(cfg).plant
    gen = torch.Generator().manual_seed(5)
    n = 20_000
    state = PlantState(
        d=0.5 + 80 * torch.rand(n, generator=gen, dtype=F64),
        v_l=35 * torch.rand(n, generator=gen, dtype=F64),
        v_e=35 * torch.rand(n, generator=gen, dtype=F64),
        u_prev=torch.zeros(n, dtype=F64),
        collided=torch.zeros(n, dtype=torch.bool),
    )
    h_start = shield.barrier(plant.observe(state))
    lowest = h_start
    brake, braking = torch.full((n,), -ego, dtype=F64), torch.full((n,), -lead, dtype=F64)
    for _ in range(300):
        _, state = plant.step(state, brake, braking)
        lowest = torch.minimum(lowest, shield.barrier(plant.observe(state)))
    safe = h_start >= 0
    assert 1000 < safe.sum().item() < n  # both kinds of start are represented
    assert (lowest - h_start).min().item() >= -(0.05**2) * ego / 8 - 1e-9
    assert not state.collided[safe].any()
    assert state.collided[~safe].any()


def test_the_emergency_barrier_leaves_the_lqr_alone_and_the_first_shield_does_not() -> None:
    """With emergency braking (8 m/s^2, lead assumed at 9) the headway equilibrium lies deep
    inside the safe set: the shield must not touch the LQR tracking the paper's lead. The first
    shield (the ego no harder than u_min, a lead at 5 m/s^2) acted on most steps."""
    cfg = apply_overrides(IDEAL, ["lyapunov.shield.enabled=true"])
    experiment, x0, lead = episodes(cfg)
    lqr = LQRController(experiment.lqr)
    shielded = rollout(lqr, experiment.plant, x0, lead)
    plain = rollout(lqr, experiment.plant_with(False), x0, lead)
    assert not shielded.shield_active.any() and not shielded.shield_emergency.any()
    torch.testing.assert_close(shielded.u, plain.u, rtol=0, atol=0)
    first = apply_overrides(cfg, FIRST_SHIELD)
    assert run(lqr, first).shield_active.float().mean() > 0.5


def test_certified_candidate_needs_a_control_cost() -> None:
    with pytest.raises(InputError, match=r"reward\.w_a must be > 0, got 0\.0"):
        make_candidate(apply_overrides(IDEAL, ["reward.w_a=0"]))


def test_a_control_on_the_edge_of_the_condition_meets_it() -> None:
    """The decrease share does not hang on round-off: a control the shield put exactly on the
    edge meets the condition whichever way its last bit falls."""
    cand = make_candidate(CERTIFIED)
    x = torch.tensor([[3.0, -1.0, 20.0]], dtype=F64)
    a_l = torch.tensor([0.4], dtype=F64)
    offset, slope = cand.affine_derivative(x, a_l)
    edge = (cand.budget(a_l) - cand.c * cand.value(x) - offset) / slope
    for u in (edge, torch.nextafter(edge, edge + 1), torch.nextafter(edge, edge - 1)):
        assert bool(cand.decreasing(x, u, a_l))
    beyond = edge + 1e-6 * torch.sign(slope)
    assert not bool(cand.decreasing(x, beyond, a_l))
