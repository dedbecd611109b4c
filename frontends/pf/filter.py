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
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from hybridloc.defaults import FLOAT64_LOG_UNDERFLOW
from hybridloc.errors import ConfigError, InputError
from hybridloc.events import Event, EventKind, has
from hybridloc.frontends.pf.config import (
    ENGINES,
    MAX_PARTICLES,
    PRESETS,
    PFConfig,
    check_measurement,
    preset,
)
from hybridloc.frontends.pf.engines.ops import ops_for, resolve_engine
from hybridloc.frontends.pf.engines.torch_device import TorchRandom
from hybridloc.frontends.pf.motion import MotionInput, MotionSource
from hybridloc.frontends.pf.updates import update_information
from hybridloc.frontends.pf.weights import Weights
from hybridloc.io.trajectory import Trajectory
from hybridloc.lie.arrays import copy, like_of, namespace, to_numpy
from hybridloc.lie.geometry import (
    compose,
    compose_with_covariance,
    euler_zyx_to_matrix,
    local_coordinates,
    retract,
    to_pose3,
)
from hybridloc.lie.means import check_covariance

#: A frame's measurement: ``(R (3,3), t (3,))`` camera-to-world, or None.
Measurement = tuple[np.ndarray, np.ndarray] | None

#: The Karcher estimate stops once a step is below this (rad and m): the step just taken
#: leaves it within about the next step of the fixed point, and each step is about the
#: cloud's variance times the last (1e-5, 1e-9, 1e-13 at the filter's 0.01-scale clouds), so
#: 1e-8 ends one pass sooner than 1e-10 did, 1e-13 from the same mean.
KARCHER_TOL = 1e-8

__all__ = ["ENGINES", "MAX_PARTICLES", "PRESETS", "PFConfig", "preset", "FilterEstimate",
           "FilterResult", "ParticleFilter", "FilterTracker", "TrackedFrame",
           "ParticleFilterFrontend"]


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
    events: list[Event] = field(default_factory=list)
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

    def events(self) -> dict[int, list[Event]]:
        return {k: e.events for k, e in enumerate(self.estimates) if e.events}



def measurement_covariance(config: PFConfig, cov: np.ndarray | None = None) -> np.ndarray:
    """The covariance a filter of ``config`` weighs a measurement with, in gtsam's chart
    ``[rotation, translation]``: a per-frame ``cov`` plus ``measurement_cov_floor^2``, else the
    configured ``measurement_cov`` (the ``paper-twist`` likelihood's ``[v, omega]`` order
    reordered; it takes no per-frame covariance)."""
    if config.likelihood == "paper-twist":
        order = [3, 4, 5, 0, 1, 2]
        return config.cov_matrix()[np.ix_(order, order)]
    if cov is not None:
        f = config.measurement_cov_floor
        return cov + f * f * np.eye(6) if f > 0 else cov
    return config.cov_matrix()


