"""``companion demo``: an offline run of the whole method on simulated audio.

Simulates the vehicle's free-field noise at five throttles and calibrates a table from
it, simulates a recording with a wall (at a throttle between table rows) and one with
no wall, runs both estimators and prints what they found.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

SAMPLE_RATE_HZ = 44100
TABLE_DUTIES = (0.40, 0.45, 0.50, 0.55, 0.60)
TABLE_SECONDS = 6.0


def _summary(estimates, truth_m):
    ds = np.array([e.distance_m for e in estimates if e.distance_m is not None])
    n = sum(1 for e in estimates if e.reason != "filling window")
    frac = ds.size / max(n, 1)
    if truth_m is None or ds.size == 0:
        return frac, None, None
    err = np.abs(ds - truth_m)
    return frac, float(np.median(ds)), float(np.median(err))


def run_demo(args) -> int:
    from companion.estimation.calibrate import build_table
    from companion.errors import UserError
    from companion.estimation.estimator import EstimatorConfig, make_estimator
    from sim.acoustics import render_recording, write_wav

    if not 0.03 <= args.distance_m <= 1.8:
        raise UserError(f"--distance-m {args.distance_m} is outside the demo's 0.03-1.8 m")
    if not TABLE_DUTIES[0] <= args.duty <= TABLE_DUTIES[-1]:
        raise UserError(f"--duty {args.duty} is outside the demo table's "
                        f"{TABLE_DUTIES[0]}-{TABLE_DUTIES[-1]}")
    if not 1.0 <= args.seconds <= 600.0:
        raise UserError(f"--seconds {args.seconds} is outside the demo's 1-600 s")
    out_dir = None
    if args.out_dir:
        out_dir = Path(args.out_dir)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"{out_dir}: cannot create the output directory "
                            f"({exc.strerror or exc})") from exc
    out = sys.stdout
    t0 = time.perf_counter()
    out.write(f"1. simulating free-field noise at throttle {', '.join(map(str, TABLE_DUTIES))} "
              f"({TABLE_SECONDS:g} s each, {SAMPLE_RATE_HZ} Hz)\n")
    recordings = {d: render_recording(SAMPLE_RATE_HZ, TABLE_SECONDS, d, None, seed=args.seed + i)
                  for i, d in enumerate(TABLE_DUTIES)}
    table = build_table(recordings, SAMPLE_RATE_HZ)
    out.write(f"2. calibrated: {table.n_rows} rows, nfft {table.nfft}, detection threshold "
              f"z > {table.z_threshold(0.5):.1f} for a 0.5 s window\n")
    wall = render_recording(SAMPLE_RATE_HZ, args.seconds, args.duty, args.distance_m,
                            seed=args.seed + 100)
    free = render_recording(SAMPLE_RATE_HZ, args.seconds, args.duty, None, seed=args.seed + 200)
    out.write(f"3. simulated {args.seconds:g} s at throttle {args.duty} with a wall at "
              f"{args.distance_m} m, and {args.seconds:g} s with no wall\n")
    out.write("4. estimates (0.5 s window):\n")
    out.write(f"   {'method':8s} {'recording':10s} {'updates with a distance':>24s} "
              f"{'median distance':>16s} {'median |error|':>15s}\n")
    for method in ("default", "paper"):
        for name, x, truth in (("wall", wall, args.distance_m), ("no wall", free, None)):
            est = make_estimator(method, table, EstimatorConfig())
            frac, med, err = _summary(est.process(x, args.duty), truth)
            med_s = "-" if med is None else f"{med:.4f} m"
            err_s = "-" if err is None else f"{err * 1000:.2f} mm"
            out.write(f"   {method:8s} {name:10s} {frac * 100:23.0f}% {med_s:>16s} {err_s:>15s}\n")
    if out_dir is not None:
        d = out_dir
        paths = []
        try:
            for duty, x in recordings.items():
                p = d / f"free_{duty:.2f}.wav"
                write_wav(p, x, SAMPLE_RATE_HZ)
                paths.append(f"--recording {duty:.2f}={p}")
            table.save(d / "table.npz")
            write_wav(d / "wall.wav", wall, SAMPLE_RATE_HZ)
            write_wav(d / "free.wav", free, SAMPLE_RATE_HZ)
        except OSError as exc:
            raise UserError(f"{d}: cannot write the demo files ({exc.strerror or exc})") from exc
        out.write(f"5. wrote the recordings and the table to {d}/; try:\n"
                  f"   companion calibrate --out {d}/table.npz {' '.join(paths)}\n"
                  f"   companion estimate --calibration {d}/table.npz --duty {args.duty} {d}/wall.wav\n")
    out.write(f"done in {time.perf_counter() - t0:.1f} s\n")
    return 0
