"""The simulated autopilot as a separate process (``python -m sim``) over real MAVLink 2.

Each test starts ``python -m sim`` on 127.0.0.1 (its link is ``udpout`` to the test's
``udpin`` link on an ephemeral port, or ``tcpin``), talks to it like a companion or a
ground station would and checks the decoded fields. Processes are always terminated
(and killed if needed) in teardown; every wait has a timeout.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import stop_process

from mavlink_bridge import messages as mm
from mavlink_bridge import open_link
from mavlink_bridge.messages import (CommandAck, CommandLong, DistanceSensor, Heartbeat, LocalPositionNed,
                                     ServoOutputRaw, SetMode, SetPositionTargetLocalNed, StatusText,
                                     SystemTime, VfrHud)

ROOT = Path(__file__).resolve().parents[1]
GCS_SYSTEM, GCS_COMPONENT = 255, 190
ACK_TIMEOUT_S = 3.0
START_TIMEOUT_S = 15.0
VELOCITY_TYPE_MASK = 0b110111000111


class SimProcess:
    """``python -m sim ARGS`` with stderr in a file; stopped for sure by :meth:`stop`."""

    def __init__(self, tmp_path: Path, args: list[str], stdout=subprocess.DEVNULL):
        self.stderr_path = tmp_path / f"sim-{time.monotonic_ns()}.stderr"
        self._stderr = open(self.stderr_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "sim", *args], cwd=ROOT, stdout=stdout,
                                     stderr=self._stderr)

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def terminate(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout_s)

    def stop(self) -> None:
        stop_process(self.proc)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._stderr.close()


class Gcs:
    """Test side of the link: a companion-like peer (system 255, component 190)."""

    def __init__(self, link):
        self.link = link
        self.seen: list = []

    def recv_until(self, predicate, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            r = self.link.recv(timeout_s=remaining)
            if r is None:
                continue
            self.seen.append(r)
            if predicate(r):
                return r
        return None

    def collect(self, seconds: float, kind=None) -> list:
        out = []
        deadline = time.monotonic() + seconds
        while (remaining := deadline - time.monotonic()) > 0:
            r = self.link.recv(timeout_s=remaining)
            if r is not None and (kind is None or isinstance(r.message, kind)):
                out.append(r)
        return out

    def wait_heartbeat(self, timeout_s: float = START_TIMEOUT_S):
        return self.recv_until(lambda r: isinstance(r.message, Heartbeat), timeout_s)

    def command(self, command: int, *params: float, timeout_s: float = ACK_TIMEOUT_S) -> CommandAck:
        self.link.send(CommandLong(1, 1, command, 0, tuple(float(p) for p in params)))
        r = self.recv_until(lambda r: isinstance(r.message, CommandAck) and r.message.command == command,
                            timeout_s)
        assert r is not None, f"no COMMAND_ACK for command {command}"
        assert (r.message.target_system, r.message.target_component) == (GCS_SYSTEM, GCS_COMPONENT)
        return r.message

    def interval(self, msg_id: int, interval_us: float) -> int:
        return self.command(mm.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us).result


@pytest.fixture
def gcs_link():
    link = open_link("udpin:127.0.0.1:0", source_system=GCS_SYSTEM, source_component=GCS_COMPONENT)
    yield link
    link.close()


@pytest.fixture
def start_sim(tmp_path, gcs_link):
    """``start_sim(*args, stdout=...)`` -> (SimProcess, Gcs); the sim sends to our udpin port."""
    started = []

    def start(*args, stdout=subprocess.DEVNULL, link=True):
        extra = ["--link", f"udpout:127.0.0.1:{gcs_link.local_address[1]}"] if link else []
        sim = SimProcess(tmp_path, [*extra, *args], stdout=stdout)
        started.append(sim)
        return sim, Gcs(gcs_link)

    yield start
    for sim in started:
        sim.stop()


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One long-running sim for the command tests (each test restores what it changes)."""
    link = open_link("udpin:127.0.0.1:0", source_system=GCS_SYSTEM, source_component=GCS_COMPONENT)
    sim = SimProcess(tmp_path_factory.mktemp("shared-sim"),
                     ["--link", f"udpout:127.0.0.1:{link.local_address[1]}", "--duration", "300"])
    gcs = Gcs(link)
    try:
        assert gcs.wait_heartbeat() is not None, sim.stderr()
        yield sim, gcs
    finally:
        sim.stop()
        link.close()


