"""The documentation: the site builds with `--strict` (a broken link or reference fails), the
README stays a front page, its and the site's Python examples run as written, the reference
pages hold every subcommand and config key, and the Getting-started page's commands run as
written and print what the page shows."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").rglob("*.md"))
GETTING_STARTED = ROOT / "docs" / "getting-started.md"
LQRL = Path(sys.executable).with_name("lqrl")
SETUP = ("make install", "source .venv/bin/activate")
"""Shell lines of Getting started that set up the clone; CI runs them itself (`make test`)."""


def _python_blocks() -> list[tuple[str, str]]:
    blocks = []
    for path in [README, *PAGES]:
        for k, block in enumerate(re.findall(r"```python\n(.*?)```", path.read_text(), re.S)):
            blocks.append((f"{path.relative_to(ROOT)}:{k}", block))
    return blocks


BLOCKS = _python_blocks()


@pytest.mark.parametrize(("name", "block"), BLOCKS, ids=[name for name, _ in BLOCKS])
def test_python_example_runs(name: str, block: str) -> None:
    exec(compile(block, name, "exec"), {})


def test_examples_exist() -> None:
    assert len([n for n, _ in BLOCKS if n.startswith("README")]) >= 1
    assert len(BLOCKS) >= 4


def test_readme_is_a_front_page() -> None:
    assert len(README.read_text().splitlines()) <= 200


def test_site_builds_strict(tmp_path: Path) -> None:
    mkdocs = Path(sys.executable).with_name("mkdocs")
    done = subprocess.run(
        [str(mkdocs), "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"NO_MKDOCS_2_WARNING": "1", "PATH": str(mkdocs.parent) + ":/usr/bin:/bin"},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    cli = (tmp_path / "site" / "reference" / "cli" / "index.html").read_text()
    assert "lqrl train" in cli and "--grad" in cli


def test_reference_pages_hold_every_subcommand_and_key() -> None:
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import docs_hooks
    finally:
        sys.path.remove(str(ROOT / "tools"))
    from lqrl.cli import build_parser
    from lqrl.config.keys import config_keys

    cli = docs_hooks.cli_reference()
    (names,) = [a.choices for a in build_parser()._actions if hasattr(a, "choices") and a.choices]
    for name in names:
        assert f"### lqrl {name}\n" in cli, name
    keys = docs_hooks.config_reference()
    for key in config_keys():
        assert f"`{key.path}`" in keys, key.path
    page = "<!-- lqrl:cli -->\n<!-- lqrl:config-keys -->"
    assert "<!--" not in docs_hooks.on_page_markdown(page)


def _shell_lines(text: str) -> list[str]:
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        lines += [line.strip() for line in block.splitlines() if line.strip()]
    return lines


def _table(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("|")]


def test_getting_started_runs_as_written(tmp_path: Path) -> None:
    text = GETTING_STARTED.read_text()
    lines = _shell_lines(text)
    unknown = [line for line in lines if line not in SETUP and not line.startswith("lqrl ")]
    assert not unknown, f"shell lines this test does not run: {unknown}"
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    outputs = {}
    for line in lines:
        if line in SETUP:
            continue
        done = subprocess.run(
            [str(LQRL), *shlex.split(line)[1:]], cwd=tmp_path, capture_output=True, text=True
        )
        assert done.returncode == 0, f"{line}: {done.stderr[-2000:]}"
        outputs[line] = done.stdout
    # The table the page shows under the first training is what that command prints.
    shown = re.search(r"lqrl train --out runs/first\n```.*?```text\n(.*?)```", text, re.S)
    assert shown is not None
    assert _table(shown.group(1)) == _table(outputs["lqrl train --out runs/first"])
    for name in ("agent.pt", "agent.npy", "training_log.csv", "config.json"):
        assert (tmp_path / "runs" / "first" / name).is_file()
    for name in ("simulation_log.csv", "simulation_plots.png", "simulation_run.mp4"):
        assert (tmp_path / "runs" / "first-sim" / name).stat().st_size > 0
    assert (tmp_path / "runs" / "first-compare" / "comparison.md").is_file()
    # The ideal car's certificate: the agent's level set is the LQR's, as the page says.
    rows = json.loads((tmp_path / "runs" / "ideal-verify" / "certificate.json").read_text())
    agent, lqr = rows["rows"]
    for condition in ("continuous", "discrete"):
        assert agent[condition]["rho"] == pytest.approx(lqr[condition]["rho"], rel=1e-9)
        assert f"{agent[condition]['rho']:.4f}" in text
    # The realistic car's: nothing beyond the excluded core for the agent, the LQR's rho.
    refused = json.loads((tmp_path / "runs" / "first-verify" / "certificate.json").read_text())
    none = refused["rows"][0]["continuous"]
    assert none["rho"] == none["core"] and none["limited_by"] == "counterexample"
    assert f"rho {refused['rows'][1]['continuous']['rho']:.4f}" in text
