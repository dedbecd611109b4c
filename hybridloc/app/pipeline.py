"""The pipeline: measurement source -> filter frontend (with a motion source) -> backends.

Four small interfaces (protocols), one composing function :func:`run_pipeline`, and
:func:`evaluate` for the paper's metrics of every stream. Frontends and backends are found by
name: any class in a module of ``hybridloc.frontends`` with a ``frontend_name`` attribute, or of
``hybridloc.backends`` with a ``backend_name`` attribute, is available (``available_frontends``,
``available_backends``): adding one means writing that class, nothing else.

Every stream is a camera-to-world :class:`~hybridloc.io.trajectory.Trajectory` over the same frames,
with per-frame 6x6 covariances in gtsam's ``[rotation, translation]`` body chart when known.
"""
from __future__ import annotations

import importlib
import pkgutil
import time
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from hybridloc.errors import ConfigError
from hybridloc.evaluation.metrics import ate_rpe_summary, paper_statistics, table1
from hybridloc.io.trajectory import Trajectory


# ------------------------------------------------------------------------------ interfaces

@dataclass
class MeasurementStream:
    """Absolute pose measurements over N frames.

    ``frames``: the measurement of each frame (camera-to-world; where ``valid[k]`` is False the
    frame has none and its pose is a placeholder); ``covs``: per-frame 6x6 gtsam-chart
    covariances or None; ``groundtruth``: aligned to the frames, or None; ``extra``: further
    streams to evaluate, aligned to the frames (``unfused``/``fused`` or ``measurements``),
    each evaluated on the frames of ``extra_valid[name]`` (default: ``valid``); ``info``: what
    loading found (dropped frames and the like).
    """

    frames: Trajectory
    valid: np.ndarray
    covs: np.ndarray | None = None
    groundtruth: Trajectory | None = None
    extra: dict[str, Trajectory] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    extra_valid: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)


@runtime_checkable
class MeasurementSource(Protocol):
    """Turns its input (pose files, or images through the CNN) into a measurement stream."""

    def load(self) -> MeasurementStream: ...


@runtime_checkable
class FilterFrontend(Protocol):
    """Filters a measurement stream with a motion source: ``run`` returns an object with
    ``trajectory``, ``covs (N,6,6)``, ``motions`` (input into each frame) and ``step_seconds``."""

    frontend_name: str

    def run(self, stream: MeasurementStream, motion, seed: int, progress: bool = False): ...


@runtime_checkable
class Backend(Protocol):
    """Smooths a :class:`~hybridloc.backends.factors.GraphInput` into named streams."""

    backend_name: str

    def run(self, g, progress: bool = False): ...


# -------------------------------------------------------------------------------- discovery

def _discover(package: str, attr: str) -> dict[str, type]:
    pkg = importlib.import_module(package)
    found: dict[str, type] = {}
    for m in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}."):
        try:
            mod = importlib.import_module(m.name)
        except ImportError:  # an optional dependency is missing: that module is unavailable
            continue
        for obj in vars(mod).values():
            if isinstance(obj, type) and isinstance(getattr(obj, attr, None), str):
                found[getattr(obj, attr)] = obj
    return found


def available_frontends() -> dict[str, type]:
    """Filter frontends by name (``pf``, ...)."""
    return _discover("hybridloc.frontends", "frontend_name")


def available_backends() -> dict[str, type]:
    """Backends by name (``isam2``, ``batch``, ...)."""
    return _discover("hybridloc.backends", "backend_name")


def make_backend(name: str, options: dict[str, Any]):
    """A backend by name, configured from ``options`` (keys its config class does not have are
    ignored, so that one ``[backend]`` table serves every backend)."""
    table = available_backends()
    if name not in table:
        raise ConfigError(f"unknown backend {name!r}; one of none, {', '.join(sorted(table))}")
    cls = table[name]
    cfg_cls = cls.config_class
    names = {f for f in cfg_cls.__dataclass_fields__}
    return cls(cfg_cls(**{k: v for k, v in options.items() if k in names}))


# ---------------------------------------------------------------------------------- compose

