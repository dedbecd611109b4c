"""The raw measurements as the graph's priors, with an error model that holds for a
relocalizer (``priors = "measurement"``).

A relocalizer's errors are neither white nor of a known size: neighbouring frames share most
of their error (autocorrelation 0.5-0.75 at 10 frames on the 7-Scenes streams), and the size
and the rotation-translation coupling differ by scene and method. Taken as independent, N
measurements tied by an exact motion chain would state a variance N times too small. The
model here keeps the estimate of a chain a weighted mean of its measurements and makes its
stated covariance honest:

* ``calibration`` W (6x6): the covariance of the errors whitened by each frame's measurement
  covariance ``B_k`` (the stream's per-frame covariance, or the filter's ``measurement_cov``);
* ``inflation`` tau: the errors' integrated autocorrelation time in frames, ``1 + 2 sum_l
  rho(l)`` (Sokal's automatic window), so that N correlated frames count as N / tau
  independent ones (the variance of the mean of a stationary sequence, for N >> tau).

Frame k's prior covariance is ``tau L_k W L_k^T`` (``B_k = L_k L_k^T``; gtsam chart
``[rotation, translation]`` in the body frame).

* ``shared`` beta (optional, 0 by default): the fraction of one frame's error covariance that
  every frame of a sequence shares (a relocalizer's bias over a scene region). No number of
  frames averages it away and no residual against the chain shows it (the chain moves with
  it), so it cannot be measured from the stream: it is a calibration learned where ground
  truth exists (docs/RESULTS.md section 8). Modelled as a constant ``b ~ N(0, beta S)`` added
  to every measurement of a segment (``S`` the mean of its frames' ``L W L^T``), which with
  an exact chain makes every graph estimate's covariance the graph's own plus ``beta S``
  (the estimates do not change): that is what the localizer reports
  (:meth:`MeasurementPriors.shared_cov`).

:func:`estimate_measurement_noise` measures W and tau from a stream before the run, against
the chain its motion inputs make (a robust batch fit of the raw measurements tied by the
motion's between factors): no ground truth. It needs the motion inputs ahead of the run
(oracle motion; odometry read from a file); a run records the values in its ``config.toml``,
so a live localizer or a rerun takes them from there.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from hybridloc.backends.batch import BatchConfig, BatchSmoother
from hybridloc.backends.factors import GraphInput
from hybridloc.defaults import CHI2_6DOF_999, PRIOR_GATE_QUANTILE
from hybridloc.errors import ConfigError, InputError
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.geometry import local_coordinates
from hybridloc.numerics import integrated_autocorrelation, robust_std

#: The fewest measured frames an estimate is made of.
MIN_FRAMES = 30
#: The chain fit's robust kernel and threshold (whitened): a redescending kernel, so that gross
#: failures do not bend the chain the residuals are measured against.
FIT_ROBUST = ("cauchy", 2.0)


@dataclass(frozen=True)
class MeasurementPriors:
    """Frame k's prior is its measurement with covariance ``inflation * L_k W L_k^T``
    (``calibration`` W 6x6, ``B_k = L_k L_k^T`` the frame's measurement covariance), unless
    its squared Mahalanobis distance from the filter's estimate exceeds ``gate`` (the
    chi-square value, 6 dof; ``inf`` gates nothing).

    ``consensus``: the gate trusts the filter, which is wrong where it settled on a burst of
    wrong measurements (a sequence that starts with them): then every right measurement after
    the burst is gated out until the filter comes round. So a gated measurement is let in when
    it and the earlier measurements of its motion chain that agree with it (each carried to its
    frame along the chain; the same gate under the two frames' error covariances plus the
    chain's) outnumber the earlier ones that agree with the filter's estimate, and at least
    one earlier one does: the measurements outvote the filter (:func:`consensus_votes`). The
    measurement counts on its side as the filter's earlier measurements count on the filter's:
    a segment whose first measurement alone is wrong is let in at its third frame, where two
    right measurements stand against one. ``None``: every earlier measurement of the chain
    votes (a wrong burst is let in once it, with its newest, outnumbers everything before it);
    N: the last N frames' (a burst of N/2 frames outvotes the filter); 0: none (the filter
    decides alone).

    ``readmit``: when the consensus lets a measurement in, the filter that gated the earlier
    ones was wrong: the gated measurements of the same chain that agree with it (carried to
    its frame) are let in too, as priors of their own frames, where the streaming smoother
    still holds them (its window).

    ``shared``: beta of the module docstring, added to the graph streams' covariances."""

    calibration: np.ndarray
    inflation: float = 1.0
    gate: float = CHI2_6DOF_999
    consensus: int | None = None
    shared: float = 0.0
    readmit: bool = True

    def __post_init__(self) -> None:
        W = np.asarray(self.calibration, dtype=np.float64).reshape(6, 6)
        if not np.isfinite(W).all() or not np.allclose(W, W.T, atol=1e-9 * np.abs(W).max()):
            raise ConfigError("prior_calibration must be a finite symmetric 6x6 matrix")
        try:
            np.linalg.cholesky(W)
        except np.linalg.LinAlgError:
            raise ConfigError("prior_calibration must be positive definite") from None
        if not (np.isfinite(self.inflation) and self.inflation >= 1.0):
            raise ConfigError(f"prior_inflation must be >= 1, got {self.inflation}")
        c = self.consensus
        if c is not None and not (isinstance(c, (int, np.integer)) and not isinstance(c, bool)
                                  and c >= 0):
            raise ConfigError(f'prior_consensus must be "all" or a whole number of frames >= 0, '
                              f"got {c!r}")
        if not (isinstance(self.shared, (int, float, np.floating)) and not
                isinstance(self.shared, bool) and np.isfinite(self.shared) and self.shared >= 0):
            raise ConfigError(f"prior_shared must be a number >= 0, got {self.shared!r}")
        object.__setattr__(self, "calibration", W)

    @classmethod
    def from_config(cls, calibration: Sequence[float] | None, inflation: float,
                    gate_quantile: float = PRIOR_GATE_QUANTILE, consensus: int | str = "all",
                    shared: float = 0.0, readmit: bool = True) -> "MeasurementPriors":
        """From ``BackendConfig.prior_calibration`` (36 values, row-major; None: identity),
        ``prior_inflation``, ``prior_gate`` (a chi-square quantile; 1: no gate),
        ``prior_consensus`` (``"all"`` or a number of frames), ``prior_shared`` and
        ``prior_readmit``."""
        W = np.eye(6) if calibration is None else np.asarray(calibration, dtype=np.float64)
        if W.size != 36:
            raise ConfigError(f"prior_calibration needs 36 values (6x6), got {W.size}")
        if not 0.5 <= gate_quantile <= 1:
            raise ConfigError(f"prior_gate must be a quantile in [0.5, 1], got {gate_quantile}")
        if gate_quantile >= 1:
            gate = np.inf
        elif gate_quantile == PRIOR_GATE_QUANTILE:
            gate = CHI2_6DOF_999                 # the named constant the filter's gates use
        else:
            from scipy.stats import chi2
            gate = float(chi2.ppf(gate_quantile, 6))
        return cls(W.reshape(6, 6), float(inflation), gate,
                   None if consensus == "all" else consensus,  # type: ignore[arg-type]
                   shared, bool(readmit))

    def frame_cov(self, base: np.ndarray) -> np.ndarray:
        """The error covariance of one frame whose measurement covariance is ``base`` (6x6):
        ``L W L^T``, without the inflation (what one frame's error is, for a gate)."""
        L = np.linalg.cholesky(0.5 * (base + base.T))
        C = L @ self.calibration @ L.T
        return 0.5 * (C + C.T)

    def cov(self, base: np.ndarray) -> np.ndarray:
        """The prior covariance of a frame whose measurement covariance is ``base`` (6x6):
        ``inflation * L W L^T``."""
        return self.inflation * self.frame_cov(base)

    def shared_cov(self, mean_frame_cov: np.ndarray | None) -> np.ndarray:
        """``shared * S``: the covariance of the error all frames of a segment share, ``S``
        (6x6) the mean of the error covariances (:meth:`frame_cov`) of the segment's measured
        frames; zeros when ``shared`` is 0 or ``S`` is None (nothing measured yet)."""
        if self.shared == 0 or mean_frame_cov is None:
            return np.zeros((6, 6))
        return float(self.shared) * np.asarray(mean_frame_cov, dtype=np.float64)


