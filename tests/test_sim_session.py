"""`companion sim`: the closed loop between separate processes over real UDP, and its metrics."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.control.wallhold import WallHoldConfig
from sim.scenario import (GUST_MIN_M, LOST_HOLD_M, SCENARIOS, SETPOINT_RATE_MIN_HZ, Action, Scenario,
                          floor_metrics, lost_limits, metrics)
from sim.session import companion_config, companion_knows, parse_settings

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
    step_s = sc.of_kind("set")[0].t_s                       # 12 s (after the take-off)
    t = np.arange(0.0, step_s + 21.0, 0.05)
    d = np.where(t < step_s, 0.6, 0.45)                     # stuck 10 cm off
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
    # It takes off to 1 m, comes down to 0.5 m between the step and the gust, and climbs
    # back after the lost estimate.
    assert args[args.index("--takeoff-m") + 1] == "1"
    assert args[args.index("--height") + 1] == "16:0.5,34:1"
    for name in ("bench", "hold"):
        other = SCENARIOS[name].sim_args()
        assert other[other.index("--takeoff-m") + 1] == "1" and "--height" not in other


def test_every_scenario_engages_after_the_take_off():
    """Armed at 1 s, the vehicle is off the ground from 2 s and at 1 m (within 2 cm) ~4.5 s
    later: wall-hold comes after that, and the world's events keep their order."""
    from sim.autopilot_config import AutopilotConfig
    from sim.vehicle import Vehicle

    v = Vehicle(AutopilotConfig(throttle_noise=0.0), 22000.0, 0.5, 0.0)
    v.arm(1.0)
    t = 1.0
    while abs(-v.position_m[2] - 1.0) > 0.02:
        t += 0.005
        v.update(t)
    for sc in SCENARIOS.values():
        engage = sc.of_kind("engage")[0]
        assert engage.t_s >= t + 0.5, (sc.name, engage.t_s, t)
        times = [a.t_s for a in sc.actions]
        assert times == sorted(times) and max(times) < sc.duration_s


def test_floor_metrics():
    t = np.arange(0.0, 20.0, 0.05)
    height = np.clip(0.1 + 0.5 * (t - 2.0), 0.1, 1.1)          # up at 2 s, at 1.1 m from 4 s
    heights = np.column_stack([t, height])
    r_t = np.arange(0.0, 20.0, 1 / 43.0)
    reading = np.interp(r_t, t, height) + 0.03                 # 3 cm high ...
    reading[(r_t > 10.0) & (r_t < 15.0)] = np.nan              # ... and nothing for 5 s
    m = floor_metrics(heights, np.column_stack([r_t, reading]), ground_height_m=0.1)
    assert m["floor_median_abs_error_m"] == pytest.approx(0.03, abs=1e-3)
    airborne_s = 20.0 - 2.4                                    # above 0.2 m from 2.4 s
    assert m["floor_detection_rate"] == pytest.approx(1.0 - 5.0 / airborne_s, abs=0.01)
    assert floor_metrics(heights, np.zeros((0, 2))) == {"floor_median_abs_error_m": None,
                                                         "floor_detection_rate": None}
    silent = floor_metrics(heights, np.column_stack([r_t, np.full(r_t.size, np.nan)]))
    assert silent == {"floor_median_abs_error_m": None, "floor_detection_rate": 0.0}
    # metrics() passes them through (the JSON's keys), None without floor readings.
    sc = SCENARIOS["hold"]
    truth = np.column_stack([t, np.full(t.size, 0.4)])
    with_floor = metrics(sc, truth, np.zeros((0, 2)), [], heights=heights,
                         floor=np.column_stack([r_t, reading]))
    assert with_floor.floor_detection_rate == m["floor_detection_rate"]
    assert metrics(sc, truth, np.zeros((0, 2)), []).floor_median_abs_error_m is None


def test_the_companion_is_asked_for_the_floor_when_it_knows_the_key(tmp_path):
    import tomllib
    path = companion_config(tmp_path, tmp_path / "table.npz", 44100, 14550)
    sensor = tomllib.loads(path.read_text()).get("sensor", {})
    assert sensor.get("report_floor", False) is companion_knows("sensor", "report_floor")
    off = companion_config(tmp_path, tmp_path / "table.npz", 44100, 14550,
                           parse_settings(["sensor.report_floor=false"])) \
        if companion_knows("sensor", "report_floor") else None
    if off is not None:
        assert tomllib.loads(off.read_text())["sensor"]["report_floor"] is False
    assert not companion_knows("sensor", "no_such_key") and not companion_knows("nope", "x")


