"""CNN frontend: the GoogLeNet trunk's widths, the contrastive loss and a training step,
retrieval, triangulation against a closed form, the locator on rendered images with exact
keyframe poses, information-form fusion by hand, fallbacks and bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hybridloc.cli.main import main
from hybridloc.errors import ConfigError, InputError
from hybridloc.frontends.cnn.descriptor import (
    INCEPTION,
    GoogLeNetDescriptor,
    Inception,
    NetConfig,
    Siamese,
    contrastive_loss,
)
from hybridloc.frontends.cnn.fusion import MotionFusion, fuse_information
from hybridloc.frontends.cnn.locator import (
    Features,
    GeometricLocator,
    LocatorConfig,
    projection_matrices,
    pyramid_levels,
    reprojection,
    triangulate,
)
from hybridloc.frontends.cnn.retrieval import Database, similar_poses
from hybridloc.frontends.cnn.source import CNNConfig, CNNLocalizer
from hybridloc.frontends.cnn.training import TrainConfig
from hybridloc.frontends.cnn.training import train as train_net
from hybridloc.io.camera import Camera
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie import geometry as G
from hybridloc.simulation.synth import SynthConfig, synthesize


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    synthesize(out, SynthConfig(frames=40, seed=1), progress=False)
    return read_tum_rgbd(out / "train"), read_tum_rgbd(out / "query"), out


def test_inception_widths_are_googlenets():
    """At width 1 the nine modules output GoogLeNet's channels (Szegedy et al. 2015, Table 1)."""
    expected = {"3a": 256, "3b": 480, "4a": 512, "4b": 512, "4c": 512, "4d": 528, "4e": 832,
                "5a": 832, "5b": 1024}
    cin = 192
    for name, out in expected.items():
        m = Inception(cin, INCEPTION[name], 1.0)
        assert m.out_channels == out
        cin = out
    net = GoogLeNetDescriptor(NetConfig(input_size=(224, 224), width=1.0))
    assert net.head[1].in_features == 1024 and net.head[1].out_features == 2048
    convs = [m for m in net.trunk.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs[0].kernel_size == (7, 7) and convs[0].stride == (2, 2)


def test_descriptor_shapes_and_shared_weights():
    net = Siamese(NetConfig(input_size=(60, 80), width=0.125)).eval()
    x = torch.rand(3, 3, 60, 80)
    a, b = net(x, x)
    assert a.shape == (3, 128) and torch.allclose(a, b)
    assert torch.allclose(a.norm(dim=1), torch.ones(3), atol=1e-5)


def test_contrastive_loss_closed_form():
    da = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    db = torch.tensor([[0.3, 0.4], [0.6, 0.0]])          # distances 0.5 and 0.6
    loss = contrastive_loss(da, db, torch.tensor([1, 0]), margin=1.0)
    assert float(loss) == pytest.approx((0.25 + 0.4 ** 2) / 2)


def test_gradient_step_lowers_the_loss():
    torch.manual_seed(0)
    net = Siamese(NetConfig(input_size=(60, 80), width=0.125, dropout=0.0))
    xa, xb = torch.rand(16, 3, 60, 80), torch.rand(16, 3, 60, 80)
    y = torch.randint(0, 2, (16,))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net.train()
    first = contrastive_loss(*net(xa, xb), y).item()
    for _ in range(5):
        loss = contrastive_loss(*net(xa, xb), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert contrastive_loss(*net(xa, xb), y).item() < first


def test_retrieval_nearest_and_diverse(rendered):
    train, _, _ = rendered
    P = train.poses()
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(len(P), 128))
    db = Database(desc, P)
    assert np.array_equal(db.nearest(desc[[3, 17, 40]]), [3, 17, 40])
    c = db.candidates(desc[5], k=5)
    assert c[0] == 5
    for i in c:
        for j in c:
            if i != j:
                assert not similar_poses(P.R[i], P.t[i], P.R[j], P.t[j], 1.6, 40.0)
    # the greedy rule itself: in order of descriptor distance, each frame kept unless similar
    # to one kept before (or excluded); tight limits, so that several candidates exist
    for query, ex in ((desc[5], None), (desc[20] + 0.1, np.arange(len(P)) % 3 == 0)):
        for deg, dist in ((40.0, 1.6), (5.0, 0.1)):
            ref: list[int] = []
            for i in np.argsort(np.linalg.norm(desc - query, axis=1)):
                if (ex is None or not ex[i]) and all(
                        not similar_poses(P.R[i], P.t[i], P.R[j], P.t[j], dist, deg)
                        for j in ref):
                    ref.append(int(i))
            got = db.candidates(query, k=5, min_deg=deg, min_dist=dist, exclude=ex)
            assert got == ref[:5]
    assert len(db.candidates(desc[5], k=5, min_deg=5.0, min_dist=0.1)) == 5
    with pytest.raises(InputError, match="empty"):
        Database(np.zeros((0, 128)), Trajectory(np.zeros(0), np.zeros((0, 3, 3)), np.zeros((0, 3))))


def test_triangulation_closed_form(rng):
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    X = rng.uniform([-1, -1, 3], [1, 1, 5], size=(20, 3))
    R = G.so3_exp(rng.normal(scale=0.05, size=(3, 3)))
    t = np.array([[0, 0, 0], [0.1, 0, 0], [0.05, 0.08, 0.0]])
    P = projection_matrices(R, t, K)
    uv, z = reprojection(P, X)
    assert (z > 0).all()
    seen = np.ones((20, 3))
    seen[::2, 2] = 0                                      # some tracks seen by two views only
    Xt = triangulate(P, uv, seen)
    assert np.abs(Xt - X).max() < 1e-8
    # the projection is the textbook one: u = fx x / z + cx in the camera frame
    xc = (X - t[1]) @ R[1]
    assert np.allclose(uv[:, 1, 0], K[0, 0] * xc[:, 0] / xc[:, 2] + K[0, 2])


def test_locator_recovers_rendered_pose_with_exact_keyframes(rendered):
    train, query, _ = rendered
    P, Q = train.poses(), query.poses()
    loc = GeometricLocator(P, train.gray, train.camera, LocatorConfig())
    good = tried = 0
    for k in range(0, len(query), 2):
        tried += 1
        d = np.linalg.norm(P.t - Q.t[k], axis=1) + np.degrees(
            G.rotation_angle(np.swapaxes(P.R, 1, 2) @ Q.R[k])) / 40
        res = loc.locate(query.gray(k), int(np.argmin(d)))
        if res.ok:
            et = np.linalg.norm(res.t - Q.t[k])
            er = np.degrees(G.rotation_angle(res.R.T @ Q.R[k]))
            good += et < 0.02 and er < 1.0
            assert np.all(np.linalg.eigvalsh(res.cov) > 0) and res.cov.shape == (6, 6)
    # 15-18 of 20 on seeds 1-3, whether USAC or FM_RANSAC, AP3P or iterative PnP samples
    assert good >= 0.7 * tried, (good, tried)


def test_locator_refinement_in_numpy_is_gtsams(rendered):
    """On rendered query frames the default refinement (the graph on its Schur complement)
    gives gtsam's pose (within 0.05 of its standard deviation: both stop at gtsam's
    tolerances) and covariance (to 1%), frame by frame."""
    train, query, _ = rendered
    P, Q = train.poses(), query.poses()
    a = GeometricLocator(P, train.gray, train.camera, LocatorConfig())
    b = GeometricLocator(P, train.gray, train.camera, LocatorConfig(refine="gtsam"))
    compared = 0
    for k in range(1, len(query), 3):
        r = int(np.argmin(np.linalg.norm(P.t - Q.t[k], axis=1)))
        ra, rb = a.locate(query.gray(k), r), b.locate(query.gray(k), r)
        assert ra.ok == rb.ok
        if ra.ok:
            e = G.local_coordinates(rb.R, rb.t, ra.R, ra.t)
            assert float(np.sqrt(e @ np.linalg.solve(rb.cov, e))) < 0.05
            np.testing.assert_allclose(ra.cov, rb.cov, rtol=1e-2, atol=1e-2 * np.abs(rb.cov).max())
            compared += 1
    assert compared >= 5


def test_failing_locator_says_so(rendered):
    train, _, _ = rendered
    blank = np.full((240, 320), 128, np.uint8)
    loc = GeometricLocator(train.poses(), train.gray, train.camera)
    res = loc.locate(blank, 0)
    assert not res.ok and "retrieved frame has 0 ratio-test matches" in res.reason
    loc = GeometricLocator(train.poses(), train.gray, train.camera,
                           LocatorConfig(require_retrieved=False))
    res = loc.locate(blank, 0)
    assert not res.ok and "keyframe" in res.reason


def test_ratio_test_equals_opencv_brute_force(rendered):
    """One matrix product for all keyframes gives OpenCV's BFMatcher knnMatch(k=2) matches."""
    import cv2

    from hybridloc.frontends.cnn.locator import extract, ratio_test_matches
    train, query, _ = rendered
    sift = cv2.SIFT_create(nfeatures=1500)
    q = extract(query.gray(3), query.camera, sift)
    ks = [extract(train.gray(i), train.camera, sift).desc for i in (0, 2, 4, 9, 17)]
    ks.append(ks[0][:1])                                    # one descriptor: no second nearest
    bf = cv2.BFMatcher(cv2.NORM_L2)
    got = ratio_test_matches(q.desc, ks, 0.8)
    total = 0
    for k, (qi, ki) in zip(ks, got):
        pairs = bf.knnMatch(q.desc, k, k=2)
        good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
        assert np.array_equal(qi, [m.queryIdx for m in good])
        assert np.array_equal(ki, [m.trainIdx for m in good])
        total += len(good)
    assert total > 50 and len(got[-1][0]) == 0


def test_precomputed_database_features_equal_lazy_ones(rendered):
    train, _, _ = rendered
    loads = []

    def counted(i):
        loads.append(i)
        return train.gray(i)
    a = GeometricLocator(train.poses(), counted, train.camera, cache=4)
    b = GeometricLocator(train.poses(), train.gray, train.camera, cache=4)
    a.precompute(len(train))
    assert sorted(loads) == list(range(len(train)))      # every database image read once
    loads.clear()
    for i in (0, 7, len(train) - 1):
        assert np.array_equal(a.features(i).desc, b.features(i).desc)
        assert np.array_equal(a.features(i).pts, b.features(i).pts)
    assert loads == []                                   # served from the precomputed map


class _Scripted:
    """A locator that returns fixed results per candidate and records the calls."""

    def __init__(self, results):
        self.results, self.calls = results, []

    def locate(self, gray, r, q, exclude=None):
        self.calls.append(r)
        return self.results[r]


def _localizer(select, results, pool=None):
    from hybridloc.frontends.cnn.source import CNNConfig, CNNLocalizer
    loc = object.__new__(CNNLocalizer)
    loc.config, loc.locator = CNNConfig(select=select), _Scripted(results)
    loc._pool = pool
    return loc


@pytest.mark.parametrize("threads", [1, 2])
def test_candidate_rules_first_inliers_fuse(threads):
    """``first`` stops at the first pose; ``inliers`` keeps the best supported one; ``fuse``
    averages the candidates that agree with it (inverse-variance weights, closed form with equal
    rotations) and leaves out the one that does not, keeping the anchor's covariance. The same
    with the candidates located by two threads."""
    from concurrent.futures import ThreadPoolExecutor
    pool = ThreadPoolExecutor(2) if threads == 2 else None

    def make(select, results):
        return _localizer(select, results, pool)

    from hybridloc.frontends.cnn.locator import LocatorResult
    I = np.eye(3)
    P1 = np.diag([1e-12] * 3 + [1e-4] * 3)
    P2 = np.diag([1e-12] * 3 + [4e-4] * 3)
    results = {10: LocatorResult(False, reason="nothing"),
               11: LocatorResult(True, I, np.array([0.0, 0, 0]), P2, n_inliers=30),
               12: LocatorResult(True, I, np.array([0.01, 0, 0]), P1, n_inliers=90),
               13: LocatorResult(True, I, np.array([2.0, 0, 0]), P1, n_inliers=40)}
    cands = [10, 11, 12, 13]
    secs = {s: 0.0 for s in ("matching", "triangulation", "refinement")}
    loc = make("first", results)
    res, r = loc._locate(None, None, cands, secs)
    assert r == 11 and res is results[11] and loc.locator.calls == [10, 11]
    res, r = make("inliers", results)._locate(None, None, cands, secs)
    assert r == 12 and res is results[12]
    res, r = make("fuse", results)._locate(None, None, cands, secs)
    w1, w2 = 1 / 1e-4, 1 / 4e-4
    assert r == 12 and res.agreeing == 2
    assert res.t[0] == pytest.approx(0.01 * w1 / (w1 + w2), abs=1e-9)
    assert np.allclose(res.cov, P1) and np.allclose(res.R, I)
    failed = {10: LocatorResult(False, reason="first"), 11: LocatorResult(False, reason="second")}
    res, r = make("fuse", failed)._locate(None, None, [10, 11], secs)
    assert not res.ok and res.reason == "first" and r == 10


def test_pyramid_features_are_in_full_image_pixels():
    """Blobs at known sub-pixel centres of a 640x480 image, SIFT on its 320x240 pyrDown level:
    the keypoints come back within a tenth of a pixel of the centres in full-image pixels (a
    mapping off by half a pixel or by the factor fails, and so does OpenCV's legacy upscale,
    0.25 px off at the full image and 0.5 px at its half)."""
    assert [pyramid_levels(w, 320) for w in (320, 321, 640, 641, 1280)] == [0, 1, 1, 2, 2]
    rng = np.random.default_rng(0)
    ys, xs = np.mgrid[0:480, 0:640].astype(float)
    centres = np.stack([rng.uniform(40, 600, 40), rng.uniform(40, 440, 40)], 1)
    centres = centres[np.linalg.norm(centres[:, None] - centres[None], axis=-1).min(
        1, initial=1e9, where=~np.eye(40, dtype=bool)) > 40]
    img = np.full((480, 640), 40.0)
    for cx, cy in centres:
        img += 180 * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * 6.0 ** 2))
    gray = np.clip(img, 0, 255).astype(np.uint8)
    cam = Camera(640, 480, 500.0, 500.0, 320.0, 240.0)
    loc = GeometricLocator(Trajectory(np.zeros(1), np.eye(3)[None], np.zeros((1, 3))),
                           lambda i: gray, cam, LocatorConfig(feature_width=320))
    assert loc.levels == 1
    f = loc.extract(gray)
    d = np.linalg.norm(f.pts[:, None] - centres[None], axis=-1)
    near = d.min(0)
    assert (near < 1.0).mean() > 0.8                     # most blobs found
    assert np.median(near[near < 1.0]) < 0.1, np.median(near[near < 1.0])


