"""Phantom walls under a hover throttle (issue 13, item 5), reproduced in simulation.

Run from a checkout::

    nice -n 10 python benchmarks/bench_hover.py            # 3 seeds x 60 s flights, ~2 min
    nice -n 10 python benchmarks/bench_hover.py --quick    # 1 seed x 30 s

A hovering multicopter's throttle is not steady: PX4 SITL in a calm hover reports
``VFR_HUD.throttle`` between 0.39 and 0.52 (std 0.016). This benchmark

1. calibrates a free-field table at 22.05 kHz (the SITL benchmarks' rate), rows every
   0.05 from 0.35 to 0.60, steady audio per row from a calibration seed;
2. renders test flights with :class:`sim.acoustics.AcousticWorld` (default source; a
   source 6 cm behind the microphone, ``R = 0.85``): the duty follows
   :func:`sim.hover.hover_duty` (mean 0.45, std 0.016, correlation 0.2 s) or is steady
   (0.47, between two rows: the control), with a still wall 0.30 m ahead or no wall;
3. feeds each flight to the default and the paper estimator in three ways:

   * ``app``: as ``companion run`` does -- the autopilot's reports
     (:func:`sim.hover.autopilot_reports`: 10-20 Hz, 50-200 ms late, whole percent)
     held, one throttle per 1024-frame audio block, the latest report that had arrived
     when the block did (``VehicleState.duty``; NaN once 0.5 s stale);
   * ``app, no latency``: the same reports without the delay (sampling and rounding);
   * ``true``: the true duty of every sample;

4. scores every update after the first second: with a distance, within 5 mm of the
   wall, confidently wrong (> 5 cm off; share of updates and of distances), and on the
   no-wall flights the share with any distance; where the wrong distances lie, and the
   reasons of the updates without a distance;
5. diagnoses one hover flight: two default estimators fed the same audio, one with the
   app's throttle and one with the true one, have the same measured spectrum; their
   references differ only by the throttle error. For every update it records the
   throttle error, the peak of the ripple power ``z`` of the app's dB difference, and
   the ``z`` of the reference error alone (``ref_true - ref_app``) per distance cell.

Writes ``benchmarks/results/hover.md`` and prints it.
"""

from __future__ import annotations

import argparse
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import math
from dataclasses import replace
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import resultfile  # noqa: E402

from companion.estimation.calibrate import build_table  # noqa: E402
from companion.estimation.estimator import EstimatorConfig, make_estimator  # noqa: E402
from sim.acoustics import AcousticWorld, Geometry, render_recording  # noqa: E402
from sim.hover import autopilot_reports, hover_duty  # noqa: E402

FS_HZ = 22050
TABLE_DUTIES = (0.35, 0.40, 0.45, 0.50, 0.55, 0.60)
HOVER_MEAN, HOVER_STD, HOVER_TAU_S = 0.45, 0.016, 0.2
STEADY_DUTY = 0.47
WALL_M = 0.30
GEOMETRY = Geometry(source_axial_m=0.06, reflection_coefficient=0.85)
CONFIG = EstimatorConfig(source_axial_m=GEOMETRY.source_axial_m)
#: ``audio.block_frames`` and ``throttle.stale_s`` of the companion's defaults.
BLOCK_FRAMES = 1024
STALE_S = 0.5
WITHIN_M, WRONG_M = 0.005, 0.05
SKIP_S = 1.0
#: (seed, report rate Hz, latency s) of the flights.
FLIGHTS = ((1, 10.0, 0.20), (2, 15.0, 0.10), (3, 20.0, 0.05))
FLIGHTS_QUICK = ((1, 10.0, 0.10),)
#: "adaptive" is the default method with the adaptive window (adaptive_window_s 1.5 s).
METHODS = ("default", "adaptive", "paper")
WRONG_BINS_M = (0.03, 0.06, 0.09, 0.12, 0.2, 0.25, 0.35, 0.5, 1.0, 2.0)


