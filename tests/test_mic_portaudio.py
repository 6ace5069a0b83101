"""The real microphone path: companion.process.mic -> sounddevice -> PortAudio -> ALSA.

No sound hardware is needed: ALSA's ``file`` plugin with a ``null`` slave is a real
capture device whose samples come from a raw S16_LE file (``../shared/README.md``).
Each test writes a ``~/.asoundrc`` into a temporary HOME and runs this file as a
script (``python test_mic_portaudio.py SCENARIO ARGS``) in a subprocess with that
HOME: ALSA reads its configuration and PortAudio lists its devices when sounddevice is
imported, so they must see the temporary HOME from the start, and the test process's
own state (an earlier import of sounddevice, the real home) does not matter.

Facts of this device the tests rely on (checked with alsa-lib 1.2.8, PortAudio
19.6.0, sounddevice 0.5):

* The ``null`` slave has no clock: blocks arrive back to back, thousands of times
  faster than real time, so any bounded queue fills within milliseconds and then
  drops new blocks. The first ``queue_blocks`` blocks are therefore the file's first
  samples, in order; a test reads no more than that.
* After the end of the file the device keeps delivering (the buffer's old contents).
* Samples come back exactly only when the ``plug`` layer converts nothing: int16 at
  the slave's rate and channel count. Any conversion there (float32, another rate,
  mono to stereo) skips samples of the file, so the stereo test has a stereo device.
* A device whose ``infile`` is missing when PortAudio starts is listed without input
  channels; it becomes usable only after PortAudio re-scans its devices.
* A FIFO as ``infile`` blocks the audio thread while the FIFO is empty (the device
  "hangs"); the open of such a device blocks without a writer, even while PortAudio
  lists devices, so the helper opens the FIFO for writing before importing anything.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

FS_HZ = 44100
BLOCK = 1024



#: Skip without PortAudio, except in CI, whose .ci/run installs it (conftest).
pytestmark = pytest.mark.usefixtures("portaudio_installed")


# --- set-up of the simulated microphones ----------------------------------------------

def _file_pcm(name: str, infile: Path, channels: int) -> str:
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
    slave {{ pcm "{name}" format S16_LE rate {FS_HZ} channels {channels} }}
    hint {{ show on description "Simulated microphone {name}" }}
}}
"""


def make_home(root: Path, devices: dict[str, tuple[Path, int]]) -> Path:
    """A HOME whose ~/.asoundrc defines ``NAME`` (file plugin reading ``infile``) and
    ``NAME_plug`` (16-bit, 44.1 kHz, ``channels``) for each entry."""
    home = root / "home"
    (home / ".config").mkdir(parents=True, exist_ok=True)
    (home / ".asoundrc").write_text("".join(_file_pcm(n, f, c) for n, (f, c) in devices.items()))
    return home


def to_s16(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(x * 32768.0), -32768, 32767).astype("<i2")


def tone(freq_hz: float, seconds: float, amplitude: float = 0.5) -> np.ndarray:
    t = np.arange(round(seconds * FS_HZ)) / FS_HZ
    return amplitude * np.sin(2 * np.pi * freq_hz * t)


def noise(seconds: float, seed: int, rms: float = 0.1) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, rms, round(seconds * FS_HZ))


def run_helper(home: Path, scenario: str, timeout_s: float = 60, **kwargs) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ALSA_")}
    env.update(HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"),
               PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), scenario,
                           json.dumps(kwargs)], env=env, capture_output=True, text=True,
                          timeout=timeout_s)
    assert proc.returncode == 0, f"helper {scenario} failed:\n{proc.stderr[-4000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def peak_hz(x: np.ndarray) -> float:
    spectrum = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    return float(np.fft.rfftfreq(x.size, 1.0 / FS_HZ)[np.argmax(spectrum)])


# --- tests ------------------------------------------------------------------------------

