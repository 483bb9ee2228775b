"""What the policy circuit costs on a device: qiskit's transpiler onto a generic heavy-hex chip.

The exported circuit (`lqrl.quantum.qasm`) is written in R_x, R_y, R_z and CNOT on all-to-all
wires; a superconducting chip has a sparse coupling map and a small native basis. Heavy-hex
lattices (degree at most 3, no triangles) hold no 3-qubit ring, so the ring entangler needs
SWAPs. `transpile_qasm` maps the circuit onto qiskit's `GenericBackendV2` with a heavy-hex
coupling map of code distance `HEAVY_HEX_DISTANCE` (19 qubits; basis cx, rz, sx, x) and
reports the depth and the two-qubit gate count a run would pay. Needs qiskit (the `hardware`
extra).
"""

from __future__ import annotations

from dataclasses import dataclass

from lqrl.errors import InputError

__all__ = ["HEAVY_HEX_DISTANCE", "TranspiledCircuit", "transpile_qasm"]

HEAVY_HEX_DISTANCE = 3
"""Code distance of the generic backend's heavy-hex coupling map: 19 qubits."""


@dataclass(frozen=True)
class TranspiledCircuit:
    """A circuit as the backend runs it: `qasm` (OpenQASM 2.0 over the backend's qubits),
    `depth`, `two_qubit` gates, every operation's count, and where the readout wire ended
    (`readout_qubit`, a physical qubit)."""

    backend: str
    qasm: str
    depth: int
    two_qubit: int
    ops: dict[str, int]
    readout_qubit: int

    def summary(self) -> str:
        ops = ", ".join(f"{name} {count}" for name, count in sorted(self.ops.items()))
        return (
            f"{self.backend}: depth {self.depth}, two-qubit gates {self.two_qubit} ({ops}); "
            f"the readout wire is physical qubit {self.readout_qubit}"
        )


def transpile_qasm(
    text: str, readout: int = 0, optimization_level: int = 3, seed: int = 0
) -> TranspiledCircuit:
    """The OpenQASM 2.0 circuit `text` transpiled for the generic heavy-hex backend.

    Args:
        text: the circuit (`VQC.to_qasm`), without measurements or with one of `readout`.
        readout: the logical wire whose <Z> is read.
        optimization_level: qiskit's preset pass manager, 0-3.
        seed: seeds the backend's error rates and the transpiler's layout and routing.
    """
    try:
        from qiskit import qasm2, transpile
        from qiskit.providers.fake_provider import GenericBackendV2
        from qiskit.transpiler import CouplingMap
    except ImportError:
        raise InputError("--transpile needs qiskit: pip install 'lqrl[hardware]'") from None
    if optimization_level not in range(4):
        raise InputError(f"optimization level must be 0-3, got {optimization_level}")
    coupling = CouplingMap.from_heavy_hex(HEAVY_HEX_DISTANCE)
    logical = qasm2.loads(text)
    if logical.num_qubits > coupling.size():
        raise InputError(
            f"--transpile: the circuit has {logical.num_qubits} qubits; the heavy-hex backend "
            f"has {coupling.size()}"
        )
    backend = GenericBackendV2(num_qubits=coupling.size(), coupling_map=coupling, seed=seed)
    circuit = transpile(
        logical,
        backend=backend,
        optimization_level=optimization_level,
        seed_transpiler=seed,
    )
    ops = {str(name): int(count) for name, count in circuit.count_ops().items()}
    two_qubit = sum(
        1 for item in circuit.data if item.operation.num_qubits == 2 and item.name != "barrier"
    )
    final = circuit.layout.final_index_layout() if circuit.layout is not None else None
    name = (
        f"generic heavy-hex backend ({coupling.size()} qubits, basis "
        f"{', '.join(sorted(set(backend.operation_names) & {'cx', 'rz', 'sx', 'x', 'ecr'}))}; "
        f"optimization level {optimization_level}, seed {seed})"
    )
    return TranspiledCircuit(
        backend=name,
        qasm=qasm2.dumps(circuit),
        depth=int(circuit.depth()),
        two_qubit=two_qubit,
        ops=ops,
        readout_qubit=int(final[readout]) if final is not None else readout,
    )
