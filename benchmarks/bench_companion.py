"""Companion-process benchmark: DISTANCE_SENSOR rate, latency, CPU side by side, a long run.

Run from a checkout after ``pip install .``::

    python benchmarks/bench_companion.py                     # ~10 min
    python benchmarks/bench_companion.py --quick             # ~3 min
    python benchmarks/bench_companion.py --baseline 4df60ae  # the revision to compare with

Writes its tables, with the date, the commit and the machine, to
``benchmarks/results/companion.md`` (``--out FILE`` elsewhere, ``--out -`` nowhere).

* **Rate and latency** (real time): the companion loop (:class:`companion.process.app.Companion`)
  reads simulated microphone audio paced at real time and talks over real UDP on
  127.0.0.1 to a fake autopilot in this process (heartbeat armed, VFR_HUD at 20 Hz),
  which timestamps every DISTANCE_SENSOR it receives. Latency is that receive time
  minus the time the newest audio sample used became available.
* **CPU, side by side**: separate ``companion run --audio wav:...`` processes (paced at
  real time) against the simulated autopilot (``python -m sim``, this checkout's), the
  same WAV and table, for this checkout and for ``--baseline REV`` (``git archive``
  of REV into a temporary directory, removed afterwards; run with ``PYTHONPATH`` and
  the working directory in that tree), alternating (B C, C B, ...) ``--rounds`` times
  so that a shared machine's load falls on both alike. CPU time of each companion
  process from ``wait4``, its peak RSS from ``/proc`` (VmHWM); the figure that counts is the ratio of the
  medians, current / baseline. "Steady" leaves out the first 5 s (imports, table).
* **Long run** (faster than real time, paced): 10 minutes of audio through the loop,
  delivered at ``--long-speed`` times real time by a source with a microphone's buffer
  (2 s of audio): blocks the loop does not read in time are dropped and counted, so
  missed updates and overflows measure whether the loop keeps up, with a margin of
  that factor. Python's allocated blocks and RSS over time (leaks), with the same UDP
  fake autopilot.
"""

from __future__ import annotations

import argparse
import io
import os
import platform

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import procstat  # noqa: E402
import resultfile  # noqa: E402

from companion.process.app import Companion
from companion.process.audio import ArraySource
from companion.estimation.calibrate import build_table
from companion.process.config import CompanionConfig, merge
from companion.process.mic import DEFAULT_QUEUE_S
from companion.estimation.spectra import default_nfft
from mavlink_bridge import messages as m
from mavlink_bridge.link import open_link
from sim.acoustics import AcousticWorld, render_recording, write_wav

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "companion.md"
DEFAULT_BASELINE = "4df60ae"
FS = 44100
DUTY = 0.52
WALL_M = 0.40


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def render(seconds: float, seed: int) -> np.ndarray:
    world = AcousticWorld(FS, seed=seed)
    out, block = [], FS * 10
    left = int(seconds * FS)
    while left > 0:
        n = min(block, left)
        out.append(world.render(DUTY, WALL_M, n_samples=n).astype(np.float32))
        left -= n
    return np.concatenate(out)


