"""EMD, EEMD, CEEMDAN and instantaneous frequency against closed forms and PyEMD (thesis 3.6).

PyEMD (package EMD-signal) is a test-only, independent implementation; comparisons run on short
signals to keep the file fast. Envelope checks use scipy's CubicSpline, not our spline kernel.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from agent.monitor.hht import HHTInputError, Sifting, ceemdan, core, eemd, emd, instantaneous

PyEMD = pytest.importorskip("PyEMD")

FS = 1024.0


def _t(n: int) -> np.ndarray:
    return np.arange(n) / FS


def _extrema_zc(c: np.ndarray) -> tuple[int, int]:
    """Independent count of strict local extrema and sign changes (numpy only)."""
    d = np.diff(c)
    n_ext = int(np.sum((d[:-1] > 0) & (d[1:] < 0)) + np.sum((d[:-1] < 0) & (d[1:] > 0)))
    s = np.sign(c)
    s = s[s != 0]
    return n_ext, int(np.sum(s[1:] != s[:-1]))


def _envelope_mean_ratio(c: np.ndarray, trim: float = 0.1) -> float:
    """mean|(U + L)/2| / mean((U - L)/2) over the interior, U, L natural splines (scipy)."""
    d = np.diff(c)
    imax = np.nonzero((d[:-1] > 0) & (d[1:] < 0))[0] + 1
    imin = np.nonzero((d[:-1] < 0) & (d[1:] > 0))[0] + 1
    i = np.arange(c.size)
    lo, hi = int(trim * c.size), int((1 - trim) * c.size)
    sel = (i >= max(imax[0], imin[0], lo)) & (i <= min(imax[-1], imin[-1], hi))
    up = CubicSpline(imax, c[imax], bc_type="natural")(i[sel])
    dn = CubicSpline(imin, c[imin], bc_type="natural")(i[sel])
    return float(np.mean(np.abs(up + dn) / 2) / np.mean((up - dn) / 2))


def _separation_error(imfs: np.ndarray, comp: np.ndarray, trim: int) -> float:
    """Relative L2 error of the IMF (or sum of two adjacent IMFs) best matching ``comp``."""
    best = np.inf
    core = slice(trim, comp.size - trim)
    cands = list(imfs) + [imfs[k] + imfs[k + 1] for k in range(len(imfs) - 1)]
    for c in cands:
        e = np.linalg.norm(c[core] - comp[core]) / np.linalg.norm(comp[core])
        best = min(best, e)
    return float(best)


def _pyemd_emd(x: np.ndarray) -> np.ndarray:
    return PyEMD.EMD()(x)


@pytest.fixture(scope="module")
def mixed() -> np.ndarray:
    rng = np.random.default_rng(3)
    t = _t(4096)
    return (
        np.sin(2 * np.pi * 3 * t)
        + 0.5 * np.sin(2 * np.pi * 40 * t + 0.4)
        + 0.1 * rng.standard_normal(t.size)
        + 0.2 * t
    )


@pytest.mark.parametrize("stop", ["cauchy", "snumber", "rilling", "fixed"])
def test_emd_complete_and_imfs_valid(mixed: np.ndarray, stop: str) -> None:
    parts, info = emd(mixed, stop=stop, return_info=True)
    assert parts.shape[1] == mixed.size and parts.shape[0] >= 3
    err = np.linalg.norm(parts.sum(axis=0) - mixed) / np.linalg.norm(mixed)
    assert err < 1e-10
    for k, c in enumerate(parts[:-1]):
        n_ext, n_zc = _extrema_zc(c)
        if stop != "fixed" and info.converged[k]:
            assert abs(n_ext - n_zc) <= 1, (k, n_ext, n_zc)
    # residue: fewer than three extrema, or the IMF limit was hit
    n_ext, _ = _extrema_zc(parts[-1])
    assert n_ext < 3 or parts.shape[0] - 1 == int(np.log2(mixed.size))


def test_every_imf_meets_both_conditions(mixed: np.ndarray) -> None:
    parts, info = emd(mixed, return_info=True)
    assert info.converged.all()
    ref = _pyemd_emd(mixed)
    for c in parts[:-1]:
        n_ext, n_zc = _extrema_zc(c)
        assert abs(n_ext - n_zc) <= 1
        if n_ext >= 8:  # the envelope mean needs a few oscillations to be defined
            assert _envelope_mean_ratio(c) < 0.1
    # and they are at least as symmetric as PyEMD's on the same signal
    ours = np.median([_envelope_mean_ratio(c) for c in parts[:-1] if _extrema_zc(c)[0] >= 8])
    theirs = np.median([_envelope_mean_ratio(c) for c in ref[:-1] if _extrema_zc(c)[0] >= 8])
    assert ours <= 1.25 * theirs + 0.01


def _multitone(seed: int, n: int = 20480) -> np.ndarray:
    """Three AM/FM tones (0.5-120 Hz) with or without noise, or a train of decaying 2.7 Hz
    pulses: 10 s records at 2048 S/s of the kind that exhausted the old 100-sift budget."""
    r = np.random.default_rng(seed)
    t = _t(n)
    if seed % 3 == 0:
        imp = np.zeros(n)
        imp[r.integers(0, n, 30)] = r.standard_normal(30)
        k = np.arange(2048)
        h = np.exp(-k / 200.0) * np.sin(2 * np.pi * 2.7 * k / FS)
        return np.convolve(imp, h)[:n] + 0.01 * r.standard_normal(n)
    x = np.zeros(n)
    for _ in range(3):
        f, am = r.uniform(0.5, 120), r.uniform(0, 0.8)
        dev = r.uniform(0, 0.3) * f / r.uniform(0.2, 3)
        env = 1 + am * np.cos(2 * np.pi * r.uniform(0.1, 3) * t)
        x += r.uniform(0.2, 1) * env * np.cos(2 * np.pi * f * t + dev * np.sin(2 * np.pi * t))
    return x + (0.05 * r.standard_normal(n) if seed % 2 else 0.0)


@pytest.mark.parametrize("stop", ["cauchy", "snumber", "rilling"])
def test_every_imf_meets_the_imf_condition_even_past_the_sift_budget(stop: str) -> None:
    """Huang's condition (|extrema - zero crossings| <= 1) holds for every IMF, also for those
    whose stopping rule did not converge within ``max_sifts`` (issue 18: before, about half of
    such records had an IMF with 2-16 more extrema than zero crossings)."""
    past_budget = 0
    for seed in (0, 5, 8, 11, 17, 21):
        x = _multitone(seed)
        parts, info = emd(x, stop=stop, return_info=True)
        past_budget += int(np.sum(~info.converged))
        for k, c in enumerate(parts[:-1]):
            n_ext, n_zc = _extrema_zc(c)
            assert abs(n_ext - n_zc) <= 1, (seed, k, n_ext, n_zc, info.sifts[k])
        assert np.allclose(parts.sum(axis=0), x, rtol=0, atol=1e-9 * np.ptp(x))
    if stop == "cauchy":
        assert past_budget >= 3  # the records do exercise the extension
    # with the old hard budget the same records do break the condition: the test can fail
    if stop == "cauchy":
        parts, info = emd(_multitone(5), extra_sifts=0, return_info=True)
        worst = max(abs(np.subtract(*_extrema_zc(c))) for c in parts[:-1])
        assert worst > 1 and not info.converged.all()


def test_separates_tones_at_least_as_well_as_pyemd() -> None:
    t = _t(4096)
    a = np.sin(2 * np.pi * 5 * t)
    b = 0.5 * np.sin(2 * np.pi * 60 * t + 1.0)
    x = a + b
    ours = emd(x)
    ref = _pyemd_emd(x)
    for comp in (a, b):
        e_ours = _separation_error(ours[:-1], comp, 200)
        e_ref = _separation_error(ref[:-1], comp, 200)
        assert e_ours < 0.05
        assert e_ours <= 1.1 * e_ref + 0.005


def test_separates_am_fm_signal() -> None:
    t = _t(4096)
    amfm = (1 + 0.4 * np.cos(2 * np.pi * 1.5 * t)) * np.cos(
        2 * np.pi * 80 * t + 3 * np.sin(2 * np.pi * 2 * t)
    )
    slow = 0.8 * np.cos(2 * np.pi * 6 * t)
    x = amfm + slow
    ours = emd(x)
    ref = _pyemd_emd(x)
    for comp in (amfm, slow):
        e_ours = _separation_error(ours[:-1], comp, 200)
        e_ref = _separation_error(ref[:-1], comp, 200)
        assert e_ours < 0.1
        assert e_ours <= 1.1 * e_ref + 0.005
    # the AM/FM mode's instantaneous frequency follows 80 + 6 cos(2 pi 2 t) Hz
    k = int(np.argmin([np.linalg.norm(c - amfm) for c in ours[:-1]]))
    amp, f = instantaneous(ours[k], FS)
    f_true = 80 + 6 * np.cos(2 * np.pi * 2 * t)
    core = slice(200, -200)
    assert np.median(np.abs(f[0, core] - f_true[core]) / f_true[core]) < 0.01
    a_true = 1 + 0.4 * np.cos(2 * np.pi * 1.5 * t)
    assert np.median(np.abs(amp[0, core] - a_true[core])) < 0.05


@pytest.mark.parametrize("method", ["nht", "hilbert"])
def test_chirp_instantaneous_frequency_within_one_percent(method: str) -> None:
    n = 8192
    t = _t(n)
    f0, f1 = 20.0, 80.0
    dur = n / FS
    x = 2.5 * np.cos(2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / dur * t**2))
    f_true = f0 + (f1 - f0) / dur * t
    amp, f = instantaneous(x, FS, method)
    edge = 32  # 31 ms (under one period at 20 Hz): the end zone of the transform
    rel = np.abs(f[0, edge:-edge] - f_true[edge:-edge]) / f_true[edge:-edge]
    assert rel.max() < 0.01
    assert np.max(np.abs(amp[0, edge:-edge] - 2.5)) < 0.05 * 2.5
    # and through EMD: a pure chirp is one IMF
    parts = emd(x)
    _, f2 = instantaneous(parts[0], FS, method)
    rel2 = np.abs(f2[0, 64:-64] - f_true[64:-64]) / f_true[64:-64]
    assert np.percentile(rel2, 99) < 0.01


def test_nht_is_stable_at_low_amplitude() -> None:
    # a tone whose amplitude falls to 1e-6 of its peak: the normalised transform keeps the
    # frequency (the carrier has unit amplitude), the plain one loses it.
    t = _t(4096)
    env = np.exp(-3.5 * t)  # 1 -> 1e-6 over 4 s
    x = env * np.cos(2 * np.pi * 30 * t)
    core = slice(100, -100)
    amp, f = instantaneous(x, FS, "nht")
    assert np.max(np.abs(f[0, core] - 30.0)) < 0.02 * 30.0
    assert np.max(np.abs(amp[0, core] / env[core] - 1.0)) < 0.02
    amp_p, f_p = instantaneous(x, FS, "hilbert")
    assert np.max(np.abs(f_p[0, core] - 30.0)) > 10 * np.max(np.abs(f[0, core] - 30.0))


def test_eemd_ceemdan_complete_reproducible_and_worker_independent(mixed: np.ndarray) -> None:
    x = mixed[:2048]
    for fn, kw in ((eemd, {"noise_std": 0.2}), (ceemdan, {"epsilon": 0.2})):
        a = fn(x, trials=12, seed=7, workers=1, **kw)
        b = fn(x, trials=12, seed=7, workers=2, **kw)
        d = fn(x, trials=12, seed=7, workers=5, **kw)  # more threads than cores
        c = fn(x, trials=12, seed=8, workers=2, **kw)
        assert np.array_equal(a, b), fn.__name__  # bit-identical whatever the worker count
        assert np.array_equal(a, d), fn.__name__
        assert a.shape != c.shape or not np.array_equal(a, c)
        err = np.linalg.norm(a.sum(axis=0) - x) / np.linalg.norm(x)
        assert err < 1e-10, fn.__name__


def test_every_trial_gets_its_own_noise() -> None:
    from agent.monitor.hht.ensemble import trial_noise

    w = trial_noise(5, 6, 1000)
    c = np.corrcoef(w)
    assert np.all(np.abs(c[np.triu_indices(6, 1)]) < 0.15)
    # trial i's noise depends on (seed, i) only
    assert np.array_equal(trial_noise(5, 2, 1000, start=3), w[3:5])


def test_ceemdan_separates_at_least_as_well_as_pyemd() -> None:
    t = _t(2048)
    a = np.sin(2 * np.pi * 4 * t)
    b = 0.6 * np.sin(2 * np.pi * 50 * t)
    x = a + b
    # same noise level in both (PyEMD's default epsilon; the residual noise of a mode scales
    # with epsilon / sqrt(trials), so unequal levels would compare the settings, not the code)
    ours = ceemdan(x, trials=20, seed=1, epsilon=0.005)
    ref = PyEMD.CEEMDAN(trials=20, seed=1, parallel=False, epsilon=0.005)(x)
    for comp in (a, b):
        e_ours = _separation_error(ours[:-1], comp, 150)
        e_ref = _separation_error(ref[:-1], comp, 150)
        assert e_ours < 0.1
        assert e_ours <= 1.1 * e_ref + 0.01


def test_eemd_separates_tones_at_least_as_well_as_pyemd() -> None:
    t = _t(2048)
    a = np.sin(2 * np.pi * 4 * t)
    b = 0.6 * np.sin(2 * np.pi * 50 * t)
    x = a + b
    width = 0.05  # PyEMD: noise std = width * range(x); ours: noise_std * std(x), matched
    ref_eemd = PyEMD.EEMD(trials=20, noise_width=width, parallel=False)
    ref_eemd.noise_seed(2)
    ref = ref_eemd(x)
    ours = eemd(x, trials=20, seed=2, noise_std=width * np.ptp(x) / np.std(x))
    for comp in (a, b):
        e_ours = _separation_error(ours[:-1], comp, 150)
        e_ref = _separation_error(ref[:-1], comp, 150)
        assert e_ours < 0.2
        assert e_ours <= 1.1 * e_ref + 0.01


def test_bad_input_raises() -> None:
    x = np.sin(np.arange(100.0))
    x[10] = np.nan
    with pytest.raises(HHTInputError, match="non-finite"):
        emd(x)
    with pytest.raises(HHTInputError, match="1-D"):
        emd(np.zeros((3, 10)))
    with pytest.raises(HHTInputError, match="stop"):
        Sifting(stop="bogus")
    with pytest.raises(HHTInputError):
        eemd(np.sin(np.arange(100.0)), trials=0)
    # a constant or monotonic signal has no IMF: only the residue row
    parts = emd(np.linspace(0, 1, 200))
    assert parts.shape == (1, 200)


def _quake_window(seed: int, n: int = 20480, fs: float = 2048.0):
    """The benchmark signal: decaying 1.3 Hz pulse train, FM 6.6 Hz mode, broadband noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    slow = 0.5 * np.sin(2 * np.pi * 1.3 * t) * np.exp(-0.1 * t)
    mode = 0.2 * np.sin(2 * np.pi * 6.6 * t + 0.3 * np.sin(2 * np.pi * 0.2 * t))
    return slow + mode + 0.05 * rng.standard_normal(n), slow, mode


