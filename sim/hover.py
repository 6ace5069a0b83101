"""A hovering vehicle's throttle, and that throttle as its autopilot reports it.

A multicopter that holds attitude and position does not hold its throttle: the
controllers move the collective duty by a percent or two around the hover value, with
a correlation time of a fraction of a second (PX4 SITL in a calm hover: ``VFR_HUD``
throttle 0.39-0.52, std 0.016). :func:`hover_duty` models that as an
Ornstein-Uhlenbeck process, per audio sample. A companion computer does not see that
duty: it sees the autopilot's messages, a few to a few tens per second, some
tens of milliseconds late and (``VFR_HUD.throttle``) rounded to a whole percent --
:func:`autopilot_reports`.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

__all__ = ["hover_duty", "autopilot_reports"]


def hover_duty(n_samples: int, sample_rate_hz: float, mean_duty: float, std_duty: float,
               correlation_time_s: float, seed: int | None = 0) -> np.ndarray:
    """Hover-like throttle: an Ornstein-Uhlenbeck process sampled at the audio rate.

    The exact discretisation ``x[k+1] = phi x[k] + sqrt(1 - phi^2) std e[k]`` with
    ``phi = exp(-1 / (fs tau))``, started in its stationary distribution (no
    transient), so the autocorrelation is ``std^2 exp(-|lag| / tau)``.

    Parameters
    ----------
    n_samples : int
        Number of samples.
    sample_rate_hz : float
        Sample rate, Hz.
    mean_duty : float
        Mean throttle duty, in [0, 1].
    std_duty : float
        Standard deviation of the duty (>= 0; 0 gives a constant ``mean_duty``).
    correlation_time_s : float
        Correlation time ``tau``, s (> 0).
    seed : int or None
        Seed of the process.

    Returns
    -------
    ndarray, shape (n_samples,)
        Duty per sample, clipped to [0, 1].
    """
    if n_samples < 0:
        raise ValueError(f"n_samples must be >= 0, got {n_samples}")
    if not (sample_rate_hz > 0 and correlation_time_s > 0 and std_duty >= 0):
        raise ValueError("sample_rate_hz and correlation_time_s must be > 0, std_duty >= 0")
    if not 0.0 <= mean_duty <= 1.0:
        raise ValueError(f"mean_duty must be in [0, 1], got {mean_duty}")
    if std_duty == 0.0 or n_samples == 0:
        return np.full(n_samples, float(mean_duty))
    rng = np.random.default_rng(seed)
    phi = math.exp(-1.0 / (sample_rate_hz * correlation_time_s))
    e = rng.standard_normal(n_samples) * (std_duty * math.sqrt(1.0 - phi * phi))
    x0 = std_duty * rng.standard_normal()
    x, _ = scipy.signal.lfilter([1.0], [1.0, -phi], e, zi=[phi * x0])
    return np.clip(mean_duty + x, 0.0, 1.0)


def autopilot_reports(duty: np.ndarray, sample_rate_hz: float, report_rate_hz: float,
                      latency_s: float, *, step: float = 0.01,
                      seed: int | None = 0) -> tuple[np.ndarray, np.ndarray]:
    """The throttle as an autopilot's telemetry reports it.

    The duty is sampled every ``1 / report_rate_hz`` (the first sample at a random
    phase within the first period), rounded to multiples of ``step`` (``VFR_HUD``'s
    whole percent) and arrives ``latency_s`` after the instant it describes.

    Parameters
    ----------
    duty : ndarray, shape (n,)
        True duty per audio sample (sample ``i`` at ``i / sample_rate_hz`` s).
    sample_rate_hz : float
        Audio sample rate, Hz.
    report_rate_hz : float
        Message rate, Hz (> 0).
    latency_s : float
        Age of each value when it arrives, s (>= 0).
    step : float
        Quantisation of the reported value (0 for none).
    seed : int or None
        Seed of the sampling phase.

    Returns
    -------
    times_s : ndarray, shape (m,)
        Arrival time of each report, s, increasing (on the audio's time axis).
    values : ndarray, shape (m,)
        Reported duty.
    """
    duty = np.asarray(duty, dtype=float)
    if not (report_rate_hz > 0 and latency_s >= 0 and step >= 0):
        raise ValueError("report_rate_hz must be > 0, latency_s and step >= 0")
    duration_s = duty.size / sample_rate_hz
    phase_s = np.random.default_rng(seed).uniform(0.0, 1.0 / report_rate_hz)
    sampled_s = np.arange(phase_s, duration_s, 1.0 / report_rate_hz)
    values = duty[np.minimum((sampled_s * sample_rate_hz).astype(np.int64), duty.size - 1)]
    if step > 0:
        values = np.round(values / step) * step
    return sampled_s + latency_s, values
