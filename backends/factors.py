"""Factors shared by the backends: a ``PriorFactorPose3`` per frame from the frontend's mean and
covariance, a ``BetweenFactorPose3`` per motion input, or the constant-velocity model in the
graph (a zero-acceleration factor over three consecutive frames, or gtsam's white-noise-on-
acceleration prior over a velocity variable per frame), optional robust kernels on the priors.

Covariances are 6x6 in gtsam's ``[rotation, translation]`` body-frame chart, which is what
``gtsam.noiseModel.Gaussian.Covariance`` means for a ``Pose3`` factor (tested by sampling).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Sequence

import gtsam
import numpy as np

from hybridloc.defaults import CV_ACC_ROT, CV_ACC_TRANS, HUBER_THRESHOLD
from hybridloc.errors import BackendError, ConfigError, InputError
from hybridloc.events import Event, EventKind
from hybridloc.io.streams import EstimateStream
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import between, se3_log, to_essential, to_pose3
from hybridloc.lie.means import check_covariance
from hybridloc.numerics import robust_std

ROBUST_KERNELS = ("none", "huber", "cauchy", "tukey", "geman-mcclure", "dcs", "welsch")


def X(k: int) -> int:
    """The key of frame k's pose variable."""
    return gtsam.symbol("x", k)


def V(k: int) -> int:
    """The key of frame k's body velocity variable (``wnoa`` motion factors): a 6-vector
    ``[omega, v]`` in rad/s and m/s, gtsam's chart of ``Pose3``."""
    return gtsam.symbol("v", k)


def robust_kernel(name: str, threshold: float):
    """A gtsam m-estimator by name, ``threshold`` in whitened units (standard deviations)."""
    m = gtsam.noiseModel.mEstimator
    table = {"huber": m.Huber, "cauchy": m.Cauchy, "tukey": m.Tukey,
             "geman-mcclure": m.GemanMcClure, "dcs": m.DCS, "welsch": m.Welsch}
    if name not in table:
        raise ConfigError(f"unknown robust kernel {name!r}; one of {', '.join(ROBUST_KERNELS)}")
    kernel: Any = table[name]
    return kernel.Create(float(threshold))


@dataclass
class GraphInput:
    """What a backend smooths: per frame k a prior ``(priors.R[k], priors.t[k])`` with
    ``prior_covs[k]`` (gtsam chart) when ``valid[k]``, and ``motions[k]`` (the relative pose
    ``x_{k-1}^-1 x_k`` with its covariance, or None). Segments of ``priors`` are separate chains:
    no between factor crosses a segment start."""

    priors: Trajectory
    prior_covs: np.ndarray
    motions: Sequence[Any]
    valid: np.ndarray = field(default=None)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        n = len(self.priors)
        if self.valid is None:
            self.valid = np.ones(n, dtype=bool)
        self.prior_covs = np.asarray(self.prior_covs, dtype=np.float64)
        if self.prior_covs.shape != (n, 6, 6):
            raise InputError(f"prior covariances of shape {self.prior_covs.shape}, expected "
                             f"({n}, 6, 6)")
        if len(self.motions) != n:
            raise InputError(f"{len(self.motions)} motion inputs for {n} frames")

    def __len__(self) -> int:
        return len(self.priors)


class _GrowingTrajectory:
    """The parts of a :class:`Trajectory` that the factor builders read, as growing lists."""

    def __init__(self) -> None:
        self.R: list[np.ndarray] = []
        self.t: list[np.ndarray] = []
        self.timestamps: list[float] = []
        self.segments: list[int] = []


