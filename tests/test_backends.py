"""Graph backends: the chart of the covariances (by sampling against gtsam's own factor), the
fixed-lag smoother against the batch optimum, gtsam's traps, robust kernels, bad input."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from hybridloc.backends.batch import BatchSmoother
from hybridloc.backends.factors import GraphInput, X
from hybridloc.backends.isam2 import ISAM2Config, SlidingWindowISAM2, isam2_params
from hybridloc.errors import BackendError, ConfigError, InputError
from hybridloc.frontends.pf.filter import ParticleFilter, preset
from hybridloc.frontends.pf.motion import motion_from_poses
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie import geometry as G

SIG_PRIOR = np.diag([0.03 ** 2] * 3 + [0.05 ** 2] * 3)
SIG_MOTION = np.diag([0.01 ** 2] * 3 + [0.01 ** 2] * 3)


def chain(rng, n=40, segments=None):
    xi = np.cumsum(rng.normal(scale=[0.03] * 3 + [0.1] * 3, size=(n, 6)), 0)
    R, t = G.se3_exp(xi)
    gt = Trajectory(np.arange(n) * 0.1, R, t, segments=segments)
    zR, zt = G.retract(R, t, rng.multivariate_normal(np.zeros(6), SIG_PRIOR, n))
    priors = Trajectory(gt.timestamps, zR, zt, segments=gt.segments)
    motions = [None]
    for k in range(1, n):
        Ra, ta = G.retract(R[k], t[k], rng.multivariate_normal(np.zeros(6), SIG_MOTION))
        m = motion_from_poses(R[k - 1], t[k - 1], Ra, ta, SIG_MOTION)
        motions.append(m)
    return gt, GraphInput(priors, np.tile(SIG_PRIOR, (n, 1, 1)), motions)


def test_filter_covariance_is_the_chart_of_gtsam_prior(rng):
    """Particles drawn as mu.retract(xi), xi ~ N(0, P): the filter's emitted covariance, put in a
    PriorFactorPose3, whitens the same samples to unit covariance (chi^2 with 6 dof)."""
    mu = gtsam.Pose3.Expmap(np.array([0.3, -0.5, 1.0, 2.0, -1.0, 0.5]))
    A = rng.normal(size=(6, 6))
    P = 0.002 * (A @ A.T + np.eye(6))
    xi = rng.multivariate_normal(np.zeros(6), P, 20000)
    T = np.array([mu.retract(x).matrix() for x in xi])
    pf = ParticleFilter(preset("default", n_particles=20000), seed=0)
    pf.set_particles(T[:, :3, :3], T[:, :3, 3])
    R, t, cov, _, _ = pf.estimate()
    noise = gtsam.noiseModel.Gaussian.Covariance(cov)
    f = gtsam.PriorFactorPose3(X(0), G.to_pose3(R, t), noise)
    w = []
    for Ti in T[:4000]:
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose3(Ti))
        w.append(f.whitenedError(v))
    w = np.array(w)
    assert np.abs(np.cov(w.T) - np.eye(6)).max() < 0.1
    # a wrong chart (translation first) does not whiten: the check can fail
    perm = np.r_[3, 4, 5, 0, 1, 2]
    bad = gtsam.PriorFactorPose3(X(0), G.to_pose3(R, t),
                                 gtsam.noiseModel.Gaussian.Covariance(cov[np.ix_(perm, perm)]))
    wb = []
    for Ti in T[:2000]:
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose3(Ti))
        wb.append(bad.whitenedError(v))
    assert np.abs(np.cov(np.array(wb).T) - np.eye(6)).max() > 0.5


def assert_same_as_batch(s, b, tol=1e-6):
    assert np.abs(s.trajectory.t - b.trajectory.t).max() < tol
    assert np.abs(s.trajectory.R - b.trajectory.R).max() < tol
    assert np.abs(s.covs - b.covs).max() < tol


def test_fixed_lag_with_long_window_equals_batch(rng):
    gt, g = chain(rng, 40)
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=100, relinearize_threshold=0.0,
                                       final_iterations=5)).run(g)
    b = BatchSmoother().run(g).streams["batch"]
    assert_same_as_batch(r.streams["isam2_smoothed"], b)
    # smoothing helps: below the priors' error
    err = lambda tr: np.linalg.norm(tr.t - gt.t, axis=1).mean()  # noqa: E731
    assert err(b.trajectory) < 0.8 * err(g.priors)


def test_priors_added_late_are_the_graph_that_had_them_from_the_start(rng):
    """Frames 10-14 streamed without priors, given them once frame 19 is in (a measurement let
    in after its frame): the smoother ends where gtsam's batch optimum of the graph with every
    prior is. Frames that left the window, or that have a prior, take none."""
    from hybridloc.backends.factors import GraphBuffer
    gt, g = chain(rng, 30)
    s = SlidingWindowISAM2(ISAM2Config(lag_frames=100, relinearize_threshold=0.0,
                                       final_iterations=5))
    late = list(range(10, 15))
    for k in range(30):
        R, t, cov, valid, m, ts, seg = GraphBuffer.frame_of(g, k)
        s.add(R, t, cov, valid and k not in late, m, ts, seg)
        if k == 19:
            assert s.add_priors([(j, g.priors.R[j], g.priors.t[j], g.prior_covs[j])
                                 for j in late + [3]]) == late     # frame 3 has its prior
    final = s.finish()
    b = BatchSmoother().run(g).streams["batch"]
    assert np.abs(np.array([f.pose.translation() for f in final]) - b.trajectory.t).max() < 1e-6
    assert np.abs(np.array([f.pose.rotation().matrix() for f in final])
                  - b.trajectory.R).max() < 1e-6
    assert np.abs(np.array([f.cov for f in final]) - b.covs).max() < 1e-6
    short = SlidingWindowISAM2(ISAM2Config(lag_frames=5))
    for k in range(20):
        R, t, cov, valid, m, ts, seg = GraphBuffer.frame_of(g, k)
        short.add(R, t, cov, valid and k not in late, m, ts, seg)
    assert short.add_priors([(j, g.priors.R[j], g.priors.t[j], g.prior_covs[j])
                             for j in late]) == []                # frames 15-19 remain


def test_long_window_equals_batch_on_the_oracle_default_graph(rng):
    """The oracle's default graph: a stiff chain (exact motion) and Huber on the priors, with
    two priors 0.3 m off so that the kernel is active."""
    from hybridloc.backends.batch import BatchConfig
    from hybridloc.frontends.pf.motion import OracleMotion
    gt, g = chain(rng, 40)
    g.motions = [OracleMotion(gt, factor_std=3e-5).motion(k) for k in range(40)]
    g.priors.t[[12, 30]] += 0.3
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=100, relinearize_threshold=0.0,
                                       final_iterations=10, robust="huber")).run(g)
    # the kernel re-weights at every relinearization: 10 final updates (5 leave 1.03e-6)
    b = BatchSmoother(BatchConfig(robust="huber")).run(g).streams["batch"]
    assert_same_as_batch(r.streams["isam2_smoothed"], b)
    err = lambda tr: np.linalg.norm(tr.t - gt.t, axis=1).mean()  # noqa: E731
    assert err(b.trajectory) < 0.5 * err(g.priors)


def test_causal_and_lagged_streams(rng):
    gt, g = chain(rng, 60)
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=5)).run(g)
    c, lag = r.streams["isam2_causal"], r.streams["isam2_lagged"]
    assert np.isfinite(c.covs).all() and np.isfinite(lag.covs).all()
    # the lagged estimate saw more data: on average closer, and more certain
    e = lambda tr: np.linalg.norm(tr.t - gt.t, axis=1).mean()  # noqa: E731
    assert e(lag.trajectory) < e(c.trajectory)
    assert np.trace(lag.covs[10:50], axis1=1, axis2=2).mean() < \
        np.trace(c.covs[10:50], axis1=1, axis2=2).mean()
    # window in seconds (timestamps 0.1 s apart): 0.5 s = 5 frames gives the same result
    r2 = SlidingWindowISAM2(ISAM2Config(lag_frames=None, lag_seconds=0.45)).run(g)
    assert np.abs(r2.streams["isam2_lagged"].trajectory.t - lag.trajectory.t).max() < 1e-6


def _graph_slots(find_unused: bool, n: int, rng) -> int:
    _, g = chain(rng, n)
    cfg = ISAM2Config(lag_frames=5)
    p = isam2_params(cfg)
    p.findUnusedFactorSlots = find_unused
    s = gtsam.IncrementalFixedLagSmoother(5.0, p)
    from hybridloc.backends.factors import frame_factors, initial_guess
    for k in range(n):
        fs, _ = frame_factors(g, k)
        graph = gtsam.NonlinearFactorGraph()
        for f in fs:
            graph.add(f)
        v = gtsam.Values()
        v.insert(X(k), initial_guess(g, k, None))
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        ts.insert((X(k), float(k)))
        s.update(graph, v, ts)
    return s.getISAM2().getFactorsUnsafe().size()


def test_find_unused_factor_slots_bounds_the_graph(rng):
    small, big = _graph_slots(True, 60, rng), _graph_slots(True, 240, rng)
    assert big <= small + 5                       # reused slots: the graph does not grow
    assert _graph_slots(False, 240, rng) > 3 * small   # the trap is real without the flag
    assert isam2_params(ISAM2Config()).findUnusedFactorSlots


def test_unconstrained_frame_reanchors_or_raises_with_frame(rng):
    gt, g = chain(rng, 20)
    g.valid[8] = False
    g.motions = list(g.motions)
    g.motions[8] = None
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=5)).run(g)
    assert {k: [str(e) for e in v] for k, v in r.events.items()} == {8: ["re-anchored"]}
    with pytest.raises(BackendError, match="frame 8"):
        SlidingWindowISAM2(ISAM2Config(lag_frames=5, reanchor=False)).run(g)
    # a gap bridged by the motion input needs no anchor
    g.motions[8] = motion_from_poses(gt.R[7], gt.t[7], gt.R[8], gt.t[8], SIG_MOTION)
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=5)).run(g)
    assert not r.events and np.linalg.norm(r.streams["isam2_lagged"].trajectory.t[8]
                                           - gt.t[8]) < 0.1


def test_segments_are_separate_chains(rng):
    seg = np.r_[np.zeros(20, int), np.ones(20, int)]
    gt, g = chain(rng, 40, seg)
    both = BatchSmoother().run(g).streams["batch"].trajectory
    first = GraphInput(g.priors.subset(np.arange(20)), g.prior_covs[:20], g.motions[:20])
    second_motions = [None] + list(g.motions[21:])
    second = GraphInput(g.priors.subset(np.arange(20, 40)), g.prior_covs[20:], second_motions)
    a = BatchSmoother().run(first).streams["batch"].trajectory
    b = BatchSmoother().run(second).streams["batch"].trajectory
    assert np.abs(both.t - np.r_[a.t, b.t]).max() < 1e-6


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_robust_kernel_downweights_outlier_prior(rng, kernel):
    gt, g = chain(rng, 30)
    g.priors.t[15] += 2.0
    plain = BatchSmoother().run(g).streams["batch"].trajectory
    from hybridloc.backends.batch import BatchConfig
    rob = BatchSmoother(BatchConfig(robust=kernel, robust_threshold=2.0)).run(g)
    e_plain = np.linalg.norm(plain.t[15] - gt.t[15])
    e_rob = np.linalg.norm(rob.streams["batch"].trajectory.t[15] - gt.t[15])
    assert e_rob < 0.3 * e_plain
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=10, robust=kernel, robust_threshold=2.0)).run(g)
    assert np.linalg.norm(r.streams["isam2_lagged"].trajectory.t[15] - gt.t[15]) < 0.3 * e_plain


def test_a_gross_prior_on_a_tight_chain_is_weighed_from_the_prediction(rng, monkeypatch):
    """A raw measurement 150 m off (the floor stream's frame 33) on an exact oracle chain:
    iSAM2 linearized at the measurement goes astray or finds its system indeterminate; the
    initial value is the chain's prediction instead (GROSS_GUESS), and the robust kernel leaves
    the frame where the chain puts it, as the batch optimum does."""
    from hybridloc.backends import factors
    from hybridloc.backends.batch import BatchConfig
    from hybridloc.frontends.pf.motion import OracleMotion
    gt, g = chain(rng, 40)
    oracle = OracleMotion(gt, factor_std=3e-5)
    cov = np.diag([0.01 ** 2] * 6)
    z = Trajectory(gt.timestamps, *G.retract(gt.R, gt.t, rng.normal(scale=0.01, size=(40, 6))))
    z.t[20] += [-75.0, 120.0, -56.0]
    g = GraphInput(z, np.tile(cov, (40, 1, 1)), [oracle.motion(k) for k in range(40)])
    batch = BatchSmoother(BatchConfig(robust="huber", covariances=False)).run(g).streams[
        "batch"].trajectory
    assert np.linalg.norm(batch.t[20] - gt.t[20]) < 0.05

    def causal():
        return SlidingWindowISAM2(ISAM2Config(lag_frames=10, robust="huber")).run(
            g).streams["isam2_causal"].trajectory

    assert np.linalg.norm(causal().t[20] - gt.t[20]) < 0.05
    monkeypatch.setattr(factors, "GROSS_GUESS", np.inf)        # linearized at the failure
    try:
        bad = np.linalg.norm(causal().t[20] - gt.t[20])
    except BackendError:
        bad = np.inf
    assert bad > 1.0


def test_a_stream_whose_first_frame_has_no_prior_starts_from_its_first_prior(rng):
    """Frame 0 without a prior is re-anchored at an arbitrary guess (the identity). A sound
    prior on frame 1, 120 deg and 2 m from there, must not be judged a gross failure against
    that guess moved by the motion: linearized there, the robust kernel's weight on the prior
    fell (a rendered room's run: until gtsam called the system indeterminate; here: frame 1's
    causal estimate 3 cm from its prior). The batch smoother reaches, and iSAM2 comes near,
    the optimum of the same factors found by gtsam's LM started from the ground truth."""
    from hybridloc.backends.batch import BatchConfig
    from hybridloc.backends.factors import REANCHOR_SIGMAS
    n = 12
    gt, g = chain(rng, n)
    far = gtsam.Pose3(gtsam.Rot3.Rodrigues(np.array([-1.5, 1.1, -0.8]) * 2.1 / 2.05),
                      np.array([1.45, 0.21, 1.42]))
    T = [far.compose(G.to_pose3(gt.R[k], gt.t[k])) for k in range(n)]
    gt = Trajectory(gt.timestamps, np.array([p.rotation().matrix() for p in T]),
                    np.array([p.translation() for p in T]))
    # a CNN prior's: from 0.7 mm (rotation and translation mixed) to 4 cm
    Q = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    P = (Q * np.logspace(np.log10(4.7e-7), np.log10(1.6e-3), 6)) @ Q.T
    zR, zt = G.retract(gt.R, gt.t, rng.multivariate_normal(np.zeros(6), P, n))
    tight = np.diag([3e-5 ** 2] * 3 + [5e-4 ** 2] * 3)     # RGB-D odometry's, within MAX_STIFFNESS
    motions = [None] + [motion_from_poses(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k], tight)
                        for k in range(1, n)]
    valid = np.ones(n, dtype=bool)
    valid[0] = False
    g = GraphInput(Trajectory(gt.timestamps, zR, zt), np.tile(P, (n, 1, 1)), motions,
                   valid)
    ref_graph, ref_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    huber = gtsam.noiseModel.mEstimator.Huber.Create(1.345)
    ref_graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[[REANCHOR_SIGMAS[0]] * 3, [REANCHOR_SIGMAS[1]] * 3])))     # as re-anchored
    for k in range(n):
        ref_values.insert(X(k), T[k])
        if valid[k]:
            ref_graph.add(gtsam.PriorFactorPose3(X(k), G.to_pose3(zR[k], zt[k]),
                          gtsam.noiseModel.Robust.Create(
                              huber, gtsam.noiseModel.Gaussian.Covariance(P))))
        if k:
            ref_graph.add(gtsam.BetweenFactorPose3(
                X(k - 1), X(k), T[k - 1].between(T[k]),
                gtsam.noiseModel.Gaussian.Covariance(tight)))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setRelativeErrorTol(1e-12)
    lm.setAbsoluteErrorTol(1e-12)
    ref = gtsam.LevenbergMarquardtOptimizer(ref_graph, ref_values, lm).optimize()
    batch = BatchSmoother(BatchConfig(robust="huber", covariances=False)).run(g).streams[
        "batch"].trajectory
    smooth = SlidingWindowISAM2(ISAM2Config(lag_frames=30, robust="huber")).run(g).streams
    # frame 0's causal estimate was the re-anchoring guess (no prior yet): left out; once
    # frame 1's prior arrived through the motion, frame 0 is estimated (lagged, batch)
    assert smooth["isam2_causal"].valid.tolist() == [False] + [True] * (n - 1)
    assert smooth["isam2_lagged"].valid is None and smooth["isam2_smoothed"].valid is None
    lagged, causal = smooth["isam2_lagged"].trajectory, smooth["isam2_causal"].trajectory
    for k in range(n):
        opt = ref.atPose3(X(k)).translation()
        assert np.linalg.norm(batch.t[k] - opt) < 1e-5
        # iSAM2 relinearizes frame 0 from 2 rad away in a few updates: near, not at, the optimum
        assert np.linalg.norm(lagged.t[k] - opt) < 1e-3
    # frame 1's causal optimum (frame 0 free but for the weak re-anchor) is its prior; judged
    # a failure and linearized at the arbitrary guess, one update left it 3 cm off
    assert np.linalg.norm(causal.t[1] - zt[1]) < 1e-3


