"""The rollout log: one episode of a `Trajectory` as a pandas DataFrame, one row per step.

Columns (SI units), as the paper's appendix C lists them plus the gap, lead speed and flags:

- `t` [s]: the step's start time, t_k = k dt;
- `z` [m], `v_r` [m/s], `v_e` [m/s]: the state x = (z, v_r, v_e) the control was applied in (eq. 1);
- `u` [m/s^2]: the applied control (after the limits and the shield);
- `a_l` [m/s^2]: the lead's effective acceleration over the step;
- `V`, `V_dot`: the configured Lyapunov candidate and its derivative along the step (V's units
  per s; for the paper's V, m^2 and m^2/s);
- `d` [m]: the gap, lead's rear to ego's front; `v_l` [m/s]: the lead's speed;
- `collided`: 1 when the step ended in a collision (d <= 0 after it), else 0;
- `d_end` [m]: the gap at the step's end, the next row's `d`; on the last row, the gap the
  episode ended with, negative (or zero) where a collision ended it;
- `shield_active`, `shield_emergency` (only when the shield is on): 1 when the shield changed
  the control, and when it braked beyond the comfort limit u_min (emergency braking);
- `a_e` [m/s^2] (only for a vehicle with an actuator or sensor model, `lqrl.envs.vehicle`):
  the ego's mean acceleration over the step; without it, it is u.

The log holds the steps that counted: a collision ends it (its last row has collided = 1 and
the gap it ended with, d_end <= 0) and a recorded profile's padding past its end is dropped.
So the log and the metrics of a run tell one story: its smallest gap is the least of `d` and
`d_end`, and it lasts the last row's t plus dt. On disk it is a CSV with these headers,
floats written to round-trip exactly and the flags as 0/1. `log_trajectory` reads a log back into
a one-episode `Trajectory`, so a log is measured by the same metrics as a rollout
(`lqrl.results.metrics`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from lqrl.envs import ErrorDynamics, Trajectory
from lqrl.errors import InputError, shorten
from lqrl.files import atomic_path
from lqrl.inputs import read_csv
from lqrl.limits import FILE_BYTES

__all__ = [
    "END_COLUMNS",
    "FLAG_COLUMNS",
    "LOG_COLUMNS",
    "LOG_UNITS",
    "SHIELD_COLUMNS",
    "VEHICLE_COLUMNS",
    "check_log",
    "log_trajectory",
    "read_log",
    "time_step",
    "trajectory_log",
    "write_log",
]

LOG_COLUMNS = ("t", "z", "v_r", "v_e", "u", "a_l", "V", "V_dot", "d", "v_l", "collided")
"""The columns every log has, in order; `SHIELD_COLUMNS` follow when the shield is on."""

END_COLUMNS = ("d_end",)
"""The state at each step's end, written after `LOG_COLUMNS` (a log without it is read too: the
gap after its last step is then the Euler step from its last row)."""

SHIELD_COLUMNS = ("shield_active", "shield_emergency")
"""The shield's columns."""

VEHICLE_COLUMNS = ("a_e",)
"""The vehicle's columns (the achieved acceleration)."""

FLAG_COLUMNS = ("collided", *SHIELD_COLUMNS)
"""Boolean columns (0/1 on disk)."""

LOG_UNITS = {
    "t": "s",
    "z": "m",
    "v_r": "m/s",
    "v_e": "m/s",
    "u": "m/s^2",
    "a_l": "m/s^2",
    "V": "units of V",
    "V_dot": "units of V / s",
    "d": "m",
    "v_l": "m/s",
    "collided": "0/1",
    "d_end": "m",
    "shield_active": "0/1",
    "shield_emergency": "0/1",
    "a_e": "m/s^2",
}
"""Unit of each column."""


def trajectory_log(
    traj: Trajectory, episode: int = 0, *, shield: bool = False, vehicle: bool = False
) -> pd.DataFrame:
    """The log of one episode of `traj` (float64 columns, bool flags), counted steps only.

    `shield` adds the `SHIELD_COLUMNS`, `vehicle` the `VEHICLE_COLUMNS`; pass whether the
    rollout ran with the shield and with a vehicle model.
    """
    if not 0 <= episode < traj.z.shape[1]:
        raise IndexError(f"episode {episode} out of range for a batch of {traj.z.shape[1]}")
    keep = traj.alive[:, episode].cpu().numpy()
    columns = (
        *LOG_COLUMNS,
        *(SHIELD_COLUMNS if shield else ()),
        *(VEHICLE_COLUMNS if vehicle else ()),
    )
    data = {}
    for name in columns:
        values = getattr(traj, name)[:, episode].detach().cpu().numpy()[keep]
        data[name] = values.astype(bool if name in FLAG_COLUMNS else np.float64)
    # A step that does not count keeps the state, so the row after a counted step holds its end.
    ends = torch.cat((traj.d[1:, episode], traj.d_final[episode, None]))
    data["d_end"] = ends.detach().cpu().numpy()[keep].astype(np.float64)
    order = (*LOG_COLUMNS, *END_COLUMNS, *columns[len(LOG_COLUMNS) :])
    return pd.DataFrame(data)[list(order)]


def write_log(log: pd.DataFrame, path: str | Path) -> Path:
    """Write `log` as CSV to `path` atomically (temporary file, then rename); returns `path`."""
    path = Path(path)
    frame = log.copy()
    for name in FLAG_COLUMNS:
        if name in frame.columns:
            frame[name] = frame[name].astype(np.int8)
    with atomic_path(path) as tmp:
        # pandas writes each float's shortest repr, which reads back to the same float64.
        frame.to_csv(tmp, index=False)
    return path


