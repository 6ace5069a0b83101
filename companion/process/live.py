"""``companion calibrate --live``: record the free-field table on the vehicle.

The motors are driven with ``MAV_CMD_DO_MOTOR_TEST`` (percent throttle) at each
throttle in turn while the microphone records, away from any wall. It refuses to start
while the vehicle is armed, and the motors are stopped (a test at 0 %) on Ctrl-C (and
SIGTERM/SIGHUP), on any error and at the end. The audio of the settle time after each
command is discarded by the clock, so audio queued before the command (a pipe such as
``--audio stdin`` fills while the autopilot is awaited) never enters the table.

``param5`` (motor count) is 0: the simulated autopilot and PX4's actuator test read it
as "all motors". ArduCopter runs motor tests one motor at a time (a count N > 1 runs
motors in sequence), so on ArduCopter a live table records one motor, not the
vehicle: record a free-field hover instead (any recording of the vehicle in open air
at known throttle, then ``companion calibrate --recording DUTY=WAV``).
"""

from __future__ import annotations

import logging
import sys
import time

import numpy as np

from companion.errors import AudioError, CalibrationError, EndOfAudio, UserError

log = logging.getLogger(__name__)

HEARTBEAT_WAIT_S = 10.0
ACK_WAIT_S = 3.0
#: No audio for this long while recording is an error, s.
AUDIO_WAIT_S = 2.0
#: The longest motor test ArduCopter runs (MOTOR_TEST_TIMEOUT_SEC), s.
MOTOR_TEST_TIMEOUT_MAX_S = 600.0


class CalibrationInterrupted(UserError):
    """Ctrl-C (or SIGTERM/SIGHUP) during a live calibration: exit status 130."""

    exit_code = 130


#: More rows than this is a typo (a step of 0.001 ...), not a calibration plan.
MAX_ROWS = 200


def parse_duties(text: str) -> list[float]:
    """``"0.30:0.80:0.05"`` (start:stop:step, stop included) or ``"0.4,0.5"``.

    Returns the throttles in increasing order; raises a one-line :class:`UserError`
    for a malformed text, an empty range, a throttle outside (0, 1], a repeated
    throttle or more than :data:`MAX_ROWS` rows.
    """
    usage = f"--duties {text!r}: expected START:STOP:STEP or a list like 0.4,0.5,0.6"
    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if not (np.isfinite(start) and np.isfinite(stop) and np.isfinite(step)) or step <= 0:
                raise ValueError
            if start > stop:
                raise UserError(f"--duties {text!r}: START {start:g} is above STOP {stop:g}")
            n = int(np.floor((stop - start) / step + 0.5 + 1e-9)) + 1
            if n > MAX_ROWS:
                raise UserError(f"--duties {text!r}: {n} throttles; at most {MAX_ROWS} "
                                "(rows every 0.05 are enough)")
            duties = [float(v) for v in np.round(start + step * np.arange(n), 4)
                      if v <= stop + step * 1e-6]
        else:
            duties = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(usage) from None
    if not duties:
        raise UserError(usage)
    if any(not 0.0 < d <= 1.0 for d in duties):
        raise UserError(f"--duties {text!r}: throttles must be in (0, 1]")
    if len(set(duties)) != len(duties):
        raise UserError(f"--duties {text!r}: a throttle is given twice")
    if len(duties) > MAX_ROWS:
        raise UserError(f"--duties {text!r}: {len(duties)} throttles; at most {MAX_ROWS}")
    return sorted(duties)


class _Progress:
    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()

    def __call__(self, text: str, final: bool = False) -> None:
        if self.tty:
            self.stream.write("\r" + text.ljust(70) + ("\n" if final else ""))
            self.stream.flush()
        elif final:
            self.stream.write(text + "\n")


def _wait(link, predicate, timeout_s: float, clock):
    end = clock() + timeout_s
    while clock() < end:
        rx = link.recv(timeout_s=0.1)
        if rx is not None and predicate(rx):
            return rx
    return None


def _read(audio, n: int) -> np.ndarray:
    """A read that turns the audio's failures into one-line calibration errors."""
    try:
        return audio.read(n, timeout_s=0.5)
    except EndOfAudio:
        raise CalibrationError(f"the audio from {_source_name(audio)} ended during the "
                               "calibration") from None
    except AudioError as exc:
        raise CalibrationError(f"audio failed during the calibration: {exc}") from exc


def _source_name(audio) -> str:
    return getattr(audio, "name", None) or type(audio).__name__


def _drain(link) -> None:
    while link.recv(timeout_s=0) is not None:
        pass      # keep the inbound queue short


