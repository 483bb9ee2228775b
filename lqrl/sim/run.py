"""One simulation run, start to files: rollout, log, metrics, plots and video into a folder.

Nothing partial is ever left: the folder is a run folder (`lqrl.files.open_run`, locked while
the run writes), the rollout runs before anything is written, the files are written into a
staging folder inside it, and only when all of them are complete do they replace what the
folder held. On failure or Ctrl-C the folder is as it was (or gone, if this run made it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch

from lqrl.envs import Controller, rollout
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import open_run, write_json
from lqrl.results import ANALYZE, measure, write_plots
from lqrl.sim.log import log_trajectory, trajectory_log, write_log
from lqrl.sim.stages import stages

__all__ = ["FILES", "SimulationResult", "run_title", "simulate"]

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


def run_title(label: str, experiment: Experiment) -> str:
    """ "LABEL on SCENARIO[:PROFILE], seed N": what a run's plots are titled with."""
    scenario = experiment.config.scenario
    name = scenario.name if scenario.profile is None else f"{scenario.name}:{scenario.profile}"
    return f"{label} on {name}, seed {scenario.seed}"


def simulate(
    controller: Controller,
    experiment: Experiment,
    out: str | Path,
    *,
    overwrite: bool = False,
    video: bool = True,
    fps: int = 20,
    size: tuple[int, int] = (960, 240),
    progress: bool = True,
    dtype: torch.dtype = torch.float64,
    label: str = "controller",
    overlay: Controller | None = None,
    overlay_label: str = "LQR",
) -> SimulationResult:
    """Run `controller` on one evaluation episode of `experiment` and write `FILES` into `out`.

    The rollout uses the experiment's plant (shielded or not, as configured) in `dtype`; the
    metrics are those of the log read back, so `lqrl analyze` of the log gives them again, and
    config.json records the experiment's config. An earlier simulation in `out` is replaced only
    with `overwrite`, and then whole (a run without video leaves no earlier MP4 behind). `size`
    is the video's (width, height) in px, multiples of 16. The plots are titled with `label`
    (the controller), the scenario and its seed; `overlay`, a reference controller (the LQR),
    runs the same episode on the same plant and is drawn behind the run as `overlay_label`.
    Bad input (a scenario of several profiles, an `out` that is a file, holds another kind of
    run or cannot be written) raises `InputError` before anything is written.
    """
    out = Path(out)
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
    names = ["rollout", "log and metrics", "plots", *(["video"] if video else [])]
    with (
        open_run(out, "simulate", overwrite=overwrite) as run,
        stages("simulate", names, None if progress else False) as stage_of,
    ):
        stage_of("rollout")
        with torch.no_grad():
            traj = rollout(controller, plant, x0, lead)
            reference = None if overlay is None else rollout(overlay, plant, x0, lead)
        stage_of("log and metrics")
        vehicle = not plant.actuator.ideal or lead.ego is not None
        log = trajectory_log(traj, shield=plant.shield is not None, vehicle=vehicle)
        logged = log_trajectory(log)
        values = measure(logged, ANALYZE, experiment.judges)
        with run.staged() as stage:
            write_log(log, stage.path / FILES["log"])
            write_json(values, stage.path / FILES["metrics"])
            write_json(experiment.config.model_dump(mode="json"), stage.path / FILES["config"])
            stage_of("plots")
            write_plots(
                logged,
                stage.path / FILES["plots"],
                title=run_title(label, experiment),
                candidate=experiment.candidate,
                u_limits=(experiment.config.plant.u_min, experiment.config.plant.u_max),
                overlay=reference,
                overlay_label=overlay_label,
            )
            if video:
                from lqrl.sim.video import write_video

                stage_of("video")
                spacing = (experiment.config.plant.d0, experiment.config.plant.h)
                write_video(
                    log,
                    stage.path / FILES["video"],
                    fps,
                    *size,
                    progress=progress,
                    spacing=spacing,
                )
    kinds = [kind for kind in FILES if video or kind != "video"]
    return SimulationResult(log=log, metrics=values, paths={k: out / FILES[k] for k in kinds})
