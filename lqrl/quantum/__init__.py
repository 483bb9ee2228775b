"""A torch-native statevector engine for small variational circuits.

`VQC` is the policy circuit of the paper as an nn.Module; `circuit` holds the same circuit as
pure functions of its angles; `statevector` the matrix-free gate operations; `gates` the gate
matrices; `gradients` the parameter-shift and finite-difference autograd Functions; `noise` the
density-matrix evaluator with noise channels.
"""

from lqrl.quantum.circuit import (
    FOURIER_BASIS,
    CircuitSpec,
    expval_fused,
    expval_gates,
    fourier_coefficients,
    run_gates,
)
from lqrl.quantum.gates import cnot, cz, hadamard, pauli_z, rx, ry, rz
from lqrl.quantum.gradients import finite_diff, parameter_shift
from lqrl.quantum.noise import CHANNELS, NoiseModel, expval_noisy, run_density
from lqrl.quantum.qasm import to_qasm
from lqrl.quantum.vqc import DIFF_METHODS, VQC, DiffMethod

__all__ = [
    "CHANNELS",
    "DIFF_METHODS",
    "FOURIER_BASIS",
    "VQC",
    "CircuitSpec",
    "DiffMethod",
    "NoiseModel",
    "cnot",
    "cz",
    "expval_fused",
    "expval_gates",
    "expval_noisy",
    "finite_diff",
    "fourier_coefficients",
    "hadamard",
    "parameter_shift",
    "pauli_z",
    "run_density",
    "run_gates",
    "rx",
    "ry",
    "rz",
    "to_qasm",
]
