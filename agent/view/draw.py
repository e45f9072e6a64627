"""What the view draws, part 3: pipeline Steps into Rerun entities, decimated to a bounded cost.

:class:`Drawer` holds the display state (envelopes, buffered columns, spectrogram rings, the
running marginal spectrum) and makes every Rerun call of a view; it runs on the view's worker
thread only (:class:`agent.view.viewer.RerunView`). Entities and their decimation:
docs/viewer.md.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr

from agent.monitor.alerts import AlertEvent
from agent.monitor.sqrs_fit import fit_sqrs
from agent.view.config import TIMELINE, ViewerConfig
from agent.view.style import (
    _COLORS,
    _LOCATION_COLORS,
    _SERIES,
    _SIGMA,
    _SIGMA_NAMES,
    _path,
    alert_level,
    alert_text,
    bin_outline,
    level_colors,
    quality_level,
)
from drivers import wire

if TYPE_CHECKING:  # the view process draws plain copies (agent.view.plain)
    from agent.monitor.pipeline import Series, Step
    from agent.monitor.quality import QualityChange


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
    row_hz: float = 0.2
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


def spectrogram_axes(rows: int, row_hz: float, cols: int, col_s: float) -> list[str]:
    """Axis names of the Hilbert-spectrum image in Hz and s (Rerun's tensor view shows a
    dimension's name and size, and no tick labels): ``rows`` rows of ``row_hz`` from the top
    frequency down to 0 Hz, ``cols`` columns of ``col_s`` up to the image's time."""
    return [
        f"frequency: {rows * row_hz:g} Hz (top) to 0 Hz, {row_hz:g} Hz per row",
        f"time: -{cols * col_s:g} s to 0 s, {col_s:g} s per column",
    ]


class Drawer:
    """Steps in, Rerun calls on ``rec`` out (worker thread of one view).

    ``send_interval_s``: wall time between sends of the buffered series. ``errors``: the view's
    list of the first logging errors (shared, appended to here).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        config: ViewerConfig,
        channels: Sequence[wire.ChannelInfo],
        bin_id: str,
        start_ns: int,
        focus: Sequence[str],
        send_interval_s: float,
        geometry: Any | None = None,
        errors: list[str] | None = None,
    ) -> None:
        self.rec = rec
        self.config = config
        self.channels = list(channels)
        self.accels = [c for c in self.channels if c.quantity == "accel"]
        self.bin_id = bin_id
        self.start_ns = int(start_ns)
        self.focus = tuple(focus)
        self.geometry = geometry
        self.errors = errors if errors is not None else []
        self.fit_s = 0.0  # time spent in Eq 5-1 fits
        self.fits = 0
        self.sent_t_s = -math.inf  # newest point handed to the sink (run clock, s)
        self.data_t_s = -math.inf  # newest sample time taken from a step (run clock, s)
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
        self._send_interval_s = float(send_interval_s)

    def log_properties_and_static(self, t_s: float) -> None:
        self.rec.send_recording_name(f"{self.bin_id} run")
        self.rec.send_recording_start_time_nanos(self.start_ns)
        self.log_static(t_s)

    def log_static(self, t_s: float = 0.0) -> None:
        """The run's static content: 3D outline, load cells, sensor positions and axes, series
        styles (logged again at the start of every rotated file)."""
        rec = self.rec
        rec.log("bin", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        outline = bin_outline(self.channels, self.geometry)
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
            radius = 0.025 * max(span, 0.1)
            vec = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, -1.0)}
            dirs = np.array([vec.get(a.direction, (0.0, 0.0, 0.0)) for a in self.accels])
            # Static data shadows temporal data of the same component in Rerun, so only the
            # positions are static; colours and labels are logged on the timeline.
            rec.log("bin/sensors", rr.Points3D(pos, radii=radius, show_labels=False), static=True)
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
                rr.Arrows3D(origins=pos, vectors=dirs * 3 * radius, colors=(200, 200, 200),
                            radii=0.15 * radius),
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

    # ---- worker
    def send_due(self) -> bool:
        """Buffered points wait and the send interval has passed."""
        if time.monotonic() - self._last_send < self._send_interval_s:
            return False
        return any(c.t for c in self._cols.values()) or any(self._texts.values())

    def _error(self, text: str) -> None:
        if len(self.errors) < 20:
            self.errors.append(text)

    def flush_pending(self) -> None:
        """Send everything buffered (images, colours, series, texts): at close."""
        try:
            self._send_buffered(force=True)
        except Exception as exc:
            self._error(f"{type(exc).__name__}: {exc}")

    def process(
        self,
        batch: list[Step],
        events: list[AlertEvent | QualityChange],
        kept: dict[str, Any],
        *,
        force: bool = False,
        stopping: bool = False,
        cut: Any | None = None,
    ) -> None:
        """Decimate and log one batch of steps (plus events and levels kept from dropped ones).

        ``force`` sends everything buffered (images and colours too), ``stopping`` sends the
        buffered series; ``cut`` (:class:`agent.view.sink.RrdFiles`) starts the next .rrd file
        when one is due, right after a send.
        """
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
            if cut is not None and cut.due(self.data_t_s, check_size=i % 50 == 49):
                self._send_buffered(force=False)  # cut the file here
                cut.rotate(self)
        self._send_levels()
        now = time.monotonic()
        rotate = cut is not None and self.data_t_s > cut.next_rotate_t_s  # cut at the boundary
        if force or rotate or stopping or now - self._last_send >= self._send_interval_s:
            self._last_send = now
            self._send_buffered(force)
            if cut is not None:
                cut.rotate(self)

    def _send_buffered(self, force: bool) -> None:
        """Send the buffered series columns and texts; with ``force`` first every spectrogram
        column and level still held back."""
        if force:
            for key, sp in self._spectro.items():
                if sp.newest > -(2**61):
                    self._spectro_emit(key, sp, sp.col_s, force=True)
            self._send_levels(force=True)
        self._send_columns()
        self._send_texts()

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
        self.data_t_s = max(self.data_t_s, self._run_s(block.end_ns))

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
        self.data_t_s = max(self.data_t_s, t0_s + np.size(values) / rate_hz)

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
        sp.row_hz = group * df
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
            rr.Tensor(
                u8[::-1],
                dim_names=spectrogram_axes(u8.shape[0], sp.row_hz, u8.shape[1], col_s),
                value_range=(0, 255),
            ),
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
                self.sent_t_s = max(self.sent_t_s, float(np.nanmax(t)))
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
