"""`lqrl baseline`: a Stable-Baselines3 agent (SAC, TD3 or PPO) trained on `lqrl/ACC-v0`, the
paper's "classical DRL" row trained as a careful DRL user would train it.

The agent sees what the quantum trainer sees: the same plant (unshielded), reward (eq. 9,
without the Lyapunov penalty, as the paper's DRL agent) and training episodes
(`Experiment.training`: `train.init`'s starts, `train.mixture`'s leads, `train.duration`),
`n_envs` of them stepped together by the native vector env (`lqrl.envs.ACCVectorEnv`) behind
SB3's VecEnv API (`lqrl.baselines.vec_env`), with observations and rewards normalised by SB3's
VecNormalize. Hyperparameters are rl-baselines3-zoo's form, shipped in
lqrl/data/baselines.json. Every `eval_every` env steps the deterministic policy is evaluated
as every other lqrl controller is (`lqrl.baselines.policy.BaselinePolicy` in the batched
rollout): return and RMSE_z on the config's evaluation scenario, collisions on `hard-brake`;
one row of learning_curve.csv each (env steps, training wall time without the evaluations,
return, rmse_z, collisions).

The run folder (`lqrl.files.open_run`, kind "baseline") holds SB3's model.zip, obs_norm.json
(the VecNormalize statistics the policy acts on), learning_curve.csv, baseline.json (algorithm,
steps, seed, settings, version) and config.json; all or none of them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from lqrl import __version__
from lqrl.baselines.policy import ALGOS, BaselinePolicy, ObsNorm, PolicyKwargs, check_networks
from lqrl.baselines.vec_env import SB3VecEnv
from lqrl.config import Config, update_config
from lqrl.envs import ACCVectorEnv, Controller, rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import atomic_path, open_run, write_json
from lqrl.inputs import validate
from lqrl.results import measure

__all__ = ["CURVE_COLUMNS", "BaselineResult", "Evaluator", "settings", "train_baseline"]

CURVE_COLUMNS = ("env_steps", "wall_s", "return", "rmse_z", "collisions")
"""learning_curve.csv: env steps so far, training wall time so far [s] (evaluations left out),
the deterministic policy's return and RMSE_z [m] on the evaluation scenario and its collisions
on `hard-brake`."""

F64 = torch.float64


def settings(
    algo: str, n_envs: int | None = None, changes: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The shipped settings of `algo` (lqrl/data/baselines.json), `n_envs` and the keys of
    `changes` replaced where given."""
    if algo not in ALGOS:
        raise InputError(f"--algo {algo!r}: expected one of {', '.join(ALGOS)}")
    path = resources.files("lqrl") / "data" / "baselines.json"
    shipped = json.loads(path.read_text(encoding="utf-8"))[algo]
    shipped.update(changes or {})
    if n_envs is not None:
        shipped["n_envs"] = n_envs
    return shipped


class Evaluator:
    """A controller's return and RMSE_z on the config's evaluation episodes and
    its collisions on `hard-brake` (the episodes drawn once)."""

    def __init__(self, cfg: Config) -> None:
        self.experiment = Experiment(cfg)
        self.x0, self.lead = self.experiment.evaluation.draw(dtype=F64)
        braking = Experiment(update_config(cfg, {"scenario": {"name": "hard-brake"}}))
        self.braking = braking
        self.hb_x0, self.hb_lead = braking.evaluation.draw(
            braking.evaluation.scenario.episodes, dtype=F64
        )

    def __call__(self, policy: Controller) -> dict[str, float]:
        with torch.no_grad():
            ours = measure(
                rollout(policy, self.experiment.plant, self.x0, self.lead), ["return", "rmse_z"]
            )
            hits = measure(
                rollout(policy, self.braking.plant_with(False), self.hb_x0, self.hb_lead),
                ["collisions"],
            )
        return {**ours, "collisions": hits["collisions"]}


@dataclass(frozen=True)
class BaselineResult:
    """A trained baseline: its policy, learning curve (`CURVE_COLUMNS`) and settings."""

    policy: BaselinePolicy
    curve: pd.DataFrame
    settings: dict[str, Any]


def _model(algo: str, venv: Any, spec: dict[str, Any], seed: int) -> Any:
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    kwargs = {
        k: v for k, v in spec.items() if k not in ("n_envs", "normalize", "noise_std", "_comment")
    }
    if algo == "td3":
        std = float(spec.get("noise_std", 0.1))
        kwargs["action_noise"] = NormalActionNoise(np.zeros(1), std * np.ones(1))
    cls = {"sac": SAC, "td3": TD3, "ppo": PPO}[algo]
    return cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)