class GraphBuffer:
    """A :class:`GraphInput` that grows one frame at a time (the streaming smoothers' input):
    :meth:`append` adds frame k's prior (or none), its covariance, its motion input, its
    timestamp and segment; the factor builders read it exactly as they read a
    :class:`GraphInput`. Conventions as :class:`GraphInput`."""

    def __init__(self) -> None:
        self.priors = _GrowingTrajectory()
        self.prior_covs: list[np.ndarray] = []
        self.motions: list[Any] = []
        self.valid: list[bool] = []

    def __len__(self) -> int:
        return len(self.valid)

    def set_prior(self, k: int, R: np.ndarray, t: np.ndarray, cov: np.ndarray) -> None:
        """Give frame k, already appended, the prior ``(R, t)`` with ``cov`` (a measurement
        let in after its frame)."""
        self.priors.R[k] = np.asarray(R, dtype=np.float64)
        self.priors.t[k] = np.asarray(t, dtype=np.float64)
        self.prior_covs[k] = np.asarray(cov, dtype=np.float64)
        self.valid[k] = True

    def append(self, R: np.ndarray, t: np.ndarray, cov: np.ndarray, valid: bool, motion,
               timestamp: float, segment: int) -> int:
        """Add the next frame; returns its index."""
        p = self.priors
        p.R.append(np.asarray(R, dtype=np.float64))
        p.t.append(np.asarray(t, dtype=np.float64))
        p.timestamps.append(float(timestamp))
        p.segments.append(int(segment))
        self.prior_covs.append(np.asarray(cov, dtype=np.float64))
        self.motions.append(motion)
        self.valid.append(bool(valid))
        return len(self.valid) - 1

    @staticmethod
    def frame_of(g: "GraphInput", k: int) -> tuple:
        """Frame k of a whole :class:`GraphInput` as :meth:`append`'s arguments."""
        return (g.priors.R[k], g.priors.t[k], g.prior_covs[k], bool(g.valid[k]), g.motions[k],
                float(g.priors.timestamps[k]), int(g.priors.segments[k]))


def check_motion_factors(name: str, acc: tuple[float, float]) -> None:
    if name not in MOTION_FACTORS:
        raise ConfigError(f"motion_factors must be one of {MOTION_FACTORS}, got {name!r}")
    if not (acc[0] > 0 and acc[1] > 0):
        raise ConfigError(f"cv_acc_rot and cv_acc_trans must be > 0, got {acc}")


def frame_factors(g: GraphInput, k: int, robust: str = "none",
                  threshold: float = HUBER_THRESHOLD, motion_factors: str = "between",
                  cv_acc: tuple[float, float] = (CV_ACC_ROT, CV_ACC_TRANS)
                  ) -> tuple[list, bool]:
    """The factors that frame k adds, and whether a motion factor links it to frame k-1.

    ``motion_factors``: ``between`` (a ``BetweenFactorPose3`` from the motion input and its
    ``between_cov``; for a scale-free input, its ``essential`` as an
    :func:`essential_constraint`: rotation and translation direction),
    ``constant-velocity`` (a :func:`constant_velocity_factor` on frames k-2, k-1, k instead, with
    ``cv_acc = (rad, m)`` per s^1.5: the standard deviation of the velocity change is
    ``cv_acc * sqrt(dt)``; a segment's second frame, which has no such factor, takes the
    between factor of its motion input), ``both``, or ``wnoa`` (the constant-velocity model as
    gtsam's ``WnoaMotionFactorPose3``: a body velocity ``V(k)`` per frame, white noise on
    acceleration of power spectral density ``cv_acc**2`` between consecutive frames, the same
    ``cv_acc * sqrt(dt)`` velocity change; a segment's first velocity takes a weak prior,
    :data:`VELOCITY_PRIOR_SIGMAS`; no motion input is used)."""
    if motion_factors == "wnoa":
        return _wnoa_frame_factors(g, k, robust, threshold, cv_acc)
    factors: list[Any] = prior_factor(g, k, robust, threshold)
    m = g.motions[k]
    seg = g.priors.segments
    new_segment = k == 0 or seg[k] != seg[k - 1]
    linked = False
    essential = getattr(m, "essential", None)
    if motion_factors != "constant-velocity" and essential is not None and not new_segment:
        # scale-free (monocular) motion: rotation and translation direction only
        Re, d, C5 = essential
        noise: Any = gtsam.noiseModel.Gaussian.Covariance(
            stiffness_limited(check_covariance(C5, "motion covariance", k, dim=5), g, k))
        factors.append(essential_constraint(X(k - 1), X(k), to_essential(Re, d), noise))
        linked = True
    elif m is not None and not new_segment and (motion_factors != "constant-velocity"
                                                 or k == 1 or seg[k - 1] != seg[k - 2]):
        # constant velocity: no velocity exists before two frames, so the segment's second
        # frame is linked to its first by the motion input itself (the filter's prediction
        # there, which an update prior leaves out); the chain is connected from its start
        cov = check_covariance(m.between_cov, "motion covariance", k)
        noise = gtsam.noiseModel.Gaussian.Covariance(stiffness_limited(cov, g, k))
        factors.append(gtsam.BetweenFactorPose3(X(k - 1), X(k), to_pose3(m.R, m.t), noise))
        linked = True
    if motion_factors != "between" and k >= 2 and seg[k] == seg[k - 1] == seg[k - 2]:
        ts = g.priors.timestamps
        dt01, dt12 = float(ts[k - 1] - ts[k - 2]), float(ts[k] - ts[k - 1])
        if not (dt01 > 0 and dt12 > 0):
            raise InputError(f"timestamps must increase for constant-velocity factors "
                             f"(steps {dt01:g}, {dt12:g} s)", frame=k)
        sd = np.sqrt(0.5 * (dt01 + dt12))
        sig = np.r_[[cv_acc[0] * sd] * 3, [cv_acc[1] * sd] * 3]
        # the stiffness limit of the between factors (MAX_STIFFNESS): a velocity change of
        # sig moves frame k by about sig * dt12 from the constant-velocity prediction
        var = tightest_prior_variance(g, (k - 2, k - 1, k))
        if var is not None:
            sig = np.maximum(sig, np.sqrt(var) / MAX_STIFFNESS / dt12)
        factors.append(constant_velocity_factor(k, dt01, dt12, sig))
        linked = True
    return factors, linked


