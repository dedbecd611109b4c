"""Batched SO(3) and SE(3) in float64, equal to gtsam's ``Rot3`` / ``Pose3``.

Conventions (the only ones in the public API):

* A pose is a pair ``(R, t)`` with ``R`` of shape ``(..., 3, 3)`` and ``t`` of shape ``(..., 3)``;
  it maps body coordinates to world coordinates, ``p_world = R @ p_body + t`` (for a camera:
  camera-to-world, as TUM stores it).
* A tangent vector is gtsam's ``xi = [omega, v]`` of shape ``(..., 6)``: rotation first, in the
  body frame, so that ``retract(x, xi) = x * Exp(xi)`` and
  ``local(a, b) = Log(a^-1 * b)`` (gtsam's ``Pose3.localCoordinates`` with the Expmap chart).
* Covariances of poses are 6x6 in that chart: ``x = mean * Exp(xi)``, ``xi ~ N(0, P)``.

The paper's vectors (``[x, y, z, roll, pitch, yaw]``, translation first) appear only through the
named converters at the bottom of this module.

Every function is vectorized over leading dimensions; none loops over poses in Python.

The functions a particle filter step needs (products, Exp/Log, Euler angles, composition,
between, retract, local coordinates, the paper's twist) also take torch tensors: a tensor
argument keeps its device and dtype (float32 or float64), other arguments are converted to it,
and the result is a tensor. Everything else is numpy float64 only.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybridloc.lie.arrays import as_array as _arr
from hybridloc.lie.arrays import as_arrays as _arrays
from hybridloc.lie.arrays import empty as _empty
from hybridloc.lie.arrays import eye3 as _eye3
from hybridloc.lie.arrays import is_tensor as _is_tensor
from hybridloc.lie.arrays import namespace as _xp
from hybridloc.lie.arrays import torch_module as _torch

Array = NDArray[np.float64]

# Below this angle (rad) the closed forms are replaced by Taylor series accurate to ~1e-18 in
# float64; in float32 the closed forms lose digits to cancellation much earlier (1 - cos t), so
# the series (truncation error below 1e-9 there) take over below 0.1.
SMALL_ANGLE = 1e-3
SMALL_ANGLE_F32 = 0.1
#: Above this angle (cos < NEAR_PI_COS) the rotation axis is read from the symmetric part.
NEAR_PI_COS = -0.9


def _f64(x: ArrayLike) -> Array:
    return np.asarray(x, dtype=np.float64)


def _small(x) -> float:
    if type(x) is np.ndarray or not _is_tensor(x):
        return SMALL_ANGLE                             # numpy here is always float64
    return SMALL_ANGLE if x.dtype is _torch().float64 else SMALL_ANGLE_F32


# ----------------------------------------------------------------------------------------- SO(3)

def hat(w: ArrayLike) -> Array:
    """Skew-symmetric matrix of ``w`` (..., 3) -> (..., 3, 3), ``hat(w) @ u == cross(w, u)``."""
    w = _f64(w)
    out = np.zeros(w.shape[:-1] + (3, 3))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -z, y, -x
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = z, -y, x
    return out


def cross(a: ArrayLike, b: ArrayLike) -> Array:
    """Cross product over the last axis (..., 3), broadcasting."""
    a, b = _arrays(a, b)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return _xp(a).stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def dot3(a: ArrayLike, b: ArrayLike) -> Array:
    """Dot product over a last axis of length 3 (faster than a reduction over a tiny axis)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _trace(R: Array) -> Array:
    return R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]


def matmul(A: ArrayLike, B: ArrayLike) -> Array:
    """``A @ B`` for stacks of 3x3 matrices; one BLAS product when either side is a single
    matrix (numpy's batched matmul loops over the stack)."""
    A, B = _arrays(A, B)
    xp = _xp(A)
    if A.ndim == 2 and B.ndim > 2:
        if xp is not np:                          # torch makes this one matrix product itself
            return xp.einsum("ij,...jk->...ik", A, B)
        Bt = xp.swapaxes(B, -1, -2)
        return xp.swapaxes((Bt.reshape(-1, 3) @ A.T).reshape(Bt.shape), -1, -2)
    if B.ndim == 2 and A.ndim > 2:
        return (A.reshape(-1, 3) @ B).reshape(A.shape)
    return A @ B


