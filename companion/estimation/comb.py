"""Ripples that no single reflection makes: the comb of the vehicle's own rotor lines.

A wall's reflection with amplitude ratio ``a`` turns the dB difference into
``20 log10|1 + a exp(-2 pi i f tau)|``, whose Fourier series in frequency has harmonics
``a^k / k``: in the cepstrum its peak at delay ``tau`` has a second harmonic at ``2 tau``
whose power is ``(a / 2)^2`` of its own -- at most 1/4, and far less for any wall but
the nearest. The rotor lines of a new flight (another per-rotor rpm pattern than the
table's) leave a train of narrow residues every blade-pass frequency: a comb whose
cepstrum has peaks at ``1 / f_BPF`` and its multiples, of comparable power. A
four-rotor vehicle with tonal two-blade rotors put a steady "wall" there in 84 % of
no-wall updates, 3.4 times above the threshold, with its second harmonic above the
threshold too.

:func:`comb_cells` finds such pairs -- a significant peak at ``q`` and a significant
peak at ``2 q`` stronger, relative to it, than any single reflection's harmonic can
be, but not stronger than it -- and returns the cells of both peaks, which then are
no wall's in this update.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

#: Where the pair's second member is looked for: within this many cells of twice the
#: first's cell, and a share of the delay more -- a comb's teeth sit where the rotors'
#: lines cluster, and the rotors' rpm differ by a few percent (a four-rotor vehicle's
#: second tooth sat 3 cells off twice its first, at cell 262).
PARTNER_HALF_CELLS = 2
PARTNER_SPREAD = 0.02
#: Each member must stand out of the noise on its own: the largest of the ``n`` cells
#: looked at, each ``z ~ Exp(1)`` without a ripple, reaches it in one update in a
#: thousand.
FALSE_PAIR = 1e-3


def significance_z(n_cells: int) -> float:
    """What the largest of ``n_cells`` cells of one update's ``z`` reaches once in
    :data:`FALSE_PAIR` updates without a ripple (``z ~ Exp(1)``)."""
    return math.log(n_cells / FALSE_PAIR)


#: Five times the harmonic a single reflection can leave, and never below a floor.
#: The margin: noise adds its own mean (1) to the second peak and multiple
#: reflections add theirs; a hard wall 0.15 m ahead (a = -10 dB) left 0.06 where the
#: series says 0.025. The floors: one update's second peak is mostly noise, and walls
#: of the detection benchmark's worlds reached 0.23 of their first peak in 1 % of
#: updates (the comb: 0.26 in half of them); over :data:`COMB_MEMORY_S` the walls stayed
#: at 0.05 or below and the comb at 0.19 or above.
HARMONIC_MARGIN = 5.0
MIN_RATIO_SINGLE = 0.25
MIN_RATIO_AVERAGE = 0.1
#: A further peak on the comb's teeth stronger than this share of the first is no
#: harmonic but a wall that happens to sit there (the comb's second peak stayed below
#: 0.7 of its first in 99 % of updates and below 0.32 over :data:`COMB_MEMORY_S`).
MAX_RATIO_SINGLE = 0.7
MAX_RATIO_AVERAGE = 0.5


def max_harmonic_ratio(delays_s: np.ndarray, direct_m: float, c_m_s: float) -> np.ndarray:
    """The largest ``z(2 q) / z(q)`` a single reflection at delay ``q`` leaves (with
    :data:`HARMONIC_MARGIN`; the floors are :func:`comb_cells`'s).

    Parameters
    ----------
    delays_s : ndarray, shape (N,)
        Delays ``q`` of the reflection's extra path, s.
    direct_m : float
        Distance from the (effective) source to the microphone, m.
    c_m_s : float
        Speed of sound, m/s.

    Returns
    -------
    ndarray, shape (N,)
        ``HARMONIC_MARGIN * (a_max / 2)^2`` with ``a_max = direct / (direct + c q)``,
        the ratio of a perfect reflector (spherical spreading, reflection coefficient 1).
    """
    a_max = direct_m / (direct_m + c_m_s * np.asarray(delays_s, dtype=float))
    return HARMONIC_MARGIN * (a_max / 2.0) ** 2


def _lobe(z: np.ndarray, k: int, half_max: int) -> tuple[int, int]:
    """Cells ``[lo, hi)`` of the peak at ``k``: down both flanks to their minima."""
    lo = k
    while lo > 0 and k - lo < half_max and z[lo - 1] < z[lo]:
        lo -= 1
    hi = k
    while hi < z.size - 1 and hi - k < half_max and z[hi + 1] < z[hi]:
        hi += 1
    return lo, hi + 1


def _partner_peak(z: np.ndarray, centre: int, half: int) -> int | None:
    """The highest local maximum of ``z`` within ``half`` cells of ``centre`` (a peak
    of its own there, not the flank of one beside it), or None."""
    lo, hi = centre - half, centre + half + 1
    if lo < 1 or hi + 1 > z.size:
        return None
    part = z[lo:hi]
    top = (part >= z[lo - 1:hi - 1]) & (part >= z[lo + 1:hi + 1])
    if not top.any():
        return None
    return lo + int(np.flatnonzero(top)[part[top].argmax()])


def comb_cells(z_ext: np.ndarray, j_min: int, n_cells: int, ratio_limit: np.ndarray,
               lobe_half_cells: int, excluded=None, significance=significance_z,
               candidates: np.ndarray | None = None, min_ratio: float = MIN_RATIO_SINGLE,
               max_ratio: float = MAX_RATIO_SINGLE, echo_of=None) -> np.ndarray | None:
    """The searched cells that belong to a comb pair (``q`` and ``2 q``), or None.

    Parameters
    ----------
    z_ext : ndarray, shape (E,)
        Normalised ripple power of cells ``j_min .. j_min + E - 1``, ``E >= n_cells``:
        the searched cells first, then the cells beyond them where their doubles lie.
    j_min : int
        Quefrency index of ``z_ext[0]`` (cell ``j`` is the delay ``j * dq``).
    n_cells : int
        The searched cells (``z_ext[:n_cells]``).
    ratio_limit : ndarray, shape (n_cells,)
        :func:`max_harmonic_ratio` of each searched cell.
    min_ratio : float or ndarray of float, shape (n_cells,)
        The floor on it, one for all cells or one per cell of the first peak
        (:data:`MIN_RATIO_SINGLE` for one update's ``z``, :data:`MIN_RATIO_AVERAGE`
        for an average or a comb found in the last :data:`COMB_MEMORY_S`).
    max_ratio : float
        The most a further peak may have of the first (:data:`MAX_RATIO_SINGLE` for one
        update's ``z``, :data:`MAX_RATIO_AVERAGE` for an average).
    lobe_half_cells : int
        At most this many cells on each side of a peak belong to it.
    excluded : list of (lo, hi), optional
        Cells (indices into ``z_ext``) of known reflectors (the floor) that are
        nobody's partner: a floor at twice a wall's delay is no comb.
    significance : callable
        ``significance(n)``: what the largest of ``n`` noise cells must reach to count
        (:func:`significance_z` for one update's ``z``; :meth:`CombMemory.significance`
        for an average).
    candidates : ndarray of bool, shape (n_cells,), optional
        The cells where the vehicle's comb can sit (its table's rotor lines tell):
        only a first peak there is tested. A wall's own second peak can be as strong
        as a comb's (0.13 of the first, for a four-rotor vehicle's wall at -20 dB), so
        the test is kept to where a comb can be.
    echo_of : callable, optional
        ``echo_of(k)``: the cells ``(lo, hi)`` (indices into ``z_ext``) where a known
        echo of a reflector at cell ``k`` lies (its double reflection in the floor), or
        None. A partner there is that echo, no comb's tooth: a wall 0.6 m ahead of a
        vehicle 1.1 m above the floor has its floor image at 1.22 m, within the
        partner's cells of 1.2 m and nearly as strong as the wall.

    Returns
    -------
    ndarray of bool, shape (n_cells,), or None when there is no comb pair.
    """
    z = z_ext
    if excluded:
        z = z_ext.copy()
        for lo, hi in excluded:
            z[max(lo, 0):max(hi, 0)] = 0.0
    floors = np.broadcast_to(np.asarray(min_ratio, dtype=float), (n_cells,))
    sig = significance(2 * PARTNER_HALF_CELLS + 1)
    head = z[:n_cells]
    # Local maxima of the searched cells that stand out of the noise.
    inner = (head[1:-1] >= sig) & (head[1:-1] >= head[:-2]) & (head[1:-1] >= head[2:])
    peaks = np.flatnonzero(inner) + 1
    if candidates is not None:
        peaks = peaks[candidates[peaks]]
    if peaks.size == 0:
        return None
    mask = None
    for k in peaks.tolist():
        double = 2 * (j_min + k)
        half = PARTNER_HALF_CELLS + int(PARTNER_SPREAD * double)
        p = _partner_peak(z, double - j_min, half)
        if p is None:
            continue
        echo = echo_of(k) if echo_of is not None else None
        if echo is not None and echo[0] <= p < echo[1]:
            continue
        zp, zk = float(z[p]), float(z[k])
        # A second peak nearly as strong as the first, or stronger, is no harmonic: the
        # cepstrum of a comb of narrow lines falls off with the order, while a wall at
        # twice the delay of a weaker residue can be anything stronger.
        limit = max(float(ratio_limit[k]), float(floors[k]))
        if zp < significance(2 * half + 1) or not limit * zk <= zp <= max_ratio * zk:
            continue
        if mask is None:
            mask = np.zeros(n_cells, dtype=bool)
        for c in (k, p):
            a, b = _lobe(z, c, lobe_half_cells)
            mask[a:min(b, n_cells)] = True
        # The comb's further teeth (they need not fall off in order: a four-rotor
        # vehicle's fourth was stronger than its second), each a peak of its own near
        # its multiple, smeared a cell more per order by the rpm's jitter.
        for order in range(3, (j_min + n_cells) // (j_min + k) + 1):
            tooth = order * (j_min + k)
            half = PARTNER_HALF_CELLS + int(PARTNER_SPREAD * tooth)
            t = _partner_peak(z, tooth - j_min, half)
            if t is not None and t < n_cells and \
                    significance(2 * half + 1) <= z[t] <= max_ratio * zk:
                a, b = _lobe(z, t, lobe_half_cells)
                mask[a:min(b, n_cells)] = True
    return mask


#: How long the comb's evidence is averaged, s. A comb sits still while the throttle
#: does (its delays scale with 1 / rpm), so its second peak, too weak to stand out of
#: one window's noise, stands out of a few seconds' average; a wall's does not, however
#: long it is averaged.
COMB_MEMORY_S = 2.0


class CombMemory:
    """Running average of ``z`` over the extended cells, for :func:`comb_cells`.

    Parameters
    ----------
    window_s : float
        The estimator's window: consecutive windows overlap, so the average of the
        updates of the last ``T`` seconds holds about ``1 + T / window_s`` independent
        windows (``T`` at most ``COMB_MEMORY_S``).
    """

    def __init__(self, window_s: float):
        self.window_s = float(window_s)
        self._mean = None
        self._t_s = None
        self._held_s = 0.0
        self._n = 0
        self._n_eff = 1.0
        self._sig_cache: dict[tuple, float] = {}

    def update(self, t_s: float, z_ext: np.ndarray):
        """Add one update's ``z_ext`` (shape (E,)).

        Returns
        -------
        (mean, significance) or None
            The average (shape (E,)) and :meth:`significance` for it, once it holds
            two windows' worth of updates; None before.
        """
        if self._mean is None or self._mean.shape != z_ext.shape or t_s <= self._t_s:
            self._mean = np.array(z_ext, dtype=float)
            self._t_s, self._held_s, self._n = t_s, 0.0, 1
            return None
        dt = t_s - self._t_s
        self._held_s += dt
        self._n += 1
        # Until the memory is full, the plain mean of what it holds.
        alpha = max(1.0 / self._n, -math.expm1(-dt / COMB_MEMORY_S))
        self._mean += alpha * (z_ext - self._mean)
        self._t_s = t_s
        # The first update's window is one independent window; each further window's
        # worth of updates adds one.
        n_eff = (min(self._held_s, COMB_MEMORY_S) + self.window_s) / self.window_s
        if n_eff < 2.0:
            return None
        self._n_eff = round(n_eff * 4.0) / 4.0
        return self._mean, self.significance

    def significance(self, n_cells: int) -> float:
        """What the largest of ``n_cells`` cells of the average reaches once in
        :data:`FALSE_PAIR` averages without a ripple: the mean of ``n_eff``
        independent ``Exp(1)`` is ``Gamma(n_eff, 1 / n_eff)``, whose upper quantile is
        taken from the Wilson-Hilferty cube-root normal approximation (within 3 % of
        the exact one from 2 windows on, and above it; scipy.stats would cost
        ``companion estimate`` 0.7 s of start-up for the same number)."""
        key = (self._n_eff, n_cells)
        sig = self._sig_cache.get(key)
        if sig is None:
            k = self._n_eff
            z = NormalDist().inv_cdf(1.0 - FALSE_PAIR / n_cells)
            sig = self._sig_cache[key] = (1.0 - 1.0 / (9.0 * k) + z / math.sqrt(9.0 * k)) ** 3
        return sig
