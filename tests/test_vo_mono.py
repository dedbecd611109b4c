"""Monocular visual odometry: its essential-matrix covariance against a Monte Carlo of the same
fit, pure rotation reported as rotation only, the cheirality test, the scale-free motion input's
covariance against sampling, the essential-matrix constraint in the graph against a closed
form, rendered frames against their exact ground truth, and --motion vo-mono through the
command line and the live localizer."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gtsam
import numpy as np
import pytest
from conftest import live_and_offline_image_run

from hybridloc.backends.factors import GraphInput, frame_factors
from hybridloc.cli.main import main
from hybridloc.frontends.pf.motion import ConstantVelocityMotion
from hybridloc.frontends.vo.mono import (
    MonoConfig,
    MonoOdometry,
    calibrate_mono,
    essential_error,
    in_front,
    relative_nees,
)
from hybridloc.frontends.vo.motion import UNOBSERVED_SIGMA, VisualOdometryMotion, scale_free_input
from hybridloc.frontends.vo.rgbd import VOResult
from hybridloc.io.camera import Camera
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie import geometry as G
from hybridloc.simulation.synth import SynthConfig, synthesize

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
CAM = Camera(320, 240, 300.0, 300.0, 160.0, 120.0)


def _scene(rng, R, t, n=200):
    """Points 1.5-4 m before camera k-1 (not a plane), their pixels in frames k-1 and k of the
    relative pose (R, t) (camera k in k-1), and distinct descriptors (exact matches)."""
    uv0 = rng.uniform([10, 10], [310, 230], (n, 2))
    z = rng.uniform(1.5, 4.0, n)
    X = np.c_[(uv0 - K[:2, 2]) / K[0, 0] * z[:, None], z]
    Pk = (X - t) @ R
    uv1 = Pk[:, :2] / Pk[:, 2:] * K[0, 0] + K[:2, 2]
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    return uv0, uv1, desc


def _pair(vo, uv0, uv1, desc, rng, px):
    vo.reset()
    a = (uv0 + rng.normal(0, px, uv0.shape), desc)
    b = (uv1 + rng.normal(0, px, uv1.shape), desc)
    return vo._estimate(a, b)


def test_essential_covariance_matches_a_monte_carlo_of_the_fit(rng):
    """1 px noise on both images' points: the spread of the refined (rotation, direction)
    over 150 draws is what the fit's 5x5 covariance states (mean NEES near 5, the trace
    within 25%)."""
    R, t = G.se3_exp(np.array([0.02, -0.03, 0.01, 0.15, 0.02, 0.05]))
    uv0, uv1, desc = _scene(rng, R, t)
    vo = MonoOdometry(CAM, MonoConfig())
    errs, covs = [], []
    for _ in range(150):
        r = _pair(vo, uv0, uv1, desc, rng, 1.0)
        assert r.ok and r.method == "essential", r.reason
        assert np.linalg.norm(r.t) == pytest.approx(1.0)
        errs.append(essential_error(r.R, r.t, R, t))
        covs.append(r.essential_cov)
    e, pred = np.array(errs), np.mean(covs, axis=0)
    assert np.trace(pred) == pytest.approx(np.trace(np.cov(e.T)), rel=0.25)
    nees = np.mean([x @ np.linalg.solve(c, x) for x, c in zip(e, covs)])
    assert 3.8 < nees < 6.5                               # 5 for a consistent covariance


def test_pure_rotation_is_rotation_only_and_consistent(rng):
    """A camera turning on the spot: no translation direction is claimed (GRIC prefers the
    rotation), t is zero, and the rotation's error is within its covariance."""
    R, _ = G.se3_exp(np.array([0.03, -0.02, 0.01, 0, 0, 0]))
    uv0, uv1, desc = _scene(rng, R, np.zeros(3))
    vo = MonoOdometry(CAM, MonoConfig())
    nees = []
    for _ in range(40):
        r = _pair(vo, uv0, uv1, desc, rng, 1.0)
        assert r.ok and r.method == "rotation" and not r.t.any()
        assert r.scale_free and r.essential_cov is None
        x, dof = relative_nees(r, R, np.zeros(3))
        assert dof == 3
        nees.append(x)
    assert 1.5 < np.mean(nees) < 5.0                      # 3 for a consistent covariance


