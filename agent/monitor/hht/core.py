"""Numba kernels of the empirical mode decomposition (thesis 3.6.1).

Everything here works on contiguous 1-D ``float64`` arrays indexed by sample number (the time
unit inside the kernels is one sample; callers convert to seconds). The public, documented
functions live in :mod:`agent.monitor.hht.emd`, :mod:`agent.monitor.hht.ensemble` and
:mod:`agent.monitor.hht.hilbert`; this module only holds the hot loops, in the way stumpy keeps its
kernels in ``core.py``.

Kernels and what they implement
-------------------------------
* :func:`extrema_scan` / :func:`find_extrema` - strict local maxima and minima (flat plateaus
  count once, at their middle), zero crossings and sign violations (maxima <= 0, minima >= 0),
  in a vectorised flag pass plus a word-wise compaction.
* :func:`mirror_knots` - boundary handling by mirrored extrema, the ``boundary_conditions`` rule
  of Rilling, Flandrin & Goncalves (2003) ``emd.m`` (``nbsym`` extrema mirrored about the first
  or last extremum, or about the end sample when the signal passes beyond that extremum there).
* :func:`nak_spline_eval` / :func:`nak_envelopes` - the envelopes: not-a-knot cubic splines
  (scipy ``CubicSpline``'s default and PyEMD's) through knots on whole samples, evaluated on
  the sample grid; tridiagonal elimination in division-free linear form (one multiply-add per
  row on the chain, the divisions in vectorised passes), the two envelopes in interleaved
  chains.
* :func:`natural_spline` / :func:`spline_eval` - natural cubic spline through arbitrary knots
  (the amplitude envelope of the normalised Hilbert transform).
* :func:`sift_imf` - the sifting of one IMF (Huang et al. 1998) with the stopping rules:
  ``STOP_CAUCHY`` (Cauchy-type SD = sum((h_old - h)^2) / sum(h_old^2) <= threshold, with the
  extrema / zero-crossing condition on the new candidate and the strict IMF shape - maxima > 0,
  minima < 0 - on the previous one: PyEMD's default rule), ``STOP_SNUMBER`` (Huang et al. 2003
  S-number), ``STOP_RILLING`` (Rilling et al. 2003 three thresholds theta1, theta2, alpha) and
  ``STOP_FIXED`` (a fixed number of sifts, Wu & Huang 2009). All but the fixed rule demand that
  extrema and zero crossings differ by at most one; every rule is bounded by ``max_sifts``,
  past which sifting goes on (at most ``params[P_EXTRA_SIFTS]`` more) only until the candidate
  meets that IMF condition, so a candidate that ran out of budget is still an IMF.
  One sift is one vectorised pass (subtract the mean envelope and flag the new extrema).
* :func:`emd_into` - the whole decomposition x = sum of IMFs + residue (thesis Eq 3-161).
* :func:`local_mean_ws`, :func:`unit_std_rows`, :func:`add_scaled` - the per-trial work of the
  ensembles; :mod:`agent.monitor.hht.ensemble` hands trials to threads, each trial writing its own
  output slot, so results do not depend on the number of threads.

Every kernel is ``nogil``, so threads (one per channel) run in parallel.

The stop parameters travel as one ``float64`` array ``params`` (see ``P_*`` indices) so that each
kernel is compiled for a single signature.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from agent.monitor.hht.simd import horner4, horner8, put8_offset

# fastmath subset for the vectorisable loops: reassociation (vectorised sums) and fused
# multiply-add, no assumptions about NaN or infinity
FM = {"nsz", "contract", "reassoc"}

STOP_CAUCHY = 0
STOP_SNUMBER = 1
STOP_RILLING = 2
STOP_FIXED = 3

# Indices into the params array.
P_SD = 0  # Cauchy SD threshold
P_S = 1  # S-number
P_THETA1 = 2  # Rilling theta1
P_THETA2 = 3  # Rilling theta2
P_ALPHA = 4  # Rilling alpha (fraction of the duration allowed above theta1)
P_FIXED = 5  # fixed number of sifts
P_NBSYM = 6  # number of mirrored extrema at each end
P_RANGE_TOL = 7  # stop EMD when the residue range falls below this fraction of the input range
P_SPLINE = 8  # envelope end condition: SPLINE_NOT_A_KNOT or SPLINE_NATURAL
P_EXTRA_SIFTS = 9  # sifts allowed past max_sifts to reach |extrema - zero crossings| <= 1
N_PARAMS = 10

SPLINE_NOT_A_KNOT = 0
SPLINE_NATURAL = 1


@njit(cache=True, nogil=True)
def _find_extrema_general(x, imax, imin):
    """Slow path of :func:`find_extrema` for signals with exact zeros or flat runs."""
    n = x.shape[0]
    nmax = 0
    nmin = 0
    nzc = 0
    sign_prev = 0.0
    for i in range(n):
        v = x[i]
        if v > 0.0:
            if sign_prev < 0.0:
                nzc += 1
            sign_prev = 1.0
        elif v < 0.0:
            if sign_prev > 0.0:
                nzc += 1
            sign_prev = -1.0
    i = 1
    while i < n - 1:
        a = x[i - 1]
        b = x[i]
        if b == a:
            i += 1
            continue
        j = i
        while j < n - 1 and x[j + 1] == b:
            j += 1
        if j >= n - 1:
            break
        c = x[j + 1]
        if b > a and b > c:
            imax[nmax] = (i + j) // 2
            nmax += 1
        elif b < a and b < c:
            imin[nmin] = (i + j) // 2
            nmin += 1
        i = j + 1
    return nmax, nmin, nzc


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _extrema_flags(x, flags):
    """First pass of :func:`extrema_scan` (vectorised): flags[i] = 1 for a strict maximum,
    2 for a strict minimum, 0 otherwise; returns (zero crossings, maxima <= 0 plus minima >= 0,
    whether the signal has exact zeros or equal neighbours)."""
    n = x.shape[0]
    nzc = 0
    nbad = 0
    special = False
    for i in range(1, n - 1):
        xp = x[i - 1]
        xi = x[i]
        xn = x[i + 1]
        mx = (xi > xp) & (xi > xn)
        mn = (xi < xp) & (xi < xn)
        flags[i] = np.uint8(mx) | (np.uint8(mn) << np.uint8(1))
        nbad += (mx & (xi <= 0.0)) | (mn & (xi >= 0.0))
        nzc += (xp < 0.0) != (xi < 0.0)
        special |= (xn == xi) | (xi == 0.0)
    nzc += (x[n - 2] < 0.0) != (x[n - 1] < 0.0)
    special |= (x[0] == 0.0) | (x[n - 1] == 0.0) | (x[0] == x[1])
    return nzc, nbad, special


# For each byte mask m (bit b set: sample b of an 8-sample word is flagged), the positions of
# its set bits (padded) and their number: the compaction needs no data-dependent branch.
_POS = np.zeros(256 * 8, np.int64)  # row m at [8 m, 8 m + 8)
_CNT = np.zeros(256, np.int64)
for _m in range(256):
    _bits = [_b for _b in range(8) if (_m >> _b) & 1]
    _CNT[_m] = len(_bits)
    _POS[8 * _m : 8 * _m + len(_bits)] = _bits
del _m, _bits


@njit(cache=True, nogil=True)
def _extrema_compact(flags, n, imax, imin):
    """Second pass of :func:`extrema_scan`: indices of the flagged samples. Flags are taken 8
    at a time (one word); the maxima and minima of a word are gathered into bit masks and
    written through a position table, so that runs without extrema (slow modes) cost one
    test per 8 samples and dense extrema cause no branch mispredictions. ``imax`` and
    ``imin`` need 8 entries of room beyond the last extremum."""
    flags[0] = 0
    for i in range(n - 1, flags.shape[0]):
        flags[i] = 0
    words = flags.view(np.uint64)
    lo = np.uint64(0x0101010101010101)
    gather = np.uint64(0x0102040810204080)  # moves byte b's low bit to bit 56 + b
    s56 = np.uint64(56)
    one = np.uint64(1)
    nmax = 0
    nmin = 0
    for q in range((n + 7) // 8):
        w = words[q]
        if w != 0:
            base = 8 * q
            a = np.int64(((w & lo) * gather) >> s56)
            b = np.int64((((w >> one) & lo) * gather) >> s56)
            put8_offset(imax, nmax, _POS, 8 * a, base)
            nmax += _CNT[a]
            put8_offset(imin, nmin, _POS, 8 * b, base)
            nmin += _CNT[b]
    return nmax, nmin


@njit(cache=True, nogil=True)
def _count_bad(x, imax, nmax, imin, nmin):
    """Maxima that are <= 0 plus minima that are >= 0 (violations of the strict IMF shape)."""
    nbad = 0
    for j in range(nmax):
        nbad += x[imax[j]] <= 0.0
    for j in range(nmin):
        nbad += x[imin[j]] >= 0.0
    return nbad


@njit(cache=True, nogil=True)
def flags_len(n):
    """Length of the uint8 scratch of :func:`extrema_scan` for n samples (whole words)."""
    return 8 * ((n + 15) // 8)


@njit(cache=True, nogil=True)
def extrema_scan(x, imax, imin, flags):
    """Local extrema, zero crossings and sign violations of ``x`` in two vectorised passes.

    Writes maxima indices into ``imax`` and minima indices into ``imin`` (both of at least
    n // 2 + 2 entries); ``flags`` is uint8 scratch of ``flags_len(n)`` entries. Returns
    ``(n_max, n_min, n_zero_crossings, n_bad)`` where n_bad counts maxima <= 0 and minima >= 0.
    Flat plateaus count as one extremum at their middle and exact zeros are skipped when
    counting zero crossings (slow path, only taken when the signal has such samples).
    """
    n = x.shape[0]
    nzc, nbad, special = _extrema_flags(x, flags)
    if special:
        nmax, nmin, nzc = _find_extrema_general(x, imax, imin)
        return nmax, nmin, nzc, _count_bad(x, imax, nmax, imin, nmin)
    nmax, nmin = _extrema_compact(flags, n, imax, imin)
    return nmax, nmin, nzc, nbad


@njit(cache=True, nogil=True)
def find_extrema(x, imax, imin):
    """Local extrema and zero crossings of ``x``: ``(n_max, n_min, n_zero_crossings)``.

    Maxima indices go to ``imax``, minima to ``imin`` (each preallocated with at least
    n // 2 + 2 entries). See :func:`extrema_scan` (which this calls with its own scratch).
    """
    flags = np.empty(flags_len(x.shape[0]), np.uint8)
    nmax, nmin, nzc, _ = extrema_scan(x, imax, imin, flags)
    return nmax, nmin, nzc


@njit(cache=True, nogil=True)
def _left_lists(x, imax, nmax, imin, nmin, nbsym, lmax, lmin):
    """Rilling's left boundary rule; returns (n_lmax, n_lmin, lsym). Lists are in reversed order
    (largest index first) so that mirrored positions 2*lsym - idx come out increasing."""
    nl_max = 0
    nl_min = 0
    if imax[0] < imin[0]:
        if x[0] > x[imin[0]]:
            for j in range(min(nmax, nbsym + 1) - 1, 0, -1):
                lmax[nl_max] = imax[j]
                nl_max += 1
            for j in range(min(nmin, nbsym) - 1, -1, -1):
                lmin[nl_min] = imin[j]
                nl_min += 1
            lsym = imax[0]
        else:
            for j in range(min(nmax, nbsym) - 1, -1, -1):
                lmax[nl_max] = imax[j]
                nl_max += 1
            for j in range(min(nmin, nbsym - 1) - 1, -1, -1):
                lmin[nl_min] = imin[j]
                nl_min += 1
            lmin[nl_min] = 0
            nl_min += 1
            lsym = 0
    else:
        if x[0] < x[imax[0]]:
            for j in range(min(nmax, nbsym) - 1, -1, -1):
                lmax[nl_max] = imax[j]
                nl_max += 1
            for j in range(min(nmin, nbsym + 1) - 1, 0, -1):
                lmin[nl_min] = imin[j]
                nl_min += 1
            lsym = imin[0]
        else:
            for j in range(min(nmax, nbsym - 1) - 1, -1, -1):
                lmax[nl_max] = imax[j]
                nl_max += 1
            lmax[nl_max] = 0
            nl_max += 1
            for j in range(min(nmin, nbsym) - 1, -1, -1):
                lmin[nl_min] = imin[j]
                nl_min += 1
            lsym = 0
    # the mirrored points must reach the first sample, else mirror about the first sample
    short = nl_max == 0 or nl_min == 0
    if not short:
        short = (2 * lsym - lmax[0]) > 0 or (2 * lsym - lmin[0]) > 0
    if short and lsym != 0:
        if lsym == imax[0]:
            nl_max = 0
            for j in range(min(nmax, nbsym) - 1, -1, -1):
                lmax[nl_max] = imax[j]
                nl_max += 1
        else:
            nl_min = 0
            for j in range(min(nmin, nbsym) - 1, -1, -1):
                lmin[nl_min] = imin[j]
                nl_min += 1
        lsym = 0
    return nl_max, nl_min, lsym


@njit(cache=True, nogil=True)
def _right_lists(x, imax, nmax, imin, nmin, nbsym, rmax, rmin):
    """Rilling's right boundary rule; returns (n_rmax, n_rmin, rsym), lists in reversed order."""
    n = x.shape[0]
    last = n - 1
    nr_max = 0
    nr_min = 0
    if imax[nmax - 1] < imin[nmin - 1]:
        if x[last] < x[imax[nmax - 1]]:
            for j in range(nmax - 1, max(nmax - nbsym, 0) - 1, -1):
                rmax[nr_max] = imax[j]
                nr_max += 1
            for j in range(nmin - 2, max(nmin - nbsym - 1, 0) - 1, -1):
                rmin[nr_min] = imin[j]
                nr_min += 1
            rsym = imin[nmin - 1]
        else:
            rmax[nr_max] = last
            nr_max += 1
            for j in range(nmax - 1, max(nmax - nbsym + 1, 0) - 1, -1):
                rmax[nr_max] = imax[j]
                nr_max += 1
            for j in range(nmin - 1, max(nmin - nbsym, 0) - 1, -1):
                rmin[nr_min] = imin[j]
                nr_min += 1
            rsym = last
    else:
        if x[last] > x[imin[nmin - 1]]:
            for j in range(nmax - 2, max(nmax - nbsym - 1, 0) - 1, -1):
                rmax[nr_max] = imax[j]
                nr_max += 1
            for j in range(nmin - 1, max(nmin - nbsym, 0) - 1, -1):
                rmin[nr_min] = imin[j]
                nr_min += 1
            rsym = imax[nmax - 1]
        else:
            for j in range(nmax - 1, max(nmax - nbsym, 0) - 1, -1):
                rmax[nr_max] = imax[j]
                nr_max += 1
            rmin[nr_min] = last
            nr_min += 1
            for j in range(nmin - 1, max(nmin - nbsym + 1, 0) - 1, -1):
                rmin[nr_min] = imin[j]
                nr_min += 1
            rsym = last
    short = nr_max == 0 or nr_min == 0
    if not short:
        short = (2 * rsym - rmax[nr_max - 1]) < last or (2 * rsym - rmin[nr_min - 1]) < last
    if short and rsym != last:
        if rsym == imax[nmax - 1]:
            nr_max = 0
            for j in range(nmax - 1, max(nmax - nbsym, 0) - 1, -1):
                rmax[nr_max] = imax[j]
                nr_max += 1
        else:
            nr_min = 0
            for j in range(nmin - 1, max(nmin - nbsym, 0) - 1, -1):
                rmin[nr_min] = imin[j]
                nr_min += 1
        rsym = last
    return nr_max, nr_min, rsym


@njit(cache=True, nogil=True)
def _assemble(x, left, nl, lsym, idx, ni, right, nr, rsym, kt, ky):
    """Knot positions/values: mirrored left, interior extrema, mirrored right (increasing)."""
    k = 0
    for j in range(nl):
        t = 2.0 * lsym - left[j]
        if k > 0 and t <= kt[k - 1]:
            continue
        kt[k] = t
        ky[k] = x[left[j]]
        k += 1
    j0 = 0
    while j0 < ni and k > 0 and float(idx[j0]) <= kt[k - 1]:
        j0 += 1
    # the interior extrema are strictly increasing: a plain (vectorisable) copy
    base = np.uint64(k)
    src = idx[j0:ni]
    for q in range(ni - j0):
        i = src[q]
        kt[base + np.uint64(q)] = float(i)
        ky[base + np.uint64(q)] = x[np.uint64(i)]
    k += ni - j0
    for j in range(nr):
        t = 2.0 * rsym - right[j]
        if k > 0 and t <= kt[k - 1]:
            continue
        kt[k] = t
        ky[k] = x[right[j]]
        k += 1
    return k


@njit(cache=True, nogil=True)
def mirror_knots(x, imax, nmax, imin, nmin, nbsym, ibuf, tmax, ymax, tmin, ymin):
    """Envelope knots of ``x`` with mirrored extrema at both ends (Rilling et al. 2003).

    ``ibuf`` is an int64 scratch array of at least ``4 * nbsym + 4`` entries. Returns
    ``(k_max, k_min)``, the number of knots written to (tmax, ymax) and (tmin, ymin); knot
    positions are in samples, strictly increasing, and span at least [0, len(x) - 1].
    Requires n_max >= 1, n_min >= 1 and n_max + n_min >= 3.
    """
    m = nbsym + 1
    lmax = ibuf[0:m]
    lmin = ibuf[m : 2 * m]
    rmax = ibuf[2 * m : 3 * m]
    rmin = ibuf[3 * m : 4 * m]
    nlmax, nlmin, lsym = _left_lists(x, imax, nmax, imin, nmin, nbsym, lmax, lmin)
    nrmax, nrmin, rsym = _right_lists(x, imax, nmax, imin, nmin, nbsym, rmax, rmin)
    kmax = _assemble(x, lmax, nlmax, lsym, imax, nmax, rmax, nrmax, rsym, tmax, ymax)
    kmin = _assemble(x, lmin, nlmin, lsym, imin, nmin, rmin, nrmin, rsym, tmin, ymin)
    return kmax, kmin


@njit(cache=True, nogil=True)
def natural_spline(t, y, k, m2, work):
    """Second derivatives ``m2[:k]`` of the natural cubic spline through (t[:k], y[:k]).

    Tridiagonal system h[i-1] M[i-1] + 2 (h[i-1] + h[i]) M[i] + h[i] M[i+1] = 6 (slope[i] -
    slope[i-1]) with M[0] = M[k-1] = 0, solved by the Thomas algorithm (``work`` >= k entries).
    """
    m2[0] = 0.0
    m2[k - 1] = 0.0
    if k < 3:
        return
    h0 = t[1] - t[0]
    s0 = (y[1] - y[0]) / h0
    cprev = 0.0
    dprev = 0.0
    for i in range(1, k - 1):
        h1 = t[i + 1] - t[i]
        s1 = (y[i + 1] - y[i]) / h1
        inv = 1.0 / (2.0 * (h0 + h1) - h0 * cprev)
        cprev = h1 * inv
        dprev = (6.0 * (s1 - s0) - h0 * dprev) * inv
        work[i] = cprev
        m2[i] = dprev
        h0 = h1
        s0 = s1
    for i in range(k - 3, 0, -1):
        m2[i] = m2[i] - work[i] * m2[i + 1]


@njit(cache=True, nogil=True, error_model="numpy")
def spline_eval(t, y, m2, k, out, scale, accumulate):
    """Evaluate the spline (t, y, m2) at samples 0..len(out)-1: out = scale*S (+ out if accumulate).

    Each interval is evaluated in Horner form S = y_j + u (b_j + u (c_j + u d_j)), u = i - t_j;
    points outside [t[0], t[k-1]] use the cubic of the nearest end interval.
    """
    n = out.shape[0]
    i = 0
    for j in range(k - 1):
        if j == k - 2:
            i_end = n
        else:
            i_end = int(np.ceil(t[j + 1]))
            if i_end > n:
                i_end = n
        if i_end <= i:
            continue
        tj = t[j]
        h = t[j + 1] - tj
        ih = 1.0 / h
        yj = y[j]
        mj = m2[j]
        mk = m2[j + 1]
        b = (y[j + 1] - yj) * ih - h * (2.0 * mj + mk) * (1.0 / 6.0)
        c = 0.5 * mj
        d = (mk - mj) * ih * (1.0 / 6.0)
        if accumulate:
            for ii in range(i, i_end):
                u = ii - tj
                out[ii] += scale * (yj + u * (b + u * (c + u * d)))
        else:
            for ii in range(i, i_end):
                u = ii - tj
                out[ii] = scale * (yj + u * (b + u * (c + u * d)))
        i = i_end
        if i >= n:
            break


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_last(t, y, k):
    """Last row (k-2) of the not-a-knot system in M_1..M_{k-2}, with M_{k-1} eliminated by
    M_{k-1} = M_{k-2} + (h_{k-2} / h_{k-3}) (M_{k-2} - M_{k-3}): returns (sub, diag, rhs)."""
    ha = t[k - 2] - t[k - 3]
    hb = t[k - 1] - t[k - 2]
    sa = (y[k - 2] - y[k - 3]) * (1.0 / ha)
    sb = (y[k - 1] - y[k - 2]) * (1.0 / hb)
    iha = 1.0 / ha
    return (ha - hb) * (ha + hb) * iha, (ha + hb) * (2.0 * ha + hb) * iha, 6.0 * (sb - sa)


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_first(t, y):
    """First row of the not-a-knot system, with M_0 eliminated by
    M_0 = M_1 + (h_0 / h_1) (M_1 - M_2): returns (diag, super, rhs)."""
    h0 = t[1] - t[0]
    h1 = t[2] - t[1]
    s0 = (y[1] - y[0]) * (1.0 / h0)
    s1 = (y[2] - y[1]) * (1.0 / h1)
    ih1 = 1.0 / h1
    return (h0 + h1) * (h0 + 2.0 * h1) * ih1, (h1 - h0) * (h1 + h0) * ih1, 6.0 * (s1 - s0)


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_rows(t, y, k, w, e, g):
    """Generic rows j = 2..k-3 of the not-a-knot system in M_1..M_{k-2}, each divided by its
    diagonal 2 (h_{j-1} + h_j), in one vectorised pass: w[j] is the coupling to M_{j+1},
    e[j] the coupling to M_{j-1}, g[j] the right-hand side 6 (slope_j - slope_{j-1}) / diag.
    """
    for i in range(k - 4):
        j = i + 2  # provably >= 0: no negative-index wraparound, so the loop vectorises
        hm = t[j] - t[j - 1]
        hj = t[j + 1] - t[j]
        hh = hm * hj
        inv = 1.0 / (hh * (hm + hj))
        w[j] = 0.5 * hj * hh * inv
        e[j] = 0.5 * hm * hh * inv
        g[j] = 3.0 * ((y[j + 1] - y[j]) * hm - (y[j] - y[j - 1]) * hj) * inv


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy", inline="always")
def _nak_top(t, y, k, w, e, g):
    """Row k-2 (not-a-knot, M_{k-1} eliminated), normalised: stores and returns its
    (q, p, r) = (1, e_{k-2}, g_{k-2})."""
    a, b, r = _nak_last(t, y, k)
    ib = 1.0 / b
    w[k - 2] = 1.0
    e[k - 2] = a * ib
    g[k - 2] = r * ib
    return 1.0, a * ib, r * ib


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy", inline="always")
def _nak_link(j, q, p, r, w, e, g):
    """Row j of the elimination from the bottom in division-free form.

    The Thomas elimination e_j = E_j / d_j, g_j = (R_j - C_j g_{j+1}) / d_j with pivot
    d_j = 1 - C_j e_{j+1} (rows divided by their diagonal) is a chain of divisions. Writing
    d_j = q_j / q_{j+1}, p_j = e_j q_j and r_j = g_j q_j makes it linear:
    q_j = q_{j+1} - C_j p_{j+1}, p_j = E_j q_{j+1}, r_j = R_j q_{j+1} - C_j r_{j+1}, one
    multiply-add on the chain per row; the ratios e_j = p_j / q_j, g_j = r_j / q_j are taken
    afterwards, all at once (:func:`_nak_ratios`). Stores (q_j, p_j, r_j) over (C_j, E_j, R_j).
    """
    u = np.uint64(j)  # rows are >= 2: unsigned, no negative-index wraparound
    c = w[u]
    qj = q - c * p
    pj = e[u] * q
    rj = g[u] * q - c * r
    w[u] = qj
    e[u] = pj
    g[u] = rj
    return qj, pj, rj


# The pivots d_j lie in (3/4, 1] (C_j, e_{j+1} < 1/2), so q shrinks by at most 3/4 per row:
# rescaling the running (q, p, r) every 256 rows keeps it far from underflow (0.75^256 ~ 1e-32).
# Each stored row keeps its own scale; only its ratios are used.
_RENORM = 255


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy", inline="always")
def _renorm(q, p, r):
    s = 1.0 / q
    return 1.0, p * s, r * s


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_chain(j_hi, j_lo, q, p, r, w, e, g):
    """:func:`_nak_link` for rows j_hi down to j_lo, from the state (q, p, r) of row j_hi + 1."""
    for j in range(j_hi, j_lo - 1, -1):
        q, p, r = _nak_link(j, q, p, r, w, e, g)
        if (j & _RENORM) == 0:
            q, p, r = _renorm(q, p, r)


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_ratios(k, w, e, g):
    """e_j = p_j / q_j and g_j = r_j / q_j for j = 2..k-2 (vectorised)."""
    for i in range(k - 3):
        j = i + 2
        iq = 1.0 / w[j]
        e[j] = e[j] * iq
        g[j] = g[j] * iq


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy", inline="always")
def _nak_m1(t, y, ep, gp):
    """M_1 from row 1 (not-a-knot) once rows 2.. are eliminated."""
    b, c, r = _nak_first(t, y)
    return (r - c * gp) / (b - c * ep)


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_sweep(t, y, k, w, e, g):
    """Elimination from the last row up (k >= 4): afterwards M_j = g[j] - e[j] M_{j-1} for
    j = 2..k-2; returns M_1. ``w`` is scratch of k entries."""
    _nak_rows(t, y, k, w, e, g)
    q, p, r = _nak_top(t, y, k, w, e, g)
    _nak_chain(k - 3, 2, q, p, r, w, e, g)
    _nak_ratios(k, w, e, g)
    return _nak_m1(t, y, e[2], g[2])


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_sweep_pair(ta, ya, ka, wa, ea, ga, tb, yb, kb, wb, eb, gb):
    """:func:`_nak_sweep` of two knot sets with their two chains in one loop (independent
    multiply-add chains overlap in the CPU); returns (M_1 of a, M_1 of b). Needs ka, kb >= 4.
    """
    _nak_rows(ta, ya, ka, wa, ea, ga)
    _nak_rows(tb, yb, kb, wb, eb, gb)
    qa, pa, ra = _nak_top(ta, ya, ka, wa, ea, ga)
    qb, pb, rb = _nak_top(tb, yb, kb, wb, eb, gb)
    nq = min(ka, kb) - 4  # generic rows of the shorter set
    for i in range(nq):
        qa, pa, ra = _nak_link(ka - 3 - i, qa, pa, ra, wa, ea, ga)
        qb, pb, rb = _nak_link(kb - 3 - i, qb, pb, rb, wb, eb, gb)
        if (i & _RENORM) == _RENORM:
            qa, pa, ra = _renorm(qa, pa, ra)
            qb, pb, rb = _renorm(qb, pb, rb)
    _nak_chain(ka - 3 - nq, 2, qa, pa, ra, wa, ea, ga)
    _nak_chain(kb - 3 - nq, 2, qb, pb, rb, wb, eb, gb)
    _nak_ratios(ka, wa, ea, ga)
    _nak_ratios(kb, wb, eb, gb)
    return _nak_m1(ta, ya, ea[2], ga[2]), _nak_m1(tb, yb, eb[2], gb[2])


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _small_eval(t, y, k, out, n, scale):
    """Line (k = 2) or the parabola through 3 knots (what not-a-knot gives for k = 3)."""
    for i in range(n):
        u = i - t[0]
        s0 = (y[1] - y[0]) / (t[1] - t[0])
        if k < 3:
            out[i] = scale * (y[0] + s0 * u)
        else:
            s1 = (y[2] - y[1]) / (t[2] - t[1])
            c = (s1 - s0) / (t[2] - t[0])
            out[i] = scale * (y[0] + u * (s0 + c * (i - t[1])))


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_back_pair(ta, ka, ea, ga, m1a, tb, kb, eb, gb, m1b):
    """:func:`_nak_back` of two splines in one loop (two independent multiply-add chains);
    the second derivatives overwrite ``ea`` and ``eb``."""
    ea[1] = m1a
    eb[1] = m1b
    mpa = m1a
    mpb = m1b
    kc = min(ka, kb)
    for j in range(2, kc - 1):
        mpa = ga[j] - ea[j] * mpa
        ea[j] = mpa
        mpb = gb[j] - eb[j] * mpb
        eb[j] = mpb
    for j in range(kc - 1, ka - 1):
        mpa = ga[j] - ea[j] * mpa
        ea[j] = mpa
    for j in range(kc - 1, kb - 1):
        mpb = gb[j] - eb[j] * mpb
        eb[j] = mpb
    _nak_ends(ta, ka, ea)
    _nak_ends(tb, kb, eb)


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_ends(t, k, m2):
    """The end second derivatives eliminated by not-a-knot, from their neighbours."""
    h0 = t[1] - t[0]
    h1 = t[2] - t[1]
    m2[0] = m2[1] + h0 * (1.0 / h1) * (m2[1] - m2[2])
    ha = t[k - 2] - t[k - 3]
    hb = t[k - 1] - t[k - 2]
    m2[k - 1] = m2[k - 2] + hb * (1.0 / ha) * (m2[k - 2] - m2[k - 3])


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _nak_back(t, k, e, g, m1, m2):
    """Back substitution M_j = g[j] - e[j] M_{j-1} (j = 2..k-2, M_1 = m1, the running value
    kept in a register) and the two eliminated end values into ``m2``."""
    m2[1] = m1
    mp = m1
    for j in range(2, k - 1):
        mp = g[j] - e[j] * mp
        m2[j] = mp
    h0 = t[1] - t[0]
    h1 = t[2] - t[1]
    m2[0] = m1 + h0 * (1.0 / h1) * (m1 - m2[2])
    ha = t[k - 2] - t[k - 3]
    hb = t[k - 1] - t[k - 2]
    m2[k - 1] = mp + hb * (1.0 / ha) * (mp - m2[k - 3])


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy", inline="always")
def _piece_out(out, i0, i1, u0, sy, sb, sc, sd, dense):
    """out[i] = sy + u (sb + u (sc + u sd)), u = u0 + (i - i0), for i0 <= i < i1; up to
    i0 + 4 (dense) or i0 + 8 (sparse) samples are written whatever i1 (see :func:`_spline_out`).
    """
    base = np.uint64(i0)
    if dense:
        if u0 == 0.0:  # the interval starts on its knot: u = 0, 1, 2, 3
            horner4(out, i0, sy, sb, sc, sd)
        else:
            for q in range(4):
                u = u0 + q
                out[base + np.uint64(q)] = sy + u * (sb + u * (sc + u * sd))
        q0 = 4
    else:
        horner8(out, i0, u0, sy, sb, sc, sd)
        q0 = 8
    for q in range(q0, i1 - i0):
        u = u0 + q
        out[base + np.uint64(q)] = sy + u * (sb + u * (sc + u * sd))


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy", inline="always")
def _inner_out(t, y, m2, b, d, ja, jb, out, scale, dense):
    """:func:`_piece_out` of the intervals ja..jb-1, whose knots lie inside the signal."""
    hs = 0.5 * scale
    i1 = int(t[ja])
    for q in range(jb - ja):
        u = np.uint64(ja + q)
        i0 = i1
        i1 = int(t[u + np.uint64(1)])
        _piece_out(out, i0, i1, 0.0, scale * y[u], b[u], hs * m2[u], d[u], dense)


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _spline_out(t, y, m2, k, out, n, scale, b, d):
    """out[i] = scale * S(i), i = 0..n-1, for the spline (t, y, m2) with knots on whole
    samples; ``out`` needs 8 samples of padding beyond n, ``b`` and ``d`` are scratch of k
    entries.

    Interval j serves t_j <= i < t_{j+1} (the first also i < t_0, the last i >= t_{k-1}, by
    continuing the end cubics), in Horner form S = y_j + u (b_j + u (c_j + u d_j)),
    u = i - t_j, c_j = M_j / 2. The coefficients b_j, d_j (with their division) come first in
    one vectorised pass, so the interval loop only writes. Dense knots (fast modes, intervals
    of a few samples): the first four samples of an interval are written unconditionally,
    whatever lies beyond the interval being rewritten by the next one, so short intervals cost
    no unpredictable branch. Sparse knots: the first eight samples by one vector Horner (also
    unconditionally), the rest in a loop with unsigned indices, which LLVM vectorises (signed
    indices carry numba's negative-index wraparound). Only the few intervals at the ends,
    whose knots are mirrored beyond the signal, need clamping to [0, n).
    """
    for j in range(k - 1):
        h = t[j + 1] - t[j]
        ih = 1.0 / h
        mj = m2[j]
        mk = m2[j + 1]
        b[j] = scale * ((y[j + 1] - y[j]) * ih - h * (2.0 * mj + mk) * (1.0 / 6.0))
        d[j] = scale * (mk - mj) * ih * (1.0 / 6.0)
    dense = 8 * k > n
    ja = 1  # intervals ja..jb-1 have 0 <= t_j < t_{j+1} <= n - 1
    while ja < k - 1 and t[ja] < 0.0:
        ja += 1
    jb = k - 2
    while jb > ja and t[jb] > n - 1:
        jb -= 1
    for j in range(k - 1):
        if j == ja:
            if dense:  # one loop per case: LLVM does not unswitch it
                _inner_out(t, y, m2, b, d, ja, jb, out, scale, True)
            else:
                _inner_out(t, y, m2, b, d, ja, jb, out, scale, False)
        if ja <= j < jb:
            continue
        tj = t[j]
        i0 = 0 if j == 0 else int(tj)
        if i0 >= n:
            break
        i0 = max(i0, 0)
        i1 = n if j == k - 2 else min(int(t[j + 1]), n)
        if i1 > i0:
            _piece_out(out, i0, i1, i0 - tj, scale * y[j], b[j], 0.5 * scale * m2[j], d[j], dense)


@njit(cache=True, nogil=True)
def nak_spline_eval(t, y, k, e, g, w, out, n, scale):
    """out[i] = scale * S(i), i = 0..n-1, for the not-a-knot cubic spline S through
    (t[:k], y[:k]): knots strictly increasing and on whole samples (as extrema and their
    mirror images are); ``out`` needs n + 8 entries, ``e``, ``g`` and ``w`` are scratch of k
    entries.

    Not-a-knot (third derivative continuous at the second and the second-last knot) is the
    end condition of scipy's ``CubicSpline`` and of PyEMD's envelopes. The two end curvatures
    are eliminated, which leaves a strictly diagonally dominant tridiagonal system in
    M_1..M_{k-2}, solved from the last row up (Thomas algorithm). Outside [t_0, t_{k-1}] the
    end cubics continue; k = 2 gives a line and k = 3 the parabola through the points.
    """
    if k < 4:
        _small_eval(t, y, k, out, n, scale)
        return
    m1 = _nak_sweep(t, y, k, w, e, g)
    _nak_back(t, k, e, g, m1, e)
    _spline_out(t, y, e, k, out, n, scale, g, w)


@njit(cache=True, nogil=True)
def nak_envelopes(ta, ya, ka, ea, ga, wa, tb, yb, kb, eb, gb, wb, oa, ob, n, scale):
    """:func:`nak_spline_eval` for two knot sets (upper and lower envelope) into ``oa`` and
    ``ob``; the two eliminations and back substitutions run interleaved."""
    if ka < 4 or kb < 4:
        nak_spline_eval(ta, ya, ka, ea, ga, wa, oa, n, scale)
        nak_spline_eval(tb, yb, kb, eb, gb, wb, ob, n, scale)
        return
    m1a, m1b = _nak_sweep_pair(ta, ya, ka, wa, ea, ga, tb, yb, kb, wb, eb, gb)
    _nak_back_pair(ta, ka, ea, ga, m1a, tb, kb, eb, gb, m1b)
    _spline_out(ta, ya, ea, ka, oa, n, scale, ga, wa)
    _spline_out(tb, yb, eb, kb, ob, n, scale, gb, wb)


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _sift_pass(h, up, lo, flags):
    """One sift in place: h -= up + lo (the half envelopes), with the first pass of
    :func:`extrema_scan` on the new h done in the same loop (the two previous new values are
    carried, a first-order recurrence LLVM still vectorises). Returns (sum mean^2, sum h_old^2,
    zero crossings, special) with the meaning of :func:`_extrema_flags`; the sign violations
    are left to :func:`_any_bad` on the extrema, which the Cauchy rule alone needs."""
    n = h.shape[0]
    num = 0.0
    den = 0.0
    nzc = 0
    special = False
    m0 = up[0] + lo[0]
    m1 = up[1] + lo[1]
    x0 = h[0] - m0
    x1 = h[1] - m1
    den += h[0] * h[0] + h[1] * h[1]
    num += m0 * m0 + m1 * m1
    h[0] = x0
    xp = x0
    xi = x1
    for i in range(1, n - 1):
        hv = h[i + 1]
        mv = up[i + 1] + lo[i + 1]
        xn = hv - mv
        den += hv * hv
        num += mv * mv
        h[i] = xi
        mx = (xi > xp) & (xi > xn)
        mn = (xi < xp) & (xi < xn)
        flags[i] = np.uint8(mx) | (np.uint8(mn) << np.uint8(1))
        nzc += (xp < 0.0) != (xi < 0.0)
        # zero when xi is an exact zero or equals its successor (or, harmlessly, when the
        # product underflows: that only sends the candidate down the general path)
        special |= (xn - xi) * xi == 0.0
        xp = xi
        xi = xn
    h[n - 1] = xi
    nzc += (xp < 0.0) != (xi < 0.0)
    special |= (x0 == 0.0) | (xi == 0.0) | (x0 == x1)
    return num, den, nzc, special


@njit(cache=True, nogil=True)
def _any_bad(x, imax, nmax, imin, nmin):
    """Whether a maximum is <= 0 or a minimum >= 0 (the strict IMF shape fails); stops at the
    first one."""
    for j in range(nmax):
        if x[imax[j]] <= 0.0:
            return True
    for j in range(nmin):
        if x[imin[j]] >= 0.0:
            return True
    return False


@njit(cache=True, nogil=True)
def _workspace(n, nbsym):
    """Scratch arrays for one sifting: extrema indices, extrema flags, knots (t/y for max and
    min), spline elimination factors and the two envelopes."""
    kk = n // 2 + 4 * nbsym + 8
    imax = np.empty(kk, np.int64)
    imin = np.empty(kk, np.int64)
    flags = np.zeros(flags_len(n), np.uint8)
    ibuf = np.empty(4 * nbsym + 8, np.int64)
    kt = np.empty((4, kk))  # tmax, ymax, tmin, ymin
    ks = np.empty((6, kk))  # elimination factors e, g of the max and of the min spline, scratch
    env = np.empty((2, n + 8))  # upper / 2, lower / 2 (8 samples of padding)
    return imax, imin, flags, ibuf, kt, ks, env


@njit(cache=True, nogil=True)
def envelopes(h, nmax, nmin, nbsym, imax, imin, ibuf, kt, ks, env, natural=False):
    """Half the upper and half the lower envelope of ``h`` into env[0, :n], env[1, :n]
    (extrema precomputed): cubic splines through the maxima and through the minima, with
    ``nbsym`` extrema mirrored at each end; not-a-knot end conditions, or natural ones (zero
    curvature at the outermost knots) when ``natural``."""
    kmax, kmin = mirror_knots(h, imax, nmax, imin, nmin, nbsym, ibuf, kt[0], kt[1], kt[2], kt[3])
    n = h.shape[0]
    if natural:
        natural_spline(kt[0], kt[1], kmax, ks[0], ks[1])
        natural_spline(kt[2], kt[3], kmin, ks[2], ks[3])
        _spline_out(kt[0], kt[1], ks[0], kmax, env[0], n, 0.5, ks[1], ks[4])
        _spline_out(kt[2], kt[3], ks[2], kmin, env[1], n, 0.5, ks[3], ks[5])
        return
    nak_envelopes(kt[0], kt[1], kmax, ks[0], ks[1], ks[4], kt[2], kt[3], kmin, ks[2], ks[3],
                  ks[5], env[0], env[1], n, 0.5)  # fmt: skip


@njit(cache=True, nogil=True)
def sift_imf(h, stop, params, max_sifts, imax, imin, flags, ibuf, kt, ks, env):
    """Sift ``h`` in place into one IMF (Huang et al. 1998, thesis 3.6.1 steps 1-3).

    Returns ``(n_sifts, status)``: status 1 = converged by the stopping rule, 0 = stopped at
    ``max_sifts``, -1 = ``h`` has fewer than three extrema (a residue: no IMF can be taken).

    A candidate that reaches ``max_sifts`` without meeting its stopping rule is sifted on
    until its extrema and zero crossings differ by at most one (Huang's IMF condition), for at
    most ``params[P_EXTRA_SIFTS]`` further sifts: the budget bounds the stopping rule, not the
    definition of an IMF. (With max_sifts = 100 about half of 10 s multi-tone records had one
    IMF stopped at the budget with 2-16 more extrema than zero crossings; PyEMD's 1000-sift
    budget hides most of them, at up to ten times the cost.)
    """
    n = h.shape[0]
    nbsym = int(params[P_NBSYM])
    nmax, nmin, nzc, nbad = extrema_scan(h, imax, imin, flags)
    if nmax + nmin < 3 or nmax == 0 or nmin == 0:
        return 0, -1
    s_count = 0
    prev_ext = -1
    prev_zc = -1
    prev_shape_ok = nbad == 0
    cand_ok = abs(nmax + nmin - nzc) <= 1  # the current candidate meets the IMF condition
    hard_cap = max_sifts if stop == STOP_FIXED else max_sifts + int(params[P_EXTRA_SIFTS])
    n_sifts = 0
    up = env[0, :n]
    lo = env[1, :n]
    rilling = stop == STOP_RILLING
    natural = params[P_SPLINE] == SPLINE_NATURAL
    status = 0
    while True:
        envelopes(h, nmax, nmin, nbsym, imax, imin, ibuf, kt, ks, env, natural)
        if rilling:
            # evaluate the candidate itself: sigma = |mean| / amplitude (Rilling et al. 2003)
            th1 = params[P_THETA1]
            th2 = params[P_THETA2]
            n_above = 0
            any_above2 = False
            for i in range(n):
                amp = abs(up[i] - lo[i])
                mu = abs(up[i] + lo[i])
                if mu > th1 * amp:
                    n_above += 1
                    if mu > th2 * amp:
                        any_above2 = True
            ok = (n_above <= params[P_ALPHA] * n) and (not any_above2)
            if ok and abs(nmax + nmin - nzc) <= 1:
                status = 1
                break
        if n_sifts >= max_sifts and (cand_ok or n_sifts >= hard_cap):
            status = 0
            break
        num, den, nzc, special = _sift_pass(h, up, lo, flags)
        if special:
            nmax, nmin, nzc = _find_extrema_general(h, imax, imin)
        else:
            nmax, nmin = _extrema_compact(flags, n, imax, imin)
        n_sifts += 1
        if nmax + nmin < 3 or nmax == 0 or nmin == 0:
            # sifting flattened the candidate: it is as good as it gets
            status = 1
            break
        ext = nmax + nmin
        imf_ok = abs(ext - nzc) <= 1
        cand_ok = imf_ok
        if n_sifts > max_sifts:
            continue  # past the budget: only the IMF condition is sought
        if stop == STOP_CAUCHY:
            # the candidate before this sift already had the strict IMF shape (maxima > 0,
            # minima < 0), this sift leaves extrema and zero crossings within one of each
            # other and changed the candidate by at most SD (PyEMD's rule)
            if imf_ok and prev_shape_ok and num <= params[P_SD] * den:
                status = 1
                break
            prev_shape_ok = not _any_bad(h, imax, nmax, imin, nmin)
        elif stop == STOP_SNUMBER:
            if imf_ok and ext == prev_ext and nzc == prev_zc:
                s_count += 1
            elif imf_ok:
                s_count = 1
            else:
                s_count = 0
            prev_ext = ext
            prev_zc = nzc
            if s_count >= params[P_S]:
                status = 1
                break
        elif stop == STOP_FIXED:
            if n_sifts >= params[P_FIXED]:
                status = 1
                break
    return n_sifts, status


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def _subtract_range(r, h):
    """r -= h; returns max(r) - min(r) (one vectorised pass)."""
    lo = np.inf
    hi = -np.inf
    for i in range(r.shape[0]):
        v = r[i] - h[i]
        r[i] = v
        lo = min(lo, v)
        hi = max(hi, v)
    return hi - lo


@njit(cache=True, nogil=True)
def emd_into(x, max_imfs, stop, params, max_sifts, out, sifts):
    """Empirical mode decomposition of ``x`` into ``out`` (thesis Eq 3-161).

    ``out`` has shape (max_imfs + 1, n); rows 0..k-1 receive the IMFs and row k the residue,
    where k (returned) is the number of IMFs. ``sifts[j]`` receives the sift count of IMF j,
    negated when that IMF stopped at ``max_sifts``. The residue is x minus the IMFs, obtained by
    successive subtraction, so the rows sum to x up to rounding. Stops when the residue has
    fewer than three extrema, its range falls below params[P_RANGE_TOL] * range(x), or
    ``max_imfs`` IMFs have been taken.
    """
    imax, imin, flags, ibuf, kt, ks, env = _workspace(x.shape[0], int(params[P_NBSYM]))
    return emd_into_ws(x, max_imfs, stop, params, max_sifts, out, sifts, imax, imin, flags, ibuf,
                       kt, ks, env)  # fmt: skip


@njit(cache=True, nogil=True)
def emd_into_ws(x, max_imfs, stop, params, max_sifts, out, sifts, imax, imin, flags, ibuf, kt,
                ks, env):  # fmt: skip
    """:func:`emd_into` with the scratch arrays of :func:`_workspace` passed in (reused across
    calls by :func:`agent.monitor.hht.emd.emd`, which saves their page faults)."""
    n = x.shape[0]
    r = out[max_imfs]
    lo = x[0]
    hi = x[0]
    for i in range(n):
        r[i] = x[i]
        if x[i] < lo:
            lo = x[i]
        if x[i] > hi:
            hi = x[i]
    range_x = hi - lo
    k = 0
    while k < max_imfs:
        h = out[k]
        for i in range(n):
            h[i] = r[i]
        ns, status = sift_imf(h, stop, params, max_sifts, imax, imin, flags, ibuf, kt, ks, env)
        if status < 0:
            break
        sifts[k] = ns if status > 0 else -ns
        k += 1
        if _subtract_range(r, h) <= params[P_RANGE_TOL] * range_x:
            break
    if k < max_imfs:
        for i in range(n):
            out[k, i] = r[i]
    return k


@njit(cache=True, nogil=True)
def local_mean_ws(r, mode, with_mode, beta, stop, params, max_sifts, out, work, imax, imin, flags,
                  ibuf, kt, ks, env):  # fmt: skip
    """Local mean M(y) = y - IMF1(y) of y = r + beta * mode into ``out`` (Colominas et al.
    2014, Eq 3-172 and 3-175); y = r when not ``with_mode``. ``work`` is scratch of
    len(r) and the rest the scratch of :func:`_workspace`. Returns the sifts, or -1 when y
    has no IMF (then M(y) = y). The result depends on the inputs only, never on what the
    scratch held before."""
    n = r.shape[0]
    if with_mode:
        for i in range(n):
            work[i] = r[i] + beta * mode[i]
    else:
        for i in range(n):
            work[i] = r[i]
    ns, status = sift_imf(work, stop, params, max_sifts, imax, imin, flags, ibuf, kt, ks, env)
    if status < 0:
        ns = -1
        for i in range(n):
            work[i] = 0.0
    if with_mode:
        for i in range(n):
            out[i] = (r[i] + beta * mode[i]) - work[i]
    else:
        for i in range(n):
            out[i] = r[i] - work[i]
    return ns


@njit(cache=True, nogil=True)
def std_head(a, n):
    """Population standard deviation of a[:n] (two passes, accumulated in float64)."""
    mean = 0.0
    for i in range(n):
        mean += a[i]
    mean /= n
    ss = 0.0
    for i in range(n):
        d = a[i] - mean
        ss += d * d
    return np.sqrt(ss / n)


@njit(cache=True, nogil=True)
def unit_std_rows(src, k, dst):
    """dst[j] = src[j] / std(src[j]) for j < k (rows with zero std are copied unchanged):
    the CEEMDAN noise modes E_j(w) scaled to unit standard deviation (Colominas' code)."""
    n = src.shape[1]
    for j in range(k):
        sd = std_head(src[j], n)
        inv = 1.0 / sd if sd > 0.0 else 1.0
        for i in range(n):
            dst[j, i] = src[j, i] * inv


@njit(cache=True, nogil=True)
def add_scaled(x, noise, scale, out):
    """out = x + scale * noise (the EEMD trial signal, Eq 3-162)."""
    for i in range(x.shape[0]):
        out[i] = x[i] + scale * noise[i]


@njit(cache=True, nogil=True)
def emd_block(xs, max_imfs, stop, params, max_sifts, out, nimfs, sifts, imax, imin, flags, ibuf,
              kt, ks, env):  # fmt: skip
    """EMD of each row of ``xs`` (T, n) into out (T, max_imfs + 1, n), nimfs (T,), sifts
    (T, max_imfs): a block of ensemble trials in one nogil call (one thread, one scratch)."""
    for t in range(xs.shape[0]):
        nimfs[t] = emd_into_ws(xs[t], max_imfs, stop, params, max_sifts, out[t], sifts[t], imax,
                               imin, flags, ibuf, kt, ks, env)  # fmt: skip


@njit(cache=True, nogil=True)
def noise_modes_block(noise, max_imfs, stop, params, max_sifts, modes, nmodes, scratch, sifts,
                      imax, imin, flags, ibuf, kt, ks, env):  # fmt: skip
    """Unit-std EMD modes of each noise row (T, n) into modes (T, max_imfs, n) and their
    count into nmodes (T,); ``scratch`` (max_imfs + 1, n), ``sifts`` (max_imfs,)."""
    for t in range(noise.shape[0]):
        k = emd_into_ws(noise[t], max_imfs, stop, params, max_sifts, scratch, sifts, imax, imin,
                        flags, ibuf, kt, ks, env)  # fmt: skip
        unit_std_rows(scratch, k, modes[t])
        nmodes[t] = k


@njit(cache=True, nogil=True)
def eemd_block(x, noise, scale, max_imfs, stop, params, max_sifts, out, nimfs, sifts, xt, imax,
               imin, flags, ibuf, kt, ks, env):  # fmt: skip
    """EMD of x + scale * noise[t] for each row t of ``noise`` (Eq 3-162); ``xt`` scratch (n,)."""
    for t in range(noise.shape[0]):
        add_scaled(x, noise[t], scale, xt)
        nimfs[t] = emd_into_ws(xt, max_imfs, stop, params, max_sifts, out[t], sifts[t], imax,
                               imin, flags, ibuf, kt, ks, env)  # fmt: skip


@njit(cache=True, nogil=True)
def local_mean_block(r, modes, nmodes, k, beta, stop, params, max_sifts, out, work, imax, imin,
                     flags, ibuf, kt, ks, env):  # fmt: skip
    """out[t] = M(r + beta * modes[t, k]) for each trial t of the block (M(r) when trial t's
    noise has no mode k): one CEEMDAN stage (Eq 3-172, 3-175) for a block of trials."""
    for t in range(modes.shape[0]):
        local_mean_ws(r, modes[t, k], k < nmodes[t], beta, stop, params, max_sifts, out[t], work,
                      imax, imin, flags, ibuf, kt, ks, env)  # fmt: skip


@njit(cache=True, nogil=True)
def row_inv_std(rows, n, out):
    """out[t] = 1 / std(rows[t, :n]) (0 where that std is 0), accumulated in float64 whatever
    the dtype of ``rows``: the unit-std scaling of a shared noise mode over a shorter record."""
    for t in range(rows.shape[0]):
        sd = std_head(rows[t], n)
        out[t] = 1.0 / sd if sd > 0.0 else 0.0


@njit(cache=True, nogil=True)
def local_mean_rows(r, rows, use, betas, stop, params, max_sifts, out, work, imax, imin, flags,
                    ibuf, kt, ks, env):  # fmt: skip
    """out[t] = M(r + betas[t] * rows[t, :n]) for each trial t of the block (M(r) where not
    ``use[t]``), n = len(r): one CEEMDAN stage with noise modes taken from longer shared noise
    realisations (``rows`` (T, L >= n), any float dtype; see ``ensemble.noise_bank``)."""
    n = r.shape[0]
    for t in range(rows.shape[0]):
        local_mean_ws(r, rows[t, :n], use[t], betas[t], stop, params, max_sifts, out[t], work,
                      imax, imin, flags, ibuf, kt, ks, env)  # fmt: skip


@njit(cache=True, nogil=True)
def _vertex(x, i):
    """Position and |value| of the parabola through x[i-1], x[i], x[i+1] at its vertex."""
    a = 0.5 * (x[i - 1] + x[i + 1]) - x[i]
    b = 0.5 * (x[i + 1] - x[i - 1])
    if a == 0.0:
        return float(i), abs(x[i])
    d = -b / (2.0 * a)
    if d > 0.5:
        d = 0.5
    elif d < -0.5:
        d = -0.5
    return i + d, abs(x[i] + b * d + a * d * d)


@njit(cache=True, nogil=True)
def amplitude_envelope(x, out):
    """Empirical amplitude envelope of an IMF: natural cubic spline through |x| at all its
    extrema, ends mirrored (Huang et al. 2009 normalisation). Each extremum is refined to the
    vertex of the parabola through it and its neighbours, so the envelope does not sag when a
    fast mode has only a few samples per period. Returns the number of extrema; with fewer than
    two, ``out`` is filled with max|x|."""
    n = x.shape[0]
    kk = n // 2 + 16
    imax = np.empty(kk, np.int64)
    imin = np.empty(kk, np.int64)
    nmax, nmin, _ = find_extrema(x, imax, imin)
    ne = nmax + nmin
    if ne < 2:
        peak = 0.0
        for i in range(n):
            peak = max(peak, abs(x[i]))
        for i in range(n):
            out[i] = peak
        return ne
    pt = np.empty(ne)
    pv = np.empty(ne)
    a = 0
    b = 0
    for j in range(ne):
        if b >= nmin or (a < nmax and imax[a] < imin[b]):
            i = imax[a]
            a += 1
        else:
            i = imin[b]
            b += 1
        pt[j], pv[j] = _vertex(x, i)
    nm = min(2, ne)
    kt = np.empty(ne + 2 * nm)
    ky = np.empty(ne + 2 * nm)
    k = 0
    for j in range(nm - 1, -1, -1):
        kt[k] = -pt[j]
        ky[k] = pv[j]
        k += 1
    for j in range(ne):
        kt[k] = pt[j]
        ky[k] = pv[j]
        k += 1
    last = n - 1
    for j in range(ne - 1, ne - 1 - nm, -1):
        kt[k] = 2.0 * last - pt[j]
        ky[k] = pv[j]
        k += 1
    # drop knots that are not strictly increasing (a vertex at an end sample mirrors onto itself)
    kk2 = 1
    for j in range(1, k):
        if kt[j] > kt[kk2 - 1]:
            kt[kk2] = kt[j]
            ky[kk2] = ky[j]
            kk2 += 1
    m2 = np.empty(kk2)
    work = np.empty(kk2)
    natural_spline(kt, ky, kk2, m2, work)
    spline_eval(kt, ky, m2, kk2, out, 1.0, False)
    return ne


@njit(cache=True, nogil=True)
def normalize_rows(a, carrier, envelope, max_iter):
    """Empirical AM/FM split of every row of ``a`` (Huang et al. 2009): a = envelope * carrier.

    Divides each row by its :func:`amplitude_envelope`, raised where needed to |row| so that
    it bounds the signal (spline undershoot between extrema), up to ``max_iter`` times until
    |carrier| <= 1.01, then clips the carrier to [-1, 1]; ``envelope`` is the product of the
    envelopes (the instantaneous amplitude). Rows that are identically zero get zero outputs.
    """
    m, n = a.shape
    env = np.empty(n)
    for r in range(m):
        peak = 0.0
        for i in range(n):
            carrier[r, i] = a[r, i]
            envelope[r, i] = 1.0
            peak = max(peak, abs(a[r, i]))
        if peak == 0.0:
            for i in range(n):
                carrier[r, i] = 0.0
                envelope[r, i] = 0.0
            continue
        for it in range(max_iter):
            amplitude_envelope(carrier[r], env)
            floor = 1e-12 * peak if it == 0 else 1e-12
            top = 0.0
            for i in range(n):
                # the envelope must bound the signal: a spline undershoot (or a negative dip
                # between widely spaced extrema) is replaced by |c| itself
                e = env[i]
                ac = abs(carrier[r, i])
                if e < ac:
                    e = ac
                if e < floor:
                    e = floor
                carrier[r, i] /= e
                envelope[r, i] *= e
                top = max(top, abs(carrier[r, i]))
            if top <= 1.01:  # spline overshoot of <= 1 % is clipped below
                break
        for i in range(n):
            if carrier[r, i] > 1.0:
                carrier[r, i] = 1.0
            elif carrier[r, i] < -1.0:
                carrier[r, i] = -1.0


@njit(cache=True, nogil=True)
def bin_amplitudes(weights, freq_hz, edges, uniform, tbin, n_time_bins, out):
    """out[j, tbin[i]] += weights[r, i] for frequency bin j of freq_hz[r, i] (edges increasing;
    ``uniform`` selects the O(1) bin lookup for equal-width edges). Points outside the edges,
    or with non-finite frequency, are skipped. Returns the number of binned points."""
    m, n = weights.shape
    nf = edges.shape[0] - 1
    f0 = edges[0]
    f1 = edges[nf]
    inv_w = nf / (f1 - f0)
    count = 0
    for r in range(m):
        for i in range(n):
            f = freq_hz[r, i]
            if not (f >= f0 and f <= f1):
                continue
            if uniform:
                j = int((f - f0) * inv_w)
                if j >= nf:
                    j = nf - 1
            else:
                lo = 0
                hi = nf
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    if edges[mid] <= f:
                        lo = mid
                    else:
                        hi = mid
                j = lo
            out[j, tbin[i]] += weights[r, i]
            count += 1
    return count


@njit(cache=True, nogil=True)
def _end_extremum(x, from_end):
    """Index of the first (last) sample where the slope changes sign; 0 (n - 1) if none."""
    n = x.shape[0]
    if from_end:
        for i in range(n - 2, 0, -1):
            a = x[i] - x[i - 1]
            b = x[i + 1] - x[i]
            if (a > 0.0 and b < 0.0) or (a < 0.0 and b > 0.0):
                return i
        return n - 1
    for i in range(1, n - 1):
        a = x[i] - x[i - 1]
        b = x[i + 1] - x[i]
        if (a > 0.0 and b < 0.0) or (a < 0.0 and b > 0.0):
            return i
    return 0


@njit(cache=True, nogil=True)
def mirror_extend(rows, pad, out):
    """out[r] = rows[r] extended by ``pad`` samples at each end, mirrored about its first and
    last extremum (whole-sample symmetric folding into the row), shape (m, n + 2 pad)."""
    m, n = rows.shape
    period = 2 * (n - 1)
    for r in range(m):
        x = rows[r]
        o = out[r]
        for i in range(n):
            o[pad + i] = x[i]
        e0 = _end_extremum(x, False)
        e1 = _end_extremum(x, True)
        for j in range(1, pad + 1):
            k = 2 * e0 + j
            if k > n - 1:
                k = k % period
                if k > n - 1:
                    k = period - k
            o[pad - j] = x[k]
            k = 2 * e1 - (n - 1 + j)
            if k < 0 or k > n - 1:
                k = k % period
                if k > n - 1:
                    k = period - k
            o[pad + n - 1 + j] = x[k]


@njit(cache=True, nogil=True, fastmath=FM, error_model="numpy")
def phase_increment_parts(x, y, re, im):
    """re + j im = z[i+1] conj(z[i-1]) for z = x + j y along each row (ends: z[1] conj(z[0])
    and z[n-1] conj(z[n-2])), whose angle is the phase advance over two samples (one at the
    ends). x, y, re, im: (m, n)."""
    m, n = x.shape
    for r in range(m):
        for i in range(1, n - 1):
            re[r, i] = x[r, i + 1] * x[r, i - 1] + y[r, i + 1] * y[r, i - 1]
            im[r, i] = y[r, i + 1] * x[r, i - 1] - x[r, i + 1] * y[r, i - 1]
        re[r, 0] = x[r, 1] * x[r, 0] + y[r, 1] * y[r, 0]
        im[r, 0] = y[r, 1] * x[r, 0] - x[r, 1] * y[r, 0]
        re[r, n - 1] = x[r, n - 1] * x[r, n - 2] + y[r, n - 1] * y[r, n - 2]
        im[r, n - 1] = y[r, n - 1] * x[r, n - 2] - x[r, n - 1] * y[r, n - 2]
