"""The nn.Module base of memoryless controllers, classical and learned."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["MemorylessController"]


class MemorylessController(nn.Module):
    """A controller u = pi(x) without memory, implementing the rollout's `Controller` protocol:
    subclasses give `forward(x) -> u`, x [B, 3] = (z, v_r, v_e) (eq. 1), u [B] the commanded ego
    acceleration in m/s^2 (the plant clips it to [u_min, u_max]).

    It is the rollout's `Pointwise` controller: `linearise` evaluates it on every step's states
    (`forward_steps`: step by step here; a subclass whose forward takes any leading axes does
    it in one call) and takes the slope by autograd; a subclass may give both in closed form.
    `deterministic` is True unless forward samples (a circuit's shot estimates).
    """

    deterministic: bool = True

    def initial_memory(self, x0: Tensor) -> Tensor:
        """No memory: [B, 0]."""
        return x0.new_zeros(x0.shape[0], 0)

    def step(self, x: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(u [B] in m/s^2, the empty memory) at state x [B, 3]."""
        return self(x), memory

    def forward_steps(self, x: Tensor) -> Tensor:
        """u [T, B] at the states x [T, B, 3] of every step of a rollout."""
        return torch.stack([self(x_k) for x_k in x])

    def linearise(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(u [T, B] with its graph to the parameters, du/dx [T, B, 3]) at the states
        x [T, B, 3] of every step of a rollout (`lqrl.envs.rollout.Pointwise`)."""
        with torch.enable_grad():
            x = x.detach().requires_grad_()
            u = self.forward_steps(x)
            if not u.requires_grad:
                return u, torch.zeros_like(x)
            # Each u depends on its own x only, so the gradient of their sum is every slope.
            (slope,) = torch.autograd.grad(u.sum(), x, retain_graph=True, allow_unused=True)
        return u, torch.zeros_like(x) if slope is None else slope