def test_emd_reproduces_pyemd_decomposition() -> None:
    # same sifting rule (PyEMD's default), same mirrored-extrema ends, same not-a-knot
    # envelopes: the IMFs agree with PyEMD's to rounding, row by row
    # and the same number of sifts (PyEMD builds one pair of envelopes per sift)
    for x in (_quake_window(0, n=8192)[0], _quake_window(5, n=6000)[0][::-1].copy()):
        ours, info = emd(x, return_info=True)
        pe = PyEMD.EMD()
        calls = []
        spline = pe.extract_max_min_spline
        pe.extract_max_min_spline = lambda t, s, c=calls, f=spline: c.append(1) or f(t, s)
        ref = pe(x)
        assert ours.shape == ref.shape
        for k in range(ours.shape[0]):
            err = np.linalg.norm(ours[k] - ref[k]) / np.linalg.norm(ref[k])
            assert err < 1e-8, (k, err)
        assert int(info.sifts.sum()) == len(calls)


def test_separation_of_the_benchmark_signal_at_least_pyemd() -> None:
    # mode mixing with the noise makes single windows a lottery; over several noise draws our
    # separation of the 1.3 Hz and 6.6 Hz components must be at least PyEMD's
    e_ours, e_ref = [], []
    for seed in range(4):
        x, slow, mode = _quake_window(seed)
        ours = emd(x)
        ref = _pyemd_emd(x)
        for comp in (slow, mode):
            e_ours.append(_separation_error(ours[:-1], comp, 1024))
            e_ref.append(_separation_error(ref[:-1], comp, 1024))
    assert np.mean(e_ours) <= np.mean(e_ref) + 1e-6
    assert np.mean(e_ours) < 0.3


