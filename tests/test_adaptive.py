"""The adaptive window (``companion/estimation/adaptive.py``): a steady wall the
configured window cannot see is found over the long one; while anything moves the
configured window's estimates are reported unchanged."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.estimation.adaptive import AdaptiveEstimator
from companion.estimation.estimator import DefaultEstimator, EstimatorConfig, make_estimator
from conftest import BETWEEN_ROWS_DUTY, FS_HZ, simulate
from sim.acoustics import Geometry

ADAPTIVE = EstimatorConfig(adaptive_window_s=1.5)
#: A weak wall: R 0.25 at 0.5 m with the source 0.15 m behind the microphone,
#: a = R s / (s + 2 d) = -30.7 dB.
WEAK = Geometry(reflection_coefficient=0.25)
WALL_M = 0.5


def shares(estimates, truth_m, after_s=2.0):
    """(within 5 mm, off by more than 5 cm) shares of the updates after ``after_s``."""
    out = [e for e in estimates if e.t_s > after_s]
    within = sum(e.distance_m is not None and abs(e.distance_m - truth_m) <= 0.005 for e in out)
    wrong = sum(e.distance_m is not None and abs(e.distance_m - truth_m) > 0.05 for e in out)
    return within / len(out), wrong / len(out)


@pytest.fixture(scope="module")
def weak_wall():
    return simulate(FS_HZ, 5.0, BETWEEN_ROWS_DUTY, WALL_M, seed=77, geometry=WEAK)


def test_make_estimator_gives_the_adaptive_one_when_asked(table_44k):
    assert isinstance(make_estimator("default", table_44k, ADAPTIVE), AdaptiveEstimator)
    assert isinstance(make_estimator("default", table_44k, EstimatorConfig()), DefaultEstimator)


def test_a_steady_wall_the_configured_window_misses_is_found_over_the_long_window(table_44k,
                                                                                  weak_wall):
    short = make_estimator("default", table_44k, EstimatorConfig())
    adaptive = make_estimator("default", table_44k, ADAPTIVE)
    within_short, _ = shares(short.process(weak_wall, BETWEEN_ROWS_DUTY), WALL_M)
    within, wrong = shares(adaptive.process(weak_wall, BETWEEN_ROWS_DUTY), WALL_M)
    assert within_short < 0.2
    assert within >= 0.9 and wrong == 0.0
    assert adaptive.n_long > 0


def test_while_the_vehicle_moves_the_configured_window_is_reported_unchanged(table_44k,
                                                                             weak_wall):
    """A rate hint above STEADY_M_S: every estimate is the configured window's, field
    for field (the long window smears a moving scene)."""
    x = simulate(FS_HZ, 3.0, BETWEEN_ROWS_DUTY, 0.3, seed=78)
    short = DefaultEstimator(table_44k, EstimatorConfig())
    adaptive = make_estimator("default", table_44k, ADAPTIVE)
    got, want = [], []
    for i in range(0, x.size, 2048):
        for est, out in ((short, want), (adaptive, got)):
            est.set_rate_hint(0.2)
            out += est.process(x[i:i + 2048], BETWEEN_ROWS_DUTY)
    assert len(got) == len(want) > 100
    assert got == want
    assert adaptive.n_long == 0


def test_no_wall_stays_no_wall(table_44k):
    x = simulate(FS_HZ, 6.0, BETWEEN_ROWS_DUTY, None, seed=79)
    out = [e for e in make_estimator("default", table_44k, ADAPTIVE).process(x, BETWEEN_ROWS_DUTY)
           if e.reason != "filling window"]
    assert sum(e.distance_m is not None for e in out) <= 0.01 * len(out)


@pytest.mark.parametrize("window_s, adaptive_s", [(0.5, 0.5), (0.5, 0.3), (0.5, 2.5)])
def test_an_adaptive_window_not_longer_than_the_window_or_beyond_2_s_is_refused(window_s,
                                                                               adaptive_s):
    with pytest.raises(ConfigError, match="adaptive_window_s"):
        EstimatorConfig(window_s=window_s, adaptive_window_s=adaptive_s)


def test_a_steady_floor_the_configured_window_misses_is_found_over_the_long_window(table_44k):
    """A floor 1 m below reflecting 0.5, the height told still: the 0.5 s window alone
    (no floor window) finds it in under half the updates, the adaptive one in nearly
    all, within 1 cm, and neither reads it as a wall. (The default's own floor window,
    2 s, finds it too: tests/test_floor.py.)"""
    height_m = 1.0
    x = simulate(FS_HZ, 5.0, BETWEEN_ROWS_DUTY, None, seed=81,
                 geometry=Geometry(floor_height_m=height_m, floor_reflection_coefficient=0.5))
    found = {}
    for name, config in (("short", EstimatorConfig(floor_window_s=0.0)),
                         ("adaptive", replace(ADAPTIVE, floor_window_s=0.0))):
        est = make_estimator("default", table_44k, config)
        out = []
        for i in range(0, x.size, 4096):
            est.set_height(height_m, 0.05, 0.0)
            out += est.process(x[i:i + 4096], BETWEEN_ROWS_DUTY)
        out = [e for e in out if e.t_s > 2.0]
        assert all(e.distance_m is None for e in out)
        found[name] = sum(e.floor_m is not None and abs(e.floor_m - height_m) <= 0.01
                          for e in out) / len(out)
    assert found["short"] < 0.5 and found["adaptive"] >= 0.9


def test_a_climbing_vehicle_gets_the_configured_windows_floor(table_44k):
    """The height's rate above STEADY_M_S: the floor is the configured window's."""
    x = simulate(FS_HZ, 3.0, BETWEEN_ROWS_DUTY, None, seed=82,
                 geometry=Geometry(floor_height_m=0.8, floor_reflection_coefficient=0.9))
    short = DefaultEstimator(table_44k, EstimatorConfig())
    adaptive = make_estimator("default", table_44k, ADAPTIVE)
    got, want = [], []
    for i in range(0, x.size, 4096):
        for est, out in ((short, want), (adaptive, got)):
            est.set_height(0.8, 0.05, 0.3)
            out += est.process(x[i:i + 4096], BETWEEN_ROWS_DUTY)
    assert [e.floor_m for e in got] == [e.floor_m for e in want]
    assert adaptive.n_long_floor == 0


def test_the_floor_is_chosen_apart_from_the_wall(table_44k):
    """The long window's wall with the configured window's floor (and the reverse): one
    window's missing floor never hides the other's."""
    from companion.estimation.estimator import Estimate

    adaptive = make_estimator("default", table_44k, ADAPTIVE)
    short = Estimate(t_s=5.0, distance_m=None, quality=0, floor_m=0.80, floor_std_m=0.003,
                     floor_quality=60)
    long = Estimate(t_s=5.0, distance_m=0.50, quality=70, std_m=0.002, velocity_m_s=0.0)
    out = adaptive._pick(short, long)
    assert (out.distance_m, out.floor_m, out.floor_quality) == (0.50, 0.80, 60)
    short = Estimate(t_s=5.0, distance_m=0.30, quality=70, std_m=0.002, velocity_m_s=0.0)
    long = Estimate(t_s=5.0, distance_m=None, quality=0, floor_m=0.81, floor_std_m=0.002,
                    floor_quality=80)
    out = adaptive._pick(short, long)
    assert (out.distance_m, out.floor_m, out.floor_quality) == (0.30, 0.81, 80)



def test_the_long_window_searches_still_walls_only_and_reports_its_own_peak(table_44k,
                                                                            weak_wall,
                                                                            monkeypatch):
    """The long window never runs the motion search (most of an update's cost, and
    not needed for the still walls it is used for), and its distance is its peak's,
    not moved by the track's noisy speed times its long lag."""
    adaptive = make_estimator("default", table_44k, ADAPTIVE)
    assert adaptive.long.still_only and not adaptive.short.still_only
    calls = []
    original = adaptive.long.analyser.analyse_moving
    monkeypatch.setattr(adaptive.long.analyser, "analyse_moving",
                        lambda *a, **kw: calls.append(1) or original(*a, **kw))
    assert shares(adaptive.process(weak_wall, BETWEEN_ROWS_DUTY), WALL_M)[0] >= 0.9
    assert adaptive.n_long > 0 and not calls

    long_window = DefaultEstimator(table_44k, EstimatorConfig(window_s=1.5), still_only=True)
    found = [e for e in long_window.process(weak_wall, BETWEEN_ROWS_DUTY)
             if e.distance_m is not None]
    assert len(found) > 50
    assert all(e.distance_m == e.measured_m for e in found)
    within, wrong = shares(found, WALL_M, after_s=0.0)
    assert within >= 0.95 and wrong == 0.0


