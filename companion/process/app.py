"""The companion loop: audio source -> estimator -> policy -> MAVLink link.

:class:`Companion` is a library object: give it any :class:`~companion.process.audio.AudioSource`
(microphone, WAV, stdin, a capture driver of your own) and any
:class:`~mavlink_bridge.link.Link`, and call :meth:`Companion.run`. The clock is
injected (``clock`` returns seconds, monotonic), so tests can drive it.

One thread runs the loop: it reads one block of audio (at most one hop of the
estimator), drains the link's inbound queue, feeds the estimator and sends what the
policy (:mod:`companion.process.policy`) says. The link's own I/O thread owns the
pymavlink connection; ``send`` only queues.

The loop is the wiring; each responsibility has its own piece, testable alone:

- :class:`~companion.process.intake.AudioIntake`: the audio source and its faults;
- :class:`~companion.process.publisher.Publisher`: estimates -> ``DISTANCE_SENSOR``;
- :class:`~companion.process.commands.CommandHandler`: commands, parameters, and who
  may send them;
- :class:`~companion.process.vehicle.VehicleState`: what the autopilot says;
- :class:`~companion.control.engage.WallHoldSupervisor`: wall-hold.

What stays here: the link (heartbeats, inbound messages, the streams requested), the
throttle fault, the estimator and its inputs (throttle, temperature, rate hint,
height), and the setpoints.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace

import numpy as np

from companion.control.engage import AccelerationSetpoint, PositionSetpoint, WallHoldSupervisor
from companion.errors import CompanionError, EndOfAudio
from companion.estimation.estimator import make_estimator
from companion.estimation.table import FreeFieldTable
from companion.process.commands import CommandHandler
from companion.process.component import ComponentServices
from companion.process.config import CompanionConfig
from companion.process.intake import AudioIntake
from companion.process.params import ParameterServer
from companion.process.publisher import Publisher
from companion.process.stats import CompanionStats
from companion.process.vehicle import VehicleState

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
#: Longest wait for an audio block in one step (real seconds).
AUDIO_WAIT_S = 0.1
#: SET_POSITION_TARGET_LOCAL_NED type mask: use vx, vy, vz and yaw rate (0: hold the
#: heading); ignore position, acceleration and yaw. A mask that also ignores the yaw rate
#: (0x0DC7) lets ArduCopter's WP_YAW_BEHAVIOR turn the nose into the direction of
#: travel, and body-frame setpoints turn with it (measured on ArduCopter 4.7 SITL).
VELOCITY_TYPE_MASK = 0x05C7
#: The same for a position to hold (PX4 after the brake, engage.py): use x, y, z (the
#: local NED frame) and yaw rate 0; ignore velocity, acceleration and yaw.
POSITION_TYPE_MASK = 0x05F8
#: The same for an acceleration (``wallhold.controller = "acceleration"``): use afx, afy
#: (north, east) and vz, yaw rate 0; ignore position, vx, vy, afz and yaw. PX4 then
#: flies the horizontal acceleration as it is (its velocity loop adds nothing on an
#: axis without a velocity setpoint) and holds the height on vz.
ACCELERATION_TYPE_MASK = 0x051F


def setpoint_message(setpoint, time_boot_ms: int, target_system: int, target_component: int):
    """The ``SET_POSITION_TARGET_LOCAL_NED`` of a wall-hold setpoint: a
    :class:`~companion.control.engage.Setpoint` as a body-frame velocity
    (:data:`VELOCITY_TYPE_MASK`), a :class:`~companion.control.engage.PositionSetpoint`
    as a local NED position (:data:`POSITION_TYPE_MASK`), an
    :class:`~companion.control.engage.AccelerationSetpoint` as a local NED acceleration
    (:data:`ACCELERATION_TYPE_MASK`); all hold the heading."""
    from mavlink_bridge import messages as m

    head = dict(time_boot_ms=time_boot_ms, target_system=target_system,
                target_component=target_component, yaw_rate_rad_s=0.0)
    if isinstance(setpoint, AccelerationSetpoint):
        return m.SetPositionTargetLocalNed(
            **head, coordinate_frame=m.MAV_FRAME_LOCAL_NED, type_mask=ACCELERATION_TYPE_MASK,
            vz_m_s=setpoint.vz_m_s, afx=setpoint.north_m_s2, afy=setpoint.east_m_s2)
    if isinstance(setpoint, PositionSetpoint):
        return m.SetPositionTargetLocalNed(
            **head, coordinate_frame=m.MAV_FRAME_LOCAL_NED, type_mask=POSITION_TYPE_MASK,
            x_m=setpoint.north_m, y_m=setpoint.east_m, z_m=setpoint.down_m)
    return m.SetPositionTargetLocalNed(
        **head, coordinate_frame=m.MAV_FRAME_BODY_NED, type_mask=VELOCITY_TYPE_MASK,
        vx_m_s=setpoint.vx_m_s, vy_m_s=setpoint.vy_m_s, vz_m_s=setpoint.vz_m_s)


class Companion:
    """The running sensor. See the module docstring.

    Parameters
    ----------
    config : CompanionConfig
    table : FreeFieldTable
    audio : AudioSource
    link : Link
    clock : callable, optional
        Monotonic seconds.
    reopen_audio : callable, optional
        ``() -> AudioSource``: how to get the audio back after it was lost.
    recorder : Recorder, optional
        Told about every audio block (with the throttle and temperature it was
        estimated with), every estimate and every message sent (see
        :class:`Recorder`); ``companion run --record DIR`` passes one.
    config_path : path, optional
        The TOML file a ``PARAM_SET`` from a ground station is saved to (None: the
        value holds until the process ends).
    """

    def __init__(self, config: CompanionConfig, table: FreeFieldTable, audio, link, *,
                 clock=time.monotonic, reopen_audio=None, recorder=None, config_path=None):
        self.config = config
        self.table = table
        self.link = link
        self.clock = clock
        self.recorder = recorder
        table.check_audio(audio.sample_rate_hz)
        self._temperature_c = config.temperature.temperature_c
        self.estimator = self._new_estimator()
        self.vehicle = VehicleState(config)
        self.stats = CompanionStats()
        self._boot_s = clock()
        self._last_boot_ms = -1
        self._next_heartbeat_s = self._boot_s
        self._throttle_announced: str | None = None
        self.hold = WallHoldSupervisor(config)
        #: The MAVLink parameter server (answered from start-up, before any autopilot).
        self.params = ParameterServer(config, system_id=self.vehicle.own_system_id,
                                      component_id=config.identity.component_id)
        #: Where the height comes from (``VehicleState.height_above_floor``'s source), as
        #: last logged; "" before anything was logged.
        self._height_source: str | None = ""
        self.publisher = Publisher(config, self.vehicle, send=self._send, say=self._say,
                                   time_boot_ms=self.time_boot_ms, stats=self.stats)
        self.intake = AudioIntake(
            audio, table, start_s=self._boot_s, reopen=reopen_audio, say=self._say,
            on_lost=self.publisher.estimate_lost_now, on_gap=self._restart_estimator,
            stats=self.stats, real_time=getattr(clock, "real_time", clock is time.monotonic))
        self.services = ComponentServices(config.identity.component_id, self.params,
                                          heartbeat=self._heartbeat_message,
                                          last_reading=lambda: self.publisher.last_reading)
        self.commands = CommandHandler(
            config, self.vehicle, self.hold, self.params, self.services, send=self._send,
            say=self._say, apply_config=self._apply_config,
            measurement=lambda: self.publisher.measurement, stats=self.stats,
            config_path=config_path)
        self._stop = threading.Event()

    @property
    def audio(self):
        """The audio source now open (None while a lost one is being reopened)."""
        return self.intake.audio

    # ------------------------------------------------------------------ helpers
    def time_boot_ms(self) -> int:
        """The companion's boot time, ms, strictly increasing from one message to the
        next (ArduPilot ignores a reading whose timestamp did not change)."""
        ms = int((self.clock() - self._boot_s) * 1000.0)
        self._last_boot_ms = max(ms, self._last_boot_ms + 1)
        return self._last_boot_ms

    def _send(self, message) -> None:
        try:
            self.link.send(message)
        except CompanionError as exc:
            log.warning("could not send %s: %s", type(message).__name__, exc)
            return
        if self.recorder is not None:
            self.recorder.on_sent(self.clock(), message)

    def status_text(self, text: str, severity: int | None = None) -> None:
        """A ``STATUSTEXT`` (and a log line): the pilot's view of a state change."""
        from mavlink_bridge import messages as m

        severity = m.MAV_SEVERITY_INFO if severity is None else severity
        level = logging.WARNING if severity <= m.MAV_SEVERITY_WARNING else logging.INFO
        log.log(level, "%s", text)
        self._send(m.StatusText(severity=severity, text=f"ACW: {text}"[:50]))
        self.stats.statustexts_sent += 1

    def _say(self, text: str, warning: bool = False) -> None:
        """:meth:`status_text` at WARNING or INFO (what the pieces are given)."""
        from mavlink_bridge import messages as m

        self.status_text(text, m.MAV_SEVERITY_WARNING if warning else None)

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe)."""
        self._stop.set()

    def _apply_config(self, config: CompanionConfig, announce: bool = False) -> None:
        """A new configuration (a ``PARAM_SET``, wall-hold's set distance) for every part;
        with ``announce`` the changed parameters are sent to the ground stations."""
        self.config = config
        self.vehicle.config = config
        self.publisher.config = config
        self.commands.config = config
        self.hold.set_config(config)
        for value in self.params.set_config(config):
            if announce:
                self._send(value)

    # ------------------------------------------------------------------ health
    def fault(self, now_s: float) -> str | None:
        """What keeps the sensor from measuring, or None."""
        return self.intake.fault or self._throttle_fault(now_s)

    def _throttle_fault(self, now_s: float) -> str | None:
        """The fault "throttle unknown or stale": the armed vehicle's throttle is missing.

        Not during the first ``throttle.stale_s`` after the autopilot was found (or came
        back): its throttle stream is only being requested then.
        """
        v = self.vehicle
        if not v.armed or not v.autopilot_known(now_s) or v.duty(now_s) is not None:
            return None
        if v.known_since_s is not None and now_s - v.known_since_s <= self.config.throttle.stale_s:
            return None
        return "throttle unknown or stale"

    def _announce_faults(self, now_s: float) -> None:
        """``STATUSTEXT`` when the throttle goes missing and when it is back (the audio
        faults have their own, where they are detected)."""
        fault = self._throttle_fault(now_s)
        if fault == self._throttle_announced:
            return
        if fault is not None:
            self._say(f"{fault}: no readings", True)
        elif self.vehicle.armed and self.vehicle.duty(now_s) is not None:
            self._say("throttle back")
        self._throttle_announced = fault

    def _heartbeat(self, now_s: float) -> None:
        # From start-up, before any autopilot is heard: a peer that answers only whoever
        # wrote to it first (a udpin router, MAVProxy's --out udpin) must hear us.
        if now_s < self._next_heartbeat_s:
            return
        self._next_heartbeat_s = now_s + HEARTBEAT_PERIOD_S
        self._send(self._heartbeat_message())
        self.stats.heartbeats_sent += 1

    def _heartbeat_message(self):
        from mavlink_bridge import messages as m

        if self.fault(self.clock()):
            status = m.MAV_STATE_CRITICAL
        elif self.intake.starting:
            status = m.MAV_STATE_BOOT       # the audio source has not delivered yet
        else:
            status = m.MAV_STATE_ACTIVE
        return m.Heartbeat(type=m.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=m.MAV_AUTOPILOT_INVALID,
                           base_mode=0, custom_mode=0, system_status=status)

    # ------------------------------------------------------------------ inbound
    def _drain_link(self, now_s: float) -> None:
        self._receive(now_s)
        for event in self.vehicle.tick(now_s):
            self._on_event(event)
        self.vehicle.want_motion = self.hold.wants_motion
        self._request_streams(now_s)
        temperature = self.vehicle.temperature_c(now_s)
        if abs(temperature - self._temperature_c) >= 0.5:
            self._temperature_c = temperature
            self.estimator.set_temperature_c(temperature)
            log.info("air temperature %.1f °C", temperature)

    def _receive(self, now_s: float) -> None:
        """Everything the link holds now, handled (the vehicle state, commands,
        parameters, file transfer)."""
        from mavlink_bridge import messages as m

        while True:
            rx = self.link.recv(timeout_s=0)
            if rx is None:
                break
            for event in self.vehicle.on_message(rx, now_s):
                self._on_event(event)
            if isinstance(rx.message, (m.CommandLong, m.CommandInt)):
                self.commands.on_command(rx, now_s)
            elif isinstance(rx.message, (m.ParamRequestList, m.ParamRequestRead, m.ParamSet)):
                self.commands.on_param(rx)
            elif isinstance(rx.message, m.FileTransferProtocol):
                for reply in self.services.file_transfer(rx, self.vehicle.own_system_id):
                    self._send(reply)
            if isinstance(rx.message, m.CommandAck) and rx.message.result != m.MAV_RESULT_ACCEPTED \
                    and rx.message.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                log.warning("the autopilot refused a message interval (result %d)",
                            rx.message.result)

    def _on_event(self, event) -> None:
        if event.kind in ("autopilot found", "autopilot back"):
            # Let it know us at once (it may have missed the heartbeats before it was up).
            self._next_heartbeat_s = self.clock()
        if event.kind == "autopilot found":
            self._set_source_identity()
            # QGroundControl reads integer parameters bytewise on PX4, C-cast on ArduPilot.
            self.params.set_bytewise(self.vehicle.is_px4)
            self.status_text(f"started, listening for walls ({self.config.estimation.method})")
        elif event.kind == "autopilot lost":
            log.warning("autopilot lost: %s", event.detail)
        elif event.kind == "mode":
            log.info("autopilot mode %s", event.detail)
        else:
            self.status_text(f"{event.kind} {event.detail}".strip())

    def _set_source_identity(self) -> None:
        """Speak with the vehicle's system id from now on (a component shares its
        vehicle's id); said in a STATUSTEXT and the log when it changes."""
        system_id = self.vehicle.own_system_id
        if system_id == self.params.system_id:
            return
        before = self.params.system_id
        set_source = getattr(self.link, "set_source", None)
        if set_source is not None:
            set_source(system_id, self.config.identity.component_id)
        self.params.set_system_id(system_id)
        self.status_text(f"system id {before} -> {system_id} (the autopilot's)")

    # ------------------------------------------------------------------ wall-hold
    def _wall_hold(self, now_s: float) -> None:
        out = self.hold.step(now_s, self.vehicle, self.publisher.measurement, self.fault(now_s))
        if self.recorder is not None and out.command is not None:
            self.recorder.on_hold(now_s, out)
        for text, warning in out.texts:
            self._say(text, warning)
        if out.setpoint is None or self.vehicle.system_id is None:
            return
        self._send(setpoint_message(out.setpoint, self.time_boot_ms(), self.vehicle.system_id,
                                    self.vehicle.component_id or 0))
        self.stats.setpoints_sent += 1

    def _request_streams(self, now_s: float) -> None:
        from mavlink_bridge import messages as m

        for msg_id, interval_us in self.vehicle.streams_to_request(now_s).items():
            self._send(m.CommandLong(
                target_system=self.vehicle.system_id, target_component=self.vehicle.component_id,
                command=m.MAV_CMD_SET_MESSAGE_INTERVAL,
                params=(float(msg_id), float(interval_us), 0.0, 0.0, 0.0, 0.0, 0.0)))
            log.debug("requested message %d every %d µs", msg_id, interval_us)

    # ------------------------------------------------------------------ audio
    def _audio_wait_s(self, now_s: float) -> float:
        """How long to wait for audio (real seconds): AUDIO_WAIT_S, or less when a
        wall-hold setpoint falls due sooner (a late or bursty audio source must not
        thin out the setpoints: ArduCopter SITL got 14 instead of 20 Hz)."""
        due = self.hold.next_setpoint_s(now_s, self.vehicle)
        if due is None:
            return AUDIO_WAIT_S
        scale = getattr(self.clock, "scale", 1.0)
        return min(max((due - now_s) / scale, 0.0), AUDIO_WAIT_S)

    def _new_estimator(self):
        settings = replace(self.config.estimation.settings, temperature_c=self._temperature_c)
        return make_estimator(self.config.estimation.method, self.table, settings)

    def _restart_estimator(self) -> None:
        """What the estimator holds came before a gap in the audio: start afresh."""
        self.estimator = self._new_estimator()
        if self.recorder is not None:
            self.recorder.on_reset(self.clock())

    # ------------------------------------------------------------------ one step
    def step(self) -> None:
        """Read one block of audio and do everything that follows from it."""
        now = self.clock()
        self._drain_link(now)
        self._announce_faults(now)
        self._heartbeat(now)
        block = self.intake.read(now, self.estimator.hop, self._audio_wait_s(now))
        arrived_s = self.clock()
        if block.size == 0:
            self._receive(arrived_s)
            self._wall_hold(arrived_s)      # its failsafes run without audio too
            return
        self.stats.audio_frames += block.size
        duty = self.vehicle.duty(arrived_s)
        # The vehicle's own velocity tells the estimator how a still wall's distance
        # changes (it finds the wall while the vehicle flies toward or away from it).
        toward = self.hold.velocity_toward(arrived_s, self.vehicle)
        hint = None if toward is None else -toward
        set_hint = getattr(self.estimator, "set_rate_hint", None)
        if set_hint is not None:
            set_hint(hint)
        height = self._height(arrived_s)
        if self.recorder is not None:
            self.recorder.on_audio(arrived_s, block, duty, self._temperature_c, hint, height)
        estimates = self.estimator.process(block, np.nan if duty is None else duty)
        for e in estimates:
            if self.recorder is not None:
                self.recorder.on_estimate(arrived_s, e)
            self._publish(e, arrived_s)
        # What the autopilot said while the audio was awaited and processed (a pilot's
        # mode change above all) before a setpoint goes out: on a busy board that wait
        # can reach a setpoint period, and ArduCopter SITL got one setpoint after the
        # LOITER the companion had already been sent.
        now = self.clock()
        self._receive(now)
        self._wall_hold(now)

    def _height(self, now_s: float) -> tuple[float, float, float] | None:
        """Tell the estimator the microphone's height above the floor (see
        ``VehicleState.height_above_floor``); returns ``(height_m, std_m, rate_m_s)`` or
        None, as told. Says in the log when where the height comes from changes."""
        set_height = getattr(self.estimator, "set_height", None)
        if set_height is None or not self.vehicle.want_height:
            return None
        known = self.vehicle.height_above_floor(now_s)
        source = None if known is None else known[3]
        if source is not None and source != self._height_source:
            log.info("floor: height from %s (%.2f m)", source, known[0])
            self._height_source = source
        elif source is None and self._height_source is not None and self.vehicle.armed:
            log.warning("floor: no height known (no LOCAL_POSITION_NED, GLOBAL_POSITION_INT "
                        "or downward rangefinder): the floor cannot be told from a wall")
            self._height_source = None
        if known is None:
            set_height(None)
            return None
        set_height(*known[:3])
        return known[:3]

    def _publish(self, e, arrived_s: float) -> None:
        """One estimate, made of audio that arrived at ``arrived_s``, to the publisher."""
        now = self.clock()
        self.stats.updates += 1
        self.intake.check_usable(e.reason, now, self.vehicle.armed)
        before = self.stats.readings_sent
        self.publisher.publish(e, arrived_s, now, self.fault(now))
        if self.stats.readings_sent > before:
            self.stats.latencies_s.append(self.clock() - arrived_s)

    # ------------------------------------------------------------------ run
    def run(self, duration_s: float | None = None) -> int:
        """Loop until :meth:`stop`, the end of the audio, or ``duration_s``.

        Returns
        -------
        int
            0 (clean stop or end of audio).
        """
        start = self.clock()
        ident = self.config.identity
        log.info("running: audio %s Hz, link %s as %d/%d%s, %s method, %s",
                 getattr(self.audio, "sample_rate_hz", "?"), self.config.link.url,
                 self.vehicle.own_system_id, ident.component_id,
                 " (until an autopilot is heard)" if ident.follow_autopilot else "",
                 self.config.estimation.method, self.config.sensor)
        try:
            while not self._stop.is_set():
                if duration_s is not None and self.clock() - start >= duration_s:
                    break
                self.step()
        except EndOfAudio:
            log.info("end of the audio")
        return 0


class Recorder:
    """What :class:`Companion` tells a session recorder (all methods optional to
    override; the base class records nothing). Times are the companion's clock, s."""

    def on_audio(self, t_s: float, block: np.ndarray, duty: float | None,
                 temperature_c: float, rate_hint_m_s: float | None = None,
                 height: tuple[float, float, float] | None = None) -> None:
        """One block of audio, shape (n,) float32 in [-1, 1], as it arrived at ``t_s``,
        with the throttle duty (None: unknown), air temperature (°C), the distance
        rate hint (m/s, None: none; see ``DefaultEstimator.set_rate_hint``) and the
        height above the floor ``(height_m, std_m, rate_m_s)`` (None: none; see
        ``DefaultEstimator.set_height``) used for it."""

    def on_estimate(self, t_s: float, estimate) -> None:
        """One :class:`~companion.estimation.estimator.Estimate` of the estimator."""

    def on_sent(self, t_s: float, message) -> None:
        """One message (a :mod:`mavlink_bridge.messages` dataclass) handed to the link."""

    def on_hold(self, t_s: float, output) -> None:
        """One wall-hold update while engaged: a
        :class:`~companion.control.engage.HoldOutput` with its ``command``."""

    def on_reset(self, t_s: float) -> None:
        """The estimator was made afresh (after the audio was lost): a replay must
        start a new one at the same block."""

    def close(self) -> None:
        """The run is over: flush and close the files."""
