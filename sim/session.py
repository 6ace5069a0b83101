"""``companion sim``: the whole system in closed loop on a laptop.

Three processes and real MAVLink over UDP, as on a vehicle:

* the simulated ArduCopter (``python -m sim``): vehicle dynamics, wind, and the
  microphone audio of the vehicle at its current distance and throttle, written to
  its stdout;
* the companion (``python -m companion run --audio stdin``), whose stdin is that audio;
* this process: the ground station and the MAVLink router between them (the role
  mavlink-router plays on a vehicle). It forwards every datagram between
  the autopilot and the companion, sends its own ``HEARTBEAT`` as a GCS, plays the
  scenario's ground-station actions (GUIDED, arm, ``MAV_CMD_USER_1``) at their times,
  and records what passes: the simulator's truth stream (``NAMED_VALUE_FLOAT``
  ``SIM_DIST``, ``SIM_HGT``), the companion's estimates (``ACW_DIST``) and
  ``DISTANCE_SENSOR`` (forward: the wall; orientation 25, downward: the floor), its
  velocity setpoints, the status texts and mode changes.

The simulated vehicle starts on the ground and flies above a floor (reflection 0.6);
the scenario takes it to 1 m and changes its height (:mod:`sim.scenario`). Before the
run the session calibrates the simulated vehicle's free-field table as a user would:
the noise of the same simulated propellers with no wall, hovering high in an open
space (the floor :data:`CALIBRATION_FLOOR_M` below), at the throttles around hover.
The companion is asked for its floor readings (``sensor.report_floor = true``, see
:data:`REPORT_FLOOR`). After the run it writes ``run.csv`` (one row per truth sample),
``events.csv``, ``metrics.json`` and ``run.png`` into the output directory, with the
logs of both processes, and prints the metrics against the targets (the floor's have
no target yet). ``run.csv`` has ``true_height_m`` (``SIM_HGT``) and ``floor_m`` (the
companion's latest floor estimate, ``NAMED_VALUE_FLOAT`` ``ACW_FLOOR`` at full
resolution, no older than 0.15 s; empty when none, like the other columns); its
downward ``DISTANCE_SENSOR`` readings are kept apart (``Log.floor_readings``). All times are the autopilot's (simulated) seconds, so a run at
``--speed 3`` gives the same figures as one in real time.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from companion.errors import UserError
from mavlink_bridge.messages import (COPTER_MODE_BY_NAME, COPTER_MODE_GUIDED, COPTER_MODES,
                                     MAV_COMP_ID_ONBOARD_COMPUTER, MAV_SENSOR_ROTATION_PITCH_270, Received)
from sim.autopilot_config import MIC_GROUND_HEIGHT_M
from sim.scenario import FLOOR_READING_MAX_AGE_S, SCENARIOS, Metrics, Scenario, metrics

log = logging.getLogger(__name__)

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190
AUTOPILOT = (1, 1)
COMPANION_COMPONENT_ID = MAV_COMP_ID_ONBOARD_COMPUTER
TABLE_DUTIES = (0.40, 0.45, 0.50, 0.55, 0.60)
TABLE_SECONDS = 4.0
#: The free-field table is recorded hovering this high above the floor, m.
CALIBRATION_FLOOR_M = 3.0
#: Ask the companion for its downward floor readings (``sensor.report_floor = true``):
#: a second DISTANCE_SENSOR, orientation 25, id ``sensor.id + 1``. Only set when the
#: companion's configuration has that key (an older companion refuses unknown keys);
#: ``--set sensor.report_floor=false`` turns it off for a run.
REPORT_FLOOR = True
#: A refused or unanswered ground-station command is sent again this often, s (sim).
RETRY_S = 0.5
#: ... for at most this long, s (sim).
RETRY_FOR_S = 6.0


@dataclass
class _Pending:
    action: object
    label: str
    target: tuple[int, int]
    message: object
    first_s: float
    next_s: float
    done: bool = False


@dataclass
class RunLog:
    """What the ground station saw, in the autopilot's time (s)."""

    truth: list = field(default_factory=list)          # (t, distance, vx, wind, height)
    heights: list = field(default_factory=list)        # (t, true microphone height) SIM_HGT
    estimates: list = field(default_factory=list)      # (t, distance) ACW_DIST
    readings: list = field(default_factory=list)       # (t, DISTANCE_SENSOR cm, quality): the wall
    floor: list = field(default_factory=list)          # (t, floor m) ACW_FLOOR
    #: (t, current, min, max cm): the companion's downward DISTANCE_SENSOR (orientation 25)
    floor_readings: list = field(default_factory=list)
    setpoints: list = field(default_factory=list)      # (t, vx toward the wall)
    throttle: list = field(default_factory=list)       # (t, duty)
    events: list = field(default_factory=list)         # (t, kind, detail)
    set_distance: list = field(default_factory=list)   # (t, set distance or nan)


