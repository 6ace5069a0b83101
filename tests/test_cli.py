"""The command line through a real subprocess: ``python -m companion ...``.

``calibrate`` then ``estimate`` on simulated WAVs of each sample format and rate, the
JSON-lines output contract, ``--method paper``, ``--duty-log``, ``--channel``; bad
input (exit status 2, one line ``companion: error: ...``, no traceback, nothing
overwritten); unusable audio (NaN/inf, digital silence, clipping: exit status 0, null
distances over the bad stretch and a warning naming the reason); and ``demo``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.io.wavfile

from conftest import (BETWEEN_ROWS_DUTY, FS_HZ, FS_LOW_HZ, SINGLE_ROW_DUTY, TABLE_DUTIES,
                      TABLE_SECONDS, WALL_M, WALL_SECONDS, simulate)
from sim.acoustics import write_wav

#: Largest allowed gap between updates, samples (the issue's "one update per 1024").
MAX_HOP = 1024
TOL_M = 0.01


def run(*args, cwd=None, timeout_s=180):
    """Run ``python -m companion ARGS``; returns the CompletedProcess (text)."""
    return subprocess.run([sys.executable, "-m", "companion", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=timeout_s)


def estimate(table, wav, *extra):
    return run("estimate", "--calibration", table, *extra, wav)


def updates(proc) -> list[dict]:
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert rows, "no updates"
    return rows


def check_stream(rows, fs_hz, n_samples, max_hop=MAX_HOP):
    """The output contract of ``estimate`` for a recording of ``n_samples``."""
    t = np.array([r["t_s"] for r in rows])
    for r in rows:
        assert set(r) == {"t_s", "distance_m", "quality", "floor_m"}
        assert isinstance(r["quality"], int) and 0 <= r["quality"] <= 100
        assert (r["quality"] == 0) == (r["distance_m"] is None)
        assert r["distance_m"] is None or isinstance(r["distance_m"], float)
    assert np.all(np.diff(t) > 0)
    # At least one update per 1024 samples, from the first full analysis segment on.
    assert np.max(np.diff(t)) * fs_hz <= max_hop + 0.05
    assert t[0] * fs_hz <= 2 * max_hop + 0.05
    # t_s is a whole number of samples (rounded to the microsecond in the JSON),
    # never beyond the recording, and the end of the recording is reached.
    n = t * fs_hz
    assert np.all(np.abs(n - np.round(n)) <= 1e-6 * fs_hz)
    assert n[-1] <= n_samples + 0.05
    assert n[-1] > n_samples - max_hop - 0.05


def distances(rows) -> np.ndarray:
    return np.array([r["distance_m"] for r in rows if r["distance_m"] is not None])


def error_line(proc) -> str:
    """The single stderr line of a failed command (exit status 2, no traceback)."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("companion: error: ")
    assert proc.stdout == ""
    return lines[0]


def warnings_of(proc) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.startswith("companion: warning:")]


# --------------------------------------------------------------------------- calibrate + estimate
FORMATS = [
    (FS_HZ, "int16"),
    (FS_HZ, "int32"),
    (FS_HZ, "float32"),
    (48000, "int16"),
    (FS_LOW_HZ, "float32"),
]


