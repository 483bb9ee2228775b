"""The per-step reward of eq. 9 and what a step after a collision is worth."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

__all__ = ["Reward"]


@dataclass(frozen=True)
class Reward:
    """r_t = -w_z z^2 - w_a u^2 - w_j (u - u_prev)^2 (eq. 9), u_prev = 0 before the first step.

    Weights in [1/m^2], [s^4/m^2], [s^4/m^2]. A step after a collision gives -collision_penalty,
    so crashing never pays; a return is the plain sum of r_t over steps (no dt).
    """

    w_z: float
    w_a: float
    w_j: float
    collision_penalty: float

    def __call__(self, z: Tensor, u: Tensor, u_prev: Tensor) -> Tensor:
        """r_t of a counted step, shaped like z."""
        return -(self.w_z * z**2 + self.w_a * u**2 + self.w_j * (u - u_prev) ** 2)
