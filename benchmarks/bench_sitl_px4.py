"""Wall-hold against a real autopilot: PX4 SITL with its built-in SIH simulator.

    PX4_SITL_BUILD=/path/to/PX4-Autopilot/build/px4_sitl_default \\
        nice -n 10 python benchmarks/bench_sitl_px4.py [--runs 3] [--keep DIR] [--dropout-s S]

Not a CI test: it needs a PX4 SITL build directory of your own (built from PX4's sources
as PX4 documents it; its SIH simulator needs no Gazebo), which this repository neither
ships nor builds. Without ``PX4_SITL_BUILD`` (or without ``bin/px4`` in it) it says so in
one line and exits 0. ``PX4_INSTANCE`` (default 0) is PX4's ``-i``: every port below moves by it,
and PX4's ``MAV_SYS_ID`` becomes instance + 1 (so ``PX4_INSTANCE=1`` also checks that the
companion follows a system id other than its own default 1).

What one run does (real time, ~1.5 min):

* ``px4 -d -w WORKDIR`` with ``PX4_SIM_MODEL=sihsim_quadx``, a fresh working directory
  per run (parameters persist in it). PX4 binds its links on 127.0.0.1: GCS 18570,
  onboard 14580, the SIH display link 19450. Each of them answers the first address
  that writes to it, so this script uses ephemeral ports and speaks first instead of
  listening on 14550 / 14540 / 19410 (other tools on the machine may hold those).
* This script is the ground station on the GCS link and the router between PX4's
  onboard link and the companion: the companion runs ``companion run --link
  udpout:...`` to our UDP port (it speaks first, and follows PX4's system id), and the
  datagrams go to and from PX4's onboard port untouched (a copy is decoded to score
  the run). Ground-station commands to the companion (component 191) are forwarded by
  PX4 from its GCS link to its onboard link (both run with forwarding on).
* A wall 0.60 m north of the vehicle once it hovers calmly after take-off (placed
  again, 0.60 m ahead, if it is not heard within 4 s or the vehicle drifts 15 cm
  first). The microphone audio is rendered live by :class:`sim.acoustics.AcousticWorld` from the vehicle's TRUE
  north position (SIH's ``HIL_STATE_QUATERNION`` on the display link, at 100 Hz; see
  :class:`Truth`) and its motors' duty (the mean of the first four
  ``HIL_ACTUATOR_CONTROLS`` outputs, 50 Hz), piped into the companion's stdin at
  22.05 kHz, as ``bench_sitl.py`` does for ArduCopter. The companion reads its throttle
  from ``SERVO_OUTPUT_RAW`` (the same motor outputs, as 1000-2000 us PWM).
* Arm, ``MAV_CMD_NAV_TAKEOFF`` (PX4's default 2.5 m; it then holds in AUTO.LOITER),
  the wall placed, ``MAV_CMD_USER_1`` (1, 0.30 m) from the ground station to the
  companion; its STATUSTEXT "hold ready" (it streams zero-velocity setpoints on an armed
  PX4 outside OFFBOARD, since PX4 enters OFFBOARD only with a setpoint stream), OFFBOARD
  (``MAV_CMD_DO_SET_MODE`` custom main mode 6), 5 s to fly in to 0.30 m, 20 s of hold,
  HOLD (AUTO.LOITER: main mode 4, sub mode 3), 3 s more to count setpoints.
* ``--dropout-s S``: 12 s after OFFBOARD the microphone renders no reflection for S s
  (the estimate is lost: coast, brake, position hold, as docs/wallhold.md says), scored
  to 3 s after it, into ``benchmarks/results/sitl-px4-dropout.md``.

PX4's estimate of its own motion is poor in SIH flight, and it is PX4's, not this
machine's: PX4 SIH alone (no companion, no audio, nothing else running), hovering in
AUTO.LOITER and then 30 s in OFFBOARD on zero-velocity setpoints from the ground station,
had its EKF north velocity 0.16 m/s RMS off SIH's truth (0.15 with two busy loops
competing for the 2 cores) and its EKF heading drifting 7° (3°) while the true heading
changed ~1°; the vehicle truly wandered 1.4 m (2.2 m) told to stand still. Its EKF
position stays within ~0.25 m of the truth (GPS-held: its rate is within ~5 cm/s of the
truth's), but its velocity wanders 0.1-0.4 m/s off for seconds, and PX4 flies velocity
setpoints on that velocity. So the hold meets a vehicle that moves by itself: the
wall-hold measures that bias against the acoustic distance (the wall's apparent
velocity in the odometry's frame) and compensates it (``wallhold.ff_limit_m_s``). Where
the CPU does show: a companion that falls behind real time reads its audio late
(the pipe holds ~1.5 s), the estimates lag the truth by up to ~1 s without knowing it,
and the hold oscillates (one such run during development: 26 estimates/s instead of
43, lagging 0.8 s); the "confident estimates per second" row shows it.

Why PX4's EKF velocity is that far off in SIH (from the flights' ULogs, at commit
02e73e3b6f of the PX4 copy named in issue #12): SIH's GPS (``sensor_gps_sim``) adds
white noise of 0.2 m and 0.06-0.16 m/s but reports ``s_variance_m_s`` 0.4 and ``eph``
0.9, so EKF2 fuses its velocity as if it were 0.4 m/s noisy (``estimator_aid_src_gnss_vel``
observation variance 0.16; innovations 0.22-0.32 m/s RMS in OFFBOARD, against 0.06 m/s
of real GPS velocity error) and leans on the IMU; and in 20 of 29 flights its heading
was 11-35° off SIH's truth through OFFBOARD (``vehicle_attitude`` against
``vehicle_attitude_groundtruth``; with ``EKF2_MAG_TYPE`` 0 and 1 alike; the raw
magnetometer follows the truth), so every acceleration is projected partly onto the
wrong axis. The 12 flights at 25-35° had the largest EKF velocity errors and holds, and
both flights through the wall (before 779d168, whose estimator follows a vehicle that
accelerates toward the wall and whose coast on PX4's velocity never closes in: none of
12 flights since; docs/wallhold.md).
The GPS noise comes from ``rand()`` with its default seed: two flights of the same
script had nearly the same velocity-error sequence. In OFFBOARD PX4's EKF velocity also
stayed 3-5 cm/s (2 s means up to 12 cm/s) off the setpoints for seconds; that and the
velocity error, not the acoustic estimate (0.5 cm RMS off the truth), set the hold
error: see the notes of issue #12.

The wall-hold set-up for PX4 (:data:`WALLHOLD_SETTINGS`, :data:`PX4_PARAMS`, applied
before ``--set`` / ``--px4-param NAME=VALUE``): the companion's defaults, whose
``wallhold.odometry = "auto"`` becomes ``"velocity"`` on PX4's heartbeat (PX4 flies
its setpoints on its EKF velocity: the wall is tracked in that frame, and the
velocity's offset from the GPS-held position is the bias to compensate), and
``MPC_XY_VEL_P_ACC`` 4.0 (PARAM_SET before arming): PX4's default 1.8 follows a
velocity setpoint with a ~0.7 s lag, and the hold then swings by several cm.
Every distance scored is the TRUE one, and so is the heading (the companion
commands a yaw rate of 0; the vehicle hardly turns while PX4's EKF heading drifts: that
figure is reported too). Scores per run: OFFBOARD kept until the HOLD command, the hold
RMS over the 20 s, the closest distance to the wall while in OFFBOARD, the setpoint
rate while engaged, setpoints after the mode change, the true heading's change, the
companion's system id. Writes ``benchmarks/results/sitl-px4.md``
and prints it.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import resultfile  # noqa: E402
# The ArduCopter benchmark's live microphone, its free-field table and helpers: the same
# acoustics, the same duties, the same pacing.
from bench_sitl import (FS_HZ, Microphone, State, calibrate, log, record_args,  # noqa: E402
                        wait_until, write_companion_config)

from mavlink_bridge import messages as mm  # noqa: E402
from mavlink_bridge.codec import Encoder, Framer  # noqa: E402

START_M = 0.60
HOLD_M = 0.30
#: After OFFBOARD: time to fly in from START_M to HOLD_M, then the scored hold.
SETTLE_S = 5.0
HOLD_S = 20.0
#: Placing the wall (see fly): the vehicle's true speed below CALM_M_S for 1 s; placed
#: again when not heard within PLACE_TIMEOUT_S or after drifting PLACE_DRIFT_M.
CALM_M_S = 0.05
PLACE_TIMEOUT_S = 4.0
PLACE_DRIFT_M = 0.15
PLACE_ATTEMPTS = 6
#: ``--dropout-s S``: the wall falls silent (the microphone renders no reflection) this
#: long after OFFBOARD, for S s; scored from its start to DROPOUT_AFTER_S after its end,
#: and left out of the hold RMS.
DROPOUT_AT_S = 12.0
DROPOUT_AFTER_S = 3.0
#: The wall-hold set-up for PX4 (docs/wallhold.md), applied before --set / --px4-param:
#: none beyond the defaults (odometry "auto" finds PX4, which flies velocity setpoints
#: on its EKF velocity, not on a position target as ArduCopter does) ...
WALLHOLD_SETTINGS: list[str] = []
#: ... and PX4's multicopter velocity loop, at its default MPC_XY_VEL_P_ACC 1.8, follows
#: a setpoint with a ~0.7 s lag (ArduCopter's: 0.15 s dead time + 0.35 s): 4.0 makes
#: it ~0.15 s + 0.33 s, what the wall-hold defaults were tuned against.
PX4_PARAMS = {"MPC_XY_VEL_P_ACC": 4.0}
INSTANCE = int(os.environ.get("PX4_INSTANCE", "0"))
GCS_PORT, ONBOARD_PORT, SIH_PORT = 18570 + INSTANCE, 14580 + INSTANCE, 19450 + INSTANCE
HOST = "127.0.0.1"
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO, PX4_SUB_LOITER = 4, 3
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_CMD_NAV_TAKEOFF = 22
#: Stream intervals (us; -1: off) asked of the SIH display link: the truth at 100 Hz
#: (it starts at 25 Hz), the motor outputs at 50 Hz (it starts at 200 Hz) ...
SIH_INTERVALS_US = {115: 10_000, 93: 20_000}   # HIL_STATE_QUATERNION, HIL_ACTUATOR_CONTROLS
#: ... and of the GCS link: LOCAL_POSITION_NED and ATTITUDE at 20 Hz, the rest of what
#: PX4's SITL start script streams there at 50 Hz off.
GCS_INTERVALS_US = {mm.MSG_ID_LOCAL_POSITION_NED: 50_000, mm.MSG_ID_ATTITUDE: 50_000,
                    31: -1, 33: -1, 36: -1, 83: -1, 85: -1}
#: Time constant of the complementary filter of the true position (see Truth).
TRUTH_TAU_S = 0.5
#: WGS84 (SIH computes its latitude on this ellipsoid).
WGS84_A, WGS84_E2 = 6378137.0, 6.69437999014e-3


def main_mode(custom_mode: int | None) -> int | None:
    return None if custom_mode is None else (custom_mode >> 16) & 0xFF


def sub_mode(custom_mode: int | None) -> int | None:
    return None if custom_mode is None else (custom_mode >> 24) & 0xFF


def yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ------------------------------------------------------------------ the true state
class Truth:
    """SIH's true north position and heading from ``HIL_STATE_QUATERNION``, into a
    :class:`bench_sitl.State` (rows ``(t, north m, vn m/s, down m)``) that the microphone
    reads.

    The message carries the position as latitude in integer 1e-7 degrees (1.1 cm steps
    here, truncated: PX4 casts ``lat * 1e7`` to int32) and the velocity in integer cm/s
    (truncated toward zero, int16). A 1.1 cm staircase would put steps into the wall
    distance that the estimator resolves (its ripple moves with every millimetre), and
    the velocity alone drifts. So the two are fused by a complementary filter: the
    velocity (half a step added back to undo the truncation) carries the position
    between messages and over short times, and the position pulls it back with a time
    constant ``TRUTH_TAU_S`` (0.5 s), which averages the staircase. The error left is
    about the velocity's residual quantisation times the time constant (a few mm at
    most) instead of 1.1 cm steps."""

    def __init__(self):
        self.state = State()
        self.yaw: list = []                  # (t, true yaw rad)
        self.lat0: int | None = None
        self._x = self._t = None
        self._m_per_unit = None

    def on_message(self, fields: dict, now: float) -> None:
        lat = fields["lat"] + 0.5           # undo the truncation (lat > 0 here)
        if self.lat0 is None:
            self.lat0 = lat
            phi = math.radians(lat * 1e-7)
            meridian = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(phi) ** 2) ** 1.5
            self._m_per_unit = math.radians(1e-7) * meridian
        north = (lat - self.lat0) * self._m_per_unit

        def unquantize(v_cm_s: int) -> float:
            return (v_cm_s + 0.5 * np.sign(v_cm_s)) / 100.0

        vn = unquantize(fields["vx"])
        if self._x is None:
            self._x = north
        else:
            dt = min(max(now - self._t, 0.0), 0.1)
            self._x += vn * dt
            self._x += (dt / TRUTH_TAU_S) * (north - self._x)
        self._t = now
        with self.state.lock:
            self.state.north.append((now, self._x, vn, -fields["alt"] / 1000.0))
        self.yaw.append((now, yaw_of(fields["attitude_quaternion"])))

    def calm(self, window_s: float, max_speed_m_s: float) -> bool:
        """The true north speed stayed below ``max_speed_m_s`` for the last ``window_s``."""
        now = time.monotonic()
        with self.state.lock:
            rows = [r for r in self.state.north[-400:] if r[0] >= now - window_s]
        return len(rows) > 10 and max(abs(r[2]) for r in rows) < max_speed_m_s

    def north_now(self) -> float:
        with self.state.lock:
            return self.state.north[-1][1]


# ------------------------------------------------------------------ ground station
class GroundStation(threading.Thread):
    """Our end of PX4's GCS link (and of its SIH display link): ephemeral UDP ports that
    write to PX4 first (a heartbeat at 1 Hz), so PX4 answers them."""

    def __init__(self, truth: Truth):
        super().__init__(name="gcs", daemon=True)
        self.truth = truth
        self.gcs = self._socket()
        self.sih = self._socket()
        self.framers = {self.gcs: Framer(), self.sih: Framer()}
        self.encoder = Encoder(255, 190)
        self.lock = threading.Lock()
        self.system_id: int | None = None
        self.custom_mode: int | None = None
        self.armed = False
        self.modes: list = []                # (t, custom_mode, armed) per heartbeat
        self.texts: list = []                # (t, text)
        self.acks: list = []                 # (t, command, result)
        self.ekf: list = []                  # (t, x m, vx m/s, z m)
        self.yaw: list = []                  # (t, EKF yaw rad)
        self.params: dict = {}               # PARAM_VALUE answers: name -> value
        self._halt = threading.Event()

    @staticmethod
    def _socket() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        return s

    def _send(self, sock, port: int, message) -> None:
        with self.lock:
            data = self.encoder.encode(message)
        try:
            sock.sendto(data, (HOST, port))
        except OSError:
            pass

    def send(self, message) -> None:
        self._send(self.gcs, GCS_PORT, message)

    def run(self) -> None:
        next_hb = 0.0
        while not self._halt.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                hb = mm.Heartbeat(6, 8, 0, 0, 4)          # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
                self._send(self.gcs, GCS_PORT, hb)
                self._send(self.sih, SIH_PORT, hb)
            ready, _, _ = select.select([self.gcs, self.sih], [], [], 0.05)
            for sock in ready:
                try:
                    data = sock.recv(65535)
                except OSError:
                    continue
                now = time.monotonic()
                for msg, sysid, compid in self.framers[sock].feed(data, True):
                    if sock is self.sih:
                        self._sih(msg, now)
                    else:
                        self._gcs(msg, sysid, compid, now)

    def _sih(self, msg, now: float) -> None:
        if isinstance(msg, mm.Other) and msg.name == "HIL_STATE_QUATERNION":
            self.truth.on_message(msg.fields, now)
        elif isinstance(msg, mm.Other) and msg.name == "HIL_ACTUATOR_CONTROLS":
            self.truth.state.duty = (now, float(np.clip(np.mean(msg.fields["controls"][:4]),
                                                        0.0, 1.0)))

    def _gcs(self, msg, sysid: int, compid: int, now: float) -> None:
        if isinstance(msg, mm.Heartbeat) and compid == 1 and msg.autopilot == 12:
            self.system_id = sysid
            self.custom_mode, self.armed = msg.custom_mode, msg.armed
            self.modes.append((now, msg.custom_mode, msg.armed))
        if sysid != self.system_id:
            return
        if isinstance(msg, mm.CommandAck):
            self.acks.append((now, msg.command, msg.result))
        elif isinstance(msg, mm.ParamValue) and compid == 1:
            value = msg.param_value
            if msg.param_type == mm.MAV_PARAM_TYPE_INT32:     # bytewise (PX4)
                value = mm.int32_from_bytewise(value)
            self.params[msg.param_id] = value
        elif isinstance(msg, mm.StatusText):
            self.texts.append((now, f"{compid}: {msg.text.strip()}"))
        elif compid != 1:
            return
        elif isinstance(msg, mm.LocalPositionNed):
            self.ekf.append((now, msg.x_m, msg.vx_m_s, msg.z_m))
        elif isinstance(msg, mm.Attitude):
            self.yaw.append((now, msg.yaw_rad))

    def command(self, command: int, params, target_component: int = 1,
                timeout_s: float = 3.0) -> int | None:
        """Send a COMMAND_LONG to PX4 (or another component of the vehicle); its result,
        or None without an answer."""
        t0 = time.monotonic()
        params = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        self.send(mm.CommandLong(self.system_id, target_component, command, 0, params))
        while time.monotonic() - t0 < timeout_s:
            acks = [a for a in self.acks if a[0] >= t0 and a[1] == command]
            if acks:
                return acks[0][2]
            time.sleep(0.02)
        return None

    def set_params(self, params: dict, timeout_s: float = 5.0) -> None:
        """PARAM_SET each of ``params`` (REAL32) on PX4 until its PARAM_VALUE says so."""
        for name, value in params.items():
            t0 = time.monotonic()
            while abs(self.params.get(name, math.nan) - value) > 1e-6 or \
                    math.isnan(self.params.get(name, math.nan)):
                if time.monotonic() - t0 > timeout_s:
                    raise RuntimeError(f"PX4 did not take {name} = {value}")
                if isinstance(value, int):          # INT32, bytewise as PX4 reads it
                    self.send(mm.ParamSet(self.system_id, 1, name, mm.int32_bytewise(value),
                                          mm.MAV_PARAM_TYPE_INT32))
                else:
                    self.send(mm.ParamSet(self.system_id, 1, name, float(value),
                                          mm.MAV_PARAM_TYPE_REAL32))
                time.sleep(0.3)

    def request_streams(self) -> None:
        """The streams this script reads, at the rates it needs; the GCS link's other
        50 Hz streams off (a command on a link sets that link's streams). The machine
        is shared: PX4's 250 Hz simulation loop must not wait for our decoding."""
        for port, sock, intervals in ((SIH_PORT, self.sih, SIH_INTERVALS_US),
                                      (GCS_PORT, self.gcs, GCS_INTERVALS_US)):
            for msg_id, interval in intervals.items():
                self._send(sock, port, mm.CommandLong(
                    self.system_id, 1, mm.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    (float(msg_id), float(interval), 0, 0, 0, 0, 0)))

    def recent_texts(self, n: int = 6) -> str:
        return " | ".join(t for _, t in self.texts[-n:])

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.gcs.close()
        self.sih.close()


# ------------------------------------------------------------------ the companion's router
class Router(threading.Thread):
    """The companion's UDP datagrams to PX4's onboard port and back, untouched; a copy
    of each side decoded."""

    def __init__(self):
        super().__init__(name="router", daemon=True)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)      # the companion's side
        self.udp.bind((HOST, 0))
        self.port = self.udp.getsockname()[1]
        self.px4 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)      # PX4's side
        self.px4.bind((HOST, 0))
        self.companion = None
        self.from_companion: list = []       # (t, message, system id, component id)
        self.to_companion: list = []         # (t, heartbeat) of PX4's autopilot
        self._framers = (Framer(), Framer())
        self._halt = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        while not self._halt.is_set():
            ready, _, _ = select.select([self.udp, self.px4], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                now = time.monotonic()
                if sock is self.udp:
                    self.companion = addr
                    self.px4.sendto(data, (HOST, ONBOARD_PORT))
                    decoded = self._framers[0].feed(data, True)
                    with self.lock:
                        self.from_companion += [(now, m, s, c) for m, s, c in decoded]
                else:
                    if self.companion is not None:
                        self.udp.sendto(data, self.companion)
                    decoded = self._framers[1].feed(data, True)
                    with self.lock:
                        self.to_companion += [(now, m) for m, s, c in decoded
                                              if isinstance(m, mm.Heartbeat) and c == 1
                                              and m.autopilot == 12]

    def sent(self, kind, since_s: float = -math.inf) -> list:
        """What the companion sent of ``kind`` since ``since_s``: (t, message)."""
        with self.lock:
            return [(t, m) for t, m, _, _ in self.from_companion
                    if isinstance(m, kind) and t >= since_s]

    def ids(self, since_s: float = -math.inf) -> set:
        with self.lock:
            return {(s, c) for t, _, s, c in self.from_companion if t >= since_s}

    def texts(self, since_s: float = -math.inf) -> list:
        return [(t, m.text) for t, m in self.sent(mm.StatusText, since_s)]

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.udp.close()
        self.px4.close()


# ------------------------------------------------------------------ one flight
def start_px4(build: Path, workdir: Path):
    """PX4 SITL (SIH quad) in a fresh ``workdir/px4``: (process, its log file)."""
    px4_dir = workdir / "px4"
    shutil.rmtree(px4_dir, ignore_errors=True)
    px4_dir.mkdir(parents=True)
    log_file = open(workdir / "px4.log", "wb")
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", HEADLESS="1")
    proc = subprocess.Popen([str(build / "bin" / "px4"), "-d", "-i", str(INSTANCE),
                             "-w", str(px4_dir), str(build / "etc")],
                            env=env, cwd=px4_dir, stdout=log_file, stderr=subprocess.STDOUT)
    return proc, log_file


def set_mode(gcs: GroundStation, main: int, sub: int = 0) -> int | None:
    return gcs.command(mm.MAV_CMD_DO_SET_MODE, (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub))


def fly(build: Path, workdir: Path, seed: int, settings: dict, px4_params: dict,
        record: bool = False, dropout_s: float = 0.0) -> dict:
    table = workdir / "table.npz"
    calibrate(table, seed)
    config = workdir / "companion.toml"
    # The motor outputs (SERVO_OUTPUT_RAW, 1000-2000 us in SIH) are the duty the
    # microphone renders; PX4's VFR_HUD throttle is the thrust setpoint in whole percent.
    write_companion_config(config, settings)
    truth = Truth()
    gcs = GroundStation(truth)
    router = Router()
    px4, px4_log = start_px4(build, workdir)
    procs, closers = [px4], []
    wall = {"north": None}
    marks: dict = {}
    try:
        gcs.start()
        closers.append(gcs.close)
        router.start()
        closers.append(router.close)
        comp_log = open(workdir / "companion.log", "wb")
        closers.append(comp_log.close)
        # bufsize=0: each audio block goes into the pipe as it is rendered (a buffered
        # pipe would deliver it in 8 KiB bursts, 186 ms of audio at 22.05 kHz).
        comp = subprocess.Popen([sys.executable, "-m", "companion", "run", "--link",
                                 f"udpout:{HOST}:{router.port}", "--audio", "stdin",
                                 "--sample-rate", str(FS_HZ), "--calibration", str(table),
                                 "--config", str(config)] + record_args(workdir, record),
                                stdin=subprocess.PIPE, stderr=comp_log, bufsize=0)
        procs.insert(0, comp)
        mic = Microphone(truth.state, lambda: None if wall.get("silent") else wall["north"],
                         comp.stdin, seed)
        mic.start()
        closers.append(mic.close)
        if not wait_until(lambda: gcs.system_id is not None, 30.0):
            raise RuntimeError("no heartbeat from PX4 on its GCS link in 30 s")
        sysid = gcs.system_id
        gcs.request_streams()
        gcs.set_params(px4_params)
        if not wait_until(lambda: truth.state.north, 20.0):
            raise RuntimeError("no HIL_STATE_QUATERNION from SIH in 20 s")
        if not wait_until(lambda: (sysid, 191) in router.ids(), 20.0):
            raise RuntimeError(f"the companion did not take PX4's system id {sysid}: it "
                               f"sent as {sorted(router.ids())}")
        t_start = time.monotonic()
        armed = False
        while time.monotonic() - t_start < 60.0 and not armed:
            armed = gcs.command(mm.MAV_CMD_COMPONENT_ARM_DISARM, (1,)) == mm.MAV_RESULT_ACCEPTED
            if not armed:
                time.sleep(2.0)
        if not armed:
            raise RuntimeError(f"PX4 did not arm in 60 s: {gcs.recent_texts()}")
        log(f"armed {time.monotonic() - t_start:.0f} s after the first try; taking off")
        nan = math.nan
        if gcs.command(MAV_CMD_NAV_TAKEOFF, (0, 0, 0, nan, nan, nan, nan)) \
                != mm.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"take-off refused: {gcs.recent_texts()}")
        t_takeoff = time.monotonic()
        # PX4 climbs in AUTO.TAKEOFF, then switches to AUTO.LOITER by itself.
        if not wait_until(lambda: time.monotonic() - t_takeoff > 3.0
                          and main_mode(gcs.custom_mode) == PX4_MAIN_AUTO
                          and sub_mode(gcs.custom_mode) == PX4_SUB_LOITER, 30.0):
            raise RuntimeError(f"no AUTO.LOITER after the take-off: {gcs.recent_texts()}")
        time.sleep(3.0)
        # The wall goes 0.60 m ahead while the vehicle is calm, and again when it was not
        # heard in PLACE_TIMEOUT_S or the vehicle drifted off by more than
        # PLACE_DRIFT_M first: AUTO.LOITER wanders at up to 0.5 m/s, and before wall-hold
        # is asked for the estimator has no rate hint, so a wall the vehicle drifts toward
        # fast may not be heard before the vehicle is through it (a virtual wall is no
        # obstacle). A real pilot asks for wall-hold once the wall is read.
        first, placements = None, 0
        while not first:
            if placements == PLACE_ATTEMPTS:
                raise RuntimeError(f"the companion heard no wall in {placements} placements: "
                                   f"{[x for _, x in router.texts()][-4:]}")
            wait_until(lambda: truth.calm(1.0, CALM_M_S), 15.0)
            placements += 1
            marks["wall"] = time.monotonic()
            wall["north"] = truth.north_now() + START_M
            log(f"hovering {truth.state.north[0][3] - truth.state.north[-1][3]:.2f} m up "
                f"(true); wall placed {START_M} m north")
            heard = wait_until(lambda: [t for t, m in router.sent(mm.NamedValueFloat,
                                                                  marks["wall"])
                                        if m.name == "ACW_DIST"]
                               or abs(wall["north"] - truth.north_now() - START_M)
                               > PLACE_DRIFT_M, PLACE_TIMEOUT_S)
            first = heard if isinstance(heard, list) else None
        marks["placements"] = placements
        marks["first_estimate"] = first[0]
        # MAV_CMD_USER_1 from the ground station to the companion (PX4 forwards it).
        results = []
        for _ in range(20):
            t0 = time.monotonic()
            gcs.send(mm.CommandLong(sysid, 191, mm.MAV_CMD_USER_1, 0,
                                    (1.0, HOLD_M, 0, 0, 0, 0, 0)))
            ack = wait_until(lambda: [m.result for _, m in router.sent(mm.CommandAck, t0)
                                      if m.command == mm.MAV_CMD_USER_1], 1.5)
            results.append(ack[0] if ack else None)
            if ack and ack[0] == mm.MAV_RESULT_ACCEPTED:
                break
            time.sleep(0.5)
        else:
            raise RuntimeError(f"MAV_CMD_USER_1 not accepted: results {results}, companion "
                               f"texts {[x for _, x in router.texts()][-4:]}")
        marks["user1"] = t0
        ready = wait_until(lambda: [t for t, x in router.texts(t0) if "hold ready" in x], 5.0)
        if not ready:
            raise RuntimeError(f"no 'hold ready' from the companion: "
                               f"{[x for _, x in router.texts(t0)]}")
        marks["ready"] = ready[0]
        time.sleep(0.5)     # the zero-velocity stream PX4 wants before OFFBOARD
        marks["offboard_cmd"] = time.monotonic()
        result = set_mode(gcs, PX4_MAIN_OFFBOARD)
        if result != mm.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"OFFBOARD refused (result {result}): {gcs.recent_texts()}")
        log(f"OFFBOARD; flying in to {HOLD_M} m and holding {HOLD_S:g} s")
        t_end_hold = marks["offboard_cmd"] + SETTLE_S + HOLD_S
        while time.monotonic() < t_end_hold:
            time.sleep(0.1)
            since_s = time.monotonic() - marks["offboard_cmd"]
            if dropout_s > 0 and "dropout_start" not in marks and since_s >= DROPOUT_AT_S:
                wall["silent"] = True
                marks["dropout_start"] = time.monotonic()
                log(f"the wall falls silent for {dropout_s:g} s")
            if wall.get("silent") and since_s >= DROPOUT_AT_S + dropout_s:
                wall["silent"] = False
                marks["dropout_end"] = time.monotonic()
            if main_mode(gcs.custom_mode) != PX4_MAIN_OFFBOARD \
                    and time.monotonic() - marks["offboard_cmd"] > 1.5:
                log(f"PX4 left OFFBOARD: {gcs.recent_texts(3)}")
                break
        marks["hold_cmd"] = time.monotonic()
        set_mode(gcs, PX4_MAIN_AUTO, PX4_SUB_LOITER)
        time.sleep(3.0)
        marks["end"] = time.monotonic()
    finally:
        for close in reversed(closers):
            close()
        for p in procs:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        px4_log.close()
    return score(truth, gcs, router, wall["north"], marks, sysid, workdir)