class Router:
    """UDP relay between the autopilot and the companion plus a ground station.

    The autopilot sends to our first port (``udpout:``, as ArduPilot SITL or a serial
    bridge would); the companion listens on its own port (``udpin:``, its default) and
    we send to it, as ``mavproxy.py --out udpout:127.0.0.1:14550`` does. Datagrams are
    forwarded untouched (the real bytes); a copy is decoded for the log.
    """

    def __init__(self):
        from mavlink_bridge.codec import Encoder, Framer

        self.ap_sock = self._bind()
        self.co_sock = self._bind()
        self.ap_addr = None
        self.co_addr = ("127.0.0.1", _free_udp_port())
        self._ap_framer = Framer()
        self._co_framer = Framer()
        self.encoder = Encoder(GCS_SYSTEM_ID, GCS_COMPONENT_ID)
        self.forwarded = {"autopilot": 0, "companion": 0}

    @staticmethod
    def _bind() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    @property
    def ap_port(self) -> int:
        return self.ap_sock.getsockname()[1]

    @property
    def co_port(self) -> int:
        """The companion's own (udpin) port."""
        return self.co_addr[1]

    def poll(self, timeout_s: float) -> list[tuple[str, object]]:
        """Forward what arrived; returns ``[("autopilot"|"companion", Received), ...]``."""
        ready, _, _ = select.select([self.ap_sock, self.co_sock], [], [], timeout_s)
        out = []
        for sock in ready:
            while True:
                try:
                    data, addr = sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                if sock is self.ap_sock:
                    self.ap_addr = addr
                    self._forward(self.co_sock, self.co_addr, data)
                    self.forwarded["autopilot"] += 1
                    side, framer = "autopilot", self._ap_framer
                else:
                    self._forward(self.ap_sock, self.ap_addr, data)
                    self.forwarded["companion"] += 1
                    side, framer = "companion", self._co_framer
                now = time.monotonic()
                out += [(side, Received(msg, sys_id, comp_id, now))
                        for msg, sys_id, comp_id in framer.feed(data, True)]
        return out

    @staticmethod
    def _forward(sock, addr, data: bytes) -> None:
        if addr is not None:
            try:
                sock.sendto(data, addr)
            except OSError as exc:
                log.debug("forward failed: %s", exc)

    def send(self, message, to: str) -> None:
        """Send one of our own (GCS) messages to "autopilot", "companion" or "both"."""
        frame = self.encoder.encode(message)
        if to in ("autopilot", "both"):
            self._forward(self.ap_sock, self.ap_addr, frame)
        if to in ("companion", "both"):
            self._forward(self.co_sock, self.co_addr, frame)

    def close(self) -> None:
        self.ap_sock.close()
        self.co_sock.close()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------ set-up


