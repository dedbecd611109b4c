"""The locator's pose refinement in numpy (``refine = "schur"``) against the same factor graph
in gtsam: projection factors with Huber, the triangulated points as variables held by priors,
Levenberg-Marquardt, and gtsam's marginal covariance of the pose."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hybridloc.errors import ConfigError
from hybridloc.frontends.cnn.locator import LocatorConfig
from hybridloc.frontends.cnn.refinement import gtsam_graph, point_sigmas, refine_pose
from hybridloc.lie import geometry as G

K = (300.0, 310.0, 160.0, 120.0)
HUBER = 1.0


def scene(seed: int, n: int = 120, outliers: int = 10):
    """Points 1-4 m in front of a camera, their pixels with 0.5 px noise and a few matches
    5-30 px off (the Huber kernel's business), the points themselves off by their triangulation
    noise, and a starting pose a few cm and a degree or two from the true one."""
    rng = np.random.default_rng(seed)
    R, t = G.se3_exp(rng.normal(scale=[0.3, 0.3, 0.3, 0.5, 0.5, 0.5]))
    fx, fy, cx, cy = K
    u = rng.uniform([10, 10], [310, 230], size=(n, 2))
    z = rng.uniform(1.0, 4.0, n)
    pc = np.c_[(u[:, 0] - cx) / fx * z, (u[:, 1] - cy) / fy * z, z]
    Xtrue = pc @ R.T + t
    uv = u + rng.normal(scale=0.5, size=u.shape)
    uv[:outliers] += rng.uniform(5, 30, size=(outliers, 2)) * rng.choice([-1, 1], (outliers, 2))
    tri_err = rng.uniform(0.2, 2.0, n)
    sig = point_sigmas(Xtrue, tri_err, R, t, fx)
    X = Xtrue + rng.normal(size=Xtrue.shape) * sig[:, None] / 2.0
    R0, t0 = G.retract(R, t, rng.normal(scale=[0.02, 0.02, 0.02, 0.03, 0.03, 0.03]))
    return X, uv, tri_err, R0, t0


def gtsam_refine(X, uv, tri_err, R, t, optimize=True, tight=True):
    """The locator's gtsam graph (``refine = "gtsam"``), optimized by gtsam (to convergence
    where ``tight``), and gtsam's marginal covariance of the pose."""
    graph, values, xk = gtsam_graph(X, uv, point_sigmas(X, tri_err, R, t, K[0]), R, t, K,
                                    HUBER)
    if optimize:
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(200)
        if tight:
            p.setRelativeErrorTol(1e-15)
            p.setAbsoluteErrorTol(1e-15)
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()
    Rr, tr = G.from_pose3(values.atPose3(xk))
    return Rr, tr, gtsam.Marginals(graph, values).marginalCovariance(xk)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refined_pose_and_covariance_are_gtsams(seed):
    """The optimum and its marginal covariance equal gtsam's on the same graph, both run to
    convergence: the pose within 1e-5 of its own standard deviation, the covariance to 1e-5.
    With the default stopping rule (gtsam's tolerances) within 0.02 and 1e-3, as gtsam's own
    default result is."""
    X, uv, tri_err, R0, t0 = scene(seed)
    sig = point_sigmas(X, tri_err, R0, t0, K[0])
    Rg, tg, covg = gtsam_refine(X, uv, tri_err, R0, t0)

    def mahalanobis(Ra, ta):
        e = G.local_coordinates(Rg, tg, Ra, ta)
        return float(np.sqrt(e @ np.linalg.solve(covg, e)))

    R, t, cov = refine_pose(X, uv, sig, R0, t0, K, HUBER, relative_tol=1e-14,
                            absolute_tol=1e-14)
    assert mahalanobis(R, t) < 1e-5
    np.testing.assert_allclose(cov, covg, rtol=1e-5, atol=1e-5 * np.abs(covg).max())
    R, t, cov = refine_pose(X, uv, sig, R0, t0, K, HUBER)
    Rd, td, _ = gtsam_refine(X, uv, tri_err, R0, t0, tight=False)
    assert mahalanobis(R, t) < 0.02 and mahalanobis(Rd, td) < 0.02
    np.testing.assert_allclose(cov, covg, rtol=1e-3, atol=1e-3 * np.abs(covg).max())
    # the start was off by several standard deviations: the refinement moved it
    e0 = G.local_coordinates(Rg, tg, R0, t0)
    assert float(np.sqrt(e0 @ np.linalg.solve(covg, e0))) > 10


