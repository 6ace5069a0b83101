"""Wall-distance estimators: the paper's Algorithm 1 and the default cepstral method.

Both are streaming and pure: :meth:`StreamingEstimator.process` takes a block of
samples and the throttle that went with them and returns the updates that block
completed. Time is the sample count divided by the sample rate (plus ``t0_s``), never
a clock, so recordings and simulations run as fast as the CPU allows.

Default method, per update (every ``nfft / 2`` samples, at most 1024)
----------------------------------------------------------------------
1. Welch PSD over the last ``window_s`` (Hann segments of ``nfft``, 50 % overlap,
   updated incrementally: one new segment per update).
2. Reference: the table's free-field spectrum at each segment's throttle
   (:meth:`~companion.estimation.table.FreeFieldTable.reference_db_at`: between rows, the rotor
   lines of both neighbouring rows are first moved to the current rpm, so they cancel
   instead of leaving a comb), averaged in power over the same segments.
3. ``L = 10 log10(measured) - 10 log10(reference)`` on the band
   ``[min_frequency_hz, max_frequency_hz]``. Optionally (``mask_tonal_lines``) the bins
   of tonal lines are left out; off by default, because a mask that repeats with the
   blade-pass spacing itself puts a comb into the cepstrum.
4. The slow trend of ``L`` (level and tilt differences) is removed by a weighted
   Legendre fit of degree ``detrend_degree``; a taper over the band (Tukey's with
   ``taper_alpha``, the table's: 0.75 by default, Hann's in older tables), zero-padding
   by ``zero_pad``; FFT over frequency (the
   cepstrum of the ratio).
   ``z(q) = |C(q)|^2 / (sigma^2 sum w^2)`` is the ripple power at quefrency ``q``
   normalised by the noise of ``L`` itself (``z ~ Exp(1)`` for pure noise).
5. Only quefrencies of walls in ``[min_distance_m, max_distance_m]`` are searched
   (liftering), and none with fewer ripple periods over the band than
   :func:`nearest_ripple_periods` (the trend fit leaves the spectrum's slow changes
   there); the peak is refined by Gaussian interpolation. Where the table says
   the vehicle's rotor-line comb can sit, a peak with a peak of its own at twice its
   delay, stronger than a single reflection's harmonic, is that comb and no wall
   (:mod:`companion.estimation.comb`): its cells are not searched in that update.
6. Detection when ``z`` exceeds the CFAR threshold that calibration learned from the
   free-field recordings themselves (see :mod:`companion.estimation.calibrate`).
7. :class:`~companion.estimation.tracker.WallTracker`: M-of-N confirmation, gating, a Kalman
   filter over distance and speed. Inside a confirmed track's gate the spectra are
   motion-compensated (:meth:`RippleAnalyser.analyse_moving`) for a few wall speeds
   around the tracked one: a moving wall's ripple stays coherent over the window, the
   peak measures the wall at the update time, and the best speed is a measurement of
   the wall's speed. The gate's threshold is lowered by ``ln(cells searched)`` and
   raised by ``ln(speeds tried)`` -- the same false-alarm rate per update. Fast walls
   (above ``fast_wall_m_s``) are followed over the last ``fast_wall_window_s`` only,
   because over a long window their path is no longer straight.
8. ``distance = f(c * q)`` with the geometry of :mod:`companion.estimation.physics` (the source
   position the table learned at measured wall distances, when it has one, else the
   configured one) and ``c`` from the air temperature; the reported distance is the
   update's own peak moved to the update time with the tracked speed.
9. The floor (:meth:`DefaultEstimator.set_height`): with the microphone's height known
   roughly, the floor's reflection is searched where that height puts it (the peak
   nearest to it, within ``floor_gate_sigmas``), confirmed and tracked on its own
   (``Estimate.floor_m``, the height from its delay with the geometry of
   :func:`~companion.estimation.physics.floor_path_difference_m`); its cells are excluded from the
   wall's search, and a wall tracked into them gives no distance. Above a tracked,
   still floor the wall's ``z`` is normalised by the noise without the floor's ripple
   (a floor 0.3 m below holds half the variance), and the floor's echoes (harmonics,
   every reflector's double reflection in it) are not searched for walls. Further
   reflectors (a second wall, a ceiling) have tracks of their own (``Estimate.others_m``).

Quality
-------
0 when there is no distance. Otherwise ``1 + 99 * (1 - exp(-m / 6 dB))`` rounded,
where ``m = 10 log10(z / threshold)`` is the detection margin in dB: 1 at the
threshold, 64 at +6 dB, 87 at +12 dB, 97 at +20 dB. It rises monotonically with the
ripple's signal-to-noise ratio, and the reported ``std_m`` falls with it.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field, fields, replace

import numpy as np

from companion.errors import ConfigError, TableError, TableMismatchError
from companion.estimation.comb import (COMB_MEMORY_S, MAX_RATIO_AVERAGE, MIN_RATIO_AVERAGE,
                                       MIN_RATIO_SINGLE, PARTNER_HALF_CELLS,
                                       PARTNER_SPREAD, CombMemory, comb_cells,
                                       max_harmonic_ratio)
from companion.estimation.physics import (distance_from_path_difference_m, distance_per_path_m,
                                          floor_path_difference_m, height_from_floor_path_m,
                                          path_difference_m, speed_of_sound_m_s)
from companion.estimation.spectra import TONAL_CONTEXT_BINS, SegmentPSD, power_db, tonal_mask
from companion.estimation.table import PAPER_NFFT, FreeFieldTable
from companion.estimation.tracker import Detection, TrackerConfig, WallTracker

log = logging.getLogger(__name__)

METHODS = ("default", "paper")
#: The reason of an update whose estimator was told not to search (DefaultEstimator.searching).
NOT_SEARCHED = "not searched"
#: Wall-speed hypotheses searched around the tracked speed in each update
#: (more for a fast wall, whose speed changes faster).
N_SPEEDS = 3
N_SPEEDS_FAST = 5
N_SPEEDS_WIDE = 9
#: While a wall is tracked, the whole distance range is searched for other walls
#: every this many updates only (the gate is searched in every update).
FULL_SEARCH_EVERY = 4
#: A still wall tracked without a miss has its gate searched in the plain spectrum in
#: one update of this many (a tenth of the cost of the motion search), in the motion-
#: compensated spectra in the others (which keep measuring its speed).
PLAIN_SEARCH_EVERY = 2
#: A rate hint's change over a window that bends a wall's path by less than this, m,
#: is not lined up (DefaultEstimator._hint_bend_m): its path, twice that, is 1/17 of
#: a wavelength at 10 kHz.
MIN_BEND_M = 0.001
#: Neighbouring wall-speed hypotheses lie this fraction of the speed resolution apart
#: (overlapping, so a wall between two loses little of its peak).
SPEED_STEP_OF_RESOLUTION = 0.7
#: The acquisition of a moving wall (``EstimatorConfig.acquire_moving_m_s``): its speed
#: hypotheses lie this fraction of the speed resolution apart (coarser than a track's:
#: a wall between two keeps about half its peak, and the track that follows measures
#: its speed), and its threshold is the plain search's plus ``log`` of their number
#: (the same false-alarm rate over more hypotheses) plus this margin in ``z``: the
#: moved spectra of a no-wall window hold the vehicle's residue less coherently than a
#: wall's ripple but not as independent noise (without it, 1.5 % against 0.9 % of the
#: updates of a no-wall recording of the estimator benchmark gave a distance).
ACQUIRE_STEP_OF_RESOLUTION = 1.4
ACQUIRE_MARGIN_Z = 2.0
#: Its first look, at every other cell, passes on only peaks above this share of the
#: threshold (a peak between two of its cells keeps over 90 % of its height).
COARSE_SHARE = 0.8
#: A peak of the acquisition with a plain one at least as high within this distance is
#: a still reflector seen through a wrong speed, m (the short window at its lowest
#: speed hypothesis smears it over about a centimetre).
ACQUIRE_STILL_M = 0.03
#: More cells than this in a moving search: one FFT over all of them instead of a DFT
#: over the gate (the same sums, cheaper beyond about a sixteenth of the FFT's bins).
MOVING_FFT_CELLS_OF_NFFT = 1 / 16
#: A threshold lowered for a small gate never goes below this fraction of the full
#: search's (a gate of a few cells would otherwise accept noise peaks).
GATE_THRESHOLD_FLOOR = 0.5
#: ... but only while the wall is heard: after this many updates in a row that missed it
#: (~0.19 s at 43 updates/s) the gate needs the full threshold. In 24 PX4 SIH flights
#: whose wall fell silent for 2 s, 3 of the 11 estimates made in the silence came from
#: the lower threshold after such misses (quality 1-2), and one of them pulled the hold
#: into the wall; 3 to 10 misses remove the same three. It costs weak walls (the median
#: share within 5 mm in bench_detection): after 3 misses up to 9 points at -24 to -27
#: dB (-26 dB, 0.5 s window: 66.2 -> 57.7 %), after 8 up to 3 (64.9 %; -24 dB, 0.25 s:
#: 38.6 -> 35.4 %; -30 dB, 1 s: 16.8 -> 13.9 %; the adaptive window's unchanged).
GATE_STRICT_MISSES = 8
#: A ripple peak this strong is a reflector, never noise (``z ~ Exp(1)``: e**-30 per
#: cell): its share of the dB difference's variance is taken out of the noise that
#: normalises ``z`` (see :meth:`RippleAnalyser.strong_ripple_share`).
STRONG_RIPPLE_Z = 30.0
#: The strong ripples' share of the variance is never taken as more than this.
MAX_STRONG_SHARE = 0.9
#: The band ends below this fraction of the Nyquist frequency: sound cards' anti-alias
#: filters roll off above it, and the ripple there is the filter's, not the wall's.
BAND_TOP_OF_NYQUIST = 0.93
#: The nearest delay searched puts at least this many ripple periods over the band
#: beyond half the detrend's degree (see :func:`nearest_ripple_periods`).
NEAREST_PERIODS_BEYOND_TREND = 1.0
#: The farthest distance searched keeps its delay below this fraction of the largest
#: delay the FFT resolves (beyond it the ripple's peak wraps around).
MAX_DELAY_OF_NYQUIST = 0.9
#: Below this speed a tracked wall counts as still (see ``DefaultEstimator._update``).
SLOW_WALL_M_S = 0.01
#: After a sweep of the throttle (a spin-up, a punch-out: the throttle told over the
#: last two windows spans ``SWEEP_DUTY_SPAN`` or more), updates are held this much
#: longer, s: an autopilot reports the throttle late (VFR_HUD at 10-20 Hz, 50-200 ms
#: behind the motors), so the sweep's end is still in the window with the reference of
#: a throttle the motors had left. Without it, the simulated ArduCopter's spin-up gave
#: phantom walls at 6-13 cm in the 0.15 s after the gate let go. Not after a hover's
#: restless throttle, which sweeps nothing: held for the settle time too, a hover at
#: -22 dB lost 10 points of its detections (bench_hover, within 5 mm 78 -> 68 %).
THROTTLE_SETTLE_S = 0.3
SWEEP_DUTY_SPAN = 0.1
#: Distance at which a rate hint is turned into a rate of the extra path when no wall
#: is tracked yet (the conversion varies little beyond a few source offsets), m.
HINT_NOMINAL_M = 0.5
#: A floor track is dropped after this long without a detection in its gate, s.
FLOOR_COAST_S = 2.0
#: A new floor track is on probation for this many updates (see DefaultEstimator._floor).
FLOOR_PROBATION_UPDATES = 20
#: The floor's rate changing by more than this within a window: the track follows the
#: height (reseeded there, with this spread) until the window has passed, m/s, m.
FLOOR_RATE_CHANGE_M_S = 0.1
FLOOR_RESEED_STD_M = 0.02
#: Relative error of a given climb rate, and the most speed steps searched each side.
FLOOR_RATE_ERROR = 0.15
FLOOR_MAX_SPEED_STEPS = 4
#: Whether the floor track moves with the height (DefaultEstimator._follows): over
#: this long, s, in at least this many updates in which the floor's apparent distance
#: moved by this much within the window, m, its cells lined up better moved with the
#: height than still (or the other way round) by this ratio of z on average.
FLOOR_FOLLOW_S = 2.0
FLOOR_FOLLOW_UPDATES = 15
FLOOR_FOLLOW_MOTION_M = 0.008
FLOOR_FOLLOW_RATIO = 1.5
#: The height's rate is trusted (the floor's track steered at it, a change of rate
#: bent through instead of reseeded, a track following it taken for the floor) only
#: while the floor's own rate, measured by the speed search around it (at least this
#: far each side, m/s), is within this RMS of it over FLOOR_FOLLOW_S, m/s, from at
#: least this many updates (fewer: not trusted).
FLOOR_RATE_CHECK_M_S = 0.03
FLOOR_RATE_TRUST_M_S = 0.02
FLOOR_RATE_TRUST_UPDATES = 10
#: A floor track is not sure while another reflector showed in the height's range in
#: the last this long, s.
FLOOR_RIVAL_CLEAR_S = 2.0
#: Spread of the given height once the floor was followed (its offset learned), m, for
#: this many floor updates, and kept this long after the last, s.
FLOOR_SURE_STD_M = 0.04
FLOOR_OFFSET_HITS = 20
FLOOR_OFFSET_KEEP_S = 10.0
#: ... and only once the given height moved by this much while it was learned, m: a
#: floor followed through a climb is the floor; one found in a hover may be a wall.
FLOOR_OFFSET_SPAN_M = 0.1
#: The floor's long window (``EstimatorConfig.floor_window_s``) reaches back as far as
#: the given height has stayed within this of itself, m: a floor that moves 1 cm
#: changes the extra path by 2 cm, which already smears the ripple above ~8 kHz.
FLOOR_LONG_DRIFT_M = 0.01
#: ... once that is this many of the configured windows (shorter, it adds little to
#: the window's own spectrum): after a climb the long window grows from there to
#: ``floor_window_s``, each length with the threshold calibration learned for it.
FLOOR_LONG_MIN_WINDOWS = 1.5
#: ... and its spectrum is made anew every this many updates (it moves by a few
#: percent of its span in that time; one more spectrum per update would add a quarter
#: of an update's cost).
FLOOR_LONG_EVERY = 4
#: A reflector this close to the double image of two reflectors among the floor's cells
#: is that image, m; the images are kept this long without a new plain spectrum, s.
IMAGE_TOLERANCE_M = 0.015
IMAGE_KEEP_S = 0.5
#: Half-width of the cells kept free of walls around the calibration floor's apparent
#: distance, m (a few cells of the cepstrum's resolution).
CALIBRATION_FLOOR_HALF_M = 0.02
#: Further reflectors tracked besides the wall and the floor, and the peaks offered to
#: them per update.
N_OTHER_TRACKS = 2
N_OTHER_CANDIDATES = 3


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
    mask_tonal_lines: bool = False
    detrend_degree: int = 4
    #: The taper over the band before the FFT over frequency: Tukey's cosine fraction,
    #: 1.0 the Hann taper (Tukey's at 1), smaller flat over more of the band. A flatter
    #: taper keeps more of the band's energy and rms bandwidth (a stronger, finer peak)
    #: at the cost of higher sidelobes. Thresholds are learned with it: a table fits only
    #: the taper it was calibrated with. None (the default): the table's own taper when
    #: estimating (tables without the key: Hann's), :data:`TAPER_ALPHA_DEFAULT` when
    #: calibrating or analysing without a table.
    taper_alpha: float | None = None
    zero_pad: int = 4
    duty_tolerance: float = 0.025
    max_duty_change: float = 0.08
    max_level_change_db: float = 4.0
    max_level_offset_db: float = 8.0
    fast_wall_m_s: float = 0.05
    fast_wall_window_s: float = 0.25
    #: With no wall tracked, the whole range is also searched for walls moving at up to
    #: this speed (either way), over the last ``fast_wall_window_s``: the plain spectrum
    #: smears a wall moving faster than a few cm/s beyond detection, so a wall lost while
    #: it moved came back only once it stood still. m/s; 0 turns it off.
    acquire_moving_m_s: float = 0.3
    floor_height_std_m: float = 0.10
    floor_gate_sigmas: float = 1.5
    #: A tracked floor that stays put (a hover: the given height within
    #: ``FLOOR_LONG_DRIFT_M`` over the whole window) is searched in a spectrum averaged
    #: over this long, s: a floor does not move while the vehicle hovers, and its
    #: reflection 1-1.5 m below is weaker than a near wall's. Used only when longer than
    #: ``window_s``; 0 turns it off.
    floor_window_s: float = 2.0
    #: The adaptive window (``companion.estimation.adaptive``): while the wall and the
    #: vehicle are steady, a wall the configured window cannot see yet is looked for
    #: over this longer window too, s; 0 turns it off.
    adaptive_window_s: float = 0.0
    #: The low bands (``companion.estimation.bands``): also look for a wall that
    #: reflects only the low frequencies, in each low band the table has thresholds for.
    sub_bands: bool = False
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
            "taper_alpha": self.taper_alpha is None or 0.0 <= self.taper_alpha <= 1.0,
            "zero_pad": 1 <= self.zero_pad <= 64,
            "duty_tolerance": 0.0 <= self.duty_tolerance <= 1.0,
            "max_duty_change": 0.0 < self.max_duty_change <= 1.0,
            "max_level_change_db": 0.0 < self.max_level_change_db <= 60.0,
            "max_level_offset_db": 0.0 < self.max_level_offset_db <= 60.0,
            "acquire_moving_m_s": 0.0 <= self.acquire_moving_m_s <= 2.0,
            "floor_height_std_m": 0.0 < self.floor_height_std_m <= 10.0,
            "floor_gate_sigmas": 0.5 <= self.floor_gate_sigmas <= 10.0,
            # Within the windows calibration learns a threshold for (2 s).
            "floor_window_s": 0.0 <= self.floor_window_s <= 2.0,
            # Longer than the window itself, and within the windows calibration learns
            # a threshold for (2 s).
            "adaptive_window_s": self.adaptive_window_s == 0.0
            or self.window_s < self.adaptive_window_s <= 2.0,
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
            # A setting that may be unset (None) is a number when set.
            kind = getattr(base, key)
            kw[key] = float(value) if kind is None else type(kind)(value)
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
    floor_m, floor_std_m : float or None
        The floor's distance below the microphone, vertical, m, and its 1-sigma spread;
        None when no floor is tracked (see :meth:`DefaultEstimator.set_height`).
        ``distance_m`` is never the floor.
    floor_quality : int
        0-100 as ``quality``, for the floor.
    others_m : tuple of float
        Further reflectors, each confirmed and tracked on its own (a second wall, a
        ceiling), as wall distances, m; the wall and the floor are not among them.
    """

    t_s: float
    distance_m: float | None
    quality: int
    std_m: float | None = None
    reason: str | None = None
    z: float | None = None
    measured_m: float | None = None   # the window's own peak, before tracking (diagnostics)
    velocity_m_s: float | None = None  # rate of change of the distance (tracker), m/s
    #: The floor's distance below the microphone (vertical), m; None when not found.
    floor_m: float | None = None
    floor_std_m: float | None = None
    floor_quality: int = 0
    #: Other confirmed reflectors this update measured (a second wall, a ceiling ...),
    #: as wall distances, m, nearest first.
    others_m: tuple = ()

    def as_json_dict(self) -> dict:
        return {"t_s": round(self.t_s, 6),
                "distance_m": None if self.distance_m is None else round(self.distance_m, 5),
                "quality": self.quality,
                "floor_m": None if self.floor_m is None else round(self.floor_m, 5)}


def quality_from_margin(z: float, threshold_z: float) -> int:
    """Quality 1-100 from the detection margin (see the module docstring)."""
    margin_db = 10.0 * math.log10(max(z, 1e-12) / threshold_z)
    return int(round(1 + 99 * (1.0 - math.exp(-max(margin_db, 0.0) / 6.0))))


