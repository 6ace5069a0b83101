"""A read-only MAVLink FTP server (the ``FILE_TRANSFER_PROTOCOL`` sub-protocol), pure.

Ground stations try MAVLink FTP before the parameter protocol: MAVProxy's ``param
fetch`` asks for ``@PARAM/param.pck`` (ArduPilot's packed parameter file) and falls
back to ``PARAM_REQUEST_LIST`` only after its FTP request times out (seconds); QGC
asks components for their metadata files. A component that answers at once, with the
file or with a NAK, spares them the wait.

:class:`FtpServer` takes the payload of each request (``FILE_TRANSFER_PROTOCOL.payload``)
and returns the payloads of its replies; the caller wraps them in messages addressed
to the requester. Files are served by a callable ``open_file(path) -> bytes | None``
(``None``: no such file), read when a client opens them, so a session reads one
consistent snapshot. Directories are listed from ``listing(path) -> list[(name, size)]
| None``. Every write operation is refused (``ERR_FileProtected``), anything unknown
gets ``ERR_UnknownCommand``.

Protocol (https://mavlink.io/en/services/ftp.html, as ArduPilot's ``GCS_FTP.cpp`` and
PX4's ``mavlink_ftp.cpp`` serve it): a 12-byte header (``seq_number`` uint16,
``session``, ``opcode``, ``size``, ``req_opcode``, ``burst_complete``, padding, ``offset``
uint32) and up to 239 data bytes. A reply has ``seq_number`` one more than the request
(a burst counts on from there), ``req_opcode`` the request's opcode, ``opcode`` ACK or
NAK; a NAK's first data byte is the error. A request repeated with the same sequence
number (its reply was lost) gets the same replies again without being executed twice.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

#: FTP header: seq_number, session, opcode, size, req_opcode, burst_complete, padding, offset.
_HEADER = struct.Struct("<HBBBBBBI")
HEADER_BYTES = _HEADER.size
#: Data bytes one FTP packet carries (251 payload bytes less the header).
MAX_DATA_BYTES = 239

OP_NONE = 0
OP_TERMINATE_SESSION = 1
OP_RESET_SESSIONS = 2
OP_LIST_DIRECTORY = 3
OP_OPEN_FILE_RO = 4
OP_READ_FILE = 5
OP_CREATE_FILE = 6
OP_WRITE_FILE = 7
OP_REMOVE_FILE = 8
OP_CREATE_DIRECTORY = 9
OP_REMOVE_DIRECTORY = 10
OP_OPEN_FILE_WO = 11
OP_TRUNCATE_FILE = 12
OP_RENAME = 13
OP_CALC_FILE_CRC32 = 14
OP_BURST_READ_FILE = 15
OP_ACK = 128
OP_NAK = 129

ERR_FAIL = 1
ERR_INVALID_DATA_SIZE = 3
ERR_INVALID_SESSION = 4
ERR_NO_SESSIONS_AVAILABLE = 5
ERR_EOF = 6
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_PROTECTED = 9
ERR_FILE_NOT_FOUND = 10

_WRITE_OPS = {OP_CREATE_FILE, OP_WRITE_FILE, OP_REMOVE_FILE, OP_CREATE_DIRECTORY,
              OP_REMOVE_DIRECTORY, OP_OPEN_FILE_WO, OP_TRUNCATE_FILE, OP_RENAME}

#: Open files at once (ArduPilot serves 5, PX4 1).
MAX_SESSIONS = 4
#: Packets one burst read sends at most before the client asks for more.
BURST_PACKETS = 64


@dataclass(frozen=True)
class FtpPacket:
    """One FTP packet (request or reply).

    Attributes
    ----------
    seq : int
        ``seq_number``, 0-65535.
    session : int
        Session id (an open file).
    opcode : int
        ``OP_*``.
    size : int
        Bytes of ``data`` that count (a read request: the bytes asked for).
    req_opcode : int
        In a reply: the request's opcode.
    burst_complete : int
        In a burst reply: 1 on the last packet of the burst.
    offset : int
        File offset (a listing: the first entry's index).
    data : bytes
        At most :data:`MAX_DATA_BYTES`.
    """

    seq: int
    session: int
    opcode: int
    size: int = 0
    req_opcode: int = 0
    burst_complete: int = 0
    offset: int = 0
    data: bytes = b""

    def pack(self) -> bytes:
        """The packet as ``FILE_TRANSFER_PROTOCOL.payload`` bytes (unpadded)."""
        return _HEADER.pack(self.seq & 0xFFFF, self.session, self.opcode, self.size,
                            self.req_opcode, self.burst_complete, 0, self.offset) + bytes(self.data)

    @classmethod
    def unpack(cls, payload: bytes) -> "FtpPacket | None":
        """The packet in ``payload`` (None when it is shorter than a header)."""
        if len(payload) < HEADER_BYTES:
            return None
        seq, session, opcode, size, req_opcode, burst, _, offset = _HEADER.unpack_from(payload)
        data = bytes(payload[HEADER_BYTES:HEADER_BYTES + min(size, MAX_DATA_BYTES)])
        return cls(seq, session, opcode, size, req_opcode, burst, offset, data)


class FtpServer:
    """Serves files read-only over MAVLink FTP (see the module docstring).

    Parameters
    ----------
    open_file : callable
        ``(path: str) -> bytes | None``: the content of ``path`` (as the client sent it,
        ``?query`` included), or None when there is no such file.
    listing : callable, optional
        ``(path: str) -> list of (name: str, size: int or None) | None``: the entries
        of a directory (size None: a subdirectory), or None when there is none.

    Attributes
    ----------
    requests : int
        Requests handled (repeats included).
    """

    def __init__(self, open_file, listing=None):
        self._open_file = open_file
        self._listing = listing or (lambda path: None)
        self._sessions: dict[int, bytes] = {}
        self._last: tuple[int, bytes] | None = None
        self._last_replies: list[bytes] = []
        self.requests = 0

    def handle(self, payload: bytes) -> list[bytes]:
        """The reply payloads for one request payload (empty for what is not a request).

        Parameters
        ----------
        payload : bytes
            ``FILE_TRANSFER_PROTOCOL.payload`` of a request (251 bytes, zero padded).

        Returns
        -------
        list of bytes
            Reply payloads, in order (a burst read gives several).
        """
        request = FtpPacket.unpack(payload)
        if request is None or request.opcode in (OP_ACK, OP_NAK):
            return []
        self.requests += 1
        key = (request.seq, bytes(payload[:HEADER_BYTES + request.size]))
        if self._last is not None and key == self._last:
            return list(self._last_replies)       # the client lost our reply: the same again
        replies = [r.pack() for r in self._execute(request)]
        self._last, self._last_replies = key, replies
        return replies

    # ------------------------------------------------------------------ operations
    def _execute(self, rq: FtpPacket) -> list[FtpPacket]:
        op = rq.opcode
        if op == OP_OPEN_FILE_RO:
            return [self._open(rq)]
        if op == OP_READ_FILE:
            return [self._read(rq)]
        if op == OP_BURST_READ_FILE:
            return self._burst(rq)
        if op == OP_TERMINATE_SESSION:
            if self._sessions.pop(rq.session, None) is None:
                return [_nak(rq, ERR_INVALID_SESSION)]
            return [_ack(rq)]
        if op == OP_RESET_SESSIONS:
            self._sessions.clear()
            return [_ack(rq)]
        if op == OP_LIST_DIRECTORY:
            return [self._list(rq)]
        if op in _WRITE_OPS:
            return [_nak(rq, ERR_FILE_PROTECTED)]
        return [_nak(rq, ERR_UNKNOWN_COMMAND)]

    def _open(self, rq: FtpPacket) -> FtpPacket:
        path = _path(rq)
        content = self._open_file(path)
        if content is None:
            return _nak(rq, ERR_FILE_NOT_FOUND)
        # The session id: the one the request names when it is free (clients that pick
        # their own, like MAVProxy's), else the lowest free one (PX4 and ArduPilot
        # assign it; QGC uses whatever the ACK says).
        session = rq.session if rq.session not in self._sessions else next(
            (s for s in range(256) if s not in self._sessions), None)
        if session is None or len(self._sessions) >= MAX_SESSIONS:
            return _nak(rq, ERR_NO_SESSIONS_AVAILABLE)
        self._sessions[session] = bytes(content)
        return FtpPacket(rq.seq + 1, session, OP_ACK, 4, rq.opcode, 0, 0,
                         struct.pack("<I", len(content)))

    def _read(self, rq: FtpPacket) -> FtpPacket:
        content = self._sessions.get(rq.session)
        if content is None:
            return _nak(rq, ERR_INVALID_SESSION)
        if rq.offset >= len(content):
            return _nak(rq, ERR_EOF)
        chunk = content[rq.offset:rq.offset + min(rq.size or MAX_DATA_BYTES, MAX_DATA_BYTES)]
        return FtpPacket(rq.seq + 1, rq.session, OP_ACK, len(chunk), rq.opcode, 0, rq.offset, chunk)

    def _burst(self, rq: FtpPacket) -> list[FtpPacket]:
        content = self._sessions.get(rq.session)
        if content is None:
            return [_nak(rq, ERR_INVALID_SESSION)]
        if rq.offset >= len(content):
            return [_nak(rq, ERR_EOF, burst_complete=1)]
        step = min(rq.size or MAX_DATA_BYTES, MAX_DATA_BYTES)
        out = []
        offset, seq = rq.offset, rq.seq + 1
        while offset < len(content) and len(out) < BURST_PACKETS:
            chunk = content[offset:offset + step]
            out.append(FtpPacket(seq, rq.session, OP_ACK, len(chunk), rq.opcode, 0, offset, chunk))
            offset += len(chunk)
            seq += 1
        # The last packet closes the burst: shorter than asked means the end of the file;
        # a full one makes the client ask on from its end (then EOF).
        last = out[-1]
        out[-1] = FtpPacket(last.seq, last.session, last.opcode, last.size, last.req_opcode, 1,
                            last.offset, last.data)
        return out

    def _list(self, rq: FtpPacket) -> FtpPacket:
        entries = self._listing(_path(rq).rstrip("/") or "/")
        if entries is None:
            return _nak(rq, ERR_FILE_NOT_FOUND)
        lines = [(f"D{name}" if size is None else f"F{name}\t{size}").encode() + b"\0"
                 for name, size in entries]
        if rq.offset >= len(lines):
            return _nak(rq, ERR_EOF)
        data = b""
        for line in lines[rq.offset:]:
            if len(data) + len(line) > MAX_DATA_BYTES:
                break
            data += line
        return FtpPacket(rq.seq + 1, rq.session, OP_ACK, len(data), rq.opcode, 0, rq.offset, data)


def _path(rq: FtpPacket) -> str:
    return rq.data[:rq.size].split(b"\0", 1)[0].decode("utf-8", errors="replace")


def _ack(rq: FtpPacket) -> FtpPacket:
    return FtpPacket(rq.seq + 1, rq.session, OP_ACK, 0, rq.opcode, 0, 0, b"")


def _nak(rq: FtpPacket, error: int, burst_complete: int = 0) -> FtpPacket:
    return FtpPacket(rq.seq + 1, rq.session, OP_NAK, 1, rq.opcode, burst_complete, rq.offset,
                     bytes([error]))
