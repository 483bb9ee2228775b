"""What every learned policy shares: one flat parameter vector theta, the output squashing of
eq. 15, and evaluation of many theta rows at once."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn
from torch.func import functional_call
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from lqrl.control.base import MemorylessController
from lqrl.errors import InputError

__all__ = ["LearnedPolicy", "RowBatched", "by_rows", "rows_first", "squash", "steps_first"]


def squash(a: Tensor, u_min: float, u_max: float, overshoot: float = 0.0) -> Tensor:
    """u [m/s^2] = u_min + ((1 + overshoot) tanh(a) + 1) (u_max - u_min) / 2, clipped to
    [u_min, u_max]: eq. 15's tanh rescaled linearly when `overshoot` = 0. tanh only tends to
    the limits, so eq. 15 commands u_max only as a -> infinity; with overshoot > 0 the limits
    are reached at |a| = atanh(1 / (1 + overshoot)) and held beyond, as the LQR is clipped.
    Non-decreasing in a, so a bound on a bounds u."""
    # Halving is exact, so (y / 2) span and y (span / 2) are the same number: one op fewer.
    half_span = 0.5 * (u_max - u_min)
    if overshoot == 0.0:
        return u_min + (torch.tanh(a) + 1.0) * half_span
    reach = 1.0 + overshoot
    return (u_min + (reach * torch.tanh(a) + 1.0) * half_span).clamp(u_min, u_max)


class LearnedPolicy(MemorylessController):
    """A memoryless learned policy u = pi_theta(x) whose parameters form one flat vector theta.

    theta is the concatenation of the parameters in `theta_parameters()` order (the layout of
    agent.npy, `parameter_names`). Evaluating K rows of theta at once is `functional_call` with
    each parameter shaped [K, 1, *shape] against states [K, B, 3]: a subclass's forward must
    broadcast its parameters' leading axes against the states', which `RowBatched` relies on.
    """

    u_min: float
    u_max: float
    overshoot: float

    def __init__(self, u_min: float, u_max: float, overshoot: float = 0.0) -> None:
        super().__init__()
        if not u_min < u_max:
            raise InputError(f"u_min {u_min} must be below u_max {u_max}")
        if not 0.0 <= overshoot <= 1.0:
            raise InputError(f"overshoot {overshoot} must lie in [0, 1]")
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.overshoot = float(overshoot)

    def theta_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """(name, parameter) in theta's order; default: registration order."""
        return list(self.named_parameters())

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.theta_parameters())

    @property
    def parameter_shapes(self) -> tuple[tuple[int, ...], ...]:
        return tuple(tuple(p.shape) for _, p in self.theta_parameters())

    @property
    def n_params(self) -> int:
        """P, the length of theta."""
        return sum(p.numel() for _, p in self.theta_parameters())

    @property
    def dtype(self) -> torch.dtype:
        """The floating type of theta."""
        return self.theta_parameters()[0][1].dtype

    def describe_theta(self) -> str:
        """What theta holds, e.g. 'vqc.weights [2, 3, 3], s [], b []'."""
        return ", ".join(
            f"{name} {list(shape)}"
            for name, shape in zip(self.parameter_names, self.parameter_shapes, strict=True)
        )

    def unseen(self) -> Tensor | None:
        """Which entries of theta no output of the policy depends on, by its structure [P]
        (bool), or None where every entry counts: their gradient is round-off alone, which
        training leaves out rather than let an optimiser's normalised step walk them on noise.
        Default: None."""
        return None

    def theta(self) -> Tensor:
        """The flat parameter vector [P] (a copy, detached)."""
        return parameters_to_vector([p for _, p in self.theta_parameters()]).detach().clone()

    def set_theta(self, theta: Tensor) -> None:
        """Overwrite the parameters from a flat vector [P]."""
        if tuple(theta.shape) != (self.n_params,):
            raise InputError(
                f"theta: expected a vector of {self.n_params} values ({self.describe_theta()}), "
                f"got shape {tuple(theta.shape)}"
            )
        params = [p for _, p in self.theta_parameters()]
        with torch.no_grad():
            vector_to_parameters(theta.to(params[0]), params)

    def unflatten(self, theta: Tensor) -> list[Tensor]:
        """Rows of theta [*K, P] -> one tensor [*K, *shape] per parameter, in theta's order."""
        sizes = [p.numel() for _, p in self.theta_parameters()]
        parts = theta.split(sizes, dim=-1)
        return [
            part.reshape((*theta.shape[:-1], *shape))
            for part, shape in zip(parts, self.parameter_shapes, strict=True)
        ]

    def squash(self, a: Tensor) -> Tensor:
        """u [m/s^2] from the pre-activation a: eq. 15 with this policy's overshoot (`squash`)."""
        return squash(a, self.u_min, self.u_max, self.overshoot)

    def squash_slope(self, a: Tensor) -> tuple[Tensor, Tensor]:
        """(u, du/da) of `squash` at a: (1 + overshoot) (u_max - u_min) / 2 (1 - tanh^2 a),
        zero where the clip holds u at a limit (its gradient passes on the ends, as autograd's
        does)."""
        th = torch.tanh(a)
        reach, half_span = 1.0 + self.overshoot, 0.5 * (self.u_max - self.u_min)
        slope = (reach * half_span) * (1.0 - th * th)
        if self.overshoot == 0.0:
            return self.u_min + (th + 1.0) * half_span, slope
        value = self.u_min + (reach * th + 1.0) * half_span
        inside = (value >= self.u_min) & (value <= self.u_max)
        return value.clamp(self.u_min, self.u_max), slope * inside

    def bound(self, theta: Tensor | None = None) -> MemorylessController:
        """The policy as the controller of one rollout: its own theta (None) or K rows of theta
        [K, P] over K x B episodes (`RowBatched`'s layout). A subclass may compute what depends
        on theta alone once here instead of at every step, with the same numbers."""
        return self if theta is None else RowBatched(self, theta)

    def forward_steps(self, x: Tensor) -> Tensor:
        """u [T, B] at the states x [T, B, 3] of every step of a rollout, in one call."""
        return self(x)

    def rows(self, x: Tensor, theta: Tensor) -> Tensor:
        """u [K, B] for states x [K, B, 3] under parameter rows theta [K, P]."""
        parts = self.unflatten(theta)
        batched = {
            name: part[:, None] for name, part in zip(self.parameter_names, parts, strict=True)
        }
        return functional_call(self, batched, (x,))


