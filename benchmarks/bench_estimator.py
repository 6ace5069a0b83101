"""Estimator benchmark: accuracy, detection and CPU cost, paper vs default, side by side.

Run from a checkout after ``pip install .``::

    python benchmarks/bench_estimator.py            # full run, a few minutes on 2 cores
    python benchmarks/bench_estimator.py --quick    # fewer cases, for a smoke check

It simulates with settings the tests do not use (another rotor, blade count, PWM
frequency, geometry, microphone noise and seeds), so that tuning to the tests cannot
show up here. Prints Markdown tables; ``--out FILE`` also writes them to a file.
"""

from __future__ import annotations

import argparse
import os

# As the CLI does: the estimator's matrices are small, a threaded BLAS only adds CPU.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import companion
from companion.estimation.calibrate import build_table
from companion.estimation.estimator import EstimatorConfig, make_estimator
from sim.acoustics import Geometry, SourceParams, render_recording, write_wav
from sim.real import add_reflection, load_real_recording

FS = 44100
SOURCE = SourceParams(rpm_max=19000.0, n_blades=3, rotor_rpm_spread=0.02, tonal_level_db=14.0,
                      pwm_frequency_hz=12000.0, pole_pairs=6, rpm_jitter=0.005,
                      broadband_tilt_db_per_octave=-2.0, level_at_half_duty_dbfs=-20.0)
GEOMETRY = Geometry(source_axial_m=0.12, reflection_coefficient=0.85)
MIC_NOISE_DBFS = -72.0
ON_ROW, BETWEEN = 0.50, 0.525
REAL_WAV = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "allMotors_70_mic1.wav"


def render(duration_s, duty, distance, seed, **kw):
    kw.setdefault("source", SOURCE)
    kw.setdefault("geometry", GEOMETRY)
    kw.setdefault("mic_noise_dbfs", MIC_NOISE_DBFS)
    return render_recording(FS, duration_s, duty, distance, seed=seed, **kw)


class Pool:
    """Errors and counts pooled over recordings."""

    def __init__(self):
        self.err = []
        self.n = 0
        self.n_dist = 0

    def add(self, estimates, truth):
        for e in estimates:
            if e.reason == "filling window":
                continue
            self.n += 1
            if e.distance_m is not None:
                self.n_dist += 1
                tr = truth(e.t_s) if callable(truth) else truth
                if tr is not None:
                    self.err.append(e.distance_m - tr)
        return self

    def row(self):
        err = np.abs(np.array(self.err))
        frac = self.n_dist / max(self.n, 1)
        if err.size == 0:
            return [f"{100 * frac:.1f} %", "-", "-", "-", "-"]
        return [f"{100 * frac:.1f} %", f"{1000 * np.median(err):.2f}", f"{1000 * np.percentile(err, 95):.1f}",
                f"{100 * np.mean(err > 0.05):.1f} %", f"{1000 * np.sqrt(np.mean(err ** 2)):.1f}"]

    @property
    def median_mm(self):
        return 1000 * float(np.median(np.abs(self.err))) if self.err else float("nan")


HEAD = ["with distance", "median mm", "p95 mm", "> 5 cm", "RMSE mm"]


