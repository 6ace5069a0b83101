"""Power spectra: Hann-windowed segments, Welch averaging, tonal-bin detection.

All functions take and return numpy arrays; nothing here does I/O. The one-sided
power spectral density of a segment matches ``scipy.signal.welch(x, fs,
window="hann", nperseg=nfft, noverlap=nfft // 2, detrend=False)`` (a test checks
it), so the tables built from whole recordings and the spectra averaged on the fly
are on the same scale.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


def default_nfft(sample_rate_hz: float) -> int:
    """FFT size of the default method for a sample rate: about 46 ms, a power of two.

    2048 at 44.1/48 kHz, 1024 at 22.05 kHz. Long enough that the Hann window's own
    autocorrelation keeps most of the ripple of walls 1.5 m away; the hop (nfft/2)
    stays at most 1024 samples so that there is an update at least every 1024 samples.
    """
    return 2048 if sample_rate_hz > 32000 else 1024


def hann_periodic(n: int) -> np.ndarray:
    """Periodic Hann window of length ``n`` (the DFT-even form ``scipy`` uses for spectra)."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)


class SegmentPSD:
    """One-sided PSD of Hann-windowed segments of ``nfft`` samples.

    Parameters
    ----------
    nfft : int
        Segment length and FFT size, samples.
    sample_rate_hz : float
        Sample rate, Hz.
    """

    def __init__(self, nfft: int, sample_rate_hz: float):
        self.nfft = int(nfft)
        self.sample_rate_hz = float(sample_rate_hz)
        self.hop = self.nfft // 2
        self.window = hann_periodic(self.nfft)
        scale = np.full(self.nfft // 2 + 1, 2.0 / (self.sample_rate_hz * np.sum(self.window ** 2)))
        scale[0] /= 2.0
        if self.nfft % 2 == 0:
            scale[-1] /= 2.0
        self._scale = scale
        self.freqs_hz = np.fft.rfftfreq(self.nfft, 1.0 / self.sample_rate_hz)
        self._windowed = self._square = None      # buffers of into(), made on first use

    @property
    def n_bins(self) -> int:
        return self.nfft // 2 + 1

    def __call__(self, segments: np.ndarray) -> np.ndarray:
        """PSD of segments.

        Parameters
        ----------
        segments : ndarray, shape (..., nfft)
            Time-domain segments.

        Returns
        -------
        ndarray, shape (..., nfft // 2 + 1)
            Power spectral density, units²/Hz.
        """
        spec = np.fft.rfft(segments * self.window, axis=-1)
        return (spec.real ** 2 + spec.imag ** 2) * self._scale

    def into(self, segment: np.ndarray, lo: int, hi: int, out: np.ndarray) -> np.ndarray:
        """Bins ``lo:hi`` of the PSD of one segment, written into ``out``.

        The same values as ``self(segment)[lo:hi]`` (the same operations, bin by bin),
        through preallocated buffers: a streaming estimator calls this for every
        segment, and temporaries are a good part of that cost.

        Parameters
        ----------
        segment : ndarray, shape (nfft,)
        lo, hi : int
            Bins wanted.
        out : ndarray, shape (hi - lo,), float64

        Returns
        -------
        ndarray
            ``out``.
        """
        if self._windowed is None:
            self._windowed = np.empty(self.nfft)
            self._square = np.empty(self.n_bins)
        spec = np.fft.rfft(np.multiply(segment, self.window, out=self._windowed))[lo:hi]
        np.square(spec.real, out=out)
        tmp = np.square(spec.imag, out=self._square[:hi - lo])
        out += tmp
        out *= self._scale[lo:hi]
        return out

    def frames(self, x: np.ndarray) -> np.ndarray:
        """PSD of every full segment of ``x`` at a hop of ``nfft // 2``.

        Parameters
        ----------
        x : ndarray, shape (n,)

        Returns
        -------
        ndarray, shape (n_segments, nfft // 2 + 1)
            ``n_segments = 1 + (n - nfft) // hop`` (0 when ``n < nfft``).
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape[0] < self.nfft:
            return np.empty((0, self.n_bins))
        segs = sliding_window_view(x, self.nfft)[:: self.hop]
        out = np.empty((segs.shape[0], self.n_bins))
        # Chunked so that a long recording does not need all windowed copies at once.
        for i in range(0, segs.shape[0], 512):
            out[i:i + 512] = self(segs[i:i + 512])
        return out

    def welch(self, x: np.ndarray) -> np.ndarray:
        """Welch average over all segments of ``x``, shape (nfft // 2 + 1,)."""
        frames = self.frames(x)
        if frames.shape[0] == 0:
            raise ValueError(f"need at least {self.nfft} samples, got {len(x)}")
        return frames.mean(axis=0)


def power_db(psd: np.ndarray) -> np.ndarray:
    """``10 log10(psd)``, floored at 1e-30 so that digital silence stays finite."""
    return 10.0 * np.log10(np.maximum(psd, 1e-30))


#: The running median a tonal line must stand above spans this many bins (wide against a
#: line's Hann main lobe, narrow against the reflection ripple's period).
TONAL_MEDIAN_BINS = 21
#: A tonal line's mask is widened by this many bins each side (the Hann main lobe).
TONAL_HALFWIDTH_BINS = 2
#: Bins beyond a band's edges that the tonal mask of its edge bins depends on.
TONAL_CONTEXT_BINS = TONAL_MEDIAN_BINS // 2 + TONAL_HALFWIDTH_BINS


def tonal_mask(spectrum_db: np.ndarray, prominence_db: float = 6.0,
               median_bins: int = TONAL_MEDIAN_BINS,
               halfwidth_bins: int = TONAL_HALFWIDTH_BINS) -> np.ndarray:
    """Bins that belong to narrow tonal peaks (blade-pass and motor lines, PWM whine).

    A bin is tonal when it stands ``prominence_db`` above the running median of the
    spectrum over ``median_bins``; the mask is widened by ``halfwidth_bins`` on both
    sides to cover the Hann main lobe. Broad structure, including the reflection ripple
    itself (much wider than a few bins or much weaker than ``prominence_db``), stays
    unmasked.

    Parameters
    ----------
    spectrum_db : ndarray, shape (n_bins,) or (n_rows, n_bins)

    Returns
    -------
    ndarray of bool, same shape
    """
    from scipy.ndimage import maximum_filter1d

    spectrum_db = np.asarray(spectrum_db, dtype=float)
    base = running_median(spectrum_db, median_bins)
    peak = spectrum_db - base > prominence_db
    if halfwidth_bins > 0:
        peak = maximum_filter1d(peak, 2 * halfwidth_bins + 1, axis=-1, mode="constant")
    return peak


def running_median(values: np.ndarray, width: int) -> np.ndarray:
    """Running median over ``width`` bins along the last axis (edges mirrored); same shape."""
    from scipy.ndimage import median_filter

    size = [1] * (values.ndim - 1) + [2 * (width // 2) + 1]
    return median_filter(values, size=size, mode="mirror")


def tonal_scale(row_a_db: np.ndarray, row_b_db: np.ndarray, freqs_hz: np.ndarray,
                max_ratio: float = 1.5, median_bins: int = 21) -> float:
    """Frequency ratio by which the tonal lines of spectrum ``a`` moved in spectrum ``b``.

    Rotor lines (blade-pass and motor harmonics) all scale with rpm, so between two
    throttles they move by one common ratio: a shift on a log-frequency axis. The ratio
    maximises the cross-correlation of the two spectra's tonal excess (dB above the
    running median) on that axis. Ratios within 0.4 % of 1 are excluded so that
    fixed lines (PWM whine) do not win.

    Parameters
    ----------
    row_a_db, row_b_db : ndarray, shape (B,)
        Spectra in dB.
    freqs_hz : ndarray, shape (B,)

    Returns
    -------
    float
        ``rho`` such that a line at ``f`` in ``a`` is at ``rho * f`` in ``b``; 1.0 when
        no common shift is found.
    """
    lo = max(100.0, 4 * freqs_hz[1])
    grid = np.geomspace(lo, freqs_hz[-1] * 0.95, 8192)
    step = np.log(grid[1] / grid[0])
    excess = []
    for row in (row_a_db, row_b_db):
        e = np.clip(row - running_median(row, median_bins), 0.0, 20.0)
        e = np.interp(grid, freqs_hz, e)
        excess.append(e - e.mean())
    n = 2 * grid.size
    xc = np.fft.irfft(np.conj(np.fft.rfft(excess[0], n)) * np.fft.rfft(excess[1], n), n)
    max_lag = int(np.log(max_ratio) / step)
    lags = np.arange(-max_lag, max_lag + 1)
    vals = xc[lags % n]
    vals[np.abs(lags) * step < 0.004] = -np.inf
    if not np.isfinite(vals).any() or vals.max() <= 0:
        return 1.0
    return float(np.exp(lags[int(np.argmax(vals))] * step))


def warp_mask(mask: np.ndarray, ratio: float, widen_bins: int = 1) -> np.ndarray:
    """Move a mask of tonal bins to the frequencies ``ratio`` times higher, widened."""
    n = mask.shape[-1]
    src = np.rint(np.arange(n) / ratio).astype(int)
    ok = src < n
    out = np.zeros_like(mask)
    out[ok] = mask[src[ok]]
    if widen_bins:
        padded = np.pad(out, (widen_bins, widen_bins))
        out = sliding_window_view(padded, 2 * widen_bins + 1).any(axis=-1)
    return out
