"""Equation-of-motion residuals on what is measured, and the online support monitor.

Newton for the vertical mode with the load cells between bin and frame (thesis 4.5, 6.2)::

    M(t) y'' = F - R,      R = k y + c y'     (frame reaction, read by the load cells)

so the excitation ``F`` is not measured on its own. Everything here is defined on measured
quantities, forces and motion passed through the same band filter (agent/monitor/motion.py): the
quake band ``B`` (0.2-60 Hz) for (b) and (c), the identification band ``B1`` (1-60 Hz) for (a) and
the identification, whose higher corner keeps out the static-sag jumps (see MonitorConfig):

(a) support residual       r = R - (k y + c y')          y, y' from the accelerometers beside the
                                                          load cells; ~0 for a healthy model, a
                                                          stiffness loss leaves (k_true - k) y
(b) reconstructed excitation   F = M y'' + R             level and spectrum feed the alerts
(c) thesis mode (Figures 6-10/6-11): Eq 6-7 driven by the load-cell dynamic force R,
    ``M yp'' + c yp' + k yp = R``, predicted acceleration ``yp''`` against the measured ``y''``.

Normalisations (dimensionless, so one threshold fits a 2.5 t model bin and a 2000 t TLO):

(a) ``eps_s = rms_w(r) / rms_w(k y + c y')``: for a pure stiffness error it equals
    ``|k_true - k| / k``, so 0.3 means "30 % stiffness change";
(b) ``F / (M g)``: the dynamic load factor (excitation as a fraction of the current weight);
(c) ``eps_t = rms_w(yp'' - y'') / rms_w(y'')``.

``rms_w`` is an exponentially weighted RMS with time constant ``window_s``; denominators are
floored at the noise level so that a quiet bin gives small numbers, not 0/0, and a sample is
marked ``excited`` when the model force is at least ``min_snr`` times the noise floor.

Physics note on (c): with ``R = k y + c y'`` the thesis mode solves
``yp = H(s) y`` with ``H = (c s + k) / (M s^2 + c s + k)``, the SDOF transmissibility: below the
natural frequency (the quake band, <2 Hz, against f_n = 6.6-25.7 Hz on the model bin) ``H ~ 1``,
which is why computed and measured accelerations agree in the thesis; near f_n it amplifies by
~1/(2 zeta). The comparison is therefore a consistency check, not a test of M or F.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy import signal

from agent.monitor import eom, identify, mass, motion
from drivers.constants import GRAVITY_M_S2
from drivers.errors import SiloquakeError


class ResidualConfigError(SiloquakeError, ValueError):
    """Invalid residual / monitor settings or inputs."""


# --------------------------------------------------------------------------------------------
# Pointwise definitions
# --------------------------------------------------------------------------------------------


def support_residual(
    reaction_n: np.ndarray,
    disp_m: np.ndarray,
    vel_m_s: np.ndarray,
    stiffness_n_m: float | np.ndarray,
    damping_n_s_m: float | np.ndarray,
) -> np.ndarray:
    """(a) ``r = R - (k y + c y')`` in N (all inputs band-filtered alike, same time base)."""
    return np.asarray(reaction_n) - (
        np.asarray(stiffness_n_m) * disp_m + np.asarray(damping_n_s_m) * vel_m_s
    )


def reconstructed_excitation(
    mass_kg: float | np.ndarray, acc_m_s2: np.ndarray, reaction_n: np.ndarray
) -> np.ndarray:
    """(b) ``F = M y'' + R`` in N (Newton for the bin on its load cells)."""
    return np.asarray(mass_kg) * acc_m_s2 + np.asarray(reaction_n)


def load_factor(
    excitation_n: np.ndarray, mass_kg: float | np.ndarray, gravity_m_s2: float = GRAVITY_M_S2
) -> np.ndarray:
    """(b) normalised: ``F / (M g)``, the excitation as a fraction of the current weight."""
    return np.asarray(excitation_n) / (np.asarray(mass_kg) * gravity_m_s2)


def excitation_spectrum(
    load_factor_values: np.ndarray, rate_hz: float, segment_s: float = 4.0
) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of the normalised excitation: (frequency Hz, PSD 1/Hz). Hann, 50 % overlap."""
    x = np.asarray(load_factor_values, dtype=float)
    x = x[np.isfinite(x)]
    nper = int(min(x.size, max(8, round(segment_s * rate_hz))))
    if nper < 8:
        return np.empty(0), np.empty(0)
    return signal.welch(x, fs=rate_hz, nperseg=nper, detrend="constant")


@njit(cache=True)
def _ew_ms_kernel(x: np.ndarray, a: float, state: np.ndarray, out: np.ndarray) -> None:
    s = state[0]
    for i in range(x.shape[0]):
        v = x[i]
        if np.isfinite(v):
            s = (1.0 - a) * s + a * v * v
        out[i] = s
    state[0] = s


class EwRms:
    """Streaming exponentially weighted RMS with time constant ``window_s`` at ``rate_hz``."""

    def __init__(self, rate_hz: float, window_s: float) -> None:
        if not (rate_hz > 0 and window_s > 0):
            raise ResidualConfigError("rate_hz and window_s must be positive")
        self.a = float(min(1.0, 1.0 / (rate_hz * window_s)))
        self.state = np.zeros(1)

    def update(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.empty_like(x)
        _ew_ms_kernel(x, self.a, self.state, out)
        return np.sqrt(out)


def normalised_ratio(num_rms: np.ndarray, den_rms: np.ndarray, floor: float) -> np.ndarray:
    """``num / sqrt(den^2 + floor^2)``: the floored ratio used by (a) and (c)."""
    return np.asarray(num_rms) / np.sqrt(np.asarray(den_rms) ** 2 + floor * floor)


# --------------------------------------------------------------------------------------------
# (c) thesis mode
# --------------------------------------------------------------------------------------------


class ThesisComparison:
    """Eq 6-7 driven by the load-cell dynamic force, predicted vs measured acceleration.

    As in thesis 6.3-6.4: ``M(t) = stationary + remaining ore``, ``c = 2 zeta sqrt(k M)``, the
    force is the load-cell sum minus the weight (here: the band-filtered sum), the measured
    acceleration the mean of the accelerometers beside the load cells. ``update`` returns the
    predicted acceleration (m/s^2) on the given nodes.
    """

    def __init__(self, stiffness_n_m: float, damping_ratio: float, form: str = "thesis") -> None:
        self.k = float(stiffness_n_m)
        self.zeta = float(damping_ratio)
        self.eom = eom.StreamingEom(form=form)

    def update(self, time_s: np.ndarray, mass_kg: np.ndarray, reaction_n: np.ndarray) -> np.ndarray:
        _, _, a = self.eom.update(time_s, mass_kg, reaction_n, self.k, self.zeta)
        return a


# --------------------------------------------------------------------------------------------
# Online monitor
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MonitorConfig:
    """Settings of :class:`SupportMonitor` (SI).

    stationary_mass_kg, stiffness_n_per_m, damping_ratio : the nominal model (Table 6-2 / 6-5).
    capacity_kg : bin capacity (mass-estimator thresholds and tolerances).
    tare_kg : mass on the load cells with the bin empty; default = stationary mass.
    band : shared band filter of the excitation, load factor and thesis mode (quake band).
    ident_band : band of the support residual and the identification; its higher low corner
        keeps out the static-sag changes (``M g / k`` when the mass or the stiffness changes),
        which the accelerometers see but ``k(t) y`` of a band-filtered ``y`` does not reproduce
        (band filtering does not commute with a time-varying ``k``).
    grid_decimation : force samples per common-grid sample.
    window_s : time constant of the RMS windows for the normalisations (s).
    memory_s : RLS forgetting time (s).
    load_cell_noise_n : RMS noise of the band-filtered load-cell sum (N), floors the ratios;
        default ``2e-4 * capacity * g`` (load cells rated near the bin capacity, 2e-4 of
        rated RMS noise, HBM class C3 order of magnitude).
    min_snr : ``excited`` needs the model force RMS above ``min_snr`` x the noise floor.
    """

    stationary_mass_kg: float
    stiffness_n_per_m: float
    damping_ratio: float
    capacity_kg: float
    tare_kg: float | None = None
    band: motion.BandDesign = field(default_factory=motion.BandDesign)
    ident_band: motion.BandDesign = field(default_factory=lambda: motion.BandDesign(band_lo_hz=1.0))
    grid_decimation: int = 5
    window_s: float = 2.0
    memory_s: float = 2.0
    load_cell_noise_n: float | None = None
    min_snr: float = 5.0
    form: str = "thesis"
    mass: mass.MassConfig | None = None

    def mass_config(self) -> mass.MassConfig:
        if self.mass is not None:
            return self.mass
        tare = self.stationary_mass_kg if self.tare_kg is None else self.tare_kg
        return mass.MassConfig(capacity_kg=self.capacity_kg, tare_kg=tare)

    @property
    def noise_floor_n(self) -> float:
        if self.load_cell_noise_n is not None:
            return float(self.load_cell_noise_n)
        return 2e-4 * self.capacity_kg * GRAVITY_M_S2


@dataclass
class MonitorBlock:
    """Monitor outputs on the common grid (arrays (n,)) plus the mass block."""

    time_s: np.ndarray
    mass_kg: np.ndarray  # total vibrating mass M = stationary + ore estimate
    acc_m_s2: np.ndarray  # band-filtered mean acceleration beside the load cells
    vel_m_s: np.ndarray
    disp_m: np.ndarray
    reaction_n: np.ndarray  # band-filtered load-cell sum (dynamic reaction R)
    residual_n: np.ndarray  # (a) with the nominal k, c
    residual_norm: np.ndarray  # (a) normalised
    excitation_n: np.ndarray  # (b)
    load_factor: np.ndarray  # (b) normalised
    load_factor_rms: np.ndarray
    thesis_acc_m_s2: np.ndarray  # (c) predicted
    thesis_error_norm: np.ndarray  # (c) normalised
    stiffness_n_m: np.ndarray  # identified
    stiffness_sigma_n_m: np.ndarray
    damping_n_s_m: np.ndarray
    damping_ratio: np.ndarray
    natural_freq_hz: np.ndarray  # sqrt(k_id / M) / 2 pi
    natural_freq_nominal_hz: np.ndarray  # sqrt(k_nominal / M) / 2 pi
    excited: np.ndarray  # bool
    mass_block: mass.MassBlock | None = None

    @staticmethod
    def concat(blocks: Sequence[MonitorBlock]) -> MonitorBlock:
        names = [n for n in MonitorBlock.__dataclass_fields__ if n != "mass_block"]
        out = MonitorBlock(**{n: np.concatenate([getattr(b, n) for b in blocks]) for n in names})
        mbs = [b.mass_block for b in blocks if b.mass_block is not None]
        out.mass_block = mass.MassBlock.concat(mbs) if mbs else None
        return out


class SupportMonitor:
    """Streaming pipeline: load cells + accelerometers beside them -> mass, motion, residuals,
    reconstructed excitation, thesis comparison, identified stiffness/damping, f_n(t).

    Parameters
    ----------
    config : :class:`MonitorConfig`.
    force_rate_hz : load-cell sample rate (S/s); the common grid is this divided by
        ``config.grid_decimation`` (block means).
    accel_rate_hz : accelerometer sample rate (S/s).
    highpass_corners_hz : AC-coupling corners of the accelerometer channels (Hz), undone in band.
    tray_rate_hz : tray weighing rate (S/s).

    ``update(lc_sum_n, lc_t0_s, accel_m_s2, accel_t0_s, tray_kg=None, tray_t0_s=None)``: the
    load-cell sum block (n_f,), the accelerometer block (n_a,) or (n_a, ch) (averaged over
    channels, as in thesis 6.3), each with the time of its first sample. Returns the grid samples
    that both streams now cover.
    """

    def __init__(
        self,
        config: MonitorConfig,
        force_rate_hz: float,
        accel_rate_hz: float,
        highpass_corners_hz: Sequence[float] = (),
        tray_rate_hz: float = 10.0,
    ) -> None:
        self.cfg = config
        if config.form not in eom.FORMS:
            raise ResidualConfigError(f"form must be one of {eom.FORMS}")
        self.fr = float(force_rate_hz)
        self.ar = float(accel_rate_hz)
        self.d = int(config.grid_decimation)
        if self.d < 1:
            raise ResidualConfigError("grid_decimation must be >= 1")
        self.grid_rate_hz = self.fr / self.d
        self.motion = motion.MotionIntegrator(self.ar, highpass_corners_hz, config.band)
        self.force_band = motion.ForceBand(self.fr, config.band)
        self.motion_id = motion.MotionIntegrator(self.ar, highpass_corners_hz, config.ident_band)
        self.force_id = motion.ForceBand(self.fr, config.ident_band)
        for b in (config.band, config.ident_band):
            if self.grid_rate_hz <= 2 * b.band_hi_hz:
                raise ResidualConfigError(
                    f"grid rate {self.grid_rate_hz} Hz must exceed 2 x band_hi_hz "
                    f"({b.band_hi_hz} Hz)"
                )
        mcfg = config.mass_config()
        self.mass = mass.MassEstimator(mcfg, self.grid_rate_hz, tray_rate_hz)
        m_nominal = config.stationary_mass_kg + 0.5 * config.capacity_kg
        c_ref = float(eom.damping_coefficient(max(config.damping_ratio, 0.01),
                                              config.stiffness_n_per_m, m_nominal))  # fmt: skip
        self.ident = identify.StiffnessIdentifier(
            self.grid_rate_hz, config.stiffness_n_per_m, c_ref, memory_s=config.memory_s,
            noise_floor_n=config.noise_floor_n,
            min_excitation_n=config.min_snr * config.noise_floor_n,
        )  # fmt: skip
        self.thesis = ThesisComparison(config.stiffness_n_per_m, config.damping_ratio, config.form)
        self._rms = {
            name: EwRms(self.grid_rate_hz, config.window_s)
            for name in ("res", "model", "lf", "terr", "acc")
        }
        # force-rate buffers (raw sum, band-filtered sum), starting at sample index _f_i0 of a
        # stream whose sample 0 is at _f_t0; the accel-rate motion buffer likewise. Times come
        # from these whole indices, never from sums of block lengths, so that they are the same
        # whatever the blocks were
        self._f_raw = np.empty(0)
        self._f_band = np.empty((0, 2))
        self._f_i0: int | None = None
        self._f_t0 = 0.0
        self._a_buf = np.empty((0, 6))
        self._a_t0: float | None = None
        self._a_i0 = 0
        self._mass_ready = np.empty(0, dtype=np.int64)  # grid index from which each is known
        self._mass_m = np.empty(0)  # live ore-mass estimates (kg)
        self._g_done = 0  # grid samples processed
        # with the tare taken from the data, no estimate exists before its period is complete
        tare_n = int(mcfg.tare_calibration_s * self.grid_rate_hz) if mcfg.tare_kg is None else 0
        self._tare_ready_g = tare_n - 1
        # ... nor before the live filter's start fit ends (agent.monitor.mass start_fit_s)
        self._first_ready_g = max(self._tare_ready_g, self.mass.start_n * self.mass.decim - 1)
        self._mass_seen = False
        self._ore_last = 0.5 * config.capacity_kg

    # ---------------------------------------------------------------------------------------
    def update(
        self,
        lc_sum_n: np.ndarray,
        lc_t0_s: float,
        accel_m_s2: np.ndarray,
        accel_t0_s: float,
        tray_kg: np.ndarray | None = None,
        tray_t0_s: float | None = None,
    ) -> MonitorBlock:
        lc = np.asarray(lc_sum_n, dtype=np.float64)
        acc = np.asarray(accel_m_s2, dtype=np.float64)
        if acc.ndim == 2:
            acc = np.nanmean(acc, axis=1) if acc.shape[1] > 1 else acc[:, 0]
        if lc.ndim != 1 or acc.ndim != 1:
            raise ResidualConfigError("lc_sum_n must be (n,), accel_m_s2 (n,) or (n, ch)")
        # --- force side
        if self._f_i0 is None:
            self._f_t0 = float(lc_t0_s)
            self._f_i0 = 0
        if lc.size:
            self._f_raw = np.concatenate([self._f_raw, lc])
            fb = np.column_stack([self.force_band.update(lc), self.force_id.update(lc)])
            self._f_band = np.concatenate([self._f_band, fb])
        # --- motion side
        if acc.size:
            m = self.motion.update(acc)
            mi = self.motion_id.update(acc)
            if self._a_t0 is None:
                self._a_t0 = float(accel_t0_s)
            cols = [m.acc_m_s2, m.vel_m_s, m.disp_m, mi.acc_m_s2, mi.vel_m_s, mi.disp_m]
            self._a_buf = np.concatenate([self._a_buf, np.column_stack(cols)], axis=0)
        if tray_kg is not None:
            self.mass._hold_tray(tray_kg, tray_t0_s)
        return self._process()

    def _process(self) -> MonitorBlock:
        if self._a_t0 is None or self._a_buf.shape[0] < 2:
            return self._empty()
        # force samples covered by the accelerometer buffer (interpolation needs both sides)
        t_a_end = self._a_t0 + (self._a_i0 + self._a_buf.shape[0] - 1) / self.ar
        n_f_cov = int(np.floor((t_a_end - self._f_t0) * self.fr)) + 1 - self._f_i0
        n_f = min(self._f_raw.size, n_f_cov)
        n_grid = n_f // self.d if n_f > 0 else 0
        if n_grid <= 0:
            return self._empty()
        nf = n_grid * self.d
        i_f = self._f_i0 + np.arange(nf)
        t_f = self._f_t0 + i_f / self.fr
        # positions in the motion stream's samples (whole part exact, hence as for any blocks)
        pos = (t_f - self._a_t0) * self.ar
        mot = motion.resample_linear(float(self._a_i0), 1.0, self._a_buf, pos)
        mot = mot.reshape(n_grid, self.d, 6).mean(axis=1)
        raw = self._f_raw[:nf].reshape(n_grid, self.d).mean(axis=1)
        bands = self._f_band[:nf].reshape(n_grid, self.d, 2).mean(axis=1)
        band, band_id = bands[:, 0], bands[:, 1]
        t_g = self._f_t0 + (i_f[:: self.d] + 0.5 * (self.d - 1)) / self.fr
        # consume
        self._f_raw = self._f_raw[nf:]
        self._f_band = self._f_band[nf:]
        self._f_i0 += nf
        t_next = self._f_t0 + self._f_i0 / self.fr
        keep_from = int(np.floor((t_next - self._a_t0) * self.ar)) - 1 - self._a_i0
        if keep_from > 0:
            self._a_buf = self._a_buf[keep_from:]
            self._a_i0 += keep_from
        acc, vel, disp = mot[:, 0], mot[:, 1], mot[:, 2]
        vel_id, disp_id = mot[:, 4], mot[:, 5]
        cfg = self.cfg
        # --- identification (uses only motion and reaction, identification band)
        idf = self.ident.update(disp_id, vel_id, band_id)
        # --- mass (live estimate: no latency; M(t) changes slowly against the vibration)
        mb = self.mass.update(raw, float(t_g[0]))
        ore = self._ore(mb, raw)
        m_tot = cfg.stationary_mass_kg + np.maximum(ore, 0.0)
        c_nom = eom.damping_coefficient(cfg.damping_ratio, cfg.stiffness_n_per_m, m_tot)
        model_force = cfg.stiffness_n_per_m * disp_id + c_nom * vel_id
        res = band_id - model_force
        floor = cfg.noise_floor_n
        res_rms = self._rms["res"].update(res)
        model_rms = self._rms["model"].update(model_force)
        res_norm = normalised_ratio(res_rms, model_rms, floor)
        exc = reconstructed_excitation(m_tot, acc, band)
        lf = load_factor(exc, m_tot)
        lf_rms = self._rms["lf"].update(lf)
        a_pred = self.thesis.update(t_g, m_tot, band)
        terr_rms = self._rms["terr"].update(a_pred - acc)
        acc_rms = self._rms["acc"].update(acc)
        acc_floor = floor / m_tot
        t_norm = terr_rms / np.sqrt(acc_rms**2 + acc_floor**2)
        k_id = idf.stiffness_n_m
        return MonitorBlock(
            time_s=t_g, mass_kg=m_tot, acc_m_s2=acc, vel_m_s=vel, disp_m=disp, reaction_n=band,
            residual_n=res, residual_norm=res_norm, excitation_n=exc, load_factor=lf,
            load_factor_rms=lf_rms, thesis_acc_m_s2=a_pred, thesis_error_norm=t_norm,
            stiffness_n_m=k_id, stiffness_sigma_n_m=idf.stiffness_sigma_n_m,
            damping_n_s_m=idf.damping_n_s_m, damping_ratio=idf.damping_ratio(m_tot),
            natural_freq_hz=idf.natural_frequency_hz(m_tot),
            natural_freq_nominal_hz=eom.natural_frequency_hz(cfg.stiffness_n_per_m, m_tot),
            excited=model_rms > cfg.min_snr * floor, mass_block=mb,
        )  # fmt: skip

    def _ore(self, mb: mass.MassBlock, raw: np.ndarray) -> np.ndarray:
        """Ore mass (kg) on the newest grid samples (``raw``: their load-cell sum, N): at each,
        the newest live estimate complete by then (held: carried forward with the filter's
        dM/dt made the f_n error of tests/monitor/test_residual.py larger, the pulses being in
        that rate). An estimate of estimator sample j is complete at the last grid sample it
        averages, and not before the tare calibration and the live filter's start fit end; so
        the value at a grid sample never depends on how the blocks were cut (an interpolation
        between estimates would, at each call's end). The hold lags by up to 1.5 estimator
        intervals (30 ms; 0.06 % of M at full scale). Before the first estimate: the sum less
        the tare once known, else half the capacity."""
        g1 = self._g_done + raw.size  # grid samples done after this call
        d = self.mass.decim
        if mb.live_time_s.size:
            j1 = self.mass._g_next
            j = np.arange(j1 - mb.live_time_s.size, j1)
            ready = np.maximum((j + 1) * d - 1, self._first_ready_g)
            # (bounded by the trim below: one call's estimates and the one before them)
            self._mass_ready = np.concatenate([self._mass_ready, ready])
            self._mass_m = np.concatenate([self._mass_m, mb.live_ore_mass_kg])
        g = np.arange(self._g_done, g1)
        k = np.searchsorted(self._mass_ready, g, side="right") - 1
        before = np.full(raw.size, self._ore_last)
        if self.mass.tare_kg is not None:
            seen = raw / self.mass.cfg.gravity_m_s2 - self.mass.tare_kg
            before = np.where(g >= self._tare_ready_g, seen, before)
        ore = before
        if self._mass_m.size:
            ore = np.where(k >= 0, self._mass_m[np.maximum(k, 0)], before)
        # estimates older than every grid sample still to come are not needed again
        old = np.searchsorted(self._mass_ready, g1, side="right") - 1
        if old > 0:
            self._mass_ready, self._mass_m = self._mass_ready[old:], self._mass_m[old:]
        self._g_done = g1
        return ore

    def _empty(self) -> MonitorBlock:
        e = np.empty(0)
        names = [n for n in MonitorBlock.__dataclass_fields__ if n != "mass_block"]
        blk = MonitorBlock(**{n: e for n in names})
        blk.excited = np.empty(0, dtype=bool)
        return blk