def _refuse(source: str, row: int, column: str, why: str) -> InputError:
    # Row counts data rows from 1; the file's line adds the header.
    return InputError(f"{source}: row {row + 1} (line {row + 2}), column '{column}': {why}")


def _column(raw: pd.Series, name: str, source: str) -> np.ndarray:
    """One column as float64 (bool for flags), from numbers or from the CSV's text."""
    if name in FLAG_COLUMNS:
        if pd.api.types.is_bool_dtype(raw):
            return raw.to_numpy(bool)
        text = raw.astype(str).str.strip().str.lower()
        text = text.replace({"true": "1", "false": "0", "1.0": "1", "0.0": "0"})
        bad = np.flatnonzero(~text.isin(["0", "1"]).to_numpy())
        if bad.size:
            i = int(bad[0])
            raise _refuse(source, i, name, f"expected 0 or 1, got {shorten(repr(raw.iloc[i]))}")
        return (text == "1").to_numpy()
    if pd.api.types.is_numeric_dtype(raw):
        values = raw.to_numpy(np.float64)
    else:
        values = pd.to_numeric(raw.astype(str).str.strip(), errors="coerce").to_numpy(np.float64)
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        i = int(bad[0])
        raise _refuse(source, i, name, f"not a finite number ({shorten(repr(raw.iloc[i]))})")
    return values


def check_log(frame: pd.DataFrame, source: str = "log") -> pd.DataFrame:
    """A validated copy of a log: float64 columns, bool flags, extra columns kept as given.

    Refused (`InputError`, naming `source`, row and column): a missing column, a value that is
    not a finite number, a flag other than 0/1, fewer than two rows, a time step that is not
    positive or not uniform (the metrics need dt).
    """
    missing = [c for c in LOG_COLUMNS if c not in frame.columns]
    if missing:
        found = shorten(", ".join(map(str, frame.columns))) or "none"
        raise InputError(f"{source}: missing column(s) {', '.join(missing)} (found: {found})")
    if len(frame) < 2:
        raise InputError(f"{source}: a log needs at least 2 rows (one per step), got {len(frame)}")
    out = frame.copy()
    for name in (*LOG_COLUMNS, *END_COLUMNS, *SHIELD_COLUMNS, *VEHICLE_COLUMNS):
        if name in frame.columns:
            out[name] = _column(frame[name], name, source)
    steps = np.diff(out["t"].to_numpy())
    # Loose enough for a float32 rollout's t (rounding ~1e-4 of dt at an hour), tight enough to
    # catch a missing row.
    dt = steps[0]
    uneven = np.flatnonzero((steps <= 0) | ~np.isclose(steps, dt, rtol=1e-2, atol=0.0))
    if uneven.size:
        i = int(uneven[0]) + 1
        t = out["t"].to_numpy()
        raise _refuse(
            source, i, "t", f"time steps must be equal and positive ({t[i]} after {t[i - 1]})"
        )
    return out


def time_step(log: pd.DataFrame) -> float:
    """The log's time step dt = t_1 - t_0 [s]: the configured dt exactly for a float64 rollout
    (t_k = k dt, t_0 = 0); `check_log` has checked that the other steps agree."""
    return float(log["t"].iloc[1] - log["t"].iloc[0])


def read_log(path: str | Path) -> pd.DataFrame:
    """Read and validate a log CSV (see `check_log` for what is refused)."""
    path = Path(path)
    frame = read_csv(path, "log file", FILE_BYTES["csv"])
    frame.columns = [str(c).strip() for c in frame.columns]
    return check_log(frame, str(path))


def log_trajectory(log: pd.DataFrame) -> Trajectory:
    """A validated log as a one-episode `Trajectory` [N, 1], every step counted.

    The gap after the last step is the last row's `d_end` (in an older log without it, the
    plant's Euler step from the last row, exact for a float64 rollout of the ideal plant
    without cut-ins); what a log does not record is NaN (reward, penalty, the state after the
    last step) or False (shield feasibility).
    """
    log = check_log(log)

    def column(name: str) -> torch.Tensor:
        return torch.tensor(log[name].to_numpy(np.float64))[:, None]

    def flag(name: str) -> torch.Tensor:
        values = log[name] if name in log.columns else np.zeros(len(log), bool)
        return torch.tensor(np.asarray(values, dtype=bool))[:, None]

    dt = time_step(log)
    values = {name: column(name) for name in ("t", "z", "v_r", "v_e", "d", "v_l", "u", "a_l")}
    values["a_e"] = column("a_e") if "a_e" in log.columns else values["u"]
    nan = torch.full_like(values["z"], float("nan"))
    if "d_end" in log.columns:
        d_final = torch.tensor(log["d_end"].to_numpy(np.float64)[-1:])
    else:
        d_final = ErrorDynamics.next_gap(values["d"][-1], values["v_l"][-1] - values["v_e"][-1], dt)
    return Trajectory(
        **values,
        V=column("V"),
        V_dot=column("V_dot"),
        penalty=nan,
        reward=nan,
        alive=torch.ones_like(values["z"], dtype=torch.bool),
        collided=flag("collided").cumsum(0) > 0,
        shield_active=flag("shield_active"),
        shield_feasible=torch.zeros_like(values["z"], dtype=torch.bool),
        shield_emergency=flag("shield_emergency"),
        x_final=torch.full((1, 3), float("nan"), dtype=torch.float64),
        d_final=d_final,
        dt=dt,
        names=("log",),
    )
