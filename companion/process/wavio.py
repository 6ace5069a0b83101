"""Reading WAV files and throttle logs into arrays, with one-line errors.

16-, 24- and 32-bit integer and 32/64-bit float WAV files at any sample rate, mono or
one chosen channel, are read through ``scipy.io.wavfile`` and returned as float32 at
full scale 1.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from companion.errors import AudioFormatError, InputFileError

log = logging.getLogger(__name__)


def read_wav(path, channel: int | None = None) -> tuple[np.ndarray, int]:
    """Read a WAV file.

    Parameters
    ----------
    path : str or Path
    channel : int, optional
        Channel to use, counted from 0. By default channel 0, with a warning when the
        file has more than one.

    Returns
    -------
    samples : ndarray, shape (n,), float32
        Full scale 1.
    sample_rate_hz : int
    """
    path = Path(path)
    if not path.exists():
        raise InputFileError(f"{path}: no such file")
    if path.is_dir():
        raise InputFileError(f"{path}: is a directory, not a WAV file")
    try:
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read ({_one_line(exc)})") from exc
    if len(head) < 12 or head[:4] not in (b"RIFF", b"RIFX", b"RF64") or head[8:12] != b"WAVE":
        raise InputFileError(f"{path}: not a WAV file (no RIFF/WAVE header)")
    rate_data = _read_plain_pcm16(path)
    rate, data = rate_data if rate_data is not None else _read_with_scipy(path)
    return _to_float(path, rate, data, channel)


def _read_plain_pcm16(path: Path):
    """Complete 16-bit PCM files, the common case, through the standard library's
    ``wave``: it imports in a millisecond where ``scipy.io`` takes a quarter of a
    second, which is most of the start-up of ``companion estimate``. Anything else
    (float, 24/32-bit, extensible headers, truncated files) returns None."""
    import wave

    try:
        with wave.open(str(path), "rb") as w:
            if w.getsampwidth() != 2 or w.getcomptype() != "NONE":
                return None
            n, channels, rate = w.getnframes(), w.getnchannels(), w.getframerate()
            raw = w.readframes(n)
    except Exception:      # noqa: BLE001 - any trouble: scipy reads it, or says why not
        return None
    if len(raw) != n * channels * 2:
        return None   # truncated: scipy reads what is there and says so
    data = np.frombuffer(raw, dtype="<i2")
    return rate, data.reshape(-1, channels) if channels > 1 else data


def _read_with_scipy(path: Path):
    import warnings

    from scipy.io import wavfile  # scipy.io is slow to import: only when needed

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", wavfile.WavFileWarning)
            rate, data = wavfile.read(path)
    except Exception as exc:     # noqa: BLE001 - a damaged header makes scipy's parser
        # raise anything (struct.error, ZeroDivisionError, RuntimeError, UnboundLocalError
        # were all found by tests/test_file_fuzz.py): every one is a file it cannot read.
        raise InputFileError(f"{path}: not a readable WAV file ({_one_line(exc)})") from exc
    for w in caught:
        # A truncated file (a recording cut short) is read up to where it ends; say so.
        # Unknown metadata chunks are harmless.
        text = _one_line(w.message)
        if "not understood" in text:
            log.debug("%s: %s", path, text)
        else:
            log.warning("%s: %s", path, text)
    return rate, data


def _to_float(path: Path, rate: int, data: np.ndarray, channel: int | None):
    if data.ndim == 2:
        if channel is None:
            if data.shape[1] > 1:
                log.warning("%s has %d channels; using channel 0 (choose with --channel)",
                            path, data.shape[1])
            channel = 0
        if not 0 <= channel < data.shape[1]:
            raise AudioFormatError(f"{path}: has {data.shape[1]} channel(s); channel {channel} "
                                   "does not exist (channels count from 0)")
        data = data[:, channel]
    elif channel not in (None, 0):
        raise AudioFormatError(f"{path}: is mono; channel {channel} does not exist")
    if data.dtype == np.uint8:
        x = (data.astype(np.float32) - 128.0) / 128.0
    elif data.dtype.kind == "i":
        x = data.astype(np.float32) / float(-np.iinfo(data.dtype).min)
    elif data.dtype.kind == "f":
        x = data.astype(np.float32)
    else:
        raise AudioFormatError(f"{path}: unsupported sample type {data.dtype}")
    if x.size == 0:
        raise AudioFormatError(f"{path}: holds no samples")
    return x, int(rate)


def read_duty_log(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a throttle log: CSV rows ``t_s,duty`` (a header line is allowed).

    Returns
    -------
    t_s : ndarray, shape (n,)
        Strictly increasing times, s.
    duty : ndarray, shape (n,)
        Throttle in [0, 1].
    """
    return _read_time_log(path, "duty log", "duty", lambda d: 0.0 <= d <= 1.0, "outside [0, 1]")


def read_height_log(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a height log: CSV rows ``t_s,height_m`` (the microphone above the floor, m;
    a header line is allowed).

    Returns
    -------
    t_s : ndarray, shape (n,)
        Strictly increasing times, s.
    height_m : ndarray, shape (n,)
        Heights, m (> 0).
    """
    return _read_time_log(path, "height log", "height_m", lambda h: 0.0 < h <= 100.0,
                          "outside (0, 100] m")


def _read_time_log(path, what: str, column: str, ok, out_of_range: str):
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputFileError(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: unreadable {what} ({exc})") from exc
    times, values = [], []
    seen_header = False
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if len(row) < 2:
            raise InputFileError(f"{path}:{lineno}: expected 't_s,{column}', got {','.join(row)!r}")
        try:
            t, v = float(row[0]), float(row[1])
        except ValueError:
            if not times and not seen_header and not _is_number(row[0]):
                seen_header = True
                continue  # a header such as "t_s,duty" before the first numbers
            raise InputFileError(f"{path}:{lineno}: not numbers: {','.join(row)!r}") from None
        if not (np.isfinite(t) and np.isfinite(v)):
            raise InputFileError(f"{path}:{lineno}: not finite: {','.join(row)!r}")
        if not ok(v):
            raise InputFileError(f"{path}:{lineno}: {column} {v} {out_of_range}")
        if times and t <= times[-1]:
            raise InputFileError(f"{path}:{lineno}: times must increase ({t} after {times[-1]})")
        times.append(t)
        values.append(v)
    if not times:
        raise InputFileError(f"{path}: no 't_s,{column}' rows")
    return np.array(times), np.array(values)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def duty_at(times_s: np.ndarray, log_t_s: np.ndarray, log_duty: np.ndarray) -> np.ndarray:
    """Throttle at sample times from a log: the latest logged value (zero-order hold,
    as an autopilot's messages arrive); NaN before the first entry."""
    idx = np.searchsorted(log_t_s, times_s, side="right") - 1
    out = log_duty[np.clip(idx, 0, None)].astype(float)
    out[idx < 0] = np.nan
    return out
