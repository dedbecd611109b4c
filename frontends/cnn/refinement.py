"""The query pose's refinement, solved on its Schur complement in numpy.

The model is the locator's gtsam graph (``LocatorConfig.refine = "gtsam"``, kept as the
reference): one pose ``x`` (camera-to-world) and the triangulated points ``l_i`` as variables;
per point a pinhole projection factor (``GenericProjectionFactorCal3_S2``: 1 px isotropic,
Huber on the whitened residual's norm, gtsam's block reweighting) and a prior
``l_i ~ N(X_i, sigma_i^2 I)`` from its triangulation. Each point is tied to the pose alone, so
the normal equations are an arrow: eliminating the points (3x3 blocks each) leaves a 6x6 system
for the pose. Levenberg-Marquardt takes those steps (damping ``lambda I`` on every variable, as
gtsam's default) until the cost stops falling, then the pose's marginal covariance is the
inverse of the undamped Schur complement at the result, with the Huber weights there: what
``gtsam.Marginals`` gives for the graph linearized at the same values.

Why not gtsam itself: the graph has one variable per point (90 in the median query, up to
200), and gtsam's optimizer pays per variable and per iteration (ordering, elimination, the
Python loop that builds the graph), holding the GIL from the other candidate's thread: 4.5-6
ms per candidate pose against 2.5-3.5 here, a CNN frame 0.84-0.93 of its time, for the same
optimum (``tests/test_cnn_refinement.py`` holds the two together; docs/PERFORMANCE.md).

Conventions: poses camera-to-world, camera x right, y down, z forward; tangent vectors in
gtsam's chart ``[rotation, translation]``, body frame (``x Exp(xi)``); pixels undistorted.
"""
from __future__ import annotations

import gtsam
import numpy as np

from hybridloc.lie.geometry import so3_exp, to_pose3

#: Levenberg-Marquardt's damping: gtsam's initial lambda and factor, and the largest lambda
#: before a step that does not lower the cost ends the search.
LAMBDA_INITIAL, LAMBDA_FACTOR, LAMBDA_MAX = 1e-5, 10.0, 1e10
#: the search stops once a step lowers the cost by less than this fraction of it or by less
#: than this much (gtsam's ``relativeErrorTol`` and ``absoluteErrorTol``, the costs in gtsam's
#: units: half the sums of squares)
RELATIVE_TOL, ABSOLUTE_TOL = 1e-5, 1e-5


def point_sigmas(X: np.ndarray, tri_err: np.ndarray, R: np.ndarray, t: np.ndarray, fx: float
                 ) -> np.ndarray:
    """The standard deviation (m, per axis) of each triangulated point's prior: twice its
    lateral uncertainty, its mean reprojection error (at least 0.5 px) at its depth in the
    camera ``(R, t)`` (at least 0.1 m), over the focal length ``fx``."""
    depth = (X - t) @ R[:, 2]
    return 2.0 * np.maximum(tri_err, 0.5) * np.maximum(depth, 0.1) / fx


def gtsam_graph(X: np.ndarray, uv: np.ndarray, sigmas: np.ndarray, R: np.ndarray,
                t: np.ndarray, K: tuple[float, float, float, float], huber: float
                ) -> tuple["gtsam.NonlinearFactorGraph", "gtsam.Values", int]:
    """The same problem as gtsam's factor graph (the reference of :func:`refine_pose`, and the
    locator's ``refine = "gtsam"``): ``(graph, values at the start, the pose's key)``, the
    points' keys ``l0, l1, ...``."""
    cal = gtsam.Cal3_S2(K[0], K[1], 0.0, K[2], K[3])
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber),
                                           gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    xk = gtsam.symbol("x", 0)
    values.insert(xk, to_pose3(R, t))
    for i, (Xi, m) in enumerate(zip(X, uv)):
        lk = gtsam.symbol("l", i)
        graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*m), noise, xk, lk, cal))
        graph.add(gtsam.PriorFactorPoint3(lk, gtsam.Point3(*Xi),
                                          gtsam.noiseModel.Isotropic.Sigma(3, float(sigmas[i]))))
        values.insert(lk, gtsam.Point3(*Xi))
    return graph, values, xk


