"""Truth structural model: global modes of the bin + supports, integrated by RK4 in numba.

Degrees of freedom (relative to the ground; vertical positive DOWN, see drivers/scenarios.py):

    vertical  M(t) u'' + c_z u' + k_z(t) u = M(t) g + F_z(t) - M(t) a_gz(t)    (thesis Eq 6-7)
    lateral   M(t) x'' + c_x x' + k_x(t) x = F_x(t) - M(t) a_gx(t)             (Figure 6-1)
              M(t) y'' + c_y y' + k_y(t) y = F_y(t) - M(t) a_gy(t)
    torsion   J(t) th'' + c_rz th' + k_rz(t) th = T_z(t),  J = M r_g^2
    local     q'' + 2 zeta_l w_l q' + w_l^2 q = w_l^2 F_loc(t) / k_loc         (lower-hopper wall)

with M(t) = stationary mass + ore mass, c_i = 2 zeta sqrt(k_i M_i) re-evaluated at every stage
(Eq 6-5), u the total support deflection (static M g / k included) and a_g the ground
microtremor. The local hopper mode is one-way (it does not feed back on the global modes).

Written with the truth quantities of the simulator, disp = u - M g / k (dynamic displacement
about the instantaneous static equilibrium), vel = u' and acc = u'' + a_gz (absolute, what an
ideal accelerometer reads), the vertical equation is exactly the thesis' form

    M acc + c vel + k disp = F_z                                                  (Eq 6-7)

and the force through the supports (load-cell sum) is k u + c u' = M g + k disp + c vel.

Inputs are given on the truth grid t_n = n / rate and interpolated linearly inside each step;
each grid step is integrated by ``n_sub`` classical RK4 sub-steps (fourth order, the TRUTH
scheme; the agent's own Newmark integrator is checked against it). States at sample times that
fall between grid points (e.g. 2048 S/s accelerometers on a 2400 S/s grid) come from one extra
RK4 step of the right length from the preceding grid point (dense output).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers.constants import GRAVITY_M_S2 as G
from drivers.scenarios import Scenario

# input columns (per grid point)
I_M = 0  # total vibrating mass (kg)
I_KZ = 1  # stiffness (N/m, N m/rad for torsion)
I_KX = 2
I_KY = 3
I_KRZ = 4
I_FZ = 5  # vertical force incl. weight M g (N, positive down)
I_FX = 6
I_FY = 7
I_TZ = 8  # torque (N m)
I_FLOC = 9  # force driving the local hopper mode (N)
I_AGZ = 10  # ground acceleration (m/s^2; z positive down)
I_AGX = 11
I_AGY = 12
N_INPUTS = 13

# state / grid output layout: for each DOF (u, x, y, rz, q): position, velocity; grid output
# adds the relative acceleration after each pair.
N_DOF = 5
N_STATE = 2 * N_DOF
N_GRID_OUT = 3 * N_DOF

# packed parameters
Q_ZETA_Z = 0
Q_ZETA_X = 1
Q_ZETA_Y = 2
Q_ZETA_RZ = 3
Q_RG2 = 4
Q_WL = 5
Q_ZETA_L = 6
Q_KLOC = 7
N_QPARAMS = 8


@njit(cache=True)
def _rhs(s, a, inp0, inp1, q, d, acc):
    """Derivative of state ``s`` at fraction ``a`` of the step into ``d``; rel. accel. to acc."""
    m = inp0[I_M] + a * (inp1[I_M] - inp0[I_M])
    kz = inp0[I_KZ] + a * (inp1[I_KZ] - inp0[I_KZ])
    kx = inp0[I_KX] + a * (inp1[I_KX] - inp0[I_KX])
    ky = inp0[I_KY] + a * (inp1[I_KY] - inp0[I_KY])
    krz = inp0[I_KRZ] + a * (inp1[I_KRZ] - inp0[I_KRZ])
    fz = inp0[I_FZ] + a * (inp1[I_FZ] - inp0[I_FZ])
    fx = inp0[I_FX] + a * (inp1[I_FX] - inp0[I_FX])
    fy = inp0[I_FY] + a * (inp1[I_FY] - inp0[I_FY])
    tz = inp0[I_TZ] + a * (inp1[I_TZ] - inp0[I_TZ])
    fl = inp0[I_FLOC] + a * (inp1[I_FLOC] - inp0[I_FLOC])
    agz = inp0[I_AGZ] + a * (inp1[I_AGZ] - inp0[I_AGZ])
    agx = inp0[I_AGX] + a * (inp1[I_AGX] - inp0[I_AGX])
    agy = inp0[I_AGY] + a * (inp1[I_AGY] - inp0[I_AGY])
    j = m * q[Q_RG2]
    cz = 2.0 * q[Q_ZETA_Z] * math.sqrt(kz * m)
    cx = 2.0 * q[Q_ZETA_X] * math.sqrt(kx * m)
    cy = 2.0 * q[Q_ZETA_Y] * math.sqrt(ky * m)
    crz = 2.0 * q[Q_ZETA_RZ] * math.sqrt(krz * j)
    wl = q[Q_WL]
    acc[0] = (fz - m * agz - cz * s[1] - kz * s[0]) / m
    acc[1] = (fx - m * agx - cx * s[3] - kx * s[2]) / m
    acc[2] = (fy - m * agy - cy * s[5] - ky * s[4]) / m
    acc[3] = (tz - crz * s[7] - krz * s[6]) / j
    acc[4] = wl * wl * (fl / q[Q_KLOC] - s[8]) - 2.0 * q[Q_ZETA_L] * wl * s[9]
    for i in range(N_DOF):
        d[2 * i] = s[2 * i + 1]
        d[2 * i + 1] = acc[i]


@njit(cache=True)
def _rk4(s, a0, h_frac, dt, inp0, inp1, q, out, k1, k2, k3, k4, tmp, acc):
    """One RK4 step of length h_frac * dt from fraction a0 of the grid step: out = s(a0 + h)."""
    h = h_frac * dt
    _rhs(s, a0, inp0, inp1, q, k1, acc)
    for i in range(N_STATE):
        tmp[i] = s[i] + 0.5 * h * k1[i]
    _rhs(tmp, a0 + 0.5 * h_frac, inp0, inp1, q, k2, acc)
    for i in range(N_STATE):
        tmp[i] = s[i] + 0.5 * h * k2[i]
    _rhs(tmp, a0 + 0.5 * h_frac, inp0, inp1, q, k3, acc)
    for i in range(N_STATE):
        tmp[i] = s[i] + h * k3[i]
    _rhs(tmp, a0 + h_frac, inp0, inp1, q, k4, acc)
    for i in range(N_STATE):
        out[i] = s[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True)
def integrate_kernel(q, state, inp, dt, n_sub, samp_step, samp_frac, grid_out, samp_out):
    """Integrate n = inp.shape[0] - 1 grid steps from ``state`` (updated in place to t_n).

    q: (N_QPARAMS,) parameters; inp: (n + 1, N_INPUTS) inputs at the grid points of the steps
    and the one after; grid_out: (n, N_GRID_OUT) state and relative accelerations at the start
    of each step; samp_step/samp_frac: (m,) step index (non-decreasing) and fraction in [0, 1)
    of extra sample times; samp_out: (m, N_DOF) relative accelerations at those times.
    """
    n = inp.shape[0] - 1
    m = samp_step.shape[0]
    k1 = np.empty(N_STATE)
    k2 = np.empty(N_STATE)
    k3 = np.empty(N_STATE)
    k4 = np.empty(N_STATE)
    tmp = np.empty(N_STATE)
    acc = np.empty(N_DOF)
    deriv = np.empty(N_STATE)
    s_new = np.empty(N_STATE)
    s_samp = np.empty(N_STATE)
    js = 0
    hf = 1.0 / n_sub
    for i in range(n):
        inp0 = inp[i]
        inp1 = inp[i + 1]
        _rhs(state, 0.0, inp0, inp1, q, deriv, acc)
        for d in range(N_DOF):
            grid_out[i, 3 * d] = state[2 * d]
            grid_out[i, 3 * d + 1] = state[2 * d + 1]
            grid_out[i, 3 * d + 2] = acc[d]
        while js < m and samp_step[js] == i:
            fr = samp_frac[js]
            if fr <= 0.0:
                for d in range(N_DOF):
                    samp_out[js, d] = acc[d]
            else:
                _rk4(state, 0.0, fr, dt, inp0, inp1, q, s_samp, k1, k2, k3, k4, tmp, acc)
                _rhs(s_samp, fr, inp0, inp1, q, deriv, acc)
                for d in range(N_DOF):
                    samp_out[js, d] = acc[d]
            js += 1
        for j in range(n_sub):
            _rk4(state, j * hf, hf, dt, inp0, inp1, q, s_new, k1, k2, k3, k4, tmp, acc)
            for k in range(N_STATE):
                state[k] = s_new[k]


def structure_params(s: Scenario) -> np.ndarray:
    """Packed parameter vector for :func:`integrate_kernel` from a scenario."""
    st = s.structure
    q = np.zeros(N_QPARAMS)
    z_lat = st.zeta if st.lateral_zeta is None else st.lateral_zeta
    q[Q_ZETA_Z] = st.zeta
    q[Q_ZETA_X] = z_lat
    q[Q_ZETA_Y] = z_lat
    q[Q_ZETA_RZ] = z_lat
    q[Q_RG2] = st.gyration_radius_m**2
    q[Q_WL] = 2.0 * math.pi * st.hopper_local_freq_hz
    q[Q_ZETA_L] = st.hopper_local_zeta
    q[Q_KLOC] = st.hopper_local_stiffness_ratio * st.k_vertical_n_m
    return q


def substeps_for(rate_hz: float, max_freq_hz: float, max_omega_dt: float = 0.06) -> int:
    """RK4 sub-steps per grid step so that omega_max * h <= ``max_omega_dt`` (at least 2)."""
    w_dt = 2.0 * math.pi * max_freq_hz / rate_hz
    return max(2, int(math.ceil(w_dt / max_omega_dt)))


def stiffness_histories(s: Scenario, t: np.ndarray) -> dict[str, np.ndarray]:
    """Stiffness of each global mode at times ``t`` (s): keys "z", "x", "y" (N/m), "rz" (N m/rad).

    Each :class:`~drivers.scenarios.StiffnessLoss` multiplies the stiffness of its modes by
    (1 - fraction) with a linear ramp over ``ramp_s`` starting at ``t_s``.
    """
    st = s.structure
    kz0 = st.k_vertical_n_m
    base = {
        "z": kz0,
        "x": kz0 * st.lateral_ratio_x,
        "y": kz0 * st.lateral_ratio_y,
        "rz": kz0 * st.lateral_ratio_x * st.gyration_radius_m**2 * st.torsion_freq_ratio**2,
    }
    out = {k: np.full(t.shape, v, dtype=np.float64) for k, v in base.items()}
    for loss in s.stiffness_losses:
        ramp = np.clip((t - loss.t_s) / loss.ramp_s, 0.0, 1.0)
        factor = 1.0 - loss.fraction * ramp
        for mode in loss.modes:
            out[mode] = out[mode] * factor
    return out


def integrate_vertical(
    mass_kg: np.ndarray,
    stiffness_n_m: np.ndarray,
    force_n: np.ndarray,
    rate_hz: float,
    zeta: float,
    disp0_m: float = 0.0,
    vel0_m_s: float = 0.0,
    n_sub: int = 4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertical SDOF M(t) y'' + 2 zeta sqrt(k M) y' + k(t) y = F(t) with the truth RK4 kernel.

    Arrays (n,) on the grid t = i / rate_hz (inputs linear between samples; no gravity).
    Returns (disp m, vel m/s, acc m/s^2) at the same n grid points (the last one is the
    state after n - 1 steps). For tests and for checking other integrators against the truth.
    """
    mass = np.asarray(mass_kg, dtype=np.float64)
    n = mass.shape[0]
    if n < 2 or np.shape(stiffness_n_m) != (n,) or np.shape(force_n) != (n,):
        raise ValueError(
            "mass_kg, stiffness_n_m and force_n must be 1-D arrays of equal length >= 2"
        )
    if np.any(mass <= 0) or np.any(np.asarray(stiffness_n_m) <= 0):
        raise ValueError("mass_kg and stiffness_n_m must be > 0")
    inp = np.zeros((n + 1, N_INPUTS))
    inp[:n, I_M] = mass
    inp[:n, I_KZ] = stiffness_n_m
    inp[:n, I_FZ] = force_n
    inp[n] = inp[n - 1]
    inp[:, I_KX] = inp[:, I_KY] = inp[:, I_KRZ] = 1.0
    q = np.zeros(N_QPARAMS)
    q[Q_ZETA_Z] = zeta
    q[Q_RG2] = 1.0
    q[Q_WL] = 1.0
    q[Q_KLOC] = 1.0
    state = np.zeros(N_STATE)
    state[0] = disp0_m
    state[1] = vel0_m_s
    grid = np.empty((n, N_GRID_OUT))
    empty_i = np.zeros(0, dtype=np.int64)
    empty_f = np.zeros(0)
    integrate_kernel(
        q, state, inp, 1.0 / rate_hz, int(n_sub), empty_i, empty_f, grid, np.zeros((0, N_DOF))
    )
    return grid[:, 0].copy(), grid[:, 1].copy(), grid[:, 2].copy()


def natural_frequency_hz(
    stiffness_n_m: float | np.ndarray, mass_kg: float | np.ndarray
) -> float | np.ndarray:
    """Undamped natural frequency sqrt(k / M) / (2 pi) (Hz)."""
    return np.sqrt(np.asarray(stiffness_n_m) / np.asarray(mass_kg)) / (2.0 * math.pi)


def static_deflection_m(mass_kg: float, stiffness_n_m: float) -> float:
    """Static support deflection M g / k (m)."""
    return mass_kg * G / stiffness_n_m
