"""Rerun visualisation of one bin: :class:`~agent.monitor.pipeline.Step` objects in, Rerun out.

This module puts the parts together (one job each): :mod:`agent.view.config` (settings),
:mod:`agent.view.feed` (the bounded drop-oldest queue), :mod:`agent.view.draw`,
:mod:`agent.view.style` and :mod:`agent.view.blueprint` (what is drawn), :mod:`agent.view.sink`
(``.rrd`` files and rotation, the ``rerun`` process). :mod:`agent.view.process` runs a
:class:`RerunView` in a process of its own, which is how ``siloquake agent`` uses it.

One job: draw what :class:`agent.monitor.pipeline.BinPipeline` produced. Nothing here feeds back
into the estimates, and nothing here may slow them down: :meth:`RerunView.submit` appends the step
to a bounded drop-oldest queue and returns at once; a worker thread connects, decimates and logs. A
viewer that is slow, gone or unreachable (Rerun's gRPC sink can block, upstream issue 12620; in
0.41 ``connect_grpc`` itself waits ~5 s when nothing listens) costs dropped display steps
(counted in :attr:`RerunView.dropped`), never estimation time.
Alerts and data-quality changes of dropped steps are kept (their own bounded queue), so the text
logs stay complete unless far more than ``ViewerConfig.events_max`` of them pile up.

Sinks (same content in all): ``rrd=PATH`` (headless .rrd recording, finalised by :meth:`close`),
``spawn=True`` (native viewer), ``connect=URL`` (a running viewer or server, gRPC url) or
``web=True`` (gRPC server + web viewer). ``spawn`` and ``web`` start the ``rerun`` command-line
tool bound to 127.0.0.1 (the Python ``serve_grpc``/``serve_web_viewer`` of rerun-sdk 0.41 listen
on 0.0.0.0, i.e. on every interface, and have no bind option), with explicit memory limits. The
blueprint (layout) travels with every sink as its default blueprint.

Time: one timeline ``time``, a duration on the pipeline's run clock (seconds since
``start_ns``, the run's origin, the same ``t_s`` the pipeline and the alert journal use); the
run's absolute start is sent as the recording start time.

Entity tree (what each view shows and its limits: docs/viewer.md):

* ``accel/<channel>``: accelerograms, min/max envelope per ``accel_bin_s`` bin (2 points per bin at
  the true sample times of the minimum and maximum), aggregation ``MinMax`` in the viewer;
* ``levels/<channel>``: quake-band RMS per block (m/s^2);
* ``mass/*``, ``flow/*``: remaining ore mass and flow with +-1 sigma lines;
* ``support/*``: normalised support residual and thesis-comparison error;
* ``excitation/*``: reconstructed excitation force (N) and its load factor F/(M g) (RMS);
* ``thesis/*``: measured mean acceleration beside the load cells vs the thesis-mode prediction;
* ``freq/*``: identified and nominal natural frequency, HHT dominant frequency per channel;
* ``hht/spectrogram/*``: Hilbert spectrum of the last ``spectrogram_history_s`` as an image
  (max over all channels, and per focus channel), dB re 1 m/s^2;
* ``hht/marginal/<channel>/average``, ``.../eq5_1_fit``: running-average marginal spectrum and its
  Eq 5-1 fit (thesis 5.3, phi(f) = k1 e^(k2 f) + k3 e^(k4 f)), refitted every ``fit_every_s``;
* ``alerts``, ``quality``, ``hht/fit_log``: text logs;
* ``bin/*``: 3D outline of hopper and frame, sensors coloured by their quake-band level.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import rerun as rr
import rerun.blueprint as rrb

from agent.view.blueprint import make_blueprint
from agent.view.config import APPLICATION_ID, TIMELINE, ViewerConfig, ViewerError, check_sink
from agent.view.draw import Drawer, _Envelope
from agent.view.feed import StepQueue
from agent.view.sink import RerunServer, RrdFiles
from agent.view.style import alert_level, alert_text, bin_outline, level_colors, quality_level
from drivers import wire

if TYPE_CHECKING:  # the view process draws plain copies (agent.view.plain)
    from agent.monitor.pipeline import Step

__all__ = [
    "APPLICATION_ID", "TIMELINE", "RerunView", "ViewerConfig", "ViewerError", "_Envelope",
    "alert_level", "alert_text", "bin_outline", "feed", "level_colors", "quality_level",
]  # fmt: skip


class RerunView:
    """Draw pipeline Steps in Rerun, off the estimation path.

    Parameters
    ----------
    channels : the bin's channel metadata (``drivers.wire.ChannelInfo``; accelerometers get an
        accelerogram each and a sensor point at ``position_m``).
    bin_id : bin identifier (recording name and 3D root label).
    start_ns : the run's time origin (``BinPipeline.start_ns``, acquisition clock ns); all times
        are logged as durations since it on the timeline ``time``.
    rrd, spawn, connect, web : the sink, exactly one. ``rrd`` = path of a .rrd file;
        ``spawn`` = start a native viewer (needs a display); ``connect`` = gRPC url of a running
        viewer/server (``rerun+http://127.0.0.1:9876/proxy``); ``web`` = start a gRPC server and
        a web viewer on 127.0.0.1 and print the viewer URL (:attr:`url`).
    grpc_port, web_port : ports for ``spawn``/``web`` (defaults 9876 and 9090).
    config : :class:`ViewerConfig`.
    geometry : optional bin geometry for the 3D outline (see :func:`bin_outline`).
    start_worker : False keeps the worker paused until :meth:`resume` (for tests of the queue).
    rrd_rotate_s, rrd_max_mb : rotation of the ``rrd`` file (None: one file). With either set,
        the view writes numbered files ``<stem>.0000.rrd``, ``<stem>.0001.rrd``, ... beside
        ``rrd`` and starts the next one at the first send after the run clock has passed the
        next multiple of ``rrd_rotate_s`` (s of acquisition time; the cut is made at the
        first step past it) or the current file has reached ``rrd_max_mb`` on disk (MB = 1e6
        bytes; checked after each send, and the SDK writes in batches of up to ~1 MiB, so a
        file overshoots by up to about a batch). Each file is complete on its own (footer,
        recording properties, static content and default blueprint, the same recording id so
        that files opened together merge); :attr:`rrd_files` lists them.
    """

    def __init__(
        self,
        channels: Sequence[wire.ChannelInfo],
        bin_id: str,
        *,
        start_ns: int,
        rrd: str | os.PathLike | None = None,
        spawn: bool = False,
        connect: str | None = None,
        web: bool = False,
        grpc_port: int = 9876,
        web_port: int = 9090,
        config: ViewerConfig | None = None,
        geometry: Any | None = None,
        start_worker: bool = True,
        rrd_rotate_s: float | None = None,
        rrd_max_mb: float | None = None,
        rrd_first_index: int = 0,
        recording_id: str | None = None,
    ) -> None:
        check_sink(rrd, spawn, connect, web)
        for name, v in (("rrd_rotate_s", rrd_rotate_s), ("rrd_max_mb", rrd_max_mb)):
            if v is not None and rrd is None:
                raise ViewerError(f"{name} needs an rrd=PATH sink")
        self._files = (
            None if rrd is None else RrdFiles(rrd, rrd_rotate_s, rrd_max_mb, rrd_first_index)
        )
        self.rrd_files: list[str] = self._files.files if self._files is not None else []
        self.config = config or ViewerConfig()
        self.channels = list(channels)
        self.bin_id = str(bin_id)
        self.start_ns = int(start_ns)
        self.accels = [c for c in self.channels if c.quantity == "accel"]
        info = {c.channel_id: c for c in self.channels}
        focus = self.config.focus_channels
        if focus is None:
            hop = [c.channel_id for c in self.accels if c.location == "hopper"]
            focus = tuple(hop[:1] or [c.channel_id for c in self.accels[:1]])
        unknown = [f for f in focus if f not in info]
        if unknown:
            raise ViewerError(f"focus_channels not among the channels: {unknown}")
        self.focus = tuple(focus)
        self.url: str | None = None

        # ---- counters and queue
        self.logged_steps = 0
        self.busy_s = 0.0  # worker time spent decimating and logging
        self.errors: list[str] = []  # first few logging errors (the worker never dies on one)
        self._cond = threading.Condition()
        self.queue = StepQueue(self.config.queue_steps, self.config.events_max, self._cond)
        self._paused = not start_worker
        self._busy = False
        self._force_send = False
        self._stopping = False
        self._deadline = math.inf

        # ---- recording, drawing and sink
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.rec.set_log_time_enabled(False)  # one timeline: the run clock
        self.blueprint = self.make_blueprint()
        si = self.config.send_interval_s
        self.draw = Drawer(
            self.rec, self.config, self.channels, self.bin_id, self.start_ns, self.focus,
            send_interval_s=float(si) if si is not None else (5.0 if rrd is not None else 1.0),
            geometry=geometry, errors=self.errors,
        )  # fmt: skip
        self.draw.blueprint = self.blueprint
        self.startup_error: ViewerError | None = None
        self._ready = threading.Event()
        self._connect: str | None = None
        self.server: RerunServer | None = None
        if self._files is not None:
            self._files.open(self.rec, self.blueprint)
        elif connect is not None:
            self._connect = self.url = str(connect)
        else:
            # Connecting and starting a viewer can take seconds (rerun's connect_grpc waits up to
            # ~5 s for an unreachable viewer): the worker does it, never the caller.
            self.server = RerunServer(self.config, web=web, grpc_port=grpc_port,
                                      web_port=web_port)  # fmt: skip
            self.url = self.server.grpc_url
            if web:
                from urllib.parse import quote

                self.url = f"http://127.0.0.1:{int(web_port)}/?url={quote(self.url, safe='')}"
        self._thread = threading.Thread(target=self._run, name="siloquake-rerun", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------ public API
    def submit(self, step: Step) -> None:
        """Queue ``step`` for display and return at once (never blocks on the viewer).

        When the queue is full the oldest step is dropped (:attr:`dropped` counts them); its
        alerts, quality changes and levels are kept.
        """
        self.queue.put(step)

    @property
    def dropped(self) -> int:
        return self.queue.dropped

    @property
    def events_dropped(self) -> int:
        return self.queue.events_dropped

    @property
    def submitted(self) -> int:
        return self.queue.submitted

    @property
    def _queue(self):  # the steps waiting (tests of the back-pressure policy)
        return self.queue.steps

    @property
    def _events(self):
        return self.queue.events

    @property
    def _server(self):  # the rerun process this view started, if running
        return self.server.proc if self.server is not None else None

    @property
    def fit_s(self) -> float:
        return self.draw.fit_s

    @property
    def fits(self) -> int:
        return self.draw.fits

    @property
    def rotations_failed(self) -> int:
        return self._files.rotations_failed if self._files is not None else 0

    def pause(self) -> None:
        """Stop the worker from taking steps (they queue, then drop oldest)."""
        with self._cond:
            self._paused = True

    def resume(self) -> None:
        with self._cond:
            self._paused = False
            self._cond.notify()

    def wait_ready(self, timeout_s: float = 30.0) -> bool:
        """Wait until the sink is open (viewer started/connected). Raises the
        :class:`ViewerError` that stopped it; False on timeout. Never needed for correctness:
        steps submitted meanwhile are queued."""
        if not self._ready.wait(timeout_s):
            return False
        if self.startup_error is not None:
            raise self.startup_error
        return True

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Block until the worker has logged everything queued (offline use only: never call
        this on the estimation path). Returns False on timeout or while paused."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.queue.pending() or self._busy:
                left = deadline - time.monotonic()
                if left <= 0 or self._paused or not self._thread.is_alive():
                    return False
                self._cond.wait(min(left, 0.05))
            return True

    def flush(self, timeout_s: float = 30.0) -> bool:
        """Block until everything submitted so far has been handed to the sink (offline use and
        tests; never on the estimation path). Returns False on timeout."""
        deadline = time.monotonic() + timeout_s
        if not self.wait_idle(timeout_s):
            return False
        with self._cond:
            self._force_send = True
            self._cond.notify_all()
            while self._force_send:
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._cond.wait(min(left, 0.05))
        try:
            self.rec.flush(timeout_sec=max(0.1, deadline - time.monotonic()))
        except Exception as exc:
            self.draw._error(f"flush: {exc}")
            return False
        return True

    @property
    def queued(self) -> int:
        return len(self.queue.steps)

    @property
    def rotating(self) -> bool:
        return self._files is not None and self._files.rotating

    def rrd_path(self, index: int) -> str:
        """Path of the ``index``-th file: ``rrd`` itself without rotation, else
        ``<stem>.<index:04d><suffix>`` beside it."""
        if self._files is None:
            raise ViewerError("this view has no rrd sink")
        return self._files.path_of(index)

    def stats(self) -> dict[str, float]:
        """Counters: submitted, dropped, events_dropped, logged_steps, queued, busy_s, fit_s."""
        with self._cond:
            return {
                "submitted": self.submitted,
                "dropped": self.dropped,
                "events_dropped": self.events_dropped,
                "logged_steps": self.logged_steps,
                "queued": len(self.queue.steps),
                "busy_s": self.busy_s,
                "fit_s": self.fit_s,
                "fits": self.fits,
                "rrd_files": len(self.rrd_files),
                "rotations_failed": self.rotations_failed,
            }

    def close(self, timeout_s: float = 10.0) -> bool:
        """Log what is queued (within ``timeout_s``; the rest is dropped and counted), flush,
        finalise the sink (an .rrd gets its footer) and stop a server started by this view.
        Returns True if the sink was open and everything queued was logged and flushed in
        time."""
        t_end = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            if self.queue.closed:
                return True
            self.queue.closed = True
            self._stopping = True
            if self.server is not None:
                self.server.stopping = True
            self._paused = False
            self._deadline = t_end - 0.3 * max(0.0, timeout_s)  # leave time for flush/disconnect
            if self._files is not None:
                self._files.deadline = self._deadline
            self._cond.notify()
        self._thread.join(max(0.0, t_end - time.monotonic()))
        ok = not self._thread.is_alive()
        with self._cond:
            if self.queue.steps:
                ok = False
                self.queue.discard()
        try:
            self.rec.flush(timeout_sec=max(0.1, t_end - time.monotonic()))
        except Exception as exc:  # unreachable viewer (flush timeout), .rrd not writable
            ok = False
            where = f" of {self.rrd_files[-1]}" if self.rrd_files else ""
            self.draw._error(f"flush{where}: {exc}")
        done = threading.Event()

        def _disconnect() -> None:
            try:
                self.rec.disconnect()  # closes files (footer) and gRPC connections
            finally:
                done.set()

        threading.Thread(target=_disconnect, name="siloquake-rerun-close", daemon=True).start()
        ok = done.wait(max(0.5, t_end - time.monotonic())) and ok
        if self.server is not None:
            self.server.stop()
        return ok and self.startup_error is None

    def __enter__(self) -> RerunView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def make_blueprint(self, active_tab: int = 0) -> rrb.Blueprint:
        """Layout: an overview tab (3D bin, alerts, estimates, spectra) and an accelerogram tab
        (``active_tab`` 0 or 1 is shown first)."""
        return make_blueprint(self.config, self.bin_id, self.focus, self.accels, active_tab)

    # ------------------------------------------------------------------------ worker
    def _open_sink(self) -> None:
        """Worker thread: connect or start the viewer, then log the run's static content."""
        if self._connect is not None:
            self.rec.connect_grpc(self._connect, default_blueprint=self.blueprint)
        elif self.server is not None:
            self.server.start()
            self.rec.connect_grpc(self.server.grpc_url, default_blueprint=self.blueprint)
            if self.server.web:
                print(f"Rerun web viewer: {self.url}", flush=True)
        self.draw.log_properties_and_static(0.0)

    def _run(self) -> None:
        try:
            self._open_sink()
        except Exception as exc:
            err = (
                exc if isinstance(exc, ViewerError) else ViewerError(f"{type(exc).__name__}: {exc}")
            )
            self.startup_error = err
            self.draw._error(f"startup: {err}")
            print(f"siloquake: Rerun view not started: {err}", file=sys.stderr, flush=True)
            self._ready.set()
            self._discard()
            return
        self._ready.set()
        last = 0.0
        while True:
            with self._cond:
                while not self._stopping and (self._paused or not self.queue.pending()):
                    if not self._paused and (self.draw.send_due() or self._force_send):
                        break  # buffered points waiting: send them even with no new steps
                    self._cond.wait(0.1)
                if self._stopping and time.monotonic() > self._deadline:
                    self.draw.flush_pending()
                    return
                batch, events, kept = self.queue.take()
                self._busy = bool(batch or events)
                if self._stopping and not batch and not events:
                    self.draw.flush_pending()
                    return
                force, stopping = self._force_send, self._stopping
            t0 = time.perf_counter()
            try:
                self.draw.process(batch, events, kept, force=force, stopping=stopping,
                                  cut=self._files if self.rotating else None)  # fmt: skip
            except Exception as exc:  # never let a display bug kill the worker
                self.draw._error(f"{type(exc).__name__}: {exc}")
            dt = time.perf_counter() - t0
            with self._cond:
                self.busy_s += dt
                self.logged_steps += len(batch)
                self._busy = False
                if force:
                    self._force_send = False
                self._cond.notify_all()
            if not self._stopping and self.config.batch_interval_s > 0:
                wait = self.config.batch_interval_s - (time.monotonic() - last)
                if wait > 0:
                    time.sleep(wait)
            last = time.monotonic()

    def _discard(self) -> None:
        """No sink: count everything submitted as dropped until closed."""
        with self._cond:
            while True:
                self.queue.discard()
                self._cond.notify_all()
                if self._stopping:
                    return
                self._cond.wait(0.25)


def feed(view: RerunView, steps: Iterable[Step]) -> None:
    """Submit every step (convenience for offline runs)."""
    for step in steps:
        view.submit(step)