def matvec(A: ArrayLike, v: ArrayLike) -> Array:
    """``A @ v`` for stacks of 3x3 matrices and 3-vectors, broadcasting."""
    A, v = _arrays(A, v)
    if A.ndim == 2:
        return v @ A.T
    return _xp(A).einsum("...ij,...j->...i", A, v)


def vee(W: ArrayLike) -> Array:
    """Inverse of :func:`hat` for skew-symmetric (..., 3, 3) -> (..., 3) (antisymmetric part)."""
    W = _arr(W)
    return 0.5 * _xp(W).stack([W[..., 2, 1] - W[..., 1, 2],
                           W[..., 0, 2] - W[..., 2, 0],
                           W[..., 1, 0] - W[..., 0, 1]], -1)


def _angle_coeffs(theta: Array) -> tuple[Array, Array, Array]:
    """``a = sin t / t``, ``b = (1 - cos t) / t^2``, ``c = (t - sin t) / t^3``, stable at 0."""
    xp = _xp(theta)
    small = theta < _small(theta)
    t = xp.where(small, 1.0, theta)
    t2 = theta * theta
    a = xp.where(small, 1 - t2 / 6 + t2 * t2 / 120, xp.sin(t) / t)
    b = xp.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - xp.cos(t)) / (t * t))
    c = xp.where(small, 1 / 6 - t2 / 120 + t2 * t2 / 5040, (t - xp.sin(t)) / (t * t * t))
    return a, b, c


def so3_exp(w: ArrayLike) -> Array:
    """Rotation matrix of a rotation vector (axis times angle, rad): (..., 3) -> (..., 3, 3).

    Rodrigues: ``R = cos(t) I + (sin t / t) hat(w) + ((1 - cos t) / t^2) w w^T``.
    """
    w = _arr(w)
    xp = _xp(w)
    theta = xp.sqrt(dot3(w, w))
    a, b, _ = _angle_coeffs(theta)
    c = xp.cos(theta)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    ax, ay, az = a * x, a * y, a * z
    out = _empty(w.shape[:-1] + (3, 3), w)
    out[..., 0, 0] = c + b * x * x
    out[..., 0, 1] = bxy - az
    out[..., 0, 2] = bxz + ay
    out[..., 1, 0] = bxy + az
    out[..., 1, 1] = c + b * y * y
    out[..., 1, 2] = byz - ax
    out[..., 2, 0] = bxz - ay
    out[..., 2, 1] = byz + ax
    out[..., 2, 2] = c + b * z * z
    return out


def _left_jacobian_apply(w: Array, v: Array, inverse: bool) -> Array:
    """``V(w) v`` or ``V(w)^-1 v`` without forming matrices, using
    ``hat(w)^2 v = w (w . v) - |w|^2 v``."""
    t2 = dot3(w, w)
    theta = _xp(w).sqrt(t2)
    wxv = cross(w, v)
    ww_v = w * dot3(w, v)[..., None] - t2[..., None] * v
    if inverse:
        d = _jinv_coeff(theta)
        return v - 0.5 * wxv + d[..., None] * ww_v
    _, b, c = _angle_coeffs(theta)
    return v + b[..., None] * wxv + c[..., None] * ww_v


def _jinv_coeff(theta: Array) -> Array:
    xp = _xp(theta)
    small = theta < _small(theta)
    t = xp.where(small, 1.0, theta)
    t2 = theta * theta
    return xp.where(small, 1 / 12 + t2 / 720 + t2 * t2 / 30240,
                    (1 - t * xp.sin(t) / (2 * (1 - xp.cos(t)))) / (t * t))


