"""Where the view goes: numbered ``.rrd`` files and their rotation, the ``rerun`` server process.

:class:`RrdFiles` names the files of an ``rrd=PATH`` sink and cuts them (by run time or size);
:class:`RerunServer` starts the ``rerun`` binary bound to 127.0.0.1 (native viewer or web viewer +
gRPC server) and stops it. Both are used on the view's worker thread (docs/viewer.md).
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

from agent.view.config import ViewerConfig, ViewerError
from drivers.errors import plain_text

if TYPE_CHECKING:  # no rerun import at run time: the agent names the files of its view process
    import rerun as rr


class RrdFiles:
    """The ``.rrd`` file(s) of one view: ``path`` itself, or with rotation (``rotate_s`` s of run
    time and/or ``max_mb`` MB = 1e6 bytes on disk) ``<stem>.0000.rrd``, ``<stem>.0001.rrd``, ...
    beside it, starting at number ``first_index``. :attr:`files` lists those written."""

    def __init__(
        self,
        path: str | os.PathLike,
        rotate_s: float | None = None,
        max_mb: float | None = None,
        first_index: int = 0,
    ) -> None:
        for name, v, unit in (("rrd_rotate_s", rotate_s, "s"), ("rrd_max_mb", max_mb, "MB")):
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ViewerError(f"{name} must be a positive number ({unit}), got {v!r}")
        self.path = os.fspath(path)
        self.rotate_s = None if rotate_s is None else float(rotate_s)
        self.max_bytes = None if max_mb is None else float(max_mb) * 1e6
        self.index = int(first_index)
        self.next_rotate_t_s = math.inf if self.rotate_s is None else self.rotate_s
        self.files: list[str] = []
        self.rotations_failed = 0
        self.deadline = math.inf  # monotonic time after which no rotation starts (closing)

    @property
    def rotating(self) -> bool:
        return self.rotate_s is not None or self.max_bytes is not None

    def next_free_index(self) -> int:
        """The first file number whose file does not exist (a restarted view starts there)."""
        k = 0
        while os.path.exists(self.path_of(k)):
            k += 1
        return k

    def path_of(self, index: int) -> str:
        """Path of the ``index``-th file: the path itself without rotation, else
        ``<stem>.<index:04d><suffix>`` beside it."""
        if not self.rotating:
            return self.path
        root, ext = os.path.splitext(self.path)
        return f"{root}.{int(index):04d}{ext or '.rrd'}"

    def open(self, rec: rr.RecordingStream, blueprint: Any) -> None:
        """Open the first file (a file sink opens at once: an unwritable path fails here)."""
        path = self.path_of(self.index)
        try:
            rec.save(path, default_blueprint=blueprint)
        except RuntimeError as exc:
            raise ViewerError(f"cannot write the Rerun recording {path}: {exc}") from exc
        self.files.append(path)

    def due(self, data_t_s: float, check_size: bool) -> bool:
        """A cut is due: the data passed the next multiple of ``rotate_s``, or (``check_size``)
        the current file reached ``max_mb``."""
        if not self.rotating:
            return False
        if data_t_s > self.next_rotate_t_s:
            return True
        if check_size and self.max_bytes is not None:
            try:
                return os.path.getsize(self.files[-1]) >= self.max_bytes
            except OSError:
                return False
        return False

    def rotate(self, drawer: Any) -> None:
        """Right after a send: start the next numbered file when it is due.

        ``save`` to a new path hands everything pending to the old file, finalises it (footer)
        and opens the new one, which gets the recording's properties, the static content and
        the blueprint again (``drawer.log_properties_and_static``), so it reads on its own. A
        failure (disk full, directory gone) keeps writing to the current file and is counted
        (:attr:`rotations_failed`, and in ``drawer.errors``).
        """
        if not self.rotating or time.monotonic() > self.deadline:
            return
        if not self.due(drawer.data_t_s, check_size=True):
            return
        if self.rotate_s is not None:
            self.next_rotate_t_s = (math.floor(drawer.data_t_s / self.rotate_s) + 1) * self.rotate_s
        path = self.path_of(self.index + 1)
        try:
            drawer.rec.flush(timeout_sec=10.0)
            drawer.rec.save(path, default_blueprint=drawer.blueprint)
        except Exception as exc:
            self.rotations_failed += 1
            drawer._error(f"rotation to {path}: {exc}")
            return
        self.index += 1
        self.files.append(path)
        drawer.log_properties_and_static(max(drawer.sent_t_s, 0.0))


class RerunServer:
    """The ``rerun`` binary bound to 127.0.0.1: a web viewer + gRPC server (``web``) or a native
    viewer, with the memory limits of ``config``. :meth:`start` returns once it listens (or
    raises :class:`ViewerError`), :meth:`stop` ends it."""

    def __init__(self, config: ViewerConfig, *, web: bool, grpc_port: int, web_port: int) -> None:
        self.config = config
        self.web = bool(web)
        self.grpc_port = int(grpc_port)
        self.web_port = int(web_port)
        self.proc: subprocess.Popen | None = None
        self.stopping = False
        self._lock = threading.Lock()

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    def start(self) -> None:
        """Start ``rerun`` bound to loopback and wait until it listens."""
        web, grpc_port, web_port = self.web, self.grpc_port, self.web_port
        exe = rerun_executable()
        c = self.config
        args = [exe, "--bind", "127.0.0.1", "--port", str(grpc_port),
                "--server-memory-limit", c.server_memory_limit]  # fmt: skip
        if web:
            args += ["--serve-web", "--web-viewer-port", str(web_port)]
        else:
            args += ["--memory-limit", c.memory_limit, "--expect-data-soon"]
        ports = [grpc_port] + ([web_port] if web else [])
        busy = [p for p in ports if port_open(p)]
        if busy:
            raise ViewerError(f"port(s) {busy} on 127.0.0.1 already in use: choose free ports")
        with self._lock:
            if self.stopping:
                raise ViewerError("closed before the viewer started")
            try:
                proc = self.proc = subprocess.Popen(
                    args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE, start_new_session=True,
                )  # fmt: skip
            except OSError as exc:
                raise ViewerError(f"could not start the rerun viewer ({exe}): {exc}") from exc
        deadline = time.monotonic() + 15.0
        while not all(port_open(p) for p in ports):
            if proc.poll() is not None:
                self._exited(proc, f"before listening on 127.0.0.1:{ports}")
            if time.monotonic() > deadline or self.stopping:
                self.stop()
                raise ViewerError(f"rerun did not listen on 127.0.0.1:{ports} within 15 s")
            time.sleep(0.05)
        if not web:
            # The native viewer opens its gRPC port before its window; without a display it
            # exits right after (winit error): give it a moment to say so.
            grace = time.monotonic() + 1.5
            while time.monotonic() < grace and proc.poll() is None and not self.stopping:
                time.sleep(0.05)
            if proc.poll() is not None:
                self._exited(proc, f"right after listening on 127.0.0.1:{ports}")
        # drain stderr so a chatty viewer never blocks on a full pipe
        threading.Thread(target=_drain, args=(proc.stderr,), daemon=True).start()

    def _exited(self, proc: subprocess.Popen, when: str) -> None:
        """Raise ViewerError for a rerun server that exited ``when``, with its last words."""
        err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        self.stop()
        raise ViewerError(
            f"rerun exited with code {proc.returncode} {when} "
            f"(no display for spawn=True?): {plain_text(err)[-400:]}"
        )

    def stop(self) -> None:
        with self._lock:
            p, self.proc = self.proc, None
        if p is None:
            return
        if p.poll() is None:
            p.terminate()  # the server we started (its own session: nothing else is signalled)
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        if p.stderr is not None:
            p.stderr.close()


def rerun_executable() -> str:
    """The ``rerun`` binary of the installed rerun-sdk.

    The binary itself, not the ``rerun`` console script: that script is a Python wrapper that
    runs the binary as a child, and stopping the wrapper would leave the server running.
    """
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return env
    try:
        import rerun_cli

        cand = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
        if sys.platform.startswith("win"):
            cand += ".exe"
        if os.path.isfile(cand) and os.access(cand, os.X_OK):
            return cand
    except ImportError:
        pass
    import shutil

    found = shutil.which("rerun")
    if not found:
        raise ViewerError("the rerun command-line tool (rerun-sdk) is not installed")
    return found


def port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def _drain(stream: Any) -> None:
    try:
        for _ in iter(lambda: stream.read(65536), b""):
            pass
    except (OSError, ValueError):
        pass