def test_frames_tied_to_no_prior_are_left_out_of_every_stream(rng):
    """Frames 0-1 with neither a prior nor a motion into frame 1 (a segment's first frames
    before its first measurement): frame 0 is tied to no prior ever, frame 1 is once frame
    2's prior arrives through the motion into 2. Each stream leaves out what it does not tie
    to a prior; the rest equals a run on the frames from 1 on with frame 1 re-anchored."""
    gt, g = chain(rng, 20)
    valid = np.ones(20, dtype=bool)
    valid[:2] = False
    motions = list(g.motions)
    motions[1] = None
    gi = GraphInput(g.priors, g.prior_covs, motions, valid)
    smooth = SlidingWindowISAM2(ISAM2Config(lag_frames=5)).run(gi).streams
    assert smooth["isam2_causal"].valid.tolist() == [False, False] + [True] * 18
    for name in ("isam2_lagged", "isam2_smoothed"):
        assert smooth[name].valid.tolist() == [False] + [True] * 19
    batch = BatchSmoother().run(gi).streams["batch"]
    assert batch.valid.tolist() == [False] + [True] * 19
    # frame 0 is an island: dropping it changes no other frame's estimate
    sub = GraphInput(g.priors.subset(np.arange(1, 20)), g.prior_covs[1:], motions[1:],
                     valid[1:])
    ref = BatchSmoother().run(sub).streams["batch"].trajectory
    assert np.allclose(batch.trajectory.t[1:], ref.t, atol=1e-7)
    ev = batch.evaluated()
    assert len(ev) == 19 and np.allclose(ev.t, ref.t, atol=1e-7)


