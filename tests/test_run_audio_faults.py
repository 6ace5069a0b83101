"""``companion run`` with a REAL PortAudio capture device that fails under it.

The device is ALSA's ``file`` plugin (``../shared/README.md``, as in
``tests/test_mic_portaudio.py``): a ``~/.asoundrc`` in a temporary HOME defines
``fifomic_plug``, whose samples come from a FIFO. The test writes the FIFO at real
time (the ``null`` slave has no clock: the FIFO paces the device), so the companion
hears a live microphone: a simulated wall at 0.25 m at throttle 0.50. The companion
is the real process, ``companion run --audio mic:fifomic_plug``, talking MAVLink 2 over
UDP on 127.0.0.1 to a test-side autopilot (armed ArduCopter heartbeats, ``VFR_HUD``
throttle 50 % at 20 Hz, ``COMMAND_ACK`` for every command) that records what the
companion sends.

The faults:

* vanishing mid-run: the test stops writing (PortAudio's audio thread hangs in the
  FIFO read, as with a stalled driver) and removes the FIFO (opening the device fails,
  as for an unplugged one). Once the companion has said so, the old FIFO is closed
  (its hung stream can finish). Then a new FIFO appears at the same path and the
  writing resumes: the device is back.
* an overflow burst: seconds of audio written at once, faster than the companion's
  bounded queue can take them.
* a device that is absent at start.

Every subprocess has a timeout and is killed in teardown; ports are ephemeral, on
127.0.0.1 only.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from autopilot import FakeAutopilot as SharedAutopilot, Heard
from conftest import stop_process

from mavlink_bridge import messages as mm

ROOT = Path(__file__).resolve().parents[1]
FS_HZ = 44100
BLOCK = 1024
WALL_M = 0.25
DUTY = 0.50
#: Frames the feeder writes at a time: 4096 bytes = PIPE_BUF, so never a partial write.
CHUNK = 2048


#: Skip without PortAudio, except in CI, whose .ci/run installs it (conftest).
pytestmark = pytest.mark.usefixtures("portaudio_installed")


# --- the simulated microphone ------------------------------------------------------------

def _file_pcm(name: str, infile: Path) -> str:
    return f"""
pcm.{name} {{
    type file
    slave.pcm "null"
    file "/dev/null"
    infile "{infile}"
    format "raw"
}}
pcm.{name}_plug {{
    type plug
    slave {{ pcm "{name}" format S16_LE rate {FS_HZ} channels 1 }}
    hint {{ show on description "Simulated microphone {name}" }}
}}
"""


def make_home(root: Path, devices: dict[str, Path]) -> Path:
    """A HOME whose ~/.asoundrc defines ``NAME`` / ``NAME_plug`` reading ``infile``."""
    home = root / "home"
    (home / ".config").mkdir(parents=True, exist_ok=True)
    (home / ".asoundrc").write_text("".join(_file_pcm(n, f) for n, f in devices.items()))
    return home


def companion_env(home: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ALSA_", "COMPANION_"))}
    env.update(HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"), PYTHONUNBUFFERED="1")
    return env


class FifoMic:
    """The test's side of the FIFO-backed device: writes ``pcm`` (looped) at real time.

    The FIFO is opened O_RDWR: that never blocks, and keeps a writer, so that ALSA's
    open of the device (also while PortAudio lists devices) does not block either.
    """

    def __init__(self, path: Path, pcm: np.ndarray):
        self.path = path
        self._pcm = pcm.astype("<i2")
        self._pos = 0
        self._fd: int | None = None
        self._old_fd: int | None = None
        self._flowing = threading.Event()
        self._quit = threading.Event()
        self._burst: list[bytes] = []
        self._lock = threading.Lock()
        self.written_frames = 0
        self.appear()
        self._thread = threading.Thread(target=self._run, name="fifo-mic", daemon=True)
        self._thread.start()

    def appear(self) -> None:
        """The device is there (a new FIFO at the path) and delivers."""
        os.mkfifo(self.path)
        with self._lock:
            self._fd = os.open(self.path, os.O_RDWR)
        self._flowing.set()

    def vanish(self) -> None:
        """The device stops delivering (its audio thread hangs) and cannot be opened."""
        self._flowing.clear()
        with self._lock:      # the feeder is not in a write: it holds the lock for it
            self._old_fd, self._fd = self._fd, None
        os.unlink(self.path)

    def release_hung_stream(self) -> None:
        """Close the vanished FIFO: its reader gets EOF, the hung stream can close."""
        if self._old_fd is not None:
            os.close(self._old_fd)
            self._old_fd = None

    def burst(self, seconds: float) -> None:
        """Deliver ``seconds`` of audio as fast as the device takes it."""
        n = int(seconds * FS_HZ)
        with self._lock:
            self._burst.append(self._next(n).tobytes())

    def _next(self, n: int) -> np.ndarray:
        idx = (self._pos + np.arange(n)) % self._pcm.size
        self._pos = (self._pos + n) % self._pcm.size
        return self._pcm[idx]

    def _write_all(self, fd: int, data: bytes) -> bool:
        view = memoryview(data)
        while view and not self._quit.is_set():
            if not select.select([], [fd], [], 0.05)[1]:
                continue
            n = os.write(fd, view[:CHUNK * 2])
            view = view[n:]
        return not view

    def _run(self) -> None:
        next_s = None
        while not self._quit.is_set():
            if not self._flowing.wait(0.05):
                next_s = None
                continue
            with self._lock:
                fd = self._fd
                if fd is None:
                    continue
                burst, self._burst = self._burst, []
                for data in burst:
                    self._write_all(fd, data)
                    self.written_frames += len(data) // 2
                    next_s = None
                now = time.monotonic()
                if next_s is None:
                    next_s = now
                if now >= next_s:
                    if self._write_all(fd, self._next(CHUNK).tobytes()):
                        self.written_frames += CHUNK
                    next_s += CHUNK / FS_HZ
            time.sleep(max(0.0, min(0.005, next_s - time.monotonic())))

    def close(self) -> None:
        self._quit.set()
        self._flowing.set()
        self._thread.join(5.0)
        for fd in (self._fd, self._old_fd):
            if fd is not None:
                os.close(fd)
        self._fd = self._old_fd = None
        if self.path.exists():
            self.path.unlink()


# --- the autopilot on the other end of the link --------------------------------------------

class FakeAutopilot(SharedAutopilot):
    """An armed ArduCopter (system 1, component 1) in STABILIZE on a ``udpin`` link (the
    companion connects to :attr:`port`), with ``SYSTEM_TIME`` at 1 Hz besides the
    shared fake's heartbeats, throttle and acks; running once made."""

    def __init__(self):
        super().__init__("udpin:127.0.0.1:0", throttle_pct=int(round(100 * DUTY)))
        self._next_time_s = self.t0
        self.start()

    def heartbeat(self) -> mm.Heartbeat:
        base = mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mm.MAV_MODE_FLAG_SAFETY_ARMED
        return mm.Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                            mm.COPTER_MODE_STABILIZE, mm.MAV_STATE_ACTIVE)

    def extra_messages(self, now_s: float) -> list:
        if now_s < self._next_time_s:
            return []
        self._next_time_s += 1.0
        return [mm.SystemTime(int(time.time() * 1e6), int((now_s - self.t0) * 1000))]


