"""One truth about damaged files: info, repair, replay and analyze give the same account.

Real MCAP files (the sample recording, an alert journal written by the agent's own journal
writer) are damaged as disks and crashes damage them: one byte flipped inside one chunk (its
CRC-32 fails, footer and summary intact), a cut in the middle, a cut so early that no chunk
survives. The expected losses come from the official ``mcap`` reader's chunk index of the
undamaged file, not from our reader.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from agent.cli import main
from agent.service.resume import open_journal
from drivers import wire
from drivers.transport import free_port
from replay import metadata as md
from replay.mcap_reader import Recording
from replay.recovery import check, format_report, scan

SAMPLE = Path(__file__).resolve().parents[2] / "recordings" / "model-400_seed1.mcap"
ACCEL = "silo/tlo1/ni/accel/SN44328"


def _chunk_contents(data: bytes, index: int) -> tuple[int, int, dict[str, int]]:
    """(start, length, messages per topic) of chunk ``index`` (file order), official reader."""
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[index]
    body = data[ci.chunk_start_offset + 9 : ci.chunk_start_offset + ci.chunk_length]
    per: dict[str, int] = {}
    for r in breakup_chunk(Chunk.read(ReadDataStream(io.BytesIO(body))), validate_crc=True):
        if isinstance(r, Message):
            per[topics[r.channel_id]] = per.get(topics[r.channel_id], 0) + 1
    return ci.chunk_start_offset, ci.chunk_length, per


@pytest.fixture(scope="module")
def bad_crc(tmp_path_factory):
    """The sample recording with one byte flipped in the data of its 11th chunk."""
    data = SAMPLE.read_bytes()
    start, length, per = _chunk_contents(data, 10)
    damaged = bytearray(data)
    damaged[start + length - 100] ^= 0xFF
    path = tmp_path_factory.mktemp("recovery") / "bad_crc.mcap"
    path.write_bytes(bytes(damaged))
    return path, per, length


def test_info_and_the_report_count_what_one_bad_chunk_lost(bad_crc, capsys) -> None:
    path, per, length = bad_crc
    assert main(["info", str(path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    rec = d["recovery"]
    assert d["status"] == "damaged" and not d["intact"] and rec["data_lost"]
    assert [b["size_bytes"] for b in rec["bad_chunks"]] == [length]
    assert "CRC" in rec["bad_chunks"][0]["reason"]
    assert rec["lost_bytes"] == length
    assert rec["messages_lost"] == sum(per.values()) == rec["blocks_lost"]
    assert {k: v["lost"] for k, v in rec["channels_with_losses"].items()} == per
    # the channel table agrees with the report: every block lost is a gap in its channel
    for key, n in per.items():
        assert d["channels"][key]["missing_blocks"] == n
    assert main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "damaged" in text.splitlines()[0] and "all data intact" not in text
    assert f"{sum(per.values())} of {rec['messages_listed']} messages lost" in text
    assert "1 bad chunk" in text


def test_repair_salvages_a_file_with_a_bad_chunk_and_says_what_was_lost(
    bad_crc, tmp_path, capsys
) -> None:
    path, per, _ = bad_crc
    out = tmp_path / "fixed.mcap"
    assert main(["repair", str(path), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"{sum(per.values())} message(s) could not be salvaged" in text
    with open(out, "rb") as f:
        reader = make_reader(f)
        n = sum(1 for _ in reader.iter_messages(log_time_order=False))
        stats = reader.get_summary().statistics
    with open(SAMPLE, "rb") as f:
        total = make_reader(f).get_summary().statistics.message_count
    assert n == stats.message_count == total - sum(per.values())
    with Recording(str(out)) as r:
        rep = r.metadata_named(md.REPAIR)[0]
        assert check(r) is None  # the repaired file itself is intact
    assert rep["source_status"] == "damaged" and int(rep["blocks_lost"]) == sum(per.values())
    assert json.loads(rep["blocks_lost_per_channel"]) == per
    # an intact file is still refused, and says why
    assert main(["repair", str(SAMPLE), "-o", str(tmp_path / "x.mcap")]) == 2
    assert "is intact" in capsys.readouterr().err


def test_replay_warns_about_the_bad_chunk_and_exits_1(bad_crc, capsys) -> None:
    path, per, _ = bad_crc
    ep = f"tcp/127.0.0.1:{free_port()}"
    code = main(
        ["replay", str(path), "--speed", "max", "--wait-subscriber", "0", "--listen", ep,
         "--keys", ACCEL, "--no-progress"]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1
    with Recording(str(path)) as r:
        expected = format_report(scan(r), start_ns=r.start_ns)
    assert expected.splitlines()[0] in err  # the same account as info gives
    assert "had lost data" in err and f"{sum(per.values())} messages" in err


def test_analyze_warns_notes_and_exits_1_on_a_damaged_file(bad_crc, tmp_path, capsys) -> None:
    path, per, _ = bad_crc
    out = tmp_path / "an"
    code = main(["analyze", str(path), "-o", str(out), "--keys", ACCEL, "--no-plots"])
    err = capsys.readouterr().err
    assert code == 1
    assert "damaged" in err and "1 bad chunk" in err
    assert f"{ACCEL}: {per[ACCEL]} lost" in err
    notes = (out / "runs.csv").read_text()
    assert f"damaged file: {per[ACCEL]} accelerometer block(s) lost" in notes


def test_export_warns_exits_1_and_marks_the_lost_blocks_nan(bad_crc, tmp_path, capsys) -> None:
    path, per, _ = bad_crc
    out = tmp_path / "a.csv"
    assert main(["export", str(path), "--format", "csv", "-o", str(out), "--keys", ACCEL,
                 "--json"]) == 1  # fmt: skip
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert "warning" in captured.err and "1 bad chunk" in captured.err
    assert summary["recovery"]["channels_with_losses"][ACCEL]["lost"] == per[ACCEL]
    # the lost blocks (205 samples each) are NaN rows inside the export
    assert summary["outputs"][0]["nan_samples"] == [205 * per[ACCEL]]


def test_a_file_cut_before_its_first_chunk_is_nothing_recoverable(tmp_path, capsys) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SAMPLE.read_bytes()[:60_000])
    assert main(["analyze", str(cut), "-o", str(tmp_path / "o"), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert "nothing recoverable" in err and "no accelerometer channels" not in err
    assert main(["info", str(cut), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["status"] == "truncated" and d["recovery"]["messages_recovered"] == 0
    assert d["recovery"]["messages_lost"] is None  # no summary: unknown, not zero


def _journal(path: Path, n: int) -> None:
    writer = open_journal(path, [])
    t0 = 1_704_067_200_000_000_000
    for i in range(n):
        payload = wire.encode_record(
            wire.AlertRecordMsg(
                bin_id="tlo1", t_ns=t0 + i * 10**9, kind=("raised", "updated", "cleared")[i % 3],
                rule="quake_rms", severity="alarm", alert_id=i // 3 + 1, onset_ns=t0,
                value_names=["rms"], values=[1.0], channels=[ACCEL], message="test",
            )
        )  # fmt: skip
        writer.write_record(wire.alert_key("tlo1"), payload, t0 + i * 10**9, wire.ALERT_RECORD_TYPE)
    writer.close()


def test_info_describes_an_alert_journal_closed_or_killed(tmp_path, capsys) -> None:
    path = tmp_path / "alerts.mcap"
    _journal(path, 36)
    assert main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "alert journal" in text and "intact" in text
    assert "36 AlertRecord" in text and "12 alert(s) (12 cleared, 12 raised, 12 updated)" in text
    assert "did not stop cleanly" not in text and "no blocks received" not in text
    # an agent killed after its 36th record: the journal ends right after a durable chunk
    with Recording(str(path)) as r:
        last_chunk_end = max(c.end for c in r.chunks)
    killed = tmp_path / "killed_alerts.mcap"
    killed.write_bytes(path.read_bytes()[:last_chunk_end])
    assert main(["info", str(killed), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["kind"] == "alert journal" and d["status"] == "truncated"
    assert d["agent_records"]["AlertRecord"]["messages"] == 36
    assert not d["recovery"]["data_lost"]
    # repair keeps the records' schema, so the standard reader still decodes them
    fixed = tmp_path / "fixed_alerts.mcap"
    assert main(["repair", str(killed), "-o", str(fixed)]) == 0
    capsys.readouterr()
    with open(fixed, "rb") as f:
        schemas = {s.name for s, _c, _m in make_reader(f).iter_messages()}
    assert schemas == {wire.ALERT_RECORD_TYPE}


def test_sample_recordings_are_intact(tmp_path) -> None:
    copy = tmp_path / SAMPLE.name
    shutil.copy(SAMPLE, copy)
    with Recording(str(copy)) as r:
        assert check(r) is None
        assert "intact recording" in format_report(scan(r))


def test_info_describes_a_rerun_file_and_a_cut_one(tmp_path, capsys) -> None:
    import numpy as np
    import rerun as rr

    path = tmp_path / "agent.rrd"
    rec = rr.RecordingStream("siloquake", recording_id="info-test")
    rec.save(str(path))
    for i in range(50):
        rec.set_time("time", timestamp=np.datetime64(1_704_067_200_000_000_000 + i * 10**8, "ns"))
        rec.log("/mass/ore_mass", rr.Scalars(float(i)))
    rec.flush()
    rec.disconnect()
    assert main(["info", str(path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["kind"] == "rerun recording" and d["status"] == "readable"
    assert d["entities"]["/mass/ore_mass"]["rows"] == 50
    assert d["time_span_s"] == pytest.approx(4.9)
    assert d["recordings"] == [{"application_id": "siloquake", "recording_id": "info-test"}]
    cut = tmp_path / "killed.rrd"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size - 100])
    assert main(["info", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "unreadable" in text and "Rerun cannot read it" in text
