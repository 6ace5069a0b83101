"""The microphone: a PortAudio input stream through ``sounddevice``.

This is the only module that imports ``sounddevice``, and only when a microphone is
opened: on Linux a missing PortAudio library makes that import raise ``OSError``,
which becomes a one-line :class:`~companion.errors.AudioUnavailableError`, so a
machine without PortAudio can still replay WAV files and pipes.

How it works
------------
The stream's callback runs in PortAudio's audio thread and does one thing: it copies
the block (the chosen channel) onto a bounded ``queue.Queue`` and notes the driver's
status flags. When the queue is full the new block is dropped and counted as an
overflow, so a consumer that falls behind loses whole blocks (a gap the status
reports) and never stalls the audio thread. ``read`` assembles frames from the queue
in the caller's thread and converts them to float32.

A device that goes away while running is noticed by ``read``:

* the stream stopped without us asking (PortAudio's finished callback fired, or
  ``Pa_IsStreamActive`` says no; this is what an unplugged device or a host error
  does), or
* no block arrived for ``stall_timeout_s`` (a driver or device that hangs).

``read`` then raises :class:`~companion.errors.AudioLostError` (and again on every
call) until :meth:`MicrophoneSource.reopen` succeeds (or the source is closed and a
new one opened). PortAudio fixes its device list when it starts, so a device plugged
back in, or one that was missing when the process started, is only seen after a
re-scan: ``reopen`` re-scans first, and a new source re-scans and tries once more
when the device is not found or will not open. The re-scan restarts PortAudio, so it
is skipped while another stream of this module is open (or still closing).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from typing import Callable

import numpy as np

from companion.process.audio import BaseAudioSource, _BlockBuffer
from companion.errors import AudioError, AudioLostError, AudioUnavailableError

log = logging.getLogger(__name__)

__all__ = ["MicrophoneSource", "list_input_devices"]

#: Seconds of audio the queue holds by default.
DEFAULT_QUEUE_S = 2.0
#: How often a blocked ``read`` looks at the stream's health, s.
_POLL_S = 0.05
#: How long closing a stream may hold up the caller, s (a hung driver can block it).
_CLOSE_WAIT_S = 1.0
#: Input devices named in an "unavailable" message.
_LIST_MAX = 8

_lock = threading.Lock()
#: Streams of this module that are open or still closing; re-scans wait for zero.
_open_streams = 0


def _import_sounddevice():
    """Import ``sounddevice`` (PortAudio) or raise a one-line AudioUnavailableError."""
    try:
        import sounddevice
    except OSError as exc:   # the wheel does not bundle PortAudio on Linux
        raise AudioUnavailableError("audio unavailable: PortAudio library not found "
                                    "(apt-get install libportaudio2)") from exc
    except ImportError as exc:
        raise AudioUnavailableError("audio unavailable: the sounddevice package is not "
                                    "installed (pip install sounddevice)") from exc
    except Exception as exc:  # noqa: BLE001 - Pa_Initialize failing at import
        raise AudioUnavailableError(f"audio unavailable: PortAudio did not start "
                                    f"({_one_line(exc)})") from exc
    return sounddevice


def _rescan(sd) -> bool:
    """Make PortAudio enumerate the devices again (its list is fixed at start-up).

    Uses sounddevice's ``_terminate``/``_initialize``, the maintainers' advice for
    refreshing the list. Returns False when it cannot be done safely (a stream of
    this module is open: restarting PortAudio would close it).
    """
    terminate = getattr(sd, "_terminate", None)
    initialize = getattr(sd, "_initialize", None)
    if terminate is None or initialize is None or _open_streams:
        return False
    try:
        terminate()
    finally:
        initialize()
    return True


def list_input_devices() -> list[tuple[int, str, int]]:
    """Input devices PortAudio sees: ``(index, name, max_input_channels)``."""
    return _input_devices(_import_sounddevice())


def _input_devices(sd) -> list[tuple[int, str, int]]:
    try:
        devices = sd.query_devices()
    except Exception:  # noqa: BLE001 - only used to word an error
        return []
    return [(i, d["name"], int(d["max_input_channels"]))
            for i, d in enumerate(devices) if d["max_input_channels"] > 0]


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


class _Capture:
    """One opening of the stream: its queue and the counters the audio thread keeps."""

    def __init__(self, maxsize: int, column: int):
        self.queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self.column = column
        self.dropped_blocks = 0
        self.overflow_flags = 0
        self.underflow_flags = 0
        self.finished = threading.Event()

    def callback(self, indata, frames, time_info, status) -> None:
        # PortAudio's audio thread: one copy onto the queue and the status flags,
        # nothing else (no allocation beyond the copy, no locks, no logging).
        if status:
            if status.input_overflow:
                self.overflow_flags += 1
            if status.input_underflow:
                self.underflow_flags += 1
        try:
            self.queue.put_nowait(indata[:, self.column].copy())
        except queue.Full:
            self.dropped_blocks += 1


class MicrophoneSource(BaseAudioSource):
    """A live input device through PortAudio, as an audio source.

    Parameters
    ----------
    device : int or str, optional
        Device index, or a substring of its name (sounddevice's matching: an exact
        name wins over substrings). None: the default input device.
    sample_rate_hz : float
        Asked of the device; ``sample_rate_hz`` afterwards is what it runs at.
    channel : int, optional
        Input channel to use, counted from 0 (multichannel cards); the stream opens
        ``channel + 1`` channels. None: channel 0.
    block_frames : int
        Frames per callback block (0: PortAudio chooses).
    queue_blocks : int, optional
        Queue bound, blocks; default :data:`DEFAULT_QUEUE_S` of audio.
    dtype : {"int16", "float32"}
        Sample format asked of the device. 16-bit is what microphones deliver and
        moves half the bytes through the queue; reads are float32 either way.
    latency : float or {"low", "high"}, optional
        PortAudio's suggested latency; None: sounddevice's default.
    stall_timeout_s : float
        No block for this long while the stream claims to run means the device is
        lost.
    clock : callable
        Monotonic time, s (for the stall timer).

    Raises
    ------
    AudioUnavailableError
        PortAudio missing, no such input device (the message lists the devices
        there are), too few channels, or the device will not open at this rate.
    """

    def __init__(self, device: int | str | None = None, *, sample_rate_hz: float = 44100,
                 channel: int | None = None, block_frames: int = 1024,
                 queue_blocks: int | None = None, dtype: str = "int16",
                 latency: float | str | None = None, stall_timeout_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
            raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz}")
        if block_frames < 0:
            raise ValueError(f"block_frames must be >= 0, got {block_frames}")
        if channel is not None and channel < 0:
            raise ValueError(f"channel must be >= 0, got {channel}")
        if dtype not in ("int16", "float32"):
            raise ValueError(f"dtype must be 'int16' or 'float32', got {dtype!r}")
        if not stall_timeout_s > 0:
            raise ValueError(f"stall_timeout_s must be > 0, got {stall_timeout_s}")
        self.device = device
        self.channel = 0 if channel is None else int(channel)
        self.block_frames = int(block_frames)
        if queue_blocks is None:
            queue_blocks = math.ceil(DEFAULT_QUEUE_S * sample_rate_hz / (block_frames or 1024))
        self.queue_blocks = max(1, int(queue_blocks))
        self.dtype = dtype
        self.latency = latency
        self.stall_timeout_s = float(stall_timeout_s)
        self._clock = clock
        self._rate_asked_hz = float(sample_rate_hz)
        self.sample_rate_hz = float(sample_rate_hz)
        self.name = f"mic:{device}" if device is not None else "mic"
        self._buf = _BlockBuffer()
        self._stream = None
        self._closer: threading.Thread | None = None
        self._cap: _Capture | None = None
        self._lost: str | None = None
        self._past = [0, 0, 0]      # dropped blocks, overflow flags, underflow flags
        self._n_channels = self.channel + 1
        self._open(rescan_first=False)

    # --- opening and closing -----------------------------------------------------------
    def _open(self, rescan_first: bool) -> None:
        sd = _import_sounddevice()
        try:
            self._open_once(sd, rescan_first)
        except AudioUnavailableError:
            if rescan_first:
                raise
            # PortAudio's device list is the one it saw when it started: a device
            # plugged in since, or unplugged and back (its old entry fails to open),
            # is only found after a re-scan. Look again, once.
            self._open_once(sd, True)

    def _open_once(self, sd, rescan_first: bool) -> None:
        global _open_streams
        with _lock:
            info = self._find_device(sd, rescan_first)
            label = f"{info['name']!r} (device {info['index']})"
            n_channels = self.channel + 1
            if n_channels > info["max_input_channels"]:
                raise AudioUnavailableError(
                    f"audio unavailable: {label} has {info['max_input_channels']} input "
                    f"channel(s); channel {self.channel} does not exist (channels count "
                    "from 0)")
            cap = _Capture(self.queue_blocks, self.channel)
            kw = {} if self.latency is None else {"latency": self.latency}
            try:
                stream = sd.InputStream(device=info["index"], samplerate=self._rate_asked_hz,
                                        channels=n_channels, dtype=self.dtype,
                                        blocksize=self.block_frames, callback=cap.callback,
                                        finished_callback=cap.finished.set, **kw)
            except (sd.PortAudioError, ValueError) as exc:
                raise AudioUnavailableError(
                    f"audio unavailable: cannot open {label} at {self._rate_asked_hz:g} Hz "
                    f"with {n_channels} channel(s): {_one_line(exc)}") from exc
            _open_streams += 1
            try:
                stream.start()
            except sd.PortAudioError as exc:
                stream.close(ignore_errors=True)
                _open_streams -= 1
                raise AudioUnavailableError(f"audio unavailable: cannot start {label}: "
                                            f"{_one_line(exc)}") from exc
        self._stream, self._cap, self._label = stream, cap, label
        self._n_channels = n_channels
        self.sample_rate_hz = float(stream.samplerate)
        self._last_block_s = self._clock()
        self._lost = None
        log.info("audio: %s at %g Hz, channel %d, %s, blocks of %d frames", label,
                 self.sample_rate_hz, self.channel, self.dtype, self.block_frames)

    def _find_device(self, sd, rescan_first: bool) -> dict:
        if rescan_first:
            self._rescan(sd)
        try:
            return sd.query_devices(self.device, "input")
        except (ValueError, sd.PortAudioError) as exc:
            raise AudioUnavailableError(self._missing_message(sd, exc)) from exc

    @staticmethod
    def _rescan(sd) -> bool:
        try:
            return _rescan(sd)
        except sd.PortAudioError as exc:
            raise AudioUnavailableError(f"audio unavailable: PortAudio did not restart "
                                        f"to look for devices ({_one_line(exc)})") from exc

    def _missing_message(self, sd, exc) -> str:
        devices = _input_devices(sd)
        if devices:
            shown = ", ".join(f"{i} {name!r}" for i, name, _ in devices[:_LIST_MAX])
            if len(devices) > _LIST_MAX:
                shown += f" and {len(devices) - _LIST_MAX} more"
            listing = f"input devices: {shown}"
        else:
            listing = "PortAudio sees no input devices"
        if self.device is None:
            what = "no default input device"
        elif isinstance(self.device, int):
            what = f"no input device with index {self.device}"
        elif str(exc).startswith("Multiple"):
            what = (f"input device name {self.device!r} matches more than one device "
                    "(give more of the name, or the index)")
        else:
            what = f"no input device matching {self.device!r}"
        return f"audio unavailable: {what} ({listing})"

    def _release_stream(self) -> None:
        """Stop and close the stream in a background thread: a hung driver can block
        PortAudio's abort until the device delivers again, and must not hold up the
        caller (see :meth:`_await_close`)."""
        stream, cap = self._stream, self._cap
        self._stream = None
        if cap is not None:
            self._past[0] += cap.dropped_blocks
            self._past[1] += cap.overflow_flags
            self._past[2] += cap.underflow_flags
            self._cap = None
        self._buf.clear()
        if stream is None:
            return
        label = self._label

        def close():
            global _open_streams
            try:
                stream.abort(ignore_errors=True)
                stream.close(ignore_errors=True)
            except Exception as exc:  # noqa: BLE001 - closing a broken stream
                log.debug("audio: closing %s: %s", label, exc)
            finally:
                with _lock:
                    _open_streams -= 1

        self._closer = threading.Thread(target=close, name="audio-close", daemon=True)
        self._closer.start()

    def _await_close(self, wait_s: float = _CLOSE_WAIT_S) -> None:
        closer = self._closer
        if closer is None:
            return
        closer.join(wait_s)
        if closer.is_alive():
            log.warning("audio: the old stream of %s did not close within %.1f s; leaving "
                        "it to close in the background", self._label, wait_s)
        else:
            self._closer = None

    def reopen(self) -> None:
        """Open the device again after an :class:`AudioLostError` (or at any time).

        Re-scans PortAudio's devices first (unless another stream of this module is
        open), so a device that was unplugged and plugged back in is found again, by
        name even if its index changed. Queued audio is discarded; the counters in
        ``status`` carry on.

        Raises
        ------
        AudioUnavailableError
            The device is not back (yet); the source stays lost and may be reopened
            again later.
        """
        if self._closed:
            raise AudioError(f"{self.name}: reopen of a closed audio source")
        self._release_stream()
        self._await_close()     # a real device stays busy until its old stream is shut
        self._open(rescan_first=True)

    def _close(self) -> None:
        self._release_stream()
        self._await_close()

    # --- reading -----------------------------------------------------------------------
    def _read(self, n_frames, timeout_s):
        if self._lost is not None:
            raise AudioLostError(self._lost)
        if self._cap is None:   # a failed reopen left no stream
            raise AudioLostError(f"{self.name}: no open device (reopen failed)")
        q = self._cap.queue
        to_float = self.dtype == "int16"
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self._buf.frames < n_frames:
            wait_s = _POLL_S if deadline is None else min(_POLL_S, deadline - time.monotonic())
            try:
                block = q.get(timeout=wait_s) if wait_s > 0 else q.get_nowait()
            except queue.Empty:
                self._check_alive()
                if deadline is not None and time.monotonic() >= deadline:
                    break
                continue
            self._last_block_s = self._clock()
            if to_float:
                block = block.astype(np.float32)
                block *= 1.0 / 32768.0      # exact: a power of two
            self._buf.append(block)
        return self._buf.take(n_frames)

    def _check_alive(self) -> None:
        """Called when the queue is empty: is the device still delivering?"""
        cap, stream = self._cap, self._stream
        try:
            active = stream.active
        except Exception:  # noqa: BLE001 - PortAudio error on a broken stream
            active = False
        if cap.finished.is_set() or not active:
            self._lose(f"audio device {self._label} stopped (unplugged or failed)")
        silent_s = self._clock() - self._last_block_s
        if silent_s > self.stall_timeout_s:
            self._lose(f"no audio from {self._label} for {silent_s:.1f} s")

    def _lose(self, reason: str) -> None:
        self._lost = reason
        log.warning("audio lost: %s", reason)
        self._release_stream()
        raise AudioLostError(reason)

    # --- status ------------------------------------------------------------------------
    def _status_fields(self):
        cap = self._cap
        dropped, ovf, unf = self._past
        if cap is not None:
            dropped += cap.dropped_blocks
            ovf += cap.overflow_flags
            unf += cap.underflow_flags
        label = getattr(self, "_label", self.name)
        detail = (f"mic {label}, {self.sample_rate_hz:g} Hz, channel {self.channel} of "
                  f"{self._n_channels}")
        if dropped:
            detail += f"; {dropped} block(s) dropped (queue full)"
        if ovf:
            detail += f"; {ovf} device overflow(s)"
        healthy = self._lost is None and cap is not None and not cap.finished.is_set()
        if self._lost is not None:
            detail += f"; lost: {self._lost}"
        elif cap is None:
            detail += "; no open device"
        return dropped + ovf, unf, healthy, detail
