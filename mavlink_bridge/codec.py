"""MAVLink 2 bytes to and from :mod:`mavlink_bridge.messages`: the one place that uses pymavlink.

pymavlink is imported lazily (first use of :func:`dialect`), and only its generated
dialect module ``pymavlink.dialects.v20.ardupilotmega`` (``common.xml`` plus
ArduPilot's messages): never ``mavutil``, which switches the wire protocol for the
whole process through ``os.environ["MAVLINK20"]``, reads environment variables at
import and prints diagnostics on stdout. Using the v2.0 module directly makes every
link of this project MAVLink 2 with no global state; MAVLink 1 frames are still
decoded.

* :class:`Encoder` packs our dataclasses into frames (one sequence counter per link;
  thread-safe through a lock).
* :class:`Framer` finds frames in a byte stream or in datagrams and decodes them with
  pymavlink's ``MAVLink.decode`` (CRC with CRC-extra, MAVLink 1 and 2, zero-trimmed
  payloads). It resynchronises like the MAVLink C library does (after a bad frame it
  searches for the next start byte one byte further on, so a corrupted frame never
  swallows the valid frame behind it) and counts, instead of raising, every run of
  bytes that is not a frame: junk between frames, bad CRC, impossible header, a frame
  cut short at the end of a datagram. A frame of a message id the dialect does not
  define (PX4's ``EVENT``, ...) is counted apart, in ``unknown_messages``, when its
  checksum fits some CRC extra.
* ``ESC_STATUS`` (291) is ``<wip/>`` in ``common.xml`` and therefore absent from
  pymavlink's generated dialects; :func:`dialect` adds it to the dialect's message
  map (only when it is missing) so that it encodes and decodes like the others.

Signing (:mod:`mavlink_bridge.signing`): given a signing configuration, the
:class:`Encoder` signs its MAVLink 2 frames (pymavlink computes the signature, with
our timestamps) and the :class:`Framer` checks every CRC-valid frame: a wrong
signature or a replayed/old timestamp drops the frame (counted in ``bad_signatures``),
a good one gives ``signed=True``, an unsigned frame is decoded with ``signed=False``
(or dropped if unsigned frames are not accepted), counted in ``unsigned``. Without a
configuration, signed frames are decoded without checking the signature (no key),
also with ``signed=False``.
"""

from __future__ import annotations

import logging
import re
import struct
import threading

from mavlink_bridge.errors import LinkError
from mavlink_bridge import messages as mm
from mavlink_bridge.signing import SignatureCheck, signing_state

log = logging.getLogger(__name__)

_dialect = None
_dialect_lock = threading.Lock()
_name_to_class: dict = {}

_MAGIC_RE = re.compile(b"[\xfd\xfe]")
_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
_HEADER_V1 = 6
_HEADER_V2 = 10
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01


def dialect():
    """pymavlink's MAVLink 2 ``ardupilotmega`` dialect module, imported on first use.

    Returns
    -------
    module
        ``pymavlink.dialects.v20.ardupilotmega`` with ``ESC_STATUS`` and
        ``PROTOCOL_VERSION`` registered.

    Raises
    ------
    LinkError
        pymavlink is not installed.
    """
    global _dialect
    if _dialect is not None:
        return _dialect
    with _dialect_lock:
        if _dialect is None:
            try:
                from pymavlink.dialects.v20 import ardupilotmega as d
            except ImportError as exc:
                raise LinkError("pymavlink is not installed (pip install pymavlink)") from exc
            for msg_id, name, fields, crc_extra in _WIP_MESSAGES:
                if msg_id not in d.mavlink_map:
                    d.mavlink_map[msg_id] = _wip_class(d, msg_id, name, fields, crc_extra)
            _name_to_class.update({cls.msgname: cls for cls in d.mavlink_map.values()})
            _dialect = d
    return _dialect


