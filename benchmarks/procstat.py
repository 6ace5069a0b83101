"""CPU time and memory of another process, read from ``/proc`` (Linux), for the benchmarks."""

from __future__ import annotations

import os


def cpu_s(pid: int) -> float | None:
    """User + system CPU of a running process, s (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def status_mb(pid: int, key: str) -> float | None:
    """A memory line of ``/proc/PID/status`` (``"VmRSS"``, ``"VmHWM"``), MB (None once
    the process is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None
