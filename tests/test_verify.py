"""`lqrl verify`: the condition's form against the candidate and the plant, the enclosures
against dense sampling, the certificates against 10^6 sampled states, planted bad policies,
and the command's input checks."""

import json
import math

import numpy as np
import pytest
import torch

from lqrl.cli import main
from lqrl.config import update_config
from lqrl.control import LinearController
from lqrl.experiment import Experiment
from lqrl.verify import DEFAULT_BOX, Box, ClosedLoop, Condition, certify
from lqrl.verify.condition import ROUND_OFF
from tests.helpers import IDEAL, IDEAL_PATH

F64 = torch.float64

LQR_UNSATURATED = 0.237
"""The largest level set on which the LQR stays inside [u_min, u_max] (|z| <= 1.04 m,
|v_r| <= 2.50 m/s), where its decrease holds by construction."""


@pytest.fixture(scope="module")
def experiment():
    return Experiment(IDEAL)


@pytest.fixture(scope="module")
def lqr_certificates(experiment):
    return experiment.certify(experiment.controller("lqr"))


def _states(n, seed, box=DEFAULT_BOX):
    g = torch.Generator().manual_seed(seed)
    lo, hi = box.bounds()
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=F64)


def _inside(condition, cert, n, seed, box=DEFAULT_BOX):
    """n states uniform over the verified set {core <= V < rho} x the box's v_e range."""
    g = torch.Generator().manual_seed(seed)
    return condition.sample(cert.core, cert.rho, box.v_e, n, g)


def _violations(loop, condition, x):
    """States of x where F exceeds the round-off allowance the certificate is sound to."""
    u = loop.point(x)
    f = condition.value(x[:, :2], u)
    return int((f > ROUND_OFF * condition.size(x[:, :2], u)).sum())


# --- the condition is the candidate's decrease, and the plant's one-step decrease ---


@pytest.mark.parametrize("a_max", [0.0, 0.5, 2.0])
def test_continuous_condition_is_the_candidates_worst_case(experiment, a_max):
    candidate = experiment.judges.certified
    condition = experiment.condition(a_max, "continuous")
    x = _states(4000, 1)
    u = torch.rand(4000, generator=torch.Generator().manual_seed(2), dtype=F64) * 6 - 4
    f = condition.value(x[:, :2], u)
    grid = torch.linspace(-a_max, a_max, 801, dtype=F64)
    worst = torch.full_like(f, -math.inf)
    for a in grid:
        a_l = torch.full_like(u, float(a))
        lhs = candidate.derivative(x, u, a_l) + candidate.c * candidate.value(x)
        worst = torch.maximum(worst, lhs - candidate.budget(a_l))
    scale = 1.0 + f.abs()
    # Never below a sampled a_l, and the grid's best is within its spacing of the maximum.
    assert float(((worst - f) / scale).max()) < 1e-12
    assert float(((f - worst) / scale).max()) < (1e-5 if a_max else 1e-12)


@pytest.mark.parametrize("a_max", [0.0, 1.0])
def test_discrete_condition_is_the_euler_plants_one_step_decrease(experiment, a_max):
    candidate = experiment.judges.certified
    condition = experiment.condition(a_max, "discrete")
    dt = experiment.config.plant.dt
    a, b, e = (torch.as_tensor(m, dtype=F64) for m in candidate.dynamics.error_matrices())
    x = _states(4000, 3)
    u = torch.rand(4000, generator=torch.Generator().manual_seed(4), dtype=F64) * 6 - 4
    f = condition.value(x[:, :2], u)
    worst = torch.full_like(f, -math.inf)
    for a_l in torch.linspace(-a_max, a_max, 801, dtype=F64):
        rate = x[:, :2] @ a.T + u[:, None] * b[:, 0] + float(a_l) * e[:, 0]
        ahead = torch.cat((x[:, :2] + dt * rate, x[:, 2:]), -1)
        v_now, v_next = candidate.value(x), candidate.value(ahead)
        lhs = (v_next - v_now) / dt + candidate.c * v_now - candidate.sigma * float(a_l) ** 2
        worst = torch.maximum(worst, lhs)
    scale = 1.0 + f.abs()
    assert float(((worst - f) / scale).max()) < 1e-11
    assert float(((f - worst) / scale).max()) < (1e-5 if a_max else 1e-11)


# --- every bound holds over its whole cell ---


