"""Rerun visualisation of one bin: :class:`~agent.monitor.pipeline.Step` objects in, Rerun out.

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

import collections
import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agent.monitor.alerts import AlertEvent, Severity
from agent.monitor.pipeline import Series, Step
from agent.monitor.quality import BAD_STATES, QualityChange
from agent.monitor.spectra import fit_sqrs
from drivers import wire
from drivers.errors import SiloquakeError

TIMELINE = "time"
APPLICATION_ID = "siloquake"


class ViewerError(SiloquakeError, ValueError):
    """Bad viewer configuration or a viewer/server that could not be started."""


@dataclass(frozen=True)
class ViewerConfig:
    """Display settings. Times in s (run clock), frequencies in Hz, levels in m/s^2.

    queue_steps : steps held for the worker before the oldest is dropped (one step ~ one block;
        a 16-accelerometer bin makes ~210 steps/s, so the default covers ~10 s of stall).
    events_max : alerts + quality changes kept from dropped steps.
    accel_bin_s : accelerogram envelope bin (2 points per bin).
    fast_bin_s, medium_bin_s, slow_bin_s : envelope bins of the monitor series: accelerations
        and forces; running-RMS ratios; mass, flow, frequency, stiffness, state.
    batch_interval_s : minimum wall time between worker cycles (each takes the whole queue).
    send_interval_s : wall time between sends of the buffered series (each send is one Rerun
        chunk per entity with ~1 kB of schema: longer = smaller files, later display); default
        5 s for an .rrd file, 1 s for a live viewer.
    level_every_s : cadence of the 3D sensor colours/labels.
    level_range_m_s2 : colour scale of the sensors' quake-band RMS (top = 2 x the default
        alarm level of 0.6 m/s^2).
    spectrogram_* : history, top frequency, row height, refresh cadence and dB range (re 1 m/s^2)
        of the Hilbert-spectrum images.
    focus_channels : channels with their own spectrogram and marginal spectrum + fit (default:
        the first hopper accelerometer).
    fit_band_hz : [lo, hi) of the marginal bins fitted with Eq 5-1 (0-8.1 Hz: 81 bins of 0.1 Hz,
        the 81 points implied by DFE = 77 in thesis Table 5-2).
    fit_every_s, fit_n_starts : refit cadence and the number of grid starts refined by
        ``fit_sqrs`` (3: ~0.2 s of CPU per fit here, 6 = the full search, ~0.5 s).
    marginal_tau_s : time constant of the running (exponentially weighted) marginal average.
    plot_window_s, accel_window_s : visible time range of the plots behind the time cursor.
    memory_limit : native viewer memory limit (``spawn``); server_memory_limit : gRPC server
        buffer for late viewers (``spawn``, ``web``); oldest data are dropped beyond them.
    """

    queue_steps: int = 2000
    events_max: int = 10000
    accel_bin_s: float = 0.02
    fast_bin_s: float = 0.02
    medium_bin_s: float = 0.05
    slow_bin_s: float = 0.1
    batch_interval_s: float = 0.05
    send_interval_s: float | None = None
    level_every_s: float = 0.5
    level_range_m_s2: tuple[float, float] = (0.0, 1.2)
    spectrogram_history_s: float = 30.0
    spectrogram_fmax_hz: float = 30.0
    spectrogram_row_hz: float = 0.2
    spectrogram_every_s: float = 2.0
    spectrogram_db_range: tuple[float, float] = (-50.0, 30.0)
    focus_channels: tuple[str, ...] | None = None
    fit_band_hz: tuple[float, float] = (0.0, 8.1)
    fit_every_s: float = 10.0
    fit_n_starts: int = 3
    marginal_tau_s: float = 60.0
    plot_window_s: float = 60.0
    accel_window_s: float = 20.0
    memory_limit: str = "2GiB"
    server_memory_limit: str = "512MiB"

    def __post_init__(self) -> None:
        for name in (
            "accel_bin_s", "fast_bin_s", "medium_bin_s", "slow_bin_s", "level_every_s",
            "spectrogram_history_s", "fit_n_starts",
            "spectrogram_fmax_hz", "spectrogram_row_hz", "spectrogram_every_s", "fit_every_s",
            "marginal_tau_s", "plot_window_s", "accel_window_s",
        ):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ViewerError(f"ViewerConfig.{name} must be a positive number, got {v!r}")
        if self.batch_interval_s < 0:
            raise ViewerError(
                f"ViewerConfig.batch_interval_s must be >= 0: {self.batch_interval_s}"
            )
        for name in ("queue_steps", "events_max"):
            if int(getattr(self, name)) < 1:
                raise ViewerError(f"ViewerConfig.{name} must be >= 1, got {getattr(self, name)}")
        si = self.send_interval_s
        if si is not None and not (isinstance(si, int | float) and math.isfinite(si) and si > 0):
            raise ViewerError(f"ViewerConfig.send_interval_s must be positive or None, got {si!r}")
        lo, hi = self.level_range_m_s2
        if not hi > lo:
            raise ViewerError(f"ViewerConfig.level_range_m_s2 must be (lo, hi), lo < hi: {lo, hi}")
        lo, hi = self.spectrogram_db_range
        if not hi > lo:
            raise ViewerError(f"ViewerConfig.spectrogram_db_range must have lo < hi: {lo, hi}")
        lo, hi = self.fit_band_hz
        if not (0 <= lo < hi):
            raise ViewerError(f"ViewerConfig.fit_band_hz must be (lo, hi), 0 <= lo < hi: {lo, hi}")


# ------------------------------------------------------------------------------------ helpers


def _path(*parts: str) -> str:
    return "/".join(rr.escape_entity_path_part(p) for p in parts)


class _Envelope:
    """Streaming min/max decimation of one regularly sampled signal.

    Samples are grouped in bins of ``m`` consecutive samples, contiguous across blocks (a block
    boundary never splits the statistics); each full bin yields 2 points, its minimum and its
    maximum, at their own sample times and in time order, so a zoomed-out trace looks like the
    raw one (same extremes) at 2/m of the points. A time jump of more than half a sample (a lost
    block) flushes the partial bin and starts over. ``m == 1`` passes samples through. NaN
    samples are ignored; an all-NaN bin gives NaN points (a gap in the line).
    """

    def __init__(self, rate_hz: float, bin_s: float) -> None:
        self.rate_hz = float(rate_hz)
        self.m = max(1, int(round(bin_s * self.rate_hz)))
        self.buf = np.zeros(0)
        self.buf_t0_s = 0.0
        self.next_t_s: float | None = None

    def update(self, t0_s: float, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Consume samples ``x`` (first at ``t0_s``); return (times s, values) of finished bins."""
        x = np.asarray(x, dtype=np.float64).ravel()
        dt = 1.0 / self.rate_hz
        parts_t: list[np.ndarray] = []
        parts_v: list[np.ndarray] = []
        if self.next_t_s is not None and abs(t0_s - self.next_t_s) > 0.5 * dt:
            t, v = self._flush()
            parts_t.append(t)
            parts_v.append(v)
        if self.buf.size == 0:
            self.buf_t0_s = t0_s
            self.buf = x
        else:
            self.buf = np.concatenate([self.buf, x])
        self.next_t_s = t0_s + x.size * dt
        n_full = self.buf.size // self.m
        if n_full:
            t, v = self._bins(self.buf[: n_full * self.m], self.buf_t0_s)
            parts_t.append(t)
            parts_v.append(v)
            self.buf = self.buf[n_full * self.m :].copy()
            self.buf_t0_s += n_full * self.m * dt
        if not parts_t:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(parts_t), np.concatenate(parts_v)

    def _flush(self) -> tuple[np.ndarray, np.ndarray]:
        if self.buf.size == 0:
            return np.zeros(0), np.zeros(0)
        m = self.m
        self.m = self.buf.size  # one (partial) bin
        t, v = self._bins(self.buf, self.buf_t0_s)
        self.m = m
        self.buf = np.zeros(0)
        return t, v

    def _bins(self, x: np.ndarray, t0_s: float) -> tuple[np.ndarray, np.ndarray]:
        dt = 1.0 / self.rate_hz
        if self.m == 1:
            return t0_s + np.arange(x.size) * dt, x.copy()
        rows = x.reshape(-1, self.m)
        bad = np.isnan(rows)
        imin = np.argmin(np.where(bad, np.inf, rows), axis=1)
        imax = np.argmax(np.where(bad, -np.inf, rows), axis=1)
        first = np.minimum(imin, imax)
        second = np.maximum(imin, imax)
        r = np.arange(rows.shape[0])
        idx = np.empty(2 * r.size, dtype=np.int64)
        idx[0::2] = r * self.m + first
        idx[1::2] = r * self.m + second
        values = x[idx]
        allbad = np.repeat(bad.all(axis=1), 2)
        values[allbad] = np.nan
        return t0_s + idx * dt, values


