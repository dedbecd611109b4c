"""SO(3)/SE(3) toolkit against gtsam's Rot3 / Pose3 (the independent reference)."""
from __future__ import annotations

import gtsam
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridloc.lie import geometry as G

TOL = 1e-9


def rotvecs(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random rotation vectors: generic, tiny (< 1e-6 rad) and within 1e-6 of pi."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    k = n // 3
    angle = np.concatenate([rng.uniform(0, np.pi, n - 2 * k),
                            10 ** rng.uniform(-12, -6, k),
                            np.pi - 10 ** rng.uniform(-9, -6, k)])
    return axis * angle[:, None]


def poses(rng, n):
    w = rotvecs(rng, n)
    t = rng.normal(scale=3.0, size=(n, 3))
    return G.so3_exp(w), t, w


def gt_pose(R, t):
    return gtsam.Pose3(gtsam.Rot3(R), gtsam.Point3(*t))


def test_hat_vee_cross(rng):
    w, u = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    assert np.allclose(G.hat(w) @ u[..., None], np.cross(w, u)[..., None])
    assert np.allclose(G.vee(G.hat(w)), w)


def test_so3_exp_log_equal_gtsam(rng):
    R, _, w = poses(rng, 300)
    for i in range(len(w)):
        Rg = gtsam.Rot3.Expmap(w[i]).matrix()
        assert np.abs(R[i] - Rg).max() < TOL
        lg = gtsam.Rot3.Logmap(gtsam.Rot3(Rg))
        assert np.abs(G.so3_log(R[i:i + 1])[0] - lg).max() < TOL, (i, np.linalg.norm(w[i]))
    # and log inverts exp (modulo the antipodal sign at exactly pi, excluded here)
    assert np.abs(G.so3_log(R) - w).max() < 1e-8


def test_se3_exp_log_equal_gtsam(rng):
    R, t, w = poses(rng, 300)
    xi = np.concatenate([w, rng.normal(size=(len(w), 3))], 1)
    Re, te = G.se3_exp(xi)
    lg = G.se3_log(R, t)
    for i in range(len(xi)):
        p = gtsam.Pose3.Expmap(xi[i])
        assert np.abs(G.as_matrix(Re[i], te[i]) - p.matrix()).max() < TOL
        ref = gtsam.Pose3.Logmap(gt_pose(R[i], t[i]))
        assert np.abs(lg[i] - ref).max() < 1e-8 * max(1, np.abs(ref).max()), i


def test_compose_inverse_between_adjoint_equal_gtsam(rng):
    Ra, ta, _ = poses(rng, 100)
    Rb, tb, _ = poses(rng, 100)
    C = G.as_matrix(*G.compose(Ra, ta, Rb, tb))
    I = G.as_matrix(*G.inverse(Ra, ta))
    B = G.as_matrix(*G.between(Ra, ta, Rb, tb))
    A = G.adjoint(Ra, ta)
    L = G.local_coordinates(Ra, ta, Rb, tb)
    for i in range(100):
        a, b = gt_pose(Ra[i], ta[i]), gt_pose(Rb[i], tb[i])
        assert np.abs(C[i] - a.compose(b).matrix()).max() < TOL
        assert np.abs(I[i] - a.inverse().matrix()).max() < TOL
        assert np.abs(B[i] - a.between(b).matrix()).max() < TOL
        assert np.abs(A[i] - a.AdjointMap()).max() < TOL
        ref = a.localCoordinates(b)
        assert np.abs(L[i] - ref).max() < 1e-8 * max(1, np.abs(ref).max())


def test_retract_equals_gtsam(rng):
    R, t, _ = poses(rng, 50)
    xi = rng.normal(scale=0.5, size=(50, 6))
    Rr, tr = G.retract(R, t, xi)
    for i in range(50):
        ref = gt_pose(R[i], t[i]).retract(xi[i]).matrix()
        assert np.abs(G.as_matrix(Rr[i], tr[i]) - ref).max() < TOL


@settings(max_examples=200, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-1.55, 1.55), st.floats(-np.pi, np.pi))
def test_euler_eq2_equals_gtsam_and_round_trips(roll, pitch, yaw):
    R = G.euler_zyx_to_matrix(np.array([roll, pitch, yaw]))
    assert np.abs(R - gtsam.Rot3.Ypr(yaw, pitch, roll).matrix()).max() < TOL
    assert np.abs(R - gtsam.Rot3.RzRyRx(roll, pitch, yaw).matrix()).max() < TOL
    rpy = G.matrix_to_euler_zyx(R)
    assert np.abs(G.wrap_angle(rpy - [roll, pitch, yaw])).max() < 1e-8


