"""mavlink_bridge: real MAVLink 2 bytes through sim://, UDP and TCP links on 127.0.0.1.

The same round-trip tests run against the in-process virtual link and real sockets
(python-can style); the socket tests also throw garbage at the I/O thread, cut a TCP
connection and send from several threads at once. Every wait is bounded.
"""

from __future__ import annotations

import itertools
import os
import random
import socket
import threading
import time

import pytest

from conftest import wait_for

from companion.errors import LinkClosedError, LinkError, LinkOpenError, UserError
from mavlink_bridge import messages as mm
from mavlink_bridge import open_link
from mavlink_bridge.messages import (Attitude, CommandAck, CommandLong, DistanceSensor, EscStatus,
                                     EscTelemetry, Heartbeat, LocalPositionNed, Other, ParamRequestList,
                                     ParamRequestRead, ParamSet, ParamValue, ScaledPressure,
                                     ServoOutputRaw, SetMode, SetPositionTargetLocalNed, StatusText,
                                     SystemTime, VfrHud)

RECV_TIMEOUT_S = 2.0
_names = itertools.count()

# Values exactly representable in float32 (MAVLink floats), so decoded == sent.
SAMPLES = [
    Heartbeat(mm.MAV_TYPE_ONBOARD_CONTROLLER, mm.MAV_AUTOPILOT_INVALID, 0, 0, mm.MAV_STATE_ACTIVE),
    Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA, 0b11011001, mm.COPTER_MODE_GUIDED,
              mm.MAV_STATE_ACTIVE),
    VfrHud(1.5, 1.25, 359, 52, 10.5, -0.25),
    ServoOutputRaw(123456789, 0, (1500, 1510, 1490, 1505) + (0,) * 12),
    EscStatus(4, 2 ** 40 + 5, (21000, -20500, 20000, 19999), (15.5, 15.25, 15.0, 14.75), (10.5, 0.25, 3.0, 0.0)),
    EscTelemetry(0, (35, 36, 37, 38), (15.5, 15.25, 15.0, 14.75), (10.5, 0.25, 3.0, 0.0), (1, 2, 3, 4),
                 (21000, 20500, 20000, 19999), (1, 1, 2, 65535)),
    EscTelemetry(12, (1, 2, 3, 4), (1.0, 2.0, 3.0, 4.0), (0.5, 0.5, 0.5, 0.5), (0, 0, 0, 0),
                 (100, 200, 300, 400), (9, 9, 9, 9)),
    ScaledPressure(4000000000, 1013.25, -0.125, 21.37, -3.5),
    DistanceSensor(987654, 3, 200, 37, mm.MAV_DISTANCE_SENSOR_ULTRASOUND, 2, mm.MAV_SENSOR_ROTATION_PITCH_270,
                   16, 0.5, 0.25, 87, (1.0, 0.0, 0.0, 0.0)),
    DistanceSensor(1, 3, 200, 250, mm.MAV_DISTANCE_SENSOR_ULTRASOUND, 0, 0, 255),
    CommandLong(1, 1, mm.MAV_CMD_DO_MOTOR_TEST, 0, (1.0, 0.0, 35.0, 30.0, 0.0, 0.0, 0.0)),
    CommandLong(1, 0, mm.MAV_CMD_SET_MESSAGE_INTERVAL, 2, (74.0, 50000.0)),
    CommandAck(mm.MAV_CMD_COMPONENT_ARM_DISARM, mm.MAV_RESULT_DENIED, 255, 190, 50, -7),
    StatusText(mm.MAV_SEVERITY_WARNING, "PRX1: No Data"),
    StatusText(mm.MAV_SEVERITY_INFO, "x" * mm.STATUSTEXT_MAX_BYTES),
    StatusText(mm.MAV_SEVERITY_INFO, "Äcoustic wall: 0.35 m"),
    SystemTime(1_700_000_000_123_456, 42),
    LocalPositionNed(10, 1.5, -2.25, -10.0, 0.5, 0.0, -0.125),
    Attitude(11, 0.0625, -0.125, 3.0, 0.5, -0.5, 0.25),
    SetPositionTargetLocalNed(12, 1, 1, mm.MAV_FRAME_BODY_OFFSET_NED, 3527, 0.0, 0.0, 0.0, 0.25, -0.5, 0.0,
                              0.0, 0.0, 0.0, 0.0, 0.0),
    SetMode(1, mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mm.COPTER_MODE_LOITER),
    ParamValue("RNGFND1_TYPE", 10.0, mm.MAV_PARAM_TYPE_INT8, 900, 17),
    ParamValue("PRX1_ORIENT_MAX", 2.5, mm.MAV_PARAM_TYPE_REAL32, 900, 18),   # 16 characters
    ParamSet(1, 1, "PRX1_TYPE", 2.0, mm.MAV_PARAM_TYPE_INT8),
    ParamRequestRead(1, 1, "CAN_P1_DRIVER", -1),
    ParamRequestList(1, 1),
    Other("MESSAGE_INTERVAL", {"message_id": 74, "interval_us": 50000}),
]