def prior_factor(g, k: int, robust: str, threshold: float) -> list:
    """Frame k's ``PriorFactorPose3`` (none when it has no prior)."""
    if not g.valid[k]:
        return []
    R, t = g.priors.R[k], g.priors.t[k]
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise InputError("prior pose has NaN or inf", frame=k)
    cov = check_covariance(g.prior_covs[k], "prior covariance", k)
    noise: Any = gtsam.noiseModel.Gaussian.Covariance(cov)
    if robust != "none":
        noise = gtsam.noiseModel.Robust.Create(robust_kernel(robust, threshold), noise)
    return [gtsam.PriorFactorPose3(X(k), to_pose3(R, t), noise)]


#: Standard deviations (rad/s, m/s) of the zero-mean prior on a segment's first velocity
#: (``wnoa``): a hand-held or robot camera's speed, so weak against any run of priors, and
#: within the stiffness that gtsam's elimination takes (``MAX_STIFFNESS``).
VELOCITY_PRIOR_SIGMAS = (1.0, 1.0)


def _wnoa_frame_factors(g, k: int, robust: str, threshold: float,
                        cv_acc: tuple[float, float]) -> tuple[list, bool]:
    """``frame_factors`` for ``wnoa``: the prior, and the white-noise-on-acceleration factor
    from ``(X(k-1), V(k-1))`` to ``(X(k), V(k))``, or a segment's first velocity prior."""
    factors = prior_factor(g, k, robust, threshold)
    seg, ts = g.priors.segments, g.priors.timestamps
    if k == 0 or seg[k] != seg[k - 1]:
        sig = np.r_[[VELOCITY_PRIOR_SIGMAS[0]] * 3, [VELOCITY_PRIOR_SIGMAS[1]] * 3]
        factors.append(gtsam.PriorFactorVector(V(k), np.zeros(6),
                                               gtsam.noiseModel.Diagonal.Sigmas(sig)))
        return factors, False
    dt = float(ts[k] - ts[k - 1])
    if not dt > 0:
        raise InputError(f"timestamps must increase for wnoa factors (step {dt:g} s)", frame=k)
    qc = np.r_[[cv_acc[0] ** 2] * 3, [cv_acc[1] ** 2] * 3]
    # the stiffness limit of the between factors: the displacement a velocity change makes
    # over the step, sqrt(qc dt^3), at least the priors' std over MAX_STIFFNESS
    var = tightest_prior_variance(g, (k - 1, k))
    if var is not None:
        qc = np.maximum(qc, var / MAX_STIFFNESS ** 2 / dt ** 3)
    factors.append(gtsam.WnoaMotionFactorPose3(
        gtsam.StateData(X(k - 1), V(k - 1), float(ts[k - 1])),
        gtsam.StateData(X(k), V(k), float(ts[k])), qc))
    return factors, True


