"""One training update, pure and batched over the members (DESIGN: a trainer is a pure update
function batched over members plus one loop around it, as an optimiser is in Optax).

`update(problem, theta, state, batch)` takes the members' parameters theta [P, n], their
optimiser state and the update's episodes (`lqrl.train.episodes`) and returns new ones with
each member's figures, all tensors over P: the gradient of J (eq. 10) by train.grad for every
member from ONE batched rollout (`lqrl.train.gradients.row_gradients`), each member's gradient
norm clipped to train.clip, one Adam or SGD (eq. 16) step that increases J, and a member whose
J or gradient is not finite left as it was (its `finite` flag false). Nothing is changed in
place, so an interrupt inside an update leaves the caller's state as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor

from lqrl.config import GradMethod
from lqrl.lyapunov import Judges
from lqrl.policies import LearnedPolicy, RowBatched, exact_circuit
from lqrl.results import measure_rows
from lqrl.train.episodes import Batch
from lqrl.train.gradients import row_gradients
from lqrl.train.objective import Objective

__all__ = ["Figures", "OptState", "Optimizer", "Problem", "Update", "update"]

MEASURED = ("return", "L_stab", "violation_share", "rmse_z")
"""The log's figures of each member's rollouts (`lqrl.results.ROW_METRICS`)."""


@dataclass(frozen=True)
class OptState:
    """The optimiser state of P members: the updates each has taken `step` [P] (float64) and
    Adam's moments [P, n] (None for SGD)."""

    step: Tensor
    exp_avg: Tensor | None = None
    exp_avg_sq: Tensor | None = None

    def rows(self, index: Tensor) -> OptState:
        """The state of the members at `index`."""
        return OptState(*(None if t is None else t[index] for t in self.tensors()))

    def scatter(self, index: Tensor, rows: OptState) -> OptState:
        """This state with the members at `index` replaced by `rows`."""
        parts = zip(self.tensors(), rows.tensors(), strict=True)
        return OptState(*(None if t is None else t.index_copy(0, index, r) for t, r in parts))

    def tensors(self) -> tuple[Tensor | None, ...]:
        return (self.step, self.exp_avg, self.exp_avg_sq)

    def where(self, keep: Tensor, other: OptState) -> OptState:
        """Rows of `other` where `keep` [P] is true, this state's elsewhere."""
        parts = []
        for mine, theirs in zip(self.tensors(), other.tensors(), strict=True):
            if mine is None or theirs is None:
                parts.append(mine)
                continue
            mask = keep.reshape(-1, *([1] * (mine.dim() - 1)))
            parts.append(torch.where(mask, theirs, mine))
        return OptState(*parts)


@dataclass(frozen=True)
class Optimizer:
    """train.optimizer over P rows at once, element-wise as torch.optim's Adam and SGD (no
    momentum, no weight decay) step one run: `step` descends the gradient it is given."""

    kind: Literal["adam", "sgd"]
    lr: float
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8

    def init(self, theta: Tensor) -> OptState:
        """The state of members that have taken no step."""
        step = torch.zeros(theta.shape[0], dtype=torch.float64, device=theta.device)
        if self.kind == "sgd":
            return OptState(step)
        return OptState(step, torch.zeros_like(theta), torch.zeros_like(theta))

    def step(self, theta: Tensor, state: OptState, grad: Tensor) -> tuple[Tensor, OptState]:
        """(theta, state) after one step down `grad` [P, n]."""
        step = state.step + 1
        if self.kind == "sgd":
            return theta - self.lr * grad, OptState(step)
        assert state.exp_avg is not None and state.exp_avg_sq is not None
        beta1, beta2 = self.betas
        exp_avg = torch.lerp(state.exp_avg, grad, 1 - beta1)
        exp_avg_sq = state.exp_avg_sq * beta2 + (1 - beta2) * grad * grad
        count = step.to(theta)[:, None]
        step_size = self.lr / (1 - beta1**count)
        denom = exp_avg_sq.sqrt() / (1 - beta2**count).sqrt() + self.eps
        return theta - step_size * exp_avg / denom, OptState(step, exp_avg, exp_avg_sq)