def calibrate(out_dir: Path, sample_rate_hz: int, seed: int) -> Path:
    """The simulated vehicle's free-field table (the same simulated propellers and
    microphone as ``python -m sim``, no wall, hovering high in an open space: the
    floor :data:`CALIBRATION_FLOOR_M` below), written to ``out_dir/table.npz``."""
    from companion.estimation.calibrate import build_table
    from sim.acoustics import Geometry, render_recording

    geometry = Geometry(floor_height_m=CALIBRATION_FLOOR_M)
    recordings = {d: render_recording(sample_rate_hz, TABLE_SECONDS, d, None, geometry=geometry,
                                      seed=seed + 50 + i)
                  for i, d in enumerate(TABLE_DUTIES)}
    # Simulated free field is stationary: a few seconds per row are enough here (the
    # calibration's advice of 10-30 s is for real recordings).
    calib_log = logging.getLogger("companion.estimation.calibrate")
    level = calib_log.level
    calib_log.setLevel(logging.ERROR)
    try:
        table = build_table(recordings, sample_rate_hz)
    finally:
        calib_log.setLevel(level)
    path = out_dir / "table.npz"
    table.save(path)
    return path


def companion_config(out_dir: Path, table_path: Path, sample_rate_hz: int, co_port: int,
                     settings: dict | None = None) -> Path:
    """The companion's TOML file for the run (PARAM_SETs from a GCS are saved here).

    ``settings`` ({section: {key: value text}}) come from ``--set SECTION.KEY=VALUE``.
    """
    # TOML value texts, so that --set values (already TOML) go in as they are.
    sections = {
        "link": {"url": f'"udpin:127.0.0.1:{co_port}"'},
        "audio": {"source": '"stdin"', "sample_rate_hz": str(sample_rate_hz)},
        "throttle": {"source": '"servo_output_raw"'},
        "estimation": {"calibration": f'"{table_path.as_posix()}"', "window_s": "0.25"},
        "logging": {"named_values": "true"},
        "wallhold": {"engage": "false"},
    }
    if REPORT_FLOOR and companion_knows("sensor", "report_floor"):
        sections.setdefault("sensor", {})["report_floor"] = "true"
    for section, values in (settings or {}).items():
        sections.setdefault(section, {}).update(values)
    path = out_dir / "companion.toml"
    path.write_text("# companion sim: the companion's configuration for this run\n" + "".join(
        f"\n[{name}]\n" + "".join(f"{k} = {v}\n" for k, v in values.items())
        for name, values in sections.items()))
    from companion.process.config import load_config
    load_config(path)           # a bad --set is a one-line error now, not a dead companion
    return path


def companion_knows(section: str, key: str) -> bool:
    """Whether the companion's configuration has ``[section] key`` (it refuses unknown keys)."""
    import dataclasses

    from companion.process.config import CompanionConfig

    fields = {f.name: f for f in dataclasses.fields(CompanionConfig)}
    if section not in fields:
        return False
    default = CompanionConfig()
    sub = getattr(default, section, None)
    return dataclasses.is_dataclass(sub) and key in {f.name for f in dataclasses.fields(sub)}


def parse_settings(items) -> dict:
    """``["wallhold.kp_1_s=4", ...]`` -> ``{"wallhold": {"kp_1_s": "4"}}`` (TOML values;
    a bare word that is no TOML value, ``wallhold.controller=paper``, is a string)."""
    import json
    import tomllib

    out: dict = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        value = value.strip()
        if not sep or not dot or not section or not name or not value:
            raise UserError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. wallhold.kp_1_s=4")
        try:
            tomllib.loads(f"v = {value}")
        except tomllib.TOMLDecodeError:
            value = json.dumps(value)          # a TOML basic string
        out.setdefault(section, {})[name] = value
    return out


# ------------------------------------------------------------------------ run


