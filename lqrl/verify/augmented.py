"""The decrease condition of the actuator's certified candidate on the augmented state, bounded
over boxes of what the policy sees.

On a plant whose actuator lags and delays the command, the state is xi = (e, y): the errors
e = (z, v_r) and the actuator's state y = (a, u_{k-1}, ..., u_{k-L}) (the achieved acceleration
and the queue of past commands, `lqrl.lyapunov.AugmentedCandidate`). With the model's rate
xi_dot = A xi + B u + E a_l and V = xi^T P xi, the condition V_dot + c V <= sigma a_l^2 for every
|a_l| <= A_max is F(xi, u) <= 0 with F the quadratic form of `lqrl.verify.condition` on xi:

- `continuous`: V_dot = 2 xi^T P xi_dot, the derivative of V along the step's rate
  xi_dot = (xi_{k+1} - xi_k) / dt (on the ideal actuator: eq. 2-3, the existing condition);
- `discrete`: (V(xi_{k+1}) - V(xi_k)) / dt + c V <= sigma a_l^2, the plant's own step, exact
  (the lag's zero-order hold, the delay's queue; the gap's Euler step as the plant's) while the
  actuator's target stays inside its reach and neither car stops. It is the continuous form
  plus dt xi_dot^T P xi_dot, so it asks more.

The certificate is for exact sensors: the policy sees the true (z, v_r, v_e). Sensor errors are
what the robust shield covers (`lqrl.shield`), not this condition.

A memoryless policy's u depends on (z, v_r, v_e) only, so the partition needs boxes in those
three, and y enters F as a quadratic whose worst case over the level set has a closed-form
bound (the S-procedure): for any multiplier nu, on {core <= V < rho}

    F <= F - nu V + kappa(nu),   kappa = nu rho (nu >= 0), nu core (nu < 0),

and where H = S_yy - nu P_yy is negative definite (nu > nu_0, the largest eigenvalue of S_yy in
the metric P_yy; nu_0 < 0 for the reference loop), the supremum over every y of F - nu V at
given (e, u, a_l) is a quadratic in (e, u, a_l) again, the Schur complement of H:

    sup_y F(e, y, u) - nu V(e, y) = F_nu(e, u),
    S' = S_ee - nu P_ee + L^T N L,  b' = b_e + 2 L^T N l_u,  g' = g + l_u^T N l_u,
    r' = r_e + 2 L^T N l_a,  s' = s + 2 l_u^T N l_a,  k' = k - l_a^T N l_a,

with N = -H^-1, L = S_ye - nu P_ye, l_u = b_y / 2, l_a = r_y / 2: a 2-D form of `Condition`'s
shape (with k' <= 0, W is Lipschitz and bounded as there). In the eigenbasis of (S_yy, P_yy),
N = sum_j t_j t_j^T / (nu - lambda_j), so F_nu costs a few products for any nu. A cell's bound
is `Condition.upper`'s bound of F_nu over its (z, v_r) box plus kappa, at the nu a golden-section
search finds for that cell: sound for every nu, and at a point as tight as the best
single-constraint multiplier (the S-lemma). A cell is the cylinder of all y over its (z, v_r)
box, so its least V is that of the set's projection e^T P_s e, P_s = P_ee - P_ey P_yy^-1 P_ye,
and no cell lies inside the core. A counterexample is a state (e, y) at a cell's centre with V
in [core, rho) and F > 0: the failing y of least V there
(`AugmentedCondition.lowest_failure`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from lqrl.lyapunov import AugmentedCandidate
from lqrl.verify.condition import DEFAULT_CORE, ROUND_OFF, Condition, Witness

__all__ = ["AugmentedCondition", "Reduced", "Spectrum"]

F64 = torch.float64

SEARCH = (1e-4, 1e3, 16)
"""The multiplier's search per cell: nu = nu_0 + |nu_0| exp(s) (|nu_0| = 1 if nu_0 = 0), s in
[ln 1e-4, ln 1e3], golden-section steps."""


@dataclass(frozen=True)
class Spectrum:
    """What F_nu needs of the y-block, in the eigenbasis t_j (the columns of `vectors`
    [m, m]) of (S_yy, P_yy) (eigenvalues `lam` [m]; T^T P_yy T = I, T^T S_yy T = diag(lam)):
    `alpha` [m, 2] = S_ey t_j, `beta` [m, 2] = P_ey t_j, `tu` [m] = t_j^T l_u,
    `ta` [m] = t_j^T l_a."""

    vectors: np.ndarray
    lam: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    tu: np.ndarray
    ta: np.ndarray

    @property
    def nu_0(self) -> float:
        return float(self.lam.max())


class Reduced(NamedTuple):
    """F_nu's coefficients, float64 arrays [N] (one nu per cell): S' = [[s00, s01],
    [s01, s11]], b' = (b0, b1), g', r' = (r0, r1), s', k' (module docstring)."""

    s00: np.ndarray
    s01: np.ndarray
    s11: np.ndarray
    b0: np.ndarray
    b1: np.ndarray
    g: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    s_u: np.ndarray
    k: np.ndarray


