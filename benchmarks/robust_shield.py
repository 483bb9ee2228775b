"""The robust shield against its targets: no collision and the gap never below d_min for every
plant inside its bounds, and no cost in nominal following.

Plants: every corner of the embedded default's bounds (actuator lag 0 or 0.5 s, delay 0 or
0.2 s, brake gain 0.8 or 1.2, drive gain 0.8 or 1.0, sensors exact or at the bounds' sigmas:
gap 0.5 m, v_r 0.3 m/s, v_e 0.1 m/s truncated at 3 sigma) and 20 random plants inside them,
each episode of a family run on each plant as one batched rollout. Families: hard-brake,
emergency (1024 episodes), cut-in, stop-and-go and the 11 NGSIM leads, for the LQR on the
augmented model, CTH, the MLP and the default quantum agent (trained here, seed 0), and a
uniformly random policy over 1000 episodes of each family. Then the nominal cost on `paper` and
NGSIM: the share of steps the shield acts on and RMSE_z with and without it, on the nominal
plant.

    .venv/bin/python benchmarks/robust_shield.py [--quick]
"""

from __future__ import annotations

import argparse
import itertools
import time
from dataclasses import replace

import torch

from lqrl.config import Config, apply_overrides, update_config
from lqrl.control import MemorylessController
from lqrl.envs import rollout
from lqrl.envs.vehicle import EgoDraw
from lqrl.experiment import Experiment
from lqrl.results import measure
from lqrl.train import train

F64 = torch.float64
CHUNK = 8
FAMILIES = {"hard-brake": 64, "emergency": 1024, "cut-in": 64, "stop-and-go": 1, "ngsim": None}


