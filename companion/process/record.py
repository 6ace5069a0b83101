"""Flight-session recording: ``companion run --record DIR``.

A :class:`SessionRecorder` is the :class:`~companion.process.app.Recorder` that
``companion run --record DIR`` hands to the loop. It keeps exactly what the
estimator saw, so that ``companion replay DIR`` (:mod:`companion.process.replay`) can run
the estimator again, offline and as fast as the CPU allows, and get the same
estimates bit for bit -- or try another method or other settings on a real flight.

Layout of DIR
-------------
``session.json``
    Written at the start and rewritten at :meth:`SessionRecorder.close`: ``format``
    (``acoustic-wall-session``), ``format_version`` (1), ``start_utc``, ``software``
    (package and version), ``sample_rate_hz``, ``audio`` (file, ``sample_format``),
    ``estimator`` (``method`` and every setting, with the temperature the estimator
    was made with), ``table`` (``file``: the copy ``table.npz`` in DIR, and
    ``source_path``: the table the run used), ``time`` (what ``t_s`` means), the whole
    ``config`` snapshot, and at close ``end`` (``end_utc``, counts, and
    ``stopped_early``: why the recording stopped before the run did, or null). A
    session whose ``end`` is null was not closed (the process was killed).
``table.npz``
    A byte copy of the free-field table the run used.
``audio.wav``
    The exact samples the estimator saw, one channel, streamed to disk as they
    arrive. Two formats, both lossless for the source they are chosen for
    (``companion run`` chooses):

    * 16-bit PCM (``sample_format="pcm16"``) for the microphone and stdin: they
      deliver 16-bit samples, ``int16 / 32768`` in float32, which 16-bit PCM holds
      exactly at half the disk of float (88 kB/s at 44.1 kHz, 0.32 GB per hour). A
      block that is not exactly 16-bit (a driver of one's own) is rounded, with one
      warning: its replay is no longer exact.
    * 32-bit float (``"float32"``, the default here) for everything else (WAV files
      may be 24-bit or float): it holds every float32 sample the estimator can see,
      at 176 kB/s, far below what an SD card writes.

    The RIFF sizes in the header are brought up to date every ``header_period_s``
    (1 s) and at close, after the data they count has been handed to the OS: a
    process killed at any moment leaves a valid WAV holding everything up to the last
    header update (readers stop at the sizes the header gives).
``blocks.csv``
    One row per audio block as the loop read it: ``t_s``, ``first_frame`` (its first
    sample in ``audio.wav``), ``n_frames``, ``duty`` (the throttle it was estimated
    with; empty: unknown), ``temperature_c`` (the air temperature in effect),
    ``new_estimator`` (1 where the estimator started afresh: the first block, and
    after the audio was lost and reopened). Replays feed the estimator these very
    blocks: the same boundaries, throttle and temperature.
``estimates.csv``
    One row per estimate: ``t_s`` (of the block that completed it), ``frame`` (the
    newest sample it used, in ``audio.wav``), ``distance_m`` (empty: no confident
    estimate), ``quality``, ``std_m``, ``reason``, ``velocity_m_s``. Floats are
    written with ``repr``, so they read back exactly.
``messages.jsonl``
    One JSON object per message handed to the link: ``{"t_s": ..., "type":
    "DistanceSensor", "fields": {...}}`` (the :mod:`mavlink_bridge.messages`
    dataclass's fields; tuples as lists).
``hold.csv``
    One row per wall-hold update while engaged (none when wall-hold never engaged):
    ``t_s``, ``state`` (the controller's :class:`~companion.control.wallhold.HoldState`),
    ``velocity_m_s`` (the velocity along the sensor axis it asked for, toward the wall;
    empty: nothing; a setpoint goes out at ``wallhold.rate_hz``, so not every row is
    sent), ``error_m`` (distance minus set distance), its terms ``p_m_s``, ``i_m_s``,
    ``d_m_s``, ``ff_m_s`` and ``dist_m_s`` (:class:`~companion.control.wallhold.Command`),
    ``saturated`` (0/1), and what it was given of the vehicle's motion from the
    autopilot: ``vehicle_velocity_m_s`` (toward the wall) and ``vehicle_position_m``
    (along the axis, from an arbitrary origin); empty: unknown. What a wall-hold on a
    real autopilot did, term by term, without re-running it.

``t_s`` everywhere is seconds of the companion's clock since the first event the
recorder was told about (within milliseconds of ``start_utc``).

Cost and faults
---------------
The loop's hooks only append to a deque (no lock, no system call, no formatting);
a writer thread formats and writes in batches every ``drain_period_s`` and brings
the WAV header up to date. Any I/O error (disk full, a removed card), a disk that
falls more than ``max_backlog_s`` behind, or a bug in the recorder stops the
recording with one error in the log; the files keep what was written, and the
companion runs on undisturbed.
"""

