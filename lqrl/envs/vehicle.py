"""The ego vehicle between the controller and the kinematics: input delay, actuator lag, drive
and brake gains, the accelerations the actuator reaches, and the sensors' errors. One model for
the plant, the rollout's adjoint, the Gymnasium and vector envs and every multi-vehicle
simulation (DESIGN: one vehicle model).

Continuous model. The controller commands u(t); the actuator receives it `delay` [s] later,
w(t) = u(t - delay), asks for the target acceleration T(w) = clip(g(w) w, a_min, a_max) with
g = `drive_gain` for w >= 0 and `brake_gain` for w < 0, and follows it with a first-order lag,

    a_dot = (T(w) - a) / tau,    v_e_dot = a,

a [m/s^2] the acceleration achieved. At the ideal values (delay 0, tau 0, gains 1) a = u: the
paper's plant (eq. 2-4).

Discretisation at the plant's step dt, the command held over a step (zero-order hold):

- the lag exactly: over step k the acceleration relaxes from a_k towards T_k, so
  a_{k+1} = alpha a_k + (1 - alpha) T_k with alpha = exp(-dt / tau), and the speed gains
  dt times the step's mean acceleration a_bar_k = beta a_k + (1 - beta) T_k with
  beta = tau (1 - alpha) / dt (alpha = beta = 0 at tau = 0, so a lag far below dt is exact:
  a_bar = T); the gap keeps the plant's Euler step, d' = d + dt (v_l - v_e), as in the paper;
- the delay as a whole number of steps n plus a fraction f (delay = (n + f) dt): the command
  applied over step k is the step's mean of the delayed command, (1 - f) u_{k-n} + f u_{k-n-1};
  the commands issued before the episode are 0 and a starts at 0 (the ego cruising).

Sensors: each step the controller (and the shield) see the gap, the relative speed and the ego
speed with an error e = clip(sigma n, -clip sigma, clip sigma) + bias per channel, n standard
normal, drawn from the episode's own generator: the measured state is x + (e_d - h e_ve, e_vr,
e_ve) in x = (z, v_r, v_e) (eq. 1). The truncation bounds every error, which the shield's
guarantee needs (`lqrl.shield.RobustBarrier`).

An episode may draw its own vehicle (`EgoModel.draw`, domain randomisation over `Ranges`);
then its parameters are tensors [B], one per episode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

__all__ = [
    "IDEAL",
    "Actuator",
    "ActuatorRows",
    "EgoDraw",
    "EgoModel",
    "Ranges",
    "Sensors",
    "delay_steps",
    "delay_weights",
    "lag_coefficients",
]


def lag_coefficients(tau: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """(alpha, beta) of the exact zero-order-hold lag (module docstring) for lags tau [s]:
    alpha = exp(-dt / tau), beta = tau (1 - alpha) / dt, both 0 where tau = 0."""
    positive = tau > 0
    safe = torch.where(positive, tau, torch.ones_like(tau))
    alpha = torch.where(positive, torch.exp(-dt / safe), torch.zeros_like(tau))
    beta = torch.where(positive, safe * -torch.expm1(-dt / safe) / dt, torch.zeros_like(tau))
    return alpha, beta


def delay_steps(delay: float, dt: float) -> int:
    """The length of the command queue a delay [s] needs: n, plus one for a fraction."""
    steps = delay / dt
    whole = math.floor(steps + 1e-9)
    return whole + (1 if steps - whole > 1e-9 else 0)


def delay_weights(delay: Tensor, dt: float, length: int) -> Tensor:
    """The weights [B, length + 1] of (u_k, u_{k-1}, ..., u_{k-length}) in the command applied
    over step k for delays [B] in s: 1 at n for delay = n dt, (1 - f, f) at (n, n + 1) for
    delay = (n + f) dt (module docstring)."""
    steps = delay / dt
    whole = torch.floor(steps + 1e-9)
    frac = torch.clamp(steps - whole, min=0.0)
    frac = torch.where(frac > 1e-9, frac, torch.zeros_like(frac))
    index = torch.arange(length + 1, dtype=delay.dtype, device=delay.device)
    at_n = (index == whole[:, None]).to(delay.dtype)
    at_next = (index == whole[:, None] + 1).to(delay.dtype)
    return at_n * (1.0 - frac)[:, None] + at_next * frac[:, None]


@dataclass(frozen=True)
class Actuator:
    """The actuator between the command and the achieved acceleration (module docstring):
    input delay [s], lag tau [s], drive and brake gains, and the reach [a_min, a_max] in m/s^2."""

    tau: float = 0.0
    delay: float = 0.0
    drive_gain: float = 1.0
    brake_gain: float = 1.0
    a_min: float = -10.0
    a_max: float = 4.0

    @property
    def ideal(self) -> bool:
        """Whether the achieved acceleration is the command (no delay, no lag, unit gains)."""
        return (
            self.tau == 0.0
            and self.delay == 0.0
            and self.drive_gain == 1.0
            and self.brake_gain == 1.0
        )


IDEAL = Actuator()
"""The ideal actuator: the command is the acceleration of the same step."""


@dataclass(frozen=True)
class Sensors:
    """Measurement errors of (d, v_r, v_e): Gaussian of `sigma` [m, m/s, m/s] per step,
    truncated at `clip` sigmas, plus a constant `bias` (module docstring)."""

    sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    clip: float = 3.0

    @property
    def exact(self) -> bool:
        """Whether the sensors measure without error."""
        return not any(self.sigma) and not any(self.bias)

    @property
    def largest(self) -> tuple[float, float, float]:
        """The largest error of each channel: clip sigma + |bias|."""
        return tuple(  # type: ignore[return-value]
            self.clip * s + abs(b) for s, b in zip(self.sigma, self.bias, strict=True)
        )

    def draw(
        self, steps: int, batch: int, gen: torch.Generator, sigma: Tensor | None = None
    ) -> Tensor:
        """The errors [T, B, 3] of (d, v_r, v_e) over `steps` steps of `batch` episodes, float64
        on the CPU (drawn so, the same seed gives the same errors on any device); `sigma`
        [B, 3] gives each episode its own sigmas (None: `sigma` for every one)."""
        normal = torch.randn(steps, batch, 3, generator=gen, dtype=torch.float64)
        if sigma is None:
            sigma = torch.tensor(self.sigma, dtype=torch.float64)
        noise = torch.clamp(normal, -self.clip, self.clip) * sigma.to(torch.float64)
        return noise + torch.tensor(self.bias, dtype=torch.float64)


EXACT = Sensors()
"""Sensors without error."""


@dataclass(frozen=True)
class Ranges:
    """Uniform ranges (low, high) of the actuator's parameters an episode draws (domain
    randomisation); None keeps the nominal actuator's value."""

    tau: tuple[float, float] | None = None
    delay: tuple[float, float] | None = None
    drive_gain: tuple[float, float] | None = None
    brake_gain: tuple[float, float] | None = None


