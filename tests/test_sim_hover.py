"""sim.hover: the hover throttle process and the autopilot's reports of it."""

from __future__ import annotations

import numpy as np
import pytest

from sim.hover import autopilot_reports, hover_duty

FS_HZ = 1000.0


def test_hover_duty_has_the_asked_mean_std_and_correlation_time():
    x = hover_duty(600_000, FS_HZ, 0.45, 0.016, 0.2, seed=3)
    assert x.mean() == pytest.approx(0.45, abs=0.002)
    assert x.std() == pytest.approx(0.016, rel=0.05)
    d = x - x.mean()
    lag = int(0.2 * FS_HZ)
    rho = float(d[:-lag] @ d[lag:]) / float(d @ d)
    assert rho == pytest.approx(np.exp(-1.0), abs=0.05)
    assert np.array_equal(hover_duty(10, FS_HZ, 0.5, 0.0, 0.2), np.full(10, 0.5))


def test_reports_are_whole_percent_late_and_at_the_rate():
    duty = np.linspace(0.40, 0.50, 10_000)             # 10 s at 1 kHz
    t, v = autopilot_reports(duty, FS_HZ, 10.0, 0.15, seed=1)
    assert np.allclose(np.diff(t), 0.1)
    assert np.allclose(v * 100, np.round(v * 100))
    # Each value is the duty 0.15 s before it arrived, rounded.
    true_then = np.interp(t - 0.15, np.arange(duty.size) / FS_HZ, duty)
    assert np.all(np.abs(v - true_then) <= 0.005 + 1e-9)
    assert t[0] >= 0.15 and t[0] < 0.25


@pytest.mark.parametrize("kwargs", [dict(report_rate_hz=0.0, latency_s=0.1),
                                    dict(report_rate_hz=10.0, latency_s=-1.0)])
def test_bad_report_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        autopilot_reports(np.zeros(100), FS_HZ, **kwargs)
