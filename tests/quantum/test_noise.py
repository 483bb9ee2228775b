"""The density-matrix evaluator with noise: against the statevector without noise, against
PennyLane's default.mixed and Qiskit Aer's density-matrix simulator with the same channels,
physical limits, gradients under noise, and the noise spec's input checks."""

import math

import numpy as np
import pytest
import torch

from lqrl.quantum import VQC, CircuitSpec, NoiseModel, circuit, expval_noisy, run_density, to_qasm
from lqrl.quantum.noise import expval_density

F64 = torch.float64

SPECS = [
    CircuitSpec(),
    CircuitSpec(n_qubits=4, n_layers=3, readout=2, encoding="rx", reupload=True),
    CircuitSpec(n_qubits=2, n_layers=1, entangler="linear", readout=1),
]
IDS = ["paper", "4q-reupload-rx", "2q-linear"]


def _draws(spec, n, seed):
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        phi = torch.rand(spec.encoding_repeats, spec.n_qubits, generator=g, dtype=F64) * 2 - 1
        w = torch.rand(*spec.weight_shape, generator=g, dtype=F64) * 2 - 1
        strengths = torch.rand(4, generator=g, dtype=F64) * torch.tensor([0.1, 0.1, 0.1, 0.05])
        yield phi * math.pi, w * math.pi, NoiseModel(*strengths.tolist())


@pytest.mark.parametrize("spec", SPECS, ids=IDS)
def test_without_noise_it_is_the_statevector(spec):
    for phi, w, _ in _draws(spec, 5, 1):
        ours = expval_noisy(spec, phi[None], w, NoiseModel())
        torch.testing.assert_close(
            ours, circuit.expval_gates(spec, phi[None], w), rtol=0, atol=1e-12
        )


def _pennylane(spec, phi, w, noise):
    qml = pytest.importorskip("pennylane")
    dev = qml.device("default.mixed", wires=spec.n_qubits)
    encode = {"ry": qml.RY, "rx": qml.RX}[spec.encoding]

    def channels(q):
        qml.DepolarizingChannel(noise.depolarizing, wires=q)
        qml.AmplitudeDamping(noise.amplitude_damping, wires=q)
        qml.PhaseDamping(noise.phase_damping, wires=q)

    @qml.qnode(dev)
    def expval():
        for layer in range(spec.n_layers):
            if layer < spec.encoding_repeats:
                for q in range(spec.n_qubits):
                    encode(phi[layer, q].item(), wires=q)
                    channels(q)
            for q in range(spec.n_qubits):
                for axis, gate in enumerate((qml.RX, qml.RY, qml.RZ)):
                    gate(w[layer, q, axis].item(), wires=q)
                    channels(q)
            for c, t in spec.cnot_pairs:
                qml.CNOT(wires=[c, t])
                channels(c)
                channels(t)
        return qml.expval(qml.PauliZ(spec.readout))

    return float(expval()) * (1 - 2 * noise.readout)


@pytest.mark.parametrize("spec", SPECS, ids=IDS)
def test_agrees_with_pennylane_default_mixed(spec):
    for phi, w, noise in _draws(spec, 4, 2):
        ours = expval_noisy(spec, phi[None], w, noise).item()
        assert abs(ours - _pennylane(spec, phi, w, noise)) < 1e-6


@pytest.mark.parametrize("spec", SPECS, ids=IDS)
def test_agrees_with_qiskit_aer_density_matrix(spec):
    """The exported circuit on AerSimulator(method="density_matrix") with the same channels."""
    qiskit = pytest.importorskip("qiskit")
    aer = pytest.importorskip("qiskit_aer")
    from qiskit.quantum_info import DensityMatrix, SparsePauliOp

    simulator = aer.AerSimulator(method="density_matrix")
    label = "".join("Z" if q == spec.readout else "I" for q in reversed(range(spec.n_qubits)))
    for phi, w, noise in _draws(spec, 3, 3):
        qc = qiskit.qasm2.loads(to_qasm(spec, phi, w))
        qc.save_density_matrix()
        compiled = qiskit.transpile(qc, simulator, optimization_level=0)
        simulator.set_options(noise_model=noise.to_aer())
        rho = simulator.run(compiled).result().data()["density_matrix"]
        z = DensityMatrix(rho).expectation_value(SparsePauliOp(label)).real
        ours = expval_noisy(spec, phi[None], w, noise).item()
        assert abs(ours - (1 - 2 * noise.readout) * z) < 1e-6


