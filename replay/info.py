"""What is in a recording: duration, channels, rates, message counts, gaps, metadata.

Works on complete and on truncated/damaged files: what was recovered and lost is the shared
:class:`replay.recovery.RecoveryReport` (the same account as ``repair``, ``replay``, ``analyze``
and ``export`` give). Agent records (alerts, data-quality, spectrum summaries) in a recording and
the agent's alert journal are decoded and summarised. Gaps are recomputed from the recovered
blocks' sequence numbers and timestamps, so they are reported even for a file whose recorder was
killed before it could write its own continuity report; the stored report, when there is one, is
shown beside it.
"""

from __future__ import annotations

import json

from drivers import wire
from drivers.continuity import ContinuityTracker
from replay import metadata as md
from replay.blocks import peek_block
from replay.keys import KeyFilter
from replay.mcap_reader import Recording
from replay.recovery import KIND_JOURNAL, build_report, format_report


def describe(path: str, keys: list[str] | None = None) -> dict:
    """JSON-ready description of one recording (one full pass over its messages), or of a
    Rerun ``.rrd`` file the agent wrote (:mod:`replay.rrd_info`)."""
    from replay.rrd_info import describe_rrd, is_rrd

    if is_rrd(path):
        return describe_rrd(path)
    with Recording(path) as rec:
        tracker = ContinuityTracker()
        per_key: dict[str, dict] = {}
        counts: dict[str, int] = {}
        records: dict[str, dict] = {}
        raw = undecodable = 0
        t_first = t_last = None
        acq_first = acq_last = None
        for m in rec.messages(keys=keys):
            counts[m.key] = counts.get(m.key, 0) + 1
            record_type = rec.record_type(m.channel_id)
            if record_type is not None:
                _observe_record(records, record_type, m)
                continue
            t_first = m.log_time_ns if t_first is None else min(t_first, m.log_time_ns)
            t_last = m.log_time_ns if t_last is None else max(t_last, m.log_time_ns)
            ch = per_key.get(m.key)
            if ch is None:
                ch = per_key[m.key] = {
                    "messages": 0,
                    "bytes": 0,
                    "samples": 0,
                    "quantity": "",
                    "unit": "",
                    "sample_rate_hz": None,
                    "dtype": "",
                    "first_t0_ns": None,
                    "last_end_ns": None,
                    "raw_messages": 0,
                }
            ch["messages"] += 1
            ch["bytes"] += len(m.payload)
            if m.raw:
                raw += 1
                ch["raw_messages"] += 1
                continue
            try:
                b = peek_block(m.payload)
            except wire.WireError:
                undecodable += 1
                continue
            tracker.observe(b)
            ch["samples"] += b.n
            ch["quantity"], ch["unit"], ch["sample_rate_hz"] = b.quantity, b.unit, b.sample_rate_hz
            ch["dtype"] = str(b.samples.dtype)
            ch["first_t0_ns"] = (
                b.t0_ns if ch["first_t0_ns"] is None else min(ch["first_t0_ns"], b.t0_ns)
            )
            ch["last_end_ns"] = (
                b.end_ns if ch["last_end_ns"] is None else max(ch["last_end_ns"], b.end_ns)
            )
            acq_first = b.t0_ns if acq_first is None else min(acq_first, b.t0_ns)
            acq_last = b.end_ns if acq_last is None else max(acq_last, b.end_ns)
        for key, ch in per_key.items():
            span = (ch["last_end_ns"] - ch["first_t0_ns"]) / 1e9 if ch["first_t0_ns"] else 0.0
            ch["acquired_s"] = span
            ch["measured_rate_hz"] = ch["samples"] / span if span > 0 else None
            c = tracker.channels.get(key)
            ch["missing_blocks"] = c.missing_blocks if c else 0
            ch["gaps"] = len(c.gaps) if c else 0
            ch["quality_blocks"] = dict(c.quality_blocks) if c else {}
        infos = rec.channel_infos()
        runs = rec.runs()
        recovery = build_report(rec, counts, tracker, accept=KeyFilter(keys) if keys else None)
        for r in records.values():
            r.pop("_alerts", None)
        report = {
            "file": path,
            "file_bytes": rec.size,
            "status": recovery.status,
            "kind": recovery.kind,
            "intact": recovery.intact,
            "recovery": recovery.to_dict(),
            "recovery_line": format_report(recovery, detail=False),
            "recovery_text": format_report(recovery, start_ns=rec.start_ns),
            "library": rec.header_library,
            "messages": rec.recovery.messages_read,
            "raw_messages": raw,
            "undecodable_messages": undecodable,
            "log_start_ns": t_first,
            "log_end_ns": t_last,
            "duration_s": (t_last - t_first) / 1e9 if t_first is not None else 0.0,
            "acquisition_start_ns": acq_first,
            "acquisition_end_ns": acq_last,
            "acquisition_s": (acq_last - acq_first) / 1e9 if acq_first is not None else 0.0,
            "channels": dict(sorted(per_key.items())),
            "agent_records": dict(sorted(records.items())),
            "channels_with_metadata": sorted(k for k in per_key if k in infos),
            "channels_without_metadata": sorted(k for k in per_key if k not in infos),
            "continuity_clean": all(c.clean for c in tracker.channels.values()),
            "continuity_summary": tracker.summary_lines(),
            "continuity": tracker.to_dict(),
            "stored_continuity": _stored(rec, md.CONTINUITY),
            "recording": next(iter(rec.metadata_named(md.RECORDING)), None),
            "recording_end": next(iter(rec.metadata_named(md.RECORDING_END)), None),
            "repair": next(iter(rec.metadata_named(md.REPAIR)), None),
            "runs": [
                {
                    "bin_id": r.bin_id,
                    "scenario": r.scenario,
                    "seed": r.seed,
                    "software_version": r.software_version,
                    "start_ns": r.start_ns,
                    "is_replay": r.is_replay,
                    "replay_source": r.replay_source,
                    "description": r.description,
                    "channels": len(r.channels),
                    "events": [
                        {
                            "kind": e.kind,
                            "t_start_s": e.t_start_s,
                            "t_end_s": e.t_end_s,
                            "detail": e.detail,
                        }
                        for e in r.events
                    ],
                }
                for r in runs
            ],
            "sensor_table": [
                {
                    "key": k,
                    "sensor_model": i.sensor_model,
                    "sensor_serial": i.sensor_serial,
                    "location": i.location,
                    "direction": i.direction,
                    "position_m": list(i.position_m),
                    "sensitivity": i.sensitivity,
                    "sensitivity_unit": i.sensitivity_unit,
                    "daq_module": i.daq_module,
                    "daq_slot": i.daq_slot,
                    "daq_channel": i.daq_channel,
                    "sample_rate_hz": i.sample_rate_hz,
                }
                for k, i in sorted(infos.items())
            ],
            "metadata_records": [name for name, _ in rec.metadata],
            "metadata_kinds": _counts([md.base_name(name) for name, _ in rec.metadata]),
        }
    return report


