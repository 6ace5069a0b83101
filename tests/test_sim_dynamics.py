"""sim.dynamics (the simulated copter's motion) and the sim process's closed-loop options.

The pure part steps :class:`sim.dynamics.MultirotorDynamics` and checks the velocity
loop, wind, throttle and history against what the model promises. The process part
runs ``python -m sim`` over real UDP (sped up) and flies it like a companion would:
velocity setpoints, DISTANCE_SENSOR readings, and the ``--truth`` NAMED_VALUE_FLOAT
stream as ground truth.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import stop_process

from mavlink_bridge import messages as mm
from mavlink_bridge import open_link
from mavlink_bridge.messages import (CommandAck, CommandLong, DistanceSensor, Heartbeat, LocalPositionNed,
                                     NamedValueFloat, SetPositionTargetLocalNed)
from sim.dynamics import (AVOID_BACKUP_SPEED_M_S, GRAVITY_M_S2, DynamicsParams, Gust, MultirotorDynamics,
                          duty_factor, gust_wind_m_s, simple_avoidance, sqrt_controller)

ROOT = Path(__file__).resolve().parents[1]
DT_S = 0.005
#: Velocity + yaw rate (0) in the body frame, what the companion's wall-hold sends.
VELOCITY_YAW_RATE_MASK = 0x05C7
VELOCITY_NO_YAW_MASK = 0x0DC7


def fly(dyn: MultirotorDynamics, until_s: float, every_s: float = DT_S) -> list:
    """Step to ``until_s`` every ``every_s`` and return the states."""
    states = []
    t = dyn.t_s
    while t < until_s - 1e-12:
        t = min(t + every_s, until_s)
        states.append(dyn.step(t))
    return states


def take_off(params: DynamicsParams = DynamicsParams(), seed: int = 0, **kw) -> MultirotorDynamics:
    dyn = MultirotorDynamics(params, seed=seed, **kw)
    dyn.set_flying(0.0, True)
    return dyn


# ------------------------------------------------------------------- velocity loop


@pytest.mark.parametrize("target_m_s", [0.3, 1.0, 3.0])
def test_step_response_is_first_order_ish_and_never_exceeds_the_acceleration_limit(target_m_s):
    accel_max = 2.5
    dyn = take_off(DynamicsParams(accel_max_m_s2=accel_max))
    dyn.set_target_velocity(0.0, target_m_s, 0.0)
    states = fly(dyn, 12.0)
    t = np.array([s.t_s for s in states])
    v = np.array([s.velocity_m_s[0] for s in states])
    commanded = np.array([math.hypot(*s.accel_m_s2) for s in states])
    net_accel = np.diff(np.concatenate([[0.0], v])) / DT_S
    assert np.all(commanded <= accel_max + 1e-9)
    assert np.all(np.abs(net_accel) <= accel_max + 1e-9)
    t63 = t[np.argmax(v >= 0.632 * target_m_s)]
    # tau 0.5 s behind a target shaped at 2.5 m/s² (which takes target / 2.5 s to get there).
    assert 0.4 <= t63 <= 0.5 + target_m_s / accel_max
    rising = v[t <= t63]
    assert np.all(np.diff(rising) >= 0)
    assert v.max() <= 1.12 * target_m_s                    # the I term overshoots a little
    assert abs(v[-1] - target_m_s) < 0.02 * target_m_s     # and takes it out (slowly: a pole at 0.3 /s)
    assert abs(states[-1].position_m[1]) < 1e-12 and abs(states[-1].velocity_m_s[1]) < 1e-12


def test_steady_wind_deflects_the_vehicle_and_the_pi_loop_rejects_it():
    gust = Gust(start_s=1.0, speed_m_s=3.0, duration_s=25.0)
    runs = {}
    for name, ki in (("pi", 0.5), ("p", 0.0)):
        dyn = take_off(DynamicsParams(gusts=(gust,), velocity_i_1_s2=ki))
        runs[name] = fly(dyn, 30.0, every_s=0.05)
    pi = {round(s.t_s, 3): s for s in runs["pi"]}
    p_only = {round(s.t_s, 3): s for s in runs["p"]}
    assert pi[1.0].position_m[0] == 0.0
    assert max(s.velocity_m_s[0] for s in runs["pi"]) > 0.2       # pushed toward the wall ...
    assert pi[25.0].position_m[0] > 0.3
    assert abs(pi[25.0].velocity_m_s[0]) < 0.02                   # ... then holds still again
    # Without the integrator the drag leaves a steady error k w tau = 0.4/1.2 * 3 * 0.5 m/s.
    assert p_only[25.0].velocity_m_s[0] == pytest.approx(0.5, rel=0.02)
    # Holding against the wind takes thrust: a_h = k w = 1 m/s² (rpm exponent 0.5: factor T / mg).
    assert pi[25.0].accel_m_s2[0] == pytest.approx(-1.0, rel=0.02)
    assert pi[25.0].duty_factor == pytest.approx(math.hypot(GRAVITY_M_S2, 1.0) / GRAVITY_M_S2, rel=1e-3)
    assert pi[25.0].wind_m_s[0] == pytest.approx(3.0)
    assert min(s.velocity_m_s[0] for s in runs["pi"] if s.t_s > 26.0) < -0.2   # the gust ends: drifts back


def test_gusts_have_raised_cosine_edges():
    g = Gust(2.0, 4.0, 1.0)
    t = np.array([1.9, 2.0, 2.15, 2.3, 2.5, 2.7, 2.85, 3.0, 3.1])
    assert np.allclose(gust_wind_m_s([g], t), [0, 0, 2.0, 4.0, 4.0, 4.0, 2.0, 0, 0])
    short = Gust(0.0, 1.0, 0.2)                                   # edges shrink to half the duration
    assert np.allclose(gust_wind_m_s([short], [0.05, 0.1, 0.15]), [0.5, 1.0, 0.5])
    assert np.allclose(gust_wind_m_s([g, Gust(2.5, -1.0, 2.0)], [2.5, 2.8]), [4.0, 3.0 - 1.0])
    with pytest.raises(ValueError):
        Gust(1.0, 2.0, 0.0)


def test_turbulence_is_ou_with_the_requested_std_and_correlation():
    sigma, corr_s, every_s = 0.5, 1.0, 0.05
    dyn = MultirotorDynamics(DynamicsParams(turbulence_m_s=sigma, turbulence_correlation_s=corr_s), seed=3)
    w = np.array([s.wind_m_s for s in fly(dyn, 600.0, every_s)])      # on the ground: cheap
    for axis in (0, 1):
        x = w[:, axis] - w[:, axis].mean()
        assert np.std(x) == pytest.approx(sigma, rel=0.15)
        lag = int(round(corr_s / every_s))
        rho = np.dot(x[:-lag], x[lag:]) / np.dot(x, x)
        assert rho == pytest.approx(math.exp(-1.0), abs=0.12)
        rho_short = np.dot(x[:-1], x[1:]) / np.dot(x, x)
        assert rho_short == pytest.approx(math.exp(-every_s / corr_s), abs=0.02)
    assert abs(np.corrcoef(w[:, 0], w[:, 1])[0, 1]) < 0.15             # independent axes
    still = MultirotorDynamics(DynamicsParams(turbulence_m_s=0.0))
    assert all(s.wind_m_s == (0.0, 0.0) for s in fly(still, 5.0, 0.1))


def test_turbulence_moves_a_hovering_vehicle_a_little():
    dyn = take_off(DynamicsParams(turbulence_m_s=0.5), seed=5)
    states = fly(dyn, 60.0, 0.05)
    v = np.array([s.velocity_m_s[0] for s in states])
    assert 0.01 < np.std(v) < 0.3
    assert np.std([s.duty_factor for s in states]) > 0


# ------------------------------------------------------------------------ throttle


def test_duty_factor_is_one_in_still_hover_and_rises_with_acceleration():
    dyn = take_off()
    assert all(s.duty_factor == 1.0 for s in fly(dyn, 2.0))
    peaks = {}
    for target in (0.3, 1.0, 3.0):
        dyn = take_off()
        dyn.set_target_velocity(0.0, target, 0.0)
        states = fly(dyn, 3.0)
        peaks[target] = max(s.duty_factor for s in states)
        for s in states:
            assert s.duty_factor == pytest.approx(duty_factor(math.hypot(*s.accel_m_s2), 0.5))
    assert 1.0 < peaks[0.3] < peaks[1.0] < peaks[3.0] <= duty_factor(2.5, 0.5) + 1e-12
    # thrust T = m sqrt(g² + a²), thrust ~ rpm², rpm ~ duty ** e  =>  duty ~ (T / mg) ** (1 / 2e)
    assert duty_factor(GRAVITY_M_S2, 0.5) == pytest.approx(math.sqrt(2.0))
    assert duty_factor(GRAVITY_M_S2, 1.0) == pytest.approx(2.0 ** 0.25)
    assert duty_factor(0.0, 0.7) == 1.0


def test_on_the_ground_nothing_moves():
    dyn = MultirotorDynamics(DynamicsParams(gusts=(Gust(0.0, 5.0, 10.0),)))
    dyn.set_target_velocity(0.0, 1.0, 0.0)
    states = fly(dyn, 2.0)
    assert all(s.velocity_m_s == (0.0, 0.0) and s.duty_factor == 1.0 for s in states)
    dyn.set_flying(2.0, True)
    dyn.set_flying(3.0, False)                           # lands again: stops dead
    states = fly(dyn, 4.0)
    assert max(s.velocity_m_s[0] for s in states) > 0.5
    assert states[-1].velocity_m_s == (0.0, 0.0) and not states[-1].flying


# ------------------------------------------------------------- integration, history


def _scenario(dyn: MultirotorDynamics, times_s):
    """Time-stamped inputs, stepping at ``times_s`` in between; states at 0.5 s marks."""
    inputs = [(0.0, "fly"), (0.5, (1.0, -0.5)), (2.0, (0.0, 0.0)), (2.73, (-0.4, 0.2))]
    out = []
    marks = iter(np.arange(0.5, 5.01, 0.5))
    mark = next(marks)
    for t in times_s:
        while inputs and inputs[0][0] <= t:
            t_in, what = inputs.pop(0)
            dyn.step(t_in)                                   # a caller's clock reaches t_in first
            if what == "fly":
                dyn.set_flying(t_in, True)
            else:
                dyn.set_target_velocity(t_in, *what)
        dyn.step(t)
        while mark is not None and t >= mark:
            out.append((mark, dyn.sample(mark)))
            mark = next(marks, None)
    return out, dyn.state


def test_fixed_step_integration_does_not_depend_on_how_often_step_is_called():
    params = DynamicsParams(turbulence_m_s=0.3, gusts=(Gust(1.0, 2.0, 1.5),))
    fine = np.arange(0.0, 5.0001, 0.001)
    rng = np.random.default_rng(0)
    ragged = np.cumsum(rng.uniform(0.0, 0.08, 400))
    ragged = np.concatenate([ragged[ragged < 5.0], [5.0]])
    a_marks, a_state = _scenario(MultirotorDynamics(params, seed=9), fine)
    b_marks, b_state = _scenario(MultirotorDynamics(params, seed=9), ragged)
    assert a_state == b_state
    for (ta, sa), (tb, sb) in zip(a_marks, b_marks):
        assert ta == tb and all(np.allclose(x, y, rtol=0, atol=1e-12) for x, y in zip(sa, sb))
    assert a_state.t_s == pytest.approx(5.0) and a_state.position_m[0] != 0.0
    dyn = MultirotorDynamics(params, seed=9)
    dyn.step(1.0)
    assert dyn.step(0.5).t_s == pytest.approx(1.0)          # never backwards


def test_same_seed_same_flight_other_seed_other_flight():
    params = DynamicsParams(turbulence_m_s=0.4)

    def run(seed):
        dyn = take_off(params, seed=seed)
        dyn.set_target_velocity(1.0, 0.5, 0.0)
        return [s.position_m for s in fly(dyn, 10.0, 0.01)]

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_history_interpolates_extrapolates_a_little_and_forgets_old_states():
    dyn = take_off(DynamicsParams(history_s=2.0))
    dyn.set_target_velocity(0.0, 1.0, 0.0)
    states = fly(dyn, 3.0)
    grid = {round(s.t_s, 6): s for s in states}
    t = np.array([2.5, 2.5025, 2.9975])
    x, vx, f = dyn.sample(t)
    lo, hi = grid[2.5], grid[2.505]
    assert x[0] == pytest.approx(lo.position_m[0]) and vx[0] == pytest.approx(lo.velocity_m_s[0])
    assert x[1] == pytest.approx(0.5 * (lo.position_m[0] + hi.position_m[0]))
    assert f[1] == pytest.approx(0.5 * (lo.duty_factor + hi.duty_factor))
    # After the newest state: extrapolated with its velocity for at most 0.1 s.
    last = states[-1]
    x_ahead, _, f_ahead = dyn.sample(np.array([3.02, 3.5]))
    assert x_ahead[0] == pytest.approx(last.position_m[0] + 0.02 * last.velocity_m_s[0])
    assert x_ahead[1] == pytest.approx(last.position_m[0] + 0.1 * last.velocity_m_s[0])
    assert np.all(f_ahead == last.duty_factor)
    # Older than history_s: the oldest kept state holds.
    x_old, _, _ = dyn.sample(np.array([0.0, 0.5]))
    assert x_old[0] == x_old[1] > 0.3
    assert all(np.ndim(v) == 0 for v in dyn.sample(2.5))


def test_history_can_be_read_while_another_thread_steps():
    dyn = take_off()
    dyn.set_target_velocity(0.0, 1.0, 0.0)
    errors, done = [], threading.Event()

    def reader():
        try:
            while not done.is_set():
                now = dyn.t_s
                x, _, _ = dyn.sample(np.linspace(max(0.0, now - 1.0), now, 256))
                if not np.all(np.diff(x) >= -1e-12):             # moving forward: x never decreases
                    errors.append("x went backwards")
        except Exception as exc:                               # pragma: no cover - reported below
            errors.append(repr(exc))

    th = threading.Thread(target=reader)
    th.start()
    try:
        fly(dyn, 20.0, 0.002)
    finally:
        done.set()
        th.join(5.0)
    assert not errors


def test_the_wall_stops_the_vehicle_and_counts_the_collision():
    dyn = take_off(wall_profile=((0.0, 0.5),))
    dyn.set_target_velocity(0.0, 1.0, 0.0)
    states = fly(dyn, 3.0)
    assert dyn.collisions == 1
    assert dyn.min_wall_distance_m == pytest.approx(0.02)
    assert max(s.position_m[0] for s in states) == pytest.approx(0.48)
    assert states[-1].velocity_m_s[0] == 0.0
    free = take_off()
    fly(free, 1.0)
    assert free.collisions == 0 and free.min_wall_distance_m == math.inf


def test_simple_avoidance_limits_the_approach_and_backs_away_inside_the_margin():
    accel, margin = 2.5, 0.5
    assert simple_avoidance(0.3, 2.0, margin, accel) == (0.3, False)
    assert simple_avoidance(-0.3, 0.6, margin, accel) == (-0.3, False)      # moving away: untouched
    # ArduCopter's get_max_speed with PSC_POSXY_P = 1: linear within accel / kP² of the margin ...
    v, active = simple_avoidance(2.0, 0.6, margin, accel)
    assert active and v == pytest.approx(0.1)
    assert simple_avoidance(9.0, margin + 4.0, margin, accel)[0] == pytest.approx(math.sqrt(2 * accel * 2.75))
    # ... and with kP = 0 the pure square root sqrt(2 a (d - margin)).
    assert simple_avoidance(2.0, 0.6, margin, accel, kp_1_s=0.0)[0] == pytest.approx(math.sqrt(2 * accel * 0.1))
    # Inside the margin: back away whatever the request, at most AVOID_BACKUP_SPD.
    assert simple_avoidance(0.3, 0.2, margin, accel) == (pytest.approx(-0.3), True)
    assert simple_avoidance(0.0, 0.1, 1.0, accel) == (-AVOID_BACKUP_SPEED_M_S, True)
    assert simple_avoidance(0.0, 0.2, margin, accel, kp_1_s=0.0) == (-AVOID_BACKUP_SPEED_M_S, True)
    assert simple_avoidance(-1.0, 0.2, margin, accel) == (-1.0, False)      # already backing faster
    # The square-root controller's two branches meet with the same value and slope.
    lin = accel / 1.0 ** 2
    assert sqrt_controller(lin, 1.0, accel) == pytest.approx(sqrt_controller(lin + 1e-9, 1.0, accel))
    assert sqrt_controller(-3.0, 1.0, accel) == -sqrt_controller(3.0, 1.0, accel)
    d = 1e-6
    slope = (sqrt_controller(lin + d, 1.0, accel) - sqrt_controller(lin, 1.0, accel)) / d
    assert slope == pytest.approx(1.0, rel=1e-3)


def test_avoidance_with_the_velocity_loop_stops_near_the_margin():
    margin_m, wall_m = 0.5, 1.5
    dyn = take_off(wall_profile=((0.0, wall_m),))
    reading = wall_m
    closest = wall_m
    for k in range(1, 2001):                                        # 10 s
        t = k * DT_S
        state = dyn.step(t)
        if k % 10 == 0:                                             # a 20 Hz range sensor
            reading = wall_m - state.position_m[0]
        vx, _ = simple_avoidance(0.8, reading, margin_m, 2.5)
        dyn.set_target_velocity(t, vx, 0.0)
        closest = min(closest, wall_m - state.position_m[0])
    assert margin_m - 0.1 < closest < margin_m
    assert wall_m - dyn.position_m[0] == pytest.approx(margin_m, abs=0.02)
    assert dyn.collisions == 0


def test_bad_parameters_are_refused():
    for kw in ({"mass_kg": 0.0}, {"accel_max_m_s2": -1.0}, {"step_s": 0.01}, {"turbulence_m_s": math.nan},
               {"gusts": ((1.0, 2.0, 3.0),)}):
        with pytest.raises(ValueError):
            DynamicsParams(**kw)


# ------------------------------------------------------------------------ messages


def test_named_value_float_round_trips_over_udp():
    a = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
    b = open_link(f"udpout:127.0.0.1:{a.local_address[1]}", source_system=42, source_component=191)
    try:
        message = NamedValueFloat(123456, "SIM_DIST", 0.375)
        b.send(message)
        r = a.recv(timeout_s=2.0)
        assert r is not None and r.message == message and r.message.MSG_ID == 251
    finally:
        a.close()
        b.close()
    with pytest.raises(ValueError):
        NamedValueFloat(0, "ELEVENCHARS", 1.0)


# ----------------------------------------------------------------- the sim process


SPEED = 4.0


class Sim:
    """``python -m sim`` sending to our udpin link; all waits bounded; stopped in teardown."""

    def __init__(self, tmp_path: Path, *args: str):
        self.link = open_link("udpin:127.0.0.1:0", source_system=255, source_component=190)
        self.report_path = tmp_path / "report.json"
        self.stderr_path = tmp_path / "sim.stderr"
        self._stderr = open(self.stderr_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{self.link.local_address[1]}",
             "--speed", str(SPEED), "--report", str(self.report_path), *args],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=self._stderr)
        self.seen: list = []

    def recv_until(self, predicate, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            r = self.link.recv(timeout_s=remaining)
            if r is not None:
                self.seen.append(r)
                if predicate(r):
                    return r
        return None

    def pump(self, seconds: float) -> None:
        self.recv_until(lambda r: False, seconds)

    def command(self, command: int, *params: float) -> int:
        self.link.send(CommandLong(1, 1, command, 0, tuple(float(p) for p in params)))
        r = self.recv_until(lambda r: isinstance(r.message, CommandAck) and r.message.command == command, 3.0)
        assert r is not None, self.stderr()
        return r.message.result

    def truth(self, name: str) -> list[tuple[int, float]]:
        return [(r.message.time_boot_ms, r.message.value) for r in self.seen
                if isinstance(r.message, NamedValueFloat) and r.message.name == name]

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def finish(self) -> dict:
        self.proc.terminate()
        assert self.proc.wait(10) == 0, self.stderr()
        return json.loads(self.report_path.read_text())

    def close(self) -> None:
        stop_process(self.proc)
        self._stderr.close()
        self.link.close()


@pytest.fixture
def sim(tmp_path):
    started = []

    def start(*args):
        s = Sim(tmp_path, *args)
        started.append(s)
        assert s.recv_until(lambda r: isinstance(r.message, Heartbeat), 15.0) is not None, s.stderr()
        return s

    yield start
    for s in started:
        s.close()


def _setpoint(vx_m_s: float, type_mask: int = VELOCITY_YAW_RATE_MASK) -> SetPositionTargetLocalNed:
    return SetPositionTargetLocalNed(0, 1, 1, mm.MAV_FRAME_BODY_NED, type_mask, vx_m_s=vx_m_s)


def _send_for(s: Sim, wall_s: float, vx_m_s: float, rate_hz: float = 20.0, type_mask=VELOCITY_YAW_RATE_MASK):
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        s.link.send(_setpoint(vx_m_s, type_mask))
        s.pump(1.0 / rate_hz)


def test_a_velocity_setpoint_moves_the_vehicle_and_the_truth_stream_follows(sim):
    wall_m = 3.0
    s = sim("--wall-m", str(wall_m), "--truth")
    assert s.command(mm.MAV_CMD_SET_MESSAGE_INTERVAL, mm.MSG_ID_LOCAL_POSITION_NED, 50_000) == 0
    s.link.send(_setpoint(0.5))                                       # disarmed, STABILIZE: ignored
    assert s.command(mm.MAV_CMD_DO_SET_MODE, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mm.COPTER_MODE_GUIDED) == 0
    assert s.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    s.pump(0.1)
    _send_for(s, 3.0 / SPEED, 0.5)                                    # 3 s simulated at 0.5 m/s
    _send_for(s, 0.5 / SPEED, 0.5, type_mask=VELOCITY_NO_YAW_MASK)   # a few without yaw rate
    _send_for(s, 2.0 / SPEED, 0.0)
    report = s.finish()
    dist = np.array(s.truth("SIM_DIST"))
    vx_true = np.array(s.truth("SIM_VX"))
    wind = np.array(s.truth("SIM_WIND"))
    pos = [(r.message.time_boot_ms, r.message.x_m, r.message.vx_m_s) for r in s.seen
           if isinstance(r.message, LocalPositionNed)]
    pos = np.array(pos)
    assert len(dist) and len(vx_true) == len(wind) >= 0.8 * report["sim_time_s"] * 20    # 20 Hz simulated
    assert np.all(np.diff(dist[:, 0]) > 0) and np.median(np.diff(dist[:, 0])) == pytest.approx(50, abs=2)
    assert np.all(wind[:, 1] == 0.0)
    travelled_m = wall_m - dist[-1, 1]
    assert 1.2 < travelled_m < 2.4                                   # ~3.5 s at 0.5 m/s, minus the lag
    assert dist[0, 1] == pytest.approx(wall_m, abs=1e-6)
    # The position loop (fitted to ArduCopter SITL's wind answer) catches up the lag of
    # the first second: a 0.5 m/s step peaks ~20 % above (SITL's own did not overshoot;
    # benchmarks/results/sitl-wind.md has both).
    assert 0.5 <= max(vx_true[:, 1]) < 0.7
    assert abs(vx_true[-1, 1]) < 0.15                                 # stopping again
    # LOCAL_POSITION_NED is the same motion (its velocity a little noisy).
    x_at_truth = np.interp(dist[:, 0], pos[:, 0], pos[:, 1])
    inside = (dist[:, 0] > pos[0, 0]) & (dist[:, 0] < pos[-1, 0])
    assert np.allclose(x_at_truth[inside] + dist[inside, 1], wall_m, atol=0.01)
    window = (pos[:, 0] > 2000) & (pos[:, 0] < 3000)
    moving = pos[window, 2]
    # Its velocity is the true one plus a little EKF-like noise.
    noise = moving - np.interp(pos[window, 0], vx_true[:, 0], vx_true[:, 1])
    assert moving.size and abs(np.mean(noise)) < 0.02 and 0.003 < np.std(noise) < 0.03
    sp = report["setpoints"]
    assert sp["count"] >= 20 and sp["ignored_not_guided"] == 1 and sp["without_yaw_rate"] >= 3
    assert 0 <= sp["first_t_s"] < sp["last_t_s"] <= report["sim_time_s"]
    assert report["min_wall_distance_m"] == pytest.approx(dist[:, 1].min(), abs=0.01)
    assert report["collisions"] == 0
    assert s.stderr().count("WP_YAW_BEHAVIOR") == 1                   # warned once


def test_gust_and_rc_mode_change(sim):
    s = sim("--wall-m", "3", "--truth", "--arm", "--gust", "2:3:3", "--mode-change", "1.5:GUIDED,4.5:LOITER")
    s.pump(6.0 / SPEED)
    report = s.finish()
    beats = [(r.time_s, r.message.custom_mode) for r in s.seen if isinstance(r.message, Heartbeat)]
    first_guided = next(i for i, (_, mode) in enumerate(beats) if mode == mm.COPTER_MODE_GUIDED)
    # A heartbeat goes out at the switch (1.5 s), not at the next 1 Hz beat (0, 1, 2 ... s).
    assert 0 < first_guided
    assert (beats[first_guided][0] - beats[first_guided - 1][0]) * SPEED == pytest.approx(0.5, abs=0.15)
    assert any(mode == mm.COPTER_MODE_LOITER for _, mode in beats)
    assert [(m["mode"], m["by"]) for m in report["mode_changes"]] == [("GUIDED", "rc"), ("LOITER", "rc")]
    assert report["mode_changes"][0]["t_s"] == pytest.approx(1.5, abs=0.05)
    assert report["mode_changes"][1]["t_s"] == pytest.approx(4.5, abs=0.05)
    wind = np.array(s.truth("SIM_WIND"))
    vx = np.array(s.truth("SIM_VX"))
    dist = np.array(s.truth("SIM_DIST"))
    assert np.all(wind[(wind[:, 0] < 1900), 1] == 0.0)
    assert np.allclose(wind[(wind[:, 0] > 2400) & (wind[:, 0] < 4600), 1], 3.0)
    assert vx[:, 1].max() > 0.1                                       # the gust pushes it toward the wall
    # Pushed by the wind; its position loop brings it back once the wind is gone.
    assert dist[:, 1].min() < 3.0 - 0.2
    assert report["gusts"] == [{"start_s": 2.0, "end_s": 5.0, "speed_m_s": 3.0}]


def test_avoidance_stops_short_of_the_wall_and_backs_away_inside_the_margin(sim):
    margin_m = 1.0
    s = sim("--wall-m", "2.0", "--truth", "--arm", "--mode-change", "0:GUIDED", "--avoid-margin-m", str(margin_m))
    sensor_ms = [0]
    fake_m: list[float | None] = [None]

    def step(vx_m_s: float, wall_s: float):
        """Fly toward the wall with a perfect forward sensor (the truth) at 20 Hz simulated."""
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            s.link.send(_setpoint(vx_m_s))
            dist = s.truth("SIM_DIST")
            if dist:
                sensor_ms[0] += 50
                d = fake_m[0] if fake_m[0] is not None else dist[-1][1]
                s.link.send(DistanceSensor(sensor_ms[0], 3, 400, int(round(100 * d)),
                                           mm.MAV_DISTANCE_SENSOR_ULTRASOUND, 0, mm.MAV_SENSOR_ROTATION_NONE, 4))
            s.pump(0.05 / SPEED)

    step(0.8, 5.0 / SPEED)
    closest = min(v for _, v in s.truth("SIM_DIST"))
    assert margin_m - 0.1 < closest < margin_m + 0.05                # stopped near the margin
    fake_m[0] = 0.1                                                  # something well inside it
    n_before = len(s.truth("SIM_VX"))
    step(0.3, 2.0 / SPEED)
    backing = [v for _, v in s.truth("SIM_VX")[n_before:]]
    assert min(backing) == pytest.approx(-AVOID_BACKUP_SPEED_M_S, abs=0.08)
    report = s.finish()
    av = report["avoidance"]
    assert av["margin_m"] == margin_m and av["activations"] >= 1 and av["backups"] >= 1
    assert report["collisions"] == 0 and report["min_wall_distance_m"] > margin_m - 0.1


@pytest.mark.parametrize("args, words", [
    (["--gust", "1:2"], "--gust"),
    (["--gust", "1:2:0"], "gust"),
    (["--mic-noise", "1"], "--mic-noise"),
    (["--mic-noise", "1:2:99"], "mic noise"),
    (["--mode-change", "2:ACRO"], "ACRO"),
    (["--mode-change", "x:GUIDED"], "--mode-change"),
    (["--mass-kg", "0"], "mass_kg"),
    (["--accel-max", "nan"], "accel_max"),
    (["--avoid-margin-m", "-1"], "avoid_margin_m"),
    (["--turbulence-m-s", "abc"], "--turbulence-m-s"),
])
def test_bad_option_values_are_one_line_errors_with_status_2(args, words):
    out = subprocess.run([sys.executable, "-m", "sim", "--link", "udpout:127.0.0.1:9", *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and words in lines[0], out.stderr


def test_help_documents_the_new_options():
    out = subprocess.run([sys.executable, "-m", "sim", "--help"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30)
    for option in ("--mass-kg", "--drag", "--accel-max", "--turbulence-m-s", "--gust", "--mic-noise",
                   "--mode-change", "--truth", "--avoid-margin-m"):
        assert option in out.stdout
    import sim.autopilot
    for option in ("--mass-kg", "--gust", "--mic-noise", "--mode-change", "--truth", "--avoid-margin-m"):
        assert option in sim.autopilot.__doc__