@dataclass
class Stream:
    """One estimate stream: trajectory, covariances (or None), mask of frames it covers."""

    trajectory: Trajectory
    covs: np.ndarray | None = None
    valid: np.ndarray | None = None

    def evaluated(self) -> Trajectory:
        """The poses that are evaluated: all, or those of the frames in ``valid``."""
        return self.trajectory if self.valid is None else self.trajectory.subset(self.valid)

    def reference(self, gt: Trajectory) -> Trajectory:
        """The ground truth of the frames :meth:`evaluated` returns."""
        return gt if self.valid is None else gt.subset(self.valid)


@dataclass
class PipelineResult:
    """Every stream of one run, by name, with ground truth, timings and events."""

    seed: int
    streams: dict[str, Stream]
    groundtruth: Trajectory | None
    timings_ms_per_frame: dict[str, float]
    events: dict[str, dict[int, list[str]]]


PRIORS = ("posterior", "update")


def run_pipeline(stream: MeasurementStream, motion, frontend, backends: Sequence = (),
                 seed: int = 0, progress: bool = False, priors: str = "posterior"
                 ) -> PipelineResult:
    """Filter ``stream`` with ``frontend`` and ``motion``, then smooth with each backend.

    ``priors``: ``posterior`` (the frontend's estimates and covariances) or ``update`` (its
    measurement updates as equivalent measurements, a frontend with ``update_priors()``).

    Streams: the measurement streams (``measurements`` or ``unfused``/``fused``, only on frames
    that have one), the frontend's (named by its ``frontend_name``), and each backend's.
    """
    from hybridloc.backends.factors import GraphInput
    streams: dict[str, Stream] = {name: Stream(tr, None, stream.extra_valid.get(name,
                                                                                stream.valid))
                                  for name, tr in stream.extra.items()}
    n = max(1, len(stream))
    timings: dict[str, float] = {}
    events: dict[str, dict[int, list[str]]] = {}
    t0 = time.perf_counter()
    fr = frontend.run(stream, motion, seed, progress=progress)
    timings[frontend.frontend_name] = (time.perf_counter() - t0) / n * 1e3
    streams[frontend.frontend_name] = Stream(fr.trajectory, fr.covs)
    if hasattr(fr, "events") and fr.events():
        events[frontend.frontend_name] = fr.events()
    if priors == "update":
        if not hasattr(fr, "update_priors"):
            raise ConfigError(f"priors 'update' need a frontend that reports its updates; "
                              f"{frontend.frontend_name!r} does not")
        g = GraphInput(*fr.update_priors(), fr.motions)
    elif priors == "posterior":
        g = GraphInput(fr.trajectory, fr.covs, fr.motions)
    else:
        raise ConfigError(f"priors must be one of {PRIORS}, got {priors!r}")
    for b in backends:
        t0 = time.perf_counter()
        br = b.run(g, progress=progress)
        timings[b.backend_name] = (time.perf_counter() - t0) / n * 1e3
        for name, s in br.streams.items():
            streams[name] = Stream(s.trajectory, s.covs)
        if br.events:
            events[b.backend_name] = br.events
    return PipelineResult(seed, streams, stream.groundtruth, timings, events)


# ------------------------------------------------------------------------------- evaluation

def evaluate_stream(est: Trajectory, gt: Trajectory) -> dict[str, Any]:
    """The metrics.json block of one stream: translation, rotation (chordal), rotation_deg
    statistics over frames, plus ATE and RPE (evo's definitions, no alignment)."""
    out: dict[str, Any] = dict(paper_statistics(est, gt))
    out.update(ate_rpe_summary(est, gt))
    out["n_frames"] = len(est)
    return out


def evaluate(result: PipelineResult) -> dict[str, dict[str, Any]]:
    """:func:`evaluate_stream` for every stream of a run (needs ground truth)."""
    if result.groundtruth is None:
        raise ConfigError("evaluation needs ground truth")
    gt = result.groundtruth
    return {name: evaluate_stream(s.evaluated(), s.reference(gt))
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
