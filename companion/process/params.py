"""The companion's settings as MAVLink parameters, and writing them back to the TOML file.

Ground stations (QGroundControl, MAVProxy ``param show/set/fetch``) read and tune the
companion through the parameter protocol on the companion's own component (191):
``PARAM_REQUEST_LIST`` / ``PARAM_REQUEST_READ`` / ``PARAM_SET`` -> ``PARAM_VALUE``.
:class:`ParameterServer` is the protocol logic (pure: no I/O, no clock); :func:`persist`
writes changed values into the user's TOML file.

Behaviour follows ArduPilot's ``GCS_Param.cpp``, which is what these ground stations
expect from a component of an ArduPilot vehicle:

* An unknown ``param_id`` (or an index out of range) gets no answer at all.
* A ``PARAM_SET`` that cannot be applied is answered with a ``PARAM_VALUE`` holding the
  *unchanged* value (ArduPilot does so for a denied write, with a "Param write denied"
  STATUSTEXT), so the ground station stops retrying and shows the value really in use.
  ArduPilot silently drops NaN/inf; here they get the same refusal reply, which a
  ground station handles the same way and which tells the user why.
* Integer values are encoded as the vehicle's ground station expects them. On an
  ArduPilot vehicle (and before any autopilot is heard) C-cast encoding
  (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST``): an ``INT32`` parameter's value is
  the integer converted to a float (``25`` -> ``25.0``). On a PX4 vehicle bytewise
  encoding (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``, what QGroundControl
  uses with PX4): the float's four bytes are the int32's (``25`` -> 3.5e-44). The
  ``param_type`` of an incoming ``PARAM_SET`` is ignored (ArduPilot does the same: the
  table knows each parameter's type). With C-cast, a set of an integer parameter with
  a non-integral value is refused, which also refuses the tiny denormal floats a
  bytewise encoder would send by mistake.
* The whole table is also a file, ``@PARAM/param.pck`` in ArduPilot's packed format
  (:meth:`ParameterServer.param_file`), for MAVLink FTP (:mod:`mavlink_bridge.ftp`):
  MAVProxy's ``param fetch`` reads it in one go instead of waiting for its FTP request
  to time out.

Every accepted value goes through :func:`companion.process.config.merge`, so every rule of
:func:`companion.process.config.validate` and :class:`~companion.control.wallhold.WallHoldConfig`
(including the cross-checks, such as the hold distance inside the sensor's range)
applies to ground-station writes exactly as to the TOML file.
"""

from __future__ import annotations

import logging
import math
import os
import stat
import struct
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomlkit
from tomlkit.exceptions import TOMLKitError
from tomlkit.items import AoT, Table

from companion.process.config import CompanionConfig, merge
from companion.errors import ConfigError
from mavlink_bridge import messages as mm

log = logging.getLogger(__name__)

#: Longest MAVLink parameter id (``PARAM_VALUE.param_id`` is ``char[16]``; a 16-char id
#: has no NUL terminator on the wire).
PARAM_ID_MAX_CHARS = 16


@dataclass(frozen=True)
class ParamSpec:
    """One MAVLink parameter and the configuration key behind it.

    Attributes
    ----------
    param_id : str
        MAVLink id, upper case, at most :data:`PARAM_ID_MAX_CHARS` characters.
    section, key : str
        The setting in :class:`~companion.process.config.CompanionConfig` (``wallhold``,
        ``distance_m``).
    param_type : int
        ``MAV_PARAM_TYPE_REAL32`` or ``MAV_PARAM_TYPE_INT32``.
    """

    param_id: str
    section: str
    key: str
    param_type: int

    @property
    def config_key(self) -> str:
        """``section.key``, as in configuration error messages."""
        return f"{self.section}.{self.key}"


_REAL32 = mm.MAV_PARAM_TYPE_REAL32
_INT32 = mm.MAV_PARAM_TYPE_INT32