def test_the_table_is_calibrated_hovering_high_above_a_floor(tmp_path, monkeypatch):
    import sim.acoustics
    import sim.session

    seen = []
    real = sim.acoustics.render_recording

    def spy(*args, **kwargs):
        seen.append(kwargs.get("geometry"))
        return real(*args, **kwargs)

    class Table:
        def save(self, path):
            Path(path).write_bytes(b"table")

    import companion.estimation.calibrate
    monkeypatch.setattr(sim.acoustics, "render_recording", spy)
    monkeypatch.setattr(companion.estimation.calibrate, "build_table", lambda recordings, fs: Table())
    monkeypatch.setattr(sim.session, "TABLE_SECONDS", 0.2)
    assert sim.session.calibrate(tmp_path, 22050, 0).is_file()
    assert len(seen) == len(sim.session.TABLE_DUTIES)
    assert all(g is not None and g.floor_height_m == sim.session.CALIBRATION_FLOOR_M == 3.0 for g in seen)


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
    step, the bench scenario scores that), the files, and the hold at 0.3 m, above a
    floor: taken off to 1 m and down to 0.5 m from 16 s."""
    # At 1x, as a user runs it: at 2x on two cores the loop had too little headroom
    # and the held-on-odometry figures came out 0.8-2.1 cm (1 run in 4 past the 2 cm,
    # before and after this stop's changes); at 1x 0.7-1.0 cm.
    proc, out = run_sim(tmp_path, "--scenario", "tour", "--speed", "1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    for name in ("run.csv", "events.csv", "metrics.json", "run.png", "sim.log", "companion.log",
                 "table.npz", "companion.toml", "sim-report.json"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["gust_min_distance_m"] >= GUST_MIN_M
    # The 4 s noise burst: held on odometry (coast_s 2 s), then braking, then stopped.
    zero_limit_s, stop_limit_s = lost_limits(WallHoldConfig())
    # Held on odometry while the fused wall's spread stays under coast_std_m (2 cm,
    # growing 1 cm/s): 2 s from a settled filter, about 1 s (0.99 s in one CI run) when
    # the estimate flickered just before the loss. Below 0.5 s it did not hold at all.
    assert 0.5 <= m["lost_zero_after_s"] <= zero_limit_s
    assert m["lost_hold_error_m"] <= LOST_HOLD_M
    assert m["lost_stop_after_s"] <= stop_limit_s + 0.05
    assert m["setpoints_after_mode_change"] == 0
    assert m["setpoint_rate_hz"] >= SETPOINT_RATE_MIN_HZ
    rows = list(csv.DictReader(open(out / "run.csv")))
    t = np.array([float(r["t_s"]) for r in rows])
    true_m = np.array([float(r["true_distance_m"]) for r in rows])
    assert t[-1] > 33.0 and true_m[0] == pytest.approx(0.8, abs=0.01)
    # The height: on the ground (microphone 0.1 m above the floor), 1 m up, 0.5 m up.
    # An empty cell is a slot before the simulator's height was known (run.csv's
    # convention for anything unknown); nearly every slot has one.
    height = np.array([float(r["true_height_m"] or "nan") for r in rows])
    known = np.isfinite(height)
    assert known.mean() > 0.95
    assert height[known][0] == pytest.approx(0.10, abs=1e-3)
    assert np.all(np.abs(height[known & (t > 10.0) & (t < 16.0)] - 1.10) < 0.01)
    assert np.all(np.abs(height[known & (t > 21.0) & (t < 32.0)] - 0.60) < 0.01)
    assert "floor_m" in rows[0]
    assert "floor_median_abs_error_m" in m and "floor_detection_rate" in m
    # Holding 0.3 m from 18 s to the gust: the vehicle is there, and the estimate agrees.
    hold = (t > 17.0) & (t < 20.0)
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
                        (["--set", "wallhold.kp_1_s=-2"], "wallhold.kp_1_s"),
                        (["--set", "nope"], "SECTION.KEY=VALUE")):
        proc, out = run_sim(tmp_path, *args, timeout_s=60)
        assert proc.returncode == 2, (args, proc.stderr)
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and words in lines[0], (args, proc.stderr)


def test_companion_sim_records_the_companion_s_session_for_replay(tmp_path):
    """``--record``: the companion's own recording (``companion run --record``) in
    OUT/session, which ``companion replay`` runs again to the same estimates; a second
    run into the same OUT replaces it (``--record`` wants a new or empty directory);
    the second one lasts past the engagement (7 s), for hold.csv."""
    for duration in ("6", "11"):
        proc, out = run_sim(tmp_path, "--scenario", "hold", "--duration", duration,
                            "--speed", "2", "--no-plot", "--record", timeout_s=120)
        assert proc.returncode == 0, proc.stderr[-2000:]
    replay = subprocess.run([sys.executable, "-m", "companion", "replay", str(out / "session")],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0, replay.stderr
    matched = [line for line in replay.stdout.splitlines() if line.startswith("identical")]
    assert matched, replay.stdout
    same, total = (int(v) for v in matched[0].split(":")[1].split("matched")[0].split(" of "))
    assert total > 100 and same == total
    # hold.csv: the wall-hold's updates term by term; every setpoint sent is one of
    # its commands (setpoints go out at rate_hz, the updates at the audio's rate).
    with open(out / "session" / "hold.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    holding = [r for r in rows if r["state"] == "holding"]
    assert len(holding) > 50
    for r in holding:
        terms = sum(float(r[k]) for k in ("p_m_s", "i_m_s", "d_m_s", "ff_m_s", "dist_m_s"))
        assert r["saturated"] == "1" or abs(float(r["velocity_m_s"]) - terms) < 1e-9, r
    # The vehicle's motion, once the autopilot's first LOCAL_POSITION_NED is in.
    known = [r for r in holding if r["vehicle_velocity_m_s"] and r["vehicle_position_m"]]
    assert len(known) >= len(holding) - 2
    commanded = {round(float(r["velocity_m_s"]), 9) for r in rows if r["velocity_m_s"]}
    sent = [json.loads(line) for line in (out / "session" / "messages.jsonl").read_text().splitlines()]
    setpoints = [m["fields"]["vx_m_s"] for m in sent if m["type"] == "SetPositionTargetLocalNed"]
    assert setpoints and all(round(v, 9) in commanded for v in setpoints)
