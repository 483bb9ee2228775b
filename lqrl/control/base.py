"""The nn.Module base of memoryless controllers, classical and learned."""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["MemorylessController"]


class MemorylessController(nn.Module):
    """A controller u = pi(x) without memory, implementing the rollout's `Controller` protocol:
    subclasses give `forward(x) -> u`, x [B, 3] = (z, v_r, v_e) (eq. 1), u [B] the commanded ego
    acceleration in m/s^2 (the plant clips it to [u_min, u_max])."""

    def initial_memory(self, x0: Tensor) -> Tensor:
        """No memory: [B, 0]."""
        return x0.new_zeros(x0.shape[0], 0)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(u [B] in m/s^2, the empty memory) at state x [B, 3]."""
        return self(x), memory
