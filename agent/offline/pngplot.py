"""Minimal line plots written as PNG with numpy and the standard library only (no matplotlib).

A :class:`Canvas` is an RGB uint8 array with anti-aliasing-free line drawing (each segment is
sampled at sub-pixel steps and stamped with a square pen) and a 3x5-pixel bitmap font (upper
case, digits and a little punctuation), scaled by an integer factor. :func:`line_plot` draws
axes with "nice" ticks (linear or logarithmic), tick labels, axis labels, a title and a legend.
:func:`write_png` encodes the array (8-bit RGB, filter type 0, zlib) with a correct CRC per
chunk, so any viewer reads the files.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Canvas", "Series", "line_plot", "nice_ticks", "write_png"]

# 3x5 glyphs: five rows of three pixels ("#" on).
_GLYPHS = {
    "0": ("###", "#.#", "#.#", "#.#", "###"),
    "1": (".#.", "##.", ".#.", ".#.", "###"),
    "2": ("###", "..#", "###", "#..", "###"),
    "3": ("###", "..#", ".##", "..#", "###"),
    "4": ("#.#", "#.#", "###", "..#", "..#"),
    "5": ("###", "#..", "###", "..#", "###"),
    "6": ("###", "#..", "###", "#.#", "###"),
    "7": ("###", "..#", ".#.", ".#.", ".#."),
    "8": ("###", "#.#", "###", "#.#", "###"),
    "9": ("###", "#.#", "###", "..#", "###"),
    "A": (".#.", "#.#", "###", "#.#", "#.#"),
    "B": ("##.", "#.#", "##.", "#.#", "##."),
    "C": (".##", "#..", "#..", "#..", ".##"),
    "D": ("##.", "#.#", "#.#", "#.#", "##."),
    "E": ("###", "#..", "##.", "#..", "###"),
    "F": ("###", "#..", "##.", "#..", "#.."),
    "G": (".##", "#..", "#.#", "#.#", ".##"),
    "H": ("#.#", "#.#", "###", "#.#", "#.#"),
    "I": ("###", ".#.", ".#.", ".#.", "###"),
    "J": ("..#", "..#", "..#", "#.#", ".#."),
    "K": ("#.#", "#.#", "##.", "#.#", "#.#"),
    "L": ("#..", "#..", "#..", "#..", "###"),
    "M": ("#.#", "###", "###", "#.#", "#.#"),
    "N": ("##.", "#.#", "#.#", "#.#", "#.#"),
    "O": (".#.", "#.#", "#.#", "#.#", ".#."),
    "P": ("##.", "#.#", "##.", "#..", "#.."),
    "Q": (".#.", "#.#", "#.#", "##.", ".##"),
    "R": ("##.", "#.#", "##.", "#.#", "#.#"),
    "S": (".##", "#..", ".#.", "..#", "##."),
    "T": ("###", ".#.", ".#.", ".#.", ".#."),
    "U": ("#.#", "#.#", "#.#", "#.#", "###"),
    "V": ("#.#", "#.#", "#.#", "#.#", ".#."),
    "W": ("#.#", "#.#", "###", "###", "#.#"),
    "X": ("#.#", "#.#", ".#.", "#.#", "#.#"),
    "Y": ("#.#", "#.#", ".#.", ".#.", ".#."),
    "Z": ("###", "..#", ".#.", "#..", "###"),
    " ": ("...", "...", "...", "...", "..."),
    ".": ("...", "...", "...", "...", ".#."),
    ",": ("...", "...", "...", ".#.", "#.."),
    "-": ("...", "...", "###", "...", "..."),
    "+": ("...", ".#.", "###", ".#.", "..."),
    "(": (".#.", "#..", "#..", "#..", ".#."),
    ")": (".#.", "..#", "..#", "..#", ".#."),
    "/": ("..#", "..#", ".#.", "#..", "#.."),
    ":": ("...", ".#.", "...", ".#.", "..."),
    "=": ("...", "###", "...", "###", "..."),
    "_": ("...", "...", "...", "...", "###"),
    "^": (".#.", "#.#", "...", "...", "..."),
    "%": ("#.#", "..#", ".#.", "#..", "#.#"),
    "?": ("###", "..#", ".#.", "...", ".#."),
}
_GLYPH_BITS = {
    c: np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)
    for c, rows in _GLYPHS.items()
}

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
GREY = (200, 200, 200)
PALETTE = (
    (31, 119, 180),
    (214, 39, 40),
    (44, 160, 44),
    (255, 127, 14),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 array as an 8-bit RGB PNG (no interlace, filter 0, zlib 6)."""
    a = np.ascontiguousarray(rgb, dtype=np.uint8)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"rgb must have shape (H, W, 3), got {a.shape}")
    h, w, _ = a.shape
    raw = np.empty((h, 1 + 3 * w), dtype=np.uint8)
    raw[:, 0] = 0  # filter type None on every scanline
    raw[:, 1:] = a.reshape(h, 3 * w)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    data = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
        + chunk(b"IEND", b"")
    )
    with open(path, "wb") as f:
        f.write(data)