def reflection_ratio(g: Geometry, d_m: float) -> float:
    """``a = R s / (s + 2 d)`` (source on the wall normal)."""
    return g.reflection_coefficient * g.source_axial_m / (g.source_axial_m + 2.0 * d_m)


def calibrate(seconds: float, seed: int):
    recs = {d: render_recording(FS_HZ, seconds, d, None, geometry=GEOMETRY, seed=seed + i)
            for i, d in enumerate(TABLE_DUTIES)}
    return build_table(recs, FS_HZ, config=CONFIG)


def app_duty(n: int, rep_t: np.ndarray, rep_v: np.ndarray) -> np.ndarray:
    """Per-sample throttle the app hands the estimator: per block, the latest report
    arrived by the block's arrival (its last sample), NaN if none or stale."""
    out = np.empty(n)
    for start in range(0, n, BLOCK_FRAMES):
        stop = min(start + BLOCK_FRAMES, n)
        now = stop / FS_HZ
        k = int(np.searchsorted(rep_t, now, side="right")) - 1
        out[start:stop] = np.nan if k < 0 or now - rep_t[k] > STALE_S else rep_v[k]
    return out


def run_estimator(method: str, table, audio: np.ndarray, duty: np.ndarray) -> list:
    if method == "adaptive":
        est = make_estimator("default", table, replace(CONFIG, adaptive_window_s=1.5))
    else:
        est = make_estimator(method, table, CONFIG)
    out = []
    for start in range(0, audio.size, BLOCK_FRAMES):
        out += est.process(audio[start:start + BLOCK_FRAMES], duty[start:start + BLOCK_FRAMES])
    return [e for e in out if e.t_s >= SKIP_S]


def score(estimates: list, wall_m: float | None) -> dict:
    d = np.array([np.nan if e.distance_m is None else e.distance_m for e in estimates])
    n = d.size
    has = np.isfinite(d)
    out = {"n": n, "with": int(has.sum()),
           "reasons": Counter(e.reason for e in estimates if e.distance_m is None)}
    if wall_m is not None:
        err = np.abs(d - wall_m)
        wrong = has & (err > WRONG_M)
        out["within"] = int((has & (err <= WITHIN_M)).sum())
        out["wrong"] = int(wrong.sum())
        out["wrong_d"] = d[wrong]
    else:
        out["wrong_d"] = d[has]
    return out


def flight(kind: str, wall_m: float | None, seed: int, seconds: float):
    n = int(round(seconds * FS_HZ))
    duty = (hover_duty(n, FS_HZ, HOVER_MEAN, HOVER_STD, HOVER_TAU_S, seed=1000 + seed)
            if kind == "hover" else np.full(n, STEADY_DUTY))
    world = AcousticWorld(FS_HZ, geometry=GEOMETRY, seed=2000 + seed)
    return duty, world.render(duty, np.inf if wall_m is None else wall_m)


