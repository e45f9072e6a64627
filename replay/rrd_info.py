"""What is in a Rerun ``.rrd`` file the agent wrote (``siloquake agent --rrd``, ``demo``).

Read with Rerun's own reader (``rerun.chunk.RrdReader``): recordings and blueprints, entities
with their rows, timelines, and the time span of the ``time`` timeline (acquisition time). A file
Rerun cannot read (typically cut short by a killed agent: Rerun's reader needs every frame
whole) is reported with Rerun's message instead of raising.
"""

from __future__ import annotations

import os
import warnings

RRD_MAGIC = b"RRF2"


def is_rrd(path: str) -> bool:
    """True for a file that starts with Rerun's RRD magic bytes."""
    try:
        with open(path, "rb") as f:
            return f.read(4) == RRD_MAGIC
    except OSError:
        return False


def describe_rrd(path: str) -> dict:
    """JSON-ready description of one ``.rrd`` file (``status``: ``readable`` / ``unreadable``)."""
    out: dict = {
        "file": path,
        "file_bytes": os.path.getsize(path),
        "kind": "rerun recording",
        "status": "readable",
        "intact": True,
        "problems": [],
        "recordings": [],
        "blueprints": 0,
        "entities": {},
        "timelines": [],
        "time_span_s": None,
    }
    try:
        import rerun as rr

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            reader = rr.chunk.RrdReader(path)
            out["recordings"] = [
                {"application_id": s.application_id, "recording_id": s.recording_id}
                for s in reader.recordings()
            ]
            out["blueprints"] = len(reader.blueprints())
            timelines: set[str] = set()
            t_lo = t_hi = None
            for c in reader.stream():
                e = out["entities"].setdefault(c.entity_path, {"chunks": 0, "rows": 0})
                e["chunks"] += 1
                e["rows"] += int(c.num_rows)
                timelines.update(c.timeline_names)
                if not c.is_static and "time" in c.timeline_names and c.num_rows:
                    t = c.to_record_batch().column("time").cast("int64").to_numpy()
                    lo, hi = int(t.min()), int(t.max())
                    t_lo = lo if t_lo is None else min(t_lo, lo)
                    t_hi = hi if t_hi is None else max(t_hi, hi)
        out["problems"] += [str(w.message) for w in caught]
        out["timelines"] = sorted(timelines)
        if t_lo is not None:
            out["time_span_s"] = (t_hi - t_lo) / 1e9
    except Exception as exc:  # noqa: BLE001 - Rerun's reader raises RuntimeError on a cut file
        out["status"], out["intact"] = "unreadable", False
        out["problems"].append(f"{type(exc).__name__}: {exc}")
    return out


def format_rrd(d: dict) -> str:
    """Readable form of :func:`describe_rrd`."""
    lines = [f"{d['file']}  ({d['file_bytes'] / 1e6:.2f} MB, rerun recording, {d['status']})"]
    if d["status"] != "readable":
        lines.append("  Rerun cannot read it (an agent killed while writing leaves a cut file):")
    lines += [f"    - {p}" for p in d["problems"][:3]]
    if d["status"] != "readable":
        return "\n".join(lines)
    for r in d["recordings"]:
        lines.append(f"  recording {r['recording_id']} of application {r['application_id']}")
    span = f", {d['time_span_s']:.3f} s on the time timeline" if d["time_span_s"] else ""
    rows = sum(e["rows"] for e in d["entities"].values())
    lines.append(
        f"  {len(d['entities'])} entities, {rows} rows, {d['blueprints']} blueprint(s), "
        f"timelines {', '.join(d['timelines']) or 'none'}{span}"
    )
    groups: dict[str, int] = {}
    for path in d["entities"]:
        top = "/" + path.strip("/").split("/")[0]
        groups[top] = groups.get(top, 0) + 1
    lines.append("  " + ", ".join(f"{g} ({n})" for g, n in sorted(groups.items())))
    lines.append("  open it with: rerun " + d["file"])
    return "\n".join(lines)
