"""Means and covariances: sampling with gtsam's Pose3.retract and a closed-form circular mean."""
from __future__ import annotations

import gtsam
import numpy as np

from hybridloc.lie import geometry as G
from hybridloc.lie.means import (
    circular_mean,
    karcher_mean,
    paper_mean_cov,
    paper_mean_pose,
    sample_cov_in_chart,
)


def random_spd(rng, scale):
    A = rng.normal(size=(6, 6))
    return scale * (A @ A.T / 6 + 0.2 * np.eye(6))


def test_karcher_recovers_covariance_sampled_with_gtsam_retract(rng):
    mu = gtsam.Pose3.Expmap(np.array([0.4, -1.0, 2.0, 1.0, -2.0, 0.5]))
    P = random_spd(rng, 0.01)
    n = 20000
    xi = rng.multivariate_normal(np.zeros(6), P, size=n)
    T = np.array([mu.retract(x).matrix() for x in xi])
    Rm, tm, Pm = karcher_mean(T[:, :3, :3], T[:, :3, 3])
    # the mean is mu to sampling accuracy, the covariance P (relative Frobenius error)
    err = mu.localCoordinates(G.to_pose3(Rm, tm))
    assert np.linalg.norm(err) < 5 * np.sqrt(np.trace(P) / n)
    assert np.linalg.norm(Pm - P) / np.linalg.norm(P) < 0.05
    # transported to the world frame with the adjoint: covariance of Log(x mu^-1)
    Ad = G.adjoint(*G.from_pose3(mu))
    assert np.abs(Ad - mu.AdjointMap()).max() < 1e-12
    Rw, tw = G.compose(T[:, :3, :3], T[:, :3, 3], *G.inverse(*G.from_pose3(mu)))
    eta = G.se3_log(Rw, tw)
    Pw = eta.T @ eta / n
    Ref = mu.AdjointMap() @ Pm @ mu.AdjointMap().T
    assert np.linalg.norm(Pw - Ref) / np.linalg.norm(Ref) < 0.05


def test_weighted_karcher_matches_replicated_samples(rng):
    """Integer weights equal replicating poses."""
    xi = rng.normal(scale=0.3, size=(30, 6))
    R, t = G.se3_exp(xi)
    w = rng.integers(1, 5, size=30)
    R1, t1, P1 = karcher_mean(R, t, w)
    rep = np.repeat(np.arange(30), w)
    R2, t2, P2 = karcher_mean(R[rep], t[rep])
    assert np.allclose(R1, R2, atol=1e-10) and np.allclose(t1, t2, atol=1e-10)
    assert np.allclose(P1, P2, atol=1e-10)
    # the mean is a stationary point: weighted tangent average is zero
    step = (w / w.sum()) @ G.local_coordinates(R1, t1, R, t)
    assert np.linalg.norm(step) < 1e-10
    assert np.allclose(sample_cov_in_chart(R1, t1, R, t, w), P1)


def test_circular_mean_closed_form():
    a = np.array([np.pi - 0.1, -np.pi + 0.1])
    assert abs(abs(circular_mean(a)) - np.pi) < 1e-12
    assert abs(circular_mean(np.array([0.1, 0.3]), np.array([3.0, 1.0])) -
               np.arctan2(0.75 * np.sin(0.1) + 0.25 * np.sin(0.3),
                          0.75 * np.cos(0.1) + 0.25 * np.cos(0.3))) < 1e-15


def test_paper_mean_cov_eq7_eq8(rng):
    """Position average, per-component circular mean of the rotation vector, population covariance
    with wrapped angle differences (eq. 7, 8), against a direct computation."""
    rv = rng.normal(scale=0.2, size=(50, 3)) + [0.3, -0.2, 0.1]
    t = rng.normal(size=(50, 3))
    mean, cov = paper_mean_cov(G.so3_exp(rv), t)
    assert np.allclose(mean[:3], t.mean(0))
    assert np.allclose(mean[3:], np.arctan2(np.sin(rv).mean(0), np.cos(rv).mean(0)))
    d = np.concatenate([t - mean[:3], G.wrap_angle(rv - mean[3:])], 1)
    assert np.allclose(cov, d.T @ d / 50)
    Rm, tm = paper_mean_pose(mean)
    assert np.allclose(tm, mean[:3]) and np.allclose(G.so3_log(Rm[None])[0], mean[3:])
