"""MAVLink 2 signing: real signed frames over real UDP sockets (and sim://), replays,
wrong keys, unsigned frames, the timestamp clock, and interoperability with pymavlink's
own signing (the implementation MAVProxy and ArduPilot's tools use).
"""

from __future__ import annotations

import hashlib
import socket
import struct
import time

import pytest

from mavlink_bridge.errors import SigningKeyError
from mavlink_bridge import (Heartbeat, SigningConfig, StatusText, key_from_hex, key_from_passphrase,
                            open_link)
from mavlink_bridge import messages as mm
from mavlink_bridge.codec import Encoder, Framer, dialect
from mavlink_bridge.signing import (MAVLINK_SIGNING_EPOCH_UNIX_S, TIMESTAMP_UNITS_PER_S, SigningClock,
                                    SigningState, signing_timestamp_from_unix)

from conftest import wait_for

RECV_TIMEOUT_S = 2.0
KEY = key_from_passphrase("wall sensor test key")
OTHER_KEY = key_from_passphrase("somebody else")




def _drain(link, quiet_s: float = 0.2) -> list:
    """Everything the link receives until it has been quiet for ``quiet_s``."""
    got = []
    while (r := link.recv(timeout_s=quiet_s)) is not None:
        got.append(r)
    return got


def _text(r) -> str:
    return getattr(r.message, "text", "")


