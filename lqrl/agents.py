"""Every saved-agent format in and out: agent.npy (theta alone) and agent.pt (the checkpoint).

- agent.npy: theta as a float64 vector (the paper's agent.npy), in the policy's theta order
  (`LearnedPolicy.theta_parameters`); read with allow_pickle=False, checked for shape and
  finiteness.
- agent.pt: a dict written by the trainer, format tag `CHECKPOINT_FORMAT`: the resolved config,
  theta, the optimiser and generator states, the episode reached, the log so far, wall time,
  circuit evaluations, seed, gradient method, package version and git commit. Read with
  weights_only=True, so a pickle can never execute; the policy is rebuilt from the config and
  theta, so it does not depend on the module's attribute names.

Every file is written whole or not at all (temporary name, then rename), and every damaged or
foreign file is an `InputError` naming it.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lqrl.config import Config, config_from_dict
from lqrl.errors import InputError
from lqrl.experiment import Experiment
from lqrl.files import atomic_path
from lqrl.policies import LearnedPolicy

__all__ = [
    "CHECKPOINT_FORMAT",
    "DTYPES",
    "load_agent",
    "load_checkpoint",
    "load_theta",
    "policy_from_checkpoint",
    "read_theta",
    "save_checkpoint",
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


def save_theta(policy: LearnedPolicy, path: str | Path) -> None:
    """Write the policy's theta (float64) to an .npy file, atomically."""
    theta = policy.theta().to(torch.float64).cpu().numpy()

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.save(f, theta, allow_pickle=False)

    _write(Path(path), write)


def read_theta(path: str | Path, n_params: int, described: str) -> torch.Tensor:
    """theta [P] from an .npy file (allow_pickle=False), checked for shape and finiteness."""
    path = Path(path)
    expected = f"a float vector of {n_params} parameters ({described})"
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except FileNotFoundError:
        raise InputError(f"{path}: no such agent file") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read agent file ({err.strerror})") from None
    # np.load would take anything without the .npy (or .npz zip) magic for a pickle.
    if magic != b"\x93NUMPY" and not magic.startswith(b"PK"):
        raise InputError(f"{path}: not a .npy file (no NumPy header); expected {expected}")
    try:
        array = np.load(path, allow_pickle=False)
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


def save_checkpoint(checkpoint: dict[str, Any], path: str | Path) -> None:
    """Write a checkpoint dict (the trainer's) to agent.pt, atomically."""
    _write(Path(path), lambda tmp: torch.save(checkpoint, tmp))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """An agent.pt written by the trainer (weights_only=True); anything else is an `InputError`."""
    path = Path(path)
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise InputError(f"{path}: no such checkpoint") from None
    except (
        OSError,
        RuntimeError,
        EOFError,
        ValueError,
        # A non-zip file goes to the legacy unpickler, which fails in whatever way its bytes
        # happen to lead it: an unknown opcode, a missing memo key, a bad index.
        KeyError,
        IndexError,
        TypeError,
        pickle.UnpicklingError,
        zipfile.BadZipFile,
    ):
        raise InputError(f"{path}: not a readable lqrl checkpoint (truncated or foreign)") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not an lqrl agent checkpoint (expected {CHECKPOINT_FORMAT})")
    return checkpoint


def policy_from_checkpoint(
    checkpoint: dict[str, Any], path: str | Path, device: str = "cpu"
) -> tuple[LearnedPolicy, Config]:
    """The checkpoint's policy (rebuilt from its config, theta set) and its config."""
    cfg = config_from_dict(checkpoint["config"])
    policy = Experiment(cfg).policy(dtype=DTYPES[cfg.train.dtype])
    theta = checkpoint.get("theta")
    if not isinstance(theta, torch.Tensor) or tuple(theta.shape) != (policy.n_params,):
        shape = tuple(theta.shape) if isinstance(theta, torch.Tensor) else type(theta).__name__
        raise InputError(
            f"{path}: theta does not match its config (expected {policy.n_params} values: "
            f"{policy.describe_theta()}; got {shape})"
        )
    policy.set_theta(theta)
    return policy.to(device), cfg


def load_agent(path: str | Path, device: str = "cpu") -> tuple[LearnedPolicy, Config]:
    """The trained policy and its config from a run directory or its agent.pt."""
    path = Path(path)
    if path.is_dir():
        path = path / "agent.pt"
    return policy_from_checkpoint(load_checkpoint(path), path, device)