def test_vector_helpers_match_their_scalar_definitions() -> None:
    from numba import njit

    from agent.monitor.hht.simd import horner4, horner8, put8_offset

    @njit
    def both(dst, at, src, src_at, off, out, out_at, u0, c):
        put8_offset(dst, at, src, src_at, off)
        horner8(out, out_at, u0, c[0], c[1], c[2], c[3])
        horner4(out, out_at + 10, c[0], c[1], c[2], c[3])

    rng = np.random.default_rng(5)
    src = rng.integers(-1000, 1000, 40)
    dst = np.full(30, -7, np.int64)
    out = np.full(30, np.nan)
    c = rng.standard_normal(4)
    both(dst, 5, src, 11, 123, out, 9, -2.5, c)
    expect = np.full(30, -7, np.int64)
    expect[5:13] = src[11:19] + 123
    assert np.array_equal(dst, expect)  # the 8 lanes and nothing around them
    u = -2.5 + np.arange(8)
    assert np.allclose(out[9:17], c[0] + u * (c[1] + u * (c[2] + u * c[3])), rtol=1e-14)
    q = np.arange(4.0)
    assert np.allclose(out[19:23], c[0] + q * (c[1] + q * (c[2] + q * c[3])), rtol=1e-14)
    assert np.isnan(out[:9]).all() and np.isnan(out[17:19]).all() and np.isnan(out[23:]).all()


