"""Tracking and gating of wall detections over time (pure: time comes in as ``t_s``).

A constant-velocity Kalman filter follows the wall distance. The estimator's spectra
are averaged over a window, so each measurement describes the wall as it was at the
window's centroid, ``lag_s`` before the newest sample: the measurement model is
``z = d - lag_s * v``, which removes the averaging lag for a moving wall.

A track is confirmed after ``confirm_hits`` mutually consistent detections within the
last ``confirm_window`` updates (M-of-N) when each of them is well above its threshold
(``strong_margin`` times it), else after ``confirm_weak_share`` of the updates over the
last ``confirm_weak_of_window`` of the estimator's window. Consecutive updates share all
but one segment of their window, so a noise peak that crosses the threshold stays above
it for several updates, the longer the longer the window: 3 of 4 alone let such peaks
through (a wall reported with no wall in 1.2 % of the updates of a four-rotor world,
benchmarks/bench_detection.py). Those peaks barely cross (z at most 1.4 times the
threshold there), a wall found reliably crosses by far more, so only the marginal
detections wait the longer confirmation. A track is dropped after ``coast_s`` without
a detection inside its gate. A consistent set of detections elsewhere replaces it when
it has been missing for half of ``coast_s``, or when the new wall is nearer and
strong, and the track was missed in that update or the new wall has been steady in
every recent update (a wall closer than the tracked one matters more, and a wall's
first image is its nearest). The estimator's search for moving walls passes its detections
apart (``moving``): they confirm over their own recent updates, so that neither
search's stray peaks hold up the other's confirmation, and only when strong (its many
speed hypotheses over the whole range meet the vehicle's own wandering residue: four
rotors B put a "wall" 0.85 m ahead, 1.2-1.6 times that search's threshold, through
the longer confirmation).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.errors import ConfigError


@dataclass(frozen=True)
class Detection:
    """One update's peak: distance as measured (window-centroid time) and its spread."""

    distance_m: float
    std_m: float
    z: float
    threshold_z: float


@dataclass(frozen=True)
class TrackerConfig:
    accel_std_m_s2: float = 2.0
    confirm_hits: int = 3
    confirm_window: int = 4
    #: Detections below ``strong_margin`` times their threshold confirm only in this
    #: share of the updates over this share of the window (6 of 8 at 21 segments, a
    #: 0.5 s window; 13 of 17 at 1 s).
    strong_margin: float = 1.5
    confirm_weak_of_window: float = 0.4
    confirm_weak_share: float = 0.75
    coast_s: float = 0.4
    gate_sigmas: float = 4.0
    gate_min_m: float = 0.02
    gate_max_m: float = 0.06
    max_speed_m_s: float = 2.0
    measurement_inflation: float = 4.0

    def __post_init__(self):
        checks = {
            "strong_margin": self.strong_margin >= 0.0,
            # Shares: of the window, and of its updates (0 would confirm on nothing).
            "confirm_weak_of_window": 0.0 <= self.confirm_weak_of_window <= 1.0,
            "confirm_weak_share": 0.0 < self.confirm_weak_share <= 1.0,
        }
        for key, ok in checks.items():
            if not ok:
                raise ConfigError(f"estimator.{key} = {getattr(self, key)!r} is out of range")


