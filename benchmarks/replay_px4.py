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

Flights flown with acceleration setpoints (``wallhold.controller`` resolved to
"acceleration", PX4's default now; their run.csv has ``setpoint_m_s2`` rows) are
replayed with that controller instead: PX4's answer to them (a dead time, a lag and a
gain) fitted to SIH's true acceleration along the axis (the true distance's second
derivative, and the model, below 3 Hz; the slow part left out of the fit), what it does not explain
(the push: in SIH the EKF's tilt error) replayed as recorded, and the estimates' own
errors too (the flight's estimates minus its true distance, at their times: they are
a third below 1 Hz, which matters here). 15 flights (de04076 at kp 16 / kd 8 and
36 / 10, fde98d7 at 25 / 8) replayed with the gains they were flown with: 0.71-1.12
cm against 0.78-1.23 flown, flight by flight within 0.15 cm.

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
from scipy.signal import butter, filtfilt, lfilter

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
#: A dropout flight's closest distance is scored over this long from the dropout's start,
#: s: the coast and the brake; PX4's position hold after it is not modelled.
DROPOUT_SPAN_S = 2.0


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
    # Acceleration setpoints as flown (north: toward the wall), None for a flight of
    # velocity setpoints, and the estimates (t, m) rows.
    accel_m_s2: np.ndarray | None = None
    estimates: np.ndarray | None = None
    marks: dict | None = None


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
    accel = series.get("setpoint_m_s2")
    if accel is not None and np.any(accel[:, 0] > marks["offboard_cmd"]):
        at = np.searchsorted(accel[:, 0], t, side="right") - 1     # the one in effect
        accel = np.where(at >= 0, accel[np.clip(at, 0, None), 1], 0.0)
    else:
        accel = None
    return Flight(str(run), t, marks["offboard_cmd"], marks["hold_cmd"], on("setpoint_m_s"),
                  on("ekf_vn_m_s"), on("true_vn_m_s"),
                  float(np.interp(marks["offboard_cmd"], *series["true_m"].T)), series["true_m"],
                  accel, series.get("estimate_m"), marks)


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
           seed: int = 0) -> tuple[float, float, float | None]:
    """(hold RMS m, closest m, closest in the dropout m or None) of the flight flown
    again with ``config``."""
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
    return (float(np.sqrt(np.mean((d[hold] - HOLD_M) ** 2))), float(d.min()),
            dropout_closest(f, t, d))


def accel_answer(setpoint_m_s2: np.ndarray, delay_s: float, tau_s: float,
                 gain: float) -> np.ndarray:
    """The modelled acceleration answer to acceleration setpoints on the DT_S grid."""
    return gain * answer(setpoint_m_s2, delay_s, tau_s)


def below_3_hz(x: np.ndarray) -> np.ndarray:
    """``x`` on the DT_S grid without what is above 3 Hz (zero phase)."""
    b, a = butter(2, 3.0 * 2.0 * DT_S)
    # A long odd extension at the ends: a distance that still moves there would
    # otherwise bend the filter's start and end into a large acceleration.
    return filtfilt(b, a, x, padlen=min(len(x) - 1, int(2.0 / DT_S)))


def true_accel(f: Flight) -> np.ndarray:
    """SIH's true acceleration toward the wall on the grid, m/s²: the true distance's
    second derivative below 3 Hz (:func:`below_3_hz`; the distance is known to mm)."""
    distance = below_3_hz(np.interp(f.t_s, *f.flown.T))
    return -np.gradient(np.gradient(distance, DT_S), DT_S)


def fit_accel(flights: list[Flight]) -> tuple[float, float, float]:
    """(dead time s, lag s, gain) of PX4's acceleration answer: least squares over
    OFFBOARD above 0.3 Hz (below it the push dominates)."""
    hb, ha = butter(2, 0.3 * 2.0 * DT_S, "high")
    pad = int(2.0 / DT_S)
    ys = [filtfilt(hb, ha, true_accel(f), padlen=min(len(f.t_s) - 1, pad)) for f in flights]
    # Away from the ends, where the filters start and stop.
    masks = [(f.t_s >= f.offboard_s + 1.0) & (f.t_s <= f.t_s[-1] - 1.0) for f in flights]
    best = None
    for delay_s in np.arange(0.0, 0.3, 0.01):
        for tau_s in np.arange(0.05, 0.5, 0.02):
            ms = [filtfilt(hb, ha, below_3_hz(answer(f.accel_m_s2, delay_s, tau_s)),
                           padlen=min(len(f.t_s) - 1, pad)) for f in flights]
            gains = [float(np.dot(m[k], y[k]) / max(np.dot(m[k], m[k]), 1e-12))
                     for m, y, k in zip(ms, ys, masks)]
            err = sum(np.mean((g * m[k] - y[k]) ** 2) for g, m, y, k in zip(gains, ms, ys, masks))
            if best is None or err < best[0]:
                best = (err, float(delay_s), float(tau_s), float(np.median(gains)))
    return best[1], best[2], best[3]


