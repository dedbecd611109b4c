"""Motion inputs, the two motion models that apply them to particles, and motion sources.

A :class:`MotionInput` is the motion from frame k-1 to frame k in two forms:

* body frame (gtsam): the relative pose ``U = x_{k-1}^-1 x_k`` and its 6x6 covariance in
  gtsam's ``[omega, v]`` chart (``x_k = x_{k-1} U Exp(xi)``, ``xi ~ N(0, cov)``): what a
  ``BetweenFactorPose3`` takes and what the body motion model applies;
* the paper's input ``C = [dx, dy, dz, droll, dpitch, dyaw]``: the world-frame translation
  difference and the eq. (2) angles of ``R_{k-1}^T R_k`` (eq. 3: ``R <- R Rin``, ``t <- t + tin``).

Motion sources (``oracle``, ``constant-velocity``, odometry from a file) make the inputs.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, Sequence

import numpy as np

from hybridloc.errors import InputError
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.arrays import like_of
from hybridloc.lie.geometry import (
    between,
    compose,
    euler_zyx_to_matrix,
    matrix_to_euler_zyx,
    se3_exp,
    se3_log,
)

NoiseReading = Literal["std", "variance"]
#: Positions beyond this many metres are refused as ground truth (no camera localizes there;
#: squared, they overflow the covariances of the motion noise).
MAX_COORDINATE = 1e9


@dataclass(frozen=True)
class MotionInput:
    """Motion from frame k-1 to k: body ``(R, t)`` = ``x_{k-1}^-1 x_k`` with ``cov`` (6x6, gtsam
    chart), and the paper's ``paper = [dx, dy, dz, droll, dpitch, dyaw]`` (world translation).

    ``cov`` is what the particle filter's motion model samples. ``factor_cov`` (gtsam chart), when
    given, is what a graph's between factor states instead: the input's own accuracy, where the
    filter's diffusion is a modelling choice (the oracle, see :class:`OracleMotion`).

    ``essential``: for a scale-free motion (monocular odometry) ``(R, d, cov5)``: the rotation,
    the unit translation direction (camera k-1's frame) and their 5x5 covariance in gtsam's
    ``EssentialMatrix`` chart; a graph then states a ``gtsam.EssentialMatrixConstraint``
    instead of a between factor, so that the absolute priors fix the scale."""

    R: np.ndarray
    t: np.ndarray
    paper: np.ndarray
    cov: np.ndarray
    factor_cov: np.ndarray | None = None
    essential: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def between_cov(self) -> np.ndarray:
        """The covariance of a ``BetweenFactorPose3`` made of this input."""
        return self.cov if self.factor_cov is None else self.factor_cov


def paper_noise_std(c: np.ndarray, fraction: float = 0.05, reading: NoiseReading = "std"
                    ) -> np.ndarray:
    """Per-component standard deviation of the paper's motion noise, "5% of the input value".

    ``reading="std"`` (the default, as the authors' code: ``normal(0, 0.05 |c|)``): the standard
    deviation is ``fraction * |c|``. ``reading="variance"``: the variance is ``fraction * |c|``.
    """
    a = np.abs(np.asarray(c, dtype=np.float64))
    return fraction * a if reading == "std" else np.sqrt(fraction * a)


def motion_from_poses(Ra: np.ndarray, ta: np.ndarray, Rb: np.ndarray, tb: np.ndarray,
                      cov: np.ndarray) -> MotionInput:
    """The input that takes pose a to pose b (both camera-to-world)."""
    R, t = between(Ra, ta, Rb, tb)
    paper = np.concatenate([tb - ta, matrix_to_euler_zyx(R)])
    return MotionInput(R, t, paper, np.asarray(cov, dtype=np.float64))


def paper_cov_in_chart(paper: np.ndarray, Rb: np.ndarray, fraction: float,
                       reading: NoiseReading, floor: tuple[float, float]) -> np.ndarray:
    """Approximate body-chart covariance of the paper's noisy input (for a between factor).

    Angle noise is taken as body rotation noise (small-angle), world translation noise is rotated
    into the frame of the pose reached, ``Rb^T diag(s^2) Rb``; ``floor = (rad, m)`` standard
    deviations are added so that a zero input still gives a positive-definite covariance.
    """
    s = paper_noise_std(paper, fraction, reading)
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.diag(s[3:] ** 2 + floor[0] ** 2)
    cov[3:, 3:] = Rb.T @ np.diag(s[:3] ** 2) @ Rb + floor[1] ** 2 * np.eye(3)
    return cov


# ------------------------------------------------------------------------ motion models

def apply_paper_motion(R: np.ndarray, t: np.ndarray, paper: np.ndarray, rng: np.random.Generator,
                       fraction: float = 0.05, reading: NoiseReading = "std"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The paper's eq. (3) on N particles ``R (N,3,3), t (N,3)``: each particle draws
    ``c = C + N(0, diag(s^2))`` (:func:`paper_noise_std`), then ``R <- R eq2(c[3:])``,
    ``t <- t + c[:3]``."""
    n = len(t)
    s = like_of(paper_noise_std(paper, fraction, reading), t)
    c = like_of(paper, t) + rng.normal(size=(n, 6)) * s
    return R @ euler_zyx_to_matrix(c[:, 3:]), t + c[:, :3]


def apply_body_motion(R: np.ndarray, t: np.ndarray, U_R: np.ndarray, U_t: np.ndarray,
                      cov: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame odometry on N particles: ``x <- x U Exp(xi)``, ``xi ~ N(0, cov)`` (gtsam
    chart)."""
    n = len(t)
    xi = rng.normal(size=(n, 6)) @ like_of(np.linalg.cholesky(cov).T, t)
    dR, dt = se3_exp(xi)
    R1, t1 = compose(R, t, U_R, U_t)
    return compose(R1, t1, dR, dt)


# ----------------------------------------------------------------------- motion sources

class MotionSource(Protocol):
    """Makes the motion input into frame k (k >= 1) of a stream, or None when it has none.

    ``history`` holds the filter's estimates ``(R, t)`` of the segment's frames before k, the
    last one frame k-1 (sources that read ground truth or a file ignore it). ``stamps``: the
    times (s) of those frames followed by frame k's, or empty where they are not known (the
    frames are then taken as evenly spaced). Both are the tracker's own lists, which grow with
    the segment: a source reads the tail it needs and keeps neither.
    """

    name: str

    def motion(self, k: int, history: Sequence[tuple[np.ndarray, np.ndarray]],
               stamps: Sequence[float] = ()) -> MotionInput | None: ...


@dataclass
class OracleMotion:
    """Differences of consecutive ground-truth poses (the paper's experiment). It reads ground
    truth: results with it are not a deployable localizer's. No input across a segment start.

    The input is exact. ``cov`` is the paper's motion noise (``fraction`` of the input, at least
    ``floor = (rad, m)``): the particles' diffusion. ``factor_std`` (rad and m per frame, > 0)
    is what the between factors state: the input's accuracy, so that a graph holds each chain
    of frames (nearly) rigid and averages the measurements along all of it; 0 or None: the
    between factors take ``cov``. gtsam's elimination reports an indeterminate system once the
    between factors are about 1000 times tighter (in standard deviation) than the priors."""

    groundtruth: Trajectory
    fraction: float = 0.05
    reading: NoiseReading = "std"
    floor: tuple[float, float] = (1e-3, 1e-3)
    factor_std: float | None = None
    name: str = "oracle"

    def __post_init__(self) -> None:
        g = self.groundtruth
        bad = np.flatnonzero(~(np.isfinite(g.R).all(axis=(1, 2)) & np.isfinite(g.t).all(axis=1)))
        if len(bad):
            raise InputError("ground truth has NaN or inf: oracle motion needs a finite pose "
                             "for every frame", frame=int(bad[0]))
        far = np.flatnonzero(np.abs(g.t).max(axis=1) > MAX_COORDINATE)
        if len(far):
            raise InputError(f"ground truth position {g.t[far[0]].tolist()} is beyond "
                             f"{MAX_COORDINATE:g} m (wrong units or a corrupt file?)",
                             frame=int(far[0]))

    def motion(self, k, history=(), stamps=()):
        g = self.groundtruth
        if k < 1 or k >= len(g) or g.segments[k] != g.segments[k - 1]:
            return None
        m = motion_from_poses(g.R[k - 1], g.t[k - 1], g.R[k], g.t[k], np.eye(6))
        cov = paper_cov_in_chart(m.paper, g.R[k], self.fraction, self.reading, self.floor)
        factor = np.eye(6) * self.factor_std ** 2 if self.factor_std else None
        return MotionInput(m.R, m.t, m.paper, cov, factor)


@dataclass
class ConstantVelocityMotion:
    """The motion of the filter's own estimates carried on (no ground truth): the mean body
    velocity ``v = mean_j Log(x_{j-1}^-1 x_j) / dt_j`` over the last ``window`` steps
    (``window=1``: the last step alone), applied over frame k's own interval: ``U_k = Exp(v
    dt_k)``; identity before two estimates exist. Without ``stamps`` every step counts as one
    interval (the mean relative motion applied again).

    ``cov`` (gtsam chart) is the input's covariance over ``interval`` seconds, scaled to a step
    of ``dt_k`` by ``dt_k / interval`` (the random walk of :func:`~hybridloc.app.sources.
    motion_cov`); ``interval`` None: ``cov`` whatever the step.

    ``adaptive``: the input's covariance is ``cov`` plus the covariance that the window's own
    velocities show about their mean, times ``(1 + 1/n) dt_k^2`` for n steps (covariance
    matching: the error of predicting the next motion by the mean of n), so that the input
    says when the camera's motion is erratic; needs at least 3 steps."""

    cov: np.ndarray
    window: int = 1
    name: str = "constant-velocity"
    adaptive: bool = False
    interval: float | None = None

    def motion(self, k, history=(), stamps=()):
        if k < 1:
            return None
        n = len(history)
        m = min(n, self.window + 1)            # the history poses the window uses
        dt = np.ones(m)                        # steps into its last m-1 poses and frame k
        if len(stamps):
            if len(stamps) != n + 1:
                raise ValueError(f"{len(stamps)} stamps for {n} history poses and frame {k}")
            # the window's times alone: earlier ones were checked when their frames came
            dt = np.diff(np.asarray(stamps[len(stamps) - m - 1:], dtype=np.float64))
            bad = np.flatnonzero(~(dt > 0))
            if len(bad):
                raise InputError(f"timestamps must increase within a segment for "
                                 f"constant-velocity motion (step {dt[bad[-1]]:g} s)",
                                 frame=k - (len(dt) - 1 - int(bad[-1])))
        dt_k = float(dt[-1]) if n else 1.0
        cov = self.cov
        if len(stamps) and self.interval is not None:
            cov = cov * (dt_k / self.interval)
        if n < 2:
            return MotionInput(np.eye(3), np.zeros(3), np.zeros(6), cov)
        h = history[n - m:]
        R = np.array([p[0] for p in h])
        t = np.array([p[1] for p in h])
        vel = se3_log(*between(R[:-1], t[:-1], R[1:], t[1:])) / dt[:-1, None]
        v = vel.mean(0)
        if self.adaptive and len(vel) >= 3:
            d = vel - v
            cov = cov + (1 + 1 / len(vel)) * dt_k ** 2 * (d.T @ d) / (len(vel) - 1)
        U_R, U_t = se3_exp(v * dt_k)
        R_next, t_next = compose(R[-1], t[-1], U_R, U_t)
        return motion_from_poses(R[-1], t[-1], R_next, t_next, cov)


@dataclass
class OdometryMotion:
    """Relative motion between consecutive poses of an odometry trajectory (same frame count as
    the stream), with covariance ``cov`` in gtsam chart. No input across a segment start, nor
    into or out of a frame where ``has`` is False (no odometry there); ``scale`` (per frame,
    default 1) multiplies ``cov`` for the motions into and out of that frame (interpolated
    odometry poses carry less information)."""

    odometry: Trajectory
    cov: np.ndarray
    name: str = "odometry"
    has: np.ndarray | None = None
    scale: np.ndarray | None = None

    def motion(self, k, history=(), stamps=()):
        o = self.odometry
        if k < 1 or k >= len(o) or o.segments[k] != o.segments[k - 1]:
            return None
        if self.has is not None and not (self.has[k] and self.has[k - 1]):
            return None
        cov = self.cov if self.scale is None else \
            self.cov * max(float(self.scale[k - 1]), float(self.scale[k]))
        return motion_from_poses(o.R[k - 1], o.t[k - 1], o.R[k], o.t[k], cov)
