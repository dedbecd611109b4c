"""The CNN frontend as a measurement source: query images -> descriptor -> retrieval ->
geometric locator ("unfused" pose and covariance) -> motion fusion ("fused" pose).

:class:`CNNMeasurements` loads a query TUM RGB-D folder and a model folder (``hybridloc train``)
and yields a :class:`~hybridloc.app.pipeline.MeasurementStream` whose evaluated streams are
``cnn_unfused`` (frames where the locator succeeded) and ``cnn_fused``; the filter is fed one
of them (``feed``) with the per-frame covariances. Timings per stage are in ``info``.
"""
from __future__ import annotations

import functools
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from hybridloc.defaults import CHI2_6DOF_95
from hybridloc.errors import ConfigError, InputError
from hybridloc.frontends.cnn.calibration import (
    NO_CALIBRATION,
    LocatorCalibration,
    SharedCalibration,
    calibrate_locator,
    calibrate_shared,
)
from hybridloc.frontends.cnn.fusion import MotionFusion, fuse_information
from hybridloc.frontends.cnn.locator import Features, GeometricLocator, LocatorConfig, LocatorResult
from hybridloc.frontends.cnn.retrieval import similar_poses
from hybridloc.frontends.cnn.training import frame_range, load_model
from hybridloc.frontends.vo.mono import calibrated_mono
from hybridloc.frontends.vo.rgbd import VOConfig, calibrated_odometry
from hybridloc.io.datasets import ImageDataset, read_tum_rgbd
from hybridloc.io.streams import MeasurementStream, check_unmatched
from hybridloc.io.trajectory import Trajectory, fill_missing
from hybridloc.lie.geometry import local_coordinates

log = logging.getLogger("hybridloc")

CNN_STAGES = ("descriptor", "retrieval", "matching", "triangulation", "refinement", "fusion")
#: Fusion flags of frames whose fused pose is the constant-velocity prediction alone.
PREDICTED = ("outlier", "failed")
#: How the locator's covariance is calibrated on held-out training frames (:class:`CNNConfig`)
COV_CALIBRATIONS = ("scale", "floor", "none")
#: Rules for choosing among the retrieval candidates (:class:`CNNConfig`).
SELECT = ("fuse", "inliers", "first")


@dataclass
class CNNConfig:
    """``candidates``: diverse retrieval candidates (in order of descriptor distance);
    ``select``: how the unfused pose comes from them: ``fuse`` locates every candidate, takes
    the pose with the most PnP inliers and fuses into it (information form) every other
    candidate pose within ``agree_gate`` (Mahalanobis^2 under the sum of both covariances),
    keeping the covariance of the pose with the most inliers (the candidates share the
    query's keypoints, so their errors are not independent); ``inliers`` keeps the pose with the
    most inliers; ``first`` the first candidate that succeeds (the fastest);
    ``feed``: ``fused`` or ``unfused`` (the stream the filter gets; with ``fused``, see
    :func:`filter_measurements`); ``rot_std``/``trans_std``: the
    fusion's constant-velocity process noise over a frame of 0.1 s (rad, m; a longer interval
    scales its variance by the cube: :mod:`hybridloc.frontends.cnn.fusion`); ``workers``:
    threads that locate the candidates of one frame side by side with ``fuse`` and
    ``inliers`` (0: one per core; OpenCV and numpy release the GIL; the same results as one
    thread);
    ``cov_calibration``: ``none`` (the locator's fit alone, the default), ``floor`` (a floor
    per rotation and translation axis is added to every unfused covariance) or ``scale`` (the
    fit's covariance is scaled), learned on ``cov_calibration_frames`` held-out training frames,
    each without the map's frames within ``cov_calibration_window_s`` s of it
    (:mod:`hybridloc.frontends.cnn.calibration`; docs/RESULTS.md measures both);
    ``shared_calibration``: also measure, on stretches of training frames held out from the map,
    the share of the error that a query's frames have in common
    (:func:`~hybridloc.frontends.cnn.calibration.calibrate_shared`; ``prior_shared =
    "training"`` takes it)."""

    candidates: int = 5
    select: str = "fuse"
    agree_gate: float = CHI2_6DOF_95
    feed: str = "fused"
    rot_std: float = 0.05
    trans_std: float = 0.05
    locator: LocatorConfig = field(default_factory=LocatorConfig)
    workers: int = 0
    cov_calibration: str = "none"
    cov_calibration_frames: int = 40
    cov_calibration_window_s: float = 1.0
    shared_calibration: bool = False


