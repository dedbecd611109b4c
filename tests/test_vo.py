"""RGB-D visual odometry: its covariance against a Monte Carlo of the same fit, its accuracy on
rendered frames against their exact ground truth, its calibration, its failures and bad input,
and --motion vo through the command line."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import live_and_offline_image_run

from hybridloc.cli.main import main
from hybridloc.errors import InputError
from hybridloc.frontends.pf.motion import ConstantVelocityMotion
from hybridloc.frontends.vo.motion import VisualOdometryMotion
from hybridloc.frontends.vo.rgbd import (
    DEPTH_NOISE,
    RGBDOdometry,
    VOConfig,
    VOResult,
    calibrate_floor,
    calibration_from_pairs,
    failed_result,
    fit_covariance,
    iter_counts_arg,
)
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.lie import geometry as G
from hybridloc.simulation.synth import SynthConfig, synthesize


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("vo")
    synthesize(out, SynthConfig(frames=40, seed=2), progress=False)
    return out


def test_fit_covariance_matches_a_monte_carlo_of_the_fit(rng):
    """Points back-projected with depth noise (DEPTH_NOISE z^2) and seen with 1 px noise: the
    spread of the refined pose over 400 noise draws equals fit_covariance (trace within 20%)."""
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    n = 150
    uv0 = rng.uniform([10, 10], [310, 230], (n, 2))
    z = rng.uniform(1.0, 3.0, n)
    X = np.c_[(uv0 - K[:2, 2]) / K[0, 0] * z[:, None], z]
    R, t = G.se3_exp(np.array([0.02, -0.03, 0.01, 0.05, 0.01, -0.02]))
    Pk = (X - t) @ R
    uv_true = Pk[:, :2] / Pk[:, 2:] * 300.0 + K[:2, 2]
    errs, covs = [], []
    for _ in range(400):
        Xn = X * (1 + rng.normal(0, DEPTH_NOISE * z, n) / z)[:, None]    # noise along the ray
        uv = uv_true + rng.normal(0, 1.0, (n, 2))
        Rk0, tk0 = R.T, -R.T @ t
        rvec, tvec = cv2.solvePnPRefineLM(Xn, uv, K, None, cv2.Rodrigues(Rk0)[0],
                                          tk0.reshape(3, 1))
        Rk = cv2.Rodrigues(rvec)[0]
        Re, te = Rk.T, -Rk.T @ tvec[:, 0]
        errs.append(G.local_coordinates(R, t, Re, te))
        covs.append(fit_covariance(K, Xn, uv, Re, te))
    emp = np.cov(np.array(errs).T)
    pred = np.mean(covs, axis=0)
    assert np.trace(pred) == pytest.approx(np.trace(emp), rel=0.2)
    e = np.array(errs)
    nees = np.mean([x @ np.linalg.solve(pred, x) for x in e])
    assert 4.5 < nees < 7.5                               # 6 for a consistent covariance


def test_fit_covariance_jacobians_against_central_differences(rng):
    """The closed-form Jacobians of fit_covariance against central differences of gtsam's
    retraction (x * Exp(d)) and of a step along each viewing ray, assembled by the dense
    formula: the same covariance to 1e-8, for any rotation and intrinsics."""
    def project(K, Xw, R, t):
        P = (Xw - t) @ R
        return P[:, :2] / P[:, 2:] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]

    for trial in range(3):
        K = np.array([[300.0 + 40 * trial, 0, 160], [0, 310.0, 120], [0, 0, 1]])
        n = 200
        uv0 = rng.uniform([10, 10], [310, 230], (n, 2))
        z = rng.uniform(0.8, 4.0, n)
        X = np.c_[(uv0 - K[:2, 2]) / K[0, 0] * z[:, None], z]
        R, t = G.se3_exp(rng.normal(0, [0.3, 0.3, 0.3, 0.1, 0.1, 0.1]))
        uv = project(K, X, R, t) + rng.normal(0, 0.7, (n, 2))
        J = np.empty((n, 2, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = 1e-6
            J[:, :, i] = (project(K, X, *G.retract(R, t, d))
                          - project(K, X, *G.retract(R, t, -d))) / 2e-6
        r0 = project(K, X, R, t) - uv
        sigma2 = max(float((r0 ** 2).sum()) / (2 * n - 6), 0.25)
        ray = X / X[:, 2:]
        Jz = (project(K, X + 1e-4 * ray, R, t) - project(K, X - 1e-4 * ray, R, t)) / 2e-4
        C = sigma2 * np.eye(2) + ((DEPTH_NOISE * z ** 2) ** 2)[:, None, None] \
            * Jz[:, :, None] * Jz[:, None, :]
        info = np.einsum("nai,nab,nbj->ij", J, np.linalg.inv(C), J)
        ref = np.linalg.inv(info)
        got = fit_covariance(K, X, uv, R, t)
        assert np.abs(got - ref).max() < 1e-8 * np.abs(ref).max()


def test_rendered_odometry_against_exact_ground_truth(rendered):
    ds = read_tum_rgbd(rendered / "query")
    gt = ds.poses()
    vo = RGBDOdometry(ds.camera)
    et, step, nees = [], [], []
    for k in range(len(ds)):
        r = vo.step(ds.gray(k), ds.depth(k))
        if r is None:
            assert k == 0
            continue
        assert r.ok, r.reason
        Rg, tg = G.between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        et.append(np.linalg.norm(r.t - tg))
        step.append(np.linalg.norm(tg))
        e = G.local_coordinates(r.R, r.t, Rg, tg)
        nees.append(e @ np.linalg.solve(r.cov, e))
    # this short sequence moves about 8 cm per frame: the error is a small fraction of it
    assert np.median(et) < 0.1 * np.median(step) and np.percentile(et, 90) < 0.25 * np.median(step)
    assert 1.0 < np.mean(nees) < 12.0


def test_klt_poses_are_kept_only_where_the_dense_search_confirms_them(rendered, monkeypatch):
    """With tracker = "klt" (the default) every pair is either a KLT pose that the dense search
    (run here directly on the same pair) confirms within klt_confirm_gate under twice the stated
    covariance, or exactly tracker = "sift"'s result; the mix meets the accuracy bounds of the
    SIFT odometry's test against ground truth. Where no track survives (a forward-backward
    bound no track meets) or the dense search fails on every pair, no KLT pose is kept: the
    results are SIFT's, exactly."""
    ds = read_tum_rgbd(rendered / "query")
    gt = ds.poses()
    one = {"dense_first": None}        # one search; the cascade: test_the_dense_cascade_...
    odo = {name: RGBDOdometry(ds.camera, VOConfig(**kw, **one)) for name, kw in
           (("klt", {}), ("sift", {"tracker": "sift"}),
            ("none", {"tracker": "klt", "klt_fb_px": 1e-12}))}
    ref = RGBDOdometry(ds.camera, VOConfig(**one))
    gate = VOConfig().klt_confirm_gate
    err: dict[str, list] = {name: [] for name in odo}
    res: dict[str, list] = {name: [] for name in odo}
    steps = []
    prev = None
    for k in range(len(ds)):
        g, d = ds.gray(k), ds.depth(k)
        dd = np.where((d >= 0.1) & (d <= 8.0), d, 0).astype(np.float32)
        for name, vo in odo.items():
            r = vo.step(g, d)
            if r is None:
                continue
            assert r.ok, (name, r.reason)
            res[name].append(r)
            Rg, tg = G.between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
            err[name].append(np.linalg.norm(r.t - tg))
            if name == "klt" and r.tracker == "klt":
                dense = ref._dense(*prev, g, dd)
                assert dense is not None
                if r.method == "features":
                    e = G.local_coordinates(r.R, r.t, *dense)
                    gate_cov = 2 * VOConfig().confirm_covariance(r.fit_cov)
                    assert np.allclose(gate_cov, 2 * r.cov)      # uncalibrated: the same
                    assert e @ np.linalg.solve(gate_cov, e) <= gate
                else:
                    assert np.array_equal(r.R, dense[0]) and np.array_equal(r.t, dense[1])
        if k:
            steps.append(np.linalg.norm(G.between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])[1]))
        prev = (g, dd)
    trackers = [r.tracker for r in res["klt"]]
    # this loop moves 15-30 cm and up to 35 deg per frame: the dense search converges on a
    # few pairs only, so both paths are taken
    assert "klt" in trackers and "sift" in trackers
    for r, s_ in zip(res["klt"], res["sift"]):
        if r.tracker == "sift":
            assert np.array_equal(r.R, s_.R) and np.array_equal(r.t, s_.t)
    # the bounds of test_rendered_odometry_against_exact_ground_truth on the same frames
    et, step = np.array(err["klt"]), np.median(steps)
    assert np.median(et) < 0.1 * step and np.percentile(et, 90) < 0.25 * step
    for r, s_ in zip(res["none"], res["sift"]):
        assert r.tracker == "sift" and np.array_equal(r.R, s_.R) and np.array_equal(r.t, s_.t)
    # the dense search fails everywhere: nothing confirms a KLT pose
    monkeypatch.setattr(RGBDOdometry, "_dense_prepared", lambda self, *a: None)
    klt, sift = RGBDOdometry(ds.camera, VOConfig(**one)), \
        RGBDOdometry(ds.camera, VOConfig(tracker="sift", **one))
    for k in range(8):
        a, b = klt.step(ds.gray(k), ds.depth(k)), sift.step(ds.gray(k), ds.depth(k))
        if a is not None:
            assert a.tracker == "sift" and np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)


