"""What the view draws, part 2: the layout (Rerun blueprint) that travels with every sink."""

from __future__ import annotations

from collections.abc import Sequence

import rerun as rr
import rerun.blueprint as rrb

from agent.view.config import TIMELINE, ViewerConfig
from agent.view.style import _path
from drivers import wire


def make_blueprint(
    config: ViewerConfig,
    bin_id: str,
    focus: Sequence[str],
    accels: Sequence[wire.ChannelInfo],
    active_tab: int = 0,
) -> rrb.Blueprint:
    """Layout: an overview tab (3D bin, alerts, estimates, spectra) and an accelerogram tab
    (``active_tab`` 0 or 1 is shown first)."""
    c = config

    def window(seconds: float) -> rrb.VisibleTimeRange:
        return rrb.VisibleTimeRange(
            TIMELINE,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-seconds),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )

    def ts(name: str, contents: str | list[str], seconds: float | None = None) -> rrb.View:
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=contents,
            time_ranges=[window(seconds or c.plot_window_s)],
            plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop),
        )

    first = focus[0] if focus else ""
    fmax = c.spectrogram_fmax_hz
    spectro = rrb.Tabs(
        *[
            rrb.TensorView(
                name=f"Hilbert spectrum {label}: 0-{fmax:g} Hz up, last "
                f"{c.spectrogram_history_s:g} s",
                origin=f"/hht/spectrogram/{key}",
                scalar_mapping=rrb.TensorScalarMapping(colormap="turbo"),
                view_fit="Fill",
                slice_selection=rrb.TensorSliceSelection(
                    width=rr.TensorDimensionSelection(dimension=1),
                    height=rr.TensorDimensionSelection(dimension=0),
                ),
            )
            for key, label in [("max", "(max over channels)")] + [(_path(f), f) for f in focus]
        ]
    )
    overview = rrb.Horizontal(
        rrb.Vertical(
            rrb.Spatial3DView(
                name=f"Bin {bin_id}: sensors by quake-band RMS",
                origin="/bin",
                line_grid=rrb.LineGrid3D(visible=False),
            ),
            rrb.TextLogView(name="Alerts", origin="/alerts"),
            rrb.TextLogView(
                name="Data quality and Eq 5-1 fits",
                origin="/",
                contents=["/quality", "/hht/fit_log"],
            ),
            row_shares=[1.4, 1.0, 0.8],
        ),
        rrb.Vertical(
            ts("Remaining ore mass (kg), +-1 sigma", "/mass/**"),
            ts("Flow (kg/s), +-1 sigma", "/flow/**"),
            ts("Support residual (normalised)", "/support/**"),
            ts("Reconstructed excitation: load factor F/(M g)", "/excitation/load_factor"),
        ),
        rrb.Vertical(
            ts(
                "Thesis mode: measured vs predicted acceleration (m/s^2)",
                "/thesis/**",
                min(10.0, c.plot_window_s),
            ),
            ts("Natural frequency vs HHT dominant frequency (Hz)", "/freq/**"),
            spectro,
            rrb.BarChartView(
                name=f"Marginal spectrum {first} (running mean) and Eq 5-1 fit",
                origin="/hht",
                contents="/hht/marginal/**",
                plot_legend=rrb.PlotLegend(rrb.Corner2D.RightTop),
            ),
        ),
        column_shares=[1.0, 1.2, 1.2],
        name="Overview",
    )
    accel_views = [
        ts(
            f"{a.channel_id} {a.location} {a.direction} (m/s^2)",
            f"/accel/{_path(a.channel_id)}",
            c.accel_window_s,
        )
        for a in accels
    ]
    ncols = 4 if len(accel_views) > 6 else 2
    accel_tab = rrb.Vertical(
        rrb.Grid(*accel_views, grid_columns=ncols) if accel_views else rrb.Vertical(),
        rrb.Horizontal(
            ts("Quake-band RMS per channel (m/s^2)", "/levels/**"),
            ts("Excitation force (N)", "/excitation/force"),
            ts("Monitor: stiffness (N/m)", "/monitor/stiffness"),
        ),
        row_shares=[3.0, 1.0],
        name="Accelerograms",
    )
    return rrb.Blueprint(
        rrb.Tabs(overview, accel_tab, active_tab=active_tab),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
        auto_views=False,
    )
