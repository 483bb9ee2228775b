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

import itertools
import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import torch
from torch import Tensor

from lqrl.quantum import gates
from lqrl.quantum import statevector as sv
from lqrl.quantum.gradients import Factored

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
    """Kronecker product over the wire axis: [*b, n, r, c] -> [*b, r^n, c^n], wire 0 leading.

    Broadcast by reshapes alone (an index with None is several ops), since a small circuit's
    fused observable costs its number of torch calls."""
    *batch, _, r, c = factors.shape
    wires = factors.unbind(-3)
    out = wires[0]
    for f in wires[1:]:
        rows, cols = out.shape[-2:]
        out = out.reshape(*batch, rows, 1, cols, 1) * f.reshape(*batch, 1, r, 1, c)
        out = out.reshape(*batch, rows * r, cols * c)
    return out


@lru_cache(maxsize=256)
def _constants(spec: CircuitSpec, dtype: torch.dtype, device: torch.device) -> dict[str, Tensor]:
    """The tensors every fused evaluation of `spec` in `dtype` on `device` reads, built once:
    the entangler's row permutation and the readout's signs (a column)."""
    return {
        "perm": torch.tensor(spec.entangler_permutation, device=device),
        "signs": torch.tensor(spec.readout_signs, dtype=dtype, device=device)[:, None],
    }


