"""What the companion knows about the autopilot, from the messages it receives (pure).

Fed with :class:`mavlink_bridge.messages.Received` messages and the current time; no
I/O and no clock of its own, so it is tested message by message.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from companion.process.config import CompanionConfig
from mavlink_bridge.messages import (COPTER_MODE_GUIDED, COPTER_MODES, MAV_AUTOPILOT_INVALID,
                                     MAV_AUTOPILOT_PX4, MAV_MODE_FLAG_SAFETY_ARMED,
                                     MSG_ID_ATTITUDE as MSG_ATTITUDE,
                                     MSG_ID_ESC_STATUS as MSG_ESC_STATUS,
                                     MSG_ID_GLOBAL_POSITION_INT as MSG_GLOBAL_POSITION_INT,
                                     MSG_ID_LOCAL_POSITION_NED as MSG_LOCAL_POSITION_NED,
                                     MSG_ID_SCALED_PRESSURE as MSG_SCALED_PRESSURE,
                                     MSG_ID_SERVO_OUTPUT_RAW as MSG_SERVO_OUTPUT_RAW,
                                     MSG_ID_SYSTEM_TIME as MSG_SYSTEM_TIME,
                                     MSG_ID_VFR_HUD as MSG_VFR_HUD)

log = logging.getLogger(__name__)

#: Vehicle types that are not an autopilot: GCS (6), onboard controller (18), gimbal
#: (26), ADS-B (27), camera (30), charging station (31).
NOT_AUTOPILOT_TYPES = {6, 18, 26, 27, 30, 31}

#: A stream that does not arrive is requested again after this long, s.
REQUEST_RETRY_S = 2.0
#: The vehicle's velocity and heading count as known for this long after a message, s.
MOTION_STALE_S = 0.5
#: Rate of LOCAL_POSITION_NED and ATTITUDE while wall-hold may need them, Hz.
MOTION_RATE_HZ = 20.0
#: Rate of the height streams (LOCAL_POSITION_NED, GLOBAL_POSITION_INT) for the floor, Hz.
HEIGHT_RATE_HZ = 10.0
#: A height counts as known for this long after its message, s.
HEIGHT_STALE_S = 1.0
#: 1-sigma spread of each height source, m: a downward rangefinder (plus its own
#: covariance); the EKF's height over a flight (barometer drift, ground effect at
#: take-off); the height above home (the same, plus home's own altitude error).
RANGEFINDER_HEIGHT_STD_M = 0.03
LOCAL_HEIGHT_STD_M = 0.15
GLOBAL_HEIGHT_STD_M = 0.25
#: Near the ground where it armed the EKF's height is good to a few cm; its error grows
#: with the climb (barometer scale, ground effect): ``std = min(LOCAL_HEIGHT_STD_M,
#: HEIGHT_STD_AT_GROUND_M + HEIGHT_STD_PER_M * height above the ground)``.
HEIGHT_STD_AT_GROUND_M = 0.03
HEIGHT_STD_PER_M = 0.10
#: On the ground the height is the configured one, within this, m.
GROUND_HEIGHT_STD_M = 0.02
#: DISTANCE_SENSOR orientation of a downward rangefinder (MAV_SENSOR_ROTATION_PITCH_270).
ORIENTATION_DOWN = 25
#: PX4's OFFBOARD main mode (custom_mode bits 16-23, see px4_custom_mode.h).
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE"}


def local_height_std_m(above_ground_m: float) -> float:
    """1-sigma error of the EKF's height ``above_ground_m`` over where it armed, m."""
    return min(LOCAL_HEIGHT_STD_M,
               HEIGHT_STD_AT_GROUND_M + HEIGHT_STD_PER_M * abs(above_ground_m))


@dataclass(frozen=True)
class Event:
    """Something that changed: ``kind`` in {"autopilot found", "autopilot lost",
    "autopilot back", "autopilot rebooted", "armed", "disarmed", "mode"}."""

    kind: str
    detail: str = ""


