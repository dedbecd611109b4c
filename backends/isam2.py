"""Sliding-window iSAM2 (gtsam ``IncrementalFixedLagSmoother``) over the filter's priors.

Each frame adds a ``Pose3`` variable, its ``PriorFactorPose3`` and the ``BetweenFactorPose3`` of
the motion input (see :mod:`hybridloc.backends.factors`). The window is given in frames
(``lag_frames``: the smoother's clock is the frame index) or in seconds (``lag_seconds``: the
stream's timestamps).

Streams per frame k:

* ``isam2_causal``: the estimate of x_k right after frame k is added (available online);
* ``isam2_lagged``: the estimate of x_k once the window has moved past it (the last estimate
  before it is marginalized), or at the end of the stream;
* ``isam2_smoothed``: at the end, the final estimate of every frame: the window's variables from
  the last solution, older ones from just before they left the window.

Known gtsam traps handled here: ``findUnusedFactorSlots`` is always on (the factor graph grows
without bound otherwise); gtsam's ``RuntimeError`` for an indeterminate system becomes
:class:`~hybridloc.errors.BackendError` with the frame index, and a frame that would be
unconstrained (no prior and no motion input) is re-anchored with a weak prior at its best guess
when ``reanchor`` is on, reported in ``events``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np
from tqdm import tqdm

from hybridloc.backends.factors import (
    BackendResult,
    ChainAnchors,
    GraphBuffer,
    GraphInput,
    V,
    X,
    check_motion_factors,
    frame_graph,
    indeterminate_hint,
    poses_to_trajectory,
    prior_factor,
)
from hybridloc.defaults import CV_ACC_ROT, CV_ACC_TRANS, HUBER_THRESHOLD
from hybridloc.errors import BackendError, ConfigError
from hybridloc.events import Event
from hybridloc.io.streams import EstimateStream


@dataclass(frozen=True)
class ISAM2Config:
    """``lag_frames`` or ``lag_seconds`` (one of them); robust kernel on priors with its threshold
    (whitened units); iSAM2 relinearization; ``final_iterations``: extra updates at the end;
    ``motion_factors``: ``between`` (from the motion inputs), ``constant-velocity`` (zero
    acceleration over three frames, ``cv_acc_rot`` rad/s and ``cv_acc_trans`` m/s of velocity
    change per sqrt(s); see :func:`~hybridloc.backends.factors.frame_factors`), ``both``, or
    ``wnoa`` (the same model as gtsam's white-noise-on-acceleration factor over a velocity
    variable per frame, marginalized with its frame)."""

    lag_frames: int | None = 30
    lag_seconds: float | None = None
    robust: str = "none"
    robust_threshold: float = HUBER_THRESHOLD
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    reanchor: bool = True
    final_iterations: int = 3
    covariances: bool = True
    motion_factors: str = "between"
    cv_acc_rot: float = CV_ACC_ROT
    cv_acc_trans: float = CV_ACC_TRANS

    def validate(self) -> "ISAM2Config":
        check_motion_factors(self.motion_factors, (self.cv_acc_rot, self.cv_acc_trans))
        if (self.lag_frames is None) == (self.lag_seconds is None):
            raise ConfigError("give exactly one of lag_frames and lag_seconds")
        if self.lag_frames is not None and self.lag_frames < 1:
            raise ConfigError(f"lag_frames must be >= 1, got {self.lag_frames}")
        if self.lag_seconds is not None and self.lag_seconds <= 0:
            raise ConfigError(f"lag_seconds must be > 0, got {self.lag_seconds}")
        return self


def isam2_params(cfg: ISAM2Config) -> "gtsam.ISAM2Params":
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(cfg.relinearize_threshold)
    p.relinearizeSkip = cfg.relinearize_skip
    p.findUnusedFactorSlots = True
    return p


@dataclass
class FrameEstimate:
    """A pose of frame ``frame`` with its marginal covariance (gtsam chart; NaN when
    covariances are off)."""

    frame: int
    pose: "gtsam.Pose3"
    cov: np.ndarray
    #: tied to some prior (:class:`~hybridloc.backends.factors.ChainAnchors`); where not, the
    #: pose is an arbitrary re-anchoring guess, no estimate
    anchored: bool = True


@dataclass
class ISAM2Step:
    """What adding one frame gave: its causal estimate, and the lagged estimates of the frames
    that left the window in this step (final from now on)."""

    causal: FrameEstimate
    finalized: list[FrameEstimate]
    events: list[Event]


class SlidingWindowISAM2:
    """Fixed-lag iSAM2 smoother. Streaming: :meth:`start`, then :meth:`add` per frame (its
    causal estimate comes back at once, with the frames that became final), then
    :meth:`finish` (the frames still in the window). :meth:`run` does that over a whole
    :class:`GraphInput`."""

    backend_name = "isam2"
    config_class = ISAM2Config

    def __init__(self, config: ISAM2Config | None = None) -> None:
        self.config = (config or ISAM2Config()).validate()
        c = self.config
        lag = c.lag_frames - 1e-9 if c.lag_frames is not None else c.lag_seconds
        assert lag is not None                      # validate(): exactly one of the two
        self.lag = float(lag)
        self.smoother: gtsam.IncrementalFixedLagSmoother
        self.start()

    def start(self) -> None:
        """A fresh gtsam smoother and an empty graph buffer."""
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag, isam2_params(self.config))
        self.buffer = GraphBuffer()
        self._in_window: list[int] = []
        self._previous: gtsam.Pose3 | None = None
        self._anchors = ChainAnchors()

    def _clock(self, k: int) -> float:
        return float(k) if self.config.lag_frames is not None else \
            float(self.buffer.priors.timestamps[k])

    def _estimate(self, est: "gtsam.Values", j: int) -> FrameEstimate:
        cov = self.smoother.marginalCovariance(X(j)) if self.config.covariances else \
            np.full((6, 6), np.nan)
        return FrameEstimate(j, est.atPose3(X(j)), np.asarray(cov), self._anchors[j])

    def add_priors(self, priors: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]
                   ) -> list[int]:
        """Priors ``(frame, R, t, cov)`` for frames added before without one (a measurement
        let in after its frame), in one update of their own. Only frames still in the window
        can take one: returns the frames that did."""
        c = self.config
        taken, graph = [], gtsam.NonlinearFactorGraph()
        for j, R, t, cov in priors:
            if j not in self._in_window or self.buffer.valid[j]:
                continue
            self.buffer.set_prior(j, R, t, cov)
            for f in prior_factor(self.buffer, j, c.robust, c.robust_threshold):
                graph.add(f)
            taken.append(j)
        if taken:
            try:
                self.smoother.update(graph, gtsam.Values(),
                                     gtsam.FixedLagSmootherKeyTimestampMap())
            except RuntimeError as e:
                raise BackendError(f"iSAM2 could not solve: {indeterminate_hint(e)}",
                                   frame=taken[0]) from None
        return taken

    def add(self, R: np.ndarray, t: np.ndarray, cov: np.ndarray, valid: bool, motion,
            timestamp: float, segment: int) -> ISAM2Step:
        """Add the next frame: its prior ``(R, t)`` with ``cov`` (gtsam chart) when ``valid``,
        the motion input into it (or None), its timestamp (s) and segment id."""
        c = self.config
        g = self.buffer
        k = g.append(R, t, cov, valid, motion, timestamp, segment)
        factors, guess, events, velocity, linked = frame_graph(
            g, k, self._previous, c.robust, c.robust_threshold, c.motion_factors,
            (c.cv_acc_rot, c.cv_acc_trans), c.reanchor, self._anchors.last)
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(f)
        values = gtsam.Values()
        values.insert(X(k), guess)
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        now = self._clock(k)
        stamps.insert((X(k), now))
        if velocity is not None:
            values.insert(V(k), velocity)
            stamps.insert((V(k), now))
        # the variables about to leave the window: record their last estimate now
        leaving = [j for j in self._in_window if now - self._clock(j) > self.lag]
        finalized: list[FrameEstimate] = []
        if leaving:
            est = self.smoother.calculateEstimate()
            finalized = [self._estimate(est, j) for j in leaving]
            self._in_window = [j for j in self._in_window if j not in leaving]
        self._anchors.add(g.valid[k], linked)
        try:
            self.smoother.update(graph, values, stamps)
            causal = self._estimate(self.smoother.calculateEstimate(), k)
        except RuntimeError as e:
            raise BackendError(f"iSAM2 could not solve: {indeterminate_hint(e)}",
                               frame=k) from None
        self._in_window.append(k)
        self._previous = causal.pose
        return ISAM2Step(causal, finalized, events)

    def finish(self) -> list[FrameEstimate]:
        """``final_iterations`` more updates, then the final estimates of the frames still in
        the window (their lagged and smoothed estimate)."""
        try:
            for _ in range(self.config.final_iterations):
                self.smoother.update()
            est = self.smoother.calculateEstimate()
        except RuntimeError as e:
            raise BackendError(f"iSAM2 could not solve at the end: {indeterminate_hint(e)}",
                               frame=len(self.buffer) - 1) from None
        return [self._estimate(est, j) for j in self._in_window]

    def run(self, g: GraphInput, progress: bool = False) -> BackendResult:
        """Smooth ``g`` from scratch (a fresh gtsam smoother for every call)."""
        self.start()
        n = len(g)
        causal: list = [None] * n
        causal_cov = np.full((n, 6, 6), np.nan)
        lagged: list = [None] * n
        lagged_cov = np.full((n, 6, 6), np.nan)
        causal_ok, lagged_ok = np.ones(n, dtype=bool), np.ones(n, dtype=bool)
        secs = np.zeros(n)
        events: dict[int, list[Event]] = {}
        it = range(n)
        if progress:
            it = tqdm(it, desc="iSAM2", unit="frame", leave=False, delay=1.0)
        for k in it:
            t0 = time.perf_counter()
            step = self.add(*GraphBuffer.frame_of(g, k))
            causal[k], causal_cov[k] = step.causal.pose, step.causal.cov
            causal_ok[k] = step.causal.anchored
            for e in step.finalized:
                lagged[e.frame], lagged_cov[e.frame] = e.pose, e.cov
                lagged_ok[e.frame] = e.anchored
            if step.events:
                events[k] = step.events
            secs[k] = time.perf_counter() - t0
        smoothed, smoothed_cov = list(lagged), lagged_cov.copy()
        for e in self.finish():
            smoothed[e.frame] = lagged[e.frame] = e.pose
            smoothed_cov[e.frame] = lagged_cov[e.frame] = e.cov
            lagged_ok[e.frame] = e.anchored      # the smoothed stream estimates the same frames
        like = g.priors

        def stream(poses: list, covs: np.ndarray, ok: np.ndarray) -> EstimateStream:
            return EstimateStream(poses_to_trajectory(poses, like), covs,
                                  None if ok.all() else ok)

        return BackendResult({
            "isam2_causal": stream(causal, causal_cov, causal_ok),
            "isam2_lagged": stream(lagged, lagged_cov, lagged_ok),
            "isam2_smoothed": stream(smoothed, smoothed_cov, lagged_ok),
        }, secs, events)