class Uniform(MemorylessController):
    """u uniform in [-3, 3] m/s^2 each step, seeded."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (torch.rand(x.shape[0], generator=self.gen, dtype=F64) * 6 - 3).to(x)


def plants(cfg: Config, count: int, gen: torch.Generator) -> list[dict]:
    """The corners of the bounds and `count` random plants inside them."""
    bounds = cfg.lyapunov.shield.bounds
    assert bounds is not None
    clip = cfg.plant.sensors.clip
    top = (bounds.gap / clip, bounds.v_r / clip, bounds.v_e / clip)
    out = []
    for tau, delay, brake, drive, noisy in itertools.product(
        (0.0, bounds.tau), (0.0, bounds.delay), (bounds.brake_gain, 1.2), (0.8, bounds.drive_gain),
        (False, True),
    ):  # fmt: skip
        out.append({"tau": tau, "delay": delay, "brake_gain": brake, "drive_gain": drive,
                    "sigma": top if noisy else (0.0, 0.0, 0.0)})  # fmt: skip
    for _ in range(count):
        u = torch.rand(8, generator=gen, dtype=F64).tolist()
        out.append(
            {
                "tau": u[0] * bounds.tau,
                "delay": u[1] * bounds.delay,
                "brake_gain": bounds.brake_gain + u[2] * (1.2 - bounds.brake_gain),
                "drive_gain": 0.8 + u[3] * (bounds.drive_gain - 0.8),
                "sigma": tuple(s * v for s, v in zip(top, u[4:7], strict=True)),
            }
        )
    return out


def vehicles(specs: list[dict], batch: int, steps: int, clip: float, gen: torch.Generator):
    """`batch` episodes per plant, plant-major, as one EgoDraw."""
    parts = []
    for spec in specs:
        full = torch.ones(batch, dtype=F64)
        normal = torch.randn(steps, batch, 3, generator=gen, dtype=F64).clamp(-clip, clip)
        noise = normal * torch.tensor(spec["sigma"], dtype=F64)
        parts.append(
            EgoDraw(
                full * spec["tau"],
                full * spec["delay"],
                full * spec["drive_gain"],
                full * spec["brake_gain"],
                noise,
            )
        )
    names = ("tau", "delay", "drive_gain", "brake_gain")
    return EgoDraw(
        *(torch.cat([getattr(p, n) for p in parts]) for n in names),
        noise=torch.cat([p.noise for p in parts], dim=1),
    )


def family_run(cfg: Config, family: str, episodes: int | None, controller, specs, gen) -> dict:
    """One family on every plant, CHUNK plants to a batched rollout so its memory stays bounded."""
    experiment = Experiment(update_config(cfg, {"scenario": {"name": family}}))
    x0, lead = experiment.evaluation.draw(episodes, gen, F64)
    n = lead.batch
    keys = ["episodes", "collisions", "min_gap", "decel_max", "jerk_max", "shield_share"]
    rows = []
    for start in range(0, len(specs), CHUNK):
        part = specs[start : start + CHUNK]
        drawn = lead.select(torch.arange(len(part) * n) % n)
        drawn = replace(drawn, ego=vehicles(part, n, lead.steps, cfg.plant.sensors.clip, gen))
        with torch.no_grad():
            traj = rollout(controller, experiment.plant_with(True), x0.repeat(len(part), 1), drawn)
        rows.append(measure(traj, keys))
    total = sum(r["episodes"] for r in rows)
    return {
        "episodes": total,
        "collisions": sum(r["collisions"] for r in rows),
        "min_gap": min(r["min_gap"] for r in rows),
        "decel_max": max(r["decel_max"] for r in rows),
        "jerk_max": max(r["jerk_max"] for r in rows),
        "shield_share": sum(r["shield_share"] * r["episodes"] for r in rows) / total,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="64 episodes of each family")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = Config()
    gen = torch.Generator().manual_seed(0)
    specs = plants(cfg, 20, gen)
    experiment = Experiment(cfg)
    controllers = {"LQR": experiment.controller("lqr"), "CTH": experiment.controller("cth")}
    for kind in ("mlp", "quantum"):
        trained = update_config(cfg, {"policy": {"kind": kind}})
        controllers[kind] = train(trained, f"runs/robust-shield/{kind}", progress=False,
                                  overwrite=True).policy  # fmt: skip
    print(f"{len(specs)} plants: {2**5} corners of the bounds and {len(specs) - 32} inside\n")
    print("| family | controller | episodes | collisions | min gap [m] | peak decel [m/s^2] | "
          "jerk max [m/s^3] | shield acts | wall [s] |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    worst = float("inf")
    for family, episodes in FAMILIES.items():
        count = episodes if not args.quick or episodes is None else min(episodes, 64)
        uniform = 1000 if not args.quick else 64
        if family == "ngsim":
            uniform = 1001 if not args.quick else 66
        runs = {**controllers, "uniform random": Uniform(0)}
        for name, controller in runs.items():
            n = uniform if name == "uniform random" else count
            if family == "stop-and-go" and name != "uniform random":
                n = 1
            start = time.perf_counter()
            row = family_run(cfg, family, n, controller, specs, gen)
            wall = time.perf_counter() - start
            worst = min(worst, row["min_gap"])
            print(
                f"| {family} | {name} | {row['episodes']} | {row['collisions']} | "
                f"{row['min_gap']:.2f} | {row['decel_max']:.2f} | {row['jerk_max']:.1f} | "
                f"{row['shield_share']:.1%} | {wall:.0f} |",
                flush=True,
            )
    print(f"\nsmallest gap over every run: {worst:.3f} m (d_min {cfg.lyapunov.shield.d_min} m)")
    print("\nNominal cost (the nominal plant, the bounds on):\n")
    print("| scenario | controller | RMSE_z [m] | RMSE_z + shield [m] | shield acts | AEB |")
    print("|---|---|---:|---:|---:|---:|")
    for scenario in ("paper", "ngsim"):
        nominal = Experiment(apply_overrides(cfg, [f"scenario.name={scenario}"]))
        x0, lead = nominal.evaluation.draw(dtype=F64)
        for name, controller in controllers.items():
            with torch.no_grad():
                plain = rollout(controller, nominal.plant_with(False), x0, lead)
                shielded = rollout(controller, nominal.plant_with(True), x0, lead)
            a = measure(plain, ["rmse_z"])
            b = measure(shielded, ["rmse_z", "shield_share", "emergency_share"])
            print(
                f"| {scenario} | {name} | {a['rmse_z']:.4f} | {b['rmse_z']:.4f} | "
                f"{b['shield_share']:.2%} | {b['emergency_share']:.2%} |"
            )


if __name__ == "__main__":
    main()
