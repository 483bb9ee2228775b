"""Finite shots: <Z> as a device estimates it, from N measurements of the readout wire.

A measurement of one wire in the Z basis gives 0 with probability p0 = (1 + <Z>) / 2, so the
count of zeros in N shots is Binomial(N, p0) and the estimate 2 n0 / N - 1 is unbiased with
standard error sqrt((1 - <Z>^2) / N). Drawing that count from the exact (or noisy, readout
error included) <Z> has the distribution of N measurements of the simulated state: the other
wires are not read. `Shots` wraps any circuit evaluator so that each of its rows is estimated
this way, reproducibly from a torch.Generator, and counts the shots it spends, which is how
shifted circuits under parameter-shift each get their own shot budget.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from lqrl.limits import MAX_SHOTS

__all__ = [
    "MAX_SHOTS",
    "Shots",
    "check_shots",
    "estimate_expval",
    "shot_count",
    "standard_error",
]


Evaluator = Callable[[Tensor, Tensor], Tensor]


def check_shots(shots: object) -> int:
    """`shots` as an int in [1, MAX_SHOTS], else ValueError naming what is allowed."""
    if isinstance(shots, bool) or not isinstance(shots, int) or not 1 <= shots <= MAX_SHOTS:
        raise ValueError(f"shots must be an integer in [1, {MAX_SHOTS:.0e}], got {shots!r}")
    return shots


def shot_count(text: str) -> int | None:
    """'1000' -> 1000, 'exact' (or 'none') -> None; anything else is a ValueError."""
    text = text.strip()
    if text in ("exact", "none"):
        return None
    if not text.isdigit():
        raise ValueError(f"shots must be an integer in [1, {MAX_SHOTS:.0e}], got {text!r}")
    return check_shots(int(text))


def estimate_expval(expval: Tensor, shots: int, generator: torch.Generator | None = None) -> Tensor:
    """A `shots`-shot estimate of each <Z> in `expval` [*b] (not differentiable): 2 n0 / N - 1,
    n0 ~ Binomial(N, (1 + <Z>) / 2), in expval's dtype."""
    check_shots(shots)
    # Drawn on the CPU, so one seed gives the same shots on any device.
    p0 = (0.5 * (1.0 + expval.detach())).clamp(0.0, 1.0).cpu()
    n0 = torch.binomial(torch.full_like(p0, float(shots)), p0, generator=generator)
    return (2.0 * n0 / shots - 1.0).to(expval.device)


def standard_error(expval: Tensor, shots: int) -> Tensor:
    """The estimate's standard deviation sqrt((1 - <Z>^2) / N) at the true <Z>."""
    return ((1.0 - expval.square()).clamp_min(0.0) / shots).sqrt()


class Shots:
    """An evaluator (phi, weights) -> <Z> whose every output row is a `shots`-shot estimate.

    `spent` counts the shots drawn so far (N per estimated row, shifted circuits included);
    `generator` draws them and may be replaced between uses (the trainer reseeds it per update).
    """

    def __init__(self, shots: int, generator: torch.Generator | None = None) -> None:
        self.shots = check_shots(shots)
        self.generator = generator
        self.spent = 0

    def estimate(self, exact: Tensor) -> Tensor:
        """Every <Z> of `exact` [*b] replaced by its estimate from `shots` shots, counted."""
        self.spent += self.shots * exact.numel()
        return estimate_expval(exact, self.shots, self.generator)

    def wrap(self, evaluate: Evaluator) -> Evaluator:
        """`evaluate` with its outputs replaced by estimates."""

        def sampled(phi: Tensor, weights: Tensor) -> Tensor:
            with torch.no_grad():
                exact = evaluate(phi, weights)
            return self.estimate(exact)

        return sampled