# ------------------------------------------------------------------------ diagnosis
def diagnose(table, audio: np.ndarray, duty_app: np.ndarray, duty_true: np.ndarray) -> dict:
    """Lockstep default estimators (app throttle / true throttle) on the same audio."""
    est_a = make_estimator("default", table, CONFIG)
    est_t = make_estimator("default", table, CONFIG)
    an = est_a.analyser
    hop = est_a.hop
    cells_d = an.distance_of_delay((an.j_min + np.arange(an.n_cells)) * an.dq_s)
    wall_cell = int(round(an.cell_of_distance(WALL_M)))
    rows = []
    ref_err_z, l_app_z = [], []
    resid_wrong, resid_right = [], []
    for start in range(0, audio.size, hop):
        sl = slice(start, start + hop)
        ea = est_a.process(audio[sl], duty_app[sl])
        et = est_t.process(audio[sl], duty_true[sl])
        if not ea or not et or not est_a.window_full or not est_t.window_full:
            continue
        e = ea[-1]
        if e.t_s < SKIP_S:
            continue
        meas, ref_a, valid = est_a.spectra()
        _, ref_t, _ = est_t.spectra()
        z_a, trend = an.analyse(meas - ref_a, valid, return_trend=True)
        z_t = an.analyse(meas - ref_t, valid)
        z_r = an.analyse(ref_t - ref_a, valid)
        seg = slice(max(0, start + hop - int(CONFIG.window_s * FS_HZ)), start + hop)
        err = float(np.nanmean(duty_app[seg]) - np.mean(duty_true[seg]))
        wrong = e.distance_m is not None and abs(e.distance_m - WALL_M) > WRONG_M
        k_a = int(np.argmax(z_a))
        rows.append((e.t_s, err, float(np.ptp(duty_true[seg])), e.distance_m, e.reason, wrong,
                     float(cells_d[k_a]), float(z_a[k_a]), float(z_a[wall_cell]),
                     float(cells_d[int(np.argmax(z_t))]), float(z_t.max()),
                     float(cells_d[int(np.argmax(z_r))]), float(z_r.max()),
                     float(np.mean(meas - ref_a)), float(np.mean(meas - ref_t))))
        ref_err_z.append(z_r)
        l_app_z.append(z_a)
        r = (meas - ref_a) - trend
        (resid_wrong if wrong else resid_right).append(r)
    return {"rows": rows, "cells_d": cells_d, "z_ref_err": np.array(ref_err_z),
            "z_app": np.array(l_app_z), "threshold": est_a.threshold_z,
            "freqs_hz": an.freqs_hz, "resid_wrong": np.array(resid_wrong),
            "resid_right": np.array(resid_right)}


