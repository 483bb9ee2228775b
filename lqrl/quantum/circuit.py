"""The paper's variational circuit (section III-E) as pure functions of its angles.

Structure: an encoding block (one rotation per qubit, angle phi_i), then `n_layers` layers, each
R_x, R_y, R_z on every qubit followed by an entangler, then <Z> on the readout wire. With data
re-uploading the encoding block is repeated before every layer.

Angles enter as two tensors that broadcast against each other:
- encoding angles `phi` of shape [*b, R, n]: R = n_layers with re-uploading, else 1;
- trainable weights `w` of shape [*b', n_layers, n, 3]: (x, y, z) rotation angles per qubit.
The output <Z> has shape broadcast(b, b'). Rows of either batch are independent circuits, which is
what lets parameter-shift and finite differences evaluate every shifted circuit in one call.

Two evaluators compute the same number: `expval_gates` runs the statevector gate by gate (the
reference, valid for everything); `expval_fused` uses that the trainable block does not depend
on the input without re-uploading: <Z> = psi(phi)^H M psi(phi), M = U^H Z U, with psi(phi) the
product encoding state and U the trainable block's 2^n x 2^n unitary, built once per call.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from lqrl.quantum import gates
from lqrl.quantum import statevector as sv

ENTANGLERS = ("ring", "linear", "none")
ENCODINGS = ("rx", "ry")


@dataclass(frozen=True)
class CircuitSpec:
    """The circuit's structure; angles are passed separately.

    Attributes:
        n_qubits: register size, >= 1.
        n_layers: trainable layers, >= 1.
        entangler: "ring" (CNOT i -> i+1 mod n; for two qubits one CNOT 0 -> 1), "linear"
            (CNOT i -> i+1, no wrap) or "none".
        readout: wire whose <Z> is the output.
        encoding: rotation that loads phi_i onto qubit i, "ry" (the paper's) or "rx".
        reupload: repeat the encoding before every layer.
    """

    n_qubits: int = 3
    n_layers: int = 2
    entangler: str = "ring"
    readout: int = 0
    encoding: str = "ry"
    reupload: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.n_qubits, int) or self.n_qubits < 1:
            raise ValueError(f"n_qubits must be an integer >= 1, got {self.n_qubits!r}")
        if not isinstance(self.n_layers, int) or self.n_layers < 1:
            raise ValueError(f"n_layers must be an integer >= 1, got {self.n_layers!r}")
        if self.entangler not in ENTANGLERS:
            raise ValueError(f"entangler must be one of {ENTANGLERS}, got {self.entangler!r}")
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {self.encoding!r}")
        if not isinstance(self.readout, int) or not 0 <= self.readout < self.n_qubits:
            raise ValueError(
                f"readout wire {self.readout!r} is out of range for {self.n_qubits} qubits "
                f"(0..{self.n_qubits - 1})"
            )

    @property
    def encoding_repeats(self) -> int:
        """R, the number of encoding blocks."""
        return self.n_layers if self.reupload else 1

    @property
    def weight_shape(self) -> tuple[int, int, int]:
        return (self.n_layers, self.n_qubits, 3)

    @cached_property
    def cnot_pairs(self) -> tuple[tuple[int, int], ...]:
        """(control, target) of each entangling CNOT, in order of application."""
        n = self.n_qubits
        if self.entangler == "none" or n == 1:
            return ()
        if self.entangler == "linear" or n == 2:
            return tuple((i, i + 1) for i in range(n - 1))
        return tuple((i, (i + 1) % n) for i in range(n))

    @cached_property
    def entangler_permutation(self) -> tuple[int, ...]:
        """The entangler as a basis permutation: (E psi)[i] = psi[perm[i]] on flattened indices."""
        n = self.n_qubits
        perm = list(range(2**n))
        # Composing from the last CNOT inwards: E = C_k ... C_1, and each C is its own inverse.
        for control, target in reversed(self.cnot_pairs):
            c_bit, t_bit = 1 << (n - 1 - control), 1 << (n - 1 - target)
            perm = [p ^ t_bit if p & c_bit else p for p in perm]
        return tuple(perm)

    @cached_property
    def readout_signs(self) -> tuple[int, ...]:
        """The diagonal of Z on the readout wire over the flattened basis: +1 or -1."""
        shift = self.n_qubits - 1 - self.readout
        return tuple(1 - 2 * ((i >> shift) & 1) for i in range(2**self.n_qubits))

    def check_angles(self, phi: Tensor, weights: Tensor) -> None:
        """Raise ValueError unless phi is [*b, R, n] and weights [*b', n_layers, n, 3]."""
        r, n = self.encoding_repeats, self.n_qubits
        if phi.dim() < 2 or tuple(phi.shape[-2:]) != (r, n):
            raise ValueError(
                f"encoding angles must have shape [*batch, {r}, {n}], got {tuple(phi.shape)}"
            )
        if weights.dim() < 3 or tuple(weights.shape[-3:]) != self.weight_shape:
            raise ValueError(
                f"weights must have shape [*batch, {', '.join(map(str, self.weight_shape))}], "
                f"got {tuple(weights.shape)}"
            )
        try:
            torch.broadcast_shapes(phi.shape[:-2], weights.shape[:-3])
        except RuntimeError:
            raise ValueError(
                f"batch shapes of encoding angles {tuple(phi.shape[:-2])} and weights "
                f"{tuple(weights.shape[:-3])} do not broadcast"
            ) from None


def run_gates(spec: CircuitSpec, phi: Tensor, weights: Tensor) -> Tensor:
    """The final statevector [*broadcast(b, b'), 2, ..., 2], applied gate by gate."""
    spec.check_angles(phi, weights)
    n = spec.n_qubits
    encode = sv.APPLY_ROTATION[spec.encoding]
    state = sv.zero_state(n, dtype=gates.complex_dtype(weights.dtype), device=weights.device)
    for layer in range(spec.n_layers):
        if layer < spec.encoding_repeats:
            for q in range(n):
                state = encode(state, phi[..., layer, q], q, n)
        for q in range(n):
            state = sv.apply_rx(state, weights[..., layer, q, 0], q, n)
            state = sv.apply_ry(state, weights[..., layer, q, 1], q, n)
            state = sv.apply_rz(state, weights[..., layer, q, 2], q, n)
        for control, target in spec.cnot_pairs:
            state = sv.apply_cnot(state, control, target, n)
    return state


def expval_gates(spec: CircuitSpec, phi: Tensor, weights: Tensor) -> Tensor:
    """<Z_readout> gate by gate, shape broadcast(b, b')."""
    return sv.expval_z(run_gates(spec, phi, weights), spec.readout, spec.n_qubits)


def _kron_wires(factors: Tensor) -> Tensor:
    """Kronecker product over the wire axis: [*b, n, r, c] -> [*b, r^n, c^n], wire 0 leading."""
    out = factors[..., 0, :, :]
    for q in range(1, factors.shape[-3]):
        f = factors[..., q, :, :]
        out = out[..., :, None, :, None] * f[..., None, :, None, :]
        out = out.reshape(*out.shape[:-4], out.shape[-4] * f.shape[-2], out.shape[-2] * f.shape[-1])
    return out


def layer_rotations(weights: Tensor) -> Tensor:
    """R_z(w_z) R_y(w_y) R_x(w_x) for every (layer, qubit), [*b', L, n, 2, 2].

    Written out in closed form: the product is in SU(2), [[a, b], [-b*, a*]], and one set of
    element-wise ops over all gates is much cheaper than three 2x2 matmuls per gate.
    """
    c, s = torch.cos(weights / 2), torch.sin(weights / 2)
    cx, cy, cz = c.unbind(-1)
    sx, sy, sz = s.unbind(-1)
    cycx, sysx, sycx, cysx = cy * cx, sy * sx, sy * cx, cy * sx
    a_re, a_im = cz * cycx + sz * sysx, cz * sysx - sz * cycx
    b_re, b_im = -(cz * sycx + sz * cysx), sz * sycx - cz * cysx
    real = torch.stack((a_re, b_re, -b_re, a_re), -1)
    imag = torch.stack((a_im, b_im, b_im, -a_im), -1)
    return torch.complex(real, imag).reshape(*weights.shape[:-1], 2, 2)


def trainable_unitary(spec: CircuitSpec, weights: Tensor) -> Tensor:
    """U of the trainable layers (no encoding), [*b', 2^n, 2^n]. Valid without re-uploading."""
    layers = _kron_wires(layer_rotations(weights))
    perm = torch.tensor(spec.entangler_permutation, device=weights.device)
    layers = layers.index_select(-2, perm)
    unitary = layers[..., 0, :, :]
    for layer in range(1, spec.n_layers):
        unitary = layers[..., layer, :, :] @ unitary
    return unitary


def fused_observable(spec: CircuitSpec, weights: Tensor) -> Tensor:
    """M = U^H Z_readout U, Hermitian [*b', 2^n, 2^n]: <Z> = psi^H M psi for any input state psi."""
    unitary = trainable_unitary(spec, weights)
    z = torch.tensor(spec.readout_signs, dtype=weights.dtype, device=weights.device)
    return unitary.mH @ (z[:, None] * unitary)


def encoding_state(spec: CircuitSpec, phi: Tensor) -> Tensor:
    """The product state of the encoding block on |0...0>, flattened [*b, 2^n].

    Real for the R_y encoding (amplitudes cos(phi/2), sin(phi/2)); complex for R_x.
    """
    return product_state(spec, phi[..., 0, :] / 2)


def product_state(spec: CircuitSpec, half: Tensor) -> Tensor:
    """The encoding state (`encoding_state`) of the half angles h = phi / 2 [*b, n] (rad),
    [*b, 2^n]."""
    n = spec.n_qubits
    amplitudes = product_amplitudes(spec, half.reshape(-1, n).T.contiguous())
    return amplitudes.T.contiguous().reshape(*half.shape[:-1], 2**n)


def product_amplitudes(spec: CircuitSpec, half: Tensor) -> Tensor:
    """The encoding state of half angles [*k, n, B] laid out basis-major, [*k, 2^n, B]: each
    basis state's amplitudes over the batch, innermost, so that every product below runs over
    contiguous batch vectors (where [B, n, 2] would multiply 2 x 2 blocks)."""
    c, s = torch.cos(half), torch.sin(half)
    if spec.encoding == "rx":
        cdt = gates.complex_dtype(half.dtype)
        c, s = c.to(cdt), -1j * s.to(cdt)
    factors = torch.stack((c, s), -2).unbind(-3)
    psi = factors[0]
    for factor in factors[1:]:
        psi = (psi.unsqueeze(-2) * factor.unsqueeze(-3)).flatten(-3, -2)
    return psi


def expval_fused(spec: CircuitSpec, phi: Tensor, weights: Tensor) -> Tensor:
    """<Z_readout> = psi(phi)^H M psi(phi), shape broadcast(b, b'). Needs reupload=False."""
    if spec.reupload:
        raise ValueError(
            "the fused evaluator needs reupload=False (the trainable block must not "
            "depend on the input)"
        )
    spec.check_angles(phi, weights)
    observable = fused_observable(spec, weights)
    psi = encoding_state(spec, phi)
    if not psi.is_complex():
        # psi real and M Hermitian: psi^T M psi = psi^T Re(M) psi, all in real arithmetic.
        observable = observable.real
    if weights.dim() == 3:
        return quadratic_form(psi, observable)
    # Row-batched observables (shifted circuits): einsum contracts without expanding psi.
    return torch.einsum("...i,...ij,...j->...", psi.conj(), observable, psi).real


def encoding_slope(spec: CircuitSpec, psi: Tensor, m_psi: Tensor) -> Tensor:
    """d(psi^T M psi)/dh_i [*k, n, B] for the real product state psi [*k, 2^n, B] of the half
    angles h, basis-major (`product_amplitudes`), and M psi [*k, 2^n, B] (M real symmetric,
    as Re of the fused observable is). d/dh_i (cos h_i, sin h_i) = (-sin h_i, cos h_i), so
    d psi/dh_i pairs each basis state whose bit i is 0 with its partner whose bit i is 1: the
    derivative is 2 sum over pairs of ((M psi)_1 psi_0 - (M psi)_0 psi_1)."""
    n = spec.n_qubits
    slopes = []
    for i in range(n):
        shape = (*psi.shape[:-2], 2**i, 2, 2 ** (n - 1 - i), psi.shape[-1])
        pairs, m_pairs = psi.reshape(shape), m_psi.reshape(shape)
        term = (
            m_pairs[..., 1, :, :] * pairs[..., 0, :, :]
            - m_pairs[..., 0, :, :] * pairs[..., 1, :, :]
        )
        slopes.append(2 * term.sum((-3, -2)))
    return torch.stack(slopes, -2)


def quadratic_form(psi: Tensor, observable: Tensor) -> Tensor:
    """psi^H M psi for states psi [*k, B, 2^n] and one observable M [*k, 2^n, 2^n] per leading
    index (real M for real psi: `expval_fused`), as one (batched) matmul; [*k, B]."""
    return _contract(psi, psi @ observable.mT)


def _contract(psi: Tensor, m_psi: Tensor) -> Tensor:
    """psi^H (M psi) from psi and M psi, [*k, B]."""
    return (psi.conj() * m_psi).real.sum(-1) if psi.is_complex() else (psi * m_psi).sum(-1)


FOURIER_BASIS = ("1", "cos", "sin")
"""The per-qubit functions of `fourier_coefficients`, in index order."""


def fourier_coefficients(spec: CircuitSpec, weights: Tensor) -> Tensor:
    """The circuit's closed form in its encoding angles: real T [3, ..., 3] (one axis per qubit)
    with <Z>(phi) = sum_k T[k] prod_i f_{k_i}(phi_i), f = (1, cos, sin) (`FOURIER_BASIS`).

    Valid for the R_y encoding without re-uploading: R_y(phi)|0> = (cos phi/2, sin phi/2) is
    real, and its projector is (I + cos(phi) Z + sin(phi) X) / 2, so the product encoding
    state's projector is the tensor product of these and <Z> = tr(M psi psi^T) with M = U^H Z U
    (`fused_observable`) gives T[k] = tr(M sigma_k) / 2^n, sigma_k = sigma_{k_0} x ... with
    sigma = (I, Z, X). A trigonometric polynomial of 3^n terms, first-order in each angle: what
    a bound over a box of angles works on (`lqrl.verify`).
    """
    if spec.encoding != "ry" or spec.reupload:
        raise ValueError(
            "the Fourier closed form needs the R_y encoding without re-uploading, got "
            f"encoding={spec.encoding!r}, reupload={spec.reupload}"
        )
    if weights.dim() != 3:
        raise ValueError(
            f"weights must have shape {list(spec.weight_shape)}, got {list(weights.shape)}"
        )
    observable = fused_observable(spec, weights).real
    pauli = [[[1, 0], [0, 1]], [[1, 0], [0, -1]], [[0, 1], [1, 0]]]
    basis = torch.tensor(pauli, dtype=observable.dtype, device=observable.device)
    n = spec.n_qubits
    # tr(M (s_0 x ... x s_{n-1})) with M's indices split per wire (wire 0 leading).
    m = observable.reshape((2,) * (2 * n))
    letters = "abcdefghijklmnopqrstuvwxyz"
    rows, cols, ks = letters[:n], letters[n : 2 * n], "ABCDEFGHIJKL"[:n]
    factors = ",".join(f"{ks[i]}{cols[i]}{rows[i]}" for i in range(n))
    return torch.einsum(f"{rows}{cols},{factors}->{ks}", m, *([basis] * n)) / 2**n