def test_bad_input(rng):
    gt, g = chain(rng, 10)
    covs = g.prior_covs.copy()
    covs[4] = -np.eye(6)
    with pytest.raises(InputError, match="frame 4: prior covariance is not positive definite"):
        SlidingWindowISAM2().run(GraphInput(g.priors, covs, g.motions))
    covs = g.prior_covs.copy()
    covs[3, 0, 1] = 1.0
    with pytest.raises(InputError, match="frame 3: prior covariance is not symmetric"):
        BatchSmoother().run(GraphInput(g.priors, covs, g.motions))
    p = Trajectory(g.priors.timestamps, g.priors.R, g.priors.t.copy())
    p.t[6, 1] = np.nan
    with pytest.raises(InputError, match="frame 6: prior pose has NaN"):
        SlidingWindowISAM2().run(GraphInput(p, g.prior_covs, g.motions))
    with pytest.raises(ConfigError):
        ISAM2Config(lag_frames=0).validate()
    with pytest.raises(ConfigError):
        ISAM2Config(lag_frames=5, lag_seconds=1.0).validate()
    with pytest.raises(InputError, match="motion inputs"):
        GraphInput(g.priors, g.prior_covs, g.motions[:5])


# ------------------------------------------------ the constant-velocity (zero-acceleration) graph

