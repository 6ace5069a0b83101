"""The companion next to real MAVLink peers, and who may command it.

Every peer is a separate process or an independent MAVLink implementation, over real
UDP on 127.0.0.1: the simulated ArduCopter (``python -m sim``, its microphone piped
into the companion's stdin), MAVProxy, and :mod:`gcs` (a pymavlink ``mavutil`` ground
station, as QGroundControl would be).

MAVProxy is a star, not a router (ArduPilot/MAVProxy#1638 says so): what a ``--master``
sends goes to every ``--out`` and to MAVProxy's own modules; what an ``--out`` sends
goes to one master only, never to another ``--out``. So two layouts, as a user would
set them up:

* *companion computer*: the autopilot is the master, the companion and a ground
  station are outputs. Readings, heartbeats and setpoints flow between the autopilot
  and the companion, the ground station flies the autopilot; but nothing of the ground
  station's reaches the companion (wall-hold is engaged by the standing request,
  ``--wall-hold``).
* *MAVProxy as the companion's ground station*: the companion is the master, the
  autopilot and a ground station are outputs. MAVProxy's ``param`` and ``long USER_1``
  commands and a ground station's ``MAV_CMD_USER_1`` reach the companion; the ground
  station cannot reach the autopilot (it is put in GUIDED by its RC mode switch,
  ``--mode-change``).

The ground-station tests talk to the companion's ``udpin`` port directly (the companion
answers every peer it has heard in the last 10 s), with :class:`Tap` relaying the
sim's link and injecting the mode changes.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gcs import MAV_CMD_USER_1, GroundStation, key_from_passphrase, mavlink
from test_companion_run import ROOT, START_TIMEOUT_S, Proc, Tap, free_udp_port, wait_for

from companion.process.params import PARAMETERS
from mavlink_bridge import messages as mm

WALL_M = 0.4
#: The companion's setpoints: body frame, velocity and yaw rate used.
VELOCITY_TYPE_MASK = 0x05C7
SPEED = 2
#: Seeds of this file's simulations (other test files use others).
SEED = 95000
PASSPHRASE = "correct horse battery staple"

TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED

needs_mavproxy = pytest.mark.skipif(
    importlib.util.find_spec("MAVProxy") is None,
    reason="MAVProxy is not installed (pip install '.[test]' installs it)")


# ------------------------------------------------------------------------ helpers


class Run:
    """The processes of one scenario, with their stderr in ``directory``; :meth:`stop`
    ends them all (those with a stdin pipe get EOF first: MAVProxy's console)."""

    def __init__(self, directory: Path):
        self.dir = directory
        self.procs: list[Proc] = []

    def start(self, name: str, argv: list, stdin=subprocess.DEVNULL,
              stdout=subprocess.DEVNULL) -> Proc:
        p = Proc([str(a) for a in argv], self.dir / f"{name}-{len(self.procs)}.stderr",
                 stdin=stdin, stdout=stdout)
        self.procs.append(p)
        return p

    def sim(self, *args, stdout=subprocess.DEVNULL) -> Proc:
        return self.start("sim", [sys.executable, "-m", "sim", "-q", *args], stdout=stdout)

    def companion(self, *args, stdin=subprocess.DEVNULL) -> Proc:
        return self.start("companion", [sys.executable, "-m", "companion", "run", *args],
                          stdin=stdin)

    def sim_and_companion(self, sim_link: str, companion_link: str, table_path, sim_args=(),
                          companion_args=()) -> tuple[Proc, Proc]:
        """The sim (at ``SPEED``) with its microphone piped into the companion."""
        sim = self.sim("--link", sim_link, "--audio-out", "-", "--speed", SPEED, *sim_args,
                       stdout=subprocess.PIPE)
        comp = self.companion("--link", companion_link, "--audio", "stdin", "--calibration",
                              table_path, "--time-scale", SPEED, *companion_args,
                              stdin=sim.proc.stdout)
        sim.proc.stdout.close()           # the companion holds the pipe: EOF reaches it
        sim.proc.stdout = None
        return sim, comp

    def mavproxy(self, *args, console: bool = False,
                 default_modules: str | None = "link,param,cmdlong,output") -> tuple[Proc, Path]:
        """MAVProxy with ``args``; ``console``: its command line on a stdin pipe (else
        ``--daemon``); ``default_modules`` None: MAVProxy's own defaults (FTP among
        them). Returns the process and the file its stdout goes to."""
        out = self.dir / f"mavproxy-{len(self.procs)}.stdout"
        argv = [sys.executable, "-m", "MAVProxy.mavproxy", "--no-state",
                *([f"--default-modules={default_modules}"] if default_modules else []), *args]
        if not console:
            argv.append("--daemon")
        with open(out, "wb") as f:
            p = self.start("mavproxy", argv, stdin=subprocess.PIPE if console
                           else subprocess.DEVNULL, stdout=f)
        return p, out

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.proc.stdin is not None:
                # MAVProxy's console stops at EOF (a SIGTERM waits for its input()).
                try:
                    p.proc.stdin.close()
                    p.proc.wait(5)
                except (OSError, subprocess.TimeoutExpired):
                    pass
            p.stop()


def write_config(path: Path, gcs_system_ids=(255,), signing_passphrase: str = "") -> Path:
    path.write_text(
        "# the companion's settings in a test\n"
        "[wallhold]\n"
        "distance_m = 0.5          # set distance, m\n"
        "kp_1_s = 0.8              # gain, (m/s) per m\n"
        "\n"
        "[security]\n"
        f"gcs_system_ids = {list(gcs_system_ids)}\n"
        f"signing_passphrase = \"{signing_passphrase}\"\n")
    return path


def read_config(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def float32(x: float) -> float:
    return float(np.float32(x))


def readings(gcs: GroundStation, since_s: float = -math.inf) -> list:
    """In-range DISTANCE_SENSOR readings from the companion heard by ``gcs``."""
    return [h.message for h in gcs.heard("DISTANCE_SENSOR", since_s, component_id=191)
            if h.message.min_distance <= h.message.current_distance <= h.message.max_distance]


def stop_sim(sim: Proc, report: Path) -> dict:
    """SIGTERM the sim; its report."""
    assert sim.terminate() == 0, sim.stderr()
    return json.loads(report.read_text())


def assert_reading_at_the_wall(report: dict) -> None:
    ds = report["distance_sensor"]
    assert ds["in_range"] >= 20 and ds["repeated_timestamp"] == 0, ds
    last = ds["sensors"][0]["last"]
    assert abs(last["current_distance_cm"] - WALL_M * 100) <= 1, last
    assert last["signal_quality"] >= 2, last


def user1_until(gcs: GroundStation, done, timeout_s: float, *args, **kw):
    """``gcs.user1(*args, **kw)`` every 0.5 s until ``done(ack)``; the last ack. A
    vehicle seen in GUIDED from its first heartbeat gives no "mode" log line to wait
    for: ask until the answer changes, as a user would."""
    deadline = time.monotonic() + timeout_s
    while True:
        ack = gcs.user1(*args, **kw)
        if (ack is not None and done(ack)) or time.monotonic() >= deadline:
            return ack
        time.sleep(0.5)


def mavproxy_output(path: Path) -> str:
    return path.read_text(errors="replace")


def wait_output(path: Path, text: str, timeout_s: float, count: int = 1) -> bool:
    return bool(wait_for(lambda: mavproxy_output(path).count(text) >= count, timeout_s, 0.05))


def console(mp: Proc, line: str) -> None:
    mp.proc.stdin.write(line.encode() + b"\n")
    mp.proc.stdin.flush()


# -------------------------------------------------------------------- MAVProxy


@pytest.fixture
def run(tmp_path, monkeypatch):
    # MAVProxy reads ~/.mavinit.scr and keeps state under ~/.mavproxy: a HOME of its own.
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")      # its console output as it happens
    r = Run(tmp_path)
    yield r
    r.stop()


@needs_mavproxy
def test_mavproxy_between_the_autopilot_and_the_companion(run, table_44k_path, tmp_path):
    """Companion-computer layout: the autopilot is MAVProxy's master."""
    p_master, p_comp, p_gcs = free_udp_port(), free_udp_port(), free_udp_port()
    report = tmp_path / "sim.json"
    gcs = GroundStation(f"udpin:127.0.0.1:{p_gcs}")
    try:
        mp, mp_out = run.mavproxy(f"--master=udpin:127.0.0.1:{p_master}",
                                  f"--out=udpout:127.0.0.1:{p_comp}",
                                  f"--out=udpout:127.0.0.1:{p_gcs}")
        sim, comp = run.sim_and_companion(
            f"udpout:127.0.0.1:{p_master}", f"udpin:127.0.0.1:{p_comp}", table_44k_path,
            sim_args=["--wall-m", WALL_M, "--report", report, "--seed", SEED],
            companion_args=["--wall-hold", WALL_M, "--config", write_config(tmp_path / "c.toml")])
        # The companion found the autopilot through MAVProxy; the GCS hears it too.
        assert comp.wait_log("started, listening for walls", START_TIMEOUT_S), comp.stderr()
        assert wait_for(lambda: gcs.heard("HEARTBEAT", component_id=1), 10.0), \
            mavproxy_output(mp_out)
        # The ground station arms the autopilot and puts it in GUIDED through MAVProxy.
        arm = gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,), target_system=1,
                          target_component=1, answer_from=1)
        assert arm is not None and arm.result == ACCEPTED, arm
        guided = gcs.command(mavlink.MAV_CMD_DO_SET_MODE,
                             (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mm.COPTER_MODE_GUIDED),
                             target_system=1, target_component=1, answer_from=1)
        assert guided is not None and guided.result == ACCEPTED, guided
        # The standing request engages once the vehicle is armed in GUIDED and a wall
        # is measured; its setpoints go to the autopilot through MAVProxy.
        assert comp.wait_log("autopilot mode GUIDED", 5.0), comp.stderr()
        assert comp.wait_log(f"holding {WALL_M:.2f} m", START_TIMEOUT_S), comp.stderr()
        time.sleep(1.0)
        r = stop_sim(sim, report)
    finally:
        gcs.close()
    assert_reading_at_the_wall(r)
    assert r["distance_sensor"]["sensors"][0]["name"] == "PRX1"
    assert r["guided_velocity_targets"] >= 5, r["setpoints"]
    assert r["setpoints"]["ignored_not_guided"] == 0 and r["setpoints"]["without_yaw_rate"] == 0
    assert r["mode"] == mm.COPTER_MODE_GUIDED and r["armed"]
    # The commands came from the ground station (255/190), through MAVProxy.
    commands = {(c["command"], tuple(c["from"]), c["result"]) for c in r["commands"]}
    assert {(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (255, 190), ACCEPTED),
            (mavlink.MAV_CMD_DO_SET_MODE, (255, 190), ACCEPTED)} <= commands, r["commands"]
    assert comp.proc.wait(10) == 0, comp.stderr()      # the sim's audio ended
    assert "Traceback" not in comp.stderr() + mavproxy_output(mp_out)


