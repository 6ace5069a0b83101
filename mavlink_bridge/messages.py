"""The MAVLink messages this project uses, as small frozen dataclasses (no pymavlink here).

Everything that crosses :class:`mavlink_bridge.link.Link` is one of these classes;
pymavlink's own message objects never leave :mod:`mavlink_bridge.codec`. Field names
follow the MAVLink definitions (``common.xml`` / ``ardupilotmega.xml``) with the unit
appended where MAVLink has one (``alt_m``, ``press_abs_hpa``, ``servo_raw_us``); values
are converted where MAVLink uses scaled integers (``SCALED_PRESSURE.temperature`` is
cdegC on the wire and :attr:`ScaledPressure.temperature_c` here, ESC telemetry's cV/cA
become volts/amperes). Units stay as on the wire where the wire unit is already the
natural one (``DISTANCE_SENSOR`` distances in cm, as ArduPilot and PX4 document them).

Wire precision: MAVLink ``float`` fields are IEEE single precision, so a value comes
back as ``float(numpy.float32(value))``; integer fields must fit their MAVLink type
(encoding raises :class:`~mavlink_bridge.errors.LinkError` otherwise). Sequences are
normalised to tuples of the message's fixed array length (shorter ones are padded
with zeros), so a message compares equal to its decoded copy.

Constants are the values of MAVLink ``common.xml`` / ``ardupilotmega.xml`` (checked
against pymavlink by ``mavlink_bridge.codec.check_constants``, which a test runs).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import ClassVar, Union

# ----------------------------------------------------------------------------- ids

#: MAVLink message ids by name (``MAVLINK_MSG_ID_*`` in ``common.xml``).
MSG_ID_HEARTBEAT = 0
MSG_ID_SYSTEM_TIME = 2
MSG_ID_SET_MODE = 11
MSG_ID_PARAM_REQUEST_READ = 20
MSG_ID_PARAM_REQUEST_LIST = 21
MSG_ID_PARAM_VALUE = 22
MSG_ID_PARAM_SET = 23
MSG_ID_SCALED_PRESSURE = 29
MSG_ID_ATTITUDE = 30
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_GLOBAL_POSITION_INT = 33
MSG_ID_SERVO_OUTPUT_RAW = 36
MSG_ID_COMMAND_INT = 75
MSG_ID_VFR_HUD = 74
MSG_ID_COMMAND_LONG = 76
MSG_ID_COMMAND_ACK = 77
MSG_ID_SET_POSITION_TARGET_LOCAL_NED = 84
MSG_ID_FILE_TRANSFER_PROTOCOL = 110
MSG_ID_AUTOPILOT_VERSION = 148
MSG_ID_DISTANCE_SENSOR = 132
MSG_ID_MESSAGE_INTERVAL = 244
MSG_ID_NAMED_VALUE_FLOAT = 251
MSG_ID_STATUSTEXT = 253
#: ``ESC_STATUS`` is ``<wip/>`` in ``common.xml``: pymavlink's generated dialects leave
#: it out, so :mod:`mavlink_bridge.codec` defines it (CRC extra 10, 57-byte payload).
#: PX4 streams it; ArduPilot sends ``ESC_TELEMETRY_*`` instead (:class:`EscTelemetry`).
MSG_ID_ESC_STATUS = 291
#: ``PROTOCOL_VERSION`` is ``<wip/>`` in ``common.xml`` too (CRC extra 217, 22 bytes):
#: the codec defines it like ``ESC_STATUS``.
MSG_ID_PROTOCOL_VERSION = 300
MSG_ID_ESC_TELEMETRY_1_TO_4 = 11030
MSG_ID_ESC_TELEMETRY_5_TO_8 = 11031
MSG_ID_ESC_TELEMETRY_9_TO_12 = 11032
MSG_ID_ESC_TELEMETRY_13_TO_16 = 11040

# ------------------------------------------------------------------------- enums

MAV_TYPE_GENERIC = 0
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18

MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12

MAV_COMP_ID_ALL = 0
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191

MAV_STATE_UNINIT = 0
MAV_STATE_BOOT = 1
MAV_STATE_CALIBRATING = 2
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_STATE_EMERGENCY = 6
MAV_STATE_POWEROFF = 7
MAV_STATE_FLIGHT_TERMINATION = 8

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_TEST_ENABLED = 2
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_HIL_ENABLED = 32
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_SEVERITY_EMERGENCY = 0
MAV_SEVERITY_ALERT = 1
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_ERROR = 3
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6
MAV_SEVERITY_DEBUG = 7

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_CANCELLED = 6

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_MOTOR_TEST = 209
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_PROTOCOL_VERSION = 519
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_CMD_USER_1 = 31010
MAV_CMD_USER_2 = 31011

#: ``MAV_PROTOCOL_CAPABILITY`` bits (``AUTOPILOT_VERSION.capabilities``).
MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT = 2
MAV_PROTOCOL_CAPABILITY_COMMAND_INT = 8
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE = 16
MAV_PROTOCOL_CAPABILITY_FTP = 32
MAV_PROTOCOL_CAPABILITY_MAVLINK2 = 8192
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST = 131072

MOTOR_TEST_THROTTLE_PERCENT = 0
MOTOR_TEST_THROTTLE_PWM = 1
MOTOR_TEST_THROTTLE_PILOT = 2

MAV_DISTANCE_SENSOR_LASER = 0
MAV_DISTANCE_SENSOR_ULTRASOUND = 1
MAV_DISTANCE_SENSOR_INFRARED = 2
MAV_DISTANCE_SENSOR_RADAR = 3
MAV_DISTANCE_SENSOR_UNKNOWN = 4

#: ``MAV_SENSOR_ORIENTATION``: 0-7 are yaw 0, 45, ..., 315 deg (forward = 0).
MAV_SENSOR_ROTATION_NONE = 0
MAV_SENSOR_ROTATION_YAW_315 = 7
MAV_SENSOR_ROTATION_PITCH_90 = 24
MAV_SENSOR_ROTATION_PITCH_270 = 25

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9

POSITION_TARGET_TYPEMASK_X_IGNORE = 1
POSITION_TARGET_TYPEMASK_Y_IGNORE = 2
POSITION_TARGET_TYPEMASK_Z_IGNORE = 4
POSITION_TARGET_TYPEMASK_VX_IGNORE = 8
POSITION_TARGET_TYPEMASK_VY_IGNORE = 16
POSITION_TARGET_TYPEMASK_VZ_IGNORE = 32
POSITION_TARGET_TYPEMASK_AX_IGNORE = 64
POSITION_TARGET_TYPEMASK_AY_IGNORE = 128
POSITION_TARGET_TYPEMASK_AZ_IGNORE = 256
POSITION_TARGET_TYPEMASK_YAW_IGNORE = 1024
POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE = 2048

MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

#: ArduCopter custom modes (``HEARTBEAT.custom_mode``).
COPTER_MODE_STABILIZE = 0
COPTER_MODE_GUIDED = 4
COPTER_MODE_LOITER = 5
#: ArduCopter's custom modes by number: the one table of their names, for the
#: companion's logs and STATUSTEXT and for the simulator's autopilot and ground station.
COPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER",
                6: "RTL", 7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 16: "POSHOLD",
                17: "BRAKE", 18: "THROW", 20: "GUIDED_NOGPS", 21: "SMART_RTL"}
#: The same table by name.
COPTER_MODE_BY_NAME = {name: number for number, name in COPTER_MODES.items()}

#: Longest ``STATUSTEXT`` text in one message, bytes (longer text is truncated).
STATUSTEXT_MAX_BYTES = 50


def _tuple_of(values, length: int, kind, name: str) -> tuple:
    values = tuple(kind(v) for v in values)
    if len(values) > length:
        raise ValueError(f"{name} has {len(values)} values; MAVLink carries at most {length}")
    return values + (kind(0),) * (length - len(values))


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


# ------------------------------------------------------------------------ messages


@dataclass(frozen=True)
class Heartbeat:
    """``HEARTBEAT`` (0): type, autopilot, mode and state of a component.

    Attributes
    ----------
    type : int
        ``MAV_TYPE`` (``MAV_TYPE_QUADROTOR``, ``MAV_TYPE_ONBOARD_CONTROLLER``, ...).
    autopilot : int
        ``MAV_AUTOPILOT`` (``MAV_AUTOPILOT_INVALID`` for a non-autopilot component).
    base_mode : int
        ``MAV_MODE_FLAG`` bits.
    custom_mode : int
        Autopilot-specific mode (ArduCopter: ``COPTER_MODE_*``).
    system_status : int
        ``MAV_STATE``.
    mavlink_version : int
        Always 3 on the wire.
    """

    MSG_ID: ClassVar[int] = MSG_ID_HEARTBEAT
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    mavlink_version: int = 3

    @property
    def armed(self) -> bool:
        """True when ``base_mode`` has ``MAV_MODE_FLAG_SAFETY_ARMED``."""
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class VfrHud:
    """``VFR_HUD`` (74); ``throttle_pct`` is ArduPilot's collective throttle, 0-100."""

    MSG_ID: ClassVar[int] = MSG_ID_VFR_HUD
    airspeed_m_s: float
    groundspeed_m_s: float
    heading_deg: int
    throttle_pct: int
    alt_m: float
    climb_m_s: float


