"""Sliding-window HHT engine: agreement with the offline transform, stability, data quality."""

from __future__ import annotations

import numpy as np
import pytest

from agent.monitor.hht import emd
from agent.monitor.hht.stream import HHTStream, HHTStreamBank, StreamConfigError
from agent.monitor.spectra import marginal_spectrum

FS = 512.0
NS_PER_S = 1_000_000_000


def _signal(dur_s: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(dur_s * FS)) / FS
    return (
        0.5 * np.sin(2 * np.pi * 0.7 * t + 0.3)
        + 0.2 * np.sin(2 * np.pi * 9.0 * t)
        + 0.05 * rng.standard_normal(t.size)
    )


def _feed(eng: HHTStream, x: np.ndarray, block: int, t0_ns: int = 0, seq0: int = 0) -> list:
    out = []
    for k, i in enumerate(range(0, x.size, block)):
        t = t0_ns + int(round(i / FS * NS_PER_S))
        out += eng.update(t, FS, x[i : i + block], seq=seq0 + k)
    return out


@pytest.fixture(scope="module")
def stream_results():
    x = _signal(24.0)
    eng = HHTStream()
    return x, _feed(eng, x, 128)


def test_windows_cover_the_stream(stream_results) -> None:
    x, res = stream_results
    assert len(res) == 15  # 10 s window, 1 s hop, 24 s of data
    for k, r in enumerate(res):
        assert r.t_start_ns == k * NS_PER_S and r.t_end_ns == (k + 10) * NS_PER_S
        assert r.columns.shape == (r.freq_edges_hz.size - 1, 8)
        assert r.columns_t0_ns == (k + 9) * NS_PER_S
        assert np.all(np.isfinite(r.marginal)) and not r.after_gap


def _offline(x: np.ndarray, r) -> np.ndarray:
    """Offline marginal (time mean) of the same window: full EMD, same trend rule."""
    from agent.monitor.hht.stream import _cycle_weights

    i0 = int(round(r.t_start_ns / NS_PER_S * FS))
    imfs = emd(x[i0 : i0 + int(10 * FS)])[:-1]
    imfs = imfs * _cycle_weights(imfs, 2.0)[:, None]
    return marginal_spectrum(imfs, FS, freq_edges_hz=r.freq_edges_hz, normalize="mean").h


def _band(r, h: np.ndarray, lo: float, hi: float) -> float:
    fc = 0.5 * (r.freq_edges_hz[1:] + r.freq_edges_hz[:-1])
    return float(h[(fc >= lo) & (fc <= hi)].sum())


def test_stream_agrees_with_offline_transform(stream_results) -> None:
    # The reuse (local sifting of the fast IMFs) must not change what a full recomputation of
    # every window would show. EMD of a 10 s window is itself variable from window to window
    # (end effects, mode mixing with the noise), so compare statistics over the windows.
    x, res = stream_results
    off = [_offline(x, r) for r in res]
    lv_off = np.array([_band(r, h, 0.1, 2.0) for r, h in zip(res, off, strict=True)])
    lv_st = np.array([r.band_amplitude for r in res])
    assert lv_st.mean() == pytest.approx(lv_off.mean(), rel=0.1)
    assert lv_st.std() <= 1.3 * lv_off.std() + 0.01
    # the 0.7 Hz tone of amplitude 0.5: its bins hold its amplitude, it dominates the band
    tone = np.array([_band(r, r.marginal, 0.4, 1.0) for r in res])
    assert np.all(np.abs(tone - 0.5) < 0.15) and abs(tone.mean() - 0.5) < 0.05
    assert np.median([r.dominant_freq_hz for r in res]) == pytest.approx(0.7, abs=0.1)
    # the whole spectrum on 1 Hz bins, averaged over windows
    agg = lambda h: np.add.reduceat(h, np.arange(0, h.size, 10))  # noqa: E731
    a = agg(np.mean(off, axis=0))
    b = agg(np.mean([r.marginal for r in res], axis=0))
    assert np.abs(a - b).sum() < 0.1 * a.sum()


