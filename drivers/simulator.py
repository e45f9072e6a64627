"""Stateful streaming simulator: ore discharge + structure truth + NI/HBM measurement chains.

``Simulator(scenario, seed).advance(t_end_s)`` returns every sample of every stream whose sample
time k / rate lies in [previous t_end, t_end_s): the set-up's accelerometers (m/s^2, 16 at
2048 S/s by default), 4 load cells (N, 2400 S/s; none in the spectrum set-up), the tray (kg,
10 S/s, model bin only) and the ground truth (at the force rate) on one synchronised clock
(sample k of a stream is at t = k / rate). Results depend only on (scenario, seed, rates): any
chunking gives bit-identical streams.

What the load cells measure: each cell sits between a bin leg and the frame bracket, so the four
together carry the force that physically passes into the frame, i.e. the spring and damper force
of the supports k u + c u' = M g + k disp + c vel (truth names), shared by position, plus the
rocking couple of the lateral sway. This is NOT the excitation F of Eq 6-7 (thesis 6.3 treated
the load-cell dynamic force as the excitation; the estimators deal with the difference).

The tray receives the discharged ore after the free-fall delay t_f = sqrt(2 h / g); its beams
read the landed mass plus the impact force of the falling stream (W t_f in kg), so for steady
flow the in-flight mass is accounted for and bin + tray readings add up to the initial ore.
See docs/simulator.md for the physics, the assumptions and the limits.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from drivers.constants import GRAVITY_M_S2 as G
from drivers.discharge import OUT_INDEX, DischargeModel, stream_rng
from drivers.errors import SiloquakeError
from drivers.instruments import (
    OVER_RANGE,
    SATURATED,
    SENSOR_FAULT,
    AccelChain,
    FaultInjector,
    LoadCellChain,
    TrayChain,
)
from drivers.layout import (
    SensorSpec,
    accel_ground_projection,
    accel_participation,
    load_cell_ids,
    load_cell_positions,
    sensor_table,
)
from drivers.scenarios import Scenario, scenario_events
from drivers.structure import (
    I_AGX,
    I_AGY,
    I_AGZ,
    I_FLOC,
    I_FX,
    I_FY,
    I_FZ,
    I_KRZ,
    I_KX,
    I_KY,
    I_KZ,
    I_M,
    I_TZ,
    N_DOF,
    N_GRID_OUT,
    N_INPUTS,
    N_STATE,
    integrate_kernel,
    stiffness_histories,
    structure_params,
    substeps_for,
)

__all__ = [
    "OVER_RANGE",
    "SATURATED",
    "SENSOR_FAULT",
    "TRUTH_UNITS",
    "SimChunk",
    "Simulator",
    "SimulatorError",
    "StreamChunk",
]


class SimulatorError(SiloquakeError, ValueError):
    """Invalid simulator argument (rates, seed, times)."""


@dataclass
class StreamChunk:
    """Consecutive samples of one stream."""

    first_index: int  # index of samples[0] since t = 0 (sample k is at t = k / rate)
    samples: np.ndarray  # float64, shape (n,)
    flags: np.ndarray  # uint8 per sample, bits: 1 SATURATED, 2 OVER_RANGE, 4 SENSOR_FAULT


@dataclass
class SimChunk:
    """All samples with time in [t_start_s, t_end_s)."""

    t_start_s: float
    t_end_s: float
    measured: dict[str, StreamChunk]  # keyed by SensorSpec.channel_id
    truth: dict[str, StreamChunk]  # keyed by truth name, all at truth_rate_hz


TRUTH_UNITS: dict[str, str] = {
    "ore_mass": "kg",  # ore in the bin
    "flow": "kg/s",  # discharge rate, positive discharging
    "excitation": "N",  # vertical F(t) of Eq 6-7 (pulses + momentum thrust + feed impact), +down
    "disp": "m",  # vertical dynamic displacement about the static equilibrium, +down
    "vel": "m/s",  # vertical velocity, +down
    "acc": "m/s^2",  # vertical absolute acceleration, +down
    "disp_x": "m",
    "disp_y": "m",
    "rot_z": "rad",
    "natural_freq": "Hz",  # sqrt(k / M) / (2 pi), vertical
    "stiffness": "N/m",  # vertical k(t), shows injected losses
    "tray_mass": "kg",  # ore landed in the tray (wagon for the full-scale bin)
    "total_mass": "kg",  # M(t) = stationary + ore
    "damping": "N s/m",  # c(t) = 2 zeta sqrt(k M)
    "disp_total": "m",  # total support deflection u = disp + M g / k
    "support_force": "N",  # k u + c u' = M g + k disp + c vel (what the load cells sum to)
    "vel_x": "m/s",
    "vel_y": "m/s",
    "acc_x": "m/s^2",  # absolute
    "acc_y": "m/s^2",
    "rot_z_vel": "rad/s",
    "rot_z_acc": "rad/s^2",
    "excitation_x": "N",
    "excitation_y": "N",
    "torque_z": "N m",
    "thrust": "N",  # -W v_out (Sommerfeld term), part of "excitation"
    "feed_impact": "N",  # conveyor stream impact, part of "excitation"
    "hopper_local": "m",  # local lower-hopper wall deflection
    "ground_acc_z": "m/s^2",  # microtremor, +down
    "ground_acc_x": "m/s^2",
    "ground_acc_y": "m/s^2",
    "stiffness_x": "N/m",
    "stiffness_y": "N/m",
    "stiffness_rz": "N m/rad",
    "natural_freq_x": "Hz",
    "natural_freq_y": "Hz",
    "natural_freq_rz": "Hz",
    "discharged_mass": "kg",  # cumulative, left the outlet
    "in_flight_mass": "kg",  # between outlet and tray
    "outlet_velocity": "m/s",  # v_out = W / (rho_b A_out gate), speed of the discharged stream
    "fed_mass": "kg",  # cumulative conveyor feed
    "gate": "1",  # gate opening fraction 0..1
    "pulse_rate": "Hz",  # instantaneous pulse rate (0 when not pulsing)
    "quake": "1",  # 1 while a quake episode (mode lock-in) is active and the ore flows
}


def _count_before(t_s: float, rate_hz: float) -> int:
    """Number of samples k >= 0 with k / rate < t_s (1e-6 sample tolerance)."""
    return max(0, int(math.ceil(t_s * rate_hz - 1e-6)))


def _step_of(k: np.ndarray, fa: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid step index floor(k fs / fa) and the fraction within it, for sample indices k."""
    if float(fa).is_integer() and float(fs).is_integer():
        num = k * int(fs)
        step = num // int(fa)
        frac = (num - step * int(fa)) / float(fa)
    else:
        x = k * (fs / fa)
        step = np.floor(x).astype(np.int64)
        frac = np.clip(x - step, 0.0, 1.0 - 1e-15)
    return step.astype(np.int64), frac.astype(np.float64)


