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

The candidates are torch, batched, any dtype and device, differentiable in x and u; the certified
one's 2x2 linear algebra is scipy's, in float64.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from lqrl.control.lqr import LQR
from lqrl.envs.dynamics import Components, ErrorDynamics, dot
from lqrl.errors import InputError

__all__ = ["Candidate", "CertifiedCandidate", "Judges", "PaperCandidate", "stability_penalty"]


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
