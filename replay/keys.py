"""Zenoh key-expression matching for files, without a Zenoh session.

The recorder subscribes with a key expression and the player and ``info`` filter recorded topics
with the same syntax, so ``--keys 'silo/*/ni/accel/*'`` means the same thing live and offline.
Supported: ``*`` (exactly one non-empty chunk), ``**`` (zero or more chunks) and ``$*`` inside a
chunk (any run of characters, e.g. ``SN443$*``), as in Zenoh.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from functools import lru_cache


class KeyExprError(ValueError):
    """A key expression that is not valid Zenoh syntax."""


def _chunk_regex(chunk: str) -> str:
    if chunk == "*":
        return r"[^/]+"
    if "*" in chunk.replace("$*", ""):
        raise KeyExprError(f"'*' must be a whole chunk or written '$*' inside one: {chunk!r}")
    return ".*?".join(re.escape(part) for part in chunk.split("$*")).replace(".*?", "[^/]*")


@lru_cache(maxsize=256)
def _compile(expr: str) -> re.Pattern[str]:
    if not expr or expr.startswith("/") or expr.endswith("/") or "//" in expr:
        raise KeyExprError(f"key expression {expr!r} must be non-empty chunks separated by '/'")
    chunks: list[str] = []
    for chunk in expr.split("/"):
        if not (chunk == "**" and chunks and chunks[-1] == "**"):  # a/**/**/b == a/**/b
            chunks.append(chunk)
    if chunks == ["**"]:
        return re.compile(r"[^/]+(?:/[^/]+)*\Z")
    out = []
    for i, chunk in enumerate(chunks):
        if chunk == "**":
            # Leading: zero or more "chunk/"; elsewhere: zero or more "/chunk".
            out.append(r"(?:[^/]+/)*" if i == 0 else r"(?:/[^/]+)*")
            continue
        if i > 0 and not (i == 1 and chunks[0] == "**"):
            out.append("/")
        out.append(_chunk_regex(chunk))
    return re.compile("".join(out) + r"\Z")


def matches(expr: str, key: str) -> bool:
    """True if the concrete ``key`` is included in key expression ``expr``."""
    return _compile(expr).match(key) is not None


class KeyFilter:
    """Accepts a key when any of the expressions includes it (no expressions: accept all)."""

    def __init__(self, exprs: Iterable[str] | None = None) -> None:
        self.exprs = [e for e in (exprs or []) if e]
        for e in self.exprs:
            _compile(e)
        self._cache: dict[str, bool] = {}

    def __call__(self, key: str) -> bool:
        hit = self._cache.get(key)
        if hit is None:
            hit = self._cache[key] = not self.exprs or any(matches(e, key) for e in self.exprs)
        return hit
