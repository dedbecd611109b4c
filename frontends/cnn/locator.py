"""The geometric locator of the CNN frontend: from a retrieved training frame to the query's
"unfused" camera pose with a 6x6 covariance.

1. Keyframes: about 7 training frames around the retrieved one whose poses score well on a
   baseline of about 0.1 m and a small viewing-angle difference.
2. SIFT (OpenCV) on the image halved by ``cv2.pyrDown`` until it is at most ``feature_width``
   pixels wide (OpenCV's SIFT doubles its input, so on a 640x480 camera image the full
   resolution adds only the finest, least repeatable scales; keypoints are mapped back to the
   full image's pixels), matches query-keyframe with a ratio test, outliers removed by a fundamental
   matrix (RANSAC); a keyframe with too few matches is dropped; fewer than 3 keyframes: failure.
   A candidate whose retrieved frame itself has too few ratio-test matches is dropped before
   its other keyframes are matched (``require_retrieved``).
3. Feature tracks seen by the query and at least two keyframes are triangulated from the
   keyframes' known poses (linear multi-view DLT, so the points are metric); points with a mean
   reprojection error of 5 px or more, or behind a keyframe, are dropped.
4. The query pose: ``solvePnPRansac`` from the retrieved frame's pose, then refinement of the
   reprojection error with a Huber loss (1 px): projection factors with the points as
   variables held by priors from their triangulation, solved by Levenberg-Marquardt on the
   pose's Schur complement (``refine="schur"``, :mod:`.refinement`) or as the same graph in
   gtsam (``refine="gtsam"``, the reference it is tested against), or OpenCV's
   Levenberg-Marquardt for the pose alone (``refine="opencv"``). The covariance is the pose's
   marginal in that graph at the result (gtsam's ``Marginals``), in gtsam's [rotation,
   translation] body chart.

Poses are camera-to-world, camera frame as TUM/gtsam (x right, y down, z forward).
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable

import cv2
import gtsam
import numpy as np

from hybridloc.defaults import CNN_REFINE
from hybridloc.errors import ConfigError
from hybridloc.frontends.cnn.refinement import gtsam_graph, point_sigmas, refine_pose
from hybridloc.io.camera import Camera
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import from_pose3, inverse, rotation_angle

STAGES = ("matching", "triangulation", "refinement")


#: ``LocatorConfig.pnp_minimal``: the solver of PnP RANSAC's samples (and of its final fit).
PNP_MINIMAL = {"ap3p": cv2.SOLVEPNP_AP3P, "iterative": cv2.SOLVEPNP_ITERATIVE}
FUNDAMENTAL = ("usac", "ransac")
#: ``LocatorConfig.refine``: the graph solved on its Schur complement in numpy
#: (:mod:`.refinement`), the same graph in gtsam (the reference), or OpenCV's LM for the pose
#: with the covariance of the graph at its result.
REFINE = CNN_REFINE


@dataclass(frozen=True)
class LocatorConfig:
    """Settings of :class:`GeometricLocator`. ``feature_width``: SIFT runs on the image halved
    until it is at most this wide (keypoints in full-image pixels). The pixel thresholds
    (``ransac_px``, ``pnp_px``, ``max_reprojection``, ``huber_px``) are in full-image pixels:
    the same whatever level the features come from (measured on TUM fr1/rpy and a rendered
    640x480 room: thresholds scaled with the level were faster and less accurate)."""

    n_keyframes: int = 7
    baseline: float = 0.1
    max_keyframe_dist: float = 1.0
    max_keyframe_deg: float = 30.0
    n_features: int = 1500
    ratio: float = 0.8
    ransac_px: float = 1.0
    ransac_iters: int = 300
    min_matches: int = 20
    min_keyframes: int = 3
    max_reprojection: float = 5.0
    pnp_px: float = 3.0
    min_points: int = 12
    huber_px: float = 1.0
    refine: str = CNN_REFINE[0]
    require_retrieved: bool = True
    feature_width: int = 320
    fundamental: str = "usac"
    pnp_minimal: str = "ap3p"

    def __post_init__(self) -> None:
        if self.feature_width < 16:
            raise ConfigError(f"feature_width must be at least 16 pixels, got "
                              f"{self.feature_width}")
        for name, allowed in (("fundamental", FUNDAMENTAL), ("pnp_minimal", PNP_MINIMAL),
                              ("refine", REFINE)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}, got "
                                  f"{getattr(self, name)!r}")


def usac_fundamental_params(cfg: "LocatorConfig") -> "cv2.UsacParams":
    """OpenCV USAC settings that make it plain RANSAC (uniform samples, inlier count, no local
    optimisation or polishing) with ``FM_RANSAC``'s threshold: that bounds the larger of the
    two point-to-epipolar-line distances, USAC bounds the Sampson distance, which is about that
    over sqrt(2) when both points carry the error."""
    p = cv2.UsacParams()
    p.threshold = cfg.ransac_px / np.sqrt(2.0)
    p.confidence = 0.999
    p.maxIterations = cfg.ransac_iters
    p.loMethod = cv2.LOCAL_OPTIM_NULL
    p.score = cv2.SCORE_METHOD_RANSAC
    p.sampler = cv2.SAMPLING_UNIFORM
    p.final_polisher = cv2.NONE_POLISHER
    p.isParallel = False
    return p


def pyramid_levels(width: int, feature_width: int) -> int:
    """How many times an image ``width`` pixels wide is halved (``cv2.pyrDown``) before its SIFT
    features are extracted: the fewest that leave it at most ``feature_width`` wide."""
    levels = 0
    while width > feature_width:
        width = (width + 1) // 2
        levels += 1
    return levels


@dataclass
class Features:
    """Undistorted keypoint positions (N, 2) in pixels and SIFT descriptors (N, 128)."""

    pts: np.ndarray
    desc: np.ndarray


@dataclass
class LocatorResult:
    """``ok``; the pose ``(R, t)`` (camera-to-world) and ``cov`` (6x6, gtsam chart) when ok;
    ``reason`` when not; counts and per-stage seconds; ``agreeing``: how many retrieval
    candidates' poses were fused into this one (the CNN frontend's ``select="fuse"``)."""

    ok: bool
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    cov: np.ndarray | None = None
    reason: str = ""
    keyframes: list[int] = field(default_factory=list)
    n_points: int = 0
    n_inliers: int = 0
    seconds: dict[str, float] = field(default_factory=dict)
    agreeing: int = 1


def sift_keypoints(gray: np.ndarray, sift, levels: int = 0
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """SIFT of ``gray`` halved ``levels`` times (``cv2.pyrDown``): keypoints ``(N, 2)`` in
    pixels of the full image as it is (``pyrDown``'s pixel ``x`` is centred on the full image's
    ``2x``; not undistorted) and descriptors ``(N, 128)`` (None without keypoints)."""
    img = gray
    for _ in range(levels):
        img = cv2.pyrDown(img)
    kp, desc = sift.detectAndCompute(img, None)
    pts = np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2) * float(2 ** levels)
    return pts, desc


def extract(gray: np.ndarray, camera: Camera, sift, levels: int = 0) -> Features:
    """:func:`sift_keypoints` as :class:`Features`, the keypoints undistorted when the camera
    has distortion."""
    pts, desc = sift_keypoints(gray, sift, levels)
    if desc is None or not len(pts):
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32))
    if any(camera.dist):
        pts = cv2.undistortPoints(pts[:, None], camera.K, np.array(camera.dist),
                                  P=camera.K)[:, 0].astype(np.float64)
    return Features(pts, desc)


def ratio_test_matches(q: np.ndarray, ks: list[np.ndarray], ratio: float
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Lowe's ratio test of query descriptors ``q`` (N, D) against each descriptor set in
    ``ks``: for each set, the indices ``(query, set)`` of the query descriptors whose nearest L2
    neighbour in the set is closer than ``ratio`` times the second nearest. One matrix product
    for all sets, laid out set-major so that each set's rows are contiguous; a set with fewer
    than two descriptors gives no matches."""
    empty = (np.zeros(0, int), np.zeros(0, int))
    if len(q) < 2 or not ks:
        return [empty for _ in ks]
    q = np.asarray(q, np.float32)
    K = np.concatenate([np.asarray(k, np.float32).reshape(-1, q.shape[1]) for k in ks])
    # squared distances up to the query's own |q|^2, which no minimum over a set depends on
    d2 = (K * K).sum(1)[:, None] - 2.0 * (K @ q.T)
    qq = (q * q).sum(1)
    cols = np.arange(len(q))
    out, s0 = [], 0
    for k in ks:
        s1 = s0 + len(k)
        if s1 - s0 < 2:
            out.append(empty)
            s0 = s1
            continue
        block = d2[s0:s1]
        nearest = block.argmin(0)
        d_first = block[nearest, cols] + qq
        block[nearest, cols] = np.inf
        d_second = block.min(0) + qq
        keep = np.sqrt(np.maximum(d_first, 0.0)) < ratio * np.sqrt(np.maximum(d_second, 0.0))
        out.append((cols[keep], nearest[keep]))
        s0 = s1
    return out