def record_free_field(link, audio, duties, seconds: float, *, settle_s: float = 2.0,
                      clock=time.monotonic, progress=None) -> dict[float, np.ndarray]:
    """Drive the motors through ``duties`` and record ``seconds`` of audio at each.

    At each throttle the audio of the first ``settle_s`` seconds after the autopilot
    accepted the motor test is discarded, measured on ``clock`` (and at least
    ``settle_s`` worth of samples): whatever the source had queued from before the
    command (the previous throttle, the motors at rest while waiting for the
    autopilot) goes with it, so a table row never holds another throttle's audio.
    The motors are stopped (a test at 0 %) when this returns or raises, Ctrl-C
    included.

    Raises
    ------
    UserError
        No autopilot heartbeat, the vehicle is armed, ``seconds`` longer than a motor
        test can last.
    CalibrationError
        The autopilot refused or did not answer a motor test; the audio failed, ended
        or stopped coming.

    Returns
    -------
    dict {duty: ndarray, shape (n,)}
    """
    from mavlink_bridge import messages as m

    progress = progress or _Progress()
    hb = _wait(link, lambda rx: isinstance(rx.message, m.Heartbeat)
               and rx.message.autopilot != m.MAV_AUTOPILOT_INVALID, HEARTBEAT_WAIT_S, clock)
    if hb is None:
        raise UserError(f"no autopilot heartbeat on the link within {HEARTBEAT_WAIT_S:g} s")
    if hb.message.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED:
        raise UserError("the vehicle is armed: disarm it before a live calibration")
    sysid, compid = hb.system_id, hb.component_id
    if hasattr(link, "set_source"):
        link.set_source(sysid, 191)

    def motor_test(throttle_pct: float, timeout_s: float):
        link.send(m.CommandLong(target_system=sysid, target_component=compid,
                                command=m.MAV_CMD_DO_MOTOR_TEST,
                                params=(1.0, float(m.MOTOR_TEST_THROTTLE_PERCENT), throttle_pct,
                                        timeout_s, 0.0, 0.0, 0.0)))
        return _wait(link, lambda rx: isinstance(rx.message, m.CommandAck)
                     and rx.message.command == m.MAV_CMD_DO_MOTOR_TEST, ACK_WAIT_S, clock)

    if settle_s + seconds + ACK_WAIT_S > MOTOR_TEST_TIMEOUT_MAX_S:
        raise UserError(f"{seconds:g} s per throttle is too long: autopilots end a motor "
                        f"test after {MOTOR_TEST_TIMEOUT_MAX_S:g} s at most")
    rate = audio.sample_rate_hz
    recordings = {}
    try:
        for i, duty in enumerate(duties, start=1):
            ack = motor_test(100.0 * duty, settle_s + seconds + ACK_WAIT_S)
            if ack is None:
                raise CalibrationError(f"no answer to the motor test at {duty:g}")
            if ack.message.result != m.MAV_RESULT_ACCEPTED:
                raise CalibrationError(f"the autopilot refused the motor test at {duty:g} "
                                       f"(MAV_RESULT {ack.message.result})")
            label = f"throttle {duty:.2f} ({i}/{len(duties)})"
            # Settle: discard what the source holds from before the command (a queue or
            # pipe full of audio of the previous throttle, or of the motors at rest while
            # we waited for the autopilot), then the spin-up itself. Counted on the clock,
            # not in samples: a backlog arrives faster than real time and would end a
            # sample-counted settle before the motors ever turned.
            started_s = clock()
            discarded = 0
            last_audio_s = started_s
            while clock() - started_s < settle_s or discarded < settle_s * rate:
                block = _read(audio, 4096)
                now = clock()
                if block.size:
                    discarded += block.size
                    last_audio_s = now
                elif now - last_audio_s > AUDIO_WAIT_S:
                    raise CalibrationError(f"no audio from {_source_name(audio)} for "
                                           f"{AUDIO_WAIT_S:g} s")
                progress(f"{label}: settling")
                _drain(link)
            chunks, got, n_total = [], 0, int(round(seconds * rate))
            while got < n_total:
                block = _read(audio, min(4096, n_total - got))
                if block.size == 0:
                    if clock() - last_audio_s > AUDIO_WAIT_S:
                        raise CalibrationError(f"no audio from {_source_name(audio)} for "
                                               f"{AUDIO_WAIT_S:g} s")
                    continue
                last_audio_s = clock()
                chunks.append(block)
                got += block.size
                progress(f"{label}: recording {got / rate:4.1f}/{seconds:g} s")
                _drain(link)
            recordings[duty] = np.concatenate(chunks)
            progress(f"{label}: recorded {seconds:g} s", final=True)
    finally:
        _stop_motors(motor_test)
    return recordings


def _stop_motors(motor_test) -> None:
    """A motor test at 0 % (twice if unanswered); says so when it is not confirmed.
    Never raises: the stop must not hide the error that led here."""
    from mavlink_bridge import messages as m

    problem = "no answer"
    for _ in range(2):
        try:
            ack = motor_test(0.0, 0.5)
        except Exception as exc:  # noqa: BLE001 - a broken link, reported below
            problem = " ".join(str(exc).split()) or type(exc).__name__
            continue
        if ack is not None and ack.message.result == m.MAV_RESULT_ACCEPTED:
            return
        if ack is not None:
            problem = f"MAV_RESULT {ack.message.result}"
            break
    log.error("the autopilot did not confirm the motor stop (%s): make sure the motors "
              "have stopped", problem)
