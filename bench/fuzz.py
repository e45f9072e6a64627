"""Longer fuzzing run of the bad-input targets of ``tests/system/test_fuzz.py``.

Runs every hypothesis test of that file (payload decoders, crafted SampleBlocks, the agent
config loader, ``respond``'s CSV reader, the MCAP reader on random bytes and on mutated and
truncated real recordings) again and again with fresh random seeds for ``--minutes`` in total,
shared equally between the tests. Prints per test the examples run, the slowest example and any
failure (hypothesis' shrunk example), and ends with one JSON line::

    {"fuzz_examples": N, "fuzz_failures": 0, "fuzz_seconds": ..., "per_test": {...}, ...}

With ``--atheris SECONDS`` it also runs each byte-level target (every payload decoder and the
MCAP reader, ``TARGETS`` of the test file) under atheris (libFuzzer, coverage-guided, the
``drivers``, ``replay`` and ``agent`` packages instrumented) for that long, one subprocess per
target, with a 2 GB RSS limit and a 10 s per-input timeout (a hang or a memory blow-up is a
failure), and adds ``atheris_runs`` and ``atheris_failures`` to the JSON line.

Usage: ``python bench/fuzz.py --minutes 10 [--atheris 60]`` (default 2 min, no atheris).
Exit status 1 if anything failed.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load_tests():
    path = ROOT / "tests" / "system" / "test_fuzz.py"
    spec = importlib.util.spec_from_file_location("siloquake_fuzz", path)
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(ROOT))
    spec.loader.exec_module(mod)
    return mod


class _TmpFactory:
    """Stand-in for pytest's tmp_path_factory."""

    def __init__(self, root: Path) -> None:
        self.root, self.n = root, 0

    def mktemp(self, name: str) -> Path:
        self.n += 1
        p = self.root / f"{name}{self.n % 64}"
        p.mkdir(exist_ok=True)
        return p


def _atheris_child(target: str, seconds: float) -> None:
    """Run one byte target under atheris (never returns: libFuzzer exits the process)."""
    import atheris

    with atheris.instrument_imports(include=["drivers", "replay", "agent"]):
        sys.path.insert(0, str(ROOT))
        import drivers.continuity  # noqa: F401
        import drivers.wire  # noqa: F401
        import replay.mcap_reader  # noqa: F401
    mod = _load_tests()
    fn = mod.TARGETS[target]
    atheris.Setup(
        [sys.argv[0], f"-max_total_time={int(seconds)}", "-rss_limit_mb=2048", "-timeout=10"],
        fn,
    )
    atheris.Fuzz()


def _atheris(seconds: float) -> tuple[int, dict[str, int], list[str]]:
    mod = _load_tests()
    runs: dict[str, int] = {}
    failed: list[str] = []
    for target in mod.TARGETS:
        cmd = [sys.executable, __file__, "--atheris-child", target, "--atheris", str(seconds)]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 120)
        out = p.stdout + p.stderr
        m = re.findall(r"Done (\d+) runs", out) or re.findall(r"#(\d+)\s", out)
        runs[target] = int(m[-1]) if m else 0
        ok = p.returncode == 0
        print(f"atheris {target:24s} {runs[target]:9d} runs  {'ok' if ok else 'FAILED'}")
        if not ok:
            failed.append(target)
            print("\n".join(out.splitlines()[-30:]))
    return sum(runs.values()), runs, failed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=2.0, help="total budget, min (default 2)")
    ap.add_argument("--batch", type=int, default=200, help="examples per hypothesis run")
    ap.add_argument(
        "--atheris",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="also run each byte target under atheris this long, s (default 0: no)",
    )
    ap.add_argument("--atheris-child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.atheris_child:
        _atheris_child(args.atheris_child, args.atheris)
        return 0
    os.environ["SILOQUAKE_FUZZ_EXAMPLES"] = str(args.batch)
    mod = _load_tests()
    tests = {
        name: fn
        for name, fn in vars(mod).items()
        if name.startswith("test_") and hasattr(fn, "hypothesis")
    }
    counts = dict.fromkeys(tests, 0)
    slowest = dict.fromkeys(tests, 0.0)
    failures: dict[str, str] = {}
    current = [""]

    # Count examples and time each one through the module's target functions.
    def counting(target):
        def wrapper(*a, **kw):
            t = time.perf_counter()
            try:
                return target(*a, **kw)
            finally:
                dt = time.perf_counter() - t
                counts[current[0]] += 1
                slowest[current[0]] = max(slowest[current[0]], dt)

        return wrapper

    for name in ("decode_target", "config_target", "csv_target", "mcap_target"):
        setattr(mod, name, counting(getattr(mod, name)))

    budget_s = args.minutes * 60.0 / max(1, len(tests))
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        factory = _TmpFactory(Path(tmp))
        for name, fn in tests.items():
            current[0] = name
            runner = fn  # its settings: max_examples = --batch (set before loading)
            t_end = time.perf_counter() + budget_s
            while time.perf_counter() < t_end and name not in failures:
                try:
                    if "tmp_path_factory" in fn.hypothesis.inner_test.__code__.co_varnames:
                        runner(factory)
                    else:
                        runner()
                except Exception:  # noqa: BLE001 - a failure is what we are looking for
                    failures[name] = traceback.format_exc(limit=3)
            status = "FAILED" if name in failures else "ok"
            print(
                f"{name:62s} {counts[name]:8d} examples, slowest {slowest[name] * 1e3:7.1f} ms"
                f"  {status}"
            )
            if name in failures:
                print(failures[name])
    elapsed = time.perf_counter() - start
    total = sum(counts.values())
    extra = {}
    if args.atheris > 0:
        a_runs, a_per, a_failed = _atheris(args.atheris)
        extra = {"atheris_runs": a_runs, "atheris_failures": len(a_failed),
                 "atheris_per_target": a_per, "atheris_failed": a_failed}  # fmt: skip
        if a_failed:
            failures.update({f"atheris:{t}": "" for t in a_failed})
    print(
        json.dumps(
            {
                "fuzz_examples": total,
                "fuzz_failures": len(failures),
                "fuzz_seconds": round(elapsed, 1),
                "examples_per_s": round(total / elapsed, 1) if elapsed else 0.0,
                "slowest_example_s": round(max(slowest.values(), default=0.0), 4),
                "per_test": counts,
                "failed": sorted(failures),
                **extra,
            }
        )
    )
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
