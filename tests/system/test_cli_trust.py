"""Commands a user can trust (issue 13): nothing destroyed, every argument checked first, a run
that explains itself, summaries a script can parse.

Each test drives the real command (``agent.cli.main`` in process, or ``python -m agent.cli`` in a
subprocess where signals, waiting or output timing are the point) on real files and real Zenoh
sessions on loopback.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from agent.cli import SUBCOMMANDS, build_parser, main
from drivers.transport import free_port
from replay.mcap_reader import Recording

REPO = Path(__file__).resolve().parents[2]
QUIET = str(REPO / "recordings" / "quiet_seed4.mcap")  # 10 s, gate closed
MODEL400 = str(REPO / "recordings" / "model-400_seed1.mcap")  # 32 s discharge


def run_main(argv: list[str]) -> int:
    """``main`` as the console script runs it: argparse's own errors exit 2 too."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:
        return int(exc.code or 0)


def cli(*args) -> list[str]:
    return [sys.executable, "-m", "agent.cli", *map(str, args)]


def nowhere() -> str:
    return f"tcp/127.0.0.1:{free_port()}"  # nothing listens there


def _csv(path: Path) -> Path:
    path.write_text("time_s,ore_mass_kg,force_n\n0,10,0\n0.01,10,1\n0.02,10,0\n")
    return path


RESPOND = ["--stationary-mass", "175", "--stiffness", "4.55e6", "--damping-ratio", "0.02"]


# --------------------------------------------------------------------------- arguments
def _bad_args(tmp: Path) -> list[tuple[list[str], str]]:
    cfg = tmp / "bad-id.toml"
    cfg.write_text('[bin]\nid = "tlo 1/x"\n')
    inp = _csv(tmp / "in.csv")
    return [
        (["sim", "--block", "0"], "--block"),
        (["sim", "--accel-rate", "-1"], "--accel-rate"),
        (["sim", "--block", "0.05"], "shorter than one sample of TRAY"),
        (["sim", "--seed", "-1"], "--seed"),
        (["sim", "--bin-id", "tlo 1/x"], "bin_id"),
        (["record", tmp / "r.mcap", "--from-sim", "quiet", "--block", "0"], "--block"),
        (["agent", "--duration", "-1"], "--duration"),
        (["agent", "--idle-timeout", "-1"], "--idle-timeout"),
        (["agent", "--config", cfg], "bin.id"),  # the same rule as sim --bin-id
        (["agent", "--bin-id", "tlo 1/x"], "--bin-id"),
        (["demo", "--duration", "-1"], "--duration"),
        (
            [
                "respond",
                "--input",
                inp,
                "--output",
                tmp / "o.csv",
                *RESPOND[:2],
                "--stiffness",
                "-4.55e6",
                "--damping-ratio",
                "0.02",
            ],
            "--stiffness",
        ),  # fmt: skip
        (
            [
                "respond",
                "--input",
                inp,
                "--output",
                tmp / "o.csv",
                *RESPOND[:4],
                "--damping-ratio",
                "2",
            ],
            "damping ratio",
        ),  # fmt: skip
        (["replay", MODEL400, "--start", "40"], "past the end of the recording"),
        (["replay", MODEL400, "--keys", "silo/nobin/**"], "nothing to replay"),
    ]


def test_every_bad_argument_is_refused_first_with_one_clear_message(tmp_path, capsys):
    for argv, fragment in _bad_args(tmp_path):
        capsys.readouterr()
        rc = run_main(argv)
        err = capsys.readouterr().err
        assert rc == 2, (argv, err)
        assert fragment in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "r.mcap").exists() and not (tmp_path / "o.csv").exists()


def test_help_texts_say_each_default_once_and_hold_no_markup():
    for name, *_rest in SUBCOMMANDS:
        parser = build_parser(name)
        sub = next(a for a in parser._actions if a.dest == "command").choices[name]
        text = sub.format_help()
        assert "(default: None)" not in text, name
        assert "``" not in text and ":mod:" not in text and ":func:" not in text, name
        assert "(None:" not in text, name  # the default said in Python, not in words
        # an option whose help already says its default does not get a second one appended
        for action in sub._actions:
            said = action.help or ""
            shown = sub._get_formatter()._expand_help(action) if action.help else ""
            if "default" in said:
                assert shown.count("default") == said.count("default"), (name, shown)