def test_the_confirmation_gate_never_takes_a_covariance_scaled_below_the_fit(rendered):
    """A cov_scale below 1 (learned where the fit is conservative) changes what is stated, not
    which KLT poses the dense search confirms: the same poses and paths as with scale 1, the
    covariances scaled. Above 1, or with a floor, the gate widens with the stated covariance."""
    fit = np.diag([1e-6] * 3 + [4e-6] * 3)
    floor = np.diag([0.01 ** 2] * 3 + [0.002 ** 2] * 3)
    assert np.allclose(VOConfig(cov_scale=0.2).confirm_covariance(fit), fit)
    assert np.allclose(VOConfig(cov_scale=3.0).confirm_covariance(fit), 3 * fit)
    assert np.allclose(VOConfig(cov_scale=0.2, floor_rad=0.01, floor_m=0.002)
                       .confirm_covariance(fit), fit + floor)
    ds = read_tum_rgbd(rendered / "query")
    small_cfg = VOConfig(cov_scale=0.01, dense_cov_scale=0.01)
    one, small = RGBDOdometry(ds.camera), RGBDOdometry(ds.camera, small_cfg)
    paths = set()
    for k in range(len(ds)):
        a, b = one.step(ds.gray(k), ds.depth(k)), small.step(ds.gray(k), ds.depth(k))
        if a is None:
            continue
        paths.add((a.method, a.tracker))
        assert (a.method, a.tracker) == (b.method, b.tracker)
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t)
        if a.method == "dense":          # the scaled fit plus the two poses' difference
            np.testing.assert_allclose(b.cov, 0.01 * a.fit_cov + np.outer(
                a.dense_offset, a.dense_offset), rtol=1e-10, atol=0)
        else:
            assert np.allclose(b.cov, 0.01 * a.cov, rtol=1e-12, atol=0)
    assert ("dense", "klt") in paths


