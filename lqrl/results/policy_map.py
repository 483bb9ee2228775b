"""A controller's u over (z, v_r) at slices of v_e, beside a reference's, with the region where
the certified decrease condition holds: what a policy does where the rollouts never went.

The map is a table (`policy_map`: one row per grid point and slice) and a figure
(`plot_policy_map`: one row of panels per v_e, the controller left and the reference right, u as a
colour from braking to accelerating, the certified-decrease region outlined and its complement
hatched). Decrease is
judged at a_l = 0, where the certified condition reads V_dot + c V <= 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure

from lqrl.envs import Controller
from lqrl.files import atomic_path
from lqrl.lyapunov import Candidate

__all__ = ["map_grid", "plot_policy_map", "policy_map"]


def map_grid(
    z: tuple[float, float] = (-30.0, 30.0),
    v_r: tuple[float, float] = (-10.0, 10.0),
    points: tuple[int, int] = (121, 81),
) -> tuple[np.ndarray, np.ndarray]:
    """The grid's z [m] and v_r [m/s] values."""
    return np.linspace(*z, points[0]), np.linspace(*v_r, points[1])


def _u(controller: Controller, x: torch.Tensor) -> torch.Tensor:
    u, _ = controller.step(x, controller.initial_memory(x))
    return u


def policy_map(
    controller: Controller,
    reference: Controller,
    candidate: Candidate,
    u_limits: tuple[float, float],
    v_e: Sequence[float],
    grid: tuple[np.ndarray, np.ndarray] | None = None,
    dtype: torch.dtype = torch.float64,
) -> pd.DataFrame:
    """One row per (v_e, z, v_r): u of the controller and of the reference [m/s^2], both
    clipped to `u_limits` as the plant clips them, and whether each meets `candidate`'s decrease
    condition there at a_l = 0."""
    z, v_r = grid if grid is not None else map_grid()
    zz, vv = np.meshgrid(z, v_r, indexing="ij")
    frames = []
    for speed in v_e:
        x = torch.tensor(
            np.stack((zz.ravel(), vv.ravel(), np.full(zz.size, float(speed))), -1), dtype=dtype
        )
        a_l = torch.zeros(x.shape[0], dtype=dtype)
        with torch.no_grad():
            u = _u(controller, x).clamp(*u_limits)
            u_ref = _u(reference, x.to(torch.float64)).clamp(*u_limits)
            x64 = x.to(torch.float64)
            frames.append(
                pd.DataFrame(
                    {
                        "v_e": float(speed),
                        "z": zz.ravel(),
                        "v_r": vv.ravel(),
                        "u": u.to(torch.float64).numpy(),
                        "u_reference": u_ref.numpy(),
                        "decreasing": candidate.decreasing(x64, u.to(torch.float64), a_l.double())
                        .numpy()
                        .astype(bool),
                        "decreasing_reference": candidate.decreasing(x64, u_ref, a_l.double())
                        .numpy()
                        .astype(bool),
                    }
                )
            )
    return pd.concat(frames, ignore_index=True)


def plot_policy_map(
    frame: pd.DataFrame,
    path: str | Path,
    labels: tuple[str, str] = ("controller", "LQR"),
    u_limits: tuple[float, float] = (-3.0, 3.0),
    dpi: int = 100,
) -> Path:
    """The map as a PNG at `path`, written atomically; returns `path`."""
    speeds = list(dict.fromkeys(frame["v_e"]))
    fig = Figure(figsize=(10.0, 3.2 * len(speeds) + 0.6), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(speeds), 2, sharex=True, sharey=True))
    mesh = None
    for row, speed in zip(axes, speeds, strict=True):
        part = frame[frame["v_e"] == speed]
        z, v_r = np.unique(part["z"]), np.unique(part["v_r"])
        shape = (len(z), len(v_r))
        for ax, (u_key, ok_key), label in zip(
            row,
            (("u", "decreasing"), ("u_reference", "decreasing_reference")),
            labels,
            strict=True,
        ):
            u = part[u_key].to_numpy().reshape(shape)
            ok = part[ok_key].to_numpy().reshape(shape).astype(float)
            mesh = ax.pcolormesh(
                z, v_r, u.T, cmap="RdBu", vmin=u_limits[0], vmax=u_limits[1], shading="auto"
            )
            if 0 < ok.mean() < 1:
                ax.contour(z, v_r, ok.T, levels=[0.5], colors="k", linewidths=1.2)
                # Hatched where the decrease condition fails.
                ax.contourf(z, v_r, ok.T, levels=[-0.5, 0.5], colors="none", hatches=["//"])
            ax.axhline(0.0, color="0.4", lw=0.5)
            ax.axvline(0.0, color="0.4", lw=0.5)
            share = ok.mean()
            ax.set_title(
                f"{label}\nv_e = {speed:g} m/s, certified decrease on {share:.0%}", fontsize=9
            )
        row[0].set_ylabel("v_r [m/s]")
    for ax in axes[-1]:
        ax.set_xlabel("z [m]")
    assert mesh is not None
    fig.suptitle(
        "hatched: the certified decrease fails there (V_dot + c V > 0 at a_l = 0)", fontsize=9
    )
    fig.colorbar(mesh, ax=axes, label="u [m/s$^2$] (red: braking)", shrink=0.8)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
