"""The classical controllers behind one interface, and `lqrl controllers`' table."""

import json

import pytest
import torch

from lqrl.cli import main
from lqrl.control import LinearController, LQRController, PIDController, ZeroController
from lqrl.experiment import Experiment
from tests.helpers import IDEAL, IDEAL_PATH

F64 = torch.float64


def test_one_interface() -> None:
    x = torch.tensor([[1.0, -0.5, 20.0], [0.0, 0.0, 10.0]], dtype=F64)
    for name, ctl in Experiment(IDEAL).controllers().items():
        memory = ctl.initial_memory(x)
        u, memory = ctl.step(x, memory)
        assert u.shape == (2,) and u.dtype == F64, name
        assert memory.shape[0] == 2, name
    assert ZeroController().step(x, ZeroController().initial_memory(x))[0].abs().sum() == 0


def test_linear_laws() -> None:
    x = torch.tensor([[2.0, -1.0, 20.0]], dtype=F64)
    assert LinearController(0.4, 0.8)(x).item() == pytest.approx(0.4 * 2 - 0.8)
    lqr = LQRController(Experiment(IDEAL).lqr)
    assert (round(lqr.k_z, 2), round(lqr.k_vr, 2)) == (2.83, 0.76)
    assert "k_z=2.827" in repr(lqr)


def test_pid_memory() -> None:
    pid = PIDController(kp=2.0, ki=0.5, kd=0.4, dt=0.1)
    x0 = torch.tensor([[1.0, 0.0, 20.0]], dtype=F64)
    memory = pid.initial_memory(x0)
    u, memory = pid.step(x0, memory)
    assert u.item() == pytest.approx(2.0 * 1.0 + 0.5 * 0.1)  # no derivative at the first step
    u, memory = pid.step(torch.tensor([[1.5, 0.0, 20.0]], dtype=F64), memory)
    assert u.item() == pytest.approx(2.0 * 1.5 + 0.5 * 0.25 + 0.4 * 5.0)
    torch.testing.assert_close(memory, torch.tensor([[0.25, 1.5]], dtype=F64))


def test_cli_table_reproduces_the_quoted_figures(capsys) -> None:
    assert main(["controllers", "--json", "--config", IDEAL_PATH]) == 0
    rows = {row["controller"]: row for row in json.loads(capsys.readouterr().out)}
    assert list(rows) == ["zero", "pid", "cth", "lqr"]
    assert rows["zero"]["rmse_z"] == pytest.approx(41.27, abs=0.05)
    assert rows["zero"]["mean_abs_u"] == 0.0 and rows["zero"]["min_gap"] == pytest.approx(29.0)
    lqr = rows["lqr"]
    assert lqr["rmse_z"] == pytest.approx(0.022, abs=5e-4)
    assert lqr["return"] == pytest.approx(-32.9, abs=0.05)
    assert lqr["decrease_certified"] == 1.0
    assert all(row["collisions"] == 0 for row in rows.values())
    for row in rows.values():
        assert row["return"] < -32.15  # the preview optimum (tests/envs/test_plant.py)


def test_cli_markdown_table_with_shield_on_a_recorded_profile(capsys) -> None:
    cli = ["controllers", "--scenario", "ngsim:i80_121", "--shield", "--config", IDEAL_PATH]
    assert main(cli) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| controller | RMSE_z [m] |") and len(out) == 6
    assert out[1] == "|---|---:|---:|---:|---:|---:|---:|---:|"
    assert all(line.rstrip().endswith("| 0 |") for line in out[2:])  # no collisions


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["controllers", "--set", "reward.w_a=-1"], "reward.w_a"),
        (["controllers", "--scenario", "ngsim:x"], "unknown NGSIM profile 'x'"),
        (["controllers", "--config", "/nonexistent.json"], "/nonexistent.json: no such config"),
    ],
)
def test_cli_bad_input_is_exit_2_and_one_line(capsys, argv: list[str], expected: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err and err.startswith("lqrl controllers: error:")
