"""The audio side of the companion: one block per step from its source, and the audio faults.

:class:`AudioIntake` owns the :class:`~companion.process.audio.AudioSource`. It notices
a source that stalls, fails or overflows, reopens a lost one every ``AUDIO_RETRY_S``,
and turns the estimator's "these samples cannot be measured" reasons (digital silence,
clipping, NaN) into a fault while the vehicle is armed. It has no clock of its own
(every call takes ``now_s``) and no link: what it has to say goes to ``say(text,
warning)``, and it calls ``on_lost()`` when the audio is gone or unusable (no estimate
can follow) and ``on_gap()`` when what the estimator holds came before a gap.
"""

from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np

from companion.errors import AudioError, AudioLostError, EndOfAudio
from companion.process.stats import CompanionStats

log = logging.getLogger(__name__)

#: No audio frames for this long: the source has stalled, s.
AUDIO_STALL_S = 1.0
#: Before its first frame a source has this long (a pipe's producer, a USB microphone's
#: driver may take seconds to start): till then the companion is starting, not faulty, s.
AUDIO_START_S = 5.0
#: How often a lost audio source is reopened, s.
AUDIO_RETRY_S = 1.0
#: Audio overflows are reported at most this often, s.
OVERFLOW_REPORT_S = 5.0
#: Estimator reasons meaning the samples themselves cannot be measured (a muted or dead
#: microphone, a gain far too high, a broken driver): a fault, not "no wall".
UNUSABLE_AUDIO_REASONS = ("digital silence", "audio clipped", "audio not finite")
#: That fault is said at most this often (a bang now and then must not flood a serial
#: link with STATUSTEXTs), s.
UNUSABLE_REPORT_S = 5.0

_EMPTY = np.zeros(0, dtype=np.float32)


