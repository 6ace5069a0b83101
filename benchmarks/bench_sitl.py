"""Wall-hold against a real autopilot: ArduCopter SITL, a virtual wall, the companion.

    ARDUCOPTER_BIN=/path/to/arducopter ARDUCOPTER_DEFAULTS=copter.parm,acw.parm \\
        python benchmarks/bench_sitl.py [--runs 3]

Not a CI test: it needs an ArduCopter SITL binary built from ArduPilot's sources (as
ArduPilot documents it), which this repository neither ships nor builds. Without ``ARDUCOPTER_BIN`` it says so in one line and exits 0.
``ARDUCOPTER_DEFAULTS`` (comma-separated parameter files, as ``--defaults`` takes them)
must give at least ``PRX1_TYPE 2`` (MAVLink proximity: needs a reboot, so it must be a
default), ``AVOID_ENABLE 0`` (simple avoidance would back away inside ``AVOID_MARGIN``)
and ``SIM_WIND_T 1`` (full wind at 1.5 m); copter's own ``copter.parm`` first.

What one run does (real time, ~2 min):

* SITL (``--model +``, home heading north) on 127.0.0.1: this script is the ground
  station on SERIAL0 (TCP 5760) and the companion's router on SERIAL1 (TCP 5762): the
  companion runs ``companion run --link udpout:...`` to our UDP port (it speaks first),
  and the bytes go to and from SERIAL1 untouched (a copy is decoded to score the run).
* A wall 0.60 m north of the vehicle. The microphone audio is rendered live by
  :class:`sim.acoustics.AcousticWorld` from the vehicle's north position
  (``LOCAL_POSITION_NED`` at 50 Hz, interpolated) and its motors' duty
  (``SERVO_OUTPUT_RAW``), piped into the companion's stdin at 22.05 kHz; the companion
  reads its throttle from ``SERVO_OUTPUT_RAW`` too. Distances are the EKF's (the audio
  follows them); the EKF was within ~1 cm of SITL's truth in such flights.
* GUIDED, arm (retried until the EKF is ready), take off to 1.5 m, wall-hold on at
  0.35 m by ``MAV_CMD_USER_1`` from the ground station (routed by ArduPilot to the
  companion's port), hold, a 3 m/s wind toward the wall for 3 s (``SIM_WIND_SPD 3``,
  ``SIM_WIND_DIR 180``), hold, LOITER.

Scores per run: settle time to 0.35 ± 0.02 m after the first confident estimate, hold
RMS over 7 s in calm air, the closest distance in the gust, the setpoint rate while
engaged, setpoints after the mode change, the heading's largest change while engaged.
Writes ``benchmarks/results/sitl-arducopter.md`` and prints it.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import resultfile  # noqa: E402

from mavlink_bridge import messages as mm  # noqa: E402
from mavlink_bridge.codec import Framer  # noqa: E402
from mavlink_bridge.link import open_link  # noqa: E402

FS_HZ = 22050
START_M = 0.60
HOLD_M = 0.35
TAKEOFF_M = 1.5
TABLE_DUTIES = tuple(round(0.30 + 0.05 * i, 2) for i in range(9))      # 0.30 ... 0.70
#: SITL instance (``-I N``): its TCP ports are 5760 + 10 N (SERIAL0), 5762 + 10 N (SERIAL1).
INSTANCE = int(os.environ.get("ARDUCOPTER_INSTANCE", "1"))
SERIAL0_PORT, SERIAL1_PORT = 5760 + 10 * INSTANCE, 5762 + 10 * INSTANCE
MSG_INTERVALS_US = {mm.MSG_ID_LOCAL_POSITION_NED: 20_000, mm.MSG_ID_ATTITUDE: 50_000,
                    mm.MSG_ID_SERVO_OUTPUT_RAW: 20_000, mm.MSG_ID_VFR_HUD: 100_000}
COPTER_GUIDED, COPTER_LOITER = 4, 5


def log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------ the vehicle's state
@dataclass
class State:
    """What the ground station has heard (times: time.monotonic())."""

    north: list = field(default_factory=list)      # (t, north m, vn m/s, z m)
    yaw: list = field(default_factory=list)        # (t, yaw rad)
    duty: tuple = (0.0, 0.0)                       # (t, mean motor duty)
    mode: int | None = None
    armed: bool = False
    texts: list = field(default_factory=list)
    acks: list = field(default_factory=list)       # (t, command, result)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def north_at(self, t: np.ndarray) -> np.ndarray:
        """North position at monotonic times ``t`` (extrapolated a little past the
        newest sample with its velocity)."""
        with self.lock:
            rows = np.array(self.north[-200:]) if self.north else None
        if rows is None:
            return np.zeros_like(t)
        ts, n, vn = rows[:, 0], rows[:, 1], rows[:, 2]
        out = np.interp(t, ts, n)
        late = t > ts[-1]
        out[late] = n[-1] + vn[-1] * np.minimum(t[late] - ts[-1], 0.1)
        return out


class GroundStation(threading.Thread):
    """Our MAVLink link to SERIAL0: reads everything into :class:`State`."""

    def __init__(self, state: State):
        super().__init__(name="gcs", daemon=True)
        self.state = state
        self.link = None
        self._halt = threading.Event()

    def connect(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.link = open_link(f"tcp:127.0.0.1:{SERIAL0_PORT}", source_system=255,
                                      source_component=190)
                return
            except Exception:          # noqa: BLE001 - SITL still starting
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)

    def run(self) -> None:
        s = self.state
        while not self._halt.is_set():
            rx = self.link.recv(timeout_s=0.1)
            if rx is None or rx.system_id != 1:
                continue
            msg, now = rx.message, time.monotonic()
            if isinstance(msg, mm.CommandAck):
                # From the autopilot or, routed by it, from the companion (191).
                with s.lock:
                    s.acks.append((now, msg.command, msg.result))
                continue
            if rx.component_id != 1:
                continue
            with s.lock:
                if isinstance(msg, mm.LocalPositionNed):
                    s.north.append((now, msg.x_m, msg.vx_m_s, msg.z_m))
                elif isinstance(msg, mm.Attitude):
                    s.yaw.append((now, msg.yaw_rad))
                elif isinstance(msg, mm.ServoOutputRaw):
                    pwm = [p for p in msg.servo_raw_us[:4] if p > 0]
                    if pwm:
                        s.duty = (now, float(np.clip((np.mean(pwm) - 1000.0) / 1000.0, 0, 1)))
                elif isinstance(msg, mm.Heartbeat):
                    s.mode, s.armed = msg.custom_mode, msg.armed
                elif isinstance(msg, mm.StatusText):
                    s.texts.append((now, msg.text))

    def send(self, message) -> None:
        self.link.send(message)

    def command(self, command: int, params, target_component: int = 1,
                timeout_s: float = 3.0) -> int | None:
        t0 = time.monotonic()
        self.send(mm.CommandLong(1, target_component, command, 0, tuple(params)))
        while time.monotonic() - t0 < timeout_s:
            with self.state.lock:
                acks = [a for a in self.state.acks if a[0] >= t0 and a[1] == command]
            if acks:
                return acks[0][2]
            time.sleep(0.02)
        return None

    def set_param(self, name: str, value: float) -> None:
        self.send(mm.ParamSet(1, 1, name, float(value), mm.MAV_PARAM_TYPE_REAL32))

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        if self.link is not None:
            self.link.close()


# ------------------------------------------------------------------ the companion's router
class Router(threading.Thread):
    """The companion's UDP datagrams to SITL's SERIAL1 (TCP) and back, untouched; a
    copy of the companion's side decoded: (t, message)."""

    def __init__(self):
        super().__init__(name="router", daemon=True)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.port = self.udp.getsockname()[1]
        deadline = time.monotonic() + 20.0
        while True:
            try:
                self.tcp = socket.create_connection(("127.0.0.1", SERIAL1_PORT), timeout=5.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"SITL's SERIAL1 (TCP {SERIAL1_PORT}) did not open")
                time.sleep(0.5)
        self.companion = None
        self.from_companion: list = []
        self.to_companion: list = []
        self._framers = (Framer(), Framer())
        self._halt = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        while not self._halt.is_set():
            ready, _, _ = select.select([self.udp, self.tcp], [], [], 0.05)
            now = time.monotonic()
            for sock in ready:
                if sock is self.udp:
                    data, self.companion = self.udp.recvfrom(65535)
                    self.tcp.sendall(data)
                    decoded = self._framers[0].feed(data, True)
                    with self.lock:
                        self.from_companion += [(now, m) for m, _, _ in decoded]
                else:
                    data = self.tcp.recv(65536)
                    if not data:
                        return
                    if self.companion is not None:
                        self.udp.sendto(data, self.companion)
                    decoded = self._framers[1].feed(data)
                    with self.lock:
                        self.to_companion += [(now, m) for m, s, c in decoded
                                              if isinstance(m, mm.Heartbeat) and (s, c) == (1, 1)]

    def sent(self, kind, since_s: float = -math.inf) -> list:
        with self.lock:
            return [(t, m) for t, m in self.from_companion if isinstance(m, kind) and t >= since_s]

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.udp.close()
        self.tcp.close()


