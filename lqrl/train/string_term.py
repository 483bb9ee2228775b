"""The platoon term of J: string stability asked of the policy while it trains.

    J -= w max(0, max over omega in Omega of |Gamma_theta(exp(j omega dt))| - 1),

Gamma_theta the transfer of a predecessor's speed to its follower's (`lqrl.verify.string`,
Ploeg, van de Wouw and Nijmeijer 2014) through the policy linearised at its equilibrium of
following at v* (u = D y, y = (z - z*, v_r, v_e - v*)), on the plant's actuator with a design
delay and lag, and Omega the linear test's log-spaced frequencies up to pi / dt. Zero when the
string amplifies nothing, the term grows with the peak: the linearised H-infinity norm of the
string, penalised above 1.

Every piece is a torch op of the policy's outputs, so the term is differentiable in theta
wherever the policy is and the three gradient methods see one and the same J:
- z*, where the policy commands u = 0, by bisection without a graph, then one Newton step
  z* - u(z*) / u_z(z*) with u differentiable: at the root its value is z* and its derivative
  the implicit one, -u_theta / u_z (the slope itself detached, multiplying u = 0);
- D by central differences of the policy's output over each input at (z*, 0, v*), half-width
  `STEP` (what `lqrl.verify.margins.linearise` gets by autograd, to O(STEP^2));
- Gamma = C (qI - A)^-1 B with A, B the closed loop of `lqrl.verify.string.Follower` and D,
  one complex solve per frequency.
fd perturbs theta and sees the bisection move; autograd and param-shift see the Newton step,
which moves it by the same first-order amount. The test assumes the follower's loop stable
on its own (the rollouts and the region term keep it so); `lqrl margins` checks it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from lqrl.config import Config
from lqrl.envs import Controller, ErrorDynamics
from lqrl.envs.rollout import Bindable
from lqrl.envs.vehicle import Actuator
from lqrl.errors import InputError
from lqrl.traffic import equilibrium_z
from lqrl.verify.string import follower, omega_grid

__all__ = ["STEP", "StringPenalty", "string_penalty"]

STEP = {torch.float64: 1e-4, torch.float32: 3e-2}
"""Half-width of the central differences of u over each input [m, m/s, m/s], by the policy's
dtype: round-off and truncation balanced (eps^(1/3) times the inputs' scale)."""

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
    """w max(0, peak |Gamma| - 1) per parameter row (module docstring) of the follower loop
    whose controller-free parts are `plant` [n, n], `by_u`, `by_w` [n], `c_y` [3, n], `f_y` [3]
    (`lqrl.verify.string.Follower`), linearised at speed `v_e` [m/s], over the angular
    frequencies `omega` [K] [rad/s] at step `dt` [s]."""

    weight: float
    v_e: float
    dt: float
    plant: Tensor
    by_u: Tensor
    by_w: Tensor
    c_y: Tensor
    f_y: Tensor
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
    ) -> StringPenalty:
        """The term on `actuator` with its delay and lag [s] replaced where given."""
        design = replace(
            actuator,
            delay=actuator.delay if delay is None else delay,
            tau=actuator.tau if tau is None else tau,
        )
        f = follower(dynamics, dt, design)
        t = {name: torch.from_numpy(getattr(f, name)) for name in ("plant", "by_u", "by_w")}
        return cls(
            weight=weight,
            v_e=v_e,
            dt=dt,
            c_y=torch.from_numpy(f.c_y),
            f_y=torch.from_numpy(f.f_y),
            omega=torch.from_numpy(omega_grid(dt, points)),
            **t,
        )

    @property
    def evaluations(self) -> tuple[int, int, int]:
        """Policy evaluations per row: (all of them; of them, those differentiated at a
        constant state; those differentiated at a state that depends on theta)."""
        return BISECTION + 2 + 1 + 6, 1, 6

    def linearise(self, controller: Controller, rows: int = 1) -> tuple[Tensor, Tensor]:
        """(z* [rows] [m], D [rows, 3]) of a controller of `rows` parameter rows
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

    def peak(self, gains: Tensor) -> Tensor:
        """max over `omega` of |Gamma| [rows] for the linear laws u = D y, gains D [rows, 3]."""
        d_c = gains @ self.c_y
        a = self.plant + self.by_u[:, None] * d_c[:, None, :]
        b = self.by_w + self.by_u * (gains @ self.f_y)[:, None]
        n = a.shape[-1]
        q = torch.exp(1j * self.omega * self.dt)
        systems = q[:, None, None] * torch.eye(n, dtype=torch.complex128) - a[:, None].to(q.dtype)
        rhs = b[:, None, :, None].to(q.dtype).expand(-1, len(q), -1, -1)
        # v_e is X's second entry.
        response = torch.linalg.solve(systems, rhs)[..., 1, 0]
        return response.abs().amax(-1)

    def __call__(self, controller: Controller, rows: int = 1) -> Tensor:
        """The term [rows] (float64)."""
        _, gains = self.linearise(controller, rows)
        return self.weight * torch.relu(self.peak(gains) - 1.0)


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
    )
