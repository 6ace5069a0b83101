"""Estimators against analytic cases and simulated recordings (settings of their own)."""

import math

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.estimation.calibrate import build_table
from companion.estimation.estimator import (EstimatorConfig, PaperEstimator, RippleAnalyser,
                                            band_taper, make_estimator, nearest_ripple_periods, quality_from_margin)
from companion.estimation.physics import speed_of_sound_m_s
from companion.estimation.spectra import SegmentPSD
from sim.acoustics import Geometry, SourceParams, render_recording

FS = 44100
SRC = SourceParams(rpm_max=24000.0, n_blades=2, pwm_frequency_hz=15000.0, rotor_rpm_spread=0.01)
GEO = Geometry(source_axial_m=0.16, reflection_coefficient=0.92)
DUTIES = (0.40, 0.45, 0.50, 0.55, 0.60)
BETWEEN = 0.475


def rec(seconds, duty, distance, seed, **kw):
    kw.setdefault("source", SRC)
    kw.setdefault("geometry", GEO)
    return render_recording(FS, seconds, duty, distance, seed=seed, **kw)


@pytest.fixture(scope="module")
def table():
    return build_table({d: rec(6.0, d, None, 70 + i) for i, d in enumerate(DUTIES)}, FS)


def distances(estimates):
    return np.array([e.distance_m for e in estimates if e.distance_m is not None])


def live(estimates):
    return [e for e in estimates if e.reason != "filling window"]


def process_hinted(est, x, rate_of_t):
    """Feed ``x`` hop by hop, the rate hint before each hop ``rate_of_t(t)`` (m/s, the
    time of the hop's newest sample; None: no hint), as the companion does."""
    out = []
    for i in range(0, x.size, est.hop):
        est.set_rate_hint(rate_of_t((i + est.hop) / FS))
        out += est.process(x[i:i + est.hop], BETWEEN)
    return out


# --------------------------------------------------------------------------- analytic
@pytest.mark.parametrize("d0_m", [0.08, 0.3, 0.9])
def test_white_noise_model_ripple_gives_the_delay(d0_m):
    """Eq. (3) of the paper: |p|^2 of source + image ripples with period 1/tau in f."""
    c = 343.0
    cfg = EstimatorConfig(temperature_c=(c / 331.3) ** 2 * 273.15 - 273.15, source_axial_m=0.1)
    freqs = SegmentPSD(2048, FS).freqs_hz
    an = RippleAnalyser(freqs, cfg)
    d1 = d0_m + 0.1
    k = 2 * np.pi * an.freqs_hz / c
    power = 1 / (d1 - d0_m) ** 2 + 1 / (d1 + d0_m) ** 2 + 2 * np.cos(2 * k * d0_m) / (d1 ** 2 - d0_m ** 2)
    free = 1 / (d1 - d0_m) ** 2
    noise = np.random.default_rng(3).normal(scale=0.3, size=power.size)
    diff_db = 10 * np.log10(power / free) + noise
    z = an.analyse(diff_db, np.ones(power.size, bool))
    delay_s, z_peak = an.peak(z)
    assert delay_s == pytest.approx(2 * d0_m / c, rel=2e-3)
    assert an.distance_of_delay(delay_s) == pytest.approx(d0_m, abs=1e-3)
    assert z_peak > 100


def test_paper_method_steps_are_7_8_mm_at_44_1_khz(table):
    est = PaperEstimator(table, EstimatorConfig(temperature_c=(343 / 331.3) ** 2 * 273.15 - 273.15))
    assert est.step_m == pytest.approx(0.0078, abs=5e-5)
    ds = distances(est.process(rec(3.0, 0.50, 0.3, 5), 0.50))
    assert ds.size > 0
    np.testing.assert_allclose(ds / est.step_m, np.round(ds / est.step_m), atol=1e-9)
    assert ds.max() <= 128 * est.step_m + 1e-12    # the ~1 m range


