"""Simulated recordings and free-field tables shared by all test files.

Everything here is session-scoped: each recording is simulated once and each table
calibrated once per test run. The settings (seeds, wall distances, throttles) are the
tests' own; the benchmark (``benchmarks/bench_estimator.py``) simulates another
vehicle with other seeds, so that tuning the estimator to these tests cannot improve
the benchmark's figures.

Fixtures
--------
``table_44k``, ``table_44k_path``
    Three rows (throttle 0.45, 0.50, 0.55; 4 s each) at 44.1 kHz, and the same saved
    as ``.npz``.
``free_field_44k_wavs``
    The recordings the table was built from, as 16-bit WAVs (for ``companion
    calibrate``).
``table_22k_single``, ``table_22k_single_path``
    One row (throttle 0.50, 4 s) at 22.05 kHz.
``wall_44k`` / ``wall_22k``
    A wall at :data:`WALL_M` at throttle 0.525 (between the 44.1 kHz table's rows) and
    at 0.50 (the 22.05 kHz table's only row), with their 16-bit WAVs.
``real_wav``
    The real motor recording of ``../shared/data`` (beside the checkout, as CI lays
    it): a test that needs it skips without it on a developer's machine and fails in
    CI (``CI`` set), where it must be there.
"""

from __future__ import annotations

import ctypes.util
import os
import socket
from dataclasses import dataclass
from pathlib import Path

import time

import numpy as np
import pytest

from companion.estimation.calibrate import build_table
from companion.estimation.table import FreeFieldTable
from sim.acoustics import render_recording, write_wav

FS_HZ = 44100
FS_LOW_HZ = 22050
TABLE_DUTIES = (0.45, 0.50, 0.55)
TABLE_SECONDS = 4.0
SINGLE_ROW_DUTY = 0.50
#: Throttle of the 44.1 kHz wall recording: halfway between two table rows.
BETWEEN_ROWS_DUTY = 0.525
WALL_M = 0.25
WALL_SECONDS = 3.0
#: Seeds of the tests' simulations (the benchmark uses 1000-6999).
SEED = 71000
#: The real recording, found relative to the repository (``../shared`` beside it).
REAL_WAV = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "allMotors_70_mic1.wav"


@pytest.fixture
def portaudio_installed():
    """Skip without PortAudio, except in CI, whose .ci/run installs it (a test of the
    real sounddevice -> PortAudio path must not pass by skipping there)."""
    if ctypes.util.find_library("portaudio") is None:
        if os.environ.get("CI"):
            pytest.fail("PortAudio is missing although .ci/run installs libportaudio2")
        pytest.skip("PortAudio is not installed (apt-get install libportaudio2)")


@pytest.fixture(scope="session")
def real_wav() -> Path:
    if not REAL_WAV.is_file():
        message = f"the real recording {REAL_WAV} is missing (../shared beside the checkout)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(message)
        pytest.skip(message)
    return REAL_WAV


def simulate(fs_hz: int, seconds: float, duty, distance_m, seed: int, **kw) -> np.ndarray:
    """A simulated 16-bit microphone recording (float64, multiples of 1/32768)."""
    return render_recording(fs_hz, seconds, duty, distance_m, seed=SEED + seed, **kw)


@dataclass(frozen=True)
class Recording:
    samples: np.ndarray
    fs_hz: int
    duty: float
    distance_m: float | None
    wav: Path


@pytest.fixture(scope="session")
def free_field_44k() -> dict[float, np.ndarray]:
    return {d: simulate(FS_HZ, TABLE_SECONDS, d, None, seed=i)
            for i, d in enumerate(TABLE_DUTIES)}


@pytest.fixture(scope="session")
def table_44k(free_field_44k) -> FreeFieldTable:
    return build_table(free_field_44k, FS_HZ)


@pytest.fixture(scope="session")
def table_44k_path(table_44k, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("table44k") / "table_44k.npz"
    table_44k.save(path)
    return path


@pytest.fixture(scope="session")
def free_field_44k_wavs(free_field_44k, tmp_path_factory) -> dict[float, Path]:
    d = tmp_path_factory.mktemp("free44k")
    paths = {}
    for duty, x in free_field_44k.items():
        paths[duty] = d / f"free_{duty:.2f}.wav"
        write_wav(paths[duty], x, FS_HZ)
    return paths


@pytest.fixture(scope="session")
def free_field_22k() -> np.ndarray:
    return simulate(FS_LOW_HZ, TABLE_SECONDS, SINGLE_ROW_DUTY, None, seed=10)


@pytest.fixture(scope="session")
def table_22k_single(free_field_22k) -> FreeFieldTable:
    return build_table({SINGLE_ROW_DUTY: free_field_22k}, FS_LOW_HZ)


@pytest.fixture(scope="session")
def table_22k_single_path(table_22k_single, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("table22k") / "table_22k.npz"
    table_22k_single.save(path)
    return path


def _wall(tmp_path_factory, fs_hz, duty, seed, name) -> Recording:
    x = simulate(fs_hz, WALL_SECONDS, duty, WALL_M, seed=seed)
    path = tmp_path_factory.mktemp(name) / f"{name}.wav"
    write_wav(path, x, fs_hz)
    return Recording(x, fs_hz, duty, WALL_M, path)


@pytest.fixture(scope="session")
def wall_44k(tmp_path_factory) -> Recording:
    return _wall(tmp_path_factory, FS_HZ, BETWEEN_ROWS_DUTY, 20, "wall44k")


@pytest.fixture(scope="session")
def wall_22k(tmp_path_factory) -> Recording:
    return _wall(tmp_path_factory, FS_LOW_HZ, SINGLE_ROW_DUTY, 21, "wall22k")


def stop_process(proc, timeout_s: float = 5.0) -> None:
    """End a test's subprocess: SIGTERM, then SIGKILL if it does not exit in time."""
    import signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)


def free_udp_port() -> int:
    """An ephemeral UDP port on 127.0.0.1 that was free a moment ago (it also serves
    for TCP: the tests bind each on 127.0.0.1 right away)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float, poll_s: float = 0.02):
    """``predicate()`` once it is truthy, or None after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            return None
        time.sleep(poll_s)