def test_envelope_spline_matches_scipy_not_a_knot() -> None:
    rng = np.random.default_rng(11)
    for k in (2, 3, 4, 5, 9, 40, 700, 2500):  # 700+ knots run the split elimination
        t = np.cumsum(rng.integers(1, 7, k)).astype(float) - 4.0
        y = rng.standard_normal(k)
        n = int(t[-1]) + 3
        e, g, w, out = np.empty(k), np.empty(k), np.empty(k), np.empty(n + 8)
        core.nak_spline_eval(t, y, k, e, g, w, out, n, 0.5)
        xs = np.arange(n)
        if k >= 4:
            ref = CubicSpline(t, y)(xs)
        elif k == 3:
            ref = np.polyval(np.polyfit(t, y, 2), xs)
        else:
            ref = y[0] + (y[1] - y[0]) / (t[1] - t[0]) * (xs - t[0])
        assert np.max(np.abs(2 * out[:n] - ref)) < 1e-9 * max(1.0, np.max(np.abs(ref))), k


def test_natural_envelope_spline_matches_scipy_natural() -> None:
    rng = np.random.default_rng(12)
    for k in (2, 3, 4, 9, 700):
        t = np.cumsum(rng.integers(1, 7, k)).astype(float) - 4.0
        y = rng.standard_normal(k)
        n = int(t[-1]) + 3
        m2, work, out = np.empty(k), np.empty(k), np.empty(n + 8)
        core.natural_spline(t, y, k, m2, work)
        core._spline_out(t, y, m2, k, out, n, 0.5, work, np.empty(k))
        ref = CubicSpline(t, y, bc_type="natural")(np.arange(n))
        assert np.max(np.abs(2 * out[:n] - ref)) < 1e-9 * max(1.0, np.max(np.abs(ref))), k