def wnoa_velocity_guess(g, k: int, previous, guess: "gtsam.Pose3") -> np.ndarray:
    """Frame k's initial body velocity (``wnoa``): ``Log(previous^-1 guess) / dt`` from the
    estimate of frame k-1, zero at a segment's start."""
    seg, ts = g.priors.segments, g.priors.timestamps
    if previous is None or k == 0 or seg[k] != seg[k - 1]:
        return np.zeros(6)
    return np.asarray(gtsam.Pose3.Logmap(previous.between(guess))) / float(ts[k] - ts[k - 1])


#: A motion factor's standard deviation is kept at least 1/MAX_STIFFNESS of the tightest
#: standard deviation of the priors it links (a constant-velocity factor's: of the frame
#: displacement its velocity change makes): gtsam's elimination reports an indeterminate
#: system from a ratio of about 1000 (measured on the 7-Scenes and floor streams).
MAX_STIFFNESS = 300.0


def tightest_prior_variance(g: GraphInput, frames: Sequence[int]) -> float | None:
    """The smallest eigenvalue of the prior covariances of ``frames`` (those with a prior),
    or None when none has one: what a motion factor's stiffness is limited against."""
    var = [np.linalg.eigvalsh(g.prior_covs[j])[0] for j in frames if g.valid[j]]
    return min(var) if var else None


def stiffness_limited(cov: np.ndarray, g: GraphInput, k: int) -> np.ndarray:
    """``cov`` of the between factor into frame k, its eigenvalues raised to at least the
    smallest prior variance of frames k-1 and k over ``MAX_STIFFNESS**2`` (unchanged when
    neither has a prior or none is that much looser)."""
    var = tightest_prior_variance(g, (k - 1, k))
    if var is None:
        return cov
    floor = var / MAX_STIFFNESS ** 2
    w, V = np.linalg.eigh(cov)
    if w[0] >= floor:
        return cov
    return (V * np.maximum(w, floor)) @ V.T


def indeterminate_hint(e: Exception) -> str:
    """gtsam's reason in one line, and what to try when it calls the system indeterminate."""
    text = " ".join(str(e).split())
    m = re.search(r"Indeterminate linear system detected while working near variable \d+ "
                  r"\(Symbol: (\w+)\)", text)
    if not m:
        return text.split(". ")[0]
    return (f"indeterminate linear system near {m.group(1)} (besides an unconstrained "
            "variable, gtsam reports this when factors differ by about 1e6 in information; the "
            f"motion factors are kept at most {MAX_STIFFNESS:g} times tighter in standard "
            "deviation than the priors they link; for oracle motion a larger "
            "--oracle-factor-std helps, for velocity factors a larger --cv-acc)")


MOTION_FACTORS = ("between", "constant-velocity", "both", "wnoa")


def essential_constraint(key1: int, key2: int, measured: "gtsam.EssentialMatrix", noise
                         ) -> "gtsam.CustomFactor":
    """A scale-free relative-motion factor between two ``Pose3`` s: the error
    ``measured.localCoordinates(E(x1^-1 x2))`` (5-D, gtsam's ``EssentialMatrix`` chart:
    rotation, then translation direction), what ``gtsam.EssentialMatrixConstraint`` states.

    Written as a custom factor because gtsam 4.3's ``EssentialMatrixConstraint`` leaves the
    Jacobian of ``localCoordinates`` out (takes it as the identity): where the two directions'
    ``Unit3`` bases differ its direction rows are rotated (measured against central
    differences; its optimizer then cannot decrease the error). Here it is the product of
    that Jacobian (central differences in the 5-D chart), ``FromPose3``'s and ``between``'s."""
    keys = [key1, key2]

    def error(this, values, H):
        x1, x2 = values.atPose3(keys[0]), values.atPose3(keys[1])
        P = x1.between(x2)
        Hf = np.zeros((5, 6), order="F")
        hE = gtsam.EssentialMatrix.FromPose3(P, Hf)
        e = np.asarray(measured.localCoordinates(hE))
        if H is not None:
            D = np.empty((5, 5))
            h = 1e-7
            for i in range(5):
                step = np.zeros(5)
                step[i] = h
                D[:, i] = (measured.localCoordinates(hE.retract(step))
                           - measured.localCoordinates(hE.retract(-step))) / (2 * h)
            J = D @ Hf
            H[0] = -J @ P.inverse().AdjointMap()        # right perturbations of x1, x2
            H[1] = J
        return e
    return gtsam.CustomFactor(noise, keys, error)


