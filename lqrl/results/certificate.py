"""What `lqrl verify` reports: the certificates as a table, and the verified set drawn over
(z, v_r) at slices of v_e beside the LQR's, on a sampled map of where the condition holds.

The sampled map is context, not proof: it shows where F <= 0 on a grid (hatched where it
fails), and the proved set {core <= V < rho} is drawn over it with the counterexamples found.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure

from lqrl.files import atomic_path
from lqrl.verify import AugmentedCondition, Certificate, ClosedLoop, Condition

__all__ = ["Verified", "certificate_table", "condition_map", "plot_certificates"]


@dataclass(frozen=True)
class Verified:
    """One controller's certificates by condition ("continuous", "discrete"), with its label."""

    label: str
    certificates: dict[str, Certificate]


def condition_map(
    loop: ClosedLoop,
    condition: Condition | AugmentedCondition,
    v_e: Sequence[float],
    z: np.ndarray,
    v_r: np.ndarray,
) -> pd.DataFrame:
    """F (`Condition.value`) and V on the grid z x v_r at each speed: columns z, v_r, v_e, F, V.

    On a plant with an actuator model the condition is the augmented state's (z, v_r, then the
    actuator's state y: its acceleration and queued commands); the map samples it with the
    actuator at rest (y = 0), and V is the least over every y (the projection the proved set is
    drawn with)."""
    zz, vv = np.meshgrid(z, v_r, indexing="ij")
    rest = torch.zeros(zz.size, condition.p.shape[0] - 2, dtype=torch.float64)
    frames = []
    for speed in v_e:
        x = torch.tensor(
            np.stack((zz.ravel(), vv.ravel(), np.full(zz.size, speed)), -1), dtype=torch.float64
        )
        f = condition.value(torch.cat((x[:, :2], rest), 1), loop.point(x))
        v = condition.level(x[:, :2], x[:, :2])[0]
        frames.append(
            pd.DataFrame(
                {"z": zz.ravel(), "v_r": vv.ravel(), "v_e": speed, "F": f.numpy(), "V": v.numpy()}
            )
        )
    return pd.concat(frames, ignore_index=True)


def certificate_table(rows: Sequence[Verified], reference: str = "LQR") -> str:
    """A Markdown table: one row per controller and condition, rho beside the reference's."""
    base = {
        c.condition: c.rho for r in rows if r.label == reference for c in r.certificates.values()
    }
    lines = [
        "| controller | condition | rho | vs LQR | abs(z) up to [m] | abs(v_r) up to [m/s] "
        "| share of box | limited by | counterexamples | cells | wall [s] |",
        "|---|---|---:|---:|---:|---:|---:|---|---:|---:|---:|",
    ]
    for row in rows:
        for kind, cert in row.certificates.items():
            empty = cert.rho <= cert.core
            ratio = cert.rho / base[kind] if kind in base and not empty else None
            extent = (
                "| n/a | n/a | 0 "
                if empty
                else f"| {cert.extent_z:.2f} | {cert.extent_v_r:.2f} | {cert.share:.2%} "
            )
            lines.append(
                f"| {row.label} | {kind} | {'none' if empty else f'{cert.rho:.4f}'} "
                f"| {'n/a' if ratio is None else f'{ratio:.1%}'} {extent}"
                f"| {cert.limited_by} | {len(cert.counterexamples)} | {cert.cells:,} "
                f"| {cert.wall_s:.1f} |"
            )
    return "\n".join(lines) + "\n"


def plot_certificates(
    panels: Sequence[tuple[str, pd.DataFrame, Certificate]],
    path: str | Path,
    dpi: int = 100,
) -> Path:
    """One column per (label, condition map, certificate), one row per v_e of the maps: the
    states where F > 0 hatched, the verified set's boundary V = rho (solid) and the core's
    (dashed), counterexamples within half a slice's spacing of v_e as crosses. Written
    atomically; returns `path`."""
    speeds = list(dict.fromkeys(panels[0][1]["v_e"]))
    gap = np.diff(speeds).min() / 2 if len(speeds) > 1 else np.inf
    fig = Figure(figsize=(5.0 * len(panels), 3.4 * len(speeds) + 0.6), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(speeds), len(panels), sharex=True, sharey=True))
    if len(panels) == 1:
        axes = axes.reshape(len(speeds), 1)
    for col, (label, frame, cert) in enumerate(panels):
        for row, speed in enumerate(speeds):
            ax = axes[row, col]
            part = frame[frame["v_e"] == speed]
            z, v_r = np.unique(part["z"]), np.unique(part["v_r"])
            shape = (len(z), len(v_r))
            fails = (part["F"].to_numpy() > 0).reshape(shape).astype(float)
            level = part["V"].to_numpy().reshape(shape)
            if fails.any():
                ax.contourf(z, v_r, fails.T, levels=[0.5, 1.5], colors=["0.85"], hatches=["//"])
            if cert.rho > cert.core:
                ax.contour(z, v_r, level.T, levels=[cert.rho], colors="C0", linewidths=1.6)
            ax.contour(z, v_r, level.T, levels=[cert.core], colors="C0", linestyles="--")
            near = [c for c in cert.counterexamples if abs(c.v_e - speed) <= gap]
            if near:
                ax.plot([c.z for c in near], [c.v_r for c in near], "x", color="C3", ms=7)
            ax.axhline(0.0, color="0.6", lw=0.5)
            ax.axvline(0.0, color="0.6", lw=0.5)
            rho = "none" if cert.rho <= cert.core else f"{cert.rho:.3f}"
            ax.set_title(f"{label}\nv_e = {speed:g} m/s, rho = {rho}", fontsize=9)
            if col == 0:
                ax.set_ylabel("v_r [m/s]")
        axes[-1, col].set_xlabel("z [m]")
    fig.suptitle(
        "verified: core <= V < rho (solid: V = rho, dashed: the core); hatched: F > 0 on the "
        "grid; x: counterexamples",
        fontsize=9,
    )
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
