"""The streaming localizer: one frame in, its causal pose and covariance out at once.

:class:`Localizer` holds the whole state of a run: the CNN frontend (for image frames), the
motion source, the particle filter and the streaming smoothers. :meth:`Localizer.step` takes a
:class:`Frame` and returns a :class:`StepResult`; :meth:`Localizer.finish` flushes the smoothing
window and runs the offline (batch) backends over what was seen. The offline path
(:func:`hybridloc.app.pipeline.run_pipeline`, ``hybridloc run``) is a loop over ``step``.

One frame through the localizer (stages timed in :attr:`StepResult.latency_ms`):

1. ``cnn``: an image frame goes through retrieval, the geometric locator and the fusion
   (streams ``cnn_unfused``, ``cnn_fused``); a pose frame carries its measurement itself;
2. ``filter``: the motion source's input into the frame, then the particle filter (``pf``);
3. ``isam2`` (each streaming backend): the frame's prior (the filter's posterior, or its
   update) and motion factor enter the fixed-lag window (``isam2_causal`` at once,
   ``isam2_lagged`` for the frames that leave the window).

Poses are camera-to-world ``(R (3,3), t (3,))``; covariances 6x6 in gtsam's
``[rotation, translation]`` body chart at the pose.
"""
from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, Sequence, runtime_checkable

import numpy as np

from hybridloc.app.config import (
    PRIOR_SHARED_TRAINING,
    RunConfig,
    dense_first,
    measured_prior_shared,
    resolve,
)
from hybridloc.app.registry import make_backends, make_filter_config, prior_model
from hybridloc.app.sources import VO_SOURCES, cnn_settings, motion_source, vo_kind
from hybridloc.backends.factors import GraphInput
from hybridloc.backends.isam2 import FrameEstimate
from hybridloc.backends.measurement_noise import (
    MeasurementPriors,
    agreeing,
    consensus_votes,
)
from hybridloc.defaults import CHI2_6DOF_999
from hybridloc.errors import ConfigError, InputError
from hybridloc.events import Event, EventKind
from hybridloc.extras import require_extra
from hybridloc.frontends.pf.filter import FilterEstimate, FilterTracker, ParticleFilter, PFConfig
from hybridloc.frontends.pf.motion import ConstantVelocityMotion, MotionInput, MotionSource
from hybridloc.frontends.vo.motion import VisualOdometryMotion
from hybridloc.io.streams import EstimateStream
from hybridloc.io.trajectory import Trajectory, fill_missing
from hybridloc.lie.geometry import between, compose, local_coordinates

if TYPE_CHECKING:     # the odometry needs OpenCV (the [cnn] extra): imported where used
    from hybridloc.frontends.vo.mono import MonoOdometry
    from hybridloc.frontends.vo.rgbd import RGBDOdometry

log = logging.getLogger("hybridloc")

#: The default gate of a raw measurement against the filter's estimate (measurement priors;
#: ``MeasurementPriors.gate``, ``prior_gate``): the 0.999 quantile of chi-square with 6 dof. The
#: filter (a robust likelihood, recovery) is the outlier detector; the graph averages what it
#: lets through.
PRIOR_GATE = CHI2_6DOF_999

#: The priors a smoother can take (see ``BackendConfig.priors``): the filter's posterior, its
#: measurement update, or the raw measurement (with a :class:`MeasurementPriors` model).
PRIORS = ("posterior", "update", "measurement")


@dataclass(frozen=True)
class Frame:
    """One input frame: an image (``image`` uint8 RGB (H, W, 3), optional ``depth`` in metres)
    or an absolute pose measurement (``pose = (R, t)`` camera-to-world, optional ``cov`` 6x6 in
    gtsam's chart: replaces the configured measurement noise), or neither (predict only).
    ``timestamp`` in seconds, increasing within a segment; a change of ``segment`` starts a
    new trajectory."""

    timestamp: float
    pose: tuple[np.ndarray, np.ndarray] | None = None
    cov: np.ndarray | None = None
    image: np.ndarray | None = None
    depth: np.ndarray | None = None
    name: str | None = None
    segment: int = 0