# ------------------------------------------------------------------ the microphone
class Microphone(threading.Thread):
    """Renders the microphone at the vehicle's distance from the wall and duty, paced at
    real time, into the companion's stdin."""

    BLOCK = 512

    def __init__(self, state: State, wall_north_m, pipe, seed: int):
        super().__init__(name="microphone", daemon=True)
        from sim.acoustics import AcousticWorld

        self.world = AcousticWorld(FS_HZ, seed=seed)
        self.state = state
        self.wall_north_m = wall_north_m          # callable: None until the wall is placed
        self.pipe = pipe
        self.t0 = time.monotonic()
        self.written = 0
        self._halt = threading.Event()
        self.distances: list = []                 # (t, distance m) per block

    def run(self) -> None:
        try:
            while not self._halt.is_set():
                due = int((time.monotonic() - self.t0) * FS_HZ)
                if due - self.written < self.BLOCK:
                    time.sleep(0.005)
                    continue
                n = self.BLOCK
                t = self.t0 + (self.written + np.arange(n)) / FS_HZ
                wall = self.wall_north_m()
                distance = (np.full(n, np.inf) if wall is None
                            else np.maximum(wall - self.state.north_at(t), 0.02))
                duty = np.full(n, self.state.duty[1])
                y = self.world.render(duty, distance)
                self.pipe.write(np.clip(np.round(y * 32768.0), -32768, 32767)
                                .astype("<i2").tobytes())
                self.written += n
                self.distances.append((float(t[-1]), float(distance[-1])))
        except (BrokenPipeError, ValueError, OSError):
            return

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)