def consensus_votes(z: tuple[np.ndarray, np.ndarray, np.ndarray],
                    estimate: tuple[np.ndarray, np.ndarray, np.ndarray],
                    others: tuple[np.ndarray, np.ndarray, np.ndarray], gate: float
                    ) -> tuple[int, int]:
    """How many of ``others`` agree with the measurement ``z`` and how many with the filter's
    ``estimate``, all of one frame: ``z`` and ``estimate`` each ``(R, t, cov)`` (camera-to-world,
    6x6 gtsam chart; ``z``'s covariance one frame's error covariance, the estimate's the
    filter's), ``others`` the same stacked ``(R (N,3,3), t (N,3), cov (N,6,6))`` (each an
    earlier frame's measurement carried to this frame, with its error covariance plus its motion
    chain's). Two agree where the squared Mahalanobis distance of ``Log(a^-1 b)`` under the
    sum of their covariances is at most ``gate``."""
    return int(agreeing(z, others, gate).sum()), int(agreeing(estimate, others, gate).sum())


def agreeing(a: tuple[np.ndarray, np.ndarray, np.ndarray],
             others: tuple[np.ndarray, np.ndarray, np.ndarray], gate: float) -> np.ndarray:
    """Which of ``others`` (stacked ``(R, t, cov)`` of one frame) agree with the pose ``a =
    (R, t, cov)``: the squared Mahalanobis distance of ``Log(a^-1 b)`` under the sum of the two
    covariances at most ``gate`` (bool (N,); none where a sum is singular)."""
    R, t, C = (np.asarray(x, dtype=np.float64) for x in others)
    if len(t) == 0:
        return np.zeros(0, dtype=bool)
    d = local_coordinates(a[0], a[1], R, t)
    try:
        m2 = np.einsum("ni,ni->n", d, np.linalg.solve(C + a[2], d[..., None])[..., 0])
    except np.linalg.LinAlgError:
        return np.zeros(len(t), dtype=bool)
    return m2 <= gate


