"""Wall-hold by acceleration setpoints (companion.control.wallhold.AccelerationController),
closed loop against a vehicle that answers an acceleration setpoint as PX4 SIH does."""

import math

import numpy as np
import pytest

from companion.control import wallhold as wh
from companion.control.wallhold import (AccelerationController, HoldState, Measurement,
                                        WallHoldConfig, make_controller)

DT_S = 0.005
ESTIMATE_HZ = 43.0
UPDATE_S = 0.05          # the controller's rate (20 Hz)


def fly(config, *, push, seconds, start_m=0.6, seed=0, dropouts=(), delay_s=0.05,
        tau_s=0.15, noise_m=0.004, odometry_bias_m_s=None):
    """(t, true distance, commands) of a vehicle whose acceleration toward the wall is
    its answer to the acceleration setpoints (``delay_s`` dead time, ``tau_s`` lag) plus
    ``push(t)`` (m/s²), and whose velocity follows a velocity setpoint (the brake) with
    a 0.25 s time constant, and a zero velocity while nothing is sent (PX4's position
    hold after the brake): its odometry's velocity, which is the true one plus
    ``odometry_bias_m_s`` (None: no odometry), as PX4 flies on its EKF's."""
    rng = np.random.default_rng(seed)
    ctl = make_controller(config)
    queue = [0.0] * int(round(delay_s / DT_S))
    distance_m, closing_m_s, answer = start_m, 0.0, 0.0
    accel, brake = 0.0, None
    history, out_t, out_d, commands = [], [], [], []
    next_estimate_s, next_update_s = 0.0, 0.0
    m, engaged = None, False
    for i in range(int(seconds / DT_S)):
        t = i * DT_S
        queue.append(accel)
        answer += (queue.pop(0) - answer) * (1.0 - math.exp(-DT_S / tau_s))
        bias = odometry_bias_m_s or 0.0
        a = (brake - bias - closing_m_s) / 0.25 if brake is not None else answer + push(t)
        closing_m_s += a * DT_S
        distance_m -= closing_m_s * DT_S
        history.append(distance_m)
        out_t.append(t)
        out_d.append(distance_m)
        if t >= next_estimate_s:
            next_estimate_s += 1.0 / ESTIMATE_HZ
            if not any(a0 <= t < a1 for a0, a1 in dropouts):
                # 10 ms old, as the companion's estimates are.
                m = Measurement(t - 0.01, history[max(len(history) - 3, 0)]
                                + rng.normal(0.0, noise_m), None)
            if not engaged:
                ctl.update(t, m, None)
                ctl.engage(t)
                engaged = True
        odometry = None if odometry_bias_m_s is None else closing_m_s + odometry_bias_m_s
        if engaged and t >= next_update_s:
            next_update_s += UPDATE_S
            cmd = ctl.update(t, m, odometry)
            commands.append(cmd)
            if cmd.acceleration_m_s2 is not None:
                accel, brake = cmd.acceleration_m_s2, None
            elif cmd.velocity_m_s is not None:
                accel, brake = 0.0, cmd.velocity_m_s
            else:
                # Nothing sent (suspended): PX4 is told to hold its position, which this
                # vehicle does as a zero velocity on its odometry.
                accel, brake = 0.0, 0.0
    return np.array(out_t), np.array(out_d), commands


def hold_rms(t, d, set_m, after_s):
    return float(np.sqrt(np.mean((d[t > after_s] - set_m) ** 2)))


ACCEL = WallHoldConfig(distance_m=0.3, controller="acceleration")


def test_the_acceleration_controller_is_made_by_name():
    assert isinstance(make_controller(ACCEL), AccelerationController)
    with pytest.raises(wh.ConfigError, match="wallhold.accel_kp_1_s2"):
        WallHoldConfig(controller="acceleration", accel_kp_1_s2=0.0)


def test_a_steady_push_is_learned_and_held_within_millimetres():
    """PX4 SIH pushed 0.25-0.68 m/s² toward the wall (its EKF's tilt error). Without the
    filter's push state the distance would sit push / kp = 2.5 cm short."""
    t, d, cmds = fly(ACCEL, push=lambda t: 0.4, seconds=20.0)
    assert hold_rms(t, d, 0.3, 8.0) < 0.005
    assert abs(np.mean(d[t > 8.0]) - 0.3) < 0.002
    assert d.min() > 0.25
    assert all(c.state is HoldState.HOLDING for c in cmds)
    assert all(c.velocity_m_s is None and c.acceleration_m_s2 is not None for c in cmds)


