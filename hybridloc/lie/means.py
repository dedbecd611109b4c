"""Means and covariances of weighted sets of poses.

Two estimators:

* :func:`paper_mean_cov`: the paper's eqs. (7) and (8). Each pose becomes the 6-vector
  ``[x, y, z, r1, r2, r3]`` (position, then the rotation vector ``Log(R)``, as the authors'
  code builds it); the mean is the weighted average of the position and a per-component
  circular mean of the rotation vector; the covariance is the weighted (population) covariance
  of the differences, angle components wrapped to [-pi, pi). Paper order: translation first.
* :func:`karcher_mean`: the weighted Frechet mean on SE(3) under gtsam's chart,
  ``mu = argmin sum w_i |Log(mu^-1 x_i)|^2``, and the covariance of ``Log(mu^-1 x_i)``,
  ``[omega, v]`` in mu's body frame: what a ``gtsam.PriorFactorPose3`` at mu expects.

The particle sets may be torch tensors (:mod:`hybridloc.lie.arrays`); results are then tensors too.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from hybridloc.errors import InputError
from hybridloc.lie.arrays import as_array, as_arrays, full, like_of, namespace
from hybridloc.lie.geometry import Array, local_coordinates, retract, so3_exp, so3_log, wrap_angle


def check_covariance(cov: ArrayLike, what: str = "covariance", frame: int | None = None,
                     dim: int = 6) -> Array:
    """``cov`` as a finite, symmetric (to 1e-9 relative), positive-definite ``dim`` x ``dim``
    matrix (6: a pose; 5: an essential matrix), or :class:`~hybridloc.errors.InputError`
    naming ``what`` and the frame."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (dim, dim) or not np.isfinite(cov).all():
        raise InputError(f"{what} must be a finite {dim}x{dim} matrix, got shape {cov.shape}",
                         frame=frame)
    if np.abs(cov - cov.T).max() > 1e-9 * max(1.0, np.abs(cov).max()):
        raise InputError(f"{what} is not symmetric", frame=frame)
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise InputError(f"{what} is not positive definite (eigenvalues "
                         f"{np.linalg.eigvalsh(cov).round(12).tolist()})", frame=frame) from None
    return 0.5 * (cov + cov.T)


def _weights(n: int, weights: ArrayLike | None, like=None) -> Array:
    if weights is None:
        return full(n, 1.0 / n, np.zeros(0) if like is None else like)
    w = as_array(weights) if like is None else like_of(weights, like)
    return w / w.sum()


def circular_mean(angles: ArrayLike, weights: ArrayLike | None = None, axis: int = 0) -> Array:
    """Weighted circular mean ``atan2(sum w sin a, sum w cos a)`` along ``axis`` (eq. 7)."""
    a = as_array(angles)
    xp = namespace(a)
    w = _weights(a.shape[axis], weights, a)
    shape = [1] * a.ndim
    shape[axis] = -1
    w = w.reshape(shape)
    return xp.arctan2((w * xp.sin(a)).sum(axis), (w * xp.cos(a)).sum(axis))


def paper_mean_cov(R: ArrayLike, t: ArrayLike, weights: ArrayLike | None = None,
                   rotvec: ArrayLike | None = None) -> tuple[Array, Array]:
    """The paper's estimate of N poses ``R (N,3,3), t (N,3)``: eq. (7) mean and eq. (8) covariance.

    Returns ``mean (6,)`` as ``[x, y, z, r1, r2, r3]`` (position, rotation vector) and the
    ``(6, 6)`` covariance in that order. The pose of the mean is
    ``(so3_exp(mean[3:]), mean[:3])``. ``rotvec``: ``so3_log(R)`` when the caller has it.
    """
    R, t = as_arrays(R, t)
    xp = namespace(t)
    rv = so3_log(R) if rotvec is None else like_of(rotvec, t)
    w = _weights(len(t), weights, t)
    mean = xp.concatenate([w @ t, circular_mean(rv, w, axis=0)])
    d = xp.concatenate([t, rv], -1) - mean
    d[:, 3:] = wrap_angle(d[:, 3:])
    cov = (d * w[:, None]).T @ d
    return mean, cov


def paper_mean_pose(mean: ArrayLike) -> tuple[Array, Array]:
    """``(R, t)`` of a :func:`paper_mean_cov` mean vector."""
    mean = np.asarray(mean, dtype=np.float64)
    return so3_exp(mean[3:]), mean[:3].copy()


def karcher_mean(R: ArrayLike, t: ArrayLike, weights: ArrayLike | None = None,
                 init: tuple[ArrayLike, ArrayLike] | None = None, iterations: int = 20,
                 tol: float = 1e-12, last_pass_cov: bool = False
                 ) -> tuple[Array, Array, Array]:
    """Weighted Frechet mean on SE(3) and its covariance in gtsam's chart at the mean.

    ``R (N,3,3)``, ``t (N,3)``, ``weights (N,)`` (normalized here). Iterates
    ``mu <- mu * Exp(sum_i w_i Log(mu^-1 x_i))`` from ``init`` (default: the highest-weight pose)
    until the step is below ``tol`` (at least 1e-6 for float32 tensors). Returns
    ``(R_mu (3,3), t_mu (3,), P (6,6))`` with
    ``P = sum_i w_i xi_i xi_i^T``, ``xi_i = Log(mu^-1 x_i) = [omega, v]`` (body frame at mu).

    ``last_pass_cov``: where the step is below ``tol``, ``P`` is taken about the iterate that
    step starts from (the pass that gave the step), saving the pass at the returned mean. The
    two differ by ``O(|step|)`` relative (``Log(Exp(-s) y) = Log(y) - s + O(|s| |Log y|)``):
    1e-8 at the filter's tolerance, far below the cloud's own sampling error.
    """
    R, t = as_arrays(R, t)
    w = _weights(len(t), weights, t)
    if str(t.dtype).endswith("float32"):
        tol = max(tol, 1e-6)                      # float32 steps stall near 1e-7
    if init is None:
        k = int(namespace(w).argmax(w))
        Rm, tm = R[k], t[k]
    else:
        Rm, tm = like_of(init[0], t), like_of(init[1], t)
    xi = local_coordinates(Rm, tm, R, t)
    for _ in range(iterations):
        step = w @ xi
        Rm, tm = retract(Rm, tm, step)
        converged = float((step * step).sum()) < tol * tol
        if converged and last_pass_cov:
            break
        xi = local_coordinates(Rm, tm, R, t)
        if converged:
            break
    P = (xi * w[:, None]).T @ xi
    return Rm, tm, 0.5 * (P + P.T)


def sample_cov_in_chart(R_mu: ArrayLike, t_mu: ArrayLike, R: ArrayLike, t: ArrayLike,
                        weights: ArrayLike | None = None) -> Array:
    """Weighted second moment of ``Log(mu^-1 x_i)`` about a given mean mu: (6, 6), [omega, v]."""
    xi = local_coordinates(R_mu, t_mu, R, t)
    w = _weights(len(xi), weights, xi)
    P = (xi * w[:, None]).T @ xi
    return 0.5 * (P + P.T)