class Canvas:
    """RGB drawing surface, origin at the top left, x to the right, y down (pixels)."""

    def __init__(self, width: int, height: int, background=WHITE) -> None:
        self.w = int(width)
        self.h = int(height)
        self.rgb = np.empty((self.h, self.w, 3), dtype=np.uint8)
        self.rgb[:] = background

    def _stamp(self, xs: np.ndarray, ys: np.ndarray, color, width: int) -> None:
        r0 = -(width // 2)
        for dy in range(r0, r0 + width):
            for dx in range(r0, r0 + width):
                x = np.rint(xs).astype(np.int64) + dx
                y = np.rint(ys).astype(np.int64) + dy
                ok = (x >= 0) & (x < self.w) & (y >= 0) & (y < self.h)
                self.rgb[y[ok], x[ok]] = color

    def polyline(self, xs, ys, color=BLACK, width: int = 1, dash: int = 0) -> None:
        """Segments through the points (NaN points break the line); ``dash`` > 0: dashed with
        that period in pixels."""
        x = np.asarray(xs, dtype=float)
        y = np.asarray(ys, dtype=float)
        px, py = [], []
        for i in range(x.size - 1):
            x0, y0, x1, y1 = x[i], y[i], x[i + 1], y[i + 1]
            if not (np.isfinite(x0) and np.isfinite(y0) and np.isfinite(x1) and np.isfinite(y1)):
                continue
            n = int(max(abs(x1 - x0), abs(y1 - y0)) * 2) + 2
            if n > 20000:  # far off-canvas segment: clip the sampling
                n = 20000
            t = np.linspace(0.0, 1.0, n)
            px.append(x0 + t * (x1 - x0))
            py.append(y0 + t * (y1 - y0))
        if not px:
            return
        ax = np.concatenate(px)
        ay = np.concatenate(py)
        if dash > 0:
            s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(ax), np.diff(ay)))])
            keep = (s % dash) < 0.6 * dash
            ax, ay = ax[keep], ay[keep]
        self._stamp(ax, ay, color, width)

    def line(self, x0, y0, x1, y1, color=BLACK, width: int = 1) -> None:
        self.polyline([x0, x1], [y0, y1], color, width)

    def markers(self, xs, ys, color=BLACK, size: int = 3) -> None:
        x = np.asarray(xs, dtype=float)
        y = np.asarray(ys, dtype=float)
        ok = np.isfinite(x) & np.isfinite(y)
        self._stamp(x[ok], y[ok], color, size)

    def text(self, x: float, y: float, s: str, color=BLACK, scale: int = 2, anchor="lt") -> None:
        """Draw ``s`` (upper-cased; unknown characters as "?"). ``anchor``: two letters,
        horizontal l/c/r and vertical t/m/b, of the point (x, y) in the text box."""
        s = s.upper()
        cw = 4 * scale
        tw = max(0, len(s) * cw - scale)
        th = 5 * scale
        ox = {"l": 0, "c": -tw / 2, "r": -tw}[anchor[0]]
        oy = {"t": 0, "m": -th / 2, "b": -th}[anchor[1]]
        x0 = int(round(x + ox))
        y0 = int(round(y + oy))
        for k, ch in enumerate(s):
            bits = _GLYPH_BITS.get(ch, _GLYPH_BITS["?"])
            big = np.kron(bits, np.ones((scale, scale), dtype=bool))
            gx = x0 + k * cw
            ys, xs = np.nonzero(big)
            xs = xs + gx
            ys = ys + y0
            ok = (xs >= 0) & (xs < self.w) & (ys >= 0) & (ys < self.h)
            self.rgb[ys[ok], xs[ok]] = color

    def vtext(self, x: float, y: float, s: str, color=BLACK, scale: int = 2) -> None:
        """``s`` rotated 90 degrees counter-clockwise, centred on (x, y)."""
        tmp = Canvas(max(1, len(s) * 4 * scale), 5 * scale, background=(1, 2, 3))
        tmp.text(0, 0, s, color, scale)
        rot = np.rot90(tmp.rgb)
        mask = ~np.all(rot == (1, 2, 3), axis=2)
        h, w = mask.shape
        x0 = int(round(x - w / 2))
        y0 = int(round(y - h / 2))
        ys, xs = np.nonzero(mask)
        xx, yy = xs + x0, ys + y0
        ok = (xx >= 0) & (xx < self.w) & (yy >= 0) & (yy < self.h)
        self.rgb[yy[ok], xx[ok]] = rot[ys[ok], xs[ok]]

    def save(self, path: str | os.PathLike) -> None:
        write_png(path, self.rgb)


