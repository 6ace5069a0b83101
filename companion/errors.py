"""One exception hierarchy for the whole project.

Everything a user can cause (a missing file, a table for another sample rate, a bad
option) is a :class:`UserError`: the CLI prints its message on one line and exits
with status 2, without a traceback. Foreign exceptions are re-raised from ours with
``raise ... from exc`` so that the cause stays visible in debug logs.
"""

from __future__ import annotations


class CompanionError(Exception):
    """Base class of every error raised on purpose by this project."""


class UserError(CompanionError):
    """An error caused by input the user controls; reported in one line, exit code 2."""

    exit_code = 2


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
