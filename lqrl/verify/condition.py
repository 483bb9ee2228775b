"""The certified candidate's decrease condition as one quadratic form, exact at a state and
bounded over a box.

On the error coordinates e = (z, v_r) with e_dot = A e + B u + E a_l (eq. 2-3) and
V = e^T P e (`lqrl.lyapunov.CertifiedCandidate`), the condition V_dot + c V <= sigma a_l^2 must
hold for every |a_l| <= A_max. Its worst case over a_l is

    F(e, u) = e^T S e + u b^T e + g u^2 + W(r^T e + s u),
    W(q) = max_{|a| <= A_max} (q a - k a^2),

and the condition holds at (e, u) iff F(e, u) <= 0. With A_max > 0 the bound is tight for the
LQR itself: along u = K e, F(e) = -e^T (M - w w^T / sigma) e with w = P E, a form whose null
direction is e = M^-1 w, so F = 0 on the segment of that line where the worst a_l = w^T e / sigma
stays within A_max, up to V = `tight` A_max^2. No bound can prove F <= 0 with room to spare
there; the discrete condition's disturbance term is larger still and the LQR fails it outright
in a neighbourhood of that size. `tight` is the largest V where the LQR's F can reach 0
(`_tight`), and the excluded core (`default_core`) covers it. Two conditions share the form:

- `continuous` (the one the penalty and the shield use, eq. 7-8 in ISS form):
  S = P A + A^T P + c P, b = 2 P B, g = 0, r = 2 P E, s = 0, k = sigma;
- `discrete` (the Euler plant's one-step decrease, (V(e + dt e_dot) - V(e)) / dt + c V <=
  sigma a_l^2): the continuous form plus dt e_dot^T P e_dot, i.e. S + dt A^T P A,
  b + 2 dt A^T P B, g = dt B^T P B, r = 2 (I + dt A^T) P E, s = 2 dt B^T P E,
  k = sigma - dt E^T P E. It is the plant's own step while neither car stops.

F is convex in u (g >= 0, W convex), so its maximum over an interval of u is at an end, and
around a box's centre m (half-widths h) a second-order bound holds for each fixed u:

    F(m + d, u) <= F(m, u) + |l|.h + sum_ij |S_ij| h_i h_j + (|r|.h)^2 / (4 k),
    l = 2 S m + u b + W'(q_m) r,

since W'' <= 1 / (2 k) (for k <= 0, W is A_max |q| - k A_max^2 and Lipschitz with A_max |r|).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor

from lqrl.lyapunov import CertifiedCandidate

__all__ = ["CONDITIONS", "DEFAULT_CORE", "ROUND_OFF", "Condition", "Witness"]

CONDITIONS: tuple[Literal["continuous", "discrete"], ...] = ("continuous", "discrete")
"""The two conditions, in report order."""

F64 = torch.float64

DEFAULT_CORE = 1e-2
"""The least rho_core (`lqrl.verify.region`): V < 0.01 is |z| < 0.21 m and |v_r| < 0.51 m/s for
the default candidate."""

ROUND_OFF = 1e-9
"""Relative slack on the verdicts, for float64 round-off: a box is verified when its bound is
below -ROUND_OFF times the terms' size, and a state is a counterexample when F exceeds it."""


class Witness(NamedTuple):
    """What a search at cells' centres found, tensors [N]: whether a state fails the condition
    there (`bad`: F above its round-off allowance, V at least the core), its level `v` and `f`
    = F, and the state [N, d] ((z, v_r, v_e), then the actuator's state where it has one)."""

    bad: Tensor
    v: Tensor
    f: Tensor
    state: Tensor


