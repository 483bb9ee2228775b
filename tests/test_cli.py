"""The command line: outputs that parse, and bad input as one line with exit code 2."""

import re
import subprocess
import sys

import pytest

from lqrl.cli import main


def test_qasm_command_prints_a_circuit_qiskit_loads(capsys):
    qiskit = pytest.importorskip("qiskit")
    assert main(["qasm", "--x", "0.1", "-0.5", "2.0", "--seed", "3"]) == 0
    text = capsys.readouterr().out
    circuit = qiskit.qasm2.loads(text)
    assert circuit.num_qubits == 3
    assert sum(1 for inst in circuit.data if inst.operation.name == "cx") == 6


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["qasm", "--x", "0.1", "0.2"], "--x: expected 3 values (one per qubit), got 2"),
        (["qasm", "--x", "0.1", "--qubits", "0"], "argument --qubits: expected an integer >= 1"),
        (["qasm"], "the following arguments are required: --x"),
        (["qasm", "--x", "nan", "0", "1"], "--x: values must be finite numbers"),
        (["nonsense"], "invalid choice"),
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_python_dash_m_runs_the_cli():
    result = subprocess.run(
        [sys.executable, "-m", "lqrl", "--version"], capture_output=True, text=True, check=True
    )
    assert result.stdout.startswith("lqrl ")


def test_the_demo_table_fits_120_columns_and_keeps_every_figure():
    """The demo prints `DEMO_COLUMNS` (comparison.md holds all 20): a Markdown table where it
    fits 120 characters, else one block per row, its label then its figures, each pair whole."""
    from lqrl.demo import demo_table

    short = {"controller": "LQR", "rmse_z": 0.1201, "mean_abs_u": 0.685, "min_gap": 19.19}
    short |= {"collisions": 0, "return": -48.5, "decrease_certified": 0.875, "shield_share": 0.0}
    assert demo_table([short], width=200).splitlines()[2] == (
        "| LQR | 0.1201 | 0.685 | 19.19 | 0 | -48.5 | 87.5% | 0.0% |"
    )
    label = "LQRL quantum, certified V, autograd (default) + shield (certified V)" * 2
    wide = {**short, "controller": label, "return": -1021884.7}
    blocks = demo_table([short, wide]).splitlines()
    assert max(map(len, blocks)) <= 120 < len(label)
    assert blocks[0] == "LQR" and blocks[1].startswith("  RMSE_z [m] 0.1201, ")
    pairs = ["RMSE_z [m] 0.1201", "collisions 0", "decrease (certified V) 87.5%"]
    for pair in [*pairs, "return -48.5"]:  # each figure beside its title, on one line
        assert sum(pair in line for line in blocks) == 2 - (pair == "return -48.5"), pair
    assert sum("return -1021884.7" in line for line in blocks) == 1
    labels = [line for line in blocks if not line.startswith("  ")]
    assert labels[0] == "LQR" and " ".join(labels[1:]) == label


def test_demo_reports_agreeing_gradients(tmp_path, capsys):
    # A tiny demo: one update per run, 1 s episodes, no video; the full one is `make demo`.
    out = tmp_path / "demo"
    argv = ["demo", "--seed", "1", "--episodes", "1", "--duration", "1", "--no-video"]
    assert main([*argv, "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {
        line.split()[0]: float(line.split()[1])
        for line in lines
        if line.strip().startswith(("autograd", "param-shift", "finite-diff"))
    }
    assert set(rows) == {"autograd", "param-shift", "finite-diff"}
    assert rows["param-shift"] < 1e-12 and rows["finite-diff"] < 1e-6
    for run in ("paper", "default", "mlp"):
        assert (out / run / "agent.pt").is_file()
    for run in ("sim-paper", "sim-default"):
        assert (out / run / "simulation_log.csv").is_file()
        assert not (out / run / "simulation_run.mp4").exists()
    # The printed table fits 120 columns (comparison.md holds every column).
    start = next(i for i, line in enumerate(lines) if line.startswith("[6/6]"))
    table = lines[start + 1 : next(i for i, line in enumerate(lines) if line.startswith("wrote"))]
    assert table and max(map(len, table)) <= 120
    assert any("LQRL quantum, paper V, fd (paper)" in line for line in lines)
    assert any("LQRL quantum, certified V, autograd (default)" in line for line in lines)
    # zero, PID, CTH, LQR and the three agents, without and with shield
    assert (out / "comparison.md").read_text().count("| paper |") == 14
    stages = [line for line in lines if re.match(r"\[\d/6\] ", line)]
    # A training stage says what its bar counts: updates, each from a batch of episodes.
    assert all(" update(s) of " in line for line in stages[:3])
    assert [line[:5] for line in stages] == [f"[{i}/6]" for i in range(1, 7)]
