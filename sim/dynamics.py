"""Point-mass dynamics of a multirotor under an ArduPilot-like velocity controller.

Pure and deterministic given a seed (numpy only, no clock or I/O): the simulated
autopilot (:mod:`sim.autopilot`) feeds it time-stamped inputs and asks it where the
vehicle is and how hard the motors work, sample by sample, for the microphone audio.

Model (local NED; yaw stays 0, so the body frame is the local frame)
    * **Vehicle**: mass ``m``, linear drag ``D`` on the air-relative velocity::

          m dv/dt = m a_h - D (v - w)

      ``a_h`` is the horizontal acceleration the thrust produces (the commanded one),
      ``w`` the wind.
    * **Velocity controller** (ArduCopter's position controller in velocity mode,
      simplified): the target velocity is shaped so that it changes by at most
      ``accel_max`` per second (``WPNAV_ACCEL``); a PI loop on the shaped target,
      ``a = (v_des - v) / tau + I + (D / m) v`` with ``I' = k_i (v_des - v)``, the
      last term feeding forward the drag at the vehicle's own (ground) speed (the
      wind is unknown to it, and the integrator takes it out); ``|a|`` is clipped to
      ``accel_max`` and the integrator stops integrating while the output saturates.
    * **Wind** along x and y: Ornstein-Uhlenbeck turbulence of standard deviation
      ``turbulence_m_s`` and correlation time ``turbulence_correlation_s`` per axis
      (started from its stationary distribution), plus scripted :class:`Gust` s along
      +x (toward the wall) with raised-cosine edges of :data:`GUST_EDGE_S`.
    * **Height** (z = -altitude, altitude 0 on the ground where the vehicle started):
      held (not integrated) until a target altitude is given with
      :meth:`MultirotorDynamics.set_target_altitude`; from then on a simplified
      ArduCopter altitude controller: the climb-rate demand is
      ``clip(altitude_p_1_s * (target - altitude), ±climb_rate_max_m_s)``
      (``PSC_POSZ_P`` = 1/s; ``climb_rate_max_m_s`` 0.5 m/s like a gentle
      ``WPNAV_SPEED_UP``), and the climb rate follows that demand to first order,
      ``dv_up/dt = clip((demand - v_up) / climb_tau_s, ±vertical_accel_max_m_s2)``
      (0.25 s, 0.5 m/s²: with P = 1/s the two loops are critically damped, and the
      vehicle reaches 1 m about 4 s after it leaves the ground). The vertical loop only
      follows its target: who sets the target (a take-off, the pilot's stick, a
      mission) is the caller's business (:mod:`sim.autopilot`). The vertical drag is
      the horizontal one, ``D v_up``, fed forward by the controller, so the thrust's
      vertical acceleration beyond gravity is ``a_z = dv_up/dt + (D / m) v_up``: a
      little more thrust while climbing, a little less while descending. A target of 0
      (or below) lands: the controller aims :data:`LANDING_AIM_M` below the ground so
      that it touches down at ~0.25 m/s, and the vehicle then stays on the ground.
    * **Throttle**: the thrust must carry the weight and give ``a_h`` and ``a_z``:
      ``T = m sqrt((g + a_z)^2 + |a_h|^2)``. Thrust goes as rpm², and rpm as
      ``duty ** rpm_exponent`` (the acoustic source model), so the collective duty is
      ``hover_duty * (T / (m g)) ** (1 / (2 rpm_exponent))``; :attr:`DynamicsState.duty_factor`
      is that factor (exactly 1 in a still hover).
    * **Ground**: while not flying (disarmed), or flying with a target altitude but
      still on the ground (altitude 0, no climb demanded: spinning up, landed), the
      vehicle sits still, the horizontal controller is reset and the factor is 1.
      Disarmed in the air it falls (gravity and drag, no thrust) to the ground, where it
      stops dead (the touchdown speed is kept in :attr:`MultirotorDynamics.last_touchdown_m_s`).
    * **Wall** (optional, piecewise linear in time along x): the vehicle cannot get
      closer than ``min_wall_gap_m``; contacts are counted and the closest distance kept.
    * **Simple avoidance** (:func:`simple_avoidance`, applied by the caller to the
      target): ArduCopter's ``AC_Avoid`` speed limit toward an obstacle and back-away
      inside its margin.

Integration: semi-implicit Euler in fixed steps of ``step_s`` (<= 5 ms) of simulated
time on the grid ``k * step_s``, whatever the call pattern: :meth:`MultirotorDynamics.step`
advances to the last grid time not after its argument, and inputs take effect at the
first grid step that starts at or after their time stamp. Two runs with the same seed
and the same time-stamped inputs give the same states however often ``step`` is called.
A short history of ``(t, x, vx, duty_factor, altitude, climb rate)`` (``history_s``) can
be read from another thread (the audio renderer) at any time, interpolated
(:meth:`MultirotorDynamics.sample`, :meth:`MultirotorDynamics.sample_altitude`).
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass

import numpy as np

__all__ = ["GRAVITY_M_S2", "GUST_EDGE_S", "MAX_STEP_S", "AVOID_BACKUP_SPEED_M_S", "AVOID_POSITION_P_1_S",
           "LANDING_AIM_M",
           "Gust", "DynamicsParams", "DynamicsState", "MultirotorDynamics", "gust_wind_m_s", "duty_factor",
           "simple_avoidance", "sqrt_controller"]

#: Standard gravity, m/s².
GRAVITY_M_S2 = 9.80665
#: Rise and fall time of a gust's raised-cosine edges, s.
GUST_EDGE_S = 0.3
#: Longest integration step, s.
MAX_STEP_S = 0.005
#: ArduPilot's ``AVOID_BACKUP_SPD``: fastest back-away inside the avoidance margin, m/s.
AVOID_BACKUP_SPEED_M_S = 0.75
#: ArduCopter's horizontal position P gain (``PSC_POSXY_P``), which simple avoidance uses, 1/s.
AVOID_POSITION_P_1_S = 1.0
#: A target altitude of 0 (or below) aims this far below the ground, so that the
#: altitude loop (P 1/s) touches down at about this speed in m/s instead of creeping, m.
LANDING_AIM_M = 0.25
#: How far past the newest history entry a position is extrapolated with its velocity, s.
_EXTRAPOLATE_MAX_S = 0.1
_NORMALS_BLOCK = 256


@dataclass(frozen=True)
class Gust:
    """A scripted gust along +x (toward the wall): ``speed_m_s`` for ``duration_s`` from ``start_s``.

    The wind rises from 0 over the first :data:`GUST_EDGE_S` and falls back over the
    last (raised-cosine edges, shortened to half the duration for short gusts), so the
    full speed holds for ``duration_s - 2 * GUST_EDGE_S``. Negative speeds blow along -x.
    """

    start_s: float
    speed_m_s: float
    duration_s: float

    def __post_init__(self):
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0):
            raise ValueError(f"Gust.start_s must be >= 0, got {self.start_s!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(f"Gust.duration_s must be > 0, got {self.duration_s!r}")
        if not math.isfinite(self.speed_m_s):
            raise ValueError(f"Gust.speed_m_s must be finite, got {self.speed_m_s!r}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


def gust_wind_m_s(gusts, t_s) -> np.ndarray:
    """Wind along +x of the scripted gusts at times ``t_s``.

    Parameters
    ----------
    gusts : sequence of Gust
    t_s : float or ndarray, shape (n,)
        Simulated times, s.

    Returns
    -------
    ndarray, shape of ``t_s``
        Sum of the gusts' speeds at those times, m/s.
    """
    t = np.asarray(t_s, dtype=float)
    out = np.zeros(t.shape)
    for g in gusts:
        edge = min(GUST_EDGE_S, 0.5 * g.duration_s)
        rise = np.clip((t - g.start_s) / edge, 0.0, 1.0)
        fall = np.clip((g.end_s - t) / edge, 0.0, 1.0)
        out += g.speed_m_s * 0.5 * (1.0 - np.cos(np.pi * np.minimum(rise, fall)))
    return out


def _gusts_at(gusts, t_s: float) -> float:
    """:func:`gust_wind_m_s` for one time, in plain floats (the integration's hot path)."""
    total = 0.0
    for g in gusts:
        if g.start_s < t_s < g.end_s:
            edge = min(GUST_EDGE_S, 0.5 * g.duration_s)
            u = min((t_s - g.start_s) / edge, (g.end_s - t_s) / edge, 1.0)
            total += g.speed_m_s * 0.5 * (1.0 - math.cos(math.pi * u))
    return total


def duty_factor(accel_m_s2, rpm_exponent: float, gravity_m_s2: float = GRAVITY_M_S2,
                vertical_accel_m_s2=0.0):
    """Collective duty relative to hover for the acceleration the thrust produces.

    Parameters
    ----------
    accel_m_s2 : float or ndarray
        Magnitude of the horizontal acceleration the thrust produces, m/s².
    rpm_exponent : float
        ``rpm = rpm_max * duty ** rpm_exponent``.
    gravity_m_s2 : float
    vertical_accel_m_s2 : float or ndarray
        Upward acceleration the thrust produces beyond carrying the weight, ``a_z``, m/s²
        (positive climbing faster or fighting drag on the way up).

    Returns
    -------
    float or ndarray
        ``(sqrt((g + a_z)^2 + a^2) / g) ** (1 / (2 rpm_exponent))``: >= 1 without ``a_z``.
    """
    thrust_ratio = np.hypot(np.maximum(gravity_m_s2 + vertical_accel_m_s2, 0.0), accel_m_s2) / gravity_m_s2
    return thrust_ratio ** (0.5 / rpm_exponent)


def sqrt_controller(error: float, p: float, second_order_limit: float) -> float:
    """ArduPilot's square-root controller: the rate that closes ``error`` at a bounded
    deceleration.

    Linear (``p * error``) within ``second_order_limit / p**2`` of zero, beyond that
    ``sqrt(2 limit (|error| - limit / (2 p**2)))`` with the sign of the error (the two
    meet with equal slope); ``p = 0`` is the pure ``sqrt(2 limit |error|)``.

    Parameters
    ----------
    error : float
        Distance to close, m.
    p : float
        Linear gain, 1/s.
    second_order_limit : float
        Deceleration, m/s².

    Returns
    -------
    float
        Rate, m/s.
    """
    if second_order_limit <= 0.0:
        return p * error
    if p == 0.0:
        return math.copysign(math.sqrt(2.0 * second_order_limit * abs(error)), error)
    linear_m = second_order_limit / p ** 2
    if abs(error) <= linear_m:
        return p * error
    return math.copysign(math.sqrt(2.0 * second_order_limit * (abs(error) - 0.5 * linear_m)), error)


def simple_avoidance(velocity_m_s: float, distance_m: float, margin_m: float, accel_max_m_s2: float,
                     kp_1_s: float = AVOID_POSITION_P_1_S,
                     backup_speed_m_s: float = AVOID_BACKUP_SPEED_M_S) -> tuple[float, bool]:
    """ArduCopter's simple avoidance (``AC_Avoid``, slide behaviour) of one obstacle ahead.

    Outside the margin the speed toward the obstacle is limited to
    ``sqrt_controller(distance - margin, kp, accel_max)`` (``get_max_speed``): with
    ``kp = 0`` that is ``sqrt(2 accel_max (distance - margin))``, with ArduCopter's
    position gain (``PSC_POSXY_P`` = 1, the default here) it falls linearly to 0 over
    the last ``accel_max / kp**2`` metres, which a vehicle whose velocity lags its
    target can still follow without overshooting into the margin. Inside the margin
    it backs away whatever the request (unless the request already backs away
    faster) at ``sqrt_controller(breach, kp, 0.4 accel_max)``, at most
    ``AVOID_BACKUP_SPD`` (as ``calc_backup_velocity_2D``).

    Parameters
    ----------
    velocity_m_s : float
        Requested velocity, positive toward the obstacle, m/s.
    distance_m : float
        Distance to the obstacle, m.
    margin_m : float
        ``AVOID_MARGIN``, m.
    accel_max_m_s2 : float
        Deceleration the limit assumes, m/s².
    kp_1_s : float
        Position P gain, 1/s (0: pure square root).
    backup_speed_m_s : float
        ``AVOID_BACKUP_SPD``, m/s.

    Returns
    -------
    velocity_m_s : float
        The velocity to fly, m/s.
    active : bool
        True when avoidance changed the request.
    """
    if distance_m < margin_m:
        backup = min(backup_speed_m_s, sqrt_controller(margin_m - distance_m, kp_1_s, 0.4 * accel_max_m_s2))
        if velocity_m_s <= -backup:
            return velocity_m_s, False
        return -backup, True
    limit = sqrt_controller(distance_m - margin_m, kp_1_s, accel_max_m_s2)
    if velocity_m_s > limit:
        return limit, True
    return velocity_m_s, False


@dataclass(frozen=True)
class DynamicsParams:
    """Vehicle, controller and wind of :class:`MultirotorDynamics` (units in the names).

    Attributes
    ----------
    mass_kg : float
        Vehicle mass, kg.
    drag_n_per_m_s : float
        Linear drag coefficient on the air-relative velocity, N per m/s.
    accel_max_m_s2 : float
        Limit of the target shaping and of the commanded acceleration (``WPNAV_ACCEL``), m/s².
    velocity_tau_s : float
        Time constant of the velocity loop (its P gain is ``1 / velocity_tau_s``), s.
    velocity_i_1_s2 : float
        I gain of the velocity loop, (m/s²) per (m/s·s).
    position_p_1_s : float
        P gain of a position loop around it, 1/s (0: none). ArduCopter's GUIDED velocity
        control integrates the (shaped) target velocity into a target position and adds
        ``position_p_1_s * (target position - position)`` to the velocity demand
        (``PSC_POSXY_P``): a push by the wind is undone, not only stopped.
    response_lag_s : float
        Time constant of the acceleration the vehicle gets after the one the loop asks
        for (tilting takes time), s (0: at once).
    turbulence_m_s : float
        Standard deviation of the turbulence per horizontal axis, m/s.
    turbulence_correlation_s : float
        Correlation time of the turbulence, s.
    gusts : tuple of Gust
        Scripted gusts along +x.
    rpm_exponent : float
        Exponent of the rpm-duty law of the source (``sim.acoustics.SourceParams``).
    climb_rate_max_m_s : float
        Fastest climb or descent the altitude loop demands, m/s.
    altitude_p_1_s : float
        P gain of the altitude loop (climb-rate demand per metre of error), 1/s.
    climb_tau_s : float
        Time constant of the climb rate's first-order answer to the demand, s.
    vertical_accel_max_m_s2 : float
        Limit of the vertical acceleration (beyond the drag it also fights), m/s².
    step_s : float
        Integration step, s (at most :data:`MAX_STEP_S`).
    history_s : float
        Length of the readable history, s.
    """

    mass_kg: float = 1.2
    drag_n_per_m_s: float = 0.4
    accel_max_m_s2: float = 2.5
    velocity_tau_s: float = 0.5
    velocity_i_1_s2: float = 0.5
    position_p_1_s: float = 0.0
    response_lag_s: float = 0.0
    turbulence_m_s: float = 0.0
    turbulence_correlation_s: float = 1.0
    gusts: tuple = ()
    rpm_exponent: float = 0.5
    climb_rate_max_m_s: float = 0.5
    altitude_p_1_s: float = 1.0
    climb_tau_s: float = 0.25
    vertical_accel_max_m_s2: float = 0.5
    step_s: float = MAX_STEP_S
    history_s: float = 4.0

    def __post_init__(self):
        checks = {
            "mass_kg": self.mass_kg > 0.0,
            "drag_n_per_m_s": self.drag_n_per_m_s >= 0.0,
            "accel_max_m_s2": self.accel_max_m_s2 > 0.0,
            "velocity_tau_s": self.velocity_tau_s > 0.0,
            "velocity_i_1_s2": self.velocity_i_1_s2 >= 0.0,
            "position_p_1_s": self.position_p_1_s >= 0.0,
            "response_lag_s": self.response_lag_s >= 0.0,
            "turbulence_m_s": self.turbulence_m_s >= 0.0,
            "turbulence_correlation_s": self.turbulence_correlation_s > 0.0,
            "rpm_exponent": self.rpm_exponent > 0.0,
            "climb_rate_max_m_s": self.climb_rate_max_m_s > 0.0,
            "altitude_p_1_s": self.altitude_p_1_s > 0.0,
            "climb_tau_s": self.climb_tau_s > 0.0,
            "vertical_accel_max_m_s2": self.vertical_accel_max_m_s2 > 0.0,
            "step_s": 0.0 < self.step_s <= MAX_STEP_S,
            "history_s": self.history_s > 0.0,
        }
        for key, ok in checks.items():
            value = getattr(self, key)
            if not (ok and math.isfinite(value)):
                raise ValueError(f"DynamicsParams.{key} = {value!r} is out of range")
        object.__setattr__(self, "gusts", tuple(self.gusts))
        if not all(isinstance(g, Gust) for g in self.gusts):
            raise ValueError("DynamicsParams.gusts must be Gust instances")


@dataclass(frozen=True)
class DynamicsState:
    """The state at one grid time (x and y components; m, m/s, m/s²).

    Attributes
    ----------
    t_s : float
    position_m, velocity_m_s : tuple of 2 float
        Local NED x, y (ground frame).
    wind_m_s : tuple of 2 float
        Wind (turbulence plus gusts).
    target_velocity_m_s : tuple of 2 float
        The latest target input.
    shaped_velocity_m_s : tuple of 2 float
        The acceleration-limited target the PI loop follows.
    accel_m_s2 : tuple of 2 float
        Horizontal acceleration the thrust produces (the clipped command).
    duty_factor : float
        Collective duty relative to hover.
    flying : bool
        Armed (the motors carry it when airborne).
    altitude_m : float
        Height above the ground where it started, m (``-z``).
    climb_rate_m_s : float
        Upward velocity, m/s (``-vz``).
    target_altitude_m : float or None
        The latest target altitude (None: the height is held).
    vertical_accel_m_s2 : float
        Upward acceleration the thrust produces beyond the weight, ``a_z``, m/s².
    airborne : bool
        Flying and off the ground (without a target altitude: whenever flying).
    """

    t_s: float
    position_m: tuple
    velocity_m_s: tuple
    wind_m_s: tuple
    target_velocity_m_s: tuple
    shaped_velocity_m_s: tuple
    accel_m_s2: tuple
    duty_factor: float
    flying: bool
    altitude_m: float = 0.0
    climb_rate_m_s: float = 0.0
    target_altitude_m: float | None = None
    vertical_accel_m_s2: float = 0.0
    airborne: bool = False


class MultirotorDynamics:
    """The vehicle's horizontal motion, stepped on a fixed grid (see the module docstring).

    Parameters
    ----------
    params : DynamicsParams
    seed : int
        Seed of the turbulence.
    wall_profile : tuple of (t_s, x_m), optional
        Wall position along x over time (piecewise linear, constant outside), m.
    min_wall_gap_m : float
        Closest the vehicle gets to the wall (a collision clamps it there), m.

    Attributes
    ----------
    position_m, velocity_m_s : ndarray, shape (3,)
        Current x, y, z state (NED: z = -altitude; held until a target altitude is set).
        Assigning to them between steps places the vehicle (a test convenience); the
        history records it at the next :meth:`step`.
    collisions : int
        Contacts with the wall (entries into ``min_wall_gap_m``).
    min_wall_distance_m : float
        Smallest vehicle-to-wall distance so far (inf without a wall), m.
    last_touchdown_m_s : float or None
        Downward speed of the latest arrival on the ground from the air (a landing, or
        a fall after disarming in the air), m/s.
    touchdowns : int
        Arrivals on the ground from the air so far.
    """

    def __init__(self, params: DynamicsParams = DynamicsParams(), seed: int = 0,
                 wall_profile=None, min_wall_gap_m: float = 0.02):
        self.params = params
        p = params
        self._dt = p.step_s
        self._k = p.drag_n_per_m_s / p.mass_kg
        self._kp = 1.0 / p.velocity_tau_s
        self._rng = np.random.default_rng(seed)
        self._normals = np.empty((0, 2))
        self._normal_i = 0
        self._rho = math.exp(-self._dt / p.turbulence_correlation_s)
        self._turb_gain = p.turbulence_m_s * math.sqrt(1.0 - self._rho ** 2)
        if p.turbulence_m_s > 0.0:
            w0 = self._rng.standard_normal(2) * p.turbulence_m_s
            self._turb = [float(w0[0]), float(w0[1])]
        else:
            self._turb = [0.0, 0.0]
        self._gusts = p.gusts
        if wall_profile is not None:
            self._wall_t = np.array([float(t) for t, _ in wall_profile])
            self._wall_x = np.array([float(x) for _, x in wall_profile])
        else:
            self._wall_t = self._wall_x = None
        self.min_wall_gap_m = float(min_wall_gap_m)
        self.collisions = 0
        self.min_wall_distance_m = math.inf
        self._in_contact = False
        self._k_step = 0                       # grid index of the current state
        self.position_m = np.zeros(3)
        self.velocity_m_s = np.zeros(3)
        self._shaped = [0.0, 0.0]
        self._integ = [0.0, 0.0]
        self._accel = [0.0, 0.0]
        self._applied = [0.0, 0.0]          # the acceleration the vehicle has (lagged)
        self._pos_target: list | None = None  # the position loop's target (None: at rest)
        self._factor = 1.0
        self._target = (0.0, 0.0)
        self._flying = False
        self._alt_target: float | None = None  # None: the height is held
        self._vertical_accel = 0.0             # a_z of the thrust (beyond the weight)
        self._airborne = False
        self.last_touchdown_m_s: float | None = None
        self.touchdowns = 0
        self._events: list[tuple[float, str, object]] = []     # (t_s, kind, value), time order
        cap = int(math.ceil(p.history_s / self._dt)) + 2
        self._hist = np.zeros((cap, 6))        # rows t, x, vx, duty_factor, altitude, climb (ring)
        self._hist_start = 0
        self._hist_n = 1                       # the initial state at t = 0
        self._hist_k0 = 0                      # grid step of the oldest row
        self._hist_lock = threading.Lock()
        self._last_recorded = (0.0, 0.0, 0.0, 0.0)

    # -- inputs ------------------------------------------------------------------------

    def _add_event(self, t_s: float, kind: str, value) -> None:
        # In time order (inputs given out of order, e.g. a scripted height change
        # before an arming, take effect at their own times); equal times keep the
        # order they were given in.
        bisect.insort_right(self._events, (float(t_s), kind, value), key=lambda e: e[0])

    def set_target_velocity(self, t_s: float, vx_m_s: float, vy_m_s: float) -> None:
        """From grid time ``t_s`` on, follow the target velocity ``(vx, vy)``, m/s."""
        self._add_event(t_s, "target", (float(vx_m_s), float(vy_m_s)))

    def set_flying(self, t_s: float, flying: bool) -> None:
        """From ``t_s`` on, fly (armed) or sit on the ground (disarmed)."""
        self._add_event(t_s, "flying", bool(flying))

    def set_target_altitude(self, t_s: float, altitude_m: float) -> None:
        """From ``t_s`` on, climb or descend to ``altitude_m`` above the start (0: land), m.

        The first call switches the vertical loop on (until then the height is held).
        """
        altitude_m = float(altitude_m)
        if not math.isfinite(altitude_m):
            raise ValueError(f"target altitude {altitude_m!r} is not finite")
        self._add_event(t_s, "altitude", max(altitude_m, 0.0))

    # -- queries -----------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Grid time of the current state, s."""
        return self._k_step * self._dt

    @property
    def state(self) -> DynamicsState:
        """The current state."""
        t = self.t_s
        pos, vel = self.position_m, self.velocity_m_s
        wind = (self._turb[0] + _gusts_at(self._gusts, t), self._turb[1])
        return DynamicsState(t, (float(pos[0]), float(pos[1])), (float(vel[0]), float(vel[1])), wind,
                             self._target, tuple(self._shaped), tuple(self._accel), self._factor,
                             self._flying, float(-pos[2]), float(-vel[2]), self._alt_target,
                             self._vertical_accel, self._airborne)

    def wall_x_m(self, t_s):
        """Wall position along x at ``t_s`` (None without a wall), m."""
        if self._wall_t is None:
            return None
        return np.interp(t_s, self._wall_t, self._wall_x)

    def sample(self, t_s):
        """Position, velocity and duty factor at times ``t_s`` from the history.

        Linear interpolation between grid states; before the history the oldest entry
        holds; after the newest the position is extrapolated with its velocity (for at
        most 0.1 s) and the duty factor holds. Safe to call from any thread.

        Parameters
        ----------
        t_s : float or ndarray, shape (n,)

        Returns
        -------
        x_m, vx_m_s, duty_factor : ndarray, shape of ``t_s``
        """
        t = np.asarray(t_s, dtype=float)
        if t.size == 0:
            return t.copy(), t.copy(), t.copy()
        h, newest = self._history_rows(t)
        ht, hx, hv, hf = h[:, 0], h[:, 1], h[:, 2], h[:, 3]
        x = np.interp(t, ht, hx)
        v = np.interp(t, ht, hv)
        f = np.interp(t, ht, hf)
        ahead = np.clip(t - newest[0], 0.0, _EXTRAPOLATE_MAX_S)
        x = x + newest[2] * ahead
        return x, v, f

    def sample_altitude(self, t_s):
        """Altitude and climb rate at times ``t_s`` from the history (as :meth:`sample`:
        interpolated, extrapolated with the climb rate for at most 0.1 s, never below
        the ground). Safe to call from any thread.

        Returns
        -------
        altitude_m, climb_rate_m_s : ndarray, shape of ``t_s``
        """
        t = np.asarray(t_s, dtype=float)
        if t.size == 0:
            return t.copy(), t.copy()
        h, newest = self._history_rows(t)
        alt = np.interp(t, h[:, 0], h[:, 4])
        climb = np.interp(t, h[:, 0], h[:, 5])
        ahead = np.clip(t - newest[0], 0.0, _EXTRAPOLATE_MAX_S)
        return np.maximum(alt + newest[5] * ahead, 0.0), climb

    def _history_rows(self, t: np.ndarray):
        # Row j of the history is grid step k0 + j: copy only the rows around the times asked.
        k_lo = int(math.floor(float(np.min(t)) / self._dt)) - 1
        k_hi = int(math.ceil(float(np.max(t)) / self._dt)) + 1
        with self._hist_lock:
            lo = min(max(k_lo - self._hist_k0, 0), self._hist_n - 1)
            hi = min(max(k_hi - self._hist_k0, lo), self._hist_n - 1)
            idx = (self._hist_start + np.arange(lo, hi + 1)) % self._hist.shape[0]
            h = self._hist[idx]
            newest = self._hist[(self._hist_start + self._hist_n - 1) % self._hist.shape[0]].copy()
        return h, newest

    # -- stepping ----------------------------------------------------------------------

    def _record(self, rows: list) -> None:
        with self._hist_lock:
            cap = self._hist.shape[0]
            for row in rows:
                if self._hist_n < cap:
                    self._hist[(self._hist_start + self._hist_n) % cap] = row
                    self._hist_n += 1
                else:
                    self._hist[self._hist_start] = row
                    self._hist_start = (self._hist_start + 1) % cap
                    self._hist_k0 += 1

    def _replace_last(self, row) -> None:
        with self._hist_lock:
            cap = self._hist.shape[0]
            self._hist[(self._hist_start + self._hist_n - 1) % cap] = row

    def _normal_pair(self) -> tuple[float, float]:
        if self._normal_i >= self._normals.shape[0]:
            self._normals = self._rng.standard_normal((_NORMALS_BLOCK, 2))
            self._normal_i = 0
        n = self._normals[self._normal_i]
        self._normal_i += 1
        return float(n[0]), float(n[1])

    def step(self, t_s: float) -> DynamicsState:
        """Advance to the last grid time not after ``t_s`` (never backwards).

        Returns
        -------
        DynamicsState
            The state at that grid time.
        """
        p = self.params
        dt, k, kp, ki, a_max = self._dt, self._k, self._kp, p.velocity_i_1_s2, p.accel_max_m_s2
        x, y = float(self.position_m[0]), float(self.position_m[1])
        vx, vy = float(self.velocity_m_s[0]), float(self.velocity_m_s[1])
        alt, vup = -float(self.position_m[2]), -float(self.velocity_m_s[2])
        if (x, vx, alt, vup) != self._last_recorded:       # placed from outside since the last step
            self._replace_last((self.t_s, x, vx, self._factor, alt, vup))
        n_target = int(math.floor(t_s / dt + 1e-9))
        rows = []
        sx, sy = self._shaped
        ix, iy = self._integ
        ax, ay = self._accel
        bx, by = self._applied
        kpos = p.position_p_1_s
        lag = min(dt / p.response_lag_s, 1.0) if p.response_lag_s > 0.0 else 1.0
        factor = self._factor
        az = self._vertical_accel
        airborne = self._airborne
        turbulent = p.turbulence_m_s > 0.0
        vmax_z, kp_z, tau_z, amax_z = (p.climb_rate_max_m_s, p.altitude_p_1_s, p.climb_tau_s,
                                       p.vertical_accel_max_m_s2)
        while self._k_step < n_target:
            t0 = self._k_step * dt
            while self._events and self._events[0][0] <= t0 + 1e-9:
                _, kind, value = self._events.pop(0)
                if kind == "target":
                    self._target = value
                elif kind == "altitude":
                    self._alt_target = value
                else:
                    self._flying = value
            wx = self._turb[0] + (_gusts_at(self._gusts, t0) if self._gusts else 0.0)
            wy = self._turb[1]
            # Vertical: the altitude loop while flying with a target, a fall while not flying.
            az = 0.0
            if self._flying and self._alt_target is not None:
                aim = self._alt_target if self._alt_target > 0.0 else -LANDING_AIM_M
                demand = min(max(kp_z * (aim - alt), -vmax_z), vmax_z)
                if alt <= 0.0 and demand <= 0.0:
                    airborne = False                 # on the ground (spinning up, or landed)
                    vup = 0.0
                else:
                    airborne = True
                    a_up = min(max((demand - vup) / tau_z, -amax_z), amax_z)
                    az = a_up + k * vup              # the drag fed forward
                    vup += a_up * dt
                    alt += vup * dt
                    if alt <= 0.0:                   # touchdown
                        self.last_touchdown_m_s = -vup
                        self.touchdowns += 1
                        alt, vup, airborne = 0.0, 0.0, False
            elif self._flying:
                airborne = True                      # height held (no vertical loop)
                vup = 0.0
            else:
                airborne = False
                if alt > 0.0 or vup > 0.0:           # disarmed in the air: it falls
                    vup += (-GRAVITY_M_S2 - k * vup) * dt
                    alt += vup * dt
                    if alt <= 0.0:
                        self.last_touchdown_m_s = -vup
                        self.touchdowns += 1
                        alt, vup = 0.0, 0.0
                else:
                    alt, vup = max(alt, 0.0), 0.0
            if airborne:
                # Target shaping: the shaped velocity moves toward the target at <= a_max.
                dx, dy = self._target[0] - sx, self._target[1] - sy
                dv = math.hypot(dx, dy)
                if dv > a_max * dt:
                    dx, dy = dx * a_max * dt / dv, dy * a_max * dt / dv
                sx, sy = sx + dx, sy + dy
                if kpos > 0.0:
                    if self._pos_target is None:
                        self._pos_target = [x, y]
                    self._pos_target[0] += sx * dt
                    self._pos_target[1] += sy * dt
                    ex = sx + kpos * (self._pos_target[0] - x) - vx
                    ey = sy + kpos * (self._pos_target[1] - y) - vy
                else:
                    ex, ey = sx - vx, sy - vy
                ux, uy = kp * ex + ix + k * vx, kp * ey + iy + k * vy
                u = math.hypot(ux, uy)
                if u > a_max:
                    ax, ay = ux * a_max / u, uy * a_max / u
                else:
                    ax, ay = ux, uy
                    ix, iy = ix + ki * ex * dt, iy + ki * ey * dt     # no wind-up while saturated
                bx, by = bx + (ax - bx) * lag, by + (ay - by) * lag
                vx += (bx - k * (vx - wx)) * dt
                vy += (by - k * (vy - wy)) * dt
                x += vx * dt
                y += vy * dt
                factor = float(duty_factor(math.hypot(bx, by), p.rpm_exponent, vertical_accel_m_s2=az))
            else:
                vx = vy = sx = sy = ix = iy = ax = ay = bx = by = 0.0
                self._pos_target = None
                factor = 1.0
            if turbulent:
                nx, ny = self._normal_pair()
                self._turb[0] = self._turb[0] * self._rho + self._turb_gain * nx
                self._turb[1] = self._turb[1] * self._rho + self._turb_gain * ny
            self._k_step += 1
            t1 = self._k_step * dt
            if self._wall_x is not None:
                wall = float(np.interp(t1, self._wall_t, self._wall_x))
                gap = wall - x
                if gap < self.min_wall_gap_m:
                    if not self._in_contact:
                        self.collisions += 1
                        self._in_contact = True
                    x = wall - self.min_wall_gap_m
                    wall_v = float(np.interp(t1 + dt, self._wall_t, self._wall_x) - wall) / dt
                    vx = min(vx, wall_v)
                    gap = self.min_wall_gap_m
                elif gap > self.min_wall_gap_m + 0.005:
                    self._in_contact = False
                self.min_wall_distance_m = min(self.min_wall_distance_m, gap)
            rows.append((t1, x, vx, factor, alt, vup))
        self._shaped = [sx, sy]
        self._integ = [ix, iy]
        self._accel = [ax, ay]
        self._applied = [bx, by]
        self._factor = factor
        self._vertical_accel = az
        self._airborne = airborne
        self.position_m[0], self.position_m[1], self.position_m[2] = x, y, 0.0 - alt
        self.velocity_m_s[0], self.velocity_m_s[1], self.velocity_m_s[2] = vx, vy, 0.0 - vup
        self._last_recorded = (x, vx, alt, vup)
        if rows:
            self._record(rows)
        return self.state
