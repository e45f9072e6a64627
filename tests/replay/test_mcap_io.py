"""MCAP writer, reader, salvage and repair on hand-made blocks (no simulator, no network).

References are independent of our reader: the official ``mcap`` reader (indexed, and its
non-seeking salvage mode), ``mcap-protobuf-support``'s decoder in a process that cannot import
siloquake, ``zenoh.KeyExpr`` for key matching, and the blocks we wrote ourselves.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from agent.cli import main
from drivers import wire
from replay import metadata as md
from replay.blocks import peek_block
from replay.keys import KeyExprError, KeyFilter, matches
from replay.mcap_reader import Recording, read_all
from replay.mcap_writer import RecordingError, RecordingWriter
from replay.repair import RepairError, repair

T0 = 1_704_067_200_000_000_000


def make_blocks(steps: int, n: int = 205, channels: int = 3, seed: int = 0) -> list[wire.Block]:
    rng = np.random.default_rng(seed)
    out = []
    for s in range(steps):
        for c in range(channels):
            out.append(
                wire.Block(
                    "tlo1",
                    "ni",
                    "NI9234-1",
                    f"SN4432{c}",
                    "accel",
                    2048.0,
                    wire.sample_time_ns(T0, s * n, 2048.0),
                    s,
                    rng.standard_normal(n).astype(np.float32),
                    first_sample_index=s * n,
                    quality=wire.SATURATED if (s, c) == (2, 1) else 0,
                )
            )
        out.append(
            wire.Block(
                "tlo1",
                "hbm",
                "MX840A-1",
                "LC1",
                "force",
                2400.0,
                wire.sample_time_ns(T0, s * 240, 2400.0),
                s,
                rng.standard_normal(240) * 1e3,
                first_sample_index=s * 240,
            )
        )
    return out


def infos() -> list[wire.ChannelInfo]:
    out = [
        wire.ChannelInfo(
            "tlo1",
            "ni",
            "NI9234-1",
            f"SN4432{c}",
            "accel",
            2048.0,
            sensor_model="PCB 393B04",
            sensor_serial=f"SN4432{c}",
            location="hopper",
            position_m=(1.0, 2.0, 3.5),
            direction="z",
            sensitivity=0.102,
            sensitivity_unit="V/(m/s^2)",
            range_min=-49.0,
            range_max=49.0,
            daq_module="NI-9234",
            daq_slot=1,
            daq_channel=c,
            highpass_corners_hz=(0.5,),
            noise_rms=3e-5,
        )
        for c in range(3)
    ]
    out.append(
        wire.ChannelInfo(
            "tlo1", "hbm", "MX840A-1", "LC1", "force", 2400.0, sensor_model="HBM RSCC3/5T"
        )
    )
    return out


def run_info() -> wire.RunInfo:
    return wire.RunInfo(
        "tlo1",
        scenario="hand-made",
        seed=42,
        start_ns=T0,
        description="test blocks",
        channels=infos(),
        events=[wire.Event("gate_open", 0.5, 2.0, "wagon 1"), wire.Event("alarm", 1.0)],
    )


def write_file(blocks, target=None, *, raw_every: int = 0, **kw) -> bytes | None:
    """Record ``blocks`` (log time = t0 + 1 ms); every ``raw_every``-th also a raw payload."""
    buf = io.BytesIO() if target is None else target
    kw.setdefault("flush_every_s", None)
    w = RecordingWriter(buf, **kw)
    w.add_run(run_info())
    for info in infos():
        w.add_channel_info(info)
    for i, b in enumerate(blocks):
        p = wire.encode_block(b)
        w.write(b.key, p, b.t0_ns + 1_000_000, b.t0_ns, b.seq, peek_block(p))
        if raw_every and i % raw_every == 0:
            w.write("silo/tlo1/agent/note/X", b"not a block %d" % i, b.t0_ns + 2_000_000, 0)
    w.close([(md.CONTINUITY, {"summary": "test"})])
    return buf.getvalue() if target is None else None


# ---------------------------------------------------------------------- round trip / interop
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_messages_round_trip_bit_exact_and_agree_with_official_reader(compression):
    blocks = make_blocks(40)
    data = write_file(blocks, compression=compression, chunk_size=16 * 1024, raw_every=7)
    msgs, rec = read_all(data)
    assert rec.status == "complete" and rec.problems == []
    blocks_out = [m for m in msgs if not m.raw]
    assert [m.payload for m in blocks_out] == [wire.encode_block(b) for b in blocks]
    assert [m.key for m in blocks_out] == [b.key for b in blocks]
    assert [m.publish_time_ns for m in blocks_out] == [b.t0_ns for b in blocks]
    assert [m.log_time_ns for m in blocks_out] == [b.t0_ns + 1_000_000 for b in blocks]
    assert [m.sequence for m in blocks_out] == [b.seq for b in blocks]
    assert sum(m.raw for m in msgs) == len(range(0, len(blocks), 7))
    official = list(make_reader(io.BytesIO(data)).iter_messages(log_time_order=False))
    assert [(c.topic, m.data, m.log_time, m.publish_time) for _s, c, m in official] == [
        (m.key, m.payload, m.log_time_ns, m.publish_time_ns) for m in msgs
    ]
    assert rec.summary_message_count == len(msgs)


def test_metadata_records_give_back_run_context_and_sensor_table_exactly():
    data = write_file(make_blocks(3))
    with Recording(data) as rec:
        runs = rec.runs()
        assert runs == [run_info()]
        assert rec.channel_infos() == {i.key: i for i in infos()}
        ch = rec.metadata_named(md.CHANNEL)[0]
        # readable fields for people and tools beside the exact protobuf
        assert ch["sensor_serial"] == "SN44320" and ch["range_max"] == "49.0"
        assert json.loads(ch["position_m"]) == [1.0, 2.0, 3.5]
        assert rec.metadata_named(md.RUN)[0]["scenario"] == "hand-made"
    lc = wire.ChannelInfo("tlo1", "hbm", "MX840A-1", "LC9", "force", 2400.0)
    assert lc.range_max == float("inf")
    assert md.channel_from_metadata(md.channel_to_metadata(lc)) == lc


INTEROP = r"""
import importlib.abc, json, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("drivers", "agent", "replay", "siloquake"):
            raise ImportError("siloquake must not be imported here: " + name)
