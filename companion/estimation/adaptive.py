"""The adaptive window: integrate longer while the wall and the vehicle are steady.

A ripple's detection statistic grows with the number of segments averaged, so a
still wall that the configured window (0.5 s) cannot see is often plain in 1.5 s. A
moving wall, or a vehicle that moves, smears the ripple over a long window instead, and
a long window answers late. :class:`AdaptiveEstimator` runs two
:class:`~companion.estimation.estimator.DefaultEstimator` on the same audio, throttle,
rate hint, height and temperature: the configured window, and
``EstimatorConfig.adaptive_window_s``. Each update it reports the configured window's
estimate, unless

- the configured window has no distance, or one within ``AGREE_M`` of the long
  window's, and
- the long window has a confirmed distance whose track is still (below ``STEADY_M_S``),
  and the vehicle has been still for the whole long window: neither its velocity toward
  the wall (the rate hint) nor its climb rate (the height's rate) reached
  ``STEADY_M_S`` in it (no hint and no height count as still; a climb moves the floor,
  whose smeared trace over a long window could read as a wall),

and then the long window's (more precise, and present where the short one is not).
The floor (``floor_m``, with a height given) is chosen the same way on its own: the
long window's while the vehicle has been still for the whole long window and the
configured window has no floor or one within ``AGREE_M``. Each
window keeps its own threshold, learned at calibration for its length; a reflector the
two disagree about is the configured window's. The long window looks for still walls
only (``DefaultEstimator(still_only=True)``): no motion search, which would be most of
its cost, and its distance is its own peak's. Pure array code, like the estimator.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from companion.estimation.estimator import DefaultEstimator, Estimate, EstimatorConfig
from companion.estimation.table import FreeFieldTable

#: The wall and the vehicle count as steady below this rate, m/s: over 1.5 s a ripple
#: whose path changes by less than a few centimetres stays coherent over the band's
#: lower part, and the long window's own motion search follows it.
STEADY_M_S = 0.05
#: The long window's distance replaces the configured window's only if they agree
#: this closely, m (otherwise they see different walls: the configured window's wins).
AGREE_M = 0.02


class AdaptiveEstimator:
    """See the module docstring. The interface of
    :class:`~companion.estimation.estimator.DefaultEstimator`: :meth:`process`,
    :meth:`set_rate_hint`, :meth:`set_height`, :meth:`set_temperature_c`, ``hop``,
    ``nfft``, ``sample_rate_hz``; :attr:`short` and :attr:`long` are the two windows."""

    def __init__(self, table: FreeFieldTable, config: EstimatorConfig, t0_s: float = 0.0):
        self.config = config
        self.short = DefaultEstimator(table, replace(config, adaptive_window_s=0.0), t0_s)
        self.long = DefaultEstimator(table, replace(config, window_s=config.adaptive_window_s,
                                                    adaptive_window_s=0.0), t0_s,
                                     still_only=True)
        self.hop = self.short.hop
        self.nfft = self.short.nfft
        self.sample_rate_hz = self.short.sample_rate_hz
        self.threshold_z = self.short.threshold_z
        #: The latest rate hint or climb rate says the vehicle moves; the newest update
        #: time at which it did (s).
        self._hint_moving = False
        self._climbing = False
        self._moved_t_s = -math.inf
        #: Updates so far that reported the long window's wall, and its floor (diagnostics).
        self.n_long = 0
        self.n_long_floor = 0

    # The plots of ``companion estimate --plot`` show the configured window.
    @property
    def analyser(self):
        return self.short.analyser

    @property
    def window_full(self) -> bool:
        return self.short.window_full

    def spectra(self):
        """The configured window's ``(measured_db, reference_db, valid)``."""
        return self.short.spectra()

    def set_rate_hint(self, rate_m_s: float | None) -> None:
        """As :meth:`DefaultEstimator.set_rate_hint`; it also tells whether the vehicle
        is still."""
        self._hint_moving = _moving(rate_m_s)
        self.short.set_rate_hint(rate_m_s)
        self.long.set_rate_hint(rate_m_s)

    def set_height(self, height_m, std_m=None, rate_m_s=None) -> None:
        """As :meth:`DefaultEstimator.set_height`; the rate also tells whether the
        floor is steady."""
        self._climbing = height_m is not None and _moving(rate_m_s)
        self.short.set_height(height_m, std_m, rate_m_s)
        self.long.set_height(height_m, std_m, rate_m_s)

    def set_temperature_c(self, temperature_c: float) -> None:
        self.short.set_temperature_c(temperature_c)
        self.long.set_temperature_c(temperature_c)

    def process(self, x: np.ndarray, duty) -> list[Estimate]:
        """As :meth:`DefaultEstimator.process`: one estimate per hop of new samples."""
        short = self.short.process(x, duty)
        long = self.long.process(x, duty)
        out = []
        # Both windows update at the same hops.
        for s, l in zip(short, long, strict=True):
            if self._hint_moving or self._climbing:
                self._moved_t_s = s.t_s
            out.append(self._pick(s, l))
        return out

    def _still(self, t_s: float) -> bool:
        """The vehicle has been still for the whole long window at update ``t_s``."""
        return t_s - self._moved_t_s >= self.config.adaptive_window_s

    def _pick(self, s: Estimate, l: Estimate) -> Estimate:
        wall = self._pick_wall(s, l)
        # The floor is chosen on its own: the wall's estimate may be the other window's.
        floor = l if self._long_floor(s, l) else s
        if floor is l:
            self.n_long_floor += 1
        if floor is wall:
            return wall
        return replace(wall, floor_m=floor.floor_m, floor_std_m=floor.floor_std_m,
                       floor_quality=floor.floor_quality)

    def _pick_wall(self, s: Estimate, l: Estimate) -> Estimate:
        if l.distance_m is None:
            return s
        if s.distance_m is not None and abs(s.distance_m - l.distance_m) > AGREE_M:
            return s
        still_wall = l.velocity_m_s is None or abs(l.velocity_m_s) < STEADY_M_S
        if not (self._still(s.t_s) and still_wall):
            return s
        self.n_long += 1
        return l

    def _long_floor(self, s: Estimate, l: Estimate) -> bool:
        """Report the long window's floor instead of the configured window's ``s``."""
        if l.floor_m is None:
            return False
        if s.floor_m is not None and abs(s.floor_m - l.floor_m) > AGREE_M:
            return False
        return self._still(s.t_s)


def _moving(rate_m_s: float | None) -> bool:
    return rate_m_s is not None and math.isfinite(rate_m_s) and abs(rate_m_s) >= STEADY_M_S
