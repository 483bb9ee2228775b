"""Lyapunov candidates (eq. 5-8), the LQR reference they rest on, and the safety shield.

States are tensors `x[..., 3] = (z, v_r, v_e)` (eq. 1): spacing error z [m], relative speed
v_r = v_l - v_e [m/s], ego speed v_e [m/s]; u and a_l are accelerations [m/s^2] shaped `x[..., 0]`.

Two candidates share one interface (`value`, `affine_derivative`, `derivative`, `budget`,
`penalty`, `decreasing`):

- `PaperCandidate`, exactly as written: V = 1/2 (z^2 + beta v_r^2 + gamma v_e^2) (eq. 5),
  V_dot = z (v_r - h u) + beta v_r (a_l - u) + gamma v_e u (eq. 6), condition V_dot <= -c V
  (eq. 7), penalty lambda max(0, V_dot + c V) (eq. 8). It cannot decay while following a moving
  lead: at z = v_r = 0 it is still 1/2 gamma v_e^2 > 0, and V_dot <= -c V there asks for braking
  u <= -c v_e / 2.
- `CertifiedCandidate` on the error coordinates e = (z, v_r): V = e^T P e, with the input-to-state
  condition V_dot + c V <= sigma a_l^2 that the LQR closed loop provably satisfies (derivation in
  its docstring).

The linear algebra is numpy float64 on 2x2 matrices (closed forms and a Riccati iteration); the
candidates and the shield are torch, batched, any dtype and device, differentiable in x and u.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from lqrl.config import Config, LyapunovConfig, PlantConfig, RewardConfig, ShieldConfig
from lqrl.errors import InputError

__all__ = [
    "Candidate",
    "CertifiedCandidate",
    "PaperCandidate",
    "Shield",
    "ShieldResult",
    "continuous_lyapunov",
    "error_dynamics",
    "lqr_gain",
    "make_candidate",
    "paper_derivative",
    "paper_value",
    "solve_dare",
    "stability_penalty",
]


def error_dynamics(h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, E) of e_dot = A e + B u + E a_l on e = (z, v_r) (eq. 2-3), continuous time."""
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[-h], [-1.0]])
    e = np.array([[0.0], [1.0]])
    return a, b, e


def solve_dare(
    a: np.ndarray,
    b: np.ndarray,
    q: np.ndarray,
    r: np.ndarray,
    tol: float = 1e-13,
    max_iter: int = 200_000,
) -> np.ndarray:
    """Stabilising solution P of P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q.

    Value iteration from P = Q: each sweep is one more step of horizon, and it converges
    monotonically whenever (A, B) is stabilisable and (A, Q^1/2) detectable.
    """
    p = q.copy()
    for _ in range(max_iter):
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p_next = q + a.T @ p @ a - a.T @ p @ b @ gain
        p_next = 0.5 * (p_next + p_next.T)
        if np.max(np.abs(p_next - p)) <= tol * max(1.0, np.max(np.abs(p_next))):
            return p_next
        p = p_next
    raise RuntimeError(f"Riccati iteration did not converge in {max_iter} sweeps")