def _reset(gcs: Gcs) -> None:
    assert gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mm.MAV_RESULT_ACCEPTED
    assert gcs.command(mm.MAV_CMD_DO_SET_MODE, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                       mm.COPTER_MODE_STABILIZE).result == mm.MAV_RESULT_ACCEPTED
    for msg_id in (mm.MSG_ID_VFR_HUD, mm.MSG_ID_SERVO_OUTPUT_RAW):
        assert gcs.interval(msg_id, -1) == mm.MAV_RESULT_ACCEPTED
    time.sleep(0.05)
    gcs.collect(0.05)


# --------------------------------------------------------------------- heartbeats


def test_heartbeat_at_1hz_with_ardupilot_ids_and_no_streams_by_default(start_sim):
    sim, gcs = start_sim()
    first = gcs.wait_heartbeat()
    assert first is not None, sim.stderr()
    seen = [first] + gcs.collect(3.2)
    beats = [r for r in seen if isinstance(r.message, Heartbeat)]
    assert len(beats) >= 4
    gaps = np.diff([r.time_s for r in beats])
    assert np.all(np.abs(gaps - 1.0) < 0.15), gaps
    for r in beats:
        hb = r.message
        assert (r.system_id, r.component_id) == (1, 1)
        assert (hb.type, hb.autopilot) == (mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA)
        assert hb.custom_mode == mm.COPTER_MODE_STABILIZE and not hb.armed
        assert hb.base_mode & mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.system_status == mm.MAV_STATE_STANDBY and hb.mavlink_version == 3
    # Like ArduPilot master: nothing but heartbeats (and text) until streams are requested.
    assert {type(r.message) for r in seen} <= {Heartbeat, StatusText}


