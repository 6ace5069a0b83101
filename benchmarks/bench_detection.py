"""Detection benchmark: the estimators' sensitivity as a curve over the reflection ratio.

Run from a checkout after ``pip install .[plot]``::

    nice -n 10 python benchmarks/bench_detection.py            # full grid, ~10 min on one core
    nice -n 10 python benchmarks/bench_detection.py --quick    # 3 worlds, a few minutes

For every world of a grid (rotor model, source position, wall reflection coefficient
and low-pass cutoff, one point source or four rotors at their positions, table row
spacing, throttle on a row or half a gap off it) and every reflection ratio
``a = R r_d / r_w`` from -10 to -32 dB (``a = R s / (s + 2 d)`` for a source on the
wall normal; the wall distance ``d`` is chosen to give ``a``, within 0.08-1.0 m, and
ratios out of reach are skipped), it

1. renders free-field calibration recordings, one per table row around the test
   throttle (calibration session: its own per-rotor rpm pattern and noise seeds), and
   builds the table;
2. renders one test flight (another session: other rpm pattern, jitter and noise) and
   puts the wall at each ``d`` in turn (the same rotor noise for every ``a``: the curve
   is not a sequence of independent draws);
3. renders held-out no-wall audio (a third session, :data:`NOWALL_S` long) half a row
   gap off the rows;
4. runs both methods at windows 0.25 / 0.5 / 1 s and the adaptive one (the default
   method at 0.5 s with ``adaptive_window_s`` 1.5 s; the paper's method, which has no
   adaptive window, at 1.5 s beside it) and scores every update (the updates while the
   first, configured window fills are not counted, so the adaptive column includes the
   second the long window needs to fill): the share within 5 mm of the true
   distance, the share confidently wrong (a distance off by more than 5 cm) among all
   updates and among those with a distance, the share with any distance, and on the
   no-wall audio the share with a distance (the no-wall rate).

Next to the measurements it puts the theoretical detectability
(:func:`theoretical_detectability`): the ``z`` a ripple of amplitude ``a`` reaches
given the estimator's band, FFT size and averaging, and the probability that it
crosses the estimator's threshold. Also the shared real recording with modelled walls.
Writes ``benchmarks/results/detection.md`` and ``docs/detection.png``.
"""

from __future__ import annotations

import argparse
import os

# As the CLI does: the estimator's matrices are small, a threaded BLAS only adds CPU.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import scipy.signal
import scipy.special
import scipy.stats

sys.path.insert(0, str(Path(__file__).resolve().parent))

import resultfile  # noqa: E402

from companion.estimation.calibrate import build_table  # noqa: E402
from companion.estimation.estimator import (DefaultEstimator, EstimatorConfig, RippleAnalyser,  # noqa: E402
                                            make_estimator, segments_in_window, taper_alpha_of)
from companion.estimation.physics import speed_of_sound_m_s  # noqa: E402
from companion.estimation.spectra import hann_periodic  # noqa: E402
from sim.acoustics import Geometry, SourceParams, image_path_gain_delay  # noqa: E402
from sim.real import add_reflection, load_real_recording  # noqa: E402
from sim.worlds import (RotorLayout, Wall, compose_microphone, distance_for_ratio,  # noqa: E402
                        render_rotor_sources, rotor_paths)

FS_HZ = 44100
MIC_NOISE_DBFS = -72.0
BASE_DUTY = 0.5
WITHIN_M = 0.005
WRONG_M = 0.05
METHODS = ("default", "paper")
#: The adaptive window's long window, s; in the tables and the plot it stands for the
#: default method with ``adaptive_window_s`` (0.5 s otherwise) and the paper's at 1.5 s.
ADAPTIVE_S = 1.5
WINDOWS_S = (0.25, 0.5, 1.0, ADAPTIVE_S)
A_LEVELS_DB = (-10.0, -12.0, -14.0, -16.0, -18.0, -20.0, -22.0, -24.0, -26.0, -27.0, -28.0, -30.0, -32.0)
A_LEVELS_QUICK_DB = (-14.0, -20.0, -24.0, -27.0, -30.0)
MIN_WALL_M, MAX_WALL_M = 0.08, 1.0
#: Held-out no-wall audio per world, s: long enough for a 1.5 s window's own phantoms
#: (the vehicle's residue integrated until it crosses, then followed) to show; with
#: 8 s they did not, while a 60 s hover showed them (bench_hover.py).
NOWALL_S = 30.0
ROOT = Path(__file__).resolve().parents[1]
REAL_WAV = ROOT.parent / "shared" / "data" / "allMotors_70_mic1.wav"
PNG = ROOT / "docs" / "detection.png"

#: Rotor model A: the estimator benchmark's (3 blades, 19 000 rpm, 12 kHz PWM).
ROTOR_A = SourceParams(rpm_max=19000.0, n_blades=3, rotor_rpm_spread=0.02, tonal_level_db=14.0,
                       pwm_frequency_hz=12000.0, pole_pairs=6, rpm_jitter=0.005,
                       broadband_tilt_db_per_octave=-2.0, level_at_half_duty_dbfs=-20.0)