def test_fundamental_inliers_usac_and_classic(rng):
    """Two views of random points (1 px noise in both) and 30% wrong matches: the USAC
    configuration (plain RANSAC, Sampson threshold) and OpenCV's FM_RANSAC both keep the true
    matches and reject the wrong ones."""
    cam = Camera(640, 480, 500.0, 500.0, 320.0, 240.0)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 8], size=(200, 3))
    R = G.so3_exp(np.array([[0.0, 0.0, 0.0], [0.02, -0.1, 0.01]]))
    t = np.array([[0.0, 0, 0], [0.3, 0.02, 0.05]])
    uv, _ = reprojection(projection_matrices(R, t, cam.K), X)
    uv = uv + rng.normal(scale=0.5, size=uv.shape)
    wrong = rng.random(len(X)) < 0.3
    uv[wrong, 1] = rng.uniform([0, 0], [640, 480], size=(wrong.sum(), 2))
    q, k = Features(uv[:, 0], np.zeros((len(X), 128))), Features(uv[:, 1], np.zeros((len(X), 128)))
    idx = np.arange(len(X))
    for fundamental in ("usac", "ransac"):
        loc = GeometricLocator(Trajectory(np.zeros(1), np.eye(3)[None], np.zeros((1, 3))),
                               lambda i: None, cam, LocatorConfig(fundamental=fundamental,
                                                                 ransac_px=2.0))
        qi, ki = loc._fit_f(q, k, idx, idx)
        assert np.array_equal(qi, ki)
        kept = np.zeros(len(X), bool)
        kept[qi] = True
        assert kept[~wrong].mean() > 0.85, (fundamental, kept[~wrong].mean())
        assert kept[wrong].mean() < 0.1, (fundamental, kept[wrong].mean())


