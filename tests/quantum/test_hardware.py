"""The circuit transpiled for a heavy-hex backend (`lqrl.quantum.hardware`) computes the same
<Z> as lqrl's engine, on the physical qubit the readout wire was routed to."""

import pytest
import torch

from lqrl.cli import main
from lqrl.quantum import VQC
from lqrl.quantum.hardware import transpile_qasm

qiskit = pytest.importorskip("qiskit")
from qiskit import qasm2  # noqa: E402
from qiskit.quantum_info import Statevector  # noqa: E402

LEGACY = qasm2.LEGACY_CUSTOM_INSTRUCTIONS  # qiskit's qelib1.inc, with sx


@pytest.mark.parametrize(("seed", "level"), [(0, 3), (1, 1), (2, 0)])
def test_transpiled_circuit_reads_the_same_expectation(seed: int, level: int) -> None:
    model = VQC(3, 2, dtype=torch.complex128, generator=torch.Generator().manual_seed(seed))
    x = torch.randn(3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed + 10))
    with torch.no_grad():
        expected = float(model(x[None])[0])
    done = transpile_qasm(model.to_qasm(x), model.spec.readout, level, seed)
    state = Statevector(qasm2.loads(done.qasm, custom_instructions=LEGACY))
    p0, p1 = state.probabilities([done.readout_qubit])
    assert p0 - p1 == pytest.approx(expected, abs=1e-9)
    # The ring of 3 CNOTs per layer has no triangle to sit on: routing adds SWAPs.
    assert done.two_qubit >= 6 and done.ops.get("cx", 0) == done.two_qubit
    assert set(done.ops) <= {"cx", "rz", "sx", "x", "id"} and done.depth > 0


def test_qasm_transpile_on_the_command_line(default_agents, capsys) -> None:
    agent = str(default_agents["runs"] / "quantum")
    assert main(["qasm", "--agent", agent, "--x", "0.5", "1.0", "20", "--transpile"]) == 0
    out = capsys.readouterr().out
    first, body = out.split("\n", 1)
    assert first.startswith("// generic heavy-hex backend (19 qubits") and "two-qubit" in first
    assert qasm2.loads(body, custom_instructions=LEGACY).num_qubits == 19
    assert main(["qasm", "--agent", agent, "--x", "0.5", "1.0"]) == 2
    assert "--x: expected 3 values" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["qasm", "--x", "0", "0", "0", "--transpile", "--optimization-level", "4"])
    assert stop.value.code == 2
    capsys.readouterr()
    wide = ["qasm", "--qubits", "20", "--x", *["0"] * 20, "--transpile"]
    assert main(wide) == 2
    assert "has 20 qubits; the heavy-hex backend has 19" in capsys.readouterr().err
