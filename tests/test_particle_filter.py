"""The particle filter: the paper's steps against per-particle references, gtsam and scipy;
the options beyond the paper; reproducibility; bad input; the paper's experiment."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy import stats as sst

from hybridloc.errors import ConfigError, InputError
from hybridloc.evaluation.metrics import paper_statistics
from hybridloc.events import EventKind, as_text, has
from hybridloc.frontends.pf.filter import ParticleFilter, PFConfig, preset, update_information
from hybridloc.frontends.pf.likelihood import paper_twist, relative_gaussian, relative_student_t
from hybridloc.frontends.pf.motion import (
    ConstantVelocityMotion,
    MotionInput,
    OracleMotion,
    apply_paper_motion,
    motion_from_poses,
    paper_noise_std,
)
from hybridloc.frontends.pf.resampling import RESAMPLERS, residual, systematic
from hybridloc.io.trajectory import Trajectory, read_npy
from hybridloc.lie import geometry as G


def cloud(rng, n, scale=0.3):
    return G.se3_exp(rng.normal(scale=scale, size=(n, 6)))


# ---------------------------------------------------------------------------- resampling

@pytest.mark.parametrize("name", ["systematic", "stratified", "multinomial", "residual"])
def test_resamplers_unbiased(name, rng):
    w = rng.random(50) ** 3
    w /= w.sum()
    counts = np.zeros(50)
    reps = 4000
    for _ in range(reps):
        idx = RESAMPLERS[name](w, 50, rng)
        assert idx.shape == (50,) and idx.min() >= 0 and idx.max() < 50
        counts += np.bincount(idx, minlength=50)
    # mean count equals n w; multinomial std per cell ~ sqrt(n w (1 - w) / reps)
    tol = 5 * np.sqrt(50 * w * (1 - w) / reps) + 1e-3
    assert np.all(np.abs(counts / reps - 50 * w) < tol)


def test_systematic_and_residual_counts_are_floor_or_ceil(rng):
    w = rng.random(30)
    w /= w.sum()
    for _ in range(100):
        c = np.bincount(systematic(w, 30, rng), minlength=30)
        assert np.all((c >= np.floor(30 * w) - 1e-9 - 1) & (c <= np.ceil(30 * w) + 1))
        assert np.all(np.bincount(residual(w, 30, rng), minlength=30) >= np.floor(30 * w))


def test_systematic_is_algorithm_2():
    """Algorithm 2 written as the paper's loop, against the vectorized scheme, same r."""
    w = np.array([0.1, 0.4, 0.05, 0.25, 0.2])
    n = 5
    r = np.random.default_rng(3).random() / n
    W, count, ref = np.cumsum(w), 0, []
    for j in range(n):
        u = r + j / n
        while u > W[count]:
            count += 1
        ref.append(count)
    assert systematic(w, n, np.random.default_rng(3)).tolist() == ref


# ----------------------------------------------------------------- motion and likelihood

def test_paper_motion_equals_per_particle_loop(rng):
    R, t = cloud(rng, 40)
    C = np.array([0.02, -0.01, 0.03, 0.01, -0.02, 0.015])
    R1, t1 = apply_paper_motion(R, t, C, np.random.default_rng(7))
    noise = np.random.default_rng(7).normal(size=(40, 6)) * 0.05 * np.abs(C)
    for i in range(40):
        c = C + noise[i]
        Rin = gtsam.Rot3.Ypr(c[5], c[4], c[3]).matrix()          # eq. (2)
        assert np.allclose(R1[i], R[i] @ Rin, atol=1e-12)       # eq. (3)
        assert np.allclose(t1[i], t[i] + c[:3], atol=1e-12)


def test_noise_readings():
    c = np.array([0.04, -0.09, 0, 1, 2, 3])
    assert np.allclose(paper_noise_std(c, 0.05, "std"), 0.05 * np.abs(c))
    assert np.allclose(paper_noise_std(c, 0.05, "variance") ** 2, 0.05 * np.abs(c))


def test_oracle_input_reproduces_ground_truth(rng):
    R, t = cloud(rng, 2, 1.0)
    m = motion_from_poses(R[0], t[0], R[1], t[1], np.eye(6))
    R1, t1 = apply_paper_motion(R[:1], t[:1], m.paper, rng, fraction=0.0)
    assert np.allclose(R1[0], R[1]) and np.allclose(t1[0], t[1])
    assert np.allclose(G.compose(R[0], t[0], m.R, m.t)[1], t[1])