def replay_accel(f: Flight, config: wh.WallHoldConfig, delay_s: float, tau_s: float,
                 gain: float) -> tuple[float, float, float | None]:
    """(hold RMS m, closest m, closest in the dropout m or None) of an acceleration
    flight flown again with ``config``:
    the vehicle accelerates by the modelled answer to the new setpoints plus the
    flight's push; the controller gets the flight's estimates' errors on the new
    distance, at their times, 10 ms old; setpoints at ``rate_hz``."""
    # (Both below 3 Hz: the push is what the answer leaves of the true acceleration.)
    push = true_accel(f) - below_3_hz(accel_answer(f.accel_m_s2, delay_s, tau_s, gain))
    est = f.estimates[(f.estimates[:, 0] >= f.t_s[0]) & (f.estimates[:, 0] <= f.t_s[-1])]
    errors = est[:, 1] - np.interp(est[:, 0], *f.flown.T)
    ctl = wh.make_controller(config)
    # The EKF's velocity as the companion gets it: the flight's error on the new one.
    ekf_error = f.ekf_m_s - f.true_m_s
    k = int(round(delay_s / DT_S))
    a = math.exp(-DT_S / tau_s)
    queue = [f.accel_m_s2[0]] * k
    modelled = gain * f.accel_m_s2[0]
    distance_m = float(np.interp(f.t_s[0], *f.flown.T))
    closing_m_s = float(f.true_m_s[0])             # SIH's north velocity: toward the wall
    command, j, measurement, engaged = f.accel_m_s2[0], 0, None, False
    next_setpoint_s = f.t_s[0]
    out = np.empty(len(f.t_s))
    for i, now in enumerate(f.t_s):
        queue.append(command)
        modelled = a * modelled + (1.0 - a) * gain * queue.pop(0)
        closing_m_s += (modelled + push[i]) * DT_S
        distance_m -= closing_m_s * DT_S
        out[i] = distance_m
        while j < len(est) and est[j, 0] <= now:
            measurement = wh.Measurement(est[j, 0] - ESTIMATE_AGE_S, distance_m + errors[j])
            j += 1
        if measurement is None or now < f.offboard_s:
            continue
        if not engaged:
            ctl.update(now, measurement, None)
            ctl.engage(now, HOLD_M)
            engaged = True
        if now >= next_setpoint_s:
            next_setpoint_s += 1.0 / config.rate_hz
            cmd = ctl.update(now, measurement, closing_m_s + ekf_error[i])
            command = cmd.acceleration_m_s2 if cmd.acceleration_m_s2 is not None else 0.0
    hold = (f.t_s >= f.offboard_s + SETTLE_S) & (f.t_s <= min(f.offboard_s + SETTLE_S + HOLD_S,
                                                             f.end_s))
    engaged_part = f.t_s >= f.offboard_s
    return (float(np.sqrt(np.mean((out[hold] - HOLD_M) ** 2))),
            float(out[engaged_part].min()), dropout_closest(f, f.t_s, out))


def dropout_closest(f: Flight, t_s: np.ndarray, distance_m: np.ndarray) -> float | None:
    """The closest distance from a ``--dropout-s`` flight's dropout to DROPOUT_SPAN_S after
    it (m), or None for a flight without one."""
    start_s = (f.marks or {}).get("dropout_start")
    if start_s is None:
        return None
    span = (t_s >= start_s) & (t_s <= start_s + DROPOUT_SPAN_S)
    return float(distance_m[span].min()) if span.any() else None


