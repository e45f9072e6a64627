"""Noise-assisted EMD: EEMD (Wu & Huang 2009) and improved CEEMDAN (Colominas et al. 2014).

Thesis 3.6.1, Eq 3-162 (EEMD) and Eq 3-170 to 3-176 (improved CEEMDAN).

Reproducibility
---------------
Trial i always gets the noise of ``numpy.random.default_rng(SeedSequence(seed, spawn_key=(i,)))``,
the i-th child of ``SeedSequence(seed).spawn``: its noise depends only on (seed, i), never on the
number of workers or on the order in which trials finish. Blocks of trials are handed to
``workers`` threads (the next undone block goes to the first free thread; a block is one nogil
numba call), each thread with its own scratch arrays allocated once, each trial writing its
own output slot; ensemble means are summed in trial order afterwards, so the result is
bit-identical for any ``workers`` (PyEMD's parallel EEMD instead draws noise in each worker
process, so its trials depend on the pool).

CEEMDAN noise modes
-------------------
The modes E_k(w_i) of the noise realisations do not depend on the signal; they are computed once
per (seed, trials, n, max_imfs, sifting) and kept in a small in-memory cache, so a sliding-window
analysis pays for them once. Memory: trials * n_modes * n * 8 bytes (100 trials of a
20480-sample window with 14 modes: about 230 MB). Optionally they are also stored on disk
(``noise_cache_dir`` argument or the ``SILOQUAKE_NOISE_CACHE_DIR`` environment variable; one
``.npz`` file per key, the same 230 MB), so that the first call of a new process only loads
them; a file that cannot be read is recomputed and rewritten.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path

import numba
import numpy as np

from agent.monitor.hht import core
from agent.monitor.hht.emd import (
    HHTInputError,
    Sifting,
    _workspace,
    as_signal,
    default_max_imfs,
    make_sifting,
)

# Trials per parallel batch: bounds memory to batch * (max_imfs + 1) * n floats for EEMD.
_BATCH = 32


def _n_workers(workers: int | None) -> int:
    """Threads for a trial loop: ``workers``, or numba's thread count when None."""
    if workers is None:
        return max(1, int(numba.get_num_threads()))
    w = int(workers)
    if w < 1:
        raise HHTInputError(f"workers must be >= 1, got {workers}")
    return w


def _run_blocks(n_tasks: int, workers: int, make_state, run_block) -> None:
    """Run ``run_block(start, stop, state)`` over blocks covering range(n_tasks) on ``workers``
    threads.

    Each thread builds its own ``state`` (scratch arrays) once and takes the next undone block
    until none is left (dynamic assignment: a core slowed by other load simply does fewer
    blocks). A block is one nogil numba call, so a thread touches the GIL only between blocks
    (about 8 blocks per thread; per-trial calls made the threads queue for the GIL when the
    machine was loaded). Every trial writes only its own output slot and depends only on its
    inputs, so results do not depend on ``workers`` or on which thread ran which block.
    """
    if workers <= 1 or n_tasks <= 1:
        run_block(0, n_tasks, make_state())
        return
    size = max(1, n_tasks // (8 * workers))
    lock = threading.Lock()
    todo = iter(range(0, n_tasks, size))
    errors: list[BaseException] = []

    def run() -> None:
        try:
            state = make_state()
            while not errors:
                with lock:
                    start = next(todo, None)
                if start is None:
                    return
                run_block(start, min(start + size, n_tasks), state)
        except BaseException as exc:  # re-raised in the calling thread
            errors.append(exc)

    threads = [threading.Thread(target=run, daemon=True) for _ in range(min(workers, n_tasks))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


def trial_noise(seed: int, trials: int, n: int, start: int = 0) -> np.ndarray:
    """Standard normal noise, shape (trials, n); row j is trial ``start + j`` of ``seed``."""
    out = np.empty((trials, n))
    for j in range(trials):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(start + j,)))
        out[j] = rng.standard_normal(n)
    return out


