"""Bad input, fuzzed: payload decoders, the agent config loader, ``respond``'s CSV, the MCAP reader.

Every input either decodes (and then satisfies the contract, and can be used downstream: a
decoded block goes through continuity, data quality and the key functions) or is rejected with
one of our ValueError subclasses (``WireError``, ``ConfigError``, ``CsvInputError``); the MCAP
reader never raises on file contents at all. A fixed budget here (``FUZZ``); ``bench/fuzz.py``
runs the same targets (``TARGETS``) for minutes.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.monitor.config import AgentConfig, ConfigError, load_config, parse_config
from agent.monitor.quality import QualityMonitor
from agent.offline.respond_cli import CsvInputError, read_input_csv
from drivers import wire
from drivers.continuity import ContinuityTracker
from replay.mcap_reader import Recording
from replay.recovery import format_report, scan

ROOT = Path(__file__).resolve().parents[2]
SAMPLE_MCAP = ROOT / "recordings" / "quiet_seed4.mcap"
MCAP_PREFIX = 96 * 1024  # mutate the first chunks of a real recording (keeps examples fast)

FUZZ = settings(
    max_examples=int(os.environ.get("SILOQUAKE_FUZZ_EXAMPLES", "150")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)

# ------------------------------------------------------------------ valid seeds
INFO = wire.ChannelInfo(
    "tlo1", "ni", "cDAQ1Mod1", "SN44328", "accel", 2048.0, range_min=-49.0, range_max=49.0,
    position_m=(1.0, 2.0, 3.0), highpass_corners_hz=(0.5,), beside_load_cell="LC1",
)  # fmt: skip
BLOCK = wire.Block(
    "tlo1", "ni", "cDAQ1Mod1", "SN44328", "accel", 2048.0, 1_760_000_000_000_000_000, 7,
    np.linspace(-1, 1, 32, dtype=np.float32), first_sample_index=7 * 32,
)  # fmt: skip
VALID = {
    "block": wire.encode_block(BLOCK),
    "channel_info": wire.encode_channel_info(INFO),
    "run_info": wire.encode_run_info(
        wire.RunInfo(
            "tlo1",
            scenario="quiet",
            seed=3,
            start_ns=5,
            channels=[INFO],
            events=[wire.Event("quake", 1.0, 2.0, "x"), wire.Event("gate_open", 3.0)],
            bin=wire.BinDescription(2500.0, 175.0, 4.55e6, has_tray=True, label="model"),
        )  # fmt: skip
    ),
    "alert": wire.encode_record(
        wire.AlertRecordMsg(
            bin_id="tlo1",
            t_ns=1,
            kind="raised",
            rule="quake_level",
            severity="alarm",
            alert_id=3,
            value_names=["a"],
            values=[0.7],
            channels=["SN44328"],
        )  # fmt: skip
    ),
    "quality": wire.encode_record(
        wire.QualityRecordMsg(bin_id="tlo1", t_ns=1, key=BLOCK.key, state="flat", previous="ok")
    ),
    "spectrum": wire.encode_record(
        wire.SpectrumRecordMsg(
            bin_id="tlo1",
            channel_id="SN44328",
            t_start_ns=0,
            t_end_ns=10,
            freq_edges_hz=[0.0, 1.0, 2.0],
            marginal=[0.1, 0.2],
            dominant_freq_hz=1.5,
            band_amplitude=0.1,
            n_imfs=3,
        )  # fmt: skip
    ),
    "ack": wire.encode_record(wire.AckMsg(alert_id=2, who="op", t_ns=4)),
}
DECODERS = {
    "block": wire.decode_block,
    "channel_info": wire.decode_channel_info,
    "run_info": wire.decode_run_info,
    "alert": wire.decode_alert,
    "quality": wire.decode_quality,
    "spectrum": wire.decode_spectrum,
    "ack": wire.decode_ack,
}


def _use_block(block: wire.Block) -> None:
    """What every consumer does with a decoded block must work on whatever decoded."""
    assert block.schema_version == wire.SCHEMA_VERSION
    assert block.unit == wire.QUANTITY_UNITS[block.quantity]
    assert math.isfinite(block.sample_rate_hz) and block.sample_rate_hz > 0
    assert block.samples.ndim == 1 and block.samples.size > 0
    assert 0 <= block.t0_ns
    wire.parse_data_key(block.key)
    assert block.end_ns >= block.t0_ns and isinstance(block.duration_ns, int)
    tracker, mon = ContinuityTracker(), QualityMonitor()
    for _ in range(2):  # the second is a duplicate
        note = tracker.observe(block)
        mon.observe(block, (block.t0_ns - BLOCK.t0_ns) / 1e9, note)
        mon.tick()
    tracker.summary_lines()
    tracker.to_dict()


def decode_target(name: str, data: bytes) -> None:
    try:
        out = DECODERS[name](data)
    except wire.WireError:
        return
    if name == "block":
        _use_block(out)
    elif name == "channel_info":
        wire.encode_channel_info(out)  # what decoded can be served again
        assert out.key and out.meta_key
    elif name == "run_info":
        for ch in out.channels:
            wire.encode_channel_info(ch)
    elif name == "alert":
        assert len(out.value_names) == len(out.values)
    elif name == "spectrum":
        assert len(out.freq_edges_hz) == len(out.marginal) + 1


def _mutate(valid: bytes, flips, cut: int, tail: bytes) -> bytes:
    data = bytearray(valid)
    for pos, value in flips:
        data[pos % len(data)] = value
    return bytes(data[: cut % (len(data) + 1)]) + tail


mutations = st.tuples(
    st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=8),
    st.integers(0, 1 << 20),
    st.binary(max_size=16),
)


@FUZZ
@given(st.sampled_from(sorted(DECODERS)), st.binary(max_size=1024))
def test_every_decoder_survives_random_bytes(name, data):
    decode_target(name, data)


@FUZZ
@given(st.sampled_from(sorted(DECODERS)), mutations)
def test_every_decoder_survives_mutated_valid_payloads(name, mutation):
    decode_target(name, _mutate(VALID[name], *mutation))


# A well-formed SampleBlock with adversarial field values (rates, times, counters).
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
block_fields = st.fixed_dictionaries(
    {
        "sample_rate_hz": st.one_of(floats, st.sampled_from([1e-300, 5e-324, 1e300, 2048.0])),
        "t0_ns": st.integers(-(2**63), 2**63 - 1),
        "seq": st.integers(0, 2**64 - 1),
        "first_sample_index": st.integers(0, 2**64 - 1),
        "quality": st.integers(0, 2**32 - 1),
        "quantity": st.sampled_from([*wire.QUANTITY_UNITS, "", "bogus"]),
        "n": st.integers(1, 64),
        "f64": st.booleans(),
        "values": floats,
    }
)


@FUZZ
@given(block_fields)
def test_well_formed_blocks_with_adversarial_values(f):
    decode_target("block", _crafted_block(f))


def _crafted_block(f: dict) -> bytes:
    q = f["quantity"]
    msg = wire.SampleBlockMsg(
        schema_version=wire.SCHEMA_VERSION, bin_id="tlo1", source="ni", device_id="d",
        channel_id="c", quantity=q, unit=wire.QUANTITY_UNITS.get(q, ""),
        sample_rate_hz=f["sample_rate_hz"], t0_ns=f["t0_ns"], seq=f["seq"],
        first_sample_index=f["first_sample_index"], quality=f["quality"],
    )  # fmt: skip
    values = [f["values"]] * f["n"]
    if f["f64"]:
        msg.samples_f64.extend(values)
    else:
        with np.errstate(over="ignore"):  # a float64 beyond float32 becomes inf: fine
            msg.samples_f32.extend(np.float32(v).item() for v in values)
    return msg.SerializeToString()


# ------------------------------------------------------------------ config
def config_target(text: str) -> None:
    try:
        cfg = load_config(text=text)
    except ConfigError as exc:
        assert str(exc)
        return
    assert isinstance(cfg, AgentConfig)
    _check_config(cfg)


def _check_config(cfg: AgentConfig) -> None:
    from agent.monitor.pipeline import BinPipeline

    for r in cfg.rules:
        assert math.isfinite(r.raise_level) and math.isfinite(r.clear_level)
    h = cfg.hht
    assert 0 < h.hop_s <= h.window_s <= 600.0 and 0 <= h.max_channels <= 256
    BinPipeline(cfg, [INFO], hht=True)  # a config that loads must build a pipeline


toml_values = st.one_of(
    st.integers(-(2**63), 2**63 - 1).map(str),
    floats.map(
        lambda v: (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    ),  # fmt: skip
    st.sampled_from(['"alarm"', '"warning"', '"x"', '""', "true", "[]", "{}", '["a"]', "{a=1}"]),
)
CONFIG_KEYS = {
    "bin": ["id", "stationary_mass_kg", "stiffness_n_per_m", "damping_ratio", "capacity_kg",
            "tare_from_data", "lateral_stiffness_ratio", "resonance_min_amplification", "bogus"],
    "hht": ["window_s", "hop_s", "quake_band_hz", "max_channels"],
    "channels": ["eom", "structure", "ignore"],
    "alerts.quake_level": ["raise", "clear", "severity", "min_duration_s", "clear_duration_s",
                           "vote", "weights"],
    "alerts.sensor_health": ["raise", "clear", "severity"],
}  # fmt: skip


@st.composite
def config_texts(draw):
    lines = []
    for table in draw(st.lists(st.sampled_from(sorted(CONFIG_KEYS)), max_size=4, unique=True)):
        lines.append(f"[{table}]")
        for key in draw(st.lists(st.sampled_from(CONFIG_KEYS[table]), max_size=5, unique=True)):
            lines.append(f"{key} = {draw(toml_values)}")
    return "\n".join(lines)


@FUZZ
@given(config_texts())
def test_config_loader_with_adversarial_values(text):
    config_target(text)


@FUZZ
@given(st.text(max_size=400))
def test_config_loader_with_random_text(text):
    config_target(text)


DOC_CONFIG = (ROOT / "docs" / "agent-config.toml").read_text()


@FUZZ
@given(st.integers(0, len(DOC_CONFIG)), st.text(max_size=40), st.integers(0, len(DOC_CONFIG)))
def test_config_loader_with_edited_documented_config(at, insert, cut):
    config_target(DOC_CONFIG[:at] + insert + DOC_CONFIG[max(at, cut) :])


def test_config_bounds_refuse_sizes_that_would_exhaust_memory():
    for table in (
        {"hht": {"window_s": 1e12, "hop_s": 1.0}},
        {"hht": {"max_channels": 10**9}},
        {"hht": {"quake_band_hz": 1e9}},
    ):
        try:
            parse_config(table)
        except ConfigError as exc:
            assert "hht." in str(exc)
        else:
            raise AssertionError(f"accepted {table}")


# ------------------------------------------------------------------ respond CSV
def csv_target(path: Path, content: bytes) -> None:
    path.write_bytes(content)
    try:
        t, ore, force = read_input_csv(path)
    except CsvInputError as exc:
        assert str(path) in str(exc)
        return
    assert t.size == ore.size == force.size >= 2
    assert np.all(np.diff(t) > 0) and np.all(ore >= 0)
    assert np.isfinite(t).all() and np.isfinite(ore).all() and np.isfinite(force).all()


csv_cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**30), 10**30).map(str),
    st.sampled_from(["", " ", "nan", "inf", "1e309", "0x10", "1_0", '"1"', "a", "\x00", "-0"]),
)


@st.composite
def csv_files(draw):
    header = draw(
        st.one_of(
            st.just("time_s,ore_mass_kg,force_n"),
            st.permutations(["time_s", "ore_mass_kg", "force_n", "x"]).map(",".join),
            st.text(max_size=30),
        )
    )
    rows = draw(st.lists(st.lists(csv_cells, max_size=5).map(",".join), max_size=8))
    text = "\n".join([header, *rows])
    enc = draw(st.sampled_from(["utf-8", "latin-1", "utf-16"]))
    return text.encode(enc, errors="replace")


@FUZZ
@given(csv_files())
def test_respond_csv_reader(tmp_path_factory, content):
    csv_target(tmp_path_factory.mktemp("csv") / "in.csv", content)


@FUZZ
@given(st.binary(max_size=600))
def test_respond_csv_reader_random_bytes(tmp_path_factory, content):
    csv_target(tmp_path_factory.mktemp("csv") / "in.csv", content)


# ------------------------------------------------------------------ MCAP reader
_MCAP = SAMPLE_MCAP.read_bytes()[:MCAP_PREFIX] if SAMPLE_MCAP.exists() else b""


def mcap_target(data: bytes) -> None:
    """Opening and a full pass never raise on file contents; what is read is consistent."""
    with Recording(data) as rec:
        n = 0
        for m in rec.messages():
            n += 1
            assert isinstance(m.payload, bytes) and isinstance(m.key, str)
            if not m.raw:
                try:
                    wire.decode_block(m.payload, with_samples=False)
                except wire.WireError:
                    pass
        assert isinstance(rec.metadata, list)
        rec.runs()
        rec.channel_infos()
        r = rec.recovery
        assert r.messages_read == n
        assert 0 <= r.valid_bytes <= r.file_bytes == len(data)
        assert r.status in ("complete", "truncated", "damaged", "not-mcap")
        r.summary_line()
        r.to_dict()
        # the shared recovery report (info, repair, replay, analyze, export) never raises either
        report = scan(rec)
        assert report.messages_recovered == n and report.status == r.status
        format_report(report, start_ns=rec.start_ns)
        report.to_dict()


@FUZZ
@given(st.binary(max_size=2048))
def test_mcap_reader_random_bytes(data):
    mcap_target(data)
    mcap_target(b"\x89MCAP0\r\n" + data)


@FUZZ
@given(mutations, st.integers(0, 3))
def test_mcap_reader_mutated_and_truncated_real_recording(mutation, scale):
    flips, cut, tail = mutation
    # positions spread over the whole prefix, or concentrated in its first records
    flips = [(pos // (1 << (3 * scale)), v) for pos, v in flips]
    mcap_target(_mutate(_MCAP, flips, cut, tail))


def _decoder(name: str):
    return lambda data: decode_target(name, data)


TARGETS = {**{f"decode_{n}": _decoder(n) for n in DECODERS}, "mcap": mcap_target}


def test_mcap_decompression_bomb_is_refused_before_inflating():
    """Found by review of the fuzzed reader: a zstd frame that states its own content size is
    inflated to that size whatever ``max_output_size`` says, so a 50-byte frame could claim GBs.
    The reader now compares the frame's size with the chunk header's before inflating."""
    import resource

    import zstandard

    from replay.mcap_reader import ChunkRef

    bomb = zstandard.ZstdCompressor(write_content_size=True).compress(bytes(1 << 27))  # 128 MiB
    assert len(bomb) < 64 * 1024
    with Recording(_MCAP) as rec:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        rec._buf = bomb
        chunk = ChunkRef(0, len(bomb), 0, 0, 4096, 0, "zstd", 0, len(bomb))
        assert rec._chunk_data(chunk) is None
        grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
        assert grown_kb < 64 * 1024, grown_kb  # never inflated the 128 MiB
        assert any("zstd frame says" in p for p in rec.recovery.problems)