def parse_param_show(text: str) -> dict[str, float]:
    """``param show`` lines of MAVProxy's console: ``NAME   VALUE``."""
    return {m.group(1): float(m.group(2))
            for m in re.finditer(r"\b(ACW_[A-Z_]+)\s+(-?[0-9.]+(?:e-?\d+)?)\s*$", text, re.M)}


@needs_mavproxy
def test_mavproxy_reads_and_sets_the_companions_parameters_and_routes_user1(
        run, table_44k_path, tmp_path):
    """MAVProxy as the companion's ground station: the companion is its master."""
    p_comp, p_sim, p_gcs = free_udp_port(), free_udp_port(), free_udp_port()
    report = tmp_path / "sim.json"
    config = write_config(tmp_path / "c.toml")
    gcs = GroundStation(f"udpin:127.0.0.1:{p_gcs}")
    try:
        # The companion's parameters are component 191's: MAVProxy's param module uses
        # (target_system, target_component), the `vehicle 1:191` of its console.
        mp, mp_out = run.mavproxy(f"--master=udpout:127.0.0.1:{p_comp}",
                                  f"--out=udpin:127.0.0.1:{p_sim}",
                                  f"--out=udpout:127.0.0.1:{p_gcs}",
                                  "--target-system=1", "--target-component=191",
                                  "--cmd=set param_ftp false", console=True)
        sim, comp = run.sim_and_companion(
            f"udpout:127.0.0.1:{p_sim}", f"udpin:127.0.0.1:{p_comp}", table_44k_path,
            sim_args=["--wall-m", WALL_M, "--arm", "--mode-change", "0:GUIDED",
                      "--report", report, "--seed", SEED + 1],
            companion_args=["--config", config])
        assert comp.wait_log("started, listening for walls", START_TIMEOUT_S), comp.stderr()
        n = len(PARAMETERS)
        console(mp, "param fetch")
        assert wait_output(mp_out, f"Received {n} parameters", 10.0), mavproxy_output(mp_out)
        shown_at = len(mavproxy_output(mp_out))
        console(mp, "param show ACW*")
        assert wait_for(lambda: len(parse_param_show(mavproxy_output(mp_out)[shown_at:])) == n,
                        5.0), mavproxy_output(mp_out)
        shown = parse_param_show(mavproxy_output(mp_out)[shown_at:])
        assert set(shown) == {p.param_id for p in PARAMETERS}
        assert shown["ACW_HOLD_KP"] == pytest.approx(0.8, abs=1e-6)
        assert shown["ACW_MAX_DIST"] == pytest.approx(1.5) and shown["ACW_ORIENT"] == 0

        t_set = time.monotonic()
        console(mp, "param set ACW_HOLD_KP 0.9")
        echo = wait_for(lambda: [h for h in gcs.heard("PARAM_VALUE", t_set, 191)
                                 if h.message.param_id == "ACW_HOLD_KP"], 5.0)
        assert echo and echo[0].message.param_value == float32(0.9), mavproxy_output(mp_out)
        assert comp.wait_log("parameter set by 255/230", 2.0), comp.stderr()   # MAVProxy's ids
        assert wait_for(lambda: read_config(config)["wallhold"]["kp_1_s"] == 0.9, 2.0)
        assert "kp_1_s = 0.9              # gain, (m/s) per m" in config.read_text()
        shown_at = len(mavproxy_output(mp_out))
        console(mp, "param show ACW_HOLD_KP")
        assert wait_for(lambda: parse_param_show(mavproxy_output(mp_out)[shown_at:]), 5.0)
        assert parse_param_show(mavproxy_output(mp_out)[shown_at:])["ACW_HOLD_KP"] == \
            pytest.approx(0.9, abs=1e-6)

        # Wall-hold from the ground station, through MAVProxy to the companion
        # (temporarily rejected until a wall is measured).
        assert wait_for(lambda: readings(gcs), START_TIMEOUT_S), comp.stderr()
        ack = user1_until(gcs, lambda a: a.result != TEMPORARILY_REJECTED, 10.0, 1, WALL_M,
                          target_system=1)
        assert ack is not None and ack.result == ACCEPTED, (ack, comp.stderr())
        assert f"ACW: wall-hold on: {WALL_M:.2f} m" in ack.texts, ack
        assert comp.wait_log(f"holding {WALL_M:.2f} m", 5.0), comp.stderr()
        time.sleep(1.0)
        # And off from MAVProxy's own console (its cmdlong module, to target_component).
        console(mp, "long USER_1 0")
        assert comp.wait_log("MAV_CMD_USER_1 (0.0, 0.0) from 255/230: result 0", 5.0), \
            comp.stderr()
        assert comp.wait_log("wall-hold off: ground station", 1.0), comp.stderr()
        r = stop_sim(sim, report)
    finally:
        gcs.close()
    assert_reading_at_the_wall(r)
    assert r["guided_velocity_targets"] >= 5, r["setpoints"]
    assert "Traceback" not in comp.stderr() + mavproxy_output(mp_out)