def test_klt_tracks_are_lucas_kanade_forward_and_back(rendered):
    """The tracks are OpenCV's Lucas-Kanade of every corner forward and every result back,
    kept where both converged, the return lies within ``klt_fb_px`` and the track in the image;
    the odometry tracks back only the corners tracked forward (the same tracks). On this loop
    (8 cm per frame) some corners fail forward, so the subset is a real one."""
    ds = read_tum_rgbd(rendered / "query")
    vo, c = RGBDOdometry(ds.camera), VOConfig()
    win = (c.klt_window, c.klt_window)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    lost = 0
    for k in range(1, 12):
        g0, g1 = ds.gray(k - 1), ds.gray(k)
        d0 = np.where((ds.depth(k - 1) >= 0.1) & (ds.depth(k - 1) <= 8.0), ds.depth(k - 1), 0)
        p0 = cv2.goodFeaturesToTrack(g0, c.klt_corners, 0.01, 5, mask=(d0 > 0).astype(np.uint8),
                                     blockSize=5).astype(np.float32)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=win,
                                             maxLevel=c.klt_levels, criteria=crit)
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, winSize=win,
                                              maxLevel=c.klt_levels, criteria=crit)
        q = p1[:, 0]
        ok = (st[:, 0] == 1) & (stb[:, 0] == 1) & \
            (np.linalg.norm(pb[:, 0] - p0[:, 0], axis=1) < c.klt_fb_px) & \
            (q[:, 0] >= 0) & (q[:, 0] <= g1.shape[1] - 1) & (q[:, 1] >= 0) & \
            (q[:, 1] <= g1.shape[0] - 1)
        lost += int((st[:, 0] == 0).sum())
        a, b = vo._tracks(g0, d0.astype(np.float32), g1)
        assert np.array_equal(a, p0[ok, 0].astype(np.float64))
        assert np.array_equal(b, q[ok].astype(np.float64))
    assert lost > 0


@pytest.fixture(scope="module")
def slow_loop(tmp_path_factory):
    """A small room walked slowly enough (120 frames a loop) for the dense search to converge
    on every pair: 160x120, so the search runs on four levels of the frames themselves."""
    out = tmp_path_factory.mktemp("vo_slow")
    synthesize(out, SynthConfig(frames=120, seed=2, width=160, height=120), progress=False)
    return out


