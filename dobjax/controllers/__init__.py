"""Controllers as ``(init, step)`` pairs: computed torque, adaptive, sliding mode and the DOB."""

from dobjax.controllers.adaptive import AdaptiveGains, AdaptiveState, adaptive
from dobjax.controllers.base import Controller, ControlOutput
from dobjax.controllers.computed_torque import ComputedTorqueGains, computed_torque
from dobjax.controllers.dob import DOBGains, DOBState, dob, make_dob_gains
from dobjax.controllers.sliding_mode import SlidingModeGains, sliding_mode

__all__ = [
    "AdaptiveGains",
    "AdaptiveState",
    "ComputedTorqueGains",
    "ControlOutput",
    "Controller",
    "DOBGains",
    "DOBState",
    "SlidingModeGains",
    "adaptive",
    "computed_torque",
    "dob",
    "make_dob_gains",
    "sliding_mode",
]