# ------------------------------------------------------------------ scoring
def score(truth: Truth, gcs: GroundStation, router: Router, wall_north: float, marks: dict,
          sysid: int, workdir: Path) -> dict:
    rows = np.array(truth.state.north)
    t, d = rows[:, 0], wall_north - rows[:, 1]
    ekf = np.array(gcs.ekf)
    # The EKF's distance, referred to the truth where the wall was placed.
    k = np.searchsorted(ekf[:, 0], marks["wall"])
    ekf_d = wall_north - (ekf[:, 1] - ekf[k, 1] + np.interp(ekf[k, 0], t, rows[:, 1]))
    est = [(s, m.value) for s, m in router.sent(mm.NamedValueFloat) if m.name == "ACW_DIST"]
    # Velocity setpoints (body x), and acceleration ones (north: the wall is north of
    # the vehicle, which faces it; wallhold.controller = "acceleration").
    sent = router.sent(mm.SetPositionTargetLocalNed)
    sp = [(s, m.vx_m_s) for s, m in sent if m.type_mask & mm.POSITION_TARGET_TYPEMASK_AX_IGNORE]
    sp_accel = [(s, m.afx) for s, m in sent
                if not m.type_mask & mm.POSITION_TARGET_TYPEMASK_AX_IGNORE]
    t0 = marks["wall"]
    with open(workdir / "run.csv", "w") as f:
        f.write("t_s,kind,value\n")
        for kind, series in (("true_m", zip(t, d)), ("ekf_m", zip(ekf[:, 0], ekf_d)),
                             ("estimate_m", est), ("setpoint_m_s", sp),
                             ("setpoint_m_s2", sp_accel),
                             ("true_vn_m_s", zip(t, rows[:, 2])),
                             ("ekf_vn_m_s", zip(ekf[:, 0], ekf[:, 2]))):
            f.writelines(f"{a - t0:.3f},{kind},{b:.4f}\n" for a, b in series)
    with open(workdir / "events.csv", "w") as f:
        f.write("t_s,source,text\n")
        f.writelines(f"{a - t0:.3f},px4,\"{x}\"\n" for a, x in gcs.texts)
        f.writelines(f"{a - t0:.3f},companion,\"{x}\"\n" for a, x in router.texts())
        f.writelines(f"{a - t0:.3f},mark,{name}\n" for name, a in marks.items()
                     if name != "placements")
    t_ob, t_cmd_hold = marks["offboard_cmd"], marks["hold_cmd"]
    left = [s for s, cm, _ in gcs.modes if s > t_ob + 1.5 and s < t_cmd_hold
            and main_mode(cm) != PX4_MAIN_OFFBOARD]
    out = {"offboard_held_s": float((left[0] if left else t_cmd_hold) - t_ob)}
    engaged = (t >= t_ob) & (t <= t_cmd_hold)
    outside = np.flatnonzero(np.abs(d[engaged] - HOLD_M) > 0.02)
    out["settle_s"] = float(t[engaged][outside[-1]] - t_ob) if outside.size else 0.0
    hold = (t >= t_ob + SETTLE_S) & (t <= min(t_ob + SETTLE_S + HOLD_S, t_cmd_hold))
    if "dropout_start" in marks:
        after = (t >= marks["dropout_start"]) & (t <= marks.get("dropout_end", t_cmd_hold)
                                                  + DROPOUT_AFTER_S)
        hold &= ~after
        out["dropout_error_m"] = float(np.max(np.abs(d[after] - HOLD_M)))
        out["dropout_closest_m"] = float(np.min(d[after]))
        texts = [x for s_, x in router.texts(marks["dropout_start"])
                 if s_ <= marks.get("dropout_end", t_cmd_hold) + DROPOUT_AFTER_S]
        out["dropout_braked"] = float(any("braking" in x for x in texts))
    out["hold_rms_m"] = float(np.sqrt(np.mean((d[hold] - HOLD_M) ** 2))) if hold.any() \
        else math.nan
    out["hold_mean_error_m"] = float(np.mean(d[hold] - HOLD_M)) if hold.any() else math.nan
    out["closest_m"] = float(np.min(d[engaged]))
    out["closest_before_offboard_m"] = float(np.min(d[(t >= t0) & (t < t_ob)]))
    sps = [s for s, _ in router.sent(mm.SetPositionTargetLocalNed, t_ob + 1.0) if s < t_cmd_hold]
    out["setpoint_rate_hz"] = float((len(sps) - 1) / (sps[-1] - sps[0])) if len(sps) > 2 else 0.0
    passed = [s for s, m in router.to_companion
              if s >= t_cmd_hold and main_mode(m.custom_mode) != PX4_MAIN_OFFBOARD]
    out["setpoints_after_mode_change"] = \
        len(router.sent(mm.SetPositionTargetLocalNed, passed[0] + 0.05)) if passed else -1
    out["setpoints_after_hold_command"] = len(router.sent(mm.SetPositionTargetLocalNed,
                                                          t_cmd_hold))

    def heading_change(series) -> float:
        y = np.array([v for s, v in series if t_ob <= s <= t_cmd_hold])
        y0 = [v for s, v in series if s <= t_ob]
        if not y.size or not y0:
            return math.nan
        return float(np.degrees(np.max(np.abs(np.angle(np.exp(1j * (y - y0[-1])))))))

    out["heading_change_deg"] = heading_change(gcs.yaw)
    out["true_heading_change_deg"] = heading_change(truth.yaw)
    # PX4's heading estimate against SIH's truth (not its change): in SIH it drifts off
    # during take-off and AUTO.LOITER, and the flights with a large error have the large
    # EKF velocity errors (docs/wallhold.md).
    ekf_yaw = np.array([(s, v) for s, v in gcs.yaw if t_ob <= s <= t_cmd_hold])
    true_yaw = np.array(truth.yaw)
    if ekf_yaw.size and true_yaw.size:
        truth_then = np.interp(ekf_yaw[:, 0], true_yaw[:, 0], np.unwrap(true_yaw[:, 1]))
        out["ekf_heading_error_deg"] = float(abs(np.degrees(np.mean(
            np.angle(np.exp(1j * (ekf_yaw[:, 1] - truth_then)))))))
    else:
        out["ekf_heading_error_deg"] = math.nan
    # How far PX4's EKF velocity is from SIH's truth while engaged (what the companion's
    # odometry and derivative term see).
    te = (ekf[:, 0] >= t_ob) & (ekf[:, 0] <= t_cmd_hold)
    out["ekf_velocity_error_rms_m_s"] = float(np.sqrt(np.mean(
        (ekf[te, 2] - np.interp(ekf[te, 0], t, rows[:, 2])) ** 2))) if te.any() else math.nan
    out["first_estimate_after_wall_s"] = float(marks["first_estimate"] - marks["wall"])
    out["wall_placements"] = marks["placements"]
    out["hold_ready_after_user1_s"] = float(marks["ready"] - marks["user1"])
    estimates = [s for s, _ in est if t_ob <= s < t_cmd_hold]
    # The acoustic estimate against the truth 1 ms before it left the companion (its
    # audio is a few tens of ms older: the error includes that latency).
    pairs = np.array([(v, np.interp(s - 0.001, t, d)) for s, v in est if t_ob <= s < t_cmd_hold])
    out["estimate_error_rms_m"] = float(np.sqrt(np.mean((pairs[:, 0] - pairs[:, 1]) ** 2))) \
        if pairs.size else math.nan
    out["estimates_per_s_engaged"] = len(estimates) / (t_cmd_hold - t_ob)
    ids = router.ids(marks["wall"])
    out["companion_follows_system_id"] = float(ids == {(sysid, 191)})
    out["system_id"] = sysid
    return out