# --------------------------------------------------------- the ground station


@pytest.fixture(scope="module")
def direct(table_44k_path, tmp_path_factory):
    """One companion with the sim (armed, STABILIZE, wall at WALL_M) behind a Tap, and a
    ground station (255/190) on the companion's udpin port, once it measures the wall."""
    d = SimpleNamespace()
    directory = tmp_path_factory.mktemp("direct")
    d.run = Run(directory)
    d.port = free_udp_port()
    d.config = write_config(directory / "c.toml")
    d.tap = Tap(d.port)
    d.gcs = GroundStation(f"udpout:127.0.0.1:{d.port}")
    try:
        d.sim, d.comp = d.run.sim_and_companion(
            f"udpout:127.0.0.1:{d.tap.port}", f"udpin:127.0.0.1:{d.port}", table_44k_path,
            sim_args=["--wall-m", WALL_M, "--arm", "--seed", SEED + 2],
            companion_args=["--config", d.config])
        d.system_id = d.gcs.wait_for_companion(START_TIMEOUT_S)
        assert d.system_id == 1, d.comp.stderr()
        assert wait_for(lambda: readings(d.gcs), START_TIMEOUT_S), d.comp.stderr()
        yield d
    finally:
        d.gcs.close()
        d.run.stop()
        d.tap.close()


