"""The layout's one-way data flow (docs/development.md, "Layout"): no module imports a higher
layer, lazy imports inside functions included, so there is no import cycle between layers."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lqrl"

LAYERS = (
    (
        "lqrl.errors",
        "lqrl.registration",
        "lqrl.threads",
        "lqrl.limits",
        "lqrl.inputs",
        "lqrl.files",
        "lqrl.config",
    ),
    ("lqrl.quantum",),
    ("lqrl.envs",),
    ("lqrl.control",),
    ("lqrl.lyapunov",),
    ("lqrl.shield",),
    ("lqrl.policies",),
    ("lqrl.verify",),
    ("lqrl.traffic",),
    ("lqrl.results",),
    ("lqrl.experiment",),
    ("lqrl.agents",),
    ("lqrl.train", "lqrl.baselines", "lqrl.export"),
    ("lqrl.sim",),
    ("lqrl.compare", "lqrl.demo"),
    ("lqrl.robustness", "lqrl.sweep"),
    ("lqrl.mismatch",),
    ("lqrl.cli", "lqrl.__main__"),
)
"""Lowest first; a module may import its own layer and the ones below."""

RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}


def _layer(module: str) -> str:
    parts = module.split(".")
    for k in range(len(parts), 1, -1):
        if ".".join(parts[:k]) in RANK:
            return ".".join(parts[:k])
    raise AssertionError(f"{module} is in no layer; add it to LAYERS")


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        if name != "lqrl":
            out.append((name, path))
    return out


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
    return [name for name in names if name.startswith("lqrl.")]


@pytest.mark.parametrize(("module", "path"), _modules(), ids=[m for m, _ in _modules()])
def test_no_module_imports_a_higher_layer(module: str, path: Path) -> None:
    mine = RANK[_layer(module)]
    upward = [name for name in _imports(path) if RANK[_layer(name)] > mine]
    assert not upward, f"{module} imports the higher layer(s) {upward}"


def test_the_check_can_fail(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from lqrl.cli import main\n")
    assert RANK[_layer(_imports(bad)[0])] > RANK["lqrl.envs"]
