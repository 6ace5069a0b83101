"""The floor is not a wall: the floor's geometry, the estimator's floor track, where the
companion gets the height, and the downward DISTANCE_SENSOR it may send."""

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from companion.estimation.calibrate import build_table
from companion.process.config import CompanionConfig, SensorConfig, merge
from companion.errors import ConfigError
from companion.estimation.estimator import DefaultEstimator, EstimatorConfig
from companion.estimation.physics import (distance_from_path_difference_m, floor_path_difference_m,
                                          height_from_floor_path_m)
from companion.process.policy import SensorState, floor_reading_for
from companion.process.vehicle import LOCAL_HEIGHT_STD_M, VehicleState, local_height_std_m
from mavlink_bridge import messages as m
from sim.acoustics import Geometry, render_recording, write_wav

FS_HZ = 44100
DUTIES = (0.45, 0.50, 0.55)
DUTY = 0.525                      # between two rows, as in flight
SEED = 93000


@pytest.fixture(scope="module")
def floor_table():
    """Calibrated as a user would: hovering high, the floor 3 m below."""
    rec = {d: render_recording(FS_HZ, 5.0, d, None, seed=SEED + i,
                               geometry=Geometry(floor_height_m=3.0))
           for i, d in enumerate(DUTIES)}
    return build_table(rec, FS_HZ)


def flight(table, floor_m, wall_m, *, height=None, seconds=4.0, seed=1):
    """Run the default estimator over a hover; returns the updates after the window filled."""
    x = render_recording(FS_HZ, seconds, DUTY, wall_m, seed=SEED + 100 + seed,
                         geometry=Geometry(floor_height_m=floor_m)).astype(np.float32)
    est = DefaultEstimator(table)
    if height is not None:
        est.set_height(*height)
    out = []
    for i in range(0, x.size, 4096):
        out += est.process(x[i:i + 4096], DUTY)
    return [e for e in out if e.reason != "filling window"]


def distances(updates):
    return np.array([np.nan if e.distance_m is None else e.distance_m for e in updates])


def floors(updates):
    return np.array([np.nan if e.floor_m is None else e.floor_m for e in updates])


# ------------------------------------------------------------------ geometry

@pytest.mark.parametrize("height_m", [0.05, 0.3, 1.0, 2.5])
def test_floor_path_is_the_image_model_of_the_simulator_and_inverts(height_m):
    geo = Geometry(source_axial_m=0.15, floor_height_m=height_m)
    r_d = geo.direct_path_m
    r_f = math.sqrt(r_d ** 2 + (2 * height_m) ** 2)
    assert floor_path_difference_m(height_m, 0.15) == pytest.approx(r_f - r_d, rel=1e-12)
    assert height_from_floor_path_m(floor_path_difference_m(height_m, 0.15, 0.05), 0.15, 0.05) \
        == pytest.approx(height_m, rel=1e-9)
    # Not 2 H: to the wall formula the floor is a nearer wall.
    assert distance_from_path_difference_m(r_f - r_d, 0.15) < height_m
    np.testing.assert_allclose(floor_path_difference_m(np.array([height_m]), 0.15), [r_f - r_d])


# ------------------------------------------------------------------ estimator

def test_without_a_height_the_floor_reads_as_a_wall(floor_table):
    """What the floor issue found: a floor 0.6 m below and no wall gives a 'wall' at the
    floor's apparent distance. (This is why the companion needs the height.)"""
    d = distances(flight(floor_table, 0.6, None))
    apparent = distance_from_path_difference_m(floor_path_difference_m(0.6, 0.15), 0.15)
    assert np.mean(~np.isnan(d)) > 0.9
    assert np.nanmedian(d) == pytest.approx(apparent, abs=0.01)