@dataclass(frozen=True)
class AugmentedCondition:
    """F(xi, u) of the module docstring for one candidate, disturbance bound and time model:
    `form` on xi (n-D), `shadow` the 2-D form whose p is the projection P_s (for levels),
    `spectrum` the y-block's (for F_nu), and `gain` the reference law's."""

    kind: Literal["continuous", "discrete"]
    form: Condition
    shadow: Condition
    spectrum: Spectrum
    gain: np.ndarray
    tight: float

    @classmethod
    def of(
        cls,
        candidate: AugmentedCandidate,
        a_max: float = 0.0,
        kind: Literal["continuous", "discrete"] = "continuous",
        feedback: np.ndarray | None = None,
    ) -> AugmentedCondition:
        """The condition of `candidate` for |a_l| <= a_max [m/s^2]. With `feedback`, a law
        u = K xi + u' on the whole augmented state (K [n], e.g. `VehicleLQR`'s), K xi is
        folded into the form (S + sym(b K) + g K^T K, r + s K, b + 2 g K) and F is that of the
        residual u'; the law's own gain is then 0."""
        a, b, e, p, dt = candidate.a, candidate.b, candidate.e, candidate.p, candidate.dt
        n = p.shape[0]
        w = p @ e
        s = p @ a + a.T @ p + candidate.c * p
        beta, r = 2.0 * p @ b, 2.0 * w
        g, s_u, k = 0.0, 0.0, candidate.sigma
        if kind == "discrete":
            s = s + dt * a.T @ p @ a
            beta = beta + 2.0 * dt * a.T @ p @ b
            g = float(dt * (b.T @ p @ b)[0, 0])
            r = 2.0 * (np.eye(n) + dt * a.T) @ w
            s_u = float(2.0 * dt * (b.T @ w)[0, 0])
            k = candidate.sigma - dt * float((e.T @ p @ e)[0, 0])
        s = 0.5 * (s + s.T)
        beta, r = beta[:, 0], r[:, 0]
        gain = candidate.gain.copy()
        if feedback is not None:
            s = s + 0.5 * (np.outer(beta, feedback) + np.outer(feedback, beta))
            s = s + g * np.outer(feedback, feedback)
            r = r + s_u * feedback
            beta = beta + 2.0 * g * feedback
            gain = np.zeros(n)
        tight = _tight(p, s, beta, g, r, s_u, k, gain)
        form = Condition(kind, p, s, beta, g, r, s_u, k, float(a_max), tight)
        projection = p[:2, :2] - p[:2, 2:] @ np.linalg.solve(p[2:, 2:], p[2:, :2])
        projection = 0.5 * (projection + projection.T)
        shadow = Condition(kind, projection, s[:2, :2], beta[:2], g, r[:2], s_u, k, a_max, tight)
        lam, vectors = scipy.linalg.eigh(s[2:, 2:], p[2:, 2:])
        spectrum = Spectrum(
            vectors=vectors,
            lam=lam,
            alpha=(s[:2, 2:] @ vectors).T,
            beta=(p[:2, 2:] @ vectors).T,
            tu=vectors.T @ (0.5 * beta[2:]),
            ta=vectors.T @ (0.5 * r[2:]),
        )
        return cls(kind, form, shadow, spectrum, gain, tight)

    @property
    def a_max(self) -> float:
        return self.form.a_max

    @property
    def p(self) -> np.ndarray:
        """P [n, n]."""
        return self.form.p

    @property
    def default_core(self) -> float:
        """rho_core: `DEFAULT_CORE`, or twice the level up to which the reference law meets
        the condition at best with equality (tight * A_max^2), if larger."""
        return max(DEFAULT_CORE, 2.0 * self.tight * self.a_max**2)

    @property
    def splitting(self) -> Condition:
        """F_nu at nu = 0 (at nu_0 + |nu_0| where nu_0 >= 0), which `region`'s splitting rule
        reads."""
        nu_0 = self.spectrum.nu_0
        return self.reduced(0.0 if nu_0 < 0 else nu_0 + max(abs(nu_0), 1.0))

    def reduced(self, nu: float) -> Condition:
        """F_nu = sup_y F - nu V as a 2-D `Condition` on the errors e (nu > nu_0, module
        docstring), V the projection's."""
        f = self.reduce(np.array([nu]))
        return Condition(
            self.kind,
            self.shadow.p,
            np.array([[f.s00[0], f.s01[0]], [f.s01[0], f.s11[0]]]),
            np.array([f.b0[0], f.b1[0]]),
            float(f.g[0]),
            np.array([f.r0[0], f.r1[0]]),
            float(f.s_u[0]),
            float(f.k[0]),
            self.a_max,
            self.tight,
        )

    def multipliers(self, count: int = 8) -> np.ndarray:
        """`count` multipliers nu spread log-evenly over `SEARCH`'s range."""
        nu_0 = self.spectrum.nu_0
        low, high, _ = SEARCH
        steps = np.linspace(math.log(low), math.log(high), count)
        return nu_0 + (abs(nu_0) if nu_0 != 0.0 else 1.0) * np.exp(steps)

    def relaxed(self, e: Tensor, u: Tensor, core: float, rho: float, nus: np.ndarray) -> Tensor:
        """min over the multipliers nus of F_nu(e, u) + kappa(nu) [N], at errors e [N, 2] and
        controls u [N]: what `bound` asks of a cell, at a point and on a fixed grid of nu
        (<= 0 there: F <= 0 at every actuator state y with core <= V(e, y) < rho);
        differentiable in e and u."""
        terms = [
            self.reduced(float(nu)).value(e, u) + (nu * rho if nu >= 0 else nu * core) for nu in nus
        ]
        return torch.stack(terms).min(0).values

    def reduce(self, nu: np.ndarray) -> Reduced:
        """F_nu's coefficients for multipliers nu [N] > nu_0 (module docstring). The bounds
        are numpy: thousands of cells, a hundred small operations each."""
        sp, f = self.spectrum, self.form
        inverse = 1.0 / (nu[:, None] - sp.lam)  # [N, m]
        ell_z = sp.alpha[:, 0] - nu[:, None] * sp.beta[:, 0]  # [N, m]: L^T t_j, z component
        ell_v = sp.alpha[:, 1] - nu[:, None] * sp.beta[:, 1]
        w_z, w_v = inverse * ell_z, inverse * ell_v
        p, s = f.p, f.s
        return Reduced(
            s00=s[0, 0] - nu * p[0, 0] + (w_z * ell_z).sum(-1),
            s01=s[0, 1] - nu * p[0, 1] + (w_z * ell_v).sum(-1),
            s11=s[1, 1] - nu * p[1, 1] + (w_v * ell_v).sum(-1),
            b0=f.b[0] + 2.0 * w_z @ sp.tu,
            b1=f.b[1] + 2.0 * w_v @ sp.tu,
            g=f.g + inverse @ sp.tu**2,
            r0=f.r[0] + 2.0 * w_z @ sp.ta,
            r1=f.r[1] + 2.0 * w_v @ sp.ta,
            s_u=f.s_u + 2.0 * inverse @ (sp.tu * sp.ta),
            k=f.k - inverse @ sp.ta**2,
        )

    def value(self, xi: Tensor, u: Tensor) -> Tensor:
        """F(xi, u) [N] at augmented states xi [N, n] and controls u [N] (<= 0: it holds)."""
        return self.form.value(xi, u)

    def size(self, xi: Tensor, u: Tensor) -> Tensor:
        """The magnitude of F's terms at (xi, u), the scale of `ROUND_OFF`."""
        return self.form.size(xi, u)

    def level(self, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """(min, max) of V over the cylinders of every y over boxes of errors lo, hi [N, 2]:
        the projection's least V, exactly, and inf."""
        low, _ = self.shadow.level(lo, hi)
        return low, torch.full_like(low, math.inf)

    def bound(
        self,
        lo: Tensor,
        hi: Tensor,
        u_lo: Tensor,
        u_hi: Tensor,
        core: float,
        rho: float | Tensor,
    ) -> Tensor:
        """An upper bound [N] of F over {core <= V < rho} (rho a level, or one per cell [N])
        within the cylinders over boxes of errors lo, hi [N, 2], for u in [u_lo, u_hi]: F_nu's
        bound plus kappa at each cell's multiplier, found by golden section (`SEARCH`)."""
        level = rho.numpy() if isinstance(rho, Tensor) else rho
        args = tuple(x.numpy() for x in (lo, hi, u_lo, u_hi))
        return torch.from_numpy(self._bound(*args, core, level))

    def _bound(
        self,
        lo: np.ndarray,
        hi: np.ndarray,
        u_lo: np.ndarray,
        u_hi: np.ndarray,
        core: float,
        rho: float | np.ndarray,
    ) -> np.ndarray:
        nu_0 = self.spectrum.nu_0
        scale = abs(nu_0) if nu_0 != 0.0 else 1.0
        low, high, steps = SEARCH
        a = np.full_like(u_lo, math.log(low))
        b = np.full_like(u_lo, math.log(high))

        def at(step: np.ndarray) -> np.ndarray:
            nu = nu_0 + scale * np.exp(step)
            kappa = np.where(nu >= 0, nu * rho, nu * core)
            return self._upper(nu, lo, hi, u_lo, u_hi) + kappa + ROUND_OFF * np.abs(kappa)

        ratio = (math.sqrt(5.0) - 1.0) / 2.0
        c, d = b - ratio * (b - a), a + ratio * (b - a)
        f_c, f_d = at(c), at(d)
        best = np.minimum(f_c, f_d)
        for _ in range(steps):
            left = f_c < f_d
            a, b = np.where(left, a, c), np.where(left, d, b)
            c, d = np.where(left, b - ratio * (b - a), d), np.where(left, c, a + ratio * (b - a))
            fresh = at(np.where(left, c, d))
            f_c, f_d = np.where(left, fresh, f_d), np.where(left, f_c, fresh)
            best = np.minimum(best, fresh)
        return best

    def proved_level(
        self,
        lo: Tensor,
        hi: Tensor,
        u_lo: Tensor,
        u_hi: Tensor,
        v_min: Tensor,
        core: float,
        rho: float,
        steps: int = 12,
    ) -> Tensor:
        """The level [N] up to which unresolved cells (boxes of errors lo, hi [N, 2], least
        projected V `v_min`) are proved: by bisection between their least V (at least the
        core: nothing of the set lies below it in the cell) and rho, a level where `bound`
        is <= 0 (sound at any level where it is, since the set only shrinks below it)."""
        args = tuple(x.numpy() for x in (lo, hi, u_lo, u_hi))
        low = np.maximum(v_min.numpy(), core)
        high = np.full_like(low, rho)
        for _ in range(steps):
            mid = 0.5 * (low + high)
            ok = self._bound(*args, core, mid) <= 0
            low, high = np.where(ok, mid, low), np.where(ok, high, mid)
        return torch.from_numpy(low)

    def _upper(
        self, nu: np.ndarray, lo: np.ndarray, hi: np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray
    ) -> np.ndarray:
        """`Condition.upper` of F_nu over boxes lo, hi [N, 2] for u in [u_lo, u_hi], each cell
        with its own nu [N] (so its own coefficients), written out in components."""
        f = self.reduce(nu)
        a_max = self.a_max
        m0, m1 = 0.5 * (lo[:, 0] + hi[:, 0]), 0.5 * (lo[:, 1] + hi[:, 1])
        h0, h1 = 0.5 * (hi[:, 0] - lo[:, 0]), 0.5 * (hi[:, 1] - lo[:, 1])
        a00, a01, a11 = np.abs(f.s00), np.abs(f.s01), np.abs(f.s11)
        curvature = a00 * h0**2 + 2.0 * a01 * h0 * h1 + a11 * h1**2
        spread = h0 * np.abs(f.r0) + h1 * np.abs(f.r1)
        t0, t1 = np.abs(m0) + h0, np.abs(m1) + h1
        quad_size = a00 * t0**2 + 2.0 * a01 * t0 * t1 + a11 * t1**2
        quad = f.s00 * m0**2 + 2.0 * f.s01 * m0 * m1 + f.s11 * m1**2
        grad0, grad1 = 2.0 * (f.s00 * m0 + f.s01 * m1), 2.0 * (f.s01 * m0 + f.s11 * m1)
        smooth = f.k > 0
        safe_k = np.where(smooth, f.k, 1.0)
        best = None
        for u in (u_lo, u_hi):
            q = m0 * f.r0 + m1 * f.r1 + f.s_u * u
            if a_max == 0.0:
                w = slope = extra = w_size = np.zeros_like(q)
            else:
                inside = np.clip(q / (2.0 * safe_k), -a_max, a_max)
                w = np.where(
                    smooth, q * inside - f.k * inside**2, a_max * np.abs(q) - f.k * a_max**2
                )
                slope = np.where(smooth, inside, 0.0)
                extra = np.where(smooth, spread**2 / (4.0 * safe_k), a_max * spread)
                big = t0 * np.abs(f.r0) + t1 * np.abs(f.r1) + np.abs(f.s_u) * np.abs(u)
                reach = np.minimum(big / (2.0 * safe_k), a_max)
                w_size = np.abs(
                    np.where(smooth, big * reach - f.k * reach**2, a_max * big - f.k * a_max**2)
                )
            lin0 = grad0 + u * f.b0 + slope * f.r0
            lin1 = grad1 + u * f.b1 + slope * f.r1
            value = quad + u * (m0 * f.b0 + m1 * f.b1) + f.g * u**2 + w
            bound = value + np.abs(lin0) * h0 + np.abs(lin1) * h1 + curvature + extra
            size = (
                quad_size
                + np.abs(u) * (t0 * np.abs(f.b0) + t1 * np.abs(f.b1))
                + f.g * u**2
                + w_size
            )
            bound = bound + ROUND_OFF * size
            best = bound if best is None else np.maximum(best, bound)
        assert best is not None
        return best

    def witness(self, mid: Tensor, u: Tensor, core: float, rho: float) -> Witness:
        """The failing state of least V at each cell centre mid [N, 3] (z, v_r, v_e) under its
        control u [N], if there is one with V in [core, rho): `lowest_failure` at a grid of
        a_l; `state` [N, 3 + m] is (z, v_r, v_e, a, u_{k-1}, ...)."""
        e = mid[:, :2]
        p = torch.as_tensor(self.p, dtype=F64)
        best_v = torch.full_like(u, math.inf)
        best_f = torch.zeros_like(u)
        best_y = torch.zeros(u.shape[0], p.shape[0] - 2, dtype=F64)
        a_max = self.a_max
        grid = (0.0,) if a_max == 0.0 else (-a_max, -0.5 * a_max, 0.0, 0.5 * a_max, a_max)
        for a_l in grid:
            y = self.lowest_failure(e, u, a_l)
            xi = torch.cat((e, y), -1)
            f = self.value(xi, u)
            v = torch.einsum("ni,ij,nj->n", xi, p, xi)
            fails = (f > ROUND_OFF * self.size(xi, u)) & (v >= core) & (v < rho) & (v < best_v)
            best_v = torch.where(fails, v, best_v)
            best_f = torch.where(fails, f, best_f)
            best_y = torch.where(fails[:, None], y, best_y)
        bad = torch.isfinite(best_v)
        state = torch.cat((mid, best_y), -1)
        return Witness(bad, torch.where(bad, best_v, torch.zeros_like(best_v)), best_f, state)

    def lowest_failure(self, e: Tensor, u: Tensor, a_l: float, iterations: int = 40) -> Tensor:
        """The actuator state y [N, m] of least V(e, y) where F at this a_l [m/s^2], F_a, is
        at least four times its round-off allowance, at errors e [N, 2] and controls u [N]
        (where no y gives that: the last point tried).

        Where F_a is a concave quadratic in y (nu_0 < 0: S_yy < 0) and V a convex one, the
        least V on {F_a >= 0} is a convex problem with one constraint: its minimiser is
        y(mu) = argmin (1 - mu) V - mu F_a for the mu in [0, 1] where F_a(y(mu)) meets the
        bound, and F_a(y(mu)) grows with mu (from the slice's least V at mu = 0 to F_a's
        maximiser at mu = 1): bisection. Where S_yy has a direction of growth (nu_0 >= 0),
        mu stays below 1 / (1 + nu_0), where y(mu) runs off along it and F_a grows without
        bound. In the eigenbasis y = T w every step is elementwise:
        w(mu) = (mu T^T c - (1 - mu) T^T P_ye e) / ((1 - mu) - mu lam)."""
        f, sp = self.form, self.spectrum
        e_np, u_np = e.numpy(), u.numpy()
        s, b, r, p = f.s, f.b, f.r, f.p
        c_t = (e_np @ s[:2, 2:] + 0.5 * u_np[:, None] * b[2:] + 0.5 * a_l * r[2:]) @ sp.vectors
        pull_t = (e_np @ p[:2, 2:]) @ sp.vectors
        d = (
            np.einsum("ni,ij,nj->n", e_np, s[:2, :2], e_np)
            + u_np * (e_np @ b[:2])
            + f.g * u_np**2
            + a_l * (e_np @ r[:2] + f.s_u * u_np)
            - f.k * a_l**2
        )
        abs_s, abs_b, abs_r = np.abs(s), np.abs(b), np.abs(r)

        def at(mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            mu = mu[:, None]
            w = (mu * c_t - (1.0 - mu) * pull_t) / ((1.0 - mu) - mu * sp.lam)
            y = w @ sp.vectors.T
            fa = (sp.lam * w**2).sum(-1) + 2.0 * (w * c_t).sum(-1) + d
            # `Condition.size` at (e, y) with |W| at most A |q| + |k| A^2.
            xi = np.abs(np.concatenate((e_np, y), -1))
            size = (
                np.einsum("ni,ij,nj->n", xi, abs_s, xi)
                + np.abs(u_np) * (xi @ abs_b)
                + f.g * u_np**2
                + self.a_max * (xi @ abs_r + abs(f.s_u) * np.abs(u_np))
                + abs(f.k) * self.a_max**2
            )
            return y, fa - 4.0 * ROUND_OFF * size

        nu_0 = sp.nu_0
        top = 1.0 if nu_0 < 0 else (1.0 - 1e-6) / (1.0 + nu_0)
        lo, hi = np.zeros_like(u_np), np.full_like(u_np, top)
        y_lo, g_lo = at(lo)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            _, g = at(mid)
            lo, hi = np.where(g >= 0, lo, mid), np.where(g >= 0, mid, hi)
        y_hi, _ = at(hi)
        return torch.from_numpy(np.where((g_lo >= 0)[:, None], y_lo, y_hi))

    def extent(self, rho: float) -> tuple[float, ...]:
        """The set's half-widths along each axis of xi at level rho [m, m/s, m/s^2, ...]."""
        inverse = np.linalg.inv(self.p)
        return tuple(math.sqrt(rho * float(inverse[i, i])) for i in range(self.p.shape[0]))

    def area(self, rho: float, core: float) -> float:
        """The area of the set's projection onto (z, v_r), {e^T P_s e < rho} (the shell
        projects onto the whole ellipse: y can raise V to the core anywhere) [m^2/s]."""
        return math.pi * rho / math.sqrt(float(np.linalg.det(self.shadow.p)))

    def sample(
        self,
        low: float,
        high: float,
        v_e: tuple[float, float],
        n: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """n states [n, 3 + m] = (z, v_r, v_e, a, u_{k-1}, ...) uniform over
        {low <= V < high} x [v_e lo, v_e hi]: with P = L L^T, xi = L^-T r d, d uniform on the
        unit sphere (a normalised Gaussian) and r^n uniform in [low^(n/2), high^(n/2)]."""
        dim = self.p.shape[0]
        direction = torch.randn(n, dim, generator=generator, dtype=F64)
        direction = direction / direction.norm(dim=-1, keepdim=True)
        draw = torch.rand(n, 2, generator=generator, dtype=F64)
        lo, hi = low ** (dim / 2), high ** (dim / 2)
        radius = (lo + (hi - lo) * draw[:, 0]) ** (1.0 / dim)
        chol = torch.linalg.cholesky(torch.as_tensor(self.p, dtype=F64))
        xi = torch.linalg.solve_triangular(chol.T, (direction * radius[:, None]).T, upper=True).T
        speed = v_e[0] + (v_e[1] - v_e[0]) * draw[:, 1]
        return torch.cat((xi[:, :2], speed[:, None], xi[:, 2:]), -1)

    def at_rest(self) -> Condition:
        """F and V on the slice y = 0 (the actuator at rest, no command queued), a 2-D
        `Condition` on e (for maps)."""
        f = self.form
        return Condition(
            self.kind, f.p[:2, :2], f.s[:2, :2], f.b[:2], f.g, f.r[:2], f.s_u, f.k, f.a_max, 0.0
        )


def _tight(
    p: np.ndarray,
    s: np.ndarray,
    b: np.ndarray,
    g: float,
    r: np.ndarray,
    s_u: float,
    k: float,
    gain: np.ndarray,
) -> float:
    """An upper bound of the largest V at which the reference law u = K xi can fail F <= 0
    when |a_l| <= 1 (it scales as A_max^2), or inf if it fails at any distance.

    Along u = K xi, F = -xi^T M xi + W(q^T xi), M = -(S + sym(b K) + g K^T K),
    q = r + s_u K. For a given a_l = a it is >= 0 on the ellipsoid
    (xi - a c)^T M (xi - a c) <= a^2 gamma, c = M^-1 q / 2, gamma = q^T M^-1 q / 4 - k (empty
    for gamma < 0), whose largest V is at most (sqrt(V(c)) + sqrt(gamma lambda))^2 at |a| = 1,
    lambda the largest eigenvalue of P in the metric M (the P-norm's triangle inequality)."""
    closed = s + 0.5 * (np.outer(b, gain) + np.outer(gain, b)) + g * np.outer(gain, gain)
    if k <= 0 or np.linalg.eigvalsh(closed).max() >= 0:
        return float("inf")
    m = -closed
    q = r + s_u * gain
    c = 0.5 * np.linalg.solve(m, q)
    gamma = float(q @ np.linalg.solve(m, q)) / 4.0 - k
    if gamma < -1e-9 * k:
        return 0.0
    stretch = float(scipy.linalg.eigh(p, m, eigvals_only=True).max())
    return (math.sqrt(float(c @ p @ c)) + math.sqrt(max(gamma, 0.0) * stretch)) ** 2
