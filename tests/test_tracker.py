"""The wall tracker on its own: confirmation, gating, lag removal, loss."""

import numpy as np
import pytest

from companion.errors import ConfigError
from companion.estimation.estimator import config_from_mapping
from companion.estimation.tracker import Detection, TrackerConfig, WallTracker

DT = 1024 / 44100


def det(d, std=0.001):
    return Detection(d, std, 100.0, 20.0)


def test_isolated_detections_are_never_reported():
    tr = WallTracker()
    outs = []
    for i in range(200):
        d = 0.2 + 0.37 * ((i * 7919) % 13)      # jumps around: never consistent
        outs.append(tr.update(i * DT, None, det(d) if i % 2 == 0 else None, 0.25))
    assert all(o is None for o in outs)
    assert not tr.confirmed


def test_confirmation_needs_m_of_n_consistent_hits():
    tr = WallTracker(TrackerConfig(confirm_hits=3, confirm_window=4))
    assert tr.update(0 * DT, None, det(0.40), 0.0) is None
    assert tr.update(1 * DT, None, det(0.401), 0.0) is None
    assert not tr.confirmed
    tr.update(2 * DT, None, det(0.399), 0.0)
    assert tr.confirmed
    out = tr.update(3 * DT, det(0.400), None, 0.0)
    assert out is not None and out[0] == pytest.approx(0.40, abs=0.002)


def test_marginal_detections_need_the_longer_confirmation():
    # z 1.2 times the threshold, as a noise peak that barely crosses: 3 of 4 are not
    # enough, 6 of the last 8 are; one strong hit among them does not shorten it.
    cfg = TrackerConfig()
    tr = WallTracker(cfg)
    weak = Detection(0.40, 0.001, 24.0, 20.0)
    strong = Detection(0.40, 0.001, 100.0, 20.0)
    hits = tr.confirm_hits_weak
    for i in range(hits - 1):
        tr.update(i * DT, None, strong if i == 2 else weak, 0.0)
        assert not tr.confirmed, i
    tr.update((hits - 1) * DT, None, weak, 0.0)
    assert tr.confirmed


@pytest.mark.parametrize("window_updates, window, hits", [(21, 8, 6), (43, 17, 13), (4, 4, 3)])
def test_the_longer_confirmation_spans_a_share_of_the_window(window_updates, window, hits):
    tr = WallTracker(TrackerConfig(), window_updates)
    assert (tr.confirm_window_weak, tr.confirm_hits_weak) == (window, hits)


@pytest.mark.parametrize("key, value", [("confirm_weak_share", 0.0), ("confirm_weak_share", 1.5),
                                        ("confirm_weak_of_window", -0.1), ("strong_margin", -1.0)])
def test_a_confirmation_setting_out_of_range_is_a_config_error(key, value):
    with pytest.raises(ConfigError, match=f"estimator.{key} = "):
        config_from_mapping({key: value})


def test_marginal_hits_with_gaps_confirm_only_as_m_of_the_longer_window():
    cfg = TrackerConfig()
    weak = Detection(0.40, 0.001, 24.0, 20.0)
    tr = WallTracker(cfg)
    # Three hits, three misses, ...: 3 of 4 again and again, never 6 of 8.
    for i in range(60):
        tr.update(i * DT, None, weak if i % 6 < 3 else None, 0.0)
    assert not tr.confirmed


@pytest.mark.parametrize("speed_m_s", [-0.26, 0.26])
def test_averaging_lag_is_removed_for_a_moving_wall(speed_m_s):
    lag_s = 0.25
    tr = WallTracker()
    errors = []
    for i in range(300):
        t = i * DT
        truth_now = 0.5 + speed_m_s * t
        measured = truth_now - speed_m_s * lag_s      # what a window-averaged peak reports
        g = det(measured)
        out = tr.update(t, g if tr.confirmed else None, None if tr.confirmed else g, lag_s)
        if out is not None and i > 100:
            errors.append(out[0] - truth_now)
    assert errors and max(abs(e) for e in errors) < 0.002


def test_track_dropped_after_coasting():
    tr = WallTracker(TrackerConfig(coast_s=0.3))
    for i in range(5):
        tr.update(i * DT, det(0.3) if tr.confirmed else None, None if tr.confirmed else det(0.3), 0.0)
    assert tr.confirmed
    t = 5 * DT                      # last hit at 4 * DT
    while t < 4 * DT + 0.29:
        assert tr.update(t, None, None, 0.0) is None
        t += DT
    assert tr.confirmed
    tr.update(t + 0.05, None, None, 0.0)
    assert not tr.confirmed


