"""Every saved-agent format in and out: agent.npy (theta alone) and agent.pt (the checkpoint).

- agent.npy: theta as a float64 vector (the paper's agent.npy), in the policy's theta order
  (`LearnedPolicy.theta_parameters`); read through `lqrl.inputs` (a regular file of at most
  `lqrl.limits.FILE_BYTES`) with allow_pickle=False, checked for shape and finiteness.
- agent.pt: a dict written by the trainer, format tag `CHECKPOINT_FORMAT`, with the fields of
  `Checkpoint`: the resolved config, theta, the optimiser and generator states, the episode
  reached, the log so far, wall time, circuit evaluations, seed, gradient method, package version
  and git commit. Read through `lqrl.inputs` (a regular file, at most `lqrl.limits.FILE_BYTES`,
  a zip archive whose members are bounded before torch inflates them, `lqrl.limits.ZIP_MEMBERS`),
  with weights_only=True, so a pickle can never execute, and checked against that one schema,
  so a damaged field is a one-line refusal naming it; the policy is rebuilt from the config and
  theta, so it does not depend on the module's attribute names.

Every file is written whole or not at all (temporary name, then rename), and every damaged or
foreign file is an `InputError` naming it.
"""

from __future__ import annotations

import io
import pickle
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    field_validator,
    model_validator,
)

from lqrl.config import Config, config_from_dict, format_validation_error
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import atomic_path
from lqrl.inputs import ZipView, read_bytes
from lqrl.limits import FILE_BYTES, ZIP_MEMBERS
from lqrl.policies import LearnedPolicy

__all__ = [
    "CHECKPOINT_FORMAT",
    "DTYPES",
    "LOG_COLUMNS",
    "PLANT_FIELDS",
    "Checkpoint",
    "check_same_plant",
    "checkpoint_files",
    "load_agent",
    "load_checkpoint",
    "load_theta",
    "policy_from_checkpoint",
    "read_theta",
    "save_theta",
]

CHECKPOINT_FORMAT = "lqrl-agent/1"
DTYPES = {"float32": torch.float32, "float64": torch.float64}
"""The policy's floating type by `train.dtype`."""


def _write(path: Path, write: Any) -> None:
    try:
        with atomic_path(path) as tmp:
            write(tmp)
    except OSError as err:
        raise InputError(f"{path}: cannot write ({err.strerror or err})") from None


def _npy_writer(theta: torch.Tensor) -> Callable[[Path], None]:
    array = theta.detach().to(torch.float64).cpu().numpy()

    def write(path: Path) -> None:
        with open(path, "wb") as f:
            np.save(f, array, allow_pickle=False)

    return write


def save_theta(policy: LearnedPolicy, path: str | Path) -> None:
    """Write the policy's theta (float64) to an .npy file, atomically."""
    _write(Path(path), _npy_writer(policy.theta()))