#: Every parameter, in index order (``PARAM_VALUE.param_index`` is the position here;
#: append new ones at the end so that indices a ground station cached stay valid).
PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("ACW_HOLD_DIST", "wallhold", "distance_m", _REAL32),
    ParamSpec("ACW_HOLD_KP", "wallhold", "kp_1_s", _REAL32),
    ParamSpec("ACW_HOLD_KI", "wallhold", "ki_1_s2", _REAL32),
    ParamSpec("ACW_HOLD_KD", "wallhold", "kd", _REAL32),
    ParamSpec("ACW_HOLD_FF", "wallhold", "ff", _REAL32),
    ParamSpec("ACW_HOLD_VMAX", "wallhold", "max_speed_m_s", _REAL32),
    ParamSpec("ACW_HOLD_AMAX", "wallhold", "max_accel_m_s2", _REAL32),
    ParamSpec("ACW_HOLD_DBAND", "wallhold", "deadband_m", _REAL32),
    ParamSpec("ACW_HOLD_SAFE", "wallhold", "min_safe_m", _REAL32),
    ParamSpec("ACW_HOLD_LOST", "wallhold", "lost_timeout_s", _REAL32),
    ParamSpec("ACW_HOLD_BRAKE", "wallhold", "brake_s", _REAL32),
    ParamSpec("ACW_MIN_DIST", "sensor", "min_distance_m", _REAL32),
    ParamSpec("ACW_MAX_DIST", "sensor", "max_distance_m", _REAL32),
    ParamSpec("ACW_ORIENT", "sensor", "orientation", _INT32),
    ParamSpec("ACW_SENSOR_ID", "sensor", "id", _INT32),
    ParamSpec("ACW_HOLD_COAST", "wallhold", "coast_s", _REAL32),
)

_BY_ID = {spec.param_id: index for index, spec in enumerate(PARAMETERS)}
assert len(_BY_ID) == len(PARAMETERS)
assert all(len(p.param_id) <= PARAM_ID_MAX_CHARS and p.param_id == p.param_id.upper()
           for p in PARAMETERS)


def short_float(value: float) -> float:
    """The shortest decimal that reads back as the same single-precision float.

    MAVLink carries parameter values as float32, so a ground station's 0.35 arrives
    as 0.3499999940395355; this gives 0.35 back (what the user typed, whenever it had
    at most 7 significant digits), and the same float32 on the wire again.

    Parameters
    ----------
    value : float

    Returns
    -------
    float
        ``value`` itself when it is not finite.
    """
    if not math.isfinite(value):
        return float(value)
    # numpy prints float32 with the shortest digits that round-trip (Dragon4).
    return float(str(np.float32(value)))


def _display(value) -> str:
    if isinstance(value, float):
        return repr(short_float(value)) if math.isfinite(value) else repr(value)
    return repr(value)


@dataclass(frozen=True)
class ParamResult:
    """What one received message asks the companion to do.

    Attributes
    ----------
    replies : tuple of ParamValue
        ``PARAM_VALUE`` messages to send (broadcast), in order.
    config : CompanionConfig or None
        The new configuration when a ``PARAM_SET`` changed a value, else None.
    changed : dict
        ``{section: {key: value}}`` of what changed (empty when nothing did), ready
        for :func:`persist`.
    error : str or None
        One line explaining a refused ``PARAM_SET`` (for the log), naming the
        parameter and the configuration key.
    status : StatusText or None
        A short ``STATUSTEXT`` (warning) for the ground station when a set was refused
        (the full :attr:`error` does not fit in one).
    """

    replies: tuple = ()
    config: CompanionConfig | None = None
    changed: dict = field(default_factory=dict)
    error: str | None = None
    status: mm.StatusText | None = None