def test_the_long_window_follows_a_track_only_where_it_would_also_start_one(table_44k):
    """Its gate keeps the full threshold (a lower gate threshold let the vehicle's own
    residue, integrated over 1.5 s, be followed as a wall), and the clutter map's cells
    are searched by the configured window only."""
    x = simulate(FS_HZ, 3.0, BETWEEN_ROWS_DUTY, WALL_M, seed=80)
    adaptive = make_estimator("default", table_44k, ADAPTIVE)
    gates = {"short": [], "long": []}

    def recorded(search, found):
        def wrapper(*args, **kwargs):
            out = search(*args, **kwargs)
            found.append(out[0])
            return out
        return wrapper

    for name, found in gates.items():
        est = getattr(adaptive, name)
        est._search_gate = recorded(est._search_gate, found)
    adaptive.process(x, BETWEEN_ROWS_DUTY)
    long_found = [d for d in gates["long"] if d is not None]
    short_found = [d for d in gates["short"] if d is not None]
    assert long_found and short_found
    assert all(d.threshold_z == adaptive.long.threshold_z for d in long_found)
    assert all(d.threshold_z < adaptive.short.threshold_z for d in short_found)
    # A table whose clutter map covers 1-2 ms at every window.
    n = table_44k.cfar_window_s.size
    cluttered = replace(table_44k, cfar={**table_44k.cfar, "clutter": {
        "delays_s": [[0.001, 0.002]], "z_threshold": [99.0] * n}})
    adaptive = make_estimator("default", cluttered, ADAPTIVE)
    long_gain = adaptive.long._cell_gain(0.5)
    short_gain = adaptive.short._cell_gain(0.5)
    hit = short_gain < 1.0
    assert hit.any() and np.array_equal(hit, long_gain < 1.0)
    assert long_gain[hit].max() < 1e-3 < short_gain[hit].min()
