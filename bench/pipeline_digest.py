"""Digest of everything the offline agent computes on a recording, to show a speed-up changes
no result.

The agent runs on the recording as ``siloquake agent --from-recording`` does (admission, the
pipeline, HHT on, no journal) and everything its steps carry is hashed: each series (name,
quantity, start, rate, values), level (with its channel), spectrum (all fields but its wall time
``compute_s``), alert and data-quality change, floats by their bits, plus the ``--json`` line of
every alert. Each kind is one stream in the order the steps give it, whatever steps it came in
(a step per block, or per read since ``BinPipeline.ingest_many``), and the digest is the
SHA-256 of the five streams' digests. Two trees give the same digest only if every one of these
values is bit-identical and in the same order. Also printed: the CPU time
of the run (``processing_s``, as the ``--json`` summary, less the hashing), a noisy figure on
a shared machine.
Without ``--recording``, the 60 s 16-channel ``model-400-quake`` replay of ``bench/agent_rtf.py``
is made first (seed 1).

    python bench/pipeline_digest.py [--recording run.mcap] [--duration 60]

Last line: JSON with ``digest``, ``steps``, ``alerts`` and ``processing_s``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import struct
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.monitor.config import AgentConfig
from agent.service.offline import alert_json, run_recordings
from replay.mcap_reader import Recording

SKIPPED_FIELDS = {"compute_s"}  # wall time: differs run to run


def feed(h, value) -> None:
    """Hash ``value`` exactly (floats by their bits, arrays by dtype, shape and bytes)."""
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        h.update(f"a{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif isinstance(value, bool | np.bool_):
        h.update(b"T" if value else b"F")
    elif isinstance(value, float | np.floating):
        h.update(b"f" + struct.pack("<d", float(value)))
    elif isinstance(value, int | np.integer):
        h.update(b"i" + str(int(value)).encode())
    elif isinstance(value, str):
        h.update(b"s" + value.encode() + b"\0")
    elif isinstance(value, dict):
        h.update(b"d%d" % len(value))
        for k in sorted(value):
            feed(h, k)
            feed(h, value[k])
    elif isinstance(value, list | tuple):
        h.update(b"l%d" % len(value))
        for v in value:
            feed(h, v)
    elif dataclasses.is_dataclass(value):
        h.update(type(value).__name__.encode())
        for f in dataclasses.fields(value):
            if f.name not in SKIPPED_FIELDS:
                feed(h, getattr(value, f.name))
    elif value is None:
        h.update(b"N")
    else:  # enums (alert severity) and anything else with a stable repr
        h.update(b"r" + repr(value).encode())


def digest(recording: str, hht: bool = True) -> dict:
    config = AgentConfig()
    kinds = ("series", "levels", "spectra", "alerts", "quality")
    hs = {k: hashlib.sha256() for k in kinds}
    counts = {"steps": 0, "alerts": 0}
    hashing_s = [0.0]

    def on_step(run, step) -> None:
        t = time.process_time()
        counts["steps"] += 1
        counts["alerts"] += len(step.alerts)
        for item in step.series:
            feed(hs["series"], item)
        for item in step.levels.items():
            feed(hs["levels"], item)
        for item in step.spectra:
            feed(hs["spectra"], item)
        for e in step.alerts:
            feed(hs["alerts"], e)
            hs["alerts"].update(json.dumps(alert_json(run.index, run.start_ns, e, config)).encode())
        for item in step.quality:
            feed(hs["quality"], item)
        hashing_s[0] += time.process_time() - t

    with Recording(recording) as rec:
        result = run_recordings(
            [rec], config.bin.id, config, hht=hht, on_step=on_step, bin_source="drivers"
        )
    h = hashlib.sha256()
    for k in kinds:
        h.update(k.encode() + hs[k].digest())
    return {
        "digest": h.hexdigest(),
        **counts,
        "blocks": result.blocks,
        "processing_s": round(sum(r.summary.processing_s for r in result.runs) - hashing_s[0], 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--recording", help="an MCAP recording (default: make the 60 s replay)")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenario", default="model-400-quake")
    ap.add_argument("--no-hht", action="store_true")
    args = ap.parse_args()
    path = args.recording
    if path is None:
        from replay.recorder import record_from_sim

        path = str(Path(tempfile.mkdtemp(prefix="siloquake-digest-")) / "run.mcap")
        record_from_sim(path, args.scenario, 1, args.duration)
    out = digest(path, hht=not args.no_hht)
    print(f"{out['steps']} steps, {out['alerts']} alert transitions, {out['blocks']} blocks")
    print(f"CPU of the run: {out['processing_s']:.2f} s")
    print(f"SHA-256: {out['digest']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
