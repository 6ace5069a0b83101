"""Audio sources without sound hardware: WAV files (paced on a fake clock and
unpaced), raw PCM on stdin through real pipes, silence, the ``--audio`` spec, and the
microphone's errors when PortAudio is missing. The real PortAudio path is in
``test_mic_portaudio.py``."""

from __future__ import annotations

import importlib.abc
import json
import os
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from companion.process.audio import (ArraySource, AudioSource, AudioStatus, NullSource, StdinSource,
                                     WavFileSource, open_audio)
from companion.errors import (AudioError, AudioLostError, AudioUnavailableError,
                              EndOfAudio, InputFileError, UserError)
from sim.acoustics import write_wav

FS_WAV_HZ = 22050      # not the default 44100: a WAV plays at its own rate


class FakeClock:
    """An injected clock whose sleep advances it exactly and records the request."""

    def __init__(self, t0_s: float = 1000.0):
        self.t_s = t0_s
        self.sleeps_s: list[float] = []

    def clock(self) -> float:
        return self.t_s

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0
        self.sleeps_s.append(seconds)
        self.t_s += seconds


def s16_signal(n: int, seed: int) -> np.ndarray:
    """Samples that are exact in 16 bits (multiples of 1/32768), full scale 1."""
    rng = np.random.default_rng(seed)
    codes = np.clip(np.round(rng.normal(0, 4000, n)), -32768, 32767)
    codes[:4] = [-32768, 32767, 0, -1]      # the extremes survive the round trip
    return codes / 32768.0


@pytest.fixture
def wav_1s(tmp_path):
    x = s16_signal(FS_WAV_HZ, seed=1)
    path = tmp_path / "one_second.wav"
    write_wav(path, x, FS_WAV_HZ)
    return path, x.astype(np.float32)


def read_all(src, chunks, timeout_s=None, limit=100_000):
    """Read in cycling chunk sizes until EndOfAudio; return the samples."""
    parts = []
    for i in range(limit):
        try:
            parts.append(src.read(chunks[i % len(chunks)], timeout_s=timeout_s))
        except EndOfAudio:
            break
    else:
        raise AssertionError("no EndOfAudio")
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


# --- WAV and arrays ------------------------------------------------------------------------

