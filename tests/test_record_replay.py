"""Session recording (``companion run --record DIR``) and offline replay (``companion
replay DIR``).

One session is recorded with the real :class:`~companion.process.app.Companion` loop over a
``sim://`` link, with a fake autopilot on the same bus (HEARTBEAT armed, VFR_HUD with a
throttle that wanders between 0.49 and 0.51, SCALED_PRESSURE whose temperature jumps
from 20 to 26 °C mid-run), so the recorded throttle and temperature change from block
to block and the replay has to follow both. A test-side recorder passes everything on
to the :class:`~companion.process.record.SessionRecorder` and keeps a copy to compare with.

Killed runs and disk errors are real: a child process records and SIGKILLs itself, and
another runs the loop under ``RLIMIT_FSIZE`` so that the kernel refuses the writes.
The end-to-end test runs ``companion run --record`` against the simulated autopilot
(``python -m sim``) over UDP, then ``companion replay`` on what it wrote.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from autopilot import FakeAutopilot
from conftest import FS_HZ, free_udp_port, stop_process, wait_for

from companion.process.app import Companion, Recorder
from companion.process.audio import ArraySource
from companion.cli import main
from companion.process.config import CompanionConfig, merge
from companion.errors import UserError
from companion.process.record import SessionRecorder
from companion.process.replay import load_session, replay
from companion.process.wavio import read_wav
from mavlink_bridge import messages as mm
from mavlink_bridge import open_link
from sim.acoustics import render_recording, write_wav

ROOT = Path(__file__).resolve().parents[1]
#: Seeds of this file's simulations (other test files use others).
SEED = 97000
WALL_M = 0.25
SECONDS = 4.0
#: The temperature the fake autopilot reports from this time on (20 °C before).
WARM_AFTER_S = 1.5
WARM_C = 26.0
TOL_M = 0.02


# ------------------------------------------------------------------ helpers


class PressureAutopilot(FakeAutopilot):
    """On a ``sim://`` bus: armed, the VFR_HUD throttle stepping 49/50/51 %, and
    SCALED_PRESSURE at 5 Hz whose temperature goes from 20 to ``WARM_C`` after
    ``WARM_AFTER_S`` (so the recorded throttle and temperature change)."""

    def __init__(self, url: str):
        super().__init__(url)
        self._k = 0
        self._next_temp_s = self.t0

    def heartbeat(self) -> mm.Heartbeat:
        return mm.Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA,
                            mm.MAV_MODE_FLAG_SAFETY_ARMED, 0, mm.MAV_STATE_ACTIVE)

    def throttle_pct_now(self, now_s: float) -> int:
        self._k += 1
        return 49 + self._k % 3

    def extra_messages(self, now_s: float) -> list:
        if now_s < self._next_temp_s:
            return []
        self._next_temp_s += 0.2
        temp = 20.0 if now_s - self.t0 < WARM_AFTER_S else WARM_C
        return [mm.ScaledPressure(int((now_s - self.t0) * 1000), 1013.0, 0.0, temp)]


class Tee(Recorder):
    """Passes every hook call on to ``inner`` and keeps a copy."""

    def __init__(self, inner):
        self.inner = inner
        self.first_t_s = None
        self.blocks, self.estimates, self.sent = [], [], []
        self.order = []           # ("estimate", Estimate) and ("sent", message), as called

    def _t(self, t_s):
        if self.first_t_s is None:
            self.first_t_s = t_s

    def on_audio(self, t_s, block, duty, temperature_c, rate_hint_m_s=None, height=None):
        self._t(t_s)
        self.blocks.append((t_s, block.copy(), duty, temperature_c))
        self.inner.on_audio(t_s, block, duty, temperature_c, rate_hint_m_s, height)

    def on_estimate(self, t_s, estimate):
        self._t(t_s)
        self.estimates.append((t_s, estimate))
        self.order.append(("estimate", estimate))
        self.inner.on_estimate(t_s, estimate)

    def on_sent(self, t_s, message):
        self._t(t_s)
        self.sent.append((t_s, message))
        self.order.append(("sent", message))
        self.inner.on_sent(t_s, message)

    def close(self):
        self.inner.close()


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def opt_float(text: str):
    return float(text) if text != "" else None


def one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: "), err
    return lines[0]


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPANION_")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    return env


def python(code: str, *args, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, env=_env())


# ------------------------------------------------------------------ the recorded session


class Recorded:
    """What the module's recording produced (see ``recorded``)."""