def test_moving_search_detections_confirm_apart_and_only_when_strong():
    """The estimator's search for moving walls (12 speed hypotheses over the whole
    range) passes its detections as ``moving``: they confirm over their own recent
    updates, so stray ones do not hold up the plain search's confirmation (nor the
    reverse), and only strong ones (``strong_margin`` times their threshold) confirm:
    marginal peaks there are as likely the vehicle's own wandering residue."""
    weak = lambda d: Detection(d, 0.001, 1.2 * 20.0, 20.0)
    strong = lambda d: Detection(d, 0.001, 2.0 * 20.0, 20.0)
    # Marginal moving detections never confirm, however many; as plain ones they do.
    for kind, confirms in (("moving", False), ("other", True)):
        tr = WallTracker(window_updates=21)
        for i in range(12):
            tr.update(i * DT, None, weak(0.5) if kind == "other" else None, 0.0,
                      moving=weak(0.5) if kind == "moving" else None)
        assert tr.confirmed is confirms, kind
    # Strong moving detections confirm after 3 of 4.
    tr = WallTracker(window_updates=21)
    for i in range(3):
        tr.update(i * DT, None, None, 0.0, moving=strong(0.6 + 0.002 * i))
    assert tr.confirmed and tr.position_m == pytest.approx(0.604, abs=0.002)
    # Stray moving detections elsewhere do not delay the plain wall's 3 of 4.
    tr = WallTracker(window_updates=21)
    for i in range(3):
        tr.update(i * DT, None, strong(0.3), 0.0, moving=strong(0.9 - 0.1 * i))
    assert tr.confirmed and tr.position_m == pytest.approx(0.3, abs=0.002)


@pytest.mark.parametrize("every_update", [True, False])
@pytest.mark.parametrize("z_over_threshold, replaced", [(1.2, False), (2.0, True)])
def test_only_a_strong_nearer_reflector_replaces_a_track(z_over_threshold, replaced,
                                                         every_update):
    """A track at 0.74 m, hit in every update or in 3 of 4, and, outside its gate, a
    nearer reflector steady at 0.15 m in every update. A strong one is the wall's
    nearer image and takes over (a wall-floor double reflection lies farther); a
    marginal one (z 1.2 times its threshold) is the vehicle's own residue: on PX4 SIH
    such peaks took over a wall 0.74 m ahead while it was heard, and in an update
    that missed it, and 0.16-0.18 m went out as DISTANCE_SENSOR."""
    tr = WallTracker()
    for i in range(4):
        tr.update(i * DT, None, det(0.74), 0.0)
    assert tr.confirmed
    nearer = Detection(0.15, 0.001, 20.0 * z_over_threshold, 20.0)
    outs = [tr.update(i * DT, det(0.74) if every_update or i % 4 else None, nearer, 0.0)
            for i in range(4, 24)]
    assert (tr.position_m < 0.5) is replaced
    if replaced:
        # The update that hands the track over reports nothing (its distance would be
        # the old track's, moved by the new one's speed), none before it is the new one.
        taken = next(i for i, o in enumerate(outs) if o is None or o[0] < 0.5)
        assert outs[taken] is None
        if every_update:
            assert all(o[0] == pytest.approx(0.74, abs=0.002) for o in outs[:taken])
    if not replaced:
        got = [o for o in outs if o is not None]
        assert len(got) >= (20 if every_update else 15)
        assert all(o[0] == pytest.approx(0.74, abs=0.002) for o in got)


@pytest.mark.parametrize("still", [False, True])
def test_a_still_track_keeps_a_still_wall_s_speed_at_zero_over_a_long_lag(still):
    """A long window's distances (1.5 s averages, 0.74 s late) with a few mm of noise:
    the moving model's speed wandered, and its distance spread grew until the gate
    outgrew ``gate_max_m``; the still model (the adaptive window's long one) stays put."""
    rng = np.random.default_rng(5)
    lag_s, dt = 0.743, 512 / 22050
    tr = WallTracker(still=still)
    speeds, spreads = [], []
    for i in range(300):
        g = Detection(0.5 + 0.003 * rng.standard_normal(), 0.00075, 40.0, 17.0)
        out = tr.update(i * dt, g if tr.confirmed else None, None if tr.confirmed else g, lag_s)
        if out is not None:
            speeds.append(abs(tr.velocity_m_s))
            spreads.append(out[1])
    if still:
        assert len(speeds) == 297 and max(speeds) == 0.0 and max(spreads) < 0.005
    else:
        assert max(spreads) > 0.05          # what the still model is for


def test_a_steered_track_moves_at_the_speed_it_is_told_from_its_last_update():
    """The floor's track takes the climb rate from the height (WallTracker.steer): its
    gate moves at that speed, its position kept; a still-only tracker ignores it."""
    tr = WallTracker(TrackerConfig())
    for k in range(8):
        tr.update(0.1 * k, None, Detection(0.5, 0.002, 30.0, 10.0), 0.0)
    assert tr.confirmed and abs(tr.velocity_m_s) < 0.01
    before = tr.position_m
    tr.steer(0.4, 0.01)
    assert tr.position_m == before and tr.velocity_m_s == 0.4
    centre, _ = tr.gate(0.7 + 0.25, 0.0, 0.002)
    assert centre == pytest.approx(before + 0.4 * 0.25, abs=1e-9)
    still = WallTracker(TrackerConfig(), still=True)
    for k in range(8):
        still.update(0.1 * k, None, Detection(0.5, 0.002, 30.0, 10.0), 0.0)
    still.steer(0.4, 0.01)
    assert still.velocity_m_s == 0.0
