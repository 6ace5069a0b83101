"""Wall-hold engagement (companion.control.engage): who may fly the vehicle, message by message."""

import math

import pytest

from companion.process.config import CompanionConfig, merge
from companion.control.engage import (HOLD_BACK_OFF_M, MAV_CMD_USER_1, AccelerationSetpoint,
                                     PositionSetpoint, Setpoint, WallHoldSupervisor)
from companion.process.app import setpoint_message
from companion.process.vehicle import VehicleState
from companion.control.wallhold import AUTO_GAINS, RESUME_RUN, HoldState, Measurement, gain
from mavlink_bridge import messages as m

GUIDED, LOITER = 4, 5
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16


def config(**wallhold):
    return merge(CompanionConfig(), {"wallhold": wallhold}) if wallhold else CompanionConfig()


def heartbeat(vehicle, now_s, *, armed=True, mode=GUIDED, autopilot=m.MAV_AUTOPILOT_ARDUPILOTMEGA):
    hb = m.Heartbeat(type=m.MAV_TYPE_QUADROTOR, autopilot=autopilot,
                     base_mode=m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                     | (m.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0),
                     custom_mode=mode, system_status=m.MAV_STATE_ACTIVE)
    return vehicle.on_message(m.Received(hb, 1, 1, now_s), now_s)


def motion(vehicle, now_s, vx=0.0, position=(0.0, 0.0, 0.0)):
    vehicle.on_message(m.Received(m.LocalPositionNed(int(now_s * 1000), *position, vx, 0, 0), 1,
                                  1, now_s), now_s)
    vehicle.on_message(m.Received(m.Attitude(int(now_s * 1000), 0, 0, 0.0, 0, 0, 0), 1, 1,
                                  now_s), now_s)


@pytest.fixture
def setup():
    cfg = config()
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0)
    motion(vehicle, 0.0)
    return WallHoldSupervisor(cfg), vehicle


def user1(sup, vehicle, now_s, enable, distance=0.0, fresh=True):
    return sup.on_user_command((enable, distance, 0, 0, 0, 0, 0), now_s, vehicle, fresh)


def test_user1_accepted_engages_and_changes_the_set_distance(setup):
    sup, vehicle = setup
    reply = user1(sup, vehicle, 0.0, 1, 0.4)
    assert reply.result == m.MAV_RESULT_ACCEPTED and sup.engaged
    assert sup.controller.distance_m == pytest.approx(0.4)
    reply = user1(sup, vehicle, 0.1, 1, 0.3)
    assert reply.result == m.MAV_RESULT_ACCEPTED and sup.controller.distance_m == pytest.approx(0.3)
    assert "0.30" in reply.text
    reply = user1(sup, vehicle, 0.2, 0)
    assert reply.result == m.MAV_RESULT_ACCEPTED and not sup.engaged


@pytest.mark.parametrize("params, result, words", [
    ((1, 0.01), m.MAV_RESULT_DENIED, "refused"),       # inside the sensor's minimum
    ((1, 5.0), m.MAV_RESULT_DENIED, "refused"),        # beyond the sensor's range
    ((1, 0.15), m.MAV_RESULT_DENIED, "refused"),       # inside min_safe_m (0.2)
    ((2, 0.4), m.MAV_RESULT_DENIED, "param1"),
])
def test_user1_denied_with_a_reason(setup, params, result, words):
    sup, vehicle = setup
    reply = user1(sup, vehicle, 0.0, *params)
    assert reply.result == result and words in reply.text and reply.warning
    assert not sup.engaged
    assert len(reply.text) <= 45


def test_user1_temporarily_rejected_when_not_in_guided_or_without_a_wall(setup):
    sup, vehicle = setup
    reply = user1(sup, vehicle, 0.0, 1, 0.4, fresh=False)
    assert reply.result == m.MAV_RESULT_TEMPORARILY_REJECTED and "no wall" in reply.text
    heartbeat(vehicle, 0.5, mode=LOITER)
    reply = user1(sup, vehicle, 0.5, 1, 0.4)
    assert reply.result == m.MAV_RESULT_TEMPORARILY_REJECTED and "GUIDED" in reply.text
    heartbeat(vehicle, 1.0, armed=False, mode=GUIDED)
    assert user1(sup, vehicle, 1.0, 1, 0.4).result == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert not sup.engaged


