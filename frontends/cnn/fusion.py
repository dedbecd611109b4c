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
    to_pose3,
)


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
    noise per frame (6x6, gtsam chart); ``gate``: Mahalanobis^2 threshold (chi^2, 6 dof)."""

    def __init__(self, Q: np.ndarray, gate: float = CHI2_6DOF_999, max_misses: int = 3) -> None:
        self.Q, self.gate = np.asarray(Q, dtype=np.float64), gate
        self.max_misses = max_misses
        self.history: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.misses = 0

    def predict(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(R, t, P)`` of the prediction, or None before one pose exists."""
        if not self.history:
            return None
        Rb, tb, Pb = self.history[-1]
        if len(self.history) < 2:
            return Rb, tb, Pb + self.Q
        Ra, ta, _ = self.history[-2]
        return compose_with_covariance(Rb, tb, Pb, *between(Ra, ta, Rb, tb), self.Q)

    def step(self, z: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> FusedPose:
        """Fuse the locator's ``(R, t, cov)`` (None when it failed) with the prediction."""
        restart = self.misses >= self.max_misses
        if restart:
            self.history, self.misses = [], 0
        pred = self.predict()
        if pred is None:
            if z is None:
                return FusedPose(None, None, None, "none")
            self.history.append(z)
            return FusedPose(*z, "restart" if restart else "unfused-only")
        flag = "failed"
        if z is not None:
            e = local_coordinates(pred[0], pred[1], z[0], z[1])
            d2 = float(e @ np.linalg.solve(pred[2] + z[2], e))
            if d2 <= self.gate:
                out = fuse_information(*pred, *z)
                self.history.append(out)
                self.misses = 0
                return FusedPose(*out, "fused")
            flag = "outlier"
        self.misses += 1
        self.history.append(pred)
        return FusedPose(*pred, flag)
