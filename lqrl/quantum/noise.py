"""The policy circuit under noise: a batched, differentiable density-matrix evaluator with the
standard single-qubit channels as Kraus maps.

`NoiseModel` names the channels and their strengths; every gate of the circuit (encoding,
trainable rotations, CNOTs) is followed, on each wire it acts on, by the channels in the order

- depolarizing p: rho -> (1 - p) rho + p/3 (X rho X + Y rho Y + Z rho Z) (PennyLane's
  `DepolarizingChannel`; Qiskit's `depolarizing_error` with lambda = 4p/3);
- amplitude damping gamma: K0 = [[1, 0], [0, sqrt(1 - gamma)]], K1 = [[0, sqrt(gamma)], [0, 0]];
- phase damping lambda: K0 = [[1, 0], [0, sqrt(1 - lambda)]], K1 = [[0, 0], [0, sqrt(lambda)]];

and the readout wire is misread with probability q (symmetric), so <Z> is scaled by 1 - 2q.
A CNOT is followed by the single-qubit channels on its control and on its target. The state
is a density matrix [*b, 2, ..., 2 (rows), 2, ..., 2 (columns)] of the circuit's complex dtype;
gates act as U rho U^H and channels as sum_k K rho K^H on one wire, so everything is
differentiable in the angles (autograd, and the parameter-shift rule, which holds with fixed
channels between the gates). Without noise the evaluator reproduces the statevector's <Z>.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import torch
from torch import Tensor

from lqrl.quantum import gates
from lqrl.quantum.circuit import CircuitSpec
from lqrl.quantum.gradients import Factored

__all__ = [
    "CHANNELS",
    "NoiseModel",
    "NoisyFused",
    "encoded_density",
    "expval_density",
    "expval_noisy",
    "noisy_observable",
    "run_density",
]

CHANNELS = ("depolarizing", "amplitude_damping", "phase_damping", "readout")
"""The channels of a `NoiseModel`, in the order they act."""

_LETTERS = "abcdefghijklmnopqrstuvwxyz"


@dataclass(frozen=True)
class NoiseModel:
    """Channel strengths, each a probability in [0, 1] (module docstring)."""

    depolarizing: float = 0.0
    amplitude_damping: float = 0.0
    phase_damping: float = 0.0
    readout: float = 0.0

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"noise {item.name}={value!r}: expected a probability in [0, 1]")
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"noise {item.name}={value!r}: expected a probability in [0, 1]")

    @classmethod
    def parse(cls, text: str) -> NoiseModel:
        """'depolarizing=0.01,readout=0.02' (channels left out are 0)."""
        given: dict[str, float] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            name, sep, value = part.partition("=")
            name = name.strip().replace("-", "_")
            if not sep or name not in CHANNELS:
                raise ValueError(
                    f"noise {part!r}: expected CHANNEL=P with CHANNEL one of {', '.join(CHANNELS)}"
                )
            if name in given:
                raise ValueError(f"noise {name}: given twice; give each channel once")
            try:
                given[name] = float(value)
            except ValueError:
                raise ValueError(f"noise {part!r}: P must be a number in [0, 1]") from None
        return cls(**given)

    @property
    def noiseless(self) -> bool:
        return all(getattr(self, c) == 0.0 for c in CHANNELS)

    def text(self) -> str:
        return ",".join(f"{c}={getattr(self, c):g}" for c in CHANNELS if getattr(self, c))

    def to_aer(self) -> Any:
        """The same noise as a Qiskit Aer `NoiseModel` over the exported circuit's gates (rx,
        ry, rz, cx; `lqrl.quantum.to_qasm`): one composed one-qubit error after every rotation
        and its tensor square after every CNOT. The readout error is left to the caller, as
        the evaluators here scale <Z> by 1 - 2q. Needs qiskit-aer."""
        from qiskit_aer import noise as aer

        one = aer.depolarizing_error(4.0 * self.depolarizing / 3.0, 1)
        one = one.compose(aer.amplitude_damping_error(self.amplitude_damping))
        one = one.compose(aer.phase_damping_error(self.phase_damping))
        model = aer.NoiseModel(basis_gates=["rx", "ry", "rz", "cx"])
        model.add_all_qubit_quantum_error(one, ["rx", "ry", "rz"])
        model.add_all_qubit_quantum_error(one.tensor(one), ["cx"])
        return model

    def kraus(self, dtype: torch.dtype, device: torch.device | None = None) -> list[Tensor]:
        """The gate channels' Kraus sets, in order, each [K, 2, 2] of `dtype` (complex)."""
        out = []
        p, gamma, lam = self.depolarizing, self.amplitude_damping, self.phase_damping

        def stack(mats: list[list[list[complex]]]) -> Tensor:
            return torch.tensor(mats, dtype=dtype, device=device)

        if p:
            a, b = math.sqrt(1.0 - p), math.sqrt(p / 3.0)
            out.append(
                stack(
                    [
                        [[a, 0], [0, a]],
                        [[0, b], [b, 0]],
                        [[0, -1j * b], [1j * b, 0]],
                        [[b, 0], [0, -b]],
                    ]
                )
            )
        if gamma:
            out.append(
                stack([[[1, 0], [0, math.sqrt(1 - gamma)]], [[0, math.sqrt(gamma)], [0, 0]]])
            )
        if lam:
            out.append(stack([[[1, 0], [0, math.sqrt(1 - lam)]], [[0, 0], [0, math.sqrt(lam)]]]))
        return out


