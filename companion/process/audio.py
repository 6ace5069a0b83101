"""Audio sources: what the companion loop reads its microphone samples from.

The protocol
------------
Any object with these members is an audio source; the loop codes against nothing
else, so other capture drivers (an I2S MEMS microphone, one channel of a multichannel
card, a simulator) plug in without touching the loop::

    class AudioSource(Protocol):
        sample_rate_hz: float
        def read(self, n_frames: int, timeout_s: float | None = None) -> np.ndarray: ...
        def close(self) -> None: ...
        @property
        def status(self) -> AudioStatus: ...
        def __enter__(self): ...          # returns the source
        def __exit__(self, *exc): ...     # closes it

``read(n_frames, timeout_s)``
    Returns a float32 array of shape ``(m,)``, full scale 1, ``m <= n_frames``. It
    blocks until ``n_frames`` frames are there or ``timeout_s`` seconds have passed
    (``None``: no limit, ``0``: what is there now); on a timeout it returns the fewer
    frames it has, possibly none. Frames are never returned twice and follow each
    other without gaps, except where ``status.overflows`` grew or the source was
    reopened.
    Raises :class:`~companion.errors.EndOfAudio` once a finite source (WAV file,
    pipe) has delivered its last frame (the last frames come back first, in a short
    read), and :class:`~companion.errors.AudioLostError` when a live source is gone
    (device unplugged or stopped, no audio for too long, pipe error).
``close()``
    Releases the device; idempotent. Reading a closed source raises ``AudioError``.
``status``
    An :class:`AudioStatus` snapshot: counters since the source was opened.
``reopen()`` (optional)
    Live sources that can come back (:class:`companion.process.mic.MicrophoneSource`) have
    it: after an ``AudioLostError`` the loop calls it now and then until it stops
    raising :class:`~companion.errors.AudioUnavailableError`. For a source without
    it, ``open_audio`` again does the same.

:class:`BaseAudioSource` implements the bookkeeping (argument checks, the closed
state, ``frames_read``, the context manager) once; a new driver subclasses it and
writes only ``_read`` and, if it holds resources, ``_close``. Subclassing is a
convenience, not a requirement.

The sources here
----------------
``open_audio(spec, ...)`` turns the ``--audio`` option into a source:

* ``mic`` or ``mic:DEVICE`` -- :class:`companion.process.mic.MicrophoneSource`, a PortAudio
  input stream through ``sounddevice`` (imported only when a microphone is asked for,
  so that a machine without PortAudio can still replay files).
* ``wav:PATH`` -- :class:`WavFileSource`, the file at its own sample rate, paced at
  real time by the injected clock (bench replays), or as fast as read.
* ``stdin`` -- :class:`StdinSource`, raw signed 16-bit little-endian mono PCM (what
  ``arecord -t raw -f S16_LE -c 1 -r 44100`` writes) at ``sample_rate_hz``.
* ``null`` -- :class:`NullSource`, digital silence at ``sample_rate_hz`` (for trying a
  link without audio; the estimator reports no distance on silence).

:class:`ArraySource` serves samples already in memory (simulations, tests).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import operator
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from companion.errors import (AudioError, AudioLostError, AudioUnavailableError,  # noqa: F401
                              EndOfAudio, UserError)

log = logging.getLogger(__name__)

__all__ = [
    "AudioSource", "AudioStatus", "BaseAudioSource", "ArraySource", "WavFileSource",
    "NullSource", "StdinSource", "open_audio", "AudioError", "AudioLostError",
    "AudioUnavailableError", "EndOfAudio",
]

#: The forms ``open_audio`` accepts, for its error message and the CLI's help.
AUDIO_SPEC_FORMS = "mic, mic:DEVICE (name substring or index), wav:PATH, stdin or null"

#: Full scale of signed 16-bit PCM: int16 / 32768 is exact in float32.
_S16_FULL_SCALE = 32768.0


@dataclass(frozen=True)
class AudioStatus:
    """Health of an audio source, a snapshot.

    Attributes
    ----------
    overflows : int
        Audio lost before the consumer got it: blocks dropped because the source's
        queue was full, plus overflow flags raised by the device driver.
    underruns : int
        Underflow flags raised by the device driver (input streams rarely have any).
    frames_read : int
        Frames returned by ``read`` so far.
    healthy : bool
        False once the source is lost, at its end, or closed.
    detail : str
        One human-readable line: what the source is and what went wrong, if anything.
    """

    overflows: int = 0
    underruns: int = 0
    frames_read: int = 0
    healthy: bool = True
    detail: str = ""


@runtime_checkable
class AudioSource(Protocol):
    """The audio-source protocol (see the module docstring for the contract)."""

    sample_rate_hz: float

    def read(self, n_frames: int, timeout_s: float | None = None) -> np.ndarray: ...

    def close(self) -> None: ...

    @property
    def status(self) -> AudioStatus: ...

    def __enter__(self): ...

    def __exit__(self, *exc) -> None: ...


class BaseAudioSource:
    """Shared bookkeeping for audio sources; subclasses implement :meth:`_read`.

    Subclasses set ``sample_rate_hz`` and ``name`` and may override :meth:`_close`,
    :meth:`_status_fields` (overflows, underruns, healthy, detail).
    """

    sample_rate_hz: float
    name: str = "audio"

    _closed = False
    _frames_read = 0

    def read(self, n_frames: int, timeout_s: float | None = None) -> np.ndarray:
        """Read up to ``n_frames`` frames; see the module docstring.

        Parameters
        ----------
        n_frames : int
            Frames wanted, >= 0.
        timeout_s : float, optional
            Longest wait, s; None waits for all frames.

        Returns
        -------
        ndarray, shape (m,), float32, m <= n_frames
            Full scale 1.
        """
        if self._closed:
            raise AudioError(f"{self.name}: read from a closed audio source")
        n_frames = int(n_frames)
        if n_frames < 0:
            raise ValueError(f"n_frames must be >= 0, got {n_frames}")
        if timeout_s is not None:
            timeout_s = max(0.0, float(timeout_s))
        if n_frames == 0:
            return np.zeros(0, np.float32)
        x = self._read(n_frames, timeout_s)
        x = np.ascontiguousarray(x, dtype=np.float32).reshape(-1)
        self._frames_read += x.size
        return x

    def _read(self, n_frames: int, timeout_s: float | None) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        """Release the source; idempotent."""
        if not self._closed:
            self._closed = True
            self._close()

    def _close(self) -> None:
        pass

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def status(self) -> AudioStatus:
        overflows, underruns, healthy, detail = self._status_fields()
        if self._closed:
            healthy, detail = False, f"{detail}; closed" if detail else "closed"
        return AudioStatus(overflows=overflows, underruns=underruns,
                           frames_read=self._frames_read, healthy=healthy, detail=detail)

    def _status_fields(self) -> tuple[int, int, bool, str]:
        return 0, 0, True, self.name

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name} at {self.sample_rate_hz:g} Hz>"


class _Pacer:
    """Makes frame ``i`` of a stream available at ``t0 + i / rate`` on an injected
    clock, as a live device would deliver it. Time zero is the first read, so that
    a slow start-up (connecting to the autopilot) does not arrive as one burst."""

    def __init__(self, rate_hz: float, clock: Callable[[], float],
                 sleep: Callable[[float], None]):
        self.rate_hz = float(rate_hz)
        self.clock = clock
        self.sleep = sleep
        self._t0: float | None = None

    def frames_due(self, pos: int, want: int, timeout_s: float | None) -> int:
        """Wait until frames ``[pos, pos + want)`` are due or ``timeout_s`` has
        passed; return how many of them are due (0..want)."""
        now = self.clock()
        if self._t0 is None:
            self._t0 = now - pos / self.rate_hz
        wait_s = self._t0 + (pos + want) / self.rate_hz - now
        if wait_s <= 0:
            return want
        if timeout_s is None or wait_s <= timeout_s:
            self.sleep(wait_s)
            return want
        if timeout_s > 0:
            self.sleep(timeout_s)
            now = self.clock()
        # 1e-6 frame of slack: float rounding must not hold back a frame that is due.
        due = math.floor((now - self._t0) * self.rate_hz + 1e-6) - pos
        return max(0, min(want, due))


class ArraySource(BaseAudioSource):
    """Samples already in memory, optionally paced at real time.

    Parameters
    ----------
    samples : array_like, shape (n,)
        Full scale 1; converted to float32.
    sample_rate_hz : float
    realtime : bool
        Deliver frame ``i`` no earlier than ``i / sample_rate_hz`` after the first
        read, on ``clock``, waiting with ``sleep``. False: as fast as read.
    clock, sleep : callable
        Injected time (s) and wait; tests pass a fake pair.
    name : str
        For messages and ``status.detail``.
    buffer_frames : int, optional
        With ``realtime``, behave like a device with a buffer of this many frames:
        frames that became due and were not read before ``buffer_frames`` newer ones
        arrived are lost, in whole blocks of ``block_frames`` (the oldest first), each
        counted in ``status.overflows``. None (default): nothing is ever lost, a late
        consumer gets the backlog.
    block_frames : int
        The driver's block size for ``buffer_frames``.
    """

    def __init__(self, samples, sample_rate_hz: float, *, realtime: bool = False,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, name: str = "array",
                 buffer_frames: int | None = None, block_frames: int = 1024):
        x = np.asarray(samples, dtype=np.float32)
        if x.ndim != 1:
            raise ValueError(f"samples must be 1-D (mono), got shape {x.shape}")
        if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
            raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz}")
        if buffer_frames is not None and not (realtime and buffer_frames >= block_frames >= 1):
            raise ValueError("buffer_frames needs realtime and buffer_frames >= block_frames >= 1")
        self._x = x
        self.sample_rate_hz = float(sample_rate_hz)
        self.name = name
        self._pos = 0
        self._pacer = _Pacer(sample_rate_hz, clock, sleep) if realtime else None
        self._buffer_frames = buffer_frames
        self._block_frames = int(block_frames)
        self._overflows = 0
        self._details: dict[bool, str] = {}

    @property
    def n_frames(self) -> int:
        """Frames in the source."""
        return self._x.size

    def _read(self, n_frames, timeout_s):
        remaining = self._x.size - self._pos
        if remaining <= 0:
            raise EndOfAudio(f"{self.name}: end of audio after {self._x.size} frames")
        if self._buffer_frames is not None:
            self._drop_overrun()
            remaining = self._x.size - self._pos
            if remaining <= 0:
                raise EndOfAudio(f"{self.name}: end of audio after {self._x.size} frames")
        want = min(n_frames, remaining)
        if self._pacer is not None:
            want = self._pacer.frames_due(self._pos, want, timeout_s)
        out = self._x[self._pos:self._pos + want]
        self._pos += want
        return out

    def _drop_overrun(self) -> None:
        """Lose what a device's full buffer would have overwritten by now."""
        pacer = self._pacer
        if pacer._t0 is None:
            return          # time starts at the first read
        due = math.floor((pacer.clock() - pacer._t0) * pacer.rate_hz + 1e-6)
        excess = min(due, self._x.size) - self._pos - self._buffer_frames
        if excess > 0:
            blocks = -(-excess // self._block_frames)
            self._pos = min(self._pos + blocks * self._block_frames, self._x.size)
            self._overflows += blocks
            log.debug("%s: consumer late, %d block(s) dropped", self.name, blocks)

    def _status_fields(self):
        # The loop asks for the status after every read: the text is made once.
        at_end = self._pos >= self._x.size
        detail = self._details.get(at_end)
        if detail is None:
            detail = f"{self.name}, {self.sample_rate_hz:g} Hz" + (", at its end" if at_end else "")
            self._details[at_end] = detail
        return self._overflows, 0, not at_end, detail


class WavFileSource(ArraySource):
    """A WAV file at its own sample rate (read whole through
    :func:`companion.process.wavio.read_wav`: 8-32-bit integer or float, one ``channel``).

    Paced at real time by default, as a bench replay of a recording; see
    :class:`ArraySource` for ``realtime``, ``clock`` and ``sleep``. Raises
    :class:`~companion.errors.InputFileError` (one line, a ``UserError``) for a
    missing or unreadable file.
    """

    def __init__(self, path, *, channel: int | None = None, realtime: bool = True,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        from companion.process.wavio import read_wav

        x, rate_hz = read_wav(path, channel=channel)
        super().__init__(x, rate_hz, realtime=realtime, clock=clock, sleep=sleep,
                         name=f"wav:{path}")
        self.path = Path(path)


class NullSource(BaseAudioSource):
    """Digital silence for ever, paced like :class:`ArraySource` (``realtime``)."""

    def __init__(self, sample_rate_hz: float = 44100, *, realtime: bool = True,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
            raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz}")
        self.sample_rate_hz = float(sample_rate_hz)
        self.name = "null"
        self._pos = 0
        self._pacer = _Pacer(sample_rate_hz, clock, sleep) if realtime else None

    def _read(self, n_frames, timeout_s):
        want = n_frames
        if self._pacer is not None:
            want = self._pacer.frames_due(self._pos, want, timeout_s)
        self._pos += want
        return np.zeros(want, np.float32)

    def _status_fields(self):
        return 0, 0, True, f"null (silence), {self.sample_rate_hz:g} Hz"


class _BlockBuffer:
    """Frames taken from a queue of blocks but not yet returned by ``read``."""

    def __init__(self):
        self._blocks: list[np.ndarray] = []
        self.frames = 0

    def append(self, block: np.ndarray) -> None:
        if block.size:
            self._blocks.append(block)
            self.frames += block.size

    def take(self, n: int) -> np.ndarray:
        """Up to ``n`` frames, oldest first."""
        if not self._blocks or n <= 0:
            return np.zeros(0, np.float32)
        x = self._blocks[0] if len(self._blocks) == 1 else np.concatenate(self._blocks)
        out, rest = x[:n], x[n:]
        self._blocks = [rest] if rest.size else []
        self.frames = rest.size
        return out

    def clear(self) -> None:
        self._blocks, self.frames = [], 0


#: Sentinels a reader thread puts on its queue.
_EOF = object()


class StdinSource(BaseAudioSource):
    """Raw signed 16-bit little-endian mono PCM from a pipe (by default
    ``sys.stdin.buffer``), as written by ``arecord -t raw -f S16_LE -c 1 -r RATE``.

    A background thread reads what the pipe has (up to ``block_frames`` frames at a
    time, so latency stays one block) and puts float32 blocks on a bounded queue.
    When the queue is full the thread waits: the pipe then fills and its writer
    blocks, so nothing is dropped here (a live capture tool reports its own overruns).
    A sample split across two pipe reads is joined; an odd byte left at the end of
    the stream is dropped with a warning. At the end of the stream the last frames
    come back (possibly in a short read), then :class:`EndOfAudio`; a read error on
    the pipe is an :class:`AudioLostError`.

    Parameters
    ----------
    sample_rate_hz : float
        The rate the writer produces; the pipe cannot tell.
    stream : binary file object, optional
        Defaults to ``sys.stdin.buffer``. Not closed by :meth:`close` (the process
        owns its stdin).
    block_frames : int
        Largest block the reader thread takes at a time.
    queue_blocks : int, optional
        Queue bound, blocks; default about 2 s of audio.
    """

    _POLL_S = 0.1

    def __init__(self, sample_rate_hz: float = 44100, *, stream=None,
                 block_frames: int = 1024, queue_blocks: int | None = None):
        if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
            raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz}")
        if block_frames < 1:
            raise ValueError(f"block_frames must be >= 1, got {block_frames}")
        if stream is None:
            stream = sys.stdin.buffer if sys.stdin is not None else None
            if stream is None:
                raise AudioUnavailableError("audio unavailable: this process has no stdin")
        try:
            interactive = stream.isatty()
        except (AttributeError, ValueError, OSError):
            interactive = False
        if interactive:
            raise AudioUnavailableError(
                "audio unavailable: stdin is a terminal; pipe raw S16_LE mono PCM into it, "
                f"e.g. arecord -t raw -f S16_LE -c 1 -r {sample_rate_hz:g} | companion run "
                "--audio stdin ...")
        self.sample_rate_hz = float(sample_rate_hz)
        self.name = "stdin"
        self._stream = stream
        self._chunk_bytes = 2 * int(block_frames)
        if queue_blocks is None:
            queue_blocks = max(4, math.ceil(2.0 * sample_rate_hz / block_frames))
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(queue_blocks)))
        self._buf = _BlockBuffer()
        self._stop = threading.Event()
        self._eof = False
        self._lost: str | None = None
        self._dropped_odd_byte = False
        self._thread = threading.Thread(target=self._reader, name="audio-stdin", daemon=True)
        self._thread.start()

    # --- reader thread -------------------------------------------------------------
    def _reader(self) -> None:
        read = getattr(self._stream, "read1", None) or self._stream.read
        try:
            fd = self._stream.fileno() if self._stream is getattr(sys.stdin, "buffer", None) else None
        except (AttributeError, ValueError, OSError):
            fd = None
        if fd is not None:
            # The process's own stdin: read the file descriptor itself. A thread blocked
            # in BufferedReader.read holds the buffer's lock, and the interpreter aborts
            # at exit when a daemon thread still holds it ("could not acquire lock for
            # <stdin> at interpreter shutdown"); os.read holds no Python lock.
            read = functools.partial(os.read, fd)
        carry = b""
        try:
            while not self._stop.is_set():
                data = read(self._chunk_bytes)
                if not data:
                    break
                if carry:
                    data = carry + data
                usable = len(data) & ~1
                carry = data[usable:]
                if usable:
                    block = np.frombuffer(data[:usable], dtype="<i2").astype(np.float32)
                    block *= 1.0 / _S16_FULL_SCALE
                    if not self._put(block):
                        return
            if carry:
                self._dropped_odd_byte = True
                log.warning("stdin: the stream ended with half a sample (an odd byte "
                            "count); the last byte was dropped")
            self._put(_EOF)
        except (OSError, ValueError) as exc:   # ValueError: read from a closed file
            self._put(AudioLostError(f"stdin: cannot read the audio pipe "
                                     f"({' '.join(str(exc).split()) or type(exc).__name__})"))

    def _put(self, item) -> bool:
        """Wait for room on the queue (back-pressure on the pipe) unless closing."""
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=self._POLL_S)
                return True
            except queue.Full:
                continue
        return False

    # --- consumer side ---------------------------------------------------------------
    def _read(self, n_frames, timeout_s):
        if self._lost is not None:
            raise AudioLostError(self._lost)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self._buf.frames < n_frames and not self._eof:
            if deadline is None:
                wait_s = self._POLL_S
            else:
                wait_s = min(self._POLL_S, deadline - time.monotonic())
            try:
                item = self._queue.get(timeout=wait_s) if wait_s > 0 else self._queue.get_nowait()
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    break
                continue
            if item is _EOF:
                self._eof = True
            elif isinstance(item, AudioLostError):
                self._lost = str(item)
                self._buf.clear()
                raise item
            else:
                self._buf.append(item)
        if self._eof and self._buf.frames == 0:
            raise EndOfAudio("stdin: end of the audio stream")
        return self._buf.take(n_frames)

    def _close(self) -> None:
        self._stop.set()
        # The thread may sit in a blocking pipe read; it is a daemon and exits at the
        # next read or with the process. Dropping queued blocks frees their memory.
        self._buf.clear()
        try:
            while True:
                self._queue.get_nowait()
        except queue.Empty:
            pass

    def _status_fields(self):
        detail = f"stdin (raw S16_LE mono), {self.sample_rate_hz:g} Hz"
        healthy = True
        if self._lost is not None:
            healthy, detail = False, f"{detail}; lost: {self._lost}"
        elif self._eof:
            healthy = self._buf.frames > 0
            detail += ", at the end of the stream"
        if self._dropped_odd_byte:
            detail += " (an odd trailing byte was dropped)"
        return 0, 0, healthy, detail