def _is_statustext(word: str):
    return lambda m: isinstance(m, mm.StatusText) and word in m.text


def _is_reading(m) -> bool:
    """A DISTANCE_SENSOR with a measured distance (not a keep-alive)."""
    return isinstance(m, mm.DistanceSensor) and m.signal_quality >= 2 \
        and m.min_distance_cm <= m.current_distance_cm <= m.max_distance_cm


class CompanionProcess:
    """``companion run ARGS`` with stderr in a file; stopped for sure by :meth:`stop`."""

    def __init__(self, tmp_path: Path, args: list[str], env: dict):
        self.stderr_path = tmp_path / f"companion-{time.monotonic_ns()}.stderr"
        self._stderr = open(self.stderr_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "companion", *args], cwd=tmp_path,
                                     env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._stderr)

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def interrupt(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout_s)

    def stop(self) -> None:
        stop_process(self.proc)
        self._stderr.close()


# --- the scenario --------------------------------------------------------------------------

@dataclass
class Timeline:
    """What happened, in the test's clock (``time.monotonic()``)."""

    autopilot: FakeAutopilot
    stderr: str = ""
    exit_code: int | None = None
    measuring_s: float | None = None
    vanished_s: float | None = None
    lost: Heard | None = None
    back_s: float | None = None       # the device came back (the test's action)
    recovered: Heard | None = None     # the companion's "audio back"
    reading_again: Heard | None = None
    burst_s: float | None = None
    overflow: Heard | None = None


CONFIG_TOML = """
[link]
autopilot_timeout_s = 3.0
[audio]
sample_rate_hz = 44100
block_frames = 1024
[logging]
level = "info"
"""


