"""Hardware-style gradients of a circuit: parameter-shift and central finite differences.

Both are `torch.autograd.Function`s with the same shape: the forward returns <Z>, the backward
returns d<Z>/d(angle) for every trainable angle AND every encoding angle, so a circuit
differentiated this way drops into any larger autograd graph (policy -> plant -> loss) and credit
still flows back to the inputs and through time.

Parameter-shift rule. For a gate exp(-i theta P / 2) (P a Pauli matrix, generator eigenvalues
+-1/2) the expectation is f(theta) = a + b cos(theta) + c sin(theta), so exactly
    df/dtheta = [f(theta + pi/2) - f(theta - pi/2)] / 2.
An encoding angle that appears in several gates (re-uploading) is one angle per occurrence here;
autograd sums the occurrences when they come from one input.

Every shifted circuit is a row of batched evaluations: 2 (K_w + K_phi) rows for K_w trainable
and K_phi encoding angles, each row over the whole input batch. How they are evaluated depends
on the evaluator:

- a `Factored` one (the fused statevector and the noisy density-matrix evaluators without
  re-uploading), <Z> = tr(O(w) rho(phi)), splits every circuit into an observable of the weights
  and a state of the encoding angles. A shifted weight changes O only: the 2 K_w shifted
  observables are built in one batched call and evaluated against the inputs' states, computed
  once; a shifted angle changes rho only: the 2 K_phi shifted states are built in one call and
  evaluated against the one observable. Exactly, the weights' gradient needs only the cotangent-
  weighted sum over the inputs, sum_o g_o [f_k+(o) - f_k-(o)] = tr((O_k+ - O_k-) S) with
  S = sum_o g_o rho_o: every shifted circuit's expectation against every input, in one product.
  With shots every shifted circuit's expectation is estimated row by row from its own shots, as
  on a device, so the rows are evaluated one by one (still as one product per kind of shift);
- any other evaluator (gate by gate, re-uploading) gets every shifted circuit as a row of one
  call (`shifted_evaluations`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

Evaluator = Callable[[Tensor, Tensor], Tensor]
Estimator = Callable[[Tensor], Tensor]
"""Exact <Z> rows -> their estimates from shots (`lqrl.quantum.shots.Shots.estimate`)."""


class Factored:
    """An evaluator <Z>(phi, w) = contract(observable(w), state(phi)) (module docstring); a
    subclass writes the four methods."""

    def observable(self, weights: Tensor) -> Tensor:
        """[*b', D, D] for weights [*b', L, n, 3]."""
        raise NotImplementedError

    def state(self, phi: Tensor) -> Tensor:
        """[*b, ...] for encoding angles [*b, R, n]."""
        raise NotImplementedError

    def contract(self, observable: Tensor, state: Tensor) -> Tensor:
        """<Z> [*broadcast(b, b')], real."""
        raise NotImplementedError

    def weighted(self, state: Tensor, grad: Tensor, batch: tuple[int, ...]) -> Tensor:
        """S [*batch, D, D] with sum_o g_o <Z>_o = sum_ij O_ij S_ij for any observable O of the
        batch shape `batch` (padded to grad's axes, 1 where summed over)."""
        raise NotImplementedError

    def __call__(self, phi: Tensor, weights: Tensor) -> Tensor:
        return self.contract(self.observable(weights), self.state(phi))


def _aligned(phi: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """phi and weights with the same number of batch axes, so a new leading row axis lines up."""
    n_batch = max(phi.dim() - 2, weights.dim() - 3)
    phi = phi.reshape(*([1] * (n_batch + 2 - phi.dim())), *phi.shape)
    weights = weights.reshape(*([1] * (n_batch + 3 - weights.dim())), *weights.shape)
    return phi, weights


def _shifted(angles: Tensor, trailing: int, shift: float) -> Tensor:
    """Rows angles + shift e_k, then angles - shift e_k, for every angle k of the trailing
    `trailing` axes: [2 K, *angles.shape]."""
    k = angles.shape[angles.dim() - trailing :].numel()
    eye = torch.eye(k, dtype=angles.dtype, device=angles.device)
    delta = shift * eye.reshape(k, *([1] * (angles.dim() - trailing)), *angles.shape[-trailing:])
    return angles + torch.cat((delta, -delta))


def _per_angle(diff: Tensor, angles: tuple[int, ...]) -> Tensor:
    """Differences [K, *o] -> [*o, *angles] (K = prod(angles))."""
    return diff.movedim(0, -1).reshape(*diff.shape[1:], *angles)


def shifted_evaluations(
    evaluate: Evaluator, phi: Tensor, weights: Tensor, shift: float, with_phi: bool = True
) -> tuple[Tensor | None, Tensor]:
    """f(angle + shift e_k) - f(angle - shift e_k) for every angle, in one batched call.

    Args:
        evaluate: (phi [*b, R, n], weights [*b', L, n, 3]) -> <Z> [*o], o = broadcast(b, b').
        phi, weights: the unshifted angles (rad).
        shift: the shift (rad).
        with_phi: also shift the encoding angles; without, d_phi is None.

    Returns:
        (d_phi [*o, R, n], d_w [*o, L, n, 3]): the differences for each encoding angle of each
        batch row, and for each trainable angle.
    """
    phi, weights = _aligned(phi, weights)
    k_phi, k_w = phi.shape[-2:].numel() if with_phi else 0, weights.shape[-3:].numel()
    # Rows: +phi shifts, -phi shifts, +w shifts, -w shifts; unshifted elsewhere.
    phi_rows = [_shifted(phi, 2, shift)] if with_phi else []
    w_rows = [_shifted(weights, 3, shift)]
    phi_rows.append(phi.expand(2 * k_w, *phi.shape))
    w_rows.insert(0, weights.expand(2 * k_phi, *weights.shape))
    f = evaluate(torch.cat(phi_rows), torch.cat(w_rows))
    diff_phi = f[:k_phi] - f[k_phi : 2 * k_phi]
    diff_w = f[2 * k_phi : 2 * k_phi + k_w] - f[2 * k_phi + k_w :]
    d_phi = _per_angle(diff_phi, tuple(phi.shape[-2:])) if with_phi else None
    return d_phi, _per_angle(diff_w, tuple(weights.shape[-3:]))


class _Shifts:
    """What the backward of a factored circuit needs, from one forward: the observable and the
    states, and, once asked for, the shifted evaluations (a graph walked twice, as a rollout's
    adjoint asks for the slope in the inputs and then the weights' share, evaluates them once)."""

    def __init__(
        self, evaluate: Factored, phi: Tensor, weights: Tensor, shift: float | None
    ) -> None:
        """With `shift` (the weights' gradient will be asked for), the shifted observables are
        built with the unshifted one, in one call: a small batch costs its torch calls."""
        self.evaluate = evaluate
        self.phi, self.weights = _aligned(phi, weights)
        self.shifted: Tensor | None = None
        if shift is None:
            self.observable = evaluate.observable(self.weights)
        else:
            rows = torch.cat((self.weights.unsqueeze(0), _shifted(self.weights, 3, shift)))
            observables = evaluate.observable(rows)
            self.observable, self.shifted = observables[0], observables[1:]
        self.state = evaluate.state(self.phi)
        self.d_phi: Tensor | None = None
        self.d_w: Tensor | None = None
        self.d_observable: Tensor | None = None

    def value(self) -> Tensor:
        return self.evaluate.contract(self.observable, self.state)

    def differences(self, shift: float, with_phi: bool, estimate: Estimator | None) -> None:
        """The shifted evaluations: per row for the encoding angles, and for the weights the
        observables' differences (exact) or, under shots, every row's estimate."""
        if self.d_w is not None or self.d_observable is not None:
            return
        ev, phi, weights = self.evaluate, self.phi, self.weights
        k_phi, k_w = phi.shape[-2:].numel() if with_phi else 0, weights.shape[-3:].numel()
        observables = (
            ev.observable(_shifted(weights, 3, shift)) if self.shifted is None else self.shifted
        )
        rows = []
        if with_phi:
            rows.append(self._shifted_states(shift))
        if estimate is None:
            self.d_observable = observables[:k_w] - observables[k_w:]
        else:
            rows.append(ev.contract(observables, self.state.unsqueeze(0)))
        f = torch.cat(rows) if rows else None
        if estimate is not None and f is not None:
            # One draw over every shifted row, in the order of `shifted_evaluations`.
            f = estimate(f)
        if with_phi:
            assert f is not None
            self.d_phi = _per_angle(f[:k_phi] - f[k_phi : 2 * k_phi], tuple(phi.shape[-2:]))
        if estimate is not None:
            assert f is not None
            rest = f[2 * k_phi :]
            self.d_w = _per_angle(rest[:k_w] - rest[k_w:], tuple(weights.shape[-3:]))

    def _shifted_states(self, shift: float) -> Tensor:
        """<Z> of the 2 K_phi shifted encodings against the one observable, [2 K_phi, *o].

        Where one observable serves the innermost batch axis (one per theta row), the shifted
        rows join that axis, so every row's product has the same shape whatever the number of
        rows: a population's member is its single run to the bit."""
        ev, states = self.evaluate, self.evaluate.state(_shifted(self.phi, 2, shift))
        rows, observable = states.shape[0], self.observable
        # Pure states [rows, *b, D] against [*b', D, D]; density matrices have one axis more.
        pure = states.dim() == observable.dim()
        if not pure or states.dim() < 3 or observable.shape[-3] != 1:
            return ev.contract(observable.unsqueeze(0), states)
        joined = states.movedim(0, -3)
        joined = joined.reshape(*joined.shape[:-3], -1, *joined.shape[-1:])
        values = ev.contract(observable, joined)
        values = values.reshape(*values.shape[:-1], rows, -1)
        return values.movedim(-2, 0)

    def weight_grad(self, grad_out: Tensor, scale: float) -> Tensor:
        """scale sum_o g_o (f_k+ - f_k-)(o) for every weight, [*b', L, n, 3] (aligned)."""
        if self.d_w is not None:
            return scale * grad_out[..., None, None, None] * self.d_w
        assert self.d_observable is not None
        batch = tuple(self.weights.shape[:-3])
        grad = grad_out.reshape((1,) * (len(batch) - grad_out.dim()) + grad_out.shape)
        s = self.evaluate.weighted(self.state, grad, batch)
        traced = (self.d_observable * s).sum((-2, -1))
        traced = traced.real if traced.is_complex() else traced
        return scale * _per_angle(traced, tuple(self.weights.shape[-3:]))


class _ShiftRuleFunction(torch.autograd.Function):
    """<Z> forward; backward from symmetric differences scaled by `scale`."""

    @staticmethod
    def forward(ctx, phi, weights, evaluate, shift, scale, estimate):  # type: ignore[override]
        ctx.shift, ctx.scale, ctx.estimate = shift, scale, estimate
        if isinstance(evaluate, Factored):
            ctx.shifts = _Shifts(evaluate, phi, weights, shift if ctx.needs_input_grad[1] else None)
            value = ctx.shifts.value().reshape(
                torch.broadcast_shapes(phi.shape[:-2], weights.shape[:-3])
            )
        else:
            ctx.save_for_backward(phi, weights)
            ctx.evaluate = evaluate
            value = evaluate(phi, weights)
        ctx.shapes = (phi.shape, weights.shape)
        return value if estimate is None else estimate(value)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        phi_shape, w_shape = ctx.shapes
        with_phi = ctx.needs_input_grad[0]
        grad_phi = grad_w = None
        if hasattr(ctx, "shifts"):
            shifts = ctx.shifts
            shifts.differences(ctx.shift, with_phi, ctx.estimate)
            if with_phi:
                d_phi = shifts.d_phi
                grad_phi = (ctx.scale * grad_out[..., None, None] * d_phi).sum_to_size(phi_shape)
            if ctx.needs_input_grad[1]:
                grad_w = shifts.weight_grad(grad_out, ctx.scale).sum_to_size(w_shape)
            return grad_phi, grad_w, None, None, None, None
        phi, weights = ctx.saved_tensors
        if not hasattr(ctx, "differences"):
            evaluate = ctx.evaluate
            if ctx.estimate is not None:
                estimate = ctx.estimate

                def evaluate(p: Tensor, w: Tensor, inner: Evaluator = ctx.evaluate) -> Tensor:
                    return estimate(inner(p, w))

            ctx.differences = shifted_evaluations(evaluate, phi, weights, ctx.shift, with_phi)
        d_phi, d_w = ctx.differences
        if with_phi:
            grad_phi = (ctx.scale * grad_out[..., None, None] * d_phi).sum_to_size(phi_shape)
        if ctx.needs_input_grad[1]:
            grad_w = (ctx.scale * grad_out[..., None, None, None] * d_w).sum_to_size(w_shape)
        return grad_phi, grad_w, None, None, None, None


def parameter_shift(
    evaluate: Evaluator, phi: Tensor, weights: Tensor, estimate: Estimator | None = None
) -> Tensor:
    """evaluate(phi, weights), differentiated by the exact +-pi/2 parameter-shift rule; with
    `estimate`, the forward and every shifted circuit estimated from shots."""
    return _ShiftRuleFunction.apply(phi, weights, evaluate, math.pi / 2, 0.5, estimate)


def finite_diff(
    evaluate: Evaluator,
    phi: Tensor,
    weights: Tensor,
    step: float,
    estimate: Estimator | None = None,
) -> Tensor:
    """evaluate(phi, weights), differentiated by central differences of the given step (rad).

    Truncation error is O(step^2); round-off is O(eps / step): about 1e-2 suits complex64,
    1e-6 complex128.
    """
    if not step > 0:
        raise ValueError(f"finite-difference step must be > 0, got {step!r}")
    return _ShiftRuleFunction.apply(phi, weights, evaluate, step, 0.5 / step, estimate)