def test_user1_accepted_denied_and_temporarily_rejected_with_the_reason(direct):
    gcs, comp = direct.gcs, direct.comp
    ack = gcs.user1(1, WALL_M)
    assert ack is not None and ack.result == TEMPORARILY_REJECTED, ack
    assert (ack.system_id, ack.component_id) == (1, 191)
    assert "ACW: hold refused: not armed in GUIDED" in ack.texts, ack
    for params, words in [((1, 3.0), "3.00 m not in 0.05-1.50 m"),
                          ((1, 0.1), "0.10 m < safe min"),
                          ((2, WALL_M), "param1 2 (1 on, 0 off)")]:
        ack = gcs.user1(*params)
        assert ack is not None and ack.result == DENIED, (params, ack)
        assert any(words in t for t in ack.texts), (params, ack)

    assert direct.tap.command(mm.MAV_CMD_DO_SET_MODE, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              mm.COPTER_MODE_GUIDED) == mm.MAV_RESULT_ACCEPTED
    assert comp.wait_log("autopilot mode GUIDED", 5.0), comp.stderr()
    t_on = time.monotonic()
    # To every component, as QGroundControl sends some commands: the companion answers.
    ack = gcs.user1(1, WALL_M, target_component=0)
    assert ack is not None and ack.result == ACCEPTED, (ack, comp.stderr())
    assert f"ACW: wall-hold on: {WALL_M:.2f} m" in ack.texts, ack
    def setpoints(since_s):
        return [r[2] for r in direct.tap.rows("companion", mm.SetPositionTargetLocalNed, since_s)]
    assert wait_for(lambda: len(setpoints(t_on)) >= 5, 5.0), comp.stderr()
    for sp in setpoints(t_on):
        assert (sp.target_system, sp.target_component, sp.coordinate_frame, sp.type_mask) == \
            (1, 1, mm.MAV_FRAME_BODY_NED, VELOCITY_TYPE_MASK), sp
    # The set distance is a parameter: its new value is announced.
    assert [h for h in gcs.heard("PARAM_VALUE", t_on, 191) if h.message.param_id ==
            "ACW_HOLD_DIST" and h.message.param_value == float32(WALL_M)]
    t_off = time.monotonic()
    ack = gcs.user1(0)
    assert ack is not None and ack.result == ACCEPTED, ack
    assert "ACW: wall-hold off: ground station" in ack.texts, ack
    time.sleep(0.5)
    assert not setpoints(t_off + 0.2)


