"""Lead-vehicle scenarios: a registry of synthetic profiles, recorded NGSIM traffic, user CSVs.

A scenario becomes a `LeadProfile` on the step grid t_k = k dt: the lead's acceleration a_l
[T, B] in m/s^2 and, for recorded traffic, the speeds v_l [T + 1, B] in m/s to replay. Synthetic
profiles give only a_l; the plant integrates v_l from the episode's initial state.

A `Scenario` is the resolved `ScenarioConfig` (its recordings read and checked once); `Episodes`
pairs it with the initial states and the duration of one set of episodes (the evaluation's or the
training's) and draws them: `Episodes.draw(batch, generator) -> (x0, lead)`.

Names (`ScenarioConfig.name`):

- `paper`: a_l(t) = 0.8 sin(0.2 t) - 0.5 sin(0.05 t) (eq. 17), the same for every episode.
- `hard-brake`: cruise, then from a seeded onset in `t_brake` brake at a seeded constant
  deceleration in `decel` until stopped, then stand. The default range (3-5 m/s^2) is survivable
  at the paper's 1.2 s headway with |u_min| = 3 m/s^2 only by braking hard from the onset: a
  tracking controller that reacts to the spacing error (the LQR, CTH) collides in most seeded
  episodes, and the shield's barrier is what keeps every episode collision-free. A harder stop
  is unavoidable for any controller.
- `stop-and-go`: one smooth wave a_l = -A sin(2 pi t / P), P = pi v_l0 / A, taking the lead
  from v_l0 to a stop at P / 2 and back (|a_l| <= A); a lead that starts stopped stays stopped.
- `random`: per episode a seeded sum of sinusoids, weights summing to `a_max`, so
  |a_l| <= a_max; frequencies in `omega`, random phases.
- `emergency`: both cars at a seeded speed in `speed` (the ego at its headway gap), then from a
  seeded onset the lead stops as hard as a car can (6-9 m/s^2 by default): what automatic
  emergency braking is for. Beyond the ACC's comfort braking no controller keeps the gap alone.
- `cut-in`: both cars at a seeded speed, the lead driving the `random` family's gentle profile;
  at a seeded time a vehicle cuts in: the gap drops by a seeded 30-60% in one step and the new
  lead drives within 2 m/s of the old one's speed (the most common reason a real ACC must brake
  hard).
- `ngsim:<profile_id>` one recorded NGSIM I-80 profile, `ngsim` all eleven (see
  lqrl/data/ngsim_i80/README.md for the data and its attribution).
- any other name is a CSV path with columns `t` [s] and `v_l` [m/s], optionally `a_l`
  [m/s^2] and `profile_id` (one episode per profile, or the one `profile` names).

Recorded profiles are interpolated linearly onto the step grid and run their full length (the
configured duration applies to synthetic scenarios only). A batch of profiles of different
lengths runs for the longest; an episode past its end is frozen and masked out (`valid`). A
recorded episode starts at z0 = 0 with the ego at the lead's speed. Where a CSV has no a_l it is
the forward difference of the interpolated v_l, consistent with the Euler replay.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from lqrl.config import ScenarioConfig
from lqrl.envs.dynamics import ErrorDynamics
from lqrl.envs.vehicle import EgoDraw, EgoModel
from lqrl.errors import InputError, shorten
from lqrl.inputs import read_csv
from lqrl.limits import FILE_BYTES, check_rollout, check_steps

__all__ = [
    "SCENARIOS",
    "Drawn",
    "Episodes",
    "InitialStates",
    "LeadProfile",
    "Mixture",
    "Recording",
    "Scenario",
    "load_recordings",
    "ngsim_recordings",
    "paper_lead",
    "recorded_lead",
    "step_count",
    "time_grid",
]


@dataclass(frozen=True)
class Drawn:
    """What a synthetic scenario draws for B episodes: their initial states x0 [B, 3] (the
    episode set's, or with the scenario's own speeds), the lead's acceleration a_l [T, B]
    [m/s^2] and, for vehicles cutting in, the events `cut` (the share of the gap left after step
    k, 1 elsewhere) and `jump` (the change of the lead's speed at step k [m/s]), [T, B]."""

    x0: Tensor
    a_l: Tensor
    cut: Tensor | None = None
    jump: Tensor | None = None


Synthetic = Callable[[Tensor, Tensor, ScenarioConfig, torch.Generator], Drawn]
"""(t [T], x0 [B, 3], scenario config, generator) -> what the episodes are."""


@dataclass(frozen=True)
class LeadProfile:
    """A lead-vehicle profile on the step grid for a batch of B episodes.

    a_l [T, B] m/s^2; v_l [T + 1, B] m/s to replay (None: integrate a_l from the initial state);
    valid [T, B] marks steps inside each episode's profile; names [B] label the episodes;
    `cut` and `jump` [T, B] are the cut-in events of `Drawn` (None: no vehicle cuts in). `ego`
    is what the episodes drew of the ego vehicle besides the lead: its actuator and its
    sensors' errors (`lqrl.envs.vehicle.EgoDraw`; None: the plant's nominal vehicle, exact
    sensors).
    """

    dt: float
    a_l: Tensor
    v_l: Tensor | None
    valid: Tensor
    names: tuple[str, ...]
    cut: Tensor | None = None
    jump: Tensor | None = None
    ego: EgoDraw | None = None

    @property
    def steps(self) -> int:
        return self.a_l.shape[0]

    @property
    def batch(self) -> int:
        return self.a_l.shape[1]

    @classmethod
    def concat(cls, profiles: list[LeadProfile]) -> LeadProfile:
        """The episodes of several profiles of one length side by side; every one integrates
        its a_l (none replays), and cut-in events are kept where any has them."""
        if any(p.v_l is not None for p in profiles):
            raise ValueError("only profiles that integrate a_l (no replay) concatenate")

        def events(name: str, neutral: float) -> Tensor | None:
            if all(getattr(p, name) is None for p in profiles):
                return None
            parts = [getattr(p, name) for p in profiles]
            return torch.cat(
                [
                    torch.full_like(p.a_l, neutral) if e is None else e
                    for p, e in zip(profiles, parts, strict=True)
                ],
                dim=1,
            )

        if any((p.ego is None) != (profiles[0].ego is None) for p in profiles):
            raise ValueError("profiles concatenate with a vehicle drawn for all or for none")
        ego = None
        if profiles[0].ego is not None:
            draws = [p.ego for p in profiles if p.ego is not None]
            ego = EgoDraw(
                *(torch.cat([getattr(d, name) for d in draws]) for name in _EGO_PARAMETERS),
                noise=None
                if draws[0].noise is None
                else torch.cat([d.noise for d in draws if d.noise is not None], dim=1),
            )
        return cls(
            dt=profiles[0].dt,
            a_l=torch.cat([p.a_l for p in profiles], dim=1),
            v_l=None,
            valid=torch.cat([p.valid for p in profiles], dim=1),
            names=tuple(name for p in profiles for name in p.names),
            cut=events("cut", 1.0),
            jump=events("jump", 0.0),
            ego=ego,
        )

    def select(self, index: int | slice | Tensor) -> LeadProfile:
        """The profile of a subset of the episodes."""
        keep = torch.arange(self.batch)[index].reshape(-1)
        return LeadProfile(
            dt=self.dt,
            a_l=self.a_l[:, keep],
            v_l=None if self.v_l is None else self.v_l[:, keep],
            valid=self.valid[:, keep],
            names=tuple(self.names[i] for i in keep.tolist()),
            cut=None if self.cut is None else self.cut[:, keep],
            jump=None if self.jump is None else self.jump[:, keep],
            ego=None if self.ego is None else self.ego.select(keep),
        )


_EGO_PARAMETERS = ("tau", "delay", "drive_gain", "brake_gain")


def step_count(duration: float, dt: float) -> int:
    """T = floor(duration / dt), the steps of an episode of `duration` [s] at step dt [s]
    (a whole number of steps survives the division's round-off)."""
    return math.floor(duration / dt + 1e-9)


def time_grid(duration: float, dt: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """t_k = k dt for the T = `step_count(duration, dt)` steps of an episode [s]."""
    steps = step_count(duration, dt)
    return torch.arange(steps, dtype=torch.float64).mul(dt).to(dtype=dtype, device=device)


def paper_lead(t: Tensor) -> Tensor:
    """a_l(t) = 0.8 sin(0.2 t) - 0.5 sin(0.05 t) [m/s^2] (eq. 17)."""
    return 0.8 * torch.sin(0.2 * t) - 0.5 * torch.sin(0.05 * t)


def _uniform(bounds: tuple[float, float], n: int, gen: torch.Generator) -> Tensor:
    # Drawn on the CPU in float64, so the same seed gives the same episodes on any device.
    low, high = bounds
    return low + (high - low) * torch.rand(n, generator=gen, dtype=torch.float64)


def _lead_speed(x0: Tensor) -> Tensor:
    return ErrorDynamics.lead_speed(x0)


def _paper(t: Tensor, x0: Tensor, cfg: ScenarioConfig, gen: torch.Generator) -> Drawn:
    return Drawn(x0, paper_lead(t)[:, None].expand(-1, x0.shape[0]))


def _stops(
    t: Tensor,
    v_l0: Tensor,
    decel: tuple[float, float],
    onset: tuple[float, float],
    gen: torch.Generator,
) -> Tensor:
    """a_l [T, B] of leads at v_l0 that brake, from a seeded onset, at a seeded constant
    deceleration until stopped."""
    n = v_l0.shape[0]
    braking_at = _uniform(decel, n, gen).to(t)
    start = _uniform(onset, n, gen).to(t)
    # One step past v_l0 / decel so the Euler speed reaches 0, where the plant stops the lead.
    braking = (t[:, None] >= start) & (t[:, None] < start + v_l0 / braking_at + t[1])
    return torch.where(braking, -braking_at, torch.zeros_like(braking_at))


def _hard_brake(t: Tensor, x0: Tensor, cfg: ScenarioConfig, gen: torch.Generator) -> Drawn:
    section = cfg.hard_brake
    return Drawn(x0, _stops(t, _lead_speed(x0), section.decel, section.t_brake, gen))


def _at_speed(x0: Tensor, speed: tuple[float, float], gen: torch.Generator) -> Tensor:
    """x0 with the ego at a seeded speed (z0 and v_r0 as drawn)."""
    return torch.cat((x0[:, :2], _uniform(speed, x0.shape[0], gen)[:, None]), dim=-1)


def _emergency(t: Tensor, x0: Tensor, cfg: ScenarioConfig, gen: torch.Generator) -> Drawn:
    section = cfg.emergency
    x0 = _at_speed(x0, section.speed, gen)
    return Drawn(x0, _stops(t, _lead_speed(x0), section.decel, section.t_brake, gen))


def _stop_and_go(t: Tensor, x0: Tensor, cfg: ScenarioConfig, gen: torch.Generator) -> Drawn:
    v_l0 = _lead_speed(x0)
    peak = cfg.stop_and_go.accel
    moving = v_l0 > 0
    period = math.pi * torch.where(moving, v_l0, torch.ones_like(v_l0)) / peak
    wave = -peak * torch.sin(2.0 * math.pi * t[:, None] / period)
    return Drawn(x0, torch.where(moving, wave, torch.zeros_like(wave)))


def _sinusoids(t: Tensor, n: int, cfg: ScenarioConfig, gen: torch.Generator) -> Tensor:
    """a_l [T, n]: per episode a seeded sum of sinusoids bounded by the `random` section."""
    k = cfg.random.n_modes
    weights = torch.rand(n, k, generator=gen, dtype=torch.float64) + 1e-3
    weights = cfg.random.a_max * weights / weights.sum(-1, keepdim=True)
    omega = _uniform(cfg.random.omega, n * k, gen).reshape(n, k)
    phase = 2.0 * math.pi * torch.rand(n, k, generator=gen, dtype=torch.float64)
    t64 = t.to(torch.float64)
    a_l = (weights * torch.sin(omega * t64[:, None, None] + phase)).sum(-1)
    return a_l.to(t)


def _random(t: Tensor, x0: Tensor, cfg: ScenarioConfig, gen: torch.Generator) -> Drawn:
    return Drawn(x0, _sinusoids(t, x0.shape[0], cfg, gen))


def _cut_in(t: Tensor, x0: Tensor, cfg: ScenarioConfig, gen: torch.Generator) -> Drawn:
    section = cfg.cut_in
    n = x0.shape[0]
    x0 = _at_speed(x0, section.speed, gen)
    a_l = _sinusoids(t, n, cfg, gen)
    step = (_uniform(section.t_cut, n, gen) / (t[1] - t[0])).long().clamp(max=t.shape[0] - 1)
    episodes = torch.arange(n)
    cut = torch.ones_like(a_l)
    cut[step, episodes] = (1.0 - _uniform(section.drop, n, gen)).to(t)
    jump = torch.zeros_like(a_l)
    jump[step, episodes] = _uniform(section.dv, n, gen).to(t)
    return Drawn(x0, a_l, cut, jump)


SCENARIOS: dict[str, Synthetic] = {
    "paper": _paper,
    "hard-brake": _hard_brake,
    "stop-and-go": _stop_and_go,
    "random": _random,
    "emergency": _emergency,
    "cut-in": _cut_in,
}
"""Synthetic scenarios by name; recorded ones are `ngsim`, `ngsim:<id>` and CSV paths."""


@dataclass(frozen=True)
class Recording:
    """One recorded lead profile: t [s] from 0, v_l [m/s], optional a_l [m/s^2] (numpy)."""

    profile_id: str
    t: np.ndarray
    v_l: np.ndarray
    a_l: np.ndarray | None


def _refuse(path: Path | str, row: int, column: str, why: str) -> InputError:
    # Row counts data rows from 1; the file's line adds the header.
    return InputError(f"{path}: row {row + 1} (line {row + 2}), column '{column}': {why}")


def load_recordings(path: str | Path, profile: str | None = None) -> list[Recording]:
    """Read and check a lead-profile CSV; one `Recording` per profile_id (or the one named).

    Refused, naming file, row and column: a missing `t` or `v_l` column, a value that is not a
    number or is NaN, a non-increasing t within a profile, a negative speed, fewer than two rows.
    """
    path = Path(path)
    frame = read_csv(path, "lead-profile CSV", FILE_BYTES["csv"])
    frame.columns = [str(c).strip() for c in frame.columns]
    if frame.empty:
        raise InputError(f"{path}: holds no rows (a profile needs at least 2)")
    for column in ("t", "v_l"):
        if column not in frame.columns:
            found = shorten(", ".join(frame.columns)) or "none"
            raise InputError(f"{path}: missing column '{column}' (columns found: {found})")
    numeric = {}
    for column in ("t", "v_l", "a_l"):
        if column not in frame.columns:
            continue
        values = pd.to_numeric(frame[column].str.strip(), errors="coerce").to_numpy(np.float64)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            given = shorten(repr(frame[column].iloc[bad[0]]))
            raise _refuse(path, int(bad[0]), column, f"not a finite number ({given})")
        numeric[column] = values
    negative = np.flatnonzero(numeric["v_l"] < 0)
    if negative.size:
        i = int(negative[0])
        raise _refuse(path, i, "v_l", f"negative speed {numeric['v_l'][i]} m/s")

    ids = frame["profile_id"].str.strip() if "profile_id" in frame.columns else None
    order = list(dict.fromkeys(ids)) if ids is not None else [path.stem]
    if profile is not None:
        if profile not in order:
            raise InputError(f"{path}: no profile_id {profile!r} (profiles: {', '.join(order)})")
        order = [profile]
    recordings = []
    for pid in order:
        rows = np.flatnonzero((ids == pid).to_numpy()) if ids is not None else np.arange(len(frame))
        t = numeric["t"][rows]
        if rows.size < 2:
            raise InputError(f"{path}: profile {pid!r} has {rows.size} row(s), needs at least 2")
        step = np.flatnonzero(np.diff(t) <= 0)
        if step.size:
            i = int(step[0]) + 1
            raise _refuse(path, int(rows[i]), "t", f"t must increase ({t[i]} after {t[i - 1]})")
        a_l = numeric["a_l"][rows] if "a_l" in numeric else None
        recordings.append(Recording(pid, t - t[0], numeric["v_l"][rows], a_l))
    return recordings


def _ngsim_file() -> Path:
    return Path(str(resources.files("lqrl") / "data" / "ngsim_i80" / "ngsim_i80_lead_profiles.csv"))


def ngsim_recordings(profile: str | None = None) -> list[Recording]:
    """The eleven vendored NGSIM I-80 lead profiles (or the one named)."""
    path = _ngsim_file()
    try:
        return load_recordings(path, profile)
    except InputError as err:
        if profile is None:
            raise
        ids = ", ".join(r.profile_id for r in load_recordings(path))
        raise InputError(f"unknown NGSIM profile {profile!r} (profiles: {ids})") from err


def recorded_lead(
    recordings: list[Recording], dt: float, dtype: torch.dtype, device: torch.device
) -> LeadProfile:
    """Interpolate recordings onto the step grid; pad shorter ones past their end (invalid)."""
    grids = []
    for rec in recordings:
        n = step_count(float(rec.t[-1]), dt)
        if n < 1:
            raise InputError(f"profile {rec.profile_id!r} is shorter than one step dt = {dt} s")
        tk = np.arange(n + 1) * dt
        v_l = np.interp(tk, rec.t, rec.v_l)
        a_l = np.diff(v_l) / dt if rec.a_l is None else np.interp(tk[:-1], rec.t, rec.a_l)
        grids.append((v_l, a_l))
    steps = max(len(a) for _, a in grids)
    v_pad = np.stack([np.pad(v, (0, steps + 1 - len(v)), mode="edge") for v, _ in grids], 1)
    a_pad = np.stack([np.pad(a, (0, steps - len(a))) for _, a in grids], 1)
    valid = np.stack([np.arange(steps) < len(a) for _, a in grids], 1)
    return LeadProfile(
        dt=dt,
        a_l=torch.as_tensor(a_pad, dtype=dtype, device=device),
        v_l=torch.as_tensor(v_pad, dtype=dtype, device=device),
        valid=torch.as_tensor(valid, device=device),
        names=tuple(r.profile_id for r in recordings),
    )


@dataclass(frozen=True)
class Scenario:
    """A lead scenario resolved from its config section: a synthetic generator (`SCENARIOS`) with
    the section's parameters, or recorded profiles read and checked once.

    `from_config` refuses (`InputError`) an unknown name, an unreadable or malformed CSV, an
    unknown profile, and a profile for a synthetic scenario or one that contradicts
    `ngsim:<id>`.
    """

    config: ScenarioConfig
    recordings: tuple[Recording, ...] | None

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> Scenario:
        return cls(cfg, _recordings(cfg))

    @property
    def name(self) -> str:
        return self.config.name

    @property
    def recorded(self) -> bool:
        """Whether the lead replays recorded traffic (then episodes are the profiles)."""
        return self.recordings is not None

    @property
    def draws(self) -> bool:
        """Whether the episodes are drawn at random (each one differs)."""
        return self.name in _DRAWN

    @property
    def episodes(self) -> int | None:
        """How many seeded episodes a comparison draws by default (None: one, or the profiles)."""
        section = _DRAWN.get(self.name)
        return None if section is None else getattr(self.config, section).episodes

    def draw_synthetic(self, x0: Tensor, duration: float, dt: float, gen: torch.Generator) -> Drawn:
        """Synthetic scenarios: what B episodes from x0 [B, 3] are, in float64 on the step grid
        of `time_grid`."""
        t = time_grid(duration, dt, torch.float64, torch.device("cpu"))
        return SCENARIOS[self.name](t, x0, self.config, gen)


_DRAWN = {
    "hard-brake": "hard_brake",
    "random": "random",
    "emergency": "emergency",
    "cut-in": "cut_in",
}
"""The scenarios that draw each episode, by the config section holding their parameters."""


def _recordings(cfg: ScenarioConfig) -> tuple[Recording, ...] | None:
    """The recordings a scenario name refers to, or None for a synthetic scenario."""
    name = cfg.name
    if name in SCENARIOS:
        if cfg.profile is not None:
            raise InputError(
                f"scenario.profile {cfg.profile!r}: {name!r} is synthetic and has no profiles "
                "(a profile picks a recording of ngsim or a CSV file)"
            )
        return None
    if name == "ngsim":
        return tuple(ngsim_recordings(cfg.profile))
    if name.startswith("ngsim:"):
        named = name.removeprefix("ngsim:")
        if cfg.profile is not None and cfg.profile != named:
            raise InputError(
                f"scenario.profile {cfg.profile!r} contradicts scenario.name {name!r} "
                "(give the profile once)"
            )
        return tuple(ngsim_recordings(named))
    if name.lower().endswith(".csv") or Path(name).is_file():
        return tuple(load_recordings(name, cfg.profile))
    known = ", ".join(SCENARIOS)
    raise InputError(
        f"scenario.name: unknown scenario {name!r} (choose from {known}, ngsim, "
        "ngsim:<profile_id>, or the path of a CSV file)"
    )


@dataclass(frozen=True)
class InitialStates:
    """Where episodes start: the fixed x0 = (z0 [m], v_r0 [m/s], v_e0 [m/s]), or, when `ranges`
    is given, uniform draws in [low, high] per component and episode."""

    fixed: tuple[float, float, float]
    ranges: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None

    def draw(self, batch: int, gen: torch.Generator) -> Tensor:
        """x0 [batch, 3] in float64 on the CPU (a fixed start draws nothing)."""
        if self.ranges is None:
            return torch.tensor(self.fixed, dtype=torch.float64).expand(batch, 3)
        return torch.stack([_uniform(bounds, batch, gen) for bounds in self.ranges], dim=-1)


NOMINAL = EgoModel()
"""The ideal vehicle with exact sensors, drawing nothing."""


@dataclass(frozen=True)
class Episodes:
    """One set of episodes: a scenario, their initial states, their length [s] and the plant's
    step dt [s]. Synthetic scenarios last `duration`; recordings run their full length, or with
    `window` are cut into windows of `duration` from seeded starts (how training mixes them in).
    `ego` says what each episode draws of the ego vehicle (its sensors' errors, a randomised
    actuator; `lqrl.envs.vehicle.EgoModel`), after the lead and the initial state.
    """

    scenario: Scenario
    init: InitialStates
    duration: float
    dt: float
    window: bool = False
    ego: EgoModel = NOMINAL

    def __post_init__(self) -> None:
        recordings = self.scenario.recordings
        if recordings is None or self.window:
            check_steps(self.duration / self.dt, f"{self.duration:g} s at dt {self.dt:g} s")
        for rec in recordings or ():
            length = float(rec.t[-1])
            where = f"profile {rec.profile_id!r} ({length:g} s at dt {self.dt:g} s)"
            check_steps(length / self.dt, where)
            if self.window and length < self.duration:
                raise InputError(
                    f"{where}: shorter than the {self.duration:g} s windows cut from it"
                )

    @property
    def steps(self) -> int:
        """T, the steps of the longest episode."""
        recordings = self.scenario.recordings
        if recordings is None or self.window:
            return step_count(self.duration, self.dt)
        return max(step_count(float(rec.t[-1]), self.dt) for rec in recordings)

    def draw(
        self,
        batch: int | None = None,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ) -> tuple[Tensor, LeadProfile]:
        """Initial states x0 [B, 3] = (z0, v_r0, v_e0) and the lead profile for B episodes.

        Synthetic scenarios: B = `batch` (default 1) episodes, x0 from `init`. Recorded
        scenarios: one episode per profile, tiled when `batch` is a multiple of their number,
        x0 = (0, 0, v_l(0)). `generator` (default: seeded with the scenario's seed) draws the
        initial states first, then the scenario. A batch too large for memory to roll out is
        refused before anything is drawn (`lqrl.limits`).
        """
        recordings = self.scenario.recordings
        check_rollout(batch or (1 if recordings is None else len(recordings)), self.steps, False)
        device = torch.device(device)
        seed = self.scenario.config.seed
        gen = generator if generator is not None else torch.Generator().manual_seed(seed)
        x0, lead = self._draw_lead(batch, gen, dtype, device)
        ego = self.ego.draw(lead.batch, lead.steps, gen)
        if ego is None:
            return x0, lead
        return x0, replace(lead, ego=ego.to(dtype, device))

    def _draw_lead(
        self, batch: int | None, gen: torch.Generator, dtype: torch.dtype, device: torch.device
    ) -> tuple[Tensor, LeadProfile]:
        recordings = self.scenario.recordings
        if recordings is not None and self.window:
            return self._windows(batch or 1, gen, dtype, device)
        if recordings is not None:
            lead = recorded_lead(list(recordings), self.dt, dtype, device)
            if batch is not None and batch != lead.batch:
                if batch % lead.batch:
                    raise InputError(
                        f"batch {batch}: must be a multiple of the {lead.batch} recorded profile(s)"
                    )
                lead = lead.select(torch.arange(batch) % lead.batch)
            assert lead.v_l is not None
            v0 = lead.v_l[0]
            x0 = torch.stack((torch.zeros_like(v0), torch.zeros_like(v0), v0), dim=-1)
            return x0, lead
        n = 1 if batch is None else batch
        drawn = self.scenario.draw_synthetic(self.init.draw(n, gen), self.duration, self.dt, gen)

        def put(values: Tensor | None) -> Tensor | None:
            return None if values is None else values.to(dtype=dtype, device=device)

        lead = LeadProfile(
            dt=self.dt,
            a_l=drawn.a_l.to(dtype=dtype, device=device),
            v_l=None,
            valid=torch.ones(drawn.a_l.shape, dtype=torch.bool, device=device),
            names=(self.name,) * n,
            cut=put(drawn.cut),
            jump=put(drawn.jump),
        )
        return drawn.x0.to(dtype=dtype, device=device), lead

    def _windows(
        self, n: int, gen: torch.Generator, dtype: torch.dtype, device: torch.device
    ) -> tuple[Tensor, LeadProfile]:
        """n windows of `duration` from the recordings (episode i from profile i mod R), each
        from a seeded start; the ego starts with `init`'s z0 and v_r0 behind the lead's speed
        there, but no slower than `init`'s lowest v_e0 (so the gap is as positive as the config
        checked), and the lead's a_l is the window's forward difference, so the plant's Euler
        step replays its speeds."""
        recordings = self.scenario.recordings
        assert recordings is not None
        x0 = self.init.draw(n, gen)
        full = recorded_lead(list(recordings), self.dt, torch.float64, torch.device("cpu"))
        assert full.v_l is not None
        steps = self.steps
        which = torch.arange(n) % full.batch
        room = (full.valid.sum(0)[which] - steps + 1).to(torch.float64)
        start = (torch.rand(n, generator=gen, dtype=torch.float64) * room).long()
        rows = start[None, :] + torch.arange(steps + 1)[:, None]
        v_l = full.v_l[rows, which[None, :]]
        slowest = self.init.fixed[2] if self.init.ranges is None else self.init.ranges[2][0]
        v_e0 = torch.clamp(v_l[0] - x0[:, 1], min=slowest)
        x0 = torch.stack((x0[:, 0], v_l[0] - v_e0, v_e0), dim=-1)
        lead = LeadProfile(
            dt=self.dt,
            a_l=((v_l[1:] - v_l[:-1]) / self.dt).to(dtype=dtype, device=device),
            v_l=None,
            valid=torch.ones((steps, n), dtype=torch.bool, device=device),
            names=tuple(full.names[i] for i in which.tolist()),
        )
        return x0.to(dtype=dtype, device=device), lead

    @property
    def name(self) -> str:
        return self.scenario.name


def _largest_remainder(batch: int, weights: list[float]) -> list[int]:
    """Split `batch` in proportion to `weights`, the leftover going to the largest remainders."""
    total = sum(weights)
    exact = [batch * w / total for w in weights]
    counts = [math.floor(e) for e in exact]
    order = sorted(range(len(exact)), key=lambda i: counts[i] - exact[i])
    for i in order[: batch - sum(counts)]:
        counts[i] += 1
    return counts


@dataclass(frozen=True)
class Mixture:
    """Episodes of several sets drawn together: each set its share (`weights`) of a batch, all
    of one length, concatenated in the order given (training on a mixture of scenarios)."""

    parts: tuple[Episodes, ...]
    weights: tuple[float, ...]

    def __post_init__(self) -> None:
        lengths = {part.steps for part in self.parts}
        if len(lengths) != 1:
            raise InputError(f"a mixture's episodes must all have one length, got {lengths} steps")

    @property
    def steps(self) -> int:
        return self.parts[0].steps

    @property
    def ego(self) -> EgoModel:
        """What the episodes draw of the ego vehicle (the parts draw alike)."""
        return self.parts[0].ego

    def counts(self, batch: int) -> list[int]:
        """Episodes of each part in a batch."""
        return _largest_remainder(batch, list(self.weights))

    def draw(
        self,
        batch: int | None = None,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ) -> tuple[Tensor, LeadProfile]:
        """x0 [B, 3] and the lead profile of B episodes, each part's drawn in turn with
        `generator` (default: seeded with the first part's scenario seed)."""
        batch = batch or len(self.parts)
        check_rollout(batch, self.steps, False)
        seed = self.parts[0].scenario.config.seed
        gen = generator if generator is not None else torch.Generator().manual_seed(seed)
        drawn = [
            part.draw(count, gen, dtype, device)
            for part, count in zip(self.parts, self.counts(batch), strict=True)
            if count
        ]
        return torch.cat([x0 for x0, _ in drawn]), LeadProfile.concat([lead for _, lead in drawn])
