"""The platoon term of J: string stability asked of the policy while it trains.

    J -= w sum over d in D of max(0, max over omega in Omega of |Gamma_d(exp(j omega dt))| - 1),

Gamma_d the transfer of a predecessor's speed to its follower's (`lqrl.verify.string`,
Ploeg, van de Wouw and Nijmeijer 2014) through the policy linearised at its equilibrium of
following at v* (u = D y, y = (z - z*, v_r, v_e - v*)), on the plant's actuator (a design lag
where given) with input delay d, D a ladder of delays from the plant's to a design delay, and
Omega the linear test's log-spaced frequencies up to pi / dt. Zero when no rung's string
amplifies anything, the term grows with the peaks: the linearised H-infinity norm of the
string, penalised above 1, up to the design delay.

A frequency response says nothing of a loop that is unstable on its own, and its peak can
fall as the loop moves further out: a rung whose loop is unstable (spectral radius >= 1, by
the detached closed loop's eigenvalues) counts a constant `UNSTABLE` instead, so the gradient
comes from the stable rungs below it, whose peaks grow towards the edge. The ladder is the
continuation that takes a policy from its own delay out to the design's.

Every piece is a torch op of the policy's outputs, so the term is differentiable in theta
wherever the policy is and the three gradient methods see one and the same J:
- z*, where the policy commands u = 0, by bisection without a graph, then one Newton step
  z* - u(z*) / u_z(z*) with u differentiable: at the root its value is z* and its derivative
  the implicit one, -u_theta / u_z (the slope itself detached, multiplying u = 0);
- D by central differences of the policy's output over each input at (z*, 0, v*), half-width
  `STEP` (what `lqrl.verify.margins.linearise` gets by autograd, to O(STEP^2));
- Gamma = C (qI - A)^-1 B with A, B the closed loop of `lqrl.verify.string.Follower` and D,
  one complex solve per frequency and rung.
fd perturbs theta and sees the bisection move; autograd and param-shift see the Newton step,
which moves it by the same first-order amount. A rung crossing into instability is a jump in
J, which finite differences straddling it see as a large slope.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from lqrl.config import Config
from lqrl.envs import Controller, ErrorDynamics
from lqrl.envs.rollout import Bindable
from lqrl.envs.vehicle import Actuator
from lqrl.errors import InputError
from lqrl.traffic import equilibrium_z
from lqrl.verify.string import Follower, follower, omega_grid

__all__ = ["STEP", "StringPenalty", "string_penalty"]

STEP = {torch.float64: 1e-4, torch.float32: 3e-2}
"""Half-width of the central differences of u over each input [m, m/s, m/s], by the policy's
dtype: round-off and truncation balanced (eps^(1/3) times the inputs' scale)."""

UNSTABLE = 2.0
"""What a rung whose loop is unstable adds to the sum of excesses (as a peak of 3 would)."""

BISECTION = 63
"""Policy evaluations per row of `equilibrium_z`'s bisection (60 halvings, 3 brackets)."""


def _dtype(controller: Controller) -> torch.dtype:
    """The dtype of a policy's parameters, or of `RowBatched`'s policy; float64 otherwise."""
    for owner in (controller, getattr(controller, "policy", None)):
        dtype = getattr(owner, "dtype", None)
        if isinstance(dtype, torch.dtype):
            return dtype
    return torch.float64


@dataclass(frozen=True)
class StringPenalty:
    """w sum over the `rungs` of max(0, peak |Gamma| - 1) per parameter row (module docstring),
    each rung a follower's controller-free loop (`lqrl.verify.string.Follower`) at one delay of
    the ladder from the plant's to the design's, linearised at speed `v_e` [m/s], over the
    angular frequencies `omega` [K] in rad/s at step `dt` [s]."""

    weight: float
    v_e: float
    dt: float
    rungs: tuple[Follower, ...]
    omega: Tensor

    @classmethod
    def of(
        cls,
        dynamics: ErrorDynamics,
        dt: float,
        actuator: Actuator,
        weight: float,
        v_e: float = 20.0,
        delay: float | None = None,
        tau: float | None = None,
        points: int = 240,
        rungs: int = 4,
    ) -> StringPenalty:
        """The term on `actuator` with its lag [s] replaced where given, at `rungs` delays
        evenly from its own to `delay` [s] (its own alone where not given)."""
        design = actuator if tau is None else replace(actuator, tau=tau)
        top = actuator.delay if delay is None else delay
        ladder = np.linspace(actuator.delay, top, rungs if top != actuator.delay else 1)
        followers = tuple(follower(dynamics, dt, replace(design, delay=float(d))) for d in ladder)
        return cls(weight, v_e, dt, followers, torch.from_numpy(omega_grid(dt, points)))

    @property
    def evaluations(self) -> tuple[int, int, int]:
        """Policy evaluations per row: (all of them; of them, those differentiated at a
        constant state; those differentiated at a state that depends on theta)."""
        return BISECTION + 2 + 1 + 6, 1, 6

    def linearise(self, controller: Controller, rows: int = 1) -> tuple[Tensor, Tensor]:
        """(z* [rows] in m, D [rows, 3]) of a controller of `rows` parameter rows
        (`RowBatched`), in float64, differentiable in theta (module docstring)."""
        dtype = _dtype(controller)
        if isinstance(controller, Bindable):
            controller = controller.bound()
        h = STEP.get(dtype, STEP[torch.float32])
        v = torch.full((rows,), self.v_e, dtype=torch.float64)
        zero = torch.zeros_like(v)
        z0 = equilibrium_z(controller, v, dtype)

        def u(z: Tensor, v_r: Tensor, v_e: Tensor) -> Tensor:
            # States [rows, M, 3], row-major as `RowBatched` reads them.
            z, v_r, v_e = torch.broadcast_tensors(z, v_r, v_e)
            x = torch.stack((z, v_r, v_e), dim=-1).to(dtype)
            m = x.shape[1]
            return controller(x.reshape(-1, 3)).reshape(rows, m).to(torch.float64)

        with torch.no_grad():
            ends = u(torch.stack((z0 + h, z0 - h), 1), zero[:, None], v[:, None])
            slope = (ends[:, 0] - ends[:, 1]) / (2 * h)
        at = u(z0[:, None], zero[:, None], v[:, None])[:, 0]
        z_eq = z0 - at / torch.where(slope == 0, torch.ones_like(slope), slope)
        eye = h * torch.eye(3, dtype=torch.float64)
        centre = torch.stack((z_eq, zero, v), -1)[:, None]
        states = torch.cat((centre + eye, centre - eye), 1)
        out = u(states[..., 0], states[..., 1], states[..., 2])
        return z_eq, (out[:, :3] - out[:, 3:]) / (2 * h)

    def peaks(self, gains: Tensor) -> Tensor:
        """max over `omega` of |Gamma| [rows, rungs] for the linear laws u = D y, gains D
        [rows, 3]; inf for a rung whose loop is not stable on its own."""
        q = torch.exp(1j * self.omega * self.dt)
        out = []
        for rung in self.rungs:
            plant, by_u, by_w, c_y, f_y = (
                torch.from_numpy(getattr(rung, name))
                for name in ("plant", "by_u", "by_w", "c_y", "f_y")
            )
            a = plant + by_u[:, None] * (gains @ c_y)[:, None, :]
            b = by_w + by_u * (gains @ f_y)[:, None]
            n = a.shape[-1]
            systems = q[:, None, None] * torch.eye(n, dtype=q.dtype) - a[:, None].to(q.dtype)
            rhs = b[:, None, :, None].to(q.dtype).expand(-1, len(q), -1, -1)
            # v_e is X's second entry.
            top = torch.linalg.solve(systems, rhs)[..., 1, 0].abs().amax(-1)
            radius = torch.linalg.eigvals(a.detach()).abs().amax(-1)
            out.append(torch.where(radius < 1.0, top, torch.full_like(top, math.inf)))
        return torch.stack(out, -1)

    def __call__(self, controller: Controller, rows: int = 1) -> Tensor:
        """The term [rows] (float64): a rung whose loop is unstable counts `UNSTABLE`, a
        constant, so that the gradient comes from the rungs below it (module docstring)."""
        _, gains = self.linearise(controller, rows)
        excess = torch.relu(self.peaks(gains) - 1.0)
        excess = torch.where(torch.isfinite(excess), excess, torch.full_like(excess, UNSTABLE))
        return self.weight * excess.sum(-1)


def string_penalty(cfg: Config) -> StringPenalty | None:
    """The term of `cfg.train.platoon` on the plant's actuator (None without one); refused
    under shots, whose estimates no central difference over the inputs can resolve."""
    section = cfg.train.platoon
    if section is None:
        return None
    if cfg.execution.shots is not None:
        raise InputError(
            "train.platoon differentiates the policy's slope at its equilibrium; under "
            "execution.shots train without it (--set train.platoon=null)"
        )
    plant = cfg.plant
    return StringPenalty.of(
        ErrorDynamics(h=plant.h, d0=plant.d0),
        plant.dt,
        Actuator(**plant.actuator.model_dump()),
        section.weight,
        section.v_e,
        section.delay,
        section.tau,
        section.points,
        section.rungs,
    )