@dataclass
class CNNFrame:
    """One query image through the CNN frontend: the locator's result (``unfused``), the
    fusion's (``fused``), the filter's measurement ``(R, t, cov)`` or None (of the ``feed``: the
    fused stream as :func:`filter_measurement` says, or the locator's pose), the first retrieval
    candidate (``nearest``), the one the pose came from (``retrieved``), ms per stage (summed
    over the candidates' threads) and ``total_ms``, the frame's wall time."""

    unfused: LocatorResult
    fused: object
    measurement: tuple | None
    nearest: int
    retrieved: int
    ms: dict[str, float]
    total_ms: float = 0.0


@dataclass
class CNNResult:
    """Per query frame: unfused and fused poses with covariances, flags, the nearest database
    frame (``nearest``) and the candidate the unfused pose came from (``retrieved``);
    ``seconds``: ms per frame of each stage (work, summed over threads); ``total_ms``: wall ms
    per frame; ``setup_seconds``: the one-time SIFT extraction of
    the database frames (the map), which the per-frame figures leave out; ``measurements``: what
    the filter gets of each frame (:attr:`CNNFrame.measurement`)."""

    unfused: list
    fused: list
    nearest: np.ndarray
    retrieved: np.ndarray
    seconds: dict[str, float]
    setup_seconds: float = 0.0
    measurements: list = field(default_factory=list)
    total_ms: float = 0.0


def check_images(ds: ImageDataset, model_camera, where: str) -> None:
    img = ds.image(0)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError("expected 3-channel colour images", ds.frames[0].rgb)
    if (model_camera.width, model_camera.height) != (ds.camera.width, ds.camera.height):
        raise InputError(f"{where} images are {ds.camera.width}x{ds.camera.height}, the model's "
                         f"training images {model_camera.width}x{model_camera.height}", ds.root)