def diagnosis_text(dg: dict) -> str:
    rows = dg["rows"]
    err = np.array([r[1] for r in rows])
    wrong = np.array([r[5] for r in rows])
    has = np.array([r[3] is not None for r in rows])
    zmax_d = np.array([r[6] for r in rows])
    zr_d = np.array([r[11] for r in rows])
    zr_max = np.array([r[12] for r in rows])
    lvl_a = np.array([r[13] for r in rows])
    lvl_t = np.array([r[14] for r in rows])
    thr = dg["threshold"]
    out = ["## Diagnosis (seed of the first flight, default method, app throttle vs true throttle)", ""]
    out.append(f"Updates {len(rows)}; detection threshold z = {thr:.1f}. Throttle error = window mean of "
               f"the app's throttle minus the true one: std {np.std(err):.4f}, "
               f"mean |err| {np.mean(np.abs(err)):.4f}.")
    out.append("")
    out.append("| abs throttle error over the window | updates | with a distance | wrong (> 5 cm) | "
               "median peak z of app dB difference | its peak at (m, median) | "
               "median peak z of the reference error alone | at (m, median) | level offset app / true (dB) |")
    out.append("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    zpk = np.array([r[7] for r in rows])
    edges = (0.0, 0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 1.0)
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (np.abs(err) >= lo) & (np.abs(err) < hi)
        if not m.any():
            continue
        out.append(f"| {lo:.4f}-{hi:.4f} | {m.sum()} | {has[m].sum()} | {wrong[m].sum()} | "
                   f"{np.median(zpk[m]):.1f} | {np.median(zmax_d[m]):.3f} | {np.median(zr_max[m]):.1f} | "
                   f"{np.median(zr_d[m]):.3f} | {np.mean(lvl_a[m]):+.2f} / {np.mean(lvl_t[m]):+.2f} |")
    # Reference-error z per distance cell, averaged over large-error updates.
    big = np.abs(err) >= 0.01
    if big.any():
        zr = dg["z_ref_err"][big].mean(axis=0)
        cd = dg["cells_d"]
        order = np.argsort(zr)[::-1][:8]
        out.append("")
        out.append("Mean z of the reference error alone (ref at true throttle minus ref at app throttle, "
                   f"|err| >= 0.01, {big.sum()} updates), strongest cells: "
                   + ", ".join(f"{cd[k]:.3f} m: {zr[k]:.0f}" for k in sorted(order)))
        for lo, hi in ((0.03, 0.13), (0.13, 0.25), (0.25, 0.35), (0.35, 2.0)):
            m = (cd >= lo) & (cd < hi)
            out.append(f"- cells {lo:.2f}-{hi:.2f} m: mean z {zr[m].mean():.1f}, max {zr[m].max():.1f}")
    if wrong.any():
        corr = np.corrcoef(np.abs(err), wrong.astype(float))[0, 1]
        out.append("")
        out.append(f"Wrong updates: mean |throttle err| {np.mean(np.abs(err[wrong])):.4f} vs "
                   f"{np.mean(np.abs(err[~wrong])):.4f} for the rest (corr {corr:+.2f}); signed err of wrong "
                   f"updates: mean {np.mean(err[wrong]):+.4f}, share positive {np.mean(err[wrong] > 0):.2f}.")
    return "\n".join(out)


# ------------------------------------------------------------------------ stresses
def stresses(table, seed: int, seconds: float, log) -> list:
    """Default method, hover flight of ``seed``: the app's throttle made worse than any
    autopilot's (an offset, a long latency, slow reports) -- does a throttle error alone
    ever make a phantom wall?"""
    lines = ["| app throttle | wall: with a distance / within 5 mm / wrong (% of updates) | "
             "no wall: with a distance (%) | wrong / no-wall distances (m) |", "|---|---|---:|---|"]
    flights = {w: flight("hover", w, seed, seconds) for w in (WALL_M, None)}
    cases = [(f"offset {b:+.2f}, 10 Hz, 100 ms", b, 10.0, 0.1) for b in (-0.05, -0.03, 0.03, 0.05)]
    cases += [("latency 500 ms, 10 Hz", 0.0, 10.0, 0.5), ("2 Hz reports, 100 ms", 0.0, 2.0, 0.1)]
    for label, bias, rate, lat in cases:
        cells = []
        wrong_d = []
        for w, (duty, audio) in flights.items():
            t, v = autopilot_reports(np.clip(duty + bias, 0, 1), FS_HZ, rate, lat, seed=seed)
            s = score(run_estimator("default", table, audio, app_duty(duty.size, t, v)), w)
            wrong_d.append(s["wrong_d"])
            cells.append(f"{pct(s['with'], s['n'])} / {pct(s['within'], s['n'])} / {pct(s['wrong'], s['n'])}"
                         if w is not None else pct(s["with"], s["n"]))
        d = np.concatenate(wrong_d)
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | "
                     f"{', '.join(f'{x:.3f}' for x in np.sort(d)[:6]) or 'none'}{' ...' if d.size > 6 else ''} |")
    log("stresses done")
    return lines


def bump_test(table, seed: int) -> list:
    """How big a broad feature of the dB difference (absent from the table) has to be to
    look like a wall: Gaussian bumps added to the no-wall flight's own dB differences."""
    duty, audio = flight("hover", None, seed, 12.0)
    est = make_estimator("default", table, CONFIG)
    an = est.analyser
    diffs = []
    for start in range(0, audio.size, est.hop):
        out = est.process(audio[start:start + est.hop], duty[start:start + est.hop])
        if out and est.window_full and out[-1].t_s >= SKIP_S:
            m, r, _ = est.spectra()
            diffs.append(m - r)
    diffs = diffs[::4]
    cd = an.distance_of_delay((an.j_min + np.arange(an.n_cells)) * an.dq_s)
    f = an.freqs_hz
    lines = [f"Threshold z = {est.threshold_z:.1f}; {len(diffs)} no-wall dB differences (per-bin std "
             f"{np.mean([np.std(x) for x in diffs]):.2f} dB).", "",
             "| bump added to the dB difference | median peak z | at (m, median) | share above threshold |",
             "|---|---:|---:|---:|"]
    for amp in (0.0, 1.0, 2.0, 3.0, 4.0, 6.0):
        for fc, sd in ((2000.0, 500.0), (3000.0, 1000.0)):
            if amp == 0.0 and fc != 2000.0:
                continue
            bump = amp * np.exp(-0.5 * ((f - fc) / sd) ** 2)
            zs = [an.analyse(x + bump, an.all_valid) for x in diffs]
            pk = np.array([z.max() for z in zs])
            at = np.array([cd[int(np.argmax(z))] for z in zs])
            name = "none" if amp == 0.0 else f"{amp:g} dB at {fc / 1000:g} kHz, sd {sd:g} Hz"
            lines.append(f"| {name} | {np.median(pk):.1f} | {np.median(at):.3f} | "
                         f"{100 * np.mean(pk > est.threshold_z):.0f} % |")
    return lines