# ------------------------------------------------------------------ one flight
def calibrate(path: Path, seed: int) -> None:
    from companion.estimation.calibrate import build_table
    from sim.acoustics import render_recording

    build_table({d: render_recording(FS_HZ, 4.0, d, None, seed=seed + 100 + i)
                 for i, d in enumerate(TABLE_DUTIES)}, FS_HZ).save(path)


def arm(gcs: GroundStation, state: State, timeout_s: float = 150.0) -> None:
    """GUIDED and arm, retried every 2 s until the EKF lets it (~45 s after start)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        gcs.command(mm.MAV_CMD_DO_SET_MODE, (1, COPTER_GUIDED))
        if gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == mm.MAV_RESULT_ACCEPTED:
            return
        time.sleep(2.0)
    raise RuntimeError(f"SITL did not arm in {timeout_s:g} s: "
                       + " | ".join(t for _, t in state.texts[-6:]))


def start_sitl(binary: str, defaults: str, workdir: Path):
    """ArduCopter SITL (quad, home heading north) in ``workdir``: (process, its log file)."""
    log_file = open(workdir / "sitl.log", "wb")
    proc = subprocess.Popen([binary, "--model", "+", "--speedup", "1", f"-I{INSTANCE}",
                             "--home", "51.0,0.0,0,0", "--defaults", defaults],
                            cwd=workdir, stdout=log_file, stderr=subprocess.STDOUT)
    return proc, log_file


def request_streams(gcs: "GroundStation", state: State) -> None:
    """Wait for SITL's heartbeat, then ask for the streams this script reads."""
    if not wait_until(lambda: state.mode is not None, 30.0):
        raise RuntimeError("no heartbeat from SITL")
    for msg_id, interval in MSG_INTERVALS_US.items():
        gcs.send(mm.CommandLong(1, 1, mm.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                (float(msg_id), float(interval))))


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    return None


def write_companion_config(path: Path, settings: dict) -> None:
    """The companion's TOML for a SITL flight: its throttle from the motor outputs
    (``SERVO_OUTPUT_RAW``, the duty the microphone is rendered with), its estimates at
    full resolution (``ACW_DIST``), and ``settings`` ({section: {key: TOML value}}) over
    them."""
    sections = {"throttle": {"source": '"servo_output_raw"'}, "logging": {"named_values": "true"}}
    for section, values in settings.items():
        sections.setdefault(section, {}).update(values)
    path.write_text("".join(f"[{name}]\n" + "".join(f"{k} = {v}\n" for k, v in values.items())
                            for name, values in sections.items()))


def record_args(workdir: Path, record: bool) -> list[str]:
    """``companion run`` arguments that record its session into ``workdir/session``
    (``--keep``), emptied first: ``--record`` wants a new or empty directory, and a
    second ``--keep`` into the same DIR replaces the run's. None without ``record``."""
    if not record:
        return []
    shutil.rmtree(workdir / "session", ignore_errors=True)
    return ["--record", str(workdir / "session")]


