"""``companion calibrate --live``: record the free-field table on the vehicle.

The motors are driven with ``MAV_CMD_DO_MOTOR_TEST`` (percent throttle) at each
throttle in turn while the microphone records, away from any wall. It refuses to start
while the vehicle is armed, and the motors are stopped (a test at 0 %) on Ctrl-C, on
any error and at the end.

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

from companion.errors import CalibrationError, UserError

log = logging.getLogger(__name__)

HEARTBEAT_WAIT_S = 10.0
ACK_WAIT_S = 3.0


def parse_duties(text: str) -> list[float]:
    """``"0.30:0.80:0.05"`` (start:stop:step, stop included) or ``"0.4,0.5"``."""
    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if step <= 0:
                raise ValueError
            duties = list(np.round(np.arange(start, stop + step / 2, step), 4))
        else:
            duties = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--duties {text!r}: expected START:STOP:STEP or a list like "
                        "0.4,0.5,0.6") from None
    if not duties or any(not 0.0 < d <= 1.0 for d in duties):
        raise UserError(f"--duties {text!r}: throttles must be in (0, 1]")
    return duties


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


def record_free_field(link, audio, duties, seconds: float, *, settle_s: float = 2.0,
                      clock=time.monotonic, progress=None) -> dict[float, np.ndarray]:
    """Drive the motors through ``duties`` and record ``seconds`` of audio at each.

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

    recordings = {}
    try:
        for i, duty in enumerate(duties, start=1):
            ack = motor_test(100.0 * duty, settle_s + seconds + 2.0)
            if ack is None:
                raise CalibrationError(f"no answer to the motor test at {duty:g}")
            if ack.message.result != m.MAV_RESULT_ACCEPTED:
                raise CalibrationError(f"the autopilot refused the motor test at {duty:g} "
                                       f"(MAV_RESULT {ack.message.result})")
            chunks, n_settle = [], int(settle_s * audio.sample_rate_hz)
            n_total = n_settle + int(seconds * audio.sample_rate_hz)
            got = 0
            while got < n_total:
                block = audio.read(min(4096, n_total - got), timeout_s=1.0)
                if block.size == 0:
                    raise CalibrationError("no audio from the microphone")
                chunks.append(block)
                got += block.size
                done_s = max(0.0, (got - n_settle) / audio.sample_rate_hz)
                progress(f"throttle {duty:.2f} ({i}/{len(duties)}): "
                         + ("settling" if got < n_settle else f"recording {done_s:4.1f}/{seconds:g} s"))
                while link.recv(timeout_s=0) is not None:
                    pass      # keep the inbound queue short
            recordings[duty] = np.concatenate(chunks)[n_settle:n_total]
            progress(f"throttle {duty:.2f} ({i}/{len(duties)}): recorded {seconds:g} s", final=True)
    finally:
        try:
            motor_test(0.0, 0.5)          # stop the motors whatever happened
        except Exception as exc:  # noqa: BLE001 - the stop must not hide the first error
            log.error("could not stop the motors: %s", exc)
    return recordings
