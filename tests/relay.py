"""A lossy UDP relay for fault tests: real sockets in the middle of a UDP link.

::

    client (udpout:RELAY)  <-->  LossyRelay  <-->  forward_to (e.g. a udpin link)

Datagrams that reach the relay's listening port are sent on to ``forward_to`` from
the relay's second socket; what comes back to that socket from ``forward_to`` is sent
to the client address heard from most recently. Each datagram, in either direction,
is independently dropped with probability ``loss``, else corrupted (one random byte
changed) with probability ``corrupt``, and sent twice with probability ``duplicate``.
The random choices come from one ``random.Random(seed)``, so a run with the same
datagrams in the same order makes the same choices. :meth:`LossyRelay.pause` drops
everything (the peer is gone: no answers, no ICMP errors) until :meth:`LossyRelay.resume`.

Import it from a test as ``from relay import LossyRelay`` (pytest puts ``tests/`` on
``sys.path``, as for ``conftest``).
"""

from __future__ import annotations

import random
import select
import socket
import threading
from dataclasses import dataclass

__all__ = ["LossyRelay", "DirectionStats", "RelayStats"]

_MAX_DATAGRAM = 65535
_POLL_S = 0.05


@dataclass(frozen=True)
class DirectionStats:
    """Counters of one direction of the relay.

    Attributes
    ----------
    received : int
        Datagrams that reached the relay.
    forwarded : int
        Datagrams sent on (a duplicate counts once more; a send the kernel refused does
        not count).
    dropped : int
        Lost on purpose (``loss``), or nowhere to send them (no client heard from yet).
    paused : int
        Dropped because the relay was paused.
    corrupted : int
        Sent on with one byte changed.
    duplicated : int
        Sent on twice.
    """

    received: int = 0
    forwarded: int = 0
    dropped: int = 0
    paused: int = 0
    corrupted: int = 0
    duplicated: int = 0


@dataclass(frozen=True)
class RelayStats:
    """``to_server``: client -> ``forward_to``; ``to_client``: the answers."""

    to_server: DirectionStats
    to_client: DirectionStats


class LossyRelay:
    """A UDP relay thread that loses, corrupts and duplicates datagrams.

    Parameters
    ----------
    listen_port : int
        Port the client sends to, on 127.0.0.1 (0: a free one, see :attr:`address`).
    forward_to : (str, int)
        Where the client's datagrams go.
    loss, corrupt, duplicate : float
        Probabilities in [0, 1] per datagram (both directions); plain attributes, so a
        test may change them while the relay runs.
    seed : int
        Seed of the random choices.
    host : str
        Address to listen on.

    Examples
    --------
    >>> with LossyRelay(forward_to=("127.0.0.1", port), loss=0.2) as relay:   # doctest: +SKIP
    ...     link = open_link(f"udpout:127.0.0.1:{relay.address[1]}", source_system=2)
    """

    def __init__(self, listen_port: int = 0, forward_to: tuple[str, int] | None = None, loss: float = 0.2,
                 seed: int = 0, corrupt: float = 0.0, duplicate: float = 0.0, host: str = "127.0.0.1"):
        if forward_to is None:
            raise ValueError("LossyRelay needs forward_to=(host, port)")
        for name, p in (("loss", loss), ("corrupt", corrupt), ("duplicate", duplicate)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} = {p!r}: expected a probability in [0, 1]")
        self.loss = loss
        self.corrupt = corrupt
        self.duplicate = duplicate
        self._forward_to = (socket.gethostbyname(forward_to[0]), int(forward_to[1]))
        self._rng = random.Random(seed)
        self._client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._server_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._client_sock.bind((host, listen_port))
            self._server_sock.bind((host, 0))
        except OSError:
            self._client_sock.close()
            self._server_sock.close()
            raise
        for s in (self._client_sock, self._server_sock):
            s.setblocking(False)
        self._client_addr: tuple[str, int] | None = None
        self._paused = False
        self._lock = threading.Lock()
        self._counts = {d: dict.fromkeys(DirectionStats.__dataclass_fields__, 0)
                        for d in ("to_server", "to_client")}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- control -----------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` clients send to."""
        return self._client_sock.getsockname()[:2]

    @property
    def client_address(self) -> tuple[str, int] | None:
        """The client heard from most recently (answers go there)."""
        return self._client_addr

    def start(self) -> "LossyRelay":
        """Start the relay thread; returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="lossy-relay", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close both sockets (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for s in (self._client_sock, self._server_sock):
            s.close()

    def pause(self) -> None:
        """The peer disappears: every datagram, both ways, is dropped until :meth:`resume`."""
        with self._lock:
            self._paused = True

    def resume(self) -> None:
        """The peer is back."""
        with self._lock:
            self._paused = False

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def stats(self) -> RelayStats:
        """A snapshot of the counters."""
        with self._lock:
            return RelayStats(DirectionStats(**self._counts["to_server"]),
                              DirectionStats(**self._counts["to_client"]))

    def __enter__(self) -> "LossyRelay":
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop()

    # -- thread ------------------------------------------------------------------------

    def _run(self) -> None:
        socks = [self._client_sock, self._server_sock]
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select(socks, [], [], _POLL_S)
            except (OSError, ValueError):
                return          # sockets closed under us by stop()
            for sock in readable:
                while True:
                    try:
                        data, addr = sock.recvfrom(_MAX_DATAGRAM)
                    except (BlockingIOError, InterruptedError):
                        break
                    except ConnectionRefusedError:
                        continue    # ICMP from an earlier send to a closed port
                    except OSError:
                        return
                    if sock is self._client_sock:
                        self._client_addr = addr
                        self._relay("to_server", data, self._server_sock, self._forward_to)
                    elif addr == self._forward_to:
                        self._relay("to_client", data, self._client_sock, self._client_addr)

    def _relay(self, direction: str, data: bytes, out: socket.socket, dest) -> None:
        with self._lock:
            c = self._counts[direction]
            c["received"] += 1
            if self._paused:
                c["paused"] += 1
                return
            rng = self._rng
            # Draw all three choices for every datagram so that changing one probability
            # does not shift the random sequence of the others.
            lose, spoil, twice = rng.random(), rng.random(), rng.random()
            where, flip = rng.randrange(max(len(data), 1)), rng.randrange(1, 256)
            if lose < self.loss or dest is None:
                c["dropped"] += 1
                return
            if spoil < self.corrupt and data:
                data = bytearray(data)
                data[where] ^= flip
                data = bytes(data)
                c["corrupted"] += 1
            copies = 2 if twice < self.duplicate else 1
            if copies == 2:
                c["duplicated"] += 1
            # Counted before sending, so that a receiver never sees a datagram the
            # counters do not show yet.
            c["forwarded"] += copies
        for _ in range(copies):
            try:
                out.sendto(data, dest)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError, OSError):
                with self._lock:
                    self._counts[direction]["forwarded"] -= 1
