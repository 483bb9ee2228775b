"""The circuit against independent simulators (PennyLane, Qiskit) and against itself."""

import math

import numpy as np
import pytest
import torch

from lqrl.quantum import VQC, CircuitSpec, circuit, gates, to_qasm

F64 = torch.float64


def _draws(n, seed, n_qubits=3, n_layers=2, repeats=1):
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        phi = (torch.rand(repeats, n_qubits, generator=g, dtype=F64) * 2 - 1) * math.pi
        w = (torch.rand(n_layers, n_qubits, 3, generator=g, dtype=F64) * 2 - 1) * math.pi
        yield phi, w


def _pennylane(spec, phi, w):
    qml = pytest.importorskip("pennylane")
    dev = qml.device("default.qubit", wires=spec.n_qubits)
    encode = {"ry": qml.RY, "rx": qml.RX}[spec.encoding]

    def body():
        for layer in range(spec.n_layers):
            if layer < spec.encoding_repeats:
                for q in range(spec.n_qubits):
                    encode(phi[layer, q].item(), wires=q)
            for q in range(spec.n_qubits):
                qml.RX(w[layer, q, 0].item(), wires=q)
                qml.RY(w[layer, q, 1].item(), wires=q)
                qml.RZ(w[layer, q, 2].item(), wires=q)
            for c, t in spec.cnot_pairs:
                qml.CNOT(wires=[c, t])

    @qml.qnode(dev)
    def state():
        body()
        return qml.state()

    @qml.qnode(dev)
    def expval():
        body()
        return qml.expval(qml.PauliZ(spec.readout))

    return np.asarray(state()), float(expval())


@pytest.mark.parametrize(
    "spec",
    [
        CircuitSpec(),
        CircuitSpec(n_qubits=4, n_layers=3, readout=2, encoding="rx", reupload=True),
        CircuitSpec(n_qubits=2, n_layers=1, entangler="linear", readout=1),
    ],
    ids=["paper", "4q-reupload-rx", "2q-linear"],
)
def test_agrees_with_pennylane(spec):
    draws = _draws(
        20,
        seed=spec.n_qubits,
        n_qubits=spec.n_qubits,
        n_layers=spec.n_layers,
        repeats=spec.encoding_repeats,
    )
    for phi, w in draws:
        ref_state, ref_z = _pennylane(spec, phi, w)
        state = circuit.run_gates(spec, phi, w).reshape(-1).numpy()
        np.testing.assert_allclose(state, ref_state, rtol=0, atol=1e-6)
        assert abs(circuit.expval_gates(spec, phi, w).item() - ref_z) < 1e-6
        if not spec.reupload:
            assert abs(circuit.expval_fused(spec, phi, w).item() - ref_z) < 1e-6


def test_exported_qasm_agrees_with_qiskit():
    qiskit = pytest.importorskip("qiskit")
    from qiskit.quantum_info import SparsePauliOp, Statevector

    for spec in (CircuitSpec(), CircuitSpec(n_qubits=4, n_layers=2, reupload=True, readout=3)):
        for phi, w in _draws(5, seed=11, n_qubits=spec.n_qubits, repeats=spec.encoding_repeats):
            text = to_qasm(spec, phi, w)
            qc = qiskit.qasm2.loads(text)
            ref = Statevector(qc)
            ours = circuit.run_gates(spec, phi, w)
            # Qiskit orders qubit 0 as the least significant bit; ours as the most significant.
            flipped = ours.permute(*reversed(range(spec.n_qubits))).reshape(-1).numpy()
            np.testing.assert_allclose(flipped, ref.data, rtol=0, atol=1e-12)
            label = "".join(
                "Z" if q == spec.readout else "I" for q in reversed(range(spec.n_qubits))
            )
            z = ref.expectation_value(SparsePauliOp(label)).real
            assert abs(circuit.expval_gates(spec, phi, w).item() - z) < 1e-12
            assert text.startswith("OPENQASM 2.0;")


