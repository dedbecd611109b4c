"""Fused per-particle kernels (numba) for the particle filter's ``numba`` engine.

The numpy engine runs a filter step as about two hundred array passes over the particles; each
kernel here is one pass that does a whole stage per particle (the motion model, the measurement
residual and its Mahalanobis norm, the moments of an estimate), in parallel over particles.
The formulas are those of :mod:`hybridloc.lie.geometry` and :mod:`hybridloc.lie.means` (the same
branches: Taylor series below 1e-3 rad, the axis from the symmetric part above ``cos < -0.9``),
so a kernel equals its numpy counterpart to rounding (tested). The hot loops run over blocks of
particles as vector lanes (see "blocks of particles as lanes" below).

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
import threading
import time
import types

import numpy as np
from numba import njit, prange
from numba.np.random import _constants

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
def _unpack2(acc, out):
    k = 0
    for j in range(6):
        for m in range(j, 6):
            out[j, m] = acc[k]
            out[m, j] = acc[k]
            k += 1


# ------------------------------------------------------------------ blocks of particles as lanes
# The hot kernels run over blocks of BLOCK particles held as rows (structure of arrays): each
# branch of the one-pose formulas above is a select there and each transcendental a polynomial
# (Cephes' atan, sin and cos, within 2 ulp of libm), so that LLVM vectorizes the loop across
# particles (4 float64 lanes with AVX2; llvmlite's PyPI build has no SVML for libm's calls).
# Lanes near pi (cos < NEAR_PI_COS: the axis from the symmetric part) are redone by the one-pose
# functions after the vectorized loop. A block's lanes are one flat array ``L`` of LANE_ROWS
# rows of B: rows 0-11 a pose (the rotation row major, then the translation), rows 12-17 a
# tangent vector ``[omega, v]``, row 18 weights; lane ``j`` of row ``r`` is ``L[r * B + j]``.
# One flat array with constant row offsets lets LLVM prove that rows do not overlap, and the
# vectorized loops run over the whole block (a constant trip count; the lanes past a block's
# end hold the previous block's values and are not read back).

BLOCK = 128
B = BLOCK
LANE_ROWS = 19

_AT_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
         -1.228866684490136173410e2, -6.485021904942025371773e1)
_AT_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
         4.853903996359136964868e2, 1.945506571482613964425e2)
_MOREBITS = 6.123233995736765886130e-17
_SIN_C = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
          -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS_C = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
          2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)
_DP1, _DP2, _DP3 = 7.85398125648498535156e-1, 3.77489470793079817668e-8, 2.69515142907905952645e-15
_FOUR_OVER_PI = 4 / math.pi


@njit(inline="always", **_jit)
def _atan2_pos(s, c):
    """``atan2(s, c)`` for ``s >= 0`` without branches: Cephes' atan of ``min/max`` of
    ``s, |c|`` (reduced by pi/4 above 0.66), then the octant by selects."""
    ac = abs(c)
    x = min(s, ac) / max(max(s, ac), 1e-300)           # in [0, 1]
    red = x > 0.66
    xr = (x - 1) / (x + 1) if red else x
    z = xr * xr
    pz = (((_AT_P[0] * z + _AT_P[1]) * z + _AT_P[2]) * z + _AT_P[3]) * z + _AT_P[4]
    qz = ((((z + _AT_Q[0]) * z + _AT_Q[1]) * z + _AT_Q[2]) * z + _AT_Q[3]) * z + _AT_Q[4]
    r = xr * (z * pz / qz) + xr
    r = (r + 0.5 * _MOREBITS) + math.pi / 4 if red else r
    r = (math.pi / 2 - r) + _MOREBITS if s > ac else r      # pi/2 = math.pi/2 + _MOREBITS
    return (math.pi - r) + 2 * _MOREBITS if c < 0 else r


@njit(inline="always", **_jit)
def _sincos(x):
    """``sin x, cos x`` without branches: Cephes' reduction by pi/4 (three-part pi) and its
    polynomials on [-pi/4, pi/4], the quadrant by selects (accurate for |x| < 1e9)."""
    ax = abs(x)
    y = np.floor(ax * _FOUR_OVER_PI)
    y = y + (y - 2 * np.floor(0.5 * y))               # to the even octant
    q = y - 8 * np.floor(0.125 * y)                   # 0, 2, 4 or 6
    z = ((ax - y * _DP1) - y * _DP2) - y * _DP3
    zz = z * z
    ps = z + z * zz * (((((_SIN_C[0] * zz + _SIN_C[1]) * zz + _SIN_C[2]) * zz + _SIN_C[3]) * zz
                        + _SIN_C[4]) * zz + _SIN_C[5])
    pc = 1.0 - 0.5 * zz + zz * zz * (((((_COS_C[0] * zz + _COS_C[1]) * zz + _COS_C[2]) * zz
                                       + _COS_C[3]) * zz + _COS_C[4]) * zz + _COS_C[5])
    swap = (q == 2.0) | (q == 6.0)
    s = pc if swap else ps
    c = ps if swap else pc
    s = -s if q >= 4.0 else s
    c = -c if (q == 2.0) | (q == 4.0) else c
    return (-s if x < 0 else s), c


@njit(inline="always", **_jit)
def _rotation_log_lane(L, j):
    """The rotation vector of lane ``j``'s rotation (rows 0-8) and the sine and cosine of its
    angle as :func:`_log_sc` has them before normalizing (``cos`` clipped to [-1, 1]); the
    near-pi branch is left to :func:`_near_pi_lanes`."""
    m00, m01, m02 = L[j], L[1 * B + j], L[2 * B + j]
    m10, m11, m12 = L[3 * B + j], L[4 * B + j], L[5 * B + j]
    m20, m21, m22 = L[6 * B + j], L[7 * B + j], L[8 * B + j]
    s0 = 0.5 * (m21 - m12)
    s1 = 0.5 * (m02 - m20)
    s2 = 0.5 * (m10 - m01)
    cos = min(max((m00 + m11 + m22 - 1) * 0.5, -1.0), 1.0)
    sin = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    theta = _atan2_pos(sin, cos)
    t2 = theta * theta
    ratio = 1 + t2 / 6 + 7 * t2 * t2 / 360 if theta < SMALL else theta / max(sin, 1e-300)
    return ratio * s0, ratio * s1, ratio * s2, sin, cos


@njit(inline="always", **_jit)
def _near_pi_lanes(L, translation):
    """Rows 12-14 (and 15-17 where ``translation``) of the lanes whose rotation lies near pi,
    redone by the one-pose formulas (:func:`_log_sc`, :func:`_jinv_apply`)."""
    for j in range(B):
        if min(max((L[j] + L[4 * B + j] + L[8 * B + j] - 1) * 0.5, -1.0), 1.0) < NEAR_PI_COS:
            w0, w1, w2, st, ct = _log_sc(L[j], L[1 * B + j], L[2 * B + j], L[3 * B + j],
                                         L[4 * B + j], L[5 * B + j], L[6 * B + j], L[7 * B + j],
                                         L[8 * B + j])
            L[12 * B + j], L[13 * B + j], L[14 * B + j] = w0, w1, w2
            if translation:
                v0, v1, v2 = _jinv_apply(w0, w1, w2, st, ct, L[9 * B + j], L[10 * B + j],
                                         L[11 * B + j])
                L[15 * B + j], L[16 * B + j], L[17 * B + j] = v0, v1, v2


@njit(**_jit)
def _log_lanes(L):
    """Rows 12-17 of every lane: ``Log`` (``[omega, v]``) of the pose in rows 0-11;
    :func:`_log_sc` and :func:`_jinv_apply` as one vectorized loop, lanes near pi redone by
    those two."""
    nfix = 0
    for j in range(B):
        w0, w1, w2, sin, cos = _rotation_log_lane(L, j)
        r = math.sqrt(sin * sin + cos * cos)
        st, ct = sin / r, cos / r
        v0, v1, v2 = L[9 * B + j], L[10 * B + j], L[11 * B + j]
        q2 = w0 * w0 + w1 * w1 + w2 * w2
        th = math.sqrt(q2)
        # the numpy code's rounding (a cancellation near the series threshold amplifies it)
        d = 1 / 12 + q2 / 720 + q2 * q2 / 30240 if th < SMALL else \
            (1 - th * st / (2 * (1 - ct))) / q2
        x0 = w1 * v2 - w2 * v1
        x1 = w2 * v0 - w0 * v2
        x2 = w0 * v1 - w1 * v0
        wv = w0 * v0 + w1 * v1 + w2 * v2
        L[12 * B + j], L[13 * B + j], L[14 * B + j] = w0, w1, w2
        L[15 * B + j] = v0 - 0.5 * x0 + d * (w0 * wv - q2 * v0)
        L[16 * B + j] = v1 - 0.5 * x1 + d * (w1 * wv - q2 * v1)
        L[17 * B + j] = v2 - 0.5 * x2 + d * (w2 * wv - q2 * v2)
        if cos < NEAR_PI_COS:
            nfix += 1
    if nfix:
        _near_pi_lanes(L, True)


@njit(**_jit)
def _so3_log_lanes(L):
    """Rows 12-14 of every lane: ``Log`` of the rotation in rows 0-8, the rotation part of
    :func:`_log_lanes` alone (the same bits)."""
    nfix = 0
    for j in range(B):
        w0, w1, w2, _, cos = _rotation_log_lane(L, j)
        L[12 * B + j], L[13 * B + j], L[14 * B + j] = w0, w1, w2
        if cos < NEAR_PI_COS:
            nfix += 1
    if nfix:
        _near_pi_lanes(L, False)


@njit(**_jit)
def _exp_lanes(L):
    """Rows 0-11 of every lane: ``Exp`` of the tangent vector ``[omega, v]`` in rows 12-17 (the
    rotation row major, then ``V(omega) v``), :func:`_exp` as one vectorized loop."""
    for j in range(B):
        w0, w1, w2 = L[12 * B + j], L[13 * B + j], L[14 * B + j]
        v0, v1, v2 = L[15 * B + j], L[16 * B + j], L[17 * B + j]
        t2 = w0 * w0 + w1 * w1 + w2 * w2
        theta = math.sqrt(t2)
        s, c = _sincos(theta)
        small = theta < SMALL
        inv = 1 / theta                                   # one division for the three
        a = 1 - t2 / 6 + t2 * t2 / 120 if small else s * inv
        b = 0.5 - t2 / 24 + t2 * t2 / 720 if small else (1 - c) * (inv * inv)
        g = 1 / 6 - t2 / 120 + t2 * t2 / 5040 if small else (theta - s) * (inv * inv * inv)
        bxy, bxz, byz = b * w0 * w1, b * w0 * w2, b * w1 * w2
        L[j], L[1 * B + j], L[2 * B + j] = c + b * w0 * w0, bxy - a * w2, bxz + a * w1
        L[3 * B + j], L[4 * B + j], L[5 * B + j] = bxy + a * w2, c + b * w1 * w1, byz - a * w0
        L[6 * B + j], L[7 * B + j], L[8 * B + j] = bxz - a * w1, byz + a * w0, c + b * w2 * w2
        x0 = w1 * v2 - w2 * v1
        x1 = w2 * v0 - w0 * v2
        x2 = w0 * v1 - w1 * v0
        wv = w0 * v0 + w1 * v1 + w2 * v2
        L[9 * B + j] = v0 + b * x0 + g * (w0 * wv - t2 * v0)
        L[10 * B + j] = v1 + b * x1 + g * (w1 * wv - t2 * v1)
        L[11 * B + j] = v2 + b * x2 + g * (w2 * wv - t2 * v2)


@njit(**_jit)
def _euler_lanes(L):
    """Rows 0-8: the rotation of the paper's eq. (2) of the angles ``roll, pitch, yaw`` in rows
    12-14 (``Rz(yaw) Ry(pitch) Rx(roll)``, row major)."""
    for j in range(B):
        sr, cr = _sincos(L[12 * B + j])
        sp, cp = _sincos(L[13 * B + j])
        sy, cy = _sincos(L[14 * B + j])
        L[j], L[B + j] = cy * cp, cy * sp * sr - sy * cr
        L[2 * B + j] = cy * sp * cr + sy * sr
        L[3 * B + j], L[4 * B + j] = sy * cp, sy * sp * sr + cy * cr
        L[5 * B + j] = sy * sp * cr - cy * sr
        L[6 * B + j], L[7 * B + j], L[8 * B + j] = -sp, cp * sr, cp * cr


@njit(**_jit)
def _sincos_lanes(L):
    """Rows 0-2 and 3-5: the sines and cosines of rows 12-14."""
    for j in range(B):
        L[j], L[3 * B + j] = _sincos(L[12 * B + j])
        L[B + j], L[4 * B + j] = _sincos(L[13 * B + j])
        L[2 * B + j], L[5 * B + j] = _sincos(L[14 * B + j])


@njit(inline="always", **_jit)
def _fill_rotation(R, b0, m, L):
    """Rows 0-8 of lanes ``j < m``: the rotation ``R[b0 + j]``, row major."""
    for j in range(m):
        for c in range(3):
            for k in range(3):
                L[(3 * c + k) * B + j] = R[b0 + j, c, k]


@njit(inline="always", **_jit)
def _fill_pose(R, t, b0, m, L):
    """Rows 0-11 of lanes ``j < m``: the pose ``x_(b0+j)``."""
    _fill_rotation(R, b0, m, L)
    for j in range(m):
        for c in range(3):
            L[(9 + c) * B + j] = t[b0 + j, c]


@njit(inline="always", **_jit)
def _entries(M):
    """The 9 entries of a 3x3 matrix, row major."""
    return (M[0, 0], M[0, 1], M[0, 2], M[1, 0], M[1, 1], M[1, 2], M[2, 0], M[2, 1], M[2, 2])


@njit(**_jit)
def _inv_mul_lanes(L, Ra, ta):
    """Rows 0-11, in place: ``a^-1 x`` of the poses ``x`` there, for a fixed pose ``a``."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = _entries(Ra)   # held in registers
    s0, s1, s2 = ta[0], ta[1], ta[2]
    for j in range(B):
        for k in range(3):
            x0, x1, x2 = L[k * B + j], L[(3 + k) * B + j], L[(6 + k) * B + j]
            L[k * B + j] = a00 * x0 + a10 * x1 + a20 * x2
            L[(3 + k) * B + j] = a01 * x0 + a11 * x1 + a21 * x2
            L[(6 + k) * B + j] = a02 * x0 + a12 * x1 + a22 * x2
        d0, d1, d2 = L[9 * B + j] - s0, L[10 * B + j] - s1, L[11 * B + j] - s2
        L[9 * B + j] = a00 * d0 + a10 * d1 + a20 * d2
        L[10 * B + j] = a01 * d0 + a11 * d1 + a21 * d2
        L[11 * B + j] = a02 * d0 + a12 * d1 + a22 * d2


