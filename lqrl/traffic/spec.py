"""Which controller drives which follower, and on which vehicle: the `--controllers` SPEC of
`lqrl platoon`.

A SPEC is a comma-separated list of drivers, each a controller name with optional settings in
brackets and an optional share:

    NAME[KEY=VALUE,...][=SHARE]

- Without shares the list is a pattern repeated down the string: `lqr` (every follower),
  `agent,idm` (alternating, the agent first), `agent,idm,idm` (every third follower automated).
- With a share on every driver (summing to 1), each platoon draws which followers drive which
  (counts by largest remainder, positions at random from the run's seed):
  `lqr=0.7,idm=0.3` (30% human drivers).

Names: zero, pid, cth, lqr (the classical controllers), idm (a human driver,
`lqrl.control.IDM`), followerstopper and pi (Stern et al. 2018's wave dampers,
`lqrl.control.wave`; followerstopper[U=...] sets its desired speed), agent, agent2, ... (the
agents given with --agent, in order). Settings of
any driver's vehicle (`lqrl.envs.vehicle`): tau [s], delay [s], drive_gain, brake_gain (the
actuator), gap [m], v_r, v_e [m/s] (the sensors' noise sigma); of an IDM driver also its
reaction delay `reaction` [s] and its parameters v0 [m/s], T [s], a, b [m/s^2], delta, s0 [m]
(default Treiber et al. 2000). E.g. `agent,idm[reaction=0.6,T=1.2],idm[reaction=0.6]`,
`lqr[tau=0.5],lqr[delay=0.2]` (heterogeneous lags and delays).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import torch

from lqrl.errors import InputError

__all__ = [
    "CLASSICAL",
    "CONTROLLER_SETTINGS",
    "IDM_SETTINGS",
    "LITERATURE",
    "VEHICLE_SETTINGS",
    "Driver",
    "Spec",
    "parse_ranges",
    "parse_spec",
]

CLASSICAL = ("zero", "pid", "cth", "lqr")

VEHICLE_SETTINGS = {
    "tau": (0.0, 5.0),
    "delay": (0.0, 2.0),
    "drive_gain": (0.01, 5.0),
    "brake_gain": (0.01, 5.0),
    "gap": (0.0, 10.0),
    "v_r": (0.0, 10.0),
    "v_e": (0.0, 10.0),
}
"""A vehicle's settings and their allowed ranges (those of `lqrl robustness --mismatch`)."""

IDM_SETTINGS = {
    "reaction": (0.0, 5.0),
    "v0": (1.0, 100.0),
    "T": (0.1, 10.0),
    "a": (0.1, 10.0),
    "b": (0.1, 10.0),
    "delta": (0.5, 10.0),
    "s0": (0.0, 20.0),
}
"""An IDM driver's settings and their allowed ranges."""

LITERATURE = ("followerstopper", "pi")
"""The wave-damping controllers of Stern et al. 2018 (`lqrl.control.wave`)."""

FOLLOWERSTOPPER_SETTINGS = {"U": (0.1, 60.0)}
"""The FollowerStopper's desired speed U [m/s]."""

CONTROLLER_SETTINGS = {"idm": IDM_SETTINGS, "followerstopper": FOLLOWERSTOPPER_SETTINGS}
"""The settings that change a controller (not its vehicle), by controller name."""

_AGENT = re.compile(r"agent(\d*)$")


@dataclass(frozen=True)
class Driver:
    """One driver of a SPEC: the controller `name`, its `settings` ((key, value) pairs, sorted)
    and its `share` (None in a pattern)."""

    name: str
    settings: tuple[tuple[str, float], ...] = ()
    share: float | None = None

    @property
    def label(self) -> str:
        """The driver as written, less its share: 'idm[reaction=0.6]'."""
        if not self.settings:
            return self.name
        return f"{self.name}[{','.join(f'{k}={v:g}' for k, v in self.settings)}]"

    @property
    def agent(self) -> int | None:
        """The index of the --agent it names (agent: 0, agent2: 1, ...), None for another."""
        found = _AGENT.match(self.name)
        if found is None:
            return None
        return int(found.group(1) or 1) - 1

    def controller_settings(self) -> dict[str, float]:
        """The settings that make its controller (the IDM's)."""
        own = CONTROLLER_SETTINGS.get(self.name, {})
        return {k: v for k, v in self.settings if k in own}

    def vehicle_settings(self) -> dict[str, float]:
        """The settings of its vehicle (`VEHICLE_SETTINGS`)."""
        return {k: v for k, v in self.settings if k in VEHICLE_SETTINGS}

    @property
    def controller_key(self) -> tuple[str, tuple[tuple[str, float], ...]]:
        """Drivers with the same key share one controller."""
        return self.name, tuple(sorted(self.controller_settings().items()))


@dataclass(frozen=True)
class Spec:
    """A parsed SPEC (module docstring)."""

    text: str
    drivers: tuple[Driver, ...]

    @property
    def shares(self) -> bool:
        return self.drivers[0].share is not None

    def assign(self, followers: int, platoons: int, generator: torch.Generator) -> list[Driver]:
        """The driver of every follower of `platoons` platoons of `followers`, by row
        (`lqrl.traffic.Platoons.row`: position-major); shares draw from `generator`."""
        if not self.shares:
            pattern = [self.drivers[i % len(self.drivers)] for i in range(followers)]
            return [pattern[i] for i in range(followers) for _ in range(platoons)]
        counts = _largest_remainder(followers, [d.share or 0.0 for d in self.drivers])
        pool = [d for d, count in zip(self.drivers, counts, strict=True) for _ in range(count)]
        by_platoon = []
        for _ in range(platoons):
            order = torch.randperm(followers, generator=generator).tolist()
            by_platoon.append([pool[j] for j in order])
        return [by_platoon[p][i] for i in range(followers) for p in range(platoons)]


