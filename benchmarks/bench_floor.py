"""Floor benchmark: the floor below is not reported as a wall, and is measured itself.

Run from a checkout after ``pip install .``::

    nice -n 10 python benchmarks/bench_floor.py            # full grid, a few minutes
    nice -n 10 python benchmarks/bench_floor.py --quick    # a smaller grid

The table is calibrated as a user would: hovering high in an open space, the floor
3 m below (5 rows, 0.40-0.60). Each test flight (its own noise seed) hovers at a
throttle half a row gap off the rows, with the floor ``H`` below the microphone and a
wall ``d`` ahead (or none). The estimator is told the height as an autopilot would
know it: off by a bias (+-8 cm, by seed) with a 15 cm spread (``LOCAL_POSITION_NED``'s
``LOCAL_HEIGHT_STD_M``). Ways to start: from take-off (the floor followed up from the
ground), in flight with the height perfectly still, and in flight with the height
wandering as measured in ArduCopter and PX4 SITL hovers (``HOVERS``). Scores per update (the updates while the first window fills
are not counted):

* **phantom**: a forward distance that is not the wall (no wall there, or more than
  2 cm from it): the floor's apparent distance included;
* **found**: a distance within 1 cm of the wall; compared with the same flight with
  no floor (same seed);
* **floor**: a floor estimate; its error against the true height, and how often it is
  more than 2 cm off (a wrong floor: the floor's phantom, which a median hides; sent
  with ``report_floor`` as the downward ``DISTANCE_SENSOR``). Beside it, how often
  a wall with the same ripple (at the floor's apparent distance, the same reflection
  coefficient, no floor) is found within 1 cm: the floor cannot be heard better than
  that wall.

The paper's method has no notion of a floor or of confidence: it reports a distance in
every update, so its phantom rate with no wall is 100 %. Both methods are scored.
Writes ``benchmarks/results/floor.md``.
"""

from __future__ import annotations

import argparse
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfilt

sys.path.insert(0, str(Path(__file__).resolve().parent))

import resultfile  # noqa: E402

from companion.estimation.calibrate import build_table  # noqa: E402
from companion.estimation.estimator import EstimatorConfig, make_estimator  # noqa: E402
from companion.estimation.physics import distance_from_path_difference_m, floor_path_difference_m  # noqa: E402
from companion.process.vehicle import LOCAL_HEIGHT_STD_M, local_height_std_m  # noqa: E402
from sim.acoustics import Geometry, render_recording  # noqa: E402

FS_HZ = 44100
TABLE_DUTIES = (0.40, 0.45, 0.50, 0.55, 0.60)
TABLE_SECONDS = 8.0
CALIBRATION_FLOOR_M = 3.0
TEST_DUTY = 0.525
FLIGHT_SECONDS = 6.0
BLOCK = 4096
FLOORS_M = (0.3, 0.5, 0.75, 1.0, 1.5, 2.0)
WALLS_M = (None, 0.1, 0.25, 0.5, 0.75, 1.0)
FLOOR_R = (0.6, 0.9)
SEEDS = (1, 2)
QUICK = dict(floors=(0.5, 1.0, 1.5), walls=(None, 0.25, 0.75), floor_r=(0.6, 0.9), seeds=(1,))
HEIGHT_BIAS_M = {1: 0.08, 2: -0.08, 3: 0.0}
HEIGHT_SCALE_ERROR = {1: 0.08, 2: -0.08, 3: 0.0}
GROUND_M = 0.10
GROUND_S = 1.0
CLIMB_M_S = 0.4
FOUND_M = 0.01
WRONG_M = 0.02
FLOOR_RANGE_M = (0.2, 1.5)
@dataclass(frozen=True)
class Hover:
    """A hover's vertical wander (the true height: RMS ``wander_m`` through a
    second-order low-pass at ``wander_hz``) and the error of the height the autopilot
    tells (its EKF's ``LOCAL_POSITION_NED`` z, besides the bias: RMS ``told_error_m``
    at ``told_error_hz``; the rate told is the derivative of the height told), as
    measured over 60 s of hover in SITL (2026-12-25); flown over floors from
    ``min_floor_m`` (a wander of 12 cm would touch a lower floor)."""

    name: str
    wander_m: float
    wander_hz: float
    told_error_m: float
    told_error_hz: float
    min_floor_m: float = 0.0


