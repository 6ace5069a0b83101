"""Spectra, tonal masking and geometry against analytic cases."""

import numpy as np
import pytest
from scipy.signal import welch

from companion.estimation.physics import (distance_from_path_difference_m, path_difference_m,
                                          speed_of_sound_m_s)
from companion.estimation.spectra import SegmentPSD, default_nfft, power_db, tonal_mask


@pytest.mark.parametrize("fs, nfft", [(44100, 2048), (22050, 1024), (48000, 512)])
def test_segment_psd_matches_scipy_welch(fs, nfft):
    x = np.random.default_rng(1).normal(size=fs)
    ours = SegmentPSD(nfft, fs).welch(x)
    f, theirs = welch(x, fs, window="hann", nperseg=nfft, noverlap=nfft // 2, detrend=False)
    np.testing.assert_allclose(ours, theirs, rtol=1e-10)
    np.testing.assert_allclose(SegmentPSD(nfft, fs).freqs_hz, f)


def test_default_nfft_keeps_hop_within_1024_samples():
    for fs in (16000, 22050, 44100, 48000, 96000):
        assert default_nfft(fs) // 2 <= 1024


def test_tonal_mask_finds_lines_but_not_a_wall_ripple():
    fs, nfft = 44100, 2048
    psd = SegmentPSD(nfft, fs)
    freqs = psd.freqs_hz
    # Ripple of a wall at 0.3 m (a = 0.3): broad, must not be masked.
    ripple_db = 10 * np.log10(1 + 0.09 + 0.6 * np.cos(2 * np.pi * freqs * 2 * 0.3 / 343.0))
    spectrum = -60 + ripple_db
    assert not tonal_mask(spectrum).any()
    # A line at 3 kHz, 20 dB up: masked, with its neighbours.
    k = int(round(3000 / (fs / nfft)))
    spectrum[k] += 20
    mask = tonal_mask(spectrum)
    assert mask[k - 2:k + 3].all() and mask.sum() == 5


def test_speed_of_sound_formula():
    assert speed_of_sound_m_s(0.0) == pytest.approx(331.3)
    assert speed_of_sound_m_s(20.0) == pytest.approx(343.2, abs=0.05)
    # 3 % between 0 and 20 °C: the systematic error the issue warns about.
    assert speed_of_sound_m_s(20.0) / speed_of_sound_m_s(0.0) - 1 == pytest.approx(0.0360, abs=1e-3)


@pytest.mark.parametrize("lateral_m", [0.0, 0.05, 0.12])
def test_geometry_inverse_round_trip(lateral_m):
    d = np.linspace(0.02, 3.0, 50)
    delta = path_difference_m(d, 0.15, lateral_m)
    np.testing.assert_allclose(distance_from_path_difference_m(delta, 0.15, lateral_m), d,
                               atol=1e-12)
    if lateral_m == 0.0:
        np.testing.assert_allclose(delta, 2 * d)
    else:
        assert np.all(delta < 2 * d)   # the image path is shortened by the lateral offset


def test_power_db_floors_silence():
    assert np.isfinite(power_db(np.zeros(3))).all()