def _check_common(trials: int, seed: int) -> None:
    if int(trials) < 1:
        raise HHTInputError(f"trials must be >= 1, got {trials}")
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise HHTInputError(f"seed must be a non-negative integer, got {seed!r}")


def eemd(
    x: np.ndarray,
    *,
    trials: int = 100,
    noise_std: float = 0.2,
    max_imfs: int | None = None,
    seed: int = 0,
    workers: int | None = None,
    sifting: Sifting | None = None,
    **sifting_kwargs,
) -> np.ndarray:
    """Ensemble EMD (Wu & Huang 2009; thesis 3.6.1, Eq 3-162).

    Each trial i decomposes x + noise_std * std(x) * w_i with its own white Gaussian noise w_i;
    IMF j of the result is the mean over trials of their IMF j (a trial with fewer IMFs
    contributes zero there).

    Parameters
    ----------
    x : (n,) array_like
        Signal (any unit), finite, n >= 4.
    trials : int
        Ensemble size I.
    noise_std : float
        Added noise standard deviation as a fraction of std(x) (Wu & Huang suggest 0.2).
    max_imfs : int, optional
        IMFs per trial (default floor(log2 n)).
    seed : int
        Root of the per-trial noise seeds (see module notes).
    workers : int, optional
        Threads for the trial loop; the result does not depend on it.
    sifting : Sifting, optional
        Stopping rule of each trial's EMD (or its fields as keywords).

    Returns
    -------
    (n_imfs + 1, n) ndarray
        Ensemble IMFs and, last, the residue x - sum(IMFs), so the rows sum to x exactly
        (up to rounding) even though the mean added noise is not exactly zero.
    """
    s = make_sifting(sifting, sifting_kwargs)
    xa = as_signal(x)
    _check_common(trials, seed)
    if not noise_std > 0:
        raise HHTInputError(f"noise_std must be > 0, got {noise_std}")
    n = xa.shape[0]
    k_max = default_max_imfs(n) if max_imfs is None else int(max_imfs)
    if k_max < 1:
        raise HHTInputError(f"max_imfs must be >= 1, got {max_imfs}")
    scale = float(noise_std) * float(np.std(xa))
    if scale == 0.0:
        scale = float(noise_std)
    acc = np.zeros((k_max, n))
    n_used = 0
    params = s.params()
    w = _n_workers(workers)

    def state():
        return np.empty(n), _workspace(n, s.nbsym)

    for start in range(0, trials, _BATCH):
        m = min(_BATCH, trials - start)
        noise = trial_noise(seed, m, n, start)
        out = np.empty((m, k_max + 1, n))
        nimfs = np.zeros(m, np.int64)
        sifts = np.zeros((m, k_max), np.int64)

        def block(a, b, st, noise=noise, out=out, nimfs=nimfs, sifts=sifts):
            xt, ws = st
            core.eemd_block(xa, noise[a:b], scale, k_max, s.code, params, s.max_sifts, out[a:b],
                            nimfs[a:b], sifts[a:b], xt, *ws)  # fmt: skip

        _run_blocks(m, w, state, block)
        for j in range(m):  # fixed (trial) order: bit-identical for any thread count
            k = int(nimfs[j])
            acc[:k] += out[j, :k]
            n_used = max(n_used, k)
    imfs = acc[: max(n_used, 1)] / trials
    res = xa - imfs.sum(axis=0)
    return np.vstack([imfs, res[None, :]])


# ---- CEEMDAN -------------------------------------------------------------------------------

_NOISE_CACHE: OrderedDict = OrderedDict()
_NOISE_CACHE_LOCK = threading.Lock()
_NOISE_CACHE_SIZE = 2


# Bumped whenever the sifting kernels change what the noise modes are (stale disk caches).
_NOISE_CACHE_VERSION = 4


def _noise_cache_file(cache_dir: Path, key: tuple) -> Path:
    seed, trials, n, max_imfs, sifting = key
    tag = repr((_NOISE_CACHE_VERSION, sifting.code, tuple(sifting.params()), sifting.max_sifts))
    h = hashlib.sha256(tag.encode()).hexdigest()[:12]
    return cache_dir / f"ceemdan_noise_n{n}_t{trials}_s{seed}_m{max_imfs}_{h}.npz"


