"""The classical policy: an MLP with the quantum policy's normalisation and squashing."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from lqrl.policies.base import LearnedPolicy

__all__ = ["MLPPolicy"]


class _Linear(nn.Linear):
    """nn.Linear whose weight and bias may carry leading batch axes that broadcast against the
    input's (rows of theta, `LearnedPolicy.rows`); unbatched it is nn.Linear."""

    def forward(self, x: Tensor) -> Tensor:
        return (x.unsqueeze(-2) @ self.weight.mT).squeeze(-2) + self.bias


class MLPPolicy(LearnedPolicy):
    """u = rescale(tanh(f(x / input_scale))), f a tanh MLP (eq. 15 squashing).

    Same interface, normalisation and output squashing as `QuantumPolicy`; `hidden` gives the
    hidden widths of `net`, an nn.Sequential of linear layers and tanh. Weights start uniform in
    +-1/sqrt(fan_in) (PyTorch's nn.Linear rule) from the given generator, the output layer scaled
    by `init_gain`. theta holds every layer's weight, then every layer's bias. `overshoot` as
    in `lqrl.policies.base.squash`.
    """

    def __init__(
        self,
        u_min: float,
        u_max: float,
        input_scale: Sequence[float] = (1.0, 1.0, 1.0),
        *,
        hidden: Sequence[int] = (16,),
        init_gain: float = 1.0,
        dtype: torch.dtype = torch.float32,
        generator: torch.Generator | None = None,
        overshoot: float = 0.0,
    ) -> None:
        super().__init__(u_min, u_max, overshoot)
        real = torch.float64 if dtype in (torch.float64, torch.complex128) else torch.float32
        self.register_buffer("input_scale", torch.tensor(list(input_scale), dtype=real))
        widths = [3, *hidden, 1]
        layers: list[nn.Module] = []
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(widths)):
            layer = _Linear(fan_in, fan_out, dtype=real)
            bound = 1.0 / math.sqrt(fan_in) * (init_gain if i == len(widths) - 2 else 1.0)
            with torch.no_grad():
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)
            layers += [layer, nn.Tanh()]
        self.net = nn.Sequential(*layers[:-1])

    def theta_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """Every layer's weight, then every layer's bias (agent.npy's layout)."""
        named = list(self.named_parameters())
        return [item for item in named if item[0].endswith("weight")] + [
            item for item in named if item[0].endswith("bias")
        ]

    def forward(self, x: Tensor) -> Tensor:
        """u [*B] (m/s^2) for states x [*B, 3]."""
        return self.squash(self.net(x.to(self.input_scale.dtype) / self.input_scale)[..., 0])