def test_px4_a_request_streams_zero_setpoints_until_offboard_is_selected():
    """PX4 enters OFFBOARD only while setpoints stream: an accepted request in POSCTL
    streams zero velocity; OFFBOARD engages; leaving it ends everything."""
    cfg = config()
    vehicle = VehicleState(cfg)
    sup = WallHoldSupervisor(cfg)
    heartbeat(vehicle, 0.0, armed=False, mode=PX4_POSCTL, autopilot=m.MAV_AUTOPILOT_PX4)
    reply = user1(sup, vehicle, 0.0, 1, 0.4)
    assert reply.result == m.MAV_RESULT_TEMPORARILY_REJECTED and "OFFBOARD" in reply.text
    assert sup.step(0.0, vehicle, Measurement(0.0, 0.5, 0.0), None).setpoint is None
    heartbeat(vehicle, 0.5, mode=PX4_POSCTL, autopilot=m.MAV_AUTOPILOT_PX4)
    motion(vehicle, 0.5)
    reply = user1(sup, vehicle, 0.5, 1, 0.4)
    assert reply.result == m.MAV_RESULT_ACCEPTED and "select OFFBOARD" in reply.text
    assert not sup.engaged
    outs = run(sup, vehicle, 0.5, 1.5)
    zeros = [o.setpoint for t, o in outs if o.setpoint is not None]
    assert len(zeros) == pytest.approx(20, abs=2)               # rate_hz, before OFFBOARD
    assert all((sp.vx_m_s, sp.vy_m_s, sp.vz_m_s) == (0.0, 0.0, 0.0) for sp in zeros)
    heartbeat(vehicle, 1.5, mode=PX4_OFFBOARD, autopilot=m.MAV_AUTOPILOT_PX4)
    assert vehicle.mode_name() == "OFFBOARD"
    outs = run(sup, vehicle, 1.5, 2.5)
    assert sup.engaged and sup.controller.distance_m == pytest.approx(0.4)
    # Held with acceleration setpoints (PX4's default): toward the wall (north, yaw 0).
    assert max(o.setpoint.north_m_s2 for t, o in outs
               if isinstance(o.setpoint, AccelerationSetpoint)) > 0.0
    heartbeat(vehicle, 2.5, mode=PX4_POSCTL, autopilot=m.MAV_AUTOPILOT_PX4)
    outs = run(sup, vehicle, 2.5, 3.5)
    assert not sup.engaged and all(o.setpoint is None for t, o in outs)


def test_px4_armed_without_a_wall_is_refused_for_the_wall_not_the_mode():
    """PX4 armed in POSCTL is where a request is accepted (hold ready): when it is
    refused there, the reason is the missing wall, not the mode."""
    cfg = config()
    vehicle = VehicleState(cfg)
    sup = WallHoldSupervisor(cfg)
    heartbeat(vehicle, 0.0, mode=PX4_POSCTL, autopilot=m.MAV_AUTOPILOT_PX4)
    reply = user1(sup, vehicle, 0.0, 1, 0.4, fresh=False)
    assert reply.result == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert reply.text == "hold refused: no wall measured", reply.text
    assert not sup.requested and not sup.engaged


def test_ardupilot_never_streams_before_guided():
    cfg = config(engage=True)
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0, mode=LOITER)
    motion(vehicle, 0.0)
    sup = WallHoldSupervisor(cfg)
    outs = run(sup, vehicle, 0.0, 1.0)
    assert sup.requested and all(o.setpoint is None for t, o in outs)