def test_likelihoods_against_gtsam_and_scipy(rng):
    R, t = cloud(rng, 30)
    Rz, tz = cloud(rng, 1)
    Rz, tz = Rz[0], tz[0]
    A = rng.normal(size=(6, 6))
    cov = A @ A.T + 0.5 * np.eye(6)
    z = G.to_pose3(Rz, tz)
    e = np.array([G.to_pose3(R[i], t[i]).localCoordinates(z) for i in range(30)])
    ref_g = sst.multivariate_normal(np.zeros(6), cov).logpdf(e)
    ref_t = sst.multivariate_t(np.zeros(6), cov, df=3.0).logpdf(e)
    for mine, ref in ((relative_gaussian(R, t, Rz, tz, cov), ref_g),
                      (relative_student_t(R, t, Rz, tz, cov, dof=3.0), ref_t)):
        d = mine - ref                                   # equal up to a constant
        assert np.ptp(d) < 1e-9 and np.all(mine <= 0)
    tw = np.array([gtsam.Pose3.Logmap(G.to_pose3(R[i], t[i])) for i in range(30)])
    twz = gtsam.Pose3.Logmap(z)
    ref = sst.multivariate_normal(np.r_[twz[3:], twz[:3]], np.eye(6)).logpdf(
        np.c_[tw[:, 3:], tw[:, :3]])
    assert np.ptp(paper_twist(R, t, Rz, tz, np.eye(6)) - ref) < 1e-9


# --------------------------------------------------------------------------- the filter

def straight_line(n=30, step=0.05):
    xi = np.zeros((n, 6))
    xi[:, 3] = np.arange(n) * step
    xi[:, 0] = np.arange(n) * 0.02
    R = G.so3_exp(xi[:, :3])
    return Trajectory(np.arange(n, dtype=float), R, xi[:, 3:].copy())


def noisy(gt: Trajectory, rng, sigma=0.03):
    R, t = G.retract(gt.R, gt.t, rng.normal(scale=sigma, size=(len(gt), 6)))
    return Trajectory(gt.timestamps, R, t)


def test_same_seed_same_trajectory(rng):
    gt = straight_line()
    z = noisy(gt, rng)
    for name in ("paper", "default"):
        a = ParticleFilter(preset(name), seed=5).run(z, OracleMotion(gt)).trajectory
        b = ParticleFilter(preset(name), seed=5).run(z, OracleMotion(gt)).trajectory
        c = ParticleFilter(preset(name), seed=6).run(z, OracleMotion(gt)).trajectory
        assert np.array_equal(a.t, b.t) and np.array_equal(a.R, b.R)
        assert not np.array_equal(a.t, c.t)


def test_output_fields_and_pose3(rng):
    gt = straight_line(10)
    res = ParticleFilter(preset("default", n_particles=300), seed=0).run(noisy(gt, rng),
                                                                         OracleMotion(gt))
    e = res.estimates[-1]
    assert isinstance(e.pose3(), gtsam.Pose3)
    assert e.cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(e.cov) > 0)
    assert e.paper_mean.shape == (6,) and e.paper_cov.shape == (6, 6)
    assert 1 <= e.n_eff <= 300 and isinstance(e.resampled, (bool, np.bool_))
    assert res.covs.shape == (10, 6, 6) and res.motions[0] is None


def test_filter_beats_measurements_and_constant_velocity_runs(rng):
    gt = straight_line(40)
    z = noisy(gt, rng, 0.03)
    raw = paper_statistics(z, gt)["translation"]["mean"]
    pf = ParticleFilter(preset("default"), seed=1).run(z, OracleMotion(gt))
    assert paper_statistics(pf.trajectory, gt)["translation"]["mean"] < 0.6 * raw
    cv = ConstantVelocityMotion(np.diag([0.02 ** 2] * 3 + [0.03 ** 2] * 3))
    pf2 = ParticleFilter(preset("default"), seed=1).run(z, cv)
    assert paper_statistics(pf2.trajectory, gt)["translation"]["mean"] < raw


def test_underflow_is_recovered_never_nan(rng):
    gt = straight_line(12)
    z = noisy(gt, rng, 0.01)
    z.t[6] += 1000.0                                  # every likelihood is 0 in float64
    res = ParticleFilter(preset("default", likelihood="relative"), seed=0).run(z, OracleMotion(gt))
    assert as_text(res.estimates[6].events[:2]) == ["underflow", "reinit"]
    assert np.isfinite(res.trajectory.t).all() and np.isfinite(res.covs).all()
    # the heavy-tailed likelihood never underflows: the outlier barely moves the weights
    res = ParticleFilter(preset("default"), seed=0).run(z, OracleMotion(gt))
    assert not res.estimates[6].events
    assert np.linalg.norm(res.trajectory.t[6] - gt.t[6]) < 0.05
    res = ParticleFilter(preset("paper"), seed=0).run(z, OracleMotion(gt))
    assert as_text(res.estimates[6].events) == ["underflow"]   # paper: update skipped, predict only
    assert np.isfinite(res.trajectory.t).all()
    assert np.linalg.norm(res.trajectory.t[6] - gt.t[6]) < 0.5