def test_wav_paced_sleeps_add_up_to_the_audio_duration(wav_1s):
    path, x = wav_1s
    fake = FakeClock()
    src = open_audio(f"wav:{path}", clock=fake.clock, sleep=fake.sleep)
    assert isinstance(src, WavFileSource) and isinstance(src, AudioSource)
    assert src.sample_rate_hz == FS_WAV_HZ
    t0_s, pos = fake.t_s, 0
    for _ in range(1000):
        try:
            block = src.read(1000)
        except EndOfAudio:
            break
        pos += block.size
        # Each read returns when its last frame is due: not earlier, not later.
        assert fake.t_s == pytest.approx(t0_s + pos / FS_WAV_HZ, abs=1e-9)
    assert pos == x.size
    assert sum(fake.sleeps_s) == pytest.approx(x.size / FS_WAV_HZ, abs=1e-9)
    assert len(fake.sleeps_s) == -(-x.size // 1000)


def test_wav_paced_timeout_returns_the_frames_due(wav_1s):
    path, x = wav_1s
    fake = FakeClock()
    src = WavFileSource(path, clock=fake.clock, sleep=fake.sleep)
    first = src.read(10_000, timeout_s=0.1)     # 0.45 s of audio asked, 0.1 s allowed
    assert fake.sleeps_s == [pytest.approx(0.1)]
    assert first.size == int(0.1 * FS_WAV_HZ)
    assert src.read(500, timeout_s=0).size == 0           # nothing due yet
    fake.t_s += 0.5                                       # a consumer that fell behind
    late = src.read(5000, timeout_s=0)
    assert late.size == 5000 and len(fake.sleeps_s) == 1  # the backlog, without waiting
    rest = read_all(src, [4096])
    np.testing.assert_array_equal(np.concatenate([first, late, rest]), x)


def test_array_with_a_device_buffer_drops_whole_blocks_when_the_consumer_is_late():
    """``buffer_frames``: a consumer that keeps up loses nothing; one that falls more
    than the buffer behind loses the oldest whole blocks, counted as overflows, and
    then reads on from the oldest frame still held."""
    fs, block = 1000, 100
    x = np.arange(5000, dtype=np.float32)
    fake = FakeClock()
    src = ArraySource(x, fs, realtime=True, clock=fake.clock, sleep=fake.sleep,
                      buffer_frames=4 * block, block_frames=block)
    got = [src.read(block) for _ in range(10)]            # keeping up: 1 s, nothing lost
    assert src.status.overflows == 0
    np.testing.assert_array_equal(np.concatenate(got), x[:1000])
    fake.t_s += 0.65              # 650 frames more are due; the buffer holds 400
    late = src.read(block, timeout_s=0)
    assert src.status.overflows == 3                      # 250 too many: 3 whole blocks
    np.testing.assert_array_equal(late, x[1300:1400])     # the oldest frame still held
    rest = read_all(src, [block])
    assert src.status.overflows == 3
    np.testing.assert_array_equal(rest, x[1400:])
    with pytest.raises(ValueError):
        ArraySource(x, fs, realtime=False, buffer_frames=400)


def test_wav_unpaced_reads_across_blocks_return_exactly_the_file(wav_1s):
    path, x = wav_1s
    fake = FakeClock()
    src = open_audio(f"wav:{path}", realtime=False, clock=fake.clock, sleep=fake.sleep)
    got = read_all(src, [1, 1023, 1024, 1025, 4097, 3])
    assert fake.sleeps_s == []
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, x)
    # The end: a short read with the last frames, then EndOfAudio on every read.
    with pytest.raises(EndOfAudio):
        src.read(10)
    st = src.status
    assert st.frames_read == x.size and not st.healthy and "end" in st.detail


def test_end_of_audio_is_distinct_from_audio_lost():
    src = ArraySource(np.ones(10), 1000.0)
    assert src.read(8).size == 8
    assert src.read(8).size == 2                 # the last frames come first
    with pytest.raises(EndOfAudio) as info:
        src.read(8)
    assert isinstance(info.value, AudioError)
    assert not isinstance(info.value, AudioLostError)


def test_wav_channel_of_a_stereo_file(tmp_path):
    left, right = s16_signal(3000, seed=2), s16_signal(3000, seed=3)
    path = tmp_path / "stereo.wav"
    write_wav(path, np.stack([left, right], axis=1), 48000)
    src = open_audio(f"wav:{path}", channel=1, realtime=False)
    assert src.sample_rate_hz == 48000
    np.testing.assert_array_equal(read_all(src, [700]), right.astype(np.float32))
    with pytest.raises(UserError, match="channel 2 does not exist"):
        open_audio(f"wav:{path}", channel=2)


def test_null_source_is_paced_silence():
    fake = FakeClock()
    src = open_audio("null", sample_rate_hz=8000, clock=fake.clock, sleep=fake.sleep)
    assert isinstance(src, NullSource)
    blocks = [src.read(800) for _ in range(10)]
    assert all(b.size == 800 and not b.any() for b in blocks)
    assert sum(fake.sleeps_s) == pytest.approx(1.0)
    assert src.status.healthy and src.status.frames_read == 8000


def test_status_counters_and_close():
    src = ArraySource(np.zeros(100), 1000.0, name="zeros")
    assert src.status == AudioStatus(0, 0, 0, True, "zeros, 1000 Hz")
    with src:
        src.read(30)
        src.read(0)
        assert src.status.frames_read == 30
    assert src.closed and not src.status.healthy and "closed" in src.status.detail
    src.close()                                   # idempotent
    with pytest.raises(AudioError, match="closed"):
        src.read(1)
    with pytest.raises(ValueError):
        ArraySource(np.zeros(3), 1000.0).read(-1)


# --- the --audio spec -------------------------------------------------------------------------

@pytest.mark.parametrize("spec", ["", "   ", "mic2", "speaker", "wav", "wav:", "file:x.wav",
                                  "x.wav", "stdin:", "stdin:0", "null:1", "MIC", "udp:1234"])
