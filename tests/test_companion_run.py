"""``companion run`` as a separate process, over real UDP on 127.0.0.1.

The companion talks either to the simulated ArduCopter (``python -m sim``, another
process, whose microphone audio is piped into the companion's stdin) or to a fake
autopilot in this test process (:class:`FakeAutopilot`, a ``udpout`` link to the
companion's ``udpin`` port, while :class:`AudioFeeder` writes simulated audio into the
companion's stdin at real time). Where the wire between the sim and the companion has
to be seen message by message, :class:`Tap` relays the datagrams both ways and decodes
a copy (and injects the ground station's arm/disarm commands into the sim).

Every port is an ephemeral one on 127.0.0.1; every process is stopped (SIGTERM, then
SIGKILL) in teardown and every wait has a timeout.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from autopilot import FakeAutopilot, copter_heartbeat
from conftest import free_udp_port, stop_process, wait_for  # noqa: F401 (re-exported)

from mavlink_bridge import messages as mm
from mavlink_bridge.codec import Encoder, Framer
from sim.acoustics import render_recording, write_wav

ROOT = Path(__file__).resolve().parents[1]
FS_HZ = 44100
WALL_M = 0.4
#: Sensor fields of the default configuration (params/companion.toml).
MIN_CM, MAX_CM = 5, 150
FOV_RAD = math.radians(60.0)
SPINUP_S = 3.0
STALE_S = 0.5
START_TIMEOUT_S = 20.0
#: Seeds of this file's simulations (other test files use others).
SEED = 93000


# ------------------------------------------------------------------------ helpers




def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPANION_")}
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


class Proc:
    """A child process with stderr in a file; :meth:`stop` ends it for sure."""

    def __init__(self, argv: list[str], stderr_path: Path, stdin=subprocess.DEVNULL,
                 stdout=subprocess.DEVNULL):
        self.stderr_path = stderr_path
        self._stderr = open(stderr_path, "wb")
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdin=stdin, stdout=stdout,
                                     stderr=self._stderr, env=_env(), bufsize=0)

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout_s: float, count: int = 1) -> bool:
        return bool(wait_for(lambda: self.stderr().count(text) >= count, timeout_s, 0.05))

    def terminate(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout_s)

    def stop(self) -> None:
        stop_process(self.proc)
        for pipe in (self.proc.stdin, self.proc.stdout):
            if pipe is not None:
                try:
                    pipe.close()
                except OSError:
                    pass
        self._stderr.close()


@pytest.fixture
def procs(tmp_path):
    """``start("companion"|"sim", *args, stdin=, stdout=)`` -> Proc, stopped in teardown."""
    started: list[Proc] = []

    def start(kind: str, *args: str, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL) -> Proc:
        argv = [sys.executable, "-m", "companion", "run"] if kind == "companion" \
            else [sys.executable, "-m", "sim"]
        p = Proc(argv + [str(a) for a in args], tmp_path / f"{kind}-{len(started)}.stderr",
                 stdin=stdin, stdout=stdout)
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        p.stop()


def companion_with_sim(start, table_path, sim_args: list, companion_args: list = (),
                       tap: bool = False):
    """The sim's audio piped into the companion; the sim's link goes to the companion's
    udpin port, or through a :class:`Tap` when ``tap``. Returns (sim, companion, tap)."""
    port = free_udp_port()
    relay = Tap(port) if tap else None
    target = relay.port if relay else port
    sim = start("sim", "--link", f"udpout:127.0.0.1:{target}", "--audio-out", "-", "-q",
                *sim_args, stdout=subprocess.PIPE)
    comp = start("companion", "--link", f"udpin:127.0.0.1:{port}", "--audio", "stdin",
                 "--calibration", table_path, *companion_args, stdin=sim.proc.stdout)
    sim.proc.stdout.close()       # the companion holds the pipe now: EOF reaches it
    sim.proc.stdout = None
    return sim, comp, relay


def is_keepalive(ds: mm.DistanceSensor) -> bool:
    return ds.current_distance_cm > ds.max_distance_cm and ds.signal_quality == 1


def in_range(ds: mm.DistanceSensor) -> bool:
    return ds.min_distance_cm <= ds.current_distance_cm <= ds.max_distance_cm


def assert_keepalive(ds: mm.DistanceSensor) -> None:
    assert (ds.current_distance_cm, ds.min_distance_cm, ds.max_distance_cm, ds.signal_quality,
            ds.covariance_cm2, ds.type, ds.id) == (MAX_CM + 1, MIN_CM, MAX_CM, 1, 255, 1, 0), ds


def assert_reading(ds: mm.DistanceSensor, orientation: int = 0) -> None:
    assert abs(ds.current_distance_cm - WALL_M * 100) <= 1, ds
    assert (ds.min_distance_cm, ds.max_distance_cm, ds.type, ds.id, ds.orientation) == \
        (MIN_CM, MAX_CM, mm.MAV_DISTANCE_SENSOR_ULTRASOUND, 0, orientation), ds
    assert 0 < ds.covariance_cm2 <= 25, ds                 # std <= 5 cm, and known
    assert 2 <= ds.signal_quality <= 100, ds
    assert ds.horizontal_fov_rad == pytest.approx(FOV_RAD, rel=1e-6)
    assert ds.vertical_fov_rad == pytest.approx(FOV_RAD, rel=1e-6)


def assert_strictly_increasing_boot_ms(readings) -> None:
    ms = [ds.time_boot_ms for ds in readings]
    assert all(b > a for a, b in zip(ms, ms[1:])), \
        [(a, b) for a, b in zip(ms, ms[1:]) if b <= a][:5]


# ------------------------------------------------------------- test-side MAVLink


class Tap(threading.Thread):
    """UDP relay between the sim (which sends to :attr:`port`) and the companion's udpin
    port; decodes a copy of every datagram. ``rows`` are (t_s, "sim"|"companion",
    message, sysid, compid), "sim" meaning sent by the sim."""

    def __init__(self, companion_port: int):
        super().__init__(name="tap", daemon=True)
        self._sim_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sim_side.bind(("127.0.0.1", 0))
        self.port = self._sim_side.getsockname()[1]
        self._companion_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._companion_side.bind(("127.0.0.1", 0))
        self._companion = ("127.0.0.1", companion_port)
        self._sim_addr = None
        self._framers = {"sim": Framer(), "companion": Framer()}
        self._encoder = Encoder(255, 190)          # a ground station's ids
        self._rows: list = []
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self.start()

    def run(self) -> None:
        socks = [self._sim_side, self._companion_side]
        while not self._halt.is_set():
            ready, _, _ = select.select(socks, [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                now = time.monotonic()
                try:
                    if sock is self._sim_side:
                        self._sim_addr, origin = addr, "sim"
                        self._companion_side.sendto(data, self._companion)
                    else:
                        origin = "companion"
                        if self._sim_addr is not None:
                            self._sim_side.sendto(data, self._sim_addr)
                except OSError:
                    pass                  # a side not listening (yet, or any more)
                decoded = self._framers[origin].feed(data, True)
                with self._lock:
                    self._rows += [(now, origin, m, s, c) for m, s, c in decoded]

    def to_sim(self, message) -> None:
        """Inject ``message`` into the sim, as the ground station (255, 190)."""
        assert self._sim_addr is not None, "the sim has not sent anything yet"
        self._sim_side.sendto(self._encoder.encode(message), self._sim_addr)

    def rows(self, origin: str, kind=None, since_s: float = -math.inf) -> list:
        with self._lock:
            rows = list(self._rows)
        return [r for r in rows if r[1] == origin and r[0] >= since_s
                and (kind is None or isinstance(r[2], kind))]

    def command(self, command: int, *params: float, timeout_s: float = 5.0) -> int:
        """Send a COMMAND_LONG to the sim and return its ACK's result."""
        t0 = time.monotonic()
        self.to_sim(mm.CommandLong(1, 1, command, 0, tuple(float(p) for p in params)))
        ack = wait_for(lambda: [r for r in self.rows("sim", mm.CommandAck, t0)
                                if r[2].command == command and r[2].target_system == 255],
                       timeout_s)
        assert ack, f"no COMMAND_ACK for {command}"
        return ack[0][2].result

    def heartbeat_after(self, t0: float, armed: bool, timeout_s: float = 5.0) -> float:
        """Arrival time of the sim's first heartbeat after ``t0`` with this armed state."""
        hb = wait_for(lambda: [r for r in self.rows("sim", mm.Heartbeat, t0)
                               if r[2].armed == armed], timeout_s)
        assert hb, f"no {'armed' if armed else 'disarmed'} heartbeat from the sim"
        return hb[0][0]

    def distance_sensors(self, since_s: float = -math.inf) -> list:
        return [(r[0], r[2]) for r in self.rows("companion", mm.DistanceSensor, since_s)]

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        self._sim_side.close()
        self._companion_side.close()


