"""Vehicles made of separate rotors, and walls that reflect only low frequencies.

:mod:`sim.acoustics` models the whole vehicle as one point source whose rotors run at
evenly spread rpm, and a wall whose reflection coefficient is the same at every
frequency. This module composes its pieces into worlds it cannot render:

* **Separate rotors** (:func:`render_rotor_sources`): every rotor is its own
  single-rotor :class:`~sim.acoustics.MotorPropSource` with its own random streams
  (broadband, rpm jitter) and its own rpm factor ``1 + spread * u_i``, ``u_i`` drawn
  uniformly in [-1, 1] from a *session* seed. A calibration session and a test flight
  with different session seeds therefore have different per-rotor rpm patterns, not
  only different noise. Each ESC's PWM clock is off by a few hundredths of a per cent
  (``PWM_TOLERANCE``) so that the four fixed lines add in power instead of in random
  phase at one frequency. Each rotor is rendered at the vehicle's full level; the
  composition weights them (below) so that the direct sound has the vehicle's level.
* **Rotor positions** (:class:`RotorLayout`): a point source (every rotor at the same
  place, what :mod:`sim.acoustics` assumes) or a quadrotor with four rotors at
  ``(centre + x_i, y_i)`` around the microphone, each with its own direct path and its
  own wall image::

      direct   r_i   = sqrt(a_i^2 + h_i^2)                 amplitude w_i
      image    r_w,i = sqrt((a_i + 2 d)^2 + h_i^2)         amplitude w_i R(f) r_i / r_w,i

  with ``a_i`` the rotor's axial distance behind the microphone (negative: in front
  of it, between microphone and wall), ``h_i`` its lateral distance from the wall
  normal through the microphone, and ``w_i ~ 1 / r_i`` normalised so that the
  rotors' direct powers add up to the vehicle's level (independent sources add in
  power). Every path is delayed by ``(r - min_i r_i) / c``; a wall image therefore
  arrives ``(r_w,i - r_i) / c`` after its own rotor's direct sound.
* **Frequency-dependent walls** (:class:`Wall`): ``R(f) = R |H(f)|^2`` with ``H`` a
  4th-order Butterworth low-pass at ``cutoff_hz``, applied forward and backward
  (zero phase): ``R(f)`` is real, ``R / 2`` (-6 dB) at the cutoff, -48 dB/octave
  above. A real absorber's coefficient is complex; a zero-phase one keeps the image's
  delay exactly the geometric one, so the truth the estimator is scored against is
  the wall's distance and not a filter's group delay.

The microphone (self-noise, clipping, 16-bit quantisation) is as in
:class:`~sim.acoustics.AcousticWorld`. Only static walls and constant throttle are
rendered here (what the detection benchmark needs).

The **reflection ratio** of a world, :func:`reflection_ratio`, is the power-weighted
mean of the rotors' image-to-direct amplitude ratios, ``a = sum_i w_i^2 R r_i /
r_w,i``: the amplitude of the ripple ``2 a cos(2 pi f tau)`` that the rotors' images
leave in the total power spectrum when their delays coincide (for a point source,
``a = R r_d / r_w``, ``R s / (s + 2 d)`` without lateral offset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.optimize
import scipy.signal

from companion.estimation.physics import speed_of_sound_m_s
from sim.acoustics import Geometry, MotorPropSource, SourceParams, fractional_delay

__all__ = ["PWM_TOLERANCE", "RotorLayout", "Wall", "rotor_paths", "reflection_ratio",
           "distance_for_ratio", "rotor_rpm_factors", "render_rotor_sources",
           "lowpass_reflection", "compose_microphone", "render_world"]

#: Relative spread of the ESCs' PWM clocks (each rotor's PWM line sits at
#: ``pwm_frequency_hz * (1 + PWM_TOLERANCE * v_i)``, ``v_i`` in [-1, 1]): 3e-4 puts the
#: four lines of a 16 kHz PWM within ~5 Hz, inside one analysis bin.
PWM_TOLERANCE = 3e-4
#: Order of the Butterworth prototype of a low-pass wall (applied twice: zero phase).
WALL_LOWPASS_ORDER = 4


@dataclass(frozen=True)
class RotorLayout:
    """Where the rotors are, relative to the microphone.

    Attributes
    ----------
    axial_m : tuple of float, length n_rotors
        Each rotor's distance behind the microphone along the wall normal, m
        (negative: in front of the microphone, toward the wall).
    lateral_m : tuple of float, length n_rotors
        Each rotor's distance from the wall normal through the microphone, m (>= 0).
    """

    axial_m: tuple
    lateral_m: tuple

    def __post_init__(self) -> None:
        if len(self.axial_m) != len(self.lateral_m) or not self.axial_m:
            raise ValueError("RotorLayout needs as many lateral as axial positions (>= 1)")
        if any(h < 0 for h in self.lateral_m):
            raise ValueError("RotorLayout.lateral_m must be >= 0")
        if any(math.hypot(a, h) == 0 for a, h in zip(self.axial_m, self.lateral_m)):
            raise ValueError("a rotor sits on the microphone")

    @property
    def n_rotors(self) -> int:
        return len(self.axial_m)

    @classmethod
    def point(cls, source_axial_m: float, source_lateral_m: float = 0.0,
              n_rotors: int = 4) -> "RotorLayout":
        """Every rotor at one place (the one effective source of :mod:`sim.acoustics`)."""
        return cls((float(source_axial_m),) * n_rotors, (float(source_lateral_m),) * n_rotors)

    @classmethod
    def quad(cls, centre_axial_m: float, arm_axial_m: float, arm_lateral_m: float) -> "RotorLayout":
        """Four rotors at ``(centre +- x, +-y)``: the two nearer the wall and the two
        farther, each pair ``y`` to either side of the microphone's axis."""
        ax = (centre_axial_m - arm_axial_m, centre_axial_m - arm_axial_m,
              centre_axial_m + arm_axial_m, centre_axial_m + arm_axial_m)
        return cls(tuple(float(a) for a in ax), (float(arm_lateral_m),) * 4)

    @property
    def centroid(self) -> tuple[float, float]:
        """``(axial, lateral)`` of the rotors' centre, m: the one effective source a
        user would configure (lateral 0 for a symmetric quadrotor)."""
        # The lateral distances are magnitudes: rotors at +-y (a quadrotor) have their
        # centre on the axis; rotors all at one place (a point layout) keep its offset.
        ax = float(np.mean(self.axial_m))
        lat = self.lateral_m
        same_place = len(set(zip(self.axial_m, lat))) == 1
        return ax, (float(lat[0]) if same_place else 0.0)