@dataclass(frozen=True)
class ServoOutputRaw:
    """``SERVO_OUTPUT_RAW`` (36): PWM of outputs 1-16 (``port`` 0), µs; 0 = unused.

    ``time_usec`` is a uint32 on the wire (it wraps after ~71 minutes).
    """

    MSG_ID: ClassVar[int] = MSG_ID_SERVO_OUTPUT_RAW
    time_usec: int
    port: int
    servo_raw_us: tuple[int, ...]

    def __post_init__(self):
        _set(self, "servo_raw_us", _tuple_of(self.servo_raw_us, 16, int, "servo_raw_us"))


@dataclass(frozen=True)
class EscStatus:
    """``ESC_STATUS`` (291, PX4): rpm, voltage and current of four ESCs from ``index``."""

    MSG_ID: ClassVar[int] = MSG_ID_ESC_STATUS
    index: int
    time_usec: int
    rpm: tuple[int, ...]
    voltage_v: tuple[float, ...]
    current_a: tuple[float, ...]

    def __post_init__(self):
        _set(self, "rpm", _tuple_of(self.rpm, 4, int, "rpm"))
        _set(self, "voltage_v", _tuple_of(self.voltage_v, 4, float, "voltage_v"))
        _set(self, "current_a", _tuple_of(self.current_a, 4, float, "current_a"))


