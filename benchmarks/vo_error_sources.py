"""Where the RGB-D odometry's error on TUM fr1/rpy comes from: the pose of consecutive frames
against ground truth (translation and rotation, median and 90th percentile) for variants that
each remove one suspected source, on the query part (after the first ``--split``) of a TUM
RGB-D folder with depth.

    python benchmarks/vo_error_sources.py ../shared/data/tum_fr1_rpy_10hz [--frames 96]

1. The depth maps' capture time: each TUM depth map is up to 20 ms from its colour frame.
   Each is warped to its colour frame's time (the rotation between the two capture times:
   ``oracle`` from the interpolated ground truth, ``causal`` from the pair's own KLT pose as
   a constant angular velocity), then the KLT pose, the dense search (``cv2.Odometry``) and
   the dense pose where it confirms the KLT one (``VOConfig.klt_confirm_gate``).
2. The depth maps themselves: frame k's depth points fitted into frame k-1 too (the
   inverse), and the information-weighted mean of the two fits.
3. The ground truth's timing: the KLT poses against ground truth interpolated at the colour
   frames' times plus an offset (the loader uses the nearest motion-capture sample).
4. The two estimators together: the correlation per axis of the KLT and dense poses' errors,
   and their minimum-variance blend per axis (``U_klt Exp(w * Log(U_klt^-1 U_dense))``), the
   weights learned on the first part's pairs and reported on the query pairs.

The covariance floor is learned on the first part, as ``benchmarks/vo_accuracy.py`` does.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hybridloc.frontends.cnn.training import frame_range
from hybridloc.frontends.vo.rgbd import RGBDOdometry, VOConfig, calibrate_floor, fit_covariance
from hybridloc.io.datasets import read_tum_rgbd
from hybridloc.io.trajectory import read_tum
from hybridloc.lie.geometry import (
    adjoint,
    between,
    inverse,
    local_coordinates,
    retract,
    rotation_angle,
)


def warp_depth(depth: np.ndarray, K: np.ndarray, R_cd: np.ndarray) -> np.ndarray:
    """A depth map taken by a camera rotated by ``R_cd`` (depth camera in colour camera
    axes) resampled at the colour camera's pixels (nearest neighbour; 0 unknown). Pure
    rotation: no parallax, so the inverse warp is exact up to the sampling."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    r = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    q = r @ R_cd                                    # the colour rays in the depth camera
    pu = K[0, 0] * q[..., 0] / q[..., 2] + K[0, 2]
    pv = K[1, 1] * q[..., 1] / q[..., 2] + K[1, 2]
    z = cv2.remap(depth.astype(np.float32), pu.astype(np.float32), pv.astype(np.float32),
                  cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    X = np.stack([(pu - K[0, 2]) / K[0, 0] * z, (pv - K[1, 2]) / K[1, 1] * z, z], -1)
    return np.where(z > 0, (X @ R_cd.T)[..., 2], 0).astype(np.float32)


def stats(rows: list[tuple[float, float]]) -> str:
    a = np.array(rows)
    return (f"t med {np.median(a[:, 0]):5.2f} p90 {np.percentile(a[:, 0], 90):5.2f} mm   "
            f"R med {np.median(a[:, 1]):.3f} p90 {np.percentile(a[:, 1], 90):.3f} deg")


def err(R, t, Rg, tg) -> tuple[float, float]:
    return float(np.linalg.norm(t - tg) * 1e3), float(np.degrees(rotation_angle(R.T @ Rg)))


def klt_dense_pairs(ds, cfg: VOConfig, max_pairs: int) -> tuple[np.ndarray, ...]:
    """``(R, t, e, R_gt, t_gt)``, stacked over the consecutive pairs where the KLT fit and the
    dense search both gave a pose within 5 cm of each other: the KLT pose, the dense pose's
    local coordinates ``e`` about it, and the ground-truth relative pose."""
    vo = RGBDOdometry(ds.camera, cfg)
    P = ds.poses()
    out = []
    prev = None
    for k in range(min(len(ds), max_pairs + 1)):
        g, d = ds.gray(k), ds.depth(k)
        d = np.where((d >= cfg.min_depth) & (d <= cfg.max_depth), d, 0).astype(np.float32)
        if prev is not None:
            fit = vo._pnp(*vo._tracks(prev[0], prev[1], g), prev[1])
            dense = None if isinstance(fit, str) else vo._dense(prev[0], prev[1], g, d)
            if dense is not None:
                e = local_coordinates(fit[0], fit[1], *dense)
                if np.linalg.norm(e[3:]) < 0.05:
                    out.append((fit[0], fit[1], e) +
                               between(P.R[k - 1], P.t[k - 1], P.R[k], P.t[k]))
        prev = (g, d)
    if not out:
        return (np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 6)), np.zeros((0, 3, 3)),
                np.zeros((0, 3)))
    return tuple(np.array(x) for x in zip(*out))


