"""The low bands (``companion/estimation/bands.py``): a wall that reflects only the lows
is found in the band where its ripple is; the whole band's estimate stands otherwise."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from dataclasses import replace

import numpy as np
import pytest

from companion.errors import TableError
from companion.estimation.bands import SAME_WALL_M, BandEstimator, band_config
from companion.estimation.calibrate import build_table
from companion.estimation.estimator import (DefaultEstimator, Estimate, EstimatorConfig, RippleAnalyser,
                                           make_estimator)
from companion.estimation.table import FreeFieldTable
from conftest import FS_HZ, FS_LOW_HZ
from sim.acoustics import SourceParams, write_wav
from sim.worlds import RotorLayout, Wall, compose_microphone, render_rotor_sources

SOURCE = SourceParams(rpm_max=19000.0, n_blades=3, rotor_rpm_spread=0.02, tonal_level_db=14.0,
                      pwm_frequency_hz=12000.0, pole_pairs=6, rpm_jitter=0.005,
                      broadband_tilt_db_per_octave=-2.0, level_at_half_duty_dbfs=-20.0)
LAYOUT = RotorLayout.point(0.12)
ROWS = (0.45, 0.50, 0.55)
TEST_DUTY = 0.525
#: A soft wall: R 0.85 below 5 kHz, little above; at 0.2 m a = 0.85 * 0.12 / 0.52 = -14 dB.
SOFT = Wall(0.85, 5000.0)
WALL_M = 0.20
SUB = EstimatorConfig(source_axial_m=0.12, sub_bands=True)


def _mic(seconds, duty, wall, distance_m, session, seed):
    src = render_rotor_sources(FS_HZ, seconds, duty, SOURCE, session_seed=session, seed=seed)
    return compose_microphone(src, FS_HZ, LAYOUT, wall, distance_m, seed=seed + 1)


@pytest.fixture(scope="module")
def table():
    cal = {d: _mic(6.0, d, None, None, session=1, seed=10 + 2 * i) for i, d in enumerate(ROWS)}
    return build_table(cal, FS_HZ, config=replace(SUB, sub_bands=False))


@pytest.fixture(scope="module")
def soft_wall():
    return _mic(5.0, TEST_DUTY, SOFT, WALL_M, session=2, seed=30)


def shares(estimates, truth_m):
    out = [e for e in estimates if e.reason != "filling window"]
    within = sum(e.distance_m is not None and abs(e.distance_m - truth_m) <= 0.005 for e in out)
    wrong = sum(e.distance_m is not None and abs(e.distance_m - truth_m) > 0.05 for e in out)
    return within / len(out), wrong / len(out)


def test_calibration_learns_each_low_band_and_the_file_keeps_them(table, tmp_path):
    assert table.sub_bands_hz == (8000.0, 5000.0)
    for top in table.sub_bands_hz:
        band = table.for_band(top)
        # Its own thresholds, over its own (fewer) cells.
        assert band.cfar["n_cells"] < table.cfar["n_cells"]
        assert not np.array_equal(band.cfar_z_threshold, table.cfar_z_threshold)
    path = tmp_path / "t.npz"
    table.save(path)
    again = FreeFieldTable.load(path)
    assert again.sub_bands_hz == table.sub_bands_hz
    assert np.array_equal(again.for_band(5000.0).cfar_z_threshold,
                          table.for_band(5000.0).cfar_z_threshold)


def test_a_narrow_band_keeps_only_the_low_bands_well_inside_it():
    x = np.random.default_rng(1).normal(0.0, 0.05, FS_LOW_HZ * 4)
    t = build_table({0.5: x}, FS_LOW_HZ)
    # The whole band ends at 10.25 kHz (0.93 of Nyquist): 8 kHz is too close to it.
    assert t.sub_bands_hz == (5000.0,)


def test_a_wall_that_reflects_only_below_5_khz_is_found_in_the_low_band(table, soft_wall):
    whole = make_estimator("default", table, replace(SUB, sub_bands=False))
    banded = make_estimator("default", table, SUB)
    assert isinstance(banded, BandEstimator)
    within_whole, _ = shares(whole.process(soft_wall, TEST_DUTY), WALL_M)
    within, wrong = shares(banded.process(soft_wall, TEST_DUTY), WALL_M)
    assert within_whole < 0.2
    assert within >= 0.6 and wrong == 0.0
    assert sum(banded.n_band) > 0


@pytest.mark.parametrize("session", [3, 5, 6])
def test_no_wall_stays_no_wall(table, session):
    """Flights of other sessions (another per-rotor rpm pattern): their rotor-line
    residue at the comb's delays (0.25 m, 0.75 m here) stays below the low bands'
    clutter thresholds (without the comb in the clutter map, session 5 gave walls
    there in 7 % of updates)."""
    x = _mic(6.0, TEST_DUTY, None, None, session=session, seed=10 * session)
    out = [e for e in make_estimator("default", table, SUB).process(x, TEST_DUTY)
           if e.reason != "filling window"]
    assert sum(e.distance_m is not None for e in out) <= 0.01 * len(out)


def test_a_hard_wall_is_reported_as_the_whole_band_alone_reports_it(table):
    """A wall the whole band sees: the low bands change no distance by more than they
    resolve, and find no other wall."""
    x = _mic(4.0, TEST_DUTY, Wall(0.85), WALL_M, session=4, seed=60)
    whole = make_estimator("default", table, replace(SUB, sub_bands=False)).process(x, TEST_DUTY)
    banded = make_estimator("default", table, SUB).process(x, TEST_DUTY)
    assert len(whole) == len(banded)
    assert shares(banded, WALL_M)[0] >= shares(whole, WALL_M)[0] - 0.02
    for w, b in zip(whole, banded):
        if w.distance_m is not None:
            assert b.distance_m is not None and abs(b.distance_m - w.distance_m) <= SAME_WALL_M


def test_the_low_bands_rest_while_the_whole_band_holds_a_plain_wall(table):
    """A hard wall 0.15 m ahead (-10 dB): the whole band's peak stands far above its
    threshold, the low bands search nothing (they could not win) and the estimates
    are the whole band's; once the wall is gone they search again."""
    near = _mic(3.0, TEST_DUTY, Wall(0.85), 0.15, session=7, seed=70)
    est = make_estimator("default", table, SUB)
    out = []
    for i in range(0, near.size, 4096):
        out += est.process(near[i:i + 4096], TEST_DUTY)
    assert not any(b.searching for b in est.bands)
    assert shares(out, 0.15)[0] >= 0.9
    assert sum(est.n_band) == 0
    gone = _mic(1.0, TEST_DUTY, None, None, session=7, seed=80)
    for i in range(0, gone.size, 4096):
        est.process(gone[i:i + 4096], TEST_DUTY)
    assert all(b.searching for b in est.bands)