def cv_chain(rng, n=60, dt=0.1):
    """A camera at constant body velocity (the zero-acceleration model holds exactly), priors
    with noise SIG_PRIOR, no motion inputs."""
    v = np.array([0.2, -0.1, 0.3, 0.8, 0.1, -0.4])            # rad/s, m/s
    x0 = G.se3_exp(np.array([0.1, 0.2, -0.3, 1.0, 2.0, 0.5]))
    R, t = G.compose(x0[0], x0[1], *G.se3_exp(np.arange(n)[:, None] * dt * v))
    gt = Trajectory(np.arange(n) * dt, R, t)
    zR, zt = G.retract(R, t, rng.multivariate_normal(np.zeros(6), SIG_PRIOR, n))
    return gt, GraphInput(Trajectory(gt.timestamps, zR, zt), np.tile(SIG_PRIOR, (n, 1, 1)),
                          [None] * n)


def test_constant_velocity_factor_jacobians_are_the_finite_differences(rng):
    from hybridloc.backends.factors import constant_velocity_factor
    poses = [gtsam.Pose3.Expmap(rng.normal(scale=0.5, size=6)) for _ in range(3)]
    f = constant_velocity_factor(2, 0.1, 0.13, np.ones(6))
    v = gtsam.Values()
    for i, p in enumerate(poses):
        v.insert(X(i), p)
    e0 = f.unwhitenedError(v)
    # the error is the difference of the two body velocities
    va = gtsam.Pose3.Logmap(poses[0].between(poses[1])) / 0.1
    vb = gtsam.Pose3.Logmap(poses[1].between(poses[2])) / 0.13
    np.testing.assert_allclose(e0, vb - va, atol=1e-12)
    A = f.linearize(v).jacobian()[0]
    num = np.zeros((6, 18))
    h = 1e-7
    for i in range(3):
        for j in range(6):
            d = np.zeros(6)
            d[j] = h
            vp, vm = gtsam.Values(v), gtsam.Values(v)
            vp.update(X(i), poses[i].retract(d))
            vm.update(X(i), poses[i].retract(-d))
            num[:, 6 * i + j] = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * h)
    assert np.abs(A - num).max() < 1e-6 * max(1.0, np.abs(num).max())