def _observe_record(records: dict[str, dict], record_type: str, m) -> None:
    """Count one agent record by type (and alerts by kind, severity and rule)."""
    name = record_type.rsplit(".", 1)[-1]
    r = records.setdefault(
        name,
        {"messages": 0, "undecodable": 0, "first_ns": None, "last_ns": None, "keys": []},
    )
    r["messages"] += 1
    if m.key not in r["keys"]:
        r["keys"].append(m.key)
    r["first_ns"] = m.log_time_ns if r["first_ns"] is None else min(r["first_ns"], m.log_time_ns)
    r["last_ns"] = m.log_time_ns if r["last_ns"] is None else max(r["last_ns"], m.log_time_ns)
    decode = wire.RECORD_DECODERS.get(record_type)
    if decode is None:
        return
    try:
        msg = decode(m.payload)
    except wire.WireError:
        r["undecodable"] += 1
        return
    if record_type == wire.ALERT_RECORD_TYPE:
        for field_name, value in (
            ("kinds", msg.kind),
            ("severities", msg.severity),
            ("rules", msg.rule),
        ):
            d = r.setdefault(field_name, {})
            d[value] = d.get(value, 0) + 1
        r.setdefault("_alerts", set()).add(msg.alert_id)
        r["alerts"] = len(r["_alerts"])


def _stored(rec: Recording, name: str) -> dict | None:
    data = next(iter(rec.metadata_named(name)), None)
    if data is None:
        return None
    out = {k: v for k, v in data.items() if k != "report_json"}
    return out


