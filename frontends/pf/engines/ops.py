"""The particle filter's hot operations, one set per array engine.

:class:`ArrayOps` (numpy and torch) is the array code of :mod:`hybridloc.lie.geometry`,
:mod:`hybridloc.lie.means`, :mod:`.motion` and :mod:`.likelihood`. :class:`NumbaOps` (engine
``numba``) does the same on numpy float64 arrays with the fused kernels of
:mod:`.numba_kernels`: each is one parallel pass over the particles instead of tens of array
passes. Both draw their random numbers from the filter's generator in the same order and the
same amounts (numba's ``Generator.standard_normal`` is numpy's ziggurat on the same bit
generator), so a seeded numba run equals the numpy run to rounding (tested).

Every method keeps the signature of the function it replaces; conventions are those of
:mod:`hybridloc.lie.geometry` (camera-to-world poses, ``[omega, v]`` body chart).
"""
from __future__ import annotations

import importlib
import importlib.util
import logging
import sys
import threading
from functools import cached_property

import numpy as np

from hybridloc.errors import ConfigError
from hybridloc.frontends.pf.likelihood import LIKELIHOODS, mahalanobis2, whitening
from hybridloc.frontends.pf.motion import apply_body_motion, apply_paper_motion, paper_noise_std
from hybridloc.frontends.pf.resampling import RESAMPLERS, systematic
from hybridloc.frontends.pf.weights import Weights
from hybridloc.lie.arrays import amax, amin
from hybridloc.lie.geometry import local_coordinates, retract, so3_log
from hybridloc.lie.means import karcher_mean, paper_mean_cov, paper_mean_pose, sample_cov_in_chart

log = logging.getLogger("hybridloc")


class ArrayOps:
    """numpy or torch arrays: the library's vectorized functions as they are."""

    fuses_rotvec = False         # the filter hands the paper-twist likelihood its rotvecs
    weights = Weights
    apply_paper_motion = staticmethod(apply_paper_motion)
    apply_body_motion = staticmethod(apply_body_motion)
    local_coordinates = staticmethod(local_coordinates)
    retract = staticmethod(retract)
    so3_log = staticmethod(so3_log)
    paper_mean_cov = staticmethod(paper_mean_cov)
    paper_mean_pose = staticmethod(paper_mean_pose)
    karcher_mean = staticmethod(karcher_mean)
    sample_cov_in_chart = staticmethod(sample_cov_in_chart)

    @staticmethod
    def normal(rng, shape: tuple[int, ...]):
        return rng.normal(size=shape)

    @staticmethod
    def likelihood(name: str, R, t, R_z, t_z, cov, dof: float, omega=None, m2=None):
        """``(log-likelihood (N,), rotvec or None)``: the rotation vectors of the particles when
        the likelihood computed them on the way (``paper-twist`` on the fused engine)."""
        return LIKELIHOODS[name](R, t, R_z, t_z, cov, dof=dof, omega=omega, m2=m2), None

    @staticmethod
    def residual_m2(R, t, R_z, t_z, cov):
        """``e_i = Log(x_i^-1 z)`` (N, 6) and ``e_i^T cov^-1 e_i`` (N,)."""
        e = local_coordinates(R, t, R_z, t_z)
        return e, mahalanobis2(e, cov)

    @staticmethod
    def resampler(name: str):
        return RESAMPLERS[name]

    @staticmethod
    def take(R, t, idx):
        """The particles at ``idx``."""
        return R[idx], t[idx]

    @staticmethod
    def roughen(R, t, k: float, rng):
        """Gordon et al.'s roughening: each particle moved by ``Exp(xi)``, ``xi`` normal with
        std ``k * (range per tangent axis) * N^(-1/6)``, the range of ``Log(x_0^-1 x_i)``."""
        n = len(t)
        xi = local_coordinates(R[0], t[0], R, t)
        spread = amax(xi, 0) - amin(xi, 0)
        jitter = ArrayOps.normal(rng, xi.shape) * (k * spread * n ** (-1 / 6))
        return retract(R, t, jitter)

    @classmethod
    def take_roughened(cls, R, t, idx, k: float, rng):
        """:meth:`roughen` of the particles at ``idx`` (resampling with roughening)."""
        Rs, ts = cls.take(R, t, idx)
        return cls.roughen(Rs, ts, k, rng)