def test_a_push_that_changes_as_px4_sih_s_does_is_held_within_a_centimetre():
    """0.4 ± 0.15 m/s² changing over seconds (a 0.05 Hz swing), seeds apart."""
    for seed in range(3):
        t, d, _ = fly(ACCEL, push=lambda t: 0.4 + 0.15 * math.sin(2 * math.pi * 0.05 * t),
                      seconds=30.0, seed=seed)
        assert hold_rms(t, d, 0.3, 8.0) < 0.01


def test_the_approach_keeps_the_speed_limit_and_does_not_overshoot_into_the_wall():
    t, d, cmds = fly(ACCEL, push=lambda t: 0.0, seconds=10.0, start_m=1.0)
    speed = -np.diff(d) / DT_S
    # A soft limit: past it, an acceleration back at the derivative gain's rate,
    # which the vehicle's lag lets overshoot a little.
    assert speed.max() < ACCEL.max_speed_m_s * 1.25
    assert d.min() > 0.3 - 0.02
    assert max(abs(c.acceleration_m_s2) for c in cmds) <= ACCEL.accel_limit_m_s2


def test_too_close_is_never_pulled_toward_the_wall():
    ctl = make_controller(ACCEL)
    ctl.update(0.0, Measurement(0.0, 0.15, 0.0), None)
    ctl.engage(0.0)
    for i in range(1, 20):
        cmd = ctl.update(i * UPDATE_S, Measurement(i * UPDATE_S, 0.15, 0.0), None)
        assert cmd.acceleration_m_s2 < 0.0
    assert any("too close" in e for c in [cmd] for e in c.events) or ctl._too_close


def test_a_lost_estimate_brakes_on_the_filter_then_stops():
    """The brake is an acceleration from the filter alone (its push cancelled, its
    closing speed damped) for brake_s, then nothing; the distance is kept through it."""
    t, d, cmds = fly(ACCEL, push=lambda t: 0.3, seconds=16.0, dropouts=[(10.0, 16.0)])
    states = [c.state for c in cmds]
    assert HoldState.BRAKING in states and states[-1] is HoldState.SUSPENDED
    braking = [c for c in cmds if c.state is HoldState.BRAKING]
    assert all(c.velocity_m_s is None and c.acceleration_m_s2 is not None for c in braking)
    assert all(c.p_m_s == 0.0 for c in braking)
    # The push (0.3 m/s² toward the wall) is what the brake cancels, once the closing
    # speed it damps is gone.
    assert braking[-1].acceleration_m_s2 == pytest.approx(-0.3, abs=0.1)
    # The brake backs away at BRAKE_AWAY_M_S (0.1 m/s over its 1 s); what else it
    # leaves is the push it knew to ~0.1 m/s² (4 mm estimates): a few cm over the coast
    # and the brake (a zero velocity on a 0.2 m/s odometry error, below: 20 cm).
    blind = d[(t > 10.0) & (t <= braking[-1].t_s)]
    assert blind.min() > 0.3 - 0.03 and blind.max() < 0.3 + wh.BRAKE_AWAY_M_S + 0.06
    assert all(c.velocity_m_s is None and c.acceleration_m_s2 is None
               for c in cmds if c.state is HoldState.SUSPENDED)


def test_engaged_before_any_estimate_the_brake_is_a_zero_velocity():
    ctl = make_controller(ACCEL)
    ctl.engage(0.0)
    cmd = ctl.update(0.05, None, 0.1)
    assert cmd.state is HoldState.BRAKING
    assert (cmd.velocity_m_s, cmd.acceleration_m_s2) == (0.0, None)


def test_a_short_dropout_is_coasted_on_the_filter_and_never_closes_in():
    """The filter's distance is within coast_std_m (2 cm) for ~0.4 s after the last
    estimate (4 mm estimates leave its speed ~2 cm/s unsure): a 0.35 s dropout is
    coasted (the first estimate back is where the coast has the wall: holding at once),
    a 0.8 s one brakes."""
    t, d, cmds = fly(ACCEL, push=lambda t: 0.3, seconds=20.0, dropouts=[(12.0, 12.35)])
    states = [c.state for c in cmds]
    assert HoldState.COASTING in states and HoldState.BRAKING not in states
    assert d[(t > 12.0) & (t < 14.0)].min() > 0.28
    coasting = [c for c in cmds if c.state is HoldState.COASTING]
    assert all(c.p_m_s <= 0.0 for c in coasting)
    assert hold_rms(t, d, 0.3, 15.0) < 0.005
    _, _, cmds = fly(ACCEL, push=lambda t: 0.3, seconds=14.0, dropouts=[(12.0, 12.8)])
    assert HoldState.BRAKING in [c.state for c in cmds]


def test_holding_resumes_after_a_brake_and_learns_the_push_again():
    t, d, cmds = fly(ACCEL, push=lambda t: 0.3, seconds=30.0, dropouts=[(10.0, 14.0)])
    states = [c.state for c in cmds]
    assert HoldState.BRAKING in states and states[-1] is HoldState.HOLDING
    assert hold_rms(t, d, 0.3, 22.0) < 0.005