@pytest.mark.parametrize("n_bins", [16, 17, 1001, 4095])
def test_the_band_taper_is_scipy_s_tukey_window_without_its_ends(n_bins):
    """Written out in the estimator (importing scipy.signal costs a second of CPU at
    every start): the same values as scipy's, and np.hanning's at 1."""
    from scipy.signal.windows import tukey

    for alpha in (0.0, 0.25, 0.5, 0.75, 0.999):
        np.testing.assert_allclose(band_taper(n_bins, alpha), tukey(n_bins + 2, alpha)[1:-1],
                                   rtol=0, atol=1e-12)
    assert np.array_equal(band_taper(n_bins, 1.0), np.hanning(n_bins + 2)[1:-1])
    assert np.all(band_taper(n_bins, 0.75) > 0.0)     # every bin of the band keeps a weight


def test_quality_is_monotone_in_margin():
    q = [quality_from_margin(z, 20.0) for z in (20, 25, 40, 80, 200, 2000)]
    assert q == sorted(q) and q[0] == 1 and q[-1] <= 100 and q[-1] > 95


# --------------------------------------------------------------------------- simulated
@pytest.mark.parametrize("d_m", [0.15, 0.4, 0.8])
def test_default_method_between_rows(table, d_m):
    est = make_estimator("default", table, EstimatorConfig(source_axial_m=GEO.source_axial_m))
    out = live(est.process(rec(4.0, BETWEEN, d_m, 11), BETWEEN))
    ds = distances(out)
    assert ds.size >= 0.8 * len(out)
    tol_m = 0.003
    assert abs(np.median(ds) - d_m) < tol_m
    assert np.mean(np.abs(ds - d_m) > 0.05) < 0.02
    assert all((e.distance_m is None) == (e.quality == 0) for e in out)


def test_default_beats_paper_on_the_same_recording(table):
    x = rec(4.0, BETWEEN, 0.27, 12)
    errs = {}
    for method in ("default", "paper"):
        ds = distances(make_estimator(method, table).process(x, BETWEEN))
        errs[method] = np.median(np.abs(ds - 0.27))
    assert errs["default"] < errs["paper"] / 4


def test_no_wall_gives_no_distance(table):
    out = live(make_estimator("default", table).process(rec(6.0, BETWEEN, None, 13), BETWEEN))
    assert len(distances(out)) <= 0.05 * len(out)
    assert any(e.reason == "no wall detected" for e in out)


def test_throttle_outside_table_gives_null_with_reason(table):
    out = live(make_estimator("default", table).process(rec(2.0, 0.8, 0.3, 14), 0.8))
    assert out and all(e.distance_m is None for e in out)
    assert "outside the table" in out[-1].reason


@pytest.mark.parametrize("step", [0.15, 0.09])
def test_updates_stay_held_a_while_after_a_sweep_of_the_throttle(table, monkeypatch, step):
    """A throttle step holds the updates while the window holds both throttles
    ("throttle changing fast"). After a sweep (a step of ``SWEEP_DUTY_SPAN`` or more:
    a spin-up, a punch-out) they stay held ``THROTTLE_SETTLE_S`` longer (an
    autopilot reports the throttle late: the end of a sweep is still in the window
    against the wrong reference); after a smaller change (a hover's restless throttle)
    not. No distance while held; the wall found again after."""
    import companion.estimation.estimator as estimator

    x = rec(4.0, lambda t: np.where(t < 1.5, 0.4, 0.4 + step), 0.3, 15)

    def run():
        est = make_estimator("default", table, EstimatorConfig(window_s=0.5))
        out = []
        for i in range(0, x.size - 1024 + 1, 1024):
            out += est.process(x[i:i + 1024], 0.4 if (i + 1024) / FS < 1.5 else 0.4 + step)
        held = [e.t_s for e in out if e.reason == "throttle changing fast"]
        assert held and 1.5 <= min(held) < 1.6
        assert not [e for e in out if min(held) <= e.t_s <= max(held) and e.distance_m is not None]
        return out, max(held)

    settle_s = estimator.THROTTLE_SETTLE_S
    assert settle_s >= 0.2         # the report's lag (50-200 ms) and a margin
    out, end_s = run()
    monkeypatch.setattr(estimator, "THROTTLE_SETTLE_S", 0.0)
    _, end_without_s = run()
    assert end_s - end_without_s == pytest.approx(
        settle_s if step >= estimator.SWEEP_DUTY_SPAN else 0.0, abs=0.03)
    after = distances([e for e in out if e.t_s > end_s + 1.0])
    assert after.size and np.all(np.abs(after - 0.3) < 0.01)