def so3_log(R: ArrayLike) -> Array:
    """Rotation vector of a rotation matrix, angle in [0, pi]: (..., 3, 3) -> (..., 3).

    Stable near 0 (series) and near pi (axis from the symmetric part, sign from the skew part).
    """
    R = _arr(R)
    xp = _xp(R)
    s = vee(R)                                    # sin(theta) * axis
    cos = xp.clip((_trace(R) - 1) / 2, -1.0, 1.0)
    sin = xp.sqrt(dot3(s, s))
    theta = xp.arctan2(sin, cos)
    small = theta < _small(theta)
    t2 = theta * theta
    ratio = xp.where(small, 1 + t2 / 6 + 7 * t2 * t2 / 360,
                     theta / xp.where(small, 1.0, xp.clip(sin, 1e-300, None)))
    w = ratio[..., None] * s
    near_pi = cos < NEAR_PI_COS
    if xp.any(near_pi):
        Rp, sp, cp, tp = R[near_pi], s[near_pi], cos[near_pi], theta[near_pi]
        B = 0.5 * (Rp + xp.swapaxes(Rp, -1, -2)) - cp[:, None, None] * _eye3(R)
        diag = xp.stack([B[:, 0, 0], B[:, 1, 1], B[:, 2, 2]], -1)
        k = xp.argmax(diag, -1)
        rows = xp.arange(len(k)) if xp is np else xp.arange(len(k), device=R.device)
        col = B[rows, :, k]                                        # (1-c) a a_k
        axis = col / xp.sqrt((1 - cp) * diag[rows, k])[:, None]
        sign = xp.where(dot3(axis, sp) < 0, -1.0, 1.0)
        w[near_pi] = (sign * tp)[:, None] * axis
    return w


def so3_left_jacobian(w: ArrayLike) -> Array:
    """Left Jacobian ``V(w) = sum_k hat(w)^k / (k+1)!`` of SO(3): (..., 3) -> (..., 3, 3).

    It is the matrix with ``SE3 Exp([w, v]).t = V(w) v``.
    """
    w = _f64(w)
    theta = np.linalg.norm(w, axis=-1)
    _, b, c = _angle_coeffs(theta)
    W = hat(w)
    return np.eye(3) + b[..., None, None] * W + c[..., None, None] * (W @ W)


def so3_left_jacobian_inv(w: ArrayLike) -> Array:
    """Inverse of :func:`so3_left_jacobian`, stable at 0 and at pi: (..., 3) -> (..., 3, 3)."""
    w = _f64(w)
    d = _jinv_coeff(np.linalg.norm(w, axis=-1))
    W = hat(w)
    return np.eye(3) - 0.5 * W + d[..., None, None] * (W @ W)


def project_to_so3(M: ArrayLike) -> Array:
    """Nearest rotation (Frobenius norm) to each (..., 3, 3) matrix, by SVD with det fixed to +1."""
    M = _f64(M)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def rotation_angle(R: ArrayLike) -> Array:
    """Rotation angle in [0, pi] of each (..., 3, 3) rotation, accurate at 0 and at pi."""
    R = _f64(R)
    sin = np.linalg.norm(vee(R), axis=-1)
    cos = (_trace(R) - 1) / 2
    return np.arctan2(sin, cos)


# ----------------------------------------------------------------------- Euler angles (eq. 2)

def euler_zyx_to_matrix(rpy: ArrayLike) -> Array:
    """The paper's eq. (2): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; ``rpy = [roll, pitch, yaw]``.

    (..., 3) -> (..., 3, 3); equals ``gtsam.Rot3.Ypr(yaw, pitch, roll)`` and
    ``gtsam.Rot3.RzRyRx(roll, pitch, yaw)``.
    """
    rpy = _arr(rpy)
    xp = _xp(rpy)
    cr, sr = xp.cos(rpy[..., 0]), xp.sin(rpy[..., 0])
    cp, sp = xp.cos(rpy[..., 1]), xp.sin(rpy[..., 1])
    cy, sy = xp.cos(rpy[..., 2]), xp.sin(rpy[..., 2])
    out = _empty(rpy.shape[:-1] + (3, 3), rpy)
    out[..., 0, 0] = cy * cp
    out[..., 0, 1] = cy * sp * sr - sy * cr
    out[..., 0, 2] = cy * sp * cr + sy * sr
    out[..., 1, 0] = sy * cp
    out[..., 1, 1] = sy * sp * sr + cy * cr
    out[..., 1, 2] = sy * sp * cr - cy * sr
    out[..., 2, 0] = -sp
    out[..., 2, 1] = cp * sr
    out[..., 2, 2] = cp * cr
    return out


def matrix_to_euler_zyx(R: ArrayLike) -> Array:
    """Inverse of :func:`euler_zyx_to_matrix`: (..., 3, 3) -> ``[roll, pitch, yaw]`` (..., 3).

    Pitch in [-pi/2, pi/2], roll and yaw in (-pi, pi]; undefined at gimbal lock (|pitch| = pi/2).
    """
    R = _f64(R)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 2, 1], R[..., 2, 2]))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


