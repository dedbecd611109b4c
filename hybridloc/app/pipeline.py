"""The offline pipeline: a measurement stream stepped through the streaming
:class:`~hybridloc.app.localizer.Localizer` (filter frontend with a motion source, then the
backends), and :func:`evaluate` for the paper's metrics of every stream.

Frontends and backends are found by name in :mod:`hybridloc.app.registry`. Every stream is a
camera-to-world :class:`~hybridloc.io.trajectory.Trajectory` over the same frames, with
per-frame 6x6 covariances in gtsam's ``[rotation, translation]`` body chart when known.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np
from tqdm import tqdm

from hybridloc.app.localizer import Frame, Localizer, latency_summary
from hybridloc.backends.measurement_noise import MeasurementPriors
from hybridloc.errors import ConfigError
from hybridloc.evaluation.consistency import anees_summary, nees
from hybridloc.evaluation.drift import drift_summary
from hybridloc.evaluation.metrics import ate_rpe_summary, paper_statistics, recall, table1
from hybridloc.events import Event
from hybridloc.frontends.pf.filter import PFConfig
from hybridloc.frontends.pf.motion import MotionSource
from hybridloc.frontends.vo.motion import VisualOdometryMotion
from hybridloc.io.streams import EstimateStream, MeasurementStream
from hybridloc.io.trajectory import Trajectory

# ------------------------------------------------------------------------------ interfaces


@runtime_checkable
class MeasurementSource(Protocol):
    """Turns its input (pose files, or images through the CNN) into a measurement stream."""

    def load(self) -> MeasurementStream: ...


@runtime_checkable
class FilterFrontend(Protocol):
    """A filter frontend: its name, its filter's configuration, and whether it reports each
    frame's measurement update (for ``priors = "update"``)."""

    frontend_name: str
    config: PFConfig
    report_updates: bool


# ---------------------------------------------------------------------------------- compose

@dataclass
class PipelineResult:
    """Every stream of one run, by name, with ground truth, timings and events."""

    seed: int
    streams: dict[str, EstimateStream]
    groundtruth: Trajectory | None
    timings_ms_per_frame: dict[str, float]
    events: dict[str, dict[int, list[Event]]]
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)


def stream_frame(stream: MeasurementStream, k: int) -> Frame:
    """Frame k of a measurement stream as the localizer's input."""
    tr = stream.frames
    pose = (tr.R[k], tr.t[k]) if stream.valid[k] else None
    cov = None if stream.covs is None or not stream.valid[k] else stream.covs[k]
    return Frame(float(tr.timestamps[k]), pose, cov,
                 name=None if tr.names is None else tr.names[k], segment=int(tr.segments[k]))


def run_pipeline(stream: MeasurementStream, motion: MotionSource, frontend: FilterFrontend,
                 backends: Sequence = (), seed: int = 0, progress: bool = False,
                 priors: str = "posterior", prior_model: MeasurementPriors | None = None
                 ) -> PipelineResult:
    """Step a :class:`~hybridloc.app.localizer.Localizer` (``frontend``'s filter, ``motion``,
    ``backends``) over every frame of ``stream``, then finish it: the offline run is the online
    localizer, frame by frame.

    ``priors``: ``posterior`` (the filter's estimates and covariances), ``update`` (its
    measurement updates as equivalent measurements; a frontend made with
    ``report_updates=True``) or ``measurement`` (the raw measurements, with ``prior_model``'s
    covariances).

    Streams: the measurement streams (``measurements`` or ``unfused``/``fused``, only on frames
    that have one), the filter's (``pf``), and each backend's.
    """
    if priors == "update" and not frontend.report_updates:
        raise ConfigError(f"priors 'update' need a frontend that reports its updates; "
                          f"{frontend.frontend_name!r} does not (report_updates=False)")
    loc = Localizer(frontend.config, motion, backends, priors, seed, prior_model=prior_model)
    it = range(len(stream))
    if progress:
        it = tqdm(it, desc="localizer", unit="frame", leave=False, delay=1.0)
    for k in it:
        loc.step(stream_frame(stream, k))
    loc.finish(progress)
    streams = stream.extra_streams()
    streams.update(loc.streams())
    if isinstance(motion, VisualOdometryMotion) and "pf" in streams:
        pf = streams["pf"].trajectory         # the odometry alone, from the first estimate
        streams["vo"] = EstimateStream(motion.chained((pf.R[0], pf.t[0]), pf))
    lat = latency_summary(loc.latency)
    n = max(1, len(stream))
    timings = {frontend.frontend_name: lat["filter"]["mean"]} if "filter" in lat else {}
    for b in loc.streaming:
        timings[b.backend_name] = lat[b.backend_name]["mean"]
    for name, secs in loc.offline_seconds.items():
        timings[name] = secs / n * 1e3
    return PipelineResult(seed, streams, stream.groundtruth, timings, loc.events, lat)


# ------------------------------------------------------------------------------- evaluation

def evaluate_stream(est: Trajectory, gt: Trajectory, covs: np.ndarray | None = None
                    ) -> dict[str, Any]:
    """The metrics.json block of one stream: translation, rotation (chordal), rotation_deg
    statistics over frames, ATE and RPE (evo's definitions, no alignment), the relocalization
    recall at :data:`~hybridloc.evaluation.metrics.RECALL_THRESHOLDS`, drift per metre
    (``rpe_per_m``: RPE over 1 m of path, each pair's error over its path; ``kitti``: KITTI's
    segment errors) and, for a stream with covariances, their consistency (``nees``)."""
    out: dict[str, Any] = dict(paper_statistics(est, gt))
    out.update(ate_rpe_summary(est, gt))
    out["recall"] = recall(est, gt)
    out.update(drift_summary(est, gt))
    if covs is not None:
        out["nees"] = anees_summary(nees(est, gt, covs), segments=est.segments)
    out["n_frames"] = len(est)
    return out


def evaluate(result: PipelineResult) -> dict[str, dict[str, Any]]:
    """:func:`evaluate_stream` for every stream of a run (needs ground truth)."""
    if result.groundtruth is None:
        raise ConfigError("evaluation needs ground truth")
    gt = result.groundtruth
    return {name: evaluate_stream(s.evaluated(), s.reference(gt), s.evaluated_covs())
            for name, s in result.streams.items()}


def table1_over_runs(results: Sequence[PipelineResult], single=("unfused", "fused",
                                                                 "measurements", "cnn_unfused",
                                                                 "cnn_fused")
                     ) -> dict[str, dict[str, float]]:
    """The paper's Table 1 over repeated runs: rows for the single measurement streams, and an
    upper and lower bound over runs for every other stream (``pf_upper``, ``isam2_lagged_lower``,
    ...), each for ``translation`` and ``rotation``."""
    if not results:
        return {}
    first = results[0]
    gt = first.groundtruth
    if gt is None:
        raise ConfigError("Table 1 needs ground truth")
    rows: dict[str, dict[str, float]] = {}
    singles = {}
    for name in single:
        if name in first.streams:
            s = first.streams[name]
            singles[name] = s
    for name, s in singles.items():
        rows.update(table1({name: s.evaluated()}, [], s.reference(gt)))
    for name in first.streams:
        if name in singles:
            continue
        runs = [r.streams[name].trajectory for r in results]
        rows.update({k: v for k, v in table1({}, runs, gt, pf_name=name).items()})
    return rows