def _cells(n, seed, widths):
    """n random cells of the default box, of the given widths [3]."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = DEFAULT_BOX.bounds()
    w = torch.as_tensor(widths, dtype=F64)
    start = lo + (hi - lo - w) * torch.rand(n, 3, generator=g, dtype=F64)
    return start, start + w


def _loops(experiment, ideal_agents):
    lqr = experiment.controller("lqr")
    quantum, _ = ideal_agents["quantum"]
    mlp, _ = ideal_agents["mlp"]
    plant = experiment.config.plant
    fresh = experiment.policy(dtype=F64, generator=torch.Generator().manual_seed(5))
    loops = {
        "lqr": ClosedLoop.build(lqr, plant.u_min, plant.u_max),
        "cth": ClosedLoop.build(experiment.controller("cth"), plant.u_min, plant.u_max),
        "quantum": ClosedLoop.build(quantum, plant.u_min, plant.u_max),
        "quantum-fresh": ClosedLoop.build(fresh, plant.u_min, plant.u_max),
        "mlp": ClosedLoop.build(mlp, plant.u_min, plant.u_max),
        "lqr+shield": ClosedLoop.build(lqr, plant.u_min, plant.u_max, experiment.shield),
        "quantum+shield": ClosedLoop.build(quantum, plant.u_min, plant.u_max, experiment.shield),
    }
    return loops


@pytest.mark.parametrize(
    "widths", [(0.05, 0.02, 0.5), (1.0, 0.5, 5.0), (8.0, 3.0, 30.0)], ids=["fine", "mid", "wide"]
)
def test_enclosures_and_condition_bounds_hold_over_each_cell(experiment, ideal_agents, widths):
    """For 40 cells of each size, 2000 states in each: every u inside [u_lo, u_hi], every F
    at u in that range below the condition's bound; and the bounds are not vacuous."""
    n, per = 40, 2000
    lo, hi = _cells(n, 7, widths)
    g = torch.Generator().manual_seed(8)
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(n, per, 3, generator=g, dtype=F64)
    condition = experiment.condition(1.0, "discrete")
    for name, loop in _loops(experiment, ideal_agents).items():
        u_lo, u_hi = loop(lo, hi)
        u = loop.point(x.reshape(-1, 3)).reshape(n, per)
        assert bool((u >= u_lo[:, None]).all() and (u <= u_hi[:, None]).all()), name
        sampled = u.max(1).values - u.min(1).values
        if widths[0] < 0.1 and "shield" not in name:
            # Fine cells: the enclosure is tight, not merely sound (interval bound
            # propagation through the MLP overestimates most, by under 10%).
            assert bool((u_hi - u_lo <= 1.25 * sampled + 5e-3).all()), name
        mix = torch.rand(n, per, generator=g, dtype=F64)
        u_any = u_lo[:, None] + (u_hi - u_lo)[:, None] * mix
        f = condition.value(x.reshape(-1, 2 + 1)[:, :2], u_any.reshape(-1)).reshape(n, per)
        bound = condition.upper(lo[:, :2], hi[:, :2], u_lo, u_hi)
        assert bool((f <= bound[:, None]).all()), name


def test_samples_are_uniform_over_the_level_set(experiment):
    condition = experiment.condition()
    x = condition.sample(0.5, 2.0, (10.0, 20.0), 200_000, torch.Generator().manual_seed(15))
    v = condition.level(x[:, :2], x[:, :2])[0]
    assert float(v.min()) >= 0.5 - 1e-12 and float(v.max()) < 2.0 + 1e-12
    # Uniform in area: the area inside level t grows linearly in t.
    assert float((v < 1.25).double().mean()) == pytest.approx(0.5, abs=0.005)
    assert float(x[:, 2].min()) >= 10.0 and float(x[:, 2].max()) <= 20.0


def test_levels_are_exact_over_cells(experiment):
    condition = experiment.condition()
    for widths in ((0.3, 0.2, 1.0), (20.0, 6.0, 1.0)):
        lo, hi = _cells(200, 9, widths)
        v_lo, v_hi = condition.level(lo[:, :2], hi[:, :2])
        t = torch.linspace(0, 1, 201, dtype=F64)
        zz, vv = torch.meshgrid(t, t, indexing="ij")
        grid = torch.stack((zz.reshape(-1), vv.reshape(-1)), -1)
        e = lo[:, None, :2] + (hi - lo)[:, None, :2] * grid
        v = torch.einsum("nki,ij,nkj->nk", e, torch.as_tensor(condition.p, dtype=F64), e)
        assert bool((v.min(1).values >= v_lo - 1e-12).all())
        assert bool((v.max(1).values <= v_hi + 1e-12).all())
        assert float((v.max(1).values - v_hi).abs().max()) < 1e-9
        assert float((v.min(1).values - v_lo).abs().max()) < 1e-2 * float(v_hi.max())


