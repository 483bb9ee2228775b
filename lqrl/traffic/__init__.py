"""Many vehicles: strings of followers behind a leader, batched on the ego vehicle's model
(`platoon`), the leaders they follow (`leaders`), which controller drives which vehicle
(`spec`) and what a string does to a disturbance (`metrics`)."""

from lqrl.traffic.platoon import (
    VEHICLE_LENGTH,
    Group,
    Leader,
    Platoons,
    PlatoonTrajectory,
    equilibrium_z,
    simulate,
)

__all__ = [
    "VEHICLE_LENGTH",
    "Group",
    "Leader",
    "PlatoonTrajectory",
    "Platoons",
    "equilibrium_z",
    "simulate",
]
