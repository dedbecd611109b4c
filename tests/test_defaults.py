"""The named constants are the standard values their names claim (scipy as the reference)."""
from __future__ import annotations

import numpy as np
import pytest

from hybridloc import defaults as D

stats = pytest.importorskip("scipy.stats")


def test_chi_square_quantiles():
    assert D.CHI2_6DOF_999 == pytest.approx(stats.chi2.ppf(0.999, 6), abs=5e-3)
    assert D.CHI2_6DOF_95 == pytest.approx(stats.chi2.ppf(0.95, 6), abs=5e-3)


def test_huber_threshold_is_95_percent_efficient():
    """Asymptotic efficiency of Huber's M-estimator of location under N(0, 1) at threshold c:
    (P(|x| < c))^2 / E[psi(x)^2] (Huber 1964)."""
    c = D.HUBER_THRESHOLD
    p = stats.norm.cdf(c) - stats.norm.cdf(-c)
    e_psi2 = p - 2 * c * stats.norm.pdf(c) + 2 * c * c * stats.norm.sf(c)
    assert p * p / e_psi2 == pytest.approx(0.95, abs=1e-3)


def test_float64_underflow_bound():
    with np.errstate(under="ignore"):
        tiny = np.finfo(np.float64).smallest_subnormal
        assert np.exp(D.FLOAT64_LOG_UNDERFLOW) <= tiny < np.exp(D.FLOAT64_LOG_UNDERFLOW + 1)
        assert np.exp(D.FLOAT64_LOG_UNDERFLOW - 1) == 0.0
