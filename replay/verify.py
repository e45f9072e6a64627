"""Verify an agent alert journal (or any recording holding alert records): the hash chain of
its records (``drivers.wire.verify_chain``) and, when the agent closed it, the record count
and head hash of its ``siloquake.journal_end`` record."""

from __future__ import annotations

from drivers import wire
from replay.mcap_reader import Recording

ALERT_KEYS = ["silo/*/agent/alert/event"]


def verify_journal(path: str) -> tuple[list[str], list[str]]:
    """(problems, notes) for the journal at ``path``; no problem means the chain is intact."""
    with Recording(path) as rec:
        if rec.recovery.status == "not-mcap":
            return [f"{path}: not an MCAP file"], []
        payloads = [bytes(m.payload) for m in rec.messages(keys=ALERT_KEYS, include_raw=False)]
        ends = rec.metadata_named(wire.JOURNAL_END)
        status = rec.recovery.summary_line()
    n, problems = wire.verify_chain(payloads)
    notes = [status, f"{n} alert record(s) checked"]
    if ends:
        end = ends[-1]
        head = wire.chain_hash(payloads[-1]).hex() if payloads else ""
        if end.get("records") != str(n) or end.get("head_sha256") != head:
            problems.append(
                f"the journal was closed after {end.get('records')} record(s) ending in "
                f"{end.get('head_sha256', '')[:16]}..., the file holds {n} ending in "
                f"{head[:16]}...: records removed or altered at the end"
            )
    else:
        notes.append("no journal end record (agent killed or still running): the last record "
                     "is checked only by the ones after it")  # fmt: skip
    return problems, notes
