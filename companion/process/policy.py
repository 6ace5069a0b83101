"""What the companion tells the autopilot, state by state (pure: no I/O, no clock).

ArduPilot's MAVLink rangefinder (``RNGFND1_TYPE=10``) and proximity (``PRX1_TYPE=2``)
backends and PX4's collision prevention drop a sensor after 500 ms without a
``DISTANCE_SENSOR``. The proximity backend's "No Data" also blocks arming -- and before
arming the propellers are still, so an acoustic sensor has nothing to hear. The
policy, for each state of the vehicle and the sensor:

=========================  ===================================================  ==========
state                      what is sent                                         why
=========================  ===================================================  ==========
no autopilot yet / lost    nothing                                              no one to tell
disarmed                   keep-alive: ``max_distance + 1 cm``, quality 1       props still: nothing
                                                                                to hear; the
                                                                                backend stays alive
spinning up (armed, less   keep-alive, as above                                 the window is not yet
than ``spinup_s``, no                                                           full of flight noise
estimate yet since arming)
flying, confident          the distance (cm), quality 2-100 from the estimate,  a measurement
estimate                   covariance from its standard deviation
flying, no confident       nothing: the autopilot's 500 ms timeout reports      never a made-up value,
estimate                   "no data"                                            never "no wall" when
                                                                                we do not know
audio lost, throttle       nothing (and the heartbeat says CRITICAL)            the same
stale, estimator failed
=========================  ===================================================  ==========

A keep-alive lies outside the message's own ``[min, max]``: ArduPilot's proximity
backend then clears that sector (no obstacle) but counts the sensor alive, and its
rangefinder reports "out of range high"; ``signal_quality`` 1 is MAVLink's "invalid
signal". It is sent only while the vehicle is disarmed or spinning up on the ground,
where there is nothing to avoid; once the spin-up time is over the sensor either
measures or says nothing. A confident wall closer than ``min_distance`` is reported
at ``min_distance`` (a proximity backend would drop a smaller value and so forget a
wall that is there). Spinning up starts only with an arming the companion sees happen
(a disarmed heartbeat, then an armed one): a vehicle already armed when first heard
(the companion restarted in flight, the link back after a loss) may be flying, so it
gets no keep-alives.

The throttle counts as stale (a fault) while the vehicle is armed and no throttle
message came for ``throttle.stale_s``, except in the first ``throttle.stale_s`` after
the autopilot was found, while its stream is being requested.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from companion.process.config import SensorConfig


class SensorState(str, Enum):
    NO_AUTOPILOT = "no autopilot"
    DISARMED = "disarmed"
    SPINNING_UP = "spinning up"
    MEASURING = "measuring"
    NO_ESTIMATE = "no confident estimate"
    FAULT = "fault"


@dataclass(frozen=True)
class Reading:
    """One ``DISTANCE_SENSOR`` to send (all units as the message wants them)."""

    current_distance_cm: int
    min_distance_cm: int
    max_distance_cm: int
    covariance_cm2: int
    signal_quality: int
    keepalive: bool


#: MAVLink's "unknown" covariance.
COVARIANCE_UNKNOWN = 255


def classify(*, autopilot_known: bool, armed: bool, since_armed_s: float | None,
             fault: str | None, estimate_distance_m: float | None, estimate_ready: bool,
             config: SensorConfig, measured_since_armed: bool = False) -> SensorState:
    """The state of the policy table for one update.

    Parameters
    ----------
    autopilot_known : bool
        An autopilot heartbeat arrived within the timeout.
    armed : bool
    since_armed_s : float or None
        Time since the vehicle armed, s.
    fault : str or None
        Audio lost, throttle stale, estimator failure ... (None when healthy).
    estimate_distance_m : float or None
        This update's confident distance.
    estimate_ready : bool
        The estimator has a full window of usable audio (it could measure).
    measured_since_armed : bool
        A confident estimate was reported since the vehicle armed: the spin-up is
        over (a keep-alive now would clear a wall that was just reported).
    """
    if not autopilot_known:
        return SensorState.NO_AUTOPILOT
    if not armed:
        return SensorState.DISARMED
    spinning = (since_armed_s is not None and since_armed_s < config.spinup_s
                and not measured_since_armed)
    if estimate_distance_m is not None and fault is None:
        return SensorState.MEASURING
    if spinning and not estimate_ready:
        return SensorState.SPINNING_UP
    if fault is not None:
        return SensorState.FAULT
    return SensorState.NO_ESTIMATE


def reading_for(state: SensorState, *, distance_m: float | None, std_m: float | None,
                quality: int, config: SensorConfig) -> Reading | None:
    """The ``DISTANCE_SENSOR`` to send in ``state``, or None (send nothing)."""
    lo = int(round(config.min_distance_m * 100))
    hi = int(round(config.max_distance_m * 100))
    if state in (SensorState.DISARMED, SensorState.SPINNING_UP):
        if not config.keepalive:
            return None
        return Reading(hi + 1, lo, hi, COVARIANCE_UNKNOWN, 1, True)
    if state is not SensorState.MEASURING or distance_m is None:
        return None
    cm = min(max(int(round(distance_m * 100)), lo), 65534)
    # 1 means "invalid" in MAVLink: a measurement is at least 2.
    return Reading(cm, lo, hi, _covariance_cm2(std_m), int(min(100, max(2, quality))), False)


def floor_reading_for(state: SensorState, *, floor_m: float | None, std_m: float | None,
                      quality: int, config: SensorConfig) -> Reading | None:
    """The downward ``DISTANCE_SENSOR`` (the floor, ``sensor.report_floor``) in ``state``
    (the forward sensor's, see :func:`classify`), or None (send nothing).

    * Disarmed or spinning up (on the ground): a keep-alive at ``floor_min_distance_m``
      - 1 cm, quality 1, when ``sensor.keepalive``. ArduPilot's rangefinder pre-arm check
      fails on "No Data" but passes "out of range low", which is the truth on the
      ground: the microphone stands lower than the minimum (``mic_height_on_ground_m <
      floor_min_distance_m`` is checked with the configuration).
    * Flying: a confident floor estimate inside ``[floor_min_distance_m,
      floor_max_distance_m]``; otherwise nothing, so that the autopilot's rangefinder
      reads "no data" and it relies on its barometer. No made-up value, never "out of
      range high" because a weak floor was not heard.
    * No autopilot, or a fault: nothing.
    """
    lo = int(round(config.floor_min_distance_m * 100))
    hi = int(round(config.floor_max_distance_m * 100))
    if state in (SensorState.DISARMED, SensorState.SPINNING_UP):
        if not config.keepalive:
            return None
        return Reading(max(lo - 1, 0), lo, hi, COVARIANCE_UNKNOWN, 1, True)
    if state not in (SensorState.MEASURING, SensorState.NO_ESTIMATE) or floor_m is None:
        return None
    cm = int(round(floor_m * 100))
    if not lo <= cm <= hi:
        return None
    return Reading(cm, lo, hi, _covariance_cm2(std_m), int(min(100, max(2, quality))), False)


def _covariance_cm2(std_m: float | None) -> int:
    """``DISTANCE_SENSOR.covariance`` (cm², 1-254; 255 unknown) of a 1-sigma spread."""
    if std_m is None or not math.isfinite(std_m):
        return COVARIANCE_UNKNOWN
    return int(min(254, max(1, math.ceil((std_m * 100) ** 2))))
