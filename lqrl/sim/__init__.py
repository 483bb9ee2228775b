"""Simulation outputs: the rollout log (`lqrl.sim.log`), the MP4 writer (`lqrl.sim.video`,
which imports pygame) and `lqrl.sim.run.simulate`, which writes all of a run's files. Only the
log is imported here, so reading logs never loads pygame.
"""

from lqrl.sim.log import (
    END_COLUMNS,
    FLAG_COLUMNS,
    LOG_COLUMNS,
    LOG_UNITS,
    SHIELD_COLUMNS,
    check_log,
    log_trajectory,
    read_log,
    time_step,
    trajectory_log,
    write_log,
)

__all__ = [
    "END_COLUMNS",
    "FLAG_COLUMNS",
    "LOG_COLUMNS",
    "LOG_UNITS",
    "SHIELD_COLUMNS",
    "check_log",
    "log_trajectory",
    "read_log",
    "time_step",
    "trajectory_log",
    "write_log",
]
