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
  and the vehicle is still by its own velocity (the rate hint; no hint counts as still),

and then the long window's (more precise, and present where the short one is not).
Each window keeps its own threshold, learned at calibration for its length; a wall the
two disagree about is the configured window's. Pure array code, like the estimator.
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
                                                    adaptive_window_s=0.0), t0_s)
        self.hop = self.short.hop
        self.nfft = self.short.nfft
        self.sample_rate_hz = self.short.sample_rate_hz
        self.threshold_z = self.short.threshold_z
        self._hint_m_s: float | None = None
        #: Updates so far that reported the long window's estimate (diagnostics).
        self.n_long = 0

    # The plots of ``companion estimate --plot`` show the configured window.
    @property
    def analyser(self):
        return self.short.analyser

    @property
    def _meas(self):
        return self.short._meas

    def spectra(self):
        """The configured window's ``(measured_db, reference_db, valid)``."""
        return self.short.spectra()

    def set_rate_hint(self, rate_m_s: float | None) -> None:
        """As :meth:`DefaultEstimator.set_rate_hint`; it also tells whether the vehicle
        is still."""
        self._hint_m_s = None if rate_m_s is None or not math.isfinite(rate_m_s) \
            else float(rate_m_s)
        self.short.set_rate_hint(rate_m_s)
        self.long.set_rate_hint(rate_m_s)

    def set_height(self, height_m, std_m=None, rate_m_s=None) -> None:
        self.short.set_height(height_m, std_m, rate_m_s)
        self.long.set_height(height_m, std_m, rate_m_s)

    def set_temperature_c(self, temperature_c: float) -> None:
        self.short.set_temperature_c(temperature_c)
        self.long.set_temperature_c(temperature_c)

    def process(self, x: np.ndarray, duty) -> list[Estimate]:
        """As :meth:`DefaultEstimator.process`: one estimate per hop of new samples."""
        short = self.short.process(x, duty)
        long = self.long.process(x, duty)
        # Both windows update at the same hops.
        return [self._pick(s, l) for s, l in zip(short, long, strict=True)]

    def _pick(self, s: Estimate, l: Estimate) -> Estimate:
        if l.distance_m is None:
            return s
        if s.distance_m is not None and abs(s.distance_m - l.distance_m) > AGREE_M:
            return s
        still_vehicle = self._hint_m_s is None or abs(self._hint_m_s) < STEADY_M_S
        still_wall = l.velocity_m_s is None or abs(l.velocity_m_s) < STEADY_M_S
        if not (still_vehicle and still_wall):
            return s
        self.n_long += 1
        return l
