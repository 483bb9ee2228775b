"""Platoons (`lqrl.traffic`): the issue's targets, each measured here, on one torch thread.

    .venv/bin/python benchmarks/bench_platoon.py                     # every part
    .venv/bin/python benchmarks/bench_platoon.py --parts scale --agent runs/default

- `scale`: 100 platoons of 100 followers (10,000 vehicles) in one batched rollout of `--steps`
  steps, vehicle-steps per second for the LQR, the CTH and the quantum agent, beside the same
  platoon stepped one vehicle at a time in a Python loop (each vehicle a batch of one through
  `Plant.step`, what `ACCEnv.step` runs, and its controller on one state) on a platoon of 10;
  interleaved rounds, medians, ratios within this run.
- `strings`: the largest L2 gain of the spacing error ||e_i|| / ||e_{i-1}|| over 8 followers
  behind each leader, on the nominal vehicle (configs/ideal.json's: no lag, delay or sensor
  errors) and on the embedded default's realistic one (with and without its sensor noise).
- `emergency`: shielded platoons of 8 and 100 on `emergency` (4 platoons each), every
  controller and IDM humans behind and in front of automated vehicles: collisions.
- `mixed`: every third follower automated, the rest IDM with a 0.6 s reaction delay, against
  IDM alone: the speed deviation's amplification from the first to the last follower, and
  collisions (a collided vehicle is frozen, so its string's amplification stops there).

Without `--agent`, the embedded default's agent is trained first (seed 0, about a minute).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from typing import Any

import torch

from lqrl.agents import load_agent
from lqrl.config import Config, load_config, update_config
from lqrl.experiment import Experiment
from lqrl.sim.platoon import PlatoonSetup, build, leaders
from lqrl.traffic import Leader, simulate
from lqrl.traffic.metrics import summary
from lqrl.traffic.spec import parse_spec

LEADERS = ("paper", "step:-5:-2", "step:-5:-5", "sine:1", "sine:4")


def _agent(path: str | None) -> Any:
    if path is None:
        from lqrl.train import train

        print("training the embedded default's agent (seed 0) ...", flush=True)
        folder = tempfile.mkdtemp(prefix="bench-platoon-")
        return train(Config(), folder, progress=False).policy
    policy, _ = load_agent(path)
    return policy


def _run(
    cfg: Config, agent: Any, specs: list[str], leader: str, followers: int, **kw: Any
) -> tuple[list[dict[str, Any]], float]:
    """(summary per spec, wall [s] of the rollout) of one batched run of every spec."""
    experiment = Experiment(cfg)
    setup = PlatoonSetup(
        specs=tuple(parse_spec(s) for s in specs), followers=followers, leader=leader, **kw
    )
    base = leaders(experiment, leader, setup.platoons, setup.duration)
    lead = Leader.concat([base] * len(specs))
    string, _, _, _ = build(experiment, setup, [("agent", experiment.executed(agent))], lead)
    start = time.perf_counter()
    traj = simulate(string, lead)
    wall = time.perf_counter() - start
    q = setup.platoons
    rows = [summary(traj.select(torch.arange(v * q, (v + 1) * q))) for v in range(len(specs))]
    return rows, wall


def _loop(cfg: Config, controller: Any, followers: int, steps: int) -> float:
    """Wall [s] of `followers` vehicles behind the paper's leader for `steps` steps, one
    vehicle at a time: each a batch of one through `Plant.step`, its controller on one state."""
    experiment = Experiment(cfg)
    plant = experiment.plant_with(False)
    base = leaders(experiment, "paper", 1, steps * plant.dt)
    x0 = torch.tensor([[0.0, 0.0, float(base.v[0, 0])]], dtype=torch.float64)
    states = [plant.initial(x0) for _ in range(followers)]
    memories = [controller.initial_memory(x0) for _ in range(followers)]
    start = time.perf_counter()
    with torch.no_grad():
        for k in range(steps):
            a_pred, v_pred = base.a[k], base.v[k + 1]
            for i in range(followers):
                x = plant.measure(states[i])
                u, memories[i] = controller.step(x, memories[i])
                log, states[i] = plant.step(states[i], u, a_pred, v_pred)
                a_pred, v_pred = log.a_e, states[i].v_e
    return time.perf_counter() - start


def scale(cfg: Config, agent: Any, steps: int, rounds: int) -> None:
    experiment = Experiment(cfg)
    loops = {
        "lqr": experiment.controller("lqr"),
        "cth": experiment.controller("cth"),
        "agent": agent,
    }
    batched: dict[str, list[float]] = {name: [] for name in loops}
    looped: dict[str, list[float]] = {name: [] for name in loops}
    loop_followers, loop_steps = 10, 40
    duration = steps * cfg.plant.dt
    for _ in range(rounds):
        for name, controller in loops.items():
            _, wall = _run(cfg, agent, [name], "paper", 100, platoons=100, duration=duration)
            batched[name].append(10_000 * steps / wall)
            wall = _loop(cfg, experiment.executed(controller), loop_followers, loop_steps)
            looped[name].append(loop_followers * loop_steps / wall)
    print(f"\n10,000 vehicles (100 x 100), {steps} steps, median of {rounds} interleaved rounds:\n")
    print("| controller | batched [vehicle-steps/s] | Python loop [vehicle-steps/s] | ratio |")
    print("|---|---:|---:|---:|")
    for name in loops:
        b, p = statistics.median(batched[name]), statistics.median(looped[name])
        print(f"| {name} | {b:,.0f} | {p:,.0f} | {b / p:.0f}x |")


def strings(cfg: Config, agent: Any) -> None:
    ideal = load_config("configs/ideal.json")
    exact = update_config(cfg, {"plant": {"sensors": {"gap": 0.0, "v_r": 0.0, "v_e": 0.0}}})
    plants = {"nominal": ideal, "realistic": cfg, "realistic, exact sensors": exact}
    specs = ["agent", "lqr", "cth"]
    print("\nLargest L2 gain of the spacing error, 8 followers, 60 s:\n")
    print("| plant | leader | " + " | ".join(specs) + " |")
    print("|---|---|" + "---:|" * len(specs))
    for label, plant_cfg in plants.items():
        for leader in LEADERS:
            rows, _ = _run(plant_cfg, agent, specs, leader, 8)
            gains = " | ".join(f"{r['l2_z_max']:.3f}" for r in rows)
            print(f"| {label} | {leader} | {gains} |")


def emergency(cfg: Config, agent: Any) -> None:
    # The emergency leader starts up to 35 m/s: humans wishing for 40 m/s (IDM's v0).
    human, slow = "idm[v0=40]", "idm[v0=40,reaction=0.6]"
    specs = ["agent", "lqr", "cth", human, f"agent,{human}", f"{human},agent", f"{slow},agent"]
    print("\nShielded platoons on `emergency` (4 platoons each): collisions, AEB share\n")
    print("| followers | " + " | ".join(specs) + " |")
    print("|---:|" + "---:|" * len(specs))
    for n in (8, 100):
        rows, _ = _run(cfg, agent, specs, "emergency", n, platoons=4, shield=True, duration=30.0)
        cells = " | ".join(f"{r['collisions']} ({r['emergency_share']:.1%})" for r in rows)
        print(f"| {n} | {cells} |")


def mixed(cfg: Config, agent: Any) -> None:
    human = "idm[reaction=0.6]"
    specs = [human, f"{human},{human},agent", f"{human},{human},lqr"]
    print("\nSpeed deviation amplification, last / first follower (collisions), 30 x 120 s:\n")
    print("| leader | " + " | ".join(specs) + " |")
    print("|---|" + "---:|" * len(specs))
    for leader in ("step:-5:-2", "sine:1"):
        rows, _ = _run(cfg, agent, specs, leader, 30, duration=120.0)
        cells = " | ".join(f"{r['amplification']:.3f} ({r['collisions']})" for r in rows)
        print(f"| {leader} | {cells} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=["scale", "strings", "emergency", "mixed"])
    parser.add_argument("--agent", help="a trained agent (default: train the default's)")
    parser.add_argument("--config", help="JSON config (default: the embedded default)")
    parser.add_argument("--steps", type=int, default=100, help="steps of the scale rollout")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    agent = _agent(args.agent)
    for part in args.parts:
        {
            "scale": lambda: scale(cfg, agent, args.steps, args.rounds),
            "strings": lambda: strings(cfg, agent),
            "emergency": lambda: emergency(cfg, agent),
            "mixed": lambda: mixed(cfg, agent),
        }[part]()


if __name__ == "__main__":
    main()