@njit(**_jit)
def _mul_inv_lanes(L, Rb, tb):
    """Rows 0-11, in place: ``x^-1 b`` of the poses ``x`` there, for a fixed pose ``b``."""
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = _entries(Rb)
    s0, s1, s2 = tb[0], tb[1], tb[2]
    for j in range(B):
        r00, r01, r02 = L[j], L[B + j], L[2 * B + j]
        r10, r11, r12 = L[3 * B + j], L[4 * B + j], L[5 * B + j]
        r20, r21, r22 = L[6 * B + j], L[7 * B + j], L[8 * B + j]
        d0, d1, d2 = s0 - L[9 * B + j], s1 - L[10 * B + j], s2 - L[11 * B + j]
        # row c of x^T b: column c of x against the columns of b
        L[j] = r00 * b00 + r10 * b10 + r20 * b20
        L[B + j] = r00 * b01 + r10 * b11 + r20 * b21
        L[2 * B + j] = r00 * b02 + r10 * b12 + r20 * b22
        L[3 * B + j] = r01 * b00 + r11 * b10 + r21 * b20
        L[4 * B + j] = r01 * b01 + r11 * b11 + r21 * b21
        L[5 * B + j] = r01 * b02 + r11 * b12 + r21 * b22
        L[6 * B + j] = r02 * b00 + r12 * b10 + r22 * b20
        L[7 * B + j] = r02 * b01 + r12 * b11 + r22 * b21
        L[8 * B + j] = r02 * b02 + r12 * b12 + r22 * b22
        L[9 * B + j] = r00 * d0 + r10 * d1 + r20 * d2
        L[10 * B + j] = r01 * d0 + r11 * d1 + r21 * d2
        L[11 * B + j] = r02 * d0 + r12 * d1 + r22 * d2


