"""Command line: ``companion calibrate``, ``companion estimate``, ``companion demo``.

User errors (bad files, options, tables) print one line ``companion: error: ...`` on
stderr and exit with status 2; nothing is overwritten. ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from companion.errors import CompanionError, UserError

log = logging.getLogger("companion")

BLOCK_SAMPLES = 8192


def _setup_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * verbosity
    logging.basicConfig(level=max(level, logging.DEBUG), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _parse_recording(text: str) -> tuple[float, str]:
    duty, sep, path = text.partition("=")
    try:
        value = float(duty)
    except ValueError:
        value = None
    if not sep or not path or value is None:
        raise argparse.ArgumentTypeError(f"expected DUTY=WAV (for example 0.50=hover.wav), got {text!r}")
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"throttle {value} in {text!r} is outside [0, 1]")
    return value, path


def _estimator_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("estimator")
    g.add_argument("--window-s", type=float, default=0.5, help="averaging window, s (default 0.5)")
    g.add_argument("--temperature-c", type=float, default=20.0,
                   help="air temperature for the speed of sound, °C (default 20)")
    g.add_argument("--min-distance-m", type=float, default=0.03)
    g.add_argument("--max-distance-m", type=float, default=2.0)
    g.add_argument("--source-axial-m", type=float, default=0.15,
                   help="effective rotor source behind the microphone along the wall normal, m")
    g.add_argument("--source-lateral-m", type=float, default=0.0,
                   help="lateral offset of the source from the microphone's wall normal, m")


def _config_from_args(args):
    from companion.estimator import EstimatorConfig
    return EstimatorConfig(window_s=args.window_s, temperature_c=args.temperature_c,
                           min_distance_m=args.min_distance_m, max_distance_m=args.max_distance_m,
                           source_axial_m=args.source_axial_m,
                           source_lateral_m=args.source_lateral_m)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Acoustic wall-distance sensor from a drone's own propeller noise.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("calibrate", help="build a free-field table from free-field recordings")
    p.add_argument("--out", required=True, metavar="TABLE", help="table to write (.npz)")
    p.add_argument("--recording", action="append", required=True, type=_parse_recording,
                   metavar="DUTY=WAV", help="free-field recording at a throttle in [0, 1]; repeat")
    p.add_argument("--channel", type=int, default=None, help="channel of multichannel WAVs (from 0)")
    p.add_argument("--nfft", type=int, default=None, help="FFT size (default ~46 ms)")
    p.add_argument("--false-alarm", type=float, default=0.01,
                   help="per-update false-alarm rate the threshold is set for (default 0.01)")

    p = sub.add_parser("estimate", help="estimate the wall distance in a WAV recording")
    p.add_argument("wav", metavar="WAV")
    p.add_argument("--calibration", required=True, metavar="TABLE")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--duty", type=float, help="constant throttle in [0, 1]")
    g.add_argument("--duty-log", metavar="CSV", help="throttle over time: rows t_s,duty")
    p.add_argument("--method", choices=("default", "paper"), default="default")
    p.add_argument("--channel", type=int, default=None, help="channel of multichannel WAVs (from 0)")
    _estimator_args(p)

    p = sub.add_parser("demo", help="offline demo: simulate, calibrate, estimate, print")
    p.add_argument("--distance-m", type=float, default=0.35, help="simulated wall distance")
    p.add_argument("--duty", type=float, default=0.475, help="throttle (between table rows)")
    p.add_argument("--seconds", type=float, default=4.0, help="length of the test recording")
    p.add_argument("--out-dir", default=None, help="keep the WAVs and the table here")
    p.add_argument("--seed", type=int, default=7)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        if args.command == "calibrate":
            return cmd_calibrate(args)
        if args.command == "estimate":
            return cmd_estimate(args)
        if args.command == "demo":
            from companion.demo import run_demo
            return run_demo(args)
    except UserError as exc:
        if args.debug:
            raise
        print(f"companion: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except CompanionError as exc:
        if args.debug:
            raise
        print(f"companion: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    return 0


def cmd_calibrate(args) -> int:
    from companion.calibrate import build_table
    from companion.errors import CalibrationError
    from companion.wavio import read_wav

    out = Path(args.out)
    if out.is_dir():
        raise UserError(f"{out}: is a directory; give a file name for the table")
    if not out.parent.exists():
        raise UserError(f"{out.parent}: no such directory for the table")
    recordings, rate = {}, None
    for duty, path in args.recording:
        if duty in recordings:
            raise CalibrationError(f"two recordings for throttle {duty:g}")
        x, fs = read_wav(path, args.channel)
        if rate is not None and fs != rate:
            raise CalibrationError(f"{path} is at {fs} Hz but the other recordings are at {rate} Hz")
        rate = fs
        recordings[duty] = x
        log.info("read %s: %.1f s at %d Hz for throttle %g", path, x.size / fs, fs, duty)
    table = build_table(recordings, rate, nfft=args.nfft, false_alarm=args.false_alarm,
                        sources=[p for _, p in args.recording])
    table.save(out)
    thr = ", ".join(f"{w:g} s: {t:.1f}" for w, t in zip(table.cfar_window_s, table.cfar_z_threshold))
    print(f"wrote {out}: {table.n_rows} row(s), throttle {table.duties[0]:g}-{table.duties[-1]:g}, "
          f"{table.sample_rate_hz:g} Hz, nfft {table.nfft}; detection thresholds z ({thr})",
          file=sys.stderr)
    return 0


def cmd_estimate(args) -> int:
    import numpy as np

    from companion.estimator import make_estimator
    from companion.table import FreeFieldTable
    from companion.wavio import duty_at, read_duty_log, read_wav

    config = _config_from_args(args)
    table = FreeFieldTable.load(args.calibration)
    x, fs = read_wav(args.wav, args.channel)
    table.check_audio(fs)
    if args.duty is not None:
        if not 0.0 <= args.duty <= 1.0:
            raise UserError(f"--duty {args.duty} is outside [0, 1]")
        if not table.covers(args.duty, config.duty_tolerance):
            raise UserError(f"--duty {args.duty:g} is outside the table's throttle range "
                            f"{table.duties[0]:g}-{table.duties[-1]:g}")
        log_t = log_d = None
    else:
        log_t, log_d = read_duty_log(args.duty_log)
    est = make_estimator(args.method, table, config)
    need = max(est.nfft, int(round(config.window_s * fs)))
    if x.size < need:
        raise UserError(f"{args.wav}: {x.size / fs:.3f} s of audio is shorter than one "
                        f"{config.window_s:g} s window")
    out = sys.stdout
    last_reason = None
    for start in range(0, x.size, BLOCK_SAMPLES):
        block = x[start:start + BLOCK_SAMPLES]
        if log_t is None:
            duty = args.duty
        else:
            duty = duty_at((start + np.arange(block.size)) / fs, log_t, log_d)
        for e in est.process(block, duty):
            if e.reason != last_reason:
                if e.reason and e.reason != "filling window":
                    log.warning("from t = %.3f s: no distance (%s)", e.t_s, e.reason)
                elif last_reason and last_reason != "filling window":
                    log.info("from t = %.3f s: %s", e.t_s, "distance again" if e.distance_m else "")
                last_reason = e.reason
            out.write(json.dumps(e.as_json_dict()) + "\n")
    out.flush()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