def test_quaternions_equal_gtsam_both_orders(rng):
    R, _, _ = poses(rng, 60)
    qw = G.matrix_to_quat_wxyz(R)
    qx = G.matrix_to_quat_xyzw(R)
    for i in range(60):
        q = gtsam.Rot3(R[i]).toQuaternion()
        ref = np.array([q.w(), q.x(), q.y(), q.z()])
        ref *= np.sign(ref[0]) if ref[0] != 0 else 1
        assert np.abs(qw[i] - ref).max() < 1e-8
        assert np.abs(qx[i] - np.r_[ref[1:], ref[0]]).max() < 1e-8
        assert np.abs(G.quat_wxyz_to_matrix(ref) - R[i]).max() < TOL
        assert np.abs(G.quat_xyzw_to_matrix(qx[i]) - R[i]).max() < TOL
        Rg = gtsam.Rot3.Quaternion(*ref).matrix()
        assert np.abs(Rg - R[i]).max() < TOL


def test_project_to_so3(rng):
    R, _, _ = poses(rng, 20)
    noisy = R + rng.normal(scale=1e-3, size=R.shape)
    P = G.project_to_so3(noisy)
    assert np.abs(np.swapaxes(P, 1, 2) @ P - np.eye(3)).max() < 1e-12
    assert np.all(np.linalg.det(P) > 0)
    assert np.abs(P - R).max() < 5e-3
    assert np.abs(G.project_to_so3(R) - R).max() < 1e-12


def test_left_jacobian_is_derivative_of_exp(rng):
    """V(w) v is the translation of Exp([w, v]); its inverse inverts it (finite reference)."""
    w = rotvecs(rng, 30)
    V = G.so3_left_jacobian(w)
    assert np.abs(V @ G.so3_left_jacobian_inv(w) - np.eye(3)).max() < 1e-8
    # series definition sum hat(w)^k / (k+1)! for moderate angles
    W = G.hat(w[:5])
    S = np.eye(3) + 0 * W
    term = np.eye(3) + 0 * W
    for k in range(1, 40):
        term = term @ W / (k + 1)
        S = S + term
    assert np.abs(S - V[:5]).max() < 1e-9


def test_paper_converters_are_named_and_invert():
    xi = np.arange(6.0)
    assert np.array_equal(G.gtsam_to_paper_order(xi), [3, 4, 5, 0, 1, 2])
    assert np.array_equal(G.paper_to_gtsam_order(G.gtsam_to_paper_order(xi)), xi)
    c = np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6])
    R, t = G.xyzrpy_to_pose(c)
    assert np.allclose(G.pose_to_xyzrpy(R, t), c)
    R2, t2 = G.se3_exp(G.paper_to_gtsam_order(G.paper_twist(R, t)))
    assert np.allclose(R2, R) and np.allclose(t2, t)


def test_batched_shapes():
    w = np.zeros((4, 5, 3))
    assert G.so3_exp(w).shape == (4, 5, 3, 3)
    assert G.se3_log(G.so3_exp(w), np.zeros((4, 5, 3))).shape == (4, 5, 6)
    assert G.adjoint(np.broadcast_to(np.eye(3), (2, 3, 3)), np.zeros((2, 3))).shape == (2, 6, 6)


def test_compose_with_covariance_against_finite_differences(rng):
    """The covariance of x*U: the Jacobian of d -> Log((xU)^-1 x Exp(d) U), by central
    differences, carries P; Q is added."""
    R, t = G.so3_exp(rng.normal(size=3)), rng.normal(size=3)
    UR, Ut = G.so3_exp(rng.normal(size=3) * 0.5), rng.normal(size=3)
    L = rng.normal(size=(6, 6))
    P, Q = L @ L.T, np.diag(rng.uniform(0.1, 1.0, 6))
    R2, t2, P2 = G.compose_with_covariance(R, t, P, UR, Ut, Q)
    Rc, tc = G.compose(R, t, UR, Ut)
    assert np.allclose(R2, Rc) and np.allclose(t2, tc)
    J, h = np.zeros((6, 6)), 1e-6
    for i in range(6):
        d = np.zeros(6)
        d[i] = h
        f = [G.local_coordinates(R2, t2, *G.compose(*G.retract(R, t, s * d), UR, Ut))
             for s in (1, -1)]
        J[:, i] = (f[0] - f[1]) / (2 * h)
    np.testing.assert_allclose(P2, J @ P @ J.T + Q, rtol=1e-6, atol=1e-6)
