"""MAVLink 2 message signing: the key, its configuration and the per-link signing state.

A signed MAVLink 2 frame has the ``0x01`` incompatibility flag and 13 more bytes after
its CRC: the sender's link id (1 byte), a 48-bit timestamp (10 µs units since
2015-01-01 00:00 UTC, little-endian) and the first 6 bytes of
``SHA-256(key + frame up to and including the timestamp)``. Both ends share one
32-byte secret key; MAVProxy's ``signing setup PASSPHRASE`` and Mission Planner derive
it as the SHA-256 of a passphrase (:func:`key_from_passphrase`).

What is checked on reception (the rules of the MAVLink C library, which ArduPilot uses):

* the signature, with :func:`hmac.compare_digest`;
* then the timestamp, per *stream* ``(link id, system id, component id)``: a frame
  whose timestamp is not newer than the last one accepted on its stream is a replay
  (the same bytes sent again, or an older captured frame) and is dropped;
* the first frame of a stream not seen before is accepted only if its timestamp is at
  most :data:`NEW_STREAM_WINDOW_S` behind our own timestamp;
* an accepted timestamp newer than ours moves our clock forward, so that what we send
  next is newer than anything the peer has accepted (this is how a peer whose clock is
  wrong, e.g. a companion computer without a real-time clock, gets in step).

The verification is this module's own code, not pymavlink's ``MAVLink.check_signature``:
pymavlink (2.4.50) records a frame's timestamp as its stream's latest *before* it
checks the signature, so a single forged frame carrying a timestamp far in the future
would make every genuine frame of that stream look like a replay. Outgoing frames are
signed by pymavlink itself (:class:`mavlink_bridge.codec.Encoder` sets its ``MAVLink.signing``
fields and takes the timestamps from :class:`SigningClock`).

Signing authenticates, it does not encrypt: signed frames stay readable.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import threading
import time
from dataclasses import dataclass, field

from mavlink_bridge.errors import SigningKeyError

log = logging.getLogger(__name__)

__all__ = ["SigningConfig", "SigningClock", "SigningState", "SignatureCheck", "key_from_passphrase",
           "key_from_hex", "signing_timestamp_from_unix", "KEY_BYTES", "MAVLINK_SIGNING_EPOCH_UNIX_S",
           "TIMESTAMP_UNITS_PER_S", "NEW_STREAM_WINDOW_S"]

#: Length of a MAVLink 2 signing key, bytes.
KEY_BYTES = 32
#: 2015-01-01 00:00:00 UTC as a Unix time, s: the origin of signing timestamps.
MAVLINK_SIGNING_EPOCH_UNIX_S = 1420070400
#: Signing timestamps count 10 µs units.
TIMESTAMP_UNITS_PER_S = 100_000
#: A stream not seen before may start at most this far behind our own timestamp, s.
NEW_STREAM_WINDOW_S = 60.0
#: Largest 48-bit timestamp.
TIMESTAMP_MAX = (1 << 48) - 1

_IFLAG_SIGNED = 0x01
_SIGNATURE_LEN = 13
_NEW_STREAM_WINDOW = int(NEW_STREAM_WINDOW_S * TIMESTAMP_UNITS_PER_S)


# ------------------------------------------------------------------------ keys


def key_from_passphrase(text: str) -> bytes:
    """The 32-byte key for a passphrase: SHA-256 of its UTF-8 bytes.

    Equal to MAVProxy's ``signing setup PASSPHRASE`` (which hashes the ASCII bytes:
    the same for every passphrase MAVProxy accepts).

    Parameters
    ----------
    text : str
        The passphrase; not empty.

    Returns
    -------
    bytes
        32 bytes.

    Raises
    ------
    SigningKeyError
        Not a string, or empty.
    """
    if not isinstance(text, str):
        raise SigningKeyError(f"signing passphrase must be text, got {type(text).__name__}")
    if not text:
        raise SigningKeyError("signing passphrase is empty")
    return hashlib.sha256(text.encode("utf-8")).digest()


def key_from_hex(text: str) -> bytes:
    """The 32-byte key written as 64 hexadecimal digits (spaces and colons allowed).

    Raises
    ------
    SigningKeyError
        Not 64 hexadecimal digits. The message never repeats the text (it is a secret).
    """
    if not isinstance(text, str):
        raise SigningKeyError(f"signing key must be text (64 hex digits), got {type(text).__name__}")
    digits = "".join(text.split()).replace(":", "")
    if len(digits) != 2 * KEY_BYTES:
        raise SigningKeyError(f"signing key must be {2 * KEY_BYTES} hex digits ({KEY_BYTES} bytes), "
                          f"got {len(digits)} characters")
    try:
        return bytes.fromhex(digits)
    except ValueError:
        raise SigningKeyError(f"signing key must be {2 * KEY_BYTES} hex digits: it contains "
                          "characters other than 0-9 and a-f") from None


# ---------------------------------------------------------------------- config


@dataclass(frozen=True)
class SigningConfig:
    """How one link signs and checks frames.

    Parameters
    ----------
    key : bytes
        The 32-byte secret key (:func:`key_from_passphrase`, :func:`key_from_hex`); not
        shown by ``repr``.
    link_id : int
        Our link id, 0-255, sent in every signed frame. Use a different id per link
        to the same peer (a frame recorded on one link then cannot be replayed on the
        other as the continuation of a stream).
    sign_outgoing : bool
        Sign the frames we send (MAVLink 2 frames only; MAVLink 1 cannot be signed).
    accept_unsigned : bool
        Decode unsigned frames (``Received.signed`` False) instead of dropping them;
        the application decides what an unsigned frame may do. Frames with a wrong
        signature or a replayed timestamp are always dropped.

    Raises
    ------
    SigningKeyError
        A key that is not 32 bytes or is all zeros (ArduPilot treats an all-zero key
        as "signing disabled"), a link id out of range, a flag that is not a bool.
    """

    key: bytes = field(repr=False)
    link_id: int = 0
    sign_outgoing: bool = True
    accept_unsigned: bool = True

    def __post_init__(self):
        key = self.key
        if isinstance(key, (bytearray, memoryview)):
            key = bytes(key)
            object.__setattr__(self, "key", key)
        if not isinstance(key, bytes):
            raise SigningKeyError(f"signing key must be {KEY_BYTES} bytes, got {type(key).__name__}")
        if len(key) != KEY_BYTES:
            raise SigningKeyError(f"signing key must be {KEY_BYTES} bytes, got {len(key)}")
        if not any(key):
            raise SigningKeyError("signing key is all zeros (ArduPilot treats that as signing disabled)")
        if isinstance(self.link_id, bool) or not isinstance(self.link_id, int) \
                or not 0 <= self.link_id <= 255:
            raise SigningKeyError(f"signing link_id = {self.link_id!r}: expected an integer 0-255")
        for name in ("sign_outgoing", "accept_unsigned"):
            if not isinstance(getattr(self, name), bool):
                raise SigningKeyError(f"signing {name} = {getattr(self, name)!r}: expected true or false")

    @property
    def fingerprint(self) -> str:
        """8 hex digits identifying the key in logs without revealing it."""
        return hashlib.sha256(b"mavlink_bridge key fingerprint" + self.key).hexdigest()[:8]


# ----------------------------------------------------------------------- clock


def signing_timestamp_from_unix(unix_s: float) -> int:
    """A Unix time, s, as a signing timestamp (10 µs units since 2015-01-01 UTC; 0 before)."""
    units = int((unix_s - MAVLINK_SIGNING_EPOCH_UNIX_S) * TIMESTAMP_UNITS_PER_S)
    return min(max(units, 0), TIMESTAMP_MAX)


class SigningClock:
    """The timestamps of our signed frames: strictly increasing, near the wall clock.

    Why initialised from the wall clock: a receiver remembers the last timestamp it
    accepted on each stream, and accepts a stream it does not know only if it starts
    at most a minute behind its own clock (GPS time on an autopilot). Counting from
    0 or from boot (``time.monotonic``) would make a restarted companion's frames
    look like replays of its previous run, or like a stale new stream. The wall clock
    is the only time source that carries on across restarts.

    Why it then runs on ``time.monotonic``: the wall clock can step backwards (NTP,
    GPS or the operator correcting it; a companion computer without a real-time clock
    boots at a stale time and is corrected later). A signing timestamp that went back
    would get every following frame dropped as a replay until the clock caught up
    again. So the timestamp is the largest of: the start time advanced by the
    monotonic clock, the wall clock now (a forward step is followed), the newest
    timestamp accepted from a peer (:meth:`observe`), and the previous timestamp plus
    one (two frames never share a timestamp).

    Parameters
    ----------
    wall_clock_s, monotonic_s : callable () -> float
        Time sources, s (injected in tests); default ``time.time`` and ``time.monotonic``.

    Notes
    -----
    Thread-safe. Like the C library, it is not persisted: a restart relies on the
    wall clock being later than it was (or on the first signed frame from the peer).
    """

    def __init__(self, wall_clock_s=time.time, monotonic_s=time.monotonic):
        self._wall = wall_clock_s
        self._mono = monotonic_s
        self._lock = threading.Lock()
        start_unix_s = wall_clock_s()
        self._mono0 = monotonic_s()
        self._base = signing_timestamp_from_unix(start_unix_s)   # at monotonic time _mono0
        self._last = -1
        if start_unix_s < MAVLINK_SIGNING_EPOCH_UNIX_S:
            log.warning("the wall clock is before 2015: signing timestamps start at 0 until a "
                        "signed frame from the peer sets them (peers may reject our frames until then)")

    def _raw(self) -> int:
        """The clock now (call with the lock held): moves its origin forward when the wall
        clock is ahead of it, never back."""
        now = self._base + int((self._mono() - self._mono0) * TIMESTAMP_UNITS_PER_S)
        wall = signing_timestamp_from_unix(self._wall())
        if wall > now:
            self._base += wall - now
            now = wall
        return now

    def now(self) -> int:
        """The current timestamp without using it up (for the new-stream window)."""
        with self._lock:
            return min(max(self._raw(), self._last), TIMESTAMP_MAX)

    def next(self) -> int:
        """The timestamp for the next signed frame (larger than every earlier one)."""
        with self._lock:
            self._last = min(max(self._raw(), self._last + 1), TIMESTAMP_MAX)
            return self._last

    def observe(self, timestamp: int) -> None:
        """An accepted incoming timestamp: never send older than it from now on."""
        with self._lock:
            ahead = timestamp - self._raw()
            if ahead > 0:
                self._base += ahead


# ----------------------------------------------------------------------- state


class SignatureCheck(enum.Enum):
    """Outcome of :meth:`SigningState.check` for one CRC-valid frame."""

    SIGNED = "signed"                 # good signature, newer timestamp: accept, signed
    UNSIGNED = "unsigned"             # no signature (or MAVLink 1)
    BAD_SIGNATURE = "bad signature"   # wrong key or altered bytes
    REPLAYED = "replayed"             # timestamp not newer than the stream's last
    STALE_STREAM = "stale stream"     # new stream starting over a minute in the past


class SigningState:
    """The mutable signing state of one link, shared by its encoder and its framer.

    Parameters
    ----------
    config : SigningConfig
    clock : SigningClock, optional
        Default: a new clock on the system time.

    Attributes
    ----------
    config : SigningConfig
    clock : SigningClock
    """

    def __init__(self, config: SigningConfig, clock: SigningClock | None = None):
        if not isinstance(config, SigningConfig):
            raise TypeError(f"expected a SigningConfig, got {type(config).__name__}")
        self.config = config
        self.clock = clock if clock is not None else SigningClock()
        self._streams: dict[tuple[int, int, int], int] = {}
        self._lock = threading.Lock()

    def check(self, frame) -> SignatureCheck:
        """Verify one frame whose CRC is already known to be good.

        Parameters
        ----------
        frame : bytes or bytearray
            The whole frame, from the start byte to its end (signature included).

        Returns
        -------
        SignatureCheck
            Only ``SIGNED`` updates the stream's timestamp and our clock.
        """
        if frame[0] != 0xFD or not frame[2] & _IFLAG_SIGNED or len(frame) < 10 + 2 + _SIGNATURE_LEN:
            return SignatureCheck.UNSIGNED
        expected = hashlib.sha256(self.config.key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return SignatureCheck.BAD_SIGNATURE
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        with self._lock:
            last = self._streams.get(stream)
            if last is not None:
                if timestamp <= last:
                    return SignatureCheck.REPLAYED
            elif timestamp + _NEW_STREAM_WINDOW < self.clock.now():
                return SignatureCheck.STALE_STREAM
            self._streams[stream] = timestamp
        self.clock.observe(timestamp)
        return SignatureCheck.SIGNED


def signing_state(signing) -> SigningState | None:
    """``None``, a :class:`SigningState` (shared) or a :class:`SigningConfig` (a new state)."""
    if signing is None or isinstance(signing, SigningState):
        return signing
    if isinstance(signing, SigningConfig):
        return SigningState(signing)
    raise TypeError(f"signing must be a SigningConfig or None, got {type(signing).__name__}")
