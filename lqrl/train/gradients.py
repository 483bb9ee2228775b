"""Three estimators of dJ/dtheta for one rollout objective (eq. 10; DESIGN: one rollout, three
gradients).

- `autograd`: backpropagation through the whole batched rollout (BPTT), the circuit by backprop.
- `param-shift`: the same graph, the circuit differentiated by its parameter-shift Function
  (only expectation values of shifted circuits, as on hardware: d<Z>/dangle =
  [<Z>(angle + pi/2) - <Z>(angle - pi/2)] / 2 for every weight and encoding angle); the plant,
  encoding and squashing by autograd. Equal to `autograd` up to float round-off.
- `fd`: the paper's method (section III-F), black-box: J at theta +- h e_i for every coordinate
  (`central`, 2P + 1 rows with the centre) or at theta +- h Delta_s for random sign vectors
  Delta_s (`spsa`, 2S + 1 rows), all rows simulated as ONE rollout of K x B episodes
  (`RowBatched`). No backpropagation.

The names are one vocabulary with the circuit's (`lqrl.config.GradMethod`,
`lqrl.quantum.DiffMethod`): `autograd` and `param-shift` run the circuit under the diff method of
the same name. Each returns the gradient as a flat vector [P] in theta's order, J at theta, the
unperturbed trajectory and the number of circuit evaluations it cost (one per <Z> row).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lqrl.config import GradMethod
from lqrl.envs import LeadProfile, Trajectory
from lqrl.envs.rollout import takes_adjoint
from lqrl.errors import InputError
from lqrl.policies import LearnedPolicy, QuantumPolicy, RowBatched
from lqrl.quantum import DiffMethod
from lqrl.train.objective import Objective

__all__ = ["METHODS", "Gradient", "RowGradients", "compare_methods", "gradient", "row_gradients"]

METHODS = tuple(GradMethod)


@dataclass(frozen=True)
class Gradient:
    """dJ/dtheta [P] (detached), J at theta, its trajectory (detached) and circuit evaluations."""

    grad: Tensor
    J: float
    traj: Trajectory
    circuit_evals: int


@dataclass(frozen=True)
class RowGradients:
    """`row_gradients`: dJ_k/dtheta_k [K, P] (detached) and J_k [K] of K parameter rows, their
    trajectory over K x B episodes (detached, row-major), each row's circuit evaluations, and
    the region and barrier terms [K] inside each J_k (`Objective.rows`; zeros without them)."""

    grad: Tensor
    J: Tensor
    traj: Trajectory
    circuit_evals: int
    region: Tensor
    barrier: Tensor


def gradient(
    method: str,
    policy: LearnedPolicy,
    objective: Objective,
    x0: Tensor,
    lead: LeadProfile,
    *,
    fd_mode: str = "central",
    fd_step: float = 1e-4,
    spsa_samples: int = 8,
    generator: torch.Generator | None = None,
) -> Gradient:
    """dJ/dtheta at the policy's current theta by `method` (see the module docstring).

    x0 [B, 3] and `lead` are the batch of episodes `objective` is taken over; `generator` draws
    SPSA's directions. One row of `row_gradients`.
    """
    rows = row_gradients(
        method,
        policy,
        objective,
        policy.theta()[None],
        x0,
        lead,
        fd_mode=fd_mode,
        fd_step=fd_step,
        spsa_samples=spsa_samples,
        generators=[generator],
    )
    return Gradient(rows.grad[0], float(rows.J[0]), rows.traj, rows.circuit_evals)


def row_gradients(
    method: str,
    policy: LearnedPolicy,
    objective: Objective,
    theta: Tensor,
    x0: Tensor,
    lead: LeadProfile,
    *,
    fd_mode: str = "central",
    fd_step: float = 1e-4,
    spsa_samples: int = 8,
    generators: Sequence[torch.Generator | None] | None = None,
) -> RowGradients:
    """dJ_k/dtheta_k for K independent rows theta [K, P] of the policy (a population), all
    from ONE batched rollout: row k runs episodes x0[k * B : (k + 1) * B] of x0 [K * B, 3]
    (and of `lead`) and its own region states when the objective's are [K, M, 3].
    `generators[k]` draws row k's SPSA directions. The policy's own theta is not used.
    """
    if method not in METHODS:
        raise InputError(f"gradient method must be one of {', '.join(METHODS)}, got {method!r}")
    method = GradMethod(method)
    k = theta.shape[0]
    if x0.shape[0] % k:
        raise ValueError(f"x0's {x0.shape[0]} episodes do not split into {k} rows")
    if method == GradMethod.FD:
        chosen = [None] * k if generators is None else list(generators)
        return _finite_differences(
            policy, objective, theta, x0, lead, fd_mode, fd_step, spsa_samples, chosen
        )
    return _backprop(method, policy, objective, theta, x0, lead)


def _backprop(
    method: GradMethod,
    policy: LearnedPolicy,
    objective: Objective,
    theta: Tensor,
    x0: Tensor,
    lead: LeadProfile,
) -> RowGradients:
    k = theta.shape[0]
    steps, batch = lead.steps, x0.shape[0] // k
    rows = theta.detach().clone().requires_grad_()
    if isinstance(policy, QuantumPolicy):
        previous = policy.vqc.diff_method
        policy.vqc.diff_method = DiffMethod(method.value)
        controller = RowBatched(policy, rows)
        # Differentiated as a whole (`lqrl.envs.rollout`), the rollout evaluates the circuit on
        # every step's states once more, all at once; recorded step by step it does not.
        adjoint = takes_adjoint(controller, objective.plant)
        try:
            J, traj, region, barrier = objective.rows(controller, x0, lead, k)
            (grad,) = torch.autograd.grad(J.sum(), [rows])
        finally:
            policy.vqc.diff_method = previous
        sampled = 0 if objective.region is None else objective.region.states.shape[-2]
        platoon = (0, 0, 0) if objective.platoon is None else objective.platoon.evaluations
        evals = steps * batch * (2 if adjoint else 1) + sampled + platoon[0]
        if method == GradMethod.PARAM_SHIFT:
            k_w, k_phi = policy.vqc.weights.numel(), policy.vqc.n_qubits
            # Every step shifts each weight twice per episode, and each encoding angle: the
            # state depends on theta from the second step on, and the adjoint asks for the
            # slope at the first step too, where a recorded rollout's constant x0 needs none.
            # Sampled states need no input gradient.
            phi_steps = steps if adjoint else steps - 1
            evals += batch * 2 * (steps * k_w + phi_steps * k_phi) + sampled * 2 * k_w
            # The platoon term's linearisation: one state fixed, six moving with theta.
            evals += 2 * (platoon[1] * k_w + platoon[2] * (k_w + k_phi))
    elif method == GradMethod.PARAM_SHIFT:
        raise InputError("--grad param-shift differentiates a circuit; the mlp policy has none")
    else:
        J, traj, region, barrier = objective.rows(RowBatched(policy, rows), x0, lead, k)
        (grad,) = torch.autograd.grad(J.sum(), [rows])
        evals = 0
    return RowGradients(grad, J.detach(), traj.detach(), evals, region.detach(), barrier.detach())


def _finite_differences(
    policy: LearnedPolicy,
    objective: Objective,
    theta: Tensor,
    x0: Tensor,
    lead: LeadProfile,
    mode: str,
    step: float,
    samples: int,
    generators: list[torch.Generator | None],
) -> RowGradients:
    k, n = theta.shape
    batch = x0.shape[0] // k
    if mode == "central":
        directions = torch.eye(n, dtype=theta.dtype, device=theta.device).expand(k, n, n)
    elif mode == "spsa":
        # Rademacher directions, drawn on the CPU so a seed gives the same ones on any device.
        signs = torch.stack(
            [
                torch.randint(0, 2, (samples, n), generator=generator, dtype=torch.int64)
                for generator in generators
            ]
        )
        directions = (2 * signs - 1).to(theta)
    else:
        raise InputError(f"train.fd_mode must be 'central' or 'spsa', got {mode!r}")
    centre = theta[:, None]
    # Per row: the centre, then the + and the - perturbations ([K, R, P], R = 2m + 1).
    rows = torch.cat((centre, centre + step * directions, centre - step * directions), 1)
    r = rows.shape[1]
    # Row k's episodes, once for each of its R perturbed rows.
    episodes = (torch.arange(k)[:, None, None] * batch + torch.arange(batch)).expand(k, r, batch)
    episodes = episodes.reshape(-1)
    with torch.no_grad():
        batched = RowBatched(policy, rows.reshape(k * r, n))
        per_row, traj, region, barrier = objective.rows(
            batched, x0[episodes.to(x0.device)], lead.select(episodes), k * r
        )
        per_row = per_row.reshape(k, r)
    m = directions.shape[1]
    slopes = (per_row[:, 1 : 1 + m] - per_row[:, 1 + m :]) / (2.0 * step)
    # Central: slopes are the partial derivatives; SPSA: average of slope_s * Delta_s
    # (Delta_s has +-1 entries, so 1/Delta = Delta).
    grad = slopes if mode == "central" else (slopes[..., None] * directions).mean(1)
    sampled = 0 if objective.region is None else objective.region.states.shape[-2]
    if objective.platoon is not None:
        sampled += objective.platoon.evaluations[0]
    evals = r * (batch * lead.steps + sampled) if isinstance(policy, QuantumPolicy) else 0
    centres = (torch.arange(k)[:, None] * r * batch + torch.arange(batch)).reshape(-1)
    return RowGradients(
        grad,
        per_row[:, 0],
        traj.select(centres),
        evals,
        region.reshape(k, r)[:, 0],
        barrier.reshape(k, r)[:, 0],
    )


def compare_methods(
    policy: LearnedPolicy,
    objective: Objective,
    x0: Tensor,
    lead: LeadProfile,
    *,
    fd_step: float = 1e-4,
) -> list[dict[str, Any]]:
    """The gradient of J at the policy's theta by every method that applies, side by side.

    One row per method: J, the gradient's norm, its largest deviation from autograd's relative
    to autograd's largest component (max_i |g_i - g_ref,i| / max_i |g_ref,i|), wall time [s]
    and circuit evaluations. param-shift is left out for a policy without a circuit.
    """
    methods = [
        m for m in METHODS if m != GradMethod.PARAM_SHIFT or isinstance(policy, QuantumPolicy)
    ]
    # One untimed pass first, so no method's wall time carries the first call's set-up cost.
    for method in methods:
        gradient(method, policy, objective, x0, lead, fd_step=fd_step)
    rows, reference = [], None
    for method in methods:
        start = time.perf_counter()
        result = gradient(method, policy, objective, x0, lead, fd_step=fd_step)
        wall = time.perf_counter() - start
        reference = result.grad if reference is None else reference
        scale = float(reference.abs().max())
        deviation = float((result.grad - reference).abs().max())
        rows.append(
            {
                "method": str(method),
                "J": result.J,
                "grad_norm": float(result.grad.norm()),
                "max_rel_diff": deviation / scale if scale > 0 else deviation,
                "wall_s": wall,
                "circuit_evals": result.circuit_evals,
            }
        )
    return rows
