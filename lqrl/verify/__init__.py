"""Sound certificates of where the certified Lyapunov condition holds under a closed loop.

`condition` writes the decrease condition as one quadratic form in (e, u), exact at a state and
bounded over a box; `enclosure` bounds the closed loop's u over a box for each controller;
`region` refines a partition of the state box into the largest verified sublevel set;
`augmented` is the condition on the actuator's augmented state, for a plant whose actuator lags
and delays the command.
"""

from lqrl.verify.augmented import AugmentedCondition
from lqrl.verify.condition import CONDITIONS, Condition
from lqrl.verify.enclosure import ClosedLoop, enclosure
from lqrl.verify.region import DEFAULT_BOX, Box, Certificate, Counterexample, certify

__all__ = [
    "CONDITIONS",
    "DEFAULT_BOX",
    "AugmentedCondition",
    "Box",
    "Certificate",
    "ClosedLoop",
    "Condition",
    "Counterexample",
    "certify",
    "enclosure",
]