def test_student_t_downweights_outlier_more_than_gaussian(rng):
    gt = straight_line(20)
    z = noisy(gt, rng, 0.01)
    z.t[10] += 0.5
    err = {}
    for lik in ("relative", "student-t"):
        cfg = preset("default", likelihood=lik)
        res = ParticleFilter(cfg, seed=0).run(z, OracleMotion(gt))
        err[lik] = np.linalg.norm(res.trajectory.t[10] - gt.t[10])
    assert err["student-t"] < 0.5 * err["relative"]


def test_kidnapped_recovery_with_augmented_mcl(rng):
    gt = straight_line(40)
    z = noisy(gt, rng, 0.01)
    # the camera is carried 1.5 m away at frame 20 and the motion input does not know it
    jump = np.array([0.0, 1.5, 0.0])
    z.t[20:] += jump
    truth = Trajectory(gt.timestamps, gt.R, gt.t.copy())
    truth.t[20:] += jump
    final = {}
    for mcl in (False, True):
        cfg = preset("default", augmented_mcl=mcl)
        res = ParticleFilter(cfg, seed=0).run(z, OracleMotion(gt))
        final[mcl] = np.linalg.norm(res.trajectory.t[-5:] - truth.t[-5:], axis=1).max()
        if mcl:
            assert any(e.kind is EventKind.INJECT and e.count > 0
                       for ev in res.events().values() for e in ev)
    assert final[True] < 0.1 < 1.0 < final[False]


def test_missing_measurement_predicts_only(rng):
    gt = straight_line(10)
    z = noisy(gt, rng, 0.01)
    valid = np.ones(10, bool)
    valid[5] = False
    res = ParticleFilter(preset("default"), seed=0).run(z, OracleMotion(gt), valid=valid)
    assert has(res.estimates[5].events, EventKind.NO_MEASUREMENT)
    assert np.linalg.norm(res.trajectory.t[5] - gt.t[5]) < 0.1


@pytest.mark.parametrize("n", [10, 100_000])
def test_particle_counts(n, rng):
    gt = straight_line(4)
    res = ParticleFilter(preset("default", n_particles=n), seed=0).run(noisy(gt, rng),
                                                                       OracleMotion(gt))
    assert np.isfinite(res.trajectory.t).all()


def test_bad_input(rng):
    for n in (0, -5):
        with pytest.raises(ConfigError, match="n_particles"):
            PFConfig(n_particles=n).validate()
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("nope")
    pf = ParticleFilter(preset("default"), seed=0)
    pf.step((np.eye(3), np.zeros(3)), None)
    with pytest.raises(InputError, match="frame 1: measurement has NaN"):
        pf.step((np.eye(3), np.array([np.nan, 0, 0])), None)
    with pytest.raises(InputError, match="not orthonormal"):
        pf.step((2 * np.eye(3), np.zeros(3)), None)
    bad = np.eye(6)
    bad[0, 0] = -1
    with pytest.raises(InputError, match="positive definite"):
        pf.step((np.eye(3), np.zeros(3)), None, cov=bad)
    with pytest.raises(InputError, match="symmetric"):
        pf.step((np.eye(3), np.zeros(3)), None, cov=np.eye(6) + np.triu(np.ones((6, 6)), 1))


# ------------------------------------------------------------------- the paper's experiment

def test_paper_preset_lands_in_papers_range_and_default_beats_best_run(floor_dir):
    gt = read_npy(floor_dir / "groundtruth.npy")
    z = read_npy(floor_dir / "fused.npy")
    paper = [paper_statistics(ParticleFilter(preset("paper"), seed=s).run(z, OracleMotion(gt))
                              .trajectory, gt) for s in range(10)]
    tmean = np.array([p["translation"]["mean"] for p in paper])
    rmean = np.array([p["rotation"]["mean"] for p in paper])
    # the paper: PF mean translation 0.025..0.113 m, chordal 0.137..0.397 over its 10 runs
    assert 0.025 <= np.median(tmean) <= 0.113 and 0.137 <= np.median(rmean) <= 0.397
    assert np.mean((tmean >= 0.025) & (tmean <= 0.113)) >= 0.9
    for s in range(3):
        st = paper_statistics(ParticleFilter(preset("default"), seed=s).run(
            z, OracleMotion(gt)).trajectory, gt)
        assert st["translation"]["mean"] < 0.025 and st["rotation"]["mean"] < 0.137