TARGETS = [
    # key, label, scale, unit, worst is the max, limit, text, digits
    ("offboard_held_s", "OFFBOARD kept until the HOLD command", 1.0, "s", False,
     SETTLE_S + HOLD_S - 0.5,
     f">= {SETTLE_S + HOLD_S:g} s ({SETTLE_S:g} s in + {HOLD_S:g} s hold)", 1),
    ("hold_rms_m", f"hold RMS of the true distance error, {HOLD_S:g} s", 100.0, "cm", True,
     0.01, "<= 1 cm", 2),
    ("closest_m", "closest true distance to the wall in OFFBOARD", 1.0, "m", False, 0.20,
     ">= 0.20 m", 3),
    ("setpoint_rate_hz", "setpoint rate while engaged", 1.0, "Hz", False, 19.0,
     ">= 19 Hz (20 configured)", 2),
    ("setpoints_after_mode_change", "setpoints after HOLD reached the companion", 1.0, "",
     True, 0, "0", 0),
    ("true_heading_change_deg", "heading change in OFFBOARD (SIH truth)", 1.0, "°", True,
     2.0, "<= 2°", 2),
    ("companion_follows_system_id", "companion speaks as PX4's system id, component 191",
     1.0, "", False, 1.0, "1 = yes", 0),
    ("settle_s", f"last time outside {HOLD_M} ± 0.02 m after OFFBOARD", 1.0, "s", True,
     math.inf, "(for information)", 2),
    ("hold_mean_error_m", "mean true distance error over the hold", 100.0, "cm", True,
     math.inf, "(for information)", 2),
    ("closest_before_offboard_m", "closest true distance before OFFBOARD (AUTO.LOITER "
     "wander)", 1.0, "m", False, 0.0, "(for information)", 3),
    ("heading_change_deg", "heading change in OFFBOARD (PX4's EKF)", 1.0, "°", True,
     math.inf, "(for information: the estimate drifts, not the vehicle)", 2),
    ("ekf_heading_error_deg", "PX4's EKF heading minus SIH's truth, mean in OFFBOARD",
     1.0, "°", True, math.inf, "(for information: large in most SIH flights, "
     "docs/wallhold.md)", 1),
    ("estimate_error_rms_m", "acoustic estimate minus the true distance, RMS in "
     "OFFBOARD", 100.0, "cm", True, math.inf, "(for information)", 2),
    ("ekf_velocity_error_rms_m_s", "PX4's EKF north velocity minus the truth, RMS in "
     "OFFBOARD", 1.0, "m/s", True, math.inf, "(for information)", 3),
    ("setpoints_after_hold_command", "setpoints after the HOLD command was sent", 1.0, "",
     True, math.inf, "(for information: PX4 heartbeats are 1 Hz)", 0),
    ("first_estimate_after_wall_s", "first confident estimate after the wall appeared", 1.0,
     "s", True, math.inf, "(for information)", 2),
    ("wall_placements", "wall placements until it was heard", 1.0, "", True, math.inf,
     "(for information)", 0),
    ("hold_ready_after_user1_s", "'hold ready' after MAV_CMD_USER_1", 1.0, "s", True,
     math.inf, "(for information)", 2),
    ("estimates_per_s_engaged", "confident estimates per second in OFFBOARD", 1.0, "/s",
     False, 0.0, "(for information)", 1),
]