def blend_weights(R, t, e, Rg, tg) -> np.ndarray:
    """Per axis, the weight ``w`` in [0, 1] of the dense pose that minimizes the squared error
    of ``e_klt - w * e`` over the pairs (``e``: the dense pose about the KLT one, ``e_klt``:
    the KLT pose's error, both local coordinates; least squares)."""
    ek = local_coordinates(R, t, Rg, tg)
    return np.clip((ek * e).sum(0) / (e * e).sum(0), 0.0, 1.0)


def blend_rows(R, t, e, Rg, tg, w: np.ndarray) -> np.ndarray:
    """Per pair, the translation (mm) and rotation (deg) error of ``U_klt Exp(w * e)``."""
    Rb, tb = retract(R, t, w * e)
    return np.c_[np.linalg.norm(tb - tg, axis=1) * 1e3,
                 np.degrees(rotation_angle(np.swapaxes(Rb, -1, -2) @ Rg))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--split", type=float, default=0.6)
    ap.add_argument("--calibration-pairs", type=int, default=150,
                    help="training pairs the covariance floor is learned on (at most)")
    a = ap.parse_args()
    ds_all = read_tum_rgbd(a.folder)
    train = ds_all.subset(frame_range(len(ds_all), (0.0, a.split)))
    query = ds_all.subset(frame_range(len(ds_all), (a.split, 1.0)))
    ds = query.subset(np.arange(min(a.frames, len(query))))
    gt = read_tum(a.folder / "groundtruth.txt")
    slerp = Slerp(gt.timestamps, Rotation.from_matrix(gt.R))

    def gt_at(ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return slerp(ts).as_matrix(), np.stack([np.interp(ts, gt.timestamps, gt.t[:, i])
                                                for i in range(3)], -1)

    # what does not depend on the dense search's width: the frames, their capture times, and
    # the KLT poses on the depth as recorded
    K = ds.camera.K.astype(np.float64)
    P = ds.poses()
    limits = VOConfig()
    G = [ds.gray(k) for k in range(len(ds))]
    D0 = [np.where((d >= limits.min_depth) & (d <= limits.max_depth), d, 0).astype(np.float32)
          for d in (ds.depth(k) for k in range(len(ds)))]
    tc = np.array([f.timestamp for f in ds.frames])
    td = np.array([float(Path(f.depth).stem) for f in ds.frames])   # TUM names: stamps
    ang = [np.degrees(rotation_angle(c.T @ d)) for c, d in zip(gt_at(tc)[0], gt_at(td)[0])]
    dt = np.abs(td - tc) * 1e3
    print(f"depth capture - colour capture: median |dt| {np.median(dt):.1f} ms (max "
          f"{dt.max():.1f}); rotation between the two: "
          f"median {np.median(ang):.2f} deg, p90 {np.percentile(ang, 90):.2f}")
    tracker = RGBDOdometry(ds.camera, limits)
    klt0 = [None] + [tracker._pnp(*tracker._tracks(G[k - 1], D0[k - 1], G[k]), D0[k - 1])
                     for k in range(1, len(ds))]
    for dense_width in (320, 640):
        cfg = VOConfig(dense_width=dense_width)
        cal = calibrate_floor(train, cfg, a.calibration_pairs)
        cfg = cal.applied(cfg)
        vo = RGBDOdometry(ds.camera, cfg)
        print(f"-- dense search on images at most {dense_width} px wide")
        for mode in ("none", "oracle", "causal"):
            D = []
            for k in range(len(ds)):
                if mode == "none":
                    D.append(D0[k])
                    continue
                if mode == "oracle":
                    Rc, Rd = gt_at(np.array([tc[k], td[k]]))[0]
                    R_cd = Rc.T @ Rd
                else:
                    j = max(1, k)
                    fit = klt0[j]
                    if fit is None or isinstance(fit, str):
                        D.append(D0[k])
                        continue
                    w = Rotation.from_matrix(fit[0]).as_rotvec() / (tc[j] - tc[j - 1])
                    R_cd = Rotation.from_rotvec(w * (td[k] - tc[k])).as_matrix()
                D.append(warp_depth(D0[k], K, R_cd))
            rows: dict[str, list] = {"klt": [], "dense": [], "dense where it confirms": []}
            confirmed = 0
            for k in range(1, len(ds)):
                Rg, tg = between(P.R[k - 1], P.t[k - 1], P.R[k], P.t[k])
                fit = vo._pnp(*vo._tracks(G[k - 1], D[k - 1], G[k]), D[k - 1])
                if isinstance(fit, str):
                    continue
                R, t, X, uv = fit
                cov = cfg.stated_covariance(fit_covariance(K, X, uv, R, t))
                rows["klt"].append(err(R, t, Rg, tg))
                dense = vo._dense(G[k - 1], D[k - 1], G[k], D[k])
                chosen = (R, t)
                if dense is not None:
                    rows["dense"].append(err(*dense, Rg, tg))
                    e = local_coordinates(R, t, *dense)
                    if float(e @ np.linalg.solve(2 * cov, e)) <= cfg.klt_confirm_gate:
                        chosen, confirmed = dense, confirmed + 1
                rows["dense where it confirms"].append(err(*chosen, Rg, tg))
            print(f"depth warped to the colour time: {mode} ({confirmed} of "
                  f"{len(rows['klt'])} KLT poses confirmed)")
            for name, r in rows.items():
                print(f"   {name:<24} {stats(r)}")
        if dense_width == 640:
            break
        # 2. both directions: frame k's depth into frame k-1 as well
        fwd, bwd, fused = [], [], []
        for k in range(1, len(ds)):
            Rg, tg = between(P.R[k - 1], P.t[k - 1], P.R[k], P.t[k])
            p0, p1 = vo._tracks(G[k - 1], D0[k - 1], G[k])
            f, b = vo._pnp(p0, p1, D0[k - 1]), vo._pnp(p1, p0, D0[k])
            if isinstance(f, str) or isinstance(b, str):
                continue
            Rb, tb = inverse(b[0], b[1])
            Cf = fit_covariance(K, f[2], f[3], f[0], f[1])
            A = adjoint(b[0], b[1])
            Cb = A @ fit_covariance(K, b[2], b[3], b[0], b[1]) @ A.T   # of the inverse
            e = local_coordinates(f[0], f[1], Rb, tb)
            Wf, Wb = np.linalg.inv(Cf), np.linalg.inv(Cb)
            Rm, tm = retract(f[0], f[1], np.linalg.solve(Wf + Wb, Wb @ e))
            fwd.append(err(f[0], f[1], Rg, tg))
            bwd.append(err(Rb, tb, Rg, tg))
            fused.append(err(Rm, tm, Rg, tg))
        print("-- the KLT fit in both directions")
        for name, r in (("k-1 depth into k", fwd), ("k depth into k-1", bwd),
                        ("information-weighted", fused)):
            print(f"   {name:<24} {stats(r)}")
        # 3. the ground truth's timing
        print("-- KLT poses against ground truth interpolated at the colour time + offset")
        for off in np.arange(-0.03, 0.0301, 0.01):
            Rt_, tt_ = gt_at(tc + off)
            r = []
            for k in range(1, len(ds)):
                fit = klt0[k]
                if fit is None or isinstance(fit, str):
                    continue
                Rg, tg = between(Rt_[k - 1], tt_[k - 1], Rt_[k], tt_[k])
                r.append(err(fit[0], fit[1], Rg, tg))
            print(f"   offset {off * 1e3:+5.0f} ms           {stats(r)}")
        # the error's shape, against the ground truth interpolated at the colour time
        Rt_, tt_ = gt_at(tc)
        e, rot = [], []
        for k in range(1, len(ds)):
            fit = klt0[k]
            if fit is None or isinstance(fit, str):
                continue
            Rg, tg = between(Rt_[k - 1], tt_[k - 1], Rt_[k], tt_[k])
            e.append((fit[1] - tg) * 1e3)
            rot.append(np.degrees(rotation_angle(Rg)))
        e_, rot_ = np.array(e), np.array(rot)
        n = np.linalg.norm(e_, axis=1)
        print("   translation error per camera axis, median |e| x y z (mm): "
              + " ".join(f"{v:.2f}" for v in np.median(np.abs(e_), 0))
              + f"; correlation of |e| with the pair's rotation {np.corrcoef(n, rot_)[0, 1]:+.2f}")
        for lo, hi in ((0, 4), (4, 7), (7, 10), (10, 90)):
            sel = (rot_ >= lo) & (rot_ < hi)
            if sel.any():
                print(f"   pairs rotating {lo}-{hi} deg: {int(sel.sum())}, t med "
                      f"{np.median(n[sel]):.2f} mm")
        d2 = gt.t[:-2] - 2 * gt.t[1:-1] + gt.t[2:]
        noise = 1.4826 * np.median(np.abs(d2 - np.median(d2, 0)), 0) / np.sqrt(6) * 1e3
        print("   ground truth noise per axis from its second differences (mm): "
              + " ".join(f"{v:.2f}" for v in noise))
        # 4. the two estimators together, the blend learned on the first part
        tr, qu = (klt_dense_pairs(p, VOConfig(), n) for p, n in
                  ((train, a.calibration_pairs), (ds, len(ds))))
        if min(len(tr[0]), len(qu[0])) < 2:
            print("-- too few pairs with both poses for the blend")
            continue
        R, t, e, Rg, tg = qu
        ek = local_coordinates(R, t, Rg, tg)
        ed = local_coordinates(*retract(R, t, e), Rg, tg)
        w = blend_weights(*tr)
        print(f"-- KLT and dense poses together ({len(tr[0])} first-part pairs, {len(R)} query "
              "pairs with both)")
        print("   error correlation per axis (query), rotation x y z, translation x y z: "
              + " ".join(f"{np.corrcoef(ek[:, i], ed[:, i])[0, 1]:+.2f}" for i in range(6)))
        print("   blend weights of the dense pose learned on the first part: "
              + " ".join(f"{v:.2f}" for v in w))
        for name, wv in (("klt", np.zeros(6)), ("dense", np.ones(6)), ("blend, learned", w),
                         ("blend, translation only", np.r_[np.zeros(3), w[3:]])):
            print(f"   {name:<24} {stats(blend_rows(*qu, wv))}")


if __name__ == "__main__":
    main()