def test_in_front_tells_the_pose_from_its_twisted_and_flipped_pairs(rng):
    R, t = G.se3_exp(np.array([0.02, -0.03, 0.01, 0.15, 0.02, 0.05]))
    uv0, uv1, _ = _scene(rng, R, t)
    na, nb = (uv0 - K[:2, 2]) / 300.0, (uv1 - K[:2, 2]) / 300.0
    d = t / np.linalg.norm(t)
    assert in_front(na, nb, R, d).all()
    assert not in_front(na, nb, R, -d).any()              # the flipped translation
    # the twisted pair: rotated by pi about the baseline
    Rt = G.so3_exp(np.pi * d) @ R
    assert in_front(na, nb, Rt, d).mean() < 0.5


def test_scale_free_input_covariance_matches_sampling(rng):
    """The motion input of an essential result (speed from the constant-velocity prediction):
    sampling its rotation, direction (Unit3 retract) and speed and taking gtsam's Pose3
    localCoordinates at the input gives the covariance scale_free_input states."""
    R, _ = G.se3_exp(np.array([0.05, -0.02, 0.03, 0, 0, 0]))
    d = np.array([0.6, -0.2, 0.77])
    d /= np.linalg.norm(d)
    A = rng.normal(size=(5, 5)) * 0.02
    C5 = A @ A.T + np.diag([1e-5] * 3 + [4e-3] * 2)
    cv_t = np.array([0.03, 0.01, -0.04])                # speed 0.051 m per frame
    cv_cov = np.diag([1e-4] * 3 + [0.01 ** 2] * 3)
    res = VOResult(True, R, d, np.eye(6), "essential", 100, essential_cov=C5)
    Rm, tm, cov, ess = scale_free_input(res, cv_t, cv_cov)
    s = np.linalg.norm(cv_t)
    assert np.allclose(tm, s * d) and ess is not None and np.array_equal(ess[2], C5)
    E0 = gtsam.EssentialMatrix(gtsam.Rot3(R), gtsam.Unit3(d))
    mean = G.to_pose3(Rm, tm)
    xs = []
    L = np.linalg.cholesky(C5)
    for _ in range(4000):
        E = E0.retract(L @ rng.normal(size=5))
        sp = s + 0.01 * rng.normal()
        p = gtsam.Pose3(E.rotation(), E.direction().point3() * sp)
        xs.append(mean.localCoordinates(p))
    emp = np.cov(np.array(xs).T)
    assert np.allclose(emp, cov, atol=0.08 * np.abs(cov).max())
    # rotation only: the rotation's covariance and the constant-velocity translation
    rot = VOResult(True, R, np.zeros(3), np.diag([1e-5] * 3 + [0.25] * 3), "rotation", 50)
    Rr, tr, covr, essr = scale_free_input(rot, cv_t, cv_cov)
    assert essr is None and np.array_equal(tr, cv_t)
    assert np.allclose(covr, np.diag([1e-5] * 3 + [1e-4] * 3))


def test_essential_constraint_corrects_the_direction_and_leaves_the_scale_to_the_priors():
    """Two frames, a tight prior on the first and an isotropic one on the second (its mean off
    the truth both along and across the true direction): with the measured essential matrix
    the across error shrinks by the closed form of a linear fusion, the along error stays."""
    R1, t1 = G.se3_exp(np.array([0.0, 0.02, 0.0, 0.2, 0.0, 0.0]))
    d = t1 / np.linalg.norm(t1)
    off = np.array([0.02, 0.03, 0.0])                   # along +2 cm, across 3 cm
    pri_R = np.stack([np.eye(3), R1])
    pri_t = np.stack([np.zeros(3), t1 + off])
    s_prior = 0.05
    covs = np.stack([np.eye(6) * 1e-8, np.diag([1e-8] * 3 + [s_prior ** 2] * 3)])
    C5 = np.diag([1e-8] * 3 + [1e-6] * 2)               # direction to 1 mrad
    mv = ConstantVelocityMotion(np.eye(6)).motion(1)
    assert mv is not None
    mv = dataclasses.replace(mv, essential=(R1, d, C5))
    g = GraphInput(Trajectory(np.array([0.0, 1.0]), pri_R, pri_t), covs, [None, mv])
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in (0, 1):
        fs, linked = frame_factors(g, k)
        for f in fs:
            graph.add(f)
        values.insert(gtsam.symbol("x", k), G.to_pose3(pri_R[k], pri_t[k]))
    assert linked
    est = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    t_est = est.atPose3(gtsam.symbol("x", 1)).translation()
    err = t_est - t1
    along = err @ d
    across = err - along * d
    # linear fusion across: prior 5 cm, direction 1 mrad at 0.2 m (0.2 mm): ~0 left
    assert np.linalg.norm(across) < 0.002
    assert along == pytest.approx(0.02, abs=0.002)