# --------------------------------------------------------------------------- never destroy
def test_record_with_nothing_publishing_keeps_an_existing_file_and_waits(tmp_path):
    keep = tmp_path / "keep.mcap"
    shutil.copy(QUIET, keep)
    before = keep.read_bytes()
    r = subprocess.run(cli("record", keep, "--connect", nowhere()), capture_output=True,
                       text=True, timeout=60, cwd=REPO)  # fmt: skip
    assert r.returncode == 2 and "--force" in r.stderr, r.stdout + r.stderr
    assert keep.read_bytes() == before

    # A new file: the recorder waits for its publisher, saying so, and creates nothing meanwhile.
    new = tmp_path / "new.mcap"
    proc = subprocess.Popen(cli("record", new, "--connect", nowhere()), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line.startswith("waiting for tcp/127.0.0.1:"), line
        time.sleep(1.0)
        assert list(tmp_path.iterdir()) == [keep]
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 130
        err = proc.stderr.read()
        assert ".rs:" not in err and "Traceback" not in err, err
    finally:
        proc.kill()
    assert list(tmp_path.iterdir()) == [keep]


def test_record_from_sim_refuses_overwrite_renames_when_complete_and_says_json(tmp_path, capsys):
    out = tmp_path / "sim.mcap"
    out.write_bytes(b"precious")
    assert run_main(["record", out, "--from-sim", "quiet", "--duration", "1"]) == 2
    assert out.read_bytes() == b"precious" and "--force" in capsys.readouterr().err

    assert run_main(["record", out, "--from-sim", "quiet", "--duration", "1", "--json",
                     "--force"]) == 0  # fmt: skip
    doc = json.loads(capsys.readouterr().out)  # stdout holds the JSON object only
    assert doc["command"] == "record" and doc["exit_status"] == 0
    assert doc["paths"] == [str(out)] and doc["file_bytes"] == out.stat().st_size
    assert sorted(os.listdir(tmp_path)) == ["sim.mcap"]  # no .partial left behind
    with Recording(str(out)) as rec:
        assert rec.recovery.status == "complete"
        assert len(list(rec.messages())) == doc["messages"] == 210  # 1 s: 21 channels x 10

    # A killed run's .partial is its only copy: refused even with --force.
    (tmp_path / "k.mcap.partial").write_bytes(b"killed")
    assert run_main(["record", tmp_path / "k.mcap", "--from-sim", "quiet", "--force"]) == 2
    assert "repair" in capsys.readouterr().err
    assert (tmp_path / "k.mcap.partial").read_bytes() == b"killed"


def test_live_recording_is_a_partial_until_its_clean_close(tmp_path):
    from drivers import wire
    from drivers.sim_drivers import SimulatedDrivers
    from replay.recorder import RecordingSink

    out = tmp_path / "live.mcap"
    sink = RecordingSink(str(out), partial=True)
    drivers = SimulatedDrivers("quiet", seed=1, start_ns=0)
    for batch in drivers.blocks(0.5):
        for b in batch:
            sink.receive(b.key, wire.encode_block(b), b.t0_ns)
    sink.writer.flush()  # as the recorder's time-triggered flush does
    # While it runs: OUT.partial, readable as what a kill would leave; OUT does not exist yet.
    assert not out.exists() and (tmp_path / "live.mcap.partial").exists()
    with Recording(str(tmp_path / "live.mcap.partial")) as rec:
        assert rec.recovery.status == "truncated"
    sink.close("test")
    assert out.exists() and not (tmp_path / "live.mcap.partial").exists()
    with Recording(str(out)) as rec:
        assert rec.recovery.status == "complete" and len(list(rec.messages())) == 105


def test_respond_never_writes_over_its_input_or_an_existing_file(tmp_path, capsys):
    inp = _csv(tmp_path / "f.csv")
    before = inp.read_bytes()
    assert run_main(["respond", "--input", inp, "--output", inp, *RESPOND]) == 2
    assert inp.read_bytes() == before and "also an input" in capsys.readouterr().err
    # the same file by another name
    assert run_main(["respond", "--input", inp, "--output", tmp_path / "." / "f.csv",
                     *RESPOND]) == 2  # fmt: skip
    assert inp.read_bytes() == before

    out = tmp_path / "o.csv"
    out.write_text("mine\n")
    assert run_main(["respond", "--input", inp, "--output", out, *RESPOND]) == 2
    assert out.read_text() == "mine\n"
    assert run_main(["respond", "--input", inp, "--output", out, *RESPOND, "--force"]) == 0
    assert out.read_text().startswith("time_s,displacement_m")
    assert sorted(os.listdir(tmp_path)) == ["f.csv", "o.csv"]  # no temporary left


def test_agent_never_replaces_a_file_that_is_not_its_journal(tmp_path, capsys):
    from agent.service.resume import open_journal

    rec = tmp_path / "rec.mcap"
    shutil.copy(QUIET, rec)
    before = rec.read_bytes()
    rrd = tmp_path / "view.rrd"
    rrd.write_bytes(b"an earlier view")
    journal = tmp_path / "alerts.mcap"
    open_journal(journal, []).close()
    cases = [
        (["agent", "--journal", rec, "--connect", nowhere()], "not an agent alert journal"),
        (["agent", "--journal", journal, "--fresh", "--connect", nowhere()], "--fresh"),
        (["agent", "--rrd", rrd, "--connect", nowhere()], "--force"),
        (["demo", "--journal", journal], "--force"),
    ]
    for argv, fragment in cases:
        assert run_main(argv) == 2, argv
        assert fragment in capsys.readouterr().err, argv
    assert rec.read_bytes() == before and rrd.read_bytes() == b"an earlier view"
    # An empty file is what an agent killed before its first record leaves: taken over (the
    # restarted agent of bench/hostile.py's outage exited on it); one byte more is refused.
    from agent.service.agent_cli import _check_journal
    from drivers.outputs import OutputError

    empty = tmp_path / "killed.mcap"
    empty.write_bytes(b"")
    _check_journal(str(empty), fresh=False, force=False)
    empty.write_bytes(b"x")
    with pytest.raises(OutputError, match="not an agent alert journal"):
        _check_journal(str(empty), fresh=False, force=False)


@pytest.mark.timeout(120)
def test_demo_writes_a_new_folder_prints_steadily_and_stops_cleanly_on_ctrl_c(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    earlier = out / "model-400-quake_seed1_alerts.mcap"  # an earlier run's journal
    shutil.copy(QUIET, earlier)
    before = earlier.read_bytes()
    proc = subprocess.Popen(cli("demo", "--duration", "60", "--speed", "1", "--no-hht",
                                "--out", out),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=REPO)  # fmt: skip
    lines: list[tuple[float, str]] = []
    t0 = time.monotonic()

    def read() -> None:
        for line in proc.stdout:
            lines.append((time.monotonic(), line))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while not any(" agent " in ln and "agent 0 blocks" not in ln for _t, ln in lines):
            assert time.monotonic() < deadline and proc.poll() is None, lines
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)  # the first Ctrl-C stops it
        assert proc.wait(60) == 130
    finally:
        proc.kill()
    reader.join(5)
    text = "".join(ln for _t, ln in lines)
    assert "Traceback" not in text and "agent processed" in text, text
    stamps = [t0] + [t for t, _ln in lines]
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert max(gaps) < 5.0, (gaps, text)  # never silent for 5 s (warm cache here)
    assert earlier.read_bytes() == before  # an earlier run's files are never touched
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    assert run.name.startswith("model-400-quake-") and run.name.endswith("Z")
    mcap = run / "model-400-quake_seed1.mcap"
    with Recording(str(mcap)) as rec:  # closed cleanly and renamed
        assert rec.recovery.status == "complete" and len(list(rec.messages())) > 0
    assert f"siloquake info {mcap}" in text


# --------------------------------------------------------------------------- first run
def test_a_cold_numba_cache_is_detected():
    code = "from agent.service.warmup import kernels_cached; print(kernels_cached())"
    with_cache = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                cwd=REPO, timeout=120)  # fmt: skip
    assert with_cache.stdout.strip() == "True", with_cache.stderr  # the suite compiled them
    env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(os.environ.get("TMPDIR", "/tmp"))
                                               / f"empty-numba-{os.getpid()}"))  # fmt: skip
    cold = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=REPO, timeout=120, env=env)  # fmt: skip
    assert cold.stdout.strip() == "False", cold.stderr


