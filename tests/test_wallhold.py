"""Wall-hold controller on its own: limits, safety, loss handling, closed-loop figures.

The closed-loop tests fly a tiny vehicle model: the autopilot's velocity response along
the sensor axis is first order (``tau_s`` 0.5 s) with a 2.5 m/s² acceleration limit, a
disturbance velocity is added on top of it (wind the autopilot does not correct), the
distance estimate arrives at 43 Hz, 50 ms late, with 1 mm Gaussian noise and a rate with
2 cm/s noise, and the controller runs at 20 Hz.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy.signal import lfilter

from companion.errors import ConfigError
from companion.control import wallhold as wh
from companion.control.wallhold import (EVENT_MAX_CHARS, Command, HoldState, Measurement,
                                        WallHoldConfig, WallHoldController, axis_vector,
                                        body_from_ned, velocity_along, WALLHOLD_KEYS)

#: Gains for this file's idealized vehicle, whose disturbances add straight to its
#: velocity (no autopilot loop rejects them): it needs a stiffer, faster controller
#: than the product defaults, which are tuned in closed loop against the simulated
#: ArduCopter (``companion sim --scenario bench``, docs/simulator.md). The shipped defaults are
#: checked against that ArduCopter's own dynamics at the end of this file. The
#: disturbance rejection is off here: this vehicle has no velocity loop for it to model
#: (its own tests below use a vehicle that has one).
TUNED = WallHoldConfig(kp_1_s=9.0, ki_1_s2=0.5, kd=2.7, max_speed_m_s=1.0, max_accel_m_s2=8.0,
                       deadband_m=0.002, integral_limit_m_s=0.2, kdist=0.0)
PERIOD_S = 1.0 / TUNED.rate_hz
LATENCY_S = 0.05
ESTIMATE_HZ = 43.0
DISTANCE_NOISE_M = 0.001
RATE_NOISE_M_S = 0.02
SIM_DT_S = 0.001
TOL_M_S = 1e-9


# ------------------------------------------------------------------ the vehicle model
@dataclass
class FirstOrderVehicle:
    """Velocity toward the wall follows the setpoint first-order, acceleration-limited.

    ``None`` (no setpoint) is taken as zero (the autopilot's guided timeout stops it).
    """

    distance_m: float
    tau_s: float = 0.5
    accel_limit_m_s2: float = 2.5
    own_m_s: float = 0.0          # the velocity the autopilot produces

    def step(self, setpoint_m_s: float | None, dt_s: float, disturbance_m_s: float = 0.0,
             wall_m_s: float = 0.0) -> None:
        target = 0.0 if setpoint_m_s is None else setpoint_m_s
        accel = np.clip((target - self.own_m_s) / self.tau_s,
                        -self.accel_limit_m_s2, self.accel_limit_m_s2)
        self.own_m_s += accel * dt_s
        self.distance_m += (wall_m_s - self.own_m_s - disturbance_m_s) * dt_s


@dataclass
class Flight:
    t_s: np.ndarray               # (n,) simulation times, s
    distance_m: np.ndarray        # (n,) true distance, m
    commands: list[Command]       # one per controller update

    def after(self, t_s: float) -> np.ndarray:
        return self.distance_m[self.t_s >= t_s]


def _zero(t_s: float) -> float:
    return 0.0


def fly(config: WallHoldConfig, *, start_m: float, seconds: float, seed: int,
        set_distance: tuple[tuple[float, float], ...] = (), disturbance=_zero,
        wall=_zero, override=lambda t_s: None, tau_s: float = 0.5,
        velocity_delay_s: float = 0.0, dropout=(math.inf, math.inf),
        odometry: bool = False, odometry_bias=_zero) -> Flight:
    """Closed loop: engaged at t = 0 (BRAKING until the first estimate).

    ``disturbance(t)`` and ``wall(t)`` are velocities (m/s, toward the wall / the wall
    moving away); ``override(t)`` is the velocity the autopilot flies instead of the
    setpoint (avoidance), or None. No estimate arrives within ``dropout`` (t0, t1);
    ``odometry``: the controller is also given the vehicle's position along the axis
    (its true displacement, as an EKF's local position, with 1 mm noise).
    ``odometry_bias(t)`` (m/s) is added to the velocity the controller is given, and
    the autopilot flies on that biased velocity (PX4 on its EKF velocity): the vehicle
    truly moves at what it believes less the bias; the position stays true (GPS-held).
    """
    rng = np.random.default_rng(seed)
    vehicle = FirstOrderVehicle(start_m, tau_s=tau_s)
    controller = WallHoldController(config)
    controller.engage(0.0)
    n = int(round(seconds / SIM_DT_S))
    t = np.arange(n) * SIM_DT_S
    distance = np.empty(n)
    rate = np.empty(n)
    velocity = np.empty(n)
    lag = int(round(LATENCY_S / SIM_DT_S))
    velocity_lag = int(round(velocity_delay_s / SIM_DT_S))
    changes = sorted(set_distance)
    next_estimate_s, next_update_s = LATENCY_S, 0.0
    measurement, setpoint, commands = None, None, []
    moved_m = 0.0                 # the vehicle's true displacement toward the wall
    for k in range(n):
        g, w, bias = disturbance(t[k]), wall(t[k]), odometry_bias(t[k])
        distance[k] = vehicle.distance_m
        velocity[k] = vehicle.own_m_s + g - bias
        rate[k] = w - velocity[k]
        if k:
            moved_m += velocity[k - 1] * SIM_DT_S
        if t[k] >= next_estimate_s - 1e-9:
            next_estimate_s += 1.0 / ESTIMATE_HZ
            j = k - lag
            if not dropout[0] <= t[k] < dropout[1]:
                measurement = Measurement(t[j], distance[j] + rng.normal(0.0, DISTANCE_NOISE_M),
                                          rate[j] + rng.normal(0.0, RATE_NOISE_M_S))
        if t[k] >= next_update_s - 1e-9:
            next_update_s += 1.0 / config.rate_hz
            while changes and changes[0][0] <= t[k]:
                controller.set_distance(changes.pop(0)[1])
            position = moved_m + rng.normal(0.0, 0.001) if odometry else None
            command = controller.update(t[k], measurement,
                                        velocity[max(k - velocity_lag, 0)] + bias,
                                        None, position)
            commands.append(command)
            setpoint = command.velocity_m_s
        flown = override(t[k])
        vehicle.step(setpoint if flown is None else flown, SIM_DT_S, g - bias, w)
    return Flight(t, distance, commands)


def ou_velocity(seed: int, std_m_s: float, tau_s: float, seconds: float):
    """A random (Ornstein-Uhlenbeck) velocity disturbance, as a function of time."""
    a = math.exp(-SIM_DT_S / tau_s)
    white = np.random.default_rng(seed).normal(0.0, std_m_s * math.sqrt(1 - a * a),
                                              int(seconds / SIM_DT_S) + 2)
    samples = lfilter([1.0], [1.0, -a], white)
    return lambda t_s: samples[int(t_s / SIM_DT_S)]


# ------------------------------------------------------------------ open-loop driving
def holding(config=TUNED, *, distance_m=None, velocity_m_s=0.0, t_s=0.0):
    """A controller HOLDING at ``t_s`` with a fresh estimate at ``distance_m``."""
    ctl = WallHoldController(config)
    d = config.distance_m if distance_m is None else distance_m
    ctl.update(t_s, Measurement(t_s, d, 0.0), velocity_m_s)
    assert ctl.engage(t_s) == (f"wall-hold on: {config.distance_m:.2f} m",)
    assert ctl.state is HoldState.HOLDING
    return ctl


def drive(ctl, t0_s, seconds, wall_m, *, wall_rate_m_s=0.0, velocity=0.0, fault=None,
          period_s=PERIOD_S):
    """Updates every ``period_s`` with a fresh estimate of a consistent little world.

    ``wall_m`` (m, or a function of t) is where the wall is, measured from where the
    vehicle was at ``t0_s``; the vehicle flies ``velocity`` (m/s; "follow": the commands,
    first order with a 0.5 s time constant; or a function of the previous command) and
    the estimate is its distance now (no latency) with rate ``wall_rate_m_s - velocity``.
    """
    out, previous, moved_m, last_v = [], 0.0, 0.0, None
    follow = -math.expm1(-period_s / 0.5)
    for i in range(1, int(round(seconds / period_s)) + 1):
        t = t0_s + i * period_s
        if velocity == "follow":
            v = (last_v or 0.0) + follow * (previous - (last_v or 0.0))
        elif callable(velocity):
            v = velocity(previous)
        else:
            v = velocity
        v_m_s = 0.0 if v is None else v
        moved_m += 0.5 * ((v_m_s if last_v is None else last_v) + v_m_s) * period_s
        last_v = v_m_s
        d = (wall_m(t) if callable(wall_m) else wall_m) - moved_m
        cmd = ctl.update(t, Measurement(t, d, wall_rate_m_s - v_m_s), v, fault)
        previous = cmd.velocity_m_s if cmd.velocity_m_s is not None else 0.0
        out.append(cmd)
    return out


def all_events(commands) -> list[str]:
    return [e for c in commands for e in c.events]


# ------------------------------------------------------------------ limits
@pytest.mark.parametrize("offset_m, sign", [(0.8, 1.0), (-0.25, -1.0)])
def test_speed_is_limited_and_the_sign_is_toward_the_wall_when_too_far(offset_m, sign):
    # The vehicle does not move (so the error stays): the command saturates.
    d = TUNED.distance_m + offset_m
    cmds = drive(holding(distance_m=d), 0.0, 3.0, d)
    v = np.array([c.velocity_m_s for c in cmds])
    assert np.all(np.abs(v) <= TUNED.max_speed_m_s + TOL_M_S)
    assert v[-1] == pytest.approx(sign * TUNED.max_speed_m_s, abs=TOL_M_S)
    assert cmds[-1].saturated


@pytest.mark.parametrize("period_s", [0.05, 0.1, 0.5])
def test_command_changes_by_at_most_max_accel_per_second(period_s):
    config = replace(TUNED, max_accel_m_s2=1.0)
    d = config.distance_m + 0.5
    cmds = drive(holding(config, distance_m=d), 0.0, 2.0, d, period_s=period_s)
    v = np.array([0.0] + [c.velocity_m_s for c in cmds])
    # A late update (> 0.2 s) may not jump as if the vehicle had been controlled meanwhile.
    step_m_s = config.max_accel_m_s2 * min(period_s, 0.2)
    assert np.max(np.abs(np.diff(v))) <= step_m_s + TOL_M_S
    assert np.max(np.abs(np.diff(v))) == pytest.approx(step_m_s, abs=TOL_M_S)


def test_slowing_down_may_be_faster_than_speeding_up():
    from companion.control.wallhold import BRAKE_ACCEL_FACTOR
    config = replace(TUNED, max_accel_m_s2=1.0, max_speed_m_s=0.3)
    d = config.distance_m + 0.5
    ctl = holding(config, distance_m=d)
    cmds = drive(ctl, 0.0, 1.0, d)
    assert cmds[-1].velocity_m_s == pytest.approx(0.3, abs=TOL_M_S)     # at full speed
    # Now at the set distance: the command falls to ~0 up to 3x faster than it rose.
    slow = drive(ctl, 1.0, 0.5, config.distance_m)
    v = np.array([cmds[-1].velocity_m_s] + [c.velocity_m_s for c in slow])
    drops = -np.diff(v)
    assert np.max(drops) <= BRAKE_ACCEL_FACTOR * 1.0 * PERIOD_S + TOL_M_S
    assert np.max(drops) > 1.5 * 1.0 * PERIOD_S


@pytest.mark.parametrize("fraction", [-0.9, -0.3, 0.0, 0.5, 0.95])
def test_no_command_inside_the_deadband(fraction):
    d = TUNED.distance_m + fraction * TUNED.deadband_m
    for cmd in drive(holding(distance_m=d), 0.0, 2.0, d):
        assert cmd.velocity_m_s == 0.0
        assert cmd.p_m_s == 0.0 and cmd.i_m_s == 0.0
        assert cmd.error_m == pytest.approx(fraction * TUNED.deadband_m, abs=1e-12)


@pytest.mark.parametrize("outside_m", [0.001, 0.01])
def test_deadband_is_continuous_and_signed(outside_m):
    for sign in (1.0, -1.0):
        d = TUNED.distance_m + sign * (TUNED.deadband_m + outside_m)
        cmd = drive(holding(distance_m=d), 0.0, PERIOD_S, d)[0]
        assert cmd.p_m_s == pytest.approx(sign * TUNED.kp_1_s * outside_m, rel=1e-9)
        assert math.copysign(1.0, cmd.velocity_m_s) == sign


# ------------------------------------------------------------------ anti-windup
def test_no_integration_while_saturated_toward_the_error():
    # A still vehicle 6 mm outside the deadband: P alone is 0.054 m/s, small enough to
    # integrate, and within the "follows" tolerance of a vehicle at rest.
    d = TUNED.distance_m + TUNED.deadband_m + 0.006
    slow = replace(TUNED, max_speed_m_s=0.03)
    cmds = drive(holding(slow, distance_m=d), 0.0, 5.0, d)
    assert all(c.saturated for c in cmds)
    assert max(abs(c.i_m_s) for c in cmds) == 0.0
    # The same error without saturation does integrate (so the check above can fail).
    cmds = drive(holding(distance_m=d), 0.0, 5.0, d)
    assert not any(c.saturated for c in cmds[5:])
    assert cmds[-1].i_m_s == pytest.approx(TUNED.ki_1_s2 * 0.006 * 5.0, rel=0.05)


@pytest.mark.parametrize("odometry, ki_1_s2, expected_1_s2", [
    ("position", wh.AUTO, 0.0),           # ArduCopter: its position target integrates
    ("auto", wh.AUTO, 0.0),               # unresolved "auto" is "position" here too
    ("velocity", wh.AUTO, 1.5),           # PX4: its EKF velocity's bias
    ("position", 0.8, 0.8),               # a gain that is set is the gain
    ("velocity", 0.0, 0.0),
])
def test_the_default_integral_is_on_only_where_the_autopilot_flies_the_setpoints_on_its_velocity(
        odometry, ki_1_s2, expected_1_s2):
    assert WallHoldConfig().ki_1_s2 == wh.AUTO
    config = replace(TUNED, ki_1_s2=ki_1_s2, odometry=odometry)
    assert wh.gain(config, "ki_1_s2") == expected_1_s2
    # The controller integrates with it: 6 mm outside the deadband for 5 s.
    d = config.distance_m + config.deadband_m + 0.006
    cmds = drive(holding(config, distance_m=d), 0.0, 5.0, d)
    assert not any(c.saturated for c in cmds[5:])
    assert cmds[-1].i_m_s == pytest.approx(expected_1_s2 * 0.006 * 5.0, rel=0.05, abs=1e-12)


def test_integrator_frozen_while_the_vehicle_does_not_follow():
    config = replace(TUNED, ki_1_s2=2.0)
    d = config.distance_m + 0.012
    ctl = holding(config, distance_m=d)
    # The vehicle stays put (avoidance holds it) 12 mm too far from the wall.
    cmds = drive(ctl, 0.0, 10.0, d, velocity=0.0)
    events = all_events(cmds)
    assert events == ["setpoints not followed: integrator frozen"]
    frozen_at = next(i for i, c in enumerate(cmds) if c.events)
    frozen_i = cmds[frozen_at].i_m_s
    assert 0.0 < frozen_i < config.integral_limit_m_s
    assert all(c.i_m_s == frozen_i for c in cmds[frozen_at:])
    # Following again unfreezes it.
    later = drive(ctl, 10.0, 2.0, d, velocity="follow")
    assert any(c.i_m_s != frozen_i for c in later)
    assert all_events(later) == []


def test_integrator_is_bounded():
    config = replace(TUNED, kp_1_s=2.0, ki_1_s2=20.0, integral_limit_m_s=0.05)
    d = config.distance_m + 0.01
    cmds = drive(holding(config, distance_m=d), 0.0, 5.0, d)
    assert max(c.i_m_s for c in cmds) == pytest.approx(config.integral_limit_m_s)


def test_avoidance_backing_away_does_not_wind_up():
    d_ref_m = 0.4
    config = replace(TUNED, distance_m=d_ref_m)
    overridden = (2.0, 3.0)
    flight = fly(config, start_m=d_ref_m, seconds=8.0, seed=21,
                 override=lambda t: -0.75 if overridden[0] <= t < overridden[1] else None)
    assert all_events(flight.commands).count("setpoints not followed: integrator frozen") == 1
    assert max(abs(c.i_m_s) for c in flight.commands) <= config.integral_limit_m_s
    assert flight.distance_m[flight.t_s < overridden[1]].max() > d_ref_m + 0.3
    overshoot_tol_m = 0.02
    assert flight.after(overridden[1]).min() >= d_ref_m - overshoot_tol_m
    settled_tol_m = 0.01
    assert np.all(np.abs(flight.after(overridden[1] + 3.0) - d_ref_m) < settled_tol_m)


# ------------------------------------------------------- disturbance rejection
def _push(config, seconds, velocity_of, *, t0_s=0.0, position=True):
    """Updates at the set distance (no error, a still wall: only a push can command
    anything) with the vehicle's velocity ``velocity_of(t, previous command)``; its
    position integrates that velocity. Returns the commands."""
    ctl = holding(config)
    out, previous, x = [], 0.0, 0.0
    for i in range(1, int(round(seconds / PERIOD_S)) + 1):
        t = t0_s + i * PERIOD_S
        v = velocity_of(t, previous)
        x += v * PERIOD_S
        cmd = ctl.update(t, Measurement(t, config.distance_m, 0.0), v, None,
                         x if position else None)
        previous = cmd.velocity_m_s
        out.append(cmd)
    return out


def test_a_push_the_setpoints_do_not_explain_is_answered_away_from_the_wall():
    # Zero setpoints, yet the vehicle moves toward the wall at 0.1 m/s (the distance
    # is held fixed here, so only kdist acts): -kdist * (0.1 - the 0.03 m/s deadband),
    # more as the setpoints away from the wall go unheeded.
    config = replace(TUNED, kp_1_s=0.0, ki_1_s2=0.0, kd=0.0, ff=0.0, kdist=1.0)
    cmds = _push(config, 0.5, lambda t, c: 0.1, position=False)
    # Before the setpoints can have acted (the model's dead time) ...
    assert cmds[0].dist_m_s == pytest.approx(-(0.1 - wh.DISTURBANCE_DEADBAND_M_S), abs=1e-6)
    assert cmds[0].velocity_m_s < -0.05
    # ... and harder once they should have moved it away and did not.
    assert cmds[-1].dist_m_s < cmds[0].dist_m_s
    # ... and nothing with kdist = 0.
    cmds = _push(replace(config, kdist=0.0), 0.5, lambda t, c: 0.1, position=False)
    assert all(c.velocity_m_s == 0.0 and c.dist_m_s == 0.0 for c in cmds)


def test_a_push_at_the_wall_is_answered_beyond_the_speed_limit_and_a_push_away_is_not():
    # A vehicle blown at the wall at 0.4 m/s that does not answer: the command backs
    # away beyond max_speed_m_s (by at most the feed-forward's limit, which is
    # max_speed_m_s with odometry "position"), and gets there faster than the normal
    # slew rate would allow. Blown away from the wall it never asks for more than
    # max_speed_m_s toward it.
    config = replace(TUNED, kp_1_s=0.0, ki_1_s2=0.0, kd=0.0, ff=0.0, kdist=2.0,
                     max_speed_m_s=0.3, max_accel_m_s2=1.0, odometry="position")
    cmds = _push(config, 1.0, lambda t, c: 0.4, position=False)
    v = np.array([c.velocity_m_s for c in cmds])
    assert v.min() < -config.max_speed_m_s - 0.1
    assert v.min() >= -2 * config.max_speed_m_s - 1e-9
    normal_step = config.max_accel_m_s2 * PERIOD_S
    assert np.min(np.diff(v)) < -1.5 * normal_step
    cmds = _push(config, 1.0, lambda t, c: -0.4, position=False)
    assert max(c.velocity_m_s for c in cmds) <= config.max_speed_m_s + 1e-9


def test_a_vehicle_that_follows_its_setpoints_is_no_disturbance():
    # The vehicle answers the setpoints as the model does (its delay and lag) while P
    # steps it toward the wall: what it does is explained, the term stays 0.
    config = replace(TUNED, ki_1_s2=0.0, kd=0.0, ff=0.0, kdist=1.0, max_accel_m_s2=1.0)
    ctl = holding(config, distance_m=config.distance_m + 0.1)
    sent, v, moved = [], 0.0, 0.0
    lag = -math.expm1(-PERIOD_S / wh.RESPONSE_TAU_S)
    for i in range(1, 60):
        t = i * PERIOD_S
        old = [c for ts, c in sent if ts <= t - wh.RESPONSE_DELAY_S]
        v += lag * ((old[-1] if old else 0.0) - v)
        moved += v * PERIOD_S
        cmd = ctl.update(t, Measurement(t, config.distance_m + 0.1 - moved, -v), v, None, moved)
        sent.append((t, cmd.velocity_m_s))
        assert cmd.dist_m_s == 0.0
    assert moved > 0.02                        # it did move


def test_a_small_unexplained_velocity_is_inside_the_deadband():
    config = replace(TUNED, kp_1_s=0.0, ki_1_s2=0.0, kd=0.0, ff=0.0, kdist=2.0)
    cmds = _push(config, 1.0, lambda t, c: 0.8 * wh.DISTURBANCE_DEADBAND_M_S, position=False)
    assert all(c.dist_m_s == 0.0 for c in cmds)


def test_the_feed_forward_never_steers_toward_the_wall_while_pushed_at_it():
    # A push toward the wall with a rate that says the wall recedes (a rate lagging
    # the push looks just like that): the feed-forward may not add toward the wall
    # beyond what it was when the push began (here 0: a still wall, a true odometry).
    # (Once the commands explain the velocity the push is over: a velocity that the
    # acoustic rate never shows is then an odometry bias, and followed.)
    config = replace(TUNED, kp_1_s=0.0, ki_1_s2=0.0, kd=0.0, ff=1.0, kdist=1.0)
    ctl = holding(config)
    pushed = []
    for i in range(1, 40):
        t = i * PERIOD_S
        velocity = 0.15 if t > 1.0 else 0.0
        cmd = ctl.update(t, Measurement(t, config.distance_m, 0.0), velocity)
        if t > 1.0 and cmd.dist_m_s < 0.0 and len(pushed) == i - 21:
            pushed.append(cmd)
    assert len(pushed) >= 3 and pushed[0].t_s < 1.0 + 1.5 * PERIOD_S
    assert all(c.ff_m_s <= 0.0 and c.velocity_m_s < 0.0 for c in pushed)


def test_a_push_keeps_the_odometry_bias_compensated():
    # The feed-forward compensates an odometry bias of 0.2 m/s (the wall's apparent
    # velocity, odometry "velocity"); a push toward the wall then keeps it (not 0):
    # only its growth is cut.
    config = replace(TUNED, kp_1_s=0.0, ki_1_s2=0.0, kd=0.0, ff=1.0, kdist=1.0,
                     odometry="velocity")
    ctl = holding(config)
    pushed = []
    for i in range(1, 60):
        t = i * PERIOD_S
        velocity = 0.2 + (0.15 if t > 2.0 else 0.0)
        cmd = ctl.update(t, Measurement(t, config.distance_m, 0.0), velocity)
        if t <= 2.0:
            before = cmd.ff_m_s
        elif cmd.dist_m_s < 0.0 and len(pushed) == i - 41:
            pushed.append(cmd)           # the push's first, uninterrupted updates
    assert before > 0.15 and len(pushed) >= 3
    assert all(0.5 * before <= c.ff_m_s <= before + 0.005 for c in pushed)


def test_a_velocity_offset_from_the_position_rate_is_not_read_as_a_moving_wall():
    # The vehicle stands still (its position does not change) but its reported velocity
    # is 2 cm/s away from the wall, as ArduCopter SITL's EKF velocity was: without the
    # correction the fused wall velocity (rate + velocity) creeps at -2 cm/s and the
    # feed-forward follows it.
    config = replace(TUNED, kp_1_s=0.0, ki_1_s2=0.0, kd=0.0, ff=1.0, kdist=0.0)

    def run(position):
        ctl = holding(config)
        for i in range(1, int(12.0 / PERIOD_S)):
            t = i * PERIOD_S
            cmd = ctl.update(t, Measurement(t, config.distance_m, 0.0), -0.02, None,
                             0.0 if position else None)
        return cmd

    assert run(position=False).ff_m_s == pytest.approx(-0.02, abs=0.005)
    assert abs(run(position=True).ff_m_s) < 0.003


# ------------------------------------------------------------------ safety
def test_too_close_never_commands_toward_the_wall_even_with_ff_and_i():
    # kp = 0: only I, D and FF act. The integrator is wound positive first, then the
    # wall recedes (FF and D push toward it) while it is closer than min_safe_m.
    config = replace(TUNED, kp_1_s=0.0, ki_1_s2=5.0, distance_m=0.3)
    ctl = holding(config, distance_m=0.32)
    wound = drive(ctl, 0.0, 2.0, 0.32)
    assert wound[-1].i_m_s > 0.05

    def receding(t_s):
        return 0.12 + 0.03 * (t_s - 2.0)           # 0.12 -> 0.18 m, below min_safe_m

    # The vehicle does not move away (avoidance, say), so it stays too close.
    cmds = drive(ctl, 2.0, 2.0, receding, wall_rate_m_s=0.03)
    assert all(c.velocity_m_s <= 0.0 for c in cmds)
    assert all(c.i_m_s <= 0.0 for c in cmds)
    assert cmds[-1].ff_m_s > 0.02 and cmds[-1].d_m_s > 0.05     # they did push
    assert all_events(cmds)[0] == "too close (0.12 m): moving away only"
    assert "too close" not in " ".join(all_events(cmds)[1:])
    # A receding wall above min_safe_m is followed (so the checks can fail).
    ctl = holding(replace(TUNED, distance_m=0.3))
    cmds = drive(ctl, 0.0, 2.0, lambda t: 0.3 + 0.03 * t, wall_rate_m_s=0.03,
                 velocity="follow")
    assert cmds[-1].velocity_m_s > 0.02


def test_too_close_never_toward_the_wall_for_random_inputs():
    rng = np.random.default_rng(5)
    ctl = holding()
    for i in range(1, 2001):
        t = i * PERIOD_S
        m = Measurement(t - rng.uniform(0.0, 0.25), rng.uniform(0.03, TUNED.min_safe_m),
                        rng.uniform(-1.0, 1.0) if rng.random() < 0.8 else None)
        cmd = ctl.update(t, m, rng.uniform(-1.5, 1.5) if rng.random() < 0.9 else None)
        assert cmd.state is HoldState.HOLDING
        assert cmd.velocity_m_s <= 0.0 and cmd.i_m_s <= 0.0


# ------------------------------------------------------------------ loss and faults
@pytest.mark.parametrize("after_loss", ["same", "none"])
def test_lost_estimate_brakes_then_stops_setpoints(after_loss):
    ctl = holding(distance_m=TUNED.distance_m + 0.1)
    cmds = drive(ctl, 0.0, 1.0, TUNED.distance_m + 0.1)
    assert cmds[-1].velocity_m_s > 0.1
    last = Measurement(1.0 - LATENCY_S, TUNED.distance_m + 0.1, 0.0)
    ctl.update(1.0, last, cmds[-1].velocity_m_s)
    out = []
    for i in range(1, 60):
        t = 1.0 + i * PERIOD_S
        out.append(ctl.update(t, last if after_loss == "same" else None, 0.0))
    if after_loss == "same":
        fresh = [c for c in out if c.t_s - last.t_s <= TUNED.lost_timeout_s]
        assert all(c.state is HoldState.HOLDING for c in fresh)
    braking = [c for c in out if c.state is HoldState.BRAKING]
    lost_at = braking[0].t_s
    assert lost_at - last.t_s <= TUNED.lost_timeout_s + PERIOD_S + 1e-9
    assert braking[0].events == ("estimate lost: braking",)
    assert all(c.velocity_m_s == 0.0 for c in braking)
    assert braking[-1].t_s - lost_at < TUNED.brake_s
    stopped = [c for c in out if c.t_s > lost_at and c.state is HoldState.SUSPENDED]
    assert stopped[0].events == ("estimate lost: setpoints stopped",)
    assert stopped[0].t_s - lost_at == pytest.approx(TUNED.brake_s, abs=PERIOD_S + 1e-9)
    assert all(c.velocity_m_s is None for c in stopped)
    assert all(c.events == () for c in stopped[1:])


@pytest.mark.parametrize("wall_m_s", [0.0, 0.1])
def test_a_dropout_is_held_on_odometry_through_a_push_toward_the_wall(wall_m_s):
    """The shipped defaults, 1.5 s without an estimate while a 0.2 m/s disturbance
    pushes toward the wall for 1 s: on the wall position fused with the vehicle's
    position the controller pushes back, where braking lets it drift. A moving wall
    cannot be predicted: then it brakes as before."""
    config = WallHoldConfig(distance_m=0.4)
    push = lambda t_s: 0.2 if 4.0 <= t_s < 5.0 else 0.0      # noqa: E731
    wall = lambda t_s: wall_m_s                               # noqa: E731
    kw = dict(start_m=0.4, seconds=7.0, seed=5, disturbance=push, dropout=(3.9, 5.4),
              wall=wall)
    fused = fly(config, odometry=True, **kw)
    braked = fly(config, odometry=False, **kw)
    states = {c.state for c in fused.commands if 4.3 <= c.t_s < 5.4}
    if wall_m_s:
        # A wall moving at 0.1 m/s: no prediction, the old failsafe: zero velocity
        # lost_timeout_s after the last estimate (within one update), never coasting.
        assert states <= {HoldState.BRAKING, HoldState.SUSPENDED}, states
        last_estimate_s = max(t for t in np.arange(0.0, 3.9, 1.0 / ESTIMATE_HZ) + LATENCY_S
                              if t < 3.9) - LATENCY_S
        braking = [c for c in fused.commands if c.t_s > 3.9 and c.state is HoldState.BRAKING]
        assert braking and braking[0].velocity_m_s == 0.0
        late_s = braking[0].t_s - last_estimate_s
        assert config.lost_timeout_s <= late_s <= config.lost_timeout_s + 1.0 / config.rate_hz \
            + 1e-6, late_s
        assert not [c for c in fused.commands if c.state is HoldState.COASTING]
        return
    assert states == {HoldState.COASTING}, states
    assert "estimate lost: holding on odometry" in all_events(fused.commands)
    # The fused distance is the true one within a few mm all through the dropout.
    for c in fused.commands:
        if 4.3 <= c.t_s < 5.4:
            true_m = fused.distance_m[int(round(c.t_s / SIM_DT_S))]
            assert abs(config.distance_m + c.error_m - true_m) < 0.005, (c.t_s, c.error_m)
    window = (fused.t_s >= 3.9) & (fused.t_s < 6.0)
    closest_fused = fused.distance_m[window].min()
    closest_braked = braked.distance_m[window].min()
    # 0.27 against 0.21 m with the shipped gains (kp 1.5; the push is 0.2 m/s for 1 s).
    assert closest_fused > closest_braked + 0.05, (closest_fused, closest_braked)
    assert closest_fused > 0.25
    # Braking only at the start, before the first estimate; never in the dropout.
    assert not [c for c in fused.commands if c.state is HoldState.BRAKING and c.t_s > 1.0]


@pytest.mark.parametrize("bias_m_s", [0.4, -0.4])
def test_an_odometry_velocity_bias_is_compensated(bias_m_s):
    """An autopilot that flies its setpoints on a velocity 0.4 m/s off the truth (PX4
    SIH's EKF velocity, benchmarks/results/sitl-px4.md), its position held true: the
    wall's apparent velocity in the odometry's frame is that bias, and the feed-forward
    (within ff_limit_m_s, beyond max_speed_m_s) tells the vehicle to stand still. With
    the feed-forward limited to max_speed_m_s (as before) and no integral (PX4's takes
    out up to 0.15 m/s of what it leaves) the hold cannot. This is
    odometry "velocity" (PX4's set-up): the wall tracked in the frame of the velocity
    the autopilot flies on, whose offset from the position's rate is left in."""
    bias = lambda t_s: bias_m_s if t_s >= 4.0 else 0.0       # noqa: E731
    kw = dict(start_m=0.4, seconds=12.0, seed=3, odometry=True, odometry_bias=bias)
    config = WallHoldConfig(distance_m=0.4, odometry="velocity")
    flight = fly(config, **kw)
    assert np.sqrt(np.mean((flight.after(7.0) - 0.4) ** 2)) < 0.008
    assert flight.after(4.0).min() > 0.15        # a 0.4 m/s step of the bias
    assert max(abs(c.ff_m_s) for c in flight.commands if c.t_s > 7.0) > 0.38
    clipped = fly(replace(config, ff_limit_m_s=0.3, ki_1_s2=0.0), **kw)
    assert np.sqrt(np.mean((clipped.after(7.0) - 0.4) ** 2)) > 0.05


def test_closing_while_backing_off_backs_away_harder():
    """The vehicle drifts toward the wall at 0.25 m/s beyond what it is told (an odometry
    bias beyond the feed-forward's limit, here ff_limit_m_s 0.1): closer than the set
    distance, the acoustic rate says it closes while the command backs away, so the
    command backs away harder than the closing speed asked for may (down to
    -(max_speed_m_s + ff_limit_m_s)), and the drift is stopped."""
    config = WallHoldConfig(distance_m=0.4, ff_limit_m_s=0.1, odometry="velocity")
    bias = lambda t_s: -0.25 if t_s >= 3.0 else 0.0          # noqa: E731 (toward the wall)
    flight = fly(config, start_m=0.4, seconds=8.0, seed=2, odometry=True, odometry_bias=bias)
    assert "closing while backing off: away harder" in all_events(flight.commands)
    lowest = min(c.velocity_m_s for c in flight.commands)
    assert -config.max_speed_m_s - config.ff_limit_m_s - 1e-9 <= lowest < -0.35
    assert flight.after(3.0).min() > 0.25


@pytest.mark.parametrize("bias_m_s, closest_m", [(-0.3, 0.19), (-0.4, 0.14)])
def test_a_jump_of_the_odometry_bias_toward_the_wall_is_stopped_briskly(bias_m_s, closest_m):
    """Odometry "velocity" (PX4): the EKF velocity's bias jumps by 0.3-0.4 m/s toward the
    wall while holding 0.3 m (PX4 SIH: 0.3 m/s within a second). The command to stop
    the vehicle goes through zero in the odometry's frame while it is a stop in the
    wall's (the command less the bias compensation), and backing away harder is a stop
    too: both at the braking rate. At max_accel_m_s2 the vehicle came to 0.166 / 0.090 m."""
    config = WallHoldConfig(distance_m=0.3, odometry="velocity")
    bias = lambda t_s: bias_m_s if t_s >= 3.0 else 0.0          # noqa: E731
    flight = fly(config, start_m=0.3, seconds=8.0, seed=2, odometry=True, odometry_bias=bias)
    assert flight.after(3.0).min() > closest_m
    assert np.sqrt(np.mean((flight.after(7.0) - 0.3) ** 2)) < 0.008


def test_a_dropout_is_held_on_a_biased_odometry():
    """Odometry "velocity" (PX4), its velocity 0.2 m/s off the truth: the wall's
    apparent velocity (that bias) is carried on through a 1.5 s dropout while the fused
    distance's uncertainty, grown by that velocity's, allows; the fused distance is the
    true one within a few mm meanwhile; then zero velocity before coast_s."""
    config = WallHoldConfig(distance_m=0.4, odometry="velocity")
    bias = lambda t_s: 0.2                                    # noqa: E731
    flight = fly(config, start_m=0.4, seconds=7.0, seed=5, dropout=(3.9, 5.4), odometry=True,
                 odometry_bias=bias)
    coasting = [c for c in flight.commands if c.state is HoldState.COASTING]
    assert coasting and "estimate lost: holding on odometry" in all_events(flight.commands)
    for c in coasting:
        true_m = flight.distance_m[int(round(c.t_s / SIM_DT_S))]
        assert abs(config.distance_m + c.error_m - true_m) < 0.01, (c.t_s, c.error_m)
    braking = [c for c in flight.commands if c.t_s > 3.9 and c.state is HoldState.BRAKING]
    assert braking[0].velocity_m_s == 0.0
    assert braking[0].events == ("odometry no longer trusted: braking",)
    assert braking[0].t_s < 3.9 + config.coast_s
    # The coast kept the bias compensated: the vehicle stayed put until it braked.
    window = (flight.t_s >= 3.9) & (flight.t_s < braking[0].t_s)
    assert np.abs(flight.distance_m[window] - 0.4).max() < 0.01


@pytest.mark.parametrize("odometry", ["velocity", "position"])
def test_a_coast_on_a_velocity_odometry_never_closes_in(odometry):
    """The estimate lost on the way in, 0.15 m short of the set distance: on a velocity
    odometry (PX4, whose EKF velocity bias changed by 0.4 m/s over such a coast in SIH,
    toward the wall) the coast never asks for more than the bias compensation (the
    feed-forward) once its slew allows: the vehicle stops short of the set distance
    instead of flying on blind. On a position-held odometry (ArduCopter: no such
    bias) it goes on closing in on the fused distance. How far short the vehicle stops
    depends on how fast it came in: with ArduCopter's kp (1.5) 4 cm, with PX4's (2.5,
    :data:`AUTO_GAINS`) it was at 0.1 m/s more when the estimate went and ran on to the
    set distance, not past it."""
    def coast(**gains):
        config = WallHoldConfig(distance_m=0.3, odometry=odometry, **gains)
        flight = fly(config, start_m=0.6, seconds=3.0, seed=6, dropout=(1.0, 2.5),
                     odometry=True)
        coasting = [c for c in flight.commands if c.state is HoldState.COASTING]
        assert coasting and coasting[0].error_m > 0.1          # lost at 0.42-0.43 m
        during = flight.distance_m[(flight.t_s >= coasting[0].t_s) & (flight.t_s < 2.5)]
        return config, coasting, during

    config, coasting, during = coast(kp_1_s=1.5)
    if odometry == "velocity":
        settled = [c for c in coasting if c.t_s >= coasting[0].t_s + 0.2]
        assert settled and all(c.velocity_m_s <= c.ff_m_s + TOL_M_S for c in settled)
        assert during.min() > config.distance_m + 0.03       # stopped short (0.34 m)
        config, coasting, during = coast()
        settled = [c for c in coasting if c.t_s >= coasting[0].t_s + 0.2]
        assert settled and all(c.velocity_m_s <= c.ff_m_s + TOL_M_S for c in settled)
        assert during.min() > config.distance_m               # not past it (0.302 m)
    else:
        assert max(c.velocity_m_s - c.ff_m_s for c in coasting) > 0.1
        assert during.min() < config.distance_m + 0.01       # went on to it (0.30 m)


def test_fault_brakes_at_once_and_names_the_fault():
    ctl = holding(distance_m=TUNED.distance_m + 0.1)
    drive(ctl, 0.0, 1.0, TUNED.distance_m + 0.1)
    cmds = drive(ctl, 1.0, 2.0, TUNED.distance_m + 0.1, fault="throttle lost")
    assert cmds[0].state is HoldState.BRAKING and cmds[0].velocity_m_s == 0.0
    assert cmds[0].events == ("throttle lost: braking",)
    assert cmds[0].i_m_s == 0.0
    assert "throttle lost: setpoints stopped" in all_events(cmds)
    assert cmds[-1].state is HoldState.SUSPENDED and cmds[-1].velocity_m_s is None
    back = drive(ctl, 3.0, 0.5, TUNED.distance_m)
    assert back[0].state is HoldState.HOLDING
    assert back[0].events == (f"resumed: holding {TUNED.distance_m:.2f} m",)


@pytest.mark.parametrize("vehicle_m_s", [None, -0.2, 0.3])
def test_estimate_back_resumes_slewing_from_the_vehicle_velocity(vehicle_m_s):
    ctl = holding()
    drive(ctl, 0.0, 1.0, TUNED.distance_m)
    for i in range(1, 41):                           # 2 s without an estimate
        ctl.update(1.0 + i * PERIOD_S, None, vehicle_m_s)
    assert ctl.state is HoldState.SUSPENDED
    cmds = drive(ctl, 3.0, 1.0, TUNED.distance_m + 0.3, velocity=vehicle_m_s)
    # Back once RESUME_RUN estimates came in a row (a phantom gives isolated ones).
    waiting, cmds = cmds[:wh.RESUME_RUN - 1], cmds[wh.RESUME_RUN - 1:]
    assert all(c.state is HoldState.SUSPENDED and c.velocity_m_s is None for c in waiting)
    assert cmds[0].events == (f"estimate back: holding {TUNED.distance_m:.2f} m",)
    assert cmds[0].velocity_m_s == pytest.approx(vehicle_m_s or 0.0, abs=TOL_M_S)
    v = np.array([c.velocity_m_s for c in cmds])
    assert np.max(np.abs(np.diff(v))) <= TUNED.max_accel_m_s2 * PERIOD_S + TOL_M_S


def test_after_a_loss_isolated_estimates_do_not_resume_the_hold():
    """A phantom while the wall is silent: estimates between updates without one (PX4
    SIH: three at 0.52 m with the wall at 0.34 m) leave the hold braking / suspended;
    estimates in a row bring it back."""
    ctl = holding()
    drive(ctl, 0.0, 1.0, TUNED.distance_m)
    t = 1.0
    for _ in range(8):                           # lost: braking
        t += PERIOD_S
        ctl.update(t, None, 0.0)
    assert ctl.state is HoldState.BRAKING
    phantom = None
    for i in range(30):                          # every other estimator update has one
        t += PERIOD_S
        if i % 2 == 0:
            phantom = Measurement(t, TUNED.distance_m + 0.18, 0.0)
        cmd = ctl.update(t, phantom, 0.0)
        assert cmd.state in (HoldState.BRAKING, HoldState.SUSPENDED), cmd
    cmds = drive(ctl, t, 0.5, TUNED.distance_m)
    assert [c.state for c in cmds[:wh.RESUME_RUN - 1]] == [HoldState.SUSPENDED] * (wh.RESUME_RUN - 1)
    assert cmds[wh.RESUME_RUN - 1].state is HoldState.HOLDING


def test_off_and_disengage_send_nothing():
    ctl = WallHoldController(TUNED)
    cmd = ctl.update(0.0, Measurement(0.0, 0.4, 0.0), 0.0)
    assert ctl.state is HoldState.OFF and cmd.velocity_m_s is None and cmd.events == ()
    ctl.engage(0.05)
    assert ctl.update(0.05, Measurement(0.01, 0.4, 0.0), 0.0).velocity_m_s is not None
    assert ctl.disengage(0.1, "pilot took over") == ("wall-hold off: pilot took over",)
    assert ctl.state is HoldState.OFF
    assert ctl.update(0.15, Measurement(0.1, 0.4, 0.0), 0.0).velocity_m_s is None
    assert ctl.disengage(0.2, "again") == ()


def test_engage_without_estimate_brakes_then_holds():
    """Zero velocity at once (an autopilot just switched to offboard control needs
    setpoints: PX4 leaves OFFBOARD without them), then the hold when an estimate comes."""
    ctl = WallHoldController(TUNED)
    assert ctl.engage(0.0, 0.4) == ("wall-hold on: 0.40 m", "waiting for an estimate: braking")
    assert ctl.state is HoldState.BRAKING and ctl.distance_m == 0.4
    assert ctl.update(0.05, None, 0.0).velocity_m_s == 0.0
    stale = Measurement(0.05 - TUNED.lost_timeout_s - 0.01, 0.5, 0.0)
    assert ctl.update(0.05, stale, 0.0).velocity_m_s == 0.0
    cmd = ctl.update(0.1, Measurement(0.08, 0.5, 0.0), 0.0)
    assert cmd.state is HoldState.HOLDING
    assert cmd.events == ("estimate found: holding 0.40 m",)
    assert cmd.velocity_m_s == 0.0                   # slewing from the still vehicle
    assert ctl.update(0.15, Measurement(0.1, 0.5, 0.0), 0.0).velocity_m_s > 0.0


def test_engage_without_estimate_stops_setpoints_after_the_brake_time():
    ctl = WallHoldController(TUNED)
    ctl.engage(0.0, 0.4)
    cmds = [ctl.update(i * PERIOD_S, None, 0.0) for i in range(1, 41)]
    braking = [c for c in cmds if c.t_s < TUNED.brake_s - 1e-9]
    assert braking and all(c.velocity_m_s == 0.0 for c in braking)
    assert cmds[-1].state is HoldState.SUSPENDED and cmds[-1].velocity_m_s is None
    assert any("waiting for an estimate: setpoints stopped" in e for c in cmds for e in c.events)


def test_events_fit_a_statustext():
    ctl = holding()
    events = ctl.disengage(1.0, "a very long reason that would never fit in a STATUSTEXT")
    assert len(events[0]) <= EVENT_MAX_CHARS == 45
    ctl = holding()
    cmd = ctl.update(1.0, None, 0.0, fault="x" * 80)
    assert all(len(e) <= EVENT_MAX_CHARS for e in cmd.events)


# ------------------------------------------------------------------ settings
@pytest.mark.parametrize("distance_m, min_m, max_m, reason", [
    (float("nan"), 0.05, 1.5, "not finite"),
    (float("inf"), 0.05, 1.5, "not finite"),
    (TUNED.min_safe_m, 0.05, 1.5, "safe min"),
    (TUNED.min_safe_m + TUNED.deadband_m / 2, 0.05, 1.5, "safe min"),
    (1.6, 0.05, 1.5, "not in"),
    (0.3, 0.35, 1.5, "not in"),
    (0.5, 0.05, 1.5, None),
    (1.5, 0.05, 1.5, None),
])
def test_check_distance_reasons(distance_m, min_m, max_m, reason):
    got = WallHoldController(TUNED).check_distance(distance_m, min_m=min_m, max_m=max_m)
    if reason is None:
        assert got is None
    else:
        assert reason in got and len(got) <= EVENT_MAX_CHARS


@pytest.mark.parametrize("distance_m", [float("nan"), 0.1])
def test_refused_distances_raise_naming_the_key(distance_m):
    ctl = WallHoldController(TUNED)
    with pytest.raises(ConfigError, match="wallhold.distance_m"):
        ctl.set_distance(distance_m)
    with pytest.raises(ConfigError, match="wallhold.distance_m"):
        ctl.engage(0.0, distance_m)
    assert ctl.state is HoldState.OFF and ctl.distance_m == TUNED.distance_m


def test_set_config_keeps_state_and_applies_new_limits():
    ctl = holding(distance_m=0.46)
    ctl.set_distance(0.45)
    cmds = drive(ctl, 0.0, 3.0, 0.46)
    i_before = cmds[-1].i_m_s
    assert i_before > 0.0
    ctl.set_config(replace(TUNED, kp_1_s=5.0, max_speed_m_s=0.05))
    assert ctl.state is HoldState.HOLDING and ctl.distance_m == 0.45
    cmd = drive(ctl, 3.0, PERIOD_S, 0.46)[0]
    assert cmd.i_m_s >= i_before and cmd.events == ()
    assert cmd.p_m_s == pytest.approx(5.0 * (0.01 - TUNED.deadband_m), rel=1e-9)
    assert drive(ctl, 3.05, 1.0, 1.0)[-1].velocity_m_s == pytest.approx(0.05)
    # A smaller integral limit clips the integrator at once; a new set distance is used.
    ctl.set_config(replace(TUNED, integral_limit_m_s=0.001, distance_m=0.6))
    assert ctl.distance_m == 0.6 and ctl.state is HoldState.HOLDING
    assert abs(drive(ctl, 4.05, PERIOD_S, 0.6)[0].i_m_s) <= 0.001


@pytest.mark.parametrize("key, value", [
    ("distance_m", 0.1), ("distance_m", float("nan")), ("min_safe_m", -0.1),
    ("kp_1_s", -0.5), ("kdist", -0.5), ("ki_1_s2", 21.0), ("ki_1_s2", -0.5), ("kd", -0.5), ("ff", 3.0),
    ("max_speed_m_s", 0.0), ("max_accel_m_s2", 0.0), ("deadband_m", 0.6),
    ("integral_limit_m_s", -0.1), ("lost_timeout_s", 0.0), ("brake_s", 11.0),
    ("rate_hz", 5.0), ("ff_limit_m_s", -0.1), ("ff_limit_m_s", 6.0),
    ("odometry", "gps"),
])
def test_config_validation_names_the_key(key, value):
    assert key in WALLHOLD_KEYS
    with pytest.raises(ConfigError, match=rf"wallhold\.{key} ="):
        WallHoldConfig(**{key: value})


# ------------------------------------------------------------------ closed loop
def test_step_of_the_set_distance_settles_without_overshoot():
    settle_max_s, band_m, overshoot_tol_m = 3.0, 0.02, 0.03
    step_s, target_m = 2.0, 0.35
    flight = fly(replace(TUNED, distance_m=0.6), start_m=0.6, seconds=step_s + 5.0,
                 seed=1, set_distance=((step_s, target_m),))
    before = flight.distance_m[(flight.t_s > 1.0) & (flight.t_s < step_s)]
    assert np.all(np.abs(before - 0.6) < 0.005)
    error = flight.after(step_s) - target_m
    outside = np.flatnonzero(np.abs(error) > band_m)
    settle_s = (outside[-1] + 1) * SIM_DT_S
    assert settle_s <= settle_max_s
    assert -error.min() <= overshoot_tol_m
    assert np.all(np.abs(error[-1000:]) < 0.005)


def test_hold_rms_with_a_random_velocity_disturbance():
    rms_tol_m = 0.005
    seconds = 22.0
    push = ou_velocity(seed=31, std_m_s=0.02, tau_s=1.0, seconds=seconds)
    flight = fly(replace(TUNED, distance_m=0.4), start_m=0.4, seconds=seconds, seed=32,
                 disturbance=push)
    error = flight.after(2.0) - 0.4
    assert np.sqrt(np.mean(error ** 2)) < rms_tol_m
    # The disturbance alone would have moved the vehicle a lot (so the check can fail).
    drift_m = np.cumsum([push(t) for t in flight.t_s]) * SIM_DT_S
    assert np.ptp(drift_m) > 0.1


def test_gust_toward_the_wall_keeps_its_distance():
    closest_allowed_m = 0.15
    gust = (2.0, 4.0)
    flight = fly(replace(TUNED, distance_m=0.3), start_m=0.3, seconds=7.0, seed=41,
                 disturbance=lambda t: 0.3 if gust[0] <= t < gust[1] else 0.0)
    assert flight.distance_m.min() > closest_allowed_m
    assert flight.distance_m.min() < 0.29                 # the gust did push
    assert np.all(np.abs(flight.after(gust[1] + 2.0) - 0.3) < 0.005)


@pytest.mark.parametrize("wall_m_s", [0.1, -0.1])
def test_moving_wall_is_followed_better_with_feed_forward(wall_m_s):
    moving = (2.0, 8.0)

    def mean_error_m(ff):
        flight = fly(replace(TUNED, distance_m=0.5, ff=ff), start_m=0.5, seconds=9.0,
                     seed=51, wall=lambda t: wall_m_s if moving[0] <= t < moving[1] else 0.0)
        during = (flight.t_s >= moving[0] + 1.0) & (flight.t_s < moving[1])
        return float(np.mean(np.abs(flight.distance_m[during] - 0.5)))

    with_ff, without_ff = mean_error_m(1.0), mean_error_m(0.0)
    assert with_ff < 0.5 * without_ff
    assert with_ff < 0.005


@pytest.mark.parametrize("tau_s", [0.3, 0.8])
def test_step_settles_with_another_vehicle_and_late_velocity_reports(tau_s):
    settle_max_s, band_m, overshoot_tol_m = 3.0, 0.02, 0.03
    flight = fly(replace(TUNED, distance_m=0.6), start_m=0.6, seconds=7.0, seed=61,
                 set_distance=((2.0, 0.35),), tau_s=tau_s, velocity_delay_s=0.05)
    error = flight.after(2.0) - 0.35
    outside = np.flatnonzero(np.abs(error) > band_m)
    assert (outside[-1] + 1) * SIM_DT_S <= settle_max_s
    assert -error.min() <= overshoot_tol_m
    assert np.all(np.abs(error[-1000:]) < 0.005)


# ------------------------------------------------------------------ geometry
@pytest.mark.parametrize("orientation, axis", [
    (0, (1, 0, 0)), (2, (0, 1, 0)), (4, (-1, 0, 0)), (6, (0, -1, 0)),
    (24, (0, 0, -1)), (25, (0, 0, 1)),
])
def test_axis_vector(orientation, axis):
    assert axis_vector(orientation) == axis


@pytest.mark.parametrize("orientation", [1, 3, 8, 26, 100, 2.5, None])
def test_axis_vector_refuses_other_orientations(orientation):
    with pytest.raises(ConfigError, match=rf"sensor\.orientation = {orientation}: "
                                          r"wall-hold supports 0, 2, 4, 6, 24, 25"):
        axis_vector(orientation)


@pytest.mark.parametrize("yaw_deg, ned, body", [
    (0.0, (1.0, 0.0, 0.2), (1.0, 0.0, 0.2)),
    (90.0, (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),     # facing east, moving north: to the left
    (90.0, (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),      # facing east, moving east: forward
    (180.0, (1.0, 2.0, -0.5), (-1.0, -2.0, -0.5)),
    (-45.0, (1.0, -1.0, 0.0), (math.sqrt(2), 0.0, 0.0)),
])
def test_body_from_ned(yaw_deg, ned, body):
    got = body_from_ned(*ned, math.radians(yaw_deg))
    assert got == pytest.approx(body, abs=1e-12)


@pytest.mark.parametrize("orientation, expected_m_s", [
    (0, 0.5), (2, -0.2), (4, -0.5), (6, 0.2), (24, 0.1), (25, -0.1),
])
def test_velocity_along(orientation, expected_m_s):
    v_body = (0.5, -0.2, -0.1)                      # forward, left, climbing
    assert velocity_along(orientation, v_body) == pytest.approx(expected_m_s, abs=1e-12)


def test_dataclasses_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Measurement(0.0, 0.4).distance_m = 0.5
    with pytest.raises(dataclasses.FrozenInstanceError):
        Command(0.0, HoldState.OFF, None).velocity_m_s = 1.0
    assert HoldState.HOLDING == "holding"


# ------------------------------------------------------------------ the paper's Algorithm 2
def test_paper_servo_is_proportional_on_the_estimate_and_keeps_the_safety_rules():
    from companion.control.wallhold import PaperServoController, make_controller

    config = WallHoldConfig(distance_m=0.4, controller="paper")
    ctl = make_controller(config)
    assert isinstance(ctl, PaperServoController)
    ctl.update(0.0, Measurement(0.0, 0.45, 0.1), 0.0)
    ctl.engage(0.0)
    cmd = ctl.update(0.05, Measurement(0.05, 0.45, 0.1), 0.0)
    # kp * error, at once (no slew from 0, no rate, no integral).
    assert cmd.velocity_m_s == pytest.approx(wh.gain(config, "kp_1_s") * 0.05)
    assert (cmd.i_m_s, cmd.d_m_s, cmd.ff_m_s) == (0.0, 0.0, 0.0)
    far = ctl.update(0.1, Measurement(0.1, 1.0, 0.0), 0.0)
    assert far.velocity_m_s == pytest.approx(config.max_speed_m_s) and far.saturated
    close = ctl.update(0.15, Measurement(0.15, 0.1, 0.0), 0.0)
    assert close.velocity_m_s < 0.0 and any("too close" in e for e in close.events)
    # No holding on odometry: a lost estimate brakes, even with the vehicle's position.
    out = [ctl.update(0.15 + i * PERIOD_S, None, 0.0, None, 0.0) for i in range(1, 15)]
    assert HoldState.BRAKING in {c.state for c in out}
    assert HoldState.COASTING not in {c.state for c in out}


def test_controller_names_are_checked():
    with pytest.raises(ConfigError, match="wallhold.controller"):
        WallHoldConfig(controller="pid")


# ------------------------------------------------- closed loop, the shipped defaults
def fly_copter(config: WallHoldConfig, *, start_m: float, seconds: float, seed: int,
               set_distance=(), gusts=(), turbulence_m_s: float = 0.0):
    """The shipped controller against the simulated ArduCopter's dynamics (its velocity
    and position loops fitted to ArduCopter 4.7 SITL, ``sim.autopilot_config``): estimates of
    the true distance 50 ms late with 1 mm noise, the EKF's position and velocity.
    Returns ``(t_s, distance_m)`` at the controller's rate."""
    from sim.autopilot_config import (ARDUCOPTER_ACCEL_MAX_M_S2, ARDUCOPTER_DRAG_N_PER_M_S,
                                      ARDUCOPTER_VELOCITY_LOOP)
    from sim.dynamics import DynamicsParams, Gust, MultirotorDynamics

    params = DynamicsParams(drag_n_per_m_s=ARDUCOPTER_DRAG_N_PER_M_S,
                            accel_max_m_s2=ARDUCOPTER_ACCEL_MAX_M_S2,
                            turbulence_m_s=turbulence_m_s, gusts=tuple(Gust(*g) for g in gusts),
                            **ARDUCOPTER_VELOCITY_LOOP)
    vehicle = MultirotorDynamics(params, seed=seed, wall_profile=((0.0, start_m),))
    vehicle.set_flying(0.0, True)
    controller = WallHoldController(config)
    controller.engage(0.0)
    rng = np.random.default_rng(seed)
    changes, history, measurement = sorted(set_distance), [], None
    out_t, out_d = [], []
    for k in range(int(round(seconds * config.rate_hz))):
        state = vehicle.step(k / config.rate_hz)
        distance = start_m - state.position_m[0]
        history.append((state.t_s, distance, -state.velocity_m_s[0]))
        late = [h for h in history if h[0] <= state.t_s - LATENCY_S]
        if late:
            t_m, d_m, rate_m_s = late[-1]
            measurement = Measurement(t_m, d_m + rng.normal(0.0, DISTANCE_NOISE_M),
                                      rate_m_s + rng.normal(0.0, RATE_NOISE_M_S))
        while changes and changes[0][0] <= state.t_s:
            controller.set_distance(changes.pop(0)[1])
        command = controller.update(state.t_s, measurement, state.velocity_m_s[0], None,
                                    state.position_m[0])
        vehicle.set_target_velocity(state.t_s, command.velocity_m_s or 0.0, 0.0)
        out_t.append(state.t_s)
        out_d.append(distance)
    return np.array(out_t), np.array(out_d)


def test_shipped_defaults_step_settles_on_the_copter():
    """Issue #4's step: 0.6 -> 0.35 m within ±2 cm in <= 3 s, overshoot <= 3 cm."""
    t, d = fly_copter(WallHoldConfig(distance_m=0.6), start_m=0.6, seconds=8.0, seed=1,
                      set_distance=((2.0, 0.35),))
    error = d[t >= 2.0] - 0.35
    outside = np.flatnonzero(np.abs(error) > 0.02)
    assert outside.size and (outside[-1] + 1) / WallHoldConfig().rate_hz <= 3.0
    assert -error.min() <= 0.03


def test_shipped_defaults_keep_their_distance_in_a_3_m_s_wind_on_the_copter():
    t, d = fly_copter(WallHoldConfig(distance_m=0.35), start_m=0.35, seconds=14.0, seed=2,
                      gusts=((3.0, 3.0, 3.0),))
    assert 0.25 <= d.min() < 0.33               # pushed, and kept off the wall
    # back after the gust and its rebound (the autopilot's wound-up integrator)
    assert np.sqrt(np.mean((d[t >= 10.0] - 0.35) ** 2)) < 0.01


def test_shipped_defaults_hold_within_1_cm_rms_in_turbulence_on_the_copter():
    t, d = fly_copter(WallHoldConfig(distance_m=0.4), start_m=0.4, seconds=22.0, seed=3,
                      turbulence_m_s=0.05)
    error = d[t > 2.0] - 0.4
    assert np.sqrt(np.mean(error ** 2)) <= 0.01
    assert np.ptp(d) > 0.005                     # the turbulence did move it
