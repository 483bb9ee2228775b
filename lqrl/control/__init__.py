"""The classical references: zero control, PID, the constant-time-headway law and the LQR; and a
human driver, the Intelligent Driver Model."""

from lqrl.control.base import MemorylessController
from lqrl.control.classical import (
    LinearController,
    LQRController,
    PIDController,
    VehicleLQRController,
    ZeroController,
)
from lqrl.control.idm import IDM, TREIBER_2000, IDMParameters
from lqrl.control.lqr import LQR, VehicleLQR

__all__ = [
    "IDM",
    "LQR",
    "TREIBER_2000",
    "IDMParameters",
    "LQRController",
    "LinearController",
    "MemorylessController",
    "PIDController",
    "VehicleLQR",
    "VehicleLQRController",
    "ZeroController",
]
