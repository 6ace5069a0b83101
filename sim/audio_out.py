"""The simulated autopilot's microphone output (:mod:`sim.autopilot`): :class:`AudioWriter`.

A thread that renders the microphone (:class:`sim.acoustics.AcousticWorld`) for the
vehicle's state of each sample, adds the ``--mic-noise`` bursts and writes int16 PCM,
paced by the simulated clock; and its sinks: a file, a named pipe or stdout
(:func:`open_audio_sink`, :func:`silence_stdout`).
"""

from __future__ import annotations

import logging
import os
import stat
import sys
import threading

import numpy as np

from sim.clock import SimClock
from sim.vehicle import Vehicle

#: The simulated autopilot's one logger (its lines read ``sim.autopilot``, whichever
#: module of it speaks).
log = logging.getLogger("sim.autopilot")

#: Rise and fall of a ``--mic-noise`` burst (raised cosine), s.
MIC_NOISE_EDGE_S = 0.05
#: Audio write period at 22.05 kHz, samples (twice that at 44.1/48 kHz: ~23 ms, a USB
#: microphone's usual period; the per-call cost of rendering makes smaller blocks slow).
_AUDIO_BLOCK = 512


class AudioWriter(threading.Thread):
    """Renders the microphone for the vehicle's state and writes int16 PCM, paced.

    Parameters
    ----------
    vehicle : Vehicle
    clock : SimClock
    world : sim.acoustics.AcousticWorld
    sink : callable
        ``sink(bytes)``; raises BrokenPipeError when the reader is gone.
    on_broken_pipe : callable
        Called (from this thread) when the sink's reader went away.
    limit_s : float, optional
        Never render past this simulated time (the run's duration).
    mic_noise : sequence of (start_s, end_s, rms)
        White-noise bursts added at the microphone (wind on the mic): RMS in full-scale
        units, raised-cosine edges of :data:`MIC_NOISE_EDGE_S`.
    seed : int
        Seed of the bursts' noise.
    floor : bool
        Render the floor's reflection at the microphone's height (the vehicle's
        :meth:`Vehicle.floor_height_m`, sample by sample).
    """

    def __init__(self, vehicle: Vehicle, clock: SimClock, world, sink, on_broken_pipe,
                 limit_s: float | None = None, mic_noise=(), seed: int = 0, floor: bool = True):
        super().__init__(name="sim-audio", daemon=True)
        self.floor = bool(floor)
        self.limit_s = limit_s
        self.mic_noise = tuple(mic_noise)
        self._noise_rng = np.random.default_rng(seed)
        self.vehicle = vehicle
        self.clock = clock
        self.world = world
        self.fs = int(round(world.sample_rate_hz))
        self.block = _AUDIO_BLOCK * max(1, round(self.fs / 22050))
        self.sink = sink
        self.on_broken_pipe = on_broken_pipe
        self.samples_written = 0
        self._end_s: float | None = None
        self._stop_now = threading.Event()
        self._finish = threading.Event()
        self.error: BaseException | None = None
        self._lag_logged = False

    def finish(self, end_s: float) -> None:
        """Render up to simulated time ``end_s``, then stop."""
        self._end_s = end_s
        self._finish.set()

    def abort(self) -> None:
        self._stop_now.set()
        self._finish.set()

    def run(self) -> None:
        try:
            self._loop()
        except BrokenPipeError:
            log.info("the audio reader closed the pipe")
            self.on_broken_pipe()
        except Exception as exc:     # keep the process alive enough to report it
            self.error = exc
            log.exception("audio rendering failed")
            self.on_broken_pipe()

    def _loop(self) -> None:
        fs = self.fs
        while not self._stop_now.is_set():
            finishing = self._finish.is_set()
            now = self._end_s if finishing and self._end_s is not None else self.clock.now_s()
            if self.limit_s is not None:
                now = min(now, self.limit_s)     # never past --duration, whoever stops first
            target = int(now * fs)
            todo = target - self.samples_written
            block = self.block
            if todo < block and not (finishing and todo > 0):
                if finishing:
                    return
                self._finish.wait(self.clock.wall_delay_s((block - todo) / fs))
                continue
            if todo > fs and not finishing and not self._lag_logged:
                self._lag_logged = True
                log.warning("audio rendering is %.1f s behind the simulated clock: lower --speed", todo / fs)
            n = min(todo, 8 * block) if finishing else block * min(todo // block, 8)
            t = (self.samples_written + np.arange(n)) / fs
            floor_m = self.vehicle.floor_height_m(t) if self.floor else np.inf
            y = self.world.render(self.vehicle.duty(t), self.vehicle.wall_distance_m(t), n,
                                  floor_height_m=floor_m)
            if self.mic_noise:
                y = self._add_mic_noise(t, y)
            pcm = np.clip(np.round(y * 32768.0), -32768, 32767).astype("<i2")
            self.sink(pcm.tobytes())
            self.samples_written += n

    def _add_mic_noise(self, t: np.ndarray, y: np.ndarray) -> np.ndarray:
        gain = np.zeros(t.size)
        for start, end, rms in self.mic_noise:
            edge = min(MIC_NOISE_EDGE_S, 0.5 * (end - start))
            u = np.clip(np.minimum(t - start, end - t) / edge, 0.0, 1.0)
            gain += rms * 0.5 * (1.0 - np.cos(np.pi * u))
        on = gain > 0.0
        if not np.any(on):
            return y
        y = y.copy()
        # Drawn only for the samples inside bursts, in sample order: the same noise
        # whatever the block sizes.
        y[on] += gain[on] * self._noise_rng.standard_normal(int(np.count_nonzero(on)))
        return y


def open_audio_sink(path: str):
    """``sink(bytes)`` and ``close()`` for a path or ``-`` (stdout).

    A named pipe is opened by the first write (opening one blocks until its reader
    comes, which must not hold up the MAVLink side).
    """
    state = {"file": None}
    if path == "-":
        state["file"] = sys.stdout.buffer
    elif not (os.path.exists(path) and stat.S_ISFIFO(os.stat(path).st_mode)):
        state["file"] = open(path, "wb")   # noqa: SIM115 - closed by close()

    def sink(data: bytes) -> None:
        if state["file"] is None:
            state["file"] = open(path, "wb")   # noqa: SIM115 - closed by close()
        state["file"].write(data)
        state["file"].flush()

    def close() -> None:
        f = state["file"]
        try:
            if f is sys.stdout.buffer:
                f.flush()
            elif f is not None:
                f.close()
        except (BrokenPipeError, OSError):
            pass

    return sink, close


def silence_stdout() -> None:
    """After the reader of stdout died: point fd 1 at /dev/null so that the
    interpreter's final flush does not print a BrokenPipeError."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


__all__ = ["AudioWriter", "open_audio_sink", "silence_stdout", "MIC_NOISE_EDGE_S"]