@pytest.mark.parametrize("floor_m, told_m", [(0.6, 0.68), (0.4, 0.32), (1.0, 1.0)])
def test_with_a_rough_height_the_floor_is_no_wall_and_is_measured(floor_table, floor_m, told_m):
    ups = flight(floor_table, floor_m, None, height=(told_m, LOCAL_HEIGHT_STD_M, 0.0),
                 seconds=8.0)
    d = distances(ups)
    apparent = distance_from_path_difference_m(floor_path_difference_m(floor_m, 0.15), 0.15)
    # The floor is never reported as a wall. Any other distance is the detector's own
    # rare false alarm, as without a floor (the floor's ripple is taken out of the
    # wall's noise, so the wall's search is as sensitive above a floor as without one):
    # at most the 1 % of the updates (floor 0.6 m: 2 updates at 0.05 m, 1.3 % of a
    # 4 s flight, 0.6 % of 8 s; the others none).
    assert not np.any(np.abs(d - apparent) < 0.03)
    assert np.mean(~np.isnan(d)) <= 0.01
    f = floors(ups)
    late = f[len(f) // 3:]
    if floor_m <= 0.6:
        assert np.mean(~np.isnan(late)) >= 0.9
    assert np.any(~np.isnan(late))
    assert np.nanmedian(np.abs(late - floor_m)) <= 0.01
    quality = [e.floor_quality for e in ups if e.floor_m is not None]
    assert all(1 <= q <= 100 for q in quality)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_strong_floor_does_not_hide_a_weak_wall(floor_table, seed):
    """The floor 0.3 m below holds half the dB difference's variance: normalised by it,
    the wall 1 m ahead was found in 24-60 % of the late updates; by the noise alone,
    95-100 %. Its double reflection in the floor, 4 cm beyond it and nearly as strong,
    is never reported."""
    ups = flight(floor_table, 0.3, 1.0, height=(0.3, LOCAL_HEIGHT_STD_M, 0.0), seed=seed)
    d = distances(ups)
    late = d[len(d) // 3:]
    assert np.mean(np.abs(late - 1.0) <= 0.01) >= 0.9
    assert not np.any(np.abs(d - 1.0) > 0.02)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_wall_whose_floor_image_sits_at_twice_its_delay_is_not_taken_for_the_comb(
        floor_table, monkeypatch, seed):
    """A wall 0.6 m ahead, 1.1 m above the floor: the wall's double reflection in the
    floor lies at 1.22 m, near twice the wall's delay, and nearly as strong as the wall.
    Where the vehicle's table puts its rotor lines' comb at the wall (companion sim's
    seed 3 did), the comb test took the pair for the comb and the wall was lost for up
    to 10 s. Here the comb is looked for everywhere: found in 5 and 32 % of the late
    updates before, 100 % now; and with no wall the pair's cells give no distance."""
    monkeypatch.setattr(DefaultEstimator, "_comb_candidates",
                        lambda self, duty: np.ones(self.analyser.n_cells, dtype=bool))
    height = (1.1, LOCAL_HEIGHT_STD_M, 0.0)
    d = distances(flight(floor_table, 1.1, 0.6, height=height, seconds=5.0, seed=seed))
    assert np.mean(np.abs(d[len(d) // 3:] - 0.6) <= 0.01) >= 0.9
    assert not np.any(np.abs(d - 0.6) > 0.02)
    alone = distances(flight(floor_table, 1.1, None, height=height, seconds=5.0, seed=seed))
    assert np.mean(~np.isnan(alone)) <= 0.01


@pytest.mark.parametrize("floor_m, reflection", [(1.5, 0.9), (1.0, 0.6)])
def test_a_hovering_floor_is_followed_in_the_long_window(floor_table, floor_m, reflection):
    """A floor 1.5 m below (R 0.9) or 1.0 m below (R 0.6) is weak in a 0.5 s window: a
    hover with the height told 5 % high had a floor in 34-60 % of its late updates.
    While the height stays put the floor track is searched over 2 s (floor_window_s):
    every late update has it, to a few millimetres, and no wall is made of it."""
    def hover(floor_window_s, seed):
        x = render_recording(FS_HZ, 10.0, DUTY, None, seed=SEED + 200 + seed,
                             geometry=Geometry(floor_height_m=floor_m,
                                               floor_reflection_coefficient=reflection))
        est = DefaultEstimator(floor_table, EstimatorConfig(floor_window_s=floor_window_s))
        est.set_height(1.05 * floor_m, LOCAL_HEIGHT_STD_M, 0.0)
        x = x.astype(np.float32)
        out = []
        for i in range(0, x.size, 4096):
            out += est.process(x[i:i + 4096], DUTY)
        return [e for e in out if e.reason != "filling window"]

    for seed in (1, 2):
        short, long = floors(hover(0.0, seed)), hover(2.0, seed)
        f = floors(long)
        late = f[len(f) // 3:]
        assert np.mean(~np.isnan(short[len(short) // 3:])) < 0.7
        assert np.mean(~np.isnan(late)) >= 0.95
        assert np.nanmax(np.abs(f - floor_m)) <= 0.01
        assert np.all(np.isnan(distances(long)))


def test_the_long_window_grows_after_a_climb_instead_of_waiting_its_2_s(floor_table, monkeypatch):
    """Climbing at 0.4 m/s to 1.5 m (R 0.9), then hovering: the long window reaches back
    as far as the height has stayed put once that is 1.5 windows (0.75 s), growing to
    its 2 s. In the hover's 0.75-2 s the floor is found in 94-100 % of the updates
    (at least 85 % here); waiting for the full 2 s (as before) only the window's own
    spectrum had it then, in 17-44 % (under 60 % here). To a few millimetres, and
    never a wall."""
    import companion.estimation.estimator as estimator_module

    ground_m, climb_m_s, floor_m, up_s = 0.1, 0.4, 1.5, 0.5
    hover_s = up_s + (floor_m - ground_m) / climb_m_s

    def height(t):
        return np.clip(ground_m + climb_m_s * (np.asarray(t) - up_s), ground_m, floor_m)

    def fly(seed):
        x = render_recording(FS_HZ, hover_s + 2.5, DUTY, None, seed=SEED + 300 + seed,
                             geometry=Geometry(floor_height_m=floor_m,
                                               floor_reflection_coefficient=0.9),
                             floor_height_m=height).astype(np.float32)
        est = DefaultEstimator(floor_table)
        out = []
        for i in range(0, x.size, 4096):
            t = (i + 2048) / FS_HZ
            told = float(height(t)) - ground_m
            est.set_height(ground_m + 1.05 * told, local_height_std_m(told),
                           1.05 * climb_m_s if up_s < t < hover_s else 0.0)
            out += est.process(x[i:i + 4096], DUTY)
        return [e for e in out if hover_s + 0.75 <= e.t_s < hover_s + 2.0]

    for seed in (1, 2):
        grown = fly(seed)
        f = floors(grown)
        assert np.mean(~np.isnan(f)) >= 0.85
        assert np.nanmax(np.abs(f - floor_m)) <= 0.01
        assert np.all(np.isnan(distances(grown)))
        with monkeypatch.context() as mp:
            mp.setattr(estimator_module, "FLOOR_LONG_MIN_WINDOWS", 4.0)    # only the full 2 s
            assert np.mean(~np.isnan(floors(fly(seed)))) < 0.6


@pytest.mark.parametrize("floor_window_s", [-0.5, 2.5])
def test_a_floor_window_beyond_what_calibration_learns_is_refused(floor_window_s):
    with pytest.raises(ConfigError, match="floor_window_s"):
        EstimatorConfig(floor_window_s=floor_window_s)


def test_wall_and_floor_both_tracked_and_never_swapped(floor_table):
    # A height good to a few cm: both, each in its own track.
    ups = flight(floor_table, 0.4, 0.6, height=(0.42, 0.04, 0.0), seconds=5.0)
    d, f = distances(ups), floors(ups)
    late = slice(len(ups) // 2, None)
    assert np.mean(np.abs(d[late] - 0.6) <= 0.01) >= 0.9
    assert np.nanmax(np.abs(d - 0.6)) <= 0.02
    assert np.mean(np.abs(f[late] - 0.4) <= 0.01) >= 0.9


@pytest.fixture(scope="module")
def floor_1m_alone(floor_table):
    """Updates with a floor in the last 2/3 of a hover 1 m up, no wall."""
    ups = flight(floor_table, 1.0, None, height=(1.08, LOCAL_HEIGHT_STD_M, 0.0), seconds=5.0)
    return float(np.mean(~np.isnan(floors(ups)[len(ups) // 3:])))


@pytest.mark.parametrize("wall_m", [0.1, 0.25])
def test_a_strong_wall_near_the_microphone_does_not_hide_the_floor(floor_table, floor_1m_alone, wall_m):
    """A wall 0.1 m ahead leaves a ripple of +-3 dB: normalised by a variance that holds
    it, the floor's ripple 1 m below fell under the threshold in every update. The floor
    is now found as often as with no wall, and the wall's echoes near the floor (its
    double reflection in the floor, its harmonics) are neither taken for the floor nor
    make it unsure. (At 0.1 m the double image is 1.2 cm beyond the floor's apparent
    distance: one peak with it, which biases the floor by about a centimetre.)"""
    ups = flight(floor_table, 1.0, wall_m, height=(1.08, LOCAL_HEIGHT_STD_M, 0.0), seconds=5.0)
    d, f = distances(ups), floors(ups)
    late = slice(len(ups) // 3, None)
    assert np.mean(np.abs(d[late] - wall_m) <= 0.01) >= 0.9
    assert floor_1m_alone >= 0.3
    assert np.mean(~np.isnan(f[late])) >= floor_1m_alone - 0.1
    assert np.nanmax(np.abs(f - 1.0)) <= 0.02             # never the wall's echo


@pytest.mark.parametrize("seed", [2007, 3007])
def test_a_strong_wall_in_the_heights_range_is_not_taken_for_the_floors_share(floor_table, seed):
    """Started in the hover, a floor 0.3 m below told 8 cm low, a wall 0.1 m ahead: the
    wall lies in the height's range, so the floor is not sure and the whole range is
    kept from the wall. The floor's share of the variance, which the wall's searches
    take out of their noise, was measured over that range, the wall's peak in it: every
    ``z`` scaled up, and walls that are not there showed at 0.3-0.5 m in 15-38 % of the
    updates. It is the floor track's own cells now: no distance that is not the wall."""
    geo = Geometry(floor_height_m=0.3, floor_reflection_coefficient=0.9, reflection_coefficient=0.9)
    x = render_recording(FS_HZ, 6.0, DUTY, 0.1, geometry=geo, seed=seed).astype(np.float32)
    est = DefaultEstimator(floor_table)
    est.set_height(0.22, LOCAL_HEIGHT_STD_M, 0.0)
    ups = []
    for i in range(0, x.size, 4096):
        ups += est.process(x[i:i + 4096], DUTY)
    d = distances(ups)
    assert not np.any(np.abs(d[~np.isnan(d)] - 0.1) > 0.02)


@pytest.mark.parametrize("floor_m, wall_m, told_m", [(0.4, 0.6, 0.52), (0.5, 0.5, 0.58),
                                                     (0.3, 0.5, 0.38)])
def test_a_wall_inside_the_heights_range_is_not_guessed_at(floor_table, floor_m, wall_m, told_m):
    """The height told 8-12 cm high with its 15 cm spread: the wall lies where the floor
    may be. Nothing tells which is which, so neither is reported as the other: no
    distance that is not the wall (the floor's place, or the wall's double reflection
    in the floor just beyond it), no floor that is not the floor."""
    ups = flight(floor_table, floor_m, wall_m, height=(told_m, LOCAL_HEIGHT_STD_M, 0.0))
    d, f = distances(ups), floors(ups)
    assert not np.any(np.abs(d[~np.isnan(d)] - wall_m) > 0.02)
    assert not np.any(np.abs(f[~np.isnan(f)] - floor_m) > 0.02)


def wandering_flight(table, floor_m, wall_m, *, wander_m, told_bias_m=0.08, seconds=6.0,
                     seed=1):
    """A hover whose height wanders smoothly by ``wander_m`` (RMS; white noise through a
    second-order low-pass at 0.3 Hz), told ``told_bias_m`` high with its rate, the
    companion started in flight; returns (updates, true height at each)."""
    from scipy.signal import butter, sosfilt
    rng = np.random.default_rng(SEED + 500 + seed)
    rate_hz = 100.0
    n = int(seconds * rate_hz) + 2
    # Scaled to the RMS of a long run: a few seconds hold only part of the variance.
    w = sosfilt(butter(2, 0.3, fs=rate_hz, output="sos"), rng.normal(0.0, 1.0, 62000))[2000:]
    w = w[:n] * (wander_m / w.std())
    tw = np.arange(n) / rate_hz
    vw = np.gradient(w, tw)

    def height(t):
        return floor_m + np.interp(t, tw, w)

    x = render_recording(FS_HZ, seconds, DUTY, wall_m, seed=SEED + 600 + seed,
                         geometry=Geometry(floor_height_m=floor_m),
                         floor_height_m=height).astype(np.float32)
    est = DefaultEstimator(table)
    out = []
    for i in range(0, x.size, 4096):
        t = (i + 2048) / FS_HZ
        est.set_height(float(height(t)) + told_bias_m, LOCAL_HEIGHT_STD_M,
                       float(np.interp(t, tw, vw)))
        out += est.process(x[i:i + 4096], DUTY)
    out = [e for e in out if e.reason != "filling window"]
    return out, np.array([float(height(e.t_s)) for e in out])


@pytest.mark.parametrize("seed", [1, 2])
def test_a_wandering_hover_s_floor_is_followed_along_the_height_s_moves(floor_table, seed):
    """The height wandering by 2 cm, its rate turning within a window: the floor is
    lined up along the path the told rates give. At one speed per window it smeared
    out of detection (here 0-34 % of the updates had a floor; now 40-50 %, against
    82-83 % held still); to a few millimetres of the height as it moves, and never a
    wall."""
    ups, truth = wandering_flight(floor_table, 1.0, None, wander_m=0.02, seed=seed)
    f = floors(ups)
    assert np.mean(~np.isnan(f)) >= 0.35
    assert np.nanmedian(np.abs(f - truth)) <= 0.005
    assert np.nanmax(np.abs(f - truth)) <= 0.02
    assert np.all(np.isnan(distances(ups)))


@pytest.mark.parametrize("seed", [1, 2])
def test_in_a_wandering_hover_the_floor_is_told_from_a_wall_in_the_height_s_range_by_its_moves(
        floor_table, seed):
    """A wall at the floor's distance, the height told 8 cm high (its 15 cm spread
    covers both), the companion started in flight. Held still, nothing tells which is
    the floor (test_a_wall_inside_the_heights_range_is_not_guessed_at): neither is
    reported. Wandering by 2 cm, the floor's ripple lines up moved with the height
    and the wall's still: both are found, and neither is ever taken for the other."""
    floor_m, wall_m = 0.5, 0.5
    still, _ = wandering_flight(floor_table, floor_m, wall_m, wander_m=0.0, seed=seed)
    assert np.mean(~np.isnan(distances(still))) <= 0.05
    assert np.mean(~np.isnan(floors(still))) <= 0.05
    ups, truth = wandering_flight(floor_table, floor_m, wall_m, wander_m=0.02, seed=seed)
    d, f = distances(ups), floors(ups)
    assert np.mean(~np.isnan(d)) >= 0.3
    assert np.mean(~np.isnan(f)) >= 0.3
    assert np.nanmax(np.abs(d - wall_m)) <= 0.02
    # A floor more than 2 cm off (bench_floor's wrong floor) in at most 1 % of the
    # updates: one, as the floor became sure, in one of the seeds.
    assert np.mean(np.abs(f - truth) > 0.02) <= 0.01
    assert np.nanmedian(np.abs(f - truth)) <= 0.005


def test_a_wall_at_the_floors_apparent_distance_gives_no_distance(floor_table):
    """A wall flown into the floor's apparent distance is not guessed at: no wall
    reading while they coincide, and the reason says why."""
    floor_m = 0.5
    apparent = distance_from_path_difference_m(floor_path_difference_m(floor_m, 0.15), 0.15)
    speed = 0.08
    start = apparent + 0.16
    x = render_recording(FS_HZ, 5.0, DUTY, lambda t: start - speed * t, seed=SEED + 7,
                         geometry=Geometry(floor_height_m=floor_m)).astype(np.float32)
    est = DefaultEstimator(floor_table)
    est.set_height(floor_m, 0.05, 0.0)
    est.set_rate_hint(-speed)
    ups = []
    for i in range(0, x.size, 4096):
        ups += est.process(x[i:i + 4096], DUTY)
    ups = [e for e in ups if e.reason != "filling window"]
    truth = np.array([start - speed * e.t_s for e in ups])
    d = distances(ups)
    assert np.mean(~np.isnan(d)) > 0.2                           # the wall was found
    assert np.nanmax(np.abs(d - truth)) <= 0.02                  # and never the floor
    near = np.abs(truth - apparent) < 0.01
    assert near.any() and np.all(np.isnan(d[near]))
    assert any(e.reason == "wall and floor at the same apparent distance" for e in ups)


def test_height_ignored_values_and_no_floor_without_one(floor_table):
    est = DefaultEstimator(floor_table)
    for bad in (None, float("nan"), -1.0, 0.0):
        est.set_height(bad)
        assert est._height is None
    ups = flight(floor_table, None, 0.5, height=None)
    assert all(e.floor_m is None for e in ups)
    d = distances(ups)
    assert np.mean(np.abs(d - 0.5) <= 0.01) > 0.9


# ------------------------------------------------------------------ the vehicle's height

def rx(msg, sysid=1, compid=1):
    return m.Received(msg, sysid, compid, 0.0)


def heartbeat(armed):
    return m.Heartbeat(type=m.MAV_TYPE_QUADROTOR, autopilot=m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                       base_mode=m.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, custom_mode=4,
                       system_status=m.MAV_STATE_ACTIVE)


def lpn(z, vz=0.0):
    return m.LocalPositionNed(0, 0.0, 0.0, z, 0.0, 0.0, vz)


def test_height_from_local_position_against_the_ground_then_global_then_none():
    v = VehicleState(merge(CompanionConfig(), {"sensor": {"mic_height_on_ground_m": 0.12}}))
    v.on_message(rx(heartbeat(False)), 0.0)
    v.on_message(rx(lpn(-0.3)), 0.0)                   # EKF origin not at the ground
    assert v.height_above_floor(0.0)[:1] == (0.12,) and v.height_above_floor(0.0)[3] == "on the ground"
    v.on_message(rx(heartbeat(True)), 1.0)
    v.on_message(rx(lpn(-1.3, vz=-0.5)), 1.1)          # 1 m up, climbing at 0.5 m/s
    h, std, rate, source = v.height_above_floor(1.2)
    # The EKF's height is good near where it armed; its spread grows with the climb.
    assert (source, std) == ("local_position_ned", pytest.approx(0.13))
    assert local_height_std_m(0.0) == 0.03 and local_height_std_m(5.0) == LOCAL_HEIGHT_STD_M
    assert h == pytest.approx(1.12) and rate == pytest.approx(0.5)
    v.on_message(rx(m.GlobalPositionInt(0, 0, 0, 0, 900, 0, 0, 20)), 1.5)
    # LOCAL_POSITION_NED goes stale: the height above home takes over.
    h, std, rate, source = v.height_above_floor(2.3)
    assert source == "global_position_int" and h == pytest.approx(1.02) and rate == pytest.approx(-0.2)
    assert v.height_above_floor(3.0) is None


def test_first_heard_armed_has_no_ground_reference_and_uses_height_above_home():
    v = VehicleState(CompanionConfig())
    v.on_message(rx(heartbeat(True)), 0.0)
    v.on_message(rx(lpn(-1.0)), 0.1)
    assert v.height_above_floor(0.2) is None
    v.on_message(rx(m.GlobalPositionInt(0, 0, 0, 0, 800, 0, 0, 0)), 0.3)
    assert v.height_above_floor(0.4)[0] == pytest.approx(0.9)


def test_downward_rangefinder_first_but_not_our_own_echo():
    ds = m.DistanceSensor(0, 10, 400, 73, 0, 0, 25, 0)
    v = VehicleState(CompanionConfig())
    v.on_message(rx(heartbeat(True)), 0.0)
    v.on_message(rx(m.GlobalPositionInt(0, 0, 0, 0, 800, 0, 0, 0)), 0.1)
    v.on_message(rx(ds), 0.1)
    assert v.height_above_floor(0.2)[::3] == (0.73, "rangefinder")
    v.on_message(rx(m.DistanceSensor(0, 10, 400, 5, 0, 0, 25, 0)), 0.3)   # below its minimum
    assert v.height_above_floor(0.4)[0] == 0.73
    echo = VehicleState(merge(CompanionConfig(), {"sensor": {"report_floor": True}}))
    echo.on_message(rx(heartbeat(True)), 0.0)
    echo.on_message(rx(m.GlobalPositionInt(0, 0, 0, 0, 800, 0, 0, 0)), 0.1)
    echo.on_message(rx(ds), 0.1)
    assert echo.height_above_floor(0.2)[3] == "global_position_int"


def test_height_streams_requested_except_for_a_downward_sensor():
    v = VehicleState(CompanionConfig())
    v.on_message(rx(heartbeat(False)), 0.0)
    asked = v.streams_to_request(0.0)
    assert asked[m.MSG_ID_GLOBAL_POSITION_INT] == 100_000
    assert asked[m.MSG_ID_LOCAL_POSITION_NED] == 100_000
    down = VehicleState(merge(CompanionConfig(), {"sensor": {"orientation": 25}}))
    down.on_message(rx(heartbeat(False)), 0.0)
    assert m.MSG_ID_GLOBAL_POSITION_INT not in down.streams_to_request(0.0)
    assert down.height_above_floor(0.0) is None


# ------------------------------------------------------------------ what is sent

def test_floor_reading_flying_in_range_keepalive_on_the_ground_nothing_else():
    cfg = SensorConfig(report_floor=True, floor_min_distance_m=0.15, floor_max_distance_m=2.0)
    ok = dict(floor_m=0.734, std_m=0.004, quality=80, config=cfg)
    for state in (SensorState.MEASURING, SensorState.NO_ESTIMATE):   # the wall's state
        r = floor_reading_for(state, **ok)
        assert (r.current_distance_cm, r.min_distance_cm, r.max_distance_cm) == (73, 15, 200)
        assert r.covariance_cm2 == 1 and r.signal_quality == 80 and not r.keepalive
    for floor_m in (None, 0.10, 2.5):
        assert floor_reading_for(SensorState.MEASURING, **{**ok, "floor_m": floor_m}) is None
    for state in (SensorState.NO_AUTOPILOT, SensorState.FAULT):
        assert floor_reading_for(state, **ok) is None
    # On the ground: "out of range low" (ArduPilot's rangefinder pre-arm check passes).
    for state in (SensorState.DISARMED, SensorState.SPINNING_UP):
        r = floor_reading_for(state, **ok)
        assert r.keepalive and r.current_distance_cm == 14 and r.signal_quality == 1
        assert floor_reading_for(state, **{**ok, "config": replace(cfg, keepalive=False)}) is None


def test_report_floor_config_checks():
    with pytest.raises(ConfigError, match="sensor.report_floor"):
        merge(CompanionConfig(), {"sensor": {"report_floor": True, "orientation": 25}})
    with pytest.raises(ConfigError, match="sensor.floor_min_distance_m"):
        merge(CompanionConfig(), {"sensor": {"floor_min_distance_m": 3.0}})
    with pytest.raises(ConfigError, match="sensor.mic_height_on_ground_m"):
        merge(CompanionConfig(), {"sensor": {"report_floor": True, "mic_height_on_ground_m": 0.2}})


# ------------------------------------------------------------------ command line

def test_estimate_cli_height_gives_floor_m_and_no_phantom(floor_table, tmp_path):
    table = tmp_path / "t.npz"
    floor_table.save(table)
    wav = tmp_path / "floor.wav"
    write_wav(wav, render_recording(FS_HZ, 3.0, DUTY, None, seed=SEED + 50,
                                    geometry=Geometry(floor_height_m=0.5)), FS_HZ)
    log = tmp_path / "h.csv"
    log.write_text("t_s,height_m\n0,0.46\n3,0.47\n")

    def run(*extra):
        return subprocess.run([sys.executable, "-m", "companion", "estimate", str(wav),
                               "--calibration", str(table), "--duty", str(DUTY), *extra],
                              capture_output=True, text=True, timeout=120)

    plain = [json.loads(line) for line in run().stdout.splitlines()]
    assert sum(r["distance_m"] is not None for r in plain) > len(plain) / 2   # the floor as a wall
    for extra in (["--height-m", "0.46"], ["--height-log", str(log)]):
        rows = [json.loads(line) for line in run(*extra).stdout.splitlines()]
        assert all(r["distance_m"] is None for r in rows)
        got = [r["floor_m"] for r in rows if r["floor_m"] is not None]
        assert len(got) > len(rows) / 2 and abs(np.median(got) - 0.5) <= 0.01
    for extra, msg in ((["--height-m", "-1"], "--height-m -1 is outside"),
                       (["--height-m", "0.5", "--height-std-m", "0"], "--height-std-m 0 is outside"),
                       (["--height-log", str(tmp_path / "none.csv")], "no such height log"),
                       (["--height-m", "1", "--height-log", str(log)], "not allowed with")):
        r = run(*extra)
        assert r.returncode != 0 and msg in r.stderr and "Traceback" not in r.stderr


def test_several_reflectors_each_tracked_the_floor_among_them_without_a_height(floor_table):
    """Without a height the floor is one more reflector: the wall is reported, the floor
    is confirmed and tracked on its own as another (``others_m``), never mixed up."""
    apparent = distance_from_path_difference_m(floor_path_difference_m(0.4, 0.15), 0.15)
    ups = flight(floor_table, 0.4, 0.6, seconds=5.0)
    d = distances(ups)
    late = ups[len(ups) // 3:]
    assert np.mean(np.abs(d[len(ups) // 3:] - 0.6) <= 0.01) >= 0.9
    seen = [o for e in late for o in e.others_m]
    assert seen and np.median(np.abs(np.array(seen) - apparent)) <= 0.03
    assert all(abs(o - 0.6) > 0.05 for o in seen)          # the wall is not among them
    # With the height the floor has its own track and is not an "other" reflector.
    told = flight(floor_table, 0.4, 0.6, height=(0.4, LOCAL_HEIGHT_STD_M, 0.0), seconds=5.0)
    assert not [o for e in told for o in e.others_m if abs(o - apparent) < 0.03]


def test_height_log_is_linear_between_rows_held_after_and_unknown_before():
    from companion.cli import _height_at
    t, h = np.array([1.0, 3.0, 4.0]), np.array([0.5, 1.0, 1.0])
    assert _height_at(0.5, t, h) == (None, None)
    assert _height_at(2.0, t, h) == pytest.approx((0.75, 0.25))
    assert _height_at(3.5, t, h) == pytest.approx((1.0, 0.0))
    assert _height_at(9.0, t, h) == pytest.approx((1.0, 0.0))


def test_a_floor_under_the_calibration_is_kept_out_of_the_wall_search():
    """Calibrated on the ground (the floor 0.10 m below, a motor test): that floor is in
    every row, and flown higher its trace reads as a wall at its apparent distance
    unless the table says how high the calibration was (``calibrate --height-m``)."""
    rec = {d: render_recording(FS_HZ, 4.0, d, None, seed=SEED + 60 + i,
                               geometry=Geometry(floor_height_m=0.10))
           for i, d in enumerate(DUTIES)}
    x = render_recording(FS_HZ, 3.0, DUTY, 0.30, seed=SEED + 70).astype(np.float32)
    apparent = distance_from_path_difference_m(floor_path_difference_m(0.10, 0.15), 0.15)
    for height, phantom_expected in ((None, True), (0.10, False)):
        table = build_table(rec, FS_HZ, calibration_height_m=height)
        assert table.meta.get("calibration_height_m") == height
        est = DefaultEstimator(table)
        ups = []
        for i in range(0, x.size, 4096):
            ups += est.process(x[i:i + 4096], DUTY)
        d = distances([e for e in ups if e.reason != "filling window"])
        near_floor = np.abs(d - apparent) < 0.02
        assert near_floor.any() == phantom_expected
        if not phantom_expected:
            assert np.mean(np.abs(d - 0.30) <= 0.01) >= 0.9


def _take_off(table, top, wall_m, *, floor_r=0.9, seed=80):
    """Armed on the ground (the floor 0.10 m below), a climb at 0.4 m/s to ``top`` with
    a wall ``wall_m`` ahead, the height told as a barometer would (8 % scale error).
    Returns (every update after the window filled, the start of the hover in s)."""
    from companion.process.vehicle import local_height_std_m

    ground, rate = 0.10, 0.4
    start_s = 1.0 + (top - ground) / rate

    def height(t):
        return np.clip(ground + rate * (np.asarray(t) - 1.0), ground, top)

    x = render_recording(FS_HZ, start_s + 3.0, DUTY, wall_m, seed=SEED + seed,
                         floor_height_m=height,
                         geometry=Geometry(floor_height_m=top, floor_reflection_coefficient=floor_r)
                         ).astype(np.float32)
    est = DefaultEstimator(table)
    ups = []
    for i in range(0, x.size, 4096):
        t = (i + 2048) / FS_HZ
        told = (float(height(t)) - ground) * 1.08
        est.set_height(ground + told, local_height_std_m(told), rate * 1.08 if 1.0 < t < start_s else 0.0)
        ups += est.process(x[i:i + 4096], DUTY)
    return [e for e in ups if e.reason != "filling window"], start_s


def test_a_floor_followed_from_take_off_is_told_from_a_wall_near_it(floor_table):
    """A climb to 0.5 m with a wall 0.25 m ahead: the floor is found on the ground,
    followed up (through the wall's apparent distance), its offset learned; in the hover
    both are measured, each as itself."""
    ups, start_s = _take_off(floor_table, 0.5, 0.25)
    hover = [e for e in ups if e.t_s > start_s + 0.6]
    d, f = distances(hover), floors(hover)
    assert np.mean(np.abs(d - 0.25) <= 0.01) >= 0.9
    assert np.mean(np.abs(f - 0.5) <= 0.01) >= 0.9
    every = distances(ups)
    assert not np.any(np.abs(every[~np.isnan(every)] - 0.25) > 0.02)     # never a phantom


def test_the_floor_is_measured_again_before_the_window_has_passed_the_climb_s_end(
        floor_table):
    """The climb's end puts two speeds in the window, and the floor was not reported
    for its whole length (0.5 s: the hover's first 23 updates in the floor benchmark).
    Once the short window (0.25 s) is all after it, the floor is searched there at the
    new rate and reported, within 1 cm of the truth; the wall is unaffected."""
    ups, start_s = _take_off(floor_table, 0.5, 0.25)
    after = [e for e in ups if start_s + 0.3 <= e.t_s < start_s + 0.5]
    assert after
    f = floors(after)
    assert np.mean(~np.isnan(f)) >= 0.5, f
    assert np.all(np.abs(f[~np.isnan(f)] - 0.5) <= 0.01), f
    every = distances(ups)
    assert not np.any(np.abs(every[~np.isnan(every)] - 0.25) > 0.02)     # never a phantom


@pytest.mark.parametrize("seed", [80, 82])
def test_a_take_off_without_a_wall_gives_no_distance(floor_table, seed):
    """For half a window after lift-off the window still holds the floor where it was,
    on the ground 0.10 m below, while the floor's cells follow the height up: it read
    as a wall at 0.04-0.06 m in 6-8 updates of every take-off. The cells the floor's
    apparent distance spanned over the window are no wall's."""
    ups, _ = _take_off(floor_table, 0.5, None, seed=seed)
    assert not [(e.t_s, e.distance_m) for e in ups if e.distance_m is not None]


def test_a_wall_at_the_floors_image_with_itself_is_found_when_no_wall_hides_in_the_floor(
        floor_table):
    """A floor alone has no double image of its own; a wall hiding in its peak (at its
    apparent distance, 0.43 m for a floor 0.5 m below) would put one where a wall
    0.636 m ahead is. That place was masked whenever a floor was tracked: the wall
    there was never found, and its own double image with the floor (0.79 m) was
    reported as the wall in every update of the hover. It is masked only while the
    floor is not sure, or once a wall has been seen go into the floor's cells: here the
    floor, followed from take-off, is sure and no wall went in, and the wall is found."""
    ups, start_s = _take_off(floor_table, 0.5, 0.636, seed=83)
    hover = distances([e for e in ups if e.t_s > start_s])
    assert np.mean(np.abs(hover - 0.636) <= 0.01) >= 0.9
    assert not np.any(np.abs(hover[~np.isnan(hover)] - 0.636) > 0.02)   # never a phantom


@pytest.mark.parametrize("seed", [1, 5])
def test_started_in_the_hover_a_wall_hidden_in_the_floor_gives_no_image_as_a_wall(floor_table, seed):
    """The companion starts in the hover 0.3 m above a floor (apparent distance 0.234 m),
    a wall 0.25 m ahead hides in the floor's peak and was never seen apart from it. Its
    double image with the floor (0.37 m) sits where the floor's image with itself would:
    with Tukey's taper it was reported as the wall in 46 % (seed 1) and 82 % (seed 5)
    of the updates once the floor was sure. A floor that has not moved since it was
    found keeps that place masked; the wall and the floor are one peak: no distance."""
    x = render_recording(FS_HZ, 4.0, DUTY, 0.25, seed=SEED + 100 + seed,
                         geometry=Geometry(floor_height_m=0.3)).astype(np.float32)
    est = DefaultEstimator(floor_table)
    est.set_height(0.22, LOCAL_HEIGHT_STD_M, 0.0)          # told 8 cm low
    ups = []
    for i in range(0, x.size, 4096):
        ups += est.process(x[i:i + 4096], DUTY)
    ups = [e for e in ups if e.reason != "filling window"]
    d = distances(ups)
    assert not np.any(np.abs(d[~np.isnan(d)] - 0.25) > 0.02), d[~np.isnan(d)]
    assert any(e.reason == "wall and floor at the same apparent distance" for e in ups)


@pytest.mark.parametrize("seed", [80, 81])
def test_on_the_ground_a_wall_s_image_in_the_floor_beside_it_is_no_wall(floor_table, seed):
    """Armed 0.10 m above the floor (apparent distance 0.05 m), a wall 0.10 m ahead: its
    double image with the floor is 2.5 cm beyond it and the stronger of the two (it sits
    on the floor's harmonics), so the merged peaks held the image only, and the image
    was reported as the wall in 20 % of the updates before the hover (seed 81, Tukey's
    taper). Every nearer local maximum now counts."""
    ups, start_s = _take_off(floor_table, 0.3, 0.1, floor_r=0.9, seed=seed)
    d = distances([e for e in ups if e.t_s < start_s])
    assert d.size > 30
    assert not np.any(np.abs(d[~np.isnan(d)] - 0.1) > 0.02), d[~np.isnan(d)]


@pytest.mark.parametrize("top_m, seed", [(0.75, 82), (0.3, 85)])
def test_in_a_climb_past_a_near_wall_the_floor_is_never_the_wall(floor_table, top_m, seed):
    """A climb past a wall 0.10 m ahead: the floor's apparent distance sweeps up through
    the wall's. The track stayed with the floor's ripple after the crossing and read it
    as the wall from 0.27 m up to 0.62 m in 41 of the 93 updates before the hover (seed
    82), and once at 0.122 m (seed 85). While the floor's apparent distance crossed the
    wall's cells within the window, the peak there is both: no distance."""
    ups, start_s = _take_off(floor_table, top_m, 0.1, floor_r=0.9, seed=seed)
    d = distances(ups)
    assert not np.any(np.abs(d[~np.isnan(d)] - 0.1) > 0.02), d[~np.isnan(d)]
    hover = distances([e for e in ups if e.t_s > start_s + 0.6])
    assert np.mean(np.abs(hover - 0.1) <= 0.01) >= 0.9


@pytest.mark.parametrize("seed", [81, 82])
def test_a_weak_floor_followed_from_take_off_does_not_move_onto_a_wall_beside_it(floor_table, seed):
    """A climb to 1.0 m above a floor of R 0.6, a wall 1.0 m ahead: their apparent
    distances are 7 cm apart, and the height told 8 % high puts the floor on the wall.
    At the end of the climb the floor's cells (its gate, 6 cm wide then) took in the
    wall, the wall was dropped as the floor, and the floor track moved onto the wall
    and stayed there: the floor 7 cm high, and the floor read as the wall in 30 % of the
    hover's updates (bench_floor's worst flight). Now each stays itself."""
    ups, start_s = _take_off(floor_table, 1.0, 1.0, floor_r=0.6, seed=seed)
    t = np.array([e.t_s for e in ups])
    d, f = distances(ups), floors(ups)
    hover = t > start_s
    assert not np.any(np.abs(d[hover & ~np.isnan(d)] - 1.0) > 0.02)
    # Found in 36 % (seed 81) and 1 % before; the rest abstains while the wall is a
    # rival in the height's range (the floor not sure then): no guess either way.
    assert np.mean(np.abs(d[hover] - 1.0) <= 0.01) >= 0.25
    true_h = np.clip(0.10 + 0.4 * (t - 1.0), 0.10, 1.0)
    assert not np.any(np.abs(f - true_h)[~np.isnan(f)] > 0.02)


def test_calibrate_height_out_of_range_is_a_one_line_error(tmp_path):
    wav = tmp_path / "ff.wav"
    write_wav(wav, render_recording(FS_HZ, 3.5, 0.5, None, seed=SEED + 90), FS_HZ)
    out = tmp_path / "t.npz"
    r = subprocess.run([sys.executable, "-m", "companion", "calibrate", "--out", str(out),
                        "--recording", f"0.5={wav}", "--height-m", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--height-m 0 is outside (0, 100] m" in r.stderr and not out.exists()