class CNNLocalizer:
    """Descriptor + retrieval + geometric locator + fusion over a model folder."""

    def __init__(self, model_dir: str | Path, config: CNNConfig = CNNConfig(),
                 device: str = "cpu", train_data: str | Path | None = None) -> None:
        self.model = load_model(model_dir, device, train_data)
        self.config = config
        if config.feed not in ("fused", "unfused"):
            raise ConfigError(f"feed must be fused or unfused, got {config.feed!r}")
        if config.select not in SELECT:
            raise ConfigError(f"select must be one of {', '.join(SELECT)}, got {config.select!r}")
        if config.candidates < 1:
            raise ConfigError(f"candidates must be at least 1, got {config.candidates}")
        if config.workers < 0:
            raise ConfigError(f"workers must be >= 0 (0: one per core), got {config.workers}")
        workers = min(config.workers or os.cpu_count() or 1, config.candidates)
        self._pool = ThreadPoolExecutor(workers, "hybridloc-locate") if workers > 1 else None
        train = read_tum_rgbd(self.model.data)
        by_name = {f.name: i for i, f in enumerate(train.frames)}
        missing = [n for n in self.model.names if n not in by_name]
        if missing:
            raise InputError(f"{len(missing)} database images are not in the training folder "
                             f"(first: {missing[0]})", self.model.data)
        self.train = train.subset([by_name[n] for n in self.model.names])
        self.locator = GeometricLocator(self.model.database.poses, self.train.gray,
                                        self.train.camera, config.locator)
        self.fusion: MotionFusion | None = None
        if config.cov_calibration not in COV_CALIBRATIONS:
            raise ConfigError(f"cov_calibration must be one of {', '.join(COV_CALIBRATIONS)}, "
                              f"got {config.cov_calibration!r}")
        self.calibration: LocatorCalibration | None = None
        self.shared: SharedCalibration | None = None

    def begin(self, progress: bool = False) -> float:
        """Prepare for a query sequence: the database frames' SIFT features and the
        covariance floor learned on held-out training frames (the map's one-time cost; returns
        its seconds) and a fresh fusion. Called by :meth:`localize`; a streaming caller calls
        it once before the first :meth:`measure`."""
        c = self.config
        t0 = time.perf_counter()
        self.locator.precompute(len(self.train), progress)
        if self.calibration is None:
            self.calibration = NO_CALIBRATION if c.cov_calibration == "none" else \
                calibrate_locator(self, c.cov_calibration_frames, c.cov_calibration_window_s,
                                  c.cov_calibration)
        if c.shared_calibration and self.shared is None:
            self.shared = calibrate_shared(self, pad_s=c.cov_calibration_window_s)
        self.fusion = MotionFusion(np.diag([c.rot_std ** 2] * 3 + [c.trans_std ** 2] * 3))
        return time.perf_counter() - t0

    def locate_raw(self, rgb: np.ndarray, exclude: np.ndarray | None = None) -> LocatorResult:
        """The locator's pose of one image with the fit's own covariance (no floor, no fusion),
        never using the database frames ``exclude`` masks: the calibration's held-out
        localization."""
        desc = self.model.describe_images([rgb], threads=1)[0]
        cands = self.model.database.candidates(desc, k=self.config.candidates, exclude=exclude)
        if not cands:
            return LocatorResult(False, reason="no retrieval candidate left")
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        res, _ = self._locate(gray, self.locator.extract(gray), cands,
                              {s: 0.0 for s in CNN_STAGES}, exclude)
        return res

    def measure(self, rgb: np.ndarray, stamp: float | None = None, segment: int = 0
                ) -> CNNFrame:
        """One query image (uint8 RGB, the training images' size): descriptor, retrieval,
        locator (unfused), fusion (fused; ``stamp``, the frame's time in seconds, lets its
        prediction span the frame's own interval, and a new ``segment`` starts it afresh), and
        what the filter gets of it (:attr:`CNNFrame.measurement`). Stage times in ms."""
        c = self.config
        cam = self.train.camera
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[:2] != (cam.height, cam.width):
            raise InputError(f"query image of shape {rgb.shape}, expected ({cam.height}, "
                             f"{cam.width}, 3) (the model's training images, RGB)")
        if self.fusion is None:
            self.begin()
        assert self.fusion is not None
        secs = {s: 0.0 for s in CNN_STAGES}
        t0 = time.perf_counter()
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        # the query's SIFT does not depend on the retrieval: it runs on a worker while this
        # thread runs the network (OpenCV and torch both release the GIL)
        extraction = None if self._pool is None else self._pool.submit(self._extract, gray)
        # one torch thread: the network is small at its input size, and torch's OpenMP threads
        # otherwise wait for cores that OpenCV's and OpenBLAS's pools still hold from the
        # matching of the frame before (on 2 cores, 24-33 ms against 5-8 ms per frame)
        t1 = time.perf_counter()
        desc = self.model.describe_images([rgb], threads=1)[0]
        t2 = time.perf_counter()
        secs["descriptor"] = t2 - t1
        cands = self.model.database.candidates(desc, k=c.candidates)
        secs["retrieval"] = time.perf_counter() - t2
        q, extract_s = self._extract(gray) if extraction is None else extraction.result()
        secs["matching"] += extract_s
        res, retrieved = self._locate(gray, q, cands, secs)
        if res.ok and res.cov is not None and self.calibration is not None and \
                self.calibration is not NO_CALIBRATION:
            res = replace(res, cov=self.calibration.apply(res.cov))
        t2 = time.perf_counter()
        fused = self.fusion.step((res.R, res.t, res.cov) if res and res.ok else None, stamp,
                                 segment)
        secs["fusion"] = time.perf_counter() - t2
        if c.feed == "fused":
            z = filter_measurement(res, fused)
        else:
            z = (res.R, res.t, res.cov) if res.ok else None
        return CNNFrame(res, fused, z, int(cands[0]), int(retrieved),
                        {k: v * 1e3 for k, v in secs.items()}, (time.perf_counter() - t0) * 1e3)

    def localize(self, ds: ImageDataset, progress: bool = False) -> CNNResult:
        """:meth:`measure` over every frame of a query folder."""
        check_images(ds, self.train.camera, "query")
        n = len(ds)
        setup = self.begin(progress)
        frames = []
        it = range(n)
        if progress:
            it = tqdm(it, desc="CNN localization", unit="frame", leave=False, delay=1.0)
        for k in it:
            fr = ds.frames[k]
            frames.append(self.measure(ds.image(k), float(fr.timestamp), fr.segment))
        ms = {s: float(np.mean([f.ms[s] for f in frames])) if frames else 0.0
              for s in CNN_STAGES}
        return CNNResult([f.unfused for f in frames], [f.fused for f in frames],
                         np.array([f.nearest for f in frames], dtype=np.int64),
                         np.array([f.retrieved for f in frames], dtype=np.int64), ms, setup,
                         [f.measurement for f in frames],
                         float(np.mean([f.total_ms for f in frames])) if frames else 0.0)

    def _extract(self, gray: np.ndarray) -> tuple[Features, float]:
        """The query's features and the seconds they took."""
        t0 = time.perf_counter()
        q = self.locator.extract(gray)
        return q, time.perf_counter() - t0

    def _locate(self, gray: np.ndarray, q, cands: list[int], secs: dict[str, float],
                exclude: np.ndarray | None = None):
        """The locator's result for one query from its retrieval candidates (``select``) and
        the candidate it came from. A wrong place can still give a pose (weak matches on
        similar texture, few triangulated points); the candidate with the most PnP inliers is
        the one that the query image supports best."""
        c = self.config
        results = []
        if self._pool is not None and c.select != "first" and len(cands) > 1:
            # one BLAS thread per worker: OpenBLAS's own threads, idle-spinning between the
            # ratio tests' products, take the cores from the other worker (no gain at all
            # from two workers on 2 cores without this)
            with _blas_limit():
                results = list(zip(cands, self._pool.map(
                    lambda r: self.locator.locate(gray, r, q, exclude), cands)))
        else:
            for r in cands:
                results.append((r, self.locator.locate(gray, r, q, exclude)))
                if results[-1][1].ok and c.select == "first":
                    break
        for _, res in results:
            for s in ("matching", "triangulation", "refinement"):
                secs[s] += res.seconds.get(s, 0.0)
        ok = [(r, res) for r, res in results if res.ok]
        if not ok:
            return results[0][1], results[0][0]
        r, best = max(ok, key=lambda x: x[1].n_inliers)
        if c.select == "fuse":
            t0 = time.perf_counter()
            best = _fuse_agreeing(best, [res for _, res in ok if res is not best], c.agree_gate)
            secs["refinement"] += time.perf_counter() - t0
        return best, r


