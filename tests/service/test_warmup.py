"""agent.service.warmup.load_cached_kernels: cached numba kernels are loaded before any data."""

from __future__ import annotations

import json
import subprocess
import sys

CALL = (
    "import numpy as np; from agent.monitor import sosfilt as s; "
    "sos = np.array([[0.5, 0.2, 0.1, 1.0, -0.3, 0.1]]); "
    "y = s.sosfilt(sos, np.arange(8.0), np.zeros((1, 2)))"
)


def _run(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cached_kernels_are_loaded_before_their_first_call_and_never_compiled():
    # a first process calls the kernel, so that numba's cache holds it
    _run(CALL + "; import json; print(json.dumps({}))")
    got = _run(
        "import json, numpy as np; from agent.monitor import sosfilt as s; "
        "from agent.service.warmup import load_cached_kernels; "
        "before = len(s._sosfilt.overloads); n = load_cached_kernels(); "
        "loaded = len(s._sosfilt.overloads); " + CALL.split("; ", 1)[1] + "; "
        "print(json.dumps({'before': before, 'n': n, 'loaded': loaded, "
        "'after': len(s._sosfilt.overloads), 'misses': sum(s._sosfilt._cache_misses.values()), "
        "'again': load_cached_kernels(), 'y': y.tolist()}))"
    )
    assert got["before"] == 0
    assert got["n"] >= 1 and got["loaded"] >= 1  # in the dispatcher before any call
    assert got["after"] == got["loaded"] and got["misses"] == 0  # the call compiled nothing
    assert got["again"] == 0  # nothing is loaded twice
    # the loaded kernel computes what the recursion gives (direct form II transposed)
    x, z0, z1, y = [float(v) for v in range(8)], 0.0, 0.0, []
    for v in x:
        out = 0.5 * v + z0
        z0, z1 = 0.2 * v + 0.3 * out + z1, 0.1 * v - 0.1 * out
        y.append(out)
    assert got["y"] == y
