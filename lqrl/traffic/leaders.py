"""The leaders a string of vehicles is tested with, besides every lead scenario of
`lqrl.envs.scenarios` (paper, hard-brake, emergency, recorded traffic...): the two disturbances
string stability is read from.

- `step:DV:RATE[:T0]`: cruise, then from T0 [s] (default 5) change speed by DV [m/s] at
  |RATE| [m/s^2], then cruise again: a speed step of finite rate, e.g. step:-5:2 (a drop of
  5 m/s at 2 m/s^2). The last step of the ramp takes what is left, so the change is DV exactly.
- `sine:OMEGA[:AMP]`: a_l = AMP sin(OMEGA t), OMEGA [rad/s], AMP [m/s^2] (default 1): the speed
  swings between v0 and v0 + 2 AMP / OMEGA; after the transient each follower's swing is
  |Gamma(j OMEGA)| times its predecessor's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from lqrl.envs import LeadProfile
from lqrl.errors import InputError

__all__ = ["Sine", "SpeedStep", "parse_leader", "profile"]


@dataclass(frozen=True)
class SpeedStep:
    """A change of speed by `dv` [m/s] at |`rate`| [m/s^2] from `onset` [s]."""

    dv: float
    rate: float
    onset: float = 5.0

    @property
    def name(self) -> str:
        return f"step:{self.dv:g}:{abs(self.rate):g}"

    def a_l(self, steps: int, dt: float) -> Tensor:
        """a_l [T] in m/s^2 on the step grid (float64)."""
        a = torch.zeros(steps, dtype=torch.float64)
        start = math.ceil(self.onset / dt - 1e-9)
        per_step = abs(self.rate) * dt
        full = math.floor(abs(self.dv) / per_step + 1e-9)
        rest = abs(self.dv) - full * per_step
        sign = math.copysign(1.0, self.dv)
        a[start : start + full] = sign * abs(self.rate)
        if rest > 1e-12 and start + full < steps:
            a[start + full] = sign * rest / dt
        return a


@dataclass(frozen=True)
class Sine:
    """a_l = `amplitude` sin(`omega` t): omega [rad/s], amplitude [m/s^2]."""

    omega: float
    amplitude: float = 1.0

    @property
    def name(self) -> str:
        return f"sine:{self.omega:g}:{self.amplitude:g}"

    def a_l(self, steps: int, dt: float) -> Tensor:
        t = torch.arange(steps, dtype=torch.float64) * dt
        return self.amplitude * torch.sin(self.omega * t)


def _numbers(text: str, kind: str, usage: str, count: tuple[int, int]) -> list[float]:
    parts = text.split(":")[1:]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if not count[0] <= len(values) <= count[1] or not all(math.isfinite(v) for v in values):
        raise InputError(f"--leader {text!r}: expected {usage}")
    return values


def parse_leader(text: str) -> SpeedStep | Sine | None:
    """The leader `step:...` or `sine:...` names (module docstring), or None for any other
    name (a scenario of `lqrl.envs.scenarios`); a malformed one is one line naming it."""
    kind = text.split(":")[0].strip()
    if kind == "step":
        usage = "step:DV:RATE[:T0], a change of speed DV [m/s] at RATE [m/s^2] from T0 [s]"
        values = _numbers(text, kind, usage, (2, 3))
        dv, rate = values[:2]
        onset = values[2] if len(values) == 3 else 5.0
        if dv == 0 or rate == 0 or onset < 0:
            raise InputError(f"--leader {text!r}: DV and RATE must be non-zero and T0 >= 0")
        if abs(dv) > 100 or abs(rate) > 20:
            raise InputError(f"--leader {text!r}: |DV| must be <= 100 m/s and |RATE| <= 20 m/s^2")
        return SpeedStep(dv, rate, onset)
    if kind == "sine":
        usage = "sine:OMEGA[:AMP], a_l = AMP sin(OMEGA t), OMEGA [rad/s] > 0, AMP [m/s^2] > 0"
        values = _numbers(text, kind, usage, (1, 2))
        omega = values[0]
        amplitude = values[1] if len(values) == 2 else 1.0
        if not 0 < omega <= 1000 or not 0 < amplitude <= 20:
            raise InputError(f"--leader {text!r}: {usage} (OMEGA <= 1000, AMP <= 20)")
        return Sine(omega, amplitude)
    return None


def profile(leader: SpeedStep | Sine, steps: int, dt: float, platoons: int) -> LeadProfile:
    """The lead profile [T, Q] of `leader` for Q platoons (the same for each), float64."""
    a_l = leader.a_l(steps, dt)[:, None].expand(-1, platoons).contiguous()
    return LeadProfile(
        dt=dt,
        a_l=a_l,
        v_l=None,
        valid=torch.ones(steps, platoons, dtype=torch.bool),
        names=(leader.name,) * platoons,
    )