@dataclass(frozen=True)
class Wall:
    """A wall's pressure reflection coefficient.

    Attributes
    ----------
    reflection_coefficient : float
        ``R`` below the cutoff (real, in (0, 1]).
    cutoff_hz : float or None
        Frequency where the coefficient has fallen to ``R / 2``, Hz; ``None`` for a
        wall that reflects every frequency alike.
    """

    reflection_coefficient: float = 0.85
    cutoff_hz: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.reflection_coefficient <= 1.0:
            raise ValueError(f"Wall.reflection_coefficient must be in (0, 1], got {self.reflection_coefficient!r}")
        if self.cutoff_hz is not None and not self.cutoff_hz > 0:
            raise ValueError(f"Wall.cutoff_hz must be > 0 or None, got {self.cutoff_hz!r}")


def rotor_paths(layout: RotorLayout, distance_m: float | None) -> dict[str, np.ndarray]:
    """Path lengths and geometric gains of every rotor's direct sound and wall image.

    Parameters
    ----------
    layout : RotorLayout
    distance_m : float or None
        Microphone-to-wall distance, m; ``None`` or ``inf`` for no wall.

    Returns
    -------
    dict of ndarray, each of shape (n_rotors,)
        ``direct_m`` (r_i, m), ``image_m`` (r_w,i, m; inf without a wall),
        ``weight`` (w_i, the direct amplitude, ``sum w_i^2 = 1``), ``image_ratio``
        (``r_i / r_w,i``, the image's amplitude per unit reflection coefficient
        relative to its own rotor's direct sound; 0 without a wall).
    """
    a = np.asarray(layout.axial_m, dtype=float)
    h = np.asarray(layout.lateral_m, dtype=float)
    r = np.hypot(a, h)
    inv = 1.0 / r
    weight = inv / math.sqrt(float(np.sum(inv ** 2)))
    if distance_m is None or not math.isfinite(distance_m):
        return {"direct_m": r, "image_m": np.full(r.shape, np.inf), "weight": weight,
                "image_ratio": np.zeros(r.shape)}
    if np.any(a + distance_m <= 0):
        raise ValueError(f"a rotor lies at or beyond the wall at {distance_m} m")
    r_w = np.hypot(a + 2.0 * distance_m, h)
    return {"direct_m": r, "image_m": r_w, "weight": weight, "image_ratio": r / r_w}