# --- certificates ---


def test_lqr_is_verified_beyond_its_unsaturated_set(lqr_certificates):
    for cert in lqr_certificates.values():
        assert cert.rho >= LQR_UNSATURATED
        # Saturation lets it go further: the verified set is limited where clipping starts
        # to break the decrease, not by the unsaturated ellipse.
        assert cert.rho > 5 * LQR_UNSATURATED
        assert cert.limited_by in ("counterexample", "resolution")
    # The one-step Euler decrease asks for more than the continuous one.
    assert lqr_certificates["discrete"].rho <= lqr_certificates["continuous"].rho


def test_counterexamples_fail_and_bound_rho(experiment, lqr_certificates):
    loop = experiment.closed_loop(experiment.controller("lqr"))
    for kind, cert in lqr_certificates.items():
        condition = experiment.condition(0.0, kind)
        assert cert.counterexamples
        x = torch.tensor([[c.z, c.v_r, c.v_e] for c in cert.counterexamples], dtype=F64)
        assert bool((condition.value(x[:, :2], loop.point(x)) > 0).all())
        assert all(c.V >= cert.rho - 1e-12 for c in cert.counterexamples)


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_no_violation_among_a_million_states_of_the_lqrs_set(experiment, lqr_certificates, kind):
    condition = experiment.condition(0.0, kind)
    loop = experiment.closed_loop(experiment.controller("lqr"))
    x = _inside(condition, lqr_certificates[kind], 1_000_000, 10)
    assert _violations(loop, condition, x) == 0


def test_quantum_agent_is_verified_nearly_as_far_as_the_lqr(
    experiment, lqr_certificates, ideal_agents
):
    policy, _ = ideal_agents["quantum"]
    certs = experiment.certify(policy)
    loop = experiment.closed_loop(policy)
    for kind, cert in certs.items():
        assert cert.rho >= 0.8 * lqr_certificates[kind].rho
        condition = experiment.condition(0.0, kind)
        assert _violations(loop, condition, _inside(condition, cert, 1_000_000, 11)) == 0
    # The region term with the overshooting head takes it to the LQR's set (docs/reproducing.md).
    assert certs["continuous"].rho >= 0.99 * lqr_certificates["continuous"].rho


def test_mlp_agent_is_verified_outside_its_offset(experiment, ideal_agents):
    """The MLP's u(0) is not 0, so its condition fails near the equilibrium: with the default
    core there is no set; a core that covers its offset (V < 0.1 for the agent the fixture
    trains) gives one, sound on 10^6 states."""
    policy, _ = ideal_agents["mlp"]
    loop = experiment.closed_loop(policy)
    condition = experiment.condition()
    wide = certify(loop, condition, core=0.1)
    assert wide.rho > wide.core
    assert _violations(loop, condition, _inside(condition, wide, 1_000_000, 12)) == 0
    offset = float(loop.point(torch.tensor([[0.0, 0.0, 20.0]], dtype=F64))[0])
    if abs(offset) > 1e-3:
        tight = certify(loop, condition, core=1e-4)
        assert tight.rho <= tight.core or tight.counterexamples


def test_a_bounded_lead_acceleration_is_verified_on_a_smaller_set(experiment, lqr_certificates):
    lqr = experiment.controller("lqr")
    certs = experiment.certify(lqr, a_max=1.0)
    loop = experiment.closed_loop(lqr)
    for kind, cert in certs.items():
        condition = experiment.condition(1.0, kind)
        assert cert.core == condition.default_core > 0.01
        assert cert.core < cert.rho < lqr_certificates[kind].rho
        assert _violations(loop, condition, _inside(condition, cert, 200_000, 13)) == 0


def test_the_barrier_shield_does_not_shrink_the_set(experiment, lqr_certificates, ideal_agents):
    lqr = experiment.controller("lqr")
    shielded = experiment.certify(lqr, shield=True)
    for kind in shielded:
        assert shielded[kind].rho == pytest.approx(lqr_certificates[kind].rho, rel=1e-9)
    loop = experiment.closed_loop(lqr, shield=True)
    condition = experiment.condition()
    assert _violations(loop, condition, _inside(condition, shielded["continuous"], 10**5, 14)) == 0


