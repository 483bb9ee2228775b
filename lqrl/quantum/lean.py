"""Small batches in closed form: <Z> and its whole gradient as one product with a basis vector.

Without re-uploading, <Z> is first-order in every encoding angle (`circuit.fourier_coefficients`):

    <Z>(phi) = sum_k T[k] b_k(phi),   b(phi) = (1, cos phi_0, sin phi_0) x ... x (1, cos phi_{n-1},
                                                sin phi_{n-1}),

a real vector of 3^n products. Every derivative of <Z> in a trainable angle w_j is the same kind
of function: by the parameter-shift rule (exact for these gates), d<Z>/dw_j = [<Z>_{w + pi/2 e_j}
- <Z>_{w - pi/2 e_j}] / 2, the difference of two shifted circuits, each with its own
coefficients T. So the rows

    G = [T; D_1; ...; D_P],   D_j = (T_{w + pi/2 e_j} - T_{w - pi/2 e_j}) / 2   [1 + P, 3^n]

give the value and every weight's derivative at once, (<Z>, d<Z>/dw) = G b(phi), and the
encoding angles' derivatives replace one factor (1, cos, sin) of b by (0, -sin, cos). G depends
on the weights alone: built once per value of the weights (in float64, `LeanForm.build`), it
turns a forward with its gradient into a dozen numpy calls on [B, 3^n] arrays, where the
fused path records and walks about forty torch ops. That is what a small batch costs: its calls,
not its arithmetic (a controller runs at batch 1). The numbers are the circuit's, computed in
float64 and rounded once to the module's precision.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from lqrl.quantum import circuit

__all__ = ["LEAN_MAX_QUBITS", "LEAN_MAX_WORK", "LeanForm", "lean_expval", "max_batch"]

LEAN_MAX_WORK = (45, 16384)
"""The largest batch x 3^n x rows (entries of the product G b: 1 row without a gradient, 1 + P
with) the lean path takes, (without, with a gradient): where its Python and numpy arithmetic
stops costing less than the torch calls it saves, measured by `python
benchmarks/bench_quantum.py --lean` (docs/results/circuit-benchmark.md). Without a gradient the
torch closed form is five calls, so the lean path pays only at a handful of inputs (it stopped
paying at 24 to 81 entries for 1 to 4 qubits: the median); with one, the fused path records and
walks forty, and the lean path paid up to 5376 to 431568 entries (1 to 6 qubits; 29952 and up
from 2 qubits): the largest power of two below those."""

LEAN_MAX_QUBITS = 6
"""The largest register the lean path takes (3^n basis functions per input)."""


def max_batch(n_qubits: int, n_layers: int, gradient: bool) -> int:
    """The largest batch the lean path takes for a circuit (`LEAN_MAX_WORK`); 0 above
    `LEAN_MAX_QUBITS`."""
    if n_qubits > LEAN_MAX_QUBITS:
        return 0
    rows = 1 + 3 * n_layers * n_qubits if gradient else 1
    return LEAN_MAX_WORK[gradient] // (3**n_qubits * rows)


@dataclass(frozen=True)
class LeanForm:
    """G of one value of the weights (module docstring), the encoding's amplitude a (phi = a
    tanh(x / scale)) and what it was built for (by value: any update of the weights, in place or
    not, is seen).

    Attributes:
        weights: the weights [L, n, 3] (rad) it holds for, a copy.
        encoding_scale: the tanh's amplitude a (rad).
        rows: G [1 + 3 L n, 3^n] (float64): row 0 the value's coefficients, row 1 + j the
            derivative's in the flattened weight j.
    """

    weights: Tensor
    encoding_scale: float
    rows: np.ndarray
    _value_row: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_value_row", tuple(self.rows[0].tolist()))

    @classmethod
    def build(
        cls,
        spec: circuit.CircuitSpec,
        weights: Tensor,
        encoding_scale: float,
        gradient: bool,
    ) -> LeanForm:
        """G of `weights` (with `gradient`, the derivative rows too), in float64."""
        with torch.no_grad():
            w = weights.detach().to(torch.float64)
            if gradient:
                p = w.numel()
                delta = (math.pi / 2) * torch.eye(p, dtype=torch.float64).reshape(p, *w.shape)
                w = torch.cat((w[None], w + delta, w - delta))
            t = circuit.fourier_coefficients(spec, w).reshape(-1, 3**spec.n_qubits)
            if gradient:
                t = torch.cat((t[:1], 0.5 * (t[1 : 1 + p] - t[1 + p :])))
            return cls(
                weights=weights.detach().clone(),
                encoding_scale=float(encoding_scale),
                rows=t.numpy(),
            )

    def holds(self, weights: Tensor, encoding_scale: float, gradient: bool) -> bool:
        """Whether it was built for these weights (by value), amplitude and (with `gradient`)
        derivatives."""
        return (
            self.weights.dtype == weights.dtype
            and self.encoding_scale == encoding_scale
            and (not gradient or len(self.rows) > 1)
            and torch.equal(self.weights, weights)
        )

    def basis(self, xs: list[list[float]], scale: list[float]) -> list[list[float]]:
        """b(phi) [B][3^n] of inputs xs [B][n] of scales [n], in Python floats: at a small batch
        the arithmetic costs less than the calls of any array library."""
        a, out = self.encoding_scale, []
        for row in xs:
            basis = [1.0]
            for v, sc in zip(row, scale, strict=True):
                phi = a * math.tanh(v / sc)
                c, s = math.cos(phi), math.sin(phi)
                basis = [e for b in basis for e in (b, b * c, b * s)]
            out.append(basis)
        return out

    def values(self, xs: list[list[float]], scale: list[float]) -> list[float]:
        """<Z> [B] at inputs xs [B][n] of scales [n]."""
        value = self.value_row
        return [sum(map(operator.mul, b, value)) for b in self.basis(xs, scale)]

    def slopes(self, x: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """d<Z>/dx [B, n] at inputs x [B, n] of scales [n]: d b / d phi_i has factor i replaced
        by (0, -sin, cos), chained through phi(x)."""
        t = np.tanh(x / scale)
        phi = self.encoding_scale * t
        c, s = np.cos(phi), np.sin(phi)
        factors = np.stack((np.ones_like(c), c, s), -1)  # [B, n, 3]
        turned = np.stack((np.zeros_like(c), -s, c), -1)
        d_phi = np.empty_like(x)
        for i in range(x.shape[-1]):
            swapped = factors.copy()
            swapped[:, i] = turned[:, i]
            d_phi[:, i] = _kron(swapped) @ self.rows[0]
        return d_phi * (self.encoding_scale * (1.0 - t * t) / scale)

    @property
    def value_row(self) -> tuple[float, ...]:
        return self._value_row


def _kron(factors: np.ndarray) -> np.ndarray:
    """The Kronecker product over the wire axis, [B, n, 3] -> [B, 3^n], wire 0 leading (the
    order of `circuit.fourier_coefficients`' axes)."""
    out = factors[:, 0]
    for i in range(1, factors.shape[1]):
        out = (out[:, :, None] * factors[:, i, None, :]).reshape(len(out), -1)
    return out


def _rows(x: Tensor) -> list[list[float]]:
    """x [*b, n] as Python rows [B][n]."""
    return (x if x.dim() == 2 else x.reshape(-1, x.shape[-1])).tolist()


_NUMPY = {torch.float32: np.float32, torch.float64: np.float64}


def _tensor(values: list[float] | np.ndarray, batch: torch.Size, dtype: torch.dtype) -> Tensor:
    """values [B] (float64) as a tensor of shape `batch`, rounded once to `dtype` (through
    numpy: a list parsed by torch.tensor costs more than the whole closed form)."""
    out = torch.from_numpy(np.asarray(values, dtype=_NUMPY[dtype]))
    return out if len(batch) == 1 else out.reshape(batch)


class _LeanFunction(torch.autograd.Function):
    """<Z> of inputs x [*b, n] (the encoding included) with its gradient computed in the forward
    from G (module docstring); the backward is the products with the incoming gradient."""

    @staticmethod
    def forward(ctx, x, weights, form, scale):  # type: ignore[override]
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        basis = form.basis(_rows(x.detach()), scale)
        ctx.batch, ctx.w_shape = x.shape[:-1], weights.shape
        ctx.d_w = ctx.d_x = None
        if need_x:
            flat = x.detach().reshape(-1, x.shape[-1]).to(torch.float64).numpy()
            ctx.d_x = torch.from_numpy(form.slopes(flat, np.asarray(scale))).to(x.dtype)
        if not need_w:
            values = [sum(map(operator.mul, b, form.value_row)) for b in basis]
            return _tensor(values, ctx.batch, weights.dtype)
        # [B, 1 + P]: the value and every derivative, rounded once; sliced in numpy, where a
        # view costs a fraction of torch's indexing.
        out = (np.array(basis) @ form.rows.T).astype(_NUMPY[weights.dtype])
        ctx.d_w = torch.from_numpy(out[:, 1:])
        z = torch.from_numpy(out[:, 0])
        return z if len(ctx.batch) == 1 else z.reshape(ctx.batch)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        g = grad_out if grad_out.dim() == 1 else grad_out.reshape(-1)
        grad_x = grad_w = None
        if ctx.d_x is not None:
            grad_x = (g[:, None].to(ctx.d_x.dtype) * ctx.d_x).reshape(*ctx.batch, -1)
        if ctx.d_w is not None:
            grad_w = torch.matmul(g, ctx.d_w).view(ctx.w_shape)
        return grad_x, grad_w, None, None


def lean_expval(x: Tensor, weights: Tensor, form: LeanForm, input_scale: Tensor) -> Tensor:
    """<Z> [*b] of inputs x [*b, n] of scales `input_scale` [n] (the module's units, before
    the encoding) by the lean path, differentiable in x and the weights where they require it
    (exact derivatives). CPU tensors."""
    scale = input_scale.tolist()
    if torch.is_grad_enabled() and (x.requires_grad or weights.requires_grad):
        return _LeanFunction.apply(x, weights, form, scale)
    return _tensor(form.values(_rows(x), scale), x.shape[:-1], weights.dtype)