def test_a_stale_numba_cache_index_counts_as_cold(tmp_path):
    """An index numba would ignore (the source changed since: another stamp) is cold, its
    unchanged copy warm: the check reads the index as numba does, not only its name."""
    import pickle
    import shutil

    from agent.monitor.hht import core

    src = Path(core.__file__).resolve()
    cached = src.parent / "__pycache__"
    indexes = sorted(cached.glob(f"{src.stem}.*.nbi"))
    assert indexes  # the suite compiled them
    code = "from agent.service.warmup import kernels_cached; print(kernels_cached())"
    where_code = (  # the folder numba's own locator picks under NUMBA_CACHE_DIR
        "from agent.monitor.hht import core; print(next(o._cache._cache_path for o in "
        "vars(core).values() if getattr(o, '_cache', None)))"
    )
    seen = {}
    for label in ("copy", "stale"):
        env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / label))
        where = Path(subprocess.run([sys.executable, "-c", where_code], capture_output=True,
                                    text=True, cwd=REPO, timeout=120, env=env,
                                    check=True).stdout.strip())  # fmt: skip
        assert where.is_relative_to(tmp_path / label)
        where.mkdir(parents=True, exist_ok=True)
        for path in cached.glob(f"{src.stem}.*.nbc"):
            shutil.copy(path, where / path.name)
        for path in indexes:
            with open(path, "rb") as f:
                version = pickle.load(f)
                stamp, overloads = pickle.loads(f.read())
            if label == "stale":
                stamp = (stamp[0] - 60.0, stamp[1])  # as left by an older checkout
            with open(where / path.name, "wb") as f:
                pickle.dump(version, f, protocol=-1)
                f.write(pickle.dumps((stamp, overloads), protocol=-1))
        seen[label] = subprocess.run([sys.executable, "-c", code], capture_output=True,
                                     text=True, cwd=REPO, timeout=120, env=env)  # fmt: skip
    assert seen["copy"].stdout.strip() == "True", seen["copy"].stderr
    assert seen["stale"].stdout.strip() == "False", seen["stale"].stderr


