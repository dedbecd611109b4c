"""Visual odometry as a motion source: the filter's motion model samples the odometry's own
covariance, and the graph's between factors state it.

:class:`VisualOdometryMotion` holds one :class:`~hybridloc.frontends.vo.rgbd.VOResult` per frame
(None at a segment's first frame). Where the odometry failed, the frame gets the
constant-velocity prediction from the filter's own estimates with the configured (wide)
covariance for the filter, and a between factor of :data:`~hybridloc.frontends.vo.rgbd.
FAILED_SIGMAS` for the graph: a wide input, never a confident wrong one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from hybridloc.frontends.pf.motion import ConstantVelocityMotion, MotionInput
from hybridloc.frontends.vo.rgbd import FAILED_SIGMAS, VOResult
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import compose, matrix_to_euler_zyx


@dataclass
class VisualOdometryMotion:
    """Motion inputs from per-frame odometry (``results[k]``: frame k-1 to k, or None).
    ``fallback``: the constant-velocity source for frames whose odometry failed."""

    results: Sequence[VOResult | None]
    fallback: ConstantVelocityMotion
    name: str = "vo"

    def motion(self, k: int, history: Sequence[tuple[np.ndarray, np.ndarray]] = ()
               ) -> MotionInput | None:
        if k < 1 or k >= len(self.results) or self.results[k] is None:
            return None
        r = self.results[k]
        assert r is not None
        if not r.ok:
            m = self.fallback.motion(k, history)
            if m is None:
                return None
            wide = np.diag([FAILED_SIGMAS[0] ** 2] * 3 + [FAILED_SIGMAS[1] ** 2] * 3)
            return MotionInput(m.R, m.t, m.paper, m.cov, wide)
        Ra, ta = history[-1] if len(history) else (np.eye(3), np.zeros(3))
        Rb, tb = compose(Ra, ta, r.R, r.t)
        paper = np.concatenate([tb - ta, matrix_to_euler_zyx(r.R)])
        return MotionInput(r.R, r.t, paper, r.cov, r.cov)

    def chained(self, start: tuple[np.ndarray, np.ndarray], like: Trajectory) -> Trajectory:
        """The odometry alone, chained from ``start`` (camera-to-world) over the frames of
        ``like`` (failed frames and segment starts keep the previous pose): for drift
        figures."""
        n = len(like)
        R, t = np.empty((n, 3, 3)), np.empty((n, 3))
        R[0], t[0] = start
        for k in range(1, n):
            r = self.results[k] if k < len(self.results) else None
            if r is not None and r.ok:
                R[k], t[k] = compose(R[k - 1], t[k - 1], r.R, r.t)
            else:
                R[k], t[k] = R[k - 1], t[k - 1]
        return Trajectory(like.timestamps, R, t, like.names, like.segments)
