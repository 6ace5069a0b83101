"""Companion-process benchmark: DISTANCE_SENSOR rate, latency, CPU, a long run.

Run from a checkout after ``pip install .``::

    python benchmarks/bench_companion.py            # ~3 min
    python benchmarks/bench_companion.py --quick    # ~1 min (a 2-minute long run)

* **Rate and latency** (real time): the companion loop (:class:`companion.app.Companion`)
  reads simulated microphone audio paced at real time and talks over real UDP on
  127.0.0.1 to a fake autopilot in this process (heartbeat armed, VFR_HUD at 20 Hz),
  which timestamps every DISTANCE_SENSOR it receives. Latency is that receive time
  minus the time the newest audio sample used became available.
* **CPU**: a separate ``companion run --audio wav:...`` process (paced at real time)
  against the simulated autopilot process (``python -m sim``), CPU time of the
  companion process over its run.
* **Long run** (faster than real time): 10 minutes of audio through the loop unpaced,
  with the same UDP fake autopilot: missed updates, overflows, memory over time.
"""

from __future__ import annotations

import argparse
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import resource
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np

from companion.app import Companion
from companion.audio import ArraySource
from companion.calibrate import build_table
from companion.config import CompanionConfig, merge
from mavlink_bridge import messages as m
from mavlink_bridge.link import open_link
from sim.acoustics import AcousticWorld, render_recording, write_wav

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


def long_run(table, seconds: float):
    port = free_port()
    cfg = config(port)
    link = open_link(cfg.link.url, source_system=1, source_component=191)
    ap = FakeAutopilot(port, keep=False)
    ap.start()
    chunk = render(60.0, seed=12)
    reps = int(np.ceil(seconds / 60.0))
    x = np.tile(chunk, reps)[: int(seconds * FS)]
    audio = ArraySource(x, FS, realtime=False)
    comp = Companion(cfg, table, audio, link)
    tracemalloc.start()
    mem, rss = [], []
    t_start = time.monotonic()
    cpu0 = time.process_time()
    steps = 0
    try:
        while True:
            comp.step()
            steps += 1
            if steps % 2000 == 0:
                mem.append(tracemalloc.get_traced_memory()[0] / 1e6)
                rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3)
    except Exception as exc:  # EndOfAudio ends the run
        if type(exc).__name__ != "EndOfAudio":
            raise
    wall = time.monotonic() - t_start
    cpu = time.process_time() - cpu0
    tracemalloc.stop()
    ap.close()
    link.close()
    expected = 1 + (x.size - comp.estimator.nfft) // comp.estimator.hop
    return {"audio_s": x.size / FS, "wall_s": wall, "cpu_s": cpu, "updates": comp.stats.updates,
            "expected": expected, "readings": comp.stats.readings_sent,
            "overflows": audio.status.overflows, "mem_mb": mem, "rss_mb": rss}


def process_cpu(table_path: Path, seconds: float):
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(tmp) / "mic.wav"
        write_wav(wav, render(seconds, seed=13), FS)
        sim = subprocess.Popen([sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{port}",
                                "--arm", "--hover-throttle", str(DUTY), "--wall-m", str(WALL_M),
                                "--duration", str(seconds + 10), "-q"])
        try:
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.monotonic()
            subprocess.run([sys.executable, "-m", "companion", "run", "--link",
                            f"udpin:127.0.0.1:{port}", "--audio", f"wav:{wav}", "--calibration",
                            str(table_path)], check=True, stderr=subprocess.DEVNULL, timeout=seconds + 60)
            wall = time.monotonic() - t0
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        finally:
            sim.terminate()
            sim.wait(10)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {"cpu_s": cpu, "wall_s": wall}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rt_s, long_s, cpu_s = (20.0, 120.0, 20.0) if args.quick else (60.0, 600.0, 60.0)
    log = lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)
    log("calibrating the simulated vehicle")
    duties = (0.40, 0.45, 0.50, 0.55, 0.60)
    table = build_table({d: render_recording(FS, 8.0, d, None, seed=900 + i)
                         for i, d in enumerate(duties)}, FS)
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        tpath = Path(tmp) / "table.npz"
        table.save(tpath)
        log(f"real-time run ({rt_s:g} s)")
        rt = realtime_run(table, rt_s)
        log(f"process CPU run ({cpu_s:g} s)")
        pc = process_cpu(tpath, cpu_s)
    log(f"long run ({long_s:g} s of audio, unpaced)")
    lr = long_run(table, long_s)
    lat_ms = 1000 * rt["latency_s"]
    mem = lr["mem_mb"]
    rows = [
        ("DISTANCE_SENSOR rate while confident (>= 20 Hz)", f"{rt['rate_hz']:.1f} Hz "
         f"({rt['readings']} readings in {rt_s:g} s, median error {rt['median_err_cm']} cm)",
         rt["rate_hz"] >= 20),
        ("Latency newest sample -> message received, p50 / p99 (p99 <= 50 ms)",
         f"{np.percentile(lat_ms, 50):.1f} / {np.percentile(lat_ms, 99):.1f} ms",
         np.percentile(lat_ms, 99) <= 50),
        ("Companion process CPU at 44.1 kHz (<= 10 % of one core)",
         f"{100 * pc['cpu_s'] / pc['wall_s']:.1f} % ({pc['cpu_s']:.1f} s CPU in {pc['wall_s']:.0f} s)",
         pc["cpu_s"] / pc["wall_s"] <= 0.10),
        (f"Long run, {lr['audio_s'] / 60:.0f} min of audio in {lr['wall_s']:.0f} s: missed updates",
         f"{lr['expected'] - lr['updates']} of {lr['expected']}", lr["expected"] == lr["updates"]),
        ("  ... audio overflows", str(lr["overflows"]), lr["overflows"] == 0),
        ("  ... Python heap first / last / max (MB)",
         f"{mem[0]:.1f} / {mem[-1]:.1f} / {max(mem):.1f}" if mem else "-",
         bool(mem) and mem[-1] <= mem[0] * 1.1 + 1.0),
        ("  ... peak RSS (MB)", f"{max(lr['rss_mb']):.0f}" if lr["rss_mb"] else "-", True),
    ]
    lines.append("| target | measured | met |")
    lines.append("|---|---|---|")
    lines += [f"| {a} | {b} | {'yes' if ok else '**MISSED**'} |" for a, b, ok in rows]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