def run(sup, vehicle, t0, t1, distance_m=0.5, step_s=0.0232, fault=None, measured=True,
        position=lambda t: (0.0, 0.0, 0.0)):
    """Step the supervisor as the companion loop does (once per audio block)."""
    outs = []
    t = t0
    while t < t1 - 1e-9:
        if measured:
            sup._m = Measurement(t, distance_m, 0.0)
        motion(vehicle, t, position=position(t))
        vehicle._last_heartbeat_s = t       # the autopilot is alive
        outs.append((t, sup.step(t, vehicle, getattr(sup, "_m", None), fault)))
        t += step_s
    return outs


def test_setpoints_at_the_configured_rate_while_holding(setup):
    sup, vehicle = setup
    user1(sup, vehicle, 0.0, 1, 0.4)
    outs = run(sup, vehicle, 0.0, 10.0)
    times = [t for t, o in outs if o.setpoint is not None]
    rate_hz = (len(times) - 1) / (times[-1] - times[0])
    assert rate_hz == pytest.approx(sup.config.wallhold.rate_hz, rel=0.05)
    # Too far (0.5 m for 0.4 m): toward the wall, along body x for a forward sensor.
    sp = [o.setpoint for t, o in outs if o.setpoint is not None][5]
    assert sp.vx_m_s > 0 and sp.vy_m_s == 0 and sp.vz_m_s == 0


def test_a_downward_sensor_commands_along_body_z():
    cfg = merge(CompanionConfig(), {"sensor": {"orientation": 25}})
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0)
    motion(vehicle, 0.0)
    sup = WallHoldSupervisor(cfg)
    user1(sup, vehicle, 0.0, 1, 0.4)
    outs = run(sup, vehicle, 0.0, 1.0)
    sp = [o.setpoint for t, o in outs if o.setpoint is not None][-1]
    assert sp.vz_m_s > 0 and sp.vx_m_s == 0      # down (toward the floor) is +z in FRD


def test_mode_change_disengages_at_once_and_does_not_re_engage(setup):
    sup, vehicle = setup
    user1(sup, vehicle, 0.0, 1, 0.4)
    run(sup, vehicle, 0.0, 2.0)
    heartbeat(vehicle, 2.0, mode=LOITER)
    out = sup.step(2.0, vehicle, Measurement(2.0, 0.5, 0.0), None)
    assert out.setpoint is None and not sup.engaged
    assert any("LOITER" in text for text, warning in out.texts)
    heartbeat(vehicle, 3.0, mode=GUIDED)          # back in GUIDED: still off
    outs = run(sup, vehicle, 3.0, 5.0)
    assert all(o.setpoint is None for t, o in outs) and not sup.engaged


def test_disarm_disengages(setup):
    sup, vehicle = setup
    user1(sup, vehicle, 0.0, 1, 0.4)
    run(sup, vehicle, 0.0, 1.0)
    heartbeat(vehicle, 1.0, armed=False)
    assert sup.step(1.0, vehicle, Measurement(1.0, 0.5, 0.0), None).setpoint is None
    assert not sup.engaged


def test_standing_request_engages_once_when_guided():
    cfg = config(engage=True, distance_m=0.45)
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0, mode=LOITER)
    sup = WallHoldSupervisor(cfg)
    assert sup.wants_motion
    assert sup.step(0.0, vehicle, Measurement(0.0, 0.5, 0.0), None).setpoint is None
    heartbeat(vehicle, 1.0, mode=GUIDED)
    motion(vehicle, 1.0)
    out = sup.step(1.0, vehicle, Measurement(1.0, 0.5, 0.0), None)
    assert sup.engaged and out.setpoint is not None
    assert sup.controller.distance_m == pytest.approx(0.45)
    heartbeat(vehicle, 2.0, mode=LOITER)
    sup.step(2.0, vehicle, Measurement(2.0, 0.5, 0.0), None)
    heartbeat(vehicle, 3.0, mode=GUIDED)
    sup.step(3.0, vehicle, Measurement(3.0, 0.5, 0.0), None)
    assert not sup.engaged                           # the request was used up