@dataclass
class PoseEstimate:
    """The estimate of frame ``frame``: ``R (3,3)``, ``t (3,)`` camera-to-world, ``cov`` 6x6
    (gtsam chart; NaN where the stream has none)."""

    frame: int
    R: np.ndarray
    t: np.ndarray
    cov: np.ndarray


@dataclass
class StepResult:
    """What one :meth:`Localizer.step` returned.

    ``frame``: the index of the frame just stepped; ``estimates``: per stream the estimates
    that became known in this step (the stepped frame's causal ones, the lagged ones of frames
    that left the window, and waiting frames of a segment that got its first measurement);
    ``latency_ms``: per stage and ``total``."""

    frame: int
    estimates: dict[str, list[PoseEstimate]]
    latency_ms: dict[str, float]
    primary: str = "pf"

    @property
    def pose(self) -> PoseEstimate | None:
        """The causal estimate of the stepped frame in the primary stream (``isam2_causal``
        when that smoother runs, else ``pf``); None before the first measurement."""
        for e in self.estimates.get(self.primary, []):
            if e.frame == self.frame:
                return e
        return None

    @property
    def finalized(self) -> list[PoseEstimate]:
        """The frames whose lagged estimate became final in this step."""
        return [e for name, es in self.estimates.items() if name.endswith("_lagged") for e in es]


@runtime_checkable
class StreamingBackend(Protocol):
    """A smoother fed one frame at a time (``isam2``): streams ``<name>_causal``,
    ``<name>_lagged`` and ``<name>_smoothed``. Optional: ``add_priors(list of (frame, R, t,
    cov)) -> frames taken`` for measurements let in after their frame (readmission; a
    backend without it gets none)."""

    backend_name: str

    def start(self) -> None: ...

    def add(self, R: np.ndarray, t: np.ndarray, cov: np.ndarray, valid: bool, motion,
            timestamp: float, segment: int): ...

    def finish(self) -> list: ...


@runtime_checkable
class OfflineBackend(Protocol):
    """A smoother over the whole stream at the end (``batch``, the reference)."""

    backend_name: str

    def run(self, g: GraphInput, progress: bool = False): ...


def _anchored(f: FrameEstimate) -> bool:
    """Whether a smoother's estimate is one: tied to some prior (``FrameEstimate.anchored``;
    a backend without the field estimates every frame). Before its chain's first prior the
    smoother holds an arbitrary re-anchoring guess, which no stream reports."""
    return getattr(f, "anchored", True)


def _pose_estimate(f: FrameEstimate, shared: np.ndarray | None = None) -> PoseEstimate:
    """A smoother's estimate (gtsam ``Pose3``) as a :class:`PoseEstimate`, ``shared`` (6x6,
    the error its segment's measurements share) added to its covariance."""
    cov = f.cov if shared is None or f.cov is None else f.cov + shared
    return PoseEstimate(f.frame, f.pose.rotation().matrix(), np.asarray(f.pose.translation()),
                        cov)


class _Recorder:
    """Every stream's estimates by frame, assembled into :class:`EstimateStream` objects."""

    def __init__(self) -> None:
        self.timestamps: list[float] = []
        self.names: list[str | None] = []
        self.segments: list[int] = []
        self.poses: dict[str, dict[int, PoseEstimate]] = {}

    def frame(self, f: Frame) -> int:
        self.timestamps.append(float(f.timestamp))
        self.names.append(f.name)
        self.segments.append(int(f.segment))
        return len(self.timestamps) - 1

    def add(self, name: str, e: PoseEstimate) -> None:
        self.poses.setdefault(name, {})[e.frame] = e

    def stream(self, name: str) -> EstimateStream:
        """Stream ``name`` over all frames; frames it lacks take the previous pose it has (or
        the first) and are left out of ``valid``."""
        n = len(self.timestamps)
        got = self.poses.get(name, {})
        valid = np.array([k in got for k in range(n)])
        R, t = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
        covs = np.full((n, 6, 6), np.nan)
        for k, e in got.items():
            R[k], t[k], covs[k] = e.R, e.t, e.cov
        if not valid.all() and valid.any():
            R, t = fill_missing(R, t, valid)
        names = None if any(x is None for x in self.names) else [str(x) for x in self.names]
        tr = Trajectory(np.array(self.timestamps), R, t, names, np.array(self.segments))
        return EstimateStream(tr, covs, None if valid.all() else valid)


