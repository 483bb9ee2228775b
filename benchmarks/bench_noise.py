"""The noisy circuit's forward pass: lqrl's batched density-matrix evaluator against Qiskit
Aer's density-matrix simulator and PennyLane's default.mixed on the same circuits (the paper's
3 qubits, 2 layers, every channel on), in the same process.

    .venv/bin/python benchmarks/bench_noise.py                 # batch 4096
    .venv/bin/python benchmarks/bench_noise.py --batch 1024 --reference 64

lqrl evaluates the whole batch in one call (median of three); the references run
`--reference` (512) of the circuits (Aer as one batched `run`, PennyLane one QNode call each) and
their rate is extrapolated per circuit. Prints circuits per second and the ratios.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from lqrl.quantum import CircuitSpec, NoiseModel, expval_noisy, to_qasm

NOISE = NoiseModel(depolarizing=0.01, amplitude_damping=0.005, phase_damping=0.005, readout=0.02)


def ours(spec: CircuitSpec, phi: torch.Tensor, w: torch.Tensor) -> float:
    expval_noisy(spec, phi[:16], w, NOISE)
    walls = []
    for _ in range(3):
        start = time.perf_counter()
        expval_noisy(spec, phi, w, NOISE)
        walls.append(time.perf_counter() - start)
    return phi.shape[0] / statistics.median(walls)


def aer(spec: CircuitSpec, phi: torch.Tensor, w: torch.Tensor) -> float:
    import qiskit
    from qiskit_aer import AerSimulator

    simulator = AerSimulator(
        method="density_matrix", noise_model=NOISE.to_aer(), max_parallel_threads=1
    )
    circuits = []
    for row in phi:
        qc = qiskit.qasm2.loads(to_qasm(spec, row, w))
        qc.save_density_matrix()
        circuits.append(qc)
    compiled = qiskit.transpile(circuits, simulator, optimization_level=0)
    start = time.perf_counter()
    simulator.run(compiled).result()
    return len(circuits) / (time.perf_counter() - start)


def pennylane(spec: CircuitSpec, phi: torch.Tensor, w: torch.Tensor) -> float:
    import pennylane as qml

    dev = qml.device("default.mixed", wires=spec.n_qubits)

    def channels(q: int) -> None:
        qml.DepolarizingChannel(NOISE.depolarizing, wires=q)
        qml.AmplitudeDamping(NOISE.amplitude_damping, wires=q)
        qml.PhaseDamping(NOISE.phase_damping, wires=q)

    @qml.qnode(dev)
    def expval(angles: list[float]) -> float:
        for q in range(spec.n_qubits):
            qml.RY(angles[q], wires=q)
            channels(q)
        for layer in range(spec.n_layers):
            for q in range(spec.n_qubits):
                for axis, gate in enumerate((qml.RX, qml.RY, qml.RZ)):
                    gate(float(w[layer, q, axis]), wires=q)
                    channels(q)
            for c, t in spec.cnot_pairs:
                qml.CNOT(wires=[c, t])
                channels(c)
                channels(t)
        return qml.expval(qml.PauliZ(spec.readout))

    start = time.perf_counter()
    for row in phi:
        expval(row[0].tolist())
    return phi.shape[0] / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--reference", type=int, default=512, help="circuits the references run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    spec = CircuitSpec()
    g = torch.Generator().manual_seed(0)
    phi = (torch.rand(args.batch, 1, 3, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    w = (torch.rand(*spec.weight_shape, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    rate = ours(spec, phi, w)
    print("| engine | circuits/s | lqrl's ratio |")
    print("|---|---:|---:|")
    print(f"| lqrl density matrix (batch {args.batch}, one call) | {rate:,.0f} | 1x |")
    for name, run in (("Qiskit Aer density_matrix", aer), ("PennyLane default.mixed", pennylane)):
        theirs = run(spec, phi[: args.reference], w)
        print(f"| {name} ({args.reference} circuits) | {theirs:,.0f} | {rate / theirs:.0f}x |")


if __name__ == "__main__":
    main()