class Session:
    """One closed-loop run. See the module docstring."""

    def __init__(self, scenario: Scenario, out_dir: Path, *, speed: float, sample_rate_hz: int,
                 seed: int, progress=None, floor_reflection: float | None = None,
                 record: bool = False):
        self.scenario = scenario
        self.floor_reflection = floor_reflection
        #: Whether the companion records its session (``companion run --record``) into
        #: ``out_dir / "session"``, for ``companion replay``.
        self.record = record
        self.out_dir = out_dir
        self.speed = speed
        self.sample_rate_hz = sample_rate_hz
        self.seed = seed
        self.progress = progress
        self.log = RunLog()
        self.router = Router()
        self._t_ref: tuple[float, float] | None = None      # (autopilot s, monotonic s)
        self._start_wall = time.monotonic()
        self._pending: list[_Pending] = []
        self._actions = list(scenario.ground_actions())
        self._mode: int | None = None
        self._set_m = math.nan
        self._last = {"true": math.nan, "est": math.nan, "cmd": math.nan, "text": ""}
        self._next_heartbeat_s = 0.0
        self._procs: list[subprocess.Popen] = []

    # -- time ------------------------------------------------------------------
    def now_s(self) -> float:
        """The autopilot's time: its last time_boot_ms plus what passed since, s."""
        wall = time.monotonic()
        if self._t_ref is None:
            return 0.0          # the scenario starts with the autopilot's clock
        t_ap, t_wall = self._t_ref
        return t_ap + (wall - t_wall) * self.speed

    def _boot_time(self, time_boot_ms: int) -> None:
        self._t_ref = (time_boot_ms / 1000.0, time.monotonic())

    # -- processes -------------------------------------------------------------
    def start(self, table_path: Path, config_path: Path) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1")
        sc = self.scenario
        sim_argv = [sys.executable, "-m", "sim", "--link", f"udpout:127.0.0.1:{self.router.ap_port}",
                    "--audio-out", "-", "--speed", f"{self.speed:g}",
                    "--duration", f"{sc.duration_s + 2.0:g}", "--truth",
                    "--sample-rate", str(self.sample_rate_hz), "--seed", str(self.seed),
                    "--report", str(self.out_dir / "sim-report.json"), *sc.sim_args()]
        if self.floor_reflection is not None:
            sim_argv += ["--floor-reflection", f"{self.floor_reflection:g}"]
        comp_argv = [sys.executable, "-m", "companion", "run", "--config", str(config_path),
                     "--time-scale", f"{self.speed:g}"]
        if self.record:
            session_dir = self.out_dir / "session"
            if (session_dir / "session.json").is_file():
                # The last run's recording, like run.csv: replaced (companion run
                # --record wants a new or empty directory).
                shutil.rmtree(session_dir)
            comp_argv += ["--record", str(session_dir)]
        self._sim_err = open(self.out_dir / "sim.log", "wb")
        self._comp_err = open(self.out_dir / "companion.log", "wb")
        sim = subprocess.Popen(sim_argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                               stderr=self._sim_err, env=env)
        self._procs.append(sim)
        comp = subprocess.Popen(comp_argv, stdin=sim.stdout, stdout=subprocess.DEVNULL,
                                stderr=self._comp_err, env=env)
        sim.stdout.close()          # the companion holds the pipe now
        self._procs.append(comp)
        self.sim, self.comp = sim, comp
        log.info("simulated autopilot pid %d, companion pid %d", sim.pid, comp.pid)

    def stop(self) -> None:
        for p in reversed(self._procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for p in self._procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.router.close()
        self._sim_err.close()
        self._comp_err.close()

    # -- the loop ----------------------------------------------------------------
    def run(self) -> None:
        end_s = self.scenario.duration_s
        next_progress = 0.0
        while True:
            now = self.now_s()
            if now >= end_s:
                break
            if self._t_ref is None and time.monotonic() - self._start_wall > 30.0:
                raise UserError("no message from the simulated autopilot in 30 s; see "
                                f"{self.out_dir / 'sim.log'}")
            for p, name in ((self.sim, "simulated autopilot"), (self.comp, "companion")):
                if p.poll() is not None:
                    raise UserError(f"the {name} stopped early (exit status {p.returncode}); "
                                    f"see {self.out_dir / ('sim.log' if p is self.sim else 'companion.log')}")
            for side, rx in self.router.poll(0.01):
                self._on_message(side, rx)
            now = self.now_s()
            self._ground_station(now)
            if self.progress is not None and time.monotonic() >= next_progress:
                next_progress = time.monotonic() + 0.2
                self.progress(now, end_s, self._last, self._set_m)

    def _on_message(self, side: str, rx) -> None:
        msg = rx.message
        name = type(msg).__name__
        lg = self.log
        if side == "autopilot":
            if hasattr(msg, "time_boot_ms") and name in ("NamedValueFloat", "LocalPositionNed",
                                                         "SystemTime", "Attitude"):
                self._boot_time(msg.time_boot_ms)
            now = self.now_s()
            if name == "NamedValueFloat":
                t = msg.time_boot_ms / 1000.0
                if msg.name == "SIM_DIST":
                    lg.truth.append([t, msg.value, math.nan, math.nan, math.nan])
                    lg.set_distance.append((t, self._set_m))
                    self._last["true"] = msg.value
                elif msg.name == "SIM_VX" and lg.truth and lg.truth[-1][0] == t:
                    lg.truth[-1][2] = msg.value
                elif msg.name == "SIM_WIND" and lg.truth and lg.truth[-1][0] == t:
                    lg.truth[-1][3] = msg.value
                elif msg.name == "SIM_HGT":
                    lg.heights.append((t, msg.value))
                    if lg.truth and lg.truth[-1][0] == t:
                        lg.truth[-1][4] = msg.value
            elif name == "Heartbeat" and (rx.system_id, rx.component_id) == AUTOPILOT:
                if msg.custom_mode != self._mode:
                    if self._mode is not None:
                        lg.events.append((now, "mode_seen", COPTER_MODES.get(msg.custom_mode, f"mode {msg.custom_mode}")))
                    self._mode = msg.custom_mode
            elif name == "ServoOutputRaw":
                pwm = [p for p in msg.servo_raw_us[:4] if p > 0]
                if pwm:
                    lg.throttle.append((now, (sum(pwm) / len(pwm) - 1000.0) / 1000.0))
            elif name == "StatusText":
                lg.events.append((now, "statustext", f"autopilot: {msg.text}"))
            elif name == "CommandAck":
                self._on_ack(now, msg, AUTOPILOT)
            return
        now = self.now_s()
        if name == "NamedValueFloat" and msg.name == "ACW_DIST":
            lg.estimates.append((now, msg.value))
            self._last["est"] = msg.value
        elif name == "NamedValueFloat" and msg.name == "ACW_FLOOR":
            # The floor estimate at full resolution (DISTANCE_SENSOR has 1 cm steps).
            lg.floor.append((now, msg.value))
        elif name == "DistanceSensor":
            if msg.orientation == MAV_SENSOR_ROTATION_PITCH_270:
                lg.floor_readings.append((now, msg.current_distance_cm, msg.min_distance_cm,
                                          msg.max_distance_cm))
            else:
                lg.readings.append((now, msg.current_distance_cm, msg.signal_quality))
        elif name == "SetPositionTargetLocalNed":
            lg.setpoints.append((now, msg.vx_m_s))
            self._last["cmd"] = msg.vx_m_s
        elif name == "StatusText":
            lg.events.append((now, "statustext", msg.text))
            self._last["text"] = msg.text
        elif name == "CommandAck":
            self._on_ack(now, msg, (rx.system_id, rx.component_id))

    def _on_ack(self, now: float, ack, sender) -> None:
        from mavlink_bridge import messages as m

        for p in self._pending:
            if p.done or p.target != sender or p.message.command != ack.command:
                continue
            if ack.result == m.MAV_RESULT_ACCEPTED:
                p.done = True
                self.log.events.append((now, "ack", p.label))
                if p.action.kind in ("engage", "set"):
                    self._set_m = float(p.action.value)
                elif p.action.kind == "disengage":
                    self._set_m = math.nan
            else:
                self.log.events.append((now, "refused", f"{p.label} (result {ack.result})"))
            break

    def _ground_station(self, now: float) -> None:
        from mavlink_bridge import messages as m

        if now >= self._next_heartbeat_s and self.router.ap_addr is not None:
            self._next_heartbeat_s = now + 1.0
            self.router.send(m.Heartbeat(type=m.MAV_TYPE_GCS, autopilot=m.MAV_AUTOPILOT_INVALID,
                                         base_mode=0, custom_mode=0,
                                         system_status=m.MAV_STATE_ACTIVE), "both")
        while self._actions and self._actions[0].t_s <= now:
            a = self._actions.pop(0)
            msg, target, label = self._command_for(a)
            self._pending.append(_Pending(a, label, target, msg, now, now))
            self.log.events.append((now, "action", label))
        if self._set_m == self._set_m and self._mode != COPTER_MODE_GUIDED:
            self._set_m = math.nan          # the companion disengaged with the mode change
        for p in self._pending:
            if p.done or now < p.next_s:
                continue
            if now - p.first_s > RETRY_FOR_S:
                p.done = True
                self.log.events.append((now, "gave up", p.label))
                continue
            p.next_s = now + RETRY_S
            to = "autopilot" if p.target == AUTOPILOT else "companion"
            self.router.send(p.message, to)

    @staticmethod
    def _command_for(a):
        from mavlink_bridge import messages as m

        if a.kind == "mode":
            mode = COPTER_MODE_BY_NAME[str(a.value)]
            return (m.CommandLong(target_system=1, target_component=1,
                                  command=m.MAV_CMD_DO_SET_MODE,
                                  params=(1.0, float(mode), 0, 0, 0, 0, 0)), AUTOPILOT,
                    f"mode {a.value}")
        if a.kind == "arm":
            return (m.CommandLong(target_system=1, target_component=1,
                                  command=m.MAV_CMD_COMPONENT_ARM_DISARM,
                                  params=(1.0, 0, 0, 0, 0, 0, 0)), AUTOPILOT, "arm")
        enable = 0.0 if a.kind == "disengage" else 1.0
        distance = 0.0 if a.value is None else float(a.value)
        label = f"{a.kind} {distance:g}" if a.kind != "disengage" else "disengage"
        return (m.CommandLong(target_system=1, target_component=COMPANION_COMPONENT_ID,
                              command=m.MAV_CMD_USER_1,
                              params=(enable, distance, 0, 0, 0, 0, 0)),
                (1, COMPANION_COMPONENT_ID), label)


# ------------------------------------------------------------------------ outputs


def _arrays(lg: RunLog):
    def arr(rows, cols):
        return np.asarray(rows, dtype=float).reshape(-1, cols)
    return (arr(lg.truth, 5), arr(lg.estimates, 2), arr(lg.setpoints, 2), arr(lg.throttle, 2),
            arr(lg.set_distance, 2))


def _latest(t: np.ndarray, series: np.ndarray, max_age_s: float) -> np.ndarray:
    """For each time in ``t``, the latest value of ``series`` (rows t, v) no older
    than ``max_age_s`` (NaN otherwise)."""
    out = np.full(t.shape, np.nan)
    if series.size == 0:
        return out
    idx = np.searchsorted(series[:, 0], t, side="right") - 1
    ok = idx >= 0
    age = np.where(ok, t - series[np.maximum(idx, 0), 0], np.inf)
    fresh = ok & (age <= max_age_s)
    out[fresh] = series[idx[fresh], 1]
    return out


def write_outputs(session: Session, out_dir: Path, plot: bool) -> Metrics:
    lg = session.log
    truth, est, sp, thr, setd = _arrays(lg)
    heights = np.asarray(lg.heights, dtype=float).reshape(-1, 2)
    floor = np.asarray(lg.floor, dtype=float).reshape(-1, 2)
    t = truth[:, 0]
    est_at = _latest(t, est, 0.15)
    cmd_at = _latest(t, sp, 0.15)
    thr_at = _latest(t, thr, 0.5)
    floor_at = _latest(t, floor, FLOOR_READING_MAX_AGE_S)
    with open(out_dir / "run.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "true_distance_m", "estimate_m", "set_distance_m",
                    "commanded_velocity_m_s", "vehicle_velocity_m_s", "wind_m_s", "throttle",
                    "true_height_m", "floor_m"])
        for i in range(t.size):
            w.writerow([f"{t[i]:.3f}", _fmt(truth[i, 1]), _fmt(est_at[i]), _fmt(setd[i, 1]),
                        _fmt(cmd_at[i]), _fmt(truth[i, 2]), _fmt(truth[i, 3]), _fmt(thr_at[i]),
                        _fmt(truth[i, 4]), _fmt(floor_at[i])])
    with open(out_dir / "events.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "kind", "detail"])
        for ts, kind, detail in lg.events:
            w.writerow([f"{ts:.3f}", kind, detail])
    result = metrics(session.scenario, truth[:, :2], sp, lg.events, estimates=est, heights=heights,
                     floor=floor, ground_height_m=MIC_GROUND_HEIGHT_M)
    (out_dir / "metrics.json").write_text(json.dumps(
        {"scenario": session.scenario.name, "speed": session.speed, **asdict(result)},
        indent=2, allow_nan=True) + "\n")
    if plot:
        from companion.process.plots import plot_closed_loop
        spans = [(a.t_s, a.t_s + a.duration_s, f"gust {a.value:g} m/s")
                 for a in session.scenario.of_kind("gust")]
        spans += [(a.t_s, a.t_s + a.duration_s, "noise at the mic")
                  for a in session.scenario.of_kind("mic_noise")]
        plot_closed_loop(out_dir / "run.png", t, truth[:, 1], est_at, setd[:, 1], cmd_at,
                         thr_at, lg.events, spans=spans, title=f"companion sim: {session.scenario.name} — "
                                                  f"{session.scenario.description}",
                         true_height_m=truth[:, 4], floor_m=floor_at)
    return result


def _fmt(v: float) -> str:
    return "" if not np.isfinite(v) else f"{v:.4f}"


# ------------------------------------------------------------------------ CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=sorted(SCENARIOS), default="tour",
                   help="tour (default): the issue's scenario; bench: the targets; "
                        "hold: 30 s of hold")
    p.add_argument("--speed", type=float, default=2.0,
                   help="simulated seconds per second (default 2; 1 = real time)")
    p.add_argument("--duration", type=float, default=None, help="stop after this long (sim s)")
    p.add_argument("--out", default="companion-sim", metavar="DIR",
                   help="where the CSV, plot, metrics and logs go (default ./companion-sim)")
    p.add_argument("--sample-rate", type=int, default=44100)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-plot", action="store_true", help="skip the PNG (no matplotlib needed)")
    p.add_argument("--floor-reflection", type=float, default=None, metavar="R",
                   help="reflection coefficient of the floor the vehicle flies above (default 0.6; "
                        "0 = no floor, as before the simulator had one)")
    p.add_argument("--record", action="store_true",
                   help="the companion records what its estimator saw into DIR/session "
                        "(`companion replay DIR/session` runs it again offline)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="a companion setting for the run, e.g. wallhold.kp_1_s=6 or "
                        "estimation.window_s=0.5 (TOML values; repeat)")