def test_threaded_candidates_equal_one_thread(rendered, tmp_path):
    """Locating a frame's candidates on two threads gives the same poses and covariances as
    one thread (OpenCV's RANSAC seeds each call; the database features are shared)."""
    train, query, syn = rendered
    model = tmp_path / "model"
    train_net(syn / "train", model, NetConfig(input_size=(60, 80), width=0.125),
              TrainConfig(epochs=1, pairs_per_epoch=64), resume=False, progress=False)
    sub = query.subset(range(0, len(query), 4))
    out = []
    for workers in (1, 2):
        res = CNNLocalizer(model, CNNConfig(workers=workers)).localize(sub)
        out.append(res)
        assert res.total_ms > 0
    a, b = out
    assert [r.ok for r in a.unfused] == [r.ok for r in b.unfused] and any(r.ok for r in a.unfused)
    for ra, rb in zip(a.unfused, b.unfused):
        if ra.ok:
            assert np.array_equal(ra.t, rb.t) and np.array_equal(ra.cov, rb.cov)
    assert np.array_equal(a.retrieved, b.retrieved)
    with pytest.raises(ConfigError, match="workers"):
        CNNLocalizer(model, CNNConfig(workers=-1))
    with pytest.raises(ConfigError, match="fundamental"):
        LocatorConfig(fundamental="lmeds")
    with pytest.raises(ConfigError, match="feature_width"):
        LocatorConfig(feature_width=4)


