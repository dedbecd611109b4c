"""Fused per-particle kernels (numba) for the particle filter's ``numba`` engine.

The numpy engine runs a filter step as about two hundred array passes over the particles; each
kernel here is one pass that does a whole stage per particle (the motion model, the measurement
residual and its Mahalanobis norm, the moments of an estimate), in parallel over particles.
The formulas are those of :mod:`hybridloc.lie.geometry` and :mod:`hybridloc.lie.means`, written
for one pose at a time (the same branches: Taylor series below 1e-3 rad, the axis from the symmetric
part above ``cos < -0.9``), so a kernel equals its numpy counterpart to rounding (tested).

Conventions are the project's: poses ``(R (N,3,3), t (N,3))`` camera-to-world, tangent vectors
``[omega, v]`` in the body frame (gtsam's chart); the paper's twist ``[v, omega]`` only where
named. Arrays are numpy float64, C-contiguous. Random numbers are drawn by the caller (the
filter's numpy Generator), so the numba and numpy engines consume one random stream alike.

Reductions are summed in a fixed number of chunks (:data:`CHUNKS`), so a result does not depend
on the number of threads. Below :data:`PARALLEL_MIN` particles the serial compilation runs (a
parallel region costs tens of microseconds to start).
"""
from __future__ import annotations

import math
import time
import types

import numpy as np
from numba import njit, prange

from hybridloc.lie.geometry import NEAR_PI_COS, SMALL_ANGLE

SMALL = SMALL_ANGLE     # the series branches of hybridloc.lie.geometry, the same thresholds
CHUNKS = 32
PARALLEL_MIN = 4096

_jit = dict(cache=True, nogil=True, error_model="numpy")


# ------------------------------------------------------------------ one pose at a time
# Scalars in, tuples out: numba keeps them in registers (small arrays per particle would not).

@njit(inline="always", **_jit)
def _coeffs(theta):
    """sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3 (geometry._angle_coeffs)."""
    t2 = theta * theta
    if theta < SMALL:
        return (1 - t2 / 6 + t2 * t2 / 120, 0.5 - t2 / 24 + t2 * t2 / 720,
                1 / 6 - t2 / 120 + t2 * t2 / 5040)
    s = math.sin(theta)
    return s / theta, (1 - math.cos(theta)) / (theta * theta), (theta - s) / (theta * t2)


@njit(inline="always", **_jit)
def _exp(w0, w1, w2):
    """so3_exp: the 9 entries of the rotation, row major."""
    theta = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    a, b, _ = _coeffs(theta)
    c = math.cos(theta)
    bxy, bxz, byz = b * w0 * w1, b * w0 * w2, b * w1 * w2
    return (c + b * w0 * w0, bxy - a * w2, bxz + a * w1,
            bxy + a * w2, c + b * w1 * w1, byz - a * w0,
            bxz - a * w1, byz + a * w0, c + b * w2 * w2)


@njit(inline="always", **_jit)
def _log_sc(m00, m01, m02, m10, m11, m12, m20, m21, m22):
    """so3_log of a rotation given row major: the rotation vector and ``sin, cos`` of its
    angle (so that the left Jacobian needs no more trigonometry)."""
    s0 = 0.5 * (m21 - m12)
    s1 = 0.5 * (m02 - m20)
    s2 = 0.5 * (m10 - m01)
    cos = min(max((m00 + m11 + m22 - 1) / 2, -1.0), 1.0)
    sin = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    theta = math.atan2(sin, cos)
    r = math.sqrt(sin * sin + cos * cos)
    st, ct = sin / r, cos / r
    if cos >= NEAR_PI_COS:
        if theta < SMALL:
            t2 = theta * theta
            ratio = 1 + t2 / 6 + 7 * t2 * t2 / 360
        else:
            ratio = theta / max(sin, 1e-300)
        return ratio * s0, ratio * s1, ratio * s2, st, ct
    # near pi: the axis from the symmetric part's largest diagonal column, sign from the skew
    d0, d1, d2 = m00 - cos, m11 - cos, m22 - cos
    if d0 >= d1 and d0 >= d2:
        a0, a1, a2, dk = d0, 0.5 * (m10 + m01), 0.5 * (m20 + m02), d0
    elif d1 >= d2:
        a0, a1, a2, dk = 0.5 * (m01 + m10), d1, 0.5 * (m21 + m12), d1
    else:
        a0, a1, a2, dk = 0.5 * (m02 + m20), 0.5 * (m12 + m21), d2, d2
    scale = theta / math.sqrt((1 - cos) * dk)
    if a0 * s0 + a1 * s1 + a2 * s2 < 0:
        scale = -scale
    return scale * a0, scale * a1, scale * a2, st, ct


