"""Settings of the Rerun view and its error type (no rerun import: the agent process uses these
to configure a view that runs in another process, :mod:`agent.view.process`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.errors import SiloquakeError

TIMELINE = "time"
APPLICATION_ID = "siloquake"


class ViewerError(SiloquakeError, ValueError):
    """Bad viewer configuration or a viewer/server that could not be started."""


def check_sink(rrd: object, spawn: bool, connect: str | None, web: bool) -> None:
    """Exactly one sink, and a gRPC url for ``connect`` (ViewerError otherwise)."""
    if sum([rrd is not None, bool(spawn), connect is not None, bool(web)]) != 1:
        raise ViewerError("give exactly one sink: rrd=PATH, spawn=True, connect=URL or web=True")
    if connect is not None and not str(connect).startswith(
        ("rerun://", "rerun+http://", "rerun+https://")
    ):
        raise ViewerError(
            f"connect url must start with rerun://, rerun+http:// or rerun+https://, "
            f"got {connect!r}"
        )


@dataclass(frozen=True)
class ViewerConfig:
    """Display settings. Times in s (run clock), frequencies in Hz, levels in m/s^2.

    queue_steps : steps held for the worker before the oldest is dropped, counted in blocks
        (a step of a read counts its blocks, ``Step.blocks``; a 16-accelerometer bin delivers
        ~210 blocks/s, so the default covers ~10 s of stall).
    events_max : alerts + quality changes kept from dropped steps.
    accel_bin_s : accelerogram envelope bin (2 points per bin).
    fast_bin_s, medium_bin_s, slow_bin_s : envelope bins of the monitor series: accelerations
        and forces; running-RMS ratios; mass, flow, frequency, stiffness, state.
    batch_interval_s : minimum wall time between worker cycles (each takes the whole queue).
    send_interval_s : wall time between sends of the buffered series (each send is one Rerun
        chunk per entity with ~1 kB of schema: longer = smaller files, later display); default
        5 s for an .rrd file, 1 s for a live viewer.
    level_every_s : cadence of the 3D sensor colours/labels.
    level_range_m_s2 : colour scale of the sensors' quake-band RMS (top = 2 x the default
        alarm level of 0.6 m/s^2).
    spectrogram_* : history, top frequency, row height, refresh cadence and dB range (re 1 m/s^2)
        of the Hilbert-spectrum images.
    focus_channels : channels with their own spectrogram and marginal spectrum + fit (default:
        the first hopper accelerometer).
    fit_band_hz : [lo, hi) of the marginal bins fitted with Eq 5-1 (0-8.1 Hz: 81 bins of 0.1 Hz,
        the 81 points implied by DFE = 77 in thesis Table 5-2).
    fit_every_s, fit_n_starts : refit cadence and the number of grid starts refined by
        ``fit_sqrs`` (3: ~0.2 s of CPU per fit here, 6 = the full search, ~0.5 s).
    marginal_tau_s : time constant of the running (exponentially weighted) marginal average.
    plot_window_s, accel_window_s : visible time range of the plots behind the time cursor.
    memory_limit : native viewer memory limit (``spawn``); server_memory_limit : gRPC server
        buffer for late viewers (``spawn``, ``web``); oldest data are dropped beyond them.
    """

    queue_steps: int = 2000
    events_max: int = 10000
    accel_bin_s: float = 0.02
    fast_bin_s: float = 0.02
    medium_bin_s: float = 0.05
    slow_bin_s: float = 0.1
    batch_interval_s: float = 0.05
    send_interval_s: float | None = None
    level_every_s: float = 0.5
    level_range_m_s2: tuple[float, float] = (0.0, 1.2)
    spectrogram_history_s: float = 30.0
    spectrogram_fmax_hz: float = 30.0
    spectrogram_row_hz: float = 0.2
    spectrogram_every_s: float = 2.0
    spectrogram_db_range: tuple[float, float] = (-50.0, 30.0)
    focus_channels: tuple[str, ...] | None = None
    fit_band_hz: tuple[float, float] = (0.0, 8.1)
    fit_every_s: float = 10.0
    fit_n_starts: int = 3
    marginal_tau_s: float = 60.0
    plot_window_s: float = 60.0
    accel_window_s: float = 20.0
    memory_limit: str = "2GiB"
    server_memory_limit: str = "512MiB"

    def __post_init__(self) -> None:
        for name in (
            "accel_bin_s", "fast_bin_s", "medium_bin_s", "slow_bin_s", "level_every_s",
            "spectrogram_history_s", "fit_n_starts",
            "spectrogram_fmax_hz", "spectrogram_row_hz", "spectrogram_every_s", "fit_every_s",
            "marginal_tau_s", "plot_window_s", "accel_window_s",
        ):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ViewerError(f"ViewerConfig.{name} must be a positive number, got {v!r}")
        if self.batch_interval_s < 0:
            raise ViewerError(
                f"ViewerConfig.batch_interval_s must be >= 0: {self.batch_interval_s}"
            )
        for name in ("queue_steps", "events_max"):
            if int(getattr(self, name)) < 1:
                raise ViewerError(f"ViewerConfig.{name} must be >= 1, got {getattr(self, name)}")
        si = self.send_interval_s
        if si is not None and not (isinstance(si, int | float) and math.isfinite(si) and si > 0):
            raise ViewerError(f"ViewerConfig.send_interval_s must be positive or None, got {si!r}")
        lo, hi = self.level_range_m_s2
        if not hi > lo:
            raise ViewerError(f"ViewerConfig.level_range_m_s2 must be (lo, hi), lo < hi: {lo, hi}")
        lo, hi = self.spectrogram_db_range
        if not hi > lo:
            raise ViewerError(f"ViewerConfig.spectrogram_db_range must have lo < hi: {lo, hi}")
        lo, hi = self.fit_band_hz
        if not (0 <= lo < hi):
            raise ViewerError(f"ViewerConfig.fit_band_hz must be (lo, hi), 0 <= lo < hi: {lo, hi}")


# ------------------------------------------------------------------------------------ helpers