def test_lost_estimate_holds_on_odometry_then_brakes_then_stops(setup):
    """The autopilot's local position is known (LOCAL_POSITION_NED) and the wall still:
    the hold goes on for coast_s on the fused distance, then zero velocity for brake_s,
    then nothing."""
    sup, vehicle = setup
    user1(sup, vehicle, 0.0, 1, 0.4)
    outs = run(sup, vehicle, 0.0, 2.0)
    last_good = outs[-1][0]
    w = sup.config.wallhold
    outs = run(sup, vehicle, 2.0, 6.0, measured=False)
    states = [(t, o.command.state) for t, o in outs if o.command is not None]
    coasting = [t for t, state in states if state is HoldState.COASTING]
    assert coasting and coasting[0] - last_good <= w.lost_timeout_s + 0.03
    # coast_s counts from the last estimate (the odometry's uncertainty reaches
    # coast_std_m at about the same time with the defaults).
    assert coasting[-1] - last_good == pytest.approx(w.coast_s, abs=0.05)
    texts = [text for _, o in outs for text, _ in o.texts]
    assert "estimate lost: holding on odometry" in texts
    assert "odometry no longer trusted: braking" in texts
    sent = [(t, o.setpoint.vx_m_s) for t, o in outs if o.setpoint is not None]
    # While coasting it still holds (the fused distance is 0.5 m for 0.4 m: toward).
    assert all(v > 0.0 for t, v in sent if t <= coasting[-1])
    zero = [t for t, v in sent if v == 0.0]
    assert zero and zero[0] > coasting[-1]
    assert sent[-1][0] - last_good <= w.coast_s + w.brake_s + 1.0 / w.rate_hz + 0.03
    assert all(v == 0.0 for t, v in sent if t >= zero[0])


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_after_the_brake_px4_is_told_to_hold_its_position_ardupilot_nothing(autopilot):
    """PX4 leaves OFFBOARD a second after the last setpoint and flies its offboard-loss
    failsafe (Return): after the brake it is sent the local position where the brake
    ended, HOLD_BACK_OFF_M back from the wall, at rate_hz, until the estimate is back. ArduPilot is sent nothing (its guided
    timeout holds the vehicle, in GUIDED)."""
    px4 = autopilot == "px4"
    cfg = config()
    w = cfg.wallhold
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0, mode=PX4_OFFBOARD if px4 else GUIDED,
              autopilot=m.MAV_AUTOPILOT_PX4 if px4 else m.MAV_AUTOPILOT_ARDUPILOTMEGA)
    sup = WallHoldSupervisor(cfg)

    def drifting(t):          # the vehicle creeps north: the hold keeps the brake's end
        return (1.5 + 0.02 * t, -2.0, -2.5)

    def held_at(t):           # ... HOLD_BACK_OFF_M back from it (heading 0, facing north)
        north, east, down = drifting(t)
        return PositionSetpoint(north - HOLD_BACK_OFF_M, east, down)

    run(sup, vehicle, 0.0, 0.1, position=drifting)
    assert user1(sup, vehicle, 0.1, 1, 0.4).result == m.MAV_RESULT_ACCEPTED
    run(sup, vehicle, 0.1, 2.0, position=drifting)
    outs = run(sup, vehicle, 2.0, 8.0, measured=False, position=drifting)
    suspended = [t for t, o in outs if o.command.state is HoldState.SUSPENDED]
    assert suspended and suspended[0] < 8.0 - 2.0
    texts = [text for _, o in outs for text, _ in o.texts]
    after = [(t, o.setpoint) for t, o in outs if t >= suspended[0] and o.setpoint is not None]
    if not px4:
        assert "estimate lost: setpoints stopped" in texts
        assert after == []
    else:
        assert "estimate lost: holding position" in texts
        assert "estimate lost: setpoints stopped" not in texts
        assert after[0][0] == suspended[0]                       # at once, not a period late
        assert all(sp == held_at(suspended[0]) for _, sp in after)
        rate_hz = (len(after) - 1) / (after[-1][0] - after[0][0])
        assert rate_hz == pytest.approx(w.rate_hz, rel=0.1)
        assert 8.0 - after[-1][0] <= 1.0 / w.rate_hz + 0.03     # on to the end
    # The estimate is back: holding setpoints again (PX4's are accelerations),
    # wherever the vehicle is.
    outs = run(sup, vehicle, 8.0, 9.0, position=drifting)
    # (Once wallhold.RESUME_RUN estimates came in a row: until then PX4 holds on.)
    back = [i for i, (_, o) in enumerate(outs) if o.command.state is HoldState.HOLDING]
    assert back and back[0] == RESUME_RUN - 1
    sent = [o.setpoint for _, o in outs[back[0]:] if o.setpoint is not None]
    assert sent and all(isinstance(sp, AccelerationSetpoint if px4 else Setpoint) for sp in sent)
    assert any(text.startswith("estimate back") for _, o in outs for text, _ in o.texts)
    # And a second loss holds where that brake ends, not at the first one's position.
    outs = run(sup, vehicle, 9.0, 15.0, measured=False, position=drifting)
    held = {o.setpoint for _, o in outs if isinstance(o.setpoint, PositionSetpoint)}
    assert held == ({held_at(min(t for t, o in outs if o.command.state
                                 is HoldState.SUSPENDED))} if px4 else set())


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_px4_s_rate_hint_is_its_position_s_rate_whatever_the_acoustic_rate_says(autopilot):
    """PX4 (odometry "velocity"): the EKF velocity 0.3 m/s off the truth, the local
    position true. The rate hint follows the position's rate, also when the acoustic
    estimate's rate says otherwise: no loop through the estimator's own speed (on PX4
    SIH the hint made with wall-hold's bias estimate ran the tracked speed away).
    ArduCopter (odometry "position"): the velocity as measured."""
    px4 = autopilot == "px4"
    cfg = config()
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0, mode=PX4_OFFBOARD if px4 else GUIDED,
              autopilot=m.MAV_AUTOPILOT_PX4 if px4 else m.MAV_AUTOPILOT_ARDUPILOTMEGA)
    sup = WallHoldSupervisor(cfg)
    sup.step(0.0, vehicle, None, None)
    bias_m_s = 0.3

    def true_v(t):                 # toward the wall (north), speeding up and back
        return 0.1 + 0.1 * math.sin(t)

    def true_north(t):
        return 0.1 * t + 0.1 * (1.0 - math.cos(t))

    hints = []
    t, distance = 0.0, 0.8
    while t < 6.0:
        vehicle.on_message(m.Received(m.LocalPositionNed(int(t * 1000), true_north(t), 0.0, -2.0,
                                                          true_v(t) + bias_m_s, 0, 0), 1, 1, t), t)
        vehicle.on_message(m.Received(m.Attitude(int(t * 1000), 0, 0, 0.0, 0, 0, 0), 1, 1, t), t)
        vehicle._last_heartbeat_s = t
        hints.append((t, sup.velocity_toward(t, vehicle)))
        if t > 0.5 and not sup.engaged:
            assert user1(sup, vehicle, t, 1, 0.4).result == m.MAV_RESULT_ACCEPTED
        # The acoustic estimate says the wall recedes at 0.5 m/s: nonsense, on purpose.
        distance -= 0.0232 * true_v(t)
        sup.step(t, vehicle, Measurement(t, distance, +0.5), None)
        t += 0.0232
    late = [(t, h) for t, h in hints if t > 1.0]
    if px4:
        err = [h - true_v(t) for t, h in late]
        # Within a few cm/s of the truth (the lag of a 0.5 s mean of an acceleration
        # of at most 0.1 m/s^2), never the biased velocity nor the acoustic rate.
        assert max(abs(e) for e in err) < 0.03, max(err, key=abs)
    else:
        assert all(h == pytest.approx(true_v(t) + bias_m_s) for t, h in late)


