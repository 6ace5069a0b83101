"""The simulator flies above a floor: height in the dynamics and the simulated ArduCopter,
the floor's reflection in the audio at the microphone's true height, and the streams
that tell the height (LOCAL_POSITION_NED, GLOBAL_POSITION_INT, the SIM_HGT truth).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from conftest import stop_process

from mavlink_bridge import messages as mm
from mavlink_bridge import open_link
from mavlink_bridge.messages import CommandAck, CommandLong, Heartbeat, LocalPositionNed, NamedValueFloat
from sim.acoustics import SPEED_OF_SOUND_20C_M_S, AcousticWorld, Geometry, floor_image_gain_delay, render_recording
from sim.dynamics import DynamicsParams, MultirotorDynamics

ROOT = Path(__file__).resolve().parents[1]
FS = 44100
R_D = Geometry().direct_path_m          # 0.15 m: the source straight behind the microphone


def floor_delay_s(height_m: float) -> float:
    """The floor image's extra path over c: ``(sqrt(r_d^2 + (2 H)^2) - r_d) / c``."""
    return (math.sqrt(R_D ** 2 + 4.0 * height_m ** 2) - R_D) / SPEED_OF_SOUND_20C_M_S


def ripple(y: np.ndarray, reference: np.ndarray, fs: float = FS, nperseg: int = 4096) -> tuple[float, float]:
    """Delay (s) and depth (dB, amplitude of the cosine) of the ripple of ``y`` over ``reference``.

    The dB difference of the two Welch spectra over 300 Hz-18 kHz, mean removed, Hann
    taper, zero-padded FFT ("cepstrum"); the peak in 0.1-15 ms, refined by a parabola
    through its neighbours. The depth is the least-squares amplitude of
    ``cos(2 pi f tau)`` in the dB difference at that delay (8.69 g dB for a reflection
    of relative gain g, to first order).
    """
    f, p_y = scipy.signal.welch(y, fs, nperseg=nperseg)
    _, p_r = scipy.signal.welch(reference, fs, nperseg=nperseg)
    band = (f >= 300.0) & (f <= 18000.0)
    f = f[band]
    diff = 10.0 * np.log10(p_y[band] / p_r[band])
    diff = diff - diff.mean()
    pad = 64 * diff.size
    spectrum = np.abs(np.fft.rfft(diff * np.hanning(diff.size), pad))
    q = np.arange(spectrum.size) / (pad * (f[1] - f[0]))
    search = np.flatnonzero((q >= 1e-4) & (q <= 15e-3))
    k = search[np.argmax(spectrum[search])]
    a, b, c = np.log(spectrum[k - 1:k + 2])
    tau = q[k] + 0.5 * (a - c) / (a - 2 * b + c) * (q[1] - q[0])
    basis = np.column_stack([np.cos(2 * np.pi * f * tau), np.sin(2 * np.pi * f * tau), np.ones(f.size)])
    coef, *_ = np.linalg.lstsq(basis, diff, rcond=None)
    return float(tau), float(math.hypot(coef[0], coef[1]))


# --------------------------------------------------------------------- the audio


@pytest.fixture(scope="module")
def free_field():
    return render_recording(FS, 3.0, 0.5, None, seed=4)


@pytest.mark.parametrize("height_m", [0.1, 0.3, 0.6, 1.1])
def test_a_still_vehicle_hears_the_floor_at_its_height(free_field, height_m):
    """Same seed, same propellers: the only difference is the floor, whose ripple sits at
    the image model's delay with the image model's depth."""
    y = render_recording(FS, 3.0, 0.5, None, seed=4, floor_height_m=height_m)
    tau, depth_db = ripple(y, free_field)
    expected = floor_delay_s(height_m)
    assert tau == pytest.approx(expected, rel=0.01, abs=2e-6), (tau, expected)
    # Another height is well outside that tolerance (the test can fail): 5 cm higher moves
    # the delay by 4.9 % (at 1.1 m) to 22 % (at 0.1 m).
    assert abs(floor_delay_s(height_m + 0.05) - expected) > 0.04 * expected
    gain, _ = floor_image_gain_delay(height_m, Geometry())
    assert float(gain) == pytest.approx(0.6 * R_D / math.hypot(R_D, 2 * height_m))
    assert depth_db == pytest.approx(20.0 / math.log(10.0) * float(gain), rel=0.2)