def test_bad_specs_are_one_line_user_errors(spec):
    with pytest.raises(UserError) as info:
        open_audio(spec)
    msg = str(info.value)
    assert "\n" not in msg and repr(spec) in msg
    if spec != "wav:":
        assert "mic:DEVICE" in msg and "wav:PATH" in msg and "stdin" in msg
    assert info.value.exit_code == 2
    if spec == "x.wav":
        assert "wav:x.wav" in msg


def test_missing_wav_is_a_one_line_input_error(tmp_path):
    with pytest.raises(InputFileError) as info:
        open_audio(f"wav:{tmp_path / 'nope.wav'}")
    assert "no such file" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("channel", [-1, 1.5, True, "0"])
def test_bad_channel_is_a_user_error(channel, wav_1s):
    with pytest.raises(UserError, match="count from 0"):
        open_audio(f"wav:{wav_1s[0]}", channel=channel)


def test_stdin_and_null_are_mono():
    with pytest.raises(UserError, match="mono"):
        open_audio("null", channel=1)


@pytest.mark.parametrize("spec, device", [("mic", None), ("mic:", None), ("mic:3", 3),
                                          ("mic:USB Audio", "USB Audio"),
                                          ("mic:hw:1,0", "hw:1,0")])
def test_mic_spec_passes_the_device_on(spec, device, monkeypatch):
    import companion.process.mic

    seen = {}

    class Recorder:
        def __init__(self, dev, **kw):
            seen.update(device=dev, **kw)

    monkeypatch.setattr(companion.process.mic, "MicrophoneSource", Recorder)
    open_audio(spec, sample_rate_hz=48000, channel=2, block_frames=512)
    assert seen == {"device": device, "sample_rate_hz": 48000, "channel": 2,
                    "block_frames": 512}


# --- stdin: raw S16_LE through real pipes --------------------------------------------------

#: Writes the samples in uneven chunks (so that samples are split between pipe reads)
#: with pauses, then one stray byte: an odd byte count at the end.
WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    codes = np.clip(np.round(np.random.default_rng(int(sys.argv[1])).normal(0, 4000, int(sys.argv[2]))),
                    -32768, 32767).astype("<i2")
    data = codes.tobytes() + b"\\x7f"
    out, i, k = sys.stdout.buffer, 0, 0
    sizes = [1, 3, 1001, 4096, 2, 7777]
    while i < len(data):
        n = sizes[k % len(sizes)]
        out.write(data[i:i + n]); out.flush()
        i, k = i + n, k + 1
        if k % 5 == 0:
            time.sleep(0.002)
""")

READER = textwrap.dedent("""
    import json, sys
    import numpy as np
    from companion.process.audio import open_audio
    from companion.errors import EndOfAudio
    src = open_audio("stdin", sample_rate_hz=16000, block_frames=256)
    parts, short_reads = [], 0
    while True:
        try:
            x = src.read(1500, timeout_s=10.0)
        except EndOfAudio:
            break
        short_reads += x.size < 1500
        parts.append(x)
    np.save(sys.argv[1], np.concatenate(parts))
    st = src.status
    print(json.dumps({"rate": src.sample_rate_hz, "frames_read": st.frames_read,
                      "overflows": st.overflows, "healthy": st.healthy,
                      "detail": st.detail, "short_reads": int(short_reads)}))