@njit(inline="always", **_jit)
def _fill_inv_mul(Ra, ta, R, t, b0, m, L):
    """Rows 0-11: ``a^-1 x_(b0+j)`` for a fixed pose ``a``."""
    _fill_pose(R, t, b0, m, L)
    _inv_mul_lanes(L, Ra, ta)


@njit(inline="always", **_jit)
def _fill_inv_mul_by(R, t, Rb, tb, b0, m, L):
    """Rows 0-11: ``x_(b0+j)^-1 b`` for a fixed pose ``b``."""
    _fill_pose(R, t, b0, m, L)
    _mul_inv_lanes(L, Rb, tb)


@njit(inline="always", **_jit)
def _row_times_lane(Ro, i, a, r0, r1, r2, L, j):
    """``Ro[i, a] = (r0, r1, r2) E``, ``E`` the rotation in rows 0-8 of lane ``j``."""
    Ro[i, a, 0] = r0 * L[j] + r1 * L[3 * B + j] + r2 * L[6 * B + j]
    Ro[i, a, 1] = r0 * L[1 * B + j] + r1 * L[4 * B + j] + r2 * L[7 * B + j]
    Ro[i, a, 2] = r0 * L[2 * B + j] + r1 * L[5 * B + j] + r2 * L[8 * B + j]


@njit(inline="always", **_jit)
def _compose_into(R, t, b0, m, L, Ro, to):
    """``(Ro, to)[b0+j] = x_(b0+j) E_j``, ``E_j`` the pose in rows 0-11 of lane ``j < m``."""
    for j in range(m):
        i = b0 + j
        u0, u1, u2 = L[9 * B + j], L[10 * B + j], L[11 * B + j]
        for a in range(3):
            r0, r1, r2 = R[i, a, 0], R[i, a, 1], R[i, a, 2]
            to[i, a] = r0 * u0 + r1 * u1 + r2 * u2 + t[i, a]
            _row_times_lane(Ro, i, a, r0, r1, r2, L, j)


@njit(inline="always", **_jit)
def _fill_pose_at(R, t, idx, b0, m, L):
    """Rows 0-11 of lanes ``j < m``: the pose ``x_(idx[b0+j])``."""
    for j in range(m):
        s = idx[b0 + j]
        for c in range(3):
            for k in range(3):
                L[(3 * c + k) * B + j] = R[s, c, k]
            L[(9 + c) * B + j] = t[s, c]


@njit(inline="always", **_jit)
def _compose_into_at(R, t, idx, b0, m, L, Ro, to):
    """``(Ro, to)[b0+j] = x_(idx[b0+j]) E_j``: :func:`_compose_into` from gathered rows."""
    for j in range(m):
        i = b0 + j
        s = idx[i]
        u0, u1, u2 = L[9 * B + j], L[10 * B + j], L[11 * B + j]
        for a in range(3):
            r0, r1, r2 = R[s, a, 0], R[s, a, 1], R[s, a, 2]
            to[i, a] = r0 * u0 + r1 * u1 + r2 * u2 + t[s, a]
            _row_times_lane(Ro, i, a, r0, r1, r2, L, j)


@njit(inline="always", **_jit)
def _chunk(ch, n):
    """The particles ``[lo, hi)`` of chunk ``ch`` of :data:`CHUNKS`."""
    return ch * n // CHUNKS, (ch + 1) * n // CHUNKS


@njit(inline="always", **_jit)
def _store_tangents(L, out, b0, m):
    """``out[b0 + j] =`` the tangent vector in rows 12-17 of lane ``j``, for ``j < m``."""
    for j in range(m):
        for k in range(6):
            out[b0 + j, k] = L[(12 + k) * B + j]


@njit(inline="always", **_jit)
def _weights_row(L, w, b0, m):
    """Row 18: the weights of the block's particles, zero past its end."""
    for j in range(m):
        L[18 * B + j] = w[b0 + j]
    for j in range(m, B):
        L[18 * B + j] = 0.0


