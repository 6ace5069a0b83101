"""Command line: ``companion calibrate``, ``estimate``, ``run``, ``replay``, ``demo``,
``sim``, ``sim-autopilot``.

The one module of the product that knows the simulator: ``demo``, ``sim`` and
``sim-autopilot`` import :mod:`sim` when they run (the dependency arrows are
simulator -> product -> bridge; nothing else in ``companion`` imports ``sim``).

User errors (bad files, options, tables) print one line ``companion: error: ...`` on
stderr and exit with status 2; nothing is overwritten. ``--debug`` shows tracebacks.

``estimate`` never turns unusable audio into a distance: updates over NaN/inf samples,
digital silence, clipping, an unknown throttle or one outside the table have
``"distance_m": null`` and the reason is logged on stderr -- a warning when such a
problem starts (once, until analysis resumes), an info line (``-v``) for a plain
"no wall detected".
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
from pathlib import Path

from companion.errors import CompanionError, UserError

# The estimator's matrices are small: a multi-threaded BLAS only burns a second core
# of the companion board. Set before numpy is first imported (the user's value wins).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

log = logging.getLogger("companion")

BLOCK_SAMPLES = 8192
#: Reasons for a null estimate that are normal operation, not a problem of the input.
_NORMAL_REASONS = {"no wall detected"}
_QUIET_REASONS = {"filling window"}


class _Formatter(logging.Formatter):
    """``companion: warning: message`` -- one line, like the error messages."""

    def format(self, record: logging.LogRecord) -> str:
        return f"companion: {record.levelname.lower()}: {' '.join(record.getMessage().split())}"


def _setup_logging(verbosity: int) -> None:
    level = max(logging.WARNING - 10 * verbosity, logging.DEBUG)
    root = logging.getLogger()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter())
    root.handlers[:] = [handler]
    root.setLevel(level)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


class _ArgumentParser(argparse.ArgumentParser):
    """argparse with errors in the same one-line form as ours (exit status 2)."""

    def error(self, message):
        self.exit(2, f"companion: error: {' '.join(message.split())} "
                     f"(see '{self.prog} --help')\n")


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
    g.add_argument("--adaptive-window-s", type=float, default=0.0, metavar="S",
                   help="also integrate over S seconds while the wall and vehicle are steady "
                        "(e.g. 1.5; default 0: off)")
    g.add_argument("--sub-bands", action="store_true",
                   help="also look for a wall that reflects only the lows, in the low bands "
                        "the table has thresholds for (soft walls, curtains)")
    g.add_argument("--temperature-c", type=float, default=20.0,
                   help="air temperature for the speed of sound, °C (default 20)")
    g.add_argument("--taper-alpha", type=float, default=None, metavar="A",
                   help="band taper, Tukey's cosine fraction (default: the table's); the "
                        "table must have been calibrated with the same")
    g.add_argument("--min-distance-m", type=float, default=0.03)
    g.add_argument("--max-distance-m", type=float, default=2.0)
    g.add_argument("--source-axial-m", type=float, default=0.15,
                   help="effective rotor source behind the microphone along the wall normal, m")
    g.add_argument("--source-lateral-m", type=float, default=0.0,
                   help="lateral offset of the source from the microphone's wall normal, m")


def _settings_file(path: str):
    """The estimator settings of the TOML configuration at ``path`` (its
    ``[estimation]``, as ``companion run --config`` reads them)."""
    from companion.process.config import load_config

    if not Path(path).is_file():
        raise UserError(f"--config {path}: no such file")
    return load_config(path).estimation.settings


def _calibration_config(args):
    """The estimator settings a table's thresholds are learned with: the ``--config``
    file's (the defaults without one), with ``--taper-alpha`` over them."""
    from dataclasses import replace

    from companion.estimation.estimator import EstimatorConfig

    settings = _settings_file(args.config) if args.config else EstimatorConfig()
    if args.taper_alpha is not None:
        settings = replace(settings, taper_alpha=args.taper_alpha)
    return settings