def test_a_restless_hover_throttle_reported_late_is_not_held(table):
    """A hover's throttle (std 0.016, correlated over 0.2 s, as PX4 SIH's), told in
    whole percent at 10 Hz and 100 ms late, spans 0.05 within a window now and then:
    the gate at 0.05 held 7 % of a hover benchmark's updates, and the adaptive window
    restarted after each. It sweeps nothing: no update is held, and the wall is found."""
    from sim.hover import autopilot_reports, hover_duty

    rate_hz = 1000.0
    true = hover_duty(int(10.0 * rate_hz), rate_hz, 0.5, 0.016, 0.2, seed=4)
    rep_t, rep_v = autopilot_reports(true, rate_hz, 10.0, 0.1, seed=4)
    x = rec(10.0, lambda t: np.interp(t, np.arange(true.size) / rate_hz, true), 0.3, 17)
    est = make_estimator("default", table, EstimatorConfig(window_s=0.5))
    out = []
    for i in range(0, x.size - 1024 + 1, 1024):
        k = int(np.searchsorted(rep_t, (i + 1024) / FS, side="right")) - 1
        out += est.process(x[i:i + 1024], rep_v[k] if k >= 0 else np.nan)
    out = [e for e in out if e.t_s > 1.0]
    assert not [e.t_s for e in out if e.reason == "throttle changing fast"]
    d = distances(out)
    assert d.size >= 0.9 * len(out) and np.all(np.abs(d - 0.3) < 0.01)


def test_nan_and_clipped_audio_give_null(table):
    x = rec(4.0, BETWEEN, 0.3, 15)
    x[FS:2 * FS] = np.nan
    x[3 * FS:] = np.clip(x[3 * FS:] * 50, -1, 1)
    est = make_estimator("default", table)
    out = est.process(x, BETWEEN)
    bad = [e for e in out if FS / FS <= e.t_s - 2048 / FS and e.t_s <= 2.0]
    assert all(e.distance_m is None for e in bad)
    assert any("NaN" in (e.reason or "") for e in out)
    assert all(e.distance_m is None for e in out if e.t_s > 3.0 + 2048 / FS)
    assert any(e.reason == "audio clipped" for e in out)


def test_moving_wall_is_tracked(table):
    speed, accel = 0.2, 1.0      # a vehicle starting to move away from a wall

    def traj(t):
        t = np.asarray(t, dtype=float) - 1.0
        t_acc = speed / accel
        moving = np.where(t < t_acc, 0.5 * accel * t ** 2,
                          0.5 * accel * t_acc ** 2 + speed * (t - t_acc))
        return 0.3 + np.where(t > 0, moving, 0.0)

    x = rec(3.5, BETWEEN, traj, 16)
    est = make_estimator("default", table, EstimatorConfig(window_s=0.25))
    out = [e for e in est.process(x, BETWEEN) if 1.3 < e.t_s < 2.5]   # while moving
    got = [(e.t_s, e.distance_m) for e in out if e.distance_m is not None]
    assert len(got) >= 0.3 * len(out)
    t, d = np.array(got).T
    rmse_m = math.sqrt(np.mean((d - traj(t)) ** 2))
    assert rmse_m < 0.015
    v = [e.velocity_m_s for e in out if e.velocity_m_s is not None]
    assert np.median(v) == pytest.approx(speed, abs=0.05)


