"""Writing outputs whole or not at all, and run folders that protect what they hold.

Files: every output is written under a temporary name beside its target and renamed onto it
(`atomic_path`); files that belong together are renamed together after all of them are complete
(`write_together`). Temporary names start with `.lqrl-`, so a folder's leftovers from a killed
process are recognisable and removed by the next command that opens it.

Run folders (`open_run`): the folder `--out` names holds one run of one kind (train, simulate,
population, compare, policy-map, demo), recorded in its manifest `lqrl-run.json`. A command

- refuses a folder that holds another kind of run, or files lqrl did not write;
- refuses a folder that already holds a run of its kind unless asked to replace it
  (`--overwrite`) or, for training, to continue it (`--resume`);
- holds an exclusive lock on the folder while it writes, so a second command on the same folder
  at the same time is refused instead of mixing the two;
- replaces a run only once the new one is complete (`RunFolder.staged`): a failure or Ctrl-C
  before that leaves the previous run as it was, and a new folder that never received a complete
  result is removed again.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from lqrl.errors import InputError

__all__ = [
    "KNOWN_FILES",
    "MANIFEST",
    "TEMP_PREFIX",
    "RunFolder",
    "Stage",
    "atomic_path",
    "check_outside",
    "open_run",
    "write_json",
    "write_together",
]

TEMP_PREFIX = ".lqrl-"
"""The start of every temporary name lqrl writes."""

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
    when opened (`found`: a kind, "other" for files lqrl did not write, or None when empty) and
    the entries of that earlier run."""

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
        write_json({"kind": self.kind, "entries": names}, self.path / MANIFEST)
        self.committed = True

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
            for name in self.previous:
                _remove(self.path / name)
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


def _what_it_holds(folder: Path) -> tuple[str | None, list[str]]:
    """(kind, entries) of the run in `folder`: from its manifest, else recognised by the files
    a run of that kind writes; ("other", []) for files lqrl did not write, (None, []) if empty."""
    names = {p.name for p in folder.iterdir() if not p.name.startswith(TEMP_PREFIX)}
    if not names:
        return None, []
    manifest = folder / MANIFEST
    if manifest.is_file():
        try:
            recorded = json.loads(manifest.read_text(encoding="utf-8"))
            kind, entries = recorded["kind"], recorded["entries"]
        except (OSError, ValueError, KeyError, TypeError):
            return "other", []
        if kind in KNOWN_FILES and isinstance(entries, list):
            return kind, [str(e) for e in entries if str(e) in names] + [MANIFEST]
        return "other", []
    demo = folder / "default" / "agent.pt"
    for kind, signature in (("demo", demo), ("train", folder / "agent.pt")):
        if signature.exists():
            return kind, [name for name in KNOWN_FILES[kind] if name in names]
    for kind, first in (("simulate", "simulation_log.csv"), ("compare", "comparison.md")):
        if first in names:
            return kind, [name for name in KNOWN_FILES[kind] if name in names]
    return "other", []


@contextlib.contextmanager
def open_run(
    out: str | Path, kind: str, *, overwrite: bool = False, resume: bool = False
) -> Iterator[RunFolder]:
    """Open the run folder `out` for a run of `kind`, creating it when missing, locked against
    other lqrl commands until the block ends (see the module docstring for what is refused).

    `overwrite`: a run of the same kind may be replaced (through `RunFolder.staged`, once the
    new one is complete); `resume`: the folder must hold a run of this kind, to be continued.
    On failure, a folder this call created is removed again unless a run was committed in it.
    """
    out = Path(out)
    label = f"--out {out}"
    if any(p.exists() and not p.is_dir() for p in (out, *out.parents)):
        raise InputError(f"{label}: a file stands where the run's folder would be")
    created = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as err:
        raise InputError(f"{label}: cannot create the folder ({err.strerror or err})") from None
    run: RunFolder | None = None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(
                f"{label}: another lqrl command is writing this folder now; wait for it or "
                "choose another --out"
            ) from None
        # Under the lock no live writer owns these: they are a killed process's leftovers.
        for stale in out.glob(f"{TEMP_PREFIX}*"):
            _remove(stale)
        found, entries = _what_it_holds(out)
        _check(label, kind, found, overwrite=overwrite, resume=resume)
        run = RunFolder(out, kind, found, entries)
        yield run
    finally:
        os.close(fd)
        if created and (run is None or not run.committed):
            # The outermost folder this call made holds nothing but what it made.
            shutil.rmtree(created[-1], ignore_errors=True)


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