def read_theta(path: str | Path, n_params: int, described: str) -> torch.Tensor:
    """theta [P] from an .npy file (allow_pickle=False), checked for shape and finiteness."""
    path = Path(path)
    expected = f"a float vector of {n_params} parameters ({described})"
    data = read_bytes(path, "agent file", FILE_BYTES["agent.npy"])
    # np.load would take anything without the .npy (or .npz zip) magic for a pickle.
    if data[:6] != b"\x93NUMPY" and not data.startswith(b"PK"):
        raise InputError(f"{path}: not a .npy file (no NumPy header); expected {expected}")
    if data.startswith(b"PK"):
        raise InputError(f"{path}: holds several arrays (.npz), expected {expected}")
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        # Truncated data, object arrays and damaged headers all end here.
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(f"{path}: not a readable .npy agent file ({reason})") from None
    if not isinstance(array, np.ndarray):
        raise InputError(f"{path}: holds several arrays (.npz), expected {expected}")
    if array.shape != (n_params,) or not np.issubdtype(array.dtype, np.floating):
        raise InputError(
            f"{path}: expected {expected}, got {array.dtype} array of shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise InputError(f"{path}: holds NaN or Inf parameters")
    return torch.from_numpy(array.astype(np.float64))


def load_theta(policy: LearnedPolicy, path: str | Path) -> None:
    """Set the policy's theta from an agent.npy; a wrong or damaged file is an `InputError`
    naming the file and what was expected, and leaves the policy as it was."""
    policy.set_theta(read_theta(path, policy.n_params, policy.describe_theta()))


LOG_COLUMNS = (
    "episode",
    "J",
    "return",
    "L_stab",
    "L_barrier",
    "L_region",
    "violation_share",
    "rmse_z",
    "grad_norm",
    "wall_s",
    "circuit_evals",
    "shots",
)
"""training_log.csv: per episode, at theta before its update, over the episode's batch: J (eq. 10,
with the barrier and region terms), the metrics `return`, `L_stab`, `violation_share` and
`rmse_z` (`lqrl.results.METRICS`), the barrier and region terms `L_barrier`, `L_region`
(`lqrl.train.Objective`), the gradient's norm before clipping; wall_s [s], circuit_evals and
shots (measurements drawn under `execution.shots`, shifted circuits included; 0 for exact
<Z>) run totals."""


class Checkpoint(BaseModel):
    """agent.pt: everything a run needs to be loaded, compared or resumed, checked on load.

    `theta` is the policy's parameter vector in its dtype; `optimizer` the optimiser's state dict
    and `generator` the run's torch.Generator state after `episode` episodes; `log` one row
    (`LOG_COLUMNS`) per episode; `wall_s` [s] and `circuit_evals` run totals. Fields of older
    checkpoints this schema does not name are ignored.
    """

    model_config = ConfigDict(extra="ignore", frozen=True, arbitrary_types_allowed=True)

    format: Literal["lqrl-agent/1"]
    version: StrictStr
    git_commit: StrictStr | None
    method: StrictStr
    seed: StrictInt
    config: dict[str, Any]
    episode: Annotated[StrictInt, Field(ge=0)]
    theta: torch.Tensor
    optimizer: dict[str, Any]
    generator: torch.Tensor
    log: list[dict[str, Any]]
    wall_s: Annotated[StrictFloat, Field(ge=0, allow_inf_nan=False)]
    circuit_evals: Annotated[StrictInt, Field(ge=0)]

    @field_validator("theta")
    @classmethod
    def _theta(cls, theta: torch.Tensor) -> torch.Tensor:
        if theta.dim() != 1 or not theta.is_floating_point():
            raise ValueError(f"a float vector expected, got {theta.dtype} of {list(theta.shape)}")
        if not bool(torch.isfinite(theta).all()):
            raise ValueError("holds NaN or Inf parameters")
        return theta

    @field_validator("generator")
    @classmethod
    def _generator(cls, state: torch.Tensor) -> torch.Tensor:
        if state.dtype != torch.uint8 or state.dim() != 1:
            raise ValueError("not a torch.Generator state (a uint8 vector)")
        return state

    @field_validator("optimizer")
    @classmethod
    def _optimizer(cls, state: dict[str, Any]) -> dict[str, Any]:
        groups = state.get("param_groups")
        if not isinstance(state.get("state"), dict) or not isinstance(groups, list) or not groups:
            raise ValueError("not an optimiser state dict (state, param_groups)")
        return state

    @model_validator(mode="after")
    def _consistent(self) -> Checkpoint:
        if len(self.log) != self.episode:
            raise ValueError(f"log: {len(self.log)} row(s) for episode {self.episode}")
        for i, row in enumerate(self.log):
            if not isinstance(row, dict) or set(row) != set(LOG_COLUMNS):
                raise ValueError(f"log: row {i + 1} is not a row of {', '.join(LOG_COLUMNS)}")
        return self


def checkpoint_files(checkpoint: Checkpoint) -> dict[str, Callable[[Path], None]]:
    """agent.pt and agent.npy of a checkpoint, as writers of a given path (for
    `lqrl.files.write_together`, which writes a run's files as one set)."""
    return {
        "agent.pt": lambda path: torch.save(checkpoint.model_dump(), path),
        "agent.npy": _npy_writer(checkpoint.theta),
    }


def load_checkpoint(path: str | Path) -> Checkpoint:
    """The checkpoint in an agent.pt written by the trainer, read with weights_only=True and
    checked against `Checkpoint`; anything else is an `InputError` naming the file and field."""
    path = Path(path)
    label = str(path)
    data = read_bytes(path, "checkpoint", FILE_BYTES["agent.pt"])
    members, member_limit, total_limit = ZIP_MEMBERS["agent.pt"]
    ZipView(
        data,
        label,
        "lqrl checkpoint",
        max_members=members,
        member_limit=member_limit,
        total_limit=total_limit,
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except (
        OSError,
        RuntimeError,
        EOFError,
        ValueError,
        KeyError,
        IndexError,
        TypeError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
    ):
        raise InputError(f"{path}: not a readable lqrl checkpoint (truncated or foreign)") from None
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not an lqrl agent checkpoint (expected {CHECKPOINT_FORMAT})")
    if isinstance(raw.get("log"), list):
        # lqrl 0.1 trained without a barrier term, 0.2 without a region term: their log rows
        # have none to show.
        raw["log"] = [
            {"L_barrier": 0.0, "L_region": 0.0, "shots": 0, **row} if isinstance(row, dict) else row
            for row in raw["log"]
        ]
    try:
        return Checkpoint.model_validate(raw)
    except ValidationError as err:
        raise InputError(f"{path}: damaged checkpoint: {format_validation_error(err)}") from None


def policy_from_checkpoint(
    checkpoint: Checkpoint, path: str | Path, device: str = "cpu"
) -> tuple[LearnedPolicy, Config]:
    """The checkpoint's policy (rebuilt from its config, theta set) and its config; a config or
    theta that does not make a policy is an `InputError` naming the file."""
    try:
        cfg = config_from_dict(checkpoint.config)
        if checkpoint.method != cfg.train.grad or checkpoint.seed != cfg.train.seed:
            raise InputError(
                f"method {checkpoint.method!r} and seed {checkpoint.seed} are not the config's "
                f"({cfg.train.grad}, {cfg.train.seed})"
            )
        if checkpoint.episode > cfg.train.episodes:
            raise InputError(
                f"episode {checkpoint.episode} is past the config's {cfg.train.episodes}"
            )
        policy = Experiment(cfg).policy(dtype=DTYPES[cfg.train.dtype])
    except InputError as err:
        raise InputError(f"{path}: {err}") from None
    theta = checkpoint.theta
    if tuple(theta.shape) != (policy.n_params,):
        raise InputError(
            f"{path}: theta does not match its config (expected {policy.n_params} values: "
            f"{policy.describe_theta()}; got {tuple(theta.shape)})"
        )
    policy.set_theta(theta)
    return policy.to(device), cfg


PLANT_FIELDS = ("dt", "h", "d0", "u_min", "u_max")
"""The plant fields an agent's policy depends on (its output limits, its sense of time and
spacing); init and duration are per run and may differ."""


def check_same_plant(label: str, trained: Config, cfg: Config, command: str) -> None:
    """Refuse (`InputError`) to `command` an agent trained on another plant than `cfg`'s."""
    for name in PLANT_FIELDS:
        mine, base = getattr(trained.plant, name), getattr(cfg.plant, name)
        if mine != base:
            raise InputError(
                f"{label}: trained with plant.{name} = {mine}, this {command} runs {base}; "
                f"{command} agents on the plant they were trained on (--config)"
            )


def load_agent(path: str | Path, device: str = "cpu") -> tuple[LearnedPolicy, Config]:
    """The trained policy and its config from a run directory or its agent.pt."""
    path = Path(path)
    if path.is_dir():
        path = path / "agent.pt"
    return policy_from_checkpoint(load_checkpoint(path), path, device)