@pytest.mark.parametrize("fs_hz, dtype", FORMATS, ids=[f"{f}Hz-{d}" for f, d in FORMATS])
def test_calibrate_then_estimate_each_format_and_rate(fs_hz, dtype, tmp_path, free_field_44k,
                                                      wall_44k, free_field_22k, wall_22k):
    if fs_hz == FS_HZ:          # three rows; the wall recording is between two of them
        free, wall, duty = free_field_44k, wall_44k.samples, BETWEEN_ROWS_DUTY
    elif fs_hz == FS_LOW_HZ:    # a single row
        free, wall, duty = {SINGLE_ROW_DUTY: free_field_22k}, wall_22k.samples, SINGLE_ROW_DUTY
    else:
        free = {SINGLE_ROW_DUTY: simulate(fs_hz, TABLE_SECONDS, SINGLE_ROW_DUTY, None, seed=30)}
        wall = simulate(fs_hz, WALL_SECONDS, SINGLE_ROW_DUTY, WALL_M, seed=31)
        duty = SINGLE_ROW_DUTY
    recs = []
    for d, x in free.items():
        p = tmp_path / f"free_{d:.2f}.wav"
        write_wav(p, x, fs_hz, dtype)
        recs += ["--recording", f"{d}={p}"]
    write_wav(tmp_path / "wall.wav", wall, fs_hz, dtype)
    table = tmp_path / "table.npz"

    cal = run("calibrate", "--out", table, *recs)
    assert cal.returncode == 0, cal.stderr
    assert "Traceback" not in cal.stderr
    assert f"wrote {table}" in cal.stderr

    rows = updates(estimate(table, tmp_path / "wall.wav", "--duty", duty))
    check_stream(rows, fs_hz, wall.size)
    d = distances(rows)
    assert d.size >= 0.6 * len(rows)
    assert abs(np.median(d) - WALL_M) <= TOL_M


def test_t_s_is_the_time_of_the_newest_sample_used(table_44k_path, wall_44k, tmp_path):
    """Cutting the recording after sample n changes no update up to t = n / fs (none
    used a later sample), and the cut recording still reaches within one hop of n."""
    full = updates(estimate(table_44k_path, wall_44k.wav, "--duty", wall_44k.duty))
    n = 50_000
    write_wav(tmp_path / "cut.wav", wall_44k.samples[:n], FS_HZ)
    cut = updates(estimate(table_44k_path, tmp_path / "cut.wav", "--duty", wall_44k.duty))
    check_stream(cut, FS_HZ, n)
    assert cut == [r for r in full if r["t_s"] * FS_HZ <= n + 0.05]