class VehicleState:
    """The autopilot's identity, arming, mode, throttle and air temperature."""

    def __init__(self, config: CompanionConfig):
        self.config = config
        #: The vehicle's system id: None until its autopilot is heard when the companion
        #: follows the autopilot (``identity.follow_autopilot``), else the configured one.
        self.system_id: int | None = (None if config.identity.follow_autopilot
                                      else config.identity.start_system_id)
        self.component_id: int | None = None
        self.armed = False
        self.custom_mode: int | None = None
        self.autopilot_type: int | None = None      # MAV_AUTOPILOT_* of the heartbeat
        #: Ask for LOCAL_POSITION_NED and ATTITUDE (wall-hold needs the velocity).
        self.want_motion = False
        #: Ask for the vehicle's height (the estimator tells the floor from a wall with
        #: it); not for a downward sensor, whose "wall" is the floor.
        self.want_height = config.sensor.orientation != ORIENTATION_DOWN
        #: LOCAL_POSITION_NED z while the vehicle stood on the ground (disarmed), m.
        self._z_ground: float | None = None
        self._relative_alt: tuple[float, float, float] | None = None   # (m, vz, t)
        self._range: tuple[float, float, float] | None = None          # (m, std, t)
        self._echo_warned = False
        self._velocity_ned: tuple[float, float, float] | None = None
        self._position_ned: tuple[float, float, float] | None = None
        self._velocity_s: float | None = None
        self._yaw_rad: float | None = None
        self._yaw_s: float | None = None
        self.armed_at_s: float | None = None
        self._last_heartbeat_s: float | None = None
        #: When the autopilot was found (or came back after a loss), s.
        self.known_since_s: float | None = None
        self._lost = False
        self._duty: float | None = None
        self._duty_s: float | None = None
        self._temperature_c: float | None = None
        self._temperature_s: float | None = None
        self._boot_ms: int | None = None
        self._requested_s: dict[int, float] = {}
        self._seen_s: dict[int, float] = {}

    # ------------------------------------------------------------------ queries
    @property
    def own_system_id(self) -> int:
        """The system id the companion speaks with: the vehicle's once it is known,
        else the configured one."""
        return self.system_id if self.system_id is not None else \
            self.config.identity.start_system_id

    @property
    def is_px4(self) -> bool:
        """The autopilot's heartbeat says PX4 (its conventions differ from ArduPilot's:
        OFFBOARD, bytewise parameter encoding)."""
        return self.autopilot_type == MAV_AUTOPILOT_PX4

    def autopilot_known(self, now_s: float) -> bool:
        return (self._last_heartbeat_s is not None
                and now_s - self._last_heartbeat_s <= self.config.link.autopilot_timeout_s)

    def since_armed_s(self, now_s: float) -> float | None:
        return None if self.armed_at_s is None else now_s - self.armed_at_s

    def duty(self, now_s: float) -> float | None:
        """The throttle in [0, 1], or None when it is unknown or stale."""
        if self._duty_s is None or now_s - self._duty_s > self.config.throttle.stale_s:
            return None
        return self._duty

    def temperature_c(self, now_s: float) -> float:
        t = self.config.temperature
        if (t.source == "scaled_pressure" and self._temperature_s is not None
                and now_s - self._temperature_s <= t.stale_s):
            return self._temperature_c
        return t.temperature_c

    def mode_name(self) -> str:
        """The flight mode as the autopilot's ground station would name it."""
        if self.custom_mode is None:
            return "unknown"
        if self.autopilot_type == MAV_AUTOPILOT_PX4:
            main = (self.custom_mode >> 16) & 0xFF
            return PX4_MAIN_MODES.get(main, f"mode {main}")
        return COPTER_MODES.get(self.custom_mode, f"mode {self.custom_mode}")

    def in_offboard_control(self) -> bool:
        """Armed in the mode that takes velocity setpoints from a companion: GUIDED
        (ArduPilot) or OFFBOARD (PX4)."""
        if not self.armed or self.custom_mode is None:
            return False
        if self.autopilot_type == MAV_AUTOPILOT_PX4:
            return (self.custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD
        return self.custom_mode == COPTER_MODE_GUIDED

    def velocity_ned_m_s(self, now_s: float) -> tuple[float, float, float] | None:
        """The vehicle's velocity (LOCAL_POSITION_NED), or None when unknown or stale."""
        if self._velocity_s is None or now_s - self._velocity_s > MOTION_STALE_S:
            return None
        return self._velocity_ned

    def position_ned_m(self, now_s: float) -> tuple[float, float, float] | None:
        """The vehicle's local position (LOCAL_POSITION_NED x, y, z, m), or None when
        unknown or stale."""
        if self._velocity_s is None or now_s - self._velocity_s > MOTION_STALE_S:
            return None
        return self._position_ned

    def height_above_floor(self, now_s: float) -> tuple[float, float, float, str] | None:
        """The microphone's height above the floor: ``(height_m, std_m, rate_m_s,
        source)``, climbing positive, or None when nothing tells it.

        In order: a downward rangefinder of the autopilot (``DISTANCE_SENSOR``
        orientation 25, not while the companion reports the floor itself: that one
        would be its own reading echoed back); ``LOCAL_POSITION_NED`` z against its
        value while the vehicle stood on the ground (disarmed); ``GLOBAL_POSITION_INT``
        ``relative_alt`` (above home, where it armed). Both heights above the ground
        add ``sensor.mic_height_on_ground_m``. Disarmed, it stands on the ground.
        """
        if not self.want_height:
            return None          # a downward sensor: its "wall" is the floor
        ground = self.config.sensor.mic_height_on_ground_m
        if not self.armed and self.autopilot_known(now_s):
            return ground, GROUND_HEIGHT_STD_M, 0.0, "on the ground"
        vel = self.velocity_ned_m_s(now_s)
        if self._range is not None and now_s - self._range[2] <= HEIGHT_STALE_S:
            return (self._range[0], self._range[1], 0.0 if vel is None else -vel[2],
                    "rangefinder")
        # LOCAL_POSITION_NED's time is _velocity_s (position and velocity come together).
        if (self._z_ground is not None and self._velocity_s is not None
                and now_s - self._velocity_s <= HEIGHT_STALE_S):
            above = self._z_ground - self._position_ned[2]
            return (ground + above, local_height_std_m(above), -self._velocity_ned[2],
                    "local_position_ned")
        if self._relative_alt is not None and now_s - self._relative_alt[2] <= HEIGHT_STALE_S:
            return (ground + self._relative_alt[0], GLOBAL_HEIGHT_STD_M, self._relative_alt[1],
                    "global_position_int")
        return None

    def yaw_rad(self, now_s: float) -> float | None:
        """The heading (ATTITUDE.yaw), or None when unknown or stale."""
        if self._yaw_s is None or now_s - self._yaw_s > MOTION_STALE_S:
            return None
        return self._yaw_rad

    def wanted_streams(self) -> dict[int, int]:
        """``{message id: interval µs}`` the companion needs from the autopilot."""
        interval = int(round(1e6 / self.config.link.stream_rate_hz))
        ids = {"vfr_hud": MSG_VFR_HUD, "servo_output_raw": MSG_SERVO_OUTPUT_RAW,
               "esc_rpm": MSG_ESC_STATUS}
        out = {ids[self.config.throttle.source]: interval, MSG_SYSTEM_TIME: 1_000_000}
        if self.config.temperature.source == "scaled_pressure":
            out[MSG_SCALED_PRESSURE] = 1_000_000
        if self.want_height:
            height_us = int(round(1e6 / HEIGHT_RATE_HZ))
            out[MSG_LOCAL_POSITION_NED] = height_us
            out[MSG_GLOBAL_POSITION_INT] = height_us
        if self.want_motion:
            motion_us = int(round(1e6 / MOTION_RATE_HZ))
            out[MSG_LOCAL_POSITION_NED] = motion_us
            out[MSG_ATTITUDE] = motion_us
        return out

    def streams_to_request(self, now_s: float) -> dict[int, int]:
        """Streams to (re-)request now: not requested yet, or requested more than
        ``REQUEST_RETRY_S`` ago and still not arriving. Marks them requested."""
        if not self.autopilot_known(now_s):
            return {}
        out = {}
        for msg_id, interval in self.wanted_streams().items():
            seen = self._seen_s.get(msg_id)
            if seen is not None and now_s - seen <= max(3 * interval / 1e6, 1.0):
                continue
            asked = self._requested_s.get(msg_id)
            if asked is None or now_s - asked >= REQUEST_RETRY_S:
                self._requested_s[msg_id] = now_s
                out[msg_id] = interval
        return out

    # ------------------------------------------------------------------ updates
    def tick(self, now_s: float) -> list[Event]:
        """Time-driven changes (the autopilot's heartbeat timing out)."""
        if self._last_heartbeat_s is not None and not self._lost \
                and not self.autopilot_known(now_s):
            self._lost = True
            return [Event("autopilot lost", f"no heartbeat for "
                                            f"{self.config.link.autopilot_timeout_s:g} s")]
        return []

    def on_message(self, rx, now_s: float) -> list[Event]:
        """Take one received message; returns what changed."""
        msg = rx.message
        name = type(msg).__name__
        if name == "Heartbeat":
            return self._heartbeat(rx, now_s)
        if self.system_id is None or rx.system_id != self.system_id:
            return []          # not our vehicle
        if self.component_id is not None and rx.component_id != self.component_id:
            return []          # another component of the vehicle (a gimbal, us ...)
        events = []
        if name == "VfrHud":
            self._seen(MSG_VFR_HUD, now_s)
            if self.config.throttle.source == "vfr_hud":
                self._set_duty(msg.throttle_pct / 100.0, now_s)
        elif name == "ServoOutputRaw":
            self._seen(MSG_SERVO_OUTPUT_RAW, now_s)
            if self.config.throttle.source == "servo_output_raw":
                self._servo(msg, now_s)
        elif name in ("EscStatus", "EscTelemetry"):
            # PX4 streams ESC_STATUS; ArduPilot sends ESC_TELEMETRY_1_TO_4 by itself.
            self._seen(MSG_ESC_STATUS, now_s)
            if self.config.throttle.source == "esc_rpm":
                self._esc(msg, now_s)
        elif name == "ScaledPressure":
            self._seen(MSG_SCALED_PRESSURE, now_s)
            self._temperature_c, self._temperature_s = float(msg.temperature_c), now_s
            events += self._boot_time(msg.time_boot_ms)
        elif name == "SystemTime":
            self._seen(MSG_SYSTEM_TIME, now_s)
            events += self._boot_time(msg.time_boot_ms)
        elif name == "LocalPositionNed":
            self._seen(MSG_LOCAL_POSITION_NED, now_s)
            self._velocity_ned = (float(msg.vx_m_s), float(msg.vy_m_s), float(msg.vz_m_s))
            self._position_ned = (float(msg.x_m), float(msg.y_m), float(msg.z_m))
            self._velocity_s = now_s
            if not self.armed:
                # Standing on the ground: the heights in flight are measured from here.
                self._z_ground = float(msg.z_m)
        elif name == "GlobalPositionInt":
            self._seen(MSG_GLOBAL_POSITION_INT, now_s)
            self._relative_alt = (msg.relative_alt_mm / 1000.0, -msg.vz_cm_s / 100.0, now_s)
        elif name == "DistanceSensor" and msg.orientation == ORIENTATION_DOWN:
            self._rangefinder(msg, now_s)
        elif name == "Attitude":
            self._seen(MSG_ATTITUDE, now_s)
            self._yaw_rad, self._yaw_s = float(msg.yaw_rad), now_s
        return events

    def _rangefinder(self, msg, now_s: float) -> None:
        if self.config.sensor.report_floor:
            if not self._echo_warned:
                self._echo_warned = True
                log.info("floor: the autopilot's downward DISTANCE_SENSOR is not used as the "
                         "height (sensor.report_floor is on: it may be our own floor echoed)")
            return
        if msg.min_distance_cm <= msg.current_distance_cm <= msg.max_distance_cm:
            cov = msg.covariance_cm2
            std = RANGEFINDER_HEIGHT_STD_M if cov in (0, 255) else max(
                RANGEFINDER_HEIGHT_STD_M, math.sqrt(cov) / 100.0)
            self._range = (msg.current_distance_cm / 100.0, std, now_s)

    def _seen(self, msg_id: int, now_s: float) -> None:
        self._seen_s[msg_id] = now_s

    def _set_duty(self, duty: float, now_s: float) -> None:
        self._duty = min(max(float(duty), 0.0), 1.0)
        self._duty_s = now_s

    def _servo(self, msg, now_s: float) -> None:
        t = self.config.throttle
        pwm = [msg.servo_raw_us[ch - 1] for ch in t.servo_channels
               if ch - 1 < len(msg.servo_raw_us) and msg.servo_raw_us[ch - 1] > 0]
        if pwm:
            span = t.pwm_max_us - t.pwm_min_us
            self._set_duty(sum((p - t.pwm_min_us) / span for p in pwm) / len(pwm), now_s)

    def _esc(self, msg, now_s: float) -> None:
        t = self.config.throttle
        rpm = [r for r in msg.rpm if r > 0]
        if rpm:
            mean = sum(rpm) / len(rpm)
            self._set_duty((mean / t.rpm_max) ** (1.0 / t.rpm_exponent), now_s)
        elif self.armed is False:
            self._set_duty(0.0, now_s)

    def _heartbeat(self, rx, now_s: float) -> list[Event]:
        hb = rx.message
        is_autopilot = hb.autopilot != MAV_AUTOPILOT_INVALID and hb.type not in NOT_AUTOPILOT_TYPES
        if not is_autopilot:
            return []
        if self.system_id is not None and rx.system_id != self.system_id:
            return []          # another vehicle on the link
        if self.component_id is not None and rx.component_id != self.component_id:
            return []
        events = []
        first_sight = False
        if self.component_id is None:
            self.system_id, self.component_id = rx.system_id, rx.component_id
            events.append(Event("autopilot found", f"system {rx.system_id} component "
                                                   f"{rx.component_id}"))
            first_sight = True
        elif self._lost:
            self._lost = False
            self._requested_s.clear()    # its stream rates may be gone: ask again
            events.append(Event("autopilot back"))
            first_sight = True
        if first_sight:
            self.known_since_s = now_s
        self._last_heartbeat_s = now_s
        self.autopilot_type = hb.autopilot
        if hb.custom_mode != self.custom_mode:
            previous, self.custom_mode = self.custom_mode, hb.custom_mode
            if previous is not None:
                events.append(Event("mode", self.mode_name()))
        armed = bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        if armed != self.armed:
            self.armed = armed
            # Only an arming seen as it happens starts a spin-up. A vehicle that is
            # already armed when first heard (the companion restarted in flight, the
            # link back after a loss) may be flying: its arming time is unknown, so it
            # never counts as spinning up (no keep-alives that could hide a wall).
            self.armed_at_s = now_s if armed and not first_sight else None
            events.append(Event("armed" if armed else "disarmed"))
        return events

    def _boot_time(self, time_boot_ms: int) -> list[Event]:
        previous, self._boot_ms = self._boot_ms, int(time_boot_ms)
        if previous is not None and time_boot_ms + 1000 < previous:
            # A reboot resets the requested message rates of every link: ask again.
            self._requested_s.clear()
            self._seen_s.clear()
            return [Event("autopilot rebooted", f"time_boot_ms {previous} -> {time_boot_ms}")]
        return []
