"""Measurement and motion sources built from files and run configurations.

Frames of a stream: the measurement file's frames, matched to ground truth by image name when
both files carry names (7-Scenes / COLMAP lists), else by timestamp (nearest within
``max_time_diff`` s). With names, a ground-truth frame the estimate lacks (the method failed
there) stays in the stream as a frame without measurement (the filter predicts only).
Measurement frames without ground truth are dropped, and counted in ``info``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable

import numpy as np

from hybridloc.app.config import (
    PRIOR_SHARED_TRAINING,
    InputConfig,
    MotionConfig,
    RunConfig,
    dense_first,
)
from hybridloc.errors import ConfigError, InputError
from hybridloc.evaluation.metrics import umeyama
from hybridloc.extras import require_extra
from hybridloc.frontends.pf.motion import (
    ConstantVelocityMotion,
    MotionSource,
    OdometryMotion,
    OracleMotion,
)
from hybridloc.frontends.vo.motion import VisualOdometryMotion
from hybridloc.io.streams import MeasurementStream, check_unmatched
from hybridloc.io.trajectory import Trajectory, associate, fill_missing, read_trajectory
from hybridloc.lie.geometry import local_coordinates, retract
from hybridloc.lie.means import check_covariance


def _fmt(f: str) -> str | None:
    return None if f in (None, "auto") else f


def align_to_reference(est: Trajectory, ref: Trajectory, max_diff: float
                       ) -> tuple[Trajectory, np.ndarray, Trajectory, int]:
    """(estimate on the reference's frames, valid mask, reference frames, dropped count).

    By name when both have names (a reference frame the estimate lacks is kept, invalid, with a
    placeholder pose), else by timestamp within ``max_diff`` s."""
    frames, valid, ref_al, dropped, _ = align_with_index(est, ref, max_diff)
    return frames, valid, ref_al, dropped


def align_with_index(est: Trajectory, ref: Trajectory, max_diff: float
                     ) -> tuple[Trajectory, np.ndarray, Trajectory, int, np.ndarray]:
    """:func:`align_to_reference` and, per aligned frame, the index of its estimate in ``est``
    (any index where the frame is not valid)."""
    if est.names is not None and ref.names is not None:
        where = {n: i for i, n in enumerate(est.names)}
        idx = np.array([where.get(n, -1) for n in ref.names])
        valid = idx >= 0
        if not valid.any():
            raise InputError("no image name of the estimate appears in the ground truth")
        R, t = fill_missing(est.R[np.maximum(idx, 0)], est.t[np.maximum(idx, 0)], valid)
        frames = Trajectory(ref.timestamps, R, t, ref.names, ref.segments)
        return frames, valid, ref, len(est) - int(valid.sum()), np.maximum(idx, 0)
    i, j = associate(est.timestamps, ref.timestamps, max_diff)
    if len(i) == 0:
        raise InputError(f"no estimate timestamp is within {max_diff} s of a ground-truth one")
    return est.subset(i), np.ones(len(i), bool), ref.subset(j), len(est) - len(i), np.asarray(i)


@dataclass
class FileMeasurements:
    """Pose files as a measurement source (:class:`~hybridloc.app.pipeline.MeasurementSource`)."""

    config: InputConfig

    def load(self) -> MeasurementStream:
        c = self.config
        named = {k: getattr(c, k) for k in ("measurements", "unfused", "fused")
                 if getattr(c, k)}
        if not named:
            raise ConfigError("no measurements given (measurements, or fused and/or unfused)")
        if c.measurements and (c.fused or c.unfused):
            raise ConfigError("give either measurements or fused/unfused, not both")
        if not c.measurements and c.feed not in named:
            raise ConfigError(f"feed {c.feed!r} needs --{c.feed} (given: "
                              f"{', '.join('--' + k for k in named)})")
        feed = "measurements" if c.measurements else c.feed
        trajs = {k: read_trajectory(p, _fmt(c.format), times=c.times, rate=c.rate)
                 for k, p in named.items()}
        info: dict = {"feed": feed, "files": {k: str(p) for k, p in named.items()}}
        fed = trajs[feed]
        covs = measurement_covariances(c, named[feed], len(fed), info)
        if not c.groundtruth:
            info["frames"] = len(fed)
            return MeasurementStream(fed, np.ones(len(fed), bool), covs, None,
                                     {feed: fed}, info)
        gt = read_trajectory(c.groundtruth, _fmt(c.groundtruth_format), times=c.times,
                             rate=c.rate)
        frames, valid, gt_al, dropped, idx = align_with_index(fed, gt, c.max_time_diff)
        if covs is not None:
            covs = covs[idx]
        info.update(groundtruth=str(c.groundtruth), frames=len(frames),
                    frames_without_measurement=int((~valid).sum()),
                    measurements_without_groundtruth=dropped)
        check_unmatched(dropped, len(fed), c.max_unmatched, named[feed], "measurements",
                        f"no ground-truth frame in {c.groundtruth}")
        extra = {}
        for k, tr in trajs.items():
            if k == feed:
                extra[k] = frames
                continue
            other, ok, ref2, _ = align_to_reference(tr, gt_al, c.max_time_diff)
            if len(other) != len(frames) or not ok.all():
                raise InputError(f"{named[k]}: its frames do not match those of {named[feed]}")
            extra[k] = other
        extra_covs = {} if covs is None else {feed: covs}
        return MeasurementStream(frames, valid, covs, gt_al, extra, info,
                                 extra_covs=extra_covs)


def seven_scenes_stream(root: str | Path, scene: str, method: str) -> MeasurementStream:
    """A shared 7-Scenes relocalizer stream: ``root/estimates/<scene>_<method>.txt`` with the
    ground truth ``root/groundtruth/<scene>_test.txt`` (the layout of
    ``7scenes_relocalizer_estimates``)."""
    root = Path(root)
    return FileMeasurements(InputConfig(
        measurements=str(root / "estimates" / f"{scene}_{method}.txt"),
        groundtruth=str(root / "groundtruth" / f"{scene}_test.txt"))).load()


def sidecar_path(pose_file: str | Path) -> Path:
    """Where a pose file's per-frame covariances lie beside it: ``<stem>_cov.npy`` (as
    hybridloc writes its own streams: ``pf.txt`` and ``pf_cov.npy``)."""
    p = Path(pose_file)
    return p.with_name(p.stem + "_cov.npy")


def measurement_covariances(c: InputConfig, pose_file: str | Path, n: int, info: dict
                            ) -> np.ndarray | None:
    """The fed file's per-frame covariances ``(n, 6, 6)`` (gtsam chart, rotation first): the
    file ``measurement_covs`` names, else the sidecar :func:`sidecar_path` when it exists, else
    None (the filter's configured measurement noise). Each must be symmetric positive
    definite; the file is named in any error and recorded in ``info``."""
    path = Path(c.measurement_covs) if c.measurement_covs else sidecar_path(pose_file)
    if not c.measurement_covs and not path.exists():
        return None
    if not path.is_file():
        raise InputError("measurement covariance file not found (or not a regular file)", path)
    try:
        covs = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise InputError(f"not a .npy array of covariances ({e})", path) from None
    if covs.dtype.kind not in "fiu" or covs.shape != (n, 6, 6):
        raise InputError(f"expected an (N, 6, 6) float array with N = {n} (the poses of "
                         f"{pose_file}), got {covs.dtype} of shape {covs.shape}", path)
    covs = covs.astype(np.float64)
    for k in range(n):
        check_covariance(covs[k], f"{path}: covariance", frame=k)
    info["measurement_covs"] = str(path)
    return covs


def motion_cov(cfg: MotionConfig, dt: float) -> np.ndarray:
    """The constant-velocity and odometry inputs' covariance over ``dt`` seconds (gtsam chart):
    ``dt * diag(rot_std^2 I, trans_std^2 I)``."""
    return dt * np.diag([cfg.rot_std ** 2] * 3 + [cfg.trans_std ** 2] * 3)


def motion_source(cfg: MotionConfig, frame_interval: float,
                  groundtruth: Trajectory | None = None) -> MotionSource:
    """The oracle or constant-velocity motion source a configuration names, with its noise
    scaled to ``frame_interval`` seconds per frame (``cov = dt * diag(rot_std^2 I,
    trans_std^2 I)``, gtsam chart); the oracle needs ``groundtruth`` (frame-aligned)."""
    dt = frame_interval if frame_interval > 0 else 1.0
    cov = motion_cov(cfg, dt)
    if cfg.source == "oracle":
        if groundtruth is None:
            raise ConfigError("oracle motion (the default) needs ground truth: give --groundtruth, "
                              "or --motion constant-velocity")
        if not (np.isfinite(cfg.oracle_factor_std) and cfg.oracle_factor_std >= 0):
            raise ConfigError(f"oracle_factor_std must be >= 0 (rad and m per frame), got "
                              f"{cfg.oracle_factor_std!r}")
        return OracleMotion(groundtruth, cfg.noise_fraction, cfg.noise_reading,
                            (cfg.floor_rad, cfg.floor_m), cfg.oracle_factor_std or None)
    if cfg.source == "constant-velocity":
        return ConstantVelocityMotion(cov, window=cfg.cv_window, adaptive=cfg.cv_adaptive,
                                      interval=dt)
    raise ConfigError(f"motion source {cfg.source!r} needs the whole stream (an odometry file); "
                      "a live localizer takes oracle or constant-velocity")


#: Visual odometry sources and the odometry each asks for: ``vo`` (``auto``: RGB-D where
#: every frame has depth, monocular where none has), ``vo-rgbd`` and ``vo-mono`` (forced;
#: monocular odometry is scale-free).
VO_KINDS = {"vo": "auto", "vo-rgbd": "rgbd", "vo-mono": "mono"}
VO_SOURCES = tuple(VO_KINDS)


def vo_kind(source: str) -> str:
    """The odometry a ``--motion`` visual odometry source asks for (:data:`VO_KINDS`), or
    :class:`ConfigError` in one line for a name that is none."""
    if source not in VO_KINDS:
        raise ConfigError(f"{source!r} is not a visual odometry source "
                          f"({', '.join(VO_KINDS)})")
    return VO_KINDS[source]


def frame_interval(stream: MeasurementStream) -> float:
    """The stream's median frame interval in seconds (1 when it has no positive one)."""
    ts = stream.frames.timestamps
    dt = float(np.median(np.diff(ts))) if len(ts) > 1 else 1.0
    return dt if dt > 0 else 1.0


def make_motion(cfg: MotionConfig, stream: MeasurementStream) -> MotionSource:
    """The motion source a configuration names, for this stream (its frame interval, its
    ground truth for the oracle, its timestamps for an odometry file)."""
    dt = frame_interval(stream)
    if cfg.source in ("oracle", "constant-velocity"):
        return motion_source(cfg, dt, stream.groundtruth)
    if cfg.source in VO_SOURCES:
        kind = vo_kind(cfg.source)
        results = stream.odometry if kind == "auto" else stream.odometries.get(kind)
        if results is None:
            raise ConfigError(f"--motion {cfg.source} needs image frames (--images on a TUM "
                              "RGB-D folder; vo-rgbd also needs depth.txt)" +
                              (f"; this stream has {', '.join(stream.odometries)} odometry"
                               if stream.odometries else ""))
        cv = ConstantVelocityMotion(motion_cov(cfg, dt), window=cfg.cv_window, interval=dt)
        return VisualOdometryMotion(results, cv)
    cov = motion_cov(cfg, dt)
    p = Path(cfg.source)
    if not p.exists():
        raise ConfigError(f"motion source {cfg.source!r} is neither oracle, constant-velocity "
                          "nor an existing odometry file")
    odo = read_trajectory(p)
    at, has, scale = odometry_on_frames(odo, stream.frames, max_diff=0.02)
    if not has.any():
        raise InputError(f"odometry has no pose within the stream's time range "
                         f"({stream.frames.timestamps[0]:.3f}..{stream.frames.timestamps[-1]:.3f} "
                         "s)", p)
    if cfg.odometry_scale == "align":
        s = odometry_scale(at, has, stream, cfg.odometry_align_frames, p)
        at = Trajectory(at.timestamps, at.R, s * at.t, at.names, at.segments)
        stream.info["odometry_scale"] = s
    elif cfg.odometry_scale != "metric":
        raise ConfigError(f"odometry_scale must be 'metric' or 'align', got "
                          f"{cfg.odometry_scale!r}")
    stream.info["odometry_frames"] = {"exact": int((has & (scale == 1)).sum()),
                                      "interpolated": int((has & (scale > 1)).sum()),
                                      "without": int((~has).sum())}
    return OdometryMotion(at, cov, has=has, scale=scale)


def odometry_on_frames(odo: Trajectory, frames: Trajectory, max_diff: float = 0.02
                       ) -> tuple[Trajectory, np.ndarray, np.ndarray]:
    """An odometry trajectory on the stream's frames: ``(poses, has, scale)``. A frame within
    ``max_diff`` s of an odometry pose takes it (scale 1); a frame between two odometry poses
    (keyframe-only odometry) takes the SE(3) geodesic interpolation at its time, and the motions
    into and out of it the odometry covariance times the number of stream frames in that
    odometry interval (its motion is known only as the interval's average); a frame outside
    the odometry's time range has none (``has`` False: the filter predicts without input).
    Stream segments are kept: no interpolation spans two."""
    ts, seg = frames.timestamps, frames.segments
    n, ot, m = len(ts), odo.timestamps, len(odo)
    R = np.tile(np.eye(3), (n, 1, 1))
    t = np.zeros((n, 3))
    scale = np.ones(n)
    j = np.searchsorted(ot, ts)                    # first odometry time >= the frame's
    lo, hi = np.clip(j - 1, 0, m - 1), np.clip(j, 0, m - 1)
    near = np.where(np.abs(ot[lo] - ts) <= np.abs(ot[hi] - ts), lo, hi)
    exact = np.abs(ot[near] - ts) <= max_diff
    R[exact], t[exact] = odo.R[near[exact]], odo.t[near[exact]]
    inner = ~exact & (j >= 1) & (j < m)
    inner[inner] = odo.segments[j[inner] - 1] == odo.segments[j[inner]]
    a, b = j[inner] - 1, j[inner]
    s = (ts[inner] - ot[a]) / (ot[b] - ot[a])
    xi = local_coordinates(odo.R[a], odo.t[a], odo.R[b], odo.t[b])
    R[inner], t[inner] = retract(odo.R[a], odo.t[a], s[:, None] * xi)
    count = np.zeros(len(a))                       # stream frames in (ot[a], ot[b]], same segment
    for sg in np.unique(seg[inner]):
        sel = seg[inner] == sg
        ts_seg = np.sort(ts[seg == sg])
        count[sel] = (np.searchsorted(ts_seg, ot[b[sel]], "right")
                      - np.searchsorted(ts_seg, ot[a[sel]], "right"))
    scale[inner] = np.maximum(1.0, count)
    has = exact | inner
    return Trajectory(ts, R, t, frames.names, frames.segments), has, scale


def odometry_scale(odo: Trajectory, has: np.ndarray, stream: MeasurementStream, frames: int,
                   path: Path) -> float:
    """The scale of a scale-free odometry: the Sim(3) (Umeyama) fit of its positions to the
    absolute measurements of the first ``frames`` frames that have both."""
    both = np.flatnonzero(has & stream.valid)[:frames]
    if len(both) < 3:
        raise InputError(f"odometry_scale 'align' needs at least 3 frames with both odometry and "
                         f"a measurement; {len(both)} have both", path)
    _, _, c = umeyama(odo.t[both], stream.frames.t[both], with_scale=True)
    spread = np.linalg.norm(odo.t[both] - odo.t[both].mean(0), axis=1).max()
    if not (np.isfinite(c) and c > 0) or spread == 0:
        raise InputError(f"the first {len(both)} odometry poses do not move: their scale "
                         "cannot be aligned (give more odometry_align_frames)", path)
    return float(c)


def cnn_settings(c: InputConfig):
    """The CNN frontend's settings (:class:`~hybridloc.frontends.cnn.source.CNNConfig`) from a
    run configuration's ``input`` section (``feed``, ``cnn_*``)."""
    from hybridloc.frontends.cnn.locator import LocatorConfig
    from hybridloc.frontends.cnn.source import CNNConfig
    return CNNConfig(feed=c.feed if c.feed in ("fused", "unfused") else "fused",
                     candidates=c.cnn_candidates, select=c.cnn_select,
                     locator=LocatorConfig(feature_width=c.cnn_feature_width,
                                           refine=c.cnn_refine),
                     cov_calibration=c.cnn_cov_calibration)


def load_stream(cfg: RunConfig, device: str = "cpu", progress: bool = True
                ) -> tuple[MeasurementStream, dict[str, float] | None]:
    """The measurement stream a run configuration names: its pose files, or its ``images``
    through the CNN of ``model`` (with RGB-D odometry when the motion is ``vo*``). Returns the
    stream and the per-frame timings of the image frontends (None for pose files)."""
    if not cfg.input.images:
        return FileMeasurements(cfg.input).load(), None
    require_extra("cnn", "an image run (--images)")
    from hybridloc.frontends.cnn.source import CNNMeasurements
    if not cfg.input.model:
        raise ConfigError("--images needs --model (a folder of 'hybridloc train')")
    if not Path(cfg.input.images).is_dir():
        raise InputError("folder not found", cfg.input.images)
    # prior_shared = "training": the CNN measures it on its training part (decide_prior_noise)
    cnn = replace(cnn_settings(cfg.input),
                  shared_calibration=cfg.backend.prior_shared == PRIOR_SHARED_TRAINING)
    stream = CNNMeasurements(cfg.input.images, cfg.input.model, cnn, device, progress,
                             max_unmatched=cfg.input.max_unmatched,
                             odometry=vo_kind(cfg.motion.source)
                             if cfg.motion.source in VO_SOURCES else None,
                             vo_tracker=cfg.motion.vo_tracker,
                             vo_dense_first=dense_first(cfg.motion)).load()
    extra = {f"cnn_{k}": v for k, v in stream.info["cnn_ms_per_frame"].items()}
    if "vo" in stream.info:
        extra["vo"] = stream.info["vo"]["ms_per_frame"]
    return stream, extra


def run_inputs(cfg: RunConfig, extra: Iterable[str | Path | None] = ()) -> list[str]:
    """Every file and folder a run reads (its output folder must hold none of them); ``extra``:
    more of them (a config file, training data)."""
    i = cfg.input
    paths = [i.measurements, i.fused, i.unfused, i.groundtruth, i.measurement_covs, i.images,
             i.model, i.times, *extra]
    if cfg.motion.source not in ("oracle", "constant-velocity", *VO_SOURCES):
        paths.append(cfg.motion.source)
    for p in (i.measurements, i.fused, i.unfused):
        if p:
            paths.append(str(sidecar_path(p)))
    return [str(p) for p in paths if p]