@pytest.mark.parametrize("spec", SPECS, ids=IDS)
def test_heisenberg_picture_equals_gate_by_gate(spec):
    """The fused path (the trainable block's noisy map taken once onto Z) against evolving the
    density matrix gate by gate, over a batch of inputs and of shifted weight rows."""
    g = torch.Generator().manual_seed(9)
    phi = torch.rand(6, spec.encoding_repeats, spec.n_qubits, generator=g, dtype=F64) * 6 - 3
    w = torch.rand(3, 1, *spec.weight_shape, generator=g, dtype=F64) * 6 - 3
    noise = NoiseModel(0.04, 0.03, 0.02, 0.01)
    torch.testing.assert_close(
        expval_noisy(spec, phi, w, noise), expval_density(spec, phi, w, noise), rtol=0, atol=1e-12
    )


def test_density_matrix_is_a_state():
    spec = CircuitSpec()
    for phi, w, noise in _draws(spec, 3, 4):
        rho = run_density(spec, phi[None], w, noise).reshape(8, 8)
        torch.testing.assert_close(rho, rho.mH, rtol=0, atol=1e-12)
        assert abs(torch.trace(rho).real.item() - 1) < 1e-12
        assert float(torch.linalg.eigvalsh(rho).min()) > -1e-12


def test_physical_limits():
    spec = CircuitSpec()
    phi, w, _ = next(_draws(spec, 1, 5))
    # p = 3/4 leaves the maximally mixed state after every gate; readout 1/2 says nothing.
    for noise in (NoiseModel(depolarizing=0.75), NoiseModel(readout=0.5)):
        assert abs(expval_noisy(spec, phi[None], w, noise).item()) < 1e-12
    # A readout that always flips negates <Z>.
    exact = circuit.expval_gates(spec, phi[None], w)
    torch.testing.assert_close(expval_noisy(spec, phi[None], w, NoiseModel(readout=1.0)), -exact)
    # Noise shrinks the readout towards 0 monotonically in the depolarizing strength.
    values = [abs(expval_noisy(spec, phi[None], w, NoiseModel(p)).item()) for p in (0, 0.01, 0.1)]
    assert values[0] > values[1] > values[2]


def test_vqc_gradients_agree_under_noise():
    """The parameter-shift rule holds with fixed channels between the gates: autograd,
    param-shift and finite differences give one gradient through the noisy circuit."""
    noise = NoiseModel(depolarizing=0.02, amplitude_damping=0.03, phase_damping=0.01, readout=0.01)
    x = torch.randn(6, 3, generator=torch.Generator().manual_seed(6), dtype=F64)
    grads = {}
    for method in ("autograd", "param-shift", "finite-diff"):
        model = VQC(
            dtype=torch.complex128,
            diff_method=method,
            noise=noise,
            generator=torch.Generator().manual_seed(7),
        )
        assert not model.uses_fused
        model(x).sum().backward()
        grads[method] = model.weights.grad
    torch.testing.assert_close(grads["param-shift"], grads["autograd"], rtol=0, atol=1e-10)
    torch.testing.assert_close(grads["finite-diff"], grads["autograd"], rtol=0, atol=1e-6)


def test_noiseless_model_keeps_the_exact_paths():
    model = VQC(noise=NoiseModel())
    assert model.noise is None and model.uses_fused


def test_batched_rows_broadcast():
    """Row-batched weights (shifted circuits) against a batch of inputs, as the gradients use."""
    spec = CircuitSpec()
    g = torch.Generator().manual_seed(8)
    phi = torch.rand(5, 1, 3, generator=g, dtype=F64)
    w = torch.rand(4, 1, *spec.weight_shape, generator=g, dtype=F64)
    noise = NoiseModel(depolarizing=0.05)
    out = expval_noisy(spec, phi, w, noise)
    assert out.shape == (4, 5)
    torch.testing.assert_close(out[2, 3], expval_noisy(spec, phi[3:4], w[2, 0], noise)[0])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("depolarizing=1.5", "depolarizing=1.5: expected a probability in [0, 1]"),
        ("readout=-0.1", "readout=-0.1: expected a probability in [0, 1]"),
        ("bitflip=0.1", "CHANNEL one of depolarizing, amplitude_damping, phase_damping, readout"),
        ("depolarizing=a", "P must be a number"),
        ("depolarizing", "expected CHANNEL=P"),
        ("readout=nan", "expected a probability in [0, 1]"),
    ],
)
def test_bad_noise_specs_are_refused(text, message):
    with pytest.raises(ValueError) as err:
        NoiseModel.parse(text)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_noise_spec_round_trips():
    noise = NoiseModel.parse("depolarizing=0.01, amplitude-damping=0.002,readout=0.02")
    assert noise == NoiseModel(0.01, 0.002, 0.0, 0.02)
    assert NoiseModel.parse(noise.text()) == noise
    assert np.isclose(noise.kraus(torch.complex128)[0].shape[0], 4)