def _wip_class(d, msg_id: int, name: str, fields: list, crc_extra: int):
    """A pymavlink message class for a ``<wip/>`` message of ``common.xml``, as
    pymavlink would generate it.

    Parameters
    ----------
    d : module
        The dialect.
    msg_id, name, crc_extra : int, str, int
        As in the XML (CRC extra as pymavlink's generator computes it).
    fields : list of (name, C type, array length)
        In XML order; the wire order is the generator's (largest type first, stable).
    """
    sizes = {"uint64_t": 8, "int64_t": 8, "double": 8, "uint32_t": 4, "int32_t": 4,
             "float": 4, "uint16_t": 2, "int16_t": 2, "uint8_t": 1, "int8_t": 1}
    codes = {"uint64_t": "Q", "int64_t": "q", "double": "d", "uint32_t": "I", "int32_t": "i",
             "float": "f", "uint16_t": "H", "int16_t": "h", "uint8_t": "B", "int8_t": "b"}
    names = [f[0] for f in fields]
    wire = sorted(range(len(fields)), key=lambda i: -sizes[fields[i][1]])
    fmt = "<" + "".join(f"{fields[i][2] or ''}{codes[fields[i][1]]}" for i in wire)
    unpacker = struct.Struct(fmt)

    def __init__(self, *values):
        d.MAVLink_message.__init__(self, msg_id, name)
        self._fieldnames = names
        self._instance_field = None
        self._instance_offset = -1
        for field_name, value in zip(names, values):
            setattr(self, field_name, value)

    def pack(self, mav, force_mavlink1=False):
        flat = []
        for i in wire:
            value = getattr(self, names[i])
            flat.extend(value if fields[i][2] else [value])
        return self._pack(mav, crc_extra, unpacker.pack(*flat), force_mavlink1=force_mavlink1)

    attrs = dict(
        id=msg_id, msgname=name, fieldnames=names,
        ordered_fieldnames=[names[i] for i in wire],
        fieldtypes=[f[1] for f in fields], fielddisplays_by_name={}, fieldenums_by_name={},
        fieldunits_by_name={},
        native_format=bytearray(("<" + "".join(codes[fields[i][1]] for i in wire)).encode()),
        # As generated: orders by XML position, lengths and array lengths by wire position.
        orders=[wire.index(i) for i in range(len(fields))],
        lengths=[fields[i][2] or 1 for i in wire], array_lengths=[fields[i][2] for i in wire],
        crc_extra=crc_extra, unpacker=unpacker, instance_field=None, instance_offset=-1,
        __init__=__init__, pack=pack)
    return type(f"MAVLink_{name.lower()}_message", (d.MAVLink_message,), attrs)


#: ``<wip/>`` messages of ``common.xml`` that pymavlink's dialects leave out:
#: (id, name, fields in XML order, CRC extra).
_WIP_MESSAGES = (
    (mm.MSG_ID_ESC_STATUS, "ESC_STATUS",
     [("index", "uint8_t", 0), ("time_usec", "uint64_t", 0), ("rpm", "int32_t", 4),
      ("voltage", "float", 4), ("current", "float", 4)], 10),
    (mm.MSG_ID_PROTOCOL_VERSION, "PROTOCOL_VERSION",
     [("version", "uint16_t", 0), ("min_version", "uint16_t", 0), ("max_version", "uint16_t", 0),
      ("spec_version_hash", "uint8_t", 8), ("library_version_hash", "uint8_t", 8)], 217),
)


# ------------------------------------------------------------------ conversion: out


def _text(value: str, max_bytes: int, what: str) -> bytes:
    raw = str(value).encode("utf-8")
    if len(raw) > max_bytes:
        log.debug("%s truncated to %d bytes: %r", what, max_bytes, value)
        raw = raw[:max_bytes]
        # Do not leave half a UTF-8 character at the end.
        raw = raw.decode("utf-8", errors="ignore").encode("utf-8")
    return raw