class WallTracker:
    """Kalman tracker over one wall distance. See the module docstring.

    Parameters
    ----------
    config : TrackerConfig
    window_updates : int
        Updates per estimator window (its segments): how long a noise peak lives.
    still : bool
        Track a still wall: the speed is zero and stays zero (a constant-position
        filter). For a window that searches still walls only (the adaptive window's
        long one): from its distances alone, 1.5 s averages 0.74 s late, a speed is
        barely observable, and the moving model's steady state let it wander (to
        -0.08 m/s over 3 s of a wall at 0.50 m that did not move, the distance's
        spread growing to 0.11 m until the gate outgrew ``gate_max_m`` and the track
        was dropped).

    The state is two numbers and its covariance four: the filter is written out in
    Python floats (2x2 products and an analytic inverse). Through numpy each of these
    tiny products costs a few microseconds of call overhead, and the tracker ran at
    a tenth of an estimator update.
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(), window_updates: int = 21, *,
                 still: bool = False):
        self.config = config
        self.still = still
        self.confirm_window_weak = max(config.confirm_window,
                                       int(round(config.confirm_weak_of_window * window_updates)))
        self.confirm_hits_weak = max(config.confirm_hits,
                                     int(math.ceil(config.confirm_weak_share
                                                   * self.confirm_window_weak - 1e-9)))
        self._x = None            # state (d, v) of the confirmed track
        self._p = None            # its covariance (p00, p01, p10, p11)
        self._t = None
        self._last_hit_t = None
        # Tentative detections (t, d, std, strong) or None, newest last; those of the
        # moving walls' search (the estimator's acquisition) apart, so that neither
        # kind's stray peaks hold up the other's confirmation.
        self._recent = deque(maxlen=self.confirm_window_weak)
        self._recent_moving = deque(maxlen=self.confirm_window_weak)
        self._prediction = None   # (t_s, x, p, result): gate() and update() of one update

    @property
    def confirmed(self) -> bool:
        return self._x is not None

    @property
    def position_m(self) -> float | None:
        """The track's distance at its last update, m (None without a track)."""
        return None if self._x is None else float(self._x[0])

    @property
    def velocity_m_s(self) -> float | None:
        return None if self._x is None else float(self._x[1])

    def reset(self) -> None:
        self._x = self._p = self._t = self._last_hit_t = None
        self._prediction = None
        self._recent.clear()
        self._recent_moving.clear()

    def reseed(self, t_s: float, distance_m: float, velocity_m_s: float, std_m: float) -> None:
        """Put a confirmed track at ``distance_m`` (now, ``t_s``) moving at
        ``velocity_m_s``, with spread ``std_m``, as if it had been hit: for a reflector
        whose motion is known better from elsewhere than from the spectra (the floor,
        from the vehicle's height, while the climb rate changes within the window)."""
        if self._x is None:
            return
        self._x = (float(distance_m), float(velocity_m_s))
        self._p = (float(std_m) ** 2, 0.0, 0.0, 0.05 ** 2)
        self._t = self._last_hit_t = t_s
        self._prediction = None

    def steer(self, velocity_m_s: float, std_m_s: float) -> None:
        """Give a confirmed track the speed ``velocity_m_s`` (spread ``std_m_s``) from
        its last update on, its position kept: for a reflector whose speed is told from
        elsewhere (the floor, moving at the vehicle's climb rate). A climb's end left
        the floor's track at the climb's speed, its gate running on 0.1 m past the
        floor within 0.3 s."""
        if self._x is None or self.still:
            return
        self._x = (self._x[0], float(velocity_m_s))
        self._p = (self._p[0], 0.0, 0.0, float(std_m_s) ** 2)
        self._prediction = None

    # -------------------------------------------------------------- Kalman steps
    def _predicted(self, t_s: float):
        cached = self._prediction
        if cached is not None and cached[0] == t_s and cached[1] is self._x \
                and cached[2] is self._p and cached[3] == self._t:
            return cached[4]
        dt = max(0.0, t_s - self._t)
        d, v = self._x
        p00, p01, p10, p11 = self._p
        a2 = self.config.accel_std_m_s2 ** 2
        if self.still:
            out = ((d, 0.0), (p00 + a2 * (dt ** 4 / 4), 0.0, 0.0, 0.0))
            self._prediction = (t_s, self._x, self._p, self._t, out)
            return out
        q00, q01, q11 = a2 * (dt ** 4 / 4), a2 * (dt ** 3 / 2), a2 * dt ** 2
        # F P F' + Q with F = [[1, dt], [0, 1]].
        f00, f01 = p00 + dt * p10, p01 + dt * p11
        out = ((d + dt * v, v), (f00 + f01 * dt + q00, f01 + q01, p10 + p11 * dt + q01, p11 + q11))
        self._prediction = (t_s, self._x, self._p, self._t, out)
        return out

    def gate(self, t_s: float, lag_s: float, measurement_std_m: float):
        """Where the next measurement should fall: ``(centre_m, half_width_m)`` or None."""
        if self._x is None:
            return None
        (d, v), (p00, p01, p10, p11) = self._predicted(t_s)
        # h P h' + r with h = [1, -lag]
        s = (p00 - lag_s * p10) - (p01 - lag_s * p11) * lag_s + measurement_std_m ** 2
        # Capped: a track that needs a wider gate than gate_max_m has lost its wall.
        half = min(max(self.config.gate_min_m, self.config.gate_sigmas * math.sqrt(s)),
                   self.config.gate_max_m)
        return d - lag_s * v, half

    # -------------------------------------------------------------- update
    def update(self, t_s: float, gated: Detection | None, other: Detection | None,
               lag_s: float, velocity_m_s: float | None = None,
               velocity_std_m_s: float | None = None, moving: Detection | None = None,
               hold_velocity: bool = False):
        """Advance to ``t_s`` with this update's detections.

        Parameters
        ----------
        t_s : float
            Time of the newest sample of the update, s.
        gated : Detection or None
            The detection inside the confirmed track's gate, if any.
        other : Detection or None
            The strongest detection outside the gate (or any detection, without a track).
        lag_s : float
            Averaging lag of the measurements, s.
        velocity_m_s, velocity_std_m_s : float, optional
            A measurement of the wall's speed that came with ``gated``, and its spread.
        moving : Detection or None
            A detection of the search for moving walls: confirmed as ``other`` is but
            over its own recent updates, and by strong detections only.
        hold_velocity : bool
            ``gated`` measured the distance only, and the track's speed stays what the
            speed measurements made it (a Schmidt update: no gain on the speed, its
            variance and covariance kept consistent). For a still wall searched in the
            plain spectrum between searches that measure its speed: a distance-only
            update there moved the speed by 2 cm/s (the two spectra's peaks differ by
            a millimetre or two), across the plain search's limit, and the speed then
            swung by 2 cm/s from one update to the next.

        Returns
        -------
        tuple (distance_m, std_m) or None
            The tracked distance now, only when this update confirmed it.
        """
        out = None
        if self._x is not None:
            x, p = self._predicted(t_s)
            self._x, self._p, self._t = x, p, t_s
            if gated is not None:
                r_d = (self.config.measurement_inflation * max(gated.std_m, 2e-4)) ** 2
                if velocity_m_s is None:
                    self._x, self._p = _update_distance(x, p, lag_s, float(gated.distance_m), r_d,
                                                        velocity_gain=not hold_velocity)
                else:
                    self._x, self._p = _update_distance_velocity(
                        x, p, lag_s, float(gated.distance_m), r_d, float(velocity_m_s),
                        velocity_std_m_s ** 2)
                self._last_hit_t = t_s
                out = (self._x[0], max(math.sqrt(self._p[0]), gated.std_m))
            elif t_s - self._last_hit_t > self.config.coast_s:
                self._x = self._p = self._t = None
        kept = self._x
        self._tentative(t_s, other, lag_s, self._recent)
        self._tentative(t_s, moving, lag_s, self._recent_moving)
        if out is not None and self._x is not kept:
            # Another reflector took the track over in this update: the distance just
            # made is the old track's, and its lag would be corrected with the new
            # one's speed (a wall 0.74 m away went out at 0.67 m on PX4 SIH). Nothing
            # this update; the new track reports from the next.
            out = None
        return out

    def _tentative(self, t_s: float, det: Detection | None, lag_s: float, kept: deque) -> None:
        cfg = self.config
        kept.append(None if det is None else (
            t_s, det.distance_m, det.std_m, det.z >= cfg.strong_margin * det.threshold_z))
        recent = list(kept)[-cfg.confirm_window:]
        hits = [r for r in recent if r is not None]
        if len(hits) < cfg.confirm_hits:
            return
        newest = hits[-1]

        def consistent_with_newest(rows):
            return [r for r in rows if r is not None and abs(r[1] - newest[1])
                    <= cfg.gate_min_m + cfg.max_speed_m_s * (newest[0] - r[0])]

        consistent = consistent_with_newest(hits)
        if len(consistent) < cfg.confirm_hits:
            return
        strong = all(r[3] for r in consistent[-cfg.confirm_hits:])
        if not strong:
            if kept is self._recent_moving:
                return          # marginal moving detections never confirm
            # Marginal: as many consistent hits over the longer window.
            consistent = consistent_with_newest(kept)
            if len(consistent) < self.confirm_hits_weak:
                return
        missing = self._x is None or t_s - self._last_hit_t > 0.0
        nearer = self._x is not None and newest[1] < self._x[0] - self.config.gate_min_m
        # A nearer reflector replaces even a track that is being hit, when it is steady
        # in every one of the last updates: the first reflection of a wall is its
        # nearest image (a wall-floor double reflection, say, lies farther), and a
        # nearer wall matters more. Only a strong one, whether the track was hit or
        # not: on PX4 SIH the vehicle's own residue 0.13-0.16 m ahead, marginal and
        # steady, took over a wall 0.75 m away, and went out as its distance.
        steady = (len(hits) == cfg.confirm_window
                  and all(abs(r[1] - newest[1]) <= 2 * cfg.gate_min_m for r in hits))
        if self._x is None or (nearer and strong and (missing or steady)) or (
                self._last_hit_t is not None and t_s - self._last_hit_t > self.config.coast_s / 2):
            ts = np.array([r[0] for r in consistent])
            ds = np.array([r[1] for r in consistent])
            v = float(np.polyfit(ts, ds, 1)[0]) if np.ptp(ts) > 0 else 0.0
            v = float(np.clip(v, -self.config.max_speed_m_s, self.config.max_speed_m_s))
            if self.still:
                v = 0.0
            self._x = (float(newest[1]) + lag_s * v, v)
            var_d = max(newest[2], 1e-3) ** 2 * 4
            self._p = (float(var_d), 0.0, 0.0, 0.0 if self.still else 0.3 ** 2)
            self._t = t_s
            self._last_hit_t = t_s
            self._recent.clear()
            self._recent_moving.clear()