def test_covariance_at_a_given_pose_is_gtsams_marginal():
    """``optimize=False`` (the ``opencv`` refinement's covariance): at the given pose and
    points, the Schur complement's inverse is gtsam's marginal of the linearized graph, with
    the Huber weights of the residuals there (outliers included), to rounding."""
    X, uv, tri_err, R0, t0 = scene(3)
    sig = point_sigmas(X, tri_err, R0, t0, K[0])
    R, t, cov = refine_pose(X, uv, sig, R0, t0, K, HUBER, optimize=False)
    assert np.array_equal(R, R0) and np.array_equal(t, t0)
    _, _, covg = gtsam_refine(X, uv, tri_err, R0, t0, optimize=False)
    np.testing.assert_allclose(cov, covg, rtol=1e-9, atol=1e-12 * np.abs(covg).max())


def test_a_point_behind_the_camera_counts_as_gtsams_cheirality_error():
    """A point behind the camera: gtsam's projection factor gives a constant error and no
    Jacobian, so the point tells the pose nothing; the covariance is that of the graph
    without it (and gtsam's with it)."""
    X, uv, tri_err, R0, t0 = scene(4, outliers=0)
    X = X.copy()
    X[0] = t0 - 2.0 * R0[:, 2]                        # 2 m behind
    sig = point_sigmas(X, tri_err, R0, t0, K[0])
    _, _, cov = refine_pose(X, uv, sig, R0, t0, K, HUBER, optimize=False)
    _, _, covg = gtsam_refine(X, uv, tri_err, R0, t0, optimize=False)
    np.testing.assert_allclose(cov, covg, rtol=1e-9)
    _, _, cov_without = refine_pose(X[1:], uv[1:], sig[1:], R0, t0, K, HUBER, optimize=False)
    np.testing.assert_allclose(cov, cov_without, rtol=1e-9)


def test_huber_keeps_the_outliers_from_pulling_the_pose():
    """With 10 matches 5-30 px off, the Huber optimum stays near the truth's pose where plain
    least squares (a Huber threshold beyond every residual) is pulled further away."""
    X, uv, tri_err, R0, t0 = scene(5, outliers=0)
    sig = point_sigmas(X, tri_err, R0, t0, K[0])
    R_clean, t_clean, cov = refine_pose(X, uv, sig, R0, t0, K, HUBER)
    bad = uv.copy()
    bad[:10] += 25.0
    Rh, th, _ = refine_pose(X, bad, sig, R0, t0, K, HUBER)
    Rl, tl, _ = refine_pose(X, bad, sig, R0, t0, K, 1e6)
    def dist(Ra, ta):
        e = G.local_coordinates(R_clean, t_clean, Ra, ta)
        return float(np.sqrt(e @ np.linalg.solve(cov, e)))
    assert dist(Rh, th) < 0.5 * dist(Rl, tl)


def test_too_few_points_raise_and_the_setting_is_checked():
    X, uv, tri_err, R0, t0 = scene(6, n=2, outliers=0)
    sig = point_sigmas(X, tri_err, R0, t0, K[0])
    with pytest.raises(RuntimeError, match="not determined"):
        refine_pose(X, uv, sig, R0, t0, K, HUBER)
    with pytest.raises(ConfigError, match="refine"):
        LocatorConfig(refine="ceres")


def test_run_configuration_chooses_and_checks_the_refinement():
    """``[input] cnn_refine`` reaches the locator's settings, and an unknown one is refused
    naming the field."""
    from hybridloc.app.config import from_dict
    from hybridloc.app.sources import cnn_settings
    cfg = from_dict({"input": {"cnn_refine": "gtsam"}})
    assert cnn_settings(cfg.input).locator.refine == "gtsam"
    assert cnn_settings(from_dict({}).input).locator.refine == "schur"
    with pytest.raises(ConfigError, match="cnn_refine"):
        from_dict({"input": {"cnn_refine": "ceres"}})
