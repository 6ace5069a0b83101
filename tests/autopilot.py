"""The fake ArduCopter the real-process tests talk to, in one place.

A peer on a real MAVLink link (real bytes, real sockets or a ``sim://`` bus): HEARTBEAT
at 1 Hz, VFR_HUD (the throttle) at 20 Hz, a COMMAND_ACK for every COMMAND_LONG, and a
record of every message it hears with its arrival time. Tests that need more (a
SYSTEM_TIME, a barometer's temperature, a throttle that moves) subclass it and
override :meth:`FakeAutopilot.heartbeat`, :meth:`FakeAutopilot.throttle_pct_now` or
:meth:`FakeAutopilot.extra_messages`.
"""

from __future__ import annotations

import math
import threading
import time
from typing import NamedTuple

from mavlink_bridge import messages as mm
from mavlink_bridge import open_link

HEARTBEAT_PERIOD_S = 1.0
VFR_PERIOD_S = 0.05


class Heard(NamedTuple):
    """One message the fake autopilot received; ``t_s`` is ``time.monotonic()`` at decoding."""

    t_s: float
    message: object
    system_id: int
    component_id: int


def copter_heartbeat(armed: bool) -> mm.Heartbeat:
    """An ArduCopter HEARTBEAT in STABILIZE."""
    base = mm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mm.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        base |= mm.MAV_MODE_FLAG_SAFETY_ARMED
    return mm.Heartbeat(mm.MAV_TYPE_QUADROTOR, mm.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 0,
                        mm.MAV_STATE_ACTIVE if armed else mm.MAV_STATE_STANDBY)


class FakeAutopilot(threading.Thread):
    """See the module docstring.

    Parameters
    ----------
    where : int or str
        A UDP port on 127.0.0.1 to send to (``udpout``), or any link URL
        (``udpin:127.0.0.1:0`` picks a port: see :attr:`port`; ``sim://NAME``).
    system_id : int
    armed : bool
    throttle_pct : int
        The VFR_HUD throttle, %.
    send_vfr : bool
        Send VFR_HUD at all (see :meth:`stop_vfr`).
    """

    def __init__(self, where, system_id: int = 1, armed: bool = True, throttle_pct: int = 50,
                 send_vfr: bool = True):
        super().__init__(name=f"fake-autopilot-{system_id}", daemon=True)
        url = where if isinstance(where, str) else f"udpout:127.0.0.1:{where}"
        self.link = open_link(url, source_system=system_id, source_component=1)
        self.system_id = system_id
        self.armed = armed
        self.throttle_pct = throttle_pct
        self.send_vfr = send_vfr
        self.last_vfr_s: float | None = None
        self.t0 = time.monotonic()
        self._heard: list[Heard] = []
        self._lock = threading.Lock()
        self._halt = threading.Event()

    @property
    def port(self) -> int:
        """The local UDP port (of a ``udpin`` link)."""
        return self.link.local_address[1]

    # ------------------------------------------------------------------ what it sends
    def heartbeat(self) -> mm.Heartbeat:
        return copter_heartbeat(self.armed)

    def throttle_pct_now(self, now_s: float) -> int:
        """The throttle of the VFR_HUD sent at ``now_s`` (monotonic), %."""
        return self.throttle_pct

    def extra_messages(self, now_s: float) -> list:
        """Further messages to send at ``now_s`` (called every loop, about 200 Hz)."""
        return []

    def run(self) -> None:
        next_hb = next_vfr = time.monotonic()
        while not self._halt.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.link.send(self.heartbeat())
                next_hb += HEARTBEAT_PERIOD_S
            if not self.send_vfr:
                next_vfr = now
            elif now >= next_vfr:
                self.link.send(mm.VfrHud(0.0, 0.0, 0, self.throttle_pct_now(now), 0.0, 0.0))
                self.last_vfr_s = time.monotonic()
                next_vfr += VFR_PERIOD_S
            for message in self.extra_messages(now):
                self.link.send(message)
            r = self.link.recv(timeout_s=0.005)
            while r is not None:
                with self._lock:
                    self._heard.append(Heard(r.time_s, r.message, r.system_id, r.component_id))
                if isinstance(r.message, mm.CommandLong):
                    self.link.send(mm.CommandAck(r.message.command, mm.MAV_RESULT_ACCEPTED,
                                                 r.system_id, r.component_id))
                r = self.link.recv(timeout_s=0)

    def stop_vfr(self) -> float:
        """Stop VFR_HUD; returns when the last one was sent."""
        self.send_vfr = False
        time.sleep(0.06)               # let the loop see it
        return self.last_vfr_s

    # ------------------------------------------------------------------ what it heard
    def received(self, kind=None, since_s: float = -math.inf, until_s: float = math.inf) -> list[Heard]:
        """What it heard in ``[since_s, until_s)`` (monotonic), of type ``kind`` (any: None)."""
        with self._lock:
            rows = list(self._heard)
        return [h for h in rows if since_s <= h.t_s < until_s
                and (kind is None or isinstance(h.message, kind))]

    messages = received

    def wait_for(self, predicate, timeout_s: float, since_s: float = -math.inf, kind=None):
        """The first message heard after ``since_s`` that ``predicate`` accepts (a
        :class:`Heard`), waiting up to ``timeout_s``; None if none came."""
        deadline = time.monotonic() + timeout_s
        while True:
            for h in self.received(kind, since_s):
                if predicate(h.message):
                    return h
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def status_texts(self, since_s: float = -math.inf) -> list[tuple[float, str]]:
        return [(h.t_s, h.message.text) for h in self.received(mm.StatusText, since_s)]

    def close(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join(5.0)
        self.link.close()
