"""Tracking and gating of wall detections over time (pure: time comes in as ``t_s``).

A constant-velocity Kalman filter follows the wall distance. The estimator's spectra
are averaged over a window, so each measurement describes the wall as it was at the
window's centroid, ``lag_s`` before the newest sample: the measurement model is
``z = d - lag_s * v``, which removes the averaging lag for a moving wall.

A track is confirmed after ``confirm_hits`` mutually consistent detections within the
last ``confirm_window`` updates (M-of-N), which keeps isolated noise peaks (no wall)
from ever being reported. It is dropped after ``coast_s`` without a detection inside
its gate. A consistent set of detections elsewhere replaces it when it has been
missing or when the new wall is nearer (a wall closer than the tracked one matters
more).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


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
    coast_s: float = 0.4
    gate_sigmas: float = 4.0
    gate_min_m: float = 0.02
    gate_max_m: float = 0.06
    max_speed_m_s: float = 2.0
    measurement_inflation: float = 4.0


class WallTracker:
    """Kalman tracker over one wall distance. See the module docstring."""

    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.config = config
        self._x = None            # state [d, v] of the confirmed track
        self._p = None
        self._t = None
        self._last_hit_t = None
        self._recent = deque(maxlen=config.confirm_window)   # tentative detections (t, d) or None

    @property
    def confirmed(self) -> bool:
        return self._x is not None

    @property
    def velocity_m_s(self) -> float | None:
        return None if self._x is None else float(self._x[1])

    def reset(self) -> None:
        self._x = self._p = self._t = self._last_hit_t = None
        self._recent.clear()

    # -------------------------------------------------------------- Kalman steps
    def _predicted(self, t_s: float):
        dt = max(0.0, t_s - self._t)
        f = np.array([[1.0, dt], [0.0, 1.0]])
        q = self.config.accel_std_m_s2 ** 2 * np.array(
            [[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        return f @ self._x, f @ self._p @ f.T + q

    def gate(self, t_s: float, lag_s: float, measurement_std_m: float):
        """Where the next measurement should fall: ``(centre_m, half_width_m)`` or None."""
        if self._x is None:
            return None
        x, p = self._predicted(t_s)
        h = np.array([1.0, -lag_s])
        s = float(h @ p @ h) + measurement_std_m ** 2
        # Capped: a track that needs a wider gate than gate_max_m has lost its wall.
        half = min(max(self.config.gate_min_m, self.config.gate_sigmas * np.sqrt(s)),
                   self.config.gate_max_m)
        return float(h @ x), half

    # -------------------------------------------------------------- update
    def update(self, t_s: float, gated: Detection | None, other: Detection | None,
               lag_s: float, velocity_m_s: float | None = None,
               velocity_std_m_s: float | None = None):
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
                h = np.array([[1.0, -lag_s]])
                zm = np.array([gated.distance_m])
                r = [(self.config.measurement_inflation * max(gated.std_m, 2e-4)) ** 2]
                if velocity_m_s is not None:
                    h = np.vstack([h, [0.0, 1.0]])
                    zm = np.append(zm, velocity_m_s)
                    r.append(velocity_std_m_s ** 2)
                s = h @ p @ h.T + np.diag(r)
                k = p @ h.T @ np.linalg.inv(s)
                self._x = x + k @ (zm - h @ x)
                self._p = (np.eye(2) - k @ h) @ p
                self._last_hit_t = t_s
                out = (float(self._x[0]), float(max(np.sqrt(self._p[0, 0]), gated.std_m)))
            elif t_s - self._last_hit_t > self.config.coast_s:
                self._x = self._p = self._t = None
        self._tentative(t_s, other, lag_s)
        return out

    def _tentative(self, t_s: float, det: Detection | None, lag_s: float) -> None:
        self._recent.append(None if det is None else (t_s, det.distance_m, det.std_m))
        hits = [r for r in self._recent if r is not None]
        if len(hits) < self.config.confirm_hits:
            return
        newest = hits[-1]
        consistent = [r for r in hits
                      if abs(r[1] - newest[1]) <= self.config.gate_min_m
                      + self.config.max_speed_m_s * (newest[0] - r[0])]
        if len(consistent) < self.config.confirm_hits:
            return
        missing = self._x is None or t_s - self._last_hit_t > 0.0
        nearer = self._x is not None and newest[1] < self._x[0] - self.config.gate_min_m
        if self._x is None or (missing and nearer) or (self._last_hit_t is not None
                                                       and t_s - self._last_hit_t > self.config.coast_s / 2):
            ts = np.array([r[0] for r in consistent])
            ds = np.array([r[1] for r in consistent])
            v = float(np.polyfit(ts, ds, 1)[0]) if np.ptp(ts) > 0 else 0.0
            v = float(np.clip(v, -self.config.max_speed_m_s, self.config.max_speed_m_s))
            self._x = np.array([newest[1] + lag_s * v, v])
            self._p = np.diag([max(newest[2], 1e-3) ** 2 * 4, 0.3 ** 2])
            self._t = t_s
            self._last_hit_t = t_s
            self._recent.clear()