@pytest.fixture(scope="module")
def recorded(table_44k, table_44k_path, tmp_path_factory):
    """4 s of a wall at WALL_M, through the companion loop at real time, recorded."""
    run = Recorded()
    run.samples = render_recording(FS_HZ, SECONDS, 0.5, WALL_M, seed=SEED + 1).astype(np.float32)
    run.dir = tmp_path_factory.mktemp("session") / "flight"
    url = f"sim://record-replay-{os.getpid()}"
    config = merge(CompanionConfig(), {"link": {"url": url},
                                       "temperature": {"source": "scaled_pressure"},
                                       "estimation": {"calibration": str(table_44k_path)}})
    ap = PressureAutopilot(url)
    link = open_link(url, source_system=1, source_component=191)
    ap.start()
    try:
        run.tee = Tee(SessionRecorder(run.dir, sample_rate_hz=FS_HZ, config=config,
                                      table_path=table_44k_path))
        companion = Companion(config, table_44k, ArraySource(run.samples, FS_HZ, realtime=True),
                              link, recorder=run.tee)
        t0 = time.monotonic()
        assert companion.run() == 0
        run.wall_s = time.monotonic() - t0
        run.tee.close()
        run.stats = companion.stats
        n_sent = sum(isinstance(m, mm.DistanceSensor) for _, m in run.tee.sent)
        wait_for(lambda: len(ap.received(mm.DistanceSensor)) >= n_sent, 3.0)
    finally:
        link.close()
        ap.close()
    run.received = [h.message for h in ap.received(mm.DistanceSensor)]
    run.table_path = table_44k_path
    return run


def test_session_files_exist_and_describe_the_run(recorded):
    d = recorded.dir
    assert sorted(p.name for p in d.iterdir()) == sorted(
        ["audio.wav", "blocks.csv", "estimates.csv", "hold.csv", "messages.jsonl",
         "session.json", "table.npz"])
    info = json.loads((d / "session.json").read_text())
    assert info["format"] == "acoustic-wall-session" and info["format_version"] == 1
    assert info["sample_rate_hz"] == FS_HZ and info["audio"]["sample_format"] == "float32"
    assert info["start_utc"].endswith("Z") and info["software"]["version"]
    assert info["estimator"]["method"] == "default"
    assert info["estimator"]["settings"]["window_s"] == 0.5
    assert info["estimator"]["settings"]["tracker"]["confirm_hits"] == 3
    assert info["config"]["temperature"]["source"] == "scaled_pressure"
    assert info["table"]["source_path"] == str(Path(recorded.table_path).resolve())
    assert (d / "table.npz").read_bytes() == Path(recorded.table_path).read_bytes()
    end = info["end"]
    assert end["stopped_early"] is None and end["frames"] == recorded.samples.size
    assert (end["blocks"], end["estimates"], end["messages"]) == (
        len(recorded.tee.blocks), len(recorded.tee.estimates), len(recorded.tee.sent))
    # No wall-hold in this run: hold.csv is its header only.
    assert end["hold"] == 0
    assert (d / "hold.csv").read_text().splitlines() == [",".join(info["files"]["hold"]["columns"])]


def test_audio_wav_holds_exactly_the_samples_the_estimator_saw(recorded):
    x, fs = read_wav(recorded.dir / "audio.wav")
    assert fs == FS_HZ and x.dtype == np.float32
    assert np.array_equal(x, recorded.samples)
    assert np.array_equal(x, np.concatenate([b for _, b, _, _ in recorded.tee.blocks]))


