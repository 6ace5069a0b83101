"""Low bands: find a wall that reflects only the low frequencies.

Real walls are not all hard: curtains, foam, foliage and many plasterboards reflect the
lows and absorb the highs. Their ripple is then present in the dB difference up to a
few kHz only; fitted over the whole band (up to 20 kHz), it is diluted by the noise of
every bin it is absent from, and the whole band's detector does not see it.
:class:`BandEstimator` runs, beside the configured estimator (``main``: the whole band,
adaptive window or not), one :class:`~companion.estimation.estimator.DefaultEstimator`
per low band the table has thresholds for (``FreeFieldTable.sub_bands_hz``, learned at
calibration for each band as the whole band's are: 0.3-8 kHz and 0.3-5 kHz at
44.1 kHz), on the same audio, throttle, rate hint, height and temperature. Each update
reports the estimate, among the main one and the low bands' with a wall (within
``SAME_WALL_M`` of the main one's, if it has one), whose peak stands highest above its
own estimator's threshold (the main one on a tie), with the main estimate's floor and
other reflectors; when the main estimate has no distance for
any other reason than "no wall detected" (a fault, a gate, the wall-floor coincidence),
it stands. Each band's threshold is learned for it at calibration, so each adds about
the false-alarm rate the whole band has; the rotor lines, strongest in the lows, get a
clutter map of their own there (``calibrate._with_line_comb``). While the whole band
holds a plain wall the low bands search nothing (:meth:`BandEstimator.process`): each
would cost as much CPU as the whole band. Pure array code.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from companion.estimation.estimator import DefaultEstimator, Estimate, EstimatorConfig
from companion.estimation.table import FreeFieldTable

#: The main estimate's reason that a low band may replace.
NO_WALL = "no wall detected"
#: A low band's wall replaces a main-band distance only within this of it, m (the same
#: wall, measured where its ripple is); farther, it is another reflector, and the whole
#: band, with its finer resolution and all its bins, is believed.
SAME_WALL_M = 0.03
#: The whole band's wall is plain at this many times its threshold: a low band's
#: estimate of it would not stand higher (a hard wall's ripple is over the whole band).
IDLE_MARGIN = 3.0


def band_config(config: EstimatorConfig, max_frequency_hz: float) -> EstimatorConfig:
    """The settings of the low band up to ``max_frequency_hz``: the same, over
    ``config.min_frequency_hz``-``max_frequency_hz`` (calibration learns its thresholds
    with these settings).

    Its nearest distance follows from its own width: no delay with fewer than
    :func:`~companion.estimation.estimator.nearest_ripple_periods` periods over the
    band is searched (``RippleAnalyser``), farther out than the whole band's (on the
    real recording, nearer than 2 periods the 0.3-5 kHz band put phantoms at
    0.02-0.05 m, up to 5 times its threshold).

    A low band keeps the Hann taper whatever the whole band's ``taper_alpha``: with
    Tukey's 0.5 (0.75) in the low bands too, the held-out free field of the benchmark's
    four rotors B read as a wall in 6.2 % (3.7 %) of the updates, against 0.0 % with
    Hann's (``benchmarks/bench_detection.py``, 2026-12-24)."""
    return replace(config, max_frequency_hz=max_frequency_hz, adaptive_window_s=0.0,
                   sub_bands=False, taper_alpha=1.0)


class BandEstimator:
    """See the module docstring. The interface of
    :class:`~companion.estimation.estimator.DefaultEstimator` (:meth:`process`,
    :meth:`set_rate_hint`, :meth:`set_height`, :meth:`set_temperature_c`, ``hop``,
    ``nfft``, ``sample_rate_hz``, ``threshold_z``, ``window_full``, ``analyser``,
    :meth:`spectra`: the main estimator's).

    Parameters
    ----------
    main : DefaultEstimator or AdaptiveEstimator
        The whole band's estimator.
    table : FreeFieldTable
        The table, with low-band thresholds (``sub_bands_hz`` not empty).
    config : EstimatorConfig
    t0_s : float
        Time of the first sample, s.
    """

    def __init__(self, main, table: FreeFieldTable, config: EstimatorConfig, t0_s: float = 0.0):
        self.main = main
        self.config = config
        # Widest first: on an equal margin the widest band (the finest resolution) wins.
        tops = sorted(table.sub_bands_hz, reverse=True)
        self.bands = [DefaultEstimator(table.for_band(top), band_config(config, top), t0_s)
                      for top in tops]
        self.tops_hz = tuple(tops)
        self.hop = main.hop
        self.nfft = main.nfft
        self.sample_rate_hz = main.sample_rate_hz
        self.threshold_z = main.threshold_z
        #: Updates so far that reported each low band's wall (diagnostics).
        self.n_band = [0] * len(self.bands)
        #: The whole band held a plain wall through the last block.
        self._strong = False

    @property
    def analyser(self):
        return self.main.analyser

    @property
    def window_full(self) -> bool:
        return self.main.window_full

    def spectra(self):
        """The main estimator's ``(measured_db, reference_db, valid)``."""
        return self.main.spectra()

    def set_rate_hint(self, rate_m_s: float | None) -> None:
        for est in (self.main, *self.bands):
            est.set_rate_hint(rate_m_s)

    def set_height(self, height_m, std_m=None, rate_m_s=None) -> None:
        for est in (self.main, *self.bands):
            est.set_height(height_m, std_m, rate_m_s)

    def set_temperature_c(self, temperature_c: float) -> None:
        for est in (self.main, *self.bands):
            est.set_temperature_c(temperature_c)

    def process(self, x: np.ndarray, duty) -> list[Estimate]:
        """As :meth:`DefaultEstimator.process`: one estimate per hop of new samples.

        While the whole band holds a plain wall (every update of this block and of the
        one before at least :data:`IDLE_MARGIN` times its threshold), the
        low bands only keep their windows filled and search nothing: they could not
        win, and searching would triple the CPU. They search again from the next block
        on; their tracks then confirm anew, as after any gap."""
        main = self.main.process(x, duty)
        strong = bool(main) and all(
            m.distance_m is not None and m.z >= IDLE_MARGIN * self.main.threshold_z
            for m in main)
        for est in self.bands:
            est.searching = not (self._strong and strong)
        self._strong = strong
        per_band = [est.process(x, duty) for est in self.bands]
        # Every estimator updates at the same hops.
        return [self._pick(m, list(bs)) for m, *bs in zip(main, *per_band, strict=True)]

    def _pick(self, m: Estimate, band_estimates: list[Estimate]) -> Estimate:
        if m.distance_m is None and m.reason != NO_WALL:
            return m
        # The strongest detection relative to its own threshold: a wall's ripple is
        # strongest where it is, and a whole band that fits one present in its lows
        # only finds it late and off by millimetres (the wall's phase moves it).
        best, best_margin = (m, m.z / self.main.threshold_z) if m.distance_m is not None \
            else (None, 0.0)
        pick = None
        for k, (b, est) in enumerate(zip(band_estimates, self.bands)):
            if b.distance_m is None or (m.distance_m is not None
                                        and abs(b.distance_m - m.distance_m) > SAME_WALL_M):
                continue
            if b.z / est.threshold_z > best_margin:
                best, best_margin, pick = b, b.z / est.threshold_z, k
        if pick is None:
            return m
        self.n_band[pick] += 1
        return replace(best, floor_m=m.floor_m, floor_std_m=m.floor_std_m,
                       floor_quality=m.floor_quality, others_m=m.others_m)
