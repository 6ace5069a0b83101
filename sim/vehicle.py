"""The simulated copter's state (:mod:`sim.autopilot`): :class:`Vehicle`.

Arming, flight mode, motor duty (the hover ramp and its wander, motor tests), motion
(:class:`sim.dynamics.MultirotorDynamics`: GUIDED velocity targets and their timeout,
simple avoidance, take-off, the scripted heights, landing), and the wall and floor
distances the audio is rendered with, all as functions of simulated time. It speaks no
MAVLink: :mod:`sim.commands` and :mod:`sim.telemetry` do, with this state.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from mavlink_bridge import messages as mm
from sim.autopilot_config import ARDUCOPTER_VELOCITY_LOOP, AutopilotConfig
from sim.dynamics import DynamicsParams, Gust, MultirotorDynamics, simple_avoidance

#: The simulated autopilot's one logger (its lines read ``sim.autopilot``, whichever
#: module of it speaks).
log = logging.getLogger("sim.autopilot")

#: Motors of the simulated quadrotor.
N_MOTORS = 4
#: ArduCopter GUID_TIMEOUT: a velocity target older than this is replaced by zero, s.
GUIDED_TIMEOUT_S = 3.0
#: Ramp of a motor test's duty from 0 to its throttle, s.
MOTOR_TEST_SPIN_UP_S = 0.3
#: Closest the vehicle gets to the wall: nearer is a collision (logged, clamped), m.
COLLISION_DISTANCE_M = 0.02
#: Floors farther below the microphone than this are not rendered (their reflection
#: is ~-50 dB), m.
FLOOR_MAX_M = 19.0


@dataclass(frozen=True)
class _Segment:
    """What drives the motors from ``start_s`` on (until the next segment)."""

    start_s: float
    kind: str                          # "off", "armed", "test"
    tests: tuple = ()                  # ((start_s, end_s, motor_indices, duty), ...)


class Vehicle:
    """Throttle, motion and wall of the simulated copter.

    The motor duty is a function of time over a short history of segments (off, armed
    since t, motor test schedule) and of the dynamics' duty factor history, so the
    audio thread can render any instant, even slightly in the past, with exactly the
    state of that instant. The motion is :class:`sim.dynamics.MultirotorDynamics`
    (velocity controller, drag, wind), stepped by :meth:`update`.
    """

    def __init__(self, config: AutopilotConfig, rpm_max: float, rpm_exponent: float, spread: float):
        self.config = config
        self._lock = threading.Lock()
        self._segments: list[_Segment] = [_Segment(0.0, "off")]
        self.armed = False
        self.mode = mm.COPTER_MODE_STABILIZE
        self.rpm_max = rpm_max
        self.rpm_exponent = rpm_exponent
        self.rotor_factor = 1.0 + spread * np.linspace(-1.0, 1.0, N_MOTORS)
        rng = np.random.default_rng(config.seed + 7)
        # Slow throttle wander: a few random sines of 0.2-3 Hz with unit total variance.
        self._noise_f_hz = rng.uniform(0.2, 3.0, 6)
        self._noise_phase = rng.uniform(0, 2 * np.pi, 6)
        self._noise_amp = np.full(6, math.sqrt(2.0 / 6.0))
        # Motion along the local NED axes (the sensor axis is x: yaw stays 0).
        wall = config.wall_profile if config.wall_profile is not None else \
            ((0.0, config.wall_m),) if config.wall_m is not None else None
        params = DynamicsParams(mass_kg=config.mass_kg, drag_n_per_m_s=config.drag_n_per_m_s,
                                accel_max_m_s2=config.accel_max_m_s2, turbulence_m_s=config.turbulence_m_s,
                                **ARDUCOPTER_VELOCITY_LOOP,
                                gusts=tuple(Gust(*g) for g in config.gusts), rpm_exponent=rpm_exponent)
        self.dynamics = MultirotorDynamics(params, seed=config.seed + 11, wall_profile=wall,
                                           min_wall_gap_m=COLLISION_DISTANCE_M)
        # The world's script of target altitudes (the pilot's or a mission's; the
        # dynamics applies each at its time, after any take-off scheduled before it).
        for t_s, altitude_m in config.heights:
            self.dynamics.set_target_altitude(t_s, altitude_m)
        self._been_airborne = False        # since the latest arming
        self._touchdowns_logged = 0
        self.touchdowns: list[dict] = []
        self.max_altitude_m = 0.0
        self.target_velocity_m_s = np.zeros(3)
        self.target_time_s: float | None = None
        self._flown = (0.0, 0.0)          # the velocity the dynamics was last told to fly
        self._guided_timeout_logged = False
        self._collisions_logged = 0
        self.avoidance_active = False
        self.avoidance = {"margin_m": config.avoid_margin_m, "activations": 0, "backups": 0,
                          "activation_times_s": []}
        self._backing_up = False

    @property
    def position_m(self) -> np.ndarray:
        """Local NED position (x toward the wall), shape (3,), m (the dynamics' live state)."""
        return self.dynamics.position_m

    @property
    def velocity_m_s(self) -> np.ndarray:
        """Local NED velocity, shape (3,), m/s (the dynamics' live state)."""
        return self.dynamics.velocity_m_s

    # -- motors ------------------------------------------------------------------------

    def _push(self, segment: _Segment) -> None:
        with self._lock:
            self._segments.append(segment)
            del self._segments[:-64]

    def arm(self, t_s: float) -> None:
        self.armed = True
        self._been_airborne = False
        self.dynamics.set_flying(t_s, True)
        # On the ground while the motors spin up, then the take-off (ArduCopter waits
        # for the spool-up too).
        self.dynamics.set_target_altitude(t_s, 0.0)
        if self.config.takeoff_m > 0.0:
            self.dynamics.set_target_altitude(t_s + self.config.spin_up_s, self.config.takeoff_m)
        self._push(_Segment(t_s, "armed"))

    def disarm(self, t_s: float) -> None:
        self.armed = False
        self.target_velocity_m_s[:] = 0.0
        self.dynamics.set_flying(t_s, False)
        self._push(_Segment(t_s, "off"))

    def start_motor_test(self, t_s: float, tests: tuple) -> None:
        self._push(_Segment(t_s, "test", tests))

    def motor_test_running(self, t_s: float) -> bool:
        with self._lock:
            seg = self._segments[-1]
        return seg.kind == "test" and any(t_s < end for _, end, _, _ in seg.tests)

    def motor_duty(self, t_s) -> np.ndarray:
        """Duty of each motor at times ``t_s``, shape (n, 4) (or (4,) for a scalar).

        Armed: the hover ramp plus the wander, times the dynamics' duty factor (the
        extra thrust of accelerating and of fighting the wind).
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        with self._lock:
            segments = list(self._segments)
        out = np.zeros((t.size, N_MOTORS))
        starts = np.array([s.start_s for s in segments])
        index = np.searchsorted(starts, t, side="right") - 1
        cfg = self.config
        for k in np.unique(index):
            if k < 0:
                continue
            seg = segments[k]
            sel = index == k
            ts = t[sel]
            if seg.kind == "armed":
                ramp = np.clip((ts - seg.start_s) / cfg.spin_up_s, 0.0, 1.0) if cfg.spin_up_s > 0 \
                    else np.ones(ts.size)
                _, _, factor = self.dynamics.sample(ts)
                d = ramp * (cfg.hover_throttle + cfg.throttle_noise * self._noise(ts)) * factor
                out[sel] = np.clip(d, 0.0, 1.0)[:, None]
            elif seg.kind == "test":
                block = np.zeros((ts.size, N_MOTORS))
                for start, end, motors, duty in seg.tests:
                    active = (ts >= start) & (ts < end)
                    if not np.any(active):
                        continue
                    ramp = np.clip((ts[active] - start) / MOTOR_TEST_SPIN_UP_S, 0.0, 1.0)
                    for m in motors:
                        block[active, m] = duty * ramp
                out[sel] = block
        return out[0] if np.ndim(t_s) == 0 else out

    def duty(self, t_s) -> np.ndarray:
        """Collective duty (mean of the motors) at times ``t_s``."""
        d = self.motor_duty(t_s)
        return d.mean(axis=-1)

    def _noise(self, t: np.ndarray) -> np.ndarray:
        phase = 2 * np.pi * self._noise_f_hz[None, :] * t[:, None] + self._noise_phase[None, :]
        return np.sin(phase) @ self._noise_amp

    # -- motion ------------------------------------------------------------------------

    def set_velocity_target(self, t_s: float, velocity_m_s) -> None:
        self.target_velocity_m_s = np.asarray(velocity_m_s, dtype=float)
        self.target_time_s = t_s
        self._guided_timeout_logged = False

    def update(self, t_s: float, obstacle_m: float | None = None) -> None:
        """Advance the motion to ``t_s``.

        Parameters
        ----------
        t_s : float
            Simulated time, s.
        obstacle_m : float, optional
            Latest in-range reading of a healthy forward proximity sensor, m (simple
            avoidance with ``avoid_margin_m``).
        """
        if self.target_time_s is not None and t_s - self.target_time_s > GUIDED_TIMEOUT_S:
            if not self._guided_timeout_logged and np.any(self.target_velocity_m_s):
                log.info("GUIDED: no velocity target for %.0f s: stopping", GUIDED_TIMEOUT_S)
            self._guided_timeout_logged = True
            self.target_velocity_m_s = np.zeros(3)
        if not self.armed or self.mode != mm.COPTER_MODE_GUIDED:
            self.target_velocity_m_s = np.zeros(3)
        vx, vy = float(self.target_velocity_m_s[0]), float(self.target_velocity_m_s[1])
        margin = self.config.avoid_margin_m
        active = backing_up = False
        if margin is not None and self.armed and obstacle_m is not None:
            vx, active = simple_avoidance(vx, obstacle_m, margin, self.config.accel_max_m_s2)
            backing_up = active and obstacle_m < margin
        if active and not self.avoidance_active:
            self.avoidance["activations"] += 1
            if len(self.avoidance["activation_times_s"]) < 100:
                self.avoidance["activation_times_s"].append(round(t_s, 3))
            log.info("avoidance: %s (obstacle at %.2f m, margin %.2f m)",
                     "backing away" if backing_up else "limiting the speed toward the obstacle",
                     obstacle_m, margin)
        if backing_up and not self._backing_up:
            self.avoidance["backups"] += 1
        self.avoidance_active, self._backing_up = active, backing_up
        if (vx, vy) != self._flown:
            self.dynamics.set_target_velocity(t_s, vx, vy)
            self._flown = (vx, vy)
        state = self.dynamics.step(t_s)
        self.max_altitude_m = max(self.max_altitude_m, state.altitude_m)
        if state.airborne and state.altitude_m > 0.0:
            self._been_airborne = True
        if self.dynamics.touchdowns > self._touchdowns_logged:
            self._touchdowns_logged = self.dynamics.touchdowns
            speed = self.dynamics.last_touchdown_m_s
            self.touchdowns.append({"t_s": round(t_s, 3), "speed_m_s": round(speed, 3),
                                    "armed": self.armed})
            if self.armed:
                log.info("landed at t = %.2f s (%.2f m/s)", t_s, speed)
            else:
                log.warning("disarmed in the air: the vehicle fell and hit the ground at %.1f m/s "
                            "(t = %.2f s)", speed, t_s)
        if self.armed and self._been_airborne and not state.airborne and state.target_altitude_m == 0.0:
            log.info("landed: disarming (as ArduCopter's LAND mode does)")
            self.disarm(t_s)
        if self.dynamics.collisions > self._collisions_logged:
            self._collisions_logged = self.dynamics.collisions
            log.warning("the vehicle hit the wall at t = %.2f s (held %.0f mm from it)", t_s,
                        1000 * COLLISION_DISTANCE_M)

    def altitude_m(self, t_s) -> np.ndarray:
        """Altitude above the ground where it armed at times ``t_s`` (the dynamics'
        history, interpolated), m."""
        alt, _ = self.dynamics.sample_altitude(np.asarray(t_s, dtype=float))
        return alt

    def floor_height_m(self, t_s) -> np.ndarray:
        """Height of the microphone above the floor at times ``t_s`` (inf beyond
        :data:`FLOOR_MAX_M`), m."""
        h = self.config.mic_ground_height_m + self.altitude_m(t_s)
        return np.where(h > FLOOR_MAX_M, np.inf, h)

    def wall_position_m(self, t_s) -> np.ndarray | None:
        cfg = self.config
        if cfg.wall_profile is not None:
            times = [p[0] for p in cfg.wall_profile]
            dists = [p[1] for p in cfg.wall_profile]
            return np.interp(t_s, times, dists)
        if cfg.wall_m is not None:
            return np.full(np.shape(t_s), cfg.wall_m)
        return None

    def wall_distance_m(self, t_s) -> np.ndarray:
        """Microphone-to-wall distance at times ``t_s`` (inf for no wall), m.

        The vehicle's x comes from the dynamics' history (interpolated; a few ms past
        its newest state it is extrapolated with the velocity).
        """
        t = np.asarray(t_s, dtype=float)
        wall = self.wall_position_m(t)
        if wall is None:
            return np.full(t.shape, np.inf)
        x, _, _ = self.dynamics.sample(t)
        d = np.maximum(wall - x, COLLISION_DISTANCE_M)
        return np.where(d > 19.0, np.inf, d)


__all__ = ["Vehicle", "N_MOTORS", "GUIDED_TIMEOUT_S", "MOTOR_TEST_SPIN_UP_S", "COLLISION_DISTANCE_M",
           "FLOOR_MAX_M"]