class Simulator:
    """Streaming simulator of one scenario and seed (see module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        accel_rate_hz: float | None = None,
        force_rate_hz: float = 2400.0,
        tray_rate_hz: float | None = None,
    ) -> None:
        if not isinstance(scenario, Scenario):
            raise SimulatorError(
                f"scenario must be a Scenario, got {type(scenario).__name__} "
                "(use drivers.scenarios.get_scenario(name))"
            )
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise SimulatorError(f"seed must be a non-negative integer, got {seed!r}")
        # None: the set-up's own rates (Instruments: 2048 / 10 S/s; the EOM set-up 2400 / 2400)
        if accel_rate_hz is None:
            accel_rate_hz = scenario.instruments.accel_rate_hz
        if tray_rate_hz is None:
            tray_rate_hz = scenario.instruments.tray_rate_hz
        for name, val, lo, hi in (
            ("accel_rate_hz", accel_rate_hz, 100.0, 51200.0),
            ("force_rate_hz", force_rate_hz, 200.0, 19200.0),
            ("tray_rate_hz", tray_rate_hz, 0.1, 19200.0),  # and <= the force rate (below)
        ):
            if (
                isinstance(val, bool)
                or not isinstance(val, numbers.Real)
                or not math.isfinite(val)
                or not lo <= val <= hi
            ):
                raise SimulatorError(f"{name} must be in [{lo:g}, {hi:g}] Hz, got {val!r}")
        if tray_rate_hz > force_rate_hz:
            raise SimulatorError("tray_rate_hz must not exceed force_rate_hz")
        s = scenario
        self.scenario = s
        self.seed = int(seed)
        self.accel_rate_hz = float(accel_rate_hz)
        self.force_rate_hz = float(force_rate_hz)
        self.tray_rate_hz = float(tray_rate_hz)
        self.truth_rate_hz = self.force_rate_hz
        self.sensors: list[SensorSpec] = sensor_table(s)
        self.rates: dict[str, float] = {}
        for spec in self.sensors:
            self.rates[spec.channel_id] = {
                "accel": self.accel_rate_hz,
                "force": self.force_rate_hz,
                "tray_mass": self.tray_rate_hz,
            }[spec.quantity]
        self.truth_units: dict[str, str] = dict(TRUTH_UNITS)
        self.events = scenario_events(s)
        self._accel_ids = [c.channel_id for c in self.sensors if c.quantity == "accel"]
        self._has_tray = s.bin.has_tray
        fs = self.truth_rate_hz
        st = s.structure
        # models
        self._discharge = DischargeModel(s, self.seed, fs)
        self._q = structure_params(s)
        f_max = max(
            math.sqrt(st.k_vertical_n_m / st.stationary_mass_kg) / (2 * math.pi),
            st.hopper_local_freq_hz,
            st.torsion_freq_ratio
            * math.sqrt(st.k_vertical_n_m * st.lateral_ratio_x / st.stationary_mass_kg)
            / (2 * math.pi),
        )
        self._n_sub = substeps_for(fs, f_max)
        self._part = accel_participation(s)
        self._gproj = accel_ground_projection(s)
        self._lc_ids = load_cell_ids(s)
        self._lc_pos = load_cell_positions(s)
        self._accel_chain = AccelChain(
            self._accel_ids, self.accel_rate_hz, s.instruments, self.seed
        )
        self._lc_chain = (
            LoadCellChain(list(self._lc_ids), s.instruments, self.seed) if self._lc_ids else None
        )
        self._tray_chain = TrayChain(s.instruments, self.seed) if self._has_tray else None
        ranges = {c.channel_id: c.range_max for c in self.sensors}
        self._faults = {
            cid: FaultInjector([f for f in s.sensor_faults if f.channel_id == cid], ranges[cid])
            for cid in ranges
            if any(f.channel_id == cid for f in s.sensor_faults)
        }
        unknown = {f.channel_id for f in s.sensor_faults} - set(ranges)
        if unknown:
            raise SimulatorError(
                f"sensor faults name unknown channels {sorted(unknown)}; "
                f"channels are {sorted(ranges)}"
            )
        # ambient ground microtremor: first-order low-passed white noise per axis (z, x, y)
        amb = s.ambient
        self._amb_alpha = math.exp(-2 * math.pi * amb.corner_hz / fs)
        gain = math.sqrt((1 + self._amb_alpha) / (1 - self._amb_alpha))
        self._amb_sigma = np.array([amb.vertical_ratio, 1.0, 1.0]) * amb.ground_acc_rms_m_s2 * gain
        self._amb_state = np.zeros(3)
        self._rng_ground = stream_rng(self.seed, "ground-microtremor")
        # fall to the tray: the stream leaves at v_out, so it falls for
        # t_f = (sqrt(v_out^2 + 2 g h) - v_out) / g <= sqrt(2 h / g) (the latter at v_out = 0)
        self.fall_time_s = fall_time_s(s.bin.fall_height_m, 0.0)
        self._hist_len = int(math.ceil(self.fall_time_s * fs)) + 3
        self._hist_disch = np.zeros(self._hist_len)
        self._hist_impact = np.zeros(self._hist_len)
        # arrival positions (grid units) of the virtual, flow-less points before t = 0
        self._hist_arrive = np.arange(-self._hist_len, 0, dtype=np.float64) + self.fall_time_s * fs
        # streaming state
        k0 = st.k_vertical_n_m
        m0 = st.stationary_mass_kg + s.initial_ore_kg
        self._state = np.zeros(N_STATE)
        self._state[0] = m0 * G / k0  # static deflection
        self._t = 0.0
        self._n_done = 0  # grid points emitted; structure state is at grid point _n_done
        self._d_tail = np.zeros((0, len(OUT_INDEX)))  # discharge rows [n_done, generated)
        self._inp_tail = np.zeros((0, N_INPUTS))
        self._k_acc_done = 0  # accelerometer samples computed
        self._k_acc_emitted = 0
        self._pending = np.zeros((0, len(self._accel_ids)))
        self._k_tray_emitted = 0

    # ------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """End of the last advance (s)."""
        return self._t

    def _inputs(self, n0: int, n1: int) -> tuple[np.ndarray, np.ndarray]:
        """Discharge outputs and structure inputs at grid points n0..n1-1."""
        s = self.scenario
        fs = self.truth_rate_hz
        t = np.arange(n0, n1, dtype=np.float64) / fs
        k = stiffness_histories(s, t)
        d = self._discharge.step(n0, n1, k["z"], k["x"], k["y"], k["rz"])
        n = n1 - n0
        inp = np.empty((n, N_INPUTS))
        m = s.structure.stationary_mass_kg + d[:, OUT_INDEX["ore_mass"]]
        inp[:, I_M] = m
        inp[:, I_KZ] = k["z"]
        inp[:, I_KX] = k["x"]
        inp[:, I_KY] = k["y"]
        inp[:, I_KRZ] = k["rz"]
        fz_dyn = (
            d[:, OUT_INDEX["pulse_z"]] + d[:, OUT_INDEX["thrust"]] + d[:, OUT_INDEX["feed_impact"]]
        )
        inp[:, I_FZ] = m * G + fz_dyn
        inp[:, I_FX] = d[:, OUT_INDEX["pulse_x"]]
        inp[:, I_FY] = d[:, OUT_INDEX["pulse_y"]]
        inp[:, I_TZ] = d[:, OUT_INDEX["pulse_torque"]]
        inp[:, I_FLOC] = d[:, OUT_INDEX["pulse_z"]]
        white = self._rng_ground.standard_normal((n, 3)) * self._amb_sigma
        ag = _lowpass(white, self._amb_alpha, self._amb_state)
        inp[:, I_AGZ] = ag[:, 0]
        inp[:, I_AGX] = ag[:, 1]
        inp[:, I_AGY] = ag[:, 2]
        return d, inp

    def advance(self, t_end_s: float) -> SimChunk:
        """All samples of every stream with sample time in [previous t_end, t_end_s)."""
        t1 = float(t_end_s)
        if not math.isfinite(t1):
            raise SimulatorError(f"t_end_s must be finite, got {t_end_s!r}")
        if t1 < self._t - 1e-12:
            raise SimulatorError(
                f"t_end_s {t1} is before the current time {self._t}: the "
                "simulator only moves forward"
            )
        t1 = max(t1, self._t)
        t0 = self._t
        fs, fa = self.truth_rate_hz, self.accel_rate_hz
        n0 = self._n_done
        n1 = max(n0, _count_before(t1, fs))
        n = n1 - n0
        truth: dict[str, StreamChunk] = {}
        measured: dict[str, StreamChunk] = {}

        # ---- grid inputs for points n0..n1 (one beyond, for the last step's interpolation) ----
        gen0 = n0 + self._d_tail.shape[0]
        if n1 + 1 > gen0:
            d_new, inp_new = self._inputs(gen0, n1 + 1)
            d_all = np.concatenate([self._d_tail, d_new])
            inp_all = np.concatenate([self._inp_tail, inp_new])
        else:
            d_all, inp_all = self._d_tail, self._inp_tail

        # ---- accelerometer sample times inside steps n0..n1-1 ----
        k_hi = int(math.ceil(n1 * fa / fs)) + 2
        k_cand = np.arange(self._k_acc_done, max(self._k_acc_done, k_hi), dtype=np.int64)
        step, frac = _step_of(k_cand, fa, fs)
        sel = step < n1
        k_new, step, frac = k_cand[sel], step[sel], frac[sel]
        grid = np.empty((n, N_GRID_OUT))
        samp = np.empty((k_new.shape[0], N_DOF))
        if n > 0:
            integrate_kernel(
                self._q,
                self._state,
                np.ascontiguousarray(inp_all[: n + 1]),
                1.0 / fs,
                self._n_sub,
                step - n0,
                frac,
                grid,
                samp,
            )
        if k_new.shape[0]:
            ls = step - n0
            ag = inp_all[ls, I_AGZ : I_AGY + 1] + frac[:, None] * (
                inp_all[ls + 1, I_AGZ : I_AGY + 1] - inp_all[ls, I_AGZ : I_AGY + 1]
            )
            phys = samp @ self._part.T + ag @ self._gproj.T
            self._pending = np.concatenate([self._pending, phys])
            self._k_acc_done = int(k_new[-1]) + 1

        # ---- truth on the grid points n0..n1-1 ----
        d = d_all[:n]
        inp = inp_all[:n]
        self._emit_truth(truth, n0, d, inp, grid)

        # ---- accelerometers ----
        k_emit_end = _count_before(t1, fa)
        ne = k_emit_end - self._k_acc_emitted
        if ne > self._pending.shape[0]:  # cannot happen: steps cover t1
            raise RuntimeError("internal error: accelerometer samples not computed")
        k_first = self._k_acc_emitted
        acc_meas, acc_flags = self._accel_chain.process(self._pending[:ne])
        self._pending = self._pending[ne:]
        self._k_acc_emitted = k_emit_end
        t_acc = np.arange(k_first, k_emit_end) / fa
        for j, cid in enumerate(self._accel_ids):
            smp = np.ascontiguousarray(acc_meas[:, j])
            flg = np.ascontiguousarray(acc_flags[:, j])
            if cid in self._faults:
                self._faults[cid].apply(t_acc, smp, flg)
            measured[cid] = StreamChunk(k_first, smp, flg)

        # ---- load cells (on the truth grid; none in the spectrum set-up) ----
        if self._lc_chain is not None:
            self._emit_load_cells(measured, truth, n0, n1)

        # ---- tray ----
        self._emit_tray(measured, truth, n0, n1, d_all, t1)

        # ---- carry ----
        self._d_tail = d_all[n:].copy()
        self._inp_tail = inp_all[n:].copy()
        self._n_done = n1
        self._t = t1
        return SimChunk(t0, t1, measured, truth)

    def _emit_load_cells(
        self, measured: dict[str, StreamChunk], truth: dict[str, StreamChunk], n0: int, n1: int
    ) -> None:
        lc_true = self._lc_forces(truth)
        lc_meas, lc_flags = self._lc_chain.process(lc_true)
        t_grid = np.arange(n0, n1) / self.truth_rate_hz
        for j, cid in enumerate(self._lc_ids):
            smp = np.ascontiguousarray(lc_meas[:, j])
            flg = np.ascontiguousarray(lc_flags[:, j])
            if cid in self._faults:
                self._faults[cid].apply(t_grid, smp, flg)
            measured[cid] = StreamChunk(n0, smp, flg)

    def _emit_truth(
        self,
        truth: dict[str, StreamChunk],
        n0: int,
        d: np.ndarray,
        inp: np.ndarray,
        grid: np.ndarray,
    ) -> None:
        st = self.scenario.structure
        m = inp[:, I_M]
        kz, kx, ky, krz = inp[:, I_KZ], inp[:, I_KX], inp[:, I_KY], inp[:, I_KRZ]
        u, ud, udd = grid[:, 0], grid[:, 1], grid[:, 2]
        cz = 2.0 * st.zeta * np.sqrt(kz * m)
        j_rz = m * st.gyration_radius_m**2
        col = {name: d[:, i] for name, i in OUT_INDEX.items()}
        tr = {
            "ore_mass": col["ore_mass"],
            "flow": col["flow"],
            "excitation": col["pulse_z"] + col["thrust"] + col["feed_impact"],
            "disp": u - m * G / kz,
            "vel": ud,
            "acc": udd + inp[:, I_AGZ],
            "disp_x": grid[:, 3],
            "disp_y": grid[:, 6],
            "rot_z": grid[:, 9],
            "natural_freq": np.sqrt(kz / m) / (2 * math.pi),
            "stiffness": kz,
            "total_mass": m,
            "damping": cz,
            "disp_total": u,
            "support_force": kz * u + cz * ud,
            "vel_x": grid[:, 4],
            "vel_y": grid[:, 7],
            "acc_x": grid[:, 5] + inp[:, I_AGX],
            "acc_y": grid[:, 8] + inp[:, I_AGY],
            "rot_z_vel": grid[:, 10],
            "rot_z_acc": grid[:, 11],
            "excitation_x": col["pulse_x"],
            "excitation_y": col["pulse_y"],
            "torque_z": col["pulse_torque"],
            "thrust": col["thrust"],
            "feed_impact": col["feed_impact"],
            "hopper_local": grid[:, 12],
            "ground_acc_z": inp[:, I_AGZ],
            "ground_acc_x": inp[:, I_AGX],
            "ground_acc_y": inp[:, I_AGY],
            "stiffness_x": kx,
            "stiffness_y": ky,
            "stiffness_rz": krz,
            "natural_freq_x": np.sqrt(kx / m) / (2 * math.pi),
            "natural_freq_y": np.sqrt(ky / m) / (2 * math.pi),
            "natural_freq_rz": np.sqrt(krz / j_rz) / (2 * math.pi),
            "discharged_mass": col["discharged_mass"],
            "fed_mass": col["fed_mass"],
            "outlet_velocity": col["outlet_velocity"],
            "gate": col["gate"],
            "pulse_rate": col["pulse_rate"],
            "quake": col["quake"],
        }
        # lateral support forces for the rocking couple (kept for the load cells)
        z_lat = st.zeta if st.lateral_zeta is None else st.lateral_zeta
        cx = 2.0 * z_lat * np.sqrt(kx * m)
        cy = 2.0 * z_lat * np.sqrt(ky * m)
        self._lat_force = (kx * grid[:, 3] + cx * grid[:, 4], ky * grid[:, 6] + cy * grid[:, 7])
        for name, arr in tr.items():
            truth[name] = StreamChunk(
                n0, np.array(arr, dtype=np.float64), np.zeros(d.shape[0], dtype=np.uint8)
            )

    def _lc_forces(self, truth: dict[str, StreamChunk]) -> np.ndarray:
        """True force (N) through LC1..LC4: equal share of k u + c u' plus the rocking couple
        of the lateral support forces acting rocking_height_m below the lateral inertia."""
        total = truth["support_force"].samples
        fx, fy = self._lat_force
        h = self.scenario.bin.rocking_height_m
        px, py = self._lc_pos[:, 0], self._lc_pos[:, 1]
        sx2, sy2 = float(np.sum(px**2)), float(np.sum(py**2))
        return (
            total[:, None] / 4.0
            + (fx * h)[:, None] * px[None, :] / sx2
            + (fy * h)[:, None] * py[None, :] / sy2
        )

    def _emit_tray(
        self,
        measured: dict[str, StreamChunk],
        truth: dict[str, StreamChunk],
        n0: int,
        n1: int,
        d_all: np.ndarray,
        t1: float,
    ) -> None:
        """Tray truth and beam readings. Ore leaving the outlet at grid point j lands at the
        (fractional) grid position j + t_f(v_out_j) fs; the beams read the landed mass plus the
        stream's impact W v_impact / g with v_impact = v_out + g t_f = sqrt(v_out^2 + 2 g h), i.e.
        W (t_f + v_out / g) kg. With the jet thrust -W v_out on the bin, bin + tray readings add up
        to the initial ore for steady flow (ore + W t_f in flight + landed)."""
        fs = self.truth_rate_hz
        n = n1 - n0
        h = self.scenario.bin.fall_height_m
        v_out = d_all[: n + 1, OUT_INDEX["outlet_velocity"]]
        t_f = fall_time_s(h, v_out)
        arrive_new = np.arange(n0, n1 + 1, dtype=np.float64) + t_f * fs
        arrive = np.concatenate([self._hist_arrive, arrive_new])
        # a faster stream overtaking slower ore would need a crossing model; t_f changes far
        # too slowly for that, but keep the arrival order monotone whatever the input
        arrive = np.maximum.accumulate(arrive)
        disch = np.concatenate([self._hist_disch, d_all[: n + 1, OUT_INDEX["discharged_mass"]]])
        impact = np.concatenate(
            [self._hist_impact, d_all[: n + 1, OUT_INDEX["flow"]] * (t_f + v_out / G)]
        )
        # the weights depend only on the absolute grid positions, never on the chunking
        tray_true = np.interp(np.arange(n0, n1, dtype=np.float64), arrive, disch)
        truth["tray_mass"] = StreamChunk(n0, tray_true, np.zeros(n, dtype=np.uint8))
        truth["in_flight_mass"] = StreamChunk(
            n0, truth["discharged_mass"].samples - tray_true, np.zeros(n, dtype=np.uint8)
        )
        if self._tray_chain is not None:
            k0 = self._k_tray_emitted
            k1 = _count_before(t1, self.tray_rate_hz)
            pos = np.arange(k0, k1) * (fs / self.tray_rate_hz)  # grid position
            reading = np.interp(pos, arrive, disch) + np.interp(pos, arrive, impact)
            smp, flg = self._tray_chain.process(reading)
            if "TRAY" in self._faults:
                self._faults["TRAY"].apply(np.arange(k0, k1) / self.tray_rate_hz, smp, flg)
            measured["TRAY"] = StreamChunk(k0, smp, flg)
            self._k_tray_emitted = k1
        self._hist_arrive = arrive[n : n + self._hist_len].copy()
        self._hist_disch = disch[n : n + self._hist_len].copy()
        self._hist_impact = impact[n : n + self._hist_len].copy()

    def run(self, duration_s: float, chunk_s: float = 1.0) -> SimChunk:
        """Advance by ``duration_s`` in chunks of ``chunk_s`` and return one concatenated chunk."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise SimulatorError(f"duration_s must be >= 0, got {duration_s!r}")
        if not (math.isfinite(chunk_s) and chunk_s > 0):
            raise SimulatorError(f"chunk_s must be > 0, got {chunk_s!r}")
        t_start = self._t
        t_stop = t_start + duration_s
        chunks = []
        i = 1
        while True:
            t_next = min(t_start + i * chunk_s, t_stop)
            chunks.append(self.advance(t_next))
            if t_next >= t_stop:
                break
            i += 1
        return concat_chunks(chunks)