def test_tone_then_noise_arrive_exactly(tmp_path):
    """A 1 kHz tone then noise, written to the capture file, come back sample for
    sample through reads that cut across PortAudio's blocks."""
    signal = np.concatenate([tone(1000.0, 0.5), noise(0.5, seed=1)])
    raw = to_s16(signal)
    capture = tmp_path / "capture.raw"
    raw.tofile(capture)
    home = make_home(tmp_path, {"simmic": (capture, 1)})
    out = tmp_path / "got.npy"
    r = run_helper(home, "capture", device="simmic_plug", n_frames=raw.size,
                   queue_blocks=64, chunks=[1000, 1, 4095, 2048, 777], out=str(out))
    got = np.load(out)
    assert got.dtype == np.float32 and got.shape == raw.shape
    np.testing.assert_array_equal(got, raw.astype(np.float32) / 32768.0)
    half = raw.size // 2
    assert peak_hz(got[:half]) == pytest.approx(1000.0, abs=2.0)   # 2 Hz bins
    assert np.std(got[half:]) == pytest.approx(0.1, rel=0.05)
    assert r["sample_rate_hz"] == FS_HZ
    assert r["status"]["frames_read"] == raw.size
    assert r["status"]["healthy"] is True
    assert r["status_after_close"]["healthy"] is False


def test_channel_of_a_multichannel_device(tmp_path):
    """channel=1 of a stereo device is the right-hand channel, exactly."""
    left, right = to_s16(tone(1000.0, 0.5)), to_s16(tone(3000.0, 0.5, amplitude=0.25))
    capture = tmp_path / "stereo.raw"
    np.stack([left, right], axis=1).tofile(capture)   # interleaved frames
    home = make_home(tmp_path, {"simmic2": (capture, 2)})
    out = tmp_path / "got.npy"
    r = run_helper(home, "capture", device="simmic2_plug", channel=1, n_frames=right.size,
                   queue_blocks=64, chunks=[4096], out=str(out))
    got = np.load(out)
    np.testing.assert_array_equal(got, right.astype(np.float32) / 32768.0)
    assert peak_hz(got) == pytest.approx(3000.0, abs=2.0)
    assert "channel 1 of 2" in r["status"]["detail"]


def test_missing_device_is_a_one_line_error_and_found_once_it_appears(tmp_path):
    capture, late = tmp_path / "capture.raw", tmp_path / "late.raw"
    to_s16(noise(0.2, seed=2)).tofile(capture)
    late_raw = to_s16(noise(0.2, seed=3))
    home = make_home(tmp_path, {"simmic": (capture, 1), "late": (late, 1)})
    r = run_helper(home, "missing", late_file=str(late), late_hex=late_raw.tobytes().hex())
    for key in ("by_name", "by_index", "ambiguous", "late_before"):
        msg = r[key]
        assert r[key + "_type"] == "AudioUnavailableError"
        assert "\n" not in msg and msg.startswith("audio unavailable: "), msg
    assert "'no_such_mic'" in r["by_name"] and "'simmic_plug'" in r["by_name"]
    assert "index 99" in r["by_index"]
    assert "more than one device" in r["ambiguous"]
    assert "'late_plug'" in r["late_before"]
    assert r["exit_code"] == 2 and r["is_user_error"]
    # The device appeared after PortAudio started: opening again re-scans and finds it.
    np.testing.assert_array_equal(np.array(r["late_after"], np.float32),
                                  late_raw[:2048].astype(np.float32) / 32768.0)


def test_overflow_is_counted_and_reading_resumes(tmp_path):
    raw = to_s16(noise(1.0, seed=4))
    capture = tmp_path / "capture.raw"
    raw.tofile(capture)
    home = make_home(tmp_path, {"simmic": (capture, 1)})
    out = tmp_path / "got.npy"
    r = run_helper(home, "overflow", device="simmic_plug", queue_blocks=4, idle_s=0.3,
                   out=str(out))
    assert r["overflows_idle"] > 0
    # A full queue drops the new blocks: the four it kept are the oldest, in order.
    np.testing.assert_array_equal(np.load(out), raw[:4 * BLOCK].astype(np.float32) / 32768.0)
    assert r["resumed_frames"] == 10 * BLOCK
    assert r["overflows_end"] >= r["overflows_idle"]
    assert "dropped (queue full)" in r["detail"]
    assert r["healthy"] is True


