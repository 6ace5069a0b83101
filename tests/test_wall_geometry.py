"""Wall calibration: the source position learned at measured wall distances.

Four rotors around the microphone leave one blended ripple; told their centre (the
natural guess), the estimator reads every wall about 2 cm short. Recordings at two
measured distances give the mapping the rotors really produce.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from companion.estimation.calibrate import build_table, learn_wall_geometry
from companion.errors import CalibrationError, TableError
from companion.estimation.estimator import DefaultEstimator, EstimatorConfig
from companion.estimation.table import FreeFieldTable
from sim.acoustics import SourceParams, write_wav
from sim.worlds import RotorLayout, Wall, compose_microphone, render_rotor_sources

FS_HZ = 44100
#: A quadrotor: two rotors 0.04 m and two 0.20 m behind the microphone, 0.08 m beside.
QUAD = RotorLayout.quad(centre_axial_m=0.12, arm_axial_m=0.08, arm_lateral_m=0.08)
ROTOR = SourceParams(rpm_max=19000.0, n_blades=3, rotor_rpm_spread=0.02, tonal_level_db=14.0,
                     pwm_frequency_hz=12000.0, pole_pairs=6, rpm_jitter=0.005,
                     broadband_tilt_db_per_octave=-2.0, level_at_half_duty_dbfs=-20.0)
DUTIES = (0.45, 0.5, 0.55)
TEST_DUTY = 0.525
#: What the user would guess: the rotors' centre, on the axis.
CENTRE = EstimatorConfig(source_axial_m=0.12, source_lateral_m=0.0, max_distance_m=1.2,
                         window_s=1.0)
CAL_WALLS_M = (0.15, 0.5)
TEST_WALLS_M = (0.1, 0.3, 0.6, 1.0)


def _session(seconds, duty, session_seed, seed):
    return render_rotor_sources(FS_HZ, seconds, duty, ROTOR, session_seed=session_seed, seed=seed)


def _mic(sources, distance_m, seed):
    wall = None if distance_m is None else Wall(0.85)
    return compose_microphone(sources, FS_HZ, QUAD, wall, distance_m, seed=seed)


@pytest.fixture(scope="module")
def quad_table() -> FreeFieldTable:
    cal = {d: _mic(_session(8.0, d, 11, 20 + i), None, 30 + i) for i, d in enumerate(DUTIES)}
    return build_table(cal, FS_HZ, config=CENTRE)


@pytest.fixture(scope="module")
def wall_recordings() -> dict[float, np.ndarray]:
    """Calibration at the measured walls: a session of its own (4 s each)."""
    src = _session(4.0, TEST_DUTY, 13, 60)
    return {d: _mic(src, d, 70) for d in CAL_WALLS_M}


@pytest.fixture(scope="module")
def test_flight() -> np.ndarray:
    """The rotor noise of a later flight (another session)."""
    return _session(4.0, TEST_DUTY, 12, 40)


def _median_error_mm(table, sources, distance_m) -> float:
    x = _mic(sources, distance_m, 50)
    ds = [e.distance_m for e in DefaultEstimator(table, CENTRE).process(x, TEST_DUTY)
          if e.distance_m is not None]
    # Enough updates for a median: the walls up to 0.6 m are found in 127 of 127, the
    # marginal one at 1.0 m in 40 (its detections wait the tracker's longer confirmation).
    assert len(ds) > 30, f"the wall at {distance_m} m was found in {len(ds)} updates only"
    return 1000.0 * (float(np.median(ds)) - distance_m)


def test_two_measured_walls_take_the_four_rotor_bias_below_2_mm_over_0_1_to_1_m(
        quad_table, wall_recordings, test_flight):
    walls = [(d, TEST_DUTY, x, f"wall {d} m") for d, x in wall_recordings.items()]
    learned = learn_wall_geometry(quad_table, walls, config=CENTRE)
    s_m, h_m = learned.wall_geometry
    # Near the rotor pair that leaves the largest ripple (0.04 m behind, 0.08 m beside).
    assert 0.02 < s_m < 0.07 and 0.06 < h_m < 0.10
    geo = learned.meta["wall_geometry"]
    assert [w["distance_m"] for w in geo["walls"]] == list(CAL_WALLS_M)
    assert all(abs(w["residual_mm"]) < 1.0 for w in geo["walls"])
    for d in TEST_WALLS_M:
        before = _median_error_mm(quad_table, test_flight, d)
        after = _median_error_mm(learned, test_flight, d)
        assert before < -15.0, (d, before)
        assert abs(after) <= 2.0, (d, after)


def test_one_measured_wall_fits_the_lateral_offset_and_keeps_the_bias_within_4_mm(
        quad_table, wall_recordings, test_flight):
    learned = learn_wall_geometry(quad_table, [(0.5, TEST_DUTY, wall_recordings[0.5], "w")],
                                  config=replace(CENTRE, source_axial_m=0.12))
    s_m, h_m = learned.wall_geometry
    assert s_m == 0.12 and h_m > 0.05
    for d in (0.1, 0.3, 1.0):
        assert abs(_median_error_mm(learned, test_flight, d)) <= 4.0, d


def test_a_wall_that_is_not_where_the_user_says_is_a_calibration_error(quad_table,
                                                                       wall_recordings):
    with pytest.raises(CalibrationError, match="no steady wall within .* of 0.9 m"):
        learn_wall_geometry(quad_table, [(0.9, TEST_DUTY, wall_recordings[0.15], "w")],
                            config=CENTRE)
    free = _mic(_session(4.0, TEST_DUTY, 14, 80), None, 81)
    with pytest.raises(CalibrationError, match="no steady wall"):
        learn_wall_geometry(quad_table, [(0.3, TEST_DUTY, free, "w")], config=CENTRE)
    with pytest.raises(CalibrationError, match="all at one distance"):
        x = wall_recordings[0.15]
        learn_wall_geometry(quad_table, [(0.15, TEST_DUTY, x, "a"), (0.15, TEST_DUTY, x, "b")],
                            config=CENTRE)
    with pytest.raises(CalibrationError, match="outside the table"):
        learn_wall_geometry(quad_table, [(0.15, 0.9, wall_recordings[0.15], "w")], config=CENTRE)
    with pytest.raises(CalibrationError, match="wall distance 6 m is outside 0.03-5 m"):
        learn_wall_geometry(quad_table, [(6.0, TEST_DUTY, wall_recordings[0.5], "w")],
                            config=CENTRE)
    # Three walls that no source position explains: the 0.5 m one also given as 0.42 m.
    x = wall_recordings[0.5]
    with pytest.raises(CalibrationError, match="no source position explains these wall"):
        learn_wall_geometry(quad_table, [(0.15, TEST_DUTY, wall_recordings[0.15], "a"),
                                         (0.5, TEST_DUTY, x, "b"), (0.42, TEST_DUTY, x, "c")],
                            config=CENTRE)


def test_the_learned_geometry_survives_the_file_and_a_broken_one_is_refused(
        quad_table, wall_recordings, tmp_path):
    learned = learn_wall_geometry(quad_table, [(0.15, TEST_DUTY, wall_recordings[0.15], "w")],
                                  config=CENTRE)
    path = tmp_path / "t.npz"
    learned.save(path)
    assert FreeFieldTable.load(path).wall_geometry == learned.wall_geometry
    # The estimator uses it, whatever the configuration says.
    est = DefaultEstimator(FreeFieldTable.load(path), CENTRE)
    assert est.analyser.geometry == learned.wall_geometry
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")[()]))
    meta["wall_geometry"]["source_axial_m"] = -1.0
    bad = tmp_path / "bad.npz"
    np.savez(bad, meta=np.array(json.dumps(meta)), **arrays)
    with pytest.raises(TableError, match="bad.npz: invalid free-field table: wall_geometry"):
        FreeFieldTable.load(bad)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "companion", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def test_calibrate_learns_the_wall_geometry_from_wav_files_and_estimate_uses_it(
        quad_table, wall_recordings, test_flight, tmp_path):
    rows = []
    for i, d in enumerate(DUTIES):
        path = tmp_path / f"free{d}.wav"
        write_wav(path, _mic(_session(8.0, d, 11, 20 + i), None, 30 + i), FS_HZ)
        rows += ["--recording", f"{d}={path}"]
    walls = []
    for d, x in wall_recordings.items():
        path = tmp_path / f"wall{d}.wav"
        write_wav(path, x, FS_HZ)
        walls += ["--wall-recording", f"{TEST_DUTY}={path}", "--wall-distance-m", d]
    table = tmp_path / "table.npz"
    proc = _cli("calibrate", "--out", table, *rows, *walls, "--source-axial-m", 0.12)
    assert proc.returncode == 0, proc.stderr
    assert "wall geometry: the rotors' sound comes from" in proc.stderr
    assert FreeFieldTable.load(table).wall_geometry is not None
    # Learned into an existing table (no free-field recordings again).
    plain = tmp_path / "plain.npz"
    quad_table.save(plain)
    again = tmp_path / "again.npz"
    proc = _cli("calibrate", "--table", plain, "--out", again, *walls)
    assert proc.returncode == 0, proc.stderr
    assert FreeFieldTable.load(plain).wall_geometry is None
    assert FreeFieldTable.load(again).wall_geometry is not None
    flight = tmp_path / "flight.wav"
    write_wav(flight, _mic(test_flight, 0.3, 50), FS_HZ)
    for t, tol_mm in ((table, 2.0), (plain, None)):
        proc = _cli("estimate", "--calibration", t, "--duty", TEST_DUTY, "--window-s", 1.0,
                    "--source-axial-m", 0.12, "--max-distance-m", 1.2, flight)
        assert proc.returncode == 0, proc.stderr
        ds = [r["distance_m"] for r in map(json.loads, proc.stdout.splitlines())
              if r["distance_m"] is not None]
        err_mm = 1000.0 * (np.median(ds) - 0.3)
        if tol_mm is None:
            assert err_mm < -15.0
        else:
            assert abs(err_mm) <= tol_mm


@pytest.mark.parametrize("args, message", [
    (["--wall-recording", "0.5=x.wav"], "1 --wall-recording but 0 --wall-distance-m"),
    (["--wall-distance-m", "0.3"], "0 --wall-recording but 1 --wall-distance-m"),
    (["--table", "t.npz"], "--table needs --wall-recording"),
])
def test_wall_calibration_mistakes_are_one_line_errors(args, message, tmp_path,
                                                       free_field_44k_wavs):
    out = tmp_path / "out.npz"
    rec = [] if "--table" in args else ["--recording", f"0.5={free_field_44k_wavs[0.5]}"]
    proc = _cli("calibrate", "--out", out, *rec, *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not out.exists()