def _velocity_terms(xa: "gtsam.Pose3", xb: "gtsam.Pose3", dt: float):
    """``Log(xa^-1 xb) / dt`` and its Jacobians with respect to right perturbations of xa, xb."""
    D = xa.between(xb)
    xi = gtsam.Pose3.Logmap(D)
    Jinv = gtsam.Pose3.LogmapDerivative(D)
    return xi / dt, -Jinv @ D.inverse().AdjointMap() / dt, Jinv / dt


def constant_velocity_factor(k: int, dt01: float, dt12: float, sigmas: np.ndarray):
    """A zero-acceleration factor on ``X(k-2), X(k-1), X(k)``: the body velocities of the two
    steps, ``Log(x_{k-2}^-1 x_{k-1}) / dt01`` and ``Log(x_{k-1}^-1 x_k) / dt12`` (gtsam chart,
    rad/s and m/s), differ by ``N(0, diag(sigmas^2))``. This is the constant-velocity model in
    the graph itself, with no input taken from the filter's own estimates."""
    keys = [X(k - 2), X(k - 1), X(k)]

    def error(this, values, H):
        x0, x1, x2 = (values.atPose3(key) for key in keys)
        va, Ja0, Ja1 = _velocity_terms(x0, x1, dt01)
        vb, Jb1, Jb2 = _velocity_terms(x1, x2, dt12)
        if H is not None:
            H[0] = -Ja0
            H[1] = Jb1 - Ja1
            H[2] = Jb2
        return vb - va

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, float)),
                              gtsam.KeyVector(keys), error)


def _velocity_changes(traj: Trajectory, valid: np.ndarray, lag: int) -> np.ndarray:
    """Over valid frames a, b, c of one segment ``lag`` frames apart, the body velocity change
    ``Log(x_b^-1 x_c)/dt_bc - Log(x_a^-1 x_b)/dt_ab`` (gtsam's ``[omega, v]``) divided by
    ``sqrt((dt_ab + dt_bc)/2)``, one row per triple (frame times must increase)."""
    n = len(traj)
    seg, ts = traj.segments, traj.timestamps
    k = np.arange(lag, n - lag)
    a, c = k - lag, k + lag
    ok = (valid[a] & valid[k] & valid[c] & (seg[a] == seg[k]) & (seg[k] == seg[c])
          & (ts[k] > ts[a]) & (ts[c] > ts[k]))
    k, a, c = k[ok], a[ok], c[ok]
    dt0, dt1 = ts[k] - ts[a], ts[c] - ts[k]
    v0 = se3_log(*between(traj.R[a], traj.t[a], traj.R[k], traj.t[k])) / dt0[:, None]
    v1 = se3_log(*between(traj.R[k], traj.t[k], traj.R[c], traj.t[c])) / dt1[:, None]
    return (v1 - v0) / np.sqrt(0.5 * (dt0 + dt1))[:, None]


def _valid_mask(traj: Trajectory, valid: np.ndarray | None) -> np.ndarray:
    return np.ones(len(traj), bool) if valid is None else np.asarray(valid, bool)


def measured_cv_acc(traj: Trajectory, valid: np.ndarray | None = None, min_triples: int = 10
                    ) -> tuple[float, float]:
    """The accelerations ``(rad, m)`` per s^1.5 that make the zero-acceleration factor's noise
    match a pose stream's own velocity changes: over consecutive valid frames a, b, c of one
    segment, ``Log(x_b^-1 x_c)/dt_bc - Log(x_a^-1 x_b)/dt_ab`` (body velocities, gtsam's
    ``[omega, v]``) divided by ``sqrt((dt_ab + dt_bc)/2)``; per component a robust standard
    deviation (1.4826 MAD), then the root mean square of the three rotation and of the three
    translation components. Measurement noise counts as motion here (a stream's correlated
    errors cannot be told from motion), so on a noisy stream this is an upper estimate: the
    graph follows the measurements rather than lagging behind the camera
    (:func:`motion_cv_acc` separates the two)."""
    a = _velocity_changes(traj, _valid_mask(traj, valid), 1)
    if len(a) < min_triples:
        raise InputError(f"{len(a)} runs of three consecutive valid frames; the measured "
                         f"accelerations need at least {min_triples}")
    sd = robust_std(a)
    return float(np.sqrt(np.mean(sd[:3] ** 2))), float(np.sqrt(np.mean(sd[3:] ** 2)))