""")


def expected_codes(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(np.round(rng.normal(0, 4000, n)), -32768, 32767).astype("<i2")


def test_stdin_through_a_real_pipe_from_another_process(tmp_path):
    """writer | reader: the reader process opens ``--audio stdin``; values match,
    split samples are joined, the odd last byte is dropped, EOF ends the stream."""
    n, out = 30_001, tmp_path / "got.npy"   # 20 reads of 1500 frames, then 1
    writer = subprocess.Popen([sys.executable, "-c", WRITER, "7", str(n)],
                              stdout=subprocess.PIPE)
    reader = subprocess.run([sys.executable, "-c", READER, str(out)], stdin=writer.stdout,
                            capture_output=True, text=True, timeout=60)
    writer.stdout.close()
    assert writer.wait(timeout=30) == 0
    assert reader.returncode == 0, reader.stderr
    r = json.loads(reader.stdout)
    got = np.load(out)
    np.testing.assert_array_equal(got, expected_codes(7, n).astype(np.float32) / 32768.0)
    assert r["rate"] == 16000 and r["frames_read"] == n and r["overflows"] == 0
    assert r["short_reads"] == 1                     # only the last read is short
    assert not r["healthy"] and "odd trailing byte" in r["detail"]
    assert "odd byte count" in reader.stderr          # logged as a warning


def test_stdin_pipe_in_process_with_back_pressure_and_timeouts():
    """A bounded queue and a slow consumer: the reader thread waits (the pipe fills,
    its writer blocks) and nothing is lost; an idle pipe times out with 0 frames."""
    r_fd, w_fd = os.pipe()
    codes = expected_codes(8, 100_000)
    src = StdinSource(8000, stream=os.fdopen(r_fd, "rb"), block_frames=128, queue_blocks=2)
    t0 = time.monotonic()
    assert src.read(100, timeout_s=0.1).size == 0           # nothing written yet
    assert 0.09 <= time.monotonic() - t0 < 1.0
    writer_done = threading.Event()

    def write():
        with os.fdopen(w_fd, "wb") as w:
            w.write(codes.tobytes())
        writer_done.set()

    threading.Thread(target=write, daemon=True).start()
    time.sleep(0.2)
    assert not writer_done.is_set()                         # held back by the full queue
    got = read_all(src, [999, 4096], timeout_s=5.0)
    assert writer_done.wait(5.0)
    np.testing.assert_array_equal(got, codes.astype(np.float32) / 32768.0)
    assert src.status.overflows == 0 and src.status.frames_read == codes.size
    src.close()


def test_stdin_read_error_is_audio_lost():
    class Broken:
        def isatty(self):
            return False

        def read1(self, n):
            raise OSError(5, "Input/output error")

    src = StdinSource(stream=Broken())
    with pytest.raises(AudioLostError, match="Input/output error"):
        src.read(10, timeout_s=5.0)
    with pytest.raises(AudioLostError):
        src.read(10, timeout_s=0)
    assert not src.status.healthy and "lost" in src.status.detail


def test_stdin_from_a_terminal_is_refused():
    class Tty:
        def isatty(self):
            return True

    with pytest.raises(AudioUnavailableError, match="stdin is a terminal") as info:
        StdinSource(stream=Tty())
    assert isinstance(info.value, UserError) and "\n" not in str(info.value)


# --- the microphone without PortAudio -------------------------------------------------------

class _Refuse(importlib.abc.MetaPathFinder):
    """Makes ``import sounddevice`` fail as it does on a machine without PortAudio."""

    def __init__(self, exc: Exception):
        self.exc = exc

    def find_spec(self, name, path=None, target=None):
        if name == "sounddevice":
            raise self.exc
        return None


@pytest.mark.parametrize("exc, text", [
    (OSError("PortAudio library not found"),
     "audio unavailable: PortAudio library not found (apt-get install libportaudio2)"),
    (ImportError("No module named 'sounddevice'"),
     "audio unavailable: the sounddevice package is not installed (pip install sounddevice)"),
])
def test_mic_without_portaudio_is_audio_unavailable(exc, text, monkeypatch):
    monkeypatch.delitem(sys.modules, "sounddevice", raising=False)
    monkeypatch.setattr(sys, "meta_path", [_Refuse(exc)] + sys.meta_path)
    with pytest.raises(AudioUnavailableError) as info:
        open_audio("mic")
    assert str(info.value) == text
    assert isinstance(info.value, UserError) and info.value.exit_code == 2
    assert info.value.__cause__ is exc


def test_sounddevice_is_imported_only_when_a_microphone_is_opened():
    code = ("import sys, companion.process.audio, companion.process.mic, companion.cli; "
            "print('sounddevice' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out.strip() == "False"
