"""``companion calibrate --live`` against the simulated autopilot, as separate processes.

The pipeline is the one a user would type::

    python -m sim --link udpout:127.0.0.1:P --audio-out - --report R.json \\
        | companion calibrate --live --link udpin:127.0.0.1:P --audio stdin \\
              --duties 0.40:0.60:0.10 --seconds 3 --out T.npz

The sim's microphone audio follows the motor-test throttle, so the table recorded
through the pipe is the sim's free-field spectrum at each throttle. The sim writes
audio from its start, before the companion has found it: the live calibration must
discard what is queued before each motor test (it settles on the clock). The sim's
``--report`` (written when it exits, here when the companion closes the pipe) lists
the commands it received: the motor tests and the final stop at 0 %.

Ports are ephemeral, on 127.0.0.1; every process has a timeout and is killed in
teardown.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from conftest import free_udp_port
from mavlink_bridge import messages as mm

ROOT = Path(__file__).resolve().parents[1]
FS_HZ = 44100
DUTIES = "0.40:0.60:0.10"
ROWS = [0.4, 0.5, 0.6]
SECONDS = 3.0
#: The whole calibration: 3 x (2 s settle + 3 s) plus start-up and the table.
RUN_TIMEOUT_S = 60.0



def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPANION_")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class Run:
    returncode: int
    stderr: str           # the companion's
    sim_stderr: str
    report: dict | None
    elapsed_s: float

    def error_lines(self) -> list[str]:
        return [line for line in self.stderr.splitlines() if line.startswith("companion: error:")]

    def motor_tests(self) -> list[list[float]]:
        return [c["params"] for c in (self.report or {}).get("commands", [])
                if c["command"] == mm.MAV_CMD_DO_MOTOR_TEST]


class Pipeline:
    """``python -m sim ... --audio-out - | companion calibrate --live ...``."""

    def __init__(self, tmp_path: Path, out: Path, sim_args=(), companion_args=None,
                 duties: str = DUTIES, seconds: float = SECONDS):
        port = free_udp_port()
        self.report_path = tmp_path / f"sim-report-{port}.json"
        self.sim_err_path = tmp_path / f"sim-{port}.stderr"
        self.err_path = tmp_path / f"companion-{port}.stderr"
        self._sim_err = open(self.sim_err_path, "wb")
        self._err = open(self.err_path, "wb")
        self.t0 = time.monotonic()
        self.sim = subprocess.Popen(
            [sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{port}", "--audio-out", "-",
             "--report", str(self.report_path), "--seed", "3", *sim_args],
            cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=self._sim_err)
        # The motor test runs on the ground: the floor, the simulator's 0.10 m below the
        # microphone, is in every row (--height-m says so; the estimator keeps out of it).
        args = companion_args or ["calibrate", "--live", "--link", f"udpin:127.0.0.1:{port}",
                                  "--audio", "stdin", "--duties", duties, "--seconds",
                                  f"{seconds:g}", "--out", str(out), "--height-m", "0.1"]
        self.companion = subprocess.Popen([sys.executable, "-m", "companion", *args], cwd=ROOT,
                                          env=_env(), stdin=self.sim.stdout,
                                          stdout=subprocess.DEVNULL, stderr=self._err)
        self.sim.stdout.close()      # the companion holds the read end: its exit ends the sim

    def sim_stderr(self) -> str:
        return self.sim_err_path.read_text(errors="replace")

    def wait_sim_log(self, text: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.sim_stderr():
                return True
            if self.companion.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def finish(self, timeout_s: float = RUN_TIMEOUT_S) -> Run:
        """Wait for the companion, then for the sim (it stops when the pipe closes)."""
        try:
            code = self.companion.wait(timeout_s)
        finally:
            elapsed_s = time.monotonic() - self.t0
            self._stop(self.companion)
            try:
                self.sim.wait(15.0)    # broken pipe -> clean stop with the report
            except subprocess.TimeoutExpired:
                pass
            self._stop(self.sim)
            self._sim_err.close()
            self._err.close()
        report = json.loads(self.report_path.read_text()) if self.report_path.exists() else None
        return Run(code, self.err_path.read_text(errors="replace"), self.sim_stderr(), report,
                   elapsed_s)

    @staticmethod
    def _stop(proc: subprocess.Popen) -> None:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)

    def kill(self) -> None:
        for proc in (self.companion, self.sim):
            self._stop(proc)
        for f in (self._sim_err, self._err):
            if not f.closed:
                f.close()


@pytest.fixture
def pipelines():
    started = []

    def start(*args, **kwargs) -> Pipeline:
        p = Pipeline(*args, **kwargs)
        started.append(p)
        return p

    yield start
    for p in started:
        p.kill()


#: The autopilot is still booting when the calibration starts: its link stays silent
#: for this long while its audio already flows into the pipe (more than the settle
#: time: a settle counted in samples would record the motors at rest).
LATE_AUTOPILOT_S = 3.0


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One successful live calibration, with an autopilot that answers late:
    (Run, table path)."""
    tmp = tmp_path_factory.mktemp("live_calibration")
    out = tmp / "live.npz"
    pipeline = Pipeline(tmp, out, sim_args=["--reboot-after", "0", "--reboot-duration",
                                            f"{LATE_AUTOPILOT_S:g}"])
    try:
        run = pipeline.finish()
    finally:
        pipeline.kill()
    assert run.returncode == 0, f"{run.stderr}\n--- sim ---\n{run.sim_stderr[-3000:]}"
    return run, out


