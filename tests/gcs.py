"""A ground station built on pymavlink's ``mavutil``: the companion's other peer in tests.

The companion's MAVLink goes through :mod:`mavlink_bridge` (its own transports and
framer). This ground station shares none of that code: it is pymavlink's
``mavutil.mavlink_connection`` with pymavlink's own framing and signing
(``setup_signing``), as QGroundControl or MAVProxy are independent implementations. The
tests use it to command the companion and to read and write its parameters; from a
shell it does the same against a running ``companion run``::

    python tests/gcs.py --link udpout:127.0.0.1:14550 user1 1 0.4
    python tests/gcs.py --link udpout:127.0.0.1:14550 --system-id 254 params
    python tests/gcs.py --link udpout:127.0.0.1:14550 --signing-passphrase "pass" set ACW_HOLD_KP 0.9

It prints one JSON object per answer and exits with status 0, or 1 when nothing was
answered in ``--timeout-s``.

The station sends a ``HEARTBEAT`` (MAV_TYPE_GCS) every second from the moment it is
opened, as a ground station does: a ``udpin`` peer (the companion, MAVProxy) learns
where to answer from it. One thread receives; every use of the pymavlink objects holds
one lock (pymavlink is not thread-safe: sequence numbers and signing timestamps).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import select
import sys
import threading
import time
from dataclasses import dataclass

# MAVLink 2 from the first frame (signing needs it). mavutil reads this at import and
# in set_dialect; the tests' other processes inherit it harmlessly.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink

#: The companion's component id (MAV_COMP_ID_ONBOARD_COMPUTER).
COMPANION_COMPONENT = 191
#: The wall-hold command (MAV_CMD_USER_1).
MAV_CMD_USER_1 = 31010
#: QGroundControl's and MAVProxy's system id.
DEFAULT_SYSTEM_ID = 255
#: MAV_COMP_ID_MISSIONPLANNER, the usual ground-station component.
DEFAULT_COMPONENT_ID = 190
#: Statustexts belonging to an ACK arrive right after it (same loop step): wait this long, s.
TEXT_AFTER_ACK_S = 0.25


@dataclass(frozen=True)
class Heard:
    """One message received: pymavlink's message object and where it came from."""

    t_s: float
    message: object
    system_id: int
    component_id: int
    signed: bool

    @property
    def type(self) -> str:
        return self.message.get_type()


@dataclass(frozen=True)
class Ack:
    """A ``COMMAND_ACK`` and the ``STATUSTEXT`` lines the sender gave with it."""

    command: int
    result: int
    texts: tuple[str, ...]
    system_id: int
    component_id: int

    @property
    def result_name(self) -> str:
        return mavlink.enums["MAV_RESULT"][self.result].name


@dataclass(frozen=True)
class Param:
    """One ``PARAM_VALUE``."""

    param_id: str
    value: float
    param_type: int
    count: int
    index: int