def format_text(d: dict) -> str:
    """Human-readable report of :func:`describe`."""
    if d.get("kind") == "rerun recording":
        from replay.rrd_info import format_rrd

        return format_rrd(d)
    state = "intact" if d["intact"] else d["status"]
    lines = [f"{d['file']}  ({d['file_bytes'] / 1e6:.2f} MB, {d['kind'] or 'file'}, {state})"]
    lines += [f"  {s}" for s in d["recovery_text"].splitlines()]
    lines.append(f"  written by: {d['library'] or '?'}")
    journal = d["kind"] == KIND_JOURNAL
    if not journal:
        lines.append(
            f"  duration: {d['duration_s']:.3f} s of log time, {d['acquisition_s']:.3f} s "
            f"of acquisition; {d['messages']} messages on {len(d['channels'])} channels"
        )
    for name, r in d["agent_records"].items():
        span = (r["last_ns"] - r["first_ns"]) / 1e9 if r["first_ns"] is not None else 0.0
        line = (
            f"  agent records: {r['messages']} {name} on {len(r['keys'])} key(s) over {span:.1f} s"
        )
        if "alerts" in r:
            kinds = ", ".join(f"{v} {k}" for k, v in sorted(r["kinds"].items()))
            line += f": {r['alerts']} alert(s) ({kinds})"
            rules = ", ".join(f"{k} x{v}" for k, v in sorted(r["rules"].items()))
            line += f"; rules {rules}"
        if r["undecodable"]:
            line += f"; {r['undecodable']} undecodable"
        lines.append(line)
    for r in d["runs"]:
        marker = f"  REPLAY of {r['replay_source']}" if r["is_replay"] else ""
        lines.append(
            f"  run: bin {r['bin_id']}, scenario {r['scenario'] or '?'}, seed "
            f"{r['seed']}, software {r['software_version']}, {r['channels']} channels, "
            f"{len(r['events'])} events{marker}"
        )
    if d["recording_end"]:
        lines.append(f"  recorder stopped: {d['recording_end'].get('reason', '?')}")
    elif journal:
        closed = "closed cleanly" if d["recovery"]["has_summary"] else "not closed (agent killed?)"
        lines.append(f"  the agent's alert journal ({closed}); no sample blocks by design")
    elif d["status"] != "complete" or d["recording"]:
        lines.append("  recorder did not stop cleanly (no recording_end record)")
    if d["repair"]:
        lines.append(
            f"  repaired from {d['repair'].get('source')} "
            f"({d['repair'].get('source_status')}, "
            f"{d['repair'].get('lost_bytes')} bytes lost"
            + (
                f", {d['repair']['blocks_lost']} block(s) lost"
                if d["repair"].get("blocks_lost")
                else ""
            )
            + ")"
        )
    if not d["channels"]:
        lines.append(f"  metadata records: {d['metadata_kinds']}")
        return "\n".join(lines)
    lines.append("")
    w = max([len(k) for k in d["channels"]] + [10])
    lines.append(
        f"  {'channel':<{w}}  {'quantity':>9} {'rate Hz':>8} {'meas. Hz':>9} "
        f"{'blocks':>7} {'samples':>9} {'lost':>5}  flags"
    )
    for key, ch in d["channels"].items():
        rate = f"{ch['sample_rate_hz']:.6g}" if ch["sample_rate_hz"] else "-"
        meas = f"{ch['measured_rate_hz']:.6g}" if ch["measured_rate_hz"] else "-"
        flags = ",".join(f"{k}:{v}" for k, v in ch["quality_blocks"].items())
        if ch["raw_messages"]:
            flags += f" raw:{ch['raw_messages']}"
        lines.append(
            f"  {key:<{w}}  {ch['quantity'] or '?':>9} {rate:>8} {meas:>9} "
            f"{ch['messages']:>7} {ch['samples']:>9} {ch['missing_blocks']:>5}  "
            f"{flags}"
        )
    lines.append("")
    lines.append("  continuity (recomputed from the blocks):")
    lines += [f"    {s}" for s in d["continuity_summary"]]
    if d["stored_continuity"]:
        lines.append("  continuity (stored by the recorder):")
        lines += [f"    {s}" for s in d["stored_continuity"].get("summary", "").splitlines()]
    if d["channels_without_metadata"]:
        lines.append(
            f"  {len(d['channels_without_metadata'])} channel(s) without channel "
            "metadata: " + ", ".join(d["channels_without_metadata"][:5])
        )
    lines.append(f"  metadata records: {d['metadata_kinds']}")
    return "\n".join(lines)


def _counts(names: list[str]) -> str:
    out: dict[str, int] = {}
    for n in names:
        out[n] = out.get(n, 0) + 1
    return ", ".join(f"{n} x{c}" if c > 1 else n for n, c in out.items()) or "none"


def to_json(reports: list[dict]) -> str:
    return json.dumps(
        reports[0] if len(reports) == 1 else reports, indent=2, sort_keys=False, default=str
    )
