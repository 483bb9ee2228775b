"""The paper's quantum policy (section III-E, eq. 14-15): a VQC read out and squashed to u."""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from lqrl.control.base import MemorylessController
from lqrl.errors import InputError
from lqrl.policies.base import LearnedPolicy, rows_first, steps_first
from lqrl.quantum import VQC, DiffMethod, NoiseModel, circuit
from lqrl.quantum.gates import complex_dtype

__all__ = ["QuantumPolicy"]


UNSEEN_DRAWS = 3
"""Random weights at which `QuantumPolicy.unseen` asks the observable's derivative."""

UNSEEN_TOLERANCE = 1e-9
"""The summed |d<P, M>/dw| below which a weight is unseen: round-off is about 1e-15 there, a
seen weight's derivative of order one."""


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

    def unseen(self) -> Tensor | None:
        """The circuit's weights the readout does not see (`LearnedPolicy.unseen`): those the
        fused observable M = U^H Z U does not depend on at any weights (in the paper's circuit,
        the last layer's CNOT ring carries Z_0 back to Z_1 Z_2: its rotations of qubit 0 and
        its R_z on qubits 1 and 2 are unseen). Found as the weights whose
        derivative of <P, M> vanishes for random weights and random probes P (exactly zero or
        round-off where unseen, of order one elsewhere); None under a noise model (its
        channels are not part of M) or where every weight is seen."""
        vqc = self.vqc
        if vqc.noise is not None:
            return None
        generator = torch.Generator().manual_seed(0)
        shape = vqc.spec.weight_shape
        seen = torch.zeros(shape, dtype=torch.float64)
        for _ in range(UNSEEN_DRAWS):
            draw = torch.rand(shape, generator=generator, dtype=torch.float64)
            weights = (2 * draw - 1) * math.pi
            weights.requires_grad_()
            m = circuit.fused_observable(vqc.spec, weights)
            probe = torch.randn((2, *m.shape), generator=generator, dtype=torch.float64)
            inner = (m.real * probe[0]).sum() + (m.imag * probe[1]).sum()
            (slope,) = torch.autograd.grad(inner, weights)
            seen = seen + slope.abs()
        unseen = (seen < UNSEEN_TOLERANCE).reshape(-1)
        if not unseen.any():
            return None
        # s and b are seen.
        return torch.cat((unseen, torch.zeros(2, dtype=torch.bool)))

    @property
    def deterministic(self) -> bool:  # type: ignore[override]
        """Whether u is the circuit's <Z> itself, not an estimate from shots."""
        return not self.vqc.sampled

    def forward(self, x: Tensor) -> Tensor:
        """u [*B] (m/s^2) for states x [*B, 3], the circuit differentiated by its diff_method."""
        return self.squash(self.s * self.vqc(x) + self.b)

    def bound(self, theta: Tensor | None = None) -> MemorylessController:
        """The policy for one rollout (`LearnedPolicy.bound`): where the circuit is evaluated
        exactly by the fused observable and its encoding state is real (R_y), M = U^H Z U is
        built once per rollout (per theta row) rather than at every step (`_FusedRollout`): the
        same numbers. A circuit differentiated by shifts (param-shift, finite-diff) keeps them
        for its gradients: the policy as it is (`generic`) differentiates it, the fused
        evaluation only gives the values of a rollout run without a graph."""
        vqc = self.vqc
        exact = vqc.uses_fused and vqc.noise is None and not vqc.sampled
        if not (exact and vqc.spec.encoding == "ry"):
            return super().bound(theta)
        generic = None if vqc.diff_method == DiffMethod.AUTOGRAD else super().bound(theta)
        if theta is None:
            return _FusedRollout(self, vqc.weights, self.s, self.b, generic)
        weights, s, b = self.unflatten(theta.to(vqc.weights.dtype))
        return _FusedRollout(self, weights, s[:, None], b[:, None], generic)


