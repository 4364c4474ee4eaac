"""Serial hardware backend: protocol v1, the serial Gymnasium env, rig calibration, the plate
emulator (``snnctl-emulator``) and the sim-to-real calibration (:mod:`.sim2real`).

The runner needs :class:`SerialConfig`, :class:`SerialPlateEnv` (its :meth:`~SerialPlateEnv.level`
the moment its control loop ends) and ``LinkStats.as_dict()`` with the stop reason (via
:meth:`SerialPlateEnv.link_stats`).
"""

from snnctl.hardware.config import RIG_PRESETS, TIMINGS, RigCalibration, SerialConfig
from snnctl.hardware.link import (
    STOP_REASONS,
    PlateFaultError,
    PlateLink,
    PortOpenError,
    ResendTimer,
    SerialLinkError,
)
from snnctl.hardware.serial_env import SerialPlateEnv
from snnctl.protocol import LinkStats, ParseError, Reject, encode, parse_line, try_parse

__all__ = [
    "RIG_PRESETS", "TIMINGS", "RigCalibration", "SerialConfig", "LinkStats", "ParseError",
    "Reject", "encode", "parse_line", "try_parse", "PlateFaultError", "PlateLink",
    "PortOpenError", "SerialLinkError", "SerialPlateEnv", "ResendTimer", "STOP_REASONS",
]