@lru_cache(maxsize=16)
def _rotation_constants(
    dtype: torch.dtype, device: torch.device
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The half-angle offsets (0, pi/2) that turn one cosine into (cos, sin), and the two
    product indices and signs of each SU(2) entry (`_SU2_INDEX`, `_SU2_SIGN`)."""
    offsets = torch.tensor([0.0, math.pi / 2], dtype=dtype, device=device)
    first, second = (torch.tensor(i, device=device) for i in _SU2_INDEX)
    return offsets, first, second, torch.tensor(_SU2_SIGN, dtype=dtype, device=device)


# The products p = (c_z, s_z) x (c_y, s_y) x (c_x, s_x) of the half angles' cos (0) and sin
# (1), index 4 z + 2 y + x, give the real and imaginary parts of R_z R_y R_x = [[a, b], [-b*, a*]]
# (row-major, re and im of each entry) as sums of two: a = (p0 + p7) + i (p3 - p4),
# b = -(p2 + p5) + i (p6 - p1). Entry o is SIGN[0][o] p[INDEX[0][o]] + SIGN[1][o] p[INDEX[1][o]].
_SU2_INDEX = ((0, 3, 2, 6, 2, 6, 0, 3), (7, 4, 5, 1, 5, 1, 7, 4))
_SU2_SIGN = ((1, 1, -1, 1, 1, 1, 1, -1), (1, -1, -1, -1, 1, -1, 1, 1))


def layer_rotations(weights: Tensor) -> Tensor:
    """R_z(w_z) R_y(w_y) R_x(w_x) for every (layer, qubit), [*b', L, n, 2, 2].

    The product is in SU(2), [[a, b], [-b*, a*]], and each real part of its entries is a sum of
    two products of one cos or sin of each half angle: the eight products as one outer product,
    then two gathers, a few element-wise ops for every gate at once where three 2x2 matmuls per
    gate would be dozens. Element-wise, so a gate's matrix does not depend on how many others
    share the call: a population's rows are their single runs' to the bit.
    """
    offsets, first, second, sign = _rotation_constants(weights.dtype, weights.device)
    cs = torch.cos(weights.unsqueeze(-1) * 0.5 - offsets)  # [..., (x, y, z), (c, s)]
    batch = weights.shape[:-1]
    x, y, z = cs.unbind(-2)
    zy = z.reshape(*batch, 2, 1) * y.reshape(*batch, 1, 2)
    products = (zy.reshape(*batch, 4, 1) * x.reshape(*batch, 1, 2)).reshape(*batch, 8)
    parts = torch.addcmul(
        products.index_select(-1, first) * sign[0], products.index_select(-1, second), sign[1]
    )
    return torch.view_as_complex(parts.reshape(*batch, 2, 2, 2))


def trainable_unitary(spec: CircuitSpec, weights: Tensor) -> Tensor:
    """U of the trainable layers (no encoding), [*b', 2^n, 2^n]. Valid without re-uploading."""
    layers = _kron_wires(layer_rotations(weights))
    layers = layers.index_select(-2, _constants(spec, weights.dtype, weights.device)["perm"])
    unitary = layers[..., 0, :, :]
    for layer in range(1, spec.n_layers):
        unitary = layers[..., layer, :, :] @ unitary
    return unitary


def fused_observable(spec: CircuitSpec, weights: Tensor) -> Tensor:
    """M = U^H Z_readout U, Hermitian [*b', 2^n, 2^n]: <Z> = psi^H M psi for any input state psi."""
    unitary = trainable_unitary(spec, weights)
    z = _constants(spec, unitary.dtype, unitary.device)["signs"]
    return unitary.mH @ (z * unitary)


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


@dataclass(frozen=True)
class Fused(Factored):
    """The fused evaluator of a spec without re-uploading, <Z> = psi(phi)^H M psi(phi), in
    its two factors: `observable` (of the weights alone) and `state` (of the encoding angles
    alone), and their `contract`ion. Parameter-shift and finite differences use the factors
    (`lqrl.quantum.gradients`): a shifted weight changes M only, a shifted angle psi only.

    For the R_y encoding psi is real and only Re(M) enters (psi^T M psi = psi^T Re(M) psi),
    so `observable` returns Re(M) and everything runs in real arithmetic.
    """

    spec: CircuitSpec

    def __post_init__(self) -> None:
        if self.spec.reupload:
            raise ValueError(
                "the fused evaluator needs reupload=False (the trainable block must not "
                "depend on the input)"
            )

    def observable(self, weights: Tensor) -> Tensor:
        """M (Re M for R_y) [*b', 2^n, 2^n] of weights [*b', L, n, 3]."""
        observable = fused_observable(self.spec, weights)
        return observable.real.contiguous() if self.spec.encoding == "ry" else observable

    def state(self, phi: Tensor) -> Tensor:
        """psi [*b, 2^n] of encoding angles [*b, 1, n]."""
        return encoding_state(self.spec, phi)

    def contract(self, observable: Tensor, state: Tensor) -> Tensor:
        """psi^H M psi [*broadcast(b, b')] (`quadratic_form`)."""
        return quadratic_form(state, observable)

    def weighted(self, state: Tensor, grad: Tensor, batch: tuple[int, ...]) -> Tensor:
        """S_ij = sum g conj(psi_i) psi_j over the output rows that share one observable, [*batch,
        2^n, 2^n] for the observables' batch shape `batch` (padded to grad's axes): so that
        sum_o g_o <Z>_o = sum_ij M_ij S_ij for every observable M of that batch."""
        return weighted_outer(state, grad, batch)

    def __call__(self, phi: Tensor, weights: Tensor) -> Tensor:
        self.spec.check_angles(phi, weights)
        return self.contract(self.observable(weights), self.state(phi))


def expval_fused(spec: CircuitSpec, phi: Tensor, weights: Tensor) -> Tensor:
    """<Z_readout> = psi(phi)^H M psi(phi), shape broadcast(b, b'). Needs reupload=False."""
    return Fused(spec)(phi, weights)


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
    """psi^H M psi for states psi [*b, 2^n] and observables M [*b', 2^n, 2^n] (real M for real
    psi: `Fused`), [*broadcast(b, b')]. One observable, or one per leading index with the
    innermost batch axis shared ([*k, 1, D, D] against [*k, B, D]), is one (batched) matmul;
    anything else an einsum."""
    if observable.dim() == 2:
        return _contract(psi, psi @ observable.mT)
    axes = max(psi.dim() - 1, observable.dim() - 2)
    psi = psi.reshape((1,) * (axes + 1 - psi.dim()) + psi.shape)
    observable = observable.reshape((1,) * (axes + 2 - observable.dim()) + observable.shape)
    if observable.shape[-3] == 1:
        return _contract(psi, psi @ observable.squeeze(-3).mT)
    return torch.einsum("...i,...ij,...j->...", psi.conj(), observable, psi).real


def _contract(psi: Tensor, m_psi: Tensor) -> Tensor:
    """psi^H (M psi) from psi and M psi, [*k, B]."""
    return (psi.conj() * m_psi).real.sum(-1) if psi.is_complex() else (psi * m_psi).sum(-1)


def weighted_outer(psi: Tensor, grad: Tensor, batch: tuple[int, ...]) -> Tensor:
    """S = sum over the axes where `batch` is 1 of g conj(psi) psi^T, [*batch, D, D], for
    states psi [*b, D] broadcast against weights g [*o] (batch has len(o) axes): one (batched)
    matmul over the folded axes."""
    shape = grad.shape
    psi = psi.expand(*shape, psi.shape[-1])
    keep = [i for i, size in enumerate(batch) if size != 1]
    fold = [i for i, size in enumerate(batch) if size == 1]
    order = [*keep, *fold]
    kept = math.prod(shape[i] for i in keep)
    psi = psi.permute(*order, len(shape)).reshape(kept, -1, psi.shape[-1])
    g = grad.permute(*order).reshape(kept, -1, 1)
    s = (psi.conj() * g).mT @ psi
    return s.reshape(*batch, *s.shape[-2:])


def harmonic_expval(
    angles: Tensor, frequencies: Tensor, amplitudes: Tensor, phases: Tensor
) -> Tensor:
    """<Z> = sum_j A_j cos(f_j . t + delta_j) [*b] for t [*b, n] (`harmonics` in the variables
    t with phi = a t: the frequencies scaled by a): three torch calls for a batch [B, n], so a
    small batch costs little more than the calls themselves. frequencies [n, K]; amplitudes
    and phases [K], or [k, K] for rows of parameters against t [k, B, n] (`harmonic_rows`
    where a row must give the bits it gives alone)."""
    if amplitudes.dim() == 1:
        flat = angles if angles.dim() == 2 else angles.reshape(-1, angles.shape[-1])
        z = torch.addmm(phases, flat, frequencies).cos_().mv(amplitudes)
        return z if angles.dim() == 2 else z.reshape(angles.shape[:-1])
    waves = torch.baddbmm(phases[:, None, :], angles, frequencies.expand(len(phases), -1, -1))
    return (waves.cos_() @ amplitudes[..., None])[..., 0]


def harmonic_rows(
    angles: Tensor, frequencies: Tensor, amplitudes: Tensor, phases: Tensor
) -> Tensor:
    """`harmonic_expval` with the same calls for rows as for one row (one matrix product over
    every row's states with each row's phases as bias, a sum over each state's own
    harmonics), so that a population's member computes the bits a single run of its seed does
    where the matrix product's kernel treats a row of states alike at both sizes (the training
    batch of 32 in float64; `tests/test_population.py`): a batched product per row, or a
    matrix-vector product for one, would not. One call more than `harmonic_expval`, which
    inference keeps (about 20% at batch 4096, 8 us at batch 1)."""
    flat = angles if angles.dim() == 2 else angles.reshape(-1, angles.shape[-1])
    if amplitudes.dim() == 1:
        z = (torch.addmm(phases, flat, frequencies).cos_() * amplitudes).sum(-1)
        return z if angles.dim() == 2 else z.reshape(angles.shape[:-1])
    rows, width = phases.shape
    bias = phases[:, None, :].expand(rows, flat.shape[0] // rows, width).reshape(-1, width)
    waves = torch.addmm(bias, flat, frequencies).cos_().view(rows, -1, width)
    return (waves * amplitudes[:, None, :]).sum(-1).reshape(angles.shape[:-1])


FOURIER_BASIS = ("1", "cos", "sin")
"""The per-qubit functions of `fourier_coefficients`, in index order."""


def fourier_coefficients(spec: CircuitSpec, weights: Tensor) -> Tensor:
    """The circuit's closed form in its encoding angles: real T [*b', 3, ..., 3] (one axis per
    qubit) with <Z>(phi) = sum_k T[k] prod_i f_{k_i}(phi_i), f = (1, cos, sin) (`FOURIER_BASIS`),
    for weights [*b', L, n, 3].

    Valid without re-uploading. R_y(phi)|0> = (cos phi/2, sin phi/2) has the projector
    (I + cos(phi) Z + sin(phi) X) / 2 (R_x(phi)|0>: (I + cos(phi) Z - sin(phi) Y) / 2), so the
    product encoding state's projector is the tensor product of these and <Z> = tr(M psi psi^H)
    with M = U^H Z U (`fused_observable`) gives T[k] = tr(M sigma_k) / 2^n, sigma_k =
    sigma_{k_0} x ... with sigma = (I, Z, X) (R_x: (I, Z, -Y)). A trigonometric polynomial of
    3^n terms, first-order in each angle: what a bound over a box of angles works on
    (`lqrl.verify`), and what `harmonics` rewrites as a sum of cosines.
    """
    if spec.reupload:
        raise ValueError(
            "the Fourier closed form needs a circuit without re-uploading, got "
            f"encoding={spec.encoding!r}, reupload={spec.reupload}"
        )
    if weights.dim() < 3 or tuple(weights.shape[-3:]) != spec.weight_shape:
        raise ValueError(
            f"weights must have shape [*batch, {', '.join(map(str, spec.weight_shape))}], "
            f"got {list(weights.shape)}"
        )
    observable = fused_observable(spec, weights)
    if spec.encoding == "ry":
        observable = observable.real
        pauli: list = [[[1, 0], [0, 1]], [[1, 0], [0, -1]], [[0, 1], [1, 0]]]
    else:
        pauli = [[[1, 0], [0, 1]], [[1, 0], [0, -1]], [[0, 1j], [-1j, 0]]]
    basis = torch.tensor(pauli, dtype=observable.dtype, device=observable.device)
    n = spec.n_qubits
    # tr(M (s_0 x ... x s_{n-1})) with M's indices split per wire (wire 0 leading).
    m = observable.reshape(*observable.shape[:-2], *((2,) * (2 * n)))
    letters = "abcdefghijklmnopqrstuvwxyz"
    rows, cols, ks = letters[:n], letters[n : 2 * n], "ABCDEFGHIJKL"[:n]
    factors = ",".join(f"{ks[i]}{cols[i]}{rows[i]}" for i in range(n))
    coefficients = torch.einsum(f"...{rows}{cols},{factors}->...{ks}", m, *([basis] * n)) / 2**n
    return coefficients if spec.encoding == "ry" else coefficients.real


@dataclass(frozen=True)
class Harmonics:
    """<Z>(phi) = sum_j amplitudes_j cos(frequencies_j . phi + phases_j) (`harmonics`).

    frequencies [K, n] (each entry -1, 0 or 1), amplitudes and phases [*b', K] (rad)."""

    frequencies: Tensor
    amplitudes: Tensor
    phases: Tensor


@lru_cache(maxsize=32)
def _half_spectrum(n: int) -> tuple[list[int], list[tuple[int, ...]]]:
    """The frequency vectors m in {-1, 0, 1}^n with m = 0 or a first nonzero entry of +1 (one
    of each pair m, -m), and their flat indices in itertools.product order of (-1, 0, 1)."""
    keep, freqs = [], []
    for index, m in enumerate(itertools.product((-1, 0, 1), repeat=n)):
        first = next((v for v in m if v), 1)
        if first > 0:
            keep.append(index)
            freqs.append(m)
    return keep, freqs


def harmonics(spec: CircuitSpec, weights: Tensor) -> Harmonics:
    """The Fourier closed form (`fourier_coefficients`) as (3^n + 1) / 2 cosines of integer
    combinations of the angles: with 1 = e^0, cos = (e^{i phi} + e^{-i phi}) / 2 and sin =
    (e^{i phi} - e^{-i phi}) / 2i on every axis, <Z> = sum_m C_m e^{i m . phi} over m in
    {-1, 0, 1}^n, real, so C_{-m} = conj(C_m) and the pairs add to 2 |C_m| cos(m . phi +
    arg C_m). Evaluating it takes one product of the angles with the frequencies, one cosine
    and one dot product (`harmonic_expval`): the fewest torch calls of any form, and the
    form `lqrl export` writes. For values only (arg has no derivative where C_m = 0)."""
    t = fourier_coefficients(spec, weights)
    cdt = gates.complex_dtype(t.dtype)
    # Rows: 1, cos, sin; columns: e^{-i phi}, 1, e^{i phi}.
    to_exp = torch.tensor([[0, 1, 0], [0.5, 0, 0.5], [0.5j, 0, -0.5j]], dtype=cdt, device=t.device)
    c = t.to(cdt)
    n = spec.n_qubits
    for axis in range(c.dim() - n, c.dim()):
        c = (c.movedim(axis, -1) @ to_exp).movedim(-1, axis)
    keep, freqs = _half_spectrum(n)
    c = c.reshape(*c.shape[: c.dim() - n], 3**n)[..., keep]
    constant = torch.zeros(len(keep), dtype=torch.bool, device=t.device)
    constant[keep.index((3**n - 1) // 2)] = True
    amplitudes = torch.where(constant, c.real, 2 * c.abs())
    phases = torch.where(constant, torch.zeros_like(c.real), c.angle())
    frequencies = torch.tensor(freqs, dtype=t.dtype, device=t.device)
    return Harmonics(frequencies, amplitudes, phases)
