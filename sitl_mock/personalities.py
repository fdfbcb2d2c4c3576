"""The real-autopilot personalities by name (``--autopilot``)."""

from .ardupilot import ArduPilot
from .px4 import Px4

PERSONALITIES = {"px4": Px4, "ardupilot": ArduPilot}