def test_information_fusion_by_hand():
    """Equal rotations, diagonal covariances, an offset in x: the fused translation is the
    inverse-variance weighted mean and its variance the harmonic combination (rotation variance
    tiny, so that the SE(3) coupling of rotation and translation is below the tolerance)."""
    I = np.eye(3)
    Pa = np.diag([1e-12] * 3 + [0.04, 0.01, 0.01])
    Pb = np.diag([1e-12] * 3 + [0.01, 0.01, 0.01])
    R, t, P = fuse_information(I, np.zeros(3), Pa, I, np.array([0.1, 0, 0]), Pb)
    wa, wb = 1 / 0.04, 1 / 0.01
    assert np.allclose(t, [0.1 * wb / (wa + wb), 0, 0], atol=1e-9) and np.allclose(R, I)
    assert P[3, 3] == pytest.approx(1 / (wa + wb), rel=1e-6)
    assert P[4, 4] == pytest.approx(0.005, rel=1e-6)


def test_fusion_falls_back_and_flags():
    Q = np.diag([1e-4] * 3 + [1e-4] * 3)
    f = MotionFusion(Q, max_misses=2)
    cov = np.diag([1e-4] * 3 + [1e-4] * 3)
    poses = [(np.eye(3), np.array([0.02 * k, 0, 0]), cov) for k in range(3)]
    a = f.step(poses[0])
    assert a.flag == "unfused-only"
    b = f.step(poses[1])
    assert b.flag == "fused" and 0 < b.t[0] < 0.02          # between prediction and pose
    out = f.step(None)                                     # the locator failed: prediction
    assert out.flag == "failed" and np.allclose(out.t, 2 * b.t - a.t)
    far = (np.eye(3), np.array([5.0, 0, 0]), cov)
    assert f.step(far).flag == "outlier"                   # Mahalanobis outlier
    assert f.step(far).flag == "restart"                   # two misses: start over from it