def chained(steps) -> list:
    """Poses ``(R, t)`` from the identity by the body steps ``Exp(steps[j])`` in turn."""
    R, t = [np.eye(3)], [np.zeros(3)]
    for xi in steps:
        R1, t1 = G.compose(R[-1], t[-1], *G.se3_exp(xi))
        R.append(R1)
        t.append(t1)
    return list(zip(R, t))


def test_constant_velocity_is_exact_on_a_constant_twist_path():
    xi = np.array([0.01, -0.02, 0.03, 0.1, 0.0, 0.05])
    h = chained([xi] * 8)
    for window in (1, 3, 5):
        m = ConstantVelocityMotion(np.eye(6) * 1e-4, window=window).motion(8, h)
        assert np.allclose(G.se3_log(m.R, m.t), xi, atol=1e-12)
        a = ConstantVelocityMotion(np.eye(6) * 1e-4, window, adaptive=True).motion(8, h)
        np.testing.assert_allclose(a.cov, np.eye(6) * 1e-4, atol=1e-15)   # no spread: base


def constant_twist_path(v, stamps):
    """Poses ``Exp(v t)`` at the given times (a constant body velocity ``v``, per second)."""
    return [G.se3_exp(v * s) for s in stamps]


def test_constant_velocity_carries_the_velocity_over_each_frame_s_interval():
    """Frames at uneven times (a relocalizer that dropped some): the prediction into frame k is
    ``Exp(v dt_k)`` for the path's constant velocity ``v`` (closed form), its covariance
    ``cov dt_k / interval``; counting frames instead predicts the window's mean step again."""
    v = np.array([0.1, -0.2, 0.3, 1.0, 0.0, 0.5])
    stamps = np.array([0.0, 0.1, 0.3, 0.35, 0.65, 0.75, 1.15])
    poses = constant_twist_path(v, stamps)
    base = np.eye(6) * 1e-4
    for window in (1, 3, 5):
        for adaptive in (False, True):
            cv = ConstantVelocityMotion(base, window, adaptive=adaptive, interval=0.1)
            m = cv.motion(6, poses[:6], stamps)
            np.testing.assert_allclose(G.se3_log(m.R, m.t), v * 0.4, atol=1e-12)
            np.testing.assert_allclose(m.cov, base * 4.0, atol=1e-15)   # no spread: base
            frames = cv.motion(6, poses[:6])                   # no times: the mean step again
            mean_step = np.diff(stamps[:6])[-window:].mean()
            np.testing.assert_allclose(G.se3_log(frames.R, frames.t), v * mean_step, atol=1e-12)
            if not adaptive:               # (adaptive: the uneven steps look like a spread)
                np.testing.assert_allclose(frames.cov, base)
    # the identity before two estimates exist, its covariance over the interval as well
    first = ConstantVelocityMotion(base, interval=0.1).motion(1, poses[:1], stamps[:2])
    np.testing.assert_allclose(first.t, 0.0)
    np.testing.assert_allclose(first.cov, base)


def test_constant_velocity_on_even_times_is_the_one_by_frames(rng):
    """At the interval its covariance is stated for, the timed source is the frame-counting
    one, adaptive spread included (to rounding)."""
    h = chained(rng.normal(scale=0.02, size=(6, 6)) + [0.01, 0, 0, 0.1, 0, 0])
    stamps = 5.0 + 0.25 * np.arange(len(h) + 1)
    for window in (1, 4):
        for adaptive in (False, True):
            cv = ConstantVelocityMotion(np.eye(6) * 1e-4, window, adaptive=adaptive,
                                        interval=0.25)
            a, b = cv.motion(7, h, stamps), cv.motion(7, h)
            np.testing.assert_allclose(a.R, b.R, atol=1e-12)
            np.testing.assert_allclose(a.t, b.t, atol=1e-12)
            np.testing.assert_allclose(a.cov, b.cov, rtol=1e-9, atol=1e-18)