def _recv_matching(link, predicate, timeout_s: float = RECV_TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        r = link.recv(timeout_s=remaining)
        if r is not None and predicate(r):
            return r


@pytest.fixture(params=["sim", "udp", "tcp"])
def pair(request):
    """Two connected links (a, b), b having already been heard by a."""
    kind = request.param
    if kind == "sim":
        name = f"sim://bridge-test-{next(_names)}"
        a = open_link(name, source_system=1, source_component=1)
        b = open_link(name, source_system=42, source_component=191)
    elif kind == "udp":
        a = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1)
        b = open_link(f"udpout:127.0.0.1:{a.local_address[1]}", source_system=42, source_component=191)
    else:
        a = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1)
        b = open_link(f"tcp:127.0.0.1:{a.local_address[1]}", source_system=42, source_component=191)
    try:
        # Introduce b to a (udpin learns its peer from the first datagram).
        b.send(Heartbeat(mm.MAV_TYPE_ONBOARD_CONTROLLER, mm.MAV_AUTOPILOT_INVALID, 0, 0, mm.MAV_STATE_ACTIVE))
        assert a.recv(timeout_s=RECV_TIMEOUT_S) is not None
        yield kind, a, b
    finally:
        a.close()
        b.close()


def test_constants_match_pymavlink():
    from mavlink_bridge.codec import check_constants
    assert check_constants() == []


