"""Property-based fuzzing of the MAVLink framer and of real links (hypothesis).

The framer's contract, checked on generated inputs: it never raises; it never yields a
message that is not a CRC-valid frame of the input (an independent oracle below finds
those); valid frames between junk, cut at any chunk boundaries, all come out in order;
a corrupted or truncated frame never comes out and never hides the valid frame after
it (in a stream and inside one datagram); with signing, no altered byte anywhere gets
through. Then the same through real sockets: 1 MB of random bytes into a udpin link
(and a TCP stream) before valid frames, and numbered messages through a lossy UDP
relay (``tests/relay.py``) at 20 % loss.
"""

from __future__ import annotations

import random
import socket
import time
from collections import Counter

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from mavlink_bridge import (Attitude, CommandLong, DistanceSensor, EscStatus, Heartbeat, ParamValue,
                            SigningConfig, StatusText, key_from_passphrase, open_link)
from mavlink_bridge import messages as mm
from mavlink_bridge.codec import Encoder, Framer, dialect
from relay import LossyRelay

KEY = key_from_passphrase("fuzz")
from conftest import wait_for

RECV_TIMEOUT_S = 2.0
#: Longer than any MAVLink frame (10 + 255 + 2 + 13 bytes): after it, a bogus frame
#: start in the junk before the last frame has been completed and rejected.
STREAM_PADDING = bytes(300)

