"""Co-simulation with SUMO through libsumo (in-process): SUMO moves every vehicle, lqrl
controls the ones it is told to.

Each step, for the controlled vehicles (`Driven`), lqrl reads through libsumo each one's
leader (gap, the leader's speed) and its own speed, evaluates every controller on all the
vehicles it drives in one batched call, passes the commands through lqrl's own vehicle model
(`Plant.advance`: the limits, actuator lag and delay, the sensors' errors, the shield if any)
and hands SUMO the speed that gives (`vehicle.setSpeed` with speed mode 0, so SUMO applies it
unchanged, capped at the vehicle's allowed speed). The other vehicles drive SUMO's own
car-following models. libsumo rather than TraCI: no socket, no second process, one
`simulationStep` call per step; TraCI was not needed.

How SUMO's update relates to lqrl's plant. SUMO's step length is the plant's dt, and every
vehicle's actionStepLength is the step (SUMO's default), so every driver decides every step,
as in lqrl. SUMO's default update is Euler with the new speed, x' = x + dt v' (semi-implicit);
the ballistic one (x' = x + dt (v + v') / 2) is not used. lqrl's plant is explicit Euler on
the gap, d' = d + dt (v_l - v_e), with the speeds at the start of the step. Both give the same
speeds; SUMO's positions after step k are the plant's after step k + 1. So SUMO's gap at a step
is the plant's gap plus dt (v_l - v_e) at that step's speeds, and lqrl hands its controllers
the plant's gap d = gap_SUMO - dt (v_l - v_e): a controlled vehicle in SUMO then goes through
the very states lqrl's own rollout gives it behind the same leader (tests/test_sumo.py, to
1e-6 m), and a policy sees in SUMO the states it was trained on. SUMO's gap excludes the
follower's minGap; lqrl adds it back (its d is front to rear).

A controlled vehicle's leader is its closest in-path vehicle, as an ACC's target selection
picks it (`_in_path`): the nearest of its leader in its lane; a vehicle ahead on a neighbouring
lane whose blinker says it is changing into this one, if there is room to let it in (SUMO's
lane changes are instantaneous: a cut-in seen only once it has happened is a leader that
appears at a short gap); and the end of a lane that ends before its route does (an
acceleration lane), as a standing obstacle. Without any within `LOOKAHEAD`, it follows a
virtual leader that far ahead at its allowed speed. A controlled vehicle that reaches its
route's end leaves the batch (its row is idle from then on); one that SUMO teleports, or that
leaves a closed network, is an `InputError`, as is a network SUMO does not load. SUMO's
messages go to `log`, not the
terminal; libsumo is closed however the run ends (an error, Ctrl-C), so no SUMO outlives it.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from torch import Tensor

from lqrl.envs import Plant
from lqrl.envs.vehicle import EgoDraw
from lqrl.errors import InputError, shorten
from lqrl.traffic.networks import Scenario
from lqrl.traffic.platoon import Group, _bound

__all__ = ["LOOKAHEAD", "Driven", "SumoTrace", "cosimulate", "libsumo_module", "sumo_session"]

LOOKAHEAD = 250.0
"""How far ahead [m] a controlled vehicle looks for its leader."""

YIELD_DECEL = 2.0
"""The deceleration [m/s^2] a controlled vehicle accepts to let a merging vehicle in ahead."""

# traci.constants' codes for the variables a step reads (libsumo has the same names).
_SPEED, _ACCEL, _DISTANCE, _LANE, _ALLOWED, _LEADER = 0x40, 0x72, 0x84, 0x51, 0xB7, 0x68
_POSITION = 0x56
_RECORDED = (_SPEED, _ACCEL, _DISTANCE, _LANE)
# getNeighbors' modes (left / right leaders) and the blinker bits of getSignals.
_LEFT_LEADERS, _RIGHT_LEADERS = 0b010, 0b011
_BLINKER_RIGHT, _BLINKER_LEFT = 0b01, 0b10


def libsumo_module() -> Any:
    """libsumo, or an `InputError` saying how to install it."""
    try:
        import libsumo
    except ImportError:
        raise InputError(
            "SUMO is not installed: pip install 'lqrl[sumo]' (eclipse-sumo and libsumo)"
        ) from None
    return libsumo


def _first_error(log: Path) -> str:
    try:
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return "no log"
    errors = [line for line in lines if line.startswith("Error")]
    return (errors or lines[-1:] or ["no message"])[0]


@contextlib.contextmanager
def _quiet_stderr(log: Path) -> Iterator[IO[str]]:
    """File descriptor 2 (where SUMO's C++ code writes its warnings) sent to `log` for the
    block; yields a stream on the terminal's stderr for the progress bar."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(log, "a", encoding="utf-8") as sink:
        os.dup2(sink.fileno(), 2)
        terminal = os.fdopen(os.dup(saved), "w")
        try:
            yield terminal
        finally:
            terminal.flush()
            terminal.close()
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


@contextlib.contextmanager
def sumo_session(
    scenario: Scenario, dt: float, log: Path, seed: int = 0, extra: tuple[str, ...] = ()
) -> Iterator[Any]:
    """libsumo started on the scenario at step `dt` [s] (Euler, collisions warned and
    counted, no teleports of jammed vehicles), SUMO's messages to `log`; closed on leaving
    the block however it is left. A network or route file that does not load is an
    `InputError` naming SUMO's first error."""
    sumo = libsumo_module()
    if sumo.simulation.isLoaded():
        raise InputError("a SUMO simulation is already running in this process")
    command = [
        "sumo",
        "--net-file",
        str(scenario.net),
        "--route-files",
        str(scenario.routes),
        "--step-length",
        repr(dt),
        "--step-method.ballistic",
        "false",
        "--collision.action",
        "warn",
        "--collision.check-junctions",
        "true",
        "--time-to-teleport",
        "-1",
        "--seed",
        str(seed),
        "--no-step-log",
        "true",
        "--duration-log.disable",
        "true",
        "--log",
        str(log),
        *extra,
    ]
    try:
        sumo.start(command)
    except sumo.TraCIException:
        # A start that failed holds nothing to close (closing it crashes libsumo 1.28).
        raise InputError(f"SUMO does not load the network: {shorten(_first_error(log))}") from None
    try:
        yield sumo
    finally:
        sumo.close()


@dataclass(frozen=True)
class Driven:
    """The vehicles lqrl drives: `ids` in row order, the controller `groups` over those rows,
    the plant their commands go through (its limits those of the controllers) and each row's
    vehicle model (None: the plant's nominal one)."""

    ids: tuple[str, ...]
    groups: tuple[Group, ...]
    plant: Plant
    vehicles: EgoDraw | None = None

    def labels(self) -> dict[str, str]:
        """Every controlled id's controller label."""
        out = {}
        for group in self.groups:
            for r in group.rows.tolist():
                out[self.ids[r]] = group.label
        return out


@dataclass
class SumoTrace:
    """What a co-simulation recorded. Per recorded sample (every `every` steps, from step 0),
    flat arrays: the step k, the vehicle's index into `names`, its speed [m/s], acceleration
    [m/s^2], distance driven since departure [m] and lane index into `lanes`. Per step [T]:
    vehicles running, arrived, and the smallest gap of a controlled vehicle [m] (inf: none
    running). The collisions SUMO reported (time [s], collider, victim, kind), the emergency
    stops it counted, and the step dt [s]."""

    dt: float
    every: int
    names: list[str] = field(default_factory=list)
    lanes: list[str] = field(default_factory=list)
    step: list[np.ndarray] = field(default_factory=list)
    vehicle: list[np.ndarray] = field(default_factory=list)
    speed: list[np.ndarray] = field(default_factory=list)
    acceleration: list[np.ndarray] = field(default_factory=list)
    distance: list[np.ndarray] = field(default_factory=list)
    lane: list[np.ndarray] = field(default_factory=list)
    running: list[int] = field(default_factory=list)
    arrived: list[int] = field(default_factory=list)
    controlled_gap: list[float] = field(default_factory=list)
    collisions: list[tuple[float, str, str, str]] = field(default_factory=list)
    emergency_stops: int = 0

    def columns(self) -> dict[str, np.ndarray]:
        """The samples as columns (step, vehicle index, speed, acceleration, distance, lane)."""

        def cat(parts: list[np.ndarray], dtype: Any) -> np.ndarray:
            return np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)

        return {
            "step": cat(self.step, np.int64),
            "vehicle": cat(self.vehicle, np.int64),
            "speed": cat(self.speed, np.float64),
            "acceleration": cat(self.acceleration, np.float64),
            "distance": cat(self.distance, np.float64),
            "lane": cat(self.lane, np.int64),
        }