@njit(inline="always", **_jit)
def _log(m00, m01, m02, m10, m11, m12, m20, m21, m22):
    """so3_log of a rotation given row major: the rotation vector (3-tuple)."""
    w0, w1, w2, _, _ = _log_sc(m00, m01, m02, m10, m11, m12, m20, m21, m22)
    return w0, w1, w2


@njit(inline="always", **_jit)
def _jinv_apply(w0, w1, w2, st, ct, v0, v1, v2):
    """``V(w)^-1 v`` given ``sin, cos`` of the angle of ``w``."""
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    theta = math.sqrt(t2)
    if theta < SMALL:
        d = 1 / 12 + t2 / 720 + t2 * t2 / 30240
    else:
        d = (1 - theta * st / (2 * (1 - ct))) / t2
    x0 = w1 * v2 - w2 * v1
    x1 = w2 * v0 - w0 * v2
    x2 = w0 * v1 - w1 * v0
    wv = w0 * v0 + w1 * v1 + w2 * v2
    return (v0 - 0.5 * x0 + d * (w0 * wv - t2 * v0), v1 - 0.5 * x1 + d * (w1 * wv - t2 * v1),
            v2 - 0.5 * x2 + d * (w2 * wv - t2 * v2))


@njit(inline="always", **_jit)
def _jacobian_apply(w0, w1, w2, v0, v1, v2):
    """``V(w) v`` (geometry._left_jacobian_apply)."""
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    theta = math.sqrt(t2)
    x0 = w1 * v2 - w2 * v1
    x1 = w2 * v0 - w0 * v2
    x2 = w0 * v1 - w1 * v0
    wv = w0 * v0 + w1 * v1 + w2 * v2
    q0, q1, q2 = w0 * wv - t2 * v0, w1 * wv - t2 * v1, w2 * wv - t2 * v2
    _, b, c = _coeffs(theta)
    return v0 + b * x0 + c * q0, v1 + b * x1 + c * q1, v2 + b * x2 + c * q2


@njit(inline="always", **_jit)
def _local(Ra, ta, Rb, tb):
    """``Log(a^-1 b)`` as a 6-tuple ``[omega, v]`` (gtsam chart)."""
    m00 = Ra[0, 0] * Rb[0, 0] + Ra[1, 0] * Rb[1, 0] + Ra[2, 0] * Rb[2, 0]
    m01 = Ra[0, 0] * Rb[0, 1] + Ra[1, 0] * Rb[1, 1] + Ra[2, 0] * Rb[2, 1]
    m02 = Ra[0, 0] * Rb[0, 2] + Ra[1, 0] * Rb[1, 2] + Ra[2, 0] * Rb[2, 2]
    m10 = Ra[0, 1] * Rb[0, 0] + Ra[1, 1] * Rb[1, 0] + Ra[2, 1] * Rb[2, 0]
    m11 = Ra[0, 1] * Rb[0, 1] + Ra[1, 1] * Rb[1, 1] + Ra[2, 1] * Rb[2, 1]
    m12 = Ra[0, 1] * Rb[0, 2] + Ra[1, 1] * Rb[1, 2] + Ra[2, 1] * Rb[2, 2]
    m20 = Ra[0, 2] * Rb[0, 0] + Ra[1, 2] * Rb[1, 0] + Ra[2, 2] * Rb[2, 0]
    m21 = Ra[0, 2] * Rb[0, 1] + Ra[1, 2] * Rb[1, 1] + Ra[2, 2] * Rb[2, 1]
    m22 = Ra[0, 2] * Rb[0, 2] + Ra[1, 2] * Rb[1, 2] + Ra[2, 2] * Rb[2, 2]
    d0, d1, d2 = tb[0] - ta[0], tb[1] - ta[1], tb[2] - ta[2]
    u0 = Ra[0, 0] * d0 + Ra[1, 0] * d1 + Ra[2, 0] * d2
    u1 = Ra[0, 1] * d0 + Ra[1, 1] * d1 + Ra[2, 1] * d2
    u2 = Ra[0, 2] * d0 + Ra[1, 2] * d1 + Ra[2, 2] * d2
    w0, w1, w2, st, ct = _log_sc(m00, m01, m02, m10, m11, m12, m20, m21, m22)
    v0, v1, v2 = _jinv_apply(w0, w1, w2, st, ct, u0, u1, u2)
    return w0, w1, w2, v0, v1, v2


