"""The docs' figures: each docs/*.png from one recipe, and the manifest that says when one is stale.

    .venv/bin/python benchmarks/figures.py                     # the fast figures (make figures)
    .venv/bin/python benchmarks/figures.py --slow              # every figure (make figures SLOW=1)
    .venv/bin/python benchmarks/figures.py --only policy_map   # some (make figures ONLY=...)
    .venv/bin/python benchmarks/figures.py --check             # name the stale images, exit 1

`RECIPES` is the one table: per image the lqrl commands that draw it (run in order from the
repository root, into runs/figures/), the file the last one writes, the source files its drawing
code lives in, and whether it is slow (minutes of training or sweeps: only with --slow). A
recipe that needs the default agent trains it first (`PREREQUISITES`). Each regenerated image
is copied into docs/ with a 256-colour palette (`compact`) and recorded in docs/figures.json
with the SHA-256 of its recipe, of each of its sources and of the image itself; `stale`
compares them with the files as they are now, which is what tests/test_figures.py asserts (no
figure is drawn there).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = "docs"
MANIFEST = "docs/figures.json"
WORK = "runs/figures"
"""Where the recipes write (ignored by git); only the images are copied out."""


@dataclass(frozen=True)
class Recipe:
    """How one docs image is drawn: `commands` (shell syntax, `lqrl` and `python` as on the
    docs' command lines) run in order from the repository root, the last one writing
    `output`; `sources` the files of the code that draws it (relative to the root); `needs`
    names in `PREREQUISITES`; `slow` when it takes more than a few minutes on 2 cores;
    `broken` why the recipe cannot run today (it is skipped, and its image kept)."""

    commands: tuple[str, ...]
    output: str
    sources: tuple[str, ...]
    needs: tuple[str, ...] = ()
    slow: bool = False
    broken: str | None = None

    def text(self) -> str:
        """The recipe as the docs quote it: its prerequisites' commands, then its own."""
        before = [PREREQUISITES[name][0] for name in self.needs]
        return "\n".join([*before, *self.commands])


PREREQUISITES = {
    "agent": (f"lqrl train --out {WORK}/default --overwrite", f"{WORK}/default/agent.pt"),
}
"""What several recipes share, by name: (command, the file it writes)."""

AGENT = f"{WORK}/default"

RECIPES: dict[str, Recipe] = {
    "simulation_plots.png": Recipe(
        commands=(
            f"lqrl simulate --agent {AGENT} --overlay lqr --no-video --out {WORK}/sim-agent "
            "--overwrite",
        ),
        output=f"{WORK}/sim-agent/simulation_plots.png",
        sources=("lqrl/results/plots.py", "lqrl/sim/run.py"),
        needs=("agent",),
    ),
    "frame.png": Recipe(
        commands=(
            f"lqrl simulate --controller lqr --out {WORK}/sim --overwrite",
            "python -c \"import imageio.v2 as iio; iio.imwrite('runs/figures/frame.png', "
            "iio.get_reader('runs/figures/sim/simulation_run.mp4').get_data(300))\"",
        ),
        output=f"{WORK}/frame.png",
        sources=("lqrl/envs/render.py", "lqrl/sim/video.py", "lqrl/sim/run.py"),
    ),
    "policy_map.png": Recipe(
        commands=(f"lqrl policy-map --agent {AGENT} --out {WORK}/map --overwrite",),
        output=f"{WORK}/map/policy_map.png",
        sources=("lqrl/results/policy_map.py",),
        needs=("agent",),
    ),
    "certificate.png": Recipe(
        commands=(f"lqrl verify --agent {AGENT} --plot --out {WORK}/verify --overwrite",),
        output=f"{WORK}/verify/certificate.png",
        sources=("lqrl/results/certificate.py",),
        needs=("agent",),
    ),
    "mismatch.png": Recipe(
        commands=(
            f"lqrl robustness --agent {AGENT} --mismatch tau=0:0.5,delay=0:0.2,brake_gain=0.8:1.0 "
            f"--out {WORK}/mismatch --overwrite",
        ),
        output=f"{WORK}/mismatch/mismatch.png",
        sources=("lqrl/robustness.py", "lqrl/mismatch.py"),
        needs=("agent",),
    ),
    "platoon_time_space.png": Recipe(
        commands=(
            'lqrl platoon --followers 30 --controllers "idm[reaction=0.6]" '
            '--controllers "idm[reaction=0.6],idm[reaction=0.6],agent" '
            f"--agent {AGENT} --leader step:-5:-2 --duration 120 --no-video "
            f"--out {WORK}/mixed --overwrite",
        ),
        output=f"{WORK}/mixed/time_space.png",
        sources=("lqrl/results/platoon.py", "lqrl/sim/platoon.py"),
        needs=("agent",),
    ),
    "robustness.png": Recipe(
        commands=(
            f"lqrl robustness --agent {AGENT} --shots-sweep 10,100,1000,10000,exact "
            f"--noise-sweep depolarizing=0:0.1 --shot-seeds 5 --out {WORK}/robustness --overwrite",
        ),
        output=f"{WORK}/robustness/robustness.png",
        sources=("lqrl/robustness.py",),
        needs=("agent",),
        slow=True,
    ),
    "sweep.png": Recipe(
        commands=(
            f"lqrl sweep configs/sweeps/encoding-lr-grad.json --out {WORK}/sweep --overwrite",
        ),
        output=f"{WORK}/sweep/sweep.png",
        sources=("lqrl/sweep.py", "configs/sweeps/encoding-lr-grad.json"),
        slow=True,
    ),
    "learning_curves.png": Recipe(
        commands=(f"python benchmarks/learning_curves.py --out {WORK}/curves",),
        output=f"{WORK}/curves/learning_curves.png",
        sources=("benchmarks/learning_curves.py",),
        slow=True,
    ),
}
"""Every docs image, by file name under docs/."""


def digest(path: Path) -> str:
    """The SHA-256 of a file's bytes, hex."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def text_digest(text: str) -> str:
    """The SHA-256 of a text's UTF-8 bytes, hex."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def entry(name: str, root: Path = ROOT) -> dict[str, object]:
    """The manifest's record of docs/`name` as the files are now."""
    recipe = RECIPES[name]
    return {
        "recipe": recipe.text(),
        "recipe_sha256": text_digest(recipe.text()),
        "sources": {source: digest(root / source) for source in recipe.sources},
        "image_sha256": digest(root / DOCS / name),
        "slow": recipe.slow,
    }


def rerun(name: str) -> str:
    """The command that redraws docs/`name`."""
    slow = " SLOW=1" if RECIPES[name].slow else ""
    return f"make figures{slow} ONLY={name.removesuffix('.png')}"


def stale(
    root: Path = ROOT,
    manifest: Mapping[str, Mapping[str, object]] | None = None,
    images: Sequence[str] | None = None,
) -> list[str]:
    """One line per docs image that is not as fresh as its drawing code, naming the image,
    what changed and the command to rerun: an image without a recipe or a manifest record, a
    recipe, source or image whose SHA-256 is not the recorded one. `manifest` defaults to
    docs/figures.json, `images` to the PNGs under docs/."""
    if manifest is None:
        manifest = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
    if images is None:
        images = sorted(path.name for path in (root / DOCS).glob("*.png"))
    problems = []
    for name in images:
        if name not in RECIPES:
            problems.append(f"{DOCS}/{name}: no recipe in benchmarks/figures.py RECIPES")
            continue
        recorded = manifest.get(name)
        if recorded is None:
            problems.append(f"{DOCS}/{name}: not in {MANIFEST}; rerun: {rerun(name)}")
            continue
        now = entry(name, root) if (root / DOCS / name).is_file() else None
        changed = []
        if now is None:
            changed.append("the image is missing")
        else:
            if recorded.get("recipe_sha256") != now["recipe_sha256"]:
                changed.append("its recipe")
            sources = dict(recorded.get("sources", {}))  # type: ignore[call-overload]
            for source, sha in now["sources"].items():  # type: ignore[attr-defined]
                if sources.get(source) != sha:
                    changed.append(source)
            if recorded.get("image_sha256") != now["image_sha256"]:
                changed.append("the image itself (not drawn by its recipe)")
        if changed:
            problems.append(
                f"{DOCS}/{name} is stale ({', '.join(changed)} changed since it was drawn); "
                f"rerun: {rerun(name)}"
            )
    return problems


def _argv(command: str) -> list[str]:
    """A recipe's command as argv for this interpreter: `lqrl` is `python -m lqrl`."""
    argv = shlex.split(command)
    if argv[0] == "lqrl":
        return [sys.executable, "-m", "lqrl", *argv[1:]]
    if argv[0] == "python":
        return [sys.executable, *argv[1:]]
    raise ValueError(f"a recipe runs lqrl or python, got {command!r}")


def _run(command: str) -> None:
    print(f"$ {command}", flush=True)
    path = os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH"))))
    env = {**os.environ, "PYTHONPATH": path}
    subprocess.run(_argv(command), cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)


def compact(source: Path, target: Path) -> None:
    """Copy the PNG `source` to `target` with a 256-colour adaptive palette: a plot's flat
    colours survive it, and the file is a few times smaller."""
    from PIL import Image

    with Image.open(source) as image:
        small = image.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT)
    small.save(target, format="PNG", optimize=True)