# --------------------------------------------------------------------------- ripple analysis
def nearest_ripple_periods(detrend_degree: int) -> float:
    """Fewest ripple periods over the band that a searched delay must put there.

    A Legendre polynomial of degree ``n`` has ``n`` zeros over the band: the trend fit
    absorbs slow shapes of up to about ``n / 2`` periods, and what it leaves of a
    spectrum's slow changes (real motors' spectra change shape within seconds) sits
    just beyond, at the nearest delays. On the shared real recording (band
    0.3-10.2 kHz, degree 4) such residue read as a wall at 0.03-0.04 m, 1.6-2.2
    periods, in 3-8 % of no-wall updates, and in none from 3 periods on.

    Parameters
    ----------
    detrend_degree : int
        Degree of the trend fit (``EstimatorConfig.detrend_degree``).

    Returns
    -------
    float
        ``detrend_degree / 2 + NEAREST_PERIODS_BEYOND_TREND`` (3 for the default 4).
    """
    return 0.5 * detrend_degree + NEAREST_PERIODS_BEYOND_TREND


#: The band taper new tables are calibrated with (Tukey's cosine fraction). Against
#: Hann's (1) in the benchmarks (docs/method.md, "The band taper"): within 5 mm at -24 dB
#: in 97 % of updates (95), under a hover throttle 90 % (86), the no-wall rate at most
#: 0.9 % in a world (1.4). 0.5 found more still but lost a four-rotor vehicle's wall in
#: the gate's motion search and read the free field as a wall in 1.3 % of one world's
#: updates.
TAPER_ALPHA_DEFAULT = 0.75


def taper_alpha_of(config: "EstimatorConfig", table=None) -> float:
    """The band taper ``config`` asks for: its own ``taper_alpha``, else (None) the
    table's (tables without the key: Hann's, 1), else :data:`TAPER_ALPHA_DEFAULT`."""
    if config.taper_alpha is not None:
        return float(config.taper_alpha)
    if table is not None:
        return table_taper_alpha(table)
    return TAPER_ALPHA_DEFAULT


def table_taper_alpha(table) -> float:
    """The band taper ``table``'s thresholds were learned with (tables made before it
    was recorded: Hann's, 1)."""
    return float(table.cfar.get("taper_alpha", 1.0))


