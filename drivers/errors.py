"""The root of every siloquake error, at the bottom of the import graph (imports nothing).

Each module's error class derives from :class:`SiloquakeError` (and from ``ValueError`` or
``OSError`` where callers already catch those), so ``siloquake`` catches one class in one place
and prints its message as one line (``siloquake <command>: <message>``, exit status 2), never a
traceback. As in mcap's ``exceptions.py``, a subclass that carries fields builds its message
from them, so every raise of it reads the same.
"""

from __future__ import annotations

import re


class SiloquakeError(Exception):
    """Something the user can act on: bad input, options, files or network refusals."""


class InputError(SiloquakeError):
    """Bad input about one ``subject`` (a path, a key expression, a name) and the ``reason``.

    A subclass states its message once, as ``template`` over those two fields.
    """

    template = "{subject}: {reason}"

    def __init__(self, subject: str, reason: object) -> None:
        super().__init__(subject, str(reason))  # the fields as args, so it pickles
        self.subject, self.reason = subject, str(reason)

    def __str__(self) -> str:
        return self.template.format(subject=self.subject, reason=self.reason)


_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
_RUST_PLACE = re.compile(r"\s*(?:\bat\s+)?\(?\S+\.rs:\d+(?::\d+)?\)?\.?")


def plain_text(message: str) -> str:
    """A library's message as a user should read it: without terminal colour codes and
    without the Rust source locations (``at /root/.cargo/.../x.rs:447``) zenoh and Rerun's
    viewer append, which say nothing to a user."""
    return _RUST_PLACE.sub("", _ANSI.sub("", str(message))).strip()
