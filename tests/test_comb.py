"""The rotor lines' comb (``companion/estimation/comb.py``): a peak at ``q`` with a
peak at ``2 q`` stronger than a single reflection's harmonic is no wall.

A four-rotor vehicle with tonal two-blade rotors, in a flight whose per-rotor rpm
pattern is not the calibration's, left a "wall" at ``c / (2 f_BPF)`` in 84 % of no-wall
updates of the detection benchmark (3.4 times above the threshold)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.errors import TableError
from companion.estimation.calibrate import build_table
from companion.estimation.comb import CombMemory, comb_cells
from companion.estimation.estimator import DefaultEstimator, EstimatorConfig, RippleAnalyser
from companion.estimation.physics import path_difference_m
from companion.estimation.table import FreeFieldTable
from sim.worlds import RotorLayout, compose_microphone, distance_for_ratio, render_rotor_sources
from test_clutter import ROTOR_B, _mic

FS_HZ = 44100
NFFT = 2048
CONFIG = EstimatorConfig(source_axial_m=0.12)
C_M_S = CONFIG.speed_of_sound_m_s
#: Four rotors around the microphone's axis; the estimator is told the nearer pair.
QUAD = RotorLayout.quad(centre_axial_m=0.12, arm_axial_m=0.08, arm_lateral_m=0.08)
QUAD_CONFIG = EstimatorConfig(source_axial_m=0.04, source_lateral_m=0.08)
ROWS = (0.475, 0.525, 0.575, 0.625)
DUTY = 0.55                                    # half a gap off the rows


@pytest.fixture(scope="module")
def analyser():
    return RippleAnalyser(np.fft.rfftfreq(NFFT, 1.0 / FS_HZ), CONFIG)


def _comb(an, diff_db):
    """Comb cells anywhere (no table to say where the comb can sit)."""
    z = an.analyse(diff_db, an.all_valid, extended=True)
    return comb_cells(z, an.j_min, an.n_cells, an.harmonic_limit, 2 * CONFIG.zero_pad)


def _noise_db(an, seed, std_db=0.4):
    return np.random.default_rng(seed).normal(0.0, std_db, an.freqs_hz.size)


@pytest.mark.parametrize("distance_m", [0.05, 0.15, 0.3, 0.6, 1.0])
@pytest.mark.parametrize("a", [0.05, 0.3, 0.7])
def test_a_single_reflection_is_no_comb(analyser, distance_m, a):
    """However strong: its second harmonic is (a / 2)^2 of its ripple, below the limit."""
    an = analyser
    path_m = float(path_difference_m(distance_m, CONFIG.source_axial_m))
    tau = path_m / C_M_S
    # No wall reflects more than all: R 0.95 at most.
    a = min(a, 0.95 * CONFIG.source_axial_m / (CONFIG.source_axial_m + path_m))
    ripple = 20.0 * np.log10(np.abs(1.0 + a * np.exp(-2j * np.pi * an.freqs_hz * tau)))
    assert _comb(an, ripple + _noise_db(an, seed=int(distance_m * 100))) is None


def _line_comb_db(an, f0_hz, height_db=2.0, width_hz=15.0):
    """Narrow residues every ``f0_hz``: lines of another rpm pattern than the table's."""
    f = an.freqs_hz
    offset = (f + 0.5 * f0_hz) % f0_hz - 0.5 * f0_hz
    return height_db * np.exp(-0.5 * (offset / width_hz) ** 2)


def test_a_comb_of_narrow_lines_is_found_at_its_delay_and_its_double(analyser):
    an = analyser
    f0 = 630.0
    mask = _comb(an, _line_comb_db(an, f0) + _noise_db(an, seed=1))
    assert mask is not None
    for k in (1, 2):
        cell = int(round(k / f0 / an.dq_s)) - an.j_min
        assert mask[cell - 1:cell + 2].all()
    # Nothing away from the comb's delays.
    cells = np.flatnonzero(mask) + an.j_min
    assert np.all(np.min(np.abs(cells[:, None] * an.dq_s * f0 - np.arange(1, 12)[None, :]),
                         axis=1) < 0.08)