#: First ESC index of each ArduPilot ``ESC_TELEMETRY_*`` message id.
ESC_TELEMETRY_MSG_IDS = {0: MSG_ID_ESC_TELEMETRY_1_TO_4, 4: MSG_ID_ESC_TELEMETRY_5_TO_8,
                         8: MSG_ID_ESC_TELEMETRY_9_TO_12, 12: MSG_ID_ESC_TELEMETRY_13_TO_16}


@dataclass(frozen=True)
class EscTelemetry:
    """ArduPilot's ``ESC_TELEMETRY_1_TO_4`` ... ``_13_TO_16`` (11030-11032, 11040).

    What ArduPilot streams for BLHeli/DroneCAN ESC telemetry (``ESC_STATUS`` is PX4's).
    ``index`` (0, 4, 8, 12) selects the message id; voltage and current are cV and cA
    on the wire.
    """

    index: int
    temperature_c: tuple[int, ...]
    voltage_v: tuple[float, ...]
    current_a: tuple[float, ...]
    total_current_mah: tuple[int, ...]
    rpm: tuple[int, ...]
    count: tuple[int, ...]

    def __post_init__(self):
        if self.index not in ESC_TELEMETRY_MSG_IDS:
            raise ValueError(f"EscTelemetry.index must be one of {sorted(ESC_TELEMETRY_MSG_IDS)}, "
                             f"got {self.index!r}")
        for name, kind in (("temperature_c", int), ("voltage_v", float), ("current_a", float),
                           ("total_current_mah", int), ("rpm", int), ("count", int)):
            _set(self, name, _tuple_of(getattr(self, name), 4, kind, name))


@dataclass(frozen=True)
class ScaledPressure:
    """``SCALED_PRESSURE`` (29); temperatures are cdegC on the wire (0.01 °C steps)."""

    MSG_ID: ClassVar[int] = MSG_ID_SCALED_PRESSURE
    time_boot_ms: int
    press_abs_hpa: float
    press_diff_hpa: float
    temperature_c: float
    temperature_press_diff_c: float = 0.0