def test_a_still_wall_s_speed_stays_near_zero_between_plain_and_moving_searches(table):
    """A still wall's gate is searched in the plain spectrum (no speed) every other
    update and in motion-compensated ones (a speed) in between. The plain search's
    distance-only updates must not move the track's speed: they did, by up to 1 cm/s
    an update here (|speed| up to 0.94 cm/s, 1.4-2.3 mm/s from one update to the
    next, over two seeds and two distances), and by 2 cm/s in an ArduCopter SITL hold,
    where the speed then swung across the plain search's 1 cm/s limit at every update.
    Now: at most 0.6 cm/s, 0.5-0.6 mm/s an update."""
    x = rec(6.0, BETWEEN, 0.35, 5)
    est = make_estimator("default", table)
    v = np.array([e.velocity_m_s for e in est.process(x, BETWEEN) if e.distance_m is not None])
    assert v.size >= 200
    assert np.max(np.abs(v)) <= 0.0075
    assert np.mean(np.abs(np.diff(v))) <= 0.001


def test_motion_compensation_at_zero_speed_has_the_plain_spectrums_shape(table):
    """The motion-compensated spectrum (from the segments' power ratios) for a still
    wall is the plain one (from their mean dB difference) up to a scale: the same cell
    for the peak, a correlation over every cell of 0.999 here (>= 0.99 asserted), the
    peak of the same height within 25 % (0.88 of it here). Compensated for 0.2 m/s,
    the same still wall's spectrum is another one (a correlation near 0)."""
    est = make_estimator("default", table)
    est.process(rec(1.0, BETWEEN, 0.35, 17), BETWEEN)
    meas_db, ref_db, valid = est.spectra()
    z, trend = est.analyser.analyse(meas_db - ref_db, valid, return_trend=True)
    zm, moved = est._moving_z(trend, valid, [0.0, 0.2], 0.35, est.n_segments, 0, z.size)
    assert zm.shape == z.shape
    assert int(np.argmax(zm)) == int(np.argmax(z))
    assert np.corrcoef(z, zm)[0, 1] >= 0.99
    assert zm.max() == pytest.approx(z.max(), rel=0.25)
    scale = float(zm @ z / (z @ z))
    assert np.max(np.abs(zm - scale * z)) <= 0.05 * z.max()
    assert abs(np.corrcoef(z, moved)[0, 1]) < 0.5


@pytest.mark.parametrize("temperature_c", [0.0, 35.0])
def test_temperature_sets_the_speed_of_sound(table, temperature_c):
    x = rec(3.0, BETWEEN, 0.3, 18, temperature_c=temperature_c)
    right = distances(make_estimator("default", table, EstimatorConfig(temperature_c=temperature_c))
                      .process(x, BETWEEN))
    wrong = distances(make_estimator("default", table).process(x, BETWEEN))
    assert abs(np.median(right) - 0.3) < 0.002
    ratio = speed_of_sound_m_s(20.0) / speed_of_sound_m_s(temperature_c)
    assert np.median(wrong) == pytest.approx(0.3 * ratio, rel=0.005)


def test_single_row_table_and_22_khz(table):
    fs = 22050
    src = SourceParams(rpm_max=21000.0, pwm_frequency_hz=9000.0)
    x = render_recording(fs, 5.0, 0.6, None, source=src, seed=19)
    one = build_table({0.6: x}, fs)
    assert one.n_rows == 1 and one.nfft == 1024
    y = render_recording(fs, 3.0, 0.6, 0.35, source=src, seed=20)
    ds = distances(make_estimator("default", one).process(y, 0.6))
    assert ds.size and abs(np.median(ds) - 0.35) < 0.003