def test_vqc_qasm_binds_the_module_encoding():
    qiskit = pytest.importorskip("qiskit")
    from qiskit.quantum_info import Statevector

    model = VQC(
        dtype=torch.complex128,
        input_scale=[2.0, 1.0, 10.0],
        generator=torch.Generator().manual_seed(4),
    )
    x = torch.tensor([0.3, -1.2, 25.0], dtype=F64)
    text = model.to_qasm(x, measure=True)
    assert "measure q[0] -> c[0];" in text
    qc = qiskit.qasm2.loads(model.to_qasm(x))
    ours = model.state(x).permute(2, 1, 0).reshape(-1).detach().numpy()
    np.testing.assert_allclose(ours, Statevector(qc).data, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "spec",
    [
        CircuitSpec(),
        CircuitSpec(n_qubits=1, n_layers=3),
        CircuitSpec(n_qubits=2, n_layers=2, readout=1),
        CircuitSpec(n_qubits=4, n_layers=2, entangler="linear", readout=3, encoding="rx"),
        CircuitSpec(n_qubits=5, n_layers=1, entangler="none", readout=2),
    ],
)
def test_fused_equals_gate_by_gate(spec):
    g = torch.Generator().manual_seed(spec.n_qubits)
    phi = torch.rand(16, 1, spec.n_qubits, generator=g, dtype=F64) * 6 - 3
    w = torch.rand(*spec.weight_shape, generator=g, dtype=F64) * 6 - 3
    torch.testing.assert_close(
        circuit.expval_fused(spec, phi, w), circuit.expval_gates(spec, phi, w), rtol=0, atol=1e-13
    )
    # Row-batched weights (what shifted evaluations use) broadcast against row-batched inputs.
    wb = w + torch.rand(4, 1, *spec.weight_shape, generator=g, dtype=F64)
    torch.testing.assert_close(
        circuit.expval_fused(spec, phi, wb), circuit.expval_gates(spec, phi, wb), rtol=0, atol=1e-13
    )


def test_trainable_unitary_is_unitary():
    spec = CircuitSpec(n_qubits=3, n_layers=4)
    w = torch.rand(*spec.weight_shape, generator=torch.Generator().manual_seed(0), dtype=F64) * 6
    u = circuit.trainable_unitary(spec, w)
    torch.testing.assert_close(u @ u.mH, torch.eye(8, dtype=torch.complex128), rtol=0, atol=1e-13)


@pytest.mark.parametrize("fuse", [True, False])
def test_batch_equals_loop(fuse):
    model = VQC(dtype=torch.complex128, fuse=fuse, generator=torch.Generator().manual_seed(2))
    x = torch.randn(7, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    batched = model(x)
    looped = torch.stack([model(row) for row in x])
    torch.testing.assert_close(batched, looped, rtol=0, atol=1e-14)
    x2 = x.reshape(7, 1, 3).expand(7, 2, 3)
    assert model(x2).shape == (7, 2)


def test_vqc_encoding_and_readout_range():
    model = VQC(input_scale=[1.0, 2.0, 4.0], encoding_scale=2.0)
    x = torch.tensor([[1.0, 1.0, 1.0]])
    expected = 2.0 * torch.tanh(torch.tensor([1.0, 0.5, 0.25]))
    torch.testing.assert_close(model.encode(x)[0, 0], expected)
    z = model(torch.randn(1000, 3, generator=torch.Generator().manual_seed(0)) * 5)
    assert bool((z.abs() <= 1 + 1e-6).all())
    assert model.uses_fused and model(x).dtype == torch.float32
    assert not VQC(reupload=True).uses_fused and VQC(n_qubits=6).uses_fused


def test_vqc_double_runs_in_complex128():
    model = VQC().double()
    assert model.complex_dtype == torch.complex128
    assert model(torch.zeros(2, 3)).dtype == torch.float64


def test_shot_estimate_is_unbiased_within_four_standard_errors():
    model = VQC(dtype=torch.complex128, generator=torch.Generator().manual_seed(5))
    x = torch.tensor([[0.2, -0.4, 0.9]], dtype=F64).expand(200, 3)
    exact = model(x[:1]).item()
    shots = 1000
    estimates = model.sample(x, shots, generator=torch.Generator().manual_seed(6))
    assert estimates.shape == (200,)
    # Each estimate is a mean of shots +-1 outcomes; the mean of 200 has this standard error.
    se = math.sqrt((1 - exact**2) / shots / 200)
    assert abs(estimates.mean().item() - exact) < 4 * se
    again = model.sample(x, shots, generator=torch.Generator().manual_seed(6))
    assert torch.equal(estimates, again)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_qubits": 0}, "n_qubits must be"),
        ({"n_layers": 0}, "n_layers must be"),
        ({"readout": 3}, "readout wire 3 is out of range"),
        ({"diff_method": "adjoint"}, "diff_method must be one of"),
        ({"entangler": "star"}, "entangler must be one of"),
        ({"encoding": "rz"}, "encoding must be one of"),
        ({"reupload": True, "fuse": True}, "fuse=True needs reupload=False"),
        ({"input_scale": [1.0, 0.0, 1.0]}, "input_scale must be > 0"),
        ({"fd_step": 0.0}, "fd_step must be > 0"),
    ],
)
def test_bad_construction_raises_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VQC(**kwargs)