@dataclass(frozen=True)
class DistanceSensor:
    """``DISTANCE_SENSOR`` (132): one range reading, distances in cm.

    Attributes
    ----------
    time_boot_ms : int
        Sender's time since boot, ms (ArduPilot expects it to advance).
    min_distance_cm, max_distance_cm : int
        The sensor's range; ArduPilot's proximity backend drops readings outside it.
    current_distance_cm : int
        The reading.
    type : int
        ``MAV_DISTANCE_SENSOR`` (ultrasound is the nearest to an acoustic sensor).
    id : int
        Sensor id.
    orientation : int
        ``MAV_SENSOR_ORIENTATION`` (0 forward, 25 down).
    covariance_cm2 : int
        Variance of the reading, cm² (255 unknown, 0 not sent).
    horizontal_fov_rad, vertical_fov_rad : float
        Fields of view, rad.
    quaternion : tuple of 4 float
        Sensor orientation when ``orientation`` is ``MAV_SENSOR_ROTATION_CUSTOM``.
    signal_quality : int
        0 unknown, 1 worst ... 100 best.
    """

    MSG_ID: ClassVar[int] = MSG_ID_DISTANCE_SENSOR
    time_boot_ms: int
    min_distance_cm: int
    max_distance_cm: int
    current_distance_cm: int
    type: int
    id: int
    orientation: int
    covariance_cm2: int
    horizontal_fov_rad: float = 0.0
    vertical_fov_rad: float = 0.0
    signal_quality: int = 0
    quaternion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        _set(self, "quaternion", _tuple_of(self.quaternion, 4, float, "quaternion"))


@dataclass(frozen=True)
class CommandLong:
    """``COMMAND_LONG`` (76): ``params`` are param1 ... param7."""

    MSG_ID: ClassVar[int] = MSG_ID_COMMAND_LONG
    target_system: int
    target_component: int
    command: int
    confirmation: int = 0
    params: tuple[float, ...] = (0.0,) * 7

    def __post_init__(self):
        _set(self, "params", _tuple_of(self.params, 7, float, "params"))


@dataclass(frozen=True)
class CommandInt:
    """``COMMAND_INT`` (75): param1 ... param4, ``x`` and ``y`` (int32, e.g. degE7) and
    ``z`` (float), with the ``frame`` of a position."""

    MSG_ID: ClassVar[int] = MSG_ID_COMMAND_INT
    target_system: int
    target_component: int
    command: int
    frame: int = 0
    current: int = 0
    autocontinue: int = 0
    params: tuple[float, ...] = (0.0,) * 4
    x: int = 0
    y: int = 0
    z: float = 0.0

    def __post_init__(self):
        _set(self, "params", _tuple_of(self.params, 4, float, "params"))

    @property
    def all_params(self) -> tuple[float, ...]:
        """The seven parameters as ``COMMAND_LONG`` numbers them (x, y, z as 5-7)."""
        return (*self.params, float(self.x), float(self.y), float(self.z))


@dataclass(frozen=True)
class ProtocolVersion:
    """``PROTOCOL_VERSION`` (300): the MAVLink versions a component speaks (200 = 2.0).

    The hashes are the first 8 bytes of the git hashes of the message definitions and
    of the library (all zero: not known, as the protocol allows).
    """

    MSG_ID: ClassVar[int] = MSG_ID_PROTOCOL_VERSION
    version: int = 200
    min_version: int = 100
    max_version: int = 200
    spec_version_hash: tuple[int, ...] = (0,) * 8
    library_version_hash: tuple[int, ...] = (0,) * 8

    def __post_init__(self):
        _set(self, "spec_version_hash", _tuple_of(self.spec_version_hash, 8, int,
                                                  "spec_version_hash"))
        _set(self, "library_version_hash", _tuple_of(self.library_version_hash, 8, int,
                                                     "library_version_hash"))


@dataclass(frozen=True)
class AutopilotVersion:
    """``AUTOPILOT_VERSION`` (148): capabilities and software version of a component.

    ``flight_sw_version`` is packed as MAVLink suggests: major << 24 | minor << 16 |
    patch << 8 | type (255 = release).
    """

    MSG_ID: ClassVar[int] = MSG_ID_AUTOPILOT_VERSION
    capabilities: int
    flight_sw_version: int = 0
    middleware_sw_version: int = 0
    os_sw_version: int = 0
    board_version: int = 0
    vendor_id: int = 0
    product_id: int = 0
    uid: int = 0


#: Payload bytes of ``FILE_TRANSFER_PROTOCOL`` (its 12-byte FTP header included).
FTP_PAYLOAD_BYTES = 251