#: ArduCopter 4.5.7 SITL with its own default barometer noise (SIM_BARO_RND 0.2; the
#: copter.parm defaults have none, and hover within 1 mm): true height 1.0 cm RMS, its
#: variance below 0.12 Hz; the EKF's error 1.0 cm, its vz to 1 mm/s. PX4 SIH
#: (sihsim_quadx, GPS altitude): true height 11-13 cm RMS below 0.16 Hz, vz 9-10 cm/s;
#: the EKF's error 6-7 cm, its vz 9 cm/s off.
#: How long a run sets a wander's RMS, s.
WANDER_LONG_S = 600.0
HOVERS = (Hover("ArduCopter SITL", 0.010, 0.1, 0.010, 0.02),
          Hover("PX4 SIH", 0.12, 0.15, 0.063, 0.23, min_floor_m=1.0))
#: The methods flown: "adaptive" is the default method with the adaptive window.
METHODS = ("default", "adaptive", "paper")


@dataclass
class Run:
    method: str
    floor_m: float | None
    floor_r: float
    wall_m: float | None
    seed: int
    n: int
    phantom: float
    found: float
    floor_rate: float
    floor_err_m: float
    #: Phantom walls before the hover (on the ground and climbing), share of those
    #: updates; NaN for a flight that starts in the hover.
    phantom_climb: float = float("nan")
    #: Wrong floors: updates with a floor estimate more than WRONG_M from the true
    #: height (the floor's phantoms: a median error hides them).
    floor_wrong: float = 0.0


def table():
    rec = {d: render_recording(FS_HZ, TABLE_SECONDS, d, None, seed=500 + i,
                               geometry=Geometry(floor_height_m=CALIBRATION_FLOOR_M))
           for i, d in enumerate(TABLE_DUTIES)}
    return build_table(rec, FS_HZ)