def _terms(R, t, L, uv, K, huber, jacobians: bool):
    """Residuals (N, 2) of the projections of points ``L`` in pose ``(R, t)``, their Huber
    weights and loss, and (with ``jacobians``) the Jacobians (N, 2, 6) on the pose's chart and
    (N, 2, 3) on the points. A point at or behind the camera gives gtsam's cheirality answer:
    the residual ``(2 fx, 2 fx)`` with zero Jacobians."""
    fx, fy, cx, cy = K
    pc = (L - t) @ R                                      # rows R^T (l_i - t)
    z = pc[:, 2]
    front = z > 0
    zs = np.where(front, z, 1.0)
    iz = 1.0 / zs
    u = np.stack((fx * pc[:, 0] * iz + cx, fy * pc[:, 1] * iz + cy), axis=1)
    r = np.where(front[:, None], u - uv, 2.0 * fx)
    norm = np.sqrt((r * r).sum(1))
    big = norm > huber
    w = np.where(big, huber / np.maximum(norm, 1e-300), 1.0)
    loss = np.where(big, huber * norm - 0.5 * huber * huber, 0.5 * norm * norm)
    if not jacobians:
        return r, w, loss, None, None
    n = len(L)
    P = np.zeros((n, 2, 3))                               # d pixel / d camera point
    P[:, 0, 0] = fx * iz
    P[:, 0, 2] = -fx * pc[:, 0] * iz * iz
    P[:, 1, 1] = fy * iz
    P[:, 1, 2] = -fy * pc[:, 1] * iz * iz
    P[~front] = 0.0
    # d camera point / d [omega, v] = [[pc]x, -I]
    Jx = np.empty((n, 2, 6))
    for a in range(2):
        p0, p1, p2 = P[:, a, 0], P[:, a, 1], P[:, a, 2]
        # row a of P times [pc]x: (p x pc)... written out for the three columns
        Jx[:, a, 0] = p1 * pc[:, 2] - p2 * pc[:, 1]
        Jx[:, a, 1] = p2 * pc[:, 0] - p0 * pc[:, 2]
        Jx[:, a, 2] = p0 * pc[:, 1] - p1 * pc[:, 0]
        Jx[:, a, 3:] = -P[:, a, :]
    Jl = P @ R.T                                          # d camera point / d l = R^T
    return r, w, loss, Jx, Jl