@njit(fastmath={"reassoc"}, **_jit)
def _moments_lanes(L, acc, second):
    """``acc[21:27] +=`` the sums of the tangent rows 12-17 weighted by row 18 (zero in the
    lanes past a block's end), and where ``second``, ``acc[:21] +=`` the upper triangle of
    their weighted outer products, row by row. Each sum is a vectorized reduction over the
    whole block (``reassoc``: the lanes' partial sums, then their sum), the same for either
    ``second``."""
    for k in range(6):
        s = 0.0
        for j in range(B):
            s += L[18 * B + j] * L[(12 + k) * B + j]
        acc[21 + k] += s
    if second:
        c = 0
        for a in range(6):
            for b in range(a, 6):
                s = 0.0
                for j in range(B):
                    s += L[18 * B + j] * L[(12 + a) * B + j] * L[(12 + b) * B + j]
                acc[c] += s
                c += 1


# ----------------------------------------------------------------------- elementwise kernels

def _paper_motion(R, t, C, s, noise, Ro, to):
    """The paper's eq. (3): ``c = C + s noise_i``, ``R_i eq2(c[3:])``, ``t_i + c[:3]``."""
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            for j in range(m):
                for k in range(3):
                    L[(12 + k) * B + j] = C[3 + k] + noise[b0 + j, 3 + k] * s[3 + k]
            _euler_lanes(L)
            for j in range(m):
                i = b0 + j
                for a in range(3):
                    _row_times_lane(Ro, i, a, R[i, a, 0], R[i, a, 1], R[i, a, 2], L, j)
                    to[i, a] = t[i, a] + (C[a] + noise[i, a] * s[a])


def _body_motion(R, t, UR, Ut, LT, noise, Ro, to):
    """``x U Exp(L noise_i)`` per particle (motion.apply_body_motion); ``LT = L^T``."""
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            for j in range(m):
                i = b0 + j
                x0 = x1 = x2 = x3 = x4 = x5 = 0.0
                for k in range(6):
                    g = noise[i, k]
                    x0 += g * LT[k, 0]
                    x1 += g * LT[k, 1]
                    x2 += g * LT[k, 2]
                    x3 += g * LT[k, 3]
                    x4 += g * LT[k, 4]
                    x5 += g * LT[k, 5]
                L[12 * B + j], L[13 * B + j], L[14 * B + j] = x0, x1, x2
                L[15 * B + j], L[16 * B + j], L[17 * B + j] = x3, x4, x5
            _exp_lanes(L)
            for j in range(m):
                i = b0 + j
                u0, u1, u2 = L[9 * B + j], L[10 * B + j], L[11 * B + j]
                for a in range(3):
                    # the row of x U, then of (x U) Exp(.)
                    r0 = R[i, a, 0] * UR[0, 0] + R[i, a, 1] * UR[1, 0] + R[i, a, 2] * UR[2, 0]
                    r1 = R[i, a, 0] * UR[0, 1] + R[i, a, 1] * UR[1, 1] + R[i, a, 2] * UR[2, 1]
                    r2 = R[i, a, 0] * UR[0, 2] + R[i, a, 1] * UR[1, 2] + R[i, a, 2] * UR[2, 2]
                    ta = R[i, a, 0] * Ut[0] + R[i, a, 1] * Ut[1] + R[i, a, 2] * Ut[2] + t[i, a]
                    to[i, a] = r0 * u0 + r1 * u1 + r2 * u2 + ta
                    _row_times_lane(Ro, i, a, r0, r1, r2, L, j)


def _retract_rows(R, t, xi, Ro, to):
    """``(Ro, to)[i] = x_i Exp(xi_i)``."""
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            for j in range(m):
                for k in range(6):
                    L[(12 + k) * B + j] = xi[b0 + j, k]
            _exp_lanes(L)
            _compose_into(R, t, b0, m, L, Ro, to)


def _local_rows(Rm, tm, R, t, out):
    """``out[i] = Log(m^-1 x_i)``."""
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            _fill_inv_mul(Rm, tm, R, t, b0, m, L)
            _log_lanes(L)
            _store_tangents(L, out, b0, m)


@njit(inline="always", **_jit)
def _m2_lanes(W, L, m, m2):
    """``m2[j] = |W e_j|^2`` for the tangent vectors ``e_j`` in rows 12-17 of the lanes
    ``j < m`` (``m2`` the block's slice, so that its stores are contiguous)."""
    for j in range(m):
        acc = 0.0
        for r in range(6):
            z = (W[r, 0] * L[12 * B + j] + W[r, 1] * L[13 * B + j] + W[r, 2] * L[14 * B + j] +
                 W[r, 3] * L[15 * B + j] + W[r, 4] * L[16 * B + j] + W[r, 5] * L[17 * B + j])
            acc += z * z
        m2[j] = acc


def _relative_residual(R, t, Rz, tz, W, out, m2):
    """``out[i] = Log(x_i^-1 z)`` and its squared Mahalanobis norm under the whitening ``W``."""
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            _fill_inv_mul_by(R, t, Rz, tz, b0, m, L)
            _log_lanes(L)
            _store_tangents(L, out, b0, m)
            _m2_lanes(W, L, m, m2[b0:b0 + m])


def _relative_m2(R, t, Rz, tz, W, m2):
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            _fill_inv_mul_by(R, t, Rz, tz, b0, m, L)
            _log_lanes(L)
            _m2_lanes(W, L, m, m2[b0:b0 + m])


def _paper_twist_m2(R, t, twz, W, rv, m2):
    """The paper's twist residual ``[v, omega] - twz`` of each particle, squared Mahalanobis
    under the whitening ``W`` (paper order); the particles' rotation vectors go to ``rv`` (the
    estimate's eq. 7 reuses them)."""
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            _fill_pose(R, t, b0, m, L)
            _log_lanes(L)
            rb = rv[b0:b0 + m]
            for j in range(m):
                rb[j, 0], rb[j, 1], rb[j, 2] = L[12 * B + j], L[13 * B + j], L[14 * B + j]
            for j in range(B):    # to the paper's [v, omega] order less the twist, every lane
                v0, v1, v2 = L[15 * B + j] - twz[0], L[16 * B + j] - twz[1], L[17 * B + j] - twz[2]
                L[15 * B + j] = L[12 * B + j] - twz[3]
                L[16 * B + j] = L[13 * B + j] - twz[4]
                L[17 * B + j] = L[14 * B + j] - twz[5]
                L[12 * B + j], L[13 * B + j], L[14 * B + j] = v0, v1, v2
            _m2_lanes(W, L, m, m2[b0:b0 + m])


def _se3_log_rows(R, t, out):
    """``out[i] = Log(x_i)``, gtsam's ``[omega, v]``."""
    n = len(t)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            _fill_pose(R, t, b0, m, L)
            _log_lanes(L)
            _store_tangents(L, out, b0, m)