def test_blocks_csv_has_each_block_with_its_throttle_and_temperature(recorded):
    rows = read_csv(recorded.dir / "blocks.csv")
    tee = recorded.tee
    assert len(rows) == len(tee.blocks)
    first = 0
    for row, (t_s, block, duty, temp) in zip(rows, tee.blocks):
        assert float(row["t_s"]) == t_s - tee.first_t_s
        assert (int(row["first_frame"]), int(row["n_frames"])) == (first, block.size)
        assert opt_float(row["duty"]) == duty and float(row["temperature_c"]) == temp
        first += block.size
    assert [r["new_estimator"] for r in rows] == ["1"] + ["0"] * (len(rows) - 1)
    # The recording saw the throttle wander and the temperature change.
    duties = {opt_float(r["duty"]) for r in rows}
    assert {0.49, 0.5, 0.51} <= duties
    assert {float(r["temperature_c"]) for r in rows} == {20.0, WARM_C}


def test_estimates_csv_matches_the_estimates(recorded):
    rows = read_csv(recorded.dir / "estimates.csv")
    tee = recorded.tee
    assert len(rows) == len(tee.estimates) == recorded.stats.updates > 100
    for row, (t_s, e) in zip(rows, tee.estimates):
        assert float(row["t_s"]) == t_s - tee.first_t_s
        assert int(row["frame"]) == round(e.t_s * FS_HZ)
        assert opt_float(row["distance_m"]) == e.distance_m     # exactly: repr round-trips
        assert int(row["quality"]) == e.quality
        assert opt_float(row["std_m"]) == e.std_m
        assert (row["reason"] or None) == e.reason
        assert opt_float(row["velocity_m_s"]) == e.velocity_m_s
    found = [e.distance_m for _, e in tee.estimates if e.distance_m is not None]
    assert len(found) > 0.7 * len(rows)
    assert abs(np.median(found) - WALL_M) < TOL_M


def test_messages_jsonl_holds_the_distance_sensors_sent(recorded):
    lines = (recorded.dir / "messages.jsonl").read_text().splitlines()
    entries = [json.loads(line) for line in lines]
    assert len(entries) == len(recorded.tee.sent)
    assert {e["type"] for e in entries} >= {"DistanceSensor", "Heartbeat", "StatusText"}
    ds = [e["fields"] for e in entries if e["type"] == "DistanceSensor"]
    sent = [m for _, m in recorded.tee.sent if isinstance(m, mm.DistanceSensor)]
    assert len(ds) == len(sent) == recorded.stats.readings_sent + recorded.stats.keepalives_sent
    assert len(ds) > 50
    for fields, m in zip(ds, sent):
        assert mm.DistanceSensor(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in fields.items()}) == m
    # ... and they are what the autopilot decoded off the bus.
    got = [(m.time_boot_ms, m.current_distance_cm, m.signal_quality) for m in recorded.received]
    assert got == [(f["time_boot_ms"], f["current_distance_cm"], f["signal_quality"])
                   for f in ds]


def test_each_reading_carries_its_estimates_distance_and_quality(recorded):
    """docs/mavlink.md: ``signal_quality`` 2-100 from the estimate's quality (its
    0-100 clamped: 1 would be MAVLink's "invalid"), ``current_distance`` in cm."""
    readings, latest = [], None
    for kind, item in recorded.tee.order:
        if kind == "estimate":
            latest = item
        elif isinstance(item, mm.DistanceSensor) and item.signal_quality != 1:
            readings.append((item, latest))
    assert len(readings) > 50
    for ds, e in readings:
        assert e is not None and e.distance_m is not None
        assert ds.signal_quality == min(100, max(2, e.quality)), (ds, e)
        assert abs(ds.current_distance_cm - 100 * e.distance_m) <= 0.5 + 1e-9, (ds, e)
    # The qualities are the estimates' own, not one constant.
    assert len({ds.signal_quality for ds, _ in readings}) > 1


# ------------------------------------------------------------------ replay


def test_replay_reproduces_the_recorded_estimates_exactly(recorded):
    from companion.estimation.table import FreeFieldTable

    session = load_session(recorded.dir)
    table = FreeFieldTable.load(recorded.dir / "table.npz")
    result = replay(session, table, session.method, session.settings)
    live = [e for _, e in recorded.tee.estimates]
    assert len(result.updates) == len(live)
    for u, e in zip(result.updates, live):
        assert (u.estimate.t_s, u.estimate.distance_m, u.estimate.quality, u.estimate.std_m,
                u.estimate.reason, u.estimate.velocity_m_s) == \
            (e.t_s, e.distance_m, e.quality, e.std_m, e.reason, e.velocity_m_s)
    # Faster than real time (about 8x on an idle 2-core machine; on a loaded one the
    # figure halves, so the margin).
    assert result.speed_factor > 2