#: Rotor model B: two blades, faster, more tonal, an 8 kHz PWM, more rpm wander.
ROTOR_B = SourceParams(rpm_max=26000.0, n_blades=2, rotor_rpm_spread=0.03, tonal_level_db=16.0,
                       pwm_frequency_hz=8000.0, pole_pairs=7, rpm_jitter=0.008,
                       broadband_tilt_db_per_octave=-3.5, level_at_half_duty_dbfs=-22.0,
                       broadband_hump_db=4.0)


@dataclass(frozen=True)
class World:
    """One simulated world of the grid.

    Attributes
    ----------
    name, family : str
        Label, and the factor it varies from the base world.
    rotor : str
        ``"A"`` or ``"B"`` (:data:`ROTOR_A`, :data:`ROTOR_B`).
    layout : RotorLayout
    wall : Wall
    row_gap : float
        Throttle between table rows.
    on_row : bool
        Test throttle on a row (else half a gap off it).
    estimator_source : str
        The one effective source the estimator is told: ``"dominant"``, the rotor
        whose image leaves the largest ripple (``w_i^2 r_i / r_w,i`` at 0.5 m; for a
        point layout, that point), or ``"centroid"``, the rotors' centre.
    """

    name: str
    family: str
    rotor: str = "A"
    layout: RotorLayout = field(default_factory=lambda: RotorLayout.point(0.12))
    wall: Wall = Wall(0.85)
    row_gap: float = 0.05
    on_row: bool = False
    estimator_source: str = "dominant"

    @property
    def params(self) -> SourceParams:
        return ROTOR_A if self.rotor == "A" else ROTOR_B

    @property
    def duties(self) -> np.ndarray:
        """Table rows, throttle: the test throttle's row, one below, two above."""
        return np.round(BASE_DUTY + self.row_gap * np.arange(-1, 3), 4)

    @property
    def test_duty(self) -> float:
        return BASE_DUTY if self.on_row else round(BASE_DUTY + 0.5 * self.row_gap, 4)

    @property
    def nowall_duty(self) -> float:
        """Held-out free field: always half a gap off the rows."""
        return round(BASE_DUTY + 0.5 * self.row_gap, 4)

    def config(self) -> EstimatorConfig:
        """The estimator with the world's one effective source (``estimator_source``)."""
        if self.estimator_source == "centroid":
            s, h = self.layout.centroid
        else:
            p = rotor_paths(self.layout, 0.5)
            i = int(np.argmax(p["weight"] ** 2 * p["image_ratio"]))
            s, h = self.layout.axial_m[i], self.layout.lateral_m[i]
        return EstimatorConfig(source_axial_m=s, source_lateral_m=h)


def worlds(quick: bool) -> list[World]:
    """The grid: a base world and one family per factor varied from it."""
    base = World("base: A, s 0.12, R 0.85, gap 0.05, between", "base")
    quad = RotorLayout.quad(centre_axial_m=0.12, arm_axial_m=0.08, arm_lateral_m=0.08)
    if quick:
        return [base,
                World("4 rotors at (0.12+-0.08, +-0.08)", "four rotors", layout=quad),
                World("wall below 5 kHz", "low-pass wall", wall=Wall(0.85, 5000.0))]
    out = [base]
    for s, h in ((0.04, 0.0), (0.20, 0.0), (0.04, 0.1), (0.12, 0.1), (0.20, 0.1)):
        out.append(World(f"s {s:.2f} h {h:.2f}", "source position", layout=RotorLayout.point(s, h)))
    for r in (0.6, 0.95):
        out.append(World(f"R {r:.2f}", "reflection coefficient", wall=Wall(r)))
    out.append(World("rotor B, between", "rotor model", rotor="B"))
    out.append(World("rotor B, on row", "rotor model", rotor="B", on_row=True))
    for gap, on in ((0.01, False), (0.10, False), (0.01, True), (0.05, True), (0.10, True)):
        out.append(World(f"gap {gap:.2f}, {'on row' if on else 'between'}", "table", row_gap=gap, on_row=on))
    for fc in (3000.0, 8000.0):
        out.append(World(f"wall below {fc / 1000:g} kHz", "low-pass wall", wall=Wall(0.85, fc)))
    out.append(World("4 rotors A", "four rotors", layout=quad))
    out.append(World("4 rotors B", "four rotors", rotor="B", layout=quad))
    out.append(World("4 rotors A, estimator told the centre", "four rotors", layout=quad,
                     estimator_source="centroid"))
    return out


