"""Who may fly the vehicle: wall-hold engagement, its commands and its failsafes (pure).

:class:`WallHoldSupervisor` sits between the pure controller
(:class:`companion.control.wallhold.WallHoldController`) and the companion loop. It decides when
the controller may send setpoints and answers the ground station's ``MAV_CMD_USER_1``;
it does no I/O (the loop sends what it returns), so every rule below is tested alone.

Rules (the autopilot keeps authority)
-------------------------------------
* Setpoints only while the autopilot is armed in GUIDED (ArduPilot) or OFFBOARD (PX4),
  as its heartbeat says. When the pilot changes mode, disarms, or the autopilot is lost,
  wall-hold is off at once (no further setpoint) and stays off until asked again.
* Asked for by ``[wallhold] engage = true`` / ``companion run --wall-hold D`` (a standing
  request: engages when the vehicle is next armed in GUIDED, once) or by ``COMMAND_LONG``
  ``MAV_CMD_USER_1`` (31010) to the companion's component: param1 = 1 engage (param2 = set
  distance in m, 0 or NaN keeps the current one; while engaged it changes the set
  distance), param1 = 0 disengage. Answered with ``COMMAND_ACK``: ACCEPTED;
  TEMPORARILY_REJECTED when the vehicle is not armed in GUIDED/OFFBOARD or no wall is
  measured now (on PX4 an armed vehicle with a wall measured is ACCEPTED as a standing
  request: PX4 enters OFFBOARD only while setpoints already stream, so zero-velocity
  setpoints go out until the pilot selects OFFBOARD, which engages); DENIED for a distance outside the sensor's range or inside the minimum
  safe distance, or a param1 other than 0/1. Every refusal also gives the reason as a
  ``STATUSTEXT``.
* Failsafes are the controller's: no confident estimate for ``lost_timeout_s`` -> the
  hold goes on on the wall position fused with the autopilot's local position for up to
  ``coast_s`` while that stays certain enough; then, or at once when the throttle or
  audio is lost, zero velocity for ``brake_s``, then no setpoints, so the autopilot's
  own guided timeout takes over; holding resumes when the estimate is back (the vehicle
  is still in GUIDED, so the pilot has not taken over). PX4 leaves OFFBOARD one second
  (``COM_OF_LOSS_T``) after the last setpoint and flies its offboard-loss failsafe
  (Return, by default without RC), so there the brake ends in a position setpoint
  instead: the local position where the brake ended, streamed at ``rate_hz``, which
  PX4 holds on its own estimate (not on the velocity, which may be tenths of a m/s
  off) as ArduCopter holds after its guided timeout; holding resumes when the
  estimate is back.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from companion.errors import ConfigError
from companion.control.wallhold import (SETPOINTS_STOPPED, Command, HoldState, Measurement,
                                        axis_vector, body_from_ned, make_controller,
                                        velocity_along)
# The COMMAND_LONG command that engages / disengages wall-hold (re-exported for the loop).
from mavlink_bridge.messages import MAV_CMD_USER_1  # noqa: F401

log = logging.getLogger(__name__)

#: The rate hint's look-back on the local position, s (:meth:`WallHoldSupervisor.velocity_toward`):
#: over it the velocity's offset from the position's rate is averaged.
HINT_POSITION_WINDOW_S = 0.5
#: Acceleration setpoints (``wallhold.controller = "acceleration"``): the velocity across
#: the sensor axis is damped by this, (m/s²) per (m/s) (a velocity loop's P gain, as
#: PX4's MPC_XY_VEL_P_ACC, in its default's range).
LATERAL_DAMPING_1_S = 1.5
#: PX4 after the brake holds a local position this far back from where the brake ended,
#: along the sensor axis away from the wall, m: it holds it on its position estimate,
#: which in SIH drifted the vehicle toward the wall at 0.08-0.14 m/s in 3 of 4 dropout
#: flights (closest 0.139-0.165 m, the wall silent 2 s, from 0.21-0.24 m at the brake's
#: end); backing off is the one direction that is known to be safe.
HOLD_BACK_OFF_M = 0.2


@dataclass(frozen=True)
class Setpoint:
    """One velocity setpoint in the body frame (FRD), m/s."""

    vx_m_s: float
    vy_m_s: float
    vz_m_s: float


@dataclass(frozen=True)
class PositionSetpoint:
    """Hold this local position (``LOCAL_POSITION_NED``'s frame: north, east, down), m."""

    north_m: float
    east_m: float
    down_m: float


@dataclass(frozen=True)
class AccelerationSetpoint:
    """One horizontal acceleration setpoint in the local frame (north, east), m/s², with
    a vertical velocity (down, m/s) that holds the height."""

    north_m_s2: float
    east_m_s2: float
    vz_m_s: float = 0.0


@dataclass(frozen=True)
class HoldOutput:
    """What one :meth:`WallHoldSupervisor.step` asks the loop to do.

    Attributes
    ----------
    setpoint : Setpoint, PositionSetpoint, AccelerationSetpoint or None
        Send this setpoint now (None: send nothing now).
    command : Command or None
        The controller's output (for logs and plots), None while off.
    texts : tuple of (str, bool)
        Status texts to send, with True for a warning.
    vehicle_velocity_m_s : float or None
        The vehicle's measured velocity toward the wall the controller was given, m/s
        (None: unknown, or off).
    vehicle_position_m : float or None
        The vehicle's position along the sensor axis the controller was given (m,
        toward the wall, from an arbitrary origin; None: unknown, or off).
    """

    setpoint: Setpoint | PositionSetpoint | AccelerationSetpoint | None
    command: Command | None
    texts: tuple[tuple[str, bool], ...] = ()
    vehicle_velocity_m_s: float | None = None
    vehicle_position_m: float | None = None


@dataclass(frozen=True)
class CommandReply:
    """The answer to a ``MAV_CMD_USER_1``: a MAV_RESULT and the reason of a refusal."""

    result: int
    text: str
    warning: bool = False


class WallHoldSupervisor:
    """Engagement, commands and setpoint timing of wall-hold. See the module docstring.

    Parameters
    ----------
    config : CompanionConfig
    """

    def __init__(self, config):
        self.config = config
        #: What ``wallhold.odometry = "auto"`` resolved to for the autopilot last heard.
        self._odometry = "position"
        self.controller = make_controller(self._resolved(config.wallhold))
        #: A standing request: engage when the vehicle is next armed in GUIDED/OFFBOARD.
        self.requested = bool(config.wallhold.engage)
        self._next_setpoint_s = -math.inf
        self._last_state = HoldState.OFF
        # The vehicle's position along the sensor axis, accumulated from the local
        # position's increments at the heading of each (a sum of small steps: a large
        # distance from the local origin does not turn heading noise into motion).
        self._last_ned: tuple[float, float, float] | None = None
        self._along_m = 0.0
        #: PX4, estimate lost after the brake: the local position held (None: none).
        self._hold_ned: tuple[float, float, float] | None = None
        #: (t, velocity toward, position along the axis) of the last
        #: HINT_POSITION_WINDOW_S, for the rate hint.
        self._hint_history: deque = deque()

    # ------------------------------------------------------------------ settings
    def set_config(self, config) -> None:
        """New settings (a PARAM_SET, a new set distance): the controller keeps its state."""
        self.config = config
        self._use(config.wallhold)              # adopts a changed set distance

    def _resolved(self, wallhold):
        """``wallhold`` with ``odometry = "auto"`` made what the autopilot flies its
        velocity setpoints on (:meth:`_follow_autopilot`), and ``controller =
        "default"`` the controller for it: acceleration setpoints where that is the
        autopilot's EKF velocity (PX4: they bypass its error, docs/wallhold.md) and the
        sensor looks sideways, velocity setpoints elsewhere."""
        if wallhold.odometry == "auto":
            wallhold = replace(wallhold, odometry=self._odometry)
        if wallhold.controller == "default":
            # (Along a vertical axis the height is PX4's, held on vz: velocity setpoints.)
            level = self.config.sensor.orientation in (0, 2, 4, 6)
            wallhold = replace(wallhold, controller="acceleration"
                               if wallhold.odometry == "velocity" and level else "velocity")
        return wallhold

    def _use(self, wallhold) -> None:
        """Give the controller the settings ``wallhold`` resolves to; a new controller
        when they name another one, unless engaged (the one flying goes on)."""
        resolved = self._resolved(wallhold)
        made = make_controller(resolved)
        if type(made) is type(self.controller) or self.engaged:
            self.controller.set_config(resolved)
            return
        if resolved.distance_m == self.controller.config.distance_m:
            try:
                made.set_distance(self.controller.distance_m)   # the one in use stays
            except ConfigError:
                pass                        # refused by the new settings: theirs
        self.controller = made
        log.info("wall-hold: controller \"%s\"", resolved.controller)

    def _follow_autopilot(self, vehicle) -> None:
        """``odometry = "auto"``: PX4's OFFBOARD flies velocity setpoints on its EKF
        velocity, ArduCopter's GUIDED on a position target (docs/wallhold.md); the
        heartbeat says which autopilot this is."""
        want = "velocity" if vehicle.is_px4 else "position"
        if want != self._odometry:
            self._odometry = want
            self._use(self.config.wallhold)
            if self.config.wallhold.odometry == "auto":
                log.info("wall-hold: PX4 flies velocity setpoints on its EKF velocity: "
                         "odometry \"velocity\"" if want == "velocity" else
                         "wall-hold: odometry \"position\"")

    @property
    def engaged(self) -> bool:
        return self.controller.state is not HoldState.OFF

    @property
    def wants_motion(self) -> bool:
        """Wall-hold is engaged or asked for: the vehicle's velocity is needed."""
        return self.requested or self.engaged

    # ------------------------------------------------------------------ commands
    def on_user_command(self, params, now_s: float, vehicle, measurement_fresh: bool) -> CommandReply:
        """Answer ``MAV_CMD_USER_1`` with ``params`` (7 floats)."""
        from mavlink_bridge import messages as m

        enable, distance = params[0], params[1]
        if enable == 0:
            self.requested = False
            if self.engaged:
                self.controller.disengage(now_s, "ground station")
                return CommandReply(m.MAV_RESULT_ACCEPTED, "wall-hold off: ground station")
            return CommandReply(m.MAV_RESULT_ACCEPTED, "wall-hold already off")
        if enable != 1:
            return CommandReply(m.MAV_RESULT_DENIED,
                                f"hold refused: param1 {enable:g} (1 on, 0 off)", True)
        target = self.controller.distance_m if not (math.isfinite(distance) and distance > 0) \
            else float(distance)
        s = self.config.sensor
        reason = self.controller.check_distance(target, min_m=s.min_distance_m,
                                                max_m=s.max_distance_m)
        if reason is not None:
            return CommandReply(m.MAV_RESULT_DENIED, f"hold refused: {reason}", True)
        if self.engaged:
            self.controller.set_distance(target)
            return CommandReply(m.MAV_RESULT_ACCEPTED, f"wall-hold set distance {target:.2f} m")
        px4_waiting = not vehicle.in_offboard_control() and vehicle.is_px4 and vehicle.armed
        if px4_waiting and measurement_fresh:
            # PX4: a standing request; setpoints stream so that OFFBOARD can be selected.
            self.controller.set_distance(target)
            self.requested = True
            return CommandReply(m.MAV_RESULT_ACCEPTED,
                                f"hold ready at {target:.2f} m: select OFFBOARD")
        if not vehicle.in_offboard_control() and not px4_waiting:
            return CommandReply(m.MAV_RESULT_TEMPORARILY_REJECTED,
                                f"hold refused: not armed in {self._mode_wanted(vehicle)}",
                                True)
        if not measurement_fresh:
            return CommandReply(m.MAV_RESULT_TEMPORARILY_REJECTED,
                                "hold refused: no wall measured", True)
        self.requested = False
        events = self.controller.engage(now_s, target)
        return CommandReply(m.MAV_RESULT_ACCEPTED, events[0] if events else
                            f"wall-hold on: {target:.2f} m")

    @classmethod
    def _mode_wanted(cls, vehicle) -> str:
        return "OFFBOARD" if vehicle.is_px4 else "GUIDED"

    # ------------------------------------------------------------------ loop
    def step(self, now_s: float, vehicle, measurement: Measurement | None,
             fault: str | None) -> HoldOutput:
        """Engage/disengage from the vehicle's state, run the controller, time setpoints."""
        texts: list[tuple[str, bool]] = []
        self._follow_autopilot(vehicle)
        allowed = vehicle.autopilot_known(now_s) and vehicle.in_offboard_control()
        if self.engaged and not allowed:
            why = ("autopilot lost" if not vehicle.autopilot_known(now_s) else
                   "disarmed" if not vehicle.armed else f"mode {vehicle.mode_name()}")
            texts += [(t, True) for t in self.controller.disengage(now_s, why)]
            self.requested = False
        elif not self.engaged and self.requested and allowed:
            self.requested = False
            texts += [(t, False) for t in self.controller.engage(now_s, None)]
        if not self.engaged:
            self._last_state = HoldState.OFF
            if self._pre_stream(now_s, vehicle) and self._due(now_s, False):
                return HoldOutput(Setpoint(0.0, 0.0, 0.0), None, tuple(texts))
            return HoldOutput(None, None, tuple(texts))
        toward = self.measured_velocity_toward(now_s, vehicle)
        position = self.position_toward(now_s, vehicle)
        cmd = self.controller.update(now_s, measurement, toward, fault, position)
        hold_here = self._position_hold(now_s, vehicle, cmd.state)
        for text in cmd.events:
            if hold_here is not None and text.endswith(SETPOINTS_STOPPED):
                text = text[:-len(SETPOINTS_STOPPED)] + "holding position"
            texts.append((text, cmd.state is not HoldState.HOLDING))
        setpoint = None
        # A new state (braking above all) goes out at once, else at rate_hz.
        if cmd.acceleration_m_s2 is not None:
            if self._due(now_s, cmd.state is not self._last_state):
                setpoint = self._acceleration_setpoint(now_s, vehicle, cmd.acceleration_m_s2)
        elif cmd.velocity_m_s is not None:
            if self._due(now_s, cmd.state is not self._last_state):
                ax = axis_vector(self.config.sensor.orientation)
                v = cmd.velocity_m_s
                setpoint = Setpoint(ax[0] * v, ax[1] * v, ax[2] * v)
        elif hold_here is not None and self._due(now_s, cmd.state is not self._last_state):
            setpoint = PositionSetpoint(*hold_here)
        self._last_state = cmd.state
        return HoldOutput(setpoint, cmd, tuple(texts), toward, position)

    def _acceleration_setpoint(self, now_s: float, vehicle, accel_m_s2: float):
        """The controller's acceleration along the axis as a local-frame setpoint, with
        the motion across the axis damped (:data:`LATERAL_DAMPING_1_S` on the measured
        velocity there: a flat wall does not care, but the vehicle should not drift
        off along it); a zero velocity (the brake) while the heading or the velocity is
        unknown, since the frame is then unknown."""
        yaw, ned = vehicle.yaw_rad(now_s), vehicle.velocity_ned_m_s(now_s)
        if yaw is None or ned is None:
            return Setpoint(0.0, 0.0, 0.0)
        ax = np.array(axis_vector(self.config.sensor.orientation)[:2])
        v_body = np.array(body_from_ned(*ned, yaw)[:2])
        across = v_body - ax * float(ax @ v_body)
        forward, right = ax * accel_m_s2 - LATERAL_DAMPING_1_S * across
        c, s = math.cos(yaw), math.sin(yaw)
        return AccelerationSetpoint(float(c * forward - s * right), float(s * forward + c * right))

    def _position_hold(self, now_s: float, vehicle, state: HoldState):
        """PX4 after the brake (SUSPENDED): the local position to hold, as ``(north,
        east, down)`` m, :data:`HOLD_BACK_OFF_M` back along the sensor axis from where
        the brake ended (or from where the local position is next known; where the
        heading is unknown, that position itself); None elsewhere, and on ArduPilot,
        whose guided timeout holds by itself."""
        if state is not HoldState.SUSPENDED or not vehicle.is_px4:
            self._hold_ned = None
        elif self._hold_ned is None:
            here, yaw = vehicle.position_ned_m(now_s), vehicle.yaw_rad(now_s)
            if here is not None and yaw is not None:
                x, y, z = axis_vector(self.config.sensor.orientation)
                c, s = math.cos(yaw), math.sin(yaw)
                toward = (c * x - s * y, s * x + c * y, z)       # the sensor axis, NED
                here = tuple(float(p - HOLD_BACK_OFF_M * a) for p, a in zip(here, toward))
            self._hold_ned = here
        return self._hold_ned

    def next_setpoint_s(self, now_s: float, vehicle) -> float | None:
        """When the next setpoint is due (s, the loop's clock), or None when none will
        be sent: the loop waits for audio no longer than that, so that setpoints keep
        their rate when audio blocks come late or in bursts."""
        if not (self.engaged or self._pre_stream(now_s, vehicle)):
            return None
        return self._next_setpoint_s

    def _due(self, now_s: float, at_once: bool) -> bool:
        """Is a setpoint due now (``rate_hz``), or ``at_once``? Advances the schedule."""
        if not (at_once or now_s >= self._next_setpoint_s):
            return False
        period = 1.0 / self.config.wallhold.rate_hz
        # Keep the schedule's phase (the loop runs once per audio block, so
        # "now + period" would give fewer than rate_hz setpoints per second).
        self._next_setpoint_s += period
        if self._next_setpoint_s <= now_s:       # the first one, or late
            self._next_setpoint_s = now_s + period
        return True

    def _pre_stream(self, now_s: float, vehicle) -> bool:
        """PX4 enters OFFBOARD only while setpoints already stream: while wall-hold is
        asked for on an armed PX4 vehicle in another mode, zero-velocity setpoints go out
        (PX4 ignores them outside OFFBOARD) so that the pilot can select OFFBOARD."""
        return (self.requested and vehicle.is_px4 and vehicle.armed
                and vehicle.autopilot_known(now_s) and not vehicle.in_offboard_control())

    def position_toward(self, now_s: float, vehicle) -> float | None:
        """The vehicle's position along the sensor axis (m, toward the wall, from an
        arbitrary origin) from ``LOCAL_POSITION_NED`` and ``ATTITUDE``; None when either
        is unknown or stale."""
        ned, yaw = vehicle.position_ned_m(now_s), vehicle.yaw_rad(now_s)
        if ned is None or yaw is None:
            self._last_ned = None
            return None
        if self._last_ned is not None:
            step = tuple(a - b for a, b in zip(ned, self._last_ned))
            self._along_m += velocity_along(self.config.sensor.orientation,
                                            body_from_ned(*step, yaw))
        self._last_ned = ned
        return self._along_m

    def velocity_toward(self, now_s: float, vehicle) -> float | None:
        """The vehicle's velocity toward a still wall along the sensor axis (m/s), as the
        estimator's rate hint wants it; None when unknown or stale.

        With ``wallhold.odometry = "velocity"`` (PX4) the measured velocity less its
        offset from the local position's rate, averaged over the last
        :data:`HINT_POSITION_WINDOW_S`: the position's rate over that time, with the
        velocity's changes since (the accelerations) on top. PX4 SIH's EKF velocity was
        0.1-0.45 m/s off the truth while its position's rate stayed within about
        0.05 m/s of it. The wall-hold's own estimate of that bias (its wall filter's
        apparent wall velocity) is no use here: it comes from the acoustic estimate's
        rate, so a hint made with it steers the estimator's speed by the estimator's
        own speed, and on PX4 SIH that loop ran the tracked speed away from -0.26 to
        -1.04 m/s in 0.3 s, the gate off the wall, onto residue, and the vehicle through
        the wall. With ``"position"`` (ArduCopter) the velocity as measured: it is its
        position's rate to about 2 cm/s.
        """
        toward = self.measured_velocity_toward(now_s, vehicle)
        position = self.position_toward(now_s, vehicle) if toward is not None else None
        history = self._hint_history
        if position is None or self.controller.config.odometry != "velocity":
            history.clear()
            return toward
        history.append((now_s, toward, position))
        while now_s - history[0][0] > HINT_POSITION_WINDOW_S:
            history.popleft()
        t, v, p = np.array(history).T
        span_s = t[-1] - t[0]
        if span_s < HINT_POSITION_WINDOW_S / 2:
            return toward           # too little of it yet: the velocity as it is
        # The velocity's mean over the span (trapezoids; samples come per audio block).
        # Written out: numpy 1.26, which pyproject allows, has no np.trapezoid, and 2.x
        # deprecates np.trapz.
        mean_v = float(np.sum((v[1:] + v[:-1]) * np.diff(t)) / (2.0 * span_s))
        return toward - (mean_v - (p[-1] - p[0]) / span_s)

    def measured_velocity_toward(self, now_s: float, vehicle) -> float | None:
        """The vehicle's velocity toward the wall along the sensor axis (m/s), from
        ``LOCAL_POSITION_NED`` and ``ATTITUDE``; None when either is unknown or stale."""
        ned = vehicle.velocity_ned_m_s(now_s)
        if ned is None:
            return None
        yaw = vehicle.yaw_rad(now_s)
        if yaw is None:
            return None
        return velocity_along(self.config.sensor.orientation, body_from_ned(*ned, yaw))
