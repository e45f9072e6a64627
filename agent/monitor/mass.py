"""Remaining ore mass, flow rate and bin state from the silo load cells.

The four load cells between the silo legs and the frame read ``sum = M g + R``: ``M`` is the
stationary (tare) mass plus the ore, ``R = k y + c y'`` the dynamic reaction of the supports
(thesis 4.5, 6.3; DOMAIN.md). The thesis took a moving average of the sum and forced it to be
non-increasing during discharge (6.3, steps 1-2). Why nothing better than a smoother of the sum is
possible, and why the accelerometers beside the load cells do not help here, is in
docs/estimator.md ("Remaining mass"): the load cells already read ``k u + c u'`` of the total
support deflection ``u``, so subtracting ``k B(u) + c B(u')`` computed from the accelerometers
through any band filter ``B`` just low-passes the sum with ``1 - B``.

Pipeline per block of load-cell samples (all SI):

1. Block means to ``est_rate_hz`` (50 Hz) of ``z = sum / g - tare`` (kg).
2. Live (causal) estimate: Kalman filter with state (ore mass, dM/dt) and white
   flow-acceleration noise (constant-velocity model; Bar-Shalom, Li & Kirubarajan 2001, 6.3.2),
   process noise tied to the running noise estimate so that its bandwidth is
   ``live_bandwidth_hz`` on any bin, samples taken while the gate is open corrected by the jet
   thrust ``c W^2`` of the predicted outflow (thesis 6.2, docs/estimator.md section 3),
   innovations winsorised at ``clip_sigma``. Its rate drives the state machine idle / filling /
   discharging / discharging while filling, in outflow terms (``outflow = feed - dM/dt``, the
   feed measured while filling and held while the gate is open; threshold, significance, hold,
   and a longer hold to end a discharge); the rate is projected onto outflow >= 0 while the gate
   is open (Simon & Chia 2002, active-set projection), onto ``dM/dt >= 0`` while filling.
   Transition times are refined by a least-squares hinge fit over the last seconds.
3. Settled estimate (fixed lag ``smooth_half_width_s + settle_margin_s``, 3.5 s by default):
   weighted local quadratic regression
   (Epanechnikov weights, Cleveland & Devlin 1988, J. Am. Stat. Assoc. 83, 596-610) centred on
   ``t - lag``, its window cut at the refined state transitions so that no fit straddles a gate
   opening or the bin running empty; reported mass non-increasing within a discharge
   (non-decreasing within a filling), flow clipped to the state's sign.
4. Uncertainty: the noise power spectral density near the smoother's cut-off is measured
   continuously (band-pass of ``z``), and ``sigma^2 = S0 fe / 2 * sum(K_i^2)`` for the fit's own
   weights ``K``: honest for the dynamic force, which is coloured but broad around the cut-off.
   The estimand is the mass (flow) *seen through the kernel*: flow fluctuations faster than the
   kernel (the simulator's ~0.6 s flow noise) are not resolvable, because the pulse force occupies
   the same band; see docs/estimator.md.
5. Mass conservation against the tray weighing beams (App. A): ``bin + tray`` must stay constant
   while not filling (the falling stream's impact on the tray, ``W (t_f + v_out / g)``, is the
   mass in flight plus the jet thrust ``W v_out`` the load cells miss, thesis 6.2);
   a departure of the *load-cell-only* estimate beyond the tolerance for ``tray_hold_s`` sets
   ``QUALITY_TRAY_MISMATCH``, which also catches a drifting load cell.
6. Tray-aided headline (where a tray is present, ``fuse_tray``): Kalman filter of the
   discharged mass ``D`` and the outflow ``W = D'`` (integrated random walk, diffusion adapted
   by covariance matching, fading-memory reset at a flow step) from the tray readings
   ``r(t) = D(t - t_f) + t_f W + c W^2`` (landed ore + impact of the stream leaving at
   ``v_out = W / (rho_b A_out)``, ``c = 1 / (rho_b A_out g)``), fixed-lag
   Rauch-Tung-Striebel smoother (lag ``tray_smoother_lag_s``, fixed in time); the bin mass is
   ``C - D`` with ``C = z + c W^2 + D`` (the conserved ``bin + tray`` content) weighed as an
   inverse-variance running mean, so quiet periods dominate. Outputs ``fused`` True; the
   load-cell-only values stay available as ``lc_*`` (docs/estimator.md, section 3).

Flow rate is the outflow ``flow_kg_s = -dM/dt`` (positive while discharging; for a bin fed while
it discharges it is the net outflow).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy import signal

from agent.monitor.sosfilt import sosfilt as sosfilt_kernel
from drivers.constants import GRAVITY_M_S2
from drivers.errors import SiloquakeError

STATE_IDLE = 0
STATE_FILLING = 1
STATE_DISCHARGING = 2
STATE_DISCHARGING_FILLING = 3  # gate open while the conveyor feeds
STATE_NAMES = {
    STATE_IDLE: "idle",
    STATE_FILLING: "filling",
    STATE_DISCHARGING: "discharging",
    STATE_DISCHARGING_FILLING: "discharging_filling",
}

QUALITY_OK = 0
QUALITY_TRAY_MISMATCH = 1
QUALITY_NO_TRAY = 2
QUALITY_LOAD_CELL_GAP = 4
QUALITY_NAMES = {
    QUALITY_TRAY_MISMATCH: "tray_mismatch",
    QUALITY_NO_TRAY: "no_tray",
    QUALITY_LOAD_CELL_GAP: "load_cell_gap",
}


class MassConfigError(SiloquakeError, ValueError):
    """Invalid mass-estimator settings or input."""


# --------------------------------------------------------------------------------------------
# Live Kalman filter + state machine (estimator rate)
# --------------------------------------------------------------------------------------------

SETTLE_N = 5  # estimator samples per settle chunk (0.1 s at 50 Hz: one block of estimate_mass)

_R_HAT, _NU2, _REP, _HOLD, _STATE, _CAND, _INIT, _SEG_FLOW, _SEG_N, _FEED = range(10)
_N_STATE = 10


@njit(cache=True)
def _kf_kernel(
    z: np.ndarray,
    dt: float,
    omega_b: float,
    r_floor: float,
    a_r: float,
    clip_sigma: float,
    thr_on: float,
    thr_off: float,
    rel_off: float,
    nsig: float,
    hold_n: int,
    leave_n: int,
    seg_n_max: float,
    has_feed: bool,
    c_thr: float,
    x: np.ndarray,
    p: np.ndarray,
    st: np.ndarray,
    out_m: np.ndarray,
    out_md: np.ndarray,
    out_smd: np.ndarray,
    out_state: np.ndarray,
    out_switch: np.ndarray,
    out_zw: np.ndarray,
    out_feed: np.ndarray,
) -> None:
    """Constant-velocity Kalman filter and state machine over block means ``z`` (kg, NaN =
    missing). ``x`` (2,), ``p`` (2, 2), ``st`` (_N_STATE,) carry the state between calls.
    ``out_switch[n]`` is 1 where the state changed at sample n; ``out_zw`` is ``z`` winsorised
    at ``clip_sigma`` innovation sigmas about the prediction (input of the settled fits);
    ``out_feed`` the feed (kg/s) the state machine assumes (measured while filling, held while
    the gate is open, 0 otherwise).

    Measurement (thesis 6.2, variable-mass mechanics): while the gate is open the load cells
    read the weight less the jet thrust of the outflow ``W v_out = c_thr g W^2`` (Sommerfeld
    term, ``v_out = W / (rho_b A_out)``, ``c_thr = 1 / (rho_b A_out g)``, s^2/kg), so ``z =
    M - c_thr W^2`` with ``W = feed - dM/dt`` the predicted outflow (>= 0); the sample is
    corrected by the predicted thrust before the update (its Jacobian ``2 c_thr W``, ~0.14 s
    at 200 kg/s, is left out of the gain).

    States and their tests are in outflow terms, ``outflow = feed - dM/dt``: idle -> filling /
    discharging when the net rate exceeds ``max(thr_on, nsig sigma)``; filling ->
    discharging_filling (``has_feed``) when the outflow exceeds that or half the feed, else
    filling -> idle when the rate falls below the off threshold; a discharge ends when the
    outflow stays below ``max(thr_off, rel_off x segment mean outflow)`` for ``leave_n``
    samples; every other
    change must hold for ``hold_n`` samples. ``seg_n_max``: memory of the segment means."""
    w4 = omega_b**4
    for n in range(z.shape[0]):
        zn = z[n]
        out_switch[n] = 0
        out_zw[n] = zn
        if st[_INIT] == 0.0:
            if np.isfinite(zn):
                x[0] = zn
                x[1] = 0.0
                p[0, 0] = st[_R_HAT]
                p[0, 1] = 0.0
                p[1, 0] = 0.0
                p[1, 1] = st[_R_HAT] * omega_b * omega_b
                st[_INIT] = 1.0
            out_m[n] = x[0]
            out_md[n] = x[1]
            out_smd[n] = np.sqrt(p[1, 1])
            out_state[n] = st[_STATE]
            out_feed[n] = 0.0
            continue
        r = st[_R_HAT]
        qc = r * dt * w4
        x[0] += dt * x[1]
        p00 = p[0, 0] + 2.0 * dt * p[0, 1] + dt * dt * p[1, 1] + qc * dt**3 / 3.0
        p01 = p[0, 1] + dt * p[1, 1] + qc * dt * dt / 2.0
        p11 = p[1, 1] + qc * dt
        if np.isfinite(zn):
            if st[_STATE] == 2.0 or st[_STATE] == 3.0:
                w_pred = (st[_FEED] if st[_STATE] == 3.0 else 0.0) - x[1]
                if w_pred > 0.0:
                    zn += c_thr * w_pred * w_pred
            nu = zn - x[0]
            s = p00 + r
            st[_R_HAT] = max((1.0 - a_r) * r + a_r * (nu * nu - p00), r_floor)
            lim = clip_sigma * np.sqrt(s)
            if nu > lim:
                nu = lim
            elif nu < -lim:
                nu = -lim
            out_zw[n] = x[0] + nu
            k0 = p00 / s
            k1 = p01 / s
            x[0] += k0 * nu
            x[1] += k1 * nu
            p11 = p11 - k1 * p01
            p01 = p01 - k0 * p01
            p00 = p00 - k0 * p00
        p[0, 0] = p00
        p[0, 1] = p01
        p[1, 0] = p01
        p[1, 1] = p11
        sig_md = np.sqrt(max(p11, 0.0))
        rate = x[1]  # net dM/dt, kg/s (positive: filling)
        cur = st[_STATE]
        if cur == 1.0 and st[_HOLD] == 0.0:
            # gate closed, conveyor on: the feed is the net rate (segment mean, kg/s), held
            # from the moment a change is pending (the gate may be opening)
            st[_FEED] = st[_SEG_FLOW] if st[_SEG_N] > 0.0 else rate
        feed = st[_FEED] if (cur == 1.0 or cur == 3.0) else 0.0
        outflow = feed - rate
        off = max(thr_off, rel_off * st[_SEG_FLOW]) if cur != 0.0 else thr_off
        lim_on = max(thr_on, nsig * sig_md)
        cand = cur
        if cur == 2.0 or cur == 3.0:
            if outflow < off:
                cand = 1.0 if cur == 3.0 else 0.0
            elif cur == 2.0 and rate > lim_on:
                cand = 1.0
        elif cur == 1.0:
            # a bin with a conveyor feed: a fall of the rate below half of the (known) feed
            # is a gate opening (a feed that stops reads the same; docs/estimator.md); without
            # one a filling ends when the rate does
            if has_feed and outflow > min(lim_on, 0.5 * feed):
                cand = 3.0
            elif rate < off:
                cand = 0.0
        else:
            if -rate > lim_on:
                cand = 2.0
            elif rate > lim_on:
                cand = 1.0
        if cand != cur:
            if cand == st[_CAND]:
                st[_HOLD] += 1.0
            else:
                st[_CAND] = cand
                st[_HOLD] = 1.0
            # a discharge ends only once the outflow has stayed below its threshold for
            # leave_n samples (the mass stopped falling), so a pulse that stalls the live rate
            # for a fraction of a second never reads as idle
            leaving = (cur == 2.0 or cur == 3.0) and (cand == 0.0 or cand == 1.0)
            if st[_HOLD] >= (leave_n if leaving else hold_n):
                st[_STATE] = cand
                st[_HOLD] = 0.0
                st[_SEG_N] = 0.0
                out_switch[n] = 1
                st[_SEG_FLOW] = 0.0
        else:
            st[_HOLD] = 0.0
            st[_CAND] = cand
        # running mean of the segment's rate: the feed while filling (signed), else |outflow|
        cur = st[_STATE]
        feed = st[_FEED] if (cur == 1.0 or cur == 3.0) else 0.0
        seg_x = rate if cur == 1.0 else abs(feed - rate)
        st[_SEG_N] += 1.0
        st[_SEG_FLOW] += (seg_x - st[_SEG_FLOW]) / min(st[_SEG_N], seg_n_max)
        # projection onto the state's constraint: outflow >= 0 while the gate is open,
        # dM/dt >= 0 while filling
        hi = 0.0 if cur == 2.0 else (feed if cur == 3.0 else np.inf)
        lo = 0.0 if cur == 1.0 else -np.inf
        target = min(max(x[1], lo), hi)
        if target != x[1] and p[1, 1] > 0.0:
            g = p[0, 1] / p[1, 1]
            x[0] -= g * (x[1] - target)
            x[1] = target
        out_feed[n] = feed
        out_m[n] = x[0]
        out_md[n] = x[1]
        out_smd[n] = sig_md
        out_state[n] = st[_STATE]


# --------------------------------------------------------------------------------------------
# Settled (fixed-lag) local quadratic regression
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _solve3(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """Solve the leading n x n block of a x = b (n <= 3) by Gaussian elimination."""
    m = a[:n, :n].copy()
    v = b[:n].copy()
    for i in range(n):
        piv = m[i, i]
        if abs(piv) < 1e-300:
            piv = 1e-300
        for j in range(i + 1, n):
            f = m[j, i] / piv
            for k in range(i, n):
                m[j, k] -= f * m[i, k]
            v[j] -= f * v[i]
    out = np.zeros(3)
    for i in range(n - 1, -1, -1):
        s = v[i]
        for k in range(i + 1, n):
            s -= m[i, k] * out[k]
        out[i] = s / (m[i, i] if abs(m[i, i]) > 1e-300 else 1e-300)
    return out


@njit(cache=True)
def _quad_form(g: np.ndarray, b: np.ndarray, n: int) -> float:
    """g^T B g over the leading ``n`` entries (variance of a linear combination)."""
    out = 0.0
    for i in range(n):
        for j in range(n):
            out += g[i] * b[i, j] * g[j]
    return out


@njit(cache=True)
def _smooth_kernel(
    z: np.ndarray,
    g0: int,
    j_start: int,
    j_end: int,
    half_n: int,
    dt: float,
    soft_cut: bool,
    seg_pos: np.ndarray,
    seg_state: np.ndarray,
    st: np.ndarray,
    out_m: np.ndarray,
    out_md: np.ndarray,
    out_km2: np.ndarray,
    out_kv2: np.ndarray,
    out_state: np.ndarray,
    out_idle_dm: np.ndarray,
    out_idle_md: np.ndarray,
) -> None:
    """Local weighted quadratic fits centred on global sample indices j in [j_start, j_end).

    ``z`` holds global samples g0 .. g0 + len(z) - 1. Segment i starts at global position
    ``seg_pos[i]`` (float, sample units) with state ``seg_state[i]``; a fit only uses samples of
    the segment of its centre. ``st`` = (running reported mass, start of its segment).
    Outputs: mass, dM/dt, sums of squared mass / slope kernel weights (noise variance), state;
    in idle (order 0) also the departure of a linear fit from it: mass offset and slope, so
    that the sigmas can cover a flow the state machine did not see.
    """
    n_seg = seg_pos.shape[0]
    ata = np.zeros((3, 3))
    atb = np.zeros(3)
    bw = np.zeros((3, 3))
    for j in range(j_start, j_end):
        o = j - j_start
        seg = 0
        for s in range(n_seg):
            if seg_pos[s] <= j:
                seg = s
        lo = j - half_n
        hi = j + half_n
        # a fit does not straddle a change to or from idle (the start or end of a flow is a
        # step of the rate); between filling and discharging-while-filling (the gate opening
        # or closing under a running feed) the rate turns over the gate's ramp and the mass
        # stays smooth, so a fit across it is closer than a one-sided one (soft_cut)
        soft_lo = soft_cut and seg > 0 and seg_state[seg] != 0 and seg_state[seg - 1] != 0
        s_lo = int(np.ceil(seg_pos[seg]))
        if s_lo > lo and not soft_lo:
            lo = s_lo
        if seg + 1 < n_seg:
            soft_hi = soft_cut and seg_state[seg] != 0 and seg_state[seg + 1] != 0
            s_hi = int(np.ceil(seg_pos[seg + 1])) - 1
            if s_hi < hi and not soft_hi:
                hi = s_hi
        if lo < g0:
            lo = g0
        last = g0 + z.shape[0] - 1
        if hi > last:
            hi = last
        ata[:, :] = 0.0
        atb[:] = 0.0
        bw[:, :] = 0.0
        cnt = 0
        for i in range(lo, hi + 1):
            zi = z[i - g0]
            if not np.isfinite(zi):
                continue
            u = (i - j) / (half_n + 1.0)
            w = 1.0 - u * u
            x1 = (i - j) * dt
            x2 = x1 * x1
            xs = (1.0, x1, x2)
            for a in range(3):
                atb[a] += w * xs[a] * zi
                for b in range(3):
                    ata[a, b] += w * xs[a] * xs[b]
                    bw[a, b] += w * w * xs[a] * xs[b]
            cnt += 1
        left = j - lo
        right = hi - j
        order = 2
        if cnt < 5 or min(left, right) < half_n // 4:
            order = 1
        if cnt < 3 or seg_state[seg] == 0:
            order = 0  # idle: the mass is constant by definition
        npar = order + 1
        out_idle_dm[o] = 0.0
        out_idle_md[o] = 0.0
        if cnt == 0:
            out_m[o] = np.nan
            out_md[o] = np.nan
            out_km2[o] = np.nan
            out_kv2[o] = np.nan
            out_state[o] = seg_state[seg]
            continue
        coef = _solve3(ata, atb, npar)
        if npar == 1 and cnt >= 3:
            lin = _solve3(ata, atb, 2)
            out_idle_dm[o] = lin[0] - coef[0]
            out_idle_md[o] = lin[1]
        # kernel weight norms: e^T A^-1 B A^-1 e for e = e0 (mass) and e1 (slope)
        e0 = np.zeros(3)
        e0[0] = 1.0
        km2 = _quad_form(_solve3(ata, e0, npar), bw, npar)
        kv2 = np.inf
        nv = max(npar, 2)  # idle: slope sigma of a linear fit, the flow itself is reported 0
        if cnt >= 3:
            e1 = np.zeros(3)
            e1[1] = 1.0
            kv2 = _quad_form(_solve3(ata, e1, nv), bw, nv)
        m = coef[0]
        md = coef[1] if npar > 1 else 0.0
        state = seg_state[seg]
        if state == 2:
            if md > 0.0:
                md = 0.0
            if st[1] == seg_pos[seg] and m > st[0]:
                m = st[0]
        elif state == 1:
            if md < 0.0:
                md = 0.0
            if st[1] == seg_pos[seg] and m < st[0]:
                m = st[0]
        st[0] = m
        st[1] = seg_pos[seg]
        out_m[o] = m
        out_md[o] = md
        out_km2[o] = km2
        out_kv2[o] = kv2
        out_state[o] = state


def _refine_transition(
    z: np.ndarray,
    t_detect_idx: int,
    g0: int,
    search_n: int,
    min_pos: float,
    flat_side: int,
) -> float:
    """Change-point (global sample units) of a detected state transition.

    Least-squares fit of a continuous hinge ``z = a + b1 d_- + b2 d_+`` (``d = i - p``) to the
    samples in ``[t_detect - search_n, t_detect]``, minimised over the candidate ``p``. The idle
    side of the hinge has no slope: ``flat_side`` = -1 (left idle: start of a discharge or
    filling), +1 (right idle: end), 0 (no idle side)."""
    i1 = t_detect_idx - g0 + 1
    i0 = max(0, i1 - search_n, int(np.ceil(min_pos)) - g0 + 1)
    seg = z[i0:i1]
    good = np.isfinite(seg)
    if good.sum() < 10:
        return float(t_detect_idx)
    idx = np.arange(i0, i1, dtype=float)[good] + g0
    zz = seg[good]
    cands = idx[2:-2]
    d = idx[None, :] - cands[:, None]
    cols = [np.ones_like(d)]
    if flat_side != -1:
        cols.append(np.minimum(d, 0.0))
    if flat_side != 1:
        cols.append(np.maximum(d, 0.0))
    x = np.stack(cols, axis=-1)  # (candidates, samples, parameters)
    ata = np.einsum("cni,cnj->cij", x, x)
    atb = np.einsum("cni,n->ci", x, zz)
    ata += np.eye(x.shape[-1])[None] * 1e-9 * np.trace(ata, axis1=1, axis2=2)[:, None, None]
    try:
        coef = np.linalg.solve(ata, atb[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return float(t_detect_idx)
    sse = ((np.einsum("cni,ci->cn", x, coef) - zz[None, :]) ** 2).sum(1)
    k = int(np.argmin(sse))
    return float(cands[k]) if np.isfinite(sse[k]) else float(t_detect_idx)


def _interior_kernels(half_n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Weights of the untruncated Epanechnikov local quadratic fit: mass and slope (1/s)."""
    i = np.arange(-half_n, half_n + 1)
    u = i / (half_n + 1.0)
    w = 1.0 - u * u
    x = i * dt
    xm = np.vander(x, 3, increasing=True)
    a = np.linalg.solve(xm.T @ (w[:, None] * xm), (xm * w[:, None]).T)
    return a[0], a[1]


