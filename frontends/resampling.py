"""Resampling schemes, all with one signature: ``(weights (N,), n, rng) -> indices (n,)``.

``weights`` are normalized probabilities; the returned indices select the surviving particles.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

Resampler = Callable[[np.ndarray, int, np.random.Generator], np.ndarray]


def _inverse_cdf(weights: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Indices k with cumsum(w)[k-1] < u <= cumsum(w)[k] for sorted u in [0, 1)."""
    c = np.cumsum(weights)
    c[-1] = 1.0  # guard against round-off leaving the last bin short
    return np.minimum(np.searchsorted(c, u, side="right"), len(weights) - 1)


def systematic(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Low-variance resampling (the paper's Algorithm 2): one ``r ~ U(0, 1/n)``,
    ``u_j = r + j / n``."""
    return _inverse_cdf(weights, (rng.random() + np.arange(n)) / n)


def stratified(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """One uniform per stratum: ``u_j = (j + U_j) / n``."""
    return _inverse_cdf(weights, (np.arange(n) + rng.random(n)) / n)


def multinomial(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n independent draws from the weights (sorted uniforms, inverse CDF)."""
    return _inverse_cdf(weights, np.sort(rng.random(n)))


def residual(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``floor(n w_k)`` copies of each particle, the rest drawn multinomially from the residuals."""
    counts = np.floor(n * weights).astype(np.int64)
    idx = np.repeat(np.arange(len(weights)), counts)
    rest = n - len(idx)
    if rest > 0:
        r = n * weights - counts
        idx = np.concatenate([idx, multinomial(r / r.sum(), rest, rng)])
    return idx


RESAMPLERS: dict[str, Resampler] = {"systematic": systematic, "low-variance": systematic,
                                    "stratified": stratified, "multinomial": multinomial,
                                    "residual": residual}