class _Index:
    """Names to small integers, in order of first sight."""

    def __init__(self, names: list[str]) -> None:
        self.names = names
        self.of: dict[str, int] = {}

    def __call__(self, names: list[str]) -> np.ndarray:
        """The indices [len(names)] of `names`, those not seen before numbered on."""
        of = self.of
        for name in names:
            if name not in of:
                of[name] = len(self.names)
                self.names.append(name)
        return np.array([of[name] for name in names], dtype=np.int64)


class _Controls:
    """The controlled rows' state between steps: the plant state, every group's controller
    and memory, who is running, and the last accelerations (the shield's a_l)."""

    def __init__(self, driven: Driven, dtype: torch.dtype) -> None:
        self.driven, self.dtype = driven, dtype
        self.row = {vid: r for r, vid in enumerate(driven.ids)}
        n = len(driven.ids)
        self.running = torch.zeros(n, dtype=torch.bool)
        self.done = torch.zeros(n, dtype=torch.bool)
        zeros = torch.zeros(max(n, 1), dtype=dtype)
        x0 = driven.plant.dynamics.observe(torch.full_like(zeros, 10.0), zeros, zeros)
        vehicles = None if driven.vehicles is None else driven.vehicles.to(dtype, "cpu")
        # A run without controlled vehicles keeps one idle row: the plant needs a batch.
        self.start_state = driven.plant.initial(x0, vehicles)
        self.state = self.start_state
        self.controllers = [_bound(g.controller) for g in driven.groups]
        self.memories = [
            c.initial_memory(x0[g.rows])
            for c, g in zip(self.controllers, driven.groups, strict=True)
        ]
        self.noise = None if vehicles is None else vehicles.noise
        self.a_lead = zeros.clone()
        self.results: dict[str, dict[int, Any]] = {}
        self.min_gaps: dict[str, float] = {}
        self.last_edge: dict[str, str] = {}
        """Each controlled vehicle's route's last edge (where its lane may end: it arrives)."""
        self.lanes: dict[str, tuple[str, int, int, bool, float]] = {}
        """Per lane id: its edge, its index, its edge's lane count, whether it leads anywhere,
        its length [m] (`_lane`)."""
        self.shielded = 0
        """Vehicle-steps on which the shield changed a command."""

    def min_gap(self, vid: str) -> float:
        """A controlled vehicle's minGap [m], which SUMO's gaps leave out."""
        return self.min_gaps[vid]

    def depart(self, rows: list[int], x: Tensor) -> None:
        """Fresh plant and controller state for the rows that just departed, at states x."""
        if not rows:
            return
        fresh = torch.zeros(len(self.driven.ids), dtype=torch.bool)
        fresh[rows] = True

        def reset(now: Any, start: Any) -> Any:
            if not isinstance(now, Tensor):
                return now
            mask = fresh.reshape(-1, *([1] * (now.dim() - 1)))
            return torch.where(mask, start, now)

        s, s0 = self.state, self.start_state
        self.state = replace(
            s,
            **{
                name: reset(getattr(s, name), getattr(s0, name))
                for name in ("u_prev", "collided", "a", "queue", "bound")
            },
        )
        for i, (controller, group) in enumerate(
            zip(self.controllers, self.driven.groups, strict=True)
        ):
            mine = fresh[group.rows]
            if bool(mine.any()):
                start = controller.initial_memory(x[group.rows])
                keep = mine.reshape(-1, *([1] * (start.dim() - 1)))
                self.memories[i] = torch.where(keep, start, self.memories[i])
        self.running |= fresh

    def command(self, k: int, d: Tensor, v_l: Tensor, v_e: Tensor) -> Tensor:
        """The next speeds [n] in m/s of every row at plant gaps d, lead speeds v_l and own
        speeds v_e (idle rows: anything; they do not move)."""
        plant = self.driven.plant
        state = replace(self.state, d=d, v_l=v_l, v_e=v_e)
        noise = None if self.noise is None else self.noise[min(k, self.noise.shape[0] - 1)]
        x = plant.measure(state, noise)
        u = torch.zeros_like(v_e)
        for i, (controller, group) in enumerate(
            zip(self.controllers, self.driven.groups, strict=True)
        ):
            u_i, self.memories[i] = controller.step(x[group.rows], self.memories[i])
            u[group.rows] = u_i.to(self.dtype)
        move, nxt = plant.advance(state, x, u, self.a_lead, v_l, valid=self.running, noise=noise)
        self.shielded += int(move.shield_active.sum())
        self.state = nxt
        return nxt.v_e


