"""The companion's configuration: one immutable object, validated at load time.

Precedence: command line > environment (``COMPANION_<SECTION>_<KEY>``, e.g.
``COMPANION_LINK_URL``) > the TOML file (``--config``, default
``params/companion.toml`` when it exists) > the defaults below. Every problem is a
:class:`~companion.errors.ConfigError` whose message names the key
(``sensor.max_distance_m``), so a user can find it in the file.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from companion.errors import ConfigError
from companion.estimation.estimator import EstimatorConfig, config_from_mapping
from companion.control.wallhold import WallHoldConfig

#: The example configuration installed with the sources.
DEFAULT_CONFIG_PATH = Path("params/companion.toml")

THROTTLE_SOURCES = ("vfr_hud", "servo_output_raw", "esc_rpm")
TEMPERATURE_SOURCES = ("fixed", "scaled_pressure")


@dataclass(frozen=True)
class IdentityConfig:
    """Who the companion is on the MAVLink network.

    It speaks from start-up (heartbeats, parameters and commands answered) with
    ``system_id``; with ``follow_autopilot`` it takes the system id of the first
    autopilot it hears (the vehicle's: a component shares its vehicle's id), else it
    keeps ``system_id`` and only an autopilot of that id is its vehicle.
    """

    system_id: int = 1            # ours until an autopilot is heard (0, in older files: 1)
    follow_autopilot: bool = True  # then the first autopilot's id
    component_id: int = 191       # MAV_COMP_ID_ONBOARD_COMPUTER

    @property
    def start_system_id(self) -> int:
        """The system id the companion speaks with before it hears an autopilot."""
        return self.system_id or 1


@dataclass(frozen=True)
class LinkConfig:
    url: str = "udpin:0.0.0.0:14550"
    baud: int = 57600
    autopilot_timeout_s: float = 3.0     # no heartbeat for this long: autopilot lost
    stream_rate_hz: float = 20.0         # rate requested for throttle/temperature messages


@dataclass(frozen=True)
class AudioConfig:
    source: str = "mic"                  # mic, mic:DEVICE, wav:PATH, stdin
    sample_rate_hz: int = 44100
    channel: int = -1                    # -1: the only / first channel
    block_frames: int = 1024


@dataclass(frozen=True)
class SensorConfig:
    id: int = 0
    orientation: int = 0                 # MAV_SENSOR_ORIENTATION: 0 forward, 25 down
    type: int = 1                        # MAV_DISTANCE_SENSOR_ULTRASOUND: the nearest to acoustic
    min_distance_m: float = 0.05
    max_distance_m: float = 1.5
    horizontal_fov_deg: float = 60.0
    vertical_fov_deg: float = 60.0
    keepalive: bool = True               # out-of-range readings while the sensor cannot measure
    spinup_s: float = 3.0                # after arming, at most this long counts as spinning up
    #: Also send the floor as a second DISTANCE_SENSOR, orientation 25 (down), id + 1.
    report_floor: bool = False
    floor_min_distance_m: float = 0.15
    floor_max_distance_m: float = 2.0
    #: The microphone's height above the floor while the vehicle stands on it, m (the
    #: autopilot's heights are relative to where it armed, on the ground).
    mic_height_on_ground_m: float = 0.10


@dataclass(frozen=True)
class ThrottleConfig:
    source: str = "vfr_hud"
    servo_channels: tuple[int, ...] = (1, 2, 3, 4)
    pwm_min_us: int = 1000
    pwm_max_us: int = 2000
    #: esc_rpm only: the motors' rpm at full throttle, duty = (rpm / rpm_max) ** (1 /
    #: rpm_exponent). Unset (0) by default: it is the user's vehicle's, and needed
    #: only with esc_rpm (a clear error then).
    rpm_max: float = 0.0
    rpm_exponent: float = 0.5
    stale_s: float = 0.5                 # no throttle update for this long: no estimates


@dataclass(frozen=True)
class TemperatureConfig:
    source: str = "fixed"
    temperature_c: float = 20.0          # used when fixed, and until SCALED_PRESSURE arrives
    stale_s: float = 10.0


@dataclass(frozen=True)
class EstimationConfig:
    calibration: str = "params/table.npz"
    method: str = "default"
    settings: EstimatorConfig = field(default_factory=EstimatorConfig)


@dataclass(frozen=True)
class LoggingConfig:
    level: str = "info"
    file: str = ""                       # also log to this rotating file
    file_max_bytes: int = 5_000_000
    file_backups: int = 3
    #: Also send each confident estimate as NAMED_VALUE_FLOAT "ACW_DIST" (m, full
    #: resolution: DISTANCE_SENSOR has 1 cm steps), and each floor estimate as
    #: "ACW_FLOOR", for MAVProxy graphs and the simulator.
    named_values: bool = False


@dataclass(frozen=True)
class SecurityConfig:
    #: Ground stations allowed to command wall-hold and write parameters (besides the
    #: autopilot itself). QGroundControl and MAVProxy use system id 255 by default.
    gcs_system_ids: tuple[int, ...] = (255,)
    #: MAVLink 2 signing: a passphrase (its SHA-256 is the key, as MAVProxy's
    #: ``signing setup PASSPHRASE``) or the 32-byte key as 64 hex digits. Set: the
    #: companion signs what it sends and refuses unsigned commands and parameter writes.
    signing_passphrase: str = ""
    signing_key_hex: str = ""
    signing_link_id: int = 0


@dataclass(frozen=True)
class CompanionConfig:
    identity: IdentityConfig = field(default_factory=IdentityConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    audio: AudioConfig = field(default_factory=AudioConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    throttle: ThrottleConfig = field(default_factory=ThrottleConfig)
    temperature: TemperatureConfig = field(default_factory=TemperatureConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    wallhold: WallHoldConfig = field(default_factory=WallHoldConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)

    def __post_init__(self):
        validate(self)


_SECTIONS = {f.name: f.type for f in fields(CompanionConfig)}


def _coerce(key: str, value: Any, default: Any):
    """``value`` as the type of ``default``, or a ConfigError naming ``key``."""
    try:
        if isinstance(default, bool):
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on", "0",
                                                            "false", "no", "off"):
                return value.lower() in ("1", "true", "yes", "on")
            raise ValueError
        if isinstance(default, int):
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if isinstance(default, float):
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if isinstance(default, tuple):
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split() if v]
            return tuple(type(default[0])(v) if default else v for v in value)
        if isinstance(default, str):
            if not isinstance(value, (str, int, float)) or isinstance(value, bool):
                raise ValueError
            return str(value)
    except (TypeError, ValueError):
        pass
    else:
        return value
    raise ConfigError(f"{key} = {value!r}: expected {type(default).__name__}")


def _section(name: str, values: dict, base):
    if not isinstance(values, dict):
        raise ConfigError(f"[{name}] must be a table of settings")
    if name == "estimation":
        known = {"calibration", "method"}
        kw = {k: _coerce(f"estimation.{k}", v, getattr(base, k)) for k, v in values.items()
              if k in known}
        rest = {k: v for k, v in values.items() if k not in known}
        try:
            settings = config_from_mapping(rest, base.settings)
        except ConfigError as exc:
            raise ConfigError(f"estimation: {exc}") from None
        return replace(base, settings=settings, **kw)
    names = {f.name for f in fields(base)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"unknown setting {name}.{unknown[0]} (known: {', '.join(sorted(names))})")
    return replace(base, **{k: _coerce(f"{name}.{k}", v, getattr(base, k))
                            for k, v in values.items()})


def merge(base: CompanionConfig, overrides: dict) -> CompanionConfig:
    """``base`` with ``{section: {key: value}}`` applied (validated)."""
    unknown = sorted(set(overrides) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"unknown section [{unknown[0]}] (known: {', '.join(_SECTIONS)})")
    kw = {name: _section(name, values, getattr(base, name)) for name, values in overrides.items()}
    return replace(base, **kw)


def read_toml(path) -> dict:
    """The TOML file as a dict; a missing or malformed file is a one-line ConfigError."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable ({exc})") from exc


