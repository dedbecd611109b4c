"""Measurement log-likelihoods of particles, one signature for all:
``(R (N,3,3), t (N,3), R_z (3,3), t_z (3,), cov (6,6)) -> log-likelihood (N,)``.

Constants that do not depend on the particle are dropped, so every value is <= 0.

* :func:`paper_twist`: the paper's. Particle and measurement are mapped to twist coordinates by
  the SE(3) log (``[v, omega]``, translation first); the measurement's twist is scored under a
  normal centred at the particle's twist, covariance ``cov`` in that paper order (I6 in the paper).
* :func:`relative_gaussian`: left-invariant; ``e = Log(x^-1 z)`` in gtsam's ``[omega, v]`` body
  chart, ``cov`` in that chart (per frame when the source supplies one).
* :func:`relative_student_t`: the same residual under a multivariate Student-t (``dof``), heavy
  tailed so that an outlier measurement moves the weights little.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from hybridloc.geometry import local_coordinates, paper_twist as _paper_twist

Likelihood = Callable[..., np.ndarray]


_WHITEN: dict[bytes, np.ndarray] = {}


def whitening(cov: np.ndarray) -> np.ndarray:
    """``L^-1`` with ``cov = L L^T`` (cached: a filter scores many frames with one covariance)."""
    key = np.ascontiguousarray(cov, dtype=np.float64).tobytes()
    W = _WHITEN.get(key)
    if W is None:
        W = np.linalg.inv(np.linalg.cholesky(cov))
        if len(_WHITEN) > 256:
            _WHITEN.clear()
        _WHITEN[key] = W
    return W


def _mahalanobis2(e: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``e_i^T cov^-1 e_i`` for rows of ``e`` (N, 6): one BLAS product with the whitening matrix."""
    z = e @ whitening(cov).T
    return (z * z).sum(1)


def paper_twist(R, t, R_z, t_z, cov, omega=None, **_) -> np.ndarray:
    """``-0.5 |twist(z) - twist(x)|^2_cov`` with twists ``[v, omega]`` of the SE(3) log.

    ``omega``: the particles' ``so3_log(R)`` when the caller has it already."""
    e = _paper_twist(R, t, omega) - _paper_twist(R_z, t_z)
    return -0.5 * _mahalanobis2(e, cov)


def relative_gaussian(R, t, R_z, t_z, cov, **_) -> np.ndarray:
    """``-0.5 e^T cov^-1 e``, ``e = Log(x^-1 z)`` (gtsam chart, body frame of the particle)."""
    return -0.5 * _mahalanobis2(local_coordinates(R, t, R_z, t_z), cov)


def relative_student_t(R, t, R_z, t_z, cov, dof: float = 4.0, **_) -> np.ndarray:
    """``-(dof + 6) / 2 log(1 + m^2 / dof)`` with ``m^2`` the Mahalanobis distance of ``e``."""
    m2 = _mahalanobis2(local_coordinates(R, t, R_z, t_z), cov)
    return -0.5 * (dof + 6) * np.log1p(m2 / dof)


LIKELIHOODS: dict[str, Likelihood] = {"paper-twist": paper_twist,
                                      "relative": relative_gaussian,
                                      "student-t": relative_student_t}