def cosimulate(
    scenario: Scenario,
    driven: Driven,
    steps: int,
    log: Path,
    *,
    seed: int = 0,
    every: int = 1,
    closed: bool = False,
    progress: Callable[[IO[str]], Any] | None = None,
    dtype: torch.dtype = torch.float64,
) -> SumoTrace:
    """Run SUMO on `scenario` for `steps` steps of the plant's dt with `driven` controlled
    (module docstring), recording every vehicle each `every` steps. The first step inserts
    the vehicles departing at 0 (they move from the next one: SUMO inserts after moving), so
    step 0 of the trace is SUMO's state after it. `closed`: no vehicle may leave (the ring).
    `progress(stream)` gives an object with `update(n)` and `close()` drawing on the
    terminal's stderr (SUMO's own stderr goes to `log`)."""
    dt = driven.plant.dt
    trace = SumoTrace(dt=dt, every=every)
    names, lanes = _Index(trace.names), _Index(trace.lanes)
    controls = _Controls(driven, dtype)
    watched = set(driven.ids)
    log.unlink(missing_ok=True)
    with sumo_session(scenario, dt, log, seed) as sumo, _quiet_stderr(log) as terminal:
        bar = progress(terminal) if progress is not None else None
        try:
            for k in range(steps + 1):
                if k:
                    _apply(sumo, controls, k - 1, dt)
                sumo.simulationStep()
                for vid in sumo.simulation.getDepartedIDList():
                    if vid in watched:
                        _take_over(sumo, controls, vid)
                    else:
                        sumo.vehicle.subscribe(vid, _RECORDED)
                _leaving(sumo, controls, watched, closed, k * dt)
                results = sumo.vehicle.getAllSubscriptionResults()
                _departures(controls, results)
                trace.running.append(len(results))
                trace.arrived.append(sumo.simulation.getArrivedNumber())
                for c in sumo.simulation.getCollisions():
                    trace.collisions.append((k * dt, c.collider, c.victim, c.type))
                trace.emergency_stops += sumo.simulation.getEmergencyStoppingVehiclesNumber()
                controls.results = results
                trace.controlled_gap.append(_smallest_gap(controls, results))
                if k % every == 0 and results:
                    rows = list(results.values())
                    values = np.array(
                        [(r[_SPEED], r[_ACCEL], r[_DISTANCE]) for r in rows], dtype=np.float64
                    )
                    trace.step.append(np.full(len(rows), k, dtype=np.int64))
                    trace.vehicle.append(names(list(results)))
                    trace.speed.append(values[:, 0])
                    trace.acceleration.append(values[:, 1])
                    trace.distance.append(values[:, 2])
                    trace.lane.append(lanes([r[_LANE] for r in rows]))
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    return trace