def from_environment(environ=os.environ) -> dict:
    """``COMPANION_<SECTION>_<KEY>=value`` variables as overrides."""
    out: dict[str, dict] = {}
    for name, value in environ.items():
        if not name.startswith("COMPANION_"):
            continue
        rest = name[len("COMPANION_"):].lower()
        for section in _SECTIONS:
            if rest.startswith(section + "_"):
                out.setdefault(section, {})[rest[len(section) + 1:]] = value
                break
        else:
            raise ConfigError(f"environment variable {name}: no such section "
                              f"(known: {', '.join(s.upper() for s in _SECTIONS)})")
    return out


def load_config(path=None, cli: dict | None = None, environ=os.environ) -> CompanionConfig:
    """Defaults < TOML file < environment < ``cli`` overrides (``{section: {key: v}}``).

    ``path`` None uses :data:`DEFAULT_CONFIG_PATH` when that file exists.
    """
    config = CompanionConfig()
    if path is None and DEFAULT_CONFIG_PATH.is_file():
        path = DEFAULT_CONFIG_PATH
    if path is not None:
        try:
            config = merge(config, read_toml(path))
        except ConfigError as exc:
            msg = str(exc)
            raise ConfigError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    config = merge(config, from_environment(environ))
    return merge(config, {k: v for k, v in (cli or {}).items() if v})


def _looks_like_link_url(url: str) -> bool:
    """A connection string's shape (``scheme:...``, ``/dev/...``, ``COM3``); the link
    itself checks the rest when it opens."""
    url = url.strip()
    return ":" in url or url.startswith("/") or url.upper().startswith("COM")


