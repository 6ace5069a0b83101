"""The companion loop: audio source -> estimator -> policy -> MAVLink link.

:class:`Companion` is a library object: give it any :class:`~companion.audio.AudioSource`
(microphone, WAV, stdin, a capture driver of your own) and any
:class:`~mavlink_bridge.link.Link`, and call :meth:`Companion.run`. The clock is
injected (``clock`` returns seconds, monotonic), so tests can drive it.

One thread runs the loop: it reads one block of audio (at most 1024 frames), drains
the link's inbound queue, feeds the estimator and sends what the policy
(:mod:`companion.policy`) says. The link's own I/O thread owns the pymavlink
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

from companion.config import CompanionConfig
from companion.errors import AudioError, AudioLostError, CompanionError, EndOfAudio
from companion.estimator import make_estimator
from companion.policy import SensorState, classify, reading_for
from companion.table import FreeFieldTable
from companion.vehicle import VehicleState

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
#: No audio frames for this long: the source has stalled.
AUDIO_STALL_S = 1.0
#: How often a lost audio source is reopened, s.
AUDIO_RETRY_S = 1.0
#: Audio overflows are reported at most this often, s.
OVERFLOW_REPORT_S = 5.0


@dataclass
class CompanionStats:
    """Counters of a run (for logs, tests and the benchmark)."""

    updates: int = 0
    readings_sent: int = 0
    keepalives_sent: int = 0
    silent_updates: int = 0
    heartbeats_sent: int = 0
    statustexts_sent: int = 0
    audio_frames: int = 0
    audio_losses: int = 0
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
    """

    def __init__(self, config: CompanionConfig, table: FreeFieldTable, audio, link, *,
                 clock=time.monotonic, reopen_audio=None, recorder=None):
        self.config = config
        self.table = table
        self.audio = audio
        self.link = link
        self.clock = clock
        self.reopen_audio = reopen_audio
        self.recorder = recorder
        table.check_audio(audio.sample_rate_hz)
        self._temperature_c = config.temperature.temperature_c
        settings = replace(config.estimation.settings, temperature_c=self._temperature_c)
        self.estimator = make_estimator(config.estimation.method, table, settings)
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
        self._throttle_announced: str | None = None
        #: ``vehicle.armed_at_s`` of the arming the last confident estimate came in.
        self._measured_armed_at: float | None = None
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
        if self.vehicle.system_id is not None:
            self._send(m.StatusText(severity=severity, text=f"ACW: {text}"[:50]))
            self.stats.statustexts_sent += 1

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe)."""
        self._stop.set()

    # ------------------------------------------------------------------ health
    def fault(self, now_s: float) -> str | None:
        """What keeps the sensor from measuring, or None."""
        return self._audio_fault or self._throttle_fault(now_s)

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
        from mavlink_bridge import messages as m

        if now_s < self._next_heartbeat_s or self.vehicle.system_id is None:
            return
        self._next_heartbeat_s = now_s + HEARTBEAT_PERIOD_S
        status = m.MAV_STATE_CRITICAL if self.fault(now_s) else m.MAV_STATE_ACTIVE
        self._send(m.Heartbeat(type=m.MAV_TYPE_ONBOARD_CONTROLLER,
                               autopilot=m.MAV_AUTOPILOT_INVALID, base_mode=0, custom_mode=0,
                               system_status=status))
        self.stats.heartbeats_sent += 1

    # ------------------------------------------------------------------ inbound
    def _drain_link(self, now_s: float) -> None:
        from mavlink_bridge import messages as m

        while True:
            rx = self.link.recv(timeout_s=0)
            if rx is None:
                break
            for event in self.vehicle.on_message(rx, now_s):
                self._on_event(event)
            if isinstance(rx.message, m.CommandAck) and rx.message.result != m.MAV_RESULT_ACCEPTED \
                    and rx.message.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                log.warning("the autopilot refused a message interval (result %d)",
                            rx.message.result)
        for event in self.vehicle.tick(now_s):
            self._on_event(event)
        self._request_streams(now_s)
        temperature = self.vehicle.temperature_c(now_s)
        if abs(temperature - self._temperature_c) >= 0.5:
            self._temperature_c = temperature
            self.estimator.set_temperature_c(temperature)
            log.info("air temperature %.1f °C", temperature)

    def _on_event(self, event) -> None:
        if event.kind == "autopilot found":
            self._set_source_identity()
            self.status_text(f"started, listening for walls ({self.config.estimation.method})")
        elif event.kind in ("autopilot lost",):
            log.warning("autopilot lost: %s", event.detail)
        else:
            self.status_text(f"{event.kind} {event.detail}".strip())

    def _set_source_identity(self) -> None:
        set_source = getattr(self.link, "set_source", None)
        if set_source is not None and self.vehicle.system_id is not None:
            set_source(self.vehicle.system_id, self.config.identity.component_id)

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
                if self.clock is time.monotonic:   # real time: do not spin while waiting
                    time.sleep(0.05)
                return np.zeros(0, dtype=np.float32)
        try:
            block = self.audio.read(self.estimator.hop, timeout_s=0.1)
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

    def _lose_audio(self, why: str) -> None:
        self._audio_fault = why
        self.status_text(why, _warning())
        if self._state is SensorState.MEASURING:
            # No update is published while the audio is gone: say it now, not at recovery.
            self.status_text("estimate lost", _warning())
            self._state = SensorState.FAULT
        try:
            self.audio.close()
        except Exception:   # noqa: BLE001 - the device is gone already
            pass
        self.audio = None if self.reopen_audio is not None else self.audio
        # What the estimator holds came before the gap: start its window afresh.
        settings = replace(self.config.estimation.settings, temperature_c=self._temperature_c)
        self.estimator = make_estimator(self.config.estimation.method, self.table, settings)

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
            return
        self.stats.audio_frames += block.size
        duty = self.vehicle.duty(arrived_s)
        if self.recorder is not None:
            self.recorder.on_audio(arrived_s, block, duty, self._temperature_c)
        estimates = self.estimator.process(block, np.nan if duty is None else duty)
        for e in estimates:
            if self.recorder is not None:
                self.recorder.on_estimate(arrived_s, e)
            self._publish(e, arrived_s)

    def _publish(self, e, arrived_s: float) -> None:
        from mavlink_bridge import messages as m

        now = self.clock()
        self.stats.updates += 1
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
        reading = reading_for(state, distance_m=e.distance_m, std_m=e.std_m, quality=e.quality,
                              config=self.config.sensor)
        if reading is None:
            self.stats.silent_updates += 1
            return
        s = self.config.sensor
        self._send(m.DistanceSensor(
            time_boot_ms=self.time_boot_ms(), min_distance_cm=reading.min_distance_cm,
            max_distance_cm=reading.max_distance_cm,
            current_distance_cm=reading.current_distance_cm, type=s.type, id=s.id,
            orientation=s.orientation, covariance_cm2=reading.covariance_cm2,
            horizontal_fov_rad=math.radians(s.horizontal_fov_deg),
            vertical_fov_rad=math.radians(s.vertical_fov_deg),
            signal_quality=reading.signal_quality))
        if reading.keepalive:
            self.stats.keepalives_sent += 1
        else:
            self.stats.readings_sent += 1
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
        log.info("running: audio %s Hz, link %s, %s method, %s",
                 getattr(self.audio, "sample_rate_hz", "?"), self.config.link.url,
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
                 temperature_c: float) -> None:
        """One block of audio, shape (n,) float32 in [-1, 1], as it arrived at ``t_s``,
        with the throttle duty (None: unknown) and air temperature (°C) used for it."""

    def on_estimate(self, t_s: float, estimate) -> None:
        """One :class:`~companion.estimator.Estimate` of the estimator."""

    def on_sent(self, t_s: float, message) -> None:
        """One message (a :mod:`mavlink_bridge.messages` dataclass) handed to the link."""

    def close(self) -> None:
        """The run is over: flush and close the files."""


def _warning() -> int:
    from mavlink_bridge import messages as m
    return m.MAV_SEVERITY_WARNING
