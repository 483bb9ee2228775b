"""Writing outputs whole or not at all, and run folders that own only what they made.

Files: every output is written under a temporary name beside its target and renamed onto it
(`atomic_path`); files that belong together are renamed together after all of them are complete
(`write_together`). Temporary names are `.lqrl-<12 hex digits>.tmp[.suffix]` (`TEMP_NAME`), so a
folder's leftovers from a killed process are recognisable and removed by the next command that
opens it as a run folder.

Run folders (`open_run`): the folder `--out` names holds one run of one kind (train, simulate,
population, compare, policy-map, demo, ...), recorded in its manifest `lqrl-run.json`, whose
entries must be files that kind writes (`KNOWN_FILES`, a population's `seed-K` members, a
demo's runs, a sweep's trials). A command

- refuses a folder that holds another kind of run, files lqrl did not write, or a manifest
  naming anything its kind does not write, before it touches anything in it;
- refuses a folder that already holds a run of its kind unless asked to replace it
  (`--overwrite`) or, for training, to continue it (`--resume`); a run it would replace must be
  lqrl's through and through (a member folder holding a user's file is refused up front);
- holds an exclusive lock on the folder while it writes, and on the run folder that lists it
  as an entry (a population's member is locked with its population), so a second command on
  the same folder at the same time is refused instead of mixing the two; only under the lock,
  and only once the folder is known to be lqrl's, are a killed process's leftovers removed;
- replaces a run only once the new one is complete (`RunFolder.staged`): a failure, Ctrl-C or
  SIGTERM before that leaves the previous run as it was; of a folder it created, it removes
  again only what it wrote there and the folders it created while they are empty, so a file
  someone else put there meanwhile, or another run beside it, stays.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictStr

from lqrl.errors import InputError, shorten
from lqrl.inputs import read_json
from lqrl.limits import FILE_BYTES

__all__ = [
    "KNOWN_FILES",
    "MANIFEST",
    "TEMP_NAME",
    "TEMP_PREFIX",
    "Manifest",
    "RunFolder",
    "Stage",
    "atomic_path",
    "check_outside",
    "open_run",
    "read_manifest",
    "remove_run",
    "trial_kind",
    "write_json",
    "write_together",
]

TEMP_PREFIX = ".lqrl-"
"""The start of every temporary name lqrl writes."""

TEMP_NAME = re.compile(r"\.lqrl-[0-9a-f]{12}\.tmp(\.[A-Za-z0-9]+)?")
"""Every temporary name lqrl writes (`_temporary`), and nothing else."""

MANIFEST = "lqrl-run.json"
"""The file in a run folder that says what it holds: {"kind": ..., "entries": [...]}."""

KNOWN_FILES = {
    "train": ("agent.pt", "agent.npy", "training_log.csv", "config.json"),
    "population": ("population.csv", "population.md"),
    "sweep": ("trials", "sweep.csv", "sweep.md", "sweep.png", "sweep.json"),
    "simulate": (
        "simulation_log.csv",
        "simulation_plots.png",
        "simulation_run.mp4",
        "metrics.json",
        "config.json",
    ),
    "compare": (
        "comparison.md",
        "comparison.csv",
        "comparison.png",
        "comparison_seeds.md",
        "comparison_seeds.csv",
    ),
    "policy-map": ("policy_map.png", "policy_map.csv", "config.json"),
    "verify": ("certificate.json", "certificate.png", "config.json"),
    "margins": ("margins.json", "margins.csv", "margins.png", "config.json"),
    "platoon": (
        "platoon.md",
        "platoon.json",
        "pairs.csv",
        "vehicles.csv",
        "time_space.png",
        "spacing.png",
        "gamma.png",
        "platoon.mp4",
        "config.json",
    ),
    "traffic": (
        "traffic.md",
        "traffic.json",
        "trajectories.csv",
        "time_space.png",
        "sumo.log",
        "config.json",
    ),
    "robustness": (
        "robustness.csv",
        "robustness.md",
        "robustness.png",
        "mismatch.png",
        "config.json",
    ),
    "baseline": (
        "model.zip",
        "obs_norm.json",
        "learning_curve.csv",
        "baseline.json",
        "config.json",
    ),
    "demo": (
        "paper",
        "default",
        "mlp",
        "sim-paper",
        "sim-default",
        "comparison.md",
        "comparison.csv",
        "comparison.png",
    ),
}
"""What each kind of run writes; how a folder written before manifests existed is recognised."""

SUBRUNS = {
    "demo": {"paper": "train", "default": "train", "mlp": "train"}
    | {"sim-paper": "simulate", "sim-default": "simulate"},
    "sweep": {"trials": "trials"},
}
"""The entries of a kind that are folders, and the kind of run each holds; a population's
`seed-K` entries are training runs, a sweep's trials folder holds populations (or, of a traffic
sweep, traffic runs) by key."""

MEMBER = re.compile(r"seed-(0|[1-9][0-9]*)")
"""A population's member folder."""

