"""Gate matrices against the paper's formulas, and the matrix-free ops against the matrices."""

import math

import pytest
import torch

from lqrl.quantum import gates
from lqrl.quantum import statevector as sv

ANGLES = torch.tensor([0.0, 0.3, -1.7, math.pi, 2.5 * math.pi], dtype=torch.float64)


def _random_state(n, batch=(), seed=0):
    g = torch.Generator().manual_seed(seed)
    re = torch.randn(*batch, 2**n, generator=g, dtype=torch.float64)
    im = torch.randn(*batch, 2**n, generator=g, dtype=torch.float64)
    psi = torch.complex(re, im)
    psi = psi / psi.norm(dim=-1, keepdim=True)
    return psi.reshape(*batch, *([2] * n))


def _embed(matrix, wires, n):
    """Dense 2^n x 2^n operator of a 1- or 2-qubit matrix on `wires`, by explicit basis maps."""
    dim = 2**n
    out = torch.zeros(dim, dim, dtype=matrix.dtype)
    k = len(wires)
    for col in range(dim):
        bits = [(col >> (n - 1 - q)) & 1 for q in range(n)]
        sub_col = sum(bits[w] << (k - 1 - i) for i, w in enumerate(wires))
        for sub_row in range(2**k):
            new = list(bits)
            for i, w in enumerate(wires):
                new[w] = (sub_row >> (k - 1 - i)) & 1
            row = sum(b << (n - 1 - q) for q, b in enumerate(new))
            out[row, col] += matrix[sub_row, sub_col]
    return out


@pytest.mark.parametrize("name", ["rx", "ry", "rz"])
def test_rotations_are_unitary(name):
    m = gates.ROTATIONS[name](ANGLES)
    eye = torch.eye(2, dtype=torch.complex128).expand_as(m)
    torch.testing.assert_close(m @ m.mH, eye, rtol=0, atol=1e-14)


def test_rotations_match_paper_equations():
    for t in ANGLES.tolist():
        c, s = math.cos(t / 2), math.sin(t / 2)
        rx = torch.tensor([[c, -1j * s], [-1j * s, c]], dtype=torch.complex128)
        ry = torch.tensor([[c, -s], [s, c]], dtype=torch.complex128)
        rz = torch.tensor(
            [[complex(math.cos(t / 2), -math.sin(t / 2)), 0], [0, complex(c, s)]],
            dtype=torch.complex128,
        )
        theta = torch.tensor(t, dtype=torch.float64)
        torch.testing.assert_close(gates.rx(theta), rx, rtol=0, atol=1e-15)
        torch.testing.assert_close(gates.ry(theta), ry, rtol=0, atol=1e-15)
        torch.testing.assert_close(gates.rz(theta), rz, rtol=0, atol=1e-15)


def test_rotation_is_exponential_of_its_generator():
    paulis = {
        "rx": torch.tensor([[0, 1], [1, 0]], dtype=torch.complex128),
        "ry": torch.tensor([[0, -1j], [1j, 0]], dtype=torch.complex128),
        "rz": torch.tensor([[1, 0], [0, -1]], dtype=torch.complex128),
    }
    for name, pauli in paulis.items():
        for t in ANGLES.tolist():
            expected = torch.linalg.matrix_exp(-0.5j * t * pauli)
            got = gates.ROTATIONS[name](torch.tensor(t, dtype=torch.float64))
            torch.testing.assert_close(got, expected, rtol=0, atol=1e-13)


def test_ry_pi_flips_zero_to_one():
    state = sv.apply_ry(sv.zero_state(1, dtype=torch.complex128), math.pi, 0, 1)
    torch.testing.assert_close(
        state, torch.tensor([0, 1], dtype=torch.complex128), atol=1e-15, rtol=0
    )