@njit(inline="always", **_jit)
def _se3_log(R, t):
    """``Log(x)`` of one pose ``(R (3,3), t (3,))`` as a 6-tuple ``[omega, v]``."""
    w0, w1, w2, st, ct = _log_sc(R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2],
                                 R[2, 0], R[2, 1], R[2, 2])
    v0, v1, v2 = _jinv_apply(w0, w1, w2, st, ct, t[0], t[1], t[2])
    return w0, w1, w2, v0, v1, v2


@njit(inline="always", **_jit)
def _retract_into(R, t, x0, x1, x2, x3, x4, x5, Ro, to):
    """``(Ro, to) = (R, t) Exp(x)``, ``R`` given as a 9-tuple row major."""
    e = _exp(x0, x1, x2)
    u0, u1, u2 = _jacobian_apply(x0, x1, x2, x3, x4, x5)
    for a in range(3):
        r0, r1, r2 = R[3 * a], R[3 * a + 1], R[3 * a + 2]
        to[a] = r0 * u0 + r1 * u1 + r2 * u2 + t[a]
        Ro[a, 0] = r0 * e[0] + r1 * e[3] + r2 * e[6]
        Ro[a, 1] = r0 * e[1] + r1 * e[4] + r2 * e[7]
        Ro[a, 2] = r0 * e[2] + r1 * e[5] + r2 * e[8]


@njit(inline="always", **_jit)
def _rows9(R):
    return (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])


@njit(inline="always", **_jit)
def _mahalanobis2(W, e):
    """``|W e|^2`` for the 6x6 whitening ``W`` and a 6-tuple ``e``."""
    m2 = 0.0
    for j in range(6):
        z = (W[j, 0] * e[0] + W[j, 1] * e[1] + W[j, 2] * e[2] + W[j, 3] * e[3] +
             W[j, 4] * e[4] + W[j, 5] * e[5])
        m2 += z * z
    return m2


@njit(inline="always", **_jit)
def _accumulate2(acc, wi, v):
    """``acc`` (21,) += the upper triangle of ``wi v v^T``, row by row."""
    k = 0
    for j in range(6):
        wj = wi * v[j]
        for m in range(j, 6):
            acc[k] += wj * v[m]
            k += 1


@njit(inline="always", **_jit)
def _unpack2(acc, out):
    k = 0
    for j in range(6):
        for m in range(j, 6):
            out[j, m] = acc[k]
            out[m, j] = acc[k]
            k += 1


# ----------------------------------------------------------------------- elementwise kernels

