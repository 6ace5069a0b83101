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

import importlib

from mavlink_bridge.errors import LinkClosedError, LinkError, LinkOpenError

# The rest is imported on first use (PEP 562): ``companion.errors`` takes this package's
# exceptions, and ``companion estimate`` / ``calibrate`` need no link, no message
# dataclasses and no signing (together a tenth of a second of CPU to import).
_LAZY = {
    "Link": "link", "LinkStats": "link", "open_link": "link",
    "SigningConfig": "signing", "key_from_hex": "signing", "key_from_passphrase": "signing",
    **{name: "messages" for name in (
        "Attitude", "CommandAck", "CommandLong", "DistanceSensor", "EscStatus", "EscTelemetry",
        "Heartbeat", "LocalPositionNed", "Other", "ParamRequestList", "ParamRequestRead",
        "ParamSet", "ParamValue", "Received", "ScaledPressure", "ServoOutputRaw", "SetMode",
        "SetPositionTargetLocalNed", "StatusText", "SystemTime", "VfrHud")},
}


def __getattr__(name: str):
    if name == "messages":
        return importlib.import_module(f"{__name__}.messages")
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | {"messages"})


__all__ = [
    "SigningConfig", "key_from_passphrase", "key_from_hex",
    "messages", "open_link", "Link", "LinkStats", "LinkError", "LinkOpenError", "LinkClosedError",
    "Received", "Heartbeat", "VfrHud", "ServoOutputRaw", "EscStatus", "EscTelemetry",
    "ScaledPressure", "DistanceSensor", "CommandLong", "CommandAck", "StatusText", "SystemTime",
    "LocalPositionNed", "Attitude", "SetPositionTargetLocalNed", "SetMode", "ParamValue",
    "ParamSet", "ParamRequestRead", "ParamRequestList", "Other",
]
