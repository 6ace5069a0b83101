"""One exception hierarchy for the whole project.

Everything a user can cause (a missing file, a table for another sample rate, a bad
option) is a :class:`UserError`: the CLI prints its message on one line and exits
with status 2, without a traceback. Foreign exceptions are re-raised from ours with
``raise ... from exc`` so that the cause stays visible in debug logs.
"""

from __future__ import annotations

# The base classes and the link's errors live in the lowest layer, the MAVLink bridge
# (it must not import the product): the same classes, one hierarchy.
from mavlink_bridge.errors import (LinkClosedError, LinkError, LinkOpenError,  # noqa: F401
                                   ProjectError as CompanionError, SigningKeyError, UserError)


class InputFileError(UserError):
    """An input file is missing, unreadable, corrupt or of an unsupported format."""


class AudioFormatError(InputFileError):
    """Audio samples that cannot be used (wrong channel, too short, not finite ...)."""


class TableError(InputFileError):
    """A free-field calibration table is missing, corrupt or of another format version."""


class TableMismatchError(UserError):
    """A table does not match the audio it is used with (sample rate, FFT size)."""


class ConfigError(UserError):
    """An invalid setting; the message names the key."""


class CalibrationError(UserError):
    """Free-field recordings cannot be turned into a table."""


class AudioError(CompanionError):
    """Audio capture failed (base of the audio errors below)."""


class AudioUnavailableError(AudioError, UserError):
    """Audio cannot be had at start: PortAudio or sounddevice missing, no such input
    device, or a device that will not open at the asked rate or channel. One line,
    exit code 2 at start; a running loop may retry it (the device may come back)."""


class AudioLostError(AudioError):
    """A running audio source is gone: the device stopped or vanished, no audio came
    for too long, or the pipe failed. ``reopen()`` (or opening it again) recovers
    when the device returns."""


class EndOfAudio(AudioError):
    """A finite source (WAV file, pipe) has delivered all its samples: stop cleanly.
    Deliberately not an :class:`AudioLostError`."""
