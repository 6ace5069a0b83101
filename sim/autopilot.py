"""A SITL-style simulated ArduCopter that speaks real MAVLink 2 and renders the microphone.

``python -m sim`` (or ``companion sim-autopilot``) runs one simulated vehicle as system 1,
component 1, over any :func:`mavlink_bridge.open_link` URL (default
``udpout:127.0.0.1:14550``: it sends to where a companion listens with
``udpin:0.0.0.0:14550``; ``udpin:`` and ``tcpin:`` make it the listening side, as
ArduPilot SITL is). What it does, modelled on ArduCopter 4.x:

MAVLink
    * ``HEARTBEAT`` at 1 Hz: ``MAV_TYPE_QUADROTOR``, ``MAV_AUTOPILOT_ARDUPILOTMEGA``,
      custom mode STABILIZE (0) / GUIDED (4) / LOITER (5), ``base_mode`` with
      CUSTOM_MODE_ENABLED, STABILIZE_ENABLED, MANUAL_INPUT_ENABLED, GUIDED_ENABLED (in
      GUIDED and LOITER) and SAFETY_ARMED; ``system_status`` STANDBY / ACTIVE.
    * Every command gets a ``COMMAND_ACK`` (to the sender's ids): arm/disarm
      (``MAV_CMD_COMPONENT_ARM_DISARM``), ``MAV_CMD_DO_SET_MODE`` and the ``SET_MODE``
      message (acknowledged with ``command`` = 11, as ArduPilot does),
      ``MAV_CMD_SET_MESSAGE_INTERVAL`` / ``GET_MESSAGE_INTERVAL`` / ``REQUEST_MESSAGE``,
      ``MAV_CMD_DO_MOTOR_TEST``, ``MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN``; anything else is
      ``MAV_RESULT_UNSUPPORTED``. Commands for another system id are ignored.
    * Streams, all off until requested with ``MAV_CMD_SET_MESSAGE_INTERVAL`` (as on
      ArduPilot master, interval -1 = off, 0 = default, else µs), except ``HEARTBEAT``:
      ``VFR_HUD``, ``SERVO_OUTPUT_RAW``, ``SCALED_PRESSURE``, ``LOCAL_POSITION_NED``,
      ``GLOBAL_POSITION_INT``, ``ATTITUDE``, ``SYSTEM_TIME``, ``ESC_STATUS`` (PX4's) and
      ``ESC_TELEMETRY_1_TO_4`` (ArduPilot's). ``LOCAL_POSITION_NED`` has the origin on
      the ground where the vehicle armed: ``z = -altitude``, ``vz`` the (downward)
      vertical velocity; ``GLOBAL_POSITION_INT`` has ``relative_alt`` = altitude (mm,
      above home, where it armed), ``vz`` (cm/s, down), latitude and longitude of
      ArduPilot SITL's default home (CMAC) moved by x (north) and y (east), ``alt`` the
      home's 584.09 m AMSL plus the altitude, heading 0; ``VFR_HUD`` alt / climb are the
      altitude and climb rate.
    * Reboot (``--reboot-after S`` or the reboot command): the link closes for
      ``--reboot-duration`` s (a TCP client sees the connection drop), then comes back
      with ``time_boot_ms`` from 0, disarmed, STABILIZE, and every stream rate back to
      its default: the companion must request its streams again.
Vehicle
    * Throttle duty (0-1) is 0 when disarmed; when armed it ramps linearly to the hover
      throttle (``--hover-throttle``, 0.5) over ``--spin-up`` s (1 s), plus a small
      slow random wander (``--throttle-noise``). ``VFR_HUD.throttle`` =
      ``round(100 * duty)``; ``SERVO_OUTPUT_RAW`` outputs 1-4 = ``1000 + 1000 * duty`` µs
      with a few µs difference per motor; ESC rpm = ``rpm_max * duty ** rpm_exponent``
      of the acoustic source; ``SCALED_PRESSURE`` temperature ``--temperature-c``.
    * ``MAV_CMD_DO_MOTOR_TEST`` (refused with ``MAV_RESULT_DENIED`` while armed):
      param1 motor (1-4), param2 throttle type (0 percent, 1 PWM µs), param3 throttle,
      param4 timeout s (at most 600), param5 motor count. Count 0 spins all four motors
      together for the timeout (a simulator convenience for live calibration). Count
      N >= 1 follows ArduCopter: motors param1 ... param1+N-1 one after another, each
      for the timeout with a pause of half the timeout between them. A new test
      replaces the running one; throttle 0 stops it.
    * ``SET_POSITION_TARGET_LOCAL_NED`` is used in GUIDED only, as a velocity target
      (position ignored; vz ignored too: the height follows the take-off and
      ``--height``), in the frames LOCAL_NED (1), LOCAL_OFFSET_NED (7),
      BODY_NED (8) and BODY_OFFSET_NED (9) (yaw stays 0, so they agree) when the
      velocity bits are not ignored; without a new target for 3 s the target falls to
      zero (ArduCopter's ``GUID_TIMEOUT``), and it is zero whenever the vehicle is not
      armed in GUIDED. A target that ignores both yaw and yaw rate (e.g. type mask
      ``0x0DC7``) is counted and logged once as a warning: ArduCopter would then turn
      the nose along the flight direction (``WP_YAW_BEHAVIOR``); yaw still stays 0
      here. Send yaw rate 0 (``0x05C7``) to hold the heading.
    * Motion (:mod:`sim.dynamics`, the local NED x and y axes, fixed 5 ms steps of
      simulated time): a point mass (``--mass-kg``, 1.2) with linear drag on the
      air-relative velocity (``--drag`` N per m/s, 0.24) under an ArduPilot-like velocity
      controller: the target is shaped to change at most ``--accel-max`` (0.74 m/s²)
      per second and integrated into a target position; a position loop (P 0.44 /s) adds
      to the velocity demand and a PI loop (P = 1/0.49 s, I = 0.89 /s², drag
      feed-forward) commands an acceleration clipped to ``--accel-max``. These values are
      fitted to ArduCopter 4.7 SITL's answer to a 3 m/s wind step and a 0.3 m/s velocity
      step (``ARDUCOPTER_VELOCITY_LOOP``, benchmarks/results/sitl-wind.md). Wind: Ornstein-Uhlenbeck turbulence
      (``--turbulence-m-s`` standard deviation per axis, 1 s correlation) plus
      ``--gust T:SPEED:DURATION`` gusts along +x (toward the wall, raised-cosine edges
      of 0.3 s). On the ground (disarmed) nothing moves. ``LOCAL_POSITION_NED`` is the
      dynamics' position and velocity (plus ~0.01 m/s of EKF-like noise on the
      velocity while armed), ``ATTITUDE`` tilts into the thrust's acceleration.
    * The armed duty (ramp and wander above) is multiplied by the throttle the motion
      needs: thrust ``T = m sqrt(g^2 + a^2)`` for the horizontal thrust acceleration
      ``a`` (including the drag of fighting the wind), and since thrust goes as rpm²
      and rpm as ``duty ** rpm_exponent``, duty = hover * ``(T / m g) ** (1 / (2
      rpm_exponent))`` (exactly the hover throttle in a still hover).
    * Height: the vehicle starts on the ground, disarmed; its microphone (at the
      rotors' height) is then ``--mic-ground-height-m`` (0.10 m) above the floor. Once
      armed (in any mode) and spun up it takes off to ``--takeoff-m`` (1.0 m; 0 stays
      on the ground) at up to 0.5 m/s, with the first-order vertical answer of
      :mod:`sim.dynamics` (about 4 s to 1 m). ``--height T:ALT,...`` changes the target
      altitude at T s (the world's script, like ``--gust``; 0 lands, and on touchdown
      it disarms as ArduCopter's LAND mode does). The vertical loop is driven only by
      the take-off and this script, never by the companion's velocity setpoints
      (their vz is ignored): in a real flight the pilot's throttle stick or a mission
      sets the height, and the companion's wall-hold only flies the horizontal axis.
      A ``--height`` before the take-off is overridden by it. Disarmed in the air
      (a disarm command, a reboot) it falls to the ground (logged with its speed).
      The thrust also carries the vertical acceleration and the drag of climbing, so
      the duty rises by ~1-5 % while it climbs and falls while it descends.
      The floor's reflection is in the audio at the microphone's true height
      (``--mic-ground-height-m`` + altitude), reflection coefficient
      ``--floor-reflection`` (0.6, a concrete or wooden floor; 0 = no floor).
    * The wall is ``--wall-m D`` ahead of the start position along the sensor (body x)
      axis, or moves with ``--wall-profile T:D,T:D,...`` (piecewise linear in
      simulated time); the microphone-to-wall distance is the wall position minus the
      vehicle's x, read by the audio from the dynamics' history at each sample's time.
      Closer than 2 cm is a collision: logged as a warning, counted, and the vehicle is
      held 2 cm from the wall.
    * ``--avoid-margin-m M`` (default off): ArduCopter's simple avoidance
      (``AVOID_MARGIN``) from the latest in-range reading of a healthy forward
      (orientation 0) DISTANCE_SENSOR: outside the margin the speed toward it is
      limited to ArduCopter's ``get_max_speed``, the square-root controller with the
      position gain ``PSC_POSXY_P`` = 1/s: ``sqrt(2 a (d - M - a / 2))`` far out,
      ``(d - M) * 1/s`` within ``a`` metres of the margin (``a`` = ``--accel-max``;
      the plain ``sqrt(2 a (d - M))`` is its zero-gain form, which a vehicle lagging
      its target by 0.5 s would overshoot by 0.1-0.3 m); inside the margin it backs
      away whatever the setpoint at up to 0.75 m/s (``AVOID_BACKUP_SPD``; slower for a
      breach of less than 0.75 m, as ``calc_backup_velocity_2D``). Activations are
      counted.
    * ``--mode-change T:MODE,...``: the pilot flips the RC mode switch at T s to
      STABILIZE, GUIDED or LOITER; a heartbeat goes out at once.
DISTANCE_SENSOR (consumed like ArduPilot's MAVLink proximity/rangefinder backends)
    The latest reading per (sensor id, orientation) is kept; a reading outside the
    message's own min/max is no obstacle but still keeps the sensor alive (ArduPilot's
    ``AP_Proximity_MAV`` refreshes its timeout on every message); a reading whose
    ``time_boot_ms`` equals the previous one of that sensor is ignored (counted). 500 ms
    without a reading makes the sensor unhealthy: a warning log line and
    ``STATUSTEXT "PRX<id+1>: No Data"`` (``RNGFND<id+1>`` for orientation 25). With
    ``--prx-arming-check``, arming is refused while a proximity sensor has no data.
Audio
    With ``--audio-out PATH`` (``-`` = stdout) the microphone signal of the current state
    (``sim.acoustics.AcousticWorld`` streaming: mean motor duty and wall distance per
    sample) is written as raw signed 16-bit little-endian mono PCM at
    ``--sample-rate``, paced in real time (``--speed X``: X times faster). When the
    reader closes the pipe the simulator stops cleanly. Logging goes to stderr; a
    warning is logged once if the rendering falls 1 s behind the simulated clock.
    ``--mic-noise T:DURATION[:LEVEL_DB],...`` adds a loud broadband (white) noise burst
    at the microphone over that interval (wind on the mic; 50 ms raised-cosine edges),
    ``LEVEL_DB`` (default +20 dB) above the RMS of the propeller sound at the hover
    throttle; at +10 dB and above the default estimator finds no wall during the burst
    (at +20 dB the microphone also clips).
Truth
    ``--truth`` (simulation only, not an ArduPilot message stream) sends
    ``NAMED_VALUE_FLOAT`` at 20 Hz simulated with ``time_boot_ms``: ``SIM_DIST`` (true
    microphone-to-wall distance, m; not sent without a wall), ``SIM_VX`` (true velocity
    along x, m/s), ``SIM_WIND`` (wind along x, m/s) and ``SIM_HGT`` (true height of the
    microphone above the floor, m: ``--mic-ground-height-m`` + altitude).
Time
    Everything runs on one simulated clock, ``--speed`` times the wall clock: stream
    rates, ``time_boot_ms``, timeouts, ``--duration`` and ``--reboot-after`` are in
    simulated seconds, so a run at ``--speed 4`` is the same run, four times faster.
Report
    ``--report FILE`` writes a JSON summary at exit: DISTANCE_SENSOR counts, last
    reading and staleness episodes per sensor, the requested message intervals and
    their history, commands and results, reboots, STATUSTEXTs sent, audio samples;
    ``setpoints`` (SET_POSITION_TARGET_LOCAL_NED received: count, first and last time,
    ignored while not armed in GUIDED, without yaw rate), ``min_wall_distance_m`` (true,
    null without a wall), ``collisions``, ``avoidance`` (margin, activations, back-ups,
    activation times), ``mode_changes`` (time, mode, by command or RC), the
    ``gusts`` and ``mic_noise`` intervals and ``height`` (take-off altitude, microphone
    height on the ground, floor reflection coefficient, the scripted heights, the
    final and highest altitude, touchdowns with their speed).

SIGTERM / SIGINT stop it cleanly (report written, exit status 0).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import stat
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from companion.errors import CompanionError, LinkError, UserError
from mavlink_bridge import messages as mm
from sim.dynamics import DynamicsParams, Gust, MultirotorDynamics, simple_avoidance

log = logging.getLogger("sim.autopilot")

SYSTEM_ID = 1
COMPONENT_ID = 1
N_MOTORS = 4
DEFAULT_LINK = "udpout:127.0.0.1:14550"
#: ArduPilot's MAVLink proximity/rangefinder timeout, s.
DISTANCE_SENSOR_TIMEOUT_S = 0.5
#: ArduCopter GUID_TIMEOUT: a velocity target older than this is replaced by zero, s.
GUIDED_TIMEOUT_S = 3.0
MOTOR_TEST_TIMEOUT_MAX_S = 600.0
MOTOR_TEST_SPIN_UP_S = 0.3
#: Closest the vehicle gets to the wall: nearer is a collision (logged, clamped), m.
COLLISION_DISTANCE_M = 0.02
#: Interval of the ``--truth`` NAMED_VALUE_FLOAT stream (20 Hz simulated), s.
TRUTH_INTERVAL_S = 0.05
#: Rise and fall of a ``--mic-noise`` burst (raised cosine), s.
MIC_NOISE_EDGE_S = 0.05
#: Default level of a ``--mic-noise`` burst above the propeller sound at hover, dB.
MIC_NOISE_LEVEL_DB = 20.0
#: Standard deviation of the EKF-like noise on LOCAL_POSITION_NED velocities, m/s.
LOCAL_VELOCITY_NOISE_M_S = 0.01
#: Height of the microphone above the floor while the vehicle stands on the ground, m.
MIC_GROUND_HEIGHT_M = 0.10
#: Take-off altitude after arming, m.
TAKEOFF_M = 1.0
#: Floors farther below the microphone than this are not rendered (their reflection
#: is ~-50 dB), m.
FLOOR_MAX_M = 19.0
#: Home of GLOBAL_POSITION_INT: ArduPilot SITL's default location (CMAC), deg, deg, m AMSL.
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = -35.3632621, 149.1652374, 584.09
_EARTH_RADIUS_M = 6378137.0
#: Per-motor PWM differences on SERVO_OUTPUT_RAW, µs.
MOTOR_PWM_OFFSETS_US = (4, -3, 2, -5)
ARMABLE_MODES = {mm.COPTER_MODE_STABILIZE: "STABILIZE", mm.COPTER_MODE_GUIDED: "GUIDED",
                 mm.COPTER_MODE_LOITER: "LOITER"}
MODE_BY_NAME = {name: mode for mode, name in ARMABLE_MODES.items()}
_TICK_S = 0.005
#: Audio write period at 22.05 kHz, samples (twice that at 44.1/48 kHz: ~23 ms, a USB
#: microphone's usual period; the per-call cost of rendering makes smaller blocks slow).
_AUDIO_BLOCK = 512
_ARM_FORCE_MAGIC = 21196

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


# ------------------------------------------------------------------------- config


#: ArduCopter 4.7 SITL's GUIDED answer, fitted (``python benchmarks/bench_sitl.py
#: --wind-step``, benchmarks/results/sitl-wind.md): a 3 m/s wind step with zero velocity
#: commanded pushes it 27 cm in 2.8 s and its integrator then overshoots 22 cm back; a
#: 0.3 m/s velocity step reaches 0.28 m/s after ~1.5 s. These values reproduce both
#: within a few cm (the former defaults, drag 0.4, accel 2.5, no position loop, drifted
#: 97 cm in that wind: the simulated vehicle was far from the real one).
ARDUCOPTER_DRAG_N_PER_M_S = 0.24
ARDUCOPTER_ACCEL_MAX_M_S2 = 0.74
ARDUCOPTER_VELOCITY_LOOP = {"velocity_tau_s": 0.49, "velocity_i_1_s2": 0.89,
                            "position_p_1_s": 0.44}


@dataclass(frozen=True)
class AutopilotConfig:
    """Settings of the simulated autopilot (the CLI options, units in the names).

    Attributes
    ----------
    link_url : str
        :func:`mavlink_bridge.open_link` URL.
    hover_throttle : float
        Duty the motors settle at when armed, 0-1.
    spin_up_s : float
        Time of the linear ramp from 0 to hover after arming, s.
    throttle_noise : float
        Standard deviation of the slow duty wander while armed.
    temperature_c : float
        Air temperature (SCALED_PRESSURE and the speed of sound of the audio), °C.
    wall_m : float or None
        Constant wall distance ahead of the start position, m.
    wall_profile : tuple of (t_s, distance_m) or None
        Piecewise-linear wall position over simulated time (overrides ``wall_m``).
    sample_rate_hz : int
        Audio sample rate, Hz.
    audio_out : str or None
        Path for raw int16 PCM, ``"-"`` for stdout, None for no audio.
    speed : float
        Simulated seconds per wall-clock second.
    duration_s : float or None
        Stop after this much simulated time, s.
    reboot_after_s : float or None
        Simulate a reboot at this simulated time, s.
    reboot_duration_s : float
        Silence of the link during a reboot, s.
    report_path : str or None
        JSON report written at exit.
    seed : int
        Seed of the audio and the throttle wander.
    arm_at_start : bool
        Start armed (saves a command in audio-only runs).
    prx_arming_check : bool
        Refuse arming while a proximity sensor reports no data (ArduPilot with
        ``PRX1_TYPE=2``).
    mass_kg : float
        Vehicle mass, kg.
    drag_n_per_m_s : float
        Linear drag on the air-relative velocity, N per m/s.
    accel_max_m_s2 : float
        Acceleration limit of the velocity controller (``WPNAV_ACCEL``), m/s².
    turbulence_m_s : float
        Standard deviation of the wind turbulence per horizontal axis, m/s.
    gusts : tuple of (start_s, speed_m_s, duration_s)
        Scripted gusts along +x (toward the wall).
    mic_noise : tuple of (start_s, duration_s, level_db)
        Broadband noise bursts at the microphone (wind on the mic), ``level_db``
        above the propeller sound's RMS at hover.
    mode_changes : tuple of (t_s, custom_mode)
        RC mode-switch flips.
    truth : bool
        Stream the true distance, velocity and wind as NAMED_VALUE_FLOAT.
    avoid_margin_m : float or None
        Simple avoidance margin from the forward proximity sensor, m (None = off).
    takeoff_m : float
        Altitude the vehicle takes off to once armed and spun up, m (0: stays on the ground).
    mic_ground_height_m : float
        Height of the microphone above the floor while on the ground, m.
    heights : tuple of (t_s, altitude_m)
        Scripted target altitudes (the world's; 0 lands).
    floor_reflection : float or None
        Floor reflection coefficient of the audio (0: no floor; None: the geometry's,
        0.6 by default).
    """

    link_url: str = DEFAULT_LINK
    hover_throttle: float = 0.5
    spin_up_s: float = 1.0
    throttle_noise: float = 0.005
    temperature_c: float = 20.0
    wall_m: float | None = None
    wall_profile: tuple[tuple[float, float], ...] | None = None
    sample_rate_hz: int = 44100
    audio_out: str | None = None
    speed: float = 1.0
    duration_s: float | None = None
    reboot_after_s: float | None = None
    reboot_duration_s: float = 1.0
    report_path: str | None = None
    seed: int = 0
    arm_at_start: bool = False
    prx_arming_check: bool = False
    mass_kg: float = 1.2
    drag_n_per_m_s: float = ARDUCOPTER_DRAG_N_PER_M_S
    accel_max_m_s2: float = ARDUCOPTER_ACCEL_MAX_M_S2
    turbulence_m_s: float = 0.0
    gusts: tuple[tuple[float, float, float], ...] = ()
    mic_noise: tuple[tuple[float, float, float], ...] = ()
    mode_changes: tuple[tuple[float, int], ...] = ()
    truth: bool = False
    avoid_margin_m: float | None = None
    takeoff_m: float = TAKEOFF_M
    mic_ground_height_m: float = MIC_GROUND_HEIGHT_M
    heights: tuple[tuple[float, float], ...] = ()
    floor_reflection: float | None = None

    def __post_init__(self):
        checks = {
            "hover_throttle": 0.0 < self.hover_throttle <= 1.0,
            "spin_up_s": self.spin_up_s >= 0.0,
            "throttle_noise": 0.0 <= self.throttle_noise <= 0.1,
            "temperature_c": -60.0 <= self.temperature_c <= 70.0,
            "wall_m": self.wall_m is None or 0.0 < self.wall_m <= 20.0,
            "sample_rate_hz": 8000 <= self.sample_rate_hz <= 192000,
            "speed": 0.01 <= self.speed <= 100.0,
            "duration_s": self.duration_s is None or self.duration_s > 0,
            "reboot_after_s": self.reboot_after_s is None or self.reboot_after_s >= 0,
            "reboot_duration_s": self.reboot_duration_s >= 0,
            "mass_kg": 0.05 <= self.mass_kg <= 100.0,
            "drag_n_per_m_s": 0.0 <= self.drag_n_per_m_s <= 50.0,
            "accel_max_m_s2": 0.1 <= self.accel_max_m_s2 <= 20.0,
            "turbulence_m_s": 0.0 <= self.turbulence_m_s <= 10.0,
            "avoid_margin_m": self.avoid_margin_m is None or 0.0 < self.avoid_margin_m <= 10.0,
            "takeoff_m": 0.0 <= self.takeoff_m <= 15.0,
            "mic_ground_height_m": 0.01 <= self.mic_ground_height_m <= 2.0,
            "floor_reflection": self.floor_reflection is None or -1.0 <= self.floor_reflection <= 1.0,
        }
        for key, ok in checks.items():
            # not (ok) also catches NaN, which fails every comparison
            if not ok or not _finite(getattr(self, key)):
                raise UserError(f"sim-autopilot: {key} = {getattr(self, key)!r} is out of range")
        for t_s, speed_m_s, duration_s in self.gusts:
            if not (_finite(t_s, speed_m_s, duration_s) and t_s >= 0 and duration_s > 0
                    and abs(speed_m_s) <= 30.0):
                raise UserError(f"sim-autopilot: gust {t_s:g}:{speed_m_s:g}:{duration_s:g} needs a time "
                                f">= 0 s, a speed within ±30 m/s and a duration > 0 s")
        for t_s, duration_s, level_db in self.mic_noise:
            if not (_finite(t_s, duration_s, level_db) and t_s >= 0 and duration_s > 0
                    and -40.0 <= level_db <= 40.0):
                raise UserError(f"sim-autopilot: mic noise {t_s:g}:{duration_s:g}:{level_db:g} needs a time "
                                f">= 0 s, a duration > 0 s and a level within ±40 dB")
        for t_s, altitude_m in self.heights:
            if not (_finite(t_s, altitude_m) and t_s >= 0 and 0.0 <= altitude_m <= 15.0):
                raise UserError(f"sim-autopilot: height {t_s:g}:{altitude_m:g} needs a time >= 0 s "
                                f"and an altitude in [0, 15] m")
        for t_s, mode in self.mode_changes:
            if not (_finite(t_s) and t_s >= 0):
                raise UserError(f"sim-autopilot: mode change time {t_s!r} must be >= 0 s")
            if mode not in ARMABLE_MODES:
                raise UserError(f"sim-autopilot: mode change to mode {mode!r}: the simulator has "
                                f"{', '.join(ARMABLE_MODES.values())}")
        if self.wall_profile is not None:
            times = [t for t, _ in self.wall_profile]
            if not self.wall_profile or times != sorted(times) or any(
                    not 0.0 < d <= 20.0 for _, d in self.wall_profile):
                raise UserError("sim-autopilot: wall_profile needs increasing times and "
                                "distances in (0, 20] m")


def _finite(*values) -> bool:
    return all(v is None or isinstance(v, bool) or math.isfinite(v) for v in values)


# -------------------------------------------------------------------------- clock


class SimClock:
    """Simulated time since start, ``speed`` times the monotonic clock, s."""

    def __init__(self, speed: float = 1.0):
        self.speed = float(speed)
        self._t0 = time.monotonic()

    def now_s(self) -> float:
        return (time.monotonic() - self._t0) * self.speed

    def wall_delay_s(self, sim_delay_s: float) -> float:
        """Wall-clock time that ``sim_delay_s`` of simulated time takes."""
        return max(sim_delay_s, 0.0) / self.speed


# ------------------------------------------------------------------------ vehicle


@dataclass(frozen=True)
class _Segment:
    """What drives the motors from ``start_s`` on (until the next segment)."""

    start_s: float
    kind: str                          # "off", "armed", "test"
    tests: tuple = ()                  # ((start_s, end_s, motor_indices, duty), ...)


class Vehicle:
    """Throttle, motion and wall of the simulated copter.

    The motor duty is a function of time over a short history of segments (off, armed
    since t, motor test schedule) and of the dynamics' duty factor history, so the
    audio thread can render any instant, even slightly in the past, with exactly the
    state of that instant. The motion is :class:`sim.dynamics.MultirotorDynamics`
    (velocity controller, drag, wind), stepped by :meth:`update`.
    """

    def __init__(self, config: AutopilotConfig, rpm_max: float, rpm_exponent: float, spread: float):
        self.config = config
        self._lock = threading.Lock()
        self._segments: list[_Segment] = [_Segment(0.0, "off")]
        self.armed = False
        self.mode = mm.COPTER_MODE_STABILIZE
        self.rpm_max = rpm_max
        self.rpm_exponent = rpm_exponent
        self.rotor_factor = 1.0 + spread * np.linspace(-1.0, 1.0, N_MOTORS)
        rng = np.random.default_rng(config.seed + 7)
        # Slow throttle wander: a few random sines of 0.2-3 Hz with unit total variance.
        self._noise_f_hz = rng.uniform(0.2, 3.0, 6)
        self._noise_phase = rng.uniform(0, 2 * np.pi, 6)
        self._noise_amp = np.full(6, math.sqrt(2.0 / 6.0))
        # Motion along the local NED axes (the sensor axis is x: yaw stays 0).
        wall = config.wall_profile if config.wall_profile is not None else \
            ((0.0, config.wall_m),) if config.wall_m is not None else None
        params = DynamicsParams(mass_kg=config.mass_kg, drag_n_per_m_s=config.drag_n_per_m_s,
                                accel_max_m_s2=config.accel_max_m_s2, turbulence_m_s=config.turbulence_m_s,
                                **ARDUCOPTER_VELOCITY_LOOP,
                                gusts=tuple(Gust(*g) for g in config.gusts), rpm_exponent=rpm_exponent)
        self.dynamics = MultirotorDynamics(params, seed=config.seed + 11, wall_profile=wall,
                                           min_wall_gap_m=COLLISION_DISTANCE_M)
        # The world's script of target altitudes (the pilot's or a mission's; the
        # dynamics applies each at its time, after any take-off scheduled before it).
        for t_s, altitude_m in config.heights:
            self.dynamics.set_target_altitude(t_s, altitude_m)
        self._been_airborne = False        # since the latest arming
        self._touchdowns_logged = 0
        self.touchdowns: list[dict] = []
        self.max_altitude_m = 0.0
        self.target_velocity_m_s = np.zeros(3)
        self.target_time_s: float | None = None
        self._flown = (0.0, 0.0)          # the velocity the dynamics was last told to fly
        self._guided_timeout_logged = False
        self._collisions_logged = 0
        self.avoidance_active = False
        self.avoidance = {"margin_m": config.avoid_margin_m, "activations": 0, "backups": 0,
                          "activation_times_s": []}
        self._backing_up = False

    @property
    def position_m(self) -> np.ndarray:
        """Local NED position (x toward the wall), shape (3,), m (the dynamics' live state)."""
        return self.dynamics.position_m

    @property
    def velocity_m_s(self) -> np.ndarray:
        """Local NED velocity, shape (3,), m/s (the dynamics' live state)."""
        return self.dynamics.velocity_m_s

    # -- motors ------------------------------------------------------------------------

    def _push(self, segment: _Segment) -> None:
        with self._lock:
            self._segments.append(segment)
            del self._segments[:-64]

    def arm(self, t_s: float) -> None:
        self.armed = True
        self._been_airborne = False
        self.dynamics.set_flying(t_s, True)
        # On the ground while the motors spin up, then the take-off (ArduCopter waits
        # for the spool-up too).
        self.dynamics.set_target_altitude(t_s, 0.0)
        if self.config.takeoff_m > 0.0:
            self.dynamics.set_target_altitude(t_s + self.config.spin_up_s, self.config.takeoff_m)
        self._push(_Segment(t_s, "armed"))

    def disarm(self, t_s: float) -> None:
        self.armed = False
        self.target_velocity_m_s[:] = 0.0
        self.dynamics.set_flying(t_s, False)
        self._push(_Segment(t_s, "off"))

    def start_motor_test(self, t_s: float, tests: tuple) -> None:
        self._push(_Segment(t_s, "test", tests))

    def motor_test_running(self, t_s: float) -> bool:
        with self._lock:
            seg = self._segments[-1]
        return seg.kind == "test" and any(t_s < end for _, end, _, _ in seg.tests)

    def motor_duty(self, t_s) -> np.ndarray:
        """Duty of each motor at times ``t_s``, shape (n, 4) (or (4,) for a scalar).

        Armed: the hover ramp plus the wander, times the dynamics' duty factor (the
        extra thrust of accelerating and of fighting the wind).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        with self._lock:
            segments = list(self._segments)
        out = np.zeros((t.size, N_MOTORS))
        starts = np.array([s.start_s for s in segments])
        index = np.searchsorted(starts, t, side="right") - 1
        cfg = self.config
        for k in np.unique(index):
            if k < 0:
                continue
            seg = segments[k]
            sel = index == k
            ts = t[sel]
            if seg.kind == "armed":
                ramp = np.clip((ts - seg.start_s) / cfg.spin_up_s, 0.0, 1.0) if cfg.spin_up_s > 0 \
                    else np.ones(ts.size)
                _, _, factor = self.dynamics.sample(ts)
                d = ramp * (cfg.hover_throttle + cfg.throttle_noise * self._noise(ts)) * factor
                out[sel] = np.clip(d, 0.0, 1.0)[:, None]
            elif seg.kind == "test":
                block = np.zeros((ts.size, N_MOTORS))
                for start, end, motors, duty in seg.tests:
                    active = (ts >= start) & (ts < end)
                    if not np.any(active):
                        continue
                    ramp = np.clip((ts[active] - start) / MOTOR_TEST_SPIN_UP_S, 0.0, 1.0)
                    for m in motors:
                        block[active, m] = duty * ramp
                out[sel] = block
        return out[0] if np.ndim(t_s) == 0 else out

    def duty(self, t_s) -> np.ndarray:
        """Collective duty (mean of the motors) at times ``t_s``."""
        d = self.motor_duty(t_s)
        return d.mean(axis=-1)

    def _noise(self, t: np.ndarray) -> np.ndarray:
        phase = 2 * np.pi * self._noise_f_hz[None, :] * t[:, None] + self._noise_phase[None, :]
        return np.sin(phase) @ self._noise_amp

    # -- motion ------------------------------------------------------------------------

    def set_velocity_target(self, t_s: float, velocity_m_s) -> None:
        self.target_velocity_m_s = np.asarray(velocity_m_s, dtype=float)
        self.target_time_s = t_s
        self._guided_timeout_logged = False

    def update(self, t_s: float, obstacle_m: float | None = None) -> None:
        """Advance the motion to ``t_s``.

        Parameters
        ----------
        t_s : float
            Simulated time, s.
        obstacle_m : float, optional
            Latest in-range reading of a healthy forward proximity sensor, m (simple
            avoidance with ``avoid_margin_m``).
        """
        if self.target_time_s is not None and t_s - self.target_time_s > GUIDED_TIMEOUT_S:
            if not self._guided_timeout_logged and np.any(self.target_velocity_m_s):
                log.info("GUIDED: no velocity target for %.0f s: stopping", GUIDED_TIMEOUT_S)
            self._guided_timeout_logged = True
            self.target_velocity_m_s = np.zeros(3)
        if not self.armed or self.mode != mm.COPTER_MODE_GUIDED:
            self.target_velocity_m_s = np.zeros(3)
        vx, vy = float(self.target_velocity_m_s[0]), float(self.target_velocity_m_s[1])
        margin = self.config.avoid_margin_m
        active = backing_up = False
        if margin is not None and self.armed and obstacle_m is not None:
            vx, active = simple_avoidance(vx, obstacle_m, margin, self.config.accel_max_m_s2)
            backing_up = active and obstacle_m < margin
        if active and not self.avoidance_active:
            self.avoidance["activations"] += 1
            if len(self.avoidance["activation_times_s"]) < 100:
                self.avoidance["activation_times_s"].append(round(t_s, 3))
            log.info("avoidance: %s (obstacle at %.2f m, margin %.2f m)",
                     "backing away" if backing_up else "limiting the speed toward the obstacle",
                     obstacle_m, margin)
        if backing_up and not self._backing_up:
            self.avoidance["backups"] += 1
        self.avoidance_active, self._backing_up = active, backing_up
        if (vx, vy) != self._flown:
            self.dynamics.set_target_velocity(t_s, vx, vy)
            self._flown = (vx, vy)
        state = self.dynamics.step(t_s)
        self.max_altitude_m = max(self.max_altitude_m, state.altitude_m)
        if state.airborne and state.altitude_m > 0.0:
            self._been_airborne = True
        if self.dynamics.touchdowns > self._touchdowns_logged:
            self._touchdowns_logged = self.dynamics.touchdowns
            speed = self.dynamics.last_touchdown_m_s
            self.touchdowns.append({"t_s": round(t_s, 3), "speed_m_s": round(speed, 3),
                                    "armed": self.armed})
            if self.armed:
                log.info("landed at t = %.2f s (%.2f m/s)", t_s, speed)
            else:
                log.warning("disarmed in the air: the vehicle fell and hit the ground at %.1f m/s "
                            "(t = %.2f s)", speed, t_s)
        if self.armed and self._been_airborne and not state.airborne and state.target_altitude_m == 0.0:
            log.info("landed: disarming (as ArduCopter's LAND mode does)")
            self.disarm(t_s)
        if self.dynamics.collisions > self._collisions_logged:
            self._collisions_logged = self.dynamics.collisions
            log.warning("the vehicle hit the wall at t = %.2f s (held %.0f mm from it)", t_s,
                        1000 * COLLISION_DISTANCE_M)

    def altitude_m(self, t_s) -> np.ndarray:
        """Altitude above the ground where it armed at times ``t_s`` (the dynamics'
        history, interpolated), m."""
        alt, _ = self.dynamics.sample_altitude(np.asarray(t_s, dtype=float))
        return alt

    def floor_height_m(self, t_s) -> np.ndarray:
        """Height of the microphone above the floor at times ``t_s`` (inf beyond
        :data:`FLOOR_MAX_M`), m."""
        h = self.config.mic_ground_height_m + self.altitude_m(t_s)
        return np.where(h > FLOOR_MAX_M, np.inf, h)

    def wall_position_m(self, t_s) -> np.ndarray | None:
        cfg = self.config
        if cfg.wall_profile is not None:
            times = [p[0] for p in cfg.wall_profile]
            dists = [p[1] for p in cfg.wall_profile]
            return np.interp(t_s, times, dists)
        if cfg.wall_m is not None:
            return np.full(np.shape(t_s), cfg.wall_m)
        return None

    def wall_distance_m(self, t_s) -> np.ndarray:
        """Microphone-to-wall distance at times ``t_s`` (inf for no wall), m.

        The vehicle's x comes from the dynamics' history (interpolated; a few ms past
        its newest state it is extrapolated with the velocity).
        """
        t = np.asarray(t_s, dtype=float)
        wall = self.wall_position_m(t)
        if wall is None:
            return np.full(t.shape, np.inf)
        x, _, _ = self.dynamics.sample(t)
        d = np.maximum(wall - x, COLLISION_DISTANCE_M)
        return np.where(d > 19.0, np.inf, d)


# ------------------------------------------------------------------ distance sensors


@dataclass
class _SensorState:
    sensor_id: int
    orientation: int
    received: int = 0
    in_range: int = 0
    out_of_range: int = 0
    repeated_timestamp: int = 0
    last: dict | None = None
    last_time_boot_ms: int | None = None
    last_reading_s: float | None = None
    healthy: bool = False
    distance_cm: int | None = None
    episodes: list = field(default_factory=list)

    @property
    def name(self) -> str:
        prefix = "RNGFND" if self.orientation == mm.MAV_SENSOR_ROTATION_PITCH_270 else "PRX"
        return f"{prefix}{self.sensor_id + 1}"

    @property
    def is_proximity(self) -> bool:
        return self.orientation <= mm.MAV_SENSOR_ROTATION_YAW_315 or \
            self.orientation == mm.MAV_SENSOR_ROTATION_PITCH_90


class DistanceSensors:
    """DISTANCE_SENSOR consumption with ArduPilot's 500 ms timeout."""

    def __init__(self, timeout_s: float = DISTANCE_SENSOR_TIMEOUT_S):
        self.timeout_s = timeout_s
        self.sensors: dict[tuple[int, int], _SensorState] = {}

    def handle(self, t_s: float, msg: mm.DistanceSensor) -> None:
        key = (msg.id, msg.orientation)
        s = self.sensors.get(key)
        if s is None:
            s = self.sensors[key] = _SensorState(msg.id, msg.orientation)
            log.info("%s: first DISTANCE_SENSOR (id %d, orientation %d)", s.name, msg.id, msg.orientation)
        s.received += 1
        if s.last_time_boot_ms is not None and msg.time_boot_ms == s.last_time_boot_ms:
            s.repeated_timestamp += 1    # ArduPilot ignores a reading that did not advance
            return
        s.last_time_boot_ms = msg.time_boot_ms
        s.last = {f: getattr(msg, f) for f in ("time_boot_ms", "min_distance_cm", "max_distance_cm",
                                               "current_distance_cm", "type", "id", "orientation",
                                               "covariance_cm2", "signal_quality")}
        if msg.min_distance_cm <= msg.current_distance_cm <= msg.max_distance_cm:
            s.in_range += 1
            s.distance_cm = msg.current_distance_cm
        else:
            s.out_of_range += 1       # no obstacle in this sector, but the sensor is alive
            s.distance_cm = None
        s.last_reading_s = t_s
        if not s.healthy:
            s.healthy = True
            if s.episodes and s.episodes[-1]["recovered_at_s"] is None:
                s.episodes[-1]["recovered_at_s"] = round(t_s, 4)
                log.info("%s: data again after %.2f s", s.name, t_s - s.episodes[-1]["stale_at_s"])

    def check(self, t_s: float) -> list[str]:
        """Mark sensors without a reading for the timeout; return their STATUSTEXTs."""
        texts = []
        for s in self.sensors.values():
            if s.healthy and s.last_reading_s is not None and t_s - s.last_reading_s > self.timeout_s:
                s.healthy = False
                s.distance_cm = None
                s.episodes.append({"last_reading_s": round(s.last_reading_s, 4),
                                   "stale_at_s": round(t_s, 4),
                                   "stale_after_s": round(t_s - s.last_reading_s, 4),
                                   "recovered_at_s": None})
                log.warning("%s: No Data (%.0f ms without DISTANCE_SENSOR)", s.name,
                            1000 * (t_s - s.last_reading_s))
                texts.append(f"{s.name}: No Data")
        return texts

    def forward_obstacle_m(self) -> float | None:
        """Latest in-range reading of a healthy forward (orientation 0) sensor, m, or None."""
        readings = [s.distance_cm for s in self.sensors.values()
                    if s.orientation == mm.MAV_SENSOR_ROTATION_NONE and s.healthy and s.distance_cm is not None]
        return 0.01 * min(readings) if readings else None

    def proximity_problem(self) -> str | None:
        """Why arming would fail with a proximity backend configured, or None."""
        prx = [s for s in self.sensors.values() if s.is_proximity]
        if not prx:
            return "PRX1: No Data"
        for s in prx:
            if not s.healthy:
                return f"{s.name}: No Data"
        return None

    def reboot(self) -> None:
        """A new boot forgets liveness (the counters stay for the report)."""
        for s in self.sensors.values():
            s.healthy = False
            s.last_reading_s = None
            s.last_time_boot_ms = None
            s.distance_cm = None

    def report(self) -> dict:
        sensors = []
        for s in self.sensors.values():
            sensors.append({"name": s.name, "id": s.sensor_id, "orientation": s.orientation,
                            "received": s.received, "in_range": s.in_range,
                            "out_of_range": s.out_of_range, "repeated_timestamp": s.repeated_timestamp,
                            "healthy": s.healthy, "last": s.last, "staleness_episodes": s.episodes})
        return {"received": sum(s.received for s in self.sensors.values()),
                "in_range": sum(s.in_range for s in self.sensors.values()),
                "out_of_range": sum(s.out_of_range for s in self.sensors.values()),
                "repeated_timestamp": sum(s.repeated_timestamp for s in self.sensors.values()),
                "timeout_s": self.timeout_s, "sensors": sensors}


# -------------------------------------------------------------------------- audio


class AudioWriter(threading.Thread):
    """Renders the microphone for the vehicle's state and writes int16 PCM, paced.

    Parameters
    ----------
    vehicle : Vehicle
    clock : SimClock
    world : sim.acoustics.AcousticWorld
    sink : callable
        ``sink(bytes)``; raises BrokenPipeError when the reader is gone.
    on_broken_pipe : callable
        Called (from this thread) when the sink's reader went away.
    limit_s : float, optional
        Never render past this simulated time (the run's duration).
    mic_noise : sequence of (start_s, end_s, rms)
        White-noise bursts added at the microphone (wind on the mic): RMS in full-scale
        units, raised-cosine edges of :data:`MIC_NOISE_EDGE_S`.
    seed : int
        Seed of the bursts' noise.
    floor : bool
        Render the floor's reflection at the microphone's height (the vehicle's
        :meth:`Vehicle.floor_height_m`, sample by sample).
    """

    def __init__(self, vehicle: Vehicle, clock: SimClock, world, sink, on_broken_pipe,
                 limit_s: float | None = None, mic_noise=(), seed: int = 0, floor: bool = True):
        super().__init__(name="sim-audio", daemon=True)
        self.floor = bool(floor)
        self.limit_s = limit_s
        self.mic_noise = tuple(mic_noise)
        self._noise_rng = np.random.default_rng(seed)
        self.vehicle = vehicle
        self.clock = clock
        self.world = world
        self.fs = int(round(world.sample_rate_hz))
        self.block = _AUDIO_BLOCK * max(1, round(self.fs / 22050))
        self.sink = sink
        self.on_broken_pipe = on_broken_pipe
        self.samples_written = 0
        self._end_s: float | None = None
        self._stop_now = threading.Event()
        self._finish = threading.Event()
        self.error: BaseException | None = None
        self._lag_logged = False

    def finish(self, end_s: float) -> None:
        """Render up to simulated time ``end_s``, then stop."""
        self._end_s = end_s
        self._finish.set()

    def abort(self) -> None:
        self._stop_now.set()
        self._finish.set()

    def run(self) -> None:
        try:
            self._loop()
        except BrokenPipeError:
            log.info("the audio reader closed the pipe")
            self.on_broken_pipe()
        except Exception as exc:     # keep the process alive enough to report it
            self.error = exc
            log.exception("audio rendering failed")
            self.on_broken_pipe()

    def _loop(self) -> None:
        fs = self.fs
        while not self._stop_now.is_set():
            finishing = self._finish.is_set()
            now = self._end_s if finishing and self._end_s is not None else self.clock.now_s()
            if self.limit_s is not None:
                now = min(now, self.limit_s)     # never past --duration, whoever stops first
            target = int(now * fs)
            todo = target - self.samples_written
            block = self.block
            if todo < block and not (finishing and todo > 0):
                if finishing:
                    return
                self._finish.wait(self.clock.wall_delay_s((block - todo) / fs))
                continue
            if todo > fs and not finishing and not self._lag_logged:
                self._lag_logged = True
                log.warning("audio rendering is %.1f s behind the simulated clock: lower --speed", todo / fs)
            n = min(todo, 8 * block) if finishing else block * min(todo // block, 8)
            t = (self.samples_written + np.arange(n)) / fs
            floor_m = self.vehicle.floor_height_m(t) if self.floor else np.inf
            y = self.world.render(self.vehicle.duty(t), self.vehicle.wall_distance_m(t), n,
                                  floor_height_m=floor_m)
            if self.mic_noise:
                y = self._add_mic_noise(t, y)
            pcm = np.clip(np.round(y * 32768.0), -32768, 32767).astype("<i2")
            self.sink(pcm.tobytes())
            self.samples_written += n


    def _add_mic_noise(self, t: np.ndarray, y: np.ndarray) -> np.ndarray:
        gain = np.zeros(t.size)
        for start, end, rms in self.mic_noise:
            edge = min(MIC_NOISE_EDGE_S, 0.5 * (end - start))
            u = np.clip(np.minimum(t - start, end - t) / edge, 0.0, 1.0)
            gain += rms * 0.5 * (1.0 - np.cos(np.pi * u))
        on = gain > 0.0
        if not np.any(on):
            return y
        y = y.copy()
        # Drawn only for the samples inside bursts, in sample order: the same noise
        # whatever the block sizes.
        y[on] += gain[on] * self._noise_rng.standard_normal(int(np.count_nonzero(on)))
        return y


def _open_audio_sink(path: str):
    """``sink(bytes)`` and ``close()`` for a path or ``-`` (stdout).

    A named pipe is opened by the first write (opening one blocks until its reader
    comes, which must not hold up the MAVLink side).
    """
    state = {"file": None}
    if path == "-":
        state["file"] = sys.stdout.buffer
    elif not (os.path.exists(path) and stat.S_ISFIFO(os.stat(path).st_mode)):
        state["file"] = open(path, "wb")   # noqa: SIM115 - closed by close()

    def sink(data: bytes) -> None:
        if state["file"] is None:
            state["file"] = open(path, "wb")   # noqa: SIM115 - closed by close()
        state["file"].write(data)
        state["file"].flush()

    def close() -> None:
        f = state["file"]
        try:
            if f is sys.stdout.buffer:
                f.flush()
            elif f is not None:
                f.close()
        except (BrokenPipeError, OSError):
            pass

    return sink, close


def _silence_stdout() -> None:
    """After the reader of stdout died: point fd 1 at /dev/null so that the
    interpreter's final flush does not print a BrokenPipeError."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


# ----------------------------------------------------------------------- autopilot


class SimAutopilot:
    """The simulated ArduCopter: MAVLink, vehicle state, sensors, audio.

    Parameters
    ----------
    config : AutopilotConfig
    source : sim.acoustics.SourceParams, optional
        Motor-propeller noise (default ``SourceParams()``); also sets the ESC rpm.
    geometry : sim.acoustics.Geometry, optional
        Source position and reflection coefficients (default ``Geometry()``). Its
        ``floor_height_m`` is not used: the floor is at the vehicle's height
        (``config.mic_ground_height_m`` + altitude); ``config.floor_reflection``, when
        set, replaces its ``floor_reflection_coefficient`` (0: no floor).
    audio_sink : callable, optional
        ``sink(bytes)`` receiving the int16 PCM instead of ``config.audio_out``
        (for in-process use); raise BrokenPipeError from it to stop the simulator.
    """

    def __init__(self, config: AutopilotConfig, source=None, geometry=None, audio_sink=None):
        from dataclasses import replace

        from sim.acoustics import Geometry, SourceParams
        self.config = config
        self.source = source if source is not None else SourceParams()
        self.geometry = geometry if geometry is not None else Geometry()
        if config.floor_reflection is not None:
            self.geometry = replace(self.geometry, floor_reflection_coefficient=config.floor_reflection)
        self.clock = SimClock(config.speed)
        self.vehicle = Vehicle(config, self.source.rpm_max, self.source.rpm_exponent,
                               self.source.rotor_rpm_spread)
        self.sensors = DistanceSensors()
        self.stop_event = threading.Event()
        self.stop_reason = ""
        self._audio_sink = audio_sink
        self._link = None
        self._link_url = config.link_url
        self._boot_s = 0.0
        self._rates: dict[int, float | None] = dict(STREAM_DEFAULTS)
        self._next_due: dict[int, float] = {mm.MSG_ID_HEARTBEAT: 0.0}
        self._reboot_at_s = config.reboot_after_s
        self._rebooting_until_s: float | None = None
        self._interval_history: list[dict] = []
        self._commands: list[dict] = []
        self._statustexts: list[dict] = []
        self._reboots: list[dict] = []
        self._guided_targets = 0
        self._position_targets_ignored = 0
        self._setpoints = {"count": 0, "first_t_s": None, "last_t_s": None, "ignored_not_guided": 0,
                           "without_yaw_rate": 0}
        self._yaw_warning_logged = False
        self._mode_changes: list[dict] = []
        self._pending_modes = sorted(config.mode_changes)
        self._truth_due: float | None = 0.0 if config.truth else None
        self._velocity_noise_rng = np.random.default_rng(config.seed + 13)
        self._messages_received = 0
        self._audio: AudioWriter | None = None
        self._audio_close = None
        self._esc_count = 0

    # -- time ------------------------------------------------------------------------

    def time_boot_ms(self, t_s: float) -> int:
        return int(max(0.0, t_s - self._boot_s) * 1000.0) & 0xFFFFFFFF

    # -- running ---------------------------------------------------------------------

    def run(self) -> int:
        """Run until the duration ends, ``stop()`` is called, or the audio reader goes.

        Returns
        -------
        int
            Exit status (0).
        """
        from mavlink_bridge import open_link
        self._link = open_link(self._link_url, source_system=SYSTEM_ID, source_component=COMPONENT_ID,
                               reconnect=True)
        self._remember_port()
        log.info("simulated ArduCopter on %s (system %d, component %d), local address %s, speed %gx",
                 self._link_url, SYSTEM_ID, COMPONENT_ID, self._link.local_address, self.config.speed)
        try:
            self._start_audio()
            if self.config.arm_at_start:
                self._arm(0.0)
            self._statustext(mm.MAV_SEVERITY_INFO, "ArduCopter V4.7.0-sim (simulated)")
            self._loop()
        finally:
            self._shutdown()
        return 0

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the main loop to end (thread- and signal-safe)."""
        if not self.stop_event.is_set():
            self.stop_reason = reason
        self.stop_event.set()

    def _remember_port(self) -> None:
        # A ":0" URL got an ephemeral port: a reboot must come back on the same one.
        address = self._link.local_address
        if address and self._link_url.endswith(":0") and self._link_url.split(":")[0] in ("udpin", "udp",
                                                                                            "tcpin"):
            self._link_url = f"{self._link_url[:-2]}:{address[1]}"

    def _start_audio(self) -> None:
        cfg = self.config
        if cfg.audio_out is None and self._audio_sink is None:
            return
        from sim.acoustics import AcousticWorld
        world = AcousticWorld(cfg.sample_rate_hz, self.source, self.geometry, temperature_c=cfg.temperature_c,
                              seed=cfg.seed, max_floor_height_m=FLOOR_MAX_M)
        if self._audio_sink is not None:
            sink, close = self._audio_sink, None
        else:
            try:
                sink, close = _open_audio_sink(cfg.audio_out)
            except OSError as exc:
                raise UserError(f"sim-autopilot: cannot open --audio-out {cfg.audio_out}: {exc}") from exc
        self._audio_close = close
        reference_rms = self.propeller_rms(cfg.hover_throttle)
        bursts = [(t_s, t_s + duration_s, reference_rms * 10.0 ** (level_db / 20.0))
                  for t_s, duration_s, level_db in cfg.mic_noise]
        self._audio = AudioWriter(self.vehicle, self.clock, world, sink,
                                  on_broken_pipe=lambda: self.stop("audio reader closed the pipe"),
                                  limit_s=cfg.duration_s, mic_noise=bursts, seed=cfg.seed + 17,
                                  floor=self.geometry.floor_reflection_coefficient != 0.0)
        self._audio.start()
        log.info("audio: %d Hz int16 mono PCM to %s", cfg.sample_rate_hz,
                 "stdout" if cfg.audio_out == "-" else (cfg.audio_out or "an in-process sink"))

    def propeller_rms(self, duty: float) -> float:
        """RMS of the propeller sound at the microphone (direct path) at ``duty``, full scale.

        The source model's level law (``sim.acoustics.SourceParams``); ``--mic-noise``
        levels are relative to it at the hover throttle.
        """
        p = self.source
        return 10.0 ** (p.level_at_half_duty_dbfs / 20.0) * (2.0 * duty) ** (
            p.rpm_exponent * p.level_exponent_db_per_decade_rpm / 20.0)

    def _loop(self) -> None:
        cfg = self.config
        while not self.stop_event.is_set():
            now = self.clock.now_s()
            if cfg.duration_s is not None and now >= cfg.duration_s:
                self.stop(f"duration {cfg.duration_s:g} s reached")
                break
            if self._reboot_at_s is not None and now >= self._reboot_at_s:
                self._reboot_at_s = None
                self._begin_reboot(now)
            if self._rebooting_until_s is not None:
                if now >= self._rebooting_until_s:
                    self._end_reboot(now)
                else:
                    self.stop_event.wait(self.clock.wall_delay_s(min(self._rebooting_until_s - now, 0.05)))
                continue
            while self._pending_modes and now >= self._pending_modes[0][0]:
                self._rc_mode_switch(now, self._pending_modes.pop(0)[1])
            for text in self.sensors.check(now):
                self._statustext(mm.MAV_SEVERITY_WARNING, text)
            self.vehicle.update(now, self.sensors.forward_obstacle_m())
            self._send_streams(now)
            self._send_truth(now)
            due = list(self._next_due.values()) + [now + _TICK_S * cfg.speed]
            if self._truth_due is not None:
                due.append(self._truth_due)
            wait_s = min(due) - now
            received = self._link.recv(timeout_s=max(0.0, min(self.clock.wall_delay_s(wait_s), _TICK_S)))
            while received is not None:
                self._handle(self.clock.now_s(), received)
                received = self._link.recv(timeout_s=0)

    def _shutdown(self) -> None:
        end_s = self.clock.now_s()
        if self.config.duration_s is not None:
            end_s = min(end_s, self.config.duration_s)
        log.info("stopping at t = %.2f s: %s", end_s, self.stop_reason or "exiting")
        if self._audio is not None:
            if self.stop_reason == "audio reader closed the pipe":
                self._audio.abort()
            else:
                self._audio.finish(end_s)
            self._audio.join(10.0)
            if self._audio_close is not None:
                self._audio_close()
            if self.stop_reason == "audio reader closed the pipe" and self.config.audio_out == "-":
                _silence_stdout()
        if self._link is not None:
            self._link.close()
        if self.config.report_path:
            self._write_report(end_s)

    # -- reboot ----------------------------------------------------------------------

    def _begin_reboot(self, t_s: float) -> None:
        log.info("rebooting (link silent for %.1f s)", self.config.reboot_duration_s)
        self._reboots.append({"at_s": round(t_s, 4)})
        if self.vehicle.armed or self.vehicle.motor_test_running(t_s):
            self.vehicle.disarm(t_s)
        self.vehicle.mode = mm.COPTER_MODE_STABILIZE
        self._link.close()
        self._link = None
        self._rebooting_until_s = t_s + self.config.reboot_duration_s

    def _end_reboot(self, t_s: float) -> None:
        from mavlink_bridge import open_link
        self._rebooting_until_s = None
        self._boot_s = t_s
        self._rates = dict(STREAM_DEFAULTS)
        self._next_due = {mm.MSG_ID_HEARTBEAT: t_s}
        self.sensors.reboot()
        self._link = open_link(self._link_url, source_system=SYSTEM_ID, source_component=COMPONENT_ID,
                               reconnect=True)
        self._reboots[-1]["back_at_s"] = round(t_s, 4)
        log.info("rebooted: time_boot_ms from 0, stream rates back to defaults")
        self._statustext(mm.MAV_SEVERITY_INFO, "ArduCopter V4.7.0-sim (simulated)")

    # -- sending ---------------------------------------------------------------------

    def _send(self, message) -> None:
        try:
            self._link.send(message)
        except LinkError as exc:
            log.error("cannot send %s: %s", type(message).__name__, exc)

    def _statustext(self, severity: int, text: str) -> None:
        self._statustexts.append({"t_s": round(self.clock.now_s(), 4), "severity": severity, "text": text})
        if self._link is not None:
            self._send(mm.StatusText(severity, text))

    def _send_streams(self, now: float) -> None:
        for msg_id, due in list(self._next_due.items()):
            if now < due:
                continue
            interval = self._rates.get(msg_id)
            if interval is None:
                del self._next_due[msg_id]
                continue
            self._send(self._build(msg_id, now))
            # Keep the phase, but never burst to catch up after a stall.
            self._next_due[msg_id] = max(due + interval, now + 0.5 * interval)

    def _send_truth(self, now: float) -> None:
        """``--truth``: the simulation's ground truth as NAMED_VALUE_FLOAT (not ArduPilot's)."""
        if self._truth_due is None or now < self._truth_due:
            return
        self._truth_due = max(self._truth_due + TRUTH_INTERVAL_S, now + 0.5 * TRUTH_INTERVAL_S)
        v = self.vehicle
        boot_ms = self.time_boot_ms(now)
        distance = float(v.wall_distance_m(now))
        if math.isfinite(distance):
            self._send(mm.NamedValueFloat(boot_ms, "SIM_DIST", distance))
        state = v.dynamics.state
        self._send(mm.NamedValueFloat(boot_ms, "SIM_VX", state.velocity_m_s[0]))
        self._send(mm.NamedValueFloat(boot_ms, "SIM_WIND", state.wind_m_s[0]))
        self._send(mm.NamedValueFloat(boot_ms, "SIM_HGT", self.config.mic_ground_height_m + state.altitude_m))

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

    def _build(self, msg_id: int, now: float):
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
            return mm.ServoOutputRaw(int((now - self._boot_s) * 1e6) & 0xFFFFFFFF, 0, pwm)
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
            return mm.EscStatus(0, int((now - self._boot_s) * 1e6), rpm, volts, amps)
        if msg_id == mm.MSG_ID_ESC_TELEMETRY_1_TO_4:
            self._esc_count = (self._esc_count + 1) % 65536
            return mm.EscTelemetry(0, [int(round(self.config.temperature_c + 15 * d)) for d in motors],
                                   volts, amps, [0] * N_MOTORS, rpm, [self._esc_count] * N_MOTORS)
        raise KeyError(msg_id)

    # -- receiving -------------------------------------------------------------------

    def _handle(self, now: float, received) -> None:
        self._messages_received += 1
        msg = received.message
        if isinstance(msg, mm.CommandLong):
            if msg.target_system not in (0, SYSTEM_ID) or msg.target_component not in (0, COMPONENT_ID):
                return
            result = self._command(now, msg, received)
            self._commands.append({"t_s": round(now, 4), "command": msg.command,
                                   "params": [round(p, 4) for p in msg.params], "result": result,
                                   "from": [received.system_id, received.component_id]})
            self._send(mm.CommandAck(msg.command, result, received.system_id, received.component_id))
            if msg.command == mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and result == mm.MAV_RESULT_ACCEPTED \
                    and int(msg.params[0]) == 1:
                self._reboot_at_s = now + 0.05   # the ACK goes out first (close() flushes the queue)
        elif isinstance(msg, mm.SetMode):
            if msg.target_system not in (0, SYSTEM_ID):
                return
            result = self._set_mode(msg.base_mode, msg.custom_mode)
            self._commands.append({"t_s": round(now, 4), "command": mm.MSG_ID_SET_MODE,
                                   "params": [msg.base_mode, msg.custom_mode], "result": result,
                                   "from": [received.system_id, received.component_id]})
            self._send(mm.CommandAck(mm.MSG_ID_SET_MODE, result, received.system_id, received.component_id))
        elif isinstance(msg, mm.DistanceSensor):
            self.sensors.handle(now, msg)
        elif isinstance(msg, mm.SetPositionTargetLocalNed):
            self._position_target(now, msg)

    def _command(self, now: float, msg: mm.CommandLong, received) -> int:
        p = msg.params
        c = msg.command
        if c == mm.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return self._arm(now, force=int(p[1]) == _ARM_FORCE_MAGIC)
            if p[0] == 0.0:
                if self.vehicle.armed:
                    self.vehicle.disarm(now)
                    log.info("disarmed")
                return mm.MAV_RESULT_ACCEPTED
            return mm.MAV_RESULT_FAILED
        if c == mm.MAV_CMD_DO_SET_MODE:
            return self._set_mode(int(p[0]), int(p[1]))
        if c == mm.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(now, int(p[0]), p[1], received)
        if c == mm.MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            if msg_id not in STREAM_DEFAULTS:
                return mm.MAV_RESULT_FAILED
            interval = self._rates.get(msg_id)
            self._send(mm.Other("MESSAGE_INTERVAL", {"message_id": msg_id,
                                                     "interval_us": -1 if interval is None
                                                     else int(round(interval * 1e6))}))
            return mm.MAV_RESULT_ACCEPTED
        if c == mm.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if msg_id not in STREAM_DEFAULTS:
                return mm.MAV_RESULT_FAILED
            self._send(self._build(msg_id, now))
            return mm.MAV_RESULT_ACCEPTED
        if c == mm.MAV_CMD_DO_MOTOR_TEST:
            return self._motor_test(now, p)
        if c == mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if int(p[0]) == 0:
                return mm.MAV_RESULT_ACCEPTED
            if int(p[0]) != 1:
                return mm.MAV_RESULT_UNSUPPORTED
            if self.vehicle.armed:
                self._statustext(mm.MAV_SEVERITY_WARNING, "Reboot: disarm first")
                return mm.MAV_RESULT_FAILED
            return mm.MAV_RESULT_ACCEPTED
        return mm.MAV_RESULT_UNSUPPORTED

    def _arm(self, now: float, force: bool = False) -> int:
        v = self.vehicle
        if v.armed:
            return mm.MAV_RESULT_ACCEPTED
        if v.motor_test_running(now):
            self._statustext(mm.MAV_SEVERITY_CRITICAL, "Arm: motor test running")
            return mm.MAV_RESULT_TEMPORARILY_REJECTED
        if v.mode not in ARMABLE_MODES:
            return mm.MAV_RESULT_FAILED
        if self.config.prx_arming_check and not force:
            problem = self.sensors.proximity_problem()
            if problem:
                self._statustext(mm.MAV_SEVERITY_CRITICAL, f"PreArm: {problem}")
                return mm.MAV_RESULT_FAILED
        v.arm(now)
        log.info("armed in %s", ARMABLE_MODES[v.mode])
        return mm.MAV_RESULT_ACCEPTED

    def _set_mode(self, base_mode: int, custom_mode: int) -> int:
        if not base_mode & mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mm.MAV_RESULT_UNSUPPORTED
        if custom_mode not in ARMABLE_MODES:
            self._statustext(mm.MAV_SEVERITY_WARNING, f"Flight mode change failed: mode {custom_mode}")
            return mm.MAV_RESULT_FAILED
        if custom_mode != self.vehicle.mode:
            log.info("mode %s", ARMABLE_MODES[custom_mode])
            self._mode_changes.append({"t_s": round(self.clock.now_s(), 4), "mode": ARMABLE_MODES[custom_mode],
                                       "by": "command"})
        self.vehicle.mode = custom_mode
        return mm.MAV_RESULT_ACCEPTED

    def _rc_mode_switch(self, now: float, custom_mode: int) -> None:
        """``--mode-change``: the pilot flips the mode switch; a heartbeat tells at once."""
        log.info("RC mode switch: %s", ARMABLE_MODES[custom_mode])
        self._mode_changes.append({"t_s": round(now, 4), "mode": ARMABLE_MODES[custom_mode], "by": "rc"})
        self.vehicle.mode = custom_mode
        self._send(self.heartbeat())

    def _set_interval(self, now: float, msg_id: int, interval_us: float, received) -> int:
        if msg_id not in STREAM_DEFAULTS:
            return mm.MAV_RESULT_FAILED
        if interval_us < 0:
            interval = None
        elif interval_us == 0:
            interval = STREAM_DEFAULTS[msg_id]
        else:
            interval = interval_us * 1e-6
        self._rates[msg_id] = interval
        if interval is None:
            self._next_due.pop(msg_id, None)
        else:
            self._next_due[msg_id] = now
        self._interval_history.append({"t_s": round(now, 4), "message": STREAM_NAMES[msg_id],
                                       "interval_us": int(interval_us),
                                       "from": [received.system_id, received.component_id]})
        log.info("%s interval %s", STREAM_NAMES[msg_id],
                 "off" if interval is None else f"{interval * 1000:.0f} ms")
        return mm.MAV_RESULT_ACCEPTED

    def _motor_test(self, now: float, p) -> int:
        v = self.vehicle
        if v.armed:
            self._statustext(mm.MAV_SEVERITY_CRITICAL, "Motor Test: vehicle armed")
            return mm.MAV_RESULT_DENIED
        instance, throttle_type, throttle = int(p[0]), int(p[1]), float(p[2])
        timeout_s = min(max(float(p[3]), 0.0), MOTOR_TEST_TIMEOUT_MAX_S)
        count = int(p[4])
        if throttle_type == mm.MOTOR_TEST_THROTTLE_PERCENT:
            if not 0.0 <= throttle <= 100.0:
                return mm.MAV_RESULT_FAILED
            duty = throttle / 100.0
        elif throttle_type == mm.MOTOR_TEST_THROTTLE_PWM:
            if not 800.0 <= throttle <= 2200.0:
                return mm.MAV_RESULT_FAILED
            duty = min(max((throttle - 1000.0) / 1000.0, 0.0), 1.0)
        else:
            return mm.MAV_RESULT_UNSUPPORTED
        if count == 0:
            tests = ((now, now + timeout_s, tuple(range(N_MOTORS)), duty),)
            what = "all motors"
        else:
            if not 1 <= instance <= N_MOTORS:
                return mm.MAV_RESULT_FAILED
            tests = []
            for k in range(count):
                motor = instance - 1 + k
                if motor >= N_MOTORS:
                    break
                start = now + k * 1.5 * timeout_s
                tests.append((start, start + timeout_s, (motor,), duty))
            tests = tuple(tests)
            what = f"motor {instance}" + (f" and the next {len(tests) - 1}" if len(tests) > 1 else "")
        v.start_motor_test(now, tests)
        log.info("motor test: %s at duty %.2f for %.1f s", what, duty, timeout_s)
        self._statustext(mm.MAV_SEVERITY_INFO, "starting motor test")
        return mm.MAV_RESULT_ACCEPTED

    def _position_target(self, now: float, msg: mm.SetPositionTargetLocalNed) -> None:
        v = self.vehicle
        if msg.target_system not in (0, SYSTEM_ID):
            return
        sp = self._setpoints
        sp["count"] += 1
        sp["first_t_s"] = round(now, 4) if sp["first_t_s"] is None else sp["first_t_s"]
        sp["last_t_s"] = round(now, 4)
        yaw_free = mm.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mm.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        if msg.type_mask & yaw_free == yaw_free:
            sp["without_yaw_rate"] += 1
            if not self._yaw_warning_logged:
                self._yaw_warning_logged = True
                log.warning("SET_POSITION_TARGET_LOCAL_NED ignores both yaw and yaw rate (type_mask 0x%04X): "
                            "ArduCopter would turn the nose toward the direction of travel "
                            "(WP_YAW_BEHAVIOR); send yaw rate 0 (type_mask 0x05C7) to hold the heading",
                            msg.type_mask)
        if v.mode != mm.COPTER_MODE_GUIDED or not v.armed:
            self._position_targets_ignored += 1
            sp["ignored_not_guided"] += 1
            return
        position_ignored = msg.type_mask & 0b111 == 0b111
        velocity_used = msg.type_mask & 0b111000 != 0b111000
        frames = (mm.MAV_FRAME_LOCAL_NED, mm.MAV_FRAME_LOCAL_OFFSET_NED, mm.MAV_FRAME_BODY_NED,
                  mm.MAV_FRAME_BODY_OFFSET_NED)
        if not (position_ignored and velocity_used) or msg.coordinate_frame not in frames:
            self._position_targets_ignored += 1
            log.debug("ignoring a non-velocity position target (type_mask %d)", msg.type_mask)
            return
        self._guided_targets += 1
        log.debug("GUIDED velocity target (%.3f, %.3f) m/s, frame %d", msg.vx_m_s, msg.vy_m_s,
                  msg.coordinate_frame)
        v.set_velocity_target(now, (msg.vx_m_s, msg.vy_m_s, msg.vz_m_s))

    # -- report ----------------------------------------------------------------------

    def report(self, end_s: float) -> dict:
        """The JSON-able summary written by ``--report``."""
        v = self.vehicle
        link_stats = None
        if self._link is not None:
            s = self._link.stats
            link_stats = {"sent": s.sent, "received": s.received, "bad_frames": s.bad_frames}
        return {
            "sim_time_s": round(end_s, 4),
            "speed": self.config.speed,
            "stop_reason": self.stop_reason,
            "distance_sensor": self.sensors.report(),
            "message_intervals_us": {STREAM_NAMES[i]: (-1 if r is None else int(round(r * 1e6)))
                                     for i, r in self._rates.items()},
            "interval_requests": self._interval_history,
            "commands": self._commands,
            "statustext": self._statustexts,
            "reboots": self._reboots,
            "guided_velocity_targets": self._guided_targets,
            "position_targets_ignored": self._position_targets_ignored,
            "setpoints": dict(self._setpoints),
            "min_wall_distance_m": (round(v.dynamics.min_wall_distance_m, 4)
                                    if math.isfinite(v.dynamics.min_wall_distance_m) else None),
            "collisions": v.dynamics.collisions,
            "avoidance": dict(v.avoidance),
            "mode_changes": self._mode_changes,
            "gusts": [{"start_s": t, "end_s": round(t + d, 4), "speed_m_s": speed}
                      for t, speed, d in self.config.gusts],
            "mic_noise": [{"start_s": t, "end_s": round(t + d, 4), "level_db": level}
                          for t, d, level in self.config.mic_noise],
            "messages_received": self._messages_received,
            "armed": self.vehicle.armed,
            "mode": self.vehicle.mode,
            "position_m": [round(float(x), 4) for x in self.vehicle.position_m],
            "height": {"takeoff_m": self.config.takeoff_m,
                       "mic_ground_height_m": self.config.mic_ground_height_m,
                       "floor_reflection": self.geometry.floor_reflection_coefficient,
                       "scripted": [{"t_s": t, "altitude_m": a} for t, a in self.config.heights],
                       "altitude_m": round(float(-self.vehicle.position_m[2]), 4),
                       "max_altitude_m": round(self.vehicle.max_altitude_m, 4),
                       "touchdowns": list(self.vehicle.touchdowns)},
            "audio_samples": self._audio.samples_written if self._audio is not None else 0,
            "sample_rate_hz": self.config.sample_rate_hz,
            "link": link_stats,
        }

    def _write_report(self, end_s: float) -> None:
        path = self.config.report_path
        tmp = f"{path}.tmp{os.getpid()}"
        try:
            with open(tmp, "w") as f:
                json.dump(self.report(end_s), f, indent=1)
            os.replace(tmp, path)
        except OSError as exc:
            log.error("cannot write the report %s: %s", path, exc)


# ---------------------------------------------------------------------------- CLI


def _wall_profile(text: str):
    try:
        points = []
        for item in text.split(","):
            t, d = item.split(":")
            points.append((float(t), float(d)))
        return tuple(points)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T:D,T:D,... (seconds:metres), got {text!r}") from None


def _floats(item: str, n_min: int, n_max: int) -> list[float]:
    parts = item.split(":")
    if not n_min <= len(parts) <= n_max:
        raise ValueError(item)
    values = [float(x) for x in parts]
    if not all(math.isfinite(x) for x in values):
        raise ValueError(item)
    return values


def _float_tuples(n: int, expected: str):
    """An argparse type: comma-separated items of ``n`` colon-separated numbers."""
    def parse(text: str):
        try:
            return tuple(tuple(_floats(item, n, n)) for item in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    return parse


_gusts = _float_tuples(3, "T:SPEED:DURATION,... (seconds:m/s:seconds)")
_heights = _float_tuples(2, "T:ALT,... (seconds:metres)")


def _mic_noise(text: str):
    try:
        out = []
        for item in text.split(","):
            values = _floats(item, 2, 3)
            out.append((values[0], values[1], values[2] if len(values) == 3 else MIC_NOISE_LEVEL_DB))
        return tuple(out)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected T:DURATION[:LEVEL_DB],... (seconds:seconds:dB), got {text!r}") from None


def _mode_changes(text: str):
    out = []
    for item in text.split(","):
        t, sep, name = item.partition(":")
        try:
            t_s = float(t)
        except ValueError:
            t_s = math.nan
        if not sep or not math.isfinite(t_s):
            raise argparse.ArgumentTypeError(f"expected T:MODE,... (seconds:mode name), got {text!r}")
        mode = MODE_BY_NAME.get(name.strip().upper())
        if mode is None:
            raise argparse.ArgumentTypeError(f"unknown mode {name!r} (the simulator has "
                                             f"{', '.join(MODE_BY_NAME)})")
        out.append((t_s, mode))
    return tuple(out)


class _ArgumentParser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


def build_parser(prog: str = "python -m sim") -> argparse.ArgumentParser:
    """The command-line options of the simulated autopilot."""
    p = _ArgumentParser(prog=prog, description="Simulated ArduCopter speaking MAVLink 2 (system 1, "
                        "component 1), with the matching microphone audio. Times are simulated seconds.")
    p.add_argument("--link", default=DEFAULT_LINK, metavar="URL",
                   help="link URL: udpout:HOST:PORT (default %(default)s), udpin:HOST:PORT, "
                        "tcpin:HOST:PORT, tcp:HOST:PORT, a serial device or sim://NAME")
    p.add_argument("--hover-throttle", type=float, default=0.5, metavar="DUTY",
                   help="throttle duty when armed and spun up, 0-1 (default %(default)s)")
    p.add_argument("--spin-up", type=float, default=1.0, metavar="S",
                   help="ramp time from 0 to hover throttle after arming (default %(default)s)")
    p.add_argument("--throttle-noise", type=float, default=0.005, metavar="STD",
                   help="slow random wander of the duty while armed (default %(default)s)")
    p.add_argument("--temperature-c", type=float, default=20.0, metavar="C",
                   help="air temperature for SCALED_PRESSURE and the audio (default %(default)s)")
    wall = p.add_mutually_exclusive_group()
    wall.add_argument("--wall-m", type=float, default=None, metavar="D",
                      help="wall this far ahead of the start position along the sensor axis")
    wall.add_argument("--wall-profile", type=_wall_profile, default=None, metavar="T:D,...",
                      help="moving wall: distances D (m) at times T (s), linear in between")
    p.add_argument("--audio-out", default=None, metavar="PATH",
                   help="write the microphone as raw S16_LE mono PCM to PATH ('-' = stdout)")
    p.add_argument("--sample-rate", type=int, default=44100, metavar="HZ",
                   help="audio sample rate (default %(default)s)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="run X times faster than real time (default %(default)s); with --audio-out at "
                        "44.1 kHz the simulator takes ~65%% of a core at 4x and keeps up to ~5-6x "
                        "(a warning says when the audio falls behind)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--reboot-after", type=float, default=None, metavar="S",
                   help="simulate an autopilot reboot after S seconds")
    p.add_argument("--reboot-duration", type=float, default=1.0, metavar="S",
                   help="how long a reboot keeps the link silent (default %(default)s)")
    p.add_argument("--arm", action="store_true", help="start armed")
    p.add_argument("--prx-arming-check", action="store_true",
                   help="refuse arming while a proximity sensor has no data (PRX1_TYPE=2)")
    dyn = p.add_argument_group("vehicle dynamics and scenario events (simulated seconds)")
    dyn.add_argument("--mass-kg", type=float, default=1.2, metavar="KG",
                     help="vehicle mass (default %(default)s)")
    dyn.add_argument("--drag", type=float, default=ARDUCOPTER_DRAG_N_PER_M_S, metavar="N_PER_M_S",
                     help="linear drag on the air-relative velocity, N per m/s (default %(default)s)")
    dyn.add_argument("--accel-max", type=float, default=ARDUCOPTER_ACCEL_MAX_M_S2, metavar="M_S2",
                     help="acceleration limit of the velocity controller, like WPNAV_ACCEL "
                          "(default %(default)s)")
    dyn.add_argument("--turbulence-m-s", type=float, default=0.0, metavar="STD",
                     help="wind turbulence per horizontal axis, m/s (1 s correlation; default %(default)s)")
    dyn.add_argument("--gust", type=_gusts, default=(), metavar="T:SPEED:DURATION[,...]",
                     help="gusts toward the wall (+x) from T s at SPEED m/s for DURATION s "
                          "(0.3 s raised-cosine edges)")
    dyn.add_argument("--mic-noise", type=_mic_noise, default=(), metavar="T:DURATION[:LEVEL_DB][,...]",
                     help="loud broadband noise at the microphone (wind on the mic) from T s for DURATION "
                          f"s, LEVEL_DB above the propeller sound at hover (default +{MIC_NOISE_LEVEL_DB:g})")
    dyn.add_argument("--mode-change", type=_mode_changes, default=(), metavar="T:MODE[,...]",
                     help="the pilot flips the RC mode switch at T s to MODE "
                          f"({'/'.join(MODE_BY_NAME)}); a heartbeat goes out at once")
    dyn.add_argument("--avoid-margin-m", type=float, default=None, metavar="M",
                     help="simple avoidance from the forward DISTANCE_SENSOR: approach speed limited to "
                          "sqrt(2 accel-max (d - M)), back away at up to 0.75 m/s inside M (default off)")
    dyn.add_argument("--takeoff-m", type=float, default=TAKEOFF_M, metavar="ALT",
                     help="once armed and spun up, take off to ALT m at up to 0.5 m/s "
                          "(default %(default)s; 0 stays on the ground)")
    dyn.add_argument("--height", type=_heights, default=(), metavar="T:ALT[,...]",
                     help="the world's script of heights: from T s fly at ALT m above the ground "
                          "(0 lands and disarms); the companion's setpoints never change the height")
    dyn.add_argument("--mic-ground-height-m", type=float, default=MIC_GROUND_HEIGHT_M, metavar="M",
                     help="height of the microphone above the floor while on the ground "
                          "(default %(default)s)")
    dyn.add_argument("--floor-reflection", type=float, default=None, metavar="R",
                     help="reflection coefficient of the floor in the audio (default 0.6, a concrete "
                          "or wooden floor; 0 = no floor)")
    dyn.add_argument("--truth", action="store_true",
                     help="stream NAMED_VALUE_FLOAT SIM_DIST (true distance to the wall, m), SIM_VX "
                          "(velocity along x, m/s), SIM_WIND (wind along x, m/s) and SIM_HGT (true "
                          "height of the microphone above the floor, m) at 20 Hz")
    p.add_argument("--report", default=None, metavar="FILE", help="write a JSON report at exit")
    p.add_argument("--seed", type=int, default=0, help="seed of the audio and throttle noise")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    return p


def config_from_args(args: argparse.Namespace) -> AutopilotConfig:
    return AutopilotConfig(
        link_url=args.link, hover_throttle=args.hover_throttle, spin_up_s=args.spin_up,
        throttle_noise=args.throttle_noise, temperature_c=args.temperature_c, wall_m=args.wall_m,
        wall_profile=args.wall_profile, sample_rate_hz=args.sample_rate, audio_out=args.audio_out,
        speed=args.speed, duration_s=args.duration, reboot_after_s=args.reboot_after,
        reboot_duration_s=args.reboot_duration, report_path=args.report, seed=args.seed,
        arm_at_start=args.arm, prx_arming_check=args.prx_arming_check, mass_kg=args.mass_kg,
        drag_n_per_m_s=args.drag, accel_max_m_s2=args.accel_max, turbulence_m_s=args.turbulence_m_s,
        gusts=args.gust, mic_noise=args.mic_noise, mode_changes=args.mode_change, truth=args.truth,
        avoid_margin_m=args.avoid_margin_m, takeoff_m=args.takeoff_m,
        mic_ground_height_m=args.mic_ground_height_m, heights=args.height,
        floor_reflection=args.floor_reflection)


def main(argv=None, prog: str = "python -m sim") -> int:
    """Entry point of ``python -m sim`` / ``companion sim-autopilot``.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).
    prog : str
        Program name for help and error messages.

    Returns
    -------
    int
        0 after a clean stop (duration, SIGTERM/SIGINT, audio reader gone); 2 for bad
        options or a link that cannot be opened.
    """
    args = build_parser(prog).parse_args(argv)
    logging.basicConfig(stream=sys.stderr, format="%(asctime)s %(name)s %(levelname)s: %(message)s",
                        level=logging.DEBUG if args.verbose else logging.WARNING if args.quiet
                        else logging.INFO)
    try:
        config = config_from_args(args)
        autopilot = SimAutopilot(config)
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda signum, frame: autopilot.stop(
                f"signal {signal.Signals(signum).name}"))
    try:
        return autopilot.run()
    except UserError as exc:
        print(f"{prog}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return exc.exit_code
    except CompanionError as exc:
        print(f"{prog}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


__all__ = ["AutopilotConfig", "SimAutopilot", "Vehicle", "DistanceSensors", "AudioWriter", "SimClock",
           "build_parser", "config_from_args", "main"]