def key_from_passphrase(passphrase: str) -> bytes:
    """The signing key of a passphrase, as MAVProxy's ``signing setup`` makes it."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


class GroundStation:
    """A pymavlink ground station on one connection. See the module docstring.

    Parameters
    ----------
    url : str
        A ``mavutil.mavlink_connection`` string: ``udpout:HOST:PORT`` to a ``udpin``
        peer, ``udpin:HOST:PORT`` to be sent to.
    system_id, component_id : int
        This station's ids (255/190 by default).
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: outgoing frames are signed and only frames
        with a good signature are accepted (pymavlink rejects the others, unsigned
        ones included).
    signing_link_id : int
        The link id in the signatures this station sends.
    heartbeats : bool
        Send a ``HEARTBEAT`` every second (False: a silent peer, such as a router's
        UDP server port, that only answers once it has been written to).
    """

    def __init__(self, url: str, *, system_id: int = DEFAULT_SYSTEM_ID,
                 component_id: int = DEFAULT_COMPONENT_ID, signing_key: bytes | None = None,
                 signing_link_id: int = 1, heartbeats: bool = True):
        self.system_id = system_id
        self.heartbeats = heartbeats
        self.component_id = component_id
        self._conn = mavutil.mavlink_connection(url, source_system=system_id,
                                                source_component=component_id,
                                                autoreconnect=True)
        if signing_key is not None:
            self._conn.setup_signing(signing_key, sign_outgoing=True,
                                     allow_unsigned_callback=None, link_id=signing_link_id)
        self._lock = threading.Lock()
        self._heard: list[Heard] = []
        self.bad_frames = 0
        self._halt = threading.Event()
        self._next_heartbeat_s = 0.0
        self._thread = threading.Thread(target=self._run, name=f"gcs-{system_id}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ I/O
    def _run(self) -> None:
        fd = self._conn.port.fileno()
        while not self._halt.is_set():
            now = time.monotonic()
            if self.heartbeats and now >= self._next_heartbeat_s:
                self._next_heartbeat_s = now + 1.0
                self.send(lambda mav: mav.heartbeat_send(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                    mavlink.MAV_STATE_ACTIVE))
            try:
                select.select([fd], [], [], 0.02)
            except (OSError, ValueError):
                return                       # closed
            while True:
                with self._lock:
                    try:
                        m = self._conn.recv_match(blocking=False)
                    except Exception:        # noqa: BLE001 - a frame pymavlink cannot take
                        self.bad_frames += 1
                        continue
                    if m is None:
                        break
                    if m.get_type() == "BAD_DATA":
                        self.bad_frames += 1
                        continue
                    self._heard.append(Heard(time.monotonic(), m, m.get_srcSystem(),
                                             m.get_srcComponent(), bool(m.get_signed())))

    def send(self, build) -> bytes:
        """Send ``build(mav)``'s message (``mav`` is pymavlink's ``MAVLink`` object:
        pass ``lambda mav: mav.xxx_send(...)`` or return an encoded message); returns
        the frame's bytes as sent (signature included)."""
        with self._lock:
            msg = build(self._conn.mav)
            if msg is None:                  # an ``xxx_send`` call sent it already
                return b""
            self._conn.mav.send(msg)
            return bytes(msg.get_msgbuf())

    def send_bytes(self, frame: bytes) -> None:
        """Write raw bytes (a captured frame) to the connection."""
        with self._lock:
            self._conn.write(frame)

    def heard(self, kind: str | None = None, since_s: float = -math.inf,
              component_id: int | None = None) -> list[Heard]:
        """Messages received since ``since_s`` (monotonic s), of type ``kind``
        (``"PARAM_VALUE"``) and from ``component_id``."""
        with self._lock:
            rows = list(self._heard)
        return [h for h in rows if h.t_s >= since_s and (kind is None or h.type == kind)
                and (component_id is None or h.component_id == component_id)]

    @property
    def signing_counts(self) -> dict[str, int]:
        """pymavlink's signing counters: good / bad signatures, unsigned rejected."""
        s = self._conn.mav.signing
        return {"good": s.goodsig_count, "bad": s.badsig_count, "rejected": s.reject_count}

    def close(self) -> None:
        self._halt.set()
        self._thread.join(2.0)
        self._conn.close()

    def __enter__(self) -> "GroundStation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ waiting
    def _wait(self, predicate, timeout_s: float, poll_s: float = 0.01):
        deadline = time.monotonic() + timeout_s
        while True:
            value = predicate()
            if value:
                return value
            if time.monotonic() >= deadline:
                return None
            time.sleep(poll_s)

    def wait_for_companion(self, timeout_s: float = 20.0) -> int | None:
        """The system id of the companion's first ``HEARTBEAT`` (component 191), or None."""
        hb = self._wait(lambda: self.heard("HEARTBEAT", component_id=COMPANION_COMPONENT),
                        timeout_s)
        return hb[0].system_id if hb else None

    def _target_system(self, target_system: int | None) -> int:
        if target_system is not None:
            return target_system
        sysid = self.wait_for_companion()
        if sysid is None:
            raise TimeoutError("no HEARTBEAT from the companion (component 191)")
        return sysid

    # ------------------------------------------------------------------ commands
    def command(self, command: int, params, *, target_system: int | None = None,
                target_component: int = COMPANION_COMPONENT,
                answer_from: int = COMPANION_COMPONENT, timeout_s: float = 5.0) -> Ack | None:
        """``COMMAND_LONG`` and its ``COMMAND_ACK`` from component ``answer_from`` for
        this station, with the ``STATUSTEXT`` s that came with it; None: no answer."""
        ack, _ = self.command_frame(command, params, target_system=target_system,
                                    target_component=target_component, answer_from=answer_from,
                                    timeout_s=timeout_s)
        return ack

    def command_frame(self, command: int, params, *, target_system: int | None = None,
                      target_component: int = COMPANION_COMPONENT,
                      answer_from: int = COMPANION_COMPONENT,
                      timeout_s: float = 5.0) -> tuple[Ack | None, bytes]:
        """As :meth:`command`, and the frame sent (for replaying it)."""
        target_system = self._target_system(target_system)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        t0 = time.monotonic()
        frame = self.send(lambda mav: mav.command_long_encode(
            target_system, target_component, command, 0, *p))
        return self.wait_ack(command, t0, answer_from=answer_from, timeout_s=timeout_s), frame

    def command_int(self, command: int, params, *, target_system: int | None = None,
                    target_component: int = COMPANION_COMPONENT, frame: int = 0,
                    timeout_s: float = 5.0) -> Ack | None:
        """As :meth:`command`, as a ``COMMAND_INT`` (params 1-4, then x, y as int32, z)."""
        target_system = self._target_system(target_system)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        t0 = time.monotonic()
        self.send(lambda mav: mav.command_int_encode(
            target_system, target_component, frame, command, 0, 0, *p[:4], int(p[4]), int(p[5]),
            p[6]))
        return self.wait_ack(command, t0, timeout_s=timeout_s)

    def wait_ack(self, command: int, since_s: float, *, answer_from: int = COMPANION_COMPONENT,
                 timeout_s: float = 5.0) -> Ack | None:
        """The first ``COMMAND_ACK`` for ``command`` to this station since ``since_s``."""
        def acks():
            return [h for h in self.heard("COMMAND_ACK", since_s, answer_from)
                    if h.message.command == command and h.message.target_system == self.system_id
                    and h.message.target_component == self.component_id]
        found = self._wait(acks, timeout_s)
        if not found:
            return None
        first = found[0]
        time.sleep(TEXT_AFTER_ACK_S)
        texts = tuple(h.message.text for h in self.heard("STATUSTEXT", since_s, answer_from)
                      if h.t_s <= first.t_s + TEXT_AFTER_ACK_S)
        return Ack(command, first.message.result, texts, first.system_id, first.component_id)

    def user1(self, enable: float, distance_m: float = 0.0, *, target_component: int =
              COMPANION_COMPONENT, target_system: int | None = None,
              timeout_s: float = 5.0) -> Ack | None:
        """Wall-hold on (``enable`` 1, set distance ``distance_m``; 0 keeps the current
        one) or off (0), to ``target_component`` (191, or 0 for every component)."""
        return self.command(MAV_CMD_USER_1, (enable, distance_m), target_system=target_system,
                            target_component=target_component, timeout_s=timeout_s)

    # ------------------------------------------------------------------ parameters
    def params_from(self, since_s: float, component_id: int = COMPANION_COMPONENT) -> list[Param]:
        return [Param(h.message.param_id, h.message.param_value, h.message.param_type,
                      h.message.param_count, h.message.param_index)
                for h in self.heard("PARAM_VALUE", since_s, component_id)]

    def request_param_list(self, *, target_system: int | None = None,
                           target_component: int = COMPANION_COMPONENT,
                           timeout_s: float = 5.0, quiet_s: float = 0.3) -> list[Param]:
        """``PARAM_REQUEST_LIST`` and the ``PARAM_VALUE`` s of component 191 that
        follow, in arrival order: until ``param_count`` distinct indexes have come and
        nothing more for ``quiet_s`` (so that duplicates are seen too), or ``timeout_s``."""
        target_system = self._target_system(target_system)
        t0 = time.monotonic()
        self.send(lambda mav: mav.param_request_list_encode(target_system, target_component))
        deadline = t0 + timeout_s

        def complete():
            got = self.params_from(t0)
            return got and len({p.index for p in got}) >= got[0].count
        self._wait(complete, timeout_s)
        while time.monotonic() < deadline:
            n = len(self.params_from(t0))
            time.sleep(quiet_s)
            if len(self.params_from(t0)) == n:
                break
        return self.params_from(t0)

    def request_param(self, name: str, *, target_system: int | None = None,
                      target_component: int = COMPANION_COMPONENT,
                      timeout_s: float = 3.0) -> Param | None:
        """``PARAM_REQUEST_READ`` by name and its ``PARAM_VALUE``, or None."""
        target_system = self._target_system(target_system)
        t0 = time.monotonic()
        self.send(lambda mav: mav.param_request_read_encode(
            target_system, target_component, name.encode("ascii"), -1))
        return self._wait_param(name, t0, timeout_s)

    def param_set(self, name: str, value: float, *, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32,
                  target_system: int | None = None, target_component: int = COMPANION_COMPONENT,
                  timeout_s: float = 3.0) -> Param | None:
        """``PARAM_SET`` and the ``PARAM_VALUE`` echo (the value now in use: the old
        one when the set was refused), or None."""
        target_system = self._target_system(target_system)
        t0 = time.monotonic()
        self.send(lambda mav: mav.param_set_encode(target_system, target_component,
                                                   name.encode("ascii"), float(value), param_type))
        return self._wait_param(name, t0, timeout_s)

    def _wait_param(self, name: str, since_s: float, timeout_s: float) -> Param | None:
        found = self._wait(lambda: [p for p in self.params_from(since_s) if p.param_id == name],
                           timeout_s)
        return found[0] if found else None