def _paper_motion(R, t, C, s, noise, Ro, to):
    """The paper's eq. (3): ``c = C + s noise_i``, ``R_i eq2(c[3:])``, ``t_i + c[:3]``."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            r = C[3] + noise[i, 3] * s[3]
            p = C[4] + noise[i, 4] * s[4]
            y = C[5] + noise[i, 5] * s[5]
            cr, sr, cp, sp = math.cos(r), math.sin(r), math.cos(p), math.sin(p)
            cy, sy = math.cos(y), math.sin(y)
            e00, e01, e02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
            e10, e11, e12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
            e20, e21, e22 = -sp, cp * sr, cp * cr
            for a in range(3):
                x0, x1, x2 = R[i, a, 0], R[i, a, 1], R[i, a, 2]
                Ro[i, a, 0] = x0 * e00 + x1 * e10 + x2 * e20
                Ro[i, a, 1] = x0 * e01 + x1 * e11 + x2 * e21
                Ro[i, a, 2] = x0 * e02 + x1 * e12 + x2 * e22
                to[i, a] = t[i, a] + (C[a] + noise[i, a] * s[a])


def _body_motion(R, t, UR, Ut, LT, noise, Ro, to):
    """``x U Exp(L noise_i)`` per particle (motion.apply_body_motion); ``LT = L^T``."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            x0 = x1 = x2 = x3 = x4 = x5 = 0.0
            for k in range(6):
                g = noise[i, k]
                x0 += g * LT[k, 0]
                x1 += g * LT[k, 1]
                x2 += g * LT[k, 2]
                x3 += g * LT[k, 3]
                x4 += g * LT[k, 4]
                x5 += g * LT[k, 5]
            R1 = (R[i, 0, 0] * UR[0, 0] + R[i, 0, 1] * UR[1, 0] + R[i, 0, 2] * UR[2, 0],
                  R[i, 0, 0] * UR[0, 1] + R[i, 0, 1] * UR[1, 1] + R[i, 0, 2] * UR[2, 1],
                  R[i, 0, 0] * UR[0, 2] + R[i, 0, 1] * UR[1, 2] + R[i, 0, 2] * UR[2, 2],
                  R[i, 1, 0] * UR[0, 0] + R[i, 1, 1] * UR[1, 0] + R[i, 1, 2] * UR[2, 0],
                  R[i, 1, 0] * UR[0, 1] + R[i, 1, 1] * UR[1, 1] + R[i, 1, 2] * UR[2, 1],
                  R[i, 1, 0] * UR[0, 2] + R[i, 1, 1] * UR[1, 2] + R[i, 1, 2] * UR[2, 2],
                  R[i, 2, 0] * UR[0, 0] + R[i, 2, 1] * UR[1, 0] + R[i, 2, 2] * UR[2, 0],
                  R[i, 2, 0] * UR[0, 1] + R[i, 2, 1] * UR[1, 1] + R[i, 2, 2] * UR[2, 1],
                  R[i, 2, 0] * UR[0, 2] + R[i, 2, 1] * UR[1, 2] + R[i, 2, 2] * UR[2, 2])
            t1 = (R[i, 0, 0] * Ut[0] + R[i, 0, 1] * Ut[1] + R[i, 0, 2] * Ut[2] + t[i, 0],
                  R[i, 1, 0] * Ut[0] + R[i, 1, 1] * Ut[1] + R[i, 1, 2] * Ut[2] + t[i, 1],
                  R[i, 2, 0] * Ut[0] + R[i, 2, 1] * Ut[1] + R[i, 2, 2] * Ut[2] + t[i, 2])
            _retract_into(R1, t1, x0, x1, x2, x3, x4, x5, Ro[i], to[i])


def _retract_rows(R, t, xi, Ro, to):
    """``(Ro, to)[i] = x_i Exp(xi_i)``."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            _retract_into(_rows9(R[i]), t[i], xi[i, 0], xi[i, 1], xi[i, 2], xi[i, 3],
                          xi[i, 4], xi[i, 5], Ro[i], to[i])


def _local_rows(Rm, tm, R, t, out):
    """``out[i] = Log(m^-1 x_i)``."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            e = _local(Rm, tm, R[i], t[i])
            for j in range(6):
                out[i, j] = e[j]


