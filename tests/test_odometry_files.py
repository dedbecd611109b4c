"""Odometry files with gaps (keyframe-only) and without metric scale: interpolated with a stated
covariance, and scaled by a Sim(3) fit to the first absolute measurements."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hybridloc.app.config import MotionConfig
from hybridloc.app.sources import make_motion, odometry_on_frames
from hybridloc.cli.main import main
from hybridloc.io.streams import MeasurementStream
from hybridloc.io.trajectory import Trajectory, write_tum
from hybridloc.lie import geometry as G


def constant_twist(n: int, dt: float = 0.1) -> Trajectory:
    xi = np.array([0.02, -0.01, 0.03, 0.05, 0.01, -0.02])
    R, t = G.se3_exp(np.arange(n)[:, None] * xi)
    return Trajectory(1000 + np.arange(n) * dt, R, t)


def test_keyframe_odometry_is_interpolated_exactly_with_a_wider_covariance():
    gt = constant_twist(31)
    key = gt.subset(np.arange(0, 31, 3))                 # odometry at every third frame
    at, has, scale = odometry_on_frames(key, gt)
    assert has.all()
    np.testing.assert_allclose(at.t, gt.t, atol=1e-12)   # geodesic = constant twist
    np.testing.assert_allclose(at.R, gt.R, atol=1e-12)
    assert (scale[::3] == 1).all() and (np.delete(scale, np.s_[::3]) == 3).all()
    base = np.eye(6) * 1e-4
    from hybridloc.frontends.pf.motion import OdometryMotion
    m = OdometryMotion(at, base, has=has, scale=scale)
    for k in (1, 3, 4):
        u = m.motion(k)
        Rr, tr = G.between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        np.testing.assert_allclose(u.t, tr, atol=1e-12)
        np.testing.assert_allclose(u.cov, base * 3)      # one end interpolated


def test_frames_outside_the_odometry_get_no_motion():
    gt = constant_twist(20)
    at, has, _ = odometry_on_frames(gt.subset(np.arange(5, 15)), gt)
    assert (~has[:5]).all() and has[5:15].all() and (~has[15:]).all()


@pytest.fixture
def scale_free(tmp_path, rng):
    """Ground truth, noisy absolute measurements and an odometry at 0.37 of the metric scale."""
    gt = constant_twist(120)
    meas = Trajectory(gt.timestamps, *G.retract(gt.R, gt.t, rng.normal(scale=0.01,
                                                                        size=(120, 6))))
    odo = Trajectory(gt.timestamps, gt.R, 0.37 * gt.t)
    paths = {k: tmp_path / f"{k}.txt" for k in ("gt", "meas", "odo")}
    for k, tr in (("gt", gt), ("meas", meas), ("odo", odo)):
        write_tum(paths[k], tr)
    return gt, meas, odo, paths


def test_scale_free_odometry_is_scaled_by_the_sim3_fit(scale_free):
    gt, meas, odo, paths = scale_free
    stream = MeasurementStream(meas, np.ones(len(meas), bool), groundtruth=gt)
    m = make_motion(MotionConfig(str(paths["odo"]), odometry_scale="align"), stream)
    assert stream.info["odometry_scale"] == pytest.approx(1 / 0.37, rel=0.03)
    u = m.motion(50)
    _, tr = G.between(gt.R[49], gt.t[49], gt.R[50], gt.t[50])
    np.testing.assert_allclose(u.t, tr, rtol=0.03)


def test_scale_free_odometry_through_the_cli(scale_free, tmp_path):
    gt, meas, odo, paths = scale_free
    outs = {}
    for scale in ("metric", "align"):
        out = tmp_path / scale
        assert main(["run", "--measurements", str(paths["meas"]), "--groundtruth",
                     str(paths["gt"]), "--motion", str(paths["odo"]), "--odometry-scale", scale,
                     "--backend", "isam2", "--out", str(out), "--quiet"]) == 0
        outs[scale] = json.loads((out / "metrics.json").read_text())
    assert 'odometry_scale = "align"' in (tmp_path / "align" / "config.toml").read_text()
    err = {k: v["runs"][0]["streams"]["isam2_lagged"]["translation"]["mean"]
           for k, v in outs.items()}
    assert err["align"] < 0.7 * err["metric"]            # the wrong scale bends the chain
    assert outs["align"]["info"]["odometry_scale"] == pytest.approx(1 / 0.37, rel=0.03)