@pytest.mark.parametrize("level_db", [6.0, 10.0, 20.0])
def test_a_noise_burst_never_becomes_a_distance(table, level_db):
    """Wind on the microphone for 1 s: no distance during it, none at its edges (where
    a half-loud window leaves a slow ripple that looks like a very near wall), and the
    wall again after it."""
    d_m = 0.35
    x = rec(4.0, 0.5, d_m, 90)
    rng = np.random.default_rng(4)
    burst = slice(int(1.5 * FS), int(2.5 * FS))
    rms = float(np.sqrt(np.mean(x ** 2)))
    x = x.copy()
    x[burst] += rng.normal(0.0, rms * 10 ** (level_db / 20.0), burst.stop - burst.start)
    x = np.clip(x, -0.98, 0.98)
    est = make_estimator("default", table, EstimatorConfig(window_s=0.25)).process(x, 0.5)
    wrong = [e for e in est if e.distance_m is not None and abs(e.distance_m - d_m) > 0.05]
    assert wrong == []
    during = [e for e in est if 1.6 < e.t_s < 2.5]
    assert during and all(e.distance_m is None for e in during)
    assert any(e.reason and e.reason.startswith("sound level") for e in during)
    after = [e for e in est if e.t_s > 3.2]
    assert np.mean([e.distance_m is not None for e in after]) > 0.8


def test_a_rate_hint_finds_the_wall_the_vehicle_flies_toward(table):
    """Approaching from 0.85 m, accelerating to 0.3 m/s: the plain search loses a wall
    moving that fast; told the vehicle's own velocity, the estimator finds it in flight
    (the moving wall's acquisition, which finds it untold, is off here: see
    test_a_wall_approaching_untold_is_acquired_moving)."""
    speed, accel = 0.3, 1.0

    def traj(t):
        t = np.asarray(t, dtype=float) - 1.0
        t_acc = speed / accel
        moving = np.where(t < t_acc, 0.5 * accel * t ** 2,
                          0.5 * accel * t_acc ** 2 + speed * (t - t_acc))
        return 0.85 - np.where(t > 0, moving, 0.0)

    def rate(t):
        t = t - 1.0
        return 0.0 if t <= 0 else -min(accel * t, speed)

    x = rec(2.8, BETWEEN, traj, 16)
    found = {}
    for hinted in (False, True):
        est = make_estimator("default", table,
                             EstimatorConfig(window_s=0.25, acquire_moving_m_s=0.0))
        out = process_hinted(est, x, rate if hinted else lambda t: None)
        moving = [e for e in out if 1.2 < e.t_s < 2.7]
        got = [(e.t_s, e.distance_m) for e in moving if e.distance_m is not None]
        found[hinted] = len(got) / len(moving)
        if hinted:
            t, d = np.array(got).T
            assert np.max(np.abs(d - traj(t))) < 0.01
    assert found[False] < 0.2 and found[True] > 0.5


def test_a_tracked_still_wall_is_followed_when_the_vehicle_accelerates_toward_it(table):
    """Tracked still at 0.55 m (0.5 s window), then approached at 0.6 m/s² up to 0.3 m/s,
    told the vehicle's velocity: over the whole window the accelerating wall's ripple
    stays where it stood (the estimate read 0.57 m while it came to 0.48 m on PX4 SIH,
    then was lost for a second); searched over the short window while the hint has
    left the track's speed behind, it is followed within a centimetre."""
    speed, accel, t0 = 0.3, 0.6, 1.5

    def traj(t):
        t = np.asarray(t, dtype=float) - t0
        t_acc = speed / accel
        moving = np.where(t < t_acc, 0.5 * accel * t ** 2,
                          0.5 * accel * t_acc ** 2 + speed * (t - t_acc))
        return 0.55 - np.where(t > 0, moving, 0.0)

    def rate(t):
        return -min(accel * max(t - t0, 0.0), speed)

    x = rec(2.8, BETWEEN, traj, 18)
    est = make_estimator("default", table, EstimatorConfig())
    out = process_hinted(est, x, rate)
    assert any(e.distance_m is not None for e in out if 1.0 < e.t_s < t0)   # tracked still
    moving = [e for e in out if t0 + 0.1 < e.t_s < 2.8]
    got = [e for e in moving if e.distance_m is not None]
    err = np.abs([e.distance_m - float(traj(e.t_s)) for e in got])
    assert len(got) >= 0.8 * len(moving), (len(got), len(moving))
    assert np.mean(err < 0.01) >= 0.95 and np.max(err) < 0.03, np.round(err, 3)