def test_emd_with_natural_splines_reproduces_pyemd_with_natural_splines(monkeypatch) -> None:
    # the natural end condition of the issue text, against PyEMD with scipy's natural
    # CubicSpline patched into its envelopes (its 3-point spline is natural already)
    import importlib

    pe_mod = importlib.import_module("PyEMD.EMD")
    monkeypatch.setattr(
        pe_mod, "cubic", lambda xk, yk, xs: CubicSpline(xk, yk, bc_type="natural")(xs)
    )
    for x in (_quake_window(1, n=8192)[0], _quake_window(6, n=5000)[0][::-1].copy()):
        ours, info = emd(x, spline="natural", return_info=True)
        ref = PyEMD.EMD()(x)
        assert ours.shape == ref.shape
        for k in range(ours.shape[0]):
            err = np.linalg.norm(ours[k] - ref[k]) / np.linalg.norm(ref[k])
            assert err < 1e-8, (k, err)
        assert np.linalg.norm(ours.sum(axis=0) - x) / np.linalg.norm(x) < 1e-10
        assert info.converged.all()
        for c in ours[:-1]:
            n_ext, n_zc = _extrema_zc(c)
            assert abs(n_ext - n_zc) <= 1
    # and it differs from the not-a-knot default (the option really switches the spline)
    assert not np.allclose(emd(x, spline="natural")[0], emd(x)[0])
    with pytest.raises(HHTInputError, match="spline"):
        emd(x, spline="clamped")