def test_a_position_setpoint_goes_out_as_a_local_ned_position_holding_the_heading():
    """What PX4 is sent after the brake: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED
    with x, y, z and yaw rate 0 used, velocity, acceleration and yaw ignored."""
    msg = setpoint_message(PositionSetpoint(1.5, -2.0, -2.5), 1234, 1, 1)
    assert (msg.coordinate_frame, msg.x_m, msg.y_m, msg.z_m) == (m.MAV_FRAME_LOCAL_NED, 1.5, -2.0, -2.5)
    assert msg.type_mask == 0b0101_1111_1000 and msg.yaw_rate_rad_s == 0.0
    vel = setpoint_message(Setpoint(0.1, 0.0, 0.0), 1234, 1, 1)
    assert (vel.coordinate_frame, vel.type_mask, vel.vx_m_s) == (m.MAV_FRAME_BODY_NED, 0x05C7, 0.1)
    # Ignored: velocity (8|16|32), acceleration (64|128|256), yaw (1024); not the yaw rate.
    assert msg.type_mask & 0b0000_0000_0111 == 0 and msg.type_mask & 2048 == 0


def test_lost_estimate_without_coasting_brakes_at_once_then_stops():
    cfg = config(coast_s=0.0)
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0)
    motion(vehicle, 0.0)
    sup = WallHoldSupervisor(cfg)
    user1(sup, vehicle, 0.0, 1, 0.4)
    outs = run(sup, vehicle, 0.0, 2.0)
    last_good = outs[-1][0]
    w = sup.config.wallhold
    outs = run(sup, vehicle, 2.0, 5.0, measured=False)
    sent = [(t, o.setpoint.vx_m_s) for t, o in outs if o.setpoint is not None]
    zero = [t for t, v in sent if v == 0.0]
    # Braking starts lost_timeout_s after the last estimate (within a step of the loop,
    # 23 ms), not after coasting: the hold went on until then.
    assert zero and w.lost_timeout_s - 0.03 <= zero[0] - last_good <= w.lost_timeout_s + 0.03
    assert all(v > 0.0 for t, v in sent if t < zero[0])
    assert sent[-1][0] - last_good <= w.lost_timeout_s + w.brake_s + 1.0 / w.rate_hz + 0.03
    assert all(v == 0.0 for t, v in sent if t >= zero[0])