def _so3_exp_rows(w, out):
    n = len(w)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        for i in range(lo, hi):
            e = _exp(w[i, 0], w[i, 1], w[i, 2])
            for a in range(3):
                out[i, a, 0], out[i, a, 1], out[i, a, 2] = e[3 * a], e[3 * a + 1], e[3 * a + 2]


def _so3_log_rows(R, out):
    n = len(R)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            _fill_rotation(R, b0, m, L)
            _so3_log_lanes(L)
            for j in range(m):
                for k in range(3):
                    out[b0 + j, k] = L[(12 + k) * B + j]


# -------------------------------------------------------------------------------- reductions

def _chart_moments(Rm, tm, R, t, w, m1, m2, second):
    """Weighted first (``m1``, (6,)) and, where ``second``, second (``m2``, (6, 6)) moments of
    ``Log(m^-1 x_i)``; ``w`` normalized. The first moment alone is a Karcher iteration's step
    (the same sums either way, so the same bits)."""
    n = len(t)
    p = np.zeros((CHUNKS, 27))
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        acc = np.zeros(27)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            _fill_inv_mul(Rm, tm, R, t, b0, m, L)
            _log_lanes(L)
            _weights_row(L, w, b0, m)
            _moments_lanes(L, acc, second)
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
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        s0 = s1 = s2 = a0 = a1 = a2 = b0_ = b1 = b2 = 0.0
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            for j in range(m):
                for k in range(3):
                    L[(12 + k) * B + j] = rv[b0 + j, k]
            _sincos_lanes(L)
            for j in range(m):
                i = b0 + j
                wi = w[i]
                s0 += wi * t[i, 0]
                s1 += wi * t[i, 1]
                s2 += wi * t[i, 2]
                a0 += wi * L[j]
                a1 += wi * L[1 * B + j]
                a2 += wi * L[2 * B + j]
                b0_ += wi * L[3 * B + j]
                b1 += wi * L[4 * B + j]
                b2 += wi * L[5 * B + j]
        p[ch, 0], p[ch, 1], p[ch, 2], p[ch, 3], p[ch, 4] = s0, s1, s2, a0, a1
        p[ch, 5], p[ch, 6], p[ch, 7], p[ch, 8] = a2, b0_, b1, b2
    s = p.sum(0)
    mean[0], mean[1], mean[2] = s[0], s[1], s[2]
    mean[3], mean[4], mean[5] = math.atan2(s[3], s[6]), math.atan2(s[4], s[7]), \
        math.atan2(s[5], s[8])
    q = np.zeros((CHUNKS, 27))
    two_pi = 2 * math.pi
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        acc = np.zeros(27)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            for j in range(m):
                for k in range(3):
                    L[(12 + k) * B + j] = t[b0 + j, k] - mean[k]
                    L[(15 + k) * B + j] = rv[b0 + j, k] - mean[3 + k] + math.pi
            for j in range(B):              # the angle differences wrapped to [-pi, pi)
                for k in range(15, 18):
                    a = L[k * B + j]
                    L[k * B + j] = a - two_pi * np.floor(a / two_pi) - math.pi
            _weights_row(L, w, b0, m)
            _moments_lanes(L, acc, True)
        q[ch] = acc
    _unpack2(q.sum(0), cov)


def _local_range_at(Rm, tm, R, t, idx, sel, lo, hi):
    """The smallest and largest value of each of the 6 components of ``Log(m^-1 x_s)`` over
    the particles ``s`` in ``idx`` (roughening's spread over the resampled set). A particle
    listed twice changes neither, so repeats next to each other are left out first (into the
    scratch array ``sel``): after resampling, about half of the sorted indices."""
    n = 0
    for i in range(len(idx)):
        if i == 0 or idx[i] != idx[i - 1]:
            sel[n] = idx[i]
            n += 1
    plo = np.full((CHUNKS, 6), np.inf)
    phi = np.full((CHUNKS, 6), -np.inf)
    for ch in prange(CHUNKS):
        first, last = _chunk(ch, n)
        a = np.full(6, np.inf)
        b = np.full(6, -np.inf)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(first, last, BLOCK):
            m = min(BLOCK, last - b0)
            _fill_pose_at(R, t, sel, b0, m, L)
            _inv_mul_lanes(L, Rm, tm)
            _log_lanes(L)
            for j in range(m):
                for k in range(6):
                    a[k] = min(a[k], L[(12 + k) * B + j])
                    b[k] = max(b[k], L[(12 + k) * B + j])
        plo[ch] = a
        phi[ch] = b
    for j in range(6):
        lo[j] = plo[:, j].min()
        hi[j] = phi[:, j].max()


def _retract_scaled_at(R, t, idx, noise, scale, Ro, to):
    """``(Ro, to)[i] = x_(idx[i]) Exp(noise_i * scale)`` (per-axis scale): resampling's copy
    and roughening's jitter in one pass, without the copy's array."""
    n = len(idx)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        L = np.zeros(LANE_ROWS * BLOCK)
        for b0 in range(lo, hi, BLOCK):
            m = min(BLOCK, hi - b0)
            for j in range(m):
                for k in range(6):
                    L[(12 + k) * B + j] = noise[b0 + j, k] * scale[k]
            _exp_lanes(L)
            _compose_into_at(R, t, idx, b0, m, L, Ro, to)


def _gather(R, t, idx, Ro, to):
    """``Ro[i], to[i] = R[idx[i]], t[idx[i]]`` (resampling's copy)."""
    n = len(idx)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        for i in range(lo, hi):
            k = idx[i]
            for a in range(3):
                to[i, a] = t[k, a]
                for b in range(3):
                    Ro[i, a, b] = R[k, a, b]


# ------------------------------------------------------------------------------- weights
TINY = float(np.finfo(np.float64).tiny)
LOG_TINY = math.log(TINY)                 # exp below it is subnormal or 0
LOG_HUGE = math.log(np.finfo(np.float64).max)


@njit(inline="always", **_jit)
def _linear_exact(a, b):
    """Whether ``exp(a) exp(b)`` must be computed as numpy does: a factor or the product is
    not a normal float (it underflows or overflows there)."""
    return a < LOG_TINY or b < LOG_TINY or a + b < LOG_TINY or a > LOG_HUGE or b > LOG_HUGE


@njit(inline="always", **_jit)
def _linear_p(a, b):
    """``exp(a) exp(b)``: as ``exp(a + b)`` where :func:`_linear_exact` allows, else the
    product itself, so that a weight that underflows or overflows there does so here."""
    return np.exp(a) * np.exp(b) if _linear_exact(a, b) else np.exp(a + b)


