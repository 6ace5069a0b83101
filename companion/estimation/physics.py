"""Speed of sound and the reflection geometry shared by estimator and simulator.

Geometry model
--------------
The microphone sits between the vehicle's rotors and the wall, on (or near) the wall
normal through the microphone. The rotors are one effective point source, ``s`` metres
behind the microphone along that normal and ``h`` metres to the side. The wall is a
plane at distance ``d0`` in front of the microphone; its image source is the mirror of
the source. The reflection reaches the microphone later than the direct sound by the
path difference

    delta(d0) = sqrt((s + 2 d0)^2 + h^2) - sqrt(s^2 + h^2)

and with amplitude ratio ``R * r_direct / r_image`` (1/r spreading, reflection
coefficient R). For ``h = 0`` (the default) ``delta = 2 d0`` exactly, whatever ``s`` is,
which is the paper's ``d0 = c tau / 2``. With a lateral offset the inversion below is
exact; it matters by up to a few per cent for walls closer than ``h``.

The floor is a horizontal plane ``H`` below the microphone, with the source at the
microphone's height. Its image is ``2 H`` below the source, so its extra path is

    delta_f(H) = sqrt(s^2 + h^2 + (2 H)^2) - sqrt(s^2 + h^2)

which is not ``2 H``: a floor ``H`` below reads, to the wall formula, as a wall at
``distance_from_path_difference_m(delta_f(H))``, a little nearer than ``H``
(:func:`floor_path_difference_m`, :func:`height_from_floor_path_m`).
"""

from __future__ import annotations

import math

import numpy as np

#: Speed of sound in dry air at 0 °C, m/s.
C0_M_S = 331.3


def speed_of_sound_m_s(temperature_c: float) -> float:
    """Speed of sound in air, ``c = 331.3 * sqrt(1 + T / 273.15)`` m/s.

    Parameters
    ----------
    temperature_c : float
        Air temperature in °C (must be above -273.15).
    """
    if not temperature_c > -273.15:
        raise ValueError(f"temperature {temperature_c} °C is below absolute zero")
    return C0_M_S * math.sqrt(1.0 + temperature_c / 273.15)


def path_difference_m(distance_m, source_axial_m: float = 0.15, source_lateral_m: float = 0.0):
    """Extra path length of the wall reflection over the direct sound.

    Parameters
    ----------
    distance_m : float or ndarray
        Microphone-to-wall distance ``d0`` in metres.
    source_axial_m, source_lateral_m : float
        Effective source position behind / beside the microphone, metres.

    Returns
    -------
    float or ndarray
        Path difference in metres (``2 * distance_m`` when ``source_lateral_m == 0``).
    """
    s, h = source_axial_m, source_lateral_m
    if h == 0.0 and type(distance_m) is float:
        # The estimator's scalar case, in plain floats (hypot(x, 0) is |x| exactly).
        return abs(s + 2.0 * distance_m) - math.hypot(s, h)
    return np.hypot(s + 2.0 * np.asarray(distance_m, dtype=float), h) - math.hypot(s, h)


def distance_from_path_difference_m(delta_m, source_axial_m: float = 0.15,
                                    source_lateral_m: float = 0.0):
    """Invert :func:`path_difference_m`: wall distance from the reflection's extra path.

    Parameters
    ----------
    delta_m : float or ndarray
        Path difference ``c * tau`` in metres.

    Returns
    -------
    float or ndarray
        Microphone-to-wall distance in metres.
    """
    s, h = source_axial_m, source_lateral_m
    if type(delta_m) is float:
        # The estimator's scalar case, in plain floats (the same operations).
        a = delta_m + math.hypot(s, h)
        return (math.sqrt(max(a * a - h * h, 0.0)) - s) / 2.0
    a = np.asarray(delta_m, dtype=float) + math.hypot(s, h)
    return (np.sqrt(np.maximum(a * a - h * h, 0.0)) - s) / 2.0


def distance_per_path_m(distance_m, source_axial_m: float = 0.15, source_lateral_m: float = 0.0):
    """Derivative ``d d0 / d delta`` (dimensionless), to turn a delay error into metres."""
    s, h = source_axial_m, source_lateral_m
    if h == 0.0 and type(distance_m) is float:
        u = s + 2.0 * distance_m
        return abs(u) / (2.0 * u)
    u = s + 2.0 * np.asarray(distance_m, dtype=float)
    return np.hypot(u, h) / (2.0 * u)


def floor_path_difference_m(height_m, source_axial_m: float = 0.15, source_lateral_m: float = 0.0):
    """Extra path length of the floor reflection over the direct sound.

    Parameters
    ----------
    height_m : float or ndarray
        Microphone (and source) height above the floor, m.
    source_axial_m, source_lateral_m : float
        Effective source position behind / beside the microphone, m.

    Returns
    -------
    float or ndarray
        ``sqrt(s^2 + h^2 + 4 H^2) - sqrt(s^2 + h^2)``, m.
    """
    r_d = math.hypot(source_axial_m, source_lateral_m)
    if type(height_m) is float:
        return math.sqrt(r_d * r_d + 4.0 * height_m * height_m) - r_d
    h = np.asarray(height_m, dtype=float)
    return np.sqrt(r_d * r_d + 4.0 * h * h) - r_d


def height_from_floor_path_m(delta_m, source_axial_m: float = 0.15,
                             source_lateral_m: float = 0.0):
    """Invert :func:`floor_path_difference_m`: the floor's height from its extra path.

    Parameters
    ----------
    delta_m : float or ndarray
        Path difference ``c * tau`` of the floor's reflection, m (>= 0).

    Returns
    -------
    float or ndarray
        Microphone height above the floor, m.
    """
    r_d = math.hypot(source_axial_m, source_lateral_m)
    if type(delta_m) is float:
        a = max(delta_m, 0.0) + r_d
        return math.sqrt(max(a * a - r_d * r_d, 0.0)) / 2.0
    a = np.maximum(np.asarray(delta_m, dtype=float), 0.0) + r_d
    return np.sqrt(np.maximum(a * a - r_d * r_d, 0.0)) / 2.0
