"""Many vehicles: strings of followers behind a leader, batched on the ego vehicle's model
(`platoon`), the leaders they follow (`leaders`), which controller drives which vehicle
(`spec`) and what a string does to a disturbance (`metrics`); the ring road as a closed platoon
(`ring`), the co-simulation with SUMO (`sumo`), the networks it runs (`networks`) and what
traffic does to speeds and brakes (`waves`). SUMO is an optional extra: only `sumo` and
`networks` need it, and only when they run."""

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