def select_keyframes(poses: Trajectory, r: int, cfg: LocatorConfig,
                     exclude: np.ndarray | None = None) -> list[int]:
    """Training frames around frame r: within the distance and angle limits, ranked by
    ``|d - baseline| / baseline + angle / max_angle`` (the retrieved frame itself included);
    none that ``exclude`` masks."""
    d = np.linalg.norm(poses.t - poses.t[r], axis=1)
    ang = np.degrees(rotation_angle(np.swapaxes(poses.R, 1, 2) @ poses.R[r]))
    ok = (d < cfg.max_keyframe_dist) & (ang < cfg.max_keyframe_deg)
    if exclude is not None:
        ok &= ~exclude
    score = np.abs(d - cfg.baseline) / cfg.baseline + ang / cfg.max_keyframe_deg
    score[r] = -1.0
    idx = np.flatnonzero(ok)
    return [int(i) for i in idx[np.argsort(score[idx])][:cfg.n_keyframes]]


def projection_matrices(R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``K [R^T | -R^T t]`` for camera-to-world poses (N, 3, 3), (N, 3) -> (N, 3, 4)."""
    Rw, tw = inverse(R, t)
    return K @ np.concatenate([Rw, tw[..., None]], -1)


def triangulate(P: np.ndarray, uv: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Linear multi-view triangulation (DLT), batched: ``P (K, 3, 4)`` projection matrices,
    ``uv (T, K, 2)`` observations, ``seen (T, K)`` which views observe each track.
    Returns points (T, 3). Rows of unseen views are zero, which leaves the SVD solution as is."""
    u, v = uv[..., 0:1], uv[..., 1:2]
    A1 = u * P[None, :, 2] - P[None, :, 0]
    A2 = v * P[None, :, 2] - P[None, :, 1]
    A = np.concatenate([A1, A2], 1) * np.concatenate([seen, seen], 1)[..., None]
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1]
    return X[:, :3] / X[:, 3:4]


