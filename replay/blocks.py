"""Fast look at a SampleBlock payload without converting its samples.

The recorder, ``info`` and the player need a block's key, sequence number, timestamps, sample count
and quality bits for every message, but never the sample values. Parsing the protobuf is a few
microseconds; turning the repeated float field into a numpy array costs several times that, so
:func:`peek_block` skips it.
"""

from __future__ import annotations

import numpy as np
from google.protobuf.message import DecodeError

from drivers import wire

# Key segments already validated (a channel's names are checked once, not on every block).
_VALID_NAMES: set[tuple[str, str, str, str]] = set()


def peek_block(payload: bytes) -> wire.Block:
    """Header of a ``SampleBlock`` payload as a :class:`wire.Block`.

    The returned block's ``samples`` is an uninitialised array of the right length and dtype
    (float32 or float64): use it for ``n``/``end_ns``, never for values (decode the payload with
    :func:`wire.decode_block` for those). Raises :class:`wire.WireError` for anything that is not
    a valid SampleBlock.
    """
    if not payload:
        raise wire.WireError("empty payload")
    msg = wire.SampleBlockMsg()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise wire.WireError(
            f"payload is not a SampleBlock ({len(payload)} bytes): {exc}"
        ) from None
    if msg.schema_version != wire.SCHEMA_VERSION:
        raise wire.WireError(f"SampleBlock schema version {msg.schema_version} is not supported")
    n32, n64 = len(msg.samples_f32), len(msg.samples_f64)
    if (n32 and n64) or not (n32 or n64):
        raise wire.WireError("SampleBlock must carry samples in exactly one of f32/f64")
    if not (msg.sample_rate_hz > 0 and np.isfinite(msg.sample_rate_hz)):
        raise wire.WireError(f"sample_rate_hz must be positive, got {msg.sample_rate_hz!r}")
    if msg.t0_ns < 0:
        raise wire.WireError(f"t0_ns must not be negative, got {msg.t0_ns}")
    block = wire.Block(
        bin_id=msg.bin_id,
        source=msg.source,
        device_id=msg.device_id,
        channel_id=msg.channel_id,
        quantity=msg.quantity,
        unit=msg.unit,
        sample_rate_hz=msg.sample_rate_hz,
        t0_ns=msg.t0_ns,
        seq=msg.seq,
        first_sample_index=msg.first_sample_index,
        quality=msg.quality,
        samples=np.empty(n32 or n64, dtype=np.float32 if n32 else np.float64),
        schema_version=msg.schema_version,
    )
    names = (msg.bin_id, msg.source, msg.quantity, msg.channel_id)
    if names not in _VALID_NAMES:
        block.key  # noqa: B018 - validates the name segments (raises WireError)
        if len(_VALID_NAMES) < 100_000:
            _VALID_NAMES.add(names)
    return block
