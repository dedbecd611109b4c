"""Run configuration: a typed dataclass tree, read from TOML (``tomllib``) and written back.

```toml
seed = 0
runs = 10
[input]
fused = "floor/fused.npy"        # or measurements = "...", with unfused/fused optional
unfused = "floor/unfused.npy"
groundtruth = "floor/groundtruth.npy"
[motion]
source = "oracle"                # oracle | constant-velocity | path of a TUM odometry file
[filter]
preset = "paper"                 # paper | default, then any PFConfig field
n_particles = 200
[backend]
names = ["isam2"]                # none | isam2 | batch (several allowed)
lag_frames = 30
```
Unknown keys are errors (:class:`~hybridloc.errors.ConfigError`) naming the key.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import sys
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from hybridloc.defaults import (
    CNN_REFINE,
    CV_ACC_ROT,
    CV_ACC_TRANS,
    HUBER_THRESHOLD,
    PRIOR_GATE_QUANTILE,
    VO_DENSE_FIRST,
)
from hybridloc.errors import ConfigError
from hybridloc.frontends.pf.filter import PFConfig
from hybridloc.io.files import check_regular_file

log = logging.getLogger("hybridloc")

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


#: What feeds the filter in an image run (``hybridloc run --images``, the demo) when neither
#: the command line nor a config file says: the locator's own poses. The CNN frontend's fused
#: poses hold its constant-velocity prediction from the frames before, which the filter's
#: motion model counts again; fed the unfused poses, the causal stream is lower on TUM fr1/rpy
#: on 11 of 12 model x motion runs and as good on the rendered rooms (docs/RESULTS.md section
#: 4). The paper's pose files keep ``fused``, as the paper feeds its filter.
IMAGE_FEED = "unfused"


@dataclass
class InputConfig:
    """Files of a run. ``measurements`` feeds the filter; alternatively ``fused`` and ``unfused``
    (both evaluated, ``feed`` says which feeds the filter), or ``images`` (a TUM RGB-D query
    folder with ground truth) through the CNN of ``model`` (``cnn_fused`` or ``cnn_unfused``;
    ``hybridloc run --images`` and the demo take :data:`IMAGE_FEED` unless told otherwise);
    ``cnn_candidates`` and ``cnn_select``: the retrieval candidates per query image and how the
    unfused pose comes from them (:class:`hybridloc.frontends.cnn.source.CNNConfig`);
    ``cnn_feature_width``: SIFT runs on the query and database images halved until they are at
    most this many pixels wide (:class:`hybridloc.frontends.cnn.locator.LocatorConfig`);
    ``cnn_refine``: how the locator refines its pose: ``schur`` (the default: its graph of the
    pose and the triangulated points on the pose's Schur complement), ``gtsam`` (the same graph
    in gtsam's optimizer, the reference) or ``opencv`` (OpenCV's Levenberg-Marquardt for the
    pose, the graph's covariance at it);
    ``cnn_cov_calibration``: ``floor`` (the default), ``none`` or ``scale``: the unfused
    covariance with a floor per axis learned on held-out training frames, as the locator's fit
    gives it, or scaled (:mod:`hybridloc.frontends.cnn.calibration`; the floor is zero where
    the fit is already consistent, as on the rendered rooms, and makes the real TUM frames'
    covariances honest: docs/RESULTS.md section 6d);
    ``measurement_covs``: an ``(N, 6, 6)`` ``.npy`` of per-frame covariances (gtsam chart) of the
    fed file, used instead of the configured measurement noise (default: the sidecar
    ``<stem>_cov.npy`` beside the fed file, when it exists). Formats: auto, tum, npy, 7scenes,
    colmap, colmap-model, euroc, kitti; ``times`` (a file of one time per line) and ``rate``
    (Hz): the timestamps of KITTI pose files, which have none (default: a ``times.txt`` beside
    the file, else 10 Hz). ``max_time_diff``: seconds for timestamp association;
    ``max_unmatched``: the largest fraction of measurements (or query images) without ground
    truth that a run drops with a warning; above it the run is refused (1 accepts any)."""

    measurements: str | None = None
    images: str | None = None
    model: str | None = None
    unfused: str | None = None
    fused: str | None = None
    feed: str = "fused"
    cnn_candidates: int = 5
    cnn_select: str = "fuse"
    cnn_feature_width: int = 320
    cnn_refine: str = CNN_REFINE[0]
    cnn_cov_calibration: str = "floor"
    groundtruth: str | None = None
    measurement_covs: str | None = None
    format: str = "auto"
    groundtruth_format: str = "auto"
    max_time_diff: float = 0.02
    max_unmatched: float = 0.1
    times: str | None = None
    rate: float | None = None


@dataclass
class MotionConfig:
    """``source``: ``oracle`` (ground-truth differences, the paper's experiment),
    ``constant-velocity`` or the path of a TUM odometry trajectory. ``noise_fraction`` and
    ``noise_reading``: the paper's 5% motion noise; ``rot_std`` (rad) and ``trans_std`` (m): the
    standard deviations of the constant-velocity and odometry inputs over one second, scaled to
    a frame by ``sqrt(dt)`` (dt: the stream's median frame interval; the constant-velocity
    input's by its own frame's interval); ``cv_window``: the steps whose velocities the
    constant-velocity source averages; ``cv_adaptive``: add
    the spread of those motions to its covariance (see ``ConstantVelocityMotion``);
    ``floor_rad`` and ``floor_m``: the smallest standard deviations of the paper's noise on an
    oracle input (what the particle filter samples); ``oracle_factor_std`` (rad and m per
    frame): what the graph's between factors state for an oracle input, which is exact (0: the
    paper's noise, as the filter; see ``OracleMotion``). For an odometry file:
    ``odometry_scale`` ``metric`` (its translations are metres) or ``align`` (scale-free: its
    scale is the Sim(3) fit of its positions to the first ``odometry_align_frames`` absolute
    measurements); frames between its poses (keyframe-only odometry) are interpolated (see
    :func:`hybridloc.app.sources.odometry_on_frames`). ``vo_tracker``: the points of the RGB-D
    odometry (``vo``, ``vo-rgbd``): ``klt`` (corners tracked by Lucas-Kanade, kept where the
    dense search confirms the pose, SIFT matches elsewhere) or ``sift`` (SIFT matches on every
    pair); see :class:`hybridloc.frontends.vo.rgbd.VOConfig`. ``vo_dense_first``: the RGB-D
    odometry's cheaper dense search, iterations per pyramid level (finest first), run before
    OpenCV's counts, which then run only where its pose does not confirm the KLT pose; ``[]``:
    one search (``VOConfig.dense_first``)."""

    source: str = "oracle"
    noise_fraction: float = 0.05
    noise_reading: str = "std"
    rot_std: float = 0.1
    trans_std: float = 0.06
    cv_window: int = 5
    cv_adaptive: bool = False
    floor_rad: float = 1e-3
    floor_m: float = 1e-3
    oracle_factor_std: float = 3e-5
    odometry_scale: str = "metric"
    odometry_align_frames: int = 30
    vo_tracker: str = "klt"
    vo_dense_first: list[int] = field(default_factory=lambda: list(VO_DENSE_FIRST))


def dense_first(motion: MotionConfig) -> tuple[int, ...] | None:
    """``[motion] vo_dense_first`` as ``VOConfig.dense_first`` (``[]``: None, one search)."""
    return tuple(motion.vo_dense_first) or None


@dataclass
class FilterConfig:
    """A particle filter preset and field overrides (see ``PFConfig``)."""

    preset: str = "default"
    overrides: dict[str, Any] = field(default_factory=dict)


@dataclass
class BackendConfig:
    """``names``: backends to run on the filter's output (empty or ``["none"]``: none).
    ``priors``: what each frame's prior factor holds: ``posterior`` (the filter's mean and
    covariance), ``update`` (what the frame's measurement update added to the filter's
    prediction, as an equivalent pose measurement: the motion factors carry the motion, so the
    prediction is not counted twice; see ``hybridloc.frontends.pf.filter``) or
    ``measurement`` (the frame's raw measurement, with covariance ``prior_inflation * L W
    L^T``: ``L L^T`` the measurement's covariance, W ``prior_calibration``, 36 values row-major
    or None for the identity; see :mod:`hybridloc.backends.measurement_noise`).
    ``prior_noise_source``: ``measurements`` (W and the inflation measured from the stream
    against its motion chain before the run; config.toml then records the values, as
    ``config``) or ``config`` (the two fields as given). ``prior_gate``: a measurement prior
    is left out when its squared Mahalanobis distance from the filter's estimate exceeds this
    quantile of chi-square with 6 dof (under the filter's covariance plus one frame's error
    covariance); 1 gates nothing. ``prior_consensus``: a measurement the gate leaves out is
    let in when it and the earlier measurements of its segment that agree with it (carried to
    its frame along the motion chain) outnumber those that agree with the filter's estimate,
    at least one earlier one agreeing (the filter settled on a
    wrong start; see :class:`~hybridloc.backends.measurement_noise.MeasurementPriors`):
    ``all`` (the default), all of them vote; N, the last N frames'; 0, none.
    ``prior_readmit``: when the consensus lets a measurement in, the earlier gated
    measurements of its chain that agree with it are let in too, where the streaming smoother
    still holds their frames (true, the default; false lets in the one measurement only).
    ``prior_shared``: beta >= 0, the fraction of one frame's error covariance that the frames of
    a segment share (a relocalizer's bias over a scene, which no averaging removes and no
    residual shows): added as ``beta S`` (``S`` the segment's mean frame error covariance) to
    the graph streams' covariances, which then state what a chain of biased measurements can
    know; the estimates do not change. 0 adds nothing; ``auto`` (the default) is
    :data:`PRIOR_SHARED` with measurement priors and 0 with any other (chosen by
    leave-one-scene-out on the 7-Scenes relocalizers, docs/RESULTS.md section 8);
    ``training`` (image runs) measures beta on the model's training part: stretches of
    training frames held out from the map, localized, and the share of their error they have
    in common (:func:`~hybridloc.frontends.cnn.calibration.calibrate_shared`; config.toml
    records the number). A number above 0 needs measurement priors.
    ``motion_factors``: ``between`` (a ``BetweenFactorPose3`` per motion input),
    ``constant-velocity`` (zero-acceleration factors over three frames, velocity change
    ``cv_acc_rot`` rad/s and ``cv_acc_trans`` m/s per sqrt(s)), ``both``, or ``wnoa`` (that
    model as gtsam's white-noise-on-acceleration factor over a body velocity variable per
    frame, acceleration spectral density ``cv_acc**2``). ``cv_acc_source``:
    ``config`` (those two values), ``measurements`` (estimated from the measurement stream's
    own velocity changes before the run, its noise counted as motion,
    :func:`hybridloc.backends.factors.measured_cv_acc`) or ``motion`` (the same over lags up
    to a second, the noise fitted out, :func:`hybridloc.backends.factors.motion_cv_acc`);
    config.toml records the values used.

    ``auto`` (the default of ``priors``, ``robust`` and ``motion_factors``; see
    :func:`resolve_backend`): with a constant-velocity motion source the constant-velocity
    graph (zero-acceleration factors, update priors, Huber on the priors); with odometry
    file motion the graph of issue 4 (between factors, posterior priors); with the oracle and
    metric visual odometry between factors, measurement priors and Huber. A value given
    explicitly is kept."""

    names: list[str] = field(default_factory=lambda: ["isam2"])
    lag_frames: int | None = 30
    lag_seconds: float | None = None
    robust: str = "auto"
    robust_threshold: float = HUBER_THRESHOLD
    priors: str = "auto"
    motion_factors: str = "auto"
    cv_acc_rot: float = CV_ACC_ROT
    cv_acc_trans: float = CV_ACC_TRANS
    cv_acc_source: str = "config"
    prior_noise_source: str = "measurements"
    prior_calibration: list[float] | None = None
    prior_inflation: float = 1.0
    prior_gate: float = PRIOR_GATE_QUANTILE
    prior_consensus: int | str = "all"
    prior_shared: float | str = "auto"
    prior_readmit: bool = True


#: Motion sources whose graph takes measurement priors by default (``auto``): chosen over the
#: filter's posteriors by leave-one-scene-out on the 16 shared 7-Scenes streams (oracle) and
#: leave-one-room-out on the rendered rooms (RGB-D odometry), docs/RESULTS.md sections 7 and 6c.
MEASUREMENT_PRIOR_SOURCES = ("oracle", "vo", "vo-rgbd")

#: ``prior_shared`` with measurement priors (``auto``): chosen by leave-one-scene-out on the 16
#: shared 7-Scenes streams (isam2_causal ANEES; 0.07 on three of the four splits, 0.1 on the
#: fourth), docs/RESULTS.md section 8.
PRIOR_SHARED = 0.07
#: ``prior_shared`` measured on the CNN model's training part (an image run).
PRIOR_SHARED_TRAINING = "training"


def measured_prior_shared(beta: float | None) -> float:
    """The ``prior_shared`` a run takes from the CNN's measurement on its training part
    (``PRIOR_SHARED_TRAINING``): ``beta``, or :data:`PRIOR_SHARED` with a warning where none
    was measured (None or NaN: fewer than two held-out stretches localized)."""
    if beta is None or not math.isfinite(beta):
        log.warning("prior_shared: fewer than two stretches of the training part were "
                    "localized; taking the default %g", PRIOR_SHARED)
        return PRIOR_SHARED
    return float(beta)


def resolve_backend(backend: BackendConfig, motion_source: str) -> BackendConfig:
    """``backend`` with its ``auto`` fields decided for ``motion_source``.

    A constant-velocity source takes its input from the filter's own last estimates: a between
    factor made of it ties the graph to the filter's past, and the filter's posterior already
    holds that prediction. Its graph therefore states the model itself (zero-acceleration
    factors), takes the filter's measurement updates as priors, and down-weights the update of
    a frame the filter got wrong (Huber). Oracle and odometry inputs are measurements of the
    motion: between factors and the filter's posterior, as issue 4 specifies. The oracle's
    between factors hold a chain (nearly) rigid (``MotionConfig.oracle_factor_std``), so one
    frame the filter got wrong would pull all of it: Huber on the priors there too. With the
    oracle the priors are the raw measurements (``measurement``), their error size and
    correlation measured against the chain (:mod:`hybridloc.backends.measurement_noise`):
    chosen by leave-one-scene-out on the 16 shared 7-Scenes streams over the filter's
    posterior and its updates (docs/RESULTS.md section 7), and the only priors whose
    covariances the chain does not make over-confident. Metric visual odometry (``vo``,
    ``vo-rgbd``) is a measured motion with its own millimetre-level covariance: between
    factors, measurement priors (chosen by leave-one-room-out on the rendered rooms, section
    6c) and Huber, as the oracle. Monocular odometry
    (``vo-mono``) measures the rotation and the direction of travel, not the speed, which its
    filter input takes from the filter's own estimates as a constant-velocity source does: both
    motion factors (the measured rotation and direction, and the zero-acceleration model for
    the rest), update priors and Huber."""
    cv = motion_source == "constant-velocity"
    tight = motion_source == "oracle" or motion_source.startswith("vo")
    auto: dict[str, str] = {"motion_factors": "constant-velocity" if cv else "between",
                            "priors": "update" if cv else
                            "measurement" if motion_source in MEASUREMENT_PRIOR_SOURCES
                            else "posterior",
                            "robust": "huber" if cv or tight else "none"}
    if motion_source == "vo-mono":
        auto = {"motion_factors": "both", "priors": "update", "robust": "huber"}
    chosen: dict[str, Any] = {k: v for k, v in auto.items() if getattr(backend, k) == "auto"}
    if backend.prior_shared == "auto":
        priors = chosen.get("priors", backend.priors)
        chosen["prior_shared"] = PRIOR_SHARED if priors == "measurement" else 0.0
    return replace(backend, **chosen)


def resolve(cfg: "RunConfig") -> "RunConfig":
    """``cfg`` with every ``auto`` field decided (:func:`resolve_backend`): what a run records
    and runs. Done once per run, before anything is built."""
    return replace(cfg, backend=resolve_backend(cfg.backend, cfg.motion.source))


def is_resolved(cfg: "RunConfig") -> bool:
    """Whether no ``auto`` field is left (:func:`resolve` was applied)."""
    b = cfg.backend
    return "auto" not in (b.priors, b.robust, b.motion_factors, b.prior_shared)


@dataclass
class RunConfig:
    input: InputConfig = field(default_factory=InputConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    runs: int = 1
    seed: int = 0

    def backends(self) -> list[str]:
        return [b for b in self.backend.names if b not in ("none", "")]


#: Keys renamed since earlier versions: (section, old) -> new. A config file with the old key
#: gets an error naming the new one.
RENAMED = {("filter", "backend"): "engine"}


def _type_ok(value: Any, annotation: str) -> bool:
    """Whether ``value`` fits a field annotation written as text (``from __future__ import
    annotations``): bool is no number, an int is a float, None only where ``None`` is allowed."""
    kinds = [a.strip() for a in annotation.split("|")]
    for kind in kinds:
        if kind == "None" and value is None:
            return True
        if kind == "bool" and isinstance(value, bool):
            return True
        if kind == "int" and isinstance(value, int) and not isinstance(value, bool):
            return True
        if kind == "float" and isinstance(value, (int, float)) and not isinstance(value, bool):
            return True
        if kind == "str" and isinstance(value, str):
            return True
        if kind.startswith("list[") and isinstance(value, (list, tuple)):
            inner = kind[5:-1]
            return all(_type_ok(v, inner) for v in value)
        if kind.startswith("tuple[") and isinstance(value, (list, tuple)):
            flat = list(value) if not any(isinstance(v, (list, tuple)) for v in value) else \
                [x for v in value for x in (v if isinstance(v, (list, tuple)) else [v])]
            return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat)
        if kind.startswith("Literal[") and isinstance(value, str):
            return True                              # the value itself is checked by validate()
        if kind in ("NoiseReading", "Any"):
            return True
    return False


def check_fields(obj: Any, where: str) -> None:
    """Raise :class:`ConfigError` naming ``[where] key`` for every field of the dataclass
    ``obj`` whose value has the wrong type (a string where a boolean is expected, a float seed,
    a string where a list is expected)."""
    for f in fields(obj):
        value = getattr(obj, f.name)
        if not _type_ok(value, str(f.type)):
            raise ConfigError(f"[{where}] {f.name} = {value!r}: expected {f.type}, got "
                              f"{type(value).__name__}")


def check(cfg: "RunConfig") -> "RunConfig":
    """Type-check every value of a run configuration against its field (the filter's overrides
    against :class:`~hybridloc.frontends.pf.filter.PFConfig`); returns ``cfg``."""
    for name in ("input", "motion", "backend"):
        check_fields(getattr(cfg, name), name)
    pf = {f.name: f for f in fields(PFConfig)}
    if not isinstance(cfg.filter.preset, str):
        raise ConfigError(f"[filter] preset = {cfg.filter.preset!r}: expected a preset name")
    for key, value in cfg.filter.overrides.items():
        if (("filter", key)) in RENAMED:
            raise ConfigError(f"[filter] {key!r} is now {RENAMED[('filter', key)]!r}")
        if key not in pf:
            raise ConfigError(f"unknown key {key!r} in [filter]")
        if value is not None and not _type_ok(value, str(pf[key].type)):
            raise ConfigError(f"[filter] {key} = {value!r}: expected {pf[key].type}, got "
                              f"{type(value).__name__}")
    for key in ("runs", "seed"):
        v = getattr(cfg, key)
        if not isinstance(v, int) or isinstance(v, bool):
            raise ConfigError(f"{key} = {v!r}: expected an integer")
    if cfg.seed < 0:
        raise ConfigError(f"seed = {cfg.seed}: expected an integer >= 0")
    if cfg.runs < 1:
        raise ConfigError(f"runs = {cfg.runs}: expected an integer >= 1")
    _check_ranges(cfg)
    return cfg


def _positive(x: float) -> bool:
    return math.isfinite(x) and x > 0


def _non_negative(x: float) -> bool:
    return math.isfinite(x) and x >= 0


def _check_ranges(cfg: "RunConfig") -> None:
    """Values of the right type but out of range (a negative or NaN noise, an unknown feed)."""
    m, i, b = cfg.motion, cfg.input, cfg.backend
    rules = [
        ("motion", "rot_std", m.rot_std, _positive(m.rot_std), "> 0"),
        ("motion", "trans_std", m.trans_std, _positive(m.trans_std), "> 0"),
        ("motion", "noise_fraction", m.noise_fraction, _non_negative(m.noise_fraction), ">= 0"),
        ("motion", "noise_reading", m.noise_reading, m.noise_reading in ("std", "variance"),
         "std or variance"),
        ("motion", "cv_window", m.cv_window, m.cv_window >= 1, ">= 1"),
        ("motion", "floor_rad", m.floor_rad, _non_negative(m.floor_rad), ">= 0"),
        ("motion", "floor_m", m.floor_m, _non_negative(m.floor_m), ">= 0"),
        ("motion", "oracle_factor_std", m.oracle_factor_std,
         _non_negative(m.oracle_factor_std), ">= 0"),
        ("motion", "vo_tracker", m.vo_tracker, m.vo_tracker in ("klt", "sift"), "klt or sift"),
        ("motion", "vo_dense_first", m.vo_dense_first,
         len(m.vo_dense_first) <= 8 and all(i >= 1 for i in m.vo_dense_first),
         "at most 8 counts >= 1 (one per pyramid level, the finest first), or [] for one search"),
        ("input", "feed", i.feed, i.feed in ("fused", "unfused"), "fused or unfused"),
        ("input", "cnn_candidates", i.cnn_candidates, i.cnn_candidates >= 1, ">= 1"),
        ("input", "cnn_feature_width", i.cnn_feature_width, i.cnn_feature_width >= 16, ">= 16"),
        ("input", "cnn_refine", i.cnn_refine, i.cnn_refine in CNN_REFINE,
         ", ".join(CNN_REFINE)),
        ("input", "cnn_cov_calibration", i.cnn_cov_calibration,
         i.cnn_cov_calibration in ("none", "floor", "scale"), "none, floor or scale"),
        ("input", "max_time_diff", i.max_time_diff, _positive(i.max_time_diff), "> 0"),
        ("input", "max_unmatched", i.max_unmatched,
         _non_negative(i.max_unmatched) and i.max_unmatched <= 1, "in [0, 1]"),
        ("backend", "robust_threshold", b.robust_threshold, _positive(b.robust_threshold),
         "> 0"),
        ("backend", "cv_acc_rot", b.cv_acc_rot, _positive(b.cv_acc_rot), "> 0"),
        ("backend", "cv_acc_trans", b.cv_acc_trans, _positive(b.cv_acc_trans), "> 0"),
        ("backend", "prior_noise_source", b.prior_noise_source,
         b.prior_noise_source in ("measurements", "config"), "measurements or config"),
        ("backend", "prior_inflation", b.prior_inflation,
         math.isfinite(b.prior_inflation) and b.prior_inflation >= 1, ">= 1"),
        ("backend", "prior_gate", b.prior_gate,
         math.isfinite(b.prior_gate) and 0.5 <= b.prior_gate <= 1, "in [0.5, 1]"),
        ("backend", "prior_consensus", b.prior_consensus, b.prior_consensus == "all"
         or (isinstance(b.prior_consensus, int) and not isinstance(b.prior_consensus, bool)
             and b.prior_consensus >= 0), '"all" or a whole number of frames >= 0'),
        ("backend", "prior_readmit", b.prior_readmit, isinstance(b.prior_readmit, bool),
         "true or false"),
        ("backend", "prior_shared", b.prior_shared,
         b.prior_shared in ("auto", PRIOR_SHARED_TRAINING) or (
            not isinstance(b.prior_shared, (bool, str)) and isinstance(b.prior_shared, (int, float))
            and _non_negative(b.prior_shared)),
         f'"auto", "{PRIOR_SHARED_TRAINING}" or a number >= 0'),
        ("backend", "prior_shared", b.prior_shared, b.prior_shared in (0, "auto")
         or b.priors in ("auto", "measurement"), "0 or auto unless priors are measurement "
         "priors"),
        ("backend", "prior_calibration", b.prior_calibration,
         b.prior_calibration is None or len(b.prior_calibration) == 36, "36 values (6x6)"),
    ]
    for section, key, value, ok, want in rules:
        if not ok:
            raise ConfigError(f"[{section}] {key} = {value!r}: expected {want}")


def _fill(cls, data: dict[str, Any], where: str):
    names = {f.name for f in fields(cls)}
    for key in data:
        if (where, key) in RENAMED:
            raise ConfigError(f"[{where}] {key!r} is now {RENAMED[(where, key)]!r}")
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key{'s' if len(unknown) > 1 else ''} "
                          f"{', '.join(repr(k) for k in unknown)} in [{where}]; "
                          f"expected {', '.join(sorted(names))}")
    return cls(**data)


def from_dict(d: dict[str, Any]) -> RunConfig:
    """A :class:`RunConfig` from a TOML-shaped dict."""
    d = dict(d)
    sections = {"input": InputConfig, "motion": MotionConfig, "backend": BackendConfig}
    kw: dict[str, Any] = {}
    for name, cls in sections.items():
        if name in d:
            sec = d.pop(name)
            if not isinstance(sec, dict):
                raise ConfigError(f"[{name}] must be a table")
            kw[name] = _fill(cls, sec, name)
    if "filter" in d:
        sec = dict(d.pop("filter"))
        preset = sec.pop("preset", "default")
        allowed = {f.name for f in fields(PFConfig)}
        for key in sec:
            if ("filter", key) in RENAMED:
                raise ConfigError(f"[filter] {key!r} is now {RENAMED[('filter', key)]!r} (the "
                                  "particle filter's array engine; 'backend' names the graph "
                                  "smoothers)")
        bad = sorted(set(sec) - allowed)
        if bad:
            raise ConfigError(f"unknown key(s) {', '.join(map(repr, bad))} in [filter]")
        kw["filter"] = FilterConfig(preset, sec)
    unknown = sorted(set(d) - {"runs", "seed"})
    if unknown:
        raise ConfigError(f"unknown top-level key(s) {', '.join(map(repr, unknown))}")
    cfg = check(RunConfig(**kw, **{k: d[k] for k in ("runs", "seed") if k in d}))
    if cfg.runs < 1:
        raise ConfigError(f"runs must be >= 1, got {cfg.runs}")
    return cfg


def _read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        check_regular_file(path)
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None


def load(path: str | Path) -> RunConfig:
    """Read a TOML run configuration."""
    return from_dict(_read_toml(path))


def named_keys(path: str | Path) -> set[tuple[str | None, str]]:
    """The ``(section, key)`` pairs a TOML run configuration gives (section None for the top
    level): what a file names, as opposed to what its defaults fill in."""
    d = _read_toml(path)
    return {(k, kk) for k, v in d.items() if isinstance(v, dict) for kk in v} | \
        {(None, k) for k, v in d.items() if not isinstance(v, dict)}


def to_dict(cfg: RunConfig) -> dict[str, Any]:
    d = dataclasses.asdict(cfg)
    f = d.pop("filter")
    d["filter"] = {"preset": f["preset"], **f["overrides"]}
    return d


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if not (isinstance(v, float) and v != v) else "nan"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps(cfg: RunConfig) -> str:
    """TOML text of ``cfg`` (None values are left out: they mean "not given")."""
    d = to_dict(cfg)
    top = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict) and
           v is not None]
    out = ["# hybridloc run configuration, as run"] + top
    for k, v in d.items():
        if isinstance(v, dict):
            out.append(f"\n[{k}]")
            out += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items() if vv is not None]
    return "\n".join(out) + "\n"