def test_constant_velocity_graph_smooths_and_the_window_equals_batch(rng):
    gt, g = cv_chain(rng, 50)
    opts = dict(motion_factors="constant-velocity", cv_acc_rot=0.05, cv_acc_trans=0.05)
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=100, relinearize_threshold=0.0,
                                       final_iterations=5, **opts)).run(g)
    from hybridloc.backends.batch import BatchConfig
    b = BatchSmoother(BatchConfig(**opts)).run(g).streams["batch"]
    assert_same_as_batch(r.streams["isam2_smoothed"], b)
    err = lambda tr: np.linalg.norm(tr.t - gt.t, axis=1).mean()  # noqa: E731
    # no motion input at all: the model alone lets the smoother average the priors
    assert err(b.trajectory) < 0.5 * err(g.priors)
    causal = r.streams["isam2_causal"].trajectory
    late = lambda tr: np.linalg.norm(tr.t[10:] - gt.t[10:], axis=1).mean()  # noqa: E731
    assert late(causal) < 0.8 * late(g.priors)       # a filter with a velocity state: causal
    # the between graph without motion inputs has nothing to link the frames: no smoothing
    plain = BatchSmoother().run(g).streams["batch"]
    assert abs(err(plain.trajectory) - err(g.priors)) < 1e-9


def test_constant_velocity_graph_links_a_segments_second_frame_by_its_motion(rng):
    """Update priors leave out the filter's prediction, which a constant-velocity graph states
    from frame 2 on; frame 1 takes its motion input as a between factor. With priors that do
    not measure translation after frame 0 (an update whose translation gain is below the
    floor), frame 1's marginal is then at most frame 0's plus the motion's (information only
    adds): before, the system was indeterminate at frame 2."""
    from hybridloc.backends.batch import BatchConfig
    from hybridloc.backends.factors import frame_factors
    gt, g = chain(rng, 10, segments=np.array([0] * 6 + [1] * 4))
    weak = np.diag([0.03 ** 2] * 3 + [1e4] * 3)
    g.prior_covs[1:] = weak
    g.prior_covs[6] = SIG_PRIOR                          # the second segment's first frame
    counts = [len(frame_factors(g, k, motion_factors="constant-velocity")[0]) for k in range(10)]
    assert counts == [1, 2, 2, 2, 2, 2, 1, 2, 2, 2]      # prior; between at 1 and 7; CV after
    b = BatchSmoother(BatchConfig(motion_factors="constant-velocity")).run(g).streams["batch"]
    bound = np.diag(SIG_PRIOR + SIG_MOTION)[3:].sum()
    for k in (1, 7):
        assert np.trace(b.covs[k][3:, 3:]) <= 1.01 * bound
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=100, relinearize_threshold=0.0,
                                       final_iterations=5,
                                       motion_factors="constant-velocity")).run(g)
    assert_same_as_batch(r.streams["isam2_smoothed"], b, tol=1e-5)


def test_constant_velocity_factors_keep_the_stiffness_limit(rng):
    """Accelerations near zero made the velocity factors 1e6 times stiffer than the priors and
    the system indeterminate; like a between factor, a velocity factor is kept at most
    MAX_STIFFNESS times tighter (in the frame displacement it makes) than its priors."""
    from hybridloc.backends.batch import BatchConfig
    from hybridloc.backends.factors import MAX_STIFFNESS, frame_factors
    _, g = cv_chain(rng, 12)
    acc = (1e-7, 1e-7)
    f = frame_factors(g, 5, motion_factors="constant-velocity", cv_acc=acc)[0][1]
    dt = float(g.priors.timestamps[5] - g.priors.timestamps[4])
    floor = np.sqrt(np.linalg.eigvalsh(SIG_PRIOR)[0]) / MAX_STIFFNESS / dt
    assert np.allclose(f.noiseModel().sigmas(), floor)
    loose = frame_factors(g, 5, motion_factors="constant-velocity")[0][1]
    assert (loose.noiseModel().sigmas() > floor).all()         # the default is not limited
    BatchSmoother(BatchConfig(motion_factors="constant-velocity", cv_acc_rot=acc[0],
                              cv_acc_trans=acc[1])).run(g)     # solves


def test_constant_velocity_factors_respect_segments_and_time(rng):
    from hybridloc.backends.factors import frame_factors
    _, g = cv_chain(rng, 8)
    g.priors.segments = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    counts = [len(frame_factors(g, k, motion_factors="constant-velocity")[0]) for k in range(8)]
    assert counts == [1, 1, 2, 2, 1, 1, 2, 2]          # prior, plus a factor from frame 2 on
    assert len(frame_factors(g, 3, motion_factors="between")[0]) == 1
    g.priors.timestamps[5] = g.priors.timestamps[4]
    g.priors.segments[:] = 0
    with pytest.raises(InputError, match="timestamps must increase"):
        frame_factors(g, 5, motion_factors="constant-velocity")
    with pytest.raises(ConfigError, match="motion_factors must be one of"):
        ISAM2Config(motion_factors="imu").validate()
    with pytest.raises(ConfigError, match="must be > 0"):
        ISAM2Config(motion_factors="constant-velocity", cv_acc_rot=0.0).validate()


# ------------------------------------------------ the same model with velocity variables (wnoa)

