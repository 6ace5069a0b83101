"""Wall-distance estimators: the paper's Algorithm 1 and the default cepstral method.

Both are streaming and pure: :meth:`StreamingEstimator.process` takes a block of
samples and the throttle that went with them and returns the updates that block
completed. Time is the sample count divided by the sample rate (plus ``t0_s``), never
a clock, so recordings and simulations run as fast as the CPU allows.

Default method, per update (every ``nfft / 2`` samples, at most 1024)
----------------------------------------------------------------------
1. Welch PSD over the last ``window_s`` (Hann segments of ``nfft``, 50 % overlap,
   updated incrementally: one new segment per update).
2. Reference: the table's tonal-free rows interpolated in dB at each segment's
   throttle, averaged in power over the same segments.
3. ``L = 10 log10(measured) - 10 log10(reference)`` on the band
   ``[min_frequency_hz, max_frequency_hz]``. Bins of tonal lines in the *measured*
   spectrum (blade-pass and motor lines at their current rpm, PWM whine) are masked:
   lines move with rpm, so between table rows they cannot be subtracted.
4. The slow trend of ``L`` (level and tilt differences) is removed by a weighted
   Legendre fit of degree ``detrend_degree``; a Hann taper over the band, the mask
   as zero weight, zero-padding by ``zero_pad``; FFT over frequency (the cepstrum of
   the ratio). ``z(q) = |C(q)|^2 / (sigma^2 sum w^2)`` is the ripple power at quefrency
   ``q`` normalised by the noise of ``L`` itself (``z ~ Exp(1)`` for pure noise).
5. Only quefrencies of walls in ``[min_distance_m, max_distance_m]`` are searched
   (liftering); the peak is refined by Gaussian interpolation.
6. Detection when ``z`` exceeds the CFAR threshold that calibration learned from the
   free-field recordings themselves (see :mod:`companion.calibrate`); inside a
   confirmed track's gate the threshold is lowered by ``ln(cells searched)`` -- the
   same false-alarm rate over fewer cells.
7. :class:`~companion.tracker.WallTracker`: M-of-N confirmation, gating, Kalman
   filtering with the averaging lag removed.
8. ``distance = f(c * q)`` with the geometry of :mod:`companion.physics` and
   ``c`` from the air temperature.

Quality
-------
0 when there is no distance. Otherwise ``1 + 99 * (1 - exp(-m / 6 dB))`` rounded,
where ``m = 10 log10(z / threshold)`` is the detection margin in dB: 1 at the
threshold, 64 at +6 dB, 87 at +12 dB, 97 at +20 dB. It rises monotonically with the
ripple's signal-to-noise ratio, and the reported ``std_m`` falls with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from companion.errors import ConfigError
from companion.physics import (distance_from_path_difference_m, distance_per_path_m,
                               path_difference_m, speed_of_sound_m_s)
from companion.spectra import SegmentPSD, power_db, tonal_mask
from companion.table import PAPER_NFFT, FreeFieldTable
from companion.tracker import Detection, TrackerConfig, WallTracker

METHODS = ("default", "paper")


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the estimators (units in the names)."""

    window_s: float = 0.5
    temperature_c: float = 20.0
    min_distance_m: float = 0.03
    max_distance_m: float = 2.0
    min_frequency_hz: float = 300.0
    max_frequency_hz: float = 20000.0
    source_axial_m: float = 0.15
    source_lateral_m: float = 0.0
    tonal_prominence_db: float = 6.0
    detrend_degree: int = 4
    zero_pad: int = 8
    duty_tolerance: float = 0.025
    tracker: TrackerConfig = field(default_factory=TrackerConfig)

    def __post_init__(self):
        checks = {
            "window_s": 0.01 <= self.window_s <= 30.0,
            "temperature_c": -60.0 <= self.temperature_c <= 70.0,
            "min_distance_m": 0.0 < self.min_distance_m < self.max_distance_m,
            "max_distance_m": self.max_distance_m <= 20.0,
            "min_frequency_hz": 0.0 <= self.min_frequency_hz < self.max_frequency_hz,
            "source_axial_m": self.source_axial_m > 0.0,
            "source_lateral_m": self.source_lateral_m >= 0.0,
            "detrend_degree": 0 <= self.detrend_degree <= 12,
            "zero_pad": 1 <= self.zero_pad <= 64,
            "duty_tolerance": 0.0 <= self.duty_tolerance <= 1.0,
        }
        for key, ok in checks.items():
            if not ok:
                raise ConfigError(f"estimator.{key} = {getattr(self, key)!r} is out of range")

    @property
    def speed_of_sound_m_s(self) -> float:
        return speed_of_sound_m_s(self.temperature_c)