from __future__ import annotations

import collections
import csv
import json
import logging
import os
import shutil
import struct
import threading
import time
from dataclasses import asdict, fields, is_dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from companion.process.app import Recorder
from companion.errors import UserError

log = logging.getLogger(__name__)

FORMAT = "acoustic-wall-session"
FORMAT_VERSION = 1
SESSION_FILE = "session.json"
TABLE_FILE = "table.npz"
AUDIO_FILE = "audio.wav"
BLOCKS_FILE = "blocks.csv"
ESTIMATES_FILE = "estimates.csv"
MESSAGES_FILE = "messages.jsonl"
HOLD_FILE = "hold.csv"
HOLD_COLUMNS = ("t_s", "state", "velocity_m_s", "error_m", "p_m_s", "i_m_s", "d_m_s",
                "ff_m_s", "dist_m_s", "saturated", "vehicle_velocity_m_s",
                "vehicle_position_m")
BLOCK_COLUMNS = ("t_s", "first_frame", "n_frames", "duty", "temperature_c", "new_estimator")
#: Written after :data:`BLOCK_COLUMNS` (optional when read: sessions recorded before it):
#: the rate of change of the distance the estimator was told to expect (the vehicle's
#: own velocity along the sensor axis), m/s, empty for none.
BLOCK_HINT_COLUMN = "rate_hint_m_s"
#: Written after the hint (optional when read): the microphone's height above the floor
#: the estimator was told (``DefaultEstimator.set_height``), its spread and rate, empty
#: for none.
BLOCK_HEIGHT_COLUMNS = ("height_m", "height_std_m", "height_rate_m_s")
ESTIMATE_COLUMNS = ("t_s", "frame", "distance_m", "quality", "std_m", "reason", "velocity_m_s")
SAMPLE_FORMATS = ("float32", "pcm16")

_WAVE_FORMAT_PCM = 1
_WAVE_FORMAT_IEEE_FLOAT = 3
#: The RIFF sizes are 32-bit: stop before the data chunk outgrows them.
_MAX_DATA_BYTES = 0xFFFFFFFF - 1024

_AUDIO, _ESTIMATE, _SENT, _RESET, _HOLD = range(5)


def _utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_json_default) + "\n")
    os.replace(tmp, path)


def _num(value) -> str:
    """A CSV cell that reads back exactly: ``repr`` of the float, empty for None."""
    return "" if value is None else repr(float(value))


def _json_default(value):
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if is_dataclass(value):
        return asdict(value)
    return str(value)


