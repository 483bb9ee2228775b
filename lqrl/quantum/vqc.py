"""The paper's variational quantum circuit as an nn.Module (section III-E)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from functools import partial

import torch
from torch import Tensor, nn

from lqrl.quantum import circuit, fusion, gradients, lean, qasm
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
REFERENCE_BATCH = 64
"""The batch `VQC.uses_fused` answers for (a training batch)."""


@dataclass(frozen=True)
class _Inference:
    """What a forward without a gradient reads, computed once for one value of the weights:
    the closed form's frequencies (scaled by the encoding's amplitude a, so that its variable
    is t = tanh(x / scale)), amplitudes and phases (`circuit.harmonic_expval`), and the fused
    observable (Re M for R_y), built on first use."""

    weights: Tensor
    encoding_scale: float
    frequencies: Tensor
    amplitudes: Tensor
    phases: Tensor
    observable: dict[str, Tensor]

    def holds(self, weights: Tensor, encoding_scale: float) -> bool:
        """Whether it was computed for these weights (by value: any update, in place or not,
        invalidates it) and this amplitude."""
        w = self.weights
        return (
            w.dtype == weights.dtype
            and w.device == weights.device
            and w.shape == weights.shape
            and self.encoding_scale == encoding_scale
            and torch.equal(w, weights)
        )


class VQC(nn.Module):
    """Tanh angle encoding, `n_layers` of R_x R_y R_z on every qubit plus an entangler, <Z>.

    The encoding angle of input x_i is phi_i = encoding_scale * tanh(x_i / input_scale_i) (rad),
    loaded by an R_y (or R_x) rotation on qubit i. Weights have shape [n_layers, n_qubits, 3]:
    the (x, y, z) rotation angles of each qubit in each layer, in rad. The output is
    <Z_readout> in [-1, 1] (eq. 14) for each input row. `n_qubits`, `n_layers`, `entangler`,
    `readout`, `encoding` and `reupload` are `CircuitSpec`'s fields.

    Args:
        input_scale: scale of each input (a float for all, or one per qubit), in the inputs' units.
        encoding_scale: the tanh's amplitude a, in rad (pi by default: phi spans (-pi, pi)).
        diff_method: a `DiffMethod`: "autograd" (backpropagation through the simulation),
            "param-shift" (exact shift rule, what hardware allows) or "finite-diff" (central
            differences).
        fuse: evaluate with the fused observable psi^H (U^H Z U) psi or, without a gradient,
            its closed form (True), gate by gate (False), or choose (None: by the measured rule
            of `lqrl.quantum.fusion`, for the call's batch, where there is no re-uploading).
            All give the same numbers. Without a gradient the module's fused observable and
            closed form are kept while its weights do not change (compared by value at every
            call), so inference at a small batch costs a handful of torch calls. Below the
            measured `lqrl.quantum.lean.LEAN_MAX_WORK` (batch 1 without a gradient, up to 31
            with one for the paper's circuit) every path but fuse=False takes the lean closed
            form on the CPU: the value and its exact gradient as one product (autograd and
            param-shift alike).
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
        self._inference: _Inference | None = None
        self._lean: lean.LeanForm | None = None

    @property
    def n_qubits(self) -> int:
        return self.spec.n_qubits

    @property
    def sampled(self) -> bool:
        """Whether forward returns estimates from shots (`shots` or `aer`), not <Z> itself."""
        return self.shots is not None or self.aer is not None

    @property
    def uses_fused(self) -> bool:
        """Whether forward evaluates the exact circuit with the fused observable (or its closed
        form) rather than gate by gate, at a training batch (`REFERENCE_BATCH`) with a
        gradient; False under noise (density matrices)."""
        return self.noise is None and self.evaluator(REFERENCE_BATCH, inference=False) != "gates"

    def evaluator(self, batch: int, inference: bool) -> str:
        """ "gates", "fused" or "closed" (`lqrl.quantum.fusion`) for a call of `batch` inputs;
        `inference`: without a gradient, on the module's own weights. Noise has its own
        evaluators (density matrices) and answers "gates" with re-uploading, else "fused"."""
        if self.spec.reupload or self.fuse is False:
            return "gates"
        if self.noise is not None:
            return "fused"
        if self.fuse:
            return "closed" if inference else "fused"
        s = self.spec
        return fusion.choose(s.n_qubits, s.n_layers, batch, inference)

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
        # The dict, not the attribute: nn.Module's attribute lookup is a measurable share of a
        # batch-1 call (functional_call swaps the same entry).
        weights = self._parameters["weights"]
        graph = torch.is_grad_enabled() and (x.requires_grad or weights.requires_grad)
        if self.aer is None and self.shots is None and self._lean_fits(x, weights, graph):
            form = self._lean_form(weights, graph)
            return lean.lean_expval(x, weights, form, self._buffers["input_scale"])
        if self.aer is not None:
            if graph:
                raise ValueError("the aer backend runs circuits forward only; use no_grad")
            return self.aer(self.encode(x).detach(), weights.detach())
        estimate = None if self.shots is None else self.shots.estimate
        if graph and estimate is not None and self.diff_method == DiffMethod.AUTOGRAD:
            raise ValueError(
                "shots: autograd cannot differentiate a sampled <Z>; use "
                "diff_method param-shift or finite-diff, or evaluate under no_grad"
            )
        batch = x.shape[:-1].numel() if x.dim() else 1
        # Weights with batch axes (rows of theta through functional_call) are not the module's.
        inference = not graph and self.noise is None and weights.dim() == 3
        path = self.evaluator(batch, inference)
        if inference and path != "gates":
            z = self._infer(x, weights, path)
            return z if estimate is None else estimate(z)
        phi = self.encode(x)
        evaluate: Evaluator
        if self.noise is not None:
            evaluate = (
                partial(noisy.expval_noisy, self.spec, noise=self.noise)
                if self.spec.reupload
                else noisy.NoisyFused(self.spec, self.noise)
            )
        elif path == "gates":
            evaluate = partial(circuit.expval_gates, self.spec)
        else:
            evaluate = circuit.Fused(self.spec)
        if self.diff_method == DiffMethod.AUTOGRAD:
            z = evaluate(phi, weights)
            return z if estimate is None else estimate(z)
        if self.diff_method == DiffMethod.PARAM_SHIFT:
            return gradients.parameter_shift(evaluate, phi, weights, estimate)
        step = self.fd_step
        if step is None:
            step = 1e-2 if weights.dtype == torch.float32 else 1e-6
        return gradients.finite_diff(evaluate, phi, weights, step, estimate)

    def _lean_fits(self, x: Tensor, weights: Tensor, graph: bool) -> bool:
        """Whether a call goes to the small-batch closed form (`lqrl.quantum.lean`): the exact
        circuit without re-uploading (not the gate-by-gate reference `fuse=False`), on the CPU,
        one set of weights, differentiated (if at all) by autograd or the shift rule (the same
        exact derivatives), and a batch within `lean.LEAN_MAX_WORK`."""
        s = self.spec
        if (
            self.noise is not None
            or self.fuse is False
            or s.reupload
            or weights.dim() != 3
            or x.dim() < 1
            or x.shape[-1] != s.n_qubits
            or not (x.is_cpu and weights.is_cpu)
            or (graph and self.diff_method == DiffMethod.FINITE_DIFF)
        ):
            return False
        batch = x.shape[0] if x.dim() == 2 else x.shape[:-1].numel()
        return batch <= lean.max_batch(s.n_qubits, s.n_layers, graph and weights.requires_grad)

    def _lean_form(self, weights: Tensor, graph: bool) -> lean.LeanForm:
        """The lean path's G of the current weights, rebuilt when they changed (by value)."""
        gradient = graph and weights.requires_grad
        form = self._lean
        if form is None or not form.holds(weights, self.encoding_scale, gradient):
            form = lean.LeanForm.build(self.spec, weights, self.encoding_scale, gradient)
            self._lean = form
        return form

    def inference(self, weights: Tensor | None = None) -> _Inference:
        """The closed form of the current weights (`_Inference`), recomputed when they changed
        (`weights`: the module's, looked up already)."""
        weights = self.weights if weights is None else weights
        a = self.encoding_scale
        cached = self._inference
        if cached is not None and cached.holds(weights, a):
            return cached
        with torch.no_grad():
            # In double precision: the closed form's coefficients are sums of products of
            # M's entries, kept to float64 round-off before they are rounded once.
            form = circuit.harmonics(self.spec, weights.detach().to(torch.float64))
            cached = _Inference(
                weights=weights.detach().clone(),
                encoding_scale=a,
                frequencies=(a * form.frequencies.T).to(weights.dtype).contiguous(),
                amplitudes=form.amplitudes.to(weights.dtype),
                phases=form.phases.to(weights.dtype),
                observable={},
            )
        self._inference = cached
        return cached

    def _infer(self, x: Tensor, weights: Tensor, path: str) -> Tensor:
        """<Z> without a gradient from the cached closed form or fused observable."""
        if x.dim() < 1 or x.shape[-1] != self.spec.n_qubits:
            self.encode(x)  # its one-line refusal
        cached = self.inference(weights)
        real = cached.weights.dtype
        t = torch.tanh((x if x.dtype == real else x.to(real)) / self.input_scale)
        if path == "closed":
            return circuit.harmonic_expval(t, cached.frequencies, cached.amplitudes, cached.phases)
        fused = circuit.Fused(self.spec)
        if "M" not in cached.observable:
            with torch.no_grad():
                cached.observable["M"] = fused.observable(weights)
        psi = circuit.product_state(self.spec, (0.5 * self.encoding_scale) * t)
        return fused.contract(cached.observable["M"], psi)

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
