"""The errors of the MAVLink bridge, and the base of the project's one hierarchy.

``mavlink_bridge`` is the lowest layer (the product, ``companion``, and the simulator,
``sim``, build on it; it imports neither), so the base classes live here and
:mod:`companion.errors` extends them: :class:`ProjectError` is
``companion.errors.CompanionError`` and :class:`UserError` is the same class there.
Everything a user can cause is a :class:`UserError`: the command line prints its
message on one line and exits with status 2, without a traceback.
"""

from __future__ import annotations


class ProjectError(Exception):
    """Base class of every error raised on purpose by this project (re-exported as
    ``companion.errors.CompanionError``)."""


class UserError(ProjectError):
    """An error caused by input the user controls; reported in one line, exit code 2."""

    exit_code = 2


class LinkError(ProjectError):
    """A MAVLink link failed: it cannot be opened, or it is used after ``close()``."""


class LinkOpenError(LinkError, UserError):
    """A link URL is malformed or its transport cannot be opened (one line, exit code 2)."""


class LinkClosedError(LinkError):
    """``send``/``recv`` on a link that has been closed."""


class SigningKeyError(UserError, ValueError):
    """A MAVLink 2 signing key or passphrase that cannot be used (one line, exit code 2)."""
