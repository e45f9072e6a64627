"""The first run explains itself: compile the numba kernels ahead of the live run, saying so.

numba compiles a kernel the first time it is called and caches it on disk (``cache=True``). On a
fresh clone that is about a minute of CPU spread over the first seconds of a live run, during
which nothing else would be printed. :func:`ensure_compiled` instead runs the simulated drivers
and the agent's pipeline offline on a few seconds of a scenario when the cache is cold (one line
saying why, then a "still compiling" line every few seconds), so the live run that follows
starts with every kernel loaded. With a warm cache it returns at once.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

MESSAGE = "compiling numerical kernels, first run only, about a minute (more on a busy machine) ..."
HEARTBEAT_S = 3.0  # a line at least this often (a kernel compile can hold the GIL ~1 s)
WARMUP_SIM_S = 12.0  # simulated seconds: the HHT window (10 s) fills and one hop runs


def kernels_cached() -> bool:
    """Whether numba's cache holds the HHT core kernels (the largest set, compiled last) for
    the source as it is now.

    numba keeps a cache index per kernel that it ignores when the source file's stamp (mtime,
    size) or numba's version differ: an index left by an older checkout counts as cold here
    too, so the compile message is not skipped before a minute of silent compiling. The index
    is read with numba's own reader (a private API: a numba without it falls back to "an index
    file exists")."""
    from agent.monitor.hht import core

    kernels = [
        obj
        for obj in vars(core).values()
        if getattr(getattr(obj, "py_func", None), "__module__", None) == core.__name__
    ]
    try:
        indexes = [k._cache._cache_file for k in kernels if getattr(k, "_cache", None)]
        return any(_fresh(index) for index in indexes)
    except AttributeError:
        return _index_file_exists(core.__file__)


def _fresh(index) -> bool:
    try:
        return bool(index._load_index())
    except Exception:  # an unreadable index: numba would recompile as well
        return False


def _index_file_exists(core_file: str) -> bool:
    from numba.core import config as numba_config

    src = Path(core_file).resolve()
    pattern = f"{src.stem}.*.nbi"
    if numba_config.CACHE_DIR:  # numba names the folder after the source's, plus a hash
        return any(Path(numba_config.CACHE_DIR).glob(f"**/{pattern}"))
    where = src.parent / "__pycache__"
    return where.is_dir() and any(where.glob(pattern))


class Heartbeat:
    """Prints ``line()`` every ``every_s`` seconds from a daemon thread until stopped."""

    def __init__(self, line: Callable[[], str], every_s: float = HEARTBEAT_S, stream=None):
        self.line = line
        self.every_s = every_s
        self.stream = stream or sys.stdout
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="siloquake-heartbeat", daemon=True)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(1.0)

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            text = self.line()
            if text:
                print(text, file=self.stream, flush=True)


def ensure_compiled(scenario: str = "model-400-quake", hht: bool = True, say=print) -> bool:
    """Compile (and cache) the simulator's and the agent's kernels if the cache is cold.

    Returns True when it compiled. Prints :data:`MESSAGE` first and a line every
    :data:`HEARTBEAT_S` seconds while compiling.
    """
    if kernels_cached():
        return False
    from agent.monitor.config import AgentConfig
    from agent.monitor.pipeline import BinPipeline
    from drivers.sim_drivers import SimulatedDrivers

    say(MESSAGE)
    t0 = time.monotonic()
    with Heartbeat(lambda: f"  still compiling ({time.monotonic() - t0:.0f} s)"):
        drivers = SimulatedDrivers(scenario, seed=0, start_ns=0)
        pipe = BinPipeline(AgentConfig(), drivers.channel_infos(), start_ns=0, hht=hht)
        for batch in drivers.blocks(WARMUP_SIM_S):
            for block in batch:
                pipe.ingest(block)
    say(f"  kernels compiled and cached in {time.monotonic() - t0:.0f} s")
    return True
