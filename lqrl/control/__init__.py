"""The classical references: zero control, PID, the constant-time-headway law and the LQR."""

from lqrl.control.base import MemorylessController
from lqrl.control.classical import (
    LinearController,
    LQRController,
    PIDController,
    VehicleLQRController,
    ZeroController,
)
from lqrl.control.lqr import LQR, VehicleLQR

__all__ = [
    "LQR",
    "LQRController",
    "LinearController",
    "MemorylessController",
    "PIDController",
    "VehicleLQR",
    "VehicleLQRController",
    "ZeroController",
]