def fly(binary: str, defaults: str, workdir: Path, seed: int, settings: dict,
        record: bool = False) -> dict:
    table = workdir / "table.npz"
    calibrate(table, seed)
    config = workdir / "companion.toml"
    write_companion_config(config, settings)
    sitl, sitl_log = start_sitl(binary, defaults, workdir)
    state = State()
    gcs = GroundStation(state)
    procs, closers = [sitl], []
    try:
        gcs.connect()
        gcs.start()
        closers.append(gcs.close)
        router = Router()
        router.start()
        closers.append(router.close)
        wall = {"north": None}
        comp_log = open(workdir / "companion.log", "wb")
        comp = subprocess.Popen([sys.executable, "-m", "companion", "run", "--link",
                                 f"udpout:127.0.0.1:{router.port}", "--audio", "stdin",
                                 "--sample-rate", str(FS_HZ), "--calibration", str(table),
                                 "--config", str(config)] + record_args(workdir, record),
                                stdin=subprocess.PIPE, stderr=comp_log)
        procs.append(comp)
        mic = Microphone(state, lambda: wall["north"], comp.stdin, seed)
        mic.start()
        closers.append(mic.close)
        request_streams(gcs, state)
        # LOCAL_POSITION_NED comes once the EKF has an origin (GPS lock): ~30-40 s.
        if not wait_until(lambda: state.north, 120.0, poll_s=0.5):
            raise RuntimeError("no LOCAL_POSITION_NED from SITL in 120 s: "
                               + " | ".join(t for _, t in state.texts[-6:]))
        wall["north"] = state.north[-1][1] + START_M
        log(f"wall placed {START_M} m north; waiting for the EKF to arm")
        t_start = time.monotonic()
        arm(gcs, state)
        log(f"armed after {time.monotonic() - t_start:.0f} s; taking off")
        gcs.command(22, (0, 0, 0, 0, 0, 0, TAKEOFF_M))          # MAV_CMD_NAV_TAKEOFF
        if not wait_until(lambda: state.north and -state.north[-1][3] > TAKEOFF_M - 0.1, 20.0):
            raise RuntimeError("the take-off did not reach 1.4 m")
        time.sleep(3.0)
        t_first = wait_until(lambda: [t for t, m in router.sent(mm.DistanceSensor)
                                      if m.min_distance_cm <= m.current_distance_cm
                                      <= m.max_distance_cm and t > t_start], 20.0)
        t_first = t_first[0] if t_first else math.nan
        yaw0 = state.yaw[-1][1]
        t_engage, results = None, []
        for _ in range(40):
            result = gcs.command(mm.MAV_CMD_USER_1, (1, HOLD_M), target_component=191)
            results.append(result)
            if result == mm.MAV_RESULT_ACCEPTED:
                t_engage = time.monotonic()
                break
            time.sleep(0.5)
        if t_engage is None:
            readings = [m.current_distance_cm for _, m in router.sent(mm.DistanceSensor)][-5:]
            raise RuntimeError(f"wall-hold was not accepted (results {sorted(set(results), key=str)}, "
                               f"last readings {readings} cm, companion texts "
                               f"{[m.text for _, m in router.sent(mm.StatusText)][-4:]})")
        log("wall-hold on; settling and holding")
        time.sleep(10.0)
        t_gust = time.monotonic()
        gcs.set_param("SIM_WIND_DIR", 180.0)
        gcs.set_param("SIM_WIND_SPD", 3.0)
        time.sleep(3.0)
        gcs.set_param("SIM_WIND_SPD", 0.0)
        t_calm = time.monotonic()
        time.sleep(5.0)
        t_mode = time.monotonic()
        gcs.command(mm.MAV_CMD_DO_SET_MODE, (1, COPTER_LOITER))
        time.sleep(2.0)
    finally:
        for close in reversed(closers):
            close()
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        sitl_log.close()

    # --------------------------------------------------------------- scoring
    rows = np.array(state.north)
    t, d = rows[:, 0], wall["north"] - rows[:, 1]
    est = [(s_, m.value) for s_, m in router.sent(mm.NamedValueFloat) if m.name == "ACW_DIST"]
    sp = [(s_, m.vx_m_s) for s_, m in router.sent(mm.SetPositionTargetLocalNed)]
    with open(workdir / "run.csv", "w") as f:
        f.write("t_s,kind,value\n")
        for kind, series in (("true_m", zip(t, d)), ("estimate_m", est), ("setpoint_m_s", sp)):
            f.writelines(f"{a - t_start:.3f},{kind},{b:.4f}\n" for a, b in series)
    out = {"first_estimate_after_takeoff_s": float(t_first - t_start)}
    sel = (t >= t_engage) & (t <= t_gust)
    outside = np.flatnonzero(np.abs(d[sel] - HOLD_M) > 0.02)
    start = max(t_engage, t_first)
    out["settle_s"] = (float(t[sel][outside[-1]] - start) if outside.size else 0.0)
    hold = (t >= t_gust - 7.0) & (t < t_gust)
    out["hold_rms_m"] = float(np.sqrt(np.mean((d[hold] - HOLD_M) ** 2)))
    gust = (t >= t_gust) & (t <= t_calm + 3.0)
    out["gust_closest_m"] = float(np.min(d[gust]))
    sp = [s for s, _ in router.sent(mm.SetPositionTargetLocalNed, t_engage + 1.0) if s < t_mode]
    out["setpoint_rate_hz"] = float((len(sp) - 1) / (sp[-1] - sp[0])) if len(sp) > 2 else 0.0
    loiter = [s for s, m in router.to_companion if s >= t_mode and m.custom_mode == COPTER_LOITER]
    after = [s for s, _ in router.sent(mm.SetPositionTargetLocalNed, loiter[0] + 0.05)] \
        if loiter else []
    out["setpoints_after_mode_change"] = len(after)
    yaws = np.array([y for s, y in state.yaw if t_engage <= s <= t_mode])
    out["heading_change_deg"] = float(np.degrees(np.max(np.abs(
        np.angle(np.exp(1j * (yaws - yaw0))))))) if yaws.size else math.nan
    estimates = router.sent(mm.NamedValueFloat, t_engage)
    out["estimates_per_s_engaged"] = len([1 for s, m in estimates if m.name == "ACW_DIST"
                                          and s < t_mode]) / (t_mode - t_engage)
    out["firmware"] = firmware_of(workdir)
    return out