def to_pymavlink(message):
    """Build the pymavlink message object for one of our dataclasses.

    Parameters
    ----------
    message : mavlink_bridge.messages.Message

    Returns
    -------
    pymavlink.dialects.v20.ardupilotmega.MAVLink_message

    Raises
    ------
    LinkError
        Not a message this bridge can send, or a field that does not fit.
    """
    d = dialect()
    m = message
    try:
        if isinstance(m, mm.Heartbeat):
            return d.MAVLink_heartbeat_message(m.type, m.autopilot, m.base_mode, m.custom_mode,
                                               m.system_status, m.mavlink_version)
        if isinstance(m, mm.DistanceSensor):
            return d.MAVLink_distance_sensor_message(
                m.time_boot_ms, m.min_distance_cm, m.max_distance_cm, m.current_distance_cm, m.type,
                m.id, m.orientation, m.covariance_cm2, m.horizontal_fov_rad, m.vertical_fov_rad,
                list(m.quaternion), m.signal_quality)
        if isinstance(m, mm.VfrHud):
            return d.MAVLink_vfr_hud_message(m.airspeed_m_s, m.groundspeed_m_s, m.heading_deg,
                                             m.throttle_pct, m.alt_m, m.climb_m_s)
        if isinstance(m, mm.ServoOutputRaw):
            return d.MAVLink_servo_output_raw_message(m.time_usec, m.port, *m.servo_raw_us)
        if isinstance(m, mm.EscStatus):
            return d.mavlink_map[mm.MSG_ID_ESC_STATUS](m.index, m.time_usec, list(m.rpm),
                                                       list(m.voltage_v), list(m.current_a))
        if isinstance(m, mm.EscTelemetry):
            cls = d.mavlink_map[mm.ESC_TELEMETRY_MSG_IDS[m.index]]
            return cls(list(m.temperature_c), [round(v * 100.0) for v in m.voltage_v],
                       [round(a * 100.0) for a in m.current_a], list(m.total_current_mah),
                       list(m.rpm), list(m.count))
        if isinstance(m, mm.ScaledPressure):
            return d.MAVLink_scaled_pressure_message(m.time_boot_ms, m.press_abs_hpa, m.press_diff_hpa,
                                                     round(m.temperature_c * 100.0),
                                                     round(m.temperature_press_diff_c * 100.0))
        if isinstance(m, mm.CommandLong):
            return d.MAVLink_command_long_message(m.target_system, m.target_component, m.command,
                                                  m.confirmation, *m.params)
        if isinstance(m, mm.CommandInt):
            return d.MAVLink_command_int_message(m.target_system, m.target_component, m.frame,
                                                 m.command, m.current, m.autocontinue, *m.params,
                                                 m.x, m.y, m.z)
        if isinstance(m, mm.ProtocolVersion):
            return d.mavlink_map[mm.MSG_ID_PROTOCOL_VERSION](
                m.version, m.min_version, m.max_version, list(m.spec_version_hash),
                list(m.library_version_hash))
        if isinstance(m, mm.AutopilotVersion):
            return d.MAVLink_autopilot_version_message(
                m.capabilities, m.flight_sw_version, m.middleware_sw_version, m.os_sw_version,
                m.board_version, [0] * 8, [0] * 8, [0] * 8, m.vendor_id, m.product_id, m.uid,
                [0] * 18)
        if isinstance(m, mm.FileTransferProtocol):
            return d.MAVLink_file_transfer_protocol_message(
                m.target_network, m.target_system, m.target_component, list(m.payload))
        if isinstance(m, mm.CommandAck):
            return d.MAVLink_command_ack_message(m.command, m.result, m.progress, m.result_param2,
                                                 m.target_system, m.target_component)
        if isinstance(m, mm.StatusText):
            return d.MAVLink_statustext_message(m.severity, _text(m.text, mm.STATUSTEXT_MAX_BYTES,
                                                                  "STATUSTEXT"), 0, 0)
        if isinstance(m, mm.SystemTime):
            return d.MAVLink_system_time_message(m.time_unix_usec, m.time_boot_ms)
        if isinstance(m, mm.LocalPositionNed):
            return d.MAVLink_local_position_ned_message(m.time_boot_ms, m.x_m, m.y_m, m.z_m,
                                                        m.vx_m_s, m.vy_m_s, m.vz_m_s)
        if isinstance(m, mm.GlobalPositionInt):
            return d.MAVLink_global_position_int_message(
                m.time_boot_ms, m.lat_e7, m.lon_e7, m.alt_mm, m.relative_alt_mm, m.vx_cm_s,
                m.vy_cm_s, m.vz_cm_s, m.hdg_cdeg)
        if isinstance(m, mm.Attitude):
            return d.MAVLink_attitude_message(m.time_boot_ms, m.roll_rad, m.pitch_rad, m.yaw_rad,
                                              m.rollspeed_rad_s, m.pitchspeed_rad_s, m.yawspeed_rad_s)
        if isinstance(m, mm.SetPositionTargetLocalNed):
            return d.MAVLink_set_position_target_local_ned_message(
                m.time_boot_ms, m.target_system, m.target_component, m.coordinate_frame, m.type_mask,
                m.x_m, m.y_m, m.z_m, m.vx_m_s, m.vy_m_s, m.vz_m_s, m.afx, m.afy, m.afz, m.yaw_rad,
                m.yaw_rate_rad_s)
        if isinstance(m, mm.SetMode):
            return d.MAVLink_set_mode_message(m.target_system, m.base_mode, m.custom_mode)
        if isinstance(m, mm.ParamValue):
            return d.MAVLink_param_value_message(_text(m.param_id, 16, "param_id"), m.param_value,
                                                 m.param_type, m.param_count, m.param_index)
        if isinstance(m, mm.ParamSet):
            return d.MAVLink_param_set_message(m.target_system, m.target_component,
                                               _text(m.param_id, 16, "param_id"), m.param_value,
                                               m.param_type)
        if isinstance(m, mm.ParamRequestRead):
            return d.MAVLink_param_request_read_message(m.target_system, m.target_component,
                                                        _text(m.param_id, 16, "param_id"),
                                                        m.param_index)
        if isinstance(m, mm.ParamRequestList):
            return d.MAVLink_param_request_list_message(m.target_system, m.target_component)
        if isinstance(m, mm.NamedValueFloat):
            return d.MAVLink_named_value_float_message(
                m.time_boot_ms, _text(m.name, mm.NAMED_VALUE_NAME_MAX_BYTES, "NAMED_VALUE_FLOAT name"),
                m.value)
        if isinstance(m, mm.Other):
            return _other_to_pymavlink(d, m)
    except LinkError:
        raise
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise LinkError(f"cannot encode {type(m).__name__}: {exc}") from exc
    raise LinkError(f"cannot send {type(m).__name__}: not a mavlink_bridge message")


