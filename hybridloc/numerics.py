"""Small numerical helpers shared by the frontends' and backends' calibrations and the
evaluation."""
from __future__ import annotations

from typing import Callable

import numpy as np


def robust_std(x: np.ndarray) -> np.ndarray:
    """Per column of ``x`` (N, D), the standard deviation from the median absolute deviation
    about the median (1.4826 MAD: the standard deviation of a normal sample, robust to the few
    gross errors a stream has)."""
    x = np.asarray(x, dtype=np.float64)
    return 1.4826 * np.median(np.abs(x - np.median(x, 0)), 0)


def bisect_decreasing(f: Callable[[float], float], target: float, cap: float = 1e6,
                      steps: int = 50) -> float:
    """The scale ``s`` at which a decreasing ``f`` reaches ``target``: ``s`` grows from 1 by
    factors of 4 while ``f(s) > target`` (up to ``cap``), then ``steps`` bisections on
    ``[0, s]``; returns the upper end (``f`` there is at most ``target`` unless capped)."""
    lo, hi = 0.0, 1.0
    while f(hi) > target and hi < cap:
        hi *= 4.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > target else (lo, mid)
    return hi


#: Sokal's window: the autocorrelation is summed up to the first lag l >= SOKAL_WINDOW * tau(l)
#: (5 is the usual choice: the truncation bias is then below e^-5 for an exponential decay).
SOKAL_WINDOW = 5.0
#: The longest lag summed (frames): a sequence's own length bounds what can be measured.
MAX_LAG = 500


def integrated_autocorrelation(u: np.ndarray, segments: np.ndarray, ok: np.ndarray,
                               window: float = SOKAL_WINDOW, max_lag: int = MAX_LAG
                               ) -> tuple[float, int]:
    """``tau = 1 + 2 sum_l rho(l)`` of the rows of ``u`` (N, D, whitened: unit covariance),
    ``rho(l)`` the mean of ``u_k . u_{k+l} / D`` over pairs in one segment with both rows in
    ``ok``; the sum stops at the first ``l >= window * tau`` (Sokal), or where fewer than 10
    pairs are left. Returns ``(tau, last lag)``, tau at least 1."""
    seg = np.asarray(segments)
    var = float(np.mean(np.sum(u[ok] ** 2, 1)))
    tau, lag = 1.0, 0
    for lag in range(1, min(max_lag, len(u) - 1) + 1):
        p = (seg[lag:] == seg[:-lag]) & ok[lag:] & ok[:-lag]
        if p.sum() < 10:
            break
        tau += 2.0 * float(np.mean(np.sum(u[lag:][p] * u[:-lag][p], 1))) / var
        if lag >= window * tau:
            break
    return max(tau, 1.0), lag
