"""Soak: an hour of simulated flight through the real processes, faster than real time.

Run from a checkout after ``pip install .``::

    python benchmarks/bench_soak.py              # 1 h simulated at 10x: ~6 min
    python benchmarks/bench_soak.py --quick      # 10 min simulated at 10x: ~1 min

The simulated ArduCopter (``python -m sim --speed X --arm --wall-m 0.4``) writes its
microphone to its stdout, piped into ``companion run --audio stdin --time-scale X``
(the companion's clock runs X times faster, to match); MAVLink 2 goes over UDP on
127.0.0.1. The run ends when the simulator reaches ``--duration``: it closes the audio
pipe and the companion stops at the end of its stdin. Measured:

* **memory**: the companion's resident set (``VmRSS`` of ``/proc/PID/status``) every
  few seconds: first (after start-up), last and peak;
* **missed updates**: the estimator makes one update per hop (``nfft / 2`` samples)
  once it has ``nfft``; the updates expected from the audio the simulator wrote
  against the count in the companion's final log line (``N updates: ...``);
* **unhandled exceptions**: ``Traceback`` / ``internal error`` in the companion's stderr;
* **whether the simulator's audio fell behind its clock**: a stdin pipe has
  back-pressure instead of overflows (a companion too slow to read holds the writer up,
  nothing is lost, so "missed updates" says nothing about keeping up in real time and
  there is no overflow to count); the simulator's rendering takes about a core at 10x,
  so on a busy machine it falls behind by itself too. Keeping up in real time is
  measured by ``bench_companion.py``'s long run, through a source that drops what is
  read late;
* the companion's other warnings while it flew (from its first reading to 2 s before
  the end of the audio; its ``--log-file`` has the timestamps): audio stalls, stale
  throttle, autopilot lost. At 10x they are 10 times as sensitive as in real time (a
  stall is 1 s on the companion's clock, 0.1 s of real time), so a busy machine shows
  up in them; the start (the simulator's first audio comes after the companion is up)
  and the end (the simulator stops before its audio is drained) are counted apart;
* the readings the simulated autopilot received, and its ``DISTANCE_SENSOR`` staleness
  episodes (500 ms of simulated time: 50 ms of real time at 10x), and the CPU of both
  processes.

The sample rate is 22.05 kHz with a 22.05 kHz table by default: at 44.1 kHz the
simulator's audio rendering alone takes about a core at 8-10x on this 2-core machine,
and the companion another ~100 % at 10x. ``run_soak`` is also what the short soak test
in ``tests/test_faults.py`` runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import procstat  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
WALL_M = 0.40
TABLE_DUTIES = (0.40, 0.45, 0.50, 0.55, 0.60)
#: Warnings of the companion counted while it flies (``mid_run``).
WATCHED_WARNINGS = ("audio overflow", "audio stalled", "audio lost", "throttle unknown or stale",
                    "autopilot lost")
#: The end of the run: this long before the companion's "end of the audio", s (real).
END_MARGIN_S = 2.0
_LOG_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) (\w+) \S+: (.*)$")


@dataclass
class SoakResult:
    """Figures of one soak run (times in real seconds unless named ``sim``)."""

    sim_s: float
    speed: float
    sample_rate_hz: int
    wall_s: float = 0.0
    audio_samples: int = 0
    expected_updates: int = 0
    updates: int | None = None
    readings_sent: int | None = None
    readings_received: int = 0
    staleness_episodes: int = 0
    rss_mb: list = field(default_factory=list)          # (t_s since start, MB)
    companion_cpu_s: float = 0.0
    sim_cpu_s: float = 0.0
    tracebacks: int = 0
    audio_overflows: int = 0
    #: Watched warnings from the first reading to END_MARGIN_S before the end: {text: n}.
    mid_run: dict = field(default_factory=dict)
    #: Warnings before the first reading and in the last END_MARGIN_S.
    start_end: list = field(default_factory=list)
    sim_audio_behind: bool = False
    companion_exit: int | None = None
    sim_exit: int | None = None
    final_line: str = ""

    @property
    def missed_updates(self) -> int | None:
        return None if self.updates is None else self.expected_updates - self.updates

    @property
    def rss_first_last_peak_mb(self) -> tuple[float, float, float]:
        mb = [m for _, m in self.rss_mb]
        return (mb[0], mb[-1], max(mb)) if mb else (float("nan"),) * 3


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float | None:
    return procstat.status_mb(pid, "VmRSS")


_cpu_s = procstat.cpu_s


def make_table(path: Path, sample_rate_hz: int) -> Path:
    """The simulated vehicle's free-field table (rows 0.40-0.60, 6 s each)."""
    from companion.estimation.calibrate import build_table
    from sim.acoustics import render_recording

    build_table({d: render_recording(sample_rate_hz, 6.0, d, None, seed=4200 + i)
                 for i, d in enumerate(TABLE_DUTIES)}, sample_rate_hz).save(path)
    return path


