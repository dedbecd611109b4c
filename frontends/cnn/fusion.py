"""Motion fusion of the CNN frontend: the "fused" pose.

A constant-velocity prediction on SE(3), ``x_pred = x_{k-1} U`` with ``U = x_{k-2}^-1 x_{k-1}``
and the covariance carried along, ``P_pred = Ad(U^-1) P_{k-1} Ad(U^-1)^T + Q`` (gtsam chart),
fused with the locator's pose in information form on SE(3): the minimizer of
``|Log(x_pred^-1 x)|^2_{P_pred} + |Log(z^-1 x)|^2_{P_z}`` (two ``PriorFactorPose3`` on one
variable, solved by gtsam), with its marginal covariance. When the locator fails, or its pose is
a Mahalanobis outlier against the prediction (``d^2 > gate``), the prediction is used and the
frame flagged. After ``max_misses`` such frames in a row the prediction is no longer trusted:
the history restarts from the next locator pose (flag ``restart``), so a wrong pose early on
(or a long failure) cannot carry the prediction away.

With the frames' timestamps the prediction keeps a constant velocity in time, not per frame:
the last motion is scaled to the new interval, ``U^r = Exp(r Log(U))`` with ``r = dt_k /
dt_{k-1}`` (a skipped frame is predicted over its two intervals), and ``Q``, stated for a
frame interval of :data:`DT_REF`, is ``Q max(1, (dt_k / DT_REF)^3)``. Beyond ``DT_REF`` the
variance grows as the cube, what a white-noise acceleration adds to a constant-velocity
prediction over ``dt_k``; below it ``Q`` stays as it is, because the velocity read from the
last two poses brings their noise into every prediction whatever the interval (the prediction
carries ``P_{k-1}`` only). Measured (docs/RESULTS.md section 4): the cube below ``DT_REF`` as
well made a rendered 30 Hz loop's graph streams 6-8% worse (its tighter noise flagged 15
good poses as outliers); the floor is what the frame-counting fusion did there. A stream at 10
Hz or faster (the rendered rooms, TUM's 10 Hz subsequence) predicts as before; on TUM
fr1/rpy at 5 Hz the fused stream's median rotation error went from 18.1 to 2.35 degrees (the
locator's 2.36). Without timestamps every interval counts as one frame. A new segment
(another sequence) starts the history afresh, as a restart does.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from hybridloc.defaults import CHI2_6DOF_999
from hybridloc.lie.geometry import (
    between,
    compose_with_covariance,
    from_pose3,
    local_coordinates,
    se3_exp,
    se3_log,
    to_pose3,
)

#: The frame interval (s) the fusion's process noise ``Q`` is stated for: the defaults were
#: set on 10 Hz streams.
DT_REF = 0.1


@dataclass
class FusedPose:
    """``R, t, cov`` (gtsam chart) and ``flag``: ``fused``, ``unfused-only`` (no prediction yet),
    ``restart`` (the prediction was dropped), ``outlier`` or ``failed`` (prediction used),
    ``none`` (no pose at all)."""

    R: np.ndarray | None
    t: np.ndarray | None
    cov: np.ndarray | None
    flag: str


def fuse_information(R_a, t_a, P_a, R_b, t_b, P_b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The information-form fusion of two pose estimates on SE(3) (gtsam chart covariances)."""
    k = gtsam.symbol("x", 0)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPose3(k, to_pose3(R_a, t_a), gtsam.noiseModel.Gaussian.Covariance(P_a)))
    g.add(gtsam.PriorFactorPose3(k, to_pose3(R_b, t_b), gtsam.noiseModel.Gaussian.Covariance(P_b)))
    v = gtsam.Values()
    v.insert(k, to_pose3(R_b, t_b))
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(1e-14)
    est = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    cov = gtsam.Marginals(g, est).marginalCovariance(k)
    R, t = from_pose3(est.atPose3(k))
    return R, t, 0.5 * (cov + cov.T)


class MotionFusion:
    """Constant-velocity prediction fused with locator poses, frame by frame. ``Q``: process
    noise per frame of :data:`DT_REF` s (6x6, gtsam chart); ``gate``: Mahalanobis^2 threshold
    (chi^2, 6 dof)."""

    def __init__(self, Q: np.ndarray, gate: float = CHI2_6DOF_999, max_misses: int = 3) -> None:
        self.Q, self.gate = np.asarray(Q, dtype=np.float64), gate
        self.max_misses = max_misses
        self.history: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.stamps: list[float | None] = []
        self.misses = 0
        self.segment = 0

    def _interval(self, stamp: float | None, i: int) -> float | None:
        """``stamp`` less the stamp of history entry ``i`` (s), or None where either is
        unknown or the time does not move forward."""
        if stamp is None or len(self.stamps) < -i or self.stamps[i] is None:
            return None
        dt = stamp - self.stamps[i]  # type: ignore[operator]
        return dt if dt > 0 else None

    def predict(self, stamp: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(R, t, P)`` of the prediction at ``stamp`` (s; None: one frame on), or None before
        one pose exists."""
        if not self.history:
            return None
        dt = self._interval(stamp, -1)
        Q = self.Q if dt is None else self.Q * max(1.0, (dt / DT_REF) ** 3)
        Rb, tb, Pb = self.history[-1]
        if len(self.history) < 2:
            return Rb, tb, Pb + Q
        Ra, ta, _ = self.history[-2]
        UR, Ut = between(Ra, ta, Rb, tb)
        last = self._interval(self.stamps[-1], -2)
        if dt is not None and last is not None and abs(dt / last - 1.0) > 1e-9:
            UR, Ut = se3_exp(dt / last * se3_log(UR, Ut))
        return compose_with_covariance(Rb, tb, Pb, UR, Ut, Q)

    def _keep(self, pose: tuple[np.ndarray, np.ndarray, np.ndarray], stamp: float | None
              ) -> None:
        self.history.append(pose)
        self.stamps.append(stamp)
        del self.history[:-2], self.stamps[:-2]       # the prediction reads the last two

    def step(self, z: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
             stamp: float | None = None, segment: int = 0) -> FusedPose:
        """Fuse the locator's ``(R, t, cov)`` (None when it failed) with the prediction;
        ``stamp``: the frame's time (s), for the prediction over its own interval; a change of
        ``segment`` starts the history afresh (no motion links two sequences)."""
        if segment != self.segment:
            self.history, self.stamps, self.misses, self.segment = [], [], 0, segment
        restart = self.misses >= self.max_misses
        if restart:
            self.history, self.stamps, self.misses = [], [], 0
        pred = self.predict(stamp)
        if pred is None:
            if z is None:
                return FusedPose(None, None, None, "none")
            self._keep(z, stamp)
            return FusedPose(*z, "restart" if restart else "unfused-only")
        flag = "failed"
        if z is not None:
            e = local_coordinates(pred[0], pred[1], z[0], z[1])
            d2 = float(e @ np.linalg.solve(pred[2] + z[2], e))
            if d2 <= self.gate:
                out = fuse_information(*pred, *z)
                self._keep(out, stamp)
                self.misses = 0
                return FusedPose(*out, "fused")
            flag = "outlier"
        self.misses += 1
        self._keep(pred, stamp)
        return FusedPose(*pred, flag)
