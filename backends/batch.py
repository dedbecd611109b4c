"""Batch reference: Levenberg-Marquardt over the whole trajectory with the same factors as the
sliding window (for comparison and tests), marginal covariances from ``gtsam.Marginals``."""
from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np

from hybridloc.backends.factors import (
    BackendResult,
    ChainAnchors,
    EstimateStream,
    GraphInput,
    V,
    X,
    check_motion_factors,
    frame_graph,
    indeterminate_hint,
    poses_to_trajectory,
)
from hybridloc.defaults import CV_ACC_ROT, CV_ACC_TRANS, HUBER_THRESHOLD
from hybridloc.errors import BackendError
from hybridloc.events import Event


@dataclass(frozen=True)
class BatchConfig:
    robust: str = "none"
    robust_threshold: float = HUBER_THRESHOLD
    max_iterations: int = 100
    relative_error_tol: float = 1e-12
    absolute_error_tol: float = 1e-12
    reanchor: bool = True
    covariances: bool = True
    motion_factors: str = "between"
    cv_acc_rot: float = CV_ACC_ROT
    cv_acc_trans: float = CV_ACC_TRANS


def build_graph(g: GraphInput, robust: str = "none", threshold: float = HUBER_THRESHOLD,
                reanchor: bool = True, motion_factors: str = "between",
                cv_acc: tuple[float, float] = (CV_ACC_ROT, CV_ACC_TRANS)
                ) -> tuple["gtsam.NonlinearFactorGraph", "gtsam.Values", dict[int, list[Event]],
                           np.ndarray]:
    """All frames' factors and initial values in one graph, with the events and which
    frames are anchored (:class:`ChainAnchors`)."""
    check_motion_factors(motion_factors, cv_acc)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    events: dict[int, list[Event]] = {}
    previous, anchors = None, ChainAnchors()
    for k in range(len(g)):
        factors, guess, ev, velocity, linked = frame_graph(
            g, k, previous, robust, threshold, motion_factors, cv_acc, reanchor, anchors.last)
        anchors.add(g.valid[k], linked)
        for f in factors:
            graph.add(f)
        if ev:
            events[k] = ev
        values.insert(X(k), guess)
        if velocity is not None:
            values.insert(V(k), velocity)
        previous = guess
    return graph, values, events, anchors.mask()


class BatchSmoother:
    """Full-trajectory Levenberg-Marquardt; the stream is named ``batch``."""

    backend_name = "batch"
    config_class = BatchConfig

    def __init__(self, config: BatchConfig | None = None) -> None:
        self.config = config or BatchConfig()

    def run(self, g: GraphInput, progress: bool = False) -> BackendResult:
        c = self.config
        t0 = time.perf_counter()
        graph, values, events, anchored = build_graph(g, c.robust, c.robust_threshold, c.reanchor,
                                            c.motion_factors, (c.cv_acc_rot, c.cv_acc_trans))
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(c.max_iterations)
        p.setRelativeErrorTol(c.relative_error_tol)
        p.setAbsoluteErrorTol(c.absolute_error_tol)
        try:
            est = gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()
            poses = [est.atPose3(X(k)) for k in range(len(g))]
            covs = np.full((len(g), 6, 6), np.nan)
            if c.covariances:
                m = gtsam.Marginals(graph, est)
                covs = np.array([m.marginalCovariance(X(k)) for k in range(len(g))])
        except RuntimeError as e:
            raise BackendError(f"batch optimization could not solve: {indeterminate_hint(e)}"
                               ) from None
        secs = np.full(len(g), (time.perf_counter() - t0) / max(1, len(g)))
        return BackendResult({"batch": EstimateStream(
            poses_to_trajectory(poses, g.priors), covs, None if anchored.all() else anchored)},
            secs, events)