class _FusedRollout(MemorylessController):
    """`QuantumPolicy.forward` (R_y encoding) with the fused observable of each theta row
    computed once: weights [L, n, 3] (one row) or [K, L, n, 3] with s, b [K, 1] over K x B
    episodes. u = squash(s q + b), q = psi^T M psi, psi the encoding state of
    phi = a tanh(x / scale): the ops of that path, M given, where a graph is recorded; without
    one, q from the circuit's closed form (`closed_form`), the same number to round-off in a
    third of the torch calls. `linearise` gives a rollout's slope and the parameters' share of
    its gradient in closed form. With `generic` (a circuit differentiated by shifts),
    everything that records a graph goes to it."""

    def __init__(
        self,
        policy: QuantumPolicy,
        weights: Tensor,
        s: Tensor,
        b: Tensor,
        generic: MemorylessController | None = None,
    ) -> None:
        super().__init__()
        self.policy, self.s, self.b, self.generic = policy, s, b, generic
        self.weights = weights.detach()
        vqc = policy.vqc
        self.rows = weights.shape[0] if weights.dim() == 4 else None
        # The R_y encoding's state is real, so only Re(M) enters (`circuit.expval_fused`);
        # contiguous, because a batched matmul with the strided view of the real parts falls
        # back to a copy per row, ten times slower for a population.
        self.observable = circuit.fused_observable(vqc.spec, weights).real.contiguous()
        # What every step reads, looked up once (a step is a few microseconds).
        self.spec, self.real, self.input_scale = vqc.spec, vqc.weights.dtype, vqc.input_scale
        self.half_scale, self.readout = vqc.encoding_scale / 2, self.observable.mT

    @cached_property
    def closed_form(self) -> tuple[Tensor, Tensor, Tensor]:
        """The circuit's closed form of each theta row (`circuit.harmonics`, computed in double
        precision from the weights as they are now): frequencies scaled by the encoding's
        amplitude [n, K], amplitudes and phases [K] or [rows, K]. What a step without a
        gradient evaluates: three torch calls for <Z> where the quadratic form takes a dozen."""
        vqc = self.policy.vqc
        weights = self.weights.detach().to(torch.float64)
        # Row by row, as a single run computes its one row: the complex products and moduli
        # of a batch of rows round differently in their last bit than one row alone.
        forms = [
            circuit.harmonics(vqc.spec, w)
            for w in (weights[None] if self.rows is None else weights)
        ]
        frequencies = (vqc.encoding_scale * forms[0].frequencies.T).to(self.real).contiguous()
        amplitudes = torch.stack([form.amplitudes for form in forms])
        phases = torch.stack([form.phases for form in forms])
        if self.rows is None:
            amplitudes, phases = amplitudes[0], phases[0]
        return frequencies, amplitudes.to(self.real), phases.to(self.real)

    def forward(self, x: Tensor) -> Tensor:
        if self.generic is not None and torch.is_grad_enabled():
            return self.generic(x)
        xs = x if self.rows is None else x.view(self.rows, -1, x.shape[-1])
        t = torch.tanh((xs if xs.dtype == self.real else xs.to(self.real)) / self.input_scale)
        if torch.is_grad_enabled():
            # h = phi / 2 = (a / 2) tanh(x / scale): halving is exact, so these are phi's bits / 2.
            psi = circuit.product_state(self.spec, self.half_scale * t)
            q = (psi * torch.matmul(psi, self.readout)).sum(-1)
        else:
            q = circuit.harmonic_rows(t, *self.closed_form)
        u = self.policy.squash(self.s * q + self.b)
        return u if self.rows is None else u.view(-1)

    def linearise(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(u, du/dx) at the states x [T, B, 3] of every step (`Pointwise.linearise`) in closed
        form, each theta row's steps together: with pre = s q + b and h = (a / 2) tanh(x / scale),

            du/dx_i = u'(pre) s dq/dh_i (a / 2) (1 - tanh^2(x_i / scale_i)) / scale_i,

        dq/dh from `circuit.encoding_slope`; u carries `_Pullback`, the parameters' share. A
        circuit differentiated by shifts is linearised by them (`generic`)."""
        if self.generic is not None:
            return self.generic.linearise(x)
        with torch.no_grad():
            # Each row's states as [K, 3, T B], the batch innermost (`product_amplitudes`).
            xs = rows_first(x, self.rows or 1).to(self.real).transpose(-1, -2)
            if self.rows is None:
                u, psi, q, slope_pre, slope = self._closed_form(xs, self.observable, self.s, self.b)
            else:
                # A row at a time: its planes stay in the cache from one op to the next, where
                # a population's spill to memory (1.1x to 1.3x on the linearisation of 32 rows).
                rows = [slice(k, k + 1) for k in range(self.rows)]
                parts = [
                    self._closed_form(xs[r], self.observable[r], self.s[r], self.b[r]) for r in rows
                ]
                u, psi, q, slope_pre, slope = (torch.cat(p) for p in zip(*parts, strict=True))
        u = _Pullback.apply(self.observable, self.s, self.b, (u, psi, q, slope_pre))
        steps = x.shape[0]
        return steps_first(u, steps).to(x.dtype), steps_first(slope, steps).to(x.dtype)

    def _closed_form(
        self, xs: Tensor, observable: Tensor, s: Tensor, b: Tensor
    ) -> tuple[Tensor, ...]:
        """`linearise` of rows with states xs [k, 3, T B] (basis-major): u, psi, q, du/dpre and
        du/dx [k, T B, 3]."""
        scale = self.input_scale[:, None]
        t = torch.tanh(xs / scale)
        psi = circuit.product_amplitudes(self.spec, self.half_scale * t)
        m_psi = observable @ psi
        q = (psi * m_psi).sum(-2)
        u, slope_pre = self.policy.squash_slope(s * q + b)
        dq_dh = circuit.encoding_slope(self.spec, psi, m_psi)
        gain = self.half_scale * (1.0 - t * t) / scale
        slope = ((slope_pre * s)[..., None, :] * dq_dh * gain).transpose(-1, -2)
        return u, psi, q, slope_pre, slope


class _Pullback(torch.autograd.Function):
    """u [K, T B] of a bound quantum policy as a function of its observable M, s and b, at
    states whose u, psi [K, 2^n, T B] (basis-major), q and du/dpre were computed
    (`_FusedRollout.linearise`): the forward returns u as given, the backward the
    vector-Jacobian product, du/dM = u'(pre) s psi psi^T, du/ds = u'(pre) q, du/db = u'(pre),
    summed over each row's steps."""

    @staticmethod
    def forward(ctx, observable, s, b, computed):  # type: ignore[override]
        u, *ctx.saved = computed
        ctx.shapes = (observable.shape, s.shape, b.shape)
        ctx.save_for_backward(s)
        return u

    @staticmethod
    @once_differentiable
    def backward(ctx, g_u):  # type: ignore[override]
        psi, q, slope_pre = ctx.saved
        m_shape, s_shape, b_shape = ctx.shapes
        g_pre = g_u * slope_pre
        grad_b = g_pre.sum(-1, keepdim=True).sum_to_size(b_shape)
        grad_s = (g_pre * q).sum(-1, keepdim=True).sum_to_size(s_shape)
        (s,) = ctx.saved_tensors
        grad_m = ((psi * (g_pre * s)[..., None, :]) @ psi.mT).sum_to_size(m_shape)
        return grad_m, grad_s, grad_b, None