def test_extrema_scan_against_reference_with_plateaus_and_zeros() -> None:
    rng = np.random.default_rng(2)
    for trial in range(60):
        n = int(rng.integers(5, 300))
        x = np.round(rng.standard_normal(n), 1 if trial % 2 else 6)  # ties and zeros
        imax = np.empty(n, np.int64)
        imin = np.empty(n, np.int64)
        flags = np.zeros(core.flags_len(n), np.uint8)
        nmax, nmin, nzc, nbad = core.extrema_scan(x, imax, imin, flags)
        # reference: plateau-aware scan in plain Python
        rmax, rmin, i = [], [], 1
        while i < n - 1:
            if x[i] == x[i - 1]:
                i += 1
                continue
            j = i
            while j < n - 1 and x[j + 1] == x[i]:
                j += 1
            if j >= n - 1:
                break
            if x[i] > x[i - 1] and x[i] > x[j + 1]:
                rmax.append((i + j) // 2)
            elif x[i] < x[i - 1] and x[i] < x[j + 1]:
                rmin.append((i + j) // 2)
            i = j + 1
        s = np.sign(x)
        s = s[s != 0]
        assert list(imax[:nmax]) == rmax and list(imin[:nmin]) == rmin
        assert nzc == int(np.sum(s[1:] != s[:-1]))
        assert nbad == int(np.sum(x[rmax] <= 0) + np.sum(x[rmin] >= 0))


def test_ceemdan_noise_modes_cached_on_disk(tmp_path, monkeypatch) -> None:
    from agent.monitor.hht import ensemble

    x = _quake_window(3, n=1024)[0]
    ensemble._NOISE_CACHE.clear()
    a = ceemdan(x, trials=6, seed=4, noise_cache_dir=tmp_path)
    files = list(tmp_path.glob("ceemdan_noise_*.npz"))
    assert len(files) == 1
    # a new process (empty memory cache) loads them instead of recomputing
    ensemble._NOISE_CACHE.clear()
    monkeypatch.setattr(ensemble, "_compute_noise_modes", lambda *a, **k: pytest.fail("recomputed"))
    b = ceemdan(x, trials=6, seed=4, noise_cache_dir=tmp_path)
    assert np.array_equal(a, b)
    monkeypatch.undo()
    # a damaged cache file is recomputed (same result) and rewritten
    files[0].write_bytes(b"garbage")
    ensemble._NOISE_CACHE.clear()
    c = ceemdan(x, trials=6, seed=4, noise_cache_dir=tmp_path)
    assert np.array_equal(a, c)
    assert files[0].stat().st_size > 1000


def test_decimated_marginal_spectrum_keeps_the_total_and_coarse_shape() -> None:
    from agent.monitor.spectra import marginal_spectrum

    x = _quake_window(7, n=16384)[0]
    imfs = emd(x)[:-1]
    edges = np.linspace(0, 20, 11)  # 2 Hz bins: the smoothing of the frequency stays inside
    full = marginal_spectrum(imfs, 2048.0, freq_edges_hz=edges, normalize="mean")
    dec = marginal_spectrum(imfs, 2048.0, freq_edges_hz=edges, normalize="mean", decimate=True)
    assert dec.h.sum() == pytest.approx(full.h.sum(), rel=1e-3)
    assert np.abs(dec.h - full.h).sum() < 0.02 * full.h.sum()


def test_ceemdan_shared_noise_bank(tmp_path, monkeypatch) -> None:
    # records of one octave of length share the noise of the next power of two samples:
    # a bank row is the first samples of the unit-std EMD mode of that longer noise (checked
    # against the public emd() of the same noise), the decomposition separates two tones
    # (closed form) about as well as PyEMD's, does not depend on the threads, and a new
    # process maps the bank from disk instead of recomputing it
    from agent.monitor.hht import ceemdan_modes, ensemble, noise_length
    from agent.monitor.hht.ensemble import trial_noise

    assert [noise_length(n) for n in (100, 4096, 4097, 61440, 139264)] == [
        4096, 4096, 8192, 65536, 262144,
    ]  # fmt: skip
    t = _t(3000)
    a = np.sin(2 * np.pi * 4 * t)
    b = 0.6 * np.sin(2 * np.pi * 50 * t)
    x = a + b
    length = noise_length(x.size)
    ensemble._BANKS.clear()
    kw = dict(trials=10, seed=3, epsilon=0.005, noise_length=length, noise_cache_dir=tmp_path)
    ours = ceemdan(x, workers=2, **kw)
    assert np.array_equal(ours, ceemdan(x, workers=1, **kw))
    assert np.array_equal(ours, np.array(list(ceemdan_modes(x, **kw))))
    assert np.linalg.norm(ours.sum(axis=0) - x) / np.linalg.norm(x) < 1e-12
    ref = PyEMD.CEEMDAN(trials=10, seed=1, parallel=False, epsilon=0.005)(x)
    for comp in (a, b):
        e_ours = _separation_error(ours[:-1], comp, 200)
        assert e_ours < 0.1
        # noise of another length than the record's: same level of separation, not the
        # same numbers (0.03-0.07 over seeds for the 4 Hz tone either way, PyEMD 0.04)
        assert e_ours <= 1.5 * _separation_error(ref[:-1], comp, 200) + 0.02
    (bank_file,) = tmp_path.glob("ceemdan_bank_L4096_t10_s3_*[0-9a-f].npy")  # + .nmodes.npy
    bank = np.load(bank_file, mmap_mode="r")
    assert bank.dtype == np.float32 and bank.shape == (12, 10, 4096)
    w = trial_noise(3, 1, length, start=5)[0]
    modes = emd(w, max_imfs=bank.shape[0])
    for k in range(3):
        expect = modes[k] / np.std(modes[k])
        assert np.allclose(bank[k, 5], expect, rtol=0, atol=1e-6 * np.abs(expect).max())
    ensemble._BANKS.clear()
    monkeypatch.setattr(ensemble, "_compute_noise_modes", lambda *a, **k: pytest.fail("recomputed"))
    assert np.array_equal(ours, ceemdan(x, workers=2, **kw))
    with pytest.raises(HHTInputError, match="noise_length"):
        ceemdan(x, trials=2, noise_length=x.size - 1)