def test_rotation_only_input_gives_the_graph_nothing_about_translation():
    R, _ = G.se3_exp(np.array([0.05, -0.02, 0.03, 0, 0, 0]))
    rot = VOResult(True, R, np.zeros(3), np.diag([1e-5] * 3 + [0.25] * 3), "rotation", 50)
    src = VisualOdometryMotion([None, rot], ConstantVelocityMotion(np.eye(6) * 1e-4))
    m = src.motion(1, [(np.eye(3), np.zeros(3))])
    assert m is not None and m.essential is None
    assert np.allclose(m.between_cov[3:, 3:], UNOBSERVED_SIGMA ** 2 * np.eye(3))
    assert np.allclose(m.between_cov[:3, :3], 1e-5 * np.eye(3))
    assert np.allclose(m.cov[3:, 3:], 1e-4 * np.eye(3))        # the filter: constant velocity


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("mono")
    synthesize(out, SynthConfig(frames=60, seed=3), progress=False)
    return out


def test_rendered_frames_against_exact_ground_truth(rendered):
    """Rendered frames (320x240, exact poses): the median rotation error under 0.3 degrees and
    the median direction error of the essential pairs under 5 degrees; the calibration on the
    training frames gives a mean NEES per degree of freedom of 1 on them."""
    train = read_tum_rgbd(rendered / "train")
    cal = calibrate_mono(train)
    assert cal.nees_calibrated == pytest.approx(6.0, rel=1e-3)
    ds = read_tum_rgbd(rendered / "query")
    gt = ds.poses()
    vo = MonoOdometry(ds.camera, MonoConfig(cov_scale=cal.cov_scale, floor_rad=cal.floor_rad,
                                            floor_dir=cal.floor_dir))
    rot, direc = [], []
    for k in range(len(ds)):
        r = vo.step(ds.gray(k))
        if r is None:
            continue
        assert r.ok
        Rg, tg = G.between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        rot.append(np.degrees(G.rotation_angle(r.R.T @ Rg)))
        if r.method == "essential":
            direc.append(np.degrees(np.arccos(np.clip(r.t @ tg / np.linalg.norm(tg), -1, 1))))
    assert np.median(rot) < 0.3
    assert len(direc) >= 10 and np.median(direc) < 5.0


def test_bad_images_are_refused_or_flagged(rendered):
    ds = read_tum_rgbd(rendered / "query")
    vo = MonoOdometry(ds.camera)
    with pytest.raises(Exception, match="must be the camera's 320x240"):
        vo.step(np.zeros((100, 100), np.uint8))
    assert vo.step(np.full((240, 320), 128, np.uint8)) is None
    blank = vo.step(np.full((240, 320), 128, np.uint8))
    assert blank is not None and not blank.ok and "texture" in blank.reason
    g = ds.gray(0)
    vo.reset()
    vo.step(g)
    same = vo.step(g.copy())                  # two identical frames: no translation to see
    assert same is not None and same.ok and same.method == "rotation"
    assert G.rotation_angle(same.R) < 1e-3


@pytest.fixture(scope="module")
def model(rendered, tmp_path_factory):
    m = tmp_path_factory.mktemp("mono_model") / "model"
    assert main(["train", "--data", str(rendered / "train"), "--out", str(m), "--epochs", "1",
                 "--pairs", "64", "--width", "0.125", "--quiet"]) == 0
    return m