# --------------------------------------------------------------------------------------------
# Tray cross-check kernel (tray rate)
# --------------------------------------------------------------------------------------------

_T_REF, _T_HAVE_REF, _T_PREV_TRAY, _T_HOLD, _T_FLAG = range(5)


@njit(cache=True)
def _tray_kernel(
    tray: np.ndarray,
    bin_m: np.ndarray,
    bin_sigma: np.ndarray,
    flow: np.ndarray,
    state: np.ndarray,
    fall_time_s: float,
    c_thr: float,
    tol_kg: float,
    reset_drop_kg: float,
    hold_n: int,
    st: np.ndarray,
    out_balance: np.ndarray,
    out_flag: np.ndarray,
) -> None:
    """Mass balance ``bin + tray`` against its reference, per tray sample.

    The tray reading includes the impact of the falling stream, ``W (t_f + v_out / g)``: ``W t_f``
    equals the mass in flight, the rest ``c_thr W^2`` (``c_thr = 1 / (rho_b A_out g)``, the
    stream's momentum at the outlet) is the counterpart of the jet thrust the bin estimate has
    already added back, so it is taken off here (``flow``: the load-cell-only outflow); the
    tolerance still grows by ``W t_f`` to cover flow changes during the fall and 3 sigma of the
    bin estimate."""
    for j in range(tray.shape[0]):
        tj = tray[j]
        if not (np.isfinite(tj) and np.isfinite(bin_m[j])):
            out_balance[j] = np.nan
            out_flag[j] = st[_T_FLAG]
            continue
        in_flight = abs(flow[j]) * fall_time_s
        w_out = max(flow[j], 0.0)
        b = bin_m[j] + tj - c_thr * w_out * w_out
        out_balance[j] = b
        emptied = st[_T_HAVE_REF] > 0.0 and tj < st[_T_PREV_TRAY] - reset_drop_kg
        st[_T_PREV_TRAY] = tj
        if state[j] == 1 or emptied:  # filling or tray emptied: start a new reference
            st[_T_HAVE_REF] = 0.0
            st[_T_HOLD] = 0.0
            st[_T_FLAG] = 0.0
            out_flag[j] = 0.0
            continue
        if st[_T_HAVE_REF] == 0.0:
            st[_T_REF] = b
            st[_T_HAVE_REF] = 1.0
        tol = tol_kg + in_flight + 3.0 * bin_sigma[j]
        if abs(b - st[_T_REF]) > tol:
            st[_T_HOLD] += 1.0
            if st[_T_HOLD] >= hold_n:
                st[_T_FLAG] = 1.0
        else:
            st[_T_HOLD] = 0.0
            st[_T_FLAG] = 0.0
        out_flag[j] = st[_T_FLAG]


