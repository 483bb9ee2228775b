"""What a run is built from, once, before it trains: the checks of what `lqrl train` cannot
train (one line each), the memory check of a population's rollout, and the `Setup`: the
experiment, the policy whose rows the members are, their initial weights (a generator seeded
with each member's seed) and the update's `Problem` (`lqrl.train.update`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from lqrl.agents import DTYPES
from lqrl.config import Config, GradMethod
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.limits import check_rollout
from lqrl.policies import LearnedPolicy, QuantumPolicy
from lqrl.quantum import DiffMethod
from lqrl.quantum.shots import Shots
from lqrl.train.objective import Objective, RegionPenalty
from lqrl.train.string_term import string_penalty
from lqrl.train.update import Optimizer, Problem
from lqrl.verify import Condition
from lqrl.verify.augmented import AugmentedCondition

__all__ = ["Setup", "check_population", "refuse"]


def refuse(cfg: Config, population: bool) -> None:
    """What `lqrl train` cannot train, as one line (`InputError`)."""
    tc = cfg.train
    if tc.grad == GradMethod.PARAM_SHIFT and cfg.policy.kind != "quantum":
        raise InputError(
            "train.grad=param-shift differentiates a circuit; policy.kind=mlp has none"
        )
    if cfg.execution.backend == "aer":
        raise InputError(
            "execution.backend=aer is for validation runs (simulate, compare, robustness); "
            "train on lqrl's engine (execution.backend=lqrl), shots and noise included"
        )
    if tc.grad == GradMethod.AUTOGRAD and cfg.execution.shots is not None:
        raise InputError(
            "train.grad=autograd cannot differentiate a sampled <Z> (execution.shots); "
            "train with --grad param-shift, or --grad fd --fd-mode spsa with a step above the "
            "shot noise (e.g. --set train.fd_step=0.05), as a device would"
        )
    if population and cfg.execution.shots is not None:
        raise InputError(
            "--seeds trains a population on the exact or noisy circuit; under execution.shots "
            "train one seed per run (--seed)"
        )


def check_population(cfg: Config, members: int, experiment: Experiment | None = None) -> None:
    """Refuse (`InputError`, `lqrl.limits.check_rollout`) a population of `members` whose
    update's rollout (every member's batch, with fd's perturbed rows) would not fit in memory,
    before anything of it is built; `experiment` is `cfg`'s where built already."""
    tc = cfg.train
    experiment = experiment or Experiment(cfg)
    rows = 1
    if tc.grad == GradMethod.FD:
        if tc.fd_mode == "central":
            template = experiment.policy(
                DiffMethod.AUTOGRAD, DTYPES[tc.dtype], torch.Generator().manual_seed(0)
            )
            rows += 2 * template.n_params
        else:
            rows += 2 * tc.spsa_samples
    grad = tc.grad != GradMethod.FD
    check_rollout(tc.batch * rows * members, experiment.training.steps, grad=grad)


@dataclass(frozen=True)
class Setup:
    """A run's fixed parts: its config, device and dtype, the experiment, the policy (the
    template that evaluates every member's row; a single run's returned policy), the members'
    initial theta [P, n], the update's problem, the region term's condition (None without
    one) and the shots of a single run under execution.shots."""

    cfg: Config
    device: str
    dtype: torch.dtype
    experiment: Experiment
    policy: LearnedPolicy
    theta: Tensor
    problem: Problem
    condition: Condition | AugmentedCondition | None
    shots: Shots | None

    @classmethod
    def of(cls, cfg: Config, device: str, seeds: Sequence[int], population: bool) -> Setup:
        """The setup of members `seeds` (module docstring)."""
        refuse(cfg, population)
        tc = cfg.train
        dtype = DTYPES[tc.dtype]
        experiment = Experiment(cfg)
        # Sized before any member is built: 65,536 members take a minute to build.
        check_population(cfg, len(seeds), experiment)
        circuit = DiffMethod(tc.grad.value) if tc.grad != GradMethod.FD else DiffMethod.AUTOGRAD
        thetas = []
        for seed in seeds:
            policy = experiment.policy(circuit, dtype, torch.Generator().manual_seed(seed))
            thetas.append(policy.theta())
        policy = policy.to(device)
        shots = None
        if cfg.execution.shots is not None and isinstance(policy, QuantumPolicy):
            # Drawn per update (`lqrl.train.episodes`); a policy loaded later is exact.
            shots = policy.vqc.shots = Shots(cfg.execution.shots)
        # A batch that does not tile the recordings surfaces here, before anything is written.
        try:
            experiment.training.draw(tc.batch, torch.Generator().manual_seed(0), dtype)
        except InputError as err:
            raise InputError(f"train.batch / scenario: {err}") from None
        condition = None
        objective = Objective(
            experiment.plant_with(shield=False),
            experiment.training_barrier,
            tc.barrier,
            platoon=string_penalty(cfg),
        )
        if tc.region is not None:
            region = tc.region
            if region.model == "certificate":
                condition = experiment.certificate_condition(region.a_max, region.kind)
            else:
                condition = experiment.condition(region.a_max, region.kind)
            empty = torch.zeros(len(seeds), 0, 3, dtype=dtype)
            penalty = RegionPenalty(
                condition,
                region.weight,
                empty,
                cfg.plant.u_min,
                cfg.plant.u_max,
                region.equilibrium,
                condition.default_core,
                region.levels[1],
            )
            objective = replace(objective, region=penalty)
        problem = Problem(
            tc.grad,
            policy,
            objective,
            experiment.judges,
            Optimizer(tc.optimizer, tc.lr),
            tc.clip,
            tc.fd_mode,
            tc.fd_step,
            tc.spsa_samples,
            shots is not None,
            None if (unseen := policy.unseen()) is None else unseen.to(device),
        )
        theta = torch.stack(thetas).to(device)
        return cls(cfg, device, dtype, experiment, policy, theta, problem, condition, shots)