def _take_over(sumo: Any, controls: _Controls, vid: str) -> None:
    """A controlled vehicle that just departed: its variables and leader read every step, its
    speed lqrl's (speed mode 0), its minGap and its route's last edge noted."""
    sumo.vehicle.subscribe(
        vid, (*_RECORDED, _ALLOWED, _LEADER, _POSITION), parameters={_LEADER: LOOKAHEAD}
    )
    sumo.vehicle.setSpeedMode(vid, 0)
    controls.min_gaps[vid] = sumo.vehicle.getMinGap(vid)
    controls.last_edge[vid] = sumo.vehicle.getRoute(vid)[-1]


def _departures(controls: _Controls, results: dict[str, dict[int, Any]]) -> None:
    """Mark the controlled vehicles that appeared this step as running, fresh."""
    new = [r for vid, r in controls.row.items() if vid in results and not controls.running[r]]
    new = [r for r in new if not controls.done[r]]
    if new:
        n = len(controls.driven.ids)
        v = torch.zeros(n, dtype=controls.dtype)
        for r in new:
            v[r] = results[controls.driven.ids[r]][_SPEED]
        x = controls.driven.plant.dynamics.observe(torch.full_like(v, 10.0), v, v)
        controls.depart(new, x)


def _leaving(sumo: Any, controls: _Controls, watched: set[str], closed: bool, t: float) -> None:
    """Controlled vehicles that arrived leave the batch; a teleport, or any leaving on a
    closed network, is an `InputError`."""
    for vid in sumo.simulation.getStartingTeleportIDList():
        if vid in watched:
            raise InputError(f"SUMO teleported controlled vehicle {vid} at t = {t:.2f} s")
    for vid in sumo.simulation.getArrivedIDList():
        if closed:
            raise InputError(
                f"vehicle {vid} left the closed network at t = {t:.2f} s: its route ends; "
                "give it a looped route longer than the run"
            )
        if vid in watched:
            r = controls.row[vid]
            controls.running[r] = False
            controls.done[r] = True