def flown(f: Flight) -> tuple[float, float, float | None]:
    t, d = f.flown.T
    hold = (t >= f.offboard_s + SETTLE_S) & (t <= min(f.offboard_s + SETTLE_S + HOLD_S, f.end_s))
    engaged = (t >= f.offboard_s) & (t <= f.end_s)
    return (float(np.sqrt(np.mean((d[hold] - HOLD_M) ** 2))), float(d[engaged].min()),
            dropout_closest(f, t, d))


def runs(paths: list[str]) -> list[Path]:
    out = []
    for p in map(Path, paths):
        out += [p] if (p / "run.csv").is_file() else sorted(q.parent for q in p.glob("run*/run.csv"))
    return out


def config_from(items: list[str], controller: str = "velocity") -> wh.WallHoldConfig:
    """The wall-hold settings of ``--set wallhold.KEY=VALUE`` items (TOML values, as
    ``companion sim --set`` takes them), on PX4's resolved odometry, with the
    ``controller`` the flights were flown with unless set."""
    try:
        settings = parse_settings(items)
    except UserError as e:
        raise SystemExit(f"replay_px4: {e}")
    if set(settings) - {"wallhold"} or set(settings.get("wallhold", {})) - set(wh.WALLHOLD_KEYS):
        raise SystemExit(f"replay_px4: --set {' '.join(items)}: expected wallhold.KEY=VALUE")
    values = {k: tomllib.loads(f"v = {v}")["v"] for k, v in settings.get("wallhold", {}).items()}
    values.setdefault("odometry", "velocity")          # what the companion resolves on PX4
    # The replay models PX4's answer to the kind of setpoints the flights were flown
    # with; the controller that sends them.
    values.setdefault("controller", controller)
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
    flights = [load(p) for p in paths]
    accel = [f.accel_m_s2 is not None for f in flights]
    if any(accel) and not all(accel):
        raise SystemExit("replay_px4: some flights were flown with acceleration setpoints, "
                         "some with velocity setpoints: replay them apart")
    plural = "s" if len(flights) > 1 else ""
    if all(accel):
        config = config_from(args.set, "acceleration")
        if config.controller != "acceleration":
            raise SystemExit("replay_px4: these flights were flown with acceleration "
                             "setpoints: wallhold.controller must be \"acceleration\"")
        delay_s, tau_s, gain = fit_accel(flights)
        print(f"PX4's answer to an acceleration setpoint: {delay_s:.2f} s dead time, "
              f"{tau_s:.2f} s lag, gain {gain:.2f} ({len(flights)} flight{plural})")
        fly_again = lambda f: replay_accel(f, config, delay_s, tau_s, gain)   # noqa: E731
    else:
        config = config_from(args.set)
        if config.controller == "acceleration":
            raise SystemExit("replay_px4: these flights were flown with velocity setpoints: "
                             "the acceleration controller cannot be replayed on them")
        delay_s, tau_s = fit(flights)
        print(f"PX4's answer to a setpoint: {delay_s:.2f} s dead time, {tau_s:.2f} s lag "
              f"({len(flights)} flight{plural})")
        fly_again = lambda f: replay(f, config, delay_s, tau_s)              # noqa: E731
    dropouts = any(f.marks and "dropout_start" in f.marks for f in flights)
    extra = f" | closest {DROPOUT_SPAN_S:g} s from the dropout, replayed / flown, m" \
        if dropouts else ""
    print(f"| flight | hold RMS replayed / flown, cm | closest replayed / flown, m{extra} |")
    print("|---|---|---|" + ("---|" if dropouts else ""))
    rows = []
    for f in flights:
        (rms, closest, drop), (rms0, closest0, drop0) = fly_again(f), flown(f)
        rows.append((rms, closest, math.nan if drop is None else drop))
        cell = "" if not dropouts else " | -" if drop is None else \
            f" | {drop:.3f} / {drop0:.3f}"
        print(f"| {f.name} | {100 * rms:.2f} / {100 * rms0:.2f} | {closest:.3f} / "
              f"{closest0:.3f}{cell} |")
    rms = np.array(rows)
    tail = f", closest in a dropout {np.nanmin(rms[:, 2]):.3f} m" if dropouts else ""
    print(f"replayed: hold RMS median {100 * np.median(rms[:, 0]):.2f} cm, largest "
          f"{100 * rms[:, 0].max():.2f} cm, closest {rms[:, 1].min():.3f} m{tail}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