def test_replay_command_csv_plot_and_summary(recorded, tmp_path, capsys):
    out, png = tmp_path / "replay.csv", tmp_path / "replay.png"
    assert main(["replay", str(recorded.dir), "--csv", str(out), "--plot", str(png)]) == 0
    summary = capsys.readouterr().out.splitlines()
    n = len(recorded.tee.estimates)
    assert f"identical to the recording: {n} of {n} matched updates" in summary
    assert any(line.startswith("median |replayed - recorded|: 0.000 mm") for line in summary)
    speed = [line for line in summary if line.startswith("speed: ")]
    assert speed and float(speed[0].split()[1].rstrip("x")) > 5
    rows = read_csv(out)
    assert list(rows[0]) == ["t_s", "frame", "distance_m", "quality", "duty",
                             "recorded_distance_m"]
    assert len(rows) == n
    assert all(r["distance_m"] == r["recorded_distance_m"] for r in rows)
    assert sum(r["distance_m"] != "" for r in rows) > 0.7 * n
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_replay_with_the_papers_method_and_other_settings(recorded, tmp_path, capsys):
    out = tmp_path / "paper.csv"
    assert main(["replay", str(recorded.dir), "--method", "paper", "--window-s", "0.25",
                 "--csv", str(out)]) == 0
    summary = capsys.readouterr().out
    assert "replayed: paper method," in summary and "as recorded" not in summary
    rows = read_csv(out)
    d = np.array([float(r["distance_m"]) for r in rows if r["distance_m"]])
    # 1024-point spectra: an update every 512 samples, twice the default's rate.
    assert len(rows) > 1.8 * len(recorded.tee.estimates)
    assert len(d) > 0.8 * len(rows) and abs(np.median(d) - WALL_M) < TOL_M
    # Matched by frame, both methods saw the wall at the same distance.
    both = [(float(r["distance_m"]), float(r["recorded_distance_m"])) for r in rows
            if r["distance_m"] and r["recorded_distance_m"]]
    assert len(both) > 50 and np.median([abs(a - b) for a, b in both]) < TOL_M


def test_pcm16_holds_16_bit_audio_exactly_and_warns_once_when_it_cannot(
        table_44k_path, tmp_path, caplog):
    import wave

    rng = np.random.default_rng(SEED + 4)
    pcm = [(rng.integers(-32768, 32768, 1024) / 32768.0).astype(np.float32) for _ in range(50)]
    odd = [np.full(1024, 0.1, np.float32), np.full(1024, 0.2, np.float32)]  # not k / 32768
    with SessionRecorder(tmp_path / "s16", sample_rate_hz=FS_HZ, config=CompanionConfig(),
                         table_path=table_44k_path, sample_format="pcm16") as rec:
        for i, b in enumerate(pcm + odd):
            rec.on_audio(i * 0.023, b, 0.5, 20.0)
    with wave.open(str(tmp_path / "s16" / "audio.wav")) as w:
        assert (w.getsampwidth(), w.getnchannels(), w.getframerate()) == (2, 1, FS_HZ)
    x, _ = read_wav(tmp_path / "s16" / "audio.wav")
    assert np.array_equal(x[:50 * 1024], np.concatenate(pcm))
    assert np.abs(x[50 * 1024:] - np.concatenate(odd)).max() <= 0.5 / 32768
    assert len([r for r in caplog.records if "not 16-bit" in r.getMessage()]) == 1
    assert json.loads((tmp_path / "s16" / "session.json").read_text())["end"]["lossy_blocks"] == 2


# ------------------------------------------------------------------ directories


