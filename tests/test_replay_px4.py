"""benchmarks/replay_px4.py: the offline replay of kept PX4 SIH flights."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import replay_px4  # noqa: E402


def write_marks(path: Path) -> None:
    """events.csv: OFFBOARD at 0 s, the HOLD command at 26 s."""
    with open(path / "events.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "source", "text"])
        w.writerows([("0.000", "mark", "offboard_cmd"), ("26.000", "mark", "hold_cmd")])


def kept_run(path: Path, delay_s: float, tau_s: float, start_m: float = 0.36) -> Path:
    """A run.csv / events.csv pair as bench_sitl_px4.py --keep writes them: setpoints
    that step every 2 s, the EKF and the true velocity PX4's modelled answer to them
    (no residue), the true distance their integral."""
    path.mkdir(parents=True)
    rng = np.random.default_rng(1)
    t = np.arange(-2.0, 27.0, replay_px4.DT_S)
    setpoint = np.repeat(rng.uniform(-0.2, 0.2, len(t) // 400 + 1), 400)[:len(t)]
    velocity = replay_px4.answer(setpoint, delay_s, tau_s)
    travelled = np.concatenate([[0.0], np.cumsum(velocity[:-1]) * replay_px4.DT_S])
    distance = start_m - (travelled - np.interp(0.0, t, travelled))   # start_m at OFFBOARD
    with open(path / "run.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "kind", "value"])
        for kind, values in (("true_m", distance), ("setpoint_m_s", setpoint),
                             ("ekf_vn_m_s", velocity), ("true_vn_m_s", velocity)):
            w.writerows((f"{a:.3f}", kind, f"{b:.5f}") for a, b in zip(t[::4], values[::4]))
    write_marks(path)
    return path


def test_the_fit_finds_the_answer_the_flight_was_made_with(tmp_path):
    flights = [replay_px4.load(kept_run(tmp_path / f"run{i}", 0.24, 0.2)) for i in (1, 2)]
    assert replay_px4.fit(flights) == (pytest.approx(0.24, abs=0.021), pytest.approx(0.2, abs=0.051))


def test_a_flight_without_disturbance_is_held_close_to_the_set_distance(tmp_path):
    flight = replay_px4.load(kept_run(tmp_path / "run1", 0.28, 0.15))
    config = replay_px4.config_from([])
    assert config.odometry == "velocity"
    rms_m, closest_m, _ = replay_px4.replay(flight, config, 0.28, 0.15)
    assert rms_m < 0.005 and closest_m > 0.25
    # The flown figures are the recorded distance's (its setpoints did not hold 0.30 m).
    assert replay_px4.flown(flight)[0] > 0.02
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "replay_px4.py"),
                           str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "PX4's answer to a setpoint: 0.28 s dead time, 0.15 s lag (1 flight)" in proc.stdout
    assert f"| {tmp_path / 'run1'} | {100 * rms_m:.2f} / " in proc.stdout


@pytest.mark.parametrize("item, words", [
    ("wallhold.kp_1_s=oops", "wrong type"), ("wallhold.kp_1_s=-3", "out of range"),
    ("estimation.window_s=1", "wallhold.KEY=VALUE"), ("wallhold.nope=1", "wallhold.KEY=VALUE")])
def test_bad_settings_and_directories_are_one_line_errors(tmp_path, item, words):
    kept_run(tmp_path / "run1", 0.28, 0.15)
    for args, expected in (([str(tmp_path), "--set", item], words),
                           ([str(tmp_path), "--set", 'wallhold.controller="acceleration"'],
                            "cannot be replayed"),
                           ([str(tmp_path / "none")], "no runN/run.csv")):
        proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "replay_px4.py"), *args],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and expected in lines[0], proc.stderr


def kept_accel_run(path: Path, delay_s: float, tau_s: float, gain: float,
                   push_m_s2: float = 0.0) -> Path:
    """The same for a flight of acceleration setpoints (``setpoint_m_s2``): steps of
    random size every 0.5 s, alternating in sign, on top of what cancels a steady push;
    SIH's true acceleration the modelled answer plus the push, the true distance its
    double integral (a vehicle that swings by centimetres), estimates of it 43 times a
    second without error."""
    path.mkdir(parents=True)
    rng = np.random.default_rng(2)
    t = np.arange(-2.0, 27.0, replay_px4.DT_S)
    steps = rng.uniform(0.1, 0.5, len(t) // 100 + 1) * (-1.0) ** np.arange(len(t) // 100 + 1)
    setpoint = np.repeat(steps, 100)[:len(t)] - push_m_s2 / gain
    accel = replay_px4.accel_answer(setpoint, delay_s, tau_s, gain) + push_m_s2
    velocity = np.concatenate([[0.0], np.cumsum(accel[:-1]) * replay_px4.DT_S])
    velocity -= velocity.mean()
    travelled = np.concatenate([[0.0], np.cumsum(velocity[:-1]) * replay_px4.DT_S])
    distance = 0.36 - (travelled - np.interp(0.0, t, travelled))
    t_est = np.arange(-2.0, 27.0, 1.0 / 43.0)
    with open(path / "run.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "kind", "value"])
        for kind, times, values in (("true_m", t, distance), ("setpoint_m_s", t, 0.0 * t),
                                    ("setpoint_m_s2", t, setpoint),
                                    ("ekf_vn_m_s", t, velocity), ("true_vn_m_s", t, velocity),
                                    ("estimate_m", t_est, np.interp(t_est, t, distance))):
            step = 1 if kind == "estimate_m" else 2
            w.writerows((f"{a:.3f}", kind, f"{b:.6f}") for a, b in zip(times[::step],
                                                                      values[::step]))
    write_marks(path)
    return path


def test_an_acceleration_flight_s_answer_is_fitted_and_its_hold_replayed(tmp_path):
    flights = [replay_px4.load(kept_accel_run(tmp_path / "run1", 0.08, 0.15, 0.9, 0.3))]
    assert flights[0].accel_m_s2 is not None
    delay_s, tau_s, gain = replay_px4.fit_accel(flights)
    assert (delay_s, tau_s, gain) == (pytest.approx(0.08, abs=0.021),
                                      pytest.approx(0.15, abs=0.041), pytest.approx(0.9, abs=0.07))
    # Replayed with the acceleration controller: the push learned (unknown at OFFBOARD:
    # the approach from 0.36 m overshoots), the hold within 5 mm.
    config = replay_px4.config_from([], "acceleration")
    rms_m, closest_m, _ = replay_px4.replay_accel(flights[0], config, delay_s, tau_s, gain)
    assert rms_m < 0.005 and closest_m > 0.2
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "replay_px4.py"),
                           str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "PX4's answer to an acceleration setpoint: 0.08 s dead time" in proc.stdout
    # The velocity controller cannot fly them again, in one line.
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "replay_px4.py"),
                           str(tmp_path), "--set", 'wallhold.controller="velocity"'],
                          capture_output=True, text=True, timeout=120)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode != 0 and len(lines) == 1 and "must be" in lines[0], proc.stderr
    # A velocity flight among them is refused in one line.
    kept_run(tmp_path / "run2", 0.28, 0.15)
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "replay_px4.py"),
                           str(tmp_path)], capture_output=True, text=True, timeout=120)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode != 0 and len(lines) == 1 and "replay them apart" in lines[0]