def run_soak(table_path: Path, *, sim_s: float, speed: float = 10.0,
             sample_rate_hz: int = 22050, workdir: Path, seed: int = 4300,
             sample_every_s: float = 2.0, warmup_s: float = 5.0, progress=None) -> SoakResult:
    """One soak run: the sim for ``sim_s`` simulated seconds at ``speed``; see the
    module docstring. Memory is sampled every ``sample_every_s`` from ``warmup_s``
    after the start (imports and the table loaded), and not before the companion's
    first reading (its log's "wall at": the estimator has then made its buffers; on a
    busy machine that came after 2.5 s, and the first sample read 20 MB less than
    the rest of a flat run); ``progress(result, t_s)`` is called after each sample."""
    from companion.estimation.table import FreeFieldTable

    nfft = FreeFieldTable.load(table_path).nfft
    hop = nfft // 2
    r = SoakResult(sim_s=sim_s, speed=speed, sample_rate_hz=sample_rate_hz)
    port = _free_port()
    report = workdir / "sim-report.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPANION_")}
    env["OPENBLAS_NUM_THREADS"] = "1"
    sim_err = open(workdir / "sim.stderr", "wb")
    comp_err = open(workdir / "companion.stderr", "wb")
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{port}", "--audio-out", "-",
         "--arm", "--wall-m", str(WALL_M), "--speed", f"{speed:g}", "--duration", f"{sim_s:g}",
         "--sample-rate", str(sample_rate_hz), "--seed", str(seed), "--report", str(report), "-q"],
        cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=sim_err, env=env)
    comp = subprocess.Popen(
        [sys.executable, "-m", "companion", "run", "--link", f"udpin:127.0.0.1:{port}",
         "--audio", "stdin", "--sample-rate", str(sample_rate_hz), "--calibration", str(table_path),
         "--time-scale", f"{speed:g}", "--log-file", str(workdir / "companion.log")],
        cwd=ROOT, stdin=sim.stdout, stdout=subprocess.DEVNULL, stderr=comp_err, env=env)
    sim.stdout.close()                  # the companion holds the pipe: EOF reaches it
    t0 = time.monotonic()
    deadline = t0 + sim_s / speed * 3.0 + 60.0
    try:
        next_sample = t0 + warmup_s
        log_path = workdir / "companion.log"
        reading = False
        while comp.poll() is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the soak did not end within {deadline - t0:.0f} s")
            if not reading and time.monotonic() >= next_sample:
                reading = log_path.is_file() and "wall at" in log_path.read_text(errors="replace")
            if reading and time.monotonic() >= next_sample:
                next_sample += sample_every_s
                mb, cpu = _rss_mb(comp.pid), _cpu_s(comp.pid)
                if mb is not None:
                    r.rss_mb.append((round(time.monotonic() - t0, 1), round(mb, 1)))
                if cpu is not None:
                    r.companion_cpu_s = cpu
                sim_cpu = _cpu_s(sim.pid)
                if sim_cpu is not None:
                    r.sim_cpu_s = sim_cpu
                if progress is not None:
                    progress(r, time.monotonic() - t0)
            time.sleep(0.1)
        r.wall_s = time.monotonic() - t0
        r.companion_exit = comp.returncode
        r.sim_exit = sim.wait(30.0)
    finally:
        for p in (comp, sim):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(5.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5.0)
        sim_err.close()
        comp_err.close()
    comp_log = (workdir / "companion.stderr").read_text(errors="replace")
    sim_log = (workdir / "sim.stderr").read_text(errors="replace")
    r.tracebacks = comp_log.count("Traceback") + comp_log.count("internal error")
    r.audio_overflows = comp_log.count("audio overflow")
    _classify_warnings(r, workdir / "companion.log")
    r.sim_audio_behind = "behind the simulated clock" in sim_log
    lines = [ln for ln in comp_log.splitlines() if re.search(r"\d+ updates: ", ln)]
    if lines:
        r.final_line = lines[-1].split("info: ", 1)[-1]
        m = re.search(r"(\d+) updates: (\d+) readings", lines[-1])
        r.updates, r.readings_sent = int(m.group(1)), int(m.group(2))
    if report.is_file():
        rep = json.loads(report.read_text())
        r.audio_samples = int(rep["audio_samples"])
        ds = rep["distance_sensor"]
        r.readings_received = int(ds["in_range"])
        r.staleness_episodes = sum(len(s["staleness_episodes"]) for s in ds["sensors"])
    r.expected_updates = 0 if r.audio_samples < nfft else 1 + (r.audio_samples - nfft) // hop
    return r


