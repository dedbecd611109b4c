"""NEES / ANEES against gtsam's local coordinates and the chi-square law they must follow; drift
per metre against evo's RPE over path distance and KITTI's segment errors in closed form."""
from __future__ import annotations

import numpy as np
import pytest

from hybridloc.evaluation.consistency import (
    anees_summary,
    chi2_interval,
    nees,
    nees_autocorrelation_time,
)
from hybridloc.evaluation.drift import kitti_segments, rpe_by_distance
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie import geometry as G
from hybridloc.simulation.poses import ar1_errors


def test_nees_is_the_mahalanobis_norm_of_gtsam_local_coordinates(rng):
    n = 20
    R, t = G.se3_exp(rng.normal(scale=1.0, size=(n, 6)))
    Rg, tg = G.se3_exp(rng.normal(scale=1.0, size=(n, 6)))
    A = rng.normal(size=(n, 6, 6))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(6)
    got = nees(Trajectory(np.arange(n), R, t), Trajectory(np.arange(n), Rg, tg), P)
    for k in range(n):
        est, gt = G.to_pose3(R[k], t[k]), G.to_pose3(Rg[k], tg[k])
        xi = est.localCoordinates(gt)              # gtsam: gt = est * Exp(xi)
        assert got[k] == pytest.approx(xi @ np.linalg.solve(P[k], xi), rel=1e-9)


def test_anees_of_a_consistent_stream_is_six_and_scales_with_the_covariance(rng):
    n = 4000
    gt_R, gt_t = G.se3_exp(rng.normal(scale=1.0, size=(n, 6)))
    L = np.diag([0.01, 0.02, 0.01, 0.05, 0.03, 0.02]) + 0.002 * rng.normal(size=(6, 6))
    P = L @ L.T
    xi = rng.multivariate_normal(np.zeros(6), P, size=n)
    # est = gt * Exp(-xi) so that gt = est * Exp(xi') with xi' ~ N(0, P) to first order;
    # sample the truth from the estimate instead, exactly as the chart states
    est_R, est_t = G.se3_exp(rng.normal(scale=1.0, size=(n, 6)))
    gt_R, gt_t = G.retract(est_R, est_t, xi)
    est, gt = Trajectory(np.arange(n), est_R, est_t), Trajectory(np.arange(n), gt_R, gt_t)
    s = anees_summary(nees(est, gt, np.tile(P, (n, 1, 1))))
    lo, hi = s["anees_bounds"]
    assert lo < s["anees"] < hi and lo < 6 < hi
    assert s["fraction_within"] == pytest.approx(0.95, abs=0.015)
    over = anees_summary(nees(est, gt, np.tile(4 * P, (n, 1, 1))))
    assert over["anees"] == pytest.approx(s["anees"] / 4, rel=1e-9)
    assert over["anees"] < over["anees_bounds"][0]              # over-confident -> below


def _ar1_nees(rng, n: int, rho: float) -> np.ndarray:
    """The NEES of a consistent stream whose whitened errors are AR(1) per axis (unit variance,
    lag-one correlation ``rho``): ``|u_k|^2``, chi-square 6 at every frame."""
    return np.sum(ar1_errors(n, rho, np.eye(6), rng) ** 2, 1)


@pytest.mark.parametrize("rho", [0.0, 0.9])
def test_correlated_anees_bounds_hold_a_consistent_correlated_stream(rng, rho):
    # For Gaussian AR(1) errors, corr(u_k^2, u_{k+l}^2) = rho^(2l), so the NEES series'
    # integrated autocorrelation time is (1 + rho^2) / (1 - rho^2) (9.53 at rho 0.9). Over 200
    # consistent streams of 300 frames the correlated bounds must hold about 95% of the ANEES;
    # the independent frames' bounds hold far fewer once the errors are correlated.
    closed = (1 + rho ** 2) / (1 - rho ** 2)
    taus, inside, inside_indep = [], 0, 0
    for _ in range(200):
        s = anees_summary(_ar1_nees(rng, 300, rho))
        lo, hi = s["anees_bounds_correlated"]
        inside += lo <= s["anees"] <= hi
        lo, hi = s["anees_bounds"]
        inside_indep += lo <= s["anees"] <= hi
        taus.append(s["tau"])
        assert s["n_effective"] == pytest.approx(300 / s["tau"])
    assert 0.8 * closed <= np.median(taus) <= 1.2 * closed
    assert 0.85 <= inside / 200 <= 0.99
    if rho == 0:
        assert 0.9 <= inside_indep / 200 <= 0.99
    else:
        assert inside_indep / 200 < 0.65