def test_a_wall_the_vehicle_swings_at_is_followed_with_its_acceleration_told(table):
    """A vehicle swinging toward and away from a wall at 1.5 m/s^2 (0.6 +- 0.06 m at
    0.8 Hz, PX4 SIH's position hold swings like this), told its own velocity: each
    segment is lined up along the path the told velocity bends, not along a straight
    line at the speed now. Lined up at constant speeds, a distance came in 27 % of
    the updates here; bent, in 98 %, all within 4 mm."""
    amp_m, w = 0.06, 2 * math.pi * 0.8

    def traj(t):
        return 0.6 + amp_m * np.sin(w * np.asarray(t, dtype=float))

    x = rec(5.0, BETWEEN, traj, 21)
    est = make_estimator("default", table)
    out = [e for e in process_hinted(est, x, lambda t: amp_m * w * math.cos(w * t))
           if e.t_s > 1.0]
    got = [e for e in out if e.distance_m is not None]
    assert len(got) >= 0.9 * len(out), (len(got), len(out))
    err = np.abs([e.distance_m - float(traj(e.t_s)) for e in got])
    assert np.max(err) < 0.01


@pytest.mark.parametrize("hint_error_m_s", [0.0, 0.12])
def test_a_wall_approached_fast_is_found_though_the_hint_is_off(table, hint_error_m_s):
    """Approached at 0.37 m/s from 0.95 m, no track yet, told the vehicle's velocity
    exactly or 0.12 m/s slow (PX4 SIH's EKF velocity is off by that for seconds): the
    wall found in the spectrum moved at the hinted speed is tracked (its track began a
    lag's travel ahead of the wall, and its gate missed it), and one found near the
    hinted speed confirms as the hinted search's do."""
    speed = 0.37
    x = rec(2.3, BETWEEN, lambda t: 0.95 - speed * np.asarray(t), 19)
    est = make_estimator("default", table, EstimatorConfig())
    out = process_hinted(est, x, lambda t: -speed + hint_error_m_s)
    late = [e for e in out if e.t_s > 1.2]
    got = [e for e in late if e.distance_m is not None]
    err = np.abs([e.distance_m - (0.95 - speed * e.t_s) for e in got])
    assert len(got) >= 0.8 * len(late), (len(got), len(late))
    assert np.max(err) < 0.01, np.round(err, 3)


@pytest.mark.parametrize("speed_m_s", [-0.2, 0.15])
def test_a_wall_approaching_untold_is_acquired_moving(table, speed_m_s):
    """A wall moving at 0.15-0.2 m/s from the start, no rate hint: smeared in the plain
    spectrum (found in under a fifth of the updates with the acquisition off), found
    moving by the acquisition (the default) in most, within a centimetre, its speed
    measured by the track it starts."""
    start = 0.6 if speed_m_s < 0 else 0.25
    x = rec(2.5, BETWEEN, lambda t: start + speed_m_s * np.asarray(t), 17)
    found = {}
    for acquire in (0.0, EstimatorConfig().acquire_moving_m_s):
        est = make_estimator("default", table,
                             EstimatorConfig(window_s=0.25, acquire_moving_m_s=acquire))
        out = [e for e in est.process(x, BETWEEN) if e.t_s > 0.5]
        got = [e for e in out if e.distance_m is not None]
        found[acquire] = len(got) / len(out)
        if acquire:
            err = [e.distance_m - (start + speed_m_s * e.t_s) for e in got]
            assert np.max(np.abs(err)) < 0.01
            assert abs(np.median([e.velocity_m_s for e in got]) - speed_m_s) < 0.02
    assert found[0.0] < 0.2 and found[EstimatorConfig().acquire_moving_m_s] > 0.7, found


# --------------------------------------------------------------------------- streaming machinery
def _fields(estimates):
    return [(e.t_s, e.distance_m, e.quality, e.std_m, e.reason, e.z, e.velocity_m_s)
            for e in estimates]


