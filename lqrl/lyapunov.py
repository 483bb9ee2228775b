"""Lyapunov candidates (eq. 5-8): the paper's, and a certified one for the LQR closed loop.

States are tensors `x[..., 3] = (z, v_r, v_e)` (eq. 1): spacing error z [m], relative speed
v_r = v_l - v_e [m/s], ego speed v_e [m/s]; u and a_l are accelerations [m/s^2] shaped `x[..., 0]`.

A candidate gives V(x) and its gradient; its derivative along the plant follows from the one
model of the dynamics, V_dot = grad V . (f(x, a_l) + g u) (`lqrl.envs.dynamics`), so it is
affine in u, which is what makes the shield a closed form. Two candidates share this interface:

- `PaperCandidate`, exactly as written: V = 1/2 (z^2 + beta v_r^2 + gamma v_e^2) (eq. 5), whence
  V_dot = z (v_r - h u) + beta v_r (a_l - u) + gamma v_e u (eq. 6), condition V_dot <= -c V
  (eq. 7), penalty lambda max(0, V_dot + c V) (eq. 8). It cannot decay while following a moving
  lead: at z = v_r = 0 it is still 1/2 gamma v_e^2 > 0, and V_dot <= -c V there asks for braking
  u <= -c v_e / 2.
- `CertifiedCandidate` on the error coordinates e = (z, v_r): V = e^T P e, with the input-to-state
  condition V_dot + c V <= sigma a_l^2 that the LQR closed loop provably satisfies (derivation in
  its docstring).

On a plant whose actuator lags or delays the command (`lqrl.envs.vehicle`), (z, v_r) is not the
plant's state: `AugmentedCandidate` is V = xi^T P xi on the augmented state xi = (z, v_r, a,
u_{k-1}, ..., u_{k-L}) of `lqrl.control.lqr.vehicle_matrices`, certified in the same ISS form for
the best linear law on what a policy sees; `lqrl.verify` proves where it decreases. It is not a
`Candidate` (its V is not a function of x = (z, v_r, v_e)).

The candidates are torch, batched, any dtype and device, differentiable in x and u; the certified
one's 2x2 linear algebra is scipy's, in float64.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg
import scipy.optimize
import torch
from torch import Tensor

from lqrl.control.lqr import LQR, VehicleLQR, vehicle_matrices
from lqrl.envs.dynamics import Components, ErrorDynamics, dot
from lqrl.envs.vehicle import Actuator
from lqrl.errors import InputError

__all__ = [
    "SIGMA_SLACK",
    "AugmentedCandidate",
    "Candidate",
    "CertifiedCandidate",
    "Judges",
    "PaperCandidate",
    "stability_penalty",
    "static_gain",
]


ROUND_OFF = 1e-9
"""The relative tolerance of `Candidate.meets`."""


def stability_penalty(
    value: Tensor, derivative: Tensor, c: float, lam: float, budget: Tensor | float = 0.0
) -> Tensor:
    """L_stab = lambda max(0, V_dot + c V - budget) (eq. 8 with budget 0)."""
    return lam * torch.relu(derivative + c * value - budget)


class Candidate:
    """A Lyapunov candidate V on the plant of `dynamics`, with decay rate c [1/s] and penalty
    weight lambda.

    Subclasses give `value`, `gradient` (dV/dx) and `budget` (the right-hand side the decrease
    condition V_dot + c V <= budget(a_l) allows); the rest follows from them and the dynamics.
    """

    dynamics: ErrorDynamics
    c: float
    lam: float

    def value(self, x: Tensor) -> Tensor:
        """V(x)."""
        raise NotImplementedError

    def gradient(self, x: Tensor) -> Components:
        """dV/dx at x by component (z, v_r, v_e); a constant component is a float."""
        raise NotImplementedError

    def budget(self, a_l: Tensor) -> Tensor:
        """What V_dot + c V may reach: 0 for exact decay, sigma a_l^2 in ISS form."""
        raise NotImplementedError

    def affine_derivative(self, x: Tensor, a_l: Tensor) -> tuple[Tensor, Tensor]:
        """(a, b) with V_dot(x, u, a_l) = a + b u along the plant (eq. 2-4)."""
        grad = self.gradient(x)
        offset = dot(grad, self.dynamics.drift(x, a_l))
        slope = dot(grad, self.dynamics.input_gain())
        shape = x[..., 0]
        return (
            offset if isinstance(offset, Tensor) else torch.full_like(shape, offset),
            slope if isinstance(slope, Tensor) else torch.full_like(shape, slope),
        )

    def derivative(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor:
        """V_dot(x, u, a_l) along the plant (eq. 2-4; eq. 6 for the paper's V)."""
        offset, slope = self.affine_derivative(x, a_l)
        return offset + slope * u

    def penalty(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor:
        """lambda max(0, V_dot + c V - budget(a_l)) (eq. 8)."""
        return self.penalty_of(self.value(x), self.derivative(x, u, a_l), a_l)

    def penalty_of(self, value: Tensor, derivative: Tensor, a_l: Tensor) -> Tensor:
        """The penalty (eq. 8) of given V and V_dot."""
        return stability_penalty(value, derivative, self.c, self.lam, self.budget(a_l))

    def meets(self, value: Tensor, derivative: Tensor, a_l: Tensor) -> Tensor:
        """Whether V_dot + c V <= budget(a_l) holds for given V, V_dot and a_l (bool), up to
        round-off: a control the shield put on the condition's edge meets it, whichever way
        the last bit falls (a relative 1e-9 of the terms' size)."""
        decay, budget = self.c * value, self.budget(a_l)
        slack = ROUND_OFF * (derivative.abs() + decay.abs() + budget.abs())
        return derivative + decay - budget <= slack

    def decreasing(self, x: Tensor, u: Tensor, a_l: Tensor) -> Tensor:
        """Whether the decrease condition holds at (x, u, a_l) (bool)."""
        return self.meets(self.value(x), self.derivative(x, u, a_l), a_l)


@dataclass(frozen=True)
class PaperCandidate(Candidate):
    """The paper's V (eq. 5-8), verbatim; its budget is 0 (exact decay V_dot <= -c V).

    beta and gamma are the weights of v_r^2 and v_e^2 [s^0], so V is in m^2.
    """

    dynamics: ErrorDynamics
    beta: float
    gamma: float
    c: float
    lam: float

    def value(self, x: Tensor) -> Tensor:
        z, v_r, v_e = x.unbind(-1)
        return 0.5 * (z**2 + self.beta * v_r**2 + self.gamma * v_e**2)

    def gradient(self, x: Tensor) -> Components:
        z, v_r, v_e = x.unbind(-1)
        return z, self.beta * v_r, self.gamma * v_e

    def budget(self, a_l: Tensor) -> Tensor:
        return torch.zeros_like(a_l)


@dataclass(frozen=True)
class CertifiedCandidate(Candidate):
    """V = e^T P e on e = (z, v_r), certified for the LQR closed loop in ISS form.

    Dynamics e_dot = A e + B u + E a_l (eq. 2-3, `ErrorDynamics.error_matrices`). The reference
    is the LQR u = K e (`lqrl.control.lqr.LQR`), A_cl = A + B K Hurwitz, and P solves
    A_cl^T P + P A_cl = -Q_L with Q_L = Q + K^T R K (the LQR's stage cost). Then for any u,
    V_dot = 2 e^T P (A e + B u + E a_l) -- affine in u -- and along u = K e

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

    dynamics: ErrorDynamics
    p: tuple[float, float, float]
    sigma: float
    gain: tuple[float, float]
    c: float
    lam: float

    @classmethod
    def for_lqr(cls, dynamics: ErrorDynamics, lqr: LQR, c: float, lam: float) -> CertifiedCandidate:
        """The candidate certifying `lqr`'s closed loop at decay rate c [1/s]; a c the closed
        loop cannot certify is an `InputError` naming `lyapunov.c` and its bound."""
        a, b, e = dynamics.error_matrices()
        k = lqr.gain
        # Hurwitz: the discrete LQR puts I + dt A_cl's eigenvalues inside the unit circle.
        a_cl = a + b @ k
        q_l = lqr.q + lqr.r * k.T @ k
        p = scipy.linalg.solve_continuous_lyapunov(a_cl.T, -q_l)
        p = 0.5 * (p + p.T)
        c_max = float(np.min(np.linalg.eigvals(np.linalg.solve(p, q_l)).real))
        if c >= c_max:
            raise InputError(
                f"lyapunov.c = {c} is too fast for the certified candidate: must be < "
                f"{c_max:.4g} 1/s (the LQR closed loop's decay rate measured by V = e^T P e)"
            )
        w = p @ e
        sigma = float((w.T @ np.linalg.solve(q_l - c * p, w))[0, 0])
        return cls(
            dynamics=dynamics,
            p=(float(p[0, 0]), float(p[0, 1]), float(p[1, 1])),
            sigma=sigma,
            gain=(lqr.k_z, lqr.k_vr),
            c=c,
            lam=lam,
        )

    def value(self, x: Tensor) -> Tensor:
        z, v_r, _ = x.unbind(-1)
        p11, p12, p22 = self.p
        return p11 * z**2 + 2.0 * p12 * z * v_r + p22 * v_r**2

    def gradient(self, x: Tensor) -> Components:
        z, v_r, _ = x.unbind(-1)
        p11, p12, p22 = self.p
        return 2.0 * (p11 * z + p12 * v_r), 2.0 * (p12 * z + p22 * v_r), 0.0

    def budget(self, a_l: Tensor) -> Tensor:
        return self.sigma * a_l**2


SIGMA_SLACK = 2.0
"""sigma of `AugmentedCandidate` over the reference law's exact worst case (its docstring)."""


def static_gain(
    a: np.ndarray, b: np.ndarray, e: np.ndarray, q: np.ndarray, r: float, starts: list[np.ndarray]
) -> np.ndarray:
    """The static law u = k_z z + k_vr v_r [1/s^2, 1/s] on the first two states of the discrete
    model xi' = A xi + B u + E a_l that minimises the stationary mean of the stage cost
    xi^T Q xi + r u^2 when a_l is unit white noise: J(K) = trace(P_K E E^T), with
    P_K = A_K^T P_K A_K + Q + r K^T K and A_K = A + B K (the H2-optimal static output feedback;
    for a full-state model it is the LQR's gain). Nelder-Mead over (k_z, k_vr) from the best
    stabilising gain of `starts` ([2] each); returns K [1, n]. No stabilising start is an
    `InputError`."""
    n = a.shape[0]
    noise = e @ e.T

    def gain(k: np.ndarray) -> np.ndarray:
        full = np.zeros((1, n))
        full[0, :2] = k
        return full

    def cost(k: np.ndarray) -> float:
        full = gain(k)
        closed = a + b @ full
        if np.abs(np.linalg.eigvals(closed)).max() >= 1.0:
            return math.inf
        p = scipy.linalg.solve_discrete_lyapunov(closed.T, q + r * full.T @ full)
        return float(np.trace(p @ noise))

    costs = [cost(k) for k in starts]
    if not np.isfinite(min(costs)):
        raise InputError(
            "verify: no static law on (z, v_r) from the LQR's gains stabilises this plant's "
            "actuator (plant.actuator); its certificate needs one"
        )
    start = starts[int(np.argmin(costs))]
    found = scipy.optimize.minimize(
        cost,
        start,
        method="Nelder-Mead",
        options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 4000},
    )
    return gain(found.x if found.fun <= min(costs) else start)


@dataclass(frozen=True)
class AugmentedCandidate:
    """V = xi^T P xi on the augmented state xi = (z, v_r, a, u_{k-1}, ..., u_{k-L}) [m, m/s,
    m/s^2, ...] of a plant whose actuator lags (tau) and delays (L queued commands) the
    command, certified in ISS form for a memoryless reference law.

    Model. The plant's one step is exact and linear on xi (`lqrl.control.lqr.vehicle_matrices`:
    the lag's exact zero-order hold, the delay as the queue of past commands, the gap's Euler
    step), xi' = A_d xi + B_d u + E_d a_l, while the actuator's target stays inside its reach.
    Its rate over a step, xi_dot = (xi' - xi) / dt = A xi + B u + E a_l with
    A = (A_d - I) / dt, B = B_d / dt, E = E_d / dt (`matrices`), is the model of both
    conditions (`lqrl.verify.augmented`): on the ideal actuator it is eq. 2-3 itself, as the
    Euler plant's step is. (The lag's and kinematics' own derivative with the queue held cannot
    serve: the queue does not move within a step, so V could not fall at a state where only the
    queue is non-zero.)

    Reference law. A policy sees (z, v_r, v_e), not the actuator's state, and a V built for the
    LQR of the augmented model (`VehicleLQR`, which feeds back a and the queue) asks for that
    feedback: along every linear law on (z, v_r) tried its V grows near the equilibrium. The
    reference is therefore the best law on what a policy sees, u = K xi with K = (k_z, k_vr,
    0, ..., 0), `static_gain` for the reward's stage cost w_z z^2 + w_a u^2 (the H2-optimal
    static output feedback, from the augmented LQR's (z, v_r) gains or the ideal LQR's).

    Candidate. A_cl = A + B K is Hurwitz (A_d + B_d K is Schur), and P solves
    A_cl^T P + P A_cl = -Q_L with Q_L = diag(w_z, 0, w_a, ..., w_a) + w_a K^T K: the stage
    cost, the actuator's acceleration and queued commands charged as commands are (on
    (z, v_r) it is `CertifiedCandidate`'s Q + K^T R K). Along u = K xi, Young's inequality
    gives, as for `CertifiedCandidate`,

        V_dot + c V <= sigma a_l^2,   sigma = w^T (Q_L - c P)^-1 w,   w = P E,

    at every state, for c below the smallest eigenvalue of P^-1 Q_L; the same bound plus
    E_d^T P E_d / dt is the exact worst case of the plant's one-step decrease. Both are met
    with equality along a ray xi = a_l x* whose V reaches tens of a_l^2 (the actuator's
    directions are weakly charged), so a law other than the reference would fail there far
    from the equilibrium, which no excluded core covers: the certificate asks for
    sigma = `SIGMA_SLACK` times that worst case, an ISS gain twice the reference's, which
    leaves the reference strict slack everywhere. Units: V [m^2 * P's scale], sigma
    [s^2 * same].
    """

    a: np.ndarray
    b: np.ndarray
    e: np.ndarray
    p: np.ndarray
    sigma: float
    gain: np.ndarray
    c: float
    dt: float
    actuator: Actuator

    @classmethod
    def for_actuator(
        cls,
        dynamics: ErrorDynamics,
        dt: float,
        actuator: Actuator,
        w_z: float,
        w_a: float,
        c: float,
        u_limits: tuple[float, float],
    ) -> AugmentedCandidate:
        """The candidate of the plant with `actuator` at step dt [s], the reward's weights and
        decay rate c [1/s]. Refused (`InputError`): drive and brake gains that differ (the step
        is then not linear), a reach the gained limits `u_limits` [m/s^2] leave, a c the
        reference loop cannot certify."""
        if actuator.drive_gain != actuator.brake_gain:
            raise InputError(
                "verify: the certificate needs plant.actuator.drive_gain = brake_gain (the "
                f"step is linear only then), got {actuator.drive_gain} and {actuator.brake_gain}"
            )
        gain = actuator.drive_gain
        lo, hi = sorted((gain * u_limits[0], gain * u_limits[1]))
        if lo < actuator.a_min or hi > actuator.a_max:
            raise InputError(
                f"verify: the gained limits [{lo:g}, {hi:g}] m/s^2 leave the actuator's reach "
                f"plant.actuator.a_min, a_max = [{actuator.a_min:g}, {actuator.a_max:g}]; the "
                "certificate's model is linear only inside it"
            )
        a_d, b_d, e_d = vehicle_matrices(dynamics, dt, actuator)
        n = a_d.shape[0]
        q = np.zeros((n, n))
        q[0, 0] = w_z
        starts = [VehicleLQR.design(dynamics, dt, w_z, w_a, actuator).gain[0, :2]]
        ideal = LQR.design(dynamics, dt, w_z, w_a)
        starts.append(np.array([ideal.k_z, ideal.k_vr]))
        k = static_gain(a_d, b_d, e_d, q, w_a, starts)
        closed = a_d + b_d @ k
        q_l = q + w_a * k.T @ k
        q_l[2:, 2:] += w_a * np.eye(n - 2)
        p = scipy.linalg.solve_discrete_lyapunov(closed.T, dt * q_l)
        p = 0.5 * (p + p.T)
        c_max = float(np.min(np.linalg.eigvals(np.linalg.solve(p, q_l)).real))
        if c >= c_max:
            raise InputError(
                f"lyapunov.c = {c} is too fast for the actuator's certified candidate: must be "
                f"< {c_max:.4g} 1/s (the reference loop's decay rate measured by V = xi^T P xi)"
            )
        w = closed.T @ p @ e_d / dt
        tight = float((w.T @ np.linalg.solve(q_l - c * p, w))[0, 0] + (e_d.T @ p @ e_d)[0, 0] / dt)
        sigma = SIGMA_SLACK * tight
        return cls(
            a=(a_d - np.eye(n)) / dt,
            b=b_d / dt,
            e=e_d / dt,
            p=p,
            sigma=sigma,
            gain=k[0],
            c=c,
            dt=dt,
            actuator=actuator,
        )

    @property
    def queue(self) -> int:
        """L, the past commands in xi."""
        return self.p.shape[0] - 3

    def value(self, xi: Tensor) -> Tensor:
        """V(xi) [N] at augmented states xi [N, n], in xi's dtype."""
        p = torch.as_tensor(self.p, dtype=xi.dtype, device=xi.device)
        return torch.einsum("ni,ij,nj->n", xi, p, xi)


class Judges:
    """The candidates a result is judged by: the plant's own (`own`, whose V and V_dot a
    trajectory logs) and, built on first use by `make(kind)`, the paper's and the certified one
    with the same constants, for decrease shares side by side."""

    def __init__(self, own: Candidate, make: Callable[[str], Candidate]) -> None:
        self.own = own
        self._make = make

    @cached_property
    def paper(self) -> Candidate:
        return self._make("paper")

    @cached_property
    def certified(self) -> Candidate:
        return self._make("certified")
