"""Sound enclosures of the closed loop's control over boxes of states.

A box is a pair of tensors lo, hi [N, 3] of (z, v_r, v_e) [m, m/s, m/s]. An enclosure returns
u_lo, u_hi [N] with u_lo <= u(x) <= u_hi for every x in each box: not a sample, a bound over
the whole box. Each controller gets the tightest cheap bound its structure allows:

- linear laws (the LQR, the CTH law, zero): exact, from the signs of the gains;
- the quantum policy: interval arithmetic through the circuit's closed form. Without
  re-uploading, <Z>(phi) = sum_k T_k prod_i f_{k_i}(phi_i) with f = (1, cos, sin)
  (`lqrl.quantum.fourier_coefficients`), and each angle phi_i = a tanh(x_i / scale_i) is
  monotone in x_i, so a box of states is a box of angles. cos and sin have exact ranges over an
  angle interval, and each product's range is the exact product of independent intervals. Two
  enclosures of the sum are intersected: the natural one (term by term) and the mean-value one,
  <Z>(phi_m) + sum_i [d<Z>/dphi_i](box) [phi_i - phi_m,i], whose overestimate shrinks with the
  square of the box's width. eq. 15's squashing is monotone (`lqrl.policies.base.squash`);
- the MLP: interval bound propagation, layer by layer (|W| times the radius; tanh is monotone);
- a controller with its own `enclose` (`Enclosable`): that, e.g. an SB3 agent's actor by
  interval bound propagation (`propagate`).

The closed loop clips u to the plant's limits and, with the shield, takes the minimum with the
barrier's ceiling: where `lqrl.shield.Barrier.ceiling_at_least` proves the ceiling above the
box's least u, the shield cannot lower it; elsewhere it may brake down to -ego_decel. All
of it is float64 (a float32 agent is verified as its float64 copy, from which it differs by
float32 round-off); an outward margin of `MARGIN` (relative) covers round-off.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from lqrl.control import LinearController, ZeroController
from lqrl.control.base import MemorylessController
from lqrl.errors import InputError
from lqrl.policies import LearnedPolicy, MLPPolicy, QuantumPolicy
from lqrl.policies.base import squash
from lqrl.quantum import fourier_coefficients
from lqrl.shield import Shield

__all__ = [
    "MARGIN",
    "MONOTONE",
    "ClosedLoop",
    "Enclosable",
    "Enclosure",
    "enclosure",
    "interval_product",
    "propagate",
]

F64 = torch.float64

MARGIN = 1e-12
"""Relative outward margin on every enclosure, for float64 round-off."""


class Enclosure(Protocol):
    """u_lo, u_hi [N] bounding a controller's unclipped output over boxes lo, hi [N, 3]."""

    def __call__(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]: ...


def interval_product(
    a_lo: Tensor, a_hi: Tensor, b_lo: Tensor, b_hi: Tensor
) -> tuple[Tensor, Tensor]:
    """The exact range of a b for independent a in [a_lo, a_hi], b in [b_lo, b_hi]."""
    corners = torch.stack((a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi))
    return corners.min(0).values, corners.max(0).values