def _reweigh(log, ll, beta, linear, out_log, out_w):
    """The particles' log-weights times ``exp(beta ll)``, normalized: ``out_log`` the new
    log-weights, ``out_w`` the normalized weights (those below the smallest normal float set
    to zero, as :attr:`hybridloc.frontends.pf.weights.Weights.w`); returns ``(s, sum w^2)``.

    ``linear`` (the paper's form, ``beta`` 1): ``p_i = exp(log_i) exp(ll_i)`` (:func:`_linear_p`),
    ``s = sum p``, ``out_log_i = log(p_i / s)`` (as ``log_i + ll_i - log s`` where ``p_i`` and
    ``p_i / s`` are normal floats, ``-inf`` where the quotient is 0); when ``s`` is 0 or not
    finite nothing is written. Else log-sum-exp: ``a_i = log_i + beta ll_i``, ``p_i = exp(a_i -
    max a)``, ``out_log_i = a_i - (max a + log s)``. Either way ``w_i = p_i / s``, which is
    ``exp(out_log_i)`` to rounding."""
    n = len(log)
    m = 0.0
    if not linear:
        mx = np.full(CHUNKS, -np.inf)
        for ch in prange(CHUNKS):
            lo, hi = _chunk(ch, n)
            v = -np.inf
            for i in range(lo, hi):
                v = max(v, log[i] + beta * ll[i])
            mx[ch] = v
        m = mx.max()
    p = np.zeros(CHUNKS)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        acc = 0.0
        for i in range(lo, hi):
            q = _linear_p(log[i], ll[i]) if linear else np.exp(log[i] + beta * ll[i] - m)
            out_w[i] = q
            acc += q
        p[ch] = acc
    s = p.sum()
    if not (s > 0.0 and s < np.inf):
        return s, 0.0
    ls = np.log(s)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        acc = 0.0
        for i in range(lo, hi):
            r = out_w[i] / s
            if linear:
                v = log[i] + ll[i] - ls
                if _linear_exact(log[i], ll[i]) or v < LOG_TINY:   # numpy's rounding there
                    v = np.log(r) if r > 0.0 else -np.inf
            else:
                v = log[i] + beta * ll[i] - (m + ls)
            out_log[i] = v
            r = 0.0 if r < TINY else r
            out_w[i] = r
            acc += r * r
        p[ch] = acc
    return s, p.sum()


def _student_t_ll(m2, dof, out):
    """``out_i = -(dof + 6) / 2 log1p(m2_i / dof)`` (:func:`~..likelihood.relative_student_t`
    from the squared Mahalanobis norms; libm's ``log1p``, as numpy's)."""
    n = len(m2)
    c = -0.5 * (dof + 6)
    for ch in prange(CHUNKS):
        lo, hi = _chunk(ch, n)
        for i in range(lo, hi):
            out[i] = c * np.log1p(m2[i] / dof)


# numpy's ziggurat (``random_standard_normal`` in numpy's distributions.c; numba's copy of its
# tables): one 64-bit draw per normal, 8 bits for the strip, 1 for the sign, 52 for the abscissa;
# the ~1% of draws outside a strip's box go to the wedge or tail test, which take more draws.
_U1, _U8, _U9, _U11 = np.uint64(1), np.uint64(8), np.uint64(9), np.uint64(11)
_UFF, _M52 = np.uint64(0xFF), np.uint64(0x000FFFFFFFFFFFFF)
ZBLOCK = 4096
RAW_CHUNK = 1 << 18        # draws fetched at a time (2 MB; 4-7% faster than 1 MB, 8 MB 2x slower)


@njit(inline="always", **_jit)
def _unit(r):
    """numpy's ``next_double``: the top 53 bits of a draw, in [0, 1)."""
    return (r >> _U11) * (1.0 / 9007199254740992.0)


@njit(**_jit)
def _ziggurat_rejected(raw, p, x):
    """The wedge or tail test of the draw ``raw[p]`` whose box test failed (``x`` its abscissa
    with sign): ``(next p, value, 1)``, ``(next p, 0, 0)`` when the attempt is rejected, or
    ``(p, 0, -1)`` when the test needs draws beyond ``raw``."""
    r = raw[p]
    idx = np.intp(r & _UFF)
    rabs = (r >> _U9) & _M52
    q = p + 1
    if idx == 0:                                         # the tail beyond the base strip
        while True:
            if q + 2 > len(raw):
                return p, 0.0, -1
            xx = -_constants.ziggurat_nor_inv_r * np.log1p(-_unit(raw[q]))
            yy = -np.log1p(-_unit(raw[q + 1]))
            q += 2
            if yy + yy > xx * xx:
                v = _constants.ziggurat_nor_r + xx
                return q, (-v if (rabs >> _U8) & _U1 else v), 1
    if q + 1 > len(raw):
        return p, 0.0, -1
    fi = _constants.fi_double
    if (fi[idx - 1] - fi[idx]) * _unit(raw[q]) + fi[idx] < np.exp(-0.5 * x * x):
        return q + 1, x, 1
    return q + 1, 0.0, 0


@njit(inline="always", **_jit)
def _box(r):
    """The draw ``r``'s strip-box test: ``(abscissa with sign, accepted)``."""
    idx = np.intp(r & _UFF)
    rabs = (r >> _U9) & _M52
    x = float(np.int64(rabs)) * _constants.wi_double[idx]
    return (-x if (r >> _U8) & _U1 else x), rabs < _constants.ki_double[idx]


@njit(**_jit)
def _walk(raw, p, hi, out, q, qmax):
    """numpy's loop over the attempts that start at ``p, ...`` below ``hi``, filling
    ``out[q:qmax]``: ``(p, q, status)``, status -1 at an attempt that needs draws beyond
    ``raw`` (``p`` its first draw), else 0."""
    while p < hi and q < qmax:
        x, ok = _box(raw[p])
        if ok:
            out[q] = x
            q += 1
            p += 1
            continue
        p2, v, status = _ziggurat_rejected(raw, p, x)
        if status < 0:
            return p, q, -1
        if status > 0:
            out[q] = v
            q += 1
        p = p2
    return p, q, 0


def _ziggurat_blocks(raw, xa, cnt, end):
    """Each block of :data:`ZBLOCK` draws walked on its own as if an attempt started at its
    first draw: the box tests as one vectorized loop into ``xa``, then the walk that keeps the
    accepted values and runs the rejected ones' tests, compacting the block's outputs to its
    start (``xa[b0:b0 + cnt[b]]``); ``end[b]`` the first draw after its last attempt (-1 when
    an attempt needs draws beyond ``raw``)."""
    nr = len(raw)
    for b in prange(len(cnt)):
        b0 = b * ZBLOCK
        b1 = min(nr, b0 + ZBLOCK)
        rb, xb = raw[b0:b1], xa[b0:b1]
        ok = np.empty(b1 - b0, dtype=np.bool_)
        for k in range(b1 - b0):
            xb[k], ok[k] = _box(rb[k])
        p, q, status = b0, b0, 0
        while p < b1:
            if ok[p - b0]:
                xa[q] = xa[p]                 # q <= p: the compaction reads ahead of it
                q += 1
                p += 1
                continue
            p2, v, st = _ziggurat_rejected(raw, p, xa[p])
            if st < 0:
                status = -1
                break
            if st > 0:
                xa[q] = v
                q += 1
            p = p2
        cnt[b] = q - b0
        end[b] = p if status == 0 else -1


