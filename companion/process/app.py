"""The companion loop: audio source -> estimator -> policy -> MAVLink link.

:class:`Companion` is a library object: give it any :class:`~companion.process.audio.AudioSource`
(microphone, WAV, stdin, a capture driver of your own) and any
:class:`~mavlink_bridge.link.Link`, and call :meth:`Companion.run`. The clock is
injected (``clock`` returns seconds, monotonic), so tests can drive it.

One thread runs the loop: it reads one block of audio (at most 1024 frames), drains
the link's inbound queue, feeds the estimator and sends what the policy
(:mod:`companion.process.policy`) says. The link's own I/O thread owns the pymavlink
connection; ``send`` only queues.
"""

from __future__ import annotations

import logging
from collections import deque
import math
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from companion.process.component import ComponentServices
from companion.process.config import CompanionConfig, merge
from companion.control.engage import MAV_CMD_USER_1, WallHoldSupervisor
from companion.errors import AudioError, AudioLostError, CompanionError, EndOfAudio
from companion.estimation.estimator import make_estimator
from companion.process.params import ParameterServer
from companion.process.policy import SensorState, classify, floor_reading_for, reading_for
from companion.estimation.table import FreeFieldTable
from companion.process.vehicle import VehicleState
from companion.control.wallhold import Measurement

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
#: No audio frames for this long: the source has stalled.
AUDIO_STALL_S = 1.0
#: Longest wait for an audio block in one step (real seconds).
AUDIO_WAIT_S = 0.1
#: How often a lost audio source is reopened, s.
AUDIO_RETRY_S = 1.0
#: Audio overflows are reported at most this often, s.
OVERFLOW_REPORT_S = 5.0
#: Estimator reasons meaning the samples themselves cannot be measured (a muted or dead
#: microphone, a gain far too high, a broken driver): a fault, not "no wall".
UNUSABLE_AUDIO_REASONS = ("digital silence", "audio clipped", "audio not finite")
#: That fault is said at most this often (a bang now and then must not flood a serial
#: link with STATUSTEXTs), s.
UNUSABLE_REPORT_S = 5.0
#: SET_POSITION_TARGET_LOCAL_NED type mask: use vx, vy, vz and yaw rate (0: hold the
#: heading); ignore position, acceleration and yaw. A mask that also ignores the yaw rate
#: (0x0DC7) lets ArduCopter's WP_YAW_BEHAVIOR turn the nose into the direction of
#: travel, and body-frame setpoints turn with it (measured on ArduCopter 4.7 SITL).
VELOCITY_TYPE_MASK = 0x05C7