def _load_noise(path: Path, trials: int, n: int, max_imfs: int):
    try:
        with np.load(path) as z:
            modes = z["modes"]
            nmodes = z["nmodes"]
    except (OSError, ValueError, KeyError):
        return None
    if modes.shape != (trials, max_imfs, n) or nmodes.shape != (trials,):
        return None
    return np.ascontiguousarray(modes, dtype=np.float64), nmodes.astype(np.int64)


def _save_noise(path: Path, modes: np.ndarray, nmodes: np.ndarray) -> None:
    """Write atomically (temporary file + rename) so readers never see a partial file."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, modes=modes, nmodes=nmodes)
        os.replace(tmp, path)
    except OSError:
        pass  # a cache that cannot be written only costs the recomputation next time


def noise_modes(
    seed: int,
    trials: int,
    n: int,
    max_imfs: int,
    sifting: Sifting,
    workers: int | None = None,
    noise_cache_dir: str | os.PathLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """EMD modes of the trial noises, each mode scaled to unit standard deviation.

    Returns (modes, n_modes): modes has shape (trials, max_imfs, n), row [i, k] = E_{k+1}(w_i) /
    std(E_{k+1}(w_i)) as in Colominas' reference code; n_modes[i] is how many modes w_i has.
    Cached in memory for the last two (seed, trials, n, max_imfs, sifting), and on disk in
    ``noise_cache_dir`` (default: ``$SILOQUAKE_NOISE_CACHE_DIR``; no disk cache if unset).
    """
    key = (int(seed), int(trials), int(n), int(max_imfs), sifting)
    with _NOISE_CACHE_LOCK:
        hit = _NOISE_CACHE.get(key)
        if hit is not None:
            _NOISE_CACHE.move_to_end(key)
            return hit
    cache_dir = noise_cache_dir or os.environ.get("SILOQUAKE_NOISE_CACHE_DIR") or None
    path = _noise_cache_file(Path(cache_dir), key) if cache_dir else None
    loaded = _load_noise(path, trials, n, max_imfs) if path is not None and path.exists() else None
    if loaded is not None:
        modes, nmodes = loaded
    else:
        modes, nmodes = _compute_noise_modes(seed, trials, n, max_imfs, sifting, workers)
        if path is not None:
            _save_noise(path, modes, nmodes)
    modes.setflags(write=False)
    nmodes.setflags(write=False)
    with _NOISE_CACHE_LOCK:
        _NOISE_CACHE[key] = (modes, nmodes)
        while len(_NOISE_CACHE) > _NOISE_CACHE_SIZE:
            _NOISE_CACHE.popitem(last=False)
    return modes, nmodes


def _compute_noise_modes(seed, trials, n, max_imfs, sifting, workers, start=0):
    """Unit-std modes of trials start..start + trials - 1, shape (trials, max_imfs, n)."""
    modes = np.zeros((trials, max_imfs, n))
    nmodes = np.zeros(trials, np.int64)
    params = sifting.params()
    noise = trial_noise(seed, trials, n, start)  # drawn up front: the threads only run numba code

    def state():
        return (
            np.empty((max_imfs + 1, n)),
            np.zeros(max_imfs, np.int64),
            _workspace(n, sifting.nbsym),
        )

    def block(a, b, st):
        scratch, sifts, ws = st
        core.noise_modes_block(noise[a:b], max_imfs, sifting.code, params, sifting.max_sifts,
                               modes[a:b], nmodes[a:b], scratch, sifts, *ws)  # fmt: skip

    _run_blocks(trials, _n_workers(workers), state, block)
    return modes, nmodes


# ---- shared noise realisations for whole records ----------------------------------------

#: Shortest shared noise length, samples (finer classes would save nothing worth a file).
_BANK_MIN_LENGTH = 4096

_BANKS: OrderedDict = OrderedDict()
_BANK_LOCKS: dict = {}
_BANKS_SIZE = 2


def noise_length(n: int) -> int:
    """Length of the shared CEEMDAN noise realisations for an n-sample record: the next power
    of two >= n (at least 4096). A choice: every record of 2^(j-1) < n <= 2^j samples uses the
    same noise, so a whole archive needs one noise decomposition per octave of record length
    (the thesis archive: three), and a record's result depends only on its own samples, the
    seed and the trial count, never on which other records were analysed."""
    return max(_BANK_MIN_LENGTH, 1 << max(0, int(n) - 1).bit_length())


def _bank_files(cache_dir: Path, key: tuple) -> tuple[Path, Path]:
    seed, trials, length, max_imfs, sifting = key
    tag = repr((_NOISE_CACHE_VERSION, sifting.code, tuple(sifting.params()), sifting.max_sifts))
    h = hashlib.sha256(tag.encode()).hexdigest()[:12]
    stem = f"ceemdan_bank_L{length}_t{trials}_s{seed}_m{max_imfs}_{h}"
    return cache_dir / f"{stem}.npy", cache_dir / f"{stem}.nmodes.npy"


def _load_bank(paths: tuple[Path, Path], key: tuple):
    _seed, trials, length, max_imfs, _s = key
    try:
        nmodes = np.load(paths[1])
        bank = np.load(paths[0], mmap_mode="r")
    except (OSError, ValueError):
        return None
    if bank.shape != (max_imfs, trials, length) or bank.dtype != np.float32:
        return None
    if nmodes.shape != (trials,):
        return None
    return bank, nmodes.astype(np.int64)


def _compute_bank(key: tuple, workers: int | None, paths: tuple[Path, Path] | None):
    """Noise modes of the bank, trials in blocks of a few (the float64 modes of one block are
    the only full-precision copy), written as float32 into an array on disk (``paths``: a
    temporary name, renamed when complete) or in memory."""
    seed, trials, length, max_imfs, sifting = key
    shape = (max_imfs, trials, length)
    tmp = None
    if paths is not None:
        try:
            paths[0].parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=paths[0].parent, suffix=".npy.tmp")
            os.close(fd)
            os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide a shared cache from other users
            bank = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=shape)
        except OSError:
            tmp = None
    if tmp is None:
        bank = np.zeros(shape, np.float32)
    nmodes = np.zeros(trials, np.int64)
    w = _n_workers(workers)
    step = 2 * w
    for start in range(0, trials, step):
        m = min(step, trials - start)
        modes, nm = _compute_noise_modes(seed, m, length, max_imfs, sifting, w, start)
        bank[:, start : start + m, :] = modes.transpose(1, 0, 2)
        nmodes[start : start + m] = nm
    if tmp is not None:
        bank.flush()
        del bank
        try:
            np.save(paths[1], nmodes)  # written first: the bank's rename commits the pair
            os.replace(tmp, paths[0])
        except OSError:  # cannot commit: keep the computed bank in memory for this process
            bank = np.array(np.load(tmp, mmap_mode="r"))
            os.remove(tmp)
            return bank, nmodes
        return _load_bank(paths, key) or (np.load(paths[0], mmap_mode="r"), nmodes)
    return bank, nmodes


def noise_bank(
    seed: int,
    trials: int,
    length: int,
    max_imfs: int,
    sifting: Sifting,
    workers: int | None = None,
    noise_cache_dir: str | os.PathLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit-std EMD modes of ``trials`` noise realisations of ``length`` samples, as float32
    of shape (max_imfs, trials, length) (stage-major: a CEEMDAN stage reads one contiguous
    (trials, length) block), and the number of modes of each realisation (trials,).

    Realisation i is trial i of ``seed`` (:func:`trial_noise`). With ``noise_cache_dir`` (or
    ``$SILOQUAKE_NOISE_CACHE_DIR``) the bank is a ``.npy`` file there, memory-mapped read-only
    (written under a temporary name and renamed when complete; processes on one machine share
    it through the page cache), else an array in memory; the last two banks stay open. Memory
    or disk: max_imfs * trials * length * 4 bytes (1.9 GB for 100 trials of 2^18 samples with
    18 modes). Concurrent callers in one process wait for one computation.
    """
    key = (int(seed), int(trials), int(length), int(max_imfs), sifting)
    with _NOISE_CACHE_LOCK:
        lock = _BANK_LOCKS.setdefault(key, threading.Lock())
    with lock:
        with _NOISE_CACHE_LOCK:
            hit = _BANKS.get(key)
            if hit is not None:
                _BANKS.move_to_end(key)
                return hit
        cache_dir = noise_cache_dir or os.environ.get("SILOQUAKE_NOISE_CACHE_DIR") or None
        paths = _bank_files(Path(cache_dir), key) if cache_dir else None
        got = _load_bank(paths, key) if paths is not None and paths[0].exists() else None
        if got is None:
            got = _compute_bank(key, workers, paths)
        bank, nmodes = got
        bank = np.asarray(bank)  # a plain ndarray view of the memory map, for numba
        bank.setflags(write=False)
        nmodes.setflags(write=False)
        with _NOISE_CACHE_LOCK:
            _BANKS[key] = (bank, nmodes)
            while len(_BANKS) > _BANKS_SIZE:
                _BANKS.popitem(last=False)
        return bank, nmodes


