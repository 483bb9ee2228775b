"""What a string of vehicles does to a disturbance, measured on a platoon rollout
(`lqrl.traffic.platoon.PlatoonTrajectory`).

Signals of follower i (1..N, 0 the leader), each from the string's starting equilibrium:

- the spacing error's deviation e_i = z_i - z_i(0) [m] (eq. 1; a learned policy holds its own
  z* != 0, so its deviation, not z itself, is the disturbance);
- the speed deviation dv_i = v_i - v_i(0) [m/s];
- the acceleration a_i [m/s^2] (the mean over each step the plant achieved; the leader's
  effective one), the speed deviation's rate.

Per pair (i - 1, i), the gains: `l2_z` = ||e_i||_2 / ||e_{i-1}||_2 and `linf_z` = ||e_i||_inf /
||e_{i-1}||_inf for i >= 2 (the leader has no spacing error), `linf_v` =
||dv_i||_inf / ||dv_{i-1}||_inf and `l2_v` = ||a_i||_2 / ||a_{i-1}||_2 for i >= 1: the L2 gain
of the speed deviation taken on its rate, which has finite energy for every leader whose speed
settles (a speed step's deviation does not), and for a linear string is the same gain (Gamma
carries speeds and accelerations alike, `lqrl.verify.string`). From an equilibrium, a linear
string's L2 gains are at most sup |Gamma| over any horizon; its L-inf gains may exceed 1 even
where sup |Gamma| <= 1 (the L-inf gain is the impulse response's L1 norm). A gain whose
denominator is below `QUIET` is undefined (NaN): nothing reached that vehicle to amplify.

`summary` adds, over a set of platoons: the largest gain of each kind over the pairs and the
platoons, the amplification of the speed deviation from the first follower to the last
(||dv_N||_inf / ||dv_1||_inf, the largest over platoons) and from the leader to the last,
collisions (vehicles), the smallest gap [m], the jerk (the achieved acceleration's rate,
RMS and largest [m/s^3]) and the share of vehicle-steps the shield acts on (and brakes beyond
u_min on).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from lqrl.traffic.platoon import PlatoonTrajectory

__all__ = ["GAINS", "QUIET", "pair_gains", "per_vehicle", "summary"]

QUIET = 1e-9
"""A norm below this is no disturbance (a gain over it is NaN)."""

GAINS = ("l2_z", "linf_z", "l2_v", "linf_v")
"""The per-pair gains (module docstring)."""


def _signals(traj: PlatoonTrajectory) -> tuple[Tensor, Tensor, Tensor]:
    """(e [T, N, Q], dv [T + 1, N + 1, Q], a [T, N + 1, Q]) of the module docstring, leader
    first in dv and a."""
    z = traj.grid(traj.z)
    speeds = traj.speeds()
    accelerations = torch.cat((traj.leader.a[:, None], traj.grid(traj.a_e)), dim=1)
    return z - z[:1], speeds - speeds[:1], accelerations


def _ratio(num: Tensor, den: Tensor) -> Tensor:
    return torch.where(den > QUIET, num / torch.where(den > QUIET, den, 1.0), math.nan)


def pair_gains(traj: PlatoonTrajectory) -> dict[str, Tensor]:
    """The gains of each pair (module docstring), [N, Q]: entry i - 1 is the pair (i - 1, i),
    i = 1..N (the first entry of `l2_z` and `linf_z`, the leader's pair, is NaN)."""
    e, dv, a = _signals(traj)
    l2_e, inf_e = e.norm(dim=0), e.abs().amax(dim=0)
    l2_a, inf_v = a.norm(dim=0), dv.abs().amax(dim=0)
    nan = torch.full_like(l2_e[:1], math.nan)
    return {
        "l2_z": torch.cat((nan, _ratio(l2_e[1:], l2_e[:-1]))),
        "linf_z": torch.cat((nan, _ratio(inf_e[1:], inf_e[:-1]))),
        "l2_v": _ratio(l2_a[1:], l2_a[:-1]),
        "linf_v": _ratio(inf_v[1:], inf_v[:-1]),
    }


def _largest(values: Tensor) -> float:
    """The largest value that is not NaN (NaN if none is)."""
    kept = values[~torch.isnan(values)]
    return float(kept.max()) if kept.numel() else math.nan


def per_vehicle(traj: PlatoonTrajectory) -> dict[str, Tensor]:
    """Per follower [N, Q]: RMS and largest |e| [m], largest |dv| [m/s], smallest gap [m],
    largest jerk [m/s^3], collided, and the share of steps the shield acted on."""
    e, dv, _ = _signals(traj)
    jerk = traj.grid(torch.diff(traj.a_e, dim=0).abs() / traj.dt)
    return {
        "rms_e": e.square().mean(0).sqrt(),
        "max_e": e.abs().amax(0),
        "max_dv": dv[:, 1:].abs().amax(0),
        "min_gap": traj.grid(torch.cat((traj.d, traj.d_final[None]))).amin(0),
        "jerk_max": jerk.amax(0) if jerk.shape[0] else torch.zeros_like(e[0]),
        "collided": traj.grid(traj.collided[-1]),
        "shield_share": traj.grid(traj.shield_active.to(traj.d.dtype)).mean(0),
    }


def summary(traj: PlatoonTrajectory) -> dict[str, Any]:
    """The string's figures over all its platoons (module docstring)."""
    gains = pair_gains(traj)
    _, dv, _ = _signals(traj)
    inf_v = dv.abs().amax(dim=0)
    jerk = torch.diff(traj.a_e, dim=0) / traj.dt
    steps = traj.shield_active.numel()
    return {
        "vehicles": traj.followers * traj.platoons,
        **{f"{name}_max": _largest(gains[name]) for name in GAINS},
        "amplification": _largest(_ratio(inf_v[-1], inf_v[1])),
        "amplification_leader": _largest(_ratio(inf_v[-1], inf_v[0])),
        "collisions": int(traj.collided[-1].sum()),
        "min_gap": float(torch.cat((traj.d.reshape(-1), traj.d_final)).min()),
        "jerk_rms": float(jerk.square().mean().sqrt()) if jerk.numel() else 0.0,
        "jerk_max": float(jerk.abs().max()) if jerk.numel() else 0.0,
        "shield_share": float(traj.shield_active.sum()) / steps,
        "emergency_share": float(traj.shield_emergency.sum()) / steps,
    }
