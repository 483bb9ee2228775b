"""MkDocs hooks: the reference pages written from the code itself, so they cannot drift.

A page holds a marker comment where generated text goes:
- `<!-- lqrl:cli -->`: every subcommand's `--help`, from `lqrl.cli.build_parser`;
- `<!-- lqrl:config-keys -->`: every config key with its type, default and doc, from the
  pydantic schema (what `lqrl config keys` prints);
- `<!-- lqrl:readme -->`: the README, its links into `docs/` made the site's own, so the front
  page of the repository and of the site are one text.
"""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path
from typing import Any

CLI = "<!-- lqrl:cli -->"
KEYS = "<!-- lqrl:config-keys -->"
README = "<!-- lqrl:readme -->"
ROOT = Path(__file__).resolve().parents[1]
SITE_LINKS = {"CHANGELOG.md": "changelog.md", "notebooks/explore.ipynb": "tutorials/explore.ipynb"}
"""README links to files outside docs/ that the site holds under another name."""
HELP_WIDTH = "100"
"""argparse wraps help at $COLUMNS; the page is as wide as a 100-column terminal."""


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _help(parser: argparse.ArgumentParser) -> str:
    before = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = HELP_WIDTH
    try:
        return parser.format_help().rstrip()
    finally:
        if before is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = before


def cli_reference() -> str:
    """Markdown: `lqrl --help`, then a level-3 section per subcommand (level 4 per nested
    action)."""
    from lqrl.cli import build_parser

    root = build_parser()
    parts = ["### lqrl", "", "```text", _help(root), "```", ""]
    for name, parser in _subparsers(root).items():
        parts += [f"### lqrl {name}", "", "```text", _help(parser), "```", ""]
        for action, nested in _subparsers(parser).items():
            parts += [f"#### lqrl {name} {action}", "", "```text", _help(nested), "```", ""]
    return "\n".join(parts)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def config_reference() -> str:
    """Markdown: one table of every config key, sections in bold."""
    from lqrl.config.keys import config_keys

    rows = ["| key | type | default | what it is |", "|---|---|---|---|"]
    for key in config_keys():
        path = f"**`{key.path}`**" if key.section else f"`{key.path}`"
        kind = "section" if key.section else _cell(key.type)
        rows.append(f"| {path} | {kind} | `{_cell(key.default)}` | {_cell(key.doc)} |")
    return "\n".join(rows)


def readme_page() -> str:
    """The README with its relative links rewritten for a page at the site's root."""

    def link(match: re.Match[str]) -> str:
        target, anchor = match.group(1), match.group(2) or ""
        target = SITE_LINKS.get(target, target.removeprefix("docs/"))
        return f"]({target}{anchor})"

    return re.sub(r"\]\(([^)#:]+)(#[^)]*)?\)", link, (ROOT / "README.md").read_text())


def on_page_markdown(markdown: str, **_: Any) -> str:
    if README in markdown:
        markdown = markdown.replace(README, readme_page())
    if CLI in markdown:
        markdown = markdown.replace(CLI, cli_reference())
    if KEYS in markdown:
        markdown = markdown.replace(KEYS, config_reference())
    return markdown