# --- a successful calibration -----------------------------------------------------------

def test_live_table_has_the_rows_and_finds_a_wall_within_1_cm(calibrated):
    from companion.estimation.estimator import make_estimator
    from companion.estimation.table import FreeFieldTable
    from sim.acoustics import render_recording

    run, out = calibrated
    table = FreeFieldTable.load(out)
    np.testing.assert_allclose(table.duties, ROWS)
    assert table.sample_rate_hz == FS_HZ
    # The sim's own microphone (default source and geometry, another seed), a wall at
    # 0.30 m, on a row and between two rows.
    for duty, seed in ((0.5, 4100), (0.45, 4101)):
        x = render_recording(FS_HZ, 3.0, duty, 0.30, seed=seed)
        estimates = make_estimator("default", table).process(x, duty=duty)
        found = [e.distance_m for e in estimates if e.distance_m is not None]
        assert len(found) >= 0.5 * len(estimates), (duty, len(found), len(estimates))
        assert abs(np.median(found) - 0.30) < 0.01, (duty, np.median(found))
    # Free field (no wall): hardly any distance.
    x = render_recording(FS_HZ, 3.0, 0.5, None, seed=4102)
    estimates = make_estimator("default", table).process(x, duty=0.5)
    assert sum(e.distance_m is not None for e in estimates) <= 0.05 * len(estimates)


def test_live_rows_hold_the_audio_of_their_own_throttle(calibrated, tmp_path):
    """Each row matches a table calibrated offline from the sim's audio at that
    throttle, not the motors at rest or spinning up (the audio queued in the pipe
    before each motor test is discarded)."""
    from companion.estimation.calibrate import build_table
    from companion.estimation.table import FreeFieldTable
    from sim.acoustics import render_recording

    _, out = calibrated
    live = FreeFieldTable.load(out)
    reference = build_table({d: render_recording(FS_HZ, SECONDS, d, None, seed=4200 + i)
                             for i, d in enumerate(ROWS)}, FS_HZ)
    band = slice(20, live.spectra_db.shape[1] - 20)
    level_live = live.spectra_db[:, band].mean(axis=1)
    level_ref = reference.spectra_db[:, band].mean(axis=1)
    # Broadband level per row within 0.5 dB; rows 0.1 apart differ by several dB.
    np.testing.assert_allclose(level_live, level_ref, atol=0.5)
    assert np.all(np.diff(level_live) > 1.0)


def test_progress_is_shown_on_stderr(calibrated):
    run, out = calibrated
    for i, duty in enumerate(ROWS, start=1):
        assert f"throttle {duty:.2f} ({i}/3): recorded 3 s" in run.stderr, run.stderr
    assert f"wrote {out}: 3 row(s), throttle 0.4-0.6" in run.stderr
    assert run.error_lines() == [] and "Traceback" not in run.stderr


def test_motors_follow_the_duties_and_are_stopped_at_the_end(calibrated):
    run, _ = calibrated
    tests = run.motor_tests()
    assert [p[2] for p in tests] == [40.0, 50.0, 60.0, 0.0], tests
    for p in tests:
        assert p[1] == mm.MOTOR_TEST_THROTTLE_PERCENT and p[4] == 0.0   # percent, all motors
    assert all(c["result"] == mm.MAV_RESULT_ACCEPTED for c in run.report["commands"])
    # Each test lasts past its recording (settle + seconds + margin).
    assert all(p[3] > SECONDS + 2.0 for p in tests[:-1])
    assert run.report["armed"] is False
    # The first motor test came only after the autopilot's late start.
    assert run.report["reboots"] and run.report["commands"][0]["t_s"] >= LATE_AUTOPILOT_S