class FakeAutopilot(threading.Thread):
    """Heartbeat (armed, GUIDED) at 1 Hz and VFR_HUD at 20 Hz over UDP; records every
    DISTANCE_SENSOR with its monotonic receive time."""

    def __init__(self, port: int, keep: bool = True):
        super().__init__(daemon=True)
        self.link = open_link(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.received: list[tuple[float, m.DistanceSensor]] = []
        self.keep = keep          # False: count only (the long run measures our memory)
        self.count = 0
        self.heartbeats = 0
        self.stop = threading.Event()

    def run(self):
        next_hb = next_hud = time.monotonic()
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.link.send(m.Heartbeat(type=m.MAV_TYPE_QUADROTOR,
                                           autopilot=m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           base_mode=m.MAV_MODE_FLAG_SAFETY_ARMED
                                           | m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           custom_mode=4, system_status=m.MAV_STATE_ACTIVE))
                next_hb += 1.0
            if now >= next_hud:
                self.link.send(m.VfrHud(0.0, 0.0, 0, int(round(DUTY * 100)), 0.0, 0.0))
                next_hud += 0.05
            rx = self.link.recv(timeout_s=0.005)
            while rx is not None:
                if isinstance(rx.message, m.DistanceSensor):
                    self.count += 1
                    if self.keep:
                        self.received.append((time.monotonic(), rx.message))
                elif isinstance(rx.message, m.Heartbeat):
                    self.heartbeats += 1
                rx = self.link.recv(timeout_s=0)

    def close(self):
        self.stop.set()
        self.join(2)
        self.link.close()


class TimedCompanion(Companion):
    """Records the estimate time of each reading it sends (same order as the wire)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sent_t_s = []

    def _publish(self, e, arrived_s):
        before = self.stats.readings_sent
        super()._publish(e, arrived_s)
        if self.stats.readings_sent > before:
            self.sent_t_s.append(e.t_s)


def config(port: int) -> CompanionConfig:
    return merge(CompanionConfig(), {"link": {"url": f"udpin:127.0.0.1:{port}"},
                                     "audio": {"source": "stdin"},
                                     "sensor": {"spinup_s": 0.0}})


def realtime_run(table, seconds: float):
    port = free_port()
    cfg = config(port)
    link = open_link(cfg.link.url, source_system=1, source_component=191)
    ap = FakeAutopilot(port)
    ap.start()
    x = render(seconds, seed=11)
    audio = ArraySource(x, FS, realtime=True)
    comp = TimedCompanion(cfg, table, audio, link)
    t0 = {}
    read = audio.read

    def first_read(n, timeout_s=None):
        t0.setdefault("t", time.monotonic())
        return read(n, timeout_s)

    audio.read = first_read
    comp.run()
    time.sleep(0.2)
    ap.close()
    link.close()
    recv = [t for t, msg in ap.received if msg.current_distance_cm <= msg.max_distance_cm]
    n = min(len(recv), len(comp.sent_t_s))
    lat = np.array(recv[:n]) - (t0["t"] + np.array(comp.sent_t_s[:n]))
    span = recv[-1] - recv[0] if len(recv) > 1 else float("nan")
    err = [abs(msg.current_distance_cm - WALL_M * 100) for _, msg in ap.received
           if msg.current_distance_cm <= msg.max_distance_cm]
    return {"readings": len(recv), "rate_hz": (len(recv) - 1) / span, "latency_s": lat,
            "heartbeats": ap.heartbeats, "median_err_cm": float(np.median(err)) if err else None,
            "updates": comp.stats.updates}


def long_run(table, seconds: float, speed: float):
    port = free_port()
    cfg = config(port)
    link = open_link(cfg.link.url, source_system=1, source_component=191)
    ap = FakeAutopilot(port, keep=False)
    ap.start()
    chunk = render(60.0, seed=12)
    reps = int(np.ceil(seconds / 60.0))
    x = np.tile(chunk, reps)[: int(seconds * FS)]
    hop = default_nfft(FS) // 2
    # A microphone's buffer: what is not read within DEFAULT_QUEUE_S of audio is lost.
    audio = ArraySource(x, FS, realtime=True, clock=lambda: time.monotonic() * speed,
                        sleep=lambda s: time.sleep(s / speed),
                        buffer_frames=int(DEFAULT_QUEUE_S * FS), block_frames=hop)
    comp = Companion(cfg, table, audio, link)
    # Python's own blocks (objects, their buffers): a leak shows as growth. Not
    # tracemalloc, which makes every allocation several times dearer and so would
    # measure whether the loop keeps up while traced.
    mem, rss = [], []
    t_start = time.monotonic()
    cpu0 = time.process_time()
    steps = 0
    try:
        while True:
            comp.step()
            steps += 1
            if steps % 2000 == 0:
                mem.append(sys.getallocatedblocks() / 1e3)
                rss.append(current_rss_mb())
    except Exception as exc:  # EndOfAudio ends the run
        if type(exc).__name__ != "EndOfAudio":
            raise
    wall = time.monotonic() - t_start
    cpu = time.process_time() - cpu0
    ap.close()
    link.close()
    expected = 1 + (x.size - comp.estimator.nfft) // comp.estimator.hop
    return {"audio_s": x.size / FS, "wall_s": wall, "cpu_s": cpu, "updates": comp.stats.updates,
            "expected": expected, "readings": comp.stats.readings_sent,
            "overflows": audio.status.overflows, "mem_mb": mem, "rss_mb": rss}


def current_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


# ------------------------------------------------------------------ CPU, side by side
def export_tree(repo: Path, rev: str, dest: Path) -> Path:
    """``git archive`` of ``rev`` unpacked into ``dest`` (the repository is untouched)."""
    dest.mkdir(parents=True)
    data = subprocess.run(["git", "-C", str(repo), "archive", "--format=tar", rev],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        try:
            tar.extractall(dest, filter="data")
        except TypeError:       # a Python without extraction filters (< 3.11.4)
            tar.extractall(dest)
    return dest


def tree_env(tree: Path) -> dict:
    """Environment that makes ``python -m companion`` import the code of ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTHONSTARTUP", None)
    return env


def check_tree_imports(tree: Path) -> None:
    """The installed package must not shadow the tree's (an editable install would)."""
    out = subprocess.run([sys.executable, "-c", "import companion; print(companion.__file__)"],
                         env=tree_env(tree), cwd=tree, check=True, capture_output=True,
                         text=True).stdout.strip()
    if not Path(out).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(f"python imports companion from {out}, not from {tree}")


proc_cpu_s = procstat.cpu_s


def proc_peak_rss_mb(pid: int) -> float:
    """Peak resident memory (VmHWM) of a running process, MB (NaN once it is gone)."""
    mb = procstat.status_mb(pid, "VmHWM")
    return float("nan") if mb is None else mb


def companion_process(tree: Path, table_path: Path, wav: Path, seconds: float,
                      steady_from_s: float = 5.0) -> dict:
    """One ``companion run`` of ``tree`` against this checkout's simulated autopilot:
    CPU time of the companion process alone (``wait4``), its peak RSS (VmHWM)."""
    port = free_port()
    sim = subprocess.Popen([sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{port}",
                            "--arm", "--hover-throttle", str(DUTY), "--wall-m", str(WALL_M),
                            "--duration", str(seconds + 15), "-q"],
                           env=tree_env(REPO), cwd=REPO)
    try:
        t0 = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--link",
                                 f"udpin:127.0.0.1:{port}", "--audio", f"wav:{wav}",
                                 "--calibration", str(table_path)],
                                env=tree_env(tree), cwd=tree, stderr=subprocess.DEVNULL)
        time.sleep(steady_from_s)
        cpu_a, t_a = proc_cpu_s(proc.pid), time.monotonic()
        # The last sample shortly before the WAV ends (the process is gone after).
        time.sleep(max(0.0, seconds - steady_from_s - 1.0))
        cpu_b, t_b = proc_cpu_s(proc.pid), time.monotonic()
        # Peak RSS from the process itself: wait4's ru_maxrss also counts the pages of
        # this (large) benchmark process that the child shared before its exec.
        rss_mb = proc_peak_rss_mb(proc.pid)
        deadline = t0 + seconds + 60.0
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.kill()       # reaped by the next wait4
                deadline = float("inf")
            time.sleep(0.05)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.monotonic() - t0
    finally:
        sim.terminate()
        sim.wait(10)
    if proc.returncode != 0:
        raise SystemExit(f"companion run ({tree}) exited with {proc.returncode}")
    steady = None if cpu_a is None or cpu_b is None else (cpu_b - cpu_a) / (t_b - t_a)
    return {"cpu_s": ru.ru_utime + ru.ru_stime, "wall_s": wall, "steady": steady,
            "rss_mb": rss_mb}