def reprojection(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (T, K, 2) and depths (T, K) of points X (T, 3) in cameras P (K, 3, 4)."""
    Xh = np.concatenate([X, np.ones((len(X), 1))], 1)
    x = np.einsum("kij,tj->tki", P, Xh)
    return x[..., :2] / x[..., 2:3], x[..., 2]


class GeometricLocator:
    """Localizes query images against posed training images (the database's frames)."""

    def __init__(self, poses: Trajectory, image: Callable[[int], np.ndarray], camera: Camera,
                 config: LocatorConfig = LocatorConfig(), cache: int = 2048) -> None:
        self.poses, self.image, self.camera, self.cfg = poses, image, camera, config
        # precise upscale: OpenCV's legacy doubling shifts every keypoint by a quarter pixel of
        # the extraction image (half a pixel of a 640x480 image matched at 320x240)
        self.sift = cv2.SIFT_create(nfeatures=config.n_features,  # type: ignore[attr-defined]
                                    enable_precise_upscale=True)
        self.levels = pyramid_levels(camera.width, config.feature_width)
        self._usac = usac_fundamental_params(config)
        self._cache: OrderedDict[int, Features] = OrderedDict()
        self._cache_size = cache
        self._lock = threading.Lock()

    def extract(self, gray: np.ndarray) -> Features:
        """SIFT features of a full-resolution grey image, at the extraction level."""
        return extract(gray, self.camera, self.sift, self.levels)

    def features(self, i: int) -> Features:
        """Features of training frame i (cached; safe to call from several threads)."""
        with self._lock:
            if i in self._cache:
                self._cache.move_to_end(i)
                return self._cache[i]
        f = self.extract(self.image(i))
        with self._lock:
            self._cache[i] = f
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return f

    def precompute(self, n: int, progress: bool = False) -> float:
        """Extract the features of training frames ``0..n-1`` now (the map's one-time cost,
        kept out of the per-frame timings); returns the seconds it took."""
        t0 = time.perf_counter()
        self._cache_size = max(self._cache_size, n)
        it = range(n)
        if progress:
            from tqdm import tqdm
            it = tqdm(it, desc="database features", unit="frame", leave=False, delay=1.0)
        for i in it:
            self.features(i)
        return time.perf_counter() - t0

    def _ratio_matches(self, q: Features, ks: list[Features]
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per keyframe, query and keyframe keypoint indices of the matches that pass the ratio
        test (nearest over second-nearest L2 descriptor distance), all keyframes in one matrix
        product: the same matches as OpenCV's brute-force ``knnMatch(k=2)``."""
        return ratio_test_matches(q.desc, [k.desc for k in ks], self.cfg.ratio)

    def _fit_f(self, q: Features, k: Features, qi: np.ndarray, ki: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """The matches among ``qi, ki`` that fit one fundamental matrix (``fundamental``: OpenCV's
        USAC framework as plain RANSAC, or the classic ``FM_RANSAC``)."""
        a, b = q.pts[qi], k.pts[ki]
        mask = None
        if self.cfg.fundamental == "usac":
            try:
                _, mask = cv2.findFundamentalMat(a, b, self._usac)
            except cv2.error:
                # OpenCV 5.1's USAC asserts on some degenerate samples: the classic one decides
                mask = None
        if mask is None:
            _, mask = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, self.cfg.ransac_px, 0.999,
                                             self.cfg.ransac_iters)
        if mask is None:
            return np.zeros(0, int), np.zeros(0, int)
        ok = mask.ravel().astype(bool)
        return qi[ok], ki[ok]

    def locate(self, gray: np.ndarray, retrieved: int, query: Features | None = None,
               exclude: np.ndarray | None = None) -> LocatorResult:
        """The query's pose from the keyframes around training frame ``retrieved`` (none that
        ``exclude`` masks)."""
        cfg, cam = self.cfg, self.camera
        secs = {s: 0.0 for s in STAGES}
        t0 = time.perf_counter()
        q = query if query is not None else self.extract(gray)
        kfs = select_keyframes(self.poses, retrieved, cfg, exclude)
        # the fundamental matrix cannot leave more inliers than there are ratio-test matches:
        # keyframes below min_matches are out before RANSAC, and so is the whole candidate
        # when fewer than min_keyframes remain (a wrong place costs the ratio tests only)
        need = max(8, cfg.min_matches)
        ratio = []
        if cfg.require_retrieved and kfs:
            # kfs[0] is the retrieved frame: a candidate whose own image does not match the
            # query is a wrong place, and its other keyframes are not worth matching
            ratio = self._ratio_matches(q, [self.features(kfs[0])])
            if len(ratio[0][0]) < need:
                secs["matching"] = time.perf_counter() - t0
                return LocatorResult(False, reason=f"the retrieved frame has "
                                     f"{len(ratio[0][0])} ratio-test matches (< {need})",
                                     seconds=secs)
        ratio += self._ratio_matches(q, [self.features(j) for j in kfs[len(ratio):]])
        kept = [(j, qi, ki) for j, (qi, ki) in zip(kfs, ratio) if len(qi) >= need]
        obs: dict[int, dict[int, np.ndarray]] = {}
        used = []
        for j, qi, ki in (kept if len(kept) >= cfg.min_keyframes else []):
            f = self.features(j)
            qi, ki = self._fit_f(q, f, qi, ki)
            if len(qi) < cfg.min_matches:
                continue
            used.append(j)
            for a, b in zip(qi, ki):
                obs.setdefault(int(a), {})[j] = f.pts[b]
        secs["matching"] = time.perf_counter() - t0
        if len(used) < cfg.min_keyframes:
            return LocatorResult(False, reason=f"only {len(used)} keyframe(s) with "
                                 f">= {cfg.min_matches} matches", keyframes=used, seconds=secs)
        t1 = time.perf_counter()
        tracks = [a for a, o in obs.items() if len(o) >= 2]
        if len(tracks) < cfg.min_points:
            return LocatorResult(False, reason=f"{len(tracks)} tracks seen by two keyframes",
                                 keyframes=used, seconds=secs)
        col = {j: c for c, j in enumerate(used)}
        uv = np.zeros((len(tracks), len(used), 2))
        seen = np.zeros((len(tracks), len(used)))
        for r, a in enumerate(tracks):
            for j, p in obs[a].items():
                uv[r, col[j]] = p
                seen[r, col[j]] = 1
        P = projection_matrices(self.poses.R[used], self.poses.t[used], cam.K)
        X = triangulate(P, uv, seen)
        px, z = reprojection(P, X)
        err = np.linalg.norm(px - uv, axis=-1) * seen
        mean_err = err.sum(1) / seen.sum(1)
        front = ((z > 0.05) | (seen == 0)).all(1)
        keep = (mean_err < cfg.max_reprojection) & front & np.isfinite(X).all(1)
        X, mean_err = X[keep], mean_err[keep]
        q_uv = q.pts[np.array(tracks)[keep]] if keep.any() else np.zeros((0, 2))
        secs["triangulation"] = time.perf_counter() - t1
        if len(X) < cfg.min_points:
            return LocatorResult(False, reason=f"{len(X)} points after triangulation",
                                 keyframes=used, seconds=secs)
        t2 = time.perf_counter()
        res = self._pose(X, q_uv, mean_err, retrieved)
        secs["refinement"] = time.perf_counter() - t2
        res.keyframes, res.n_points, res.seconds = used, len(X), secs
        return res

    def _pose(self, X: np.ndarray, uv: np.ndarray, tri_err: np.ndarray, retrieved: int
              ) -> LocatorResult:
        cfg, cam = self.cfg, self.camera
        Rw, tw = inverse(self.poses.R[retrieved], self.poses.t[retrieved])
        rvec = cv2.Rodrigues(Rw)[0]
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X, uv, cam.K, None, rvec.copy(), tw.reshape(3, 1).copy(), useExtrinsicGuess=True,
            iterationsCount=200, reprojectionError=cfg.pnp_px, confidence=0.999,
            flags=PNP_MINIMAL[cfg.pnp_minimal])
        if not ok or inl is None or len(inl) < cfg.min_points:
            return LocatorResult(False, reason="PnP RANSAC found too few inliers")
        inl = np.asarray(inl).ravel().astype(np.intp)
        X, uv, tri_err = X[inl], uv[inl], tri_err[inl]
        if cfg.refine == "opencv":
            rvec, tvec = cv2.solvePnPRefineLM(X, uv, cam.K, None, rvec, tvec)
        Rcw = cv2.Rodrigues(rvec)[0]
        R, t = inverse(Rcw, tvec.ravel())
        try:
            if cfg.refine == "gtsam":
                R, t, cov = self._gtsam(X, uv, tri_err, R, t)
            else:           # the same graph on its Schur complement; "opencv": its covariance
                R, t, cov = refine_pose(X, uv, point_sigmas(X, tri_err, R, t, cam.fx), R, t,
                                        (cam.fx, cam.fy, cam.cx, cam.cy), cfg.huber_px,
                                        optimize=cfg.refine == "schur")
        except RuntimeError as e:
            return LocatorResult(False, reason=f"refinement failed: {e}")
        return LocatorResult(True, R, t, cov, n_inliers=len(inl))

    def _gtsam(self, X, uv, tri_err, R, t):
        """Huber (``huber_px``) projection factors on the pose and points held by triangulation
        priors (:func:`.refinement.point_sigmas`), optimized by gtsam's Levenberg-Marquardt;
        returns the pose and its marginal covariance (``refine = "gtsam"``, the reference of
        :func:`.refinement.refine_pose`)."""
        cam = self.camera
        graph, values, xk = gtsam_graph(X, uv, point_sigmas(X, tri_err, R, t, cam.fx), R, t,
                                        (cam.fx, cam.fy, cam.cx, cam.cy), self.cfg.huber_px)
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(30)
        values = gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()
        cov = gtsam.Marginals(graph, values).marginalCovariance(xk)
        Rr, tr = from_pose3(values.atPose3(xk))
        return Rr, tr, 0.5 * (cov + cov.T)


__all__ = ["GeometricLocator", "LocatorConfig", "LocatorResult", "extract", "ratio_test_matches",
           "select_keyframes", "triangulate", "projection_matrices", "reprojection"]
