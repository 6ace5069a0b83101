"""MAVLink links opened from a URL: real sockets/serial ports, or an in-process virtual bus.

:func:`open_link` is the only constructor. Every link has the same small public API
(python-can style: :meth:`Link.send` / :meth:`Link.recv` handle queues, timeouts and
the closed state once; backends implement private hooks):

``sim://NAME``
    In-process virtual link. Every link opened with the same ``NAME`` receives what
    the others send (not its own messages), like python-can's virtual bus. Messages
    still go through real MAVLink 2 bytes (encoded by the sender, decoded by each
    receiver with the same code as a socket link), so behaviour matches a real link.
``udpin:HOST:PORT`` (also ``udp:``)
    Listen on a UDP port (``PORT`` 0 picks a free one: see :attr:`Link.local_address`).
    There is no peer until a datagram arrives: like pymavlink, the link answers the
    addresses it has heard from (every address heard from in the last 10 s, or the
    most recent one). Until then outgoing frames are dropped and counted in
    :attr:`LinkStats.send_dropped`.
``udpout:HOST:PORT``
    Send to ``HOST:PORT`` from an ephemeral local port, and receive whatever comes
    back to that port.
``tcp:HOST:PORT``
    TCP client. The first connection must succeed (else :class:`LinkOpenError`); a
    connection lost later is re-established in the background (``reconnect=True``)
    with a back-off of 1, 2, 4, 5, 5, ... s.
``tcpin:HOST:PORT``
    TCP server for one client at a time; when the client goes, the link waits for the
    next one (a newer client replaces an older one).
serial device (``/dev/ttyAMA0``, ``/dev/ttyUSB0,921600``, ``COM3``)
    Through pyserial (``pip install pyserial``, needed only for serial links); a
    vanished device (USB unplugged) is reopened with the same back-off.

The syntax is pymavlink's connection-string syntax; the transports are this module's
own sockets (pymavlink's ``mavutil`` transports print on stdout, block their caller
for seconds while reconnecting, and a ``tcpin`` connection never accepts a second
client), while frames are encoded and decoded by pymavlink (:mod:`mavlink_bridge.codec`).
Every link speaks MAVLink 2.

Threads and queues
------------------
One I/O thread per socket/serial link owns the transport: it writes the outgoing
frames and reads, decodes and queues the incoming ones. :meth:`Link.send` may be called
from any thread: it encodes the message (raising :class:`LinkError` at once if it
cannot be encoded) and puts the frame in a bounded outgoing queue
(:data:`SEND_QUEUE_FRAMES`); when the queue is full the oldest frame is dropped and
counted. While a stream transport is down (TCP lost, serial unplugged) outgoing frames
are dropped and counted, not kept: stale telemetry and commands must not burst out on
reconnection (resend what matters after the link is back). :meth:`Link.close` sends
what is still queued (for up to 1 s) before closing, so a last "stop motors" command
goes out. Received messages wait in a bounded queue (:data:`RECEIVE_QUEUE_MESSAGES`,
oldest dropped when full) for :meth:`Link.recv`.

Bad input never stops the I/O thread: junk bytes, corrupted and truncated frames are
counted in :attr:`LinkStats.bad_frames` and skipped.

Signing: ``open_link(..., signing=SigningConfig(key))`` signs every frame the link
sends and checks every frame it receives (:mod:`mavlink_bridge.signing`): forged and
replayed frames are dropped and counted, verified ones arrive with ``Received.signed``.
"""

from __future__ import annotations

import collections
import functools
import logging
import os
import select
import socket
import threading
import time
from dataclasses import dataclass

from mavlink_bridge.errors import LinkClosedError, LinkError, LinkOpenError
from mavlink_bridge.messages import Received

log = logging.getLogger(__name__)

__all__ = ["Link", "LinkStats", "open_link", "SEND_QUEUE_FRAMES", "RECEIVE_QUEUE_MESSAGES",
           "CONNECTED_TIMEOUT_S", "RECONNECT_DELAYS_S"]