# --------------------------------------------------------------------------------------------
# Tray-aided flow: Kalman filter + fixed-lag Rauch-Tung-Striebel smoother (tray rate + nodes)
# --------------------------------------------------------------------------------------------

# forward state: init, D, W, P00, P01, P11, t_prev, q scale, previous reading, epoch
_F_INIT, _F_D, _F_W, _F_P00, _F_P01, _F_P11, _F_T, _F_SCALE, _F_RPREV, _F_EPOCH = range(10)
_N_FUSE = 10
# parameters: fall height (m), R, relative diffusion, diffusion floor, reset drop, clip, adapt
# gain, scale min, scale max, initial flow variance, thrust coefficient 1 / (rho_b A_out g)
(_FP_H, _FP_R, _FP_QREL, _FP_QFLOOR, _FP_DROP, _FP_CLIP, _FP_GAIN, _FP_SMIN, _FP_SMAX, _FP_PW0,
 _FP_CQ) = range(11)  # fmt: skip


@njit(cache=True)
def _fuse_forward(
    tn: np.ndarray,
    meas: np.ndarray,
    tfn: np.ndarray,
    prm: np.ndarray,
    fs: np.ndarray,
    out_x: np.ndarray,
    out_p: np.ndarray,
    out_xp: np.ndarray,
    out_pp: np.ndarray,
    out_epoch: np.ndarray,
) -> None:
    """Kalman filter of the discharged mass ``D`` (kg) and the outflow ``W = D'`` (kg/s) from
    the tray beams, on the time-ordered nodes ``tn`` (s): tray samples (``meas`` finite) placed
    at their landing-source time ``t - t_f``, and output nodes (``meas`` NaN, prediction only).

    Model: ``D' = W``, ``W' = `` white noise of intensity ``q = s (q_rel W^2 + q_floor)``
    (kg^2/s^3; integrated random walk, Bar-Shalom et al. 2001, 6.2.2), ``s`` adapted by
    covariance matching of the normalised innovations (Mehra 1972) within [s_min, s_max].
    Measurement (tray reading at ``t``, placed at its source time ``t - t_f``, ``t_f = tfn[i]``):
    ``r = D + t_f W + c W^2`` (``c = 1 / (rho_b A_out g)``, noise ``R``): the stream leaves the
    outlet at ``v_out = W / (rho_b A_out)``, lands after ``t_f = (sqrt(v_out^2 + 2 g h) -
    v_out) / g`` and hits at ``v_out + g t_f``, so the beams read the landed ore plus the
    impact ``W (t_f + v_out / g)`` (docs/estimator.md section 3). ``t_f`` comes from the
    outflow the tray showed before the sample (it sets where the node sits); the rest is linearised
    (extended Kalman filter) as ``H = [1, t_f + 2 c W]``. ``tfn`` is ignored at output nodes.
    A drop of the reading by more than ``reset_drop`` (tray emptied) restarts the filter and
    the epoch. Outputs per node: filtered and predicted state (n, 2) and covariance (n, 3) as
    (P00, P01, P11); ``out_epoch`` -1 before the first tray sample."""
    rr = prm[_FP_R]
    cq = prm[_FP_CQ]
    for i in range(tn.shape[0]):
        r = meas[i]
        tf = tfn[i]
        is_m = np.isfinite(r)
        if is_m and fs[_F_INIT] > 0.0 and r < fs[_F_RPREV] - prm[_FP_DROP]:
            fs[_F_INIT] = 0.0
            fs[_F_EPOCH] += 1.0
        if fs[_F_INIT] == 0.0:
            if is_m:
                fs[_F_INIT] = 1.0
                fs[_F_D] = r
                fs[_F_W] = 0.0
                fs[_F_P00] = rr
                fs[_F_P01] = 0.0
                fs[_F_P11] = prm[_FP_PW0]
                fs[_F_T] = tn[i]
                fs[_F_RPREV] = r
                fs[_F_SCALE] = 1.0
                out_epoch[i] = fs[_F_EPOCH]
            else:
                out_epoch[i] = -1.0
            out_x[i, 0] = fs[_F_D]
            out_x[i, 1] = fs[_F_W]
            out_p[i, 0] = fs[_F_P00]
            out_p[i, 1] = fs[_F_P01]
            out_p[i, 2] = fs[_F_P11]
            out_xp[i, 0] = fs[_F_D]
            out_xp[i, 1] = fs[_F_W]
            out_pp[i, 0] = fs[_F_P00]
            out_pp[i, 1] = fs[_F_P01]
            out_pp[i, 2] = fs[_F_P11]
            continue
        dt = max(tn[i] - fs[_F_T], 0.0)
        fs[_F_T] = tn[i]
        w = fs[_F_W]
        q = fs[_F_SCALE] * (prm[_FP_QREL] * w * w + prm[_FP_QFLOOR])
        d = fs[_F_D] + dt * w
        a00 = fs[_F_P00] + 2.0 * dt * fs[_F_P01] + dt * dt * fs[_F_P11]
        a01 = fs[_F_P01] + dt * fs[_F_P11]
        a11 = fs[_F_P11]
        p00 = a00 + q * dt**3 / 3.0
        p01 = a01 + q * dt * dt / 2.0
        p11 = a11 + q * dt
        e2 = 0.0
        wp = max(w, 0.0)
        hk = tf + 2.0 * cq * wp  # dr/dW
        r_pred = d + tf * w + cq * wp * wp
        if is_m:
            nu = r - r_pred
            s = p00 + 2.0 * hk * p01 + hk * hk * p11 + rr
            e2 = nu * nu / s
            thr = prm[_FP_CLIP] ** 2
            if e2 > thr and dt > 0.0:
                # manoeuvre (gate opening, bin running empty, surge): the flow changed more
                # than the random walk allows; raise this step's process noise so that the
                # innovation is plausible at the threshold (fading-memory reset)
                hq = dt**3 / 3.0 + hk * dt * dt + hk * hk * dt
                q_need = (nu * nu / thr - (a00 + 2.0 * hk * a01 + hk * hk * a11 + rr)) / hq
                if q_need > q:
                    q = q_need
                    p00 = a00 + q * dt**3 / 3.0
                    p01 = a01 + q * dt * dt / 2.0
                    p11 = a11 + q * dt
        out_xp[i, 0] = d
        out_xp[i, 1] = w
        out_pp[i, 0] = p00
        out_pp[i, 1] = p01
        out_pp[i, 2] = p11
        if is_m:
            # H = [1, hk]
            hp0 = p00 + hk * p01
            hp1 = p01 + hk * p11
            s = hp0 + hk * hp1 + rr
            nu = r - r_pred
            g = prm[_FP_GAIN]
            sc = fs[_F_SCALE] * (1.0 + g * (min(e2, 25.0) - 1.0))
            fs[_F_SCALE] = min(max(sc, prm[_FP_SMIN]), prm[_FP_SMAX])
            lim = prm[_FP_CLIP] * np.sqrt(s)
            if nu > lim:
                nu = lim
            elif nu < -lim:
                nu = -lim
            k0 = hp0 / s
            k1 = hp1 / s
            d += k0 * nu
            w += k1 * nu
            p00 -= k0 * hp0
            p01 -= k0 * hp1
            p11 -= k1 * hp1
            fs[_F_RPREV] = r
        fs[_F_D] = d
        fs[_F_W] = w
        fs[_F_P00] = p00
        fs[_F_P01] = p01
        fs[_F_P11] = p11
        out_x[i, 0] = d
        out_x[i, 1] = w
        out_p[i, 0] = p00
        out_p[i, 1] = p01
        out_p[i, 2] = p11
        out_epoch[i] = fs[_F_EPOCH]


@njit(cache=True)
def _rts_step(
    dt: float, x: np.ndarray, p: np.ndarray, xp1: np.ndarray, pp1: np.ndarray,
    xs1: np.ndarray, ps1: np.ndarray, xs: np.ndarray, ps: np.ndarray,
) -> bool:  # fmt: skip
    """One Rauch-Tung-Striebel backward step for F = [[1, dt], [0, 1]] (covariances packed as
    (P00, P01, P11)); False if the predicted covariance is singular."""
    a00, a01, a11 = p[0], p[1], p[2]
    m00 = a00 + dt * a01  # P F^T
    m01 = a01
    m10 = a01 + dt * a11
    m11 = a11
    b00, b01, b11 = pp1[0], pp1[1], pp1[2]
    det = b00 * b11 - b01 * b01
    if not det > 0.0:
        return False
    i00, i01, i11 = b11 / det, -b01 / det, b00 / det
    c00 = m00 * i00 + m01 * i01
    c01 = m00 * i01 + m01 * i11
    c10 = m10 * i00 + m11 * i01
    c11 = m10 * i01 + m11 * i11
    e0 = xs1[0] - xp1[0]
    e1 = xs1[1] - xp1[1]
    xs[0] = x[0] + c00 * e0 + c01 * e1
    xs[1] = x[1] + c10 * e0 + c11 * e1
    d00 = ps1[0] - b00
    d01 = ps1[1] - b01
    d11 = ps1[2] - b11
    t00 = c00 * d00 + c01 * d01
    t01 = c00 * d01 + c01 * d11
    t10 = c10 * d00 + c11 * d01
    t11 = c10 * d01 + c11 * d11
    ps[0] = a00 + t00 * c00 + t01 * c01
    ps[1] = a01 + t00 * c10 + t01 * c11
    ps[2] = a11 + t10 * c10 + t11 * c11
    return True


