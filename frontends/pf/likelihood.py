"""Measurement log-likelihoods of particles, one signature for all:
``(R (N,3,3), t (N,3), R_z (3,3), t_z (3,), cov (6,6)) -> log-likelihood (N,)``.

Constants that do not depend on the particle are dropped, so every value is <= 0. Particles may
be numpy arrays or torch tensors (:mod:`hybridloc.lie.arrays`); the result is of the same kind.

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

from hybridloc.lie.arrays import like_of, namespace
from hybridloc.lie.geometry import local_coordinates
from hybridloc.lie.geometry import paper_twist as _paper_twist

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


def mahalanobis2(e: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``e_i^T cov^-1 e_i`` for rows of ``e`` (N, 6): one BLAS product with the whitening matrix."""
    z = e @ like_of(whitening(cov).T, e)
    return (z * z).sum(1)


def paper_twist(R, t, R_z, t_z, cov, omega=None, **_) -> np.ndarray:
    """``-0.5 |twist(z) - twist(x)|^2_cov`` with twists ``[v, omega]`` of the SE(3) log.

    ``omega``: the particles' ``so3_log(R)`` when the caller has it already."""
    x = _paper_twist(R, t, omega)
    e = x - like_of(_paper_twist(R_z, t_z), x)
    return -0.5 * mahalanobis2(e, cov)


def _relative_m2(R, t, R_z, t_z, cov, m2):
    return mahalanobis2(local_coordinates(R, t, R_z, t_z), cov) if m2 is None else m2


def relative_gaussian(R, t, R_z, t_z, cov, m2=None, **_) -> np.ndarray:
    """``-0.5 e^T cov^-1 e``, ``e = Log(x^-1 z)`` (gtsam chart, body frame of the particle).

    ``m2``: ``e^T cov^-1 e`` when the caller has it already."""
    return -0.5 * _relative_m2(R, t, R_z, t_z, cov, m2)


def relative_student_t(R, t, R_z, t_z, cov, dof: float = 4.0, m2=None, **_) -> np.ndarray:
    """``-(dof + 6) / 2 log(1 + m^2 / dof)`` with ``m^2`` the Mahalanobis distance of ``e``."""
    m2 = _relative_m2(R, t, R_z, t_z, cov, m2)
    return -0.5 * (dof + 6) * namespace(m2).log1p(m2 / dof)


LIKELIHOODS: dict[str, Likelihood] = {"paper-twist": paper_twist,
                                      "relative": relative_gaussian,
                                      "student-t": relative_student_t}