def regenerate(names: Sequence[str], reuse: bool = False) -> dict[str, float]:
    """Run the recipes of `names` (their prerequisites once, first; with `reuse`, not when
    their file is there), copy each output into docs/ and record it in the manifest; returns
    the seconds each took, prerequisites apart."""
    (ROOT / WORK).mkdir(parents=True, exist_ok=True)
    seconds = {}
    for need in dict.fromkeys(n for name in names for n in RECIPES[name].needs):
        command, made = PREREQUISITES[need]
        if reuse and (ROOT / made).is_file():
            print(f"{need}: reusing {made}", flush=True)
            continue
        start = time.perf_counter()
        _run(command)
        seconds[need] = time.perf_counter() - start
    path = ROOT / MANIFEST
    manifest = json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}
    for name in names:
        recipe = RECIPES[name]
        start = time.perf_counter()
        for command in recipe.commands:
            _run(command)
        compact(ROOT / recipe.output, ROOT / DOCS / name)
        seconds[name] = time.perf_counter() - start
        manifest[name] = entry(name)
        text = json.dumps(dict(sorted(manifest.items())), indent=2) + "\n"
        path.write_text(text, encoding="utf-8")
        size = (ROOT / DOCS / name).stat().st_size / 1024
        print(f"{DOCS}/{name}: {seconds[name]:.0f} s, {size:.0f} KB", flush=True)
    return seconds


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--slow", action="store_true", help="the slow figures too")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="these images (name or name.png)")
    parser.add_argument("--check", action="store_true", help="name the stale images, exit 1")
    parser.add_argument(
        "--reuse", action="store_true", help="keep the trained agent already in runs/figures"
    )
    args = parser.parse_args()
    if args.check:
        problems = stale()
        print("\n".join(problems) or "every docs image is as fresh as its drawing code")
        return 1 if problems else 0
    if args.only:
        names = [n if n.endswith(".png") else f"{n}.png" for n in args.only]
        unknown = [n for n in names if n not in RECIPES]
        if unknown:
            print(f"--only: no recipe for {', '.join(unknown)} (recipes: {', '.join(RECIPES)})")
            return 2
    else:
        names = [n for n, recipe in RECIPES.items() if args.slow or not recipe.slow]
    for name in [n for n in names if RECIPES[n].broken]:
        print(f"{DOCS}/{name}: skipped, kept as it is: {RECIPES[name].broken}")
    names = [n for n in names if not RECIPES[n].broken]
    for name, took in regenerate(names, args.reuse).items():
        print(f"{name}: {took:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