def wander(seed: int, duration_s: float, std_m: float, corner_hz: float,
           rate_hz: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """A hover's slow vertical wander: white noise through a second-order low-pass at
    ``corner_hz`` (a vehicle's height moves smoothly), ``std_m`` RMS over the long run
    (a few seconds of a 0.1 Hz process hold a fraction of its variance: scaled to its
    own RMS they were several times too large); sampled at ``rate_hz``. Returns times
    (s) and values (m), from ``seed``."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz) + 2
    settle = int(5 * rate_hz / corner_hz)
    n_long = max(n, int(WANDER_LONG_S * rate_hz))
    sos = butter(2, corner_hz, fs=rate_hz, output="sos")
    w = sosfilt(sos, rng.normal(0.0, 1.0, n_long + settle))[settle:]
    return np.arange(n) / rate_hz, w[:n] * (std_m / w.std())


def fly(tab, method, floor_m, floor_r, wall_m, seed, wall_r=0.9, takeoff=False,
        hover: Hover | None = None) -> Run:
    """One flight, scored over its hover at ``floor_m``. ``takeoff``: from the ground
    (the microphone ``GROUND_M`` above the floor, motors running for ``GROUND_S``),
    climbing at ``CLIMB_M_S`` to the hover; the height is told with a scale error of
    ``HEIGHT_SCALE_ERROR`` (barometer: exact at the ground where it armed, off by 8 % of
    the climb) and the spread the companion gives it (``local_height_std_m``). Else the flight starts in the hover (the companion started in flight),
    the height told ``HEIGHT_BIAS_M`` off; with ``hover``, its height wanders and is told
    with that hover's error besides the bias (:class:`Hover`)."""
    geo = Geometry(floor_height_m=floor_m, floor_reflection_coefficient=floor_r,
                   reflection_coefficient=wall_r)
    climb_s = 0.0 if floor_m is None or not takeoff else (floor_m - GROUND_M) / CLIMB_M_S
    start_s = GROUND_S + climb_s if takeoff and floor_m is not None else 0.0
    scale = 1.0 + HEIGHT_SCALE_ERROR[seed]

    def height(t):
        return np.clip(GROUND_M + CLIMB_M_S * (np.asarray(t) - GROUND_S), GROUND_M, floor_m)

    floor_arg = height if start_s > 0 else None
    if hover is not None and floor_m is not None and start_s == 0.0:
        tw, w = wander(seed + 77, FLIGHT_SECONDS, hover.wander_m, hover.wander_hz)
        _, err_told = wander(seed + 78, FLIGHT_SECONDS, hover.told_error_m, hover.told_error_hz)
        vw = np.gradient(w + err_told, tw)

        def height(t):
            return floor_m + np.interp(t, tw, w)

        floor_arg = height
    x = render_recording(FS_HZ, start_s + FLIGHT_SECONDS, TEST_DUTY, wall_m, geometry=geo,
                         seed=1000 * seed + 7, floor_height_m=floor_arg).astype(np.float32)
    # "adaptive": the default method with the adaptive window (adaptive_window_s 1.5 s).
    est = make_estimator("default", tab, EstimatorConfig(adaptive_window_s=1.5)) \
        if method == "adaptive" else make_estimator(method, tab)
    out = []
    for i in range(0, x.size, BLOCK):
        if floor_m is not None and hasattr(est, "set_height"):
            if start_s > 0:
                t = (i + BLOCK / 2) / FS_HZ
                h = float(height(t))
                rate = CLIMB_M_S if GROUND_S < t < start_s else 0.0
                told = (h - GROUND_M) * scale
                est.set_height(GROUND_M + told, local_height_std_m(told), rate * scale)
            elif floor_arg is not None:
                t = (i + BLOCK / 2) / FS_HZ
                est.set_height(float(height(t)) + HEIGHT_BIAS_M[seed]
                               + float(np.interp(t, tw, err_told)), LOCAL_HEIGHT_STD_M,
                               float(np.interp(t, tw, vw)))
            else:
                est.set_height(floor_m + HEIGHT_BIAS_M[seed], LOCAL_HEIGHT_STD_M, 0.0)
        out += est.process(x[i:i + BLOCK], TEST_DUTY)
    out = [e for e in out if e.reason != "filling window"]
    before = np.array([np.nan if e.distance_m is None else e.distance_m
                       for e in out if e.t_s < start_s])
    phantom_climb = float("nan")
    if before.size:
        wrong = ~np.isnan(before) if wall_m is None else \
            ~np.isnan(before) & (np.abs(before - wall_m) > WRONG_M)
        phantom_climb = float(wrong.mean())
    out = [e for e in out if e.t_s >= start_s]
    d = np.array([np.nan if e.distance_m is None else e.distance_m for e in out])
    fl = np.array([np.nan if getattr(e, "floor_m", None) is None else e.floor_m for e in out])
    has = ~np.isnan(d)
    if wall_m is None:
        phantom, found = has.mean(), float("nan")
    else:
        phantom = (has & (np.abs(d - wall_m) > WRONG_M)).mean()
        found = (has & (np.abs(d - wall_m) <= FOUND_M)).mean()
    has_f = ~np.isnan(fl)
    truth = np.array([float(height(e.t_s)) for e in out]) if floor_arg is not None \
        else np.full(len(out), np.nan if floor_m is None else floor_m)
    err = float(np.median(np.abs(fl[has_f] - truth[has_f]))) if has_f.any() and floor_m \
        else float("nan")
    floor_wrong = float((has_f & (np.abs(fl - truth) > WRONG_M)).mean()) if floor_m else \
        float(has_f.mean())
    return Run(method, floor_m, floor_r, wall_m, seed, len(out), float(phantom), float(found),
               float(has_f.mean()), err, phantom_climb, floor_wrong)


def pct(v) -> str:
    return "–" if v is None or np.isnan(v) else f"{100 * v:.1f} %"


def mean_and_worst(runs: list[Run], score: str) -> tuple[float, Run]:
    """The mean of a score (a share, ``Run`` field ``score``) over ``runs``, and the run
    with the highest."""
    return (float(np.mean([getattr(r, score) for r in runs])),
            max(runs, key=lambda r: getattr(r, score)))


def report(runs: list[Run], same_wall: dict, elapsed_s: float, quick: bool) -> str:
    lines = []
    for method in METHODS:
        rs = [r for r in runs if r.method == method and r.floor_m is not None]
        ph = np.mean([r.phantom for r in rs])
        ph_none = np.mean([r.phantom for r in rs if r.wall_m is None])
        worst = max(rs, key=lambda r: r.phantom)
        lines.append(f"- **{method}**: phantom walls {pct(ph)} of updates over all flights "
                     f"with a floor ({pct(ph_none)} with no wall); worst flight {pct(worst.phantom)} "
                     f"(floor {worst.floor_m} m, R {worst.floor_r}, wall {worst.wall_m})")
        climbs = [r for r in rs if not np.isnan(r.phantom_climb)]
        if climbs:
            mean_c, worst_c = mean_and_worst(climbs, "phantom_climb")
            lines.append(f"  - before the hover (on the ground and climbing): phantom walls "
                         f"{pct(mean_c)} of those updates; worst flight "
                         f"{pct(worst_c.phantom_climb)} (floor {worst_c.floor_m} m, "
                         f"R {worst_c.floor_r}, wall {worst_c.wall_m})")
    lines.append("")
    lines.append("Walls found (within 1 cm) with the floor, against the same flight without "
                 "one (default method; points = percentage points):")
    lines.append("")
    lines.append("| floor H, m | floor R | " + " | ".join(f"wall {w} m" for w in WALLS_M if w) + " |")
    lines.append("|---|---|" + "---|" * sum(1 for w in WALLS_M if w))
    drops = []
    for h in sorted({r.floor_m for r in runs if r.floor_m is not None}):
        for fr in sorted({r.floor_r for r in runs if r.floor_m is not None}):
            cells = []
            for w in WALLS_M:
                if w is None:
                    continue
                with_f = [r.found for r in runs if r.method == "default" and r.floor_m == h
                          and r.floor_r == fr and r.wall_m == w]
                without = [r.found for r in runs if r.method == "default" and r.floor_m is None
                           and r.wall_m == w]
                if not with_f or not without:
                    cells.append("–")
                    continue
                a, b = float(np.mean(with_f)), float(np.mean(without))
                drops.append(b - a)
                cells.append(f"{100 * a:.0f} / {100 * b:.0f}")
            lines.append(f"| {h} | {fr} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Each cell: % with the floor / % without it.")
    lines.append("")
    worst_drop = max(drops) if drops else float("nan")
    lines.append(f"- Largest drop: {100 * worst_drop:.1f} points; mean {100 * np.mean(drops):.1f} "
                 "points (target: within 5 points)")
    lines.append("")
    lines.append("Floor estimates (default method), all walls and seeds together:")
    lines.append("")
    lines.append("| floor H, m | floor R | updates with a floor | median error | "
                 f"wrong floors (> {100 * WRONG_M:g} cm off): updates, worst flight | "
                 "a wall with the same ripple, no floor: found | adaptive window: updates with "
                 "a floor | adaptive: median error |")
    lines.append("|---|---|---|---|---|---|---|---|")
    in_range, in_range_a = [], []
    for h in sorted({r.floor_m for r in runs if r.floor_m is not None}):
        for fr in sorted({r.floor_r for r in runs if r.floor_m is not None}):
            rs = [r for r in runs if r.method == "default" and r.floor_m == h and r.floor_r == fr]
            if not rs:
                continue
            rate = float(np.mean([r.floor_rate for r in rs]))
            errs = [r.floor_err_m for r in rs if not np.isnan(r.floor_err_m)]
            err = float(np.median(errs)) if errs else float("nan")
            if FLOOR_RANGE_M[0] <= h <= FLOOR_RANGE_M[1] and fr >= 0.9:
                in_range.append((rate, err))
            ra = [r for r in runs if r.method == "adaptive" and r.floor_m == h and r.floor_r == fr]
            rate_a = float(np.mean([r.floor_rate for r in ra])) if ra else float("nan")
            errs_a = [r.floor_err_m for r in ra if not np.isnan(r.floor_err_m)]
            err_a = float(np.median(errs_a)) if errs_a else float("nan")
            if FLOOR_RANGE_M[0] <= h <= FLOOR_RANGE_M[1] and fr >= 0.9 and ra:
                in_range_a.append(rate_a)
            wrong = [r.floor_wrong for r in rs]
            lines.append(f"| {h} | {fr} | {pct(rate)} | "
                         f"{'–' if np.isnan(err) else f'{1000 * err:.1f} mm'} | "
                         f"{pct(np.mean(wrong))}, {pct(max(wrong))} | "
                         f"{pct(same_wall[h]) if fr >= 0.9 else ''} | "
                         f"{pct(rate_a) if ra else '–'} | "
                         f"{'–' if np.isnan(err_a) else f'{1000 * err_a:.1f} mm'} |")
    lines.append("")
    if in_range:
        lines.append(f"- Floors 0.2-1.5 m reflecting as a wall does (R 0.9): worst detection "
                     f"{pct(min(r for r, _ in in_range))}, worst median error "
                     f"{1000 * np.nanmax([e for _, e in in_range]):.1f} mm "
                     "(targets: >= 90 %, <= 10 mm)")
    if in_range_a:
        lines.append(f"- The same with the adaptive window: worst detection "
                     f"{pct(min(in_range_a))}")
    with_floor = [r for r in runs if r.method == "default" and r.floor_m is not None]
    if with_floor:
        mean_w, worst = mean_and_worst(with_floor, "floor_wrong")
        lines.append(f"- Wrong floors (more than {100 * WRONG_M:g} cm from the true height), "
                     f"default method: {pct(mean_w)} of "
                     f"updates over all flights; worst flight {pct(worst.floor_wrong)} (floor "
                     f"{worst.floor_m} m, R {worst.floor_r}, wall {worst.wall_m}, seed {worst.seed})")
    lines.append("")
    lines.append(f"{len(runs)} flights of {FLIGHT_SECONDS:g} s, {'quick' if quick else 'full'} "
                 f"grid; the whole benchmark {elapsed_s:.0f} s.")
    return "\n".join(lines)


def self_image_wall_m(floor_m: float) -> float:
    """The wall distance of the floor's "image with itself" (path ``sqrt(2 r_f^2 -
    r_d^2)``), m: where a wall hidden in the floor's peak puts its double image, and
    where a floor alone puts nothing (the estimator's default geometry)."""
    cfg = EstimatorConfig()
    r_d = float(np.hypot(cfg.source_axial_m, cfg.source_lateral_m))
    r_f = r_d + float(floor_path_difference_m(floor_m))
    return float(distance_from_path_difference_m(np.sqrt(2.0 * r_f ** 2 - r_d ** 2) - r_d))


def self_image_section(tab, grid, t0: float) -> str:
    """Walls at each floor's self-image place (within the 1 m reach): found with the
    floor and without it, and the phantoms (a wall there was once never found, and its
    own double image with the floor was reported in its place)."""
    rows = ["| start | floor H, m | floor R | wall, m | found: default / adaptive | "
            "found without the floor | phantoms: default / adaptive |",
            "|---|---|---|---|---|---|---|"]
    for takeoff in (True, False):
        for h in grid["floors"]:
            d = round(self_image_wall_m(h), 3)
            if d > 1.0:
                continue
            alone = np.mean([fly(tab, "default", None, 0.0, d, seed).found
                             for seed in grid["seeds"]])
            for fr in grid["floor_r"]:
                runs = {m: [fly(tab, m, h, fr, d, seed, takeoff=takeoff) for seed in grid["seeds"]]
                        for m in ("default", "adaptive")}
                found = " / ".join(pct(np.mean([r.found for r in runs[m]])) for m in runs)
                phantom = " / ".join(pct(np.mean([r.phantom for r in runs[m]])) for m in runs)
                rows.append(f"| {'take-off' if takeoff else 'in flight'} | {h} | {fr} | {d} | "
                            f"{found} | {pct(alone)} | {phantom} |")
    print(f"self-image walls done, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a smaller grid")
    args = p.parse_args(argv)
    grid = QUICK if args.quick else dict(floors=FLOORS_M, walls=WALLS_M, floor_r=FLOOR_R,
                                         seeds=SEEDS)
    t0 = time.perf_counter()
    tab = table()
    runs = []
    # The same ripple as each floor's (a wall at its apparent distance has the floor's
    # delay and, with the same coefficient, its amplitude), with no floor: how often a
    # wall is found where the floor is looked for.
    same_wall = {}
    for h in grid["floors"]:
        apparent = float(distance_from_path_difference_m(floor_path_difference_m(h)))
        same_wall[h] = float(np.mean([fly(tab, "default", None, 0.0, apparent, seed, 0.9).found
                                      for seed in grid["seeds"]]))
    modes = {}
    starts = [("take-off", True, None), ("in flight", False, None)] + [
        (hover.name, False, hover) for hover in HOVERS]
    for mode, takeoff, hover in starts:
        runs = []
        for seed in grid["seeds"]:
            for w in grid["walls"]:
                if w is not None:
                    runs.append(fly(tab, "default", None, 0.0, w, seed))
                for h in grid["floors"]:
                    if hover is not None and h < hover.min_floor_m:
                        continue
                    for fr in grid["floor_r"]:
                        for method in METHODS:
                            runs.append(fly(tab, method, h, fr, w, seed, takeoff=takeoff,
                                            hover=hover))
            print(f"{mode}: seed {seed} done, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        modes[mode] = runs
    elapsed = time.perf_counter() - t0
    body = ("## From take-off\n\nThe vehicle arms on the ground and climbs at "
            f"{CLIMB_M_S} m/s to the hover; the height is told with a "
            f"{100 * HEIGHT_SCALE_ERROR[1]:.0f} % scale error (as a barometer: exact where it "
            "armed). Scored over the hover; phantoms before it (on the ground and climbing) "
            "are counted apart.\n\n"
            + report(modes["take-off"], same_wall, elapsed, args.quick)
            + "\n\n## Started in flight\n\nThe companion starts in the hover (restarted "
            f"in flight): the height told {100 * HEIGHT_BIAS_M[1]:.0f} cm off, no floor "
            "history, and the height perfectly still: nothing tells a wall within the "
            "height's error from the floor.\n\n"
            + report(modes["in flight"], same_wall, elapsed, args.quick)
            + "".join(
                f"\n\n## Started in flight, hovering as {hover.name} does\n\nAs above, but "
                f"the height wanders as measured in {hover.name}: {100 * hover.wander_m:g} cm "
                f"RMS below about {hover.wander_hz} Hz, told with the EKF's own error besides "
                f"the bias ({100 * hover.told_error_m:g} cm RMS below about "
                f"{hover.told_error_hz} Hz, the rate told with it)"
                + (f"; floors from {hover.min_floor_m} m" if hover.min_floor_m else "")
                + ". Floors are scored against the true height at each update.\n\n"
                + report(modes[hover.name], same_wall, elapsed, args.quick)
                for hover in HOVERS)
            + "\n\n## A wall at the floor's image with itself\n\nA wall hidden in the floor's "
            "peak puts its double image where a floor alone puts nothing; that place must stay "
            "a wall's when no wall hides there (scored as above, both seeds).\n\n"
            + self_image_section(tab, grid, t0))
    cmd = "python benchmarks/bench_floor.py" + (" --quick" if args.quick else "")
    path = resultfile.write("floor", "Floor benchmark", body, cmd)
    print(path.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