# --- refusals and errors ------------------------------------------------------------------

def test_refuses_an_armed_vehicle_without_running_a_motor(pipelines, tmp_path):
    out = tmp_path / "t.npz"
    run = pipelines(tmp_path, out, sim_args=["--arm"]).finish(30.0)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: "), run.stderr
    assert "armed" in lines[0]
    assert run.report is not None and run.motor_tests() == []
    assert not out.exists()


def test_ctrl_c_stops_the_motors_and_leaves_the_old_table(pipelines, tmp_path, table_44k_path):
    out = tmp_path / "t.npz"
    old = table_44k_path.read_bytes()
    out.write_bytes(old)
    p = pipelines(tmp_path, out)
    assert p.wait_sim_log("motor test: all motors at duty 0.40", 20.0), p.sim_stderr()
    time.sleep(1.5)                             # settling or recording the first row
    p.companion.send_signal(signal.SIGINT)
    t_int = time.monotonic()
    run = p.finish(15.0)
    assert time.monotonic() - t_int < 15.0
    assert run.returncode in (130, 2), run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: "), run.stderr
    assert "interrupted" in lines[0] and "Traceback" not in run.stderr
    tests = run.motor_tests()
    assert [params[2] for params in tests] == [40.0, 0.0], tests   # started, then stopped
    assert out.read_bytes() == old
    assert not any(f.name.startswith(out.name) and f != out for f in tmp_path.iterdir())


def test_sigterm_also_stops_the_motors(pipelines, tmp_path):
    out = tmp_path / "t.npz"
    p = pipelines(tmp_path, out)
    assert p.wait_sim_log("motor test: all motors at duty 0.40", 20.0), p.sim_stderr()
    time.sleep(0.5)
    p.companion.send_signal(signal.SIGTERM)
    run = p.finish(15.0)
    assert run.returncode in (130, 2), run.stderr
    assert len(run.error_lines()) == 1, run.stderr
    assert [params[2] for params in run.motor_tests()] == [40.0, 0.0]
    assert not out.exists()


def test_no_autopilot_on_the_link_is_one_line_within_about_10_s(tmp_path):
    port = free_udp_port()
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "companion", "calibrate", "--live",
                           "--link", f"udpin:127.0.0.1:{port}", "--audio", "stdin",
                           "--duties", DUTIES, "--seconds", "3", "--out", str(tmp_path / "t.npz")],
                          cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=30)
    elapsed_s = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: "), proc.stderr
    assert "heartbeat" in lines[0]
    assert 9.0 <= elapsed_s < 14.0
    assert not (tmp_path / "t.npz").exists()


@pytest.mark.parametrize("duties, words", [
    ("0.4:0.6", "START:STOP:STEP"),
    ("0.4:0.6:0", "START:STOP:STEP"),
    ("abc", "START:STOP:STEP"),
    ("0.6:0.4:0.1", "above STOP"),
    ("0.4:1.2:0.2", "(0, 1]"),
    ("0,0.5", "(0, 1]"),
    ("0.4,0.4", "twice"),
    ("0:1:0.0001", "at most"),
])
def test_bad_duties_are_one_line_and_status_2(tmp_path, duties, words):
    port = free_udp_port()
    proc = subprocess.run([sys.executable, "-m", "companion", "calibrate", "--live",
                           "--link", f"udpin:127.0.0.1:{port}", "--audio", "stdin",
                           f"--duties={duties}", "--out", str(tmp_path / "t.npz")],
                          cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: --duties "), proc.stderr
    assert words in lines[0]


@pytest.mark.parametrize("seconds", ["0.5", "595", "nan"])
def test_bad_seconds_are_one_line_and_status_2(tmp_path, seconds):
    proc = subprocess.run([sys.executable, "-m", "companion", "calibrate", "--live",
                           "--link", f"udpin:127.0.0.1:{free_udp_port()}", "--audio", "stdin",
                           "--seconds", seconds, "--out", str(tmp_path / "t.npz")],
                          cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: --seconds"), proc.stderr