def test_wnoa_factor_is_the_white_noise_on_acceleration_prior(rng):
    """gtsam's WnoaMotionFactorPose3 as frame_factors builds it, against the closed form of the
    constant-velocity Gaussian-process prior (Barfoot, State Estimation for Robotics, 11.3):
    e = [Log(x0^-1 x1) - dt v0, J^-1 v1 - v0] with Q = Qc [[dt^3/3, dt^2/2], [dt^2/2, dt]],
    Qc = diag(cv_acc^2); and its Jacobians against central differences: exact for the first
    block and for the velocities; for the poses in the second block gtsam approximates the
    derivative of J^-1 v1 (relative error 3e-6 at a frame's step of 0.07 rad and m, 2e-4 at
    0.3, 3% at 1.4: the second check shows that the first can fail)."""
    from hybridloc.backends.factors import V, frame_factors
    _, g = cv_chain(rng, 3, dt=0.13)
    acc = (0.4, 0.7)
    f = frame_factors(g, 1, motion_factors="wnoa", cv_acc=acc)[0][1]
    dt = 0.13
    Qc = np.diag([acc[0] ** 2] * 3 + [acc[1] ** 2] * 3)
    Q = np.block([[dt ** 3 / 3 * Qc, dt ** 2 / 2 * Qc], [dt ** 2 / 2 * Qc, dt * Qc]])

    def worst_relative(step_scale):
        x0 = gtsam.Pose3.Expmap(rng.normal(scale=0.5, size=6))
        step = step_scale * np.array([0.6, -0.8, 0.5, 0.3, 0.9, -0.4])
        x1 = x0.compose(gtsam.Pose3.Expmap(step))
        v0 = np.array([0.3, -0.2, 0.5, 1.0, -0.4, 0.2])
        v1 = np.array([-0.5, 0.4, 0.1, 0.8, 0.6, -1.0])
        vals = gtsam.Values()
        for key, val in ((X(0), x0), (X(1), x1), (V(0), v0), (V(1), v1)):
            vals.insert(key, val)
        xi = gtsam.Pose3.Logmap(x0.between(x1))
        e = np.r_[xi - dt * v0, gtsam.Pose3.LogmapDerivative(x0.between(x1)) @ v1 - v0]
        np.testing.assert_allclose(f.unwhitenedError(vals), e, atol=1e-12)
        assert f.error(vals) == pytest.approx(0.5 * e @ np.linalg.solve(Q, e), rel=1e-9)
        lin = f.linearize(vals)
        A, _ = lin.jacobian()
        H = np.linalg.solve(f.noiseModel().R(), A)            # unwhitened Jacobian
        worst = 0.0
        h = 1e-6
        for key, base in ((X(0), x0), (V(0), v0), (X(1), x1), (V(1), v1)):
            col = 6 * list(lin.keys()).index(key)
            for j in range(6):
                d = np.zeros(6)
                d[j] = h
                vp, vm = gtsam.Values(vals), gtsam.Values(vals)
                if isinstance(base, np.ndarray):
                    vp.update(key, base + d)
                    vm.update(key, base - d)
                else:
                    vp.update(key, base.retract(d))
                    vm.update(key, base.retract(-d))
                num = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * h)
                diff = np.abs(H[:, col + j] - num)
                assert diff[:6].max() < 1e-6 * max(1.0, np.abs(num).max())
                if isinstance(base, np.ndarray):
                    assert diff.max() < 1e-6 * max(1.0, np.abs(num).max())
                worst = max(worst, diff[6:].max() / np.abs(num[6:]).max())
        return worst

    assert worst_relative(0.05) < 1e-5
    assert worst_relative(1.0) > 1e-2


def test_wnoa_graph_is_the_zero_acceleration_graph_with_velocities(rng):
    """The same model, the same acceleration noise: gtsam's velocity-variable prior and the
    three-frame factor smooth the same priors to the same trajectory (up to the models'
    discretization: the three-frame factor equates mean velocities over a step, the GP prior
    the instantaneous ones), the window equals batch, and both beat the priors."""
    from hybridloc.backends.batch import BatchConfig
    gt, g = cv_chain(rng, 50)
    opts = dict(cv_acc_rot=0.05, cv_acc_trans=0.05)
    w = BatchSmoother(BatchConfig(motion_factors="wnoa", **opts)).run(g).streams["batch"]
    cv = BatchSmoother(BatchConfig(motion_factors="constant-velocity", **opts)).run(g)
    cv = cv.streams["batch"]
    err = lambda tr: np.linalg.norm(tr.t - gt.t, axis=1)  # noqa: E731
    assert err(w.trajectory).mean() < 0.5 * err(g.priors).mean()
    # per frame within a tenth of the priors' error of each other
    assert np.abs(err(w.trajectory) - err(cv.trajectory)).max() < 0.1 * err(g.priors).mean()
    r = SlidingWindowISAM2(ISAM2Config(lag_frames=100, relinearize_threshold=0.0,
                                       final_iterations=5, motion_factors="wnoa", **opts)).run(g)
    assert_same_as_batch(r.streams["isam2_smoothed"], w)
    # a short window marginalizes velocities with their frames and still solves
    short = SlidingWindowISAM2(ISAM2Config(lag_frames=5, motion_factors="wnoa", **opts)).run(g)
    assert err(short.streams["isam2_lagged"].trajectory).mean() < err(g.priors).mean()


def test_wnoa_factors_respect_segments_time_and_stiffness(rng):
    from hybridloc.backends.batch import BatchConfig
    from hybridloc.backends.factors import MAX_STIFFNESS, VELOCITY_PRIOR_SIGMAS, frame_factors
    _, g = cv_chain(rng, 8)
    g.priors.segments = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    fs = [frame_factors(g, k, motion_factors="wnoa")[0] for k in range(8)]
    kinds = [[type(f).__name__ for f in f_k] for f_k in fs]
    # a segment's first frame: its prior and a weak velocity prior; then the motion factor
    for k in (0, 4):
        assert kinds[k] == ["PriorFactorPose3", "PriorFactorVector"]
        assert np.allclose(fs[k][1].noiseModel().sigmas(), VELOCITY_PRIOR_SIGMAS[0])
    for k in (1, 2, 3, 5, 6, 7):
        assert kinds[k] == ["PriorFactorPose3", "WnoaMotionFactorPose3"]
    b = BatchSmoother(BatchConfig(motion_factors="wnoa")).run(g).streams["batch"]
    assert np.isfinite(b.covs).all()
    # accelerations near zero: the displacement a velocity change makes is kept above the
    # priors' std over MAX_STIFFNESS, as for the other motion factors (the system solves)
    acc = (1e-7, 1e-7)
    stiff = frame_factors(g, 2, motion_factors="wnoa", cv_acc=acc)[0][1]
    dt = float(g.priors.timestamps[2] - g.priors.timestamps[1])
    qc = np.linalg.eigvalsh(SIG_PRIOR)[0] / MAX_STIFFNESS ** 2 / dt ** 3
    Rm = stiff.noiseModel().R()                    # sqrt information of Q(dt) Qc
    Q = np.linalg.inv(Rm.T @ Rm)
    assert np.allclose(np.diag(Q)[6:], qc * dt)
    BatchSmoother(BatchConfig(motion_factors="wnoa", cv_acc_rot=acc[0],
                              cv_acc_trans=acc[1])).run(g)
    g.priors.timestamps[5] = g.priors.timestamps[4]
    g.priors.segments[:] = 0
    with pytest.raises(InputError, match="frame 5: timestamps must increase"):
        frame_factors(g, 5, motion_factors="wnoa")


