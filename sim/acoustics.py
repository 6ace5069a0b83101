"""Motor-propeller noise and its propagation to one microphone near a wall.

Model
-----
* **Source** (:class:`MotorPropSource`): the whole vehicle is one effective point
  source. Its pressure at the microphone (direct path, gain 1) is the sum of

  - blade-pass harmonics ``k * n_blades * rpm / 60`` and motor electrical lines
    ``m * pole_pairs * rpm / 60`` of every rotor. Each rotor runs at a slightly
    different rpm (``rotor_rpm_spread``) plus a slow random wander (``rpm_jitter``,
    low-passed white noise), so its lines drift and high harmonics smear. A rotor's
    tonal signal is one periodic waveform of its shaft angle, read from a
    band-limited wavetable whose highest order follows the shaft rate (lines that
    would pass Nyquist fade out instead of aliasing);
  - broadband noise: independent white noises through a bank of half-octave
    band-pass filters, mixed with per-sample gains so that the spectrum follows
    ``broadband_tilt_db_per_octave`` plus a hump whose centre is a fixed multiple of
    the blade-pass frequency; level and shape therefore move smoothly with duty;
  - ESC PWM whine at the fixed frequency ``pwm_frequency_hz`` (and its third
    harmonic), independent of rpm.

  The overall RMS is ``level_at_half_duty_dbfs`` at duty 0.5 and changes by
  ``level_exponent_db_per_decade_rpm`` per decade of rpm (silence at duty 0).
* **Propagation** (:class:`AcousticWorld`): image sources with 1/r spreading and
  real, frequency-independent reflection coefficients. With ``s`` the source's
  axial distance behind the microphone, ``h`` its lateral offset, ``d`` the
  microphone-to-wall distance and ``H`` the common height of microphone and source
  above an optional floor::

      direct      r_d  = sqrt(s^2 + h^2)                       gain 1 (normalised)
      wall        r_w  = sqrt((s + 2 d)^2 + h^2)               gain R   r_d / r_w
      floor       r_f  = sqrt(r_d^2 + (2 H)^2)                 gain R_f r_d / r_f
      wall+floor  r_wf = sqrt(r_w^2 + (2 H)^2)                 gain R R_f r_d / r_wf

  each delayed by ``(r - r_d) / c`` after the direct sound. The floor formulas are
  exact for a horizontal floor, a vertical wall and microphone and source at the
  same height; higher-order images (wall-floor-wall, ...) are neglected. Delays and
  gains follow ``distance_m`` and the height ``H`` sample by sample through a
  Kaiser-windowed-sinc fractional delay, evaluated at the reception time. ``H`` is
  :attr:`Geometry.floor_height_m` (fixed, or ``None`` for no floor) unless
  :meth:`AcousticWorld.render` is given a (per-sample) ``floor_height_m``: a vehicle
  that climbs or descends moves its floor reflection without clicks, as a moving
  wall does. A floor reflection coefficient of 0.6 (the default) is a concrete or
  wooden floor heard by an omnidirectional microphone at the rotors' height.
* **Microphone**: white self-noise at ``mic_noise_dbfs`` RMS, clipping to [-1, 1]
  and optional 16-bit quantisation.

Levels are in dBFS as RMS relative to full scale 1.0 (a full-scale square wave is
0 dBFS). Everything is streaming: the classes keep phases, filter states, noise
streams and a history of source samples, so rendering block by block gives the
same samples as one call with the same seed.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from os import PathLike
from typing import Callable

import numpy as np
import scipy.io.wavfile
import scipy.signal
import scipy.special

from companion.estimation.physics import speed_of_sound_m_s

logger = logging.getLogger(__name__)

__all__ = [
    "SPEED_OF_SOUND_20C_M_S",
    "SourceParams",
    "Geometry",
    "MotorPropSource",
    "AcousticWorld",
    "render_recording",
    "write_wav",
    "image_path_gain_delay",
    "floor_image_gain_delay",
    "interpolate_at",
    "fractional_delay",
    "FRACTIONAL_DELAY_TAPS",
    "TONAL_REFERENCE_BANDWIDTH_HZ",
]


#: Speed of sound at 20 °C, m/s (343.2; the estimator's formula,
#: :func:`companion.estimation.physics.speed_of_sound_m_s`).
SPEED_OF_SOUND_20C_M_S = speed_of_sound_m_s(20.0)

#: Length of the fractional-delay interpolation kernel (even). The kernel needs
#: ``FRACTIONAL_DELAY_TAPS // 2`` samples on either side of the read position.
FRACTIONAL_DELAY_TAPS = 32

#: Bandwidth in which the tonal levels of :class:`SourceParams` are compared with
#: the broadband noise: one bin of a 1024-point FFT at 44.1 kHz (the paper's
#: analysis), fixed so that the sound does not depend on the sample rate.
TONAL_REFERENCE_BANDWIDTH_HZ = 44100.0 / 1024.0

# Kaiser beta of the fractional-delay kernel: with 32 taps, beta = 7 keeps the
# magnitude within 0.002 dB up to 0.4 fs and -0.4 dB at 0.45 fs for the worst
# (half-sample) phase; larger beta droops earlier, smaller beta ripples.
_KAISER_BETA = 7.0
# Kernel phases tabulated per sample; linear interpolation between them leaves
# errors near -110 dB, well under the 16-bit floor.
_KERNEL_OVERSAMPLING = 1024
# Samples per shaft revolution in the tonal wavetable (orders <= ~100 are in it,
# so linear interpolation errors are ~(pi * 100 / 16384)**2 / 2 ~ -85 dB of the
# highest, weakest, harmonic).
_WAVETABLE_SIZE = 16384
# Lines fade out between cap and the next order so that nothing aliases.
_TONE_CAP_FRACTION_OF_NYQUIST = 0.9
# Duty grid for tabulated per-duty quantities (band gains, PWM level, total power).
_DUTY_GRID = np.linspace(0.0, 1.0, 1025)
# Shape functions need a positive blade-pass frequency even at duty 0 (where the
# level is zero anyway).
_MIN_RPM = 1.0
_BAND_LOWEST_CENTRE_HZ = 50.0
_BAND_SPACING_OCTAVES = 0.5
_BAND_UPPER_EDGE_FRACTION_OF_FS = 0.49
# Internal block length: bounds the (block, taps) and (block, bands) work arrays.
_CHUNK_SAMPLES = 32768
# Walls farther than this are refused: the history buffer is sized for them.
_DEFAULT_MAX_DISTANCE_M = 20.0
# Floors farther below than this are refused, for the same reason.
_DEFAULT_MAX_FLOOR_HEIGHT_M = 20.0


# --------------------------------------------------------------------------- params


@dataclass(frozen=True)
class SourceParams:
    """Motor-propeller noise of the whole vehicle as a function of throttle duty.

    Levels ``*_level_db`` of tonal lines are relative to the broadband power in
    :data:`TONAL_REFERENCE_BANDWIDTH_HZ` around the line (roughly what a 1024-point
    spectrum at 44.1 kHz shows as the line's height above the noise floor).

    Attributes
    ----------
    n_rotors : int
        Number of rotors (each one motor and one ESC).
    rotor_rpm_spread : float
        Relative rpm differences between rotors: rotor ``i`` runs at
        ``rpm * (1 + spread * u_i)`` with ``u_i`` evenly spaced in [-1, 1].
    rpm_max : float
        Shaft speed at duty 1, rpm.
    rpm_exponent : float
        ``rpm = rpm_max * duty ** rpm_exponent``.
    n_blades : int
        Blades per propeller; the blade-pass frequency is ``n_blades * rpm / 60`` Hz.
    n_harmonics : int
        Blade-pass harmonics per rotor (those above ~0.9 Nyquist are faded out).
    harmonic_decay_db_per_octave : float
        Fall of the blade-pass (and motor) harmonics with harmonic number, dB/octave.
    tonal_level_db : float
        First blade-pass harmonic (all rotors together) relative to the broadband, dB.
    rpm_jitter : float
        Relative standard deviation of each rotor's slow rpm wander.
    pole_pairs : int
        Motor pole pairs; electrical lines at ``m * pole_pairs * rpm / 60`` Hz.
    motor_level_db : float
        First motor line (all rotors) relative to the broadband at its frequency, dB.
    pwm_frequency_hz : float
        ESC PWM frequency, Hz. Its lines (``f``, ``3 f`` when below Nyquist) do not
        move with rpm.
    pwm_level_db : float
        PWM fundamental relative to the broadband at its frequency, dB.
    broadband_tilt_db_per_octave : float
        Slope of the broadband power spectral density, dB/octave.
    level_at_half_duty_dbfs : float
        Overall RMS of the direct sound at the microphone at duty 0.5, dBFS.
    level_exponent_db_per_decade_rpm : float
        Rise of the overall level with rpm, dB per decade.
    n_motor_harmonics : int
        Motor electrical lines per rotor.
    broadband_hump_db : float
        Height of a broad hump on the broadband spectrum, dB (0 disables it).
    broadband_hump_bpf_ratio : float
        Hump centre as a multiple of the blade-pass frequency, so the spectral shape
        moves with rpm.
    broadband_hump_width_octaves : float
        Gaussian (in log frequency) standard deviation of the hump, octaves.
    rpm_jitter_bandwidth_hz : float
        Cut-off of the 2nd-order Butterworth low-pass that shapes the rpm wander, Hz.
    """

    n_rotors: int = 4
    rotor_rpm_spread: float = 0.015
    rpm_max: float = 22000.0
    rpm_exponent: float = 0.5
    n_blades: int = 2
    n_harmonics: int = 40
    harmonic_decay_db_per_octave: float = 6.0
    tonal_level_db: float = 12.0
    rpm_jitter: float = 0.004
    pole_pairs: int = 7
    motor_level_db: float = 0.0
    pwm_frequency_hz: float = 16000.0
    pwm_level_db: float = 3.0
    broadband_tilt_db_per_octave: float = -3.0
    level_at_half_duty_dbfs: float = -22.0
    level_exponent_db_per_decade_rpm: float = 50.0
    n_motor_harmonics: int = 3
    broadband_hump_db: float = 6.0
    broadband_hump_bpf_ratio: float = 6.0
    broadband_hump_width_octaves: float = 1.0
    rpm_jitter_bandwidth_hz: float = 5.0

    def __post_init__(self) -> None:
        positive_ints = ("n_rotors", "n_blades", "n_harmonics", "pole_pairs")
        for name in positive_ints:
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= 1):
                raise ValueError(f"SourceParams.{name} must be an integer >= 1, got {value!r}")
        if not (isinstance(self.n_motor_harmonics, (int, np.integer)) and self.n_motor_harmonics >= 0):
            raise ValueError(f"SourceParams.n_motor_harmonics must be an integer >= 0, "
                             f"got {self.n_motor_harmonics!r}")
        positive = ("rpm_max", "rpm_exponent", "pwm_frequency_hz", "broadband_hump_bpf_ratio",
                    "broadband_hump_width_octaves", "rpm_jitter_bandwidth_hz")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"SourceParams.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.rotor_rpm_spread < 0.5:
            raise ValueError(f"SourceParams.rotor_rpm_spread must be in [0, 0.5), got {self.rotor_rpm_spread!r}")
        if not 0 <= self.rpm_jitter < 0.1:
            raise ValueError(f"SourceParams.rpm_jitter must be in [0, 0.1), got {self.rpm_jitter!r}")
        finite = ("harmonic_decay_db_per_octave", "tonal_level_db", "motor_level_db", "pwm_level_db",
                  "broadband_tilt_db_per_octave", "level_at_half_duty_dbfs",
                  "level_exponent_db_per_decade_rpm", "broadband_hump_db")
        for name in finite:
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"SourceParams.{name} must be finite, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Geometry:
    """Positions and reflection coefficients of the image-source model.

    The microphone lies between the source and the wall, on the wall normal.

    Attributes
    ----------
    source_axial_m : float
        Acoustic centre of the rotors, this far behind the microphone along the wall
        normal, m.
    source_lateral_m : float
        Lateral offset of the source from the microphone's wall-normal line, m.
    reflection_coefficient : float
        Wall pressure reflection coefficient, real and frequency-independent
        (hard wall ~0.9-1).
    floor_height_m : float or None
        Height of microphone and source above a floor, m; ``None`` for no floor.
    floor_reflection_coefficient : float
        Floor pressure reflection coefficient.
    """

    source_axial_m: float = 0.15
    source_lateral_m: float = 0.0
    reflection_coefficient: float = 0.9
    floor_height_m: float | None = None
    floor_reflection_coefficient: float = 0.6

    def __post_init__(self) -> None:
        if not self.source_axial_m > 0:
            raise ValueError(f"Geometry.source_axial_m must be > 0, got {self.source_axial_m!r}")
        if not math.isfinite(self.source_lateral_m):
            raise ValueError(f"Geometry.source_lateral_m must be finite, got {self.source_lateral_m!r}")
        for name in ("reflection_coefficient", "floor_reflection_coefficient"):
            if not -1.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"Geometry.{name} must be in [-1, 1], got {getattr(self, name)!r}")
        if self.floor_height_m is not None and not (0 < self.floor_height_m < math.inf):
            raise ValueError(f"Geometry.floor_height_m must be > 0 or None, got {self.floor_height_m!r}")

    @property
    def direct_path_m(self) -> float:
        """Source-to-microphone distance ``r_d``, m."""
        return math.hypot(self.source_axial_m, self.source_lateral_m)


def _seed_sequence(seed: int | np.random.SeedSequence | None) -> np.random.SeedSequence:
    if isinstance(seed, np.random.SeedSequence):
        return seed
    return np.random.SeedSequence(seed)


# ------------------------------------------------------------------ fractional delay


@functools.lru_cache(maxsize=None)
def _kernel_table() -> tuple[np.ndarray, np.ndarray]:
    """Kaiser-windowed sinc taps for fractional phases 0, 1/OS, ..., 1.

    Row ``q`` holds the weights of samples ``floor(p) - L/2 + 1 ... floor(p) + L/2``
    for a read position ``p`` with fractional part ``q / OS``.

    Returns
    -------
    table : ndarray, shape (OS + 1, L)
    step : ndarray, shape (OS, L)
        ``table[q + 1] - table[q]``, for linear interpolation between phases.
    """
    taps = FRACTIONAL_DELAY_TAPS
    half = taps // 2
    frac = np.arange(_KERNEL_OVERSAMPLING + 1)[:, None] / _KERNEL_OVERSAMPLING
    # t = p - m: distance from the read position to each tap's sample.
    t = frac + (half - 1) - np.arange(taps)[None, :]
    window = scipy.special.i0(_KAISER_BETA * np.sqrt(np.clip(1.0 - (t / half) ** 2, 0.0, None)))
    table = np.sinc(t) * window / scipy.special.i0(_KAISER_BETA)
    # Unit DC gain at every phase, so slow signals pass exactly and the reflection
    # gain is the geometric one.
    table /= table.sum(axis=1, keepdims=True)
    table.setflags(write=False)
    step = np.diff(table, axis=0)
    step.setflags(write=False)
    return table, step


def interpolate_at(signal: np.ndarray, position_samples: np.ndarray) -> np.ndarray:
    """Band-limited value of a sampled signal at fractional sample positions.

    Kaiser-windowed sinc interpolation with :data:`FRACTIONAL_DELAY_TAPS` taps
    (beta 7, flat within 0.002 dB to 0.4 fs). Samples outside ``signal`` count as 0.
    The result at each position depends only on that position and the signal, so
    splitting the positions into blocks gives identical values.

    Parameters
    ----------
    signal : ndarray, shape (m,)
        Samples ``x[0 .. m-1]``.
    position_samples : ndarray, shape (n,)
        Read positions in samples (``2.5`` is halfway between ``x[2]`` and ``x[3]``);
        must be finite.

    Returns
    -------
    ndarray, shape (n,), float64
    """
    signal = np.asarray(signal, dtype=float)
    position = np.asarray(position_samples, dtype=float)
    if signal.ndim != 1 or position.ndim != 1:
        raise ValueError("interpolate_at expects 1-D signal and positions")
    if not np.all(np.isfinite(position)):
        raise ValueError("interpolate_at: positions must be finite")
    half = FRACTIONAL_DELAY_TAPS // 2
    out = np.zeros(position.shape)
    if position.size == 0 or signal.size == 0:
        return out
    # Positions whose kernel misses the signal entirely read only padding zeros;
    # clamping them there keeps every index inside the padded array.
    position = np.clip(position, -half - 2.0, signal.size - 1.0 + half + 2.0)
    pad = FRACTIONAL_DELAY_TAPS + 2
    padded = np.concatenate([np.zeros(pad), signal, np.zeros(pad)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, FRACTIONAL_DELAY_TAPS)
    table, step = _kernel_table()
    for start in range(0, position.size, _CHUNK_SAMPLES):
        p = position[start:start + _CHUNK_SAMPLES]
        base = np.floor(p)
        phase = (p - base) * _KERNEL_OVERSAMPLING
        row = np.minimum(phase.astype(np.intp), _KERNEL_OVERSAMPLING - 1)
        alpha = (phase - row)[:, None]
        weights = table[row] + alpha * step[row]
        # First tap reads x[floor(p) - half + 1], which is padded[floor(p) - half + 1 + pad].
        first = base.astype(np.intp) - half + 1 + pad
        out[start:start + p.size] = np.einsum("ij,ij->i", weights, windows[first])
    return out


def fractional_delay(x: np.ndarray, delay_samples) -> np.ndarray:
    """Delay a signal by a (time-varying) fractional number of samples.

    ``y[n] = x(n - delay[n])`` with band-limited interpolation
    (:func:`interpolate_at`); ``x`` is taken as 0 before its start and after its end.

    Parameters
    ----------
    x : ndarray, shape (n,)
        Input samples.
    delay_samples : float or ndarray, shape (n,)
        Delay of each output sample, in samples (may be negative or time-varying).

    Returns
    -------
    ndarray, shape (n,), float64
    """
    x = np.asarray(x, dtype=float)
    delay = np.broadcast_to(np.asarray(delay_samples, dtype=float), x.shape)
    return interpolate_at(x, np.arange(x.size) - delay)


def image_path_gain_delay(distance_m, geometry: Geometry = Geometry(),
                          speed_of_sound_m_s: float = SPEED_OF_SOUND_20C_M_S,
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Gain and extra delay of the wall image relative to the direct sound.

    ``r_w = sqrt((s + 2 d)^2 + h^2)``, gain ``R * r_d / r_w``, delay
    ``(r_w - r_d) / c`` (``2 d / c`` when ``h = 0``). Infinite distance means no
    wall: gain 0, delay 0.

    Parameters
    ----------
    distance_m : float or ndarray, shape (n,)
        Microphone-to-wall distance, m (>= 0, or ``inf``).
    geometry : Geometry
    speed_of_sound_m_s : float

    Returns
    -------
    gain : ndarray, shape like ``distance_m``
        Amplitude ratio reflection / direct.
    delay_s : ndarray, shape like ``distance_m``
        Arrival after the direct sound, s.
    """
    d = np.asarray(distance_m, dtype=float)
    if np.any(np.isnan(d)) or np.any(d < 0):
        raise ValueError("distance_m must be >= 0 (or inf for no wall); got NaN or a negative value")
    wall = np.isfinite(d)
    r_d = geometry.direct_path_m
    r_w = np.hypot(geometry.source_axial_m + 2.0 * np.where(wall, d, 0.0), geometry.source_lateral_m)
    gain = np.where(wall, geometry.reflection_coefficient * r_d / r_w, 0.0)
    delay_s = np.where(wall, (r_w - r_d) / speed_of_sound_m_s, 0.0)
    return gain, delay_s


def floor_image_gain_delay(floor_height_m, geometry: Geometry = Geometry(),
                           speed_of_sound_m_s: float = SPEED_OF_SOUND_20C_M_S,
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Gain and extra delay of the floor image relative to the direct sound.

    ``r_f = sqrt(r_d^2 + (2 H)^2)``, gain ``R_f * r_d / r_f``, delay ``(r_f - r_d) / c``
    (microphone and source both ``H`` above the floor). Infinite height means no floor:
    gain 0, delay 0.

    Parameters
    ----------
    floor_height_m : float or ndarray, shape (n,)
        Height above the floor, m (> 0, or ``inf``).
    geometry : Geometry
        Its source position and ``floor_reflection_coefficient`` (its own
        ``floor_height_m`` is not used).
    speed_of_sound_m_s : float

    Returns
    -------
    gain : ndarray, shape like ``floor_height_m``
    delay_s : ndarray, shape like ``floor_height_m``
    """
    h = np.asarray(floor_height_m, dtype=float)
    if np.any(np.isnan(h)) or np.any(h <= 0):
        raise ValueError("floor_height_m must be > 0 (or inf for no floor); got NaN or a value <= 0")
    floor = np.isfinite(h)
    r_d = geometry.direct_path_m
    r_f = np.hypot(r_d, 2.0 * np.where(floor, h, 0.0))
    gain = np.where(floor, geometry.floor_reflection_coefficient * r_d / r_f, 0.0)
    delay_s = np.where(floor, (r_f - r_d) / speed_of_sound_m_s, 0.0)
    return gain, delay_s


# ----------------------------------------------------------------------------- source


def _validate_duty(duty: np.ndarray) -> np.ndarray:
    duty = np.asarray(duty, dtype=float)
    if duty.ndim != 1:
        raise ValueError(f"duty must have shape (n,), got shape {duty.shape}")
    if not np.all((duty >= 0.0) & (duty <= 1.0)):
        raise ValueError("duty must be in [0, 1] (and not NaN)")
    return duty


class MotorPropSource:
    """Streaming synthesiser of the vehicle's motor-propeller noise.

    :meth:`generate` continues phases, filter states and noise streams across
    calls, so generating 10 blocks gives the same samples as one call of the same
    total length with the same seed.

    Parameters
    ----------
    sample_rate_hz : float
        Sample rate, Hz (>= 4000).
    params : SourceParams
    seed : int, numpy.random.SeedSequence or None
        Seed of all random streams (``None``: fresh entropy).

    Attributes
    ----------
    sample_rate_hz : float
    params : SourceParams
    """

    def __init__(self, sample_rate_hz: float, params: SourceParams = SourceParams(),
                 seed: int | np.random.SeedSequence | None = 0) -> None:
        if not sample_rate_hz >= 4000.0:
            raise ValueError(f"sample_rate_hz must be >= 4000, got {sample_rate_hz!r}")
        self.sample_rate_hz = float(sample_rate_hz)
        self.params = params
        bank_seed, jitter_seed, phase_seed = _seed_sequence(seed).spawn(3)
        self._rng_bank = np.random.default_rng(bank_seed)
        self._rng_jitter = np.random.default_rng(jitter_seed)
        rng_phase = np.random.default_rng(phase_seed)
        self._n_done = 0
        self._setup_bank()
        self._setup_tones(rng_phase)
        self._setup_jitter()
        self._setup_pwm(rng_phase)
        self._setup_power_table()

    # -- set-up ---------------------------------------------------------------------

    def _spectrum_db(self, f_hz: np.ndarray, bpf_hz: np.ndarray) -> np.ndarray:
        """Unit-scale broadband PSD shape in dB at ``f_hz`` for blade-pass ``bpf_hz``.

        Both the tilt and the hump are functions of ``f / bpf`` only, so the spectrum
        keeps its shape in shaft orders while it slides up with rpm.
        """
        p = self.params
        octaves = np.log2(f_hz / bpf_hz)
        hump_octaves = octaves - math.log2(p.broadband_hump_bpf_ratio)
        return (p.broadband_tilt_db_per_octave * octaves
                + p.broadband_hump_db * np.exp(-0.5 * (hump_octaves / p.broadband_hump_width_octaves) ** 2))

    def _nominal_bpf_hz(self, duty: np.ndarray) -> np.ndarray:
        p = self.params
        rpm = np.maximum(p.rpm_max * duty ** p.rpm_exponent, _MIN_RPM)
        return p.n_blades * rpm / 60.0

    def _setup_bank(self) -> None:
        fs = self.sample_rate_hz
        ratio = 2.0 ** (_BAND_SPACING_OCTAVES / 2.0)
        n_max = int(np.floor(np.log2(_BAND_UPPER_EDGE_FRACTION_OF_FS * fs / ratio / _BAND_LOWEST_CENTRE_HZ)
                             / _BAND_SPACING_OCTAVES))
        centres = _BAND_LOWEST_CENTRE_HZ * 2.0 ** (_BAND_SPACING_OCTAVES * np.arange(n_max + 1))
        self._band_centres_hz = centres
        self._band_ba = [scipy.signal.butter(1, [fc / ratio, fc * ratio], "bandpass", fs=fs)
                         for fc in centres]
        # Variance of each band's output for unit white input (Parseval on a long
        # impulse response: the lowest band rings for ~10 ms).
        impulse = np.zeros(int(fs))
        impulse[0] = 1.0
        self._band_var = np.array([np.sum(scipy.signal.lfilter(b, a, impulse) ** 2) for b, a in self._band_ba])
        # Normalise the bank so that sum_b g_b^2 |H_b(f)|^2 * 2/fs ~ S(f): the summed
        # power response of the overlapping bands is flat within ~1 dB in the interior.
        f_check = np.geomspace(4.0 * _BAND_LOWEST_CENTRE_HZ, 0.3 * fs, 256)
        summed = np.zeros_like(f_check)
        for b, a in self._band_ba:
            _, h = scipy.signal.freqz(b, a, worN=f_check, fs=fs)
            summed += np.abs(h) ** 2
        bank_power_gain = float(np.mean(summed))
        bpf = self._nominal_bpf_hz(_DUTY_GRID)
        shape_db = self._spectrum_db(centres[:, None], bpf[None, :])
        # (bands, duty grid): unit-scale amplitude of each band's white noise.
        self._band_gain_table = np.sqrt(10.0 ** (shape_db / 10.0) * fs / (2.0 * bank_power_gain))
        self._band_zi = np.zeros((centres.size, 2))
        # Run the bank briefly so that it starts in steady state, not from rest.
        warm = self._rng_bank.standard_normal((int(0.1 * fs), centres.size))
        for i, (b, a) in enumerate(self._band_ba):
            _, self._band_zi[i] = scipy.signal.lfilter(b, a, warm[:, i], zi=self._band_zi[i])

    def _setup_tones(self, rng: np.random.Generator) -> None:
        p = self.params
        ref_db = self._spectrum_db(np.float64(p.n_blades), np.float64(p.n_blades))  # S at the BPF itself
        components: dict[int, list[tuple[float, float]]] = {}
        # Blade-pass harmonic k is shaft order k * n_blades; all rotors together have
        # power 10^(L/10) * S(bpf) * B_ref, shared equally by the rotors.
        for k in range(1, p.n_harmonics + 1):
            level_db = p.tonal_level_db - p.harmonic_decay_db_per_octave * math.log2(k) + ref_db
            power = 10.0 ** (level_db / 10.0) * TONAL_REFERENCE_BANDWIDTH_HZ / p.n_rotors
            components.setdefault(k * p.n_blades, []).append((math.sqrt(2.0 * power), rng.uniform(0, 2 * np.pi)))
        for m in range(1, p.n_motor_harmonics + 1):
            order = m * p.pole_pairs
            local_db = self._spectrum_db(np.float64(order), np.float64(p.n_blades))
            level_db = p.motor_level_db - p.harmonic_decay_db_per_octave * math.log2(m) + local_db
            power = 10.0 ** (level_db / 10.0) * TONAL_REFERENCE_BANDWIDTH_HZ / p.n_rotors
            components.setdefault(order, []).append((math.sqrt(2.0 * power), rng.uniform(0, 2 * np.pi)))
        orders = np.array(sorted(components), dtype=float)
        angle = 2.0 * np.pi * np.arange(_WAVETABLE_SIZE + 1) / _WAVETABLE_SIZE
        rows = np.zeros((orders.size, _WAVETABLE_SIZE + 1))
        for i, order in enumerate(orders):
            for amplitude, phase in components[int(order)]:
                rows[i] += amplitude * np.sin(order * angle + phase)
        # Table j holds the first j orders; reading between tables j and j+1 fades
        # order j+1 in or out, so a line never jumps on or off.
        self._tone_orders = orders
        self._tone_fade_x = np.concatenate([[0.0], orders])
        self._tone_fade_y = np.arange(orders.size + 1, dtype=float)
        self._tone_table = np.concatenate([np.zeros((1, rows.shape[1])), np.cumsum(rows, axis=0)]).ravel()
        self._tone_row_power = np.mean(rows[:, :-1] ** 2, axis=1)
        self._tone_cap_hz = _TONE_CAP_FRACTION_OF_NYQUIST * self.sample_rate_hz / 2.0
        self._shaft_phase_cycles = rng.uniform(0.0, 1.0, p.n_rotors)
        self._rotor_factor = 1.0 + p.rotor_rpm_spread * (
            np.linspace(-1.0, 1.0, p.n_rotors) if p.n_rotors > 1 else np.zeros(1))

    def _setup_jitter(self) -> None:
        p = self.params
        fs = self.sample_rate_hz
        self._jitter_sos = scipy.signal.butter(2, p.rpm_jitter_bandwidth_hz, fs=fs, output="sos")
        impulse = np.zeros(int(4.0 * fs / p.rpm_jitter_bandwidth_hz))
        impulse[0] = 1.0
        unit_std = math.sqrt(np.sum(scipy.signal.sosfilt(self._jitter_sos, impulse) ** 2))
        self._jitter_scale = p.rpm_jitter / unit_std
        self._jitter_zi = np.zeros((self._jitter_sos.shape[0], 2, p.n_rotors))
        warm = self._rng_jitter.standard_normal((impulse.size, p.n_rotors))
        _, self._jitter_zi = scipy.signal.sosfilt(self._jitter_sos, warm, axis=0, zi=self._jitter_zi)

    def _setup_pwm(self, rng: np.random.Generator) -> None:
        p = self.params
        nyquist_hz = self.sample_rate_hz / 2.0
        bpf = self._nominal_bpf_hz(_DUTY_GRID)
        lines = []
        # A square-ish PWM current has odd harmonics falling as 1/n.
        for harmonic in (1, 3):
            f_hz = harmonic * p.pwm_frequency_hz
            if f_hz >= nyquist_hz:
                continue
            level_db = p.pwm_level_db + 20.0 * math.log10(1.0 / harmonic) + self._spectrum_db(np.float64(f_hz), bpf)
            amplitude = np.sqrt(2.0 * 10.0 ** (level_db / 10.0) * TONAL_REFERENCE_BANDWIDTH_HZ)
            lines.append((f_hz / self.sample_rate_hz, rng.uniform(0.0, 1.0), amplitude))
        self._pwm_lines = lines  # (cycles per sample, phase in cycles, amplitude per duty grid)

    def _tone_fade_power(self, f_shaft_hz: np.ndarray) -> np.ndarray:
        """Power of one rotor's tonal waveform at shaft rate ``f_shaft_hz`` (unit scale)."""
        index = self._fade_index(f_shaft_hz)
        j = np.minimum(np.floor(index).astype(np.intp), self._tone_orders.size - 1)
        frac = index - j
        cumulative = np.concatenate([[0.0], np.cumsum(self._tone_row_power)])
        return cumulative[j] + frac ** 2 * self._tone_row_power[j]

    def _fade_index(self, f_shaft_hz: np.ndarray) -> np.ndarray:
        # Highest allowed (fractional) shaft order; inf at standstill.
        max_order = np.divide(self._tone_cap_hz, f_shaft_hz, out=np.full(f_shaft_hz.shape, np.inf),
                              where=f_shaft_hz > 0)
        return np.interp(max_order, self._tone_fade_x, self._tone_fade_y)

    def _setup_power_table(self) -> None:
        p = self.params
        broadband = np.sum(self._band_gain_table ** 2 * self._band_var[:, None], axis=0)
        f_shaft = self._nominal_bpf_hz(_DUTY_GRID) / p.n_blades
        tones = p.n_rotors * self._tone_fade_power(f_shaft)
        pwm = sum(0.5 * amplitude ** 2 for _, _, amplitude in self._pwm_lines)
        self._log_unit_power_table = np.log(broadband + tones + pwm)

    # -- synthesis -------------------------------------------------------------------

    def _scale(self, duty: np.ndarray) -> np.ndarray:
        """Per-sample factor from unit-scale components to the target level."""
        p = self.params
        # Target power 10^(L_half/10) * (rpm / rpm_half)^(E/10) with rpm ~ duty^exponent.
        target_power = 10.0 ** (p.level_at_half_duty_dbfs / 10.0) * (2.0 * duty) ** (
            p.rpm_exponent * p.level_exponent_db_per_decade_rpm / 10.0)
        unit_power = np.exp(np.interp(duty, _DUTY_GRID, self._log_unit_power_table))
        return np.sqrt(target_power / unit_power)

    def _broadband(self, duty: np.ndarray) -> np.ndarray:
        n = duty.size
        noise = self._rng_bank.standard_normal((n, self._band_centres_hz.size))
        position = duty * (_DUTY_GRID.size - 1)
        lo = np.minimum(position.astype(np.intp), _DUTY_GRID.size - 2)
        frac = position - lo
        gains = self._band_gain_table[:, lo] * (1.0 - frac) + self._band_gain_table[:, lo + 1] * frac
        out = np.zeros(n)
        for i, (b, a) in enumerate(self._band_ba):
            band, self._band_zi[i] = scipy.signal.lfilter(b, a, noise[:, i], zi=self._band_zi[i])
            out += gains[i] * band
        return out

    def _tones(self, duty: np.ndarray) -> np.ndarray:
        p = self.params
        n = duty.size
        fs = self.sample_rate_hz
        wander, self._jitter_zi = scipy.signal.sosfilt(
            self._jitter_sos, self._rng_jitter.standard_normal((n, p.n_rotors)), axis=0, zi=self._jitter_zi)
        f_nominal_hz = p.rpm_max * duty ** p.rpm_exponent / 60.0
        f_shaft_hz = f_nominal_hz[:, None] * self._rotor_factor[None, :] * (1.0 + self._jitter_scale * wander)
        # Phase = running sum of f/fs continued from the previous call. Keeping it
        # unwrapped makes block and one-shot sums bit-identical; the rounding of an
        # hour's sum (~1e-6 cycle) is negligible even at order 80.
        increments = np.concatenate([self._shaft_phase_cycles[None, :], f_shaft_hz / fs])
        phase = np.cumsum(increments, axis=0)[1:]
        self._shaft_phase_cycles = phase[-1].copy()
        position = (phase - np.floor(phase)) * _WAVETABLE_SIZE
        column = np.minimum(position.astype(np.intp), _WAVETABLE_SIZE - 1)
        col_frac = position - column
        index = self._fade_index(f_shaft_hz)
        table_row = np.minimum(np.floor(index).astype(np.intp), self._tone_orders.size - 1)
        row_frac = index - table_row
        width = _WAVETABLE_SIZE + 1
        flat = self._tone_table
        k = table_row * width + column
        lower = flat[k] + col_frac * (flat[k + 1] - flat[k])
        k += width
        upper = flat[k] + col_frac * (flat[k + 1] - flat[k])
        return np.sum(lower + row_frac * (upper - lower), axis=1)

    def _pwm(self, duty: np.ndarray) -> np.ndarray:
        out = np.zeros(duty.size)
        if not self._pwm_lines:
            return out
        sample_index = self._n_done + np.arange(duty.size, dtype=np.float64)
        for cycles_per_sample, phase0, amplitude_table in self._pwm_lines:
            cycles = sample_index * cycles_per_sample + phase0
            out += np.interp(duty, _DUTY_GRID, amplitude_table) * np.sin(2.0 * np.pi * (cycles - np.floor(cycles)))
        return out

    def generate(self, duty: np.ndarray) -> np.ndarray:
        """Synthesise the next ``n`` samples of source pressure.

        Parameters
        ----------
        duty : ndarray, shape (n,)
            Throttle duty of every sample, in [0, 1]. rpm, level and spectral shape
            follow it sample by sample (phases stay continuous through ramps).

        Returns
        -------
        ndarray, shape (n,), float64
            Pressure at the microphone via the direct path, full-scale units.
        """
        duty = _validate_duty(duty)
        out = np.empty(duty.size)
        for start in range(0, duty.size, _CHUNK_SAMPLES):
            d = duty[start:start + _CHUNK_SAMPLES]
            out[start:start + d.size] = self._scale(d) * (self._broadband(d) + self._tones(d) + self._pwm(d))
            self._n_done += d.size
        return out


# ------------------------------------------------------------------------------ world


class AcousticWorld:
    """Source, image-source propagation and microphone, rendered block by block.

    The output is normalised so that the direct path has gain 1 and arrives
    :attr:`latency_samples` after the source sample (a fixed integer delay, so the
    fractional-delay kernel of a reflection never needs future source samples).
    Reflections (wall, floor, wall+floor) follow :func:`image_path_gain_delay` and
    the module docstring. Calls continue the previous one: with the same seed,
    rendering in blocks equals rendering in one call (to ~1e-12 before
    quantisation).

    Parameters
    ----------
    sample_rate_hz : float
        Sample rate, Hz.
    source : SourceParams
    geometry : Geometry
    temperature_c : float
        Air temperature, °C (sets the speed of sound).
    mic_noise_dbfs : float
        RMS of the microphone's white self-noise, dBFS (``-inf`` for none).
    quantize_16bit : bool
        Round the output to multiples of 1/32768.
    seed : int or None
        Seed; the source uses the same seed as ``MotorPropSource(seed=seed)``.
    max_distance_m : float
        Largest wall distance accepted (sizes the delay history).
    max_floor_height_m : float
        Largest floor height accepted by :meth:`render` (sizes the delay history).

    Attributes
    ----------
    sample_rate_hz : float
    speed_of_sound_m_s : float
    geometry : Geometry
    source : MotorPropSource
    latency_samples : int
    """

    def __init__(self, sample_rate_hz: float, source: SourceParams = SourceParams(),
                 geometry: Geometry = Geometry(), temperature_c: float = 20.0,
                 mic_noise_dbfs: float = -75.0, quantize_16bit: bool = True,
                 seed: int | None = 0, max_distance_m: float = _DEFAULT_MAX_DISTANCE_M,
                 max_floor_height_m: float = _DEFAULT_MAX_FLOOR_HEIGHT_M) -> None:
        if not max_distance_m > 0:
            raise ValueError(f"max_distance_m must be > 0, got {max_distance_m!r}")
        if not max_floor_height_m > 0:
            raise ValueError(f"max_floor_height_m must be > 0, got {max_floor_height_m!r}")
        if math.isnan(mic_noise_dbfs) or mic_noise_dbfs > 0:
            raise ValueError(f"mic_noise_dbfs must be <= 0 dBFS, got {mic_noise_dbfs!r}")
        seeds = _seed_sequence(seed)
        self.source = MotorPropSource(sample_rate_hz, source, seed=seeds)
        self._rng_mic = np.random.default_rng(seeds.spawn(1)[0])
        self.sample_rate_hz = self.source.sample_rate_hz
        self.geometry = geometry
        self.speed_of_sound_m_s = speed_of_sound_m_s(temperature_c)
        self.max_distance_m = float(max_distance_m)
        self.mic_noise_rms = 10.0 ** (mic_noise_dbfs / 20.0)
        self.quantize_16bit = bool(quantize_16bit)
        self.latency_samples = FRACTIONAL_DELAY_TAPS // 2
        r_d = geometry.direct_path_m
        if geometry.floor_height_m is not None:
            max_floor_height_m = max(float(max_floor_height_m), geometry.floor_height_m)
        self.max_floor_height_m = float(max_floor_height_m)
        # Sized for the longest path a render may ask for (the wall+floor image of the
        # farthest wall over the highest floor), whether or not there is a floor now: a
        # larger history changes no sample, so blocks still equal one call.
        longest_path_m = math.hypot(geometry.source_axial_m + 2.0 * self.max_distance_m, geometry.source_lateral_m)
        longest_path_m = math.hypot(longest_path_m, 2.0 * self.max_floor_height_m)
        max_delay = (longest_path_m - r_d) / self.speed_of_sound_m_s * self.sample_rate_hz
        self._history = np.zeros(self.latency_samples + int(math.ceil(max_delay)) + FRACTIONAL_DELAY_TAPS)
        self._clip_warned = False

    def render(self, duty, distance_m, n_samples: int | None = None, *,
               floor_height_m=None) -> np.ndarray:
        """Render the next block of microphone samples.

        Parameters
        ----------
        duty : float or ndarray, shape (n,)
            Throttle duty in [0, 1], per sample or constant.
        distance_m : float, ndarray of shape (n,), or None
            Microphone-to-wall distance at each output sample, m; ``np.inf`` or
            ``None`` for no wall (an array may mix finite and ``inf`` values).
        n_samples : int, optional
            Block length; needed when ``duty``, ``distance_m`` (and ``floor_height_m``)
            are all scalars, and must match their length otherwise.
        floor_height_m : float or ndarray of shape (n,), optional
            Height of microphone and source above the floor at each output sample, m
            (> 0, at most ``max_floor_height_m``; ``np.inf`` for no floor). Default: the
            geometry's fixed :attr:`Geometry.floor_height_m` (``None`` there: no floor).

        Returns
        -------
        ndarray, shape (n,), float64
            Microphone signal in [-1, 1] (multiples of 1/32768 when quantising).
        """
        duty_arr = np.asarray(duty, dtype=float)
        dist_arr = np.asarray(np.inf if distance_m is None else distance_m, dtype=float)
        if floor_height_m is None:
            fixed = self.geometry.floor_height_m
            floor_arr = np.asarray(np.inf if fixed is None else fixed, dtype=float)
        else:
            floor_arr = np.asarray(floor_height_m, dtype=float)
        arrays = (duty_arr, dist_arr, floor_arr)
        lengths = {a.shape[0] for a in arrays if a.ndim == 1}
        if any(a.ndim > 1 for a in arrays):
            raise ValueError("duty, distance_m and floor_height_m must be scalars or 1-D arrays")
        if n_samples is not None:
            lengths.add(int(n_samples))
        if not lengths:
            raise ValueError("duty and distance_m are both scalars: pass n_samples")
        if len(lengths) > 1:
            raise ValueError(f"inconsistent block lengths {sorted(lengths)} of duty / distance_m / "
                             f"floor_height_m / n_samples")
        n = lengths.pop()
        if n < 0:
            raise ValueError(f"n_samples must be >= 0, got {n}")
        duty_arr = _validate_duty(np.broadcast_to(duty_arr, (n,)))
        dist_arr = np.broadcast_to(dist_arr, (n,))
        floor_arr = np.broadcast_to(floor_arr, (n,))
        if np.any(np.isfinite(dist_arr) & (dist_arr > self.max_distance_m)):
            raise ValueError(f"distance_m above max_distance_m={self.max_distance_m} m (use inf for no wall)")
        if np.any(np.isnan(floor_arr)) or np.any(floor_arr <= 0.0):
            raise ValueError("floor_height_m must be > 0 (or inf for no floor); got NaN or a value <= 0")
        if np.any(np.isfinite(floor_arr) & (floor_arr > self.max_floor_height_m)):
            raise ValueError(f"floor_height_m above max_floor_height_m={self.max_floor_height_m} m "
                             f"(use inf for no floor)")
        gain, delay_s = image_path_gain_delay(dist_arr, self.geometry, self.speed_of_sound_m_s)
        out = np.empty(n)
        for start in range(0, n, _CHUNK_SAMPLES):
            stop = min(start + _CHUNK_SAMPLES, n)
            out[start:stop] = self._render_chunk(duty_arr[start:stop], dist_arr[start:stop],
                                                 gain[start:stop], delay_s[start:stop], floor_arr[start:stop])
        return self._microphone(out)

    def _render_chunk(self, duty: np.ndarray, distance_m: np.ndarray, wall_gain: np.ndarray,
                      wall_delay_s: np.ndarray, floor_height_m: np.ndarray) -> np.ndarray:
        fs = self.sample_rate_hz
        n = duty.size
        x = self.source.generate(duty)
        buffer = np.concatenate([self._history, x])
        self._history = buffer[buffer.size - self._history.size:]
        # Output sample i hears the direct sound emitted at buffer index now - latency.
        emitted = (buffer.size - n) + np.arange(n) - self.latency_samples
        out = buffer[emitted].copy()
        wall = wall_gain != 0.0
        if np.any(wall):
            out += wall_gain * interpolate_at(buffer, emitted - wall_delay_s * fs)
        g = self.geometry
        floor = np.isfinite(floor_height_m)
        if g.floor_reflection_coefficient != 0.0 and np.any(floor):
            c = self.speed_of_sound_m_s
            r_d = g.direct_path_m
            two_h = 2.0 * np.where(floor, floor_height_m, 0.0)
            floor_gain, floor_delay = floor_image_gain_delay(floor_height_m, g, c)
            out += floor_gain * interpolate_at(buffer, emitted - floor_delay * fs)
            both = wall & floor
            if np.any(both):
                r_w = np.hypot(g.source_axial_m + 2.0 * np.where(both, distance_m, 0.0), g.source_lateral_m)
                r_wf = np.hypot(r_w, two_h)
                gain_wf = np.where(both, g.reflection_coefficient * g.floor_reflection_coefficient * r_d / r_wf,
                                   0.0)
                delay_wf = np.where(both, (r_wf - r_d) / c * fs, 0.0)
                out += gain_wf * interpolate_at(buffer, emitted - delay_wf)
        return out

    def _microphone(self, y: np.ndarray) -> np.ndarray:
        if self.mic_noise_rms > 0.0:
            y = y + self.mic_noise_rms * self._rng_mic.standard_normal(y.size)
        peak = float(np.max(np.abs(y))) if y.size else 0.0
        if peak > 1.0:
            if not self._clip_warned:
                logger.warning("simulated microphone clipped (peak %.3f of full scale); "
                               "lower SourceParams.level_at_half_duty_dbfs", peak)
                self._clip_warned = True
            y = np.clip(y, -1.0, 1.0)
        if self.quantize_16bit:
            y = np.clip(np.round(y * 32768.0), -32768.0, 32767.0) / 32768.0
        return y


def render_recording(sample_rate_hz: float, duration_s: float,
                     duty: float | Callable[[np.ndarray], np.ndarray],
                     distance_m: float | None | Callable[[np.ndarray], np.ndarray], *,
                     source: SourceParams = SourceParams(), geometry: Geometry = Geometry(),
                     temperature_c: float = 20.0, mic_noise_dbfs: float = -75.0,
                     seed: int | None = 0, quantize_16bit: bool = True,
                     floor_height_m: float | None | Callable[[np.ndarray], np.ndarray] = None) -> np.ndarray:
    """Render a whole recording in one go.

    Parameters
    ----------
    sample_rate_hz : float
        Sample rate, Hz.
    duration_s : float
        Length, s (rounded to whole samples).
    duty : float or callable
        Constant duty in [0, 1], or ``duty(t_s) -> ndarray`` evaluated at the sample
        times ``t_s`` (shape (n,), s).
    distance_m : float, None or callable
        Constant microphone-to-wall distance (m; ``inf``/``None`` for no wall) or
        ``distance_m(t_s) -> ndarray``.
    source, geometry, temperature_c, mic_noise_dbfs, seed, quantize_16bit
        As for :class:`AcousticWorld`.
    floor_height_m : float, None or callable
        Height above the floor (m; ``inf`` for none), or ``floor_height_m(t_s) ->
        ndarray``; None (default): the geometry's fixed ``floor_height_m``.

    Returns
    -------
    ndarray, shape (round(duration_s * sample_rate_hz),), float64
    """
    n = int(round(duration_s * float(sample_rate_hz)))
    t_s = np.arange(n) / float(sample_rate_hz)
    duty_values = np.asarray(duty(t_s) if callable(duty) else duty, dtype=float)
    dist_values = distance_m(t_s) if callable(distance_m) else distance_m
    dist_values = np.asarray(np.inf if dist_values is None else dist_values, dtype=float)
    floor_values = None
    max_floor_m = _DEFAULT_MAX_FLOOR_HEIGHT_M
    if floor_height_m is not None:
        floor_values = np.broadcast_to(np.asarray(floor_height_m(t_s) if callable(floor_height_m)
                                                  else floor_height_m, dtype=float), (n,))
        finite = floor_values[np.isfinite(floor_values)]
        if finite.size:
            max_floor_m = max(max_floor_m, float(np.max(finite)))
    world = AcousticWorld(sample_rate_hz, source, geometry, temperature_c=temperature_c,
                          mic_noise_dbfs=mic_noise_dbfs, quantize_16bit=quantize_16bit, seed=seed,
                          max_floor_height_m=max_floor_m)
    return world.render(np.broadcast_to(duty_values, (n,)), np.broadcast_to(dist_values, (n,)),
                        floor_height_m=floor_values)


_WAV_FULL_SCALE = {"int16": 32768.0, "int32": 2147483648.0}


def write_wav(path: str | PathLike, samples: np.ndarray, sample_rate_hz: int, dtype: str = "int16") -> None:
    """Write samples in [-1, 1] to a WAV file with :func:`scipy.io.wavfile.write`.

    Integer formats scale by 2**15 / 2**31 (so multiples of 1/32768 round-trip
    exactly) and saturate at the largest code; ``float32`` stores the values.

    Parameters
    ----------
    path : str or path-like
    samples : ndarray, shape (n,) or (n, channels)
        Float samples, full scale 1.0; values outside [-1, 1] are clipped (logged).
    sample_rate_hz : int
    dtype : {"int16", "int32", "float32"}
    """
    x = np.asarray(samples, dtype=float)
    if x.ndim not in (1, 2):
        raise ValueError(f"samples must have shape (n,) or (n, channels), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("samples contain NaN or inf")
    if int(sample_rate_hz) != sample_rate_hz or sample_rate_hz <= 0:
        raise ValueError(f"sample_rate_hz must be a positive integer, got {sample_rate_hz!r}")
    if x.size and np.max(np.abs(x)) > 1.0:
        logger.warning("write_wav: clipping samples outside [-1, 1] (peak %.3f)", float(np.max(np.abs(x))))
        x = np.clip(x, -1.0, 1.0)
    if dtype == "float32":
        data = x.astype(np.float32)
    elif dtype in _WAV_FULL_SCALE:
        scale = _WAV_FULL_SCALE[dtype]
        info = np.iinfo(dtype)
        data = np.clip(np.round(x * scale), info.min, info.max).astype(dtype)
    else:
        raise ValueError(f"dtype must be 'int16', 'int32' or 'float32', got {dtype!r}")
    scipy.io.wavfile.write(path, int(sample_rate_hz), data)