def _retract(R: np.ndarray, t: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x Exp(xi)`` to first order in the translation's coupling: ``R Exp(omega)``,
    ``t + R v`` (gtsam's ``Pose3.retract`` is the full exponential; the fixed point, the
    chart's Jacobians and so the covariance are the same for either, as for any retraction)."""
    return R @ so3_exp(xi[:3]), t + R @ xi[3:]


def _cost(loss: np.ndarray, L: np.ndarray, X: np.ndarray, inv_var: np.ndarray) -> float:
    return float(loss.sum() + 0.5 * (((L - X) ** 2).sum(1) * inv_var).sum())


Blocks = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _normal_equations(r, w, Jx, Jl, L, X, inv_var) -> Blocks:
    """The Gauss-Newton blocks with the Huber weights: pose ``Hxx`` (6x6), ``gx``; per point
    ``Hxl`` (N, 6, 3), ``Hll`` (N, 3, 3), ``gl`` (N, 3) (gradient of the cost)."""
    n = len(L)
    wJxT = (w[:, None, None] * Jx).transpose(0, 2, 1)     # (N, 6, 2)
    wJlT = (w[:, None, None] * Jl).transpose(0, 2, 1)     # (N, 3, 2)
    Hxx = wJxT.transpose(1, 0, 2).reshape(6, 2 * n) @ Jx.reshape(2 * n, 6)
    gx = wJxT.transpose(1, 0, 2).reshape(6, 2 * n) @ r.reshape(2 * n)
    Hxl = wJxT @ Jl
    Hll = wJlT @ Jl
    Hll[:, [0, 1, 2], [0, 1, 2]] += inv_var[:, None]
    gl = (wJlT @ r[:, :, None])[:, :, 0] + inv_var[:, None] * (L - X)
    return Hxx, gx, Hxl, Hll, gl


def _schur(blocks: Blocks, lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pose's damped Schur complement ``S`` and right-hand side ``b`` (``S dx = -b``) of
    the normal equations' ``blocks``, and the points' damped inverse blocks."""
    Hxx, gx, Hxl, Hll, gl = blocks
    Hinv = np.linalg.inv(Hll + lam * np.eye(3)) if lam else np.linalg.inv(Hll)
    HxlHinv = Hxl @ Hinv                                   # (N, 6, 3)
    S = Hxx - (HxlHinv.transpose(1, 0, 2).reshape(6, -1) @
               Hxl.transpose(0, 2, 1).reshape(-1, 6))
    if lam:
        S = S + lam * np.eye(6)
    b = gx - (HxlHinv @ gl[:, :, None]).sum(0)[:, 0]
    return S, b, Hinv


def refine_pose(X: np.ndarray, uv: np.ndarray, sigmas: np.ndarray, R: np.ndarray,
                t: np.ndarray, K: tuple[float, float, float, float], huber: float,
                optimize: bool = True, max_iterations: int = 100,
                relative_tol: float = RELATIVE_TOL, absolute_tol: float = ABSOLUTE_TOL
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pose ``(R, t)`` (camera-to-world) that minimizes the Huber projection errors of
    points ``X`` (N, 3, world) at undistorted pixels ``uv`` (N, 2), the points free within
    their priors ``N(X_i, sigmas_i^2 I)``; ``K = (fx, fy, cx, cy)``; ``huber`` in px. Returns
    the pose and its marginal covariance (6x6, gtsam chart). ``optimize=False``: the
    covariance at the given pose and points. ``relative_tol``, ``absolute_tol``: the stopping
    rule's cost decreases (gtsam's defaults; at these the pose is within about 0.01 of its own
    standard deviation of the exact optimum, as gtsam's is). Raises RuntimeError where the
    pose is not determined (the Schur complement is not positive definite)."""
    X = np.asarray(X, np.float64)
    uv = np.asarray(uv, np.float64)
    inv_var = 1.0 / np.asarray(sigmas, np.float64) ** 2
    R, t, L = np.asarray(R, np.float64), np.asarray(t, np.float64), X.copy()
    r, w, loss, Jx, Jl = _terms(R, t, L, uv, K, huber, True)
    if optimize:
        cost = _cost(loss, L, X, inv_var)
        lam = LAMBDA_INITIAL
        for _ in range(max_iterations):
            blocks = _normal_equations(r, w, Jx, Jl, L, X, inv_var)
            improved = False
            while lam <= LAMBDA_MAX:
                S, b, Hinv = _schur(blocks, lam)
                try:
                    dx = -np.linalg.solve(S, b)
                except np.linalg.LinAlgError:
                    lam *= LAMBDA_FACTOR
                    continue
                Hxl, gl = blocks[2], blocks[4]
                dl = -(Hinv @ (gl + (Hxl.transpose(0, 2, 1) @ dx))[:, :, None])[:, :, 0]
                R1, t1 = _retract(R, t, dx)
                L1 = L + dl
                _, _, loss1, _, _ = _terms(R1, t1, L1, uv, K, huber, False)
                cost1 = _cost(loss1, L1, X, inv_var)
                if np.isfinite(cost1) and cost1 < cost:
                    improved = True
                    break
                lam *= LAMBDA_FACTOR
            if not improved:
                break
            decrease = cost - cost1
            R, t, L, cost = R1, t1, L1, cost1
            lam = max(lam / LAMBDA_FACTOR, 1e-12)
            r, w, loss, Jx, Jl = _terms(R, t, L, uv, K, huber, True)
            if decrease <= absolute_tol or decrease <= relative_tol * (cost + decrease):
                break
    S, _, _ = _schur(_normal_equations(r, w, Jx, Jl, L, X, inv_var), 0.0)
    S = 0.5 * (S + S.T)
    try:
        C = np.linalg.cholesky(S)
    except np.linalg.LinAlgError as e:
        raise RuntimeError("the pose is not determined by the points (its information "
                           "matrix is not positive definite)") from e
    Ci = np.linalg.inv(C)
    cov = Ci.T @ Ci
    return R, t, 0.5 * (cov + cov.T)


__all__ = ["gtsam_graph", "point_sigmas", "refine_pose"]