def _relative_residual(R, t, Rz, tz, W, out, m2):
    """``out[i] = Log(x_i^-1 z)`` and its squared Mahalanobis norm under the whitening ``W``."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            e = _local(R[i], t[i], Rz, tz)
            for j in range(6):
                out[i, j] = e[j]
            m2[i] = _mahalanobis2(W, e)


def _relative_m2(R, t, Rz, tz, W, m2):
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            m2[i] = _mahalanobis2(W, _local(R[i], t[i], Rz, tz))


def _paper_twist_m2(R, t, twz, W, rv, m2):
    """The paper's twist residual ``[v, omega] - twz`` of each particle, squared Mahalanobis
    under the whitening ``W`` (paper order); the particles' rotation vectors go to ``rv`` (the
    estimate's eq. 7 reuses them)."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            w0, w1, w2, v0, v1, v2 = _se3_log(R[i], t[i])
            rv[i, 0], rv[i, 1], rv[i, 2] = w0, w1, w2
            m2[i] = _mahalanobis2(W, (v0 - twz[0], v1 - twz[1], v2 - twz[2],
                                      w0 - twz[3], w1 - twz[4], w2 - twz[5]))


def _se3_log_rows(R, t, out):
    """``out[i] = Log(x_i)``, gtsam's ``[omega, v]``."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5] = \
                _se3_log(R[i], t[i])


def _so3_exp_rows(w, out):
    n = len(w)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            e = _exp(w[i, 0], w[i, 1], w[i, 2])
            for a in range(3):
                out[i, a, 0], out[i, a, 1], out[i, a, 2] = e[3 * a], e[3 * a + 1], e[3 * a + 2]


def _so3_log_rows(R, out):
    n = len(R)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            out[i, 0], out[i, 1], out[i, 2] = _log(R[i, 0, 0], R[i, 0, 1], R[i, 0, 2],
                                                   R[i, 1, 0], R[i, 1, 1], R[i, 1, 2],
                                                   R[i, 2, 0], R[i, 2, 1], R[i, 2, 2])


# -------------------------------------------------------------------------------- reductions

def _chart_moments(Rm, tm, R, t, w, m1, m2, second):
    """Weighted first (``m1``, (6,)) and, where ``second``, second (``m2``, (6, 6)) moments of
    ``Log(m^-1 x_i)``; ``w`` normalized. The first moment alone is a Karcher iteration's step
    (the same sums either way, so the same bits)."""
    n = len(t)
    p = np.zeros((CHUNKS, 27))
    for ch in prange(CHUNKS):
        acc = np.zeros(27)
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            e = _local(Rm, tm, R[i], t[i])
            wi = w[i]
            for j in range(6):
                acc[21 + j] += wi * e[j]
            if second:
                _accumulate2(acc, wi, e)
        p[ch] = acc
    s = p.sum(0)
    m1[:] = s[21:]
    if second:
        _unpack2(s, m2)


def _paper_moments(t, rv, w, mean, cov):
    """The paper's eq. (7) mean ``[x, y, z, r1, r2, r3]`` and eq. (8) covariance (angles of
    the differences wrapped to [-pi, pi)), weighted by ``w`` (normalized)."""
    n = len(t)
    p = np.zeros((CHUNKS, 9))
    for ch in prange(CHUNKS):
        s0 = s1 = s2 = a0 = a1 = a2 = b0 = b1 = b2 = 0.0
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            wi = w[i]
            s0 += wi * t[i, 0]
            s1 += wi * t[i, 1]
            s2 += wi * t[i, 2]
            a0 += wi * math.sin(rv[i, 0])
            a1 += wi * math.sin(rv[i, 1])
            a2 += wi * math.sin(rv[i, 2])
            b0 += wi * math.cos(rv[i, 0])
            b1 += wi * math.cos(rv[i, 1])
            b2 += wi * math.cos(rv[i, 2])
        p[ch, 0], p[ch, 1], p[ch, 2], p[ch, 3], p[ch, 4] = s0, s1, s2, a0, a1
        p[ch, 5], p[ch, 6], p[ch, 7], p[ch, 8] = a2, b0, b1, b2
    s = p.sum(0)
    mean[0], mean[1], mean[2] = s[0], s[1], s[2]
    mean[3], mean[4], mean[5] = math.atan2(s[3], s[6]), math.atan2(s[4], s[7]), \
        math.atan2(s[5], s[8])
    q = np.zeros((CHUNKS, 21))
    two_pi = 2 * math.pi
    for ch in prange(CHUNKS):
        acc = np.zeros(21)
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            a = rv[i, 0] - mean[3] + math.pi
            b = rv[i, 1] - mean[4] + math.pi
            c = rv[i, 2] - mean[5] + math.pi
            _accumulate2(acc, w[i], (t[i, 0] - mean[0], t[i, 1] - mean[1], t[i, 2] - mean[2],
                                     a - two_pi * math.floor(a / two_pi) - math.pi,
                                     b - two_pi * math.floor(b / two_pi) - math.pi,
                                     c - two_pi * math.floor(c / two_pi) - math.pi))
        q[ch] = acc
    _unpack2(q.sum(0), cov)


def _local_rows_range(Rm, tm, R, t, out, lo, hi):
    """:func:`_local_rows` and the smallest and largest value of each of the 6 columns."""
    n = len(t)
    plo = np.full((CHUNKS, 6), np.inf)
    phi = np.full((CHUNKS, 6), -np.inf)
    for ch in prange(CHUNKS):
        a = np.full(6, np.inf)
        b = np.full(6, -np.inf)
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            e = _local(Rm, tm, R[i], t[i])
            for j in range(6):
                out[i, j] = e[j]
                a[j] = min(a[j], e[j])
                b[j] = max(b[j], e[j])
        plo[ch] = a
        phi[ch] = b
    for j in range(6):
        lo[j] = plo[:, j].min()
        hi[j] = phi[:, j].max()


def _retract_scaled_rows(R, t, noise, scale, Ro, to):
    """``(Ro, to)[i] = x_i Exp(noise_i * scale)`` (per-axis scale): roughening's jitter."""
    n = len(t)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            _retract_into(_rows9(R[i]), t[i], noise[i, 0] * scale[0], noise[i, 1] * scale[1],
                          noise[i, 2] * scale[2], noise[i, 3] * scale[3],
                          noise[i, 4] * scale[4], noise[i, 5] * scale[5], Ro[i], to[i])