@dataclass
class CompanionStats:
    """Counters of a run (for logs, tests and the benchmark)."""

    updates: int = 0
    readings_sent: int = 0
    floor_readings_sent: int = 0
    keepalives_sent: int = 0
    silent_updates: int = 0
    heartbeats_sent: int = 0
    statustexts_sent: int = 0
    audio_frames: int = 0
    audio_losses: int = 0
    setpoints_sent: int = 0
    commands_answered: int = 0
    params_set: int = 0
    latencies_s: deque = field(default_factory=lambda: deque(maxlen=10_000))
    states: dict = field(default_factory=dict)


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
        self.audio = audio
        self.link = link
        self.clock = clock
        self.reopen_audio = reopen_audio
        self.recorder = recorder
        self.config_path = config_path
        table.check_audio(audio.sample_rate_hz)
        self._temperature_c = config.temperature.temperature_c
        self.estimator = self._new_estimator()
        self.vehicle = VehicleState(config)
        self.stats = CompanionStats()
        self._boot_s = clock()
        self._last_boot_ms = -1
        self._next_heartbeat_s = self._boot_s
        self._audio_fault: str | None = None
        self._last_audio_s = self._boot_s
        self._next_reopen_s = 0.0
        self._state: SensorState | None = None
        self._had_estimate = False
        self._overflows = 0
        self._next_overflow_report_s = 0.0
        self._unusable: str | None = None
        self._unusable_said = False
        #: The unusable-audio fault said last, and when it may be said again.
        self._unusable_report: tuple[str, float] = ("", 0.0)
        self._throttle_announced: str | None = None
        #: ``vehicle.armed_at_s`` of the arming the last confident estimate came in.
        self._measured_armed_at: float | None = None
        self.hold = WallHoldSupervisor(config)
        #: The latest confident estimate, for wall-hold.
        self._measurement: Measurement | None = None
        #: The MAVLink parameter server (answered from start-up, before any autopilot).
        self.params = ParameterServer(config, system_id=self.vehicle.own_system_id,
                                      component_id=config.identity.component_id)
        #: The latest DISTANCE_SENSOR sent (for MAV_CMD_REQUEST_MESSAGE).
        self._last_reading = None
        #: Where the height comes from (``VehicleState.height_above_floor``'s source), as
        #: last logged; "" before anything was logged.
        self._height_source: str | None = ""
        self.services = ComponentServices(config.identity.component_id, self.params,
                                          heartbeat=self._heartbeat_message,
                                          last_reading=lambda: self._last_reading)
        sec = config.security
        #: Signing configured: commands and parameter writes must come signed.
        self._signing = bool(sec.signing_passphrase or sec.signing_key_hex)
        self._stop = threading.Event()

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

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe)."""
        self._stop.set()

    # ------------------------------------------------------------------ health
    def fault(self, now_s: float) -> str | None:
        """What keeps the sensor from measuring, or None."""
        return self._audio_fault or self._unusable or self._throttle_fault(now_s)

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
            self.status_text(f"{fault}: no readings", _warning())
        elif self.vehicle.armed and self.vehicle.duty(now_s) is not None:
            self.status_text("throttle back")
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

        status = m.MAV_STATE_CRITICAL if self.fault(self.clock()) else m.MAV_STATE_ACTIVE
        return m.Heartbeat(type=m.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=m.MAV_AUTOPILOT_INVALID,
                           base_mode=0, custom_mode=0, system_status=status)

    # ------------------------------------------------------------------ inbound
    def _drain_link(self, now_s: float) -> None:
        from mavlink_bridge import messages as m

        while True:
            rx = self.link.recv(timeout_s=0)
            if rx is None:
                break
            for event in self.vehicle.on_message(rx, now_s):
                self._on_event(event)
            if isinstance(rx.message, (m.CommandLong, m.CommandInt)):
                self._on_command(rx, now_s)
            elif isinstance(rx.message, (m.ParamRequestList, m.ParamRequestRead, m.ParamSet)):
                self._on_param(rx)
            elif isinstance(rx.message, m.FileTransferProtocol):
                for reply in self.services.file_transfer(rx, self.vehicle.own_system_id):
                    self._send(reply)
            if isinstance(rx.message, m.CommandAck) and rx.message.result != m.MAV_RESULT_ACCEPTED \
                    and rx.message.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                log.warning("the autopilot refused a message interval (result %d)",
                            rx.message.result)
        for event in self.vehicle.tick(now_s):
            self._on_event(event)
        self.vehicle.want_motion = self.hold.wants_motion
        self._request_streams(now_s)
        temperature = self.vehicle.temperature_c(now_s)
        if abs(temperature - self._temperature_c) >= 0.5:
            self._temperature_c = temperature
            self.estimator.set_temperature_c(temperature)
            log.info("air temperature %.1f °C", temperature)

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

    # ------------------------------------------------------------------ commands, params
    def _for_us(self, target_system: int, target_component: int) -> bool:
        return (target_system in (0, self.vehicle.own_system_id)
                and target_component in (0, self.config.identity.component_id))

    def _on_command(self, rx, now_s: float) -> None:
        """``COMMAND_LONG`` or ``COMMAND_INT``: wall-hold's own command here, every other
        one addressed to us by :class:`~companion.process.component.ComponentServices`."""
        from mavlink_bridge import messages as m

        cmd = rx.message
        if not self._for_us(cmd.target_system, cmd.target_component):
            return
        if cmd.command != MAV_CMD_USER_1:
            answer = self.services.command(rx, self.vehicle.own_system_id)
            for message in answer.messages:
                self._send(message)
            if answer.messages:
                self.stats.commands_answered += 1
                log.log(logging.INFO if answer.handled else logging.DEBUG,
                        "command %d from %d/%d: result %d", cmd.command, rx.system_id,
                        rx.component_id, answer.messages[0].result)
            return
        params = cmd.all_params if isinstance(cmd, m.CommandInt) else cmd.params
        refusal = self._refuse_sender(rx, "MAV_CMD_USER_1")
        if refusal is not None:
            self._send(m.CommandAck(command=cmd.command, result=m.MAV_RESULT_DENIED,
                                    target_system=rx.system_id, target_component=rx.component_id))
            self.status_text(refusal, _warning())
            return
        fresh = self._measurement is not None and \
            now_s - self._measurement.t_s <= self.config.wallhold.lost_timeout_s
        reply = self.hold.on_user_command(params, now_s, self.vehicle, fresh)
        self._send(m.CommandAck(command=cmd.command, result=reply.result,
                                target_system=rx.system_id, target_component=rx.component_id))
        self.stats.commands_answered += 1
        log.info("MAV_CMD_USER_1 %s from %d/%d: result %d", params[:2], rx.system_id,
                 rx.component_id, reply.result)
        self.status_text(reply.text, _warning() if reply.warning else None)
        if reply.result == m.MAV_RESULT_ACCEPTED:
            # The set distance is a parameter too: tell the ground stations.
            distance = self.hold.controller.distance_m
            if abs(distance - self.config.wallhold.distance_m) > 1e-6:
                self._apply_config(merge(self.config, {"wallhold": {"distance_m": distance}}),
                                   announce=True)

    def _refuse_sender(self, rx, what: str) -> str | None:
        """Why a command or parameter write from ``rx``'s sender is refused, or None.

        Allowed: the autopilot of our vehicle and the ground stations of
        ``security.gcs_system_ids``; with signing configured, only signed frames (a
        frame with a wrong signature never gets here: the link drops it).
        """
        sec = self.config.security
        autopilot = (rx.system_id == self.vehicle.system_id
                     and rx.component_id == self.vehicle.component_id)
        if not autopilot and rx.system_id not in sec.gcs_system_ids:
            log.warning("%s from system %d component %d refused: not an allowed ground "
                        "station (security.gcs_system_ids %s)", what, rx.system_id,
                        rx.component_id, list(sec.gcs_system_ids))
            # "sysid", not "system": the reason must fit one STATUSTEXT with "ACW: ".
            return f"{what} refused: sysid {rx.system_id} not allowed"
        if self._signing and not rx.signed:
            log.warning("%s from system %d component %d refused: not signed", what,
                        rx.system_id, rx.component_id)
            return f"{what} refused: not signed"
        return None

    def _on_param(self, rx) -> None:
        from mavlink_bridge import messages as m

        msg = rx.message
        if isinstance(msg, m.ParamSet) and self._for_us(msg.target_system, msg.target_component):
            refusal = self._refuse_sender(rx, f"PARAM_SET {msg.param_id}")
            if refusal is not None:
                # As for a refused value: the unchanged value, so the GCS sees it did not take.
                try:
                    self._send(self.params.value_message(msg.param_id))
                except KeyError:
                    pass
                # The parameter's name says it is a write: "PARAM_SET " would push the
                # reason past the 50 characters of a STATUSTEXT.
                self.status_text(refusal.removeprefix("PARAM_SET ")[:45], _warning())
                return
        result = self.params.handle(msg)
        for reply in result.replies:
            self._send(reply)
        if result.error:
            log.warning("%s", result.error)
            if result.status is not None:
                # With the "ACW: " every other STATUSTEXT of the companion has.
                self._send(replace(result.status, text=f"ACW: {result.status.text}"[:50]))
                self.stats.statustexts_sent += 1
        if result.config is not None:
            self.stats.params_set += 1
            self._apply_config(result.config)
            log.info("parameter set by %d/%d: %s", rx.system_id, rx.component_id, result.changed)
            self._persist(result.changed)

    def _apply_config(self, config: CompanionConfig, announce: bool = False) -> None:
        self.config = config
        self.vehicle.config = config
        self.hold.set_config(config)
        for value in self.params.set_config(config):
            if announce:
                self._send(value)

    def _persist(self, changed: dict) -> None:
        if self.config_path is None:
            log.info("parameter not saved: no configuration file (--config)")
            return
        from companion.process.params import persist
        try:
            persist(self.config_path, changed)
        except CompanionError as exc:
            log.error("parameter not saved: %s", exc)
            self.status_text("parameter not saved to the config file", _warning())

    # ------------------------------------------------------------------ wall-hold
    def _wall_hold(self, now_s: float) -> None:
        from mavlink_bridge import messages as m

        out = self.hold.step(now_s, self.vehicle, self._measurement, self.fault(now_s))
        for text, warning in out.texts:
            self.status_text(text, _warning() if warning else None)
        if out.setpoint is None or self.vehicle.system_id is None:
            return
        sp = out.setpoint
        self._send(m.SetPositionTargetLocalNed(
            time_boot_ms=self.time_boot_ms(), target_system=self.vehicle.system_id,
            target_component=self.vehicle.component_id or 0,
            coordinate_frame=m.MAV_FRAME_BODY_NED, type_mask=VELOCITY_TYPE_MASK,
            vx_m_s=sp.vx_m_s, vy_m_s=sp.vy_m_s, vz_m_s=sp.vz_m_s, yaw_rate_rad_s=0.0))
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
    def _read_audio(self, now_s: float) -> np.ndarray:
        if self.audio is None:
            if self.reopen_audio is not None and now_s >= self._next_reopen_s:
                self._next_reopen_s = now_s + AUDIO_RETRY_S
                try:
                    self.audio = self.reopen_audio()
                    self.table.check_audio(self.audio.sample_rate_hz)
                    # "audio back" only once samples flow again (a device can open
                    # and still deliver nothing).
                    self._audio_fault = "audio reopened, waiting for samples"
                    self._last_audio_s = now_s
                except AudioError as exc:
                    log.debug("audio still unavailable: %s", exc)
                    self.audio = None
            if self.audio is None:
                if getattr(self.clock, "real_time", self.clock is time.monotonic):
                    # Not a test's simulated clock: do not spin while waiting.
                    time.sleep(0.05)
                return np.zeros(0, dtype=np.float32)
        try:
            block = self.audio.read(self.estimator.hop, timeout_s=self._audio_wait_s(now_s))
        except EndOfAudio:
            raise
        except AudioLostError as exc:
            self.stats.audio_losses += 1
            if self.reopen_audio is None:
                # stdin, a file: nothing will bring it back.
                raise AudioError(f"audio source failed: {exc}") from exc
            self._lose_audio(f"audio lost ({exc})")
            return np.zeros(0, dtype=np.float32)
        if block.size:
            self._last_audio_s = now_s
            if self._audio_fault is not None:
                self._audio_fault = None
                self.status_text("audio back")
        elif now_s - self._last_audio_s > AUDIO_STALL_S and self._audio_fault is None:
            self._audio_fault = "audio stalled"
            self.status_text("audio stalled: no samples", _warning())
        self._report_overflows(now_s)
        return block

    def _audio_wait_s(self, now_s: float) -> float:
        """How long to wait for audio (real seconds): AUDIO_WAIT_S, or less when a
        wall-hold setpoint falls due sooner (a late or bursty audio source must not
        thin out the setpoints: ArduCopter SITL got 14 instead of 20 Hz)."""
        due = self.hold.next_setpoint_s(now_s, self.vehicle)
        if due is None:
            return AUDIO_WAIT_S
        scale = getattr(self.clock, "scale", 1.0)
        return min(max((due - now_s) / scale, 0.0), AUDIO_WAIT_S)

    def _report_overflows(self, now_s: float) -> None:
        """One STATUSTEXT per ``OVERFLOW_REPORT_S`` at most, with the count since the
        last one: a device that overruns all the time must not flood a serial link."""
        status = getattr(self.audio, "status", None)
        overflows = getattr(status, "overflows", 0) if status is not None else 0
        if overflows > self._overflows and now_s >= self._next_overflow_report_s:
            self.status_text(f"audio overflow: {overflows - self._overflows} block(s) lost",
                             _warning())
            self._overflows = overflows
            self._next_overflow_report_s = now_s + OVERFLOW_REPORT_S

    def _check_usable(self, reason: str | None, now_s: float) -> None:
        """Digital silence, clipping or NaN in the newest segment (the estimator's
        ``reason``) while armed: a fault (heartbeat CRITICAL) until the estimator's window
        holds usable audio again, which is as soon as it could measure again. The same
        fault is said at most every ``UNUSABLE_REPORT_S``, and "audio usable again" when
        a said one ends."""
        if not self.vehicle.armed:
            # The propellers are still: nothing to measure, and a quiet microphone is
            # no fault (some gate their output to digital zeros; ``--audio null``).
            self._unusable = None
            return
        if reason is not None and reason.startswith(UNUSABLE_AUDIO_REASONS):
            if self._unusable is None:
                self._unusable = reason.split(" (")[0]
                last, again_s = self._unusable_report
                self._unusable_said = self._unusable != last or now_s >= again_s
                if self._unusable_said:
                    self._unusable_report = (self._unusable, now_s + UNUSABLE_REPORT_S)
                    self.status_text(f"{self._unusable}: no readings", _warning())
                self._estimate_lost_now()
        elif self._unusable is not None and reason != "filling window":
            self._unusable = None
            if self._unusable_said:
                self.status_text("audio usable again")

    def _new_estimator(self):
        settings = replace(self.config.estimation.settings, temperature_c=self._temperature_c)
        return make_estimator(self.config.estimation.method, self.table, settings)

    def _estimate_lost_now(self) -> None:
        """A fault while measuring: "estimate lost" at once (the sensor state is FAULT)."""
        if self._state is SensorState.MEASURING:
            self.status_text("estimate lost", _warning())
            self._state = SensorState.FAULT

    def _lose_audio(self, why: str) -> None:
        self._audio_fault = why
        self.status_text(why, _warning())
        # No update is published while the audio is gone: say it now, not at recovery.
        self._estimate_lost_now()
        try:
            self.audio.close()
        except Exception:   # noqa: BLE001 - the device is gone already
            pass
        self.audio = None if self.reopen_audio is not None else self.audio
        # What the estimator holds came before the gap: start its window afresh.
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
        block = self._read_audio(now)
        arrived_s = self.clock()
        if block.size == 0:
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
        self._wall_hold(self.clock())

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
        from mavlink_bridge import messages as m

        now = self.clock()
        self.stats.updates += 1
        self._check_usable(e.reason, now)
        fault = self.fault(now)
        ready = e.reason not in ("filling window",) and not (e.reason or "").startswith("throttle")
        armed_at = self.vehicle.armed_at_s
        state = classify(autopilot_known=self.vehicle.autopilot_known(now),
                         armed=self.vehicle.armed, since_armed_s=self.vehicle.since_armed_s(now),
                         fault=fault, estimate_distance_m=e.distance_m, estimate_ready=ready,
                         config=self.config.sensor,
                         measured_since_armed=armed_at is not None
                         and self._measured_armed_at == armed_at)
        self.stats.states[state.value] = self.stats.states.get(state.value, 0) + 1
        if state is not self._state:
            log.info("sensor: %s%s", state.value, f" ({e.reason})" if e.reason else "")
            if self._state is SensorState.MEASURING and state is SensorState.NO_ESTIMATE:
                self.status_text("estimate lost", _warning())
            elif state is SensorState.MEASURING and self._had_estimate:
                self.status_text(f"estimate back: {e.distance_m:.2f} m")
            elif state is SensorState.MEASURING:
                self.status_text(f"wall at {e.distance_m:.2f} m")
            self._state = state
        if state is SensorState.MEASURING:
            self._had_estimate = True
            self._measured_armed_at = armed_at
            self._measurement = Measurement(t_s=arrived_s, distance_m=e.distance_m,
                                            rate_m_s=e.velocity_m_s)
            if self.config.logging.named_values:
                self._send(m.NamedValueFloat(time_boot_ms=self.time_boot_ms(), name="ACW_DIST",
                                             value=float(e.distance_m)))
        floor_m = e.floor_m
        if (self.config.logging.named_values and floor_m is not None
                and state in (SensorState.MEASURING, SensorState.NO_ESTIMATE)):
            self._send(m.NamedValueFloat(time_boot_ms=self.time_boot_ms(), name="ACW_FLOOR",
                                         value=float(floor_m)))
        if self.config.sensor.report_floor:
            self._publish_floor(e, state)
        reading = reading_for(state, distance_m=e.distance_m, std_m=e.std_m, quality=e.quality,
                              config=self.config.sensor)
        if reading is None:
            self.stats.silent_updates += 1
            return
        s = self.config.sensor
        self._last_reading = m.DistanceSensor(
            time_boot_ms=self.time_boot_ms(), min_distance_cm=reading.min_distance_cm,
            max_distance_cm=reading.max_distance_cm,
            current_distance_cm=reading.current_distance_cm, type=s.type, id=s.id,
            orientation=s.orientation, covariance_cm2=reading.covariance_cm2,
            horizontal_fov_rad=math.radians(s.horizontal_fov_deg),
            vertical_fov_rad=math.radians(s.vertical_fov_deg),
            signal_quality=reading.signal_quality)
        self._send(self._last_reading)
        if reading.keepalive:
            self.stats.keepalives_sent += 1
        else:
            self.stats.readings_sent += 1
            self.stats.latencies_s.append(self.clock() - arrived_s)

    def _publish_floor(self, e, state: SensorState) -> None:
        """The floor as a downward DISTANCE_SENSOR (``sensor.report_floor``)."""
        from mavlink_bridge import messages as m

        reading = floor_reading_for(state, floor_m=e.floor_m, std_m=e.floor_std_m,
                                    quality=e.floor_quality,
                                    config=self.config.sensor)
        if reading is None:
            return
        s = self.config.sensor
        self._send(m.DistanceSensor(
            time_boot_ms=self.time_boot_ms(), min_distance_cm=reading.min_distance_cm,
            max_distance_cm=reading.max_distance_cm,
            current_distance_cm=reading.current_distance_cm, type=s.type, id=s.id + 1,
            orientation=m.MAV_SENSOR_ROTATION_PITCH_270, covariance_cm2=reading.covariance_cm2,
            horizontal_fov_rad=math.radians(s.horizontal_fov_deg),
            vertical_fov_rad=math.radians(s.vertical_fov_deg),
            signal_quality=reading.signal_quality))
        if not reading.keepalive:
            self.stats.floor_readings_sent += 1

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

    def on_reset(self, t_s: float) -> None:
        """The estimator was made afresh (after the audio was lost): a replay must
        start a new one at the same block."""

    def close(self) -> None:
        """The run is over: flush and close the files."""


def _warning() -> int:
    from mavlink_bridge import messages as m
    return m.MAV_SEVERITY_WARNING