def test_estimate_loads_neither_the_simulator_nor_the_link(table_44k_path, wall_44k):
    """The dependency arrows (simulator -> product): ``companion estimate`` runs without
    importing ``sim``, whose options only ``companion sim`` needs (and its imports cost
    start-up time); ``companion sim --help`` still lists them. Of ``mavlink_bridge`` it
    loads the exceptions only (links, messages and signing cost a tenth of a second)."""
    code = ("import sys; from companion.cli import main; "
            f"rc = main(['estimate', '--calibration', {str(table_44k_path)!r}, '--duty', "
            f"'{wall_44k.duty}', {str(wall_44k.wav)!r}]); "
            "print(rc, sorted(m for m in sys.modules if m.split('.')[0] in ('sim', "
            "'mavlink_bridge')), file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=180)
    assert out.stderr.strip().splitlines()[-1] == \
        "0 ['mavlink_bridge', 'mavlink_bridge.errors']", out.stderr
    assert len(updates(out)) > 10
    assert "--scenario" in run("sim", "--help").stdout


def test_paper_method(table_44k_path, wall_44k):
    rows = updates(estimate(table_44k_path, wall_44k.wav, "--duty", wall_44k.duty,
                            "--method", "paper"))
    check_stream(rows, FS_HZ, wall_44k.samples.size, max_hop=512)
    d = distances(rows)
    assert d.size >= 0.8 * len(rows)
    assert abs(np.median(d) - WALL_M) <= TOL_M
    # Algorithm 1's distances are whole steps of c / (4 * 256 * 2 fs / 1024).
    step_m = 343.2 * 1024 / (256 * 2 * FS_HZ) / 2
    assert np.allclose(d / step_m, np.round(d / step_m), atol=0.01)


def test_no_wall_gives_null_distances(table_44k_path, tmp_path):
    x = simulate(FS_HZ, WALL_SECONDS, 0.5, None, seed=40)
    write_wav(tmp_path / "free.wav", x, FS_HZ)
    proc = estimate(table_44k_path, tmp_path / "free.wav", "--duty", 0.5)
    rows = updates(proc)
    check_stream(rows, FS_HZ, x.size)
    assert distances(rows).size <= 0.05 * len(rows)
    assert warnings_of(proc) == []      # "no wall detected" is not a problem of the input
    verbose = run("-v", "estimate", "--calibration", table_44k_path, "--duty", 0.5,
                  tmp_path / "free.wav")
    assert verbose.stdout == proc.stdout
    assert "companion: info: from t = " in verbose.stderr
    assert "no distance (no wall detected)" in verbose.stderr


# --------------------------------------------------------------------------- duty log
def _ramp(t0_s, d0, t1_s, d1):
    return lambda t: d0 + (d1 - d0) * np.clip((t - t0_s) / (t1_s - t0_s), 0.0, 1.0)


def _write_log(path, duty_of_t, seconds, step_s=0.02, header="t_s,duty"):
    t = np.arange(0.0, seconds, step_s)
    lines = ([header] if header else []) + [f"{a:.3f},{b:.5f}" for a, b in zip(t, duty_of_t(t))]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_duty_log_follows_a_throttle_ramp(table_44k_path, tmp_path):
    seconds = 4.0
    ramp = _ramp(0.0, 0.46, seconds, 0.54)
    x = simulate(FS_HZ, seconds, ramp, 0.30, seed=50)
    write_wav(tmp_path / "ramp.wav", x, FS_HZ)
    log = _write_log(tmp_path / "duty.csv", ramp, seconds)
    proc = estimate(table_44k_path, tmp_path / "ramp.wav", "--duty-log", log)
    rows = updates(proc)
    check_stream(rows, FS_HZ, x.size)
    d = distances(rows)
    assert d.size >= 0.6 * len(rows)
    assert abs(np.median(d) - 0.30) <= TOL_M
    assert warnings_of(proc) == []


def test_duty_log_outside_the_table_gives_nulls_and_one_warning(table_44k_path, tmp_path):
    """Throttle from 0.38 (below the table's 0.45, beyond its 0.025 tolerance) up to
    0.52: null while outside, one warning however many updates it lasts."""
    seconds = 4.0
    ramp = _ramp(0.0, 0.38, 2.0, 0.52)
    x = simulate(FS_HZ, seconds, ramp, 0.30, seed=51)
    write_wav(tmp_path / "ramp.wav", x, FS_HZ)
    log = _write_log(tmp_path / "duty.csv", ramp, seconds)
    proc = estimate(table_44k_path, tmp_path / "ramp.wav", "--duty-log", log)
    rows = updates(proc)
    outside = [r for r in rows if ramp(np.array(r["t_s"])) < TABLE_DUTIES[0] - 0.025]
    assert len(outside) > 10
    assert all(r["distance_m"] is None for r in outside)
    warned = warnings_of(proc)
    assert len(warned) == 1 and "outside the table" in warned[0], proc.stderr
    late = [r for r in rows if r["t_s"] > 3.0]
    assert abs(np.median(distances(late)) - 0.30) <= TOL_M


def test_duty_log_starting_late_gives_nulls_until_it_starts(table_44k_path, wall_44k, tmp_path):
    log = tmp_path / "late.csv"
    log.write_text(f"# throttle from the autopilot\nt_s,duty\n1.0,{wall_44k.duty}\n")
    proc = estimate(table_44k_path, wall_44k.wav, "--duty-log", log)
    rows = updates(proc)
    assert all(r["distance_m"] is None for r in rows if r["t_s"] < 1.0 + 2048 / FS_HZ)
    assert abs(np.median(distances(rows)) - WALL_M) <= TOL_M
    warned = warnings_of(proc)
    assert len(warned) == 1 and "throttle unknown" in warned[0], proc.stderr


# --------------------------------------------------------------------------- channels
def test_channel_of_a_stereo_wav(table_44k_path, wall_44k, tmp_path):
    free = simulate(FS_HZ, WALL_SECONDS, wall_44k.duty, None, seed=60)
    stereo = tmp_path / "stereo.wav"
    write_wav(stereo, np.stack([free, wall_44k.samples], axis=1), FS_HZ)

    rows = updates(estimate(table_44k_path, stereo, "--duty", wall_44k.duty, "--channel", 1))
    check_stream(rows, FS_HZ, free.size)
    assert abs(np.median(distances(rows)) - WALL_M) <= TOL_M

    proc = estimate(table_44k_path, stereo, "--duty", wall_44k.duty)     # channel 0, said so
    assert distances(updates(proc)).size <= 0.05 * len(proc.stdout.splitlines())
    assert any("2 channels; using channel 0" in w for w in warnings_of(proc)), proc.stderr

    line = error_line(estimate(table_44k_path, stereo, "--duty", wall_44k.duty, "--channel", 2))
    assert "channel 2 does not exist" in line


# --------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def bad(tmp_path_factory, wall_44k, table_44k_path):
    """A directory of bad inputs, and good ones to combine them with."""
    d = tmp_path_factory.mktemp("bad")
    (d / "text.wav").write_text("this is not a WAV file\n")
    scipy.io.wavfile.write(d / "empty.wav", FS_HZ, np.zeros(0, dtype=np.int16))
    write_wav(d / "short.wav", wall_44k.samples[: int(0.3 * FS_HZ)], FS_HZ)
    write_wav(d / "tiny.wav", wall_44k.samples[: int(0.1 * FS_HZ)], FS_HZ)
    write_wav(d / "rate48k.wav", simulate(48000, 1.0, 0.5, WALL_M, seed=70), 48000)
    (d / "table_text.npz").write_text("not a table")
    (d / "table_truncated.npz").write_bytes(table_44k_path.read_bytes()[:5000])
    logs = {
        "missing_column.csv": "t_s,duty\n0.0,0.5\n0.5\n1.0,0.5\n",
        "not_numbers.csv": "t_s,duty\n0.0,0.5\n0.5,half\n",
        "decreasing.csv": "t_s,duty\n0.0,0.5\n1.0,0.5\n0.5,0.5\n",
        "duty_above_1.csv": "t_s,duty\n0.0,0.5\n1.0,1.5\n",
        "no_rows.csv": "t_s,duty\n",
        "nan.csv": "t_s,duty\n0.0,nan\n",
    }
    for name, text in logs.items():
        (d / name).write_text(text)
    return d


def _estimate_args(wall, table, over):
    args = {"table": table, "wav": wall.wav, "duty": ["--duty", wall.duty], **over}
    return ["estimate", "--calibration", args["table"], *args["duty"], args["wav"]]


BAD_ESTIMATES = {
    # name: (overrides as {key: value or lambda bad_dir: value}, message fragment)
    "missing wav": ({"wav": lambda b: b / "nope.wav"}, "nope.wav: no such file"),
    "not a wav": ({"wav": lambda b: b / "text.wav"}, "text.wav: not a WAV file"),
    "empty wav": ({"wav": lambda b: b / "empty.wav"}, "empty.wav: holds no samples"),
    "shorter than a window": ({"wav": lambda b: b / "short.wav"}, "shorter than one 0.5 s window"),
    "wrong sample rate": ({"wav": lambda b: b / "rate48k.wav"},
                          "calibrated at 44100 Hz but the audio is at 48000 Hz"),
    "duty above 1": ({"duty": ["--duty", "1.2"]}, "--duty 1.2 is outside [0, 1]"),
    "duty below 0": ({"duty": ["--duty=-0.1"]}, "--duty -0.1 is outside [0, 1]"),
    "duty nan": ({"duty": ["--duty", "nan"]}, "outside [0, 1]"),
    "duty outside the table": ({"duty": ["--duty", "0.8"]},
                               "outside the table's throttle range 0.45-0.55"),
    "duty not a number": ({"duty": ["--duty", "high"]}, "argument --duty: invalid float value"),
    "duty log missing column": ({"duty": lambda b: ["--duty-log", b / "missing_column.csv"]},
                                "missing_column.csv:3: expected 't_s,duty'"),
    "duty log not numbers": ({"duty": lambda b: ["--duty-log", b / "not_numbers.csv"]},
                             "not_numbers.csv:3: not numbers"),
    "duty log decreasing": ({"duty": lambda b: ["--duty-log", b / "decreasing.csv"]},
                            "decreasing.csv:4: times must increase"),
    "duty log above 1": ({"duty": lambda b: ["--duty-log", b / "duty_above_1.csv"]},
                         "duty_above_1.csv:3: duty 1.5 outside [0, 1]"),
    "duty log no rows": ({"duty": lambda b: ["--duty-log", b / "no_rows.csv"]}, "no 't_s,duty' rows"),
    "duty log nan": ({"duty": lambda b: ["--duty-log", b / "nan.csv"]}, "not finite"),
    "duty log missing": ({"duty": lambda b: ["--duty-log", b / "nope.csv"]}, "no such duty log"),
    "table missing": ({"table": lambda b: b / "nope.npz"}, "nope.npz: no such calibration table"),
    "table not a table": ({"table": lambda b: b / "table_text.npz"}, "table_text.npz: not a calibration table"),
    "table truncated": ({"table": lambda b: b / "table_truncated.npz"}, "table_truncated.npz: not a"),
    "table is a wav": ({"table": lambda b: b / "rate48k.wav"}, "rate48k.wav: not a calibration table"),
}


@pytest.mark.parametrize("case", BAD_ESTIMATES, ids=list(BAD_ESTIMATES))
def test_bad_estimate_input_is_one_line_and_exit_2(case, bad, wall_44k, table_44k_path):
    over, message = BAD_ESTIMATES[case]
    over = {k: (v(bad) if callable(v) else v) for k, v in over.items()}
    line = error_line(run(*_estimate_args(wall_44k, table_44k_path, over)))
    assert message in line


def test_bad_options_are_one_line_and_exit_2(table_44k_path, wall_44k):
    for args, message in [
        (["estimate", wall_44k.wav, "--duty", "0.5"], "--calibration"),
        (["estimate", "--calibration", table_44k_path, wall_44k.wav], "--duty"),
        (["estimate", "--calibration", table_44k_path, "--duty", "0.5", "--method", "best",
          wall_44k.wav], "invalid choice: 'best'"),
        (["estimate", "--calibration", table_44k_path, "--duty", "0.5", "--window-s", "0",
          wall_44k.wav], "estimator.window_s"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ]:
        assert message in error_line(run(*args))


@pytest.fixture()
def existing_table(table_44k_path, tmp_path):
    path = tmp_path / "existing.npz"
    path.write_bytes(table_44k_path.read_bytes())
    return path


def _bad_calibrations(bad, wavs, out):
    good = f"0.5={wavs[0.5]}"
    return {
        "recording without '='": (["--recording", str(wavs[0.5])], "expected DUTY=WAV"),
        "recording without a file": (["--recording", "0.5="], "expected DUTY=WAV"),
        "recording duty not a number": (["--recording", f"half={wavs[0.5]}"], "expected DUTY=WAV"),
        "recording duty above 1": (["--recording", f"1.5={wavs[0.5]}"], "outside [0, 1]"),
        "recording missing": (["--recording", good, "--recording", f"0.55={bad / 'nope.wav'}"],
                              "nope.wav: no such file"),
        "recording not a wav": (["--recording", good, "--recording", f"0.55={bad / 'text.wav'}"],
                                "text.wav: not a WAV file"),
        "recording empty": (["--recording", f"0.5={bad / 'empty.wav'}"], "holds no samples"),
        "recording too short": (["--recording", f"0.5={bad / 'tiny.wav'}"], "too short"),
        "two sample rates": (["--recording", good, "--recording", f"0.55={bad / 'rate48k.wav'}"],
                             "at 48000 Hz but the other recordings are at 44100 Hz"),
        "same throttle twice": (["--recording", good, "--recording", good], "two recordings"),
        "no --recording": ([], "--recording"),
    }


def test_bad_calibrations_are_one_line_exit_2_and_overwrite_nothing(bad, free_field_44k_wavs,
                                                                    existing_table):
    before = existing_table.read_bytes()
    cases = _bad_calibrations(bad, free_field_44k_wavs, existing_table)
    for name, (args, message) in cases.items():
        line = error_line(run("calibrate", "--out", existing_table, *args))
        assert message in line, (name, line)
        assert existing_table.read_bytes() == before, name
    assert sorted(p.name for p in existing_table.parent.iterdir()) == [existing_table.name]


def test_calibrate_into_a_missing_directory(free_field_44k_wavs, tmp_path):
    out = tmp_path / "no" / "such" / "table.npz"
    line = error_line(run("calibrate", "--out", out, "--recording", f"0.5={free_field_44k_wavs[0.5]}"))
    assert "no such directory" in line and str(out.parent) in line
    assert not out.parent.exists()
    line = error_line(run("calibrate", "--out", tmp_path, "--recording",
                          f"0.5={free_field_44k_wavs[0.5]}"))
    assert "is a directory" in line


def test_calibrate_replaces_an_existing_table_only_when_it_succeeds(free_field_44k_wavs,
                                                                    existing_table):
    proc = run("calibrate", "--out", existing_table,
               *[a for d, p in free_field_44k_wavs.items() if d != 0.45
                 for a in ("--recording", f"{d}={p}")])
    assert proc.returncode == 0, proc.stderr
    with np.load(existing_table) as z:
        meta = json.loads(str(z["meta"][()]))
    assert meta["sources"] == [str(free_field_44k_wavs[0.5]), str(free_field_44k_wavs[0.55])]
    assert sorted(p.name for p in existing_table.parent.iterdir()) == [existing_table.name]


# --------------------------------------------------------------------------- unusable audio
BAD_START = 44 * 1024          # on an update boundary: the update ending here is clean
BAD_STOP = BAD_START + 24 * 1024
BAD_SECONDS = 4.0


def _spoil(kind, x):
    y = x.copy()
    s = slice(BAD_START, BAD_STOP)
    if kind == "nan":
        y[s] = np.nan
    elif kind == "inf":
        y[s][::7] = np.inf
        y[s][3::7] = -np.inf
    elif kind == "silence":
        y[s] = 0.0
    elif kind == "clipping":
        y[s] = np.clip(30.0 * y[s], -1.0, 1.0)
    return y


UNUSABLE = {           # kind: (WAV sample type, what the warning says)
    "nan": ("float32", "not finite"),
    "inf": ("float32", "not finite"),
    "silence": ("int16", "silence"),
    "clipping": ("int16", "clipped"),
}


@pytest.fixture(scope="module")
def clean_for_spoiling():
    return simulate(FS_HZ, BAD_SECONDS, 0.5, WALL_M, seed=80)


@pytest.mark.parametrize("method", ["default", "paper"])
@pytest.mark.parametrize("kind", UNUSABLE)
def test_unusable_audio_gives_null_distances_and_a_warning(kind, method, clean_for_spoiling,
                                                           table_44k_path, tmp_path):
    dtype, reason = UNUSABLE[kind]
    y = _spoil(kind, clean_for_spoiling)
    path = tmp_path / f"{kind}.wav"
    if dtype == "float32":
        scipy.io.wavfile.write(path, FS_HZ, y.astype(np.float32))   # write_wav refuses NaN
    else:
        write_wav(path, y, FS_HZ, dtype)
    proc = estimate(table_44k_path, path, "--duty", 0.5, "--method", method)
    rows = updates(proc)
    check_stream(rows, FS_HZ, y.size, max_hop=MAX_HOP if method == "default" else 512)
    start_s, stop_s = BAD_START / FS_HZ, BAD_STOP / FS_HZ
    during = [r for r in rows if start_s < r["t_s"] <= stop_s]
    assert len(during) >= 20
    assert all(r["distance_m"] is None and r["quality"] == 0 for r in during)
    # Before and well after the bad stretch the wall is found again.
    before = [r for r in rows if r["t_s"] <= start_s]
    after = [r for r in rows if r["t_s"] > stop_s + 1.0]
    for part in (before, after):
        assert abs(np.median(distances(part)) - WALL_M) <= TOL_M
    warned = warnings_of(proc)
    assert len(warned) == 1 and reason in warned[0], proc.stderr
    assert "no wall detected" not in proc.stderr


def test_digital_silence_is_a_long_run_of_one_value_below_full_scale():
    from companion.estimation.estimator import SILENCE_RUN_SAMPLES as n
    from companion.estimation.estimator import digital_silence_mask

    x = np.random.default_rng(0).normal(scale=0.1, size=2000)
    x[100:100 + n] = 0.0                 # a run just long enough
    x[500:500 + n - 1] = 0.25            # one sample too short
    x[900:1200] = 1.0                    # clipped, not silent
    x[1300:1400] = np.nan                # not finite, not silent
    mask = digital_silence_mask(x)
    assert np.flatnonzero(mask).tolist() == list(range(100, 100 + n))
    assert digital_silence_mask(np.zeros(n - 1)).sum() == 0
    assert digital_silence_mask(np.zeros(n)).all()


def test_a_wholly_silent_wav_gives_only_nulls(table_44k_path, tmp_path):
    path = tmp_path / "silent.wav"
    write_wav(path, np.zeros(FS_HZ), FS_HZ)
    proc = estimate(table_44k_path, path, "--duty", 0.5)
    rows = updates(proc)
    assert distances(rows).size == 0
    warned = warnings_of(proc)
    assert len(warned) == 1 and "silence" in warned[0]


# --------------------------------------------------------------------------- demo
def test_demo_runs_and_finds_the_wall():
    proc = run("demo", timeout_s=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    rows = {tuple(line.split()[:2]): line.split() for line in proc.stdout.splitlines()
            if line.strip().startswith(("default", "paper"))}
    default_wall = rows[("default", "wall")]
    assert abs(float(default_wall[3]) - 0.37) <= TOL_M      # "... 98%  0.3702 m  0.3 mm"
    assert rows[("default", "no")][3] in ("0%", "1%", "2%", "3%", "4%", "5%")
    assert proc.stdout.rstrip().splitlines()[-1].startswith("done in")


def test_demo_bad_options():
    assert "--seconds" in error_line(run("demo", "--seconds", "0"))
    assert "--distance-m" in error_line(run("demo", "--distance-m", "5"))


def test_plot_writes_a_png_and_keeps_the_output(table_44k_path, wall_44k, tmp_path):
    png = tmp_path / "sub" / "run.png"
    plain = updates(estimate(table_44k_path, wall_44k.wav, "--duty", wall_44k.duty))
    plotted = updates(estimate(table_44k_path, wall_44k.wav, "--duty", wall_44k.duty,
                               "--plot", png))
    assert plotted == plain                       # the plot changes nothing printed
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("args, words", [
    (["--time-scale", "1000"], "--time-scale"),
    (["--time-scale", "0"], "--time-scale"),
    (["--wall-hold", "5"], "wallhold.distance_m"),
    (["--wall-hold", "0.1"], "wallhold.distance_m"),      # inside min_safe_m
])
def test_run_wall_hold_and_time_scale_errors_are_one_line(args, words, capsys, tmp_path):
    from companion.cli import main

    config = tmp_path / "c.toml"
    config.write_text("")
    code = main(["run", "--config", str(config), "--audio", "stdin", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and words in err[0], err


def test_run_an_unusable_signing_key_is_one_line(capsys, tmp_path, table_44k_path):
    from companion.cli import main

    config = tmp_path / "c.toml"
    config.write_text('[security]\nsigning_key_hex = "' + "00" * 32 + '"\n')
    code = main(["run", "--config", str(config), "--audio", "stdin", "--link", "udpin:127.0.0.1:0",
                 "--calibration", str(table_44k_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "security" in err[0] and "zeros" in err[0], err


def test_a_table_records_its_taper_and_is_estimated_with_it_only(free_field_44k_wavs,
                                                                 wall_44k, tmp_path):
    out = tmp_path / "hann.npz"
    recordings = [x for d, p in free_field_44k_wavs.items() for x in ("--recording", f"{d}={p}")]
    proc = run("calibrate", "--out", out, "--taper-alpha", "1", *recordings)
    assert proc.returncode == 0, proc.stderr
    from companion.estimation.table import FreeFieldTable
    assert FreeFieldTable.load(out).cfar["taper_alpha"] == 1.0
    # Unset, the estimator takes the table's taper (Hann's here, not the default 0.75).
    proc = estimate(out, wall_44k.wav, "--duty", BETWEEN_ROWS_DUTY)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    d = [r["distance_m"] for r in rows if r["distance_m"] is not None]
    assert len(d) >= 0.5 * len(rows) and abs(np.median(d) - wall_44k.distance_m) < 0.005
    line = error_line(estimate(out, wall_44k.wav, "--duty", BETWEEN_ROWS_DUTY,
                               "--taper-alpha", "0.75"))
    assert "taper_alpha = 1, the settings ask for 0.75: calibrate again" in line
    line = error_line(run("calibrate", "--out", tmp_path / "x.npz", "--taper-alpha", "1.5",
                          *recordings))
    assert "taper_alpha" in line


def test_calibrate_and_estimate_take_the_estimator_settings_of_a_config_file(
        free_field_44k_wavs, wall_44k, tmp_path):
    """The thresholds are learned with the settings of ``--config`` (the file ``companion
    run`` reads), and a table is refused where the settings' detrend degree differs
    from the one its thresholds were learned with."""
    config = tmp_path / "companion.toml"
    config.write_text("[estimation]\ndetrend_degree = 6\nwindow_s = 1.0\n")
    out = tmp_path / "deg6.npz"
    recordings = [x for d, p in free_field_44k_wavs.items() for x in ("--recording", f"{d}={p}")]
    proc = run("calibrate", "--out", out, "--config", config, *recordings)
    assert proc.returncode == 0, proc.stderr
    from companion.estimation.table import FreeFieldTable
    assert FreeFieldTable.load(out).cfar["detrend_degree"] == 6
    # With the same file the wall is found, with the file's window (1 s: no distance
    # before the window has filled, and the first update comes later than with 0.5 s).
    rows = updates(estimate(out, wall_44k.wav, "--duty", BETWEEN_ROWS_DUTY, "--config", config))
    d = [r["distance_m"] for r in rows if r["distance_m"] is not None]
    assert len(d) >= 0.5 * len(rows) and abs(np.median(d) - wall_44k.distance_m) < 0.005
    first = min(r["t_s"] for r in rows if r["distance_m"] is not None)
    assert first >= 1.0
    # An option given goes over the file's setting.
    rows = updates(estimate(out, wall_44k.wav, "--duty", BETWEEN_ROWS_DUTY, "--config", config,
                            "--window-s", "0.5"))
    assert min(r["t_s"] for r in rows if r["distance_m"] is not None) < 1.0
    # Without it the settings are the defaults (degree 4): the table does not fit them.
    line = error_line(estimate(out, wall_44k.wav, "--duty", BETWEEN_ROWS_DUTY))
    assert "detrend_degree = 6, the settings ask for 4: calibrate again" in line
    for args in (("calibrate", "--out", tmp_path / "x.npz", "--config", tmp_path / "none.toml",
                  *recordings),
                 ("estimate", "--calibration", out, "--duty", BETWEEN_ROWS_DUTY,
                  "--config", tmp_path / "none.toml", wall_44k.wav)):
        assert "none.toml: no such file" in error_line(run(*args))
    config.write_text("[estimation]\ndetrend_degree = 99\n")
    assert "estimation" in error_line(run("calibrate", "--out", tmp_path / "x.npz",
                                          "--config", config, *recordings))
