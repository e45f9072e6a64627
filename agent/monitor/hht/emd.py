"""Empirical mode decomposition (Huang et al. 1998; thesis 3.6.1, Eq 3-161).

``emd(x)`` returns an array of shape (n_imfs + 1, n): the intrinsic mode functions, fastest
first, and the residue as the last row, with ``emd(x).sum(axis=0) == x`` up to rounding.
The sifting kernels are in :mod:`agent.monitor.hht.core`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from agent.monitor.hht import core
from drivers.errors import SiloquakeError


class HHTInputError(SiloquakeError, ValueError):
    """Invalid input to a Hilbert-Huang function (shape, finiteness, parameter range)."""


_STOPS = {
    "cauchy": core.STOP_CAUCHY,
    "snumber": core.STOP_SNUMBER,
    "rilling": core.STOP_RILLING,
    "fixed": core.STOP_FIXED,
}

_SPLINES = {"not-a-knot": core.SPLINE_NOT_A_KNOT, "natural": core.SPLINE_NATURAL}


@dataclass(frozen=True)
class Sifting:
    """How each IMF is sifted and when the decomposition stops.

    stop : {"cauchy", "snumber", "rilling", "fixed"}
        ``cauchy``: Huang et al. (1998) Cauchy-type criterion, stop when
        sum((h_prev - h)^2) / sum(h_prev^2) <= ``sd_threshold`` (the ratio-of-sums form; the
        pointwise form of the paper is ill-conditioned at zeros), the new candidate has
        extrema and zero crossings within one of each other and the previous candidate
        already had the strict IMF shape (every maximum > 0, every minimum < 0). This is
        PyEMD's default rule; without the shape condition the slow IMFs stop after one or
        two sifts while still mixing modes.
        ``snumber``: Huang et al. (2003), stop when the numbers of extrema and zero crossings
        have stayed the same for ``s_number`` consecutive sifts.
        ``rilling``: Rilling, Flandrin & Goncalves (2003), with sigma(t) = |m(t)| / a(t) (mean
        and half-range of the envelopes): stop when sigma < theta1 except on a fraction alpha of
        the samples and sigma < theta2 everywhere; ``thetas = (theta1, theta2, alpha)``.
        ``fixed``: exactly ``fixed_sifts`` sifts (Wu & Huang 2009 use 10).
        All rules except ``fixed`` also require extrema and zero crossings to differ by <= 1.
    max_sifts : int
        Bound on sifts per IMF for the stopping rule (such IMFs are reported in
        ``EMDInfo.converged``).
    extra_sifts : int
        Sifts allowed past ``max_sifts`` to a candidate that has not yet met the IMF condition
        (extrema and zero crossings within one); sifting stops at the first candidate that
        meets it. Not used by the ``fixed`` rule. 0 restores a hard ``max_sifts`` bound.
    nbsym : int
        Extrema mirrored at each end for the envelopes (Rilling's ``boundary_conditions``).
    spline : {"not-a-knot", "natural"}
        End condition of the cubic-spline envelopes through the (mirrored) extrema.
        ``not-a-knot`` (default; scipy ``CubicSpline``'s and PyEMD's): third derivative
        continuous at the second and second-last knot. ``natural``: zero curvature at the
        outermost knots (Huang et al. 1998). On the quake benchmark window not-a-knot
        separates the slow 1.3 Hz component better (docs/hht.md, "Quality").
    range_tol : float
        The decomposition also stops when the residue's range is below ``range_tol`` times the
        range of the input (numerically nothing left).
    """

    stop: str = "cauchy"
    sd_threshold: float = 0.2
    s_number: int = 4
    thetas: tuple[float, float, float] = (0.05, 0.5, 0.05)
    fixed_sifts: int = 10
    max_sifts: int = 100
    extra_sifts: int = 1000
    nbsym: int = 2
    range_tol: float = 1e-10
    spline: str = "not-a-knot"

    def __post_init__(self) -> None:
        if self.stop not in _STOPS:
            raise HHTInputError(f"stop must be one of {sorted(_STOPS)}, got {self.stop!r}")
        if not self.sd_threshold > 0:
            raise HHTInputError(f"sd_threshold must be > 0, got {self.sd_threshold}")
        if self.s_number < 1 or self.fixed_sifts < 1 or self.max_sifts < 1 or self.nbsym < 1:
            raise HHTInputError("s_number, fixed_sifts, max_sifts and nbsym must be >= 1")
        if self.extra_sifts < 0:
            raise HHTInputError(f"extra_sifts must be >= 0, got {self.extra_sifts}")
        th1, th2, alpha = self.thetas
        if not (0 < th1 <= th2 and 0 <= alpha < 1):
            raise HHTInputError(
                f"thetas must satisfy 0 < theta1 <= theta2, 0 <= alpha < 1: {self.thetas}"
            )
        if self.spline not in _SPLINES:
            raise HHTInputError(f"spline must be one of {sorted(_SPLINES)}, got {self.spline!r}")
        if not self.range_tol >= 0:
            raise HHTInputError(f"range_tol must be >= 0, got {self.range_tol}")

    @property
    def code(self) -> int:
        return _STOPS[self.stop]

    def params(self) -> np.ndarray:
        """Packed float64 parameter vector for the numba kernels."""
        p = np.zeros(core.N_PARAMS)
        p[core.P_SD] = self.sd_threshold
        p[core.P_S] = self.s_number
        p[core.P_THETA1], p[core.P_THETA2], p[core.P_ALPHA] = self.thetas
        p[core.P_FIXED] = self.fixed_sifts
        p[core.P_NBSYM] = self.nbsym
        p[core.P_RANGE_TOL] = self.range_tol
        p[core.P_SPLINE] = _SPLINES[self.spline]
        p[core.P_EXTRA_SIFTS] = self.extra_sifts
        return p


@dataclass(frozen=True)
class EMDInfo:
    """Diagnostics of one decomposition: sifts per IMF and whether its stopping rule was met
    (False means it stopped at ``max_sifts``)."""

    sifts: np.ndarray
    converged: np.ndarray


def make_sifting(sifting: Sifting | None, kwargs: dict) -> Sifting:
    """``sifting`` if given, else a :class:`Sifting` from keyword arguments (not both)."""
    if sifting is not None and kwargs:
        raise HHTInputError("pass either sifting=Sifting(...) or sifting keywords, not both")
    if sifting is None:
        try:
            return Sifting(**kwargs)
        except TypeError as exc:
            raise HHTInputError(str(exc)) from None
    if not isinstance(sifting, Sifting):
        raise HHTInputError(f"sifting must be a Sifting, got {type(sifting).__name__}")
    return sifting


def as_signal(x: np.ndarray, name: str = "x", min_len: int = 4) -> np.ndarray:
    """Validate a 1-D finite real signal and return it as contiguous float64."""
    a = np.asarray(x)
    if a.ndim != 1:
        raise HHTInputError(f"{name} must be 1-D, got shape {a.shape}")
    if a.shape[0] < min_len:
        raise HHTInputError(f"{name} needs at least {min_len} samples, got {a.shape[0]}")
    if np.iscomplexobj(a):
        raise HHTInputError(f"{name} must be real")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise HHTInputError(
            f"{name} has {bad} non-finite samples (NaN/inf); clean or split it first"
        )
    return a


_LOCAL = threading.local()
_WS_KEEP = 3  # workspaces kept per thread (e.g. a streaming engine's two window lengths)


def _workspace(n: int, nbsym: int) -> tuple:
    """Sifting scratch arrays for n samples, kept per thread and reused (about 100 n bytes)."""
    cache = getattr(_LOCAL, "ws", None)
    if cache is None:
        cache = _LOCAL.ws = {}
    key = (int(n), int(nbsym))
    ws = cache.pop(key, None)
    if ws is None:
        ws = core._workspace(int(n), int(nbsym))
        while len(cache) >= _WS_KEEP:
            cache.pop(next(iter(cache)))
    cache[key] = ws  # most recently used last
    return ws


def default_max_imfs(n: int) -> int:
    """Upper bound on the number of IMFs of an n-sample signal: floor(log2 n) (dyadic filter bank,
    Flandrin et al. 2004; the sifting stops earlier when the residue runs out of extrema)."""
    return max(1, int(np.floor(np.log2(max(n, 2)))))


def emd(
    x: np.ndarray,
    *,
    max_imfs: int | None = None,
    sifting: Sifting | None = None,
    return_info: bool = False,
    **sifting_kwargs,
) -> np.ndarray | tuple[np.ndarray, EMDInfo]:
    """Empirical mode decomposition of a uniformly sampled signal (thesis 3.6.1, Eq 3-161).

    Parameters
    ----------
    x : (n,) array_like
        Signal in any unit (m/s^2 for accelerograms); n >= 4, finite.
    max_imfs : int, optional
        Maximum number of IMFs (default floor(log2 n)).
    sifting : Sifting, optional
        Stopping rule and sift limits; or pass its fields as keywords, e.g. ``stop="rilling"``.
    return_info : bool
        Also return an :class:`EMDInfo`.

    Returns
    -------
    (n_imfs + 1, n) ndarray
        IMFs c_1..c_N (fastest first) and the residue r_N as the last row, same unit as x:
        x = sum_j c_j + r_N. The IMFs are obtained by sifting with cubic-spline envelopes
        (not-a-knot, or natural with ``spline="natural"``) through the extrema, mirrored at
        both ends; the decomposition stops when the
        residue has fewer than three extrema (monotonic or a single hump) or after ``max_imfs``.
    """
    s = make_sifting(sifting, sifting_kwargs)
    xa = as_signal(x)
    k_max = default_max_imfs(xa.shape[0]) if max_imfs is None else int(max_imfs)
    if k_max < 1:
        raise HHTInputError(f"max_imfs must be >= 1, got {max_imfs}")
    out = np.empty((k_max + 1, xa.shape[0]))
    sifts = np.zeros(k_max, np.int64)
    ws = _workspace(xa.shape[0], s.nbsym)
    k = core.emd_into_ws(xa, k_max, s.code, s.params(), s.max_sifts, out, sifts, *ws)
    res = out[: k + 1]  # a view: the unused rows are not copied
    if return_info:
        info = EMDInfo(sifts=np.abs(sifts[:k]), converged=sifts[:k] > 0)
        return res, info
    return res