def test_a_wall_at_twice_the_delay_of_a_weaker_residue_is_kept(analyser):
    """The second peak stronger than the first is a wall of its own, not a harmonic."""
    an = analyser
    f0 = 630.0
    tau = 2.0 / f0
    wall = 20.0 * np.log10(np.abs(1.0 + 0.1 * np.exp(-2j * np.pi * an.freqs_hz * tau)))
    residue = _line_comb_db(an, f0, height_db=0.5, width_hz=200.0)   # broad: no harmonics
    mask = _comb(an, wall + residue + _noise_db(an, seed=2))
    cell = int(round(tau / an.dq_s)) - an.j_min
    assert mask is None or not mask[cell - 2:cell + 3].any()


def test_a_wall_and_its_image_in_the_floor_at_twice_its_delay_are_no_comb_when_told(analyser):
    """A wall 0.6 m ahead of a vehicle 1.1 m up has its double reflection in the floor
    near twice its delay (1.22 m) and nearly as strong: a comb pair to the test, and the
    wall was lost for seconds. Told where the wall's floor image lies (``echo_of``),
    the pair is that image, not a comb."""
    an = analyser
    tau = float(path_difference_m(0.6, CONFIG.source_axial_m)) / C_M_S
    tau_image = 2.04 * tau
    f = an.freqs_hz
    diff = 20.0 * np.log10(np.abs(1.0 + 0.1 * np.exp(-2j * np.pi * f * tau)
                                  + 0.07 * np.exp(-2j * np.pi * f * tau_image)))
    diff = diff + _noise_db(an, seed=3, std_db=0.2)
    z = an.analyse(diff, an.all_valid, extended=True)
    cell = int(round(tau / an.dq_s)) - an.j_min
    image = int(round(tau_image / an.dq_s)) - an.j_min
    args = (z, an.j_min, an.n_cells, an.harmonic_limit, 2 * CONFIG.zero_pad)
    mask = comb_cells(*args)
    assert mask is not None and mask[cell - 1:cell + 2].any()          # taken for a comb
    told = comb_cells(*args, echo_of=lambda k: (image - 3, image + 4) if abs(k - cell) <= 3
                      else None)
    assert told is None or not told[cell - 2:cell + 3].any()
    # An echo placed elsewhere excuses nothing.
    assert comb_cells(*args, echo_of=lambda k: (image + 40, image + 50))[cell - 1:cell + 2].any()


def test_the_memory_averages_what_it_holds_until_it_is_full():
    mem = CombMemory(window_s=0.5)
    assert mem.update(0.0, np.full(4, 3.0)) is None
    assert mem.update(0.25, np.full(4, 1.0)) is None         # not yet a second window
    mean, significance = mem.update(0.5, np.full(4, 2.0))
    assert mean == pytest.approx(np.full(4, 2.0))
    two = significance(5)
    # The mean of two windows' noise needs more to stand out than of four, and the
    # largest of more cells more than of fewer.
    _, significance = [mem.update(t, np.full(4, 2.0)) for t in (1.0, 1.5)][-1]
    assert two > significance(5) > 1.0
    assert significance(20) > significance(5)
    # Time going back (a new stream) starts it again.
    assert mem.update(1.0, np.ones(4)) is None


def _quad_mic(duty, seconds, session_seed, seed, distance_m=None):
    return _mic(duty, seconds, session_seed, seed, distance_m, layout=QUAD)


@pytest.fixture(scope="module")
def quad_table():
    cal = {d: _quad_mic(d, 6.0, session_seed=1, seed=10 + 2 * i) for i, d in enumerate(ROWS)}
    return build_table(cal, FS_HZ, config=QUAD_CONFIG)


def test_four_tonal_rotors_in_a_new_flight_give_no_wall(quad_table):
    """Without the comb test this world read a wall near 0.29 m in most updates."""
    x = _quad_mic(DUTY, 12.0, session_seed=3, seed=50)
    out = DefaultEstimator(quad_table, QUAD_CONFIG).process(x, DUTY)
    with_distance = [e.distance_m for e in out if e.distance_m is not None]
    assert len(with_distance) <= 0.01 * len(out), sorted(with_distance)[:10]