def test_adaptive_constant_velocity_spread_is_of_the_velocities():
    """Uneven steps of one constant velocity have no spread once divided by their intervals;
    the spread of velocities that differ is carried over frame k's interval, ``dt_k^2``
    (computed here with numpy's np.cov)."""
    v = np.array([0.1, -0.2, 0.3, 1.0, 0.0, 0.5])
    stamps = np.array([0.0, 0.1, 0.3, 0.35, 0.65, 0.75])
    base = np.eye(6) * 1e-4
    cv = ConstantVelocityMotion(base, window=4, adaptive=True, interval=0.1)
    m = cv.motion(5, constant_twist_path(v, stamps)[:5], stamps)
    np.testing.assert_allclose(m.cov, base, atol=1e-15)
    vel = np.array([v, 2 * v, 0.5 * v, -v])
    m = cv.motion(5, chained(vel * np.diff(stamps[:5])[:, None]), stamps)
    np.testing.assert_allclose(m.cov, base + 1.25 * 0.1 ** 2 * np.cov(vel.T), rtol=1e-9,
                               atol=1e-15)
    np.testing.assert_allclose(G.se3_log(m.R, m.t), vel.mean(0) * 0.1, atol=1e-12)


def test_constant_velocity_refuses_times_that_do_not_increase():
    poses = constant_twist_path(np.full(6, 0.1), [0.0, 0.1, 0.2])
    with pytest.raises(InputError, match="increase") as e:
        ConstantVelocityMotion(np.eye(6), interval=0.1).motion(3, poses, [0.0, 0.1, 0.2, 0.2])
    assert e.value.frame == 3


class TimesSpy:
    """A motion source that records what the filter gives it (and can hide the times)."""

    name = "spy"

    def __init__(self, inner, hide_times=False):
        self.inner, self.hide, self.calls = inner, hide_times, []

    def motion(self, k, history=(), stamps=()):
        self.calls.append((k, len(history), list(stamps)))
        return self.inner.motion(k, history, () if self.hide else stamps)


def test_the_filter_gives_the_motion_source_its_frames_times(rng):
    """The tracker hands the source the times of the history's frames and frame k's (frames
    without a measurement too), the history restarting at a new segment; on frames at uneven
    times the timed constant-velocity input is nearer the true motion than the frame-counting
    one."""
    v = np.array([0.02, 0.0, 0.01, 0.5, 0.1, 0.0])
    stamps = np.cumsum(rng.choice([0.1, 0.2, 0.3], size=40))
    poses = constant_twist_path(v, stamps)
    seg = (np.arange(40) >= 25).astype(int)
    gt = Trajectory(stamps, np.array([p[0] for p in poses]), np.array([p[1] for p in poses]),
                    segments=seg)
    z = noisy(gt, rng, 1e-3)
    z.segments = seg
    valid = np.ones(40, bool)
    valid[[5, 6, 30]] = False                                     # predict only there
    dt = np.diff(stamps)
    uneven = [k for k in range(3, 40) if k not in (5, 6, 7, 8, 25, 26, 27, 30, 31, 32)
              and abs(dt[k - 1] / dt[k - 2] - 1) > 0.3]              # dt_k unlike dt_k-1
    errors = []
    for hide in (False, True):
        spy = TimesSpy(ConstantVelocityMotion(np.eye(6) * 0.03 ** 2, interval=0.1), hide)
        res = ParticleFilter(preset("default"), seed=0).run(z, spy, covs=[np.eye(6) * 1e-6] * 40,
                                                            valid=valid)
        if not hide:
            for k, n, given in spy.calls:
                start = 0 if k < 25 else 25
                assert n == k - start
                np.testing.assert_array_equal(given, stamps[start:k + 1])
            assert 25 not in [c[0] for c in spy.calls]          # no motion into a new segment
        err = [np.linalg.norm(res.motions[k].t - G.between(gt.R[k - 1], gt.t[k - 1], gt.R[k],
                                                            gt.t[k])[1])
               for k in uneven]
        errors.append(np.mean(err))
    assert errors[0] < 0.5 * errors[1]


def test_adaptive_constant_velocity_covariance_is_the_window_spread(rng):
    """Covariance matching: base covariance + (1 + 1/n) x the sample covariance of the n
    relative motions of the window, computed here independently with numpy's np.cov."""
    steps = rng.normal(scale=0.02, size=(5, 6)) + [0.01, 0, 0, 0.1, 0, 0]
    h = chained(steps)
    base = np.eye(6) * 1e-4
    m = ConstantVelocityMotion(base, window=5, adaptive=True).motion(5, h)
    np.testing.assert_allclose(m.cov, base + 1.2 * np.cov(steps.T), rtol=1e-9, atol=1e-15)
    short = ConstantVelocityMotion(base, window=5, adaptive=True).motion(2, h[:3])
    np.testing.assert_allclose(short.cov, base)        # two motions: too few for a spread