def reflection_ratio(layout: RotorLayout, reflection_coefficient: float, distance_m: float) -> float:
    """The world's reflection ratio ``a = sum_i w_i^2 R r_i / r_w,i`` (module docstring).

    Parameters
    ----------
    layout : RotorLayout
    reflection_coefficient : float
        ``R`` (the low-frequency value for a low-pass wall).
    distance_m : float
        Microphone-to-wall distance, m.

    Returns
    -------
    float
        Amplitude ratio (dimensionless); ``20 log10`` of it is the ratio in dB.
    """
    p = rotor_paths(layout, distance_m)
    return float(reflection_coefficient * np.sum(p["weight"] ** 2 * p["image_ratio"]))


def distance_for_ratio(layout: RotorLayout, reflection_coefficient: float, ratio: float,
                       min_distance_m: float = 0.08, max_distance_m: float = 1.0) -> float | None:
    """The wall distance that gives reflection ratio ``ratio``, or None if out of reach.

    ``a(d)`` falls monotonically with ``d``, so the root is bracketed by the range.

    Parameters
    ----------
    layout : RotorLayout
    reflection_coefficient : float
    ratio : float
        Wanted ``a`` (amplitude, not dB).
    min_distance_m, max_distance_m : float
        Distances allowed, m.

    Returns
    -------
    float or None
        Distance in m, None when ``ratio`` is not reached inside the range.
    """
    f = lambda d: reflection_ratio(layout, reflection_coefficient, d) - ratio
    lo, hi = f(min_distance_m), f(max_distance_m)
    if lo < 0 or hi > 0:
        return None
    return float(scipy.optimize.brentq(f, min_distance_m, max_distance_m, xtol=1e-9))


def rotor_rpm_factors(n_rotors: int, spread: float, session_seed: int) -> np.ndarray:
    """Each rotor's rpm factor ``1 + spread * u_i`` for one session (calibration, flight).

    Parameters
    ----------
    n_rotors : int
    spread : float
        Relative rpm spread (``SourceParams.rotor_rpm_spread``).
    session_seed : int

    Returns
    -------
    ndarray, shape (n_rotors,)
    """
    u = np.random.default_rng([int(session_seed), 7331]).uniform(-1.0, 1.0, n_rotors)
    return 1.0 + spread * u


def render_rotor_sources(sample_rate_hz: float, duration_s: float, duty: float,
                         params: SourceParams, session_seed: int, seed: int) -> np.ndarray:
    """Every rotor's own noise, each as a single-rotor source at the vehicle's level.

    Parameters
    ----------
    sample_rate_hz : float
        Hz.
    duration_s : float
        s (rounded to whole samples).
    duty : float
        Constant throttle in [0, 1].
    params : SourceParams
        The vehicle; ``n_rotors`` rotors, each at rpm ``rpm_max * (1 + spread u_i)``
        for the session's draw of ``u_i`` (:func:`rotor_rpm_factors`).
    session_seed : int
        Seed of the per-rotor rpm pattern and PWM clock offsets (one per session).
    seed : int
        Seed of the recording's random streams (broadband, rpm jitter, phases).

    Returns
    -------
    ndarray, shape (n_rotors, round(duration_s * sample_rate_hz)), float64
        Pressure of each rotor at unit distance weighting, full-scale units: each row
        alone has the vehicle's RMS level; :func:`compose_microphone` weights them.
    """
    n = int(round(duration_s * sample_rate_hz))
    factors = rotor_rpm_factors(params.n_rotors, params.rotor_rpm_spread, session_seed)
    pwm_offsets = np.random.default_rng([int(session_seed), 7332]).uniform(-1.0, 1.0, params.n_rotors)
    children = np.random.SeedSequence([int(seed), 4242]).spawn(params.n_rotors)
    out = np.empty((params.n_rotors, n))
    duty_arr = np.full(n, float(duty))
    for i in range(params.n_rotors):
        rotor = replace(params, n_rotors=1, rotor_rpm_spread=0.0, rpm_max=params.rpm_max * factors[i],
                        pwm_frequency_hz=params.pwm_frequency_hz * (1.0 + PWM_TOLERANCE * pwm_offsets[i]))
        out[i] = MotorPropSource(sample_rate_hz, rotor, seed=children[i]).generate(duty_arr)
    return out


def lowpass_reflection(x: np.ndarray, sample_rate_hz: float, cutoff_hz: float | None) -> np.ndarray:
    """``x`` through the zero-phase wall response ``|H(f)|^2`` (see :class:`Wall`).

    Parameters
    ----------
    x : ndarray, shape (..., n)
        Signals, filtered along the last axis.
    sample_rate_hz : float
    cutoff_hz : float or None
        -6 dB frequency, Hz; None (or at/above Nyquist) returns ``x`` unchanged.

    Returns
    -------
    ndarray, shape like ``x``
    """
    if cutoff_hz is None or cutoff_hz >= 0.5 * sample_rate_hz:
        return np.asarray(x, dtype=float)
    sos = scipy.signal.butter(WALL_LOWPASS_ORDER, cutoff_hz, fs=sample_rate_hz, output="sos")
    return scipy.signal.sosfiltfilt(sos, x, axis=-1)