@pytest.mark.parametrize("target", ["companion", "every component", "every system"])
def test_param_list_is_answered_in_full(direct, target):
    system_id, component_id = {"companion": (direct.system_id, 191),
                               "every component": (direct.system_id, 0),
                               "every system": (0, 0)}[target]
    params = direct.gcs.request_param_list(target_system=system_id,
                                           target_component=component_id)
    n = len(PARAMETERS)
    assert [p.index for p in params] == list(range(n))        # each once, in order
    assert {p.count for p in params} == {n}
    assert [p.param_id for p in params] == [s.param_id for s in PARAMETERS]
    types = {p.param_id: p.param_type for p in params}
    assert types["ACW_ORIENT"] == types["ACW_SENSOR_ID"] == mavlink.MAV_PARAM_TYPE_INT32
    assert types["ACW_HOLD_DIST"] == types["ACW_MAX_DIST"] == mavlink.MAV_PARAM_TYPE_REAL32
    values = {p.param_id: p.value for p in params}
    assert values["ACW_MAX_DIST"] == 1.5 and values["ACW_ORIENT"] == 0.0


def test_param_set_round_trip_persisted_to_the_config_file(direct):
    gcs, config = direct.gcs, direct.config
    echo = gcs.param_set("ACW_HOLD_KP", 1.2)
    assert echo is not None and echo.value == float32(1.2) and echo.index == 1, echo
    assert gcs.request_param("ACW_HOLD_KP").value == float32(1.2)
    assert wait_for(lambda: read_config(config)["wallhold"]["kp_1_s"] == 1.2, 2.0), \
        config.read_text()
    assert "kp_1_s = 1.2              # gain, (m/s) per m" in config.read_text()
    assert direct.comp.wait_log("parameter set by 255/190", 2.0)
    # An integer parameter, C-cast as ArduPilot encodes it: 3 is 3.0 on the wire.
    echo = gcs.param_set("ACW_SENSOR_ID", 3, param_type=mavlink.MAV_PARAM_TYPE_INT32)
    assert echo is not None and (echo.value, echo.param_type) == (3.0, mavlink.MAV_PARAM_TYPE_INT32)
    assert wait_for(lambda: read_config(config).get("sensor", {}).get("id") == 3, 2.0), \
        config.read_text()
    # A value the companion refuses: the echo is the value in use, with the reason.
    t0 = time.monotonic()
    echo = gcs.param_set("ACW_HOLD_KP", -2.0)
    assert echo is not None and echo.value == float32(1.2), echo
    assert wait_for(lambda: [h for h in gcs.heard("STATUSTEXT", t0, 191)
                             if h.message.text == "ACW: ACW_HOLD_KP = -2.0 refused"], 2.0)
    assert read_config(config)["wallhold"]["kp_1_s"] == 1.2