_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [59, 82, 139],
        [33, 145, 140],
        [94, 201, 98],
        [253, 231, 37],
    ],
    dtype=np.float64,
)


def level_colors(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Viridis-like RGB (n, 3) uint8 of ``values`` on [lo, hi] (clipped); NaN -> grey."""
    v = np.asarray(values, dtype=np.float64)
    u = np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    pos = np.nan_to_num(u, nan=0.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(pos.astype(np.int64), len(_VIRIDIS) - 2)
    w = (pos - i)[:, None]
    rgb = _VIRIDIS[i] * (1 - w) + _VIRIDIS[i + 1] * w
    rgb[~np.isfinite(v)] = 128.0
    return np.round(rgb).astype(np.uint8)


def _circle(r: float, z: float, n: int = 48, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(a.size, z)], axis=1)


def bin_outline(
    channels: Sequence[wire.ChannelInfo], geometry: Any | None = None
) -> dict[str, list[np.ndarray]]:
    """Line strips (lists of (k, 3) arrays, m, bin coordinates) of the hopper and the frame.

    With ``geometry`` (any object with the fields of ``drivers.scenarios.BinGeometry``:
    outlet/cylinder diameters, hopper/cylinder heights, support plane, leg and column spacing,
    floor) the outline is the true one: cone, cylinder, load-cell square, columns. Without it,
    the outline is inferred from the sensor positions: a ring through the hopper sensors at each
    of their heights (radius = their horizontal distance from the axis) joined by wall lines, and
    the frame as vertical columns through its outermost sensors plus a loop through its sensors
    at each height.
    """
    if geometry is not None:
        g = geometry
        r_out, r_cyl = g.outlet_diameter_m / 2.0, g.cylinder_diameter_m / 2.0
        z_hop = g.hopper_height_m
        z_top = z_hop + g.cylinder_height_m
        hopper = [_circle(r_out, 0.0), _circle(r_cyl, z_hop), _circle(r_cyl, z_top)]
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            c, s = math.cos(a), math.sin(a)
            hopper.append(
                np.array([[r_out * c, r_out * s, 0.0], [r_cyl * c, r_cyl * s, z_hop],
                          [r_cyl * c, r_cyl * s, z_top]])
            )  # fmt: skip
        a, b = g.leg_half_spacing_m, g.column_half_spacing_m
        zs, zf = g.support_z_m, g.floor_z_m
        sq = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=float)
        frame = [
            np.column_stack([a * sq, np.full(5, zs)]),
            np.column_stack([b * sq, np.full(5, zs)]),
        ]
        for sx, sy in sq[:4]:
            frame.append(np.array([[b * sx, b * sy, zf], [b * sx, b * sy, zs]]))
            frame.append(np.array([[b * sx, b * sy, zs], [a * sx, a * sy, zs]]))
        return {"hopper": hopper, "frame": frame}

    def groups(loc: str) -> dict[float, np.ndarray]:
        pts = np.array([c.position_m for c in channels if c.location == loc], dtype=float)
        out: dict[float, np.ndarray] = {}
        if pts.size:
            for z in np.unique(np.round(pts[:, 2], 3)):
                out[float(z)] = pts[np.abs(pts[:, 2] - z) < 5e-4]
        return out

    hopper: list[np.ndarray] = []
    levels = groups("hopper")
    radii = [(z, float(np.max(np.hypot(p[:, 0], p[:, 1])))) for z, p in sorted(levels.items())]
    for z, r in radii:
        hopper.append(_circle(r, z))
    if len(radii) >= 2:
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            c, s = math.cos(a), math.sin(a)
            hopper.append(np.array([[r * c, r * s, z] for z, r in radii]))
    frame: list[np.ndarray] = []
    flev = groups("frame")
    if flev:
        allp = np.concatenate(list(flev.values()))
        z_lo = min(0.0, float(allp[:, 2].min()))
        z_hi = float(allp[:, 2].max())
        rad = np.hypot(allp[:, 0], allp[:, 1])
        outer = allp[rad >= rad.max() - 1e-6]
        for x, y, _ in outer:
            frame.append(np.array([[x, y, z_lo], [x, y, z_hi]]))
        for p in flev.values():
            if len(p) >= 3:
                order = np.argsort(np.arctan2(p[:, 1], p[:, 0]))
                loop = p[order]
                frame.append(np.vstack([loop, loop[:1]]))
        top = outer[np.argsort(np.arctan2(outer[:, 1], outer[:, 0]))]
        if len(top) >= 3:
            frame.append(
                np.column_stack([np.vstack([top, top[:1]])[:, :2], np.full(len(top) + 1, z_hi)])
            )
    return {"hopper": hopper, "frame": frame}


# series name -> (entity path, display name, envelope bin class); series not listed here are
# not drawn (reaction and support_residual in N are summarised by support_residual_norm).
_SERIES: dict[str, tuple[str, str, str]] = {
    "ore_mass": ("mass/ore_mass", "ore mass (kg)", "slow"),
    "flow": ("flow/flow", "flow (kg/s)", "slow"),
    "support_residual_norm": ("support/residual_norm", "support residual / reaction RMS", "medium"),
    "thesis_error_norm": ("support/thesis_error_norm", "thesis-mode error (normalised)", "medium"),
    "excitation": ("excitation/force", "excitation force (N)", "fast"),
    "load_factor": ("excitation/load_factor", "load factor F/(M g), RMS", "medium"),
    "acc_eom": ("thesis/acc_eom", "measured acceleration (m/s^2)", "fast"),
    "thesis_acc": ("thesis/thesis_acc", "thesis-mode prediction (m/s^2)", "fast"),
    "natural_freq": ("freq/natural_freq", "natural frequency, identified (Hz)", "slow"),
    "natural_freq_nominal": (
        "freq/natural_freq_nominal",
        "natural frequency, nominal (Hz)",
        "slow",
    ),
    "stiffness": ("monitor/stiffness", "identified stiffness (N/m)", "slow"),
}
_SIGMA = {"ore_mass": "ore_mass_sigma", "flow": "flow_sigma"}
_SIGMA_NAMES = set(_SIGMA.values())

_COLORS = {
    "mass/ore_mass": (230, 140, 20),
    "mass/ore_mass_hi": (230, 140, 20, 110),
    "mass/ore_mass_lo": (230, 140, 20, 110),
    "flow/flow": (40, 160, 220),
    "flow/flow_hi": (40, 160, 220, 110),
    "flow/flow_lo": (40, 160, 220, 110),
    "support/residual_norm": (220, 60, 60),
    "support/thesis_error_norm": (150, 150, 150),
    "excitation/force": (160, 100, 220),
    "excitation/load_factor": (250, 200, 40),
    "thesis/acc_eom": (60, 200, 90),
    "thesis/thesis_acc": (240, 80, 160),
    "freq/natural_freq": (240, 80, 40),
    "freq/natural_freq_nominal": (120, 120, 255),
}
_LOCATION_COLORS = {"hopper": (230, 140, 20), "frame": (40, 160, 220)}
_ALERT_LEVEL = {
    Severity.ALARM: rr.TextLogLevel.ERROR,
    Severity.WARNING: rr.TextLogLevel.WARN,
    Severity.ADVISORY: rr.TextLogLevel.INFO,
}


def alert_level(event: AlertEvent) -> str:
    """TextLog level of an alert event: a raised ALARM is CRITICAL, other ALARM events ERROR,
    WARNING events WARN, ADVISORY INFO; cleared and acknowledged events are INFO."""
    if event.kind in ("cleared", "acknowledged"):
        return rr.TextLogLevel.INFO
    if event.severity >= Severity.ALARM and event.kind == "raised":
        return rr.TextLogLevel.CRITICAL
    return _ALERT_LEVEL.get(Severity(event.severity), rr.TextLogLevel.WARN)


def alert_text(event: AlertEvent) -> str:
    top = sorted(event.values.items(), key=lambda kv: -abs(kv[1]))[:6]
    vals = ", ".join(f"{k}={v:.3g}" for k, v in top)
    more = f" (+{len(event.values) - len(top)} more)" if len(event.values) > len(top) else ""
    return (
        f"{event.kind} {event.rule} #{event.alert_id} [{Severity(event.severity).name}] "
        f"onset {event.onset_s:.2f} s: {event.message}. {vals}{more}"
    )


def quality_level(change: QualityChange) -> str:
    if change.state in BAD_STATES:
        return rr.TextLogLevel.ERROR
    if change.state == "ok":
        return rr.TextLogLevel.INFO
    return rr.TextLogLevel.WARN


@dataclass
class _Columns:
    """Points of one scalar entity waiting for the next send."""

    t: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        if t.size:
            self.t.append(t)
            self.v.append(v)


@dataclass
class _Spectro:
    """Ring of Hilbert-spectrum columns (rows = display frequency rows), slot = column number."""

    data: np.ndarray
    tags: np.ndarray
    newest: int = -(2**62)
    last_emit_t_s: float = -math.inf
    col_s: float = 0.125
    chan_newest: dict[str, int] = field(default_factory=dict)


@dataclass
class _Marginal:
    num: np.ndarray | None = None
    den: float = 0.0
    last_t_s: float | None = None
    last_fit_t_s: float = -math.inf
    fc: np.ndarray | None = None
    edges_lo: np.ndarray | None = None
    width: float = 0.1


# --------------------------------------------------------------------------------------- view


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
    ) -> None:
        sinks = [rrd is not None, bool(spawn), connect is not None, bool(web)]
        if sum(sinks) != 1:
            raise ViewerError(
                "give exactly one sink: rrd=PATH, spawn=True, connect=URL or web=True"
            )
        for name, v, unit in (
            ("rrd_rotate_s", rrd_rotate_s, "s"),
            ("rrd_max_mb", rrd_max_mb, "MB"),
        ):
            if v is None:
                continue
            if rrd is None:
                raise ViewerError(f"{name} needs an rrd=PATH sink")
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ViewerError(f"{name} must be a positive number ({unit}), got {v!r}")
        self._rotate_s = None if rrd_rotate_s is None else float(rrd_rotate_s)
        self._max_bytes = None if rrd_max_mb is None else float(rrd_max_mb) * 1e6
        self._rrd = None if rrd is None else os.fspath(rrd)
        self._rrd_index = 0
        self._next_rotate_t_s = math.inf if self._rotate_s is None else self._rotate_s
        self._sent_t_s = -math.inf  # newest point handed to the sink (run clock, s)
        self._data_t_s = -math.inf  # newest sample time taken from a step (run clock, s)
        self.rrd_files: list[str] = []
        self.rotations_failed = 0
        if connect is not None and not str(connect).startswith(
            ("rerun://", "rerun+http://", "rerun+https://")
        ):
            raise ViewerError(
                f"connect url must start with rerun://, rerun+http:// or rerun+https://, "
                f"got {connect!r}"
            )
        self.config = config or ViewerConfig()
        self.channels = list(channels)
        self.bin_id = str(bin_id)
        self.start_ns = int(start_ns)
        self.accels = [c for c in self.channels if c.quantity == "accel"]
        self._info = {c.channel_id: c for c in self.channels}
        focus = self.config.focus_channels
        if focus is None:
            hop = [c.channel_id for c in self.accels if c.location == "hopper"]
            focus = tuple(hop[:1] or [c.channel_id for c in self.accels[:1]])
        unknown = [f for f in focus if f not in self._info]
        if unknown:
            raise ViewerError(f"focus_channels not among the channels: {unknown}")
        self.focus = tuple(focus)
        self.url: str | None = None
        self._server: subprocess.Popen | None = None

        # ---- counters and queue
        self.dropped = 0  # steps dropped (queue full, or submitted after close)
        self.events_dropped = 0  # alerts/quality changes lost beyond events_max
        self.submitted = 0
        self.logged_steps = 0
        self.busy_s = 0.0  # worker time spent decimating and logging
        self.fit_s = 0.0  # part of busy_s spent in Eq 5-1 fits
        self.fits = 0
        self.errors: list[str] = []  # first few logging errors (the worker never dies on one)
        self._queue: collections.deque[Step] = collections.deque(maxlen=self.config.queue_steps)
        self._events: collections.deque[AlertEvent | QualityChange] = collections.deque(
            maxlen=self.config.events_max
        )
        self._kept_levels: dict[str, Any] = {}
        self._cond = threading.Condition()
        self._paused = not start_worker
        self._busy = False
        self._force_send = False
        self._stopping = False
        self._closed = False
        self._deadline = math.inf

        # ---- display state (worker thread only)
        self._env: dict[str, _Envelope] = {}
        self._cols: dict[str, _Columns] = collections.defaultdict(_Columns)
        self._levels: dict[str, float] = {}
        self._levels_dirty = False
        self._last_level_t_s = -math.inf
        self._level_t_s = 0.0
        self._spectro: dict[str, _Spectro] = {}
        self._marginal: dict[str, _Marginal] = {cid: _Marginal() for cid in self.focus}
        self._texts: dict[str, list[tuple[float, str, str]]] = collections.defaultdict(list)
        self._last_send = -math.inf
        si = self.config.send_interval_s
        self._send_interval_s = float(si) if si is not None else (5.0 if rrd is not None else 1.0)

        # ---- recording and sink
        self.rec = rr.RecordingStream(APPLICATION_ID)
        self.rec.set_log_time_enabled(False)  # one timeline: the run clock
        self.blueprint = self.make_blueprint()
        self._geometry = geometry
        self._server_lock = threading.Lock()
        self._ready = threading.Event()
        self.startup_error: ViewerError | None = None
        self._sink: tuple = ()
        if rrd is not None:
            path = self.rrd_path(0)
            try:  # a file sink opens at once and fails here if the path is not writable
                self.rec.save(path, default_blueprint=self.blueprint)
            except RuntimeError as exc:
                raise ViewerError(f"cannot write the Rerun recording {path}: {exc}") from exc
            self.rrd_files.append(path)
        elif connect is not None:
            self._sink = ("connect", str(connect))
            self.url = str(connect)
        else:
            # Connecting and starting a viewer can take seconds (rerun's connect_grpc waits up to
            # ~5 s for an unreachable viewer): the worker does it, never the caller.
            self._sink = ("server", bool(web), int(grpc_port), int(web_port))
            grpc_url = f"rerun+http://127.0.0.1:{int(grpc_port)}/proxy"
            self.url = grpc_url
            if web:
                from urllib.parse import quote

                self.url = f"http://127.0.0.1:{int(web_port)}/?url={quote(grpc_url, safe='')}"
        self._thread = threading.Thread(target=self._run, name="siloquake-rerun", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------ public API
    def submit(self, step: Step) -> None:
        """Queue ``step`` for display and return at once (never blocks on the viewer).

        When the queue is full the oldest step is dropped (:attr:`dropped` counts them); its
        alerts, quality changes and levels are kept.
        """
        if not (step.series or step.levels or step.spectra or step.alerts or step.quality
                or step.accel):  # fmt: skip
            return
        with self._cond:
            self.submitted += 1
            if self._closed:
                self.dropped += 1
                return
            if len(self._queue) == self._queue.maxlen:
                old = self._queue.popleft()
                self.dropped += 1
                self._keep_events(old)
            self._queue.append(step)
            self._cond.notify()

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
            while self._queue or self._events or self._busy:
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
            self._error(f"flush: {exc}")
            return False
        return True

    @property
    def queued(self) -> int:
        return len(self._queue)

    @property
    def rotating(self) -> bool:
        return self._rotate_s is not None or self._max_bytes is not None

    def rrd_path(self, index: int) -> str:
        """Path of the ``index``-th file: ``rrd`` itself without rotation, else
        ``<stem>.<index:04d><suffix>`` beside it."""
        if self._rrd is None:
            raise ViewerError("this view has no rrd sink")
        if not self.rotating:
            return self._rrd
        root, ext = os.path.splitext(self._rrd)
        return f"{root}.{int(index):04d}{ext or '.rrd'}"

    def stats(self) -> dict[str, float]:
        """Counters: submitted, dropped, events_dropped, logged_steps, queued, busy_s, fit_s."""
        with self._cond:
            return {
                "submitted": self.submitted,
                "dropped": self.dropped,
                "events_dropped": self.events_dropped,
                "logged_steps": self.logged_steps,
                "queued": len(self._queue),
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
            if self._closed:
                return True
            self._closed = True
            self._stopping = True
            self._paused = False
            self._deadline = t_end - 0.3 * max(0.0, timeout_s)  # leave time for flush/disconnect
            self._cond.notify()
        self._thread.join(max(0.0, t_end - time.monotonic()))
        ok = not self._thread.is_alive()
        with self._cond:
            if self._queue:
                ok = False
                self.dropped += len(self._queue)
                self._queue.clear()
        try:
            self.rec.flush(timeout_sec=max(0.1, t_end - time.monotonic()))
        except Exception as exc:  # unreachable viewer (flush timeout), .rrd not writable
            ok = False
            where = f" of {self.rrd_files[-1]}" if self.rrd_files else ""
            self._error(f"flush{where}: {exc}")
        done = threading.Event()

        def _disconnect() -> None:
            try:
                self.rec.disconnect()  # closes files (footer) and gRPC connections
            finally:
                done.set()

        threading.Thread(target=_disconnect, name="siloquake-rerun-close", daemon=True).start()
        ok = done.wait(max(0.5, t_end - time.monotonic())) and ok
        self._stop_server()
        return ok and self.startup_error is None

    def __enter__(self) -> RerunView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------ blueprint
    def make_blueprint(self, active_tab: int = 0) -> rrb.Blueprint:
        """Layout: an overview tab (3D bin, alerts, estimates, spectra) and an accelerogram tab
        (``active_tab`` 0 or 1 is shown first)."""
        c = self.config

        def window(seconds: float) -> rrb.VisibleTimeRange:
            return rrb.VisibleTimeRange(
                TIMELINE,
                start=rrb.TimeRangeBoundary.cursor_relative(seconds=-seconds),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            )

        def ts(name: str, contents: str | list[str], seconds: float | None = None) -> rrb.View:
            return rrb.TimeSeriesView(
                name=name,
                origin="/",
                contents=contents,
                time_ranges=[window(seconds or c.plot_window_s)],
                plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop),
            )

        focus = self.focus[0] if self.focus else ""
        fmax = c.spectrogram_fmax_hz
        spectro = rrb.Tabs(
            *[
                rrb.TensorView(
                    name=f"Hilbert spectrum {label}: 0-{fmax:g} Hz up, last "
                    f"{c.spectrogram_history_s:g} s",
                    origin=f"/hht/spectrogram/{key}",
                    scalar_mapping=rrb.TensorScalarMapping(colormap="turbo"),
                    view_fit="Fill",
                    slice_selection=rrb.TensorSliceSelection(
                        width=rr.TensorDimensionSelection(dimension=1),
                        height=rr.TensorDimensionSelection(dimension=0),
                    ),
                )
                for key, label in [("max", "(max over channels)")]
                + [(_path(f), f) for f in self.focus]
            ]
        )
        overview = rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(
                    name=f"Bin {self.bin_id}: sensors by quake-band RMS",
                    origin="/bin",
                    line_grid=rrb.LineGrid3D(visible=False),
                ),
                rrb.TextLogView(name="Alerts", origin="/alerts"),
                rrb.TextLogView(
                    name="Data quality and Eq 5-1 fits",
                    origin="/",
                    contents=["/quality", "/hht/fit_log"],
                ),
                row_shares=[1.4, 1.0, 0.8],
            ),
            rrb.Vertical(
                ts("Remaining ore mass (kg), +-1 sigma", "/mass/**"),
                ts("Flow (kg/s), +-1 sigma", "/flow/**"),
                ts("Support residual (normalised)", "/support/**"),
                ts("Reconstructed excitation: load factor F/(M g)", "/excitation/load_factor"),
            ),
            rrb.Vertical(
                ts(
                    "Thesis mode: measured vs predicted acceleration (m/s^2)",
                    "/thesis/**",
                    min(10.0, c.plot_window_s),
                ),
                ts("Natural frequency vs HHT dominant frequency (Hz)", "/freq/**"),
                spectro,
                rrb.BarChartView(
                    name=f"Marginal spectrum {focus} (running mean) and Eq 5-1 fit",
                    origin="/hht",
                    contents="/hht/marginal/**",
                    plot_legend=rrb.PlotLegend(rrb.Corner2D.RightTop),
                ),
            ),
            column_shares=[1.0, 1.2, 1.2],
            name="Overview",
        )
        accel_views = [
            ts(
                f"{a.channel_id} {a.location} {a.direction} (m/s^2)",
                f"/accel/{_path(a.channel_id)}",
                c.accel_window_s,
            )
            for a in self.accels
        ]
        ncols = 4 if len(accel_views) > 6 else 2
        accel_tab = rrb.Vertical(
            rrb.Grid(*accel_views, grid_columns=ncols) if accel_views else rrb.Vertical(),
            rrb.Horizontal(
                ts("Quake-band RMS per channel (m/s^2)", "/levels/**"),
                ts("Excitation force (N)", "/excitation/force"),
                ts("Monitor: stiffness (N/m)", "/monitor/stiffness"),
            ),
            row_shares=[3.0, 1.0],
            name="Accelerograms",
        )
        return rrb.Blueprint(
            rrb.Tabs(overview, accel_tab, active_tab=active_tab),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(state="collapsed", timeline=TIMELINE),
            auto_views=False,
        )

    # ------------------------------------------------------------------------ sinks
    def _open_sink(self) -> None:
        """Worker thread: connect or start the viewer, then log the run's static content."""
        if self._sink and self._sink[0] == "connect":
            self.rec.connect_grpc(self._sink[1], default_blueprint=self.blueprint)
        elif self._sink:
            _, web, grpc_port, web_port = self._sink
            self._start_server(web=web, grpc_port=grpc_port, web_port=web_port)
        self._log_properties_and_static(0.0)

    def _log_properties_and_static(self, t_s: float) -> None:
        self.rec.send_recording_name(f"{self.bin_id} run")
        self.rec.send_recording_start_time_nanos(self.start_ns)
        self._log_static(self._geometry, t_s)

    def _rotation_due(self, check_size: bool) -> bool:
        if self._data_t_s > self._next_rotate_t_s:
            return True
        if check_size and self._max_bytes is not None:
            try:
                return os.path.getsize(self.rrd_files[-1]) >= self._max_bytes
            except OSError:
                return False
        return False

    def _maybe_rotate(self) -> None:
        """Worker thread, right after a send: start the next numbered .rrd when it is due.

        ``save`` to a new path hands everything pending to the old file, finalises it (footer)
        and opens the new one, which gets the recording's properties, the static content and
        the blueprint again, so it reads on its own. A failure (disk full, directory gone)
        keeps writing to the current file and is counted (:attr:`rotations_failed`).
        """
        if not self.rotating or time.monotonic() > self._deadline:
            return
        if not self._rotation_due(check_size=True):
            return
        if self._rotate_s is not None:
            self._next_rotate_t_s = (
                math.floor(self._data_t_s / self._rotate_s) + 1
            ) * self._rotate_s
        path = self.rrd_path(self._rrd_index + 1)
        try:
            self.rec.flush(timeout_sec=10.0)
            self.rec.save(path, default_blueprint=self.blueprint)
        except Exception as exc:
            self.rotations_failed += 1
            self._error(f"rotation to {path}: {exc}")
            return
        self._rrd_index += 1
        self.rrd_files.append(path)
        self._log_properties_and_static(max(self._sent_t_s, 0.0))

    def _start_server(self, *, web: bool, grpc_port: int, web_port: int) -> None:
        """Start ``rerun`` bound to loopback: a web viewer + gRPC server, or a native viewer."""
        exe = _rerun_executable()
        c = self.config
        args = [exe, "--bind", "127.0.0.1", "--port", str(grpc_port),
                "--server-memory-limit", c.server_memory_limit]  # fmt: skip
        if web:
            args += ["--serve-web", "--web-viewer-port", str(web_port)]
        else:
            args += ["--memory-limit", c.memory_limit, "--expect-data-soon"]
        ports = [grpc_port] + ([web_port] if web else [])
        busy = [p for p in ports if _port_open(p)]
        if busy:
            raise ViewerError(f"port(s) {busy} on 127.0.0.1 already in use: choose free ports")
        with self._server_lock:
            if self._stopping:
                raise ViewerError("closed before the viewer started")
            try:
                proc = self._server = subprocess.Popen(
                    args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE, start_new_session=True,
                )  # fmt: skip
            except OSError as exc:
                raise ViewerError(f"could not start the rerun viewer ({exe}): {exc}") from exc
        deadline = time.monotonic() + 15.0
        while not all(_port_open(p) for p in ports):
            if proc.poll() is not None:
                self._server_exited(proc, f"before listening on 127.0.0.1:{ports}")
            if time.monotonic() > deadline or self._stopping:
                self._stop_server()
                raise ViewerError(f"rerun did not listen on 127.0.0.1:{ports} within 15 s")
            time.sleep(0.05)
        if not web:
            # The native viewer opens its gRPC port before its window; without a display it
            # exits right after (winit error): give it a moment to say so.
            grace = time.monotonic() + 1.5
            while time.monotonic() < grace and proc.poll() is None and not self._stopping:
                time.sleep(0.05)
            if proc.poll() is not None:
                self._server_exited(proc, f"right after listening on 127.0.0.1:{ports}")
        # drain stderr so a chatty viewer never blocks on a full pipe
        threading.Thread(target=_drain, args=(proc.stderr,), daemon=True).start()
        self.rec.connect_grpc(
            f"rerun+http://127.0.0.1:{grpc_port}/proxy", default_blueprint=self.blueprint
        )
        if web:
            print(f"Rerun web viewer: {self.url}", flush=True)

    def _server_exited(self, proc: subprocess.Popen, when: str) -> None:
        """Raise ViewerError for a rerun server that exited ``when``, with its last words."""
        err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        self._stop_server()
        raise ViewerError(
            f"rerun exited with code {proc.returncode} {when} "
            f"(no display for spawn=True?): {err.strip()[-400:]}"
        )

    def _stop_server(self) -> None:
        with self._server_lock:
            p, self._server = self._server, None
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

    # ------------------------------------------------------------------------ static content
    def _log_static(self, geometry: Any | None, t_s: float = 0.0) -> None:
        rec = self.rec
        rec.log("bin", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        outline = bin_outline(self.channels, geometry)
        for part, strips in outline.items():
            if strips:
                rec.log(
                    f"bin/structure/{part}",
                    rr.LineStrips3D(strips, colors=_LOCATION_COLORS.get(part, (200, 200, 200)),
                                    radii=0.004),
                    static=True,
                )  # fmt: skip
        others = [c for c in self.channels if c.quantity != "accel"]
        if others:
            rec.log(
                "bin/load_cells",
                rr.Boxes3D(
                    centers=[c.position_m for c in others],
                    half_sizes=[(0.04, 0.04, 0.03)] * len(others),
                    labels=[c.channel_id for c in others],
                    colors=(180, 180, 180),
                ),
                static=True,
            )
        if self.accels:
            pos = np.array([a.position_m for a in self.accels], dtype=float)
            span = float(np.ptp(pos, axis=0).max()) if len(pos) > 1 else 1.0
            self._radius = 0.025 * max(span, 0.1)
            vec = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, -1.0)}
            dirs = np.array([vec.get(a.direction, (0.0, 0.0, 0.0)) for a in self.accels])
            # Static data shadows temporal data of the same component in Rerun, so only the
            # positions are static; colours and labels are logged on the timeline.
            rec.log(
                "bin/sensors", rr.Points3D(pos, radii=self._radius, show_labels=False), static=True
            )
            rec.set_time(TIMELINE, duration=t_s)
            rec.log(
                "bin/sensors",
                rr.Points3D.from_fields(
                    colors=level_colors(np.full(len(pos), np.nan), *self.config.level_range_m_s2),
                    labels=[f"{a.channel_id} {a.direction}" for a in self.accels],
                ),
            )
            rec.log(
                "bin/sensor_axes",
                rr.Arrows3D(origins=pos, vectors=dirs * 3 * self._radius, colors=(200, 200, 200),
                            radii=0.15 * self._radius),
                static=True,
            )  # fmt: skip
        for a in self.accels:
            rec.log(
                f"accel/{_path(a.channel_id)}",
                rr.SeriesLines(
                    names=f"{a.channel_id} ({a.location} {a.direction})",
                    colors=_LOCATION_COLORS.get(a.location, (200, 200, 200)),
                    widths=1.0,
                    aggregation_policy="MinMax",
                ),
                static=True,
            )
            rec.log(
                f"levels/{_path(a.channel_id)}",
                rr.SeriesLines(names=a.channel_id, aggregation_policy="MinMax"),
                static=True,
            )
            rec.log(
                f"freq/dominant/{_path(a.channel_id)}",
                rr.SeriesPoints(names=f"dominant {a.channel_id}", marker_sizes=2.0,
                                colors=_LOCATION_COLORS.get(a.location, (200, 200, 200))),
                static=True,
            )  # fmt: skip
        for name, (entity, label, _) in _SERIES.items():
            color = _COLORS.get(entity)
            rec.log(
                entity,
                rr.SeriesLines(names=label, colors=color, aggregation_policy="MinMax",
                               widths=1.5 if name in _SIGMA else 1.0),
                static=True,
            )  # fmt: skip
            if name in _SIGMA:
                for suffix, sign in (("hi", "+"), ("lo", "-")):
                    e = f"{entity}_{suffix}"
                    rec.log(
                        e,
                        rr.SeriesLines(names=f"{sign}1 sigma", colors=_COLORS.get(e), widths=1.0,
                                       aggregation_policy="MinMax"),
                        static=True,
                    )  # fmt: skip

    # ------------------------------------------------------------------------ worker
    def _keep_events(self, step: Step) -> None:
        for ev in [*step.alerts, *step.quality]:
            if len(self._events) == self._events.maxlen:
                self.events_dropped += 1
            self._events.append(ev)
        self._kept_levels.update(step.levels)  # the latest level per channel survives a drop

    def _run(self) -> None:
        try:
            self._open_sink()
        except Exception as exc:
            err = (
                exc if isinstance(exc, ViewerError) else ViewerError(f"{type(exc).__name__}: {exc}")
            )
            self.startup_error = err
            self._error(f"startup: {err}")
            print(f"siloquake: Rerun view not started: {err}", file=sys.stderr, flush=True)
            self._ready.set()
            self._discard()
            return
        self._ready.set()
        last = 0.0
        while True:
            with self._cond:
                while not self._stopping and (self._paused or not (self._queue or self._events)):
                    if not self._paused and (self._send_due() or self._force_send):
                        break  # buffered points waiting: send them even with no new steps
                    self._cond.wait(0.1)
                if self._stopping and time.monotonic() > self._deadline:
                    self._flush_pending()
                    return
                batch = list(self._queue)
                self._queue.clear()
                events = list(self._events)
                self._events.clear()
                kept, self._kept_levels = self._kept_levels, {}
                self._busy = bool(batch or events)
                if self._stopping and not batch and not events:
                    self._flush_pending()
                    return
            t0 = time.perf_counter()
            try:
                self._process(batch, events, kept)
            except Exception as exc:  # never let a display bug kill the worker
                self._error(f"{type(exc).__name__}: {exc}")
            dt = time.perf_counter() - t0
            with self._cond:
                self.busy_s += dt
                self.logged_steps += len(batch)
                self._busy = False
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
                self.dropped += len(self._queue)
                self.events_dropped += len(self._events)
                self._queue.clear()
                self._events.clear()
                self._cond.notify_all()
                if self._stopping:
                    return
                self._cond.wait(0.25)

    def _send_due(self) -> bool:
        if time.monotonic() - self._last_send < self._send_interval_s:
            return False
        return any(c.t for c in self._cols.values()) or any(self._texts.values())

    def _error(self, text: str) -> None:
        if len(self.errors) < 20:
            self.errors.append(text)

    def _flush_pending(self) -> None:
        try:
            for key, sp in self._spectro.items():
                if sp.newest > -(2**61):
                    self._spectro_emit(key, sp, sp.col_s, force=True)
            self._send_levels(force=True)
            self._send_columns()
            self._send_texts()
        except Exception as exc:
            self._error(f"{type(exc).__name__}: {exc}")

    def _process(
        self, batch: list[Step], events: list[AlertEvent | QualityChange], kept: dict[str, Any]
    ) -> None:
        for ev in events:
            self._event(ev)
        for cid, lv in kept.items():
            self._levels[cid] = lv.quake_rms_m_s2
            self._level_t_s = max(self._level_t_s, lv.t_s)
            self._levels_dirty = True
        for i, step in enumerate(batch):
            for block in step.accel:
                self._accel(block)
            self._series(step.series)
            for cid, lv in step.levels.items():
                self._levels[cid] = lv.quake_rms_m_s2
                self._level_t_s = max(self._level_t_s, lv.t_s)
                self._levels_dirty = True
                e = f"levels/{_path(cid)}"
                self._cols[e].add(np.array([lv.t_s]), np.array([lv.quake_rms_m_s2]))
            if step.levels:
                self._send_levels()
            for cid, res in step.spectra:
                self._spectrum(cid, res)
            for ev in [*step.alerts, *step.quality]:
                self._event(ev)
            if self.rotating and self._rotation_due(check_size=i % 50 == 49):  # cut the file
                self._send_columns()
                self._send_texts()
                self._maybe_rotate()
        self._send_levels()
        now = time.monotonic()
        force = self._force_send
        rotate = self._data_t_s > self._next_rotate_t_s  # cut the file at the boundary
        if force or rotate or self._stopping or now - self._last_send >= self._send_interval_s:
            self._last_send = now
            if force:
                for key, sp in self._spectro.items():
                    if sp.newest > -(2**61):
                        self._spectro_emit(key, sp, sp.col_s, force=True)
                self._send_levels(force=True)
            self._send_columns()
            self._send_texts()
            self._maybe_rotate()
            if force:
                with self._cond:
                    self._force_send = False
                    self._cond.notify_all()

    # ---- per item
    def _run_s(self, t_ns: int) -> float:
        return (int(t_ns) - self.start_ns) / 1e9

    def _accel(self, block: wire.Block) -> None:
        e = f"accel/{_path(block.channel_id)}"
        env = self._env.get(e)
        if env is None or env.rate_hz != block.sample_rate_hz:
            env = self._env[e] = _Envelope(block.sample_rate_hz, self.config.accel_bin_s)
        t, v = env.update(self._run_s(block.t0_ns), block.samples)
        self._cols[e].add(t, v)
        self._data_t_s = max(self._data_t_s, self._run_s(block.end_ns))

    def _series(self, series: list[Series]) -> None:
        if not series:
            return
        by_key = {(s.name, s.t0_s, s.values.size): s for s in series}
        for s in series:
            if s.name in _SIGMA_NAMES:
                continue
            if s.name not in _SERIES:
                continue
            entity, _, slow = _SERIES[s.name]
            self._feed(entity, s.t0_s, s.rate_hz, s.values, slow)
            sig_name = _SIGMA.get(s.name)
            sig = by_key.get((sig_name, s.t0_s, s.values.size)) if sig_name else None
            if sig is not None:
                v = np.asarray(s.values, dtype=np.float64)
                sd = np.asarray(sig.values, dtype=np.float64)
                self._feed(f"{entity}_hi", s.t0_s, s.rate_hz, v + sd, slow)
                self._feed(f"{entity}_lo", s.t0_s, s.rate_hz, v - sd, slow)

    def _feed(self, entity: str, t0_s: float, rate_hz: float, values: np.ndarray, kind: str):
        env = self._env.get(entity)
        if env is None or env.rate_hz != rate_hz:
            bin_s = getattr(self.config, f"{kind}_bin_s")
            env = self._env[entity] = _Envelope(rate_hz, bin_s)
        t, v = env.update(t0_s, values)
        self._cols[entity].add(t, v)
        self._data_t_s = max(self._data_t_s, t0_s + np.size(values) / rate_hz)

    def _event(self, ev: AlertEvent | QualityChange) -> None:
        if isinstance(ev, AlertEvent):
            self._texts["alerts"].append((ev.t_s, alert_text(ev), alert_level(ev)))
        else:
            text = f"{ev.key}: {ev.previous} -> {ev.state}" + (
                f" ({ev.detail})" if ev.detail else ""
            )
            self._texts["quality"].append((ev.t_s, text, quality_level(ev)))

    def _spectrum(self, cid: str, res: Any) -> None:
        t_end = self._run_s(res.t_end_ns)
        f = res.dominant_freq_hz
        if math.isfinite(f):
            self._cols[f"freq/dominant/{_path(cid)}"].add(np.array([t_end]), np.array([f]))
        edges = np.asarray(res.freq_edges_hz, dtype=np.float64)
        cols = np.asarray(res.columns, dtype=np.float64)
        if cols.ndim == 2 and cols.shape[1] and edges.size == cols.shape[0] + 1:
            self._spectro_add("max", cid, edges, cols, res.columns_t0_ns, res.column_s)
            if cid in self.focus:
                self._spectro_add(_path(cid), cid, edges, cols, res.columns_t0_ns, res.column_s)
        if cid in self._marginal:
            self._marginal_add(cid, edges, np.asarray(res.marginal, dtype=np.float64), t_end)

    def _spectro_add(
        self, key: str, cid: str, edges: np.ndarray, cols: np.ndarray, t0_ns: int, col_s: float
    ) -> None:
        c = self.config
        df = float(edges[1] - edges[0])
        group = max(1, int(round(c.spectrogram_row_hz / df)))
        nrows = int(min(edges.size - 1, round(c.spectrogram_fmax_hz / df))) // group
        if nrows < 1:
            return
        rows = cols[: nrows * group].reshape(nrows, group, -1).sum(axis=1)  # amplitude per row
        n_slots = max(1, int(round(c.spectrogram_history_s / col_s)))
        sp = self._spectro.get(key)
        if sp is None or sp.data.shape != (nrows, n_slots):
            sp = self._spectro[key] = _Spectro(
                data=np.zeros((nrows, n_slots)), tags=np.full(n_slots, -(2**62), dtype=np.int64)
            )
        k0 = int(round(self._run_s(t0_ns) / col_s))
        ks = k0 + np.arange(rows.shape[1])
        slots = ks % n_slots
        same = sp.tags[slots] == ks
        sp.data[:, slots] = np.where(same, np.maximum(sp.data[:, slots], rows), rows)
        sp.tags[slots] = ks
        sp.col_s = col_s
        sp.chan_newest[cid] = int(ks[-1])
        newest = max(sp.chan_newest.values())
        # Columns are complete up to the oldest "newest column" among the channels still
        # reporting (a channel silent for more than 2 window lengths no longer holds it back).
        live = [k for k in sp.chan_newest.values() if k >= newest - 2 * n_slots]
        sp.newest = min(live)
        self._spectro_emit(key, sp, col_s)

    def _spectro_emit(self, key: str, sp: _Spectro, col_s: float, force: bool = False) -> None:
        """Log the image of the last ``n_slots`` columns ending at ``sp.newest`` (dB re 1 m/s^2,
        uint8 over ``spectrogram_db_range``, top row = highest frequency), at most every
        ``spectrogram_every_s`` of run time unless ``force``."""
        c = self.config
        t = (sp.newest + 1) * col_s
        if not force and t - sp.last_emit_t_s < c.spectrogram_every_s:
            return
        if t <= sp.last_emit_t_s:
            return
        sp.last_emit_t_s = t
        n_slots = sp.tags.size
        ks_all = sp.newest - n_slots + 1 + np.arange(n_slots)  # columns after newest: not shown
        idx = ks_all % n_slots
        img = np.where(sp.tags[idx] == ks_all, sp.data[:, idx], 0.0)
        lo, hi = c.spectrogram_db_range
        db = 20.0 * np.log10(np.maximum(img, 1e-12))
        u8 = np.round(np.clip((db - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)
        self.rec.set_time(TIMELINE, duration=t)
        self.rec.log(
            f"hht/spectrogram/{key}",
            rr.Tensor(u8[::-1], dim_names=["frequency", "time"], value_range=(0, 255)),
        )

    def _marginal_add(self, cid: str, edges: np.ndarray, marginal: np.ndarray, t_end: float):
        c = self.config
        m = self._marginal[cid]
        fc = 0.5 * (edges[1:] + edges[:-1])
        sel = (fc >= c.fit_band_hz[0]) & (fc < c.fit_band_hz[1])
        if sel.sum() < 5 or marginal.shape != fc.shape:
            return
        if m.num is None or m.fc is None or m.fc.shape != fc[sel].shape:
            m.num, m.den = np.zeros(int(sel.sum())), 0.0
            m.fc, m.edges_lo = fc[sel], edges[:-1][sel]
            m.width = float(edges[1] - edges[0])
            m.last_t_s = None
        decay = 1.0 if m.last_t_s is None else math.exp(-max(0.0, t_end - m.last_t_s) /
                                                          c.marginal_tau_s)  # fmt: skip
        x = np.nan_to_num(marginal[sel], nan=0.0)
        m.num = m.num * decay + x
        m.den = m.den * decay + 1.0
        m.last_t_s = t_end
        mean = m.num / m.den
        self.rec.set_time(TIMELINE, duration=t_end)
        self.rec.log(
            f"hht/marginal/{_path(cid)}/average",
            rr.BarChart(mean, abscissa=m.edges_lo, widths=np.full(mean.size, m.width),
                        color=(90, 140, 230)),
        )  # fmt: skip
        if t_end - m.last_fit_t_s < c.fit_every_s or not np.any(mean > 0):
            return
        m.last_fit_t_s = t_end
        t0 = time.perf_counter()
        try:
            fit = fit_sqrs(m.fc, mean, n_starts=c.fit_n_starts)
        except ValueError as exc:
            self._texts["hht/fit_log"].append((t_end, f"{cid}: Eq 5-1 fit failed: {exc}", "WARN"))
            return
        finally:
            dt = time.perf_counter() - t0
            self.fit_s += dt
            self.fits += 1
        curve = fit(m.fc)
        w = 0.4 * m.width
        self.rec.log(
            f"hht/marginal/{_path(cid)}/eq5_1_fit",
            rr.BarChart(curve, abscissa=m.fc - w / 2, widths=np.full(curve.size, w),
                        color=(240, 80, 40)),
        )  # fmt: skip
        self._texts["hht/fit_log"].append(
            (
                t_end,
                f"{cid} Eq 5-1 fit of the running marginal spectrum ({m.fc[0]:.2f}-"
                f"{m.fc[-1]:.2f} Hz): k1={fit.k1:.4g} k2={fit.k2:.4g}/Hz k3={fit.k3:.4g} "
                f"k4={fit.k4:.4g}/Hz SSE={fit.sse:.4g} R2={fit.rsquare:.4f} RMSE={fit.rmse:.4g}",
                rr.TextLogLevel.INFO,
            )
        )

    # ---- sends
    def _send_columns(self) -> None:
        for entity, col in self._cols.items():
            if not col.t:
                continue
            t = np.concatenate(col.t)
            v = np.concatenate(col.v)
            col.t.clear()
            col.v.clear()
            if t.size:
                self._sent_t_s = max(self._sent_t_s, float(np.nanmax(t)))
            self.rec.send_columns(
                entity,
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Scalars.columns(scalars=v),
            )

    def _send_texts(self) -> None:
        for entity, rows in self._texts.items():
            if not rows:
                continue
            rows.sort(key=lambda r: r[0])
            self.rec.send_columns(
                entity,
                indexes=[rr.TimeColumn(TIMELINE, duration=[r[0] for r in rows])],
                columns=rr.TextLog.columns(text=[r[1] for r in rows], level=[r[2] for r in rows]),
            )
            rows.clear()

    def _send_levels(self, force: bool = False) -> None:
        if not (self._levels_dirty and self.accels):
            return
        t = self._level_t_s
        if not force and t - self._last_level_t_s < self.config.level_every_s:
            return
        self._last_level_t_s = t
        self._levels_dirty = False
        rms = np.array([self._levels.get(a.channel_id, np.nan) for a in self.accels])
        labels = [
            f"{a.channel_id} {a.direction} {v:.2f} m/s^2" if math.isfinite(v) else a.channel_id
            for a, v in zip(self.accels, rms, strict=True)
        ]
        self.rec.set_time(TIMELINE, duration=t)
        self.rec.log(
            "bin/sensors",
            rr.Points3D.from_fields(
                colors=level_colors(rms, *self.config.level_range_m_s2), labels=labels
            ),
        )


# ---------------------------------------------------------------------------- process helpers


def _rerun_executable() -> str:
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


def _port_open(port: int) -> bool:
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


def feed(view: RerunView, steps: Iterable[Step]) -> None:
    """Submit every step (convenience for offline runs)."""
    for step in steps:
        view.submit(step)