@functools.lru_cache(maxsize=1)
def _blas_controller():
    from threadpoolctl import ThreadpoolController
    return ThreadpoolController()


def _blas_limit():
    """A context in which numpy's BLAS uses one thread (threadpoolctl)."""
    return _blas_controller().limit(limits=1, user_api="blas")


def _fuse_agreeing(anchor: LocatorResult, others: list[LocatorResult], gate: float
                   ) -> LocatorResult:
    """``anchor`` with the poses of ``others`` that agree with it (Mahalanobis^2 of
    ``Log(anchor^-1 other)`` under the sum of covariances at most ``gate``) fused in, one at a
    time in information form; the covariance stays the anchor's."""
    R, t, cov = anchor.R, anchor.t, anchor.cov
    n = 1
    for o in others:
        e = local_coordinates(anchor.R, anchor.t, o.R, o.t)
        if float(e @ np.linalg.solve(anchor.cov + o.cov, e)) <= gate:
            R, t, cov = fuse_information(R, t, cov, o.R, o.t, o.cov)
            n += 1
    if n == 1:
        return anchor
    return replace(anchor, R=R, t=t, agreeing=n)


def filter_measurement(unfused: LocatorResult | None, fused) -> tuple | None:
    """What the filter gets of one frame, ``(R, t, cov)`` or None.

    A fused pose (flags ``fused``, ``unfused-only``, ``restart``) is a measurement. Where the
    locator failed (``failed``, ``none``) the fused pose is the constant-velocity prediction
    alone: the filter predicts on its own and gets nothing. Where the locator's pose was an
    ``outlier`` against the fusion's prediction, the filter gets that pose with the locator's
    covariance: the prediction it failed may be the wrong one (a burst of drifting poses that
    the fusion followed), and the filter has its own gate and recovery to decide."""
    if fused.flag == "outlier" and unfused is not None and unfused.ok:
        return (unfused.R, unfused.t, unfused.cov)
    if fused.R is not None and fused.flag not in PREDICTED:
        return (fused.R, fused.t, fused.cov)
    return None


