"""Wall-hold in closed loop: the targets over several seeded runs of the bench scenario,
the default controller beside the paper's Algorithm 2.

    python benchmarks/bench_wallhold.py [--runs 3] [--speed 2] [--controllers default,paper]

Each run is ``companion sim --scenario bench --seed N`` (simulated ArduCopter and
companion as separate processes over UDP; 60 s of simulated flight: a step 0.6 ->
0.35 m, 20 s of hold in turbulence, a 3 m/s wind for 3 s, a 4 s noise burst at the
microphone that loses the estimate, a mode change), once per controller
(``--set wallhold.controller=NAME``). Writes ``benchmarks/results/wallhold.md``
(per target and controller: every run's figure, the worst one, met or not) and prints
it. Run it on an idle machine: a starved companion loses its estimate (and then
brakes, as it should), which is not what this measures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import resultfile  # noqa: E402

from companion.control.wallhold import WallHoldConfig  # noqa: E402
from sim.scenario import (GUST_MIN_M, HOLD_RMS_MAX_M, HOLD_WINDOW_S, LOST_HOLD_M,  # noqa: E402
                          SETPOINT_RATE_MIN_HZ, STEP_OVERSHOOT_MAX_M, STEP_SETTLE_MAX_S,
                          lost_limits)

ROOT = Path(__file__).resolve().parents[1]


def targets() -> list:
    """(metrics key, label, unit scale, unit, worst is max?, limit, limit text)."""
    zero_s, stop_s = lost_limits(WallHoldConfig())
    return [
        ("step_settle_s", "step 0.6 -> 0.35 m: within ±2 cm after", 1.0, "s", True,
         STEP_SETTLE_MAX_S, f"<= {STEP_SETTLE_MAX_S:g} s"),
        ("step_overshoot_m", "step overshoot", 100.0, "cm", True, STEP_OVERSHOOT_MAX_M,
         f"<= {STEP_OVERSHOOT_MAX_M * 100:g} cm"),
        ("hold_rms_m", f"hold: RMS distance error over {HOLD_WINDOW_S:g} s in turbulence", 100.0,
         "cm", True, HOLD_RMS_MAX_M, f"<= {HOLD_RMS_MAX_M * 100:g} cm"),
        ("gust_min_distance_m", "3 m/s wind toward the wall for 3 s: closest distance", 1.0, "m",
         False, GUST_MIN_M, f">= {GUST_MIN_M:g} m"),
        ("lost_hold_error_m", "estimate lost: worst error while held on odometry", 100.0, "cm",
         True, LOST_HOLD_M, f"<= {LOST_HOLD_M * 100:g} cm"),
        ("lost_zero_after_s", "estimate lost: zero velocity commanded after", 1.0, "s", True,
         zero_s, f"<= {zero_s:.2f} s (coast_s + 0.2 s)"),
        ("lost_stop_after_s", "estimate lost: setpoints stopped after", 1.0, "s", True, stop_s,
         f"<= {stop_s:.2f} s (coast_s + brake_s + one period)"),
        ("setpoints_after_mode_change", "mode change: setpoints after the companion saw it",
         1.0, "", True, 0, "0"),
        ("setpoint_rate_hz", "setpoint rate while holding", 1.0, "Hz", False,
         SETPOINT_RATE_MIN_HZ, f">= {SETPOINT_RATE_MIN_HZ:g} Hz"),
    ]


def run_once(seed: int, speed: float, controller: str, tmp: Path) -> dict:
    out = tmp / f"{controller}-{seed}"
    proc = subprocess.run([sys.executable, "-m", "companion", "sim", "--scenario", "bench",
                           "--seed", str(seed), "--speed", f"{speed:g}", "--no-plot",
                           "--set", f"wallhold.controller={controller}", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    return json.loads((out / "metrics.json").read_text())


def table(results: dict[str, list[dict]], runs: int) -> str:
    names = list(results)
    head = "| target | " + " | ".join(f"{n}: runs (seeds 1-{runs}) | {n}: worst | {n}: met"
                                      for n in names) + " |"
    lines = [head, "|---|" + "---|---|---|" * len(names)]
    for key, label, scale, unit, worst_is_max, limit, text in targets():
        cells = [f"{label} ({text})"]
        for name in names:
            values = [r.get(key) for r in results[name]]
            if any(v is None for v in values):
                cells += ["not measured in a run", "-", "-"]
                continue
            worst = max(values) if worst_is_max else min(values)
            met = worst <= limit if worst_is_max else worst >= limit
            digits = 0 if key == "setpoints_after_mode_change" else 2 if scale == 1.0 else 1
            cells += [" / ".join(f"{v * scale:.{digits}f}" for v in values) + f" {unit}",
                      f"{worst * scale:.{digits}f} {unit}", "yes" if met else "**no**"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--speed", type=float, default=2.0)
    ap.add_argument("--controllers", default="default,paper")
    args = ap.parse_args()
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    results: dict[str, list[dict]] = {c: [] for c in controllers}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for controller in controllers:
            for seed in range(1, args.runs + 1):
                try:
                    results[controller].append(run_once(seed, args.speed, controller, Path(tmp)))
                except RuntimeError as exc:
                    print(exc, file=sys.stderr)
                    return 1
                print(f"{controller} run {seed} done ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr)
    body = (f"{args.runs} seeded runs of `companion sim --scenario bench` at {args.speed:g}x "
            f"per controller (`default`: PID + feed-forward with latency compensation and "
            f"holding on odometry; `paper`: the paper's Algorithm 2, proportional on the "
            f"estimate), simulated ArduCopter, {time.perf_counter() - t0:.0f} s in all.\n\n"
            + table(results, args.runs))
    path = resultfile.write("wallhold", "Wall-hold benchmark (companion sim, bench scenario)",
                            body, "python benchmarks/bench_wallhold.py " + " ".join(sys.argv[1:]))
    print(path.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
