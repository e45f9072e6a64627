"""Ore discharge and pulsation: the flow rate W(t) and the internal dynamic force of the ore.

Mean flow (thesis 5.2, DOMAIN.md): Beverloo's law for a circular orifice,

    W_B = C rho_b sqrt(g) (D0 - k d_p)^2.5                                    (kg/s)

scaled by the gate opening, an initial surge when the gate opens, a surcharge (head) factor that
keeps the flow at ``head_factor_min`` of W_B while the bin is well filled and releases it in the
last ~10 % of the mass (slow start, sharp end: the last ~3 s of the 400 mm test run fast, 5.2), and
a tail W ~ sqrt(ore) that empties the hopper in finite time. A relative Ornstein-Uhlenbeck
fluctuation (run-to-run and within-run variation, 5.2) multiplies the mean.

Pulsation (thesis 3.3): a train of pulses whose period follows Roberts' slip-stick model

    T = (t0 + v/a) + sqrt((v/a) (2 t0 + v/a))                                 (Eq 3-6)
    v = Q / (rho A_cyl),  t0 = de_y / v,  a = dp_v0 / (rho (h + h_s))           (Eq 3-7 to 3-9)
    dp_v0 = k_d gamma [(1 - exp(-mu K h / R)) (R / (mu K) - h_s) + h_s]       (Eq 3-1)
    R = D / (2 (1 + m)), h_s = H_s / (m + 2)                                  (Eq 3-3, 3-4)

(v is the velocity of the bulk solid in the cylinder; we read Eq 3-7 with rho in place of gamma so
that a is an acceleration), or the dynamic-arch collapse frequency of Firewicz (Eq 3-20)

    n = (1/sqrt(3)) sqrt(g D0 / k) (1/l) (1 - e0)/(1 - eA),  k = tan(theta/2).

Each pulse is the zero-mean derivative-of-Gaussian  A s exp((1 - s^2)/2), s = (t - t_c)/sigma
(the support unloads while the ore slips, then takes the arrest impact), with amplitude
A = A_ref (W / W_ref)^alpha x log-normal scatter: the higher the flow rate, the stronger the pulse.
During a quake episode the pulse period locks onto the natural period of a global mode.

The kernel is streaming: it produces values on the truth grid t_n = n / rate for n in [n0, n1)
and carries its state; all random numbers come from per-purpose PCG64 generators in fixed-order
draws, so the output is independent of the chunking.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from numba import njit

from drivers.constants import GRAVITY_M_S2 as G
from drivers.scenarios import Scenario

# ---- packed parameter vector indices (module constants are compile-time constants in numba) ----
P_DT = 0
P_RHO = 1
P_W_FULL = 2
P_HEAD_MIN = 3
P_HEAD_XC = 4
P_HEAD_W = 5
P_CAPACITY = 6
P_TAIL = 7
P_OU_A = 8
P_OU_S = 9
P_PULSE_ON = 10
P_MECH = 11  # 0 slip-stick, 1 arching
P_A_CYL = 12
P_V_HOPPER = 13
P_D_CYL = 14
P_MU = 15
P_KJ = 16
P_KD = 17
P_HS = 18
P_DEPS = 19
P_ARCH_F = 20
P_AMP_REF = 21
P_FLOW_REF = 22
P_AMP_EXP = 23
P_AMP_LOG = 24
P_LAT = 25
P_ECC = 26
P_WFRAC = 27
P_WMAX = 28
P_JIT = 29
P_TMIN = 30
P_TMAX = 31
P_WMIN = 32
P_THRUST = 33
P_A_OUT = 34
P_FEED = 35
P_FEED_V = 36
P_MSTAT = 37
P_RG2 = 38
P_VBOUND = 39  # velocity scale (m/s) of the pulse impulse bound, sqrt(2 g de_y)
N_PARAMS = 40

# ---- state vector indices ----
S_ORE = 0
S_DISCH = 1
S_FED = 2
S_EPS = 3
S_PHASE = 4  # pulse-cycle phase (fires when the next centre is PULSE_HALF_WIDTH sigma ahead)
S_COUNT = 5  # pulses fired so far (= row of the pulse random table of the current cycle)
N_STATE = 6

N_RING = 16  # active pulse slots: [t_c, A, sigma, ux, uy, uz, ecc, |u|]
N_RING_COLS = 8
N_PULSE_RAND = 6
MAX_PULSE_RATE_HZ = 60.0
# Pulse support: |s| <= PULSE_HALF_WIDTH, tapered to zero with zero slope and curvature over
# the last PULSE_TAPER sigma, so every pulse starts and ends smoothly (no step for the local
# hopper mode to ring on).
PULSE_HALF_WIDTH = 4.0
PULSE_TAPER = 1.0
# Impulse of one lobe of A s exp((1 - s^2)/2) (s > 0) is A sigma sqrt(e): the bound compares it
# with what the ore present can deliver.
LOBE_IMPULSE = math.sqrt(math.e)


@njit(cache=True)
def pulse_shape(s: float) -> float:
    """Tapered derivative-of-Gaussian s exp((1 - s^2)/2) (dimensionless, peak 1 at s = 1).

    Zero for |s| >= PULSE_HALF_WIDTH; over the last PULSE_TAPER the quintic smoothstep window
    1 - (10 x^3 - 15 x^4 + 6 x^5) brings value, slope and curvature to zero (C2 onset).
    """
    a = abs(s)
    if a >= PULSE_HALF_WIDTH:
        return 0.0
    h = s * math.exp(0.5 * (1.0 - s * s))
    x = (a - (PULSE_HALF_WIDTH - PULSE_TAPER)) / PULSE_TAPER
    if x > 0.0:
        h *= 1.0 - x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
    return h


@njit(cache=True)
def impulse_bound_factor(ore_kg: float, v_bound: float, amp: float, unorm: float, sig: float):
    """Scale factor <= 1 so that one pulse lobe's impulse |A| |u| sigma sqrt(e) (N s) does not
    exceed the momentum ore_kg * v_bound the ore present can deliver (0 once the ore is gone)."""
    imp = abs(amp) * unorm * sig * LOBE_IMPULSE
    cap = ore_kg * v_bound
    if imp <= cap:
        return 1.0
    return cap / imp


def beverloo_flow_kg_s(
    bulk_density_kg_m3: float,
    outlet_diameter_m: float,
    particle_diameter_m: float,
    c: float,
    k: float = 1.5,
    exponent: float = 2.5,
) -> float:
    """Beverloo mass flow W = C rho_b sqrt(g) (D0 - k d_p)^n (kg/s) of a circular orifice
    (n = 2.5 in Beverloo's law; the model bin's durations ask for n ~ 2.16, docs/simulator.md).
    C carries the units m^(2.5 - n) when n != 2.5."""
    d_eff = outlet_diameter_m - k * particle_diameter_m
    if d_eff <= 0:
        raise ValueError(
            f"outlet {outlet_diameter_m} m too small for particles "
            f"{particle_diameter_m} m (D0 - k d_p <= 0)"
        )
    return c * bulk_density_kg_m3 * math.sqrt(G) * d_eff**exponent


@njit(cache=True)
def head_factor(x: float, x_min: float, xc: float, w: float) -> float:
    """Surcharge factor in [x_min, 1] of the fill fraction x = ore / capacity (logistic)."""
    return x_min + (1.0 - x_min) / (1.0 + math.exp((x - xc) / w))


@njit(cache=True)
def fill_head_m(ore_kg: float, rho: float, v_hopper: float, a_cyl: float) -> float:
    """Height (m) of the ore surface above the hopper/cylinder transition (0 inside the hopper)."""
    vol = ore_kg / rho
    if vol <= v_hopper:
        return 0.0
    return (vol - v_hopper) / a_cyl


@njit(cache=True)
def slip_stick_period_s(
    flow_kg_s: float,
    head_m: float,
    rho: float,
    a_cyl: float,
    d_cyl: float,
    mu: float,
    k_janssen: float,
    k_d: float,
    h_s: float,
    delta_eps_y: float,
) -> float:
    """Roberts (1996) slip-stick pulse period T (s), Eq 3-1 and 3-6 to 3-9 (circular, m = 1).

    ``head_m`` is the surcharge head h above the shock plane (floored at 5 % of D so the formula
    stays defined once the surface enters the hopper); ``h_s`` the effective surcharge H_s/(m+2).
    """
    if flow_kg_s <= 0.0:
        return math.inf
    r = d_cyl / 4.0  # R = D / (2 (1 + m)), m = 1
    h = max(head_m, 0.05 * d_cyl)
    muk = mu * k_janssen
    dpv0_over_gamma = k_d * ((1.0 - math.exp(-muk * h / r)) * (r / muk - h_s) + h_s)
    a = G * dpv0_over_gamma / (h + h_s)  # dp_v0 / (rho (h + h_s))
    v = flow_kg_s / (rho * a_cyl)
    t0 = delta_eps_y / v
    va = v / a
    return (t0 + va) + math.sqrt(va * (2.0 * t0 + va))


def arch_collapse_frequency_hz(
    outlet_diameter_m: float, hopper_half_angle_deg: float, layer_m: float, void_factor: float
) -> float:
    """Firewicz (1988) dynamic-arch collapse frequency n (Hz), Eq 3-20, k = tan(theta / 2)."""
    k = math.tan(math.radians(hopper_half_angle_deg) / 2.0)
    return (1.0 / math.sqrt(3.0)) * math.sqrt(G * outlet_diameter_m / k) / layer_m * void_factor


@njit(cache=True)
def _mode_freq(
    mode: int, k_z: float, k_x: float, k_y: float, k_rz: float, m: float, rg2: float
) -> float:
    if mode == 0:
        kk = k_z
    elif mode == 1:
        kk = k_x
    elif mode == 2:
        kk = k_y
    else:
        return math.sqrt(k_rz / (m * rg2)) / (2.0 * math.pi)
    return math.sqrt(kk / m) / (2.0 * math.pi)


@njit(cache=True)
def _period(p, w, ore, quake_mode, detune, lock, k_z, k_x, k_y, k_rz):
    """Pulse period (s) for the current flow. In a quake episode the pulse frequency is pulled
    towards (1 + detune) x the natural frequency of the locked mode: f = lock f_lock +
    (1 - lock) f_free (lock = 1: fully locked)."""
    if p[P_MECH] == 0.0:
        h = fill_head_m(ore, p[P_RHO], p[P_V_HOPPER], p[P_A_CYL])
        t = slip_stick_period_s(
            w, h, p[P_RHO], p[P_A_CYL], p[P_D_CYL], p[P_MU], p[P_KJ], p[P_KD], p[P_HS], p[P_DEPS]
        )
    else:
        t = 1.0 / p[P_ARCH_F]
    t = min(max(t, p[P_TMIN]), p[P_TMAX])
    if quake_mode >= 0:
        f = _mode_freq(quake_mode, k_z, k_x, k_y, k_rz, p[P_MSTAT] + ore, p[P_RG2])
        f = lock * f * (1.0 + detune) + (1.0 - lock) / t
        return max(1.0 / f, p[P_TMIN])
    return t


@njit(cache=True)
def discharge_kernel(
    p,  # (N_PARAMS,) float64
    state,  # (N_STATE,) float64, updated in place
    ring,  # (N_RING, N_RING_COLS) float64, updated in place
    n0,  # first grid index
    gate,  # (n,) gate opening fraction 0..1
    gate_mult,  # (n,) gate fraction x initial surge factor
    feed_on,  # (n,) 1.0 while the conveyor feeds
    quake_ep,  # (n,) int64 episode index or -1
    ep_mode,  # (n_ep,) int64 0 z, 1 x, 2 y, 3 rz
    ep_gain,  # (n_ep,)
    ep_axis,  # (n_ep,)
    ep_jit,  # (n_ep,)
    ep_det,  # (n_ep,) detuning of the locked pulse frequency from the mode
    ep_lock,  # (n_ep,) lock-in strength 0..1
    k_z,  # (n,) stiffness per grid point (N/m)
    k_x,
    k_y,
    k_rz,  # (n,) N m / rad
    xi_flow,  # (n,) standard normals for the flow fluctuation
    prand,  # (n_rows, N_PULSE_RAND) pulse random table, row = pulse number - row0
    row0,  # pulse number of prand[0]
    out,  # (n, len(OUT_NAMES)) outputs, see OUT_NAMES
):
    """Advance the discharge model over grid points n0 .. n0 + n - 1 (values at each t_n)."""
    n = gate.shape[0]
    dt = p[P_DT]
    for i in range(n):
        t = (n0 + i) * dt
        ore = state[S_ORE]
        # ---------------- flow ----------------
        state[S_EPS] = p[P_OU_A] * state[S_EPS] + p[P_OU_S] * xi_flow[i]
        w = 0.0
        if gate_mult[i] > 0.0 and ore > 0.0:
            x = ore / p[P_CAPACITY]
            w = (
                p[P_W_FULL]
                * gate_mult[i]
                * head_factor(x, p[P_HEAD_MIN], p[P_HEAD_XC], p[P_HEAD_W])
            )
            if ore < p[P_TAIL]:
                w *= math.sqrt(ore / p[P_TAIL])
            w *= max(0.0, 1.0 + state[S_EPS])
            w = min(w, ore / dt)
        feed = 0.0
        if feed_on[i] > 0.0 and ore < p[P_CAPACITY]:
            feed = p[P_FEED]
        # ---------------- pulses (integrate-and-fire on the instantaneous period) ----------------
        qe = quake_ep[i]
        qmode = -1
        if qe >= 0:
            qmode = ep_mode[qe]
        flowing = p[P_PULSE_ON] > 0.0 and w > p[P_WMIN]
        rate_now = 0.0
        if flowing:
            row = int(state[S_COUNT]) - row0
            jit = ep_jit[qe] if qe >= 0 else p[P_JIT]
            jfac = max(0.2, 1.0 + jit * prand[row, 0])
            det = ep_det[qe] if qe >= 0 else 0.0
            lck = ep_lock[qe] if qe >= 0 else 0.0
            T = _period(p, w, ore, qmode, det, lck, k_z[i], k_x[i], k_y[i], k_rz[i]) * jfac
            sig = min(p[P_WFRAC] * T, p[P_WMAX])
            rate_now = 1.0 / T
            state[S_PHASE] += dt / T
            if (1.0 - state[S_PHASE]) * T <= PULSE_HALF_WIDTH * sig:
                # fire: the pulse centre lies (1 - phase) T ahead; amplitude from the flow now
                a = p[P_AMP_REF] * (w / p[P_FLOW_REF]) ** p[P_AMP_EXP]
                a *= math.exp(p[P_AMP_LOG] * prand[row, 1] - 0.5 * p[P_AMP_LOG] ** 2)
                ux = 0.0
                uy = 0.0
                uz = 1.0
                ecc = p[P_ECC] * prand[row, 4]
                if qe >= 0:
                    a *= ep_gain[qe]
                    if qmode == 1:
                        ux = ep_axis[qe]
                    elif qmode == 2:
                        uy = ep_axis[qe]
                    elif qmode == 3:
                        ecc = ep_axis[qe] * math.sqrt(p[P_RG2])
                else:
                    lat = p[P_LAT] * (0.5 + prand[row, 2])
                    az = 2.0 * math.pi * prand[row, 3]
                    ux = lat * math.cos(az)
                    uy = lat * math.sin(az)
                best = 0
                oldest = 1e300
                for j in range(N_RING):
                    end_j = ring[j, 0] + PULSE_HALF_WIDTH * ring[j, 2]
                    if end_j < oldest:
                        oldest = end_j
                        best = j
                ring[best, 0] = t + (1.0 - state[S_PHASE]) * T
                ring[best, 1] = a
                ring[best, 2] = sig
                ring[best, 3] = ux
                ring[best, 4] = uy
                ring[best, 5] = uz
                ring[best, 6] = ecc
                ring[best, 7] = math.sqrt(ux * ux + uy * uy + uz * uz)
                state[S_COUNT] += 1.0
                state[S_PHASE] -= 1.0
        else:
            state[S_PHASE] = 0.0
        fz = 0.0
        fx = 0.0
        fy = 0.0
        tz = 0.0
        for j in range(N_RING):
            sig = ring[j, 2]
            if sig <= 0.0:
                continue
            s = (t - ring[j, 0]) / sig
            if s <= -PULSE_HALF_WIDTH or s >= PULSE_HALF_WIDTH:
                continue
            # the bound uses the ore present now, so a pulse fired just before the bin runs
            # empty fades with it and nothing is emitted once the ore is gone
            h = (
                ring[j, 1]
                * impulse_bound_factor(ore, p[P_VBOUND], ring[j, 1], ring[j, 7], sig)
                * pulse_shape(s)
            )
            fz += ring[j, 5] * h
            fx += ring[j, 3] * h
            fy += ring[j, 4] * h
            tz += ring[j, 6] * h
        thrust = 0.0
        v_out = 0.0
        if w > 0.0:
            v_out = w / (p[P_RHO] * p[P_A_OUT] * max(gate[i], 0.05))
            if p[P_THRUST] > 0.0:
                thrust = -w * v_out
        feed_imp = feed * p[P_FEED_V]
        # ---------------- outputs at t_n ----------------
        out[i, 0] = ore
        out[i, 1] = w
        out[i, 2] = gate[i]
        out[i, 3] = fz
        out[i, 4] = fx
        out[i, 5] = fy
        out[i, 6] = tz
        out[i, 7] = thrust
        out[i, 8] = feed_imp
        out[i, 9] = rate_now
        out[i, 10] = 1.0 if (qe >= 0 and flowing) else 0.0
        out[i, 11] = state[S_DISCH]
        out[i, 12] = state[S_FED]
        out[i, 13] = v_out
        # ---------------- integrate the masses to t_{n+1} ----------------
        state[S_ORE] = max(ore - w * dt + feed * dt, 0.0)
        state[S_DISCH] += w * dt
        state[S_FED] += feed * dt


OUT_NAMES = (
    "ore_mass",
    "flow",
    "gate",
    "pulse_z",
    "pulse_x",
    "pulse_y",
    "pulse_torque",
    "thrust",
    "feed_impact",
    "pulse_rate",
    "quake",
    "discharged_mass",
    "fed_mass",
    "outlet_velocity",  # v_out = W / (rho_b A_out gate) (m/s), speed of the stream leaving
)
OUT_INDEX = {name: i for i, name in enumerate(OUT_NAMES)}


def stream_rng(seed: int, purpose: str) -> np.random.Generator:
    """Independent PCG64 stream for (seed, purpose); adding a purpose never shifts another."""
    key = zlib.crc32(purpose.encode("utf-8"))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), key])))


def gate_profile(
    t: np.ndarray, s: Scenario, surge_gain, surge_tau_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Gate opening fraction (0..1) and fraction x surge factor at times ``t`` (s).

    Linear opening/closing over ``gate.ramp_s``; after each opening the flow surges by
    ``1 + surge_gain exp(-(t - t_open)/surge_tau_s)``. ``surge_gain`` is a number, or a
    function of the opening's index (0, 1, ...) returning its gain.
    """
    g = s.gate
    frac = np.zeros_like(t)
    surge = np.ones_like(t)
    if g.first_open_s is None:
        return frac, frac.copy()
    if g.period_s is None:
        t_open = np.full_like(t, g.first_open_s)
        cyc = np.zeros_like(t)
    else:
        cyc = np.maximum(np.floor((t - g.first_open_s) / g.period_s), 0.0)
        t_open = g.first_open_s + cyc * g.period_s
    if callable(surge_gain):
        idx = cyc.astype(np.int64)
        gains = {int(k): float(surge_gain(int(k))) for k in np.unique(idx)}
        surge_gain = np.array([gains[int(k)] for k in idx]) if idx.size else np.zeros(0)
    since = t - t_open
    opening = np.clip(since / g.ramp_s, 0.0, 1.0)
    if g.open_s is not None:
        closing = np.clip(1.0 - (since - g.open_s) / g.ramp_s, 0.0, 1.0)
        opening = np.minimum(opening, closing)
    frac = np.where(since >= 0.0, opening, 0.0)
    surge = np.where(
        since >= 0.0, 1.0 + surge_gain * np.exp(-np.maximum(since, 0.0) / surge_tau_s), 1.0
    )
    return frac, frac * surge


