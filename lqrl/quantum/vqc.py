"""The paper's variational quantum circuit as an nn.Module (section III-E)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import StrEnum
from functools import partial

import torch
from torch import Tensor, nn

from lqrl.quantum import circuit, gradients, qasm
from lqrl.quantum import noise as noisy
from lqrl.quantum import shots as sampling
from lqrl.quantum import statevector as sv
from lqrl.quantum.gates import complex_dtype, real_dtype
from lqrl.quantum.gradients import Evaluator


class DiffMethod(StrEnum):
    """How the circuit's <Z> is differentiated when autograd asks for its gradient.

    The trainer's `--grad autograd` and `--grad param-shift` (`lqrl.config.GradMethod`) are these
    two names; `finite-diff` differentiates the circuit alone by central differences of its
    angles, which is not the trainer's `fd` (black-box differences of the whole objective).
    """

    AUTOGRAD = "autograd"
    """Backpropagation through the simulated statevector."""
    PARAM_SHIFT = "param-shift"
    """The exact +-pi/2 shift rule: only expectation values of shifted circuits, as on hardware."""
    FINITE_DIFF = "finite-diff"
    """Central differences of every angle, step `fd_step`."""


DIFF_METHODS = tuple(DiffMethod)
# The dense fused observable costs 4^n per input against roughly (gates x 2^n) gate by gate.
FUSE_MAX_QUBITS = 5


class VQC(nn.Module):
    """Tanh angle encoding, `n_layers` of R_x R_y R_z on every qubit plus an entangler, <Z>.

    The encoding angle of input x_i is phi_i = encoding_scale * tanh(x_i / input_scale_i) (rad),
    loaded by an R_y (or R_x) rotation on qubit i. Weights have shape [n_layers, n_qubits, 3]:
    the (x, y, z) rotation angles of each qubit in each layer, in rad. The output is
    <Z_readout> in [-1, 1] (eq. 14) for each input row.

    Args:
        n_qubits, n_layers, entangler, readout, encoding, reupload: see `CircuitSpec`.
        input_scale: scale of each input (a float for all, or one per qubit), in the inputs' units.
        encoding_scale: the tanh's amplitude a, in rad (pi by default: phi spans (-pi, pi)).
        diff_method: a `DiffMethod`: "autograd" (backpropagation through the simulation),
            "param-shift" (exact shift rule, what hardware allows) or "finite-diff" (central
            differences).
        fuse: evaluate with the fused observable psi^H (U^H Z U) psi (True), gate by gate
            (False), or choose (None: fused when there is no re-uploading and at most
            `FUSE_MAX_QUBITS` qubits). Both give the same numbers.
        fd_step: finite-difference step in rad; None picks 1e-2 in single precision and 1e-6
            in double.
        dtype: precision, complex64 (default) or complex128 (float32/float64 name the same).
            Inputs are cast to it; `.double()` on the module switches to complex128.
        device: where parameters live.
        generator: seeds the initial weights, uniform in [-pi, pi).
        noise: a `lqrl.quantum.noise.NoiseModel`: forward evaluates the density matrix with its
            channels after every gate (None, or all strengths 0: the exact statevector paths).
        shots: estimate every <Z> forward returns from this many measurements (`shots` module;
            None: the exact expectation). Under "param-shift" and "finite-diff" each shifted
            circuit gets its own `shots`, as on a device; "autograd" cannot differentiate a
            sampled value and is refused where a gradient is asked for.
        shot_generator: draws the shots (None: torch's global generator).
    """

    def __init__(
        self,
        n_qubits: int = 3,
        n_layers: int = 2,
        *,
        entangler: str = "ring",
        readout: int = 0,
        encoding: str = "ry",
        reupload: bool = False,
        input_scale: float | Sequence[float] = 1.0,
        encoding_scale: float = math.pi,
        diff_method: str = DiffMethod.AUTOGRAD,
        fuse: bool | None = None,
        fd_step: float | None = None,
        dtype: torch.dtype = torch.complex64,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
        noise: noisy.NoiseModel | None = None,
        shots: int | None = None,
        shot_generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.spec = circuit.CircuitSpec(n_qubits, n_layers, entangler, readout, encoding, reupload)
        if diff_method not in DIFF_METHODS:
            allowed = ", ".join(DIFF_METHODS)
            raise ValueError(f"diff_method must be one of {allowed}, got {diff_method!r}")
        if fuse and reupload:
            raise ValueError(
                "fuse=True needs reupload=False: re-uploading makes the trainable "
                "block depend on the input"
            )
        if fd_step is not None and not fd_step > 0:
            raise ValueError(f"fd_step must be > 0, got {fd_step!r}")
        real = real_dtype(dtype)
        scale = torch.as_tensor(input_scale, dtype=real).expand(n_qubits).clone()
        if scale.shape != (n_qubits,) or not bool((scale > 0).all()):
            raise ValueError(
                f"input_scale must be > 0, one value or {n_qubits}, got {input_scale!r}"
            )
        self.diff_method = DiffMethod(diff_method)
        self.noise = None if noise is None or noise.noiseless else noise
        self.shots = None if shots is None else sampling.Shots(shots, shot_generator)
        self.aer: Evaluator | None = None
        self.fuse = fuse
        self.fd_step = fd_step
        self.encoding_scale = float(encoding_scale)
        self.register_buffer("input_scale", scale.to(device))
        weights = torch.empty(self.spec.weight_shape, dtype=real)
        nn.init.uniform_(weights, -math.pi, math.pi, generator=generator)
        self.weights = nn.Parameter(weights.to(device))

    @property
    def n_qubits(self) -> int:
        return self.spec.n_qubits

    @property
    def sampled(self) -> bool:
        """Whether forward returns estimates from shots (`shots` or `aer`), not <Z> itself."""
        return self.shots is not None or self.aer is not None

    @property
    def uses_fused(self) -> bool:
        """Whether forward evaluates with the fused observable."""
        if self.fuse is not None:
            return self.fuse
        return (
            self.noise is None and not self.spec.reupload and self.spec.n_qubits <= FUSE_MAX_QUBITS
        )

    def encode(self, x: Tensor) -> Tensor:
        """Encoding angles [*b, R, n] (rad) of inputs x [*b, n]."""
        if x.dim() < 1 or x.shape[-1] != self.n_qubits:
            raise ValueError(
                f"input must have shape [*batch, {self.n_qubits}] (one value per qubit), "
                f"got {tuple(x.shape)}"
            )
        phi = self.encoding_scale * torch.tanh(x.to(self.weights.dtype) / self.input_scale)
        return phi.unsqueeze(-2).expand(*phi.shape[:-1], self.spec.encoding_repeats, self.n_qubits)

    def forward(self, x: Tensor) -> Tensor:
        """<Z_readout> [*b] for inputs x [*b, n], differentiable by `diff_method`; with `aer`
        (an evaluator such as `lqrl.quantum.aer.AerBackend`) that backend's estimates, not
        differentiable."""
        phi = self.encode(x)
        if self.aer is not None:
            if torch.is_grad_enabled() and (phi.requires_grad or self.weights.requires_grad):
                raise ValueError("the aer backend runs circuits forward only; use no_grad")
            return self.aer(phi.detach(), self.weights.detach())
        if self.noise is not None:
            evaluate = partial(noisy.expval_noisy, self.spec, noise=self.noise)
        else:
            evaluate = partial(
                circuit.expval_fused if self.uses_fused else circuit.expval_gates, self.spec
            )
        if self.shots is not None:
            evaluate = self.shots.wrap(evaluate)
            if self.diff_method == DiffMethod.AUTOGRAD and torch.is_grad_enabled():
                if phi.requires_grad or self.weights.requires_grad:
                    raise ValueError(
                        "shots: autograd cannot differentiate a sampled <Z>; use "
                        "diff_method param-shift or finite-diff, or evaluate under no_grad"
                    )
        if self.diff_method == DiffMethod.AUTOGRAD:
            return evaluate(phi, self.weights)
        if self.diff_method == DiffMethod.PARAM_SHIFT:
            return gradients.parameter_shift(evaluate, phi, self.weights)
        step = self.fd_step
        if step is None:
            step = 1e-2 if self.weights.dtype == torch.float32 else 1e-6
        return gradients.finite_diff(evaluate, phi, self.weights, step)

    def state(self, x: Tensor) -> Tensor:
        """The final statevector [*b, 2, ..., 2] for inputs x [*b, n] (gate by gate)."""
        return circuit.run_gates(self.spec, self.encode(x), self.weights)

    def probabilities(self, x: Tensor, wires: list[int] | None = None) -> Tensor:
        """Basis-state probabilities [*b, 2^k] of `wires` (all by default)."""
        return sv.probabilities(self.state(x), self.n_qubits, wires)

    def sample(self, x: Tensor, shots: int, generator: torch.Generator | None = None) -> Tensor:
        """A finite-shot estimate of the exact circuit's <Z_readout> [*b], as a device would
        return it (`shots` fixed at construction applies to forward instead)."""
        return sv.sample_expval_z(self.state(x), self.spec.readout, self.n_qubits, shots, generator)

    def to_qasm(self, x: Tensor, measure: bool = False) -> str:
        """OpenQASM 2.0 of the circuit bound to one input x [n]."""
        if x.dim() != 1:
            raise ValueError(
                f"to_qasm binds one input of shape [{self.n_qubits}], got {tuple(x.shape)}"
            )
        return qasm.to_qasm(self.spec, self.encode(x), self.weights, measure)

    @property
    def complex_dtype(self) -> torch.dtype:
        return complex_dtype(self.weights.dtype)

    def extra_repr(self) -> str:
        s = self.spec
        return (
            f"n_qubits={s.n_qubits}, n_layers={s.n_layers}, entangler={s.entangler!r}, "
            f"readout={s.readout}, encoding={s.encoding!r}, reupload={s.reupload}, "
            f"diff_method='{self.diff_method}', fused={self.uses_fused}"
            + ("" if self.noise is None else f", noise={self.noise.text()!r}")
            + ("" if self.shots is None else f", shots={self.shots.shots}")
        )
