"""The support monitor gives the same numbers whatever the chunks its input comes in.

Same recorded load cells, accelerometers and tray fed read by read (as the pipeline feeds them)
and a second of reads at a time (a batch): every output on the grid and every mass output must
be floating-point identical, so a read's blocks may be processed as one batch.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from agent.monitor.config import AgentConfig
from agent.monitor.pipeline import BinPipeline
from agent.monitor.residual import MonitorBlock
from drivers import wire
from drivers.layout import LOAD_CELL_IDS
from replay.mcap_reader import Recording
from replay.player import replay_run_info

REC = Path(__file__).resolve().parents[2] / "recordings" / "model-400_seed1.mcap"


def _reads(seconds: float = 12.0):
    """Per read index: (load-cell sum N, t0 s, mean EOM acceleration, its t0 s, tray, tray t0)."""
    rec = Recording(str(REC))
    run = replay_run_info([rec], "tlo1")
    pipe = BinPipeline(AgentConfig(), list(run.channels), start_ns=run.start_ns)
    by_read: dict[int, dict[str, wire.Block]] = defaultdict(dict)
    for m in rec.messages():
        if "/meta/" in m.key or not m.key.startswith("silo/tlo1/"):
            continue
        try:
            b = wire.decode_block(m.payload)
        except wire.WireError:
            continue
        if (b.t0_ns - run.start_ns) / 1e9 < seconds:
            by_read[round((b.t0_ns - run.start_ns) / 1e8)][b.channel_id] = b
    reads = []
    for idx in sorted(by_read):
        g = by_read[idx]
        if not all(c in g for c in (*LOAD_CELL_IDS, *pipe.eom_ids)):
            continue
        lc = np.sum([g[c].samples.astype(np.float64) for c in LOAD_CELL_IDS], axis=0)
        acc = np.mean([g[c].samples.astype(np.float64) for c in pipe.eom_ids], axis=0)
        t = pipe._t
        tray = g.get("TRAY")
        reads.append((lc, t(g["LC1"].t0_ns), acc, t(g[pipe.eom_ids[0]].t0_ns),
                      None if tray is None else tray.samples.astype(np.float64),
                      None if tray is None else t(tray.t0_ns)))  # fmt: skip
    return pipe, reads


def _run(pipe: BinPipeline, reads, per_call: int):
    mon = pipe._make_monitor(list(pipe.infos.values()))
    outs = []
    for i in range(0, len(reads), per_call):
        part = reads[i : i + per_call]
        trays = [(r[4], r[5]) for r in part if r[4] is not None]
        tray = np.concatenate([x for x, _ in trays]) if trays else None
        tray_t0 = trays[0][1] if trays else None
        lc = np.concatenate([r[0] for r in part])
        acc = np.concatenate([r[2] for r in part])
        if per_call == 1:  # as the pipeline: the load cells of a read, then its motion
            outs.append(mon.update(lc, part[0][1], np.empty(0), 0.0, tray, tray_t0))
            outs.append(mon.update(np.empty(0), 0.0, acc, part[0][3]))
        else:
            outs.append(mon.update(lc, part[0][1], acc, part[0][3], tray, tray_t0))
    return MonitorBlock.concat(outs)


def test_support_monitor_same_numbers_one_read_or_ten_at_a_time() -> None:
    pipe, reads = _reads()
    assert len(reads) >= 100
    one = _run(pipe, reads, 1)
    ten = _run(pipe, reads, 10)
    n = min(one.time_s.size, ten.time_s.size)
    assert n > 0.9 * one.time_s.size  # both cover the same data, up to the last read
    for name in MonitorBlock.__dataclass_fields__:
        if name == "mass_block":
            continue
        a, b = getattr(one, name)[:n], getattr(ten, name)[:n]
        assert np.array_equal(a, b, equal_nan=True), name
    ma, mb = one.mass_block, ten.mass_block
    assert ma.time_s.size > 100  # settled mass outputs exist (3.5 s latency)
    m = min(ma.time_s.size, mb.time_s.size)
    for name in ma.__dataclass_fields__:
        a, b = getattr(ma, name), getattr(mb, name)
        k = min(a.size, b.size)
        assert k >= min(m, a.size) - 10, name
        assert np.array_equal(a[:k], b[:k], equal_nan=True), name
    # the monitor moves: a real comparison, not of constants
    assert np.nanstd(one.acc_m_s2) > 0 and np.nanstd(ma.ore_mass_kg) > 1.0
