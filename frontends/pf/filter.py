"""The paper's SE(3) SIR particle filter (Section 2.2, Algorithms 1 and 2), vectorized, and the
options that go beyond it.

Particles are poses stored as arrays ``R (N,3,3)`` and ``t (N,3)`` (camera-to-world); every step
is vectorized over particles. One step (Algorithm 1):

1. predict: apply the motion input to every particle (paper model, eq. 3, or body odometry);
2. update: multiply the weights by the measurement likelihood and normalize (linear weights as the
   paper, or log-weights with log-sum-exp);
3. estimate: the paper's mean and covariance (eqs. 7, 8) and the covariance in gtsam's chart about
   the chosen mean (the paper's mean, or the weighted Karcher mean on SE(3));
4. resample (Algorithm 2, or another scheme) when ``n_eff = 1 / sum w^2 < threshold * N``.

Covariances handed on (``FilterEstimate.cov``) are 6x6 in gtsam's ``[omega, v]`` body chart at the
mean: what ``gtsam.PriorFactorPose3`` expects.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Literal, Sequence

import numpy as np
from tqdm import tqdm

from hybridloc.lie.arrays import amax, amin, copy, full, like_of, namespace, to_numpy
from hybridloc.errors import ConfigError, InputError
from hybridloc.lie.geometry import (compose, compose_with_covariance, euler_zyx_to_matrix,
                                local_coordinates, retract, to_pose3)
from hybridloc.lie.means import check_covariance
from hybridloc.io.trajectory import ORTHONORMAL_TOL, Trajectory

from hybridloc.frontends.pf.engines.torch_device import TorchRandom, torch_device
from hybridloc.frontends.pf.likelihood import LIKELIHOODS
from hybridloc.frontends.pf.motion import MotionInput, MotionSource, NoiseReading
from hybridloc.frontends.pf.engines.ops import ops_for
from hybridloc.frontends.pf.resampling import RESAMPLERS

MAX_PARTICLES = 10 ** 7
#: The particle filter's array engines (PFConfig.engine).
ENGINES = ("numpy", "numba", "torch")


@dataclass(frozen=True)
class PFConfig:
    """Particle filter settings. Angles in degrees where the name says so, lengths in metres.

    ``likelihood``: ``paper-twist`` (the paper), ``relative`` (Gaussian on ``Log(x^-1 z)``) or
    ``student-t``. ``measurement_cov``: 6x6, in paper order ``[v, omega]`` for ``paper-twist``,
    in gtsam's chart for the others; a per-frame covariance from the source replaces it for the
    relative likelihoods, plus ``measurement_cov_floor^2`` on the diagonal (rad, m: a per-frame
    covariance far sharper than the particle cloud leaves every particle in the flat tail).
    ``motion_model``: ``paper`` (eq. 3 with noise ``motion_noise_fraction``
    of the input, read as ``motion_noise_reading``) or ``body`` (the input's relative pose and
    covariance). ``init``: ``uniform`` (the paper: a box of ``+-init_translation`` m and
    ``+-init_rotation_deg`` per Euler angle) or ``gaussian`` (``z Exp(xi)``, ``xi ~ N(0,
    init_cov_scale * cov)`` with the measurement covariance in gtsam chart).
    ``estimator``: ``paper`` (eqs. 7, 8) or ``karcher``; ``weighted_mean``: whether the paper's
    eqs. (7, 8) use the particle weights (the paper and its authors' code average the particles
    with equal weight; the Karcher mean is always weighted). ``augmented_mcl``: inject particles
    drawn around the measurement (covariance
    ``injection_cov_scale * cov``) when the short-term average likelihood (``alpha_fast``) falls
    below the long-term one (``alpha_slow``), at most ``max_injection`` of the set per frame; they
    join after the frame's estimate, so they must explain the next measurement to survive.
    ``recover_after``: when that many consecutive measurements fail the gate
    ``e^T (P + cov)^-1 e <= recover_gate`` (``e = Log(x^-1 z)``, x the last estimate moved by
    the frame's motion input, P its chart covariance carried along with the input's;
    22.46 is the 0.999 quantile of chi^2 with 6 dof), re-initialize around the
    measurement (event ``recover``); 0 turns it off. Isolated outliers and short bursts never
    trigger it; a filter that drifted away from consistent measurements does.
    ``progressive_ess``: progressive correction (Oudjane and Musso) when > 0: the likelihood is
    applied in up to ``progressive_stages`` tempered stages, each taking the largest fraction
    that keeps n_eff above ``progressive_ess * N``, with resampling and roughening between
    stages, so that a measurement much sharper than the particle cloud does not collapse the
    weights onto a few particles.
    ``on_underflow``: what a
    step does when every particle's likelihood is zero in float64: ``skip`` the update (predict
    only) or ``reinit`` around the measurement; either is reported in the step's events.
    ``proposal``: ``prior`` (the paper's bootstrap filter: move by the motion model, weight by
    the likelihood) or ``optimal`` (body motion and a relative likelihood only): each particle is
    drawn from the Gaussian that fuses its motion prediction ``x U`` (covariance Q, the input's)
    with the measurement (covariance S) in its chart, ``x U Exp(d)``, ``d ~ N(K e, (I - K) Q)``,
    ``K = Q (Q + S)^-1``, ``e = Log((x U)^-1 z)``, and weighted by the predictive likelihood of
    ``e`` under ``Q + S`` (the configured Gaussian or Student-t). A measurement much sharper than
    the motion's spread then moves the particles instead of leaving a handful with all the
    weight. A frame whose measurement lies outside ``recover_gate`` for every particle (an
    outlier against the prediction) takes the prior proposal (event ``proposal:prior``), so that
    an outlier cannot pull the particles to itself; only such frames feed augmented MCL's
    likelihood averages.
    ``engine``: where the particles live (the array engine; "backend" names the graph
    smoothers): ``numpy`` (float64, CPU), ``numba`` (numpy float64
    arrays, the hot stages as fused parallel kernels, :mod:`.numba_kernels`; needs the ``fast``
    extra) or ``torch`` on ``device`` (``cpu``, ``cuda``, ``cuda:N``) in ``dtype`` (``float64``
    or ``float32``); every option runs on all, estimates come back as numpy float64 either way.
    numba draws numpy's random numbers in numpy's order, so a seeded numba run equals the numpy
    run to rounding; torch draws its own, so torch runs agree with them in distribution, not
    sample for sample; in float32 the paper's linear weights underflow below a log-likelihood
    of about -87 rather than -745.
    """

    n_particles: int = 200
    init: Literal["uniform", "gaussian"] = "uniform"
    init_translation: float = 0.25
    init_rotation_deg: float = 45.0
    init_cov_scale: float = 4.0
    motion_model: Literal["paper", "body"] = "paper"
    motion_noise_fraction: float = 0.05
    motion_noise_reading: NoiseReading = "std"
    likelihood: str = "paper-twist"
    measurement_cov: tuple[float, ...] | None = None   # 36 numbers, row major; None: I6
    measurement_cov_floor: float = 0.0
    student_dof: float = 4.0
    log_weights: bool = False
    on_underflow: Literal["skip", "reinit"] = "skip"
    resampler: str = "systematic"
    resample_threshold: float = 1.0 / 3.0
    roughening: float = 0.0
    estimator: Literal["paper", "karcher"] = "paper"
    weighted_mean: bool = False
    augmented_mcl: bool = False
    alpha_slow: float = 0.05
    alpha_fast: float = 0.5
    injection_cov_scale: float = 1.0
    max_injection: float = 0.1
    recover_after: int = 0
    recover_gate: float = 22.46
    progressive_ess: float = 0.0
    progressive_stages: int = 4
    proposal: Literal["prior", "optimal"] = "prior"
    engine: Literal["numpy", "numba", "torch"] = "numpy"
    device: str = "cpu"
    dtype: Literal["float64", "float32"] = "float64"

    def validate(self) -> "PFConfig":
        if not isinstance(self.n_particles, (int, np.integer)) or self.n_particles < 1:
            raise ConfigError(f"n_particles must be a positive integer, got {self.n_particles!r}")
        if self.n_particles > MAX_PARTICLES:
            raise ConfigError(f"n_particles {self.n_particles} exceeds {MAX_PARTICLES}")
        if self.likelihood not in LIKELIHOODS:
            raise ConfigError(f"unknown likelihood {self.likelihood!r}; one of "
                              f"{', '.join(LIKELIHOODS)}")
        if self.resampler not in RESAMPLERS:
            raise ConfigError(f"unknown resampler {self.resampler!r}; one of "
                              f"{', '.join(RESAMPLERS)}")
        for name, allowed in (("motion_model", ("paper", "body")),
                              ("estimator", ("paper", "karcher")),
                              ("init", ("uniform", "gaussian")),
                              ("on_underflow", ("skip", "reinit")),
                              ("proposal", ("prior", "optimal")),
                              ("motion_noise_reading", ("std", "variance"))):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 0 < self.resample_threshold <= 1:
            raise ConfigError("resample_threshold must be in (0, 1]")
        if self.measurement_cov is not None:
            check_covariance(np.reshape(self.measurement_cov, (6, 6)), "measurement_cov")
        if self.proposal == "optimal" and (self.motion_model != "body" or
                                           self.likelihood == "paper-twist"):
            raise ConfigError("proposal 'optimal' needs motion_model 'body' and a relative "
                              f"likelihood (got {self.motion_model!r}, {self.likelihood!r})")
        if self.engine not in ENGINES:
            raise ConfigError(f"engine must be 'numpy', 'numba' or 'torch', got "
                              f"{self.engine!r}")
        if self.engine != "torch" and (self.device != "cpu" or self.dtype != "float64"):
            raise ConfigError(f"the {self.engine} engine runs float64 on the cpu (device "
                              f"{self.device!r}, dtype {self.dtype!r} asked for); set "
                              f"engine = \"torch\" for another device or float32")
        if self.engine == "torch":
            torch_device(self.device, self.dtype)
        if self.engine == "numba":
            ops_for("numba")                      # ConfigError when numba is not installed
        return self

    def cov_matrix(self) -> np.ndarray:
        return np.eye(6) if self.measurement_cov is None else \
            np.reshape(np.asarray(self.measurement_cov, dtype=np.float64), (6, 6))

    def to_dict(self) -> dict:
        return asdict(self)


def _diag_cov(rot_std: float, trans_std: float) -> tuple[float, ...]:
    return tuple(np.diag([rot_std ** 2] * 3 + [trans_std ** 2] * 3).ravel().tolist())


#: Named presets. ``paper`` is Section 2.2 exactly; ``default`` the improved filter.
PRESETS: dict[str, PFConfig] = {
    "paper": PFConfig(),
    "default": PFConfig(n_particles=1000, init="gaussian", motion_model="body",
                        likelihood="student-t", measurement_cov=_diag_cov(0.03, 0.03),
                        student_dof=2.0, log_weights=True, on_underflow="reinit",
                        estimator="karcher", weighted_mean=True, roughening=0.1),
}


#: For CNN streams with per-frame covariances: a small floor on them (2 mm / 2 mrad; the
#: locator's covariances are calibrated in the median), the optimal proposal (sharp
#: measurements, vague motion), progressive correction where it falls back to the prior
#: proposal, and recovery from drift.
PRESETS["cnn"] = replace(PRESETS["default"], n_particles=5000, measurement_cov_floor=0.002,
                          recover_after=3, progressive_ess=0.5, proposal="optimal")


def preset(name: str, **overrides) -> PFConfig:
    """A named preset (``paper`` or ``default``) with fields replaced by ``overrides``."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides).validate()


def check_measurement(R: np.ndarray, t: np.ndarray, frame: int | None = None) -> None:
    """Raise :class:`InputError` for a NaN/inf pose or a rotation that is not orthonormal."""
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise InputError("measurement has NaN or inf", frame=frame)
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        raise InputError(f"measurement rotation is not orthonormal (max |R^T R - I| = {err:.2e}, "
                         f"tolerance {ORTHONORMAL_TOL:g})", frame=frame)


@dataclass
class FilterEstimate:
    """The filter's output at one frame.

    ``R, t``: the chosen mean (camera-to-world); ``cov``: 6x6 in gtsam's chart at that mean;
    ``paper_mean``: eq. (7) ``[x, y, z, r1, r2, r3]`` (position, rotation vector);
    ``paper_cov``: eq. (8) in that order; ``n_eff`` after the update; ``resampled``;
    ``events``: what happened out of the ordinary (``underflow``, ``reinit``, ``inject:<n>``,
    ``no-measurement``, ``no-motion``).
    ``update``: ``(R, t, cov)``, what this frame's measurement update added to the prediction,
    as an equivalent pose measurement (see :func:`update_information`); None on frames without
    a prediction (the first of a segment, re-initialized, no motion) or a measurement, and
    whenever the filter was not asked to report updates (``report_updates``).
    """

    R: np.ndarray
    t: np.ndarray
    cov: np.ndarray
    paper_mean: np.ndarray
    paper_cov: np.ndarray
    n_eff: float
    resampled: bool
    events: list[str] = field(default_factory=list)
    update: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def pose3(self):
        """The mean as a ``gtsam.Pose3``."""
        return to_pose3(self.R, self.t)


@dataclass
class FilterResult:
    """A whole run: per-frame estimates and the same as arrays (``trajectory``, ``covs (N,6,6)``
    in gtsam chart, ``paper_means (N,6)``, ``paper_covs (N,6,6)``, ``n_eff``, ``resampled``),
    the motion inputs used (``motions[k]`` into frame k, None for k = 0) and seconds per step."""

    estimates: list[FilterEstimate]
    trajectory: Trajectory
    motions: list[MotionInput | None]
    step_seconds: np.ndarray
    reported_updates: bool = False

    @property
    def covs(self) -> np.ndarray:
        return np.array([e.cov for e in self.estimates])

    @property
    def paper_means(self) -> np.ndarray:
        return np.array([e.paper_mean for e in self.estimates])

    @property
    def paper_covs(self) -> np.ndarray:
        return np.array([e.paper_cov for e in self.estimates])

    @property
    def n_eff(self) -> np.ndarray:
        return np.array([e.n_eff for e in self.estimates])

    @property
    def resampled(self) -> np.ndarray:
        return np.array([e.resampled for e in self.estimates])

    def update_priors(self) -> tuple[Trajectory, np.ndarray]:
        """Per frame the measurement update's equivalent pose and covariance (the estimate
        itself on frames without one): priors for a smoother whose between factors carry the
        motion, so that the prediction is not counted twice. Needs a filter run with
        ``report_updates=True``."""
        if not self.reported_updates:
            raise ConfigError("this filter run did not report its updates "
                              "(ParticleFilter(..., report_updates=True))")
        R, t, covs = [], [], []
        for e in self.estimates:
            u = e.update if e.update is not None else (e.R, e.t, e.cov)
            R.append(u[0])
            t.append(u[1])
            covs.append(u[2])
        tr = self.trajectory
        return Trajectory(tr.timestamps, np.array(R), np.array(t), tr.names, tr.segments), \
            np.array(covs)

    def events(self) -> dict[int, list[str]]:
        return {k: e.events for k, e in enumerate(self.estimates) if e.events}


def _normalized(logw: np.ndarray) -> np.ndarray:
    """Log-weights normalized with log-sum-exp."""
    xp = namespace(logw)
    m = logw.max()
    return logw - (m + xp.log(xp.exp(logw - m).sum()))


#: Information gain, relative to the prediction's information in the same direction, below
#: which a direction of an update counts as not measured (particle covariances carry a
#: sampling error of about sqrt(2 / n_eff), a few percent): the equivalent measurement then
#: holds 1e-6 of the prediction's information there and no offset.
MIN_UPDATE_GAIN = 0.05
#: An equivalent measurement further than this (squared Mahalanobis distance, 6 dof: the 0.999
#: quantile) from the posterior is the sampling noise of a weak update, not a measurement.
UPDATE_GATE = 22.46


def update_information(P: np.ndarray, C: np.ndarray, m: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """The equivalent measurement of a filter update, in the chart at the posterior mean.

    ``P``: posterior covariance, ``C``: covariance of the prediction and ``m`` its mean, all in
    the chart at the posterior mean (which is 0 there). In the prediction's whitened
    coordinates (``C = L L^T``) the update's information is ``G = L^T P^-1 L - I``; directions
    with a gain below :data:`MIN_UPDATE_GAIN` are dropped. Back in the chart: information
    ``Lambda = P^-1 - C^-1`` and offset ``d = -Lambda^-1 C^-1 m``, so that fusing the
    prediction ``N(m, C)`` with ``N(d, Lambda^-1)`` gives back ``N(0, P)``. Returns ``(d,
    Lambda^-1)``, or None when the covariances are not positive definite or the offset lies
    outside :data:`UPDATE_GATE` (the caller then takes the posterior itself)."""
    try:
        L = np.linalg.cholesky(0.5 * (C + C.T))
        Li = np.linalg.inv(L)
        G = np.linalg.inv(Li @ P @ Li.T) - np.eye(6)
    except np.linalg.LinAlgError:
        return None
    ev, V = np.linalg.eigh(0.5 * (G + G.T))
    if not np.isfinite(ev).all():
        return None
    seen = ev > MIN_UPDATE_GAIN
    ev = np.where(seen, ev, 1e-6)
    dw = -V @ np.where(seen, (V.T @ (Li @ m)) / ev, 0.0)
    if float(dw @ (V @ ((V.T @ dw) * ev))) > UPDATE_GATE:
        return None
    S = L @ ((V / ev) @ V.T) @ L.T
    return L @ dw, 0.5 * (S + S.T)


def _ess(logw: np.ndarray) -> float:
    """n_eff = 1 / sum w^2 of unnormalized log-weights."""
    w = namespace(logw).exp(logw - logw.max())
    w = w / w.sum()
    return float(1.0 / (w * w).sum())


class ParticleFilter:
    """SE(3) SIR particle filter. ``seed`` (or ``rng``, a ``numpy.random.Generator`` for the
    numpy engine) makes every run reproducible. ``report_updates``: fill
    ``FilterEstimate.update`` every frame (one more pass over the particles per step)."""

    def __init__(self, config: PFConfig | None = None, seed: int | None = 0,
                 rng: np.random.Generator | None = None, report_updates: bool = False) -> None:
        self.config = c = (config or PFConfig()).validate()
        self.report_updates = report_updates
        if c.engine == "torch":
            if rng is not None:
                raise ConfigError("rng is a numpy Generator: the torch engine draws from its "
                                  "own, seeded by seed")
            self.rng = TorchRandom(seed, c.device, c.dtype)
            self._like = self.rng.torch.zeros((), dtype=self.rng.dtype, device=self.rng.device)
        else:
            self.rng = rng if rng is not None else np.random.default_rng(seed)
            self._like = np.zeros(())
        self.ops = ops_for(c.engine)
        self.resampler = self.ops.resampler(self.config.resampler)
        self.R: np.ndarray | None = None
        self.t: np.ndarray | None = None
        self.logw: np.ndarray | None = None
        self.w_slow = self.w_fast = None
        self._frame = 0
        self._rv_of: np.ndarray | None = None
        self._pending: tuple | None = None
        self._gated_out = 0
        self._last: tuple | None = None
        self._rv: np.ndarray | None = None
        self._w = self._w_of = None
        self._predicted: tuple | None = None

    # ---------------------------------------------------------------- particle set
    @property
    def n(self) -> int:
        return self.config.n_particles

    @property
    def weights(self) -> np.ndarray:
        """Normalized weights, an array of the engine's kind (computed once per log-weight
        array: the filter replaces ``logw``, it never changes it in place)."""
        if self._w_of is not self.logw:
            w = namespace(self.logw).exp(self.logw - self.logw.max())
            self._w, self._w_of = w / w.sum(), self.logw
        return self._w

    def initialize(self, R0: np.ndarray, t0: np.ndarray, cov: np.ndarray | None = None) -> None:
        """Particles around ``(R0, t0)``. ``uniform``: each translation component within
        ``+-init_translation`` m, each of roll, pitch, yaw within ``+-init_rotation_deg``,
        rotation right-multiplied (``R = R0 eq2(rpy)``), translation added. ``gaussian``:
        ``x0 Exp(xi)``, ``xi ~ N(0, init_cov_scale * cov)`` (gtsam chart)."""
        c = self.config
        like = self._like
        if c.init == "gaussian" and c.likelihood != "paper-twist":
            cov = self._measurement_cov(cov)
            L = like_of(np.linalg.cholesky(c.init_cov_scale * cov).T, like)
            xi = self.rng.normal(size=(self.n, 6)) @ L
            self.R, self.t = retract(like_of(R0, like), like_of(t0, like), xi)
            self.logw = full(self.n, -np.log(self.n), like)
            return
        a = np.radians(c.init_rotation_deg)
        rpy = self.rng.uniform(-a, a, size=(self.n, 3))
        dt = self.rng.uniform(-c.init_translation, c.init_translation, size=(self.n, 3))
        self.R = like_of(R0, like) @ euler_zyx_to_matrix(rpy)
        self.t = like_of(t0, like) + dt
        self.logw = full(self.n, -np.log(self.n), like)

    def _inject_around(self, R_z, t_z, cov, count: int) -> None:
        """Replace ``count`` random particles by draws ``z Exp(xi)``, ``xi ~ N(0, cov)``
        (augmented MCL); the weights become uniform."""
        idx = self.rng.choice(self.n, size=count, replace=False)
        xi = self.rng.normal(size=(count, 6)) @ like_of(np.linalg.cholesky(cov).T, self._like)
        R, t = copy(self.R), copy(self.t)            # new arrays: the cached so3_log is stale
        R[idx], t[idx] = retract(R_z, t_z, xi)
        self.R, self.t = R, t
        self.logw = full(self.n, -np.log(self.n), self._like)

    # ---------------------------------------------------------------------- steps
    def predict(self, motion: MotionInput) -> None:
        """Move every particle by the input (the configured motion model, noise per particle)."""
        c = self.config
        if c.motion_model == "paper":
            self.R, self.t = self.ops.apply_paper_motion(self.R, self.t, motion.paper, self.rng,
                                                         c.motion_noise_fraction,
                                                         c.motion_noise_reading)
        else:
            self.R, self.t = self.ops.apply_body_motion(self.R, self.t, motion.R, motion.t,
                                                        motion.cov, self.rng)

    def _measurement_cov(self, cov: np.ndarray | None) -> np.ndarray:
        if cov is not None and self.config.likelihood != "paper-twist":
            f = self.config.measurement_cov_floor
            return cov + f * f * np.eye(6) if f > 0 else cov
        return self.config.cov_matrix()

    def update(self, R_z: np.ndarray, t_z: np.ndarray, cov: np.ndarray | None = None
               ) -> tuple[float, list[str]]:
        """Weight the particles by the measurement ``(R_z, t_z)``; returns ``(n_eff, events)``."""
        c = self.config
        events: list[str] = []
        cov = self._measurement_cov(cov)
        ll = self._score(R_z, t_z, cov)
        xp = namespace(ll)
        if c.augmented_mcl:
            w_avg = float(xp.exp(ll).mean())
            if self.w_slow is None:
                self.w_slow = self.w_fast = w_avg
            self.w_slow += c.alpha_slow * (w_avg - self.w_slow)
            self.w_fast += c.alpha_fast * (w_avg - self.w_fast)
        if c.log_weights:
            underflow = float(ll.max()) < -745.0       # exp() of every value is 0 in float64
            if not underflow and c.progressive_ess > 0:
                stages = self._progressive(ll, R_z, t_z, cov)
                if stages > 1:
                    events.append(f"progressive:{stages}")
            elif not underflow:
                self.logw = _normalized(self.logw + ll)
        else:
            w = xp.exp(self.logw) * xp.exp(ll)
            s = float(w.sum())
            underflow = not (s > 0 and np.isfinite(s))
            if not underflow:
                with np.errstate(divide="ignore"):
                    self.logw = xp.log(w / s)
        if underflow:
            events.append("underflow")
            if c.on_underflow == "reinit":
                self.initialize(R_z, t_z, cov)
                events.append("reinit")
        elif c.augmented_mcl and self.w_slow > 0:
            # injected after this frame's estimate: the new particles must explain the next
            # measurement to survive, so a lone outlier does not pull the estimate
            p = min(c.max_injection, max(0.0, 1.0 - self.w_fast / self.w_slow))
            count = int(round(p * self.n))
            if count > 0:
                self._pending = (R_z, t_z, c.injection_cov_scale * cov, count)
                events.append(f"inject:{count}")
        w = self.weights
        return float(1.0 / (w * w).sum()), events

    def update_optimal(self, motion: MotionInput, R_z: np.ndarray, t_z: np.ndarray,
                       cov: np.ndarray | None = None) -> tuple[float, list[str]]:
        """Predict and update in one: draw every particle from its optimal (motion-and-
        measurement) Gaussian proposal and weight it by the predictive likelihood (see
        ``proposal``); falls back to :meth:`predict` + :meth:`update` for an outlier."""
        c = self.config
        S = self._measurement_cov(cov)
        Q = np.asarray(motion.cov, dtype=np.float64)
        Rb, tb = compose(self.R, self.t, motion.R, motion.t)
        QS = Q + S
        e, m2 = self.ops.residual_m2(Rb, tb, R_z, t_z, QS)
        if float(m2.min()) > c.recover_gate:
            self.predict(motion)
            self._predicted = (self.R, self.t, self.logw, None)
            n_eff, events = self.update(R_z, t_z, cov)
            return n_eff, ["proposal:prior"] + events
        ll, _ = self.ops.likelihood(c.likelihood, Rb, tb, R_z, t_z, QS, c.student_dof, m2=m2)
        K = np.linalg.solve(QS.T, Q.T).T                 # Q (Q + S)^-1
        P = Q - K @ Q
        L = np.linalg.cholesky(0.5 * (P + P.T) + 1e-15 * np.eye(6))
        d = e @ like_of(K.T, e) + self.ops.normal(self.rng, (self.n, 6)) @ like_of(L.T, e)
        self._predicted = (Rb, tb, self.logw, Q)
        self.R, self.t = self.ops.retract(Rb, tb, d)
        self.logw = _normalized(self.logw + ll)
        w = self.weights
        return float(1.0 / (w * w).sum()), []

    def _rotvec(self) -> np.ndarray:
        """``so3_log`` of the particle rotations, computed once per particle set."""
        if self._rv_of is not self.R:
            self._rv, self._rv_of = self.ops.so3_log(self.R), self.R
        return self._rv

    def _score(self, R_z, t_z, cov) -> np.ndarray:
        """The configured log-likelihood of every particle; keeps the particles' rotation
        vectors when it computes them (the estimate's eq. 7 needs them too)."""
        c = self.config
        omega = self._rotvec() if (c.likelihood == "paper-twist" and
                                   not self.ops.fuses_rotvec) else \
            (self._rv if self._rv_of is self.R else None)
        ll, rv = self.ops.likelihood(c.likelihood, self.R, self.t, R_z, t_z, cov,
                                     c.student_dof, omega=omega)
        if rv is not None:
            self._rv, self._rv_of = rv, self.R
        return ll

    def _progressive(self, ll: np.ndarray, R_z, t_z, cov) -> int:
        """Apply the log-likelihood in tempered stages (see ``progressive_ess``)."""
        c = self.config
        target = c.progressive_ess * self.n
        remaining = 1.0
        for stage in range(1, c.progressive_stages + 1):
            beta = remaining
            if stage < c.progressive_stages and _ess(self.logw + beta * ll) < target:
                lo, hi = 0.0, remaining
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if _ess(self.logw + mid * ll) >= target else (lo, mid)
                beta = max(lo, 1e-3 * remaining)
            self.logw = _normalized(self.logw + beta * ll)
            remaining -= beta
            if remaining <= 1e-9:
                return stage
            self.resample()
            ll = self._score(R_z, t_z, cov)
        return c.progressive_stages

    def estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(R, t, cov_chart, paper_mean, paper_cov)`` of the weighted particle set."""
        w = self.weights
        ops = self.ops
        pm, pc = ops.paper_mean_cov(self.R, self.t, w if self.config.weighted_mean else None,
                                    rotvec=self._rotvec())
        pm, pc = to_numpy(pm), to_numpy(pc)
        Rp, tp = ops.paper_mean_pose(pm)
        if self.config.estimator == "karcher":
            R, t, cov = ops.karcher_mean(self.R, self.t, w, init=(Rp, tp), iterations=10,
                                         tol=1e-10)
            R, t, cov = to_numpy(R), to_numpy(t), to_numpy(cov)
        else:
            R, t = Rp, tp
            cov = to_numpy(ops.sample_cov_in_chart(R, t, self.R, self.t, w))
        return R, t, cov, pm, pc

    def resample(self) -> None:
        """Draw N particles by the configured scheme; roughen when asked; weights reset."""
        idx = self.resampler(self.weights, self.n, self.rng)
        self.R, self.t = self.ops.take(self.R, self.t, idx)
        self.logw = full(self.n, -np.log(self.n), self._like)
        k = self.config.roughening
        if k > 0:
            # Gordon et al.: jitter of std K * (spread per tangent axis) * N^(-1/6), in the chart
            Rm, tm = self.R[0], self.t[0]
            xi = self.ops.local_coordinates(Rm, tm, self.R, self.t)
            spread = amax(xi, 0) - amin(xi, 0)
            jitter = self.ops.normal(self.rng, xi.shape) * (k * spread * self.n ** (-1 / 6))
            self.R, self.t = self.ops.retract(self.R, self.t, jitter)

    def _check_recovery(self, measurement, cov, motion: MotionInput | None) -> bool:
        """Count consecutive measurements outside the gate around the last estimate, predicted
        to this frame by the motion input (without it, a camera that moves more per frame than
        the estimate's and the measurement's uncertainty would trip the gate on every frame)."""
        c = self.config
        if c.recover_after <= 0 or self._last is None:
            return False
        R, t, P = self._last
        if motion is not None:
            R, t, P = compose_with_covariance(R, t, P, motion.R, motion.t, motion.cov)
        S = P + self._measurement_cov(cov)
        e = local_coordinates(R, t, *measurement)
        m2 = float(e @ np.linalg.solve(S, e))
        self._gated_out = self._gated_out + 1 if m2 > c.recover_gate else 0
        if self._gated_out >= c.recover_after:
            self._gated_out = 0
            return True
        return False

    def step(self, measurement: tuple[np.ndarray, np.ndarray] | None,
             motion: MotionInput | None, cov: np.ndarray | None = None) -> FilterEstimate:
        """One frame: predict (when there is motion), update (when there is a measurement),
        estimate, resample when due. The first call initializes around the measurement."""
        k = self._frame
        events: list[str] = []
        if measurement is not None:
            check_measurement(*measurement, frame=k)
        if cov is not None:
            check_covariance(cov, "measurement covariance", frame=k)
        if self.R is None:
            if measurement is None:
                raise InputError("the first frame needs a measurement to initialize", frame=k)
            self.initialize(*measurement, cov)
            started = True
        else:
            started = False
            if motion is None:
                events.append("no-motion")
        optimal = (self.config.proposal == "optimal" and not started and motion is not None
                   and measurement is not None)
        self._predicted = None
        if not started and motion is not None and not optimal:
            self.predict(motion)
            self._predicted = (self.R, self.t, self.logw, None)
        if measurement is not None and self._check_recovery(measurement, cov, motion):
            self.initialize(*measurement, cov)
            events.append("recover")
            optimal = False
            self._predicted = None
        if measurement is not None:
            n_eff, ev = (self.update_optimal(motion, *measurement, cov) if optimal else
                         self.update(*measurement, cov))
            events += ev
        else:
            events.append("no-measurement")
            w = self.weights
            n_eff = float(1.0 / (w * w).sum())
        R, t, cov_c, pm, pc = self.estimate()
        self._last = (R, t, cov_c)
        update = None
        if (self.report_updates and self._predicted is not None and measurement is not None and
                not {"underflow", "reinit"} & set(events)):
            update = self._update_prior(R, t, cov_c)
        resampled = n_eff < self.config.resample_threshold * self.n
        if resampled:
            self.resample()
        if self._pending is not None:
            self._inject_around(*self._pending)
            self._pending = None
        self._frame += 1
        return FilterEstimate(R, t, cov_c, pm, pc, n_eff, resampled, events, update)

    def _update_prior(self, R, t, P) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """This frame's update as an equivalent measurement (:func:`update_information`) from
        the predicted particles kept in ``_predicted``."""
        Rp, tp, logw, Q = self._predicted
        w = namespace(logw).exp(logw - logw.max())
        w = w / w.sum()
        xi = local_coordinates(R, t, Rp, tp)
        m = w @ xi
        d = xi - m
        C = to_numpy((d * w[:, None]).T @ d)
        if Q is not None:
            C = C + Q
        u = update_information(P, 0.5 * (C + C.T), to_numpy(m))
        if u is None:
            return None
        Rz, tz = retract(R, t, u[0])
        return Rz, tz, u[1]

    def run(self, measurements: Trajectory, motion: MotionSource,
            covs: Sequence[np.ndarray | None] | np.ndarray | None = None,
            valid: np.ndarray | None = None, progress: bool = False) -> FilterResult:
        """Filter a whole stream: :class:`FilterTracker` over every frame. ``valid[k] = False``
        marks a missing measurement (predict only); ``covs[k]`` a per-frame measurement
        covariance (gtsam chart)."""
        n = len(measurements)
        ests: list[FilterEstimate | None] = [None] * n
        motions: list[MotionInput | None] = [None] * n
        secs = np.zeros(n)
        starts = measurements.segment_starts()
        tracker = FilterTracker(self, motion)
        it = range(n)
        if progress:
            it = tqdm(it, desc="particle filter", unit="frame", leave=False, delay=1.0)
        for k in it:
            t0 = time.perf_counter()
            meas = None if (valid is not None and not valid[k]) else \
                (measurements.R[k], measurements.t[k])
            done = tracker.step(k, meas, None if covs is None else covs[k], bool(starts[k]))
            for f in done:
                ests[f.frame], motions[f.frame] = f.estimate, f.motion
            if done:
                secs[k] = time.perf_counter() - t0
        tracker.finish()
        full = [e for e in ests if e is not None]
        traj = Trajectory(measurements.timestamps, np.array([e.R for e in full]),
                          np.array([e.t for e in full]), measurements.names,
                          measurements.segments)
        return FilterResult(full, traj, motions, secs, self.report_updates)


@dataclass
class TrackedFrame:
    """One frame's filter output: its estimate and the motion input into it (None at a
    segment start and for frames before the segment's first measurement)."""

    frame: int
    estimate: FilterEstimate
    motion: MotionInput | None


class FilterTracker:
    """A :class:`ParticleFilter` over a stream, one frame at a time (the streaming form of
    :meth:`ParticleFilter.run`): a new segment re-initializes the filter around its first
    measurement; the motion source sees the filter's estimates of the segment so far (reset by
    a recovery or re-initialization: a jump is no motion); frames of a segment before its first
    measurement wait and then take that first estimate (event ``before-first-measurement``)."""

    def __init__(self, pf: ParticleFilter, motion: MotionSource) -> None:
        self.pf = pf
        self.motion = motion
        self.history: list[tuple[np.ndarray, np.ndarray]] = []
        self.waiting: list[int] = []
        self._seen = False

    def step(self, k: int, measurement: tuple[np.ndarray, np.ndarray] | None,
             cov: np.ndarray | None, new_segment: bool) -> list[TrackedFrame]:
        """Frame k (``measurement`` camera-to-world or None, ``cov`` gtsam chart or None);
        returns the frames whose estimate is known now, in frame order (none while waiting
        for a segment's first measurement)."""
        pf = self.pf
        if new_segment and self._seen:
            if self.waiting:
                raise InputError("a segment has no measurement at all", frame=self.waiting[0])
            pf.R = None
            pf._frame = k
            pf._last = None
            self.history = []
        self._seen = True
        mi = None if new_segment else self.motion.motion(k, self.history)
        if pf.R is None and measurement is None:          # nothing to start from yet
            self.waiting.append(k)
            pf._frame += 1
            return []
        e = pf.step(measurement, mi, cov)
        done = [TrackedFrame(j, FilterEstimate(e.R, e.t, e.cov, e.paper_mean, e.paper_cov,
                                               e.n_eff, False, ["before-first-measurement"]),
                             None) for j in self.waiting]
        self.waiting = []
        if "recover" in e.events or "reinit" in e.events:
            self.history = []          # the jump is no motion: restart the velocity estimate
        self.history.append((e.R, e.t))
        return done + [TrackedFrame(k, e, mi)]

    def finish(self) -> None:
        """Raise :class:`InputError` when the last segment never got a measurement."""
        if self.waiting:
            raise InputError("the stream's last segment has no measurement at all",
                             frame=self.waiting[0])


class ParticleFilterFrontend:
    """The particle filter as a pipeline frontend (``frontend_name = "pf"``): its
    configuration, and ``report_updates`` for a smoother fed with the filter's updates. The
    :class:`~hybridloc.app.localizer.Localizer` makes a fresh, seeded filter of it per run."""

    frontend_name = "pf"
    config_class = PFConfig

    def __init__(self, config: PFConfig | None = None, report_updates: bool = False) -> None:
        self.config = (config or PRESETS["default"]).validate()
        self.report_updates = report_updates