class AudioFeeder(threading.Thread):
    """Writes int16 PCM into a pipe at ``speed`` times real time (catching up after the
    pipe blocked, as a capture tool would)."""

    def __init__(self, pipe, samples: np.ndarray, speed: float = 1.0, block: int = 1024):
        super().__init__(name="audio-feeder", daemon=True)
        self._pipe = pipe
        self._pcm = np.clip(np.round(samples * 32768.0), -32768, 32767).astype("<i2").tobytes()
        self._speed = speed
        self._block = block
        self._halt = threading.Event()
        self.start()

    def run(self) -> None:
        t0 = time.monotonic()
        step = 2 * self._block
        for pos in range(0, len(self._pcm), step):
            wait_s = t0 + pos / 2 / FS_HZ / self._speed - time.monotonic()
            if wait_s > 0 and self._halt.wait(wait_s):
                return
            try:
                self._pipe.write(self._pcm[pos:pos + step])
            except (BrokenPipeError, ValueError, OSError):
                return

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)


# ----------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def wall_audio() -> np.ndarray:
    """24 s of the sim's microphone at hover (throttle 0.5) with the wall at WALL_M."""
    return render_recording(FS_HZ, 24.0, 0.5, WALL_M, seed=SEED + 1)


@pytest.fixture(scope="module")
def wall_wavs(wall_audio, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("wavs")
    out = {"short": d / "wall_3s.wav", "long": d / "wall_10s.wav"}
    write_wav(out["short"], wall_audio[: 3 * FS_HZ], FS_HZ)
    write_wav(out["long"], wall_audio[: 10 * FS_HZ], FS_HZ)
    return out


class FakeRun:
    """What one scripted run against :class:`FakeAutopilot` produced (see ``fake_run``)."""


@pytest.fixture(scope="module")
def fake_run(table_44k_path, wall_audio, tmp_path_factory):
    """One companion process against a fake autopilot (system 3, armed, throttle 50 %),
    scripted: readings; a second autopilot (system 42) appears; 1 MB of garbage and
    truncated frames on the companion's port; VFR_HUD stops (stale throttle), then
    resumes; SIGTERM. Times are monotonic seconds of this process."""
    run = FakeRun()
    port = free_udp_port()
    stderr_path = tmp_path_factory.mktemp("fake-run") / "companion.stderr"
    ap = FakeAutopilot(port, system_id=3)
    intruder = FakeAutopilot(port, system_id=42, armed=False, throttle_pct=80)
    comp = Proc([sys.executable, "-m", "companion", "run", "--link", f"udpin:127.0.0.1:{port}",
                 "--audio", "stdin", "--calibration", str(table_44k_path)], stderr_path,
                stdin=subprocess.PIPE)
    feeder = AudioFeeder(comp.proc.stdin, wall_audio)
    ap.start()
    run.ap, run.intruder, run.comp = ap, intruder, comp
    try:
        run.t_start = time.monotonic()
        # The companion has learned its autopilot (it speaks with its system id, 3, not
        # the 1 it starts with): now another one shows up.
        run.first_heartbeat = wait_for(lambda: [r for r in ap.received(mm.Heartbeat)
                                                if r[2] == 3], START_TIMEOUT_S)
        intruder.start()
        run.t_intruder = time.monotonic()
        first = wait_for(lambda: [r for r in ap.received(mm.DistanceSensor) if in_range(r[1])],
                         START_TIMEOUT_S)
        run.t_first_reading = first[0][0] if first else None
        time.sleep(3.0)
        # Garbage: 1 MB of random bytes and truncated frames, ~0.5 s.
        run.t_garbage = time.monotonic()
        rng = np.random.default_rng(SEED + 2)
        encoder = Encoder(99, 1)
        frames = [encoder.encode(m) for m in (
            intruder.heartbeat(), mm.VfrHud(0.0, 0.0, 0, 90, 0.0, 0.0),
            mm.CommandLong(3, 1, mm.MAV_CMD_COMPONENT_ARM_DISARM, 0, (0.0,)),
            mm.DistanceSensor(1, 5, 150, 20, 1, 0, 0, 1))]
        sent = 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
            while sent < 1 << 20:
                if rng.random() < 0.2:
                    frame = frames[rng.integers(len(frames))]
                    data = frame[: rng.integers(1, len(frame))] + \
                        rng.bytes(int(rng.integers(0, 64)))
                else:
                    data = rng.bytes(int(rng.integers(1, 4096)))
                junk.sendto(data, ("127.0.0.1", port))
                sent += len(data)
                if rng.random() < 0.05:
                    time.sleep(0.01)
        run.garbage_bytes = sent
        run.t_garbage_end = time.monotonic()
        time.sleep(1.5)
        # Stale throttle: heartbeats go on (armed), VFR_HUD stops.
        run.t_last_vfr = ap.stop_vfr()
        time.sleep(3.0)
        run.t_resume = time.monotonic()
        ap.send_vfr = True
        back = wait_for(lambda: [r for r in ap.received(mm.DistanceSensor, run.t_resume)
                                 if in_range(r[1])], 10.0)
        run.t_back = back[0][0] if back else None
        time.sleep(2.2)
        run.alive_before_term = comp.proc.poll() is None
        run.t_term = time.monotonic()
        comp.proc.send_signal(signal.SIGTERM)
        try:
            run.exit_code = comp.proc.wait(10.0)
        except subprocess.TimeoutExpired:
            run.exit_code = None
        run.t_exit = time.monotonic()
        time.sleep(0.1)
        run.stderr = comp.stderr()
        yield run
    finally:
        feeder.close()
        comp.stop()
        for p in (ap, intruder):
            if p.is_alive() or p.ident is not None:
                p.close()
            else:
                p.link.close()


def ds_rows(run, since_s=-math.inf, until_s=math.inf):
    return [(t, ds) for t, ds, _, _ in run.ap.received(mm.DistanceSensor, since_s, until_s)]


# -------------------------------------------- DISTANCE_SENSOR, rate, time_boot_ms


def test_distance_sensor_fields_as_the_autopilot_decodes_them(fake_run):
    run = fake_run
    assert run.t_first_reading is not None, run.stderr
    rows = ds_rows(run, run.t_first_reading, run.t_garbage)
    assert len(rows) > 50
    for _, ds in rows:
        assert_reading(ds, orientation=0)
    # Sent from the learned system id (3) and component 191.
    assert {(s, c) for _, _, s, c in run.ap.received(mm.DistanceSensor)} == {(3, 191)}
    # The vehicle was armed when first heard: no keep-alives ever, only measurements.
    assert not [ds for _, ds in ds_rows(run) if not in_range(ds)]


def test_readings_at_20_hz_or_more_and_time_boot_ms_strictly_increasing(fake_run):
    run = fake_run
    t0 = run.t_first_reading + 0.5
    times = [t for t, _ in ds_rows(run, t0, run.t_garbage)]
    rate_hz = (len(times) - 1) / (times[-1] - times[0])
    assert rate_hz >= 20.0, rate_hz
    assert max(np.diff(times)) < 0.25                      # ArduPilot drops a sensor at 0.5 s
    assert_strictly_increasing_boot_ms([ds for _, ds in ds_rows(run)])


# ------------------------------------------------------------------- identity


def test_heartbeat_identity_at_1_hz_following_the_first_autopilot_only(fake_run):
    run = fake_run
    hbs = run.ap.received(mm.Heartbeat)
    assert len(hbs) >= 10
    # The companion speaks first as system 1; a heartbeat may leave before it has read
    # the autopilot's. After the first one as system 3, every one is system 3.
    ids = [(sysid, compid) for _, _, sysid, compid in hbs]
    first_own = ids.index((3, mm.MAV_COMP_ID_ONBOARD_COMPUTER))
    assert first_own <= 1, ids
    assert set(ids[:first_own]) <= {(1, mm.MAV_COMP_ID_ONBOARD_COMPUTER)}, ids
    assert set(ids[first_own:]) == {(3, mm.MAV_COMP_ID_ONBOARD_COMPUTER)}, ids
    for _, hb, _, _ in hbs:
        assert (hb.type, hb.autopilot) == (mm.MAV_TYPE_ONBOARD_CONTROLLER, mm.MAV_AUTOPILOT_INVALID)
        assert hb.system_status in (mm.MAV_STATE_BOOT, mm.MAV_STATE_ACTIVE, mm.MAV_STATE_CRITICAL)
    gaps = np.diff([t for t, *_ in hbs])
    assert 0.9 <= np.median(gaps) <= 1.15 and max(gaps) < 1.6, gaps
    # Healthy while measuring, before and after the second autopilot came.
    # (BOOT first while the audio has not come yet, on a loaded machine.)
    healthy = [hb.system_status for t, hb, *_ in hbs if t < run.t_last_vfr]
    assert mm.MAV_STATE_ACTIVE in healthy, healthy
    first_active = healthy.index(mm.MAV_STATE_ACTIVE)
    assert set(healthy[:first_active]) <= {mm.MAV_STATE_BOOT}, healthy
    assert set(healthy[first_active:]) == {mm.MAV_STATE_ACTIVE}, healthy
    # System 42 (disarmed, 80 % throttle) was ignored: readings went on, no keep-alive,
    # and every stream request went to system 3.
    after = ds_rows(run, run.t_intruder + 1.0, run.t_garbage)
    assert len(after) > 50 and all(in_range(ds) for _, ds in after)
    requests = [m for _, m, *_ in run.ap.received(mm.CommandLong)
                if m.command == mm.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert requests and {(m.target_system, m.target_component) for m in requests} == {(3, 1)}
    assert any(m.params[:2] == (mm.MSG_ID_VFR_HUD, 50000.0) for m in requests)
    texts = [m.text for _, m, *_ in run.ap.received(mm.StatusText)]
    assert any(t.startswith("ACW: started") for t in texts), texts


def test_configured_system_id_is_the_only_one_followed(procs, table_44k_path):
    port = free_udp_port()
    other = FakeAutopilot(port, system_id=3, armed=True)     # heard first, armed
    mine = FakeAutopilot(port, system_id=7, armed=False)
    try:
        comp = procs("companion", "--link", f"udpin:127.0.0.1:{port}", "--audio", "null",
                     "--calibration", table_44k_path, "--system-id", "7")
        other.start()
        time.sleep(0.3)
        mine.start()
        assert wait_for(lambda: len(other.received(mm.Heartbeat)) >= 3, START_TIMEOUT_S), comp.stderr()
        assert wait_for(lambda: [m for _, m, *_ in other.received(mm.CommandLong)], 5.0)
        rows = other.received()
        assert {(s, c) for _, _, s, c in rows} == {(7, 191)}
        requests = [m for _, m, *_ in other.received(mm.CommandLong)]
        assert {(m.command, m.target_system, m.target_component) for m in requests} == \
            {(mm.MAV_CMD_SET_MESSAGE_INTERVAL, 7, 1)}
        # ACTIVE, after BOOT while the audio source has not delivered yet (--audio null
        # starts at once, but a loaded machine may send a first heartbeat before).
        states = [m.system_status for _, m, *_ in other.received(mm.Heartbeat)]
        assert states[-1] == mm.MAV_STATE_ACTIVE, states
        assert set(states) <= {mm.MAV_STATE_BOOT, mm.MAV_STATE_ACTIVE}, states
        # System 7 is disarmed (system 3 armed): keep-alives go out.
        keepalives = [m for _, m, *_ in other.received(mm.DistanceSensor)]
        assert keepalives
        for ds in keepalives:
            assert_keepalive(ds)
        assert comp.proc.poll() is None
    finally:
        other.close()
        mine.close()


# ------------------------------------------------------------------- garbage


def test_garbage_and_truncated_frames_do_not_stop_the_readings(fake_run):
    run = fake_run
    assert run.garbage_bytes >= 1 << 20
    during = ds_rows(run, run.t_garbage, run.t_garbage_end + 1.5)
    times = [t for t, _ in during]
    assert len(times) >= 20 * (times[-1] - times[0]) and max(np.diff(times)) < 0.25
    for _, ds in during:
        assert_reading(ds)
    assert run.alive_before_term


# ----------------------------------------------------------------- stale throttle


def test_stale_throttle_stops_readings_makes_heartbeat_critical_and_says_why(fake_run):
    run = fake_run
    last = ds_rows(run, run.t_garbage, run.t_resume)[-1][0]
    assert last - run.t_last_vfr <= 0.65, last - run.t_last_vfr
    assert last - run.t_last_vfr >= STALE_S - 0.15               # not (much) before stale_s
    hbs = run.ap.received(mm.Heartbeat, run.t_last_vfr + 0.6, run.t_resume)
    assert hbs and all(hb.system_status == mm.MAV_STATE_CRITICAL for _, hb, *_ in hbs)
    texts = run.ap.received(mm.StatusText, run.t_last_vfr, run.t_resume)
    assert [m for _, m, *_ in texts if "throttle" in m.text and m.severity <= mm.MAV_SEVERITY_WARNING]
    # VFR_HUD again: readings resume, the heartbeat is healthy again, a STATUSTEXT says so.
    assert run.t_back is not None and run.t_back - run.t_resume < 5.0
    for _, ds in ds_rows(run, run.t_back, run.t_term):
        assert_reading(ds)
    hbs = run.ap.received(mm.Heartbeat, run.t_back + 0.1, run.t_term)
    assert hbs and hbs[-1][1].system_status == mm.MAV_STATE_ACTIVE
    texts = [m.text for _, m, *_ in run.ap.received(mm.StatusText, run.t_resume, run.t_term)]
    assert "ACW: throttle back" in texts, texts


# ------------------------------------------------------------------- SIGTERM


def test_sigterm_exits_0_with_a_final_stats_line(fake_run):
    run = fake_run
    assert run.exit_code == 0, run.stderr
    assert run.t_exit - run.t_term < 3.0
    last = run.stderr.strip().splitlines()[-1]
    assert "updates:" in last and "readings" in last and "heartbeats" in last, last
    assert "Traceback" not in run.stderr


# ------------------------------------------------------------- policy per state


def test_policy_disarmed_arming_disarming_through_the_sim(procs, table_44k_path):
    sim, comp, tap = companion_with_sim(procs, table_44k_path, [
        "--wall-m", WALL_M, "--speed", "2", "--duration", "60", "--seed", SEED + 10], tap=True)
    try:
        # Disarmed: keep-alives.
        assert wait_for(lambda: len(tap.distance_sensors()) >= 8, START_TIMEOUT_S), comp.stderr()
        t_cmd = time.monotonic()
        assert tap.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mm.MAV_RESULT_ACCEPTED
        t_armed = tap.heartbeat_after(t_cmd, armed=True)
        assert wait_for(lambda: len([d for _, d in tap.distance_sensors(t_armed) if in_range(d)]) >= 20,
                        15.0), comp.stderr()
        t_cmd = time.monotonic()
        assert tap.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mm.MAV_RESULT_ACCEPTED
        t_disarmed = tap.heartbeat_after(t_cmd, armed=False)
        assert wait_for(lambda: len([d for _, d in tap.distance_sensors(t_disarmed)
                                     if is_keepalive(d)]) >= 10, 10.0), comp.stderr()
        rows = tap.distance_sensors()
    finally:
        tap.close()
    before = [d for t, d in rows if t < t_armed]
    assert len(before) >= 8
    for ds in before:
        assert_keepalive(ds)
    # Armed: spinning-up keep-alives first, then only measurements.
    armed = [d for t, d in rows if t_armed <= t < t_disarmed]
    first = next(i for i, d in enumerate(armed) if in_range(d))
    assert first >= 1
    for ds in armed[:first]:
        assert_keepalive(ds)
    for ds in armed[first:]:
        assert_reading(ds)
    # Disarmed again: keep-alives (after the readings already on their way).
    after = [(t, d) for t, d in rows if t >= t_disarmed]
    k = next(i for i, (_, d) in enumerate(after) if not in_range(d))
    assert after[k][0] - t_disarmed < 0.5
    for _, ds in after[k:]:
        assert_keepalive(ds)
    assert_strictly_increasing_boot_ms([d for _, d in rows])
    assert {(r[3], r[4]) for r in tap.rows("companion")} == {(1, 191)}
    assert sim.terminate() == 0
    assert comp.proc.wait(10) == 0, comp.stderr()


def test_no_wall_means_silence_after_spin_up(procs, table_44k_path):
    sim, comp, tap = companion_with_sim(procs, table_44k_path, [
        "--duration", "60", "--seed", SEED + 20], tap=True)
    try:
        assert wait_for(lambda: len(tap.distance_sensors()) >= 5, START_TIMEOUT_S), comp.stderr()
        t_cmd = time.monotonic()
        assert tap.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mm.MAV_RESULT_ACCEPTED
        t_armed = tap.heartbeat_after(t_cmd, armed=True)
        time.sleep(SPINUP_S + 1.5)
        rows = tap.distance_sensors()
        heartbeats = tap.rows("companion", mm.Heartbeat, t_armed + SPINUP_S)
    finally:
        tap.close()
    assert not [d for _, d in rows if not is_keepalive(d)]     # never a made-up distance
    for _, ds in rows:
        assert_keepalive(ds)
    assert [d for t, d in rows if t > t_armed]                 # spinning up: keep-alives
    late = [t - t_armed for t, _ in rows if t > t_armed + SPINUP_S + 0.1]
    assert not late, late                                     # then silence
    assert heartbeats and all(r[2].system_status == mm.MAV_STATE_ACTIVE for r in heartbeats)
    assert "sensor: no confident estimate" in comp.stderr()
    assert sim.terminate() == 0


# ------------------------------------------------------------------- streams


def test_streams_requested_and_requested_again_after_a_reboot(procs, table_44k_path, tmp_path):
    report = tmp_path / "reboot.json"
    sim, comp, tap = companion_with_sim(procs, table_44k_path, [
        "--wall-m", WALL_M, "--arm", "--speed", "2", "--reboot-after", "10", "--duration", "60",
        "--report", report, "--seed", SEED + 30], tap=True)
    try:
        assert wait_for(lambda: len([d for _, d in tap.distance_sensors() if in_range(d)]) >= 10,
                        START_TIMEOUT_S), comp.stderr()
        # Healthy from the start (before the reboot): the sim was armed before its
        # throttle stream was requested, which is not a stale throttle. BOOT while the
        # sim's audio has not come yet (a loaded machine starts it late), then ACTIVE.
        states = [r[2].system_status for r in tap.rows("companion", mm.Heartbeat)]
        assert states and states[-1] == mm.MAV_STATE_ACTIVE, states
        first_active = states.index(mm.MAV_STATE_ACTIVE)
        assert set(states[:first_active]) <= {mm.MAV_STATE_BOOT}, states
        assert set(states[first_active:]) == {mm.MAV_STATE_ACTIVE}, states
        texts = [r[2].text for r in tap.rows("companion", mm.StatusText)]
        assert "ACW: armed" in texts and not [t for t in texts if "throttle" in t], texts
        t_back = tap.heartbeat_after(time.monotonic(), armed=False, timeout_s=15.0)
        requests = wait_for(lambda: [r for r in tap.rows("companion", mm.CommandLong, t_back)
                                     if r[2].params[0] == mm.MSG_ID_VFR_HUD], 10.0)
        assert requests, comp.stderr()
        # After the reboot the vehicle is disarmed: arm it again, readings come back.
        t_cmd = time.monotonic()
        assert tap.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mm.MAV_RESULT_ACCEPTED
        assert wait_for(lambda: len([d for _, d in tap.distance_sensors(t_cmd) if in_range(d)]) >= 10,
                        15.0), comp.stderr()
        for _, ds in tap.distance_sensors(t_cmd):
            if in_range(ds):
                assert_reading(ds)
    finally:
        tap.close()
    assert sim.terminate() == 0
    assert comp.proc.wait(10) == 0, comp.stderr()
    r = json.loads(report.read_text())
    assert len(r["reboots"]) == 1
    at_s, back_s = r["reboots"][0]["at_s"], r["reboots"][0]["back_at_s"]
    vfr = [q for q in r["interval_requests"] if q["message"] == "VFR_HUD"]
    assert all(q["interval_us"] == 50000 and q["from"] == [1, 191] for q in vfr)
    assert [q for q in vfr if q["t_s"] < at_s] and [q for q in vfr if q["t_s"] >= back_s], vfr
    assert r["message_intervals_us"]["VFR_HUD"] == 50000
    ds = r["distance_sensor"]
    assert ds["in_range"] >= 20 and ds["repeated_timestamp"] == 0


# ------------------------------------------------------------------ link loss


def test_link_loss_survived_and_readings_resume_with_a_new_autopilot(procs, table_44k_path,
                                                                     wall_wavs, tmp_path):
    port = free_udp_port()
    # On the ground (no take-off): the WAV's throttle is the hover's, not a climb's.
    sim_args = ["--link", f"udpout:127.0.0.1:{port}", "--arm", "--spin-up", "0", "-q",
                "--takeoff-m", "0"]
    comp = procs("companion", "--link", f"udpin:127.0.0.1:{port}", "--audio",
                 f"wav:{wall_wavs['long']}", "--calibration", table_44k_path)
    first = procs("sim", *sim_args, "--seed", SEED + 40)
    assert comp.wait_log("sensor: measuring", START_TIMEOUT_S), comp.stderr()
    pid = comp.proc.pid
    first.proc.kill()                                          # the autopilot dies
    first.proc.wait(5)
    assert comp.wait_log("autopilot lost", 6.0), comp.stderr()
    assert comp.proc.poll() is None
    report = tmp_path / "second.json"
    second = procs("sim", *sim_args, "--seed", SEED + 41, "--report", report)
    n_back = comp.stderr().count("estimate back")
    assert comp.wait_log("autopilot back", 8.0), comp.stderr()
    assert comp.wait_log("estimate back", 5.0, count=n_back + 1), comp.stderr()
    time.sleep(0.5)
    assert comp.proc.poll() is None and comp.proc.pid == pid
    assert second.terminate() == 0
    r = json.loads(report.read_text())
    assert any(q["message"] == "VFR_HUD" and q["interval_us"] == 50000 and q["from"] == [1, 191]
               for q in r["interval_requests"]), r["interval_requests"]
    ds = r["distance_sensor"]
    assert ds["in_range"] >= 5 and ds["out_of_range"] == 0 and ds["repeated_timestamp"] == 0
    last = ds["sensors"][0]["last"]
    assert abs(last["current_distance_cm"] - WALL_M * 100) <= 1 and last["signal_quality"] >= 2
    # The WAV ends: the companion stops by itself, cleanly.
    assert comp.proc.wait(15) == 0, comp.stderr()
    assert "Traceback" not in comp.stderr()


# ----------------------------------------------------------------- wav source


def test_wav_source_end_to_end_with_orientation_25(procs, table_44k_path, wall_wavs, tmp_path):
    port = free_udp_port()
    report = tmp_path / "wav.json"
    sim = procs("sim", "--link", f"udpout:127.0.0.1:{port}", "--arm", "--spin-up", "0", "-q",
                "--report", report, "--seed", SEED + 50, "--takeoff-m", "0")
    t0 = time.monotonic()
    comp = procs("companion", "--link", f"udpin:127.0.0.1:{port}", "--audio",
                 f"wav:{wall_wavs['short']}", "--calibration", table_44k_path,
                 "--orientation", "25")
    assert comp.proc.wait(20) == 0, comp.stderr()             # the end of the WAV ends it
    assert time.monotonic() - t0 >= 2.8                        # paced at real time
    assert "end of the audio" in comp.stderr() and "Traceback" not in comp.stderr()
    assert sim.terminate() == 0
    r = json.loads(report.read_text())["distance_sensor"]
    assert [(s["name"], s["orientation"]) for s in r["sensors"]] == [("RNGFND1", 25)]
    assert r["in_range"] >= 20 and r["repeated_timestamp"] == 0
    last = r["sensors"][0]["last"]
    assert abs(last["current_distance_cm"] - WALL_M * 100) <= 1
    assert (last["min_distance_cm"], last["max_distance_cm"], last["type"], last["id"]) == \
        (MIN_CM, MAX_CM, 1, 0)


# ------------------------------------------------------- the policy's edge cases


def test_policy_edges_arming_not_seen_and_no_keepalive_after_a_measurement():
    """Pure checks of the two edges the process tests above rely on."""
    from companion.process.config import CompanionConfig
    from companion.process.policy import SensorState, classify
    from companion.process.vehicle import VehicleState
    from mavlink_bridge.messages import Received

    sensor = CompanionConfig().sensor
    base = dict(autopilot_known=True, armed=True, since_armed_s=1.0, fault=None,
                estimate_distance_m=None, estimate_ready=False, config=sensor)
    assert classify(**base) is SensorState.SPINNING_UP
    assert classify(**base, measured_since_armed=True) is SensorState.NO_ESTIMATE

    def hb(armed):
        return Received(copter_heartbeat(armed), 1, 1, 0.0)

    v = VehicleState(CompanionConfig())
    v.on_message(hb(True), 10.0)            # first heard already armed: maybe flying
    assert v.armed and v.since_armed_s(10.5) is None
    v.on_message(hb(False), 11.0)
    v.on_message(hb(True), 12.0)            # an arming seen as it happens
    assert v.since_armed_s(12.5) == pytest.approx(0.5)


# -------------------------------------------------------------- start errors


START_ERRORS = {
    "malformed toml": (["--config", "{dir}/c.toml"], "[link\nurl = 1\n", ["c.toml", "not valid TOML"]),
    "unknown key": (["--config", "{dir}/c.toml"], "[sensor]\nrange_m = 2.0\n", ["sensor.range_m"]),
    "unknown section": (["--config", "{dir}/c.toml"], "[sonar]\nx = 1\n", ["[sonar]"]),
    "out of range": (["--config", "{dir}/c.toml"], "[sensor]\nmax_distance_m = 1000.0\n",
                     ["sensor.max_distance_m"]),
    "tracker setting out of range": (["--config", "{dir}/c.toml"],
                                     "[estimation]\nconfirm_weak_share = 2.0\n",
                                     ["estimator.confirm_weak_share"]),
    "cli out of range": (["--orientation", "200"], None, ["sensor.orientation"]),
    "missing table": (["--calibration", "{dir}/none.npz"], None, ["none.npz"]),
    "table of another rate": (["--calibration", "{t22}"], None, ["22050 Hz", "44100 Hz"]),
    "table of another taper": (["--config", "{dir}/c.toml"], "[estimation]\ntaper_alpha = 1.0\n",
                               ["taper_alpha = 0.75", "ask for 1", "calibrate again"]),
    "bad link url": (["--link", "udpin:127.0.0.1"], None, ["bad link URL"]),
    "unknown link scheme": (["--link", "carrier-pigeon:1"], None, ["bad link URL"]),
    "no such microphone": (["--audio", "mic:NoSuchDevice"], None, ["NoSuchDevice"]),
}


@pytest.mark.parametrize("case", list(START_ERRORS))
def test_start_errors_are_one_line_and_exit_2(case, table_44k_path, table_22k_single_path, tmp_path):
    args, toml, expected = START_ERRORS[case]
    if toml is not None:
        (tmp_path / "c.toml").write_text(toml)
    base = {"--link": f"udpin:127.0.0.1:{free_udp_port()}", "--audio": "null",
            "--calibration": str(table_44k_path)}
    args = [a.format(dir=tmp_path, t22=table_22k_single_path) for a in args]
    for key, value in zip(args[::2], args[1::2]):
        base[key] = value
    argv = [sys.executable, "-m", "companion", "run"] + [x for kv in base.items() for x in kv]
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=30, env=_env(),
                       stdin=subprocess.DEVNULL)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("companion: error: "), p.stderr
    for text in expected:
        assert text in lines[0], lines[0]
    assert p.stdout == ""