@njit(**_jit)
def _stitch(raw, xa, cnt, end, out, q, dst):
    """The true walk through the blocks: a block that the walk enters at its first draw has
    its outputs already, to be copied to ``out[dst[b]:]`` (:func:`_copy_blocks`); one it
    enters later (the last attempt before it took draws of it, about one block in a hundred),
    or whose outputs would pass ``out``'s end, or that ran out of draws, is walked again from
    where the walk is, into ``out`` (``dst[b] = -1``). Returns ``(p, q)`` as
    :func:`_ziggurat`."""
    nr, no, p = len(raw), len(out), 0
    dst[:] = -1
    for b in range(len(cnt)):
        if q >= no:
            break
        b0 = b * ZBLOCK
        c = cnt[b]
        if p == b0 and end[b] >= 0 and c <= no - q:
            dst[b] = q
            q += c
            p = end[b]
            continue
        p, q, status = _walk(raw, p, min(nr, b0 + ZBLOCK), out, q, no)
        if status < 0:
            break
    return p, q


def _copy_blocks(xa, cnt, dst, out):
    """``out[dst[b]:dst[b] + cnt[b]] = `` block ``b``'s outputs, where ``dst[b] >= 0``."""
    for b in prange(len(cnt)):
        d = dst[b]
        if d >= 0:
            b0 = b * ZBLOCK
            out[d:d + cnt[b]] = xa[b0:b0 + cnt[b]]