def _estimate(distance_m, z, reason=None):
    return Estimate(1.0, distance_m, 0 if distance_m is None else 50, z=z, reason=reason,
                    floor_m=0.9, floor_std_m=0.01, floor_quality=40, others_m=(1.4,))


def test_the_choice_between_the_whole_band_and_a_low_band(table):
    est = make_estimator("default", table, SUB)
    thr_main, thr_low = est.main.threshold_z, est.bands[0].threshold_z
    main = _estimate(0.30, 1.5 * thr_main)
    # Another reflector in a low band, however strong, does not replace the whole band's.
    assert est._pick(main, [_estimate(0.30 + 2 * SAME_WALL_M, 9 * thr_low), _estimate(None, 0.0)]) is main
    # The same wall, standing higher above its own threshold there: the low band's, with
    # the whole band's floor and other reflectors.
    got = est._pick(main, [_estimate(0.31, 3 * thr_low, reason=None), _estimate(None, 0.0)])
    assert got.distance_m == 0.31 and got.floor_m == 0.9 and got.others_m == (1.4,)
    # No wall in the whole band: a low band's.
    none = _estimate(None, 0.0, reason="no wall detected")
    assert est._pick(none, [_estimate(None, 0.0), _estimate(0.5, 1.1 * est.bands[1].threshold_z)]
                     ).distance_m == 0.5
    # Any other reason for no distance stands (a gate, a fault, the wall-floor coincidence).
    held = _estimate(None, 0.0, reason="wall and floor at the same apparent distance")
    assert est._pick(held, [_estimate(0.5, 9 * thr_low), _estimate(None, 0.0)]) is held


def test_a_low_band_searches_from_its_own_nearest_delay():
    cfg = band_config(EstimatorConfig(), 5000.0)
    assert cfg.max_frequency_hz == 5000.0 and not cfg.sub_bands and cfg.adaptive_window_s == 0.0
    freqs = np.fft.rfftfreq(2048, 1.0 / FS_HZ)
    low, whole = RippleAnalyser(freqs, cfg), RippleAnalyser(freqs, EstimatorConfig())
    # 3 ripple periods over 0.3-5 kHz: 0.64 ms, 0.11 m on the axis (rounded up to the
    # band's next cell); the whole band's nearest stays the configured 0.03 m.
    three_m = 3 * 343.2 / (2 * (low.freqs_hz[-1] - low.freqs_hz[0]))
    assert three_m <= low.nearest_m < three_m + low.dq_s * 343.2 / 2
    assert whole.nearest_m == pytest.approx(0.03, abs=0.002)


def _without_bands(table, tmp_path):
    path = tmp_path / "old.npz"
    table.save(path)
    with zipfile.ZipFile(path) as z:
        parts = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(str(np.load(io.BytesIO(parts["meta.npy"]))[()]))
    del meta["cfar"]["bands"]
    buf = io.BytesIO()
    np.save(buf, np.array(json.dumps(meta)))
    parts["meta.npy"] = buf.getvalue()
    with zipfile.ZipFile(path, "w") as z:
        for n, data in parts.items():
            z.writestr(n, data)
    return path


def test_a_table_from_before_the_low_bands_says_calibrate_again(table, tmp_path, soft_wall):
    old = FreeFieldTable.load(_without_bands(table, tmp_path))
    assert old.sub_bands_hz == ()
    with pytest.raises(TableError, match="calibrate again"):
        make_estimator("default", old, SUB)
    # Without sub_bands the old table works as before.
    assert isinstance(make_estimator("default", old, replace(SUB, sub_bands=False)), DefaultEstimator)
    wav = tmp_path / "soft.wav"
    write_wav(wav, soft_wall, FS_HZ)
    r = subprocess.run([sys.executable, "-m", "companion", "estimate", "--calibration",
                        str(tmp_path / "old.npz"), "--duty", str(TEST_DUTY), "--sub-bands",
                        "--source-axial-m", "0.12", str(wav)], capture_output=True, text=True)
    assert r.returncode != 0 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "calibrate again" in lines[0] and "Traceback" not in r.stderr


@pytest.mark.parametrize("band", [
    {"max_frequency_hz": 5000.0, "n_cells": 10, "z_threshold": [1.0]},
    {"max_frequency_hz": 5000.0, "n_cells": 10, "z_threshold": [15.0] * 5,
     "clutter": {"delays_s": [0.001], "z_threshold": [20.0] * 5}},
    "not a band",
])
def test_corrupt_low_band_thresholds_are_a_table_error(table, band):
    with pytest.raises(TableError, match="low-band"):
        replace(table, cfar=dict(table.cfar, bands=[band]))
