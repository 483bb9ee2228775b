"""The paper's quantum policy (section III-E, eq. 14-15): a VQC read out and squashed to u."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from lqrl.control.base import MemorylessController
from lqrl.errors import InputError
from lqrl.policies.base import LearnedPolicy
from lqrl.quantum import VQC, DiffMethod, NoiseModel, circuit
from lqrl.quantum.gates import complex_dtype

__all__ = ["QuantumPolicy"]


class QuantumPolicy(LearnedPolicy):
    """u = rescale(tanh(s <Z>(x) + b)) (eq. 14-15).

    The state x = (z, v_r, v_e) [m, m/s, m/s] is normalised by `input_scale` (one scale per
    component, same units) and encoded as angles phi_i = a tanh(x_i / scale_i) (rad), one R_y
    per qubit (3 qubits); `n_layers` layers of R_x R_y R_z + CNOT entangler follow, and the
    readout <Z> in [-1, 1] is squashed to u in [u_min, u_max] m/s^2. theta = (circuit weights
    [n_layers, 3, 3] rad, s, b): 20 values for 2 layers.

    `init="linear"` starts at a circuit whose response is linear in (phi_z, phi_vr) for small
    angles and blind to phi_ve: with angles R_x(pi/2) on q0 and R_y(pi/2) on q1 in layer 1,
    R_x(pi/2), R_y(-pi/4) on q1 and R_y(-pi/2) on q2 in layer 2 (all others 0),
    d<Z>/dphi = (1/sqrt 2, 1/sqrt 2, 0) at phi_z = phi_vr = 0 for every phi_ve and <Z> = 0 there,
    so u is a saturated proportional law in (z, v_r) -- the LQR's form -- and training
    only tunes gains. Seeded noise of `init_spread` rad on every angle breaks the symmetry.
    `init="random"` is the engine's uniform [-pi, pi) draw. s starts at `s0`, b at `b0`.
    `overshoot` > 0 lets the squashing reach the limits (`lqrl.policies.base.squash`); `noise`,
    `shots` and `shot_generator` are the circuit's (`lqrl.quantum.VQC`).
    """

    def __init__(
        self,
        u_min: float,
        u_max: float,
        input_scale: Sequence[float] = (1.0, 1.0, 1.0),
        *,
        n_layers: int = 2,
        entangler: str = "ring",
        encoding_scale: float = math.pi,
        init: str = "linear",
        init_spread: float = 0.0,
        s0: float = 1.0,
        b0: float = 0.0,
        diff_method: str = DiffMethod.AUTOGRAD,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
        noise: NoiseModel | None = None,
        shots: int | None = None,
        shot_generator: torch.Generator | None = None,
        overshoot: float = 0.0,
    ) -> None:
        super().__init__(u_min, u_max, overshoot)
        self.vqc = VQC(
            n_qubits=3,
            n_layers=n_layers,
            entangler=entangler,
            input_scale=list(input_scale),
            encoding_scale=encoding_scale,
            diff_method=diff_method,
            dtype=complex_dtype(dtype),
            generator=generator,
            noise=noise,
            shots=shots,
            shot_generator=shot_generator,
        )
        real = self.vqc.weights.dtype
        if init == "linear":
            if n_layers < 2:
                raise InputError("policy.init=linear needs n_layers >= 2")
            weights = torch.zeros(self.vqc.spec.weight_shape, dtype=real)
            half, quarter = math.pi / 2, math.pi / 4
            weights[0, 0, 0], weights[0, 1, 1] = half, half
            weights[1, 1, 0], weights[1, 1, 1], weights[1, 2, 1] = half, -quarter, -half
            jitter = torch.randn(weights.shape, generator=generator, dtype=torch.float64)
            with torch.no_grad():
                self.vqc.weights.copy_(weights + init_spread * jitter.to(real))
        elif init != "random":
            raise InputError(f"policy.init must be 'linear' or 'random', got {init!r}")
        self.s = nn.Parameter(torch.tensor(float(s0), dtype=real))
        self.b = nn.Parameter(torch.tensor(float(b0), dtype=real))

    def theta_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """theta = (circuit weights, s, b), the paper's order (appendix A)."""
        return [("vqc.weights", self.vqc.weights), ("s", self.s), ("b", self.b)]

    def forward(self, x: Tensor) -> Tensor:
        """u [*B] (m/s^2) for states x [*B, 3], the circuit differentiated by its diff_method."""
        return self.squash(self.s * self.vqc(x) + self.b)

    def bound(self, theta: Tensor | None = None) -> MemorylessController:
        """The policy for one rollout (`LearnedPolicy.bound`): where the circuit is evaluated
        exactly by the fused observable, its encoding state is real (R_y) and it is
        differentiated by autograd (or not at all), M = U^H Z U is built once per rollout (per
        theta row) rather than at every step and each step is one `_PolicyStep`: the same
        forward numbers, and one backward pass through M instead of one per step."""
        vqc = self.vqc
        exact = vqc.uses_fused and vqc.noise is None and not vqc.sampled
        real = vqc.spec.encoding == "ry"
        differentiable = vqc.diff_method == DiffMethod.AUTOGRAD or not torch.is_grad_enabled()
        if not (exact and real and differentiable):
            return super().bound(theta)
        if theta is None:
            return _FusedRollout(self, vqc.weights, self.s, self.b)
        weights, s, b = self.unflatten(theta.to(vqc.weights.dtype))
        return _FusedRollout(self, weights, s[:, None], b[:, None])