def config_from_mapping(values: dict, base: EstimatorConfig = EstimatorConfig()) -> EstimatorConfig:
    """Build a config from a ``{key: value}`` mapping, naming any unknown key."""
    known = {f.name for f in fields(EstimatorConfig)} - {"tracker"}
    tracker_known = {f.name for f in fields(TrackerConfig)}
    kw, tkw = {}, {}
    for key, value in values.items():
        if key in known:
            kw[key] = type(getattr(base, key))(value)
        elif key in tracker_known:
            tkw[key] = type(getattr(base.tracker, key))(value)
        else:
            raise ConfigError(f"unknown estimator setting {key!r}")
    if tkw:
        kw["tracker"] = TrackerConfig(**{**base.tracker.__dict__, **tkw})
    return EstimatorConfig(**{**{f.name: getattr(base, f.name) for f in fields(base)}, **kw})


@dataclass(frozen=True)
class Estimate:
    """One update of an estimator.

    Attributes
    ----------
    t_s : float
        Time of the newest sample used, s.
    distance_m : float or None
        Microphone-to-wall distance, m; None when there is no confident estimate.
    quality : int
        0-100, monotone in confidence (0 exactly when ``distance_m`` is None).
    std_m : float or None
        One-sigma uncertainty of ``distance_m``, m.
    reason : str or None
        Why there is no distance (``"no wall detected"``, ``"filling window"`` ...).
    """

    t_s: float
    distance_m: float | None
    quality: int
    std_m: float | None = None
    reason: str | None = None
    z: float | None = None
    measured_m: float | None = None   # the window's own peak, before tracking (diagnostics)
    velocity_m_s: float | None = None  # rate of change of the distance (tracker), m/s

    def as_json_dict(self) -> dict:
        return {"t_s": round(self.t_s, 6),
                "distance_m": None if self.distance_m is None else round(self.distance_m, 5),
                "quality": self.quality}


def quality_from_margin(z: float, threshold_z: float) -> int:
    """Quality 1-100 from the detection margin (see the module docstring)."""
    margin_db = 10.0 * math.log10(max(z, 1e-12) / threshold_z)
    return int(round(1 + 99 * (1.0 - math.exp(-max(margin_db, 0.0) / 6.0))))