@njit(cache=True)
def _fuse_fixed_lag(
    tn: np.ndarray,
    x: np.ndarray,
    p: np.ndarray,
    xp: np.ndarray,
    pp: np.ndarray,
    epoch: np.ndarray,
    nodes: np.ndarray,
    lag_s: float,
    out_xs: np.ndarray,
    out_ps: np.ndarray,
) -> None:
    """Fixed-lag Rauch-Tung-Striebel smoother (Rauch, Tung & Striebel 1965, AIAA J. 3, 1445):
    the state at node ``nodes[k]`` given every tray sample up to ``lag_s`` after it (or up to
    the newest node if fewer have arrived): a backward pass from that end node down to the
    requested one. Because the lag is fixed in time, the result does not depend on how the data
    were cut into blocks. The pass does not cross a filter restart (epoch change)."""
    n = tn.shape[0]
    xs = np.empty(2)
    ps = np.empty(3)
    xs1 = np.empty(2)
    ps1 = np.empty(3)
    e = 0
    for k in range(nodes.shape[0]):
        ni = nodes[k]
        if e < ni:
            e = ni
        while e + 1 < n and tn[e + 1] <= tn[ni] + lag_s:
            e += 1
        xs1[:] = x[e, :]
        ps1[:] = p[e, :]
        for i in range(e - 1, ni - 1, -1):
            if epoch[i] < 0.0 or epoch[i + 1] != epoch[i]:
                xs1[:] = x[i, :]
                ps1[:] = p[i, :]
                continue
            if _rts_step(tn[i + 1] - tn[i], x[i], p[i], xp[i + 1], pp[i + 1], xs1, ps1, xs, ps):
                xs1[:] = xs
                ps1[:] = ps
            else:
                xs1[:] = x[i, :]
                ps1[:] = p[i, :]
        out_xs[k, :] = xs1
        out_ps[k, :] = ps1


@njit(cache=True)
def _fuse_output_kernel(
    z: np.ndarray,
    xs: np.ndarray,
    ps: np.ndarray,
    epoch: np.ndarray,
    hw: int,
    off: int,
    state: np.ndarray,
    lam: float,
    var_floor: float,
    calib2: float,
    c_thr: float,
    cst: np.ndarray,
    out_m: np.ndarray,
    out_sm: np.ndarray,
    out_f: np.ndarray,
    out_sf: np.ndarray,
    out_ok: np.ndarray,
) -> None:
    """Tray-aided mass and flow at the outputs ``j`` = 0 .. len(state) - 1, which are the
    samples ``off + j`` of ``z`` (load-cell mass, kg) and of the smoothed tray states ``xs``
    (D, W), ``ps`` (P00, P01, P11), ``epoch`` (-1: no tray yet).

    ``b = z + c_thr W^2 + D`` is the constant ``bin + tray`` content ``C`` (``c_thr W^2``: the
    jet thrust the load cells miss, with the smoothed tray outflow ``W``); its running
    inverse-variance weighted mean (weights ``1 / var`` from the centred local variance of ``b``
    over +-hw samples: quiet idle periods dominate, pulse-laden discharge samples count little;
    exponential forgetting ``lam`` per sample; restarted while filling and when the tray epoch
    changes) gives the mass ``C - D``, its variance ``hw / sum(w)`` (pulse noise correlated over
    ~hw samples) + ``P_DD`` + ``calib2`` + the excess of ``(mean_local(b) - C)^2`` over twice
    the local variance (a departure from conservation in a quiet period). Mass >= 0,
    non-increasing within a discharge and non-decreasing within a filling (thesis 6.3 step 2,
    per segment); flow 0 in idle and >= 0 in a discharge. ``cst`` = (sum w, sum w b, epoch,
    previous mass, previous state)."""
    nb = z.shape[0]
    for j in range(state.shape[0]):
        i = off + j
        out_ok[j] = False
        out_m[j] = np.nan
        out_sm[j] = np.nan
        out_f[j] = np.nan
        out_sf[j] = np.nan
        if i < 0 or i >= nb:
            cst[4] = -1.0
            continue
        # local variance of b around i
        cnt = 0
        s1 = 0.0
        s2 = 0.0
        for k in range(max(0, i - hw), min(nb, i + hw + 1)):
            if epoch[k] >= 0.0 and np.isfinite(z[k]):
                wk = max(xs[k, 1], 0.0)
                bk = z[k] + c_thr * wk * wk + xs[k, 0]
                cnt += 1
                s1 += bk
                s2 += bk * bk
        var = np.nan
        mu = np.nan
        if cnt > hw:
            mu = s1 / cnt
            var = max(s2 / cnt - mu * mu, var_floor)
        st = state[j]
        ep = epoch[i]
        if st == 1 or ep < 0.0 or ep != cst[2]:
            cst[0] = 0.0
            cst[1] = 0.0
            cst[2] = ep
        wk = max(xs[i, 1], 0.0)
        b = z[i] + c_thr * wk * wk + xs[i, 0]
        if st != 1 and ep >= 0.0 and np.isfinite(b) and np.isfinite(var):
            w = 1.0 / var
            cst[0] = lam * cst[0] + w
            cst[1] = lam * cst[1] + w * b
        else:
            cst[0] *= lam
            cst[1] *= lam
        if st == 1 or ep < 0.0 or not cst[0] > 0.0:
            cst[4] = -1.0
            continue
        m = max(cst[1] / cst[0] - xs[i, 0], 0.0)
        if st == cst[4]:
            if st == 2 and m > cst[3]:
                m = cst[3]
        cst[3] = m
        cst[4] = st
        out_ok[j] = True
        out_m[j] = m
        # consistency of C with the local mean of b: in quiet periods that mean is sharp, so a
        # departure (a load cell or the tray drifting, not yet flagged) widens the sigma; the
        # local mean of pulse-laden samples scatters by ~sqrt(var / 2), which is not counted
        dev2 = 0.0
        if np.isfinite(mu):
            dev = mu - cst[1] / cst[0]
            dev2 = max(dev * dev - 2.0 * var, 0.0)
        out_sm[j] = np.sqrt(hw / cst[0] + ps[i, 0] + calib2 + dev2)
        w_i = xs[i, 1]
        if st == 0:
            w_i = 0.0
        elif st == 2 and w_i < 0.0:
            w_i = 0.0
        out_f[j] = w_i
        out_sf[j] = np.sqrt(max(ps[i, 2], 0.0))


