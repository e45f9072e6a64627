"""A run of whole seconds gives whole seconds of samples on every channel (issue 13).

205-sample accelerometer blocks (2048 S/s x 0.1 s, rounded) do not divide a second: the drivers
end a run with one shorter block rather than dropping the samples left over.
"""

from __future__ import annotations

from drivers import wire
from drivers.sim_drivers import SimulatedDrivers
from replay.mcap_reader import Recording
from replay.recorder import record_from_sim

START_NS = 1_700_000_000_000_000_000


def _check_whole(blocks_by_key: dict[str, list[wire.Block]], duration_s: float) -> None:
    assert blocks_by_key
    for key, blocks in blocks_by_key.items():
        rate = blocks[0].sample_rate_hz
        assert sum(b.n for b in blocks) == round(duration_s * rate), key
        index = 0
        for seq, b in enumerate(blocks):  # contiguous: no sample lost or repeated
            assert b.seq == seq and b.first_sample_index == index, key
            assert b.t0_ns == wire.sample_time_ns(START_NS, index, rate), key
            index += b.n
        assert blocks[-1].end_ns == START_NS + round(duration_s * 1e9), key


def test_simulated_drivers_end_a_run_with_its_last_samples():
    drivers = SimulatedDrivers("model-400", seed=2, start_ns=START_NS, truth=True)
    by_key: dict[str, list[wire.Block]] = {}
    for batch in drivers.blocks(2.0):
        for b in batch:
            by_key.setdefault(b.key, []).append(b)
    _check_whole(by_key, 2.0)
    accel = by_key["silo/tlo1/ni/accel/SN44328"]
    assert [b.n for b in accel] == [205] * 19 + [4096 - 19 * 205]  # 201 in the last block


def test_record_from_sim_holds_whole_seconds_on_every_channel(tmp_path):
    out = tmp_path / "two.mcap"
    record_from_sim(str(out), "model-400", seed=2, duration_s=2.0, start_ns=START_NS)
    by_key: dict[str, list[wire.Block]] = {}
    with Recording(str(out)) as rec:
        for m in rec.messages():
            b = wire.decode_block(m.payload)
            by_key.setdefault(b.key, []).append(b)
    assert len(by_key) == 21
    _check_whole(by_key, 2.0)