def cmd_sim(args) -> int:
    from dataclasses import replace

    scenario = SCENARIOS[args.scenario]
    if args.duration is not None:
        if not 5.0 <= args.duration <= 7200.0:
            raise UserError(f"--duration {args.duration:g} is out of range (5 to 7200 s)")
        scenario = replace(scenario, duration_s=args.duration)
    if not 0.25 <= args.speed <= 20.0:
        raise UserError(f"--speed {args.speed:g} is out of range (0.25 to 20)")
    if args.sample_rate not in (22050, 32000, 44100, 48000):
        raise UserError(f"--sample-rate {args.sample_rate}: use 22050, 32000, 44100 or 48000")
    floor_reflection = getattr(args, "floor_reflection", None)
    if floor_reflection is not None and not -1.0 <= floor_reflection <= 1.0:
        raise UserError(f"--floor-reflection {floor_reflection:g} is out of range (-1 to 1)")
    plot = not args.no_plot
    if plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            plot = False
            sys.stderr.write("companion sim: no matplotlib, so no run.png "
                             "(pip install 'acoustic-wall-companion[plot]')\n")
    out_dir = Path(args.out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out_dir}: cannot create the output directory ({exc.strerror or exc})") \
            from exc
    out = sys.stdout
    tty = out.isatty()
    t0 = time.perf_counter()
    out.write(f"companion sim: {scenario.name} — {scenario.description}\n")
    out.write(f"1. calibrating the simulated vehicle's free-field table "
              f"({len(TABLE_DUTIES)} throttles x {TABLE_SECONDS:g} s, {args.sample_rate} Hz) ... ")
    out.flush()
    table_path = calibrate(out_dir, args.sample_rate, args.seed)
    out.write(f"{time.perf_counter() - t0:.1f} s\n")
    session = Session(scenario, out_dir, speed=args.speed, sample_rate_hz=args.sample_rate,
                      seed=args.seed, progress=_progress_printer(out, tty), floor_reflection=floor_reflection,
                      record=bool(getattr(args, "record", False)))
    config_path = companion_config(out_dir, table_path, args.sample_rate, session.router.co_port,
                                   parse_settings(args.set))
    out.write(f"2. simulated ArduCopter + companion over UDP, {scenario.duration_s:g} s at "
              f"{args.speed:g}x (logs: {out_dir}/sim.log, {out_dir}/companion.log)\n")
    stopped = []

    def on_signal(signum, frame):
        stopped.append(signum)
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_signal)
    session.start(table_path, config_path)
    try:
        session.run()
    except KeyboardInterrupt:
        out.write("\ninterrupted: writing what was recorded\n")
    finally:
        signal.signal(signal.SIGTERM, old)
        session.stop()
    if tty:
        out.write("\n")
    result = write_outputs(session, out_dir, plot)
    out.write(f"3. wrote {out_dir}/run.csv, events.csv, metrics.json"
              f"{', run.png' if plot else ''}\n")
    stop_limit, zero_limit = _lost_limits(config_path)
    out.write("4. metrics (simulated time):\n")
    rows = result.rows(stop_limit, zero_limit)
    width = max(len(r[0]) for r in rows)
    for name, measured, target, met in rows:
        if measured == "-":
            continue
        if met is None:
            out.write(f"   {name:<{width}s}  {measured:>10s}  (no target)\n")
            continue
        mark = "met" if met else "MISSED"
        out.write(f"   {name:<{width}s}  {measured:>10s}  (target {target}) {mark}\n")
    out.write(f"done in {time.perf_counter() - t0:.1f} s\n")
    return 130 if stopped else 0


def _lost_limits(config_path: Path) -> tuple[float, float]:
    """(setpoints stopped, zero velocity) limits of a lost estimate for the run's
    configuration (:func:`sim.scenario.lost_limits`)."""
    from companion.process.config import load_config
    from sim.scenario import lost_limits
    zero_s, stop_s = lost_limits(load_config(config_path).wallhold)
    return stop_s, zero_s


def _progress_printer(out, tty: bool):
    state = {"next_line_s": 0.0}

    def show(now_s, end_s, last, set_m):
        def f(v, spec):
            return "  -  " if not (isinstance(v, float) and math.isfinite(v)) else format(v, spec)
        line = (f"   t {now_s:5.1f}/{end_s:g} s | true {f(last['true'], '.3f')} m | "
                f"estimate {f(last['est'], '.3f')} m | set {f(set_m, '.2f')} m | "
                f"cmd {f(last['cmd'], '+.2f')} m/s | {last['text'][:34]}")
        if tty:
            out.write("\r" + line.ljust(118)[:118])
            out.flush()
        elif now_s >= state["next_line_s"]:
            state["next_line_s"] = now_s + 5.0
            out.write(line + "\n")
            out.flush()
    return show