@dataclass(frozen=True)
class EgoDraw:
    """The vehicles of B episodes: lag tau, delay [s], drive and brake gains, tensors [B], and
    the sensors' errors `noise` [T, B, 3] of (d, v_r, v_e) (None: exact sensors)."""

    tau: Tensor
    delay: Tensor
    drive_gain: Tensor
    brake_gain: Tensor
    noise: Tensor | None = None

    def select(self, keep: Tensor) -> EgoDraw:
        """The vehicles of the episodes `keep` (indices)."""
        noise = None if self.noise is None else self.noise[:, keep]
        return EgoDraw(
            self.tau[keep], self.delay[keep], self.drive_gain[keep], self.brake_gain[keep], noise
        )

    def to(self, dtype: torch.dtype, device: torch.device | str) -> EgoDraw:
        return EgoDraw(
            **{
                f.name: None
                if getattr(self, f.name) is None
                else getattr(self, f.name).to(dtype=dtype, device=device)
                for f in fields(self)
            }
        )

    @staticmethod
    def concat(parts: list[EgoDraw | None], actuator: Actuator, sizes: list[int]) -> EgoDraw:
        """The draws of several episode sets side by side; a set without one (None) has the
        nominal `actuator` and exact sensors; `sizes` are the sets' batches."""
        full = [
            part if part is not None else EgoModel(actuator).nominal(size)
            for part, size in zip(parts, sizes, strict=True)
        ]
        steps = next((p.noise.shape[0] for p in full if p.noise is not None), None)

        def noise(p: EgoDraw, size: int) -> Tensor:
            if p.noise is not None:
                return p.noise
            return torch.zeros(steps or 0, size, 3, dtype=torch.float64)

        return EgoDraw(
            *(torch.cat([getattr(p, name) for p in full]) for name in _PARAMETERS),
            noise=None
            if steps is None
            else torch.cat([noise(p, n) for p, n in zip(full, sizes, strict=True)], dim=1),
        )


