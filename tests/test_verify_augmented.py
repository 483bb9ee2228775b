"""The certificate on the actuator's augmented state (`lqrl.verify.augmented`) on the embedded
default's realistic car: the condition against the plant's own step, the certificates of the
augmented model's LQR and of the static reference law against 10^6 sampled states, the
default --a-l-max and the comparison's verified rho."""

import json

import numpy as np
import pytest
import torch

from lqrl.cli import main
from lqrl.compare import Contender, _certificate
from lqrl.config import Config
from lqrl.control.lqr import vehicle_matrices
from lqrl.experiment import Experiment
from lqrl.verify import AugmentedCondition
from lqrl.verify.condition import ROUND_OFF

F64 = torch.float64
PAPER_LEAD_REACH = 1.3
"""The paper lead's largest |a_l|, 1.263 m/s^2, rounded up to 0.1."""


@pytest.fixture(scope="module")
def experiment():
    return Experiment(Config())


def _xi(states):
    """(z, v_r, v_e, a, u_{k-1}, ...) -> xi = (z, v_r, a, u_{k-1}, ...)."""
    return torch.cat((states[:, :2], states[:, 3:]), -1)


def _violations(condition, xi, u):
    f = condition.value(xi, u)
    return int((f > ROUND_OFF * condition.size(xi, u)).sum())


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_the_condition_is_the_worst_case_of_the_plants_step(experiment, kind):
    """F(xi, u) is max over |a_l| <= A of the decrease computed from the plant's matrices
    directly: (V(xi') - V(xi)) / dt + c V - sigma a_l^2 (discrete), 2 xi^T P xi_dot + c V -
    sigma a_l^2 with xi_dot = (xi' - xi) / dt (continuous)."""
    a_max = 1.3
    cand = experiment.augmented_candidate
    condition = AugmentedCondition.of(cand, a_max, kind)
    dt = experiment.config.plant.dt
    a_d, b_d, e_d = vehicle_matrices(experiment.dynamics, dt, experiment.actuator)
    g = np.random.default_rng(0)
    xi = g.normal(size=(400, a_d.shape[0])) * [2.0, 3.0, 1.0, 1.0, 1.0]
    u = g.uniform(-3, 3, size=400)
    a_l = np.linspace(-a_max, a_max, 2601)
    nxt = (xi @ a_d.T + u[:, None] * b_d[:, 0])[:, None, :] + a_l[None, :, None] * e_d[:, 0]
    p = cand.p
    v = np.einsum("ni,ij,nj->n", xi, p, xi)
    if kind == "discrete":
        v_next = np.einsum("nki,ij,nkj->nk", nxt, p, nxt)
        rate = (v_next - v[:, None]) / dt
    else:
        rate = 2.0 * np.einsum("ni,ij,nkj->nk", xi, p, (nxt - xi[:, None]) / dt)
    direct = (rate + cand.c * v[:, None] - cand.sigma * a_l**2).max(1)
    form = condition.value(torch.from_numpy(xi), torch.from_numpy(u)).numpy()
    scale = np.abs(direct).max()
    assert np.all(form >= direct - 1e-9 * scale)
    np.testing.assert_allclose(form, direct, atol=1e-5 * scale)


def test_the_folded_law_is_the_law(experiment):
    """`feedback` K: F of the residual u' at xi is F of u = K xi + u'."""
    gain = experiment.controller("lqr").lqr.gain[0]
    for kind in ("continuous", "discrete"):
        plain = AugmentedCondition.of(experiment.augmented_candidate, 1.0, kind)
        folded = AugmentedCondition.of(experiment.augmented_candidate, 1.0, kind, feedback=gain)
        xi = torch.randn(500, gain.size, generator=torch.Generator().manual_seed(1), dtype=F64)
        du = torch.linspace(-1.0, 1.0, 500, dtype=F64)
        u = xi @ torch.from_numpy(gain) + du
        torch.testing.assert_close(folded.value(xi, du), plain.value(xi, u))


@pytest.mark.parametrize("a_max", [0.0, PAPER_LEAD_REACH])
def test_the_augmented_lqrs_sets_hold_at_a_million_states(experiment, a_max):
    """The augmented model's LQR, u = clip(K xi), certified by folding K in up to the level
    where it saturates: no violation of the unfolded condition at 10^6 states inside each
    verified set."""
    controller = experiment.controller("lqr")
    gain = torch.from_numpy(controller.lqr.gain[0])
    plant = experiment.config.plant
    for kind, cert in experiment.certify(controller, a_max=a_max).items():
        assert cert.rho > cert.core and cert.limited_by == "saturation"
        condition = AugmentedCondition.of(experiment.augmented_candidate, a_max, kind)
        g = torch.Generator().manual_seed(7)
        xi = _xi(condition.sample(cert.core, cert.rho, (5.0, 35.0), 10**6, g))
        u = torch.clamp(xi @ gain, plant.u_min, plant.u_max)
        assert _violations(condition, xi, u) == 0
        # Just past the set the clipped law leaves the condition's linear model.
        assert float((xi @ gain).abs().max()) <= 3.0 + 1e-9


