"""One bin's processing: decoded blocks in, estimates, spectra, data quality and alerts out.

No Zenoh, MCAP or Rerun here: :class:`BinPipeline` takes :class:`drivers.wire.Block` objects in
the order they arrive and returns what each one completed (a :class:`Step`). Everything is timed
on the acquisition clock, and anything that combines channels waits until every live channel has
delivered the same block (same sequence number), so the same recording gives the same results
and the same alert journal whatever the arrival order or replay speed.

Data flow per block:

* every block: continuity (lost/late blocks) and data quality per channel;
* accelerometers: quake-band level and DIN 4150-3 velocity per channel (``agent.monitor.levels``),
  the sliding-window Hilbert-Huang spectrum on a decimated copy (``agent.monitor.hht.stream``), and,
  for the four beside the load cells, their mean into the support monitor;
* load cells (summed over LC1..LC4 block by block) and tray: the support monitor
  (``agent.monitor.residual.SupportMonitor``): remaining mass, flow, state, motion, support
  residual, reconstructed excitation, thesis comparison, identified stiffness and natural frequency;
  from the excitation, the pulse rate and each mode's lock-in (``agent.monitor.resonance``);
* rules (``agent.monitor.alerts``) on the structure channels' levels (weighted vote), on the
  identified stiffness and residual, on the excitation's lock-in at the natural frequencies, and
  on sensor health.
"""

from __future__ import annotations

import math
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from agent.monitor.alerts import AlertEvent, AlertManager
from agent.monitor.baseline import LaggedBaseline
from agent.monitor.config import AgentConfig, mass_config
from agent.monitor.decimate import Decimator
from agent.monitor.hht.stream import HHTStream, WindowResult
from agent.monitor.levels import Level, LevelBank, LevelTracker, update_many
from agent.monitor.mass import STATE_DISCHARGING, STATE_DISCHARGING_FILLING
from agent.monitor.modes import (
    MODE_NAMES,
    ModeBandBank,
    ModeBandLevels,
    mode_frequencies_hz,
    update_levels_many,
)
from agent.monitor.quality import BAD_STATES, LoadShareMonitor, QualityChange, QualityMonitor
from agent.monitor.residual import MonitorBlock, MonitorConfig, SupportMonitor
from agent.monitor.resonance import ResonanceBlock, ResonanceConfig, ResonanceTracker
from drivers import continuity, wire
from drivers.constants import GRAVITY_M_S2
from drivers.continuity import ContinuityTracker
from drivers.layout import LOAD_CELL_IDS as LOAD_CELLS

HHT_RATE_HZ = 128.0  # decimated rate of the HHT copy (quake band and global modes < 50 Hz)
HHT_COLUMN_S = 0.125  # HHT time column (HHTStream's default)
LEVEL_WINDOW_S = 0.2  # short, so a quake alarm can follow its onset within a second
RULE_TICK_S = 0.1  # cadence of the rules fed from the support monitor
STRAGGLER_BLOCKS = 20  # how long a group waits for a late channel (2 s of 0.1 s reads)
LC_SILENCE_S = 2.0  # motion more than this ahead of the last load-cell read is not buffered
FLOW_SETTLE_S = 2.0  # a (re)started support monitor's flow state settles (measured: 0.7 s)
RESONANCE_MODES = ("vertical", "lateral")  # the rule's channels: the modes the agent knows
CLOCK_TOLERANCE_S = 1e-3  # a block starting this far from where its channel left off is a break
# The mode bands of a tick use the natural frequency this long before its end: the support
# monitor's grid trails the data by at most 0.1 s (measured), so the value is known whatever the
# order the blocks came in, and a replay gives the same levels.
MODE_FREQ_LAG_S = 0.25
# Which global modes a channel is judged in, by its direction (agent.monitor.modes).
MODES_BY_DIRECTION = {"z": ("vertical", "vertical_forced"), "x": ("torsion",), "y": ("torsion",)}
# The vertical bands' level over its own recent past is not judged once the bin holds less than
# this fraction of its capacity: the last ore leaving jolts the vertical mode, and the light
# bin's response changes within seconds (docs/agent.md).
RELATIVE_MIN_FILL = 0.1

# Mass status (series ``mass_status`` and rule ``mass_degraded``).
MASS_OK, MASS_RECONSTRUCTED, MASS_UNAVAILABLE = 0, 1, 2
NO_LOAD_CELLS = f"no load cells ({', '.join(LOAD_CELLS)}) in the channel set: mass not estimated"


def _median_int(values: list[int]) -> int:
    """``int(np.median(values))`` of a few integers (nanosecond stamps) without numpy's ~30 us:
    the middle value, or the mean of the two middle ones in float64 as numpy takes it."""
    s = sorted(values)
    k = len(s) // 2
    return int(float(s[k])) if len(s) % 2 else int((float(s[k - 1]) + float(s[k])) / 2.0)


def hht_decimation(rate_hz: float, column_s: float = HHT_COLUMN_S) -> int:
    """Decimation factor q of the HHT copy: nearest to rate / HHT_RATE_HZ with a whole number of
    decimated samples per HHT column (2048 S/s: 16 -> 128 Hz; 2400 S/s, the EOM tests' rate
    (thesis 4.5): 20 -> 120 Hz, where 19 would give 126.3 Hz and a fractional column)."""
    target = max(1, round(rate_hz / HHT_RATE_HZ))
    for q in sorted(range(1, 2 * target + 1), key=lambda q: (abs(q - target), q)):
        n = column_s * rate_hz / q
        if abs(n - round(n)) < 1e-9:
            return q
    return target  # no whole column: HHTStream refuses the rate with its own message


@dataclass
class Series:
    """A regularly sampled result: ``values[i]`` at ``t0_s + i / rate_hz`` (run clock, s)."""

    name: str
    quantity: str
    t0_s: float
    rate_hz: float
    values: np.ndarray