sys.meta_path.insert(0, Block())
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
out = {"topics": {}, "metadata": []}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
        t = out["topics"].setdefault(channel.topic, {"n": 0, "seq": [], "t0": [], "sum": 0.0,
                                                     "samples": 0, "schema": schema.name,
                                                     "unit": decoded.unit})
        t["n"] += 1
        t["seq"].append(decoded.seq)
        t["t0"].append(decoded.t0_ns)
        values = list(decoded.samples_f32) or list(decoded.samples_f64)
        t["samples"] += len(values)
        t["sum"] += sum(values)
    for m in reader.iter_metadata():
        out["metadata"].append(m.name)
    out["messages"] = reader.get_summary().statistics.message_count
print(json.dumps(out))
assert not [m for m in sys.modules if m.split(".")[0] in ("drivers", "agent", "replay")]
"""


def test_official_mcap_reader_with_protobuf_decoder_reads_it_without_siloquake(tmp_path):
    blocks = make_blocks(12)
    path = tmp_path / "interop.mcap"
    write_file(blocks, str(path))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    proc = subprocess.run(
        [sys.executable, "-I", "-c", INTEROP, str(path)],
        capture_output=True,
        text=True,
        cwd=str(tmp_path),
        env=env,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["messages"] == len(blocks)
    by_key: dict[str, list[wire.Block]] = {}
    for b in blocks:
        by_key.setdefault(b.key, []).append(b)
    assert set(got["topics"]) == set(by_key)
    for key, bl in by_key.items():
        t = got["topics"][key]
        assert t["schema"] == wire.SAMPLE_BLOCK_TYPE and t["unit"] == bl[0].unit
        assert t["seq"] == [b.seq for b in bl] and t["t0"] == [b.t0_ns for b in bl]
        assert t["samples"] == sum(b.n for b in bl)
        assert t["sum"] == pytest.approx(
            sum(float(b.samples.astype(np.float64).sum()) for b in bl), rel=1e-9, abs=1e-6
        )
    assert sorted(n for n in got["metadata"] if n.startswith(md.CHANNEL + "/")) == sorted(
        f"{md.CHANNEL}/{i.key}" for i in infos()
    )
    assert f"{md.RUN}/tlo1" in got["metadata"] and len(set(got["metadata"])) == len(got["metadata"])


# ---------------------------------------------------------------------- crash safety
def _chunk_ends(data: bytes) -> list[tuple[int, int, int]]:
    """(end offset, messages, start offset) of every chunk, from the official reader's index."""
    summary = make_reader(io.BytesIO(data)).get_summary()
    out = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        body = data[ci.chunk_start_offset + 9 : ci.chunk_start_offset + ci.chunk_length]
        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
        recs = breakup_chunk(chunk, validate_crc=True)
        out.append(
            (
                ci.chunk_start_offset + ci.chunk_length,
                sum(isinstance(r, Message) for r in recs),
                ci.chunk_start_offset,
            )
        )
    return out