def test_outputs_do_not_jump_when_the_imf_count_changes() -> None:
    x = _signal(40.0, seed=4)
    res = _feed(HHTStream(), x, 512)
    levels = np.array([r.band_amplitude for r in res])
    counts = np.array([r.n_imfs for r in res])
    assert np.ptp(counts) >= 1  # the test needs windows with different IMF counts
    step = np.abs(np.diff(levels))
    changed = np.diff(counts) != 0
    # a change of the IMF count moves the band level no more than any other hop does
    # (typical steps; single windows of a 10 s EMD can move the 0.1-2 Hz level by ~0.2-0.3
    # either way, with or without a count change - see docs/hht.md)
    assert np.median(step[changed]) <= 2.0 * np.median(step[~changed]) + 0.01
    tone = np.array([_band(r, r.marginal, 0.4, 1.0) for r in res])
    assert np.all(np.abs(tone - 0.5) < 0.25) and abs(np.median(tone) - 0.5) < 0.06


def test_block_size_does_not_matter() -> None:
    x = _signal(13.0, seed=2)
    a = _feed(HHTStream(), x, 100)
    b = _feed(HHTStream(), x, 1024)
    assert len(a) == len(b) == 4
    for ra, rb in zip(a, b, strict=True):
        assert np.array_equal(ra.marginal, rb.marginal)


def test_time_gap_restarts_the_window() -> None:
    x = _signal(30.0, seed=3)
    eng = HHTStream()
    first = _feed(eng, x[: int(12 * FS)], 256)
    assert len(first) == 3
    # 0.5 s of data lost: the next block starts 12.5 s in
    gap_t0 = int(12.5 * NS_PER_S)
    after = _feed(eng, x[int(12.5 * FS) :], 256, t0_ns=gap_t0, seq0=10_000)
    assert after, "windows resume after a full window of new data"
    assert after[0].after_gap and after[0].restarts == 1
    assert all(r.t_start_ns >= gap_t0 for r in after)  # no window spans the gap
    assert not any(r.after_gap for r in after[1:])


def test_sequence_jump_restarts_even_with_contiguous_time() -> None:
    x = _signal(22.0, seed=5)
    eng = HHTStream()
    res = []
    blk = 256
    for k, i in enumerate(range(0, x.size, blk)):
        seq = k if k < 10 else k + 3  # three blocks announced lost (at 5 s)
        res += eng.update(int(round(i / FS * NS_PER_S)), FS, x[i : i + blk], seq=seq)
    restart_t = int(round(10 * blk / FS * NS_PER_S))
    assert res and res[0].after_gap and res[0].t_start_ns == restart_t


def test_non_finite_samples_are_flagged_never_propagated() -> None:
    x = _signal(25.0, seed=6)
    x[int(3 * FS) : int(3 * FS) + 5] = np.nan
    x[int(4 * FS)] = np.inf
    res = _feed(HHTStream(), x, 512)
    assert res
    assert res[0].after_gap and res[0].bad_samples == 6 and res[0].restarts == 2
    assert res[0].t_start_ns > 4 * NS_PER_S
    for r in res:
        assert np.all(np.isfinite(r.marginal)) and np.all(np.isfinite(r.columns))


def test_late_channel_and_bank() -> None:
    x = _signal(12.0, seed=7)
    bank = HHTStreamBank(workers=2)
    try:
        out1 = bank.update_many([("a", 0, FS, x[: int(11 * FS)], 0)])
        out2 = bank.update_many(
            [("a", int(11 * NS_PER_S), FS, x[int(11 * FS) :], 1), ("b", 5 * NS_PER_S, FS, x, 0)]
        )
    finally:
        bank.close()
    assert len(out1["a"]) == 2 and len(out2["a"]) == 1
    assert len(out2["b"]) == 3 and out2["b"][0].t_start_ns == 5 * NS_PER_S


@pytest.mark.parametrize("method", ["eemd", "ceemdan"])
def test_ensemble_methods_stream(method: str) -> None:
    x = _signal(11.0, seed=8)
    res = _feed(HHTStream(method=method, trials=4), x, 512)
    assert len(res) == 2
    assert res[0].dominant_freq_hz == pytest.approx(0.7, abs=0.15)


def test_bad_configuration() -> None:
    with pytest.raises(StreamConfigError):
        HHTStream(hop_s=0.3)  # not a multiple of the 0.125 s column
    with pytest.raises(StreamConfigError):
        HHTStream(hop_s=20.0)
    with pytest.raises(StreamConfigError):
        HHTStream(method="fft")
    eng = HHTStream()
    with pytest.raises(StreamConfigError):
        eng.update(0, 1001.0, np.zeros(100))  # 0.125 s is not whole samples at 1001 S/s
    with pytest.raises(ValueError):
        HHTStream().update(0, FS, np.zeros((2, 2)))
