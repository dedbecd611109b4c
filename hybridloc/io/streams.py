"""The two stream types every layer shares: what goes in (:class:`MeasurementStream`) and what
comes out (:class:`EstimateStream`).

Poses are camera-to-world; covariances are ``(N, 6, 6)`` in gtsam's ``[rotation, translation]``
body chart at each pose.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hybridloc.errors import InputError
from hybridloc.io.trajectory import Trajectory

log = logging.getLogger("hybridloc")


@dataclass
class EstimateStream:
    """One estimate stream: poses over the run's frames, their covariances (or None), and the
    frames it covers (``valid``; None: all of them)."""

    trajectory: Trajectory
    covs: np.ndarray | None = None
    valid: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.trajectory)

    def evaluated(self) -> Trajectory:
        """The poses that are evaluated: all, or those of the frames in ``valid``."""
        return self.trajectory if self.valid is None else self.trajectory.subset(self.valid)

    def reference(self, gt: Trajectory) -> Trajectory:
        """The ground truth of the frames :meth:`evaluated` returns."""
        return gt if self.valid is None else gt.subset(self.valid)

    def evaluated_covs(self) -> np.ndarray | None:
        """The covariances of the frames :meth:`evaluated` returns (None without any)."""
        if self.covs is None:
            return None
        return self.covs if self.valid is None else self.covs[np.asarray(self.valid)]


@dataclass
class MeasurementStream:
    """Absolute pose measurements over N frames.

    ``frames``: the measurement of each frame (camera-to-world; where ``valid[k]`` is False the
    frame has none and its pose is a placeholder); ``covs``: per-frame 6x6 gtsam-chart
    covariances or None (the filter then uses its configured measurement noise);
    ``groundtruth``: aligned to the frames, or None; ``extra``: further streams to evaluate,
    aligned to the frames (``unfused``/``fused`` or ``measurements``), each evaluated on the
    frames of ``extra_valid[name]`` (default: ``valid``); ``info``: what loading found (dropped
    frames and the like); ``odometry``: per frame the relative motion an image source measured
    (``VOResult`` of :mod:`hybridloc.frontends.vo.rgbd`), for ``--motion vo``; ``odometries``:
    the same by kind (``rgbd``, ``mono``) where a source ran more than one, for ``vo-rgbd`` and
    ``vo-mono``.
    """

    frames: Trajectory
    valid: np.ndarray
    covs: np.ndarray | None = None
    groundtruth: Trajectory | None = None
    extra: dict[str, Trajectory] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    extra_valid: dict[str, np.ndarray] = field(default_factory=dict)
    #: per frame the visual odometry from the previous frame (image sources with depth), or None
    odometry: list[Any] | None = None
    extra_covs: dict[str, np.ndarray] = field(default_factory=dict)
    #: image runs: per frame the query image's path and the retrieved keyframe's (or None)
    images: list[tuple[str, str | None]] | None = None
    #: the visual odometry by kind (``rgbd``, ``mono``); ``odometry`` is the first asked for
    odometries: dict[str, list[Any]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    def extra_streams(self) -> dict[str, EstimateStream]:
        """The ``extra`` streams as estimate streams over the frames they cover."""
        return {name: EstimateStream(tr, self.extra_covs.get(name),
                                     self.extra_valid.get(name, self.valid))
                for name, tr in self.extra.items()}


def check_unmatched(dropped: int, total: int, max_fraction: float, path: str | Path,
                    what: str, why: str) -> None:
    """Say on stderr how many of ``total`` ``what`` were dropped (``why``), and refuse the run
    when they are more than ``max_fraction`` of them (``--max-unmatched``)."""
    if dropped == 0:
        return
    frac = dropped / max(1, total)
    msg = f"{dropped} of {total} {what} ({100 * frac:.1f}%) dropped: {why}"
    if frac > max_fraction:
        raise InputError(f"{msg}; above --max-unmatched {max_fraction:g} (give a larger one to "
                         "go on)", path)
    log.warning("%s: %s", path, msg)
