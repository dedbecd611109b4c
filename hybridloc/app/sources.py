"""Measurement and motion sources built from files and run configurations.

Frames of a stream: the measurement file's frames, matched to ground truth by image name when
both files carry names (7-Scenes / COLMAP lists), else by timestamp (nearest within
``max_time_diff`` s). With names, a ground-truth frame the estimate lacks (the method failed
there) stays in the stream as a frame without measurement (the filter predicts only).
Measurement frames without ground truth are dropped, and counted in ``info``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from hybridloc.app.config import InputConfig, MotionConfig, RunConfig
from hybridloc.errors import ConfigError, InputError
from hybridloc.frontends.pf.motion import (
    ConstantVelocityMotion,
    MotionSource,
    OdometryMotion,
    OracleMotion,
)
from hybridloc.frontends.vo.motion import VisualOdometryMotion
from hybridloc.io.streams import MeasurementStream, check_unmatched
from hybridloc.io.trajectory import Trajectory, associate, fill_missing, read_trajectory, read_tum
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
        trajs = {k: read_trajectory(p, _fmt(c.format)) for k, p in named.items()}
        info: dict = {"feed": feed, "files": {k: str(p) for k, p in named.items()}}
        fed = trajs[feed]
        covs = measurement_covariances(c, named[feed], len(fed), info)
        if not c.groundtruth:
            info["frames"] = len(fed)
            return MeasurementStream(fed, np.ones(len(fed), bool), covs, None,
                                     {feed: fed}, info)
        gt = read_trajectory(c.groundtruth, _fmt(c.groundtruth_format))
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
        return MeasurementStream(frames, valid, covs, gt_al, extra, info)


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
        return ConstantVelocityMotion(cov, window=cfg.cv_window, adaptive=cfg.cv_adaptive)
    raise ConfigError(f"motion source {cfg.source!r} needs the whole stream (an odometry file); "
                      "a live localizer takes oracle or constant-velocity")


#: Visual odometry sources: ``vo`` (RGB-D where the frames have depth), ``vo-rgbd``,
#: ``vo-mono`` (monocular: not implemented yet).
VO_SOURCES = ("vo", "vo-rgbd", "vo-mono")


def check_vo_source(source: str) -> None:
    """Refuse what is not implemented yet, in one line."""
    if source == "vo-mono":
        raise ConfigError("--motion vo-mono (monocular odometry, scale-free factors) is not "
                          "implemented yet; vo-rgbd needs depth")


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
        check_vo_source(cfg.source)
        if stream.odometry is None:
            raise ConfigError(f"--motion {cfg.source} needs image frames with depth (--images "
                              "on a TUM RGB-D folder with depth.txt)")
        cv = ConstantVelocityMotion(motion_cov(cfg, dt), window=cfg.cv_window)
        return VisualOdometryMotion(stream.odometry, cv)
    cov = motion_cov(cfg, dt)
    p = Path(cfg.source)
    if not p.exists():
        raise ConfigError(f"motion source {cfg.source!r} is neither oracle, constant-velocity "
                          "nor an existing odometry file")
    odo = read_tum(p)
    i, j = associate(stream.frames.timestamps, odo.timestamps, 0.02)
    if len(i) != len(stream):
        raise InputError(f"odometry has poses for {len(i)} of {len(stream)} frames "
                         "(timestamps within 0.02 s)", p)
    return OdometryMotion(odo.subset(j), cov)


def load_stream(cfg: RunConfig, device: str = "cpu", progress: bool = True
                ) -> tuple[MeasurementStream, dict[str, float] | None]:
    """The measurement stream a run configuration names: its pose files, or its ``images``
    through the CNN of ``model`` (with RGB-D odometry when the motion is ``vo*``). Returns the
    stream and the per-frame timings of the image frontends (None for pose files)."""
    if not cfg.input.images:
        return FileMeasurements(cfg.input).load(), None
    from hybridloc.frontends.cnn.source import CNNConfig, CNNMeasurements
    if not cfg.input.model:
        raise ConfigError("--images needs --model (a folder of 'hybridloc train')")
    if not Path(cfg.input.images).is_dir():
        raise InputError("folder not found", cfg.input.images)
    feed = cfg.input.feed if cfg.input.feed in ("fused", "unfused") else "fused"
    cnn = CNNConfig(feed=feed, candidates=cfg.input.cnn_candidates, select=cfg.input.cnn_select)
    stream = CNNMeasurements(cfg.input.images, cfg.input.model, cnn, device, progress,
                             max_unmatched=cfg.input.max_unmatched,
                             odometry=cfg.motion.source.startswith("vo")).load()
    extra = {f"cnn_{k}": v for k, v in stream.info["cnn_ms_per_frame"].items()}
    if "vo" in stream.info:
        extra["vo"] = stream.info["vo"]["ms_per_frame"]
    return stream, extra


def run_inputs(cfg: RunConfig, extra: Iterable[str | Path | None] = ()) -> list[str]:
    """Every file and folder a run reads (its output folder must hold none of them); ``extra``:
    more of them (a config file, training data)."""
    i = cfg.input
    paths = [i.measurements, i.fused, i.unfused, i.groundtruth, i.measurement_covs, i.images,
             i.model, *extra]
    if cfg.motion.source not in ("oracle", "constant-velocity", *VO_SOURCES):
        paths.append(cfg.motion.source)
    for p in (i.measurements, i.fused, i.unfused):
        if p:
            paths.append(str(sidecar_path(p)))
    return [str(p) for p in paths if p]
