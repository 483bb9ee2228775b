"""Train an lqrl policy on Sugiyama's ring by backpropagation through lqrl's own ring
(`lqrl.traffic.ring`), then run it as `benchmarks/ring_table.py` runs its rows.

Training: Q rings of 22 IDM humans (230 m), `--controlled` cars of each (1 by default, or a
count per ring: 1,2,4) driven by the config's policy (`Experiment.policy`, clipped to the
plant's comfort limits as `lqrl traffic` clips it), the others human. The rings start from
wave states of the all-human ring (seeded starts, taken from `--settle` s for `--span` s,
every `--every` s) and run on from window to window: each update is one window of
`--window` s, its `ring_objective` (speed variance less mean speed, over the window's steps
after `--objective-warmup` s) differentiated through the rollout back to the window's start
(truncated backpropagation through time: the state a window starts from is a constant), the
gradient's norm clipped to `--clip`, one Adam step. Every `--reset` updates the rings start over
from fresh wave states, so the policy keeps meeting the wave it has to damp. Seeded and
deterministic on CPU.

The trained policy is written as an agent folder (config.json, agent.pt, agent.npy,
training_log.csv: `lqrl.train.checkpoints.save_member`, one log row per update with J the
ring objective), which `lqrl traffic --controlled agent --agent DIR` and `lqrl simulate --agent
DIR` load. Then the agent, loaded back from that folder, runs 400 s on the ring (figures over
the last 200 s, the start of seed 0) for 1, 2 and 4 controlled cars in lqrl's ring and in SUMO
(where libsumo is installed), beside the all-human, PI and LQR rows; a Markdown table in
ring_table's format.

    .venv/bin/python benchmarks/train_ring.py [--config configs/ideal.json] [--out runs/ring]
        [--set policy.input_scale=[8,8,8]] [--set policy.kind=mlp]

configs/ideal.json scales v_e by 100 m/s before encoding it (the highway's 15-35 m/s): on the
ring's 0-7 m/s its angle moves by 0.1 rad, and a policy that must track a speed is hard to
reach; `--set policy.input_scale=[8,8,8]` scales it as the gap and relative speed are (the
agent's config keeps the scale it was trained with).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from lqrl.agents import DTYPES
from lqrl.compare import load_contenders
from lqrl.config import Config, load_config
from lqrl.envs import Plant
from lqrl.experiment import Experiment
from lqrl.policies import LearnedPolicy
from lqrl.sim.traffic import TrafficSetup, run_traffic
from lqrl.traffic.ring import (
    Clipped,
    Ring,
    groups_of,
    human,
    ring_objective,
    ring_plant,
    simulate_ring,
)
from lqrl.train.checkpoints import git_commit, save_member
from lqrl.train.members import Member
from lqrl.train.update import Optimizer, OptState

COLUMNS = ("speed_std", "mean_speed", "braking_events", "collisions", "min_gap")


@dataclass(frozen=True)
class Settings:
    """How the policy is trained (module docstring): Q `rings`, `updates` Adam steps of
    learning rate `lr` on windows of `window` [s] whose objective starts after
    `objective_warmup` [s], weighs the mean speed by `speed_weight` [m/s] and the gap's
    shortfall below `safe_gap` [m] by `gap_weight` (`window`), the gradient's norm clipped to
    `clip`, the rings reset every `reset` updates to wave states of the all-human ring taken
    from `settle` [s] for `span` [s], every `every` [s], of `starts` seeded rings; ring q has
    the q-th (cyclically) of the comma-separated counts `controlled` of controlled cars, spread
    evenly as `lqrl traffic --controlled agent:COUNT` spreads them; `seed` seeds the draws."""

    rings: int = 8
    updates: int = 120
    lr: float = 0.03
    window: float = 60.0
    objective_warmup: float = 0.0
    speed_weight: float = 5.0
    safe_gap: float = 4.0
    gap_weight: float = 20.0
    clip: float = 1.0
    reset: int = 3
    settle: float = 0.0
    span: float = 400.0
    every: float = 20.0
    starts: int = 16
    controlled: str = "1"
    seed: int = 0


def rebase(positions: Tensor, ring: Ring, rings: int) -> Tensor:
    """Positions [N Q] (unwrapped, vehicle i ahead of i + 1) shifted per ring so that its last
    vehicle is at 0 m: the same gaps, numbers that stay small from window to window."""
    grid = positions.reshape(ring.vehicles, rings)
    return (grid - grid[-1]).reshape(-1)


def wave_states(
    plant: Plant, ring: Ring, settings: Settings, dtype: torch.dtype = torch.float64
) -> tuple[Tensor, Tensor]:
    """(positions, speeds) [S, N] of the all-human ring's wave: `settings.starts` rings from
    seeded perturbed starts (`Ring.start`), each taken every `every` s from `settle` s to
    `settle + 200` s."""
    q = settings.starts
    generator = torch.Generator().manual_seed(settings.seed)
    positions, speeds = ring.start(q, generator)
    grid = positions.reshape(ring.vehicles, q)
    # Ring.start wraps into [0, C): a last vehicle pushed behind 0 is put back behind the rest.
    grid[-1] = torch.where(grid[-1] > grid[-2], grid[-1] - ring.length, grid[-1])
    stride = round(settings.every / plant.dt)
    first = round(settings.settle / plant.dt)
    steps = first + round(settings.span / plant.dt)
    person = human(plant)
    traj = simulate_ring(
        plant,
        groups_of([("human", person)] * (ring.vehicles * q)),
        ring,
        grid.reshape(-1),
        speeds,
        steps,
    )
    taken = range(first, steps + 1, stride)
    p = torch.stack([rebase(traj.p[k], ring, q) for k in taken])
    v = torch.stack([traj.v[k] for k in taken])
    return per_ring(p, ring).to(dtype), per_ring(v, ring).to(dtype)


def per_ring(x: Tensor, ring: Ring) -> Tensor:
    """States [K, N Q] of K steps as [K Q, N], one ring's state per row."""
    q = x.shape[1] // ring.vehicles
    return x.reshape(x.shape[0], ring.vehicles, q).permute(0, 2, 1).reshape(-1, ring.vehicles)