def _lane(sumo: Any, controls: _Controls, lane: str) -> tuple[str, int, int, bool, float]:
    """The lane's edge, its index (SUMO names a lane EDGE_INDEX), its edge's lane count,
    whether it has links on, and its length [m]."""
    found = controls.lanes.get(lane)
    if found is None:
        edge = sumo.lane.getEdgeID(lane)
        found = controls.lanes[lane] = (
            edge,
            int(lane.rsplit("_", 1)[1]),
            sumo.edge.getLaneNumber(edge),
            bool(sumo.lane.getLinks(lane)),
            sumo.lane.getLength(lane),
        )
    return found


def _in_path(
    sumo: Any, controls: _Controls, vid: str, results: dict[str, dict[int, Any]]
) -> tuple[float, float, float]:
    """(gap [m], speed [m/s], acceleration [m/s^2]) of the closest in-path vehicle ahead of
    controlled vehicle `vid` (an ACC's target selection): its leader in its lane, a vehicle
    ahead on a neighbouring lane whose blinker says it is changing into this one (a cut-in),
    or, where this lane ends before the vehicle's route does (an acceleration lane), the
    lane's end as a standing obstacle; the nearest of them. None within `LOOKAHEAD`: a
    virtual leader that far ahead at the allowed speed. Gaps are front to rear (SUMO's plus
    the vehicle's minGap)."""
    mine = results[vid]
    min_gap = controls.min_gap(vid)
    best = (LOOKAHEAD, mine[_ALLOWED], 0.0)
    leader = mine.get(_LEADER)
    if leader is not None and leader[0]:
        ahead = results.get(leader[0])
        if ahead is not None:
            best = (leader[1] + min_gap, ahead[_SPEED], ahead[_ACCEL])
    lane = mine[_LANE]
    edge, index, count, links, length = _lane(sumo, controls, lane)
    if count > 1:
        sides = []
        if index + 1 < count:
            sides.append((_LEFT_LEADERS, _BLINKER_RIGHT))
        if index > 0:
            sides.append((_RIGHT_LEADERS, _BLINKER_LEFT))
        dynamics = controls.driven.plant.dynamics
        for mode, toward in sides:
            for other, gap in sumo.vehicle.getNeighbors(vid, mode):
                ahead = results.get(other)
                if ahead is None or not gap + min_gap < best[0]:
                    continue
                # Let it in only with room to stop behind it comfortably; closer, go first
                # (and it merges behind), or two cars wait for each other.
                closing = max(mine[_SPEED] - ahead[_SPEED], 0.0)
                room = dynamics.d0 / 2 + closing**2 / (2 * YIELD_DECEL)
                if gap + min_gap >= room and sumo.vehicle.getSignals(other) & toward:
                    best = (gap + min_gap, ahead[_SPEED], ahead[_ACCEL])
    if not links and edge != controls.last_edge[vid]:
        end = length - mine[_POSITION]
        if end < best[0]:
            best = (max(end, 0.0), 0.0, 0.0)
    return best