def test_bad_angles_raise_value_error():
    model = VQC()
    with pytest.raises(ValueError, match=r"input must have shape \[\*batch, 3\]"):
        model(torch.zeros(4, 2))
    spec = CircuitSpec()
    with pytest.raises(ValueError, match="weights must have shape"):
        circuit.expval_gates(spec, torch.zeros(1, 3), torch.zeros(2, 3, 2))
    with pytest.raises(ValueError, match="encoding angles must have shape"):
        circuit.expval_fused(spec, torch.zeros(3), torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="do not broadcast"):
        circuit.expval_gates(spec, torch.zeros(4, 1, 3), torch.zeros(5, 2, 3, 3))
    with pytest.raises(ValueError, match="reupload=False"):
        circuit.expval_fused(CircuitSpec(reupload=True), torch.zeros(2, 3), torch.zeros(2, 3, 3))


def test_twenty_qubits_run_gate_by_gate_without_a_dense_matrix():
    # Without entanglers the register stays a product state, so <Z_19> follows from qubit 19's
    # own 2x2 gates alone: an independent figure for a 2^20-amplitude simulation.
    model = VQC(
        n_qubits=20,
        n_layers=1,
        entangler="none",
        readout=19,
        dtype=torch.complex128,
        generator=torch.Generator().manual_seed(0),
    )
    assert not model.uses_fused
    x = torch.linspace(-1, 1, 20, dtype=F64)[None]
    state = model.state(x)
    assert state.shape == (1, *([2] * 20))
    torch.testing.assert_close(state.abs().square().sum(), torch.tensor(1.0, dtype=F64))
    w = model.weights.detach()[0, 19]
    single = gates.rz(w[2]) @ gates.ry(w[1]) @ gates.rx(w[0]) @ gates.ry(model.encode(x)[0, 0, 19])
    amp = single[:, 0]
    expected = (amp[0].abs() ** 2 - amp[1].abs() ** 2).item()
    assert abs(model(x).item() - expected) < 1e-12


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    cpu = VQC(dtype=torch.complex128, generator=torch.Generator().manual_seed(0))
    gpu = VQC(dtype=torch.complex128, generator=torch.Generator().manual_seed(0)).to("cuda")
    x = torch.randn(32, 3, dtype=F64)
    torch.testing.assert_close(gpu(x.cuda()).cpu(), cpu(x), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "spec",
    [
        CircuitSpec(),
        CircuitSpec(n_qubits=4, n_layers=3, readout=2),
        CircuitSpec(n_qubits=2),
        CircuitSpec(n_qubits=3, n_layers=2, encoding="rx", entangler="linear", readout=1),
    ],
    ids=["paper", "4q", "2q", "3q-rx"],
)
def test_fourier_closed_form_is_the_circuit(spec):
    """<Z>(phi) = sum_k T_k prod_i f_{k_i}(phi_i) at random angles and weights, against the
    gate-by-gate engine and PennyLane."""
    for phi, w in _draws(8, seed=11, n_qubits=spec.n_qubits, n_layers=spec.n_layers):
        t = circuit.fourier_coefficients(spec, w)
        assert t.shape == (3,) * spec.n_qubits
        f = torch.stack((torch.ones_like(phi[0]), torch.cos(phi[0]), torch.sin(phi[0])), -1)
        closed = t
        for q in reversed(range(spec.n_qubits)):
            closed = closed @ f[q]
        assert abs(closed.item() - circuit.expval_gates(spec, phi, w).item()) < 1e-12
        assert abs(closed.item() - _pennylane(spec, phi, w)[1]) < 1e-6