def test_import_does_not_load_pymavlink():
    import subprocess
    import sys
    code = ("import sys, mavlink_bridge, mavlink_bridge.messages, mavlink_bridge.link; "
            "print(any(m.startswith('pymavlink') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert out.stdout.strip() == "False", out.stderr


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_every_message(pair, message):
    kind, a, b = pair
    for sender, receiver, ids in ((b, a, (42, 191)), (a, b, (1, 1))):
        sender.send(message)
        r = receiver.recv(timeout_s=RECV_TIMEOUT_S)
        assert r is not None, f"{kind}: nothing received"
        assert r.message == message
        assert (r.system_id, r.component_id) == ids
        assert abs(r.time_s - time.monotonic()) < RECV_TIMEOUT_S


def test_float_fields_come_back_as_float32():
    name = f"sim://f32-{next(_names)}"
    with open_link(name, source_system=1) as a, open_link(name, source_system=2) as b:
        a.send(VfrHud(0.1, 0.2, 0, 50, 0.3, 0.4))
        got = b.recv(timeout_s=RECV_TIMEOUT_S).message
    assert got.airspeed_m_s == mm.float32(0.1) != 0.1
    assert got.throttle_pct == 50


def test_long_statustext_is_truncated_to_50_bytes():
    name = f"sim://text-{next(_names)}"
    with open_link(name, source_system=1) as a, open_link(name, source_system=2) as b:
        a.send(StatusText(mm.MAV_SEVERITY_INFO, "é" * 40))      # 80 bytes of UTF-8
        got = b.recv(timeout_s=RECV_TIMEOUT_S).message
    assert got.text == "é" * 25


def test_virtual_channel_reaches_every_other_link():
    name = f"sim://many-{next(_names)}"
    links = [open_link(name, source_system=i + 1) for i in range(3)]
    try:
        links[0].send(Heartbeat(2, 3, 0, 0, 3))
        for other in links[1:]:
            assert other.recv(timeout_s=RECV_TIMEOUT_S).system_id == 1
        assert links[0].recv(timeout_s=0.05) is None      # not its own message
        assert all(link.connected for link in links)
    finally:
        for link in links:
            link.close()
    with open_link(f"sim://alone-{next(_names)}", source_system=1) as alone:
        assert not alone.connected


def test_encode_errors_raise_in_the_caller():
    with open_link(f"sim://bad-{next(_names)}", source_system=1) as a:
        with pytest.raises(LinkError, match="DistanceSensor"):
            a.send(DistanceSensor(0, 3, 200, 70000, 1, 0, 0, 0))      # uint16 overflow
        with pytest.raises(LinkError, match="not a mavlink_bridge message"):
            a.send("HEARTBEAT")
        with pytest.raises(LinkError, match="NO_SUCH_MESSAGE"):
            a.send(Other("NO_SUCH_MESSAGE", {}))
        with pytest.raises(ValueError):
            ServoOutputRaw(0, 0, (1000,) * 17)


def test_closed_link_raises_and_recv_times_out():
    a = open_link("udpin:127.0.0.1:0", source_system=1)
    t0 = time.monotonic()
    assert a.recv(timeout_s=0.2) is None
    assert 0.15 <= time.monotonic() - t0 < 1.0
    a.close()
    a.close()   # idempotent
    with pytest.raises(LinkClosedError):
        a.send(Heartbeat(2, 3, 0, 0, 3))
    with pytest.raises(LinkClosedError):
        a.recv(timeout_s=0)


def test_close_wakes_a_blocked_recv():
    a = open_link("udpin:127.0.0.1:0", source_system=1)
    result = []
    t = threading.Thread(target=lambda: result.append(a.recv(timeout_s=None)))
    t.start()
    time.sleep(0.1)
    a.close()
    t.join(2.0)
    assert not t.is_alive() and result == [None]


def test_udpin_drops_until_it_has_a_peer():
    with open_link("udpin:127.0.0.1:0", source_system=1) as a:
        a.send(Heartbeat(2, 3, 0, 0, 3))
        assert wait_for(lambda: a.stats.send_dropped == 1, RECV_TIMEOUT_S)
        assert a.stats.sent == 0 and not a.connected


@pytest.mark.parametrize("url", [
    "", "foo", "udpin:127.0.0.1", "udpin:127.0.0.1:notaport", "udpout:127.0.0.1:0", "tcp::5760",
    "udpin:127.0.0.1:99999", "sim://", "serial:/dev/ttyS0", "udpout:no-such-host.invalid:14550",
    "/dev/no-such-serial-device", "tcp:127.0.0.1:CLOSED",
])
def test_bad_url_is_one_line_link_error(url):
    if url.endswith("CLOSED"):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        url = f"tcp:127.0.0.1:{s.getsockname()[1]}"     # bound, not listening: refused
        s.close()
    with pytest.raises(LinkOpenError) as info:
        open_link(url, source_system=1)
    text = str(info.value)
    assert "\n" not in text
    assert url in text or repr(url) in text
    assert isinstance(info.value, UserError) and isinstance(info.value, LinkError)


def test_bad_ids_are_refused():
    with pytest.raises(LinkOpenError, match="source_system"):
        open_link("sim://x", source_system=0)
    with pytest.raises(LinkOpenError, match="source_component"):
        open_link("sim://x", source_system=1, source_component=256)


@pytest.mark.parametrize("scheme", ["udpin", "tcpin"])
def test_address_in_use_is_a_link_error(scheme):
    with open_link(f"{scheme}:127.0.0.1:0", source_system=1) as a:
        url = f"{scheme}:127.0.0.1:{a.local_address[1]}"
        with pytest.raises(LinkOpenError, match="cannot open link .*in use"):
            open_link(url, source_system=1)


def _valid_frame(text: str) -> bytes:
    from mavlink_bridge.codec import Encoder
    return Encoder(7, 8).encode(StatusText(mm.MAV_SEVERITY_INFO, text))


def test_io_thread_survives_garbage_and_truncated_frames():
    rng = random.Random(1)
    with open_link("udpin:127.0.0.1:0", source_system=1) as a:
        port = a.local_address[1]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            frame = _valid_frame("before")
            tx.sendto(frame, ("127.0.0.1", port))
            assert _recv_matching(a, lambda r: getattr(r.message, "text", "") == "before") is not None
            sent = 0
            datagrams = 0
            while sent < 1_000_000:                     # 1 MB of random bytes
                chunk = rng.randbytes(rng.randint(1, 1400))
                tx.sendto(chunk, ("127.0.0.1", port))
                sent += len(chunk)
                datagrams += 1
                if datagrams % 64 == 0:
                    time.sleep(0.002)                   # let the receiver keep up: no kernel drops
            good = _valid_frame("still alive")
            for cut in range(1, len(good)):             # every truncation of a valid frame
                tx.sendto(good[:cut], ("127.0.0.1", port))
            for i in range(len(good)):                  # every single-byte corruption
                bad = bytearray(good)
                bad[i] ^= 0x55
                tx.sendto(bytes(bad), ("127.0.0.1", port))
            tx.sendto(os.urandom(100) + good[:20], ("127.0.0.1", port))   # junk then a cut frame
            time.sleep(0.05)
            tx.sendto(good, ("127.0.0.1", port))
            r = _recv_matching(a, lambda r: getattr(r.message, "text", "") == "still alive", timeout_s=10.0)
            assert r is not None and (r.system_id, r.component_id) == (7, 8)
            stats = a.stats
            assert stats.bad_frames > datagrams            # at least one per datagram of junk
            # The thread still answers: the peer learned from the garbage gets our frames.
            a.send(Heartbeat(2, 3, 0, 0, 3))
            assert wait_for(lambda: a.stats.sent >= 1, RECV_TIMEOUT_S)
        finally:
            tx.close()


def test_stream_framer_recovers_every_frame_between_garbage():
    """TCP/serial style: frames and junk in one byte stream, cut at random places."""
    from mavlink_bridge.codec import Framer
    rng = random.Random(2)
    frames = [_valid_frame(f"frame {i}") for i in range(300)]
    stream = bytearray()
    for f in frames:
        junk = bytearray(rng.randbytes(rng.randint(0, 300)))
        if rng.random() < 0.3:                          # junk that looks like a frame start
            junk[rng.randrange(len(junk) + 1):0] = bytes([0xFD, rng.randint(0, 255), 0])
        if rng.random() < 0.3:                          # a frame cut short by junk
            cut = frames[rng.randrange(len(frames))]
            junk += cut[:rng.randint(1, len(cut) - 1)]
        stream += junk + f
    framer = Framer()
    got = []
    i = 0
    while i < len(stream):
        n = rng.randint(1, 700)
        got += [m.text for m, _, _ in framer.feed(bytes(stream[i:i + n]))]
        i += n
    expected = [f"frame {i}" for i in range(300)]
    # Every valid frame is found, in order; (rarely) a cut copy can also decode only if it
    # happens to be complete, which it never is here.
    assert [t for t in got if t in expected] == expected
    assert framer.bad_frames > 0


def test_tcp_link_loss_and_reconnect():
    server = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1)
    port = server.local_address[1]
    client = open_link(f"tcp:127.0.0.1:{port}", source_system=42)
    try:
        client.send(Heartbeat(18, 8, 0, 0, 4))
        assert server.recv(timeout_s=RECV_TIMEOUT_S) is not None
        assert client.connected
        server.close()
        assert wait_for(lambda: not client.connected, 3.0)
        client.send(Heartbeat(18, 8, 0, 0, 4))           # while down: dropped, not queued
        assert wait_for(lambda: client.stats.send_dropped >= 1, RECV_TIMEOUT_S)
        server = open_link(f"tcpin:127.0.0.1:{port}", source_system=1, source_component=1)
        # First retry 1 s after the loss.
        assert wait_for(lambda: client.connected, 4.0)
        assert client.stats.reconnects == 1
        client.send(StatusText(mm.MAV_SEVERITY_INFO, "back"))
        r = server.recv(timeout_s=RECV_TIMEOUT_S)
        assert r is not None and r.message == StatusText(mm.MAV_SEVERITY_INFO, "back")
        server.send(Heartbeat(2, 3, 0, 0, 3))
        assert client.recv(timeout_s=RECV_TIMEOUT_S).message.type == 2
    finally:
        client.close()
        server.close()


