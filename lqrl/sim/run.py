"""One simulation run, start to files: rollout, log, metrics, plots and video into a folder.

Nothing partial is ever left: the scenario is checked and the rollout run before anything is
written, the files are written into a staging folder beside the target, and only when all of
them are complete are they renamed into place (each rename atomic). On failure the staging
folder and any parent folders this run created are removed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch

from lqrl.envs import Controller, rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import staged_folder, write_json
from lqrl.results import ANALYZE, measure, write_plots
from lqrl.sim.log import log_trajectory, trajectory_log, write_log

__all__ = ["FILES", "SimulationResult", "simulate"]

FILES = {
    "log": "simulation_log.csv",
    "plots": "simulation_plots.png",
    "video": "simulation_run.mp4",
    "metrics": "metrics.json",
    "config": "config.json",
}
"""The files a run writes, by kind."""


@dataclass(frozen=True)
class SimulationResult:
    """The run's log, its metrics (`lqrl.results.ANALYZE`) and the files written, by kind."""

    log: pd.DataFrame
    metrics: dict[str, float | bool]
    paths: dict[str, Path]


def simulate(
    controller: Controller,
    experiment: Experiment,
    out: str | Path,
    *,
    video: bool = True,
    fps: int = 20,
    size: tuple[int, int] = (960, 240),
    progress: bool = True,
    dtype: torch.dtype = torch.float64,
) -> SimulationResult:
    """Run `controller` on one evaluation episode of `experiment` and write `FILES` into `out`.

    The rollout uses the experiment's plant (shielded or not, as configured) in `dtype`; the
    metrics are those of the log read back, so `lqrl analyze` of the log gives them again, and
    config.json records the experiment's config. `video=False` skips the MP4 and removes one an
    earlier run left in `out`, so the folder never mixes runs. `size` is the video's (width,
    height) in px, multiples of 16. Bad input (a scenario of several profiles, an `out` that is a
    file, holds a training run or cannot be written) raises `InputError` before anything is
    written.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")  # before the rollout
    if (out / "agent.pt").exists():
        raise InputError(
            f"--out {out}: holds a training run (agent.pt); simulate into another folder so its "
            "config.json stays the training config"
        )
    if video and (fps < 1 or size[0] % 16 or size[1] % 16):
        raise InputError(f"video: fps must be >= 1 and the size multiples of 16, got {fps}, {size}")
    x0, lead = experiment.evaluation.draw(dtype=dtype)
    if lead.batch != 1:
        profiles = ", ".join(lead.names)
        raise InputError(
            f"scenario {experiment.evaluation.name!r} has {lead.batch} profiles and a run is one "
            f"episode: pick one with --profile (profiles: {profiles})"
        )
    plant = experiment.plant
    with torch.no_grad():
        traj = rollout(controller, plant, x0, lead)
    log = trajectory_log(traj, shield=plant.shield is not None)
    logged = log_trajectory(log)
    values = measure(logged, ANALYZE, experiment.judges)

    with staged_folder(out) as stage:
        write_log(log, stage / FILES["log"])
        write_plots(logged, stage / FILES["plots"])
        write_json(values, stage / FILES["metrics"])
        write_json(experiment.config.model_dump(mode="json"), stage / FILES["config"])
        if video:
            from lqrl.sim.video import write_video

            write_video(log, stage / FILES["video"], fps, *size, progress=progress)
    if not video:
        (out / FILES["video"]).unlink(missing_ok=True)
    kinds = [kind for kind in FILES if video or kind != "video"]
    return SimulationResult(log=log, metrics=values, paths={k: out / FILES[k] for k in kinds})
