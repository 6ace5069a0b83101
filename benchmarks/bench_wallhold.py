"""Wall-hold in closed loop: the issue's targets over several seeded runs of the bench scenario.

    python benchmarks/bench_wallhold.py [--runs 3] [--speed 2]

Each run is ``companion sim --scenario bench --seed N`` (simulated ArduCopter and
companion as separate processes over UDP; 60 s of simulated flight). Prints, per
target, every run's figure, the worst one and whether the worst meets the target.
Run it on an idle machine: a starved companion loses its estimate (and then brakes,
as it should), which is not what this measures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (metrics key, label, unit scale, unit, worst is max?, limit, limit text)
TARGETS = [
    ("step_settle_s", "step 0.6 -> 0.35 m: within ±2 cm after", 1.0, "s", True, 3.0, "<= 3 s"),
    ("step_overshoot_m", "step overshoot", 100.0, "cm", True, 0.03, "<= 3 cm"),
    ("hold_rms_m", "hold: RMS distance error over 20 s in turbulence", 100.0, "cm", True, 0.01,
     "<= 1 cm"),
    ("gust_min_distance_m", "0.3 m/s gust toward the wall: closest distance", 1.0, "m", False,
     0.15, ">= 0.15 m"),
    ("lost_zero_after_s", "estimate lost: zero velocity commanded after", 1.0, "s", True, 0.5,
     "<= 0.5 s"),
    ("lost_stop_after_s", "estimate lost: setpoints stopped after", 1.0, "s", True, 1.35,
     "<= 1.35 s (lost_timeout_s + brake_s + one period)"),
    ("setpoints_after_mode_change", "mode change: setpoints after the companion saw it", 1.0, "",
     True, 0, "0"),
    ("setpoint_rate_hz", "setpoint rate while holding", 1.0, "Hz", False, 10.0, ">= 10 Hz"),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--speed", type=float, default=2.0)
    args = ap.parse_args()
    results = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(1, args.runs + 1):
            out = Path(tmp) / f"run{seed}"
            proc = subprocess.run([sys.executable, "-m", "companion", "sim", "--scenario", "bench",
                                   "--seed", str(seed), "--speed", f"{args.speed:g}", "--no-plot",
                                   "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
            if proc.returncode != 0:
                print(proc.stderr, file=sys.stderr)
                return 1
            results.append(json.loads((out / "metrics.json").read_text()))
            print(f"run {seed} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    print(f"| target | runs (seeds 1-{args.runs}) | worst | met |")
    print("|---|---|---|---|")
    for key, label, scale, unit, worst_is_max, limit, text in TARGETS:
        values = [r.get(key) for r in results]
        if any(v is None for v in values):
            print(f"| {label} ({text}) | missing in a run | - | no |")
            continue
        worst = max(values) if worst_is_max else min(values)
        met = worst <= limit if worst_is_max else worst >= limit
        digits = 0 if key == "setpoints_after_mode_change" else 2 if scale == 1.0 else 1
        shown = " / ".join(f"{v * scale:.{digits}f}" for v in values)
        print(f"| {label} ({text}) | {shown} {unit} | {worst * scale:.{digits}f} {unit} | "
              f"{'yes' if met else 'NO'} |")
    print(f"\n{args.runs} runs of {results[0].get('scenario')} at {args.speed:g}x in "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