#: Outgoing frames queued per link (about 10 s of a 20 Hz sensor plus heartbeats).
SEND_QUEUE_FRAMES = 256
#: Received messages kept until :meth:`Link.recv` takes them.
RECEIVE_QUEUE_MESSAGES = 10000
#: A datagram link counts as connected while something arrived this recently, s.
CONNECTED_TIMEOUT_S = 3.0
#: Delays between reconnection attempts of stream transports, s (the last repeats).
RECONNECT_DELAYS_S = (1.0, 2.0, 4.0, 5.0)
#: udpin answers every peer heard from this recently (or else the latest one), s.
UDP_PEER_TIMEOUT_S = 10.0
#: TCP connect timeout, s.
TCP_CONNECT_TIMEOUT_S = 2.0
#: How long close() waits for the I/O thread to flush the queue and stop, s.
CLOSE_TIMEOUT_S = 1.0

_UDP_MAX_DATAGRAM = 65535
_READ_CHUNK = 65536
_POLL_S = 0.5


@dataclass(frozen=True)
class LinkStats:
    """Counters of one link.

    Attributes
    ----------
    sent : int
        Frames handed to the transport.
    received : int
        Messages decoded and queued for :meth:`Link.recv`.
    bad_frames : int
        Runs of received bytes that were not a valid frame (junk, bad CRC, truncated).
    unknown_messages : int
        Valid frames of messages the ``ardupilotmega`` dialect does not define (PX4's
        ``EVENT``, ``CURRENT_EVENT_SEQUENCE``, ...): skipped, and not bad.
    reconnects : int
        Times a lost stream transport came back (TCP reconnected, new tcpin client
        after a loss, serial device reopened).
    last_receive_s : float or None
        ``time.monotonic()`` of the last decoded message.
    send_dropped : int
        Outgoing frames dropped: queue full, transport down, or no udpin peer yet.
    receive_dropped : int
        Received messages dropped because nobody called :meth:`Link.recv` in time.
    bad_signatures : int
        Signed frames dropped (links opened with ``signing``): wrong signature, or a
        replayed or too old timestamp.
    unsigned : int
        Unsigned frames received on a link opened with ``signing`` (delivered with
        ``Received.signed`` False if it accepts unsigned frames, else dropped).
    """

    sent: int
    received: int
    bad_frames: int
    reconnects: int
    last_receive_s: float | None
    send_dropped: int = 0
    receive_dropped: int = 0
    bad_signatures: int = 0
    unsigned: int = 0
    unknown_messages: int = 0


class _DropOldestQueue:
    """Bounded FIFO that drops its oldest item instead of blocking the producer."""

    def __init__(self, maxlen: int):
        self._items: collections.deque = collections.deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self._woken = False

    def put(self, item) -> bool:
        """Append ``item``; return True if the oldest item had to be dropped for it."""
        with self._cond:
            dropped = len(self._items) >= self._maxlen
            if dropped:
                self._items.popleft()
            self._items.append(item)
            self._cond.notify()
            return dropped

    def get(self, timeout_s: float | None):
        """Oldest item, waiting up to ``timeout_s`` (None: until :meth:`wake`)."""
        deadline = None if timeout_s is None else time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while not self._items:
                if self._woken:
                    return None
                if deadline is None:
                    self._cond.wait()
                else:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._cond.wait(remaining)
            return self._items.popleft()

    def get_nowait(self):
        with self._cond:
            return self._items.popleft() if self._items else None

    def clear(self) -> int:
        with self._cond:
            n = len(self._items)
            self._items.clear()
            return n

    def wake(self) -> None:
        """Release every waiting :meth:`get` for good (used by close)."""
        with self._cond:
            self._woken = True
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._items)