@dataclass(frozen=True)
class FileTransferProtocol:
    """``FILE_TRANSFER_PROTOCOL`` (110): one MAVLink FTP request or reply.

    ``payload`` is the FTP packet (header and data, :mod:`mavlink_bridge.ftp`), as
    ``bytes`` of at most :data:`FTP_PAYLOAD_BYTES` (padded with zeros on the wire; a
    decoded one is always that long).
    """

    MSG_ID: ClassVar[int] = MSG_ID_FILE_TRANSFER_PROTOCOL
    target_network: int
    target_system: int
    target_component: int
    payload: bytes

    def __post_init__(self):
        raw = bytes(self.payload)
        if len(raw) > FTP_PAYLOAD_BYTES:
            raise ValueError(f"FileTransferProtocol.payload has {len(raw)} bytes; MAVLink "
                             f"carries at most {FTP_PAYLOAD_BYTES}")
        _set(self, "payload", raw + bytes(FTP_PAYLOAD_BYTES - len(raw)))


@dataclass(frozen=True)
class CommandAck:
    """``COMMAND_ACK`` (77): ``result`` is ``MAV_RESULT``."""

    MSG_ID: ClassVar[int] = MSG_ID_COMMAND_ACK
    command: int
    result: int
    target_system: int = 0
    target_component: int = 0
    progress: int = 0
    result_param2: int = 0


@dataclass(frozen=True)
class StatusText:
    """``STATUSTEXT`` (253): at most :data:`STATUSTEXT_MAX_BYTES` UTF-8 bytes are sent."""

    MSG_ID: ClassVar[int] = MSG_ID_STATUSTEXT
    severity: int
    text: str


@dataclass(frozen=True)
class SystemTime:
    """``SYSTEM_TIME`` (2): Unix time (0 if unknown) and time since boot."""

    MSG_ID: ClassVar[int] = MSG_ID_SYSTEM_TIME
    time_unix_usec: int
    time_boot_ms: int


@dataclass(frozen=True)
class LocalPositionNed:
    """``LOCAL_POSITION_NED`` (32): position and velocity in the local NED frame."""

    MSG_ID: ClassVar[int] = MSG_ID_LOCAL_POSITION_NED
    time_boot_ms: int
    x_m: float
    y_m: float
    z_m: float
    vx_m_s: float
    vy_m_s: float
    vz_m_s: float


@dataclass(frozen=True)
class GlobalPositionInt:
    """``GLOBAL_POSITION_INT`` (33): the fused global position; ``relative_alt_mm`` is
    the height above home (where the vehicle armed), ``vz_cm_s`` positive down."""

    MSG_ID: ClassVar[int] = MSG_ID_GLOBAL_POSITION_INT
    time_boot_ms: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    relative_alt_mm: int
    vx_cm_s: int
    vy_cm_s: int
    vz_cm_s: int
    hdg_cdeg: int = 65535


@dataclass(frozen=True)
class Attitude:
    """``ATTITUDE`` (30): Euler angles and body rates."""

    MSG_ID: ClassVar[int] = MSG_ID_ATTITUDE
    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float


@dataclass(frozen=True)
class SetPositionTargetLocalNed:
    """``SET_POSITION_TARGET_LOCAL_NED`` (84); ``afx``/``afy``/``afz`` are m/s².

    ``type_mask`` bits (``POSITION_TARGET_TYPEMASK_*``) mark the fields to ignore; a
    velocity-only target ignores position (1|2|4), acceleration (64|128|256) and
    usually yaw (1024|2048): ``0b110111000111`` = 3527.
    """

    MSG_ID: ClassVar[int] = MSG_ID_SET_POSITION_TARGET_LOCAL_NED
    time_boot_ms: int
    target_system: int
    target_component: int
    coordinate_frame: int
    type_mask: int
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    vz_m_s: float = 0.0
    afx: float = 0.0
    afy: float = 0.0
    afz: float = 0.0
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0


@dataclass(frozen=True)
class SetMode:
    """``SET_MODE`` (11), deprecated by MAVLink but still handled by ArduPilot."""

    MSG_ID: ClassVar[int] = MSG_ID_SET_MODE
    target_system: int
    base_mode: int
    custom_mode: int


@dataclass(frozen=True)
class ParamValue:
    """``PARAM_VALUE`` (22); ``param_id`` at most 16 characters."""

    MSG_ID: ClassVar[int] = MSG_ID_PARAM_VALUE
    param_id: str
    param_value: float
    param_type: int
    param_count: int
    param_index: int


@dataclass(frozen=True)
class ParamSet:
    """``PARAM_SET`` (23)."""

    MSG_ID: ClassVar[int] = MSG_ID_PARAM_SET
    target_system: int
    target_component: int
    param_id: str
    param_value: float
    param_type: int


