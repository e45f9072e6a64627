"""The Rerun view in a process of its own: the agent hands it Steps through a bounded channel.

:class:`ViewProcess` has the interface the agent needs of a view (``submit``, ``close``,
``errors``, ``dropped``, ``stats``, ``rrd_files``, ``wait_ready``) and runs a
:class:`agent.view.viewer.RerunView` in a child process (``python -m agent.view.process``), so
decimating, logging and Rerun's own encoding never compete with the estimators for the agent's
interpreter, and a view that crashes or hangs cannot take monitoring with it.

The channel: :meth:`ViewProcess.submit` puts the step into the same bounded drop-oldest queue the
view itself uses (:class:`agent.view.feed.StepQueue`: alerts, quality changes and levels of a
dropped step are kept) and returns at once. A sender thread takes everything queued, pickles it as
one message and writes it to a local socket pair (``multiprocessing.connection`` framing); while
the child does not read (busy, hung, dead) the write waits on that thread only and the queue
drops its oldest steps. The child reads every message at once into its own view's drop-oldest
queue. Why a socket and not shared memory: docs/viewer.md (measured).

A child that dies (killed, crashed) is reported (``errors``, so ``AgentSummary.viewer_errors``
and stderr) and started again after a back-off (1 s doubling to 30 s, back to 1 s after a minute
alive). The new child writes a new file, never over the old one: with rotation the next free
number, else ``<stem>.restart<k>.rrd``; all files carry one recording id, so they open together
as one recording. The first file of a killed child has no footer: Rerun reads what was flushed.
"""

from __future__ import annotations

import os
import pickle
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

from agent.view.config import ViewerConfig, ViewerError, check_sink
from agent.view.feed import StepQueue
from agent.view.plain import from_plain, to_plain
from agent.view.sink import RrdFiles
from drivers import wire

if TYPE_CHECKING:
    from agent.monitor.pipeline import Step

STATUS_EVERY_S = 0.5  # wall time between the child's status messages
# The agent's side holds steps only while the child does not read (busy, restarting): 400 blocks
# (a step of a read counts its blocks), ~2 s of a 16-accelerometer bin; the child's own queue
# (ViewerConfig.queue_steps) absorbs the view's stalls. The sender wakes every SEND_EVERY_S and
# sends what queued meanwhile as one message: waking per step would hand the interpreter back
# and forth with the agent's loop for each one.
AGENT_QUEUE_STEPS, SEND_EVERY_S = 400, 0.05
RESTART_MIN_S, RESTART_MAX_S, HEALTHY_S = 1.0, 30.0, 60.0  # restart back-off


class SendLedger:
    """Steps handed to the current view child and not yet accounted for, so that a batch lost
    as the child dies is counted dropped once: by the sender, whose write failed, or by the
    watcher of the child's exit, whichever comes first (they run on two threads, under one
    lock held by the caller)."""

    def __init__(self) -> None:
        self.sent = 0
        self.child = 0  # which child the count is for

    def hand(self, n: int) -> int:
        """``n`` steps handed to the child; returns the child's number, for :meth:`failed`."""
        self.sent += n
        return self.child

    def failed(self, child: int, n: int) -> int:
        """The write of ``n`` steps to child ``child`` failed: the steps to count dropped (0
        if that child's end was accounted already, which counted them)."""
        if child != self.child:
            return 0
        self.sent -= n
        return n

    def ended(self, logged: int, dropped: int, died: bool) -> int:
        """The child ended, having logged and dropped so many: the steps it lost (if it died)."""
        lost = max(0, self.sent - logged - dropped) if died else 0
        self.sent = 0
        self.child += 1
        return lost