def test_dense_iteration_counts_reach_opencv(slow_loop):
    """OpenCV 5.1's setter reads the counts only from an n x n array (iter_counts_arg): each
    length comes back from getIterCounts as given; OpenCV's own counts, set this way, give
    its default search's pose bit for bit, and fewer counts a different pose near it."""
    for counts in ((7, 7, 7, 10), (3, 4, 5, 10), (2, 7), (5,), (1, 2, 3, 4, 5)):
        st = cv2.OdometrySettings()
        st.setIterCounts(iter_counts_arg(counts))
        assert st.getIterCounts().ravel().tolist() == list(counts)
    ds = read_tum_rgbd(slow_loop / "query")
    default = RGBDOdometry(ds.camera)
    poses = {}
    for it in ((7, 7, 7, 10), (2, 3, 5, 10)):
        vo = RGBDOdometry(ds.camera, VOConfig(dense_iters=it))
        st = cv2.OdometrySettings()                      # OpenCV's settings as they come,
        Kd = vo.K.copy()                                 # but for the camera and depths
        Kd[:2] /= 2 ** vo.dense_levels
        st.setCameraMatrix(Kd.astype(np.float32))
        st.setMinDepth(0.1)
        st.setMaxDepth(8.0)
        default.dense = cv2.Odometry(cv2.OdometryType_RGB_DEPTH, st, cv2.OdometryAlgoType_COMMON)
        out = []
        for k in range(1, 6):
            pair = [(ds.gray(j), np.where((ds.depth(j) >= 0.1) & (ds.depth(j) <= 8.0),
                                          ds.depth(j), 0).astype(np.float32)) for j in (k - 1, k)]
            ours, ref = vo._dense(*pair[0], *pair[1]), default._dense(*pair[0], *pair[1])
            if ours is not None:
                out.append(ours)
            if it == (7, 7, 7, 10):
                assert (ours is None) == (ref is None)
                if ours is not None:
                    assert np.array_equal(ours[0], ref[0]) and np.array_equal(ours[1], ref[1])
        poses[it] = out
    assert poses[(7, 7, 7, 10)] and len(poses[(2, 3, 5, 10)]) == len(poses[(7, 7, 7, 10)])
    for (Ra, ta), (Rb, tb) in zip(poses[(7, 7, 7, 10)], poses[(2, 3, 5, 10)]):
        assert not np.array_equal(ta, tb) and np.linalg.norm(ta - tb) < 0.01
        assert G.rotation_angle(Ra.T @ Rb) < np.radians(0.5)


def test_the_dense_cascade_ends_each_pair_as_one_of_its_two_searches_would(rendered):
    """With ``dense_first`` (the default) the full search runs only where the cheaper one does
    not confirm the KLT pose. A pair where it did not run ends exactly as an odometry with the
    cheaper counts alone; a pair where it ran ends exactly as OpenCV's counts alone (the
    default of ``dense_iters``). On this loop (8 cm per frame) both happen."""
    ds = read_tum_rgbd(rendered / "query")
    cheap = VOConfig().dense_first
    assert cheap is not None and cheap != VOConfig().dense_iters
    cascade = RGBDOdometry(ds.camera)
    alone = {"first": RGBDOdometry(ds.camera, VOConfig(dense_iters=cheap, dense_first=None)),
             "full": RGBDOdometry(ds.camera, VOConfig(dense_first=None))}
    runs = []
    full_search = cascade._dense_prepared

    def counted(*a, **kw):
        runs.append(kw.get("odometry", a[2] if len(a) > 2 else None) is None)
        return full_search(*a, **kw)

    cascade._dense_prepared = counted              # type: ignore[method-assign]
    ended = {"first": 0, "full": 0}
    for k in range(len(ds)):
        g, d = ds.gray(k), ds.depth(k)
        runs.clear()
        r = cascade.step(g, d)
        refs = {name: vo.step(g, d) for name, vo in alone.items()}
        if r is None:
            continue
        which = "full" if any(runs) else "first"
        assert runs.count(False) == 1 and runs.count(True) <= 1
        ref = refs[which]
        assert (r.method, r.tracker, r.ok) == (ref.method, ref.tracker, ref.ok)
        assert np.array_equal(r.R, ref.R) and np.array_equal(r.t, ref.t)
        assert np.array_equal(r.cov, ref.cov)
        ended[which] += 1
    assert ended["first"] > 0 and ended["full"] > 0