def validate(c: CompanionConfig) -> None:
    """Raise ConfigError naming the first out-of-range key."""
    if c.throttle.source == "esc_rpm" and not c.throttle.rpm_max > 0:
        raise ConfigError("throttle.rpm_max is not set: with throttle.source = \"esc_rpm\" "
                          "give the motors' rpm at full throttle (ESC telemetry during a "
                          "motor test at 100 %)")
    if c.wallhold.controller == "acceleration" and c.sensor.orientation in (24, 25):
        raise ConfigError(f"wallhold.controller = \"acceleration\" needs a sideways "
                          f"sensor.orientation (0, 2, 4 or 6), not {c.sensor.orientation}: "
                          "its setpoints are horizontal, the height stays the autopilot's")
    checks = [
        ("identity.system_id", 0 <= c.identity.system_id <= 255),
        ("identity.component_id", 1 <= c.identity.component_id <= 255),
        ("link.url", bool(c.link.url.strip()) and _looks_like_link_url(c.link.url)),
        ("link.baud", c.link.baud > 0),
        ("link.autopilot_timeout_s", c.link.autopilot_timeout_s > 0),
        ("link.stream_rate_hz", 0 < c.link.stream_rate_hz <= 100),
        ("audio.source", bool(c.audio.source.strip())),
        ("audio.sample_rate_hz", 8000 <= c.audio.sample_rate_hz <= 384000),
        ("audio.channel", c.audio.channel >= -1),
        ("audio.block_frames", 64 <= c.audio.block_frames <= 65536),
        ("sensor.id", 0 <= c.sensor.id <= 255),
        ("sensor.orientation", 0 <= c.sensor.orientation <= 100),
        ("sensor.type", 0 <= c.sensor.type <= 4),
        ("sensor.min_distance_m", 0.0 < c.sensor.min_distance_m < c.sensor.max_distance_m),
        ("sensor.max_distance_m", c.sensor.max_distance_m <= 655.0),
        ("sensor.horizontal_fov_deg", 0.0 <= c.sensor.horizontal_fov_deg <= 360.0),
        ("sensor.vertical_fov_deg", 0.0 <= c.sensor.vertical_fov_deg <= 180.0),
        ("sensor.spinup_s", 0.0 <= c.sensor.spinup_s <= 60.0),
        ("sensor.floor_min_distance_m",
         0.0 < c.sensor.floor_min_distance_m < c.sensor.floor_max_distance_m),
        ("sensor.floor_max_distance_m", c.sensor.floor_max_distance_m <= 655.0),
        ("sensor.mic_height_on_ground_m", 0.0 <= c.sensor.mic_height_on_ground_m <= 5.0),
        ("sensor.report_floor", not (c.sensor.report_floor and c.sensor.orientation == 25)),
        # On the ground the floor reading is "out of range low": true only if it is.
        ("sensor.mic_height_on_ground_m", not c.sensor.report_floor
         or c.sensor.mic_height_on_ground_m < c.sensor.floor_min_distance_m),
        ("sensor.id", not c.sensor.report_floor or c.sensor.id < 255),
        ("throttle.source", c.throttle.source in THROTTLE_SOURCES),
        ("throttle.servo_channels", bool(c.throttle.servo_channels)
         and all(1 <= ch <= 16 for ch in c.throttle.servo_channels)),
        ("throttle.pwm_min_us", 500 <= c.throttle.pwm_min_us < c.throttle.pwm_max_us),
        ("throttle.pwm_max_us", c.throttle.pwm_max_us <= 2500),
        ("throttle.rpm_max", c.throttle.rpm_max >= 0),
        ("throttle.rpm_exponent", c.throttle.rpm_exponent > 0),
        ("throttle.stale_s", c.throttle.stale_s > 0),
        ("temperature.source", c.temperature.source in TEMPERATURE_SOURCES),
        ("temperature.temperature_c", -60.0 <= c.temperature.temperature_c <= 70.0),
        ("temperature.stale_s", c.temperature.stale_s > 0),
        ("estimation.method", c.estimation.method in ("default", "paper")),
        ("logging.level", c.logging.level.lower() in ("debug", "info", "warning", "error")),
        ("logging.file_max_bytes", c.logging.file_max_bytes > 0),
        ("logging.file_backups", c.logging.file_backups >= 0),
        ("wallhold.distance_m", c.sensor.min_distance_m <= c.wallhold.distance_m
         <= c.sensor.max_distance_m),
        ("security.gcs_system_ids", all(1 <= i <= 255 for i in c.security.gcs_system_ids)),
        ("security.signing_key_hex", not c.security.signing_key_hex
         or (len(c.security.signing_key_hex) == 64
             and all(ch in "0123456789abcdefABCDEF" for ch in c.security.signing_key_hex))),
        ("security.signing_passphrase", not (c.security.signing_passphrase
                                             and c.security.signing_key_hex)),
        ("security.signing_link_id", 0 <= c.security.signing_link_id <= 255),
    ]
    for key, ok in checks:
        if not ok:
            section, name = key.split(".")
            value = getattr(getattr(c, section), name)
            raise ConfigError(f"{key} = {value!r} is out of range")