def side_by_side(table_path: Path, wav: Path, baseline_rev: str, seconds: float, rounds: int,
                 log) -> dict:
    runs = {"baseline": [], "current": []}
    with tempfile.TemporaryDirectory(prefix="bench-baseline-") as tmp:
        base = export_tree(REPO, baseline_rev, Path(tmp) / "tree")
        check_tree_imports(base)
        check_tree_imports(REPO)
        trees = {"baseline": base, "current": REPO}
        for r in range(rounds):
            order = ("baseline", "current") if r % 2 == 0 else ("current", "baseline")
            for name in order:
                log(f"  round {r + 1}/{rounds}: {name} ({seconds:g} s)")
                runs[name].append(companion_process(trees[name], table_path, wav, seconds))
    pct = {k: [100 * x["cpu_s"] / x["wall_s"] for x in v] for k, v in runs.items()}
    steady = {k: [100 * x["steady"] for x in v if x["steady"] is not None] for k, v in runs.items()}
    med = {k: float(np.median(v)) for k, v in pct.items()}
    med_steady = {k: float(np.median(v)) if v else float("nan") for k, v in steady.items()}
    return {"runs": runs, "pct": pct, "median": med, "steady": steady, "median_steady": med_steady,
            "ratio": med["current"] / med["baseline"],
            "ratio_steady": med_steady["current"] / med_steady["baseline"],
            "paired": [c / b for b, c in zip(pct["baseline"], pct["current"])]}