def test_a_directory_that_holds_files_is_refused_and_left_alone(recorded, table_44k_path,
                                                                tmp_path):
    before = {p.name: p.read_bytes() for p in recorded.dir.iterdir()}
    with pytest.raises(UserError, match="already holds a recorded session") as exc:
        SessionRecorder(recorded.dir, sample_rate_hz=FS_HZ, config=CompanionConfig(),
                        table_path=table_44k_path)
    assert "\n" not in str(exc.value)
    assert {p.name: p.read_bytes() for p in recorded.dir.iterdir()} == before
    other = tmp_path / "notes"
    other.mkdir()
    (other / "todo.txt").write_text("keep me")
    with pytest.raises(UserError, match="already holds files"):
        SessionRecorder(other, sample_rate_hz=FS_HZ, config=CompanionConfig(),
                        table_path=table_44k_path)
    assert [p.name for p in other.iterdir()] == ["todo.txt"]
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(UserError, match="not a directory"):
        SessionRecorder(a_file, sample_rate_hz=FS_HZ, config=CompanionConfig(),
                        table_path=table_44k_path)
    # An empty directory is fine, and a missing one is made (with its parents).
    (tmp_path / "empty").mkdir()
    for d in (tmp_path / "empty", tmp_path / "new" / "deeper"):
        rec = SessionRecorder(d, sample_rate_hz=FS_HZ, config=CompanionConfig(),
                              table_path=table_44k_path)
        rec.close()
        assert (d / "session.json").exists()


def test_run_refuses_a_used_directory_with_one_line(recorded, table_44k_path, capsys):
    before = (recorded.dir / "audio.wav").stat()
    rc = main(["run", "--record", str(recorded.dir), "--audio", "null",
               "--link", f"sim://refused-{os.getpid()}", "--calibration", str(table_44k_path),
               "--duration-s", "0.1"])
    assert rc == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(recorded.dir) in line and "already holds a recorded session" in line
    after = (recorded.dir / "audio.wav").stat()
    assert (after.st_size, after.st_mtime_ns) == (before.st_size, before.st_mtime_ns)


# ------------------------------------------------------------------ corrupt sessions


def _corrupt(d: Path, case: str, t22: Path) -> list[str]:
    """Break the session copy ``d`` as ``case`` says; returns extra arguments."""
    if case == "no such directory":
        shutil.rmtree(d)
    elif case == "not a session":
        for p in d.iterdir():
            p.unlink()
    elif case == "session.json garbage":
        (d / "session.json").write_text("{not json")
    elif case == "session.json of something else":
        (d / "session.json").write_text('{"format": "something-else"}')
    elif case == "audio.wav missing":
        (d / "audio.wav").unlink()
    elif case == "audio.wav corrupt":
        (d / "audio.wav").write_bytes(b"RIFF\x00\x10\x00\x00WAVEfmt " + bytes(range(200)))
    elif case == "audio.wav of another rate":
        x, _ = read_wav(d / "audio.wav")
        write_wav(d / "audio.wav", x, 22050)
    elif case == "blocks.csv missing":
        (d / "blocks.csv").unlink()
    elif case == "blocks.csv with a gap":
        lines = (d / "blocks.csv").read_text().splitlines(keepends=True)
        row = lines[5].split(",")
        row[1] = str(int(row[1]) + 7)
        lines[5] = ",".join(row)
        (d / "blocks.csv").write_text("".join(lines))
    elif case == "blocks.csv not numbers":
        lines = (d / "blocks.csv").read_text().splitlines(keepends=True)
        lines[3] = "zero,one,two,three,four,five\n"
        (d / "blocks.csv").write_text("".join(lines))
    elif case == "table.npz missing":
        (d / "table.npz").unlink()
    elif case == "table of another rate":
        return ["--table", str(t22)]
    elif case == "bad setting":
        return ["--window-s", "0"]
    return []


CORRUPT = {
    "no such directory": "no such session directory",
    "not a session": "session.json: no such file",
    "session.json garbage": "not a readable session file",
    "session.json of something else": "not a session file",
    "audio.wav missing": "audio.wav: no such file",
    "audio.wav corrupt": "audio.wav: not a readable WAV file",
    "audio.wav of another rate": "is at 22050 Hz but session.json says 44100 Hz",
    "blocks.csv missing": "blocks.csv: no such file",
    "blocks.csv with a gap": "blocks.csv:6: block at frame",
    "blocks.csv not numbers": "blocks.csv:4: not numbers",
    "table.npz missing": "give --table PATH",
    "table of another rate": "calibrated at 22050 Hz but the audio is at 44100 Hz",
    "bad setting": "window_s",
}