def test_bad_vo_settings_are_refused():
    from hybridloc.errors import ConfigError
    for kw in ({"tracker": "orb"}, {"klt_corners": 5}, {"klt_fb_px": 0.0},
               {"dense_width": 8}, {"tracker": "klt", "dense": False},
               {"klt_confirm_gate": 0.0}, {"dense_points": 0.0}, {"dense_points": 1.5},
               {"dense_iters": ()}, {"dense_iters": (7, 0, 7)}, {"dense_iters": (7.0, 7)},
               {"dense_iters": (1,) * 9}, {"dense_first": ()}, {"dense_first": (2, 0)},
               {"dense_first": [2, 3]}):
        with pytest.raises(ConfigError, match="VOConfig"):
            VOConfig(**kw)
    from hybridloc.app import config as C
    with pytest.raises(ConfigError, match=r"\[motion\] vo_tracker = 'orb': expected klt or sift"):
        C.check(C.from_dict({"motion": {"source": "vo", "vo_tracker": "orb"}}))
    for bad in ([2, 0], [1] * 9, [2.5], "2,3"):
        with pytest.raises(ConfigError, match=r"\[motion\] vo_dense_first"):
            C.check(C.from_dict({"motion": {"source": "vo", "vo_dense_first": bad}}))
    assert C.dense_first(C.MotionConfig()) == VOConfig().dense_first
    assert C.dense_first(C.MotionConfig(vo_dense_first=[])) is None
    from hybridloc.cli.run import parse_counts
    assert parse_counts("none") == [] and parse_counts("2,3,5") == [2, 3, 5]
    with pytest.raises(ConfigError, match="--vo-dense-first '2,x'"):
        parse_counts("2,x")


def test_dense_search_on_its_thread_gives_what_it_gives_inline(rendered):
    """The dense search runs beside the features, each frame's pyramids prepared once for its
    two pairs: a pair's pose is cv2.Odometry's own result for that pair from its two images
    (called here directly, on this thread) where the pair is ``dense``, and the features' fit
    otherwise; the features' fit equals a features-only odometry's, and a dense pose's
    covariance is that fit's with the two poses' difference."""
    ds = read_tum_rgbd(rendered / "query")
    sift = VOConfig(tracker="sift", dense_first=None)
    vo, feats = RGBDOdometry(ds.camera, sift), \
        RGBDOdometry(ds.camera, VOConfig(tracker="sift", dense=False))
    ref = RGBDOdometry(ds.camera, sift)
    methods = []
    prev = None
    for k in range(12):
        g, d = ds.gray(k), ds.depth(k)
        dd = np.where((d >= 0.1) & (d <= 8.0), d, 0).astype(np.float32)
        r, f = vo.step(g, d), feats.step(g, d)
        if r is not None:
            methods.append(r.method)
            assert np.array_equal(r.fit_cov, f.fit_cov)
            if r.method == "dense":
                Rd, td = ref._dense(*prev, g, dd)
                assert np.array_equal(r.R, Rd) and np.array_equal(r.t, td)
                d = G.local_coordinates(Rd, td, f.R, f.t)
                assert np.array_equal(r.cov, sift.stated_dense_covariance(f.fit_cov, d))
            else:
                assert np.array_equal(r.R, f.R) and np.array_equal(r.t, f.t)
                assert np.array_equal(r.cov, f.cov)
        prev = (g, dd)
    assert "dense" in methods


def test_calibration_brings_the_training_nees_to_six(rendered):
    """A conservative fit is scaled down (no floor), an overconfident one gets a floor (scale
    1). Measured again with what was learned, the mean NEES of the training pairs is 6, and
    so it is for each kind of pose (feature fit, dense search) that has 10 pairs or more."""
    train = read_tum_rgbd(rendered / "train")
    cal = calibrate_floor(train)
    assert cal.pairs >= 30
    if cal.cov_scale < 1.0:
        assert cal.floor_rad == cal.floor_m == 0.0
    else:
        assert cal.floor_rad > 0 and cal.floor_m > 0
    assert cal.nees_calibrated == pytest.approx(6.0, rel=1e-3)
    gt = train.poses()
    vo = RGBDOdometry(train.camera, cal.applied(VOConfig()))
    nees: dict[str, list[float]] = {"dense": [], "features": []}
    for k in range(min(len(train), 151)):
        if k and train.frames[k].segment != train.frames[k - 1].segment:
            vo.reset()
        r = vo.step(train.gray(k), train.depth(k))
        if r is None or not r.ok:
            continue
        Rg, tg = G.between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        e = G.local_coordinates(r.R, r.t, Rg, tg)
        nees[r.method].append(e @ np.linalg.solve(r.cov, e))
    assert np.mean(nees["dense"] + nees["features"]) == pytest.approx(6.0, rel=1e-3)
    assert len(nees["dense"]) == cal.dense_pairs
    for kind in ("dense", "features"):
        if len(nees[kind]) >= 10:
            assert np.mean(nees[kind]) == pytest.approx(6.0, rel=1e-3), kind