# ----------------------------------------------------------------------------- theory
def _effective_segments(k: int, nfft: int) -> float:
    """Independent segments equivalent to ``k`` Hann segments at 50 % overlap.

    Adjacent periodograms of white Gaussian noise correlate by
    ``rho = (sum w[n] w[n + N/2])^2 / (sum w^2)^2`` (0.167 for Hann); the
    variance of their mean is ``(1 + 2 rho (k - 1) / k) / k`` of one periodogram's.
    """
    w = hann_periodic(nfft)
    rho = float(np.sum(w[: nfft // 2] * w[nfft // 2:])) ** 2 / float(np.sum(w ** 2)) ** 2
    return k / (1.0 + 2.0 * rho * (k - 1) / k) if k > 1 else 1.0


def _db_std(k_eff: float) -> float:
    """Standard deviation of ``10 log10`` of a mean of ``k_eff`` chi-square(2) periodograms, dB.

    The mean is Gamma(k, 1/k) distributed; ``Var[ln X] = psi_1(k)`` (trigamma): 5.57 dB
    for one periodogram (``(10 / ln 10) pi / sqrt(6)``), ``~4.34 dB / sqrt(k)`` for many.
    """
    return 10.0 / math.log(10.0) * math.sqrt(float(scipy.special.polygamma(1, k_eff)))


def theoretical_detectability(table, config: EstimatorConfig, window_s: float, threshold_z: float,
                              delays_s: np.ndarray, amplitudes: np.ndarray,
                              wall_response=None, between_rows: bool = True) -> tuple[float, float, float]:
    """The ``z`` a wall's ripple reaches in the default method, and its detection odds.

    Derivation
    ----------
    A reflection of amplitude ratio ``a`` and delay ``tau`` multiplies the power spectrum
    by ``|1 + a exp(-2 pi i f tau)|^2 ~ 1 + 2 a cos(2 pi f tau)``: the dB difference ``L``
    of the estimator has a ripple of amplitude ``A = (20 / ln 10) a`` dB. Inside one
    Hann segment of ``nfft`` samples the delayed copy overlaps the direct sound only in
    part, so the ripple is scaled by the window's normalised autocorrelation
    ``r_w(tau)`` (0.85 at 1 m for 2048 samples at 44.1 kHz). Several images (rotors at
    their own positions) add their ripples ``A_i cos(2 pi f tau_i)``; a low-pass wall
    scales each bin's ripple by ``R(f) / R``.

    Noise: each bin of the Welch average of ``K`` segments is ``S(f)`` times a
    Gamma(K, 1/K) variable, whose ``10 log10`` has standard deviation
    ``(10 / ln 10) sqrt(psi_1(K))`` (5.57 dB for ``K = 1``, ``~4.34 / sqrt(K)`` dB for
    many). Hann segments at 50 % overlap are not independent: ``K`` is replaced by
    ``K_eff = K / (1 + 2 rho (K - 1) / K)`` with ``rho = 0.167`` the correlation of
    adjacent periodograms. The table's row adds its own noise (its segment count; a
    reference interpolated between two rows halves that variance). So
    ``sigma^2 = sigma_meas^2 + sigma_ref^2`` per bin.

    Matched filter: the estimator's ``z(q) = |sum_m u_m L_m e^{-2 pi i f_m q}|^2 /
    (sigma^2 sum u^2)`` over the ``M`` band bins with the band taper ``u`` (the
    analyser's: Tukey's, ``taper_alpha``). For one
    ripple and independent bins its signal part is ``lambda = (A r_w)^2 / 4 *
    (sum u)^2 / (sum u^2) / sigma^2`` (``(sum u)^2 / sum u^2 = 2 M / 3`` for the Hann
    taper, ``0.74 M`` for Tukey's 0.75; without a taper this is ``d'^2 / 2`` with
    ``d' = A sqrt(M / 2) / sigma``, the known-phase matched filter). Adjacent bins of a Hann periodogram are correlated
    too; at quefrency ``q`` this raises the noise part of ``z`` from 1 to
    ``g(q) = nfft * sum_n w[n]^2 w[n + q fs]^2 / (sum w^2)^2`` (1.94 at ``q = 0``), i.e.
    the band holds ``M / g`` independent bins. The signal-to-noise ratio of the peak is
    therefore ``z_snr = lambda / g(tau)``, and ``z`` is a noncentral chi-square:
    ``2 z / g ~ chi'^2(2, 2 z_snr)``. The probability of one update's peak crossing the
    estimator's threshold is ``P_d = Q(2 threshold / g; 2, 2 z_snr)``.

    What this leaves out (so the measured curves lie below it): the slow-trend fit, the
    spread of the rotor lines between rows, the search over all cells (the threshold
    already pays for it), the tracker's 3-of-4 confirmation and its gate.

    Parameters
    ----------
    table : FreeFieldTable
        Gives ``nfft``, the sample rate, the frequency grid and the rows' segment counts.
    config : EstimatorConfig
        Gives the band (``min_frequency_hz``, ``max_frequency_hz``, 0.93 Nyquist).
    window_s : float
        Averaging window, s.
    threshold_z : float
        The estimator's threshold on ``z`` for this window.
    delays_s : ndarray, shape (P,)
        Delay of each image after its direct sound, s.
    amplitudes : ndarray, shape (P,)
        Each image's share of the ripple: ``w_i^2 R r_i / r_w,i`` (sum: ``a``).
    wall_response : callable, optional
        ``R(f) / R`` on an array of frequencies (Hz); None for a flat wall.
    between_rows : bool
        The reference is interpolated between two rows (half the table's noise variance).

    Returns
    -------
    z_snr : float
        Signal-to-noise ratio of the ripple's peak in ``z`` (noise mean 1).
    threshold_snr : float
        The threshold in the same units (``threshold / g``).
    p_detect : float
        Probability that one update's peak crosses the threshold.
    """
    fs, nfft = table.sample_rate_hz, table.nfft
    an = RippleAnalyser(table.freqs_hz, replace(config, taper_alpha=taper_alpha_of(config, table)))
    f = an.freqs_hz
    u = an.taper
    k = segments_in_window(window_s, fs, nfft)
    k_ref = float(np.median(table.n_segments))
    var = _db_std(_effective_segments(k, nfft)) ** 2 \
        + (0.5 if between_rows else 1.0) * _db_std(_effective_segments(int(k_ref), nfft)) ** 2
    w = hann_periodic(nfft)
    lags = np.arange(nfft)
    auto = np.array([np.sum(w[: nfft - m] * w[m:]) for m in range(nfft)]) / np.sum(w ** 2)
    w2 = w ** 2
    # Circular autocorrelation of w^2 (the DFT identity behind the bins' correlation).
    auto_w2 = np.fft.irfft(np.abs(np.fft.rfft(w2)) ** 2, nfft) * nfft / np.sum(w2) ** 2
    delays_s = np.atleast_1d(np.asarray(delays_s, dtype=float))
    amplitudes = np.atleast_1d(np.asarray(amplitudes, dtype=float))
    shape = np.ones_like(f) if wall_response is None else wall_response(f)
    ripple_db = np.zeros_like(f)
    for tau, amp in zip(delays_s, amplitudes):
        r_w = float(np.interp(tau * fs, lags, auto))
        ripple_db += 20.0 / math.log(10.0) * amp * r_w * shape * np.cos(2 * np.pi * f * tau)
    # The matched filter's best quefrency near the images' delays.
    q = np.linspace(delays_s.min() - 2e-4, delays_s.max() + 2e-4, 161)
    c = np.exp(-2j * np.pi * np.outer(q, f)) @ (u * ripple_db)
    j = int(np.argmax(np.abs(c)))
    lam = float(np.abs(c[j]) ** 2 / (var * np.sum(u ** 2)))
    g = float(np.interp(q[j] * fs, lags, auto_w2))
    z_snr, thr_snr = lam / g, threshold_z / g
    p = float(scipy.stats.ncx2.sf(2.0 * thr_snr, 2, 2.0 * z_snr))
    return z_snr, thr_snr, p


# ----------------------------------------------------------------------------- scoring
@dataclass
class Score:
    """Counts over the updates of one run (the window-filling updates excluded)."""

    n: int = 0
    n_dist: int = 0
    n_within: int = 0
    n_wrong: int = 0
    errors_m: list = field(default_factory=list)

    def add(self, estimates, truth_m: float | None) -> "Score":
        for e in estimates:
            if e.reason == "filling window":
                continue
            self.n += 1
            if e.distance_m is None:
                continue
            self.n_dist += 1
            if truth_m is not None:
                err = e.distance_m - truth_m
                self.errors_m.append(err)
                self.n_within += abs(err) <= WITHIN_M
                self.n_wrong += abs(err) > WRONG_M
        return self

    def shares(self) -> dict:
        n = max(self.n, 1)
        return {"within": self.n_within / n, "wrong": self.n_wrong / n,
                "wrong_of_reported": self.n_wrong / self.n_dist if self.n_dist else float("nan"),
                "with_distance": self.n_dist / n,
                "bias_mm": 1000 * float(np.median(self.errors_m)) if self.errors_m else float("nan")}


def window_label(w: float, method: str | None = None) -> str:
    """The column's name: the adaptive window is the default method's (0.5 s, 1.5 s
    when steady); the paper's method has none and runs at 1.5 s there."""
    if w != ADAPTIVE_S:
        return f"{w:g} s"
    if method == "paper":
        return f"{w:g} s"
    if method in ("default", BANDS):
        return "adaptive (0.5 s, 1.5 s when steady)"
    return "adaptive (default: 0.5 s, 1.5 s when steady; paper: 1.5 s)"


def window_config(cfg: EstimatorConfig, method: str, w: float) -> EstimatorConfig:
    if method == "default" and w == ADAPTIVE_S:
        return replace(cfg, window_s=0.5, adaptive_window_s=ADAPTIVE_S)
    return replace(cfg, window_s=w)


#: The low bands (``estimation.sub_bands``), scored apart: ("bands", 0.5) is the
#: default method at 0.5 s with them, ("bands", ADAPTIVE_S) the adaptive window with them.
BANDS = "bands"


def run_methods(table, cfg, x, duty, truth_m, windows) -> dict:
    out = {}
    for method in METHODS:
        for w in windows:
            est = make_estimator(method, table, window_config(cfg, method, w))
            out[(method, w)] = Score().add(est.process(x, duty), truth_m)
    for w in (0.5, ADAPTIVE_S):
        if w in windows:
            est = make_estimator("default", table, replace(window_config(cfg, "default", w),
                                                           sub_bands=True))
            out[(BANDS, w)] = Score().add(est.process(x, duty), truth_m)
    return out


# ----------------------------------------------------------------------------- worlds
def run_world(world: World, index: int, a_levels, windows, seconds: dict, log) -> tuple[list, list, list]:
    """Calibrate, test every reachable ``a`` and the held-out free field of one world."""
    params, layout, cfg = world.params, world.layout, world.config()
    base_seed = 100_000 * (index + 1)
    # Calibration session: one rpm pattern for every row, a noise seed per row.
    cal = {}
    for i, duty in enumerate(world.duties):
        src = render_rotor_sources(FS_HZ, seconds["cal"], float(duty), params, session_seed=base_seed + 1,
                                   seed=base_seed + 10 + i)
        cal[float(duty)] = compose_microphone(src, FS_HZ, layout, None, None, mic_noise_dbfs=MIC_NOISE_DBFS,
                                              seed=base_seed + 20 + i)
    table = build_table(cal, FS_HZ, config=cfg)
    thresholds = {w: DefaultEstimator(table, replace(cfg, window_s=w)).threshold_z for w in windows}
    # Test flight: another session; the same rotor noise under every wall distance.
    test_src = render_rotor_sources(FS_HZ, seconds["test"], world.test_duty, params,
                                    session_seed=base_seed + 2, seed=base_seed + 30)
    c = speed_of_sound_m_s(cfg.temperature_c)
    rows, theory = [], []
    for a_db in a_levels:
        a = 10.0 ** (a_db / 20.0)
        d = distance_for_ratio(layout, world.wall.reflection_coefficient, a, MIN_WALL_M, MAX_WALL_M)
        if d is None:
            continue
        x = compose_microphone(test_src, FS_HZ, layout, world.wall, d, mic_noise_dbfs=MIC_NOISE_DBFS,
                               seed=base_seed + 40 + int(-a_db * 10))
        for (method, w), sc in run_methods(table, cfg, x, world.test_duty, d, windows).items():
            rows.append({"world": world.name, "family": world.family, "method": method, "window_s": w,
                         "a_db": a_db, "d_m": d, "n": sc.n, **sc.shares()})
        p = rotor_paths(layout, d)
        delays = (p["image_m"] - p["direct_m"]) / c
        amps = world.wall.reflection_coefficient * p["weight"] ** 2 * p["image_ratio"]
        response = None
        if world.wall.cutoff_hz is not None:
            sos = scipy.signal.butter(4, world.wall.cutoff_hz, fs=FS_HZ, output="sos")
            response = lambda f, sos=sos: np.abs(scipy.signal.sosfreqz(sos, worN=f, fs=FS_HZ)[1]) ** 2
        for w in windows:
            z_snr, thr_snr, pd = theoretical_detectability(table, cfg, w, thresholds[w], delays, amps,
                                                           response, between_rows=not world.on_row)
            theory.append({"world": world.name, "family": world.family, "window_s": w, "a_db": a_db,
                           "z_snr": z_snr, "thr_snr": thr_snr, "p_detect": pd})
    # Held-out free field: a third session, half a gap off the rows.
    src = render_rotor_sources(FS_HZ, seconds["nowall"], world.nowall_duty, params,
                               session_seed=base_seed + 3, seed=base_seed + 50)
    x = compose_microphone(src, FS_HZ, layout, None, None, mic_noise_dbfs=MIC_NOISE_DBFS, seed=base_seed + 51)
    nowall = []
    for (method, w), sc in run_methods(table, cfg, x, world.nowall_duty, None, windows).items():
        nowall.append({"world": world.name, "family": world.family, "method": method, "window_s": w,
                       "n": sc.n, "rate": sc.n_dist / max(sc.n, 1)})
    return rows, theory, nowall


def run_real(quick: bool, log) -> list:
    """The shared real recording with modelled walls (calibrate on 0-14 s, test 16-32.7 s)."""
    if not REAL_WAV.exists():
        log(f"{REAL_WAV} not found: real-recording cases skipped")
        return []
    x, fs = load_real_recording(REAL_WAV)
    cal, test = x[: int(14 * fs)], x[int(16 * fs):]
    walls = (0.10, 0.30, 0.60) if quick else (0.10, 0.20, 0.30, 0.40, 0.50, 0.60)
    windows = (0.5,) if quick else (0.5, 1.0, ADAPTIVE_S)
    # Geometry(0.05, 0.8) of the issue read as source 0.05 m behind, R = 0.8 (a
    # lateral offset of 0.8 m is not a drone); and the default geometry.
    geometries = (("s 0.05, R 0.80", Geometry(source_axial_m=0.05, reflection_coefficient=0.8)),
                  ("default s 0.15, R 0.90", Geometry()))
    out = []
    for gname, geo in geometries:
        # The recording holds a real reflection of its own at ~1.27 m: search to 1.0 m.
        cfg = EstimatorConfig(source_axial_m=geo.source_axial_m, source_lateral_m=geo.source_lateral_m,
                              max_distance_m=1.0)
        table = build_table({0.70: cal}, fs, config=cfg)
        for d in list(walls) + [None]:
            y = test if d is None else add_reflection(test, fs, d, geometry=geo)
            a_db = float("nan") if d is None else 20 * math.log10(float(image_path_gain_delay(d, geo)[0]))
            for (method, w), sc in run_methods(table, cfg, y, 0.70, d, windows).items():
                out.append({"geometry": gname, "d_m": d, "a_db": a_db, "method": method, "window_s": w,
                            "n": sc.n, **sc.shares()})
        log(f"real recording, {gname} done")
    return out


# ----------------------------------------------------------------------------- reporting
def _pct(v: float) -> str:
    return "-" if v != v else f"{100 * v:.1f} %"


def _md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def summarise(rows, theory, nowall, real, world_list, a_levels, windows, elapsed_s, quick) -> str:
    parts = []
    parts.append(
        "Share of updates within 5 mm of the true distance, and confidently wrong (a distance off by "
        "more than 5 cm), against the reflection ratio a = R r_d / r_w (R s / (s + 2 d) on the axis), "
        f"over {len(world_list)} simulated worlds at 44.1 kHz. Median over the worlds that reach each a "
        "(min-max in brackets). 'wrong/rep.' is the confidently wrong share of the updates with a "
        "distance. 'theory P_d' is the median over worlds of the probability that one update's "
        "ripple peak crosses the default method's threshold (benchmarks/bench_detection.py, "
        "`theoretical_detectability`), with the ripple's z (signal-to-noise, noise mean 1) and the "
        "threshold in the same units. The paper's method always reports a distance.\n")
    parts.append("## Worlds\n")
    parts.append(_md_table(["world", "family", "rotor", "rotors (axial, lateral) m", "R", "wall cutoff",
                            "row gap", "test throttle", "estimator s, h m", "a reachable dB"],
                           [[w.name, w.family, w.rotor,
                             ("point " if len(set(zip(w.layout.axial_m, w.layout.lateral_m))) == 1 else "")
                             + ", ".join(f"({a:.2f}, {h:.2f})" for a, h in
                                         sorted(set(zip(w.layout.axial_m, w.layout.lateral_m)))),
                             f"{w.wall.reflection_coefficient:.2f}",
                             "-" if w.wall.cutoff_hz is None else f"{w.wall.cutoff_hz / 1000:g} kHz",
                             f"{w.row_gap:.2f}", f"{w.test_duty:g} ({'on row' if w.on_row else 'between'})",
                             "{:.2f}, {:.2f}".format(w.config().source_axial_m, w.config().source_lateral_m),
                             _reach(rows, w.name)] for w in world_list]))
    parts.append(
        "\nRotor A: 3 blades, 19 000 rpm, 12 kHz PWM, 2 % rotor spread, 0.5 % jitter. Rotor B: 2 blades, "
        "26 000 rpm, 8 kHz PWM, 3 % spread, 0.8 % jitter, more tonal. Every rotor is its own source "
        "(sim.worlds); calibration, test and no-wall audio are three sessions with their own per-rotor rpm "
        "pattern and noise. Walls 0.08-1.0 m; an a out of reach in a world is skipped there. The "
        "estimator is told one effective source: the point source itself, or for four rotors the "
        "rotor pair whose images leave the largest ripple (the two nearer the wall: they are closer to "
        "the microphone and louder), except in the world 'estimator told the centre' (the rotors' "
        "centre, s 0.12, h 0). Distances are scored against the microphone-to-wall distance.\n")

    for w in windows:
        parts.append(f"\n## Sensitivity, window {window_label(w)}\n")
        table_rows = []
        for a_db in a_levels:
            th = [t for t in theory if t["window_s"] == w and t["a_db"] == a_db]
            r = [f"{a_db:g}"]
            for method in METHODS:
                sel = [x for x in rows if x["method"] == method and x["window_s"] == w and x["a_db"] == a_db]
                if not sel:
                    r += ["-"] * 4
                    continue
                r += [_med(sel, "within"), _med(sel, "wrong"), _med(sel, "wrong_of_reported", rng=False),
                      _med(sel, "with_distance", rng=False)]
            if th:
                r += [f"{np.median([t['p_detect'] for t in th]) * 100:.0f} %",
                      f"{np.median([t['z_snr'] for t in th]):.1f}", f"{np.median([t['thr_snr'] for t in th]):.1f}",
                      str(len(th))]
            else:
                r += ["-"] * 4
            table_rows.append(r)
        parts.append(_md_table(["a dB"] + [f"{m} {h}" for m in METHODS for h in
                                           ("within 5 mm", "> 5 cm", "wrong/rep.", "with distance")]
                               + ["theory P_d", "theory z", "threshold z", "worlds"], table_rows))

    parts.append("\n## No-wall rate (held-out free field, half a row gap off the rows, other session)\n")
    nw_rows = []
    for wd in world_list:
        r = [wd.name]
        for method in METHODS:
            for w in windows:
                sel = [x for x in nowall if x["world"] == wd.name and x["method"] == method and x["window_s"] == w]
                r.append(_pct(sel[0]["rate"]) if sel else "-")
        nw_rows.append(r)
    med = ["**median**"]
    for method in METHODS:
        for w in windows:
            med.append(_pct(float(np.median([x["rate"] for x in nowall if x["method"] == method
                                             and x["window_s"] == w]))))
    nw_rows.append(med)
    parts.append(_md_table(["world"] + [f"{m} {window_label(w, m)}" for m in METHODS for w in windows],
                           nw_rows))

    parts.append(_bands_section(rows, nowall, real, world_list, a_levels))

    parts.append("\n## Within 5 mm by world (window 0.5 s)\n")
    w = 0.5 if 0.5 in windows else windows[0]
    for method in METHODS:
        parts.append(f"\n{method} method (median signed error at the strongest a, mm, in the last column):\n")
        wr = []
        for wd in world_list:
            r = [wd.name]
            for a_db in a_levels:
                sel = [x for x in rows if x["world"] == wd.name and x["method"] == method
                       and x["window_s"] == w and x["a_db"] == a_db]
                r.append(f"{100 * sel[0]['within']:.0f}" if sel else "")
            sel = [x for x in rows if x["world"] == wd.name and x["method"] == method and x["window_s"] == w]
            r.append(f"{sel[0]['bias_mm']:+.1f}" if sel and sel[0]["bias_mm"] == sel[0]["bias_mm"] else "-")
            wr.append(r)
        parts.append(_md_table(["world \\ a dB (% within 5 mm)"] + [f"{a:g}" for a in a_levels] + ["bias mm"], wr))

    if real:
        parts.append("\n## Real motor noise (allMotors_70_mic1.wav, 22.05 kHz): single-row table from "
                     "0-14 s, modelled wall added to 16-32.7 s, search to 1.0 m\n")
        rr = []
        for x in real:
            rr.append([x["geometry"], "none" if x["d_m"] is None else f"{x['d_m']:.2f}",
                       "-" if x["a_db"] != x["a_db"] else f"{x['a_db']:.1f}", x["method"], window_label(x["window_s"], x["method"]),
                       _pct(x["with_distance"]), "-" if x["d_m"] is None else _pct(x["within"]),
                       "-" if x["d_m"] is None else _pct(x["wrong"]),
                       "-" if x["d_m"] is None else _pct(x["wrong_of_reported"]),
                       "-" if x["bias_mm"] != x["bias_mm"] else f"{x['bias_mm']:+.1f}"])
        parts.append(_md_table(["geometry", "wall m", "a dB", "method", "window s", "with distance",
                                "within 5 mm", "> 5 cm", "wrong/rep.", "median error mm"], rr))
        parts.append("\nWith no modelled wall the 'with distance' share is the no-wall rate; the recording "
                     "holds real reflections of its own (it comes from reflector experiments), so it is an "
                     "upper bound on false reports.\n")
    parts.append(f"\n({'quick' if quick else 'full'} mode, {elapsed_s / 60:.1f} min; figure: "
                 "[`docs/detection.png`](../../docs/detection.png))\n")
    return "\n".join(parts)


def _bands_section(rows, nowall, real, world_list, a_levels) -> str:
    """The low bands (``estimation.sub_bands``) beside the whole band, 0.5 s and adaptive."""
    parts = ["\n## Low bands (`estimation.sub_bands = true`)\n",
             "The default method with the low bands (0.3-8 kHz and 0.3-5 kHz beside the whole band, "
             "each with thresholds learned at calibration; `companion/estimation/bands.py`) against "
             "the whole band alone, at 0.5 s and with the adaptive window. Within 5 mm (% of updates) "
             "per world; the last columns are the no-wall rate.\n"]
    for w in (0.5, ADAPTIVE_S):
        if not any(x["method"] == BANDS and x["window_s"] == w for x in rows):
            continue
        parts.append(f"\n### Window {window_label(w, BANDS)}: whole band / with the low bands\n")
        table_rows = []
        for wd in world_list:
            r = [wd.name]
            for a_db in a_levels:
                cell = []
                for method in ("default", BANDS):
                    sel = [x for x in rows if x["world"] == wd.name and x["method"] == method
                           and x["window_s"] == w and x["a_db"] == a_db]
                    cell.append(f"{100 * sel[0]['within']:.0f}" if sel else "")
                r.append(" / ".join(cell) if any(cell) else "")
            for method in ("default", BANDS):
                sel = [x for x in nowall if x["world"] == wd.name and x["method"] == method
                       and x["window_s"] == w]
                r.append(_pct(sel[0]["rate"]) if sel else "-")
            table_rows.append(r)
        med = ["**median**"]
        for a_db in a_levels:
            cell = []
            for method in ("default", BANDS):
                sel = [x for x in rows if x["method"] == method and x["window_s"] == w
                       and x["a_db"] == a_db]
                cell.append(f"{100 * float(np.median([x['within'] for x in sel])):.0f}" if sel else "")
            med.append(" / ".join(cell) if any(cell) else "")
        for method in ("default", BANDS):
            med.append(_pct(float(np.median([x["rate"] for x in nowall if x["method"] == method
                                             and x["window_s"] == w]))))
        table_rows.append(med)
        parts.append(_md_table(["world \\ a dB"] + [f"{a:g}" for a in a_levels]
                               + ["no wall, whole band", "no wall, low bands"], table_rows))
        parts.append(_wrong_line(rows, w))
    return "\n".join(parts)


def _wrong_line(rows, w) -> str:
    """Where the low bands are confidently wrong (> 5 cm) most often, beside the whole
    band alone in the same world and a."""
    def key(x):
        return (x["world"], x["a_db"])
    whole = {key(x): x for x in rows if x["method"] == "default" and x["window_s"] == w}
    cases = sorted(((x["wrong"], x) for x in rows if x["method"] == BANDS and x["window_s"] == w),
                   key=lambda t: t[0], reverse=True)
    if not cases or cases[0][0] == 0.0:
        return "\nConfidently wrong (> 5 cm) with the low bands: none, in every world and a.\n"
    lines = ["\nConfidently wrong (> 5 cm) with the low bands, the worst worlds and a (% of "
             "updates; of the reported distances in brackets; the whole band alone after the "
             "slash):\n"]
    for share, x in cases[:3]:
        if share == 0.0:
            break
        y = whole.get(key(x))
        alone = "-" if y is None else f"{100 * y['wrong']:.1f} % ({_pct(y['wrong_of_reported'])})"
        lines.append(f"- {x['world']}, a {x['a_db']:g} dB (wall {x['d_m']:.2f} m): "
                     f"{100 * share:.1f} % ({_pct(x['wrong_of_reported'])}) / {alone}")
    return "\n".join(lines) + "\n"


def _reach(rows, name) -> str:
    a = sorted({x["a_db"] for x in rows if x["world"] == name})
    return f"{a[-1]:g} to {a[0]:g}" if a else "-"


def _med(sel, key, rng=True) -> str:
    v = np.array([x[key] for x in sel], dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "-"
    s = f"{100 * np.median(v):.1f} %"
    return s + (f" ({100 * v.min():.0f}-{100 * v.max():.0f})" if rng and v.size > 1 else "")


def plot(rows, theory, world_list, a_levels, windows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {0.25: "tab:orange", 0.5: "tab:blue", 1.0: "tab:green", ADAPTIVE_S: "tab:purple"}
    fig, axes = plt.subplots(2, 3, figsize=(16, 9.5), sharex=True)
    a_arr = np.array(sorted(a_levels))
    for mi, method in enumerate(METHODS):
        for ci, key in enumerate(("within", "wrong")):
            ax = axes[mi, ci]
            for w in windows:
                med, lo, hi, xs = [], [], [], []
                for a_db in a_arr:
                    v = [x[key] for x in rows if x["method"] == method and x["window_s"] == w and x["a_db"] == a_db]
                    if v:
                        xs.append(a_db)
                        med.append(100 * np.median(v))
                        lo.append(100 * np.min(v))
                        hi.append(100 * np.max(v))
                ax.plot(xs, med, "-o", ms=3, color=colours[w],
                        label=f"{window_label(w, method)}: median over worlds")
                ax.fill_between(xs, lo, hi, color=colours[w], alpha=0.12)
                if key == "within":
                    tx, ty = [], []
                    for a_db in a_arr:
                        v = [t["p_detect"] for t in theory if t["window_s"] == w and t["a_db"] == a_db]
                        if v:
                            tx.append(a_db)
                            ty.append(100 * np.median(v))
                    ax.plot(tx, ty, "--", color=colours[w], lw=1.5,
                            label=f"{w:g} s: theory, P(one update's peak > threshold)")  # noqa: E501
            ax.set_ylim(-3, 103)
            ax.grid(alpha=0.3)
            ax.set_ylabel("share of updates (%)")
            what = "within 5 mm of the true distance" if key == "within" else "confidently wrong (> 5 cm off)"
            ax.set_title(f"{method} method: {what}", fontsize=11)
            if mi == 1:
                ax.set_xlabel("reflection ratio a = R s / (s + 2 d)  (dB)")
        ax = axes[mi, 2]
        w = 0.5 if 0.5 in windows else windows[0]
        families = []
        for wd in world_list:
            if wd.family not in families:
                families.append(wd.family)
        cmap = plt.get_cmap("tab10")
        for fi, fam in enumerate(families):
            xs, ys = [], []
            for a_db in a_arr:
                v = [x["within"] for x in rows if x["method"] == method and x["window_s"] == w
                     and x["a_db"] == a_db and x["family"] == fam]
                if v:
                    xs.append(a_db)
                    ys.append(100 * np.median(v))
            ax.plot(xs, ys, "-o", ms=3, color=cmap(fi), label=fam)
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.set_ylabel("share within 5 mm (%)")
        ax.set_title(f"{method}, {w:g} s window: within 5 mm, median per family", fontsize=11)
        if mi == 1:
            ax.set_xlabel("reflection ratio a (dB)")
        ax.legend(fontsize=8, loc="best")
    axes[0, 0].legend(fontsize=7.5, loc="lower right")
    axes[0, 1].legend(fontsize=7.5, loc="upper left")
    for ax in axes.ravel():
        ax.set_xlim(a_arr.min() - 0.5, a_arr.max() + 0.5)
    fig.suptitle(f"Wall detection against the reflection ratio, {len(world_list)} simulated worlds at 44.1 kHz\n"
                 "solid: median over the worlds that reach each a; shading: min-max; dashed: theoretical "
                 "probability that one update's ripple peak crosses the default method's threshold",
                 fontsize=11.5)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 worlds, 5 ratios, shorter recordings")
    ap.add_argument("--no-real", action="store_true", help="skip the real-recording cases")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    log = lambda msg: print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)
    quick = args.quick
    world_list = worlds(quick)
    a_levels = A_LEVELS_QUICK_DB if quick else A_LEVELS_DB
    windows = WINDOWS_S
    seconds = {"cal": 4.0, "test": 3.0, "nowall": 4.0} if quick else {"cal": 6.0, "test": 5.0, "nowall": NOWALL_S}
    rows, theory, nowall = [], [], []
    for i, wd in enumerate(world_list):
        r, t, n = run_world(wd, i, a_levels, windows, seconds, log)
        rows += r
        theory += t
        nowall += n
        log(f"world {i + 1}/{len(world_list)} '{wd.name}' done ({len({x['a_db'] for x in r})} ratios)")
    real = [] if args.no_real else run_real(quick, log)
    elapsed = time.perf_counter() - t0
    body = summarise(rows, theory, nowall, real, world_list, a_levels, windows, elapsed, quick)
    cmd = "nice -n 10 python benchmarks/bench_detection.py" + (" --quick" if quick else "")
    path = resultfile.write("detection", "Detection sensitivity against the reflection ratio", body, cmd)
    plot(rows, theory, world_list, a_levels, windows, PNG)
    log(f"wrote {path} and {PNG}")
    print(body)


if __name__ == "__main__":
    main()