def _update_distance(x, p, lag_s: float, z_m: float, r_m2: float, velocity_gain: bool = True):
    """Kalman update of ``(x, p)`` with a distance measured at the window's centroid,
    ``z = d - lag * v`` (variance ``r_m2``); without ``velocity_gain`` the speed is
    left as it is (Schmidt's consider update: the distance's gain is the optimal one
    for a fixed speed, and ``p`` follows the Joseph form for that gain)."""
    d, v = x
    p00, p01, p10, p11 = p
    # P h' and h P h' + r with h = [1, -lag]
    ph0, ph1 = p00 - p01 * lag_s, p10 - p11 * lag_s
    s = ph0 - ph1 * lag_s + r_m2
    k0, k1 = ph0 / s, ph1 / s
    innovation = z_m - (d - lag_s * v)
    if not velocity_gain:
        # (I - K h) P (I - K h)' + K r K' with K = [k0, 0]': the speed's row is kept.
        a00, a01 = 1.0 - k0, k0 * lag_s
        q01 = a00 * p01 + a01 * p11
        q00 = a00 * (a00 * p00 + a01 * p10) + a01 * q01 + k0 * k0 * r_m2
        return (d + k0 * innovation, v), (q00, q01, q01, p11)
    # (I - K h) P
    a00, a01, a10, a11 = 1.0 - k0, k0 * lag_s, -k1, 1.0 + k1 * lag_s
    return ((d + k0 * innovation, v + k1 * innovation),
            (a00 * p00 + a01 * p10, a00 * p01 + a01 * p11,
             a10 * p00 + a11 * p10, a10 * p01 + a11 * p11))