class _Wav:
    """A mono WAV written as a stream; :meth:`sync` makes the header count what has
    been written so far. ``format_`` is ``"float32"`` or ``"pcm16"``."""

    def __init__(self, path: Path, sample_rate_hz: int, format_: str):
        self.format = format_
        self.bytes_per_frame = 4 if format_ == "float32" else 2
        if format_ == "float32":
            # fmt with cbSize 0, and the fact chunk non-PCM formats carry.
            fmt = struct.pack("<HHIIHHH", _WAVE_FORMAT_IEEE_FLOAT, 1, sample_rate_hz,
                              4 * sample_rate_hz, 4, 32, 0)
            tail = b"fact" + struct.pack("<II", 4, 0)
        else:
            fmt = struct.pack("<HHIIHH", _WAVE_FORMAT_PCM, 1, sample_rate_hz,
                              2 * sample_rate_hz, 2, 16)
            tail = b""
        head = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + tail
        self._riff_base = len(head) + 8            # RIFF size = this + data bytes
        self._fact_at = 12 + 8 + len(fmt) + 8 if tail else None
        self._data_size_at = 12 + len(head) - 4 + 4
        header = b"RIFF" + struct.pack("<I", self._riff_base) + head + b"data" + \
            struct.pack("<I", 0)
        self.header_bytes = len(header)
        self._file = open(path, "xb", buffering=1 << 16)
        self._file.write(header)
        self._file.flush()
        self.frames = 0            # handed to the file object
        self.synced_frames = 0     # counted by the header on disk

    def write(self, samples: np.ndarray) -> None:
        self._file.write(samples)
        self.frames += samples.size

    def sync(self) -> None:
        """Flush the data to the OS, then rewrite the sizes (never the other way round:
        the header must not count bytes that are not in the file)."""
        self._file.flush()
        n = self.frames
        if n == self.synced_frames:
            return
        data = n * self.bytes_per_frame
        fd = self._file.fileno()
        os.pwrite(fd, struct.pack("<I", self._riff_base + data), 4)
        if self._fact_at is not None:
            os.pwrite(fd, struct.pack("<I", n), self._fact_at)
        os.pwrite(fd, struct.pack("<I", data), self._data_size_at)
        self.synced_frames = n

    def close(self) -> None:
        try:
            self.sync()
        finally:
            self._file.close()


