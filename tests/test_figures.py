"""The docs' images against the code that draws them (benchmarks/figures.py, docs/figures.json):
every image has a recipe and a record, and the record's hashes are the files' as they are, so
an image older than its drawing code fails here, naming the command that redraws it. No figure
is drawn here. Also the learning curves' figure, drawn from hand-made CSVs."""

import copy
import hashlib
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


figures = _script("figures")
MANIFEST = json.loads((ROOT / "docs" / "figures.json").read_text(encoding="utf-8"))


def test_every_docs_image_is_as_fresh_as_its_drawing_code():
    problems = figures.stale()
    assert not problems, "\n".join(problems)


def test_every_docs_image_has_a_recipe_and_every_recipe_an_image():
    images = sorted(path.name for path in (ROOT / "docs").glob("*.png"))
    assert images == sorted(figures.RECIPES) == sorted(MANIFEST)
    for name, recipe in figures.RECIPES.items():
        assert all((ROOT / source).is_file() for source in recipe.sources), name
        assert MANIFEST[name]["recipe"] == recipe.text()


def test_the_record_is_the_sha256_of_the_files():
    """Recomputed here with hashlib, not with the script's own helper."""
    for name, record in MANIFEST.items():
        image = (ROOT / "docs" / name).read_bytes()
        assert record["image_sha256"] == hashlib.sha256(image).hexdigest()
        for source, sha in record["sources"].items():
            assert sha == hashlib.sha256((ROOT / source).read_bytes()).hexdigest(), source


@pytest.mark.parametrize("what", ["source", "recipe", "image", "missing"])
def test_a_changed_hash_fails_naming_the_image_and_the_command(what):
    name = "simulation_plots.png"
    manifest = copy.deepcopy(MANIFEST)
    if what == "source":
        manifest[name]["sources"]["lqrl/results/plots.py"] = "0" * 64
    elif what == "recipe":
        manifest[name]["recipe_sha256"] = "0" * 64
    elif what == "image":
        manifest[name]["image_sha256"] = "0" * 64
    else:
        del manifest[name]
    (problem,) = figures.stale(manifest=manifest)
    assert f"docs/{name}" in problem and "make figures ONLY=simulation_plots" in problem
    if what == "source":
        assert "lqrl/results/plots.py" in problem


def test_a_changed_source_file_makes_its_images_stale(tmp_path):
    """A copy of the repository's recorded files with one drawing module edited: the images
    it draws, and only those, are stale."""
    for name, record in MANIFEST.items():
        for path in [f"docs/{name}", *record["sources"]]:
            (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ROOT / path, tmp_path / path)
    assert figures.stale(tmp_path, MANIFEST) == []
    with (tmp_path / "lqrl/envs/render.py").open("a", encoding="utf-8") as file:
        file.write("\n# an edit\n")
    (problem,) = figures.stale(tmp_path, MANIFEST)
    assert problem.startswith("docs/frame.png is stale (lqrl/envs/render.py changed")
    assert problem.endswith("rerun: make figures ONLY=frame")


def test_an_image_without_a_recipe_fails():
    (problem,) = figures.stale(manifest=MANIFEST, images=["scratch.png"])
    assert problem == "docs/scratch.png: no recipe in benchmarks/figures.py RECIPES"


def test_the_images_are_small():
    for path in (ROOT / "docs").glob("*.png"):
        assert path.stat().st_size < 300 * 1024, path.name


def _curve(steps: np.ndarray, scale: float) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "env_steps": steps,
            "wall_s": steps / 1000.0 * scale,
            "return": -100.0 * scale / np.sqrt(steps),
            "rmse_z": 0.1 * scale,
            "collisions": np.full(len(steps), 6.0 * scale),
        }
    )


def test_learning_curves_are_medians_over_seeds_with_an_interquartile_band():
    curves_module = _script("learning_curves")
    steps = np.array([1e3, 1e4, 1e5])
    curves = {f"ppo-{k}": _curve(steps, scale) for k, scale in enumerate((1.0, 2.0, 4.0))}
    lqr = {"return": -30.0, "collisions": 6.0}
    fig = curves_module.curve_figure(curves, lqr)
    top_left, top_right, bottom_left, _ = fig.axes
    assert top_left.get_yscale() == "log" and top_left.get_xscale() == "log"
    (median,) = [line for line in top_left.lines if line.get_label().startswith("ppo")]
    assert median.get_label() == "ppo (3 seeds)"
    # The cost -return: the median of 100 scale / sqrt(steps) over scales 1, 2, 4 is scale 2;
    # the 25th and 75th percentiles (linear) are scales 1.5 and 3.
    np.testing.assert_allclose(median.get_ydata(), 200.0 / np.sqrt(steps))
    (band,) = top_left.collections
    vertices = band.get_paths()[0].vertices
    assert vertices[:, 1].min() == pytest.approx(150.0 / np.sqrt(1e5))
    assert vertices[:, 1].max() == pytest.approx(300.0 / np.sqrt(1e3))
    (wall,) = [line for line in top_right.lines if line.get_label().startswith("ppo")]
    np.testing.assert_allclose(wall.get_xdata(), steps / 1000.0 * 2.0)
    lqr_line = [line for line in top_left.lines if line.get_label() == "LQR"]
    assert lqr_line[0].get_ydata()[0] == 30.0
    collisions = [line for line in bottom_left.lines if line.get_linestyle() == "-"]
    np.testing.assert_allclose(collisions[0].get_ydata(), 12.0)
