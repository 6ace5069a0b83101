"""The companion as any MAVLink peer meets it: it speaks first, answers every command,
serves MAVLink FTP, encodes parameters as the vehicle's ground station reads them.

Real peers over real sockets, each a separate process or an independent MAVLink
implementation: pymavlink ``mavutil`` connections (:mod:`gcs`, and a two-port
``udpin`` router built from them), MAVProxy, the simulated ArduCopter (``python -m
sim``). The companion runs as ``companion run`` (``--audio null`` on the bench: no
autopilot, no microphone, it must answer all the same).
"""

from __future__ import annotations

import os
import threading
import time

import pytest

from gcs import GroundStation, mavlink
from test_companion_run import START_TIMEOUT_S, free_udp_port, wait_for
from test_peers import (SEED, WALL_M, Run, assert_reading_at_the_wall, console,
                        mavproxy_output, needs_mavproxy, stop_sim, wait_output)

from companion.process.params import PARAMETERS
from mavlink_bridge import messages as mm

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
MAV_CMD_GET_HOME_POSITION = 410
#: MAVProxy's `param fetch` over FTP must finish within this (the issue's target).
FTP_FETCH_S = 2.0


@pytest.fixture
def run(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))       # MAVProxy's state and init script
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")
    r = Run(tmp_path)
    yield r
    r.stop()


def bench_companion(run: Run, link: str, table_path, *args):
    """A companion with no autopilot and no microphone (digital silence)."""
    return run.companion("--link", link, "--audio", "null", "--calibration", table_path, *args)


# ------------------------------------------------------------------ speaking first


class UdpinRouter(threading.Thread):
    """Two pymavlink ``udpin`` ports and bytes relayed between them, as a router's UDP
    server endpoints do: a port answers only the address that wrote to it last, and
    sends nothing before anyone has."""

    def __init__(self):
        super().__init__(name="udpin-router", daemon=True)
        from pymavlink import mavutil

        self.ports = (free_udp_port(), free_udp_port())
        self.conns = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}") for p in self.ports]
        self.relayed = [0, 0]
        self._halt = threading.Event()
        self.start()

    def run(self) -> None:
        import select

        socks = {c.port.fileno(): i for i, c in enumerate(self.conns)}
        while not self._halt.is_set():
            ready, _, _ = select.select(list(socks), [], [], 0.05)
            for fd in ready:
                i = socks[fd]
                data = self.conns[i].recv()
                other = self.conns[1 - i]
                if data and other.clients:          # pymavlink udpin: the peers heard
                    other.write(data)
                    self.relayed[i] += 1

    def close(self) -> None:
        self._halt.set()
        self.join(2.0)
        for c in self.conns:
            c.close()


def test_on_udpout_the_companion_speaks_first_to_a_silent_udpin_peer(run, table_44k_path):
    """Heartbeats from start-up with system id 1; parameters and commands answered
    with no autopilot anywhere (a ground station on the bench)."""
    port = free_udp_port()
    gcs = GroundStation(f"udpin:127.0.0.1:{port}", heartbeats=False)
    try:
        t0 = time.monotonic()
        comp = bench_companion(run, f"udpout:127.0.0.1:{port}", table_44k_path)
        assert gcs.wait_for_companion(START_TIMEOUT_S) == 1, comp.stderr()
        hb = gcs.heard("HEARTBEAT", component_id=191)[0]
        assert hb.t_s - t0 < START_TIMEOUT_S
        assert (hb.message.type, hb.message.autopilot) == (mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                           mavlink.MAV_AUTOPILOT_INVALID)
        params = gcs.request_param_list(target_system=1)
        assert sorted(p.index for p in params) == list(range(len(PARAMETERS))), params
        ack = gcs.user1(1, WALL_M, target_system=1)
        assert ack is not None and ack.result == TEMPORARILY_REJECTED, ack
        assert "ACW: hold refused: not armed in GUIDED" in ack.texts, ack
    finally:
        gcs.close()
    assert "Traceback" not in comp.stderr()