def test_fourier_closed_form_refuses_what_it_cannot_write():
    w = torch.zeros(2, 3, 3, dtype=F64)
    with pytest.raises(ValueError, match="without re-uploading"):
        circuit.fourier_coefficients(CircuitSpec(n_layers=2, reupload=True), w)
    with pytest.raises(ValueError, match="weights must have shape"):
        circuit.fourier_coefficients(CircuitSpec(), w[:1])


@pytest.mark.parametrize(
    "spec",
    [
        CircuitSpec(),
        CircuitSpec(n_qubits=1, n_layers=3),
        CircuitSpec(n_qubits=4, n_layers=2, encoding="rx", entangler="linear", readout=3),
        CircuitSpec(n_qubits=5, n_layers=1, entangler="none", readout=2),
    ],
    ids=["paper", "1q", "4q-rx", "5q-none"],
)
def test_harmonics_are_the_circuit(spec):
    """The closed form as (3^n + 1) / 2 cosines against the gate-by-gate engine, for one set of
    weights and for rows of them, and against PennyLane."""
    g = torch.Generator().manual_seed(20 + spec.n_qubits)
    phi = torch.rand(32, 1, spec.n_qubits, generator=g, dtype=F64) * 8 - 4
    w = torch.rand(3, *spec.weight_shape, generator=g, dtype=F64) * 6 - 3
    form = circuit.harmonics(spec, w)
    assert form.amplitudes.shape == (3, (3**spec.n_qubits + 1) // 2)
    assert set(form.frequencies.unique().tolist()) <= {-1.0, 0.0, 1.0}
    for evaluate in (circuit.harmonic_expval, circuit.harmonic_rows):
        for k in range(3):
            got = evaluate(phi[:, 0], form.frequencies.T, form.amplitudes[k], form.phases[k])
            ref = circuit.expval_gates(spec, phi, w[k])
            torch.testing.assert_close(got, ref, rtol=0, atol=1e-13)
        rows = evaluate(
            phi[:, 0].expand(3, -1, -1), form.frequencies.T, form.amplitudes, form.phases
        )
        torch.testing.assert_close(
            rows, circuit.expval_gates(spec, phi, w[:, None]), rtol=0, atol=1e-13
        )
    assert abs(rows[0, 0].item() - _pennylane(spec, phi[0], w[0])[1]) < 1e-6


def test_the_encoding_slope_is_autograds_derivative_in_the_half_angles() -> None:
    """`encoding_slope` (a rollout's adjoint uses it) against autograd through
    `product_state` and the quadratic form of a random real symmetric M."""
    for n in (1, 2, 3, 4):
        spec = circuit.CircuitSpec(n_qubits=n, n_layers=1)
        gen = torch.Generator().manual_seed(n)
        half = (torch.rand(5, n, dtype=F64, generator=gen) * 6).requires_grad_()
        m = torch.randn(2**n, 2**n, dtype=F64, generator=gen)
        m = m + m.T
        psi = circuit.product_state(spec, half)
        q = circuit.quadratic_form(psi, m)
        (reference,) = torch.autograd.grad(q.sum(), half)
        basis_major = circuit.product_amplitudes(spec, half.detach().T)
        assert torch.equal(basis_major.T, psi.detach())
        mine = circuit.encoding_slope(spec, basis_major, m @ basis_major)
        assert float(reference.abs().max()) > 0.1
        torch.testing.assert_close(mine.T, reference, rtol=0, atol=1e-13)