def _other_to_pymavlink(d, m: mm.Other):
    cls = _name_to_class.get(m.name)
    if cls is None:
        raise LinkError(f"cannot send Other({m.name!r}): no such message in the ardupilotmega dialect")
    unknown = set(m.fields) - set(cls.fieldnames)
    if unknown:
        raise LinkError(f"cannot send Other({m.name!r}): unknown fields {sorted(unknown)}")
    values = []
    # array_lengths follow the wire order, fieldnames and fieldtypes the XML order.
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        length = lengths[name]
        value = m.fields.get(name, 0 if length == 0 or ftype == "char" else [0] * length)
        if ftype == "char":
            value = _text(value if value != 0 else "", max(length, 1), name)
        elif length:
            value = list(value) + [0] * (length - len(value))
        values.append(value)
    return cls(*values)


# ------------------------------------------------------------------- conversion: in


def _plain(value):
    if isinstance(value, (list, tuple)):
        return tuple(value)
    if isinstance(value, (bytes, bytearray)):
        return bytes(value).decode("utf-8", errors="replace")
    return value


def _chars(msg, name: str) -> str:
    """A char[] field as UTF-8 text (pymavlink decodes it as ASCII, replacing the rest;
    its raw bytes are kept in ``_<name>_raw``)."""
    raw = getattr(msg, f"_{name}_raw", None)
    if isinstance(raw, (bytes, bytearray)):
        return bytes(raw).split(b"\x00", 1)[0].decode("utf-8", errors="replace")
    return _plain(getattr(msg, name))