def pulse_velocity_bound_m_s(pu) -> float:
    """Velocity scale (m/s) of the pulse impulse bound: sqrt(2 g de_y).

    In the slip-stick cycle (thesis 3.3, Roberts 2003) the dilating plug drops momentarily by the
    dynamic displacement de_y (Eq 3-9) and is then arrested. Gravity is the only driving force and
    wall friction only slows the drop, so the plug can reach at most the free-fall speed over
    de_y; the momentum the ore present can give the structure in one pulse lobe is therefore at
    most m_ore sqrt(2 g de_y) (0.49 m/s for de_y = 12 mm). ``Pulsation.impulse_velocity_m_s``
    overrides it when set.
    """
    if pu.impulse_velocity_m_s is not None:
        return float(pu.impulse_velocity_m_s)
    return math.sqrt(2.0 * G * pu.delta_eps_y_m)


@dataclass(frozen=True)
class RunVariation:
    """Run-to-run random factors drawn from the seed (moisture, wall abrasion, 5.2)."""

    flow_factor: float
    head_factor_min: float
    amplitude_factor: float


class DischargeModel:
    """Streaming discharge + pulsation model of one scenario and seed.

    ``step(n0, n1, stiffness)`` returns the outputs (``OUT_NAMES`` columns) on the grid
    points n0..n1-1 of spacing 1/rate_hz; calls must be contiguous (n0 = previous n1).
    """

    def __init__(self, scenario: Scenario, seed: int, rate_hz: float) -> None:
        s = scenario
        self.scenario = s
        self.rate_hz = float(rate_hz)
        dt = 1.0 / self.rate_hz
        fl, pu, b, ore, st = s.flow, s.pulsation, s.bin, s.ore, s.structure
        rv_rng = stream_rng(seed, "run-variation")
        z = rv_rng.standard_normal(3)
        self.variation = RunVariation(
            flow_factor=float(math.exp(fl.run_to_run_cov * z[0])),
            head_factor_min=float(
                min(0.95, fl.head_factor_min * math.exp(fl.head_run_to_run_cov * z[1]))
            ),
            amplitude_factor=float(math.exp(pu.run_amplitude_log_std * z[2])),
        )
        w_full = beverloo_flow_kg_s(
            ore.bulk_density_kg_m3,
            b.outlet_diameter_m,
            ore.particle_diameter_m,
            fl.beverloo_c,
            fl.beverloo_k,
            fl.beverloo_exponent,
        )
        self.w_full_kg_s = w_full * self.variation.flow_factor
        p = np.zeros(N_PARAMS)
        p[P_DT] = dt
        p[P_RHO] = ore.bulk_density_kg_m3
        p[P_W_FULL] = self.w_full_kg_s
        p[P_HEAD_MIN] = self.variation.head_factor_min
        p[P_HEAD_XC] = fl.head_transition_fraction
        p[P_HEAD_W] = fl.head_transition_width
        p[P_CAPACITY] = b.capacity_kg
        p[P_TAIL] = fl.tail_mass_kg
        a_ou = math.exp(-dt / fl.fluct_tau_s)
        p[P_OU_A] = a_ou
        p[P_OU_S] = fl.fluct_rel_std * math.sqrt(1.0 - a_ou * a_ou)
        p[P_PULSE_ON] = 1.0 if pu.enabled else 0.0
        p[P_MECH] = 0.0 if pu.mechanism == "slip-stick" else 1.0
        p[P_A_CYL] = b.cylinder_area_m2
        p[P_V_HOPPER] = b.hopper_volume_m3
        p[P_D_CYL] = b.cylinder_diameter_m
        p[P_MU] = math.tan(math.radians(ore.wall_friction_deg))
        p[P_KJ] = ore.lateral_pressure_ratio
        p[P_KD] = pu.dynamic_factor
        p[P_HS] = pu.shock_plane_ratio * b.cylinder_diameter_m / 3.0  # h_s = H_s / (m + 2)
        p[P_DEPS] = pu.delta_eps_y_m
        p[P_ARCH_F] = arch_collapse_frequency_hz(
            b.outlet_diameter_m, b.hopper_half_angle_deg, pu.arch_layer_m, pu.void_ratio_factor
        )
        p[P_AMP_REF] = pu.amplitude_ref_n * self.variation.amplitude_factor
        p[P_FLOW_REF] = pu.flow_ref_kg_s
        p[P_AMP_EXP] = pu.amplitude_exponent
        p[P_AMP_LOG] = pu.amplitude_log_std
        p[P_LAT] = pu.lateral_fraction
        p[P_ECC] = pu.torsion_ecc_m
        p[P_WFRAC] = pu.width_fraction
        p[P_WMAX] = pu.width_max_s
        p[P_JIT] = pu.period_jitter
        p[P_TMIN] = max(pu.min_period_s, 2.0 / MAX_PULSE_RATE_HZ)
        p[P_TMAX] = pu.max_period_s
        p[P_WMIN] = pu.min_flow_kg_s
        p[P_THRUST] = 1.0 if pu.momentum_thrust else 0.0
        p[P_A_OUT] = b.outlet_area_m2
        if s.feed is not None:
            p[P_FEED] = s.feed.rate_kg_s
            p[P_FEED_V] = math.sqrt(2.0 * G * s.feed.drop_height_m)
        p[P_MSTAT] = st.stationary_mass_kg
        p[P_RG2] = st.gyration_radius_m**2
        p[P_VBOUND] = pulse_velocity_bound_m_s(pu)
        self.params = p
        self.state = np.zeros(N_STATE)
        self.state[S_ORE] = s.initial_ore_kg
        self.ring = np.zeros((N_RING, N_RING_COLS))
        self.ring[:, 0] = -1e300  # expired
        self._rng_flow = stream_rng(seed, "flow-fluctuation")
        self._rng_pulse = stream_rng(seed, "pulses")
        self._prand = np.zeros((0, N_PULSE_RAND))
        self._prand_row0 = 0
        self._ep_mode = np.array(
            [{"z": 0, "x": 1, "y": 2, "rz": 3}[q.mode] for q in s.quakes] + [0], dtype=np.int64
        )
        self._ep_gain = np.array([q.gain for q in s.quakes] + [1.0])
        self._ep_axis = np.array([q.axis_fraction for q in s.quakes] + [0.0])
        self._ep_jit = np.array([q.jitter for q in s.quakes] + [0.0])
        self._ep_det = np.array([q.detuning for q in s.quakes] + [0.0])
        self._ep_lock = np.array([q.lock_strength for q in s.quakes] + [1.0])
        self.n_next = 0
        self._seed = int(seed)
        self._surge_cache: dict[int, float] = {}

    def surge_gain_of_opening(self, k: int) -> float:
        """Surge gain of gate opening ``k`` (0, 1, ...): ``flow.surge_gain``, or, with
        ``flow.surge_gain_range = (lo, hi)``, uniform in [lo, hi] from the seed and k (its own
        random stream per opening, so no other stream shifts and chunking does not matter)."""
        rng_range = self.scenario.flow.surge_gain_range
        if rng_range is None:
            return self.scenario.flow.surge_gain
        if k not in self._surge_cache:
            lo, hi = rng_range
            self._surge_cache[k] = lo + (hi - lo) * float(
                stream_rng(self._seed, f"surge-gain:{k}").random()
            )
        return self._surge_cache[k]

    def _ensure_pulse_table(self, n_steps: int) -> None:
        # Rows are drawn in fixed blocks of 1024 so row r holds the same numbers whatever the
        # chunking; consumed rows are dropped.
        count = int(self.state[S_COUNT])
        drop = count - self._prand_row0 - 2
        if drop > 4096:
            self._prand = self._prand[drop:]
            self._prand_row0 += drop
        need = count + int(n_steps / self.rate_hz * MAX_PULSE_RATE_HZ) + 8
        while self._prand_row0 + self._prand.shape[0] < need:
            blk = np.empty((1024, N_PULSE_RAND))
            blk[:, 0] = self._rng_pulse.standard_normal(1024)
            blk[:, 1] = self._rng_pulse.standard_normal(1024)
            blk[:, 2] = self._rng_pulse.random(1024)
            blk[:, 3] = self._rng_pulse.random(1024)
            blk[:, 4] = self._rng_pulse.standard_normal(1024)
            blk[:, 5] = self._rng_pulse.random(1024)
            self._prand = np.concatenate([self._prand, blk])

    def step(
        self, n0: int, n1: int, k_z: np.ndarray, k_x: np.ndarray, k_y: np.ndarray, k_rz: np.ndarray
    ) -> np.ndarray:
        """Outputs (n1 - n0, len(OUT_NAMES)) at grid points n0..n1-1; stiffness arrays alike."""
        if n0 != self.n_next:
            raise ValueError(
                f"discharge steps must be contiguous: expected n0={self.n_next}, got {n0}"
            )
        n = n1 - n0
        out = np.empty((n, len(OUT_NAMES)))
        if n <= 0:
            return out
        s = self.scenario
        t = np.arange(n0, n1, dtype=np.float64) / self.rate_hz
        gate, gmult = gate_profile(t, s, self.surge_gain_of_opening, s.flow.surge_tau_s)
        if s.feed is not None:
            feed_on = (t >= s.feed.start_s).astype(np.float64)
        else:
            feed_on = np.zeros(n)
        quake_ep = np.full(n, -1, dtype=np.int64)
        for j, q in enumerate(s.quakes):
            quake_ep[(t >= q.t_start_s) & (t < q.t_end_s)] = j
        xi = self._rng_flow.standard_normal(n)
        self._ensure_pulse_table(n)
        discharge_kernel(
            self.params,
            self.state,
            self.ring,
            n0,
            gate,
            gmult,
            feed_on,
            quake_ep,
            self._ep_mode,
            self._ep_gain,
            self._ep_axis,
            self._ep_jit,
            self._ep_det,
            self._ep_lock,
            np.ascontiguousarray(k_z, dtype=np.float64),
            np.ascontiguousarray(k_x, dtype=np.float64),
            np.ascontiguousarray(k_y, dtype=np.float64),
            np.ascontiguousarray(k_rz, dtype=np.float64),
            xi,
            self._prand,
            self._prand_row0,
            out,
        )
        self.n_next = n1
        return out


