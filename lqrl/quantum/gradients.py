"""Hardware-style gradients of a circuit: parameter-shift and central finite differences.

Both are `torch.autograd.Function`s with the same shape: the forward returns <Z>, the backward
returns d<Z>/d(angle) for every trainable angle AND every encoding angle, so a circuit
differentiated this way drops into any larger autograd graph (policy -> plant -> loss) and credit
still flows back to the inputs and through time.

Every shifted circuit is a row of one batched evaluation: 2 (K_w + K_phi) rows for K_w trainable
and K_phi encoding angles, each row over the whole input batch.

Parameter-shift rule. For a gate exp(-i theta P / 2) (P a Pauli matrix, generator eigenvalues
+-1/2) the expectation is f(theta) = a + b cos(theta) + c sin(theta), so exactly
    df/dtheta = [f(theta + pi/2) - f(theta - pi/2)] / 2.
An encoding angle that appears in several gates (re-uploading) is one angle per occurrence here;
autograd sums the occurrences when they come from one input.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

Evaluator = Callable[[Tensor, Tensor], Tensor]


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
    # Same number of batch axes on both, so the new leading row axis lines up.
    n_batch = max(phi.dim() - 2, weights.dim() - 3)
    phi = phi.reshape(*([1] * (n_batch + 2 - phi.dim())), *phi.shape)
    weights = weights.reshape(*([1] * (n_batch + 3 - weights.dim())), *weights.shape)
    k_phi, k_w = phi.shape[-2:].numel() if with_phi else 0, weights.shape[-3:].numel()
    eye_phi = torch.eye(k_phi, dtype=phi.dtype, device=phi.device)
    eye_w = torch.eye(k_w, dtype=weights.dtype, device=weights.device)
    delta_phi = shift * eye_phi.reshape(k_phi, *([1] * (phi.dim() - 2)), *phi.shape[-2:])
    delta_w = shift * eye_w.reshape(k_w, *([1] * (weights.dim() - 3)), *weights.shape[-3:])
    # Rows: +phi shifts, -phi shifts, +w shifts, -w shifts; unshifted elsewhere.
    zeros_phi = torch.zeros((2 * k_w, *([1] * phi.dim())), dtype=phi.dtype, device=phi.device)
    zeros_w = torch.zeros(
        (2 * k_phi, *([1] * weights.dim())), dtype=weights.dtype, device=weights.device
    )
    phi_rows = phi + torch.cat(
        (delta_phi, -delta_phi, zeros_phi.expand(2 * k_w, *delta_phi.shape[1:]))
    )
    w_rows = weights + torch.cat((zeros_w.expand(2 * k_phi, *delta_w.shape[1:]), delta_w, -delta_w))
    f = evaluate(phi_rows, w_rows)
    diff_phi = f[:k_phi] - f[k_phi : 2 * k_phi]
    diff_w = f[2 * k_phi : 2 * k_phi + k_w] - f[2 * k_phi + k_w :]
    d_phi = diff_phi.movedim(0, -1).reshape(*f.shape[1:], *phi.shape[-2:]) if with_phi else None
    d_w = diff_w.movedim(0, -1).reshape(*f.shape[1:], *weights.shape[-3:])
    return d_phi, d_w


class _ShiftRuleFunction(torch.autograd.Function):
    """<Z> forward; backward from symmetric differences scaled by `scale`."""

    @staticmethod
    def forward(ctx, phi, weights, evaluate, shift, scale):  # type: ignore[override]
        ctx.save_for_backward(phi, weights)
        ctx.evaluate, ctx.shift, ctx.scale = evaluate, shift, scale
        return evaluate(phi, weights)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        phi, weights = ctx.saved_tensors
        # A graph walked twice (a rollout's adjoint asks for the slope in the inputs, then for
        # the weights' share) evaluates its shifted circuits once.
        if not hasattr(ctx, "differences"):
            ctx.differences = shifted_evaluations(
                ctx.evaluate, phi, weights, ctx.shift, with_phi=ctx.needs_input_grad[0]
            )
        d_phi, d_w = ctx.differences
        grad_phi = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_phi = (ctx.scale * grad_out[..., None, None] * d_phi).sum_to_size(phi.shape)
        if ctx.needs_input_grad[1]:
            grad_w = (ctx.scale * grad_out[..., None, None, None] * d_w).sum_to_size(weights.shape)
        return grad_phi, grad_w, None, None, None


def parameter_shift(evaluate: Evaluator, phi: Tensor, weights: Tensor) -> Tensor:
    """evaluate(phi, weights), differentiated by the exact +-pi/2 parameter-shift rule."""
    return _ShiftRuleFunction.apply(phi, weights, evaluate, math.pi / 2, 0.5)


def finite_diff(evaluate: Evaluator, phi: Tensor, weights: Tensor, step: float) -> Tensor:
    """evaluate(phi, weights), differentiated by central differences of the given step (rad).

    Truncation error is O(step^2); round-off is O(eps / step): about 1e-2 suits complex64,
    1e-6 complex128.
    """
    if not step > 0:
        raise ValueError(f"finite-difference step must be > 0, got {step!r}")
    return _ShiftRuleFunction.apply(phi, weights, evaluate, step, 0.5 / step)