def _ziggurat(raw: np.ndarray, out: np.ndarray, q: int) -> tuple[int, int]:
    """Fill ``out[q:]`` from the draws ``raw``; returns ``(p, q)``: the draws used and the
    outputs filled, stopping at an attempt that needs draws beyond ``raw`` (``p`` its first).
    numpy's one loop, in blocks walked in parallel, then stitched (:func:`_stitch`) and
    copied in parallel: the same outputs from the same draws. Fewer draws than
    :data:`PARALLEL_MIN`: one serial walk."""
    nr = len(raw)
    if nr < PARALLEL_MIN:
        p, q, _ = _walk(raw, 0, nr, out, q, len(out))
        return p, q
    nb = -(-nr // ZBLOCK)
    xa = np.empty(nr)
    cnt, end, dst = (np.empty(nb, dtype=np.int64) for _ in range(3))
    ziggurat_blocks(raw, xa, cnt, end)
    p, q = _stitch(raw, xa, cnt, end, out, q, dst)
    copy_blocks(xa, cnt, dst, out)
    return p, q


# numpy's PCG64 (XSL-RR 128/64: ``s <- M s + inc`` mod 2^128, then the output of the new
# state) in lanes: lane ``l`` of a chunk makes the chunk's draws ``l, l + PCG_LANES, ...``,
# stepping by the jump ``s <- M^L s + inc (1 + M + ... + M^(L-1))``, so that the draws are the
# stream's, in order, in independent vectorized lanes. 128-bit products from 32-bit halves.
_U32, _U58, _U63, _U64 = np.uint64(32), np.uint64(58), np.uint64(63), np.uint64(64)
_M32, _ONE, _ZERO = np.uint64(0xFFFFFFFF), np.uint64(1), np.uint64(0)
PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645            # numpy's PCG_DEFAULT_MULTIPLIER_128
_PCG_MH, _PCG_ML = np.uint64(PCG_MULT >> 64), np.uint64(PCG_MULT & ((1 << 64) - 1))
PCG_LANES = 16
PCG_CHUNKS = 4


@njit(inline="always", **_jit)
def _affine128(sh, sl, ah, al, ch, cl):
    """``a s + c`` mod 2^128, each number as its (high, low) 64-bit halves."""
    a0, a1 = sl & _M32, sl >> _U32
    b0, b1 = al & _M32, al >> _U32
    p00, p01, p10 = a0 * b0, a0 * b1, a1 * b0
    mid = (p00 >> _U32) + (p01 & _M32) + (p10 & _M32)
    ph = a1 * b1 + (p01 >> _U32) + (p10 >> _U32) + (mid >> _U32) + sh * al + sl * ah
    pl = sl * al
    lo = pl + cl
    return ph + ch + (_ONE if lo < pl else _ZERO), lo


@njit(inline="always", **_jit)
def _xsl_rr(h, lo):
    x = h ^ lo
    r = h >> _U58
    return (x >> r) | (x << ((_U64 - r) & _U63))


def _pcg64_chunks(starts, bounds, inc, jump, out):
    """``out[bounds[c]:bounds[c+1]]``: the draws after the state ``starts[c]`` (rows of
    (high, low) halves); ``inc`` and ``jump`` (``M^L``, its increment) as halves too."""
    for c in prange(len(starts)):
        first, last = bounds[c], bounds[c + 1]
        lh = np.empty(PCG_LANES, np.uint64)
        ll = np.empty(PCG_LANES, np.uint64)
        sh, sl = starts[c, 0], starts[c, 1]
        for j in range(PCG_LANES):
            sh, sl = _affine128(sh, sl, _PCG_MH, _PCG_ML, inc[0], inc[1])
            lh[j], ll[j] = sh, sl
        rounds = (last - first) // PCG_LANES
        for k in range(rounds):
            base = first + k * PCG_LANES
            for j in range(PCG_LANES):
                h, lo = lh[j], ll[j]
                out[base + j] = _xsl_rr(h, lo)
                lh[j], ll[j] = _affine128(h, lo, jump[0], jump[1], jump[2], jump[3])
        base = first + rounds * PCG_LANES
        for j in range(last - base):
            out[base + j] = _xsl_rr(lh[j], ll[j])


def _halves(v: int) -> tuple[int, int]:
    return v >> 64, v & ((1 << 64) - 1)


_JUMPS: dict[int, np.ndarray] = {}
_SCRATCH = threading.local()


def _lane_jump(inc: int) -> np.ndarray:
    """``(M^L, inc (1 + M + ... + M^(L-1)))`` mod 2^128 as four 64-bit halves."""
    if inc not in _JUMPS:
        a, c, m = 1, 0, (1 << 128) - 1
        for _ in range(PCG_LANES):
            a, c = (a * PCG_MULT) & m, (c * PCG_MULT + inc) & m
        _JUMPS[inc] = np.array([*_halves(a), *_halves(c)], dtype=np.uint64)
    return _JUMPS[inc]


def raw_draws(bits: np.random.BitGenerator, n: int) -> np.ndarray:
    """``bits.random_raw(n)``: the same draws and the same state after. For numpy's PCG64
    the draws come from :data:`PCG_CHUNKS` chunks (their starting states by numpy's own
    ``advance``) of vectorized lanes, 2.3x faster than ``random_raw`` on 6 x 10^5 here."""
    if type(bits) is not np.random.PCG64 or n < PARALLEL_MIN:
        return bits.random_raw(n)
    state = bits.state
    inc = state["state"]["inc"]
    scratch = getattr(_SCRATCH, "bits", None)
    if scratch is None:
        scratch = _SCRATCH.bits = np.random.PCG64(0)
    bounds = np.array([c * n // PCG_CHUNKS for c in range(PCG_CHUNKS + 1)], dtype=np.int64)
    starts = np.empty((PCG_CHUNKS, 2), dtype=np.uint64)
    for c in range(PCG_CHUNKS):
        scratch.state = state
        scratch.advance(int(bounds[c]))
        starts[c] = _halves(scratch.state["state"]["state"])
    out = np.empty(n, dtype=np.uint64)
    pcg64_chunks(starts, bounds, np.array(_halves(inc), dtype=np.uint64), _lane_jump(inc), out)
    bits.advance(n)                     # numpy's own jump; it clears the buffered 32-bit half
    after = bits.state
    after["has_uint32"], after["uinteger"] = state["has_uint32"], state["uinteger"]
    bits.state = after
    return out


def standard_normal_fill(rng: np.random.Generator, out: np.ndarray) -> None:
    """``out[:] = rng.standard_normal(len(out))``, the same numbers, and the generator's state
    advanced alike: the raw 64-bit draws in bulk (:func:`raw_draws`, :data:`RAW_CHUNK` at a
    time), numpy's ziggurat on them here. Each output takes at least one draw, so asking for
    as many draws as outputs remain never takes one that numpy would not."""
    bits = rng.bit_generator
    n, q = len(out), 0
    raw = raw_draws(bits, min(n, RAW_CHUNK))
    while True:
        p, q = _ziggurat(raw, out, q)
        if q == n:
            return
        more = raw_draws(bits, min(n - q, RAW_CHUNK))
        raw = np.concatenate([raw[p:], more]) if p < len(raw) else more


def _systematic_indices(w, r, c, out):
    """Low-variance resampling's indices: ``out[j]`` is the first ``k`` with ``(r + j) / n <
    c[k]``, ``c`` the cumulative sum of ``w`` (filled here, sequentially, as numpy's
    ``cumsum``) with its last entry taken as 1 (``n = len(out)``): the indices of
    ``np.searchsorted(c, u, side="right")`` clipped to the last bin. The sum runs in order on
    one thread; the outputs in :data:`CHUNKS` chunks, each starting from a binary search of
    its first ``u``, then merging (the same comparisons, so the same indices)."""
    n, nw = len(out), len(w)
    last = nw - 1
    acc = 0.0
    for k in range(nw):
        acc += w[k]
        c[k] = acc
    c[last] = 1.0
    for ch in prange(CHUNKS):
        j0, j1 = _chunk(ch, n)
        if j0 >= j1:
            continue
        u = (r + j0) / n
        lo, hi = 0, last                      # the first k with c[k] > u lies in [lo, hi]
        while lo < hi:
            mid = (lo + hi) // 2
            if c[mid] <= u:
                lo = mid + 1
            else:
                hi = mid
        k = lo
        for j in range(j0, j1):
            u = (r + j) / n
            while k < last and c[k] <= u:
                k += 1
            out[j] = k


def systematic_indices(w: np.ndarray, r: float, out: np.ndarray) -> None:
    """:func:`_systematic_indices` (its cumulative sums in a scratch array); ``w`` float64
    contiguous, ``out`` int64."""
    systematic_indices_k(len(out), w, r, np.empty(len(w)), out)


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
local_range_at_k = _Kernel(_local_range_at)
retract_scaled_at_k = _Kernel(_retract_scaled_at)
gather_k = _Kernel(_gather)
pcg64_chunks = _compiled(_pcg64_chunks, True)   # called from PARALLEL_MIN draws up
ziggurat_blocks = _compiled(_ziggurat_blocks, True)
copy_blocks = _compiled(_copy_blocks, True)
paper_moments_k = _Kernel(_paper_moments)
systematic_indices_k = _Kernel(_systematic_indices)
reweigh_k = _Kernel(_reweigh)
student_t_ll_k = _Kernel(_student_t_ll)


def _dispatchers() -> list:
    return [d for k in globals().values() if isinstance(k, _Kernel)
            for d in (k.serial, k.parallel)] + [_walk, _stitch, ziggurat_blocks,
                                                     copy_blocks, pcg64_chunks]


def warm_up() -> tuple[float, int, int]:
    """Compile (or load from numba's on-disk cache) every kernel, serial and parallel, for the
    float64 C-contiguous arrays the engine passes; returns ``(seconds, compilations, kernels
    that compiled nothing)``."""
    t0 = time.perf_counter()

    def misses(d) -> int:
        return sum(d.stats.cache_misses.values())

    before = {id(d): misses(d) for d in _dispatchers()}
    n = 4
    R = np.tile(np.eye(3), (n, 1, 1))
    t = np.zeros((n, 3))
    Ro, to = np.empty_like(R), np.empty_like(t)
    noise, W, w = np.zeros((n, 6)), np.eye(6), np.full(n, 1.0 / n)
    I3, z3, z6 = np.eye(3), np.zeros(3), np.zeros(6)
    rv, m2, out6 = np.empty((n, 3)), np.empty(n), np.empty((n, 6))
    for k in (paper_motion_k, body_motion_k, retract_rows_k, local_rows_k, relative_residual_k,
              relative_m2_k, paper_twist_m2_k, so3_log_rows_k, se3_log_rows_k, so3_exp_rows_k,
              chart_moments_k, paper_moments_k, local_range_at_k,
              retract_scaled_at_k, gather_k, reweigh_k, student_t_ll_k, systematic_indices_k):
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
            elif k is local_range_at_k:
                f(I3, z3, R, t, np.zeros(n, dtype=np.int64), np.empty(n, dtype=np.int64),
                  np.empty(6), np.empty(6))
            elif k is retract_scaled_at_k:
                f(R, t, np.zeros(n, dtype=np.int64), noise, np.ones(6), Ro, to)
            elif k is gather_k:
                f(R, t, np.zeros(n, dtype=np.int64), Ro, to)
            elif k is reweigh_k:
                f(np.log(w), np.zeros(n), 1.0, True, np.empty(n), np.empty(n))
            elif k is student_t_ll_k:
                f(np.zeros(n), 4.0, np.empty(n))
            elif k is systematic_indices_k:
                f(w, 0.5, np.empty(n), np.empty(n, dtype=np.int64))
            else:
                f(t, rv, w, np.empty(6), np.empty((6, 6)))
    u = np.zeros(4, dtype=np.uint64)
    pcg64_chunks(u.reshape(2, 2), np.array([0, 2, 4]), u[:2], u, np.empty(n, dtype=np.uint64))
    standard_normal_fill(np.random.default_rng(0), np.empty(PARALLEL_MIN))   # both walks
    ds = _dispatchers()
    compiled = sum(misses(d) - before[id(d)] for d in ds)     # a kernel may compile twice
    ready = sum(misses(d) == before[id(d)] for d in ds)       # loaded, or in memory already
    return time.perf_counter() - t0, compiled, ready