# --------------------------------------------------------------------- command line


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python tests/gcs.py", description=__doc__.split("\n")[0])
    p.add_argument("--link", required=True, metavar="URL",
                   help="mavutil connection string, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--system-id", type=int, default=DEFAULT_SYSTEM_ID)
    p.add_argument("--component-id", type=int, default=DEFAULT_COMPONENT_ID)
    p.add_argument("--signing-passphrase", default=None, metavar="TEXT",
                   help="sign with SHA-256(TEXT), as MAVProxy's `signing setup TEXT`")
    p.add_argument("--target-system", type=int, default=None,
                   help="default: the system id of the companion's heartbeat")
    p.add_argument("--target-component", type=int, default=COMPANION_COMPONENT,
                   help="191 (default) or 0 = every component")
    p.add_argument("--timeout-s", type=float, default=5.0)
    sub = p.add_subparsers(dest="what", required=True)
    u = sub.add_parser("user1", help="MAV_CMD_USER_1: wall-hold on (1) / off (0)")
    u.add_argument("enable", type=float)
    u.add_argument("distance_m", type=float, nargs="?", default=0.0)
    sub.add_parser("params", help="PARAM_REQUEST_LIST: print every PARAM_VALUE")
    g = sub.add_parser("get", help="PARAM_REQUEST_READ")
    g.add_argument("name")
    s = sub.add_parser("set", help="PARAM_SET: print the echo")
    s.add_argument("name")
    s.add_argument("value", type=float)
    s.add_argument("--int", action="store_true", help="send as MAV_PARAM_TYPE_INT32")
    return p


