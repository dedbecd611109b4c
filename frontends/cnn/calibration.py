"""The locator's covariance, calibrated on the model's own training frames.

The locator's covariance (gtsam's marginal of the pose over projection factors, the points held
by their triangulation errors) treats every point's error as independent: it shrinks with the
number of points. The errors it cannot see do not: the keyframes' own pose errors, the camera
calibration, rolling shutter and blur move all the triangulated points of one query together.
On the real TUM frames the unfused stream's ANEES was 2800 (6 is consistent); on rendered
rooms, with exact keyframe poses, 4.5-12.

:func:`calibrate_locator` learns what to add: it localizes held-out training frames (evenly
spaced, each against the map without the training frames within ``window_s`` seconds of it, so
that neither its own image nor its neighbours' are retrieval candidates or keyframes; a query
of another pass has no such twin in the map either), compares each pose with the frame's ground
truth, and adds a floor per rotation and per translation axis (its shape the robust variance of
the errors less the fit's median variance, as the odometry's calibration) scaled so that the
*median* NEES of the held-out poses is chi-square's median for 6 degrees of freedom (5.35): a
few wrong places (a pose tens of centimetres off with a confident covariance) must not widen
every good pose; the filter's and the graph's robust steps are there for them. Where the fit is
already consistent or conservative nothing is added: the floor only widens. The query frames'
ground truth is never read.

Conventions: poses camera-to-world; errors and covariances in gtsam's ``[rotation,
translation]`` chart at the estimate (``x_true = x Exp(xi)``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hybridloc.lie.geometry import local_coordinates
from hybridloc.numerics import bisect_decreasing, robust_std

if TYPE_CHECKING:
    from hybridloc.io.trajectory import Trajectory

#: chi-square's median for 6 degrees of freedom: what the median NEES of consistent poses is
CHI2_6DOF_MEDIAN = 5.348120627447116


@dataclass(frozen=True)
class LocatorCalibration:
    """The floor (standard deviation per rotation axis, rad, and per translation axis, m) added
    to every unfused covariance, the held-out frames it was learned on and how many of them the
    locator localized, and their median and mean NEES before and after."""

    floor_rad: float
    floor_m: float
    scale: float
    frames: int
    localized: int
    median_nees_fit: float
    median_nees: float
    mean_nees_fit: float
    mean_nees: float

    @property
    def cov(self) -> np.ndarray:
        """The floor as a 6x6 covariance (gtsam chart)."""
        return np.diag([self.floor_rad ** 2] * 3 + [self.floor_m ** 2] * 3)

    def apply(self, cov: np.ndarray) -> np.ndarray:
        """A fit's covariance, calibrated: ``scale * cov + floor``."""
        return self.scale * cov + self.cov

    def as_dict(self) -> dict:
        """What a run records (NaN, where nothing was measured, as None)."""
        out = {}
        for k in ("floor_rad", "floor_m", "scale", "frames", "localized", "median_nees_fit",
                  "median_nees", "mean_nees_fit", "mean_nees"):
            v = getattr(self, k)
            out[k] = None if isinstance(v, float) and not np.isfinite(v) else v
        return out


#: No calibration: the fit's covariance as it is.
NO_CALIBRATION = LocatorCalibration(0.0, 0.0, 1.0, 0, 0, float("nan"), float("nan"), float("nan"),
                              float("nan"))


def _robust_var(x: np.ndarray) -> float:
    return float(np.mean(robust_std(x) ** 2))


def floor_from_errors(errs: np.ndarray, covs: np.ndarray) -> tuple[float, float]:
    """The floor ``(rad, m)`` that brings the median NEES of the errors ``errs`` (N, 6) under
    ``covs + floor`` (N, 6, 6) to :data:`CHI2_6DOF_MEDIAN` (0, 0 where it is there already)."""
    def nees(add: np.ndarray) -> np.ndarray:
        return np.array([e @ np.linalg.solve(c + add, e) for e, c in zip(errs, covs)])
    if np.median(nees(np.zeros((6, 6)))) <= CHI2_6DOF_MEDIAN:
        return 0.0, 0.0
    v = np.array([np.diag(c) for c in covs])
    rot = max(0.0, _robust_var(errs[:, :3]) - float(np.median(v[:, :3])))
    trans = max(0.0, _robust_var(errs[:, 3:]) - float(np.median(v[:, 3:])))
    if not (rot or trans):
        rot, trans = float(np.median(v[:, :3])), float(np.median(v[:, 3:]))
    shape = np.diag([rot] * 3 + [trans] * 3)
    hi = bisect_decreasing(lambda s: float(np.median(nees(s * shape))), CHI2_6DOF_MEDIAN,
                           cap=1e8)
    return float(np.sqrt(hi * rot)), float(np.sqrt(hi * trans))