def test_truncation_at_every_byte_of_the_last_64_kib_never_crashes_and_keeps_complete_chunks():
    # Large blocks (2048 samples) keep the file small in records but > 64 KiB in bytes.
    blocks = make_blocks(3, n=2048, channels=3)
    data = write_file(blocks, chunk_size=12 * 1024)
    assert 64 * 1024 < len(data) < 100 * 1024
    full, _ = read_all(data)
    ends = _chunk_ends(data)
    assert len(ends) >= 4
    first = len(data) - 64 * 1024
    expected = np.zeros(len(data) + 1, dtype=np.int64)
    for end, n, _start in ends:
        expected[end:] += n
    statuses = set()
    for cut in range(first, len(data) + 1):
        with Recording(data[:cut]) as rec:
            got = list(rec.messages())
            statuses.add(rec.recovery.status)
            n = len(got)
            assert n == expected[cut], cut
            assert rec.recovery.valid_bytes <= cut
        if n:
            assert got[-1].payload == full[n - 1].payload, cut
    assert statuses == {"truncated", "complete"}


def test_salvage_recovers_at_least_what_the_official_non_seeking_reader_does():
    blocks = make_blocks(30)
    data = write_file(blocks, chunk_size=8 * 1024)
    for cut in range(len(data) // 3, len(data), 997):
        ref = []
        try:
            for _s, _c, m in NonSeekingReader(io.BytesIO(data[:cut])).iter_messages(
                log_time_order=False
            ):
                ref.append(m.data)
        except Exception:  # noqa: BLE001 - the official reader stops with an error; we do not
            pass
        got, rec = read_all(data[:cut])
        assert [m.payload for m in got[: len(ref)]] == ref
        assert len(got) >= len(ref)


def test_writer_flush_cadence_bounds_what_a_crash_can_lose():
    now = [0.0]
    buf = io.BytesIO()
    w = RecordingWriter(buf, flush_every_s=0.5, chunk_size=1 << 30, clock=lambda: now[0])
    blocks = make_blocks(60)
    written_at = []
    for i, b in enumerate(blocks):
        now[0] = i * 0.01  # 100 blocks per second of wall clock
        p = wire.encode_block(b)
        w.write(b.key, p, b.t0_ns, b.t0_ns, b.seq, peek_block(p))
        written_at.append(now[0])
        if i % 17 == 5:  # "kill" here: whatever reached the stream so far is the file
            msgs, rec = read_all(buf.getvalue())
            assert rec.status == "truncated"
            lost = [t for t in written_at[len(msgs) :]]
            assert all(now[0] - t <= 0.5 + 1e-9 for t in lost), (i, lost)
            assert w.durable_messages == len(msgs)


def test_corrupt_chunk_is_skipped_and_the_rest_recovered():
    blocks = make_blocks(30)
    data = bytearray(write_file(blocks, chunk_size=8 * 1024))
    ends = _chunk_ends(bytes(data))
    # damage the payload of the third chunk (CRC detects it) and the length field of the fifth
    (_e, n3, start3), (_e, n5, start5) = ends[2], ends[4]
    data[start3 + 200] ^= 0xFF
    data[start5 + 3] ^= 0x55  # inside the record length of the fifth chunk
    msgs, rec = read_all(bytes(data))
    assert rec.status == "damaged"
    assert len(msgs) == len(blocks) - n3 - n5
    good = {wire.encode_block(b) for b in blocks}
    assert all(m.payload in good for m in msgs)
    assert rec.bad_chunks >= 1 and rec.skipped_bytes > 0


def test_garbage_never_crashes_the_reader():
    data = write_file(make_blocks(10), chunk_size=4096)
    rng = np.random.default_rng(7)
    good = set(m.payload for m in read_all(data)[0])
    for _ in range(300):
        d = bytearray(data)
        for _ in range(int(rng.integers(1, 20))):
            d[int(rng.integers(0, len(d)))] = int(rng.integers(0, 256))
        if rng.random() < 0.3:
            d = d[: int(rng.integers(0, len(d)))]
        msgs, rec = read_all(bytes(d))
        assert all(m.payload in good or m.raw for m in msgs) or rec.status != "complete"
    for junk in (
        b"",
        b"\x89MCAP0\r\n",
        b"hello world" * 100,
        bytes(rng.integers(0, 256, 5000, dtype=np.uint8)),
    ):
        msgs, rec = read_all(junk)
        assert msgs == [] and rec.status in ("not-mcap", "truncated", "damaged")


def test_repair_makes_a_killed_file_valid_for_the_official_reader(tmp_path):
    blocks = make_blocks(30)
    data = write_file(blocks, chunk_size=8 * 1024)
    cut = len(data) * 2 // 3
    src = tmp_path / "killed.mcap"
    src.write_bytes(data[:cut])
    salvaged, rec = read_all(str(src))
    assert rec.status == "truncated" and 0 < len(salvaged) < len(blocks)
    result = repair(str(src))
    assert result.output == str(tmp_path / "killed.repaired.mcap")
    with open(result.output, "rb") as f:
        reader = make_reader(f)
        official = [m.data for _s, _c, m in reader.iter_messages(log_time_order=False)]
        names = [m.name for m in reader.iter_metadata()]
    assert official == [m.payload for m in salvaged]
    assert md.REPAIR in names and sum(md.base_name(n) == md.CHANNEL for n in names) == 4
    fixed, rec2 = read_all(result.output)
    assert rec2.status == "complete"
    with Recording(result.output) as r:
        rep = r.metadata_named(md.REPAIR)[0]
        assert int(rep["recovered_messages"]) == len(salvaged)
        assert int(rep["lost_bytes"]) == len(data[:cut]) - rec.valid_bytes
        assert r.runs() == [run_info()]
    with pytest.raises(RepairError):
        repair(result.output)  # complete: nothing to repair
    with pytest.raises(RepairError):
        repair(str(src))  # output exists
    assert main(["repair", str(src), "--in-place"]) == 0
    assert read_all(str(src))[1].status == "complete"


# ---------------------------------------------------------------------- info
def test_info_json_reports_counts_rates_gaps_and_truncation(tmp_path, capsys):
    blocks = make_blocks(20)
    lost = [b for b in blocks if b.key.endswith("SN44321") and b.seq in (5, 6)]
    kept = [b for b in blocks if b not in lost]
    path = tmp_path / "gap.mcap"
    write_file(kept, str(path), chunk_size=8 * 1024)
    assert main(["info", str(path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["status"] == "complete" and d["messages"] == len(kept)
    assert set(d["channels"]) == {b.key for b in blocks}
    sn1 = d["channels"]["silo/tlo1/ni/accel/SN44321"]
    assert sn1["messages"] == 18 and sn1["missing_blocks"] == 2 and sn1["gaps"] == 1
    assert sn1["quality_blocks"] == {"saturated": 1}
    gap = d["continuity"]["silo/tlo1/ni/accel/SN44321"]["gaps"][0]
    assert (gap["seq_before"], gap["seq_after"], gap["missing"]) == (4, 7, 2)
    assert gap["t_ns"] == wire.sample_time_ns(T0, 7 * 205, 2048.0)
    lc = d["channels"]["silo/tlo1/hbm/force/LC1"]
    assert lc["sample_rate_hz"] == 2400.0 and lc["samples"] == 20 * 240
    assert lc["measured_rate_hz"] == pytest.approx(2400.0, rel=1e-9)
    assert d["acquisition_s"] == pytest.approx(max(20 * 205 / 2048, 20 * 240 / 2400), abs=1e-9)
    assert d["runs"][0]["scenario"] == "hand-made" and d["runs"][0]["seed"] == 42
    assert len(d["sensor_table"]) == 4 and not d["continuity_clean"]
    assert "2 block(s) dropped" in d["continuity_summary"][0]

    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    assert main(["info", str(cut), "--json"]) == 0
    d2 = json.loads(capsys.readouterr().out)
    assert d2["status"] == "truncated" and 0 < d2["messages"] < len(kept)
    assert d2["recovery"]["lost_bytes"] == len(data) // 2 - d2["recovery"]["readable_bytes"]
    assert main(["info", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "truncated" in text and "did not stop cleanly" in text


# ---------------------------------------------------------------------- pieces
def test_peek_block_matches_full_decode_and_rejects_garbage():
    for b in make_blocks(2):
        p = wire.encode_block(b)
        full, head = wire.decode_block(p), peek_block(p)
        for name in (
            "key",
            "seq",
            "t0_ns",
            "n",
            "end_ns",
            "quality",
            "unit",
            "sample_rate_hz",
            "first_sample_index",
        ):
            assert getattr(head, name) == getattr(full, name)
        assert head.samples.dtype == full.samples.dtype
    for junk in (b"", b"\xff\xff\xff", b"not a block"):
        with pytest.raises(wire.WireError):
            peek_block(junk)


def test_key_filter_selects_recorded_topics_like_a_subscription():
    keys = [
        "silo/tlo1/ni/accel/SN44328",
        "silo/tlo1/hbm/force/LC1",
        "silo/t2/hbm/tray_mass/TRAY",
        "silo/tlo1/ni/accel/SN44437",
    ]
    cases = {
        "silo/**": keys,
        "silo/*/ni/accel/*": [keys[0], keys[3]],
        "silo/tlo1/**/LC1": [keys[1]],
        "silo/tlo1/ni/accel/SN443$*": [keys[0]],
        "silo/*": [],
    }
    for expr, want in cases.items():
        assert [k for k in keys if KeyFilter([expr])(k)] == want, expr
    assert matches("**/LC1", keys[1]) and not matches("silo/*", "a")
    assert KeyFilter(None)("anything") and not KeyFilter(["silo/*"])("silo/a/b")
    with pytest.raises(KeyExprError):
        KeyFilter(["silo//x"])


def test_writer_rejects_bad_options(tmp_path):
    with pytest.raises(RecordingError, match="compression"):
        RecordingWriter(io.BytesIO(), compression="gzip")
    with pytest.raises(RecordingError, match="chunk_size"):
        RecordingWriter(io.BytesIO(), chunk_size=0)
    with pytest.raises(RecordingError, match="cannot create"):
        RecordingWriter(str(tmp_path / "no" / "such" / "dir.mcap"))


def test_progress_bar_only_on_a_terminal():
    from replay.player import ProgressBar

    quiet = io.StringIO()
    bar = ProgressBar(10.0, stream=quiet)
    bar.update(5.0, 100, final=True)
    bar.close()
    assert quiet.getvalue() == ""  # not a terminal: silent
    shown = io.StringIO()
    bar = ProgressBar(10.0, stream=shown, force=True)
    bar.update(5.0, 100, final=True)
    bar.close()
    text = shown.getvalue()
    assert text.startswith("\r[" + "#" * 15 + "." * 15 + "]") and "5.0 / 10.0 s" in text
    assert "blk/s" in text and text.endswith("\n")