def _param_json(p: Param) -> str:
    return json.dumps({"param_id": p.param_id, "value": p.value, "param_type": p.param_type,
                       "count": p.count, "index": p.index})


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    key = key_from_passphrase(args.signing_passphrase) if args.signing_passphrase else None
    with GroundStation(args.link, system_id=args.system_id, component_id=args.component_id,
                       signing_key=key) as gcs:
        target_system = args.target_system
        if target_system is None:
            target_system = gcs.wait_for_companion(args.timeout_s)
            if target_system is None:
                print(f"gcs: no HEARTBEAT from the companion (component {COMPANION_COMPONENT}) "
                      f"in {args.timeout_s:g} s", file=sys.stderr)
                return 1
        target = dict(target_system=target_system, target_component=args.target_component)
        if args.what == "user1":
            ack = gcs.user1(args.enable, args.distance_m, timeout_s=args.timeout_s, **target)
            if ack is None:
                return 1
            print(json.dumps({"result": ack.result, "result_name": ack.result_name,
                              "texts": list(ack.texts)}))
            return 0
        if args.what == "params":
            params = gcs.request_param_list(timeout_s=args.timeout_s, **target)
            for p in params:
                print(_param_json(p))
            return 0 if params else 1
        if args.what == "get":
            p = gcs.request_param(args.name, timeout_s=args.timeout_s, **target)
        else:
            ptype = mavlink.MAV_PARAM_TYPE_INT32 if args.int else mavlink.MAV_PARAM_TYPE_REAL32
            p = gcs.param_set(args.name, args.value, param_type=ptype, timeout_s=args.timeout_s,
                              **target)
        if p is None:
            return 1
        print(_param_json(p))
        return 0


if __name__ == "__main__":
    sys.exit(main())