_PARAMETERS = ("tau", "delay", "drive_gain", "brake_gain")


@dataclass(frozen=True)
class EgoModel:
    """What an episode set draws of the ego vehicle: the nominal `actuator`, the `sensors`
    and, for domain randomisation, `ranges` of the actuator's parameters."""

    actuator: Actuator = IDEAL
    sensors: Sensors = EXACT
    ranges: Ranges | None = None

    @property
    def draws(self) -> bool:
        """Whether episodes draw anything of the vehicle (noise or parameters)."""
        return not self.sensors.exact or self.ranges is not None

    def queue(self, dt: float) -> int:
        """The longest command queue a drawn episode can need (`delay_steps`)."""
        delays = [self.actuator.delay]
        if self.ranges is not None and self.ranges.delay is not None:
            delays.append(self.ranges.delay[1])
        return max(delay_steps(d, dt) for d in delays)

    def nominal(self, batch: int) -> EgoDraw:
        """B episodes of the nominal actuator, exact sensors, float64."""
        return EgoDraw(
            *(
                torch.full((batch,), float(getattr(self.actuator, name)), dtype=torch.float64)
                for name in _PARAMETERS
            )
        )

    def draw(self, batch: int, steps: int, gen: torch.Generator) -> EgoDraw | None:
        """The vehicles of B episodes of `steps` steps (None: nothing to draw, every episode
        has the nominal vehicle and exact sensors): first the parameters with `ranges`, then
        the sensors' errors, from `gen`."""
        if not self.draws:
            return None
        draw = self.nominal(batch)
        if self.ranges is not None:
            drawn = {}
            for name in _PARAMETERS:
                bounds = getattr(self.ranges, name)
                if bounds is not None:
                    low, high = bounds
                    drawn[name] = low + (high - low) * torch.rand(
                        batch, generator=gen, dtype=torch.float64
                    )
            draw = replace(draw, **drawn)
        if not self.sensors.exact:
            draw = replace(draw, noise=self.sensors.draw(steps, batch, gen))
        return draw


@dataclass(frozen=True)
class ActuatorRows:
    """The actuator of each of B episodes as the plant's step uses it, tensors [B]: the lag's
    alpha and beta (`lag_coefficients`), the gains, the delay's weights [B, L + 1] over
    (u_k, ..., u_{k-L}) (`delay_weights`), and the reach a_min, a_max [m/s^2]."""

    alpha: Tensor
    beta: Tensor
    drive_gain: Tensor
    brake_gain: Tensor
    weights: Tensor
    a_min: float
    a_max: float

    @property
    def queue(self) -> int:
        """L, the past commands the delay reaches back to."""
        return self.weights.shape[1] - 1

    @classmethod
    def of(
        cls,
        actuator: Actuator,
        draw: EgoDraw | None,
        batch: int,
        dt: float,
        like: Tensor,
        queue: int = 0,
    ) -> ActuatorRows:
        """The rows of B episodes: `draw`'s vehicles, or the nominal `actuator` for each
        (None); dtype and device of `like`; a queue of at least `queue` past commands."""
        draw = draw if draw is not None else EgoModel(actuator).nominal(batch)
        put = {name: getattr(draw, name).to(like) for name in _PARAMETERS}
        length = max(queue, max(delay_steps(float(d), dt) for d in draw.delay.tolist()))
        alpha, beta = lag_coefficients(put["tau"], dt)
        return cls(
            alpha=alpha,
            beta=beta,
            drive_gain=put["drive_gain"],
            brake_gain=put["brake_gain"],
            weights=delay_weights(put["delay"], dt, length),
            a_min=actuator.a_min,
            a_max=actuator.a_max,
        )

    def select(self, keep: Tensor) -> ActuatorRows:
        return replace(
            self,
            alpha=self.alpha[keep],
            beta=self.beta[keep],
            drive_gain=self.drive_gain[keep],
            brake_gain=self.brake_gain[keep],
            weights=self.weights[keep],
        )

    def target(self, w: Tensor) -> Tensor:
        """T(w) = clip(g(w) w, a_min, a_max) [m/s^2] for applied commands w [B]."""
        gained = torch.where(w >= 0, self.drive_gain * w, self.brake_gain * w)
        return torch.clamp(gained, self.a_min, self.a_max)