def filter_measurements(unfused: list[LocatorResult], fused: list) -> list:
    """:func:`filter_measurement` of every frame."""
    return [filter_measurement(u, f) for u, f in zip(unfused, fused)]


def _trajectory(ts, poses, names) -> tuple[Trajectory, np.ndarray]:
    """A stream of optional poses as a trajectory (placeholders where None) and its mask."""
    ok = np.array([p is not None for p in poses])
    if not ok.any():
        raise InputError("the CNN localized no query frame")
    first = next(p for p in poses if p is not None)
    R = np.array([(p or first)[0] for p in poses])
    t = np.array([(p or first)[1] for p in poses])
    R, t = fill_missing(R, t, ok)
    return Trajectory(ts, R, t, names), ok


@dataclass
class CNNMeasurements:
    """Query images through the CNN frontend (a
    :class:`~hybridloc.app.pipeline.MeasurementSource`)."""

    images: str | Path
    model: str | Path
    config: CNNConfig = field(default_factory=CNNConfig)
    device: str = "cpu"
    progress: bool = False
    fraction: tuple[float, float] | None = None
    max_unmatched: float = 0.1
    #: visual odometry over the query frames: None (none), ``rgbd`` (True), ``mono``, or
    #: ``auto`` (RGB-D where every frame has depth, monocular where none has), or several of
    #: them (a tuple: the stream's ``odometries``, its ``odometry`` the first)
    odometry: bool | str | tuple[str, ...] | None = None
    #: the RGB-D odometry's points (``VOConfig.tracker``) and its cheaper dense search first
    #: (``VOConfig.dense_first``)
    vo_tracker: str = VOConfig().tracker
    vo_dense_first: tuple[int, ...] | None = VOConfig().dense_first

    def load(self) -> MeasurementStream:
        ds = read_tum_rgbd(self.images)
        ds = ds.subset(frame_range(len(ds), self.fraction))
        has = ds.has_pose()
        blind = not has.any()                 # no ground truth at all: localize every frame
        if not blind:
            check_unmatched(int((~has).sum()), len(ds), self.max_unmatched, self.images,
                            "query images", "no ground truth in groundtruth.txt")
            ds = ds.subset(np.flatnonzero(has))
        loc = CNNLocalizer(self.model, self.config, self.device)
        res = loc.localize(ds, self.progress)
        ts = np.array([f.timestamp for f in ds.frames])
        names = [f.name for f in ds.frames]
        un_p = [(r.R, r.t) if r.ok else None for r in res.unfused]
        fu_p = [(f.R, f.t) if f.R is not None else None for f in res.fused]
        un, un_ok = _trajectory(ts, un_p, names)
        un_cov = np.array([r.cov if r.ok and r.cov is not None else np.eye(6)
                           for r in res.unfused])
        fu_cov = np.array([f.cov if f.R is not None and f.cov is not None else np.eye(6)
                           for f in res.fused])
        fu, fu_ok = _trajectory(ts, fu_p, names)
        big = np.eye(6)                       # placeholder covariance of frames without one
        z = res.measurements
        frames, valid = _trajectory(ts, [(m[0], m[1]) if m else None for m in z], names)
        covs = np.array([m[2] if m else big for m in z])
        feed = self.config.feed
        gt = None if blind else ds.poses()
        flags = [f.flag for f in res.fused]
        info = {"feed": f"cnn_{feed}", "images": str(self.images), "model": str(self.model),
                "frames": len(ds), "locator_failures": int((~un_ok).sum()),
                "locator_failure_rate": float((~un_ok).mean()),
                "fusion_flags": {k: flags.count(k) for k in sorted(set(flags))},
                "filter_measurements": int(valid.sum()),
                "failure_reasons": sorted({r.reason for r in res.unfused if not r.ok}),
                "cnn_ms_per_frame": res.seconds, "cnn_wall_ms_per_frame": res.total_ms,
                "cnn_database_features_s": res.setup_seconds,
                "cnn_cov_calibration": None if loc.calibration in (None, NO_CALIBRATION)
                else loc.calibration.as_dict(),
                "cnn_shared_calibration": None if loc.shared is None else loc.shared.as_dict(),
                "retrieval_recall_at_1": None if gt is None else _recall(loc, res, gt)}
        odo = None
        asked = self.odometry if isinstance(self.odometry, tuple) else (self.odometry,)
        odometries: dict[str, list] = {}
        for kind in (odometry_kind(ds, a) for a in asked):
            if kind is None or kind in odometries:
                continue
            if kind == "rgbd":
                odometries[kind], info[f"vo_{kind}"] = rgbd_odometry(
                    ds, loc.train, self.progress, VOConfig(tracker=self.vo_tracker,
                                                          dense_first=self.vo_dense_first))
            else:
                odometries[kind], info[f"vo_{kind}"] = mono_odometry(ds, loc.train, self.progress)
            if odo is None:
                odo, info["vo"] = odometries[kind], info[f"vo_{kind}"]
        train_rgb = [str(f.rgb) for f in loc.train.frames]
        pairs = [(str(f.rgb), train_rgb[int(r)] if 0 <= int(r) < len(train_rgb) else None)
                 for f, r in zip(ds.frames, res.retrieved)]
        return MeasurementStream(frames, valid, covs, gt, {"cnn_unfused": un, "cnn_fused": fu},
                                 info, {"cnn_unfused": un_ok, "cnn_fused": fu_ok}, odo,
                                 extra_covs={"cnn_unfused": un_cov, "cnn_fused": fu_cov},
                                 images=pairs, odometries=odometries)