def test_behind_mavproxy_out_udpin_the_autopilot_gets_readings(run, table_44k_path, tmp_path):
    """The chain of the issue: autopilot -> MAVProxy (master) -> ``--out udpin:`` ->
    companion on ``udpout:``. MAVProxy sends nothing to an ``--out udpin`` until that
    port is written to: the companion's heartbeats open it."""
    p_master, p_comp = free_udp_port(), free_udp_port()
    report = tmp_path / "sim.json"
    mp, mp_out = run.mavproxy(f"--master=udpin:127.0.0.1:{p_master}",
                              f"--out=udpin:127.0.0.1:{p_comp}")
    sim, comp = run.sim_and_companion(
        f"udpout:127.0.0.1:{p_master}", f"udpout:127.0.0.1:{p_comp}", table_44k_path,
        sim_args=["--wall-m", WALL_M, "--arm", "--report", report, "--seed", SEED + 40])
    assert comp.wait_log("started, listening for walls", START_TIMEOUT_S), \
        comp.stderr() + mavproxy_output(mp_out)
    assert comp.wait_log("wall at", START_TIMEOUT_S), comp.stderr()
    time.sleep(2.0)
    r = stop_sim(sim, report)
    assert_reading_at_the_wall(r)
    assert "Traceback" not in comp.stderr() + mavproxy_output(mp_out)


def test_behind_a_pymavlink_udpin_router_the_autopilot_gets_readings(run, table_44k_path,
                                                                      tmp_path):
    """Both sides of a router are ``udpin`` (mavlink-router's UDP server endpoints): the
    sim and the companion both on ``udpout``, neither hears the other until the
    companion has spoken."""
    router = UdpinRouter()
    report = tmp_path / "sim.json"
    try:
        sim, comp = run.sim_and_companion(
            f"udpout:127.0.0.1:{router.ports[0]}", f"udpout:127.0.0.1:{router.ports[1]}",
            table_44k_path,
            sim_args=["--wall-m", WALL_M, "--arm", "--report", report, "--seed", SEED + 41])
        # On a failure, both sides and the router (this test failed once in CI, the
        # companion hearing no autopilot in 20 s, and never again by hand).
        def both():
            return (f"{comp.stderr()}\n--- sim:\n{sim.stderr()}\n--- router: relayed "
                    f"{router.relayed}, peers {[sorted(c.clients) for c in router.conns]}")
        assert comp.wait_log("started, listening for walls", START_TIMEOUT_S), both()
        assert comp.wait_log("wall at", START_TIMEOUT_S), both()
        time.sleep(2.0)
        r = stop_sim(sim, report)
    finally:
        router.close()
    assert_reading_at_the_wall(r)
    assert min(router.relayed) > 20, router.relayed


def test_it_takes_the_autopilots_system_id_and_says_so(run, table_44k_path):
    """Speaking as 1 until an autopilot of system 7 is heard; then 7, in a STATUSTEXT
    and the log."""
    port = free_udp_port()
    gcs = GroundStation(f"udpin:127.0.0.1:{port}", heartbeats=False)
    ap = GroundStation(f"udpout:127.0.0.1:{port}", system_id=7, component_id=1,
                       heartbeats=False)
    try:
        comp = bench_companion(run, f"udpout:127.0.0.1:{port}", table_44k_path)
        assert gcs.wait_for_companion(START_TIMEOUT_S) == 1, comp.stderr()
        # The "autopilot" writes from its own port to the companion's, as a udpin peer
        # answers (the companion's address is where its heartbeats came from).
        comp_addr = next(iter(gcs._conn.clients))
        stop = threading.Event()

        def autopilot():
            sock = ap._conn.port
            while not stop.is_set():
                frame = ap._conn.mav.heartbeat_encode(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                    mavlink.MAV_STATE_STANDBY).pack(ap._conn.mav)
                sock.sendto(frame, comp_addr)
                stop.wait(0.2)

        t = threading.Thread(target=autopilot, daemon=True)
        t.start()
        try:
            assert comp.wait_log("system id 1 -> 7 (the autopilot's)", START_TIMEOUT_S), \
                comp.stderr()
            t_changed = time.monotonic()
            assert wait_for(lambda: [h for h in gcs.heard("HEARTBEAT", t_changed, 191)
                                     if h.system_id == 7], 3.0), comp.stderr()
            assert wait_for(lambda: [h for h in gcs.heard("STATUSTEXT", component_id=191)
                                     if "system id 1 -> 7" in h.message.text], 3.0)
        finally:
            stop.set()
            t.join(1.0)
    finally:
        gcs.close()
        ap.close()