def _leaders(
    sumo: Any, controls: _Controls, results: dict[str, dict[int, Any]], dt: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(plant gaps d, lead speeds, own speeds, allowed speeds) [n] of the controlled rows, the
    lead being each one's closest in-path vehicle (`_in_path`; the module docstring's
    d = gap - dt (v_l - v_e)); idle rows get zeros."""
    rows = torch.nonzero(controls.running).flatten().tolist()
    found = []
    for r in rows:
        vid = controls.driven.ids[r]
        speed, limit = results[vid][_SPEED], results[vid][_ALLOWED]
        gap, lead_speed, lead_accel = _in_path(sumo, controls, vid, results)
        found.append((gap - dt * (lead_speed - speed), lead_speed, speed, limit, lead_accel))
    # One array, then one tensor: a per-element tensor write costs microseconds each.
    table = np.zeros((len(controls.driven.ids), 5))
    if rows:
        table[rows] = found
    columns = torch.from_numpy(table.T.copy()).to(controls.dtype)
    d, v_l, v_e, allowed, a_l = columns.unbind(0)
    controls.a_lead = a_l
    return d, v_l, v_e, allowed


def _smallest_gap(controls: _Controls, results: dict[str, dict[int, Any]]) -> float:
    """The smallest front-to-rear gap [m] SUMO reports for a running controlled vehicle."""
    smallest = float("inf")
    for r in torch.nonzero(controls.running).flatten().tolist():
        vid = controls.driven.ids[r]
        leader = results[vid].get(_LEADER)
        if leader is not None and leader[0] and leader[0] in results:
            smallest = min(smallest, leader[1] + controls.min_gap(vid))
    return smallest


def _apply(sumo: Any, controls: _Controls, k: int, dt: float) -> None:
    """Step k's commands: every running controlled vehicle's next speed set in SUMO."""
    if not bool(controls.running.any()):
        return
    d, v_l, v_e, allowed = _leaders(sumo, controls, controls.results, dt)
    nxt = torch.minimum(controls.command(k, d, v_l, v_e), allowed)
    controls.state = replace(controls.state, v_e=nxt)
    ids = controls.driven.ids
    for r, speed in zip(
        torch.nonzero(controls.running).flatten().tolist(),
        nxt[controls.running].tolist(),
        strict=True,
    ):
        sumo.vehicle.setSpeed(ids[r], speed)
