"""Margins and references on the realistic vehicle: the closed loop's matrix against one built by
hand, margins confirmed on the nonlinear plant, the LQR on the augmented model optimal there,
and `lqrl margins` on the command line."""

import json
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
import torch

from lqrl.cli import main
from lqrl.config import apply_overrides
from lqrl.control import LinearController, LQRController
from lqrl.control.lqr import vehicle_matrices
from lqrl.envs import rollout
from lqrl.envs.vehicle import Actuator
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.verify.margins import DECAYED, linearise, loop_radius, margins, simulate_decay
from tests.helpers import IDEAL

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
REALISTIC = ["plant.actuator.tau=0.3", "plant.actuator.delay=0.1"]
"""The default's actuator on the ideal plant otherwise (exact sensors)."""


def _by_hand(k_z: float, k_vr: float, h: float, dt: float, n: int) -> float:
    """The spectral radius of u = k_z z + k_vr v_r on the Euler plant with an n-step input
    delay and no lag, the state (z, v_r, u_{k-1}, ..., u_{k-n}) written out directly."""
    size = 2 + n
    a = np.zeros((size, size))
    # The applied acceleration is u_{k-n} (the last queue entry), or u_k itself for n = 0.
    applied = np.zeros(size)
    if n == 0:
        applied[:2] = (k_z, k_vr)
    else:
        applied[1 + n] = 1.0
    a[0, :2] = (1.0, dt)
    a[0] -= dt * h * applied
    a[1, 1] = 1.0
    a[1] -= dt * applied
    if n:
        a[2, :2] = (k_z, k_vr)
        for j in range(3, size):
            a[j, j - 1] = 1.0
    return float(np.max(np.abs(np.linalg.eigvals(a))))


@pytest.mark.parametrize("n", [0, 1, 4, 7])
def test_the_loop_matrix_is_the_one_written_by_hand(n: int) -> None:
    experiment = Experiment(IDEAL)
    lqr = experiment.lqr
    loop = linearise(LQRController(lqr), 20.0)
    act = Actuator(delay=n * 0.05)
    ours = loop_radius(loop, experiment.dynamics, 0.05, act)
    assert ours == pytest.approx(_by_hand(lqr.k_z, lqr.k_vr, 1.2, 0.05, n), rel=1e-12)


@pytest.mark.parametrize("overrides", [[], REALISTIC], ids=["ideal", "tau 0.3, delay 0.1"])
def test_the_delay_margin_is_where_the_nonlinear_loop_stops_decaying(overrides) -> None:
    """Just inside the margin a 1 m perturbation dies out on the plant; just past it the loop
    keeps oscillating (a limit cycle where u saturates): linear analysis and simulation agree,
    for the LQR (the augmented one on the realistic plant) and the CTH law."""
    experiment = Experiment(apply_overrides(IDEAL, overrides))
    plant = experiment.plant_with(False)
    for name in ("lqr", "cth"):
        controller = experiment.controller(name)
        found = margins(controller, plant.dynamics, plant.dt, plant.actuator)
        assert found.stable and found.delay is not None and found.delay > plant.actuator.delay
        loop = linearise(controller, 20.0)
        edge = replace(plant.actuator, delay=found.delay)
        assert loop_radius(loop, plant.dynamics, plant.dt, edge) == pytest.approx(1.0, abs=2e-3)
        near = [replace(plant.actuator, delay=f * found.delay) for f in (0.9, 1.1)]
        inside, past = simulate_decay(controller, plant, seconds=120.0, actuators=near)
        assert inside < DECAYED and past > 0.1, name


def test_the_lqr_on_the_augmented_model_is_optimal_there() -> None:
    """Its cost from an initial error behind a constant-speed lead is x0^T P x0 of its Riccati
    solution (to the horizon's tail), below the ideal-plant LQR's on the same car; on the ideal
    actuator its gains are the LQR's."""
    experiment = Experiment(
        apply_overrides(
            IDEAL, [*REALISTIC, "plant.init.z0=1.0", "plant.init.v_r0=0.5", "plant.duration=60"]
        )
    )
    x0, lead = experiment.evaluation.draw(dtype=F64)
    lead = replace(lead, a_l=torch.zeros_like(lead.a_l))
    plant = experiment.plant_with(False)
    cost = {
        name: -measure(rollout(c, plant, x0, lead), ["return"])["return"]
        for name, c in (
            ("augmented", experiment.controller("lqr")),
            ("ideal", LQRController(experiment.lqr)),
        )
    }
    a, b, _ = vehicle_matrices(experiment.dynamics, 0.05, experiment.actuator)
    q = np.zeros_like(a)
    q[0, 0] = 1.0
    p = scipy.linalg.solve_discrete_are(a, b, q, np.array([[0.1]]))
    xi = np.zeros(a.shape[0])
    xi[:2] = (1.0, 0.5)
    assert cost["augmented"] == pytest.approx(float(xi @ p @ xi), rel=0.01)
    assert cost["augmented"] < 0.5 * cost["ideal"]
    ideal = Experiment(IDEAL)
    gains = ideal.vehicle_lqr.gain[0]
    np.testing.assert_allclose(gains[:2], (ideal.lqr.k_z, ideal.lqr.k_vr), rtol=1e-9)
    assert abs(gains[2]) < 1e-9


def test_a_gain_margin_is_where_the_loop_gain_destabilises() -> None:
    """u = k z + 0 v_r is marginal at every gain; adding v_r feedback makes it stable up to a
    gain the radius crosses 1 at."""
    experiment = Experiment(apply_overrides(IDEAL, REALISTIC))
    plant = experiment.plant_with(False)
    found = margins(LinearController(2.0, 1.5), plant.dynamics, plant.dt, plant.actuator)
    assert found.stable and found.gain_high is not None and found.gain_high > 1.0
    loop = linearise(LinearController(2.0, 1.5), 20.0)
    at = loop_radius(loop, plant.dynamics, plant.dt, plant.actuator, found.gain_high)
    assert at == pytest.approx(1.0, abs=1e-3)


def test_margins_on_the_command_line(tmp_path, capsys) -> None:
    out = tmp_path / "m"
    args = ["margins", "--controller", "cth", "--no-verify", "--out", str(out), "--json"]
    assert main([*args, *(f"--set={o}" for o in REALISTIC)]) == 0
    report = json.loads(capsys.readouterr().out)
    rows = {row["controller"]: row for row in report["rows"]}
    assert set(rows) == {"cth", "LQR"}
    assert rows["LQR"]["delay_max"] > 0.1 and rows["LQR"]["sim_delay_0.9x"] < DECAYED
    assert sorted(p.name for p in out.iterdir()) == [
        "config.json", "lqrl-run.json", "margins.csv", "margins.json", "margins.png",
    ]  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        main(["margins", "--controller", "lqr", "--v-e", "-1"])
    assert exc.value.code == 2
    assert "expected a number >= 0.5" in capsys.readouterr().err