def test_audio_fault_brakes_at_once(setup):
    sup, vehicle = setup
    user1(sup, vehicle, 0.0, 1, 0.4)
    run(sup, vehicle, 0.0, 1.0)
    out = sup.step(1.0, vehicle, Measurement(1.0, 0.5, 0.0), "audio lost")
    assert out.setpoint is not None and out.setpoint.vx_m_s == 0.0
    assert sup.controller.state is HoldState.BRAKING
    assert any("audio lost" in text for text, warning in out.texts)


def test_autopilot_lost_disengages(setup):
    sup, vehicle = setup
    user1(sup, vehicle, 0.0, 1, 0.4)
    run(sup, vehicle, 0.0, 1.0)
    now = 1.0 + sup.config.link.autopilot_timeout_s + 0.1
    out = sup.step(now, vehicle, Measurement(now, 0.5, 0.0), None)
    assert out.setpoint is None and not sup.engaged


def test_user1_constant_is_mavlinks():
    assert MAV_CMD_USER_1 == m.MAV_CMD_USER_1 == 31010
    assert math.isfinite(CompanionConfig().wallhold.distance_m)


@pytest.mark.parametrize("autopilot, given, used", [
    (m.MAV_AUTOPILOT_ARDUPILOTMEGA, "auto", "position"),
    (m.MAV_AUTOPILOT_PX4, "auto", "velocity"),
    (m.MAV_AUTOPILOT_PX4, "position", "position"),
    (m.MAV_AUTOPILOT_ARDUPILOTMEGA, "velocity", "velocity"),
])
def test_odometry_auto_follows_the_autopilot_the_heartbeat_names(autopilot, given, used):
    """PX4 OFFBOARD flies velocity setpoints on its EKF velocity, ArduCopter GUIDED on a
    position target: "auto" (the default) takes the heartbeat's word; a setting given
    is kept."""
    cfg = config(odometry=given) if given != "auto" else config()
    assert cfg.wallhold.odometry == given
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0, autopilot=autopilot, mode=PX4_OFFBOARD
              if autopilot == m.MAV_AUTOPILOT_PX4 else GUIDED)
    sup = WallHoldSupervisor(cfg)
    sup.step(0.0, vehicle, None, None)
    assert sup.controller.config.odometry == used
    # The default gains follow it: no integral where a position target integrates.
    expected = AUTO_GAINS[used]
    assert expected["ki_1_s2"] == (0.0 if used == "position" else 1.5)
    assert {name: gain(sup.controller.config, name) for name in expected} == expected
    # A new configuration (a PARAM_SET) keeps the resolution.
    sup.set_config(cfg)
    assert sup.controller.config.odometry == used
    assert {name: gain(sup.controller.config, name) for name in expected} == expected