def test_a_ground_station_not_allowed_is_denied_and_logged(direct):
    with GroundStation(f"udpout:127.0.0.1:{direct.port}", system_id=254) as intruder:
        assert intruder.wait_for_companion(5.0) == direct.system_id
        ack = intruder.user1(1, WALL_M)
        assert ack is not None and ack.result == DENIED, ack
        assert "ACW: MAV_CMD_USER_1 refused: sysid 254 not allowed" in ack.texts, ack
        before = direct.gcs.request_param("ACW_HOLD_KI")
        t_set = time.monotonic()
        echo = intruder.param_set("ACW_HOLD_KI", before.value + 0.25)
        assert echo is not None and echo.value == before.value, (before, echo)
        assert wait_for(lambda: [h for h in intruder.heard("STATUSTEXT", t_set, 191) if
                                 h.message.text == "ACW: ACW_HOLD_KI refused: sysid 254 not allowed"],
                        2.0), intruder.heard("STATUSTEXT", t_set)
        # Reading is allowed: the intruder sees the value in use.
        assert intruder.request_param("ACW_HOLD_KI").value == before.value
    assert direct.gcs.request_param("ACW_HOLD_KI").value == before.value
    assert "ki_1_s2" not in read_config(direct.config)["wallhold"]
    log = direct.comp.stderr()
    assert "MAV_CMD_USER_1 from system 254 component 190 refused: not an allowed ground " \
           "station (security.gcs_system_ids [255])" in log
    assert "PARAM_SET ACW_HOLD_KI from system 254 component 190 refused" in log