@dataclass(frozen=True)
class ParamRequestRead:
    """``PARAM_REQUEST_READ`` (20); ``param_index`` -1 means "use ``param_id``"."""

    MSG_ID: ClassVar[int] = MSG_ID_PARAM_REQUEST_READ
    target_system: int
    target_component: int
    param_id: str
    param_index: int = -1


@dataclass(frozen=True)
class ParamRequestList:
    """``PARAM_REQUEST_LIST`` (21)."""

    MSG_ID: ClassVar[int] = MSG_ID_PARAM_REQUEST_LIST
    target_system: int
    target_component: int


#: Longest ``NAMED_VALUE_FLOAT`` name, bytes.
NAMED_VALUE_NAME_MAX_BYTES = 10


@dataclass(frozen=True)
class NamedValueFloat:
    """``NAMED_VALUE_FLOAT`` (251): a named debug value (the simulator's ``SIM_*`` truth).

    ``name`` is at most :data:`NAMED_VALUE_NAME_MAX_BYTES` UTF-8 bytes (longer names
    raise ValueError: a truncated name would be another value's).
    """

    MSG_ID: ClassVar[int] = MSG_ID_NAMED_VALUE_FLOAT
    time_boot_ms: int
    name: str
    value: float

    def __post_init__(self):
        if len(str(self.name).encode("utf-8")) > NAMED_VALUE_NAME_MAX_BYTES:
            raise ValueError(f"NamedValueFloat.name {self.name!r} is longer than "
                             f"{NAMED_VALUE_NAME_MAX_BYTES} bytes")


@dataclass(frozen=True)
class Other:
    """Any message not modelled above, by its MAVLink name and field values.

    Received messages carry pymavlink's field names and values converted to plain
    Python (arrays as tuples, strings as ``str``). An ``Other`` can also be sent: the
    name must be a message of pymavlink's ``ardupilotmega`` dialect and ``fields`` its
    field names (missing extension fields default to 0).

    Attributes
    ----------
    name : str
        MAVLink message name, e.g. ``"MESSAGE_INTERVAL"``.
    fields : dict
        Field name -> value.
    """

    name: str
    fields: dict = field(default_factory=dict)


Message = Union[Heartbeat, VfrHud, ServoOutputRaw, EscStatus, EscTelemetry, ScaledPressure,
                DistanceSensor, CommandLong, CommandInt, CommandAck, StatusText, SystemTime,
                LocalPositionNed, Attitude, SetPositionTargetLocalNed, SetMode, ParamValue,
                ParamSet, ParamRequestRead, ParamRequestList, NamedValueFloat, ProtocolVersion,
                AutopilotVersion, FileTransferProtocol, Other]

#: Every modelled message class (``Other`` excluded).
MESSAGE_CLASSES = (Heartbeat, VfrHud, ServoOutputRaw, EscStatus, EscTelemetry, ScaledPressure,
                   DistanceSensor, CommandLong, CommandInt, CommandAck, StatusText, SystemTime,
                   LocalPositionNed, Attitude, SetPositionTargetLocalNed, SetMode, ParamValue,
                   ParamSet, ParamRequestRead, ParamRequestList, NamedValueFloat,
                   ProtocolVersion, AutopilotVersion, FileTransferProtocol)


@dataclass(frozen=True)
class Received:
    """A decoded message with its sender and arrival time.

    Attributes
    ----------
    message : Message
    system_id, component_id : int
        Sender's MAVLink ids from the frame header.
    time_s : float
        ``time.monotonic()`` when the frame was decoded.
    signed : bool
        The frame's MAVLink 2 signature and timestamp were verified with the link's
        key (always False on a link opened without ``signing``).
    """

    message: Message
    system_id: int
    component_id: int
    time_s: float
    signed: bool = False


def float32(value: float) -> float:
    """``value`` as it comes back from a MAVLink ``float`` field (single precision)."""
    if math.isnan(value):
        return value
    return struct.unpack("<f", struct.pack("<f", value))[0]


def int32_bytewise(value: int) -> float:
    """``param_value`` of an INT32 parameter encoded bytewise (PX4, QGroundControl): the
    float whose four bytes are the integer's."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def int32_from_bytewise(param_value: float) -> int:
    """The INT32 a bytewise ``param_value`` holds (NaN bit patterns included)."""
    return struct.unpack("<i", struct.pack("<f", param_value))[0]