class ParameterServer:
    """Answers the MAVLink parameter protocol from a :class:`CompanionConfig`.

    Pure: it holds the current configuration, takes received messages and returns
    what to send and the new configuration; the caller sends, logs and persists.

    Parameters
    ----------
    config : CompanionConfig
    system_id : int
        The vehicle's MAVLink system id (0: not yet known, only broadcasts are
        answered; see :meth:`set_system_id`).
    component_id : int
        The companion's own component id (191).
    """

    def __init__(self, config: CompanionConfig, *, system_id: int, component_id: int,
                 bytewise: bool = False):
        self._config = config
        self._system_id = int(system_id)
        self._component_id = int(component_id)
        self._bytewise = bool(bytewise)

    @property
    def bytewise(self) -> bool:
        """Integer values are sent and read bytewise (PX4), not C-cast (ArduPilot)."""
        return self._bytewise

    def set_bytewise(self, bytewise: bool) -> None:
        """Encode integers bytewise (a PX4 vehicle) or C-cast (ArduPilot) from now on."""
        self._bytewise = bool(bytewise)

    @property
    def config(self) -> CompanionConfig:
        """The configuration the parameters currently show."""
        return self._config

    @property
    def system_id(self) -> int:
        """The system id whose messages are answered (0: only broadcasts)."""
        return self._system_id

    def set_system_id(self, system_id: int) -> None:
        """Answer messages for ``system_id`` from now on (learned from a heartbeat)."""
        self._system_id = int(system_id)

    def set_config(self, config: CompanionConfig) -> tuple:
        """Show ``config`` from now on (it was changed for another reason).

        Returns
        -------
        tuple of ParamValue
            One message per parameter whose wire value changed, to announce the
            change to ground stations (empty when none did).
        """
        before = {spec.param_id: self._wire_value(spec) for spec in PARAMETERS}
        self._config = config
        return tuple(self._value(i) for i, spec in enumerate(PARAMETERS)
                     if self._wire_value(spec) != before[spec.param_id])

    def value_message(self, param_id: str) -> mm.ParamValue:
        """The ``PARAM_VALUE`` of ``param_id`` with the current value.

        Raises
        ------
        KeyError
            No such parameter.
        """
        index = _BY_ID.get(param_id.upper())
        if index is None:
            raise KeyError(f"no parameter {param_id!r}")
        return self._value(index)

    def handle(self, message) -> ParamResult:
        """Answer one received message.

        Parameters
        ----------
        message : mavlink_bridge.messages.Message
            Anything; only parameter requests for this system (or 0) and this
            component (or ``MAV_COMP_ID_ALL``) are answered.

        Returns
        -------
        ParamResult
            Empty for messages that are not for us, unknown ids and indices.
        """
        if not isinstance(message, (mm.ParamRequestList, mm.ParamRequestRead, mm.ParamSet)):
            return ParamResult()
        if message.target_system not in (0, self._system_id):
            return ParamResult()
        if message.target_component not in (mm.MAV_COMP_ID_ALL, self._component_id):
            return ParamResult()
        if isinstance(message, mm.ParamRequestList):
            return ParamResult(replies=tuple(self._value(i) for i in range(len(PARAMETERS))))
        if isinstance(message, mm.ParamRequestRead):
            index = self._lookup(message.param_id, message.param_index)
            if index is None:
                return ParamResult()
            return ParamResult(replies=(self._value(index),))
        return self._set(message)

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _lookup(param_id: str, param_index: int = -1) -> int | None:
        # The protocol: an index other than -1 selects by index and the id is ignored.
        if param_index != -1:
            return param_index if 0 <= param_index < len(PARAMETERS) else None
        # MAVProxy upper-cases names itself; accept any case from other tools.
        return _BY_ID.get(param_id.strip("\x00").upper())

    def _current(self, spec: ParamSpec):
        return getattr(getattr(self._config, spec.section), spec.key)

    def _wire_value(self, spec: ParamSpec) -> float:
        return self._encode(spec, self._current(spec))

    def _encode(self, spec: ParamSpec, value) -> float:
        """``PARAM_VALUE.param_value`` of ``value`` (float32 precision)."""
        if spec.param_type == _INT32 and self._bytewise:
            return mm.int32_bytewise(value)
        return mm.float32(float(value))

    def _value(self, index: int) -> mm.ParamValue:
        spec = PARAMETERS[index]
        return mm.ParamValue(spec.param_id, self._wire_value(spec), spec.param_type,
                             len(PARAMETERS), index)

    def _set(self, message: mm.ParamSet) -> ParamResult:
        index = self._lookup(message.param_id)
        if index is None:
            return ParamResult()
        spec = PARAMETERS[index]
        value = float(message.param_value)
        if spec.param_type == _INT32 and self._bytewise:
            # The float's bits are the integer (NaN bit patterns included).
            new = mm.int32_from_bytewise(value)
            value = float(new)
        elif not math.isfinite(value):
            return self._refuse(index, value, "not a finite number")
        elif spec.param_type == _INT32:
            if not value.is_integer():
                return self._refuse(index, value, f"{spec.config_key} must be a whole number")
            new = int(value)
        else:
            new = short_float(value)
        # Compare as the wire does: a float32 round trip of the current value is no change.
        if self._encode(spec, new) == self._wire_value(spec):
            return ParamResult(replies=(self._value(index),))
        try:
            config = merge(self._config, {spec.section: {spec.key: new}})
        except ConfigError as exc:
            return self._refuse(index, value, str(exc))
        self._config = config
        return ParamResult(replies=(self._value(index),), config=config,
                           changed={spec.section: {spec.key: new}})

    def param_file(self, with_defaults: bool = False) -> bytes:
        """Every parameter in ArduPilot's packed format (``@PARAM/param.pck``).

        The format of ArduPilot's ``AP_Filesystem_Param`` (what MAVProxy's and QGC's
        FTP parameter download decode): a header ``<HHH`` (magic 0x671b, or 0x671c
        with defaults; the count in the file; the total count), then per parameter in
        name order one byte ``type | flags << 4`` (type 3 int32, 4 float; flag 1: a
        default follows), one byte ``common | (len(suffix) - 1) << 4`` (``common``
        leading characters shared with the previous name, at most 15), the suffix, the
        little-endian value and, with defaults, the default when it differs.
        Values are the configuration's own (integers as integers, whatever the
        parameter protocol's encoding).

        Parameters
        ----------
        with_defaults : bool
            Also give each parameter's default (``?withdefaults=1``).

        Returns
        -------
        bytes
        """
        defaults = CompanionConfig()
        out = bytearray(struct.pack("<HHH", 0x671C if with_defaults else 0x671B,
                                    len(PARAMETERS), len(PARAMETERS)))
        previous = b""
        for spec in sorted(PARAMETERS, key=lambda p: p.param_id):
            name = spec.param_id.encode("ascii")
            common = 0
            while common < min(len(name) - 1, len(previous), 15) and \
                    name[common] == previous[common]:
                common += 1
            suffix = name[common:]
            ptype, fmt = (3, "<i") if spec.param_type == _INT32 else (4, "<f")
            value = self._current(spec)
            default = getattr(getattr(defaults, spec.section), spec.key)
            has_default = with_defaults and default != value
            out += bytes([ptype | (0x10 if has_default else 0),
                          common | ((len(suffix) - 1) << 4)]) + suffix
            out += struct.pack(fmt, value)
            if has_default:
                out += struct.pack(fmt, default)
            previous = name
        return bytes(out)

    def _refuse(self, index: int, value: float, reason: str) -> ParamResult:
        spec = PARAMETERS[index]
        shown = _display(value)
        return ParamResult(
            replies=(self._value(index),),
            error=f"{spec.param_id} = {shown} refused: {reason}",
            # ArduPilot's wording, short enough for one STATUSTEXT (50 bytes).
            status=mm.StatusText(mm.MAV_SEVERITY_WARNING, f"{spec.param_id} = {shown} refused"))