def test_on_tcp_and_tcpin_it_speaks_as_soon_as_connected(run, table_44k_path):
    """TCP either way, the peer saying nothing: heartbeats arrive all the same."""
    from pymavlink import mavutil

    port = free_udp_port()
    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=255)
    try:
        comp = bench_companion(run, f"tcp:127.0.0.1:{port}", table_44k_path)
        hb = server.recv_match(type="HEARTBEAT", blocking=True, timeout=START_TIMEOUT_S)
        assert hb is not None and hb.get_srcComponent() == 191, comp.stderr()
    finally:
        server.close()
    port2 = free_udp_port()
    bench_companion(run, f"tcpin:127.0.0.1:{port2}", table_44k_path)
    client = None
    deadline = time.monotonic() + START_TIMEOUT_S
    while client is None and time.monotonic() < deadline:
        try:
            client = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port2}", source_system=255,
                                                retries=0, autoreconnect=False)
        except OSError:
            time.sleep(0.2)
    assert client is not None, "the companion's tcpin port did not open"
    try:
        hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
        assert hb is not None and hb.get_srcSystem() == 1 and hb.get_srcComponent() == 191
    finally:
        client.close()


def test_on_a_serial_port_it_speaks_from_start_up(run, table_44k_path):
    """A pseudo-terminal as the serial port (pyserial opens it like /dev/ttyAMA0)."""
    from pymavlink.dialects.v20 import ardupilotmega as d

    master, slave = os.openpty()
    try:
        bench_companion(run, f"{os.ttyname(slave)},115200", table_44k_path)
        parser = d.MAVLink(None)
        parser.robust_parsing = True
        deadline = time.monotonic() + START_TIMEOUT_S
        heartbeat = None
        os.set_blocking(master, False)
        while heartbeat is None and time.monotonic() < deadline:
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                time.sleep(0.05)
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 191:
                    heartbeat = msg
        assert heartbeat is not None and heartbeat.get_srcSystem() == 1
    finally:
        os.close(master)
        os.close(slave)


# ------------------------------------------------------------------ the command protocol


@pytest.fixture(scope="module")
def bench(table_44k_path, tmp_path_factory):
    """One companion on the bench (no autopilot) on udpout to a silent pymavlink udpin
    ground station, which may then send anything."""
    directory = tmp_path_factory.mktemp("bench")
    r = Run(directory)
    port = free_udp_port()
    gcs = GroundStation(f"udpin:127.0.0.1:{port}", heartbeats=False)
    try:
        comp = bench_companion(r, f"udpout:127.0.0.1:{port}", table_44k_path)
        assert gcs.wait_for_companion(START_TIMEOUT_S) == 1, comp.stderr()
        yield gcs, comp
    finally:
        gcs.close()
        r.stop()


@pytest.mark.parametrize("command", [mavlink.MAV_CMD_USER_2, MAV_CMD_GET_HOME_POSITION,
                                     mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 12345])
def test_a_command_it_does_not_do_is_unsupported(bench, command):
    gcs, _ = bench
    ack = gcs.command(command, (1,), target_system=1, timeout_s=2.0)
    assert ack is not None and ack.result == UNSUPPORTED, ack
    ack = gcs.command_int(command, (1,), target_system=1, timeout_s=2.0)
    assert ack is not None and ack.result == UNSUPPORTED, ack


def test_broadcasts_it_does_not_handle_get_no_answer(bench):
    gcs, _ = bench
    for system, component in ((0, 0), (1, 0), (0, 191)):
        ack = gcs.command(mavlink.MAV_CMD_USER_2, (1,), target_system=system,
                          target_component=component, timeout_s=1.0)
        assert ack is None, (system, component, ack)
    # ... and a command for another component of the vehicle is not ours either.
    assert gcs.command(mavlink.MAV_CMD_USER_2, (1,), target_system=1, target_component=1,
                       timeout_s=1.0) is None


def test_command_int_user1_is_handled_as_command_long(bench):
    gcs, _ = bench
    ack = gcs.command_int(mavlink.MAV_CMD_USER_1, (1, WALL_M), target_system=1)
    assert ack is not None and ack.result == TEMPORARILY_REJECTED, ack
    assert "ACW: hold refused: not armed in GUIDED" in ack.texts, ack
    ack = gcs.command_int(mavlink.MAV_CMD_USER_1, (2, WALL_M), target_system=1)
    assert ack is not None and ack.result == DENIED and any("param1" in t for t in ack.texts)