@pytest.mark.parametrize("case", list(CORRUPT))
def test_corrupt_sessions_are_one_line_errors_exit_2(case, recorded, table_22k_single_path,
                                                     tmp_path, capsys):
    d = tmp_path / "copy"
    shutil.copytree(recorded.dir, d)
    extra = _corrupt(d, case, table_22k_single_path)
    assert main(["replay", str(d), *extra, "--csv", str(tmp_path / "out.csv")]) == 2
    captured = capsys.readouterr()
    assert CORRUPT[case] in one_error_line(captured.err)
    assert captured.out == "" and not (tmp_path / "out.csv").exists()


# ------------------------------------------------------------------ killed, disk errors


KILLED = """
    import os, signal, sys, time
    import numpy as np
    from companion.process.config import CompanionConfig
    from companion.process.record import SessionRecorder

    table, out, n_first, n_total = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    x = (np.random.default_rng(7).standard_normal(n_total * 1024) * 0.1).astype(np.float32)
    rec = SessionRecorder(out, sample_rate_hz=44100, config=CompanionConfig(), table_path=table)
    for i in range(n_total):
        if i == n_first:
            time.sleep(1.6)      # a header update (every 1 s) comes in this pause
        rec.on_audio(i * 1024 / 44100, x[i * 1024:(i + 1) * 1024], 0.5, 20.0)
    os.kill(os.getpid(), signal.SIGKILL)   # no close(): the run is killed
"""


def test_a_killed_recording_keeps_a_readable_wav_up_to_the_last_header_update(
        table_44k_path, tmp_path, capsys):
    out = tmp_path / "killed"
    n_first, n_total = 100, 160
    p = python(KILLED, table_44k_path, out, n_first, n_total)
    assert p.returncode == -9, p.stderr
    x_all = (np.random.default_rng(7).standard_normal(n_total * 1024) * 0.1).astype(np.float32)
    x, fs = read_wav(out / "audio.wav")
    assert fs == FS_HZ
    assert n_first * 1024 <= x.size <= n_total * 1024 and x.size % 1024 == 0
    assert np.array_equal(x, x_all[:x.size])
    assert json.loads((out / "session.json").read_text())["end"] is None
    rows = read_csv(out / "blocks.csv")
    assert len(rows) >= n_first
    # It replays up to where the WAV ends.
    assert main(["replay", str(out)]) == 0
    summary = capsys.readouterr().out
    assert f"{x.size // 1024} blocks" in summary


DISK_ERROR = """
    import json, logging, os, resource, signal, sys, time
    import numpy as np
    from companion.process.app import Companion
    from companion.process.audio import ArraySource
    from companion.process.config import CompanionConfig, merge
    from companion.process.record import SessionRecorder
    from companion.estimation.table import FreeFieldTable
    from mavlink_bridge import open_link

    errors = []
    class Keep(logging.Handler):
        def emit(self, record):
            if record.levelno >= logging.ERROR:
                errors.append(record.getMessage())
    logging.getLogger().addHandler(Keep())
    table_path, out, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
    table = FreeFieldTable.load(table_path)
    x = (np.random.default_rng(8).standard_normal(int(2.5 * 44100)) * 0.1).astype(np.float32)
    config = merge(CompanionConfig(), {"estimation": {"calibration": table_path}})
    rec = SessionRecorder(out, sample_rate_hz=44100, config=config, table_path=table_path)
    # From here on the kernel refuses to grow any file past `limit` bytes (EFBIG), as a
    # full disk would refuse it (ENOSPC).
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    with open_link("sim://disk-full", source_system=1) as link:
        c = Companion(config, table, ArraySource(x, 44100, realtime=True), link, recorder=rec)
        t0 = time.monotonic()
        c.run()
        wall = time.monotonic() - t0
    rec.close()
    print(json.dumps({"frames": c.stats.audio_frames, "updates": c.stats.updates, "wall_s": wall,
                      "errors": errors, "recording": rec.recording,
                      "stop_reason": rec.stop_reason}))
"""