def band_taper(n_bins: int, alpha: float) -> np.ndarray:
    """The taper over the band's ``n_bins`` bins, shape (n_bins,), peak 1.

    Tukey's taper with cosine fraction ``alpha`` over ``n_bins + 2`` points, its two
    zero ends dropped (every bin of the band keeps a weight); ``alpha`` 1 is the Hann
    taper (``np.hanning``, bit for bit), 0 a flat one.
    """
    if alpha >= 1.0:
        return np.hanning(n_bins + 2)[1:-1]
    # scipy.signal.windows.tukey's formula (the test compares the two), written out:
    # importing scipy.signal costs 0.8-1.2 s of CPU, 12 % of a 10 s WAV's whole
    # `companion estimate` here and several seconds at every start on a Pi.
    n = n_bins + 2
    if alpha <= 0.0:
        return np.ones(n_bins)
    x = np.arange(n) / (n - 1.0)
    w = np.ones(n)
    edge = x < alpha / 2.0
    w[edge] = 0.5 * (1.0 + np.cos(np.pi * (2.0 * x[edge] / alpha - 1.0)))
    w[::-1][edge] = w[edge]
    return w[1:-1]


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

    With every bin valid (no tonal mask, the default) the weights are all one: the
    weighted design matrix, its normal matrix and the taper's norms are then the same
    in every update and are computed once (``_all_valid``). The products they replace
    are exact (a weight of one changes no bit), so the results are the same.
    """

    def __init__(self, freqs_hz: np.ndarray, config: EstimatorConfig):
        self.config = config
        df = float(freqs_hz[1] - freqs_hz[0])
        nyquist = float(freqs_hz[-1])
        f_hi = min(config.max_frequency_hz, BAND_TOP_OF_NYQUIST * nyquist)
        self.band = np.flatnonzero((freqs_hz >= config.min_frequency_hz) & (freqs_hz <= f_hi))
        if self.band.size < 16:
            raise ConfigError("estimator frequency band holds fewer than 16 bins")
        m = self.band.size
        self.df_hz = df
        self.freqs_hz = freqs_hz[self.band]
        self.taper = band_taper(m, taper_alpha_of(config))
        x = np.linspace(-1.0, 1.0, m)
        self.vander = np.polynomial.legendre.legvander(x, config.detrend_degree)
        self.n_fft_q = 1 << int(math.ceil(math.log2(m * config.zero_pad)))
        self.dq_s = 1.0 / (self.n_fft_q * df)
        self._set_range(config.speed_of_sound_m_s)
        # Weighted rms bandwidth of the taper, for the delay's Cramer-Rao spread.
        w2 = self.taper ** 2
        fbar = np.sum(w2 * self.freqs_hz) / np.sum(w2)
        self.rms_bandwidth_hz = float(np.sqrt(np.sum(w2 * (self.freqs_hz - fbar) ** 2) / np.sum(w2)))
        self._dft = None
        self._bin_index = np.arange(m, dtype=float)
        #: The all-valid mask (read-only); :meth:`analyse` recognises it without a test.
        self.all_valid = np.ones(m, dtype=bool)
        self.all_valid.setflags(write=False)
        # What the all-valid weights make of the fit and of the normalisation, computed
        # exactly as analyse() and analyse_moving() compute them for any mask.
        w = self.all_valid.astype(float)
        vw = self.vander * w[:, None]
        self._vw_t_1 = vw.T
        self._gram_1 = vw.T @ self.vander
        self._n_valid_1 = max(float(w.sum()), 1.0)
        u = self.taper * w
        self._uu_1 = float(u @ u)
        self._su_1 = float(u.sum())
        self._wv32_1 = self.all_valid.astype(np.float32)
        self._n_valid32_1 = max(float(self._wv32_1.sum()), 1.0)
        self._u32_1 = self.taper * self._wv32_1
        self._uu32_1 = float(self._u32_1 @ self._u32_1)
        self._wv32_pairs = np.repeat(self._wv32_1, 2)
        self._twiddles: dict[tuple[int, int], np.ndarray] = {}
        self._rows32 = None
        self._detrend_of = None

    @property
    def n_cells(self) -> int:
        return self.j_max - self.j_min + 1

    @property
    def nearest_m(self) -> float:
        """The nearest wall distance searched, m (see :func:`nearest_ripple_periods`)."""
        return float(distance_from_path_difference_m(self.j_min * self.dq_s * self.c_m_s,
                                                     *self.geometry))

    def _set_range(self, c_m_s: float) -> None:
        cfg = self.config
        geo = (cfg.source_axial_m, cfg.source_lateral_m)
        q_lo = float(path_difference_m(cfg.min_distance_m, *geo)) / c_m_s
        q_hi = float(path_difference_m(cfg.max_distance_m, *geo)) / c_m_s
        q_nyq = 1.0 / (2.0 * self.df_hz)
        if q_hi > MAX_DELAY_OF_NYQUIST * q_nyq:
            max_m = float(distance_from_path_difference_m(MAX_DELAY_OF_NYQUIST * q_nyq * c_m_s,
                                                          *geo))
            raise ConfigError(f"estimator.max_distance_m = {cfg.max_distance_m} is beyond the "
                              f"reach of this FFT size ({max_m:.2f} m)")
        # The nearest delay: the configured distance's, and never one with fewer ripple
        # periods over the band than the trend fit leaves alone (at 22.05 kHz, 3
        # periods over 0.3-10.2 kHz are 0.052 m on the axis; at 44.1 kHz 0.026 m, below
        # the default 0.03 m).
        width_hz = float(self.freqs_hz[-1] - self.freqs_hz[0])
        j_periods = int(math.ceil(nearest_ripple_periods(cfg.detrend_degree)
                                  / (width_hz * self.dq_s) - 1e-9))
        self.j_min = max(2, int(math.floor(q_lo / self.dq_s)), j_periods)
        self.j_max = int(math.ceil(q_hi / self.dq_s))
        if self.j_max < self.j_min + 2:
            near_m = float(distance_from_path_difference_m(self.j_min * self.dq_s * c_m_s, *geo))
            raise ConfigError(f"estimator.max_distance_m = {cfg.max_distance_m} is not beyond "
                              f"the nearest distance this band resolves ({near_m:.3f} m)")
        # The extended cells (``analyse(extended=True)``) reach the doubles of the
        # searched ones, where a comb's second peak lies (see comb.py).
        self.j_ext = min(int(2 * self.j_max * (1 + PARTNER_SPREAD)) + PARTNER_HALF_CELLS + 1,
                         self.n_fft_q // 2)
        self.c_m_s = c_m_s
        self.geometry = geo
        self.harmonic_limit = max_harmonic_ratio(
            (self.j_min + np.arange(self.j_max - self.j_min + 1)) * self.dq_s,
            math.hypot(*geo), c_m_s)
        # Phase per Hz and per m/s of path rate (the first product of analyse_moving's
        # theta, which depends on nothing else).
        self._theta_per_rate = (2.0 * np.pi / self.c_m_s) * self.freqs_hz[None, :]
        self._theta_per_rate32 = self._theta_per_rate.astype(np.float32)
        #: The coarse search's phase steps for its fixed rates: (key, w) (analyse_moving).
        self._coarse_w: tuple = (None, None)

    def set_speed_of_sound(self, c_m_s: float) -> None:
        """Use another speed of sound from now on (the air temperature changed)."""
        self._set_range(float(c_m_s))

    def _is_all_valid(self, valid: np.ndarray) -> bool:
        return valid is self.all_valid or bool(valid.all())

    def analyse(self, diff_db: np.ndarray, valid: np.ndarray, return_trend: bool = False,
                spectrum: bool = True, extended: bool = False):
        """Normalised ripple power ``z`` over the searched quefrency cells.

        Parameters
        ----------
        diff_db : ndarray, shape (M,)
            dB difference on the band bins.
        valid : ndarray of bool, shape (M,)
            False for masked (tonal) bins.
        return_trend : bool
            Also return the fitted slow trend of ``diff_db`` (dB, shape (M,)).
        spectrum : bool
            False: skip the cepstrum (``z`` is None), only fit the trend.
        extended : bool
            Return the cells up to ``j_ext`` (beyond the searched ones) too.

        Returns
        -------
        ndarray, shape (j_max - j_min + 1,) (``extended``: (j_ext - j_min + 1,)), or None
        """
        j_top = (self.j_ext if extended else self.j_max) + 1
        if self._is_all_valid(valid):
            # Weights of one: the same fit as below without the products by one.
            coef = _solve(self._gram_1, self._vw_t_1 @ diff_db)
            trend = self.vander @ coef
            if not spectrum:
                return (None, trend) if return_trend else None
            resid = diff_db - trend
            var = float(resid @ resid) / self._n_valid_1
            spec = np.fft.rfft(self.taper * resid, n=self.n_fft_q)[self.j_min:j_top]
            uu = self._uu_1
        else:
            w = valid.astype(float)
            vw = self.vander * w[:, None]
            # Normal equations of the weighted fit (a few unknowns, well conditioned:
            # Legendre polynomials on [-1, 1]); cheaper than a general least squares.
            coef = _solve(vw.T @ self.vander, vw.T @ diff_db)
            trend = self.vander @ coef
            if not spectrum:
                return (None, trend) if return_trend else None
            resid = (diff_db - trend) * w
            n_valid = max(float(w.sum()), 1.0)
            var = float(resid @ resid) / n_valid
            u = self.taper * w
            spec = np.fft.rfft(u * resid, n=self.n_fft_q)[self.j_min:j_top]
            uu = float(u @ u)
        power = spec.real ** 2 + spec.imag ** 2
        z = power / max(var * uu, 1e-300)
        return (z, trend) if return_trend else z

    def strong_ripple_share(self, z: np.ndarray, valid: np.ndarray) -> float:
        """Share of the residual's variance held by the strong reflectors' ripples.

        ``z`` is normalised by the variance of the detrended dB difference, which holds
        every reflector's ripple besides the noise: a strong wall (0.1 m: a ~ 0.4, a
        ripple of +-3 dB) makes that variance several times the noise's, and every
        other reflector's ``z`` (the floor, a second wall) as many times too small. A
        tapered sinusoid of amplitude ``A`` has the peak ``|C|^2 = (A/2)^2 (sum u)^2``
        and the variance ``A^2 / 2``: its share of the variance is
        ``2 z_peak sum(u^2) / (sum u)^2``. Summed over the local maxima above
        :data:`STRONG_RIPPLE_Z` (none, and the share 0, for noise alone: the null, and
        every threshold learned from it, are unchanged).

        Parameters
        ----------
        z : ndarray, shape (n,)
            :meth:`analyse`'s output (any run of cells).
        valid : ndarray of bool, shape (M,)
            The mask it was computed with.

        Returns
        -------
        float
            In ``[0, MAX_STRONG_SHARE]``; divide ``z`` by ``1 - share``.
        """
        # The few cells above the level first, then which of them are local maxima
        # (cheaper than comparing every cell with its neighbours in every update).
        above = np.flatnonzero(z[1:-1] > STRONG_RIPPLE_Z) + 1
        if above.size == 0:
            return 0.0
        peak = z[above]
        tops = above[(peak >= z[above - 1]) & (peak >= z[above + 1])]
        if self._is_all_valid(valid):
            uu, su = self._uu_1, self._su_1
        else:
            u = self.taper * valid
            uu, su = float(u @ u), float(u.sum())
        share = 2.0 * uu / max(su * su, 1e-300) * float(z[tops].sum())
        return min(share, MAX_STRONG_SHARE)

    def analyse_moving(self, ratios: np.ndarray, ages_s: np.ndarray, trend_db: np.ndarray,
                       valid: np.ndarray, path_rates_m_s: np.ndarray, lo: int = 0,
                       hi: int | None = None, order=None, coarse: bool = False,
                       path_offsets_m: np.ndarray | None = None) -> np.ndarray:
        """Ripple power of a moving wall, each segment's ripple moved to the newest time.

        A wall moving at ``v`` changes the reflection's extra path at
        ``path_rate = v * d(delta)/d(d0)``; segment ``j``, ``ages_s[j]`` old, saw the
        delay ``tau_now - path_rate * age / c``. Multiplying its normalised power ratio
        by ``exp(+2 pi i f path_rate age / c)`` lines all segments up at ``tau_now``
        before they are summed, so the ripple of a moving wall stays coherent over the
        whole window instead of smearing (0.26 m/s over 0.5 s smears 0.26 m of path,
        which decorrelates everything above ~1.3 kHz). With ``path_rate = 0`` this is
        the plain average of the ratios, as efficient as the dB difference of averages.

        Parameters
        ----------
        ratios : ndarray, shape (K, M) or (R, M) with ``order``
            Per-segment ``measured / reference`` power on the band bins, oldest first,
            segments evenly spaced in time.
        ages_s : ndarray, shape (K,)
            Age of each segment's centre at the update time, s (decreasing).
        trend_db : ndarray, shape (M,)
            Slow trend of the window's dB difference (from :meth:`analyse`).
        valid : ndarray of bool, shape (M,)
        path_rates_m_s : ndarray, shape (V,)
            Hypotheses for the rate of change of the extra path, m/s.
        lo, hi : int
            Range of cells (indices into the searched cells) to evaluate.
        order : sequence of int, optional
            The rows of ``ratios`` to use, oldest first (``K`` of them): a ring of
            segments is passed as it is stored, without a reordered copy.
        coarse : bool
            A first look over the whole range (``lo`` and ``hi`` are ignored) for
            ``path_rates_m_s`` (positive) and their negatives: every other cell only,
            ``c0, c0 + 2, ...`` of the searched ones (``c0`` =
            :attr:`coarse_first_cell`), from half as long an FFT (a peak between two
            cells keeps over 90 % of its height). The ratios are real, so a rate's
            negative lines the segments up with the conjugate phases: its spectrum is
            the same FFT's at the negative delays, and costs nothing more.
        path_offsets_m : ndarray, shape (K,), optional
            Each segment's extra path beyond the constant rate's, oldest first, m: the
            segment saw ``path_now - rate * age + offset`` (a wall whose speed changed
            over the window). Each row is turned by the offset's phase before the sum
            (not with ``coarse``, whose negative rates need real rows).

        Returns
        -------
        ndarray, shape (V, hi - lo), or (2 V, C) with ``coarse``: the rows of
        ``-path_rates_m_s[::-1]``, then those of ``path_rates_m_s``.
        """
        hi = self.n_cells if hi is None else hi
        if order is None:
            order = range(ratios.shape[0])
        elif len(order) < ratios.shape[0]:
            # A short window of a long ring: convert only the rows it uses.
            ratios = ratios[np.asarray(order)]
            order = range(ratios.shape[0])
        k = len(order)
        rates = np.atleast_1d(np.asarray(path_rates_m_s, dtype=float))[:, None]
        step_s = float(ages_s[0] - ages_s[1]) if k > 1 else 0.0
        # Single precision throughout: the sums only rank peaks, and complex64 halves
        # the cost of the Horner loop, the largest part of an update. The phase factors
        # too are made in single precision (cos/sin of float32 are vectorised, the
        # complex exponential of complex128 is several times slower).
        key = (rates.tobytes(), step_s) if coarse else None
        w = self._coarse_w[1] if coarse and self._coarse_w[0] == key else None
        if w is None:
            w = _cis32(self._theta_per_rate32 * (step_s * rates).astype(np.float32))   # (V, M)
            if coarse:
                self._coarse_w = (key, w)
        # (ratio * 10 ** (-trend / 10) - 1) as float32, into one reused buffer (in
        # float32 when the ratios are).
        if self._rows32 is None or self._rows32.shape != ratios.shape:
            self._rows32 = np.empty(ratios.shape, dtype=np.float32)
        rows = self._rows32
        if trend_db is not self._detrend_of:
            # One trend serves all of an update's searches (made once while it holds).
            self._detrend_of = trend_db
            self._detrend = 10.0 ** (-trend_db / 10.0)
            self._detrend32 = self._detrend.astype(np.float32)
        detrend = self._detrend
        if ratios.dtype == np.float32:
            np.multiply(ratios, self._detrend32, out=rows)
            rows -= 1.0
        else:
            np.subtract(ratios * detrend, 1.0, out=rows)
        acc = np.zeros(w.shape, dtype=np.complex64)
        acc_re = acc.real
        first, *rest = order
        if path_offsets_m is not None and not coarse:
            # Each row turned by its own offset's phase, then the same Horner sum.
            turn = _cis32(-self._theta_per_rate32[0][None, :]
                          * np.asarray(path_offsets_m, dtype=np.float32)[:, None])   # (K, M)
            acc[:] = rows[first] * turn[0]
            for n_j, j in enumerate(rest, 1):
                acc *= w
                acc += rows[j] * turn[n_j]
        else:
            acc_re[:] = rows[first]
            for j in rest:       # Horner: sum_j row_j * w**(age index of j)
                acc *= w
                # The rows are real: added to the real parts in place (adding them to
                # the complex array would convert each to complex first).
                acc_re += rows[j]
        if self._is_all_valid(valid):
            wv, n_valid, uu = self._wv32_1, self._n_valid32_1, self._uu32_1
            u_k = None
        else:
            wv = valid.astype(np.float32)
            n_valid = max(float(wv.sum()), 1.0)
            u = self.taper * wv
            uu = float(u @ u)
            u_k = u / k
        # |acc|^2 weighted: the interleaved real and imaginary parts squared, each pair
        # weighted by its bin's weight.
        parts = acc.view(np.float32)
        pair_w = self._wv32_pairs if u_k is None else np.repeat(wv, 2)
        var = ((parts * parts) @ pair_w).astype(float) / (n_valid * k * k)
        # Only the gate's cells are needed: a DFT over them (a matrix product with
        # precomputed twiddles) is much cheaper than an FFT over all. The newest
        # segment is moved to the update time by the phase of its age (the step
        # between segments when it is half a segment old, as in a window of
        # half-overlapping segments); the twiddle of the first cell and the taper are
        # one factor that depends on the gate's position only.
        j0 = self.j_min + lo
        n = hi - lo
        newest = w if math.isclose(ages_s[-1], step_s, rel_tol=1e-9) \
            else _cis32(self._theta_per_rate * rates * ages_s[-1])
        x = acc * newest
        if coarse:
            x *= self._first_cell_taper(0, k, u_k)
            n_half = self.n_fft_q // 2
            b0, b1 = (self.j_min + 1) // 2, self.j_max // 2 + 1
            full = _fft_rows(x, n_half)
            # Bin n_half - b of the conjugate's FFT is bin b's conjugate: the negative
            # rates' delays b0..b1 read backwards from the end, rows reversed.
            spec = np.concatenate([full[::-1, n_half - b0:n_half - b1:-1], full[:, b0:b1]])
            var = np.concatenate([var[::-1], var])
            # Kept for coarse_refine: the lined-up, tapered sums and the normalisation.
            self._coarse = (x, np.maximum(var * uu, 1e-300))
        elif n > MOVING_FFT_CELLS_OF_NFFT * self.n_fft_q:
            # Most of the range (a search with no track): one FFT, single precision.
            x *= self._first_cell_taper(0, k, u_k)
            spec = _fft_rows(x, self.n_fft_q)[:, j0:j0 + n]
        else:
            x *= self._first_cell_taper(j0, k, u_k)
            spec = self._dft_matrix(n) @ x.T
            spec = spec.T
        power = spec.real ** 2
        power += spec.imag ** 2
        return power / np.maximum(var * uu, 1e-300).astype(np.float32)[:, None]

    def coarse_refine(self, row: int, lo: int, hi: int) -> np.ndarray:
        """The last ``coarse`` search's row ``row`` (of its 2 V) at every cell of
        ``lo:hi``, shape (hi - lo,): a DFT of the sums it lined up, at those delays
        only (the negative rates' sums are the positive ones' conjugates)."""
        x, norm = self._coarse
        v = x.shape[0]
        xr = x[row - v] if row >= v else np.conj(x[v - 1 - row])
        j0 = self.j_min + lo
        tw = _cis32(self._bin_index * (-2.0 * np.pi * j0 / self.n_fft_q))
        spec = self._dft_matrix(hi - lo) @ (xr * tw)
        return (spec.real ** 2 + spec.imag ** 2) / np.float32(norm[row])

    @property
    def coarse_first_cell(self) -> int:
        """The first searched cell of :meth:`analyse_moving`'s ``coarse`` rows."""
        return 2 * ((self.j_min + 1) // 2) - self.j_min

    def coarse_columns(self, lo: int, hi: int) -> slice:
        """The columns of the ``coarse`` rows that hold the searched cells ``lo:hi``."""
        c0 = self.coarse_first_cell
        return slice(max(lo - c0 + 1, 0) // 2, max(hi - c0 + 1, 0) // 2)

    def _first_cell_taper(self, j0: int, k: int, u_k: np.ndarray | None) -> np.ndarray:
        """``exp(-2 pi i j0 m / n_fft_q) * taper_m / k`` as complex64, shape (M,);
        kept for the all-valid taper (``u_k`` None), where a gate stays put for many
        updates."""
        if u_k is not None:
            return (np.exp((-2j * np.pi * j0 / self.n_fft_q) * self._bin_index) * u_k
                    ).astype(np.complex64)
        key = (j0, k)
        out = self._twiddles.get(key)
        if out is None:
            if len(self._twiddles) >= 256:
                self._twiddles.clear()
            out = self._twiddles[key] = (
                np.exp((-2j * np.pi * j0 / self.n_fft_q) * self._bin_index)
                * (self._u32_1 / k)).astype(np.complex64)
        return out

    def _dft_matrix(self, n: int) -> np.ndarray:
        """Twiddles ``exp(-2 pi i j k / n_fft_q)``, shape (n, M), rows contiguous."""
        if self._dft is None or self._dft.shape[0] < n:
            size = max(n, 2 * (self._dft.shape[0] if self._dft is not None else 64))
            k = np.arange(self.freqs_hz.size)[None, :]
            # complex64: the products only rank peaks, single precision is plenty and
            # halves the cost of the one matrix product of an update.
            self._dft = np.exp(-2j * np.pi * np.arange(size)[:, None] * k / self.n_fft_q
                               ).astype(np.complex64)
        return self._dft[:n]

    def velocity_resolution_m_s(self, window_s: float) -> float:
        """Velocity error that halves the coherence of a window (m/s of wall speed)."""
        f_rms = float(np.sqrt(np.mean(self.freqs_hz ** 2)))
        return self.c_m_s / (4.0 * f_rms * window_s)

    def peak(self, z: np.ndarray, lo: int = 0, hi: int | None = None, gain=None, offset: int = 0):
        """Strongest cell in ``z[lo:hi]``, refined; returns ``(delay_s, z_peak)``.

        ``gain`` (shape (n_cells,), or None): the per-cell factors ``z`` was scaled by
        (the clutter map), ``z[0]`` being cell ``offset``; the peak is located on the
        unscaled values.
        """
        hi = z.size if hi is None else hi
        seg = z[lo:hi]
        if seg.size == 0:
            return None
        k = lo + int(seg.argmax())
        delta, zk = _refine(z, k, gain, offset)
        return (self.j_min + k + delta) * self.dq_s, zk

    def peaks_in(self, z_parts: np.ndarray, lo: int, gain=None) -> list:
        """:meth:`peak` of each row of ``z_parts`` (shape (V, n): cells ``lo:lo + n``),
        ``(delay_s, z_peak)`` per row, one argmax for all.

        With ``gain`` (see :meth:`peak`) the rows -- hypotheses of one reflector's speed
        -- are compared on their unscaled peaks, all scaled by the factor at the best
        one's cell: a row whose peak sits on the other side of a step of the factor
        must not win for that (it would bias the speed, and the distance with it).
        """
        if gain is not None:
            g = gain[lo:lo + z_parts.shape[1]]
            if not (g == g[0]).all():
                raw = z_parts / g
                found = [(k, *_refine(row, k)) for row, k in zip(raw, raw.argmax(axis=1).tolist())]
                factor = float(g[max(found, key=lambda f: f[2])[0]])
                return [((self.j_min + k + delta) * self.dq_s + lo * self.dq_s, zk * factor)
                        for k, delta, zk in found]
        out = []
        for row, k in zip(z_parts, z_parts.argmax(axis=1).tolist()):
            delta, zk = _refine(row, k)
            out.append(((self.j_min + k + delta) * self.dq_s + lo * self.dq_s, zk))
        return out

    def cell_of_distance(self, distance_m: float) -> float:
        """Index into ``z`` (fractional) of a wall distance."""
        q = float(path_difference_m(distance_m, *self.geometry)) / self.c_m_s
        return q / self.dq_s - self.j_min

    def distance_of_delay(self, delay_s):
        """Wall distance (m) of a delay (s); scalars or arrays."""
        if isinstance(delay_s, float):
            return distance_from_path_difference_m(self.c_m_s * delay_s, *self.geometry)
        out = distance_from_path_difference_m(self.c_m_s * np.asarray(delay_s), *self.geometry)
        return float(out) if np.ndim(out) == 0 else out

    def std_of(self, distance_m: float, z: float) -> float:
        """Cramer-Rao-style 1-sigma spread of the distance for a peak of height ``z``."""
        sigma_tau = 1.0 / (2.0 * math.pi * self.rms_bandwidth_hz * math.sqrt(2.0 * max(z, 1e-9)))
        return float(self.c_m_s * sigma_tau * distance_per_path_m(distance_m, *self.geometry))


def _refine(z: np.ndarray, k: int, gain=None, offset: int = 0):
    """Gaussian interpolation of the peak at cell ``k`` of ``z``: ``(offset, height)``,
    the peak at cell ``k + offset`` (Python floats: ``math.log``/``exp`` give the same
    bits as numpy's on scalars, at a fraction of the call's cost).

    With ``gain`` (per-cell factors ``z`` was scaled by, ``z[0]`` being cell
    ``offset``), a peak on a step of the factor is located on the unscaled values
    (their maximum next to ``k``; the offset is then from ``k``): the step would move
    it. The height is scaled by the factor at the peak."""
    if gain is not None and 0 < k < z.size - 1:
        g = gain[offset:offset + z.size]
        if not (g[k - 1] == g[k] == g[k + 1]):
            raw = z / g
            k0 = k
            while 0 < k < z.size - 1 and max(raw[k - 1], raw[k + 1]) > raw[k]:
                k = k + 1 if raw[k + 1] > raw[k - 1] else k - 1
            delta, zk = _refine(raw, k)
            return k - k0 + delta, zk * float(g[k])
    zk = float(z[k])
    delta = 0.0
    if 0 < k < z.size - 1:
        z_lo, z_hi = float(z[k - 1]), float(z[k + 1])
        if z_lo > 0 and z_hi > 0:
            a, b, c = math.log(z_lo), math.log(zk), math.log(z_hi)
            den = a - 2 * b + c
            if den < 0:
                delta = min(max(0.5 * (a - c) / den, -0.5), 0.5)
                zk = math.exp(b - 0.25 * (a - c) * delta)
    return delta, zk


def _cis32(phase: np.ndarray) -> np.ndarray:
    """``exp(1j * phase)`` as complex64, from float32 cos and sin (vectorised; the
    phase error of float32 arguments, 1e-7 of the phase, is far below what ranks peaks)."""
    out = np.empty(phase.shape, dtype=np.complex64)
    p32 = phase.astype(np.float32)
    np.cos(p32, out=out.real)
    np.sin(p32, out=out.imag)
    return out


def _fft_rows(x: np.ndarray, n: int) -> np.ndarray:
    """The ``n``-point FFT of each row of ``x``, shape ``(rows, n)``, complex64 in and out.

    ``numpy.fft``, not ``scipy.fft``: on these stacked single-precision rows scipy's is
    1.6 (7 x 915 -> 2048: 51 against 81 us) to 4 (9 x 1830 -> 4096) times faster, but
    importing ``scipy.fft`` costs 0.15-0.17 s of CPU (its array-API layer walks numpy,
    importing ``numpy.f2py`` and ``charset_normalizer``): 1.5 % of a 10 s WAV's
    ``companion estimate``, against the 30 us a search with no wall tracked loses per
    update (0.06 % of the audio at 20 updates a second).
    """
    # numpy < 2 transforms in double precision; the callers' arithmetic is single.
    return np.fft.fft(x, n=n, axis=1).astype(np.complex64, copy=False)


try:
    # The gufunc behind np.linalg.solve, without its per-call checks and error-state
    # context (a tenth of a small update). The normal matrices here are positive
    # definite: never singular.
    from numpy.linalg import _umath_linalg

    def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _umath_linalg.solve1(a, b, signature="dd->d")
except (ImportError, AttributeError):  # pragma: no cover - another numpy layout
    _solve = np.linalg.solve


# --------------------------------------------------------------------------- streaming base
class StreamingEstimator:
    """Common streaming machinery: segments of ``nfft`` at a hop of ``nfft / 2``.

    Subclasses implement ``_update(t_s, psd, duty)`` for each new segment (or override
    ``_segment(t_s, seg, duty)`` to skip the spectrum of a segment they will not use).
    """

    nfft: int

    #: Samples the input buffer holds beyond one segment before it is compacted: a few
    #: hops, so that moving the unconsumed samples to its front is rare.
    _BUFFER_SEGMENTS = 8

    def __init__(self, sample_rate_hz: float, nfft: int, t0_s: float = 0.0):
        self.sample_rate_hz = float(sample_rate_hz)
        self.psd = SegmentPSD(nfft, sample_rate_hz)
        self.nfft = nfft
        self.hop = nfft // 2
        # Samples and per-sample throttle not consumed yet are buf[_start:_end]: one
        # preallocated buffer instead of a concatenation per block and a slice per
        # segment (allocations are most of the cost of a small update).
        cap = nfft * self._BUFFER_SEGMENTS
        self._buf = np.zeros(cap)
        self._duty = np.zeros(cap)
        self._start = self._end = 0
        # The throttle of each block as given: [first sample (absolute), value or
        # None for a per-sample array], oldest first, so that a segment inside one
        # constant throttle needs no per-sample comparison.
        self._duty_blocks: list[list] = []
        self._n_consumed = 0       # samples dropped from the front of the buffer so far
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
        samples = np.asarray(samples).reshape(-1)
        if samples.dtype != np.float32 and samples.dtype != np.float64:
            samples = samples.astype(np.float64)
        scalar = np.ndim(duty) == 0
        if scalar:
            duty = float(duty)
        else:
            duty = np.broadcast_to(np.asarray(duty, dtype=np.float64), samples.shape)
        out = []
        n = samples.size
        pos = 0
        while pos < n:
            take = self._room(n - pos)
            end = self._end + take
            # Assignment converts float32 to float64 exactly, without a temporary.
            self._buf[self._end:end] = samples[pos:pos + take]
            self._duty[self._end:end] = duty if scalar else duty[pos:pos + take]
            self._note_duty(self._n_consumed + self._end - self._start,
                            duty if scalar else None)
            self._end = end
            pos += take
            self._run_segments(out)
        return out

    def _room(self, wanted: int) -> int:
        """Make room at the end of the buffer; return how many samples fit (<= wanted)."""
        cap = self._buf.size
        if self._end == cap or (self._end + wanted > cap and self._start > 0):
            n = self._end - self._start
            self._buf[:n] = self._buf[self._start:self._end]
            self._duty[:n] = self._duty[self._start:self._end]
            self._start, self._end = 0, n
        return min(wanted, cap - self._end)

    def _note_duty(self, first_sample: int, value) -> None:
        blocks = self._duty_blocks
        if blocks and value is not None and blocks[-1][1] is not None and value == blocks[-1][1]:
            return       # the same throttle goes on
        blocks.append([first_sample, value])

    def _segment_duty(self, seg_duty: np.ndarray) -> float:
        """The throttle of the segment starting at the buffer's start."""
        blocks = self._duty_blocks
        first, last = self._n_consumed, self._n_consumed + self.nfft
        # Blocks that ended before this segment are no longer needed.
        while len(blocks) > 1 and blocks[1][0] <= first:
            blocks.pop(0)
        if blocks[0][1] is not None and (len(blocks) == 1 or blocks[1][0] >= last):
            # One constant throttle (its first sample's value: what the per-sample
            # comparison below would return).
            return float(seg_duty[0])
        # The mean of a constant is not always that constant in floating point.
        return float(seg_duty[0]) if np.all(seg_duty == seg_duty[0]) else float(np.mean(seg_duty))

    def _run_segments(self, out: list) -> None:
        nfft, hop = self.nfft, self.hop
        while self._end - self._start >= nfft:
            s = self._start
            seg = self._buf[s:s + nfft]
            seg_duty = self._segment_duty(self._duty[s:s + nfft])
            t_s = self.t0_s + (self._n_consumed + nfft) / self.sample_rate_hz
            out.append(self._segment(t_s, seg, seg_duty))
            self._start += hop
            self._n_consumed += hop

    def _segment(self, t_s: float, seg: np.ndarray, duty: float) -> Estimate:
        """One new segment (a view into the input buffer, valid during this call)."""
        problem = segment_problem(seg)
        return self._update(t_s, problem if problem else self.psd(seg), duty)

    def _update(self, t_s, psd, duty) -> Estimate:  # pragma: no cover - abstract
        raise NotImplementedError

    def set_temperature_c(self, temperature_c: float) -> None:
        """Air temperature from now on (for the speed of sound), °C."""
        raise NotImplementedError  # pragma: no cover - abstract


class _Window:
    """Ring of the last ``n`` per-segment arrays with a running validity count.

    Parameters
    ----------
    n, width : int
        Rows and their length.
    dtype : numpy dtype
        Of the rows.
    running : bool
        Keep :meth:`sum` up to date as rows come and go (two row operations per push)
        instead of summing all rows when asked, and sum them afresh once per ``n``
        changed rows so that rounding does not accumulate. The sum then differs from
        ``rows.sum(axis=0)`` by rounding only; reading the whole ring in every update
        costs more than the rest of a small update when the caches are cold.

    ``version`` changes whenever a row's content changes, so that what is made from
    the sum (its dB) need not be made again while no row changed (the reference
    spectra at a steady throttle).
    """

    def __init__(self, n: int, width: int, dtype=np.float64, running: bool = False):
        self.rows = np.zeros((n, width), dtype=dtype)
        self.ok = np.zeros(n, dtype=bool)
        self.i = 0
        self.version = 0
        self._n_ok = 0
        self._keys: list = [None] * n
        self._running = running
        self._sum = np.zeros(width, dtype=dtype) if running else None
        self._sum_version = 0 if running else -1
        self._changes = 0

    def push(self, row, key=None) -> None:
        """Append ``row`` (None: a segment without one). Rows pushed with the same
        ``key`` (not None) must be equal: a slot that holds that key is not rewritten."""
        i = self.i
        if row is None:
            if self.ok[i]:
                self.ok[i] = False
                self._n_ok -= 1
        else:
            if key is None or self._keys[i] != key:
                if self._running:
                    self._sum -= self.rows[i]
                    self._sum += row
                self.rows[i] = row
                self._keys[i] = key
                self._changed()
            self._set_ok(i)
        self.i = (i + 1) % self.rows.shape[0]

    def _changed(self) -> None:
        self.version += 1
        if self._running:
            self._changes += 1
            if self._changes >= self.rows.shape[0]:
                self._changes = 0
                self._sum = self.rows.sum(axis=0)
            self._sum_version = self.version

    def _set_ok(self, i: int) -> None:
        if not self.ok[i]:
            self.ok[i] = True
            self._n_ok += 1

    @property
    def full(self) -> bool:
        return self._n_ok == self.rows.shape[0]

    def newest_sum(self, n: int) -> np.ndarray | None:
        """Sum of the newest ``n`` rows, or None unless all of them hold one."""
        idx = (self.i - 1 - np.arange(n)) % self.rows.shape[0]
        if not self.ok[idx].all():
            return None
        return self.rows[idx].sum(axis=0)

    def sum(self) -> np.ndarray:
        """Sum of the rows (all slots, oldest rows included); do not modify it."""
        if self._sum_version != self.version:
            self._sum = self.rows.sum(axis=0)
            self._sum_version = self.version
        return self._sum


def segments_in_window(window_s: float, sample_rate_hz: float, nfft: int) -> int:
    """Number of 50 %-overlapping segments of ``nfft`` that fit in ``window_s``."""
    n = int(round(window_s * sample_rate_hz))
    return max(1, 1 + (n - nfft) // (nfft // 2)) if n >= nfft else 1


#: Samples at or above this magnitude count as clipped (0.99, so that the positive
#: rail of 8-bit audio, 127/128, counts too).
CLIP_LEVEL = 0.99
#: This many identical consecutive samples (below full scale) are digital silence: a
#: muted or disconnected microphone, a dropout. Real sound, even 16-bit microphone
#: self-noise, never holds one value for 1.5 ms.
SILENCE_RUN_SAMPLES = 64


def digital_silence_mask(x: np.ndarray, min_run: int = SILENCE_RUN_SAMPLES) -> np.ndarray:
    """Samples in runs of at least ``min_run`` identical values below full scale.

    Parameters
    ----------
    x : ndarray, shape (n,)
        Audio, full scale 1.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    x = np.asarray(x)
    mask = np.zeros(x.size, dtype=bool)
    if x.size < min_run:
        return mask
    # NaN != NaN, and a constant run at full scale is clipping, not silence.
    same = (x[1:] == x[:-1]) & (np.abs(x[1:]) < CLIP_LEVEL)
    edges = np.diff(np.concatenate(([0], same.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    # same[k] compares samples k and k+1: a run same[s:e] covers samples s..e.
    long_runs = ends - starts + 1 >= min_run
    for s0, e0 in zip(starts[long_runs], ends[long_runs]):
        mask[s0:e0 + 1] = True
    return mask


def segment_problem(seg: np.ndarray) -> str | None:
    """Why a segment of audio cannot be used, or None.

    Clipping folds harmonics over the whole spectrum and digital silence has none, so
    either would look like anything but the free-field spectrum: such segments never
    enter an average, and no window that overlaps them gives a distance.
    """
    lo, hi = float(seg.min()), float(seg.max())
    # Both inside the rails: every sample is finite (NaN propagates into min/max) and
    # none is clipped, without the per-sample tests below.
    if not (-CLIP_LEVEL < lo and hi < CLIP_LEVEL):
        if not np.all(np.isfinite(seg)):
            return "audio not finite (NaN/inf)"
        if np.count_nonzero(np.abs(seg) >= CLIP_LEVEL) > 0.01 * seg.size:
            return "audio clipped"
    # A run of SILENCE_RUN_SAMPLES equal samples needs that many equal neighbours:
    # count them first (cheap), look for the run only when there are enough.
    if np.count_nonzero(seg[1:] == seg[:-1]) >= SILENCE_RUN_SAMPLES - 1 \
            and digital_silence_mask(seg).any():
        return "digital silence (constant samples)"
    return None


def _nan_reason(psd, duty, table, tolerance):
    if isinstance(psd, str):
        return psd
    return _duty_reason(duty, table, tolerance)


def _duty_reason(duty, table, tolerance):
    """Why a segment's throttle cannot be used, or None."""
    if not math.isfinite(duty):
        return "throttle unknown"
    if not table.covers(duty, tolerance):
        return (f"throttle {duty:.3f} outside the table's "
                f"{table.duties[0]:.2f}-{table.duties[-1]:.2f}")
    return None


def _drop_before(rows: deque, t_min_s: float) -> None:
    """Drop the rows of ``rows`` (``(t_s, ...)``, oldest first) older than ``t_min_s``."""
    while rows and rows[0][0] < t_min_s:
        rows.popleft()


class DefaultEstimator(StreamingEstimator):
    """The default cepstral method (see the module docstring).

    Parameters
    ----------
    table : FreeFieldTable
        Free-field table of the vehicle at this sample rate.
    config : EstimatorConfig
    t0_s : float
        Time of the first sample, s.
    still_only : bool
        Look for still walls only: the tracked wall's gate is always searched in the
        plain spectrum, never in motion-compensated ones, and no search follows a rate
        hint. For the adaptive window's long window, which is used only while the wall
        and the vehicle are still: there the plain spectrum's peak is the higher (the
        compensated ones trade up to a quarter of it for the speed they measure), and
        the motion search, most of an update's cost, is not needed. Its wall's gate
        keeps the full threshold, and the clutter map's cells are not searched (see
        ``_search_gate`` and ``_cell_gain``).
    """

    def __init__(self, table: FreeFieldTable, config: EstimatorConfig = EstimatorConfig(),
                 t0_s: float = 0.0, *, still_only: bool = False):
        super().__init__(table.sample_rate_hz, table.nfft, t0_s)
        self.table = table
        self.still_only = still_only
        #: False: the segments go into the window, but no wall is looked for (the
        #: update's reason is :data:`NOT_SEARCHED`; the tracks age as in a gap).
        self.searching = True
        # A source position measured at known wall distances beats a guessed one.
        if table.wall_geometry is not None:
            s_m, h_m = table.wall_geometry
            config = replace(config, source_axial_m=s_m, source_lateral_m=h_m)
        # The table's thresholds were learned with its own band taper (tables without
        # the key: Hann's); another taper has another null.
        taper_cal = table_taper_alpha(table)
        if config.taper_alpha is None:
            config = replace(config, taper_alpha=taper_cal)
        elif taper_cal != config.taper_alpha:
            raise TableMismatchError(
                f"table was calibrated with estimator.taper_alpha = {taper_cal:g}, the "
                f"settings ask for {config.taper_alpha:g}: calibrate again with these "
                "settings (its thresholds are learned with the taper), or leave "
                "taper_alpha unset to use the table's")
        # So were they with its detrend degree and zero padding: another of either has
        # another null, and nothing corrects the thresholds for it (the search range
        # is corrected for, below).
        for key in ("detrend_degree", "zero_pad"):
            learned = table.cfar.get(key) if isinstance(table.cfar, dict) else None
            if learned is not None and int(learned) != getattr(config, key):
                raise TableMismatchError(
                    f"table was calibrated with estimator.{key} = {int(learned)}, the "
                    f"settings ask for {getattr(config, key)}: calibrate again with these "
                    "settings (companion calibrate --config FILE)")
        self.config = config
        self.analyser = RippleAnalyser(table.freqs_hz, config)
        band = self.analyser.band
        self._band = band
        # The spectra are kept over the band and the bins its tonal mask looks at.
        self._lo = max(0, band[0] - TONAL_CONTEXT_BINS)
        self._hi = min(table.freqs_hz.size, band[-1] + TONAL_CONTEXT_BINS + 1)
        self.n_segments = segments_in_window(config.window_s, self.sample_rate_hz, self.nfft)
        width = self._hi - self._lo
        # Running sums: the measured rows change in every update, the reference rows
        # with the throttle (in flight, all the time).
        self._meas = _Window(self.n_segments, width, running=True)
        self._ref = _Window(self.n_segments, width, running=True)
        self._psd_row = np.empty(width)
        self._ref_cache = (None, None)
        self._ref_db_cache = (-1, None)
        self._mask_cache = (None, None)
        # Throttle of each segment in the window (a list: its range is all the window
        # needs, and min/max of a few floats are cheaper without numpy).
        self._duty_ring = [math.nan] * self.n_segments
        self._duty_i = 0
        #: Updates are held until this time (s) after a sweep of the throttle, and
        #: whether the throttle gate's present hold is one; the throttle told with each
        #: segment of the last two windows, used or not (NaN: unknown): a spin-up fills
        #: the window on its way up, and the gate first sees only the end of it.
        self._duty_settle_t = -math.inf
        self._in_sweep = False
        self._duty_told: deque = deque(maxlen=2 * self.n_segments)
        #: Each segment's level against the reference over the band, dB (NaN: none).
        self._level_ring = np.full(self.n_segments, np.nan)
        # Single precision, as the motion search uses them (half the memory to read).
        self._ratio = _Window(self.n_segments, band.size, dtype=np.float32)
        #: The rate hint when each segment of ``_ratio`` came (same slots; NaN: none).
        self._hint_ring = np.full(self.n_segments, np.nan)
        #: The height's rate told when each segment came (same slots; NaN: none), m/s.
        self._climb_ring = np.full(self.n_segments, np.nan)
        self._ratio_row = np.empty(band.size)
        self._band_in = slice(band[0] - self._lo, band[0] - self._lo + band.size)
        hop_s = self.hop / self.sample_rate_hz
        # Ages of the segment centres at the update time, oldest first.
        self._ages_s = (self.nfft / (2.0 * self.sample_rate_hz)
                        + hop_s * np.arange(self.n_segments - 1, -1, -1))
        self.lag_s = (self.nfft + (self.n_segments - 1) * self.hop) / (2.0 * self.sample_rate_hz)
        thr_table = table.z_threshold(config.window_s)
        thr = thr_table
        # The table's threshold was learned over its own search range; a different
        # range has a different number of cells (max of n Exp(1) variables).
        cells_cal = table.cfar.get("n_cells")
        if cells_cal:
            thr += math.log(self.analyser.n_cells / float(cells_cal))
        self.threshold_z = thr
        # The clutter map: delays where this vehicle's own residue sits (the comb of its
        # rotor lines between rows) keep their own, higher threshold. Their z is scaled
        # by threshold / clutter threshold, so every later test stays against one number.
        # Each range has its own (calibrate._range_thresholds): ``(range, factor)``.
        self._clutter = None
        clutter = table.clutter_ranges_at(config.window_s)
        if clutter is not None and max(t for _, t in clutter) > thr_table:
            self._clutter = [(r, min(thr_table / t, 1.0)) for r, t in clutter]
        #: The clutter map's factors of this update's cells (None: none), and the last
        #: throttle they were computed for.
        self._gain = None
        self._gain_cache: tuple = (None, None)
        #: The cells of the last plain spectrum's comb pairs (comb.py; None: none), and
        #: the known reflectors' cells (the floor) that are no comb.
        self._comb = None
        self._known_cells: list = []
        self._comb_memory = CombMemory(config.window_s)
        #: When each searched cell was last in a comb pair, s (-inf: never).
        self._comb_t: np.ndarray | None = None
        self._comb_prior = table.line_comb_delays_s
        self._prior_cache: tuple = (None, None)
        # The level gate: what this vehicle's own noise does within a window (learned at
        # calibration), and never below the configured one.
        learned = table.level_change_db(config.window_s)
        self.level_change_db = max(config.max_level_change_db,
                                   learned if learned is not None else 0.0)
        self.tracker = WallTracker(config.tracker, self.n_segments, still=still_only)
        #: The floor's own track, over its apparent wall distance (see set_height).
        # A floor stays where the height says: its track lives through longer gaps than a
        # wall's, so that a weak floor is searched in its narrow gate (a low threshold)
        # instead of the whole range the height allows.
        self.floor_tracker = WallTracker(replace(config.tracker, coast_s=max(
            config.tracker.coast_s, FLOOR_COAST_S)), self.n_segments)
        self._height: tuple[float, float, float] | None = None
        #: Reflectors besides the wall and the floor (a second wall, a ceiling).
        self.other_trackers = [WallTracker(config.tracker, self.n_segments)
                               for _ in range(N_OTHER_TRACKS)]
        #: The floor's acoustic height minus the given one, learned while it is tracked
        #: (a barometer's or EKF's height is off by a few cm to dm), m.
        self._height_offset_m = 0.0
        self._offset_hits = 0
        self._offset_t: float | None = None
        #: The lowest and highest given height while the offset was learned, m.
        self._offset_span: tuple[float, float] | None = None
        self._floor_sure = False
        self._floor_probation = 0
        #: When another reflector than the floor's track was last seen in the height's
        #: range, s.
        self._rival_t: float | None = None
        self._rival_hits = deque(maxlen=config.tracker.confirm_window)
        #: How many reflectors the height's range held in the last updates without a
        #: floor track.
        self._floor_rivals = deque(maxlen=config.tracker.confirm_window)
        #: (t_s, log of z moved with the height over z still) of the floor track's cells,
        #: over FLOOR_FOLLOW_S; whether the track was seen to follow the height.
        self._follow: deque = deque()
        self._followed = False
        #: (t_s, the floor's measured rate minus the height's), m/s, over FLOOR_FOLLOW_S.
        self._rate_errors: deque = deque()
        #: Tracks that stayed put while the height moved: (t_s, apparent distance, m).
        self._not_floor: deque = deque()
        self._images: tuple = ((), None)
        #: The floor track's distance when a wall was last seen go into its cells (a
        #: wall may hide in the floor's peak), m; None: no wall known to hide there.
        self._hidden_at_m: float | None = None
        #: Where the floor track was confirmed, m, and whether it has moved away from
        #: there since (then a wall hiding in its peak would have shown apart from it).
        self._floor_from_m: float | None = None
        self._floor_moved = False
        self._rates: deque = deque()          # (t_s, floor rate from the height) in the window
        #: The floor's apparent distances the height gave over the window, (t_s, m), and
        #: the cells they span when the floor moved beyond its own cells (None: it did
        #: not): the window still holds the floor where it was.
        self._apparent_seen: deque = deque()
        self._smear_cells: tuple | None = None
        self._smear_span_m: tuple | None = None
        self._reseed_offset_m: float | None = None
        #: When the climb's start or stop that the reseed follows was first seen, s.
        self._reseed_t_s = 0.0
        #: The floor under the calibration recordings (``calibrate --height-m``) is in
        #: every row of the table: flown at another height, it leaves its own ripple,
        #: negated, at its delay. Its apparent distance, m, or None.
        cal_h = table.meta.get("calibration_height_m") if isinstance(table.meta, dict) else None
        self._calibration_floor_m = None if cal_h is None else self._apparent_of_height(float(cal_h))
        self._n_gated = 0
        self._gate_misses = 0           # updates in a row the tracked wall's gate missed
        #: The strong ripples' share of the variance (RippleAnalyser.strong_ripple_share)
        #: in the last plain spectrum, and that spectrum's time, s.
        self._strong_share = 0.0
        self._strong_share_t = -math.inf
        #: The tracked floor's own share of that variance (its peak alone), which the
        #: wall's searches take out of their noise (see _without_floor_ripple).
        self._floor_share = 0.0
        #: The floor track's own cells (its gate) this update, or None: where its share
        #: is measured (not the height's whole range, which may hold the wall).
        self._floor_own_cells: tuple | None = None
        self.velocity_step_m_s = self.analyser.velocity_resolution_m_s(
            self.n_segments * self.hop / self.sample_rate_hz)
        fast_s = min(config.fast_wall_window_s, config.window_s)
        self._n_fast = segments_in_window(fast_s, self.sample_rate_hz, self.nfft)
        self._vstep_fast = self.analyser.velocity_resolution_m_s(
            self._n_fast * self.hop / self.sample_rate_hz)
        self._thr_fast = table.z_threshold(fast_s) + (thr - thr_table)
        # The moving wall's acquisition (_acquire): speeds either way, none near zero
        # (the plain search's), over the short window.
        step = ACQUIRE_STEP_OF_RESOLUTION * self._vstep_fast
        half = step * np.arange(1, int(config.acquire_moving_m_s / step + 1e-9) + 1)
        self._acquire_speeds = np.concatenate([-half[::-1], half]) if half.size else None
        # What the coarse search is given: speed 0 (the unmoved look) and the positive
        # ones (their negatives come with them).
        self._acquire_rates = np.concatenate([[0.0], half])
        if self._acquire_speeds is not None:
            self._thr_acquire = self._gate_threshold(
                self._thr_fast, self.analyser.n_cells, self._acquire_speeds.size) + ACQUIRE_MARGIN_Z
        # The floor's long window: the measured and reference spectra over it, its
        # threshold, the heights told over it, and its last z (t_s, z).
        long_s = config.floor_window_s
        self._n_floor_long = segments_in_window(long_s, self.sample_rate_hz, self.nfft) \
            if long_s > config.window_s else 0
        if self._n_floor_long:
            self._meas_long = _Window(self._n_floor_long, width, running=True)
            self._ref_long = _Window(self._n_floor_long, width, running=True)
            # Its threshold for each length it grows through (segments: z threshold).
            self._thr_floor_long = {}
            self._thr_offset = thr - thr_table
            self._n_floor_long_min = min(self._n_floor_long, segments_in_window(
                FLOOR_LONG_MIN_WINDOWS * config.window_s, self.sample_rate_hz, self.nfft))
        self._long_heights: deque = deque()
        self._long_z = (None, None, None)
        self._rate_hint_m_s: float | None = None
        # The ring's rows of the newest n segments, oldest first, for each ring position.
        self._orders: dict[tuple[int, int], list[int]] = {}

    def set_rate_hint(self, rate_m_s: float | None) -> None:
        """The rate of change of the distance to expect (m/s), or None.

        A companion knows its vehicle's own velocity: for a still wall the distance
        changes at minus that velocity along the sensor's axis. With a hint, the gate is
        also searched around that speed (the vehicle may accelerate faster than the
        track follows), and without a track the search for a wall is made in the
        spectrum moved at that speed instead of the plain one, so that a wall the
        vehicle is flying toward is found while it flies.
        """
        self._rate_hint_m_s = None if rate_m_s is None or not math.isfinite(rate_m_s) \
            else float(rate_m_s)

    def set_temperature_c(self, temperature_c: float) -> None:
        """Air temperature from now on (for the speed of sound), °C; keeps the window
        and the track (a wall's delay is the same, only its distance changes)."""
        n_cells = self.analyser.n_cells
        self.analyser.set_speed_of_sound(speed_of_sound_m_s(temperature_c))
        if self.analyser.n_cells != n_cells:
            # The searched cells moved (the range is set in metres): what was kept per
            # cell is for the old ones (a comb table crashed on its next update).
            self._gain = self._comb = self._comb_t = None
            self._gain_cache = self._prior_cache = (None, None)

    def set_height(self, height_m: float | None, std_m: float | None = None,
                   rate_m_s: float | None = None) -> None:
        """The microphone's height above the floor as the vehicle knows it, or None.

        Parameters
        ----------
        height_m : float or None
            Height of the microphone above the floor, m (None: unknown).
        std_m : float, optional
            Its 1-sigma uncertainty, m (default ``floor_height_std_m``).
        rate_m_s : float, optional
            Its rate of change (climbing positive), m/s (default 0).

        The floor reflects the propeller noise exactly as a wall does. With a height
        the floor's reflection is looked for where that height puts it, tracked on its
        own (``Estimate.floor_m``) and never reported as a wall; a wall at the floor's
        apparent distance gives no distance ("wall and floor at the same apparent
        distance"). Without a height nothing tells the floor from a wall.
        """
        if height_m is None or not math.isfinite(height_m) or height_m <= 0.0:
            self._height = None
            return
        std = self.config.floor_height_std_m if std_m is None or not math.isfinite(std_m) \
            else max(float(std_m), 1e-3)
        rate = 0.0 if rate_m_s is None or not math.isfinite(rate_m_s) else float(rate_m_s)
        self._height = (float(height_m), std, rate)

    def _apparent_of_height(self, height_m: float) -> float:
        """The wall distance whose reflection has the floor's delay at this height, m."""
        geo = self.analyser.geometry
        return distance_from_path_difference_m(floor_path_difference_m(height_m, *geo), *geo)

    def _height_of_apparent(self, distance_m: float) -> float:
        geo = self.analyser.geometry
        return height_from_floor_path_m(path_difference_m(distance_m, *geo), *geo)

    def _calibration_floor_cells(self):
        """The cells ``(lo, hi)`` of the calibration's floor (no wall is looked for
        there), or None."""
        d = self._calibration_floor_m
        return None if d is None else self._cells(d, CALIBRATION_FLOOR_HALF_M)

    def _nothing(self, t_s: float, reason: str, z: float | None = None) -> Estimate:
        """An update without a measurement: both tracks coast."""
        self.tracker.update(t_s, None, None, self.lag_s)
        self.floor_tracker.update(t_s, None, None, self.lag_s)
        for tr in self.other_trackers:
            tr.update(t_s, None, None, self.lag_s)
        return Estimate(t_s, None, 0, reason=reason, z=z)

    def _reference(self, duty: float) -> np.ndarray:
        key, val = self._ref_cache
        if key != duty:
            val = 10.0 ** (self.table.reference_db_at(duty)[self._lo:self._hi] / 10.0)
            self._ref_cache = (duty, val)
        return val

    def _table_lines(self) -> np.ndarray:
        """Expected line bins over the window's throttle range (band bins)."""
        lo, hi = min(self._duty_ring), max(self._duty_ring)
        key = (round(lo, 4), round(hi, 4))
        if self._mask_cache[0] != key:
            mask = self.table.tonal_mask_at(lo)
            if key[1] != key[0]:
                mask = mask | self.table.tonal_mask_at(hi)
            self._mask_cache = (key, mask[self._band])
        return self._mask_cache[1]

    @property
    def window_full(self) -> bool:
        """The averaging window holds a whole window of segments."""
        return self._meas.full

    def spectra(self):
        """Current ``(measured_db, reference_db, valid)`` on the band bins (for plots).

        Do not modify the arrays: the reference and the mask are kept while the
        window's throttles do not change.
        """
        meas_db = power_db(self._meas.sum())
        version, ref_db = self._ref_db_cache
        if version != self._ref.version or ref_db is None:
            # The same reference rows (a steady throttle): the same sum and dB.
            ref_db = power_db(self._ref.sum())
            self._ref_db_cache = (self._ref.version, ref_db)
        sl = self._band_in
        return meas_db[sl], ref_db[sl], self._valid_bins(meas_db)

    def _valid_bins(self, meas_db: np.ndarray) -> np.ndarray:
        """The band's bins not masked as tonal lines (all of them without the mask),
        for the measured spectrum ``meas_db`` (dB over the kept bins)."""
        if not self.config.mask_tonal_lines:
            return self.analyser.all_valid
        return ~(tonal_mask(meas_db, self.config.tonal_prominence_db)[self._band_in]
                 | self._table_lines())

    def _segment(self, t_s, seg, duty) -> Estimate:
        reason = segment_problem(seg) or _duty_reason(duty, self.table, self.config.duty_tolerance)
        if reason is None:
            # Only the bins the window keeps; a segment that is not used (bad audio,
            # no throttle) needs no spectrum at all.
            self._meas.push(self.psd.into(seg, self._lo, self._hi, self._psd_row))
        return self._pushed(t_s, reason, duty)

    def _update(self, t_s, psd, duty) -> Estimate:
        reason = _nan_reason(psd, duty, self.table, self.config.duty_tolerance)
        if reason is None:
            self._meas.push(psd[self._lo:self._hi])
        return self._pushed(t_s, reason, duty)

    def _pushed(self, t_s, reason, duty) -> Estimate:
        """The update after the segment's spectrum went into the window (``reason``
        None) or did not (then nothing was pushed yet)."""
        self._duty_told.append(float(duty))
        # The hint this segment came with, in its slot of the ratio ring (NaN: none, or
        # no ratio row).
        self._hint_ring[self._ratio.i] = np.nan if reason is not None \
            or self._rate_hint_m_s is None else self._rate_hint_m_s
        self._climb_ring[self._ratio.i] = np.nan if reason is not None \
            or self._height is None else self._height[2]
        if reason is None:
            meas = self._meas.rows[self._meas.i - 1]
            ref = self._reference(duty)
            # The reference only changes with the throttle: an unchanged slot is kept.
            self._ref.push(ref, key=duty)
            ratio = np.divide(meas[self._band_in], ref[self._band_in], out=self._ratio_row)
            self._ratio.push(ratio)
            if self._n_floor_long:
                # Only while a height is given: without one the floor is never tracked
                # and the long window never used (two row copies per segment saved).
                self._meas_long.push(meas if self._height is not None else None)
                self._ref_long.push(ref if self._height is not None else None, key=duty)
            self._duty_ring[self._duty_i] = duty
            # np.mean's pairwise sum, without its wrapper.
            self._level_ring[self._duty_i] = 10.0 * math.log10(
                max(float(np.add.reduce(ratio)) / ratio.size, 1e-30))
            self._duty_i = (self._duty_i + 1) % self.n_segments
        else:
            self._meas.push(None)
            self._ref.push(None)
            self._ratio.push(None)
            if self._n_floor_long:
                self._meas_long.push(None)
                self._ref_long.push(None)
        if reason is None and not self._meas.full:
            reason = "filling window"
        span = max(self._duty_ring) - min(self._duty_ring) if reason is None else 0.0
        if span > self.config.max_duty_change:
            # A sweep (spin-up, a punch-out) moves the lines faster than the throttle
            # messages and the window can follow: the reference no longer fits.
            reason = "throttle changing fast"
            # A sweep's hold ends the settle time after its last update held, however
            # little of the sweep is left in the window by then. What the throttle did
            # outside the table and while the window filled counts.
            told = [d for d in self._duty_told if d == d]
            self._in_sweep |= bool(told) and max(told) - min(told) >= SWEEP_DUTY_SPAN
            if self._in_sweep:
                self._duty_settle_t = t_s + THROTTLE_SETTLE_S
        elif reason is None and t_s < self._duty_settle_t:
            reason = "throttle changing fast"
        elif reason is None:
            self._in_sweep = False
        if reason is None:
            # Sound that is not the vehicle's own (wind on the microphone, a shout, a
            # loud machine nearby) starting or ending inside the window leaves a slow
            # ripple in the dB difference that looks like a very near wall; and while it
            # lasts the reference does not describe what is heard. A wall's reflection
            # moves the band's level by a dB or so at most.
            level = self._level_ring
            if float(level.max()) - float(level.min()) > self.level_change_db:
                reason = "sound level changing fast"
            elif abs(float(np.add.reduce(level)) / level.size) > self.config.max_level_offset_db:
                reason = "sound level off the table"
        if reason is None and not self.searching:
            reason = NOT_SEARCHED
        if reason is not None:
            return self._nothing(t_s, reason)
        meas_db, ref_db, valid = self.spectra()
        if float(meas_db.max()) - float(meas_db.min()) < 1e-9 or not (
                valid is self.analyser.all_valid or valid.any()):
            return self._nothing(t_s, "silent audio")
        v = self.tracker.velocity_m_s
        # A still wall: its gate in the plain spectrum now and then (PLAIN_SEARCH_EVERY),
        # which costs a tenth of the motion search, after a miss too (the wide motion
        # search in between looks for a wall that changed speed). The plain spectrum's
        # peak stands higher than the motion search's (the average of the segments' dB
        # is noisier than the dB of their average): skipping it after one miss left the
        # wall to the motion search alone, whose peak missed the gate's threshold again
        # and again (a four-rotor vehicle's wall at -18 dB lost for 0.2 s at a time).
        plain = self.still_only or (
            v is not None and abs(v) < SLOW_WALL_M_S
            and self._n_gated % PLAIN_SEARCH_EVERY == PLAIN_SEARCH_EVERY - 1)
        full = (not self.tracker.confirmed or plain
                or self._n_gated % FULL_SEARCH_EVERY == FULL_SEARCH_EVERY - 1)
        # A hinted search replaces the plain spectrum (see _decide): do not compute it,
        # unless the floor is looked for where the height puts it (in the plain one).
        an = self.analyser
        candidates = self._comb_candidates(duty)
        # The cells beyond the searched ones only for the comb test (none without the
        # table's comb delays).
        z, trend = an.analyse(
            meas_db - ref_db, valid, return_trend=True,
            spectrum=(full and not self._hinted_search()) or self._floor_prior_search(),
            extended=candidates is not None)
        if z is not None:
            self._strong_share = an.strong_ripple_share(z, valid)
            self._strong_share_t = t_s
        elif t_s - self._strong_share_t > (FULL_SEARCH_EVERY + 0.5) * self.hop / self.sample_rate_hz:
            # Only the last few updates' plain spectrum tells the strong reflectors.
            self._strong_share = 0.0
        if z is not None and candidates is not None:
            # The rotor lines' comb (comb.py) where the table says it can sit, found in
            # each plain spectrum and kept while only the gate is searched.
            lobe = 2 * self.config.zero_pad
            echo_of = self._floor_image_cells()
            if self._comb_t is None:
                self._comb_t = np.full(an.n_cells, -np.inf)
            # A comb found in the last COMB_MEMORY_S keeps being one while its second
            # tooth stays above the average's floor: one update's tooth dips below the
            # single update's floor now and then, and before the average is ready (one
            # window after the window filled) nothing else would hold the comb -- a
            # four-rotor vehicle's comb then read as a wall at 0.28 m for 0.3 s.
            recent = t_s - self._comb_t <= COMB_MEMORY_S
            min_ratio = np.where(recent, MIN_RATIO_AVERAGE, MIN_RATIO_SINGLE) \
                if recent.any() else MIN_RATIO_SINGLE
            self._comb = comb_cells(z, an.j_min, an.n_cells, an.harmonic_limit, lobe,
                                    self._known_cells, candidates=candidates, echo_of=echo_of,
                                    min_ratio=min_ratio)
            avg = self._comb_memory.update(t_s, z)
            if avg is not None:
                held = comb_cells(avg[0], an.j_min, an.n_cells, an.harmonic_limit, lobe,
                                  self._known_cells, avg[1], candidates=candidates,
                                  min_ratio=MIN_RATIO_AVERAGE, max_ratio=MAX_RATIO_AVERAGE,
                                  echo_of=echo_of)
                if held is not None:
                    self._comb = held if self._comb is None else self._comb | held
            if self._comb is not None:
                self._comb_t[self._comb] = t_s
        if z is not None:
            z = z[:an.n_cells]
        gain = self._cell_gain(duty)
        if self._comb is not None:
            gain = np.where(self._comb, 1e-6, 1.0 if gain is None else gain)
        self._gain = gain
        if z is not None and self._gain is not None:
            z = z * self._gain
        return self._decide(t_s, z, trend, valid, plain)

    def _floor_image_cells(self):
        """For the comb test: ``f(k)``, the cells (indices into the extended ``z``) of
        the double reflection in the tracked floor of a reflector at cell ``k``, or None
        without a floor track. (Not from a given height alone: its spread, 10 cm by
        default, would excuse every comb whose second tooth falls within it.)"""
        if not self.floor_tracker.confirmed:
            return None
        floor_m = self.floor_tracker.position_m
        an = self.analyser

        def cells(k: int):
            d_m = float(an.distance_of_delay((an.j_min + k) * an.dq_s))
            return self._cells(self._double_image_m(d_m, floor_m), IMAGE_TOLERANCE_M,
                               searched_only=False)
        return cells

    def _cell_gain(self, duty: float):
        """Per-cell factor on ``z`` of the clutter map at this throttle (None: 1)."""
        if self._clutter is None:
            return None
        key = round(float(duty), 3)
        if key != self._gain_cache[0]:
            gain = np.ones(self.analyser.n_cells)
            delays_s = self._cell_delays_s(key)
            for r, factor in self._clutter:
                # A still-only (long) window integrates the vehicle's own residue there
                # as coherently as a wall's ripple, beyond what calibration's few long
                # windows show: it searches nothing in the clutter (any range of it),
                # which stays the configured window's.
                # (A tiny factor, not 0: the peak refinement divides by it.)
                inside = 1e-6 if self.still_only else factor
                if inside < 1.0:
                    hit = self._cells_in([r], delays_s)
                    gain[hit] = np.minimum(gain[hit], inside)
            self._gain_cache = (key, gain if (gain < 1.0).any() else None)
        return self._gain_cache[1]

    def _cell_delays_s(self, duty: float) -> np.ndarray:
        """Each searched cell's delay moved to the table's first row's rpm, s, shape
        (n_cells,): the axis of the table's delay ranges (they scale with 1 / rpm)."""
        an = self.analyser
        return (an.j_min + np.arange(an.n_cells)) * an.dq_s * self.table.relative_rpm(duty)

    @staticmethod
    def _cells_in(ranges, delays_s: np.ndarray) -> np.ndarray:
        """Searched cells (bool, shape (n_cells,)) whose ``delays_s``
        (:meth:`_cell_delays_s`) lie inside the delay ranges ``ranges``."""
        hit = np.zeros(delays_s.size, dtype=bool)
        for lo, hi in ranges:
            hit |= (delays_s >= lo) & (delays_s <= hi)
        return hit

    def _comb_candidates(self, duty: float):
        """The cells where this vehicle's rotor-line comb can sit at ``duty`` (the
        table's, see ``calibrate.line_comb_delays_s``), or None (no comb test)."""
        if self._comb_prior is None:
            return None
        key = round(float(duty), 3)
        if key != self._prior_cache[0]:
            self._prior_cache = (key, self._cells_in(self._comb_prior, self._cell_delays_s(key)))
        return self._prior_cache[1]

    def _floor_prior_search(self) -> bool:
        """The floor is looked for in the plain spectrum: around the given height (no
        floor track yet), or in its gate while it is still."""
        return self._height is not None and (not self.floor_tracker.confirmed
                                             or self._floor_still())

    def _floor_still(self) -> bool:
        """The height does not change (the apparent distance's rate is close to it)."""
        return self._height is not None and abs(self._height[2]) < SLOW_WALL_M_S

    def _hinted_search(self) -> bool:
        """No track while the vehicle moves: the whole range is searched in the spectrum
        moved at the hinted speed instead of the plain one."""
        hint = self._rate_hint_m_s
        return (hint is not None and abs(hint) > self.config.fast_wall_m_s
                and not self.tracker.confirmed and not self.still_only)

    def _detection(self, pk, threshold):
        delay_s, zp = pk
        d = self.analyser.distance_of_delay(delay_s)
        return Detection(d, self.analyser.std_of(d, zp), zp, threshold)

    def _moving_z(self, trend, valid, speeds_m_s, d_m: float, n_segments: int, lo: int,
                  hi: int, unmasked: bool = False, coarse: bool = False,
                  bend: bool = False, floor_slope: float | None = None) -> np.ndarray:
        """``z`` (V, hi - lo) over cells ``lo:hi`` with the newest ``n_segments`` segments
        lined up for walls moving at ``speeds_m_s``; ``unmasked``: normalised by the
        noise without the strong reflectors' ripples (:meth:`_unmasked`); ``coarse``:
        every other cell of the range (``RippleAnalyser.analyse_moving``), unscaled by
        the clutter gain; ``bend``: each speed bent as the rate hint changed over the
        window (:meth:`_hint_bend_m`), a still wall's path while the vehicle accelerates;
        ``floor_slope``: bent instead as the height's rate changed (:meth:`_climb_bend_m`),
        the floor's apparent distance moving ``floor_slope`` m per m of height."""
        order = self._order(n_segments)
        per_m = 1.0 / float(distance_per_path_m(d_m, *self.analyser.geometry))
        bend_m = None
        if floor_slope is not None and not coarse:
            bend_m = self._climb_bend_m(order)
            bend_m = None if bend_m is None else floor_slope * bend_m
        elif bend and not coarse:
            bend_m = self._hint_bend_m(order)
        z = self.analyser.analyse_moving(self._ratio.rows, self._ages_s[-n_segments:],
                                         trend, valid, np.asarray(speeds_m_s) * per_m, lo,
                                         hi, order=order, coarse=coarse,
                                         path_offsets_m=None if bend_m is None
                                         else bend_m * per_m)
        if unmasked:
            z = self._unmasked(z)
        return z if self._gain is None or coarse else z * self._gain[lo:hi]

    def _order(self, n_segments: int) -> list:
        """The slots of the newest ``n_segments`` segments in the ratio ring, oldest
        first."""
        key = (n_segments, self._ratio.i)
        order = self._orders.get(key)
        if order is None:
            n = self.n_segments
            order = self._orders[key] = [(j + self._ratio.i) % n for j in range(n - n_segments, n)]
        return order

    def _hint_bend_m(self, order) -> np.ndarray | None:
        """How far a still wall's distance, at each segment of ``order`` (oldest
        first), was from where a constant speed puts it, told by the rate hints those
        segments came with: ``d(-a) = d_now - v a + bend``, m, shape (K,); None when a
        segment came without a hint or the hints bend the path by under
        :data:`MIN_BEND_M` (a steady vehicle: nothing to line up).

        The hint is the vehicle's own velocity, whose error (PX4's EKF: 0.1-0.4 m/s)
        drifts slowly; its changes over a window are the vehicle's acceleration, and
        the speeds searched around the track's (or the hint's) take up the rest. Over
        the short window a vehicle swinging at 1.5 m/s^2 moves its wall's path by
        ~1 cm from a straight line, a third of a wavelength at 10 kHz: its ripple,
        lined up at a constant speed, smeared out of detection."""
        return self._bend_m(self._hint_ring, self._rate_hint_m_s, order)

    def _climb_bend_m(self, order) -> np.ndarray | None:
        """As :meth:`_hint_bend_m`, for the floor: how far the height, at each segment
        of ``order``, was from where its rate now puts it, told by the heights' rates
        those segments came with, m of height, shape (K,); None without them or under
        :data:`MIN_BEND_M`.

        A hover's height wanders: 2 cm at 0.3 Hz turns its rate around within a
        window, and a floor lined up at one speed smeared out of detection. The
        height's rate (``LOCAL_POSITION_NED.vz``) is the EKF's: ArduCopter's is good to
        1 mm/s in a hover, PX4 SIH's (GPS altitude) 9 cm/s off
        (:meth:`_rate_trusted`)."""
        return self._bend_m(self._climb_ring, None if self._height is None
                            else self._height[2], order)

    def _bend_m(self, ring: np.ndarray, now: float | None, order) -> np.ndarray | None:
        """The bend of a path whose rate ``ring`` held at each segment of ``order`` and
        ``now`` holds at the update, from a constant rate (:meth:`_hint_bend_m`)."""
        h = ring[np.asarray(order)]
        if now is None or not np.isfinite(h).all():
            return None
        # The rate's excess over its value now, integrated from each segment to now
        # (trapezoids between the segment centres; the rate is the one now at the end).
        # Written out, not scipy.integrate.cumulative_trapezoid: importing that costs
        # 0.5 s of CPU here, which would fall on the first update that bends, mid-flight.
        ages = self._ages_s[-len(h):]
        x = np.append(h - now, 0.0)
        t = np.append(-ages, 0.0)
        steps = 0.5 * (x[1:] + x[:-1]) * np.diff(t)
        bend = -np.cumsum(steps[::-1])[::-1]          # minus the integral from j to now
        if float(np.max(np.abs(bend))) < MIN_BEND_M:
            return None
        return bend

    def _unmasked(self, z: np.ndarray) -> np.ndarray:
        """``z`` normalised by the noise alone, without the strong reflectors' ripples
        of the last plain spectrum (RippleAnalyser.strong_ripple_share; the moved
        spectra hold them as coherently). Used in the floor's search only, where the
        height says what is looked for: a strong wall near the microphone otherwise
        hides the floor (0.1 m ahead: no floor in any update of a 1 m hover). The
        wall's searches take out the tracked floor's share only
        (:meth:`_without_floor_ripple`): a strong wall's own harmonics, scaled up with
        it, would read there as walls."""
        return z if self._strong_share <= 0.0 else z / (1.0 - self._strong_share)

    def _measure_floor_share(self, z_plain, valid) -> None:
        """The tracked floor's share of the dB difference's variance, from its peak in
        this update's plain spectrum (kept through updates that search the gate only;
        0 without a floor track or a strong floor peak, and while the floor moved within
        the window: its ripple is then no clean cosine, and what a climb's end leaves at
        the nearest delays, scaled up, read as a wall 4-5 cm ahead)."""
        tr = self.floor_tracker
        moving = (any(abs(r) >= SLOW_WALL_M_S for _, r in self._rates) if self._height
                  is not None else tr.confirmed and abs(tr.velocity_m_s) >= SLOW_WALL_M_S)
        own = self._floor_own_cells
        if own is None or not tr.confirmed or moving:
            self._floor_share = 0.0
        elif z_plain is not None:
            # The track's own cells: while the floor is not sure the cells kept from the
            # wall are the height's whole range, and a wall there (0.1 m ahead, a floor
            # 0.3 m below told 8 cm low) counted as the floor's share, scaled every z
            # up, and made phantom walls at 0.3-0.5 m in 7 % of a hover's updates.
            lo, hi = max(own[0] - 1, 0), min(own[1] + 1, z_plain.size)
            self._floor_share = self.analyser.strong_ripple_share(z_plain[lo:hi], valid) \
                if hi - lo >= 3 else 0.0

    def _without_floor_ripple(self, z: np.ndarray) -> np.ndarray:
        """The wall's ``z`` normalised without the tracked floor's ripple (``z`` itself
        when there is none).

        A strong floor (0.3 m below: ``a`` ~ -13 dB) holds half the detrended dB
        difference's variance, and every wall's ``z`` came out half what the noise
        alone gives: a wall 1 m ahead, found in 97-99 % of the updates without a floor,
        was found in 9-11 % above it (bench_floor). Only the floor's own share is taken
        out (the wall's is what is looked for, and other reflectors are not known), so
        that under the null, and with no strong floor, nothing changes; the floor's
        echoes that the larger ``z`` could make visible are kept out of the new wall's
        search (:meth:`_floor_echo_cells`)."""
        if self._floor_share <= 0.0:
            return z
        return z / (1.0 - self._floor_share)

    def _floor_echo_cells(self, t_s: float, z: np.ndarray, gated) -> list:
        """Cells of the tracked floor's echoes beyond its own cells: its 2nd and 3rd
        harmonics, and every reflector's double reflection in it (wall, then floor:
        ``R_w R_f`` a few cm beyond the wall, nearly as strong as the wall): of the
        gated wall, the wall's track, and each peak of ``z`` above half the threshold
        (a wall not tracked yet). A wall that sits on another's image is not found; none
        is made up."""
        if self._floor_share <= 0.0:
            return []
        now = self.floor_tracker.position_m     # tracked and still (_floor_share > 0)
        echoes = self._harmonics_m(now, (2, 3))
        walls = self._peaks_m(z)
        if gated is not None:
            walls.append(gated.distance_m)
        gate = self.tracker.gate(t_s, self.lag_s, 0.0)
        if gate is not None:
            walls.append(gate[0] + self.tracker.velocity_m_s * self.lag_s)
        echoes += [self._double_image_m(w, now) for w in walls]
        return [c for c in (self._cells(e, IMAGE_TOLERANCE_M) for e in echoes) if c is not None]

    def _peaks_m(self, z: np.ndarray, outside=None, merge: bool = True) -> list:
        """Distances (m) of the peaks of ``z`` (n_cells,) down to the gates' lowest
        threshold (a wall too weak in this update to be found may still leave an image
        that crosses), but those in the cells ``outside`` ((lo, hi) or None); ``merge``
        as for :meth:`_tops`."""
        an = self.analyser
        return [float(an.distance_of_delay((an.j_min + k) * an.dq_s))
                for k in self._tops(z, GATE_THRESHOLD_FLOOR * self.threshold_z, merge)
                if outside is None or not outside[0] <= k < outside[1]]

    def _decide(self, t_s: float, z: np.ndarray, trend: np.ndarray, valid: np.ndarray,
                plain: bool = False) -> Estimate:
        """One update's estimate from its ``z`` (the plain spectrum's, or None when only
        the gate is searched): the tracked wall's gate first, then the floor and what
        it hides, then the rest of the range for a new wall, then the tracks."""
        an = self.analyser
        thr = self.threshold_z
        z_plain = z
        hinted = self._hinted_search()
        if hinted:
            # No track while the vehicle moves: look for the wall in the spectrum moved
            # at the vehicle's own speed, over the short window (it may accelerate).
            z = self._moving_z(trend, valid, [self._rate_hint_m_s], HINT_NOMINAL_M,
                               self._n_fast, 0, an.n_cells, bend=True)[0]
            thr = self._thr_fast
        gate = self.tracker.gate(t_s, self.lag_s, an.std_of(1.0, thr))
        gated = velocity = lo = hi = None
        if gate is not None:
            gated, velocity, lo, hi = self._search_gate(gate, z, trend, valid, thr, plain)
        # The floor: its own search and track. Its cells are no wall's: a wall tracked
        # into them gives no distance, and no wall is found there.
        floor, excl = self._floor(t_s, z_plain, trend, valid,
                                  None if lo is None or hi <= lo else (lo, hi),
                                  None if gated is None else gated.distance_m)
        gated, same, floor_cells = self._off_the_floor(t_s, gated, z_plain, excl)
        if self._smear_cells is not None:
            floor_cells = floor_cells + [self._smear_cells]
        self._known_cells = floor_cells
        self._measure_floor_share(z_plain, valid)
        zeroed = []
        if z is not None and (floor_cells or self._floor_share > 0.0):
            z = self._without_floor_ripple(z)
            if z is z_plain:
                z = z.copy()
            zeroed = floor_cells + self._floor_echo_cells(t_s, z, gated)
            for c_lo, c_hi in zeroed:
                z[c_lo:c_hi] = 0.0
        best = an.peak(z, gain=self._gain) if z is not None else (0.0, 0.0)
        other = None
        if best[1] >= thr:
            det = self._detection(best, thr)
            if hinted:
                # Found in the spectrum moved at the hinted speed: that peak is the wall
                # now; back to the measurement model z = d - v * lag, as the gate's and
                # the acquisition's are (a track started at the peak itself was a lag's
                # travel ahead of its wall, 9 cm at 0.37 m/s, and its gate missed it).
                det = Detection(det.distance_m - self._rate_hint_m_s * self.lag_s,
                                det.std_m, det.z, det.threshold_z)
            if gated is None or abs(det.distance_m - gated.distance_m) > 1e-9:
                if lo is None or not (lo <= an.cell_of_distance(det.distance_m) < hi):
                    other = det
        moving = None
        if gate is None and z is not None and best[1] < thr:
            moving = self._acquire(trend, valid, zeroed, z_plain,
                                   self._rate_hint_m_s if hinted else 0.0)
            if hinted and other is None:
                # Near the speed the vehicle's own velocity gives: confirmed as the
                # hinted search's detections are (marginal ones too, over the longer
                # window), not as a wall moving at a speed nothing told of (strong
                # ones only): on PX4 SIH that found a wall approached 0.1 m/s faster
                # than the hint said 0.4 s sooner, 14 cm farther from it.
                other, moving = moving, None
        self._gate_misses = self._gate_misses + 1 if gate is not None and gated is None else 0
        # A still wall's gate searched in the plain spectrum (no speed measured, see
        # _pushed) keeps the speed the motion searches measure; a still-only window
        # has no motion search, and its distances alone give the speed.
        tracked = self.tracker.update(t_s, gated, other, self.lag_s, velocity_m_s=velocity,
                                      velocity_std_m_s=self.velocity_step_m_s / 4.0,
                                      moving=moving, hold_velocity=plain and not self.still_only)
        fl = {} if floor is None else dict(floor_m=floor[0], floor_std_m=floor[1],
                                           floor_quality=floor[2])
        busy = floor_cells + ([(lo, hi)] if lo is not None else [])
        fl["others_m"] = self._others(t_s, z_plain, thr, busy)
        span = self._smear_span_m
        near_m = 2 * IMAGE_TOLERANCE_M
        if tracked is not None and span is not None \
                and span[0] - near_m <= gated.distance_m <= span[1] + near_m:
            # The floor's apparent distance swept the wall's cells within the window (a
            # climb or a descent): for part of the window they held the floor's ripple,
            # and the peak there is the wall and the floor together. No distance, but
            # the track goes on as measured (dropping the measurement instead let the
            # floor take the track over). In a take-off past a wall 0.10 m ahead the
            # track stayed with the floor's ripple and read it as the wall from 0.27 m
            # up to 0.62 m (test_floor.py's climb past a near wall).
            tracked, same = None, True
        if tracked is None:
            reason = "wall and floor at the same apparent distance" if same \
                else "no wall detected"
            return Estimate(t_s, None, 0, reason=reason, z=best[1], **fl)
        # The track's job is gating, confirmation and the wall's speed; the distance
        # itself is this update's own peak moved to the update time with that speed
        # (the filtered position lags a moving wall and is no better for a still one).
        # A still-only window measures no speed: the track's, from its positions alone,
        # is too noisy to move a long window's peak by (its lag is most of a second).
        d = gated.distance_m if self.still_only \
            else gated.distance_m + self.lag_s * self.tracker.velocity_m_s
        std = tracked[1]
        return Estimate(t_s, d, quality_from_margin(gated.z, gated.threshold_z), std_m=std,
                        z=gated.z, measured_m=gated.distance_m,
                        velocity_m_s=self.tracker.velocity_m_s, **fl)

    def _acquire(self, trend, valid, zeroed: list, z_plain: np.ndarray,
                 centre_m_s: float = 0.0) -> Detection | None:
        """A wall moving too fast for the plain spectrum, with no wall tracked: the
        whole range in the spectra moved at ``centre_m_s + _acquire_speeds`` over the
        short window (the cells ``zeroed`` in the plain one left out), or None. Its
        distance is given at the measurement model's time, as the gate's
        (:meth:`_search_gate`); the track it starts measures the speed.

        ``centre_m_s`` is the hinted speed when the hinted search (at that speed alone)
        found nothing: an odometry's velocity may be off by tenths of a m/s for seconds
        (PX4 SIH's EKF: 0.1-0.4 m/s), and a wall approached that much faster than the
        hint said was not found again for a second.

        A still reflector strong enough (the floor, a wall at the floor's apparent
        distance, which is not guessed at, another rotor's image of a weak wall) stands
        out in the moved spectra too, smeared around its place: what ``z_plain``, or the
        same short window unmoved, shows at least as strongly within ``ACQUIRE_STILL_M``
        is still, and no moving wall. Its detections go to the tracker apart
        (``moving``), which confirms only strong ones."""
        offsets = self._acquire_speeds
        if offsets is None or self.still_only:
            return None
        an = self.analyser
        thr = self._thr_acquire
        centred = centre_m_s != 0.0
        speeds = centre_m_s + offsets
        # A first look at every other cell (half the FFT), then the best one's cells
        # at full resolution. Not normalised without the floor's ripple (as the gate's
        # search is): moved at these speeds the still floor's ripple is mostly gone from
        # the variance already, and taking its plain share out again lifted the noise
        # above the threshold (floor 0.4 m below, wall 0.6 m ahead: false walls at
        # 0.01-0.9 m, z 22-27 against 21.4).
        # Speed 0 first among the rates: rows -v..., -0, +0, +v... (V = 6 each way);
        # around a hinted speed, the rates 0, then ``speeds``: rows of their negatives,
        # then of 0 and ``speeds`` (V = 7).
        rates = np.concatenate([[0.0], speeds]) if centred else self._acquire_rates
        # The rows of speed 0 and of ``speeds``, in order.
        if centred:
            still_row, rows = rates.size, np.arange(rates.size + 1, 2 * rates.size)
        else:
            v_half = offsets.size // 2
            still_row = v_half
            rows = np.delete(np.arange(2 * rates.size), (v_half, v_half + 1))
        zc = self._moving_z(trend, valid, rates, HINT_NOMINAL_M, self._n_fast,
                            0, an.n_cells, coarse=True)
        c0 = an.coarse_first_cell
        if self._gain is not None:
            zc = zc * self._gain[c0::2][:zc.shape[1]]
        for c_lo, c_hi in zeroed:
            zc[:, an.coarse_columns(c_lo, c_hi)] = 0.0
        still, moved = zc[still_row], zc[rows]
        i, c = divmod(int(np.argmax(moved)), moved.shape[1])
        if moved[i, c] < COARSE_SHARE * thr:
            return None
        k = c0 + 2 * c
        lo, hi = max(k - 2, 0), min(k + 3, an.n_cells)
        zf = an.coarse_refine(int(rows[i]), lo, hi)
        if self._gain is not None:
            zf = zf * self._gain[lo:hi]
        for c_lo, c_hi in zeroed:
            zf[max(c_lo - lo, 0):max(c_hi - lo, 0)] = 0.0
        pk = an.peak(zf, gain=self._gain, offset=lo)
        if pk is None or pk[1] < thr:
            return None
        det = self._detection((pk[0] + lo * an.dq_s, pk[1]), thr)
        near = self._cells(det.distance_m, ACQUIRE_STILL_M)
        if near is not None:
            around = still[an.coarse_columns(*near)]
            plain = 0.0 if z_plain is None else float(z_plain[near[0]:near[1]].max())
            if plain >= det.z or (around.size and float(around.max()) >= det.z):
                return None
        return Detection(det.distance_m - float(speeds[i]) * self.lag_s, det.std_m, det.z,
                         det.threshold_z)

    def _search_gate(self, gate: tuple[float, float], z, trend, valid, thr: float,
                     plain: bool):
        """Search the tracked wall's ``gate`` ``(centre_m, half_m)``.

        Inside a track the gate is searched in motion-compensated spectra for a few
        wall speeds around the tracked one: this keeps a moving wall's ripple coherent,
        measures the wall at the update time, and measures its speed. A fast wall also
        accelerates: over a long window its path is no longer straight, so fast walls
        are followed over the shorter moving window. With ``plain`` the gate is searched
        in the plain spectrum ``z`` instead (no speed is measured).

        Returns
        -------
        (Detection or None, float or None, int, int)
            The wall found in the gate (its distance at the measurement model's time),
            its speed (m/s, None with ``plain``), and the gate's cells ``lo:hi``.
        """
        an = self.analyser
        centre, half = gate
        v = self.tracker.velocity_m_s
        hint = self._rate_hint_m_s
        # The vehicle accelerates: its own velocity (the hint) has left the track's
        # speed behind. Over the whole window the wall's path is then no straight line,
        # and its ripple stays where the wall stood: on PX4 SIH a wall approached at
        # 0.3 m/s read 0.57 m while it came from 0.55 to 0.48 m, then was lost for a
        # second. So the gate is searched over the short window, as a fast wall's is,
        # until the track has taken up the new speed.
        accelerating = (hint is not None and not plain
                        and abs(hint - v) > self.config.fast_wall_m_s)
        fast = (abs(v) > self.config.fast_wall_m_s or accelerating) \
            and self._n_fast < self.n_segments
        self._n_gated += 1
        n_seg = self._n_fast if fast else self.n_segments
        step = SPEED_STEP_OF_RESOLUTION * (self._vstep_fast if fast else self.velocity_step_m_s)
        # After a miss the wall may have changed speed: search wider.
        n_speeds = N_SPEEDS_WIDE if self._gate_misses else N_SPEEDS_FAST if fast else N_SPEEDS
        speeds = v + step * np.arange(-(n_speeds // 2), n_speeds // 2 + 1, dtype=float)
        if hint is not None and not plain and abs(hint - v) > step * (n_speeds // 2):
            speeds = np.concatenate([speeds, hint + step * np.arange(-1, 2, dtype=float)])
        if plain:
            speeds = np.zeros(1)     # the plain spectrum: no motion compensation
        now = centre + v * self.lag_s
        lo = max(0, int(math.floor(an.cell_of_distance(now - half))))
        hi = min(an.n_cells, int(math.ceil(an.cell_of_distance(now + half))) + 1)
        if hi <= lo:
            return None, None, lo, hi
        zv = z[None, lo:hi] if plain else self._moving_z(trend, valid, speeds, now, n_seg, lo, hi,
                                                         bend=True)
        if self._floor_share > 0.0:
            zv = self._without_floor_ripple(zv)
            # The wall's double reflection in the floor lies a few cm beyond it, inside
            # a wide gate, and as strong as the wall: the track must not move onto it.
            image_m = self._double_image_m(now, self.floor_tracker.position_m)
            img = self._cells(image_m, IMAGE_TOLERANCE_M)
            if img is not None and not img[0] <= an.cell_of_distance(now) < img[1]:
                zv = self._zeroed_around(zv, lo, hi, image_m)
        # The same false-alarm rate over fewer cells and more speed hypotheses.
        # A still-only (long) window keeps ``thr`` in its wall's gate: it integrates the
        # vehicle's own residue (the rotor lines' comb between rows) nearly as coherently
        # as a wall's ripple, and the lower gate threshold let that residue, once it had
        # crossed ``thr`` a few times, be followed as a wall (1.5 s window, no wall: 2-4 %
        # of updates at 0.33 m in the default simulated vehicle). The floor's search,
        # placed by the given height and not by what was heard, keeps its own.
        thr_gate = thr if self.still_only else self._wall_gate_threshold(
            self._thr_fast if fast else thr, hi - lo, len(speeds))
        peaks = an.peaks_in(zv, lo, self._gain)
        heights = [p[1] for p in peaks]
        # The first of the highest, as np.argmax (Python floats from here on: the same
        # operations without a numpy call each).
        i = max(range(len(heights)), key=heights.__getitem__)
        if heights[i] < thr_gate:
            return None, None, lo, hi
        sp = speeds.tolist()
        dv = 0.0
        if 0 < i < len(sp) - 1 and math.isclose(sp[i + 1] - sp[i], step) \
                and math.isclose(sp[i] - sp[i - 1], step):
            # The speed between hypotheses: a parabola through the log heights.
            a, b, c = (math.log(h) for h in heights[i - 1:i + 2])
            den = a - 2 * b + c
            if den < 0:
                dv = min(max(0.5 * (a - c) / den, -0.5), 0.5)
        velocity = None if plain else float(sp[i] + dv * step)
        det = self._detection(peaks[i], thr_gate)
        # Back to the measurement model z = d - v_true * lag: the compensated peak is
        # the wall now, given the speed used.
        return (Detection(det.distance_m - sp[i] * self.lag_s, det.std_m, det.z,
                          det.threshold_z), velocity, lo, hi)

    def _off_the_floor(self, t_s: float, gated, z_plain, excl):
        """Drop a gated wall that is really the floor: in the floor's cells ``excl``
        (while the floor is tracked), at the floor's double reflection (wall, then
        floor), or in the calibration floor's trace.

        Returns
        -------
        (Detection or None, bool, list of (int, int))
            The wall kept, whether it was dropped as the floor (for the reason), and
            every cell range that is the floor's (no new wall is looked for there).
        """
        an = self.analyser
        same = False
        floor_m = self.floor_tracker.position_m
        # In the floor's cells, unless plainly apart from a sure floor's own peak (the
        # cells are its gate, up to 6 cm wide after a climb's end, and a wall 7 cm from
        # the floor, lost there, left the floor track free to move onto it). A floor
        # not sure yet may itself be on the wall: then the other peak is the floor.
        apart = self._floor_sure and floor_m is not None and gated is not None \
            and abs(gated.distance_m - floor_m) > 2 * IMAGE_TOLERANCE_M
        if gated is not None and excl is not None and self.floor_tracker.confirmed \
                and excl[0] <= an.cell_of_distance(gated.distance_m) < excl[1] and not apart:
            gated, same = None, True
            self._hidden_at_m = floor_m
        # A wall hidden among the floor's cells still leaves its double reflection
        # (wall, then floor) farther out: that is no wall either.
        images = self._floor_images(t_s, z_plain, excl)
        if gated is not None and any(abs(gated.distance_m - d) <= IMAGE_TOLERANCE_M
                                     for d in images):
            gated, same = None, True
        cal = self._calibration_floor_cells()
        if gated is not None and cal is not None \
                and cal[0] <= an.cell_of_distance(gated.distance_m) < cal[1]:
            gated = None             # a track drawn into the calibration floor's trace
        if gated is not None and z_plain is not None and self.floor_tracker.confirmed:
            # Nor at the double image (wall, then floor) of a nearer reflector that is not
            # the floor: a track that formed there while the nearer wall was kept from
            # the search (as the floor's image with itself, before the floor was sure)
            # was held on after. Every peak nearer by more than the tolerance (not the
            # gated one itself): on the ground, the floor 5 cm off, a wall 0.10 m ahead
            # has its image 2.5 cm beyond it, and stronger (it sits on the floor's
            # harmonics): one reflector to the merged peaks.
            nearer = self._peaks_m(z_plain, excl, merge=False)
            if any(abs(gated.distance_m - self._double_image_m(w, floor_m)) <= IMAGE_TOLERANCE_M
                   for w in nearer if w < gated.distance_m - IMAGE_TOLERANCE_M):
                gated = None
        image_cells = [self._cells(d, IMAGE_TOLERANCE_M) for d in images]
        return gated, same, [c for c in (excl, cal, *image_cells) if c is not None]

    def _others(self, t_s: float, z_plain, thr: float, busy: list) -> tuple:
        """Track further reflectors (a second wall, a ceiling ...), each with its own
        confirmation: the strongest peaks of the plain spectrum outside the wall's and
        the floor's cells. Returns the distances (m, as walls) of the confirmed ones."""
        an = self.analyser
        candidates = []
        if z_plain is None:
            # Not searched in this update (a tracked wall's gate only): nothing seen,
            # nothing missed; the tracks wait for the next full search.
            return ()
        z = z_plain.copy()
        for a, b in busy:
            z[a:b] = 0.0
        for tr in self.other_trackers:
            if tr.confirmed:
                centre, half = tr.gate(t_s, self.lag_s, an.std_of(1.0, thr))
                now = centre + tr.velocity_m_s * self.lag_s
                for a, b in busy:
                    if a <= an.cell_of_distance(now) < b:
                        tr.reset()      # it became the wall or the floor
        # The local maxima above the threshold, strongest first.
        inner = z[1:-1]
        tops = np.flatnonzero((inner >= thr) & (inner >= z[:-2]) & (inner >= z[2:])) + 1
        for k in tops[np.argsort(z[tops])[::-1]][:N_OTHER_CANDIDATES].tolist():
            delta, zk = _refine(z, k, self._gain)
            candidates.append(self._detection(((an.j_min + k + delta) * an.dq_s, zk), thr))
        out = []
        for tr in self.other_trackers:
            det = None
            if tr.confirmed and candidates:
                centre, half = tr.gate(t_s, self.lag_s, an.std_of(1.0, thr))
                inside = [c for c in candidates if abs(c.distance_m - centre) <= half]
                if inside:
                    det = max(inside, key=lambda c: c.z)
                    candidates.remove(det)
                tracked = tr.update(t_s, det, None, self.lag_s)
            else:
                # A tracker without a track takes the strongest candidate left.
                if candidates:
                    det = candidates.pop(0)
                tracked = tr.update(t_s, None, det, self.lag_s)
            if tracked is not None:
                out.append(tracked[0])
        return tuple(sorted(out))

    def _floor(self, t_s: float, z_plain, trend: np.ndarray, valid: np.ndarray, wall_cells,
               wall_m: float | None = None):
        """Look for the floor and track it.

        Without a floor track it is looked for in the plain spectrum around the
        apparent distance of the given height (``floor_gate_sigmas`` of its spread),
        as the peak nearest to it; a tracked floor is searched in its gate in spectra
        moved at its own speed, as a wall is. ``wall_cells``: the cells of this update's
        wall search, which are not the floor's; ``wall_m``: the wall it found there.
        The wall's echoes (:meth:`_wall_echoes_m`) are neither the floor nor its rival.

        A new floor track is on probation for ``FLOOR_PROBATION_UPDATES``, and it is not
        sure while another reflector showed within the height's range in the last
        ``FLOOR_RIVAL_CLEAR_S``: nothing tells which of the two is the floor, unless the
        height moves (:meth:`_follows`: the floor's ripple lines up moved with it, a
        wall's still; a track that lines up still is dropped). The floor is then not
        reported, and the whole range stays out of the wall's search. With the height's
        rate told over the whole window the floor is looked for along the path those
        rates give (:meth:`_climb_bend_m`), its track steered at that rate. Once a
        track has passed, its offset from the given height is learned and the range narrows to
        ``FLOOR_SURE_STD_M``: a floor followed from take-off is known to the centimetre
        where a barometer is not.

        Returns
        -------
        floor : tuple (floor_m, std_m, quality) or None
            The floor's height below the microphone now, when this update measured it.
        cells : tuple (lo, hi) or None
            The cells that are the floor's (or may be), which are no wall's.
        """
        an = self.analyser
        tr = self.floor_tracker
        prior = self._height
        thr = self.threshold_z
        was_confirmed = tr.confirmed
        gate = tr.gate(t_s, self.lag_s, an.std_of(1.0, thr))
        prior_cells = None
        bend = None
        bends = use_rate = False
        rate_check = None
        self._floor_own_cells = None
        if wall_m is None and wall_cells is not None:
            wall_m = float(an.distance_of_delay((an.j_min + 0.5 * sum(wall_cells)) * an.dq_s))
        self._note_height(t_s, prior)
        if prior is None:
            self._apparent_seen.clear()
            self._smear_cells = self._smear_span_m = None
        if prior is not None:
            h = max(prior[0] + self._height_offset_m, 0.01)
            dh = 0.005
            slope = (self._apparent_of_height(h + dh) - self._apparent_of_height(h - dh)) \
                / (2 * dh) if h > dh else 1.0
            # The rate of the floor's apparent distance: the height's own.
            v_prior = slope * prior[2]
            std = min(prior[1], FLOOR_SURE_STD_M) if self._offset_known(t_s) else prior[1]
            centre_p = self._apparent_of_height(h)
            cell_m = an.c_m_s * an.dq_s * float(distance_per_path_m(centre_p, *an.geometry))
            half_p = slope * self.config.floor_gate_sigmas * std + 2.0 * cell_m
            prior_cells = self._cells(centre_p, half_p)
            self._note_apparent(t_s, centre_p, half_p)
            self._rates.append((t_s, v_prior))
            _drop_before(self._rates, t_s - self.config.window_s - 0.05)
            rates = [r for _, r in self._rates]
            order = self._order(self.n_segments)
            bend = self._climb_bend_m(order)
            bends = bend is not None
            # The floor is looked for along the path the height's rates give over the
            # window (bent) whenever they bend it. With the rate told for every segment
            # and borne out by the floor's own (_rate_trusted), the track is steered at
            # it and a change of rate within the window is bent through, not followed
            # by reseeding: a hover wandering by 2 cm (0.3 Hz) then had a floor in 79 %
            # of the updates against 43 %. A rate not borne out (PX4 SIH's EKF, 9 cm/s
            # off; a barometer's 8 % in a 0.4 m/s climb) leaves the track to its own
            # speed and reseeds as before: steered at it, the floor read 2-9 cm off.
            trusted = self._rate_trusted(t_s)
            # The rate told for every segment of the window, and borne out.
            climbs = self._climb_ring[np.asarray(order)]
            use_rate = bool(np.isfinite(climbs).all()) and trusted
            if not trusted:
                # A track seen to follow a height whose rate is not the floor's may
                # follow the height's error: sure no longer by that.
                self._followed = False
            if use_rate and gate is not None:
                # The floor moves at the height's rate: its track too, from its last
                # update on (its own speed lags a climb's start or stop).
                tr.steer(v_prior, FLOOR_RATE_ERROR * abs(v_prior) + self.velocity_step_m_s / 4.0)
                gate = tr.gate(t_s, self.lag_s, an.std_of(1.0, thr))
            if gate is not None and max(rates) - min(rates) > FLOOR_RATE_CHANGE_M_S \
                    and not use_rate:
                # The climb starts or stops within the window: a spectrum moved at one
                # speed no longer lines the floor up (it would put it where the old
                # speed carries it). Follow the height until the window has passed, at
                # the track's own distance from it when the change began.
                if self._reseed_offset_m is None:
                    self._reseed_offset_m = gate[0] + tr.velocity_m_s * self.lag_s - centre_p
                    self._reseed_t_s = t_s
                at = centre_p + self._reseed_offset_m
                tr.reseed(t_s, at, v_prior, FLOOR_RESEED_STD_M)
                found = self._floor_since_change(t_s, trend, valid, v_prior, wall_m)
                return found, self._floor_cells(prior_cells, self._cells(at, half_p))
            self._reseed_offset_m = None
        if gate is not None:
            centre, half = gate
            v = tr.velocity_m_s if prior is None else v_prior
            now = centre + tr.velocity_m_s * self.lag_s
            if prior is not None and self._floor_sure and self._offset_known(t_s):
                # A sure floor, its offset learned, is where the height says: its own
                # kinematics would carry a climb's speed past the end of the climb.
                now = centre_p
            cells = self._cells(now, half)
        elif prior is not None:
            now, half, v, cells = centre_p, half_p, v_prior, prior_cells
        else:
            tr.update(t_s, None, None, self.lag_s)
            return None, None
        if cells is None or (gate is None and z_plain is None):
            tr.update(t_s, None, None, self.lag_s)
            self._floor_forget_if_lost()
            return None, prior_cells
        lo, hi = cells
        long_z, long_thr = self._floor_long_z(t_s) if gate is not None else (None, None)
        thr_search = thr
        if long_z is not None:
            # A tracked floor that stays put: the long window's spectrum (its own
            # threshold). Not for finding a floor: that stays with the window's own
            # spectrum and confirmation, which a long window's slow noise peaks would
            # pass more easily.
            speeds = [0.0]
            zv = long_z[None, lo:hi]
            thr_search = long_thr
        elif (gate is None or (z_plain is not None and abs(v) < SLOW_WALL_M_S)) and not bends:
            # Still (a hover): the plain spectrum, which is computed anyway.
            speeds = [0.0]
            zv = self._unmasked(z_plain[None, lo:hi])
        elif gate is None:
            # Looked for while the height wanders: the spectrum moved at its rate and
            # bent as it changed over the window.
            speeds = [v]
            zv = self._moving_z(trend, valid, speeds, now, self.n_segments, lo, hi,
                                unmasked=True, floor_slope=slope)
        else:
            # Climbing or descending: spectra moved at a few speeds around the height's
            # own rate (or the track's, without a height), as many as its error needs
            # (a barometer's climb rate is a few per cent off).
            step = SPEED_STEP_OF_RESOLUTION * self.velocity_step_m_s
            k = 1 if prior is None else min(FLOOR_MAX_SPEED_STEPS, max(1, math.ceil(
                (FLOOR_RATE_ERROR * abs(v) + FLOOR_RATE_CHECK_M_S + 0.5 * step) / step)))
            speeds = [v + step * j for j in range(-k, k + 1)]
            zv = self._moving_z(trend, valid, speeds, now, self.n_segments, lo, hi,
                                unmasked=True, floor_slope=slope if bends else None)
            if bends:
                # The floor's own rate for _rate_trusted, measured without the told
                # path: at one speed per window the best is the window's mean rate
                # (the search along the bent path finds the told speed best, however
                # wrong it is: PX4 SIH's, 10-17 cm/s off, passed).
                mean_v = slope * float(np.mean(climbs))
                plain_speeds = [mean_v + step * j for j in range(-k, k + 1)]
                rate_check = (plain_speeds, mean_v, self._moving_z(
                    trend, valid, plain_speeds, now, self.n_segments, lo, hi, unmasked=True))
        if wall_cells is not None and gate is None:
            a, b = max(wall_cells[0], lo) - lo, min(wall_cells[1], hi) - lo
            if b > a:
                zv = zv.copy()
                zv[:, a:b] = 0.0
        thr_gate = self._gate_threshold(thr_search, hi - lo, len(speeds))
        if gate is None:
            # Around the given height there may be a wall too, and a stronger one: the
            # floor is the peak nearest to where the height puts it, not the highest.
            tops = self._tops(zv[0], thr_gate)
            if tops:
                # A wall beyond the range and the floor leave their double image in it,
                # farther than either and moving with the height as the floor does (a
                # wall 0.25 m ahead, the floor 0.5 m below: at 0.64 m, nearer to a
                # barometer's height 8 cm high than the floor, and taken for it).
                tops = self._without_echoes(tops, lo, wall_m, elsewhere_m=tuple(
                    self._peaks_m(z_plain, outside=(lo, hi))) if z_plain is not None else ())
            tops = self._not_rejected(t_s, tops, lo)
            self._floor_rivals.append(len(tops))
            peaks = [(0.0, 0.0)]
            if tops:
                k = min(tops, key=lambda t: abs(t + lo - an.cell_of_distance(now)))
                delta, zk = _refine(zv[0], k, self._gain, lo)
                peaks = [((an.j_min + lo + k + delta) * an.dq_s, zk)]
        else:
            # Whether this track lines up better moved as the height moves than still
            # (DefaultEstimator._follows): the plain spectrum over the same cells.
            moved_m = self._floor_motion_m(v_prior, slope, bend) if prior is not None \
                and z_plain is not None and (len(speeds) > 1 or bends) else 0.0
            zs = self._unmasked(z_plain[None, lo:hi]) \
                if moved_m >= FLOOR_FOLLOW_MOTION_M and long_z is None else None
            if wall_m is not None:
                # The wall's echoes lie in the floor's gate when the wall is near: the
                # track must not jump onto them. (Nearer to the floor than two
                # tolerances an echo and the floor are one peak.)
                # Nor onto the wall itself, tracked apart from it: a wall a few cm from
                # a weak floor is the stronger peak in the floor's gate whenever the
                # floor's own falls short (a floor of R 0.6 1 m below, a wall 1 m ahead:
                # 7 cm apart), and a track moved onto it stays there, where a
                # barometer's scale error puts the floor.
                for echo_m in self._wall_echoes_m(wall_m, now) + [wall_m]:
                    if abs(echo_m - now) > 2 * IMAGE_TOLERANCE_M:
                        zv = self._zeroed_around(zv, lo, hi, echo_m)
                        if zs is not None:
                            zs = self._zeroed_around(zs, lo, hi, echo_m)
            peaks = an.peaks_in(zv, lo, self._gain)
            if rate_check is not None:
                plain_speeds, mean_v, zc = rate_check
                cp = an.peaks_in(zc, lo, self._gain)
                best = max(range(len(cp)), key=lambda k: cp[k][1])
                if cp[best][1] >= self._gate_threshold(thr_search, hi - lo, len(plain_speeds)):
                    self._note_rate_error(t_s, plain_speeds[best] - mean_v)
            elif prior is not None and len(speeds) > 1:
                best = max(range(len(peaks)), key=lambda k: peaks[k][1])
                if peaks[best][1] >= self._gate_threshold(thr_search, hi - lo, len(speeds)):
                    self._note_rate_error(t_s, speeds[best] - v_prior)
            if zs is not None:
                self._note_follow(t_s, max(p[1] for p in peaks),
                                  an.peaks_in(zs, lo, self._gain)[0][1])
        i = max(range(len(peaks)), key=lambda k: peaks[k][1])
        det = None
        if peaks[i][1] >= thr_gate:
            d = self._detection(peaks[i], thr_gate)
            det = Detection(d.distance_m - speeds[i] * self.lag_s, d.std_m, d.z, d.threshold_z)
        if gate is None:
            tr.update(t_s, None, det, self.lag_s)
            if tr.confirmed and not was_confirmed:
                # Confirmed: on probation; a rival already if the height's range held
                # two reflectors while it was being confirmed.
                self._floor_probation = FLOOR_PROBATION_UPDATES
                self._floor_sure = False
                if max(self._floor_rivals) >= 2:
                    self._rival_t = t_s
            return None, self._floor_cells(prior_cells, None)
        # The floor's rate is measured by the best of several speeds, or, in the plain
        # spectrum, is the height's own (a track that kept the climb's speed after the
        # vehicle stopped would overshoot the floor onto the next reflector).
        if det is not None and len(speeds) > 1:
            rate, rate_std = float(speeds[i]), self.velocity_step_m_s / 4.0
        elif det is not None and prior is not None:
            rate, rate_std = v_prior, FLOOR_RATE_ERROR * abs(v_prior) + self.velocity_step_m_s / 4.0
        else:
            rate = rate_std = None
        tracked = tr.update(t_s, det, None, self.lag_s, velocity_m_s=rate,
                            velocity_std_m_s=rate_std)
        if not tr.confirmed:
            self._floor_forget_if_lost()
            return None, prior_cells
        if prior_cells is not None and z_plain is not None:
            # Another reflector in the height's range, besides this track and the wall?
            plo, phi = prior_cells
            # The echoes of the wall and of the peaks there (the floor's own among them,
            # where this update found it: while a climb ends the track lags it) are no
            # rival either.
            tops = self._without_echoes(self._tops(z_plain[plo:phi], thr), plo, wall_m,
                                        (now,) if det is None else (now, det.distance_m))
            mine = [c for c in (cells, wall_cells) if c is not None]
            rivals = [t for t in tops if not any(a <= plo + t < b for a, b in mine)]
            # A rival is as strong as a wall detection, and seen twice in a few updates
            # (not one noise peak among the range's cells).
            self._rival_hits.append(bool(rivals))
            if sum(self._rival_hits) >= 2:
                self._rival_t = t_s
        self._floor_probation = max(self._floor_probation - 1, 0)
        # Sure once off probation and no rival for FLOOR_RIVAL_CLEAR_S; a rival makes it
        # unsure again (which of the two is the floor?).
        # A track seen to follow the height's own moves is the floor, rival or not.
        self._floor_sure = self._floor_probation == 0 and (
            self._followed or self._rival_t is None or t_s - self._rival_t > FLOOR_RIVAL_CLEAR_S)
        self._floor_own_cells = cells
        excl = self._floor_cells(prior_cells, cells)
        if tracked is None:
            return None, excl
        d_now = det.distance_m + self.lag_s * tr.velocity_m_s
        height = self._height_of_apparent(d_now)
        if prior is not None:
            offset = height - prior[0]
            if abs(offset) > self.config.floor_gate_sigmas * prior[1] + 2.0 * half:
                # Not the floor the vehicle's height says (it followed something else).
                tr.reset()
                self._floor_forget_if_lost()
                return None, prior_cells
            follows = self._follows(t_s)
            if follows is False:
                # It stayed put while the height moved: a wall (or its echo), not the
                # floor. Dropped, and not taken again for a while.
                self._not_floor.append((t_s, d_now))
                tr.reset()
                self._floor_forget_if_lost()
                return None, prior_cells
            # That it lines up better still drops it whatever the height's rate; that it
            # follows the height counts only with a rate the floor bears out.
            self._followed = self._followed or (bool(follows) and self._rate_trusted(t_s))
            if self._floor_sure:
                self._height_offset_m += 0.1 * (offset - self._height_offset_m)
                self._offset_hits += 1
                self._offset_t = t_s
                g = prior[0]
                span = self._offset_span
                self._offset_span = (g, g) if span is None else (min(span[0], g), max(span[1], g))
        if not self._floor_sure:
            return None, excl
        if wall_m is not None and any(abs(echo_m - d_now) <= 2 * IMAGE_TOLERANCE_M
                                      for echo_m in self._harmonics_m(wall_m, (2, 3))):
            # A harmonic of the wall is where the floor is: one peak, which may be
            # either, and is read as neither (from take-off above a floor 0.3 m below
            # (R 0.6), a wall 0.1 m ahead: the track went onto the wall's 2nd harmonic
            # and read the floor 3.6 cm low in 91 % of the hover's updates).
            return None, excl
        return self._floor_reading(d_now, tracked[1], det), excl

    def _floor_reading(self, apparent_m: float, std_m: float, det: Detection) -> tuple:
        """(floor_m, std_m, quality) of a floor at the apparent distance ``apparent_m``
        with that distance's standard deviation ``std_m`` (m), found as ``det``."""
        lo_m = max(apparent_m - 1e-3, 0.0)
        per_m = (self._height_of_apparent(apparent_m + 1e-3) - self._height_of_apparent(lo_m)) \
            / (apparent_m + 1e-3 - lo_m)
        return (self._height_of_apparent(apparent_m), std_m * per_m,
                quality_from_margin(det.z, det.threshold_z))

    def _floor_since_change(self, t_s: float, trend, valid, rate_m_s: float,
                            wall_m: float | None) -> tuple | None:
        """While a climb's start or stop is in the window (:meth:`_floor`): the floor
        over the short window (``fast_wall_window_s``) alone, at the height's new rate,
        once all of it came after the change; else None.

        The whole window lines the floor up at no one speed then, and was given up on
        for its length: from take-off, the climb's end cost the hover's first 0.5 s of
        floor estimates (23 updates of 259 in ``benchmarks/bench_floor.py``'s flights).
        Only a sure floor (off probation, no rival) is reported, as in :meth:`_floor`,
        searched for in the reseeded track's gate only, without the wall and its
        echoes (none when the wall is one peak with the floor), with the short
        window's own threshold; the tracking is left as it is."""
        short_s = self._n_fast * self.hop / self.sample_rate_hz
        if (not self._floor_sure or self._n_fast >= self.n_segments
                or t_s - self._reseed_t_s < short_s):
            return None
        an = self.analyser
        tr = self.floor_tracker
        gate = tr.gate(t_s, self.lag_s, an.std_of(1.0, self.threshold_z))
        if gate is None:
            return None
        now = gate[0] + rate_m_s * self.lag_s
        cells = self._cells(now, gate[1])
        if cells is None:
            return None
        lo, hi = cells
        zv = self._moving_z(trend, valid, [rate_m_s], now, self._n_fast, lo, hi, unmasked=True)
        if wall_m is not None:
            for echo_m in self._wall_echoes_m(wall_m, now) + [wall_m]:
                if abs(echo_m - now) <= 2 * IMAGE_TOLERANCE_M:
                    return None
                zv = self._zeroed_around(zv, lo, hi, echo_m)
        thr_gate = self._gate_threshold(self._thr_fast, hi - lo, 1)
        peaks = an.peaks_in(zv, lo, self._gain)
        i = max(range(len(peaks)), key=lambda k: peaks[k][1])
        if peaks[i][1] < thr_gate:
            return None
        det = self._detection(peaks[i], thr_gate)
        return self._floor_reading(det.distance_m, det.std_m, det)

    def _note_apparent(self, t_s: float, centre_m: float, half_m: float) -> None:
        """Keep the floor's apparent distances over the window; the cells they span
        beyond ``half_m`` of the newest are :attr:`_smear_cells`. A climb's start leaves
        the floor where it was in most of the window: on the ground, 0.10 m below, it
        read as a wall at 0.046 m for 0.1 s after a take-off, where the floor's own
        cells, which follow the height, had already left."""
        seen = self._apparent_seen
        seen.append((t_s, centre_m))
        _drop_before(seen, t_s - self.config.window_s - 0.05)
        lo = min(c for _, c in seen)
        hi = max(c for _, c in seen)
        if hi - lo > half_m:
            self._smear_span_m = (lo, hi)
            self._smear_cells = self._cells(0.5 * (lo + hi), 0.5 * (hi - lo) + half_m)
        else:
            self._smear_span_m = self._smear_cells = None

    def _note_height(self, t_s: float, prior) -> None:
        """Keep the heights told over the floor's long window (none without one)."""
        heights = self._long_heights
        if prior is None or not self._n_floor_long:
            heights.clear()
            return
        heights.append((t_s, prior[0]))
        _drop_before(heights, t_s - self.config.floor_window_s)

    def _floor_long_z(self, t_s: float):
        """``(z, threshold)`` of the floor's long window, ``z`` (n_cells,) normalised by
        its noise alone and with the cells' gain, or ``(None, None)``: no long window, or
        the given height not within ``FLOOR_LONG_DRIFT_M`` of itself for
        ``FLOOR_LONG_MIN_WINDOWS`` windows (the floor moved, or the height has not been
        told for that long). The window reaches back as far as the height stayed put,
        up to ``floor_window_s``."""
        if not self._n_floor_long:
            return None, None
        n = self._still_segments(t_s)
        if n < self._n_floor_long_min:
            return None, None
        made_t, z, made_n = self._long_z
        if made_t is not None and made_n <= n and 0.0 <= t_s - made_t < \
                (FLOOR_LONG_EVERY - 0.5) * self.hop / self.sample_rate_hz:
            return z, self._long_threshold(made_n)
        if n == self._n_floor_long:
            if not self._meas_long.full:
                return None, None
            meas, ref = self._meas_long.sum(), self._ref_long.sum()
        else:
            meas, ref = self._meas_long.newest_sum(n), self._ref_long.newest_sum(n)
            if meas is None or ref is None:
                return None, None
        an = self.analyser
        meas_db = power_db(meas)
        ref_db = power_db(ref)
        sl = self._band_in
        valid = self._valid_bins(meas_db)
        z = an.analyse(meas_db[sl] - ref_db[sl], valid)[:an.n_cells]
        # Its own strong reflectors' share (the floor's among them), as _unmasked does
        # for the window's spectrum.
        share = an.strong_ripple_share(z, valid)
        if share > 0.0:
            z = z / (1.0 - share)
        if self._gain is not None:
            z = z * self._gain
        self._long_z = (t_s, z, n)
        return z, self._long_threshold(n)

    def _still_segments(self, t_s: float) -> int:
        """How many of the newest segments (at most the long window's) lie where the
        given height stayed within ``FLOOR_LONG_DRIFT_M`` of itself."""
        heights = self._long_heights
        if not heights:
            return 0
        lo = hi = heights[-1][1]
        since = heights[-1][0]
        for t, h in reversed(heights):
            lo, hi = min(lo, h), max(hi, h)
            if hi - lo > FLOOR_LONG_DRIFT_M:
                break
            since = t
        # A segment lies within the stretch when it began after its first update.
        still_s = t_s - since + self.hop / self.sample_rate_hz
        if still_s >= self.config.floor_window_s - 0.1:
            return self._n_floor_long
        return min(self._n_floor_long, segments_in_window(still_s, self.sample_rate_hz,
                                                            self.nfft))

    def _long_threshold(self, n: int) -> float:
        """The z threshold of ``n`` segments of the long window (learned at calibration
        for windows up to 2 s, interpolated in log length)."""
        thr = self._thr_floor_long.get(n)
        if thr is None:
            span_s = (self.nfft + (n - 1) * self.hop) / self.sample_rate_hz
            thr = self._thr_floor_long[n] = self.table.z_threshold(span_s) + self._thr_offset
        return thr

    def _floor_images(self, t_s: float, z_plain, excl) -> list:
        """Apparent distances (m) of the double reflections between the reflectors among
        the floor's cells (the floor, and a wall that may hide there).

        The image of a wall's reflection in the floor travels ``sqrt(r_w^2 + r_f^2 -
        r_d^2)`` (``r_w``, ``r_f``: the wall's and the floor's paths, ``r_d`` the direct
        one), farther than either: seen while the wall itself is hidden, it would read
        as a wall a few centimetres beyond it. Kept for ``IMAGE_KEEP_S`` across
        updates whose plain spectrum was not computed.
        """
        if excl is None:
            self._images = ((), None)
            self._floor_from_m, self._floor_moved = None, False
            return []
        if z_plain is None:
            images, t = self._images
            return list(images) if t is not None and t_s - t <= IMAGE_KEEP_S else []
        an = self.analyser
        lo, hi = excl
        found = [an.distance_of_delay((an.j_min + lo + k) * an.dq_s)
                 for k in self._tops(z_plain[lo:hi], self._gate_threshold(
                     self.threshold_z, hi - lo, 1))]
        if self.floor_tracker.confirmed:
            centre, _ = self.floor_tracker.gate(t_s, self.lag_s, 0.0)
            if all(abs(centre - d) > 2 * self.config.tracker.gate_min_m for d in found):
                found.append(centre)
        # Pairs of different reflectors; and each with itself while a wall may hide in
        # the floor's peak: a wall at the floor's own apparent distance is one peak with
        # the floor, and its double image is the floor's with itself. A floor alone has
        # no such image, and masking it always lost every wall there (a floor 0.75 m
        # below puts it at 0.99 m: a wall at 1.0 m was found in 5-9 % of the updates).
        # A wall may hide there while the floor is not sure (another reflector showed in
        # the height's range), and once it has been seen go in, until the floor has
        # moved away from that place (then the wall shows on its own again).
        floor_m = self.floor_tracker.position_m if self.floor_tracker.confirmed else None
        if self._hidden_at_m is not None and floor_m is not None \
                and abs(floor_m - self._hidden_at_m) > 2 * IMAGE_TOLERANCE_M:
            self._hidden_at_m = None
        # A floor found in the hover and never moved since may hide a wall that was
        # never seen apart from it (the companion started in flight): its image with
        # itself stays a hidden wall's. Tukey's narrower peaks showed one as a wall 0.37 m
        # ahead (floor 0.3 m below, wall 0.25 m) in 83 % of a flight's updates.
        if floor_m is None:
            self._floor_from_m, self._floor_moved = None, False
        elif self._floor_from_m is None:
            self._floor_from_m = floor_m
        elif abs(floor_m - self._floor_from_m) > 2 * IMAGE_TOLERANCE_M:
            self._floor_moved = True
        first = 0 if self._hidden_at_m is not None or not self._floor_sure \
            or not self._floor_moved else 1
        images = [self._double_image_m(found[i], found[j])
                  for i in range(len(found)) for j in range(i + first, len(found))]
        self._images = (tuple(images), t_s)
        return images

    def _wall_echoes_m(self, wall_m: float, floor_m: float) -> list:
        """Apparent distances (m) of a wall's echoes that may lie near the floor: its
        double reflection in the floor (wall, then floor: ``R_w R_f`` over a path a
        little longer than the floor's, nearly as strong as the floor's own), and its
        second and third harmonics (a ripple of ratio ``a`` has harmonics ``a^k / k``
        at ``k`` times its delay: a wall 0.1 m ahead, ``a`` ~ 0.4, leaves one at 0.2 m
        about as strong as a floor 0.3 m below)."""
        return [self._double_image_m(wall_m, floor_m)] + self._harmonics_m(wall_m, (2, 3))

    def _harmonics_m(self, d_m: float, orders) -> list:
        """Apparent distances (m) of a reflector's harmonics: ``k`` times its delay."""
        geo = self.analyser.geometry
        q = float(path_difference_m(d_m, *geo))
        return [float(distance_from_path_difference_m(k * q, *geo)) for k in orders]

    def _without_echoes(self, tops: list, lo: int, wall_m: float | None,
                        floor_m: tuple = (), elsewhere_m: tuple = ()) -> list:
        """The peaks (cells ``lo + t``) that are none of the others' echoes, nor the
        wall's (:meth:`_wall_echoes_m`, with each other peak, or ``floor_m``, as the
        floor; the double reflection of two peaks, or of one with itself): in the
        floor's range they are neither the floor nor its rival. ``elsewhere_m``: the
        distances of peaks outside the range, whose echoes may fall in it."""
        an = self.analyser
        at_m = [float(an.distance_of_delay((an.j_min + lo + t) * an.dq_s)) for t in tops]
        keep = []
        for i, t in enumerate(tops):
            others = [d for j, d in enumerate(at_m) if j != i] + [
                f for f in floor_m + tuple(elsewhere_m) if abs(f - at_m[i]) > IMAGE_TOLERANCE_M]
            echoes = [self._double_image_m(a, b) for k, a in enumerate(others) for b in others[k:]]
            echoes += [h for d in others for h in self._harmonics_m(d, (2,))]
            if wall_m is not None:
                # Its harmonics always; its double image with another peak as the floor.
                echoes += self._harmonics_m(wall_m, (2, 3))
                echoes += [self._double_image_m(wall_m, d) for d in others]
            if all(abs(at_m[i] - e) > IMAGE_TOLERANCE_M for e in echoes):
                keep.append(t)
        return keep

    def _double_image_m(self, a_m: float, b_m: float) -> float:
        """Apparent distance (m) of the double reflection of a wall and a floor whose
        own apparent distances are ``a_m`` and ``b_m`` (either way round: the path
        ``sqrt(r_a^2 + r_b^2 - r_d^2)`` is symmetric)."""
        geo = self.analyser.geometry
        r_d = math.hypot(*geo)
        r_a = r_d + max(float(path_difference_m(float(a_m), *geo)), 0.0)
        r_b = r_d + max(float(path_difference_m(float(b_m), *geo)), 0.0)
        delta = math.sqrt(r_a * r_a + r_b * r_b - r_d * r_d) - r_d
        return float(distance_from_path_difference_m(delta, *geo))

    def _zeroed_around(self, zv: np.ndarray, lo: int, hi: int, d_m: float) -> np.ndarray:
        """``zv`` (V, hi - lo) over cells ``lo:hi``, with the cells within
        ``IMAGE_TOLERANCE_M`` of the distance ``d_m`` set to 0 (a copy when any is)."""
        cells = self._cells(d_m, IMAGE_TOLERANCE_M)
        if cells is None or cells[1] <= lo or cells[0] >= hi:
            return zv
        zv = zv.copy()
        zv[:, max(cells[0] - lo, 0):max(cells[1] - lo, 0)] = 0.0
        return zv

    def _cells(self, centre_m: float, half_m: float, searched_only: bool = True):
        """Cells ``(lo, hi)`` of the distances ``centre_m +- half_m``, or None; with
        ``searched_only`` False ``hi`` may reach into the extended cells beyond the
        searched ones."""
        an = self.analyser
        lo = max(0, int(math.floor(an.cell_of_distance(centre_m - half_m))))
        hi = int(math.ceil(an.cell_of_distance(centre_m + half_m))) + 1
        if searched_only:
            hi = min(an.n_cells, hi)
        return (lo, hi) if hi > lo else None

    def _wall_gate_threshold(self, thr: float, n: int, n_speeds: int) -> float:
        """The tracked wall's gate threshold (``thr``: the full one): as
        :meth:`_gate_threshold` while the wall is heard, ``thr`` once the gate missed it
        GATE_STRICT_MISSES updates in a row (the wall may be gone, and the gate's false-
        alarm rate per update is met again at every update of a silence)."""
        if self._gate_misses >= GATE_STRICT_MISSES:
            return thr
        return self._gate_threshold(thr, n, n_speeds)

    def _gate_threshold(self, thr: float, n: int, n_speeds: int) -> float:
        """The threshold over ``n`` cells and ``n_speeds`` speeds for the false-alarm
        rate per update of ``thr`` over all cells."""
        return max(thr - math.log(self.analyser.n_cells / n) + math.log(n_speeds),
                   GATE_THRESHOLD_FLOOR * thr)

    def _tops(self, row: np.ndarray, thr: float, merge: bool = True) -> list:
        """Local maxima of ``row`` at or above ``thr``, one per reflector (maxima closer
        than twice the tracker's smallest gate are one; with ``merge`` False, every
        one, strongest first)."""
        above = np.flatnonzero(row >= thr)
        if not above.size:
            return []
        left = np.concatenate(([-np.inf], row[:-1]))[above]
        right = np.concatenate((row[1:], [-np.inf]))[above]
        tops = above[(row[above] >= left) & (row[above] >= right)].tolist()
        if not merge:
            return sorted(tops, key=lambda k: -row[k])
        cell_m = self.analyser.c_m_s * self.analyser.dq_s / 2.0
        apart = max(1, int(2 * self.config.tracker.gate_min_m / cell_m))
        out = []
        for t in sorted(tops, key=lambda k: -row[k]):
            if all(abs(t - o) > apart for o in out):
                out.append(t)
        return out

    def _floor_cells(self, prior_cells, track_cells):
        """The cells kept from the wall: the track's once the floor is sure, else all
        the height allows (either reflector there may be the floor)."""
        if self._floor_sure or prior_cells is None:
            return track_cells if track_cells is not None else prior_cells
        if track_cells is None:
            return prior_cells
        return min(prior_cells[0], track_cells[0]), max(prior_cells[1], track_cells[1])

    def _floor_forget_if_lost(self) -> None:
        if not self.floor_tracker.confirmed:
            self._floor_sure = False
            self._floor_probation = 0
            self._follow.clear()
            self._followed = False
            self._rate_errors.clear()

    def _floor_motion_m(self, rate_m_s: float, slope: float, bend: np.ndarray | None) -> float:
        """How far the floor's apparent distance moved over the window, m: the most any
        segment's distance was from the newest's, by the height's rate now
        (``rate_m_s``, apparent m/s) and its ``bend`` over the window
        (:meth:`_climb_bend_m`, m of height, or None; times ``slope``)."""
        path = -rate_m_s * self._ages_s
        if bend is not None:
            path = path + slope * bend
        return float(np.max(np.abs(path)))

    def _note_rate_error(self, t_s: float, error_m_s: float) -> None:
        """Keep the floor's measured rate minus the height's (m/s) over FLOOR_FOLLOW_S."""
        errors = self._rate_errors
        errors.append((t_s, error_m_s))
        _drop_before(errors, t_s - FLOOR_FOLLOW_S)

    def _rate_trusted(self, t_s: float) -> bool:
        """Whether the height's rate is the floor's: at least FLOOR_RATE_TRUST_UPDATES
        rates found by the speed search for the floor's track over FLOOR_FOLLOW_S, within
        FLOOR_RATE_TRUST_M_S RMS of it. PX4 SIH's EKF tells a hover's vertical speed
        9 cm/s off (its GPS altitude): with its track steered at that rate, in a hover
        modelled on it (benchmarks/bench_floor.py's), the floor read more than 2 cm
        off in 6 % of the updates and walls were reported where the floor was in 4 %.
        ArduCopter's is good to 1 mm/s. While the rates bend the floor's path, its own
        rate is measured at one speed per window (the window's mean rate) against the
        told rates' mean: measured along the bent path, the told speed was found best
        however wrong it was, and the check passed with PX4's 10-17 cm/s off."""
        errors = self._rate_errors
        _drop_before(errors, t_s - FLOOR_FOLLOW_S)
        if len(errors) < FLOOR_RATE_TRUST_UPDATES:
            return False
        return math.sqrt(sum(e * e for _, e in errors) / len(errors)) <= FLOOR_RATE_TRUST_M_S

    def _note_follow(self, t_s: float, z_moved: float, z_still: float) -> None:
        """Keep how much better the floor track's cells line up moved as the height
        moved (``z_moved``) than still (``z_still``), over ``FLOOR_FOLLOW_S``."""
        follow = self._follow
        follow.append((t_s, math.log(max(z_moved, 1.0) / max(z_still, 1.0))))
        _drop_before(follow, t_s - FLOOR_FOLLOW_S)

    def _follows(self, t_s: float) -> bool | None:
        """Whether the floor track is the floor by its motion: True when, over the
        last ``FLOOR_FOLLOW_S``, its cells lined up better in the spectra moved as the
        height moved than in the still one (by ``FLOOR_FOLLOW_RATIO`` on average, over
        at least ``FLOOR_FOLLOW_UPDATES`` updates in which the floor moved by
        ``FLOOR_FOLLOW_MOTION_M`` within the window); False when they lined up better
        still (a wall, or its echo); None otherwise (a still hover tells nothing).

        The given height (an EKF's) is off by centimetres, but its moves over a window
        are good to millimetres (ArduCopter's; PX4 SIH's are not, whence
        :meth:`_rate_trusted`), and a hover wanders by centimetres: the floor's ripple
        moves with it, a wall's does not. This tells the two apart when both lie within
        the height's error (the companion started in flight, no climb seen). Compared
        by their lining up, not by the track's positions: those are measured in the
        spectra moved with the height, where a still wall seems to move with it too."""
        follow = self._follow
        _drop_before(follow, t_s - FLOOR_FOLLOW_S)
        if len(follow) < FLOOR_FOLLOW_UPDATES:
            return None
        mean = sum(e for _, e in follow) / len(follow)
        if mean >= math.log(FLOOR_FOLLOW_RATIO):
            return True
        if mean <= -math.log(FLOOR_FOLLOW_RATIO):
            return False
        return None

    def _not_rejected(self, t_s: float, tops: list, lo: int) -> list:
        """``tops`` (cells from ``lo``) without those near a track that stayed put
        while the height moved (:meth:`_follows`) in the last ``FLOOR_RIVAL_CLEAR_S``."""
        rejected = self._not_floor
        _drop_before(rejected, t_s - FLOOR_RIVAL_CLEAR_S)
        if not rejected or not tops:
            return tops
        an = self.analyser
        near = 2 * IMAGE_TOLERANCE_M
        return [k for k in tops
                if all(abs(float(an.distance_of_delay((an.j_min + lo + k) * an.dq_s)) - d) > near
                       for _, d in rejected)]

    def _offset_known(self, t_s: float) -> bool:
        """The floor was followed long enough, lately, and through a change of height
        (FLOOR_OFFSET_SPAN_M), to trust the learned offset: the height's range then
        narrows to FLOOR_SURE_STD_M. Found in a hover, the track may be a wall: hovering
        as ArduCopter SITL does above a weak floor 1.0 m below (R 0.6), a wall 0.75 m
        ahead, the wall was taken for the floor (read 18 cm low) and, the range
        narrowed onto it, the floor found later was reported as a wall in half the
        updates."""
        span = self._offset_span
        return (self._offset_hits >= FLOOR_OFFSET_HITS and self._offset_t is not None
                and t_s - self._offset_t <= FLOOR_OFFSET_KEEP_S and span is not None
                and span[1] - span[0] >= FLOOR_OFFSET_SPAN_M)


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
        self.set_temperature_c(config.temperature_c)

    def set_temperature_c(self, temperature_c: float) -> None:
        """Air temperature from now on (for the speed of sound), °C."""
        self.c_m_s = speed_of_sound_m_s(temperature_c)
        self.step_m = self.c_m_s * self.step_s / 2.0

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
        d = self.c_m_s * k * self.step_s / 2.0
        quality = int(min(100, round(10 * mag.max() / max(mag.mean(), 1e-12))))
        return Estimate(t_s, d, max(quality, 1))


def make_estimator(method: str, table: FreeFieldTable, config: EstimatorConfig = EstimatorConfig(),
                   t0_s: float = 0.0) -> StreamingEstimator:
    """Estimator by name: ``"default"`` or ``"paper"``.

    Raises
    ------
    TableError
        ``config.sub_bands`` with a table made before low bands were learned.
    """
    if method == "default":
        if config.adaptive_window_s > 0.0:
            from companion.estimation.adaptive import AdaptiveEstimator
            main = AdaptiveEstimator(table, replace(config, sub_bands=False), t0_s)
        else:
            main = DefaultEstimator(table, replace(config, sub_bands=False), t0_s)
        if not config.sub_bands:
            return main
        if "bands" not in table.cfar:
            raise TableError("the calibration table has no low-band thresholds "
                             "(estimation.sub_bands): calibrate again")
        if not table.sub_bands_hz:
            log.info("estimation.sub_bands: the band at this sample rate is too narrow "
                     "for low bands; the whole band only")
            return main
        from companion.estimation.bands import BandEstimator
        return BandEstimator(main, table, config, t0_s)
    if method == "paper":
        return PaperEstimator(table, config, t0_s)
    raise ConfigError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