def test_stream_stopped_under_us_is_lost_and_reopen_recovers(tmp_path):
    """A stream that stops without being asked (what PortAudio does when the device
    goes away) makes read() raise AudioLostError; reopen() fails while the device is
    away and brings the audio back once it returns."""
    raw = to_s16(noise(0.5, seed=5))
    capture = tmp_path / "capture.raw"
    raw.tofile(capture)
    home = make_home(tmp_path, {"simmic": (capture, 1)})
    r = run_helper(home, "lost", device="simmic_plug", queue_blocks=8, capture=str(capture))
    assert r["lost_type"] == "AudioLostError"
    assert "stopped" in r["lost_message"]
    assert r["frames_before_lost"] <= 8 * BLOCK + 2048   # only what was queued
    assert r["detect_s"] < 0.5
    assert r["status_lost"]["healthy"] is False
    assert r["again_type"] == "AudioLostError"
    assert r["reopen_away_type"] == "AudioUnavailableError"
    assert "'simmic_plug'" in r["reopen_away"] and "\n" not in r["reopen_away"]
    assert r["read_away_type"] == "AudioLostError"
    assert r["status_away"]["healthy"] is False
    assert r["reopened_equal_file_start"] is True   # a new stream reads the file anew
    assert r["status_reopened"]["healthy"] is True


def test_device_that_hangs_is_lost_and_reopen_recovers(tmp_path):
    """A device whose audio thread stops delivering (a FIFO with no data) is lost
    after stall_timeout_s; when data flows again, reopen() resumes."""
    fifo = tmp_path / "mic.fifo"
    os.mkfifo(fifo)
    home = make_home(tmp_path, {"fifomic": (fifo, 1)})
    raw = to_s16(noise(8192 / FS_HZ, seed=6))
    r = run_helper(home, "stall", device="fifomic_plug", fifo=str(fifo),
                   first_hex=raw.tobytes().hex(), stall_timeout_s=0.3)
    assert r["first_equal"] is True
    assert r["lost_type"] == "AudioLostError"
    assert "no audio" in r["lost_message"]
    assert 0.25 <= r["detect_s"] < 0.8
    assert r["resumed_frames"] == 4096 and r["resumed_nonzero"]
    assert r["healthy_end"] is True


# --- the helper, run as a script in a subprocess with HOME set -------------------------

def _status(src) -> dict:
    s = src.status
    return {"overflows": s.overflows, "underruns": s.underruns, "frames_read": s.frames_read,
            "healthy": s.healthy, "detail": s.detail}


def _scenario_capture(a):
    from companion.process.mic import MicrophoneSource

    src = MicrophoneSource(a["device"], sample_rate_hz=FS_HZ, channel=a.get("channel"),
                           queue_blocks=a["queue_blocks"])
    parts, got, i = [], 0, 0
    while got < a["n_frames"]:
        x = src.read(min(a["chunks"][i % len(a["chunks"])], a["n_frames"] - got),
                     timeout_s=5.0)
        parts.append(x)
        got += x.size
        i += 1
    np.save(a["out"], np.concatenate(parts))
    res = {"sample_rate_hz": src.sample_rate_hz, "status": _status(src)}
    src.close()
    res["status_after_close"] = _status(src)
    return res


def _error(fn):
    try:
        fn()
    except Exception as exc:  # noqa: BLE001 - reported to the test
        return type(exc).__name__, str(exc), exc
    return None, "", None


def _scenario_missing(a):
    from companion.process.audio import open_audio
    from companion.errors import UserError
    from companion.process.mic import MicrophoneSource

    res = {}
    for key, dev in (("by_name", "no_such_mic"), ("by_index", 99), ("ambiguous", "sim"),
                     ("late_before", "late_plug")):
        res[key + "_type"], res[key], exc = _error(lambda: MicrophoneSource(dev))
    _, _, exc = _error(lambda: open_audio("mic:no_such_mic"))
    res["is_user_error"] = isinstance(exc, UserError)
    res["exit_code"] = getattr(exc, "exit_code", None)
    Path(a["late_file"]).write_bytes(bytes.fromhex(a["late_hex"]))
    with open_audio("mic:late_plug", sample_rate_hz=FS_HZ) as src:
        res["late_after"] = src.read(2048, timeout_s=5.0).tolist()
    return res


