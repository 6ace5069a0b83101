"""What the simulated autopilot streams (:mod:`sim.autopilot`): :class:`Telemetry`.

The message streams and their rates (``MAV_CMD_SET_MESSAGE_INTERVAL``: all off but
``HEARTBEAT`` until requested, back to the defaults on a reboot), each message built
from the :class:`sim.vehicle.Vehicle`'s state at the time it goes out (``HEARTBEAT``,
``VFR_HUD``, ``SERVO_OUTPUT_RAW``, ``SCALED_PRESSURE``, ``LOCAL_POSITION_NED``,
``GLOBAL_POSITION_INT``, ``ATTITUDE``, ``SYSTEM_TIME``, ``ESC_STATUS``,
``ESC_TELEMETRY_1_TO_4``), ``time_boot_ms`` since the latest boot, and the ``--truth``
stream (``NAMED_VALUE_FLOAT``). It builds messages and keeps their schedule; the
autopilot sends them.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from mavlink_bridge import messages as mm
from sim.autopilot_config import AutopilotConfig
from sim.vehicle import N_MOTORS, Vehicle

#: The simulated autopilot's one logger (its lines read ``sim.autopilot``, whichever
#: module of it speaks).
log = logging.getLogger("sim.autopilot")

#: Interval of the ``--truth`` NAMED_VALUE_FLOAT stream (20 Hz simulated), s.
TRUTH_INTERVAL_S = 0.05
#: Standard deviation of the EKF-like noise on LOCAL_POSITION_NED velocities, m/s.
LOCAL_VELOCITY_NOISE_M_S = 0.01
#: Home of GLOBAL_POSITION_INT: ArduPilot SITL's default location (CMAC), deg, deg, m AMSL.
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = -35.3632621, 149.1652374, 584.09
_EARTH_RADIUS_M = 6378137.0
#: Per-motor PWM differences on SERVO_OUTPUT_RAW, µs.
MOTOR_PWM_OFFSETS_US = (4, -3, 2, -5)

#: Streams and their default interval (s; None = off until requested).
STREAM_DEFAULTS = {
    mm.MSG_ID_HEARTBEAT: 1.0,
    mm.MSG_ID_VFR_HUD: None,
    mm.MSG_ID_SERVO_OUTPUT_RAW: None,
    mm.MSG_ID_SCALED_PRESSURE: None,
    mm.MSG_ID_LOCAL_POSITION_NED: None,
    mm.MSG_ID_GLOBAL_POSITION_INT: None,
    mm.MSG_ID_ATTITUDE: None,
    mm.MSG_ID_SYSTEM_TIME: None,
    mm.MSG_ID_ESC_STATUS: None,
    mm.MSG_ID_ESC_TELEMETRY_1_TO_4: None,
}
STREAM_NAMES = {
    mm.MSG_ID_HEARTBEAT: "HEARTBEAT", mm.MSG_ID_VFR_HUD: "VFR_HUD",
    mm.MSG_ID_SERVO_OUTPUT_RAW: "SERVO_OUTPUT_RAW", mm.MSG_ID_SCALED_PRESSURE: "SCALED_PRESSURE",
    mm.MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED", mm.MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT",
    mm.MSG_ID_ATTITUDE: "ATTITUDE",
    mm.MSG_ID_SYSTEM_TIME: "SYSTEM_TIME", mm.MSG_ID_ESC_STATUS: "ESC_STATUS",
    mm.MSG_ID_ESC_TELEMETRY_1_TO_4: "ESC_TELEMETRY_1_TO_4",
}


class Telemetry:
    """The streams of the simulated ArduCopter: their rates, schedule and messages.

    Parameters
    ----------
    config : AutopilotConfig
        ``truth``, ``seed`` (the velocity noise), ``temperature_c`` and
        ``mic_ground_height_m`` are read.
    vehicle : Vehicle
        Whose state the messages report.

    Attributes
    ----------
    boot_s : float
        Simulated time of the latest boot, s (``time_boot_ms`` counts from it).
    rates : dict
        Interval of each stream, s (None: off).
    interval_history : list of dict
        Every accepted ``MAV_CMD_SET_MESSAGE_INTERVAL`` (for the report).
    """

    def __init__(self, config: AutopilotConfig, vehicle: Vehicle):
        self.config = config
        self.vehicle = vehicle
        self.boot_s = 0.0
        self.rates: dict[int, float | None] = dict(STREAM_DEFAULTS)
        self._next_due: dict[int, float] = {mm.MSG_ID_HEARTBEAT: 0.0}
        self.interval_history: list[dict] = []
        self._truth_due: float | None = 0.0 if config.truth else None
        self._velocity_noise_rng = np.random.default_rng(config.seed + 13)
        self._esc_count = 0

    # -- time and schedule -------------------------------------------------------------

    def time_boot_ms(self, t_s: float) -> int:
        return int(max(0.0, t_s - self.boot_s) * 1000.0) & 0xFFFFFFFF

    def reboot(self, t_s: float) -> None:
        """A new boot at ``t_s``: ``time_boot_ms`` from 0, every rate back to its default."""
        self.boot_s = t_s
        self.rates = dict(STREAM_DEFAULTS)
        self._next_due = {mm.MSG_ID_HEARTBEAT: t_s}

    def due_times(self) -> list[float]:
        """When each running stream (and the truth stream) is next due, s."""
        due = list(self._next_due.values())
        if self._truth_due is not None:
            due.append(self._truth_due)
        return due

    def streams_due(self, now: float) -> list:
        """The stream messages due at ``now``, in their order (each rescheduled)."""
        out = []
        for msg_id, due in list(self._next_due.items()):
            if now < due:
                continue
            interval = self.rates.get(msg_id)
            if interval is None:
                del self._next_due[msg_id]
                continue
            out.append(self.build(msg_id, now))
            # Keep the phase, but never burst to catch up after a stall.
            self._next_due[msg_id] = max(due + interval, now + 0.5 * interval)
        return out

    def truth_due(self, now: float) -> list:
        """``--truth``: the simulation's ground truth as NAMED_VALUE_FLOAT (not ArduPilot's),
        when due at ``now``."""
        if self._truth_due is None or now < self._truth_due:
            return []
        self._truth_due = max(self._truth_due + TRUTH_INTERVAL_S, now + 0.5 * TRUTH_INTERVAL_S)
        v = self.vehicle
        boot_ms = self.time_boot_ms(now)
        out = []
        distance = float(v.wall_distance_m(now))
        if math.isfinite(distance):
            out.append(mm.NamedValueFloat(boot_ms, "SIM_DIST", distance))
        state = v.dynamics.state
        out.append(mm.NamedValueFloat(boot_ms, "SIM_VX", state.velocity_m_s[0]))
        out.append(mm.NamedValueFloat(boot_ms, "SIM_WIND", state.wind_m_s[0]))
        out.append(mm.NamedValueFloat(boot_ms, "SIM_HGT", self.config.mic_ground_height_m + state.altitude_m))
        return out

    # -- rates -------------------------------------------------------------------------

    def knows(self, msg_id: int) -> bool:
        """Whether ``msg_id`` is one of the streams (it can be requested or timed)."""
        return msg_id in STREAM_DEFAULTS

    def set_interval(self, now: float, msg_id: int, interval_us: float, sender: tuple[int, int]) -> int:
        """``MAV_CMD_SET_MESSAGE_INTERVAL`` from ``sender`` (system, component); its result."""
        if msg_id not in STREAM_DEFAULTS:
            return mm.MAV_RESULT_FAILED
        if interval_us < 0:
            interval = None
        elif interval_us == 0:
            interval = STREAM_DEFAULTS[msg_id]
        else:
            interval = interval_us * 1e-6
        self.rates[msg_id] = interval
        if interval is None:
            self._next_due.pop(msg_id, None)
        else:
            self._next_due[msg_id] = now
        self.interval_history.append({"t_s": round(now, 4), "message": STREAM_NAMES[msg_id],
                                      "interval_us": int(interval_us), "from": list(sender)})
        log.info("%s interval %s", STREAM_NAMES[msg_id],
                 "off" if interval is None else f"{interval * 1000:.0f} ms")
        return mm.MAV_RESULT_ACCEPTED

    def interval_message(self, msg_id: int) -> mm.Other:
        """The ``MESSAGE_INTERVAL`` answering ``MAV_CMD_GET_MESSAGE_INTERVAL`` (-1: off)."""
        interval = self.rates.get(msg_id)
        return mm.Other("MESSAGE_INTERVAL", {"message_id": msg_id,
                                             "interval_us": -1 if interval is None
                                             else int(round(interval * 1e6))})

    def intervals_us(self) -> dict:
        """Every stream's interval by name, µs (-1: off), for the report."""
        return {STREAM_NAMES[i]: (-1 if r is None else int(round(r * 1e6))) for i, r in self.rates.items()}

    # -- messages ----------------------------------------------------------------------

    def heartbeat(self) -> mm.Heartbeat:
        v = self.vehicle
        base = (mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mm.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mm.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if v.mode in (mm.COPTER_MODE_GUIDED, mm.COPTER_MODE_LOITER):
            base |= mm.MAV_MODE_FLAG_GUIDED_ENABLED
        if v.armed:
            base |= mm.MAV_MODE_FLAG_SAFETY_ARMED
        return mm.Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA, base, v.mode,
                            mm.MAV_STATE_ACTIVE if v.armed else mm.MAV_STATE_STANDBY)

    def build(self, msg_id: int, now: float):
        """Stream ``msg_id`` for the vehicle's state at ``now``."""
        v = self.vehicle
        boot_ms = self.time_boot_ms(now)
        if msg_id == mm.MSG_ID_HEARTBEAT:
            return self.heartbeat()
        motors = v.motor_duty(now)
        duty = float(motors.mean())
        if msg_id == mm.MSG_ID_VFR_HUD:
            speed = float(np.hypot(v.velocity_m_s[0], v.velocity_m_s[1]))
            return mm.VfrHud(speed, speed, 0, int(round(100.0 * duty)), float(-v.position_m[2]),
                             float(-v.velocity_m_s[2]))
        if msg_id == mm.MSG_ID_SERVO_OUTPUT_RAW:
            pwm = [int(round(1000 + 1000 * d + (off if d > 0 else 0)))
                   for d, off in zip(motors, MOTOR_PWM_OFFSETS_US)]
            return mm.ServoOutputRaw(int((now - self.boot_s) * 1e6) & 0xFFFFFFFF, 0, pwm)
        if msg_id == mm.MSG_ID_SCALED_PRESSURE:
            press = 1013.25 - 0.12 * float(-v.position_m[2])
            return mm.ScaledPressure(boot_ms, press, 0.0, round(self.config.temperature_c, 2))
        if msg_id == mm.MSG_ID_LOCAL_POSITION_NED:
            # The EKF's velocity is a little noisy; position is its (smooth) integral.
            p = v.position_m
            vel = v.velocity_m_s + (LOCAL_VELOCITY_NOISE_M_S * self._velocity_noise_rng.standard_normal(3)
                                    if v.armed else 0.0)
            return mm.LocalPositionNed(boot_ms, *map(float, p), *map(float, vel))
        if msg_id == mm.MSG_ID_GLOBAL_POSITION_INT:
            p, vel = v.position_m, v.velocity_m_s
            lat = HOME_LAT_DEG + math.degrees(float(p[0]) / _EARTH_RADIUS_M)
            lon = HOME_LON_DEG + math.degrees(float(p[1]) / (_EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
            altitude_m = float(-p[2])
            return mm.GlobalPositionInt(boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                        int(round((HOME_ALT_M + altitude_m) * 1000.0)),
                                        int(round(altitude_m * 1000.0)), *(int(round(100.0 * float(c)))
                                                                          for c in vel), 0)
        if msg_id == mm.MSG_ID_ATTITUDE:
            # Tilt into the thrust's horizontal acceleration; a tiny wobble while the motors run.
            wobble = 0.005 * duty * math.sin(2 * math.pi * 0.7 * now)
            accel = v.dynamics.state.accel_m_s2
            pitch = float(-math.atan2(accel[0], 9.81)) + wobble
            roll = float(math.atan2(accel[1], 9.81)) - wobble
            return mm.Attitude(boot_ms, roll, pitch, 0.0, 0.0, 0.0, 0.0)
        if msg_id == mm.MSG_ID_SYSTEM_TIME:
            return mm.SystemTime(int(time.time() * 1e6), boot_ms)
        rpm = [int(round(v.rpm_max * d ** v.rpm_exponent * f)) if d > 0 else 0
               for d, f in zip(motors, v.rotor_factor)]
        volts = [round(16.0 - 0.8 * duty, 2)] * N_MOTORS
        amps = [round(25.0 * d ** 1.5, 2) for d in motors]
        if msg_id == mm.MSG_ID_ESC_STATUS:
            return mm.EscStatus(0, int((now - self.boot_s) * 1e6), rpm, volts, amps)
        if msg_id == mm.MSG_ID_ESC_TELEMETRY_1_TO_4:
            self._esc_count = (self._esc_count + 1) % 65536
            return mm.EscTelemetry(0, [int(round(self.config.temperature_c + 15 * d)) for d in motors],
                                   volts, amps, [0] * N_MOTORS, rpm, [self._esc_count] * N_MOTORS)
        raise KeyError(msg_id)


__all__ = ["Telemetry", "STREAM_DEFAULTS", "STREAM_NAMES", "TRUTH_INTERVAL_S"]
