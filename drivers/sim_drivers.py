"""Simulated NI-9234 and HBM QuantumX drivers: the simulator's streams cut into wire blocks.

A real DAQmx or QuantumX read returns a fixed number of samples per channel; these drivers do the
same (``block_s`` of samples, default 0.1 s), stamp each block with the acquisition time of its
first sample (from its sample index, so timestamps never drift) and a per-channel sequence number,
and OR the per-sample flags of the simulator into the block's quality bits. Nothing here touches
Zenoh: the same blocks feed the publisher, the recorder's offline generator and the tests.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from drivers import wire
from drivers.layout import SensorSpec
from drivers.scenarios import Scenario, get_scenario, scenario_events
from drivers.simulator import Simulator

# Truth stream -> (wire quantity) ; channel id on the wire is the truth name itself.
TRUTH_QUANTITIES = {
    "ore_mass": "mass",
    "tray_mass": "tray_mass",
    "flow": "flow",
    "excitation": "force",
    "disp": "disp",
    "vel": "vel",
    "acc": "accel",
    "disp_x": "disp",
    "disp_y": "disp",
    "rot_z": "angle",
    "natural_freq": "freq",
    "stiffness": "stiffness",
}
TRUTH_DEVICE = "simulator"


def bin_description(scenario: Scenario) -> wire.BinDescription:
    """The bin a scenario simulates, as its drivers serve it in ``RunInfo.bin``: structure
    (Table 6-2 / 6-5), geometry, instruments; the flow scale is the simulator's Beverloo flow for
    its outlet under the surcharge of a full bin (``head_factor_min`` of the free flow)."""
    from drivers.discharge import beverloo_flow_kg_s

    st, geo, fl, ore = scenario.structure, scenario.bin, scenario.flow, scenario.ore
    w_full = beverloo_flow_kg_s(ore.bulk_density_kg_m3, geo.outlet_diameter_m,
                                ore.particle_diameter_m, fl.beverloo_c, fl.beverloo_k,
                                fl.beverloo_exponent)  # fmt: skip
    return wire.BinDescription(
        label=geo.label,
        capacity_kg=geo.capacity_kg,
        stationary_mass_kg=st.stationary_mass_kg,
        stiffness_n_per_m=st.k_vertical_n_m,
        damping_ratio=st.zeta,
        lateral_stiffness_ratio=st.lateral_ratio_x,
        rated_outflow_kg_s=fl.head_factor_min * w_full,
        feed_rate_kg_s=scenario.feed.rate_kg_s if scenario.feed is not None else 0.0,
        has_tray=geo.has_tray,
        load_cell_rated_kg=scenario.instruments.lc_rated_kg,
        bulk_density_kg_m3=ore.bulk_density_kg_m3,
        outlet_diameter_m=geo.outlet_diameter_m,
        fall_height_m=geo.fall_height_m,
    )


MAX_BLOCK_S = 10.0  # a choice: longest device read accepted (alert latency grows with it)


# The drivers' and simulator's parameter names -> the command-line options that set them.
_OPTIONS = {"accel_rate_hz": "--accel-rate", "block_s": "--block", "seed": "--seed"}


def cli_message(exc: Exception) -> str:
    """A parameter error of the drivers or simulator, worded with the option a user typed."""
    text = str(exc)
    for name, option in _OPTIONS.items():
        text = re.sub(rf"(?<![-\w]){name}\b", option, text)
    return text


@dataclass
class _Stream:
    source: str
    device_id: str
    channel_id: str
    quantity: str
    rate_hz: float
    block_n: int
    dtype: type
    next_index: int = 0
    seq: int = 0
    buf: np.ndarray | None = None
    flags: np.ndarray | None = None


class SimulatedDrivers:
    """Blocks of every simulated channel (and optionally the truth), in acquisition-time order.

    Parameters
    ----------
    scenario : scenario name or :class:`Scenario`
    seed : simulator seed (same seed, same bytes)
    bin_id : bin identifier used in keys and payloads
    accel_rate_hz : NI-9234 sample rate (S/s); None: the scenario's set-up (2048, EOM 2400)
    block_s : duration of one device read (s)
    start_ns : acquisition-clock time of sample 0 (ns)
    truth : also produce the ground-truth streams under source ``truth``
    """

    def __init__(
        self,
        scenario: str | Scenario = "model-400",
        seed: int = 0,
        bin_id: str = "tlo1",
        accel_rate_hz: float | None = None,
        block_s: float = 0.1,
        start_ns: int = 0,
        truth: bool = False,
    ) -> None:
        if not (math.isfinite(block_s) and 0 < block_s <= MAX_BLOCK_S):
            raise ValueError(
                f"block_s must be in (0, {MAX_BLOCK_S:g}] s (a longer device read delays every "
                f"alert by as much), got {block_s}"
            )
        self.scenario = get_scenario(scenario) if isinstance(scenario, str) else scenario
        self.seed = int(seed)
        self.bin_id = wire.check_name("bin_id", bin_id)
        self.block_s = float(block_s)
        self.start_ns = int(start_ns)
        self.sim = Simulator(self.scenario, seed=self.seed, accel_rate_hz=accel_rate_hz)
        self.truth = truth
        self._t_s = 0.0
        self._streams: dict[str, _Stream] = {}
        for spec in self.sim.sensors:
            rate = self.sim.rates[spec.channel_id]
            if rate * self.block_s < 1.0 - 1e-9:
                raise ValueError(
                    f"block_s {block_s:g} s is shorter than one sample of {spec.channel_id} at "
                    f"{rate:g} S/s: a block must hold at least {1 / rate:g} s"
                )
            self._streams[spec.channel_id] = _Stream(
                spec.source,
                spec.device_id,
                spec.channel_id,
                spec.quantity,
                rate,
                max(1, round(rate * self.block_s)),
                np.float32,
            )
        if truth:
            for name, quantity in TRUTH_QUANTITIES.items():
                self._streams["truth:" + name] = _Stream(
                    "truth",
                    TRUTH_DEVICE,
                    name,
                    quantity,
                    self.sim.truth_rate_hz,
                    max(1, round(self.sim.truth_rate_hz * self.block_s)),
                    np.float64,
                )

    # ---------------------------------------------------------------- metadata
    def channel_infos(self) -> list[wire.ChannelInfo]:
        return [self._info(spec) for spec in self.sim.sensors]

    def _info(self, spec: SensorSpec) -> wire.ChannelInfo:
        return wire.ChannelInfo(
            bin_id=self.bin_id,
            source=spec.source,
            device_id=spec.device_id,
            channel_id=spec.channel_id,
            quantity=spec.quantity,
            unit=spec.unit,
            sample_rate_hz=self.sim.rates[spec.channel_id],
            sensor_model=spec.sensor_model,
            sensor_serial=spec.sensor_serial,
            location=spec.location,
            position_m=spec.position_m,
            direction=spec.direction,
            sensitivity=spec.sensitivity,
            sensitivity_unit=spec.sensitivity_unit,
            range_min=spec.range_min,
            range_max=spec.range_max,
            daq_module=spec.daq_module,
            daq_slot=spec.daq_slot,
            daq_channel=spec.daq_channel,
            highpass_corners_hz=spec.highpass_corners_hz,
            noise_rms=spec.noise_rms,
            beside_load_cell=spec.beside_load_cell or "",
        )

    def run_info(self) -> wire.RunInfo:
        return wire.RunInfo(
            bin_id=self.bin_id,
            scenario=self.scenario.name,
            seed=self.seed,
            start_ns=self.start_ns,
            description=self.scenario.description,
            events=[
                wire.Event(e.kind, e.t_start_s, e.t_end_s, e.detail)
                for e in scenario_events(self.scenario)
            ],
            channels=self.channel_infos(),
            bin=bin_description(self.scenario),
        )

    # ---------------------------------------------------------------- blocks
    def blocks(self, duration_s: float | None = None) -> Iterator[list[wire.Block]]:
        """Yield, per simulated ``block_s`` step, the blocks completed in it (sorted by t0)."""
        end_s = self.scenario.duration_s if duration_s is None else float(duration_s)
        step = 0
        while True:
            step += 1
            t_next = min(step * self.block_s, end_s)
            if t_next <= self._t_s:
                break
            yield self.advance(t_next)
            if t_next >= end_s:
                # As a driver that stops delivers its last partial read: the samples left over,
                # one shorter block per channel, in a batch of their own (a batch never holds
                # two blocks of one channel), so whole seconds give whole seconds of samples.
                rest = self.flush()
                if rest:
                    yield rest
                break

    def flush(self) -> list[wire.Block]:
        """The samples cut so far but not yet sent, as one shorter block per channel."""
        out: list[wire.Block] = []
        for stream in self._streams.values():
            if stream.buf is not None and stream.buf.size:
                out.extend(self._cut(stream, stream.buf[:0], stream.flags[:0], final=True))
        out.sort(key=lambda b: (b.t0_ns, b.source, b.quantity, b.channel_id))
        return out

    def advance(self, t_end_s: float) -> list[wire.Block]:
        chunk = self.sim.advance(t_end_s)
        self._t_s = t_end_s
        out: list[wire.Block] = []
        for key, stream in self._streams.items():
            if key.startswith("truth:"):
                part = chunk.truth.get(key[6:])
            else:
                part = chunk.measured.get(key)
            if part is None or part.samples.size == 0:
                continue
            out.extend(self._cut(stream, part.samples, part.flags))
        out.sort(key=lambda b: (b.t0_ns, b.source, b.quantity, b.channel_id))
        return out

    def _cut(
        self, s: _Stream, samples: np.ndarray, flags: np.ndarray, final: bool = False
    ) -> Iterator[wire.Block]:
        samples = samples.astype(s.dtype, copy=False)
        flags = np.asarray(flags, dtype=np.uint8)
        if s.buf is not None and s.buf.size:
            samples = np.concatenate([s.buf, samples])
            flags = np.concatenate([s.flags, flags])
        n_full = samples.size // s.block_n
        bounds = [(i * s.block_n, (i + 1) * s.block_n) for i in range(n_full)]
        if final and samples.size > n_full * s.block_n:
            bounds.append((n_full * s.block_n, samples.size))
        for a, b in bounds:
            sl = slice(a, b)
            yield wire.Block(
                bin_id=self.bin_id,
                source=s.source,
                device_id=s.device_id,
                channel_id=s.channel_id,
                quantity=s.quantity,
                sample_rate_hz=s.rate_hz,
                t0_ns=wire.sample_time_ns(self.start_ns, s.next_index, s.rate_hz),
                seq=s.seq,
                first_sample_index=s.next_index,
                samples=samples[sl].copy(),
                quality=int(np.bitwise_or.reduce(flags[sl])),
            )
            s.seq += 1
            s.next_index += b - a
        rest = bounds[-1][1] if bounds else 0
        s.buf, s.flags = samples[rest:], flags[rest:]