def odometry_kind(ds: ImageDataset, asked: bool | str | None) -> str | None:
    """The odometry to run on ``ds``: None, ``rgbd`` or ``mono``; ``auto`` takes RGB-D where
    every frame has depth and monocular where none has (where only some have, RGB-D, whose
    error names the first frame without)."""
    if asked in (None, False, ""):
        return None
    if asked is True:
        return "rgbd"
    if asked == "auto":
        return "mono" if all(f.depth is None for f in ds.frames) else "rgbd"
    if asked not in ("rgbd", "mono"):
        raise ValueError(f"odometry must be None, 'rgbd', 'mono' or 'auto', got {asked!r}")
    return str(asked)


def _odometry_over(ds: ImageDataset, vo, step, methods: tuple[str, ...], desc: str,
                   progress: bool) -> tuple[list, dict]:
    """``step(k)`` (the odometry of frame k) over every query frame, ``vo`` reset where a new
    segment starts; the results and what every odometry records (failures, methods, ms)."""
    out: list = []
    it = range(len(ds))
    if progress:
        it = tqdm(it, desc=desc, unit="frame", leave=False, delay=1.0)
    for k in it:
        if k > 0 and ds.frames[k].segment != ds.frames[k - 1].segment:
            vo.reset()
        out.append(step(k))
    done = [r for r in out if r is not None]
    failures = [i for i, r in enumerate(out) if r is not None and not r.ok]
    return out, {"failures": len(failures),
                 "failure_reasons": sorted({out[i].reason for i in failures}),
                 "methods": {m: sum(r.method == m for r in done) for m in methods},
                 "ms_per_frame": float(np.mean([r.ms for r in done])) if done else 0.0}


