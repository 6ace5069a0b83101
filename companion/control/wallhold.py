"""Wall-hold: velocity setpoints along the sensor axis that hold a set distance to a wall.

Pure control code: arrays and numbers in, values out; no I/O, clock or sockets (the
caller passes the time). See :class:`WallHoldController`.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, fields, replace

import numpy as np

from companion.errors import ConfigError


@dataclass(frozen=True)
class WallHoldConfig:
    """Settings of the wall-hold controller (``[wallhold]`` in the TOML file).

    Attributes
    ----------
    engage : bool
        Ask for wall-hold at start (``companion run --wall-hold D`` sets it): the
        controller engages once the vehicle is armed in GUIDED / OFFBOARD.
    distance_m : float
        Set distance to the wall, m.
    min_safe_m : float
        Below this distance the controller never commands a velocity toward the wall, m.
    kp_1_s : float
        Proportional gain, (m/s) per m of distance error; :data:`AUTO` (-1, the
        default): by the autopilot (:data:`AUTO_GAINS`, :func:`gain`), as are
        ``ki_1_s2``, ``kdist`` and ``integral_limit_m_s``.
    ki_1_s2 : float
        Integral gain, (m/s) per m·s; :data:`AUTO` (the default): by the autopilot.
    kd : float
        Derivative gain on the measured rate of the distance, (m/s) per (m/s).
    ff : float
        Feed-forward gain of the wall's own velocity (1: follow a moving wall).
    kdist : float
        Disturbance rejection: (m/s) commanded against each m/s of the vehicle's
        velocity toward the wall that its own setpoints do not explain (the measured
        velocity minus the autopilot's modelled answer to the setpoints sent: a gust),
        (m/s) per (m/s); 0: off; :data:`AUTO` (the default): by the autopilot.
    max_speed_m_s : float
        Largest closing speed the controller asks for along the axis (the sum of the
        terms other than the feed-forward), m/s: how fast the estimator follows a
        changing distance.
    ff_limit_m_s : float
        With ``odometry = "velocity"``: the largest feed-forward, m/s, of the wall's
        apparent velocity in the odometry's frame, which is the wall's own motion plus
        the odometry's velocity bias (what the autopilot must be told to stand still
        relative to the wall when the velocity it flies on is off the truth): the
        closing terms are limited to ``max_speed_m_s``, the feed-forward to this, the
        command to their sum. With ``"position"`` the whole command stays within
        ``max_speed_m_s`` (a position-held odometry has no such bias).
    odometry : str
        What the autopilot flies velocity setpoints on, and so the frame the wall is
        tracked in. ``"auto"`` (the default): ``"velocity"`` when the autopilot's
        heartbeat says PX4, else ``"position"`` (the wall-hold supervisor,
        :class:`companion.control.engage.WallHoldSupervisor`, resolves it; this
        controller alone treats it as ``"position"``). ``"position"``: a position
        target that integrates them, on its EKF position (ArduCopter's GUIDED); the
        wall is tracked against the local position
        and the velocity's slow offset from the position's rate (ArduCopter SITL:
        ~2 cm/s) is taken out. ``"velocity"``: its EKF velocity (PX4's OFFBOARD); the
        wall is tracked against that velocity integrated, as it is, since its offset
        from the (GPS-held) position is the very bias the hold must compensate (PX4
        SIH: 0.1-0.4 m/s).
    max_accel_m_s2 : float
        Largest change of the commanded velocity per second, m/s².
    deadband_m : float
        Distance errors smaller than this command nothing, m.
    integral_limit_m_s : float
        Largest contribution of the integral term, m/s (anti-windup); :data:`AUTO`
        (the default): by the autopilot.
    lost_timeout_s : float
        No confident estimate for this long: hold on the vehicle's odometry (below), or
        brake (zero velocity) when that cannot be trusted, s.
    coast_s : float
        Longest time after the last estimate that the hold goes on, on the wall's
        position fused from the estimates and the autopilot's local position (a wall
        does not move, the vehicle's position is known to ~1 cm over seconds), s; 0:
        brake at once. With ``odometry = "velocity"`` the coast keeps the odometry's
        bias compensated and may back away, but never closes in on the wall.
    coast_std_m : float
        ... and only while the fused distance's standard deviation stays below this, m.
    brake_s : float
        Zero velocity is sent this long, then nothing (the autopilot's own guided
        timeout takes over), s.
    rate_hz : float
        Setpoint rate, Hz (ArduPilot and PX4 want >= 2 Hz; >= 10 Hz here).
    controller : str
        ``"velocity"`` (:class:`WallHoldController`: velocity setpoints),
        ``"acceleration"`` (:class:`AccelerationController`: acceleration setpoints
        along the axis, for an autopilot that flies them, PX4), ``"paper"`` (the
        paper's Algorithm 2, :class:`PaperServoController`, kept to compare against),
        or ``"default"``: by the autopilot, as the wall-hold supervisor resolves it
        (:class:`companion.control.engage.WallHoldSupervisor`: ``"acceleration"``
        where ``odometry`` resolves to ``"velocity"``, PX4; else ``"velocity"``);
        this module alone makes it ``"velocity"``.
    accel_kp_1_s2 : float
        With ``controller = "acceleration"``: (m/s²) commanded per m of distance error.
    accel_kd_1_s : float
        ... (m/s²) per m/s of closing speed.
    accel_limit_m_s2 : float
        ... the largest acceleration commanded along the axis, m/s².
    """

    engage: bool = False
    distance_m: float = 0.5
    min_safe_m: float = 0.2
    # The gains by the autopilot (AUTO_GAINS says why each).
    kp_1_s: float = -1.0
    ki_1_s2: float = -1.0
    kd: float = 0.3
    ff: float = 1.0
    kdist: float = -1.0
    max_speed_m_s: float = 0.3
    # PX4 SIH's EKF velocity wanders 0.1-0.6 m/s off the truth for seconds
    # (benchmarks/results/sitl-px4.md); 0.3 (max_speed_m_s) could not compensate it.
    ff_limit_m_s: float = 1.0
    odometry: str = "auto"
    max_accel_m_s2: float = 1.0
    deadband_m: float = 0.002
    integral_limit_m_s: float = -1.0
    lost_timeout_s: float = 0.3
    coast_s: float = 2.0
    coast_std_m: float = 0.02
    brake_s: float = 1.0
    rate_hz: float = 20.0
    controller: str = "default"
    # PX4 SIH: six companion flights at kp 16 / kd 8 held 0.81-1.23 cm RMS (median
    # 1.0). Replayed offline (benchmarks/replay_px4.py: their push and estimate errors,
    # PX4's fitted answer): 16 / 8 1.08, 25 / 8 1.00, 36 / 10 0.96 (flown three times:
    # 0.78-0.92 cm). The estimates' own error (3 mm, a third of it below 1 Hz, which
    # any loop fast enough for the push follows) sets much of it: with it alone (no
    # push) the replay held 0.58 cm at 25 / 10. Faster follows that noise more: with
    # 4 mm white estimates (the tests) 16 / 8 held 3.6 mm and asked for 0.38 m/s² RMS,
    # 25 / 8 4.1 mm and 0.45, 36 / 10 4.7 mm and 0.60 (a tilt that jitters by 3.5°):
    # 25 / 8 is the middle. Flown six times: 0.78-1.21 cm (median 1.0) at fde98d7,
    # 0.74-1.20 (median 0.85) at c3bdb22.
    accel_kp_1_s2: float = 25.0
    accel_kd_1_s: float = 8.0
    accel_limit_m_s2: float = 2.0

    def __post_init__(self):
        checks = {
            "distance_m": 0.0 < self.distance_m <= 20.0 and self.distance_m > self.min_safe_m,
            "min_safe_m": 0.0 <= self.min_safe_m < 20.0,
            "kp_1_s": self.kp_1_s == AUTO or 0.0 <= self.kp_1_s <= 20.0,
            "ki_1_s2": self.ki_1_s2 == AUTO or 0.0 <= self.ki_1_s2 <= 20.0,
            "kd": 0.0 <= self.kd <= 20.0,
            "ff": 0.0 <= self.ff <= 2.0,
            "kdist": self.kdist == AUTO or 0.0 <= self.kdist <= 5.0,
            "max_speed_m_s": 0.0 < self.max_speed_m_s <= 5.0,
            "ff_limit_m_s": 0.0 <= self.ff_limit_m_s <= 5.0,
            "odometry": self.odometry in ODOMETRIES,
            "max_accel_m_s2": 0.0 < self.max_accel_m_s2 <= 20.0,
            "deadband_m": 0.0 <= self.deadband_m <= 0.5,
            "integral_limit_m_s": self.integral_limit_m_s == AUTO
            or 0.0 <= self.integral_limit_m_s <= 5.0,
            "lost_timeout_s": 0.0 < self.lost_timeout_s <= 10.0,
            "coast_s": 0.0 <= self.coast_s <= 10.0,
            "coast_std_m": 0.0 < self.coast_std_m <= 0.5,
            "brake_s": 0.0 <= self.brake_s <= 10.0,
            "rate_hz": 10.0 <= self.rate_hz <= 50.0,
            "controller": self.controller in CONTROLLERS,
            "accel_kp_1_s2": 0.0 < self.accel_kp_1_s2 <= 100.0,
            "accel_kd_1_s": 0.0 <= self.accel_kd_1_s <= 50.0,
            "accel_limit_m_s2": 0.0 < self.accel_limit_m_s2 <= 10.0,
        }
        for key, ok in checks.items():
            if not ok:
                raise ConfigError(f"wallhold.{key} = {getattr(self, key)!r} is out of range")


WALLHOLD_KEYS = tuple(f.name for f in fields(WallHoldConfig))
#: The controllers ``wallhold.controller`` names (see :func:`make_controller`).
CONTROLLERS = ("default", "velocity", "acceleration", "paper")
#: What ``wallhold.odometry`` may say the autopilot flies its setpoints on.
ODOMETRIES = ("auto", "position", "velocity")
#: A ``kp_1_s``, ``ki_1_s2``, ``kdist`` or ``integral_limit_m_s`` of -1 (their
#: defaults): what :data:`AUTO_GAINS` gives for the autopilot (:func:`gain`).
AUTO = -1.0
#: The gains :data:`AUTO` gives, by what the autopilot flies the setpoints on
#: (``odometry``, which the supervisor resolves from the heartbeat; "auto" unresolved
#: counts as "position", as elsewhere in this controller).
AUTO_GAINS = {
    # ArduCopter's GUIDED: a position target that integrates the setpoints.
    # - kp: on 4.7 SITL (benchmarks/bench_sitl.py) kp 4 / kd 1 oscillated at +-15 cm
    #   (its velocity loop lags ~0.3 s); kp 1.5 / kd 0.3 settles in 1.5 s.
    # - ki 0: with 0.5 the integral wound to -0.6 cm/s after the approach's overshoot
    #   on V4.5.7 SITL and the vehicle drifted 1 cm away for seconds (hold RMS 0.43 /
    #   0.56 / 0.44 cm, 0.23 / 0.34 / 0.33 with 0).
    # - kdist: a 3 m/s gust toward the wall pushed 4.7 SITL 14 cm closer with kdist
    #   0, 8-9 cm with 1.2 (benchmarks/results/sitl-arducopter.md); V4.5.7, with the
    #   push answered beyond max_speed_m_s, 10 cm with 1.2 and 8-9 cm with 1.6.
    # - integral limit: 0.2 let the integral wind up on the approach, an overshoot
    #   and a slow return that took the hold RMS over 0.5 cm.
    "position": {"kp_1_s": 1.5, "ki_1_s2": 0.0, "kdist": 1.6, "integral_limit_m_s": 0.05},
    # PX4's OFFBOARD: its EKF velocity, which wanders 0.1-0.6 m/s off the truth for
    # seconds in SIH (the feed-forward follows that bias). PX4 answers a velocity
    # setpoint after 0.28 s, then with a lag of 0.15 s (fitted to 18 SIH flights):
    # it takes a higher kp than ArduCopter. What the feed-forward leaves of the
    # bias's changes a strong integral takes out; its limit of 0.15 m/s keeps a bias
    # step of 0.4 m/s from overshooting (the controller tests). kdist's model of the
    # answer is ArduCopter's, and PX4's own velocity loop answers a push: there it
    # only added to the hold's error. The same 18 flights replayed offline, the
    # controller in the loop: hold RMS 3.5 cm (median) with ArduCopter's gains and
    # ki 0.5, 2.2 with kp 2.5 and kdist 0, 1.7 with the integral below (1.6 with
    # ki 2, which rang after a bias step in the controller tests).
    "velocity": {"kp_1_s": 2.5, "ki_1_s2": 1.5, "kdist": 0.0, "integral_limit_m_s": 0.15},
}


def gain(config: WallHoldConfig, name: str) -> float:
    """The gain ``name`` (a key of :data:`AUTO_GAINS`) that ``config`` asks for: its
    own value, or for :data:`AUTO` what :data:`AUTO_GAINS` gives for its
    ``odometry``. Units as the config's field."""
    value = getattr(config, name)
    if value != AUTO:
        return value
    return AUTO_GAINS["velocity" if config.odometry == "velocity" else "position"][name]


#: Events become STATUSTEXTs of 50 characters prefixed "ACW: ".
EVENT_MAX_CHARS = 45
#: The vehicle "does not follow" when its velocity differs from the commands by more
#: than max(NOT_FOLLOWED_MIN_M_S, NOT_FOLLOWED_FRACTION * |command|) ...
NOT_FOLLOWED_MIN_M_S = 0.1
NOT_FOLLOWED_FRACTION = 0.5
#: ... for longer than this, s. A vehicle that lags (its ~0.5 s velocity response) is
#: somewhere between the commands of the last NOT_FOLLOWED_S, so its velocity is
#: compared with that band rather than with the previous command alone.
NOT_FOLLOWED_S = 0.5
#: Longest time step the integrator and the slew limit take from one update, s (a late
#: update must not integrate or jump as if the vehicle had been controlled meanwhile).
MAX_DT_S = 0.2
#: Longest time an estimate is carried forward to "now" with the vehicle's measured
#: velocity (latency compensation), s.
PREDICT_MAX_S = 0.5
#: The wall's own motion is tracked by a constant-velocity Kalman filter on its position
#: in a frame that moves with the vehicle's dead-reckoned displacement (distance +
#: vehicle displacement), helped by the estimate's rate + the vehicle's velocity. Its
#: velocity is the wall's APPARENT velocity in the odometry's frame: the wall's own
#: motion plus the odometry's velocity bias (for a still wall it is that bias, which the
#: acoustic distance, true along the axis, measures). These are its assumptions: how
#: fast that changes (m/s²; a wall changing speed, or PX4 SIH's EKF velocity error
#: wandering), ...
WALL_ACCEL_STD_M_S2 = 0.3
#: ... the noise of one distance estimate (m), ...
DISTANCE_STD_M = 0.003
#: ... of one rate (m/s; loose on purpose, the tracker's rate comes from the same
#: distances), ...
RATE_STD_M_S = 0.05
#: ... a distance that jumps by more than this is another wall: start again (m).
WALL_JUMP_M = 0.05
#: Holding on odometry (no estimate): how fast the autopilot's local position drifts
#: from the truth, m per s (its EKF position was within 1 cm RMS of the truth over a
#: 40 s ArduCopter SITL flight; 1 cm/s is a pessimistic rate for seconds of coasting).
ODOMETRY_DRIFT_M_S = 0.01
#: A wall that looks still (its apparent velocity slower than this, m/s) is taken as
#: still while coasting: predicted with zero velocity, as a still wall and an odometry
#: without bias are (ArduCopter). Faster: with odometry "position" a moving wall, which
#: is not coasted on; with "velocity" the apparent velocity is carried on (that
#: odometry's bias, PX4) and its uncertainty grows the coast's standard deviation with
#: the time since the last estimate, which ends the coast sooner.
STILL_WALL_M_S = 0.05
#: Closing-speed check (odometry "velocity"): the distance shrinking faster than this (the acoustic rate
#: alone, m/s) for CLOSING_S (s), closer than the set distance, while the command
#: already backs away, means the odometry's bias outruns its compensation: the command
#: then backs away harder at BRAKE_ACCEL_FACTOR x max_accel_m_s2, up to max_speed_m_s +
#: ff_limit_m_s, until the closing stops.
CLOSING_M_S = 0.1
CLOSING_S = 0.2
#: The vehicle's velocity is corrected by its slow offset from the rate of its own
#: position (see ``WallHoldController._debiased``): the offset's time constant, s, and
#: its largest size, m/s.
VELOCITY_BIAS_TAU_S = 2.0
VELOCITY_BIAS_MAX_M_S = 0.05

#: Back from a lost estimate or a fault (braking, suspended; coasting too unless the
#: estimate is where the coast has the wall; not the first estimate after engaging)
#: only after this many estimates in a row: in a PX4 SIH dropout the estimator gave
#: three of quality 9-35 at 0.52 m, each between updates without a wall, while the
#: wall, 0.34 m away, was silent, and the hold flew 13 cm toward it before the real one
#: came back. In a row means each within RESUME_GAP_FACTOR times the usual interval of
#: the one before (the median of the last 16 intervals up to RESUME_INTERVAL_MAX_S while
#: holding, s: the estimator's hop).
RESUME_RUN = 4
RESUME_GAP_FACTOR = 1.5
RESUME_INTERVAL_MAX_S = 0.5
#: While holding too (:class:`AccelerationController`), an estimate after a gap of more
#: than this many usual intervals is taken only once RESUME_RUN have come in a row
#: (meanwhile the hold coasts), or where the coast has the wall (within
#: COAST_AGREE_SIGMA of the coast's and the estimate's spread together): in a PX4 SIH
#: dropout the estimator gave one of quality 1 at 0.36 m, 7 cm off the truth, 0.23 s
#: after the last (the wall silent), the acceleration filter took it as a retreat at
#: 0.11 m/s, and the hold asked for 2 m/s² toward the wall. Kept flights miss 3-4
#: updates in a row 0-4 times in 25 s of hold.
HOLD_GAP_FACTOR = 4.0
COAST_AGREE_SIGMA = 3.0

#: MAV_SENSOR_ORIENTATION -> unit vector in the body frame (x forward, y right, z down).
_AXES = {
    0: (1.0, 0.0, 0.0),      # MAV_SENSOR_ROTATION_NONE: forward
    2: (0.0, 1.0, 0.0),      # YAW_90: right
    4: (-1.0, 0.0, 0.0),     # YAW_180: back
    6: (0.0, -1.0, 0.0),     # YAW_270: left
    24: (0.0, 0.0, -1.0),    # PITCH_90: up
    25: (0.0, 0.0, 1.0),     # PITCH_270: down
}


#: The autopilot's velocity answer to a setpoint, as the disturbance rejection
#: (``kdist``) models it: a dead time (s) and a first-order lag (s), fitted to
#: ArduCopter 4.7 SITL's 0.3 m/s step (benchmarks/results/sitl-wind.md: 7 % at 0.25 s,
#: 44 % at 0.5 s, 82 % at 1 s).
RESPONSE_DELAY_S = 0.15
RESPONSE_TAU_S = 0.35
#: ... and answers only what the model leaves unexplained beyond this, m/s: a steady
#: hold leaves ~0.01 m/s unexplained on ArduCopter SITL, a 3 m/s gust ~0.2 m/s; a
#: small-signal gain there made the hold ring.
DISTURBANCE_DEADBAND_M_S = 0.03

#: Slowing the commanded velocity toward zero may be this many times faster than
#: ``max_accel_m_s2``; so may backing away from a push toward the wall (a disturbance
#: term beyond FAST_PUSH_M_S, m/s, away): on ArduCopter V4.5.7 SITL a 3 m/s gust came
#: 10 cm closer within 0.6 s, while the slew limit let the answer grow by 0.1 m/s per
#: 0.1 s. Below it (a calm hold's small pushes) the normal rate: faster there added
#: ~0.1 cm to the hold's RMS.
BRAKE_ACCEL_FACTOR = 3.0
FAST_PUSH_M_S = 0.05


class HoldState(str, enum.Enum):
    """What the controller is doing."""

    OFF = "off"                  # not engaged: no setpoints
    HOLDING = "holding"          # closed loop on the distance estimate
    COASTING = "coasting"        # no estimate: closed loop on the wall position fused
                                 # with the vehicle's odometry (for at most coast_s)
    BRAKING = "braking"          # estimate lost or a fault: zero velocity for brake_s
    SUSPENDED = "suspended"      # engaged, waiting for an estimate: no setpoints


@dataclass(frozen=True)
class Measurement:
    """One confident distance estimate.

    Attributes
    ----------
    t_s : float
        Time the estimate describes (the newest audio sample it used), s, on the clock
        of ``now_s``.
    distance_m : float
        Distance to the wall along the sensor axis, m.
    rate_m_s : float or None
        d(distance)/dt from the tracker, m/s (positive: the wall gets farther); None
        when unknown.
    std_m : float or None
        One-sigma uncertainty of ``distance_m``, m (a coast's: its own); None: the
        controller's usual one for an estimate.
    """

    t_s: float
    distance_m: float
    rate_m_s: float | None = None
    std_m: float | None = None


@dataclass(frozen=True)
class Command:
    """The controller's output for one update.

    Attributes
    ----------
    t_s : float
        Time of the update, s.
    state : HoldState
        State after the update.
    velocity_m_s : float or None
        Velocity setpoint along the sensor axis, m/s, positive toward the wall; None:
        send nothing.
    error_m : float or None
        Distance minus set distance (before the deadband), m; None when not holding.
    p_m_s, i_m_s, d_m_s, ff_m_s : float
        Proportional, integral, derivative and feed-forward terms, m/s
        (:class:`AccelerationController`: its proportional, derivative and push terms,
        m/s²).
    dist_m_s : float
        Disturbance rejection term (``kdist``), m/s.
    acceleration_m_s2 : float or None
        :class:`AccelerationController` only: the acceleration setpoint along the
        sensor axis, m/s², positive toward the wall (``velocity_m_s`` is then None),
        while holding and braking; a brake without its filter is a zero velocity.
    saturated : bool
        The speed limit, the acceleration (slew) limit or the safety clamp changed the
        sum of the terms.
    events : tuple of str
        Transitions in this update, each at most :data:`EVENT_MAX_CHARS` characters.
    """

    t_s: float
    state: HoldState
    velocity_m_s: float | None
    error_m: float | None = None
    p_m_s: float = 0.0
    i_m_s: float = 0.0
    d_m_s: float = 0.0
    ff_m_s: float = 0.0
    saturated: bool = False
    dist_m_s: float = 0.0
    events: tuple[str, ...] = ()
    acceleration_m_s2: float | None = None


#: How the event that ends the brake (into :attr:`HoldState.SUSPENDED`) ends; the
#: supervisor says what the autopilot is then asked for instead, where that differs.
SETPOINTS_STOPPED = "setpoints stopped"


def _event(text: str) -> str:
    return text[:EVENT_MAX_CHARS]


def _finite(value: float | None) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _clip(value: float, limit: float) -> float:
    return float(np.clip(value, -limit, limit))


class WallHoldController:
    """PID + feed-forward wall-hold on the acoustic distance estimate (pure).

    The caller calls :meth:`update` at ``config.rate_hz`` with the latest confident
    estimate and the vehicle's measured velocity toward the wall, and sends the returned
    ``velocity_m_s`` (when not None) as a velocity setpoint along the sensor axis
    (positive toward the wall).

    The law works from measurements only, so that a setpoint the autopilot does not
    execute (avoidance overriding it) does no harm::

        v_vehicle = the measured velocity less its slow offset from the rate of the
                measured position (VELOCITY_BIAS_TAU_S), when positions are given
        d     = the estimate carried from its time to now with the vehicle's measured
                displacement since (latency compensation)
        e     = deadband(d - d_ref)                continuous: 0 inside +-deadband_m
        w     = the wall's apparent velocity in the odometry's frame (its own motion
                + the odometry's velocity bias): a Kalman filter on distance + vehicle
                displacement, with rate + vehicle velocity (clip +-ff_limit_m_s,
                with odometry "position" +-max_speed_m_s);
                0 (a still wall) when the estimate has no rate
        p     = kp_1_s * e
        d     = kd * (w - v_vehicle)               d(distance)/dt now, without the
                                                   rate's noise and latency
        ff    = ff * w
        g     = -kdist * deadband(v_vehicle - v_model, DISTURBANCE_DEADBAND_M_S)
                v_model: the modelled answer to the setpoints sent (RESPONSE_DELAY_S,
                RESPONSE_TAU_S); what they do not explain is a push (a gust). While g
                pushes away from the wall, ff may not grow toward it beyond what it
                was when the push began (and 0; with odometry "position": 0)
        i     = clip(ki_1_s2 * integral(e dt))     not while saturated toward e, nor
                while the vehicle does not follow, nor while |p| > integral_limit_m_s
        cmd   = slew(clip(p + i + d + g, max_speed_m_s) + ff, max_accel_m_s2)
                with odometry "velocity": the closing speed asked for is limited,
                the apparent wall velocity (a bias the autopilot's own velocity
                loop flies on) is followed on top of it;
                slew(clip(p + i + d + ff + g, max_speed_m_s), ...) with "position";
                slowing toward zero may be BRAKE_ACCEL_FACTOR x faster, judged with
                "velocity" on cmd - ff (the motion relative to the wall)
        cmd   = with odometry "velocity": backs away harder (slewing on at
                BRAKE_ACCEL_FACTOR x max_accel_m_s2, down to
                -(max_speed_m_s + ff_limit_m_s)) while the acoustic rate says the
                distance shrinks faster than CLOSING_M_S for CLOSING_S, closer than
                d_ref, while the command already backs away
        cmd   = min(cmd, ff) while coasting with odometry "velocity": blind, the
                bias stays compensated but the wall is never closed in on
        cmd   = min(cmd, 0) when d < min_safe_m    never toward a wall that is too close

    Without a vehicle velocity it falls back to the plain law: d = kd * rate, no
    feed-forward, the estimate carried forward with its own rate.

    kp_1_s, ki_1_s2, kdist and integral_limit_m_s are those :func:`gain` gives (by the
    autopilot unless set).

    A lost estimate (older than ``lost_timeout_s``) or a fault brakes at once: exactly
    0.0 for ``brake_s`` from the update that saw it, then nothing (SUSPENDED) until a
    fresh estimate comes back, when the command slews from the vehicle's velocity.

    Parameters
    ----------
    config : WallHoldConfig
        Gains and limits; :meth:`set_config` replaces them at runtime.
    """

    #: The spread of an estimate, m, where the estimate does not give one.
    _estimate_std_m = DISTANCE_STD_M
    #: Whether, while holding, an estimate after a gap (HOLD_GAP_FACTOR) must agree with
    #: the coast or come in a run. Not here: the velocity controller on ArduCopter SITL
    #: (position odometry) came 2 cm closer in the gust with it (0.25 m, the target).
    _gap_needs_run = False

    def __init__(self, config: WallHoldConfig):
        self._config = config
        self._distance_m = config.distance_m
        self._state = HoldState.OFF
        self._measurement: Measurement | None = None
        self._velocity_m_s: float | None = None
        self._t_s: float | None = None          # time of the previous update
        self._command_m_s = 0.0                 # the previous command (slew origin)
        self._integral_m_s = 0.0
        self._brake_t_s = 0.0
        self._reason: str | None = None         # why braking / suspended; None: not yet held
        self._mismatch_t_s: float | None = None
        self._not_followed = False
        self._too_close = False
        # Closing-speed check: since when the distance shrinks while backing away (s),
        # and whether the command backs away harder because of it.
        self._closing_t_s: float | None = None
        self._backing_off = False
        # The feed-forward of the previous update (m/s), and the most it may be while a
        # push toward the wall lasts (None: no push).
        self._ff_m_s = 0.0
        self._ff_push_m_s: float | None = None
        self._commands: deque[tuple[float, float]] = deque(maxlen=64)   # (t_s, m/s)
        # (t_s, velocity m/s, displacement toward the wall m) of the recent updates, to
        # line the vehicle's motion up with the estimates' (older) times,
        self._history: deque[tuple[float, float, float]] = deque(maxlen=256)
        # and the wall filter: state [position m, velocity m/s], covariance, time.
        self._wall_x: np.ndarray | None = None
        self._wall_p: np.ndarray | None = None
        self._wall_t_s: float | None = None
        # The vehicle's position along the axis at the last update (None: unknown).
        self._position_m: float | None = None
        # The modelled velocity answer to the setpoints sent (disturbance rejection):
        # (t_s, m/s) of the recent commands, the model's velocity and its time.
        self._sent: deque[tuple[float, float]] = deque(maxlen=64)
        self._model_m_s: float | None = None
        self._model_t_s: float | None = None
        # The vehicle velocity's slow offset from its position's rate (m/s), and the
        # last (t_s, position m) it was updated from.
        self._bias_m_s = 0.0
        self._bias_sample: tuple[float, float] | None = None
        # Estimates in a row (see _count_run): how many, the newest's time, and the
        # recent intervals between estimates (s), whose median is the estimator's hop.
        self._run = 0
        self._run_t_s: float | None = None
        # The run began after a gap of more than HOLD_GAP_FACTOR usual intervals.
        self._gap_run = False
        # The time of the last estimate the coast refused (s).
        self._refused_t_s: float | None = None
        self._intervals: deque[float] = deque(maxlen=16)

    # ------------------------------------------------------------------ settings
    @property
    def config(self) -> WallHoldConfig:
        return self._config

    def set_config(self, config: WallHoldConfig) -> None:
        """Use new gains and limits from the next update on; the state is kept.

        A changed ``config.distance_m`` becomes the set distance in use (a
        ``PARAM_SET`` of the hold distance); otherwise the one in use stays.
        """
        if not isinstance(config, WallHoldConfig):
            raise TypeError(f"expected a WallHoldConfig, got {type(config).__name__}")
        if config.distance_m != self._config.distance_m:
            self._distance_m = config.distance_m
        self._integral_m_s = _clip(self._integral_m_s, gain(config, "integral_limit_m_s"))
        self._config = config

    @property
    def state(self) -> HoldState:
        return self._state

    @property
    def distance_m(self) -> float:
        """The set distance in use, m."""
        return self._distance_m

    def check_distance(self, distance_m: float, *, min_m: float, max_m: float) -> str | None:
        """Why a set distance is refused, or None when it can be held.

        Parameters
        ----------
        distance_m : float
            Asked set distance, m.
        min_m, max_m : float
            The sensor's range, m.

        Returns
        -------
        str or None
            A short reason (fits a STATUSTEXT), None when accepted.
        """
        try:
            distance_m = float(distance_m)
        except (TypeError, ValueError):
            return f"set distance {distance_m!r} is not a number"
        if not math.isfinite(distance_m):
            return f"set distance {distance_m} is not finite"
        safe_m = self._config.min_safe_m + self._config.deadband_m
        if distance_m < safe_m:
            return f"{distance_m:.2f} m < safe min {safe_m:.2f} m"
        if not min_m <= distance_m <= max_m:
            return f"{distance_m:.2f} m not in {min_m:.2f}-{max_m:.2f} m"
        return None

    def set_distance(self, distance_m: float) -> None:
        """Hold ``distance_m`` from now on (m); the integrator is kept.

        Raises
        ------
        ConfigError
            Not finite, or closer than ``min_safe_m + deadband_m`` (check the sensor's
            range with :meth:`check_distance` first).
        """
        reason = self.check_distance(distance_m, min_m=-math.inf, max_m=math.inf)
        if reason is not None:
            raise ConfigError(f"wallhold.distance_m = {distance_m!r}: {reason}")
        self._distance_m = float(distance_m)

    # ------------------------------------------------------------------ engage
    def _fresh(self, now_s: float, measurement: Measurement | None) -> bool:
        return (measurement is not None and _finite(measurement.distance_m) is not None
                and now_s - measurement.t_s <= self._config.lost_timeout_s)

    def _reset_loop(self, now_s: float, start_m_s: float | None) -> None:
        self._t_s = now_s
        self._command_m_s = _clip(start_m_s or 0.0, self._config.max_speed_m_s
                                  + self._ff_limit_m_s())
        self._integral_m_s = 0.0
        self._mismatch_t_s = None
        self._not_followed = False
        self._too_close = False
        self._closing_t_s = None
        self._backing_off = False
        self._ff_m_s = 0.0
        self._ff_push_m_s = None
        self._commands.clear()
        self._commands.append((now_s, self._command_m_s))
        self._sent.clear()
        self._sent.append((now_s, self._command_m_s))
        self._model_m_s = _finite(start_m_s)
        self._model_t_s = now_s

    def engage(self, now_s: float, distance_m: float | None = None) -> tuple[str, ...]:
        """Start holding ``distance_m`` (None: the one in use).

        HOLDING when the latest measurement passed to :meth:`update` is still fresh,
        else BRAKING (zero velocity for ``brake_s``, then SUSPENDED) until one arrives:
        an autopilot just switched to its offboard mode needs setpoints at once (PX4
        leaves OFFBOARD after ``COM_OF_LOSS_T`` without them, and without RC falls back
        to Return). Engaging again while engaged only changes the set distance.

        Returns
        -------
        tuple of str
            Events.

        Raises
        ------
        ConfigError
            ``distance_m`` refused (see :meth:`set_distance`).
        """
        if distance_m is not None:
            self.set_distance(distance_m)
        events = [_event(f"wall-hold on: {self._distance_m:.2f} m")]
        if self._state is not HoldState.OFF:
            return tuple(events)
        self._reset_loop(now_s, self._velocity_m_s)
        self._reason = None
        if self._fresh(now_s, self._measurement):
            self._state = HoldState.HOLDING
        else:
            self._state = HoldState.BRAKING
            self._brake_t_s = now_s
            self._reason = "waiting for an estimate"
            events.append("waiting for an estimate: braking")
        return tuple(events)

    def disengage(self, now_s: float, reason: str) -> tuple[str, ...]:
        """Stop at once (OFF: no more setpoints). Returns the events (none if already off)."""
        if self._state is HoldState.OFF:
            return ()
        self._state = HoldState.OFF
        self._reset_loop(now_s, 0.0)
        return (_event(f"wall-hold off: {reason}"),)

    # ------------------------------------------------------------------ update
    def update(self, now_s: float, measurement: Measurement | None,
               vehicle_velocity_m_s: float | None, fault: str | None = None,
               vehicle_position_m: float | None = None) -> Command:
        """One control step.

        Parameters
        ----------
        now_s : float
            Time of this update, s (same clock as ``measurement.t_s``).
        measurement : Measurement or None
            The latest confident estimate (the same object again until a new one
            arrives); None: no estimate.
        vehicle_velocity_m_s : float or None
            The vehicle's measured velocity toward the wall along the sensor axis, m/s;
            None when unknown.
        fault : str or None
            Something that makes the estimate untrustworthy now (throttle or audio
            lost): brake at once; the events name it.
        vehicle_position_m : float or None
            The vehicle's position along the sensor axis from the autopilot's local
            position (m, positive toward the wall, any origin that stays put); None when
            unknown. With it the velocity is corrected by its slow offset from the
            position's rate, and the hold goes on through a dropout of the estimate
            (:attr:`HoldState.COASTING`).

        Returns
        -------
        Command
        """
        cfg = self._config
        self._measurement = measurement
        self._velocity_m_s = _finite(vehicle_velocity_m_s)
        position = _finite(vehicle_position_m)
        velocity = self._debiased(now_s, self._velocity_m_s, position)
        self._remember(now_s, velocity, measurement, position)
        self._count_run(measurement)
        if self._state is HoldState.OFF:
            self._t_s = now_s
            return Command(now_s, self._state, None)

        events: list[str] = []
        fresh = self._fresh(now_s, measurement)
        after_gap = self._gap_needs_run and self._state is HoldState.HOLDING and self._gap_run
        coast, coast_known = None, False          # the coast now, once asked for
        if (fresh and self._run < RESUME_RUN
                and (after_gap or (self._state is not HoldState.HOLDING
                                   and self._reason not in (None, "waiting for an estimate")))):
            # Not back yet: a wall must be heard in RESUME_RUN estimates in a row first
            # (a phantom, or a wall heard now and then, gives isolated estimates), or,
            # while coasting (or holding after a gap), where the coast has it. Holding
            # with nothing to coast on (a young filter, still above coast_std_m), the
            # estimate is taken as before: refused, one kept PX4 flight replayed a gap
            # in the approach as a loss, braked, and never resumed (its estimates came
            # every other update, never RESUME_RUN in a row).
            if self._state in (HoldState.HOLDING, HoldState.COASTING):
                coast, coast_known = self._coast(now_s), True
            if coast is not None:
                # Judged once: the same estimate comes again at every update until a
                # new one, and the coast's spread grows (replayed with a 2-sigma test,
                # a PX4 SIH phantom refused 0.44 s into a dropout was taken 0.1 s later).
                fresh = measurement.t_s != self._refused_t_s \
                    and self._agrees(measurement, coast)
                if not fresh:
                    self._refused_t_s = measurement.t_s
            elif not after_gap:
                fresh = False
        if fault is None and not fresh and self._state in (HoldState.HOLDING,
                                                             HoldState.COASTING):
            if not coast_known:
                coast = self._coast(now_s)
            if coast is not None:
                if self._state is HoldState.HOLDING:
                    self._reason = "estimate lost"
                    self._state = HoldState.COASTING
                    events.append("estimate lost: holding on odometry")
                return self._control(now_s, coast, velocity, events, HoldState.COASTING)
        if fault is not None or not fresh:
            if self._state in (HoldState.HOLDING, HoldState.COASTING):
                coasted = self._state is HoldState.COASTING and fault is None
                self._reason = fault if fault is not None else "estimate lost"
                self._state = HoldState.BRAKING
                self._brake_t_s = now_s
                self._reset_loop(now_s, 0.0)
                events.append(_event("odometry no longer trusted: braking" if coasted
                                     else f"{self._reason}: braking"))
            if self._state is HoldState.BRAKING and now_s - self._brake_t_s >= cfg.brake_s:
                self._state = HoldState.SUSPENDED
                events.append(_event(f"{self._reason}: {SETPOINTS_STOPPED}"))
            self._t_s = now_s
            self._command_m_s = 0.0
            velocity_m_s = 0.0 if self._state is HoldState.BRAKING else None
            return Command(now_s, self._state, velocity_m_s, events=tuple(events))

        if self._state is HoldState.COASTING:
            # Back from odometry: the loop goes on as it was (no slew restart).
            self._state = HoldState.HOLDING
            events.append(_event(f"estimate back: holding {self._distance_m:.2f} m"))
        elif self._state is not HoldState.HOLDING:
            if self._reason in (None, "waiting for an estimate"):
                head = "estimate found"
            elif self._reason == "estimate lost":
                head = "estimate back"
            else:
                head = "resumed"          # the braking event named the fault
            events.append(_event(f"{head}: holding {self._distance_m:.2f} m"))
            self._state = HoldState.HOLDING
            # Slew from what the vehicle does now, not from the zero it was told.
            self._reset_loop(now_s, velocity)
        return self._control(now_s, measurement, velocity, events)

    # ------------------------------------------------------------------ internals
    def _agrees(self, measurement: Measurement, coast: Measurement) -> bool:
        """Whether an estimate is where the coast has the wall: within twice
        ``coast_std_m`` and within COAST_AGREE_SIGMA of both spreads together."""
        spread_m = math.hypot(coast.std_m or 0.0, self._estimate_std_m)
        return abs(float(measurement.distance_m) - coast.distance_m) \
            <= min(2.0 * self._config.coast_std_m, COAST_AGREE_SIGMA * spread_m)

    def _count_run(self, measurement: Measurement | None) -> None:
        """Count the estimates that came in a row (no estimator update without a wall
        between them: an interval within RESUME_GAP_FACTOR times the usual one)."""
        if measurement is None or measurement.t_s == self._run_t_s:
            return
        if self._run_t_s is not None and 0.0 < measurement.t_s - self._run_t_s:
            interval_s = measurement.t_s - self._run_t_s
            if interval_s <= RESUME_INTERVAL_MAX_S and self._state is HoldState.HOLDING:
                self._intervals.append(interval_s)      # (phantoms teach it nothing)
            usual_s = float(np.median(self._intervals)) if self._intervals else interval_s
            self._run = self._run + 1 if interval_s <= RESUME_GAP_FACTOR * usual_s else 1
            if interval_s > HOLD_GAP_FACTOR * usual_s:
                self._gap_run = True
        else:
            self._run = 1
        if self._run >= RESUME_RUN:
            self._gap_run = False
        self._run_t_s = measurement.t_s

    def _ff_limit_m_s(self) -> float:
        """The feed-forward's limit in use, m/s (see ``WallHoldConfig.ff_limit_m_s``)."""
        cfg = self._config
        return cfg.ff_limit_m_s if cfg.odometry == "velocity" else cfg.max_speed_m_s

    def _debiased(self, now_s: float, velocity: float | None,
                  position: float | None) -> float | None:
        """The vehicle's velocity less its slow offset from the rate of its position.

        An EKF's velocity can sit a few cm/s off the derivative of its own position for
        seconds (ArduCopter SITL: -2 cm/s through a 10 s hover, run after run of a
        different size): fused into the wall's velocity it reads as a wall that creeps,
        and the feed-forward and the derivative follow it. The offset is the low-pass
        (:data:`VELOCITY_BIAS_TAU_S`) of velocity minus position rate, at most
        :data:`VELOCITY_BIAS_MAX_M_S`; without positions, or with ``odometry =
        "velocity"`` (that offset is the bias the hold compensates), the velocity is
        used as it is."""
        last = self._bias_sample
        if velocity is None or position is None or self._config.odometry == "velocity":
            self._bias_sample = None
            return velocity
        self._bias_sample = (now_s, position)
        if last is not None and 0.0 < now_s - last[0] <= MAX_DT_S:
            dt_s = now_s - last[0]
            slip = velocity - (position - last[1]) / dt_s
            self._bias_m_s += (1.0 - math.exp(-dt_s / VELOCITY_BIAS_TAU_S)) * (slip - self._bias_m_s)
            self._bias_m_s = _clip(self._bias_m_s, VELOCITY_BIAS_MAX_M_S)
        return velocity - self._bias_m_s

    def _remember(self, now_s: float, velocity: float | None,
                  measurement: Measurement | None, position: float | None = None) -> None:
        """Keep the vehicle's motion and the wall filter current.

        The frame the wall is tracked in must be the one the autopilot flies its
        setpoints on, so that the wall's apparent velocity in it is the offset the
        setpoints need (``odometry``): the autopilot's position when it flies a
        position target (ArduCopter), else (or without positions) its velocity
        integrated (PX4 flies on its EKF velocity, which wanders 0.1-0.4 m/s off its
        own GPS-held position's rate in SIH)."""
        cfg = self._config
        keep_s = PREDICT_MAX_S + cfg.lost_timeout_s + cfg.coast_s + 1.0
        if velocity is None or (self._history and self._history[-1][0] > now_s):
            # No vehicle motion known, or a clock that went back: nothing lines up.
            self._history.clear()
            self._wall_x = None
            self._position_m = None
            if velocity is None:
                return
        while self._history and self._history[0][0] < now_s - keep_s:
            self._history.popleft()
        if self._history:
            t0, v0, x0 = self._history[-1]
            if cfg.odometry == "position" and position is not None \
                    and self._position_m is not None:
                x = x0 + position - self._position_m      # the autopilot's own position
            else:
                x = x0 + 0.5 * (v0 + velocity) * (now_s - t0)
        else:
            x = 0.0
        self._position_m = position
        self._history.append((now_s, velocity, x))
        if measurement is not None and measurement.t_s != self._wall_t_s \
                and _finite(measurement.distance_m) is not None:
            self._track_wall(measurement)

    def _coast(self, now_s: float) -> Measurement | None:
        """The distance now from the fused wall position and the vehicle's position, as a
        measurement, or None when it cannot be trusted: no position from the autopilot,
        no wall filter, a moving wall, longer than ``coast_s`` since the last estimate,
        or a standard deviation above ``coast_std_m``."""
        cfg = self._config
        # A wall that moves in a position-held odometry's frame (odometry "position")
        # moves: it cannot be predicted for seconds. In a velocity odometry's frame its
        # apparent velocity is mostly that velocity's bias, carried on below.
        fastest_m_s = cfg.ff_limit_m_s if cfg.odometry == "velocity" else STILL_WALL_M_S
        if (self._position_m is None or self._wall_x is None or not self._history
                or self._wall_t_s is None or abs(self._wall_x[1]) > fastest_m_s):
            return None
        gap_s = now_s - self._wall_t_s
        var_m2 = max(self._wall_p[0, 0], 0.0) + (ODOMETRY_DRIFT_M_S * gap_s) ** 2
        if abs(self._wall_x[1]) <= STILL_WALL_M_S:
            wall_m, rate_m_s = float(self._wall_x[0]), None      # a still wall
        else:
            # The odometry's bias (or the wall's motion) carried on: the wall moves in
            # the odometry's frame, and what its velocity is unsure of grows with time.
            wall_m = float(self._wall_x[0] + self._wall_x[1] * gap_s)
            var_m2 += 2.0 * self._wall_p[0, 1] * gap_s + self._wall_p[1, 1] * gap_s ** 2
            rate_m_s = float(self._wall_x[1]) - self._history[-1][1]
        std_m = math.sqrt(max(var_m2, 0.0))
        if not 0.0 <= gap_s <= cfg.coast_s or std_m > cfg.coast_std_m:
            return None
        return Measurement(now_s, wall_m - self._history[-1][2], rate_m_s, std_m)

    def _vehicle_at(self, t_s: float) -> tuple[float, float]:
        """(velocity m/s, displacement m) of the vehicle at ``t_s`` (held at the ends)."""
        times, velocities, displacements = np.array(self._history).T
        return (float(np.interp(t_s, times, velocities)),
                float(np.interp(t_s, times, displacements)))

    def _track_wall(self, m: Measurement) -> None:
        """One Kalman step of the wall's position and velocity at the estimate's time."""
        velocity_then, moved_then = self._vehicle_at(m.t_s)
        position = float(m.distance_m) + moved_then
        rate = _finite(m.rate_m_s)
        gap_s = math.inf if self._wall_t_s is None else m.t_s - self._wall_t_s
        self._wall_t_s = m.t_s
        if self._wall_x is not None and 0.0 < gap_s <= self._config.lost_timeout_s:
            f = np.array([[1.0, gap_s], [0.0, 1.0]])
            q = WALL_ACCEL_STD_M_S2 ** 2 * np.array(
                [[gap_s ** 4 / 4, gap_s ** 3 / 2], [gap_s ** 3 / 2, gap_s ** 2]])
            x, p = f @ self._wall_x, f @ self._wall_p @ f.T + q
            if abs(position - x[0]) > WALL_JUMP_M:
                x = None
        else:
            x = None
        if x is None:
            # A still wall until the estimates show otherwise.
            x = np.array([position, 0.0])
            p = np.diag([DISTANCE_STD_M ** 2, self._config.max_speed_m_s ** 2])
        z, h, r = [position], [[1.0, 0.0]], [DISTANCE_STD_M ** 2]
        if rate is not None:
            # The rate describes m.t_s: add the vehicle's velocity of that moment, not
            # of now, or every acceleration would look like a moving wall.
            z, h, r = z + [rate + velocity_then], h + [[0.0, 1.0]], r + [RATE_STD_M_S ** 2]
        h = np.array(h)
        s = h @ p @ h.T + np.diag(r)
        gain = np.linalg.solve(s, h @ p).T
        self._wall_x = x + gain @ (np.array(z) - h @ x)
        self._wall_p = (np.eye(2) - gain @ h) @ p

    def _control(self, now_s: float, m: Measurement, velocity: float | None,
                 events: list[str], state: HoldState = HoldState.HOLDING) -> Command:
        cfg = self._config
        dt_s = float(np.clip(now_s - self._t_s, 0.0, MAX_DT_S))
        self._t_s = now_s
        rate = _finite(m.rate_m_s)
        # The estimate is 30-60 ms old: carry it to now with what the vehicle did since
        # (its velocity is measured and clean) and what the wall is doing.
        age_s = float(np.clip(now_s - m.t_s, 0.0, PREDICT_MAX_S))
        distance_m = float(m.distance_m)
        if velocity is not None and self._wall_x is not None:
            # The wall's apparent velocity (its own + the odometry's bias); with no rate
            # given, a still wall is assumed.
            wall_rate = _clip(self._wall_x[1], self._ff_limit_m_s()) if rate is not None else 0.0
            moved_m = self._history[-1][2] - self._vehicle_at(now_s - age_s)[1]
            distance_m += wall_rate * age_s - moved_m
            # d(distance)/dt now: the estimate's rate without its noise and latency.
            rate_now = wall_rate - velocity
        else:
            wall_rate = None
            rate_now = rate if rate is not None else (
                -velocity if velocity is not None else None)
            if rate is not None:
                distance_m += rate * age_s
        error_m = distance_m - self._distance_m
        e_m = math.copysign(max(abs(error_m) - cfg.deadband_m, 0.0), error_m)

        p = gain(cfg, "kp_1_s") * e_m
        d = cfg.kd * rate_now if rate_now is not None else 0.0
        ff = cfg.ff * wall_rate if wall_rate is not None else 0.0

        # Does the vehicle follow the setpoints? (avoidance may override them) The
        # autopilot's velocity loop runs on its own (biased) velocity: compare that.
        raw = self._velocity_m_s if velocity is not None else None
        if raw is not None:
            while len(self._commands) > 1 and self._commands[1][0] <= now_s - NOT_FOLLOWED_S:
                self._commands.popleft()     # keep the last command older than the window
            commands = np.array([c for _, c in self._commands])
            tolerance = np.maximum(NOT_FOLLOWED_MIN_M_S, NOT_FOLLOWED_FRACTION * np.abs(commands))
            if not np.min(commands - tolerance) <= raw <= np.max(commands + tolerance):
                if self._mismatch_t_s is None:
                    self._mismatch_t_s = now_s
                if now_s - self._mismatch_t_s > NOT_FOLLOWED_S and not self._not_followed:
                    self._not_followed = True
                    events.append("setpoints not followed: integrator frozen")
            else:
                self._mismatch_t_s = None
                self._not_followed = False

        g = self._disturbance(now_s, velocity)

        nearest_m = min(distance_m, float(m.distance_m))
        too_close = nearest_m < cfg.min_safe_m
        if too_close and not self._too_close:
            events.append(_event(f"too close ({nearest_m:.2f} m): moving away only"))
        self._too_close = too_close

        if g < 0.0:
            # Pushed toward the wall: the estimate's rate lags the push, so the fused
            # wall velocity reads as a wall that recedes; following it further would
            # steer toward the wall while the vehicle is blown at it. What it was before
            # the push (an odometry bias being compensated) stays.
            if self._ff_push_m_s is None:
                # (A position-held odometry has no bias to keep: never toward the wall.)
                self._ff_push_m_s = max(self._ff_m_s, 0.0) if cfg.odometry == "velocity" \
                    else 0.0
            ff = min(ff, self._ff_push_m_s)
        else:
            self._ff_push_m_s = None
        self._ff_m_s = ff

        # Closing-speed check, on the acoustic rate alone (the odometry is what is in
        # doubt): closer than the set distance and still closing while told to back
        # away, the vehicle does not do what it is told in the wall's frame.
        # Only for an odometry whose bias is compensated (odometry "velocity"): a vehicle
        # that flies a position target does what it is told, and on ArduCopter SITL the
        # check only added a rebound to the approach's overshoot.
        closing = (cfg.odometry == "velocity" and state is HoldState.HOLDING
                   and rate is not None and rate < -CLOSING_M_S
                   and error_m < 0.0 and self._command_m_s <= 0.0)
        if not closing:
            self._closing_t_s = None
        elif self._closing_t_s is None:
            self._closing_t_s = now_s
        harder = self._closing_t_s is not None and now_s - self._closing_t_s >= CLOSING_S
        if harder and not self._backing_off:
            events.append("closing while backing off: away harder")
        self._backing_off = harder

        # Blind on a velocity odometry (PX4): the coast's distance is that velocity
        # integrated, and its bias may change by tenths of a m/s while no estimate
        # comes (PX4 SIH: -0.1 to -0.5 m/s over a 1.7 s coast, toward the wall, which it
        # flew through while the coast still read 0.1 m of room). The coast keeps the
        # bias compensated and may back away; it never closes in on the wall.
        blind = state is HoldState.COASTING and cfg.odometry == "velocity"

        # A push toward the wall is answered beyond the speed limit (away only, within
        # ff_limit_m_s more): on ArduCopter V4.5.7 SITL a 3 m/s gust held the command at
        # -max_speed_m_s for most of its 3 s and came to 0.22 m of the wall.
        away = min(g, 0.0)

        def limited(closing: float) -> tuple[float, float]:
            """(command, the sum of the terms) for the closing terms."""
            # The closing speed asked for is limited (what the estimator follows), the
            # apparent wall velocity followed on top of it within its own limit.
            asked = min(closing, 0.0) if blind else closing
            out = _clip(asked, cfg.max_speed_m_s) + ff if cfg.odometry == "velocity" \
                else _clip(asked + ff, cfg.max_speed_m_s)
            out += away
            step = cfg.max_accel_m_s2 * dt_s
            # Slowing down (toward zero, not through it) may go faster: a late stop
            # near a wall costs more than a brisk one, and the autopilot limits its own
            # deceleration anyway. So may backing away harder: it stops a vehicle that
            # still closes in (in the controller tests' loop a bias jump of 0.4 m/s toward
            # the wall came to 0.090 m at max_accel_m_s2, 0.156 m now). Slowing is judged on the
            # vehicle's motion relative to the wall: with odometry "velocity" the
            # command less the bias compensation (the feed-forward). There the command
            # to stop a vehicle that closes in at 0.3 m/s on a 0.28 m/s bias goes from
            # +0.05 to -0.25 m/s, through zero, and at max_accel_m_s2 PX4 SIH closed
            # from 0.29 to 0.09 m (it had come in that fast before OFFBOARD).
            base = ff if cfg.odometry == "velocity" else 0.0
            prev, want = self._command_m_s - base, out - base
            slowing = prev != 0.0 and want * prev >= 0.0 and abs(want) < abs(prev)
            through = base != 0.0 and want * prev < 0.0
            if slowing or harder or through or away < -FAST_PUSH_M_S:
                step *= BRAKE_ACCEL_FACTOR
            if harder:
                want = min(want, max(prev - step, -(cfg.max_speed_m_s + self._ff_limit_m_s())
                                     - base))
            moved = float(np.clip(want, prev - step, prev + step))
            if through and not harder and moved * prev < 0.0:
                # Past zero (the vehicle stops relative to the wall) the normal rate.
                moved = math.copysign(min(abs(moved), step / BRAKE_ACCEL_FACTOR), moved)
            out = moved + base
            return (min(out, 0.0) if too_close else out), closing + ff + away

        integral = min(self._integral_m_s, 0.0) if too_close else self._integral_m_s
        out, total = limited(p + integral + d + g - away)
        # Conditional integration: not while the output is held back in the direction
        # the error pushes, nor while the vehicle ignores the setpoints, nor while the
        # error is so large that P alone exceeds what I may add (a step of the set
        # distance would wind it up, and it would take kp/ki seconds to unwind).
        limit_m_s = gain(cfg, "integral_limit_m_s")
        if (not self._not_followed and not (total - out) * e_m > 0.0
                and abs(p) <= limit_m_s):
            integral = _clip(integral + gain(cfg, "ki_1_s2") * e_m * dt_s, limit_m_s)
            if too_close:
                integral = min(integral, 0.0)
            out, total = limited(p + integral + d + g - away)
        self._integral_m_s = integral
        self._command_m_s = out
        self._commands.append((now_s, out))
        self._sent.append((now_s, out))
        return Command(now_s, state, out, error_m=error_m, p_m_s=p,
                       i_m_s=integral, d_m_s=d, ff_m_s=ff, dist_m_s=g,
                       saturated=not math.isclose(out, total, abs_tol=1e-12),
                       events=tuple(events))

    def _disturbance(self, now_s: float, velocity: float | None) -> float:
        """The disturbance rejection term, m/s: ``-kdist`` times the vehicle's velocity
        that the setpoints sent do not explain (the measured velocity minus a model of
        the autopilot's answer to them: :data:`RESPONSE_DELAY_S` dead time, then a
        first-order lag of :data:`RESPONSE_TAU_S`). A gust pushes the vehicle toward the
        wall before the distance has changed much: this answers the push itself, as
        the autopilot's own velocity loop does, only harder. Nothing (and the model
        restarts from the measured velocity) without a velocity or while the vehicle
        does not follow the setpoints (avoidance overriding them is no gust to fight)."""
        cfg = self._config
        kdist = gain(cfg, "kdist")
        if velocity is None or self._not_followed or kdist == 0.0:
            self._model_m_s, self._model_t_s = velocity, now_s
            return 0.0
        if self._model_m_s is None or self._model_t_s is None or now_s < self._model_t_s:
            self._model_m_s, self._model_t_s = velocity, now_s
        # The setpoint in effect at now - delay (the latest sent no later than that).
        while len(self._sent) > 1 and self._sent[1][0] <= now_s - RESPONSE_DELAY_S:
            self._sent.popleft()
        sent = self._sent[0][1] if self._sent else 0.0
        dt_s = float(np.clip(now_s - self._model_t_s, 0.0, MAX_DT_S))
        self._model_m_s += (1.0 - math.exp(-dt_s / RESPONSE_TAU_S)) * (sent - self._model_m_s)
        self._model_t_s = now_s
        unexplained = velocity - self._model_m_s
        push = math.copysign(max(abs(unexplained) - DISTURBANCE_DEADBAND_M_S, 0.0), unexplained)
        # Toward the wall within the speed limit; away within the feed-forward's too.
        return float(np.clip(-kdist * push, -(cfg.max_speed_m_s + self._ff_limit_m_s()),
                             cfg.max_speed_m_s))


class PaperServoController(WallHoldController):
    """The paper's Algorithm 2: a proportional servo on the latest distance estimate.

    ``velocity = kp_1_s * (d - d_ref)`` on the newest estimate as it is (no carrying it
    to now, no rate or derivative, no feed-forward, no integral, no acceleration limit,
    no holding on odometry through a dropout). What the product needs to be safe stays
    the same for both: the speed limit, never toward a wall closer than ``min_safe_m``,
    the brake-then-stop failsafes, engagement. Kept to compare against
    (``wallhold.controller = "paper"``, the wall-hold benchmark).
    """

    def _coast(self, now_s: float) -> Measurement | None:
        return None

    def _control(self, now_s: float, m: Measurement, velocity: float | None,
                 events: list[str], state: HoldState = HoldState.HOLDING) -> Command:
        cfg = self._config
        self._t_s = now_s
        error_m = float(m.distance_m) - self._distance_m
        p = gain(cfg, "kp_1_s") * error_m
        out = _clip(p, cfg.max_speed_m_s)
        too_close = float(m.distance_m) < cfg.min_safe_m
        if too_close and not self._too_close:
            events.append(_event(f"too close ({m.distance_m:.2f} m): moving away only"))
        self._too_close = too_close
        if too_close:
            out = min(out, 0.0)
        self._command_m_s = out
        return Command(now_s, state, out, error_m=error_m, p_m_s=p,
                       saturated=not math.isclose(out, p, abs_tol=1e-12), events=tuple(events))


#: The autopilot's acceleration answer to an acceleration setpoint, as
#: :class:`AccelerationController` models it: a dead time (s) and a first-order lag (s),
#: fitted to PX4 SIH's true acceleration along the axis in five 25 s OFFBOARD holds
#: (0.03-0.10 s and 0.13-0.21 s; the thrust tilt follows its attitude loop).
ACCEL_RESPONSE_DELAY_S = 0.05
ACCEL_RESPONSE_TAU_S = 0.15
#: The filter's assumptions: the noise of one distance estimate (m); how much the
#: vehicle's closing speed moves by itself (a random acceleration, m²/s³), its modelled
#: answer to the setpoints (m²/s⁵), and how fast the push changes (m²/s⁵). The push is
#: what makes the vehicle accelerate that the setpoints do not: in PX4 SIH its EKF's
#: tilt error, 0.25-0.68 m/s² toward the wall and changing by 0.2 m/s² over seconds
#: (g times a 1.5-4° error); a gust elsewhere. The push's noise is set for following
#: it, and what the model leaves out (the answer's own gain and lag vary from flight
#: to flight). Two flights each of the companion on PX4 SIH, hold RMS: 0.98 / 0.89 cm
#: with 0.043, 0.82 / 0.92 with 0.15, 0.94 / 1.13 with 0.43 (flights differ more than
#: these do). More follows the estimates' noise more (the controller tests' steady
#: push: 4.1, 4.7 and 5.6 mm) and shortens a coast (0.15: none at all).
ACCEL_DISTANCE_STD_M = 0.004
ACCEL_SPEED_Q_M2_S3 = 0.00086
ACCEL_ANSWER_Q_M2_S5 = 0.0043
ACCEL_PUSH_Q_M2_S5 = 0.043
#: ... and how fast the push really changes when nothing measures it (m/s² per s: PX4
#: SIH's fastest change over seconds), which is what the uncertainty of a coast grows
#: with (as a random walk, m²/s⁵), and that of the push a filter restarts from after a
#: brake.
ACCEL_PUSH_DRIFT_M_S3 = 0.08
ACCEL_COAST_PUSH_Q_M2_S5 = ACCEL_PUSH_DRIFT_M_S3 ** 2
#: An estimate more than this many standard deviations (the filter's prediction's and
#: the estimate's) from where the filter has the wall is left out; this many in a row,
#: within ACCEL_GATE_AGREE_M of each other, start the filter again at them (m).
ACCEL_GATE_SIGMA = 5.0
ACCEL_GATE_REJECTS = 8
ACCEL_GATE_AGREE_M = 0.03
#: An acceleration controller's brake backs away from the wall at this speed, m/s.
BRAKE_AWAY_M_S = 0.1
#: A brake cancels the push averaged over this (s): one estimate moves the filter's push
#: by up to ~0.1 m/s² (4 mm estimates), which over a 1.4 s coast and brake is 10 cm.
PUSH_SMOOTH_TAU_S = 0.5
#: The push filter's first uncertainty (m/s²; it is learned within ~1 s) and its limit.
ACCEL_PUSH_START_STD_M_S2 = 0.5
ACCEL_PUSH_MAX_M_S2 = 3.0


class AccelerationController(WallHoldController):
    """Wall-hold by acceleration setpoints along the sensor axis (pure).

    For an autopilot that flies acceleration setpoints without its own velocity loop
    (PX4 OFFBOARD with the velocity left out): the vehicle's motion along the axis then
    follows the acoustic distance alone, and no odometry error enters it. PX4 SIH's EKF
    velocity is 0.1-0.3 m/s RMS off the truth, and a velocity setpoint makes PX4 fly
    that error (:class:`WallHoldController` compensates it from the estimates, up to
    1.6-1.9 cm RMS of hold there).

    A Kalman filter on the estimates alone (state: distance, closing speed, the
    vehicle's answer to the setpoints sent, the push; the answer modelled as
    :data:`ACCEL_RESPONSE_DELAY_S` then a lag of :data:`ACCEL_RESPONSE_TAU_S`)::

        x     = the filter at the newest estimate, carried to now + the dead time + the
                lag with the setpoints sent (what the vehicle will do when the next
                setpoint acts)
        a     = accel_kp_1_s2 * (d - d_ref) - accel_kd_1_s * closing - push
        a     = within accel_limit_m_s2; no faster toward the wall than max_speed_m_s
                (nor away), as an acceleration that brings the closing speed back to it
        a     = no position term toward the wall while coasting (no estimate: the
                filter alone, for coast_s while its distance is within coast_std_m),
                nor closer than min_safe_m

    An estimate more than :data:`ACCEL_GATE_SIGMA` standard deviations from the
    filter's prediction is left out (a phantom); :data:`ACCEL_GATE_REJECTS` in a row
    that agree start the filter again at them (the wall moved at once).

    The brake (a lost estimate, a fault), for ``brake_s``: an acceleration that backs
    the vehicle away from the wall at :data:`BRAKE_AWAY_M_S` on the filter alone (its
    push cancelled, its closing speed held there by ``accel_kd_1_s``, no distance
    term). Not a zero velocity: the autopilot flies that on its odometry, and PX4
    SIH's EKF velocity is 0.1-0.3 m/s off the truth and changed by 0.14 m/s within one
    brake; nor the odometry's closing speed where it is the faster (less its offset
    from the filter's while holding): that backed two of four SIH dropout flights away
    at up to 0.5 m/s, into a range where the wall was heard in 5-14 % of updates, and
    the hold was lost. Without a filter (engaged before any estimate) a zero velocity.
    When holding resumes the filter starts again from the estimate and from the push
    it had (as unsure as :data:`ACCEL_PUSH_DRIFT_M_S3` allows for the time since).
    Otherwise the odometry is not used (``odometry`` is ignored), nor are
    ``deadband_m``, the velocity gains, ``max_accel_m_s2`` or ``kdist``.
    """

    _estimate_std_m = ACCEL_DISTANCE_STD_M
    _gap_needs_run = True        # one estimate moves the filter's closing speed

    def __init__(self, config: WallHoldConfig):
        super().__init__(config)
        self._kf_x: np.ndarray | None = None     # [distance m, closing m/s, answer m/s², push m/s²]
        self._kf_p: np.ndarray | None = None
        self._kf_t_s: float | None = None        # the estimate time the filter describes
        self._accels: deque[tuple[float, float]] = deque(maxlen=128)   # (t_s, m/s² sent)
        # The push when the filter was last given up (m/s², its time s): where a
        # filter after a brake starts from.
        self._push_kept: tuple[float, float] | None = None
        # The push averaged over PUSH_SMOOTH_TAU_S (m/s²): what a brake cancels.
        self._push_smooth_m_s2 = 0.0
        # The estimates left out in a row, far from the filter (m), and the newest's time.
        self._rejected: deque[float] = deque(maxlen=ACCEL_GATE_REJECTS)
        self._gated_t_s: float | None = None

    def _reset_loop(self, now_s: float, start_m_s: float | None) -> None:
        super()._reset_loop(now_s, start_m_s)
        if self._kf_x is not None:
            self._push_kept = (self._push_smooth_m_s2, float(self._kf_t_s))
        self._kf_x = self._kf_p = self._kf_t_s = None
        # A new deque, not cleared: update() keeps the old one through a brake.
        self._accels = deque(maxlen=self._accels.maxlen)
        self._rejected.clear()

    def engage(self, now_s: float, distance_m: float | None = None) -> tuple[str, ...]:
        if self._state is HoldState.OFF:
            self._push_kept = None           # a new engagement learns the push anew
        return super().engage(now_s, distance_m)

    def update(self, now_s: float, measurement: Measurement | None,
               vehicle_velocity_m_s: float | None, fault: str | None = None,
               vehicle_position_m: float | None = None) -> Command:
        """As :meth:`WallHoldController.update`; the brake as the class says."""
        held = self._state in (HoldState.HOLDING, HoldState.COASTING)
        kept = (self._kf_x, self._kf_p, self._kf_t_s, self._accels)
        cmd = super().update(now_s, measurement, vehicle_velocity_m_s, fault,
                             vehicle_position_m)
        if cmd.state is not HoldState.BRAKING:
            return cmd
        if held and kept[0] is not None:
            # Into the brake: the filter goes on (the base class starts the loop again).
            self._kf_x, self._kf_p, self._kf_t_s, self._accels = kept
        cfg = self._config
        if self._kf_x is not None and now_s - self._kf_t_s <= (cfg.lost_timeout_s + cfg.coast_s
                                                               + cfg.brake_s):
            # Away from the wall at BRAKE_AWAY_M_S on the filter alone: its push
            # cancelled, its closing speed held there (no distance term: it is the
            # distance that is lost). Blind, the push drifts (PX4 SIH: by 0.35 m/s²
            # within half a second, 15 cm toward the wall over one brake): a slow
            # retreat leaves that drift room.
            x, _ = self._predict(self._kf_x.copy(), None, self._kf_t_s,
                                 now_s + ACCEL_RESPONSE_DELAY_S + ACCEL_RESPONSE_TAU_S)
            push, closing = self._push_smooth_m_s2, float(x[1])
            out = _clip(-cfg.accel_kd_1_s * (closing + BRAKE_AWAY_M_S) - push,
                        cfg.accel_limit_m_s2)
            self._accels.append((now_s, out))
            return replace(cmd, velocity_m_s=None, acceleration_m_s2=out,
                           d_m_s=-cfg.accel_kd_1_s * closing, ff_m_s=-push)
        return cmd

    def _sent_at(self, t_s: float) -> float:
        """The acceleration setpoint in effect at ``t_s`` (0 before the first)."""
        # From the newest: the times asked for are within a fraction of a second of now.
        for ts, a in reversed(self._accels):
            if ts <= t_s:
                return a
        return 0.0

    def _predict(self, x: np.ndarray, p: np.ndarray | None, t0_s: float, t1_s: float,
                 push_q: float | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """The filter carried from ``t0_s`` to ``t1_s`` with the setpoints sent (those
        to come: the last one), in steps of at most 25 ms, the push's noise ``push_q``
        (None: :data:`ACCEL_PUSH_Q_M2_S5`)."""
        span_s = t1_s - t0_s
        n = max(int(math.ceil(span_s / 0.025)), 1)
        dt = span_s / n
        if dt <= 0.0:
            return x, p
        lag = 1.0 - math.exp(-dt / ACCEL_RESPONSE_TAU_S)
        f = np.array([[1.0, -dt, -0.5 * dt * dt, -0.5 * dt * dt],
                      [0.0, 1.0, dt, dt],
                      [0.0, 0.0, 1.0 - lag, 0.0],
                      [0.0, 0.0, 0.0, 1.0]])
        q = np.diag([0.0, ACCEL_SPEED_Q_M2_S3, ACCEL_ANSWER_Q_M2_S5,
                      ACCEL_PUSH_Q_M2_S5 if push_q is None else push_q]) * dt
        t = t0_s
        for _ in range(n):
            x = f @ x + np.array([0.0, 0.0, lag * self._sent_at(t - ACCEL_RESPONSE_DELAY_S), 0.0])
            if p is not None:
                p = f @ p @ f.T + q
            t += dt
        x[3] = _clip(x[3], ACCEL_PUSH_MAX_M_S2)
        return x, p

    def _filter(self, m: Measurement, velocity: float | None) -> None:
        """One Kalman step with the estimate ``m`` (at its own time)."""
        if self._kf_x is None or self._kf_t_s is None or m.t_s < self._kf_t_s \
                or m.t_s - self._kf_t_s > self._config.lost_timeout_s + self._config.coast_s:
            # The closing speed from the estimate's rate (the odometry's velocity may be
            # tenths of a m/s off: PX4 SIH); the push from before a brake, as unsure as
            # it may have changed since (ACCEL_PUSH_DRIFT_M_S3).
            rate = _finite(m.rate_m_s)
            closing = -rate if rate is not None else 0.0
            push, push_std = 0.0, ACCEL_PUSH_START_STD_M_S2
            if self._push_kept is not None and m.t_s >= self._push_kept[1]:
                push = self._push_kept[0]
                push_std = min(max(ACCEL_PUSH_DRIFT_M_S3 * (m.t_s - self._push_kept[1]),
                                   0.1), ACCEL_PUSH_START_STD_M_S2)
            self._kf_x = np.array([float(m.distance_m), closing, 0.0, push])
            self._push_smooth_m_s2 = push
            self._kf_p = np.diag([ACCEL_DISTANCE_STD_M ** 2, 0.1 ** 2, 0.1 ** 2,
                                  push_std ** 2])
            self._kf_t_s = m.t_s
            return
        x, p = self._predict(self._kf_x, self._kf_p, self._kf_t_s, m.t_s)
        s = p[0, 0] + ACCEL_DISTANCE_STD_M ** 2
        innovation = float(m.distance_m) - x[0]
        if innovation ** 2 > ACCEL_GATE_SIGMA ** 2 * s:
            # Far off where the filter has the wall: a phantom (PX4 SIH: one at 5 cm
            # while the wall was silent, and the hold flew into the wall after it), or
            # the wall moved at once. Left out; ACCEL_GATE_REJECTS in a row, all
            # within a few cm of each other, are the wall: the filter starts there.
            self._rejected.append(float(m.distance_m))
            self._gated_t_s = m.t_s
            if len(self._rejected) >= ACCEL_GATE_REJECTS and \
                    max(self._rejected) - min(self._rejected) <= ACCEL_GATE_AGREE_M:
                self._rejected.clear()
                self._push_kept = (self._push_smooth_m_s2, float(self._kf_t_s))
                self._kf_x = None
                self._filter(m, velocity)
            return
        self._rejected.clear()
        k = p[:, 0] / s
        gap_s = m.t_s - self._kf_t_s
        self._kf_x = x + k * (float(m.distance_m) - x[0])
        self._kf_p = p - np.outer(k, p[0, :])
        self._kf_t_s = m.t_s
        self._push_smooth_m_s2 += (1.0 - math.exp(-gap_s / PUSH_SMOOTH_TAU_S)) \
            * (float(self._kf_x[3]) - self._push_smooth_m_s2)

    def _coast(self, now_s: float) -> Measurement | None:
        """The filter's distance now, while it is within ``coast_std_m`` (its push
        changing as fast as :data:`ACCEL_COAST_PUSH_Q_M2_S5` says) and the last estimate
        is no older than ``coast_s``; else None (brake)."""
        cfg = self._config
        if self._kf_x is None or self._kf_t_s is None or not 0.0 <= now_s - self._kf_t_s <= cfg.coast_s:
            return None
        x, p = self._predict(self._kf_x.copy(), self._kf_p.copy(), self._kf_t_s, now_s,
                             ACCEL_COAST_PUSH_Q_M2_S5)
        std_m = math.sqrt(max(p[0, 0], 0.0))
        if std_m > cfg.coast_std_m:
            return None
        return Measurement(self._kf_t_s, float(x[0]), None, std_m)

    def _control(self, now_s: float, m: Measurement, velocity: float | None,
                 events: list[str], state: HoldState = HoldState.HOLDING) -> Command:
        cfg = self._config
        self._t_s = now_s
        if state is HoldState.HOLDING and m.t_s not in (self._kf_t_s, self._gated_t_s):
            self._filter(m, velocity)
        if self._kf_x is None:
            self._filter(m, velocity)
        # What the vehicle will do when the next setpoint acts.
        horizon_s = ACCEL_RESPONSE_DELAY_S + ACCEL_RESPONSE_TAU_S
        x, _ = self._predict(self._kf_x.copy(), None, self._kf_t_s,
                             max(now_s, self._kf_t_s) + horizon_s)
        distance_m, closing, push = float(x[0]), float(x[1]), float(self._kf_x[3])
        error_m = distance_m - self._distance_m
        p_term = cfg.accel_kp_1_s2 * error_m
        too_close = min(distance_m, float(m.distance_m)) < cfg.min_safe_m
        if too_close and not self._too_close:
            events.append(_event(f"too close ({min(distance_m, float(m.distance_m)):.2f} m): "
                                 "moving away only"))
        self._too_close = too_close
        if (state is HoldState.COASTING or too_close) and p_term > 0.0:
            p_term = 0.0            # blind or too close: never pulled toward the wall
        total = p_term - cfg.accel_kd_1_s * closing - push
        # No faster than max_speed_m_s either way: beyond it, the acceleration that
        # brings the closing speed back (at the derivative gain's rate).
        kd = max(cfg.accel_kd_1_s, 1.0)
        out = min(total, kd * (cfg.max_speed_m_s - closing) - push)
        out = max(out, -kd * (cfg.max_speed_m_s + closing) - push)
        out = _clip(out, cfg.accel_limit_m_s2)
        self._accels.append((now_s, out))
        self._command_m_s = 0.0
        return Command(now_s, state, None, error_m=error_m, p_m_s=p_term,
                       d_m_s=-cfg.accel_kd_1_s * closing, ff_m_s=-push,
                       saturated=not math.isclose(out, total, abs_tol=1e-12),
                       events=tuple(events), acceleration_m_s2=out)


def make_controller(config: WallHoldConfig) -> WallHoldController:
    """The controller ``config.controller`` names."""
    kind = {"paper": PaperServoController, "acceleration": AccelerationController}
    return kind.get(config.controller, WallHoldController)(config)


# ---------------------------------------------------------------------- geometry
def axis_vector(orientation: int) -> tuple[float, float, float]:
    """Unit vector of a ``MAV_SENSOR_ORIENTATION`` in the body frame (x forward, y right,
    z down).

    Raises
    ------
    ConfigError
        An orientation wall-hold does not support (naming ``sensor.orientation``).
    """
    try:
        axis = None if isinstance(orientation, bool) else _AXES.get(orientation)
    except TypeError:                       # unhashable: not an orientation either
        axis = None
    if axis is None:
        supported = ", ".join(str(k) for k in _AXES)
        raise ConfigError(f"sensor.orientation = {orientation}: wall-hold supports "
                          f"{supported}")
    return axis


def body_from_ned(vx_m_s: float, vy_m_s: float, vz_m_s: float,
                  yaw_rad: float) -> tuple[float, float, float]:
    """A NED velocity (m/s) in the body frame rotated by the heading only.

    Roll and pitch are left out: a multirotor holding a wall flies nearly level, and
    the few degrees of tilt change the along-axis speed by under 1 %.

    Returns
    -------
    (forward, right, down) : tuple of float, m/s
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    forward, right = np.array([[c, s], [-s, c]]) @ np.array([vx_m_s, vy_m_s])
    return float(forward), float(right), float(vz_m_s)


def velocity_along(orientation: int, v_body: tuple[float, float, float]) -> float:
    """The vehicle's velocity toward where the sensor looks, m/s (body-frame ``v_body``)."""
    return float(np.dot(axis_vector(orientation), v_body))
