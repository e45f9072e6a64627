"""Data-quality state of every channel, reported once per change, not once per block.

States, worst first (``BAD_STATES`` make a channel unusable for estimation):

``malformed``  payloads that do not decode;
``silent``     no block for ``silent_after_s`` of acquisition time while other channels go on;
``clock``      the channel's timestamps jumped backwards or forwards, or it sent duplicated or
               out-of-order blocks (sticky for ``sticky_s``; such blocks are never used);
``fault``      sensor-fault flag or non-finite samples (NaN, inf);
``dead``       a load cell reading about zero while its learnt share of the load is not
               (:class:`LoadShareMonitor`);
``flat``       no variation for ``flat_after_s`` (accelerometers and load cells);
``saturated``  clipping or over-range flag, or samples pinned at the sensor's range
               (``range_min`` / ``range_max`` of its metadata) without a flag;
``spike``      isolated outliers (a sample far from both neighbours; sticky for ``sticky_s``);
``drift``      a slow offset: an accelerometer whose long-term mean leaves zero (the sensors
               are AC-coupled), or a load cell whose share of the sum leaves its learnt share;
``gap``        blocks lost (see the continuity tracker), sticky;
``restarted``  sequence back to 0, sticky;
``ok``.

Time is the acquisition clock of the data, never wall clock, so a replay at any speed reports
exactly what the live run reported. Continuity is judged from the tracker's structured
:class:`drivers.continuity.Note` (its ``kind``), never from words in its text.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from agent.monitor.states import BAD_STATES, STATES
from drivers import continuity, wire
from drivers.layout import LOAD_CELL_IDS

FLAT_CHECKED = frozenset({"accel", "force"})
RANGE_CHECKED = frozenset({"accel", "force"})  # the tray legitimately reads its lower bound 0
STICKY = frozenset({"gap", "restarted", "clock", "spike"})
_CLOCK_KINDS = frozenset({continuity.TIMING, continuity.DUPLICATE, continuity.OUT_OF_ORDER})

SPIKE_MIN_SAMPLES = 16  # blocks shorter than this are not judged for spikes
SPIKE_SIGMAS = 12.0  # a spike departs from both neighbours by this many robust sigmas of diff
SPIKE_SPREAD = 3.0  # ...and by this many robust standard deviations of the block itself
SPIKE_FLOOR_NOISE = 20.0  # ...and by at least this many times the sensor's rated noise RMS
ACCEL_DRIFT_TAU_S = 5.0  # time constant of the accelerometer's running mean
ACCEL_DRIFT_M_S2 = 0.05  # |running mean| above this is a drift (AC-coupled sensors read 0 mean)
ACCEL_DRIFT_RMS_FRACTION = 0.5  # ...and above this fraction of the running RMS
REF_TAU_S = 0.5  # time constant of the recent four-cell total (dead load-cell test)
RANGE_TOLERANCE = 1e-6  # relative: a sample within this of a range limit is pinned there


@dataclass(frozen=True)
class QualityChange:
    t_s: float
    key: str
    state: str
    previous: str
    detail: str


@dataclass
class _Channel:
    state: str = "ok"
    # -inf / NaN until the channel delivers: a channel known from the metadata only is not a
    # time (an agent joining mid-run saw "40 s ahead" and "no data since 0.0 s")
    last_end_s: float = -math.inf
    last_seen_s: float = math.nan  # the run's "now" when the channel last delivered a block
    flat_since_s: float | None = None
    last_value: float = np.nan
    hold_s: float = 0.0  # sticky states stay until this time before going back to ok
    range_min: float = -math.inf
    range_max: float = math.inf
    noise_rms: float = 0.0
    quantity: str = ""
    judged: bool = False  # metadata known: range, spike and drift checks apply
    mean_s: float = 0.0  # seconds of data in the running mean
    mean: float = 0.0
    mean_square: float = 0.0
    external: tuple[str, str] | None = None  # (state, detail) set by a cross-channel check


def spike_count(x: np.ndarray, noise_rms: float = 0.0) -> int:
    """Number of isolated outliers in ``x`` (1-D).

    A sample is a spike when it departs from the midpoint of its two neighbours by more than
    ``SPIKE_SIGMAS`` robust standard deviations of that departure over the block (1.4826 x its
    median absolute deviation) and ``SPIKE_FLOOR_NOISE`` x the sensor noise RMS, while the two
    neighbours agree with each other better than that departure. A step, a shock that rings on,
    or a fast but smooth motion is not a spike. Non-finite samples are never counted (they are
    the ``fault`` state's business).
    """
    if x.size < SPIKE_MIN_SAMPLES:
        return 0
    y = np.ascontiguousarray(x, dtype=np.float64)
    return int(_spike_kernel(y, SPIKE_FLOOR_NOISE * noise_rms))


@njit(cache=True, nogil=True)
def _spike_kernel(y: np.ndarray, floor: float) -> int:
    """:func:`spike_count` on a float64 block: four medians by numba's selection and one pass,
    ~5 us for a 0.1 s block (numpy's four medians took ~90 us, the agent's largest single
    cost per block)."""
    n = y.shape[0]
    e = np.empty(n - 2)
    for i in range(n - 2):
        e[i] = y[i + 1] - 0.5 * (y[i] + y[i + 2])
    sigma = 1.4826 * np.median(np.abs(e - np.median(e)))
    # The threshold is at least this; when no departure whose neighbours agree exceeds it,
    # there is no spike whatever the block's spread, and its two medians (half the cost on
    # recorded blocks, whose quickselects take ~3 us each) are not needed.
    least = max(SPIKE_SIGMAS * sigma, floor, 1e-12)
    top = 0.0
    for i in range(n - 2):
        a = abs(e[i])
        if abs(y[i + 2] - y[i]) < 0.25 * a and a > top:
            top = a
    if top <= least:
        return 0
    spread = 1.4826 * np.median(np.abs(y - np.median(y)))
    thr = max(SPIKE_SIGMAS * sigma, SPIKE_SPREAD * spread, floor, 1e-12)
    count = 0
    for i in range(n - 2):
        a = abs(e[i])
        count += (a > thr) & (abs(y[i + 2] - y[i]) < 0.25 * a)
    return count


@njit(cache=True, nogil=True)
def _block_stats(
    x: np.ndarray, lo: float, hi: float
) -> tuple[bool, float, float, int, float, float]:
    """One pass over a non-empty block: (all finite, min, max, samples at or beyond [lo, hi],
    mean, mean square). ``lo``/``hi`` come in the samples' dtype, so a float32 block is compared
    in float32 as numpy compares it."""
    finite = True
    mn = x[0]
    mx = x[0]
    pinned = 0
    s = 0.0
    ss = 0.0
    for i in range(x.shape[0]):
        v = x[i]
        if not np.isfinite(v):
            finite = False
        if v < mn:
            mn = v
        if v > mx:
            mx = v
        if v >= hi or v <= lo:
            pinned += 1
        d = np.float64(v)
        s += d
        ss += d * d
    n = x.shape[0]
    return finite, np.float64(mn), np.float64(mx), pinned, s / n, ss / n


@functools.lru_cache(maxsize=256)
def _pinned_limits(dtype: np.dtype, range_min: float, range_max: float) -> tuple:
    """(lo, hi) in ``dtype``: a sample at or beyond them is pinned at the sensor's range
    (the same few channel ranges every block, so kept rather than recomputed)."""
    hi = range_max - RANGE_TOLERANCE * abs(range_max)
    lo = range_min + RANGE_TOLERANCE * abs(range_min)
    with np.errstate(over="ignore"):
        return dtype.type(lo), dtype.type(hi)


@dataclass
class QualityMonitor:
    silent_after_s: float = 2.0
    flat_after_s: float = 1.0
    sticky_s: float = 2.0
    clock_offset_s: float = 2.0  # a channel this far from the others' median time is ``clock``
    channels: dict[str, _Channel] = field(default_factory=dict)
    latest_s: float = 0.0
    first_s: float | None = None  # run time of the first block judged: "since" of the others
    # Per block, kept rather than recomputed over every channel (~20 us a block with 21):
    # the channels' ``last_end_s`` that are times (the run's "now" is their median), and the
    # earliest "seen" of the channels not silent at the last full tick with the channel count
    # then (a channel's "seen" only grows, so while ``latest_s - floor <= silent_after_s`` no
    # channel can fall silent; any state change or new channel asks for a full pass again).
    _ends: dict[str, float] = field(default_factory=dict, init=False, repr=False)
    _seen_floor_s: float = field(default=math.inf, init=False, repr=False)
    _seen_floor_n: int = field(default=-1, init=False, repr=False)

    def configure(self, info: wire.ChannelInfo) -> None:
        """Take a channel's metadata: its range (for pinned samples), noise, quantity."""
        ch = self.channels.setdefault(info.key, _Channel())
        lo, hi = float(info.range_min), float(info.range_max)
        ch.range_min = lo if math.isfinite(lo) else -math.inf
        ch.range_max = hi if math.isfinite(hi) else math.inf
        ch.noise_rms = float(info.noise_rms) if math.isfinite(info.noise_rms) else 0.0
        ch.quantity = info.quantity
        ch.judged = True

    def observe(
        self, block: wire.Block, t0_s: float, continuity_note: continuity.Note | None
    ) -> list[QualityChange]:
        """Judge one decoded block (``t0_s``: its first-sample time on the run's clock, s)."""
        ch = self.channels.get(block.key)
        if ch is None:
            ch = self.channels[block.key] = _Channel()
        if self.first_s is None:
            self.first_s = self.latest_s = t0_s
        end_s = t0_s + block.n / block.sample_rate_hz
        kind = getattr(continuity_note, "kind", None)
        prev_end_s = ch.last_end_s
        ch.last_end_s = max(ch.last_end_s, end_s)
        self._note_end(block.key, ch)
        # The run's "now" is the median channel's latest data, so one block with a wild
        # timestamp cannot make every other channel look silent.
        ends = sorted(self._ends.values())
        self.latest_s = max(self.latest_s, ends[len(ends) // 2])
        ch.last_seen_s = self.latest_s
        offset_s = end_s - self.latest_s
        stats = self._stats(block, ch)
        finite = stats[0]
        # A stream that restarted or lost blocks may legitimately be ahead of channels that have
        # not delivered since (a whole driver restarting, a router back): not judged by offset.
        clock = kind in _CLOCK_KINDS or (
            kind not in (continuity.RESTARTED, continuity.LOST)
            and len(self.channels) >= 3
            and abs(offset_s) > self.clock_offset_s
        )
        if kind in _CLOCK_KINDS:
            # Times of a block with a broken clock are not the channel's progress.
            ch.last_end_s = prev_end_s
            self._note_end(block.key, ch)
        if clock:
            ch.hold_s = self.latest_s + self.sticky_s  # sticky on the run's time, not its own
        if kind in _CLOCK_KINDS:
            state, detail = "clock", str(continuity_note)
        elif clock:
            # Every channel is on one acquisition clock: a channel far from the others' median
            # has a clock that jumped (its data cannot be paired with the others').
            state = "clock"
            detail = (
                f"timestamps {abs(offset_s):.3f} s "
                f"{'ahead of' if offset_s > 0 else 'behind'} the other channels"
            )
        elif block.quality & wire.SENSOR_FAULT or not finite:
            state, detail = "fault", "sensor fault flag or non-finite samples"
        elif ch.external is not None and ch.external[0] in ("dead",):
            state, detail = ch.external
        elif (flat := self._flat(block, ch, t0_s, end_s, stats)) is not None:
            state, detail = "flat", flat
        elif block.quality & (wire.SATURATED | wire.OVER_RANGE):
            state, detail = "saturated", ", ".join(block.flag_names())
        elif (pinned := self._pinned(block, ch, stats)) is not None:
            state, detail = "saturated", pinned
        elif (spikes := self._spikes(block, ch)) is not None:
            state, detail, ch.hold_s = "spike", spikes, end_s + self.sticky_s
        elif ch.external is not None:
            state, detail = ch.external
        elif (drift := self._drift(block, ch, stats)) is not None:
            state, detail = "drift", drift
        elif kind == continuity.RESTARTED:
            state, detail, ch.hold_s = "restarted", str(continuity_note), end_s + self.sticky_s
        elif kind == continuity.LOST:
            state, detail, ch.hold_s = "gap", str(continuity_note), end_s + self.sticky_s
        elif ch.state in STICKY and (self.latest_s if ch.state == "clock" else end_s) < ch.hold_s:
            return []
        else:
            state, detail = "ok", ""
        if state in BAD_STATES and state != "drift":
            ch.mean = ch.mean_square = ch.mean_s = 0.0  # judge drift afresh once it is back
        # A clock problem is reported at the run's time, not at the block's own (wrong) time.
        t_s = self.latest_s if state == "clock" else end_s
        return self._set(t_s, block.key, ch, state, detail)

    def _note_end(self, key: str, ch: _Channel) -> None:
        if ch.last_end_s > -math.inf:
            self._ends[key] = ch.last_end_s
        else:
            self._ends.pop(key, None)

    def set_external(self, key: str, state: str | None, detail: str = "") -> None:
        """State found by a cross-channel check (``dead`` / ``drift`` load cell), or None to
        withdraw it; applied from the channel's next block."""
        if state is not None and state not in STATES:
            raise ValueError(f"unknown data-quality state {state!r}")
        ch = self.channels.setdefault(key, _Channel())
        ch.external = None if state is None else (state, detail)

    @staticmethod
    def _stats(block: wire.Block, ch: _Channel) -> tuple[bool, float, float, int, float, float]:
        """:func:`_block_stats` of the block against the channel's pinned-sample limits."""
        x = block.samples
        if x.size == 0 or x.dtype not in (np.float32, np.float64):
            x = np.asarray(x, dtype=np.float64)
            if x.size == 0:
                return True, math.nan, math.nan, 0, math.nan, math.nan
        lo_t, hi_t = _pinned_limits(x.dtype, ch.range_min, ch.range_max)
        return _block_stats(np.ascontiguousarray(x), lo_t, hi_t)

    def _flat(
        self, block: wire.Block, ch: _Channel, t0_s: float, end_s: float, stats: tuple
    ) -> str | None:
        """Detail text if the channel has not varied for ``flat_after_s``, else None.

        Only sensors whose own noise always moves the reading are judged (accelerometers, load
        cells); the tray beams legitimately read a constant while nothing falls on them.
        """
        if block.quantity not in FLAT_CHECKED:
            return None
        x = block.samples
        lo, hi = stats[1], stats[2]
        if hi == lo and (ch.flat_since_s is not None or lo == ch.last_value):
            if ch.flat_since_s is None:
                ch.flat_since_s = t0_s
        else:
            ch.flat_since_s = None
        ch.last_value = float(x[-1])
        if ch.flat_since_s is not None and end_s - ch.flat_since_s >= self.flat_after_s:
            return f"constant at {lo:.6g} {block.unit} since {ch.flat_since_s:.1f} s"
        return None

    def _pinned(self, block: wire.Block, ch: _Channel, stats: tuple) -> str | None:
        """Samples at or beyond the sensor's range even though the driver set no flag."""
        if block.quantity not in RANGE_CHECKED or not ch.judged:
            return None
        n = int(stats[3])
        if n == 0:
            return None
        return (
            f"{n} sample(s) pinned at the sensor range [{ch.range_min:.6g}, {ch.range_max:.6g}] "
            f"{block.unit} without a driver flag"
        )

    def _spikes(self, block: wire.Block, ch: _Channel) -> str | None:
        if block.quantity not in FLAT_CHECKED or not ch.judged:
            return None
        n = spike_count(block.samples, ch.noise_rms)
        return f"{n} isolated outlier(s) in block seq {block.seq}" if n else None

    def _drift(self, block: wire.Block, ch: _Channel, stats: tuple) -> str | None:
        """Running mean of an accelerometer (time constant ``ACCEL_DRIFT_TAU_S``) beyond
        ``ACCEL_DRIFT_M_S2``; the sensors and the DAQ are AC-coupled, so it must stay near 0."""
        if block.quantity != "accel" or not ch.judged:
            return None
        dt = block.n / block.sample_rate_hz
        if not stats[0]:
            return None
        a = math.exp(-dt / ACCEL_DRIFT_TAU_S)
        ch.mean = a * ch.mean + (1.0 - a) * stats[4]
        ch.mean_square = a * ch.mean_square + (1.0 - a) * stats[5]
        ch.mean_s += dt
        rms = math.sqrt(ch.mean_square)
        # A motion (even a quake's onset through the high-pass) leaves a small mean beside its
        # RMS; an offset makes the mean most of the RMS.
        if (
            ch.mean_s >= ACCEL_DRIFT_TAU_S
            and abs(ch.mean) > ACCEL_DRIFT_M_S2
            and abs(ch.mean) > ACCEL_DRIFT_RMS_FRACTION * rms
        ):
            return (
                f"mean {ch.mean:+.3g} m/s^2 over {ACCEL_DRIFT_TAU_S:g} s, {abs(ch.mean) / rms:.0%}"
                " of the RMS (AC-coupled: 0)"
            )
        return None

    def observe_malformed(self, t_s: float, key: str, error: str) -> list[QualityChange]:
        ch = self.channels.setdefault(key, _Channel())
        return self._set(t_s, key, ch, "malformed", error)

    def mark(self, t_s: float, key: str, state: str, detail: str) -> list[QualityChange]:
        """Set a known channel's state from outside the block checks (a processing error)."""
        ch = self.channels.get(key)
        return [] if ch is None else self._set(t_s, key, ch, state, detail)

    def tick(self) -> list[QualityChange]:
        """Mark channels that fell silent while the rest of the run went on."""
        out = []
        if self.first_s is None:
            return out  # no data at all yet: nothing to be silent against
        if (
            len(self.channels) == self._seen_floor_n
            and not self.latest_s - self._seen_floor_s > self.silent_after_s
        ):
            return out  # the earliest seen channel is not silent yet, so none is
        floor = math.inf
        for key, ch in self.channels.items():
            # a channel that never delivered is silent since the first block of the run
            seen = ch.last_seen_s if math.isfinite(ch.last_seen_s) else self.first_s
            if ch.state != "silent" and self.latest_s - seen > self.silent_after_s:
                since = f"{seen:.1f} s" if math.isfinite(ch.last_seen_s) else "the start"
                out += self._set(self.latest_s, key, ch, "silent", f"no data since {since}")
            elif ch.state != "silent":
                floor = min(floor, seen)
        self._seen_floor_s, self._seen_floor_n = floor, len(self.channels)
        return out

    def _set(
        self, t_s: float, key: str, ch: _Channel, state: str, detail: str
    ) -> list[QualityChange]:
        if state == ch.state:
            return []
        change = QualityChange(t_s, key, state, ch.state, detail)
        ch.state = state
        self._seen_floor_n = -1  # a channel back from silent without new data: a full tick
        return [change]

    def bad_channels(self) -> list[str]:
        return sorted(k for k, ch in self.channels.items() if ch.state in BAD_STATES)

    def state(self, key: str) -> str:
        ch = self.channels.get(key)
        return ch.state if ch else "silent"


# ------------------------------------------------------------------------------------------
# Load-cell shares: dead and drifting cells, and the sum reconstructed without one of them.
# ------------------------------------------------------------------------------------------
@dataclass
class ShareVerdict:
    """Per-read result of :class:`LoadShareMonitor`: cell -> (state, detail) for cells found
    dead or drifting (empty when all agree with their shares)."""

    bad: dict[str, tuple[str, str]]


class LoadShareMonitor:
    """Each load cell's share of the four-cell sum, learnt while all four are healthy.

    The bin's weight divides between its supports in fixed proportions (its geometry and the
    ore's centre of mass; a rocking couple averages out over a read), so per read the mean of
    cell ``i`` is ``s_i`` times the mean of the sum, with ``sum(s) = 1``. The shares are learnt as
    the ratio of running sums over at least ``learn_s`` of healthy reads. Afterwards:

    * a cell reading under ``dead_fraction`` of its share of the others' load is ``dead`` at
      once (the same read);
    * a cell whose window mean departs from ``s_i x sum`` by more than ``tolerance`` of the mean
      sum while every other cell departs by less than half of that is ``drift`` (a cell that
      drifts by ``d`` departs by ``(1 - s_i) d``, each other cell by ``s_j d``), or ``dead`` if
      it reads less than ``dead_fraction`` of its share;
    * :meth:`reconstruct` estimates the four-cell sum from the others, ``sum_{j healthy} F_j /
      sum_{j healthy} s_j``, with a relative uncertainty learnt from how well that held during
      learning (at least ``min_rel_sigma``).

    This assumes shares that do not move during a discharge (a centric outlet); an eccentric
    flow shifts them, which shows up as a larger learnt uncertainty, or as a false ``drift``
    beyond ``tolerance``.
    """

    def __init__(
        self,
        cells: tuple[str, ...] = LOAD_CELL_IDS,
        learn_s: float = 6.0,
        window_s: float = 2.0,
        tolerance: float = 0.03,
        hold_s: float = 0.0,
        dead_fraction: float = 0.1,
        min_rel_sigma: float = 0.005,
        min_force_n: float = 0.0,
    ) -> None:
        self.cells = tuple(cells)
        self.learn_s = learn_s
        self.window_s = window_s
        self._win = np.zeros(len(cells))
        self._win_s = 0.0
        self.last_dev = np.zeros(len(cells))
        self.tolerance = tolerance
        self.hold_s = hold_s
        self.dead_fraction = dead_fraction
        self.min_rel_sigma = min_rel_sigma
        self.min_force_n = min_force_n
        self._cell_sum = np.zeros(len(cells))
        self._total = 0.0
        self._learnt_s = 0.0
        self._since: dict[str, float] = {}
        self._rel_err: list[np.ndarray] = []  # per learning read: leave-one-out relative errors
        self.flagged: dict[str, tuple[str, str]] = {}
        self._ref_total: float | None = None  # recent four-cell total, N (dead-cell test)

    @property
    def learnt(self) -> bool:
        return self._learnt_s >= self.learn_s and self._total != 0.0

    @property
    def shares(self) -> np.ndarray:
        """Learnt share of each cell (sums to 1); NaN until learnt."""
        if not self.learnt:
            return np.full(len(self.cells), np.nan)
        return self._cell_sum / self._total

    def update(
        self,
        means_n: np.ndarray,
        duration_s: float,
        t_s: float,
        stds_n: np.ndarray | None = None,
    ) -> ShareVerdict:
        """One read: the mean force of each cell over it (N, shape (4,)), its duration (s), and
        the standard deviation of each cell within the read (N, for the dead-cell test).

        Reads are pooled into windows of ``window_s`` (a rocking couple or a vertical
        oscillation averages out over a few periods); each complete window is learnt from or
        judged.
        """
        means_n = np.asarray(means_n, dtype=np.float64)
        if self.learnt:
            self._dead_check(means_n, stds_n, duration_s)
        self._win += means_n * duration_s
        self._win_s += duration_s
        if self._win_s < self.window_s - 1e-9:
            return ShareVerdict(dict(self.flagged))
        means_n, duration_s = self._win / self._win_s, self._win_s
        self._win = np.zeros(len(self.cells))
        self._win_s = 0.0
        total = float(means_n.sum())
        if not self.learnt:
            self._cell_sum += means_n * duration_s
            self._total += total * duration_s
            self._learnt_s += duration_s
            if self._total != 0.0 and total != 0.0:
                s = self._cell_sum / self._total
                self._rel_err.append(
                    np.array([(total - means_n[i]) / (1 - s[i]) / total - 1.0
                              if s[i] < 1 else 0.0 for i in range(len(s))])
                )  # fmt: skip
            return ShareVerdict(dict(self.flagged))
        s = self.shares
        if abs(total) < 1e-9:
            return ShareVerdict(dict(self.flagged))
        dev = (means_n - s * total) / abs(total)
        self.last_dev = dev
        worst = int(np.argmax(np.abs(dev)))
        others = np.delete(np.abs(dev), worst)
        name = self.cells[worst]
        if abs(dev[worst]) > self.tolerance and np.all(others < 0.5 * abs(dev[worst])):
            since = self._since.setdefault(name, t_s)
            if t_s - since >= self.hold_s and name not in self.flagged:
                expected = s[worst] * total
                if abs(means_n[worst]) < self.dead_fraction * abs(expected):
                    self.flagged[name] = (
                        "dead",
                        f"reads {means_n[worst]:.4g} N, its learnt share "
                        f"{s[worst]:.3f} of the sum would be {expected:.4g} N",
                    )
                else:
                    self.flagged[name] = (
                        "drift",
                        f"{dev[worst] * 100:+.1f} % of the sum away from its learnt share "
                        f"{s[worst]:.3f} (tolerance {self.tolerance * 100:g} %)",
                    )
        else:
            self._since.pop(name, None)
        # Each flagged cell is taken back on its own once it agrees with its share again
        # (not only when every cell does: shares that move a little as the bin empties must
        # not keep a recovered cell out for the rest of the run).
        for cell in list(self.flagged):
            i = self.cells.index(cell)
            if abs(dev[i]) < 0.5 * self.tolerance:
                del self.flagged[cell]
                self._since.pop(cell, None)
        return ShareVerdict(dict(self.flagged))

    def _dead_check(self, means_n: np.ndarray, stds_n: np.ndarray | None, dt_s: float) -> None:
        """Per read, at once: a cell reading under ``dead_fraction`` of what its share of the
        other cells' load says it carries (while that is at least ``min_force_n`` x its share),
        varying by less than that within the read, **and** whose loss the sum shows (the four
        cells together read at least half that cell's share less than the recent total) is
        dead; a read later is too late, its zero would already be in the mass.

        The last condition tells a dead cell from a support lifting off in a violent quake:
        a cell that lifts off reads near zero and still too, but the bin's weight moves to the
        other supports, so the sum keeps its level (seen in a 5-hour soak: without this test a
        lift-off at 617 s was taken for a dead cell).
        """
        s = self.shares
        total = float(means_n.sum())
        ref = self._ref_total
        others = total - means_n
        expected = np.abs(s / np.maximum(1.0 - s, 1e-9) * others)
        lim = self.dead_fraction * expected
        dead = (expected > self.min_force_n * s) & (np.abs(means_n) < lim)
        if stds_n is not None:
            dead &= np.asarray(stds_n) < lim
        if ref is not None:
            dead &= total < ref - 0.5 * np.abs(s) * abs(ref)
        else:
            dead[:] = False
        if np.count_nonzero(dead) == 1:
            i = int(np.flatnonzero(dead)[0])
            name = self.cells[i]
            if self.flagged.get(name, ("",))[0] != "dead":
                self.flagged[name] = (
                    "dead",
                    f"reads {means_n[i]:.4g} N, its learnt share {s[i]:.3f} of the load says "
                    f"{expected[i]:.4g} N",
                )
        elif not self.flagged:
            # The recent total of four healthy cells (time constant REF_TAU_S): the level a
            # dead cell's loss is measured against.
            a = 1.0 - math.exp(-dt_s / REF_TAU_S)
            self._ref_total = total if ref is None else ref + a * (total - ref)

    def rel_sigma(self, healthy: list[str]) -> float:
        """Relative 1-sigma uncertainty of :meth:`reconstruct` with these healthy cells."""
        missing = [i for i, c in enumerate(self.cells) if c not in healthy]
        if not self._rel_err or len(missing) != 1:
            return math.nan
        err = np.array([e[missing[0]] for e in self._rel_err[len(self._rel_err) // 4 :]])
        return max(self.min_rel_sigma, float(np.sqrt(np.mean(err**2))) if err.size else 0.0)

    def reconstruct(self, samples: dict[str, np.ndarray], healthy: list[str]) -> np.ndarray:
        """Four-cell sum (N, per sample) from the healthy cells and their learnt shares."""
        s = self.shares
        w = sum(float(s[self.cells.index(c)]) for c in healthy)
        return np.sum([samples[c].astype(np.float64) for c in healthy], axis=0) / w
