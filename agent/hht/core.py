"""Numba kernels of the empirical mode decomposition (thesis 3.6.1).

Everything here works on contiguous 1-D ``float64`` arrays indexed by sample number (the time
unit inside the kernels is one sample; callers convert to seconds). The public, documented
functions live in :mod:`agent.hht.emd`, :mod:`agent.hht.ensemble` and :mod:`agent.hht.hilbert`;
this module only holds the hot loops, in the way stumpy keeps its kernels in ``core.py``.

Kernels and what they implement
-------------------------------
* :func:`find_extrema` - strict local maxima and minima (flat plateaus count once, at their
  middle) and the number of zero crossings, in one pass.
* :func:`mirror_knots` - boundary handling by mirrored extrema, the ``boundary_conditions`` rule
  of Rilling, Flandrin & Goncalves (2003) ``emd.m`` (``nbsym`` extrema mirrored about the first
  or last extremum, or about the end sample when the signal passes beyond that extremum there).
* :func:`natural_spline` / :func:`spline_eval` - natural cubic spline (second derivative zero at
  both end knots) through arbitrary increasing knots, evaluated on the integer sample grid.
* :func:`sift_imf` - the sifting of one IMF (Huang et al. 1998) with the stopping rules:
  ``STOP_CAUCHY`` (Huang 1998 Cauchy-type SD, here sum((h_old - h)^2) / sum(h_old^2)),
  ``STOP_SNUMBER`` (Huang et al. 2003 S-number), ``STOP_RILLING`` (Rilling et al. 2003 three
  thresholds theta1, theta2, alpha) and ``STOP_FIXED`` (a fixed number of sifts, Wu & Huang 2009).
  All but the fixed rule also demand the first IMF condition (extrema and zero crossings differ
  by at most one); every rule is bounded by ``max_sifts``.
* :func:`emd_into` - the whole decomposition x = sum of IMFs + residue (thesis Eq 3-161).
* :func:`emd_batch` / :func:`local_mean_batch` - ``prange`` loops over ensemble trials; every
  trial writes its own output slot, so results do not depend on the number of threads.

The stop parameters travel as one ``float64`` array ``params`` (see ``P_*`` indices) so that each
kernel is compiled for a single signature.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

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
N_PARAMS = 8

# Reciprocals of small integer knot spacings: knots sit on samples (or mirrored samples), so
# spacings are integers and a table lookup replaces most divisions in the spline kernels.
_NINV = 256
_INV = np.empty(_NINV)
_INV[0] = np.inf
_INV[1:] = 1.0 / np.arange(1, _NINV)


@njit(cache=True, nogil=True, inline="always")
def _inv(h):
    """1 / h, from the table when h is a small integer."""
    k = int(h)
    if k == h and k < _NINV:
        return _INV[k]
    return 1.0 / h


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


@njit(cache=True, nogil=True)
def find_extrema(x, imax, imin):
    """Local extrema and zero crossings of ``x``.

    Writes maxima indices into ``imax`` and minima indices into ``imin`` (both preallocated with
    at least ``len(x) // 2 + 1`` entries) and returns ``(n_max, n_min, n_zero_crossings)``.
    A plateau x[i-1] < x[i] == ... == x[j] > x[j+1] is one maximum at (i + j) // 2 (minima alike);
    the end samples are never extrema. Zero crossings count sign changes, exact zeros skipped.
    The common case (no exact zeros, no equal neighbours) runs branch-free.
    """
    n = x.shape[0]
    nmax = 0
    nmin = 0
    nzc = 0
    special = (x[0] == 0.0) | (x[0] == x[1])
    for i in range(1, n - 1):
        xp = x[i - 1]
        xi = x[i]
        xn = x[i + 1]
        imax[nmax] = i
        nmax += (xi > xp) & (xi > xn)
        imin[nmin] = i
        nmin += (xi < xp) & (xi < xn)
        nzc += (xp * xi) < 0.0
        special |= (xn == xi) | (xi == 0.0)
    nzc += (x[n - 2] * x[n - 1]) < 0.0
    if special or x[n - 1] == 0.0:
        return _find_extrema_general(x, imax, imin)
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
    for j in range(ni):
        t = float(idx[j])
        if k > 0 and t <= kt[k - 1]:
            continue
        kt[k] = t
        ky[k] = x[idx[j]]
        k += 1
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


@njit(cache=True, nogil=True)
def natural_spline_pair(ta, ya, ka, ma, wa, tb, yb, kb, mb, wb):
    """:func:`natural_spline` for two knot sets at once (upper and lower envelope).

    The Thomas recursion is a serial chain of divisions; running the two independent chains in
    one loop lets the CPU overlap their latencies (about 1.7x faster than two calls).
    """
    if ka < 3 or kb < 3:
        natural_spline(ta, ya, ka, ma, wa)
        natural_spline(tb, yb, kb, mb, wb)
        return
    ma[0] = 0.0
    ma[ka - 1] = 0.0
    mb[0] = 0.0
    mb[kb - 1] = 0.0
    ha = ta[1] - ta[0]
    sa = (ya[1] - ya[0]) * _inv(ha)
    hb = tb[1] - tb[0]
    sb = (yb[1] - yb[0]) * _inv(hb)
    ca = 0.0
    da = 0.0
    cb = 0.0
    db = 0.0
    kk = min(ka, kb)
    for i in range(1, kk - 1):
        ha1 = ta[i + 1] - ta[i]
        sa1 = (ya[i + 1] - ya[i]) * _inv(ha1)
        inva = 1.0 / (2.0 * (ha + ha1) - ha * ca)
        ca = ha1 * inva
        da = (6.0 * (sa1 - sa) - ha * da) * inva
        wa[i] = ca
        ma[i] = da
        ha = ha1
        sa = sa1
        hb1 = tb[i + 1] - tb[i]
        sb1 = (yb[i + 1] - yb[i]) * _inv(hb1)
        invb = 1.0 / (2.0 * (hb + hb1) - hb * cb)
        cb = hb1 * invb
        db = (6.0 * (sb1 - sb) - hb * db) * invb
        wb[i] = cb
        mb[i] = db
        hb = hb1
        sb = sb1
    for i in range(kk - 1, ka - 1):
        ha1 = ta[i + 1] - ta[i]
        sa1 = (ya[i + 1] - ya[i]) * _inv(ha1)
        inva = 1.0 / (2.0 * (ha + ha1) - ha * ca)
        ca = ha1 * inva
        da = (6.0 * (sa1 - sa) - ha * da) * inva
        wa[i] = ca
        ma[i] = da
        ha = ha1
        sa = sa1
    for i in range(kk - 1, kb - 1):
        hb1 = tb[i + 1] - tb[i]
        sb1 = (yb[i + 1] - yb[i]) * _inv(hb1)
        invb = 1.0 / (2.0 * (hb + hb1) - hb * cb)
        cb = hb1 * invb
        db = (6.0 * (sb1 - sb) - hb * db) * invb
        wb[i] = cb
        mb[i] = db
        hb = hb1
        sb = sb1
    for i in range(ka - 3, 0, -1):
        ma[i] = ma[i] - wa[i] * ma[i + 1]
    for i in range(kb - 3, 0, -1):
        mb[i] = mb[i] - wb[i] * mb[i + 1]


@njit(cache=True, nogil=True)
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
        ih = _inv(h)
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


@njit(cache=True, nogil=True)
def _workspace(n, nbsym):
    """Scratch arrays for one sifting: extrema indices, knots (t/y for max and min), spline
    second derivatives and Thomas scratch, and the two envelopes on the sample grid."""
    kk = n // 2 + 4 * nbsym + 8
    imax = np.empty(kk, np.int64)
    imin = np.empty(kk, np.int64)
    ibuf = np.empty(4 * nbsym + 8, np.int64)
    kt = np.empty((4, kk))  # tmax, ymax, tmin, ymin
    ks = np.empty((4, kk))  # m2max, m2min, Thomas scratch (max), Thomas scratch (min)
    env = np.empty((2, n))  # upper, lower
    return imax, imin, ibuf, kt, ks, env


@njit(cache=True, nogil=True)
def envelopes(h, nmax, nmin, nbsym, imax, imin, ibuf, kt, ks, env):
    """Upper and lower cubic-spline envelopes of ``h`` into env[0], env[1] (extrema precomputed)."""
    kmax, kmin = mirror_knots(h, imax, nmax, imin, nmin, nbsym, ibuf, kt[0], kt[1], kt[2], kt[3])
    natural_spline_pair(kt[0], kt[1], kmax, ks[0], ks[2], kt[2], kt[3], kmin, ks[1], ks[3])
    spline_eval(kt[0], kt[1], ks[0], kmax, env[0], 1.0, False)
    spline_eval(kt[2], kt[3], ks[1], kmin, env[1], 1.0, False)


@njit(cache=True, nogil=True)
def sift_imf(h, stop, params, max_sifts, imax, imin, ibuf, kt, ks, env):
    """Sift ``h`` in place into one IMF (Huang et al. 1998, thesis 3.6.1 steps 1-3).

    Returns ``(n_sifts, status)``: status 1 = converged by the stopping rule, 0 = stopped at
    ``max_sifts``, -1 = ``h`` has fewer than three extrema (a residue: no IMF can be taken).
    """
    n = h.shape[0]
    nbsym = int(params[P_NBSYM])
    nmax, nmin, nzc = find_extrema(h, imax, imin)
    if nmax + nmin < 3 or nmax == 0 or nmin == 0:
        return 0, -1
    s_count = 0
    prev_ext = -1
    prev_zc = -1
    n_sifts = 0
    upper = env[0]
    lower = env[1]
    rilling = stop == STOP_RILLING
    while True:
        kmax, kmin = mirror_knots(
            h, imax, nmax, imin, nmin, nbsym, ibuf, kt[0], kt[1], kt[2], kt[3]
        )
        natural_spline_pair(kt[0], kt[1], kmax, ks[0], ks[2], kt[2], kt[3], kmin, ks[1], ks[3])
        spline_eval(kt[0], kt[1], ks[0], kmax, upper, 1.0, False)
        if rilling:
            spline_eval(kt[2], kt[3], ks[1], kmin, lower, 1.0, False)
            # evaluate the candidate h itself: sigma = |mean| / amplitude (Rilling et al. 2003)
            th1 = params[P_THETA1]
            th2 = params[P_THETA2]
            n_above = 0
            any_above2 = False
            for i in range(n):
                amp = 0.5 * abs(upper[i] - lower[i])
                mu = 0.5 * abs(upper[i] + lower[i])
                if mu > th1 * amp:
                    n_above += 1
                    if mu > th2 * amp:
                        any_above2 = True
            ok = (n_above <= params[P_ALPHA] * n) and (not any_above2)
            if ok and abs(nmax + nmin - nzc) <= 1:
                return n_sifts, 1
        if n_sifts >= max_sifts:
            return n_sifts, 0
        if not rilling:
            spline_eval(kt[2], kt[3], ks[1], kmin, lower, 1.0, False)
        num = 0.0
        den = 0.0
        for i in range(n):
            mi = 0.5 * (upper[i] + lower[i])
            hv = h[i]
            den += hv * hv
            num += mi * mi
            h[i] = hv - mi
        nmax, nmin, nzc = find_extrema(h, imax, imin)
        n_sifts += 1
        if nmax + nmin < 3 or nmax == 0 or nmin == 0:
            # sifting flattened the candidate: it is as good as it gets
            return n_sifts, 1
        ext = nmax + nmin
        imf_ok = abs(ext - nzc) <= 1
        if stop == STOP_CAUCHY:
            if imf_ok and num <= params[P_SD] * den:
                return n_sifts, 1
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
                return n_sifts, 1
        elif stop == STOP_FIXED:
            if n_sifts >= params[P_FIXED]:
                return n_sifts, 1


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
    n = x.shape[0]
    nbsym = int(params[P_NBSYM])
    imax, imin, ibuf, kt, ks, env = _workspace(n, nbsym)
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
        ns, status = sift_imf(h, stop, params, max_sifts, imax, imin, ibuf, kt, ks, env)
        if status < 0:
            break
        sifts[k] = ns if status > 0 else -ns
        lo = 0.0
        hi = 0.0
        for i in range(n):
            r[i] -= h[i]
            if i == 0 or r[i] < lo:
                lo = r[i]
            if i == 0 or r[i] > hi:
                hi = r[i]
        k += 1
        if hi - lo <= params[P_RANGE_TOL] * range_x:
            break
    if k < max_imfs:
        for i in range(n):
            out[k, i] = r[i]
    return k


@njit(cache=True, nogil=True)
def local_mean_into(x, stop, params, max_sifts, out, work):
    """Local mean M(x) = x - IMF1(x) into ``out`` (Colominas et al. 2014); returns sifts, or -1
    when x has no IMF (then M(x) = x). ``work`` is scratch of len(x)."""
    n = x.shape[0]
    nbsym = int(params[P_NBSYM])
    imax, imin, ibuf, kt, ks, env = _workspace(n, nbsym)
    for i in range(n):
        work[i] = x[i]
    ns, status = sift_imf(work, stop, params, max_sifts, imax, imin, ibuf, kt, ks, env)
    if status < 0:
        for i in range(n):
            out[i] = x[i]
        return -1
    for i in range(n):
        out[i] = x[i] - work[i]
    return ns


@njit(cache=True, nogil=True, parallel=True)
def emd_batch(xs, max_imfs, stop, params, max_sifts, out, nimfs, sifts):
    """EMD of every row of ``xs`` (T, n) in parallel; out (T, max_imfs + 1, n), nimfs (T,),
    sifts (T, max_imfs). Each trial writes only its own slots."""
    for t in prange(xs.shape[0]):
        nimfs[t] = emd_into(xs[t], max_imfs, stop, params, max_sifts, out[t], sifts[t])


@njit(cache=True, nogil=True, parallel=True)
def eemd_trials(x, noise, scale, max_imfs, stop, params, max_sifts, out, nimfs, sifts):
    """EMD of x + scale * noise[t] for each trial t in parallel (Wu & Huang 2009, Eq 3-162)."""
    n = x.shape[0]
    for t in prange(noise.shape[0]):
        xt = np.empty(n)
        for i in range(n):
            xt[i] = x[i] + scale * noise[t, i]
        nimfs[t] = emd_into(xt, max_imfs, stop, params, max_sifts, out[t], sifts[t])


@njit(cache=True, nogil=True, parallel=True)
def local_mean_batch(r, modes, nmodes, k, beta, stop, params, max_sifts, out, sifts):
    """out[t] = M(r + beta * modes[t, k]) for every trial t in parallel (improved CEEMDAN,
    Colominas et al. 2014, Eq 3-172 and 3-175); trials whose noise has no mode k use M(r)."""
    n = r.shape[0]
    for t in prange(modes.shape[0]):
        y = np.empty(n)
        work = np.empty(n)
        if k < nmodes[t]:
            for i in range(n):
                y[i] = r[i] + beta * modes[t, k, i]
        else:
            for i in range(n):
                y[i] = r[i]
        sifts[t] = local_mean_into(y, stop, params, max_sifts, out[t], work)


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
