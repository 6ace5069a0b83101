"""MAVLink for the companion and the simulated autopilot: links and message dataclasses.

Everything that touches pymavlink lives in this package, and pymavlink is imported
only when a link is opened (:mod:`mavlink_bridge.codec`), so ``import mavlink_bridge``
costs nothing. Its objects never leave the package: links send and receive the frozen
dataclasses of :mod:`mavlink_bridge.messages`.

>>> from mavlink_bridge import open_link, Heartbeat
>>> from mavlink_bridge import messages as mm          # MAVLink constants
>>> with open_link("udpin:0.0.0.0:14550", source_system=1) as link:   # doctest: +SKIP
...     link.send(Heartbeat(mm.MAV_TYPE_ONBOARD_CONTROLLER, mm.MAV_AUTOPILOT_INVALID, 0, 0,
...                         mm.MAV_STATE_ACTIVE))
...     print(link.recv(timeout_s=1.0))

See :mod:`mavlink_bridge.link` for the URL forms, threads, queues and reconnection.
"""

from mavlink_bridge.errors import LinkClosedError, LinkError, LinkOpenError
from mavlink_bridge.link import Link, LinkStats, open_link
from mavlink_bridge import messages
from mavlink_bridge.signing import SigningConfig, key_from_hex, key_from_passphrase
from mavlink_bridge.messages import (Attitude, CommandAck, CommandLong, DistanceSensor, EscStatus,
                                     EscTelemetry, Heartbeat, LocalPositionNed, Other, ParamRequestList,
                                     ParamRequestRead, ParamSet, ParamValue, Received, ScaledPressure,
                                     ServoOutputRaw, SetMode, SetPositionTargetLocalNed, StatusText,
                                     SystemTime, VfrHud)

__all__ = [
    "SigningConfig", "key_from_passphrase", "key_from_hex",
    "messages", "open_link", "Link", "LinkStats", "LinkError", "LinkOpenError", "LinkClosedError",
    "Received", "Heartbeat", "VfrHud", "ServoOutputRaw", "EscStatus", "EscTelemetry",
    "ScaledPressure", "DistanceSensor", "CommandLong", "CommandAck", "StatusText", "SystemTime",
    "LocalPositionNed", "Attitude", "SetPositionTargetLocalNed", "SetMode", "ParamValue",
    "ParamSet", "ParamRequestRead", "ParamRequestList", "Other",
]
