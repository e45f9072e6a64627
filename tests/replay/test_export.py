"""``siloquake export``: CSV and MATLAB files read back with ``csv`` and ``scipy.io.loadmat``
and compared with the blocks as the official ``mcap`` reader gives them (decoded with the wire
contract), sample by sample and timestamp by timestamp."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from mcap.reader import make_reader

from agent.cli import main
from drivers import wire
from replay.blocks import peek_block
from replay.mcap_reader import read_all
from replay.mcap_writer import RecordingWriter

SAMPLE = Path(__file__).resolve().parents[2] / "recordings" / "model-400_seed1.mcap"
KEYS = ["silo/*/ni/accel/SN44328", "silo/*/ni/accel/SN44437", "silo/*/hbm/force/LC2",
        "silo/*/hbm/tray_mass/**"]  # fmt: skip


def _official_blocks(path: Path) -> tuple[dict[str, list[wire.Block]], int]:
    """Blocks per key from the official reader, and the run start (ns) from its metadata."""
    out: dict[str, list[wire.Block]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _s, ch, m in reader.iter_messages(log_time_order=False):
            if ch.message_encoding == "protobuf" and "/agent/" not in ch.topic:
                b = wire.decode_block(m.data)
                out.setdefault(b.key, []).append(b)
        start = next(
            int(r.metadata["start_ns"]) for r in reader.iter_metadata() if r.name.startswith(
                "siloquake.run/")
        )  # fmt: skip
    return out, start


def _expected(blocks: list[wire.Block], start_ns: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.concatenate([(b.t0_ns - start_ns) / 1e9 + np.arange(b.n) / b.sample_rate_hz
                        for b in blocks])  # fmt: skip
    return t, np.concatenate([np.asarray(b.samples, np.float64) for b in blocks])


def test_csv_export_has_one_file_per_rate_with_units_and_the_recorded_samples(
    tmp_path, capsys
) -> None:
    out = tmp_path / "run.csv"
    args = ["export", str(SAMPLE), "--format", "csv", "-o", str(out), "--json"]
    assert main(args + sum((["--keys", k] for k in KEYS), [])) == 0
    summary = json.loads(capsys.readouterr().out)
    files = {o["rate_hz"]: Path(o["path"]) for o in summary["outputs"]}
    assert set(files) == {2048.0, 2400.0, 10.0}
    assert files[2048.0].name == "run_2048Hz.csv"
    blocks, start = _official_blocks(SAMPLE)
    for rate, path in files.items():
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        header = rows[0]
        assert header[0] == "time_s"
        table = np.array(rows[1:], dtype=float)
        assert np.allclose(np.diff(table[:, 0]), 1.0 / rate, atol=1e-9)
        for c, col in enumerate(header[1:], start=1):
            key, unit = col[: col.index(" [")], col[col.index("[") + 1 : -1]
            bl = blocks[key]
            assert unit == bl[0].unit and bl[0].sample_rate_hz == rate
            t, x = _expected(bl, start)
            # every recorded sample at its acquisition time, value exact; the time differs by
            # block t0's rounding to whole ns plus the CSV's 9 decimals (0.5 ns each)
            assert table.shape[0] == x.size
            assert np.max(np.abs(table[:, 0] - t)) <= 1.01e-9
            assert np.array_equal(table[:, c].astype(np.float32), x.astype(np.float32))


def test_mat_export_window_keys_units_and_gaps_as_nan(tmp_path, capsys) -> None:
    # a recording with three blocks of one channel lost in transit
    msgs, _ = read_all(str(SAMPLE))
    gap_key = "silo/tlo1/ni/accel/SN44328"
    src = tmp_path / "gappy.mcap"
    dropped = 0
    with RecordingWriter(str(src), flush_every_s=None, fsync=False) as w:
        for m in msgs:
            b = peek_block(m.payload) if not m.raw else None
            if b is not None and b.key == gap_key and 100 <= b.seq < 103:
                dropped += b.n
                continue
            if b is not None:
                w.write(m.key, m.payload, m.log_time_ns, m.publish_time_ns, m.sequence, b)
    out = tmp_path / "win.mat"
    args = ["export", str(src), "--format", "mat", "-o", str(out), "--start", "5", "--end", "15",
            "--keys", "silo/*/ni/**", "--json"]  # fmt: skip
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    (o,) = summary["outputs"]
    m = scipy.io.loadmat(str(out), simplify_cells=True)
    s = m["fs2048"]
    assert list(s["keys"]) == o["channels"] and len(o["channels"]) == 16
    assert set(s["units"]) == {"m/s^2"} and s["ni_accel_SN44328_unit"] == "m/s^2"
    t = np.asarray(s["time_s"])
    assert t[0] >= 5.0 and t[-1] < 15.0 and t[0] - 5.0 < 1 / 2048 and 15.0 - t[-1] <= 1 / 2048
    # the first recording has no run start offset: run start = first sample (from-sim)
    blocks, start = _official_blocks(SAMPLE)
    for c, key in enumerate(s["keys"]):
        te, xe = _expected(blocks[key], start)
        sel = (te >= t[0] - 1e-9) & (te <= t[-1] + 1e-9)
        col = np.asarray(s["data"])[:, c]
        assert np.array_equal(col, np.asarray(s[s["names"][c]]), equal_nan=True)
        if key != gap_key:
            assert np.array_equal(col.astype(np.float32), xe[sel].astype(np.float32))
            assert o["nan_samples"][c] == 0
            continue
        # the lost blocks are NaN rows, at their times; everything else is the recording
        lost = [b for b in blocks[key] if 100 <= b.seq < 103]
        lt0 = (lost[0].t0_ns - start) / 1e9
        lt1 = (lost[-1].end_ns - start) / 1e9
        nan = np.isnan(col)
        assert nan.sum() == dropped == o["nan_samples"][c]
        assert t[nan].min() == pytest.approx(lt0, abs=1e-9)
        assert t[nan].max() == pytest.approx(lt1 - 1 / 2048, abs=1e-9)
        assert np.array_equal(col[~nan].astype(np.float32),
                              xe[sel][(te[sel] < lt0 - 1e-9) | (te[sel] >= lt1 - 1e-9)].astype(
                                  np.float32))  # fmt: skip
    info = m["export_info"]
    assert info["source"] == "gappy.mcap" and "NaN" in info["gaps"]
    assert s["t0_unix_ns"] == float(start)


def test_export_never_overwrites_without_force_and_never_the_input(tmp_path, capsys) -> None:
    out = tmp_path / "a.csv"
    out.write_text("keep me")
    base = ["export", str(SAMPLE), "--format", "csv", "--keys", "silo/*/hbm/tray_mass/**"]
    assert main(base + ["-o", str(out)]) == 2
    assert "exists; use --force" in capsys.readouterr().err and out.read_text() == "keep me"
    assert main(base + ["-o", str(out), "--force"]) == 0
    assert out.read_text().startswith("time_s,silo/tlo1/hbm/tray_mass/TRAY [kg]")
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]
    assert main(["export", str(SAMPLE), "--format", "mat", "-o", str(SAMPLE), "--force"]) == 2
    assert "overwrite the input" in capsys.readouterr().err
    assert main(base + ["-o", str(tmp_path / "b.csv"), "--start", "9", "--end", "3"]) == 2
    assert main(base + ["-o", str(tmp_path / "b.csv"), "--keys", "silo//x"]) == 2
    assert main(base + ["-o", str(tmp_path / "b.csv"), "--start", "100"]) == 2
    assert "span 0.000-32.000 s from the run start" in capsys.readouterr().err
    assert not (tmp_path / "b.csv").exists()


def test_quality_flags_of_the_drivers_reach_csv_and_mat_sample_by_sample(tmp_path, capsys) -> None:
    # the simulator's dropout (NaN + sensor_fault, 8-10 s) and saturation (20-21 s) faults
    src = tmp_path / "faults.mcap"
    assert main(["record", str(src), "--from-sim", "model-400-sensor-faults", "--seed", "2",
                 "--duration", "22"]) == 0  # fmt: skip
    capsys.readouterr()
    keys = ["silo/tlo1/ni/accel/SN44329", "silo/tlo1/ni/accel/SN44345",
            "silo/tlo1/ni/accel/SN44328"]  # fmt: skip
    sel = sum((["--keys", k] for k in keys), [])
    out = tmp_path / "q.csv"
    assert main(["export", str(src), "--format", "csv", "-o", str(out), "--json", *sel]) == 0
    (o,) = json.loads(capsys.readouterr().out)["outputs"]
    blocks, start = _official_blocks(src)
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    header, table = rows[0], np.array(rows[1:], dtype=float)
    t = table[:, 0]
    expected_flags = {}
    for key in keys:
        te = np.concatenate([(b.t0_ns - start) / 1e9 + np.arange(b.n) / b.sample_rate_hz
                             for b in blocks[key]])  # fmt: skip
        qe = np.concatenate([np.full(b.n, b.quality) for b in blocks[key]])
        assert np.max(np.abs(t - te)) <= 1.01e-9
        expected_flags[key] = qe
    assert expected_flags[keys[0]].any() and expected_flags[keys[1]].any()
    assert not expected_flags[keys[2]].any()
    # columns in key order, a quality column right after each flagged channel, none for the clean
    assert header == ["time_s", f"{keys[2]} [m/s^2]", f"{keys[0]} [m/s^2]", f"{keys[0]} quality",
                      f"{keys[1]} [m/s^2]", f"{keys[1]} quality"]  # fmt: skip
    for col, key in ((3, keys[0]), (5, keys[1])):
        assert np.array_equal(table[:, col].astype(np.uint32), expected_flags[key])
    assert np.isnan(table[:, 2]).sum() > 0  # the dropout's NaN samples, each flagged
    assert np.all(expected_flags[keys[0]][np.isnan(table[:, 2])] & wire.SENSOR_FAULT)
    assert np.any(expected_flags[keys[1]] & wire.SATURATED)
    assert o["flagged_samples"] == [int(np.count_nonzero(expected_flags[k])) for k in
                                    sorted(keys)]  # fmt: skip

    mat = tmp_path / "q.mat"
    assert main(["export", str(src), "--format", "mat", "-o", str(mat), *sel]) == 0
    s = scipy.io.loadmat(str(mat), simplify_cells=True)["fs2048"]
    assert s["quality_bits"] == dict(wire.QUALITY_BITS)
    for c, key in enumerate(s["keys"]):
        assert np.array_equal(np.asarray(s["quality"])[:, c], expected_flags[key])
