"""Wall calibration benchmark: the distance bias of a four-rotor vehicle, before and
after ``companion calibrate --wall-distance-m``.

Run from a checkout after ``pip install .``::

    nice -n 10 python benchmarks/bench_geometry.py            # both rotor models, ~5 min
    nice -n 10 python benchmarks/bench_geometry.py --quick    # rotor A only

A quadrotor (``sim.worlds``: rotors 0.04 m and 0.20 m behind the microphone, 0.08 m
beside it, each its own source) is calibrated free-field (rows 0.45-0.55, 8 s each, one
session). The estimator is told what a user would guess, the rotors' centre (0.12 m
behind, on the axis). Wall recordings (4 s, a second session) are made at measured
distances and learned into the table (:func:`companion.estimation.calibrate.learn_wall_geometry`):
one wall, or a near and a far one. A third session, at a throttle half a row gap off
the rows, flies at walls 0.1-1.0 m; each row gives the share of updates with a distance
(the detection rate), the share within 5 mm, and the median signed error, before and
after. Window 1 s (a still vehicle). Writes ``benchmarks/results/geometry.md``.
"""

from __future__ import annotations

import argparse
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import resultfile  # noqa: E402
from bench_detection import MIC_NOISE_DBFS, ROTOR_A, ROTOR_B  # noqa: E402

from companion.estimation.calibrate import build_table, learn_wall_geometry  # noqa: E402
from companion.errors import CalibrationError  # noqa: E402
from companion.estimation.estimator import DefaultEstimator, EstimatorConfig  # noqa: E402
from sim.worlds import RotorLayout, Wall, compose_microphone, render_rotor_sources  # noqa: E402

FS_HZ = 44100
QUAD = RotorLayout.quad(centre_axial_m=0.12, arm_axial_m=0.08, arm_lateral_m=0.08)
DUTIES = (0.45, 0.5, 0.55)
TEST_DUTY = 0.525
CENTRE = EstimatorConfig(source_axial_m=0.12, source_lateral_m=0.0, max_distance_m=1.2,
                         window_s=1.0)
TEST_WALLS_M = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)
CALIBRATIONS = {"one wall at 0.3 m": (0.3,), "walls at 0.15 and 0.4 m": (0.15, 0.4),
                "walls at 0.15 and 0.5 m": (0.15, 0.5)}
WITHIN_M = 0.005


def _mic(sources, distance_m, seed):
    wall = None if distance_m is None else Wall(0.85)
    return compose_microphone(sources, FS_HZ, QUAD, wall, distance_m,
                              mic_noise_dbfs=MIC_NOISE_DBFS, seed=seed)


def _score(table, x, truth_m):
    est = [e for e in DefaultEstimator(table, CENTRE).process(x, TEST_DUTY)
           if e.reason != "filling window"]
    ds = np.array([e.distance_m for e in est if e.distance_m is not None])
    n = max(len(est), 1)
    return {"with": ds.size / n,
            "within": float(np.sum(np.abs(ds - truth_m) <= WITHIN_M)) / n,
            "median_mm": 1000.0 * (float(np.median(ds)) - truth_m) if ds.size else None}


def run_rotor(name, params, seed0):
    cal = {d: _mic(render_rotor_sources(FS_HZ, 8.0, d, params, session_seed=seed0 + 1,
                                        seed=seed0 + 10 + i), None, seed0 + 20 + i)
           for i, d in enumerate(DUTIES)}
    table = build_table(cal, FS_HZ, config=CENTRE)
    wall_src = render_rotor_sources(FS_HZ, 4.0, TEST_DUTY, params, session_seed=seed0 + 2,
                                    seed=seed0 + 30)
    tables, notes = {"told the centre (no wall calibration)": table}, []
    for label, walls_m in CALIBRATIONS.items():
        walls = [(d, TEST_DUTY, _mic(wall_src, d, seed0 + 40), f"{d} m") for d in walls_m]
        try:
            learned = learn_wall_geometry(table, walls, config=CENTRE)
        except CalibrationError as exc:
            notes.append(f"rotor {name}, {label}: calibration refused: {exc}")
            continue
        s_m, h_m = learned.wall_geometry
        tables[f"{label} (learned s {s_m:.3f}, h {h_m:.3f} m)"] = learned
    flight = render_rotor_sources(FS_HZ, 6.0, TEST_DUTY, params, session_seed=seed0 + 3,
                                  seed=seed0 + 50)
    rows = []
    for d in TEST_WALLS_M:
        x = _mic(flight, d, seed0 + 60)
        for label, t in tables.items():
            rows.append({"rotor": name, "table": label, "d_m": d, **_score(t, x, d)})
    return rows, notes


def report(rows, notes, elapsed_s, quick):
    out = ["Median signed error of the reported distances (mm), with the share of updates "
           "with a distance and within 5 mm beside it, at each wall distance. 'max |bias|' "
           "is over the walls where at least half the updates give a distance.\n"]
    for rotor in sorted({r["rotor"] for r in rows}):
        sel = [r for r in rows if r["rotor"] == rotor]
        out.append(f"\n### Rotor {rotor}\n")
        out.append("| table | " + " | ".join(f"{d:g} m" for d in TEST_WALLS_M) + " | max |bias| mm |")
        out.append("|---" * (len(TEST_WALLS_M) + 2) + "|")
        for label in dict.fromkeys(r["table"] for r in sel):
            cells, worst = [], 0.0
            for d in TEST_WALLS_M:
                r = next(r for r in sel if r["table"] == label and r["d_m"] == d)
                if r["median_mm"] is None:
                    cells.append(f"- ({100 * r['with']:.0f} %)")
                    continue
                cells.append(f"{r['median_mm']:+.1f} ({100 * r['with']:.0f} % / "
                             f"{100 * r['within']:.0f} %)")
                if r["with"] >= 0.5:
                    worst = max(worst, abs(r["median_mm"]))
            out.append(f"| {label} | " + " | ".join(cells) + f" | {worst:.1f} |")
    out.append("\nCells: median error mm (with a distance / within 5 mm).")
    out.extend(f"\n- {n}" for n in notes)
    out.append(f"\nTarget (issue #13): |bias| <= 2 mm over 0.1-1.0 m with the wall calibration. "
               f"Run time {elapsed_s:.0f} s{' (quick)' if quick else ''}.")
    return "\n".join(out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="rotor A only")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    rows, notes = [], []
    for i, (name, params) in enumerate((("A", ROTOR_A), ("B", ROTOR_B))[:1 if args.quick else 2]):
        r, n = run_rotor(name, params, 1000 * (i + 1))
        rows += r
        notes += n
        print(f"rotor {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    body = report(rows, notes, time.perf_counter() - t0, args.quick)
    cmd = "python benchmarks/bench_geometry.py" + (" --quick" if args.quick else "")
    path = resultfile.write("geometry", "Wall calibration (source position) benchmark", body, cmd)
    print(path.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