# --------------------------------------------------------------------------------------------
# Configuration and outputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MassConfig:
    """Settings (SI units); ``capacity_kg`` scales the default thresholds and tolerances.

    tare_kg : load-cell reading with the bin empty (stationary mass), kg; ``None``: calibrate as
        the mean of the first ``tare_calibration_s`` of data, which must be an empty-bin period.
    est_rate_hz : rate of the estimates (block means of the load-cell sum), Hz.
    smooth_half_width_s : half-width of the settled local-quadratic fits, s. It sets the
        averaging of the flow (about 0.6 of it is the effective averaging time).
    settle_margin_s : extra delay of the settled outputs, s, so that a state change is detected
        (and the fits cut at it) before the outputs next to it are final. Latency of the
        settled outputs = ``smooth_half_width_s + settle_margin_s``.
    live_bandwidth_hz : bandwidth of the live Kalman filter, Hz.
    start_fit_s : the live filter starts from a straight line fitted to its first this-many
        seconds of samples (mass, rate and noise level), s; the live outputs begin that much
        later. A monitor may start mid-discharge (an agent started, or restarted after a
        stream break): started from one sample and a zero rate instead, it read a pulse
        trough as a filling and held the mass flat for seconds (docs/estimator.md).
    noise_floor_kg : floor of the noise standard deviation at the estimator rate, kg.
    noise_time_s : time constant of the running noise statistics, s.
    clip_sigma : innovations of the live filter beyond this many sigma are winsorised.
    flow_on_kg_s / flow_off_kg_s : rate thresholds to enter / leave a state (defaults 1/160
        and 1/320 of ``rated_outflow_kg_s``; 2e-4 and 1e-4 of capacity per second on the model
        bin); leaving also happens below ``flow_off_relative`` of the segment's mean outflow.
    significance : the live rate must exceed this many of its sigmas to enter a state.
    hold_s : a new state must persist this long (s).
    has_feed : the bin has a conveyor feed: a filling whose rate falls below half of its
        feed is a gate opening (discharging while filling); without, a filling ends in idle.
    soft_cut : let the settled fits run across a change between filling and
        discharging-while-filling (the mass stays smooth over the gate's ramp; the one-sided
        fits next to a hard cut there were up to 0.5 % of capacity off on the 2000 t TLO).
    leave_hold_s : a discharge ends only after its outflow stayed below the off threshold this
        long (s): the mass-rate hysteresis that keeps a pulse-stalled rate from reading idle.
    rated_outflow_kg_s : the bin's flow scale (typical outflow with the gate fully open), kg/s;
        default ``capacity / 31.25 s`` (80 kg/s for the 2.5 t model: 2 t in 25 s at 400 mm).
        The default rate thresholds are 1/160 (on) and 1/320 (off) of it.
    expect_tray : False for a bin without tray beams (full-scale TLO): no ``QUALITY_NO_TRAY``.
    unresolved_flow_relative : 1-sigma of the flow's own fluctuation faster than the settled
        fit (thesis 5.2: the flow varies within a run), as a fraction of the outflow; added to
        the load-cell-only flow sigmas while the gate is open, so they cover the raw flow.
    feed_sigma_relative : assumed steadiness of the conveyor feed while the gate is open (the
        feed is measured while the gate is closed and held): 1-sigma fraction of the feed.
    transition_search_s : how far back a detected transition is looked for (s).
    calibration_sigma_kg : systematic 1-sigma of the mass (load-cell zero and gain), added to
        the noise term; default 1e-3 of capacity.
    bulk_density_kg_m3 : bulk density of the ore at the outlet, kg/m^3 (default 2480, thesis
        ch. 7 for 0-2 % moisture and the simulator's ore; the DEM of ch. 8 used 2334).
    outlet_diameter_m : diameter of the outlet opening, m (default 0.4, the model bin's
        fastest opening; 0.2-0.4 on the model, 1.5 on the full-scale TLO). With the density it
        gives the stream's exit speed ``v_out = W / (rho_b A_out)``: the load cells read the
        weight less the jet thrust ``W v_out`` (thesis 6.2, Sommerfeld term), and the tray the
        impact ``W (t_f + v_out / g)`` (docs/estimator.md, section 3).
    tray_tolerance_kg : allowed mass-balance departure (default 2 % of capacity), kg.
    fall_height_m : outlet to the tray's surface, m (default 0.6, the model bin); its fall time
        from rest ``sqrt(2 h / g)`` places the tray samples and widens the tolerance by
        ``flow * fall_time``.
    tray_hold_s : a departure must persist this long to be flagged (s).
    fuse_tray : use the tray beams, where present, for the reported mass and flow (tray-aided
        Kalman/RTS smoother, mass conservation with the fall delay); the tray cross-check
        always uses the load-cell-only estimate (``lc_*`` outputs), so it stays independent.
    tray_noise_kg : 1-sigma noise of one tray reading, kg (beams + display division).
    flow_diffusion_per_s : relative intensity of the flow's random walk, 1/s: the flow
        derivative is white noise of intensity ``q = d W^2 + q_floor`` (kg^2/s^3); ``2 rel^2 /
        tau`` for a flow fluctuating by ``rel`` on a time scale ``tau``. Adapted online by
        covariance matching within x0.1 .. x100.
    flow_diffusion_floor : ``q_floor`` (kg^2/s^3), default 2e-4 of capacity.
    offset_memory_s : forgetting time of the ``bin + tray`` content estimate, s.
    tray_smoother_lag_s : lag of the fixed-lag tray smoother, s (tray samples up to this long
        after an output time are used; must stay below ``latency_s - fall_time_s - 0.5``).
    """

    capacity_kg: float
    tare_kg: float | None = None
    tare_calibration_s: float = 2.0
    est_rate_hz: float = 50.0
    smooth_half_width_s: float = 2.5
    settle_margin_s: float = 1.0
    live_bandwidth_hz: float = 0.3
    start_fit_s: float = 1.0
    noise_floor_kg: float | None = None
    noise_time_s: float = 10.0
    clip_sigma: float = 3.0
    flow_on_kg_s: float | None = None
    flow_off_kg_s: float | None = None
    flow_off_relative: float = 0.25
    significance: float = 3.0
    hold_s: float = 0.3
    leave_hold_s: float = 0.9
    has_feed: bool = False
    soft_cut: bool = True
    rated_outflow_kg_s: float | None = None
    feed_sigma_relative: float = 0.03
    unresolved_flow_relative: float = 0.10
    expect_tray: bool = True
    transition_search_s: float = 4.0
    calibration_sigma_kg: float | None = None
    tray_tolerance_kg: float | None = None
    bulk_density_kg_m3: float = 2480.0
    outlet_diameter_m: float = 0.4
    fall_height_m: float = 0.6
    tray_hold_s: float = 1.0
    gravity_m_s2: float = GRAVITY_M_S2
    fuse_tray: bool = True
    tray_noise_kg: float = 0.25
    flow_diffusion_per_s: float = 0.05
    flow_diffusion_floor: float | None = None
    offset_memory_s: float = 120.0
    tray_smoother_lag_s: float = 2.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.capacity_kg) and self.capacity_kg > 0):
            raise MassConfigError(f"capacity_kg must be positive, got {self.capacity_kg}")
        if self.tare_kg is not None and not (np.isfinite(self.tare_kg) and self.tare_kg >= 0):
            raise MassConfigError(f"tare_kg must be >= 0, got {self.tare_kg}")
        for name in ("est_rate_hz", "smooth_half_width_s", "live_bandwidth_hz", "noise_time_s",
                     "clip_sigma", "hold_s", "tare_calibration_s", "gravity_m_s2",
                     "transition_search_s", "tray_hold_s", "tray_noise_kg", "leave_hold_s",
                     "flow_diffusion_per_s", "offset_memory_s", "fall_height_m",
                     "tray_smoother_lag_s", "bulk_density_kg_m3", "outlet_diameter_m",
                     "start_fit_s"):  # fmt: skip
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise MassConfigError(f"{name} must be positive, got {val}")
        w = self.rated_outflow_kg_s
        if w is not None and not (np.isfinite(w) and w > 0):
            raise MassConfigError(f"rated_outflow_kg_s must be positive, got {w}")

    @classmethod
    def for_bin(
        cls,
        capacity_kg: float,
        tare_kg: float | None,
        *,
        rated_outflow_kg_s: float | None = None,
        reference_capacity_kg: float = 2500.0,
        **kw: float,
    ) -> MassConfig:
        """Settings that follow from the bin's description (docs/estimator.md, "Settings from
        the bin"): every time constant of the defaults (those of the 1:10 model bin, 2.5 t)
        times the Froude time scale ``(capacity / 2.5 t)^(1/6)`` (a bin ``L`` times larger holds
        ``L^3`` the ore, and gravity-driven flow, its pulses and the structure's quasi-static
        response scale their times by ``sqrt(L)``); the live filter's bandwidth divided by its
        3/2 power (its rate noise must stay the same fraction of the flow scale);
        rate thresholds from the flow scale ``rated_outflow_kg_s``. The model bin is the
        instance with factor 1, the 2000 t TLO the one with factor 3.05. Keywords override."""
        if not (np.isfinite(capacity_kg) and capacity_kg > 0):
            raise MassConfigError(f"capacity_kg must be positive, got {capacity_kg}")
        f = (capacity_kg / reference_capacity_kg) ** (1.0 / 6.0)
        base = cls(capacity_kg=capacity_kg)
        derived = dict(
            smooth_half_width_s=base.smooth_half_width_s * f,
            settle_margin_s=base.settle_margin_s * f,
            live_bandwidth_hz=base.live_bandwidth_hz / f**1.5,
            hold_s=base.hold_s * f,
            start_fit_s=base.start_fit_s * f,
            leave_hold_s=base.leave_hold_s * f,
            transition_search_s=base.transition_search_s * f,
            noise_time_s=base.noise_time_s * f,
            rated_outflow_kg_s=rated_outflow_kg_s,
        )
        derived.update(kw)
        return cls(capacity_kg=capacity_kg, tare_kg=tare_kg, **derived)

    @classmethod
    def full_scale(cls, capacity_kg: float, tare_kg: float | None, **kw: float) -> MassConfig:
        """A 2000 t-class TLO (thesis Table 6-5): :meth:`for_bin` with its flow scale, 2 t/s
        (a 100 t wagon in the 50 s of Table 6-5), and a conveyor feed. Keywords override."""
        kw.setdefault("rated_outflow_kg_s", 2000.0 * capacity_kg / 2.0e6)
        kw.setdefault("has_feed", True)
        kw.setdefault("outlet_diameter_m", 1.5)
        kw.setdefault("fall_height_m", 2.5)
        return cls.for_bin(capacity_kg, tare_kg, **kw)

    @property
    def fall_time_s(self) -> float:
        """Fall time (s) of ore leaving the outlet at rest: ``sqrt(2 h / g)``."""
        return float(np.sqrt(2.0 * self.fall_height_m / self.gravity_m_s2))

    def fall_time_at_s(self, outflow_kg_s: np.ndarray) -> np.ndarray:
        """Fall time (s) to the tray of a stream leaving the outlet at ``v_out = W / (rho_b
        A_out)`` (``outflow_kg_s`` W, any shape): ``(sqrt(v_out^2 + 2 g h) - v_out) / g``."""
        g = self.gravity_m_s2
        v = np.asarray(outflow_kg_s, dtype=np.float64) * self.thrust_coefficient_s2_per_kg * g
        return (np.sqrt(v * v + 2.0 * g * self.fall_height_m) - v) / g

    @property
    def thrust_coefficient_s2_per_kg(self) -> float:
        """``1 / (rho_b A_out g)`` (s^2/kg): the jet thrust of an outflow ``W`` (kg/s) is
        ``W v_out = c g W^2`` (N), i.e. ``c W^2`` kg on the load cells."""
        area = np.pi * self.outlet_diameter_m**2 / 4.0
        return float(1.0 / (self.bulk_density_kg_m3 * area * self.gravity_m_s2))

    @property
    def flow_scale(self) -> float:
        """Rated outflow, kg/s (the flow scale of the thresholds)."""
        if self.rated_outflow_kg_s is not None:
            return self.rated_outflow_kg_s
        return self.capacity_kg / 31.25

    @property
    def flow_on(self) -> float:
        return self.flow_on_kg_s if self.flow_on_kg_s is not None else self.flow_scale / 160.0

    @property
    def flow_off(self) -> float:
        return self.flow_off_kg_s if self.flow_off_kg_s is not None else self.flow_scale / 320.0

    @property
    def noise_floor(self) -> float:
        return self.noise_floor_kg if self.noise_floor_kg is not None else 1e-5 * self.capacity_kg

    @property
    def calibration_sigma(self) -> float:
        if self.calibration_sigma_kg is not None:
            return self.calibration_sigma_kg
        return 1e-3 * self.capacity_kg

    @property
    def diffusion_floor(self) -> float:
        if self.flow_diffusion_floor is not None:
            return self.flow_diffusion_floor
        return 2e-4 * self.capacity_kg

    @property
    def tray_tolerance(self) -> float:
        if self.tray_tolerance_kg is not None:
            return self.tray_tolerance_kg
        return 0.02 * self.capacity_kg


_ARRAYS_SETTLED = ("time_s", "ore_mass_kg", "ore_mass_sigma_kg", "flow_kg_s", "flow_sigma_kg_s",
                   "state", "quality")  # fmt: skip
_ARRAYS_LIVE = ("live_time_s", "live_ore_mass_kg", "live_flow_kg_s", "live_flow_sigma_kg_s",
                "live_state", "observed_mass_kg")  # fmt: skip
_ARRAYS_TRAY = ("tray_time_s", "tray_balance_kg", "tray_flag")


@dataclass
class MassBlock:
    """Outputs completed by one update.

    Settled (fixed lag, :attr:`MassEstimator.latency_s`): ``time_s`` (s) with ore mass (kg),
    its 1-sigma, outflow (kg/s), its 1-sigma, ``state`` (uint8 STATE_*), ``quality`` (uint8
    QUALITY_* bits).
    Live (causal): ``live_*`` at ``live_time_s``; ``observed_mass_kg`` are the block means of
    ``sum / g - tare``. Tray check: balance ``bin + tray`` (kg) and mismatch flag per tray sample.
    Where ``fused`` is True the settled mass and flow are tray-aided; ``lc_*`` are always the
    load-cell-only settled estimates (same times), which the tray cross-check uses.
    ``flow_kg_s`` is the net outflow ``-dM/dt``; ``outflow_kg_s`` and ``feed_kg_s`` (with their
    1-sigma) split it where the states tell them apart: the feed is measured while the gate is
    closed and assumed to go on unchanged while the gate is open (docs/estimator.md).
    """

    time_s: np.ndarray
    ore_mass_kg: np.ndarray
    ore_mass_sigma_kg: np.ndarray
    flow_kg_s: np.ndarray
    flow_sigma_kg_s: np.ndarray
    state: np.ndarray
    quality: np.ndarray
    live_time_s: np.ndarray
    live_ore_mass_kg: np.ndarray
    live_flow_kg_s: np.ndarray
    live_flow_sigma_kg_s: np.ndarray
    live_state: np.ndarray
    observed_mass_kg: np.ndarray
    tray_time_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    tray_balance_kg: np.ndarray = field(default_factory=lambda: np.empty(0))
    tray_flag: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=bool))
    lc_ore_mass_kg: np.ndarray = field(default_factory=lambda: np.empty(0))
    lc_ore_mass_sigma_kg: np.ndarray = field(default_factory=lambda: np.empty(0))
    lc_flow_kg_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    lc_flow_sigma_kg_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    fused: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=bool))
    outflow_kg_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    outflow_sigma_kg_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    feed_kg_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    feed_sigma_kg_s: np.ndarray = field(default_factory=lambda: np.empty(0))

    @staticmethod
    def concat(blocks: list[MassBlock]) -> MassBlock:
        names = list(MassBlock.__dataclass_fields__)
        return MassBlock(**{n: np.concatenate([getattr(b, n) for b in blocks]) for n in names})

    @staticmethod
    def empty() -> MassBlock:
        e = np.empty(0)
        u = np.empty(0, np.uint8)
        return MassBlock(e, e, e, e, e, u, u.copy(), e, e, e, e, u.copy(), e)


# --------------------------------------------------------------------------------------------
# Streaming estimator
# --------------------------------------------------------------------------------------------


