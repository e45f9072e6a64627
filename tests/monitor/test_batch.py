"""BinPipeline.ingest_many: a batch of blocks gives what ingest of each block in turn gives."""

from __future__ import annotations

import hashlib
import math
import pickle
import random

import numpy as np

from agent.monitor.config import AgentConfig
from agent.monitor.levels import LevelTracker, update_many
from agent.monitor.modes import ModeBandBank, ModeBandLevels, update_levels_many
from agent.monitor.pipeline import BinPipeline, Step
from bench.pipeline_digest import feed
from drivers import wire
from drivers.sim_drivers import SimulatedDrivers

START_NS = 1_700_000_000_000_000_000


def _streams(steps: list[Step]) -> dict[str, str]:
    """Everything the steps carry, each kind as one stream in step order, hashed as
    bench/pipeline_digest.py does (floats by their bits, the spectra without their wall time):
    equal only if bit-identical and in the same order."""
    kinds = ("series", "levels", "spectra", "alerts", "quality", "accel")
    hs = {k: hashlib.sha256() for k in kinds}
    for s in steps:
        accel = [(b.key, b.seq) for b in s.accel]
        parts = (s.series, s.levels.items(), s.spectra, s.alerts, s.quality, accel)
        for kind, items in zip(kinds, parts, strict=True):
            for item in items:
                feed(hs[kind], item)
    return {k: h.hexdigest() for k, h in hs.items()}


def _faulty_reads(duration_s: float) -> list[list[wire.Block]]:
    """The quake scenario's reads, shuffled within each read (Zenoh orders per key only),
    with faults: an accelerometer NaN for 1 s, one of its reads lost, a duplicated load-cell
    block and a vertical channel's block a read late (out of order)."""
    drivers = SimulatedDrivers("model-400-quake", seed=2, start_ns=START_NS)
    rng = random.Random(3)
    reads, late = [], None
    for i, batch in enumerate(drivers.blocks(duration_s)):
        read = [b for b in batch if b.source != "truth"]
        for b in read:
            if b.channel_id == read[0].channel_id and 60 <= i < 70:
                b.samples = np.full_like(b.samples, np.nan)
        if i == 80:
            read = read[1:]  # a read lost
        if i == 90:
            read.append(next(b for b in read if b.channel_id == "LC2"))
        if i == 100:
            late = read.pop(-1)
        if i == 101:
            read.append(late)
        rng.shuffle(read)
        reads.append(read)
    return reads


def _run(reads: list[list[wire.Block]], batches: list[list[wire.Block]] | None) -> list[Step]:
    infos = SimulatedDrivers("model-400-quake", seed=2, start_ns=START_NS).channel_infos()
    pipe = BinPipeline(AgentConfig(), infos, start_ns=START_NS, hht=True)
    if batches is None:
        return [pipe.ingest(b) for read in reads for b in read]
    return [pipe.ingest_many(batch) for batch in batches]


def test_batches_give_what_blocks_give_bit_for_bit():
    reads = _faulty_reads(16.0)
    one_by_one = _streams(_run(reads, None))
    # by read, and cut anywhere (a batch across reads, a channel twice in one batch)
    blocks = [b for read in reads for b in read]
    rng = random.Random(5)
    cuts = sorted(rng.sample(range(1, len(blocks)), len(blocks) // 15))
    anywhere = [blocks[i:j] for i, j in zip([0, *cuts], [*cuts, len(blocks)], strict=True)]
    for batches in (reads, anywhere):
        batched = _streams(_run(reads, batches))
        for kind, stream in one_by_one.items():
            # a step's levels are each channel's latest: with a channel twice in a batch, the
            # earlier of its levels is not in the step (the runtime's batches are reads)
            if kind != "levels" or batches is reads:
                assert batched[kind] == stream, kind
    # the run did hold what is compared: alerts, quality changes, spectra
    steps = _run(reads, reads)
    assert any(s.alerts for s in steps) and any(s.spectra for s in steps)
    states = {q.state for s in steps for q in s.quality}
    assert "fault" in states and "gap" in states


def test_update_many_is_update_of_each_tracker():
    rng = np.random.default_rng(1)
    alone = [LevelTracker(2048.0, 3.0, 0.2, din_part="structure_horizontal") for _ in range(4)]
    first = LevelTracker(2048.0, 3.0, 0.2, din_part="structure_horizontal")
    banked = [first] + [
        LevelTracker(2048.0, 3.0, 0.2, din_part="structure_horizontal", bank=first._bank)
        for _ in range(3)
    ]
    for k in range(120):
        n = 204 + k % 2
        xs = [rng.normal(scale=0.01 * (c + 1), size=n).astype(np.float32) for c in range(4)]
        if k == 40:
            xs[1][7] = np.nan  # that tracker resets, the others go on
        cont = [not (k == 70 and c == 2) for c in range(4)]
        expected = [t.update(0.1 * k, x, c) for t, x, c in zip(alone, xs, cont, strict=True)]
        got = update_many(banked, [0.1 * k] * 4, xs, cont)
        assert [pickle.dumps(lv) for lv in got] == [pickle.dumps(lv) for lv in expected], k
    assert all(lv.valid for lv in got)


def test_update_levels_many_is_update_levels_of_each_tracker():
    rng = np.random.default_rng(2)
    ratios = [(1.4, 1.25), (1.3,), (1.4, 1.25)]
    alone = [ModeBandLevels(2048.0, 0.2, r) for r in ratios]
    bank = ModeBandBank(2048.0, round(0.2 * 2048.0))
    banked = [ModeBandLevels(2048.0, 0.2, r, bank) for r in ratios]
    for k in range(80):
        n = 204 + k % 2
        xs = [rng.normal(scale=0.01 * (c + 1), size=n) for c in range(3)]
        if k == 30:
            xs[0][3] = np.inf  # that tracker resets, the others go on
        f = 10.0 + 0.05 * k if k != 50 else math.nan  # a frequency unknown for one block
        freqs = [[f, 0.4 * f], [0.4 * f], [f, 0.4 * f]]
        cont = [not (k == 60 and c == 1) for c in range(3)]
        expected = [t.update_levels(x, fr, c) for t, x, fr, c in zip(alone, xs, freqs, cont,
                                                                      strict=True)]  # fmt: skip
        got = update_levels_many(banked, xs, freqs, cont)
        assert np.array_equal(np.concatenate(got), np.concatenate(expected), equal_nan=True), k
    assert all(math.isfinite(v) for v in np.concatenate(got))