def nice_ticks(lo: float, hi: float, n: int = 6) -> np.ndarray:
    """About ``n`` round tick values covering [lo, hi] (steps 1, 2, 2.5 or 5 x 10^k)."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return np.array([0.0, 1.0])
    if hi <= lo:
        hi = lo + (abs(lo) if lo else 1.0)
    raw = (hi - lo) / max(1, n - 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    start = math.floor(lo / step + 1e-9) * step
    stop = math.ceil(hi / step - 1e-9) * step
    return np.round(np.arange(start, stop + 0.5 * step, step), 12)


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    a = abs(v)
    if a >= 1e5 or a < 1e-3:
        m, e = f"{v:.1e}".split("e")
        return f"{m}E{int(e)}"
    s = f"{v:.4f}".rstrip("0").rstrip(".")
    return s


@dataclass
class Series:
    """One curve: x, y data, colour (None: next of the palette), legend label, style
    ("line", "markers", "both" or "dash") and pen width."""

    x: np.ndarray
    y: np.ndarray
    label: str = ""
    color: tuple[int, int, int] | None = None
    style: str = "line"
    width: int = 2


def line_plot(
    path: str | os.PathLike,
    series: Sequence[Series],
    *,
    title: str = "",
    xlabel: str = "",
    ylabel: str = "",
    xlog: bool = False,
    ylog: bool = False,
    xlim: tuple[float, float] | None = None,
    ylim: tuple[float, float] | None = None,
    size: tuple[int, int] = (720, 480),
) -> None:
    """Write a PNG line plot of ``series`` to ``path``.

    Axes limits default to the data range (y from 0 for linear axes with non-negative data);
    logarithmic axes use decades (non-positive values are left out).
    """
    W, H = size
    cv = Canvas(W, H)
    left, right, top, bottom = 86, 20, 40, 62
    pw, ph = W - left - right, H - top - bottom

    def finite(v, log):
        v = np.asarray(v, dtype=float)
        ok = np.isfinite(v)
        if log:
            ok &= v > 0
        return v[ok]

    xs_all = np.concatenate([finite(s.x, xlog) for s in series] or [np.array([0.0, 1.0])])
    ys_all = np.concatenate([finite(s.y, ylog) for s in series] or [np.array([0.0, 1.0])])
    if xs_all.size == 0:
        xs_all = np.array([1.0, 10.0] if xlog else [0.0, 1.0])
    if ys_all.size == 0:
        ys_all = np.array([1.0, 10.0] if ylog else [0.0, 1.0])

    def axis(vals, lim, log, from_zero):
        if lim is not None:
            lo, hi = float(lim[0]), float(lim[1])
        else:
            lo, hi = float(np.min(vals)), float(np.max(vals))
            if not log and from_zero and lo >= 0:
                lo = 0.0
        if log:
            lo, hi = math.log10(max(lo, 1e-300)), math.log10(max(hi, 1e-300))
            lo, hi = math.floor(lo), math.ceil(hi)
            if hi <= lo:
                hi = lo + 1
            ticks = np.arange(lo, hi + 1, 1.0 if hi - lo <= 8 else 2.0)
            return lo, hi, ticks, [_fmt(10.0**t) for t in ticks]
        ticks = nice_ticks(lo, hi)
        if lim is None:
            lo, hi = float(ticks[0]), float(ticks[-1])
        else:
            ticks = ticks[(ticks >= lo - 1e-9 * abs(hi - lo)) & (ticks <= hi + 1e-9 * abs(hi - lo))]
        return lo, hi, ticks, [_fmt(t) for t in ticks]

    x0, x1, xt, xtl = axis(xs_all, xlim, xlog, from_zero=False)
    y0, y1, yt, ytl = axis(ys_all, ylim, ylog, from_zero=True)

    def px(v):
        v = np.asarray(v, dtype=float)
        if xlog:
            with np.errstate(divide="ignore", invalid="ignore"):
                v = np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.nan)
        return left + (v - x0) / (x1 - x0) * pw

    def py(v):
        v = np.asarray(v, dtype=float)
        if ylog:
            with np.errstate(divide="ignore", invalid="ignore"):
                v = np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.nan)
        return top + ph - (v - y0) / (y1 - y0) * ph

    # grid, frame, ticks and labels
    for t in xt:
        x = left + (t - x0) / (x1 - x0) * pw
        cv.line(x, top, x, top + ph, GREY)
        cv.line(x, top + ph, x, top + ph + 5, BLACK)
    for t in yt:
        y = top + ph - (t - y0) / (y1 - y0) * ph
        cv.line(left, y, left + pw, y, GREY)
        cv.line(left - 5, y, left, y, BLACK)
    for t, s in zip(xt, xtl, strict=True):
        cv.text(left + (t - x0) / (x1 - x0) * pw, top + ph + 9, s, scale=2, anchor="ct")
    for t, s in zip(yt, ytl, strict=True):
        cv.text(left - 9, top + ph - (t - y0) / (y1 - y0) * ph, s, scale=2, anchor="rm")
    cv.polyline([left, left + pw, left + pw, left, left], [top, top, top + ph, top + ph, top])
    if title:
        cv.text(W / 2, 12, title, scale=2, anchor="ct")
    if xlabel:
        cv.text(left + pw / 2, H - 14, xlabel, scale=2, anchor="cb")
    if ylabel:
        cv.vtext(16, top + ph / 2, ylabel, scale=2)

    # data, clipped to the plot area by drawing into a sub-canvas view
    inner = Canvas(pw + 1, ph + 1)
    inner.rgb = cv.rgb[top : top + ph + 1, left : left + pw + 1]
    legend = []
    for i, s in enumerate(series):
        color = s.color or PALETTE[i % len(PALETTE)]
        sx = px(s.x) - left
        sy = py(s.y) - top
        if s.style in ("line", "both", "dash"):
            inner.polyline(sx, sy, color, s.width, dash=8 if s.style == "dash" else 0)
        if s.style in ("markers", "both"):
            inner.markers(sx, sy, color, size=max(3, s.width + 2))
        if s.label:
            legend.append((s.label, color, s.style))
    # legend, top right inside the plot
    for k, (label, color, style) in enumerate(legend[:12]):
        y = top + 10 + 14 * k
        xr = left + pw - 10
        tw = len(label) * 8
        cv.rgb[y - 6 : y + 7, xr - tw - 36 : xr + 4] = WHITE
        cv.text(xr, y, label, color=BLACK, scale=2, anchor="rm")
        if style == "markers":
            cv.markers([xr - tw - 18], [y], color, size=4)
        else:
            cv.line(xr - tw - 30, y, xr - tw - 8, y, color, 2)
    cv.save(path)
