"""Results: every metric from a trajectory (`metrics`, one registry), the one table formatter
(`tables`) and the figures (`plots`)."""

from lqrl.results.certificate import (
    Verified,
    certificate_table,
    condition_map,
    plot_certificates,
)
from lqrl.results.metrics import (
    ANALYZE,
    CONTROLLER_TABLE,
    METRICS,
    Metric,
    check_candidate,
    evaluate,
    measure,
    measure_rows,
)
from lqrl.results.plots import plot_comparison, simulation_figure, write_plots
from lqrl.results.policy_map import map_grid, plot_policy_map, policy_map
from lqrl.results.tables import Column, column, frame, markdown, text_view

__all__ = [
    "ANALYZE",
    "CONTROLLER_TABLE",
    "METRICS",
    "Column",
    "Metric",
    "Verified",
    "certificate_table",
    "check_candidate",
    "column",
    "condition_map",
    "evaluate",
    "frame",
    "map_grid",
    "markdown",
    "measure",
    "measure_rows",
    "plot_certificates",
    "plot_comparison",
    "plot_policy_map",
    "policy_map",
    "simulation_figure",
    "text_view",
    "write_plots",
]