def _gather(R, t, idx, Ro, to):
    """``Ro[i], to[i] = R[idx[i]], t[idx[i]]`` (resampling's copy)."""
    n = len(idx)
    for ch in prange(CHUNKS):
        for i in range(ch * n // CHUNKS, (ch + 1) * n // CHUNKS):
            k = idx[i]
            for a in range(3):
                to[i, a] = t[k, a]
                for b in range(3):
                    Ro[i, a, b] = R[k, a, b]


def _standard_normal_fill(rng, out):
    """``out[:] = rng.standard_normal(len(out))``: numpy's ziggurat on the generator's own bit
    generator (the same numbers numpy draws, and the generator's state advances alike)."""
    for i in range(len(out)):
        out[i] = rng.standard_normal()


def _inverse_cdf_sorted(c, u, out):
    """``out[j]``: the first k with ``u[j] < c[k]`` for sorted ``u`` (one merge pass; the same
    indices as ``np.searchsorted(c, u, side="right")`` clipped to the last bin)."""
    k = 0
    last = len(c) - 1
    for j in range(len(u)):
        while k < last and c[k] <= u[j]:
            k += 1
        out[j] = k


def _compiled(fn, parallel: bool):
    if parallel:
        # a function of its own name: numba's on-disk cache is keyed by the function's name and
        # line, not by the parallel flag, so the two compilations must not share one entry
        fn = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_parallel",
                                fn.__defaults__, fn.__closure__)
        fn.__qualname__ = fn.__name__
    return njit(parallel=parallel, **_jit)(fn)


class _Kernel:
    """A kernel compiled twice, serial and parallel; the call picks by the particle count."""

    def __init__(self, fn) -> None:
        self.serial = _compiled(fn, False)
        self.parallel = _compiled(fn, True)

    def __call__(self, n: int, *args):
        return (self.parallel if n >= PARALLEL_MIN else self.serial)(*args)