class RowBatched(MemorylessController):
    """K parameter rows of one policy as a single controller over K x B episodes.

    The rollout's batch is the flattened [K * B] (row-major: row k holds episodes
    k*B .. k*B + B - 1); each step reshapes x to [K, B, 3] and evaluates `policy.rows`, which is
    how finite differences run all perturbed policies in one batched rollout.
    """

    def __init__(self, policy: LearnedPolicy, theta: Tensor) -> None:
        super().__init__()
        self.policy = policy
        self.theta_rows = theta

    def bound(self) -> MemorylessController:
        """The rows as the controller of one rollout (`LearnedPolicy.bound`)."""
        return self.policy.bound(self.theta_rows)

    @property
    def deterministic(self) -> bool:  # type: ignore[override]
        return self.policy.deterministic

    def forward(self, x: Tensor) -> Tensor:
        k = self.theta_rows.shape[0]
        return self.policy.rows(x.reshape(k, -1, 3), self.theta_rows).reshape(-1)

    def forward_steps(self, x: Tensor) -> Tensor:
        """u [T, K * B] at the states x [T, K * B, 3] of every step, in one call (`by_rows`)."""
        return by_rows(self, x, self.theta_rows.shape[0])


def by_rows(controller: MemorylessController, x: Tensor, rows: int) -> Tensor:
    """u [T, K * B] of a controller of K parameter rows over K x B episodes (`RowBatched`'s
    layout) at the states x [T, K * B, 3] of every step: one call on each row's T x B states,
    gathered row by row."""
    grouped = rows_first(x, rows)
    u = controller(grouped.reshape(-1, grouped.shape[-1]))
    return steps_first(u.reshape(grouped.shape[:2]), x.shape[0])


def rows_first(x: Tensor, rows: int) -> Tensor:
    """x [T, K * B, *e] (every step of K rows' episodes) -> [K, T * B, *e], each row's steps
    together (a copy)."""
    steps, n = x.shape[:2]
    grouped = x.reshape(steps, rows, n // rows, *x.shape[2:]).transpose(0, 1)
    return grouped.reshape(rows, steps * (n // rows), *x.shape[2:])


def steps_first(y: Tensor, steps: int) -> Tensor:
    """The inverse of `rows_first`: y [K, T * B, *e] -> [T, K * B, *e]."""
    rows, n = y.shape[:2]
    split = y.reshape(rows, steps, n // steps, *y.shape[2:]).transpose(0, 1)
    return split.reshape(steps, rows * (n // steps), *y.shape[2:])


@contextmanager
def exact_circuit(policy: LearnedPolicy) -> Iterator[None]:
    """The policy's circuit without `execution.shots` inside the block (a policy without a
    circuit as it is): what a log or a summary reports is the exact circuit's."""
    vqc = getattr(policy, "vqc", None)
    shots = None if vqc is None else vqc.shots
    if vqc is not None:
        vqc.shots = None
    try:
        yield
    finally:
        if vqc is not None:
            vqc.shots = shots
