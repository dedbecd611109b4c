"""One visual-odometry result (:class:`VOResult`), shared by the RGB-D and the monocular
odometry and read by the motion source; free of OpenCV, so that the filter and the smoothers
import without it (a core install)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Wide motion covariance (rad, m per frame) of a frame whose odometry failed: a motion input
#: that says how little is known, never a confident wrong one.
FAILED_SIGMAS = (0.5, 0.5)


@dataclass
class VOResult:
    """One relative motion ``(R, t)`` = ``x_{k-1}^-1 x_k`` with ``cov`` (gtsam chart), the
    estimator that gave it (``dense``, ``features`` or ``failed``; monocular: ``essential`` or
    ``rotation``), its inliers, why it failed, and the ms it took.

    Monocular results are scale-free: for ``essential``, ``t`` is the unit translation
    direction and ``essential_cov`` (5x5, gtsam's ``EssentialMatrix`` chart: rotation, then
    direction) its covariance; for ``rotation`` only ``R`` is observed (``t`` zero, the
    translation block of ``cov`` wide). See :mod:`hybridloc.frontends.vo.mono`.
    ``fit_cov``: the RGB-D feature fit's own covariance, before the calibration's scale and
    floor (what :func:`~hybridloc.frontends.vo.rgbd.calibrate_floor` learns from);
    ``tracker``: which points gave an RGB-D feature fit (``klt`` or ``sift``);
    ``dense_offset``: for a pose of the dense search, its difference ``Log(U_dense^-1 U_fit)``
    from the feature fit's pose (gtsam chart; part of its stated covariance)."""

    ok: bool
    R: np.ndarray
    t: np.ndarray
    cov: np.ndarray
    method: str
    inliers: int = 0
    reason: str = ""
    ms: float = 0.0
    essential_cov: np.ndarray | None = None
    fit_cov: np.ndarray | None = None
    tracker: str = ""
    dense_offset: np.ndarray | None = None

    @property
    def scale_free(self) -> bool:
        """Whether the translation's length is unobserved (monocular odometry)."""
        return self.ok and self.method in ("essential", "rotation")


def failed_result(reason: str, ms: float = 0.0) -> VOResult:
    """The identity motion with :data:`FAILED_SIGMAS` (a wide input), flagged as failed."""
    cov = np.diag([FAILED_SIGMAS[0] ** 2] * 3 + [FAILED_SIGMAS[1] ** 2] * 3)
    return VOResult(False, np.eye(3), np.zeros(3), cov, "failed", 0, reason, ms)