def simulate_discharge(
    scenario: Scenario, seed: int = 0, duration_s: float | None = None, rate_hz: float = 200.0
) -> dict[str, np.ndarray]:
    """Discharge-only run at constant (undamaged) stiffness: {"t": s, OUT_NAMES...: arrays}.

    Handy for flow calibration and tests (the pulses do not feed back on the flow, so the flow
    and mass histories equal the full simulator's at the same rate and seed).
    """
    s = scenario
    dur = s.duration_s if duration_s is None else float(duration_s)
    n = int(math.ceil(dur * rate_hz))
    st = s.structure
    kz = np.full(n, st.k_vertical_n_m)
    kx = kz * st.lateral_ratio_x
    ky = kz * st.lateral_ratio_y
    krz = kx * st.gyration_radius_m**2 * st.torsion_freq_ratio**2
    model = DischargeModel(s, seed, rate_hz)
    out = model.step(0, n, kz, kx, ky, krz)
    res = {"t": np.arange(n) / rate_hz}
    for i, name in enumerate(OUT_NAMES):
        res[name] = out[:, i].copy()
    return res


def discharge_duration_s(result: dict[str, np.ndarray], fraction: float = 0.99) -> float:
    """Time (s) from the first flow to the moment ``fraction`` of the initial ore has left."""
    w = result["flow"]
    t = result["t"]
    flowing = np.nonzero(w > 0)[0]
    if flowing.size == 0:
        return 0.0
    m0 = result["ore_mass"][0]
    done = np.nonzero(result["discharged_mass"] >= fraction * m0)[0]
    if done.size == 0:
        return math.inf
    return float(t[done[0]] - t[flowing[0]])
