"""Per-channel continuity of a block stream: lost, repeated and out-of-order blocks.

The wire contract numbers blocks per channel (``seq``) and timestamps their first sample, so any
consumer can tell a gap from a slow link. This tracker is what the recorder, the live summary and
the agent use to say exactly what went missing and where, instead of guessing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drivers.wire import Block

# Kinds of continuity note. Consumers branch on ``Note.kind``, never on the words of the text
# (a bin or channel id may contain any of them).
LOST, TIMING, DUPLICATE, OUT_OF_ORDER, RESTARTED = (
    "lost",
    "timing",
    "duplicate",
    "out_of_order",
    "restarted",
)
NOTE_KINDS = (LOST, TIMING, DUPLICATE, OUT_OF_ORDER, RESTARTED)


class Note(str):
    """A continuity note: its ``kind`` (one of :data:`NOTE_KINDS`) and its text.

    A ``str`` subclass whose value is the human-readable text, so consoles and logs print it as
    before, while consumers that judge the stream use ``note.kind``.
    """

    kind: str

    def __new__(cls, kind: str, text: str) -> Note:
        if kind not in NOTE_KINDS:
            raise ValueError(f"unknown continuity note kind {kind!r}")
        self = super().__new__(cls, text)
        self.kind = kind
        return self

    @property
    def text(self) -> str:
        return str.__str__(self)

    def __reduce__(self):  # pickling keeps the kind
        return (Note, (self.kind, self.text))

    def __repr__(self) -> str:
        return f"Note({self.kind!r}, {self.text!r})"


# A block whose t0 differs from the expected one by more than this many sample periods is a
# timing break (driver restart or clock jump), reported even when seq looks contiguous.
TIMING_TOLERANCE_SAMPLES = 0.5


@dataclass
class Gap:
    """``missing`` blocks were lost before the block with ``seq_after`` (acquisition time t_ns)."""

    key: str
    seq_before: int
    seq_after: int
    t_ns: int
    missing: int


@dataclass
class ChannelContinuity:
    key: str
    sample_rate_hz: float
    blocks: int = 0
    samples: int = 0
    first_t0_ns: int = 0
    end_ns: int = 0
    last_seq: int = -1
    gaps: list[Gap] = field(default_factory=list)
    out_of_order: int = 0
    duplicates: int = 0
    timing_breaks: int = 0
    restarts: int = 0
    quality_blocks: dict[str, int] = field(default_factory=dict)

    @property
    def missing_blocks(self) -> int:
        return sum(g.missing for g in self.gaps)

    @property
    def clean(self) -> bool:
        return not (self.gaps or self.out_of_order or self.duplicates or self.timing_breaks)


class ContinuityTracker:
    """Feed every received block to :meth:`observe`; read the per-channel report at any time.

    Returns from :meth:`observe` a :class:`Note` (kind and text) describing a discontinuity, or
    ``None`` when the block continues its channel normally. Duplicate and out-of-order blocks are
    not taken into the channel's position (``last_seq``, ``end_ns``): a consumer must drop them.
    """

    def __init__(self) -> None:
        self.channels: dict[str, ChannelContinuity] = {}

    def observe(self, block: Block) -> Note | None:
        key = block.key
        ch = self.channels.get(key)
        if ch is None:
            ch = self.channels[key] = ChannelContinuity(
                key, block.sample_rate_hz, first_t0_ns=block.t0_ns
            )
        if block.quality:  # most blocks carry no flag: no look-up of the flag names
            for name in block.flag_names():
                ch.quality_blocks[name] = ch.quality_blocks.get(name, 0) + 1
        ch.blocks += 1
        ch.samples += block.n
        note = None
        if ch.last_seq < 0:
            pass
        elif block.seq == ch.last_seq + 1:
            expected = ch.end_ns
            tol_ns = TIMING_TOLERANCE_SAMPLES * 1e9 / block.sample_rate_hz
            if abs(block.t0_ns - expected) > tol_ns:
                ch.timing_breaks += 1
                note = Note(
                    TIMING, f"{key}: timing break of {(block.t0_ns - expected) / 1e6:.3f} ms"
                )
        elif block.seq > ch.last_seq + 1:
            gap = Gap(key, ch.last_seq, block.seq, block.t0_ns, block.seq - ch.last_seq - 1)
            ch.gaps.append(gap)
            note = Note(LOST, f"{key}: {gap.missing} block(s) lost before seq {block.seq}")
        elif block.seq == ch.last_seq:
            ch.duplicates += 1
            ch.blocks -= 1
            ch.samples -= block.n
            return Note(DUPLICATE, f"{key}: duplicate block seq {block.seq}")
        elif block.seq == 0 or block.t0_ns >= ch.end_ns:
            # Back to 0, or a lower seq that is newer than anything seen: the driver restarted
            # (possibly losing its first blocks), not a late block.
            ch.restarts += 1
            note = Note(RESTARTED, f"{key}: stream restarted (seq back to {block.seq})")
            # The acquisition went on while the driver was down: the blocks of that time are
            # lost although no sequence number says so (counted from the time gap).
            dur_ns = block.n * 1e9 / block.sample_rate_hz
            missing = round((block.t0_ns - ch.end_ns) / dur_ns) if dur_ns > 0 else 0
            if missing > 0:
                ch.gaps.append(Gap(key, ch.last_seq, block.seq, block.t0_ns, missing))
        else:
            # A late block is not a lost one: take it off the gap it had opened.
            ch.out_of_order += 1
            for gap in ch.gaps:
                if gap.seq_before < block.seq < gap.seq_after and gap.missing > 0:
                    gap.missing -= 1
                    if gap.missing == 0:
                        ch.gaps.remove(gap)
                    break
            return Note(
                OUT_OF_ORDER, f"{key}: block seq {block.seq} out of order (after {ch.last_seq})"
            )
        ch.last_seq = block.seq
        ch.end_ns = block.end_ns
        return note

    def summary_lines(self) -> list[str]:
        """Human-readable lines; says so explicitly when nothing was lost."""
        lines = []
        lost = sum(c.missing_blocks for c in self.channels.values())
        ooo = sum(c.out_of_order for c in self.channels.values())
        dup = sum(c.duplicates for c in self.channels.values())
        if not self.channels:
            return ["no blocks received"]
        if lost == ooo == dup == 0 and all(c.clean for c in self.channels.values()):
            lines.append(
                f"all {len(self.channels)} channels contiguous: no dropped or out-of-order blocks"
            )
        else:
            lines.append(f"{lost} block(s) dropped, {ooo} out of order, {dup} duplicated")
            for c in self.channels.values():
                for g in c.gaps:
                    lines.append(
                        f"  {c.key}: {g.missing} lost between seq {g.seq_before} and "
                        f"{g.seq_after} (t0={g.t_ns} ns)"
                    )
                if c.out_of_order:
                    lines.append(f"  {c.key}: {c.out_of_order} out-of-order block(s)")
                if c.timing_breaks:
                    lines.append(f"  {c.key}: {c.timing_breaks} timing break(s)")
        return lines

    def to_dict(self) -> dict:
        """JSON-ready report (for recording metadata and ``siloquake info --json``)."""
        return {
            key: {
                "sample_rate_hz": c.sample_rate_hz,
                "blocks": c.blocks,
                "samples": c.samples,
                "first_t0_ns": c.first_t0_ns,
                "end_ns": c.end_ns,
                "missing_blocks": c.missing_blocks,
                "gaps": [
                    {
                        "seq_before": g.seq_before,
                        "seq_after": g.seq_after,
                        "t_ns": g.t_ns,
                        "missing": g.missing,
                    }
                    for g in c.gaps
                ],
                "out_of_order": c.out_of_order,
                "duplicates": c.duplicates,
                "timing_breaks": c.timing_breaks,
                "restarts": c.restarts,
                "quality_blocks": dict(c.quality_blocks),
            }
            for key, c in self.channels.items()
        }
