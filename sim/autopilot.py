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
import sys
import threading

from companion.errors import CompanionError, LinkError, UserError
from mavlink_bridge import messages as mm
from sim.audio_out import AudioWriter, open_audio_sink, silence_stdout
from sim.autopilot_config import (ARDUCOPTER_ACCEL_MAX_M_S2, ARDUCOPTER_DRAG_N_PER_M_S, COMPONENT_ID,
                                  DEFAULT_LINK, MIC_GROUND_HEIGHT_M, MODE_BY_NAME, SYSTEM_ID, TAKEOFF_M,
                                  AutopilotConfig)
from sim.clock import SimClock
from sim.commands import CommandHandler
from sim.sensors import DistanceSensors
from sim.telemetry import Telemetry
from sim.vehicle import FLOOR_MAX_M, Vehicle

log = logging.getLogger("sim.autopilot")

#: Default level of a ``--mic-noise`` burst above the propeller sound at hover, dB.
MIC_NOISE_LEVEL_DB = 20.0
#: Longest wait of the main loop for a message, s (wall clock).
_TICK_S = 0.005
#: The STATUSTEXT of every boot.
BANNER = "ArduCopter V4.7.0-sim (simulated)"


class SimAutopilot:
    """The simulated ArduCopter: the link, the clock and the main loop, reboots, the report.

    What it does is in its parts: :class:`sim.vehicle.Vehicle` (throttle, motion, wall
    and floor), :class:`sim.sensors.DistanceSensors` (DISTANCE_SENSOR),
    :class:`sim.telemetry.Telemetry` (the streams), :class:`sim.commands.CommandHandler`
    (what it receives) and :class:`sim.audio_out.AudioWriter` (the microphone).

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
        self.telemetry = Telemetry(config, self.vehicle)
        self.commands = CommandHandler(config, self.clock, self.vehicle, self.sensors, self.telemetry,
                                       send=self._send, statustext=self._statustext,
                                       reboot_at=self._reboot_at)
        self.stop_event = threading.Event()
        self.stop_reason = ""
        self._audio_sink = audio_sink
        self._link = None
        self._link_url = config.link_url
        self._reboot_at_s = config.reboot_after_s
        self._rebooting_until_s: float | None = None
        self._statustexts: list[dict] = []
        self._reboots: list[dict] = []
        self._pending_modes = sorted(config.mode_changes)
        self._audio: AudioWriter | None = None
        self._audio_close = None

    # -- time ------------------------------------------------------------------------

    def time_boot_ms(self, t_s: float) -> int:
        return self.telemetry.time_boot_ms(t_s)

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
                self.commands.arm(0.0)
            self._statustext(mm.MAV_SEVERITY_INFO, BANNER)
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
                sink, close = open_audio_sink(cfg.audio_out)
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
                self.commands.rc_mode_switch(now, self._pending_modes.pop(0)[1])
            for text in self.sensors.check(now):
                self._statustext(mm.MAV_SEVERITY_WARNING, text)
            self.vehicle.update(now, self.sensors.forward_obstacle_m())
            for message in self.telemetry.streams_due(now) + self.telemetry.truth_due(now):
                self._send(message)
            wait_s = min(self.telemetry.due_times() + [now + _TICK_S * cfg.speed]) - now
            received = self._link.recv(timeout_s=max(0.0, min(self.clock.wall_delay_s(wait_s), _TICK_S)))
            while received is not None:
                self.commands.handle(self.clock.now_s(), received)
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
                silence_stdout()
        if self._link is not None:
            self._link.close()
        if self.config.report_path:
            self._write_report(end_s)

    # -- reboot ----------------------------------------------------------------------

    def _reboot_at(self, t_s: float) -> None:
        self._reboot_at_s = t_s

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
        self.telemetry.reboot(t_s)
        self.sensors.reboot()
        self._link = open_link(self._link_url, source_system=SYSTEM_ID, source_component=COMPONENT_ID,
                               reconnect=True)
        self._reboots[-1]["back_at_s"] = round(t_s, 4)
        log.info("rebooted: time_boot_ms from 0, stream rates back to defaults")
        self._statustext(mm.MAV_SEVERITY_INFO, BANNER)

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
            "message_intervals_us": self.telemetry.intervals_us(),
            "interval_requests": self.telemetry.interval_history,
            "commands": self.commands.commands,
            "statustext": self._statustexts,
            "reboots": self._reboots,
            "guided_velocity_targets": self.commands.guided_targets,
            "position_targets_ignored": self.commands.position_targets_ignored,
            "setpoints": dict(self.commands.setpoints),
            "min_wall_distance_m": (round(v.dynamics.min_wall_distance_m, 4)
                                    if math.isfinite(v.dynamics.min_wall_distance_m) else None),
            "collisions": v.dynamics.collisions,
            "avoidance": dict(v.avoidance),
            "mode_changes": self.commands.mode_changes,
            "gusts": [{"start_s": t, "end_s": round(t + d, 4), "speed_m_s": speed}
                      for t, speed, d in self.config.gusts],
            "mic_noise": [{"start_s": t, "end_s": round(t + d, 4), "level_db": level}
                          for t, d, level in self.config.mic_noise],
            "messages_received": self.commands.messages_received,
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


__all__ = ["AutopilotConfig", "SimAutopilot", "SimClock", "build_parser", "config_from_args", "main"]