def test_calibration_learns_a_scale_per_kind_of_pose():
    """The calibration's arithmetic on pairs drawn from known covariances: feature poses whose
    errors have 0.3 times their fit's covariance and dense poses with 0.05 times the fit's
    plus their offset's outer product are learned as 0.3 and 0.05 (to the spread of 400
    draws), and every kind's mean NEES is then 6; with too few dense pairs they take the
    feature poses' scale."""
    rng = np.random.default_rng(7)
    errs, covs, offsets = [], [], []
    for i in range(800):
        A = rng.normal(size=(6, 6)) * np.r_[[1e-3] * 3, [3e-3] * 3][:, None]
        C = A @ A.T + 1e-8 * np.eye(6)
        if i % 2:
            d = rng.normal(size=6) * np.r_[[5e-4] * 3, [1e-3] * 3]
            S = 0.05 * C + np.outer(d, d)
            offsets.append(d)
        else:
            S = 0.3 * C
            offsets.append(None)
        errs.append(np.linalg.cholesky(S) @ rng.normal(size=6))
        covs.append(C)
    cal = calibration_from_pairs(errs, covs, offsets)
    assert cal.floor_rad == cal.floor_m == 0.0 and cal.dense_pairs == 400
    assert cal.cov_scale == pytest.approx(0.3, rel=0.1)
    assert cal.dense_cov_scale == pytest.approx(0.05, rel=0.15)
    cfg = cal.applied(VOConfig())
    for want_dense in (False, True):
        n = [e @ np.linalg.solve(cfg.stated_dense_covariance(c, d) if d is not None
                                 else cfg.stated_covariance(c), e)
             for e, c, d in zip(errs, covs, offsets) if (d is not None) == want_dense]
        assert np.mean(n) == pytest.approx(6.0, rel=1e-3)
    few = calibration_from_pairs(errs[:40:2] + errs[1:18:2], covs[:40:2] + covs[1:18:2],
                                 offsets[:40:2] + offsets[1:18:2])
    assert few.dense_pairs == 9 and few.dense_cov_scale == few.cov_scale


def test_a_dense_pose_states_its_difference_from_the_feature_pose(rendered):
    """Where the dense search's pose is kept, ``dense_offset`` is ``Log(U_dense^-1 U_fit)``
    against the SIFT fit's own pose (the same fit without the dense search) and the stated
    covariance is the closed form ``dense_cov_scale fit + d d^T + floor``."""
    ds = read_tum_rgbd(rendered / "query")
    cfg = VOConfig(tracker="sift", dense_first=None, dense_cov_scale=0.3, floor_rad=1e-4,
                   floor_m=2e-4)
    with_dense = RGBDOdometry(ds.camera, cfg)
    fit_only = RGBDOdometry(ds.camera, VOConfig(tracker="sift", dense=False))
    dense_pairs = 0
    for k in range(len(ds)):
        a = with_dense.step(ds.gray(k), ds.depth(k))
        b = fit_only.step(ds.gray(k), ds.depth(k))
        if a is None or a.method != "dense":
            continue
        dense_pairs += 1
        d = G.local_coordinates(a.R, a.t, b.R, b.t)
        np.testing.assert_allclose(a.dense_offset, d, atol=1e-12)
        floor = np.diag([1e-4 ** 2] * 3 + [2e-4 ** 2] * 3)
        np.testing.assert_allclose(a.cov, 0.3 * b.fit_cov + np.outer(d, d) + floor,
                                   rtol=1e-10, atol=0)
        assert b.dense_offset is None
    assert dense_pairs >= 1             # 2 on this fast 40-frame loop


def test_failures_are_flagged_never_confident(rendered):
    ds = read_tum_rgbd(rendered / "query")
    g, d = ds.gray(0), ds.depth(0)
    vo = RGBDOdometry(ds.camera)
    assert vo.step(g, d) is None                          # the first frame has no motion
    same = vo.step(g, d)                                   # two identical frames
    assert same.ok and np.linalg.norm(same.t) < 1e-6
    assert np.isfinite(same.cov).all() and np.linalg.eigvalsh(same.cov)[0] > 0
    flat = vo.step(np.full_like(g, 128), d)                # no texture
    assert not flat.ok and "keypoints" in flat.reason
    vo.reset()
    vo.step(g, np.zeros_like(d))
    nodepth = vo.step(g, d)                                # the previous frame had no depth
    assert not nodepth.ok and "depth" in nodepth.reason
    assert np.all(np.linalg.eigvalsh(nodepth.cov) >= 0.25 - 1e-12)      # wide
    with pytest.raises(InputError, match="both must be the camera's 320x240"):
        vo.step(g, d[:100])