def held_out_frames(timestamps: np.ndarray, segments: np.ndarray, n: int, window_s: float
                    ) -> list[tuple[int, np.ndarray]]:
    """Up to ``n`` evenly spaced training frames, each with the mask of the frames a held-out
    localization of it may not use (its own segment within ``window_s`` s of it)."""
    m = len(timestamps)
    picks = np.unique(np.linspace(0, m - 1, min(n, m)).round().astype(int))
    out = []
    for j in picks:
        mask = (segments == segments[j]) & (np.abs(timestamps - timestamps[j]) <= window_s)
        mask[j] = True
        out.append((int(j), mask))
    return out


def scale_from_errors(errs: np.ndarray, covs: np.ndarray) -> float:
    """The factor on ``covs`` that brings the median NEES of ``errs`` to
    :data:`CHI2_6DOF_MEDIAN` (1 where it is there already: it only widens)."""
    med = float(np.median([e @ np.linalg.solve(c, e) for e, c in zip(errs, covs)]))
    return max(1.0, med / CHI2_6DOF_MEDIAN)


def _training_frames(loc) -> tuple[np.ndarray, np.ndarray, "Trajectory"]:
    """The timestamps (s), segments and ground-truth poses of a localizer's training frames."""
    train = loc.train
    return (np.array([f.timestamp for f in train.frames], dtype=np.float64),
            np.array([f.segment for f in train.frames]), loc.model.database.poses)


def calibrate_locator(loc, frames: int = 40, window_s: float = 1.0, mode: str = "scale"
                      ) -> LocatorCalibration:
    """Learn the floor of a :class:`~hybridloc.frontends.cnn.source.CNNLocalizer` on its
    training frames (see the module's text): ``frames`` held-out frames, each localized
    without the map's frames within ``window_s`` s of it."""
    train = loc.train
    ts, seg, gt = _training_frames(loc)
    errs, covs = [], []
    picks = held_out_frames(ts, seg, frames, window_s)
    for j, mask in picks:
        res = loc.locate_raw(train.image(j), exclude=mask)
        if not res.ok or res.cov is None:
            continue
        errs.append(local_coordinates(res.R, res.t, gt.R[j], gt.t[j]))
        covs.append(res.cov)
    if len(errs) < 5:
        return LocatorCalibration(0.0, 0.0, 1.0, len(picks), len(errs), float("nan"),
                                  float("nan"), float("nan"), float("nan"))
    E, C = np.array(errs), np.array(covs)
    fr, fm, sc = 0.0, 0.0, 1.0
    if mode == "floor":
        fr, fm = floor_from_errors(E, C)
    else:
        sc = scale_from_errors(E, C)
    cal = LocatorCalibration(fr, fm, sc, len(picks), len(errs), 0.0, 0.0, 0.0, 0.0)
    before = np.array([e @ np.linalg.solve(c, e) for e, c in zip(E, C)])
    after = np.array([e @ np.linalg.solve(cal.apply(c), e) for e, c in zip(E, C)])
    return LocatorCalibration(fr, fm, sc, len(picks), len(errs), float(np.median(before)),
                              float(np.median(after)), float(before.mean()),
                              float(after.mean()))


#: Blocks of training frames the shared-error calibration holds out (:func:`calibrate_shared`),
#: and the most frames of each it localizes (evenly spaced in the block).
SHARED_BLOCKS = 5
SHARED_FRAMES_PER_BLOCK = 12
#: The fewest localized frames a block's share is measured from.
SHARED_MIN_FRAMES = 5
#: A block's errors beyond this many times their median norm are gross failures, left out of
#: its share (a few wrong places would otherwise make the mean).
SHARED_TRIM = 3.0