def _scenario_overflow(a):
    from companion.process.mic import MicrophoneSource

    src = MicrophoneSource(a["device"], sample_rate_hz=FS_HZ, queue_blocks=a["queue_blocks"])
    time.sleep(a["idle_s"])          # a consumer that does not read for a while
    res = {"overflows_idle": src.status.overflows}
    np.save(a["out"], src.read(a["queue_blocks"] * BLOCK, timeout_s=5.0))
    n = 0
    for _ in range(10):
        n += src.read(BLOCK, timeout_s=5.0).size
    s = src.status
    res.update(resumed_frames=n, overflows_end=s.overflows, detail=s.detail,
               healthy=s.healthy)
    src.close()
    return res


def _scenario_lost(a):
    from companion.errors import AudioLostError
    from companion.process.mic import MicrophoneSource

    capture = np.fromfile(a["capture"], "<i2")
    src = MicrophoneSource(a["device"], sample_rate_hz=FS_HZ, queue_blocks=a["queue_blocks"])
    src.read(2048, timeout_s=5.0)
    # The stream stops from outside, as PortAudio stops it when the device fails.
    src._stream.abort()
    t0 = time.monotonic()
    res = {"frames_before_lost": 0, "lost_type": None}
    try:
        for _ in range(1000):
            res["frames_before_lost"] += src.read(BLOCK, timeout_s=2.0).size
    except AudioLostError as exc:
        res.update(lost_type=type(exc).__name__, lost_message=str(exc))
    res["detect_s"] = time.monotonic() - t0
    res["status_lost"] = _status(src)
    res["again_type"], _, _ = _error(lambda: src.read(BLOCK, timeout_s=0.5))
    # While the device is away (no capture file: PortAudio lists it without inputs)
    # reopen() fails and the source stays lost; once it is back, reopen() works.
    away = Path(a["capture"] + ".away")
    os.rename(a["capture"], away)
    res["reopen_away_type"], res["reopen_away"], _ = _error(src.reopen)
    res["read_away_type"], _, _ = _error(lambda: src.read(BLOCK, timeout_s=0.5))
    res["status_away"] = _status(src)
    os.rename(away, a["capture"])
    src.reopen()
    x = src.read(4096, timeout_s=5.0)
    res["reopened_equal_file_start"] = bool(np.array_equal(x, capture[:4096] / 32768.0))
    res["status_reopened"] = _status(src)
    src.close()
    return res


def _scenario_stall(a):
    import select
    import threading

    from companion.errors import AudioLostError
    from companion.process.mic import MicrophoneSource

    first = np.frombuffer(bytes.fromhex(a["first_hex"]), "<i2")
    src = MicrophoneSource(a["device"], sample_rate_hz=FS_HZ, queue_blocks=64,
                           stall_timeout_s=a["stall_timeout_s"])
    os.write(_FIFO_FD, first.tobytes())
    x = src.read(first.size, timeout_s=5.0)
    res = {"first_equal": bool(np.array_equal(x, first / 32768.0)), "lost_type": None}
    t0 = time.monotonic()
    try:
        src.read(BLOCK, timeout_s=5.0)       # the FIFO is empty: the device hangs
    except AudioLostError as exc:
        res.update(lost_type=type(exc).__name__, lost_message=str(exc))
    res["detect_s"] = time.monotonic() - t0
    # The device comes back: data flows again (it also unblocks the old stream).
    flowing = threading.Event()
    flowing.set()
    chunk = np.full(2048, 1000, "<i2").tobytes()   # PIPE_BUF bytes: never a partial write

    def feed():
        while flowing.is_set():
            if select.select([], [_FIFO_FD], [], 0.05)[1]:
                os.write(_FIFO_FD, chunk)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    src.reopen()
    y = src.read(4096, timeout_s=5.0)
    res.update(resumed_frames=int(y.size), resumed_nonzero=bool(np.any(y != 0)),
               healthy_end=src.status.healthy)
    src.close()
    flowing.clear()
    feeder.join(2.0)
    os.close(_FIFO_FD)      # no writer left: the file plugin reads EOF, never blocks
    return res


_FIFO_FD = None

if __name__ == "__main__":
    scenario, args = sys.argv[1], json.loads(sys.argv[2])
    if "fifo" in args:
        # Before PortAudio lists the devices (at import): opening a FIFO for reading
        # blocks until it has a writer. O_RDWR never blocks and keeps one.
        _FIFO_FD = os.open(args["fifo"], os.O_RDWR)
    result = globals()[f"_scenario_{scenario}"](args)
    print(json.dumps(result))
    sys.stdout.flush()