class MassEstimator:
    """Streaming remaining-mass / flow / state estimator (see module docstring).

    ``update(load_cell_sum_n, t0_s, tray_kg=None, tray_t0_s=None)``: a contiguous block of the
    load-cell sum (N) at ``force_rate_hz`` whose first sample is at ``t0_s`` (s), and optionally
    tray samples (kg) at ``tray_rate_hz`` starting at ``tray_t0_s``. Non-finite load-cell samples
    are gaps (flagged ``QUALITY_LOAD_CELL_GAP`` when a whole estimator sample is lost).
    """

    def __init__(
        self, config: MassConfig, force_rate_hz: float = 2400.0, tray_rate_hz: float = 10.0
    ) -> None:
        self.cfg = config
        if not (np.isfinite(force_rate_hz) and force_rate_hz >= config.est_rate_hz):
            raise MassConfigError(
                f"force_rate_hz ({force_rate_hz}) must be >= est_rate_hz ({config.est_rate_hz})"
            )
        if not (np.isfinite(tray_rate_hz) and tray_rate_hz > 0):
            raise MassConfigError(f"tray_rate_hz must be positive, got {tray_rate_hz}")
        self.force_rate_hz = float(force_rate_hz)
        self.tray_rate_hz = float(tray_rate_hz)
        self.decim = max(1, round(self.force_rate_hz / config.est_rate_hz))
        self.dt = self.decim / self.force_rate_hz
        self.fe = 1.0 / self.dt
        self.half_n = max(2, round(config.smooth_half_width_s / self.dt))
        self.margin_n = max(0, round(config.settle_margin_s / self.dt))
        self.search_n = max(8, round(config.transition_search_s / self.dt))
        self.tare_kg = config.tare_kg
        self._pending_kg = np.empty(0)
        self._pending_t0 = 0.0
        self._start_z: np.ndarray | None = np.empty(0)  # samples waiting for the start fit
        self.start_n = max(3, round(config.start_fit_s / self.dt))  # its length, samples
        self._buf = np.empty(0)  # force-rate remainder of the decimation
        self._t_first: float | None = None  # time of estimator sample 0
        self._g_next = 0  # global index of the next estimator sample
        # live filter
        self._x = np.zeros(2)
        self._p = np.eye(2)
        self._st = np.zeros(_N_STATE)
        self._st[_R_HAT] = max(config.noise_floor, 1e-3 * config.capacity_kg) ** 2
        # observation history (global index g0 ..)
        self._z = np.empty(0)
        self._g0 = 0
        self._seg_pos = np.array([-1e18])
        self._seg_state = np.array([STATE_IDLE], dtype=np.int64)
        self._seg_feed = np.zeros(1)  # held feed of a discharging_filling segment, kg/s
        self._seg_feed_sig = np.zeros(1)
        self._j_out = 0
        self._smooth_st = np.array([0.0, np.nan])
        self._smooth_st_hard = np.array([0.0, np.nan])
        # noise PSD around the smoother's cut-off: two octave band-passes of z, running
        # variances, power-law fit S(f) ~ f^alpha (0 <= alpha <= 2) extrapolated under the
        # interior kernels' responses (zero-mean pulses have S ~ f^2 near DC; white: alpha = 0)
        fc = 0.7 / config.smooth_half_width_s  # ~ cut-off of the Epanechnikov quadratic fit
        self._bands = [(fc, 2 * fc), (2 * fc, min(4 * fc, 0.45 * self.fe))]
        self._bp = [signal.butter(2, b, "bandpass", fs=self.fe, output="sos") for b in self._bands]
        self._bp_zi: list[np.ndarray] | None = None
        v0 = float(self._st[_R_HAT])
        self._bp_var = [v0, v0]
        self._a_noise = min(1.0, self.dt / config.noise_time_s)
        km, kv = _interior_kernels(self.half_n, self.dt)
        self._k2 = (float(np.sum(km**2)), float(np.sum(kv**2)))
        nfft = 4096
        self._f_grid = np.fft.rfftfreq(nfft, self.dt)
        self._hk = (np.abs(np.fft.rfft(km, nfft)) ** 2, np.abs(np.fft.rfft(kv, nfft)) ** 2)
        # tray
        self._tray_st = np.zeros(5)
        self._tray_buf = np.empty(0)
        self._tray_buf_t = np.empty(0)  # their times (s)
        self._tray_seen = False
        self._tray_hold: list[tuple[float, int, np.ndarray]] = []  # not yet due: grid, index
        self._tray_base_s: float | None = None  # time of tray sample 0 (s)
        self._settle_g = 0  # global index of the first estimator sample not yet settled
        self._settle_q = [np.empty(0) for _ in range(5)]  # z, switch, state, feed, rate sigma
        self._hist_t = np.empty(0)
        self._hist = np.empty((0, 4))  # load-cell-only settled mass, sigma, flow, state
        # tray-aided mass and flow (Kalman filter + fixed-lag RTS smoother on tray nodes)
        c = config
        self._fus_prm = np.array([
            c.fall_height_m, c.tray_noise_kg**2, c.flow_diffusion_per_s, c.diffusion_floor,
            c.tray_tolerance, 5.0, 0.02, 0.1, 100.0, (0.1 * c.capacity_kg) ** 2,
            c.thrust_coefficient_s2_per_kg,
        ])  # fmt: skip
        self._fus_st = np.zeros(_N_FUSE)
        self._fus_q: list[tuple[np.ndarray, np.ndarray]] = []  # (times s, tray kg)
        self._fus_tn = np.empty(0)
        self._fus_g = np.empty(0, dtype=np.int64)  # estimator index of an output node, -1 tray
        self._fus_x = np.empty((0, 2))
        self._fus_p = np.empty((0, 3))
        self._fus_xp = np.empty((0, 2))
        self._fus_pp = np.empty((0, 3))
        self._fus_ep = np.empty(0)
        self._fus_s_last = -np.inf
        self._fus_hist_t = np.empty(0)  # recent finite tray readings (s, kg): their outflow
        self._fus_hist_r = np.empty(0)
        self._fus_g_next = 0
        self._fus_hw = max(2, round(0.5 / self.dt))  # half window of the local variance of b
        self._off_st = np.array([0.0, 0.0, -2.0, 0.0, -1.0])

    # ---------------------------------------------------------------------------------------
    @property
    def latency_s(self) -> float:
        """Delay of the settled outputs behind the newest load-cell sample (s)."""
        return (self.half_n + self.margin_n + 0.5) * self.dt

    def _decimate(self, kg: np.ndarray, t0: float) -> np.ndarray:
        if self._t_first is None:
            self._t_first = t0 + 0.5 * (self.decim - 1) / self.force_rate_hz
        if self._buf.size:
            kg = np.concatenate([self._buf, kg])
        d = self.decim
        n_full = kg.size // d
        self._buf = kg[n_full * d :].copy()
        blocks = kg[: n_full * d].reshape(n_full, d)
        good = np.isfinite(blocks)
        cnt = good.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            means = np.where(good, blocks, 0.0).sum(axis=1) / cnt
        means[cnt < d // 2 + 1] = np.nan
        return means

    def _start_fit(self, z: np.ndarray) -> np.ndarray | None:
        """Start the live filter from a least-squares line through its first ``start_fit_s``
        of samples: ``None`` until they have arrived, then all samples held so far.

        The line gives the mass and rate at the first sample, its residual variance the noise
        level ``R`` (floored at the filter's own floor). The prior around them is the one the
        filter always starts with (mass variance ``R``, rate variance ``R omega_b^2``): a
        prior as wide as the line's own covariance let the first pulses swing the rate by
        several times the rated outflow. Fewer than three finite samples: the filter starts
        from its first finite sample with a zero rate, as the kernel does by itself."""
        self._start_z = np.concatenate([self._start_z, z])
        n_fit = self.start_n
        if self._start_z.size < n_fit:
            return None
        z, self._start_z = self._start_z, None  # once: the estimates' timing is then fixed
        ok = np.isfinite(z[:n_fit])
        k = int(ok.sum())
        if k < 3:
            return z
        t = np.flatnonzero(ok) * self.dt
        a = np.column_stack([np.ones(k), t])
        coef, *_ = np.linalg.lstsq(a, z[:n_fit][ok], rcond=None)
        resid = z[:n_fit][ok] - a @ coef
        r0 = max(float(resid @ resid) / (k - 2), float(self._st[_R_HAT]))
        w = 2.0 * np.pi * self.cfg.live_bandwidth_hz
        # the state one step before sample 0: the filter predicts before its first update
        self._x[:] = (coef[0] - coef[1] * self.dt, coef[1])
        self._p[:] = np.diag([r0, r0 * w * w])
        self._st[_R_HAT] = r0
        self._st[_INIT] = 1.0
        return z

    def _time(self, g: np.ndarray | int) -> np.ndarray:
        return self._t_first + np.asarray(g, dtype=float) * self.dt

    def update(
        self,
        load_cell_sum_n: np.ndarray,
        t0_s: float,
        tray_kg: np.ndarray | None = None,
        tray_t0_s: float | None = None,
    ) -> MassBlock:
        s = np.asarray(load_cell_sum_n, dtype=np.float64)
        if s.ndim != 1:
            raise MassConfigError(f"load-cell sum must be 1-D, got shape {s.shape}")
        self._hold_tray(tray_kg, tray_t0_s)
        kg = s / self.cfg.gravity_m_s2
        if self.tare_kg is None:
            if not self._pending_kg.size:
                self._pending_t0 = float(t0_s)
            self._pending_kg = np.concatenate([self._pending_kg, kg])
            need = int(self.cfg.tare_calibration_s * self.force_rate_hz)
            if self._pending_kg.size < need:
                return MassBlock.empty()
            tare = float(np.nanmean(self._pending_kg[:need]))
            if not np.isfinite(tare):
                raise MassConfigError("tare calibration period holds no valid load-cell samples")
            self.tare_kg = tare
            kg, t0_s = self._pending_kg, self._pending_t0
            self._pending_kg = np.empty(0)
        z = self._decimate(kg - self.tare_kg, float(t0_s))
        if self._start_z is not None:
            z = self._start_fit(z)
            if z is None:
                return MassBlock.empty()
        n = z.size
        g_first = self._g_next
        self._g_next += n
        # --- live filter and state machine
        m_l, md_l, smd_l = np.empty(n), np.empty(n), np.empty(n)
        st_l, sw, zw, feed_l = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        c = self.cfg
        _kf_kernel(
            z, self.dt, 2 * np.pi * c.live_bandwidth_hz, c.noise_floor**2,
            min(1.0, self.dt / c.noise_time_s), c.clip_sigma, c.flow_on, c.flow_off,
            c.flow_off_relative, c.significance, max(1, round(c.hold_s / self.dt)),
            max(1, round(c.leave_hold_s / self.dt)), max(1.0, c.noise_time_s / self.dt), c.has_feed,
            c.thrust_coefficient_s2_per_kg,
            self._x, self._p, self._st, m_l, md_l, smd_l, st_l, sw, zw, feed_l,
        )  # fmt: skip
        # --- everything else in fixed chunks of SETTLE_N samples (multiples of the global
        # index), whatever the blocks the sum came in: the noise level, the transitions, the
        # settled fits and the tray are then the same for one block or many at a time
        q = self._settle_q
        for i, a in enumerate((z, sw, st_l, feed_l, smd_l)):
            q[i] = np.concatenate([q[i], a])
        parts = []
        while True:
            take = (self._settle_g // SETTLE_N + 1) * SETTLE_N - self._settle_g
            if q[0].size < take:
                break
            chunk = [a[:take] for a in q]
            self._settle_q = q = [a[take:] for a in q]
            parts.append(self._settle_chunk(self._settle_g, *chunk))
            self._settle_g += take
        if len(parts) == 1:
            block = parts[0]  # (its arrays are this call's own: a concatenation would copy them)
        else:
            block = MassBlock.concat(parts) if parts else MassBlock.empty()
        block.live_time_s = self._time(np.arange(g_first, g_first + n))
        block.live_ore_mass_kg = m_l
        block.live_flow_kg_s = -md_l
        block.live_flow_sigma_kg_s = smd_l
        block.live_state = st_l.astype(np.uint8)
        block.observed_mass_kg = z
        return block

    def _settle_chunk(
        self,
        g_first: int,
        z: np.ndarray,
        sw: np.ndarray,
        st_l: np.ndarray,
        feed_l: np.ndarray,
        smd_l: np.ndarray,
    ) -> MassBlock:
        """Noise level, transitions, settled and tray outputs of the estimator samples
        ``g_first ..`` (``z`` and the live filter's switches, states, feeds and rate sigmas);
        the live fields of the block returned are empty."""
        n = z.size
        g_end = g_first + n
        self._release_tray(float(self._time(g_end)))
        # --- history and noise level
        self._z = np.concatenate([self._z, z])
        if n:
            zf = np.where(np.isfinite(z), z, 0.0)
            if self._bp_zi is None:
                self._bp_zi = [signal.sosfilt_zi(b) * 0.0 for b in self._bp]
            good = np.isfinite(z)
            wb = 1.0 - (1.0 - self._a_noise) ** int(good.sum())
            for i, sos in enumerate(self._bp):
                bp = sosfilt_kernel(sos, zf, self._bp_zi[i])  # state carried in place
                if good.any() and g_end > 2 * self.half_n:  # skip the filter start-up
                    self._bp_var[i] = (1 - wb) * self._bp_var[i] + wb * float(
                        np.mean(bp[good] ** 2)
                    )
        # --- refine transitions detected in this block
        for i in np.flatnonzero(sw > 0):
            g_det = g_first + int(i)
            new_state, old_state = int(st_l[i]), int(self._seg_state[-1])
            flat = -1 if old_state == STATE_IDLE else (1 if new_state == STATE_IDLE else 0)
            pos = _refine_transition(self._z, g_det, self._g0, self.search_n,
                                     float(self._seg_pos[-1]), flat)  # fmt: skip
            if self._seg_pos.size == 1 and pos <= 3.0:
                # a flow running from the first samples (the hinge cannot sit on the record's
                # first samples): the bin was never seen idle
                pos = 0.0
            pos = max(pos, float(self._seg_pos[-1]) + 1.0)
            self._seg_pos = np.append(self._seg_pos, pos)
            self._seg_state = np.append(self._seg_state, int(st_l[i]))
            # the feed a discharge-while-filling assumes: the one measured before the gate opened
            self._seg_feed = np.append(self._seg_feed, feed_l[i] if new_state == 3 else 0.0)
            self._seg_feed_sig = np.append(self._seg_feed_sig, smd_l[i] if new_state == 3 else 0.0)
        # --- settled outputs for centres up to g_last - half_n
        j_end = g_end - self.half_n - self.margin_n
        j0 = self._j_out
        settled = self._settle(j_end)
        self._fuse_advance()
        fused = self._fuse_settled(j0, settled)
        # --- trim history
        keep_from = min(self._j_out - self.half_n - self.search_n - 2, g_end - self.search_n - 2)
        if keep_from > self._g0:
            self._z = self._z[keep_from - self._g0 :]
            self._g0 = keep_from
        if self._seg_pos.size > 8:
            self._seg_pos = self._seg_pos[-8:]
            self._seg_state = self._seg_state[-8:]
            self._seg_feed = self._seg_feed[-8:]
            self._seg_feed_sig = self._seg_feed_sig[-8:]
        times, m_s, sm_s, f_s, sf_s, state_s, q_s = settled
        m_f, sm_f, f_f, sf_f, ok = fused
        feed, sig_feed, out_lc, sig_out_lc = self._last_feed
        e = np.empty(0)
        # the tray weighs the outflow itself: there, outflow = W and net = W - feed
        outflow = np.where(ok, f_f, out_lc)
        sig_out = np.where(ok, sf_f, sig_out_lc)
        block = MassBlock(
            times, np.where(ok, m_f, m_s), np.where(ok, sm_f, sm_s), np.where(ok, f_f, f_s),
            np.where(ok, sf_f, sf_s), state_s, q_s,
            live_time_s=e, live_ore_mass_kg=e, live_flow_kg_s=e, live_flow_sigma_kg_s=e,
            live_state=np.empty(0, np.uint8), observed_mass_kg=e,
            lc_ore_mass_kg=m_s, lc_ore_mass_sigma_kg=sm_s, lc_flow_kg_s=f_s,
            lc_flow_sigma_kg_s=sf_s, fused=ok, outflow_kg_s=outflow,
            outflow_sigma_kg_s=sig_out, feed_kg_s=feed, feed_sigma_kg_s=sig_feed,
        )  # fmt: skip
        if ok.any() and np.any(feed[ok] != 0.0):
            block.flow_kg_s[ok] = f_f[ok] - feed[ok]
            block.flow_sigma_kg_s[ok] = np.hypot(sf_f[ok], sig_feed[ok])
        self._check_tray(block)
        # where the cross-check flags a mismatch, one of the two instruments is wrong and the
        # data cannot say which: the tray-aided sigma is widened by the disagreement
        bad = block.fused & ((block.quality & QUALITY_TRAY_MISMATCH) > 0)
        if bad.any():
            block.ore_mass_sigma_kg[bad] = np.hypot(block.ore_mass_sigma_kg[bad],
                                                    (m_f - m_s)[bad])  # fmt: skip
            block.flow_sigma_kg_s[bad] = np.hypot(block.flow_sigma_kg_s[bad], (f_f - f_s)[bad])
        return block

    # ---------------------------------------------------------------------------------------
    def _fuse_advance(self) -> None:
        """Run the tray Kalman filter over the queued tray samples and the estimator-grid output
        nodes up to the newest tray sample's source time (``t - t_f``, with the fall time of the
        stream at the outflow the tray showed just before, :meth:`_tray_outflow_before`)."""
        if not self.cfg.fuse_tray:
            self._fus_q = []
            return
        if not self._fus_q or self._t_first is None:  # keep the queue until the grid exists
            return
        t_parts = [t for t, _ in self._fus_q]
        r = np.concatenate([a for _, a in self._fus_q])
        t_tr = np.concatenate(t_parts)
        tf = self.cfg.fall_time_at_s(self._tray_outflow_before(t_tr, r))
        s_t = t_tr - tf
        self._fus_q = []
        keep = s_t > self._fus_s_last
        r, s_t, tf = r[keep], s_t[keep], tf[keep]
        if not s_t.size:
            return
        self._fus_s_last = float(s_t[-1])
        g1 = int(np.floor((self._fus_s_last - self._t_first) / self.dt + 1e-9)) + 1
        g_new = np.arange(self._fus_g_next, max(g1, self._fus_g_next), dtype=np.int64)
        self._fus_g_next = max(g1, self._fus_g_next)
        tn = np.concatenate([s_t, self._time(g_new)])
        meas = np.concatenate([r, np.full(g_new.size, np.nan)])
        tfn = np.concatenate([tf, np.zeros(g_new.size)])
        gi = np.concatenate([np.full(s_t.size, -1, dtype=np.int64), g_new])
        o = np.argsort(tn, kind="stable")
        tn, meas, tfn, gi = tn[o], meas[o], tfn[o], gi[o]
        n = tn.size
        x, p, xp, pp, ep = (
            np.empty((n, 2)),
            np.empty((n, 3)),
            np.empty((n, 2)),
            np.empty((n, 3)),
            np.empty(n),
        )
        _fuse_forward(tn, meas, tfn, self._fus_prm, self._fus_st, x, p, xp, pp, ep)
        self._fus_tn = np.concatenate([self._fus_tn, tn])
        self._fus_g = np.concatenate([self._fus_g, gi])
        self._fus_x = np.concatenate([self._fus_x, x])
        self._fus_p = np.concatenate([self._fus_p, p])
        self._fus_xp = np.concatenate([self._fus_xp, xp])
        self._fus_pp = np.concatenate([self._fus_pp, pp])
        self._fus_ep = np.concatenate([self._fus_ep, ep])

    def _tray_outflow_before(self, t: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Outflow (kg/s, >= 0) the tray readings ``r`` at ``t`` (s) show over the 0.5 s before
        each sample: the slope between the last finite reading before it and the first one at
        most 0.5 s earlier (0 without two). It only sets where a sample sits (``t_f`` changes by
        ``c`` ~3e-4 s per kg/s), so this coarse value suffices, and it depends on the readings
        alone, not on how they were cut into blocks."""
        fin = np.isfinite(r)
        ht = np.concatenate([self._fus_hist_t, t[fin]])
        hr = np.concatenate([self._fus_hist_r, r[fin]])
        w = np.zeros(t.size)
        if ht.size:
            ia = np.searchsorted(ht, t, side="left") - 1
            ok = ia >= 0
            ia = np.maximum(ia, 0)
            ib = np.searchsorted(ht, ht[ia] - 0.5 - 1e-9, side="left")
            ok &= ib < ia
            with np.errstate(invalid="ignore", divide="ignore"):
                slope = (hr[ia] - hr[ib]) / (ht[ia] - ht[ib])
            w = np.where(ok, np.maximum(slope, 0.0), 0.0)
            keep = ht > ht[-1] - 1.0
            self._fus_hist_t, self._fus_hist_r = ht[keep], hr[keep]
        return w

    def _fuse_settled(self, j0: int, settled: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
        """Tray-aided mass ``C - D`` and flow ``W`` at the settled estimator indices j0 .. ;
        ``ok`` False where the tray does not cover a sample (or while filling)."""
        times, _, _, _, _, state, _ = settled
        n = times.size
        nan = np.full(n, np.nan)
        out = (nan, nan.copy(), nan.copy(), nan.copy(), np.zeros(n, dtype=bool))
        est = np.flatnonzero(self._fus_g >= 0)
        if n == 0 or est.size == 0:
            return out
        hw = self._fus_hw
        g_start = int(self._fus_g[est[0]])
        lo = max(j0 - hw, g_start, self._g0)
        hi = min(j0 + n + hw, int(self._fus_g[est[-1]]) + 1, self._g0 + self._z.size)
        if hi <= lo:
            return out
        nodes = est[lo - g_start : hi - g_start]
        xs = np.empty((nodes.size, 2))
        ps = np.empty((nodes.size, 3))
        _fuse_fixed_lag(self._fus_tn, self._fus_x, self._fus_p, self._fus_xp, self._fus_pp,
                        self._fus_ep, nodes, self.cfg.tray_smoother_lag_s, xs, ps)  # fmt: skip
        m_f, sm_f, f_f, sf_f = (np.empty(n) for _ in range(4))
        ok = np.empty(n, dtype=np.bool_)
        lam = float(np.exp(-self.dt / self.cfg.offset_memory_s))
        _fuse_output_kernel(
            self._z[lo - self._g0 : hi - self._g0], xs, ps, self._fus_ep[nodes], hw, j0 - lo,
            state.astype(np.int64), lam, self.cfg.noise_floor**2, self.cfg.calibration_sigma**2,
            self.cfg.thrust_coefficient_s2_per_kg, self._off_st, m_f, sm_f, f_f, sf_f, ok,
        )  # fmt: skip
        # trim the node history: keep from the first node still needed next time
        need = j0 + n - hw - 2
        if need > g_start:
            cut = int(est[min(need - g_start, est.size - 1)])
            for name in ("_fus_tn", "_fus_g", "_fus_x", "_fus_p", "_fus_xp", "_fus_pp", "_fus_ep"):
                setattr(self, name, getattr(self, name)[cut:])
        return m_f, sm_f, f_f, sf_f, ok

    def _settle(self, j_end: int) -> tuple[np.ndarray, ...]:
        j0 = self._j_out
        n = max(0, j_end - j0)
        m, md, km2, kv2, st, idm, imd = (np.empty(n) for _ in range(7))
        m_h, md_h = np.zeros(n), np.zeros(n)
        if n:
            args = (self._z, self._g0, j0, j_end, self.half_n, self.dt)
            _smooth_kernel(*args, self.cfg.soft_cut, self._seg_pos, self._seg_state,
                           self._smooth_st, m, md, km2, kv2, st, idm, imd)  # fmt: skip
            ss = self._seg_state
            if self.cfg.soft_cut and np.any((ss[1:] != 0) & (ss[:-1] != 0)):
                # the same fits cut at every change: where they differ from the fits across a
                # soft change, either may be right (a kink smoothed, or one-sided noise)
                scratch = [np.empty(n) for _ in range(5)]
                _smooth_kernel(*args, False, self._seg_pos, self._seg_state, self._smooth_st_hard,
                               m_h, md_h, *scratch)  # fmt: skip
                m_h -= m
                md_h -= md
            self._j_out = j_end
        var_m, var_v = self._interior_variances()
        sig_m = np.sqrt(var_m * km2 / self._k2[0] + self.cfg.calibration_sigma**2 + m_h**2)
        sig_v = np.sqrt(var_v * kv2 / self._k2[1] + md_h**2)
        # idle holds mass and flow constant: where a linear fit departs from that by more
        # than its noise, the sigmas grow to cover it (a state must not force a value its
        # sigma does not cover)
        idle = st == STATE_IDLE
        if idle.any():
            sig_v = np.where(idle, np.hypot(sig_v, np.maximum(np.abs(imd) - sig_v, 0.0)), sig_v)
            sig_m = np.where(idle, np.hypot(sig_m, np.maximum(np.abs(idm) - sig_m, 0.0)), sig_m)
        self._last_feed = self._settled_feed(j0, n, st, -md, sig_v)
        open_ = (st == STATE_DISCHARGING) | (st == STATE_DISCHARGING_FILLING)
        if open_.any():
            extra = self.cfg.unresolved_flow_relative * np.abs(self._last_feed[2])
            sig_v = np.where(open_, np.hypot(sig_v, extra), sig_v)
            f, sf, o, so = self._last_feed
            self._last_feed = (f, sf, o, np.where(open_, np.hypot(so, extra), so))
            # the load cells read M - c W^2 while the gate is open (jet thrust, thesis 6.2):
            # the fits see z, so the thrust of the settled outflow is added back; the flow's
            # own bias 2 c W W' (~1 % where the flow speeds up) is left
            w_out = np.where(open_, np.maximum(o, 0.0), 0.0)
            m = m + self.cfg.thrust_coefficient_s2_per_kg * w_out**2
        times = self._time(np.arange(j0, j0 + n))
        g_rel = np.arange(j0, j0 + n) - self._g0
        zz = self._z[np.minimum(np.maximum(g_rel, 0), self._z.size - 1)] if self._z.size else m
        quality = np.where(np.isfinite(zz), QUALITY_OK, QUALITY_LOAD_CELL_GAP).astype(np.uint8)
        return times, m, sig_m, -md, sig_v, st.astype(np.uint8), quality

    def _settled_feed(
        self, j0: int, n: int, state: np.ndarray, net: np.ndarray, sig_net: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """Feed and outflow (kg/s, with 1-sigma) at the settled outputs j0 .. j0 + n - 1.

        Gate closed: outflow 0, the feed is what the load cells see (filling: the net rate).
        Gate open while the conveyor feeds: the feed measured before the gate opened is assumed
        to go on (sigma: its measurement plus ``feed_sigma_relative`` of it), outflow = feed +
        net outflow. Without feed (discharging): feed 0, outflow = net outflow."""
        feed = np.zeros(n)
        sig_f = np.zeros(n)
        if n:
            j = np.arange(j0, j0 + n, dtype=float)
            seg = np.searchsorted(self._seg_pos, j, side="right") - 1
            seg = np.minimum(np.maximum(seg, 0), self._seg_pos.size - 1)
            df = self._seg_state[seg] == STATE_DISCHARGING_FILLING
            f_held = self._seg_feed[seg]
            s_held = np.hypot(self._seg_feed_sig[seg], self.cfg.feed_sigma_relative * f_held)
            fill = state == STATE_FILLING
            feed = np.where(df, f_held, np.where(fill, -net, 0.0))
            sig_f = np.where(df, s_held, np.where(fill, sig_net, 0.0))
        gate_shut = (state == STATE_FILLING) | (state == STATE_IDLE)
        outflow = np.where(gate_shut, 0.0, net + feed)
        # gate shut: outflow 0, with the net-rate sigma (what a missed opening would show)
        sig_o = np.where(gate_shut, sig_net, np.hypot(sig_net, sig_f))
        return feed, sig_f, outflow, sig_o

    def _interior_variances(self) -> tuple[float, float]:
        """Noise variance of the interior mass and slope fits from the power-law noise PSD."""
        (f1a, f1b), (f2a, f2b) = self._bands
        s1 = self._bp_var[0] / (f1b - f1a)
        s2 = self._bp_var[1] / (f2b - f2a)
        fm1, fm2 = np.sqrt(f1a * f1b), np.sqrt(f2a * f2b)
        alpha = float(np.log(max(s2, 1e-30) / max(s1, 1e-30)) / np.log(fm2 / fm1))
        alpha = min(max(alpha, 0.0), 2.0)  # (a clip of a Python float: np.clip costs ~4 us)
        f = self._f_grid
        psd = s1 * (np.maximum(f, f[1]) / fm1) ** alpha  # one-sided, kg^2/Hz
        psd = np.minimum(psd, max(s1, s2) * (f2b / fm1) ** alpha)
        df = f[1] - f[0]
        var_m = float(np.sum(self._hk[0] * psd) * df)
        var_v = float(np.sum(self._hk[1] * psd) * df)
        floor = self.cfg.noise_floor**2
        return max(var_m, floor * self._k2[0]), max(var_v, floor * self._k2[1])

    # ---------------------------------------------------------------------------------------
    def _hold_tray(self, tray_kg: np.ndarray | None, tray_t0_s: float | None) -> None:
        """Check tray samples and keep them until the settle chunk their time falls in
        (:meth:`_release_tray`): as long as a tray sample comes no later than the load-cell
        samples of its time, it then meets the same chunk however the blocks were cut."""
        if tray_kg is None:
            return
        if tray_t0_s is None:
            raise MassConfigError("tray_t0_s is required with tray samples")
        tr = np.asarray(tray_kg, dtype=np.float64)
        if tr.ndim != 1:
            raise MassConfigError(f"tray samples must be 1-D, got shape {tr.shape}")
        # the time of a tray sample from a whole index on the tray's own sample grid (as long
        # as it stays on that grid), not from the first sample of whatever block it came in
        t0 = float(tray_t0_s)
        if self._tray_base_s is None:
            self._tray_base_s = t0
        k = round((t0 - self._tray_base_s) * self.tray_rate_hz)
        if abs(t0 - (self._tray_base_s + k / self.tray_rate_hz)) > 1e-6:
            self._tray_base_s, k = t0, 0  # a tray clock off the grid: a new grid from here
        self._tray_hold.append((self._tray_base_s, k, tr))

    def _release_tray(self, until_s: float) -> None:
        """Queue the held tray samples taken before ``until_s`` (s)."""
        held, self._tray_hold = self._tray_hold, []
        for base, i0, tr in held:
            t = base + (i0 + np.arange(tr.size)) / self.tray_rate_hz
            k = int(np.count_nonzero(t < until_s))
            if k:
                self._queue_tray(tr[:k], t[:k])
            if k < tr.size:
                self._tray_hold.append((base, i0 + k, tr[k:]))

    def _queue_tray(self, tr: np.ndarray, t_s: np.ndarray) -> None:
        self._tray_seen = True
        self._tray_buf = np.concatenate([self._tray_buf, tr])
        self._tray_buf_t = np.concatenate([self._tray_buf_t, t_s])
        if tr.size and self.cfg.fuse_tray:
            self._fus_q.append((t_s, tr))

    def _check_tray(self, block: MassBlock) -> None:
        if block.time_s.size:
            self._hist_t = np.concatenate([self._hist_t, block.time_s])[-512:]
            self._hist = np.concatenate(
                [self._hist, np.column_stack([block.lc_ore_mass_kg, block.lc_ore_mass_sigma_kg,
                                              block.lc_flow_kg_s, block.state])], axis=0,
            )[-512:]  # fmt: skip
        if not self._tray_seen:
            if self.cfg.expect_tray:
                block.quality |= QUALITY_NO_TRAY
            return
        if not self._tray_buf.size or not self._hist_t.size:
            return
        t_tr = self._tray_buf_t
        n = int(np.count_nonzero(t_tr <= self._hist_t[-1]))
        if n == 0:
            return
        tt = t_tr[:n]
        tray = self._tray_buf[:n]
        self._tray_buf = self._tray_buf[n:]
        self._tray_buf_t = self._tray_buf_t[n:]
        cols = [np.interp(tt, self._hist_t, self._hist[:, i]) for i in range(3)]
        idx = np.minimum(np.searchsorted(self._hist_t, tt), self._hist_t.size - 1)
        state = self._hist[idx, 3].astype(np.int64)
        bal = np.empty(n)
        flag = np.empty(n)
        c = self.cfg
        _tray_kernel(
            tray, cols[0], cols[1], cols[2], state, c.fall_time_s,
            c.thrust_coefficient_s2_per_kg, c.tray_tolerance,
            c.tray_tolerance, max(1, round(c.tray_hold_s * self.tray_rate_hz)),
            self._tray_st, bal, flag,
        )  # fmt: skip
        block.tray_time_s = tt
        block.tray_balance_kg = bal
        block.tray_flag = flag > 0
        if block.time_s.size:
            j = np.searchsorted(tt, block.time_s, side="right") - 1
            fl = np.where(j >= 0, block.tray_flag[np.minimum(np.maximum(j, 0), n - 1)], False)
            block.quality |= np.where(fl, QUALITY_TRAY_MISMATCH, 0).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Batch
# --------------------------------------------------------------------------------------------


def estimate_mass(
    load_cell_sum_n: np.ndarray,
    force_rate_hz: float,
    config: MassConfig,
    *,
    t0_s: float = 0.0,
    tray_kg: np.ndarray | None = None,
    tray_rate_hz: float = 10.0,
    tray_t0_s: float = 0.0,
    block_s: float = 0.1,
) -> MassBlock:
    """Run :class:`MassEstimator` over a record in ``block_s`` blocks, exactly as live; the tray
    samples are fed in matching time blocks. The last ``latency_s`` of settled output is missing
    (no future data), as it would be live."""
    est = MassEstimator(config, force_rate_hz, tray_rate_hz)
    s = np.asarray(load_cell_sum_n, dtype=np.float64)
    n_blk = max(1, round(block_s * force_rate_hz))
    tray = None if tray_kg is None else np.asarray(tray_kg, dtype=np.float64)
    out = []
    j0 = 0
    for i0 in range(0, s.size, n_blk):
        i1 = min(i0 + n_blk, s.size)
        tr, tr_t0 = None, None
        if tray is not None:
            t_end = t0_s + i1 / force_rate_hz
            j1 = int(np.clip(np.ceil((t_end - tray_t0_s) * tray_rate_hz - 1e-9), j0, tray.size))
            tr, tr_t0 = tray[j0:j1], tray_t0_s + j0 / tray_rate_hz
            j0 = j1
        out.append(est.update(s[i0:i1], t0_s + i0 / force_rate_hz, tr, tr_t0))
    return MassBlock.concat(out)