class _FusedRollout(MemorylessController):
    """`QuantumPolicy.forward` (R_y encoding) with the fused observable of each theta row
    computed once: weights [L, n, 3] (one row) or [K, L, n, 3] with s, b [K, 1] over K x B
    episodes."""

    def __init__(self, policy: QuantumPolicy, weights: Tensor, s: Tensor, b: Tensor) -> None:
        super().__init__()
        self.policy, self.s, self.b = policy, s, b
        spec = policy.vqc.spec
        self.rows = weights.shape[0] if weights.dim() == 4 else None
        # The R_y encoding's state is real, so only Re(M) enters (`circuit.expval_fused`);
        # contiguous, because a batched matmul with the strided view of the real parts falls
        # back to a copy per row, ten times slower for a population.
        self.observable = circuit.fused_observable(spec, weights).real.contiguous()

    def forward(self, x: Tensor) -> Tensor:
        return _PolicyStep.apply(x, self.observable, self.s, self.b, self.policy, self.rows)


class _PolicyStep(torch.autograd.Function):
    """One step of a bound quantum policy (R_y encoding) as one node of the rollout's graph:
    the forward is `QuantumPolicy.forward`'s ops with the observable M given, so its numbers
    are that path's; the backward is their derivative written out, which replaces the ~35
    nodes autograd would record and walk at every step.

    u = squash(s q + b), q = psi^T M psi, psi = (x) over qubits of (cos h_i, sin h_i),
    h = phi / 2, phi = a tanh(x / scale): dq/dpsi = (M + M^T) psi, dq/dM = psi psi^T, and
    d psi / d h_i is psi with qubit i's amplitudes rotated (`circuit.half_angle_derivative`).
    """

    @staticmethod
    def forward(ctx, x, observable, s, b, policy, rows):  # type: ignore[override]
        vqc = policy.vqc
        xs = x if rows is None else x.reshape(rows, -1, x.shape[-1])
        scaled = xs.to(vqc.weights.dtype) / vqc.input_scale
        t = torch.tanh(scaled)
        phi = (vqc.encoding_scale * t).unsqueeze(-2)
        q, psi, m_psi = circuit.encoded_expval(vqc.spec, phi, observable)
        pre = s * q + b
        u = policy.squash(pre)
        ctx.save_for_backward(t, psi, m_psi, q, pre, observable, s, b)
        ctx.policy, ctx.shape, ctx.dtype = policy, x.shape, x.dtype
        return u.reshape(-1) if rows is not None else u

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_u):  # type: ignore[override]
        t, psi, m_psi, q, pre, observable, s, b = ctx.saved_tensors
        policy = ctx.policy
        vqc = policy.vqc
        grad_u = grad_u.reshape(q.shape)
        reach, span = 1.0 + policy.overshoot, policy.u_max - policy.u_min
        th = torch.tanh(pre)
        g_pre = grad_u * (0.5 * reach * span) * (1.0 - th * th)
        if policy.overshoot != 0.0:
            # The clip's gradient passes where the value lies within the limits, ends included.
            v = policy.u_min + 0.5 * (reach * th + 1.0) * span
            g_pre = g_pre * ((v >= policy.u_min) & (v <= policy.u_max))
        grad_s = grad_b = grad_m = grad_x = None
        if ctx.needs_input_grad[3]:
            grad_b = g_pre.sum_to_size(b.shape)
        if ctx.needs_input_grad[2]:
            grad_s = (g_pre * q).sum_to_size(s.shape)
        g_q = (g_pre * s)[..., None]
        if ctx.needs_input_grad[1]:
            grad_m = ((g_q * psi).mT @ psi).sum_to_size(observable.shape)
        if ctx.needs_input_grad[0]:
            g_psi = g_q * (m_psi + psi @ observable)
            n, size = vqc.n_qubits, psi.shape[-1]
            derivative = circuit.half_angle_derivative(vqc.spec, psi.dtype, psi.device)
            d_psi = (psi @ derivative.mT).reshape(*psi.shape[:-1], n, size)
            # dq/dh_i = sum_k g_psi[k] d psi[k] / d h_i, h = phi / 2.
            g_phi = (g_psi[..., None, :] * d_psi).sum(-1) / 2
            g_scaled = g_phi * vqc.encoding_scale * (1.0 - t * t)
            grad_x = (g_scaled / vqc.input_scale).to(ctx.dtype).reshape(ctx.shape)
        return grad_x, grad_m, grad_s, grad_b, None, None