# ------------------------------------------------------------------ report
def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = ", load average at start %.2f / %.2f / %.2f" % os.getloadavg()
    return (f"{model}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, numpy {np.__version__}{load}")


def markdown(rows) -> list[str]:
    lines = ["| target | measured | met |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {'-' if ok is None else 'yes' if ok else '**MISSED**'} |"
              for a, b, ok in rows]
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, metavar="REV",
                    help=f"revision to compare the CPU with (default {DEFAULT_BASELINE})")
    ap.add_argument("--rounds", type=int, default=None,
                    help="baseline/current pairs of CPU runs (default 3, --quick 2)")
    ap.add_argument("--cpu-s", type=float, default=None,
                    help="seconds of audio per CPU run (default 60, --quick 20)")
    ap.add_argument("--long-speed", type=float, default=4.0,
                    help="the long run's audio, times real time (default 4)")
    ap.add_argument("--out", default=str(RESULTS),
                    help=f"results file (default {RESULTS.relative_to(REPO)}; '-': none)")
    args = ap.parse_args(argv)
    rt_s, long_s = (20.0, 120.0) if args.quick else (60.0, 600.0)
    cpu_s = args.cpu_s or (20.0 if args.quick else 60.0)
    rounds = args.rounds or (2 if args.quick else 3)
    started = time.strftime("%Y-%m-%d %H:%M")
    t_start = time.monotonic()
    host = machine()
    commit = resultfile.commit_label()
    log = lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)
    log("calibrating the simulated vehicle")
    duties = (0.40, 0.45, 0.50, 0.55, 0.60)
    table = build_table({d: render_recording(FS, 8.0, d, None, seed=900 + i)
                         for i, d in enumerate(duties)}, FS)
    with tempfile.TemporaryDirectory() as tmp:
        tpath = Path(tmp) / "table.npz"
        table.save(tpath)
        log(f"real-time run ({rt_s:g} s)")
        rt = realtime_run(table, rt_s)
        wav = Path(tmp) / "mic.wav"
        write_wav(wav, render(cpu_s, seed=13), FS)
        log(f"CPU side by side with {args.baseline}: {rounds} x 2 runs of {cpu_s:g} s")
        sbs = side_by_side(tpath, wav, args.baseline, cpu_s, rounds, log)
    log(f"long run ({long_s:g} s of audio at {args.long_speed:g}x real time)")
    lr = long_run(table, long_s, args.long_speed)
    lat_ms = 1000 * rt["latency_s"]
    mem, rss = lr["mem_mb"], lr["rss_mb"]
    cur = sbs["runs"]["current"]
    cur_pct = sbs["median"]["current"]
    peak_rss = max(x["rss_mb"] for x in cur)
    rows = [
        ("DISTANCE_SENSOR rate while confident (>= 20 Hz)", f"{rt['rate_hz']:.1f} Hz "
         f"({rt['readings']} readings in {rt_s:g} s, median error {rt['median_err_cm']} cm)",
         rt["rate_hz"] >= 20),
        ("Latency newest sample -> message received, p50 / p99 (p99 <= 50 ms)",
         f"{np.percentile(lat_ms, 50):.1f} / {np.percentile(lat_ms, 99):.1f} ms",
         np.percentile(lat_ms, 99) <= 50),
        ("Companion process CPU at 44.1 kHz (<= 10 % of one core), median of "
         f"{len(cur)} runs", f"{cur_pct:.1f} % ({np.median([x['cpu_s'] for x in cur]):.1f} s "
         f"CPU in {np.median([x['wall_s'] for x in cur]):.0f} s)", cur_pct <= 10.0),
        (f"  ... the same side by side with {args.baseline} (<= 5 %, ratio <= 0.5)",
         f"{cur_pct:.1f} % vs {sbs['median']['baseline']:.1f} %: ratio {sbs['ratio']:.2f}",
         cur_pct <= 5.0 and sbs["ratio"] <= 0.5),
        ("  ... companion process peak RSS (<= 100 MB)", f"{peak_rss:.0f} MB", peak_rss <= 100),
        (f"Long run, {lr['audio_s'] / 60:.0f} min of audio at {args.long_speed:g}x real time "
         f"in {lr['wall_s']:.0f} s: missed updates", f"{lr['expected'] - lr['updates']} of "
         f"{lr['expected']}", lr["expected"] == lr["updates"]),
        (f"  ... audio overflows (blocks dropped by a {DEFAULT_QUEUE_S:g} s device buffer)",
         str(lr["overflows"]), lr["overflows"] == 0),
        ("  ... Python blocks allocated first / last / max (thousands; growth <= 10 %)",
         f"{mem[0]:.1f} / {mem[-1]:.1f} / {max(mem):.1f}" if mem else "-",
         bool(mem) and mem[-1] <= mem[0] * 1.1),
        ("  ... RSS first / last (MB; growth <= 10 MB, the audio held is "
         f"{lr['audio_s'] * FS * 4 / 2 ** 20:.0f} MB)",
         f"{rss[0]:.0f} / {rss[-1]:.0f}" if rss else "-", bool(rss) and rss[-1] - rss[0] <= 10.0),
    ]
    table_lines = markdown(rows)
    detail = ["| run | baseline CPU % (steady) | current CPU % (steady) | current / baseline |",
              "|---|---|---|---|"]
    for i, (b, c) in enumerate(zip(sbs["runs"]["baseline"], sbs["runs"]["current"])):
        detail.append(f"| {i + 1} | {100 * b['cpu_s'] / b['wall_s']:.2f} ({fmt_pct(b['steady'])}) | "
                      f"{100 * c['cpu_s'] / c['wall_s']:.2f} ({fmt_pct(c['steady'])}) | "
                      f"{sbs['paired'][i]:.2f} |")
    detail.append(f"| median | {sbs['median']['baseline']:.2f} ({sbs['median_steady']['baseline']:.2f})"
                  f" | {sbs['median']['current']:.2f} ({sbs['median_steady']['current']:.2f}) | "
                  f"**{sbs['ratio']:.2f}** (steady {sbs['ratio_steady']:.2f}) |")
    detail.append(f"| peak RSS MB (max) | {max(x['rss_mb'] for x in sbs['runs']['baseline']):.0f} | "
                  f"{peak_rss:.0f} | - |")
    cmd = "python benchmarks/bench_companion.py" + " ".join([""] + (argv if argv is not None
                                                                     else sys.argv[1:]))
    text = "\n".join(
        ["## Companion benchmark", "",
         f"`{cmd}` on {started} ({time.monotonic() - t_start:.0f} s), commit `{commit}`.",
         f"Machine: {host}.", ""] + table_lines +
        ["", f"### CPU side by side with `{args.baseline}`", "",
         f"`companion run --audio wav:` ({cpu_s:g} s WAV at {FS} Hz) against `python -m sim`, "
         f"{rounds} rounds alternating which goes first; CPU % of one core of the whole "
         "process (start-up included), in brackets after the first 5 s.", ""] + detail)
    print(text)
    if args.out != "-":
        Path(args.out).write_text(text + "\n")
        log(f"results written to {args.out}")


def fmt_pct(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100 * fraction:.2f}"


if __name__ == "__main__":
    main()
