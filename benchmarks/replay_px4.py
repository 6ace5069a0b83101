"""Kept PX4 SIH flights replayed offline, the wall-hold controller in the loop.

    python benchmarks/replay_px4.py DIR [DIR ...] [--set wallhold.KEY=VALUE ...]

A tuning aid, not a benchmark with targets: a flight of ``bench_sitl_px4.py`` takes
1.5 min of real time, and six are the least to judge a change by (their spread is
large); this replays the flights already kept in seconds. DIR is a ``bench_sitl_px4.py
--keep DIR`` directory (its ``runN/run.csv`` and ``events.csv``) or one ``runN`` of it.

From each flight, over OFFBOARD: PX4's answer to the setpoints the companion sent, a
dead time then a first-order lag, fitted to the EKF velocity over all the flights
given (18 SIH flights at 02e73e3b: 0.28 s and 0.15 s); and what that answer does not
explain, of SIH's true north velocity and of the EKF's. Both residues are replayed: the
vehicle's velocity is the modelled answer to the NEW controller's setpoints plus them,
the true distance integrates the true one from where the flight entered OFFBOARD, and
the controller gets what the companion got in flight: estimates of the true distance
43 times a second, 10 ms old, 4 mm and 50 mm/s (rate) noisy; the EKF velocity and its
integral (the local position) 30 ms old; its setpoints go out at ``rate_hz``. What the
replay leaves out: a residue that would have changed with the vehicle's new path (the
GPS noise does not), PX4's limits, the estimator (its dropouts above all). It ranks
changes the flights then confirm: the same 18 flights gave 3.5 cm (median hold RMS)
with the gains PX4 flew them with and 1.7 cm with those of ``AUTO_GAINS`` now, where
six new flights gave 1.9-2.7 cm for the intermediate kp 2.5 / kdist 0 (replayed 2.2).

Prints per flight the hold RMS (5-25 s after OFFBOARD, as ``bench_sitl_px4.py`` scores
it) and the closest distance, replayed and as flown.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from companion.control import wallhold as wh  # noqa: E402
from companion.errors import ConfigError, UserError  # noqa: E402
from sim.session import parse_settings  # noqa: E402

DT_S = 0.005
HOLD_M = 0.30
SETTLE_S, HOLD_S = 5.0, 20.0
ESTIMATE_HZ = 43.0
ESTIMATE_AGE_S = 0.01
ESTIMATE_STD_M = 0.004
RATE_STD_M_S = 0.05
ODOMETRY_AGE_S = 0.03


@dataclasses.dataclass
class Flight:
    name: str
    t_s: np.ndarray            # grid from 1 s before OFFBOARD to the HOLD command
    offboard_s: float
    end_s: float
    setpoint_m_s: np.ndarray   # as flown, toward the wall
    ekf_m_s: np.ndarray
    true_m_s: np.ndarray
    start_m: float             # true distance at OFFBOARD
    flown: np.ndarray          # (t, true distance) rows


def load(run: Path) -> Flight:
    series: dict = {}
    with open(run / "run.csv") as f:
        for row in csv.DictReader(f):
            series.setdefault(row["kind"], []).append((float(row["t_s"]), float(row["value"])))
    series = {k: np.array(v) for k, v in series.items()}
    with open(run / "events.csv") as f:
        marks = {r["text"]: float(r["t_s"]) for r in csv.DictReader(f) if r["source"] == "mark"}
    t = np.arange(marks["offboard_cmd"] - 1.0, marks["hold_cmd"], DT_S)
    on = lambda kind: np.interp(t, *series[kind].T)          # noqa: E731
    return Flight(str(run), t, marks["offboard_cmd"], marks["hold_cmd"], on("setpoint_m_s"),
                  on("ekf_vn_m_s"), on("true_vn_m_s"),
                  float(np.interp(marks["offboard_cmd"], *series["true_m"].T)), series["true_m"])


def answer(setpoint_m_s: np.ndarray, delay_s: float, tau_s: float) -> np.ndarray:
    """The modelled velocity answer to a setpoint series on the DT_S grid."""
    k = int(round(delay_s / DT_S))
    a = math.exp(-DT_S / tau_s)
    delayed = np.concatenate([np.full(k, setpoint_m_s[0]), setpoint_m_s[:len(setpoint_m_s) - k]])
    return lfilter([1.0 - a], [1.0, -a], delayed, zi=[a * setpoint_m_s[0]])[0]


def fit(flights: list[Flight]) -> tuple[float, float]:
    """(dead time s, lag s) of PX4's EKF velocity answer, least squares over OFFBOARD."""
    best = None
    for delay_s in np.arange(0.0, 0.5, 0.02):
        for tau_s in np.arange(0.05, 0.8, 0.05):
            err = np.mean([np.mean((answer(f.setpoint_m_s, delay_s, tau_s) - f.ekf_m_s)
                                   [f.t_s >= f.offboard_s + 3.0] ** 2) for f in flights])
            if best is None or err < best[0]:
                best = (err, float(delay_s), float(tau_s))
    return best[1], best[2]


