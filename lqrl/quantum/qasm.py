"""OpenQASM 2.0 export of a bound circuit, for Qiskit or a real device."""

from __future__ import annotations

from torch import Tensor

from lqrl.quantum.circuit import CircuitSpec


def to_qasm(spec: CircuitSpec, phi: Tensor, weights: Tensor, measure: bool = False) -> str:
    """The circuit with every angle bound, as OpenQASM 2.0 text.

    Args:
        spec: the circuit's structure.
        phi: encoding angles of one input, [R, n] (rad).
        weights: trainable angles, [n_layers, n, 3] (rad).
        measure: append a classical register and a measurement of the readout wire.

    Angles are written with 17 significant digits, so float64 values survive the round trip.
    """
    spec.check_angles(phi, weights)
    if phi.dim() != 2 or weights.dim() != 3:
        raise ValueError("to_qasm binds one input: phi [R, n] and weights [n_layers, n, 3]")
    phi, weights = phi.detach().double().cpu(), weights.detach().double().cpu()
    lines = ["OPENQASM 2.0;", 'include "qelib1.inc";', f"qreg q[{spec.n_qubits}];"]
    if measure:
        lines.append("creg c[1];")
    for layer in range(spec.n_layers):
        if layer < spec.encoding_repeats:
            lines += [
                f"{spec.encoding}({phi[layer, q]:.17g}) q[{q}];" for q in range(spec.n_qubits)
            ]
        for q in range(spec.n_qubits):
            for k, gate in enumerate(("rx", "ry", "rz")):
                lines.append(f"{gate}({weights[layer, q, k]:.17g}) q[{q}];")
        lines += [f"cx q[{c}],q[{t}];" for c, t in spec.cnot_pairs]
    if measure:
        lines.append(f"measure q[{spec.readout}] -> c[0];")
    return "\n".join(lines) + "\n"
