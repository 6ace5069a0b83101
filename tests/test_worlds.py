"""Physics checks of sim.worlds: per-rotor image paths, low-pass walls, rotor sessions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.acoustics import SPEED_OF_SOUND_20C_M_S, Geometry, SourceParams, image_path_gain_delay
from sim.worlds import (RotorLayout, Wall, compose_microphone, distance_for_ratio, reflection_ratio,
                        render_rotor_sources, rotor_paths, rotor_rpm_factors)

FS_HZ = 44100
C = SPEED_OF_SOUND_20C_M_S


def _delay_samples(y: np.ndarray, x: np.ndarray, fs_hz: float, band_hz=(500.0, 15000.0)) -> float:
    """Delay of ``y`` behind ``x`` from the slope of the cross-spectrum's phase, samples."""
    n = 1 << int(math.ceil(math.log2(2 * x.size)))
    X, Y = np.fft.rfft(x, n), np.fft.rfft(y, n)
    f = np.fft.rfftfreq(n, 1.0 / fs_hz)
    sel = (f >= band_hz[0]) & (f <= band_hz[1])
    phase = np.unwrap(np.angle(Y[sel] * np.conj(X[sel])))
    slope = np.polyfit(2 * np.pi * f[sel], phase, 1)[0]
    return -slope * fs_hz


def _white(n: int, seed: int) -> np.ndarray:
    return 0.05 * np.random.default_rng(seed).standard_normal(n)


def test_each_rotor_image_arrives_after_its_geometric_path_difference():
    layout = RotorLayout.quad(centre_axial_m=0.12, arm_axial_m=0.08, arm_lateral_m=0.08)
    d = 0.35
    paths = rotor_paths(layout, d)
    r0 = paths["direct_m"].min()
    x = _white(8192, 1)
    for i in range(layout.n_rotors):
        src = np.zeros((4, x.size))
        src[i] = x
        kw = dict(mic_noise_dbfs=-np.inf, quantize_16bit=False)
        free = compose_microphone(src, FS_HZ, layout, None, None, **kw)
        wall = compose_microphone(src, FS_HZ, layout, Wall(0.9), d, **kw)
        direct_delay = _delay_samples(free, x, FS_HZ)
        image_delay = _delay_samples(wall - free, x, FS_HZ)
        assert direct_delay == pytest.approx((paths["direct_m"][i] - r0) / C * FS_HZ, abs=0.02)
        # The image comes the geometric path difference after its own rotor's direct sound.
        expected = (paths["image_m"][i] - paths["direct_m"][i]) / C * FS_HZ
        assert image_delay - direct_delay == pytest.approx(expected, abs=0.02)
        # ... with the amplitude of the image-source model.
        # (away from the ends, where the image reads the silence before the start)
        gain = np.std((wall - free)[200:-200]) / np.std(free[200:-200])
        assert gain == pytest.approx(0.9 * paths["image_ratio"][i], rel=0.02)
    # Rotors nearer the wall have the shorter extra path (2 d - 2 x on the axis).
    extra = paths["image_m"] - paths["direct_m"]
    assert extra[0] < extra[2] and extra[1] < extra[3] and np.all(extra < 2 * d)


def test_a_point_layout_is_the_single_source_of_sim_acoustics():
    geometry = Geometry(source_axial_m=0.12, source_lateral_m=0.07, reflection_coefficient=0.8)
    layout = RotorLayout.point(0.12, 0.07)
    for d in (0.1, 0.4, 0.9):
        gain, delay_s = image_path_gain_delay(d, geometry)
        p = rotor_paths(layout, d)
        assert reflection_ratio(layout, 0.8, d) == pytest.approx(float(gain), rel=1e-12)
        assert np.allclose((p["image_m"] - p["direct_m"]) / C, float(delay_s), rtol=1e-12)
        assert np.sum(p["weight"] ** 2) == pytest.approx(1.0)
    # Without a lateral offset, a = R s / (s + 2 d).
    assert reflection_ratio(RotorLayout.point(0.1), 0.9, 0.3) == pytest.approx(0.9 * 0.1 / 0.7)