def table_md(title, header, rows):
    lines = [f"\n### {title}\n", "| " + " | ".join(header) + " |",
             "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def longest_gap_s(estimates):
    """The longest time without a distance, s, from the first full window to the end
    (the autopilot's rangefinder reads "no data" after 0.5 s of it)."""
    t = [e.t_s for e in estimates if e.reason != "filling window"]
    found = [e.t_s for e in estimates if e.reason != "filling window" and e.distance_m is not None]
    if not t:
        return float("nan")
    return float(np.max(np.diff([t[0]] + found + [t[-1]])))


#: The moving wall: at least this fraction of the updates must give a distance (the
#: RMSE is scored on those only). Below the static walls' 90 %: the wall moves at up to
#: 0.26 m/s and the tracker needs hits in a row to confirm it after each turn-around.
MOVING_DETECTION_FLOOR = 0.6


def run(method, table, x, duty, config):
    return make_estimator(method, table, config).process(x, duty)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    quick = args.quick
    t_start = time.perf_counter()
    out = []

    def emit(text):
        print(text, flush=True)
        out.append(text)

    seconds = 5.0 if quick else 8.0
    extra = {}
    log = lambda msg: print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", file=sys.stderr, flush=True)

    # ---------------------------------------------------------------- tables
    log("calibrating the dense (0.01) and coarse (0.05) tables")
    dense_duties = np.round(np.arange(0.45, 0.5501, 0.01) if quick else np.arange(0.40, 0.6001, 0.01), 3)
    coarse_duties = np.round(np.arange(0.30, 0.8001, 0.05), 3)
    tables = {
        "dense": build_table({d: render(5.0, d, None, 1000 + i) for i, d in enumerate(dense_duties)}, FS),
        "coarse": build_table({d: render(10.0, d, None, 2000 + i) for i, d in enumerate(coarse_duties)}, FS),
    }
    base = EstimatorConfig(source_axial_m=GEOMETRY.source_axial_m)

    # ---------------------------------------------------------------- static walls
    distances = [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7, 0.85, 1.0, 1.25, 1.5]
    if quick:
        distances = [0.05, 0.1, 0.3, 0.5, 0.85, 1.0, 1.5]
    windows = [0.5] if quick else [0.25, 0.5, 1.0]
    log(f"rendering {2 * (len(distances) + 1)} static recordings of {seconds:g} s")
    recs = {}
    for duty in (ON_ROW, BETWEEN):
        for i, d in enumerate(distances + [None]):
            recs[(duty, d)] = render(seconds, duty, d, 3000 + i + (100 if duty == BETWEEN else 0))
    pools = {}
    for (duty, d), x in recs.items():
        for tname, table in tables.items():
            for w in windows:
                cfg = replace(base, window_s=w)
                for method in ("default", "paper"):
                    key = (method, tname, duty, w, d)
                    pools[key] = Pool().add(run(method, table, x, duty, cfg), d)
    log("static cases done")

    def pooled(method, tname, duty, w, ds):
        p = Pool()
        for d in ds:
            q = pools[(method, tname, duty, w, d)]
            p.err += q.err
            p.n += q.n
            p.n_dist += q.n_dist
        return p

    rows = []
    for d in distances + [None]:
        r = [("none" if d is None else f"{d:.2f}")]
        for method in ("default", "paper"):
            r += pools[(method, "coarse", BETWEEN, 0.5, d)].row()[:4]
        rows.append(r)
    emit(table_md("Static walls: coarse table (rows every 0.05), throttle 0.525 (between rows), 0.5 s window",
                  ["wall m"] + [f"{m} {h}" for m in ("default", "paper") for h in HEAD[:4]], rows))

    rows = []
    band = [d for d in distances if 0.1 <= d <= 0.5]
    reach = [d for d in distances if 0.7 <= d <= 1.0]
    far = [d for d in distances if d > 1.0]
    for tname in tables:
        for duty in (ON_ROW, BETWEEN):
            for w in windows:
                for label, ds in (("0.10-0.50", band), ("0.70-1.00", reach), ("1.25-1.50", far),
                                  ("no wall", [None])):
                    for method in ("default", "paper"):
                        rows.append([tname, "on row" if duty == ON_ROW else "between", f"{w:g}", label,
                                     method] + pooled(method, tname, duty, w, ds).row())
    emit(table_md("Pooled by range, every table / throttle / window",
                  ["table", "throttle", "window s", "walls m", "method"] + HEAD, rows))

    # ---------------------------------------------------------------- moving wall
    log("moving wall")
    traj = lambda t: 0.5 + 0.25 * np.sin(1.04 * np.asarray(t))
    moving = render(30.0 if not quick else 15.0, BETWEEN, traj, 4000)
    rows = []
    for w in ([0.25, 0.5] if not quick else [0.25]):
        for method in ("default", "paper"):
            est = run(method, tables["coarse"], moving, BETWEEN, replace(base, window_s=w))
            pool = Pool().add(est, traj)
            gap_s = longest_gap_s(est)
            rows.append([f"{w:g}", method] + pool.row() + [f"{gap_s:.2f}"])
            if method == "default":
                extra[f"moving {w:g}"] = pool
                extra[f"moving gap {w:g}"] = gap_s
    emit(table_md("Moving wall 0.25-0.75 m, 0.26 m/s peak (coarse table, throttle 0.525)",
                  ["window s", "method"] + HEAD + ["longest gap s"], rows))

    # ---------------------------------------------------------------- temperature
    log("temperature")
    rows = []
    hot = {d: render(seconds, BETWEEN, d, 5000 + i, temperature_c=30.0) for i, d in enumerate(band)}
    for told in (20.0, 30.0):
        for method in ("default", "paper"):
            p = Pool()
            for d, x in hot.items():
                p.add(run(method, tables["coarse"], x, BETWEEN, replace(base, temperature_c=told)), d)
            if method == "default":
                extra[f"hot {told:g}"] = p
            rows.append(["30 °C", f"{told:g} °C", method] + p.row())
    emit(table_md("Air at 30 °C, walls 0.10-0.50 m (coarse table, between rows, 0.5 s)",
                  ["air", "--temperature-c", "method"] + HEAD, rows))

    # ---------------------------------------------------------------- throttle ramp
    log("throttle ramp")
    ramp = lambda t: 0.45 + 0.2 * np.clip(np.asarray(t) / 10.0, 0, 1)
    xr = render(seconds + 4 if quick else 14.0, ramp, 0.3, 6000)
    t = np.arange(xr.size) / FS
    rows = []
    for method in ("default", "paper"):
        est = make_estimator(method, tables["coarse"], base)
        res = []
        for i in range(0, xr.size, 8192):
            res += est.process(xr[i:i + 8192], ramp(t[i:i + 8192]))
        rows.append([method] + Pool().add(res, 0.3).row())
    emit(table_md("Throttle ramp 0.45 -> 0.65 over 10 s, wall 0.30 m (coarse table, 0.5 s)",
                  ["method"] + HEAD, rows))

    # ---------------------------------------------------------------- real noise
    rows = []
    if REAL_WAV.exists():
        log("real motor noise at 22.05 kHz")
        x, fs = load_real_recording(REAL_WAV)
        cal, test = x[: int(14 * fs)], x[int(16 * fs):]
        # The recording's second half holds a real reflection of its own at ~1.27 m
        # (it comes and goes; the recording is from reflector-detection experiments),
        # so the search stops at 1.0 m here to score the modelled walls only.
        real_cfg = replace(base, max_distance_m=1.0)
        real_table = build_table({0.70: cal}, fs, config=real_cfg)
        for w in (0.5, 1.0):
            for method in ("default", "paper"):
                p, pn = Pool(), Pool()
                for d in (0.15, 0.25, 0.35, 0.45):
                    y = add_reflection(test, fs, d, geometry=GEOMETRY)
                    p.add(run(method, real_table, y, 0.70, replace(real_cfg, window_s=w)), d)
                pn.add(run(method, real_table, test, 0.70, replace(real_cfg, window_s=w)), None)
                rows.append([f"{w:g}", method, "0.15-0.45"] + p.row())
                if method == "default":
                    extra[f"real {w:g}"] = p
                rows.append([f"{w:g}", method, "no wall"] + pn.row())
        emit(table_md("Real motor noise (22.05 kHz, single-row table from 0-14 s, modelled "
                      "reflection added to 16-32.7 s)", ["window s", "method", "walls m"] + HEAD, rows))
    else:
        log(f"{REAL_WAV} not found: real-noise cases skipped")

    # ---------------------------------------------------------------- CPU
    log("CPU cost")
    x = recs[(BETWEEN, 0.3)]
    rows = []
    # The wall at 0.3 m (tracked: the gate's search), and no wall for the default
    # (the whole range searched in every update, moving walls' acquisition included).
    for method, label, x_cpu in (("default", "default", x), ("paper", "paper", x),
                                 ("default", "default, no wall", recs[(BETWEEN, None)])):
        est = make_estimator(method, tables["coarse"], base)
        hop = est.hop
        per = []
        c0 = time.process_time()
        for i in range(0, x_cpu.size - hop + 1, hop):
            t0 = time.perf_counter()
            est.process(x_cpu[i:i + hop], BETWEEN)
            per.append(time.perf_counter() - t0)
        cpu = time.process_time() - c0
        per = np.array(per[est.nfft // hop + 2:])
        extra[f"update {label}"] = (float(np.median(per)), float(np.percentile(per, 99)))
        rows.append([label, f"{100 * cpu / (x_cpu.size / FS):.2f} %", f"{1e3 * np.median(per):.3f}",
                     f"{1e3 * np.percentile(per, 99):.3f}"])
    with tempfile.TemporaryDirectory() as tmp:
        tab = Path(tmp) / "table.npz"
        tables["coarse"].save(tab)
        # As an installed package starts (pip compiles its bytecode at install): with
        # PYTHONDONTWRITEBYTECODE set, as on this machine, a checkout would compile its
        # modules again in every run (~0.06 s of CPU, 0.6 % of a 10 s WAV).
        tree = Path(companion.__file__).resolve().parents[1]
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(tree / "companion"),
                        str(tree / "mavlink_bridge")], check=True, stdout=subprocess.DEVNULL)
        # The wall at 0.3 m, and no wall for the default: with nothing tracked it runs
        # the moving walls' acquisition (the whole range searched in every update).
        for seconds_long, x_long, methods, what in (
                (60, x, ("default", "paper"), ""), (10, x, ("default", "paper"), ""),
                (10, recs[(BETWEEN, None)], ("default",), ", no wall")):
            wav = Path(tmp) / f"wall{seconds_long}{'-none' if what else ''}.wav"
            write_wav(wav, np.tile(x_long, int(np.ceil(seconds_long * FS / x_long.size)))
                      [: seconds_long * FS], FS)
            for method in methods:
                cpus = []
                for _ in range(3):      # this machine's timing is noisy: median of 3
                    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                    subprocess.run([sys.executable, "-m", "companion", "estimate", "--calibration",
                                    str(tab), "--duty", str(BETWEEN), "--method", method, str(wav)],
                                   check=True, stdout=subprocess.DEVNULL)
                    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                    cpus.append((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
                extra[f"process {method} {seconds_long}{what}"] = float(np.median(cpus)) / seconds_long
                rows.append([f"`companion estimate --method {method}`, {seconds_long} s WAV{what}, "
                             f"whole process (median of 3)",
                             f"{100 * np.median(cpus) / seconds_long:.2f} %",
                             "-", "-"])
    emit(table_md("CPU (one core of this machine)", ["what", "CPU / audio time", "update median ms",
                                                      "update p99 ms"], rows))

    # ---------------------------------------------------------------- targets
    t1 = pooled("default", "coarse", BETWEEN, 0.5, band)
    p1 = pooled("paper", "coarse", BETWEEN, 0.5, band)
    nowall = pooled("default", "coarse", BETWEEN, 0.5, [None])
    rch = pooled("default", "coarse", BETWEEN, 0.5, reach)
    e1 = np.abs(np.array(t1.err))
    checks = [
        ("0.10-0.50 m, 0.5 s, coarse, between: median <= 3 mm", f"{t1.median_mm:.2f} mm", t1.median_mm <= 3),
        ("  ... >= 90 % of updates give a distance", f"{100 * t1.n_dist / t1.n:.1f} %", t1.n_dist / t1.n >= 0.9),
        ("  ... <= 2 % of those off by > 5 cm", f"{100 * np.mean(e1 > 0.05):.2f} %", np.mean(e1 > 0.05) <= 0.02),
        ("No wall: <= 5 % of updates give a distance", f"{100 * nowall.n_dist / nowall.n:.1f} %",
         nowall.n_dist / nowall.n <= 0.05),
        ("Default median <= 1/4 of paper's (same recordings)",
         f"{t1.median_mm:.2f} vs {p1.median_mm:.2f} mm (ratio {t1.median_mm / p1.median_mm:.2f})",
         t1.median_mm <= p1.median_mm / 4),
        ("Reach 0.7-1.0 m: >= 80 % found, median <= 10 mm",
         f"{100 * rch.n_dist / rch.n:.1f} %, {rch.median_mm:.2f} mm",
         rch.n_dist / rch.n >= 0.8 and rch.median_mm <= 10),
    ]
    mv = extra["moving 0.25"]
    mv_rmse = 1000 * float(np.sqrt(np.mean(np.array(mv.err) ** 2))) if mv.err else float("nan")
    hot = extra["hot 30"]
    hot_err = np.abs(np.array(hot.err))
    real = extra.get("real 0.5")
    upd = extra["update default"]
    upd0 = extra["update default, no wall"]
    checks += [
        ("Moving wall 0.25-0.75 m, 0.26 m/s: RMSE <= 15 mm (0.25 s window; of the updates "
         "with a distance)", f"{mv_rmse:.1f} mm", mv_rmse <= 15),
        (f"  ... >= {100 * MOVING_DETECTION_FLOOR:.0f} % of updates give a distance "
         "(longest time without one beside it)",
         f"{100 * mv.n_dist / mv.n:.1f} % (longest gap {extra['moving gap 0.25']:.2f} s)",
         mv.n_dist / mv.n >= MOVING_DETECTION_FLOOR),
        ("Real motor noise + modelled wall 0.15-0.45 m: median <= 5 mm (0.5 s)",
         "-" if real is None else f"{real.median_mm:.2f} mm", real is not None and real.median_mm <= 5),
        ("Air at 30 °C with --temperature-c 30: the 0.10-0.50 m target holds",
         f"{hot.median_mm:.2f} mm, {100 * hot.n_dist / hot.n:.1f} %, {100 * np.mean(hot_err > 0.05):.2f} % > 5 cm",
         hot.median_mm <= 3 and hot.n_dist / hot.n >= 0.9 and np.mean(hot_err > 0.05) <= 0.02),
        ("Whole `companion estimate` process <= 5 % of the audio's duration (60 s / 10 s WAV / "
         "10 s WAV, no wall)",
         f"{100 * extra['process default 60']:.2f} % / {100 * extra['process default 10']:.2f} % / "
         f"{100 * extra['process default 10, no wall']:.2f} %",
         max(extra["process default 60"], extra["process default 10"],
             extra["process default 10, no wall"]) <= 0.05),
        ("One update <= 1 ms (median / p99)", f"{1e3 * upd[0]:.2f} / {1e3 * upd[1]:.2f} ms",
         upd[1] <= 1e-3),
        ("  ... with no wall (the whole range and the moving walls' acquisition every update)",
         f"{1e3 * upd0[0]:.2f} / {1e3 * upd0[1]:.2f} ms", upd0[1] <= 1e-3),
    ]
    emit(table_md("Targets (issue #2)", ["target", "measured", "met"],
                  [[c, m, "yes" if ok else "**MISSED**"] for c, m, ok in checks]))
    emit(f"\n(benchmark took {time.perf_counter() - t_start:.0f} s)")
    if args.out:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import resultfile

        command = "python benchmarks/bench_estimator.py " + " ".join(argv or sys.argv[1:])
        Path(args.out).write_text("# Estimator benchmark\n\n" + resultfile.provenance()
                                  + f"- command: `{command}`\n" + "\n".join(out) + "\n")


if __name__ == "__main__":
    main()