class ParticleFilter:
    """SE(3) SIR particle filter. ``seed`` (or ``rng``, a ``numpy.random.Generator`` for the
    numpy engine) makes every run reproducible. ``report_updates``: fill
    ``FilterEstimate.update`` every frame (one more pass over the particles per step)."""

    def __init__(self, config: PFConfig | None = None, seed: int | None = 0,
                 rng: np.random.Generator | None = None, report_updates: bool = False) -> None:
        c = (config or PFConfig()).validate()
        if c.engine == "auto":
            c = replace(c, engine=resolve_engine(c.engine))
        self.config = c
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
        # the particle set: arrays of the engine (numpy or torch); R is None until initialized
        self.R: Any = None
        self.t: Any = None
        self.W: Weights = self.ops.weights.uniform(1, self._like)
        self.w_slow: float | None = None
        self.w_fast: float | None = None
        self._frame = 0
        self._rv_of: np.ndarray | None = None
        self._pending: tuple | None = None
        self._gated_out = 0
        self._last: tuple | None = None
        self._rv: np.ndarray | None = None
        self._predicted: tuple | None = None

    # ---------------------------------------------------------------- particle set
    @property
    def n(self) -> int:
        return self.config.n_particles

    @property
    def weights(self) -> np.ndarray:
        """Normalized weights, an array of the engine's kind (see :class:`Weights`)."""
        return self.W.w

    @property
    def logw(self) -> np.ndarray | None:
        """The particles' log-weights (None before initialization)."""
        return None if self.R is None else self.W.log

    def restart(self, frame: int) -> None:
        """Forget the particles and the last estimate: the next measurement (frame ``frame``,
        a new segment) initializes the filter again."""
        self.R = None
        self._frame = frame
        self._last = None

    def skip(self) -> None:
        """Count a frame the filter could not step (no particles and no measurement yet)."""
        self._frame += 1

    def set_particles(self, R: np.ndarray, t: np.ndarray, logw: np.ndarray | None = None
                      ) -> None:
        """Replace the particle set: ``R (N,3,3)``, ``t (N,3)`` camera-to-world, log-weights
        ``(N,)`` (uniform when None), arrays of the filter's engine; N must be the
        configured ``n_particles``."""
        if len(R) != self.n or len(t) != self.n or (logw is not None and len(logw) != self.n):
            raise ConfigError(f"set_particles: {len(R)} poses for a filter of {self.n} particles")
        self.R, self.t = R, t
        self.W = (self.ops.weights.uniform(self.n, self._like) if logw is None
                  else self.ops.weights(logw))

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
            self.W = self.ops.weights.uniform(self.n, like)
            return
        a = np.radians(c.init_rotation_deg)
        rpy = self.rng.uniform(-a, a, size=(self.n, 3))
        dt = self.rng.uniform(-c.init_translation, c.init_translation, size=(self.n, 3))
        self.R = like_of(R0, like) @ euler_zyx_to_matrix(rpy)
        self.t = like_of(t0, like) + dt
        self.W = self.ops.weights.uniform(self.n, like)

    def _inject_around(self, R_z, t_z, cov, count: int) -> None:
        """Replace ``count`` random particles by draws ``z Exp(xi)``, ``xi ~ N(0, cov)``
        (augmented MCL); the weights become uniform."""
        idx = self.rng.choice(self.n, size=count, replace=False)
        xi = self.rng.normal(size=(count, 6)) @ like_of(np.linalg.cholesky(cov).T, self._like)
        R, t = copy(self.R), copy(self.t)            # new arrays: the cached so3_log is stale
        R[idx], t[idx] = retract(R_z, t_z, xi)
        self.R, self.t = R, t
        self.W = self.ops.weights.uniform(self.n, self._like)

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

    def measurement_cov(self, cov: np.ndarray | None = None) -> np.ndarray:
        """:func:`measurement_covariance` of this filter's configuration."""
        return measurement_covariance(self.config, cov)

    def _measurement_cov(self, cov: np.ndarray | None) -> np.ndarray:
        """The likelihood's covariance (the paper's ``[v, omega]`` order for ``paper-twist``)."""
        if self.config.likelihood == "paper-twist":
            return self.config.cov_matrix()
        return measurement_covariance(self.config, cov)

    def update(self, R_z: np.ndarray, t_z: np.ndarray, cov: np.ndarray | None = None
               ) -> tuple[float, list[Event]]:
        """Weight the particles by the measurement ``(R_z, t_z)``; returns ``(n_eff, events)``."""
        c = self.config
        events: list[Event] = []
        cov = self._measurement_cov(cov)
        ll = self._score(R_z, t_z, cov)
        xp = namespace(ll)
        if c.augmented_mcl:
            w_avg = float(xp.exp(ll).mean())
            slow = w_avg if self.w_slow is None else self.w_slow
            fast = w_avg if self.w_fast is None else self.w_fast
            self.w_slow = slow + c.alpha_slow * (w_avg - slow)
            self.w_fast = fast + c.alpha_fast * (w_avg - fast)
        if c.log_weights:
            underflow = float(ll.max()) < FLOAT64_LOG_UNDERFLOW    # exp() of each is 0
            if not underflow and c.progressive_ess > 0:
                stages = self._progressive(ll, R_z, t_z, cov)
                if stages > 1:
                    events.append(Event(EventKind.PROGRESSIVE, stages))
            elif not underflow:
                self.W = self.W.times(ll)
        else:
            linear = self.W.times_linear(ll)
            underflow = linear is None
            if linear is not None:
                self.W = linear
        if underflow:
            events.append(Event(EventKind.UNDERFLOW))
            if c.on_underflow == "reinit":
                self.initialize(R_z, t_z, cov)
                events.append(Event(EventKind.REINIT))
        elif c.augmented_mcl and self.w_slow and self.w_fast is not None and self.w_slow > 0:
            # injected after this frame's estimate: the new particles must explain the next
            # measurement to survive, so a lone outlier does not pull the estimate
            p = min(c.max_injection, max(0.0, 1.0 - self.w_fast / self.w_slow))
            count = int(round(p * self.n))
            if count > 0:
                self._pending = (R_z, t_z, c.injection_cov_scale * cov, count)
                events.append(Event(EventKind.INJECT, count))
        return self.W.n_eff, events

    def update_optimal(self, motion: MotionInput, R_z: np.ndarray, t_z: np.ndarray,
                       cov: np.ndarray | None = None) -> tuple[float, list[Event]]:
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
            self._predicted = (self.R, self.t, self.W, None)
            n_eff, events = self.update(R_z, t_z, cov)
            return n_eff, [Event(EventKind.PRIOR_PROPOSAL)] + events
        ll, _ = self.ops.likelihood(c.likelihood, Rb, tb, R_z, t_z, QS, c.student_dof, m2=m2)
        K = np.linalg.solve(QS.T, Q.T).T                 # Q (Q + S)^-1
        P = Q - K @ Q
        L = np.linalg.cholesky(0.5 * (P + P.T) + 1e-15 * np.eye(6))
        d = e @ like_of(K.T, e) + self.ops.normal(self.rng, (self.n, 6)) @ like_of(L.T, e)
        self._predicted = (Rb, tb, self.W, Q)
        self.R, self.t = self.ops.retract(Rb, tb, d)
        self.W = self.W.times(ll)
        return self.W.n_eff, []

    def _rotvec(self) -> Any:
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
            if stage < c.progressive_stages and self.W.ess_of(ll, beta) < target:
                lo, hi = 0.0, remaining
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if self.W.ess_of(ll, mid) >= target else (lo, mid)
                beta = max(lo, 1e-3 * remaining)
            self.W = self.W.times(ll, beta)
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
                                         tol=KARCHER_TOL, last_pass_cov=True)
            R, t, cov = to_numpy(R), to_numpy(t), to_numpy(cov)
        else:
            R, t = Rp, tp
            cov = to_numpy(ops.sample_cov_in_chart(R, t, self.R, self.t, w))
        return R, t, cov, pm, pc

    def resample(self) -> None:
        """Draw N particles by the configured scheme; roughen when asked; weights reset."""
        idx = self.resampler(self.weights, self.n, self.rng)
        k = self.config.roughening
        if k > 0:
            # Gordon et al.: jitter of std K * (spread per tangent axis) * N^(-1/6), in the chart
            self.R, self.t = self.ops.take_roughened(self.R, self.t, idx, k, self.rng)
        else:
            self.R, self.t = self.ops.take(self.R, self.t, idx)
        self.W = self.ops.weights.uniform(self.n, self._like)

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
        """One frame (Algorithm 1): predict (when there is motion), correct (when there is a
        measurement), estimate, resample when due. The first call initializes around the
        measurement. ``measurement``: ``(R, t)`` camera-to-world; ``cov``: its 6x6 covariance
        in gtsam's chart (None: the configured noise)."""
        k = self._frame
        self._check_inputs(measurement, cov, k)
        events: list[Event] = []
        started = self._start(measurement, cov, k)
        if not started and motion is None:
            events.append(Event(EventKind.NO_MOTION))
        optimal = (self.config.proposal == "optimal" and not started and motion is not None
                   and measurement is not None)
        self._predicted = None
        if not started and motion is not None and not optimal:
            self.predict(motion)
            self._predicted = (self.R, self.t, self.W, None)
        if measurement is not None and self._check_recovery(measurement, cov, motion):
            self._recover(measurement, cov, events)
            optimal = False
        n_eff = self._correct(measurement, cov, motion, optimal, events)
        estimate = self._estimate_frame(measurement, n_eff, events)
        self._frame += 1
        return estimate

    def _check_inputs(self, measurement: Measurement, cov: np.ndarray | None, k: int) -> None:
        if measurement is not None:
            check_measurement(*measurement, frame=k)
        if cov is not None:
            check_covariance(cov, "measurement covariance", frame=k)

    def _start(self, measurement: Measurement, cov: np.ndarray | None, k: int) -> bool:
        """Initialize around the measurement on the first frame; whether it did."""
        if self.R is not None:
            return False
        if measurement is None:
            raise InputError("the first frame needs a measurement to initialize", frame=k)
        self.initialize(*measurement, cov)
        return True

    def _recover(self, measurement: tuple[np.ndarray, np.ndarray], cov: np.ndarray | None,
                 events: list[Event]) -> None:
        """Recovery: re-initialize around a measurement the filter kept gating out."""
        self.initialize(*measurement, cov)
        events.append(Event(EventKind.RECOVER))
        self._predicted = None

    def _correct(self, measurement: Measurement, cov: np.ndarray | None,
                 motion: MotionInput | None, optimal: bool, events: list[Event]) -> float:
        """The measurement update (the optimal proposal's, or the likelihood's); n_eff after."""
        if measurement is None:
            events.append(Event(EventKind.NO_MEASUREMENT))
            return self.W.n_eff
        if optimal and motion is not None:
            n_eff, ev = self.update_optimal(motion, *measurement, cov)
        else:
            n_eff, ev = self.update(*measurement, cov)
        events += ev
        return n_eff

    def _estimate_frame(self, measurement: Measurement, n_eff: float, events: list[Event]
                        ) -> FilterEstimate:
        """Estimate (and the update as a prior when asked), then resample when due and add
        the particles augmented MCL injects."""
        R, t, cov_c, pm, pc = self.estimate()
        self._last = (R, t, cov_c)
        update = None
        if (self.report_updates and self._predicted is not None and measurement is not None and
                not has(events, EventKind.UNDERFLOW, EventKind.REINIT)):
            update = self._update_prior(R, t, cov_c)
        resampled = n_eff < self.config.resample_threshold * self.n
        if resampled:
            self.resample()
        if self._pending is not None:
            self._inject_around(*self._pending)
            self._pending = None
        return FilterEstimate(R, t, cov_c, pm, pc, n_eff, resampled, events, update)

    def _update_prior(self, R, t, P) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """This frame's update as an equivalent measurement (:func:`update_information`) from
        the predicted particles kept in ``_predicted``."""
        assert self._predicted is not None
        Rp, tp, W, Q = self._predicted
        w = W.w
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
            done = tracker.step(k, meas, None if covs is None else covs[k], bool(starts[k]),
                                float(measurements.timestamps[k]))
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
        self.stamps: list[float] = []       # the history's frame times (NaN: not known)
        self._timed = True                  # whether every one of them is known
        self.waiting: list[int] = []
        self._seen = False

    def step(self, k: int, measurement: tuple[np.ndarray, np.ndarray] | None,
             cov: np.ndarray | None, new_segment: bool, stamp: float | None = None
             ) -> list[TrackedFrame]:
        """Frame k (``measurement`` camera-to-world or None, ``cov`` gtsam chart or None,
        ``stamp`` its time in seconds or None); returns the frames whose estimate is known now,
        in frame order (none while waiting for a segment's first measurement). The motion
        source gets the history's times where every frame of it had one."""
        pf = self.pf
        if new_segment and self._seen:
            if self.waiting:
                raise InputError("a segment has no measurement at all", frame=self.waiting[0])
            pf.restart(k)
            self.history, self.stamps, self._timed = [], [], True
        self._seen = True
        ts = np.nan if stamp is None else float(stamp)
        self.stamps.append(ts)              # the history's times, then frame k's
        self._timed = self._timed and bool(np.isfinite(ts))
        mi = None if new_segment else self.motion.motion(
            k, self.history, self.stamps if self._timed else [])
        if pf.R is None and measurement is None:          # nothing to start from yet
            self.waiting.append(k)
            pf.skip()
            self.stamps, self._timed = [], True             # (no history before the first)
            return []
        e = pf.step(measurement, mi, cov)
        done = [TrackedFrame(j, FilterEstimate(e.R, e.t, e.cov, e.paper_mean, e.paper_cov,
                                               e.n_eff, False,
                                               [Event(EventKind.BEFORE_FIRST)]),
                             None) for j in self.waiting]
        self.waiting = []
        if has(e.events, EventKind.RECOVER, EventKind.REINIT):
            # the jump is no motion: restart the velocity estimate
            self.history, self.stamps, self._timed = [], [ts], bool(np.isfinite(ts))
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