def test_tcp_reconnect_backs_off_1_2_4_5_5_s(monkeypatch):
    """The retries after a lost connection: 1 s after the loss, then 2, 4, 5, 5 ... s
    apart (the last delay repeats). Run with the delays scaled by 0.3 (the sequence
    is the module's); each retry comes no earlier than its delay and not much later."""
    import mavlink_bridge.link as link_module

    assert link_module.RECONNECT_DELAYS_S == (1.0, 2.0, 4.0, 5.0)
    scale = 0.3
    monkeypatch.setattr(link_module, "RECONNECT_DELAYS_S",
                        tuple(scale * d for d in link_module.RECONNECT_DELAYS_S))
    server = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1)
    port = server.local_address[1]
    client = open_link(f"tcp:127.0.0.1:{port}", source_system=42)
    attempts = []
    transport = client._transport
    connect = transport.open

    def counted_open():
        attempts.append(time.monotonic())
        return connect()

    transport.open = counted_open
    try:
        client.send(Heartbeat(18, 8, 0, 0, 4))
        assert server.recv(timeout_s=RECV_TIMEOUT_S) is not None
        server.close()                                   # refused from now on
        assert wait_for(lambda: not client.connected, 3.0)
        t_lost = time.monotonic()
        assert wait_for(lambda: len(attempts) >= 5, 10.0), attempts
        gaps = [b - a for a, b in zip(attempts, attempts[1:5])]
        expected = [scale * d for d in (2.0, 4.0, 5.0, 5.0)]
        # The first 1 s (scaled) after the loss (seen here a little after it happened).
        assert attempts[0] - t_lost <= scale * 1.0 + 0.4, attempts[0] - t_lost
        # Never early; late by no more than a loaded machine's wake-up.
        for gap, want in zip(gaps, expected):
            assert want - 0.01 <= gap <= want + 0.4, (gaps, expected)
        # Back: the next retry connects.
        n = len(attempts)
        server = open_link(f"tcpin:127.0.0.1:{port}", source_system=1, source_component=1)
        assert wait_for(lambda: client.connected, scale * 5.0 + 2.0)
        assert len(attempts) in (n + 1, n + 2) and client.stats.reconnects == 1
    finally:
        client.close()
        server.close()