class Localizer:
    """The streaming hybrid localizer. Build it with :meth:`from_config` (a run configuration
    and, for image frames, a model folder) or from its parts; then :meth:`step` every frame and
    :meth:`finish` once at the end.

    ``filter_config``: the particle filter's; ``motion``: the motion source (its ``history``
    is the filter's estimates of the segment); ``backends``: streaming smoothers (``isam2``) and
    offline ones (``batch``, run by :meth:`finish`); ``priors``: ``posterior``, ``update`` or
    ``measurement`` (each frame's measurement with ``prior_model``'s covariance, see
    :mod:`hybridloc.backends.measurement_noise`; identity calibration when None); ``cnn``: a
    :class:`~hybridloc.frontends.cnn.source.CNNLocalizer` for image frames."""

    def __init__(self, filter_config: PFConfig, motion: MotionSource,
                 backends: Sequence[object] = (), priors: str = "posterior", seed: int = 0,
                 cnn=None, odometry: "RGBDOdometry | MonoOdometry | None" = None,
                 prior_model: MeasurementPriors | None = None) -> None:
        if priors not in PRIORS:
            raise ConfigError(f"priors must be one of {PRIORS}, got {priors!r}")
        self.seed = seed
        self.priors = priors
        self.prior_model = prior_model or MeasurementPriors(np.eye(6))
        if self.prior_model.shared and priors != "measurement":
            raise ConfigError(f"prior_shared = {self.prior_model.shared:g} needs measurement "
                              f"priors (the error it describes is the measurements'); the graph "
                              f"takes {priors!r} priors")
        #: segment -> (sum, count) of its measured frames' error covariances (prior_shared)
        self._frame_cov_sums: dict[int, tuple[np.ndarray, int]] = {}
        #: frame -> (R, t, one frame's error covariance) of its measurement
        self._measurements: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # gated measurements let in later, and per frame let in by the consensus, the gated
        # ones it would readmit
        self._readmitted: set[int] = set()
        self._readmit: dict[int, list[int]] = {}
        self._gated: dict[int, None] = {}            # the gated frames, in order (a set)
        self._chains: dict[int, tuple[int, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.pf = ParticleFilter(filter_config, seed=seed, report_updates=priors == "update")
        self.tracker = FilterTracker(self.pf, motion)
        self.motion = motion
        self.cnn = cnn
        self.odometry = odometry
        if odometry is not None and not isinstance(motion, VisualOdometryMotion):
            raise ConfigError("odometry needs a VisualOdometryMotion source to feed")
        if cnn is not None:
            cnn.begin()           # the map's features, before the first frame arrives
        self.streaming: list[StreamingBackend] = []
        self.offline: list[OfflineBackend] = []
        for b in backends:
            if isinstance(b, StreamingBackend):
                b.start()
                self.streaming.append(b)
            elif isinstance(b, OfflineBackend):
                self.offline.append(b)
            else:
                raise ConfigError(f"{type(b).__name__} is neither a streaming nor an offline "
                                  "backend")
        self.primary = f"{self.streaming[0].backend_name}_causal" if self.streaming else "pf"
        self.recorder = _Recorder()
        self.filter_estimates: dict[int, FilterEstimate] = {}
        self.motions: dict[int, MotionInput | None] = {}
        self.events: dict[str, dict[int, list[Event]]] = {}
        self.latency: list[dict[str, float]] = []
        self._last_segment: int | None = None
        self._finished = False
        self.offline_seconds: dict[str, float] = {}
        self._vo_thread = ThreadPoolExecutor(1, "hybridloc-vo")

    @classmethod
    def from_config(cls, cfg: RunConfig, *, seed: int | None = None,
                    motion: MotionSource | None = None, groundtruth: Trajectory | None = None,
                    frame_interval: float = 1 / 30, model: str | Path | None = None,
                    device: str = "cpu") -> "Localizer":
        """A localizer as ``cfg`` describes it. ``motion``: a motion source (default: the one
        ``cfg.motion`` names, with ``frame_interval`` s per frame for its noise and
        ``groundtruth`` for the oracle; a constant-velocity input scales its noise to each
        frame's own interval, from the frames' timestamps); ``model``: a model folder for
        image frames (default: ``cfg.input.model``)."""
        cfg = resolve(cfg)
        cnn = None
        model = model or cfg.input.model
        if model:
            require_extra("cnn", "a localizer of image frames (a model folder)")
            from hybridloc.frontends.cnn.source import CNNLocalizer
            shared = cfg.backend.prior_shared == PRIOR_SHARED_TRAINING
            cnn = CNNLocalizer(model, replace(cnn_settings(cfg.input), shared_calibration=shared),
                               device)
            if shared:
                # measured on the model's training part before the first frame (begin() once)
                cnn.begin()
                assert cnn.shared is not None
                cfg = replace(cfg, backend=replace(
                    cfg.backend, prior_shared=measured_prior_shared(cnn.shared.beta)))
        odometry: RGBDOdometry | MonoOdometry | None = None
        if motion is None and cfg.motion.source in VO_SOURCES:
            from hybridloc.frontends.vo.mono import calibrated_mono
            from hybridloc.frontends.vo.rgbd import VOConfig, calibrated_odometry
            kind = vo_kind(cfg.motion.source)
            if cnn is None:
                raise ConfigError(f"--motion {cfg.motion.source} needs image frames and a model "
                                  "folder (its training frames calibrate the odometry's "
                                  "covariance)")
            if kind == "auto":            # live frames are not known ahead: the map's decide
                from hybridloc.frontends.cnn.source import odometry_kind
                kind = odometry_kind(cnn.train, "auto")
            if kind == "mono":
                odometry, _ = calibrated_mono(cnn.train, cnn.train.camera)
            else:
                odometry, _ = calibrated_odometry(cnn.train, cnn.train.camera,
                                                  VOConfig(tracker=cfg.motion.vo_tracker,
                                                           dense_first=dense_first(cfg.motion)))
            cv = motion_source(replace(cfg.motion, source="constant-velocity"), frame_interval)
            assert isinstance(cv, ConstantVelocityMotion)
            motion = VisualOdometryMotion([], cv)
        if motion is None:
            motion = motion_source(cfg.motion, frame_interval, groundtruth)
        b = cfg.backend
        if b.priors == "measurement" and b.prior_noise_source == "measurements":
            log.warning("measurement priors without a measured error model (a live stream "
                        "cannot be measured ahead): the graph states the filter's measurement "
                        "covariance, as if the errors were independent; an offline run's "
                        "config.toml holds the measured prior_calibration and prior_inflation")
        return cls(make_filter_config(cfg), motion, make_backends(cfg), b.priors,
                   cfg.seed if seed is None else seed, cnn, odometry, prior_model(b))

    # ------------------------------------------------------------------------------ stepping

    def _measure(self, k: int, f: Frame, out: dict[str, list[PoseEstimate]]
                 ) -> tuple[tuple[np.ndarray, np.ndarray] | None, np.ndarray | None]:
        """The frame's absolute measurement and covariance (through the CNN for images)."""
        if f.image is not None:
            if self.cnn is None:
                raise ConfigError("an image frame needs a model folder (Localizer.from_config("
                                  "..., model=...))")
            r = self.cnn.measure(f.image, f.timestamp, f.segment)
            if r.unfused.ok:
                out["cnn_unfused"] = [PoseEstimate(k, r.unfused.R, r.unfused.t, r.unfused.cov)]
            if r.fused.R is not None:
                out["cnn_fused"] = [PoseEstimate(k, r.fused.R, r.fused.t, r.fused.cov)]
            z = r.measurement
            return (None, None) if z is None else ((z[0], z[1]), z[2])
        if f.pose is None:
            return None, None                 # the filter checks the pose and covariance
        return (np.asarray(f.pose[0], dtype=np.float64), np.asarray(f.pose[1], dtype=np.float64)
                ), (None if f.cov is None else np.asarray(f.cov, dtype=np.float64))

    def step(self, frame: Frame) -> StepResult:
        """Localize one frame; returns at once with its causal estimates (see
        :class:`StepResult`)."""
        if self._finished:
            raise ConfigError("the localizer has finished; make a new one for another stream")
        t_start = time.perf_counter()
        self._check_time(frame)
        k = self.recorder.frame(frame)
        new_segment = self._last_segment is None or frame.segment != self._last_segment
        self._last_segment = frame.segment
        out: dict[str, list[PoseEstimate]] = {}
        lat: dict[str, float] = {}
        # the odometry of this frame runs beside the CNN (both only read the image; OpenCV
        # releases the GIL), so a frame costs about the longer of the two, not their sum
        vo = None if self.odometry is None else \
            self._vo_thread.submit(self._timed_odometry, k, frame, new_segment)
        try:
            t0 = time.perf_counter()
            meas, cov = self._measure(k, frame, out)
            if frame.image is not None:
                lat["cnn"] = (time.perf_counter() - t0) * 1e3
        finally:
            if vo is not None:
                lat["vo"] = vo.result()
        if meas is not None and self.priors == "measurement":
            fc = self.prior_model.frame_cov(self.pf.measurement_cov(cov))
            self._measurements[k] = (meas[0], meas[1], fc)
            if self.prior_model.shared:
                acc, n = self._frame_cov_sums.get(frame.segment, (np.zeros((6, 6)), 0))
                self._frame_cov_sums[frame.segment] = (acc + fc, n + 1)
        t0 = time.perf_counter()
        done = self.tracker.step(k, meas, cov, new_segment, float(frame.timestamp))
        lat["filter"] = (time.perf_counter() - t0) * 1e3
        for d in done:
            e = d.estimate
            self.filter_estimates[d.frame] = e
            self.motions[d.frame] = d.motion
            out.setdefault("pf", []).append(PoseEstimate(d.frame, e.R, e.t, e.cov))
            if e.events:
                self.events.setdefault("pf", {})[d.frame] = list(e.events)
        for b in self.streaming:
            t0 = time.perf_counter()
            for d in done:
                self._smooth(b, d.frame, out)
            lat[b.backend_name] = (time.perf_counter() - t0) * 1e3
        for name, es in out.items():
            for e in es:
                self.recorder.add(name, e)
        lat["total"] = (time.perf_counter() - t_start) * 1e3
        self.latency.append(lat)
        return StepResult(k, out, lat, self.primary)

    def _check_time(self, frame: Frame) -> None:
        """Refuse, before anything is recorded, a timestamp that is not a finite number or
        that does not increase within a segment (the motion inputs span the intervals)."""
        k = len(self.recorder.timestamps)
        try:
            ts = float(frame.timestamp)
        except (TypeError, ValueError):
            raise InputError(f"frame timestamp {frame.timestamp!r} is not a number",
                             frame=k) from None
        if not np.isfinite(ts):
            raise InputError(f"frame timestamp is {ts}", frame=k)
        if k and frame.segment == self._last_segment and not ts > self.recorder.timestamps[-1]:
            raise InputError(f"frame timestamp {ts:.6f} s does not increase within the segment "
                             f"(the previous frame's: {self.recorder.timestamps[-1]:.6f} s)",
                             frame=k)

    def _timed_odometry(self, k: int, f: Frame, new_segment: bool) -> float:
        t0 = time.perf_counter()
        self._odometry(k, f, new_segment)
        return (time.perf_counter() - t0) * 1e3

    def _odometry(self, k: int, f: Frame, new_segment: bool) -> None:
        """Visual odometry from the previous frame into this one, for the motion source
        (RGB-D: the image and its depth; monocular: the image)."""
        import cv2

        from hybridloc.frontends.vo.mono import MonoOdometry
        assert self.odometry is not None and isinstance(self.motion, VisualOdometryMotion)
        mono = isinstance(self.odometry, MonoOdometry)
        if f.image is None or (f.depth is None and not mono):
            raise InputError("RGB-D odometry needs an image and its depth in every frame"
                             if not mono else "monocular odometry needs an image in every "
                             "frame", frame=k)
        if new_segment:
            self.odometry.reset()
        gray = cv2.cvtColor(f.image, cv2.COLOR_RGB2GRAY)
        results = self.motion.results
        assert isinstance(results, list)
        depth = None if mono else np.asarray(f.depth, dtype=np.float32)
        results.append(self.odometry.step(gray, depth))  # type: ignore[arg-type]

    def _prior(self, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """Frame j's prior ``(R, t, cov, valid)``. Measurement priors: the raw measurement,
        unless the filter rules it out (squared Mahalanobis distance from the filter's estimate
        under the filter's covariance plus the frame's error covariance beyond the model's
        ``gate``, :data:`PRIOR_GATE` by default: event ``prior-gated``); a frame without one
        has no prior (valid False: the filter's estimate only fills the slot)."""
        e = self.filter_estimates[j]
        if self.priors == "measurement":
            z = self._measurements.get(j)
            if z is None:
                return e.R, e.t, e.cov, False
            R, t, frame_cov = z
            if j in self._readmitted:
                return R, t, self.prior_model.inflation * frame_cov, True
            d = local_coordinates(e.R, e.t, R, t)
            try:
                m2 = float(d @ np.linalg.solve(e.cov + frame_cov, d))
            except np.linalg.LinAlgError:
                m2 = np.inf
            if not m2 <= self.prior_model.gate:
                if not self._outvotes_filter(j, (R, t, frame_cov), e):
                    self.events.setdefault("priors", {})[j] = [Event(EventKind.PRIOR_GATED)]
                    self._gated.setdefault(j)
                    return e.R, e.t, e.cov, False
                self.events.setdefault("priors", {})[j] = [Event(EventKind.PRIOR_CONSENSUS)]
            return R, t, self.prior_model.inflation * frame_cov, True
        if self.priors == "update" and e.update is not None:
            Ru, tu, cu = e.update
            return Ru, tu, cu, True
        return e.R, e.t, e.cov, True

    def _chain(self, j: int) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """Frame j on its motion chain: ``(chain id, R, t, S)``, the pose of frame j in the
        chain's first frame (the motion inputs composed) and the sum of their covariances
        (the chain breaks where a segment starts or a motion input is missing)."""
        k = j
        while k not in self._chains and k > 0:        # the last frame already on its chain
            k -= 1
        seg = self.recorder.segments
        for i in range(k, j + 1):
            if i in self._chains:
                continue
            m = self.motions.get(i)
            if i == 0 or m is None or seg[i] != seg[i - 1]:
                self._chains[i] = (i, np.eye(3), np.zeros(3), np.zeros((6, 6)))
            else:
                cid, R, t, S = self._chains[i - 1]
                R, t = compose(R, t, m.R, m.t)
                self._chains[i] = (cid, R, t,
                                   S + (m.cov if m.factor_cov is None else m.factor_cov))
        return self._chains[j]

    def _outvotes_filter(self, j: int, z: tuple, e) -> bool:
        """Whether frame j's gated measurement ``z = (R, t, frame_cov)`` is let in: the
        earlier measurements of its motion chain (every one, or the last
        ``prior_model.consensus`` frames'), carried to frame j along the chain, that agree with
        it, with ``z`` itself, outnumber those that agree with the filter's estimate, and at
        least one does (see ``MeasurementPriors``)."""
        window = self.prior_model.consensus
        if window == 0:
            return False
        cid = self._chain(j)[0]
        first = cid if window is None else max(cid, j - window)
        frames = [i for i in range(first, j) if i in self._measurements]
        if not frames:
            return False
        votes_z, votes_filter = consensus_votes(z, (e.R, e.t, e.cov), self._carried(frames, j),
                                                self.prior_model.gate)
        # each side counts the measurements behind it: the filter's earlier ones that agree
        # with it, and z with the earlier ones that agree with z
        return votes_z >= 1 and votes_z + 1 > votes_filter

    def _carried(self, frames: list[int], j: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The measurements of ``frames`` (earlier frames of frame j's motion chain) carried to
        frame j: ``z_i C_i^-1 C_j`` (C: the pose on the chain), each with its frame's error
        covariance plus the chain's between the two frames; stacked ``(R, t, cov)``."""
        _, Rj, tj, Sj = self._chain(j)
        Ci = [self._chain(i) for i in frames]
        Rz = np.array([self._measurements[i][0] for i in frames])
        tz = np.array([self._measurements[i][1] for i in frames])
        Rc, tc = between(np.array([c[1] for c in Ci]), np.array([c[2] for c in Ci]), Rj, tj)
        Rm, tm = compose(Rz, tz, Rc, tc)
        cov = np.array([self._measurements[i][2] for i in frames]) + \
            (Sj - np.array([c[3] for c in Ci]))
        return Rm, tm, cov

    def _readmissions(self, j: int) -> list[int]:
        """The gated measurements that frame j's, let in by the consensus, readmits
        (``prior_model.readmit``): those of its motion chain that agree with it, carried to
        frame j (the vote that let it in says the filter that gated them was wrong). Computed
        once per frame; empty for any other frame."""
        ev = self.events.get("priors", {})
        if not self.prior_model.readmit or ev.get(j) != [Event(EventKind.PRIOR_CONSENSUS)]:
            return []
        if j not in self._readmit:
            cid = self._chain(j)[0]
            gated = []
            for i in reversed(self._gated):          # the chain's, newest first
                if i < cid:
                    break
                if i < j and ev.get(i) == [Event(EventKind.PRIOR_GATED)]:
                    gated.append(i)
            gated.reverse()
            agree = agreeing(self._measurements[j], self._carried(gated, j),
                             self.prior_model.gate) if gated else []
            self._readmit[j] = [i for i, ok in zip(gated, agree) if ok]
        return self._readmit[j]

    def _shared(self, frame: int) -> np.ndarray | None:
        """What the graph streams add to frame ``frame``'s covariance: the error its segment's
        measurements share (``prior_shared`` times their mean error covariance so far;
        :meth:`MeasurementPriors.shared_cov`), or None when nothing is added."""
        if not self.prior_model.shared:
            return None
        got = self._frame_cov_sums.get(self.recorder.segments[frame])
        return self.prior_model.shared_cov(None if got is None else got[0] / got[1])

    def _smooth(self, b: StreamingBackend, j: int, out: dict[str, list[PoseEstimate]]) -> None:
        R, t, cov, valid = self._prior(j)
        late = self._readmissions(j)
        if late and hasattr(b, "add_priors"):
            # the smoother takes those whose frames it still holds
            infl = self.prior_model.inflation
            for i in b.add_priors([(i, self._measurements[i][0], self._measurements[i][1],
                                    infl * self._measurements[i][2]) for i in late]):
                self._readmitted.add(i)
                self.events.setdefault("priors", {})[i] = [Event(EventKind.PRIOR_READMITTED)]
        rec = self.recorder
        s = b.add(R, t, cov, valid, self.motions[j], rec.timestamps[j], rec.segments[j])
        name = b.backend_name
        if _anchored(s.causal):
            out.setdefault(f"{name}_causal", []).append(
                _pose_estimate(s.causal, self._shared(s.causal.frame)))
        final = [f for f in s.finalized if _anchored(f)]
        if final:
            out.setdefault(f"{name}_lagged", []).extend(_pose_estimate(f, self._shared(f.frame))
                                                        for f in final)
        if s.events:
            self.events.setdefault(name, {})[j] = list(s.events)

    def finish(self, progress: bool = False) -> dict[str, list[PoseEstimate]]:
        """End of the stream: the frames still in each smoothing window become final
        (returned, per lagged stream), then the offline backends run over the whole stream."""
        self._vo_thread.shutdown(wait=True)
        self._finished = True
        self.tracker.finish()
        out: dict[str, list[PoseEstimate]] = {}
        for b in self.streaming:
            name = b.backend_name
            if len(self.filter_estimates) == 0:
                continue
            final = [f for f in b.finish() if _anchored(f)]
            if final:
                out.setdefault(f"{name}_lagged", []).extend(_pose_estimate(f, self._shared(f.frame))
                                                            for f in final)
        for name, es in out.items():
            for e in es:
                self.recorder.add(name, e)
        for b in self.streaming:
            # the final estimate of every frame: the window's from the last solution, older
            # ones from just before they left it (what the lagged stream holds)
            lag = f"{b.backend_name}_lagged"
            items = list(self.recorder.poses.items())
            names = [n for n, _ in items]
            if lag in names:
                items.insert(names.index(lag) + 1,
                             (f"{b.backend_name}_smoothed", dict(self.recorder.poses[lag])))
                self.recorder.poses = dict(items)
        if self.offline:
            g = self.graph_input()
            for ob in self.offline:
                t0 = time.perf_counter()
                r = ob.run(g, progress=progress)
                self.offline_seconds[ob.backend_name] = time.perf_counter() - t0
                for sname, s in r.streams.items():
                    for k in range(len(s.trajectory)):
                        if s.valid is not None and not s.valid[k]:
                            continue                 # no estimate there (not anchored)
                        shared = self._shared(k)
                        cov = s.covs[k] if shared is None else s.covs[k] + shared
                        self.recorder.add(sname, PoseEstimate(k, s.trajectory.R[k],
                                                              s.trajectory.t[k], cov))
                if r.events:
                    self.events[ob.backend_name] = r.events
        return out

    # ------------------------------------------------------------------------------- results

    def graph_input(self) -> GraphInput:
        """The smoothers' input over every frame stepped so far (priors, covariances,
        motions)."""
        n = len(self.recorder.timestamps)
        if len(self.filter_estimates) != n:
            raise InputError("a segment has no measurement yet: no graph input for its frames",
                             frame=min(set(range(n)) - set(self.filter_estimates)))
        pri = [self._prior(j) for j in range(n)]
        tr = self.recorder.stream("pf").trajectory
        priors = Trajectory(tr.timestamps, np.array([p[0] for p in pri]),
                            np.array([p[1] for p in pri]), tr.names, tr.segments)
        return GraphInput(priors, np.array([p[2] for p in pri]),
                          [self.motions[j] for j in range(n)], np.array([p[3] for p in pri]))

    def streams(self) -> dict[str, EstimateStream]:
        """Every stream so far as :class:`EstimateStream` over all frames (the CNN streams only
        on the frames where they have a pose)."""
        out = {}
        for n in self.recorder.poses:
            s = self.recorder.stream(n)
            if n.startswith("cnn_"):
                s = EstimateStream(s.trajectory, None, s.valid if s.valid is not None
                                   else np.ones(len(s.trajectory), bool))
            out[n] = s
        return out


def latency_summary(rows: Sequence[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per stage, the p50, p95 and max of the per-frame latencies (ms) in ``rows``."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    out = {}
    for k in keys:
        v = np.array([r[k] for r in rows if k in r])
        if len(v):
            out[k] = {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
                      "max": float(v.max()), "mean": float(v.mean())}
    return out


__all__ = ["Frame", "Localizer", "PoseEstimate", "StepResult", "latency_summary", "PRIORS"]