def _config_from_args(args):
    """``companion estimate``'s settings: the ``--config`` file's (the defaults without
    one), with the estimator options given over them."""
    from dataclasses import replace

    from companion.estimation.estimator import EstimatorConfig

    settings = _settings_file(args.config) if args.config else EstimatorConfig()
    return replace(settings, **{k: getattr(args, k) for k in args.estimator_options
                                if getattr(args, k) is not None})


def _given_estimator_args(p: argparse.ArgumentParser) -> None:
    """The estimator options, None unless given (``args.estimator_options`` names them)."""
    _estimator_args(p)
    probe = argparse.ArgumentParser(add_help=False)
    _estimator_args(probe)
    given = tuple(vars(probe.parse_args([])))
    p.set_defaults(estimator_options=given, **dict.fromkeys(given))


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The command line's parser; given ``argv``, the parser for that command line only
    (``companion sim``'s options are left out unless ``"sim"`` is among its words)."""
    parser = _ArgumentParser(
        prog="companion",
        description="Acoustic wall-distance sensor from a drone's own propeller noise.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("calibrate", help="build a free-field table from free-field recordings")
    p.add_argument("--out", required=True, metavar="TABLE", help="table to write (.npz)")
    p.add_argument("--recording", action="append", type=_parse_recording,
                   metavar="DUTY=WAV", help="free-field recording at a throttle in [0, 1]; repeat")
    p.add_argument("--live", action="store_true",
                   help="record the table now: motors driven with MAV_CMD_DO_MOTOR_TEST")
    p.add_argument("--link", metavar="URL", help="--live: the autopilot's link")
    p.add_argument("--duties", default="0.30:0.80:0.05", help="--live: START:STOP:STEP or a list")
    p.add_argument("--seconds", type=float, default=30.0, help="--live: seconds per throttle")
    p.add_argument("--audio", default="mic", help="--live: audio source (mic, mic:DEVICE, stdin)")
    p.add_argument("--sample-rate", type=int, default=44100, help="--live: sample rate, Hz")
    p.add_argument("--channel", type=int, default=None, help="channel of multichannel WAVs (from 0)")
    p.add_argument("--nfft", type=int, default=None, help="FFT size (default ~46 ms)")
    p.add_argument("--false-alarm", type=float, default=0.01,
                   help="per-update false-alarm rate the threshold is set for (default 0.01)")
    p.add_argument("--taper-alpha", type=float, default=None, metavar="A",
                   help="band taper the thresholds are learned with, Tukey's cosine fraction "
                        "(default 0.75; 1: Hann's, as tables made before 2026-12-25); the "
                        "table records it and is estimated with it")
    p.add_argument("--height-m", type=float, default=None, metavar="H",
                   help="the microphone's height above the floor while recording, m: its "
                        "reflection is in the table, and the estimator keeps out of its delay")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML configuration whose [estimation] settings the thresholds are "
                        "learned for: the one companion run will use (default: the "
                        "estimator's defaults)")
    g = p.add_argument_group(
        "wall geometry", "learn where the rotors' sound really comes from: record the vehicle "
        "held still at measured distances from a flat wall (best two, one near and one far)")
    g.add_argument("--wall-recording", action="append", type=_parse_recording, default=[],
                   metavar="DUTY=WAV", help="a recording at a measured wall distance; repeat")
    g.add_argument("--wall-distance-m", action="append", type=float, default=[], metavar="D",
                   help="the microphone-to-wall distance of each --wall-recording, m, in order")
    g.add_argument("--table", metavar="TABLE", default=None,
                   help="learn the wall geometry into this existing table (written to --out) "
                        "instead of building one from --recording or --live")
    g.add_argument("--temperature-c", type=float, default=20.0,
                   help="air temperature of the wall recordings, °C (default 20)")
    g.add_argument("--source-axial-m", type=float, default=0.15,
                   help="with one wall recording: the source's distance behind the "
                        "microphone, kept as given (default 0.15)")

    p = sub.add_parser("estimate", help="estimate the wall distance in a WAV recording")
    p.add_argument("wav", metavar="WAV")
    p.add_argument("--calibration", required=True, metavar="TABLE")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--duty", type=float, help="constant throttle in [0, 1]")
    g.add_argument("--duty-log", metavar="CSV", help="throttle over time: rows t_s,duty")
    p.add_argument("--method", choices=("default", "paper"), default="default")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--height-m", type=float, metavar="H",
                   help="the microphone's height above the floor, m (the floor is then told "
                        "from a wall and reported as floor_m)")
    g.add_argument("--height-log", metavar="CSV",
                   help="the microphone's height above the floor over time: rows t_s,height_m")
    p.add_argument("--height-std-m", type=float, default=None, metavar="M",
                   help="1-sigma uncertainty of the height, m (default estimator.floor_height_std_m)")
    p.add_argument("--plot", metavar="PNG", default=None,
                   help="also write a plot of the run (needs matplotlib)")
    p.add_argument("--channel", type=int, default=None, help="channel of multichannel WAVs (from 0)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML configuration whose [estimation] settings to use (the options "
                        "below go over them): the one companion run uses")
    _given_estimator_args(p)

    p = sub.add_parser("run", help="the companion process: audio -> DISTANCE_SENSOR over MAVLink")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML configuration (default params/companion.toml if present)")
    p.add_argument("--link", metavar="URL", help="pymavlink connection string, e.g. udpin:0.0.0.0:14550")
    p.add_argument("--baud", type=int, help="serial links: baud rate")
    p.add_argument("--calibration", metavar="TABLE", help="free-field table (.npz)")
    p.add_argument("--audio", metavar="SOURCE", help="mic, mic:DEVICE, wav:PATH or stdin")
    p.add_argument("--sample-rate", type=int, metavar="HZ", help="audio sample rate (default 44100)")
    p.add_argument("--system-id", type=int,
                   help="the vehicle's MAVLink system id: spoken from start-up, and only "
                        "that autopilot is followed (default: 1 until an autopilot is heard, "
                        "then the autopilot's)")
    p.add_argument("--orientation", type=int, help="DISTANCE_SENSOR orientation (0 forward, 25 down)")
    p.add_argument("--method", choices=("default", "paper"))
    p.add_argument("--log-file", metavar="FILE", help="also log to this rotating file")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="record the session (audio, throttle, estimates, messages) into DIR, "
                        "new or empty, for `companion replay DIR`")
    p.add_argument("--wall-hold", type=float, metavar="D_M", default=None,
                   help="engage wall-hold at D_M metres once the vehicle is armed in "
                        "GUIDED / OFFBOARD (also: [wallhold] engage, MAV_CMD_USER_1)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="simulation only: the clock runs X times faster (to match "
                        "`python -m sim --speed X`)")

    p = sub.add_parser("sim", help="closed-loop simulation: simulated ArduCopter + companion "
                                   "over UDP, wall-hold scenario, CSV, plot and metrics")
    if argv is None or "sim" in argv:
        # sim's options come from sim.session, whose imports cost about 0.1 s of
        # start-up: only when the command line may be `companion sim`.
        from sim.session import add_arguments as _sim_arguments
        _sim_arguments(p)

    sub.add_parser("sim-autopilot", help="the simulated autopilot (python -m sim --help)",
                   add_help=False)

    p = sub.add_parser("replay", help="re-run the estimator on a session recorded by "
                                      "`companion run --record DIR`",
                       description="Re-run the estimator on a recorded session, block by block "
                                   "with the recorded throttle and temperature, as fast as the "
                                   "CPU allows. The method and the estimator options default to "
                                   "the recorded ones (the defaults shown are `estimate`'s); "
                                   "--temperature-c replaces the recorded temperature.")
    p.add_argument("session", metavar="DIR", help="the session directory")
    p.add_argument("--method", choices=("default", "paper"), default=None,
                   help="estimation method (default: the recorded one)")
    p.add_argument("--table", metavar="PATH", default=None,
                   help="free-field table (default: the copy in DIR)")
    p.add_argument("--csv", metavar="OUT", default=None,
                   help="write one row per update: t_s, frame, distance_m, quality, duty, "
                        "recorded_distance_m")
    p.add_argument("--plot", metavar="PNG", default=None,
                   help="plot the replayed and the recorded estimates, quality and throttle "
                        "(needs matplotlib)")
    _given_estimator_args(p)                 # None: as recorded

    p = sub.add_parser("demo", help="offline demo: simulate, calibrate, estimate, print")
    p.add_argument("--distance-m", type=float, default=0.37, help="simulated wall distance")
    p.add_argument("--duty", type=float, default=0.475, help="throttle (between table rows)")
    p.add_argument("--seconds", type=float, default=4.0, help="length of the test recording")
    p.add_argument("--out-dir", default=None, help="keep the WAVs and the table here")
    p.add_argument("--seed", type=int, default=7)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["sim-autopilot"]:
        from sim.autopilot import main as sim_main   # its own options, its own parser
        return sim_main(argv[1:], prog="companion sim-autopilot")
    parser = build_parser(argv)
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
            from sim.demo import run_demo
            return run_demo(args)
        if args.command == "run":
            from companion.process.run import cmd_run
            return cmd_run(args)
        if args.command == "replay":
            from companion.process.replay import cmd_replay
            return cmd_replay(args)
        if args.command == "sim":
            from sim.session import cmd_sim
            return cmd_sim(args)
    except UserError as exc:
        if args.debug:
            raise
        print(f"companion: error: {_one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except CompanionError as exc:
        if args.debug:
            raise
        print(f"companion: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (``| head``): stop quietly, and keep the interpreter's
        # final flush of stdout from failing again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:  # a bug: still one line, the traceback with --debug
        if args.debug:
            raise
        print(f"companion: error: internal error, {type(exc).__name__}: {_one_line(exc)} "
              "(run with --debug for the traceback)", file=sys.stderr)
        return 1
    return 0


def _height_arg(args) -> float | None:
    """``--height-m`` (calibrate and estimate), checked."""
    if args.height_m is not None and not 0.0 < args.height_m <= 100.0:
        raise UserError(f"--height-m {args.height_m:g} is outside (0, 100] m")
    return args.height_m


def cmd_calibrate(args) -> int:
    from companion.estimation.calibrate import build_table
    from companion.errors import CalibrationError
    from companion.estimation.table import FreeFieldTable
    from companion.process.wavio import read_wav

    out = Path(args.out)
    if sum((args.live, bool(args.recording), args.table is not None)) != 1:
        raise UserError("give one of --recording DUTY=WAV (repeat), --live, or --table TABLE "
                        "(with --wall-recording)")
    if len(args.wall_recording) != len(args.wall_distance_m):
        raise UserError(f"{len(args.wall_recording)} --wall-recording but "
                        f"{len(args.wall_distance_m)} --wall-distance-m: give one distance "
                        "per wall recording")
    if args.table is not None and not args.wall_recording:
        raise UserError("--table needs --wall-recording DUTY=WAV and --wall-distance-m D")
    if out.is_dir():
        raise UserError(f"{out}: is a directory; give a file name for the table")
    if not out.parent.is_dir():
        raise UserError(f"{out.parent}: no such directory for the table")
    if args.live:
        return _calibrate_live(args, out)
    if args.table is not None:
        table = FreeFieldTable.load(args.table)
    else:
        recordings, rate = {}, None
        for duty, path in args.recording:
            if duty in recordings:
                raise CalibrationError(f"two recordings for throttle {duty:g}")
            x, fs = read_wav(path, args.channel)
            if rate is not None and fs != rate:
                raise CalibrationError(f"{path} is at {fs} Hz but the other recordings are at "
                                       f"{rate} Hz")
            rate = fs
            recordings[duty] = x
            _warn_calibration_audio(path, x, fs)
            log.info("read %s: %.1f s at %d Hz for throttle %g", path, x.size / fs, fs, duty)
        table = build_table(recordings, rate, nfft=args.nfft, false_alarm=args.false_alarm,
                            config=_calibration_config(args),
                            sources=[p for _, p in args.recording],
                            calibration_height_m=_height_arg(args))
    table = _learn_wall_geometry(args, table)
    table.save(out)
    thr = ", ".join(f"{w:g} s: {t:.1f}" for w, t in zip(table.cfar_window_s, table.cfar_z_threshold))
    print(f"wrote {out}: {table.n_rows} row(s), throttle {table.duties[0]:g}-{table.duties[-1]:g}, "
          f"{table.sample_rate_hz:g} Hz, nfft {table.nfft}; detection thresholds z ({thr})",
          file=sys.stderr)
    return 0


def _learn_wall_geometry(args, table):
    """``--wall-recording`` / ``--wall-distance-m`` learned into ``table`` (or it as is)."""
    if not args.wall_recording:
        return table
    from companion.estimation.calibrate import learn_wall_geometry
    from companion.estimation.estimator import EstimatorConfig
    from companion.process.wavio import read_wav

    walls = []
    for (duty, path), distance_m in zip(args.wall_recording, args.wall_distance_m):
        x, fs = read_wav(path, args.channel)
        table.check_audio(fs)
        walls.append((distance_m, duty, x, path))
    config = EstimatorConfig(temperature_c=args.temperature_c, source_axial_m=args.source_axial_m)
    table = learn_wall_geometry(table, walls, config=config)
    geo = table.meta["wall_geometry"]
    found = "; ".join(f"{w['distance_m']:g} m: found at {w['found_m']:.3f} m before, "
                      f"{w['residual_mm']:+.1f} mm after" for w in geo["walls"])
    print(f"wall geometry: the rotors' sound comes from {geo['source_axial_m']:.3f} m behind and "
          f"{geo['source_lateral_m']:.3f} m beside the microphone ({found})", file=sys.stderr)
    return table


def _calibrate_live(args, out) -> int:
    import signal
    import threading

    from companion.process.audio import open_audio
    from companion.estimation.calibrate import build_table
    from companion.process.live import CalibrationInterrupted, parse_duties, record_free_field
    from mavlink_bridge.link import open_link

    if not args.link:
        raise UserError("--live needs --link URL")
    duties = parse_duties(args.duties)
    if not 1.0 <= args.seconds <= 590.0:
        raise UserError(f"--seconds {args.seconds}: expected 1-590 (a motor test lasts at "
                        "most 600 s)")
    # SIGTERM and SIGHUP (a closed terminal) must stop the motors like Ctrl-C does: as
    # KeyboardInterrupt they unwind through the motor-stop in record_free_field. SIGINT
    # too, explicitly: a process started in the background by a shell inherits SIGINT
    # ignored, and a `kill -INT` must still stop the motors (as `companion run` stops).
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, signal.default_int_handler)
    try:
        with open_link(args.link, source_system=1, source_component=191) as link, \
                open_audio(args.audio, sample_rate_hz=args.sample_rate,
                           channel=args.channel) as audio:
            recordings = record_free_field(link, audio, duties, args.seconds)
            rate = audio.sample_rate_hz
        table = build_table(recordings, rate, nfft=args.nfft, false_alarm=args.false_alarm,
                            config=_calibration_config(args),
                            sources=[f"live {args.link}"],
                            calibration_height_m=_height_arg(args))
        table = _learn_wall_geometry(args, table)
        table.save(out)
    except KeyboardInterrupt:
        raise CalibrationInterrupted("interrupted: the motors were told to stop; no table "
                                     f"written ({out} is unchanged)") from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"wrote {out}: {table.n_rows} row(s), throttle {table.duties[0]:g}-{table.duties[-1]:g}",
          file=sys.stderr)
    return 0


def _warn_calibration_audio(path, x, fs) -> None:
    """Clipping or dropouts in a free-field recording end up in the table."""
    import numpy as np

    from companion.estimation.estimator import CLIP_LEVEL, digital_silence_mask

    finite = np.isfinite(x)
    clipped = np.count_nonzero(np.abs(x[finite]) >= CLIP_LEVEL)
    if clipped > 1e-3 * x.size:
        log.warning("%s: %.1f %% of the samples are at full scale (clipped); record the "
                    "free-field table at a lower gain", path, 100.0 * clipped / x.size)
    silent = np.count_nonzero(digital_silence_mask(x))
    if silent:
        log.warning("%s: %.2f s of digital silence (constant samples); the table averages "
                    "it in", path, silent / fs)


def _reason_key(reason: str | None) -> str | None:
    """A reason without its numbers, so that "throttle 0.61 outside ..." and
    "throttle 0.62 outside ..." are one problem, logged once."""
    return None if reason is None else re.sub(r"[-+]?\d+(\.\d*)?", "#", reason)


class _ReasonLog:
    """Logs why estimates are null: a warning when a problem of the input starts (once
    until analysis resumes, however often the window refills in between), info for a
    plain "no wall detected" and when distances start."""

    def __init__(self):
        self._problem = None       # the problem warned about, until analysis resumes
        self._analysis = None      # "distance" or a normal reason, while analysing

    def __call__(self, t_s: float, distance_m, reason: str | None) -> None:
        if reason in _QUIET_REASONS:
            return
        if reason is None or reason in _NORMAL_REASONS:
            what = reason or "distance"
            if what != self._analysis:
                if reason is None:
                    log.info("from t = %.3f s: wall at %.3f m", t_s, distance_m)
                else:
                    log.info("from t = %.3f s: no distance (%s)", t_s, reason)
            self._analysis, self._problem = what, None
            return
        key = _reason_key(reason)
        if key != self._problem:
            log.warning("from t = %.3f s: no distance (%s)", t_s, reason)
        self._analysis, self._problem = None, key


def _height_at(t_s: float, log_t_s, log_height_m) -> tuple[float | None, float | None]:
    """``(height_m, rate_m_s)`` at ``t_s`` from a height log: linear between its rows
    (a height changes smoothly), held after the last, unknown before the first."""
    import numpy as np

    if t_s < log_t_s[0]:
        return None, None
    k = int(np.searchsorted(log_t_s, t_s, side="right")) - 1
    rate = 0.0 if k >= log_t_s.size - 1 else float(
        (log_height_m[k + 1] - log_height_m[k]) / (log_t_s[k + 1] - log_t_s[k]))
    return float(np.interp(t_s, log_t_s, log_height_m)), rate


def cmd_estimate(args) -> int:
    import numpy as np

    from companion.estimation.estimator import make_estimator
    from companion.estimation.table import FreeFieldTable
    from companion.process.wavio import duty_at, read_duty_log, read_height_log, read_wav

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
    _height_arg(args)
    if args.height_std_m is not None and not 0.0 < args.height_std_m <= 10.0:
        raise UserError(f"--height-std-m {args.height_std_m:g} is outside (0, 10] m")
    heights = read_height_log(args.height_log) if args.height_log else None
    if args.plot:
        from companion.process.plots import require_matplotlib
        require_matplotlib()   # before the work, not after it
    est = make_estimator(args.method, table, config)
    need = max(est.nfft, int(round(config.window_s * fs)))
    if x.size < need:
        raise UserError(f"{args.wav}: {x.size / fs:.3f} s of audio is shorter than one "
                        f"{config.window_s:g} s window")
    out = sys.stdout
    reasons = _ReasonLog()
    n_updates = n_distances = 0
    estimates = []
    for start in range(0, x.size, BLOCK_SAMPLES):
        block = x[start:start + BLOCK_SAMPLES]
        if log_t is None:
            duty = args.duty
        else:
            duty = duty_at((start + np.arange(block.size)) / fs, log_t, log_d)
        lines = []
        set_height = getattr(est, "set_height", None)
        if set_height is not None and args.height_m is not None:
            set_height(args.height_m, args.height_std_m, 0.0)
        elif set_height is not None and heights is not None:
            h, rate = _height_at((start + block.size / 2) / fs, *heights)
            set_height(h, args.height_std_m, rate)
        batch = est.process(block, duty)
        for e in batch:
            reasons(e.t_s, e.distance_m, e.reason)
            n_updates += 1
            n_distances += e.distance_m is not None
            lines.append(json.dumps(e.as_json_dict()) + "\n")
        out.write("".join(lines))
        if args.plot:
            estimates.extend(batch)
    out.flush()
    if args.plot:
        from companion.process.plots import last_analysis, plot_estimates
        plot_estimates(args.plot, estimates, spectra=last_analysis(est),
                       title=f"{Path(args.wav).name}: {args.method} method")
        log.info("wrote %s", args.plot)
    log.info("%d updates, %d with a distance", n_updates, n_distances)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
