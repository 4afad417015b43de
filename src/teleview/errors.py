"""The one base of teleview's errors. A :class:`UserError` is the user's to fix: a bad file, field, option, spec,
recording or address, and its message names it and says what to do. The command line prints it as one line and
exits 2; anything else that escapes is a bug in teleview (its traceback, exit 1).

Each module's error class derives from it and from the built-in error it has always been (``ValueError`` for bad
input, ``RuntimeError`` for what cannot run), so code that catches either goes on working::

    class RigError(UserError, ValueError): ...
"""

from __future__ import annotations

__all__ = ["UserError"]


class UserError(Exception):
    """An error the user can fix; the message says what and where (file, field, value)."""