def test_motion_source_uses_the_odometry_and_falls_back_wide():
    U = G.se3_exp(np.array([0.0, 0.0, 0.1, 0.2, 0.0, 0.0]))
    ok = VOResult(True, U[0], U[1], np.eye(6) * 1e-6, "features", 100)
    cv = ConstantVelocityMotion(np.eye(6) * 1e-2)
    m = VisualOdometryMotion([None, ok, failed_result("x")], cv)
    a = m.motion(1, [(np.eye(3), np.array([1.0, 0, 0]))])
    assert np.allclose(a.R, U[0]) and np.allclose(a.t, U[1]) and np.allclose(a.between_cov, ok.cov)
    assert np.allclose(a.paper[:3], U[1])               # world translation from the last pose
    b = m.motion(2, [(np.eye(3), np.zeros(3)), (np.eye(3), np.array([0.1, 0, 0]))])
    assert np.allclose(b.cov, cv.cov)                   # the filter predicts as constant velocity
    assert np.all(np.linalg.eigvalsh(b.between_cov) >= 0.25 - 1e-12)  # the graph is told little
    assert m.motion(0, []) is None


@pytest.fixture(scope="module")
def model(rendered, tmp_path_factory):
    m = tmp_path_factory.mktemp("vo_model") / "model"
    assert main(["train", "--data", str(rendered / "train"), "--out", str(m), "--epochs", "1",
                 "--pairs", "64", "--width", "0.125", "--quiet"]) == 0
    return m


def test_live_localizer_with_odometry_equals_the_offline_run(rendered, model):
    """Image and depth frames stepped through Localizer (CNN, RGB-D odometry, filter, iSAM2)
    give the offline run's streams to the last digit (CNN and odometry per frame in both)."""
    from hybridloc import Frame, Localizer
    cfg, offline, live, steps, ds, ts = live_and_offline_image_run(
        rendered / "query", model, "vo", True, depth=True)
    assert all("vo" in r.latency_ms for r in steps)
    for name in ("pf", "isam2_causal", "isam2_lagged"):
        assert np.array_equal(live[name].trajectory.t, offline.streams[name].trajectory.t), name
        # a frame a stream does not estimate (before its first prior) has NaN in both
        assert np.array_equal(live[name].covs, offline.streams[name].covs, equal_nan=True), name
        assert np.array_equal(live[name].valid, offline.streams[name].valid), name
    with pytest.raises(InputError, match="frame 1: RGB-D odometry needs an image and its depth"):
        loc2 = Localizer.from_config(cfg, seed=2)
        loc2.step(Frame(ts[0], image=ds.image(0), depth=ds.depth(0)))
        loc2.step(Frame(ts[1], image=ds.image(1)))