# ------------------------------------------------------------------ acceleration setpoints
def _px4_accel(orientation=0, yaw_rad=0.0, v_ned=(0.0, 0.0, 0.0)):
    cfg = merge(CompanionConfig(), {"wallhold": {"controller": "acceleration"},
                                    "sensor": {"orientation": orientation}})
    vehicle = VehicleState(cfg)
    heartbeat(vehicle, 0.0, mode=PX4_OFFBOARD, autopilot=m.MAV_AUTOPILOT_PX4)

    def moving(t):
        vehicle.on_message(m.Received(m.LocalPositionNed(int(t * 1000), 0, 0, 0, *v_ned), 1, 1,
                                      t), t)
        vehicle.on_message(m.Received(m.Attitude(int(t * 1000), 0, 0, yaw_rad, 0, 0, 0), 1, 1,
                                      t), t)
        vehicle._last_heartbeat_s = t
    return WallHoldSupervisor(cfg), vehicle, moving


@pytest.mark.parametrize("orientation, yaw_deg", [(0, 0.0), (0, 90.0), (0, -30.0), (2, 0.0),
                                                  (4, 45.0)])
def test_an_acceleration_goes_out_along_the_sensor_axis_in_the_local_frame(orientation, yaw_deg):
    """Too far from the wall: an acceleration toward it, along the sensor's axis turned
    by the heading into north/east, and a zero vertical velocity."""
    yaw = math.radians(yaw_deg)
    sup, vehicle, moving = _px4_accel(orientation, yaw)
    moving(0.0)
    user1(sup, vehicle, 0.0, 1, 0.3)
    out = None
    for i in range(10):
        t = i * 0.05
        moving(t)
        out = sup.step(t, vehicle, Measurement(t, 0.5, 0.0), None)
    sp = out.setpoint
    assert isinstance(sp, AccelerationSetpoint) and out.command.acceleration_m_s2 > 0.0
    ax = {0: (1, 0), 2: (0, 1), 4: (-1, 0)}[orientation]
    want_n = math.cos(yaw) * ax[0] - math.sin(yaw) * ax[1]
    want_e = math.sin(yaw) * ax[0] + math.cos(yaw) * ax[1]
    a = out.command.acceleration_m_s2
    assert (sp.north_m_s2, sp.east_m_s2) == (pytest.approx(a * want_n, abs=1e-9),
                                             pytest.approx(a * want_e, abs=1e-9))
    assert sp.vz_m_s == 0.0
    msg = setpoint_message(sp, 1234, 1, 1)
    # LOCAL_NED; used: vz, afx, afy, yaw rate (0); ignored: x y z (1|2|4), vx vy (8|16),
    # afz (256), yaw (1024).
    assert (msg.coordinate_frame, msg.type_mask) == (m.MAV_FRAME_LOCAL_NED, 0x051F)
    assert (msg.afx, msg.afy, msg.vz_m_s, msg.yaw_rate_rad_s) == (sp.north_m_s2, sp.east_m_s2,
                                                                  0.0, 0.0)


