"""RGB-D visual odometry: the metric relative pose of consecutive frames, with a covariance.

Two estimators, measured against each other (``benchmarks/vo_accuracy.py``):

* **features**: points of frame k-1 back-projected with its depth (undistorted, pinhole
  intrinsics) and found again in frame k, then ``cv2.solvePnPRansac`` (EPnP inside RANSAC) and
  ``cv2.solvePnPRefineLM`` on the inliers. The points are Shi-Tomasi corners tracked by
  pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``, kept where the backward track returns
  to within ``klt_fb_px``: ``tracker = "klt"``, the default) or SIFT keypoints matched by
  Lowe's ratio test (``tracker = "sift"``). KLT costs a fraction of SIFT and is as accurate on
  most pairs, but on fast rotations (10-15 deg per frame in the demo's rooms 4 and 5) a few of
  its pairs are metres off with dozens of consistent inliers. So a KLT pose is kept only where
  the dense search (below, an independent estimator: photometric and depth terms over the
  whole image) confirms it, within the two estimates' stated covariances
  (``klt_confirm_gate``); where the dense search failed or disagrees, the SIFT path decides,
  as with ``tracker = "sift"``.
* **dense**: OpenCV 5's ``cv2.Odometry`` (``RGB_DEPTH``: photometric and ICP terms, coarse to
  fine). Sub-millimetre where it converges, but it starts from the identity and fails or
  converges to a wrong pose on larger motions. It has no convergence test, so its cost
  follows its iteration counts: a cheaper search runs first, and OpenCV's counts only where
  the cheaper pose does not confirm the KLT pose (``VOConfig.dense_first``).

:class:`RGBDOdometry` runs both and keeps the dense pose only where it converged and agrees
with the feature pose (a chi-square gate under the feature fit's covariance): the feature pose
is the check that the dense search found the right basin.

Conventions: the relative pose is ``U = x_{k-1}^-1 x_k`` (camera k in camera k-1's frame,
camera-to-world poses), its covariance 6x6 in gtsam's ``[rotation, translation]`` chart
(``U_true = U Exp(xi)``), what a ``BetweenFactorPose3`` states. The covariance comes from the
feature fit: ``sigma^2 (J^T J)^-1`` with J the Jacobian of the inliers' reprojection residuals
with respect to ``xi`` (central differences) and ``sigma^2`` their variance per coordinate,
plus the points' depth noise, plus a floor for the errors the fit cannot see, learned on posed
training frames (:func:`calibrate_floor`).
"""
from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np

from hybridloc.defaults import CHI2_6DOF_95, CHI2_6DOF_999, VO_DENSE_FIRST
from hybridloc.errors import ConfigError, InputError
from hybridloc.frontends.cnn.locator import pyramid_levels, sift_keypoints
from hybridloc.frontends.vo.result import FAILED_SIGMAS, VOResult, failed_result  # noqa: F401
from hybridloc.io.camera import Camera
from hybridloc.lie.geometry import between, local_coordinates
from hybridloc.numerics import bisect_decreasing, robust_std