def test_prior_shared_measured_on_the_training_part(rendered, model, tmp_path):
    """``prior_shared = "training"`` in a config file: the image run measures beta on held-out
    stretches of the model's training part, records that number in config.toml (the block
    shares in metrics.json), and a live localizer from the same config measures the same
    beta; a rerun of the recorded config.toml gives the same poses and covariances."""
    from hybridloc import Localizer
    from hybridloc.app import config as C
    shared = tmp_path / "shared.toml"
    shared.write_text('[backend]\nprior_shared = "training"\n')
    out = tmp_path / "run"
    assert main(["run", "--config", str(shared), "--images", str(rendered / "query"),
                 "--model", str(model), "--motion", "vo", "--backend", "isam2", "--out",
                 str(out), "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    cal = doc["info"]["cnn_shared_calibration"]
    cfg = C.load(out / "config.toml")
    beta = cfg.backend.prior_shared
    assert isinstance(beta, float) and beta >= 0
    assert beta == (cal["beta"] if cal["beta"] is not None else C.PRIOR_SHARED)
    assert len(cal["block_shares"]) == len(cal["block_frames"])
    live = Localizer.from_config(replace_shared(cfg))
    assert live.prior_model.shared == beta
    rerun = tmp_path / "rerun"
    assert main(["run", "--config", str(out / "config.toml"), "--out", str(rerun),
                 "--quiet"]) == 0
    a, b = (np.loadtxt(d / "run_000" / "isam2_causal.txt") for d in (out, rerun))
    assert np.array_equal(a, b)
    ca, cb = (np.load(d / "run_000" / "isam2_causal_cov.npy") for d in (out, rerun))
    assert np.array_equal(ca, cb, equal_nan=True)      # the recorded beta states the same


def replace_shared(cfg):
    """``cfg`` with ``prior_shared`` back to "training" (what the user's file said)."""
    from dataclasses import replace
    return replace(cfg, backend=replace(cfg.backend, prior_shared="training"))


def test_vo_motion_through_the_cli(rendered, model, tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--images", str(rendered / "query"), "--model", str(model), "--motion",
                 "vo", "--backend", "isam2", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    s = doc["runs"][0]["streams"]
    assert {"vo", "pf", "isam2_causal"} <= set(s)
    info = doc["info"]["vo"]
    assert info["failures"] == 0 and "vo" in doc["timings_ms_per_frame"]
    assert 'source = "vo"' in (out / "config.toml").read_text()
    assert 'vo_tracker = "klt"' in (out / "config.toml").read_text()
    from hybridloc.io.trajectory import read_tum
    pairs = len(read_tum(out / "groundtruth.txt").t) - 1
    assert info["tracker"] == "klt" and sum(info["trackers"].values()) == pairs
    # the odometry alone, chained: it drifts slowly from where it started
    vo, gt = read_tum(out / "run_000" / "vo.txt"), read_tum(out / "groundtruth.txt")
    rel_vo = G.between(vo.R[0], vo.t[0], vo.R, vo.t)[1]
    rel_gt = G.between(gt.R[0], gt.t[0], gt.R, gt.t)[1]
    assert np.linalg.norm(rel_vo - rel_gt, axis=1).max() < 0.1 * np.linalg.norm(
        np.diff(gt.t, axis=0), axis=1).sum()          # under 10% of the path length
    assert main(["run", "--measurements", str(rendered / "query" / "groundtruth.txt"),
                 "--motion", "vo", "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    # --vo-tracker and --vo-dense-first reach the odometry: SIFT matches on every pair, one
    # dense search (the SIFT path then keeps the poses of OpenCV's counts), both recorded
    assert "vo_dense_first = [2, 3, 5, 10]" in (out / "config.toml").read_text()
    sift = tmp_path / "sift"
    assert main(["run", "--images", str(rendered / "query"), "--model", str(model), "--motion",
                 "vo", "--vo-tracker", "sift", "--vo-dense-first", "none", "--backend", "isam2",
                 "--out", str(sift), "--quiet"]) == 0
    info = json.loads((sift / "metrics.json").read_text())["info"]["vo"]
    assert info["tracker"] == "sift" and info["trackers"]["klt"] == 0 \
        and info["trackers"]["sift"] == pairs
    assert 'vo_tracker = "sift"' in (sift / "config.toml").read_text()
    assert "vo_dense_first = []" in (sift / "config.toml").read_text()
    ds = read_tum_rgbd(rendered / "query")
    one = RGBDOdometry(ds.camera, VOConfig(tracker="sift", dense_first=None))
    ours = read_tum(sift / "run_000" / "vo.txt")
    steps = [one.step(ds.gray(k), ds.depth(k)) for k in range(3)][1:]
    for k, r in enumerate(steps, start=1):         # the chain's first two motions
        assert r is not None and r.ok
        U = G.between(ours.R[k - 1], ours.t[k - 1], ours.R[k], ours.t[k])
        assert np.allclose(U[0], r.R, atol=1e-9) and np.allclose(U[1], r.t, atol=1e-9)
    assert main(["run", "--images", str(rendered / "query"), "--model", str(model), "--motion",
                 "vo", "--vo-dense-first", "2,x", "--out", str(tmp_path / "bad2"),
                 "--quiet"]) == 2


def test_a_missing_depth_frame_is_named(rendered, model, tmp_path, capsys):
    import shutil
    q = tmp_path / "query"
    shutil.copytree(rendered / "query", q)
    lines = (q / "depth.txt").read_text().splitlines()
    kept = [ln for ln in lines if ln.startswith("#")] + [ln for ln in lines
                                                         if not ln.startswith("#")][:-1]
    (q / "depth.txt").write_text("\n".join(kept) + "\n")
    assert main(["run", "--images", str(q), "--model", str(model), "--motion", "vo",
                 "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "needs a depth image for every frame; frame 39" in err and "depth.txt" in err
    assert not (tmp_path / "out").exists()


def test_image_runs_default_to_odometry_where_there_is_depth(rendered, tmp_path):
    import shutil

    from hybridloc.cli.run import image_motion
    assert image_motion(str(rendered / "query")) == "vo"
    q = tmp_path / "q"
    shutil.copytree(rendered / "query", q)
    (q / "depth.txt").unlink()
    assert image_motion(str(q)) == "constant-velocity"
