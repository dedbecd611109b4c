"""Visual odometry as a motion source: the filter's motion model samples the odometry's own
covariance, and the graph's between factors state it.

:class:`VisualOdometryMotion` holds one :class:`~hybridloc.frontends.vo.result.VOResult` per frame
(None at a segment's first frame). Where the odometry failed, the frame gets the
constant-velocity prediction from the filter's own estimates with the configured (wide)
covariance for the filter, and a between factor of :data:`~hybridloc.frontends.vo.result.
FAILED_SIGMAS` for the graph: a wide input, never a confident wrong one.

Monocular (scale-free) results: the translation's length is the speed of the filter's own
recent estimates (the constant-velocity prediction's), along the measured direction. The
input's covariance says how little is known along it: the constant-velocity translation
variance along the direction, the direction's own variance times the speed across it, in
gtsam's chart. The graph gets the rotation and direction alone (``MotionInput.essential``: a
``gtsam.EssentialMatrixConstraint``). Where only the rotation was observed, the translation is
the constant-velocity prediction's, with its covariance.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import gtsam
import numpy as np

from hybridloc.frontends.pf.motion import ConstantVelocityMotion, MotionInput
from hybridloc.frontends.vo.result import FAILED_SIGMAS, VOResult
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import compose, matrix_to_euler_zyx

#: The translation standard deviation (m) of a between factor that measures only a rotation (a
#: monocular pair without parallax): a factor that says nothing about the translation.
UNOBSERVED_SIGMA = 100.0


@dataclass
class VisualOdometryMotion:
    """Motion inputs from per-frame odometry (``results[k]``: frame k-1 to k, or None).
    ``fallback``: the constant-velocity source for frames whose odometry failed."""

    results: Sequence[VOResult | None]
    fallback: ConstantVelocityMotion
    name: str = "vo"
    #: the scaled motions the filter was given for scale-free results (the last run's), for
    #: :meth:`chained`
    scaled: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def motion(self, k: int, history: Sequence[tuple[np.ndarray, np.ndarray]] = (),
               stamps: Sequence[float] = ()) -> MotionInput | None:
        if k < 1 or k >= len(self.results) or self.results[k] is None:
            return None
        r = self.results[k]
        assert r is not None
        if not r.ok:
            m = self.fallback.motion(k, history, stamps)
            if m is None:
                return None
            wide = np.diag([FAILED_SIGMAS[0] ** 2] * 3 + [FAILED_SIGMAS[1] ** 2] * 3)
            return MotionInput(m.R, m.t, m.paper, m.cov, wide)
        Ra, ta = history[-1] if len(history) else (np.eye(3), np.zeros(3))
        factor_cov = r.cov
        if r.scale_free:
            cvm = self.fallback.motion(k, history, stamps)
            assert cvm is not None                 # k >= 1
            R, t, cov, essential = scale_free_input(r, cvm.t, cvm.cov)
            self.scaled[k] = (R, t)
            # the graph gets what was measured: rotation and direction (essential), or the
            # rotation alone (a between factor whose translation says nothing)
            factor_cov = np.zeros((6, 6))
            factor_cov[:3, :3] = cov[:3, :3]
            factor_cov[3:, 3:] = UNOBSERVED_SIGMA ** 2 * np.eye(3)
        else:
            R, t, cov, essential = r.R, r.t, r.cov, None
        Rb, tb = compose(Ra, ta, R, t)
        paper = np.concatenate([tb - ta, matrix_to_euler_zyx(R)])
        return MotionInput(R, t, paper, cov, factor_cov, essential)

    def chained(self, start: tuple[np.ndarray, np.ndarray], like: Trajectory) -> Trajectory:
        """The odometry alone, chained from ``start`` (camera-to-world) over the frames of
        ``like`` (failed frames and segment starts keep the previous pose; scale-free motions
        at the length the filter was given): for drift figures."""
        n = len(like)
        R, t = np.empty((n, 3, 3)), np.empty((n, 3))
        R[0], t[0] = start
        for k in range(1, n):
            r = self.results[k] if k < len(self.results) else None
            if r is not None and r.scale_free and k in self.scaled:
                R[k], t[k] = compose(R[k - 1], t[k - 1], *self.scaled[k])
            elif r is not None and r.ok and not r.scale_free:
                R[k], t[k] = compose(R[k - 1], t[k - 1], r.R, r.t)
            else:
                R[k], t[k] = R[k - 1], t[k - 1]
        return Trajectory(like.timestamps, R, t, like.names, like.segments)


def scale_free_input(r: VOResult, cv_t: np.ndarray, cv_cov: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
    """A monocular result as a motion input ``(R, t, cov, essential)``, given the
    constant-velocity prediction's translation ``cv_t`` and covariance ``cv_cov`` (gtsam chart).

    Essential: ``t = s d`` with ``s = |cv_t|``; in camera k-1's frame the translation's error is
    ``d ds + s_eff B dxi`` (``B`` the direction's ``Unit3`` basis, ``ds`` of the constant-velocity
    variance ``tr(cv_cov_t) / 3``, ``s_eff = max(s, its std)``: a speed near zero is not known
    to be zero), carried into the chart's body translation ``R^T dt``. Rotation only: ``t =
    cv_t``, its covariance the constant-velocity one."""
    if r.method == "essential" and r.essential_cov is not None:
        C5, R, d = r.essential_cov, r.R, r.t
        s = float(np.linalg.norm(cv_t))
        var = float(np.trace(cv_cov[3:, 3:]) / 3.0)
        s_eff = max(s, float(np.sqrt(var)))
        B = np.asarray(gtsam.Unit3(d).basis())
        C_dt = var * np.outer(d, d) + s_eff ** 2 * B @ C5[3:, 3:] @ B.T
        C_rt = s_eff * C5[:3, 3:] @ B.T                    # cov(rotation, dt)
        cov = np.empty((6, 6))
        cov[:3, :3] = C5[:3, :3]
        cov[:3, 3:] = C_rt @ R
        cov[3:, :3] = cov[:3, 3:].T
        cov[3:, 3:] = R.T @ C_dt @ R
        return R, s * d, 0.5 * (cov + cov.T), (R, d, C5)
    cov = np.zeros((6, 6))
    cov[:3, :3] = r.cov[:3, :3]
    cov[3:, 3:] = cv_cov[3:, 3:]
    return r.R, np.asarray(cv_t, dtype=np.float64), cov, None