# --------------------------------------------------------------------- persistence


def persist(path, changed: dict) -> None:
    """Write ``{section: {key: value}}`` into the TOML file at ``path``.

    Comments, other keys, order and layout of the file stay as they are; a changed
    value keeps its trailing comment at the same column. A missing key is added after
    the last key of its section, a missing section at the end of the file. Floats are
    written with the shortest digits that give the same float32 (0.35, not
    0.3499999940395355). The file is replaced atomically (a temporary file in the
    same directory, fsync, ``os.replace``): a crash or a full disk leaves either the
    old file or the new one, never a partial one.

    Parameters
    ----------
    path : str or path-like
        An existing TOML file (a symbolic link is followed: its target is replaced).
    changed : dict
        ``{section: {key: value}}``, e.g. :attr:`ParamResult.changed`.

    Raises
    ------
    ConfigError
        One line naming the file: missing, unreadable, not writable, not valid TOML,
        a section that is not a table, or the write failed. The file is untouched.
    """
    if not changed:
        return
    path = Path(path)
    target = Path(os.path.realpath(path))
    try:
        text = target.read_text(encoding="utf-8")
        mode = stat.S_IMODE(target.stat().st_mode)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a configuration file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable ({_one_line(exc)})") from exc
    if not os.access(target, os.W_OK):
        raise ConfigError(f"{path}: not writable, the change was not saved")
    try:
        doc = tomlkit.parse(text)
    except TOMLKitError as exc:
        raise ConfigError(f"{path}: not valid TOML ({_one_line(exc)})") from exc

    for section, values in changed.items():
        table = doc.get(section)
        if table is None:
            table = tomlkit.table()
            doc.add(section, table)
            table = doc[section]
        elif not isinstance(table, dict):
            raise ConfigError(f"{path}: {section} is not a table ([{section}]), "
                              f"the change was not saved")
        for key, value in values.items():
            _set_key(table, key, _toml_value(value))

    new_text = tomlkit.dumps(doc)
    # Check what will be written with the reader the companion loads it with.
    try:
        written = tomllib.loads(new_text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: the change cannot be written as TOML ({_one_line(exc)})") from exc
    for section, values in changed.items():
        for key, value in values.items():
            if written.get(section, {}).get(key) != _plain(_toml_value(value)):
                raise ConfigError(f"{path}: {section}.{key} would not read back as "
                                  f"{_display(value)}, the change was not saved")
    _replace_atomically(target, new_text, mode, shown=path)
    log.debug("%s: saved %s", path, changed)


def _one_line(exc) -> str:
    return " ".join(str(exc).split())


def _toml_value(value):
    if isinstance(value, bool):
        return value
    if isinstance(value, float):
        return short_float(value)
    if isinstance(value, tuple):
        return [_toml_value(v) for v in value]
    return value


def _plain(value):
    return [_plain(v) for v in value] if isinstance(value, list) else value


def _set_key(table, key: str, value) -> None:
    if key in table:
        if not hasattr(table, "item"):       # a table split in parts: no layout to keep
            table[key] = value
            return
        old = table.item(key)
        old_width = len(old.as_string()) + len(old.trivia.comment_ws)
        had_comment = bool(old.trivia.comment)
        table[key] = value          # tomlkit keeps the old item's comment
        if had_comment:
            # Keep the comment at its column (at least one space before it).
            new = table.item(key)
            new.trivia.comment_ws = " " * max(1, old_width - len(new.as_string()))
        return
    item = tomlkit.item(value)
    # tomlkit's add() puts a new key after everything in the table's body, which
    # includes the comments and blank lines that introduce the next section: insert
    # it after the section's last key instead (plain [tables] only; inline tables
    # and split tables keep add(), which places them correctly).
    insert_at = getattr(table.value, "_insert_at", None) if isinstance(table, Table) else None
    if insert_at is not None:
        body = table.value.body
        last = None
        for i, (k, v) in enumerate(body):
            if k is not None and not isinstance(v, (Table, AoT)):
                last = i
        if last is not None and last + 1 < len(body):
            item.trivia.indent = body[last][1].trivia.indent
            insert_at(last + 1, key, item)
            return
    table[key] = item


def _replace_atomically(target: Path, text: str, mode: int, shown: Path) -> None:
    directory = target.parent
    tmp_name = None
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())
        os.replace(tmp_name, target)
        tmp_name = None
    except OSError as exc:
        raise ConfigError(f"{shown}: cannot write ({_one_line(exc)}), "
                          f"the change was not saved") from exc
    finally:
        if tmp_name is not None:
            try:
                os.unlink(tmp_name)
            except OSError:
                pass
    # The rename itself survives a power cut only once the directory is on disk.
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