# -------------------------------------------------------------------------------- quaternions

def quat_wxyz_to_matrix(q: ArrayLike) -> Array:
    """Rotation of a unit quaternion ``[w, x, y, z]`` (..., 4) -> (..., 3, 3); q is normalized."""
    q = _f64(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat_wxyz(R: ArrayLike) -> Array:
    """Unit quaternion ``[w, x, y, z]`` with ``w >= 0`` of each rotation (..., 3, 3) -> (..., 4)."""
    w = so3_log(R)
    theta = np.linalg.norm(w, axis=-1)
    small = theta < SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    half_sinc = np.where(small, 0.5 - theta * theta / 48, np.sin(t / 2) / t)
    return np.concatenate([np.cos(theta / 2)[..., None], half_sinc[..., None] * w], -1)


def quat_xyzw_to_matrix(q: ArrayLike) -> Array:
    """Rotation of a unit quaternion in TUM / scipy order ``[x, y, z, w]`` (..., 4)."""
    q = _f64(q)
    return quat_wxyz_to_matrix(np.concatenate([q[..., 3:4], q[..., :3]], -1))


def matrix_to_quat_xyzw(R: ArrayLike) -> Array:
    """Unit quaternion ``[x, y, z, w]`` (TUM order) with ``w >= 0`` of each rotation."""
    q = matrix_to_quat_wxyz(R)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


# ----------------------------------------------------------------------------------------- SE(3)

def compose(Ra: ArrayLike, ta: ArrayLike, Rb: ArrayLike, tb: ArrayLike) -> tuple[Array, Array]:
    """``a * b``: ``(Ra Rb, Ra tb + ta)``; broadcasts over leading dimensions."""
    Ra, ta, Rb, tb = _arrays(Ra, ta, Rb, tb)
    return matmul(Ra, Rb), matvec(Ra, tb) + ta


def inverse(R: ArrayLike, t: ArrayLike) -> tuple[Array, Array]:
    """``x^-1 = (R^T, -R^T t)``."""
    R, t = _arrays(R, t)
    Rt = _xp(R).swapaxes(R, -1, -2)
    return Rt, -matvec(Rt, t)


def between(Ra: ArrayLike, ta: ArrayLike, Rb: ArrayLike, tb: ArrayLike) -> tuple[Array, Array]:
    """``a^-1 * b`` (gtsam ``a.between(b)``): b expressed in a's frame."""
    Ri, ti = inverse(Ra, ta)
    return compose(Ri, ti, Rb, tb)


def se3_exp(xi: ArrayLike) -> tuple[Array, Array]:
    """gtsam ``Pose3.Expmap``: ``xi = [omega, v]`` (..., 6) -> ``(R, t)``, ``t = V(omega) v``."""
    xi = _arr(xi)
    w, v = xi[..., :3], xi[..., 3:]
    return so3_exp(w), _left_jacobian_apply(w, v, inverse=False)


def se3_log(R: ArrayLike, t: ArrayLike, omega: ArrayLike | None = None) -> Array:
    """gtsam ``Pose3.Logmap``: ``(R, t)`` -> ``xi = [omega, v]`` (..., 6).

    ``omega``: ``so3_log(R)`` when the caller has it already (it is not recomputed)."""
    R, t = _arrays(R, t)
    w = so3_log(R) if omega is None else _arrays(omega, R)[0]
    xp = _xp(w)
    t = xp.broadcast_to(t, w.shape)
    return xp.concatenate([w, _left_jacobian_apply(w, t, inverse=True)], -1)


def retract(R: ArrayLike, t: ArrayLike, xi: ArrayLike) -> tuple[Array, Array]:
    """``x * Exp(xi)`` (gtsam ``Pose3.retract`` with the Expmap chart), xi body-frame [omega, v]."""
    dR, dt = se3_exp(xi)
    return compose(R, t, dR, dt)


def local_coordinates(Ra: ArrayLike, ta: ArrayLike, Rb: ArrayLike, tb: ArrayLike) -> Array:
    """``Log(a^-1 * b)`` (gtsam ``a.localCoordinates(b)``), [omega, v] in a's body frame."""
    return se3_log(*between(Ra, ta, Rb, tb))


def adjoint(R: ArrayLike, t: ArrayLike) -> Array:
    """gtsam ``Pose3.AdjointMap`` for ``[omega, v]``: ``[[R, 0], [hat(t) R, R]]`` (..., 6, 6).

    ``Ad_x @ xi`` maps a body-frame tangent at x to the world frame:
    ``x * Exp(xi) = Exp(Ad_x xi) * x``; a body covariance P becomes ``Ad P Ad^T``.
    """
    R, t = _f64(R), _f64(t)
    out = np.zeros(R.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = hat(t) @ R
    return out


def compose_with_covariance(R: ArrayLike, t: ArrayLike, P: ArrayLike, UR: ArrayLike,
                            Ut: ArrayLike, Q: ArrayLike) -> tuple[Array, Array, Array]:
    """``x * U`` with x's body covariance P carried along and U's Q added (gtsam chart):
    ``Ad(U^-1) P Ad(U^-1)^T + Q``, to first order."""
    A = adjoint(*inverse(UR, Ut))
    R2, t2 = compose(R, t, UR, Ut)
    return R2, t2, A @ _f64(P) @ np.swapaxes(A, -1, -2) + _f64(Q)


def as_matrix(R: ArrayLike, t: ArrayLike) -> Array:
    """Homogeneous (..., 4, 4) matrices from ``(R, t)``."""
    R, t = _f64(R), _f64(t)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def from_matrix(T: ArrayLike) -> tuple[Array, Array]:
    """``(R, t)`` from homogeneous (..., 4, 4) matrices (copies)."""
    T = _f64(T)
    return T[..., :3, :3].copy(), T[..., :3, 3].copy()


# ---------------------------------------------------------------------------- gtsam bridging

def to_pose3(R: ArrayLike, t: ArrayLike):
    """One ``gtsam.Pose3`` from a single ``(R (3,3), t (3,))``."""
    import gtsam
    return gtsam.Pose3(gtsam.Rot3(_f64(R)), gtsam.Point3(*_f64(t)))


def to_essential(R: ArrayLike, d: ArrayLike):
    """One ``gtsam.EssentialMatrix`` of a relative pose's rotation ``R`` and translation
    direction ``d`` (camera b in camera a): ``E = [d]x R``, ``p_a^T E p_b = 0``."""
    import gtsam
    return gtsam.EssentialMatrix(gtsam.Rot3(_f64(R)), gtsam.Unit3(_f64(d)))


def from_pose3(p) -> tuple[Array, Array]:
    """``(R, t)`` of one ``gtsam.Pose3``."""
    return np.array(p.rotation().matrix()), np.array(p.translation())


# ------------------------------------------------------------ the paper's coordinates (named)

def gtsam_to_paper_order(xi: ArrayLike) -> Array:
    """``[omega, v]`` -> ``[v, omega]`` (translation first, as the paper and pypose order it)."""
    xi = _arr(xi)
    return _xp(xi).concatenate([xi[..., 3:], xi[..., :3]], -1)


def paper_to_gtsam_order(xi_paper: ArrayLike) -> Array:
    """``[v, omega]`` -> gtsam's ``[omega, v]``."""
    return gtsam_to_paper_order(xi_paper)


def paper_twist(R: ArrayLike, t: ArrayLike, omega: ArrayLike | None = None) -> Array:
    """The paper's twist coordinates of a pose: the SE(3) log, translation first ``[v, omega]``.

    ``omega``: ``so3_log(R)`` when the caller has it already."""
    return gtsam_to_paper_order(se3_log(R, t, omega))


def pose_to_xyzrpy(R: ArrayLike, t: ArrayLike) -> Array:
    """The paper's state vector ``[x, y, z, roll, pitch, yaw]`` (eq. 2 angles), (..., 6)."""
    return np.concatenate([_f64(t), matrix_to_euler_zyx(R)], -1)


def xyzrpy_to_pose(c: ArrayLike) -> tuple[Array, Array]:
    """Inverse of :func:`pose_to_xyzrpy`: ``[x, y, z, roll, pitch, yaw]`` -> ``(R, t)``."""
    c = _f64(c)
    return euler_zyx_to_matrix(c[..., 3:]), c[..., :3].copy()


def wrap_angle(a: ArrayLike) -> Array:
    """Angles wrapped to [-pi, pi)."""
    a = _arr(a)
    xp = _xp(a)
    mod = np.mod if xp is np else xp.remainder
    return mod(a + np.pi, 2 * np.pi) - np.pi