def _on_wire(rho: Tensor, op: Tensor, wire: int, n: int, columns: bool) -> Tensor:
    """op [*b, 2, 2] applied to the row (or, conjugated, the column) index of `wire`."""
    rows, cols = _LETTERS[:n], _LETTERS[n : 2 * n]
    index = (cols if columns else rows)[wire]
    before = rows + cols
    after = before.replace(index, "Z")
    return torch.einsum(f"...Z{index},...{before}->...{after}", op.conj() if columns else op, rho)


def _unitary(rho: Tensor, u: Tensor, wire: int, n: int) -> Tensor:
    return _on_wire(_on_wire(rho, u, wire, n, False), u, wire, n, True)


def _channel(rho: Tensor, kraus: list[Tensor], wire: int, n: int) -> Tensor:
    for ops in kraus:
        rho = sum(_unitary(rho, k, wire, n) for k in ops.unbind(0))
    return rho


def _cnot(rho: Tensor, control: int, target: int, n: int) -> Tensor:
    """CNOT rho CNOT: flip the target index where the control index is 1, rows and columns."""
    dims = rho.dim()
    row_c, row_t = dims - 2 * n + control, dims - 2 * n + target
    col_c, col_t = dims - n + control, dims - n + target
    for c_axis, t_axis in ((row_c, row_t), (col_c, col_t)):
        zero, one = rho.unbind(c_axis)
        rho = torch.stack((zero, one.flip(t_axis - 1 if t_axis > c_axis else t_axis)), c_axis)
    return rho


def run_density(spec: CircuitSpec, phi: Tensor, weights: Tensor, noise: NoiseModel) -> Tensor:
    """The circuit's final density matrix [*broadcast(b, b'), 2]*2n under `noise`."""
    spec.check_angles(phi, weights)
    n = spec.n_qubits
    cdt = gates.complex_dtype(weights.dtype)
    kraus = noise.kraus(cdt, weights.device)
    rho = torch.zeros((2,) * (2 * n), dtype=cdt, device=weights.device)
    rho[(0,) * (2 * n)] = 1.0
    encode = {"ry": gates.ry, "rx": gates.rx}[spec.encoding]
    rotations = (gates.rx, gates.ry, gates.rz)

    def gate(rho: Tensor, u: Tensor, wire: int) -> Tensor:
        return _channel(_unitary(rho, u, wire, n), kraus, wire, n)

    for layer in range(spec.n_layers):
        if layer < spec.encoding_repeats:
            for q in range(n):
                rho = gate(rho, encode(phi[..., layer, q]), q)
        for q in range(n):
            for axis, rotation in enumerate(rotations):
                rho = gate(rho, rotation(weights[..., layer, q, axis]), q)
        for control, target in spec.cnot_pairs:
            rho = _cnot(rho, control, target, n)
            rho = _channel(_channel(rho, kraus, control, n), kraus, target, n)
    return rho


def _adjoint(kraus: list[Tensor]) -> list[Tensor]:
    """The Heisenberg picture of the gate channels: O -> sum_k K^H O K, in reverse order."""
    return [ops.mH for ops in reversed(kraus)]


