"""Resampling schemes, all with one signature: ``(weights (N,), n, rng) -> indices (n,)``.

``weights`` are normalized probabilities; the returned indices select the surviving particles.
``weights`` may be a numpy array (``rng`` a ``numpy.random.Generator``) or a torch tensor (``rng``
a :class:`~hybridloc.frontends.pf.engines.torch_device.TorchRandom` on its device); the indices
are of the same kind.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from hybridloc.lie.arrays import arange, is_tensor, namespace

Resampler = Callable[[np.ndarray, int, np.random.Generator], np.ndarray]


def _inverse_cdf(weights, u):
    """Indices k with cumsum(w)[k-1] < u <= cumsum(w)[k] for sorted u in [0, 1)."""
    xp = namespace(weights)
    c = xp.cumsum(weights, 0)
    c[-1] = 1.0  # guard against round-off leaving the last bin short
    k = np.searchsorted(c, u, side="right") if xp is np else xp.searchsorted(c, u, right=True)
    return xp.clip(k, None, len(weights) - 1)


def systematic(weights, n: int, rng) -> np.ndarray:
    """Low-variance resampling (the paper's Algorithm 2): one ``r ~ U(0, 1/n)``,
    ``u_j = r + j / n``."""
    return _inverse_cdf(weights, (rng.random() + arange(n, weights)) / n)


def stratified(weights, n: int, rng) -> np.ndarray:
    """One uniform per stratum: ``u_j = (j + U_j) / n``."""
    return _inverse_cdf(weights, (arange(n, weights) + rng.random(n)) / n)


def _sorted(u):
    return namespace(u).sort(u)[0] if is_tensor(u) else np.sort(u)


def multinomial(weights, n: int, rng) -> np.ndarray:
    """n independent draws from the weights (sorted uniforms, inverse CDF)."""
    return _inverse_cdf(weights, _sorted(rng.random(n)))


def residual(weights, n: int, rng) -> np.ndarray:
    """``floor(n w_k)`` copies of each particle, the rest drawn multinomially from the residuals."""
    xp = namespace(weights)
    counts = xp.floor(n * weights)
    if xp is np:
        idx = np.repeat(np.arange(len(weights)), counts.astype(np.int64))
    else:
        idx = xp.repeat_interleave(xp.arange(len(weights), device=weights.device), counts.long())
    rest = n - len(idx)
    if rest > 0:
        r = n * weights - counts
        idx = xp.concatenate([idx, multinomial(r / r.sum(), rest, rng)])
    return idx


RESAMPLERS: dict[str, Resampler] = {"systematic": systematic, "low-variance": systematic,
                                    "stratified": stratified, "multinomial": multinomial,
                                    "residual": residual}
