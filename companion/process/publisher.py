"""What the companion tells the autopilot about each estimate: ``DISTANCE_SENSOR``.

:class:`Publisher` turns one :class:`~companion.estimation.estimator.Estimate` into the
sensor state of :mod:`companion.process.policy` and the messages that state calls
for (the wall's ``DISTANCE_SENSOR``, the floor's downward one, the ``ACW_DIST`` /
``ACW_FLOOR`` named values), says the state changes a pilot must hear ("wall at",
"estimate lost", "estimate back"), and keeps the latest confident measurement for
wall-hold. No clock and no link: times come in as arguments, messages go out through
``send``, texts through ``say(text, warning)``.
"""

from __future__ import annotations

import logging
import math
from typing import Callable

from companion.control.wallhold import Measurement
from companion.process.config import CompanionConfig
from companion.process.policy import SensorState, classify, floor_reading_for, reading_for
from companion.process.stats import CompanionStats
from companion.process.vehicle import VehicleState

log = logging.getLogger(__name__)


class Publisher:
    """Estimates in, ``DISTANCE_SENSOR`` out (see the module docstring).

    Parameters
    ----------
    config : CompanionConfig
        Its ``sensor`` and ``logging`` sections; replace :attr:`config` when it changes.
    vehicle : VehicleState
    send : callable
        ``send(message)``: hand a :mod:`mavlink_bridge.messages` dataclass to the link.
    say : callable
        ``say(text, warning)``: a ``STATUSTEXT`` and a log line.
    time_boot_ms : callable
        ``() -> int``: the companion's boot time for the messages' timestamps.
    stats : CompanionStats
    """

    def __init__(self, config: CompanionConfig, vehicle: VehicleState, *,
                 send: Callable[[object], None], say: Callable[[str, bool], None],
                 time_boot_ms: Callable[[], int], stats: CompanionStats):
        self.config = config
        self.vehicle = vehicle
        self._send = send
        self._say = say
        self._time_boot_ms = time_boot_ms
        self._stats = stats
        #: The sensor state of the latest update (None before the first).
        self.state: SensorState | None = None
        self._had_estimate = False
        #: ``vehicle.armed_at_s`` of the arming the last confident estimate came in.
        self._measured_armed_at: float | None = None
        #: The latest confident estimate, for wall-hold.
        self.measurement: Measurement | None = None
        #: The latest DISTANCE_SENSOR sent (for MAV_CMD_REQUEST_MESSAGE).
        self.last_reading = None

    def estimate_lost_now(self) -> None:
        """A fault while measuring: "estimate lost" at once (the sensor state is FAULT)."""
        if self.state is SensorState.MEASURING:
            self._say("estimate lost", True)
            self.state = SensorState.FAULT

    def publish(self, e, arrived_s: float, now_s: float, fault: str | None) -> None:
        """One estimate ``e``, made of audio that arrived at ``arrived_s``, at ``now_s``,
        while ``fault`` (or None) keeps the sensor from measuring."""
        from mavlink_bridge import messages as m

        vehicle = self.vehicle
        ready = e.reason not in ("filling window",) and not (e.reason or "").startswith("throttle")
        armed_at = vehicle.armed_at_s
        state = classify(autopilot_known=vehicle.autopilot_known(now_s),
                         armed=vehicle.armed, since_armed_s=vehicle.since_armed_s(now_s),
                         fault=fault, estimate_distance_m=e.distance_m, estimate_ready=ready,
                         config=self.config.sensor,
                         measured_since_armed=armed_at is not None
                         and self._measured_armed_at == armed_at)
        self._stats.states[state.value] = self._stats.states.get(state.value, 0) + 1
        if state is not self.state:
            self._say_change(state, e)
        if state is SensorState.MEASURING:
            self._had_estimate = True
            self._measured_armed_at = armed_at
            self.measurement = Measurement(t_s=arrived_s, distance_m=e.distance_m,
                                           rate_m_s=e.velocity_m_s)
            if self.config.logging.named_values:
                self._send(m.NamedValueFloat(time_boot_ms=self._time_boot_ms(),
                                             name="ACW_DIST", value=float(e.distance_m)))
        if (self.config.logging.named_values and e.floor_m is not None
                and state in (SensorState.MEASURING, SensorState.NO_ESTIMATE)):
            self._send(m.NamedValueFloat(time_boot_ms=self._time_boot_ms(), name="ACW_FLOOR",
                                         value=float(e.floor_m)))
        if self.config.sensor.report_floor:
            self._publish_floor(e, state)
        reading = reading_for(state, distance_m=e.distance_m, std_m=e.std_m, quality=e.quality,
                              config=self.config.sensor)
        if reading is None:
            self._stats.silent_updates += 1
            return
        self.last_reading = self._distance_sensor(reading, self.config.sensor.id,
                                                  self.config.sensor.orientation)
        self._send(self.last_reading)
        if reading.keepalive:
            self._stats.keepalives_sent += 1
        else:
            self._stats.readings_sent += 1

    def _say_change(self, state: SensorState, e) -> None:
        log.info("sensor: %s%s", state.value, f" ({e.reason})" if e.reason else "")
        if self.state is SensorState.MEASURING and state is SensorState.NO_ESTIMATE:
            self._say("estimate lost", True)
        elif state is SensorState.MEASURING and self._had_estimate:
            self._say(f"estimate back: {e.distance_m:.2f} m", False)
        elif state is SensorState.MEASURING:
            self._say(f"wall at {e.distance_m:.2f} m", False)
        self.state = state

    def _publish_floor(self, e, state: SensorState) -> None:
        """The floor as a downward DISTANCE_SENSOR (``sensor.report_floor``), with the
        wall sensor's id + 1."""
        from mavlink_bridge import messages as m

        reading = floor_reading_for(state, floor_m=e.floor_m, std_m=e.floor_std_m,
                                    quality=e.floor_quality, config=self.config.sensor)
        if reading is None:
            return
        self._send(self._distance_sensor(reading, self.config.sensor.id + 1,
                                         m.MAV_SENSOR_ROTATION_PITCH_270))
        if not reading.keepalive:
            self._stats.floor_readings_sent += 1

    def _distance_sensor(self, reading, sensor_id: int, orientation: int):
        from mavlink_bridge import messages as m

        s = self.config.sensor
        return m.DistanceSensor(
            time_boot_ms=self._time_boot_ms(), min_distance_cm=reading.min_distance_cm,
            max_distance_cm=reading.max_distance_cm,
            current_distance_cm=reading.current_distance_cm, type=s.type, id=sensor_id,
            orientation=orientation, covariance_cm2=reading.covariance_cm2,
            horizontal_fov_rad=math.radians(s.horizontal_fov_deg),
            vertical_fov_rad=math.radians(s.vertical_fov_deg),
            signal_quality=reading.signal_quality)
