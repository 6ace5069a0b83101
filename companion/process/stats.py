"""The counters of one companion run (for the final log line, tests and the benchmark)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass
class CompanionStats:
    """Counters of a run; each piece of the companion counts its own."""

    updates: int = 0
    readings_sent: int = 0
    floor_readings_sent: int = 0
    keepalives_sent: int = 0
    silent_updates: int = 0
    heartbeats_sent: int = 0
    statustexts_sent: int = 0
    audio_frames: int = 0
    audio_losses: int = 0
    setpoints_sent: int = 0
    commands_answered: int = 0
    params_set: int = 0
    #: Seconds from a block's arrival to its reading handed to the link (the newest 10 000).
    latencies_s: deque = field(default_factory=lambda: deque(maxlen=10_000))
    #: Updates per sensor state (``SensorState.value`` -> count).
    states: dict = field(default_factory=dict)
