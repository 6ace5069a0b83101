"""Offline replay of a recorded flight session: ``companion replay DIR``.

A session directory (``companion run --record DIR``, layout in
:mod:`companion.process.record`) holds the exact samples the estimator saw, block by block,
with the throttle and the air temperature each block was estimated with. A replay
feeds a fresh estimator the very same blocks -- the same boundaries, the same
throttle, the same temperature changes at the same blocks, a new estimator where the
run started one afresh -- so with the recorded method, settings and table it
reproduces the recorded estimates exactly. With ``--method``, the estimator options
or ``--table`` it shows what another method or other settings would have made of the
same flight. It runs as fast as the CPU allows (the summary says how much faster than
real time).

A session killed mid-run is replayed up to the end of its ``audio.wav`` (the last
header update): block rows after it are left out, with a warning.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from companion.errors import InputFileError, UserError
from companion.process.record import (AUDIO_FILE, BLOCK_COLUMNS, BLOCKS_FILE, ESTIMATE_COLUMNS,
                                      ESTIMATES_FILE, FORMAT, FORMAT_VERSION, SESSION_FILE,
                                      TABLE_FILE)

log = logging.getLogger(__name__)

#: Columns of ``--csv``.
CSV_COLUMNS = ("t_s", "frame", "distance_m", "quality", "duty", "recorded_distance_m")


@dataclass(frozen=True)
class Blocks:
    """``blocks.csv`` as arrays, shape (n,) each."""

    t_s: np.ndarray            # float64, s
    first_frame: np.ndarray    # int64
    n_frames: np.ndarray       # int64
    duty: np.ndarray           # float64, NaN: unknown
    temperature_c: np.ndarray  # float64, °C
    new_estimator: np.ndarray  # bool
    rate_hint_m_s: np.ndarray  # float64, NaN: none (absent in older sessions)
    #: shape (n, 3): height above the floor, its spread, its rate (NaN: none)
    height: np.ndarray | None = None

    def __len__(self) -> int:
        return self.t_s.size

    def head(self, n: int) -> "Blocks":
        return Blocks(*(None if getattr(self, f.name) is None else getattr(self, f.name)[:n]
                        for f in fields(self)))


@dataclass(frozen=True)
class RecordedEstimate:
    """One row of ``estimates.csv``."""

    t_s: float
    frame: int
    distance_m: float | None
    quality: int


@dataclass(frozen=True)
class Session:
    """A recorded session, read and checked (:func:`load_session`)."""

    directory: Path
    info: dict                          # session.json
    sample_rate_hz: int
    audio: np.ndarray                   # (n_frames,) float32, full scale 1
    blocks: Blocks
    estimates: list                     # of RecordedEstimate, by frame
    method: str
    settings: object                    # EstimatorConfig, as recorded

    @property
    def duration_s(self) -> float:
        return self.audio.size / self.sample_rate_hz


@dataclass(frozen=True)
class ReplayedEstimate:
    """One update of a replay: the estimate, the block it completed in."""

    t_s: float             # the block's recorded t_s
    frame: int             # the newest sample used, in audio.wav
    duty: float            # the block's throttle (NaN: unknown)
    estimate: object       # companion.estimation.estimator.Estimate


@dataclass(frozen=True)
class ReplayResult:
    updates: list          # of ReplayedEstimate
    audio_s: float         # audio replayed, s
    elapsed_s: float       # wall time of the estimator loop, s

    @property
    def speed_factor(self) -> float:
        """Audio seconds replayed per second of wall time."""
        return self.audio_s / self.elapsed_s if self.elapsed_s > 0 else math.inf


# ----------------------------------------------------------------------- reading


def load_session(directory) -> Session:
    """Read and check a session directory.

    Raises
    ------
    InputFileError
        One line naming the file: a missing directory or ``session.json``, a
        corrupt or missing ``audio.wav`` or ``blocks.csv``, inconsistent files.
    """
    from companion.process.wavio import read_wav

    d = Path(directory)
    if not d.exists():
        raise InputFileError(f"{d}: no such session directory")
    if not d.is_dir():
        raise InputFileError(f"{d}: not a directory (give the session directory that "
                             "`companion run --record DIR` made)")
    info = _read_session_json(d / SESSION_FILE)
    rate = info["sample_rate_hz"]
    audio, fs = read_wav(d / AUDIO_FILE)
    if fs != rate:
        raise InputFileError(f"{d / AUDIO_FILE}: is at {fs} Hz but {SESSION_FILE} says "
                             f"{rate} Hz")
    blocks = _read_blocks(d / BLOCKS_FILE)
    end = blocks.first_frame + blocks.n_frames
    whole = int(np.searchsorted(end, audio.size, side="right"))
    if whole < len(blocks):
        log.warning("%s ends at %.3f s (frame %d): the session was cut short; %d of %d "
                    "block(s) after it left out", d / AUDIO_FILE, audio.size / rate, audio.size,
                    len(blocks) - whole, len(blocks))
        blocks = blocks.head(whole)
    if not len(blocks):
        raise InputFileError(f"{d / BLOCKS_FILE}: no audio block within {d / AUDIO_FILE}")
    estimates = _read_estimates(d / ESTIMATES_FILE)
    method, settings = _recorded_estimator(d / SESSION_FILE, info)
    n_used = int(blocks.first_frame[-1] + blocks.n_frames[-1])
    return Session(d, info, rate, audio[:n_used], blocks, estimates, method, settings)


def _read_session_json(path: Path) -> dict:
    if not path.exists():
        raise InputFileError(f"{path}: no such file (not a session directory: "
                             "`companion run --record DIR` makes one)")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputFileError(f"{path}: not a readable session file ({_one_line(exc)})") from exc
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise InputFileError(f"{path}: not a session file (no \"format\": \"{FORMAT}\")")
    if info.get("format_version") != FORMAT_VERSION:
        raise InputFileError(f"{path}: session format version {info.get('format_version')!r} "
                             f"is not supported (this version reads {FORMAT_VERSION})")
    rate = info.get("sample_rate_hz")
    if not isinstance(rate, int) or isinstance(rate, bool) or rate <= 0:
        raise InputFileError(f"{path}: sample_rate_hz {rate!r} is not a positive whole number")
    if not isinstance(info.get("estimator"), dict):
        raise InputFileError(f"{path}: no \"estimator\" (method and settings)")
    return info


def _recorded_estimator(path: Path, info: dict):
    from companion.estimation.estimator import METHODS, EstimatorConfig
    from companion.estimation.tracker import TrackerConfig

    est = info["estimator"]
    method = est.get("method")
    if method not in METHODS:
        raise InputFileError(f"{path}: estimator method {method!r} is not one of "
                             f"{', '.join(METHODS)}")
    values = dict(est.get("settings") or {})
    try:
        tracker = TrackerConfig(**values.pop("tracker", {}))
        known = {f.name for f in fields(EstimatorConfig)}
        unknown = sorted(set(values) - known)
        if unknown:
            # A session of a newer version: its extra settings cannot be honoured.
            log.warning("%s: estimator setting(s) %s unknown to this version; ignored",
                        path, ", ".join(unknown))
        settings = EstimatorConfig(**{k: v for k, v in values.items() if k in known},
                                   tracker=tracker)
    except (TypeError, ValueError, UserError) as exc:
        raise InputFileError(f"{path}: bad estimator settings ({_one_line(exc)})") from exc
    return method, settings


def _csv_rows(path: Path, columns: tuple[str, ...]):
    """(line number, row) of a CSV with ``columns`` as its header. A last line without
    its newline is a row the writer did not finish (a killed run): left out."""
    if not path.exists():
        raise InputFileError(f"{path}: no such file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: unreadable ({_one_line(exc)})") from exc
    lines = text.split("\n")
    if lines and lines[-1] != "":
        log.warning("%s: the last line is incomplete (a run cut short); left out", path)
    lines = lines[:-1]
    rows = csv.reader(lines)
    header = next(rows, None)
    if header is None or tuple(header[:len(columns)]) != columns:
        raise InputFileError(f"{path}: not a session file (expected the header "
                             f"{','.join(columns)})")
    for lineno, row in enumerate(rows, start=2):
        if len(row) < len(columns):
            raise InputFileError(f"{path}:{lineno}: expected {len(columns)} fields, got "
                                 f"{len(row)}")
        yield lineno, row


def _read_blocks(path: Path) -> Blocks:
    cols = {c: [] for c in BLOCK_COLUMNS}
    hints, heights = [], []
    for lineno, row in _csv_rows(path, BLOCK_COLUMNS):
        try:
            t = float(row[0])
            first, n = int(row[1]), int(row[2])
            duty = float(row[3]) if row[3] else math.nan
            temp = float(row[4])
            new = bool(int(row[5]))
            hint = float(row[6]) if len(row) > 6 and row[6] else math.nan
            height = tuple(float(v) if v else math.nan for v in (row[7:10] + ["", "", ""])[:3])
        except ValueError:
            raise InputFileError(f"{path}:{lineno}: not numbers: {','.join(row)!r}") from None
        expected = cols["first_frame"][-1] + cols["n_frames"][-1] if cols["t_s"] else 0
        if first != expected or n <= 0:
            raise InputFileError(f"{path}:{lineno}: block at frame {first} of {n} frame(s); "
                                 f"expected one at frame {expected} (the blocks must follow "
                                 "each other)")
        if not (math.isfinite(t) and math.isfinite(temp)) or not (
                math.isnan(duty) or 0.0 <= duty <= 1.0):
            raise InputFileError(f"{path}:{lineno}: values out of range: {','.join(row)!r}")
        for c, v in zip(BLOCK_COLUMNS, (t, first, n, duty, temp, new)):
            cols[c].append(v)
        hints.append(hint)
        heights.append(height)
    if not cols["t_s"]:
        raise InputFileError(f"{path}: no audio blocks")
    return Blocks(np.array(cols["t_s"], float), np.array(cols["first_frame"], np.int64),
                  np.array(cols["n_frames"], np.int64), np.array(cols["duty"], float),
                  np.array(cols["temperature_c"], float), np.array(cols["new_estimator"], bool),
                  np.array(hints, float), np.array(heights, float).reshape(-1, 3))


def _read_estimates(path: Path) -> list:
    if not path.exists():
        log.warning("%s: no such file; nothing to compare the replay with", path)
        return []
    out = []
    for lineno, row in _csv_rows(path, ESTIMATE_COLUMNS):
        try:
            out.append(RecordedEstimate(float(row[0]), int(row[1]),
                                        float(row[2]) if row[2] else None, int(row[3])))
        except ValueError:
            raise InputFileError(f"{path}:{lineno}: not numbers: {','.join(row)!r}") from None
    return out


# ----------------------------------------------------------------------- replay


def replay(session: Session, table, method: str, settings, *,
           temperature_c: float | None = None) -> ReplayResult:
    """Run the estimator over the session's blocks.

    Parameters
    ----------
    session : Session
    table : FreeFieldTable
        At the session's sample rate.
    method : {"default", "paper"}
    settings : EstimatorConfig
        Its ``temperature_c`` is the one the estimator starts with.
    temperature_c : float, optional
        A fixed air temperature, °C, instead of the recorded one of each block.

    Returns
    -------
    ReplayResult
        One :class:`ReplayedEstimate` per update, in order.
    """
    from companion.estimation.estimator import make_estimator

    table.check_audio(session.sample_rate_hz)
    b = session.blocks
    fs = session.sample_rate_hz
    x = session.audio
    temps = b.temperature_c if temperature_c is None else np.full(len(b), float(temperature_c))
    if temperature_c is not None:
        settings = replace(settings, temperature_c=float(temperature_c))
    current_c = settings.temperature_c
    est, origin = None, 0
    updates = []
    t0 = time.perf_counter()
    for i in range(len(b)):
        first, n = int(b.first_frame[i]), int(b.n_frames[i])
        if est is None or b.new_estimator[i]:
            # As the companion does: a new estimator at the temperature in effect.
            est = make_estimator(method, table, replace(settings, temperature_c=current_c))
            origin = first
        temp = float(temps[i])
        if temp != current_c:
            est.set_temperature_c(temp)
            current_c = temp
        duty = float(b.duty[i])
        t_s = float(b.t_s[i])
        set_hint = getattr(est, "set_rate_hint", None)
        if set_hint is not None:
            hint = float(b.rate_hint_m_s[i])
            set_hint(None if math.isnan(hint) else hint)
        set_height = getattr(est, "set_height", None)
        if set_height is not None and b.height is not None:
            h, sd, rate = (float(v) for v in b.height[i])
            set_height(None if math.isnan(h) else h, sd, rate)
        for e in est.process(x[first:first + n], duty):
            updates.append(ReplayedEstimate(t_s, origin + int(round(e.t_s * fs)), duty, e))
    elapsed = time.perf_counter() - t0
    return ReplayResult(updates, x.size / fs, elapsed)


# ----------------------------------------------------------------------- outputs


def compare(result: ReplayResult, recorded: list) -> dict:
    """Replayed against recorded estimates, matched by frame.

    Returns
    -------
    dict
        ``matched`` (updates at a recorded frame), ``identical`` (same distance and
        quality), ``both`` (both with a distance), ``median_abs_diff_m`` (over
        ``both``; None if there are none).
    """
    by_frame = {r.frame: r for r in recorded}
    matched = identical = 0
    diffs = []
    for u in result.updates:
        r = by_frame.get(u.frame)
        if r is None:
            continue
        matched += 1
        d = u.estimate.distance_m
        identical += (d == r.distance_m and u.estimate.quality == r.quality)
        if d is not None and r.distance_m is not None:
            diffs.append(abs(d - r.distance_m))
    return {"matched": matched, "identical": identical, "both": len(diffs),
            "median_abs_diff_m": float(np.median(diffs)) if diffs else None}


def write_csv(path, result: ReplayResult, recorded: list) -> None:
    """One row per update (:data:`CSV_COLUMNS`); empty fields for no distance."""
    by_frame = {r.frame: r.distance_m for r in recorded}
    path = Path(path)
    try:
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(CSV_COLUMNS)
            for u in result.updates:
                w.writerow((u.t_s, u.frame, u.estimate.distance_m, u.estimate.quality,
                            "" if math.isnan(u.duty) else u.duty, by_frame.get(u.frame)))
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({_one_line(exc)})") from exc


def plot_replay(path, session: Session, result: ReplayResult, *, title: str = "") -> None:
    """PNG: replayed distance with the recorded one overlaid, quality, throttle."""
    from companion.process.plots import require_matplotlib

    require_matplotlib()
    import matplotlib.pyplot as plt

    t = np.array([u.t_s for u in result.updates])
    d = np.array([np.nan if u.estimate.distance_m is None else u.estimate.distance_m
                  for u in result.updates])
    q = np.array([u.estimate.quality for u in result.updates])
    rec = session.estimates
    rt = np.array([r.t_s for r in rec])
    rd = np.array([np.nan if r.distance_m is None else r.distance_m for r in rec])
    rq = np.array([r.quality for r in rec])
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True, constrained_layout=True)
    ax = axes[0]
    if rt.size:
        ax.plot(rt, rd, "-", color="tab:orange", lw=2.5, alpha=0.5, label="recorded")
    ok = np.isfinite(d)
    ax.plot(t[ok], d[ok], ".", color="tab:blue", ms=3, label="replayed")
    if (~ok).any():
        ax.plot(t[~ok], np.full((~ok).sum(), 0.03), "|", color="tab:red", ms=6,
                transform=ax.get_xaxis_transform(), label="replayed: no distance")
    ax.set_ylabel("distance, m")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or f"{ok.sum()} of {t.size} updates with a distance")
    ax = axes[1]
    if rt.size:
        ax.plot(rt, rq, color="tab:orange", lw=2.5, alpha=0.5, label="recorded")
    ax.plot(t, q, color="tab:blue", lw=0.8, label="replayed")
    ax.set_ylim(-3, 103)
    ax.set_ylabel("quality")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    b = session.blocks
    ax.step(b.t_s, b.duty, where="post", lw=0.8, color="tab:green")
    ax.set_ylabel("throttle")
    ax.set_xlabel("time since the session started, s")
    path = Path(path)
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({_one_line(exc)})") from exc
    finally:
        plt.close(fig)


# ----------------------------------------------------------------------- command


def cmd_replay(args) -> int:
    """``companion replay DIR``: see the module docstring. Prints a summary, one item
    per line, on stdout."""
    from companion.estimation.table import FreeFieldTable

    if args.plot:
        from companion.process.plots import require_matplotlib
        require_matplotlib()            # before the work, not after it
    session = load_session(args.session)
    method = args.method or session.method
    overrides = {k: getattr(args, k) for k in getattr(args, "estimator_options", ())
                 if getattr(args, k, None) is not None}
    fixed_temperature = overrides.pop("temperature_c", None)
    settings = replace(session.settings, **overrides)
    table_path = Path(args.table) if args.table else session.directory / TABLE_FILE
    if not args.table and not table_path.exists():
        source = session.info.get("table", {}).get("source_path")
        raise InputFileError(f"{table_path}: no such file; give --table PATH (the session "
                             f"was recorded with {source})")
    table = FreeFieldTable.load(table_path)
    table.check_audio(session.sample_rate_hz)
    result = replay(session, table, method, settings, temperature_c=fixed_temperature)
    cmp = compare(result, session.estimates)
    if args.csv:
        write_csv(args.csv, result, session.estimates)
    if args.plot:
        plot_replay(args.plot, session, result,
                    title=f"{session.directory.name}: {method} method replayed")
    n = len(result.updates)
    n_dist = sum(u.estimate.distance_m is not None for u in result.updates)
    n_rec = len(session.estimates)
    n_rec_dist = sum(r.distance_m is not None for r in session.estimates)
    same = (method == session.method and not overrides and fixed_temperature is None
            and not args.table)
    lines = [
        f"session: {session.directory} (started {session.info.get('start_utc', '?')}, "
        f"{session.duration_s:.1f} s of audio at {session.sample_rate_hz} Hz, "
        f"{len(session.blocks)} blocks)",
        f"replayed: {method} method{' as recorded' if same else ''}, table {table_path}",
        f"updates: {n} (recorded: {n_rec})",
        f"with a distance: {_pct(n_dist, n)} (recorded: {_pct(n_rec_dist, n_rec)})",
        "median |replayed - recorded|: " + (
            f"{cmp['median_abs_diff_m'] * 1000:.3f} mm over {cmp['both']} updates with both"
            if cmp["median_abs_diff_m"] is not None else "n/a (no update with both)"),
        f"identical to the recording: {cmp['identical']} of {cmp['matched']} matched updates",
        f"speed: {result.speed_factor:.0f}x real time ({result.audio_s:.1f} s of audio in "
        f"{result.elapsed_s:.2f} s)",
    ]
    if args.csv:
        lines.append(f"wrote {args.csv}")
    if args.plot:
        lines.append(f"wrote {args.plot}")
    sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()
    return 0


def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:.1f} %" if n else "n/a"


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