def test_block_sizes_and_throttle_forms_do_not_change_the_estimates(table):
    """One whole recording, blocks of uneven sizes (across segment boundaries), and a
    per-sample throttle array of the same constant give the same estimates."""
    x = rec(2.0, BETWEEN, 0.3, 21)
    whole = make_estimator("default", table).process(x, BETWEEN)
    est = make_estimator("default", table)
    blocks, i, sizes = [], 0, [1, 700, 1024, 3000, 2047, 64]
    while i < x.size:
        n = sizes[len(blocks) % len(sizes)]
        blocks += est.process(x[i:i + n].astype(np.float32), BETWEEN)
        i += n
    per_sample = make_estimator("default", table).process(x, np.full(x.size, BETWEEN))
    assert len(whole) == 1 + (x.size - 2048) // 1024
    assert _fields(blocks) == _fields(whole) == _fields(per_sample)
    assert sum(e.distance_m is not None for e in whole) > 40


def test_a_segment_across_two_throttles_gets_their_sample_mean(table):
    """Each segment's throttle is the mean of its samples' (as before the buffer was
    preallocated): a step between blocks gives the segments that straddle it a mix."""
    est = make_estimator("default", table)
    seen = []
    est._pushed = lambda t_s, reason, duty: seen.append(duty)      # record, skip the rest
    x = rec(0.5, 0.5, None, 22)
    for k, i in enumerate(range(0, 8192, 1024)):
        est.process(x[i:i + 1024], 0.45 if k < 4 else 0.55)
    want = []
    for s in range(0, 8192 - 2048 + 1, 1024):
        d = np.where(np.arange(s, s + 2048) < 4096, 0.45, 0.55)
        # A constant segment keeps its value exactly (a mean of constants may not).
        want.append(float(d[0]) if np.all(d == d[0]) else float(np.mean(d)))
    assert seen == want and seen[3] not in (0.45, 0.55) and seen[4] == 0.55


def test_segment_psd_into_is_the_psd_bins():
    psd = SegmentPSD(2048, FS)
    seg = np.random.default_rng(3).normal(size=2048)
    out = np.empty(900)
    np.testing.assert_array_equal(psd.into(seg, 10, 910, out), psd(seg)[10:910])


def test_running_window_sum_stays_the_sum_of_its_rows():
    from companion.estimation.estimator import _Window

    rng = np.random.default_rng(4)
    w = _Window(5, 7, running=True)
    for k in range(23):
        if k % 6 == 5:
            w.push(None)
        else:
            w.push(rng.lognormal(size=7) * 10.0 ** rng.uniform(-3, 3))
        np.testing.assert_allclose(w.sum(), w.rows.sum(axis=0), rtol=1e-12)
    same = _Window(3, 4, running=True)
    row = np.arange(4.0)
    for _ in range(7):
        same.push(row, key=0.5)      # the same key: the slot is kept, not rewritten
    assert same.full and same.version == 3
    np.testing.assert_array_equal(same.sum(), 3 * row)


def test_scalar_geometry_matches_the_array_form():
    from companion.estimation.physics import (distance_from_path_difference_m, distance_per_path_m,
                                              path_difference_m)

    for h in (0.0, 0.05):
        for d in (0.03, 0.31, 1.7):
            assert path_difference_m(d, 0.15, h) == float(path_difference_m(np.array(d), 0.15, h))
            assert distance_per_path_m(d, 0.15, h) == float(
                distance_per_path_m(np.array(d), 0.15, h))
            q = 2 * d + 0.001
            assert distance_from_path_difference_m(q, 0.15, h) == float(
                distance_from_path_difference_m(np.array(q), 0.15, h))