def test_planted_bad_policies_yield_counterexamples(experiment, lqr_certificates):
    """The LQR with the sign of k_vr flipped (it chases a closing lead's speed away), and one
    with k_z flipped (it accelerates when too close): counterexamples and a smaller rho."""
    lqr = experiment.controller("lqr")
    for bad in (LinearController(lqr.k_z, -lqr.k_vr), LinearController(-lqr.k_z, lqr.k_vr)):
        cert = experiment.certify(bad)["continuous"]
        assert cert.counterexamples
        assert cert.rho < 0.5 * lqr_certificates["continuous"].rho


def test_a_planted_bad_quantum_policy_yields_counterexamples(experiment, ideal_agents):
    """The default agent with its readout's sign flipped (eq. 15: u = f(-s <Z> + b))."""
    policy, _ = ideal_agents["quantum"]
    good = experiment.certify(policy)["continuous"]
    bad = experiment.policy(dtype=F64)
    bad.load_state_dict(policy.state_dict())
    with torch.no_grad():
        bad.s.neg_()
    cert = experiment.certify(bad)["continuous"]
    assert cert.counterexamples
    assert cert.rho < 0.5 * good.rho


def test_a_shield_with_the_lyapunov_clamp_is_refused(experiment):
    cfg = update_config(IDEAL, {"lyapunov": {"shield": {"decrease": True}}})
    with pytest.raises(Exception, match="decrease=false"):
        Experiment(cfg).certify(experiment.controller("lqr"), shield=True)


# --- the command ---


def test_verify_command_writes_the_certificate_and_plot(tmp_path, capsys, ideal_agents):
    agent = ideal_agents["runs"] / "quantum"
    out = tmp_path / "verify"
    assert main(["verify", "--agent", str(agent), "--plot", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [row["controller"].split(",")[0] for row in report["rows"]] == ["LQRL quantum", "LQR"]
    assert json.loads((out / "certificate.json").read_text()) == report
    assert (out / "certificate.png").stat().st_size > 10_000
    rho = report["rows"][0]["continuous"]["rho"]
    assert rho >= 0.8 * report["rows"][1]["continuous"]["rho"]
    # At |a_l| <= 0: the scenario's 1.3 grows the core past what this small box holds.
    box = ["--box", "z=-5:5,v_r=-3:3,v_e=10:20", "--config", IDEAL_PATH, "--a-l-max", "0"]
    assert main(["verify", "--controller", "lqr", *box]) == 0
    table = capsys.readouterr().out
    assert table.count("| lqr |") == 2 and "n/a" in table


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--box", "z=5:1"], "z=5:1: expected finite LO < HI"),
        (["--box", "z=1:5"], "must contain 0"),
        (["--box", "speed=1:5"], "AXIS one of z, v_r, v_e"),
        (["--a-l-max", "-1"], "expected a number >= 0"),
        (["--core", "1e6"], "--core 1e+06: must lie in (0,"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    out = tmp_path / "v"
    try:
        code = main(
            ["verify", "--controller", "lqr", "--config", IDEAL_PATH, "--out", str(out), *args]
        )
    except SystemExit as stop:
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_an_agent_of_another_plant_is_refused(tmp_path, capsys, ideal_agents):
    agent = ideal_agents["runs"] / "quantum"
    code = main(["verify", "--agent", str(agent), "--set", "plant.u_max=1.0"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "trained with plant.u_max" in err


def test_box_parse_keeps_unnamed_axes():
    box = Box.parse("v_r=-4:4")
    assert box.v_r == (-4.0, 4.0) and box.z == DEFAULT_BOX.z and box.v_e == DEFAULT_BOX.v_e
    assert Box.parse(box.text()) == box


def test_condition_needs_dt_for_the_discrete_kind(experiment):
    with pytest.raises(ValueError, match="dt"):
        Condition.of(experiment.judges.certified, 0.0, "discrete")
    assert np.allclose(experiment.condition().p, experiment.condition(kind="discrete").p)


def test_compare_reports_each_rows_verified_rho(experiment, lqr_certificates, ideal_agents):
    from lqrl.compare import classical_contenders, compare, load_contenders

    contenders = [
        *classical_contenders(experiment),
        *load_contenders([ideal_agents["runs"] / "quantum"]),
    ]
    rows = compare(contenders, ["paper"], IDEAL, shield="both", progress=False)
    rho = {row["controller"]: row["verified_rho"] for row in rows}
    assert rho["LQR"] == rho["LQR + shield (certified V)"] == lqr_certificates["continuous"].rho
    assert rho["PID"] is None and rho["zero"] == 0.0
    quantum = experiment.certify(ideal_agents["quantum"][0])["continuous"].rho
    assert [v for k, v in rho.items() if k.startswith("LQRL quantum")] == [quantum, quantum]
