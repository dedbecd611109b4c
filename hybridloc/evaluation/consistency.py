"""Consistency of stated uncertainty: NEES per frame and ANEES with chi-square bounds.

A stream's covariance ``P`` (6x6, gtsam's ``[rotation, translation]`` body chart at the
estimate) says ``T_true = T_est Exp(xi)`` with ``xi ~ N(0, P)``. Per frame,
``xi = Log(T_est^-1 T_gt)`` and the normalized estimation error squared is
``NEES = xi^T P^-1 xi``, chi-square with 6 degrees of freedom when ``P`` is right (mean 6).
ANEES is its mean over N frames; if the errors were independent, ``N * ANEES`` would be
chi-square with 6N degrees of freedom, which gives the two-sided bounds. Consecutive errors of a
filtered stream are correlated, so the ANEES bounds are narrower than its real spread; the
per-frame bounds (chi-square 6) and the fraction of frames inside them do not assume
independence.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from hybridloc.errors import InputError
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import local_coordinates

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


def anees_summary(e: np.ndarray, confidence: float = 0.95) -> dict[str, Any]:
    """The metrics.json block of a stream's NEES: ``anees`` (mean), ``median``, ``anees_bounds``
    (the chi-square bounds of the mean of N independent frames), ``frame_bounds`` (chi-square 6)
    and ``fraction_within`` (frames inside them; ``confidence`` when consistent), ``n``."""
    e = np.asarray(e, dtype=np.float64)
    e = e[np.isfinite(e)]
    n = len(e)
    if n == 0:
        return {}
    lo, hi = chi2_interval(DOF * n, confidence)
    flo, fhi = chi2_interval(DOF, confidence)
    return {"anees": float(e.mean()), "median": float(np.median(e)),
            "anees_bounds": [lo / n, hi / n], "frame_bounds": [flo, fhi],
            "fraction_within": float(np.mean((e >= flo) & (e <= fhi))),
            "confidence": confidence, "n": n}
