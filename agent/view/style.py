"""What the view draws, part 1: colours, labels, the series table and the 3D outline of the bin.

Pure functions of the channel metadata and the pipeline's events; the Rerun calls that use them
are in :mod:`agent.view.draw`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr

from agent.monitor.alerts import AlertEvent, Severity
from agent.monitor.states import BAD_STATES
from drivers import wire

if TYPE_CHECKING:  # the view process draws plain copies (agent.view.plain)
    from agent.monitor.quality import QualityChange


def _path(*parts: str) -> str:
    return "/".join(rr.escape_entity_path_part(p) for p in parts)


_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [59, 82, 139],
        [33, 145, 140],
        [94, 201, 98],
        [253, 231, 37],
    ],
    dtype=np.float64,
)


def level_colors(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Viridis-like RGB (n, 3) uint8 of ``values`` on [lo, hi] (clipped); NaN -> grey."""
    v = np.asarray(values, dtype=np.float64)
    u = np.clip((v - lo) / (hi - lo), 0.0, 1.0)
    pos = np.nan_to_num(u, nan=0.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(pos.astype(np.int64), len(_VIRIDIS) - 2)
    w = (pos - i)[:, None]
    rgb = _VIRIDIS[i] * (1 - w) + _VIRIDIS[i + 1] * w
    rgb[~np.isfinite(v)] = 128.0
    return np.round(rgb).astype(np.uint8)


def _circle(r: float, z: float, n: int = 48, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(a.size, z)], axis=1)


def bin_outline(
    channels: Sequence[wire.ChannelInfo], geometry: Any | None = None
) -> dict[str, list[np.ndarray]]:
    """Line strips (lists of (k, 3) arrays, m, bin coordinates) of the hopper and the frame.

    With ``geometry`` (any object with the fields of ``drivers.scenarios.BinGeometry``:
    outlet/cylinder diameters, hopper/cylinder heights, support plane, leg and column spacing,
    floor) the outline is the true one: cone, cylinder, load-cell square, columns. Without it,
    the outline is inferred from the sensor positions: a ring through the hopper sensors at each
    of their heights (radius = their horizontal distance from the axis) joined by wall lines, and
    the frame as vertical columns through its outermost sensors plus a loop through its sensors
    at each height.
    """
    if geometry is not None:
        g = geometry
        r_out, r_cyl = g.outlet_diameter_m / 2.0, g.cylinder_diameter_m / 2.0
        z_hop = g.hopper_height_m
        z_top = z_hop + g.cylinder_height_m
        hopper = [_circle(r_out, 0.0), _circle(r_cyl, z_hop), _circle(r_cyl, z_top)]
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            c, s = math.cos(a), math.sin(a)
            hopper.append(
                np.array([[r_out * c, r_out * s, 0.0], [r_cyl * c, r_cyl * s, z_hop],
                          [r_cyl * c, r_cyl * s, z_top]])
            )  # fmt: skip
        a, b = g.leg_half_spacing_m, g.column_half_spacing_m
        zs, zf = g.support_z_m, g.floor_z_m
        sq = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=float)
        frame = [
            np.column_stack([a * sq, np.full(5, zs)]),
            np.column_stack([b * sq, np.full(5, zs)]),
        ]
        for sx, sy in sq[:4]:
            frame.append(np.array([[b * sx, b * sy, zf], [b * sx, b * sy, zs]]))
            frame.append(np.array([[b * sx, b * sy, zs], [a * sx, a * sy, zs]]))
        return {"hopper": hopper, "frame": frame}

    def groups(loc: str) -> dict[float, np.ndarray]:
        pts = np.array([c.position_m for c in channels if c.location == loc], dtype=float)
        out: dict[float, np.ndarray] = {}
        if pts.size:
            for z in np.unique(np.round(pts[:, 2], 3)):
                out[float(z)] = pts[np.abs(pts[:, 2] - z) < 5e-4]
        return out

    hopper: list[np.ndarray] = []
    levels = groups("hopper")
    radii = [(z, float(np.max(np.hypot(p[:, 0], p[:, 1])))) for z, p in sorted(levels.items())]
    for z, r in radii:
        hopper.append(_circle(r, z))
    if len(radii) >= 2:
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            c, s = math.cos(a), math.sin(a)
            hopper.append(np.array([[r * c, r * s, z] for z, r in radii]))
    frame: list[np.ndarray] = []
    flev = groups("frame")
    if flev:
        allp = np.concatenate(list(flev.values()))
        z_lo = min(0.0, float(allp[:, 2].min()))
        z_hi = float(allp[:, 2].max())
        rad = np.hypot(allp[:, 0], allp[:, 1])
        outer = allp[rad >= rad.max() - 1e-6]
        for x, y, _ in outer:
            frame.append(np.array([[x, y, z_lo], [x, y, z_hi]]))
        for p in flev.values():
            if len(p) >= 3:
                order = np.argsort(np.arctan2(p[:, 1], p[:, 0]))
                loop = p[order]
                frame.append(np.vstack([loop, loop[:1]]))
        top = outer[np.argsort(np.arctan2(outer[:, 1], outer[:, 0]))]
        if len(top) >= 3:
            frame.append(
                np.column_stack([np.vstack([top, top[:1]])[:, :2], np.full(len(top) + 1, z_hi)])
            )
    return {"hopper": hopper, "frame": frame}