def test_distance_for_ratio_inverts_the_ratio_and_refuses_what_is_out_of_reach():
    for layout in (RotorLayout.point(0.12), RotorLayout.point(0.04, 0.1),
                   RotorLayout.quad(0.12, 0.08, 0.08)):
        for a_db in (-14.0, -22.0, -28.0):
            d = distance_for_ratio(layout, 0.85, 10 ** (a_db / 20))
            if d is not None:
                assert 0.08 <= d <= 1.0
                assert 20 * math.log10(reflection_ratio(layout, 0.85, d)) == pytest.approx(a_db, abs=1e-6)
    # s = 0.2 m, R = 0.6: a >= 0.6 * 0.2 / 2.2 (-25.3 dB) at 1 m, so -30 dB is out of reach.
    assert distance_for_ratio(RotorLayout.point(0.2), 0.6, 10 ** (-30 / 20)) is None
    assert distance_for_ratio(RotorLayout.point(0.04), 0.6, 10 ** (-10 / 20)) is None


def test_a_low_passed_wall_leaves_no_ripple_above_its_cutoff():
    layout = RotorLayout.point(0.15, n_rotors=1)
    d, cutoff = 0.3, 4000.0

    def transfer_db(wall):
        # Three periods of one noise and the middle period of the output: the delay and
        # the filter act circularly there, so Y / X is the wall's transfer exactly.
        x = _white(1 << 15, 2)
        y = compose_microphone(np.tile(x, 3)[None, :], FS_HZ, layout, wall, d,
                               mic_noise_dbfs=-np.inf, quantize_16bit=False)[x.size:2 * x.size]
        return np.fft.rfftfreq(x.size, 1.0 / FS_HZ), 20 * np.log10(np.abs(np.fft.rfft(y) / np.fft.rfft(x)))

    f, ratio_db = transfer_db(Wall(0.9, cutoff))
    a = reflection_ratio(layout, 0.9, d)
    # Full ripple (20 / ln 10) a well below the cutoff, none an octave above it.
    low = (f > 300) & (f < 0.4 * cutoff)
    high = (f > 2 * cutoff) & (f < 18000)
    ripple_low = 0.5 * (np.percentile(ratio_db[low], 99) - np.percentile(ratio_db[low], 1))
    ripple_high = np.max(np.abs(ratio_db[high]))
    assert ripple_low == pytest.approx(20 / math.log(10) * a, rel=0.1)
    assert ripple_high < 0.02 * ripple_low
    # And the unfiltered wall ripples everywhere.
    _, flat_db = transfer_db(Wall(0.9))
    ripple_flat = 0.5 * (np.percentile(flat_db[high], 99) - np.percentile(flat_db[high], 1))
    assert ripple_flat == pytest.approx(20 / math.log(10) * a, rel=0.1)


def test_rotor_sessions_differ_and_each_rotor_has_the_vehicle_level():
    params = SourceParams(rotor_rpm_spread=0.02, level_at_half_duty_dbfs=-20.0)
    a, b = rotor_rpm_factors(4, 0.02, 1), rotor_rpm_factors(4, 0.02, 2)
    assert np.all(np.abs(a - 1) <= 0.02) and not np.allclose(a, b)
    assert np.array_equal(a, rotor_rpm_factors(4, 0.02, 1))
    src = render_rotor_sources(22050, 1.0, 0.5, params, session_seed=1, seed=3)
    assert src.shape == (4, 22050)
    level_db = 10 * np.log10(np.mean(src ** 2, axis=1))
    assert np.allclose(level_db, -20.0, atol=0.7)
    # Independent rotors weighted by sum w^2 = 1: the vehicle's level at the microphone.
    y = compose_microphone(src, 22050, RotorLayout.point(0.15), None, None, mic_noise_dbfs=-np.inf)
    assert 10 * np.log10(np.mean(y ** 2)) == pytest.approx(-20.0, abs=0.7)
    # Another recording of the same session: other noise, the same rotor rpm pattern.
    other = render_rotor_sources(22050, 1.0, 0.5, params, session_seed=1, seed=4)
    assert not np.allclose(other, src)


def test_a_rotor_at_or_beyond_the_wall_is_refused():
    with pytest.raises(ValueError):
        rotor_paths(RotorLayout.quad(0.0, 0.1, 0.05), 0.05)