class Link:
    """A MAVLink link. Open one with :func:`open_link`; use it as a context manager.

    Attributes
    ----------
    url : str
        The URL it was opened with.
    """

    def __init__(self, url: str, source_system: int, source_component: int, signing=None):
        from mavlink_bridge.codec import Encoder, Framer   # pymavlink is imported here
        from mavlink_bridge.signing import signing_state
        self.url = url
        # One signing state per link: its framer's accepted timestamps move the clock
        # its encoder signs with.
        self._signing = signing_state(signing)
        self._encoder = Encoder(source_system, source_component, signing=self._signing)
        self._framer_factory = functools.partial(Framer, signing=self._signing)
        self._inbox = _DropOldestQueue(RECEIVE_QUEUE_MESSAGES)
        self._closed = False
        self._stats_lock = threading.Lock()
        self._counts = {"sent": 0, "received": 0, "reconnects": 0, "send_dropped": 0,
                        "receive_dropped": 0}
        self._framers: list = []
        self._last_receive_s: float | None = None
        self._drop_reasons_logged: set[str] = set()

    # -- public API ------------------------------------------------------------------

    def send(self, message) -> None:
        """Queue ``message`` for sending; returns at once (thread-safe).

        Parameters
        ----------
        message : mavlink_bridge.messages.Message

        Raises
        ------
        LinkClosedError
            The link is closed.
        LinkError
            The message cannot be encoded.
        """
        if self._closed:
            raise LinkClosedError(f"link {self.url} is closed")
        self._send_frame(self._encoder.encode(message))

    def recv(self, timeout_s: float | None = None) -> Received | None:
        """The next received message.

        Parameters
        ----------
        timeout_s : float or None
            Longest wait, s; 0 polls; None waits until a message arrives or the link
            is closed.

        Returns
        -------
        Received or None
            None on timeout (or when another thread closes the link meanwhile).

        Raises
        ------
        LinkClosedError
            The link was already closed.
        """
        if self._closed:
            raise LinkClosedError(f"link {self.url} is closed")
        return self._inbox.get(timeout_s)

    def set_source(self, source_system: int, source_component: int) -> None:
        """Change the ids our frames are sent from (e.g. once the vehicle's system id is
        learned from its first heartbeat); thread-safe, applies to the next ``send``.

        Raises
        ------
        LinkError
            An id out of range (system 1-255, component 0-255).
        """
        if not (isinstance(source_system, int) and 1 <= source_system <= 255):
            raise LinkError(f"link {self.url}: source_system must be 1-255, got {source_system!r}")
        if not (isinstance(source_component, int) and 0 <= source_component <= 255):
            raise LinkError(f"link {self.url}: source_component must be 0-255, got {source_component!r}")
        self._encoder.set_source(source_system, source_component)

    @property
    def source(self) -> tuple[int, int]:
        """``(system id, component id)`` our frames are sent from."""
        return self._encoder.source

    def close(self) -> None:
        """Send what is queued (up to :data:`CLOSE_TIMEOUT_S`), stop and release the transport.

        Idempotent; pending :meth:`recv` calls return None.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._close_hook()
        finally:
            self._inbox.wake()

    def __enter__(self) -> "Link":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url}{' closed' if self._closed else ''}>"

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def stats(self) -> LinkStats:
        """A snapshot of the link's counters."""
        with self._stats_lock:
            c = dict(self._counts)
            last = self._last_receive_s
        bad = sum(f.bad_frames for f in self._framers)
        return LinkStats(sent=c["sent"], received=c["received"], bad_frames=bad,
                         reconnects=c["reconnects"], last_receive_s=last,
                         send_dropped=c["send_dropped"], receive_dropped=c["receive_dropped"],
                         bad_signatures=sum(f.bad_signatures for f in self._framers),
                         unsigned=sum(f.unsigned for f in self._framers),
                         unknown_messages=sum(f.unknown_messages for f in self._framers))

    @property
    def connected(self) -> bool:
        """Whether the other side is believed reachable.

        Stream transports (TCP, serial): the connection is up. Datagram and virtual
        links: a message arrived in the last :data:`CONNECTED_TIMEOUT_S`.
        """
        return self._recently_received()

    @property
    def local_address(self) -> tuple[str, int] | None:
        """``(host, port)`` of the local socket (for ``...:0`` URLs); None if not a socket."""
        return None

    # -- helpers for backends ----------------------------------------------------------

    def _recently_received(self) -> bool:
        last = self._last_receive_s
        return last is not None and time.monotonic() - last < CONNECTED_TIMEOUT_S

    def _count(self, name: str, n: int = 1) -> None:
        with self._stats_lock:
            self._counts[name] += n

    def _dropped_on_send(self, n: int, why: str) -> None:
        if n <= 0:
            return
        self._count("send_dropped", n)
        if why not in self._drop_reasons_logged:     # once per reason, not per frame
            self._drop_reasons_logged.add(why)
            log.warning("link %s: dropping outgoing frames (%s); counted in stats.send_dropped",
                        self.url, why)

    def _deliver(self, framer, data: bytes, end_of_datagram: bool) -> None:
        decoded = framer.feed_frames(data, end_of_datagram)
        if not decoded:
            return
        now = time.monotonic()
        dropped = 0
        for message, system_id, component_id, signed in decoded:
            dropped += self._inbox.put(Received(message, system_id, component_id, now, signed))
        with self._stats_lock:
            self._counts["received"] += len(decoded)
            self._counts["receive_dropped"] += dropped
            self._last_receive_s = now

    def _new_framer(self):
        framer = self._framer_factory()
        self._framers.append(framer)
        return framer

    # -- hooks -----------------------------------------------------------------------

    def _send_frame(self, frame: bytes) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _close_hook(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


# ------------------------------------------------------------------------ virtual


_channels: dict[str, list["_VirtualLink"]] = {}
_channels_lock = threading.Lock()


class _VirtualLink(Link):
    """``sim://NAME``: delivers each frame to the other links of the same name."""

    def __init__(self, url: str, name: str, source_system: int, source_component: int,
                 signing=None):
        super().__init__(url, source_system, source_component, signing)
        self._name = name
        self._framer = self._new_framer()
        self._framer_lock = threading.Lock()
        with _channels_lock:
            _channels.setdefault(name, []).append(self)

    def _send_frame(self, frame: bytes) -> None:
        with _channels_lock:
            peers = [p for p in _channels.get(self._name, ()) if p is not self]
        for peer in peers:
            peer._receive_frame(frame)
        self._count("sent")

    def _receive_frame(self, frame: bytes) -> None:
        if self._closed:
            return
        with self._framer_lock:
            self._deliver(self._framer, frame, end_of_datagram=True)

    def _close_hook(self) -> None:
        with _channels_lock:
            peers = _channels.get(self._name, [])
            if self in peers:
                peers.remove(self)
            if not peers:
                _channels.pop(self._name, None)

    @property
    def connected(self) -> bool:
        """True while another link is open on the same channel."""
        with _channels_lock:
            return not self._closed and len(_channels.get(self._name, ())) > 1


# ---------------------------------------------------------------------- transports


class _TransportLost(Exception):
    """Raised by a transport when its connection is gone (the I/O thread handles it)."""


class _Transport:
    """A byte transport driven by the I/O thread (never used from another thread)."""

    datagram = False
    reconnectable = False
    description = ""

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    @property
    def up(self) -> bool:
        raise NotImplementedError

    def filenos(self) -> list[int]:
        raise NotImplementedError

    def read(self, ready: set[int]) -> list[tuple[bytes, bool]]:
        """Chunks of bytes ``(data, end_of_datagram)`` available now."""
        raise NotImplementedError

    def write(self, frame: bytes) -> bool:
        """Send one frame; False when there is nobody to send it to."""
        raise NotImplementedError

    def local_address(self):
        return None


def _resolve_ipv4(host: str, port: int) -> tuple[str, int]:
    info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    return info[0][4][0], port


class _OneSocket(_Transport):
    """A transport over one non-blocking socket, ``None`` while closed."""

    def __init__(self):
        self._sock: socket.socket | None = None

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def up(self) -> bool:
        return self._sock is not None

    def filenos(self) -> list[int]:
        return [self._sock.fileno()]

    def local_address(self):
        return self._sock.getsockname()[:2] if self._sock is not None else None


class _UdpSocket(_OneSocket):
    """What ``udpin`` and ``udpout`` share: one datagram socket."""

    datagram = True

    def _bind(self, address: tuple[str, int]) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # No SO_REUSEADDR (pymavlink sets it): on Linux it lets a second process bind
            # the same UDP port and silently steal datagrams; "address in use" is better.
            sock.bind(address)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        self._sock = sock

    def _datagrams(self):
        """Every datagram waiting now, as ``(data, sender address)``."""
        while True:
            try:
                yield self._sock.recvfrom(_UDP_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue   # ICMP port unreachable from an earlier send: nobody listening yet

    def _send_to(self, frame: bytes, address) -> None:
        try:
            self._sock.sendto(frame, address)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            pass
        except OSError as exc:
            log.debug("%s: sendto %s failed: %s", self.description, address, exc)


class _UdpIn(_UdpSocket):
    def __init__(self, host: str, port: int):
        super().__init__()
        self._bind_to = (host, port)
        self._peers: dict[tuple, float] = {}
        self._latest_peer = None
        self.description = f"udpin {host}:{port}"

    def open(self) -> None:
        self._bind(_resolve_ipv4(*self._bind_to))

    def read(self, ready):
        chunks = []
        for data, addr in self._datagrams():
            self._peers[addr] = time.monotonic()
            self._latest_peer = addr
            chunks.append((data, True))
        return chunks

    def write(self, frame: bytes) -> bool:
        if self._latest_peer is None:
            return False
        now = time.monotonic()
        peers = [a for a, t in self._peers.items() if now - t < UDP_PEER_TIMEOUT_S] or [self._latest_peer]
        for addr in peers:
            self._send_to(frame, addr)
        return True


class _UdpOut(_UdpSocket):
    def __init__(self, host: str, port: int):
        super().__init__()
        self._dest_spec = (host, port)
        self._dest = None
        self.description = f"udpout {host}:{port}"

    def open(self) -> None:
        self._dest = _resolve_ipv4(*self._dest_spec)
        self._bind(("127.0.0.1" if self._dest[0].startswith("127.") else "0.0.0.0", 0))

    def read(self, ready):
        return [(data, True) for data, _ in self._datagrams()]

    def write(self, frame: bytes) -> bool:
        self._send_to(frame, self._dest)
        return True


def _send_all(sock: socket.socket, frame: bytes) -> None:
    """Write a whole frame to a stream socket (short blocking wait if its buffer is full)."""
    view = memoryview(frame)
    deadline = time.monotonic() + 1.0
    while view:
        try:
            n = sock.send(view)
            view = view[n:]
        except (BlockingIOError, InterruptedError):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _TransportLost("peer does not read (send buffer full for 1 s)")
            select.select([], [sock], [], remaining)
        except OSError as exc:
            raise _TransportLost(str(exc) or type(exc).__name__) from exc


def _recv_stream(sock: socket.socket) -> bytes:
    try:
        data = sock.recv(_READ_CHUNK)
    except (BlockingIOError, InterruptedError):
        return b""
    except OSError as exc:
        raise _TransportLost(str(exc) or type(exc).__name__) from exc
    if not data:
        raise _TransportLost("closed by peer")
    return data


class _TcpClient(_OneSocket):
    reconnectable = True

    def __init__(self, host: str, port: int):
        super().__init__()
        self._addr = (host, port)
        self.description = f"tcp {host}:{port}"

    def open(self) -> None:
        sock = socket.create_connection(self._addr, timeout=TCP_CONNECT_TIMEOUT_S)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock = sock

    def read(self, ready):
        data = _recv_stream(self._sock)
        return [(data, False)] if data else []

    def write(self, frame: bytes) -> bool:
        _send_all(self._sock, frame)
        return True


class _TcpServer(_Transport):
    """tcpin: the listening socket stays open; one client at a time."""

    def __init__(self, host: str, port: int, on_client):
        self._bind = (host, port)
        self._listen: socket.socket | None = None
        self._client: socket.socket | None = None
        self._on_client = on_client     # callback(event: str, detail: str)
        self.description = f"tcpin {host}:{port}"

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(_resolve_ipv4(*self._bind))
            sock.listen(1)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        self._listen = sock

    def close(self) -> None:
        self._drop_client()
        if self._listen is not None:
            self._listen.close()
            self._listen = None

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    @property
    def up(self) -> bool:
        return self._listen is not None

    @property
    def client_connected(self) -> bool:
        return self._client is not None

    def filenos(self) -> list[int]:
        fds = [self._listen.fileno()]
        if self._client is not None:
            fds.append(self._client.fileno())
        return fds

    def read(self, ready):
        chunks = []
        if self._listen.fileno() in ready:
            try:
                client, addr = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                client = None
            if client is not None:
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                client.setblocking(False)
                replaced = self._client is not None
                self._drop_client()
                self._client = client
                self._on_client("connected", f"{addr[0]}:{addr[1]}" + (" (replaces the previous client)"
                                                                      if replaced else ""))
                return chunks   # the new client's fd is polled from the next round
        if self._client is not None and self._client.fileno() in ready:
            try:
                data = _recv_stream(self._client)
            except _TransportLost as exc:
                self._drop_client()
                self._on_client("lost", str(exc))
                return chunks
            if data:
                chunks.append((data, False))
        return chunks

    def write(self, frame: bytes) -> bool:
        if self._client is None:
            return False
        try:
            _send_all(self._client, frame)
        except _TransportLost as exc:
            self._drop_client()
            self._on_client("lost", str(exc))
            return False
        return True

    def local_address(self):
        return self._listen.getsockname()[:2] if self._listen is not None else None


class _Serial(_Transport):
    reconnectable = True

    def __init__(self, device: str, baud: int):
        self._device = device
        self._baud = baud
        self._port = None
        self.description = f"serial {device} at {baud} baud"

    def open(self) -> None:
        try:
            import serial   # pyserial, only for serial links
        except ImportError as exc:
            raise OSError("serial links need pyserial (pip install pyserial)") from exc
        try:
            self._port = serial.Serial(self._device, self._baud, timeout=0, write_timeout=1.0)
        except (serial.SerialException, ValueError) as exc:
            raise OSError(str(exc)) from exc

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except Exception:
                pass
            self._port = None

    @property
    def up(self) -> bool:
        return self._port is not None

    def filenos(self) -> list[int]:
        return [self._port.fileno()]

    def read(self, ready):
        try:
            waiting = self._port.in_waiting
            data = self._port.read(max(waiting, 1))
        except Exception as exc:      # pyserial raises SerialException / OSError
            raise _TransportLost(str(exc) or type(exc).__name__) from exc
        return [(bytes(data), False)] if data else []

    def write(self, frame: bytes) -> bool:
        try:
            self._port.write(frame)
        except Exception as exc:
            raise _TransportLost(str(exc) or type(exc).__name__) from exc
        return True


# --------------------------------------------------------------------- socket link


class _TransportLink(Link):
    """A link over a socket or serial transport, driven by one I/O thread."""

    def __init__(self, url: str, transport_factory, source_system: int, source_component: int,
                 reconnect: bool, signing=None):
        super().__init__(url, source_system, source_component, signing)
        self._outbox = _DropOldestQueue(SEND_QUEUE_FRAMES)
        self._reconnect = reconnect
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._transport: _Transport = transport_factory(self._client_event)
        self._stream_up = False
        self._had_client = False
        self._framer = self._new_framer()
        try:
            self._transport.open()
        except (OSError, ValueError) as exc:     # ValueError: e.g. an unencodable host name
            self._close_pipe()
            raise LinkOpenError(f"cannot open link {url}: {_one_line(exc)}") from exc
        self._stream_up = not isinstance(self._transport, _TcpServer)
        self._thread = threading.Thread(target=self._run, name=f"mavlink-io {url}", daemon=True)
        self._thread.start()

    # -- public ----------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        if self._closed:
            return False
        if self._transport.datagram:
            return self._recently_received()
        return self._stream_up

    @property
    def local_address(self):
        try:
            return self._transport.local_address()
        except OSError:
            return None

    # -- hooks -----------------------------------------------------------------------

    def _send_frame(self, frame: bytes) -> None:
        if self._outbox.put(frame):
            self._dropped_on_send(1, "the send queue is full")
        self._wake()

    def _close_hook(self) -> None:
        self._stop.set()
        self._wake()
        self._thread.join(CLOSE_TIMEOUT_S + 1.0)
        if self._thread.is_alive():
            log.warning("link %s: the I/O thread did not stop in time", self.url)
        else:
            self._transport.close()
            self._close_pipe()

    # -- I/O thread --------------------------------------------------------------------

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"\0")
        except (BlockingIOError, OSError):
            pass    # already woken (pipe full) or closing

    def _close_pipe(self) -> None:
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def _client_event(self, event: str, detail: str) -> None:
        """tcpin client connected/lost (called from the I/O thread)."""
        if event == "connected":
            if self._had_client:
                self._count("reconnects")
            self._had_client = True
            self._stream_up = True
            log.info("link %s: client %s", self.url, detail)
        else:
            self._stream_up = False
            log.warning("link %s: client lost (%s); waiting for a new connection", self.url, detail)

    def _run(self) -> None:
        retry_index = 0
        next_retry_s = 0.0
        lost_at_s = 0.0
        try:
            while not self._stop.is_set():
                t = self._transport
                if not t.up:
                    # Stream transport lost: drop what is queued, retry with back-off.
                    self._dropped_on_send(self._outbox.clear(), "the transport is down")
                    now = time.monotonic()
                    if self._reconnect and now >= next_retry_s:
                        try:
                            t.open()
                        except OSError as exc:
                            delay = RECONNECT_DELAYS_S[min(retry_index, len(RECONNECT_DELAYS_S) - 1)]
                            retry_index += 1
                            next_retry_s = now + delay
                            log.debug("link %s: reconnect failed (%s); next try in %.0f s",
                                      self.url, _one_line(exc), delay)
                        else:
                            self._stream_up = True
                            self._count("reconnects")
                            log.info("link %s: reconnected after %.1f s", self.url, now - lost_at_s)
                            continue
                    wait = max(0.0, next_retry_s - time.monotonic()) if self._reconnect else _POLL_S
                    self._wait([], min(wait, _POLL_S))
                    continue
                try:
                    self._flush()
                    ready = self._wait(t.filenos(), _POLL_S)
                    if ready:
                        for data, end in t.read(ready):
                            self._deliver(self._framer, data, end)
                except _TransportLost as exc:
                    t.close()
                    self._stream_up = False
                    lost_at_s = time.monotonic()
                    next_retry_s = lost_at_s + RECONNECT_DELAYS_S[0]
                    retry_index = 1
                    if self._reconnect and t.reconnectable:
                        log.warning("link %s: connection lost (%s); reconnecting every %g-%g s",
                                    self.url, exc, RECONNECT_DELAYS_S[0], RECONNECT_DELAYS_S[-1])
                    else:
                        log.error("link %s: connection lost (%s); not reconnecting", self.url, exc)
                        self._reconnect = False
            # Closing: send what is still queued, for a bounded time.
            if self._transport.up:
                deadline = time.monotonic() + CLOSE_TIMEOUT_S
                try:
                    while len(self._outbox) and time.monotonic() < deadline:
                        self._flush()
                except _TransportLost:
                    pass
        except Exception:   # a bug: log it rather than let the thread die silently
            log.exception("link %s: I/O thread failed", self.url)
            self._stream_up = False

    def _flush(self) -> None:
        t = self._transport
        sent = 0
        unrouted = 0
        while True:
            frame = self._outbox.get_nowait()
            if frame is None:
                break
            if t.write(frame):
                sent += 1
            else:
                unrouted += 1
        if sent:
            self._count("sent", sent)
        if unrouted:
            why = ("no peer has sent anything yet (udpin learns its peer from the first datagram)"
                   if t.datagram else "no client is connected")
            self._dropped_on_send(unrouted, why)

    def _wait(self, fds: list[int], timeout_s: float) -> set[int]:
        try:
            readable, _, _ = select.select([self._wake_r, *fds], [], [], timeout_s)
        except InterruptedError:
            return set()
        except (OSError, ValueError) as exc:
            raise _TransportLost(f"select failed: {exc}") from exc
        if self._wake_r in readable:
            try:
                while os.read(self._wake_r, 4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        return {fd for fd in readable if fd != self._wake_r}


def _one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return " ".join(text.split())


# ------------------------------------------------------------------------- opening


_URL_FORMS = ("udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
              "a serial device such as /dev/ttyAMA0 (optionally /dev/ttyAMA0,BAUD) or sim://NAME")


def _host_port(url: str, rest: str, allow_zero_port: bool) -> tuple[str, int]:
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise LinkOpenError(f"bad link URL {url!r}: expected HOST:PORT after the scheme "
                            f"(forms: {_URL_FORMS})")
    port = int(port_text)
    if port > 65535 or (port == 0 and not allow_zero_port):
        raise LinkOpenError(f"bad link URL {url!r}: port {port} is out of range")
    return host, port


def _is_serial_device(url: str) -> bool:
    device = url.split(",", 1)[0]
    return device.startswith("/") or (device.upper().startswith("COM") and device[3:].isdigit())


def open_link(url: str, *, source_system: int, source_component: int = 191, baud: int = 57600,
              reconnect: bool = True, signing=None) -> Link:
    """Open a MAVLink 2 link.

    Parameters
    ----------
    url : str
        ``sim://NAME``, ``udpin:HOST:PORT``, ``udp:HOST:PORT`` (= udpin),
        ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial device
        (``/dev/ttyAMA0``, ``/dev/ttyUSB0,921600``, ``COM3``); see the module docstring.
    source_system : int
        Our MAVLink system id (1-255); companions use the vehicle's.
    source_component : int
        Our component id; default ``MAV_COMP_ID_ONBOARD_COMPUTER`` (191).
    baud : int
        Serial baud rate (a ``,BAUD`` suffix of the device wins).
    reconnect : bool
        Re-establish lost TCP connections and serial devices in the background.
    signing : mavlink_bridge.signing.SigningConfig or None
        MAVLink 2 signing for this link (every transport, ``sim://`` included): sign
        what it sends, check what it receives (:attr:`Received.signed`,
        :attr:`LinkStats.bad_signatures`, :attr:`LinkStats.unsigned`). None: nothing
        is signed or checked.

    Returns
    -------
    Link

    Raises
    ------
    LinkOpenError
        Malformed URL or ids, or the transport cannot be opened (address in use, TCP
        connection refused, no such serial device); the message is one line naming
        the URL.
    LinkError
        pymavlink is not installed.
    """
    if not isinstance(url, str) or not url.strip():
        raise LinkOpenError(f"bad link URL {url!r}: expected {_URL_FORMS}")
    url = url.strip()
    if not (isinstance(source_system, int) and 1 <= source_system <= 255):
        raise LinkOpenError(f"link {url}: source_system must be 1-255, got {source_system!r}")
    if not (isinstance(source_component, int) and 0 <= source_component <= 255):
        raise LinkOpenError(f"link {url}: source_component must be 0-255, got {source_component!r}")
    from mavlink_bridge.signing import SigningConfig
    if signing is not None and not isinstance(signing, SigningConfig):
        raise LinkOpenError(f"link {url}: signing must be a SigningConfig or None, "
                            f"got {type(signing).__name__}")
    scheme, sep, rest = url.partition(":")
    scheme = scheme.lower()
    if url.lower().startswith("sim://"):
        name = url[len("sim://"):]
        if not name:
            raise LinkOpenError(f"bad link URL {url!r}: sim:// needs a channel name (sim://NAME)")
        return _VirtualLink(url, name, source_system, source_component, signing)
    if sep and scheme in ("udpin", "udp", "udpout", "tcp", "tcpin"):
        host, port = _host_port(url, rest, allow_zero_port=scheme in ("udpin", "udp", "tcpin"))
        if scheme in ("udpin", "udp"):
            factory = lambda _cb: _UdpIn(host, port)  # noqa: E731
        elif scheme == "udpout":
            factory = lambda _cb: _UdpOut(host, port)  # noqa: E731
        elif scheme == "tcp":
            factory = lambda _cb: _TcpClient(host, port)  # noqa: E731
        else:
            factory = lambda cb: _TcpServer(host, port, cb)  # noqa: E731
        return _TransportLink(url, factory, source_system, source_component, reconnect, signing)
    if _is_serial_device(url):
        device, _, baud_text = url.partition(",")
        if baud_text:
            if not baud_text.isdigit():
                raise LinkOpenError(f"bad link URL {url!r}: baud rate {baud_text!r} is not a number")
            baud = int(baud_text)
        if not (isinstance(baud, int) and baud > 0):
            raise LinkOpenError(f"link {url}: baud must be a positive integer, got {baud!r}")
        return _TransportLink(url, lambda _cb: _Serial(device, baud), source_system, source_component,
                              reconnect, signing)
    raise LinkOpenError(f"bad link URL {url!r}: expected {_URL_FORMS}")

