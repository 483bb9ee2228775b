"""What traffic does, measured the same way on lqrl's ring and on SUMO's records: arrays of
speeds v and accelerations a, [T, M] (steps after the transient, vehicles), NaN where a vehicle
is not on the network.

- `speed_std`: the standard deviation of the speed over space and time [m/s], every present
  vehicle-step one sample (the stop-and-go wave's size; Stern et al. 2018 report the same);
- `braking_events`: how many times a vehicle starts braking harder than `BRAKING` (its
  acceleration crosses below -BRAKING from above), summed over vehicles;
- the mean speed [m/s]; on the ring the flow N / C x mean speed [veh/h] is its throughput.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BRAKING", "braking_events", "mean_speed", "speed_std"]

BRAKING = 1.0
"""The deceleration [m/s^2] past which a vehicle counts as braking (about 0.1 g, braking a
driver feels; the ring's IDM humans brake comfortably at up to b = 1.5 m/s^2)."""


def speed_std(v: np.ndarray) -> float:
    """The speed's standard deviation over every present vehicle-step [m/s]."""
    return float(np.nanstd(v))


def mean_speed(v: np.ndarray) -> float:
    """The mean speed over every present vehicle-step [m/s]."""
    return float(np.nanmean(v))


def braking_events(a: np.ndarray) -> int:
    """Onsets of braking past `BRAKING` over [T, M] accelerations (module docstring)."""
    hard = a < -BRAKING
    before = np.nan_to_num(a[:-1], nan=0.0) >= -BRAKING
    return int((hard[1:] & before).sum())
