"""Fast look at a SampleBlock payload without converting its samples.

The recorder, ``info`` and the player need a block's key, sequence number, timestamps, sample count
and quality bits for every message, but never the sample values; the wire contract's decoder does
exactly that with ``with_samples=False``.
"""

from __future__ import annotations

from drivers import wire


def peek_block(payload: bytes) -> wire.Block:
    """Header of a ``SampleBlock`` (samples uninitialised); raises :class:`wire.WireError`."""
    return wire.decode_block(payload, with_samples=False)