def _has_imf(r: np.ndarray) -> bool:
    """True when r has at least three extrema (so one more IMF can be sifted out of it)."""
    imax = np.empty(r.shape[0] // 2 + 2, np.int64)
    imin = np.empty(r.shape[0] // 2 + 2, np.int64)
    nmax, nmin, _ = core.find_extrema(r, imax, imin)
    return nmax + nmin >= 3 and nmax > 0 and nmin > 0


# Trials whose stage outputs are held at once: about 64 MB of float64 (the trial means are
# summed chunk by chunk in trial order, so the result does not depend on the chunk size).
_STAGE_BYTES = 1 << 26


def ceemdan_modes(
    x: np.ndarray,
    *,
    trials: int = 100,
    epsilon: float = 0.2,
    max_imfs: int | None = None,
    seed: int = 0,
    workers: int | None = None,
    sifting: Sifting | None = None,
    noise_cache_dir: str | os.PathLike | None = None,
    noise_length: int | None = None,
    **sifting_kwargs,
) -> Iterator[np.ndarray]:
    """:func:`ceemdan` one mode at a time: yields d_1, d_2, ... and finally the residue, each
    (n,) in the unit of x, so that a caller can reduce or store each mode and never hold the
    (n_modes + 1, n) array. Arguments are validated before the first mode is computed."""
    s = make_sifting(sifting, sifting_kwargs)
    xa = as_signal(x)
    _check_common(trials, seed)
    if not epsilon > 0:
        raise HHTInputError(f"epsilon must be > 0, got {epsilon}")
    n = xa.shape[0]
    k_max = default_max_imfs(n) if max_imfs is None else int(max_imfs)
    if k_max < 1:
        raise HHTInputError(f"max_imfs must be >= 1, got {max_imfs}")
    if noise_length is not None and int(noise_length) < n:
        raise HHTInputError(f"noise_length ({noise_length}) must be >= the signal length {n}")
    return _ceemdan_stages(xa, trials, epsilon, k_max, max_imfs, seed, workers, s,
                           noise_cache_dir, noise_length)  # fmt: skip


def _ceemdan_stages(xa, trials, epsilon, k_max, max_imfs, seed, workers, s, cache_dir, length):
    n = xa.shape[0]
    sd_x = float(np.std(xa))
    if sd_x == 0.0:
        yield np.zeros(n)
        yield xa.copy()
        return
    xs = xa / sd_x
    if length is None:
        modes, nmodes = noise_modes(seed, trials, n, k_max, s, workers, cache_dir)
        bank = None
    else:
        k_bank = default_max_imfs(int(length)) if max_imfs is None else k_max
        bank, nmodes = noise_bank(seed, trials, int(length), k_bank, s, workers, cache_dir)
        k_max = min(k_max, k_bank)
    params = s.params()
    chunk = max(1, min(trials, _STAGE_BYTES // (8 * n)))
    out = np.empty((chunk, n))
    w = _n_workers(workers)
    r = xs
    any_mode = False

    def state():
        return np.empty(n), _workspace(n, s.nbsym)

    for k in range(k_max):
        if not _has_imf(r):
            break
        beta = epsilon if k == 0 else epsilon * float(np.std(r))
        rows = use = betas = None
        if bank is not None:
            rows = bank[k]
            inv = np.empty(trials)
            core.row_inv_std(rows, n, inv)
            use = (k < nmodes) & (inv > 0)
            betas = beta * inv
        r_next = np.zeros(n)
        for c0 in range(0, trials, chunk):
            m = min(chunk, trials - c0)

            def block(a, b, st, k=k, beta=beta, r=r, c0=c0, rows=rows, use=use, betas=betas):
                work, ws = st
                if bank is None:
                    core.local_mean_block(r, modes[c0 + a : c0 + b], nmodes[c0 + a : c0 + b], k,
                                          beta, s.code, params, s.max_sifts, out[a:b], work,
                                          *ws)  # fmt: skip
                else:
                    core.local_mean_rows(r, rows[c0 + a : c0 + b], use[c0 + a : c0 + b],
                                         betas[c0 + a : c0 + b], s.code, params, s.max_sifts,
                                         out[a:b], work, *ws)  # fmt: skip

            _run_blocks(m, w, state, block)
            for j in range(m):  # trial order: bit-identical for any thread count
                r_next += out[j]
        r_next /= trials
        any_mode = True
        yield (r - r_next) * sd_x
        r = r_next
    if not any_mode:
        yield np.zeros(n)
    yield r * sd_x


def ceemdan(
    x: np.ndarray,
    *,
    trials: int = 100,
    epsilon: float = 0.2,
    max_imfs: int | None = None,
    seed: int = 0,
    workers: int | None = None,
    sifting: Sifting | None = None,
    noise_cache_dir: str | os.PathLike | None = None,
    noise_length: int | None = None,
    **sifting_kwargs,
) -> np.ndarray:
    """Improved CEEMDAN (Colominas, Schlotthauer & Torres 2014; thesis Eq 3-170 to 3-176).

    With x scaled to unit standard deviation, M(.) the local mean (signal minus its first EMD
    mode) and E_k(w_i) the k-th EMD mode of noise realisation w_i scaled to unit std:
    r_1 = <M(x + epsilon E_1(w_i))>, d_1 = x - r_1, and for k >= 1
    r_{k+1} = <M(r_k + epsilon std(r_k) E_{k+1}(w_i))>, d_{k+1} = r_k - r_{k+1},
    until r_k has fewer than three extrema or ``max_imfs`` modes are taken (<.> is the mean
    over the ``trials`` realisations; a realisation without mode k+1 contributes M(r_k)).

    Parameters are as for :func:`eemd`. ``trials`` (I = 100) and ``epsilon`` (the noise level
    epsilon_0 = 0.2) default to the values of Colominas et al. 2014 and of their reference
    code (``Nstd = 0.2``; docs/analyze.md). The noise modes are computed once and cached in
    memory, and on disk in ``noise_cache_dir`` if given (or ``$SILOQUAKE_NOISE_CACHE_DIR``;
    module notes). ``noise_length`` (>= n, e.g. :func:`noise_length`): E_k(w_i) are the first
    n samples of the modes of noise realisations of that length (:func:`noise_bank`), each
    scaled to unit std over those n samples, so records of different lengths share one noise
    decomposition; None: realisations of exactly n samples.

    Returns
    -------
    (n_modes + 1, n) ndarray
        Modes d_1..d_K in the unit of x and the residue r_K last; rows sum to x (telescoping).
        :func:`ceemdan_modes` yields them one at a time.
    """
    return np.vstack(
        list(
            ceemdan_modes(
                x,
                trials=trials,
                epsilon=epsilon,
                max_imfs=max_imfs,
                seed=seed,
                workers=workers,
                sifting=sifting,
                noise_cache_dir=noise_cache_dir,
                noise_length=noise_length,
                **sifting_kwargs,
            )
        )
    )