@dataclass(frozen=True)
class Condition:
    """F(e, u) of the module docstring for one candidate, disturbance bound and time model."""

    kind: Literal["continuous", "discrete"]
    p: np.ndarray
    s: np.ndarray
    b: np.ndarray
    g: float
    r: np.ndarray
    s_u: float
    k: float
    a_max: float
    tight: float

    @classmethod
    def of(
        cls,
        candidate: CertifiedCandidate,
        a_max: float = 0.0,
        kind: Literal["continuous", "discrete"] = "continuous",
        dt: float | None = None,
    ) -> Condition:
        """The condition of `candidate` for |a_l| <= a_max [m/s^2]; `discrete` needs dt [s]."""
        a, b, e = candidate.dynamics.error_matrices()
        p11, p12, p22 = candidate.p
        p = np.array([[p11, p12], [p12, p22]])
        w = p @ e
        s = p @ a + a.T @ p + candidate.c * p
        beta, r = 2.0 * p @ b, 2.0 * w
        g, s_u, k = 0.0, 0.0, candidate.sigma
        if kind == "discrete":
            if dt is None:
                raise ValueError("the discrete condition needs the plant's dt")
            s = s + dt * a.T @ p @ a
            beta = beta + 2.0 * dt * a.T @ p @ b
            g = float(dt * (b.T @ p @ b)[0, 0])
            r = 2.0 * (np.eye(2) + dt * a.T) @ w
            s_u = float(2.0 * dt * (b.T @ w)[0, 0])
            k = candidate.sigma - dt * float((e.T @ p @ e)[0, 0])
        s = 0.5 * (s + s.T)
        tight = _tight(p, s, beta[:, 0], g, r[:, 0], s_u, k, np.array(candidate.gain))
        return cls(kind, p, s, beta[:, 0], g, r[:, 0], s_u, k, float(a_max), tight)

    @property
    def default_core(self) -> float:
        """rho_core for this disturbance bound: `DEFAULT_CORE`, or twice the level up to which
        even the LQR meets the condition at best with equality (tight * A_max^2), if larger."""
        return max(DEFAULT_CORE, 2.0 * self.tight * self.a_max**2)

    def _w(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """W(q) and a (sub)gradient W'(q)."""
        cap = self.a_max
        if cap == 0.0:
            return torch.zeros_like(q), torch.zeros_like(q)
        if self.k > 0:
            a = torch.clamp(q / (2.0 * self.k), -cap, cap)
            return q * a - self.k * a**2, a
        return cap * q.abs() - self.k * cap**2, cap * torch.sign(q)

    def value(self, e: Tensor, u: Tensor) -> Tensor:
        """F(e, u) [N] at errors e [N, 2] and controls u [N] (<= 0: the condition holds), in
        e's dtype and on its device; differentiable in both."""
        s, b, r = (
            torch.as_tensor(m, dtype=e.dtype, device=e.device) for m in (self.s, self.b, self.r)
        )
        quad = torch.einsum("ni,ij,nj->n", e, s, e)
        w, _ = self._w(e @ r + self.s_u * u)
        return quad + u * (e @ b) + self.g * u**2 + w

    def size(self, e: Tensor, u: Tensor) -> Tensor:
        """The magnitude of F's terms at (e, u), the scale of `ROUND_OFF`."""
        s, b, r = (torch.as_tensor(m, dtype=F64) for m in (self.s, self.b, self.r))
        quad = torch.einsum("ni,ij,nj->n", e.abs(), s.abs(), e.abs())
        w, _ = self._w(e.abs() @ r.abs() + abs(self.s_u) * u.abs())
        return quad + u.abs() * (e.abs() @ b.abs()) + self.g * u**2 + w.abs()

    def upper(self, lo: Tensor, hi: Tensor, u_lo: Tensor, u_hi: Tensor) -> Tensor:
        """An upper bound [N] of F over boxes of errors lo, hi [N, 2] and u in [u_lo, u_hi],
        inflated by `ROUND_OFF` of the terms' size."""
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        s, b, r = (torch.as_tensor(m, dtype=F64) for m in (self.s, self.b, self.r))
        curvature = torch.einsum("ni,ij,nj->n", half, s.abs(), half)
        spread = half @ r.abs()
        best = None
        smooth = self.a_max > 0 and self.k > 0
        for u in (u_lo, u_hi):
            linear = 2.0 * mid @ s + u[:, None] * b
            if smooth:
                _, slope = self._w(mid @ r + self.s_u * u)
                linear = linear + slope[:, None] * r
            bound = self.value(mid, u) + (linear.abs() * half).sum(-1) + curvature
            if smooth:
                bound = bound + spread**2 / (4.0 * self.k)
            elif self.a_max > 0:
                # W = A |q| - k A^2 is only Lipschitz: its linearisation is no upper bound.
                bound = bound + self.a_max * spread
            bound = bound + ROUND_OFF * self.size(mid.abs() + half, u)
            best = bound if best is None else torch.maximum(best, bound)
        assert best is not None
        return best

    def bound(
        self, lo: Tensor, hi: Tensor, u_lo: Tensor, u_hi: Tensor, core: float, rho: float
    ) -> Tensor:
        """`upper` over boxes of errors lo, hi [N, 2] (the set's levels do not enter it)."""
        return self.upper(lo, hi, u_lo, u_hi)

    def witness(self, mid: Tensor, u: Tensor, core: float, rho: float) -> Witness:
        """F and V at the cells' centres mid [N, 3] under their controls u [N]."""
        f_mid = self.value(mid[:, :2], u)
        v_mid = self.level(mid[:, :2], mid[:, :2])[0]
        bad = (f_mid > ROUND_OFF * self.size(mid[:, :2], u)) & (v_mid >= core)
        return Witness(bad, v_mid, f_mid, mid)

    def proved_level(
        self,
        lo: Tensor,
        hi: Tensor,
        u_lo: Tensor,
        u_hi: Tensor,
        v_min: Tensor,
        core: float,
        rho: float,
    ) -> Tensor:
        """The level [N] below which unresolved cells (boxes of errors lo, hi [N, 2], least V
        `v_min`) hold nothing unproved: their least V (at least the core)."""
        return torch.clamp(v_min, min=core)

    @property
    def splitting(self) -> Condition:
        """The form `region`'s splitting rule reads: this one."""
        return self

    def extent(self, rho: float) -> tuple[float, float]:
        """The set's half-widths in z and v_r at level rho [m, m/s]."""
        inverse = torch.linalg.inv(torch.as_tensor(self.p, dtype=F64))
        return math.sqrt(rho * float(inverse[0, 0])), math.sqrt(rho * float(inverse[1, 1]))

    def area(self, rho: float, core: float) -> float:
        """The area of {core <= V < rho} [m^2/s]."""
        det = float(torch.linalg.det(torch.as_tensor(self.p, dtype=F64)))
        return math.pi * max(rho - core, 0.0) / math.sqrt(det)

    def sample(
        self,
        low: float,
        high: float,
        v_e: tuple[float, float],
        n: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """n states [n, 3] uniform over {low <= V < high} x [v_e lo, v_e hi] in m/s: with
        P = L L^T, V = |L^T e|^2, so e = L^-T r (cos t, sin t) with r^2 uniform in [low, high]
        and t uniform is uniform in area."""
        draw = torch.rand(n, 3, generator=generator, dtype=F64)
        chol = torch.linalg.cholesky(torch.as_tensor(self.p, dtype=F64))
        radius = (low + (high - low) * draw[:, 0]).sqrt()
        angle = 2.0 * torch.pi * draw[:, 1]
        unit = torch.stack((torch.cos(angle), torch.sin(angle)), -1) * radius[:, None]
        e = torch.linalg.solve_triangular(chol.T, unit.T, upper=True).T
        speed = v_e[0] + (v_e[1] - v_e[0]) * draw[:, 2]
        return torch.cat((e, speed[:, None]), -1)

    def level(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """(min, max) of V = e^T P e over boxes of errors lo, hi [N, 2], exactly: V is convex,
        so its maximum is at a corner and its minimum at 0 or on an edge."""
        p11, p12, p22 = self.p[0, 0], self.p[0, 1], self.p[1, 1]

        def v(z: Tensor, vr: Tensor) -> Tensor:
            return p11 * z**2 + 2.0 * p12 * z * vr + p22 * vr**2

        z_lo, vr_lo, z_hi, vr_hi = lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]
        corners = torch.stack((v(z_lo, vr_lo), v(z_lo, vr_hi), v(z_hi, vr_lo), v(z_hi, vr_hi)))
        edges = []
        for z in (z_lo, z_hi):
            edges.append(v(z, torch.clamp(-p12 * z / p22, vr_lo, vr_hi)))
        for vr in (vr_lo, vr_hi):
            edges.append(v(torch.clamp(-p12 * vr / p11, z_lo, z_hi), vr))
        inside = (z_lo <= 0) & (z_hi >= 0) & (vr_lo <= 0) & (vr_hi >= 0)
        low = torch.where(inside, torch.zeros_like(z_lo), torch.stack(edges).min(0).values)
        return low, corners.max(0).values


def _tight(
    p: np.ndarray,
    s: np.ndarray,
    b: np.ndarray,
    g: float,
    r: np.ndarray,
    s_u: float,
    k: float,
    gain: np.ndarray,
    directions: int = 20_000,
) -> float:
    """The largest V at which the LQR u = K e can fail F <= 0 when |a_l| <= 1 (it scales as
    A_max^2), or inf if it fails along some direction at any distance.

    Along u = K e, F(t d) = -m t^2 + W(t q) for a direction d with d^T P d = 1 and
    m = -d^T (S + sym(b K) + g K^T K) d, q = (r + s_u K)^T d. Where the worst a_l is inside
    [-1, 1], F = t^2 (q^2 / (4 k) - m), whose sign does not depend on t; past it,
    F = -m t^2 + |q| t - k, which is >= 0 up to its larger root. A fine sweep of directions
    stands in for the maximum over d (the core only states what is left out; soundness does
    not rest on it).
    """
    closed = s + 0.5 * (np.outer(b, gain) + np.outer(gain, b)) + g * np.outer(gain, gain)
    rq = r + s_u * gain
    if k <= 0 or np.linalg.eigvalsh(closed).max() >= 0:
        return float("inf")
    angle = np.linspace(0.0, np.pi, directions, endpoint=False)
    unit = np.stack((np.cos(angle), np.sin(angle)), -1)
    chol_t = np.linalg.cholesky(p).T
    d = np.linalg.solve(chol_t, unit.T).T
    # The direction that comes closest to failing, q^2 - 4 k m largest: the top eigenvector of
    # q q^T + 4 k closed in the metric P. Where that is 0 (the continuous condition: a null
    # line), F = 0 along it; a sweep alone would step past the line.
    form = np.outer(rq, rq) + 4.0 * k * closed
    inv = np.linalg.inv(chol_t)
    values, vectors = np.linalg.eigh(inv.T @ form @ inv)
    d = np.vstack((d, (inv @ vectors[:, -1])[None]))
    m = -np.einsum("ni,ij,nj->n", d, closed, d)
    q = np.abs(d @ rq)
    reach = q**2 - 4.0 * k * m
    scale = np.abs(form).max()
    reach[-1] = max(reach[-1], 0.0) if values[-1] >= -1e-9 * scale else reach[-1]
    t = (q + np.sqrt(np.clip(reach, 0.0, None))) / (2.0 * m)
    return float(np.max(np.where(reach >= 0.0, t, 0.0) ** 2))