def firmware_of(workdir: Path) -> str:
    """The firmware's version string from SITL's own dataflash log in ``workdir``
    (its first ``MSG``, e.g. ``ArduCopter V4.5.7 (2a3dc4b7)``): wind and position
    control differ between releases, and the figures with them."""
    for log_path in sorted((workdir / "logs").glob("*.BIN")):
        found = re.search(rb"ArduCopter V[0-9][0-9A-Za-z.\-]* \([0-9a-f]+\)",
                          log_path.read_bytes())
        if found:
            return found.group().decode("ascii")
    return "version not in its log"


# ------------------------------------------------------------------ the wind response
WIND_M_S = 3.0
WIND_S = 3.0
#: The velocity step measured with it: STEP_M_S toward the wall for STEP_S.
STEP_M_S = 0.3
STEP_S = 2.0
#: Displacement read-outs of the wind step, s after the wind came on.
WIND_AT_S = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
#: Velocity read-outs of the velocity step, s after the setpoint changed.
STEP_AT_S = (0.25, 0.5, 1.0, 1.5, 2.0, 2.25, 2.5, 3.0, 4.0)


def wind_step_sitl(binary: str, defaults: str, workdir: Path) -> tuple[np.ndarray, np.ndarray]:
    """ArduCopter's GUIDED answer to a wind step with zero velocity commanded (what the
    companion sends while braking): (t s after the wind came on, displacement north m)."""
    sitl, sitl_log = start_sitl(binary, defaults, workdir)
    state = State()
    gcs = GroundStation(state)
    try:
        gcs.connect()
        gcs.start()
        request_streams(gcs, state)
        stop, flying = threading.Event(), threading.Event()
        command = {"v": 0.0}

        def stream():
            # PRX1 (MAVLink proximity) needs a sensor, or "No Data" blocks arming: send
            # the companion's keep-alive (out of range: nothing there); in flight, zero
            # velocity setpoints as the companion's brake does.
            while not stop.is_set():
                gcs.send(mm.DistanceSensor(int(time.monotonic() * 1000) & 0xFFFFFFFF, 5, 150,
                                           151, 1, 0, 0, 0, signal_quality=1))
                if flying.is_set():
                    gcs.send(mm.SetPositionTargetLocalNed(0, 1, 1, mm.MAV_FRAME_BODY_NED,
                                                          0x05C7, vx_m_s=command["v"]))
                stop.wait(0.05)

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        arm(gcs, state)
        gcs.command(22, (0, 0, 0, 0, 0, 0, TAKEOFF_M))
        if not wait_until(lambda: state.north and -state.north[-1][3] > TAKEOFF_M - 0.1, 20.0):
            raise RuntimeError("the take-off did not reach 1.4 m")
        time.sleep(5.0)
        # A velocity step: STEP_M_S toward the wall for STEP_S, then zero.
        flying.set()
        time.sleep(2.0)
        t_step = time.monotonic()
        command["v"] = STEP_M_S
        time.sleep(STEP_S)
        command["v"] = 0.0
        time.sleep(4.0)
        velocity = np.array([(t - t_step, vn) for t, _, vn, _ in state.north if t >= t_step])
        t0 = time.monotonic()
        x0 = state.north[-1][1]
        gcs.set_param("SIM_WIND_DIR", 180.0)
        gcs.set_param("SIM_WIND_SPD", WIND_M_S)
        time.sleep(WIND_S)
        gcs.set_param("SIM_WIND_SPD", 0.0)
        time.sleep(max(WIND_AT_S) - WIND_S + 0.5)
        stop.set()
        streamer.join(1.0)
    finally:
        gcs.close()
        sitl.terminate()
        try:
            sitl.wait(10)
        except subprocess.TimeoutExpired:
            sitl.kill()
        sitl_log.close()
    rows = np.array([(t - t0, n - x0) for t, n, _, _ in state.north if t >= t0])
    return (rows[:, 0], rows[:, 1]), (velocity[:, 0], velocity[:, 1])