def batch_of(p: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """Ring states [Q, N] as the ring's rows [N Q] (vehicle i of ring q at i Q + q)."""
    return p.T.reshape(-1), v.T.reshape(-1)


def window(
    policy: LearnedPolicy,
    experiment: Experiment,
    plant: Plant,
    ring: Ring,
    positions: Tensor,
    speeds: Tensor,
    steps: int,
    settings: Settings,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One window of `steps` steps of the rings [N Q] from (positions, speeds), the cars of
    `controlled_rows` driven by `policy` (clipped to the config's comfort limits as `lqrl traffic`
    clips it), the others human: (the objective, differentiable in the policy's parameters:
    `ring_objective` plus `gap_weight` times the controlled cars' mean squared shortfall of
    their gap below `safe_gap` [m^2], which a collision, frozen in the plant, would not show
    the gradient; the end positions, rebased, and speeds, detached; which rings had a
    collision [Q])."""
    q = positions.shape[0] // ring.vehicles
    u_min, u_max = experiment.config.plant.u_min, experiment.config.plant.u_max
    drivers = [("human", human(plant))] * (ring.vehicles * q)
    agent = Clipped(policy, u_min, u_max)
    rows = controlled_rows(ring, q, settings.controlled)
    for r in rows.tolist():
        drivers[r] = ("agent", agent)
    traj = simulate_ring(
        plant, groups_of(drivers), ring, positions, speeds, steps, differentiable=True
    )
    warmup = round(settings.objective_warmup / plant.dt)
    shortfall = torch.relu(settings.safe_gap - traj.d[warmup:, rows])
    objective = ring_objective(traj, warmup, settings.speed_weight)
    objective = objective + settings.gap_weight * (shortfall**2).mean()
    collided = traj.grid(traj.collided.any(0)).any(0)
    end_p = rebase(traj.p[-1].detach(), ring, q)
    return objective, end_p, traj.v[-1].detach(), collided


def controlled_rows(ring: Ring, rings: int, controlled: str) -> Tensor:
    """The rows [M] of the controlled cars of `rings` rings: ring q has the q-th (cyclically)
    of the counts in `controlled` (e.g. "1,2,4"), vehicles floor(j N / count), j < count, as
    `lqrl.sim.traffic.choose` places COUNT cars on the ring."""
    counts = [int(c) for c in controlled.split(",")]
    n = ring.vehicles
    rows = [
        (j * n // counts[q % len(counts)]) * rings + q
        for q in range(rings)
        for j in range(counts[q % len(counts)])
    ]
    return torch.tensor(sorted(rows))


def gradient(policy: LearnedPolicy, objective: Tensor) -> Tensor:
    """d objective / d theta [P] in theta's order, the entries no output sees set to zero."""
    params = [p for _, p in policy.theta_parameters()]
    grads = torch.autograd.grad(objective, params)
    flat = torch.cat([g.reshape(-1) for g in grads])
    unseen = policy.unseen()
    return flat if unseen is None else torch.where(unseen, torch.zeros_like(flat), flat)


def train(
    experiment: Experiment, policy: LearnedPolicy, settings: Settings
) -> tuple[list[dict[str, float]], Optimizer, OptState]:
    """Train `policy` in place (module docstring): (one log row per update, the optimiser and
    its state after the last)."""
    plant, ring = ring_plant(experiment.plant_with(False)), Ring()
    steps = round(settings.window / plant.dt)
    pool_p, pool_v = wave_states(plant, ring, settings)
    draws = torch.Generator().manual_seed(settings.seed + 1)
    optimizer = Optimizer("adam", settings.lr)
    theta = policy.theta()[None]
    state = optimizer.init(theta)
    rows: list[dict[str, float]] = []
    start = time.perf_counter()
    positions = speeds = None
    fresh = torch.ones(settings.rings, dtype=torch.bool)
    for k in range(settings.updates):
        if k % settings.reset == 0:
            fresh[:] = True
        if bool(fresh.any()):
            # New wave states for every ring at a reset and for a ring that had a collision
            # (its cars overlap: it cannot go on).
            picks = torch.randint(pool_p.shape[0], (settings.rings,), generator=draws)
            new_p, new_v = batch_of(pool_p[picks], pool_v[picks])
            if positions is None or speeds is None:
                positions, speeds = new_p, new_v
            else:
                redrawn = fresh.repeat(ring.vehicles)
                positions = torch.where(redrawn, new_p, positions)
                speeds = torch.where(redrawn, new_v, speeds)
        assert positions is not None and speeds is not None
        objective, positions, speeds, fresh = window(
            policy, experiment, plant, ring, positions, speeds, steps, settings
        )
        collided = int(fresh.sum())
        grad = gradient(policy, objective)
        norm = float(grad.norm())
        if not math.isfinite(norm):
            raise FloatingPointError(f"update {k + 1}: the gradient is not finite")
        clipped = grad * min(1.0, settings.clip / max(norm, 1e-300))
        theta, state = optimizer.step(theta, state, clipped[None])
        policy.set_theta(theta[0])
        wall = time.perf_counter() - start
        rows.append(
            {
                "episode": k + 1,
                "J": float(objective.detach()),
                "return": math.nan,
                "L_stab": math.nan,
                "L_barrier": math.nan,
                "L_region": math.nan,
                "violation_share": collided / settings.rings,
                "rmse_z": math.nan,
                "grad_norm": norm,
                "wall_s": wall,
                "circuit_evals": (k + 1) * steps * settings.rings,
                "shots": 0,
            }
        )
        print(
            f"update {k + 1:3d}  J {rows[-1]['J']:+.4f}  |g| {norm:.3g}  "
            f"collided {collided}  {wall:.0f} s",
            flush=True,
        )
    return rows, optimizer, state


def save_agent(
    folder: Path,
    cfg: Config,
    policy: LearnedPolicy,
    rows: list[dict[str, float]],
    optimizer: Optimizer,
    state: OptState,
) -> None:
    """The trained policy as an agent folder (`save_member`), its config's train.episodes the
    updates taken, so that the checkpoint is one of a complete run."""
    saved = cfg.model_copy(update={"train": cfg.train.model_copy(update={"episodes": len(rows)})})
    member = Member(seed=cfg.train.seed, cfg=saved, rows=rows, folder=folder)
    folder.mkdir(parents=True, exist_ok=True)
    theta = policy.theta()
    save_member(member, theta, optimizer, policy, state, 0, str(cfg.train.grad), git_commit())


def run_row(
    experiment: Experiment,
    engine: str,
    controlled: str | None,
    seeds: tuple[int, ...],
    agents: list,
) -> tuple[dict[str, float], float]:
    """ring_table's run: 400 s, figures over the last 200 s; (its means, wall time [s])."""
    setup = TrafficSetup(
        controlled=controlled, duration=400.0, warmup=200.0, seeds=seeds, engine=engine
    )
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        result = run_traffic(experiment, setup, agents, Path(folder) / "run", progress=False)
    return result.means, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="configs/ideal.json")
    parser.add_argument("--set", action="append", default=[], help="config overrides")
    parser.add_argument("--out", default="runs/ring", help="the agent folder written")
    parser.add_argument("--controllers", default="pi,lqr", help="rows beside the trained one")
    parser.add_argument("--engines", default="lqrl,sumo")
    for name, value in vars(Settings()).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = Settings(**{name: getattr(args, name) for name in vars(Settings())})
    cfg = load_config(args.config, args.set)
    experiment = Experiment(cfg)
    policy = experiment.policy(
        dtype=DTYPES[cfg.train.dtype], generator=torch.Generator().manual_seed(cfg.train.seed)
    )
    start = time.perf_counter()
    rows, optimizer, state = train(experiment, policy, settings)
    trained_s = time.perf_counter() - start
    out = Path(args.out)
    save_agent(out, cfg, policy, rows, optimizer, state)
    print(f"trained {settings.updates} updates in {trained_s:.0f} s; wrote {out}")
    (agent,) = load_contenders([out])
    agents = [(agent.label, experiment.executed(agent.controller))]
    engines = [e for e in args.engines.split(",") if e]
    if "sumo" in engines and importlib.util.find_spec("libsumo") is None:
        print("libsumo is not installed: lqrl's ring only")
        engines.remove("sumo")
    table = []
    for engine in engines:
        table.append(
            (f"all human ({engine}, seeds 0:3)", *run_row(experiment, engine, None, (0, 1, 2), []))
        )
        for name in ["agent", *(c for c in args.controllers.split(",") if c)]:
            for count in (1, 2, 4):
                label = f"{name}:{count} ({engine}, seed 0)"
                table.append((label, *run_row(experiment, engine, f"{name}:{count}", (0,), agents)))
    print(f"\nagent: {agent.label}, {policy.describe_theta()}\n")
    print("| ring | " + " | ".join(COLUMNS) + " | wall [s] |")
    print("|---|" + "---:|" * (len(COLUMNS) + 1))
    for label, means, wall in table:
        cells = " | ".join(f"{means[c]:.4g}" for c in COLUMNS)
        print(f"| {label} | {cells} | {wall:.1f} |")


if __name__ == "__main__":
    main()