@pytest.fixture(scope="module")
def scenario(tmp_path_factory, table_44k_path):
    """Run the companion through: measuring -> device vanishes -> device back ->
    overflow burst; return the :class:`Timeline` (assertions are in the tests)."""
    from sim.acoustics import render_recording

    tmp = tmp_path_factory.mktemp("run_audio_faults")
    x = render_recording(FS_HZ, 6.0, DUTY, WALL_M, seed=73000)
    pcm = np.clip(np.round(x * 32768.0), -32768, 32767).astype("<i2")
    fifo = tmp / "mic.fifo"
    mic = FifoMic(fifo, pcm)
    home = make_home(tmp, {"fifomic": fifo})
    (tmp / "companion.toml").write_text(CONFIG_TOML)
    autopilot = FakeAutopilot()
    timeline = Timeline(autopilot)
    comp = CompanionProcess(tmp, ["-v", "run", "--config", str(tmp / "companion.toml"),
                                  "--link", f"udpout:127.0.0.1:{autopilot.port}",
                                  "--system-id", "1", "--calibration", str(table_44k_path),
                                  "--audio", "mic:fifomic_plug"], companion_env(home))
    try:
        first = autopilot.wait_for(_is_reading, 20.0)
        assert first is not None, f"no DISTANCE_SENSOR reading:\n{comp.stderr()[-3000:]}"
        timeline.measuring_s = first.t_s
        time.sleep(2.0)

        timeline.vanished_s = time.monotonic()
        mic.vanish()
        timeline.lost = autopilot.wait_for(_is_statustext("audio lost"), 8.0,
                                           since_s=timeline.vanished_s)
        assert timeline.lost is not None, comp.stderr()[-3000:]
        mic.release_hung_stream()
        time.sleep(3.0)                     # away for a while: reopening fails meanwhile

        timeline.back_s = time.monotonic()
        mic.appear()
        timeline.recovered = autopilot.wait_for(_is_statustext("audio back"), 10.0,
                                                since_s=timeline.back_s)
        assert timeline.recovered is not None, comp.stderr()[-3000:]
        timeline.reading_again = autopilot.wait_for(_is_reading, 10.0,
                                                    since_s=timeline.recovered.t_s)
        assert timeline.reading_again is not None, comp.stderr()[-3000:]
        time.sleep(2.0)

        timeline.burst_s = time.monotonic()
        mic.burst(6.0)
        timeline.overflow = autopilot.wait_for(_is_statustext("overflow"), 8.0,
                                               since_s=timeline.burst_s)
        time.sleep(1.0)
        timeline.exit_code = comp.interrupt()
    finally:
        comp.stop()
        timeline.stderr = comp.stderr()
        mic.close()
        autopilot.close()
    return timeline


def test_device_vanishing_mid_run_is_reported_and_the_companion_keeps_running(scenario):
    t = scenario
    ap = t.autopilot
    # Lost within the stall timeout (1 s) plus a little.
    assert t.lost.t_s - t.vanished_s < 4.0
    assert t.lost.message.severity <= mm.MAV_SEVERITY_WARNING
    # It kept running: heartbeats all along, and a clean stop at the end.
    beats = [h.t_s for h in ap.messages(mm.Heartbeat, since_s=t.vanished_s,
                                        until_s=t.recovered.t_s)]
    assert len(beats) >= 3
    assert max(np.diff(beats)) < 2.5
    assert t.exit_code == 0, t.stderr[-3000:]
    assert "Traceback" not in t.stderr


def test_heartbeat_is_critical_while_the_audio_is_lost_and_active_otherwise(scenario):
    t = scenario
    ap = t.autopilot

    def statuses(since, until):
        return [h.message.system_status for h in ap.messages(mm.Heartbeat, since, until)]

    assert set(statuses(t.measuring_s, t.vanished_s)) == {mm.MAV_STATE_ACTIVE}
    lost = statuses(t.lost.t_s, t.recovered.t_s)
    assert lost and set(lost) == {mm.MAV_STATE_CRITICAL}, lost
    after = statuses(t.reading_again.t_s, t.burst_s)
    assert after and set(after) == {mm.MAV_STATE_ACTIVE}, after


def test_no_distance_sensor_while_the_audio_is_lost(scenario):
    t = scenario
    ap = t.autopilot
    assert ap.messages(mm.DistanceSensor, since_s=t.lost.t_s, until_s=t.recovered.t_s) == []
    # Before and after, the wall was measured at its distance.
    for h in (ap.messages(mm.DistanceSensor, t.measuring_s, t.vanished_s)
              + ap.messages(mm.DistanceSensor, t.reading_again.t_s, t.burst_s)):
        assert _is_reading(h.message)
        assert abs(h.message.current_distance_cm - 100 * WALL_M) <= 1


def test_audio_comes_back_when_the_device_returns(scenario):
    t = scenario
    texts = [text for ts, text in t.autopilot.status_texts() if t.vanished_s <= ts]
    assert any("audio back" in s for s in texts)
    assert t.recovered.t_s - t.back_s < 6.0
    assert t.reading_again.t_s - t.recovered.t_s < 5.0


def test_an_overflow_burst_is_reported(scenario):
    t = scenario
    assert t.overflow is not None, t.stderr[-3000:]
    assert "overflow" in t.overflow.message.text
    assert t.overflow.message.severity <= mm.MAV_SEVERITY_WARNING


@pytest.mark.parametrize("device", ["gone_plug", "no_such_mic"])
def test_audio_device_absent_at_start_is_one_line_and_status_2(tmp_path, table_44k_path, device):
    """``gone_plug`` is configured but its file is missing (an unplugged device:
    PortAudio lists it without inputs); ``no_such_mic`` is not there at all."""
    home = make_home(tmp_path, {"gone": tmp_path / "not-there.raw"})
    autopilot = FakeAutopilot()
    try:
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "companion", "run",
                               "--link", f"udpout:127.0.0.1:{autopilot.port}", "--system-id", "1",
                               "--calibration", str(table_44k_path), "--audio", f"mic:{device}"],
                              cwd=tmp_path, env=companion_env(home), stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=30)
        elapsed_s = time.monotonic() - t0
    finally:
        autopilot.close()
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("companion: error: audio unavailable: ")
    assert repr(device) in lines[0]
    assert elapsed_s < 15
    assert autopilot.messages(mm.DistanceSensor) == []