def test_status_waits_and_fails_without_library_source_paths(capsys):
    assert run_main(["status", "--connect", nowhere(), "--wait", "0.5"]) == 2
    captured = capsys.readouterr()
    assert captured.out.startswith("waiting for tcp/127.0.0.1:")
    assert "cannot join Zenoh" in captured.err and ".rs:" not in captured.err, captured.err


# --------------------------------------------------------------------------- --json, exit status
def test_replay_json_summary(capsys):
    rc = run_main(["replay", QUIET, "--speed", "max", "--wait-subscriber", "0", "--listen",
                   nowhere(), "--json"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    with Recording(QUIET) as rec:
        data = [m for m in rec.messages() if "/agent/" not in m.key]
    assert (
        rc == 0 and doc["command"] == "replay" and doc["messages"] == len(data) == 2100
    )  # 10 s: 16 x 100 + 4 x 100 + 100
    assert doc["recovery"] == {QUIET: "complete"}


@pytest.mark.timeout(180)
def test_analyze_skips_a_quiet_run_without_failing_and_says_json(tmp_path, capsys):
    out = tmp_path / "analysis"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    argv = ["analyze", QUIET, MODEL400, "--output", out, "--keys", "silo/tlo1/ni/accel/SN44328",
            "--no-plots", "--damping", "0.05", "--json"]  # fmt: skip
    assert run_main(argv) == 2  # a folder that is not empty
    assert (out / "mine.txt").read_text() == "keep"
    capsys.readouterr()
    assert run_main([*argv, "--force"]) == 0  # the quiet recording is skipped by design
    doc = json.loads(capsys.readouterr().out)
    assert doc["exit_status"] == 0 and doc["fits"] == 1 and len(doc["runs"]) == 1
    assert len(doc["skipped_not_discharge"]) == 1 and doc["failed_files"] == []
    assert sorted(os.listdir(out)) == sorted(Path(p).name for p in doc["written"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temporary gone
    # a file that cannot be read is a failure
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert run_main(["analyze", bad, *argv[2:], "--force"]) == 1