def noisy_observable(spec: CircuitSpec, weights: Tensor, noise: NoiseModel) -> Tensor:
    """E^dagger(Z_readout) of the trainable block with its noise, [*b', 2]*2n (rows, columns):
    the observable whose expectation in the encoded (noisy) state is the noisy <Z>, before the
    readout error. Valid without re-uploading (the block must not depend on the input)."""
    n = spec.n_qubits
    cdt = gates.complex_dtype(weights.dtype)
    adjoint = _adjoint(noise.kraus(cdt, weights.device))
    signs = torch.tensor(spec.readout_signs, dtype=cdt, device=weights.device)
    observable = torch.diag(signs).reshape((2,) * (2 * n))
    rotations = (gates.rx, gates.ry, gates.rz)
    for layer in reversed(range(spec.n_layers)):
        for control, target in reversed(spec.cnot_pairs):
            observable = _channel(_channel(observable, adjoint, target, n), adjoint, control, n)
            observable = _cnot(observable, control, target, n)
        for q in reversed(range(n)):
            for axis in reversed(range(3)):
                observable = _channel(observable, adjoint, q, n)
                u = rotations[axis](weights[..., layer, q, axis])
                observable = _unitary(observable, u.mH, q, n)
    return observable


def encoded_density(spec: CircuitSpec, phi: Tensor, noise: NoiseModel) -> Tensor:
    """The encoding block's state with its noise, [*b, 2^n, 2^n]: a product of one-qubit
    states, each its rotation of |0><0| followed by the channels."""
    n = spec.n_qubits
    cdt = gates.complex_dtype(phi.dtype)
    kraus = noise.kraus(cdt, phi.device)
    encode = {"ry": gates.ry, "rx": gates.rx}[spec.encoding]
    zero = torch.tensor([[1, 0], [0, 0]], dtype=cdt, device=phi.device)
    rho = None
    for q in range(n):
        u = encode(phi[..., 0, q])
        one = u @ zero @ u.mH
        one = _channel(one, kraus, 0, 1)
        if rho is None:
            rho = one
        else:
            pair = rho[..., :, None, :, None] * one[..., None, :, None, :]
            rho = pair.reshape(*pair.shape[:-4], 2 ** (q + 1), 2 ** (q + 1))
    assert rho is not None
    return rho


@dataclass(frozen=True)
class NoisyFused(Factored):
    """The noisy circuit without re-uploading in its two factors (`lqrl.quantum.gradients`):
    the trainable block's noisy map in the Heisenberg picture, scaled by the readout error,
    O(w) = (1 - 2q) E^dagger(Z) (`noisy_observable`), and each input's noisy product encoding
    rho(phi) (`encoded_density`); <Z> = tr(O rho)."""

    spec: CircuitSpec
    noise: NoiseModel

    def observable(self, weights: Tensor) -> Tensor:
        n, dim = self.spec.n_qubits, 2**self.spec.n_qubits
        observable = noisy_observable(self.spec, weights, self.noise)
        observable = observable.reshape(*observable.shape[: observable.dim() - 2 * n], dim, dim)
        return (1.0 - 2.0 * self.noise.readout) * observable

    def state(self, phi: Tensor) -> Tensor:
        return encoded_density(self.spec, phi, self.noise)

    def contract(self, observable: Tensor, state: Tensor) -> Tensor:
        return torch.einsum("...ij,...ji->...", observable, state).real

    def weighted(self, state: Tensor, grad: Tensor, batch: tuple[int, ...]) -> Tensor:
        weighted = grad[..., None, None] * state.mT
        return weighted.sum_to_size(*batch, *state.shape[-2:])


def expval_noisy(spec: CircuitSpec, phi: Tensor, weights: Tensor, noise: NoiseModel) -> Tensor:
    """<Z_readout> under `noise` (module docstring), shape broadcast(b, b'), real.

    Without re-uploading the trainable block's noisy map is the same for every input, so it
    is taken once into the Heisenberg picture (`noisy_observable`) and contracted with each
    input's noisy product encoding (`encoded_density`, `NoisyFused`); with re-uploading the
    density matrix is evolved gate by gate (`run_density`). Both give the same number."""
    if not spec.reupload:
        spec.check_angles(phi, weights)
        return NoisyFused(spec, noise)(phi, weights)
    return expval_density(spec, phi, weights, noise)


def expval_density(spec: CircuitSpec, phi: Tensor, weights: Tensor, noise: NoiseModel) -> Tensor:
    """<Z_readout> by evolving the density matrix gate by gate, for any spec: the reference
    `expval_noisy`'s fused path is checked against."""
    n = spec.n_qubits
    dim = 2**n
    rho = run_density(spec, phi, weights, noise)
    diagonal = torch.diagonal(rho.reshape(*rho.shape[: rho.dim() - 2 * n], dim, dim), 0, -2, -1)
    z = torch.tensor(spec.readout_signs, dtype=diagonal.real.dtype, device=diagonal.device)
    return (1.0 - 2.0 * noise.readout) * (diagonal.real * z).sum(-1)