def schedule(algo: str, spec: dict[str, Any], steps: int, eval_every: int | None) -> dict[str, int]:
    """What a run of `steps` env steps does: SB3 learns in whole rollouts (PPO: n_steps x
    n_envs env steps; SAC, TD3: one step of the n_envs episodes), so `steps` runs rounded up
    to a whole number of them ("steps"); it evaluates every "every" env steps (`eval_every`,
    default a twentieth of the run, at least one rollout), from "start" on (after the first
    PPO update, or once SAC and TD3 begin learning at learning_starts), and once at the end."""
    k = int(spec["n_envs"])
    unit = k * int(spec.get("n_steps", 2048)) if algo == "ppo" else k
    rounded = -(-steps // unit) * unit
    every = max(eval_every or rounded // 20, unit)
    start = unit if algo == "ppo" else max(int(spec.get("learning_starts", 100)), k)
    return {"steps": rounded, "unit": unit, "every": every, "start": start}


def _train(
    algo: str,
    steps: int,
    cfg: Config,
    experiment: Experiment,
    spec: dict[str, Any],
    seed: int,
    eval_every: int | None,
    progress: bool | None,
    on_eval: Callable[[dict[str, float]], None] | None,
) -> tuple[BaselinePolicy, pd.DataFrame, dict[str, Any], Any]:
    """The training of `train_baseline`: (policy, learning curve, baseline.json, SB3 model)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    k = int(spec["n_envs"])
    plan = schedule(algo, spec, steps, eval_every)
    every, start, steps = plan["every"], plan["start"], plan["steps"]
    plant = experiment.plant_with(shield=False)
    venv: Any = SB3VecEnv(ACCVectorEnv(plant, experiment.training, k))
    norm = spec.get("normalize")
    if norm:
        venv = VecNormalize(venv, gamma=float(spec.get("gamma", 0.99)), **norm)
    model = _model(algo, venv, spec, seed)
    evaluator = Evaluator(cfg)
    u_min, u_max = plant.u_min, plant.u_max

    def current() -> BaselinePolicy:
        return BaselinePolicy(algo, model.policy, ObsNorm.of(venv if norm else None), u_min, u_max)

    rows: list[dict[str, float]] = []
    clock = {"train": 0.0, "since": time.perf_counter()}

    def evaluate(env_steps: int) -> None:
        clock["train"] += time.perf_counter() - clock["since"]
        row = {"env_steps": env_steps, "wall_s": clock["train"], **evaluator(current())}
        rows.append(row)
        if on_eval is not None:
            on_eval(row)
        clock["since"] = time.perf_counter()

    bar = tqdm(
        total=steps,
        desc=f"baseline {algo}",
        unit="step",
        disable=None if progress is None else not progress,
    )

    class Progress(BaseCallback):
        def _on_step(self) -> bool:
            bar.update(k)
            crossed = self.num_timesteps // every > (self.num_timesteps - k) // every
            if crossed and self.num_timesteps >= start:
                evaluate(self.num_timesteps)
                bar.set_postfix(ret=f"{rows[-1]['return']:.4g}", rmse=f"{rows[-1]['rmse_z']:.3g}")
            return True

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with bar:
            model.learn(total_timesteps=steps, callback=Progress())
    finally:
        torch.set_num_threads(threads)
    if not rows or rows[-1]["env_steps"] != model.num_timesteps:
        evaluate(model.num_timesteps)
    curve = pd.DataFrame(rows, columns=list(CURVE_COLUMNS))
    meta = {
        "algo": algo,
        "steps": steps,
        "env_steps": int(model.num_timesteps),
        "seed": seed,
        "settings": spec,
        "version": __version__,
    }
    return current(), curve, meta, model


def train_baseline(
    cfg: Config,
    algo: str,
    steps: int,
    out: str | Path | None = None,
    *,
    seed: int = 0,
    n_envs: int | None = None,
    eval_every: int | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
    on_eval: Callable[[dict[str, float]], None] | None = None,
    changes: dict[str, Any] | None = None,
) -> BaselineResult:
    """Train `algo` for `steps` env steps (module docstring); write the run folder `out` if
    given; `steps` is rounded up to whole rollouts and `eval_every` (env steps between
    evaluations) sets the evaluations as `schedule` says;
    `changes`: settings that replace the shipped ones (`settings`). The networks are sized
    (`lqrl.baselines.policy.check_networks`) and the run folder opened before training."""
    spec = settings(algo, n_envs, changes)
    k = int(spec["n_envs"])
    if steps < k:
        raise InputError(f"--steps {steps}: at least one step of the {k} environments")
    kwargs = validate(PolicyKwargs, spec.get("policy_kwargs", {}), f"{algo} settings")
    check_networks(algo, kwargs, f"{algo} settings")
    experiment = Experiment(cfg)
    # The run folder is checked (and locked) before anything is trained.
    folder = nullcontext() if out is None else open_run(out, "baseline", overwrite=overwrite)
    with folder as run:
        policy, curve, meta, model = _train(
            algo, steps, cfg, experiment, spec, seed, eval_every, progress, on_eval
        )
        if run is not None:
            with run.staged() as stage:
                model.save(stage.path / "model.zip")
                policy.obs_norm.write(stage.path / "obs_norm.json")
                with atomic_path(stage.path / "learning_curve.csv") as tmp:
                    curve.to_csv(tmp, index=False)
                write_json(meta, stage.path / "baseline.json")
                write_json(cfg.model_dump(mode="json"), stage.path / "config.json")
    return BaselineResult(policy, curve, meta)
