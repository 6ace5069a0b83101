"""What the simulated autopilot does with ``DISTANCE_SENSOR``: :class:`DistanceSensors`.

Consumed like ArduPilot's MAVLink proximity/rangefinder backends: the latest reading per
(sensor id, orientation), ArduPilot's 500 ms timeout (``STATUSTEXT "PRX1: No Data"``),
the forward obstacle for simple avoidance, the proximity arming check, and the counts
and staleness episodes of the report (details in :mod:`sim.autopilot`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from mavlink_bridge import messages as mm

#: The simulated autopilot's one logger (its lines read ``sim.autopilot``, whichever
#: module of it speaks).
log = logging.getLogger("sim.autopilot")

#: ArduPilot's MAVLink proximity/rangefinder timeout, s.
DISTANCE_SENSOR_TIMEOUT_S = 0.5


@dataclass
class _SensorState:
    sensor_id: int
    orientation: int
    received: int = 0
    in_range: int = 0
    out_of_range: int = 0
    repeated_timestamp: int = 0
    last: dict | None = None
    last_time_boot_ms: int | None = None
    last_reading_s: float | None = None
    healthy: bool = False
    distance_cm: int | None = None
    episodes: list = field(default_factory=list)

    @property
    def name(self) -> str:
        prefix = "RNGFND" if self.orientation == mm.MAV_SENSOR_ROTATION_PITCH_270 else "PRX"
        return f"{prefix}{self.sensor_id + 1}"

    @property
    def is_proximity(self) -> bool:
        return self.orientation <= mm.MAV_SENSOR_ROTATION_YAW_315 or \
            self.orientation == mm.MAV_SENSOR_ROTATION_PITCH_90


class DistanceSensors:
    """DISTANCE_SENSOR consumption with ArduPilot's 500 ms timeout."""

    def __init__(self, timeout_s: float = DISTANCE_SENSOR_TIMEOUT_S):
        self.timeout_s = timeout_s
        self.sensors: dict[tuple[int, int], _SensorState] = {}

    def handle(self, t_s: float, msg: mm.DistanceSensor) -> None:
        key = (msg.id, msg.orientation)
        s = self.sensors.get(key)
        if s is None:
            s = self.sensors[key] = _SensorState(msg.id, msg.orientation)
            log.info("%s: first DISTANCE_SENSOR (id %d, orientation %d)", s.name, msg.id, msg.orientation)
        s.received += 1
        if s.last_time_boot_ms is not None and msg.time_boot_ms == s.last_time_boot_ms:
            s.repeated_timestamp += 1    # ArduPilot ignores a reading that did not advance
            return
        s.last_time_boot_ms = msg.time_boot_ms
        s.last = {f: getattr(msg, f) for f in ("time_boot_ms", "min_distance_cm", "max_distance_cm",
                                               "current_distance_cm", "type", "id", "orientation",
                                               "covariance_cm2", "signal_quality")}
        if msg.min_distance_cm <= msg.current_distance_cm <= msg.max_distance_cm:
            s.in_range += 1
            s.distance_cm = msg.current_distance_cm
        else:
            s.out_of_range += 1       # no obstacle in this sector, but the sensor is alive
            s.distance_cm = None
        s.last_reading_s = t_s
        if not s.healthy:
            s.healthy = True
            if s.episodes and s.episodes[-1]["recovered_at_s"] is None:
                s.episodes[-1]["recovered_at_s"] = round(t_s, 4)
                log.info("%s: data again after %.2f s", s.name, t_s - s.episodes[-1]["stale_at_s"])

    def check(self, t_s: float) -> list[str]:
        """Mark sensors without a reading for the timeout; return their STATUSTEXTs."""
        texts = []
        for s in self.sensors.values():
            if s.healthy and s.last_reading_s is not None and t_s - s.last_reading_s > self.timeout_s:
                s.healthy = False
                s.distance_cm = None
                s.episodes.append({"last_reading_s": round(s.last_reading_s, 4),
                                   "stale_at_s": round(t_s, 4),
                                   "stale_after_s": round(t_s - s.last_reading_s, 4),
                                   "recovered_at_s": None})
                log.warning("%s: No Data (%.0f ms without DISTANCE_SENSOR)", s.name,
                            1000 * (t_s - s.last_reading_s))
                texts.append(f"{s.name}: No Data")
        return texts

    def forward_obstacle_m(self) -> float | None:
        """Latest in-range reading of a healthy forward (orientation 0) sensor, m, or None."""
        readings = [s.distance_cm for s in self.sensors.values()
                    if s.orientation == mm.MAV_SENSOR_ROTATION_NONE and s.healthy and s.distance_cm is not None]
        return 0.01 * min(readings) if readings else None

    def proximity_problem(self) -> str | None:
        """Why arming would fail with a proximity backend configured, or None."""
        prx = [s for s in self.sensors.values() if s.is_proximity]
        if not prx:
            return "PRX1: No Data"
        for s in prx:
            if not s.healthy:
                return f"{s.name}: No Data"
        return None

    def reboot(self) -> None:
        """A new boot forgets liveness (the counters stay for the report)."""
        for s in self.sensors.values():
            s.healthy = False
            s.last_reading_s = None
            s.last_time_boot_ms = None
            s.distance_cm = None

    def report(self) -> dict:
        sensors = []
        for s in self.sensors.values():
            sensors.append({"name": s.name, "id": s.sensor_id, "orientation": s.orientation,
                            "received": s.received, "in_range": s.in_range,
                            "out_of_range": s.out_of_range, "repeated_timestamp": s.repeated_timestamp,
                            "healthy": s.healthy, "last": s.last, "staleness_episodes": s.episodes})
        return {"received": sum(s.received for s in self.sensors.values()),
                "in_range": sum(s.in_range for s in self.sensors.values()),
                "out_of_range": sum(s.out_of_range for s in self.sensors.values()),
                "repeated_timestamp": sum(s.repeated_timestamp for s in self.sensors.values()),
                "timeout_s": self.timeout_s, "sensors": sensors}


__all__ = ["DistanceSensors", "DISTANCE_SENSOR_TIMEOUT_S"]