def test_auto_backend_follows_the_motion_source():
    from hybridloc.app.config import BackendConfig, resolve_backend
    cv = resolve_backend(BackendConfig(), "constant-velocity")
    assert (cv.motion_factors, cv.priors, cv.robust) == ("constant-velocity", "update", "huber")
    for source, priors, robust in (("oracle", "measurement", "huber"),
                                   ("vo-rgbd", "measurement", "huber"),
                                   ("odometry.txt", "posterior", "none")):
        b = resolve_backend(BackendConfig(), source)
        assert (b.motion_factors, b.priors, b.robust) == ("between", priors, robust)
    kept = resolve_backend(BackendConfig(priors="posterior", robust="cauchy"), "constant-velocity")
    assert (kept.motion_factors, kept.priors, kept.robust) == \
        ("constant-velocity", "posterior", "cauchy")


def test_oracle_between_factors_state_the_oracle_accuracy(rng):
    """The filter samples the paper's noise; the between factor states ``factor_std``."""
    from hybridloc.backends.factors import frame_factors
    from hybridloc.frontends.pf.motion import OracleMotion, paper_cov_in_chart
    gt, g = chain(rng, 5)
    tight, paper = OracleMotion(gt, factor_std=3e-4), OracleMotion(gt)
    m, p = tight.motion(2), paper.motion(2)
    np.testing.assert_array_equal(m.cov, p.cov)
    np.testing.assert_allclose(m.cov, paper_cov_in_chart(m.paper, gt.R[2], 0.05, "std",
                                                         (1e-3, 1e-3)))
    assert p.factor_cov is None and p.between_cov is p.cov
    g.motions = [tight.motion(k) for k in range(5)]
    between = frame_factors(g, 2)[0][1]
    np.testing.assert_allclose(between.noiseModel().covariance(), np.eye(6) * 9e-8, rtol=1e-9)


@pytest.mark.parametrize("backend", ["batch", "isam2"])
def test_exact_oracle_chain_is_the_rigid_average_of_the_priors(rng, backend):
    """Closed form: with exact relative motion, exact rotations and isotropic translation noise,
    the optimum over frames 0..k is the ground truth shifted by the mean translation error of
    0..k. The fixed-lag smoother's causal estimate (window 5 of 60 frames) must reach it: what
    leaves the window is marginalized, not forgotten."""
    from hybridloc.backends.batch import BatchConfig
    from hybridloc.frontends.pf.motion import OracleMotion
    n = 60
    R = np.tile(np.eye(3), (n, 1, 1))
    t = np.c_[np.linspace(0, 3, n), np.sin(np.linspace(0, 2, n)), np.zeros(n)]
    gt = Trajectory(np.arange(n) / 30, R, t)
    e = rng.normal(scale=0.01, size=(n, 3))
    cov = np.diag([1e-4 ** 2] * 3 + [0.01 ** 2] * 3)
    oracle = OracleMotion(gt, factor_std=3e-5)
    g = GraphInput(Trajectory(gt.timestamps, R, t + e), np.tile(cov, (n, 1, 1)),
                   [oracle.motion(k) for k in range(n)])
    if backend == "batch":
        est = BatchSmoother(BatchConfig(covariances=False)).run(g).streams["batch"].trajectory
        np.testing.assert_allclose(est.t, t + e.mean(0), atol=2e-5)
    else:
        res = SlidingWindowISAM2(ISAM2Config(lag_frames=5, covariances=False)).run(g)
        causal = res.streams["isam2_causal"].trajectory
        running = np.cumsum(e, 0) / np.arange(1, n + 1)[:, None]
        np.testing.assert_allclose(causal.t, t + running, atol=2e-5)
    # the paper's noise as between factors lets the chain bend: far from the rigid average
    loose = GraphInput(g.priors, g.prior_covs, [OracleMotion(gt).motion(k) for k in range(n)])
    est = BatchSmoother(BatchConfig(covariances=False)).run(loose).streams["batch"].trajectory
    assert np.abs(est.t - (t + e.mean(0))).max() > 1e-3


def test_stiffness_limit_keeps_a_too_tight_chain_solvable(rng, monkeypatch):
    """Between factors 1e7 times tighter than the priors: gtsam calls the system indeterminate
    (the error names the frame and what to raise); the stiffness limit keeps it solvable, at
    the limit's own result."""
    from hybridloc.backends import factors
    from hybridloc.frontends.pf.motion import OracleMotion
    gt, g = chain(rng, 6)
    g.motions = [OracleMotion(gt, factor_std=1e-9).motion(k) for k in range(6)]
    cov = factors.stiffness_limited(g.motions[2].between_cov, g, 2)
    floor = np.linalg.eigvalsh(SIG_PRIOR)[0] / factors.MAX_STIFFNESS ** 2
    np.testing.assert_allclose(np.linalg.eigvalsh(cov), floor, rtol=1e-9)
    assert factors.stiffness_limited(SIG_MOTION, g, 2) is SIG_MOTION
    limited = SlidingWindowISAM2(ISAM2Config(lag_frames=3)).run(g).streams["isam2_causal"]
    at_floor = GraphInput(g.priors, g.prior_covs, [
        OracleMotion(gt, factor_std=float(np.sqrt(floor))).motion(k) for k in range(6)])
    same = SlidingWindowISAM2(ISAM2Config(lag_frames=3)).run(at_floor).streams["isam2_causal"]
    np.testing.assert_allclose(limited.trajectory.t, same.trajectory.t, atol=1e-9)
    monkeypatch.setattr(factors, "MAX_STIFFNESS", 1e9)
    with pytest.raises(BackendError, match=r"^frame \d+: iSAM2 could not solve: indeterminate "
                                           r"linear system near x\d+ .*--oracle-factor-std"):
        SlidingWindowISAM2(ISAM2Config(lag_frames=3)).run(g)
    with pytest.raises(BackendError, match="oracle-factor-std") as e:
        BatchSmoother().run(g)
    assert "\n" not in str(e.value)                  # one line on the command line