def simulated_autopilot_params():
    """The ``DynamicsParams`` the simulated ArduCopter (``python -m sim``) flies with."""
    from sim.autopilot_config import (ARDUCOPTER_ACCEL_MAX_M_S2, ARDUCOPTER_DRAG_N_PER_M_S,
                                      ARDUCOPTER_VELOCITY_LOOP)
    from sim.dynamics import DynamicsParams

    return DynamicsParams(drag_n_per_m_s=ARDUCOPTER_DRAG_N_PER_M_S,
                          accel_max_m_s2=ARDUCOPTER_ACCEL_MAX_M_S2, **ARDUCOPTER_VELOCITY_LOOP)


def velocity_step_sim(params=None) -> tuple[np.ndarray, np.ndarray]:
    """``sim.dynamics``' velocity for the same velocity step (STEP_M_S for STEP_S)."""
    from sim.dynamics import DynamicsParams, MultirotorDynamics

    dyn = MultirotorDynamics(params or DynamicsParams())
    dyn.set_flying(0.0, True)
    dyn.set_target_velocity(0.0, 0.0, 0.0)
    dyn.set_target_velocity(1.0, STEP_M_S, 0.0)
    dyn.set_target_velocity(1.0 + STEP_S, 0.0, 0.0)
    t = np.arange(0.0, 1.0 + STEP_S + 4.0, 0.02)
    v = np.array([dyn.step(ti).velocity_m_s[0] for ti in t])
    return t - 1.0, v


def wind_step_sim(params=None) -> tuple[np.ndarray, np.ndarray]:
    """The same wind step in the simulator's vehicle model (``sim.dynamics``): zero
    target velocity, the wind along +x for ``WIND_S``."""
    from sim.dynamics import DynamicsParams, Gust, MultirotorDynamics

    params = params or DynamicsParams()
    params = DynamicsParams(**{**params.__dict__, "gusts": (Gust(1.0, WIND_M_S, WIND_S),)})
    dyn = MultirotorDynamics(params)
    dyn.set_flying(0.0, True)
    dyn.set_target_velocity(0.0, 0.0, 0.0)
    t = np.arange(0.0, 1.0 + max(WIND_AT_S) + 0.5, 0.02)
    x = np.array([dyn.step(ti).position_m[0] for ti in t])
    return t - 1.0, x - x[np.searchsorted(t, 1.0)]


def fit_sim_to(wind, velocity):
    """The ``sim.dynamics`` drag, velocity-loop gains and acceleration limit whose wind
    step and velocity step are both closest (least squares, displacement in m and
    velocity in m/s weighted alike) to the measured ones; mass and the rest stay.
    The velocity step is needed: the wind alone cannot tell a weak loop with little
    drag from a stiff one with much."""
    from scipy.optimize import minimize
    from sim.dynamics import DynamicsParams

    base = DynamicsParams()
    (tw, xw), (tv, vv) = wind, velocity
    kw = (tw >= 0.0) & (tw <= max(WIND_AT_S))
    kv = (tv >= 0.0) & (tv <= STEP_S + 4.0)

    names = ("drag_n_per_m_s", "velocity_tau_s", "velocity_i_1_s2", "accel_max_m_s2",
             "position_p_1_s", "response_lag_s")

    def params(v):
        return DynamicsParams(**{**base.__dict__,
                                 **{n: float(x) for n, x in zip(names, np.exp(v))}})

    def cost(v):
        p = params(v)
        t, x = wind_step_sim(p)
        wind_err = np.mean((np.interp(tw[kw], t, x) - xw[kw]) ** 2)
        t, u = velocity_step_sim(p)
        return float(wind_err + np.mean((np.interp(tv[kv], t, u) - vv[kv]) ** 2))

    # ArduCopter's own gains as the start (PSC_VELXY_P 2, _I 1, PSC_POSXY_P 1).
    start = np.log([base.drag_n_per_m_s, 0.5, 1.0, base.accel_max_m_s2, 1.0, 0.2])
    best = minimize(cost, start, method="Nelder-Mead",
                    options={"xatol": 1e-3, "fatol": 1e-8, "maxiter": 1500})
    return params(best.x), math.sqrt(best.fun)


