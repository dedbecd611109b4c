"""The particle weights as one small value type: log-weights, their normalization and n_eff,
each computed in one place and at most once per weight set.

Log-weights are an array of the filter's engine (numpy or torch); a :class:`Weights` object is
never changed in place: every reweighting makes a new one, of its own class (an engine may
subclass it with fused kernels: :class:`hybridloc.frontends.pf.engines.ops.NumbaWeights`).

.. math::
    \\tilde w_i = \\exp(\\ell_i - \\max_j \\ell_j), \\quad w_i = \\tilde w_i / \\sum_j \\tilde w_j,
    \\quad n_\\mathrm{eff} = 1 / \\sum_i w_i^2
"""
from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from hybridloc.lie.arrays import full, namespace


def normalized_log(logw: Any) -> Any:
    """Log-weights normalized with log-sum-exp (``sum exp = 1``)."""
    xp = namespace(logw)
    m = logw.max()
    return logw - (m + xp.log(xp.exp(logw - m).sum()))


class Weights:
    """Log-weights ``log (N,)`` of a particle set, with the normalized weights ``w`` and
    ``n_eff`` computed on first use."""

    def __init__(self, log: Any) -> None:
        self.log = log

    @classmethod
    def uniform(cls, n: int, like: Any) -> "Weights":
        """``1/N`` each, an array of ``like``'s kind."""
        return cls(full(n, -np.log(n), like))

    @cached_property
    def w(self) -> Any:
        """The normalized weights (sum 1), those below the smallest normal float set to zero:
        such a weight changes no sum it is added to, and subnormal operands make every product
        and sum over the particles that meets them many times slower on x86."""
        xp = namespace(self.log)
        w = xp.exp(self.log - self.log.max())
        w = w / w.sum()
        return xp.where(w < xp.finfo(w.dtype).tiny, 0.0, w)

    @cached_property
    def n_eff(self) -> float:
        """The effective sample size ``1 / sum w^2``."""
        w = self.w
        return float(1.0 / (w * w).sum())

    def times(self, ll: Any, beta: float = 1.0) -> "Weights":
        """Multiplied by ``exp(beta * ll)`` (log-likelihoods ``ll``), normalized in log space
        (log-sum-exp: no underflow)."""
        return type(self)(normalized_log(self.log + beta * ll))

    def times_linear(self, ll: Any) -> "Weights | None":
        """The paper's linear form: ``w exp(ll) / sum(w exp(ll))``; None when that sum is 0 or
        not finite (every weight underflowed)."""
        xp = namespace(ll)
        w = xp.exp(self.log) * xp.exp(ll)
        s = float(w.sum())
        if not (s > 0 and np.isfinite(s)):
            return None
        with np.errstate(divide="ignore"):
            return type(self)(xp.log(w / s))

    def ess_of(self, ll: Any, beta: float) -> float:
        """n_eff of :meth:`times` ``(ll, beta)`` without keeping it (progressive correction's
        search)."""
        return type(self)(self.log + beta * ll).n_eff
