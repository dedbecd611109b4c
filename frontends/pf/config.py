"""The particle filter's configuration: :class:`PFConfig` (every option, validated), the named
presets (``paper``, ``default``, ``cnn``) and the check of a measurement pose."""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Literal

import numpy as np

from hybridloc.defaults import CHI2_6DOF_999
from hybridloc.errors import ConfigError, InputError
from hybridloc.frontends.pf.engines.ops import ops_for
from hybridloc.frontends.pf.engines.torch_device import torch_device
from hybridloc.frontends.pf.likelihood import LIKELIHOODS
from hybridloc.frontends.pf.motion import NoiseReading
from hybridloc.frontends.pf.resampling import RESAMPLERS
from hybridloc.io.trajectory import ORTHONORMAL_TOL
from hybridloc.lie.means import check_covariance

MAX_PARTICLES = 10 ** 7
#: The particle filter's array engines (PFConfig.engine); ``auto`` is numba where it is
#: installed, else numpy (:func:`resolve_engine`).
ENGINES = ("auto", "numpy", "numba", "torch")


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
    smoothers): ``auto`` (the default: ``numba`` where numba is installed, else ``numpy``),
    ``numpy`` (float64, CPU), ``numba`` (numpy float64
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
    recover_gate: float = CHI2_6DOF_999
    progressive_ess: float = 0.0
    progressive_stages: int = 4
    proposal: Literal["prior", "optimal"] = "prior"
    engine: Literal["auto", "numpy", "numba", "torch"] = "auto"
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
            raise ConfigError(f"engine must be one of {', '.join(ENGINES)}, got "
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