def cos_sin_range(lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(cos_lo, cos_hi, sin_lo, sin_hi) over angle intervals [lo, hi] within [-2 pi, 2 pi]."""
    cos_ends = torch.stack((torch.cos(lo), torch.cos(hi)))
    sin_ends = torch.stack((torch.sin(lo), torch.sin(hi)))
    cos_lo, cos_hi = cos_ends.min(0).values, cos_ends.max(0).values
    sin_lo, sin_hi = sin_ends.min(0).values, sin_ends.max(0).values
    for k in range(-4, 5):
        angle = k * math.pi / 2
        inside = (lo <= angle) & (angle <= hi)
        if k % 4 == 0:
            cos_hi = torch.where(inside, torch.ones_like(cos_hi), cos_hi)
        elif k % 4 == 2:
            cos_lo = torch.where(inside, -torch.ones_like(cos_lo), cos_lo)
        elif k % 4 == 1:
            sin_hi = torch.where(inside, torch.ones_like(sin_hi), sin_hi)
        else:
            sin_lo = torch.where(inside, -torch.ones_like(sin_lo), sin_lo)
    return cos_lo, cos_hi, sin_lo, sin_hi


def _widen(lo: Tensor, hi: Tensor, scale: float) -> tuple[Tensor, Tensor]:
    pad = MARGIN * (scale + lo.abs().clamp(min=hi.abs()))
    return lo - pad, hi + pad


@dataclass(frozen=True)
class LinearEnclosure:
    """u = k_z z + k_vr v_r, exact over a box."""

    k_z: float
    k_vr: float

    def __call__(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        gains = torch.tensor([self.k_z, self.k_vr, 0.0], dtype=F64)
        low = torch.where(gains >= 0, lo, hi) @ gains
        high = torch.where(gains >= 0, hi, lo) @ gains
        return _widen(low, high, 1.0)


@dataclass(frozen=True)
class QuantumEnclosure:
    """eq. 14-15 over a box, through the circuit's closed form (see the module docstring)."""

    coefficients: Tensor
    scale: Tensor
    amplitude: float
    s: float
    b: float
    u_min: float
    u_max: float
    overshoot: float

    @classmethod
    def of(cls, policy: QuantumPolicy) -> QuantumEnclosure:
        vqc = policy.vqc
        if vqc.noise is not None:
            raise InputError(
                "verify: the circuit runs under noise (execution.noise); the certificate is "
                "for the exact circuit (leave execution.noise unset)"
            )
        try:
            coefficients = fourier_coefficients(vqc.spec, vqc.weights.detach().to(F64))
        except ValueError as err:
            raise InputError(f"verify: {err}") from None
        return cls(
            coefficients=coefficients,
            scale=vqc.input_scale.detach().to(F64),
            amplitude=vqc.encoding_scale,
            s=float(policy.s.detach()),
            b=float(policy.b.detach()),
            u_min=policy.u_min,
            u_max=policy.u_max,
            overshoot=policy.overshoot,
        )

    def angles(self, x: Tensor) -> Tensor:
        """phi = a tanh(x / scale) [rad], monotone in each component."""
        return self.amplitude * torch.tanh(x / self.scale)

    def readout(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """<Z> over the boxes, the natural and the mean-value enclosures intersected."""
        p_lo, p_hi = self.angles(lo), self.angles(hi)
        mid = 0.5 * (p_lo + p_hi)
        c_lo, c_hi, s_lo, s_hi = cos_sin_range(p_lo, p_hi)
        one = torch.ones_like(p_lo)
        # f_k(phi_i) ranges [N, qubit, k] and their derivatives' (1' = 0, cos' = -sin, sin' = cos).
        f_lo, f_hi = torch.stack((one, c_lo, s_lo), -1), torch.stack((one, c_hi, s_hi), -1)
        zero = torch.zeros_like(p_lo)
        d_lo, d_hi = torch.stack((zero, -s_hi, c_lo), -1), torch.stack((zero, -s_lo, c_hi), -1)
        t = self.coefficients
        natural = _sum_of_products(t, f_lo, f_hi)
        at_mid = _sum_of_products(t, *_point(mid))
        center = at_mid[0]
        radius = torch.zeros_like(center)
        for i in range(3):
            g_lo, g_hi = f_lo.clone(), f_hi.clone()
            g_lo[:, i], g_hi[:, i] = d_lo[:, i], d_hi[:, i]
            slope_lo, slope_hi = _sum_of_products(t, g_lo, g_hi)
            steep = torch.maximum(slope_lo.abs(), slope_hi.abs())
            radius = radius + steep * 0.5 * (p_hi[:, i] - p_lo[:, i])
        low = torch.maximum(natural[0], center - radius)
        high = torch.minimum(natural[1], center + radius)
        return _widen(low, high, float(t.abs().sum()))

    def __call__(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        z_lo, z_hi = self.readout(lo, hi)
        a = torch.stack((self.s * z_lo + self.b, self.s * z_hi + self.b))
        a_lo, a_hi = a.min(0).values, a.max(0).values
        u_lo = squash(a_lo, self.u_min, self.u_max, self.overshoot)
        u_hi = squash(a_hi, self.u_min, self.u_max, self.overshoot)
        return _widen(u_lo, u_hi, abs(self.u_max) + abs(self.u_min))


def _point(phi: Tensor) -> tuple[Tensor, Tensor]:
    f = torch.stack((torch.ones_like(phi), torch.cos(phi), torch.sin(phi)), -1)
    return f, f


def _sum_of_products(t: Tensor, f_lo: Tensor, f_hi: Tensor) -> tuple[Tensor, Tensor]:
    """The range of sum_k t_k prod_i f_i,k_i over independent f_i,k in [f_lo, f_hi] [N, n, 3],
    each product exact, the sum term by term."""
    n = f_lo.shape[1]
    lo, hi = f_lo[:, 0], f_hi[:, 0]
    for i in range(1, n):
        shape = (lo.shape[0], *([3] * i), 1)
        other = (lo.shape[0], *([1] * i), 3)
        lo, hi = interval_product(
            lo.reshape(shape),
            hi.reshape(shape),
            f_lo[:, i].reshape(other),
            f_hi[:, i].reshape(other),
        )
    lo, hi = lo.reshape(lo.shape[0], -1), hi.reshape(hi.shape[0], -1)
    coef = t.reshape(-1)
    low = torch.where(coef >= 0, coef * lo, coef * hi).sum(-1)
    high = torch.where(coef >= 0, coef * hi, coef * lo).sum(-1)
    return low, high


@dataclass(frozen=True)
class MLPEnclosure:
    """The MLP by interval bound propagation (`propagate`), then eq. 15's monotone squashing."""

    layers: tuple[torch.nn.Module, ...]
    scale: Tensor
    u_min: float
    u_max: float
    overshoot: float

    @classmethod
    def of(cls, policy: MLPPolicy) -> MLPEnclosure:
        scale = policy.input_scale.detach().to(F64)
        return cls(tuple(policy.net), scale, policy.u_min, policy.u_max, policy.overshoot)

    def __call__(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        with torch.no_grad():
            a_lo, a_hi = propagate(self.layers, lo / self.scale, hi / self.scale)
        u_lo = squash(a_lo[:, 0], self.u_min, self.u_max, self.overshoot)
        u_hi = squash(a_hi[:, 0], self.u_min, self.u_max, self.overshoot)
        return _widen(u_lo, u_hi, abs(self.u_max) + abs(self.u_min))


@runtime_checkable
class Enclosable(Protocol):
    """A controller that bounds its own u over boxes: `enclose(lo, hi)` -> (u_lo, u_hi) [N]
    for boxes lo, hi [N, 3], sound over each whole box (e.g. a trained SB3 agent,
    `lqrl.baselines.BaselinePolicy`)."""

    def enclose(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]: ...


MONOTONE = (torch.nn.ReLU, torch.nn.Tanh, torch.nn.Identity, torch.nn.Flatten)
"""Elementwise non-decreasing layers: a box's image is the box of its corners' images."""


def propagate(layers: Sequence[torch.nn.Module], lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """Interval bound propagation of boxes lo, hi [N, d] through Linear layers (|W| times the
    radius, in float64) and elementwise non-decreasing ones (`MONOTONE`); any other layer is
    an `InputError`."""
    center, radius = 0.5 * (lo + hi), 0.5 * (hi - lo)
    for layer in layers:
        if isinstance(layer, torch.nn.Linear):
            weight = layer.weight.detach().to(F64)
            bias = layer.bias.detach().to(F64) if layer.bias is not None else 0.0
            center, radius = center @ weight.T + bias, radius @ weight.abs().T
        elif isinstance(layer, MONOTONE):
            low, high = layer(center - radius), layer(center + radius)
            center, radius = 0.5 * (low + high), 0.5 * (high - low)
        else:
            raise InputError(f"verify: no interval rule for a {type(layer).__name__} layer")
    return center - radius, center + radius


def enclosure(controller: MemorylessController) -> Enclosure:
    """The enclosure of a memoryless controller's u; anything else is an `InputError`."""
    if isinstance(controller, Enclosable):
        return controller.enclose
    if isinstance(controller, QuantumPolicy):
        return QuantumEnclosure.of(controller)
    if isinstance(controller, MLPPolicy):
        return MLPEnclosure.of(controller)
    if isinstance(controller, LinearController):
        return LinearEnclosure(float(controller.k_z), float(controller.k_vr))
    if isinstance(controller, ZeroController):
        return LinearEnclosure(0.0, 0.0)
    raise InputError(
        f"verify: no enclosure for {type(controller).__name__}; it takes a memoryless "
        "controller (zero, cth, lqr) or a trained agent"
    )


@dataclass(frozen=True)
class ClosedLoop:
    """The control the plant applies at state x: the controller's u clipped to [u_min, u_max],
    then, with `shield`, the barrier's minimum (the Lyapunov clamp is not supported)."""

    controller: MemorylessController
    bounds: Enclosure
    u_min: float
    u_max: float
    shield: Shield | None = None

    @classmethod
    def build(
        cls,
        controller: MemorylessController,
        u_min: float,
        u_max: float,
        shield: Shield | None = None,
    ) -> ClosedLoop:
        if shield is not None and shield.decrease:
            raise InputError(
                "verify --shield: the Lyapunov clamp (lyapunov.shield.decrease=true) has no "
                "enclosure here; verify the barrier shield (decrease=false)"
            )
        if isinstance(controller, LearnedPolicy) and controller.dtype != F64:
            # The enclosures hold the weights in float64; so does the exact evaluation, so
            # that both are of one function.
            controller = copy.deepcopy(controller).to(F64)
        if getattr(getattr(controller, "vqc", None), "sampled", False):
            # The certificate is of the circuit's expectation, which finite shots estimate.
            controller = copy.deepcopy(controller)
            controller.vqc.shots = controller.vqc.aer = None
        return cls(controller, enclosure(controller), u_min, u_max, shield)

    def point(self, x: Tensor) -> Tensor:
        """u [N] at states x [N, 3] (float64), exactly as the plant applies it at a_l = 0."""
        with torch.no_grad():
            u = self.controller(x.to(F64))
        u = torch.clamp(u, self.u_min, self.u_max)
        if self.shield is not None:
            u = self.shield.project(x, u, torch.zeros_like(u)).u
        return u

    def __call__(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """u_lo, u_hi [N] over boxes lo, hi [N, 3]."""
        u_lo, u_hi = self.bounds(lo, hi)
        u_lo = torch.clamp(u_lo, self.u_min, self.u_max)
        u_hi = torch.clamp(u_hi, self.u_min, self.u_max)
        if self.shield is not None:
            # The shield gives min(u, ceiling): u_hi stays an upper bound, and u_lo stays the
            # lower one wherever the ceiling is at least u_lo over the whole box; elsewhere the
            # ceiling may brake as hard as the ego can.
            held = self.shield.barrier.ceiling_at_least(lo, hi, u_lo)
            u_lo = torch.where(held, u_lo, torch.full_like(u_lo, -self.shield.ego_decel))
        return u_lo, u_hi