def open_audio(spec: str, *, sample_rate_hz: float = 44100, channel: int | None = None,
               block_frames: int = 1024, clock: Callable[[], float] = time.monotonic,
               sleep: Callable[[float], None] = time.sleep,
               realtime: bool = True) -> BaseAudioSource:
    """Open the audio source named by ``spec`` (the ``--audio`` option).

    Parameters
    ----------
    spec : str
        ``mic``, ``mic:DEVICE`` (a device name substring, or an index, as sounddevice
        takes them), ``wav:PATH``, ``stdin`` or ``null``.
    sample_rate_hz : float
        For ``mic``, ``stdin`` and ``null``; a WAV plays at its own rate.
    channel : int, optional
        Input channel, counted from 0 (multichannel devices and WAVs); stdin is mono.
    block_frames : int
        Device block size (``mic``) or largest pipe read (``stdin``), frames.
    clock, sleep : callable
        Time (s) and wait for pacing ``wav:`` and ``null``.
    realtime : bool
        Pace ``wav:`` and ``null`` at real time; False: as fast as read.

    Returns
    -------
    An :class:`AudioSource`.

    Raises
    ------
    UserError
        One line for a malformed ``spec``; :class:`AudioUnavailableError` (a
        ``UserError``) when the device or PortAudio is missing; ``InputFileError``
        for a bad WAV.
    """
    text = spec.strip() if isinstance(spec, str) else ""
    kind, sep, arg = text.partition(":")
    if channel is not None and (isinstance(channel, bool) or not _is_index(channel)):
        raise UserError(f"audio channel {channel!r}: give a whole number >= 0 "
                        "(channels count from 0)")
    if kind == "mic":
        from companion.process.mic import MicrophoneSource  # imports sounddevice when used

        device = arg.strip() or None
        if device is not None and device.isdigit():
            device = int(device)
        return MicrophoneSource(device, sample_rate_hz=sample_rate_hz, channel=channel,
                                block_frames=block_frames)
    if kind == "wav" and sep:
        if not arg:
            raise UserError(f"--audio {spec!r}: wav: needs a path (wav:PATH)")
        return WavFileSource(arg, channel=channel, realtime=realtime, clock=clock,
                             sleep=sleep)
    if kind in ("stdin", "null") and not sep:
        if channel not in (None, 0):
            raise UserError(f"--audio {kind} is mono; channel {channel} does not exist")
        if kind == "stdin":
            return StdinSource(sample_rate_hz, block_frames=block_frames)
        return NullSource(sample_rate_hz, realtime=realtime, clock=clock, sleep=sleep)
    hint = ""
    if text.lower().endswith(".wav") and kind != "wav":
        hint = f" (for a file: wav:{text})"
    raise UserError(f"--audio {spec!r}: not an audio source; use {AUDIO_SPEC_FORMS}{hint}")


def _is_index(value) -> bool:
    try:
        return operator.index(value) >= 0
    except TypeError:
        return False