def test_recovery_after_consecutive_gated_measurements(rng):
    gt = straight_line(40)
    z = noisy(gt, rng, 0.01)
    jump = np.array([0.0, 1.5, 0.0])
    z.t[20:] += jump
    truth_t = gt.t.copy()
    truth_t[20:] += jump
    res = ParticleFilter(preset("default", recover_after=3), seed=0).run(z, OracleMotion(gt))
    k = next(k for k, ev in res.events().items() if has(ev, EventKind.RECOVER))
    assert 22 <= k <= 24                                       # after 3 gated frames
    assert np.linalg.norm(res.trajectory.t[-5:] - truth_t[-5:], axis=1).max() < 0.1
    # a 2-frame burst of outliers does not trigger it
    z2 = noisy(gt, rng, 0.01)
    z2.t[15:17] += jump
    res2 = ParticleFilter(preset("default", recover_after=3), seed=0).run(z2, OracleMotion(gt))
    assert not any(has(ev, EventKind.RECOVER) for ev in res2.events().values())
    assert np.linalg.norm(res2.trajectory.t[15:17] - gt.t[15:17], axis=1).max() < 0.1


def test_recovery_gate_follows_the_motion(rng):
    """A camera that moves 20 cm per frame, measured to 5 mm: the measurements agree with the
    filter's estimate moved by the motion, so the recovery gate never trips, with either
    proposal. (Against the last estimate alone every frame would be a 40-sigma miss.)"""
    gt = straight_line(40, step=0.2)
    z = noisy(gt, rng, 0.005)
    covs = np.repeat(np.eye(6)[None] * 0.005 ** 2, len(gt), 0)
    for proposal in ("optimal", "prior"):
        cfg = preset("cnn", proposal=proposal, n_particles=2000)
        res = ParticleFilter(cfg, seed=0).run(z, OracleMotion(gt), covs)
        assert not any(has(ev, EventKind.RECOVER) for ev in res.events().values()), proposal
        assert np.median(np.linalg.norm(res.trajectory.t - gt.t, axis=1)) < 0.01


def test_frames_before_the_first_measurement_take_the_first_estimate(rng):
    gt = straight_line(10)
    z = noisy(gt, rng, 0.01)
    valid = np.ones(10, bool)
    valid[:2] = False
    res = ParticleFilter(preset("default"), seed=0).run(z, OracleMotion(gt), valid=valid)
    assert as_text(res.estimates[0].events) == ["before-first-measurement"]
    assert np.array_equal(res.trajectory.t[0], res.trajectory.t[2])
    with pytest.raises(InputError, match="no measurement at all"):
        ParticleFilter(preset("default"), seed=0).run(z, OracleMotion(gt),
                                                      valid=np.zeros(10, bool))


def test_progressive_correction_beats_plain_update_on_a_sharp_measurement(rng):
    """A cloud 10 cm / 0.1 rad wide and a measurement with 2 mm / 2 mrad standard deviation:
    the plain update collapses onto the least-bad particle; progressive correction reaches the
    measurement much more closely, with a larger n_eff."""
    sharp = np.diag([0.002 ** 2] * 6)
    err, neff = {}, {}
    for pe in (0.0, 0.5):
        e_all, n_all = [], []
        for seed in range(5):
            pf = ParticleFilter(preset("default", progressive_ess=pe, n_particles=500), seed=seed)
            pf.rng = np.random.default_rng(seed)
            xi = pf.rng.normal(scale=0.1, size=(500, 6))
            pf.set_particles(*G.se3_exp(xi))
            n, _ = pf.update(np.eye(3), np.zeros(3), sharp)
            R, t, *_ = pf.estimate()
            e_all.append(np.linalg.norm(G.se3_log(R, t)))
            n_all.append(n)
        err[pe], neff[pe] = np.mean(e_all), np.mean(n_all)
    assert err[0.5] < 0.5 * err[0.0]
    assert neff[0.5] > 5 * neff[0.0]


def gtsam_posterior(x0, P0, U, Q, z, S):
    """Marginal of x1 in the graph prior(x0; P0), between(x0, x1; U, Q), prior(x1; z, S)."""
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    p = lambda x: G.to_pose3(*x)  # noqa: E731
    g.add(gtsam.PriorFactorPose3(0, p(x0), gtsam.noiseModel.Gaussian.Covariance(P0)))
    g.add(gtsam.BetweenFactorPose3(0, 1, p(U), gtsam.noiseModel.Gaussian.Covariance(Q)))
    g.add(gtsam.PriorFactorPose3(1, p(z), gtsam.noiseModel.Gaussian.Covariance(S)))
    v.insert(0, p(x0))
    v.insert(1, p(x0).compose(p(U)))
    est = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    return G.from_pose3(est.atPose3(1)), gtsam.Marginals(g, est).marginalCovariance(1)


