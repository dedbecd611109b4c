"""The renderer's geometry, proved three ways: a painted 3D point appears at its pinhole
projection (TUM camera convention), warping one frame into another through depth and the
ground-truth poses reproduces it, and SIFT matches give the ground-truth relative rotation."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from hybridloc.io.camera import FREIBURG1, Camera
from hybridloc.lie import geometry as G
from hybridloc.simulation.poses import look_at
from hybridloc.simulation.render import TEXELS_PER_M, Renderer, make_room

CAM = Camera(320, 240, 258.65, 258.25, 159.05, 127.4)


@pytest.fixture(scope="module")
def room():
    return make_room(3)


def pose(p, target, roll=0.0):
    R = look_at(np.array([p], float), np.array([target], float))[0]
    return R @ G.so3_exp(np.array([0, 0, roll])), np.array(p, float)


def test_painted_point_projects_where_the_renderer_draws_it(room):
    """Paint a marker into the texture of the x = hi wall at a known world point X; its image
    centroid is the pinhole projection u = fx x/z + cx, v = fy y/z + cy of X in the camera frame
    (x right, y down, z forward, camera-to-world pose)."""
    wall = next(i for i, f in enumerate(room.faces[:6]) if f.axis == 0 and f.c == room.hi[0])
    f = room.faces[wall]
    X = np.array([room.hi[0], 0.7, 1.6])                  # on the wall
    col = int((X[f.a] - f.lo[0]) * TEXELS_PER_M)
    row = f.row0 + (f.tex_h - 1 - int((X[f.b] - f.lo[1]) * TEXELS_PER_M))
    atlas = room.atlas.copy()
    atlas[row - 3:row + 4, col - 3:col + 4] = (255, 0, 255)
    painted = type(room)(room.lo, room.hi, room.boxes, room.faces, atlas)
    r = Renderer(painted, CAM)
    plain = Renderer(room, CAM)
    for p, tgt, roll in (([0.0, 0.0, 1.5], [3.0, 0.3, 1.4], 0.0),
                         ([-0.5, 0.6, 1.2], [3.0, 1.2, 1.9], 0.3),
                         ([0.6, -0.4, 1.6], [3.0, 0.5, 1.5], -0.2)):
        R, t = pose(p, tgt, roll)
        img, depth = r.render(R, t)
        mask = np.abs(img.astype(int) - plain.render(R, t)[0].astype(int)).sum(-1) > 60
        assert mask.sum() > 4
        vs, us = np.nonzero(mask)
        x = R.T @ (X - t)
        u, v = CAM.fx * x[0] / x[2] + CAM.cx, CAM.fy * x[1] / x[2] + CAM.cy
        assert abs(us.mean() - u) < 1.0 and abs(vs.mean() - v) < 1.0
        assert abs(depth[int(round(v)), int(round(u))] - x[2]) < 0.01


def _warp(img_a, depth_b, Ra, ta, Rb, tb, K, depth_a):
    h, w = depth_b.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    X = (rays * depth_b[..., None]) @ Rb.T + tb
    xa = (X - ta) @ Ra                                     # R_a^T (X - t_a), row vectors
    ua = K[0, 0] * xa[..., 0] / xa[..., 2] + K[0, 2]
    va = K[1, 1] * xa[..., 1] / xa[..., 2] + K[1, 2]
    warped = cv2.remap(img_a, ua.astype(np.float32), va.astype(np.float32), cv2.INTER_LINEAR)
    da = cv2.remap(depth_a, ua.astype(np.float32), va.astype(np.float32), cv2.INTER_NEAREST)
    inside = (ua > 1) & (ua < w - 2) & (va > 1) & (va < h - 2) & (xa[..., 2] > 0.1)
    visible = inside & (np.abs(da - xa[..., 2]) < 0.02 * xa[..., 2])
    return warped, visible


@pytest.mark.parametrize("pair", [
    (([0.0, 0.0, 1.5], [3, 0.5, 1.3]), ([0.2, 0.15, 1.45], [3, 0.9, 1.2])),
    (([0.5, -0.5, 1.4], [-3, -1, 1.0]), ([0.3, -0.7, 1.5], [-3, -1.8, 1.2])),
    (([-0.8, 0.4, 1.3], [1, 2.5, 0.8]), ([-0.6, 0.5, 1.35], [1.6, 2.5, 0.9])),
])
def test_warping_through_depth_reproduces_the_other_frame(room, pair):
    r = Renderer(room, CAM)
    (Ra, ta), (Rb, tb) = pose(*pair[0]), pose(*pair[1])
    a, da = r.render(Ra, ta)
    b, db = r.render(Rb, tb)
    warped, ok = _warp(a, db, Ra, ta, Rb, tb, CAM.K, da)
    assert ok.mean() > 0.4
    err = np.abs(warped.astype(float) - b.astype(float)).mean(-1)[ok]
    unwarped = np.abs(a.astype(float) - b.astype(float)).mean(-1)[ok]
    assert np.median(err) < 4.0 and err.mean() < 10.0
    assert err.mean() < 0.35 * unwarped.mean()


@pytest.mark.parametrize("pair", [
    (([0.0, 0.0, 1.5], [3, 0.5, 1.3]), ([0.25, 0.2, 1.45], [3, 1.2, 1.2])),
    (([0.5, -0.5, 1.4], [-3, -1, 1.0]), ([0.2, -0.8, 1.55], [-3, -2.0, 1.3])),
])
def test_sift_essential_matrix_recovers_relative_rotation(room, pair):
    r = Renderer(room, CAM)
    (Ra, ta), (Rb, tb) = pose(*pair[0]), pose(*pair[1])
    a = cv2.cvtColor(r.render(Ra, ta)[0], cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(r.render(Rb, tb)[0], cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create()
    ka, fa = sift.detectAndCompute(a, None)
    kb, fb = sift.detectAndCompute(b, None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(fa, fb, k=2) if m.distance < 0.75 * n.distance]
    assert len(good) > 80
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    E, inl = cv2.findEssentialMat(pa, pb, CAM.K, cv2.RANSAC, 0.999, 0.5)
    _, R, _, _ = cv2.recoverPose(E, pa, pb, CAM.K, mask=inl)
    R_true = Rb.T @ Ra                                     # x_b = R x_a + t (camera frames)
    err = np.degrees(G.rotation_angle(R.T @ R_true))
    assert err < 1.0, err


def test_room_is_deterministic_per_seed():
    assert np.array_equal(make_room(5).atlas, make_room(5).atlas)
    assert not np.array_equal(make_room(5).atlas[:500], make_room(6).atlas[:500])
    assert FREIBURG1.scaled(320, 240).fx == pytest.approx(258.65)
