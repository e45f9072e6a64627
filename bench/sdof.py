"""Benchmark of the SDOF response spectrum (agent.monitor.spectra.response_spectrum): the
closed-form step coefficients against the ``scipy.linalg.expm`` per oscillator they replaced.

The reference, measured in the same run: one 4 x 4 block matrix exponential per oscillator
(Van Loan 1978; what the code did before), then the same numba recurrence. Workload: what
``siloquake analyze`` does per accelerogram piece by default, a 30 s record at 2048 S/s,
60 oscillators from 0.2 to 50 Hz, zeta 0.02 and 0.05. Prints the times and the largest
relative difference of S_a; the last line is one JSON object. Run: ``python bench/sdof.py``.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import scipy.linalg

from agent.monitor.spectra import _sdof_coefficients, _sdof_peaks, response_spectrum


def expm_coefficients(omega: np.ndarray, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    A = np.empty((omega.size, 2, 2))
    B = np.empty((omega.size, 2, 2))
    for i, w in enumerate(omega):
        M = np.zeros((4, 4))
        M[:2, :2] = np.array([[0.0, 1.0], [-(w**2), -2.0 * zeta * w]]) * dt
        M[:2, 2] = np.array([0.0, -1.0]) * dt
        M[2, 3] = 1.0
        E = scipy.linalg.expm(M)
        A[i] = E[:2, :2]
        B[i] = np.column_stack([E[:2, 2] - E[:2, 3], E[:2, 3]])
    return A, B


def best(f, repeat: int) -> float:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        out.append(time.perf_counter() - t)
    return min(out)


def main() -> None:
    fs, dur = 2048.0, 30.0
    dt = 1 / fs
    x = np.random.default_rng(1).standard_normal(int(fs * dur)) * 0.3
    periods = 1 / np.geomspace(0.2, 50.0, 60)
    omega = 2 * np.pi / periods
    zetas = (0.02, 0.05)
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    response_spectrum(x[:1000], dt, periods, 0.02)  # compile / load the kernel
    pad = np.concatenate([[0.0], x, np.zeros(int(np.ceil(periods.max() / dt)) + 1)])

    def old() -> list[np.ndarray]:
        out = []
        for z in zetas:
            A, B = expm_coefficients(omega, z, dt)
            peaks = np.zeros((omega.size, 3))
            _sdof_peaks(pad, A, B, omega, z, peaks)
            out.append(peaks[:, 2])
        return out

    def new() -> list[np.ndarray]:
        return [response_spectrum(x, dt, periods, z).sa for z in zetas]

    t_coef_old = best(lambda: [expm_coefficients(omega, z, dt) for z in zetas], 3)
    t_coef_new = best(lambda: [_sdof_coefficients(omega, z, dt) for z in zetas], 20)
    t_old, t_new = best(old, 3), best(new, 3)
    diff = max(float(np.max(np.abs(a / b - 1))) for a, b in zip(new(), old(), strict=True))
    print(f"coefficients, 2 x 60 oscillators: expm {t_coef_old * 1e3:.1f} ms, "
          f"closed form {t_coef_new * 1e3:.2f} ms ({t_coef_old / t_coef_new:.0f}x)")  # fmt: skip
    print(f"one piece (30 s at 2048 S/s, 2 damping ratios): expm + recurrence {t_old:.3f} s, "
          f"closed form + recurrence {t_new:.3f} s ({t_old / t_new:.1f}x)")  # fmt: skip
    print(f"largest relative difference of S_a: {diff:.1e}")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")
    print(json.dumps({
        "sdof_coefficients_speedup_vs_expm": round(t_coef_old / t_coef_new, 1),
        "sdof_piece_speedup_vs_expm": round(t_old / t_new, 2),
        "sdof_piece_s": round(t_new, 4),
        "sdof_max_rel_diff_vs_expm": diff,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
