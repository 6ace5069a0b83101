"""`companion sim`: the closed loop between separate processes over real UDP, and its metrics."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.wallhold import WallHoldConfig
from sim.scenario import SCENARIOS, Action, Scenario, lost_limits, metrics
from sim.session import parse_settings

ROOT = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------- metrics (pure)
def test_metrics_of_a_synthetic_step_hold_gust_and_loss():
    sc = Scenario("t", "synthetic", 0.6, 40.0, 0.0, actions=(
        Action(1.0, "engage", 0.6), Action(5.0, "set", 0.35), Action(30.0, "gust", 0.3, 2.0),
        Action(34.0, "mic_noise", None, 2.0), Action(38.0, "pilot_mode", "LOITER")))
    t = np.arange(0.0, 40.0, 0.05)
    d = np.where(t < 5.0, 0.6, 0.35 + 0.25 * np.exp(-(t - 5.0) / 0.4) * np.cos(3 * (t - 5.0)))
    d = np.where((t > 30) & (t < 33), d - 0.05 * np.sin(np.pi * (t - 30) / 3), d)
    truth = np.column_stack([t, d])
    sp_t = np.arange(1.0, 38.3, 0.05)
    sp_v = np.where((sp_t > 34.3) & (sp_t < 35.3), 0.0, 0.01)
    keep = ~((sp_t >= 35.3) & (sp_t < 36.5))
    setpoints = np.column_stack([sp_t[keep], sp_v[keep]])
    estimates = np.column_stack([t[t < 34.0], d[t < 34.0]])
    events = [(5.0, "ack", "set 0.35"), (1.0, "ack", "engage 0.6"), (38.1, "mode_seen", "LOITER")]
    m = metrics(sc, truth, setpoints, events, estimates=estimates)
    # exp(-t/0.4) * 0.25 < 0.02 after ~1 s; the cosine makes it dip below 0.35 first.
    assert 0.5 < m.step_settle_s < 1.3
    assert 0.0 < m.step_overshoot_m < 0.25
    assert m.hold_rms_m < 0.002
    assert m.gust_min_distance_m == pytest.approx(0.30, abs=0.005)
    assert m.lost_zero_after_s == pytest.approx(0.35, abs=0.06)
    assert m.lost_stop_after_s == pytest.approx(1.3, abs=0.06)
    # Until the zero, the vehicle stayed at the set distance (0.35 m, long settled).
    assert m.lost_hold_error_m == pytest.approx(0.0, abs=1e-3)
    assert m.setpoints_after_mode_change == 3          # 38.20 ... 38.30 came after it
    rows = {r[0]: r for r in m.rows(1.35)}
    assert rows["mode change: setpoints after the companion saw it"][3] is False


def test_a_step_that_never_settles_is_infinite():
    sc = SCENARIOS["bench"]
    t = np.arange(0.0, 30.0, 0.05)
    d = np.where(t < 9.0, 0.6, 0.45)                       # stuck 10 cm off
    m = metrics(sc, np.column_stack([t, d]), np.zeros((0, 2)), [])
    assert math.isinf(m.step_settle_s) and m.step_overshoot_m == 0.0
    assert m.hold_rms_m == pytest.approx(0.10)            # the hold is scored all the same


def test_settings_from_the_command_line():
    assert parse_settings(["wallhold.kp_1_s=4", "estimation.window_s = 0.5"]) == {
        "wallhold": {"kp_1_s": "4"}, "estimation": {"window_s": "0.5"}}
    for bad in ("kp=4", "wallhold.kp_1_s", "wallhold.=3", ".x=1"):
        with pytest.raises(Exception, match="SECTION.KEY=VALUE"):
            parse_settings([bad])


def test_scenarios_name_the_world_for_the_simulator():
    args = SCENARIOS["tour"].sim_args()
    assert args[:2] == ["--wall-m", "0.8"]
    assert "--gust" in args and "--mic-noise" in args and "--mode-change" in args


# ------------------------------------------------------------- the closed loop
def run_sim(tmp_path, *args, timeout_s=240):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "companion", "sim", "--out", str(out), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    return proc, out


@pytest.mark.slow
def test_companion_sim_tour_holds_through_a_gust_a_dropout_and_leaves_on_a_mode_change(tmp_path):
    """The tour between real processes over UDP: its targets (the gust, the lost estimate
    held on odometry, the mode change, the setpoint rate; the tour has no 0.6 -> 0.35 m
    step, the bench scenario scores that), the files, and the hold at 0.3 m."""
    proc, out = run_sim(tmp_path, "--scenario", "tour", "--speed", "2")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    for name in ("run.csv", "events.csv", "metrics.json", "run.png", "sim.log", "companion.log",
                 "table.npz", "companion.toml", "sim-report.json"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["gust_min_distance_m"] >= 0.15
    # The 4 s noise burst: held on odometry (coast_s 2 s), then braking, then stopped.
    zero_limit_s, stop_limit_s = lost_limits(WallHoldConfig())
    assert 1.0 <= m["lost_zero_after_s"] <= zero_limit_s
    assert m["lost_hold_error_m"] <= 0.02
    assert m["lost_stop_after_s"] <= stop_limit_s + 0.05
    assert m["setpoints_after_mode_change"] == 0
    assert m["setpoint_rate_hz"] >= 10.0
    rows = list(csv.DictReader(open(out / "run.csv")))
    t = np.array([float(r["t_s"]) for r in rows])
    true_m = np.array([float(r["true_distance_m"]) for r in rows])
    assert t[-1] > 30.0 and true_m[0] == pytest.approx(0.8, abs=0.01)
    # Holding 0.3 m from 15 s to the gust: the vehicle is there, and the estimate agrees.
    hold = (t > 14.0) & (t < 17.0)
    error_m = np.abs(true_m[hold] - 0.3)
    assert np.percentile(error_m, 90) < 0.02 and np.max(error_m) < 0.05
    est = np.array([float(r["estimate_m"]) if r["estimate_m"] else np.nan for r in rows])
    ok = hold & np.isfinite(est)
    assert ok.sum() > 0.8 * hold.sum()
    assert np.median(np.abs(est[ok] - true_m[ok])) < 0.005
    events = list(csv.DictReader(open(out / "events.csv")))
    kinds = [(e["kind"], e["detail"]) for e in events]
    assert ("ack", "engage 0.4") in kinds and ("ack", "set 0.3") in kinds
    assert ("mode_seen", "LOITER") in kinds
    texts = " | ".join(d for k, d in kinds if k == "statustext")
    assert "wall-hold on: 0.40 m" in texts and "wall-hold off" in texts
    assert "estimate lost: holding on odometry" in texts
    assert "odometry no longer trusted: braking" in texts
    report = json.loads((out / "sim-report.json").read_text())
    assert "Traceback" not in (out / "companion.log").read_text()
    # The autopilot's side: readings arrived (PRX1) and the setpoints were flown in GUIDED.
    assert report["distance_sensor"]["in_range"] > 500, report["distance_sensor"]
    assert report["guided_velocity_targets"] > 200, report["setpoints"]
    assert "metrics (simulated time)" in proc.stdout and "MISSED" not in proc.stdout


def test_companion_sim_bad_options_are_one_line_errors(tmp_path):
    for args, words in ((["--speed", "100"], "--speed"), (["--duration", "1"], "--duration"),
                        (["--set", "wallhold.kp_1_s=-1"], "wallhold.kp_1_s"),
                        (["--set", "nope"], "SECTION.KEY=VALUE")):
        proc, out = run_sim(tmp_path, *args, timeout_s=60)
        assert proc.returncode == 2, (args, proc.stderr)
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and words in lines[0], (args, proc.stderr)