@dataclass
class Step:
    """What one block, or a batch of them (:meth:`BinPipeline.ingest_many`), completed."""

    series: list[Series] = field(default_factory=list)
    levels: dict[str, Level] = field(default_factory=dict)  # channel id -> latest level
    spectra: list[tuple[str, WindowResult]] = field(default_factory=list)
    alerts: list[AlertEvent] = field(default_factory=list)
    quality: list[QualityChange] = field(default_factory=list)
    accel: list[wire.Block] = field(default_factory=list)  # raw accelerograms, for display
    blocks: int = 0  # input blocks it is the step of (a view's queue is bounded in blocks)

    def extend(self, other: Step) -> None:
        self.series += other.series
        self.levels.update(other.levels)
        self.spectra += other.spectra
        self.alerts += other.alerts
        self.quality += other.quality
        self.accel += other.accel
        self.blocks += other.blocks


@dataclass
class _Accel:
    info: wire.ChannelInfo
    levels: LevelTracker
    hht: HHTStream | None
    decimator: Decimator | None
    eom: bool
    din4150: bool = False  # judged by the din4150 rule (ChannelConfig.applies_din4150)
    modes: ModeBandLevels | None = None  # bands about the global modes it sees
    mode_index: tuple[int, ...] = ()  # their indices in MODE_NAMES
    mode_seq: int = -2  # block number last fed to the mode bands
    baseline: LaggedBaseline | None = None  # its vertical band level's recent past
    last_seq: int = -1
    next_ns: int | None = None  # where the channel's last used block ended (ns)


@dataclass
class _Pending:
    """An accelerometer block whose channel's own work (levels, HHT copy) waits to be done
    with the other channels' blocks of the batch; ``t_s`` (its end) is all the vote rules
    need of it before its level exists."""

    block: wire.Block
    x: np.ndarray
    contiguous: bool
    t_s: float
    tick: dict  # the block number's levels, where its level goes