# Modest example counts: the whole file runs in well under a minute on a shared core.
FUZZ = settings(max_examples=300, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

MESSAGES = [
    Heartbeat(mm.MAV_TYPE_ONBOARD_CONTROLLER, mm.MAV_AUTOPILOT_INVALID, 0, 0, mm.MAV_STATE_ACTIVE),
    StatusText(mm.MAV_SEVERITY_INFO, "x"),
    StatusText(mm.MAV_SEVERITY_WARNING, "acoustic wall at 0.35 m " * 2),
    DistanceSensor(987654, 3, 200, 37, mm.MAV_DISTANCE_SENSOR_ULTRASOUND, 2, mm.MAV_SENSOR_ROTATION_PITCH_270,
                   16, 0.5, 0.25, 87, (1.0, 0.0, 0.0, 0.0)),
    CommandLong(1, 1, mm.MAV_CMD_DO_MOTOR_TEST, 0, (1.0, 0.0, 35.0, 30.0, 0.0, 0.0, 0.0)),
    EscStatus(4, 2 ** 40 + 5, (21000, -20500, 20000, 19999), (15.5, 15.25, 15.0, 14.75), (10.5, 0.25, 3.0, 0.0)),
    ParamValue("RNGFND1_TYPE", 10.0, mm.MAV_PARAM_TYPE_INT8, 900, 17),
    Attitude(11, 0.0625, -0.125, 3.0, 0.5, -0.5, 0.25),
]


# ------------------------------------------------------------------------ helpers


def _crc_valid_frames(data: bytes) -> list[tuple[int, int, int, int]]:
    """Every ``(start, length, system_id, component_id)`` in ``data`` that is a CRC-valid
    frame of a known message: an oracle independent of the framer's search."""
    d = dialect()
    out = []
    for i in range(len(data)):
        if data[i] == 0xFD and i + 10 <= len(data) and not data[i + 2] & 0xFE:
            header, length = 10, data[i + 1]
            total = header + length + 2 + (13 if data[i + 2] & 1 else 0)
            msg_id, ids = int.from_bytes(data[i + 7:i + 10], "little"), (data[i + 5], data[i + 6])
        elif data[i] == 0xFE and i + 6 <= len(data):
            header, length = 6, data[i + 1]
            total = header + length + 2
            msg_id, ids = data[i + 5], (data[i + 3], data[i + 4])
        else:
            continue
        cls = d.mavlink_map.get(msg_id)
        if cls is None or i + total > len(data):
            continue
        crc = d.x25crc(bytes(data[i + 1:i + header + length]))
        crc.accumulate(bytes([cls.crc_extra]))
        if crc.crc == int.from_bytes(data[i + header + length:i + header + length + 2], "little"):
            out.append((i, total, *ids))
    return out


def _chunks(data: bytes, sizes: list[int]):
    i, k = 0, 0
    while i < len(data):
        n = sizes[k % len(sizes)]
        yield data[i:i + n]
        i += n
        k += 1


def _feed_stream(framer: Framer, data: bytes, sizes: list[int]) -> list:
    return [x for chunk in _chunks(data, sizes) for x in framer.feed_frames(chunk)]


def _reference(frame: bytes):
    """How a clean frame decodes, as (message, system_id, component_id)."""
    (decoded,) = Framer().feed(frame, True)
    return decoded


def _encode(picks, signed: bool) -> list[bytes]:
    """Fresh frames for ``(message index, encoder index)`` picks: MAVLink 2 from 7/8 and
    MAVLink 1 from 9/10, or all signed (a signing encoder gives each frame a new
    timestamp, so no frame is a replay of another)."""
    if signed:
        encoders = [(Encoder(7, 8, signing=SigningConfig(KEY, link_id=2)), False)]
    else:
        encoders = [(Encoder(7, 8), False), (Encoder(9, 10, mavlink1=True), True)]
    frames = []
    for k, e in picks:
        encoder, mavlink1 = encoders[e % len(encoders)]
        message = MESSAGES[k]
        if mavlink1 and isinstance(message, EscStatus):      # id 291 needs MAVLink 2
            message = MESSAGES[0]
        frames.append(encoder.encode(message))
    return frames


def _framer(signed: bool) -> Framer:
    # With signing, unsigned frames are refused too: then only a frame signed with our
    # key can come out, whatever bytes were altered.
    return Framer(signing=SigningConfig(KEY, accept_unsigned=False)) if signed else Framer()


junk = st.one_of(
    st.binary(max_size=400),
    # Junk full of frame starts and plausible headers, to exercise the resynchronisation.
    st.lists(st.one_of(st.sampled_from([b"\xfd", b"\xfe", b"\xfd\x00\x00", b"\xfd\x01\x01",
                                        b"\xfd\xff\x00", b"\xfe\xff", b"\xfe\x09\x00\x01\x01\x00"]),
                       st.binary(max_size=24)), max_size=30).map(b"".join),
)
chunk_sizes = st.lists(st.integers(1, 300), min_size=1, max_size=20)
picks = st.lists(st.tuples(st.integers(0, len(MESSAGES) - 1), st.integers(0, 1)), min_size=1, max_size=6)


# ------------------------------------------------------------------ the framer alone


@FUZZ
@given(data=st.one_of(junk, st.binary(min_size=500, max_size=3000)), sizes=chunk_sizes,
       datagrams=st.booleans())
def test_random_bytes_never_raise_nor_yield_what_is_not_a_frame(data, sizes, datagrams):
    framer = Framer()
    if datagrams:
        got, valid = [], []
        for chunk in _chunks(data, sizes):
            got += framer.feed(chunk, end_of_datagram=True)
            valid += _crc_valid_frames(chunk)
    else:
        got = [x[:3] for x in _feed_stream(framer, data, sizes)]
        valid = _crc_valid_frames(data)
    assert not Counter((s, c) for _, s, c in got) - Counter((s, c) for _, _, s, c in valid)
    if data and not got:
        assert framer.bad_frames > 0 or len(data) < 300     # junk is counted (or still pending)


@FUZZ
@given(frame_picks=picks, junks=st.lists(junk, min_size=7, max_size=7), sizes=chunk_sizes,
       signed=st.booleans())
def test_frames_between_junk_all_come_out_in_order_from_a_stream(frame_picks, junks, sizes, signed):
    frames = _encode(frame_picks, signed)
    stream = b"".join(j + f for j, f in zip(junks, frames)) + junks[-1] + STREAM_PADDING
    # A CRC-valid frame made of junk (odds ~1e-5) would legitimately come out too.
    assume(len(_crc_valid_frames(stream)) == len(frames))
    framer = _framer(signed)
    got = _feed_stream(framer, stream, sizes)
    assert [x[:3] for x in got] == [_reference(f) for f in frames]
    assert all(x[3] is signed for x in got)
    assert framer.bad_signatures == 0


@FUZZ
@given(frame_picks=picks, junks=st.lists(junk, min_size=7, max_size=7), per_datagram=st.integers(1, 3),
       signed=st.booleans())
def test_frames_between_junk_all_come_out_of_datagrams(frame_picks, junks, per_datagram, signed):
    frames = _encode(frame_picks, signed)
    datagrams = []
    for start in range(0, len(frames), per_datagram):
        group = frames[start:start + per_datagram]
        datagrams.append(b"".join(junks[(start + i) % 7] + f for i, f in enumerate(group)) + junks[-1])
    assume(sum(len(_crc_valid_frames(d)) for d in datagrams) == len(frames))
    framer = _framer(signed)
    got = [x for d in datagrams for x in framer.feed_frames(d, end_of_datagram=True)]
    assert [x[:3] for x in got] == [_reference(f) for f in frames]


@st.composite
def damaged(draw, signed: bool):
    """(damaged frame A, valid frame B after it, whether A was cut rather than altered)."""
    frame_a, frame_b = _encode([(draw(st.integers(0, len(MESSAGES) - 1)), draw(st.integers(0, 1))),
                                (draw(st.integers(0, len(MESSAGES) - 1)), 0)], signed)
    if draw(st.booleans()):
        return frame_a[:draw(st.integers(1, len(frame_a) - 1))], frame_b, True
    a = bytearray(frame_a)
    where = draw(st.integers(0, len(a) - 1))
    a[where] ^= draw(st.integers(1, 255))
    return bytes(a), frame_b, False


@FUZZ
@given(data=st.data(), signed=st.booleans(), sizes=chunk_sizes, one_datagram=st.booleans())
def test_a_damaged_frame_is_rejected_without_losing_the_next_one(data, signed, sizes, one_datagram):
    bad, good, _cut = data.draw(damaged(signed))
    framer = _framer(signed)
    if one_datagram:
        got = framer.feed_frames(bad + good, end_of_datagram=True)
        valid = _crc_valid_frames(bad + good)
    else:
        got = _feed_stream(framer, bad + good + STREAM_PADDING, sizes)
        valid = _crc_valid_frames(bad + good + STREAM_PADDING)
    if not signed:
        # CRC-16 catches every single-byte error it covers; a changed start byte or length
        # reframes the bytes, which a 16-bit CRC then rejects except with odds 2^-16.
        assume(len(valid) == 1)
    # With signing every byte counts: the CRC or the signature rejects A.
    assert [x[:3] for x in got] == [_reference(good)]
    assert framer.bad_frames + framer.bad_signatures > 0


def test_every_single_byte_change_of_a_signed_frame_is_rejected():
    """Deterministic companion of the property above: every byte of every sample frame,
    the signature block included (the CRC does not cover it)."""
    encoder = Encoder(7, 8, signing=SigningConfig(KEY))
    for message in MESSAGES:
        for where in range(len(encoder.encode(message))):
            a = bytearray(encoder.encode(message))
            a[where] ^= 0x80
            b = encoder.encode(MESSAGES[0])
            framer = _framer(True)
            assert [x[:3] for x in framer.feed_frames(bytes(a) + b, True)] == [_reference(b)], where


# ------------------------------------------------------------------- real sockets


def _recv_all(link, quiet_s: float = 0.3) -> list:
    got = []
    while (r := link.recv(timeout_s=quiet_s)) is not None:
        got.append(r)
    return got


def _numbered(n: int) -> StatusText:
    return StatusText(mm.MAV_SEVERITY_INFO, f"n={n:05d} " + "z" * (n % 40))


def _number(r) -> int | None:
    text = getattr(r.message, "text", "")
    if not text.startswith("n="):
        return None
    n = int(text[2:7])
    assert r.message == _numbered(n), f"message {n} arrived altered: {r.message!r}"
    return n


def test_udpin_link_survives_a_megabyte_of_junk_then_delivers_every_valid_frame():
    rng = random.Random(5)
    encoder = Encoder(7, 8)
    with open_link("udpin:127.0.0.1:0", source_system=1) as link:
        dest = ("127.0.0.1", link.local_address[1])
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sent = 0
            while sent < 1_000_000:
                chunk = rng.randbytes(rng.randint(1, 8000))
                tx.sendto(chunk, dest)
                sent += len(chunk)
                time.sleep(0.0005)                 # keep the kernel from dropping datagrams
            expected = []
            for n in range(60):
                frame = encoder.encode(_numbered(n))
                kind = n % 4
                if kind == 0:                      # alone
                    datagram = frame
                elif kind == 1:                    # between junk
                    datagram = rng.randbytes(rng.randint(0, 200)) + frame + rng.randbytes(rng.randint(0, 200))
                elif kind == 2:                    # after a frame whose length byte is wrong
                    broken = bytearray(encoder.encode(_numbered(9999)))
                    broken[1] = 255
                    datagram = bytes(broken) + frame
                else:                              # after a truncated frame
                    datagram = encoder.encode(_numbered(9998))[:-5] + frame
                tx.sendto(datagram, dest)
                expected.append(n)
                time.sleep(0.001)
        finally:
            tx.close()
        deadline = time.monotonic() + 15.0
        got = []
        while len(got) < len(expected) and time.monotonic() < deadline:
            r = link.recv(timeout_s=0.5)
            if r is not None and (n := _number(r)) is not None:
                got.append(n)
        assert got == expected
        assert link.stats.bad_frames > 1000
        link.send(Heartbeat(18, 8, 0, 0, 4))       # the I/O thread still runs
        assert _until(lambda: link.stats.sent == 1)


def test_tcp_stream_survives_a_megabyte_of_junk_then_delivers_every_valid_frame():
    rng = random.Random(6)
    encoder = Encoder(7, 8)
    with open_link("tcpin:127.0.0.1:0", source_system=1) as link:
        with socket.create_connection(("127.0.0.1", link.local_address[1]), timeout=5.0) as tx:
            tx.sendall(rng.randbytes(1_000_000))
            for n in range(60):
                tx.sendall(rng.randbytes(rng.randint(0, 50)) + encoder.encode(_numbered(n)))
            tx.sendall(STREAM_PADDING)
            deadline = time.monotonic() + 20.0
            got = []
            while len(got) < 60 and time.monotonic() < deadline:
                r = link.recv(timeout_s=0.5)
                if r is not None and (n := _number(r)) is not None:
                    got.append(n)
        assert got == list(range(60))




def _send_numbered_through(relay_kw: dict, count: int, signing: SigningConfig | None = None):
    """``count`` numbered messages from a udpout link through a LossyRelay to a udpin link."""
    with open_link("udpin:127.0.0.1:0", source_system=1, signing=signing) as server, \
            LossyRelay(forward_to=server.local_address, **relay_kw) as relay, \
            open_link(f"udpout:127.0.0.1:{relay.address[1]}", source_system=2, signing=signing) as client:
        for n in range(count):
            client.send(_numbered(n))
            if n % 10 == 9:
                time.sleep(0.002)                  # no kernel drops: only the relay loses
        assert _until(lambda: relay.stats.to_server.received == count, 5.0)
        got = [n for r in _recv_all(server) if (n := _number(r)) is not None]
        return got, relay.stats, server.stats


def test_numbered_messages_through_a_relay_at_20_percent_loss():
    count = 1000
    got, relay, _ = _send_numbered_through(dict(loss=0.2, seed=1), count)
    assert got == sorted(set(got))                 # in order, no duplicates
    assert 0.74 < len(got) / count < 0.86
    assert len(got) == relay.to_server.forwarded == count - relay.to_server.dropped


def test_corrupted_and_duplicated_datagrams_never_deliver_wrong_messages():
    count = 600
    got, relay, server = _send_numbered_through(dict(loss=0.2, corrupt=0.1, duplicate=0.1, seed=2), count)
    up = relay.to_server
    assert up.corrupted > 20 and up.duplicated > 20
    assert got == sorted(got) and max(Counter(got).values()) <= 2     # in order; duplicates twice
    # Every copy sent on intact is delivered (_number checked its content), no corrupted
    # copy is (a corrupted datagram that was also duplicated makes two corrupted copies).
    assert up.forwarded - 2 * up.corrupted <= len(got) <= up.forwarded - up.corrupted
    assert server.bad_frames >= up.corrupted


def test_signed_link_through_a_lossy_relay_drops_only_duplicates_as_replays():
    count = 400
    cfg = SigningConfig(KEY)
    got, relay, server = _send_numbered_through(dict(loss=0.2, duplicate=0.1, seed=3), count, cfg)
    assert got == sorted(set(got))                 # each duplicate dropped as a replay
    assert len(got) == count - relay.to_server.dropped
    assert server.bad_signatures == relay.to_server.duplicated > 10


def test_relay_carries_answers_back_and_pauses():
    with open_link("udpin:127.0.0.1:0", source_system=1) as server, \
            LossyRelay(forward_to=server.local_address, loss=0.0) as relay, \
            open_link(f"udpout:127.0.0.1:{relay.address[1]}", source_system=2) as client:
        client.send(_numbered(1))
        assert _number(server.recv(timeout_s=RECV_TIMEOUT_S)) == 1
        server.send(_numbered(2))                  # the answer goes back through the relay
        r = client.recv(timeout_s=RECV_TIMEOUT_S)
        assert _number(r) == 2 and r.system_id == 1
        assert relay.client_address == client.local_address
        relay.pause()                              # the peer is gone
        for n in range(3, 8):
            client.send(_numbered(n))
            server.send(_numbered(n))
        assert _until(lambda: relay.stats.to_server.paused == 5 and relay.stats.to_client.paused == 5)
        assert _recv_all(server, 0.2) == [] and _recv_all(client, 0.1) == []
        relay.resume()                             # and back
        client.send(_numbered(9))
        assert _number(server.recv(timeout_s=RECV_TIMEOUT_S)) == 9
        server.send(_numbered(10))
        assert _number(client.recv(timeout_s=RECV_TIMEOUT_S)) == 10
        stats = relay.stats
        assert stats.to_server.forwarded == 2 and stats.to_client.forwarded == 2


def test_relay_rejects_bad_settings():
    with pytest.raises(ValueError, match="forward_to"):
        LossyRelay()
    with pytest.raises(ValueError, match="loss"):
        LossyRelay(forward_to=("127.0.0.1", 9), loss=1.5)


def _until(predicate, timeout_s: float = RECV_TIMEOUT_S):
    return wait_for(predicate, timeout_s, poll_s=0.01)