class ViewProcess:
    """A :class:`~agent.view.viewer.RerunView` in a child process, fed without ever blocking.

    Parameters are those of ``RerunView`` (``rrd``, ``spawn``, ``connect``, ``web``, ports,
    ``config``, ``geometry``, ``rrd_rotate_s``, ``rrd_max_mb``), plus ``restart`` (start a new
    child when one dies; default True) and ``queue_steps`` (the agent-side queue, default
    ``config.queue_steps``).
    """

    def __init__(
        self,
        channels: Sequence[wire.ChannelInfo],
        bin_id: str,
        *,
        start_ns: int,
        config: ViewerConfig | None = None,
        restart: bool = True,
        **view_kw: Any,
    ) -> None:
        self.config = config or ViewerConfig()
        check_sink(view_kw.get("rrd"), view_kw.get("spawn", False), view_kw.get("connect"),
                   view_kw.get("web", False))  # fmt: skip
        self._files = None
        if view_kw.get("rrd") is not None:
            view_kw["rrd"] = os.fspath(view_kw["rrd"])  # names only: the child writes them
            self._files = RrdFiles(view_kw["rrd"], view_kw.get("rrd_rotate_s"),
                                   view_kw.get("rrd_max_mb"))  # fmt: skip
        self._spec = {
            "channels": list(channels),
            "bin_id": str(bin_id),
            "start_ns": int(start_ns),
            "config": self.config,
            "recording_id": str(uuid.uuid4()),  # one id for every child: the files merge
            **view_kw,
        }
        self.restart = bool(restart)
        self._cond = threading.Condition()
        self.queue = StepQueue(
            min(self.config.queue_steps, AGENT_QUEUE_STEPS), self.config.events_max, self._cond
        )
        self.errors: list[str] = []  # append-only: the runtime takes new ones by count
        self.rrd_files: list[str] = []
        self.restarts = 0
        self.url: str | None = None
        self.startup_error: ViewerError | None = None
        self.pid: int | None = None
        self.process_rss_mb = 0.0  # peak resident memory of a view child (MB)
        self._child: dict[str, Any] = {}  # newest status of the current child
        # totals of the children that ended
        self._done: dict[str, float] = dict.fromkeys(
            ("dropped", "events_dropped", "logged_steps", "busy_s", "fits"), 0
        )
        self._ready = threading.Event()
        self._final = threading.Event()
        self._closing = False
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._started = 0.0
        self._ledger = SendLedger()  # steps handed to the current child
        self.send_cpu_s = 0.0  # CPU of the sender thread: pickling and writing (agent side)
        self._send_lock = threading.Lock()  # one writer on the channel at a time
        self._backoff = RESTART_MIN_S
        self._start_child()
        self._sender = threading.Thread(target=self._send_loop, name="siloquake-view-send",
                                        daemon=True)  # fmt: skip
        self._sender.start()

    # ------------------------------------------------------------------ agent side API
    def submit(self, step: Step) -> None:
        """Hand ``step`` to the view and return at once (drop-oldest when the view lags)."""
        self.queue.put(step)

    @property
    def dropped(self) -> int:
        return int(self.queue.dropped + self._done["dropped"] + self._child.get("dropped", 0))

    def wait_ready(self, timeout_s: float = 30.0) -> bool:
        """Wait until the child's sink is open; raises the :class:`ViewerError` that stopped
        it, False on timeout."""
        if not self._ready.wait(timeout_s):
            return False
        if self.startup_error is not None:
            raise self.startup_error
        return True

    def stats(self) -> dict[str, float]:
        """Counters of the agent side (submitted, dropped there) and of the child views."""
        with self._cond:
            child = dict(self._child.get("stats", {}))
            return {
                "submitted": self.queue.submitted,
                "dropped": self.dropped,
                "dropped_in_agent": self.queue.dropped,
                "events_dropped": int(
                    self.queue.events_dropped
                    + self._done["events_dropped"]
                    + child.get("events_dropped", 0)
                ),
                "logged_steps": int(self._done["logged_steps"] + child.get("logged_steps", 0)),
                "queued": len(self.queue.steps),
                "busy_s": self._done["busy_s"] + float(child.get("busy_s", 0.0)),
                "fits": self._done["fits"] + int(child.get("fits", 0)),
                "rrd_files": len(self.rrd_files),
                "restarts": self.restarts,
                "process_rss_mb": self.process_rss_mb,
                "send_cpu_s": self.send_cpu_s,
            }

    def close(self, timeout_s: float = 10.0) -> bool:
        """Hand over what is queued, let the child close its view within ``timeout_s`` (flush,
        .rrd footer, stop its server) and end it. True if everything was logged and closed."""
        t_end = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            if self._closing:
                return True
            self._closing = True
            self.queue.closed = True
            self._cond.notify_all()
        self._sender.join(max(0.1, 0.5 * (t_end - time.monotonic())))
        ok = not self._sender.is_alive() and not self.queue.steps
        conn = self._conn
        # A sender still blocked in a write means the child does not read: no close message
        # then (it would interleave with the blocked write), the child is ended below.
        grace = 0.0  # time for the child to end after its own close (flush, footer)
        if conn is not None and self._send_lock.acquire(timeout=0.5):
            try:
                conn.send_bytes(pickle.dumps(("close", max(0.5, t_end - time.monotonic()))))
                grace = 5.0
            except OSError:
                ok = False
            finally:
                self._send_lock.release()
        else:
            ok = False
        self._final.wait(max(0.5, t_end - time.monotonic()) + grace)
        ok = ok and bool(self._child.get("closed_ok"))
        proc = self._proc
        if proc is not None:
            try:
                proc.wait(max(0.1, t_end - time.monotonic()) + grace)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
                ok = False
                self._error("the view process did not end after closing: killed")
        with self._cond:
            self.queue.discard()
        return ok and self.startup_error is None

    def kill_child_for_test(self) -> None:
        """SIGKILL the current child (tests of the restart)."""
        if self._proc is not None:
            self._proc.kill()

    # ------------------------------------------------------------------ children
    def _error(self, text: str) -> None:
        with self._cond:
            if len(self.errors) < 50:
                self.errors.append(text)

    def _next_rrd(self) -> tuple[str | None, int]:
        """(sink path, first file number) for a child: never a file that exists. A restarted
        child without rotation writes ``<stem>.restart<k>.rrd``; with rotation, the next free
        number."""
        files = self._files
        if files is None or self.restarts == 0:
            return (files.path if files else None), 0
        if files.rotating:
            return files.path, files.next_free_index()
        root, ext = os.path.splitext(files.path)
        k = self.restarts
        while os.path.exists(f"{root}.restart{k}{ext or '.rrd'}"):
            k += 1
        return f"{root}.restart{k}{ext or '.rrd'}", 0

    def _start_child(self) -> None:
        ours, theirs = socket.socketpair()
        rrd, first = self._next_rrd()
        spec = dict(self._spec, rrd_first_index=first)
        if rrd is not None:
            spec["rrd"] = rrd
        try:
            # Its own session: a Ctrl-C meant for the agent must not kill the view before the
            # agent closes it (footer); if the agent dies, the child sees end-of-file and closes.
            proc = subprocess.Popen(
                [sys.executable, "-m", "agent.view.process", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, start_new_session=True,
            )  # fmt: skip
        finally:
            theirs.close()
        conn = Connection(ours.detach())
        conn.send_bytes(pickle.dumps(spec, protocol=pickle.HIGHEST_PROTOCOL))
        with self._cond:
            self._proc, self._conn, self.pid = proc, conn, proc.pid
            self._child = {}
            self._final.clear()
            self._started = time.monotonic()
            self._cond.notify_all()
        threading.Thread(target=self._receive_loop, args=(proc, conn), daemon=True,
                         name="siloquake-view-recv").start()  # fmt: skip

    def _receive_loop(self, proc: subprocess.Popen, conn: Connection) -> None:
        """Status messages of one child until it ends; then report it and start another."""
        seen_errors = 0
        while True:
            try:
                msg = pickle.loads(conn.recv_bytes())
            except (EOFError, OSError, pickle.UnpicklingError):
                break
            with self._cond:
                self._child = msg
                self.process_rss_mb = max(self.process_rss_mb, float(msg.get("rss_mb", 0.0)))
                for f in msg.get("rrd_files", ()):
                    if f not in self.rrd_files:
                        self.rrd_files.append(f)
                self.url = msg.get("url") or self.url
            for text in msg.get("errors", [])[seen_errors:]:
                self._error(text)
            seen_errors = max(seen_errors, len(msg.get("errors", [])))
            if msg.get("startup_error") and self.startup_error is None:
                self.startup_error = ViewerError(msg["startup_error"])
            if msg.get("ready"):
                self._ready.set()
            if msg.get("final"):
                self._final.set()
        code = proc.wait()
        conn.close()
        with self._cond:
            last = self._child
            for k in self._done:
                self._done[k] += last.get(k, last.get("stats", {}).get(k, 0))
            # died: what it was sent and never logged is lost
            self._done["dropped"] += self._ledger.ended(
                last.get("logged_steps", 0), last.get("dropped", 0), not last.get("final")
            )
            path = self._spec.get("rrd")
            if path is not None and not self.rrd_files and os.path.exists(path):
                self.rrd_files.append(path)  # killed before it reported its file
            self._child = {"closed_ok": last.get("closed_ok", False)} if last.get("final") else {}
            closing = self._closing
            self._conn = None
        if closing and last.get("final"):
            self._final.set()
            return
        how = f"signal {-code}" if code < 0 else f"code {code}"
        if closing or not self.restart or self.startup_error is not None:
            self._error(f"Rerun view process {proc.pid} exited with {how}")
            self._final.set()
            self._ready.set()
            return
        wait = self._backoff if time.monotonic() - self._started < HEALTHY_S else RESTART_MIN_S
        self._backoff = min(RESTART_MAX_S, 2 * wait)
        self._error(
            f"Rerun view process {proc.pid} exited with {how}: restarting it in {wait:g} s "
            "(monitoring goes on; steps meanwhile are dropped oldest first)"
        )
        time.sleep(wait)
        with self._cond:
            if self._closing:
                self._final.set()
                return
            self.restarts += 1
        try:
            self._start_child()
        except OSError as exc:
            self._error(f"Rerun view process could not be started again: {exc}")
            self._final.set()

    def _send_loop(self) -> None:
        """Agent side: take what is queued, one pickled message per batch, to the child."""
        while True:
            if not self._closing:
                time.sleep(SEND_EVERY_S)  # steps gather meanwhile (the queue is bounded)
            with self._cond:
                while not (self.queue.pending() and self._conn is not None) and not (
                    self._closing and (not self.queue.pending() or self._conn is None)
                ):
                    self._cond.wait(0.2)
                if self._closing and (not self.queue.pending() or self._conn is None):
                    return
                batch, events, kept = self.queue.take()
                conn = self._conn
                child = self._ledger.hand(len(batch))
            t0 = time.thread_time()
            plain = to_plain(batch, events, kept)  # the child imports no estimator to read it
            data = pickle.dumps(("steps", *plain), protocol=pickle.HIGHEST_PROTOCOL)
            self.send_cpu_s += time.thread_time() - t0  # the channel's cost to the agent
            try:
                t0 = time.thread_time()
                with self._send_lock:
                    conn.send_bytes(data)  # waits while the child does not read: here only
                self.send_cpu_s += time.thread_time() - t0
            except (OSError, TypeError):
                # TypeError: the receiver closed this connection while the write waited
                # (multiprocessing then writes to handle None); either way the child is gone,
                # and this thread must live on for the next child
                with self._cond:  # the child is gone: what it did not get is dropped
                    self.queue.dropped += self._ledger.failed(child, len(batch))
                    self.queue.events_dropped += len(events)
                    if self._conn is conn:
                        self._conn = None
                time.sleep(0.05)


# ---------------------------------------------------------------------- child process
def _rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _status(view: Any, **extra: Any) -> bytes:
    msg = {
        "stats": view.stats() if view is not None else {},
        "dropped": view.dropped if view is not None else 0,
        "errors": list(view.errors) if view is not None else [],
        "rrd_files": list(view.rrd_files) if view is not None else [],
        "url": view.url if view is not None else None,
        "rss_mb": _rss_mb(),
        **extra,
    }
    if view is not None:
        for k in ("events_dropped", "logged_steps"):
            msg[k] = msg["stats"].get(k, 0)
        if view.startup_error is not None:
            msg["startup_error"] = str(view.startup_error)
        msg["ready"] = view._ready.is_set()
    return pickle.dumps(msg)


def child_main(fd: int) -> int:
    """The view process: read the spec, run a RerunView, feed it from the channel, report."""
    conn = Connection(fd)
    spec = pickle.loads(conn.recv_bytes())
    from agent.view.viewer import RerunView

    send_lock = threading.Lock()

    def send(payload: bytes) -> None:
        with send_lock:
            conn.send_bytes(payload)

    try:
        view = RerunView(
            spec.pop("channels"), spec.pop("bin_id"), start_ns=spec.pop("start_ns"), **spec
        )
    except Exception as exc:
        send(_status(None, startup_error=str(exc), ready=True, final=True, closed_ok=False,
                     errors=[f"startup: {exc}"]))  # fmt: skip
        return 1
    stop = threading.Event()

    def report() -> None:
        while not stop.wait(STATUS_EVERY_S):
            try:
                send(_status(view))
            except OSError:
                return

    threading.Thread(target=report, daemon=True).start()
    try:
        send(_status(view))
    except OSError:
        pass
    timeout_s = 10.0
    while True:
        try:
            msg = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            break  # the agent is gone: close the file properly and end
        if msg[0] == "close":
            timeout_s = float(msg[1])
            break
        steps, events, kept = from_plain(*msg[1:])
        if events or kept:
            view.queue.put_kept(events, kept)
        for s in steps:
            view.submit(s)
    ok = view.close(timeout_s=timeout_s)
    stop.set()
    try:
        send(_status(view, final=True, closed_ok=ok))
    except OSError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(child_main(int(sys.argv[1])))