@pytest.mark.parametrize("likelihood", ["relative", "student-t"])
def test_optimal_proposal_reaches_the_gtsam_posterior(likelihood, rng):
    """One step from a Gaussian cloud: the optimal proposal's weighted mean and covariance equal
    the Gaussian posterior that gtsam computes for prior + between + measurement (Student-t
    with 30 dof is nearly Gaussian), with far more effective particles than the bootstrap update
    on the same sharp measurement (measured: about 16000 against 6 of 40000)."""
    n = 40000
    P0 = np.diag([0.02, 0.03, 0.02, 0.04, 0.03, 0.05]) ** 2
    Q = np.diag([0.04, 0.03, 0.05, 0.06, 0.05, 0.04]) ** 2
    S = np.diag([0.01, 0.012, 0.008, 0.015, 0.01, 0.012]) ** 2
    x0 = G.se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 0.5]))
    U = G.se3_exp(np.array([0.05, 0.02, -0.03, 0.2, 0.1, 0.0]))
    z = G.retract(*G.compose(*x0, *U), np.array([0.03, -0.02, 0.02, 0.05, -0.04, 0.03]))
    (Rg, tg), Pg = gtsam_posterior(x0, P0, U, Q, z, S)
    motion = MotionInput(U[0], U[1], np.zeros(6), Q)
    res = {}
    for proposal in ("optimal", "prior"):
        cfg = preset("default", n_particles=n, likelihood=likelihood, proposal=proposal,
                     student_dof=30.0, roughening=0.0)
        pf = ParticleFilter(cfg, seed=1)
        pf.set_particles(*G.retract(*x0, rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0).T))
        pf._last = (x0[0], x0[1], P0)
        est = pf.step(z, motion, S)
        res[proposal] = est
        assert not has(est.events, EventKind.PRIOR_PROPOSAL)
    e = res["optimal"]
    d = G.local_coordinates(Rg, tg, e.R, e.t)
    assert d @ np.linalg.solve(Pg, d) < 0.01                     # a tenth of a sigma
    assert np.linalg.norm(e.cov - Pg) / np.linalg.norm(Pg) < 0.06
    assert res["optimal"].n_eff > 20 * res["prior"].n_eff


def test_optimal_proposal_falls_back_for_an_outlier(rng):
    cfg = preset("default", n_particles=2000, proposal="optimal")
    pf = ParticleFilter(cfg, seed=0)
    Q = np.diag([0.01] * 6) ** 2
    first = pf.step((np.eye(3), np.zeros(3)), None, np.diag([0.01] * 6) ** 2)
    motion = MotionInput(np.eye(3), np.array([0.05, 0, 0]), np.zeros(6), Q)
    far = pf.step((np.eye(3), np.array([1.5, 0, 0])), motion, np.diag([0.01] * 6) ** 2)
    assert has(far.events, EventKind.PRIOR_PROPOSAL)
    assert np.linalg.norm(far.t - first.t) < 0.3                 # the outlier did not pull it
    with pytest.raises(ConfigError, match="optimal"):
        preset("paper", proposal="optimal")


def test_update_information_inverts_the_fusion(rng):
    """Fusing the prediction N(m, C) with the equivalent measurement N(d, L^-1) in information
    form gives back the posterior N(0, P) (closed form); a direction the update did not inform
    gets no information and no offset."""
    A = rng.normal(size=(6, 6))
    C = A @ A.T + 0.1 * np.eye(6)
    S = np.diag(rng.uniform(0.01, 0.1, 6))
    P = np.linalg.inv(np.linalg.inv(C) + np.linalg.inv(S))
    m = rng.normal(size=6) * 0.1
    d, Sd = update_information(P, C, m)
    np.testing.assert_allclose(Sd, S, rtol=1e-8, atol=1e-12)
    info = np.linalg.inv(C) + np.linalg.inv(Sd)
    mean = np.linalg.solve(info, np.linalg.solve(C, m) + np.linalg.solve(Sd, d))
    np.testing.assert_allclose(mean, 0, atol=1e-10)
    d0, S0 = update_information(C, C, np.zeros(6))   # the update added nothing
    np.testing.assert_allclose(d0, 0, atol=1e-12)
    np.testing.assert_allclose(S0, C * 1e6, rtol=1e-6)
    # a weak update (gain 0.1 everywhere) that moved the mean by one prediction sigma per
    # direction: an equivalent measurement sqrt(60) sigmas away, i.e. sampling noise
    L = np.linalg.cholesky(C)
    weak10 = np.linalg.inv(1.1 * np.linalg.inv(C))
    assert update_information(weak10, C, L @ np.ones(6)) is None
    assert update_information(weak10, C, L @ np.full(6, 0.1)) is not None
    weak = np.linalg.inv(1.01 * np.linalg.inv(C))   # a gain of 0.01 < MIN_UPDATE_GAIN
    np.testing.assert_allclose(update_information(weak, C, np.zeros(6))[1], C * 1e6, rtol=1e-6)


