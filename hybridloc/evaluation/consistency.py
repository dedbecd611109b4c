"""Consistency of stated uncertainty: NEES per frame and ANEES with chi-square bounds.

A stream's covariance ``P`` (6x6, gtsam's ``[rotation, translation]`` body chart at the
estimate) says ``T_true = T_est Exp(xi)`` with ``xi ~ N(0, P)``. Per frame,
``xi = Log(T_est^-1 T_gt)`` and the normalized estimation error squared is
``NEES = xi^T P^-1 xi``, chi-square with 6 degrees of freedom when ``P`` is right (mean 6).
ANEES is its mean over N frames; if the errors were independent, ``N * ANEES`` would be
chi-square with 6N degrees of freedom, which gives the two-sided bounds. Consecutive errors of a
filtered stream are correlated, so those bounds are narrower than its real spread: the mean of
N correlated frames varies as much as that of ``N / tau`` independent ones, ``tau`` the NEES
series' integrated autocorrelation time (:func:`~hybridloc.numerics.integrated_autocorrelation`,
within each segment). The correlated bounds are those of chi-square with ``6 N / tau`` degrees
over ``N / tau``, which has the same mean (6) and the variance ``12 tau / N`` of the mean of
a consistent stream's NEES. ``tau`` is measured from the stream itself: an estimate, which a
few outlying frames shorten. The per-frame bounds (chi-square 6) and the fraction of frames
inside them do not assume independence.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from hybridloc.errors import InputError
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import local_coordinates
from hybridloc.numerics import integrated_autocorrelation

DOF = 6


def nees(est: Trajectory, gt: Trajectory, covs: np.ndarray) -> np.ndarray:
    """NEES of every frame (``covs``: ``(N, 6, 6)`` of ``est``'s frames, gtsam chart)."""
    covs = np.asarray(covs, dtype=np.float64)
    if covs.shape != (len(est), DOF, DOF):
        raise InputError(f"covariances of shape {covs.shape} for {len(est)} poses; expected "
                         f"({len(est)}, 6, 6)")
    xi = local_coordinates(est.R, est.t, gt.R, gt.t)
    sol = np.linalg.solve(covs, xi[..., None])[..., 0]
    return np.einsum("ni,ni->n", xi, sol)


def chi2_interval(dof: float, confidence: float = 0.95) -> tuple[float, float]:
    """The two-sided ``confidence`` interval of a chi-square variable with ``dof`` degrees."""
    from scipy.stats import chi2
    a = (1 - confidence) / 2
    return float(chi2.ppf(a, dof)), float(chi2.ppf(1 - a, dof))


def nees_autocorrelation_time(e: np.ndarray, segments: np.ndarray | None = None) -> float:
    """The integrated autocorrelation time (frames, at least 1) of a NEES series ``e`` (N,)
    about its mean, lags within a segment (``segments`` (N,) ids; None: one).

    Centred on its own mean, every lag's sample autocorrelation is low by about the mean's
    variance, ``tau / N`` of the series' (the mean of N correlated values varies as that of
    N / tau independent ones), so Sokal's sum over ``L`` lags reads ``tau (1 - 2 L / N)``;
    that factor is divided out (at most doubled, for ``L`` up to ``N / 4``). Measured on
    consistent streams with AR(1) errors, 200-1000 frames, tau 1-20 (``python
    benchmarks/anees_coverage.py``): the correlated bounds hold 88-96% of their ANEES at 95%,
    the independent frames' bounds 35-96%."""
    e = np.asarray(e, dtype=np.float64)
    sd = float(e.std())
    if len(e) < 3 or not sd > 0:
        return 1.0
    seg = np.zeros(len(e), dtype=np.int64) if segments is None else np.asarray(segments)
    tau, lag = integrated_autocorrelation(((e - e.mean()) / sd)[:, None], seg,
                                          np.ones(len(e), dtype=bool))
    return max(1.0, tau / max(1.0 - 2.0 * lag / len(e), 0.5))


def anees_summary(e: np.ndarray, confidence: float = 0.95, segments: np.ndarray | None = None
                  ) -> dict[str, Any]:
    """The metrics.json block of a stream's NEES: ``anees`` (mean), ``median``, ``anees_bounds``
    (the chi-square bounds of the mean of N independent frames), ``tau`` (the series'
    integrated autocorrelation time, frames; lags within ``segments``, the frames' segment ids),
    ``n_effective`` (N / tau), ``anees_bounds_correlated`` (the bounds of the mean of
    ``n_effective`` independent frames: what a consistent stream's ANEES stays inside),
    ``frame_bounds`` (chi-square 6) and ``fraction_within`` (frames inside them; ``confidence``
    when consistent), ``n``."""
    e = np.asarray(e, dtype=np.float64)
    finite = np.isfinite(e)
    seg = None if segments is None else np.asarray(segments)[finite]
    e = e[finite]
    n = len(e)
    if n == 0:
        return {}
    lo, hi = chi2_interval(DOF * n, confidence)
    flo, fhi = chi2_interval(DOF, confidence)
    tau = nees_autocorrelation_time(e, seg)
    n_eff = n / tau
    clo, chi = chi2_interval(DOF * n_eff, confidence)
    return {"anees": float(e.mean()), "median": float(np.median(e)),
            "anees_bounds": [lo / n, hi / n], "tau": tau, "n_effective": n_eff,
            "anees_bounds_correlated": [clo / n_eff, chi / n_eff], "frame_bounds": [flo, fhi],
            "fraction_within": float(np.mean((e >= flo) & (e <= fhi))),
            "confidence": confidence, "n": n}