def concat_chunks(chunks: list[SimChunk]) -> SimChunk:
    """Join consecutive chunks of one simulator into one."""
    if not chunks:
        raise SimulatorError("no chunks to concatenate")

    def join(key: str, which: str) -> StreamChunk:
        parts = [getattr(c, which)[key] for c in chunks]
        return StreamChunk(
            parts[0].first_index,
            np.concatenate([p.samples for p in parts]),
            np.concatenate([p.flags for p in parts]),
        )

    first = chunks[0]
    return SimChunk(
        first.t_start_s,
        chunks[-1].t_end_s,
        {k: join(k, "measured") for k in first.measured},
        {k: join(k, "truth") for k in first.truth},
    )


def fall_time_s(height_m: float, v_out_m_s):
    """Free-fall time (s) of a stream leaving the outlet downward at ``v_out_m_s`` over
    ``height_m``: (sqrt(v_out^2 + 2 g h) - v_out) / g (scalar or array)."""
    v = np.asarray(v_out_m_s, dtype=np.float64)
    t = (np.sqrt(v * v + 2.0 * G * height_m) - v) / G
    return float(t) if t.ndim == 0 else t


def _lowpass(white: np.ndarray, alpha: float, state: np.ndarray) -> np.ndarray:
    """y[n] = alpha y[n-1] + (1 - alpha) x[n] per column, state (c,) carried in place."""
    from drivers.instruments import _lowpass_kernel

    y = np.ascontiguousarray(white, dtype=np.float64).copy()
    if y.shape[0]:
        _lowpass_kernel(y, alpha, state)
    return y