def test_the_reference_laws_sets_hold_at_a_million_states(experiment):
    """The static law the candidate is built for, clipped to [u_min, u_max], at |a_l| <= 0:
    no violation at 10^6 states inside the continuous set (whose cells span every actuator
    state; the discrete one takes as long again), which reaches past the law's unsaturated
    level."""
    controller = experiment.certified_reference
    loop = experiment.closed_loop(controller, False)
    gain = experiment.augmented_candidate.gain
    unsaturated = 9.0 / float(gain @ np.linalg.solve(experiment.augmented_candidate.p, gain))
    for kind, cert in experiment.certify(controller, kinds=("continuous",)).items():
        assert cert.rho > unsaturated
        condition = AugmentedCondition.of(experiment.augmented_candidate, 0.0, kind)
        g = torch.Generator().manual_seed(11)
        states = condition.sample(cert.core, cert.rho, (5.0, 35.0), 10**6, g)
        assert _violations(condition, _xi(states), loop.point(states[:, :3])) == 0


def test_a_planted_bad_law_has_no_set(experiment):
    """The reference with k_vr of the wrong sign: a counterexample, no set."""
    from lqrl.control import LinearController

    gain = experiment.augmented_candidate.gain
    bad = LinearController(float(gain[0]), -float(gain[1]))
    for cert in experiment.certify(bad).values():
        assert cert.rho <= cert.core and cert.limited_by == "counterexample"
        assert len(cert.counterexamples[0].actuator) == gain.size - 2


def test_verify_defaults_to_the_scenarios_lead_acceleration(experiment, capsys):
    assert experiment.lead_acceleration_bound() == PAPER_LEAD_REACH
    assert main(["verify", "--controller", "lqr", "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert report["a_l_max"]["value"] == PAPER_LEAD_REACH
    assert report["plant"] == "augmented"
    assert "|a_l| <= 1.3 m/s^2 (the largest |a_l| the evaluation" in err
    row = report["rows"][0]
    assert row["continuous"]["a_max"] == PAPER_LEAD_REACH
    assert row["continuous"]["rho"] > row["continuous"]["core"]
    assert len(row["continuous"]["extent_actuator"]) == 3


def test_compare_fills_verified_rho_on_the_realistic_plant(experiment):
    contenders = [
        Contender("LQR", experiment.controller("lqr")),
        Contender("PID", experiment.controller("pid")),
    ]
    rho = {
        (c.label, on): _certificate(c, experiment, on) for c in contenders for on in (False, True)
    }
    assert rho["LQR", False] == pytest.approx(
        experiment.certify(experiment.controller("lqr"), kinds=("continuous",))["continuous"].rho
    )
    assert rho["LQR", True] is None and rho["PID", False] is None


def test_the_lqr_at_rest_is_its_first_step_from_rest(experiment):
    lqr = experiment.controller("lqr")
    x = torch.tensor([[1.5, -0.7, 20.0], [-0.4, 2.0, 12.0]], dtype=F64)
    u, _ = lqr.step(x, lqr.initial_memory(x))
    torch.testing.assert_close(lqr.at_rest()(x), u, rtol=1e-12, atol=0)


def test_verify_plots_the_augmented_condition(tmp_path):
    """On the realistic car the plot samples the augmented condition with the actuator at rest;
    the map's F is the condition's own at xi = (z, v_r, 0, ..., 0)."""
    from lqrl.results import condition_map

    out = tmp_path / "verify"
    assert main(["verify", "--controller", "lqr", "--plot", "--out", str(out)]) == 0
    assert (out / "certificate.png").stat().st_size > 0
    experiment = Experiment(Config())
    condition = experiment.certificate_condition(1.3, "continuous")
    law = experiment.controller("lqr").at_rest()
    grid = condition_map(
        experiment.closed_loop(law), condition, [20.0], np.array([-1.0, 2.0]), np.array([0.5])
    )
    e = torch.tensor([[-1.0, 0.5], [2.0, 0.5]], dtype=F64)
    xi = torch.cat((e, torch.zeros(2, condition.p.shape[0] - 2, dtype=F64)), 1)
    u = torch.clamp(law(torch.cat((e, torch.full((2, 1), 20.0, dtype=F64)), 1)), -3.0, 3.0)
    np.testing.assert_allclose(grid["F"].to_numpy(), condition.value(xi, u).numpy(), rtol=1e-12)
