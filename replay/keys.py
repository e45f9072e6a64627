"""Zenoh key-expression matching for recorded topics, without a Zenoh session.

The recorder subscribes with a key expression and the player and ``info`` filter recorded topics
with the same syntax, so ``--keys 'silo/*/ni/accel/*'`` means the same thing live and offline:
the matching is Zenoh's own (``zenoh.KeyExpr.includes``), which needs no session.
"""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache

import zenoh

from drivers.errors import InputError


class KeyExprError(InputError, ValueError):
    """A key expression that is not valid Zenoh syntax."""

    template = "{subject!r} is not a valid Zenoh key expression: {reason}"


@lru_cache(maxsize=1024)
def _key_expr(expr: str) -> zenoh.KeyExpr:
    try:
        return zenoh.KeyExpr(expr)
    except (zenoh.ZError, ValueError) as exc:
        raise KeyExprError(expr, exc) from None


def matches(expr: str, key: str) -> bool:
    """True if the concrete ``key`` is included in key expression ``expr``."""
    try:
        target = _key_expr(key)
    except KeyExprError:
        return False
    return _key_expr(expr).includes(target)


class KeyFilter:
    """Accepts a key when any of the expressions includes it (no expressions: accept all)."""

    def __init__(self, exprs: Iterable[str] | None = None) -> None:
        self.exprs = [e for e in (exprs or []) if e]
        for e in self.exprs:
            _key_expr(e)
        self._cache: dict[str, bool] = {}

    def __call__(self, key: str) -> bool:
        hit = self._cache.get(key)
        if hit is None:
            hit = self._cache[key] = not self.exprs or any(matches(e, key) for e in self.exprs)
        return hit
