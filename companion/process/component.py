"""What the companion answers as a MAVLink component, besides its own business (pure).

Every component on a MAVLink network is expected to answer a few things a ground
station or a router asks any component, whatever it is for:

* **Commands.** ``COMMAND_LONG`` and ``COMMAND_INT`` addressed to the component get a
  ``COMMAND_ACK``: ``MAV_RESULT_UNSUPPORTED`` for a command it does not do (without an
  answer a ground station retries and times out). A *broadcast* command (target system
  or component 0) is answered only when the component handles it: every component
  answering every broadcast would flood the link with refusals.
* **Message requests.** ``MAV_CMD_REQUEST_MESSAGE`` (param1: the message id) for the
  messages the component can send: ``HEARTBEAT``, ``PROTOCOL_VERSION``,
  ``AUTOPILOT_VERSION`` (its capabilities: MAVLink 2, ``COMMAND_INT``, FTP, the
  parameter encoding) and the latest ``DISTANCE_SENSOR``; also the older
  ``MAV_CMD_REQUEST_PROTOCOL_VERSION`` and ``MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES``.
  The ACK comes first, then the message (as the command protocol asks). A message the
  component cannot send is ``MAV_RESULT_DENIED`` (the command is supported, its
  parameter is not); a ``DISTANCE_SENSOR`` before the first reading is
  ``MAV_RESULT_TEMPORARILY_REJECTED``.
* **MAVLink FTP** (:mod:`mavlink_bridge.ftp`): ``@PARAM/param.pck``, the parameter
  table as ArduPilot serves it, so that MAVProxy's ``param fetch`` (FTP first) gets
  it at once; anything else gets a NAK at once.

:class:`ComponentServices` decides; the companion loop sends what it returns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from companion import __version__
from mavlink_bridge import messages as m
from mavlink_bridge.ftp import FtpServer

#: Where the parameter file is, as ArduPilot names it (the query, e.g.
#: ``?withdefaults=1``, is read by :meth:`ComponentServices._open_file`).
PARAM_FILE = "@PARAM/param.pck"


def software_version(version: str = __version__) -> int:
    """``AUTOPILOT_VERSION.flight_sw_version`` of ``"major.minor.patch"``: major << 24 |
    minor << 16 | patch << 8 | 255 (``FIRMWARE_VERSION_TYPE_OFFICIAL``)."""
    parts = [int(p) if p.isdigit() else 0 for p in version.split(".")[:3]]
    major, minor, patch = (parts + [0, 0, 0])[:3]
    return (major & 0xFF) << 24 | (minor & 0xFF) << 16 | (patch & 0xFF) << 8 | 0xFF


@dataclass(frozen=True)
class Answer:
    """What to send for one received message.

    Attributes
    ----------
    messages : tuple
        :mod:`mavlink_bridge.messages` to send, in order (empty: nothing).
    handled : bool
        The component knew the command (for the log; an ``UNSUPPORTED`` is not).
    """

    messages: tuple = ()
    handled: bool = False


class ComponentServices:
    """Answers commands, message requests and FTP for the companion's component.

    Parameters
    ----------
    component_id : int
        Our component id.
    params : companion.process.params.ParameterServer
        The parameters: its encoding goes into the capabilities, its table into
        ``@PARAM/param.pck``.
    heartbeat : callable
        ``() -> Heartbeat``: the heartbeat the companion sends now.
    last_reading : callable
        ``() -> DistanceSensor | None``: the latest reading sent.
    """

    def __init__(self, component_id: int, params, heartbeat: Callable, last_reading: Callable):
        self.component_id = int(component_id)
        self.params = params
        self._heartbeat = heartbeat
        self._last_reading = last_reading
        self.ftp = FtpServer(self._open_file, self._listing)

    # ------------------------------------------------------------------ commands
    def command(self, rx, system_id: int) -> Answer | None:
        """The answer to a ``COMMAND_LONG`` / ``COMMAND_INT`` in ``rx`` that is not one of
        the companion's own (``MAV_CMD_USER_1``), or None when it is not for us.

        Parameters
        ----------
        rx : mavlink_bridge.messages.Received
        system_id : int
            Our system id now.
        """
        cmd = rx.message
        if cmd.target_system not in (0, system_id) or \
                cmd.target_component not in (0, self.component_id):
            return None
        broadcast = cmd.target_system == 0 or cmd.target_component == 0
        params = cmd.all_params if isinstance(cmd, m.CommandInt) else cmd.params
        if cmd.command == m.MAV_CMD_REQUEST_MESSAGE:
            result, message = self._requested(int(params[0]))
            if result != m.MAV_RESULT_ACCEPTED and broadcast:
                return Answer()
            return Answer((self._ack(rx, result),) + ((message,) if message else ()), True)
        if cmd.command == m.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return Answer((self._ack(rx, m.MAV_RESULT_ACCEPTED), m.ProtocolVersion()), True)
        if cmd.command == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return Answer((self._ack(rx, m.MAV_RESULT_ACCEPTED), self.autopilot_version()), True)
        if broadcast:
            return Answer()
        return Answer((self._ack(rx, m.MAV_RESULT_UNSUPPORTED),))

    def _requested(self, msg_id: int):
        if msg_id == m.MSG_ID_HEARTBEAT:
            return m.MAV_RESULT_ACCEPTED, self._heartbeat()
        if msg_id == m.MSG_ID_PROTOCOL_VERSION:
            return m.MAV_RESULT_ACCEPTED, m.ProtocolVersion()
        if msg_id == m.MSG_ID_AUTOPILOT_VERSION:
            return m.MAV_RESULT_ACCEPTED, self.autopilot_version()
        if msg_id == m.MSG_ID_DISTANCE_SENSOR:
            reading = self._last_reading()
            if reading is None:
                return m.MAV_RESULT_TEMPORARILY_REJECTED, None
            return m.MAV_RESULT_ACCEPTED, reading
        return m.MAV_RESULT_DENIED, None

    @staticmethod
    def _ack(rx, result: int) -> m.CommandAck:
        return m.CommandAck(command=rx.message.command, result=result,
                            target_system=rx.system_id, target_component=rx.component_id)

    def autopilot_version(self) -> m.AutopilotVersion:
        """``AUTOPILOT_VERSION``: what this component speaks."""
        encoding = (m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.params.bytewise
                    else m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
        caps = (m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | m.MAV_PROTOCOL_CAPABILITY_FTP | encoding)
        return m.AutopilotVersion(capabilities=caps, flight_sw_version=software_version())

    # ------------------------------------------------------------------ FTP
    def file_transfer(self, rx, system_id: int) -> tuple:
        """The ``FILE_TRANSFER_PROTOCOL`` replies to the request in ``rx`` (empty when it
        is not for us)."""
        msg = rx.message
        if msg.target_system not in (0, system_id) or msg.target_component != self.component_id:
            return ()
        return tuple(m.FileTransferProtocol(target_network=0, target_system=rx.system_id,
                                            target_component=rx.component_id, payload=payload)
                     for payload in self.ftp.handle(msg.payload))

    def _open_file(self, path: str) -> bytes | None:
        name, _, query = path.lstrip("/").partition("?")
        if name != PARAM_FILE:
            return None
        return self.params.param_file(with_defaults="withdefaults=1" in query.split("&"))

    def _listing(self, path: str):
        path = path.strip("/")
        if path == "":
            return [("@PARAM", None)]
        if path == "@PARAM":
            return [("param.pck", len(self.params.param_file()))]
        return None