def from_pymavlink(msg):
    """Our dataclass for a decoded pymavlink message (:class:`~mavlink_bridge.messages.Other`
    for those we do not model)."""
    i = msg.get_msgId()
    if i == mm.MSG_ID_HEARTBEAT:
        return mm.Heartbeat(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status,
                            msg.mavlink_version)
    if i == mm.MSG_ID_DISTANCE_SENSOR:
        return mm.DistanceSensor(msg.time_boot_ms, msg.min_distance, msg.max_distance,
                                 msg.current_distance, msg.type, msg.id, msg.orientation,
                                 msg.covariance, msg.horizontal_fov, msg.vertical_fov,
                                 msg.signal_quality, tuple(msg.quaternion))
    if i == mm.MSG_ID_VFR_HUD:
        return mm.VfrHud(msg.airspeed, msg.groundspeed, msg.heading, msg.throttle, msg.alt, msg.climb)
    if i == mm.MSG_ID_SERVO_OUTPUT_RAW:
        return mm.ServoOutputRaw(msg.time_usec, msg.port,
                                 tuple(getattr(msg, f"servo{k}_raw") for k in range(1, 17)))
    if i == mm.MSG_ID_ESC_STATUS:
        return mm.EscStatus(msg.index, msg.time_usec, tuple(msg.rpm), tuple(msg.voltage),
                            tuple(msg.current))
    if i in _ESC_TELEMETRY_INDEX:
        return mm.EscTelemetry(_ESC_TELEMETRY_INDEX[i], tuple(msg.temperature),
                               tuple(v / 100.0 for v in msg.voltage), tuple(a / 100.0 for a in msg.current),
                               tuple(msg.totalcurrent), tuple(msg.rpm), tuple(msg.count))
    if i == mm.MSG_ID_SCALED_PRESSURE:
        return mm.ScaledPressure(msg.time_boot_ms, msg.press_abs, msg.press_diff, msg.temperature / 100.0,
                                 msg.temperature_press_diff / 100.0)
    if i == mm.MSG_ID_COMMAND_LONG:
        return mm.CommandLong(msg.target_system, msg.target_component, msg.command, msg.confirmation,
                              (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                               msg.param7))
    if i == mm.MSG_ID_COMMAND_INT:
        return mm.CommandInt(msg.target_system, msg.target_component, msg.command, msg.frame,
                             msg.current, msg.autocontinue,
                             (msg.param1, msg.param2, msg.param3, msg.param4), msg.x, msg.y, msg.z)
    if i == mm.MSG_ID_PROTOCOL_VERSION:
        return mm.ProtocolVersion(msg.version, msg.min_version, msg.max_version,
                                  tuple(msg.spec_version_hash), tuple(msg.library_version_hash))
    if i == mm.MSG_ID_AUTOPILOT_VERSION:
        return mm.AutopilotVersion(msg.capabilities, msg.flight_sw_version, msg.middleware_sw_version,
                                   msg.os_sw_version, msg.board_version, msg.vendor_id,
                                   msg.product_id, msg.uid)
    if i == mm.MSG_ID_FILE_TRANSFER_PROTOCOL:
        return mm.FileTransferProtocol(msg.target_network, msg.target_system, msg.target_component,
                                       bytes(msg.payload))
    if i == mm.MSG_ID_COMMAND_ACK:
        return mm.CommandAck(msg.command, msg.result, msg.target_system, msg.target_component,
                             msg.progress, msg.result_param2)
    if i == mm.MSG_ID_STATUSTEXT:
        return mm.StatusText(msg.severity, _chars(msg, "text"))
    if i == mm.MSG_ID_SYSTEM_TIME:
        return mm.SystemTime(msg.time_unix_usec, msg.time_boot_ms)
    if i == mm.MSG_ID_LOCAL_POSITION_NED:
        return mm.LocalPositionNed(msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
    if i == mm.MSG_ID_GLOBAL_POSITION_INT:
        return mm.GlobalPositionInt(msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.relative_alt,
                                    msg.vx, msg.vy, msg.vz, msg.hdg)
    if i == mm.MSG_ID_ATTITUDE:
        return mm.Attitude(msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed,
                           msg.yawspeed)
    if i == mm.MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
        return mm.SetPositionTargetLocalNed(
            msg.time_boot_ms, msg.target_system, msg.target_component, msg.coordinate_frame,
            msg.type_mask, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz,
            msg.yaw, msg.yaw_rate)
    if i == mm.MSG_ID_SET_MODE:
        return mm.SetMode(msg.target_system, msg.base_mode, msg.custom_mode)
    if i == mm.MSG_ID_PARAM_VALUE:
        return mm.ParamValue(_chars(msg, "param_id"), msg.param_value, msg.param_type, msg.param_count,
                             msg.param_index)
    if i == mm.MSG_ID_PARAM_SET:
        return mm.ParamSet(msg.target_system, msg.target_component, _chars(msg, "param_id"),
                           msg.param_value, msg.param_type)
    if i == mm.MSG_ID_PARAM_REQUEST_READ:
        return mm.ParamRequestRead(msg.target_system, msg.target_component, _chars(msg, "param_id"),
                                   msg.param_index)
    if i == mm.MSG_ID_PARAM_REQUEST_LIST:
        return mm.ParamRequestList(msg.target_system, msg.target_component)
    if i == mm.MSG_ID_NAMED_VALUE_FLOAT:
        return mm.NamedValueFloat(msg.time_boot_ms, _chars(msg, "name"), msg.value)
    return mm.Other(msg.get_type(), {name: (_chars(msg, name) if ftype == "char" else _plain(getattr(msg, name)))
                                     for name, ftype in zip(msg.get_fieldnames(), msg.fieldtypes)})


_ESC_TELEMETRY_INDEX = {msg_id: index for index, msg_id in mm.ESC_TELEMETRY_MSG_IDS.items()}


# ------------------------------------------------------------------------ encoder


class Encoder:
    """Packs messages into MAVLink 2 frames from one (system, component) identity.

    Parameters
    ----------
    source_system : int
        Our MAVLink system id, 1-255.
    source_component : int
        Our component id, 0-255.
    mavlink1 : bool
        Produce MAVLink 1 frames (only for tests and legacy peers: messages with ids
        above 255 and MAVLink 2 extension fields cannot be sent this way).
    signing : SigningConfig or SigningState or None
        Sign the frames (when its ``sign_outgoing`` is set; never MAVLink 1 frames).
        A :class:`~mavlink_bridge.signing.SigningState` is shared with the link's
        :class:`Framer`, so that our timestamps follow the peer's.

    Notes
    -----
    pymavlink's ``MAVLink`` object is not thread-safe (its sequence number, its
    signing timestamp); the lock makes :meth:`encode` safe to call from any thread,
    and the frames come out with consecutive sequence numbers (and increasing signing
    timestamps) in the order they were encoded.
    """

    def __init__(self, source_system: int, source_component: int, mavlink1: bool = False,
                 signing=None):
        d = dialect()
        self._mav = d.MAVLink(None, srcSystem=int(source_system), srcComponent=int(source_component))
        self._mavlink1 = bool(mavlink1)
        self._lock = threading.Lock()
        state = signing_state(signing)
        self._signing = state if state is not None and state.config.sign_outgoing and not mavlink1 else None
        if self._signing is not None:
            # pymavlink signs in MAVLink_message._pack when these are set; the timestamp
            # is set from our clock before every frame (see encode).
            self._mav.signing.secret_key = state.config.key
            self._mav.signing.link_id = state.config.link_id
            self._mav.signing.sign_outgoing = True

    def set_source(self, source_system: int, source_component: int) -> None:
        """Send the next frames as ``(source_system, source_component)``."""
        with self._lock:
            self._mav.srcSystem = int(source_system)
            self._mav.srcComponent = int(source_component)

    @property
    def source(self) -> tuple[int, int]:
        """``(system id, component id)`` of the frames being sent."""
        return self._mav.srcSystem, self._mav.srcComponent

    def encode(self, message) -> bytes:
        """One MAVLink 2 frame for ``message``.

        Raises
        ------
        LinkError
            The message cannot be encoded (wrong type, value out of its field's range).
        """
        pm = to_pymavlink(message)
        with self._lock:
            if self._signing is not None:
                self._mav.signing.timestamp = self._signing.clock.next()
            try:
                frame = pm.pack(self._mav, force_mavlink1=self._mavlink1)
            except (struct.error, TypeError, ValueError, OverflowError) as exc:
                raise LinkError(f"cannot encode {type(message).__name__}: {exc}") from exc
            self._mav.seq = (self._mav.seq + 1) % 256
        return frame


# ------------------------------------------------------------------------- framer


class Framer:
    """Finds and decodes MAVLink frames in received bytes; never raises on bad input.

    Parameters
    ----------
    signing : SigningConfig or SigningState or None
        Check signatures (see the module docstring); a
        :class:`~mavlink_bridge.signing.SigningState` is shared with the link's
        :class:`Encoder`.

    Attributes
    ----------
    bad_frames : int
        Runs of bytes that were not a valid frame (see the module docstring).
    unknown_messages : int
        Frames of message ids the dialect does not define whose checksum is right for
        some CRC extra (see :func:`_crc_fits_some_message`): skipped whole, not decoded.
    bad_signatures : int
        CRC-valid frames dropped by the signature check: wrong signature (another key,
        altered bytes), a timestamp not newer than the last one of its stream (a
        replay), or a new stream starting more than a minute in the past. Always 0
        without signing.
    unsigned : int
        Unsigned frames received with signing configured (decoded if the
        configuration accepts unsigned frames, else dropped). Always 0 without signing.
    """

    def __init__(self, signing=None):
        d = dialect()
        self._mav = d.MAVLink(None)
        self._mav.robust_parsing = True
        self._error = d.MAVError
        self._unknown = d.MAVLink_unknown
        self._buf = bytearray()
        self._signing = signing_state(signing)
        self._quiet = 0
        self._drops_logged: set = set()
        self.bad_frames = 0
        self.unknown_messages = 0
        self.bad_signatures = 0
        self.unsigned = 0

    def feed(self, data: bytes, end_of_datagram: bool = False) -> list:
        """Decode what ``data`` completes.

        Parameters
        ----------
        data : bytes
            Newly received bytes (a stream chunk or a whole datagram).
        end_of_datagram : bool
            The bytes end a datagram: a frame cannot continue into the next one, so a
            frame start whose frame would run past the end is not a frame (the search
            goes on one byte further, so a corrupted length never hides the frames
            after it in the same datagram) and whatever incomplete frame remains is
            counted as bad and dropped (otherwise a truncated frame would eat the start
            of the next datagram).

        Returns
        -------
        list of (message, system_id, component_id)
            Messages as :mod:`mavlink_bridge.messages` dataclasses.
        """
        return [(m, s, c) for m, s, c, _ in self.feed_frames(data, end_of_datagram)]

    def feed_frames(self, data: bytes, end_of_datagram: bool = False) -> list:
        """:meth:`feed`, with whether each frame's signature was verified.

        Returns
        -------
        list of (message, system_id, component_id, signed)
            ``signed`` is True only for a frame whose signature and timestamp were
            checked with our key.
        """
        buf = self._buf
        buf += data
        out = []
        i = 0
        n = len(buf)
        # Bytes before ``quiet`` belong to a frame already counted (the signature block
        # of one in bad_signatures, an unknown message's in unknown_messages): searched
        # again for a frame start, not counted as junk.
        quiet = self._quiet
        while i < n:
            match = _MAGIC_RE.search(buf, i)
            if match is None:
                self.bad_frames += n > quiet
                i = n
                break
            j = match.start()
            if j > i:
                self.bad_frames += j > quiet
                i = j
            if n - i < 3:
                break
            if buf[i] == _MAGIC_V2:
                flags = buf[i + 2]
                if flags & ~_IFLAG_SIGNED:
                    self.bad_frames += i >= quiet
                    i += 1
                    continue
                total = _HEADER_V2 + buf[i + 1] + 2 + (_SIGNATURE_LEN if flags & _IFLAG_SIGNED else 0)
            else:
                total = _HEADER_V1 + buf[i + 1] + 2
            if n - i < total:
                if not end_of_datagram:
                    break      # wait for the rest of the frame
                self.bad_frames += i >= quiet
                i += 1
                continue
            frame = bytearray(buf[i:i + total])
            decoded = self._decode(frame)
            if decoded is _UNKNOWN:
                # A frame of a message this dialect does not define (PX4's EVENT, a newer
                # common.xml): not ours to decode, and not a bad frame either. Its bytes
                # are still searched (junk passes the CRC test 1 time in 256, and must
                # not hide a real frame), but what is found in them is not counted.
                self.unknown_messages += 1
                quiet = max(quiet, i + total)
                i += 1
                continue
            if decoded is None:
                self.bad_frames += i >= quiet
                i += 1     # resynchronise on the next start byte, as the C library does
                continue
            i += total     # a CRC-valid frame: its bytes are not searched again
            signed = False
            if self._signing is not None:
                verdict = self._signing.check(frame)
                if verdict is SignatureCheck.SIGNED:
                    signed = True
                elif verdict is SignatureCheck.UNSIGNED:
                    self.unsigned += 1
                    if not self._signing.config.accept_unsigned:
                        self._log_drop(verdict, decoded)
                        continue
                else:
                    self.bad_signatures += 1
                    self._log_drop(verdict, decoded)
                    if verdict is SignatureCheck.BAD_SIGNATURE:
                        # The CRC does not cover the 13 signature bytes: a frame cut short
                        # there took them from the next frame. Search them again.
                        quiet = i
                        restart = _MAGIC_RE.search(buf, i - _SIGNATURE_LEN, i)
                        if restart is not None:
                            i = restart.start()
                    continue
            out.append((*decoded, signed))
        del buf[:i]
        self._quiet = max(quiet - i, 0)
        if end_of_datagram and buf:
            self.bad_frames += len(buf) > self._quiet
            buf.clear()
            self._quiet = 0
        return out

    def _log_drop(self, verdict, decoded) -> None:
        if verdict in self._drops_logged:      # once per reason, not per frame
            return
        self._drops_logged.add(verdict)
        message, system_id, component_id = decoded
        log.warning("dropping %s frames (first: %s from %d/%d)%s", verdict.value,
                    type(message).__name__, system_id, component_id,
                    "; counted in stats.unsigned" if verdict is SignatureCheck.UNSIGNED
                    else "; counted in stats.bad_signatures")

    def _decode(self, frame: bytearray):
        try:
            pm = self._mav.decode(frame)
        except self._error:
            return None
        except Exception:    # pymavlink can fail in unexpected ways on garbage
            log.debug("pymavlink failed to decode a frame", exc_info=True)
            return None
        if isinstance(pm, self._unknown):
            return _UNKNOWN if _crc_fits_some_message(frame) else None
        try:
            message = from_pymavlink(pm)
        except (TypeError, ValueError, AttributeError):
            log.debug("cannot convert %s", pm.get_type(), exc_info=True)
            return None
        return message, pm.get_srcSystem(), pm.get_srcComponent()


#: :meth:`Framer._decode`'s answer for a well-formed frame of an unknown message id.
_UNKNOWN = object()


def _crc_fits_some_message(frame: bytearray) -> bool:
    """Whether a frame of an unknown message id has a checksum that some CRC extra
    (0-255) makes right.

    The CRC extra of a message we do not know is unknown, so its checksum cannot be
    checked; but junk whose checksum fits none of the 256 possible extras is no frame
    (random bytes pass with probability 1/256, against 1 for a real frame). The
    MAVLink C library counts every unknown id as a bad CRC; routers (mavlink-router)
    pass them on: this is the middle way, so that PX4's messages that
    ``ardupilotmega.xml`` lacks are counted apart from corruption.
    """
    header = _HEADER_V2 if frame[0] == _MAGIC_V2 else _HEADER_V1
    end = header + frame[1]
    crc = dialect().x25crc(frame[1:end]).crc
    wanted = frame[end] | (frame[end + 1] << 8)
    for extra in range(256):
        # One more byte of X.25 (MCRF4XX), as x25crc.accumulate does.
        tmp = (extra ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        if ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF == wanted:
            return True
    return False


# ------------------------------------------------------------------------- checks


def check_constants() -> list[str]:
    """Compare the constants of :mod:`mavlink_bridge.messages` with pymavlink's.

    Returns
    -------
    list of str
        One line per constant whose value differs from the dialect's (empty when all
        agree). Constants the dialect does not define are skipped, except
        ``MSG_ID_*``, which must name a message the codec can encode.
    """
    d = dialect()
    problems = []
    for name in dir(mm):
        value = getattr(mm, name)
        if not name.isupper() or not isinstance(value, int):
            continue
        theirs_name = "MAVLINK_" + name if name.startswith("MSG_ID_") else name
        theirs = getattr(d, theirs_name, None)
        if name.startswith("MSG_ID_"):
            cls = d.mavlink_map.get(value)
            if cls is None or cls.msgname != name[len("MSG_ID_"):]:
                problems.append(f"{name} = {value}: the dialect's message {value} is "
                                f"{getattr(cls, 'msgname', None)}")
                continue
        if theirs is not None and theirs != value:
            problems.append(f"{name} = {value}, pymavlink has {theirs}")
    return problems
