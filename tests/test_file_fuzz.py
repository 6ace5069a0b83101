"""Property-based fuzzing of the file readers: a WAV file or a calibration table cut
anywhere or with bytes changed gives samples / a table, or our one-line error, never
another exception (a WAV cut inside its header once gave "internal error ... unpack
requires a buffer of 16 bytes")."""

from __future__ import annotations

import io
import tempfile
import wave
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.errors import CompanionError, TableError
from companion.estimation.table import FreeFieldTable
from companion.process.wavio import read_wav

FUZZ = settings(max_examples=200, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _pcm16_wav(n: int = 400, rate: int = 22050) -> bytes:
    buf = io.BytesIO()
    with wave.open(buf, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes((np.sin(np.arange(n) * 0.1) * 2e4).astype("<i2").tobytes())
    return buf.getvalue()


def _float_wav(n: int = 400, rate: int = 48000) -> bytes:
    from scipy.io import wavfile

    buf = io.BytesIO()
    wavfile.write(buf, rate, np.sin(np.arange(n) * 0.1).astype(np.float32))
    return buf.getvalue()


WAVS = {"pcm16": _pcm16_wav(), "float32": _float_wav()}


def _damage(data: bytes, cut: int, flips: list[tuple[int, int]]) -> bytes:
    out = bytearray(data[:cut])
    for where, value in flips:
        if out:
            out[where % len(out)] = value
    return bytes(out)


def _read(data: bytes, suffix: str, reader):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"fuzz{suffix}"
        path.write_bytes(data)
        return reader(path)


flips = st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4)


@FUZZ
@given(kind=st.sampled_from(sorted(WAVS)), cut=st.integers(0, 900), flips=flips)
def test_a_damaged_wav_gives_samples_or_our_error(kind, cut, flips):
    data = _damage(WAVS[kind], cut, flips)
    try:
        samples, rate = _read(data, ".wav", read_wav)
    except CompanionError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    assert samples.dtype == np.float32 and samples.ndim == 1 and rate > 0


@FUZZ
@given(cut=st.integers(0, 1 << 16), flips=flips)
def test_a_damaged_table_gives_a_table_or_our_error(table_22k_single_path, cut, flips):
    original = Path(table_22k_single_path).read_bytes()
    data = _damage(original, min(cut, len(original)), flips)
    try:
        table = _read(data, ".npz", FreeFieldTable.load)
    except CompanionError as exc:
        assert "\n" not in str(exc) and str(exc)
        return
    assert table.sample_rate_hz > 0


def test_an_array_header_cut_inside_its_dict_is_a_corrupt_table(tmp_path):
    # Found by the fuzzer above: numpy parses the header with tokenize, whose error on
    # an unterminated dict is neither a ValueError nor an OSError.
    import struct
    import zipfile

    from companion.estimation.table import _ARRAYS

    header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (3,"
    header += b" " * (118 - len(header)) + b"\n"
    npy = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + bytes(24)
    path = tmp_path / "t.npz"
    with zipfile.ZipFile(path, "w") as z:
        for name in ("meta",) + _ARRAYS:
            z.writestr(name + ".npy", npy)
    with pytest.raises(TableError, match="t.npz: corrupt calibration table"):
        FreeFieldTable.load(path)