# ------------------------------------------------------------------------ report
def pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:.1f}" if b else "-"


def _groups(results: list):
    """``(key, results)`` per (flight, wall, method, feed), in first-seen order."""
    groups: dict = {}
    for r in results:
        groups.setdefault((r["kind"], r["wall"], r["method"], r["feed"]), []).append(r)
    return groups.items()


def table_rows(results: list) -> list:
    lines = ["| flight | wall | method | throttle given | updates | with a distance (%) | "
             "within 5 mm (% of updates) | wrong > 5 cm (% of updates) | wrong (% of distances) |",
             "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for k, rs in _groups(results):
        n = sum(r["n"] for r in rs)
        w = sum(r["with"] for r in rs)
        if k[1] is None:
            lines.append(f"| {k[0]} | none | {k[2]} | {k[3]} | {n} | {pct(w, n)} | - | - | "
                         f"(no-wall rate {pct(w, n)}) |")
        else:
            wi = sum(r["within"] for r in rs)
            wr = sum(r["wrong"] for r in rs)
            lines.append(f"| {k[0]} | {k[1]:.2f} m | {k[2]} | {k[3]} | {n} | {pct(w, n)} | {pct(wi, n)} | "
                         f"{pct(wr, n)} | {pct(wr, w)} |")
    return lines


def wrong_and_reasons(results: list) -> list:
    lines = ["| flight | wall | method | throttle given | wrong/no-wall distances: counts per bin (m) | "
             "reasons for no distance |", "|---|---|---|---|---|---|"]
    for k, rs in _groups(results):
        d = np.concatenate([r["wrong_d"] for r in rs])
        hist, _ = np.histogram(d, bins=WRONG_BINS_M)
        bins = ", ".join(f"{lo:g}-{hi:g}: {c}" for lo, hi, c in zip(WRONG_BINS_M[:-1], WRONG_BINS_M[1:], hist)
                         if c) or "none"
        reasons = sum((r["reasons"] for r in rs), Counter())
        rs_text = ", ".join(f"{name} {c}" for name, c in reasons.most_common()) or "-"
        lines.append(f"| {k[0]} | {'none' if k[1] is None else f'{k[1]:.2f} m'} | {k[2]} | {k[3]} | "
                     f"{bins} | {rs_text} |")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one 30 s flight per case")
    ap.add_argument("--no-write", action="store_true", help="print only, do not write results/hover.md")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    log = lambda msg: print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)
    flights = FLIGHTS_QUICK if args.quick else FLIGHTS
    seconds = 30.0 if args.quick else 60.0
    cal_s = 8.0 if args.quick else 10.0
    table = calibrate(cal_s, seed=500)
    log(f"table {TABLE_DUTIES[0]}-{TABLE_DUTIES[-1]}, {cal_s:g} s per row; thresholds "
        f"{np.round(table.cfar_z_threshold, 1).tolist()}")
    a = reflection_ratio(GEOMETRY, WALL_M)
    results, diag, duty_stats = [], None, []
    for seed, rate_hz, latency_s in flights:
        for kind in ("hover", "steady"):
            for wall in (WALL_M, None):
                duty, audio = flight(kind, wall, seed, seconds)
                if kind == "hover" and wall is not None:
                    duty_stats.append((seed, float(duty.mean()), float(duty.std()), float(duty.min()),
                                       float(duty.max())))
                feeds = {}
                rep_t, rep_v = autopilot_reports(duty, FS_HZ, rate_hz, latency_s, seed=seed)
                feeds[f"app ({rate_hz:g} Hz, {1000 * latency_s:.0f} ms, 1 %)"] = app_duty(duty.size, rep_t, rep_v)
                if kind == "hover":
                    rt0, rv0 = autopilot_reports(duty, FS_HZ, rate_hz, 0.0, seed=seed)
                    feeds[f"app, no latency ({rate_hz:g} Hz, 1 %)"] = app_duty(duty.size, rt0, rv0)
                feeds["true (per sample)"] = duty
                for feed, given in feeds.items():
                    for method in METHODS:
                        est = run_estimator(method, table, audio, given)
                        s = score(est, wall)
                        s.update(kind=kind, wall=wall, method=method,
                                 feed=feed.split(" (")[0] if feed.startswith("true") else
                                 ("app" if "no latency" not in feed else "app, no latency"),
                                 seed=seed)
                        results.append(s)
                if diag is None and kind == "hover" and wall is not None:
                    diag = diagnose(table, audio, next(iter(feeds.values())), duty)
                log(f"seed {seed}: {kind}, {'wall' if wall else 'no wall'} done")
    stress = stresses(table, flights[0][0], seconds, log)
    bumps = bump_test(table, flights[0][0])
    os.makedirs("/tmp/hover", exist_ok=True)
    np.savez_compressed("/tmp/hover/diag.npz", cells_d=diag["cells_d"], z_ref_err=diag["z_ref_err"],
                        z_app=diag["z_app"], freqs_hz=diag["freqs_hz"], resid_wrong=diag["resid_wrong"],
                        resid_right=diag["resid_right"],
                        rows=np.array([(r[0], r[1], r[2], np.nan if r[3] is None else r[3], r[5], r[6], r[7],
                                        r[8], r[9], r[10], r[11], r[12], r[13], r[14]) for r in diag["rows"]]))
    body = [f"Default source, geometry s = {GEOMETRY.source_axial_m} m, R = {GEOMETRY.reflection_coefficient}; "
            f"wall {WALL_M} m: a = R s / (s + 2 d) = {a:.4f} ({20 * math.log10(a):.1f} dB). "
            f"{FS_HZ} Hz, table rows {', '.join(f'{d:g}' for d in TABLE_DUTIES)} ({cal_s:g} s each). "
            f"Hover throttle: Ornstein-Uhlenbeck, mean {HOVER_MEAN}, std {HOVER_STD}, tau {HOVER_TAU_S} s; "
            f"steady control {STEADY_DUTY}. Flights of {seconds:g} s; (seed, report rate, latency): "
            + "; ".join(f"({s}, {r:g} Hz, {1000 * l:.0f} ms)" for s, r, l in flights)
            + f". Updates before {SKIP_S:g} s not scored. Estimator: defaults with source_axial_m = "
            f"{CONFIG.source_axial_m}.",
            "",
            "Hover duty per flight (seed: mean, std, min-max): "
            + "; ".join(f"{s}: {m:.3f}, {sd:.4f}, {lo:.3f}-{hi:.3f}" for s, m, sd, lo, hi in duty_stats),
            "", "Targets: wrong <= 1 % of distances; within 5 mm >= 90 % of updates; no-wall rate <= 1 %.",
            "", *table_rows(results), "", "## Where the wrong distances are, and why updates gave none", "",
            *wrong_and_reasons(results), "", diagnosis_text(diag), "",
            f"## Stresses (default method, seed {flights[0][0]}, hover, {seconds:g} s)", "", *stress, "",
            "## What it takes: a broad feature in the dB difference that the table lacks", "", *bumps, "",
            f"Elapsed {time.perf_counter() - t0:.0f} s."]
    text = "\n".join(body)
    cmd = "nice -n 10 python benchmarks/bench_hover.py" + (" --quick" if args.quick else "")
    if not args.no_write:
        path = resultfile.write("hover", "Phantom walls under a hover throttle (issue 13, item 5)", text, cmd)
        log(f"wrote {path}")
    print(text)


if __name__ == "__main__":
    main()