def test_help_lists_the_options():
    out = subprocess.run([sys.executable, "-m", "sim", "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 0
    for option in ("--link", "--audio-out", "--sample-rate", "--speed", "--wall-m", "--wall-profile",
                   "--hover-throttle", "--temperature-c", "--reboot-after", "--duration", "--report"):
        assert option in out.stdout


def test_bad_link_url_is_one_line_and_status_2():
    out = subprocess.run([sys.executable, "-m", "sim", "--link", "bogus:url"], cwd=ROOT, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 2
    errors = [line for line in out.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "bogus:url" in errors[0] and "Traceback" not in out.stderr


# -------------------------------------------------------------------- commands


def test_set_message_interval_starts_vfr_hud_at_the_requested_rate(shared):
    _, gcs = shared
    _reset(gcs)
    assert not gcs.collect(0.5, VfrHud)                      # off: nothing before the request
    assert gcs.interval(mm.MSG_ID_VFR_HUD, 50_000) == mm.MAV_RESULT_ACCEPTED
    got = gcs.collect(1.0, VfrHud)
    assert 17 <= len(got) <= 23
    assert abs(np.median(np.diff([r.time_s for r in got])) - 0.05) < 0.01
    assert all((r.system_id, r.component_id) == (1, 1) for r in got)
    assert gcs.interval(mm.MSG_ID_VFR_HUD, -1) == mm.MAV_RESULT_ACCEPTED
    gcs.collect(0.1)
    assert not gcs.collect(0.4, VfrHud)
    assert gcs.interval(9999, 100_000) == mm.MAV_RESULT_FAILED          # no such stream


def test_arming_ramps_throttle_up_in_vfr_hud_and_servo_output(shared):
    _, gcs = shared
    _reset(gcs)
    for msg_id in (mm.MSG_ID_VFR_HUD, mm.MSG_ID_SERVO_OUTPUT_RAW):
        assert gcs.interval(msg_id, 50_000) == mm.MAV_RESULT_ACCEPTED
    before = gcs.collect(0.3)
    assert all(r.message.throttle_pct == 0 for r in before if isinstance(r.message, VfrHud))
    assert gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mm.MAV_RESULT_ACCEPTED
    t_arm = time.monotonic()
    seen = gcs.collect(1.8)
    hud = [(r.time_s - t_arm, r.message.throttle_pct) for r in seen if isinstance(r.message, VfrHud)]
    servo = [(r.time_s - t_arm, r.message.servo_raw_us) for r in seen if isinstance(r.message, ServoOutputRaw)]
    beats = [r.message for r in seen if isinstance(r.message, Heartbeat)]
    assert beats and all(b.armed and b.system_status == mm.MAV_STATE_ACTIVE for b in beats)
    early = [pct for t, pct in hud if t < 0.3]
    late = [pct for t, pct in hud if t > 1.2]
    assert early and max(early) <= 20                        # spinning up over ~1 s
    # Hover throttle 0.5 (+ small noise), and from 1 s the take-off to 1 m: accelerating
    # upward at <= 0.5 m/s² needs up to ~6 % more throttle (tests/test_sim_floor.py).
    assert late and all(49 <= pct <= 58 for pct in late) and np.mean(late) > 51
    ramp = [pct for t, pct in hud if t < 1.0]
    assert all(b >= a - 1 for a, b in zip(ramp, ramp[1:]))   # rising
    for t, pwm in servo:
        if t > 1.2:
            assert all(1480 <= p <= 1590 for p in pwm[:4]) and len(set(pwm[:4])) > 1
            assert pwm[4:] == (0,) * 12
    assert gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mm.MAV_RESULT_ACCEPTED
    gcs.collect(0.15)
    after = gcs.collect(0.3)
    assert all(r.message.throttle_pct == 0 for r in after if isinstance(r.message, VfrHud))
    assert all(r.message.servo_raw_us[:4] == (1000,) * 4 for r in after
               if isinstance(r.message, ServoOutputRaw))
    _reset(gcs)


def test_motor_test_refused_when_armed_and_run_when_disarmed(shared):
    _, gcs = shared
    _reset(gcs)
    assert gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mm.MAV_RESULT_ACCEPTED
    ack = gcs.command(mm.MAV_CMD_DO_MOTOR_TEST, 1, mm.MOTOR_TEST_THROTTLE_PERCENT, 30, 1.0, 0)
    assert ack.result == mm.MAV_RESULT_DENIED
    assert gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mm.MAV_RESULT_ACCEPTED
    for msg_id in (mm.MSG_ID_VFR_HUD, mm.MSG_ID_SERVO_OUTPUT_RAW):
        gcs.interval(msg_id, 50_000)
    # All motors (count 0) at 30 % for 0.8 s.
    ack = gcs.command(mm.MAV_CMD_DO_MOTOR_TEST, 1, mm.MOTOR_TEST_THROTTLE_PERCENT, 30, 0.8, 0)
    assert ack.result == mm.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    seen = gcs.collect(1.3)
    hud = [(r.time_s - t0, r.message.throttle_pct) for r in seen if isinstance(r.message, VfrHud)]
    assert all(pct == 30 for t, pct in hud if 0.4 < t < 0.7)
    assert all(pct == 0 for t, pct in hud if t > 0.95)
    assert all(not r.message.armed for r in seen if isinstance(r.message, Heartbeat))
    # ArduCopter-style sequence: motor 1, a pause of half the timeout, then motor 2.
    ack = gcs.command(mm.MAV_CMD_DO_MOTOR_TEST, 1, mm.MOTOR_TEST_THROTTLE_PWM, 1400, 0.4, 2)
    assert ack.result == mm.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    servo = [(r.time_s - t0, r.message.servo_raw_us[:4]) for r in gcs.collect(1.2, ServoOutputRaw)]
    # Motor 1 spins over 0-0.4 s (0.3 s spin-up), motor 2 over 0.6-1.0 s.
    assert any(pwm[0] > 1200 and pwm[1:] == (1000,) * 3 for t, pwm in servo if 0.15 < t < 0.38)
    assert all(pwm == (1000,) * 4 for t, pwm in servo if 0.46 < t < 0.56)
    assert any(pwm[1] > 1200 and pwm[0] == 1000 and pwm[2:] == (1000,) * 2 for t, pwm in servo
               if 0.75 < t < 0.98)
    _reset(gcs)


def test_mode_changes_by_command_and_set_mode(shared):
    _, gcs = shared
    _reset(gcs)
    ack = gcs.command(mm.MAV_CMD_DO_SET_MODE, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mm.COPTER_MODE_GUIDED)
    assert ack.result == mm.MAV_RESULT_ACCEPTED
    hb = gcs.recv_until(lambda r: isinstance(r.message, Heartbeat), 2.0).message
    assert hb.custom_mode == mm.COPTER_MODE_GUIDED and hb.base_mode & mm.MAV_MODE_FLAG_GUIDED_ENABLED
    gcs.link.send(SetMode(1, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mm.COPTER_MODE_LOITER))
    ack = gcs.recv_until(lambda r: isinstance(r.message, CommandAck) and r.message.command == mm.MSG_ID_SET_MODE,
                         ACK_TIMEOUT_S)
    assert ack is not None and ack.message.result == mm.MAV_RESULT_ACCEPTED
    hb = gcs.recv_until(lambda r: isinstance(r.message, Heartbeat), 2.0).message
    assert hb.custom_mode == mm.COPTER_MODE_LOITER
    ack = gcs.command(mm.MAV_CMD_DO_SET_MODE, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
    assert ack.result == mm.MAV_RESULT_FAILED
    assert gcs.command(mm.MAV_CMD_USER_1).result == mm.MAV_RESULT_UNSUPPORTED
    _reset(gcs)


def test_guided_velocity_target_and_its_3_s_timeout(start_sim):
    sim, gcs = start_sim("--speed", "5")
    assert gcs.wait_heartbeat() is not None, sim.stderr()
    gcs.interval(mm.MSG_ID_LOCAL_POSITION_NED, 100_000)        # 10 Hz simulated = 50 Hz here
    target = SetPositionTargetLocalNed(0, 1, 1, mm.MAV_FRAME_LOCAL_NED, VELOCITY_TYPE_MASK, vx_m_s=1.0)
    gcs.link.send(target)                                      # STABILIZE, disarmed: ignored
    assert all(abs(r.message.vx_m_s) < 1e-6 for r in gcs.collect(0.3, LocalPositionNed))
    gcs.command(mm.MAV_CMD_DO_SET_MODE, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mm.COPTER_MODE_GUIDED)
    assert gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mm.MAV_RESULT_ACCEPTED
    # On the ground while the motors spin up (1 s): it does not slide, whatever the target.
    standing = gcs.collect(0.15, LocalPositionNed)
    assert standing and all(abs(r.message.x_m) < 1e-6 and r.message.z_m == 0.0 for r in standing)
    gcs.collect(0.12)                                          # taking off at 1 s simulated
    gcs.link.send(target)
    t0 = time.monotonic()
    pos = [((r.time_s - t0) * 5.0, r.message) for r in gcs.collect(1.2, LocalPositionNed)]   # 6 s simulated
    moving = [m.vx_m_s for t, m in pos if 2.0 < t < 2.8]
    stopped = [m.vx_m_s for t, m in pos if t > 5.5]
    assert moving and min(moving) > 0.9                        # follows the 1 m/s target
    assert stopped and max(stopped) < 0.3                      # GUID_TIMEOUT: target -> 0 after 3 s
    assert pos[-1][1].x_m > 2.0


# ---------------------------------------------------------------- DISTANCE_SENSOR


def test_distance_sensor_consumption_and_500_ms_staleness(start_sim, tmp_path):
    report = tmp_path / "report.json"
    sim, gcs = start_sim("--report", str(report), "--prx-arming-check")
    assert gcs.wait_heartbeat() is not None, sim.stderr()
    ack = gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mm.MAV_RESULT_FAILED                   # PRX1: No Data blocks arming
    assert any(isinstance(r.message, StatusText) and r.message.text == "PreArm: PRX1: No Data"
               for r in gcs.seen + gcs.collect(0.2))
    t0 = time.monotonic()
    n = 0
    for k in range(30):                                         # 20 Hz for 1.5 s
        time_boot_ms = 1000 + 50 * k
        distance_cm = 500 if k in (10, 11) else 40 + k          # two beyond max_distance
        gcs.link.send(DistanceSensor(time_boot_ms, 3, 200, distance_cm, mm.MAV_DISTANCE_SENSOR_ULTRASOUND,
                                     0, mm.MAV_SENSOR_ROTATION_NONE, 4, signal_quality=80))
        n += 1
        if k == 20:
            gcs.link.send(DistanceSensor(time_boot_ms, 3, 200, 99, 1, 0, 0, 4))   # same timestamp
            n += 1
            assert gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mm.MAV_RESULT_ACCEPTED
        time.sleep(max(0.0, t0 + 0.05 * (k + 1) - time.monotonic()))
    stale = gcs.recv_until(lambda r: isinstance(r.message, StatusText) and r.message.text == "PRX1: No Data",
                           timeout_s=1.5)
    assert stale is not None
    assert 0.45 <= stale.time_s - (t0 + 0.05 * 29) <= 0.75
    assert sim.terminate() == 0
    data = json.loads(report.read_text())
    ds = data["distance_sensor"]
    assert ds["received"] == n == 31
    assert ds["out_of_range"] == 2 and ds["repeated_timestamp"] == 1 and ds["in_range"] == 28
    (sensor,) = ds["sensors"]
    assert (sensor["id"], sensor["orientation"], sensor["name"]) == (0, 0, "PRX1")
    assert sensor["last"]["current_distance_cm"] == 40 + 29 and sensor["last"]["signal_quality"] == 80
    (episode,) = sensor["staleness_episodes"]
    assert 0.5 <= episode["stale_after_s"] <= 0.6
    assert episode["recovered_at_s"] is None and sensor["healthy"] is False
    assert data["stop_reason"] == "signal SIGTERM"
    assert data["message_intervals_us"]["HEARTBEAT"] == 1_000_000
    assert data["message_intervals_us"]["VFR_HUD"] == -1


# ----------------------------------------------------------------------- reboot


def test_reboot_restarts_time_boot_ms_and_resets_stream_rates(start_sim, tmp_path):
    report = tmp_path / "report.json"
    sim, gcs = start_sim("--speed", "2", "--reboot-after", "3", "--reboot-duration", "0.6", "--report", str(report))
    assert gcs.wait_heartbeat() is not None, sim.stderr()
    assert gcs.interval(mm.MSG_ID_SYSTEM_TIME, 100_000) == mm.MAV_RESULT_ACCEPTED
    # Reboot at 3 s simulated; back 0.6 s later with the defaults: heartbeat only.
    back = gcs.recv_until(lambda r: isinstance(r.message, StatusText) and "ArduCopter" in r.message.text,
                          timeout_s=5.0)
    assert back is not None
    times = [r.message.time_boot_ms for r in gcs.seen if isinstance(r.message, SystemTime)]
    assert times == sorted(times) and 2500 <= times[-1] <= 3100      # up to the reboot at 3 s
    assert not gcs.collect(0.5, SystemTime)                    # rates were reset: request again
    assert gcs.interval(mm.MSG_ID_SYSTEM_TIME, 100_000) == mm.MAV_RESULT_ACCEPTED
    after = [r.message.time_boot_ms for r in gcs.collect(0.3, SystemTime)]
    assert after and after[0] < 1800 and after[0] < times[-1] - 1000   # restarted from 0
    # The reboot command does the same (and is acknowledged first).
    assert gcs.command(mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == mm.MAV_RESULT_ACCEPTED
    assert gcs.recv_until(lambda r: isinstance(r.message, StatusText) and "ArduCopter" in r.message.text,
                          timeout_s=3.0) is not None
    assert not gcs.collect(0.3, SystemTime)
    assert sim.terminate() == 0
    assert len(json.loads(report.read_text())["reboots"]) == 2


def test_tcpin_reboot_drops_the_connection_and_the_client_reconnects(start_sim, tmp_path):
    sim, _ = start_sim("--link", "tcpin:127.0.0.1:0", link=False)
    port = None
    deadline = time.monotonic() + START_TIMEOUT_S
    while port is None and time.monotonic() < deadline:
        m = re.search(r"local address \('127\.0\.0\.1', (\d+)\)", sim.stderr())
        port = int(m.group(1)) if m else time.sleep(0.05)
    assert port, sim.stderr()
    with open_link(f"tcp:127.0.0.1:{port}", source_system=GCS_SYSTEM, source_component=GCS_COMPONENT) as link:
        gcs = Gcs(link)
        link.send(Heartbeat(mm.MAV_TYPE_ONBOARD_CONTROLLER, mm.MAV_AUTOPILOT_INVALID, 0, 0, mm.MAV_STATE_ACTIVE))
        assert gcs.wait_heartbeat(5.0) is not None
        assert gcs.command(mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == mm.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 3.0
        while link.connected and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not link.connected                              # the reboot closed the socket
        assert gcs.wait_heartbeat(6.0) is not None             # reconnected (1-2 s back-off)
        assert link.stats.reconnects == 1


# ------------------------------------------------------------------------- audio


@pytest.fixture(scope="module")
def hover_table():
    """Free-field table at the sim's hover throttle, same SourceParams/Geometry as the sim."""
    from companion.estimation.calibrate import build_table
    from sim.acoustics import render_recording
    return build_table({0.5: render_recording(44100, 4.0, 0.5, None, seed=81000)}, 44100)


def test_audio_on_stdout_is_int16_pcm_with_the_wall_the_estimator_finds(start_sim, hover_table):
    from companion.estimation.estimator import make_estimator
    fs_hz, duration_s, speed, wall_m, tol_m = 44100, 4.0, 4.0, 0.4, 0.01
    t0 = time.monotonic()
    sim, _ = start_sim("--audio-out", "-", "--arm", "--wall-m", str(wall_m), "--duration", str(duration_s),
                       "--speed", str(speed), "--throttle-noise", "0", "--seed", "5", stdout=subprocess.PIPE)
    pcm = sim.proc.stdout.read()                               # until the sim closes it
    assert sim.proc.wait(30) == 0, sim.stderr()
    elapsed_s = time.monotonic() - t0
    assert len(pcm) == 2 * int(duration_s * fs_hz)             # int16, at the sample rate
    assert elapsed_s >= 0.9 * duration_s / speed               # paced, not as fast as possible
    x = np.frombuffer(pcm, "<i2").astype(np.float64) / 32768.0
    spun_up = x[int(1.5 * fs_hz):]
    assert np.sqrt(np.mean(x[: int(0.05 * fs_hz)] ** 2)) < np.sqrt(np.mean(spun_up ** 2)) / 30
    # Blade-pass frequency of the sim's rotors at duty 0.5: 2 * 22000 * 0.5**0.5 / 60 = 518.5 Hz.
    spectrum = np.abs(np.fft.rfft(spun_up * np.hanning(spun_up.size)))
    f_hz = np.fft.rfftfreq(spun_up.size, 1.0 / fs_hz)
    band = (f_hz > 300) & (f_hz < 800)
    assert abs(f_hz[band][np.argmax(spectrum[band])] - 518.5) < 10
    estimates = make_estimator("default", hover_table).process(spun_up, duty=0.5)
    found = [e.distance_m for e in estimates if e.distance_m is not None]
    assert len(found) >= 0.5 * len(estimates)
    assert abs(np.median(found) - wall_m) < tol_m


def test_closing_the_audio_pipe_stops_the_sim_cleanly(start_sim):
    sim, _ = start_sim("--audio-out", "-", "--arm", "--speed", "2", stdout=subprocess.PIPE)
    data = sim.proc.stdout.read(44100)                         # some audio arrives ...
    assert len(data) == 44100
    sim.proc.stdout.close()                                    # ... then the reader dies
    assert sim.proc.wait(10) == 0
    text = sim.stderr()
    assert "closed the pipe" in text and "Traceback" not in text and "Exception ignored" not in text


# ------------------------------------------------------------------- in process


def test_in_process_over_a_sim_link_with_an_audio_sink():
    import threading
    from sim.autopilot import SimAutopilot
    from sim.autopilot_config import AutopilotConfig
    chunks = []
    config = AutopilotConfig(link_url="sim://inproc-autopilot", arm_at_start=True, wall_m=0.5,
                             duration_s=1.0, speed=5.0, sample_rate_hz=22050)
    with open_link("sim://inproc-autopilot", source_system=GCS_SYSTEM, source_component=GCS_COMPONENT) as link:
        autopilot = SimAutopilot(config, audio_sink=chunks.append)
        runner = threading.Thread(target=autopilot.run)
        runner.start()
        gcs = Gcs(link)
        hb = gcs.wait_heartbeat(5.0)
        runner.join(10.0)
        assert not runner.is_alive()
    assert hb is not None and hb.message.armed and hb.message.system_status == mm.MAV_STATE_ACTIVE
    assert sum(len(c) for c in chunks) == 2 * 22050
    assert autopilot.report(1.0)["audio_samples"] == 22050


def test_wall_profile_and_vehicle_motion_set_the_distance():
    from sim.autopilot_config import AutopilotConfig
    from sim.vehicle import Vehicle
    v = Vehicle(AutopilotConfig(wall_profile=((0.0, 1.0), (10.0, 0.5))), 22000.0, 0.5, 0.015)
    assert np.allclose(v.wall_distance_m(np.array([0.0, 5.0, 20.0])), [1.0, 0.75, 0.5])
    v.position_m[0] = 0.2
    v.update(0.0)
    assert np.allclose(v.wall_distance_m(np.array([5.0])), [0.55])
    assert np.all(np.isinf(Vehicle(AutopilotConfig(), 22000.0, 0.5, 0.0).wall_distance_m(np.zeros(3))))


# ------------------------------------------------------- closed-loop dynamics, events


def test_mic_noise_burst_makes_the_estimator_lose_the_wall_until_it_ends(start_sim, hover_table):
    from companion.estimation.estimator import make_estimator
    fs_hz, wall_m = 44100, 0.4
    sim, _ = start_sim("--audio-out", "-", "--arm", "--wall-m", str(wall_m), "--duration", "7", "--speed", "6",
                       "--throttle-noise", "0", "--seed", "6", "--mic-noise", "3.5:1.5", stdout=subprocess.PIPE)
    pcm = sim.proc.stdout.read()
    assert sim.proc.wait(30) == 0, sim.stderr()
    x = np.frombuffer(pcm, "<i2").astype(np.float64) / 32768.0
    assert len(x) == 7 * fs_hz
    rms = lambda a, b: np.sqrt(np.mean(x[int(a * fs_hz):int(b * fs_hz)] ** 2))   # noqa: E731
    assert 20 * np.log10(rms(3.7, 4.8) / rms(2.0, 3.4)) > 15         # +20 dB over the propellers (clipping)
    estimates = make_estimator("default", hover_table).process(x[int(1.5 * fs_hz):], duty=0.5)

    def found(lo_s, hi_s):
        sel = [e for e in estimates if lo_s <= e.t_s + 1.5 < hi_s]
        return sel, [e.distance_m for e in sel if e.distance_m is not None]

    before, before_found = found(2.5, 3.5)
    during, during_found = found(3.7, 5.0)
    after, after_found = found(6.0, 7.0)
    assert len(before_found) >= 0.8 * len(before) and abs(np.median(before_found) - wall_m) < 0.01
    assert during and not during_found                               # lost for the whole burst
    assert len(after_found) >= 0.5 * len(after) and abs(np.median(after_found) - wall_m) < 0.01


def test_the_dynamics_duty_factor_reaches_the_motors_and_the_wall_distance():
    from sim.autopilot_config import AutopilotConfig
    from sim.vehicle import Vehicle
    # A brisk acceleration limit (2.5 m/s²) so that the thrust's rise is well above 1 %.
    v = Vehicle(AutopilotConfig(wall_m=2.0, throttle_noise=0.0, spin_up_s=0.0,
                                accel_max_m_s2=2.5), 22000.0, 0.5, 0.0)
    v.arm(0.0)
    v.mode = mm.COPTER_MODE_GUIDED
    v.update(12.0)                                                    # taken off to 1 m long ago
    assert -v.position_m[2] == pytest.approx(1.0, abs=1e-5)
    assert v.duty(12.0) == pytest.approx(0.5)                         # still hover: the hover throttle
    v.set_velocity_target(12.0, (2.0, 0.0, 0.0))
    duties = []
    for k in range(1, 201):
        v.update(12.0 + 0.005 * k)
        duties.append(float(v.duty(12.0 + 0.005 * k)))
    assert max(duties) > 0.5 * 1.01                                   # accelerating takes thrust
    t = np.array([12.5, 12.7, 12.9])
    x, _, _ = v.dynamics.sample(t)
    assert np.allclose(v.wall_distance_m(t), 2.0 - x) and x[2] > x[0] > 0


# ------------------------------------------- the autopilot's parts, each on its own


def _reading(time_boot_ms: int, distance_cm: int = 120, orientation: int = mm.MAV_SENSOR_ROTATION_NONE):
    return DistanceSensor(time_boot_ms, 20, 600, distance_cm, mm.MAV_DISTANCE_SENSOR_ULTRASOUND, 0,
                          orientation, 0)


def test_distance_sensors_time_out_after_500_ms_and_keep_the_forward_obstacle():
    from sim.sensors import DistanceSensors
    s = DistanceSensors()
    assert s.proximity_problem() == "PRX1: No Data" and s.forward_obstacle_m() is None
    s.handle(1.0, _reading(1000))
    s.handle(1.05, _reading(1000))                                    # no new timestamp: ignored
    s.handle(1.1, _reading(1100, distance_cm=900))                    # out of range: alive, no obstacle
    assert s.forward_obstacle_m() is None and s.proximity_problem() is None
    s.handle(1.2, _reading(1200))
    assert s.forward_obstacle_m() == pytest.approx(1.2)
    assert s.check(1.6) == []
    assert s.check(1.75) == ["PRX1: No Data"] and s.proximity_problem() == "PRX1: No Data"
    s.handle(2.0, _reading(2000))
    report = s.report()
    assert (report["received"], report["in_range"], report["out_of_range"], report["repeated_timestamp"]) == \
        (5, 3, 1, 1)
    assert report["sensors"][0]["staleness_episodes"] == [
        {"last_reading_s": 1.2, "stale_at_s": 1.75, "stale_after_s": 0.55, "recovered_at_s": 2.0}]


def _parts(**config):
    """Vehicle, sensors, telemetry and command handler without a link: what they send is listed."""
    from sim.autopilot_config import AutopilotConfig
    from sim.clock import SimClock
    from sim.commands import CommandHandler
    from sim.sensors import DistanceSensors
    from sim.telemetry import Telemetry
    from sim.vehicle import Vehicle
    cfg = AutopilotConfig(throttle_noise=0.0, **config)
    vehicle = Vehicle(cfg, 22000.0, 0.5, 0.0)
    telemetry = Telemetry(cfg, vehicle)
    sent, texts, reboots = [], [], []
    handler = CommandHandler(cfg, SimClock(), vehicle, DistanceSensors(), telemetry, send=sent.append,
                             statustext=lambda severity, text: texts.append(text), reboot_at=reboots.append)
    return handler, sent, texts, reboots


def _received(message):
    return mm.Received(message, GCS_SYSTEM, GCS_COMPONENT, 0.0)


def _command(command: int, *params: float):
    return _received(CommandLong(1, 1, command, 0, tuple(float(p) for p in params) + (0.0,) * (7 - len(params))))


def test_telemetry_streams_only_what_was_requested_and_forgets_it_on_a_reboot():
    handler, sent, _, _ = _parts()
    telemetry = handler.telemetry
    assert [type(m).__name__ for m in telemetry.streams_due(0.0)] == ["Heartbeat"]
    handler.handle(0.1, _command(mm.MAV_CMD_SET_MESSAGE_INTERVAL, mm.MSG_ID_VFR_HUD, 200000))
    assert isinstance(sent[-1], CommandAck) and sent[-1].result == mm.MAV_RESULT_ACCEPTED
    assert [type(m).__name__ for m in telemetry.streams_due(0.1)] == ["VfrHud"]
    assert telemetry.streams_due(0.2) == []
    assert [type(m).__name__ for m in telemetry.streams_due(0.3)] == ["VfrHud"]
    assert telemetry.intervals_us()["VFR_HUD"] == 200000 and telemetry.time_boot_ms(2.5) == 2500
    telemetry.reboot(2.0)
    assert telemetry.intervals_us()["VFR_HUD"] == -1 and telemetry.time_boot_ms(2.5) == 500
    assert [type(m).__name__ for m in telemetry.streams_due(2.0)] == ["Heartbeat"]


def test_commands_arm_set_modes_and_take_velocity_targets_only_armed_in_guided():
    handler, sent, texts, reboots = _parts()
    vehicle = handler.vehicle
    handler.handle(0.1, _command(mm.MAV_CMD_DO_MOTOR_TEST, 1, mm.MOTOR_TEST_THROTTLE_PERCENT, 20, 1.0, 0))
    handler.handle(0.2, _command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert sent[-1].result == mm.MAV_RESULT_TEMPORARILY_REJECTED and texts[-1] == "Arm: motor test running"
    handler.handle(0.3, _received(SetMode(1, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mm.COPTER_MODE_GUIDED)))
    assert sent[-1].command == mm.MSG_ID_SET_MODE and vehicle.mode == mm.COPTER_MODE_GUIDED
    target = _received(SetPositionTargetLocalNed(0, 1, 1, mm.MAV_FRAME_BODY_OFFSET_NED, 0x05C7,
                                                 0, 0, 0, 0.3, 0, 0, 0, 0, 0, 0.0, 0.0))
    handler.handle(0.4, target)                                       # not armed: ignored
    assert handler.setpoints["ignored_not_guided"] == 1 and handler.guided_targets == 0
    handler.handle(1.5, _command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert sent[-1].result == mm.MAV_RESULT_ACCEPTED and vehicle.armed
    handler.handle(1.6, target)
    assert handler.guided_targets == 1 and vehicle.target_velocity_m_s[0] == pytest.approx(0.3)
    handler.handle(1.7, _command(mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1))
    assert sent[-1].result == mm.MAV_RESULT_FAILED and texts[-1] == "Reboot: disarm first" and not reboots
    handler.handle(1.8, _command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    handler.handle(1.9, _command(mm.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1))
    assert sent[-1].result == mm.MAV_RESULT_ACCEPTED and reboots == [pytest.approx(1.95)]
    handler.rc_mode_switch(2.0, mm.COPTER_MODE_LOITER)
    assert isinstance(sent[-1], Heartbeat) and sent[-1].custom_mode == mm.COPTER_MODE_LOITER
    assert [(m["mode"], m["by"]) for m in handler.mode_changes] == [("GUIDED", "command"), ("LOITER", "rc")]
    assert handler.messages_received == 9 and len(handler.commands) == 7