def test_a_wall_beside_the_comb_is_still_found(quad_table):
    """-18 dB (0.32 m), between the comb's first two teeth (near 0.29 and 0.57 m): the
    comb takes nothing from it."""
    d = distance_for_ratio(QUAD, 0.85, 10.0 ** (-18.0 / 20.0), 0.08, 1.0)
    x = _quad_mic(DUTY, 6.0, session_seed=2, seed=30, distance_m=d)
    out = [e for e in DefaultEstimator(quad_table, QUAD_CONFIG).process(x, DUTY) if e.t_s > 1.0]
    within = sum(e.distance_m is not None and abs(e.distance_m - d) <= 0.005 for e in out)
    assert within >= 0.9 * len(out)


def test_calibration_stores_where_the_comb_can_sit_and_the_estimator_moves_it_with_rpm(quad_table,
                                                                                      tmp_path):
    comb = quad_table.line_comb_delays_s
    assert comb and all(0.0 < lo < hi for lo, hi in comb)
    quad_table.save(tmp_path / "t.npz")
    assert np.allclose(FreeFieldTable.load(tmp_path / "t.npz").line_comb_delays_s, comb)
    est = DefaultEstimator(quad_table, QUAD_CONFIG)
    an = est.analyser
    # The first tooth (near 1 / f_BPF at the first row) moves to a shorter delay at a
    # higher throttle, as the rotor lines do.
    first = [np.flatnonzero(est._comb_candidates(d))[0] for d in (ROWS[0], ROWS[-1])]
    assert first[1] < first[0]
    assert est._comb_candidates(ROWS[0]).shape == (an.n_cells,)


def test_a_table_without_comb_delays_has_no_comb_test(quad_table):
    """Tables made before: the estimator works as it did (no comb is looked for)."""
    old = replace(quad_table, cfar={k: v for k, v in quad_table.cfar.items() if k != "line_comb_s"})
    assert old.line_comb_delays_s is None
    assert DefaultEstimator(old, QUAD_CONFIG)._comb_candidates(DUTY) is None


@pytest.mark.parametrize("comb", [[0.001], [[0.001, "x"]], "ranges", [[0.001, float("nan")]]])
def test_corrupt_comb_delays_are_a_table_error(quad_table, comb):
    with pytest.raises(TableError, match="line_comb_s"):
        replace(quad_table, cfar=dict(quad_table.cfar, line_comb_s=comb))


def test_a_comb_found_once_is_held_while_its_tooth_dips_for_an_update():
    """The wall-calibration benchmark's quadrotor, told only the rotors' centre (1 s
    window, rows every 0.05, one calibration session): its comb's second tooth dipped
    below one update's floor (0.17-0.24 of the first, floor 0.25) for 0.35 s, before the
    comb's average was ready, and the comb read as a wall at 0.28 m in 6 % of the no-wall
    updates."""
    centre = EstimatorConfig(source_axial_m=0.12, max_distance_m=1.2, window_s=1.0)

    def mic(duty, seconds, session_seed, seed):
        src = render_rotor_sources(FS_HZ, seconds, duty, ROTOR_B, session_seed=session_seed,
                                   seed=seed)
        return compose_microphone(src, FS_HZ, QUAD, None, None, mic_noise_dbfs=-72.0,
                                  seed=seed + 10)

    table = build_table({d: mic(d, 8.0, 2001, 2010 + i) for i, d in enumerate((0.45, 0.5, 0.55))},
                        FS_HZ, config=centre)
    x = mic(0.525, 3.0, 2003, 2050)
    out = [e for e in DefaultEstimator(table, centre).process(x, 0.525)
           if e.reason != "filling window"]
    assert not [e.distance_m for e in out if e.distance_m is not None]


def test_a_temperature_change_that_moves_the_searched_cells_keeps_the_estimator_running(
        quad_table):
    """The searched range is set in metres: a warmer air moves it to other cells (1003
    -> 970 here). The per-cell state kept for the comb and the clutter gain was for the
    old cells, and the next update raised a broadcasting ValueError (the companion
    takes the temperature from the autopilot in flight)."""
    x = _quad_mic(DUTY, 6.0, session_seed=3, seed=50)
    est = DefaultEstimator(quad_table, QUAD_CONFIG)
    est.process(x[:x.size // 2], DUTY)
    n_cells = est.analyser.n_cells
    est.set_temperature_c(40.0)
    assert est.analyser.n_cells != n_cells
    out = est.process(x[x.size // 2:], DUTY)
    assert out and not [e.distance_m for e in out if e.distance_m is not None]