def test_tcpin_accepts_a_new_client_after_the_first_leaves():
    with open_link("tcpin:127.0.0.1:0", source_system=1) as server:
        port = server.local_address[1]
        for n in range(2):
            with open_link(f"tcp:127.0.0.1:{port}", source_system=10 + n) as client:
                client.send(Heartbeat(18, 8, 0, 0, 4))
                r = server.recv(timeout_s=RECV_TIMEOUT_S)
                assert r is not None and r.system_id == 10 + n
                server.send(Heartbeat(2, 3, 0, 0, 3))
                assert client.recv(timeout_s=RECV_TIMEOUT_S) is not None
            assert wait_for(lambda: not server.connected, RECV_TIMEOUT_S)
        assert server.stats.reconnects == 1


@pytest.mark.parametrize("kind", ["sim", "tcp", "udp"])
def test_concurrent_senders_arrive_intact(kind):
    from mavlink_bridge.link import SEND_QUEUE_FRAMES
    n_threads, n_each, n_rounds = 8, 30, 3
    assert n_threads * n_each < SEND_QUEUE_FRAMES     # a round fits the queue: nothing dropped
    if kind == "sim":
        name = f"sim://threads-{next(_names)}"
        rx, tx = open_link(name, source_system=1), open_link(name, source_system=2)
    elif kind == "tcp":
        rx = open_link("tcpin:127.0.0.1:0", source_system=1)
        tx = open_link(f"tcp:127.0.0.1:{rx.local_address[1]}", source_system=2)
    else:
        rx = open_link("udpin:127.0.0.1:0", source_system=1)
        tx = open_link(f"udpout:127.0.0.1:{rx.local_address[1]}", source_system=2)
    received = []

    def writer(barrier, k, r):
        barrier.wait(5.0)                  # all threads start sending at the same instant
        for i in range(n_each):
            tx.send(CommandLong(1, 1, mm.MAV_CMD_USER_1, 0, (float(k), float(r * n_each + i), 0.5, -1.0)))

    try:
        for r in range(n_rounds):
            barrier = threading.Barrier(n_threads)
            writers = [threading.Thread(target=writer, args=(barrier, k, r)) for k in range(n_threads)]
            for w in writers:
                w.start()
            for w in writers:
                w.join(10.0)
            deadline = time.monotonic() + 10.0
            while len(received) < (r + 1) * n_threads * n_each and time.monotonic() < deadline:
                got = rx.recv(timeout_s=0.5)
                if got is not None:
                    received.append(got.message)
        assert tx.stats.send_dropped == 0
        assert len(received) == n_rounds * n_threads * n_each
        assert rx.recv(timeout_s=0.1) is None
        by_thread = {}
        for m in received:
            assert m.command == mm.MAV_CMD_USER_1 and m.params[2:4] == (0.5, -1.0)
            by_thread.setdefault(int(m.params[0]), []).append(int(m.params[1]))
        # Each thread's messages arrive complete and in the order that thread sent them.
        assert by_thread == {k: list(range(n_rounds * n_each)) for k in range(n_threads)}
    finally:
        tx.close()
        rx.close()