def replay(f: Flight, config: wh.WallHoldConfig, delay_s: float, tau_s: float,
           seed: int = 0) -> tuple[float, float]:
    """(hold RMS m, closest m) of the flight flown again with ``config``."""
    rng = np.random.default_rng(seed)
    model = answer(f.setpoint_m_s, delay_s, tau_s)
    true_residue, ekf_residue = f.true_m_s - model, f.ekf_m_s - model
    ctl = wh.make_controller(config)
    k = int(round(delay_s / DT_S))
    a = math.exp(-DT_S / tau_s)
    i0 = int(np.searchsorted(f.t_s, f.offboard_s))
    queue = [f.setpoint_m_s[i0]] * (k + 1)
    v_m_s, distance_m, position_m = model[i0], f.start_m, 0.0
    t, d, v_ekf, x_ekf = [], [], [], []
    next_estimate_s = next_setpoint_s = f.t_s[i0]
    setpoint = queue[-1]
    engaged = False
    for i in range(i0, len(f.t_s)):
        now = f.t_s[i]
        queue.append(setpoint)
        v_m_s = a * v_m_s + (1.0 - a) * queue.pop(0)
        distance_m -= (v_m_s + true_residue[i]) * DT_S
        position_m += (v_m_s + ekf_residue[i]) * DT_S
        t.append(now)
        d.append(distance_m)
        v_ekf.append(v_m_s + ekf_residue[i])
        x_ekf.append(position_m)
        if now < next_estimate_s:
            continue
        next_estimate_s += 1.0 / ESTIMATE_HZ
        if not engaged:
            ctl.engage(now, HOLD_M)
            engaged = True
        back = max(len(t) - 1 - int(round(ESTIMATE_AGE_S / DT_S)), 0)
        rate = (d[back] - d[max(back - 10, 0)]) / (10 * DT_S) if back >= 10 else 0.0
        m = wh.Measurement(now, d[back] + rng.normal(0.0, ESTIMATE_STD_M),
                           rate + rng.normal(0.0, RATE_STD_M_S))
        odo = max(len(t) - 1 - int(round(ODOMETRY_AGE_S / DT_S)), 0)
        cmd = ctl.update(now, m, v_ekf[odo], None, x_ekf[odo])
        if now >= next_setpoint_s:
            next_setpoint_s += 1.0 / config.rate_hz
            setpoint = cmd.velocity_m_s if cmd.velocity_m_s is not None else 0.0
    t, d = np.array(t), np.array(d)
    hold = (t >= f.offboard_s + SETTLE_S) & (t <= min(f.offboard_s + SETTLE_S + HOLD_S, f.end_s))
    return float(np.sqrt(np.mean((d[hold] - HOLD_M) ** 2))), float(d.min())


def flown(f: Flight) -> tuple[float, float]:
    t, d = f.flown.T
    hold = (t >= f.offboard_s + SETTLE_S) & (t <= min(f.offboard_s + SETTLE_S + HOLD_S, f.end_s))
    engaged = (t >= f.offboard_s) & (t <= f.end_s)
    return float(np.sqrt(np.mean((d[hold] - HOLD_M) ** 2))), float(d[engaged].min())


def runs(paths: list[str]) -> list[Path]:
    out = []
    for p in map(Path, paths):
        out += [p] if (p / "run.csv").is_file() else sorted(q.parent for q in p.glob("run*/run.csv"))
    return out


def config_from(items: list[str]) -> wh.WallHoldConfig:
    """The wall-hold settings of ``--set wallhold.KEY=VALUE`` items (TOML values, as
    ``companion sim --set`` takes them), on PX4's resolved odometry."""
    try:
        settings = parse_settings(items)
    except UserError as e:
        raise SystemExit(f"replay_px4: {e}")
    if set(settings) - {"wallhold"} or set(settings.get("wallhold", {})) - set(wh.WALLHOLD_KEYS):
        raise SystemExit(f"replay_px4: --set {' '.join(items)}: expected wallhold.KEY=VALUE")
    values = {k: tomllib.loads(f"v = {v}")["v"] for k, v in settings.get("wallhold", {}).items()}
    values.setdefault("odometry", "velocity")          # what the companion resolves on PX4
    # The replay models PX4's answer to velocity setpoints: the velocity controller
    # (PX4's default is now acceleration setpoints, which it cannot replay).
    values.setdefault("controller", "velocity")
    try:
        return wh.WallHoldConfig(distance_m=HOLD_M, **values)
    except ConfigError as e:
        raise SystemExit(f"replay_px4: {e}")
    except TypeError:
        raise SystemExit(f"replay_px4: --set {' '.join(items)}: a value of the wrong type")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", help="bench_sitl_px4.py --keep directories, or runN in them")
    ap.add_argument("--set", action="append", default=[], metavar="wallhold.KEY=VALUE")
    args = ap.parse_args()
    paths = runs(args.dirs)
    if not paths:
        raise SystemExit("replay_px4: no runN/run.csv under " + " ".join(args.dirs))
    config = config_from(args.set)
    flights = [load(p) for p in paths]
    delay_s, tau_s = fit(flights)
    print(f"PX4's answer to a setpoint: {delay_s:.2f} s dead time, {tau_s:.2f} s lag "
          f"({len(flights)} flight{'s' if len(flights) > 1 else ''})")
    print("| flight | hold RMS replayed / flown, cm | closest replayed / flown, m |")
    print("|---|---|---|")
    rows = []
    for f in flights:
        (rms, closest), (rms0, closest0) = replay(f, config, delay_s, tau_s), flown(f)
        rows.append((rms, closest))
        print(f"| {f.name} | {100 * rms:.2f} / {100 * rms0:.2f} | {closest:.3f} / {closest0:.3f} |")
    rms = np.array(rows)
    print(f"replayed: hold RMS median {100 * np.median(rms[:, 0]):.2f} cm, largest "
          f"{100 * rms[:, 0].max():.2f} cm, closest {rms[:, 1].min():.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
