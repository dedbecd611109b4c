"""Monocular visual odometry: the rotation and the translation *direction* of consecutive
frames, with a covariance. The scale is not observed.

SIFT keypoints (on the pyramid level at most ``feature_width`` wide, as the CNN locator's) of
frame k-1 and frame k are matched by Lowe's ratio test; ``cv2.findEssentialMat`` (USAC) and
``cv2.recoverPose`` give the relative pose up to scale, the decompositions of the homography
(``cv2.decomposeHomographyMat``) the other candidates a dominant plane allows; each is refined
on the inliers' Sampson distances in pixels over gtsam's ``EssentialMatrix`` chart, the ones
with their points in front of both cameras (cheirality) kept, and Torr's GRIC decides whether
the translation shows at all (else the pair is rotation only). The fit's Gauss-Newton
covariance, widened where the matches allow two poses, gives its uncertainty.

Conventions: the relative pose is ``U = x_{k-1}^-1 x_k`` (camera k in camera k-1's frame,
camera-to-world poses); ``R`` its rotation, ``t`` the unit direction of its translation (in
camera k-1's frame). ``essential_cov`` is 5x5 in gtsam's ``EssentialMatrix`` chart:
``[rotation (3, body, R Exp(w)), direction (2, the Unit3 tangent basis of t)]``, what the
graph's scale-free factor between the two poses states
(:func:`hybridloc.backends.factors.essential_constraint`).

Where the translation is too small to show (a camera turning on the spot, two identical
frames), the direction is not observed: the result is rotation only (``method="rotation"``),
its rotation fitted to the matched bearings, its covariance 6x6 with a wide translation block
(the motion source supplies the translation from the filter's own recent speed).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import cv2
import gtsam
import numpy as np

from hybridloc.errors import InputError
from hybridloc.frontends.cnn.locator import pyramid_levels, sift_keypoints
from hybridloc.frontends.vo.rgbd import (
    FAILED_SIGMAS,
    MIN_PIXEL_SIGMA,
    VOResult,
    failed_result,
    ratio_matches,
)
from hybridloc.io.camera import Camera
from hybridloc.lie.geometry import between, hat, so3_log, to_essential
from hybridloc.numerics import bisect_decreasing, robust_std


@dataclass(frozen=True)
class MonoConfig:
    """Settings of :class:`MonoOdometry`. ``ransac_px``: the essential matrix's RANSAC
    threshold (px); ``min_inliers``: fewer is a failure; ``max_direction_std``: a translation
    direction whose fitted standard deviation (rad, the larger axis) exceeds this is not
    observed (rotation only: 0.35 rad, 20 degrees, already says little about where the camera
    went); ``min_front``: the fraction of inliers that must triangulate in front of both
    cameras (else the pose is the ambiguous one of a near-zero baseline: rotation only);
    ``cov_scale``, ``floor_rad``, ``floor_dir``: the factor on the fit's covariance and the
    standard deviations (rad) added per rotation and direction axis for what the fit cannot
    see (rolling shutter, blur, calibration), learned on posed frames by
    :func:`calibrate_mono`; ``feature_width``: as :class:`~hybridloc.frontends.vo.rgbd.VOConfig`
    (320, the CNN locator's: on TUM's 640x480 frames the rotation is as accurate, 0.69 degrees
    median, at half the time, 45 against 91 ms per frame).
    """

    n_features: int = 1000
    ratio: float = 0.8
    ransac_px: float = 2.0
    min_inliers: int = 20
    max_direction_std: float = 0.35
    min_front: float = 0.9
    cov_scale: float = 1.0
    floor_rad: float = 0.0
    floor_dir: float = 0.0
    feature_width: int = 320


def essential_error(R: np.ndarray, d: np.ndarray, R_true: np.ndarray, t_true: np.ndarray
                    ) -> np.ndarray:
    """The 5-D error ``localCoordinates`` of the true relative motion's essential matrix at the
    estimate ``(R, d)`` (what :attr:`VOResult.essential_cov` describes)."""
    return np.asarray(to_essential(R, d).localCoordinates(to_essential(R_true, t_true)))


def sampson_distances(va: np.ndarray, vb: np.ndarray, M: np.ndarray, focal: float
                      ) -> np.ndarray:
    """The signed Sampson distances (px, ``focal`` px per normalized unit) of the matches
    ``va`` (frame k-1) and ``vb`` (frame k), homogeneous normalized points (N, 3), to the
    essential matrix ``M`` (``va^T M vb = 0``): the first-order geometric error."""
    la, lb = vb @ M.T, va @ M                     # epipolar lines of the other view
    den = np.sqrt(la[:, 0] ** 2 + la[:, 1] ** 2 + lb[:, 0] ** 2 + lb[:, 1] ** 2)
    return focal * np.einsum("ni,ni->n", va, la) / np.maximum(den, 1e-12)


def essential_matrix_derivatives(E: "gtsam.EssentialMatrix") -> np.ndarray:
    """``dM/dxi`` (5, 3, 3) of the matrix ``M = [d]x R`` of ``E.retract(xi)`` at ``xi = 0``
    (gtsam's chart: ``R Exp(omega)``, the direction moved along its ``Unit3`` basis ``B``):
    ``[d]x R [e_i]x`` for the rotation axes, ``[B_j]x R`` for the direction's."""
    R = np.asarray(E.rotation().matrix())
    d = np.asarray(E.direction().point3())
    B = np.asarray(E.direction().basis())
    dM = np.empty((5, 3, 3))
    dxR = hat(d) @ R
    dM[:3] = dxR @ hat(np.eye(3))                 # [d]x R [e_i]x
    dM[3:] = hat(B.T) @ R                         # [B_j]x R
    return dM


def sampson_jacobian(va: np.ndarray, vb: np.ndarray, E: "gtsam.EssentialMatrix", focal: float
                     ) -> np.ndarray:
    """The Jacobian (N, 5) of :func:`sampson_distances` of the matches ``va, vb``
    (homogeneous normalized points) with respect to gtsam's ``EssentialMatrix`` chart at
    ``E``: the quotient rule through ``va^T M vb`` and the four epipolar-line components,
    with :func:`essential_matrix_derivatives`."""
    M = E.matrix()
    dM = essential_matrix_derivatives(E)
    la, lb = M @ vb.T, M.T @ va.T                  # (3, N): M vb, M^T va per match
    num = np.einsum("in,in->n", va.T, la)
    den2 = la[0] ** 2 + la[1] ** 2 + lb[0] ** 2 + lb[1] ** 2
    den = np.sqrt(np.maximum(den2, 1e-24))
    dla = (dM.reshape(15, 3) @ vb.T).reshape(5, 3, -1)          # dM_i vb
    dlb = (dM.transpose(0, 2, 1).reshape(15, 3) @ va.T).reshape(5, 3, -1)   # dM_i^T va
    dnum = (dla * va.T[None]).sum(1)                             # va^T dM_i vb, (5, N)
    dden2 = 2.0 * (la[0] * dla[:, 0] + la[1] * dla[:, 1] + lb[0] * dlb[:, 0] + lb[1] * dlb[:, 1])
    return (focal * (dnum / den - 0.5 * (num / den ** 3) * dden2)).T


def _bearings(n: np.ndarray) -> np.ndarray:
    b = np.c_[n, np.ones(len(n))]
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def robust_sigma(r: np.ndarray) -> float:
    """The residuals' standard deviation from their median absolute value (1.4826 MAD about
    zero), robust to the few wrong matches a threshold lets through."""
    return float(1.4826 * np.median(np.abs(r))) if len(r) else 0.0


def rotation_fit(na: np.ndarray, nb: np.ndarray, focal: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rotation ``R`` (camera k in k-1) that best maps the bearings of frame k's normalized
    points ``nb`` onto frame k-1's ``na`` (Kabsch, on the matches within 3 robust sigma of its
    own fit: a translation's parallax or a wrong match the essential matrix allowed is not a
    rotation's), its 3x3 covariance (body chart): the residual angles' variance (at least
    :data:`MIN_PIXEL_SIGMA` px over ``focal``) times ``(sum_i [b_i]x^T [b_i]x)^-1``, and every
    match's residual as a geometric error in pixels (the transfer error over sqrt 2: the
    correction shared by the two images; all of them, as the model comparison needs)."""
    ba_all, bb_all = _bearings(na), _bearings(nb)
    keep = np.ones(len(na), bool)
    for _ in range(3):
        ba, bb = ba_all[keep], bb_all[keep]
        U, _, Vt = np.linalg.svd(ba.T @ bb)
        S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        R = U @ S @ Vt                               # ba ~ R bb
        res_all = np.linalg.norm(np.cross(ba_all @ R, bb_all), axis=1)   # sin of the angle
        new = res_all < 3.0 * robust_sigma(res_all[keep])
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    bb = bb_all[keep]
    res_all = np.linalg.norm(np.cross(ba_all @ R, bb_all), axis=1)
    res = res_all[keep]
    s2 = max(float((res ** 2).sum()) / max(1, 2 * len(res) - 3), (MIN_PIXEL_SIGMA / focal) ** 2)
    info = (len(bb) * np.eye(3) - bb.T @ bb)     # sum of (I - b b^T)
    return R, s2 * np.linalg.inv(info), focal * res_all / np.sqrt(2.0)


#: Levenberg-Marquardt iterations of the Sampson refinement at most (it converges in 3-6).
REFINE_ITERATIONS = 20

#: Two candidate poses whose Sampson sums of squares are within this factor fit the matches
#: equally well (a plane's two decompositions; noise alone moves the sum by about
#: ``1 + 2 sqrt(2 / n)``, under 1.3 for the 100 or more inliers a frame has).
AMBIGUOUS = 1.5


def in_front(na: np.ndarray, nb: np.ndarray, R: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Whether each match triangulates in front of both cameras under the relative pose
    ``(R, d)`` (camera k in k-1): the depths ``la, lb`` of ``la ba = d + lb R bb`` (least
    squares, the midpoint of the two rays) both positive."""
    ba, bb = _bearings(na), _bearings(nb) @ R.T          # both in camera k-1's frame
    c = np.einsum("ni,ni->n", ba, bb)                    # ba . bb
    da, db = ba @ d, bb @ d
    den = 1.0 - c ** 2
    den = np.where(den > 1e-12, den, np.nan)
    la = (da - c * db) / den
    lb = (c * da - db) / den
    return (la > 0) & (lb > 0)


def gric(e2: np.ndarray, d: int, k: int, r: int = 4) -> float:
    """Torr's Geometric Robust Information Criterion of a two-view model: ``e2`` the squared
    residuals over the noise variance, ``d`` the dimension of the model's manifold in the
    ``r = 4`` dimensional space of a match (3 for an essential matrix, 2 for a rotation),
    ``k`` its parameters (5, 3). The lower wins: a rotation explains a small baseline as well
    with fewer parameters, and a translation that shows wins despite its two more."""
    n = len(e2)
    rho = np.minimum(e2, 2.0 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)


class MonoOdometry:
    """Frame-to-frame monocular odometry over a stream: :meth:`step` takes frame k's grey image
    (uint8) and returns the motion from frame k-1 up to scale (None for the first frame)."""

    def __init__(self, camera: Camera, config: MonoConfig = MonoConfig()) -> None:
        self.camera = camera
        self.cfg = config
        self.K = camera.K.astype(np.float64)
        self.focal = float(0.5 * (self.K[0, 0] + self.K[1, 1]))
        self.dist = np.array(camera.dist, dtype=np.float64) if any(camera.dist) else None
        self.sift = cv2.SIFT_create(nfeatures=config.n_features,  # type: ignore[attr-defined]
                                    enable_precise_upscale=True)
        self.levels = pyramid_levels(camera.width, config.feature_width)
        self._prev: tuple | None = None
        self._last_dir: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous frame (a new segment starts)."""
        self._prev = None
        self._last_dir = None

    def step(self, gray: np.ndarray, depth: np.ndarray | None = None) -> VOResult | None:
        """The motion from the previous frame to this one, up to scale (None on the first
        frame). ``depth`` is ignored (the signature of the RGB-D odometry's)."""
        h, w = self.camera.height, self.camera.width
        if gray.shape[:2] != (h, w):
            raise InputError(f"image {gray.shape[1]}x{gray.shape[0]}: it must be the camera's "
                             f"{w}x{h}")
        t0 = time.perf_counter()
        px, desc = sift_keypoints(gray, self.sift, self.levels)
        prev, self._prev = self._prev, (px, desc)
        if prev is None:
            return None
        res = self._estimate(prev, (px, desc))
        res.ms = (time.perf_counter() - t0) * 1e3
        return res

    def _normalized(self, px: np.ndarray) -> np.ndarray:
        if not len(px):
            return px
        return cv2.undistortPoints(px[:, None].astype(np.float64), self.K, self.dist)[:, 0]

    def _estimate(self, a: tuple, b: tuple) -> VOResult:
        c = self.cfg
        matched = ratio_matches(a, b, c.ratio, c.min_inliers)
        if isinstance(matched, str):
            return failed_result(matched)
        na, nb = self._normalized(matched[0]), self._normalized(matched[1])
        thr = c.ransac_px / self.focal
        E, mask = cv2.findEssentialMat(na, nb, np.eye(3), method=cv2.USAC_DEFAULT,
                                       prob=0.999, threshold=thr)
        if E is None or mask is None or E.shape[0] < 3 or int(mask.sum()) < c.min_inliers:
            # no parallax at all (a camera that only turned, or stood still) leaves the
            # essential matrix undetermined, and RANSAC may find no model: the rotation alone,
            # when enough matches agree with it
            Rr, crot, rot_res = rotation_fit(na, nb, self.focal)
            if int((rot_res < c.ransac_px).sum()) >= c.min_inliers:
                return self._rotation_only(Rr, crot, int((rot_res < c.ransac_px).sum()),
                                           "essential matrix undetermined (no parallax)")
            return failed_result(f"essential matrix RANSAC found "
                                 f"{0 if mask is None else int(mask.sum())} inliers "
                                 f"(< {c.min_inliers})")
        inl = mask[:, 0] > 0
        all_a, all_b = na, nb
        na, nb = na[inl], nb[inl]
        _, Rcv, tcv, _ = cv2.recoverPose(E[:3], na, nb, np.eye(3))
        # OpenCV: x_k = Rcv x_{k-1} + tcv; U (camera k in k-1) is its inverse
        # a dominant plane makes the essential matrix ambiguous: the homography's
        # decompositions are candidates too
        candidates = [(Rcv.T, -Rcv.T @ tcv[:, 0])] + self._homography_candidates(na, nb)
        fit, widen = self._choose(na, nb, candidates)
        if fit is not None:
            # RANSAC's threshold truncates the residuals (at 1 sigma of 1 px noise it drops a
            # third of the good matches and the variance reads 0.3 of the truth): the inliers
            # are chosen again among all matches, within 3 sigma (robust: 1.4826 MAD) of the
            # refined fit
            va, vb = np.c_[all_a, np.ones(len(all_a))], np.c_[all_b, np.ones(len(all_b))]
            for _ in range(2):
                sigma = robust_sigma(fit[3])
                r_all = sampson_distances(va, vb, to_essential(fit[0], fit[1]).matrix(),
                                          self.focal)
                keep = np.abs(r_all) < 3.0 * sigma
                refit = None if keep.sum() < c.min_inliers else \
                    self._refine(all_a[keep], all_b[keep], fit[0], fit[1])
                if refit is None:
                    break
                fit, na, nb = refit, all_a[keep], all_b[keep]
        n = len(na)
        Rr, crot, rot_res = rotation_fit(na, nb, self.focal)
        if fit is not None:
            R, d, cov5, sampson = fit
            cov5 = cov5 + widen
            # the model choice weighs the residuals by the noise the fit shows (robust), not by
            # the covariance's floor: a rotation that explains a translation's flow to half a
            # pixel is 3 sigma off on rendered frames, and must lose there
            sigma2 = max(robust_sigma(sampson), 1e-3) ** 2
            if gric(sampson ** 2 / sigma2, 3, 5) < gric(rot_res ** 2 / sigma2, 2, 3):
                # a translation shows: the essential fit's rotation, and its direction where
                # that is known well enough
                cov5 = c.cov_scale * cov5 + np.diag([c.floor_rad ** 2] * 3
                                                    + [c.floor_dir ** 2] * 2)
                cov = np.zeros((6, 6))
                cov[:3, :3] = cov5[:3, :3]
                cov[3:, 3:] = FAILED_SIGMAS[1] ** 2 * np.eye(3)
                if np.sqrt(np.linalg.eigvalsh(cov5[3:, 3:])[-1]) <= c.max_direction_std:
                    self._last_dir = R.T @ d    # camera k's frame: the next direction's
                    return VOResult(True, R, d, cov, "essential", n, essential_cov=cov5)
                return VOResult(True, R, np.zeros(3), cov, "rotation", n,
                                reason="translation direction too uncertain")
        # the direction is not observed: rotation only, fitted to the bearings
        return self._rotation_only(Rr, crot, n, "translation direction not observed (too "
                                   "little parallax)")

    def _rotation_only(self, R: np.ndarray, crot: np.ndarray, n: int, reason: str
                       ) -> VOResult:
        """A rotation-only result: ``R`` with its bearing fit's covariance ``crot`` (scaled,
        floored), the translation unobserved."""
        c = self.cfg
        cov = np.diag([0.0] * 3 + [FAILED_SIGMAS[1] ** 2] * 3)
        cov[:3, :3] = c.cov_scale * crot + c.floor_rad ** 2 * np.eye(3)
        return VOResult(True, R, np.zeros(3), cov, "rotation", n, reason=reason)

    def _choose(self, na: np.ndarray, nb: np.ndarray, candidates: list
                ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None,
                           np.ndarray]:
        """The refined fit (:meth:`_refine`) among the candidate poses ``(R, d)``: of those
        whose refined pose puts at least ``min_front`` of the inliers in front of both cameras,
        the ones that fit about as well as the best (Sampson sum of squares within
        :data:`AMBIGUOUS` of it: a plane's two poses do) are the answers the matches allow;
        the one whose direction is nearest the previous frame's is taken (a camera's direction
        of travel changes little between frames; without one, the best fit), and its
        covariance grows by ``D D^T`` for the difference ``D`` (gtsam's ``EssentialMatrix``
        chart) to each other answer, so that it says how little the matches decide: returns the
        fit and that widening (5x5). No fit when no candidate has its points in front."""
        fits = []
        for R, d in candidates:
            if np.mean(in_front(na, nb, R, d)) < 0.5 * self.cfg.min_front:
                continue                           # behind already before the refinement
            fit = self._refine(na, nb, R, d)
            if fit is not None and np.mean(in_front(na, nb, fit[0], fit[1])) >= \
                    self.cfg.min_front:
                fits.append(fit)
        if not fits:
            return None, np.zeros((5, 5))
        cost = np.array([float(f[3] @ f[3]) for f in fits])
        near = [f for f, c in zip(fits, cost) if c <= AMBIGUOUS * cost.min()]
        if self._last_dir is None or len(near) == 1:
            best = fits[int(np.argmin(cost))]
        else:
            last = self._last_dir
            best = max(near, key=lambda f: float(f[1] @ last))
        E = to_essential(best[0], best[1])
        widen = np.zeros((5, 5))
        for f in near:
            D = np.asarray(E.localCoordinates(to_essential(f[0], f[1])))
            widen += np.outer(D, D)
        return best, widen

    def _homography_candidates(self, na: np.ndarray, nb: np.ndarray) -> list:
        """``(R, d)`` of each decomposition of the inliers' homography (``cv2.findHomography``,
        USAC; ``cv2.decomposeHomographyMat``) with a translation."""
        H, _ = cv2.findHomography(na, nb, cv2.USAC_DEFAULT, self.cfg.ransac_px / self.focal)
        if H is None:
            return []
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, np.eye(3))
        out = []
        for Rh, th in zip(Rs, ts):
            t = -Rh.T @ th[:, 0]               # x_k = Rh x_{k-1} + th, inverted
            if np.linalg.norm(t) > 1e-9:
                out.append((Rh.T, t / np.linalg.norm(t)))
        return out

    def _refine(self, na: np.ndarray, nb: np.ndarray, R: np.ndarray, d: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Levenberg-Marquardt on the inliers' Sampson distances (px) over gtsam's
        ``EssentialMatrix`` chart: ``(R, d, cov5, sampson)`` (the residuals in px at the
        optimum) with ``cov5 = sigma^2 (J^T J)^-1`` (``sigma^2`` the residuals' variance, at
        least :data:`MIN_PIXEL_SIGMA` squared; J :func:`sampson_jacobian`), or None where the
        fit is degenerate (its information singular: no parallax).

        Written here rather than as gtsam ``EssentialMatrixFactor`` s: those minimize the
        algebraic error ``p_a^T E p_b``, whose weights change with E; with the weights of the
        start kept, the optimum drifts (measured: 0.9 rad in direction from a start at the
        true pose), and the Sampson distance needs them recomputed at every step."""
        va, vb = np.c_[na, np.ones(len(na))], np.c_[nb, np.ones(len(nb))]
        f = self.focal

        def residuals(E: "gtsam.EssentialMatrix") -> np.ndarray:
            return sampson_distances(va, vb, E.matrix(), f)

        def jacobian(E: "gtsam.EssentialMatrix") -> np.ndarray:
            return sampson_jacobian(va, vb, E, f)

        E = to_essential(R, d)
        r = residuals(E)
        cost, lam = float(r @ r), 1e-3
        for _ in range(REFINE_ITERATIONS):
            J = jacobian(E)
            H, g = J.T @ J, J.T @ r
            improved = False
            while lam < 1e8:
                try:
                    step = -np.linalg.solve(H + lam * np.diag(np.diag(H)), g)
                except np.linalg.LinAlgError:
                    return None
                E_new = E.retract(step)
                r_new = residuals(E_new)
                c_new = float(r_new @ r_new)
                if c_new < cost:
                    E, r, lam, improved = E_new, r_new, lam * 0.1, True
                    done = cost - c_new <= 1e-8 * cost or np.abs(step).max() < 1e-9
                    cost = c_new
                    break
                lam *= 10.0
            if not improved or done:
                break
        J = jacobian(E)
        n = len(na)
        sigma2 = max(cost / max(1, n - 5), MIN_PIXEL_SIGMA ** 2)
        try:
            cov5 = sigma2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            return None
        cov5 = 0.5 * (cov5 + cov5.T)
        if not np.isfinite(cov5).all() or np.linalg.eigvalsh(cov5)[0] <= 0:
            return None
        return (np.asarray(E.rotation().matrix()), np.asarray(E.direction().point3()), cov5, r)


@dataclass(frozen=True)
class MonoCalibration:
    """What :func:`calibrate_mono` learned: the scale on the fit's covariance, the floors per
    rotation and direction axis (rad), the pairs it used (of them rotation only), and their
    NEES per degree of freedom times 6 (6 is perfect, comparable with the RGB-D calibration's)
    with the fit's covariance alone and calibrated."""

    cov_scale: float
    floor_rad: float
    floor_dir: float
    pairs: int
    rotation_pairs: int
    nees_fit: float
    nees_calibrated: float


def _pair_error(r: VOResult, R_true: np.ndarray, t_true: np.ndarray) -> np.ndarray:
    if r.method == "essential":
        return essential_error(r.R, r.t, R_true, t_true)
    return so3_log(r.R.T @ R_true)


def relative_nees(r: VOResult, R_true: np.ndarray, t_true: np.ndarray) -> tuple[float, int]:
    """The NEES of one monocular result against the true relative motion and its degrees of
    freedom: 5 (essential: rotation and direction), 3 (rotation only)."""
    e = _pair_error(r, R_true, t_true)
    C = r.essential_cov if r.method == "essential" else r.cov[:3, :3]
    return float(e @ np.linalg.solve(C, e)), len(e)


def calibrate_mono(ds, config: MonoConfig = MonoConfig(), max_pairs: int = 150
                   ) -> MonoCalibration:
    """Learn the covariance of :class:`MonoOdometry` on posed frames (a training folder), as
    the RGB-D odometry's :func:`~hybridloc.frontends.vo.rgbd.calibrate_floor`: where the fit's
    own covariance is overconfident, a floor is added per rotation and per direction axis, its
    shape the robust variance (1.4826 MAD, squared) of the errors on those axes, its size
    found by bisection so that the NEES summed over the pairs equals their
    degrees of freedom (5 for an essential fit, 3 for rotation only; outliers count: the mean
    is what a graph pays for); where it is conservative, the fit's covariance is scaled down
    instead. Pairs whose true translation is under 1 mm are left out of the essential pairs
    (their true direction is noise)."""
    keep = np.flatnonzero(ds.has_pose())
    if len(keep) < 3:
        raise InputError("the covariance calibration needs posed frames", ds.root)
    sub = ds.subset(keep[:max_pairs + 1])
    gt = sub.poses()
    vo = MonoOdometry(sub.camera, replace(config, cov_scale=1.0, floor_rad=0.0, floor_dir=0.0,
                                          max_direction_std=np.inf))
    errs, covs = [], []
    for k in range(len(sub)):
        if k > 0 and sub.frames[k].segment != sub.frames[k - 1].segment:
            vo.reset()
        r = vo.step(sub.gray(k))
        if r is None or not r.ok:
            continue
        Rg, tg = between(gt.R[k - 1], gt.t[k - 1], gt.R[k], gt.t[k])
        if r.method == "essential" and np.linalg.norm(tg) < 1e-3:
            continue
        errs.append(_pair_error(r, Rg, tg))
        covs.append(r.essential_cov if r.method == "essential" else r.cov[:3, :3])
    if len(errs) < 10:
        raise InputError(f"only {len(errs)} frame pairs gave monocular odometry; the covariance "
                         "calibration needs at least 10", ds.root)
    dof = sum(len(e) for e in errs)
    n_rot = sum(len(e) == 3 for e in errs)

    def robust_var(x: np.ndarray) -> float:
        return float(np.mean(robust_std(x) ** 2))
    # the floor's shape: the errors' robust variance per rotation and per direction axis
    # (both kept: a shape without one of them cannot bring that axis's NEES down, and the
    # other would grow without bound instead)
    rot_extra = robust_var(np.array([e[:3] for e in errs]))
    ess = [e[3:] for e in errs if len(e) == 5]
    dir_extra = robust_var(np.array(ess)) if ess else 0.0

    def total(s: float) -> float:
        out = 0.0
        for e, C in zip(errs, covs):
            f = np.diag(([rot_extra] * 3 + [dir_extra] * 2)[:len(e)])
            out += float(e @ np.linalg.solve(C + s * f, e))
        return out
    fit = total(0.0)
    if fit < dof or not (rot_extra or dir_extra):
        return MonoCalibration(fit / dof, 0.0, 0.0, len(errs), n_rot, 6 * fit / dof, 6.0)
    hi = bisect_decreasing(total, dof)
    return MonoCalibration(1.0, float(np.sqrt(hi * rot_extra)), float(np.sqrt(hi * dir_extra)),
                           len(errs), n_rot, 6 * fit / dof, 6 * total(hi) / dof)


def calibrated_mono(train, camera: Camera, config: MonoConfig = MonoConfig()
                    ) -> tuple[MonoOdometry, MonoCalibration]:
    """A :class:`MonoOdometry` for ``camera`` with its covariance calibrated on the posed
    frames of ``train`` (:func:`calibrate_mono`), and the calibration."""
    cal = calibrate_mono(train, config)
    return MonoOdometry(camera, replace(config, cov_scale=cal.cov_scale, floor_rad=cal.floor_rad,
                                        floor_dir=cal.floor_dir)), cal