@pytest.mark.parametrize("fs_hz, nfft", [(22050, 1024), (44100, 2048), (16000, 512)])
@pytest.mark.parametrize("degree", [2, 4, 6])
def test_no_delay_with_fewer_ripple_periods_than_the_trend_leaves_is_searched(fs_hz, nfft, degree):
    """The nearest searched delay puts at least degree / 2 + 1 ripple periods over the
    band, and it is the configured distance's wherever that is farther."""
    freqs = np.fft.rfftfreq(nfft, 1.0 / fs_hz)
    cfg = EstimatorConfig(detrend_degree=degree)
    an = RippleAnalyser(freqs, cfg)
    width_hz = an.freqs_hz[-1] - an.freqs_hz[0]
    periods = an.j_min * an.dq_s * width_hz
    assert periods >= nearest_ripple_periods(degree) == degree / 2 + 1
    # One cell nearer has too few periods, or is nearer than min_distance_m.
    assert (periods - an.dq_s * width_hz < nearest_ripple_periods(degree)
            or an.nearest_m <= cfg.min_distance_m)
    # The range is searched from there: the analyser's first cell is its nearest.
    assert an.distance_of_delay(an.j_min * an.dq_s) == pytest.approx(an.nearest_m)


def test_a_search_range_inside_the_nearest_delay_is_a_config_error():
    freqs = np.fft.rfftfreq(1024, 1.0 / 22050)
    with pytest.raises(ConfigError, match="nearest distance"):
        RippleAnalyser(freqs, EstimatorConfig(min_distance_m=0.01, max_distance_m=0.05))


@pytest.mark.parametrize("amplitude_db, delay_s", [(3.0, 0.6e-3), (1.0, 2e-3)])
def test_strong_ripple_share_is_the_ripples_part_of_the_variance(amplitude_db, delay_s):
    """A cosine of amplitude A holds A^2 / 2 of the dB difference's variance; noise
    alone has no strong peak and a share of 0 (the null is unchanged)."""
    an = RippleAnalyser(np.fft.rfftfreq(2048, 1.0 / 44100), EstimatorConfig())
    rng = np.random.default_rng(3)
    noise = rng.standard_normal(an.freqs_hz.size)
    assert an.strong_ripple_share(an.analyse(noise, an.all_valid), an.all_valid) == 0.0
    ripple = amplitude_db * np.cos(2 * np.pi * an.freqs_hz * delay_s)
    share = an.strong_ripple_share(an.analyse(noise + ripple, an.all_valid), an.all_valid)
    true = (amplitude_db ** 2 / 2) / (np.var(noise) + amplitude_db ** 2 / 2)
    assert share == pytest.approx(true, abs=0.06)


@pytest.mark.parametrize("speed_m_s", [-0.1, 2.5])
def test_an_acquisition_speed_out_of_range_is_refused(speed_m_s):
    with pytest.raises(ConfigError, match="acquire_moving_m_s"):
        EstimatorConfig(acquire_moving_m_s=speed_m_s)


def test_a_wall_missed_in_a_row_needs_the_full_threshold_in_its_gate(table):
    """The tracked wall's gate has a lower threshold (the same false-alarm rate per
    update over fewer cells) while the wall is heard; missed GATE_STRICT_MISSES updates
    in a row (a silent wall: PX4 SIH gave estimates of quality 1-2 then, and one pulled
    the hold into the wall), the gate needs the full threshold again."""
    from companion.estimation import estimator as est_mod

    est = make_estimator("default", table)
    thr = est.threshold_z
    assert est._wall_gate_threshold(thr, 20, 5) < thr
    est._gate_misses = est_mod.GATE_STRICT_MISSES - 1
    assert est._wall_gate_threshold(thr, 20, 5) < thr
    est._gate_misses = est_mod.GATE_STRICT_MISSES
    assert est._wall_gate_threshold(thr, 20, 5) == thr
    # A wall heard, then gone: the misses are counted, and a hit counts them from zero.
    x = np.concatenate([rec(3.0, BETWEEN, 0.3, 31), rec(3.0, BETWEEN, None, 131)])
    est = make_estimator("default", table)
    seen = []
    for i in range(0, x.size, est.hop):
        est.process(x[i:i + est.hop], BETWEEN)
        seen.append(est._gate_misses)
    assert seen[int(2.5 * FS / est.hop)] == 0
    assert max(seen) >= est_mod.GATE_STRICT_MISSES