#: Rows of a flight with ``--dropout-s`` (the closest distance stays a target).
DROPOUT_TARGETS = [
    ("dropout_closest_m", f"closest true distance from the dropout to {DROPOUT_AFTER_S:g} s "
     "after it", 1.0, "m", False, 0.20, ">= 0.20 m", 3),
    ("dropout_error_m", f"largest true distance error from the dropout to "
     f"{DROPOUT_AFTER_S:g} s after it", 100.0, "cm", True, math.inf, "(for information)", 2),
    ("dropout_braked", "the companion braked in the dropout (1 = yes)", 1.0, "", True,
     math.inf, "(for information)", 0),
]


def table(results: list) -> str:
    lines = [f"| target | runs (seeds 1-{len(results)}) | worst | met |", "|---|---|---|---|"]
    rows = TARGETS + (DROPOUT_TARGETS if all("dropout_error_m" in r for r in results) else [])
    for key, label, scale, unit, worst_is_max, limit, text, digits in rows:
        values = [r[key] for r in results]
        worst = max(values) if worst_is_max else min(values)
        informative = not math.isfinite(limit) or (limit == 0.0 and not worst_is_max)
        met = "-" if informative else \
            ("yes" if (worst <= limit if worst_is_max else worst >= limit) else "**no**")
        lines.append(f"| {label} ({text}) | "
                     + " / ".join(f"{v * scale:.{digits}f}" for v in values)
                     + f" {unit} | {worst * scale:.{digits}f} {unit} | {met} |")
    return "\n".join(lines)