def mono_odometry(ds: ImageDataset, train: ImageDataset, progress: bool = False
                  ) -> tuple[list, dict]:
    """Monocular odometry over the query frames (``MonoOdometry``: rotation and translation
    direction; a new segment starts anew), its covariance learned on the model's training
    frames (``calibrate_mono``). Returns the per-frame results and what to record."""
    t0 = time.perf_counter()
    vo, cal = calibrated_mono(train, ds.camera)
    out, run = _odometry_over(ds, vo, lambda k: vo.step(ds.gray(k)),
                              ("essential", "rotation", "failed"), "monocular odometry", progress)
    info = {"kind": "mono", "cov_scale": cal.cov_scale, "floor_rad": cal.floor_rad,
            "floor_dir": cal.floor_dir, "calibration_pairs": cal.pairs,
            "calibration_nees": cal.nees_calibrated, **run,
            "setup_seconds": time.perf_counter() - t0}
    return out, info


def rgbd_odometry(ds: ImageDataset, train: ImageDataset, progress: bool = False,
                  config: VOConfig = VOConfig()) -> tuple[list, dict]:
    """RGB-D odometry over the query frames (``RGBDOdometry``; a new segment starts anew), its
    covariance floor learned on the model's training frames (``calibrate_floor``: they have
    ground truth, the query frames' is never read). Returns the per-frame results and what to
    record (floor, failures, ms per frame)."""
    if any(f.depth is None for f in ds.frames):
        missing = next(i for i, f in enumerate(ds.frames) if f.depth is None)
        raise InputError(f"--motion vo-rgbd needs a depth image for every frame; frame {missing} "
                         f"({ds.frames[missing].name}) has none in depth.txt", ds.root)
    t0 = time.perf_counter()
    vo, cal = calibrated_odometry(train, ds.camera, config)
    out, run = _odometry_over(ds, vo, lambda k: vo.step(ds.gray(k), ds.depth(k)),
                              ("dense", "features", "failed"), "RGB-D odometry", progress)
    done = [r for r in out if r is not None and r.ok]
    run["trackers"] = {tr: sum(r.tracker == tr for r in done) for tr in ("klt", "sift")}
    info = {"kind": "rgbd", "tracker": config.tracker, "floor_rad": cal.floor_rad,
            "floor_m": cal.floor_m, "cov_scale": cal.cov_scale,
            "dense_cov_scale": cal.dense_cov_scale, "calibration_pairs": cal.pairs,
            "calibration_dense_pairs": cal.dense_pairs,
            "calibration_nees": cal.nees_calibrated, **run,
            "setup_seconds": time.perf_counter() - t0}
    return out, info


def _recall(loc: CNNLocalizer, res: CNNResult, gt: Trajectory) -> float:
    """Fraction of queries whose first retrieval candidate is within 0.4 m and 20 degrees."""
    P = loc.model.database.poses
    return float(np.mean(similar_poses(gt.R, gt.t, P.R[res.nearest], P.t[res.nearest])))