def gcs_cli(port: int, *args) -> subprocess.CompletedProcess:
    """``python tests/gcs.py`` as its own process."""
    return subprocess.run([sys.executable, str(ROOT / "tests" / "gcs.py"), "--link",
                           f"udpout:127.0.0.1:{port}", *[str(a) for a in args]],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)


def test_gcs_system_ids_254_allows_254_only(table_44k_path, tmp_path):
    run = Run(tmp_path)
    port = free_udp_port()
    config = write_config(tmp_path / "c.toml", gcs_system_ids=[254])
    try:
        run.sim("--link", f"udpout:127.0.0.1:{port}", "--arm", "--mode-change", "0:GUIDED",
                "--seed", SEED + 3)
        comp = run.companion("--link", f"udpin:127.0.0.1:{port}", "--audio", "null",
                             "--calibration", table_44k_path, "--config", config)
        assert comp.wait_log("started, listening for walls", START_TIMEOUT_S), comp.stderr()
        # Past the authorization: the command is answered on its merits (no audio here).
        with GroundStation(f"udpout:127.0.0.1:{port}", system_id=254) as gcs:
            ack = user1_until(gcs, lambda a: "not armed" not in " ".join(a.texts), 5.0, 1, WALL_M)
            assert ack is not None and ack.result == TEMPORARILY_REJECTED, ack
        # The same from the command line (another process, another socket).
        p = gcs_cli(port, "--system-id", 254, "user1", 1, WALL_M)
        assert p.returncode == 0, p.stderr
        ack = json.loads(p.stdout)
        assert ack["result"] == TEMPORARILY_REJECTED, ack
        assert "ACW: hold refused: no wall measured" in ack["texts"], ack
        p = gcs_cli(port, "--system-id", 254, "set", "ACW_HOLD_KI", 0.75)
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout)["value"] == float32(0.75)
        assert wait_for(lambda: read_config(config)["wallhold"].get("ki_1_s2") == 0.75, 2.0)
        # 255 (the default) is not in the list any more.
        with GroundStation(f"udpout:127.0.0.1:{port}") as gcs:
            ack = gcs.user1(1, WALL_M)
            assert ack is not None and ack.result == DENIED, ack
            assert "ACW: MAV_CMD_USER_1 refused: sysid 255 not allowed" in ack.texts
    finally:
        run.stop()


# -------------------------------------------------------------------- signing


@pytest.fixture(scope="module")
def signed(table_44k_path, tmp_path_factory):
    """A companion with a signing passphrase (audio: none) and the sim, disarmed."""
    s = SimpleNamespace()
    directory = tmp_path_factory.mktemp("signed")
    s.run = Run(directory)
    s.port = free_udp_port()
    s.config = write_config(directory / "c.toml", signing_passphrase=PASSPHRASE)
    try:
        s.run.sim("--link", f"udpout:127.0.0.1:{s.port}", "--seed", SEED + 4)
        s.comp = s.run.companion("--link", f"udpin:127.0.0.1:{s.port}", "--audio", "null",
                                 "--calibration", table_44k_path, "--config", s.config)
        assert s.comp.wait_log("started, listening for walls", START_TIMEOUT_S), s.comp.stderr()
        yield s
    finally:
        s.run.stop()


def signed_gcs(signed, link_id: int, **kw) -> GroundStation:
    return GroundStation(f"udpout:127.0.0.1:{signed.port}",
                         signing_key=key_from_passphrase(PASSPHRASE), signing_link_id=link_id,
                         **kw)


