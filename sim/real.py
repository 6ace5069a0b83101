"""Real free-field recordings with a modelled wall reflection added.

A recording made away from walls (for example
``/work/shared/data/allMotors_70_mic1.wav``, 22 050 Hz) is taken as the direct
sound at the microphone. :func:`add_reflection` adds the wall image of the
image-source model of :mod:`sim.acoustics`::

    y(t) = x(t) + (R r_d / r_w) x(t - (r_w - r_d) / c)

with ``r_d = sqrt(s^2 + h^2)`` and ``r_w = sqrt((s + 2 d)^2 + h^2)``. The floor image
is not added: whatever floor and room the recording had are already in it.
"""

from __future__ import annotations

import logging
from os import PathLike

import numpy as np
import scipy.io.wavfile

from companion.estimation.physics import speed_of_sound_m_s
from sim.acoustics import Geometry, fractional_delay, image_path_gain_delay

logger = logging.getLogger(__name__)

__all__ = ["add_reflection", "load_real_recording"]


def add_reflection(x: np.ndarray, sample_rate_hz: float, distance_m, *, geometry: Geometry = Geometry(),
                   temperature_c: float = 20.0) -> np.ndarray:
    """Add a modelled wall reflection to a recording of the direct sound.

    Parameters
    ----------
    x : ndarray, shape (n,)
        Free-field recording, float, full scale 1.0.
    sample_rate_hz : float
        Sample rate of ``x``, Hz.
    distance_m : float, ndarray of shape (n,), or None
        Microphone-to-wall distance at each sample, m; ``inf``/``None`` for no wall.
        A time-varying distance gives a time-varying fractional delay.
    geometry : Geometry
        Source position and wall reflection coefficient.
    temperature_c : float
        Air temperature, °C.

    Returns
    -------
    ndarray, shape (n,), float64
        ``x`` plus its reflection. Not clipped: a close wall can lift peaks above 1.
        Before the start of ``x`` the reflection reads silence.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"x must have shape (n,), got {x.shape}")
    if not sample_rate_hz > 0:
        raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz!r}")
    d = np.broadcast_to(np.asarray(np.inf if distance_m is None else distance_m, dtype=float), x.shape)
    gain, delay_s = image_path_gain_delay(d, geometry, speed_of_sound_m_s(temperature_c))
    if not np.any(gain):
        return x.copy()
    return x + gain * fractional_delay(x, delay_s * sample_rate_hz)


_INT_FULL_SCALE = {np.dtype(np.int16): 32768.0, np.dtype(np.int32): 2147483648.0}


def load_real_recording(path: str | PathLike, channel: int = 0) -> tuple[np.ndarray, int]:
    """Read a WAV file as float64 samples in [-1, 1].

    Parameters
    ----------
    path : str or path-like
        WAV file (int16, int32, uint8 or float PCM).
    channel : int
        Channel to return when the file has several.

    Returns
    -------
    samples : ndarray, shape (n,), float64
        Integer formats scaled by their full scale (int16 / 32768 ...).
    sample_rate_hz : int
    """
    sample_rate_hz, data = scipy.io.wavfile.read(path)
    if data.ndim == 2:
        logger.info("%s has %d channels; using channel %d", path, data.shape[1], channel)
        data = data[:, channel]
    if data.dtype in _INT_FULL_SCALE:
        samples = data.astype(np.float64) / _INT_FULL_SCALE[data.dtype]
    elif data.dtype == np.uint8:
        samples = (data.astype(np.float64) - 128.0) / 128.0
    elif np.issubdtype(data.dtype, np.floating):
        samples = data.astype(np.float64)
    else:
        raise ValueError(f"{path}: unsupported WAV sample type {data.dtype}")
    return samples, int(sample_rate_hz)