#: Lags (frames) at which :func:`motion_cv_acc` measures the velocity changes.
MOTION_LAGS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)
#: The longest lag (s) it uses: the motion of a hand-held camera stops being a random walk in
#: velocity beyond about a second (it turns back).
MOTION_MAX_SECONDS = 1.0


def motion_cv_acc(traj: Trajectory, valid: np.ndarray | None = None, min_triples: int = 10,
                  max_seconds: float = MOTION_MAX_SECONDS) -> tuple[float, float]:
    """The camera's accelerations ``(rad, m)`` per s^1.5, with the measurement noise taken
    out: the velocity change of :func:`measured_cv_acc` over triples ``L`` frames apart, for
    the lags of :data:`MOTION_LAGS` up to ``max_seconds`` (the first three at least). For
    white noise on acceleration its variance is the same ``q^2`` at every lag (``q``, the
    value returned: ``sqrt(2/3)`` of the noise's density, as the lag-1 estimate of the same
    motion gives); the measurements' errors add ``n3 / L^3``
    (independent per frame: the second difference of a pose's error over ``L`` frames,
    divided by ``(L dt)^1.5``) and ``n2 / L^2`` (an error that drifts over many frames). A
    non-negative least-squares fit of ``q^2 + n3 L^-3 + n2 L^-2`` to the robust variances (each
    equation relative to its own value), per component group (the mean variance of the three
    rotation and of the three translation components), gives ``q``. Needs ``min_triples``
    triples at three lags at least. A group whose fitted noise at the longest lag is larger
    than the motion's variance gives 0: the motion is not resolved there (noise only, or a
    stream too noisy for its motion, such as a CNN's centimetres against a camera turning in
    place)."""
    from scipy.optimize import nnls
    valid = _valid_mask(traj, valid)
    ts = traj.timestamps
    steps = np.diff(ts)[np.diff(traj.segments) == 0]
    dt = float(np.median(steps)) if len(steps) else 0.0
    lags: list[float] = []
    var: list[tuple[float, float]] = []
    for lag in MOTION_LAGS:
        if len(lags) >= 3 and lag * dt > max_seconds:
            break
        a = _velocity_changes(traj, valid, lag)
        if len(a) < min_triples:
            break
        sd = robust_std(a)
        lags.append(float(lag))
        var.append((float(np.mean(sd[:3] ** 2)), float(np.mean(sd[3:] ** 2))))
    if len(lags) < 3:
        raise InputError(f"velocity changes at {len(lags)} lags (at least {min_triples} "
                         f"triples of valid frames each); the motion's accelerations need 3")
    L, y = np.array(lags), np.array(var)
    out: list[float] = []
    for j in range(2):
        A = np.stack([np.ones_like(L), L ** -3.0, L ** -2.0], 1) / y[:, j:j + 1]
        (q2, n3, n2), _ = nnls(A, np.ones_like(L))
        # resolved only where the motion outweighs the fitted noise at the longest lag
        resolved = q2 > n3 / L[-1] ** 3 + n2 / L[-1] ** 2
        out.append(float(np.sqrt(q2)) if resolved else 0.0)
    return out[0], out[1]


#: Standard deviations (rad, m) of the weak prior that re-anchors an unconstrained frame.
REANCHOR_SIGMAS = (np.pi, 100.0)


def frame_graph(g, k: int, previous, robust: str, threshold: float, motion_factors: str,
                cv_acc: tuple[float, float], reanchor: bool, anchored: bool = True
                ) -> tuple[list, "gtsam.Pose3", list[Event], np.ndarray | None, bool]:
    """Frame k's factors (:func:`frame_factors`), its initial value (:func:`initial_guess`
    from ``previous``, the estimate of frame k-1: judged against for a gross failure only
    where ``anchored``, :class:`ChainAnchors`), events, the initial value of its velocity
    ``V(k)`` (``wnoa``; None for the other motion factors), and whether a motion factor links
    it to the frames before. A frame with neither a prior nor a motion factor gets a weak
    prior (:data:`REANCHOR_SIGMAS`) at its guess when ``reanchor``, else :class:`BackendError`
    names it. The one rule both smoothers follow."""
    factors, linked = frame_factors(g, k, robust, threshold, motion_factors, cv_acc)
    guess = initial_guess(g, k, previous if linked else None,
                          gross_check=linked and anchored)
    velocity = wnoa_velocity_guess(g, k, previous, guess) if motion_factors == "wnoa" else None
    events: list[Event] = []
    if not g.valid[k] and not linked:
        if not reanchor:
            raise BackendError("no prior and no motion input: the frame is unconstrained "
                               "(reanchor is off)", frame=k)
        sig = np.r_[[REANCHOR_SIGMAS[0]] * 3, [REANCHOR_SIGMAS[1]] * 3]
        factors.append(gtsam.PriorFactorPose3(X(k), guess,
                                              gtsam.noiseModel.Diagonal.Sigmas(sig)))
        events.append(Event(EventKind.REANCHORED))
    return factors, guess, events, velocity, linked