def parse_px4_param(item: str) -> tuple[str, int | float]:
    """``NAME=VALUE`` of ``--px4-param``: a float (REAL32), or an int with an ``i`` after
    it (INT32). Raises ValueError naming the item when it is neither."""
    name, _, value = (part.strip() for part in item.partition("="))
    try:
        if not name:
            raise ValueError
        return name, int(value[:-1]) if value.endswith("i") else float(value)
    except ValueError:
        raise ValueError(f"--px4-param {item!r}: want NAME=VALUE, a number, or an "
                         "integer with an i after it (EKF2_MAG_TYPE=1i)") from None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a setting of the companion's configuration (as companion sim --set)")
    ap.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                    help="a PX4 parameter set before arming: REAL32, or INT32 with an i "
                         "after the value (EKF2_MAG_TYPE=1i), sent bytewise as PX4 reads it")
    ap.add_argument("--keep", metavar="DIR",
                    help="keep each run's logs, run.csv (true and EKF distance, estimates, "
                         "setpoints) and events.csv in DIR/runN, and the companion's session "
                         "recording (companion run --record: audio, estimates, messages, "
                         "hold.csv with the wall-hold's terms) in DIR/runN/session")
    ap.add_argument("--dropout-s", type=float, default=0.0, metavar="S",
                    help=f"the wall falls silent {DROPOUT_AT_S:g} s after OFFBOARD for S s "
                         "(the estimate is lost); its figures get rows of their own, and "
                         "the hold RMS leaves it out")
    args = ap.parse_args()
    if not 0.0 <= args.dropout_s <= HOLD_S + SETTLE_S - DROPOUT_AT_S - DROPOUT_AFTER_S:
        print(f"bench_sitl_px4: --dropout-s {args.dropout_s:g}: want 0 to "
              f"{HOLD_S + SETTLE_S - DROPOUT_AT_S - DROPOUT_AFTER_S:g} s", file=sys.stderr)
        return 2
    px4_params = dict(PX4_PARAMS)
    try:
        px4_params.update(parse_px4_param(item) for item in args.px4_param)
    except ValueError as exc:
        print(f"bench_sitl_px4: {exc}", file=sys.stderr)
        return 2
    build = os.environ.get("PX4_SITL_BUILD")
    if not build or not (Path(build) / "bin" / "px4").is_file():
        why = ("set PX4_SITL_BUILD" if not build
               else f"PX4_SITL_BUILD={build} has no bin/px4; set it")
        print(f"bench_sitl_px4: skipped: {why} to a PX4 SITL build directory "
              "(PX4-Autopilot/build/px4_sitl_default)")
        return 0
    build = Path(build)
    from sim.session import parse_settings
    settings = parse_settings(WALLHOLD_SETTINGS + args.set)
    results, t0 = [], time.perf_counter()
    for seed in range(1, args.runs + 1):
        with tempfile.TemporaryDirectory(prefix="acw-px4-") as tmp:
            workdir = Path(args.keep) / f"run{seed}" if args.keep else Path(tmp)
            workdir.mkdir(parents=True, exist_ok=True)
            try:
                results.append(fly(build, workdir, seed, settings, px4_params,
                                   record=bool(args.keep), dropout_s=args.dropout_s))
            except RuntimeError as exc:
                print(f"bench_sitl_px4: run {seed} failed: {exc}", file=sys.stderr)
                return 1
        log(f"run {seed}: {results[-1]}")
    body = (f"{args.runs} flights of PX4 SITL with SIH (`sihsim_quadx`, instance {INSTANCE}, "
            f"system id {results[0]['system_id']}), the companion on PX4's onboard link "
            f"through a UDP router, a virtual wall {START_M} m north of the hover after "
            f"take-off (2.5 m), `MAV_CMD_USER_1` {HOLD_M} m, OFFBOARD for "
            f"{SETTLE_S:g} s + {HOLD_S:g} s, then HOLD; companion settings "
            f"{WALLHOLD_SETTINGS + args.set}, PX4 parameters {px4_params} (the wall-hold "
            f"set-up for PX4, docs/wallhold.md; the rest defaults); "
            f"{time.perf_counter() - t0:.0f} s in all. Distances are SIH's true ones (the "
            "audio follows them; a negative distance is a flight through the virtual wall). "
            "PX4's EKF heading and velocity drift from SIH's truth in flight, and PX4 flies "
            "on them (rows for information)."
            + (f" The wall falls silent {DROPOUT_AT_S:g} s after OFFBOARD for "
               f"{args.dropout_s:g} s (no reflection in the audio): the hold RMS leaves out "
               f"that time and {DROPOUT_AFTER_S:g} s after it, which have rows of their own."
               if args.dropout_s else "") + "\n\n" + table(results))
    name, title = (("sitl-px4-dropout", "Wall-hold on PX4 SITL (SIH) through a dropout")
                   if args.dropout_s else ("sitl-px4", "Wall-hold on PX4 SITL (SIH)"))
    path = resultfile.write(name, title, body,
                            "python benchmarks/bench_sitl_px4.py " + " ".join(sys.argv[1:]))
    print(path.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
