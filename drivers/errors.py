"""The root of every siloquake error, at the bottom of the import graph (imports nothing).

Each module's error class derives from :class:`SiloquakeError` (and from ``ValueError`` or
``OSError`` where callers already catch those), so ``siloquake`` catches one class in one place
and prints its message as one line (``siloquake <command>: <message>``, exit status 2), never a
traceback. As in mcap's ``exceptions.py``, a subclass that carries fields builds its message
from them, so every raise of it reads the same.
"""

from __future__ import annotations


class SiloquakeError(Exception):
    """Something the user can act on: bad input, options, files or network refusals."""