def test_the_motion_across_the_axis_is_damped_and_without_a_heading_the_brake_goes_out():
    from companion.control.engage import LATERAL_DAMPING_1_S
    sup, vehicle, moving = _px4_accel(0, 0.0, v_ned=(0.0, 0.2, 0.0))    # drifting east
    moving(0.0)
    user1(sup, vehicle, 0.0, 1, 0.3)
    for i in range(10):
        t = i * 0.05
        moving(t)
        out = sup.step(t, vehicle, Measurement(t, 0.3, 0.0), None)
    assert isinstance(out.setpoint, AccelerationSetpoint)
    assert out.setpoint.east_m_s2 == pytest.approx(-LATERAL_DAMPING_1_S * 0.2)
    # No ATTITUDE for longer than it stays fresh: the frame is unknown, a zero velocity.
    t = 0.5
    vehicle.on_message(m.Received(m.LocalPositionNed(500, 0, 0, 0, 0, 0.2, 0), 1, 1, t), t)
    vehicle._last_heartbeat_s = 30.0
    vehicle.on_message(m.Received(m.LocalPositionNed(30000, 0, 0, 0, 0, 0.2, 0), 1, 1, 30.0), 30.0)
    outs = [sup.step(30.0 + i * 0.05, vehicle, Measurement(30.0 + i * 0.05, 0.3, 0.0), None)
            for i in range(3)]
    assert any(isinstance(o.setpoint, Setpoint) and o.setpoint == Setpoint(0.0, 0.0, 0.0)
               for o in outs)


@pytest.mark.parametrize("setting, autopilot, kind", [
    ("default", m.MAV_AUTOPILOT_PX4, "AccelerationController"),
    ("default", m.MAV_AUTOPILOT_ARDUPILOTMEGA, "WallHoldController"),
    ("velocity", m.MAV_AUTOPILOT_PX4, "WallHoldController"),
    ("acceleration", m.MAV_AUTOPILOT_ARDUPILOTMEGA, "AccelerationController"),
    ("paper", m.MAV_AUTOPILOT_PX4, "PaperServoController")])
def test_the_default_controller_follows_the_autopilot_and_a_set_one_is_kept(setting, autopilot,
                                                                           kind):
    cfg = config(controller=setting, distance_m=0.45)
    vehicle = VehicleState(cfg)
    sup = WallHoldSupervisor(cfg)
    user_distance = 0.35
    sup.controller.set_distance(user_distance)      # a distance asked for before the heartbeat
    heartbeat(vehicle, 0.0, autopilot=autopilot,
              mode=PX4_OFFBOARD if autopilot == m.MAV_AUTOPILOT_PX4 else GUIDED)
    motion(vehicle, 0.0)
    sup.step(0.0, vehicle, None, None)
    assert type(sup.controller).__name__ == kind
    assert sup.controller.distance_m == pytest.approx(user_distance)


def test_acceleration_setpoints_are_for_a_sideways_sensor_only():
    from companion.errors import ConfigError
    with pytest.raises(ConfigError, match="wallhold.controller = \"acceleration\" needs a sideways"):
        merge(CompanionConfig(), {"wallhold": {"controller": "acceleration"},
                                  "sensor": {"orientation": 25}})
    # The default on PX4 with a downward sensor: velocity setpoints (vz), as before.
    cfg = merge(CompanionConfig(), {"sensor": {"orientation": 25}})
    vehicle = VehicleState(cfg)
    sup = WallHoldSupervisor(cfg)
    heartbeat(vehicle, 0.0, autopilot=m.MAV_AUTOPILOT_PX4, mode=PX4_OFFBOARD)
    motion(vehicle, 0.0)
    sup.step(0.0, vehicle, None, None)
    assert type(sup.controller).__name__ == "WallHoldController"