def test_a_fixed_floor_and_a_per_sample_floor_of_the_same_height_are_the_same_audio():
    fixed = render_recording(FS, 0.5, 0.5, 0.4, geometry=Geometry(floor_height_m=0.7), seed=2)
    per_sample = render_recording(FS, 0.5, 0.5, 0.4, seed=2, floor_height_m=np.full(FS // 2, 0.7))
    assert np.array_equal(fixed, per_sample)
    no_floor = render_recording(FS, 0.5, 0.5, 0.4, seed=2, floor_height_m=np.inf)
    assert np.array_equal(no_floor, render_recording(FS, 0.5, 0.5, 0.4, seed=2))
    assert not np.array_equal(no_floor, fixed)


def test_a_climbing_vehicle_moves_its_floor_ripple_without_clicks_and_blocks_equal_one_call():
    t = np.arange(4 * FS) / FS
    height = 0.2 + 0.25 * t                                    # 0.2 -> 1.2 m at 0.25 m/s
    one = AcousticWorld(FS, seed=8).render(0.5, np.inf, floor_height_m=height)
    world = AcousticWorld(FS, seed=8)
    blocks, start = [], 0
    for n in (1000, 1, 4095, 30000, len(t)):
        stop = min(start + n, len(t))
        blocks.append(world.render(0.5, np.inf, floor_height_m=height[start:stop]))
        start = stop
    assert np.allclose(np.concatenate(blocks), one, atol=2.0 / 32768)
    reference = AcousticWorld(FS, seed=8).render(0.5, np.inf, len(t))
    # The ripple follows the height: in 46 ms windows (one 2048-point spectrum, over which
    # the height moves 1.2 cm) every 0.2 s, the delay is the one of the window's height.
    for centre_s in np.arange(0.2, 3.9, 0.2):
        sel = slice(int(centre_s * FS) - 1024, int(centre_s * FS) + 1024)
        tau, _ = ripple(one[sel], reference[sel], nperseg=2048)
        assert tau == pytest.approx(floor_delay_s(float(np.mean(height[sel]))), rel=0.015), centre_s
    # No clicks: the difference the floor makes stays as smooth as the sound itself.
    jump = np.max(np.abs(np.diff(one - reference)))
    assert jump < 0.5 * np.max(np.abs(np.diff(reference)))


def test_bad_floor_heights_are_refused():
    world = AcousticWorld(FS, max_floor_height_m=5.0)
    for bad in (0.0, -1.0, np.nan, 6.0):
        with pytest.raises(ValueError, match="floor_height_m"):
            world.render(0.5, None, 10, floor_height_m=bad)
    with pytest.raises(ValueError, match="inconsistent"):
        world.render(0.5, None, 10, floor_height_m=np.ones(11))


# ------------------------------------------------------------------ the dynamics


def fly(dyn, until_s, every_s=0.005):
    states = []
    while dyn.t_s < until_s - 1e-9:
        states.append(dyn.step(min(dyn.t_s + every_s, until_s)))
    return states


def test_take_off_climb_rate_limit_first_order_answer_and_throttle():
    dyn = MultirotorDynamics(DynamicsParams(drag_n_per_m_s=0.24))
    dyn.set_flying(0.0, True)
    dyn.set_target_altitude(0.0, 0.0)                  # on the ground, spinning up
    dyn.set_target_altitude(1.0, 1.0)                  # take-off
    dyn.set_target_altitude(12.0, 0.5)                 # the pilot comes down
    states = fly(dyn, 20.0)
    t = np.array([s.t_s for s in states])
    alt = np.array([s.altitude_m for s in states])
    climb = np.array([s.climb_rate_m_s for s in states])
    factor = np.array([s.duty_factor for s in states])
    assert np.all(alt[t <= 1.0] == 0.0) and not states[100].airborne
    assert np.max(np.abs(climb)) <= 0.5 + 1e-9                         # the climb-rate limit
    assert np.max(np.abs(np.diff(climb))) <= 0.5 * 0.005 + 1e-9        # the acceleration limit
    reached = t[np.flatnonzero(np.abs(alt - 1.0) < 0.02)[0]]
    assert 4.0 < reached < 7.0                                         # ~4.5 s after leaving the ground
    assert np.max(alt[t < 12.0]) < 1.01                                # no overshoot to speak of
    assert np.all(np.abs(alt[(t > 10.0) & (t < 12.0)] - 1.0) < 2e-3)
    assert np.all(np.abs(alt[t > 18.0] - 0.5) < 5e-3)
    # Thrust = weight + m a_z + drag: a little more while speeding up and climbing at
    # 0.5 m/s (its drag), a little less while speeding up downward; 1 in a still hover.
    assert np.all(factor[(t > 1.0) & (t < 1.9)] > 1.02) and np.max(factor) < 1.06
    steady_up = (t > 2.2) & (t < 2.5)
    assert np.all(climb[steady_up] > 0.45) and np.all(factor[steady_up] > 1.005)
    assert np.all(factor[(t > 12.0) & (t < 12.5)] < 0.98) and np.min(factor) > 0.94
    assert np.allclose(factor[(t > 10.0) & (t < 12.0)], 1.0, atol=1e-3)
    # z is -altitude in NED, and the state agrees with the history the audio reads.
    assert dyn.position_m[2] == pytest.approx(-alt[-1])
    recent = t > 17.0                                   # the history keeps the last 4 s
    h, v = dyn.sample_altitude(t[recent][::20])
    assert np.allclose(h, alt[recent][::20]) and np.allclose(v, climb[recent][::20])
    dyn2 = MultirotorDynamics(DynamicsParams(drag_n_per_m_s=0.24))
    dyn2.set_flying(0.0, True)
    dyn2.set_target_altitude(1.0, 1.0)
    fly(dyn2, 3.0)
    h, v = dyn2.sample_altitude(np.array([2.0, 2.5, 3.0]))
    assert np.allclose(h, [alt[t == 2.0][0], alt[np.isclose(t, 2.5)][0], alt[np.isclose(t, 3.0)][0]])


def test_landing_and_a_fall_after_disarming_in_the_air():
    dyn = MultirotorDynamics()
    dyn.set_flying(0.0, True)
    dyn.set_target_altitude(0.0, 1.0)
    dyn.set_target_altitude(8.0, 0.0)                  # land
    states = fly(dyn, 14.0)
    assert dyn.touchdowns == 1 and 0.15 < dyn.last_touchdown_m_s < 0.35      # a soft touchdown
    assert states[-1].altitude_m == 0.0 and not states[-1].airborne
    # Horizontal targets do nothing on the ground.
    dyn.set_target_velocity(14.0, 1.0, 0.0)
    fly(dyn, 15.0)
    assert dyn.position_m[0] == 0.0
    dyn.set_target_altitude(15.0, 2.0)
    fly(dyn, 25.0)
    assert -dyn.position_m[2] == pytest.approx(2.0, abs=0.01)
    dyn.set_flying(25.0, False)                        # disarmed at 2 m: it falls
    states = fly(dyn, 27.0)
    fell = next(s for s in states if s.altitude_m == 0.0)
    assert 0.55 < fell.t_s - 25.0 < 0.75                              # sqrt(2 h / g) = 0.64 s
    assert dyn.touchdowns == 2 and 5.5 < dyn.last_touchdown_m_s < 6.5


def test_without_a_target_altitude_the_height_is_held_as_before():
    dyn = MultirotorDynamics()
    dyn.set_flying(0.0, True)
    dyn.set_target_velocity(0.0, 0.5, 0.0)
    states = fly(dyn, 3.0)
    assert all(s.altitude_m == 0.0 and s.airborne and s.vertical_accel_m_s2 == 0.0 for s in states)
    assert dyn.position_m[0] > 0.5


# ------------------------------------------------------------- the autopilot's vehicle


def vehicle(**config):
    from sim.autopilot_config import AutopilotConfig
    from sim.vehicle import Vehicle
    return Vehicle(AutopilotConfig(throttle_noise=0.0, **config), 22000.0, 0.5, 0.0)


def advance(v, until_s, every_s=0.005):
    t = v.dynamics.t_s
    while t < until_s - 1e-9:
        t = min(t + every_s, until_s)
        v.update(t)


def test_the_vehicle_takes_off_follows_the_height_script_and_lands():
    v = vehicle(heights=((10.0, 0.5), (16.0, 1.5), (24.0, 0.0)), wall_m=1.0)
    advance(v, 1.0)
    assert not v.armed and v.floor_height_m(1.0) == pytest.approx(0.10)     # on the ground
    v.arm(1.0)
    advance(v, 2.0)
    assert v.altitude_m(2.0) == 0.0                                         # spinning up
    advance(v, 9.5)
    assert v.altitude_m(9.5) == pytest.approx(1.0, abs=0.01)                # --takeoff-m
    assert v.floor_height_m(9.5) == pytest.approx(1.10, abs=0.01)
    advance(v, 15.5)
    assert v.altitude_m(15.5) == pytest.approx(0.5, abs=0.01)
    advance(v, 18.0)
    # The climb reaches the motors (and the audio's duty): thrust for 0.5 m/s² and drag.
    assert np.max(v.duty(np.arange(16.0, 18.0, 0.01))) > 0.5 * 1.02
    advance(v, 23.5)
    assert v.altitude_m(23.5) == pytest.approx(1.5, abs=0.01)
    assert v.duty(np.array([23.5]))[0] == pytest.approx(0.5, abs=2e-3)
    advance(v, 30.0)
    assert not v.armed and v.altitude_m(30.0) == 0.0                        # landed and disarmed
    assert len(v.touchdowns) == 1 and v.touchdowns[0]["armed"]


def test_the_audio_writer_renders_the_floor_at_the_vehicles_height():
    """The simulator's audio path (Vehicle + AudioWriter + AcousticWorld): with and without
    the floor, same seed and motion; the floor's ripple is at the height of the moment."""
    from sim.audio_out import AudioWriter
    from sim.clock import SimClock

    v = vehicle(spin_up_s=0.5)
    v.arm(0.0)
    chunks = {True: [], False: []}
    writers = {floor: AudioWriter(v, SimClock(1.0), AcousticWorld(FS, seed=3), chunks[floor].append,
                                  on_broken_pipe=lambda: None, floor=floor) for floor in (True, False)}
    heights = []
    for end_s in np.arange(0.25, 9.01, 0.25):          # as in the simulator: rendered as it flies
        advance(v, end_s)
        heights.append((end_s, float(v.floor_height_m(end_s))))
        for writer in writers.values():
            writer.finish(end_s)
            writer.run()
            assert writer.error is None
    pcm = {floor: np.frombuffer(b"".join(c), dtype="<i2").astype(float) / 32768.0 for floor, c in chunks.items()}
    assert pcm[True].size == pcm[False].size == 9 * FS
    heights = np.array(heights)
    assert np.all(heights[heights[:, 0] <= 0.5, 1] == pytest.approx(0.10))        # on the ground
    assert np.all(np.abs(heights[heights[:, 0] >= 7.0, 1] - 1.10) < 0.01)          # at 1 m
    for t0, t1, height in ((0.0, 0.5, 0.10), (7.0, 9.0, 1.10)):
        sel = slice(int(t0 * FS), int(t1 * FS))
        tau, _ = ripple(pcm[True][sel], pcm[False][sel])
        assert tau == pytest.approx(floor_delay_s(height), rel=0.01), (t0, tau, height)
    # While it climbs the floor moves: 46 ms windows at 0.5 m/s.
    for centre_s in (2.5, 3.0, 3.5):
        sel = slice(int(centre_s * FS) - 1024, int(centre_s * FS) + 1024)
        tau, _ = ripple(pcm[True][sel], pcm[False][sel], nperseg=2048)
        height = 0.10 + float(np.interp(centre_s, heights[:, 0], heights[:, 1] - 0.10))
        assert tau == pytest.approx(floor_delay_s(height), rel=0.03), (centre_s, tau, height)


# -------------------------------------------------------------- the process, over UDP


def test_local_position_global_position_and_sim_hgt_tell_the_true_height(tmp_path):
    speed = 5.0
    link = open_link("udpin:127.0.0.1:0", source_system=255, source_component=190)
    err = open(tmp_path / "sim.stderr", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{link.local_address[1]}", "--speed",
         str(speed), "--truth", "--wall-m", "2", "--height", "9:0.5", "--mic-ground-height-m", "0.12"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
    seen = []

    def recv_until(predicate, timeout_s):
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            r = link.recv(timeout_s=remaining)
            if r is not None:
                seen.append(r)
                if predicate(r):
                    return r
        return None

    def command(command_id, *params):
        link.send(CommandLong(1, 1, command_id, 0, tuple(float(p) for p in params)))
        r = recv_until(lambda r: isinstance(r.message, CommandAck) and r.message.command == command_id, 3.0)
        assert r is not None, (tmp_path / "sim.stderr").read_text()
        return r.message.result

    try:
        assert recv_until(lambda r: isinstance(r.message, Heartbeat), 15.0) is not None
        for msg_id in (mm.MSG_ID_LOCAL_POSITION_NED, mm.MSG_ID_GLOBAL_POSITION_INT):
            assert command(mm.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 50_000) == mm.MAV_RESULT_ACCEPTED
        recv_until(lambda r: False, 0.3)
        assert command(mm.MAV_CMD_DO_SET_MODE, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                       mm.COPTER_MODE_GUIDED) == mm.MAV_RESULT_ACCEPTED
        assert command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mm.MAV_RESULT_ACCEPTED
        recv_until(lambda r: False, 14.0 / speed)
    finally:
        stop_process(proc)
        err.close()
        link.close()
    hgt = np.array([(r.message.time_boot_ms / 1000.0, r.message.value) for r in seen
                    if isinstance(r.message, NamedValueFloat) and r.message.name == "SIM_HGT"])
    local = np.array([(r.message.time_boot_ms / 1000.0, r.message.z_m, r.message.vz_m_s) for r in seen
                      if isinstance(r.message, LocalPositionNed)])
    glob = [r.message for r in seen if isinstance(r.message, mm.GlobalPositionInt)]
    assert hgt.size and local.size and glob
    assert np.min(hgt[:, 1]) == pytest.approx(0.12, abs=1e-6)               # on the ground first
    before = hgt[hgt[:, 0] < 9.0]
    assert np.max(before[:, 1]) == pytest.approx(1.12, abs=0.02)            # took off to 1 m
    assert hgt[-1, 1] == pytest.approx(0.62, abs=0.03)                      # --height 9:0.5
    rate = (hgt[10:, 1] - hgt[:-10, 1]) / (hgt[10:, 0] - hgt[:-10, 0])    # over 0.5 s
    assert np.max(rate) == pytest.approx(0.5, abs=0.03)                     # climbing at <= 0.5 m/s
    # LOCAL_POSITION_NED: z = -altitude (origin on the ground where it armed), vz the
    # downward speed (plus its ~1 cm/s of EKF-like noise while armed).
    inside = (local[:, 0] > hgt[0, 0]) & (local[:, 0] < hgt[-1, 0])
    true_alt = np.interp(local[inside, 0], hgt[:, 0], hgt[:, 1]) - 0.12
    assert np.max(np.abs(-local[inside, 1] - true_alt)) < 0.03
    assert np.max(-local[:, 1]) > 0.95
    true_climb = np.gradient(hgt[:, 1], hgt[:, 0])
    vz_err = -local[inside, 2] - np.interp(local[inside, 0], hgt[:, 0], true_climb)
    assert np.median(np.abs(vz_err)) < 0.03 and np.max(np.abs(vz_err)) < 0.12
    # GLOBAL_POSITION_INT: relative_alt (mm) is the altitude above home, vz in cm/s down.
    g_t = np.array([m.time_boot_ms / 1000.0 for m in glob])
    rel = np.array([m.relative_alt_mm / 1000.0 for m in glob])
    sel = (g_t > hgt[0, 0]) & (g_t < hgt[-1, 0])
    assert np.max(np.abs(rel[sel] - (np.interp(g_t[sel], hgt[:, 0], hgt[:, 1]) - 0.12))) < 0.03
    vz = np.array([m.vz_cm_s for m in glob])
    assert np.max(np.abs(vz[sel] + 100.0 * np.interp(g_t[sel], hgt[:, 0], true_climb))) < 8.0
    assert np.min(vz) <= -45 and np.max(vz) >= 20                           # up at 0.5 m/s, down again
    assert all(abs(m.lat_e7 - (-353632621)) < 100 and abs(m.lon_e7 - 1491652374) < 100 for m in glob)
    assert all(abs(m.alt_mm - 584090 - m.relative_alt_mm) <= 1 for m in glob)          # home 584.09 m AMSL