@dataclass(frozen=True)
class NoiseEstimate:
    """What :func:`estimate_measurement_noise` measured: the priors, the frames it used
    (inliers of the whitened residuals) and the lag its autocorrelation sum stopped at."""

    priors: MeasurementPriors
    n_frames: int
    window: int


def robust_covariance(x: np.ndarray, gate: float = CHI2_6DOF_999, iterations: int = 5
                      ) -> tuple[np.ndarray, np.ndarray]:
    """A covariance of the rows of ``x`` (N, D) about zero that gross rows do not inflate:
    start from the robust per-column standard deviations, then repeatedly the sample
    covariance of the rows inside the squared Mahalanobis ``gate`` (the 0.999 quantile of
    chi-square 6: a Gaussian sample loses 0.1% of its rows and under 1% of its variance).
    Returns the covariance and the inlier mask."""
    x = np.asarray(x, dtype=np.float64)
    C = np.diag(np.maximum(robust_std(x), 1e-12) ** 2)
    ok = np.ones(len(x), dtype=bool)
    for _ in range(iterations):
        m2 = np.einsum("ni,ij,nj->n", x, np.linalg.inv(C), x)
        ok = m2 < gate
        if ok.sum() <= x.shape[1]:
            break
        C = x[ok].T @ x[ok] / ok.sum()
    return 0.5 * (C + C.T), ok


def segment_mean_share(x: np.ndarray, segments: np.ndarray) -> tuple[float, float]:
    """How much of the errors ``x`` (N, D; one row per frame) each segment's mean holds: the
    integrated autocorrelation time (frames) of ``x`` less its segments' means (each the mean
    of the segment's inliers of :func:`robust_covariance`, of all its rows where it has none),
    and the share of the variance in the means, ``1 - trace(C_demeaned) / trace(C)`` (robust
    covariances about zero). On the ground-truth errors of a stream these are what a fit to
    the measurements cannot see: the share is what ``shared`` (beta) states (docs/RESULTS.md
    section 8)."""
    x = np.asarray(x, dtype=np.float64)
    seg = np.asarray(segments)
    C, ok = robust_covariance(x)
    d = x.copy()
    for g in np.unique(seg):
        sel = seg == g
        d[sel] -= x[sel & ok].mean(0) if (sel & ok).any() else x[sel].mean(0)
    Cd, okd = robust_covariance(d)
    u = np.linalg.solve(np.linalg.cholesky(Cd), d.T).T
    tau, _ = integrated_autocorrelation(u, seg, okd)
    return tau, 1.0 - float(np.trace(Cd) / np.trace(C))


def estimate_measurement_noise(frames: Trajectory, valid: np.ndarray, base_covs: np.ndarray,
                               motions: Sequence) -> NoiseEstimate:
    """W and tau (see the module) of a stream's measurements (``frames`` where ``valid``, each
    with its measurement covariance ``base_covs[k]``), against the chain of its ``motions``
    (frame k's relative pose input, or None: see :class:`GraphInput`).

    The chain: a batch fit of the measurements tied by the motions' between factors, Cauchy on
    the priors. The residuals ``Log(x_k^-1 z_k)`` are whitened by ``B_k``; W is their robust
    covariance, tau the integrated autocorrelation of the residuals whitened by W as well.
    The residuals are measured against a fit to the same measurements, so both are slightly
    low on short sequences (the fit follows part of each sequence's mean error)."""
    valid = np.asarray(valid, dtype=bool)
    if valid.sum() < MIN_FRAMES:
        raise InputError(f"the measurement noise needs at least {MIN_FRAMES} measured frames, "
                         f"the stream has {int(valid.sum())}")
    g = GraphInput(frames, base_covs, motions, valid)
    robust, thr = FIT_ROBUST
    fit = BatchSmoother(BatchConfig(robust=robust, robust_threshold=thr, covariances=False)
                        ).run(g).streams["batch"].trajectory
    r = local_coordinates(fit.R[valid], fit.t[valid], frames.R[valid], frames.t[valid])
    L = np.linalg.cholesky(0.5 * (base_covs[valid] + np.swapaxes(base_covs[valid], 1, 2)))
    w = np.linalg.solve(L, r[..., None])[..., 0]
    W, ok = robust_covariance(w)
    u = np.linalg.solve(np.linalg.cholesky(W), w.T).T
    tau, lag = integrated_autocorrelation(u, frames.segments[valid], ok)
    return NoiseEstimate(MeasurementPriors(W, tau), int(ok.sum()), lag)