@dataclass(frozen=True)
class Problem:
    """What every update of a run shares: the gradient estimator and its settings, the policy
    whose rows theta are, the objective (its region states are the batch's), the judges of the
    logged decrease share, the optimiser and the clipping norm (None: none); `unseen` [n] the
    entries of theta no output depends on (`LearnedPolicy.unseen`), which no step moves."""

    method: GradMethod
    policy: LearnedPolicy
    objective: Objective
    judges: Judges
    optimizer: Optimizer
    clip: float | None
    fd_mode: str = "central"
    fd_step: float = 1e-4
    spsa_samples: int = 8
    shots: bool = False
    unseen: Tensor | None = None


@dataclass(frozen=True)
class Figures:
    """Each member's figures of one update, tensors [P]: the log's columns by name (J, the
    `MEASURED` figures, L_barrier, L_region, grad_norm), whether J and the gradient are finite,
    and the circuit evaluations each member's update cost."""

    columns: dict[str, Tensor]
    finite: Tensor
    circuit_evals: int


@dataclass(frozen=True)
class Update:
    """`update`'s result: theta [P, n], optimiser state and figures after the step."""

    theta: Tensor
    state: OptState
    figures: Figures


def update(problem: Problem, theta: Tensor, state: OptState, batch: Batch) -> Update:
    """One update of the members theta [P, n] (module docstring)."""
    members = theta.shape[0]
    objective = _objective(problem, batch)
    est = row_gradients(
        problem.method,
        problem.policy,
        objective,
        theta,
        batch.x0,
        batch.lead,
        fd_mode=problem.fd_mode,
        fd_step=problem.fd_step,
        spsa_samples=problem.spsa_samples,
        generators=batch.spsa,
    )
    region = est.region
    if problem.shots:
        # The log's region term is the exact circuit's: no shots spent on logging.
        with torch.no_grad(), exact_circuit(problem.policy):
            region = objective.region_term(RowBatched(problem.policy, theta), members)
    # The optimiser descends -J, each row clipped as its own run would be.
    grad = -est.grad
    if problem.unseen is not None:
        grad = torch.where(problem.unseen, 0.0, grad)
    norms = grad_norms(problem.policy, grad)
    limit = math.inf if problem.clip is None else problem.clip
    grad = grad * torch.clamp(limit / (norms + 1e-6), max=1.0)[:, None]
    finite = torch.isfinite(est.J.to(norms)) & torch.isfinite(norms)
    stepped, after = problem.optimizer.step(theta, state, torch.where(finite[:, None], grad, 0.0))
    columns = {
        "J": est.J,
        **measure_rows(est.traj, MEASURED, problem.judges, members),
        "L_barrier": est.barrier,
        "L_region": region,
        "grad_norm": norms,
    }
    return Update(
        torch.where(finite[:, None], stepped, theta),
        state.where(finite, after),
        Figures(columns, finite, est.circuit_evals),
    )


def _objective(problem: Problem, batch: Batch) -> Objective:
    """The objective with the batch's region states (the run's without them)."""
    penalty = problem.objective.region
    if batch.region is None or penalty is None:
        return problem.objective
    return replace(problem.objective, region=replace(penalty, states=batch.region))


def grad_norms(policy: LearnedPolicy, grad: Tensor) -> Tensor:
    """Each row's gradient norm [P] as `torch.nn.utils.clip_grad_norm_` takes it over the
    policy's parameters: the norm of the per-parameter norms."""
    # Each row contiguous: a reduction over a strided view of a wider row takes another path,
    # whose last bit may differ from a single run's (whose one row is contiguous).
    parts = [p.reshape(grad.shape[0], -1).contiguous() for p in policy.unflatten(grad)]
    per = torch.stack([torch.linalg.vector_norm(p, dim=1) for p in parts], dim=1)
    return torch.linalg.vector_norm(per, dim=1)
