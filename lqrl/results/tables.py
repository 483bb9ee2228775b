"""The one table formatter: rows of results (dicts keyed by metric) as Markdown, a DataFrame, or
the two-column text view of one run. Titles and formats come from the metric registry."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd

from lqrl.results.metrics import METRICS

__all__ = ["Column", "column", "frame", "markdown", "text_view"]


@dataclass(frozen=True)
class Column:
    """A table column: the row key, its title and the format of its cells."""

    key: str
    title: str
    fmt: str
    beyond: str = "inf"
    """How an infinite value reads (a margin that no scanned value reaches)."""

    @property
    def numeric(self) -> bool:
        return self.fmt != "{}"


_OTHER = {
    "scenario": Column("scenario", "scenario", "{}"),
    "controller": Column("controller", "controller", "{}"),
    # Of the controller, not of a trajectory: `lqrl.verify`'s rho (0: no verified set), the
    # model it was designed or trained on, and its margins (`lqrl.verify.margins`) beyond the
    # plant's own delay and lag.
    "verified_rho": Column("verified_rho", "verified rho", "{:.3f}"),
    "designed_on": Column("designed_on", "designed on", "{}"),
    "delay_margin": Column("delay_margin", "delay margin [s]", "{:.3f}", "> 1"),
    "lag_margin": Column("lag_margin", "lag margin [s]", "{:.3f}", "> 1"),
    # A string of the controller damps what its leader does (`lqrl.verify.string`).
    "string_stable": Column("string_stable", "string-stable", "{}"),
}


def column(key: str) -> Column:
    """The column of a metric (`METRICS`), of a label ("scenario", "controller", "designed_on")
    or of the controller's certificate, margins and string stability ("verified_rho",
    "delay_margin", "lag_margin", "string_stable")."""
    if key in _OTHER:
        return _OTHER[key]
    metric = METRICS[key]
    return Column(key, metric.title, metric.fmt)


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def markdown(rows: Iterable[Mapping[str, Any]], keys: Sequence[str]) -> str:
    """The rows as a Markdown table of the columns `keys`, numeric columns right-aligned; a
    missing value shows as "n/a"."""
    columns = [column(key) for key in keys]
    head = "| " + " | ".join(c.title for c in columns) + " |"
    rule = "|" + "|".join("---:" if c.numeric else "---" for c in columns) + "|"
    body = []
    for row in rows:
        cells = []
        for c in columns:
            value = row.get(c.key)
            if _missing(value):
                cells.append("n/a")
            elif isinstance(value, float) and math.isinf(value):
                cells.append(c.beyond)
            else:
                cells.append(c.fmt.format(value))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *body])


def frame(rows: Iterable[Mapping[str, Any]], keys: Sequence[str]) -> pd.DataFrame:
    """The rows as a DataFrame with one column per key (missing values NaN)."""
    return pd.DataFrame([dict(row) for row in rows], columns=list(keys))


def text_view(values: Mapping[str, Any], keys: Sequence[str]) -> str:
    """One run's metrics as an aligned two-column text: label, then value and unit."""
    width = max(len(METRICS[key].label) for key in keys)
    lines = []
    for key in keys:
        metric, value = METRICS[key], values[key]
        shown = ("yes" if value else "no") if isinstance(value, bool) else metric.text.format(value)
        lines.append(f"{metric.label:<{width}}  {shown} {metric.unit}".rstrip())
    return "\n".join(lines)