def test_nees_autocorrelation_stays_inside_each_segment(rng):
    # 200 segments of two frames, each frame repeating its segment's value, the segments
    # independent: within segments the lag-one correlation is 1 and no longer lag exists, so
    # tau = 1 + 2 * 1 = 3; read across the boundaries, half the lag-one pairs are
    # uncorrelated and tau is about 1 + 2 * 0.5 = 2
    e = np.repeat(rng.chisquare(6, 200), 2)
    assert nees_autocorrelation_time(e, np.repeat(np.arange(200), 2)) == pytest.approx(3, abs=0.05)
    assert nees_autocorrelation_time(e) == pytest.approx(2, abs=0.4)


def test_chi2_bounds_are_the_tabulated_quantiles():
    lo, hi = chi2_interval(6, 0.95)
    assert lo == pytest.approx(1.2373, abs=1e-4) and hi == pytest.approx(14.4494, abs=1e-4)


def _evo(tr: Trajectory):
    from evo.core.trajectory import PoseTrajectory3D
    return PoseTrajectory3D(poses_se3=list(tr.matrices()), timestamps=tr.timestamps)


@pytest.mark.parametrize("delta", [0.5, 1.0, 2.0])
def test_rpe_by_distance_equals_evo_meters(rng, delta):
    from evo.core import metrics as em
    n = 300
    step = G.se3_exp(rng.normal(scale=0.05, size=(n, 6)))
    R, t = [np.eye(3)], [np.zeros(3)]
    for k in range(1, n):
        Rk, tk = G.compose(R[-1], t[-1], step[0][k], step[1][k])
        R.append(Rk)
        t.append(tk)
    ref = Trajectory(np.arange(n) * 0.1, np.array(R), np.array(t))
    nR, nt = G.retract(ref.R, ref.t, rng.normal(scale=0.01, size=(n, 6)))
    est = Trajectory(ref.timestamps, nR, nt)
    for rel, key in ((em.PoseRelation.translation_part, "translation"),
                     (em.PoseRelation.rotation_angle_deg, "rotation_deg")):
        m = em.RPE(rel, delta=delta, delta_unit=em.Unit.meters, all_pairs=False,
                   pairs_from_reference=True)
        m.process_data((_evo(ref), _evo(est)))
        got = rpe_by_distance(est, ref, delta)
        np.testing.assert_allclose(got[key], m.error, rtol=1e-9, atol=1e-12)
        assert (got["path"] >= delta).all()
        np.testing.assert_allclose(got[f"{key}_per_m"], got[key] / got["path"])


def test_kitti_segments_closed_form():
    """A straight path of 0.3 m steps; the estimate scales every step by 1.02 (2% drift) and
    turns by eps about z per frame: for length L the pair ends at the first frame past L."""
    n, eps = 200, np.radians(0.01)
    k = np.arange(n)
    ref = Trajectory(k * 0.1, np.tile(np.eye(3), (n, 1, 1)), np.c_[0.3 * k, 0 * k, 0 * k])
    est = Trajectory(k * 0.1, G.so3_exp(np.c_[0 * k, 0 * k, eps * k]),
                     np.c_[0.306 * k, 0 * k, 0 * k])
    out = kitti_segments(est, ref, lengths=(1.0, 2.0), step=10)
    for L, frames in ((1.0, 4), (2.0, 7)):          # first frame past L: 4 x 0.3, 7 x 0.3
        s = out[f"{L:g}"]
        # relative est: rotated by eps*i at start; rel translation R_i^T (0.306 * frames)
        # error translation: | R(eps*i)^T d_est - d_ref | ... exactly: the between of the two
        d_ref, d_est = 0.3 * frames, 0.306 * frames
        # Rotated frame: rel_est = (Rz(-eps i) [d_est, 0, 0], Rz(eps * frames)); the error's
        # translation is |Rz(-eps i) d_est e_x - d_ref e_x| averaged over the start frames i
        i = np.arange(0, n, 10)
        i = i[i + frames < n]
        c, sn = np.cos(eps * i), np.sin(eps * i)
        err = np.hypot(c * d_est - d_ref, sn * d_est)
        assert s["pairs"] == len(i)
        assert s["translation_pct"] == pytest.approx(100 * np.mean(err) / L, rel=1e-6)
        assert s["rotation_deg_per_m"] == pytest.approx(np.degrees(eps * frames) / L, rel=1e-6)
    assert out["all"]["pairs"] == out["1"]["pairs"] + out["2"]["pairs"]