paper_motion_k = _Kernel(_paper_motion)
body_motion_k = _Kernel(_body_motion)
retract_rows_k = _Kernel(_retract_rows)
local_rows_k = _Kernel(_local_rows)
relative_residual_k = _Kernel(_relative_residual)
relative_m2_k = _Kernel(_relative_m2)
paper_twist_m2_k = _Kernel(_paper_twist_m2)
so3_log_rows_k = _Kernel(_so3_log_rows)
se3_log_rows_k = _Kernel(_se3_log_rows)
so3_exp_rows_k = _Kernel(_so3_exp_rows)
chart_moments_k = _Kernel(_chart_moments)
local_rows_range_k = _Kernel(_local_rows_range)
retract_scaled_rows_k = _Kernel(_retract_scaled_rows)
gather_k = _Kernel(_gather)
paper_moments_k = _Kernel(_paper_moments)
inverse_cdf_sorted = njit(**_jit)(_inverse_cdf_sorted)
standard_normal_fill = njit(**_jit)(_standard_normal_fill)


def _dispatchers() -> list:
    return [d for k in globals().values() if isinstance(k, _Kernel)
            for d in (k.serial, k.parallel)] + [inverse_cdf_sorted, standard_normal_fill]


def warm_up() -> tuple[float, int, int]:
    """Compile (or load from numba's on-disk cache) every kernel, serial and parallel, for the
    float64 C-contiguous arrays the engine passes; returns ``(seconds, compiled, loaded)``."""
    t0 = time.perf_counter()
    before = {id(d): sum(d.stats.cache_misses.values()) for d in _dispatchers()}
    n = 4
    R = np.tile(np.eye(3), (n, 1, 1))
    t = np.zeros((n, 3))
    Ro, to = np.empty_like(R), np.empty_like(t)
    noise, W, w = np.zeros((n, 6)), np.eye(6), np.full(n, 1.0 / n)
    I3, z3, z6 = np.eye(3), np.zeros(3), np.zeros(6)
    rv, m2, out6 = np.empty((n, 3)), np.empty(n), np.empty((n, 6))
    for k in (paper_motion_k, body_motion_k, retract_rows_k, local_rows_k, relative_residual_k,
              relative_m2_k, paper_twist_m2_k, so3_log_rows_k, se3_log_rows_k, so3_exp_rows_k,
              chart_moments_k, paper_moments_k, local_rows_range_k,
              retract_scaled_rows_k, gather_k):
        for f in (k.serial, k.parallel):
            if k is paper_motion_k:
                f(R, t, z6, np.full(6, 1e-3), noise, Ro, to)
            elif k is body_motion_k:
                f(R, t, I3, z3, W, noise, Ro, to)
            elif k is retract_rows_k:
                f(R, t, noise, Ro, to)
            elif k is local_rows_k:
                f(I3, z3, R, t, out6)
            elif k is relative_residual_k:
                f(R, t, I3, z3, W, out6, m2)
            elif k is relative_m2_k:
                f(R, t, I3, z3, W, m2)
            elif k is paper_twist_m2_k:
                f(R, t, z6, W, rv, m2)
            elif k is so3_log_rows_k:
                f(R, rv)
            elif k is se3_log_rows_k:
                f(R, t, out6)
            elif k is so3_exp_rows_k:
                f(rv, R.copy())
            elif k is chart_moments_k:
                f(I3, z3, R, t, w, np.empty(6), np.zeros((6, 6)), True)
            elif k is local_rows_range_k:
                f(I3, z3, R, t, out6, np.empty(6), np.empty(6))
            elif k is retract_scaled_rows_k:
                f(R, t, noise, np.ones(6), Ro, to)
            elif k is gather_k:
                f(R, t, np.zeros(n, dtype=np.int64), Ro, to)
            else:
                f(t, rv, w, np.empty(6), np.empty((6, 6)))
    inverse_cdf_sorted(np.cumsum(w), (np.arange(n) + 0.5) / n, np.empty(n, dtype=np.int64))
    standard_normal_fill(np.random.default_rng(0), np.empty(n))
    ds = _dispatchers()
    compiled = sum(sum(d.stats.cache_misses.values()) - before[id(d)] for d in ds)
    return time.perf_counter() - t0, compiled, len(ds) - compiled