def test_filter_gets_measurements_not_predictions():
    """Fused poses feed the filter; a prediction alone (the locator failed) does not; where
    the locator's pose was an outlier against the fusion's prediction, that pose does."""
    from hybridloc.frontends.cnn.fusion import FusedPose
    from hybridloc.frontends.cnn.locator import LocatorResult
    from hybridloc.frontends.cnn.source import filter_measurements
    I, c = np.eye(3), np.eye(6) * 1e-4
    loc = [LocatorResult(True, I, np.full(3, k), c * (k + 1)) for k in range(4)]
    loc[2] = LocatorResult(False, reason="no keyframes")
    fused = [FusedPose(I, np.zeros(3), c, "unfused-only"), FusedPose(I, np.ones(3), c, "fused"),
             FusedPose(I, np.full(3, 9.0), c, "failed"),
             FusedPose(I, np.full(3, 8.0), c, "outlier")]
    z = filter_measurements(loc, fused)
    assert np.allclose(z[0][1], 0) and np.allclose(z[1][1], 1) and z[2] is None
    assert np.allclose(z[3][1], 3) and np.allclose(z[3][2], c * 4)     # the locator's own pose


def test_train_and_run_images_cli(rendered, tmp_path):
    _, _, syn = rendered
    model = tmp_path / "model"
    assert main(["train", "--data", str(syn / "train"), "--out", str(model), "--epochs", "1",
                 "--pairs", "64", "--width", "0.125", "--quiet"]) == 0
    meta = json.loads((model / "model.json").read_text())
    assert meta["history"][0]["pairs_per_second"] > 0 and (model / "checkpoint.pt").exists()
    # resume: a second call with more epochs continues from epoch 1
    assert main(["train", "--data", str(syn / "train"), "--out", str(model), "--epochs", "2",
                 "--pairs", "64", "--width", "0.125", "--quiet"]) == 0
    assert [h["epoch"] for h in json.loads((model / "model.json").read_text())["history"]] == [1, 2]
    out = tmp_path / "run"
    assert main(["run", "--images", str(syn / "query"), "--model", str(model), "--motion",
                 "constant-velocity", "--preset", "cnn", "--backend", "isam2", "--out", str(out),
                 "--quiet"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    names = set(doc["runs"][0]["streams"])
    assert {"cnn_unfused", "cnn_fused", "pf", "isam2_causal", "isam2_lagged"} <= names
    assert {"cnn_descriptor", "cnn_matching", "cnn_refinement"} <= set(doc["timings_ms_per_frame"])
    # a working locator localizes most rendered queries even with this two-minute model
    # (measured 0.325 here, 0.03 in the demo); a 99% failure must not pass
    assert doc["info"]["locator_failure_rate"] < 0.5
    # the filter's measurements: every frame but those where the locator failed
    flags = doc["info"]["fusion_flags"]
    assert doc["info"]["filter_measurements"] == doc["info"]["frames"] - \
        sum(flags.get(k, 0) for k in ("failed", "none"))
    # without --preset an --images run takes the cnn preset
    out2 = tmp_path / "run2"
    assert main(["run", "--images", str(syn / "query"), "--model", str(model), "--backend",
                 "none", "--cnn-select", "first", "--cnn-candidates", "2", "--cnn-refine",
                 "gtsam", "--out", str(out2), "--quiet"]) == 0
    toml = (out2 / "config.toml").read_text()
    assert 'preset = "cnn"' in toml and 'cnn_select = "first"' in toml
    assert 'cnn_refine = "gtsam"' in toml
    # no --motion on a folder with depth: RGB-D odometry, whose default graph takes measurement
    # priors; 18 measured frames are too few to measure their error model: the posteriors, as
    # config.toml records
    assert 'source = "vo"' in toml and 'priors = "posterior"' in toml
    assert "cnn_candidates = 2" in toml
    assert 'cnn_select = "fuse"' in (out / "config.toml").read_text()
    assert "cnn_feature_width = 320" in (out / "config.toml").read_text()
    assert 'cnn_refine = "schur"' in (out / "config.toml").read_text()
    assert main(["run", "--images", str(syn / "query"), "--model", str(model), "--backend",
                 "none", "--cnn-feature-width", "8", "--out", str(tmp_path / "bad"),
                 "--quiet"]) == 2
    assert main(["run", "--images", str(syn / "query"), "--model", str(model), "--backend",
                 "none", "--cnn-candidates", "0", "--out", str(tmp_path / "bad"), "--quiet"]) == 2
    # another network configuration in the same model folder is refused
    res = main(["train", "--data", str(syn / "train"), "--out", str(model), "--epochs", "3",
                "--pairs", "64", "--width", "0.25", "--quiet"])
    assert res == 2


def test_bad_images_and_models(rendered, tmp_path):
    _, _, syn = rendered
    from hybridloc.frontends.cnn.training import load_model
    with pytest.raises(InputError, match="model folder"):
        load_model(tmp_path)
    small = tmp_path / "small"
    synthesize(small, SynthConfig(frames=10, width=160, height=120), progress=False)
    model = tmp_path / "m"
    main(["train", "--data", str(syn / "train"), "--out", str(model), "--epochs", "1",
          "--pairs", "32", "--width", "0.125", "--quiet"])
    from hybridloc.frontends.cnn.source import CNNMeasurements
    with pytest.raises(InputError, match="160x120, the model's training images 320x240"):
        CNNMeasurements(small / "query", model).load()
    with pytest.raises(ConfigError):
        from hybridloc.frontends.cnn.source import CNNConfig
        CNNMeasurements(syn / "query", model, CNNConfig(feed="both")).load()


def test_a_model_folder_moves_with_its_training_data(rendered, tmp_path):
    """The model records its training images relative to itself: the demo trains into a
    staging folder it renames at the end, and an absolute path named the staging folder (a
    rerun from the demo's config.toml then found no training images)."""
    import shutil

    from hybridloc.frontends.cnn.training import load_model
    _, _, syn = rendered
    staged = tmp_path / ".staging"
    shutil.copytree(syn / "train", staged / "data" / "train")
    train_net(staged / "data" / "train", staged / "model",
              cfg=TrainConfig(epochs=1, pairs_per_epoch=32, seed=0), progress=False)
    final = tmp_path / "final"
    staged.rename(final)
    m = load_model(final / "model")
    assert m.data.resolve() == (final / "data" / "train").resolve() and m.data.is_dir()
    assert load_model(final / "model", data=syn / "train").data == syn / "train"


def _constant_velocity_poses(n: int, stamps: np.ndarray):
    """Poses of a camera turning and moving at a constant body velocity, at ``stamps`` (s)."""
    xi = np.array([0.02, -0.01, 0.3, 0.5, 0.1, -0.2])        # per second, gtsam chart
    return [G.retract(np.eye(3), np.zeros(3), xi * s) for s in stamps[:n]]


def test_fusion_predicts_over_each_frame_s_own_interval():
    # a constant velocity in time, sampled unevenly (a frame skipped at 0.3 s): with the
    # timestamps the prediction of the frame after the gap is the true pose, without them it
    # repeats the last interval's motion and falls short
    stamps = np.array([0.0, 0.1, 0.2, 0.4])
    poses = _constant_velocity_poses(4, stamps)
    tiny = 1e-12 * np.eye(6)                   # the locator's poses, all but exact
    wide = 1e-2 * np.eye(6)                    # the prediction's noise: every pose is let in
    timed, frames = MotionFusion(wide), MotionFusion(wide)
    for k in range(3):
        assert timed.step((*poses[k], tiny), stamps[k]).flag in ("unfused-only", "fused")
        frames.step((*poses[k], tiny))
    R, t, _ = timed.predict(stamps[3])
    assert np.allclose(R, poses[3][0], atol=1e-7) and np.allclose(t, poses[3][1], atol=1e-7)
    R1, t1, _ = frames.predict()
    assert np.linalg.norm(t1 - poses[3][1]) > 0.05
    # the process noise is stated per 0.1 s, grows as the cube of a longer interval and
    # stays at its floor for a shorter one
    Q = np.diag([1e-4] * 3 + [4e-4] * 3)
    f = MotionFusion(Q)
    f.step((*poses[0], tiny), 0.0)
    assert np.allclose(f.predict(0.1)[2], tiny + Q, rtol=1e-9)
    assert np.allclose(f.predict(0.2)[2], tiny + 8 * Q, rtol=1e-9)
    assert np.allclose(f.predict(1 / 30)[2], tiny + Q, rtol=1e-9)
    assert np.allclose(f.predict()[2], tiny + Q, rtol=1e-9)      # no time: one frame


def test_fusion_at_the_reference_interval_is_the_fusion_by_frames(rng):
    # at 10 Hz the timed fusion is the frame-counting one, flag for flag and pose for pose
    stamps = 5000.0 + 0.1 * np.arange(12)
    poses = _constant_velocity_poses(12, stamps)
    Q = np.diag([1e-4] * 3 + [1e-4] * 3)
    cov = np.diag([1e-4] * 3 + [1e-4] * 3)
    a, b = MotionFusion(Q), MotionFusion(Q)
    for k, (R, t) in enumerate(poses):
        z = None if k == 6 else G.retract(R, t, rng.normal(scale=0.01, size=6))
        za = None if z is None else (*z, cov)
        fa, fb = a.step(za, stamps[k]), b.step(za)
        assert fa.flag == fb.flag
        if fa.R is not None:
            assert np.allclose(fa.R, fb.R, atol=1e-9) and np.allclose(fa.t, fb.t, atol=1e-9)


def test_fusion_starts_afresh_on_a_new_segment():
    f = MotionFusion(np.diag([1e-4] * 6))
    cov = np.diag([1e-4] * 6)
    f.step((np.eye(3), np.zeros(3), cov), 0.0)
    f.step((np.eye(3), np.array([0.02, 0, 0]), cov), 0.1)
    far = (np.eye(3), np.array([5.0, 0, 0]), cov)              # another sequence's start
    assert f.step(far, 0.2, segment=1).flag == "unfused-only"
    assert f.step(None, 0.3, segment=1).flag == "failed" and f.step(None, 0.4, 2).flag == "none"