def _recv_text(link, text: str, timeout_s: float = RECV_TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        r = link.recv(timeout_s=remaining)
        if r is not None and _text(r) == text:
            return r
    return None


def _status(text: str) -> StatusText:
    return StatusText(mm.MAV_SEVERITY_INFO, text)


def _timestamp(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


@pytest.fixture
def receiver():
    """A signing udpin link on 127.0.0.1 and a raw UDP socket aimed at it."""
    link = open_link("udpin:127.0.0.1:0", source_system=1, signing=SigningConfig(KEY, link_id=1))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = ("127.0.0.1", link.local_address[1])
    try:
        yield link, (lambda frame: tx.sendto(frame, dest))
    finally:
        tx.close()
        link.close()


# ------------------------------------------------------------------ links over UDP


def test_signed_udp_pair_accepts_and_marks_signed_frames():
    cfg_a, cfg_b = SigningConfig(KEY, link_id=1), SigningConfig(KEY, link_id=2)
    with open_link("udpin:127.0.0.1:0", source_system=1, signing=cfg_a) as a, \
            open_link(f"udpout:127.0.0.1:{a.local_address[1]}", source_system=2, signing=cfg_b) as b:
        for i in range(5):
            b.send(_status(f"b{i}"))
        got = [_recv_text(a, f"b{i}") for i in range(5)]
        assert all(r is not None and r.signed and r.system_id == 2 for r in got)
        a.send(_status("answer"))                   # a learned b's address from its frames
        r = _recv_text(b, "answer")
        assert r is not None and r.signed and r.system_id == 1
        for link in (a, b):
            assert (link.stats.bad_signatures, link.stats.unsigned) == (0, 0)


def test_frames_signed_with_another_key_are_dropped_and_counted(receiver):
    link, send = receiver
    intruder = Encoder(2, 1, signing=SigningConfig(OTHER_KEY, link_id=1))
    for i in range(5):
        send(intruder.encode(_status(f"forged {i}")))
    assert _until(lambda: link.stats.bad_signatures == 5)
    send(Encoder(2, 1, signing=SigningConfig(KEY, link_id=1)).encode(_status("genuine")))
    got = _drain(link)
    assert [(_text(r), r.signed) for r in got] == [("genuine", True)]
    assert link.stats.bad_frames == 0      # a valid frame with a bad signature is not junk


def test_altered_frame_with_recomputed_crc_fails_the_signature(receiver):
    """What the signature adds over the CRC: an attacker can fix the CRC, not the signature."""
    link, send = receiver
    frame = bytearray(Encoder(2, 1, signing=SigningConfig(KEY)).encode(_status("disarm")))
    frame[11] ^= 0x01                                    # a payload byte (text[0] of STATUSTEXT)
    crc = dialect().x25crc(bytes(frame[1:-15]))
    crc.accumulate(bytes([dialect().mavlink_map[mm.MSG_ID_STATUSTEXT].crc_extra]))
    frame[-15:-13] = struct.pack("<H", crc.crc)
    framer = Framer()                                    # no key: only the CRC is checked
    assert [m.text for m, _, _ in framer.feed(bytes(frame), True)] == ["eisarm"]
    send(bytes(frame))
    assert _until(lambda: link.stats.bad_signatures == 1)
    assert _drain(link) == []


@pytest.mark.parametrize("accept_unsigned", [True, False])
def test_unsigned_frames(accept_unsigned):
    cfg = SigningConfig(KEY, accept_unsigned=accept_unsigned)
    with open_link("udpin:127.0.0.1:0", source_system=1, signing=cfg) as a, \
            open_link(f"udpout:127.0.0.1:{a.local_address[1]}", source_system=3) as plain:
        for i in range(4):
            plain.send(_status(f"plain {i}"))
        assert _until(lambda: a.stats.unsigned == 4)
        got = _drain(a)
        if accept_unsigned:
            assert [(_text(r), r.signed) for r in got] == [(f"plain {i}", False) for i in range(4)]
        else:
            assert got == []
        assert a.stats.bad_signatures == 0


def test_replayed_frames_are_dropped(receiver):
    link, send = receiver
    sender = Encoder(2, 1, signing=SigningConfig(KEY, link_id=4))
    one, two, three = (sender.encode(_status(t)) for t in ("one", "two", "three"))
    assert _timestamp(one) < _timestamp(two) < _timestamp(three)
    send(one)
    assert _recv_text(link, "one").signed
    send(one)                                  # the same bytes again
    assert _until(lambda: link.stats.bad_signatures == 1)
    send(two)
    assert _recv_text(link, "two").signed
    send(one)                                  # an older captured frame
    assert _until(lambda: link.stats.bad_signatures == 2)
    send(three)
    assert _recv_text(link, "three").signed
    assert _drain(link) == []
    # The same frame on another stream (other system id) is not a replay of this one.
    send(Encoder(5, 1, signing=SigningConfig(KEY, link_id=4)).encode(_status("five")))
    assert _recv_text(link, "five").signed


def test_a_new_stream_may_start_at_most_a_minute_in_the_past(receiver):
    link, send = receiver

    def sender(system_id, behind_s):
        clock = SigningClock(wall_clock_s=lambda: time.time() - behind_s)
        return Encoder(system_id, 1, signing=SigningState(SigningConfig(KEY), clock))

    send(sender(2, 120.0).encode(_status("two minutes old")))
    assert _until(lambda: link.stats.bad_signatures == 1)
    send(sender(3, 30.0).encode(_status("thirty seconds old")))
    assert _recv_text(link, "thirty seconds old").signed
    assert _drain(link) == []


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_stream(receiver):
    """pymavlink 2.4.50 records a timestamp before checking the signature; we must not."""
    link, send = receiver
    genuine = Encoder(2, 1, signing=SigningConfig(KEY, link_id=1))
    send(genuine.encode(_status("first")))
    assert _recv_text(link, "first").signed
    year_ahead = SigningClock(wall_clock_s=lambda: time.time() + 365 * 86400.0)
    forger = Encoder(2, 1, signing=SigningState(SigningConfig(OTHER_KEY, link_id=1), year_ahead))
    send(forger.encode(_status("forged")))
    assert _until(lambda: link.stats.bad_signatures == 1)
    send(genuine.encode(_status("still accepted")))
    assert _recv_text(link, "still accepted").signed


def test_signing_over_sim_links():
    cfg = SigningConfig(KEY)
    with open_link("sim://signing-test", source_system=1, signing=cfg) as a, \
            open_link("sim://signing-test", source_system=2, signing=cfg) as b, \
            open_link("sim://signing-test", source_system=3, signing=SigningConfig(OTHER_KEY)) as c:
        b.send(_status("from b"))
        c.send(_status("from c"))
        got = _drain(a, 0.1)
        assert [(_text(r), r.signed, r.system_id) for r in got] == [("from b", True, 2)]
        assert a.stats.bad_signatures == 1
        assert b.stats.bad_signatures == 1     # b heard c too


def test_open_link_rejects_a_signing_object_of_the_wrong_type():
    from companion.errors import LinkOpenError
    with pytest.raises(LinkOpenError, match="signing must be a SigningConfig"):
        open_link("sim://x", source_system=1, signing=KEY)


# ------------------------------------------------------------------------- frames


def test_signed_frames_on_the_wire():
    unsigned = Encoder(1, 191).encode(Heartbeat(18, 8, 0, 0, 4))
    before = signing_timestamp_from_unix(time.time())
    encoder = Encoder(1, 191, signing=SigningConfig(KEY, link_id=9))
    frames = [encoder.encode(Heartbeat(18, 8, 0, 0, 4)) for _ in range(50)]
    after = signing_timestamp_from_unix(time.time())
    for f in frames:
        assert f[2] == 0x01 and len(f) == len(unsigned) + 13 and f[-13] == 9
        # The same frame but for the flags, sequence number, CRC and signature block.
        assert f[:2] == unsigned[:2] and f[3] == unsigned[3] and f[5:-15] == unsigned[5:-2]
        assert hashlib.sha256(KEY + f[:-6]).digest()[:6] == f[-6:]
    stamps = [_timestamp(f) for f in frames]
    assert stamps == sorted(set(stamps))                                # strictly increasing
    assert before <= stamps[0] and stamps[-1] <= after + len(frames)
    # MAVLink 1 cannot be signed; sign_outgoing=False sends unsigned frames.
    assert Encoder(1, 191, mavlink1=True, signing=SigningConfig(KEY)).encode(
        Heartbeat(18, 8, 0, 0, 4))[0] == 0xFE
    assert Encoder(1, 191, signing=SigningConfig(KEY, sign_outgoing=False)).encode(
        Heartbeat(18, 8, 0, 0, 4)) == unsigned


def test_an_accepted_timestamp_from_the_peer_moves_our_clock_forward():
    state = SigningState(SigningConfig(KEY))
    ours = Encoder(1, 191, signing=state)
    framer = Framer(signing=state)
    hour_ahead = SigningClock(wall_clock_s=lambda: time.time() + 3600.0)
    peer_frame = Encoder(2, 1, signing=SigningState(SigningConfig(KEY), hour_ahead)).encode(
        _status("from a peer whose clock is an hour ahead"))
    assert _timestamp(ours.encode(_status("x"))) < _timestamp(peer_frame)
    assert framer.feed_frames(peer_frame, True)[0][3] is True
    assert _timestamp(ours.encode(_status("y"))) > _timestamp(peer_frame)


# -------------------------------------------------------------------------- clock


class _FakeTime:
    def __init__(self, wall_s: float):
        self.wall_s = wall_s
        self.mono_s = 1000.0

    def advance(self, dt_s: float) -> None:
        self.wall_s += dt_s
        self.mono_s += dt_s


def test_clock_starts_at_the_wall_clock_and_never_goes_back():
    t = _FakeTime(1_700_000_000.0)
    clock = SigningClock(wall_clock_s=lambda: t.wall_s, monotonic_s=lambda: t.mono_s)
    first = clock.next()
    assert first == (1_700_000_000 - MAVLINK_SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S
    t.advance(1.0)
    assert clock.next() == first + TIMESTAMP_UNITS_PER_S             # 10 µs units
    burst = [clock.next() for _ in range(1000)]                     # no time passes
    assert burst == list(range(burst[0], burst[0] + 1000)) and burst[0] > first
    t.wall_s -= 3600.0                                              # wall clock stepped back
    t.mono_s += 1.0
    after_step_back = clock.next()
    assert after_step_back > burst[-1]
    assert after_step_back >= first + 2 * TIMESTAMP_UNITS_PER_S     # still running on the monotonic clock
    t.wall_s += 7200.0                                              # and forward: followed
    assert clock.next() == signing_timestamp_from_unix(t.wall_s)
    clock.observe(clock.now() + 500 * TIMESTAMP_UNITS_PER_S)        # a peer 500 s ahead
    assert clock.next() >= signing_timestamp_from_unix(t.wall_s) + 500 * TIMESTAMP_UNITS_PER_S


def test_clock_before_2015_starts_at_zero():
    t = _FakeTime(0.0)                                # a board without RTC at 1970-01-01
    clock = SigningClock(wall_clock_s=lambda: t.wall_s, monotonic_s=lambda: t.mono_s)
    assert clock.next() == 0
    t.advance(2.0)
    assert clock.next() == 2 * TIMESTAMP_UNITS_PER_S


# ----------------------------------------------------------------- keys and config


@pytest.mark.parametrize("passphrase", ["secret", "correct horse battery staple", "p@ss w0rd!"])
def test_key_from_passphrase_matches_mavproxy(passphrase):
    assert key_from_passphrase(passphrase) == hashlib.sha256(passphrase.encode()).digest()


def test_key_from_hex():
    assert key_from_hex(KEY.hex()) == KEY
    assert key_from_hex(KEY.hex().upper()) == KEY
    assert key_from_hex(" ".join(KEY.hex()[i:i + 8] for i in range(0, 64, 8))) == KEY
    assert key_from_hex(":".join(KEY.hex()[i:i + 2] for i in range(0, 64, 2))) == KEY


@pytest.mark.parametrize("make, match", [
    (lambda: key_from_hex("ab" * 31), "64 hex digits"),
    (lambda: key_from_hex("zz" * 32), "characters other than"),
    (lambda: key_from_passphrase(""), "empty"),
    (lambda: SigningConfig(KEY[:16]), "32 bytes, got 16"),
    (lambda: SigningConfig("00" * 32), "32 bytes, got str"),
    (lambda: SigningConfig(bytes(32)), "all zeros"),
    (lambda: SigningConfig(KEY, link_id=256), "link_id = 256"),
    (lambda: SigningConfig(KEY, link_id=True), "link_id = True"),
    (lambda: SigningConfig(KEY, accept_unsigned="no"), "accept_unsigned = 'no'"),
])
def test_bad_signing_settings_are_one_line_config_errors(make, match):
    with pytest.raises(SigningKeyError, match=match) as info:
        make()
    text = str(info.value)
    assert "\n" not in text and "zz" * 4 not in text and KEY.hex()[:8] not in text


def test_the_key_stays_out_of_repr():
    cfg = SigningConfig(bytearray(KEY), link_id=2)
    assert cfg.key == KEY and isinstance(cfg.key, bytes)
    assert KEY.hex()[:8] not in repr(cfg) and str(KEY)[:10] not in repr(cfg)
    assert len(cfg.fingerprint) == 8 and cfg.fingerprint != SigningConfig(OTHER_KEY).fingerprint


# -------------------------------------------------------------- interoperability


def _pymavlink(key: bytes, system_id: int, link_id: int):
    """pymavlink's own MAVLink object (no mavutil), set up through its signing fields."""
    mav = dialect().MAVLink(None, srcSystem=system_id, srcComponent=1)
    mav.robust_parsing = True
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_timestamp_from_unix(time.time())
    return mav


def test_pymavlink_verifies_our_signed_frames():
    theirs = _pymavlink(KEY, 1, 0)
    ours = Encoder(7, 191, signing=SigningConfig(KEY, link_id=3))
    got = []
    for i in range(10):
        got += theirs.parse_buffer(ours.encode(_status(f"ours {i}"))) or []
    assert [m.text for m in got] == [f"ours {i}" for i in range(10)]
    assert all(m.get_signed() and m.get_link_id() == 3 for m in got)
    assert (theirs.signing.goodsig_count, theirs.signing.badsig_count) == (10, 0)
    forged = Encoder(7, 191, signing=SigningConfig(OTHER_KEY, link_id=5)).encode(_status("forged"))
    bad = theirs.parse_buffer(forged) or []
    assert [m.get_type() for m in bad] == ["BAD_DATA"] and theirs.signing.badsig_count == 1


def test_we_verify_frames_signed_by_pymavlink(receiver):
    link, send = receiver
    theirs = _pymavlink(KEY, 9, 6)
    frames = [theirs.statustext_encode(mm.MAV_SEVERITY_INFO, f"theirs {i}".encode()).pack(theirs)
              for i in range(10)]
    framer = Framer(signing=SigningConfig(KEY))
    decoded = [framer.feed_frames(f, True) for f in frames]
    assert [(d[0][0].text, d[0][1], d[0][3]) for d in decoded] == [(f"theirs {i}", 9, True) for i in range(10)]
    for f in frames:                                   # and through a real socket
        send(f)
    got = [_recv_text(link, f"theirs {i}") for i in range(10)]
    assert all(r is not None and r.signed for r in got)
    wrong = _pymavlink(OTHER_KEY, 9, 6)
    send(wrong.statustext_encode(mm.MAV_SEVERITY_INFO, b"wrong key").pack(wrong))
    assert _until(lambda: link.stats.bad_signatures == 1)
    assert _drain(link) == []


def _until(predicate, timeout_s: float = RECV_TIMEOUT_S):
    return wait_for(predicate, timeout_s, poll_s=0.01)
