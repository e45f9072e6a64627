"""Sliding-window Hilbert-Huang analysis of one channel, fed block by block.

``HHTStream.update(t0_ns, sample_rate_hz, samples, seq)`` consumes a block as it arrives (in the
manner of ``stumpy.stumpi``) and returns one :class:`WindowResult` per completed hop: the window's
Hilbert marginal spectrum (thesis Eq 3-183, time-averaged), the dominant frequency and the level
in the quake band, and the Hilbert spectrum columns H(f, t) of the newest hop for display.

Reuse across overlapping windows (method "emd")
-----------------------------------------------
EMD is local for the fast modes: IMF 1-3 of a 2048 S/s record have extrema a few samples apart,
so the sifting of a sample depends only on its neighbourhood. They are also the expensive part
(most extrema, most sifts). Per hop the engine therefore:

1. sifts the first ``n_fine`` IMFs only on the newest hop plus a margin M on each side, keeps
   them in a window-long buffer (linear cross-fade over the M samples where the previous,
   end-affected values are replaced) and bins their Hilbert spectrum for the new samples only
   into a ring of time columns;
2. decomposes the rest, x - sum(fine IMFs), over the whole window (slow modes need it) and
   recomputes their Hilbert spectrum, on a subsampled grid (>= 16 samples per mean period) since
   they are smooth.

The marginal spectrum sums the H columns of all IMFs over the window, so it does not depend on
how many IMFs a window happens to have (a mode that splits in two keeps its amplitude in the
same frequency bins); band level and dominant frequency are read from it. Methods "eemd" and
"ceemdan" decompose the full window every hop (CEEMDAN reuses its cached noise modes).

Data quality
------------
A block whose t0 is off the expected time by more than half a sample period, a ``seq`` that is
not the previous one plus one, or a change of sample rate starts a new window (like obspy's
``RtTrace``): samples are never mixed across a gap. Non-finite samples are treated as missing
data: the window restarts after them and they are counted. The first window after a restart is
flagged ``after_gap``; results carry the counts of restarts and bad samples since the previous
result.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from agent.monitor.hht.emd import HHTInputError, Sifting, default_max_imfs, make_sifting
from agent.monitor.hht.emd import emd as _emd
from agent.monitor.hht.ensemble import ceemdan as _ceemdan
from agent.monitor.hht.ensemble import eemd as _eemd
from agent.monitor.hht.hilbert import (
    _decimation,
    _zero_crossings,
    bin_points_on,
    instantaneous,
    uniform_edges,
)


class StreamConfigError(HHTInputError):
    """Invalid configuration of the streaming engine."""


@dataclass(frozen=True)
class WindowResult:
    """Analysis of one window [t_start_ns, t_end_ns) of one channel.

    marginal : (nf,) time-averaged Hilbert marginal spectrum of the window, unit of the samples
        (m/s^2): mean over the window of the summed instantaneous amplitudes of all IMFs whose
        instantaneous frequency lies in each bin of ``freq_edges_hz``.
    dominant_freq_hz : centre of the highest marginal bin inside the quake band, refined by a
        parabola through it and its neighbours (NaN if the band holds no amplitude).
    band_amplitude : sum of ``marginal`` over the bins inside the quake band (unit of samples).
    columns : (nf, n_cols) Hilbert spectrum columns of the newest hop (mean amplitude per column),
        the first starting at ``columns_t0_ns`` and each ``column_s`` long.
    n_imfs : IMFs contributing to the spectra of this window (trend-like ones not counted).
    after_gap : first window after a restart. restarts, bad_samples : restarts and
    non-finite samples seen since the previous result.
    compute_s : wall time spent on this window.
    """

    t_start_ns: int
    t_end_ns: int
    sample_rate_hz: float
    freq_edges_hz: np.ndarray
    marginal: np.ndarray
    dominant_freq_hz: float
    band_amplitude: float
    columns: np.ndarray
    columns_t0_ns: int
    column_s: float
    n_imfs: int
    after_gap: bool
    restarts: int
    bad_samples: int
    compute_s: float


@dataclass
class _State:
    fs: float | None = None
    period_ns: float = 0.0
    start_ns: int = 0  # time of absolute sample 0 of the current run
    n_total: int = 0  # samples received in the current run
    buf: np.ndarray = field(default_factory=lambda: np.zeros(0))
    buf_start: int = 0  # absolute index of buf[0]
    next_end: int = 0  # absolute end index of the next window
    last_seq: int | None = None
    expected_t0_ns: int | None = None
    fine: np.ndarray | None = None  # (n_fine, W) fine IMFs of the last window
    fine_cols: np.ndarray | None = None  # (nf, n_cols) ring of fine H columns
    windows_in_run: int = 0
    pending_restart: bool = False
    restarts: int = 0
    bad: int = 0


class HHTStream:
    """Sliding-window HHT engine for one channel.

    Parameters
    ----------
    window_s, hop_s : float
        Window length and hop, s (defaults 10 s and 1 s); both multiples of ``column_s``.
    column_s : float
        Width of a Hilbert-spectrum time column, s (default 0.125 s).
    freq_edges_hz : array, optional
        Frequency bin edges, Hz (default 0 to min(50 Hz, Nyquist) in 0.1 Hz bins).
    quake_band_hz : (float, float)
        Band for ``dominant_freq_hz`` and ``band_amplitude`` (default 0.1 to 2 Hz, thesis 5.3).
    method : {"emd", "eemd", "ceemdan"}
        Decomposition; "emd" uses the fine/coarse reuse described in the module notes.
    n_fine : int
        IMFs sifted locally per hop (method "emd"); 0 disables the reuse.
    margin_s : float
        Local-sifting margin M, s (multiple of ``column_s``, default 0.25 s).
    trials, seed : ensemble size and seed for "eemd"/"ceemdan".
    ensemble_workers : int
        Threads for the trials of "eemd"/"ceemdan" (default 1: :class:`HHTStreamBank` already
        runs channels in parallel); the result does not depend on it.
    min_cycles : float
        IMFs with fewer oscillations than this in the window are trend-like and faded out of the
        spectra (weight 0 below half of it), like the residue (default 2: 0.2 Hz for 10 s).
    sifting : Sifting, optional (or its fields as keywords).
    """

    def __init__(
        self,
        *,
        window_s: float = 10.0,
        hop_s: float = 1.0,
        column_s: float = 0.125,
        freq_edges_hz: np.ndarray | None = None,
        quake_band_hz: tuple[float, float] = (0.1, 2.0),
        method: str = "emd",
        n_fine: int = 3,
        margin_s: float = 0.25,
        trials: int = 20,
        seed: int = 0,
        ensemble_workers: int = 1,
        min_cycles: float = 2.0,
        sifting: Sifting | None = None,
        **sifting_kwargs,
    ) -> None:
        for name, v in (("window_s", window_s), ("hop_s", hop_s), ("column_s", column_s)):
            if not (np.isfinite(v) and v > 0):
                raise StreamConfigError(f"{name} must be positive, got {v}")
        if hop_s > window_s:
            raise StreamConfigError(f"hop_s ({hop_s}) must not exceed window_s ({window_s})")
        self.window_cols = _multiple(window_s, column_s, "window_s")
        self.hop_cols = _multiple(hop_s, column_s, "hop_s")
        self.margin_cols = _multiple(margin_s, column_s, "margin_s") if margin_s > 0 else 0
        if method not in ("emd", "eemd", "ceemdan"):
            raise StreamConfigError(f"method must be 'emd', 'eemd' or 'ceemdan', got {method!r}")
        if n_fine < 0:
            raise StreamConfigError(f"n_fine must be >= 0, got {n_fine}")
        lo, hi = quake_band_hz
        if not (0 <= lo < hi):
            raise StreamConfigError(
                f"quake_band_hz must be (lo, hi) with 0 <= lo < hi: {quake_band_hz}"
            )
        self.window_s = float(window_s)
        self.hop_s = float(hop_s)
        self.column_s = float(column_s)
        self.method = method
        self.n_fine = int(n_fine) if method == "emd" else 0
        self.trials = int(trials)
        if int(ensemble_workers) < 1:
            raise StreamConfigError(f"ensemble_workers must be >= 1, got {ensemble_workers}")
        self.ensemble_workers = int(ensemble_workers)
        self.seed = int(seed)
        if min_cycles < 0:
            raise StreamConfigError(f"min_cycles must be >= 0, got {min_cycles}")
        self.min_cycles = float(min_cycles)
        self.sifting = make_sifting(sifting, sifting_kwargs)
        self.quake_band_hz = (float(lo), float(hi))
        self._edges_cfg = None if freq_edges_hz is None else np.asarray(freq_edges_hz, float)
        self.freq_edges_hz: np.ndarray | None = None
        self._st = _State()

    # ---- public ------------------------------------------------------------------------

    def update(
        self, t0_ns: int, sample_rate_hz: float, samples: np.ndarray, seq: int | None = None
    ) -> list[WindowResult]:
        """Consume one block; return the windows completed by it (possibly none).

        t0_ns : acquisition time of the block's first sample, ns. sample_rate_hz : Hz.
        samples : (n,) block (unit of the channel, m/s^2). seq : per-channel block number.
        """
        x = np.asarray(samples)
        if x.ndim != 1:
            raise HHTInputError(f"samples must be 1-D, got shape {x.shape}")
        fs = float(sample_rate_hz)
        if not (math.isfinite(fs) and fs > 0):
            raise HHTInputError(f"sample_rate_hz must be positive and finite, got {sample_rate_hz}")
        x = x.astype(np.float64, copy=False)
        st = self._st
        t0 = int(t0_ns)
        if st.fs is None or fs != st.fs:
            had_data = st.fs is not None and st.n_total > 0
            self._configure(fs)
            self._restart(t0, count=had_data)
        else:
            gap = abs(t0 - st.expected_t0_ns) > 0.5 * st.period_ns
            if seq is not None and st.last_seq is not None and seq != st.last_seq + 1:
                gap = True
            if gap:
                self._restart(t0, count=True)
        st.last_seq = seq
        st.expected_t0_ns = t0 + int(round(x.size * st.period_ns))
        results: list[WindowResult] = []
        # A finite sum means finite samples (cheaper than a mask; a sum that overflows takes
        # the split below, which then finds no bad run and appends the block whole all the same)
        if math.isfinite(x.sum()):
            self._append(x, results)
            return results
        good = np.isfinite(x)
        # split at non-finite runs: each bad run is a gap inside the block
        idx = 0
        n = x.size
        while idx < n:
            if good[idx]:
                j = idx
                while j < n and good[j]:
                    j += 1
                self._append(x[idx:j], results)
                idx = j
            else:
                j = idx
                while j < n and not good[j]:
                    j += 1
                st.bad += j - idx
                self._restart(t0 + int(round(j * st.period_ns)), count=True)
                idx = j
        return results

    def reset(self) -> None:
        """Forget all state (the next block starts a new run)."""
        self._st = _State()

    # ---- internals ---------------------------------------------------------------------

    def _configure(self, fs: float) -> None:
        col = self.column_s * fs
        if abs(col - round(col)) > 1e-6 * max(col, 1.0) or round(col) < 1:
            raise StreamConfigError(
                f"column_s * sample_rate_hz must be a whole number of samples: {self.column_s} s"
                f" at {fs} Hz"
            )
        self.col_n = int(round(col))
        self.W = self.window_cols * self.col_n
        self.H = self.hop_cols * self.col_n
        self.M = self.margin_cols * self.col_n
        if self.n_fine and self.H + 2 * self.M > self.W:
            raise StreamConfigError("hop + 2 margins must fit in the window")
        if self._edges_cfg is None:
            top = min(50.0, 0.5 * fs)
            self.freq_edges_hz = np.linspace(0.0, top, int(round(top / 0.1)) + 1)
        else:
            e = self._edges_cfg
            if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0):
                raise StreamConfigError("freq_edges_hz must be strictly increasing")
            self.freq_edges_hz = e
        self.freq_edges_hz = np.ascontiguousarray(self.freq_edges_hz, dtype=np.float64)
        self._uniform = uniform_edges(self.freq_edges_hz)
        self._time_bins: dict[tuple[int, int, int, int, int], tuple[np.ndarray, np.ndarray]] = {}
        fc = 0.5 * (self.freq_edges_hz[1:] + self.freq_edges_hz[:-1])
        lo, hi = self.quake_band_hz
        self._fc = fc
        self._band = (fc >= lo) & (fc <= hi)
        self._band_any = bool(self._band.any())
        self._margin_w = (np.arange(self.M) + 0.5) / self.M if self.M else None
        self._st.fs = fs
        self._st.period_ns = 1e9 / fs

    def _restart(self, t0_ns: int, count: bool) -> None:
        st = self._st
        st.start_ns = int(t0_ns)
        st.n_total = 0
        st.buf = np.zeros(0)
        st.buf_start = 0
        st.next_end = self.W
        st.fine = None
        st.fine_cols = None
        st.windows_in_run = 0
        if count:
            st.restarts += 1
            st.pending_restart = True

    def _append(self, x: np.ndarray, results: list[WindowResult]) -> None:
        st = self._st
        if x.size == 0:
            return
        st.buf = np.concatenate([st.buf, x]) if st.buf.size else x.copy()
        st.n_total += x.size
        while st.n_total >= st.next_end:
            end = st.next_end
            lo = end - self.W - st.buf_start
            win = st.buf[lo : lo + self.W]
            results.append(self._window(win, end))
            st.next_end += self.H
            # keep only what the next window needs
            keep_from = st.next_end - self.W
            drop = keep_from - st.buf_start
            if drop > 0:
                st.buf = st.buf[drop:]
                st.buf_start = keep_from

    def _window(self, win: np.ndarray, end: int) -> WindowResult:
        t_start = time.perf_counter()
        st = self._st
        fs = st.fs
        edges = self.freq_edges_hz
        W, H, M, cn = self.W, self.H, self.M, self.col_n
        ncols = self.window_cols
        k_all = default_max_imfs(W)
        first = st.windows_in_run == 0
        if self.method == "emd" and self.n_fine > 0:
            nfine = self.n_fine
            if first:
                full = _emd(win, max_imfs=k_all, sifting=self.sifting)
                fine = np.zeros((nfine, W))
                k = min(nfine, full.shape[0] - 1)
                fine[:k] = full[:k]
                st.fine = fine
                st.fine_cols = self._bin(fine, 0, W, 0, ncols, decimate=False)
            else:
                seg = win[W - H - 2 * M :]
                fseg = _emd(seg, max_imfs=nfine, sifting=self.sifting)
                new = np.zeros((nfine, seg.size))
                k = min(nfine, fseg.shape[0] - 1)
                new[:k] = fseg[:k]
                fine = np.empty((nfine, W))
                fine[:, : W - H] = st.fine[:, H:]
                if M:
                    w = self._margin_w
                    a0 = W - H - M
                    fine[:, a0 : W - H] = (1 - w) * fine[:, a0 : W - H] + w * new[:, M : 2 * M]
                fine[:, W - H :] = new[:, 2 * M :]
                st.fine = fine
                # recompute the fine columns of the newest hop plus the margin columns
                rows = fine[:, W - H - 2 * M :]
                cols = self._bin(rows, M, rows.shape[1], 0, self.hop_cols + self.margin_cols)
                ring = np.empty_like(st.fine_cols)
                ring[:, : ncols - self.hop_cols] = st.fine_cols[:, self.hop_cols :]
                c0 = ncols - self.hop_cols - self.margin_cols
                ring[:, c0:] = cols
                st.fine_cols = ring
            rest = win - st.fine.sum(axis=0)
            coarse = _emd(rest, max_imfs=max(1, k_all - nfine), sifting=self.sifting)[:-1]
            wts = _cycle_weights(coarse, self.min_cycles)
            if not (wts == 1.0).all():  # (all full weight: the IMFs as they are, x 1 exact)
                coarse = coarse[wts > 0] * wts[wts > 0, None]
            coarse_cols = self._bin(coarse, 0, W, 0, ncols, decimate=True)
            coarse_cols += st.fine_cols  # (the sum fine + coarse, without a new array)
            total_cols = coarse_cols
            n_imfs = nfine + coarse.shape[0]
        else:
            if self.method in ("eemd", "ceemdan"):
                ensemble = _eemd if self.method == "eemd" else _ceemdan
                parts = ensemble(
                    win,
                    trials=self.trials,
                    seed=self.seed,
                    sifting=self.sifting,
                    workers=self.ensemble_workers,
                )
            else:
                parts = _emd(win, max_imfs=k_all, sifting=self.sifting)
            imfs = parts[:-1]
            wts = _cycle_weights(imfs, self.min_cycles)
            imfs = imfs[wts > 0] * wts[wts > 0, None]
            total_cols = self._bin(imfs, 0, W, 0, ncols, decimate=True)
            n_imfs = imfs.shape[0]
        marginal = total_cols.sum(axis=1) * (cn / W)  # time average over the window
        dom, band = self._band_figures(marginal)
        hop_cols = total_cols[:, ncols - self.hop_cols :].copy()
        t0_ns = st.start_ns + int(round((end - W) * st.period_ns))
        t1_ns = st.start_ns + int(round(end * st.period_ns))
        c0_ns = st.start_ns + int(round((end - H) * st.period_ns))
        res = WindowResult(
            t_start_ns=t0_ns,
            t_end_ns=t1_ns,
            sample_rate_hz=fs,
            freq_edges_hz=edges,
            marginal=marginal,
            dominant_freq_hz=dom,
            band_amplitude=band,
            columns=hop_cols,
            columns_t0_ns=c0_ns,
            column_s=self.column_s,
            n_imfs=int(n_imfs),
            after_gap=st.pending_restart and first,
            restarts=st.restarts,
            bad_samples=st.bad,
            compute_s=time.perf_counter() - t_start,
        )
        st.windows_in_run += 1
        st.pending_restart = False
        st.restarts = 0
        st.bad = 0
        return res

    def _bin(
        self, rows: np.ndarray, s0: int, s1: int, col0: int, n_cols: int, decimate: bool = False
    ) -> np.ndarray:
        """H columns (nf, n_cols) of rows' samples [s0, s1): column c holds samples
        [s0 + c * col_n, ...); amplitude averaged per column. Instantaneous values are computed
        on the whole rows (so [0, s0) serves as a margin). With ``decimate`` each row is first
        subsampled by its power-of-two factor (>= 16 samples per mean period)."""
        fs = self._st.fs
        edges = self.freq_edges_hz
        out = np.zeros((edges.size - 1, n_cols))
        if rows.shape[0] == 0:
            return out
        if decimate:
            zc = _zero_crossings(rows)
            qs = [_decimation(r, zc=int(z)) for r, z in zip(rows, zc, strict=True)]
        else:
            qs = [1] * rows.shape[0]
        for k, q in enumerate(sorted(set(qs))):
            sel = [i for i, v in enumerate(qs) if v == q]
            sub = np.ascontiguousarray(rows[sel, ::q])
            amp, freq = instantaneous(sub, fs / q)
            use, tb = self._time_bin(q, sub.shape[1], s0, s1, col0)
            w = amp[:, use] * q if q > 1 else amp[:, use]
            # The first group is binned straight into the zeroed columns (the same sums as
            # zeros + its own columns); the others are added as before, in the same order.
            if k == 0:
                bin_points_on(w, freq[:, use], edges, self._uniform, tb, n_cols, out=out)
            else:
                out += bin_points_on(w, freq[:, use], edges, self._uniform, tb, n_cols)
        out /= self.col_n
        return out

    def _time_bin(self, q: int, n: int, s0: int, s1: int, col0: int):
        """Samples of a row subsampled by ``q`` (``n`` kept) that fall in [s0, s1), as a slice
        (the positions increase, so they are one run), and their time columns; the same few
        shapes recur every window, so they are kept."""
        key = (q, n, s0, s1, col0)
        got = self._time_bins.get(key)
        if got is None:
            pos = np.arange(n) * q
            use = np.flatnonzero((pos >= s0) & (pos < s1))
            tb = np.ascontiguousarray((pos[use] - s0) // self.col_n + col0, dtype=np.int64)
            run = slice(int(use[0]), int(use[-1]) + 1) if use.size else slice(0, 0)
            got = self._time_bins[key] = (run, tb)
        return got

    def _band_figures(self, marginal: np.ndarray) -> tuple[float, float]:
        band = self._band
        if not self._band_any:
            return float("nan"), 0.0
        vals = np.where(band, marginal, -np.inf)
        level = float(marginal[band].sum())
        if not np.isfinite(vals).any() or level <= 0:
            return float("nan"), level
        j = int(np.argmax(vals))
        fc = self._fc
        f = fc[j]
        if 0 < j < marginal.size - 1 and band[j - 1] and band[j + 1]:
            y0, y1, y2 = marginal[j - 1], marginal[j], marginal[j + 1]
            den = y0 - 2 * y1 + y2
            if den < 0:
                delta = 0.5 * (y0 - y2) / den
                f = fc[j] + min(max(delta, -0.5), 0.5) * (fc[j + 1] - fc[j])
        return float(f), level


def _cycle_weights(imfs: np.ndarray, min_cycles: float) -> np.ndarray:
    """Spectrum weight of each IMF from its number of oscillations in the window (2 zero
    crossings per cycle): 1 from ``min_cycles`` up, 0 below half of it, linear in between.
    Slower IMFs are trend-like (their instantaneous frequency is not defined by the window) and
    are left out like the residue; the ramp keeps a mode drifting across the threshold from
    switching the spectrum on and off."""
    if imfs.shape[0] == 0:
        return np.zeros(0)
    zc = _zero_crossings(imfs)
    if min_cycles <= 0:
        return np.ones(imfs.shape[0])
    cycles = zc / 2.0
    return np.clip((cycles - 0.5 * min_cycles) / (0.5 * min_cycles), 0.0, 1.0)


def _oscillating(imfs: np.ndarray, min_cycles: float) -> np.ndarray:
    """Mask of the IMFs given full weight by :func:`_cycle_weights`."""
    return _cycle_weights(imfs, min_cycles) >= 1.0


def _multiple(value: float, unit: float, name: str) -> int:
    k = value / unit
    if abs(k - round(k)) > 1e-9 * max(k, 1.0) or round(k) < 1:
        raise StreamConfigError(f"{name} ({value}) must be a whole multiple of column_s ({unit})")
    return int(round(k))


class HHTStreamBank:
    """One :class:`HHTStream` per channel key, updated in parallel threads.

    The numba kernels release the GIL, so ``workers`` threads give real parallelism across
    channels. Engines are created on first sight of a key (channels may start late).
    """

    def __init__(self, workers: int = 2, **engine_kwargs) -> None:
        if workers < 1:
            raise StreamConfigError(f"workers must be >= 1, got {workers}")
        self.engines: dict[str, HHTStream] = {}
        self._kwargs = engine_kwargs
        self._pool = ThreadPoolExecutor(max_workers=workers) if workers > 1 else None
        HHTStream(**engine_kwargs)  # validate the configuration now

    def update_many(
        self, blocks: list[tuple[str, int, float, np.ndarray, int | None]]
    ) -> dict[str, list[WindowResult]]:
        """Feed (key, t0_ns, sample_rate_hz, samples, seq) blocks; blocks of one key are applied
        in order. Returns the completed windows per key."""
        by_key: dict[str, list] = {}
        for b in blocks:
            by_key.setdefault(b[0], []).append(b)
        for key in by_key:
            if key not in self.engines:
                self.engines[key] = HHTStream(**self._kwargs)

        def run(key):
            eng = self.engines[key]
            out = []
            for _, t0, fs, x, seq in by_key[key]:
                out.extend(eng.update(t0, fs, x, seq))
            return key, out

        if self._pool is None:
            return dict(run(k) for k in by_key)
        return dict(self._pool.map(run, list(by_key)))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