def test_a_disk_error_stops_the_recording_with_one_error_not_the_companion(
        table_44k_path, tmp_path):
    out = tmp_path / "full"
    limit = 300_000                                   # 1.7 s of float32 audio
    p = python(DISK_ERROR, table_44k_path, out, limit)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    n = int(2.5 * FS_HZ)
    assert r["frames"] == n                           # the companion read all its audio
    assert r["updates"] == (n - 2048) // 1024 + 1     # ... and estimated all of it
    assert r["wall_s"] < 2.5 + 0.5                    # at real time, not slowed
    assert len(r["errors"]) == 1 and "recording stopped" in r["errors"][0], r["errors"]
    assert "File too large" in r["errors"][0] and not r["recording"]
    # Valid up to the last header update (about 1 s in), the samples as they came.
    x, fs = read_wav(out / "audio.wav")
    assert 0.5 * FS_HZ <= x.size <= limit // 4
    x_all = (np.random.default_rng(8).standard_normal(n) * 0.1).astype(np.float32)
    assert np.array_equal(x, x_all[:x.size])
    info = json.loads((out / "session.json").read_text())
    assert "File too large" in info["end"]["stopped_early"]


# ------------------------------------------------------------------ end to end


def test_run_record_then_replay_end_to_end(table_44k_path, tmp_path):
    wav = tmp_path / "wall.wav"
    write_wav(wav, render_recording(FS_HZ, 3.5, 0.5, 0.4, seed=SEED + 2), FS_HZ)
    session = tmp_path / "flight"
    port = free_udp_port()
    # On the ground (no take-off): the WAV's throttle is the hover's, not a climb's.
    sim = subprocess.Popen([sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{port}",
                            "--arm", "--spin-up", "0", "-q", "--seed", str(SEED + 3),
                            "--takeoff-m", "0"],
                           cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, env=_env())
    try:
        # The companion runs for a fixed 3.2 s: start it once the simulator speaks (its
        # start-up, scipy's import above all, takes seconds on a loaded machine).
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", port))
            probe.settimeout(30.0)
            probe.recvfrom(4096)
        run = subprocess.run([sys.executable, "-m", "companion", "run", "--record", str(session),
                              "--audio", f"wav:{wav}", "--link", f"udpin:127.0.0.1:{port}",
                              "--calibration", str(table_44k_path), "--duration-s", "3.2"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60, env=_env(),
                             stdin=subprocess.DEVNULL)
    finally:
        stop_process(sim)
    assert run.returncode == 0, run.stderr
    assert "Traceback" not in run.stderr
    info = json.loads((session / "session.json").read_text())
    assert info["end"] is not None and info["audio"]["sample_format"] == "float32"
    readings = [json.loads(line)["fields"] for line in
                (session / "messages.jsonl").read_text().splitlines()
                if '"DistanceSensor"' in line]
    in_range = [f for f in readings if f["current_distance_cm"] <= f["max_distance_cm"]]
    assert len(in_range) >= 20
    assert abs(np.median([f["current_distance_cm"] for f in in_range]) - 40) <= 1
    duties = {r["duty"] for r in read_csv(session / "blocks.csv")} - {""}
    assert len(duties) >= 2                     # the sim's throttle wanders (whole per cent)
    out = tmp_path / "replay.csv"
    rep = subprocess.run([sys.executable, "-m", "companion", "replay", str(session),
                          "--csv", str(out)], cwd=ROOT, capture_output=True, text=True,
                         timeout=60, env=_env(), stdin=subprocess.DEVNULL)
    assert rep.returncode == 0, rep.stderr
    n = len(read_csv(session / "estimates.csv"))
    assert n > 100
    assert f"identical to the recording: {n} of {n} matched updates" in rep.stdout, rep.stdout
    assert all(r["distance_m"] == r["recorded_distance_m"] for r in read_csv(out))
    assert not math.isnan(float(rep.stdout.split("speed: ")[1].split("x")[0]))