def _kernels():
    try:
        kernels = importlib.import_module(".numba_kernels", __package__)
    except ImportError as e:
        raise ConfigError("engine 'numba' needs numba: pip install 'hybridloc[fast]' "
                          f"(or pip install numba) ({e})") from None
    return kernels


def _c(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def _normalized(n: int, weights) -> np.ndarray:
    """Weights summing to one (equal when None), contiguous float64."""
    return np.full(n, 1.0 / n) if weights is None else _c(weights / weights.sum())


class NumbaWeights(Weights):
    """:class:`Weights` on numpy float64 arrays with a fused kernel: a reweighting gives the
    new log-weights, the normalized weights and ``n_eff`` in one parallel kernel (one ``exp``
    per particle, against numpy's three or four passes of transcendentals); the normalized
    weights of any other set are the same kernel's with ``beta = 0``. The same formulas, sums
    in fixed chunks: equal to numpy to rounding. Below :data:`~.numba_kernels.PARALLEL_MIN`
    particles the serial kernel."""

    @cached_property
    def w(self) -> np.ndarray:
        n = len(self.log)
        W = self._reweighed(np.zeros(n), 0.0, False)        # exp(log - max) / sum
        if W is None:                                       # no finite weight: numpy's NaNs
            return super().w
        self.__dict__["n_eff"] = W.n_eff
        return W.w

    def _reweighed(self, ll, beta: float, linear: bool) -> "NumbaWeights | None":
        log = _c(self.log)
        n = len(log)
        out_log, out_w = np.empty(n), np.empty(n)
        s, s2 = _kernels().reweigh_k(n, log, _c(ll), float(beta), linear, out_log, out_w)
        if not (s > 0 and np.isfinite(s)):
            return None
        W = NumbaWeights(out_log)
        W.__dict__["w"], W.__dict__["n_eff"] = out_w, float(1.0 / s2)
        return W

    def times(self, ll, beta: float = 1.0) -> "NumbaWeights":
        W = self._reweighed(ll, beta, False)
        return super().times(ll, beta) if W is None else W     # an infinite ll: numpy's answer

    def times_linear(self, ll) -> "NumbaWeights | None":
        return self._reweighed(ll, 1.0, True)

    def ess_of(self, ll, beta: float) -> float:
        W = self._reweighed(ll, beta, False)
        return super().ess_of(ll, beta) if W is None else W.n_eff


class BufferPool:
    """Large float64 arrays handed out again once nothing else refers to them.

    A fresh array of more than the allocator's mmap threshold (32 MB in glibc: 10^6 particles'
    rotations are 72 MB) is new memory every time, and touching it first costs more than the
    kernel that fills it. An array is reused only when its reference count shows that only the
    pool holds it, so a buffer the filter (or a caller) still keeps is never overwritten."""

    MIN_BYTES = 1 << 20

    def __init__(self, per_shape: int = 8) -> None:
        self.per_shape = per_shape
        self.free: dict[tuple[int, ...], list[np.ndarray]] = {}

    def empty(self, shape: tuple[int, ...]) -> np.ndarray:
        if 8 * int(np.prod(shape)) < self.MIN_BYTES:
            return np.empty(shape)
        held = self.free.setdefault(shape, [])
        for a in held:
            if sys.getrefcount(a) == 3:           # the list, this loop's name, the call
                return a
        a = np.empty(shape)
        if len(held) < self.per_shape:
            held.append(a)
        return a


class NumbaOps:
    """numpy float64 arrays, fused numba kernels (see :mod:`.numba_kernels`)."""

    fuses_rotvec = True          # the paper-twist kernel computes the rotvecs on the way
    weights = NumbaWeights

    def __init__(self) -> None:
        self.k = _kernels()
        self.pool = BufferPool()
        self.empty = self.pool.empty
        self.warm_up()

    def warm_up(self) -> None:
        """Compile or load every kernel now, announcing a compilation (the first run after
        installing or upgrading: about a minute on 2 cores; numba caches the machine code on disk,
        so later processes load it in well under a second, silently)."""
        announce = threading.Timer(1.0, log.info, (
            "particle filter engine numba: compiling its kernels (once after installing or "
            "upgrading, about a minute on 2 cores; cached for later runs) ...",))
        announce.daemon = True
        announce.start()
        try:
            seconds, compiled, loaded = self.k.warm_up()
        finally:
            announce.cancel()
        if compiled:
            log.info("particle filter engine numba: compiled %d kernels in %.1f s (%d loaded "
                     "from the cache)", compiled, seconds, loaded)

    # random numbers: numpy's stream, filled by numba (faster than numpy's own loop)
    def normal(self, rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
        out = self.empty(shape)
        self.k.standard_normal_fill(rng, out.reshape(-1))
        return out

    def apply_paper_motion(self, R, t, paper, rng, fraction=0.05, reading="std"):
        n = len(t)
        s = paper_noise_std(paper, fraction, reading)
        noise = self.normal(rng, (n, 6))
        Ro, to = self.empty((n, 3, 3)), self.empty((n, 3))
        self.k.paper_motion_k(n, R, t, _c(paper), s, noise, Ro, to)
        return Ro, to

    def apply_body_motion(self, R, t, U_R, U_t, cov, rng):
        n = len(t)
        noise = self.normal(rng, (n, 6))
        LT = _c(np.linalg.cholesky(cov).T)
        Ro, to = self.empty((n, 3, 3)), self.empty((n, 3))
        self.k.body_motion_k(n, R, t, _c(U_R), _c(U_t), LT, noise, Ro, to)
        return Ro, to

    def local_coordinates(self, Ra, ta, Rb, tb):
        """``Log(a^-1 b_i)`` for one pose a and N poses b (the filter's only use)."""
        Ra, ta = np.asarray(Ra), np.asarray(ta)
        if Ra.ndim != 2 or np.ndim(Rb) != 3:
            return local_coordinates(Ra, ta, Rb, tb)
        out = self.empty((len(tb), 6))
        self.k.local_rows_k(len(tb), _c(Ra), _c(ta), Rb, tb, out)
        return out

    def retract(self, R, t, xi):
        if np.ndim(R) != 3 or np.ndim(xi) != 2:
            return retract(R, t, xi)
        n = len(t)
        Ro, to = self.empty((n, 3, 3)), self.empty((n, 3))
        self.k.retract_rows_k(n, R, t, _c(xi), Ro, to)
        return Ro, to

    def so3_log(self, R):
        if np.ndim(R) != 3:
            return so3_log(R)
        out = self.empty((len(R), 3))
        self.k.so3_log_rows_k(len(R), R, out)
        return out

    def likelihood(self, name, R, t, R_z, t_z, cov, dof, omega=None, m2=None):
        n = len(t)
        if name == "paper-twist" and omega is None:
            xz = np.empty((1, 6))
            self.k.se3_log_rows_k(1, _c(R_z)[None], _c(t_z)[None], xz)
            twz = np.concatenate([xz[0, 3:], xz[0, :3]])          # the paper's [v, omega]
            rv, m2 = self.empty((n, 3)), np.empty(n)
            self.k.paper_twist_m2_k(n, R, t, twz, _c(whitening(cov)), rv, m2)
            return -0.5 * m2, rv
        if name != "paper-twist" and m2 is None:
            m2 = np.empty(n)
            self.k.relative_m2_k(n, R, t, _c(R_z), _c(t_z), _c(whitening(cov)), m2)
        if name == "student-t":
            ll = np.empty(n)
            self.k.student_t_ll_k(n, _c(m2), float(dof), ll)
            return ll, None
        return LIKELIHOODS[name](R, t, R_z, t_z, cov, dof=dof, omega=omega, m2=m2), None

    def residual_m2(self, R, t, R_z, t_z, cov):
        n = len(t)
        e, m2 = self.empty((n, 6)), np.empty(n)
        self.k.relative_residual_k(n, R, t, _c(R_z), _c(t_z), _c(whitening(cov)), e, m2)
        return e, m2

    def paper_mean_cov(self, R, t, weights=None, rotvec=None):
        n = len(t)
        rv = self.so3_log(R) if rotvec is None else rotvec
        w = _normalized(n, weights)
        mean, cov = np.empty(6), np.empty((6, 6))
        self.k.paper_moments_k(n, t, rv, w, mean, cov)
        return mean, cov

    def paper_mean_pose(self, mean):
        R = np.empty((1, 3, 3))
        self.k.so3_exp_rows_k(1, _c(mean[3:])[None], R)
        return R[0], np.array(mean[:3], dtype=np.float64)

    def _moments(self, Rm, tm, R, t, w):
        """First and second moments of ``Log(m^-1 x_i)`` under normalized weights ``w``."""
        m1, m2 = np.empty(6), np.zeros((6, 6))
        self.k.chart_moments_k(len(t), _c(Rm), _c(tm), R, t, w, m1, m2, True)
        return m1, m2

    def karcher_mean(self, R, t, weights=None, init=None, iterations=20, tol=1e-12,
                     last_pass_cov: bool = False):
        """:func:`hybridloc.lie.means.karcher_mean`, one fused pass per iteration; the second
        moments only in the pass at the final mean (the step that led there is known before
        the pass: below ``tol``, or the last iteration). ``last_pass_cov``: every pass also sums
        the second moments, and where its step is below ``tol`` they are the covariance (about
        the iterate that step starts from, as the reference does), without a pass at the
        returned mean."""
        n = len(t)
        w = _normalized(n, weights)
        if init is None:
            k = int(np.argmax(w))
            Rm, tm = R[k], t[k]
        else:
            Rm, tm = init
        def one_pass(Rm, tm):
            """The step from ``(Rm, tm)``, and its second moments with ``last_pass_cov``."""
            if last_pass_cov:
                return self._moments(Rm, tm, R, t, w)
            return self._mean(Rm, tm, R, t, w), None

        if iterations > 0:
            step, m2 = one_pass(Rm, tm)
            for it in range(iterations):
                Rm, tm = retract(Rm, tm, step)
                converged = float(step @ step) < tol * tol
                if converged and m2 is not None:
                    return Rm, tm, m2
                if converged or it == iterations - 1:
                    break
                step, m2 = one_pass(Rm, tm)
        return Rm, tm, self._moments(Rm, tm, R, t, w)[1]

    def _mean(self, Rm, tm, R, t, w):
        """The first moment of ``Log(m^-1 x_i)`` (a Karcher step)."""
        m1 = np.empty(6)
        self.k.chart_moments_k(len(t), _c(Rm), _c(tm), R, t, w, m1, np.zeros((6, 6)), False)
        return m1

    def take_roughened(self, R, t, idx, k: float, rng):
        """:meth:`ArrayOps.take_roughened` in two fused passes: the spread over the particles
        that ``idx`` picks, each once (after resampling about half are repeats), and the copy
        with its scaled jitter. The same numbers: the spread is a minimum and a maximum."""
        n = len(idx)
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        lo, hi = np.empty(6), np.empty(6)
        i0 = int(idx[0])
        self.k.local_range_at_k(n, _c(R[i0]), _c(t[i0]), R, t, idx, np.empty(n, dtype=np.int64),
                                lo, hi)
        noise = self.normal(rng, (n, 6))
        Ro, to = self.empty((n, 3, 3)), self.empty((n, 3))
        self.k.retract_scaled_at_k(n, R, t, idx, noise, _c(k * (hi - lo) * n ** (-1 / 6)), Ro,
                                   to)
        return Ro, to

    def sample_cov_in_chart(self, R_mu, t_mu, R, t, weights=None):
        n = len(t)
        w = _normalized(n, weights)
        return self._moments(R_mu, t_mu, R, t, w)[1]

    def take(self, R, t, idx):
        n = len(idx)
        Ro, to = self.empty((n, 3, 3)), self.empty((n, 3))
        self.k.gather_k(n, R, t, np.ascontiguousarray(idx, dtype=np.int64), Ro, to)
        return Ro, to

    def resampler(self, name: str):
        return self.systematic if RESAMPLERS[name] is systematic else RESAMPLERS[name]

    def systematic(self, weights, n: int, rng):
        """:func:`.resampling.systematic` (the same draw, the same indices) by one merge pass
        that sums the weights as it goes."""
        out = np.empty(n, dtype=np.int64)
        self.k.systematic_indices(_c(weights), rng.random(), out)
        return out


_NUMBA: NumbaOps | None = None


def numba_installed() -> bool:
    """Whether numba can be imported (the ``fast`` extra)."""
    return importlib.util.find_spec("numba") is not None


def resolve_engine(engine: str) -> str:
    """The engine that runs: ``auto`` is ``numba`` where numba is installed (the same numbers
    as numpy, to rounding, several times faster), else ``numpy``; any other name as it is."""
    if engine != "auto":
        return engine
    return "numba" if numba_installed() else "numpy"


def ops_for(engine: str):
    """The operations of an engine name (``auto``, ``numpy``, ``torch`` or ``numba``)."""
    global _NUMBA
    engine = resolve_engine(engine)
    if engine != "numba":
        return ArrayOps
    if _NUMBA is None:
        _NUMBA = NumbaOps()
    return _NUMBA
