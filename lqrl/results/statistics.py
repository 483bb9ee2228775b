"""Figures over seeds: the interquartile mean and its bootstrap interval.

The interquartile mean (IQM, the mean of the middle 50% of runs) is robust to a few failed or
lucky seeds and more efficient than the median (Agarwal et al. 2021, "Deep RL at the edge of
the statistical precipice"). Its 95% interval comes from a percentile bootstrap over the
seeds (scipy.stats.bootstrap), seeded, so a table is the same on every run. Within one
scenario the seeds are the only stratum, so the stratified bootstrap of that paper is this one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats

__all__ = ["BOOTSTRAP_RESAMPLES", "interval_text", "iqm", "iqm_columns", "iqm_interval"]

BOOTSTRAP_RESAMPLES = 2000
"""Bootstrap resamples per interval."""


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """The mean of the values between the 25th and 75th percentiles (25% trimmed each side)."""
    return float(stats.trim_mean(np.asarray(values, dtype=np.float64), 0.25))


def iqm_interval(
    values: Sequence[float] | np.ndarray, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """(IQM, lo, hi): the percentile-bootstrap interval of the IQM over the values (seeds);
    a point when there are fewer than 2 values or no spread."""
    data = np.asarray(values, dtype=np.float64)
    centre = iqm(data)
    if data.size < 2 or float(np.ptp(data)) == 0.0:
        return centre, centre, centre
    result = stats.bootstrap(
        (data,),
        lambda x, axis: stats.trim_mean(x, 0.25, axis=axis),
        confidence_level=confidence,
        n_resamples=BOOTSTRAP_RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    low, high = result.confidence_interval
    return centre, float(low), float(high)


def iqm_columns(values: Sequence[float] | np.ndarray, name: str) -> dict[str, float]:
    """{name: IQM, name_lo: low, name_hi: high} of `iqm_interval` over the finite values (a
    member stopped before its figures exist has none), NaN when there are none."""
    data = np.asarray(values, dtype=np.float64)
    data = data[np.isfinite(data)]
    centre, low, high = iqm_interval(data) if data.size else (math.nan,) * 3
    return {name: centre, f"{name}_lo": low, f"{name}_hi": high}


def interval_text(centre: float, low: float, high: float, fmt: str = "{:.4g}") -> str:
    """ "IQM [low, high]", each number in `fmt`: how every table shows a figure over seeds."""
    return f"{fmt.format(centre)} [{fmt.format(low)}, {fmt.format(high)}]"