TRIAL = re.compile(r"[0-9a-f]{12}")
"""A sweep's trial folder (the hash of its config and seeds)."""


def trial_kind(folder: Path) -> str:
    """The kind of run a sweep's trial folder holds: a traffic run (its report is there) or a
    population."""
    return "traffic" if (folder / "traffic.json").exists() else "population"


MAX_ENTRIES = 70_000
"""The most entries a manifest may name (a population of `lqrl.limits.MAX_SEEDS` members)."""


def _entry_kind(kind: str, name: str) -> str | None:
    """The kind of run the entry `name` of a `kind` run holds when it is a folder (None: a
    file)."""
    if kind == "population" and MEMBER.fullmatch(name):
        return "train"
    return SUBRUNS.get(kind, {}).get(name)


def _writes(kind: str, name: str) -> bool:
    """Whether a run of `kind` writes an entry named `name`."""
    return name in KNOWN_FILES[kind] or _entry_kind(kind, name) is not None


class Manifest(BaseModel):
    """lqrl-run.json: the kind of run a folder holds and the entries it wrote."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal[tuple(KNOWN_FILES)]  # type: ignore[valid-type]
    entries: list[StrictStr] = Field(max_length=MAX_ENTRIES)


def read_manifest(folder: Path) -> Manifest:
    """The manifest of the run folder `folder`, read and validated (`lqrl.inputs`), every
    entry one its kind writes; anything else is an `InputError` naming the file."""
    path = folder / MANIFEST
    manifest = read_json(path, "run manifest", FILE_BYTES["json"], Manifest)
    foreign = [e for e in manifest.entries if not _writes(manifest.kind, e)]
    if foreign:
        raise InputError(
            f"{path}: names {', '.join(map(repr, foreign[:3]))}, which a {manifest.kind} run "
            "never writes (a damaged or foreign manifest)"
        )
    return manifest


def _temporary(folder: Path, suffix: str = "") -> Path:
    return folder / f"{TEMP_PREFIX}{uuid.uuid4().hex[:12]}.tmp{suffix}"


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it onto `path`, else remove it.

    The temporary name keeps the target's suffix, so writers that pick a format from the
    extension (matplotlib, ffmpeg) still do; being in the same folder makes the rename atomic.
    The writer creates the file itself, so it gets the usual permissions (not mkstemp's 0600).
    """
    path = Path(path)
    tmp = _temporary(path.parent, path.suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_together(folder: Path, writers: Mapping[str, Callable[[Path], None]]) -> None:
    """Write each file of `writers` (name -> function writing to a given path) under a
    temporary name in `folder`, then rename them all into place: either every file is the new
    one or, when a write fails, every file is as it was. A failed write is an `InputError`
    naming the file."""
    temps: dict[str, Path] = {}
    try:
        for name, write in writers.items():
            temps[name] = _temporary(folder, Path(name).suffix)
            try:
                write(temps[name])
            except (OSError, RuntimeError) as err:
                # torch.save reports a failed write (a full disk) as a RuntimeError.
                reason = err.strerror if isinstance(err, OSError) else str(err).split(".")[0]
                raise InputError(f"{folder / name}: cannot write ({reason or err})") from None
        for name, tmp in temps.items():
            os.replace(tmp, folder / name)
    finally:
        for tmp in temps.values():
            tmp.unlink(missing_ok=True)


def write_json(values: Mapping[str, Any], path: str | Path) -> Path:
    """Write `values` as an indented JSON object to `path` atomically; returns `path`."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(dict(values), indent=2) + "\n", encoding="utf-8")
    return path


def check_outside(out: str | Path, inputs: Iterable[str | Path | None]) -> None:
    """Refuse (`InputError`) an input file inside the run folder `out`: a run never writes over
    what it reads."""
    folder = Path(out).resolve()
    for given in inputs:
        if given is None:
            continue
        path = Path(given).resolve()
        if path == folder or folder in path.parents:
            raise InputError(
                f"--out {out}: would write over the input {given}; choose another --out"
            )


class RunFolder:
    """An open run folder (`open_run`): its path, the kind of run written into it, what it held
    when opened (`found`: a kind, or None when empty) and the entries of that earlier run."""

    def __init__(self, path: Path, kind: str, found: str | None, entries: list[str]) -> None:
        self.path = path
        self.kind = kind
        self.found = found
        self.previous = entries
        self.committed = False

    def commit(self, entries: Iterable[str]) -> None:
        """Record `entries` as the folder's run (the manifest), marking the run complete enough
        to keep."""
        names = sorted(set(entries) | set(self.previous if self.found == self.kind else ()))
        names = [name for name in names if name != MANIFEST]
        write_json({"kind": self.kind, "entries": names}, self.path / MANIFEST)
        self.committed = True

    def replaceable(self, names: Iterable[str] | None = None) -> None:
        """Refuse (`InputError`) to replace the earlier run (or its entries `names`) where one of
        its folders holds anything lqrl did not write there: replacing it would delete that."""
        for name in self.previous if names is None else names:
            foreign = _foreign(self.path / name, _entry_kind(self.kind, name))
            if foreign is not None:
                raise InputError(
                    f"--out {shorten(str(self.path))}: {shorten(str(foreign))} is not a file the "
                    f"earlier {self.kind} run wrote; move it away to replace the run, or choose "
                    "another --out"
                )

    def remove(self, names: Iterable[str]) -> None:
        """Remove the entries `names` of the earlier run, once each is checked to be lqrl's."""
        names = list(names)
        self.replaceable(names)
        for name in names:
            _remove(self.path / name)

    @contextlib.contextmanager
    def staged(self) -> Iterator[Stage]:
        """Yield an empty staging folder inside the run folder; on success replace the earlier
        run's entries with the staged ones and commit, on failure, Ctrl-C or `Stage.discard`
        remove the stage and leave the earlier run as it was."""
        stage = Stage(_temporary(self.path))
        stage.path.mkdir()
        try:
            yield stage
            if stage.discarded:
                return
            fresh = sorted(p.name for p in stage.path.iterdir())
            self.remove(name for name in self.previous if name != MANIFEST)
            for name in fresh:
                os.replace(stage.path / name, self.path / name)
            self.previous = []
            self.commit(fresh)
        except OSError as err:
            raise InputError(f"--out {self.path}: cannot write ({err.strerror or err})") from None
        finally:
            shutil.rmtree(stage.path, ignore_errors=True)


class Stage:
    """A staging folder (`RunFolder.staged`): write into `path`; `discard()` drops it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.discarded = False

    def discard(self) -> None:
        """Keep the earlier run: the stage is removed instead of replacing it."""
        self.discarded = True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _foreign(path: Path, kind: str | None) -> Path | None:
    """The first path at or below the entry `path` that lqrl did not write there, or None:
    an entry that is a file (`kind` None) must be one, an entry that is a folder must hold a
    run of `kind` (`trials`: populations or traffic runs by key) and nothing but its entries and
    leftovers."""
    if not path.exists() and not path.is_symlink():
        return None
    is_folder = path.is_dir() and not path.is_symlink()
    if kind is None or not is_folder:
        return path if is_folder or kind is not None else None
    children = [p for p in path.iterdir() if not TEMP_NAME.fullmatch(p.name)]
    if kind == "trials":
        for child in children:
            if not TRIAL.fullmatch(child.name):
                return child
            inner = _foreign(child, trial_kind(child))
            if inner is not None:
                return inner
        return None
    try:
        found, entries = _what_it_holds(path)
    except InputError:
        return path / MANIFEST
    if found is None:
        return None
    if found != kind:
        return path
    for child in children:
        if child.name == MANIFEST:
            continue
        if child.name not in entries:
            return child
        inner = _foreign(child, _entry_kind(kind, child.name))
        if inner is not None:
            return inner
    return None


def _what_it_holds(folder: Path) -> tuple[str | None, list[str]]:
    """(kind, entries) of the run in `folder`: from its manifest (`read_manifest`), else
    recognised by the files a run of that kind writes (a population by member folders that
    hold training runs); ("other", []) for files lqrl did not write, (None, []) if empty but
    for leftovers. A damaged or forged manifest is an `InputError`."""
    names = {p.name for p in folder.iterdir() if not TEMP_NAME.fullmatch(p.name)}
    if not names:
        return None, []
    if MANIFEST in names:
        manifest = read_manifest(folder)
        return manifest.kind, [e for e in manifest.entries if e in names] + [MANIFEST]
    demo = folder / "default" / "agent.pt"
    for kind, signature in (("demo", demo), ("train", folder / "agent.pt")):
        if signature.exists():
            return kind, [name for name in KNOWN_FILES[kind] if name in names]
    for kind, first in (("simulate", "simulation_log.csv"), ("compare", "comparison.md")):
        if first in names:
            return kind, [name for name in KNOWN_FILES[kind] if name in names]
    # A population killed while writing its first checkpoints: members, no manifest yet.
    members = [name for name in names if MEMBER.fullmatch(name)]
    if members and all(
        name in KNOWN_FILES["population"]
        or (
            name in members
            and (folder / name).is_dir()
            and _what_it_holds(folder / name)[0] in ("train", None)
        )
        for name in names
    ):
        return "population", sorted(names)
    return "other", []


def _owner(out: Path) -> Path | None:
    """The run folder that lists `out` as one of its entries (a population of its member), if
    any."""
    parent = out.parent
    if not (parent / MANIFEST).is_file():
        return None
    try:
        manifest = read_manifest(parent)
    except InputError:
        return None
    return parent if out.name in manifest.entries else None


def _lock(folder: Path, label: str, message: str) -> int:
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as err:
        raise InputError(f"{label}: cannot open the folder ({err.strerror or err})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise InputError(f"{label}: {message}") from None
    return fd


def _check_path(out: Path, label: str) -> None:
    for path in (out, *out.parents):
        if path.is_symlink() and not path.exists():
            raise InputError(
                f"{label}: {shorten(str(path))} is a symbolic link to "
                f"{shorten(os.readlink(path))}, which does not exist; give a folder"
            )
        if path.exists() and not path.is_dir():
            where = "" if path == out else f" ({shorten(str(path))})"
            raise InputError(f"{label}: a file stands where the run's folder would be{where}")


def _clear(out: Path, kind: str) -> None:
    """Remove what a run of `kind` wrote into the folder `out`, which it created: its files,
    its members and leftovers, each only where it is lqrl's; anything else stays."""
    for child in out.iterdir():
        if TEMP_NAME.fullmatch(child.name):
            _remove(child)
        elif child.name == MANIFEST or _writes(kind, child.name):
            if _foreign(child, _entry_kind(kind, child.name)) is None:
                _remove(child)


@contextlib.contextmanager
def open_run(
    out: str | Path,
    kind: str,
    *,
    overwrite: bool = False,
    resume: bool = False,
    extend: bool = False,
) -> Iterator[RunFolder]:
    """Open the run folder `out` for a run of `kind`, creating it when missing, locked against
    other lqrl commands until the block ends (see the module docstring for what is refused).

    `overwrite`: a run of the same kind may be replaced (through `RunFolder.staged`, once the
    new one is complete); `resume`: the folder must hold a run of this kind, to be continued;
    `extend`: the folder may be empty or hold a run of this kind, which the run continues in
    place (a sweep, which decides itself what `overwrite` means to it).
    On failure, of a folder this call created it removes what the run wrote and the folders it
    created while empty, unless a run was committed in it.
    """
    out = Path(out)
    label = f"--out {shorten(str(out))}"
    _check_path(out, label)
    created = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"{label}: cannot create the folder ({err.strerror or err})") from None
    run: RunFolder | None = None
    locks: list[int] = []
    try:
        busy = (
            "another lqrl command is writing this folder now; wait for it or choose another --out"
        )
        locks.append(_lock(out, label, busy))
        owner = _owner(out)
        if owner is not None:
            locks.append(
                _lock(
                    owner,
                    label,
                    f"belongs to the run in {shorten(str(owner))}, which another lqrl command "
                    "is writing now; wait for it",
                )
            )
        if not os.access(out, os.W_OK | os.X_OK):
            raise InputError(f"{label}: cannot write (permission denied)")
        try:
            found, entries = _what_it_holds(out)
        except InputError as err:
            raise InputError(f"{label}: {err}; choose another --out") from None
        _check(label, kind, found, overwrite=overwrite or extend, resume=resume)
        run = RunFolder(out, kind, found, entries)
        if found == kind and overwrite and not extend:
            run.replaceable()
        # Under the lock, in a folder known to be lqrl's, no live writer owns these: they are a
        # killed process's leftovers.
        for stale in out.iterdir():
            if TEMP_NAME.fullmatch(stale.name):
                _remove(stale)
        yield run
    finally:
        if created and locks and (run is None or not run.committed):
            # Still under the lock: no other lqrl command writes here meanwhile.
            with contextlib.suppress(OSError):
                _clear(out, kind)
            for folder in created:  # innermost first; one that holds anything stays
                try:
                    folder.rmdir()
                except OSError:
                    break
        for fd in locks:
            os.close(fd)


def remove_run(folder: Path, kind: str) -> None:
    """Remove the run folder `folder` of `kind` whole, once checked to hold nothing lqrl did not
    write there (else an `InputError` naming what it holds)."""
    foreign = _foreign(folder, kind)
    if foreign is not None:
        raise InputError(
            f"{shorten(str(folder))}: holds {shorten(str(foreign))}, which lqrl did not write; "
            "move it away to remove the run"
        )
    _remove(folder)


def _check(label: str, kind: str, found: str | None, *, overwrite: bool, resume: bool) -> None:
    if found == "other":
        raise InputError(f"{label}: holds files lqrl did not write; choose a new or empty folder")
    if found is not None and found != kind:
        raise InputError(f"{label}: holds a {found} run; a {kind} run goes in its own folder")
    if resume:
        if found is None:
            raise InputError(f"{label}: holds no {kind} run to resume")
        return
    if found == kind and not overwrite:
        more = "--resume to continue it, " if kind == "train" else ""
        raise InputError(
            f"{label}: already holds a {kind} run; pass {more}--overwrite to replace it, or "
            "choose another --out"
        )