def _update_distance_velocity(x, p, lag_s: float, z_m: float, r_m2: float, v_m_s: float,
                              r_v2: float):
    """Kalman update with a distance (as in :func:`_update_distance`) and a speed
    measured together, ``H = [[1, -lag], [0, 1]]``, ``R = diag(r_m2, r_v2)``."""
    d, v = x
    p00, p01, p10, p11 = p
    # B = P H' (columns: P h1', P h2'), S = H P H' + R
    b00, b01 = p00 - p01 * lag_s, p01
    b10, b11 = p10 - p11 * lag_s, p11
    s00 = b00 - b10 * lag_s + r_m2
    s01 = b01 - b11 * lag_s
    s10 = b10
    s11 = b11 + r_v2
    det = s00 * s11 - s01 * s10
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    # K = B S^-1
    k00, k01 = b00 * i00 + b01 * i10, b00 * i01 + b01 * i11
    k10, k11 = b10 * i00 + b11 * i10, b10 * i01 + b11 * i11
    e0, e1 = z_m - (d - lag_s * v), v_m_s - v
    # (I - K H) P, K H = [[k00, -k00 lag + k01], [k10, -k10 lag + k11]]
    a00, a01 = 1.0 - k00, k00 * lag_s - k01
    a10, a11 = -k10, 1.0 + k10 * lag_s - k11
    return ((d + k00 * e0 + k01 * e1, v + k10 * e0 + k11 * e1),
            (a00 * p00 + a01 * p10, a00 * p01 + a01 * p11,
             a10 * p00 + a11 * p10, a10 * p01 + a11 * p11))