def _classify_warnings(r: SoakResult, log_path: Path) -> None:
    """Fill ``r.mid_run`` and ``r.start_end`` from the timestamped log file."""
    import datetime

    events = []
    for line in log_path.read_text(errors="replace").splitlines() if log_path.is_file() else ():
        m = _LOG_LINE.match(line)
        if m:
            t = datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S").timestamp() \
                + int(m.group(2)) / 1000.0
            events.append((t, m.group(3), m.group(4)))
    starts = [t for t, _, text in events if text.startswith("wall at")]
    ends = [t for t, _, text in events if text.startswith("end of the audio")]
    t_start = starts[0] if starts else float("inf")
    t_end = (ends[-1] if ends else float("inf")) - END_MARGIN_S
    for t, level, text in events:
        if level != "WARNING":
            continue
        if t_start <= t < t_end:
            key = next((w for w in WATCHED_WARNINGS if text.startswith(w)), text)
            r.mid_run[key] = r.mid_run.get(key, 0) + 1
        else:
            r.start_end.append(text)


def table_rows(r: SoakResult) -> list[tuple[str, str, bool | None]]:
    """(what, measured, met) rows of the table the soak prints."""
    first, last, peak = r.rss_first_last_peak_mb
    sim_min = r.sim_s / 60.0
    # No row claims real-time capability: the audio goes through a pipe, which holds
    # the simulator up when the companion is late (nothing is dropped, so "missed
    # updates" is a count of the updates made for the audio written, and a pipe cannot
    # overflow). A slow companion shows as the simulator's audio late on its clock and
    # as stalls and staleness, which also come from the machine: reported, not scored.
    # bench_companion's long run measures keeping up, through a source that drops.
    return [
        (f"Soak, {sim_min:.0f} min simulated at {r.speed:g}x ({r.sample_rate_hz / 1000:g} kHz) "
         f"in {r.wall_s:.0f} s: updates not made for the audio written (a pipe: the writer "
         "waits, nothing is dropped; not a real-time figure)",
         f"{r.missed_updates} of {r.expected_updates}", r.missed_updates == 0),
        ("  ... unhandled exceptions (Traceback / internal error)", str(r.tracebacks),
         r.tracebacks == 0),
        ("  ... the simulator's audio late on its clock (a late companion holds the pipe "
         "up; so does the simulator's own rendering, ~95 % of a core)",
         "yes" if r.sim_audio_behind else "no", None),
        ("  ... warnings while flying: audio stalls / stale throttle / autopilot lost",
         " / ".join(str(r.mid_run.get(w, 0)) for w in ("audio stalled", "throttle unknown or stale",
                                                       "autopilot lost"))
         + f" (start and end: {len(r.start_end)})", None),
        ("  ... companion RSS first / last / peak (MB)", f"{first:.1f} / {last:.1f} / {peak:.1f}",
         last <= first + 5.0),
        ("  ... readings sent / received by the autopilot; staleness episodes (> 0.5 s sim)",
         f"{r.readings_sent} / {r.readings_received}; {r.staleness_episodes}", None),
        ("  ... CPU companion / simulator (% of one core)",
         f"{100 * r.companion_cpu_s / r.wall_s:.0f} % / "
         f"{100 * r.sim_cpu_s / r.wall_s:.0f} %", None),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 simulated minutes instead of 60")
    ap.add_argument("--sim-s", type=float, default=None, help="simulated seconds (default 3600)")
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--sample-rate", type=int, default=22050)
    ap.add_argument("--out", default=None, help="also write the table (markdown) here")
    ap.add_argument("--json", default=None, help="write every figure as JSON here")
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="keep the table, both processes' logs and the sim's report in DIR")
    args = ap.parse_args(argv)
    sim_s = args.sim_s or (600.0 if args.quick else 3600.0)

    def log(msg):
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    def progress(r, t_s):
        if len(r.rss_mb) % 15 == 1:
            log(f"{t_s:.0f} s: RSS {r.rss_mb[-1][1]:.1f} MB, "
                f"companion CPU {r.companion_cpu_s:.0f} s")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(args.keep) if args.keep else Path(tmp)
        tmp.mkdir(parents=True, exist_ok=True)
        log(f"calibrating the simulated vehicle at {args.sample_rate} Hz")
        table = make_table(tmp / "table.npz", args.sample_rate)
        log(f"soak: {sim_s:g} s simulated at {args.speed:g}x")
        r = run_soak(table, sim_s=sim_s, speed=args.speed, sample_rate_hz=args.sample_rate,
                     workdir=tmp, progress=progress)
        if r.companion_exit != 0 or r.updates is None:
            print((tmp / "companion.stderr").read_text(errors="replace")[-3000:], file=sys.stderr)
    rows = table_rows(r)
    lines = ["| target | measured | met |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {'-' if ok is None else 'yes' if ok else '**MISSED**'} |"
              for a, b, ok in rows]
    text = "\n".join(lines)
    print(text)
    print(f"\ncompanion's last line: {r.final_line}\nexit status: companion {r.companion_exit}, "
          f"simulator {r.sim_exit}")
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.json:
        d = {k: getattr(r, k) for k in r.__dataclass_fields__}
        d["missed_updates"] = r.missed_updates
        Path(args.json).write_text(json.dumps(d, indent=1))
    return 0 if all(ok is not False for _, _, ok in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
