"""The simulated clock of :mod:`sim.autopilot`: :class:`SimClock`.

Everything the simulated autopilot does runs on it: stream rates, ``time_boot_ms``,
timeouts, the run's duration and the audio's pacing, ``speed`` times the wall clock.
"""

from __future__ import annotations

import time


class SimClock:
    """Simulated time since start, ``speed`` times the monotonic clock, s."""

    def __init__(self, speed: float = 1.0):
        self.speed = float(speed)
        self._t0 = time.monotonic()

    def now_s(self) -> float:
        return (time.monotonic() - self._t0) * self.speed

    def wall_delay_s(self, sim_delay_s: float) -> float:
        """Wall-clock time that ``sim_delay_s`` of simulated time takes."""
        return max(sim_delay_s, 0.0) / self.speed


__all__ = ["SimClock"]