def _largest_remainder(total: int, weights: list[float]) -> list[int]:
    exact = [total * w for w in weights]
    counts = [math.floor(e + 1e-9) for e in exact]
    order = sorted(range(len(exact)), key=lambda i: counts[i] - exact[i])
    for i in order[: total - sum(counts)]:
        counts[i] += 1
    return counts


def _split(text: str) -> list[str]:
    """The SPEC's drivers: split on commas outside brackets."""
    parts, depth, current = [], 0, ""
    for char in text:
        if char == "[":
            depth += 1
        elif char == "]":
            depth -= 1
            if depth < 0:
                raise InputError(f"--controllers {text!r}: a ']' without its '['")
        if char == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += char
    if depth:
        raise InputError(f"--controllers {text!r}: a '[' without its ']'")
    return [*parts, current]


def _number(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise InputError(f"--controllers {spec!r}: {what} must be a number, got {text!r}")
    return value


def _driver(part: str, spec: str) -> Driver:
    item = part.strip()
    found = re.fullmatch(r"([A-Za-z0-9_]+)(?:\[(.*)\])?(?:=(.*))?", item, flags=re.DOTALL)
    if not item or found is None:
        raise InputError(
            f"--controllers {spec!r}: expected NAME[KEY=VALUE,...][=SHARE], got {item!r}"
        )
    name, inside, share_text = found.groups()
    if name not in (*CLASSICAL, "idm", *LITERATURE) and _AGENT.match(name) is None:
        raise InputError(
            f"--controllers {spec!r}: unknown controller {name!r} (choose from "
            f"{', '.join((*CLASSICAL, 'idm', *LITERATURE))}, agent, agent2, ...)"
        )
    allowed = {**VEHICLE_SETTINGS, **CONTROLLER_SETTINGS.get(name, {})}
    settings: dict[str, float] = {}
    for pair in [] if inside is None else inside.split(","):
        key, sep, value = (s.strip() for s in pair.partition("="))
        if not sep or key not in allowed:
            raise InputError(
                f"--controllers {spec!r}: {name} takes KEY=VALUE settings of "
                f"{', '.join(allowed)}, got {pair.strip()!r}"
            )
        if key in settings:
            raise InputError(f"--controllers {spec!r}: {name}'s {key} is given twice")
        number = _number(value, f"{name}'s {key}", spec)
        low, high = allowed[key]
        if not low <= number <= high:
            raise InputError(
                f"--controllers {spec!r}: {name}'s {key} must lie in [{low:g}, {high:g}], "
                f"got {number:g}"
            )
        settings[key] = number
    share = None
    if share_text is not None:
        share = _number(share_text, f"{name}'s share", spec)
        if not 0 < share <= 1:
            raise InputError(f"--controllers {spec!r}: a share must lie in (0, 1], got {share:g}")
    return Driver(name, tuple(sorted(settings.items())), share)


def parse_spec(text: str) -> Spec:
    """The SPEC `text` (module docstring); anything malformed is one line naming it and what
    is allowed (`InputError`)."""
    drivers = tuple(_driver(part, text) for part in _split(text))
    with_share = [d.share is not None for d in drivers]
    if any(with_share) and not all(with_share):
        raise InputError(
            f"--controllers {text!r}: give a share to every driver (NAME=SHARE) or to none"
        )
    if all(with_share):
        total = sum(d.share or 0.0 for d in drivers)
        if abs(total - 1.0) > 1e-6:
            raise InputError(f"--controllers {text!r}: the shares must sum to 1, got {total:g}")
        labels = [d.label for d in drivers]
        if len(set(labels)) != len(labels):
            raise InputError(f"--controllers {text!r}: a driver is given two shares")
    return Spec(text, drivers)


def parse_ranges(text: str) -> dict[str, tuple[float, float]]:
    """--mismatch 'tau=0.2:0.5,delay=0:0.2,brake_gain=0.8:1.0': ranges each follower's vehicle
    draws its settings from (uniformly, `VEHICLE_SETTINGS`' names and bounds); a setting a
    driver gives in the SPEC wins over the draw. Anything malformed is one line naming it."""
    ranges: dict[str, tuple[float, float]] = {}
    for part in (p.strip() for p in text.split(",")):
        name, sep, bounds = (s.strip() for s in part.partition("="))
        if not sep or name not in VEHICLE_SETTINGS:
            raise InputError(
                f"--mismatch: expected AXIS=LO:HI with an axis of {', '.join(VEHICLE_SETTINGS)}, "
                f"got {part!r}"
            )
        if name in ranges:
            raise InputError(f"--mismatch: {name} is given twice")
        low_text, colon, high_text = bounds.partition(":")
        try:
            low, high = float(low_text), float(high_text)
        except ValueError:
            low = high = math.nan
        if not colon or not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise InputError(f"--mismatch {name}: expected LO:HI with LO < HI, got {bounds!r}")
        allowed = VEHICLE_SETTINGS[name]
        if not allowed[0] <= low < high <= allowed[1]:
            raise InputError(
                f"--mismatch {name}: the range must lie in [{allowed[0]:g}, {allowed[1]:g}], "
                f"got {low:g}:{high:g}"
            )
        ranges[name] = (low, high)
    return ranges