class SessionRecorder(Recorder):
    """Records a companion run into a directory (see the module docstring).

    Parameters
    ----------
    directory : str or Path
        Created if missing; an existing one must be empty (nothing is overwritten).
    sample_rate_hz : float
        Of the audio source (whole hertz, as a WAV header holds it).
    config : CompanionConfig
        The run's configuration (snapshot, method and estimator settings).
    table_path : str or Path
        The free-field table the run uses; copied into the directory.
    sample_format : {"float32", "pcm16"}
        Of ``audio.wav``: float32 keeps any input exactly, pcm16 16-bit input.
    header_period_s : float
        How often the files are flushed and the WAV header brought up to date, s.
    drain_period_s : float
        How often the writer thread writes what the loop handed it, s.
    max_backlog_s : float
        The recording stops (one error) when the writer falls this far behind.

    Raises
    ------
    UserError
        One line: the directory holds files already, cannot be created or written,
        or the table cannot be copied.
    """

    def __init__(self, directory, *, sample_rate_hz: float, config, table_path,
                 sample_format: str = "float32", header_period_s: float = 1.0,
                 drain_period_s: float = 0.2, max_backlog_s: float = 30.0):
        if sample_format not in SAMPLE_FORMATS:
            raise ValueError(f"sample_format must be one of {SAMPLE_FORMATS}, "
                             f"got {sample_format!r}")
        rate = int(round(sample_rate_hz))
        if not (rate > 0 and abs(rate - sample_rate_hz) < 1e-6):
            raise UserError(f"recording: sample rate {sample_rate_hz!r} Hz is not a whole "
                            "number of hertz (a WAV header cannot hold it)")
        self.directory = Path(directory)
        self.sample_rate_hz = rate
        self.sample_format = sample_format
        self.header_period_s = float(header_period_s)
        self.drain_period_s = float(drain_period_s)
        # Items per second: a block, an estimate, a message or two and (wall-hold
        # engaged) a hold row per block.
        blocks_per_s = rate / max(1, config.audio.block_frames)
        self._max_pending = int(max(1000, 5 * blocks_per_s * max_backlog_s))
        self._pending: collections.deque = collections.deque()
        self._stopped = False          # the hooks accept no more data (closing, or failed)
        self._closed = False
        self._stop_reason: str | None = None
        self._lossy_blocks = 0
        self._t_origin: float | None = None
        self._counts = {"blocks": 0, "estimates": 0, "messages": 0, "hold": 0}
        self._next_new_estimator = True
        self._estimator_origin = 0     # first frame of the current estimator
        self._field_names: dict[type, tuple[str, ...]] = {}
        self._files: list = []
        self._wav: _Wav | None = None
        _prepare_directory(self.directory)
        method = config.estimation.method
        settings = replace(config.estimation.settings,
                           temperature_c=config.temperature.temperature_c)
        self._session = {
            "format": FORMAT, "format_version": FORMAT_VERSION,
            "start_utc": _utc_now(),
            "software": {"package": "acoustic-wall-companion", "version": _version()},
            "sample_rate_hz": rate,
            "audio": {"file": AUDIO_FILE, "sample_format": sample_format,
                      "source": config.audio.source},
            "estimator": {"method": method, "settings": asdict(settings)},
            "table": {"file": TABLE_FILE, "source_path": str(Path(table_path).resolve())},
            "time": "t_s: seconds of the companion's clock since the first recorded event",
            "files": {"blocks": {"file": BLOCKS_FILE, "columns": list(BLOCK_COLUMNS)},
                      "estimates": {"file": ESTIMATES_FILE, "columns": list(ESTIMATE_COLUMNS)},
                      "messages": {"file": MESSAGES_FILE},
                      "hold": {"file": HOLD_FILE, "columns": list(HOLD_COLUMNS)}},
            "config": asdict(config),
            "end": None,
        }
        try:
            shutil.copyfile(table_path, self.directory / TABLE_FILE)
            _write_json_atomic(self.directory / SESSION_FILE, self._session)
            self._wav = _Wav(self.directory / AUDIO_FILE, rate, sample_format)
            self._blocks_f = self._open_text(BLOCKS_FILE)
            self._estimates_f = self._open_text(ESTIMATES_FILE)
            self._messages_f = self._open_text(MESSAGES_FILE)
            self._hold_f = self._open_text(HOLD_FILE)
            self._hold_csv = csv.writer(self._hold_f, lineterminator="\n")
            self._hold_csv.writerow(HOLD_COLUMNS)
            self._blocks_csv = csv.writer(self._blocks_f, lineterminator="\n")
            self._estimates_csv = csv.writer(self._estimates_f, lineterminator="\n")
            self._blocks_csv.writerow(BLOCK_COLUMNS + (BLOCK_HINT_COLUMN,) + BLOCK_HEIGHT_COLUMNS)
            self._estimates_csv.writerow(ESTIMATE_COLUMNS)
        except OSError as exc:
            self._close_files()
            raise UserError(f"recording into {self.directory}: cannot write "
                            f"({_one_line(exc)})") from exc
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._writer, name="session-recorder",
                                        daemon=True)
        self._thread.start()
        log.info("recording the session into %s (%s WAV at %d Hz)", self.directory,
                 sample_format, rate)

    def _open_text(self, name: str):
        f = open(self.directory / name, "x", buffering=1 << 16, newline="", encoding="utf-8")
        self._files.append(f)
        return f

    # ------------------------------------------------------------ loop's hooks
    # These run in the companion's loop: an append to a deque, nothing more.
    def on_audio(self, t_s, block, duty, temperature_c, rate_hint_m_s=None,
                 height=None) -> None:
        if not self._stopped:
            # A copy: a capture driver may reuse its buffer.
            self._pending.append((_AUDIO, t_s, np.array(block, dtype=np.float32),
                                  duty, temperature_c, rate_hint_m_s, height))
            if len(self._pending) > self._max_pending:
                self._fail("the disk does not keep up with the audio")

    def on_estimate(self, t_s, estimate) -> None:
        if not self._stopped:
            self._pending.append((_ESTIMATE, t_s, estimate))

    def on_sent(self, t_s, message) -> None:
        if not self._stopped:
            self._pending.append((_SENT, t_s, message))

    def on_hold(self, t_s, output) -> None:
        if not self._stopped:
            self._pending.append((_HOLD, t_s, output))

    def on_reset(self, t_s) -> None:
        """The estimator was made afresh (the audio was lost and came back): the next
        block starts a new estimator in replays too."""
        if not self._stopped:
            self._pending.append((_RESET, t_s))

    # ------------------------------------------------------------ state
    @property
    def recording(self) -> bool:
        """False once the recording stopped (closed, or an error)."""
        return not self._stopped

    @property
    def stop_reason(self) -> str | None:
        """Why the recording stopped before :meth:`close`, or None."""
        return self._stop_reason

    def _fail(self, reason: str) -> None:
        if self._stop_reason is not None:
            return
        self._stopped = True
        self._stop_reason = reason
        self._pending.clear()
        log.error("recording stopped: %s; %s keeps the session up to here (the companion "
                  "runs on)", reason, self.directory)

    # ------------------------------------------------------------ writer thread
    def _writer(self) -> None:
        next_sync_s = time.monotonic() + self.header_period_s
        while True:
            closing = self._closing.wait(self.drain_period_s)
            try:
                self._drain()
                if closing or time.monotonic() >= next_sync_s:
                    self._sync()
                    next_sync_s = time.monotonic() + self.header_period_s
            except Exception as exc:  # noqa: BLE001 - I/O errors and bugs alike: stop recording
                self._fail(f"{type(exc).__name__}: {_one_line(exc)}")
            if closing or self._stop_reason is not None:
                return

    def _drain(self) -> None:
        pending = self._pending
        while self._stop_reason is None:
            try:
                item = pending.popleft()
            except IndexError:      # empty (or cleared by _fail in the loop's thread)
                break
            kind, t_s = item[0], item[1]
            if self._t_origin is None:
                self._t_origin = t_s
            t_rel = t_s - self._t_origin
            if kind == _AUDIO:
                self._write_block(t_rel, item[2], item[3], item[4], item[5], item[6])
            elif kind == _ESTIMATE:
                e = item[2]
                frame = self._estimator_origin + int(round(e.t_s * self.sample_rate_hz))
                self._estimates_csv.writerow((t_rel, frame, e.distance_m, e.quality, e.std_m,
                                              e.reason, e.velocity_m_s))
                self._counts["estimates"] += 1
            elif kind == _SENT:
                self._write_message(t_rel, item[2])
            elif kind == _HOLD:
                self._write_hold(t_rel, item[2])
            else:
                self._next_new_estimator = True

    def _write_block(self, t_rel: float, block: np.ndarray, duty, temperature_c,
                     rate_hint_m_s=None, height=None) -> None:
        wav = self._wav
        if (wav.frames + block.size) * wav.bytes_per_frame > _MAX_DATA_BYTES:
            self._fail("audio.wav reached the 4 GB limit of a WAV file")
            return
        first = wav.frames
        if self.sample_format == "float32":
            wav.write(block.astype("<f4", copy=False))
        else:
            scaled = block * np.float32(32768.0)
            pcm = np.clip(np.rint(np.nan_to_num(scaled, posinf=32767.0, neginf=-32768.0)),
                          -32768, 32767)
            if not np.array_equal(pcm, scaled):
                self._lossy_blocks += 1
                if self._lossy_blocks == 1:
                    log.warning("recording: the audio is not 16-bit; audio.wav rounds it "
                                "(replays will not be exact; record float32)")
            wav.write(pcm.astype("<i2"))
        if self._next_new_estimator:
            self._estimator_origin = first
        self._blocks_csv.writerow((t_rel, first, block.size, duty, temperature_c,
                                   int(self._next_new_estimator),
                                   _num(rate_hint_m_s),
                                   *(("", "", "") if height is None
                                     else (_num(v) for v in height))))
        self._next_new_estimator = False
        self._counts["blocks"] += 1

    def _write_message(self, t_rel: float, message) -> None:
        cls = type(message)
        names = self._field_names.get(cls)
        if names is None:
            names = self._field_names[cls] = tuple(f.name for f in fields(message)) \
                if is_dataclass(message) else ()
        body = {n: getattr(message, n) for n in names} if names else {"repr": repr(message)}
        self._messages_f.write(json.dumps({"t_s": t_rel, "type": cls.__name__, "fields": body},
                                          default=_json_default) + "\n")
        self._counts["messages"] += 1

    def _write_hold(self, t_rel: float, output) -> None:
        c = output.command
        self._hold_csv.writerow((t_rel, c.state.value, _num(c.velocity_m_s), _num(c.error_m),
                                 _num(c.p_m_s), _num(c.i_m_s), _num(c.d_m_s), _num(c.ff_m_s),
                                 _num(c.dist_m_s), int(c.saturated),
                                 _num(output.vehicle_velocity_m_s),
                                 _num(output.vehicle_position_m)))
        self._counts["hold"] += 1

    def _sync(self) -> None:
        # The CSV files first: a block row may then be ahead of the WAV header after a
        # kill, never the WAV ahead of its rows (replays stop at the WAV's end).
        for f in self._files:
            f.flush()
        self._wav.sync()

    # ------------------------------------------------------------ close
    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is pending, bring the WAV header up to date, close the files and
        complete ``session.json``. Idempotent; never raises (errors are logged)."""
        if self._closed:
            return
        self._closed = True
        self._stopped = True            # what comes after close is not recorded
        self._closing.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("recording: the disk did not take the last data within %.0f s; "
                      "%s may miss the end of the session", timeout_s, self.directory)
            return
        self._close_files()
        wav = self._wav
        self._session["end"] = {
            "end_utc": _utc_now(),
            "frames": wav.synced_frames if wav is not None else 0,
            "seconds": (wav.synced_frames if wav is not None else 0) / self.sample_rate_hz,
            **self._counts,
            "lossy_blocks": self._lossy_blocks,
            "stopped_early": self._stop_reason,
        }
        try:
            _write_json_atomic(self.directory / SESSION_FILE, self._session)
        except OSError as exc:
            log.log(logging.DEBUG if self._stop_reason is not None else logging.ERROR,
                    "recording: cannot complete %s (%s)", SESSION_FILE, _one_line(exc))
        log.info("recorded %.1f s of audio, %d estimates and %d messages into %s",
                 self._session["end"]["seconds"], self._counts["estimates"],
                 self._counts["messages"], self.directory)

    def _close_files(self) -> None:
        # After a failure the error was logged once already: the same again is noise.
        level = logging.DEBUG if self._stop_reason is not None else logging.ERROR
        for f in self._files:
            try:
                f.close()
            except OSError as exc:
                log.log(level, "recording: cannot close %s (%s)", f.name, _one_line(exc))
        self._files = []
        if self._wav is not None:
            try:
                self._wav.close()
            except (OSError, ValueError) as exc:
                log.log(level, "recording: cannot finish %s (%s)", AUDIO_FILE, _one_line(exc))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _prepare_directory(path: Path) -> None:
    """An empty or new directory, or a one-line UserError (nothing is touched)."""
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise UserError(f"recording directory {path}: exists and is not a directory")
        try:
            busy = next(path.iterdir(), None) is not None
        except OSError as exc:
            raise UserError(f"recording directory {path}: cannot read it ({_one_line(exc)})"
                            ) from exc
        if busy:
            what = "a recorded session" if (path / SESSION_FILE).exists() else "files"
            raise UserError(f"recording directory {path} already holds {what}; give a new or "
                            "empty directory (nothing was overwritten)")
        return
    try:
        path.mkdir(parents=True)
    except OSError as exc:
        raise UserError(f"recording directory {path}: cannot create it ({_one_line(exc)})"
                        ) from exc


def _version() -> str:
    try:
        from importlib.metadata import version
        return version("acoustic-wall-companion")
    except Exception:  # noqa: BLE001 - not installed: the source tree's own
        from companion import __version__
        return __version__


def session_is_closed(directory) -> bool:
    """True when the session in ``directory`` was closed (not killed mid-run)."""
    try:
        info = json.loads((Path(directory) / SESSION_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and info.get("end") is not None


__all__ = ["SessionRecorder", "session_is_closed", "FORMAT", "FORMAT_VERSION",
           "AUDIO_FILE", "BLOCKS_FILE", "ESTIMATES_FILE", "MESSAGES_FILE", "SESSION_FILE",
           "TABLE_FILE", "BLOCK_COLUMNS", "ESTIMATE_COLUMNS", "SAMPLE_FORMATS"]