class BinPipeline:
    """Processing of one bin from its channel metadata and the agent configuration.

    ``start_ns`` is the run's time origin (``RunInfo.start_ns``); without it, the first block's
    first-sample time is used.
    """

    def __init__(
        self,
        config: AgentConfig,
        channels: list[wire.ChannelInfo],
        start_ns: int | None = None,
        hht: bool = True,
    ) -> None:
        self.config = config
        self.start_ns = start_ns
        self.continuity = ContinuityTracker()
        self.quality = QualityMonitor()
        self.hht = hht
        self.infos: dict[str, wire.ChannelInfo] = {}
        self.accels: dict[str, _Accel] = {}
        self.eom_ids: list[str] = []
        self.monitor: SupportMonitor | None = None
        # A channel without a configured weight votes with weight 1 (Rule's default).
        self.alerts = AlertManager(
            [
                replace(r, weights=dict(config.channels.structure))
                if r.name.startswith("quake_level") and not r.weights
                else r
                for r in config.rules
            ]
        )
        self._level_banks: dict[tuple[float, float], LevelBank] = {}  # by (rate, band) Hz
        self._mode_banks: dict[float, ModeBandBank] = {}  # by rate Hz
        self.add_channels(channels)
        self._lc: dict[int, dict[str, wire.Block]] = defaultdict(dict)
        self._eom: dict[int, dict[str, wire.Block]] = defaultdict(dict)
        self._tick: dict[int, dict[str, Level]] = defaultdict(dict)
        self._tick_x: dict[int, dict[str, tuple[np.ndarray, bool]]] = defaultdict(dict)
        # (grid time s, vertical natural frequency Hz, vibrating mass kg) of the support
        # monitor, newest last
        self._fn_history: deque[tuple[float, float, float]] = deque(maxlen=50)
        # 1 / each mode's raise level (per MODE_NAMES): band level -> fraction of it
        m = config.modes
        raise_m_s2 = {"vertical": m.vertical_raise_m_s2, "torsion": m.torsion_raise_m_s2,
                      "vertical_forced": m.vertical_raise_m_s2}  # fmt: skip
        self._mode_scale = [1.0 / raise_m_s2[name] for name in MODE_NAMES]
        self._tray: list[wire.Block] = []
        self._last_tick = -1
        self._lc_t0_s: float | None = None  # time of the first load-cell read
        self._lc_next_s: float | None = None  # expected start of the next load-cell read
        self._eom_next_s: float | None = None  # expected start of the next motion block
        self.monitor_restarts = 0
        self._live: set[str] = set()
        self._seen_keys: set[str] = set()
        self.resonance: ResonanceTracker | None = None  # with the support monitor
        # Gate openings and closings seen by the live flow state (times, s), and how far the
        # flow state is known (end of the last load-cell read fed to the monitor).
        # (time s, into a discharge) of each, newest last
        self._flow_changes: list[tuple[float, bool]] = []
        self._baselines_from_s: float | None = None  # the discharge the baselines belong to
        self._flow_state: int | None = None
        self._flow_until_s = -math.inf
        self.latest: dict[str, float] = {}  # latest value of every published series
        # A dead cell is judged only while the others carry at least half the empty bin.
        self.shares = LoadShareMonitor(
            LOAD_CELLS, min_force_n=0.5 * config.bin.stationary_mass_kg * GRAVITY_M_S2
        )
        self.mass_status = MASS_OK
        self.mass_status_detail = ""
        self._first_s: float | None = None  # run time of the first block
        self._mass_rel_sigma = 0.0
        self._high_water_ns: dict[str, int] = {}  # per key: end of the newest block used
        self._health_t_s = -math.inf
        # rule bin_description: the configured [bin] against the drivers' RunInfo.bin
        self.bin_differences: dict[str, float] = {}
        self.dropped_blocks = 0  # duplicated, out-of-order or back-in-time blocks not used
        # accelerometer blocks of the batch in ingest_many waiting for their per-channel work,
        # the batch's step and error handler
        self._pending: list[_Pending] = []
        self._step: Step | None = None
        self._on_error: Callable[[wire.Block, Exception], Step] | None = None

    # ---------------------------------------------------------------- setup
    def add_channels(self, channels: list[wire.ChannelInfo]) -> list[str]:
        """Take on channels (at start, or of a driver that joins later); returns the new ids.

        The support monitor starts as soon as all four load cells and the accelerometers beside
        them are known.
        """
        cmap = self.config.channels
        new = [c for c in channels if c.channel_id not in self.infos]
        self.infos.update({c.channel_id: c for c in new})
        for c in new:
            self.quality.configure(c)
        eom_ids = set(cmap.eom.values()) or {
            c.channel_id
            for c in self.infos.values()
            if c.quantity == "accel" and c.beside_load_cell
        }
        for c in new:
            if c.quantity != "accel" or c.channel_id in cmap.ignore:
                continue
            n_hht = sum(1 for a in self.accels.values() if a.hht)
            use_hht = self.hht and n_hht < self.config.hht.max_channels
            modes = MODES_BY_DIRECTION.get(c.direction, ()) if self.config.modes.enabled else ()
            self.accels[c.channel_id] = _Accel(
                info=c,
                levels=self._level_tracker(c),
                hht=HHTStream(window_s=self.config.hht.window_s, hop_s=self.config.hht.hop_s,
                              quake_band_hz=(0.1, self.config.hht.quake_band_hz),
                              column_s=HHT_COLUMN_S)
                if use_hht else None,
                decimator=Decimator(hht_decimation(c.sample_rate_hz), c.sample_rate_hz)
                if use_hht else None,
                eom=c.channel_id in eom_ids,
                din4150=cmap.applies_din4150(c),
                modes=ModeBandLevels(c.sample_rate_hz, LEVEL_WINDOW_S,
                                     tuple(getattr(self.config.modes, f"{m}_band_ratio")
                                           for m in modes),
                                     self._mode_bank(c.sample_rate_hz)) if modes else None,
                mode_index=tuple(MODE_NAMES.index(m) for m in modes),
                baseline=LaggedBaseline() if "vertical" in modes else None,
            )  # fmt: skip
        self.eom_ids = sorted(a for a in self.accels if self.accels[a].eom)
        if self.monitor is None:
            self.monitor = self._make_monitor(list(self.infos.values()))
        # A set-up without load cells (the thesis' spectrum tests, 4.4) cannot weigh the bin:
        # say so (mass_status 2 once LC_SILENCE_S of data came without any load cell announced)
        # rather than publish nothing unexplained.
        self._no_load_cells = not any(lc in self.infos for lc in LOAD_CELLS)
        return [c.channel_id for c in new]

    def _level_tracker(self, c: wire.ChannelInfo) -> LevelTracker:
        """A channel's level tracker, in the bank of the others of its rate (one kernel call
        per read for all of them)."""
        key = (c.sample_rate_hz, self.config.hht.quake_band_hz)
        part = self.config.channels.din4150_part(c)
        tracker = LevelTracker(*key, LEVEL_WINDOW_S, din_part=part,
                               bank=self._level_banks.get(key))  # fmt: skip
        self._level_banks.setdefault(key, tracker._bank)
        return tracker

    def _mode_bank(self, rate_hz: float) -> ModeBandBank:
        """The bank of the mode bands of the channels of this rate (one kernel call per block
        number for all of them)."""
        bank = self._mode_banks.get(rate_hz)
        if bank is None:
            bank = self._mode_banks[rate_hz] = ModeBandBank(
                rate_hz, max(1, round(LEVEL_WINDOW_S * rate_hz))
            )
        return bank

    def _make_monitor(self, channels: list[wire.ChannelInfo]) -> SupportMonitor | None:
        by_id = {c.channel_id: c for c in channels}
        if not all(lc in by_id for lc in LOAD_CELLS) or not self.eom_ids:
            return None
        b = self.config.bin
        accel = by_id[self.eom_ids[0]]
        return SupportMonitor(
            MonitorConfig(
                stationary_mass_kg=b.stationary_mass_kg,
                stiffness_n_per_m=b.stiffness_n_per_m,
                damping_ratio=b.damping_ratio,
                capacity_kg=b.capacity_kg,
                tare_kg=None if b.tare_from_data else b.stationary_mass_kg,
                mass=mass_config(b),
            ),
            force_rate_hz=by_id[LOAD_CELLS[0]].sample_rate_hz,
            accel_rate_hz=accel.sample_rate_hz,
            highpass_corners_hz=accel.highpass_corners_hz,
            tray_rate_hz=by_id["TRAY"].sample_rate_hz if "TRAY" in by_id else 10.0,
        )

    def _t(self, t_ns: int) -> float:
        if self.start_ns is None:
            self.start_ns = int(t_ns)
        return (int(t_ns) - self.start_ns) / 1e9

    # ---------------------------------------------------------------- input
    def ingest(self, block: wire.Block) -> Step:
        """Process one decoded block; returns everything it completed."""
        return self.ingest_many([block])

    def ingest_many(
        self,
        blocks: list[wire.Block],
        on_error: Callable[[wire.Block, Exception], Step] | None = None,
    ) -> Step:
        """Process decoded blocks in order (typically one read of every channel); returns
        everything they completed, in one step.

        The same results as :meth:`ingest` of each block in turn, bit for bit and in the same
        order (alerts, series, quality changes, spectra; ``levels`` keeps each channel's
        latest): each accelerometer's own work (levels, the HHT copy) is put off until the
        vote rules need a level or the batch ends, and then done for all the waiting channels
        together (one level kernel call per rate). ``on_error(block, exc)``: the step of a
        block whose processing raised (the caller's containment; default: raise).
        """
        step = self._step = Step(blocks=len(blocks))
        self._on_error = on_error
        try:
            for block in blocks:
                try:
                    self._ingest_one(block, step)
                except Exception as exc:
                    if on_error is None:
                        raise
                    step.extend(on_error(block, exc))
            self._flush()
        finally:
            self._pending.clear()
            self._step = self._on_error = None
        return step

    def _ingest_one(self, block: wire.Block, step: Step) -> None:
        if block.source not in ("ni", "hbm"):
            return
        t0_s = self._t(block.t0_ns)
        note = self.continuity.observe(block)
        kind = getattr(note, "kind", None)
        high = self._high_water_ns.get(block.key)
        if (
            kind not in (continuity.DUPLICATE, continuity.OUT_OF_ORDER)
            and high is not None
            and block.t0_ns < high - CLOCK_TOLERANCE_S * 1e9
        ):
            # Back in time (clock stepped back): those instants were used already.
            note = continuity.Note(
                continuity.TIMING,
                f"{block.key}: timestamps went back {(high - block.t0_ns) / 1e9:.3f} s "
                f"(seq {block.seq}); blocks before {self._t(high):.3f} s are not used",
            )
        step.quality += self.quality.observe(block, t0_s, note)
        step.quality += self.quality.tick()
        if step.quality or block.key not in self._seen_keys:
            self._seen_keys.add(block.key)
            self._update_live()  # before this block is used: a bad block never enters a window
        if kind in (continuity.DUPLICATE, continuity.OUT_OF_ORDER) or (
            self.quality.state(block.key) == "clock"
        ):
            # Never feed a filter twice, backwards, or with a clock at odds with the others.
            self.dropped_blocks += 1
            self._finish(step, t0_s)
            return
        self._high_water_ns[block.key] = max(high or 0, block.end_ns)
        cid = block.channel_id
        if cid in self.accels:
            self._accel(block, t0_s, step)
        elif cid in LOAD_CELLS:
            if self.monitor is not None:
                self._lc[block.first_sample_index][cid] = block
                step.extend(self._force())
                step.alerts += self._level_rules()  # levels waiting for this flow state
        elif block.quantity == "tray_mass" and self.monitor is not None:
            self._tray.append(block)
        self._finish(step, t0_s)

    def _finish(self, step: Step, t0_s: float) -> Step:
        if self._first_s is None:
            self._first_s = t0_s
        if (
            self._no_load_cells
            and self.mass_status != MASS_UNAVAILABLE
            and t0_s >= self._first_s + LC_SILENCE_S  # a load-cell driver may announce later
        ):
            self._set_mass_status(MASS_UNAVAILABLE, t0_s, step, NO_LOAD_CELLS)
        now = self.quality.latest_s
        if step.quality or now >= self._health_t_s + RULE_TICK_S:
            # On every change, and regularly (run clock) so that the advisory also clears.
            self._health_t_s = now
            step.alerts += self._health(t0_s if step.quality else now)
        return step

    def _update_live(self) -> None:
        self._live = {
            cid
            for cid, a in self.accels.items()
            if self.quality.state(a.info.key) not in BAD_STATES
        }

    def channel_fault(self, key: str, detail: str) -> Step:
        """A channel whose block could not be processed (an error contained by the caller):
        state ``fault`` at the run's time, out of every vote until it delivers usable data."""
        step = Step(quality=self.quality.mark(self.quality.latest_s, key, "fault", detail))
        if step.quality:
            self._update_live()
            step.alerts += self._health(self.quality.latest_s)
        return step

    def ingest_malformed(self, key: str, error: str) -> Step:
        step = Step(quality=self.quality.observe_malformed(self.quality.latest_s, key, error))
        if step.quality:
            self._update_live()
            step.alerts += self._health(self.quality.latest_s)
        return step

    # ---------------------------------------------------------------- accelerometers
    def _accel(self, block: wire.Block, t0_s: float, step: Step) -> None:
        step.accel.append(block)
        a = self.accels[block.channel_id]
        if block.channel_id not in self._live:
            # A block in a bad data-quality state never enters a level, HHT or motion window;
            # the filters start afresh when the channel is back (a gap for them).
            a.last_seq, a.next_ns = -2, None
            return
        # Contiguous in numbering and in time: a clock jump restarts the filters like a gap.
        contiguous = a.last_seq == -1 or (
            a.last_seq >= 0
            and block.seq == a.last_seq + 1
            and abs(block.t0_ns - (a.next_ns or block.t0_ns)) <= CLOCK_TOLERANCE_S * 1e9
        )
        a.last_seq = block.seq
        a.next_ns = block.end_ns
        x = block.samples.astype(np.float64)
        end_s = t0_s + block.n / block.sample_rate_hz
        # its level and HHT copy are the channel's own: done with the batch's others (_flush)
        if a.eom and self.monitor is not None:  # without load cells there is nothing to pair
            self._eom[block.first_sample_index][block.channel_id] = block
            step.extend(self._force())
        tick = self._tick[block.seq]
        tick[block.channel_id] = pending = _Pending(block, x, contiguous, end_s, tick)
        self._pending.append(pending)
        if a.modes is not None:
            self._tick_x[block.seq][block.channel_id] = (x, contiguous)
        step.alerts += self._level_rules()

    def _flush(self) -> None:
        """The waiting accelerometer blocks' levels (one kernel call per bank) and HHT copies,
        into the batch's step in block order; an HHT copy that raises goes to the batch's
        ``on_error`` with its own block."""
        pending, self._pending = self._pending, []
        if not pending:
            return
        step, on_error = self._step, self._on_error
        accels = [self.accels[p.block.channel_id] for p in pending]
        try:
            levels = update_many([a.levels for a in accels], [p.t_s for p in pending],
                                 [p.x for p in pending],
                                 [p.contiguous for p in pending])  # fmt: skip
        except Exception as exc:
            if on_error is None:
                raise
            # one call for all of them: every waiting channel is reported, none has a level
            levels = [Level(p.t_s, *[math.nan] * 5, False) for p in pending]
            for p in pending:
                step.extend(on_error(p.block, exc))
        for p, a, level in zip(pending, accels, levels, strict=True):
            block = p.block
            step.levels[block.channel_id] = level
            p.tick[block.channel_id] = level
            if a.hht is None:
                continue
            try:
                if not p.contiguous:
                    a.decimator.reset()
                y, offset = a.decimator.update(p.x)
                if y.size:
                    t_first_ns = block.t0_ns + round(offset * 1e9 / block.sample_rate_hz)
                    # The engine finds gaps from t0 itself (the decimated blocks have no seq).
                    for res in a.hht.update(t_first_ns, a.decimator.rate_out_hz, y):
                        step.spectra.append((block.channel_id, res))
            except Exception as exc:
                if on_error is None:
                    raise
                step.extend(on_error(block, exc))

    def _level_rules(self) -> list[AlertEvent]:
        """Evaluate the vote rules for every block number all live channels have delivered."""
        events: list[AlertEvent] = []
        live = self._live
        newest = max(self._tick) if self._tick else -1
        for seq in sorted(self._tick):
            got = self._tick[seq]
            if not live <= set(got) and seq > newest - STRAGGLER_BLOCKS:
                break
            none_live = not live & got.keys()
            t_s = max(lv.t_s for cid, lv in got.items() if cid in live or none_live)
            if (self._awaits_flow(t_s) or self._awaits_modes(t_s)) and (
                seq > newest - STRAGGLER_BLOCKS
            ):
                break  # the flow state (a gate opening?) or the modes are not known yet
            if self._pending:
                self._flush()  # the levels of the blocks waiting in the batch
            del self._tick[seq]
            fn_hz, mass_kg = self._monitor_at(t_s - MODE_FREQ_LAG_S)
            bands = self._mode_fractions(seq, self._tick_x.pop(seq, {}), fn_hz)
            scale = self._opening_scale(t_s)
            relative = self._relative_fractions(t_s, bands, mass_kg)
            # Channels without a valid level this block (not live, settling, missing) vote NaN:
            # no vote, and any vote they held is withdrawn.
            nan = math.nan
            ok = {cid: got[cid] for cid in self.accels if cid in got and cid in live
                  and got[cid].valid}  # fmt: skip
            din = {cid: ok[cid].ppv_m_s / ok[cid].din_limit_m_s if cid in ok else nan
                   for cid in self.accels if self.accels[cid].din4150}  # fmt: skip
            # The warning first: at half the alarm level with no hold it is the early stage of
            # a ring-up (docs/agent.md); on one tick it comes before the alarm in the journal.
            alarm_raise = self.alerts.rules["quake_level"].config.raise_level
            for rule, band_at in (
                ("quake_level_warning", self.config.modes.warning_fraction),
                ("quake_level", 1.0),
            ):
                # a mode band at band_at x its raise level counts as this rule's raise level; so
                # does a vertical band at band_at x its relative criteria, which measure against
                # this discharge's own response and so take no opening lift
                raise_level = self.alerts.rules[rule].config.raise_level
                level = raise_level / band_at
                # the opening's transient adds the same m/s^2 whichever rule watches it, so each
                # rule's level is lifted by the alarm's lift in m/s^2 (the warning's by 2F - 1)
                lift = 1.0 + (scale - 1.0) * (alarm_raise / raise_level if raise_level > 0 else 1.0)
                values = {
                    cid: max(ok[cid].quake_rms_m_s2, bands.get(cid, -math.inf) * level,
                             relative.get(cid, -math.inf) * level * lift)
                    if cid in ok else nan
                    for cid in self.accels
                }  # fmt: skip
                events += self.alerts.update(t_s, rule, values, lift)
            events += self.alerts.update(t_s, "din4150", din)
        return events

    def _mode_fractions(
        self, seq: int, blocks: dict[str, tuple[np.ndarray, bool]], fn_hz: float
    ) -> dict[str, float]:
        """Feed block ``seq`` of each channel to its mode bands (in block order, whatever the
        arrival order), the vertical mode at ``fn_hz``, and return, per channel, its largest
        band level as a fraction of that mode's raise level (agent.monitor.modes)."""
        out: dict[str, float] = {}
        if not blocks:
            return out
        m = self.config.modes
        freqs = mode_frequencies_hz(
            fn_hz,
            self.config.bin.lateral_stiffness_ratio,
            m.torsion_freq_ratio,
            m.vertical_forced_centre,
        ).tolist()
        scale = self._mode_scale
        accels = [self.accels[cid] for cid in blocks]
        # every channel's bands in one kernel call per bank
        all_levels = update_levels_many(
            [a.modes for a in accels],
            [x for x, _ in blocks.values()],
            [[freqs[i] for i in a.mode_index] for a in accels],
            [contiguous and a.mode_seq == seq - 1
             for a, (_, contiguous) in zip(accels, blocks.values(), strict=True)],
        )  # fmt: skip
        for cid, a, levels in zip(blocks, accels, all_levels, strict=True):
            idx = a.mode_index
            a.mode_seq = seq
            if not any(math.isfinite(v) for v in levels):
                continue
            # numpy's nanmax of the products in Python floats (the same products, NaN left
            # out, the same maximum) without its ~10 us per channel
            fractions = [
                p for v, i in zip(levels, idx, strict=True) if not math.isnan(p := v * scale[i])
            ]
            if fractions and math.isfinite(v := max(fractions)):
                out[cid] = v
        return out

    def _relative_fractions(
        self, t_s: float, bands: dict[str, float], mass_kg: float
    ) -> dict[str, float]:
        """Per vertical channel, its vertical bands' level against this discharge's own recent
        level (agent.monitor.baseline): ``min(level / baseline / modes.vertical_relative_ratio,
        level / modes.vertical_relative_min_m_s2)``, 1 where both criteria are just met. Only
        in a discharge the flow state saw start (the baselines restart with it), with the bin
        (vibrating mass ``mass_kg``) at least RELATIVE_MIN_FILL full; nothing without load
        cells."""
        m = self.config.modes
        change = self._last_flow_change(t_s)
        if not (m.vertical_relative_ratio > 0 and change is not None and change[1]):
            return {}
        if self._baselines_from_s != change[0]:
            for a in self.accels.values():
                if a.baseline is not None:
                    a.baseline.reset()
            self._baselines_from_s = change[0]
        b = self.config.bin
        ore_kg = mass_kg - b.stationary_mass_kg
        judged = ore_kg >= RELATIVE_MIN_FILL * b.capacity_kg  # False for NaN
        out: dict[str, float] = {}
        for cid, a in self.accels.items():
            if a.baseline is None:
                continue
            level = bands.get(cid, math.nan) * m.vertical_raise_m_s2
            base = a.baseline.update(t_s, level)
            if judged and base > 0 and math.isfinite(level):
                out[cid] = min(level / base / m.vertical_relative_ratio,
                               level / m.vertical_relative_min_m_s2)  # fmt: skip
        return out

    def _monitor_at(self, t_s: float) -> tuple[float, float]:
        """The support monitor's (vertical natural frequency Hz, vibrating mass kg) at its
        newest grid time up to ``t_s``; NaN before the first."""
        for t, f, mass_kg in reversed(self._fn_history):
            if t <= t_s:
                return f, mass_kg
        return math.nan, math.nan

    def _awaits_modes(self, t_s: float) -> bool:
        """Whether the mode bands at ``t_s`` must wait for the natural frequency (as
        ``_awaits_flow``: only while the load cells that give it are healthy)."""
        if not self._tick_x or self.monitor is None:
            return False
        known = self._fn_history[-1][0] if self._fn_history else -math.inf
        if known >= t_s - MODE_FREQ_LAG_S:
            return False
        return self._load_cells_usable()

    def _load_cells_usable(self) -> bool:
        """Whether any load cell is outside a bad data-quality state (so the support monitor's
        outputs will come)."""
        return any(self.quality.state(self._lc_key(lc)) not in BAD_STATES for lc in LOAD_CELLS)

    def _awaits_flow(self, t_s: float) -> bool:
        """Whether the level rules at ``t_s`` must wait for the load cells' flow state: only
        while a support monitor runs on load cells that are not in a bad state (a silent or
        missing load-cell driver never holds the levels back beyond the straggler limit)."""
        uses_flow = (self.config.bin.opening_level_factor != 1.0
                     or self.config.modes.vertical_relative_ratio > 0)  # fmt: skip
        if self.monitor is None or not uses_flow:
            return False
        if t_s <= self._flow_until_s + CLOCK_TOLERANCE_S:
            return False
        return self._load_cells_usable()

    def _opening_scale(self, t_s: float) -> float:
        """Raise-level factor of the quake level rules at ``t_s``: after the live flow state
        started or ended a discharge at ``t0``, 1 + (F - 1) exp(-(t - t0) / tau) with F
        ``bin.opening_level_factor`` and tau ``bin.opening_decay_s``, for 2 tau: the surge of the
        flow and the jolt of the gate ring the lightly damped sway down over 1 / (zeta omega)."""
        b = self.config.bin
        change = self._last_flow_change(t_s)
        if change is None or b.opening_level_factor == 1.0:
            return 1.0
        age = t_s - change[0]
        if age >= 2.0 * b.opening_decay_s:
            return 1.0  # the transient has rung down (to exp(-2) of its lift)
        return 1.0 + (b.opening_level_factor - 1.0) * math.exp(-age / b.opening_decay_s)

    def _last_flow_change(self, t_s: float) -> tuple[float, bool] | None:
        """The live flow state's newest (time s, into a discharge) change up to ``t_s``."""
        past = [c for c in self._flow_changes if c[0] <= t_s]
        return past[-1] if past else None

    def _note_flow_state(self, times_s: np.ndarray, states: np.ndarray) -> None:
        """Gate openings and closings from the live flow state (``agent.monitor.mass``
        STATE_*): into or out of a discharge. Not the state the monitor settles into in its
        first FLOW_SETTLE_S (an agent started, or a monitor restarted, mid-discharge)."""
        discharging = (STATE_DISCHARGING, STATE_DISCHARGING_FILLING)
        settled_s = (self._lc_t0_s if self._lc_t0_s is not None else -math.inf) + FLOW_SETTLE_S
        for t, st in zip(times_s.tolist(), states.tolist(), strict=True):
            was = self._flow_state
            if was is not None and (was in discharging) != (st in discharging) and t >= settled_s:
                self._flow_changes = [*self._flow_changes[-3:], (float(t), st in discharging)]
            self._flow_state = int(st)

    # ---------------------------------------------------------------- load cells + EOM
    def _force(self) -> Step:
        """Feed complete load-cell reads and equation-of-motion accelerations to the monitor.

        A read is summed over LC1..LC4 only when all four arrived with the same length (a sum
        over three would be a wrong weight); the motion is the mean of the EOM accelerometers
        that delivered the block. A break in either stream (lost or dropped reads) restarts the
        monitor, whose filters and buffers assume contiguous data: never a shifted clock.
        """
        step = Step()
        if self.monitor is None:
            return step
        for idx in sorted(self._lc):
            group = self._lc[idx]
            # Wait for the other cells of this read, except those known to be unusable.
            expected = {lc for lc in LOAD_CELLS if self.quality.state(self._lc_key(lc))
                        not in BAD_STATES}  # fmt: skip
            if not expected <= set(group) and len(self._lc) < STRAGGLER_BLOCKS:
                break
            del self._lc[idx]
            lc_sum, t0, n = self._lc_read(group, step)
            if lc_sum is None:
                # no weight from this read: the flow state stays, known through its end
                end = t0 + n / self.infos[LOAD_CELLS[0]].sample_rate_hz
                self._flow_until_s = max(self._flow_until_s, end)
                continue
            if self._lc_next_s is not None and abs(t0 - self._lc_next_s) > 1e-3:
                self._restart_monitor()
            end = t0 + n / self.infos[LOAD_CELLS[0]].sample_rate_hz
            self._lc_next_s = end
            tray = self._take_tray(end)
            out = self.monitor.update(lc_sum, t0, np.empty(0), 0.0, *tray)
            if self._lc_t0_s is None:
                self._lc_t0_s = t0
            step.extend(self._monitor_step(out))
            self._flow_until_s = max(self._flow_until_s, end)
        if self._lc_t0_s is None:
            # The monitor's clock starts with the first load-cell read; until then keep only the
            # newest 20 s of motion, so a silent load-cell driver cannot grow memory.
            for idx in sorted(self._eom)[:-200]:
                del self._eom[idx]
            return step
        for idx in sorted(self._eom):
            group = self._eom[idx]
            live_eom = {c for c in self.eom_ids if c in self._live}
            if not live_eom <= set(group) and len(self._eom) < STRAGGLER_BLOCKS:
                break
            del self._eom[idx]
            # Accelerometers in a bad data-quality state never got here: left out of the mean.
            blocks = [group[c] for c in self.eom_ids if c in group]
            if not blocks:
                continue
            t0 = self._t(blocks[0].t0_ns)
            if t0 < self._lc_t0_s or len({b.n for b in blocks}) != 1:
                continue  # motion from before the load cells started, or a malformed read
            if t0 > (self._lc_next_s or 0.0) + LC_SILENCE_S:
                continue  # the load cells went silent: motion alone would only pile up
            if self._eom_next_s is not None and abs(t0 - self._eom_next_s) > 1e-3:
                self._restart_monitor()  # starts again with the next load-cell read
                break
            self._eom_next_s = t0 + blocks[0].n / blocks[0].sample_rate_hz
            acc = np.mean([b.samples.astype(np.float64) for b in blocks], axis=0)
            out = self.monitor.update(np.empty(0), 0.0, acc, t0)
            step.extend(self._monitor_step(out))
        return step

    def _lc_key(self, lc: str) -> str:
        info = self.infos.get(lc)
        return info.key if info is not None else lc

    def _lc_read(
        self, group: dict[str, wire.Block], step: Step
    ) -> tuple[np.ndarray | None, float, int]:
        """Sum of one load-cell read, without any cell in a bad data-quality state.

        All four healthy: their sum (and the cells' shares are learnt or checked,
        :class:`agent.monitor.quality.LoadShareMonitor`). One cell bad (NaN, flat, saturated,
        spikes, dead, drifting, silent, clock) once the shares are learnt: the sum is reconstructed
        from the other three (``mass_status`` 1, ``ore_mass_sigma`` widened by the learnt
        reconstruction error). Otherwise no sum at all: the mass is held (not published) and
        ``mass_status`` is 2, unavailable. Returns (sum N or None, t0 s, samples).
        """
        blocks = {lc: group[lc] for lc in LOAD_CELLS if lc in group}
        lost = [lc for lc in LOAD_CELLS if lc not in blocks]
        if any(self.quality.state(self._lc_key(lc)) not in BAD_STATES for lc in lost):
            # A healthy cell lost this read (reported as a gap): skip the read; the monitor
            # restarts at the next one rather than take a sum with a hole in it.
            first = next(iter(blocks.values()))
            return None, self._t(first.t0_ns), first.n
        # The cells of one read share one amplifier clock: a cell stamped elsewhere (its clock
        # stepped) is left out of this read rather than shift the monitor's time.
        t0_ns = _median_int([b.t0_ns for b in blocks.values()])
        off = {lc for lc, b in blocks.items() if abs(b.t0_ns - t0_ns) > CLOCK_TOLERANCE_S * 1e9}
        if len(off) < len(blocks):
            blocks = {lc: b for lc, b in blocks.items() if lc not in off}
        ns = {b.n for b in blocks.values()}
        first = next(iter(blocks.values()))
        t0 = self._t(first.t0_ns)
        n = first.n
        if len(ns) != 1:
            self._set_mass_status(MASS_UNAVAILABLE, t0, step, "load-cell reads of unequal length")
            return None, t0, n
        # Cells bad by their own signal; "dead" and "drift" come from the share check itself,
        # which keeps judging them (so that a cell that recovers is taken back).
        share_states = ("dead", "drift")
        healthy = [
            lc
            for lc, b in blocks.items()
            if self.quality.state(b.key) not in BAD_STATES
            or self.quality.state(b.key) in share_states
        ]
        if len(healthy) == len(LOAD_CELLS):
            # one (4, n) array: its row means and deviations are those of each cell's block
            x = np.array([blocks[lc].samples for lc in LOAD_CELLS], dtype=np.float64)
            means = x.mean(axis=1)
            stds = x.std(axis=1)
            verdict = self.shares.update(means, n / first.sample_rate_hz, t0, stds)
            for lc in LOAD_CELLS:
                key = blocks[lc].key
                self.quality.set_external(key, *(verdict.bad.get(lc) or (None,)))
            if verdict.bad:
                healthy = [lc for lc in healthy if lc not in verdict.bad]
        if len(healthy) == len(LOAD_CELLS):
            self._set_mass_status(MASS_OK, t0, step, "")
            return np.sum(x, 0), t0, n  # healthy only shrank: x holds all four
        if len(healthy) == len(LOAD_CELLS) - 1 and self.shares.learnt:
            self._mass_rel_sigma = self.shares.rel_sigma(healthy)
            bad = sorted(set(LOAD_CELLS) - set(healthy))
            self._set_mass_status(
                MASS_RECONSTRUCTED, t0, step, f"sum reconstructed without {', '.join(bad)}"
            )
            samples = {lc: blocks[lc].samples for lc in healthy}
            return self.shares.reconstruct(samples, healthy), t0, n
        self._set_mass_status(
            MASS_UNAVAILABLE,
            t0,
            step,
            f"{len(LOAD_CELLS) - len(healthy)} load cell(s) unusable"
            + ("" if self.shares.learnt else ", shares not learnt yet"),
        )
        return None, t0, n

    def _set_mass_status(self, status: int, t_s: float, step: Step, why: str) -> None:
        if status != self.mass_status:
            self.mass_status = status
            self.mass_status_detail = why
            step.series.append(Series("mass_status", "ratio", t_s, 10.0, np.array([status], float)))
            self.latest["mass_status"] = float(status)
        if "mass_degraded" in self.alerts.rules:
            step.alerts += self.alerts.update(t_s, "mass_degraded", {"mass": float(status)})

    def _restart_monitor(self) -> None:
        """Start the support monitor afresh after a break in its input streams."""
        self.monitor = self._make_monitor(list(self.infos.values()))
        self._lc_t0_s = None
        self._lc_next_s = None
        self._eom_next_s = None
        self._flow_state = None
        if self.resonance is not None:
            self.resonance.restart()
        self.monitor_restarts += 1

    def _take_tray(self, until_s: float) -> tuple[np.ndarray | None, float | None]:
        ready = [b for b in self._tray if self._t(b.t0_ns) < until_s]
        if not ready:
            return None, None
        self._tray = [b for b in self._tray if self._t(b.t0_ns) >= until_s]
        x = np.concatenate([b.samples.astype(np.float64) for b in ready])
        return x, self._t(ready[0].t0_ns)

    def _monitor_step(self, out: MonitorBlock) -> Step:
        step = Step()
        n = out.time_s.size
        if n:
            rate = self.monitor.grid_rate_hz
            t0 = float(out.time_s[0])
            for name, quantity, values in (
                ("total_mass", "mass", out.mass_kg),
                ("acc_eom", "accel", out.acc_m_s2),
                ("thesis_acc", "accel", out.thesis_acc_m_s2),
                ("reaction", "force", out.reaction_n),
                ("support_residual", "force", out.residual_n),
                ("support_residual_norm", "ratio", out.residual_norm),
                ("excitation", "force", out.excitation_n),
                ("load_factor", "ratio", out.load_factor_rms),
                ("thesis_error_norm", "ratio", out.thesis_error_norm),
                ("stiffness", "stiffness", out.stiffness_n_m),
                ("natural_freq", "freq", out.natural_freq_hz),
                ("natural_freq_nominal", "freq", out.natural_freq_nominal_hz),
            ):
                step.series.append(Series(name, quantity, t0, rate, values))
                self.latest[name] = float(values[-1])
            res = self._resonance_step(out)
            step.series.append(Series("pulse_rate", "freq", t0, rate, res.pulse_rate_hz))
            self.latest["pulse_rate"] = float(res.pulse_rate_hz[-1])
            step.alerts += self._monitor_rules(out, res)
        mb = out.mass_block
        if mb is not None and mb.time_s.size:
            rate = self.monitor.mass.fe
            sigma = mb.ore_mass_sigma_kg
            if self.mass_status == MASS_RECONSTRUCTED:
                # Reconstructed sum: its relative error applies to the whole vibrating mass.
                total = mb.ore_mass_kg + self.config.bin.stationary_mass_kg
                sigma = np.hypot(sigma, self._mass_rel_sigma * total)
            for name, quantity, values in (
                ("ore_mass", "mass", mb.ore_mass_kg),
                ("ore_mass_sigma", "mass", sigma),
                ("flow", "flow", mb.flow_kg_s),
                ("flow_sigma", "flow", mb.flow_sigma_kg_s),
                ("outflow", "flow", mb.outflow_kg_s),
                ("outflow_sigma", "flow", mb.outflow_sigma_kg_s),
                ("feed", "flow", mb.feed_kg_s),
                ("feed_sigma", "flow", mb.feed_sigma_kg_s),
                ("state", "ratio", mb.state.astype(np.float64)),
                ("mass_quality", "ratio", mb.quality.astype(np.float64)),  # agent.monitor.mass bits
            ):
                step.series.append(Series(name, quantity, float(mb.time_s[0]), rate, values))
                self.latest[name] = float(values[-1])
        if mb is not None and mb.live_time_s.size:
            self._note_flow_state(mb.live_time_s, mb.live_state)
        if mb is not None and mb.live_time_s.size and "bin_config" in self.alerts.rules:
            step.alerts += self._bin_fit(mb)
        return step

    def _bin_fit(self, mb) -> list[AlertEvent]:
        """Rule ``bin_config``: what the load cells weigh against the configured bin. The ore
        seen (``sum / g - stationary``) beyond ``[0, capacity]``, as a fraction of the
        capacity; the rule's minimum duration lets transients (pulses, a gate opening) pass."""
        b = self.config.bin
        ore = mb.observed_mass_kg
        good = np.isfinite(ore)
        if self.mass_status != MASS_OK or not good.any():
            return []
        ore = float(np.mean(ore[good]))
        if self.monitor.mass.tare_kg is not None and b.tare_from_data:
            ore += self.monitor.mass.tare_kg - b.stationary_mass_kg
        excess = max(ore - b.capacity_kg, -ore, 0.0) / b.capacity_kg
        return self.alerts.update(float(mb.live_time_s[-1]), "bin_config", {"bin": excess})

    def _resonance_step(self, out: MonitorBlock) -> ResonanceBlock:
        """Pulse rate and lock-in from the reconstructed excitation, against the vertical mode
        (identified when the bin moves enough, else nominal) and the lateral one
        (``bin.lateral_stiffness_ratio``: f_lat = f_n sqrt(k_lat / k))."""
        b = self.config.bin
        if self.resonance is None:
            cfg = ResonanceConfig(damping_ratio=max(b.damping_ratio, 1e-3))
            self.resonance = ResonanceTracker(cfg, self.monitor.grid_rate_hz, len(RESONANCE_MODES))
        fn_id = out.natural_freq_hz
        with np.errstate(invalid="ignore"):
            ok = out.excited & np.isfinite(fn_id) & (fn_id > 0)
        fn = np.where(ok, fn_id, out.natural_freq_nominal_hz)
        if math.isfinite(fn[-1]) and fn[-1] > 0:
            self._fn_history.append((float(out.time_s[-1]), float(fn[-1]), float(out.mass_kg[-1])))
        modes = np.vstack([fn, fn * math.sqrt(b.lateral_stiffness_ratio)])
        return self.resonance.update(out.time_s, out.excitation_n, modes)

    def _monitor_rules(self, out: MonitorBlock, res: ResonanceBlock) -> list[AlertEvent]:
        """Rules on the monitor's grid, evaluated at the first grid sample of each RULE_TICK_S."""
        events: list[AlertEvent] = []
        k_nominal = self.config.bin.stiffness_n_per_m
        tick = np.floor(out.time_s / RULE_TICK_S).astype(np.int64)
        new = np.flatnonzero(np.diff(np.concatenate(([self._last_tick], tick))) > 0)
        self._last_tick = int(tick[-1])
        # A sum rebuilt from three cells with static shares is fine for the weight but not for
        # the dynamic reaction (a rocking couple no longer cancels): while the load cells are
        # degraded the support rules get no vote (NaN withdraws it) rather than false alarms.
        degraded = self.mass_status != MASS_OK
        d_min = self.config.bin.resonance_min_amplification
        for j in new:
            t = float(out.time_s[j])
            # Each mode's lock-in share votes while a pulse harmonic amplifies there (NaN: no
            # pulse rate, or the pulses far from the mode); not on a sum of three cells.
            lock = {
                mode: float(res.lock_in[m, j])
                if not degraded and res.amplification[m, j] >= d_min
                else math.nan
                for m, mode in enumerate(RESONANCE_MODES)
            }
            events += self.alerts.update(t, "resonance", lock)
            if not out.excited[j]:
                continue  # too little motion to identify anything: no vote
            ratio = math.nan if degraded else float(out.stiffness_n_m[j] / k_nominal)
            residual = math.nan if degraded else float(out.residual_norm[j])
            events += self.alerts.update(t, "stiffness_loss", {"support": ratio})
            events += self.alerts.update(t, "support_residual", {"support": residual})
        return events

    def _health(self, t_s: float) -> list[AlertEvent]:
        # One 0/1 value per channel, so the advisory names the channels that are bad, and one
        # that recovers stops holding it up (a rule keeps the last value of a channel not fed).
        # Two keys ending in the same id (e.g. a hostile key) must not mask a bad channel.
        bad = set(self.quality.bad_channels())
        values: dict[str, float] = {}
        for key in self.quality.channels:
            name = key.rsplit("/", 1)[-1]
            values[name] = max(values.get(name, 0.0), float(key in bad))
        events = self.alerts.update(t_s, "sensor_health", values)
        if self.bin_differences and "bin_description" in self.alerts.rules:
            events += self.alerts.update(t_s, "bin_description", self.bin_differences)
        return events
