"""Physics checks of the simulator (sim.acoustics, sim.real).

Each test builds a known geometry and compares the rendered audio with the image-source
model: ripple period c / (2 d) and depth, blade-pass frequency, delays, levels.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
import scipy.io.wavfile
import scipy.signal

from companion.estimation.physics import speed_of_sound_m_s
from sim.acoustics import (
    SPEED_OF_SOUND_20C_M_S,
    AcousticWorld,
    Geometry,
    MotorPropSource,
    SourceParams,
    fractional_delay,
    render_recording,
    write_wav,
)
from sim.real import add_reflection, load_real_recording

FS_HZ = 44100


def _wall_amplitude_ratio(distance_m: float, geometry: Geometry = Geometry()) -> float:
    s = geometry.source_axial_m
    return geometry.reflection_coefficient * s / (s + 2.0 * distance_m)


def _ripple(y_wall: np.ndarray, y_free: np.ndarray, fs_hz: float, band_hz=(300.0, 15000.0)):
    """Period (Hz) and fundamental amplitude (dB) of the dB difference of two spectra.

    Paper's Algorithm 1: L = 10 log10(P_wall / P_free); the FFT of L over frequency
    peaks at the reflection delay tau; the ripple period is 1 / tau.
    """
    f_hz, p_free = scipy.signal.welch(y_free, fs_hz, nperseg=4096)
    _, p_wall = scipy.signal.welch(y_wall, fs_hz, nperseg=4096)
    sel = (f_hz > band_hz[0]) & (f_hz < band_hz[1])
    f_sel = f_hz[sel]
    level_db = 10.0 * np.log10(p_wall[sel] / p_free[sel])
    level_db -= level_db.mean()
    n_fft = 64 * level_db.size  # zero padding: fine quefrency grid
    spectrum = np.fft.rfft(level_db, n_fft)
    quefrency_s = np.fft.rfftfreq(n_fft, f_hz[1] - f_hz[0])
    k = int(np.argmax(np.abs(spectrum[1:]))) + 1
    tau_s = quefrency_s[k]
    # Amplitude of the ripple's fundamental by least squares at the found delay.
    basis = np.column_stack([np.ones_like(f_sel), np.cos(2 * np.pi * f_sel * tau_s),
                             np.sin(2 * np.pi * f_sel * tau_s)])
    coef = np.linalg.lstsq(basis, level_db, rcond=None)[0]
    return 1.0 / tau_s, float(np.hypot(coef[1], coef[2]))


def _peak_lag(a: np.ndarray, b: np.ndarray, max_lag: int) -> int:
    """Lag (samples, 0..max_lag) at which a best matches b delayed."""
    cc = scipy.signal.correlate(a, b, method="fft")
    lags = scipy.signal.correlation_lags(a.size, b.size)
    sel = (lags >= 0) & (lags <= max_lag)
    return int(lags[sel][np.argmax(cc[sel])])


def _rms_db(x: np.ndarray) -> float:
    return 20.0 * np.log10(np.sqrt(np.mean(x ** 2)))


@pytest.fixture(scope="module")
def free_field_half_duty() -> np.ndarray:
    return render_recording(FS_HZ, 4.0, 0.5, None, seed=11)


# ------------------------------------------------------------------------- basics


def test_speed_of_sound():
    tol_m_s = 0.01
    assert abs(speed_of_sound_m_s(0.0) - 331.3) < tol_m_s
    assert abs(SPEED_OF_SOUND_20C_M_S - 331.3 * np.sqrt(1 + 20 / 273.15)) < 1e-12
    assert abs(SPEED_OF_SOUND_20C_M_S - 343.21) < tol_m_s
    with pytest.raises(ValueError):
        speed_of_sound_m_s(-300.0)


def test_levels_at_half_and_full_duty(free_field_half_duty):
    tol_db = 0.5
    assert abs(_rms_db(free_field_half_duty) - (-22.0)) < tol_db
    full = render_recording(FS_HZ, 4.0, 1.0, None, seed=11, quantize_16bit=False)
    # 50 dB per decade of rpm, rpm ~ duty^0.5: duty 1 is 50 * log10(sqrt(2)) dB louder.
    assert abs(_rms_db(full) - (-22.0 + 50.0 * np.log10(np.sqrt(2.0)))) < tol_db
    assert np.max(np.abs(full)) < 1.0, "free field at full duty must not clip"


# ------------------------------------------------------------------ wall ripple


@pytest.mark.parametrize("distance_m", [0.3, 1.0])
def test_wall_ripple_period_and_depth(free_field_half_duty, distance_m):
    y_wall = render_recording(FS_HZ, 4.0, 0.5, distance_m, seed=11)
    period_hz, amplitude_db = _ripple(y_wall, free_field_half_duty, FS_HZ)
    expected_period_hz = SPEED_OF_SOUND_20C_M_S / (2.0 * distance_m)
    tol_hz = 0.01 * expected_period_hz
    assert abs(period_hz - expected_period_hz) < tol_hz
    a = _wall_amplitude_ratio(distance_m)
    expected_db = 20.0 * np.log10((1 + a) / (1 - a)) / 2.0
    tol_db = 0.1 * expected_db
    assert abs(amplitude_db - expected_db) < tol_db


def test_lateral_offset_and_temperature_change_delay():
    geometry = Geometry(source_lateral_m=0.1)
    distance_m, temperature_c = 0.5, 0.0
    kw = dict(geometry=geometry, temperature_c=temperature_c, seed=4)
    y_free = render_recording(FS_HZ, 3.0, 0.6, None, **kw)
    y_wall = render_recording(FS_HZ, 3.0, 0.6, distance_m, **kw)
    period_hz, _ = _ripple(y_wall, y_free, FS_HZ)
    s, h = geometry.source_axial_m, geometry.source_lateral_m
    extra_path_m = np.hypot(s + 2 * distance_m, h) - np.hypot(s, h)
    expected_period_hz = speed_of_sound_m_s(temperature_c) / extra_path_m
    tol_hz = 0.01 * expected_period_hz
    assert abs(period_hz - expected_period_hz) < tol_hz


# --------------------------------------------------------------------- source lines


def _spectrum_db(duty: float):
    y = render_recording(FS_HZ, 3.0, duty, None, seed=5)
    f_hz, p = scipy.signal.welch(y, FS_HZ, nperseg=4096)
    return f_hz, 10 * np.log10(p)


def _peak_hz(f_hz, p_db, lo_hz, hi_hz):
    sel = (f_hz >= lo_hz) & (f_hz <= hi_hz)
    return float(f_hz[sel][np.argmax(p_db[sel])])


def test_blade_pass_moves_with_duty_and_pwm_stays():
    params = SourceParams()
    bin_hz = FS_HZ / 4096
    tol_hz = 2 * bin_hz
    bpf_peaks_hz = []
    for duty in (0.3, 0.7):
        f_hz, p_db = _spectrum_db(duty)
        bpf_hz = params.n_blades * params.rpm_max * duty ** params.rpm_exponent / 60.0
        peak_hz = _peak_hz(f_hz, p_db, 0.8 * bpf_hz, 1.2 * bpf_hz)
        assert abs(peak_hz - bpf_hz) < tol_hz
        # It is a line, clearly above the broadband around it.
        near = (np.abs(f_hz - bpf_hz) > 5 * bin_hz) & (np.abs(f_hz - bpf_hz) < 15 * bin_hz)
        assert p_db[np.argmin(np.abs(f_hz - peak_hz))] - np.median(p_db[near]) > 6.0
        pwm_peak_hz = _peak_hz(f_hz, p_db, params.pwm_frequency_hz - 500, params.pwm_frequency_hz + 500)
        assert abs(pwm_peak_hz - params.pwm_frequency_hz) < bin_hz
        bpf_peaks_hz.append(peak_hz)
    assert bpf_peaks_hz[1] > bpf_peaks_hz[0] + 100.0


def test_broadband_shape_follows_duty():
    # Spectral centroid of the normalised spectrum rises with rpm (the hump moves).
    centroids_hz = []
    for duty in (0.2, 0.9):
        f_hz, p_db = _spectrum_db(duty)
        p = 10 ** (p_db / 10)
        centroids_hz.append(np.sum(f_hz * p) / np.sum(p))
    assert centroids_hz[1] > 1.1 * centroids_hz[0]


# ---------------------------------------------------------------------- streaming


def test_source_blocks_equal_one_call():
    duty = np.linspace(0.1, 0.9, 20000)
    one = MotorPropSource(FS_HZ, seed=7).generate(duty)
    src = MotorPropSource(FS_HZ, seed=7)
    edges = [0, 1, 1000, 1001, 7000, 12345, 20000]
    blocks = np.concatenate([src.generate(duty[a:b]) for a, b in zip(edges[:-1], edges[1:])])
    assert np.max(np.abs(one - blocks)) < 1e-12


@pytest.mark.parametrize("geometry", [Geometry(), Geometry(source_lateral_m=0.05, floor_height_m=1.2)])
def test_world_blocks_equal_one_call_with_distance_ramp(geometry):
    n = 30000
    duty = np.linspace(0.3, 0.7, n)
    distance_m = np.linspace(0.2, 0.6, n)
    distance_m[:2500] = np.inf  # the wall appears mid-way
    kw = dict(geometry=geometry, seed=3)
    one = AcousticWorld(FS_HZ, quantize_16bit=False, **kw).render(duty, distance_m)
    world = AcousticWorld(FS_HZ, quantize_16bit=False, **kw)
    blocks = np.concatenate([world.render(duty[i:i + 1000], distance_m[i:i + 1000]) for i in range(0, n, 1000)])
    assert np.max(np.abs(one - blocks)) < 1e-9
    # With quantisation, at most a rare one-LSB flip.
    one_q = AcousticWorld(FS_HZ, **kw).render(duty, distance_m)
    world_q = AcousticWorld(FS_HZ, **kw)
    blocks_q = np.concatenate([world_q.render(duty[i:i + 1000], distance_m[i:i + 1000]) for i in range(0, n, 1000)])
    assert np.max(np.abs(one_q - blocks_q)) <= 1 / 32768
    assert np.mean(one_q != blocks_q) < 1e-3


def test_moving_wall_delay_follows_distance():
    fs_hz = FS_HZ
    t_s = np.arange(3 * fs_hz) / fs_hz
    near_m, far_m = 0.25, 0.75
    distance_m = np.interp(t_s, [0.0, 1.0, 2.0, 3.0], [near_m, near_m, far_m, far_m])
    kw = dict(seed=9, quantize_16bit=False)
    y_free = AcousticWorld(fs_hz, **kw).render(0.5, None, n_samples=t_s.size)
    y_wall = AcousticWorld(fs_hz, **kw).render(0.5, distance_m)
    assert np.all(np.isfinite(y_wall))
    # Same seed: the direct sound and mic noise are identical, the difference is the echo.
    echo = y_wall - y_free
    for (t0, t1), d in (((0.1, 0.9), near_m), ((2.1, 2.9), far_m)):
        seg = slice(int(t0 * fs_hz), int(t1 * fs_hz))
        expected_lag = 2 * d / SPEED_OF_SOUND_20C_M_S * fs_hz
        tol_samples = 1.0
        assert abs(_peak_lag(echo[seg], y_free[seg], 400) - expected_lag) <= tol_samples
        tol_ratio = 0.05
        gain = _wall_amplitude_ratio(d)
        assert abs(np.std(echo[seg]) / np.std(y_free[seg]) / gain - 1) < tol_ratio
    # Continuous: the echo never steps more than its source does (no clicks).
    max_step = np.max(np.abs(np.diff(echo)))
    assert max_step < 1.2 * _wall_amplitude_ratio(near_m) * np.max(np.abs(np.diff(y_free)))


def test_fractional_delay_of_a_tone():
    fs_hz, f_hz, delay_samples = 22050.0, 3000.0, 12.37
    n = np.arange(4000)
    y = fractional_delay(np.sin(2 * np.pi * f_hz * n / fs_hz), delay_samples)
    expected = np.sin(2 * np.pi * f_hz * (n - delay_samples) / fs_hz)
    inner = slice(100, 3900)
    tol = 1e-4
    assert np.max(np.abs(y[inner] - expected[inner])) < tol
    # Reading before the start or after the end gives silence; negative delay advances.
    assert np.array_equal(fractional_delay(np.ones(50), 1000.0), np.zeros(50))
    assert np.array_equal(fractional_delay(np.ones(50), -1000.0), np.zeros(50))
    ramp = np.arange(200.0)
    assert np.max(np.abs(fractional_delay(ramp, -2.5)[50:150] - (ramp[50:150] + 2.5))) < 1e-3


# ------------------------------------------------------------ microphone and levels


@pytest.mark.parametrize("mic_noise_dbfs", [-75.0, -60.0])
def test_quantisation_and_mic_noise_when_silent(mic_noise_dbfs):
    y = render_recording(FS_HZ, 1.0, 0.0, 0.5, mic_noise_dbfs=mic_noise_dbfs, seed=2)
    codes = y * 32768
    assert np.array_equal(codes, np.round(codes))
    tol_db = 1.0
    assert abs(_rms_db(y) - mic_noise_dbfs) < tol_db


def test_sample_rate_22050_works():
    # PWM (16 kHz) is above Nyquist here and blade-pass harmonics above ~10 kHz fade
    # out; the overall level is still the configured one.
    y = render_recording(22050, 2.0, 0.5, None, seed=1)
    assert y.size == 44100 and np.all(np.isfinite(y))
    tol_db = 0.5
    assert abs(_rms_db(y) - (-22.0)) < tol_db


def test_clipping_is_logged_once(caplog):
    loud = SourceParams(level_at_half_duty_dbfs=-3.0)
    world = AcousticWorld(FS_HZ, source=loud, seed=0)
    with caplog.at_level(logging.WARNING, logger="sim.acoustics"):
        y1 = world.render(1.0, 0.1, n_samples=20000)
        world.render(1.0, 0.1, n_samples=20000)
    assert np.max(np.abs(y1)) <= 1.0
    assert sum("clipped" in r.message for r in caplog.records) == 1


def test_invalid_inputs_raise():
    world = AcousticWorld(FS_HZ)
    with pytest.raises(ValueError, match="n_samples"):
        world.render(0.5, 0.5)
    with pytest.raises(ValueError, match="duty"):
        world.render(1.5, 0.5, n_samples=10)
    with pytest.raises(ValueError, match="distance_m"):
        world.render(0.5, -0.1, n_samples=10)
    with pytest.raises(ValueError, match="inconsistent"):
        world.render(np.full(10, 0.5), np.full(11, 0.5))
    with pytest.raises(ValueError, match="n_blades"):
        SourceParams(n_blades=0)


# ------------------------------------------------------------------ real recording


@pytest.fixture(scope="module")
def real_segment(real_wav):
    x, fs_hz = load_real_recording(real_wav)
    assert fs_hz == 22050 and x.dtype == np.float64 and np.max(np.abs(x)) <= 1.0
    return x[5 * fs_hz:9 * fs_hz], fs_hz


def test_add_reflection_on_real_recording(real_segment):
    x, fs_hz = real_segment
    distance_m = 0.4
    y = add_reflection(x, fs_hz, distance_m)
    expected_lag = 2 * distance_m / SPEED_OF_SOUND_20C_M_S * fs_hz
    tol_samples = 1.0
    # The recording is strongly low-pass, so its own autocorrelation dominates small
    # lags; what the wall adds to the autocorrelation peaks at the echo lag.
    acf_added = (scipy.signal.correlate(y, y, method="fft") - scipy.signal.correlate(x, x, method="fft"))
    lags = scipy.signal.correlation_lags(y.size, y.size)
    sel = (lags > 5) & (lags < 400)
    assert abs(lags[sel][np.argmax(acf_added[sel])] - expected_lag) <= tol_samples
    assert abs(_peak_lag(y - x, x, 400) - expected_lag) <= tol_samples
    # And the spectrum ratio ripples with period c / (2 d).
    period_hz, _ = _ripple(y, x, fs_hz, band_hz=(200.0, 9000.0))
    tol_hz = 0.02 * SPEED_OF_SOUND_20C_M_S / (2 * distance_m)
    assert abs(period_hz - SPEED_OF_SOUND_20C_M_S / (2 * distance_m)) < tol_hz


def test_add_reflection_time_varying_distance(real_segment):
    x, fs_hz = real_segment
    distance_m = np.linspace(0.2, 0.8, x.size)
    y = add_reflection(x, fs_hz, distance_m)
    assert y.shape == x.shape and np.all(np.isfinite(y))
    quarter = x.size // 8
    for seg in (slice(0, quarter), slice(x.size - quarter, x.size)):
        mean_distance_m = float(np.mean(distance_m[seg]))
        expected_lag = 2 * mean_distance_m / SPEED_OF_SOUND_20C_M_S * fs_hz
        tol_samples = 3.0  # the distance sweeps ~4 samples of delay within a segment
        assert abs(_peak_lag(y[seg] - x[seg], x[seg], 400) - expected_lag) <= tol_samples
    assert np.array_equal(add_reflection(x, fs_hz, None), x)


# ---------------------------------------------------------------------------- WAV


@pytest.mark.parametrize("dtype,tol", [("int16", 0.0), ("int32", 0.0), ("float32", 1e-7)])
def test_write_wav_round_trip(tmp_path, dtype, tol):
    y = render_recording(22050, 0.2, 0.6, 0.5, seed=1)  # multiples of 1/32768
    path = tmp_path / f"sim_{dtype}.wav"
    write_wav(path, y, 22050, dtype=dtype)
    fs_hz, data = scipy.io.wavfile.read(path)
    assert fs_hz == 22050 and data.dtype == np.dtype(dtype) and data.shape == y.shape
    back, fs_back = load_real_recording(path)
    assert fs_back == 22050
    assert np.max(np.abs(back - y)) <= tol
    with pytest.raises(ValueError):
        write_wav(path, y, 22050, dtype="int8")