class AudioIntake:
    """Reads the audio and keeps its faults.

    Parameters
    ----------
    audio : AudioSource
        The source, open.
    table : FreeFieldTable
        Checks a reopened source's sample rate.
    start_s : float
        The companion's clock at start-up, s (the stall timer starts there).
    reopen : callable, optional
        ``() -> AudioSource``: how to get the audio back after it was lost; None (stdin,
        a file) makes a lost source an :class:`~companion.errors.AudioError`.
    say : callable
        ``say(text, warning)``: a ``STATUSTEXT`` and a log line.
    on_lost, on_gap : callable
        See the module docstring.
    stats : CompanionStats
        Counts ``audio_losses``.
    real_time : bool
        The clock is the wall clock: wait (do not spin) while no source is open.
    """

    def __init__(self, audio, table, *, start_s: float, say: Callable[[str, bool], None],
                 on_lost: Callable[[], None], on_gap: Callable[[], None], stats: CompanionStats,
                 reopen=None, real_time: bool = True):
        self.audio = audio
        self.table = table
        self.reopen = reopen
        self._say = say
        self._on_lost = on_lost
        self._on_gap = on_gap
        self._stats = stats
        self._real_time = real_time
        #: Why the audio is gone (lost, stalled, reopened and silent), or None.
        self.lost: str | None = None
        #: Why the armed vehicle's audio cannot be measured (digital silence ...), or None.
        self.unusable: str | None = None
        self._last_audio_s = start_s
        self._started = False
        self._next_reopen_s = 0.0
        self._overflows = 0
        self._next_overflow_report_s = 0.0
        self._unusable_said = False
        #: The unusable-audio fault said last, and when it may be said again.
        self._unusable_report: tuple[str, float] = ("", 0.0)

    @property
    def fault(self) -> str | None:
        """What keeps the audio from being measured, or None."""
        return self.lost or self.unusable

    @property
    def starting(self) -> bool:
        """No frame has come yet and the source's ``AUDIO_START_S`` have not run out."""
        return not self._started and self.fault is None

    def read(self, now_s: float, n_frames: int, wait_s: float) -> np.ndarray:
        """At most ``n_frames`` new samples, shape (n,) float32, waiting at most
        ``wait_s`` real seconds; empty while there are none (the faults say why).

        Raises
        ------
        EndOfAudio
            A finite source (a WAV file, stdin) has ended.
        AudioError
            A source that cannot be reopened failed.
        """
        if self.audio is None:
            self._try_reopen(now_s)
            if self.audio is None:
                if self._real_time:
                    time.sleep(0.05)    # not a test's simulated clock: do not spin
                return _EMPTY
        try:
            block = self.audio.read(n_frames, timeout_s=wait_s)
        except EndOfAudio:
            raise
        except AudioLostError as exc:
            self._stats.audio_losses += 1
            if self.reopen is None:
                # stdin, a file: nothing will bring it back.
                raise AudioError(f"audio source failed: {exc}") from exc
            self.lose(f"audio lost ({exc})")
            return _EMPTY
        if block.size:
            self._last_audio_s = now_s
            self._started = True
            if self.lost is not None:
                self.lost = None
                self._say("audio back", False)
        elif (self.lost is None and now_s - self._last_audio_s
              > (AUDIO_STALL_S if self._started else AUDIO_START_S)):
            self.lost = "audio stalled"
            self._say("audio stalled: no samples" if self._started
                      else f"audio stalled: no samples in the first {AUDIO_START_S:g} s", True)
        self._report_overflows(now_s)
        return block

    def _try_reopen(self, now_s: float) -> None:
        if self.reopen is None or now_s < self._next_reopen_s:
            return
        self._next_reopen_s = now_s + AUDIO_RETRY_S
        try:
            self.audio = self.reopen()
            self.table.check_audio(self.audio.sample_rate_hz)
            # "audio back" only once samples flow again (a device can open and still
            # deliver nothing).
            self.lost = "audio reopened, waiting for samples"
            self._last_audio_s = now_s
        except AudioError as exc:
            log.debug("audio still unavailable: %s", exc)
            self.audio = None

    def lose(self, why: str) -> None:
        """The source is gone: say so, close it, and (with ``reopen``) try again later."""
        self.lost = why
        self._say(why, True)
        # No update is published while the audio is gone: say it now, not at recovery.
        self._on_lost()
        try:
            self.audio.close()
        except Exception:   # noqa: BLE001 - the device is gone already
            pass
        if self.reopen is not None:
            self.audio = None
        # What the estimator holds came before the gap: start its window afresh.
        self._on_gap()

    def _report_overflows(self, now_s: float) -> None:
        """One STATUSTEXT per ``OVERFLOW_REPORT_S`` at most, with the count since the
        last one: a device that overruns all the time must not flood a serial link."""
        status = getattr(self.audio, "status", None)
        overflows = getattr(status, "overflows", 0) if status is not None else 0
        if overflows > self._overflows and now_s >= self._next_overflow_report_s:
            self._say(f"audio overflow: {overflows - self._overflows} block(s) lost", True)
            self._overflows = overflows
            self._next_overflow_report_s = now_s + OVERFLOW_REPORT_S

    def check_usable(self, reason: str | None, now_s: float, armed: bool) -> None:
        """Digital silence, clipping or NaN in the newest segment (the estimator's
        ``reason``) while armed: a fault (heartbeat CRITICAL) until the estimator's window
        holds usable audio again, which is as soon as it could measure again. The same
        fault is said at most every ``UNUSABLE_REPORT_S``, and "audio usable again" when
        a said one ends."""
        if not armed:
            # The propellers are still: nothing to measure, and a quiet microphone is
            # no fault (some gate their output to digital zeros; ``--audio null``).
            self.unusable = None
            return
        if reason is not None and reason.startswith(UNUSABLE_AUDIO_REASONS):
            if self.unusable is None:
                self.unusable = reason.split(" (")[0]
                last, again_s = self._unusable_report
                self._unusable_said = self.unusable != last or now_s >= again_s
                if self._unusable_said:
                    self._unusable_report = (self.unusable, now_s + UNUSABLE_REPORT_S)
                    self._say(f"{self.unusable}: no readings", True)
                self._on_lost()
        elif self.unusable is not None and reason != "filling window":
            self.unusable = None
            if self._unusable_said:
                self._say("audio usable again", False)
