"""The clutter map: delays where the vehicle's own residue sits get their own threshold.

A tonal two-blade rotor between table rows leaves a comb residue at its blade-pass
delay (a phantom wall near ``c / (2 f_BPF)``): one threshold for every delay had to be
set high enough for it, which deafened the estimator everywhere else, and was still
crossed between rows. Calibration now finds those delays (on the first row's rpm
axis: they scale with 1 / rpm) and gives them a threshold of their own.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.estimation.calibrate import build_table
from companion.estimation.estimator import DefaultEstimator, EstimatorConfig
from sim.acoustics import SourceParams
from sim.worlds import RotorLayout, Wall, compose_microphone, distance_for_ratio, render_rotor_sources

FS_HZ = 44100
#: The detection benchmark's rotor B: two blades, tonal, an 8 kHz PWM, rpm wander.
ROTOR_B = SourceParams(rpm_max=26000.0, n_blades=2, rotor_rpm_spread=0.03, tonal_level_db=16.0,
                       pwm_frequency_hz=8000.0, pole_pairs=7, rpm_jitter=0.008,
                       broadband_tilt_db_per_octave=-3.5, level_at_half_duty_dbfs=-22.0,
                       broadband_hump_db=4.0)
LAYOUT = RotorLayout.point(0.12)
ROWS = (0.45, 0.5, 0.55, 0.6)
DUTY = 0.525                                   # half a gap off the rows
CONFIG = EstimatorConfig(source_axial_m=0.12, window_s=0.5)


def _mic(duty, seconds, session_seed, seed, distance_m=None, layout=LAYOUT):
    src = render_rotor_sources(FS_HZ, seconds, duty, ROTOR_B, session_seed=session_seed, seed=seed)
    wall = None if distance_m is None else Wall(0.85)
    return compose_microphone(src, FS_HZ, layout, wall, distance_m, seed=seed + 1)


@pytest.fixture(scope="module")
def table():
    return build_table({d: _mic(d, 10.0, 11, 20 + 2 * i) for i, d in enumerate(ROWS)}, FS_HZ,
                       config=CONFIG)


def _updates(table, x):
    return [e for e in DefaultEstimator(table, CONFIG).process(x, DUTY)
            if e.reason != "filling window"]


def test_the_comb_of_a_tonal_rotor_is_clutter_and_keeps_no_wall_quiet(table):
    clutter = table.clutter_at(0.5)
    assert clutter is not None
    ranges, clutter_thr = clutter
    assert clutter_thr > 2.0 * table.z_threshold(0.5)
    # The blade-pass delay at the first row's rpm is among the ranges.
    bpf_hz = ROTOR_B.n_blades * ROTOR_B.rpm_max * ROWS[0] ** ROTOR_B.rpm_exponent / 60.0
    assert any(lo <= 1.0 / bpf_hz <= hi for lo, hi in ranges), (1.0 / bpf_hz, ranges)
    free = _mic(DUTY, 8.0, 12, 77)       # another session, between rows
    rate = np.mean([e.distance_m is not None for e in _updates(table, free)])
    assert rate <= 0.01
    # The same table with one threshold at the quiet cells' level reads the comb as a wall.
    bare = replace(table, cfar={k: v for k, v in table.cfar.items() if k != "clutter"})
    assert bare.clutter_at(0.5) is None
    assert np.mean([e.distance_m is not None for e in _updates(bare, free)]) > 0.05


def test_a_wall_off_the_clutter_is_found_at_the_quiet_cells_threshold(table):
    d = distance_for_ratio(LAYOUT, 0.85, 10 ** (-23.0 / 20.0), 0.08, 1.0)
    x = _mic(DUTY, 8.0, 12, 77, distance_m=d)
    est = _updates(table, x)
    within = np.mean([e.distance_m is not None and abs(e.distance_m - d) <= 0.005 for e in est])
    assert within >= 0.9, (d, within)


def test_each_clutter_range_has_its_own_threshold(table):
    """One threshold for all the clutter, set by its strongest residue (the comb at the
    blade-pass delay), deafened the other ranges: a wall in a range whose own residue
    is at the quiet cells' level was never found. Each range's own threshold finds it;
    the comb's range keeps the common one (and the no-wall flight stays quiet: the
    first test)."""
    ranges = table.clutter_ranges_at(0.5)
    common = table.clutter_at(0.5)[1]
    thr = table.z_threshold(0.5)
    assert len(ranges) >= 2
    assert max(z for _, z in ranges) == pytest.approx(common)
    rel = table.relative_rpm(DUTY)
    an = DefaultEstimator(table, CONFIG).analyser
    # The farthest range (the weakest wall) whose own residue is near the quiet cells'
    # level, under half the common threshold (with the Hann taper such ranges were at
    # the quiet cells' level itself; Tukey's sharper peaks lift them a little).
    quiet = [(lo, hi) for (lo, hi), z in ranges if z <= min(0.5 * common, 1.5 * thr)]
    assert quiet, (ranges, thr)
    lo, hi = quiet[-1]
    d = float(an.distance_of_delay(0.5 * (lo + hi) / rel))       # at the flight's rpm
    x = _mic(DUTY, 8.0, 12, 77, distance_m=d)
    common_only = replace(table, cfar={**table.cfar, "clutter": {
        k: v for k, v in table.cfar["clutter"].items() if k != "z_threshold_by_range"}})
    within = {}
    for name, t in (("own", table), ("common", common_only)):
        est = _updates(t, x)
        within[name] = np.mean([e.distance_m is not None and abs(e.distance_m - d) <= 0.005
                                for e in est])
        assert not any(e.distance_m is not None and abs(e.distance_m - d) > 0.05 for e in est)
    assert within["own"] >= 0.8 and within["common"] <= 0.05, (d, within)


def test_the_map_follows_the_rpm(table):
    """Clutter delays scale with 1 / rpm: at a higher throttle the same clutter sits at
    proportionally shorter delays."""
    rpm = np.concatenate([[1.0], np.cumprod(table.tonal_scale)])
    for i, d in enumerate(ROWS):
        assert table.relative_rpm(d) == pytest.approx(rpm[i])
    assert table.relative_rpm(0.475) == pytest.approx(table.tonal_scale[0] ** 0.5)
    est = DefaultEstimator(table, CONFIG)
    an = est.analyser
    q_s = (an.j_min + np.arange(an.n_cells)) * an.dq_s
    lo_d, hi_d = ROWS[0], ROWS[-1]
    first = [q_s[np.flatnonzero(est._cell_gain(d) < 1.0)[0]] for d in (lo_d, hi_d)]
    ratio = table.relative_rpm(hi_d) / table.relative_rpm(lo_d)
    assert first[0] / first[1] == pytest.approx(ratio, rel=0.02)


def test_a_broken_clutter_map_is_a_corrupt_table(table, tmp_path):
    from companion.errors import TableError
    from companion.estimation.table import FreeFieldTable

    n_windows = len(table.cfar_window_s)
    for bad in ({"delays_s": [[0.001]], "z_threshold": [1.0] * 5}, {"delays_s": []},
                {"delays_s": [[0.001, 0.002]], "z_threshold": [1.0]},
                {"delays_s": [[0.001, 0.002]], "z_threshold": [1.0] * n_windows,
                 "z_threshold_by_range": [[1.0] * n_windows] * 2},
                {"delays_s": [[0.001, 0.002]], "z_threshold": [1.0] * n_windows,
                 "z_threshold_by_range": [[float("nan")] * n_windows]}):
        with pytest.raises(TableError, match="cfar.clutter is not a clutter map"):
            replace(table, cfar={**table.cfar, "clutter": bad})
    path = tmp_path / "t.npz"
    table.save(path)
    assert FreeFieldTable.load(path).clutter_at(0.5) == table.clutter_at(0.5)
    assert FreeFieldTable.load(path).clutter_ranges_at(0.5) == table.clutter_ranges_at(0.5)


def test_a_wall_on_the_edge_of_a_clutter_range_is_not_moved(table):
    """The map's factor steps between two cells of a wall's peak: the peak and its
    speed are located on the unscaled ripple power, so the distance does not move."""
    from companion.estimation.physics import path_difference_m

    d = distance_for_ratio(LAYOUT, 0.85, 10 ** (-14.0 / 20.0), 0.08, 1.0)
    x = _mic(DUTY, 6.0, 12, 90, distance_m=d)
    an = DefaultEstimator(table, CONFIG).analyser
    nu_s = float(path_difference_m(d, 0.12, 0.0)) / an.c_m_s * table.relative_rpm(DUTY)
    cfar = {**table.cfar, "clutter": {
        "delays_s": [[nu_s + 0.6 * an.dq_s * table.relative_rpm(DUTY), nu_s + 0.01]],
        "z_threshold": (2.0 * table.cfar_z_threshold).tolist()}}
    edged = replace(table, cfar=cfar)
    est = DefaultEstimator(edged, CONFIG)
    gain = est._cell_gain(DUTY)
    k = int(round(an.cell_of_distance(d)))
    assert gain[k - 1] == gain[k] == 1.0 and gain[k + 1] == pytest.approx(0.5)
    bare = replace(table, cfar={k: v for k, v in table.cfar.items() if k != "clutter"})
    medians = []
    for t in (edged, bare):
        ds = [e.distance_m for e in DefaultEstimator(t, CONFIG).process(x, DUTY)
              if e.distance_m is not None]
        assert len(ds) > 200
        medians.append(float(np.median(ds)))
    assert abs(medians[0] - d) < 0.0005 and abs(medians[0] - medians[1]) < 0.0003, (d, medians)
