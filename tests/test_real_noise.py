"""The estimator on the real motor recording (``../shared/data``), not only on its own
simulator: a table calibrated from the first 14 s, a wall modelled into the rest."""

import numpy as np
import pytest

from companion.estimation.calibrate import build_table
from companion.estimation.estimator import DefaultEstimator, EstimatorConfig
from companion.process.wavio import read_wav
from sim.real import add_reflection

DUTY = 0.7          # the recording's throttle (all motors at 70 %)


@pytest.fixture(scope="module")
def real(real_wav):
    x, fs = read_wav(real_wav)
    return x, fs, build_table({DUTY: x[:int(14 * fs)]}, fs)


def run(table, y, window_s):
    est = DefaultEstimator(table, EstimatorConfig(window_s=window_s))
    out = []
    for i in range(0, y.size, 2048):
        out += est.process(y[i:i + 2048], DUTY)
    return est, [e for e in out if e.reason != "filling window"]


@pytest.mark.parametrize("window_s", [0.5, 1.0])
def test_strong_wall_on_real_motor_noise_is_measured_in_95_percent_of_updates(real, window_s):
    """-10.5 dB at 0.15 m (default geometry). Real motors beat and wander by several dB
    within a window: the level gate learned from the calibration recordings lets that
    through, where a fixed 4 dB gate threw away half the updates."""
    x, fs, table = real
    y = add_reflection(x[int(16 * fs):], fs, 0.15).astype(np.float32)
    est, ups = run(table, y, window_s)
    d = np.array([np.nan if e.distance_m is None else e.distance_m for e in ups])
    assert est.level_change_db > est.config.max_level_change_db     # learned, not the default
    assert np.mean(np.abs(d - 0.15) <= 0.005) >= 0.95


def test_a_noise_burst_on_real_motor_noise_never_reads_as_a_wall(real):
    """A broadband burst 12 dB above the motors for 1.5 s (wind on the microphone): no
    distance from any window that holds a part of it, though the learned gate is wider
    than the fixed one. (The recording itself has a reflector near 1.27 m, from its
    room, that the table does not fully cancel: updates away from the burst may report
    it, so only the burst's windows are checked.)"""
    x, fs, table = real
    y = x[int(16 * fs):].astype(np.float32).copy()
    rng = np.random.default_rng(5)
    start_s, length_s = 3.0, 1.5
    start, n = int(start_s * fs), int(length_s * fs)
    y[start:start + n] += (rng.standard_normal(n) * 4.0 * float(np.std(y))).astype(np.float32)
    est, ups = run(table, y, 0.5)
    touched = [e for e in ups if start_s < e.t_s < start_s + length_s + est.config.window_s + 0.05]
    assert touched and not [e.distance_m for e in touched if e.distance_m is not None]
    assert any((e.reason or "").startswith("sound level") for e in touched)


@pytest.mark.parametrize("window_s", [0.5, 1.0])
def test_real_motor_noise_without_a_wall_gives_a_distance_in_at_most_1_percent(real_wav, window_s):
    """No wall modelled in (searched to 1.0 m, short of the room's own reflector near
    1.27 m): the motors' spectrum changing shape late in the recording left residue at
    0.03-0.04 m, fewer than 3 ripple periods over the 0.3-10.2 kHz band, that read as a
    wall in 3 % (0.5 s) and 8 % (1 s) of updates before the nearest delay searched was
    kept at 3 periods."""
    x, fs = read_wav(real_wav)
    cfg = EstimatorConfig(window_s=window_s, max_distance_m=1.0)
    table = build_table({DUTY: x[:int(14 * fs)]}, fs, config=cfg)
    est = DefaultEstimator(table, cfg)
    ups = [e for e in est.process(x[int(16 * fs):].astype(np.float32), DUTY)
           if e.reason != "filling window"]
    assert len(ups) > 500
    assert np.mean([e.distance_m is not None for e in ups]) <= 0.01