def request(gcs, msg_id: int, kind: str, target_component: int = 191):
    """``MAV_CMD_REQUEST_MESSAGE`` for ``msg_id``: (ack, the first ``kind`` heard after it)."""
    t0 = time.monotonic()
    ack = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, (msg_id,), target_system=1,
                      target_component=target_component, timeout_s=2.0)
    got = wait_for(lambda: gcs.heard(kind, t0, 191), 2.0)
    return ack, (got[0].message if got else None)


def test_request_message_heartbeat_protocol_and_autopilot_version(bench):
    gcs, _ = bench
    ack, hb = request(gcs, mavlink.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT")
    assert ack is not None and ack.result == ACCEPTED and hb is not None
    ack, version = request(gcs, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, "AUTOPILOT_VERSION")
    assert ack is not None and ack.result == ACCEPTED, ack
    caps = version.capabilities
    for bit in (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mavlink.MAV_PROTOCOL_CAPABILITY_FTP,
                mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST):
        assert caps & bit, (bin(caps), bit)
    assert not caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert version.flight_sw_version >> 24 == 0 and (version.flight_sw_version >> 16) & 255 == 1
    # PROTOCOL_VERSION is <wip/> in common.xml: pymavlink's dialect may not know it
    # (then it is an UNKNOWN_300 there), unless mavlink_bridge registered it.
    for command, params in ((mavlink.MAV_CMD_REQUEST_MESSAGE, (mm.MSG_ID_PROTOCOL_VERSION,)),
                            (mm.MAV_CMD_REQUEST_PROTOCOL_VERSION, (1,))):
        t0 = time.monotonic()
        ack = gcs.command(command, params, target_system=1, timeout_s=2.0)
        assert ack is not None and ack.result == ACCEPTED, (command, ack)
        # (pymavlink gives an unknown message no sender: only the companion talks here.)
        assert wait_for(lambda: [h for h in gcs.heard(since_s=t0)
                                 if h.type in ("PROTOCOL_VERSION", "UNKNOWN_300")], 2.0), \
            [h.type for h in gcs.heard(since_s=t0)]


def test_request_message_distance_sensor_and_what_it_cannot_send(bench):
    gcs, _ = bench
    # No autopilot on the bench: no reading has been sent, so there is none to repeat
    # yet (tests/test_component.py checks the one sent last comes back).
    assert not gcs.heard("DISTANCE_SENSOR", component_id=191)
    ack = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR,),
                      target_system=1, timeout_s=2.0)
    assert ack is not None and ack.result == TEMPORARILY_REJECTED, ack
    ack = gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,),
                      target_system=1, timeout_s=2.0)
    assert ack is not None and ack.result == DENIED, ack
    # A broadcast request for a message it cannot send: no answer; for one it can: sent.
    assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,),
                       target_system=1, target_component=0, timeout_s=1.0) is None
    ack, hb = request(gcs, mavlink.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT", target_component=0)
    assert ack is not None and ack.result == ACCEPTED and hb is not None


def test_a_refused_parameter_value_is_said_with_the_acw_prefix(bench):
    gcs, comp = bench
    t0 = time.monotonic()
    before = gcs.request_param("ACW_HOLD_VMAX", target_system=1)
    echo = gcs.param_set("ACW_HOLD_VMAX", -1.0, target_system=1)
    assert echo is not None and echo.value == before.value
    texts = wait_for(lambda: [h.message.text for h in gcs.heard("STATUSTEXT", t0, 191)
                              if "ACW_HOLD_VMAX" in h.message.text], 2.0)
    assert texts and all(t.startswith("ACW: ") for t in texts), texts


# ------------------------------------------------------------------ MAVProxy and FTP


@needs_mavproxy
def test_mavproxy_param_fetch_over_ftp_is_immediate_on_the_bench(run, table_44k_path, tmp_path):
    """MAVProxy with its default modules (FTP first): ``param fetch`` gets the whole
    table as ``@PARAM/param.pck`` in under 2 s, and ``param set`` works at once."""
    port = free_udp_port()
    config = tmp_path / "c.toml"
    config.write_text("[wallhold]\nkp_1_s = 0.8 # gain\n")
    mp, mp_out = run.mavproxy(f"--master=udpin:127.0.0.1:{port}", "--target-system=1",
                              "--target-component=191", console=True,
                              default_modules=None)
    comp = bench_companion(run, f"udpout:127.0.0.1:{port}", table_44k_path, "--config", config)
    assert wait_output(mp_out, "Detected vehicle 1:191", START_TIMEOUT_S), \
        mavproxy_output(mp_out)
    t0 = time.monotonic()
    console(mp, "param fetch")
    n = len(PARAMETERS)
    assert wait_output(mp_out, f"Received {n} parameters (ftp)", FTP_FETCH_S), \
        mavproxy_output(mp_out)
    print(f"\nMAVProxy param fetch over FTP: {time.monotonic() - t0:.2f} s")
    shown_at = len(mavproxy_output(mp_out))
    console(mp, "param set ACW_HOLD_KP 0.9")
    assert comp.wait_log("parameter set by 255/230", 2.0), \
        comp.stderr() + mavproxy_output(mp_out)[shown_at:]
    assert "Unable to find parameter" not in mavproxy_output(mp_out)
    assert "Traceback" not in comp.stderr() + mavproxy_output(mp_out)


@needs_mavproxy
def test_mavproxy_ftp_gets_a_nak_at_once_for_files_it_does_not_have(run, table_44k_path):
    port = free_udp_port()
    mp, mp_out = run.mavproxy(f"--master=udpin:127.0.0.1:{port}", "--target-system=1",
                              "--target-component=191", console=True, default_modules=None)
    bench_companion(run, f"udpout:127.0.0.1:{port}", table_44k_path)
    assert wait_output(mp_out, "Detected vehicle 1:191", START_TIMEOUT_S), \
        mavproxy_output(mp_out)
    console(mp, "ftp get /APM/nothing.txt")
    assert wait_output(mp_out, "ftp open failed", 2.0), mavproxy_output(mp_out)
    console(mp, "ftp list @PARAM")
    assert wait_output(mp_out, "param.pck\t", 2.0), mavproxy_output(mp_out)


# ------------------------------------------------------------------ parameter encoding


def px4_autopilot(stop: threading.Event, target) -> threading.Thread:
    """Heartbeats of a PX4 autopilot (system 1, component 1) sent to ``target``."""
    from pymavlink.dialects.v20 import ardupilotmega as d
    import socket

    def loop():
        mav = d.MAVLink(None, srcSystem=1, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            while not stop.is_set():
                frame = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                             mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16,
                                             mavlink.MAV_STATE_STANDBY).pack(mav)
                sock.sendto(frame, target())
                stop.wait(0.2)

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def test_on_px4_integer_parameters_are_bytewise(run, table_44k_path, tmp_path):
    """QGroundControl reads INT32 parameters bytewise on PX4: ACW_ORIENT 0 and ACW_SENSOR_ID
    are sent as their bits; a bytewise write is read as such."""
    import struct

    port = free_udp_port()
    gcs = GroundStation(f"udpin:127.0.0.1:{port}", heartbeats=False)
    stop = threading.Event()
    config = tmp_path / "c.toml"
    config.write_text("[sensor]\nid = 3\n")
    try:
        comp = bench_companion(run, f"udpout:127.0.0.1:{port}", table_44k_path, "--config",
                               config)
        assert gcs.wait_for_companion(START_TIMEOUT_S) == 1, comp.stderr()
        c_cast = gcs.request_param("ACW_SENSOR_ID", target_system=1)
        assert c_cast.value == 3.0                     # C-cast before any autopilot
        px4_autopilot(stop, lambda: next(iter(gcs._conn.clients)))
        assert comp.wait_log("started, listening for walls", START_TIMEOUT_S), comp.stderr()
        bytewise = gcs.request_param("ACW_SENSOR_ID", target_system=1)
        assert struct.pack("<f", bytewise.value) == struct.pack("<i", 3), bytewise
        ack, version = request(gcs, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, "AUTOPILOT_VERSION")
        assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        five = struct.unpack("<f", struct.pack("<i", 5))[0]
        echo = gcs.param_set("ACW_SENSOR_ID", five, param_type=mavlink.MAV_PARAM_TYPE_INT32,
                             target_system=1)
        assert echo is not None and struct.pack("<f", echo.value) == struct.pack("<i", 5), echo
        assert comp.wait_log("parameter set by 255/190", 2.0), comp.stderr()
        # Saved right after that log line: wait for the file.
        assert wait_for(lambda: "id = 5" in config.read_text(), 2.0), config.read_text()
    finally:
        stop.set()
        gcs.close()