def lqr_gain(plant: PlantConfig, reward: RewardConfig) -> tuple[float, float]:
    """Gains (k_z, k_vr) of the discrete LQR u = k_z z + k_vr v_r, the optimal reference.

    The plant is eq. 2-3 Euler-discretised at dt (A_d = I + dt A, B_d = dt B; a_l is an
    exogenous disturbance the control cannot see), with the reward's stage cost
    w_z z^2 + w_a u^2 (eq. 9 with w_j = 0): Q = diag(w_z, 0), R = w_a. Scaling Q and R by dt
    (a cost integrated over time) leaves the gain unchanged, so the return convention -- a plain
    sum of r_t over steps -- is this LQR's objective exactly. Table III: (2.83, 0.76).
    """
    a, b, _ = error_dynamics(plant.h)
    a_d = np.eye(2) + plant.dt * a
    b_d = plant.dt * b
    q = np.diag([reward.w_z, 0.0])
    r = np.array([[reward.w_a]])
    p = solve_dare(a_d, b_d, q, r)
    k = -np.linalg.solve(r + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
    return float(k[0, 0]), float(k[0, 1])


def continuous_lyapunov(a: np.ndarray, q: np.ndarray) -> np.ndarray:
    """P solving A^T P + P A = -Q (Kronecker form; A small and Hurwitz)."""
    n = a.shape[0]
    eye = np.eye(n)
    lhs = np.kron(eye, a.T) + np.kron(a.T, eye)
    p = np.linalg.solve(lhs, -q.reshape(-1, order="F")).reshape(n, n, order="F")
    return 0.5 * (p + p.T)


def paper_value(x: Tensor, beta: float, gamma: float) -> Tensor:
    """V = 1/2 (z^2 + beta v_r^2 + gamma v_e^2) (eq. 5) [m^2 with beta, gamma in s^0]."""
    z, v_r, v_e = x.unbind(-1)
    return 0.5 * (z**2 + beta * v_r**2 + gamma * v_e**2)


def paper_derivative(
    x: Tensor, u: Tensor, a_l: Tensor, beta: float, gamma: float, h: float
) -> Tensor:
    """V_dot = z (v_r - h u) + beta v_r (a_l - u) + gamma v_e u (eq. 6) [m^2/s]."""
    z, v_r, v_e = x.unbind(-1)
    return z * (v_r - h * u) + beta * v_r * (a_l - u) + gamma * v_e * u


def stability_penalty(
    value: Tensor, derivative: Tensor, c: float, lam: float, budget: Tensor | float = 0.0
) -> Tensor:
    """L_stab = lambda max(0, V_dot + c V - budget) (eq. 8 with budget 0)."""
    return lam * torch.relu(derivative + c * value - budget)


class Candidate:
    """A Lyapunov candidate V whose derivative is affine in u: V_dot = a(x, a_l) + b(x) u.

    Subclasses give `value`, `affine_derivative` and `budget` (the right-hand side the decrease
    condition V_dot + c V <= budget(a_l) allows); the rest follows from them.
    """

    c: float
    lam: float

    def value(self, x: Tensor) -> Tensor:
        """V(x)."""
        raise NotImplementedError

    def affine_derivative(self, x: Tensor, a_l: Tensor) -> tuple[Tensor, Tensor]:
        """(a, b) with V_dot(x, u, a_l) = a + b u."""
        raise NotImplementedError

    def budget(self, a_l: Tensor) -> Tensor:
        """What V_dot + c V may reach: 0 for exact decay, sigma a_l^2 in ISS form."""
        raise NotImplementedError

    def derivative(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor:
        """V_dot(x, u, a_l) along the plant (eq. 2-4)."""
        offset, slope = self.affine_derivative(x, a_l)
        return offset + slope * u

    def penalty(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor:
        """lambda max(0, V_dot + c V - budget(a_l)) (eq. 8)."""
        return stability_penalty(
            self.value(x), self.derivative(x, u, a_l), self.c, self.lam, self.budget(a_l)
        )

    def decreasing(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor:
        """Whether the decrease condition V_dot + c V <= budget(a_l) holds (bool)."""
        return self.derivative(x, u, a_l) + self.c * self.value(x) <= self.budget(a_l)


@dataclass(frozen=True)
class PaperCandidate(Candidate):
    """The paper's V (eq. 5-8), verbatim; its budget is 0 (exact decay V_dot <= -c V)."""

    beta: float
    gamma: float
    h: float
    c: float
    lam: float

    def value(self, x: Tensor) -> Tensor:
        return paper_value(x, self.beta, self.gamma)

    def affine_derivative(self, x: Tensor, a_l: Tensor) -> tuple[Tensor, Tensor]:
        z, v_r, v_e = x.unbind(-1)
        offset = z * v_r + self.beta * v_r * a_l
        slope = -self.h * z - self.beta * v_r + self.gamma * v_e
        return offset, slope

    def budget(self, a_l: Tensor) -> Tensor:
        return torch.zeros_like(a_l)


@dataclass(frozen=True)
class CertifiedCandidate(Candidate):
    """V = e^T P e on e = (z, v_r), certified for the LQR closed loop in ISS form.

    Dynamics e_dot = A e + B u + E a_l with A = [[0, 1], [0, 0]], B = (-h, -1), E = (0, 1)
    (eq. 2-3). The reference is the LQR u = K e (`lqr_gain`), A_cl = A + B K Hurwitz, and P
    solves A_cl^T P + P A_cl = -Q_L with Q_L = Q + K^T R K (the LQR's stage cost). Then for any
    u, V_dot = 2 e^T P (A e + B u + E a_l) -- affine in u -- and along u = K e

        V_dot = -e^T Q_L e + 2 (E^T P e) a_l
             <= -e^T Q_L e + eps (E^T P e)^2 + a_l^2 / eps     (Young, any eps > 0),

    so V_dot + c V <= -e^T (M - eps w w^T) e + a_l^2 / eps with M = Q_L - c P, w = P E.
    M > 0 needs c below the smallest eigenvalue of P^-1 Q_L; the largest eps keeping
    M - eps w w^T >= 0 is 1 / (w^T M^-1 w), whence

        V_dot + c V <= sigma a_l^2,   sigma = w^T M^-1 w = E^T P (Q_L - c P)^-1 P E,

    at every state, as an algebraic identity of the continuous-time derivative (so it holds at
    every step of any discretisation while u = K e is not saturated). The lead's acceleration
    enters through E, where the control cannot cancel it, so exact decay near e = 0 is impossible:
    at e = 0, V = V_dot = 0 while a_l != 0. Units: V [m^2 * P's scale], sigma [s^2 * same].
    """

    p: tuple[float, float, float]
    sigma: float
    gain: tuple[float, float]
    h: float
    c: float
    lam: float

    @classmethod
    def from_config(cls, cfg: Config) -> CertifiedCandidate:
        """The candidate of the configured plant, reward weights (for the LQR), c and lambda."""
        if cfg.reward.w_a <= 0:
            # Without a control cost the LQR reference is deadbeat and P certifies no decay.
            raise InputError(
                "lyapunov.candidate=certified needs a control cost in its LQR reference: "
                f"reward.w_a must be > 0, got {cfg.reward.w_a}"
            )
        k_z, k_vr = lqr_gain(cfg.plant, cfg.reward)
        a, b, e = error_dynamics(cfg.plant.h)
        k = np.array([[k_z, k_vr]])
        a_cl = a + b @ k
        if np.max(np.linalg.eigvals(a_cl).real) >= 0:
            raise InputError(
                "lyapunov.candidate=certified needs a stabilising LQR reference: "
                "reward.w_z must be > 0"
            )
        q_l = np.diag([cfg.reward.w_z, 0.0]) + cfg.reward.w_a * k.T @ k
        p = continuous_lyapunov(a_cl, q_l)
        c = cfg.lyapunov.c
        c_max = float(np.min(np.linalg.eigvals(np.linalg.solve(p, q_l)).real))
        if c >= c_max:
            raise InputError(
                f"lyapunov.c = {c} is too fast for the certified candidate: must be < "
                f"{c_max:.4g} 1/s (the LQR closed loop's decay rate measured by V = e^T P e)"
            )
        w = p @ e
        sigma = float((w.T @ np.linalg.solve(q_l - c * p, w))[0, 0])
        return cls(
            p=(float(p[0, 0]), float(p[0, 1]), float(p[1, 1])),
            sigma=sigma,
            gain=(k_z, k_vr),
            h=cfg.plant.h,
            c=c,
            lam=cfg.lyapunov.lam,
        )

    def value(self, x: Tensor) -> Tensor:
        z, v_r, _ = x.unbind(-1)
        p11, p12, p22 = self.p
        return p11 * z**2 + 2.0 * p12 * z * v_r + p22 * v_r**2

    def affine_derivative(self, x: Tensor, a_l: Tensor) -> tuple[Tensor, Tensor]:
        z, v_r, _ = x.unbind(-1)
        p11, p12, p22 = self.p
        pe_z = p11 * z + p12 * v_r  # (P e)_1
        pe_v = p12 * z + p22 * v_r  # (P e)_2
        # 2 (P e)^T (A e + E a_l) with A e = (v_r, 0); and 2 (P e)^T B with B = (-h, -1).
        offset = 2.0 * (pe_z * v_r + pe_v * a_l)
        slope = -2.0 * (self.h * pe_z + pe_v)
        return offset, slope

    def budget(self, a_l: Tensor) -> Tensor:
        return self.sigma * a_l**2


def make_candidate(cfg: Config) -> Candidate:
    """The candidate `cfg.lyapunov.candidate` names."""
    lyap: LyapunovConfig = cfg.lyapunov
    if lyap.candidate == "certified":
        return CertifiedCandidate.from_config(cfg)
    return PaperCandidate(beta=lyap.beta, gamma=lyap.gamma, h=cfg.plant.h, c=lyap.c, lam=lyap.lam)


@dataclass(frozen=True)
class ShieldResult:
    """The shielded control and, per episode, whether all constraints were feasible and
    whether the shield changed the (limit-clipped) control."""

    u: Tensor
    feasible: Tensor
    active: Tensor


@dataclass(frozen=True)
class Shield:
    """Projects u onto {Lyapunov decrease} ∩ {collision barrier} ∩ [u_min, u_max], in closed form.

    With one input every constraint is an interval in u:

    - Lyapunov: V_dot = a + b u (eq. 6, or the certified form), so V_dot + c V <= budget(a_l) is
      b u <= budget - c V - a: a half-line when b != 0; when b = 0 it holds for every u or for
      none (then no u can help: it is dropped and reported infeasible).
    - Collision barrier on H(x) = d - d_min - g_e(v_e) + g_l(v_l), g(v) = v^2/(2 b) + v dt / 2,
      b_e = -u_min the ego's braking, b_l = `lead_decel` the hardest lead braking assumed.
      g is the stopping distance of the Euler plant, so with u = u_min and the lead braking at
      b_l, H is exactly invariant from step to step (up to a one-off dt^2 b_e / 8 when the ego
      comes to rest); H >= 0 with b_l >= b_e implies d >= d_min whenever v_e >= v_l, and the gap
      grows otherwise. Requiring H >= 0 at the next step against the worst-case lead speed
      max(v_l - dt b_l, 0) is g_e(v_e + dt u) <= S, i.e. u <= (r(S) - v_e) / dt with r the
      positive root; S < 0 makes it infeasible.

    Priority when they conflict: limits, then barrier (safety), then Lyapunov decrease: u is first
    clamped to the Lyapunov interval, then to [u_min, min(u_max, barrier bound)] -- the projection
    onto the intersection when it is non-empty, otherwise the safe control nearest to decrease.
    When even the barrier is infeasible the shield brakes at u_min. Differentiable almost
    everywhere (clamps with state-dependent bounds).
    """

    candidate: Candidate
    dt: float
    h: float
    d0: float
    u_min: float
    u_max: float
    d_min: float
    lead_decel: float

    @classmethod
    def from_config(cls, cfg: Config, candidate: Candidate) -> Shield:
        shield: ShieldConfig = cfg.lyapunov.shield
        plant = cfg.plant
        return cls(
            candidate=candidate,
            dt=plant.dt,
            h=plant.h,
            d0=plant.d0,
            u_min=plant.u_min,
            u_max=plant.u_max,
            d_min=shield.d_min,
            lead_decel=shield.lead_decel,
        )

    def barrier(self, x: Tensor) -> Tensor:
        """H(x) [m]: the gap left above d_min if both cars braked to a stop from now."""
        z, v_r, v_e = x.unbind(-1)
        d = z + self.d0 + self.h * v_e
        return d - self.d_min - self._stop_ego(v_e) + self._stop_lead(v_r + v_e)

    def _stop_ego(self, v: Tensor) -> Tensor:
        return v**2 / (-2.0 * self.u_min) + 0.5 * self.dt * v

    def _stop_lead(self, v: Tensor) -> Tensor:
        return v**2 / (2.0 * self.lead_decel) + 0.5 * self.dt * v

    def barrier_bound(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(upper bound on u, feasible within the braking limit) of the barrier at the next step."""
        z, v_r, v_e = x.unbind(-1)
        v_l = v_r + v_e
        dt, b_e = self.dt, -self.u_min
        d_next = z + self.d0 + self.h * v_e + dt * v_r
        v_l_next = torch.clamp(v_l - dt * self.lead_decel, min=0.0)
        s = d_next - self.d_min + self._stop_lead(v_l_next)
        feasible = s >= 0
        # g_e(v) = s  <=>  v = b_e (-dt/2 + sqrt(dt^2/4 + 2 s / b_e)); the floor keeps the
        # gradient finite where s < 0 (that branch is replaced below).
        root = b_e * (torch.sqrt(torch.clamp(dt**2 / 4 + 2.0 * s / b_e, min=1e-12)) - dt / 2)
        bound = torch.where(feasible, (root - v_e) / dt, torch.full_like(s, -math.inf))
        return bound, bound >= self.u_min

    def lyapunov_bounds(self, x: Tensor, a_l: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(lower, upper, feasible) of the interval where the decrease condition holds."""
        cand = self.candidate
        offset, slope = cand.affine_derivative(x, a_l)
        rhs = cand.budget(a_l) - cand.c * cand.value(x) - offset
        positive, negative = slope > 0, slope < 0
        safe_slope = torch.where(positive | negative, slope, torch.ones_like(slope))
        edge = rhs / safe_slope
        inf = torch.full_like(edge, math.inf)
        lower = torch.where(negative, edge, -inf)
        upper = torch.where(positive, edge, inf)
        feasible = positive | negative | (rhs >= 0)
        return lower, upper, feasible

    def project(self, x: Tensor, u: Tensor, a_l: Tensor) -> ShieldResult:
        """Shield the control u (already clipped to [u_min, u_max]) at state x, lead accel a_l."""
        lower, upper, lyap_ok = self.lyapunov_bounds(x, a_l)
        ceiling, barrier_ok = self.barrier_bound(x)
        ceiling = torch.clamp(ceiling, min=self.u_min, max=self.u_max)
        lyap_ok = lyap_ok & (lower <= ceiling) & (upper >= self.u_min)
        decreasing = torch.minimum(torch.maximum(u, lower), upper)
        safe = torch.minimum(torch.clamp(decreasing, min=self.u_min), ceiling)
        return ShieldResult(u=safe, feasible=lyap_ok & barrier_ok, active=safe != u)