class ChainAnchors:
    """Which frames' estimates are anchored: tied to some prior, their own or one along an
    unbroken chain of motion factors. Until its chain's first prior, a frame's estimate is
    where a weak re-anchoring prior put an arbitrary guess (the identity at a stream's start):
    no estimate, and the smoothers leave it out of their streams (a stream whose first
    frames had no measurement reported the identity there, 2 m from the camera). Streaming:
    :meth:`add` per frame; ``anchors[j]``: whether frame j is anchored by now."""

    def __init__(self) -> None:
        self._flags: list[bool] = []
        self._open: list[int] = []       # the current chain's frames, while it has no prior

    def add(self, valid: bool, linked: bool) -> bool:
        """The next frame (its prior's ``valid``, ``linked`` to the one before); returns
        whether it is anchored."""
        k = len(self._flags)
        if not linked:
            self._open = []
        anchored = bool(valid) or (linked and k > 0 and self._flags[k - 1])
        self._flags.append(anchored)
        if anchored:
            for j in self._open:
                self._flags[j] = True
            self._open = []
        else:
            self._open.append(k)
        return anchored

    def __getitem__(self, j: int) -> bool:
        return self._flags[j]

    @property
    def last(self) -> bool:
        """Whether the last frame added is anchored (True before any)."""
        return self._flags[-1] if self._flags else True

    def mask(self) -> np.ndarray:
        return np.array(self._flags, dtype=bool)


#: A prior further than this (squared Mahalanobis distance under its own covariance: 100
#: standard deviations) from the previous estimate moved by the motion is a gross failure: the
#: frame's initial value is then that prediction, so that the robust kernel weighs the failure
#: from a sane linearization point instead of linearizing the chain at it (a raw measurement
#: 150 m off made gtsam's system indeterminate).
GROSS_GUESS = 1e4


def initial_guess(g: GraphInput, k: int, previous, gross_check: bool = True) -> "gtsam.Pose3":
    """Frame k's initial value: its prior (unless a gross failure, :data:`GROSS_GUESS`, judged
    against the previous estimate moved by the motion when ``gross_check``), else that
    prediction. ``gross_check`` is off where the previous estimate is tied to no prior (a
    re-anchored frame sits at an arbitrary guess): judged against it, a sound prior 120 deg
    from the identity was taken for a failure, the frame linearized at the arbitrary guess,
    and the robust kernel's weight on its prior fell until gtsam called the system
    indeterminate (a rendered room's run whose first frame had no prior)."""
    m = g.motions[k]
    pred = previous.compose(to_pose3(m.R, m.t)) if previous is not None and m is not None \
        else None
    if g.valid[k]:
        z = to_pose3(g.priors.R[k], g.priors.t[k])
        if pred is not None and gross_check:
            d = pred.localCoordinates(z)
            try:
                far = float(d @ np.linalg.solve(g.prior_covs[k], d)) > GROSS_GUESS
            except np.linalg.LinAlgError:
                far = False
            if far:
                return pred
        return z
    if pred is not None:
        return pred
    return previous if previous is not None else gtsam.Pose3()


@dataclass
class BackendResult:
    """Streams by name (``isam2_causal``, ``isam2_lagged``, ``isam2_smoothed`` or ``batch``),
    seconds per frame, and events by frame (``re-anchored``)."""

    streams: dict[str, EstimateStream]
    step_seconds: np.ndarray
    events: dict[int, list[Event]] = field(default_factory=dict)


def poses_to_trajectory(poses: Sequence["gtsam.Pose3"], like: Trajectory) -> Trajectory:
    R = np.array([p.rotation().matrix() for p in poses])
    t = np.array([p.translation() for p in poses])
    return Trajectory(like.timestamps, R, t, like.names, like.segments)