def test_a_signed_ground_station_is_accepted_and_the_companion_signs(signed):
    with signed_gcs(signed, link_id=1) as gcs:
        assert gcs.wait_for_companion(5.0) == 1
        ack = gcs.user1(1, WALL_M)
        assert ack is not None and ack.result == TEMPORARILY_REJECTED, ack  # on its merits
        assert "ACW: hold refused: not armed in GUIDED" in ack.texts, ack
        echo = gcs.param_set("ACW_HOLD_KD", 2.5)
        assert echo is not None and echo.value == 2.5, echo
        assert wait_for(lambda: read_config(signed.config)["wallhold"].get("kd") == 2.5, 2.0)
        heard = gcs.heard(component_id=191)
        counts = gcs.signing_counts
    # pymavlink verified every frame of the companion's with the passphrase's key
    # (it rejects unsigned ones: none came).
    assert len(heard) >= 5 and all(h.signed for h in heard)
    assert counts["good"] >= len(heard) and counts["bad"] == counts["rejected"] == 0, counts


def test_an_unsigned_ground_station_is_denied(signed):
    with GroundStation(f"udpout:127.0.0.1:{signed.port}") as gcs:
        assert gcs.wait_for_companion(5.0) == 1         # signed frames read without a key
        ack = gcs.user1(1, WALL_M)
        assert ack is not None and ack.result == DENIED, ack
        assert "ACW: MAV_CMD_USER_1 refused: not signed" in ack.texts, ack
        before = gcs.request_param("ACW_HOLD_FF")           # reading needs no signature
        t_set = time.monotonic()
        echo = gcs.param_set("ACW_HOLD_FF", before.value / 2)
        assert echo is not None and echo.value == before.value, (before, echo)
        assert wait_for(lambda: [h for h in gcs.heard("STATUSTEXT", t_set, 191)
                                 if h.message.text == "ACW: ACW_HOLD_FF refused: not signed"], 2.0)
    assert "ff" not in read_config(signed.config)["wallhold"]
    log = signed.comp.stderr()
    assert "MAV_CMD_USER_1 from system 255 component 190 refused: not signed" in log
    assert "PARAM_SET ACW_HOLD_FF from system 255 component 190 refused: not signed" in log


def test_a_wrong_key_gets_no_answer_at_all(signed):
    with signed_gcs(signed, link_id=2) as observer, \
            GroundStation(f"udpout:127.0.0.1:{signed.port}", component_id=195,
                          signing_key=key_from_passphrase("wrong"), signing_link_id=3) as wrong:
        assert observer.wait_for_companion(5.0) == 1
        before = observer.request_param("ACW_HOLD_VMAX")
        t0 = time.monotonic()
        assert wrong.user1(1, WALL_M, target_system=1, timeout_s=1.5) is None
        assert wrong.param_set("ACW_HOLD_VMAX", before.value / 2, target_system=1,
                               timeout_s=1.0) is None
        # Nothing was sent to it (the observer hears everything the companion sends) ...
        acks = [h.message for h in observer.heard("COMMAND_ACK", t0, 191)]
        assert not [a for a in acks if a.target_component == 195], acks
        assert observer.request_param("ACW_HOLD_VMAX").value == before.value
        # ... and with the wrong key none of the companion's frames verify.
        assert not wrong.heard(component_id=191)
        assert wrong.signing_counts["bad"] >= 2, wrong.signing_counts
    assert "component 195" not in signed.comp.stderr()


def test_a_replayed_signed_command_is_not_executed_again(signed):
    with signed_gcs(signed, link_id=4) as gcs:
        assert gcs.wait_for_companion(5.0) == 1
        def executed():
            return signed.comp.stderr().count("MAV_CMD_USER_1 (0.0, 0.0) from 255/190")
        before = executed()
        ack, frame = gcs.command_frame(MAV_CMD_USER_1, (0,))
        assert ack is not None and ack.result == ACCEPTED, ack
        assert frame[0] == 0xFD and frame[2] & 0x01          # signed MAVLink 2
        assert wait_for(lambda: executed() == before + 1, 1.0)
        time.sleep(0.3)
        t_replay = time.monotonic()
        gcs.send_bytes(frame)                                 # the same bytes, later
        assert gcs.wait_ack(MAV_CMD_USER_1, t_replay, timeout_s=1.5) is None
        # A fresh command is still executed: the stream goes on.
        assert executed() == before + 1
        ack = gcs.user1(0)
        assert ack is not None and ack.result == ACCEPTED, ack
        assert wait_for(lambda: executed() == before + 2, 1.0)
