"""Small numerical helpers shared by the frontends' and backends' calibrations."""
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
