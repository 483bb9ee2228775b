"""The largest verified sublevel set of the certified candidate, by adaptive refinement.

Find the largest rho such that every state of the box with rho_core <= V < rho meets the
decrease condition (`lqrl.verify.condition.Condition`) under the closed loop
(`lqrl.verify.enclosure.ClosedLoop`), for every v_e in the box's range. V = e^T P e depends on
(z, v_r) only, so the set is an elliptic cylinder over the v_e range. The core {V < rho_core} is
excluded: at the equilibrium V and V_dot vanish together, and a policy whose u is not exactly
zero there (any learned one) breaks the condition in a neighbourhood whose size is that offset;
the core states how small a neighbourhood the certificate leaves out. A shell thinner than
`THIN` of the core counts as no set at all.

The refinement partitions the box into cells. Each cell is

- verified, when the bound of F over the whole cell (the enclosure of u over the cell, then
  `Condition.upper`) is <= 0: every state in it meets the condition;
- a counterexample, when F at the cell's centre is > 0: rho can be at most V there;
- split in two along the dimension that contributes most to the bound, otherwise; or, once it
  has been split `depth` times, unresolved: rho can be at most the level up to which the cell
  is proved (`proved_level`: the cell's least V on (z, v_r); on the augmented state, where a
  cell spans every actuator state, the largest level its bound proves).

Only cells that reach below the current rho matter, so rho starts at the largest level inside
the box and falls as counterexamples and unresolved cells appear; cells entirely above it are
dropped. The result is sound up to float64 round-off (`condition.ROUND_OFF`, `MARGIN`): rho is
a level below which nothing was left unproved, not an estimate from samples.

On a plant with an actuator model the condition is `lqrl.verify.augmented.AugmentedCondition`:
the cells stay boxes of (z, v_r, v_e), each standing for every actuator state (a, queued
commands) over it, which the condition bounds in closed form; V is the augmented candidate's.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor

from lqrl.errors import InputError
from lqrl.verify.augmented import AugmentedCondition
from lqrl.verify.condition import DEFAULT_CORE, Condition
from lqrl.verify.enclosure import ClosedLoop

__all__ = ["DEFAULT_BOX", "Box", "Certificate", "Counterexample", "certify"]

F64 = torch.float64

AXES = ("z", "v_r", "v_e")


@dataclass(frozen=True)
class Box:
    """The state box [m, m/s, m/s]: (lo, hi) per axis; z and v_r must contain the equilibrium."""

    z: tuple[float, float] = (-30.0, 30.0)
    v_r: tuple[float, float] = (-10.0, 10.0)
    v_e: tuple[float, float] = (5.0, 35.0)

    def __post_init__(self) -> None:
        for axis in AXES:
            lo, hi = getattr(self, axis)
            if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
                raise InputError(f"--box {axis}={lo:g}:{hi:g}: expected finite LO < HI")
        for axis in ("z", "v_r"):
            lo, hi = getattr(self, axis)
            if not lo < 0 < hi:
                raise InputError(
                    f"--box {axis}={lo:g}:{hi:g}: must contain 0, the equilibrium (LO < 0 < HI)"
                )
        if self.v_e[0] < 0:
            raise InputError(f"--box v_e={self.v_e[0]:g}:{self.v_e[1]:g}: speeds are >= 0")

    @classmethod
    def parse(cls, text: str) -> Box:
        """'z=-30:30,v_r=-10:10,v_e=5:35'; axes left out keep the default."""
        given: dict[str, tuple[float, float]] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            name, _, span = part.partition("=")
            lo, sep, hi = span.partition(":")
            if name.strip() not in AXES or not sep:
                raise InputError(
                    f"--box {part!r}: expected AXIS=LO:HI with AXIS one of z, v_r, v_e"
                )
            if name.strip() in given:
                raise InputError(f"--box {name.strip()}: given twice; give each axis once")
            try:
                given[name.strip()] = (float(lo), float(hi))
            except ValueError:
                raise InputError(f"--box {part!r}: LO and HI must be numbers") from None
        return cls(**given)

    def bounds(self) -> tuple[Tensor, Tensor]:
        """(lo, hi) [3]."""
        spans = [getattr(self, axis) for axis in AXES]
        return torch.tensor([s[0] for s in spans], dtype=F64), torch.tensor(
            [s[1] for s in spans], dtype=F64
        )

    def text(self) -> str:
        return ",".join(f"{a}={getattr(self, a)[0]:g}:{getattr(self, a)[1]:g}" for a in AXES)


DEFAULT_BOX = Box()


@dataclass(frozen=True)
class Counterexample:
    """A state where the condition fails: F > 0 at u, with its level V; on a plant with an
    actuator model, `actuator` is the state's (a, u_{k-1}, ..., u_{k-L}) [m/s^2]."""

    z: float
    v_r: float
    v_e: float
    u: float
    F: float
    V: float
    actuator: tuple[float, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        if not self.actuator:
            del out["actuator"]
        return out


@dataclass(frozen=True)
class Certificate:
    """What `certify` proved.

    Every state of `box` with `core` <= V < `rho` meets the `condition` (continuous or
    discrete) for every |a_l| <= `a_max` [m/s^2]. `rho_box` is the largest level inside the
    box; `limited_by` what stopped rho there ("box", "counterexample" or "resolution");
    `extent_z`, `extent_v_r` the set's half-widths [m, m/s]; `share` its share of the box's
    volume; `counterexamples` the failing states found nearest the equilibrium (lowest V);
    `cells` the cells examined, `verified` those proved, `unresolved` those left at the finest
    resolution; `wall_s` [s]. On a plant with an actuator model (`lqrl.verify.augmented`) V is
    the augmented candidate's, the extents are those of the set's projection onto (z, v_r),
    `share` is that projection's, and `extent_actuator` gives the half-widths in
    (a, u_{k-1}, ..., u_{k-L}) [m/s^2] (empty on the ideal plant).
    """

    condition: str
    a_max: float
    box: str
    core: float
    rho: float
    rho_box: float
    limited_by: str
    extent_z: float
    extent_v_r: float
    share: float
    cells: int
    verified: int
    unresolved: int
    depth: int
    wall_s: float
    counterexamples: tuple[Counterexample, ...] = field(default=())
    extent_actuator: tuple[float, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["counterexamples"] = [c.as_dict() for c in self.counterexamples]
        if not self.extent_actuator:
            del out["extent_actuator"]
        return out


DEFAULT_DEPTH = 36
"""Splits of a starting cell before it counts as unresolved."""

MAX_CELLS = 1_000_000
"""Cells examined before the rest count as unresolved."""

THIN = 0.01
"""A set {core <= V < rho} with rho < (1 + THIN) core is reported empty (rho = core): a shell
that thin proves nothing worth the refinement it takes to pin rho down (claiming less is
always sound)."""


def _largest_level(condition: Condition | AugmentedCondition, box: Box) -> float:
    """The least V on the boundary of the box's (z, v_r) rectangle."""
    (z_lo, z_hi), (v_lo, v_hi) = box.z, box.v_r
    lo = torch.tensor([[z_lo, v_lo], [z_hi, v_lo], [z_lo, v_lo], [z_lo, v_hi]], dtype=F64)
    hi = torch.tensor([[z_lo, v_hi], [z_hi, v_hi], [z_hi, v_lo], [z_hi, v_hi]], dtype=F64)
    return float(condition.level(lo, hi)[0].min())


def certify(
    loop: ClosedLoop,
    condition: Condition | AugmentedCondition,
    box: Box = DEFAULT_BOX,
    core: float | None = None,
    depth: int = DEFAULT_DEPTH,
    max_cells: int = MAX_CELLS,
    keep: int = 5,
    ceiling: float | None = None,
) -> Certificate:
    """The largest verified level rho of `condition` under `loop` in `box` (module docstring).

    Args:
        loop: the closed loop's control, exact at a state and enclosed over a box.
        condition: the decrease condition, with its disturbance bound: on (z, v_r)
            (`Condition`), or on the actuator's augmented state (`AugmentedCondition`, whose
            cells are cylinders over every actuator state).
        box: the states considered; v_e spans its range in every cell.
        core: rho_core, the excluded level around the equilibrium (> 0); None:
            `Condition.default_core` (where that does not fit the box, nothing is proved:
            the certificate is empty, limited by the box).
        depth: splits of a starting cell before it counts as unresolved.
        max_cells: cells examined in all before the rest count as unresolved.
        keep: counterexamples to report.
        ceiling: a level the set may not pass (limited by "saturation"): where the
            condition holds the law's saturation folded in as linear (`AugmentedCondition.of`
            with `feedback`), the level up to which the law stays unsaturated.
    """
    start = time.perf_counter()
    rho_box = _largest_level(condition, box)
    if core is None and not condition.default_core < rho_box:
        # The default core grows with the disturbance bound: name it where the ungrown core
        # would fit the box, else the box.
        grown = DEFAULT_CORE < rho_box
        given = f"--a-l-max {condition.a_max:g}" if grown else f"--box {box.text()}"
        raise InputError(
            f"{given}: the level left out around the equilibrium (rho_core = "
            f"{condition.default_core:.4g}{', grown with --a-l-max' if grown else ''}) reaches "
            f"past the largest level inside the box ({rho_box:.4g}); give "
            f"{'a smaller --a-l-max, ' if grown else ''}a larger --box or a --core below it"
        )
    core = condition.default_core if core is None else core
    if not 0 < core < rho_box:
        raise InputError(
            f"--core {core:g}: must lie in (0, {rho_box:.4g}), the largest level inside the box"
        )
    rho, limited = rho_box, "box"
    if ceiling is not None and ceiling < rho_box:
        rho, limited = ceiling, "saturation"
    ext_z, ext_v = condition.extent(rho)[:2]
    box_lo, box_hi = box.bounds()
    edges = [
        torch.linspace(max(-ext_z, box.z[0]), min(ext_z, box.z[1]), 5, dtype=F64),
        torch.linspace(max(-ext_v, box.v_r[0]), min(ext_v, box.v_r[1]), 5, dtype=F64),
        torch.tensor([box.v_e[0], box.v_e[1]], dtype=F64),
    ]
    grid = torch.cartesian_prod(*(torch.arange(len(e) - 1) for e in edges))
    lo = torch.stack([edges[a][grid[:, a]] for a in range(3)], -1)
    hi = torch.stack([edges[a][grid[:, a] + 1] for a in range(3)], -1)
    levels = torch.zeros(lo.shape[0], dtype=torch.long)
    found: list[Counterexample] = []
    cells = verified = unresolved = 0
    widths = box_hi - box_lo
    while lo.shape[0] and rho >= (1.0 + THIN) * core:
        v_min, v_max = condition.level(lo[:, :2], hi[:, :2])
        live = (v_min < rho) & (v_max >= core)
        lo, hi, levels, v_min = lo[live], hi[live], levels[live], v_min[live]
        if not lo.shape[0]:
            break
        if cells + lo.shape[0] > max_cells:
            unresolved += lo.shape[0]
            floor = float(torch.clamp(v_min, min=core).min())
            if floor < rho:
                rho, limited = floor, "resolution"
            break
        cells += lo.shape[0]
        u_lo, u_hi = loop(lo, hi)
        proved = condition.bound(lo[:, :2], hi[:, :2], u_lo, u_hi, core, rho) <= 0
        verified += int(proved.sum())
        rest = ~proved
        lo, hi, levels, v_min = lo[rest], hi[rest], levels[rest], v_min[rest]
        u_lo, u_hi = u_lo[rest], u_hi[rest]
        if not lo.shape[0]:
            break
        mid = 0.5 * (lo + hi)
        u_mid = loop.point(mid)
        witness = condition.witness(mid, u_mid, core, rho)
        bad = witness.bad
        if bad.any():
            for i in bad.nonzero()[:, 0].tolist():
                z, v_r, v_e, *actuator = witness.state[i].tolist()
                found.append(
                    Counterexample(
                        z,
                        v_r,
                        v_e,
                        float(u_mid[i]),
                        float(witness.f[i]),
                        float(witness.v[i]),
                        tuple(actuator),
                    )
                )
            lowest = float(witness.v[bad].min())
            if lowest < rho:
                rho, limited = lowest, "counterexample"
        final = (levels >= depth) & ~bad
        if final.any():
            unresolved += int(final.sum())
            sub = (lo[final, :2], hi[final, :2], u_lo[final], u_hi[final])
            floor = float(condition.proved_level(*sub, v_min[final], core, rho).min())
            if floor < rho:
                rho, limited = floor, "resolution"
        go = levels < depth
        lo, hi, levels = _split(loop, condition.splitting, lo[go], hi[go], levels[go], widths)
    if rho < (1.0 + THIN) * core:
        rho = core
    found.sort(key=lambda c: c.V)
    return _certificate(
        condition,
        box,
        core,
        rho,
        rho_box,
        limited,
        cells,
        verified,
        unresolved,
        depth,
        start,
        found[:keep],
    )


def _certificate(
    condition: Condition | AugmentedCondition,
    box: Box,
    core: float,
    rho: float,
    rho_box: float,
    limited: str,
    cells: int,
    verified: int,
    unresolved: int,
    depth: int,
    start: float,
    found: list[Counterexample],
) -> Certificate:
    extent = condition.extent(rho)
    (z_lo, z_hi), (v_lo, v_hi) = box.z, box.v_r
    share = condition.area(rho, core) / float((z_hi - z_lo) * (v_hi - v_lo))
    return Certificate(
        condition=condition.kind,
        a_max=condition.a_max,
        box=box.text(),
        core=core,
        rho=rho,
        rho_box=rho_box,
        limited_by=limited,
        extent_z=extent[0],
        extent_v_r=extent[1],
        share=share,
        cells=cells,
        verified=verified,
        unresolved=unresolved,
        depth=depth,
        wall_s=time.perf_counter() - start,
        counterexamples=tuple(found),
        extent_actuator=tuple(extent[2:]),
    )


def _split(
    loop: ClosedLoop,
    condition: Condition,
    lo: Tensor,
    hi: Tensor,
    levels: Tensor,
    widths: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Halve each cell along the axis that contributes most to F's bound: h_i times F's slope
    along axis i at the centre, plus F's sensitivity to u times the change of u across the
    cell along axis i (which also catches a saturation edge inside the cell)."""
    if not lo.shape[0]:
        return lo, hi, levels
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    u_mid = loop.point(mid)
    s = torch.as_tensor(condition.s, dtype=F64)
    b = torch.as_tensor(condition.b, dtype=F64)
    e = mid[:, :2]
    score = torch.zeros_like(half)
    score[:, :2] = half[:, :2] * (2.0 * e @ s + u_mid[:, None] * b).abs()
    per_u = (e @ b + 2.0 * condition.g * u_mid).abs() + condition.g
    for axis in range(3):
        step = torch.zeros_like(half)
        step[:, axis] = half[:, axis]
        change = (loop.point(mid + step) - loop.point(mid - step)).abs()
        score[:, axis] += 0.5 * per_u * change
    axis = (score + 1e-9 * half / widths).argmax(-1)
    rows = torch.arange(lo.shape[0])
    cut = mid[rows, axis]
    left_hi, right_lo = hi.clone(), lo.clone()
    left_hi[rows, axis] = cut
    right_lo[rows, axis] = cut
    return (
        torch.cat((lo, right_lo)),
        torch.cat((left_hi, hi)),
        torch.cat((levels + 1, levels + 1)),
    )