def wind_table(curves: dict) -> str:
    head = "| response | " + " | ".join(f"{a:g} s" for a in WIND_AT_S) + " | largest | at |"
    lines = [head, "|---|" + "---|" * (len(WIND_AT_S) + 2)]
    for name, (t, x) in curves.items():
        at = [float(np.interp(a, t, x)) for a in WIND_AT_S]
        k = int(np.argmax(x))
        lines.append(f"| {name} | " + " | ".join(f"{v * 100:.1f} cm" for v in at)
                     + f" | {x[k] * 100:.1f} cm | {t[k]:.2f} s |")
    return "\n".join(lines)


TARGETS = [
    ("settle_s", "settle to 0.35 ± 0.02 m after the first confident estimate", 1.0, "s", True,
     3.0, "<= 3 s"),
    ("hold_rms_m", "hold RMS, 7 s in calm air", 100.0, "cm", True, 0.005, "<= 0.5 cm"),
    ("gust_closest_m", "3 m/s wind toward the wall for 3 s: closest", 1.0, "m", False, 0.25,
     ">= 0.25 m"),
    ("setpoint_rate_hz", "setpoint rate while engaged", 1.0, "Hz", False, 19.0,
     ">= 19 Hz (20 configured)"),
    ("setpoints_after_mode_change", "setpoints after LOITER", 1.0, "", True, 0, "0"),
    ("heading_change_deg", "heading change while engaged", 1.0, "°", True, 2.0, "<= 2°"),
    ("first_estimate_after_takeoff_s", "first confident estimate after the start", 1.0, "s",
     True, math.inf, "(for information)"),
    ("estimates_per_s_engaged", "confident estimates per second while engaged", 1.0, "/s",
     False, 0.0, "(for information)"),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a setting of the companion's configuration (as companion sim --set)")
    ap.add_argument("--keep", metavar="DIR",
                    help="keep each run's logs and run.csv (true distance, estimates, "
                         "setpoints) in DIR/runN, and the companion's session recording "
                         "(companion run --record: audio, estimates, messages, hold.csv "
                         "with the wall-hold's terms) in DIR/runN/session")
    ap.add_argument("--wind-step", action="store_true",
                    help="measure ArduCopter's answer to a 3 m/s wind step with zero velocity "
                         "commanded, beside the simulator's (benchmarks/results/sitl-wind.md)")
    args = ap.parse_args()
    if args.wind_step and not os.environ.get("ARDUCOPTER_BIN"):
        print("bench_sitl: the simulator's wind step only (no ARDUCOPTER_BIN):")
        print(wind_table({"sim.dynamics": wind_step_sim()}))
        t, v = velocity_step_sim()
        print("velocity step:", " ".join(f"{a:g} s: {float(np.interp(a, t, v)):.3f}"
                                           for a in STEP_AT_S))
        return 0
    binary = os.environ.get("ARDUCOPTER_BIN")
    if not binary:
        print("bench_sitl: skipped: set ARDUCOPTER_BIN to an ArduCopter SITL binary (and "
              "ARDUCOPTER_DEFAULTS to its parameter files)")
        return 0
    defaults = os.environ.get("ARDUCOPTER_DEFAULTS", "")
    if not Path(binary).is_file():
        print(f"bench_sitl: ARDUCOPTER_BIN={binary}: no such file", file=sys.stderr)
        return 2
    if args.wind_step:
        with tempfile.TemporaryDirectory(prefix="acw-sitl-") as tmp:
            measured, velocity = wind_step_sitl(binary, defaults, Path(tmp))
        fitted, rms_m = fit_sim_to(measured, velocity)
        used = simulated_autopilot_params()
        curves = {"ArduCopter SITL": measured, "sim.dynamics (its defaults)": wind_step_sim(),
                  "sim.dynamics fitted to SITL now": wind_step_sim(fitted),
                  "the simulated autopilot (sim/autopilot.py)": wind_step_sim(used)}
        resultfile.RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        np.savetxt(resultfile.RESULTS_DIR / "sitl-wind.csv", np.column_stack(measured),
                   delimiter=",", header="t_s,north_displacement_m", comments="", fmt="%.4f")
        np.savetxt(resultfile.RESULTS_DIR / "sitl-velocity-step.csv", np.column_stack(velocity),
                   delimiter=",", header="t_s,north_velocity_m_s", comments="", fmt="%.4f")
        steps = {"ArduCopter SITL": velocity, "sim.dynamics (its defaults)": velocity_step_sim(),
                 "sim.dynamics fitted to SITL now": velocity_step_sim(fitted),
                 "the simulated autopilot (sim/autopilot.py)": velocity_step_sim(used)}
        step_rows = ["| velocity step | " + " | ".join(f"{a:g} s" for a in STEP_AT_S) + " |",
                     "|---|" + "---|" * len(STEP_AT_S)]
        for name, (t, v) in steps.items():
            step_rows.append(f"| {name} | " + " | ".join(
                f"{float(np.interp(a, t, v)):.3f} m/s" for a in STEP_AT_S) + " |")
        body = (f"North displacement after a {WIND_M_S:g} m/s wind toward the wall for "
                f"{WIND_S:g} s, zero velocity commanded in GUIDED (body frame, 20 Hz); the "
                f"measured curve is in `sitl-wind.csv`.\n\n" + wind_table(curves)
                + f"\n\nVelocity after a {STEP_M_S:g} m/s setpoint toward the wall for "
                f"{STEP_S:g} s, then zero (`sitl-velocity-step.csv`):\n\n"
                + "\n".join(step_rows)
                + f"\n\nFitted to both (least squares, RMS "
                f"{rms_m * 100:.1f} cm): `drag_n_per_m_s = {fitted.drag_n_per_m_s:.3f}`, "
                f"`velocity_tau_s = {fitted.velocity_tau_s:.3f}`, "
                f"`velocity_i_1_s2 = {fitted.velocity_i_1_s2:.3f}`, "
                f"`accel_max_m_s2 = {fitted.accel_max_m_s2:.3f}`, "
                f"`position_p_1_s = {fitted.position_p_1_s:.3f}`, "
                f"`response_lag_s = {fitted.response_lag_s:.3f}` (mass {fitted.mass_kg:g} kg "
                f"kept; the residual mixes m and m/s).")
        path = resultfile.write("sitl-wind", "Wind step: ArduCopter SITL and the simulator",
                                body, "python benchmarks/bench_sitl.py --wind-step")
        print(path.read_text())
        return 0
    from sim.session import parse_settings
    settings = parse_settings(args.set)
    results, t0 = [], time.perf_counter()
    for seed in range(1, args.runs + 1):
        with tempfile.TemporaryDirectory(prefix="acw-sitl-") as tmp:
            workdir = Path(args.keep) / f"run{seed}" if args.keep else Path(tmp)
            workdir.mkdir(parents=True, exist_ok=True)
            try:
                results.append(fly(binary, defaults, workdir, seed, settings,
                                   record=bool(args.keep)))
            except RuntimeError as exc:
                print(f"bench_sitl: run {seed} failed: {exc}", file=sys.stderr)
                return 1
        log(f"run {seed}: {results[-1]}")
    lines = [f"| target | runs (seeds 1-{args.runs}) | worst | met |", "|---|---|---|---|"]
    for key, label, scale, unit, worst_is_max, limit, text in TARGETS:
        values = [r[key] for r in results]
        worst = max(values) if worst_is_max else min(values)
        met = "-" if not math.isfinite(limit) or limit == 0.0 and not worst_is_max else \
            ("yes" if (worst <= limit if worst_is_max else worst >= limit) else "**no**")
        digits = 0 if key == "setpoints_after_mode_change" else 2
        lines.append(f"| {label} ({text}) | "
                     + " / ".join(f"{v * scale:.{digits}f}" for v in values)
                     + f" {unit} | {worst * scale:.{digits}f} {unit} | {met} |")
    firmware = ", ".join(sorted({r["firmware"] for r in results}))
    body = (f"{args.runs} flights of ArduCopter SITL (`{Path(binary).name}`, {firmware}, defaults "
            f"`{defaults}`), the companion on SERIAL1 through a UDP router, a virtual wall "
            f"{START_M} m ahead, hold {HOLD_M} m; settings {args.set or 'the defaults'}; "
            f"{time.perf_counter() - t0:.0f} s in all. "
            "Distances from the EKF's local position (the audio follows it).\n\n"
            + "\n".join(lines))
    path = resultfile.write("sitl-arducopter", "Wall-hold on ArduCopter SITL", body,
                            "python benchmarks/bench_sitl.py " + " ".join(sys.argv[1:]))
    print(path.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