@pytest.mark.parametrize("bias_m_s", [0.2, -0.2])
def test_a_brake_on_the_filter_does_not_fly_the_odometry_s_error(bias_m_s):
    """PX4 flies a velocity setpoint on its EKF velocity, in SIH 0.1-0.3 m/s off the
    truth: a zero-velocity brake would drift the vehicle 0.2 m/s toward (or away from)
    the wall for the whole brake (20 cm in brake_s = 1 s, from a 0.3 m hold). The
    brake is an acceleration and the vehicle stands still."""
    t, d, cmds = fly(ACCEL, push=lambda t: 0.3, seconds=12.5, dropouts=[(10.0, 12.5)],
                     odometry_bias_m_s=bias_m_s)
    braking = [c for c in cmds if c.state is HoldState.BRAKING]
    assert braking and all(c.acceleration_m_s2 is not None for c in braking)
    # Through the coast and the brake (after it PX4 is told to hold its position,
    # which this vehicle does not model).
    end_s = braking[-1].t_s
    assert end_s > 11.0
    blind = d[(t > 10.0) & (t <= end_s)]
    assert blind.min() > 0.3 - 0.03 and blind.max() < 0.3 + wh.BRAKE_AWAY_M_S + 0.06



def test_an_estimate_far_from_the_filter_is_left_out_and_a_lasting_jump_is_taken():
    """While holding, one estimate 5 cm off (a phantom: PX4 SIH gave one while the wall
    was silent, and the hold accelerated into the wall after it) moves nothing; eight in
    a row that agree are the wall, and the hold follows them."""
    ctl = make_controller(ACCEL)
    ctl.update(0.0, Measurement(0.0, 0.3, 0.0), None)
    ctl.engage(0.0)
    t, cmd = 0.0, None
    for _ in range(100):                         # steady at the set distance
        t += 0.0232
        cmd = ctl.update(t, Measurement(t, 0.3, None), None)
    steady = cmd.acceleration_m_s2
    t += 0.0232
    phantom = ctl.update(t, Measurement(t, 0.35, None), None)
    assert abs(phantom.acceleration_m_s2 - steady) < 0.05
    for _ in range(3):                           # the same phantom, seen again: no count
        phantom = ctl.update(t + 0.001, Measurement(t, 0.35, None), None)
    for _ in range(3):
        t += 0.0232
        ctl.update(t, Measurement(t, 0.3, None), None)
    cmds = []
    for _ in range(12):                          # the wall is now 10 cm farther
        t += 0.0232
        cmds.append(ctl.update(t, Measurement(t, 0.4, None), None))
    assert all(abs(c.acceleration_m_s2 - steady) < 0.05 for c in cmds[:7])
    assert cmds[-1].acceleration_m_s2 > steady + 0.5       # toward the wall, at last


def test_after_a_gap_an_estimate_off_the_coast_is_not_taken_until_more_come_in_a_row():
    """Holding, the estimator silent for 0.25 s (ten updates), then one estimate 3.5 cm
    from where the filter has the wall (PX4 SIH: one of quality 1, 7 cm off the truth,
    and the filter took it for a retreat and the hold asked for 2 m/s² toward the
    wall): the hold coasts on; estimates in a row bring it back."""
    ctl = make_controller(ACCEL)
    ctl.update(0.0, Measurement(0.0, 0.3, 0.0), None)
    ctl.engage(0.0)
    t, step = 0.0, 0.0232
    for _ in range(100):                         # steady at the set distance
        t += step
        cmd = ctl.update(t, Measurement(t, 0.3, None), None)
    steady, last = cmd.acceleration_m_s2, Measurement(t, 0.3, None)
    for _ in range(5):                           # the estimator silent, 0.25 s
        t += 0.05
        cmd = ctl.update(t, last, None)
        assert cmd.state is HoldState.HOLDING
    t += 0.01
    phantom = Measurement(t, 0.335, None)
    off = ctl.update(t, phantom, None)
    assert off.state is HoldState.COASTING
    assert off.acceleration_m_s2 <= steady + 0.05
    for _ in range(5):                           # the same estimate again, the coast unsurer
        t += 0.05
        off = ctl.update(t, phantom, None)
        assert off.state is not HoldState.HOLDING
        assert off.acceleration_m_s2 is None or off.acceleration_m_s2 <= steady + 0.05
    cmds = []
    for _ in range(wh.RESUME_RUN):
        t += step
        cmds.append(ctl.update(t, Measurement(t, 0.3, None), None))
    assert cmds[-1].state is HoldState.HOLDING
    assert abs(cmds[-1].acceleration_m_s2 - steady) < 0.3