def test_vo_mono_through_the_cli(rendered, model, tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--images", str(rendered / "query"), "--model", str(model), "--motion",
                 "vo-mono", "--backend", "isam2", "--runs", "1", "--out", str(out),
                 "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    s = doc["runs"][0]["streams"]
    assert {"vo", "pf", "isam2_causal"} <= set(s)
    vo = doc["info"]["vo"]
    assert vo["kind"] == "mono" and vo["failures"] == 0
    assert vo["methods"]["essential"] + vo["methods"]["rotation"] == len(
        read_tum_rgbd(rendered / "query")) - 1
    text = (out / "config.toml").read_text()
    assert 'source = "vo-mono"' in text and 'motion_factors = "both"' in text
    import subprocess
    import sys
    script = Path(__file__).resolve().parents[1] / "examples" / "odometry_targets.py"
    table = subprocess.run([sys.executable, str(script), str(out)], capture_output=True,
                           text=True, check=True).stdout
    row = next(ln for ln in table.splitlines() if "| vo-mono |" in ln)
    assert row.count("|") == 12 and row.endswith("| - |")


def test_vo_on_a_folder_without_depth_is_monocular(rendered, model, tmp_path):
    import shutil
    q = tmp_path / "query"
    shutil.copytree(rendered / "query", q)
    shutil.rmtree(q / "depth")
    (q / "depth.txt").unlink()
    out = tmp_path / "run"
    assert main(["run", "--images", str(q), "--model", str(model), "--motion", "vo",
                 "--runs", "1", "--out", str(out), "--quiet"]) == 0
    assert 'source = "vo-mono"' in (out / "config.toml").read_text()
    assert json.loads((out / "metrics.json").read_text())["info"]["vo"]["kind"] == "mono"
    # RGB-D forced on it: refused, naming the frame without depth
    assert main(["run", "--images", str(q), "--model", str(model), "--motion", "vo-rgbd",
                 "--runs", "1", "--out", str(tmp_path / "bad"), "--quiet"]) == 2


def test_live_localizer_with_mono_odometry_equals_the_offline_run(rendered, model):
    """Image frames without depth stepped through Localizer (CNN, monocular odometry, filter,
    iSAM2) give the offline run's streams to the last digit."""
    _, offline, live, _, _, _ = live_and_offline_image_run(rendered / "query", model,
                                                          "vo-mono", "mono", depth=False)
    for name in ("pf", "isam2_causal", "isam2_lagged"):
        assert np.array_equal(live[name].trajectory.t, offline.streams[name].trajectory.t), name


def test_essential_constraint_jacobians_match_central_differences():
    """The scale-free factor's Jacobians against central differences of its own error, at
    poses whose direction is 8 degrees off the measured one (where gtsam's
    EssentialMatrixConstraint's direction rows are rotated)."""
    from hybridloc.backends.factors import essential_constraint
    R1, t1 = G.se3_exp(np.array([0.0, 0.02, 0.0, 0.2, 0.0, 0.0]))
    E = gtsam.EssentialMatrix(gtsam.Rot3(R1), gtsam.Unit3(t1 / np.linalg.norm(t1)))
    f = essential_constraint(1, 2, E, gtsam.noiseModel.Unit.Create(5))
    v = gtsam.Values()
    v.insert(1, G.to_pose3(*G.se3_exp(np.array([0.01, -0.02, 0.03, 0.1, 0.2, -0.1]))))
    v.insert(2, v.atPose3(1).compose(G.to_pose3(R1, t1 + np.array([0.0, 0.03, 0.0]))))
    A = f.linearize(v).jacobian()[0]
    num = np.zeros((5, 12))
    for key, col in ((1, 0), (2, 6)):
        for i in range(6):
            d = np.zeros(6)
            d[i] = 1e-6
            vp, vm = gtsam.Values(v), gtsam.Values(v)
            vp.update(key, v.atPose3(key).retract(d))
            vm.update(key, v.atPose3(key).retract(-d))
            num[:, col + i] = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / 2e-6
    assert np.allclose(A, num, atol=1e-5)


def test_sampson_jacobian_matches_central_differences():
    """The refinement's analytic Jacobian of the Sampson distances on gtsam's EssentialMatrix
    chart against central differences of the distances through ``EssentialMatrix.retract``,
    at a generic pose and at a near-sideways direction."""
    from hybridloc.frontends.vo.mono import sampson_distances, sampson_jacobian
    rng = np.random.default_rng(3)
    va = np.c_[rng.uniform(-0.5, 0.5, size=(80, 2)), np.ones(80)]
    for w, d in ((np.array([0.05, -0.1, 0.02]), np.array([0.3, -0.2, 0.9])),
                 (np.array([0.0, 0.2, 0.0]), np.array([1.0, 0.01, 0.02]))):
        R = G.so3_exp(w)
        d = d / np.linalg.norm(d)
        E = gtsam.EssentialMatrix(gtsam.Rot3(R), gtsam.Unit3(d))
        vb = np.c_[rng.uniform(-0.5, 0.5, size=(80, 2)), np.ones(80)]
        J = sampson_jacobian(va, vb, E, 300.0)
        num = np.stack([(sampson_distances(va, vb, E.retract(1e-6 * e).matrix(), 300.0) -
                         sampson_distances(va, vb, E.retract(-1e-6 * e).matrix(), 300.0)) / 2e-6
                        for e in np.eye(5)], axis=1)
        assert J.shape == (80, 5)
        np.testing.assert_allclose(J, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())