@dataclass(frozen=True)
class VOConfig:
    """Settings of :class:`RGBDOdometry`. Depth outside ``[min_depth, max_depth]`` m is unknown.
    ``min_inliers``: fewer PnP inliers is a failure; ``dense``: try ``cv2.Odometry`` and keep
    it where it agrees with the feature pose (Mahalanobis^2 under the feature fit's own
    covariance at most ``agree_gate``, chi-square's 0.95 quantile);
    ``floor_rad``, ``floor_m``: standard deviations per axis added to the fit's covariance for
    what the fit cannot see (calibration, depth-to-colour registration, rolling shutter);
    ``cov_scale``: the factor on the fit's covariance where it is conservative (exact rendered
    depth against the depth-noise model); ``dense_cov_scale``: the same for a pose the dense
    search gave, whose stated covariance also holds the outer product of its difference from
    the feature pose (:meth:`stated_dense_covariance`); all learned on posed frames by
    :func:`calibrate_floor`; ``feature_width``: SIFT runs on the image halved until it is at most
    this wide (keypoints in full-image pixels; see the CNN locator's ``feature_width``; at
    640x480 the SIFT path, which decides the pairs KLT cannot, runs at 320x240: as accurate on
    TUM and on rendered 640x480 rooms, 1.5x faster, docs/PERFORMANCE.md).
    ``dense_width``: the dense search runs on the images halved (``cv2.pyrDown``, depth
    subsampled at the same pixels) until they are at most this wide, with the intrinsics
    halved alike (at 640x480 it costs 2.6x less, 0.4 mm more median error on TUM).
    ``dense_points``: the fraction of a level's pixels the dense search's depth (ICP) term
    samples (OpenCV's ``maxPointsPart``, 0.07 as it comes).
    ``dense_iters``: the dense search's Gauss-Newton iterations per pyramid level, the finest
    level first (OpenCV's order; its length is the number of levels, ``(7, 7, 7, 10)`` as it
    comes). An iteration at the finest level costs about four at the next: the search has no
    convergence test, so its time follows these counts.
    ``dense_first``: cheaper counts (the same form) searched first, or None (one search): the
    full ``dense_iters`` search then runs only where their pose does not confirm the KLT pose,
    to give it a second chance; the dense pose a pair keeps (where it agrees, ``agree_gate``)
    is that of the last search run, also for the SIFT path. The default,
    ``hybridloc.defaults.VO_DENSE_FIRST``, costs about half of ``dense_iters``' search.
    ``tracker``: ``klt`` (the default: corners tracked by Lucas-Kanade and kept where the
    dense search confirms the pose, the SIFT path elsewhere; needs ``dense``) or ``sift``:
    ``klt_confirm_gate``, the largest ``e^T (2 C)^-1 e`` of the difference ``e`` between the
    KLT and dense poses, ``C`` the stated covariance (:meth:`confirm_covariance`: the
    calibrated one, never scaled below the fit's own) of each (chi-square's 0.999 quantile);
    ``klt_corners`` at most, ``klt_window`` px square, ``klt_levels`` pyramid levels above the
    image, ``klt_fb_px`` the largest forward-backward distance of a kept track."""

    n_features: int = 1000
    ratio: float = 0.8
    ransac_px: float = 2.0
    min_inliers: int = 20
    min_depth: float = 0.1
    max_depth: float = 8.0
    dense: bool = True
    agree_gate: float = CHI2_6DOF_95
    floor_rad: float = 0.0
    floor_m: float = 0.0
    cov_scale: float = 1.0
    dense_cov_scale: float = 1.0
    feature_width: int = 320
    dense_width: int = 320
    dense_points: float = 0.07
    dense_iters: tuple[int, ...] = (7, 7, 7, 10)
    dense_first: tuple[int, ...] | None = VO_DENSE_FIRST
    tracker: str = "klt"
    klt_corners: int = 500
    klt_window: int = 15
    klt_levels: int = 3
    klt_fb_px: float = 0.5
    klt_confirm_gate: float = CHI2_6DOF_999

    def __post_init__(self) -> None:
        if self.tracker not in TRACKERS:
            raise ConfigError(f"VOConfig.tracker must be one of {TRACKERS}, got {self.tracker!r}")
        if self.klt_corners < self.min_inliers or self.klt_window < 3 or self.klt_levels < 0 \
                or not self.klt_fb_px > 0 or self.dense_width < 16:
            raise ConfigError("VOConfig: klt_corners >= min_inliers, klt_window >= 3, "
                              "klt_levels >= 0, klt_fb_px > 0 and dense_width >= 16")
        if self.tracker == "klt" and not self.dense:
            raise ConfigError("VOConfig: tracker = 'klt' needs dense = True (the dense search "
                              "is what confirms a KLT pose)")
        if not 0 < self.dense_points <= 1:
            raise ConfigError(f"VOConfig.dense_points must be in (0, 1], got "
                              f"{self.dense_points!r}")
        for name in ("dense_iters", "dense_first"):
            it = getattr(self, name)
            if name == "dense_first" and it is None:
                continue
            if not (isinstance(it, tuple) and 1 <= len(it) <= 8
                    and all(isinstance(i, int) and i >= 1 for i in it)):
                raise ConfigError(f"VOConfig.{name} must be 1 to 8 counts >= 1 (one per "
                                  f"pyramid level, the finest first), got {it!r}")
        if not self.klt_confirm_gate > 0:
            raise ConfigError(f"VOConfig.klt_confirm_gate must be > 0, got "
                              f"{self.klt_confirm_gate!r}")

    def floor_covariance(self) -> np.ndarray:
        """The floor as a covariance (6x6, gtsam chart): ``floor_rad**2`` on each rotation
        axis, ``floor_m**2`` on each translation axis."""
        return np.diag([self.floor_rad ** 2] * 3 + [self.floor_m ** 2] * 3)

    def stated_covariance(self, fit: np.ndarray) -> np.ndarray:
        """The covariance a pose is stated with: the fit's (6x6, gtsam chart) scaled by
        ``cov_scale`` plus the floor per rotation and translation axis."""
        return self.cov_scale * fit + self.floor_covariance()

    def stated_dense_covariance(self, fit: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The covariance a pose of the dense search is stated with, ``d`` its difference from
        the feature pose (gtsam chart): the fit's scaled by ``dense_cov_scale``, the floor,
        and ``d d^T``. The dense pose has no covariance of its own; the feature fit's says how
        well the points determine the motion, and where the two estimates of it differ, at
        least that much is not known (without the term, rendered room 1's query pairs had a
        mean NEES of 14.5, the dense poses 0.5-0.7 mm off reaching 67-75 each:
        docs/RESULTS.md section 6)."""
        return self.dense_cov_scale * fit + np.outer(d, d) + self.floor_covariance()

    def confirm_covariance(self, fit: np.ndarray) -> np.ndarray:
        """The covariance the KLT confirmation gate takes for a pose: the stated one, but never
        scaled below the fit's own. A ``cov_scale`` below 1 is learned on what the odometry
        outputs, mostly dense poses that are more accurate than the KLT pose being checked:
        taken into the gate, it rejected correct KLT poses (sub-millimetre from the dense
        pose) on a fifth to a third of the rendered pairs, which then paid for SIFT."""
        return max(1.0, self.cov_scale) * fit + self.floor_covariance()


TRACKERS = ("klt", "sift")


def ratio_matches(a: tuple[np.ndarray, np.ndarray | None], b: tuple[np.ndarray, np.ndarray | None],
                  ratio: float, min_matches: int) -> tuple[np.ndarray, np.ndarray] | str:
    """Keypoints ``(pixels (N, 2), descriptors)`` of two frames matched by Lowe's ratio test
    (brute force, L2): the matched pixels of each, in order, or why there are too few."""
    (k0, de0), (k1, de1) = a, b
    if de0 is None or de1 is None or len(k0) < min_matches or len(k1) < min_matches:
        return "too few keypoints (a frame without texture?)"
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(de0, de1, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < min_matches:
        return f"{len(good)} ratio-test matches (< {min_matches})"
    return k0[[m.queryIdx for m in good]], k1[[m.trainIdx for m in good]]


def _project(K: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points (N, 3) -> pixels (N, 2)."""
    z = P[:, 2:3]
    return (P[:, :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


#: Standard deviation of a depth reading at depth z (m): ``DEPTH_NOISE * z^2`` (Khoshelham and
#: Elberink 2012, structured-light depth cameras such as the Kinect of TUM RGB-D).
DEPTH_NOISE = 1.425e-3
#: The smallest pixel noise the fit's covariance assumes (px): a perfect fit (two identical
#: frames, rendered images) must not claim an exact motion.
MIN_PIXEL_SIGMA = 0.5


def fit_covariance(K: np.ndarray, X: np.ndarray, uv: np.ndarray, R: np.ndarray, t: np.ndarray
                   ) -> np.ndarray:
    """Covariance (gtsam chart, 6x6) of the relative pose ``U = (R, t)`` (camera k in k-1)
    fitted to points ``X`` (N, 3, camera k-1, back-projected from depth) seen at undistorted
    pixels ``uv`` (N, 2) in frame k, by weighted least squares: each residual's covariance is
    ``sigma_px^2 I`` (the residuals' own variance, at least :data:`MIN_PIXEL_SIGMA`) plus its
    point's depth noise along the viewing ray (:data:`DEPTH_NOISE`) carried through the
    projection; ``cov = (sum_i J_i^T W_i J_i)^-1``. The Jacobians are closed-form: with
    ``P = U^-1 X`` and ``U <- U Exp([w, v])``, ``dP = hat(P) dw - dv`` (tested against central
    differences of the retraction)."""
    P = (X - t) @ R                               # camera k: U^-1 X = R^T (X - t)
    n = len(P)
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    fx, fy = K[0, 0], K[1, 1]
    r0 = np.c_[fx * x / z + K[0, 2], fy * y / z + K[1, 2]] - uv
    # d pixel / d P, (N, 2, 3)
    A = np.zeros((n, 2, 3))
    A[:, 0, 0] = fx / z
    A[:, 0, 2] = -fx * x / z ** 2
    A[:, 1, 1] = fy / z
    A[:, 1, 2] = -fy * y / z ** 2
    J = np.empty((n, 2, 6))
    # A @ hat(P): column j of hat(P) is P x e_j
    J[:, :, 0] = A[:, :, 1] * z[:, None] - A[:, :, 2] * y[:, None]
    J[:, :, 1] = A[:, :, 2] * x[:, None] - A[:, :, 0] * z[:, None]
    J[:, :, 2] = A[:, :, 0] * y[:, None] - A[:, :, 1] * x[:, None]
    J[:, :, 3:] = -A
    sigma2 = max(float((r0 * r0).sum()) / max(1, 2 * n - 6), MIN_PIXEL_SIGMA ** 2)
    # depth noise of each point along its ray (X / z0 in camera k-1, R^T X / z0 in camera k),
    # through the projection: q = sigma_z * A R^T ray, C = sigma2 I + q q^T
    z0 = X[:, 2]
    q = np.einsum("nab,nb->na", A, (X / z0[:, None]) @ R)
    q *= (DEPTH_NOISE * z0 ** 2)[:, None]
    # W = C^-1 by Sherman-Morrison: (I - q q^T / (sigma2 + |q|^2)) / sigma2
    WJ = (J - q[:, :, None] * (np.einsum("na,nai->ni", q, J)
                               / (sigma2 + (q * q).sum(1))[:, None])[:, None, :]) / sigma2
    info = J.reshape(-1, 6).T @ WJ.reshape(-1, 6)
    cov = np.linalg.inv(info)
    return 0.5 * (cov + cov.T)


def iter_counts_arg(counts: tuple[int, ...]) -> np.ndarray:
    """``counts`` as ``cv2.OdometrySettings.setIterCounts`` of OpenCV 5.1 reads them: it takes
    the number of levels from the array's columns and level i's count from the first element
    of row i (a 4x1 array sets one level, a 1x4 one reads past its end), so an n x n int32
    array with the counts in its first column gives exactly ``counts``."""
    n = len(counts)
    a = np.zeros((n, n), np.int32)
    a[:, 0] = counts
    return a


class RGBDOdometry:
    """Frame-to-frame RGB-D odometry over a stream: :meth:`step` takes frame k's grey image
    (uint8) and depth (float metres, 0 unknown) and returns the motion from frame k-1 (None for
    the first frame of a stream)."""

    def __init__(self, camera: Camera, config: VOConfig = VOConfig()) -> None:
        self.camera = camera
        self.cfg = config
        self.K = camera.K.astype(np.float64)
        self.dist = np.array(camera.dist, dtype=np.float64) if any(camera.dist) else None
        # precise upscale: the legacy one shifts keypoints by a quarter pixel (of the level)
        self.sift = cv2.SIFT_create(nfeatures=config.n_features,  # type: ignore[attr-defined]
                                    enable_precise_upscale=True)
        self.levels = pyramid_levels(camera.width, config.feature_width)
        self._thread = ThreadPoolExecutor(1, "hybridloc-dense-vo") if config.dense else None
        self.dense = None
        self.dense_levels = pyramid_levels(camera.width, config.dense_width)
        #: the cheaper search of the cascade (``dense_first``), None without one
        self.dense_first = None
        if config.dense:
            self.dense = self._odometry(config.dense_iters)
            if config.dense_first is not None:
                self.dense_first = self._odometry(config.dense_first)
        #: the previous frame (None at a stream's or segment's start)
        self._prev: _Frame | None = None
        #: whether the last pair took the SIFT path (KLT tracker: its next frame's keypoints
        #: are extracted beside the dense search)
        self._sift_last = False

    def _odometry(self, iters: tuple[int, ...]):
        """``cv2.Odometry`` (RGB_DEPTH) on the dense search's pyramid level, ``iters`` per level."""
        c = self.cfg
        st = cv2.OdometrySettings()
        Kd = self.K.copy()
        Kd[:2] /= 2 ** self.dense_levels     # pyrDown's pixel i is the full image's 2i
        st.setCameraMatrix(Kd.astype(np.float32))
        st.setMinDepth(c.min_depth)
        st.setMaxDepth(c.max_depth)
        st.setMaxPointsPart(c.dense_points)
        st.setIterCounts(iter_counts_arg(iters))
        return cv2.Odometry(cv2.OdometryType_RGB_DEPTH, st, cv2.OdometryAlgoType_COMMON)

    def reset(self) -> None:
        """Forget the previous frame (a new segment starts)."""
        self._prev = None
        self._sift_last = False

    def _check(self, gray: np.ndarray, depth: np.ndarray) -> None:
        h, w = self.camera.height, self.camera.width
        if gray.shape[:2] != (h, w) or depth.shape[:2] != (h, w):
            raise InputError(f"image {gray.shape[1]}x{gray.shape[0]} and depth "
                             f"{depth.shape[1]}x{depth.shape[0]}: both must be the camera's "
                             f"{w}x{h}")

    def step(self, gray: np.ndarray, depth: np.ndarray) -> VOResult | None:
        """The motion from the previous frame to this one (None on the first frame)."""
        self._check(gray, depth)
        t0 = time.perf_counter()
        depth = np.where((depth >= self.cfg.min_depth) & (depth <= self.cfg.max_depth),
                         depth, 0).astype(np.float32)
        prev = self._prev
        # the dense search needs only the two images: it runs on its own thread meanwhile, each
        # frame's pyramids prepared there once for the two pairs (and searches) it is part of
        cur = _Frame(gray, depth)
        dense = None
        if self._thread is not None:
            cur.dense = self._thread.submit(self._prepare, gray, depth)
            if prev is not None:
                dense = _DensePair(self, self._thread, (prev.dense, cur.dense))
            if self.cfg.tracker == "klt":
                # this frame's corners are tracked from at the next pair: found on the
                # odometry's thread after this pair's search, while this thread tracks
                cur.corners = self._thread.submit(self._corners, gray, depth)
        # a frame's SIFT keypoints are extracted at most once: with the KLT tracker when first
        # needed, or here, beside the dense search, while the last pair needed them (the SIFT
        # path decides in runs of fast motion); the keypoints, so the poses, are the same
        if self.cfg.tracker == "sift" or self._sift_last:
            cur.keypoints, cur.descriptors = sift_keypoints(gray, self.sift, self.levels)
        self._prev = cur
        if prev is None:
            return None
        res = self._estimate(prev, cur, dense)
        self._sift_last = res.tracker == "sift" or not res.ok
        res.ms = (time.perf_counter() - t0) * 1e3
        return res

    def _sift(self, frame: _Frame) -> tuple[np.ndarray, np.ndarray | None]:
        if frame.keypoints is None:
            frame.keypoints, frame.descriptors = sift_keypoints(frame.gray, self.sift,
                                                                self.levels)
        return frame.keypoints, frame.descriptors

    def _corners(self, g: np.ndarray, d: np.ndarray) -> np.ndarray | None:
        """Shi-Tomasi corners of a frame where it has depth, (N, 1, 2) float32, or None."""
        c = self.cfg
        p = cv2.goodFeaturesToTrack(g, c.klt_corners, 0.01, 5, mask=(d > 0).astype(np.uint8),
                                    blockSize=5)
        return None if p is None else p.astype(np.float32)

    def _tracks(self, g0: np.ndarray, d0: np.ndarray, g1: np.ndarray,
                p0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Shi-Tomasi corners of frame k-1 with depth (N, 2) and where pyramidal Lucas-Kanade
        finds them in frame k (N, 2), full-image pixels, the tracks that return to within
        ``klt_fb_px`` when tracked back. ``p0``: frame k-1's :meth:`_corners` (None: found
        here). Only the corners tracked forward are tracked back (Lucas-Kanade tracks each
        point on its own: the same tracks as tracking all of them back)."""
        c = self.cfg
        p0 = self._corners(g0, d0) if p0 is None else p0
        if p0 is None or len(p0) < c.min_inliers:
            return np.zeros((0, 2)), np.zeros((0, 2))
        win = (c.klt_window, c.klt_window)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=win,
                                             maxLevel=c.klt_levels, criteria=crit)
        ok = st[:, 0] == 1
        if ok.any():
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(g1, g0, np.ascontiguousarray(p1[ok]), None,
                                                  winSize=win, maxLevel=c.klt_levels,
                                                  criteria=crit)
            ok[ok] = (stb[:, 0] == 1) & \
                (np.linalg.norm(pb[:, 0] - p0[ok, 0], axis=1) < c.klt_fb_px)
        h, w = g1.shape[:2]
        q = p1[:, 0]
        ok &= (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        return p0[ok, 0].astype(np.float64), q[ok].astype(np.float64)

    def _undistort(self, px: np.ndarray) -> np.ndarray:
        return cv2.undistortPoints(px[:, None], self.K, self.dist, P=self.K)[:, 0] \
            if self.dist is not None and len(px) else px

    def _points(self, px: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted pixels of keypoints (full-image pixels ``px``) and their back-projected
        3D points (NaN without depth)."""
        uv = self._undistort(px)
        h, w = depth.shape
        z = depth[np.clip(np.round(px[:, 1]).astype(int), 0, h - 1),
                  np.clip(np.round(px[:, 0]).astype(int), 0, w - 1)].astype(np.float64)
        K = self.K
        X = np.c_[(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z]
        X[z <= 0] = np.nan
        return uv, X

    def _estimate(self, a: _Frame, b: _Frame, dense_job=None) -> VOResult:
        try:
            return self._estimate_features(a, b, dense_job)
        finally:
            if dense_job is not None:
                dense_job.close()

    def _estimate_features(self, a: _Frame, b: _Frame, dense_job) -> VOResult:
        g0, d0 = a.gray, a.depth
        g1 = b.gray
        c = self.cfg
        if not (d0 > 0).any():
            return failed_result("no valid depth in the previous frame")
        if c.tracker == "klt":
            p0, p1 = self._tracks(g0, d0, g1, None if a.corners is None else a.corners.result())
            if len(p0) >= c.min_inliers:
                klt = self._pnp(p0, p1, d0)
                if not isinstance(klt, str):
                    res = self._result(*klt, dense_job, tracker="klt")
                    if res is not None:
                        return res
        matched = ratio_matches(self._sift(a), self._sift(b), c.ratio, c.min_inliers)
        if isinstance(matched, str):
            return failed_result(matched)
        fit = self._pnp(*matched, d0)
        if isinstance(fit, str):
            return failed_result(fit)
        res = self._result(*fit, dense_job, tracker="sift")
        assert res is not None
        return res

    def _pnp(self, px0: np.ndarray, px1: np.ndarray, d0: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | str:
        """The relative pose of frame k (camera k in k-1) from pixels ``px0`` of frame k-1
        (back-projected with its depth ``d0``) seen at ``px1`` in frame k: ``(R, t, X, uv)``
        with the inliers' points and undistorted pixels, or why it failed."""
        c = self.cfg
        _, X0 = self._points(px0, d0)
        uv1 = self._undistort(px1)
        ok = np.isfinite(X0).all(1)
        if ok.sum() < c.min_inliers:
            return f"{int(ok.sum())} matches with depth (< {c.min_inliers})"
        X, uv = X0[ok], uv1[ok]
        found, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, self.K, None,
                                                    reprojectionError=c.ransac_px,
                                                    iterationsCount=200,
                                                    flags=cv2.SOLVEPNP_EPNP)
        if not found or inl is None or len(inl) < c.min_inliers:
            return (f"PnP RANSAC found {0 if inl is None else len(inl)} inliers "
                    f"(< {c.min_inliers})")
        idx = inl[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(X[idx], uv[idx], self.K, None, rvec, tvec)
        Rk, _ = cv2.Rodrigues(rvec)
        R, t = Rk.T, -Rk.T @ tvec[:, 0]          # U = [Rk | tk]^-1: camera k in camera k-1
        return R, t, X[idx], uv[idx]

    def _result(self, R: np.ndarray, t: np.ndarray, X: np.ndarray, uv: np.ndarray, dense_job,
                tracker: str = "sift") -> VOResult | None:
        """The feature pose with its covariance, or the dense pose where it agrees. For a KLT
        pose (``tracker``), None unless the dense search (the cascade's cheaper one, or else
        the full one) converged and its pose lies within ``klt_confirm_gate`` of the feature
        pose under twice the stated covariance. ``dense_job``: the pair's :class:`_DensePair`."""
        c = self.cfg
        try:
            fit = fit_covariance(self.K, X, uv, R, t)
        except np.linalg.LinAlgError:
            fit = np.full((6, 6), np.nan)
        if not (np.isfinite(fit).all() and np.linalg.eigvalsh(fit)[0] > 0):
            return failed_result(f"degenerate PnP fit on {len(X)} inliers (its information "
                                 "matrix is singular)")
        cov = c.stated_covariance(fit)
        res = VOResult(True, R, t, cov, "features", len(X), fit_cov=fit, tracker=tracker)
        if dense_job is None:
            return None if tracker == "klt" else res
        gate_cov = 2.0 * c.confirm_covariance(fit)

        def mahalanobis2(d: tuple[np.ndarray, np.ndarray], cov: np.ndarray) -> float:
            e = local_coordinates(R, t, *d)
            return float(e @ np.linalg.solve(cov, e))

        def confirms(d: tuple[np.ndarray, np.ndarray] | None) -> bool:
            return d is not None and mahalanobis2(d, gate_cov) <= c.klt_confirm_gate

        if tracker == "klt":
            # confirmed by the first search, or else by the full one (the cascade's)
            dense = dense_job.first()
            confirmed = confirms(dense)
            if not confirmed and dense_job.cascade:
                dense = dense_job.full()
                confirmed = confirms(dense)
            if not confirmed:
                return None
        else:
            dense = dense_job.latest()
            if dense is None:
                return res
        # the gate asks whether the dense search found the feature fit's basin: under
        # the fit's own covariance (the calibration changes what is stated, not this)
        if mahalanobis2(dense, fit) <= c.agree_gate:
            Rd, td = dense
            d = local_coordinates(Rd, td, R, t)
            res = VOResult(True, Rd, td, c.stated_dense_covariance(fit, d), "dense", len(X),
                           fit_cov=fit, tracker=tracker, dense_offset=d)
        return res

    def _level(self, g: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A frame's grey image and depth on the dense search's pyramid level."""
        for _ in range(self.dense_levels):
            g, d = cv2.pyrDown(g), d[::2, ::2]
        return g, np.ascontiguousarray(d)

    def _dense(self, g0, d0, g1, d1, odometry=None) -> tuple[np.ndarray, np.ndarray] | None:
        """``cv2.Odometry``'s relative pose (camera k in k-1), or None where it failed; the full
        search unless ``odometry`` names another (the cascade's cheaper one). One pair from its
        images; a stream reuses each frame's prepared pyramids (:meth:`_dense_prepared`, the
        same poses bit for bit)."""
        odometry = self.dense if odometry is None else odometry
        assert odometry is not None
        (g0, d0), (g1, d1) = self._level(g0, d0), self._level(g1, d1)
        ok, Rt = odometry.compute(d0, g0, d1, g1)
        return self._dense_pose(ok, Rt)

    def _prepare(self, g: np.ndarray, d: np.ndarray):
        """The frame as a ``cv2.OdometryFrame`` with its pyramids, as source and as destination
        of a search. Both searches of the cascade share it: they differ in iteration counts
        only, not in what a frame's preparation computes."""
        assert self.dense is not None
        g, d = self._level(g, d)
        frame = cv2.OdometryFrame(depth=d, image=g)
        self.dense.prepareFrame(frame)
        return frame

    def _dense_prepared(self, f0, f1, odometry=None) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`_dense` of two frames of :meth:`_prepare`."""
        odometry = self.dense if odometry is None else odometry
        assert odometry is not None
        ok, Rt = odometry.compute(f0, f1)
        return self._dense_pose(ok, Rt)

    @staticmethod
    def _dense_pose(ok: bool, Rt) -> tuple[np.ndarray, np.ndarray] | None:
        if not ok or Rt is None or not np.isfinite(Rt).all():
            return None
        # cv2.Odometry's Rt maps frame k-1's points into frame k: U is its inverse
        Rk, tk = Rt[:3, :3].astype(np.float64), Rt[:3, 3].astype(np.float64)
        return Rk.T, -Rk.T @ tk


@dataclass
class _Frame:
    """A frame of :class:`RGBDOdometry`'s stream: its grey image and depth (the depth range
    applied), its SIFT keypoints and descriptors (None until needed), its dense search frame
    (a future of :meth:`RGBDOdometry._prepare`; None without the search) and its KLT corners (a
    future of :meth:`RGBDOdometry._corners`; None where they are found when needed)."""

    gray: np.ndarray
    depth: np.ndarray
    keypoints: np.ndarray | None = None
    descriptors: np.ndarray | None = None
    dense: Future | None = None
    corners: Future | None = None


class _DensePair:
    """The dense search of one frame pair, begun on the odometry's thread when the pair
    arrives: the cascade's cheaper search where ``dense_first`` is set, else the full one. The
    full search's pose is computed at most once, when first asked for."""

    def __init__(self, vo: RGBDOdometry, pool: ThreadPoolExecutor, frames: tuple) -> None:
        """``frames``: the futures of the two frames' :meth:`RGBDOdometry._prepare`."""
        self.vo = vo
        self.cascade = vo.dense_first is not None
        # the frames' preparations were submitted to the same one-thread pool before this
        # job, so they are done when it starts
        self._frames = frames
        self._job = pool.submit(self._search, vo.dense_first)
        self._full: list = []

    def _search(self, odometry=None) -> tuple[np.ndarray, np.ndarray] | None:
        f0, f1 = (f.result() for f in self._frames)
        return self.vo._dense_prepared(f0, f1, odometry)

    def first(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The first search's pose (the full search's without a cascade)."""
        return self._job.result()

    def full(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The full ``dense_iters`` search's pose."""
        if not self.cascade:
            return self.first()
        if not self._full:
            self._full.append(self._search())
        return self._full[0]

    def latest(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose of the last search run: the full one's if it ran, else the first's."""
        return self._full[0] if self._full else self.first()

    def close(self) -> None:
        """Never leave the search running: cancelled if not started, else waited for."""
        self._job.cancel() or self._job.result()


@dataclass(frozen=True)
class FloorCalibration:
    """What :func:`calibrate_floor` learned: the floor per axis (rad, m), the scale on the
    fit's covariance of the feature poses and of the dense poses, the pairs it used (of them
    dense), and the mean NEES of those pairs before (the fit's covariance alone) and after."""

    floor_rad: float
    floor_m: float
    cov_scale: float
    pairs: int
    nees_fit: float
    nees_calibrated: float
    dense_cov_scale: float = 1.0
    dense_pairs: int = 0

    def applied(self, config: VOConfig) -> VOConfig:
        """``config`` with this calibration's floor and scales."""
        return replace(config, floor_rad=self.floor_rad, floor_m=self.floor_m,
                       cov_scale=self.cov_scale, dense_cov_scale=self.dense_cov_scale)


#: The mean NEES a calibrated 6-D covariance gives (chi-square with 6 degrees of freedom).
NEES_TARGET = 6.0


def calibrate_floor(ds, config: VOConfig = VOConfig(), max_pairs: int = 150
                    ) -> FloorCalibration:
    """Learn the covariance floor of :class:`RGBDOdometry` on posed frames with depth (a
    training folder), so that the mean NEES of its consecutive pairs is 6. Where the fit's own
    covariance gives more (overconfident: real sensors), a floor is added: its shape is the
    robust variance per axis (1.4826 MAD, squared) of the error ``Log(U^-1 U_gt)`` less the
    fit's median variance on that axis, averaged over the three rotation and the three
    translation axes (where that is zero, the fit's median variances), its size found by
    bisection. Where it gives less (conservative: rendered
    frames with exact depth), the fit's covariance is scaled down instead. This is learned on
    the pairs whose pose is the feature fit's; the pairs whose pose is the dense search's get
    a scale of their own (``dense_cov_scale``, with their difference from the feature pose in
    the stated covariance: :meth:`VOConfig.stated_dense_covariance`), the two estimators'
    errors being their own (:func:`calibration_from_pairs`).

    With ``tracker = "klt"`` the covariance also decides which KLT poses the dense search
    confirms, so the calibration runs twice: on the SIFT path first (its floor is the
    confirmation's covariance), then with the KLT tracker, whose pairs give the floor
    returned."""
    keep = np.flatnonzero(ds.has_pose() & np.array([f.depth is not None for f in ds.frames]))
    if len(keep) < 3:
        raise InputError("the covariance calibration needs posed frames with depth", ds.root)
    sub = ds.subset(keep[:max_pairs + 1])
    stated = replace(config, floor_rad=0.0, floor_m=0.0, cov_scale=1.0, dense_cov_scale=1.0)
    if config.tracker == "klt":
        first = calibrate_floor(ds, replace(config, tracker="sift"), max_pairs)
        stated = first.applied(config)
    gt = sub.poses()
    vo = RGBDOdometry(sub.camera, stated)
    errs, covs, offsets = [], [], []
    for k in range(len(sub)):
        if k > 0 and sub.frames[k].segment != sub.frames[k - 1].segment:
            vo.reset()
        r = vo.step(sub.gray(k), sub.depth(k))
        if r is None or not r.ok or r.fit_cov is None:
            continue
        Rg, tg = between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        errs.append(local_coordinates(r.R, r.t, Rg, tg))
        covs.append(r.fit_cov)
        offsets.append(r.dense_offset)
    if len(errs) < 10:
        raise InputError(f"only {len(errs)} frame pairs gave odometry; the covariance "
                         "calibration needs at least 10", ds.root)
    return calibration_from_pairs(errs, covs, offsets, config)


def calibration_from_pairs(errs: list[np.ndarray], covs: list[np.ndarray],
                           offsets: list[np.ndarray | None], config: VOConfig = VOConfig()
                           ) -> FloorCalibration:
    """:func:`calibrate_floor`'s arithmetic on its pairs: each pair's error ``Log(U^-1 U_gt)``,
    the fit's own covariance and, for a dense pose, its difference from the feature pose (None
    for a feature pose). The feature poses' scale or floor from their pairs (all pairs where
    fewer than 10), then the dense poses' scale from theirs (with the floor and ``d d^T``;
    the feature poses' scale where fewer than 10), each bringing its pairs' mean NEES to 6."""
    is_dense = np.array([d is not None for d in offsets])
    feat = ~is_dense if (~is_dense).sum() >= 10 else np.ones(len(errs), bool)
    e = np.array(errs)
    v = np.array([np.diag(c) for c in covs])

    def nees(idx: np.ndarray, cfg: VOConfig | None) -> float:
        """The mean NEES of the pairs ``idx`` under what ``cfg`` states for each kind of
        pose (None: the fit's own covariance)."""
        out = []
        for i in np.flatnonzero(idx):
            d = offsets[i]
            c = covs[i] if cfg is None else cfg.stated_covariance(covs[i]) if d is None \
                else cfg.stated_dense_covariance(covs[i], d)
            out.append(float(e[i] @ np.linalg.solve(c, e[i])))
        return float(np.mean(out))

    def floored(base: VOConfig, s: float, shape: np.ndarray) -> VOConfig:
        return replace(base, floor_rad=float(np.sqrt(s * shape[0])),
                       floor_m=float(np.sqrt(s * shape[1])))

    fit_feat = nees(feat, None)
    cfg = replace(config, floor_rad=0.0, floor_m=0.0, cov_scale=1.0, dense_cov_scale=1.0)
    if fit_feat < NEES_TARGET:
        # conservative fit: scaled down to the target (the dense/feature gate keeps the fit's
        # own covariance, so the pairs and poses are the same: exact)
        cfg = replace(cfg, cov_scale=fit_feat / NEES_TARGET)
    else:
        robust = robust_std(e[feat]) ** 2
        extra = np.maximum(0.0, robust - np.median(v[feat], 0))
        shape = np.array([extra[:3].mean(), extra[3:].mean()])
        if not shape.any():
            # the robust errors are inside the fit's variances and a few pairs make the mean:
            # the floor takes the shape of the fit's own median variances
            med = np.median(v[feat], 0)
            shape = np.array([med[:3].mean(), med[3:].mean()])
        if shape.any():
            # the floor's size so that the mean NEES over these pairs is chi-square's mean, 6
            # (outlier pairs count: the mean is what a graph pays for)
            base = cfg
            cfg = floored(base, bisect_decreasing(
                lambda s: nees(feat, floored(base, s, shape)), NEES_TARGET), shape)
    cfg = replace(cfg, dense_cov_scale=cfg.cov_scale)
    if is_dense.sum() >= 10:
        base = cfg
        cfg = replace(base, dense_cov_scale=bisect_decreasing(
            lambda s: nees(is_dense, replace(base, dense_cov_scale=s)), NEES_TARGET))
    everything = np.ones(len(errs), bool)
    return FloorCalibration(cfg.floor_rad, cfg.floor_m, cfg.cov_scale, len(errs),
                            nees(everything, None), nees(everything, cfg),
                            cfg.dense_cov_scale, int(is_dense.sum()))


def calibrated_odometry(train, camera: Camera, config: VOConfig = VOConfig()
                        ) -> tuple[RGBDOdometry, FloorCalibration]:
    """An :class:`RGBDOdometry` for ``camera`` with its covariance calibrated on the posed
    frames with depth of ``train`` (:func:`calibrate_floor`), and the calibration."""
    cal = calibrate_floor(train, config)
    return RGBDOdometry(camera, cal.applied(config)), cal