# --------------------------------------------------------------------------- ripple analysis
class RippleAnalyser:
    """Cepstral ripple analysis of a dB difference on a fixed frequency grid.

    Parameters
    ----------
    freqs_hz : ndarray, shape (B,)
        Frequencies of the spectrum bins (uniform), Hz.
    config : EstimatorConfig

    Notes
    -----
    ``analyse`` returns ``z`` on the quefrency grid ``q_j = j / (n_fft_q * df)`` for
    ``j`` in ``[j_min, j_max]``, the cells of walls between ``min_distance_m`` and
    ``max_distance_m``.
    """

    def __init__(self, freqs_hz: np.ndarray, config: EstimatorConfig):
        self.config = config
        df = float(freqs_hz[1] - freqs_hz[0])
        nyquist = float(freqs_hz[-1])
        f_hi = min(config.max_frequency_hz, 0.93 * nyquist)
        self.band = np.flatnonzero((freqs_hz >= config.min_frequency_hz) & (freqs_hz <= f_hi))
        if self.band.size < 16:
            raise ConfigError("estimator frequency band holds fewer than 16 bins")
        m = self.band.size
        self.df_hz = df
        self.freqs_hz = freqs_hz[self.band]
        self.taper = np.hanning(m + 2)[1:-1]
        x = np.linspace(-1.0, 1.0, m)
        self.vander = np.polynomial.legendre.legvander(x, config.detrend_degree)
        self.n_fft_q = 1 << int(math.ceil(math.log2(m * config.zero_pad)))
        self.dq_s = 1.0 / (self.n_fft_q * df)
        c = config.speed_of_sound_m_s
        geo = (config.source_axial_m, config.source_lateral_m)
        q_lo = float(path_difference_m(config.min_distance_m, *geo)) / c
        q_hi = float(path_difference_m(config.max_distance_m, *geo)) / c
        q_nyq = 1.0 / (2.0 * df)
        if q_hi > 0.9 * q_nyq:
            max_m = float(distance_from_path_difference_m(0.9 * q_nyq * c, *geo))
            raise ConfigError(f"estimator.max_distance_m = {config.max_distance_m} is beyond the "
                              f"reach of this FFT size ({max_m:.2f} m)")
        self.j_min = max(2, int(math.floor(q_lo / self.dq_s)))
        self.j_max = int(math.ceil(q_hi / self.dq_s))
        self.c_m_s = c
        self.geometry = geo
        # Weighted rms bandwidth of the taper, for the delay's Cramer-Rao spread.
        w2 = self.taper ** 2
        fbar = np.sum(w2 * self.freqs_hz) / np.sum(w2)
        self.rms_bandwidth_hz = float(np.sqrt(np.sum(w2 * (self.freqs_hz - fbar) ** 2) / np.sum(w2)))

    @property
    def n_cells(self) -> int:
        return self.j_max - self.j_min + 1

    def analyse(self, diff_db: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Normalised ripple power ``z`` over the searched quefrency cells.

        Parameters
        ----------
        diff_db : ndarray, shape (M,)
            dB difference on the band bins.
        valid : ndarray of bool, shape (M,)
            False for masked (tonal) bins.

        Returns
        -------
        ndarray, shape (j_max - j_min + 1,)
        """
        w = valid.astype(float)
        vw = self.vander * w[:, None]
        coef = np.linalg.lstsq(vw.T @ self.vander, vw.T @ diff_db, rcond=None)[0]
        resid = (diff_db - self.vander @ coef) * w
        n_valid = max(float(w.sum()), 1.0)
        var = float(resid @ resid) / n_valid
        u = self.taper * w
        spec = np.fft.rfft(u * resid, n=self.n_fft_q)[self.j_min:self.j_max + 1]
        power = spec.real ** 2 + spec.imag ** 2
        return power / max(var * float(u @ u), 1e-300)

    def peak(self, z: np.ndarray, lo: int = 0, hi: int | None = None):
        """Strongest cell in ``z[lo:hi]``, refined; returns ``(delay_s, z_peak)``."""
        hi = z.size if hi is None else hi
        seg = z[lo:hi]
        if seg.size == 0:
            return None
        k = lo + int(np.argmax(seg))
        zk = float(z[k])
        delta = 0.0
        if 0 < k < z.size - 1 and z[k - 1] > 0 and z[k + 1] > 0:
            a, b, c = np.log(z[k - 1]), np.log(zk), np.log(z[k + 1])
            den = a - 2 * b + c
            if den < 0:
                delta = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
                zk = float(np.exp(b - 0.25 * (a - c) * delta))
        return (self.j_min + k + delta) * self.dq_s, zk

    def cell_of_distance(self, distance_m: float) -> float:
        """Index into ``z`` (fractional) of a wall distance."""
        q = float(path_difference_m(distance_m, *self.geometry)) / self.c_m_s
        return q / self.dq_s - self.j_min

    def distance_of_delay(self, delay_s: float) -> float:
        return float(distance_from_path_difference_m(self.c_m_s * delay_s, *self.geometry))

    def std_of(self, distance_m: float, z: float) -> float:
        """Cramer-Rao-style 1-sigma spread of the distance for a peak of height ``z``."""
        sigma_tau = 1.0 / (2.0 * math.pi * self.rms_bandwidth_hz * math.sqrt(2.0 * max(z, 1e-9)))
        return float(self.c_m_s * sigma_tau * distance_per_path_m(distance_m, *self.geometry))


# --------------------------------------------------------------------------- streaming base
class StreamingEstimator:
    """Common streaming machinery: segments of ``nfft`` at a hop of ``nfft / 2``.

    Subclasses implement ``_update(t_s, psd, duty)`` for each new segment.
    """

    nfft: int

    def __init__(self, sample_rate_hz: float, nfft: int, t0_s: float = 0.0):
        self.sample_rate_hz = float(sample_rate_hz)
        self.psd = SegmentPSD(nfft, sample_rate_hz)
        self.nfft = nfft
        self.hop = nfft // 2
        self._buf = np.zeros(0)
        self._duty = np.zeros(0)
        self._n_consumed = 0       # samples dropped from the front of _buf so far
        self.t0_s = float(t0_s)

    def process(self, samples: np.ndarray, duty) -> list[Estimate]:
        """Feed a block of samples and its throttle; return the completed updates.

        Parameters
        ----------
        samples : ndarray, shape (n,)
            Audio, float, full scale 1.
        duty : float or ndarray, shape (n,)
            Throttle in [0, 1] for the block, or for each sample; NaN = unknown.

        Returns
        -------
        list of Estimate
        """
        samples = np.asarray(samples, dtype=np.float64).reshape(-1)
        duty = np.broadcast_to(np.asarray(duty, dtype=np.float64), samples.shape)
        self._buf = np.concatenate([self._buf, samples])
        self._duty = np.concatenate([self._duty, duty])
        out = []
        while self._buf.size >= self.nfft:
            seg = self._buf[:self.nfft]
            seg_duty = float(np.mean(self._duty[:self.nfft]))
            t_s = self.t0_s + (self._n_consumed + self.nfft) / self.sample_rate_hz
            problem = segment_problem(seg)
            out.append(self._update(t_s, problem if problem else self.psd(seg), seg_duty))
            self._buf = self._buf[self.hop:]
            self._duty = self._duty[self.hop:]
            self._n_consumed += self.hop
        return out

    def _update(self, t_s, psd, duty) -> Estimate:  # pragma: no cover - abstract
        raise NotImplementedError


class _Window:
    """Ring of the last ``n`` per-segment arrays with a running validity count."""

    def __init__(self, n: int, width: int):
        self.rows = np.zeros((n, width))
        self.ok = np.zeros(n, dtype=bool)
        self.i = 0

    def push(self, row) -> None:
        if row is None:
            self.ok[self.i] = False
        else:
            self.rows[self.i] = row
            self.ok[self.i] = True
        self.i = (self.i + 1) % self.rows.shape[0]

    @property
    def full(self) -> bool:
        return bool(self.ok.all())

    def sum(self) -> np.ndarray:
        return self.rows.sum(axis=0)


def segments_in_window(window_s: float, sample_rate_hz: float, nfft: int) -> int:
    """Number of 50 %-overlapping segments of ``nfft`` that fit in ``window_s``."""
    n = int(round(window_s * sample_rate_hz))
    return max(1, 1 + (n - nfft) // (nfft // 2)) if n >= nfft else 1


#: Samples at or above this magnitude count as clipped.
CLIP_LEVEL = 0.999


def segment_problem(seg: np.ndarray) -> str | None:
    """Why a segment of audio cannot be used, or None. Clipping folds harmonics over
    the whole spectrum, which would look like anything but the free-field spectrum."""
    if not np.all(np.isfinite(seg)):
        return "audio not finite (NaN/inf)"
    if np.count_nonzero(np.abs(seg) >= CLIP_LEVEL) > 0.01 * seg.size:
        return "audio clipped"
    return None


def _nan_reason(psd, duty, table, tolerance):
    if isinstance(psd, str):
        return psd
    if not np.isfinite(duty):
        return "throttle unknown"
    if not table.covers(duty, tolerance):
        return (f"throttle {duty:.3f} outside the table's "
                f"{table.duties[0]:.2f}-{table.duties[-1]:.2f}")
    return None


class DefaultEstimator(StreamingEstimator):
    """The default cepstral method (see the module docstring).

    Parameters
    ----------
    table : FreeFieldTable
        Free-field table of the vehicle at this sample rate.
    config : EstimatorConfig
    t0_s : float
        Time of the first sample, s.
    """

    def __init__(self, table: FreeFieldTable, config: EstimatorConfig = EstimatorConfig(),
                 t0_s: float = 0.0):
        super().__init__(table.sample_rate_hz, table.nfft, t0_s)
        self.table = table
        self.config = config
        self.analyser = RippleAnalyser(table.freqs_hz, config)
        band = self.analyser.band
        self._band = band
        self._lo = max(0, band[0] - 12)
        self._hi = min(table.freqs_hz.size, band[-1] + 13)
        self.n_segments = segments_in_window(config.window_s, self.sample_rate_hz, self.nfft)
        width = self._hi - self._lo
        self._meas = _Window(self.n_segments, width)
        self._ref = _Window(self.n_segments, width)
        self._ref_cache = (None, None)
        self._mask_cache = (None, None)
        self._duty_ring = np.full(self.n_segments, np.nan)
        self._duty_i = 0
        self.lag_s = (self.nfft + (self.n_segments - 1) * self.hop) / (2.0 * self.sample_rate_hz)
        thr = table.z_threshold(config.window_s)
        # The table's threshold was learned over its own search range; a different
        # range has a different number of cells (max of n Exp(1) variables).
        cells_cal = table.cfar.get("n_cells")
        if cells_cal:
            thr += math.log(self.analyser.n_cells / float(cells_cal))
        self.threshold_z = thr
        self.tracker = WallTracker(config.tracker)

    def _reference(self, duty: float) -> np.ndarray:
        key, val = self._ref_cache
        if key != duty:
            val = 10.0 ** (self.table.interpolate_reference_db(duty)[self._lo:self._hi] / 10.0)
            self._ref_cache = (duty, val)
        return val

    def _table_lines(self) -> np.ndarray:
        """Expected line bins over the window's throttle range (band bins)."""
        lo, hi = float(np.min(self._duty_ring)), float(np.max(self._duty_ring))
        key = (round(lo, 4), round(hi, 4))
        if self._mask_cache[0] != key:
            mask = self.table.tonal_mask_at(lo)
            if key[1] != key[0]:
                mask = mask | self.table.tonal_mask_at(hi)
            self._mask_cache = (key, mask[self._band])
        return self._mask_cache[1]

    def spectra(self):
        """Current ``(measured_db, reference_db, valid)`` on the band bins (for plots)."""
        meas_db = power_db(self._meas.sum())
        ref_db = power_db(self._ref.sum())
        off = self._band[0] - self._lo
        sl = slice(off, off + self._band.size)
        lines = tonal_mask(meas_db, self.config.tonal_prominence_db)[sl] | self._table_lines()
        return meas_db[sl], ref_db[sl], ~lines

    def _update(self, t_s, psd, duty) -> Estimate:
        reason = _nan_reason(psd, duty, self.table, self.config.duty_tolerance)
        if reason is None:
            self._meas.push(psd[self._lo:self._hi])
            self._ref.push(self._reference(duty))
            self._duty_ring[self._duty_i] = duty
            self._duty_i = (self._duty_i + 1) % self.n_segments
        else:
            self._meas.push(None)
            self._ref.push(None)
        if reason is None and not self._meas.full:
            reason = "filling window"
        if reason is not None:
            self.tracker.update(t_s, None, None, self.lag_s)
            return Estimate(t_s, None, 0, reason=reason)
        meas_db, ref_db, valid = self.spectra()
        if np.ptp(meas_db) < 1e-9 or not np.any(valid):
            self.tracker.update(t_s, None, None, self.lag_s)
            return Estimate(t_s, None, 0, reason="silent audio")
        z = self.analyser.analyse(meas_db - ref_db, valid)
        return self._decide(t_s, z)

    def _detection(self, pk, threshold):
        delay_s, zp = pk
        d = self.analyser.distance_of_delay(delay_s)
        return Detection(d, self.analyser.std_of(d, zp), zp, threshold)

    def _decide(self, t_s: float, z: np.ndarray) -> Estimate:
        an = self.analyser
        thr = self.threshold_z
        gated = other = None
        best = an.peak(z)
        gate = self.tracker.gate(t_s, self.lag_s, an.std_of(1.0, thr))
        lo = hi = None
        if gate is not None:
            centre, half = gate
            lo = max(0, int(math.floor(an.cell_of_distance(centre - half))))
            hi = min(z.size, int(math.ceil(an.cell_of_distance(centre + half))) + 1)
            if hi > lo:
                # Same false-alarm rate over fewer cells: lower the threshold by ln(ratio).
                thr_gate = max(thr - math.log(z.size / (hi - lo)), 0.5 * thr)
                pk = an.peak(z, lo, hi)
                if pk[1] >= thr_gate:
                    gated = self._detection(pk, thr_gate)
        if best[1] >= thr:
            det = self._detection(best, thr)
            if gated is None or abs(det.distance_m - gated.distance_m) > 1e-9:
                if lo is None or not (lo <= an.cell_of_distance(det.distance_m) < hi):
                    other = det
        tracked = self.tracker.update(t_s, gated, other, self.lag_s)
        if tracked is None:
            return Estimate(t_s, None, 0, reason="no wall detected", z=best[1])
        d, std = tracked
        return Estimate(t_s, d, quality_from_margin(gated.z, gated.threshold_z), std_m=std,
                        z=gated.z, measured_m=gated.distance_m,
                        velocity_m_s=self.tracker.velocity_m_s)


class PaperEstimator(StreamingEstimator):
    """The paper's Algorithm 1, faithfully (the reference to beat).

    1024-point Hann spectra averaged over ``window_s`` (time-averaged, 50 % overlap);
    the nearest table row; ``L = measured - free-field`` in dB; every other bin of the
    first 512 (256 values); a 256-point FFT; the argmax of its magnitude over bins
    1-128 (bin 0 is the mean of ``L``); ``d = c * dt / 2``. Steps are
    ``c / (4 * 256 * 2 fs / 1024)``: 7.8 mm at 44.1 kHz, range ~1 m. It has no notion
    of confidence: it always reports a distance, with a quality from the peak-to-mean
    ratio of ``|FFT(L)|`` (``10 * ratio``, capped at 100).
    """

    def __init__(self, table: FreeFieldTable, config: EstimatorConfig = EstimatorConfig(),
                 t0_s: float = 0.0):
        super().__init__(table.sample_rate_hz, PAPER_NFFT, t0_s)
        self.table = table
        self.config = config
        self.n_segments = segments_in_window(config.window_s, self.sample_rate_hz, PAPER_NFFT)
        self._meas = _Window(self.n_segments, PAPER_NFFT // 2 + 1)
        self.step_s = 1.0 / (256 * 2 * self.sample_rate_hz / PAPER_NFFT)
        self.step_m = config.speed_of_sound_m_s * self.step_s / 2.0

    def _update(self, t_s, psd, duty) -> Estimate:
        reason = _nan_reason(psd, duty, self.table, self.config.duty_tolerance)
        self._meas.push(psd if reason is None else None)
        if reason is None and not self._meas.full:
            reason = "filling window"
        if reason is not None:
            return Estimate(t_s, None, 0, reason=reason)
        level_db = power_db(self._meas.sum() / self.n_segments)
        diff = (level_db - self.table.nearest_paper_row_db(duty))[0:512:2]
        mag = np.abs(np.fft.fft(diff, 256))[1:129]
        k = int(np.argmax(mag)) + 1
        d = self.config.speed_of_sound_m_s * k * self.step_s / 2.0
        quality = int(min(100, round(10 * mag.max() / max(mag.mean(), 1e-12))))
        return Estimate(t_s, d, max(quality, 1))


def make_estimator(method: str, table: FreeFieldTable, config: EstimatorConfig = EstimatorConfig(),
                   t0_s: float = 0.0) -> StreamingEstimator:
    """Estimator by name: ``"default"`` or ``"paper"``."""
    if method == "default":
        return DefaultEstimator(table, config, t0_s)
    if method == "paper":
        return PaperEstimator(table, config, t0_s)
    raise ConfigError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