# series name -> (entity path, display name, envelope bin class); series not listed here are
# not drawn (reaction and support_residual in N are summarised by support_residual_norm).
_SERIES: dict[str, tuple[str, str, str]] = {
    "ore_mass": ("mass/ore_mass", "ore mass (kg)", "slow"),
    "flow": ("flow/flow", "flow (kg/s)", "slow"),
    "support_residual_norm": ("support/residual_norm", "support residual / reaction RMS", "medium"),
    "thesis_error_norm": ("support/thesis_error_norm", "thesis-mode error (normalised)", "medium"),
    "excitation": ("excitation/force", "excitation force (N)", "fast"),
    "load_factor": ("excitation/load_factor", "load factor F/(M g), RMS", "medium"),
    "acc_eom": ("thesis/acc_eom", "measured acceleration (m/s^2)", "fast"),
    "thesis_acc": ("thesis/thesis_acc", "thesis-mode prediction (m/s^2)", "fast"),
    "natural_freq": ("freq/natural_freq", "natural frequency, identified (Hz)", "slow"),
    "natural_freq_nominal": (
        "freq/natural_freq_nominal",
        "natural frequency, nominal (Hz)",
        "slow",
    ),
    "stiffness": ("monitor/stiffness", "identified stiffness (N/m)", "slow"),
}
_SIGMA = {"ore_mass": "ore_mass_sigma", "flow": "flow_sigma"}
_SIGMA_NAMES = set(_SIGMA.values())

_COLORS = {
    "mass/ore_mass": (230, 140, 20),
    "mass/ore_mass_hi": (230, 140, 20, 110),
    "mass/ore_mass_lo": (230, 140, 20, 110),
    "flow/flow": (40, 160, 220),
    "flow/flow_hi": (40, 160, 220, 110),
    "flow/flow_lo": (40, 160, 220, 110),
    "support/residual_norm": (220, 60, 60),
    "support/thesis_error_norm": (150, 150, 150),
    "excitation/force": (160, 100, 220),
    "excitation/load_factor": (250, 200, 40),
    "thesis/acc_eom": (60, 200, 90),
    "thesis/thesis_acc": (240, 80, 160),
    "freq/natural_freq": (240, 80, 40),
    "freq/natural_freq_nominal": (120, 120, 255),
}
_LOCATION_COLORS = {"hopper": (230, 140, 20), "frame": (40, 160, 220)}
_ALERT_LEVEL = {
    Severity.ALARM: rr.TextLogLevel.ERROR,
    Severity.WARNING: rr.TextLogLevel.WARN,
    Severity.ADVISORY: rr.TextLogLevel.INFO,
}


def alert_level(event: AlertEvent) -> str:
    """TextLog level of an alert event: a raised ALARM is CRITICAL, other ALARM events ERROR,
    WARNING events WARN, ADVISORY INFO; cleared and acknowledged events are INFO."""
    if event.kind in ("cleared", "acknowledged"):
        return rr.TextLogLevel.INFO
    if event.severity >= Severity.ALARM and event.kind == "raised":
        return rr.TextLogLevel.CRITICAL
    return _ALERT_LEVEL.get(Severity(event.severity), rr.TextLogLevel.WARN)


def alert_text(event: AlertEvent) -> str:
    top = sorted(event.values.items(), key=lambda kv: -abs(kv[1]))[:6]
    vals = ", ".join(f"{k}={v:.3g}" for k, v in top)
    more = f" (+{len(event.values) - len(top)} more)" if len(event.values) > len(top) else ""
    return (
        f"{event.kind} {event.rule} #{event.alert_id} [{Severity(event.severity).name}] "
        f"onset {event.onset_s:.2f} s: {event.message}. {vals}{more}"
    )


def quality_level(change: QualityChange) -> str:
    if change.state in BAD_STATES:
        return rr.TextLogLevel.ERROR
    if change.state == "ok":
        return rr.TextLogLevel.INFO
    return rr.TextLogLevel.WARN