def compose_microphone(sources: np.ndarray, sample_rate_hz: float, layout: RotorLayout,
                       wall: Wall | None, distance_m: float | None, *, mic_noise_dbfs: float = -72.0,
                       temperature_c: float = 20.0, seed: int = 0,
                       quantize_16bit: bool = True) -> np.ndarray:
    """The microphone signal of rotors at ``layout`` near a wall at ``distance_m``.

    Parameters
    ----------
    sources : ndarray, shape (n_rotors, n)
        Each rotor's noise (:func:`render_rotor_sources`), or any signals.
    sample_rate_hz : float
    layout : RotorLayout
        ``n_rotors`` positions.
    wall : Wall or None
    distance_m : float or None
        Microphone-to-wall distance, m; None for no wall.
    mic_noise_dbfs : float
        RMS of the microphone's white self-noise, dBFS (``-inf``: none).
    temperature_c : float
        Air temperature, °C.
    seed : int
        Seed of the microphone noise.
    quantize_16bit : bool

    Returns
    -------
    ndarray, shape (n,), float64
        Full scale 1, clipped to [-1, 1].
    """
    sources = np.atleast_2d(np.asarray(sources, dtype=float))
    if sources.shape[0] != layout.n_rotors:
        raise ValueError(f"{sources.shape[0]} source signals for {layout.n_rotors} rotors")
    c = speed_of_sound_m_s(temperature_c)
    wall_here = wall is not None and distance_m is not None and math.isfinite(distance_m)
    p = rotor_paths(layout, distance_m if wall_here else None)
    r0 = float(p["direct_m"].min())
    out = np.zeros(sources.shape[1])
    reflected = lowpass_reflection(sources, sample_rate_hz, wall.cutoff_hz) if wall_here else None
    for i in range(layout.n_rotors):
        w = float(p["weight"][i])
        direct_samples = (float(p["direct_m"][i]) - r0) / c * sample_rate_hz
        # A delay of zero samples reads the samples themselves (no interpolation
        # smoothing for the nearest rotor, or every rotor of a point layout).
        out += w * (sources[i] if direct_samples == 0.0 else fractional_delay(sources[i], direct_samples))
        if wall_here:
            gain = w * wall.reflection_coefficient * float(p["image_ratio"][i])
            image_samples = (float(p["image_m"][i]) - r0) / c * sample_rate_hz
            out += gain * fractional_delay(reflected[i], image_samples)
    if mic_noise_dbfs > -np.inf:
        rng = np.random.default_rng([int(seed), 9091])
        out += 10.0 ** (mic_noise_dbfs / 20.0) * rng.standard_normal(out.size)
    out = np.clip(out, -1.0, 1.0)
    if quantize_16bit:
        out = np.clip(np.round(out * 32768.0), -32768.0, 32767.0) / 32768.0
    return out


def render_world(sample_rate_hz: float, duration_s: float, duty: float, distance_m: float | None, *,
                 params: SourceParams = SourceParams(), layout: RotorLayout | None = None,
                 wall: Wall = Wall(), session_seed: int = 0, seed: int = 0,
                 mic_noise_dbfs: float = -72.0, temperature_c: float = 20.0) -> np.ndarray:
    """One recording: :func:`render_rotor_sources` then :func:`compose_microphone`.

    Parameters
    ----------
    sample_rate_hz, duration_s, duty
        Hz, s, throttle in [0, 1].
    distance_m : float or None
        Wall distance, m; None for free field.
    params : SourceParams
    layout : RotorLayout, optional
        Default: every rotor at :class:`~sim.acoustics.Geometry`'s default position.
    wall : Wall
    session_seed, seed : int
        Per-rotor rpm pattern; the recording's noise.
    mic_noise_dbfs, temperature_c
        As in :func:`compose_microphone`.

    Returns
    -------
    ndarray, shape (round(duration_s * sample_rate_hz),), float64
    """
    if layout is None:
        g = Geometry()
        layout = RotorLayout.point(g.source_axial_m, g.source_lateral_m, params.n_rotors)
    src = render_rotor_sources(sample_rate_hz, duration_s, duty, params, session_seed, seed)
    return compose_microphone(src, sample_rate_hz, layout, wall, distance_m, mic_noise_dbfs=mic_noise_dbfs,
                              temperature_c=temperature_c, seed=seed + 1)