def test_update_priors_give_the_measurement_back_for_a_sharp_update(rng):
    """Optimal proposal, Gaussian likelihood, a vague prediction: the update's equivalent
    measurement is the measurement itself with its covariance (to sampling error)."""
    n = 40000
    cfg = preset("default", n_particles=n, likelihood="relative", proposal="optimal",
                 roughening=0.0)
    pf = ParticleFilter(cfg, seed=2, report_updates=True)
    P0 = np.diag([0.05] * 3 + [0.08] * 3) ** 2
    pf.set_particles(*G.retract(np.eye(3), np.zeros(3), rng.normal(size=(n, 6)) @ np.sqrt(P0)))
    pf._last = (np.eye(3), np.zeros(3), P0)
    Q = np.diag([0.03] * 3 + [0.05] * 3) ** 2
    S = np.diag([0.01] * 3 + [0.02] * 3) ** 2
    z = G.se3_exp(np.array([0.02, -0.01, 0.03, 0.11, 0.04, -0.02]))
    est = pf.step(z, MotionInput(np.eye(3), np.array([0.1, 0.0, 0.0]), np.zeros(6), Q), S)
    Rz, tz, Sz = est.update
    e = G.local_coordinates(*z, Rz, tz)
    assert e @ np.linalg.solve(S, e) < 0.05
    assert np.linalg.norm(Sz - S) / np.linalg.norm(S) < 0.1


@pytest.mark.parametrize("spread", [0.01, 0.2])
def test_karcher_estimate_is_the_converged_mean(spread, rng):
    """The filter's Karcher estimate (stopping at KARCHER_TOL) equals the weighted Karcher
    mean iterated to machine precision, for a filter-sized cloud and a wide one, and its
    covariance is the chart covariance about that mean (hybridloc.lie.means), to the last
    step's size relative (it is summed in the pass that gave that step)."""
    from hybridloc.frontends.pf.filter import KARCHER_TOL
    from hybridloc.lie import means
    n = 5000
    mu = G.se3_exp(np.array([0.4, -0.2, 1.1, 1.0, -2.0, 0.5]))
    R, t = G.retract(mu[0], mu[1], rng.normal(scale=spread, size=(n, 6)))
    logw = rng.normal(size=n)
    pf = ParticleFilter(preset("default", n_particles=n), seed=0)
    pf.set_particles(np.ascontiguousarray(R), t, logw)
    Re, te, cov, _, _ = pf.estimate()
    w = np.exp(logw - logw.max())
    w /= w.sum()
    Rm, tm, P = means.karcher_mean(R, t, w, iterations=100, tol=1e-15)
    # within the next step of the fixed point: a step times the contraction (about the
    # cloud's variance per axis)
    bound = max(1e-11, 10 * spread ** 2 * KARCHER_TOL)
    np.testing.assert_allclose(G.local_coordinates(Rm, tm, Re, te), 0, atol=bound)
    np.testing.assert_allclose(cov, P, atol=10 * KARCHER_TOL * np.abs(P).max())


def test_normalized_weights_have_no_subnormals(rng):
    """A weight below the smallest normal float becomes zero (subnormal operands slow every
    sum over the particles); every other weight, the sum and n_eff are those of the plain
    formula, bit for bit."""
    from hybridloc.frontends.pf.weights import Weights

    log = rng.uniform(-760, 0, 5000)
    log[0] = 0.0
    plain = np.exp(log - log.max())
    plain /= plain.sum()
    assert ((plain > 0) & (plain < np.finfo(float).tiny)).any()      # the case exists
    w = Weights(log).w
    normal = plain >= np.finfo(float).tiny
    np.testing.assert_array_equal(w[normal], plain[normal])
    assert (w[~normal] == 0).all()
    assert w.sum() == plain.sum()
    assert Weights(log).n_eff == 1.0 / (plain * plain).sum()