def test_cnot_truth_table():
    for c in (0, 1):
        for t in (0, 1):
            state = torch.zeros(2, 2, dtype=torch.complex128)
            state[c, t] = 1
            out = sv.apply_cnot(state, 0, 1, 2)
            assert out[c, t ^ c] == 1 and out.abs().sum() == 1
    torch.testing.assert_close(
        gates.cnot(torch.complex128), _embed(gates.cnot(torch.complex128), [0, 1], 2)
    )


def test_hadamard_twice_is_identity():
    psi = _random_state(3, (4,))
    for w in range(3):
        torch.testing.assert_close(sv.apply_h(sv.apply_h(psi, w, 3), w, 3), psi, rtol=0, atol=1e-15)
    h = gates.hadamard(torch.complex128)
    torch.testing.assert_close(h @ h, torch.eye(2, dtype=torch.complex128), rtol=0, atol=1e-15)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_matrix_free_ops_equal_dense_matrices(n):
    psi = _random_state(n, (3,), seed=n)
    flat = psi.reshape(3, -1)
    theta = torch.tensor([0.4, -1.1, 2.9], dtype=torch.float64)  # one angle per batch element
    for wire in range(n):
        for name, apply in sv.APPLY_ROTATION.items():
            got = apply(psi, theta, wire, n).reshape(3, -1)
            dense = torch.stack([_embed(gates.ROTATIONS[name](t), [wire], n) for t in theta])
            torch.testing.assert_close(
                got, (dense @ flat.unsqueeze(-1)).squeeze(-1), rtol=0, atol=1e-14
            )
        h = _embed(gates.hadamard(torch.complex128), [wire], n)
        torch.testing.assert_close(
            sv.apply_h(psi, wire, n).reshape(3, -1), flat @ h.T, rtol=0, atol=1e-14
        )
    for control in range(n):
        for target in range(n):
            if control == target:
                continue
            for apply, matrix in ((sv.apply_cnot, gates.cnot), (sv.apply_cz, gates.cz)):
                dense = _embed(matrix(torch.complex128), [control, target], n)
                got = apply(psi, control, target, n).reshape(3, -1)
                torch.testing.assert_close(got, flat @ dense.T, rtol=0, atol=1e-15)


def test_scalar_angle_broadcasts_and_angle_can_grow_the_batch():
    psi = sv.zero_state(2, dtype=torch.complex128)
    theta = torch.tensor([0.0, math.pi], dtype=torch.float64)
    out = sv.apply_rx(psi, theta, 1, 2)
    assert out.shape == (2, 2, 2)
    torch.testing.assert_close(out[1, 0, 1], torch.tensor(-1j, dtype=torch.complex128))


def test_probabilities_and_marginals():
    psi = _random_state(3, (2,), seed=7)
    p = sv.probabilities(psi, 3)
    torch.testing.assert_close(p.sum(-1), torch.ones(2, dtype=torch.float64))
    full = p.reshape(2, 2, 2, 2)
    torch.testing.assert_close(
        sv.probabilities(psi, 3, [2, 0]), full.sum(2).transpose(1, 2).reshape(2, 4)
    )
    torch.testing.assert_close(
        sv.expval_z(psi, 1, 3), full[:, :, 0].sum((1, 2)) - full[:, :, 1].sum((1, 2))
    )


def test_bad_input_raises_value_error_naming_it():
    psi = sv.zero_state(3)
    with pytest.raises(ValueError, match="wire 3 is out of range"):
        sv.apply_rx(psi, 0.1, 3, 3)
    with pytest.raises(ValueError, match="n_qubits must be"):
        sv.zero_state(0)
    with pytest.raises(ValueError, match="angle of shape"):
        sv.apply_ry(sv.zero_state(3, (4,)), torch.zeros(5), 0, 3)
    with pytest.raises(ValueError, match="control and target must differ"):
        sv.apply_cnot(psi, 1, 1, 3)
    with pytest.raises(ValueError, match="not a 3-qubit statevector"):
        sv.apply_h(torch.zeros(4, 4, dtype=torch.complex64), 0, 3)
    with pytest.raises(ValueError, match="shots"):
        sv.sample_expval_z(psi, 0, 3, 0)