def _wnoa_path(rng, n: int, acc: np.ndarray, dt: np.ndarray) -> Trajectory:
    """A camera whose body velocity changes by N(0, acc^2 (dt_ab + dt_bc)/2) between
    consecutive steps (the zero-acceleration factor's own model), at frame intervals dt."""
    v = np.zeros((n - 1, 6))
    v[0] = [0.1, 0.0, 0.2, 0.3, 0.0, -0.1]
    for k in range(1, n - 1):
        v[k] = v[k - 1] + rng.normal(size=6) * acc * np.sqrt(0.5 * (dt[k - 1] + dt[k]))
    R, t = [np.eye(3)], [np.zeros(3)]
    for k in range(n - 1):
        dR, dtr = G.se3_exp(v[k] * dt[k])
        Rn, tn = G.compose(R[-1], t[-1], dR, dtr)
        R.append(Rn)
        t.append(tn)
    return Trajectory(np.r_[0.0, np.cumsum(dt)], np.array(R), np.array(t))


def test_measured_cv_acc_recovers_the_generating_accelerations(rng):
    """On the zero-acceleration factor's own model at irregular frame times the estimate
    returns the generating accelerations; invalid frames and a segment start with a jump are
    left out; too short a stream is refused."""
    from hybridloc.backends.factors import measured_cv_acc
    n, acc = 4000, np.array([0.5] * 3 + [0.2] * 3)
    tr = _wnoa_path(rng, n, acc, rng.uniform(0.03, 0.05, n - 1))
    tr.segments = np.r_[np.zeros(n // 2, int), np.ones(n - n // 2, int)]
    tr.t[n // 2:] += 50.0                       # a jump at the segment start: not a motion
    valid = np.ones(n, bool)
    valid[rng.choice(n, 200, replace=False)] = False
    tr.t[~valid] += rng.normal(scale=5.0, size=(200, 3))   # garbage where there is none
    rot, trans = measured_cv_acc(tr, valid)
    assert rot == pytest.approx(0.5, rel=0.06) and trans == pytest.approx(0.2, rel=0.06)
    with pytest.raises(InputError, match="at least 10"):
        measured_cv_acc(tr.subset(np.arange(8)))


def _continuous_path(rng, n: int, dt: float, q: np.ndarray, substeps: int = 10,
                     revert: float = 10.0) -> Trajectory:
    """Frames every ``dt`` s of a camera whose body velocity is a random walk of density
    ``q`` (per sqrt(s)), integrated on ``substeps`` per frame, with a slow pull back to rest
    (time constant ``revert`` s, so that it stays a hand-held camera's)."""
    h = dt / substeps
    v = np.zeros(6)
    R, t = np.eye(3), np.zeros(3)
    Rs, ts = [R], [t]
    for _ in range(n - 1):
        for _ in range(substeps):
            v = v - v * h / revert + rng.normal(size=6) * q * np.sqrt(h)
            dR, dtr = G.se3_exp(v * h)
            R, t = G.compose(R, t, dR, dtr)
        Rs.append(R)
        ts.append(t)
    return Trajectory(np.arange(n) * dt, np.array(Rs), np.array(ts))


def test_motion_cv_acc_takes_the_measurement_noise_out(rng):
    """A camera at 30 Hz whose velocity is a random walk of density q: every lag's normalized
    velocity change has the variance (2/3) q^2 (closed form of the second difference of
    integrated white noise), so both estimates give sqrt(2/3) q on the exact poses. Seen
    through measurements with independent per-frame errors (2 mrad, 5 mm) and a slow drift,
    the lag-1 estimate is the noise's (several times the motion) while the fit over lags
    still returns sqrt(2/3) q; noise alone gives no motion (0), and so does a translation
    whose noise (10 cm) outweighs its motion at every lag; too short a stream is refused."""
    from hybridloc.backends.factors import measured_cv_acc, motion_cv_acc
    n, q = 6000, np.array([0.3] * 3 + [0.2] * 3)
    tr = _continuous_path(rng, n, 1 / 30, q)
    expect = np.sqrt(2 / 3) * np.array([0.3, 0.2])
    assert measured_cv_acc(tr) == pytest.approx(expect, rel=0.08)
    assert motion_cv_acc(tr) == pytest.approx(expect, rel=0.1)
    drift = np.cumsum(rng.normal(scale=2e-4, size=(n, 6)), axis=0)   # a random walk
    e = rng.normal(size=(n, 6)) * ([2e-3] * 3 + [5e-3] * 3) + drift
    noisy = Trajectory(tr.timestamps, *G.retract(tr.R, tr.t, e))
    lag1 = measured_cv_acc(noisy)
    assert lag1[0] > 3 * expect[0] and lag1[1] > 10 * expect[1]
    assert motion_cv_acc(noisy) == pytest.approx(expect, rel=0.15)
    rest = Trajectory(tr.timestamps, *G.retract(np.repeat(np.eye(3)[None], n, 0),
                                                np.zeros((n, 3)), e))
    assert motion_cv_acc(rest) == (0.0, 0.0)
    coarse = Trajectory(tr.timestamps, *G.retract(tr.R, tr.t, e * np.r_[[1.0] * 3, [20.0] * 3]))
    rot, trans = motion_cv_acc(coarse)        # 10 cm per frame: more than a second's motion
    assert rot == pytest.approx(expect[0], rel=0.15) and trans == 0.0
    with pytest.raises(InputError, match="need 3"):
        motion_cv_acc(tr.subset(np.arange(12)))