@dataclass(frozen=True)
class SharedCalibration:
    """The share of a frame's translation error that a stretch of frames held out from the map
    has in common (``beta``, what ``prior_shared`` states; NaN where fewer than two blocks
    gave one), each block's share and its localized frames."""

    beta: float
    shares: tuple[float, ...]
    localized: tuple[int, ...]

    def as_dict(self) -> dict:
        """What a run records (NaN as None)."""
        return {"beta": self.beta if np.isfinite(self.beta) else None,
                "block_shares": list(self.shares), "block_frames": list(self.localized)}


def held_out_blocks(timestamps: np.ndarray, segments: np.ndarray, blocks: int,
                    per_block: int, pad_s: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Contiguous stretches of training frames: each segment's frames, in time order, cut into
    runs of ``len(timestamps) / blocks`` frames (about ``blocks`` stretches in all; a
    segment's last, shorter run joins the one before it). Each stretch gives up to
    ``per_block`` evenly spaced frames of it, and the mask of the frames they may not use: its
    segment from ``pad_s`` s before the stretch's first frame to ``pad_s`` s after its last."""
    size = max(len(timestamps) // max(blocks, 1), SHARED_MIN_FRAMES)
    out = []
    for s in np.unique(segments):
        idx = np.flatnonzero(segments == s)
        idx = idx[np.argsort(timestamps[idx], kind="stable")]
        n_runs = max(len(idx) // size, 1)
        for inside in np.array_split(idx, n_runs):
            if len(inside) < SHARED_MIN_FRAMES:
                continue
            a, b = timestamps[inside].min() - pad_s, timestamps[inside].max() + pad_s
            mask = (segments == s) & (timestamps >= a) & (timestamps <= b)
            pick = np.unique(np.linspace(0, len(inside) - 1, min(per_block, len(inside)))
                             .round().astype(int))
            out.append((inside[pick], mask))
    return out


def block_share(errors: np.ndarray) -> float:
    """One block's shared share from its world-frame translation errors (N, 3): ``|mean|^2 /
    mean(|e|^2)`` over the errors within :data:`SHARED_TRIM` times their median norm, less
    ``1/n`` (what n independent errors give), at least 0. NaN below
    :data:`SHARED_MIN_FRAMES` errors."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(e, axis=1)
    e = e[norm <= SHARED_TRIM * np.median(norm)] if len(e) else e
    if len(e) < SHARED_MIN_FRAMES:
        return float("nan")
    share = float((e.mean(0) ** 2).sum() / max((e ** 2).sum(1).mean(), 1e-300))
    return max(0.0, share - 1.0 / len(e))


def calibrate_shared(loc, blocks: int = SHARED_BLOCKS, per_block: int = SHARED_FRAMES_PER_BLOCK,
                     pad_s: float = 1.0) -> SharedCalibration:
    """Measure on the training part of a :class:`~hybridloc.frontends.cnn.source.CNNLocalizer`
    what its query frames share in error: a query is a stretch of frames the map does not
    hold, so whole stretches of training frames (:func:`held_out_blocks`) are localized
    against the map without them. The errors of frames held out one at a time with their
    neighbours share almost nothing, because the frames around the gap keep each pose tied to
    nearby keyframes. A stretch shares the offset of the map around it. ``beta``: the median
    of the blocks' shares (:func:`block_share`), in the world frame, where such an offset is
    one vector. The query frames' ground truth is never read."""
    train = loc.train
    ts, seg, gt = _training_frames(loc)
    shares, counts = [], []
    for frames, mask in held_out_blocks(ts, seg, blocks, per_block, pad_s):
        errs = []
        for j in frames:
            res = loc.locate_raw(train.image(int(j)), exclude=mask)
            if res.ok:
                errs.append(res.t - gt.t[j])
        share = block_share(np.array(errs)) if errs else float("nan")
        if np.isfinite(share):
            shares.append(share)
            counts.append(len(errs))
    beta = float(np.median(shares)) if len(shares) >= 2 else float("nan")
    return SharedCalibration(beta, tuple(shares), tuple(counts))