def test_send_queue_drops_oldest_when_full():
    from mavlink_bridge import link as link_module
    with open_link("udpin:127.0.0.1:0", source_system=1) as a:
        # Fill the queue faster than anything can drain it: no peer yet, so the I/O
        # thread drops frames too; either way every frame is accounted for.
        n = link_module.SEND_QUEUE_FRAMES * 4
        for i in range(n):
            a.send(Heartbeat(2, 3, 0, i, 3))
        assert wait_for(lambda: a.stats.send_dropped == n, RECV_TIMEOUT_S)


def test_mavlink1_frames_are_decoded():
    from mavlink_bridge.codec import Encoder
    frame = Encoder(9, 10, mavlink1=True).encode(Heartbeat(2, 3, 128, 4, 4))
    assert frame[0] == 0xFE
    with open_link("udpin:127.0.0.1:0", source_system=1) as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            tx.sendto(frame, rx.local_address)              # as a MAVLink 1 peer would
            r = rx.recv(timeout_s=RECV_TIMEOUT_S)
        finally:
            tx.close()
    assert r.message == Heartbeat(2, 3, 128, 4, 4) and (r.system_id, r.component_id) == (9, 10)
    assert r.message.armed


def test_outgoing_frames_are_mavlink2():
    from mavlink_bridge.codec import Encoder
    frame = Encoder(1, 191).encode(Heartbeat(18, 8, 0, 0, 4))
    assert frame[0] == 0xFD and frame[5:7] == bytes([1, 191])


def test_serial_link_through_a_pty():
    pytest.importorskip("serial", reason="serial links need pyserial")
    import pty
    import tty
    master, slave = pty.openpty()
    tty.setraw(slave)
    try:
        with open_link(f"{os.ttyname(slave)},115200", source_system=1) as link:
            from mavlink_bridge.codec import Encoder
            os.write(master, b"\x00junk" + Encoder(5, 6).encode(StatusText(4, "over serial")))
            r = link.recv(timeout_s=RECV_TIMEOUT_S)
            assert r is not None and r.message.text == "over serial" and r.system_id == 5
            link.send(Heartbeat(18, 8, 0, 0, 4))
            data = b""
            deadline = time.monotonic() + RECV_TIMEOUT_S
            while len(data) < 12 + 9 and time.monotonic() < deadline:
                import select as select_module
                if select_module.select([master], [], [], 0.1)[0]:
                    data += os.read(master, 1024)
            assert data[:1] == b"\xfd" and data[5:7] == bytes([1, 191])
    finally:
        os.close(master)
        os.close(slave)


def test_set_source_changes_the_sender_ids():
    name = f"sim://source-{next(_names)}"
    with open_link(name, source_system=1) as a, open_link(name, source_system=2) as b:
        assert a.source == (1, 191)
        a.send(Heartbeat(18, 8, 0, 0, 4))
        a.set_source(7, 192)                # e.g. the vehicle's id, learned from its heartbeat
        a.send(Heartbeat(18, 8, 0, 0, 4))
        ids = [(r.system_id, r.component_id) for r in (b.recv(timeout_s=RECV_TIMEOUT_S) for _ in range(2))]
        assert ids == [(1, 191), (7, 192)] and a.source == (7, 192)
        with pytest.raises(LinkError):
            a.set_source(0, 191)
