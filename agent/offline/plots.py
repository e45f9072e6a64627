"""Figures of ``siloquake analyze`` for a report: matplotlib with the Agg backend (no display).

matplotlib is imported inside :func:`write_plots` only, so that every other command starts
without it (about 0.3 s of imports). Figures are 7.2 x 4.8 in at 100 dpi (720 x 480 px; the
overview 9.6 x 4.8 in for its legend), DejaVu Sans (matplotlib's own font, so the output is
the same on every machine), SI units in every axis label.

* ``sqrs_<mm>mm_<sensor>.png``: the run-averaged marginal spectrum (points) with its Eq 5-1 fit
  (line) and the fit's R^2, adjusted R^2 and RMSE on the plot; a poor fit
  (:data:`agent.offline.sqrs_pipeline.POOR_FIT_RSQUARE`) is marked in red in the title and box.
* ``sdof_<mm>mm_<sensor>.png``: SDOF response spectra S_a per damping ratio, each run thin and
  dashed, the mean thick; logarithmic frequency axis with minor ticks and grid.
* ``sqrs_<mm>mm_all.png``: every accelerometer's averaged spectrum of one opening, each with
  its own colour of ``tab20`` and, beyond 10 sensors, a second line style, so 16 (and up to 40)
  sensors stay distinguishable; the legend lists all of them.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from agent.offline.sqrs_pipeline import POOR_FIT_RSQUARE, SQRSResult

SIZE_IN = (7.2, 4.8)
WIDE_IN = (9.6, 4.8)
DPI = 100
_ACC = "m/s\u00b2"  # Unicode, not mathtext: parsing mathtext cost ~20 % of a figure


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s)


def _mm(v: float) -> str:
    return f"{v:g}"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _figure(plt, size_in: tuple[float, float], right: float = 0.97):
    """Figure with fixed margins (matplotlib's constrained layout doubles the drawing time)."""
    fig, ax = plt.subplots(figsize=size_in)
    # 0.9 in on the left: five-digit tick labels ("0.0200") and the axis label both fit
    fig.subplots_adjust(left=0.125 * SIZE_IN[0] / size_in[0], right=right, bottom=0.11, top=0.92)
    return fig, ax


def _styles(n: int) -> list[tuple[tuple[float, ...], str]]:
    """n (colour, line style) pairs, all different: tab20's 20 colours in the order dark 1,
    dark 2, ..., then the light ones, solid, then again dashed and dotted."""
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    colours = [cmap(i) for i in range(0, 20, 2)] + [cmap(i) for i in range(1, 20, 2)]
    dashes = ["-", "--", ":", "-."]
    return [(colours[i % 20], dashes[(i // 20) % 4]) for i in range(n)]


def _freq_xlim(f: np.ndarray) -> tuple[float, float]:
    return 0.0, float(f[-1] + 0.5 * (f[-1] - f[-2]))


def write_plots(
    plot_dir: Path,
    results: list[SQRSResult],
    processes: int = 1,
    *,
    per_sensor: bool = True,
    overviews: bool = True,
) -> list[Path]:
    """Write the figures listed in the module notes into ``plot_dir``; returns their paths.

    ``processes`` > 1 draws the per-sensor figures in that many forked processes (matplotlib
    holds the GIL, about 0.1-0.15 s a figure on a quiet core), the overviews in this one.
    ``per_sensor`` / ``overviews`` select the two kinds of figure.
    """
    if processes > 1 and per_sensor and len(results) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # fork: no re-import of numpy/numba in the children; the analysis threads have ended
        ctx = multiprocessing.get_context("fork")
        shares = [results[i::processes] for i in range(processes)]
        from concurrent.futures.process import BrokenProcessPool

        try:
            with ProcessPoolExecutor(processes, mp_context=ctx) as pool:
                futures = [
                    pool.submit(write_plots, plot_dir, share, 1, overviews=False)
                    for share in shares
                    if share
                ]
                written = write_plots(plot_dir, results, 1, per_sensor=False) if overviews else []
                for fut in futures:
                    written += fut.result()
            return written
        except BrokenProcessPool:  # a worker died (killed, out of memory): draw them here
            return write_plots(plot_dir, results, 1, overviews=overviews)
    plt = _pyplot()
    from matplotlib.ticker import AutoMinorLocator, LogLocator, NullFormatter

    plot_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, path: Path) -> None:
        tmp = path.with_name(f".{path.name}.tmp")
        fig.savefig(tmp, dpi=DPI, format="png")
        plt.close(fig)
        tmp.replace(path)
        written.append(path)

    if per_sensor:
        for r in results:
            tag = f"{_mm(r.opening_mm)}mm_{_safe(r.accelerometer)}"
            fig, ax = _figure(plt, SIZE_IN)
            ax.plot(
                r.freq_hz,
                r.marginal_m_s2,
                "o",
                ms=3.5,
                color="tab:blue",
                label=f"marginal spectrum, mean of {len(r.runs)} run(s)",
            )
            poor = r.fit_quality == "poor"
            if r.fit is not None:
                ff = np.linspace(r.freq_hz[0], r.freq_hz[-1], 400)
                eq = "Eq 5-1: k\u2081 exp(k\u2082 f) + k\u2083 exp(k\u2084 f)"
                ax.plot(ff, r.fit(ff), "-", lw=2, color="tab:red" if poor else "tab:orange",
                        label=eq)  # fmt: skip
                box = (
                    f"R\u00b2 = {r.fit.rsquare:.3f}\nadj. R\u00b2 = {r.fit.adjrsquare:.3f}\n"
                    f"RMSE = {r.fit.rmse:.3g} {_ACC}\nDFE = {r.fit.dfe}"
                )
                if poor:
                    box = f"POOR FIT (R\u00b2 < {POOR_FIT_RSQUARE:g})\n" + box
            else:
                box = f"fit failed: {r.fit_error}"
            ax.text(
                0.98,
                0.97,
                box,
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=9,
                color="tab:red" if poor or r.fit is None else "black",
                bbox=dict(boxstyle="round", fc="white", ec="0.7"),
            )
            title = (
                f"Silo quake response spectrum, {_mm(r.opening_mm)} mm opening, {r.accelerometer}"
            )
            ax.set_title(title + (" (poor fit)" if poor else ""), color="tab:red" if poor else "k")
            ax.set_xlabel("frequency (Hz)")
            ax.set_ylabel(f"amplitude ({_ACC})")
            ax.set_xlim(*_freq_xlim(r.freq_hz))
            top = np.nanmax(r.marginal_m_s2)
            if r.fit is not None:
                top = max(top, float(np.nanmax(r.fit(r.freq_hz))))
            if np.isfinite(top) and top > 0:  # headroom: legend and box above the data
                ax.set_ylim(0.0, 1.35 * top)
            else:
                ax.set_ylim(bottom=0.0)
            ax.xaxis.set_minor_locator(AutoMinorLocator())
            ax.yaxis.set_minor_locator(AutoMinorLocator())
            ax.grid(True, which="major", alpha=0.4)
            ax.legend(loc="upper left", fontsize=9)
            save(fig, plot_dir / f"sqrs_{tag}.png")

            fig, ax = _figure(plt, SIZE_IN)
            for k, z in enumerate(sorted(r.sa_mean_m_s2)):
                colour = f"C{k}"
                for sa in r.sa_runs_m_s2[z]:
                    ax.plot(r.sdof_freq_hz, sa, "--", lw=0.8, color=colour, alpha=0.6)
                ax.plot(r.sdof_freq_hz, r.sa_mean_m_s2[z], "-", lw=2.2, color=colour,
                        label=f"\u03b6 = {z:g}: mean of {len(r.runs)} run(s)")  # fmt: skip
            ax.plot([], [], "--", lw=0.8, color="0.4", label="single runs")
            ax.set_xscale("log")
            ax.xaxis.set_minor_locator(LogLocator(subs=np.arange(2, 10)))
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.yaxis.set_minor_locator(AutoMinorLocator())
            ax.grid(True, which="major", alpha=0.5)
            ax.grid(True, which="minor", alpha=0.2)
            ax.set_xlabel("natural frequency of the oscillator (Hz)")
            ax.set_ylabel(f"peak absolute acceleration S\u2090 ({_ACC})")
            ax.set_title(
                f"SDOF response spectrum, {_mm(r.opening_mm)} mm opening, {r.accelerometer}"
            )
            ax.set_ylim(bottom=0.0)
            ax.legend(fontsize=9)
            save(fig, plot_dir / f"sdof_{tag}.png")

    if overviews:
        for opening in sorted({r.opening_mm for r in results}):
            rs = [r for r in results if r.opening_mm == opening]
            fig, ax = _figure(plt, WIDE_IN, right=0.80)
            for r, (colour, dash) in zip(rs, _styles(len(rs)), strict=True):
                ax.plot(
                    r.freq_hz, r.marginal_m_s2, dash, lw=1.4, color=colour, label=r.accelerometer
                )
            ax.set_xlabel("frequency (Hz)")
            ax.set_ylabel(f"amplitude ({_ACC})")
            ax.set_title(
                f"Averaged marginal spectra, {_mm(opening)} mm opening ({len(rs)} sensors)"
            )
            ax.set_xlim(*_freq_xlim(rs[0].freq_hz))
            ax.set_ylim(bottom=0.0)
            ax.xaxis.set_minor_locator(AutoMinorLocator())
            ax.yaxis.set_minor_locator(AutoMinorLocator())
            ax.grid(True, alpha=0.4)
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
                      ncol=1 if len(rs) <= 20 else 2, title="accelerometer")  # fmt: skip
            save(fig, plot_dir / f"sqrs_{_mm(opening)}mm_all.png")
    return written
