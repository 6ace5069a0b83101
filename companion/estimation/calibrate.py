"""Build a free-field table from free-field recordings (pure: arrays in, table out).

The detection threshold is learned from the same free-field data (CFAR): each
recording is cut into windows of the estimator's averaging lengths, and each window
is run through the estimator's ripple analysis against

* its own row with that window left out (what flying on a row looks like), and
* for inner rows, the two neighbouring rows interpolated to its throttle, the row
  itself left out (what flying *between* rows looks like, at twice the real row gap).

No wall is present, so the largest ``z`` of each window is a sample of the null
distribution. A Gumbel fit to those maxima (method of moments) gives the threshold
for the configured false-alarm rate per update; it is never set below the empirical
99th percentile. Windows the recordings are too short for fall back, with a
warning, to a conservative value: twice the noise-only ``ln(cells / (zero_pad * p_fa))``
and never below the threshold of a shorter window.

The same windows give the **clutter map** (:func:`_clutter_cells`): the delay cells
where the vehicle's own residue sits (the comb its rotor lines leave between rows, at
delays that scale with ``1 / rpm``). Those cells get a threshold of their own, the
quiet cells theirs (``cfar["clutter"]`` in the table).

:func:`learn_wall_geometry` learns the effective source position from recordings at
measured wall distances (``companion calibrate --wall-distance-m``).
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import replace
from datetime import datetime, timezone

import numpy as np

from companion import __version__
from companion.errors import CalibrationError
from companion.estimation.bands import band_config
from companion.estimation.estimator import (DefaultEstimator, EstimatorConfig, RippleAnalyser,
                                           segments_in_window, taper_alpha_of)
from companion.estimation.physics import distance_from_path_difference_m, path_difference_m
from companion.estimation.spectra import (TONAL_MEDIAN_BINS, SegmentPSD, default_nfft, power_db,
                                          running_median, tonal_mask, tonal_scale)
from companion.estimation.table import (PAPER_NFFT, FreeFieldTable, between_rows_mask,
                                        reference_between_rows, rows_rpm)

log = logging.getLogger(__name__)

#: The windows a detection threshold is learned for, s (the estimator interpolates
#: between them), and the fewest no-wall windows a threshold is fitted from.
CFAR_WINDOWS_S = (0.1, 0.25, 0.5, 1.0, 2.0)
MIN_WINDOWS_FOR_FIT = 8
#: A fitted threshold is never below this fraction of the noise-only theory (few, low
#: maxima must not make the detector more sensitive than noise allows), and with too
#: few windows to fit it is this many times the theory (fitted ones run 1.5-2.5 times).
THEORY_FLOOR_FRACTION = 0.5
FALLBACK_THEORY_FACTOR = 2.0
#: Shortest free-field recording accepted per throttle, s: a shorter one leaves its
#: own noise in the table as a fixed pattern that no threshold can tell from a wall.
MIN_SECONDS = 3.0
#: A row's own lines: bins this far above the running median of the row (lower than
#: the estimator's live prominence: a row averages seconds, its lines stand clear).
ROW_TONAL_PROMINENCE_DB = 2.0
EULER_GAMMA = 0.5772156649015329
#: The level gate is this many times the largest level change calibration met.
LEVEL_CHANGE_MARGIN = 1.5
#: The clutter map (see _clutter_cells): which cells count as quiet, the share of
#: their threshold at which a cell's residue makes it clutter, how far the mask is
#: widened, the margin on the clutter cells' own threshold, and the windows of one
#: length it needs.
CLUTTER_RATIO = 2.0
CLUTTER_FRACTION = 0.75
CLUTTER_WIDEN_CELLS = 3
CLUTTER_MARGIN = 2.0
MIN_CLUTTER_CASES = 50
#: A clutter map is kept only if some window's clutter threshold is this much above
#: the quiet cells'.
CLUTTER_USEFUL = 1.1
#: The low bands' tops, Hz; a band is kept only below this fraction of the whole
#: band's top (closer, it sees what the whole band sees) and at least this wide, Hz.
#: 8 and 5 kHz: a wall that reflects only below 8 kHz at -19 dB is found within 5 mm in
#: 95 % of updates over 0.3-8 kHz (32 % over the whole band), one below 4 kHz in 31 %
#: over 0.3-5 kHz (14 % over 0.3-4 kHz: too few ripple periods).
SUB_BAND_TOPS_HZ = (8000.0, 5000.0)
SUB_BAND_OF_TOP = 0.7
SUB_BAND_MIN_HZ = 2500.0
#: The rotor lines' comb (see _with_line_comb): the delays where a row's
#: tonal excess ripples at least this fraction of its strongest, and their threshold
#: over the band's.
LINE_COMB_FRACTION = 0.5
LINE_COMB_FACTOR = 1.5
#: A row has rotor lines when its tonal excess reaches this in its top 1 % of bins, dB
#: (a row of broadband noise alone: about 0.5 dB, its Welch estimate's own scatter;
#: the simulated rotors: 3-9 dB).
LINE_COMB_MIN_DB = 2.0
#: Wall calibration: the averaging window, s (the vehicle is still), the share of its
#: updates that must find the wall, and how far from the measured distance it may be
#: found (a wrong geometry moves it by centimetres; more is a wrong distance or wall).
WALL_WINDOW_S = 1.0
WALL_MIN_SHARE = 0.3
WALL_SEARCH_M = (0.05, 0.25)


def build_table(recordings: dict[float, np.ndarray], sample_rate_hz: float, *,
                nfft: int | None = None, false_alarm: float = 0.01,
                config: EstimatorConfig = EstimatorConfig(), sources: list[str] | None = None,
                calibration_height_m: float | None = None) -> FreeFieldTable:
    """Free-field table from one recording per throttle.

    Parameters
    ----------
    recordings : dict {duty: ndarray, shape (n,)}
        Free-field audio (no wall) for each throttle in [0, 1].
    sample_rate_hz : float
    nfft : int, optional
        FFT size; default :func:`companion.estimation.spectra.default_nfft`.
    false_alarm : float
        Wanted fraction of no-wall updates whose peak crosses the threshold, before
        the tracker's M-of-N confirmation (which lowers it much further).
    config : EstimatorConfig
        The estimator settings the threshold is learned for.
    calibration_height_m : float, optional
        The microphone's height above the floor while recording, m (the floor's
        reflection is then in every row: the estimator keeps out of its delay).

    Returns
    -------
    FreeFieldTable
    """
    if not recordings:
        raise CalibrationError("no free-field recordings given")
    if not 0.0 < false_alarm < 0.5:
        raise CalibrationError(f"false-alarm rate {false_alarm} must be in (0, 0.5)")
    nfft = nfft or default_nfft(sample_rate_hz)
    if nfft < 64 or nfft & (nfft - 1):
        raise CalibrationError(f"nfft {nfft} must be a power of two >= 64")
    # The band taper the thresholds are learned with, recorded in the table.
    config = replace(config, taper_alpha=taper_alpha_of(config))
    duties = np.array(sorted(recordings), dtype=float)
    if np.any((duties < 0) | (duties > 1)):
        raise CalibrationError(f"throttle values must be in [0, 1], got {duties.tolist()}")
    psd = SegmentPSD(nfft, sample_rate_hz)
    paper_psd = SegmentPSD(PAPER_NFFT, sample_rate_hz)
    frames, spectra, paper = [], [], []
    for duty in duties:
        x = np.asarray(recordings[duty], dtype=np.float64)
        if x.size < MIN_SECONDS * sample_rate_hz:
            raise CalibrationError(f"the recording for throttle {duty:g} is too short "
                                   f"({x.size / sample_rate_hz:.2f} s; need at least "
                                   f"{MIN_SECONDS:g} s, better 10-30 s)")
        if not np.all(np.isfinite(x)):
            raise CalibrationError(f"the recording for throttle {duty:g} has NaN/inf samples")
        if np.ptp(x) == 0:
            raise CalibrationError(f"the recording for throttle {duty:g} is silent")
        if x.size / sample_rate_hz < 5.0:
            log.warning("the recording for throttle %g is only %.1f s; 10-30 s give a steadier "
                        "table", duty, x.size / sample_rate_hz)
        f = psd.frames(x)
        frames.append(f)
        spectra.append(power_db(f.mean(axis=0)))
        paper.append(power_db(paper_psd.welch(x)))
    spectra = np.array(spectra)
    # Rows average many segments (little noise), so much weaker lines than in a
    # short window can be found; they are the ones that would leave a comb residue.
    mask = tonal_mask(spectra, ROW_TONAL_PROMINENCE_DB)
    # Everything above the running median is tonal excess (weak lines included, which
    # the mask misses but which would still leave a comb between rows).
    broadband = np.minimum(spectra, running_median(spectra, TONAL_MEDIAN_BINS))
    scale = np.array([tonal_scale(spectra[i], spectra[i + 1], psd.freqs_hz)
                      for i in range(len(duties) - 1)])
    analyser = RippleAnalyser(psd.freqs_hz, config)
    windows, thresholds, cfar_info, clutter = _learn_thresholds(
        frames, duties, spectra, broadband, mask, scale, analyser, sample_rate_hz, nfft,
        false_alarm, config)
    level_change = _learn_level_change(frames, analyser.band, nfft, sample_rate_hz)
    cfar = {"false_alarm": false_alarm, "n_cells": analyser.n_cells,
            "level_change_db": level_change,
            "min_distance_m": config.min_distance_m, "max_distance_m": config.max_distance_m,
            "min_frequency_hz": config.min_frequency_hz, "max_frequency_hz": config.max_frequency_hz,
            "detrend_degree": config.detrend_degree, "zero_pad": config.zero_pad,
            "taper_alpha": config.taper_alpha,
            "tonal_prominence_db": config.tonal_prominence_db, "windows": cfar_info,
            "clutter": clutter,
            "line_comb_s": line_comb_delays_s(spectra, broadband, scale, analyser)}
    # The low bands: a wall that reflects only the lows (soft walls, curtains, foliage)
    # leaves its ripple there alone, and fitted over the whole band it drowns in the
    # noise of the bins it is absent from. Each band's null differs (fewer bins, other
    # lines): its thresholds are learned here as the whole band's are.
    bands = []
    for top_hz in sub_band_tops_hz(config, analyser):
        cfg_b = band_config(config, top_hz)
        an_b = RippleAnalyser(psd.freqs_hz, cfg_b)
        _, thr_b, info_b, clutter_b = _learn_thresholds(
            frames, duties, spectra, broadband, mask, scale, an_b, sample_rate_hz, nfft,
            false_alarm, cfg_b)
        comb_b = line_comb_delays_s(spectra, broadband, scale, an_b)
        clutter_b = _with_line_comb(clutter_b, comb_b, thr_b)
        bands.append({"max_frequency_hz": top_hz, "n_cells": an_b.n_cells, "line_comb_s": comb_b,
                      "taper_alpha": cfg_b.taper_alpha,
                      "z_threshold": [round(float(t), 4) for t in thr_b],
                      "level_change_db": _learn_level_change(frames, an_b.band, nfft,
                                                             sample_rate_hz),
                      "windows": info_b, "clutter": clutter_b})
    cfar["bands"] = bands
    meta = {"created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "software": f"companion {__version__}", "sources": list(sources or [])}
    if calibration_height_m is not None:
        meta["calibration_height_m"] = float(calibration_height_m)
    return FreeFieldTable(
        sample_rate_hz=float(sample_rate_hz), nfft=nfft, duties=duties, spectra_db=spectra,
        broadband_db=broadband, tonal_mask=mask, tonal_scale=scale, paper_spectra_db=np.array(paper),
        n_segments=np.array([f.shape[0] for f in frames], dtype=np.int64),
        cfar_window_s=np.array(windows), cfar_z_threshold=np.array(thresholds), cfar=cfar,
        meta=meta)


def sub_band_tops_hz(config: EstimatorConfig, analyser: RippleAnalyser) -> list[float]:
    """The tops of the low bands (from ``config.min_frequency_hz``) that calibration
    learns thresholds for and the estimator searches with ``sub_bands``, Hz: those of
    :data:`SUB_BAND_TOPS_HZ` well inside the whole band (below
    :data:`SUB_BAND_OF_TOP` of its top, ``analyser`` being the whole band's) and wide
    enough (:data:`SUB_BAND_MIN_HZ`)."""
    top = float(analyser.freqs_hz[-1])      # its frequencies are the band's
    return [f for f in SUB_BAND_TOPS_HZ
            if f <= SUB_BAND_OF_TOP * top and f - config.min_frequency_hz >= SUB_BAND_MIN_HZ]


def line_comb_delays_s(spectra, broadband, scale, analyser) -> list[list[float]] | None:
    """Delay ranges where the rotor lines' comb can sit, at the first row's rpm, s.

    The rotor lines sit at multiples of the blade-pass frequency; the dB difference
    carries their residue wherever a flight's line pattern (each rotor's rpm, their
    beating) differs from the table's, and a comb at spacing ``f`` in frequency is a
    peak at delay ``1 / f``: a wall at ``c / (2 f)``. Calibration's own windows share
    the table's pattern and do not show it; a flight on another day does. Where the
    comb sits is learned here from the table itself: the delays where each row's tonal
    excess (``spectra - broadband``) has its strongest ripple
    (:data:`LINE_COMB_FRACTION` of the row's largest: every such cell, and every
    multiple of each run's highest), widened by :data:`CLUTTER_WIDEN_CELLS` (and a
    cell more per multiple), moved to the first row's rpm as the clutter map is; rows
    without lines (:data:`LINE_COMB_MIN_DB`) add nothing. None: no row has lines.
    """
    an = analyser
    rpm = rows_rpm(scale)
    cells: set[int] = set()
    for r in range(len(spectra)):
        excess = (spectra[r] - broadband[r])[an.band]
        if np.quantile(excess, 0.99) < LINE_COMB_MIN_DB:
            continue        # no lines to speak of: the excess is the estimate's own noise
        z = an.analyse(excess, an.all_valid)
        if not np.isfinite(z).all() or z.max() <= 0.0:
            continue
        strong = z >= LINE_COMB_FRACTION * z.max()
        # Each run of strong cells is one tooth of a comb, at its highest cell; a comb
        # of lines at spacing f has teeth at every multiple of 1 / f, and a flight's
        # residue can show a multiple the table's own excess hardly does.
        edges = np.flatnonzero(np.diff(np.concatenate([[0], strong.astype(int), [0]])))
        j_last = an.j_min + z.size - 1
        for a, b in zip(edges[::2], edges[1::2]):
            # The run itself (a real motor's excess ripples broadly, not as one clean
            # comb: on the shared recording one run spans 0.5-2.3 ms) ...
            lo = int(round((an.j_min + a) * rpm[r])) - CLUTTER_WIDEN_CELLS
            hi = int(round((an.j_min + b - 1) * rpm[r])) + CLUTTER_WIDEN_CELLS
            cells.update(range(lo, hi + 1))
            # ... and the multiples of its highest cell.
            j0 = an.j_min + a + int(np.argmax(z[a:b]))
            for k in range(1, j_last // j0 + 1):
                j = int(round(k * j0 * rpm[r]))
                w = CLUTTER_WIDEN_CELLS + k - 1     # a far tooth is smeared by rpm jitter
                cells.update(range(j - w, j + w + 1))
    if not cells:
        return None
    ranges = []
    js = sorted(cells)
    start = prev = js[0]
    for j in js[1:] + [None]:
        if j is not None and j == prev + 1:
            prev = j
            continue
        ranges.append([round((start - 0.5) * an.dq_s, 8), round((prev + 0.5) * an.dq_s, 8)])
        if j is not None:
            start = prev = j
    return ranges


def _with_line_comb(clutter, comb_s, thresholds):
    """The clutter map ``clutter`` (None: none) with the rotor lines' comb
    (:func:`line_comb_delays_s`, None: none) added, for the low bands: the lines are
    strongest in the lows (in the simulator's sessions a flight's comb crossed a low
    band's threshold by up to 1.3 times, at 0.25 m). Its threshold is
    :data:`LINE_COMB_FACTOR` times the band's (or the learned clutter threshold, if
    higher). In the whole band the comb's 1.5 times threshold cost walls at its delays
    more than it saved (a four-rotor vehicle's wall at 1.0 m, whose apparent distance
    sat in it): there the comb's delays only say where the estimator looks for a comb
    by its harmonic (``companion/estimation/comb.py``)."""
    if not comb_s:
        return clutter
    ranges = [] if clutter is None else [list(map(float, r)) for r in clutter["delays_s"]]
    ranges += comb_s
    merged: list[list[float]] = []
    for lo, hi in sorted(ranges):
        if merged and lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    comb = [LINE_COMB_FACTOR * float(t) for t in thresholds]
    thr = comb if clutter is None else [max(a, float(b)) for a, b in zip(comb, clutter["z_threshold"])]
    # One threshold for the merged ranges (no "z_threshold_by_range": they are new ranges).
    return {"delays_s": merged, "z_threshold": [round(t, 4) for t in thr]}


def _learn_level_change(frames, band, nfft: int, fs: float) -> list:
    """What the band level of this vehicle's own noise does within each averaging
    window of ``CFAR_WINDOWS_S``: the largest change (max - min of the segments' levels
    against their row), times ``LEVEL_CHANGE_MARGIN``, dB; None for a window the
    recordings are too short for.

    The estimator holds its estimates while the level jumps by more than this within
    its window (a noise burst starting or ending inside it); real motors beat and
    wander by several dB where simulated ones do not, so the gate is learned from the
    vehicle as the CFAR threshold is.
    """
    levels = []
    for f in frames:
        rows = f[:, band]
        ratio = rows / np.maximum(rows.mean(axis=0), 1e-300)
        levels.append(10.0 * np.log10(np.maximum(ratio.mean(axis=1), 1e-30)))
    out = []
    for window_s in CFAR_WINDOWS_S:
        k = segments_in_window(window_s, fs, nfft)
        ranges = [np.ptp(np.lib.stride_tricks.sliding_window_view(lv, k), axis=1)
                  for lv in levels if lv.size >= k]
        ranges = np.concatenate(ranges) if ranges else np.zeros(0)
        out.append(None if ranges.size < MIN_WINDOWS_FOR_FIT else
                   round(LEVEL_CHANGE_MARGIN * float(np.max(ranges)), 3))
    return out


def _gumbel_threshold(maxima: np.ndarray, false_alarm: float, floor: float,
                      min_std: float = 0.0) -> float:
    """Threshold with ``false_alarm`` of a Gumbel fit (method of moments) to maxima,
    the maxima's spread taken as at least ``min_std``, never below their 99th
    percentile or ``floor``."""
    beta = max(max(float(np.std(maxima)), min_std) * math.sqrt(6.0) / math.pi, 1e-3)
    mu = float(np.mean(maxima)) - EULER_GAMMA * beta
    thr = mu - beta * math.log(-math.log(1.0 - false_alarm))
    return max(thr, float(np.quantile(maxima, 0.99)), floor)


def _clutter_cells(cases, j_min: int, n_cells: int, false_alarm: float,
                   floor: float) -> np.ndarray:
    """Delay cells (at the first row's rpm) where the calibration's own residue sits.

    ``cases`` is, per window length, a list of ``(z, r)``: a no-wall ``z`` over the
    cells and the relative rpm of its row. Residue of the rotor lines (the comb of
    their skirts between rows) sits at delays that scale with ``1 / rpm``, so each
    ``z`` is moved to the first row's rpm (cell ``j`` to ``j * r``) before the cells are
    compared. A cell is clutter, for any window length, where the 99th percentile of
    its ``z`` reaches :data:`CLUTTER_FRACTION` of the threshold the other cells need
    (those whose 99th percentile is below :data:`CLUTTER_RATIO` times the median
    cell's): left in the common search, it alone would cross that threshold in about
    one update in a hundred. The mask is widened by :data:`CLUTTER_WIDEN_CELLS`. Only
    window lengths with :data:`MIN_CLUTTER_CASES` windows or more are looked at; the
    cells found hold for every window length.
    """
    r_max = max(r for per_window in cases for _, r in per_window)
    n_nu = int(math.ceil((j_min + n_cells) * r_max)) - j_min + 1
    clutter = np.zeros(n_nu, dtype=bool)
    for per_window in cases:
        # A 99th percentile per cell needs many windows: with few, every cell's is its
        # largest value, and the map would be noise.
        if len(per_window) < MIN_CLUTTER_CASES:
            continue
        grid = np.full((len(per_window), n_nu), np.nan)
        for row, (z, r) in enumerate(per_window):
            grid[row, _nu_cells(z.size, j_min, r)] = z
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            p99 = np.nanquantile(grid, 0.99, axis=0)
            seen = np.isfinite(p99)
            if not seen.any():
                continue
            quiet = seen & (p99 <= CLUTTER_RATIO * float(np.median(p99[seen])))
            maxima = np.nanmax(np.where(quiet, grid, np.nan), axis=1)
        thr = _gumbel_threshold(maxima[np.isfinite(maxima)], false_alarm, floor)
        clutter |= seen & (p99 >= CLUTTER_FRACTION * thr)
    if clutter.any():
        k = np.ones(2 * CLUTTER_WIDEN_CELLS + 1)
        clutter = np.convolve(clutter.astype(float), k, mode="same") > 0
    return clutter


def _nu_cells(n: int, j_min: int, r: float) -> np.ndarray:
    """Indices of cells ``0..n-1`` of a row at relative rpm ``r`` on the first row's
    delay axis (a delay scales with ``1 / rpm``)."""
    return np.rint((j_min + np.arange(n)) * r).astype(int) - j_min


def _learn_thresholds(frames, duties, spectra, broadband, row_masks, scale, analyser, fs, nfft,
                      false_alarm, config):
    band = analyser.band
    theory = math.log(analyser.n_cells / (analyser.config.zero_pad * false_alarm))
    # Each row's rpm relative to the first row's (the lines' common frequency ratio).
    rpm = rows_rpm(scale)
    # The masks the estimator will use: on a row, that row's lines; between rows
    # (row i left out), the lines of rows i-1 and i+1 moved to row i's throttle.
    masks_on = [row_masks[i][band] for i in range(len(frames))]
    between = {}
    for i in range(1, len(frames) - 1):
        w = (duties[i] - duties[i - 1]) / (duties[i + 1] - duties[i - 1])
        ratio = float(scale[i - 1] * scale[i])
        ref = reference_between_rows(spectra[i - 1], broadband[i - 1], row_masks[i - 1],
                                     spectra[i + 1], broadband[i + 1], row_masks[i + 1], ratio, w)
        lines = between_rows_mask(row_masks[i - 1], row_masks[i + 1], ratio, w)
        between[i] = (ref[band], lines[band])
    cases = []
    for window_s in CFAR_WINDOWS_S:
        k = segments_in_window(window_s, fs, nfft)
        per_window = []
        for i, f in enumerate(frames):
            total = f.sum(axis=0)
            rest = f.shape[0] - k
            for start in range(0, f.shape[0] - k + 1, k):
                chunk = f[start:start + k].sum(axis=0)
                meas_db = power_db(chunk / k)
                measured_lines = tonal_mask(meas_db, config.tonal_prominence_db)[band]
                refs = []
                if rest >= k:   # on the row, this window left out
                    refs.append((power_db((total - chunk) / rest)[band], masks_on[i]))
                if i in between:   # between rows, this row left out
                    refs.append(between[i])
                for ref_db, lines in refs:
                    valid = ~(measured_lines | lines) if config.mask_tonal_lines else \
                        np.ones(band.size, dtype=bool)
                    per_window.append((analyser.analyse(meas_db[band] - ref_db, valid),
                                       float(rpm[i])))
        cases.append(per_window)
    clutter = _clutter_cells(cases, analyser.j_min, analyser.n_cells, false_alarm,
                             THEORY_FLOOR_FRACTION * theory)
    thresholds, clutter_thresholds, info = _fit_thresholds(cases, clutter, analyser.j_min,
                                                           false_alarm, theory)
    if clutter.any() and all(c <= CLUTTER_USEFUL * t for c, t in zip(clutter_thresholds,
                                                                      thresholds)):
        # The clutter needs no threshold of its own: one for all cells, as without a map.
        clutter = np.zeros_like(clutter)
        thresholds, clutter_thresholds, info = _fit_thresholds(cases, clutter, analyser.j_min,
                                                               false_alarm, theory)
    clutter_info = None
    if clutter.any():
        # Runs of clutter cells as delay ranges, s, at the first row's rpm.
        edges = np.flatnonzero(np.diff(np.concatenate([[0], clutter.astype(int), [0]])))
        runs = list(zip(edges[::2], edges[1::2]))
        dq = analyser.dq_s
        clutter_info = {"delays_s": [[round((analyser.j_min + a - 0.5) * dq, 8),
                                      round((analyser.j_min + b - 0.5) * dq, 8)]
                                     for a, b in runs],
                        "z_threshold": [round(t, 4) for t in clutter_thresholds],
                        "z_threshold_by_range": [
                            [round(t, 4) for t in by_window] for by_window in
                            _range_thresholds(cases, runs, analyser.j_min, false_alarm,
                                              theory, thresholds, clutter_thresholds)]}
    return list(CFAR_WINDOWS_S), thresholds, info, clutter_info


def _range_thresholds(cases, runs, j_min: int, false_alarm: float, theory: float,
                      thresholds: list, clutter_thresholds: list) -> list:
    """Each clutter range's own threshold per window length, shape (ranges, windows).

    One threshold for all the clutter is set by its strongest residue, and deafens the
    rest of it: in the detection benchmark's "rotor B" a wall at 0.75 m, z ~ 56 against
    a held-out flight's largest 14 there, sat in a range whose calibration maxima reach
    11.5, under a threshold of 55 set by the range at 0.28 m (maxima to 37). Each range
    gets its own Gumbel fit, with its own spread floor (as ``_fit_thresholds``) and an
    equal share of the clutter's false-alarm rate (their union keeps it), its excess
    over the quiet cells' threshold widened by the same margin; never above the
    clutter's common threshold nor below the quiet cells'. Window lengths without a fit
    keep the common one.
    """
    n_runs = len(runs)
    p_run = false_alarm / 2.0 / n_runs
    floor = THEORY_FLOOR_FRACTION * theory
    maxima = {}
    for window_s, per_window in zip(CFAR_WINDOWS_S, cases):
        if len(per_window) < MIN_WINDOWS_FOR_FIT:
            continue
        m = np.zeros((n_runs, len(per_window)))
        for c, (z, r) in enumerate(per_window):
            nu = _nu_cells(z.size, j_min, r)
            for k, (a, b) in enumerate(runs):
                sel = (nu >= a) & (nu < b)
                m[k, c] = float(z[sel].max()) if sel.any() else 0.0
        maxima[window_s] = m
    min_std = (np.median([m.std(axis=1) for m in maxima.values()], axis=0) if maxima
               else np.zeros(n_runs))
    out = np.empty((n_runs, len(CFAR_WINDOWS_S)))
    for w, window_s in enumerate(CFAR_WINDOWS_S):
        thr, common = thresholds[w], clutter_thresholds[w]
        for k in range(n_runs):
            if window_s not in maxima:
                out[k, w] = common
                continue
            fit = _gumbel_threshold(maxima[window_s][k], p_run, floor, float(min_std[k]))
            out[k, w] = min(max(thr + CLUTTER_MARGIN * max(fit - thr, 0.0), thr), common)
    return out.tolist()


def _fit_thresholds(cases, clutter: np.ndarray, j_min: int, false_alarm: float, theory: float):
    """Per window length: the threshold of the quiet cells and of the clutter cells
    (the same without clutter), and what the fit was.

    Each window length's maxima give their own Gumbel fit, but its scale (the maxima's
    spread) is never below the median over all the lengths fitted: the spread of the
    no-wall maxima is the vehicle's, not the window's (a held-out flight's at 0.25 /
    0.5 / 1 s: std 2.4 / 2.6 / 2.9), while one length's few dozen windows can come out
    far too tight (calibration's 0.5 s: 1.5, against 2.2-2.5 for the others, in several
    worlds of the detection benchmark, whose flights then gave walls in 2-4 % of their
    no-wall updates), and the threshold with it.
    """
    maxima = {}
    for window_s, per_window in zip(CFAR_WINDOWS_S, cases):
        if len(per_window) < MIN_WINDOWS_FOR_FIT:
            continue
        plain, cluttered = [], []
        for z, r in per_window:
            hit = clutter[np.clip(_nu_cells(z.size, j_min, r), 0, clutter.size - 1)]
            plain.append(float(z[~hit].max()) if (~hit).any() else 0.0)
            cluttered.append(float(z[hit].max()) if hit.any() else 0.0)
        maxima[window_s] = (np.array(plain), np.array(cluttered))
    if maxima:
        min_std = float(np.median([m[0].std() for m in maxima.values()]))
        min_std_clutter = float(np.median([m[1].std() for m in maxima.values()]))
    else:
        min_std = min_std_clutter = 0.0
    thresholds, clutter_thresholds, info = [], [], []
    for window_s, per_window in zip(CFAR_WINDOWS_S, cases):
        if window_s in maxima:
            plain, cluttered = maxima[window_s]
            # Two regions, each at half the false-alarm rate: their union has it.
            p_each = false_alarm / 2.0 if clutter.any() else false_alarm
            thr = _gumbel_threshold(plain, p_each, THEORY_FLOOR_FRACTION * theory, min_std)
            # The clutter's own fit, its excess over the common threshold widened by a
            # margin: the residue depends on where between two rows the throttle is, and
            # calibration sees only the rows' own throttles.
            if clutter.any():
                fit = _gumbel_threshold(cluttered, p_each, THEORY_FLOOR_FRACTION * theory,
                                        min_std_clutter)
                clutter_thresholds.append(thr + CLUTTER_MARGIN * max(fit - thr, 0.0))
            else:
                clutter_thresholds.append(thr)
            info.append({"window_s": window_s, "n": plain.size, "fit": "gumbel",
                         "mean_max_z": round(float(np.mean(plain)), 3),
                         "std_max_z": round(float(np.std(plain)), 3)})
        else:
            # Too few windows to fit: the noise-only value is far too low for real
            # residue (fitted thresholds run 1.5-2.5 times it), so be conservative:
            # twice the theory, and never below a threshold fitted for a shorter window.
            thr = max([FALLBACK_THEORY_FACTOR * theory] + thresholds)
            clutter_thresholds.append(max([thr] + clutter_thresholds))
            info.append({"window_s": window_s, "n": len(per_window), "fit": "fallback"})
            log.warning("free-field recordings too short to learn the threshold for a %.2f s "
                        "window; using a conservative %.1f", window_s, thr)
        thresholds.append(thr)
    return thresholds, clutter_thresholds, info


def learn_wall_geometry(table: FreeFieldTable, walls: list, *,
                        config: EstimatorConfig = EstimatorConfig()) -> FreeFieldTable:
    """The table with the effective source position learned at measured wall distances.

    Nobody knows where their vehicle's "effective source" is: four rotors around the
    microphone leave one blended ripple whose delay maps to a distance through none of
    their positions. Each wall recording (the vehicle held or hung still, the
    microphone at a measured distance from a flat wall) gives the path difference the
    rotors really produce at that distance: the estimator's delay with the configured
    geometry, mapped back to a path. The source ``(s, h)`` of
    :func:`~companion.estimation.physics.path_difference_m` is then fitted to those paths:

    * one distance: ``h`` with ``s`` as configured (one equation, one unknown; a
      lateral offset is what bends the mapping, ``h = 0`` gives ``2 d`` for any ``s``);
    * two or more (best one near, one far, e.g. 0.15 and 0.5 m): ``s`` and ``h`` by
      least squares.

    Parameters
    ----------
    table : FreeFieldTable
        Free-field table of the vehicle (any learned geometry in it is ignored).
    walls : list of (distance_m, duty, samples, source)
        Measured microphone-to-wall distance, m; throttle in [0, 1]; audio at the
        table's rate, shape (n,); a name for the messages and the table.
    config : EstimatorConfig
        The configured geometry (the prior for one distance) and temperature.

    Returns
    -------
    FreeFieldTable
        A copy of ``table`` whose ``meta["wall_geometry"]`` holds the source position
        and, per wall, the measured path and the fit's residual.

    Raises
    ------
    CalibrationError
        A recording in which no steady wall is found near its distance, or distances
        that no source position explains.
    """
    import scipy.optimize

    if not walls:
        raise CalibrationError("no wall recordings given")
    meta = {k: v for k, v in table.meta.items() if k != "wall_geometry"}
    bare = replace(table, meta=meta)
    prior = (config.source_axial_m, config.source_lateral_m)
    cfg = replace(config, window_s=WALL_WINDOW_S,
                            max_distance_m=max(config.max_distance_m,
                                               1.2 * max(w[0] for w in walls) + 0.3))
    rows = []
    for distance_m, duty, samples, source in walls:
        if not 0.03 <= distance_m <= 5.0:
            raise CalibrationError(f"{source}: wall distance {distance_m:g} m is outside 0.03-5 m")
        if not table.covers(duty, cfg.duty_tolerance):
            raise CalibrationError(f"{source}: throttle {duty:g} is outside the table's "
                                   f"{table.duties[0]:g}-{table.duties[-1]:g}")
        est = DefaultEstimator(bare, cfg).process(np.asarray(samples, dtype=np.float64), duty)
        n = sum(e.reason != "filling window" for e in est)
        reach = WALL_SEARCH_M[0] + WALL_SEARCH_M[1] * distance_m
        found = np.array([e.distance_m for e in est if e.distance_m is not None
                          and abs(e.distance_m - distance_m) <= reach])
        if n == 0 or found.size < max(3, WALL_MIN_SHARE * n):
            raise CalibrationError(
                f"{source}: no steady wall within {reach:.2f} m of {distance_m:g} m "
                f"({found.size} of {n} updates found one): check the distance, the "
                "throttle, and that the vehicle was still")
        found_m = float(np.median(found))
        path_m = float(path_difference_m(found_m, *prior))
        rows.append({"distance_m": float(distance_m), "duty": float(duty), "source": str(source),
                     "found_m": found_m, "path_m": path_m,
                     "updates_with_wall": round(found.size / n, 3)})
    d = np.array([r["distance_m"] for r in rows])
    p = np.array([r["path_m"] for r in rows])
    if len(rows) == 1:
        s_m = prior[0]
        gap = float(path_difference_m(d[0], s_m, 0.0)) - p[0]
        if gap <= 0.0:
            # h only shortens the path: a longer one is noise (or a wrong distance).
            h_m = 0.0
            if gap < -0.01:
                log.warning("%s: the wall reads %.0f mm farther than %g m; no source position "
                            "does that: check the distance", rows[0]["source"],
                            1000 * (rows[0]["found_m"] - d[0]), d[0])
        else:
            h_m = float(scipy.optimize.brentq(
                lambda h: float(path_difference_m(d[0], s_m, h)) - p[0], 0.0, 2.0))
    else:
        if np.unique(np.round(d, 3)).size < 2:
            raise CalibrationError("the wall recordings are all at one distance: give two "
                                   "(one near, one far) or one")
        fit = scipy.optimize.least_squares(
            lambda q: path_difference_m(d, q[0], q[1]) - p, x0=[max(prior[0], 0.02), 0.05],
            bounds=([0.005, 0.0], [2.0, 2.0]))
        s_m, h_m = (float(v) for v in fit.x)
    for r in rows:
        r["residual_mm"] = round(1000.0 * (float(distance_from_path_difference_m(
            r["path_m"], s_m, h_m)) - r["distance_m"]), 2)
    worst = max(abs(r["residual_mm"]) for r in rows)
    if worst > 10.0:
        raise CalibrationError(f"no source position explains these wall distances (off by up "
                               f"to {worst:.0f} mm): check the distances")
    geometry = {"source_axial_m": round(s_m, 5), "source_lateral_m": round(h_m, 5),
                "temperature_c": config.temperature_c, "walls": rows}
    return replace(table, meta={**meta, "wall_geometry": geometry})
